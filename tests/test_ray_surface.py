"""The coarser ray surface of coplanar clusters (warprad.ray_merge, docs/dense-meshes.md): the same surface."""

import numpy as np
import pytest
from conftest import author_stage, box_faces, grid_quads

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


def test_a_flat_dense_floor_traces_fewer_triangles_covering_the_same_region(tmp_path):
    """40 x 40 quads on a tilted plane, four left out: each cluster's ray triangles are fewer than its members,
    their area is the members' (1e-9), every member centroid lies inside them and no hole's centroid does."""
    quads = grid_quads((0.1, 0.2, 0.3), TILT_U, TILT_V, 40, 40)
    kept = [q for n, q in enumerate(quads) if (n % 40, n // 40) not in HOLES]
    holes = [np.mean(quads[j * 40 + i], axis=0) for i, j in HOLES]
    scene = read_scene(author_stage(tmp_path / "floor.usda", [{"name": "Floor", "faces": kept}]))
    patches, _, _ = _make_patches(scene, BakeSettings(), 0.3, None)
    c = patches.clusters
    assert c is not None
    normal = np.cross(TILT_U, TILT_V)
    tri_pos = scene.points[scene.triangles]
    merged_clusters = 0
    tolerance = MERGE_TOLERANCE_REL * scene.diagonal()
    for k in range(c.first_cluster, patches.count):
        members = tri_pos[c.member_source_triangle[c.member_start[k] : c.member_start[k + 1]]]
        rays = patches.ray_triangles[c.ray_member_triangle[c.ray_member_start[k] : c.ray_member_start[k + 1]]]
        # The union's area: exact but for the dropped boundary vertices, each within the tolerance of its chord
        # (float32 points are off the tilted plane's lines by ~1e-7 m): at most tolerance x the boundary length.
        bound = 1e-9 * _areas(members).sum() + tolerance * _boundary_length(members)
        assert abs(_areas(rays).sum() - _areas(members).sum()) <= bound
        # Front faces stay front faces: each ray triangle's normal is the plane's, to the float32 rounding of its
        # corners (~1e-7 m) over its height (a few mm or more, the slivers being dropped).
        ray_normal = np.cross(rays[:, 1] - rays[:, 0], rays[:, 2] - rays[:, 0])
        np.testing.assert_allclose(
            ray_normal / np.linalg.norm(ray_normal, axis=1)[:, None],
            np.broadcast_to(normal, ray_normal.shape),
            atol=1e-4,
        )
        # Centroids on a staircase's diagonal lie on a ray triangle's edge, to float32 rounding: barycentric slack
        # 1e-4 (under 3 um on these triangles); the holes' centroids are half a quad from every edge.
        assert _inside(members.mean(axis=1), rays, normal, 1e-4).all()
        assert not _inside(np.array(holes), rays, normal, -1e-4).any()
        merged_clusters += len(rays) < len(members)
    count = patches.count - c.first_cluster
    assert merged_clusters == count  # the plane is planar to float32 rounding: every cluster merges
    assert len(patches.ray_triangles) < 0.5 * len(scene.triangles)  # cells cut the tilted plane in staircases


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


def test_a_fold_beyond_the_tolerance_inside_the_cone_keeps_the_members_across_it(tmp_path):
    """A sheet folded by 8 degrees (inside the 12-degree cone, so clusters span the fold): the clusters on the fold
    trace their source triangles, the flat ones fewer; the tolerance is the scene's."""
    from test_dense import folded_sheet

    scene = read_scene(author_stage(tmp_path / "fold.usda", [{"name": "Folded", "faces": folded_sheet(20, 8.0)}]))
    patches, _, _ = _make_patches(scene, BakeSettings(), 0.3, None)
    c = patches.clusters
    tri_pos = scene.points[scene.triangles]
    spanning = flat = 0
    for k in range(c.first_cluster, patches.count):
        members = tri_pos[c.member_source_triangle[c.member_start[k] : c.member_start[k + 1]]]
        rays = patches.ray_triangles[c.ray_member_triangle[c.ray_member_start[k] : c.ray_member_start[k + 1]]]
        across = len(np.unique(members.mean(axis=1)[:, 0] > 1.0)) == 2
        if across:
            spanning += 1
            np.testing.assert_array_equal(rays, members)
        elif len(members) > 2:
            flat += 1
            assert len(rays) < len(members)
    assert spanning and flat
    assert MERGE_TOLERANCE_REL * scene.diagonal() < 1e-4  # the fold lifts the corners centimetres off a plane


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
    c = result.patches.clusters
    assert c is not None and len(c.ray_member_triangle) < len(c.member_source_triangle)  # merged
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


def test_a_later_merge_reuses_the_unchanged_clusters_bit_for_bit(tmp_path, monkeypatch):
    """The pilots and the bake share most clusters: a merge after another on the same scene takes the unchanged
    clusters' triangles from the last one (clusters._last_merge); the ray surface is the one a fresh merge gives."""
    from warprad import clusters, ray_merge

    merged_counts = []
    original = ray_merge.merge_coplanar

    def counting(pos, welded, cluster, cluster_count, tolerance):
        merged_counts.append(cluster_count)
        return original(pos, welded, cluster, cluster_count, tolerance)

    monkeypatch.setattr(ray_merge, "merge_coplanar", counting)

    quads = grid_quads((0.1, 0.2, 0.3), TILT_U, TILT_V, 40, 40)
    scene = read_scene(author_stage(tmp_path / "floor.usda", [{"name": "Floor", "faces": quads}]))
    refinement = np.ones(scene.face_count, dtype=np.int64)
    refinement[: scene.face_count // 3] = 2  # a third of the faces in smaller clusters
    clusters._last_merge.clear()
    _make_patches(scene, BakeSettings(), 0.3, None)
    assert "value" in clusters._last_merge
    reused, _, _ = _make_patches(scene, BakeSettings(), 0.3, refinement)
    clusters._last_merge.clear()
    fresh, _, _ = _make_patches(scene, BakeSettings(), 0.3, refinement)
    assert len(fresh.ray_triangles) < len(scene.triangles)
    np.testing.assert_array_equal(reused.ray_triangles, fresh.ray_triangles)
    np.testing.assert_array_equal(reused.ray_first_patch, fresh.ray_first_patch)
    np.testing.assert_array_equal(reused.clusters.ray_member_start, fresh.clusters.ray_member_start)
    _, second, third = merged_counts  # the reusing merge traced only the changed clusters; the fresh one all
    assert 0 < second < third == fresh.count - fresh.clusters.first_cluster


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
