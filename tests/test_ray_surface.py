"""The coarser ray surface of coplanar clusters (warprad.ray_merge, docs/dense-meshes.md): the same surface."""

import numpy as np
import pytest
from conftest import author_stage, box_faces, grid_quads, located_regions

import warprad
from benchmarks.analytic import parallel_rectangles_ff, perpendicular_rectangles_ff
from warprad.pipeline import _make_patches
from warprad.ray_merge import MERGE_TOLERANCE_REL, merge_coplanar
from warprad.settings import BakeSettings
from warprad.usd_in import read_scene

# A tilted plane (not axis-aligned: its float32 points are rounded off it) in 1 m x 1 m of 40 x 40 quads.
TILT_U = np.array([0.8, 0.36, 0.48])
TILT_V = np.array([-0.6, 0.48, 0.64])  # orthogonal to TILT_U, both unit
HOLES = {(7, 7), (20, 21), (21, 21), (33, 12)}  # quads (i, j) left out: holes inside clusters or notches


def _areas(pos):
    return 0.5 * np.linalg.norm(np.cross(pos[:, 1] - pos[:, 0], pos[:, 2] - pos[:, 0]), axis=1)


def _boundary_length(triangles):
    """Total length of the (T, 3, 3) triangles' edges that only one of them has (positions rounded to 1e-9)."""
    corners = np.round(triangles / 1e-9).astype(np.int64)
    edges = np.stack([corners, np.roll(corners, -1, axis=1)], axis=2).reshape(-1, 2, 3)
    key = np.sort(edges.reshape(-1, 2, 3), axis=1).reshape(-1, 6)
    _, index, count = np.unique(key, axis=0, return_index=True, return_counts=True)
    once = edges[index[count == 1]] * 1e-9
    return float(np.linalg.norm(once[:, 1] - once[:, 0], axis=1).sum())


def _inside(points, triangles, normal, slack):
    """(P,) bool: each point within one of the (T, 3, 3) triangles (barycentrics >= -slack), projected along normal."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]

    # Barycentrics by areas of sub-triangles signed along the normal: (P, T).
    def signed(p, q, r):
        return np.einsum("ptd,d->pt", np.cross(q - p, r - p), normal)

    x = points[:, None, :]
    total = signed(a[None], b[None], c[None])
    wa = signed(x, b[None], c[None]) / total
    wb = signed(a[None], x, c[None]) / total
    wc = 1.0 - wa - wb
    return np.any((wa >= -slack) & (wb >= -slack) & (wc >= -slack), axis=1)


def _region_parts(regions, scene):
    """Per region: (its ray triangles (R, 3, 3), its located source triangles' corners (L, 3, 3))."""
    located_region = located_regions(regions)
    tri_pos = scene.points[scene.triangles[regions.located_triangle]].astype(np.float64)
    return [
        (regions.triangles[regions.triangle_region == g], tri_pos[located_region == g]) for g in range(regions.count)
    ]


def test_a_flat_dense_floor_traces_fewer_triangles_covering_the_same_region(tmp_path):
    """40 x 40 quads on a tilted plane, four left out: the whole floor is one planar region, traced as a few
    triangles whose area is the source triangles' (to the tolerance over the boundary), facing the plane's normal;
    every source centroid lies inside them and no hole's centroid does."""
    quads = grid_quads((0.1, 0.2, 0.3), TILT_U, TILT_V, 40, 40)
    kept = [q for n, q in enumerate(quads) if (n % 40, n // 40) not in HOLES]
    holes = [np.mean(quads[j * 40 + i], axis=0) for i, j in HOLES]
    scene = read_scene(author_stage(tmp_path / "floor.usda", [{"name": "Floor", "faces": kept}]))
    patches, _, _ = _make_patches(scene, BakeSettings(), 0.3, None)
    regions = patches.ray_regions
    assert patches.clusters is not None and regions is not None
    normal = np.cross(TILT_U, TILT_V)
    tolerance = MERGE_TOLERANCE_REL * scene.diagonal()
    # Every clustered face's triangles are located; the faces the clustering leaves alone (a diagonal of single
    # faces, pinching the region at their corners) stay holes of the one region.
    clustered = patches.clusters.face_patch[scene.triangle_face] >= 0
    assert 0 < (~clustered).sum() < 0.05 * len(clustered)
    np.testing.assert_array_equal(regions.located_triangle, np.flatnonzero(clustered))
    assert regions.count == 1
    ((rays, members),) = _region_parts(regions, scene)
    # The union's area: exact but for the dropped boundary vertices, each within the tolerance of its chord
    # (float32 points are off the tilted plane's lines by ~1e-7 m): at most tolerance x the boundary length.
    bound = 1e-9 * _areas(members).sum() + tolerance * _boundary_length(members)
    assert abs(_areas(rays).sum() - _areas(members).sum()) <= bound
    # Front faces stay front faces: each ray triangle's normal is the plane's, to the float32 rounding of its
    # corners (~1e-7 m) over its height.
    ray_normal = np.cross(rays[:, 1] - rays[:, 0], rays[:, 2] - rays[:, 0])
    np.testing.assert_allclose(
        ray_normal / np.linalg.norm(ray_normal, axis=1)[:, None], np.broadcast_to(normal, ray_normal.shape), atol=1e-4
    )
    # Centroids on a long triangle's edge lie there to float32 rounding: barycentric slack 1e-4; the holes'
    # centroids are half a quad from every edge.
    assert _inside(members.mean(axis=1), rays, normal, 1e-4).all()
    assert not _inside(np.array(holes), rays, normal, -1e-4).any()
    # One polygon with about thirty holes (the four left out, the faces left alone): V + 2 H - 2 triangles, a few
    # per hole, where its source triangles are 3,144; the faces left alone trace their own triangles.
    assert len(rays) < 0.05 * len(members)
    assert len(patches.ray_triangles) == len(rays) + (~clustered).sum()


def test_a_cluster_bent_beyond_the_tolerance_keeps_its_members():
    """One 8 x 8-quad cluster, its middle point lifted off the plane: 10 x the tolerance keeps the members,
    a hundredth of it merges (into 2 triangles, the square), and the bent-beyond one also in a scene of both."""
    n, tolerance = 8, 1e-6
    xs = np.linspace(0.0, 1.0, n + 1)
    points = np.array([[x, y, 0.0] for y in xs for x in xs])
    quads = [
        (j * (n + 1) + i, j * (n + 1) + i + 1, (j + 1) * (n + 1) + i + 1, (j + 1) * (n + 1) + i)
        for j in range(n)
        for i in range(n)
    ]
    triangles = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    middle = (n // 2) * (n + 1) + n // 2
    for lift, merges in ((10 * tolerance, False), (0.01 * tolerance, True)):
        p = points.copy()
        p[middle, 2] = lift
        merged, rays, owner = merge_coplanar(p[triangles], triangles, np.zeros(len(triangles), np.int64), 1, tolerance)
        assert bool(merged[0]) is merges
        assert len(rays) == (2 if merges else 0)
    # Two clusters, the flat one merges, the bent one not.
    p = points.copy()
    p[middle, 2] = 10 * tolerance
    both = np.concatenate([p[triangles], points[triangles] + [2.0, 0.0, 0.0]])
    welded = np.concatenate([triangles, triangles + len(points)])
    cluster = np.repeat([0, 1], len(triangles))
    merged, rays, owner = merge_coplanar(both, welded, cluster, 2, tolerance)
    assert merged.tolist() == [False, True] and np.all(owner == 1) and len(rays) == 2


def test_a_fold_beyond_the_tolerance_inside_the_cone_splits_the_regions_there(tmp_path):
    """A sheet folded by 8 degrees (inside the 12-degree cone, so clusters span the fold): no region spans the
    fold, each half is covered by few regions, and every region is planar to the tolerance (the scene's)."""
    from test_dense import folded_sheet

    scene = read_scene(author_stage(tmp_path / "fold.usda", [{"name": "Folded", "faces": folded_sheet(20, 8.0)}]))
    patches, _, _ = _make_patches(scene, BakeSettings(), 0.3, None)
    c, regions = patches.clusters, patches.ray_regions
    tolerance = MERGE_TOLERANCE_REL * scene.diagonal()
    assert tolerance < 1e-4  # the fold lifts the corners centimetres off a plane
    spanning_clusters = 0
    for k in range(c.first_cluster, patches.count):
        members = scene.points[scene.triangles[c.member_source_triangle[c.member_start[k] : c.member_start[k + 1]]]]
        spanning_clusters += len(np.unique(members.mean(axis=1)[:, 0] > 1.0)) == 2
    assert spanning_clusters  # the clusters do span the fold: the regions must not
    sides = []
    for rays, members in _region_parts(regions, scene):
        right = np.unique(members.mean(axis=1)[:, 0] > 1.0)
        assert len(right) == 1
        sides.append(right[0])
        assert _plane_residual(members.reshape(-1, 3)) <= tolerance
    assert 2 <= len(sides) <= 8 and set(sides) == {False, True}
    assert len(regions.located_triangle) == len(scene.triangles)  # every face clustered and located


def _plane_residual(points):
    """Largest distance of (P, 3) points from their least-squares plane."""
    centred = points - points.mean(axis=0)
    normal = np.linalg.svd(centred, full_matrices=False)[2][-1]
    return float(np.abs(centred @ normal).max())


def test_a_warped_sheet_is_cut_into_planar_regions(tmp_path):
    """A 1 m sheet of 48 x 48 quads on a saddle z = A (2x - 1)(2y - 1), A = 5e-5 m (its corners A off any plane,
    14 x the tolerance; the clusters never see it): bisected into regions each planar to the tolerance (a square
    of side s is A s^2 off its plane: sides of ~0.26 m, some 16 to 64 regions), locating nearly every triangle."""
    n = 48
    xs = np.linspace(0.0, 1.0, n + 1)

    def corner(i, j):
        x, y = xs[i], xs[j]
        return (x, y, 5e-5 * (2 * x - 1) * (2 * y - 1))

    quads = [
        [corner(i, j), corner(i + 1, j), corner(i + 1, j + 1), corner(i, j + 1)] for j in range(n) for i in range(n)
    ]
    scene = read_scene(author_stage(tmp_path / "warp.usda", [{"name": "Warped", "faces": quads}]))
    tolerance = MERGE_TOLERANCE_REL * scene.diagonal()
    assert 10 * tolerance < 5e-5
    patches, _, _ = _make_patches(scene, BakeSettings(), 0.3, None)
    regions = patches.ray_regions
    parts = _region_parts(regions, scene)
    assert 8 <= len(parts) <= 64
    for rays, members in parts:
        assert _plane_residual(members.reshape(-1, 3)) <= tolerance
    assert len(regions.located_triangle) >= 0.95 * len(scene.triangles)
    assert len(patches.ray_triangles) < 0.2 * len(scene.triangles)


@pytest.mark.parametrize("layout", ["parallel", "perpendicular"])
def test_configuration_factors_of_dense_squares_are_the_unmerged_bakes(tmp_path, layout):
    """Two unit squares of 20 x 20 quads (facing 1 apart, or at right angles along an edge), the upper or the
    standing one emitting: the face matrix sums to Howell's factor within the 1 % the unmerged bake meets,
    merged or not, and the merged bake traced fewer triangles."""
    lower = grid_quads((0, 0, 0), (1, 0, 0), (0, 1, 0), 20, 20)
    if layout == "parallel":
        other = [q[::-1] for q in grid_quads((0, 0, 1), (1, 0, 0), (0, 1, 0), 20, 20)]
        exact = parallel_rectangles_ff(1.0, 1.0, 1.0)
    else:
        other = grid_quads((0, 0, 0), (0, 1, 0), (0, 0, 1), 20, 20)  # the x = 0 square, facing +x
        exact = perpendicular_rectangles_ff(1.0, 1.0, 1.0)
    path = author_stage(
        tmp_path / "squares.usda",
        [
            {"name": "Lower", "faces": lower, "diffuse": (0.5,) * 3},
            {"name": "Other", "faces": other, "diffuse": (0.5,) * 3, "emissive": (1,) * 3},
        ],
    )
    sums, ray_counts = {}, {}
    for merge in (False, True):
        r = warprad.bake(path, patch_size=0.4, rays_per_patch=16384, refine_threshold=None, merge_coplanar_rays=merge)
        assert r.patches.clusters is not None
        ff = r.face_form_factors()
        sums[merge] = (ff[:400, 400:].sum() / 400, ff[400:, :400].sum() / 400)
        ray_counts[merge] = len(r.patches.ray_triangles)
    for merge in (False, True):
        assert sums[merge][0] == pytest.approx(exact, rel=0.01) and sums[merge][1] == pytest.approx(exact, rel=0.01)
    assert ray_counts[True] < 0.2 * ray_counts[False]


def test_a_closed_dense_box_leaks_no_more_merged_than_unmerged(tmp_path):
    """A closed cube of 6 x 40 x 40 quads lit by one emitting wall: what escapes the merged ray surface (its
    merged boundaries drop the vertices the neighbouring clusters keep: T-junctions) is no more than what escapes
    the source triangles, within one ray in 10^5, and the energy balances as tightly."""
    walls = box_faces(1.0, inward=True, n=40)
    meshes = [{"name": "Walls", "faces": [q for wall in walls[1:] for q in wall], "diffuse": (0.5,) * 3}]
    meshes.append({"name": "Lamp", "faces": walls[0], "diffuse": (0.5,) * 3, "emissive": (1,) * 3})
    path = author_stage(tmp_path / "box.usda", meshes)
    escaped, imbalance, rows = {}, {}, {}
    for merge in (False, True):
        r = warprad.bake(path, patch_size=0.2, rays_per_patch=4096, refine_threshold=None, merge_coplanar_rays=merge)
        e = r.summary["energy"]
        escaped[merge] = e["escaped"] / e["emitted"]
        imbalance[merge] = abs(e["relative_imbalance"])
        rows[merge] = len(r.patches.ray_triangles)
    assert rows[True] < 0.2 * rows[False]
    assert escaped[True] <= escaped[False] + 1e-5, escaped
    assert imbalance[True] <= max(2 * imbalance[False], 1e-3), imbalance


def test_the_preview_paints_a_merged_cluster_from_its_source_points(tmp_path):
    """A lit 30 x 30-quad floor whose clusters merged: each pixel that sees the floor shows the point values
    interpolated on the source triangle its primary ray meets (found here by brute force in NumPy), not on the
    merged triangle (whose corners are not source points of that triangle)."""
    from warprad.preview import auto_camera, render_preview, tone_map

    floor = grid_quads((0, 0, 0), (1, 0, 0), (0, 0, -1), 30, 30)  # y = 0, facing +y
    lamp = [[(0.4, 0.8, -0.6), (0.6, 0.8, -0.6), (0.6, 0.8, -0.4), (0.4, 0.8, -0.4)]]
    path = author_stage(
        tmp_path / "lit.usda",
        [
            {"name": "Floor", "faces": floor, "diffuse": (0.5,) * 3},
            {"name": "Lamp", "faces": lamp, "emissive": (5,) * 3},
        ],
    )
    result = warprad.bake(path, patch_size=0.3, rays_per_patch=64)
    assert result.patches.ray_regions is not None
    assert len(result.patches.ray_triangles) < 0.1 * len(result.scene.triangles)  # merged
    size = 24
    image = render_preview(result, resolution=size)
    scene = result.scene
    camera = scene.camera or auto_camera(*scene.bounds(), scene.up_axis)
    floor_tris = np.flatnonzero(scene.triangle_face < 900)
    pos = scene.points[scene.triangles[floor_tris]]
    checked = 0
    for y in range(size):
        for x in range(size):
            sx = (2 * (x + 0.5) / size - 1) * camera.tan_half_width
            sy = (1 - 2 * (y + 0.5) / size) * camera.tan_half_height
            d = np.asarray(camera.forward) + sx * np.asarray(camera.right) + sy * np.asarray(camera.up)
            d /= np.linalg.norm(d)
            if d[1] >= 0:
                continue
            hit = np.asarray(camera.position) + d * (-camera.position[1] / d[1])  # on the floor's plane
            if not (0 < hit[0] < 1 and -1 < hit[2] < 0) or abs(hit[0] - 0.5) < 0.15 and abs(hit[2] + 0.5) < 0.15:
                continue  # off the floor, or where the lamp may stand in front of it
            a, b, cc = pos[:, 0], pos[:, 1], pos[:, 2]
            n = np.cross(b - a, cc - a)[:, 1]
            wa = np.cross(b - hit, cc - hit)[:, 1] / n
            wb = np.cross(cc - hit, a - hit)[:, 1] / n
            wc = 1 - wa - wb
            inside = np.flatnonzero((wa > 1e-3) & (wb > 1e-3) & (wc > 1e-3))  # away from edges: one triangle
            if len(inside) != 1:
                continue
            t = inside[0]
            values = result.point_radiosity[scene.triangles[floor_tris[t]]]
            expected = wa[t] * values[0] + wb[t] * values[1] + wc[t] * values[2]
            got = tone_map(expected[None], result.display_scale)[0]
            assert np.all(np.abs(image[y, x].astype(int) - got.astype(int)) <= 1), (y, x)
            checked += 1
    assert checked > 50


def test_the_pilots_and_the_bake_share_one_region_surface(tmp_path, monkeypatch):
    """The regions are the scene's (the unrefined clustering's faces): a refined bake builds them once, and its
    ray surface and cell grids are what a fresh build gives; only the located triangles' patches change."""
    from warprad import clusters, ray_regions

    builds = []
    original = ray_regions.ray_regions

    def counting(*args):
        builds.append(1)
        return original(*args)

    monkeypatch.setattr(ray_regions, "ray_regions", counting)
    # y = 0, facing +y; each quad two triangle faces, so a face refinement splits off alone is a plain patch of
    # one triangle (a quad would be a cluster of one face).
    floor = [t for q in grid_quads((0, 0, 0), (1, 0, 0), (0, 0, -1), 40, 40) for t in (q[:3], [q[0], q[2], q[3]])]
    lamp = [[(0.4, 0.3, -0.6), (0.6, 0.3, -0.6), (0.6, 0.3, -0.4), (0.4, 0.3, -0.4)]]  # low: a sharp pool of light
    path = author_stage(
        tmp_path / "floor.usda",
        [
            {"name": "Floor", "faces": floor, "diffuse": (0.5,) * 3},
            {"name": "Lamp", "faces": lamp, "emissive": (5,) * 3},
        ],
    )
    clusters._last_regions.clear()
    result = warprad.bake(path, patch_size=0.3, rays_per_patch=64)
    assert result.summary["refined_faces"] > 0 and len(builds) == 1
    scene = result.scene
    refinement = np.ones(scene.face_count, dtype=np.int64)
    refinement[: scene.face_count // 6] = 2  # a sixth of the faces in smaller clusters, a sixth alone
    refinement[scene.face_count // 6 : scene.face_count // 3] = 64
    clusters._last_regions.clear()
    fresh, _, _ = _make_patches(scene, BakeSettings(), 0.3, refinement)
    assert len(builds) == 2
    assert fresh.clusters.first_cluster > 500  # the faces alone: a plain patch of one triangle each
    regions, again = result.patches.ray_regions, fresh.ray_regions
    for name in ("triangles", "triangle_region", "origin", "cell_size", "cell_start", "cell_entry", "located_xy"):
        np.testing.assert_array_equal(getattr(regions, name), getattr(again, name))
    assert fresh.count != result.patches.count
    # Each located triangle's patch holds it in both: its cluster, or the patch of one triangle a refined face's became.
    for p in (result.patches, fresh):
        table = np.full(len(scene.triangles), -1)
        table[p.triangle[: p.clusters.first_cluster]] = np.arange(p.clusters.first_cluster)  # one triangle each
        owner = np.repeat(np.arange(p.count), np.diff(p.clusters.member_start))
        table[p.clusters.member_source_triangle] = owner
        np.testing.assert_array_equal(p.ray_located_patch, table[regions.located_triangle])


def test_pinched_or_non_manifold_clusters_keep_their_members():
    """merge_coplanar's fallbacks, each on a planar cluster that a triangulation could otherwise shrink:
    two 2 x 2-quad squares touching at one corner (the boundary pinched there), a square with two more
    triangles on one of its edges, one overlapping it (an edge used three times), and a square with one
    triangle flipped (facing away; its edges used twice one way). The unspoilt 3 x 3-quad square beside them
    merges into 2 triangles."""

    def square(n, x0=0.0, y0=0.0, first=0):
        xs = np.arange(n + 1, dtype=float)
        points = np.array([[x0 + x, y0 + y, 0.0] for y in xs for x in xs])
        quads = [
            (j * (n + 1) + i, j * (n + 1) + i + 1, (j + 1) * (n + 1) + i + 1, (j + 1) * (n + 1) + i)
            for j in range(n)
            for i in range(n)
        ]
        return points, np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]) + first

    pinched_a, tri_a = square(2)
    pinched_b, tri_b = square(2, 2.0, 2.0, first=len(pinched_a))
    points = np.concatenate([pinched_a, pinched_b])
    triangles = np.concatenate([tri_a, tri_b])
    welded = np.round(points[triangles] * 1000).astype(np.int64) @ np.array([1, 10**6, 10**12])  # weld by position
    clusters = [(points[triangles], welded)]
    fan_points, fan = square(2)
    below, inside = len(fan_points), len(fan_points) + 1
    fan_points = np.concatenate([fan_points, [[0.5, -1.0, 0.0], [0.5, 0.3, 0.0]]])
    # A triangle below the edge 0-1 (a valid neighbour) and one over the square on the same edge (overlapping
    # the first quad): the edge is used three times.
    triangles = np.concatenate([fan, [[1, 0, below], [0, 1, inside]]])
    clusters.append((fan_points[triangles], triangles))
    flip_points, flipped = square(2)
    flipped = flipped.copy()
    flipped[3] = flipped[3, ::-1]
    clusters.append((flip_points[flipped], flipped))
    good_points, good = square(3)
    clusters.append((good_points[good] + [10.0, 0.0, 0.0], good + 1000))
    pos = np.concatenate([p for p, _ in clusters])
    ids = np.concatenate([w for _, w in clusters])
    cluster = np.repeat(np.arange(len(clusters)), [len(p) for p, _ in clusters])
    merged, rays, owner = merge_coplanar(pos, ids, cluster, len(clusters), 1e-6)
    assert merged.tolist() == [False, False, False, True]
    assert len(rays) == 2 and np.all(owner == 3)
    # Without the good square nothing merges, and that is no error (the Open Chess Set met it: a chunk of
    # planar regions each pinched or non-manifold).
    spoilt = cluster < 3
    merged, rays, owner = merge_coplanar(pos[spoilt], ids[spoilt], cluster[spoilt], 3, 1e-6)
    assert merged.tolist() == [False, False, False] and len(rays) == 0 and len(owner) == 0


def test_every_point_of_a_region_finds_its_triangle_in_its_cell():
    """A tilted 1 m square Delaunay-triangulated over 500 random points (slivers and triangles crossing cells
    at any angle): the cell of each of 10,000 random points of the square lists the triangle that holds it
    (found by brute force), so point location never misses a triangle (RayRegions' cells)."""
    from scipy.spatial import Delaunay

    from warprad.ray_regions import _with_cells

    rng = np.random.default_rng(7)
    uv = np.concatenate([rng.random((500, 2)), [[0, 0], [1, 0], [1, 1], [0, 1]]])
    index = Delaunay(uv).simplices
    flat = uv[index]
    ccw = _signed_2d(flat) > 0
    index[~ccw] = index[~ccw][:, ::-1]
    origin = np.array([0.1, 0.2, 0.3])
    world = origin + uv[:, :1] * TILT_U + uv[:, 1:] * TILT_V
    pos = world[index]
    square = np.array([[0, 1, 2], [0, 2, 3]])
    corners = origin + np.array([[0, 0], [1, 0], [1, 1], [0, 1]])[:, :1] * TILT_U
    corners = corners + np.array([[0, 0], [1, 0], [1, 1], [0, 1]])[:, 1:] * TILT_V
    regions = _with_cells(
        corners[square],
        np.zeros(2, np.int64),
        pos,
        np.arange(len(pos)),
        np.zeros(len(pos), np.int64),
        np.arange(len(pos)),
        1,
    )
    points = rng.random((10000, 2))
    p = origin + points[:, :1] * TILT_U + points[:, 1:] * TILT_V
    rel = p - regions.origin[0]
    h = regions.cell_size[0]
    i = np.clip(np.floor(rel @ regions.axis_u[0] / h).astype(int), 0, regions.cells_u[0] - 1)
    j = np.clip(np.floor(rel @ regions.axis_v[0] / h).astype(int), 0, regions.cells_v[0] - 1)
    cell = regions.cell_first[0] + j * regions.cells_u[0] + i
    # Brute force: the triangle whose barycentrics are all non-negative (points on an edge: either).
    a, b, c = flat[:, 0], flat[:, 1], flat[:, 2]
    entry_cell = np.repeat(np.arange(len(regions.cell_start) - 1), np.diff(regions.cell_start))
    listed = entry_cell * len(pos) + regions.cell_entry
    checked = 0
    for start in range(0, len(points), 2000):
        x = points[start : start + 2000, None, :]
        wa = _cross_2d(b - x, c - x) / _cross_2d(b - a, c - a)
        wb = _cross_2d(c - x, a - x) / _cross_2d(b - a, c - a)
        row, holder = np.nonzero(np.minimum(np.minimum(wa, wb), 1 - wa - wb) > 1e-9)
        assert np.isin(cell[start + row] * len(pos) + holder, listed).all()
        checked += len(row)
    assert checked > 0.99 * len(points)
    assert len(regions.cell_entry) < 12 * len(pos)  # and the cells stay small: a few entries per triangle (7.9)
    # Each cell lists its triangles once, in ascending order (the CPU's counting sort keeps its ranges' order).
    same_cell = entry_cell[1:] == entry_cell[:-1]
    assert (np.diff(regions.cell_entry.astype(np.int64))[same_cell] > 0).all()


def test_cell_lists_sort_as_numpy_sorts_them():
    """A GPU lists a cell's triangles in any order and sorts each list after (ray_regions.sort_cell_lists): the
    kernel, run here on the CPU, on shuffled lists of 0 to 40 entries."""
    import warp as wp

    from warprad.ray_regions import sort_cell_lists
    from warprad.warp_setup import init_warp

    rng = np.random.default_rng(3)
    sizes = rng.integers(0, 41, 5000)
    start = np.concatenate([[0], np.cumsum(sizes)])
    entry = rng.integers(0, 1 << 30, start[-1]).astype(np.int32)
    device = init_warp("cpu")
    listed = wp.array(entry, dtype=wp.int32, device=device)
    sort_cell_lists(start, listed, device)
    expected = np.concatenate([np.sort(entry[a:b]) for a, b in zip(start[:-1], start[1:])])
    assert np.array_equal(listed.numpy(), expected)


def _cross_2d(p, q):
    return p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]


def _signed_2d(t):
    return _cross_2d(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
