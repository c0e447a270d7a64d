"""Dense meshes (docs/dense-meshes.md): no light, no work; patches from clusters of small source faces."""

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import warp as wp
from conftest import (
    author_stage,
    bind_albedo_texture,
    block_on_floor,
    box_faces,
    grid_quads,
    located_regions,
    point_polygon_ff,
    read_primvar,
    write_image,
)
from pxr import Usd, UsdGeom

import warprad
from benchmarks.validation import MITSUBA_REFERENCE, rms_and_max
from warprad.clusters import CONE_DEG, cluster_faces
from warprad.pipeline import _make_patches
from warprad.raytrace import PatchGeometry, RayScene, front_hit_distance
from warprad.settings import BakeSettings
from warprad.usd_in import read_scene

ROOT = Path(__file__).resolve().parent.parent
CORNELL_DATA = ROOT.parent / "shared" / "data" / "cornell_box.json"


def test_a_stage_where_nothing_emits_bakes_black_without_a_ray(tmp_path):
    """40,000 faces and no light: every value is exactly 0, known without patches, so nothing is cast."""
    floor = grid_quads((0, 0, 0), (1, 0, 0), (0, 0, -1), 200, 200)
    path = author_stage(tmp_path / "dark.usda", [{"name": "Floor", "faces": floor, "diffuse": (0.5,) * 3}])
    result = warprad.bake(path)
    assert result.summary["rays_cast"] == 0 and result.form_factors.rays_cast == 0 and result.patches.count == 0
    assert any("no emissive surface" in w for w in result.scene.warnings)
    # The bake's own work (all but reading the stage): no patching, no kernels. A loose bound, not a benchmark.
    assert sum(t for stage, t in result.timings_s.items() if stage != "read_usd") < 1.0, result.timings_s
    result.write(tmp_path / "dark.radiosity.usda", tmp_path / "dark.png")
    values, interpolation = read_primvar(tmp_path / "dark.radiosity.usda", "/World/Floor")
    assert interpolation == "uniform" and values.shape == (40000, 3) and not values.any()
    colours, interpolation = read_primvar(tmp_path / "dark.radiosity.usda", "/World/Floor", "displayColor")
    assert interpolation == "vertex" and colours.shape == (160000, 3) and not colours.any()
    from PIL import Image

    assert not np.asarray(Image.open(tmp_path / "dark.png")).any()


def test_view_factors_of_a_stage_where_nothing_emits_are_traced_when_asked_for(tmp_path):
    """trace_without_light (and --export-form-factors) trace an unlit stage's form factors: two facing unit squares
    1 apart read Howell's 0.199825; without it the view factors are refused with a clear error, not returned empty."""
    from conftest import parallel_rectangles_ff

    from warprad.errors import WarpradError

    square = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
    facing = [(0, 0, 1), (0, 1, 1), (1, 1, 1), (1, 0, 1)]
    path = author_stage(tmp_path / "unlit.usda", [{"name": "A", "faces": [square]}, {"name": "B", "faces": [facing]}])
    traced = warprad.bake(path, trace_without_light=True, form_factors="analytic", refine_threshold=None)
    assert traced.face_form_factors()[0, 1] == pytest.approx(parallel_rectangles_ff(1, 1, 1), rel=1e-4)
    assert not traced.face_radiosity.any()  # still black: nothing emits
    with pytest.raises(WarpradError, match="trace_without_light"):
        warprad.bake(path).face_form_factors()
    from warprad import cli

    out = tmp_path / "ff.npz"
    assert (
        cli.main([str(path), "-o", str(tmp_path / "o.usda"), "--no-preview", "-q", "--export-form-factors", str(out)])
        == 0
    )
    assert np.load(out)["values"].size > 0


# --- clusters: the triangle -> patch table, the rules a cluster keeps ---------------------------------------


def folded_sheet(n, crease_deg):
    """A 2 x 1 sheet of 2n x n quads folded by crease_deg along x = 1 (the right half tilts up)."""
    tilt = math.radians(crease_deg)

    def lift(p):
        x, y, z = p
        return (x, y, z) if x <= 1 else (1 + (x - 1) * math.cos(tilt), y, (x - 1) * math.sin(tilt))

    return [[lift(p) for p in q] for q in grid_quads((0, 0, 0), (2, 0, 0), (0, 1, 0), 2 * n, n)]


@pytest.fixture(scope="module")
def sheets(tmp_path_factory):
    """A folded sheet (20-degree crease), a flat one of two materials, and a flat one half emitting."""
    folder = tmp_path_factory.mktemp("sheets")
    flat = grid_quads((0, 0, 0), (2, 0, 0), (0, 1, 0), 40, 20)
    left = [q for q in flat if np.mean(q, axis=0)[0] < 1]
    right = [q for q in flat if np.mean(q, axis=0)[0] > 1]
    path = author_stage(
        folder / "sheets.usda",
        [
            {"name": "Folded", "faces": folded_sheet(20, 20.0), "diffuse": (0.5,) * 3},
            {"name": "Left", "faces": [[(x, y + 2, z) for x, y, z in q] for q in left], "diffuse": (0.5,) * 3},
            {"name": "Right", "faces": [[(x, y + 2, z) for x, y, z in q] for q in right], "diffuse": (0.2,) * 3},
            {
                "name": "Lamp",
                "faces": [[(x, y + 4, z) for x, y, z in q] for q in left],
                "diffuse": (0.5,) * 3,
                "emissive": (1,) * 3,
            },
            {"name": "Unlit", "faces": [[(x, y + 4, z) for x, y, z in q] for q in right], "diffuse": (0.5,) * 3},
        ],
    )
    return read_scene(path)


def face_normals(scene):
    p = scene.points[scene.triangles]
    cross = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    summed = np.stack(
        [np.bincount(scene.triangle_face, weights=cross[:, c], minlength=scene.face_count) for c in range(3)], axis=1
    )
    return summed / np.linalg.norm(summed, axis=1, keepdims=True)


def test_clusters_keep_to_the_cone_the_material_and_the_emission(sheets):
    scene = sheets
    cluster, _ = cluster_faces(scene, 0.3)
    assert (cluster >= 0).mean() > 0.95  # 0.05-wide quads at a 0.3 patch size: nearly all grouped
    normal = face_normals(scene)
    mesh = np.repeat(np.arange(len(scene.meshes)), [m.face_count for m in scene.meshes])
    cos_cone = math.cos(math.radians(CONE_DEG))
    for k in range(cluster.max() + 1):
        faces = np.flatnonzero(cluster == k)
        assert len(faces) >= 2 and len(np.unique(mesh[faces])) == 1
        assert np.all(scene.face_rho[faces] == scene.face_rho[faces[0]])
        assert np.all(scene.face_emission[faces] == scene.face_emission[faces[0]])
        assert (normal[faces] @ normal[faces].T).min() >= cos_cone - 1e-12  # any two members within the cone
    folded = scene.meshes[0]
    centre_x = scene.points[scene.triangles].mean(axis=1)[:, 0]
    side = (
        np.bincount(scene.triangle_face, weights=centre_x, minlength=scene.face_count)
        / np.bincount(scene.triangle_face)
        > 1
    )
    span = slice(folded.first_face, folded.first_face + folded.face_count)
    for k in np.unique(cluster[span]):
        assert len(np.unique(side[span][cluster[span] == k])) == 1, "a cluster crosses the 20-degree crease"


def test_a_crease_inside_the_cone_is_clustered_across(tmp_path):
    """The same fold at 8 degrees (inside the 12-degree cone): clusters do span it, so the cone is what stops them."""
    scene = read_scene(author_stage(tmp_path / "fold.usda", [{"name": "Folded", "faces": folded_sheet(20, 8.0)}]))
    cluster, _ = cluster_faces(scene, 0.3)
    centre_x = np.bincount(scene.triangle_face, weights=scene.points[scene.triangles].mean(axis=1)[:, 0]) / np.bincount(
        scene.triangle_face
    )
    across = [k for k in np.unique(cluster[cluster >= 0]) if len(np.unique(centre_x[cluster == k] > 1)) == 2]
    assert across


@wp.kernel
def _hit_patches(
    geo: PatchGeometry, origin: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3), hit: wp.array(dtype=int)
):
    found, distance = front_hit_distance(geo, origin[wp.tid()], d[wp.tid()])
    hit[wp.tid()] = found


def hit_patches(scene, patches, points, normals):
    """(N,) the patch each ray from ``points`` + 1e-3 ``normals`` along -``normals`` meets first (traced on the
    patches' ray surface, as the bake's rays are)."""
    rs = RayScene(patches, "cpu", scene)
    vec3 = lambda a: wp.array(np.ascontiguousarray(a, dtype=np.float32), dtype=wp.vec3)  # noqa: E731
    out = wp.zeros(len(points), dtype=int)
    wp.launch(
        _hit_patches,
        dim=len(points),
        inputs=[rs.geometry, vec3(points + 1e-3 * normals - rs.centre), vec3(-normals)],
        outputs=[out],
    )
    return out.numpy()


def test_the_triangle_to_patch_table(sheets):
    """Every source triangle lies in exactly one patch; a clustered face's triangles all in its cluster;
    the patch areas sum to the meshes'; each cluster within the patch size; the members' CSR matches the table.
    Traced through the source triangles (``merge_coplanar_rays=False``), the ray surface is the source triangles
    and each ray triangle's patch is its source triangle's. Through planar regions (the default) the clustered
    triangles are the regions' located triangles or rows of their own, and a ray meeting any source triangle
    at its centroid, or near a corner, finds that triangle's patch on either surface."""
    scene = sheets
    patches, rho, emission = _make_patches(scene, BakeSettings(merge_coplanar_rays=False), 0.3, None)
    c = patches.clusters
    assert c is not None and patches.count < 0.1 * len(scene.triangles)
    tri_pos = scene.points[scene.triangles]
    area = 0.5 * np.linalg.norm(np.cross(tri_pos[:, 1] - tri_pos[:, 0], tri_pos[:, 2] - tri_pos[:, 0]), axis=1)
    assert patches.area.sum() == pytest.approx(area.sum(), rel=1e-12)
    # All faces have k = 1 here: the ray surface is the source triangles, each once, in some order.
    assert len(patches.ray_triangles) == len(scene.triangles) and np.all(patches.ray_subdivisions == 1)
    assert patches.ray_regions is None
    member = patches.ray_first_patch >= c.first_cluster
    np.testing.assert_array_equal(member, patches.ray_source_triangle >= 0)
    source = np.where(member, patches.ray_source_triangle, patches.triangle[patches.ray_first_patch])
    np.testing.assert_array_equal(np.sort(source), np.arange(len(scene.triangles)))
    np.testing.assert_allclose(patches.ray_triangles, tri_pos[source])
    table = np.empty(len(scene.triangles), dtype=np.int64)  # source triangle -> patch
    table[source] = patches.ray_first_patch
    clustered = c.face_patch[scene.triangle_face] >= 0
    np.testing.assert_array_equal(member, clustered[source])
    np.testing.assert_array_equal(table[clustered], c.face_patch[scene.triangle_face[clustered]])
    assert len(np.unique(table[~clustered])) == (~clustered).sum() and np.all(table[~clustered] < c.first_cluster)
    np.testing.assert_allclose(np.bincount(table, weights=area, minlength=patches.count), patches.area, rtol=1e-9)
    owner = np.repeat(np.arange(patches.count), np.diff(c.member_start))
    np.testing.assert_array_equal(table[c.member_source_triangle], owner)
    for k in range(c.first_cluster, patches.count):
        corners = tri_pos[c.member_source_triangle[owner == k]].reshape(-1, 3)
        assert np.linalg.norm(np.ptp(corners, axis=0)) <= 0.3 + 1e-9
    # One material per cluster: its rho and emission are its faces'.
    np.testing.assert_allclose(rho[table], scene.face_rho[scene.triangle_face], rtol=1e-12)
    np.testing.assert_allclose(emission[table], scene.face_emission[scene.triangle_face], rtol=1e-12)
    # Through planar regions (the default): the same patches and source members; the sheets' planar halves are
    # a few regions, every clustered triangle located there, their triangles covering the same area.
    merged, merged_rho, _ = _make_patches(scene, BakeSettings(), 0.3, None)
    m, regions = merged.clusters, merged.ray_regions
    for name in ("face_patch", "member_start", "member_source_triangle", "face_pairs"):
        np.testing.assert_array_equal(getattr(m, name), getattr(c, name))
    np.testing.assert_array_equal(merged.area, patches.area)
    np.testing.assert_array_equal(merged_rho, rho)
    assert regions is not None and regions.count <= 8 and len(merged.ray_triangles) < 0.05 * len(scene.triangles)
    np.testing.assert_array_equal(regions.located_triangle, np.flatnonzero(clustered))
    np.testing.assert_array_equal(merged.ray_located_patch, table[regions.located_triangle])
    on_region = merged.ray_first_patch < 0
    np.testing.assert_array_equal(-1 - merged.ray_first_patch[on_region], regions.triangle_region)
    np.testing.assert_array_equal(merged.ray_triangles[on_region], regions.triangles)
    assert np.all(merged.ray_first_patch[~on_region] < m.first_cluster)  # the rest: plain patches' rows
    ray_pos = regions.triangles
    ray_area = 0.5 * np.linalg.norm(np.cross(ray_pos[:, 1] - ray_pos[:, 0], ray_pos[:, 2] - ray_pos[:, 0]), axis=1)
    located_area = np.bincount(
        np.repeat(np.arange(regions.count), np.bincount(regions.triangle_region, minlength=regions.count)),
        weights=ray_area,
    )
    region_of_located = np.full(len(scene.triangles), -1)
    region_of_located[regions.located_triangle] = located_regions(regions)  # the region whose cells list each
    np.testing.assert_allclose(
        np.bincount(region_of_located[clustered], weights=area[clustered], minlength=regions.count),
        located_area,
        rtol=1e-9,
    )
    # Point location: rays onto each triangle's centroid and onto points near its corners meet its patch.
    normal = np.cross(tri_pos[:, 1] - tri_pos[:, 0], tri_pos[:, 2] - tri_pos[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    for weights in ((1 / 3, 1 / 3, 1 / 3), (0.9, 0.05, 0.05), (0.05, 0.9, 0.05), (0.05, 0.05, 0.9)):
        points = np.einsum("c,tcd->td", np.asarray(weights), tri_pos)
        for surface in (patches, merged):
            np.testing.assert_array_equal(hit_patches(scene, surface, points, normal), table)


def _patch_to_square_errors(tmp_path, lower_quads, seeds, rays=512, patch_size=0.2):
    """Relative errors, over ``seeds``, of each lower patch's traced factor to a unit square 0.5 above the unit
    square at z = 0 (cut into ``lower_quads``^2 quads), against its exact factor: Lambert's point factor
    averaged over the patch's triangles (a cluster's members) by 6 x 6 sub-triangle centroids; and the
    number of cluster patches."""
    from warprad.formfactors import compute_form_factors

    upper = np.array([(0, 0, 0.5), (1, 0, 0.5), (1, 1, 0.5), (0, 1, 0.5)])
    lower = grid_quads((0, 0, 0), (1, 0, 0), (0, 1, 0), lower_quads, lower_quads)
    path = author_stage(
        tmp_path / f"lower{lower_quads}.usda",
        [
            {"name": "Lower", "faces": lower, "diffuse": (0.5,) * 3},
            {"name": "Upper", "faces": [upper[::-1].tolist()], "diffuse": (0.5,) * 3, "emissive": (1,) * 3},
        ],
    )
    scene = read_scene(path)
    n = 6
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    keep = (i + j) < n
    down = np.stack([i[keep] + 1 / 3, j[keep] + 1 / 3], axis=1)
    up = np.stack([i + 2 / 3, j + 2 / 3], axis=-1)[(i + j) < n - 1]
    steps = np.concatenate([down, up]) / n  # the n^2 sub-triangles' centroids, in edge coordinates

    def exact(triangles):  # (m, 3, 3) -> area-mean factor
        a, e1, e2 = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
        points = a[:, None] + steps[None, :, :1] * e1[:, None] + steps[None, :, 1:] * e2[:, None]
        mean = point_polygon_ff(points.reshape(-1, 3), (0, 0, 1), upper).reshape(len(a), -1).mean(axis=1)
        area = np.linalg.norm(np.cross(e1, e2), axis=1)
        return float((area * mean).sum() / area.sum())

    errors, reference = [], None
    for seed in seeds:
        settings = BakeSettings(rays_per_patch=rays, seed=seed, patch_size=patch_size)
        patches, _, _ = _make_patches(scene, settings, patch_size, None)
        ff = compute_form_factors(RayScene(patches, "cpu", scene), patches, settings)
        on_lower = patches.face < len(lower)
        rows = np.repeat(np.arange(patches.count), np.diff(ff.indptr))
        traced = np.bincount(rows, weights=ff.values * ~on_lower[ff.indices], minlength=patches.count)[on_lower]
        c = patches.clusters
        if reference is None:
            members = lambda k: c.member_source_triangle[c.member_start[k] : c.member_start[k + 1]]  # noqa: E731
            reference = np.array(
                [
                    exact(scene.points[scene.triangles[members(k)]])
                    if c is not None and c.member_start[k + 1] > c.member_start[k]
                    else exact(patches.vertices[patches.corners[k]][None])
                    for k in np.flatnonzero(on_lower)
                ]
            )
        errors.append(traced / reference - 1)
    clusters = 0 if patches.clusters is None else int((np.diff(patches.clusters.member_start) > 0).sum())
    return np.concatenate(errors), clusters


def test_a_cluster_draws_its_rays_as_well_stratified_as_a_triangle_patch(tmp_path):
    """A unit square in 40 x 40 quads (100 clusters of 4 x 4 quads) under a parallel unit square 0.5 above, 512 rays,
    seeds 0-4: each cluster's traced factor against its exact one has the RMS error of triangle patches of about
    the same size on the square as one quad (128 patches). Measured: 1.60 % against 1.59 %. A cluster whose
    rays turn their tangent frame with each member's first edge scrambles its QMC directions: 2.40 % there."""
    seeds = range(5)
    cluster_errors, clusters = _patch_to_square_errors(tmp_path, 40, seeds)
    triangle_errors, none = _patch_to_square_errors(tmp_path, 1, seeds)
    assert clusters == 100 and none == 0
    cluster_rms, triangle_rms = np.sqrt(np.mean(cluster_errors**2)), np.sqrt(np.mean(triangle_errors**2))
    print(f"RMS: clusters {100 * cluster_rms:.2f} %, triangle patches {100 * triangle_rms:.2f} %")
    assert abs(np.mean(cluster_errors)) < 0.005  # unbiased
    assert cluster_rms <= 1.15 * triangle_rms


def test_faces_larger_than_the_patch_size_keep_todays_patches():
    """The bundled scenes have no neighbouring small faces: no cluster, so their patches (and bakes) are today's."""
    from warprad.cli import DEFAULT_STAGE
    from warprad.materials import patch_materials
    from warprad.patches import make_patches

    for path in (DEFAULT_STAGE, ROOT / "usd_scenes" / "cornell_grid.usda"):
        scene = read_scene(path)
        ps = scene.diagonal() / 24
        cluster, _ = cluster_faces(scene, ps)
        assert not (cluster >= 0).any()
        patches, rho, _ = _make_patches(scene, BakeSettings(), ps, None)
        today = make_patches(scene, ps)
        assert patches.clusters is None
        np.testing.assert_array_equal(patches.corners, today.corners)
        np.testing.assert_array_equal(patches.ray_first_patch, today.ray_first_patch)
        np.testing.assert_array_equal(rho, patch_materials(scene, today)[0])


def test_the_face_geometry_kernel_against_numpy(tmp_path):
    """clusters._scene_geometry (one Warp pass over the triangles) against NumPy on a warped sheet of triangles,
    quads and pentagons in a rotated frame: every triangle's half cross product and area; every face's area,
    unit normal, area centroid, corner bounds and longest triangle edge."""
    from warprad.clusters import _scene_geometry

    rng = np.random.default_rng(5)
    n = 12
    u, v = np.meshgrid(np.arange(n + 1.0), np.arange(n + 1.0), indexing="ij")
    height = 0.3 * np.sin(u) * np.cos(0.7 * v) + 0.05 * rng.standard_normal(u.shape)
    rotation = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    grid = np.stack([u, v, height], axis=-1).reshape(-1, 3) @ rotation.T + [3.0, -2.0, 7.0]
    centres = np.array([[i + 0.5, j + 0.5, 0.0] for i in range(n) for j in range(n)]) @ rotation.T + [3.0, -2.0, 7.0]
    points = np.concatenate([grid, centres])
    counts, indices = [], []
    for i in range(n):
        for j in range(n):
            a, b, c, d = i * (n + 1) + j, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1, i * (n + 1) + j + 1
            kind = (i + 2 * j) % 3
            if kind == 0:  # a quad
                counts.append(4)
                indices += [a, b, c, d]
            elif kind == 1:  # two triangles
                counts += [3, 3]
                indices += [a, b, c, a, c, d]
            else:  # a concave pentagon: the square less the triangle its corners d and a make with its centre
                counts.append(5)
                indices += [a, b, c, d, len(grid) + i * n + j]
    stage = Usd.Stage.CreateNew(str(tmp_path / "sheet.usda"))
    mesh = UsdGeom.Mesh.Define(stage, "/Sheet")
    mesh.CreatePointsAttr(points.tolist())
    mesh.CreateFaceVertexCountsAttr(counts)
    mesh.CreateFaceVertexIndicesAttr(indices)
    stage.GetRootLayer().Save()
    scene = read_scene(tmp_path / "sheet.usda")
    geometry, longest_edge, half_cross = _scene_geometry(scene)

    corner = scene.points[scene.triangles]  # (T, 3, 3)
    cross = 0.5 * np.cross(corner[:, 1] - corner[:, 0], corner[:, 2] - corner[:, 0])
    area = np.linalg.norm(cross, axis=1)
    np.testing.assert_allclose(half_cross.T, cross, rtol=0, atol=1e-12)
    np.testing.assert_allclose(geometry.triangle_area, area, rtol=1e-12)
    faces, count = scene.triangle_face, scene.face_count
    face_area = np.bincount(faces, weights=area, minlength=count)
    summed = np.stack([np.bincount(faces, weights=cross[:, c], minlength=count) for c in range(3)], axis=1)
    moment = np.stack(
        [np.bincount(faces, weights=area * corner[:, :, c].mean(axis=1), minlength=count) for c in range(3)], axis=1
    )
    lo, hi = np.full((count, 3), np.inf), np.full((count, 3), -np.inf)
    np.minimum.at(lo, faces, corner.min(axis=1))
    np.maximum.at(hi, faces, corner.max(axis=1))
    edge = np.zeros(count)
    np.maximum.at(edge, faces, np.linalg.norm(corner - np.roll(corner, 1, axis=1), axis=2).max(axis=1))
    assert count == len(counts) and (face_area > 0.4).all()
    np.testing.assert_allclose(geometry.area, face_area, rtol=1e-12)
    np.testing.assert_allclose(geometry.normal, summed / np.linalg.norm(summed, axis=1, keepdims=True), atol=1e-12)
    np.testing.assert_allclose(geometry.centroid, moment / face_area[:, None], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(geometry.lo, lo)
    np.testing.assert_array_equal(geometry.hi, hi)
    np.testing.assert_allclose(longest_edge, edge, rtol=1e-12)


# --- bakes: a contact shadow on a dense floor, the dense Cornell box --------------------------------------------


def face_centroids(scene):
    """(F, 3) mean of each face's triangles' corner means (faces of two equal triangles: their centre)."""
    corner_mean = scene.points[scene.triangles].mean(axis=1)
    count = np.bincount(scene.triangle_face)[:, None]
    return np.stack([np.bincount(scene.triangle_face, weights=corner_mean[:, c]) for c in range(3)], axis=1) / count


def contact_stage(path, n=80, triangles_by_block=False):
    """A 2 m floor of n x n quads, a 0.2 m block standing on it (no bottom face), a small lamp 1 m above.

    ``triangles_by_block``: the floor's quads whose centre lies within 0.28 m of the block's centre (max norm;
    not on the clusters' 5 cm cells at patch size 0.1, so some clusters hold quads and triangles) are two
    triangle faces each, in place: refined down to single faces, those stay plain patches beside the floor's clusters
    (a refined quad becomes a one-face cluster)."""
    floor = grid_quads((0, 0, 0), (2, 0, 0), (0, 0, -2), n, n)
    if triangles_by_block:
        by_block = lambda q: max(abs(np.mean([p[0] for p in q]) - 1.0), abs(np.mean([p[2] for p in q]) + 1.0)) < 0.28  # noqa: E731
        floor = [t for q in floor for t in ([q[:3], [q[0], q[2], q[3]]] if by_block(q) else [q])]
    block = block_on_floor((0.9, 0.0, -1.1), 0.2)
    lamp = [[(0.85, 1.0, -0.85), (0.85, 1.0, -0.95), (0.95, 1.0, -0.95), (0.95, 1.0, -0.85)]]
    return author_stage(
        path,
        [
            {"name": "Floor", "faces": floor, "diffuse": (0.5,) * 3},
            {"name": "Block", "faces": block, "diffuse": (0.5,) * 3},
            {"name": "Lamp", "faces": lamp, "emissive": (100,) * 3, "diffuse": (0,) * 3},
        ],
    )


def _near_block(scene, reach=0.3):
    """(F,) faces whose centroid lies within ``reach`` (max norm, horizontally) of the contact block's centre
    and below the lamp: the floor and the block round it (plain faces cut finer), not the lamp (another emitter:
    no reuse)."""
    centroid = face_centroids(scene)
    return (np.maximum(np.abs(centroid[:, 0] - 1.0), np.abs(centroid[:, 2] + 1.0)) < reach) & (centroid[:, 1] < 0.5)


def ring_means(result, n=80):
    """Mean floor face value in rings one face wide around the block's footprint, nearest first."""
    s = result.scene
    centre = s.points[s.triangles].mean(axis=1)
    count = np.bincount(s.triangle_face)
    x = np.bincount(s.triangle_face, weights=centre[:, 0]) / count
    z = np.bincount(s.triangle_face, weights=centre[:, 2]) / count
    outside = (np.maximum(np.abs(x - 1.0), np.abs(z + 1.0)) - 0.1)[: n * n]
    width = 2.0 / n
    return np.array(
        [
            result.face_radiosity[: n * n][(outside > r * width) & (outside < (r + 1) * width), 0].mean()
            for r in range(6)
        ]
    )


@pytest.mark.parametrize("n", [80, 160])
def test_a_contact_shadow_on_a_dense_floor_stays_as_sharp_as_one_patch_per_triangle(tmp_path, n):
    """The pilot's steps split the clusters by the block down to single faces: the rings of faces around it
    read as in a bake with one patch per triangle (n = 80, 25 mm quads: 12,898 patches against ~1,800
    clustered; n = 160, 12.5 mm: 51,298 against ~2,030, which takes a second pilot).

    Measured: n = 80, seed 0: the rings within 0.3 % of one patch per triangle; without the refinement the
    first ring reads 6 % high (the shadow smeared over 5 cm clusters). n = 160, seeds 0-2: within 0.24 %;
    unrefined 18-20 % high, and with one refinement pass (before the further pilots) 7.5 % high. Tolerance
    1.5 %: the rings' sampling noise (face noise ~0.4 %, ~300 faces a ring) with room."""
    path = contact_stage(tmp_path / "contact.usda", n)
    per_triangle = warprad.bake(path, patch_size=0.1, cluster_cone_deg=None, refine_threshold=None)
    clustered = warprad.bake(path, patch_size=0.1)
    unrefined = warprad.bake(path, patch_size=0.1, refine_threshold=None)
    assert clustered.patches.count < 0.2 * per_triangle.patches.count and clustered.summary["refined_faces"] > 0
    reference, refined, blurred = ring_means(per_triangle, n), ring_means(clustered, n), ring_means(unrefined, n)
    assert reference[0] < 0.7 * reference[3]  # a contact shadow to keep
    np.testing.assert_allclose(refined, reference, rtol=0.015)
    assert abs(blurred[0] / reference[0] - 1) > 0.03  # the test can tell a smeared shadow


def test_a_cluster_refined_down_to_one_quad_is_one_patch_and_a_quad_alone_unrefined_two(tmp_path):
    """Refinement divides a clustered face's cluster limits, down to single faces: a quad it splits off is one
    patch (a cluster of one face, its two triangles its members), not a patch per triangle; the face's area and
    its members are its own. A quad that no cluster takes at factor 1 (no small neighbour) keeps one patch per
    triangle, so a scene without clusters patches as before."""
    path = contact_stage(tmp_path / "contact.usda", 40)
    scene = read_scene(path)
    centroid = face_centroids(scene)
    floor = np.abs(centroid[:, 1]) < 1e-9
    by_block = floor & _near_block(scene)
    patches = _make_patches(scene, BakeSettings(), 0.2, np.where(by_block, 64, 1))[0]
    fc = patches.clusters
    faces_per_patch = np.bincount(fc.face_patch[fc.face_patch >= 0], minlength=patches.count)
    single = by_block & (fc.face_patch >= 0) & (faces_per_patch[np.maximum(fc.face_patch, 0)] == 1)
    assert single.sum() > 0.5 * by_block.sum()  # most faces by the block end as one face each
    k = fc.face_patch[single]
    members = fc.member_source_triangle[fc.member_start[k][:, None] + np.arange(2)]
    assert np.all(np.diff(fc.member_start)[k] == 2)
    np.testing.assert_array_equal(scene.triangle_face[members], np.repeat(np.flatnonzero(single)[:, None], 2, 1))
    p = scene.points[scene.triangles[members]]
    area = 0.5 * np.linalg.norm(np.cross(p[..., 1, :] - p[..., 0, :], p[..., 2, :] - p[..., 0, :]), axis=-1)
    np.testing.assert_allclose(patches.area[k], area.sum(axis=1), rtol=1e-12)
    np.testing.assert_allclose(patches.area[k], (2.0 / 40) ** 2, rtol=1e-5)  # float32 points
    # No patch of a floor face by the block is a plain (per-triangle) patch: each is its face's cluster.
    assert not np.isin(np.flatnonzero(by_block), patches.face[: fc.first_cluster]).any()
    # A lone quad (the lamp: no neighbour) stays one patch per triangle, refined or not.
    lamp = np.flatnonzero(np.abs(centroid[:, 1] - 1.0) < 1e-9)
    refined_lamp = _make_patches(
        scene, BakeSettings(), 0.2, np.where(by_block | (np.arange(scene.face_count) == lamp[0]), 64, 1)
    )[0]
    assert np.count_nonzero(refined_lamp.face[: refined_lamp.clusters.first_cluster] == lamp[0]) >= 2


def test_the_clustered_refinement_rule_against_a_patch_by_patch_reading(tmp_path):
    """clusters.faces_to_refine on a floor whose clusters by the block were refined into single faces (one-face
    clusters, and plain patches where the floor's faces there are triangles), with random patch values: a face
    is refined where its plain patch has a step (refine's rule), or where its cluster differs by more than the
    threshold from a neighbouring cluster or from a plain patch with a corner where one of its member triangles
    has one, as read here patch by patch."""
    from warprad import clusters
    from warprad.refine import faces_to_refine as plain_rule

    path = contact_stage(tmp_path / "contact.usda", 40, triangles_by_block=True)
    scene = read_scene(path)
    lo, hi = scene.bounds()
    centroid = face_centroids(scene)
    near_block = np.maximum(np.abs(centroid[:, 0] - 1.0), np.abs(centroid[:, 2] + 1.0)) < 0.3
    patches, _, emission = _make_patches(scene, BakeSettings(), 0.2, np.where(near_block, 8, 1))
    fc = patches.clusters
    plain = clusters.plain_patches(patches)
    assert 100 < len(plain) < patches.count - 20  # plain single faces beside clusters
    # Plain patches anywhere in [0, 1]; clusters at 0.5 but a tenth at 1, so both kinds of step occur.
    rng = np.random.default_rng(3)
    b = rng.uniform(0.0, 1.0, (patches.count, 3))
    b[fc.first_cluster :] = np.where(rng.uniform(size=(patches.count - fc.first_cluster, 1)) < 0.1, 1.0, 0.5)
    level, threshold = 1.0, 0.35
    got = clusters.faces_to_refine(scene, patches, b, emission, level, threshold)

    value = np.where(np.any(emission > 0, axis=1), np.nan, b.max(axis=1))
    steep = set()
    for f, g in fc.face_pairs:
        p, q = fc.face_patch[f], fc.face_patch[g]
        if abs(value[p] - value[q]) > threshold * level:
            steep |= {p, q}

    # The floor's faces do not share their points (author_stage): plain patches meet clusters by position.
    def place(point):
        return tuple(np.round(scene.points[point], 9))

    plain_at = {}
    for p in plain:
        for corner in patches.corners[p]:
            point = patches.vertex_source_point[corner]
            if point >= 0 and np.isfinite(value[p]):
                plain_at.setdefault(place(point), []).append(value[p])
    by_pairs = len(steep)
    for k in range(fc.first_cluster, patches.count):
        for t in fc.member_source_triangle[fc.member_start[k] : fc.member_start[k + 1]]:
            for point in scene.triangles[t]:
                if any(abs(v - value[k]) > threshold * level for v in plain_at.get(place(point), [])):
                    steep.add(k)
    assert 10 < by_pairs < len(steep) - 10  # clusters steep against clusters, and more against plain patches
    subset = dataclasses.replace(patches, corners=patches.corners[plain], face=patches.face[plain], clusters=None)
    expected = plain_rule(subset, b[plain], emission[plain], level, threshold, scene.face_count)
    clustered = fc.face_patch >= 0
    expected[clustered] |= np.isin(fc.face_patch[clustered], sorted(steep))
    assert expected[clustered].sum() < 0.9 * clustered.sum()  # not every cluster steep
    np.testing.assert_array_equal(got, expected)


# The sun's shadow edge: a floating plate's straight edge, 25 degrees to the floor's grid, so the edge crosses
# the faces (and the clusters' cells) at every offset.
EDGE_DEG = 25.0
SUN_ROTATE_XYZ_DEG = (-55.0, 20.0, 0.0)
PLATE_HEIGHT = 0.3  # m above the floor: the 0.53-degree sun's penumbra is ~3 mm, well inside a face


def sun_edge_stage(path, n):
    """A 1 m floor of n x n quads (y up) and a 1 cm plate 0.3 m above it whose edge's shadow crosses the floor's
    centre, under a normalized DistantLight (irradiance 3 facing it, 0.53 degrees). Returns the path, a point of the
    shadow edge line on the floor and the unit horizontal normal of that line towards the lit side."""
    from pxr import Gf, Usd, UsdLux

    phi = math.radians(EDGE_DEG)
    along = np.array([math.cos(phi), 0.0, -math.sin(phi)])
    lit_side = np.array([math.sin(phi), 0.0, math.cos(phi)])
    up = np.array([0.0, 1.0, 0.0])
    # The direction towards the sun, from the light's own transform (a DistantLight shines along its local -Z).
    scratch = Usd.Stage.CreateInMemory()
    probe = UsdLux.DistantLight.Define(scratch, "/Sun")
    probe.AddRotateXYZOp().Set(Gf.Vec3f(*SUN_ROTATE_XYZ_DEG))
    to_sun = -np.array(probe.ComputeLocalToWorldTransform(Usd.TimeCode.Default()).TransformDir(Gf.Vec3d(0, 0, -1)))
    to_sun /= np.linalg.norm(to_sun)
    # The sun stands over the lit side, so the plate's lower edge casts the line (its upper edge's shadow falls
    # behind it, under the plate).
    assert to_sun @ lit_side > 0 and to_sun[1] > 0
    on_edge = np.array([0.5, 0.0, -0.5])
    plate_edge = on_edge + PLATE_HEIGHT / to_sun[1] * to_sun  # a point of the plate's lower edge casting it
    # The unit cube mapped to the plate (x: 0.9 m away from the lit side, y: 1 cm thick, z: 1.6 m along the edge),
    # an orientation-keeping map, so its faces still face out.
    plate = [
        [plate_edge + (x - 1) * 0.9 * lit_side + 0.01 * y * up + (0.5 - z) * 1.6 * along for x, y, z in q]
        for wall in box_faces(1.0, inward=False)
        for q in wall
    ]
    path = author_stage(
        path,
        [
            {"name": "Floor", "faces": grid_quads((0, 0, 0), (1, 0, 0), (0, 0, -1), n, n), "diffuse": (0.5,) * 3},
            {"name": "Plate", "faces": plate, "diffuse": (0.5,) * 3},
        ],
    )
    stage = Usd.Stage.Open(str(path))
    sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
    sun.CreateIntensityAttr(3.0)
    sun.CreateAngleAttr(0.53)
    sun.CreateNormalizeAttr(True)
    sun.AddRotateXYZOp().Set(Gf.Vec3f(*SUN_ROTATE_XYZ_DEG))
    stage.Save()
    return path, on_edge, lit_side


def lit_fractions(scene, n, on_edge, lit_side):
    """(n n,) exact area fraction of each floor face on the lit side of the edge line (no penumbra). The signed
    distance is linear on a flat triangle: the part beyond the line of a triangle with one vertex a on one side
    is the fraction d_a^2 / ((d_a - d_b)(d_a - d_c)) of it."""
    floor = scene.triangle_face < n * n
    tri = scene.points[scene.triangles[floor]]
    d = (tri - on_edge) @ lit_side
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    positive = d > 0
    count = positive.sum(axis=1)
    lone = np.where(
        count == 1, np.argmax(positive, axis=1), np.argmin(positive, axis=1)
    )  # the vertex alone on its side
    rows = np.arange(len(d))
    da, db, dc = d[rows, lone], d[rows, (lone + 1) % 3], d[rows, (lone + 2) % 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        corner = da**2 / ((da - db) * (da - dc))
    fraction = np.select([count == 3, count == 0, count == 1], [1.0, 0.0, corner], 1.0 - corner)
    face = scene.triangle_face[floor]
    return np.bincount(face, weights=fraction * area, minlength=n * n) / np.bincount(
        face, weights=area, minlength=n * n
    )


def floor_face_offsets(scene, n, on_edge, lit_side):
    """(n n,) signed distance of each floor face's centroid from the edge line, in face widths (+: lit side), and
    (n n,) bool: the face lies 5 cm or more inside the floor's border."""
    centre = (
        np.stack(
            [np.bincount(scene.triangle_face, weights=c) for c in scene.points[scene.triangles].mean(axis=1).T], axis=1
        )[: n * n]
        / np.bincount(scene.triangle_face)[: n * n, None]
    )
    inner = np.all(np.abs(centre[:, [0, 2]] - [0.5, -0.5]) < 0.45, axis=1)
    return (centre - on_edge) @ lit_side * n, inner


def edge_width(offset, values):
    """The 10-90 % width of the edge, in face widths: the values' means in bins 1/4 face wide across the line,
    and where they first reach 10 % and 90 % of the step (linear between bins)."""
    bins = np.arange(-6.0, 6.01, 0.25)
    inside = np.abs(offset) < 6.0
    index = np.digitize(offset[inside], bins) - 1
    profile = np.bincount(index, weights=values[inside], minlength=len(bins) - 1) / np.maximum(
        np.bincount(index, minlength=len(bins) - 1), 1
    )
    middle = 0.5 * (bins[1:] + bins[:-1])

    def reach(level):
        k = np.flatnonzero(profile >= level)[0]
        return np.interp(level, profile[k - 1 : k + 1], middle[k - 1 : k + 1])

    return reach(0.9) - reach(0.1)


def sun_edge_bakes(path, n, on_edge, lit_side):
    """The sun-edge stage baked per triangle, clustered and clustered without refinement: (bakes, 10-90 % width
    of each bake's step in faces, RMS of its step against the exact lit fractions within 2 faces of the line,
    the exact step's own width). The step is each face's value between the medians of the lit and the shaded
    side (the first ``n * n`` faces are the floor's; on a doubleSided floor a face value is its sides' mean)."""
    bakes = {
        "per triangle": warprad.bake(path, patch_size=0.1, cluster_cone_deg=None, refine_threshold=None),
        "clustered": warprad.bake(path, patch_size=0.1),
        "unrefined": warprad.bake(path, patch_size=0.1, refine_threshold=None),
    }
    scene = bakes["clustered"].scene
    exact = lit_fractions(scene, n, on_edge, lit_side)
    offset, inner = floor_face_offsets(scene, n, on_edge, lit_side)
    near = inner & (np.abs(offset) < 2)
    width, error = {}, {}
    for name, result in bakes.items():
        b = result.face_radiosity[: n * n, 0]
        lit, shade = np.median(b[inner & (offset > 4)]), np.median(b[inner & (offset < -4)])
        assert shade < 0.05 * lit  # a sharp step to keep: the plate's bounce light only
        step = (b - shade) / (lit - shade)
        width[name] = edge_width(offset[inner], step[inner])
        error[name] = np.sqrt(np.mean((step - exact)[near] ** 2))
    print(", ".join(f"{name}: width {width[name]:.3f} faces, RMS {error[name]:.4f}" for name in bakes))
    return bakes, width, error, edge_width(offset[inner], exact[inner])


@pytest.mark.parametrize(
    "n, width_ratio",
    [
        (40, 1.02),  # 25 mm quads at a 0.1 m patch size: one halving of the clusters' cell (50 mm) reaches single faces
        (80, 1.03),  # 12.5 mm quads: a second pilot splits the clusters by the edge again, down to single faces
    ],
)
def test_a_sun_shadow_edge_on_a_dense_floor_stays_as_sharp_as_one_patch_per_triangle(tmp_path, n, width_ratio):
    """A plate's straight shadow edge across a dense floor under a small sun: the clustered bake's face values are
    as sharp across the edge as one patch per triangle, and both follow the exact lit fraction of each face.

    Measured over seeds 0-4 at n = 40 (docs/dense-meshes.md): 10-90 % width 0.812-0.835 faces clustered and
    0.818-0.827 per triangle (ratio 0.990-1.010; the exact step's lit fractions give 0.797), RMS against the lit
    fractions within 2 faces of the line 0.019-0.021 for both (the penumbra and the plate's bounce light, which the
    exact step leaves out). Without refinement the width is 1.63-1.70 faces and the RMS 0.143. At n = 80 (seeds 0-4):
    width ratio 0.986-1.015, RMS 0.019-0.020 for both, 2,860 patches against 14,380. Tolerances: the width ratio
    twice its spread over the seeds (1.02, 1.03), the RMS 0.025. Since a face split off alone is one patch (its
    value one patch's rays, not two triangle patches'), seeds 0-2: n = 40 ratio 0.995-1.027 (seed 1 above the
    1.02 set before), RMS 0.021-0.022; n = 80 ratio 0.97-1.02, RMS 0.021-0.023 against 0.020 per triangle,
    2,445 patches; seed 0, the one tested, 0.999 and 1.021."""
    path, on_edge, lit_side = sun_edge_stage(tmp_path / "sun_edge.usda", n)
    bakes, width, error, exact_width = sun_edge_bakes(path, n, on_edge, lit_side)
    assert bakes["clustered"].patches.count < 0.6 * bakes["per triangle"].patches.count
    assert bakes["clustered"].summary["refined_faces"] > 0
    assert width["per triangle"] < 1.1 * exact_width  # the reference is the exact step's
    assert error["per triangle"] < 0.025
    assert width["clustered"] <= width_ratio * width["per triangle"]
    assert error["clustered"] < 0.025
    assert width["unrefined"] > 1.5 * width["per triangle"] and error["unrefined"] > 0.1  # the test tells a blur


@pytest.fixture(scope="module")
def dense_boxes(tmp_path_factory):
    if not CORNELL_DATA.exists():
        pytest.skip(f"{CORNELL_DATA} is missing")
    sys.path.insert(0, str(ROOT / "tools"))
    from make_cornell_dense import write

    folder = tmp_path_factory.mktemp("dense")
    return {
        name: (folder / f"{name}.usda", write(folder / f"{name}.usda", data_path=CORNELL_DATA, **kw))
        for name, kw in (("grid8", {"walls_split": 2}), ("quads10mm", {"size_mm": 10.0}))
    }


def test_a_dense_cornell_box_bakes_like_the_8x8_box(dense_boxes):
    """Every face of the box but the light in ~10 mm quads (19,743 faces) against the 8 x 8-grid box (363 faces):
    both within the issue's targets against Mitsuba (RMS <= 1 %, max <= 3 % over the reference faces' region
    means), with no more patches than the 8 x 8 box. Measured at seed 0: 8 x 8 RMS 0.26 %, max 1.09 %, 7,898
    patches; 10 mm RMS 0.30 %, max 1.65 %, 6,013 patches, as traced through its source triangles (seeds 1 and
    2: 0.29 / 1.55 %, 0.30 / 1.71 %). (The 10 mm box with one patch per triangle, 39,534 patches, reads RMS
    0.14 %, max 0.54 %, in 88 s.)"""
    from make_cornell_dense import region_errors

    reference = json.loads(MITSUBA_REFERENCE.read_text())
    results, errors = {}, {}
    for name, (path, regions) in dense_boxes.items():
        results[name] = warprad.bake(path)
        errors[name] = region_errors(results[name], regions, reference)[1]
        rms, peak = rms_and_max(errors[name])
        print(
            f"{name}: {results[name].scene.face_count} faces, {results[name].patches.count} patches, "
            f"RMS {100 * rms:.2f} %, max {100 * peak:.2f} %"
        )
        assert rms <= 0.01 and peak <= 0.03, name
    assert results["quads10mm"].patches.clusters is not None
    assert results["quads10mm"].patches.count <= results["grid8"].patches.count
    apart = (errors["quads10mm"] - errors["grid8"]) / (1 + errors["grid8"])
    assert np.sqrt(np.mean(apart**2)) <= 0.01


def test_face_form_factors_spread_a_cluster_over_its_faces(tmp_path):
    """Two facing unit squares of 20 x 20 quads, 1 apart: the face-to-face matrix of a clustered bake sums to the
    analytic square-to-square factor (0.19982), each face's row and column its cluster's, shared by area."""
    from benchmarks.analytic import parallel_rectangles_ff

    lower = grid_quads((0, 0, 0), (1, 0, 0), (0, 1, 0), 20, 20)
    upper = [q[::-1] for q in grid_quads((0, 0, 1), (1, 0, 0), (0, 1, 0), 20, 20)]
    path = author_stage(
        tmp_path / "squares.usda",
        [
            {"name": "Lower", "faces": lower, "diffuse": (0.5,) * 3},
            {"name": "Upper", "faces": upper, "diffuse": (0.5,) * 3, "emissive": (1,) * 3},
        ],
    )
    r = warprad.bake(path, patch_size=0.2, refine_threshold=None)
    assert r.patches.clusters is not None and r.patches.count <= 200  # 2 x 2 quads a cluster
    ff = r.face_form_factors()
    exact = parallel_rectangles_ff(1.0, 1.0, 1.0)
    area = np.full(400, 1 / 400)
    lower_to_upper = float(area @ ff[:400, 400:].sum(axis=1).A1) / area.sum()
    upper_to_lower = float(area @ ff[400:, :400].sum(axis=1).A1) / area.sum()
    assert lower_to_upper == pytest.approx(exact, rel=0.01) and upper_to_lower == pytest.approx(exact, rel=0.01)
    # Within a cluster every face has its cluster's row: equal rows for faces of one cluster.
    fp = r.patches.clusters.face_patch
    same = np.flatnonzero(fp[:400] == fp[0])
    assert len(same) > 1
    np.testing.assert_allclose(ff[same].sum(axis=1).A1, ff[same[0]].sum(), rtol=1e-9)

    # --refined-mesh writes each cluster as its member triangles, with their faces' values.
    r.write(tmp_path / "squares.radiosity.usda", refined_mesh=True)
    values, interpolation = read_primvar(tmp_path / "squares.radiosity.usda", "/WarpradRefined/World_Lower")
    assert interpolation == "uniform" and len(values) == 800  # 400 quads, 2 triangles each
    np.testing.assert_allclose(values.mean(axis=0), r.face_radiosity[:400].mean(axis=0), rtol=1e-6)


def test_a_textured_cluster_reads_its_texture_averaged_over_its_members(tmp_path):
    """A 20 x 20-quad floor textured black | white (u = x): each cluster's rho is the area mean of its
    member triangles' texture means, the same numbers one patch per triangle gives, merged by area."""
    from PIL import Image
    from pxr import Sdf, Usd, Vt

    pixels = np.zeros((4, 8, 3), dtype=np.uint8)
    pixels[:, 4:] = 255
    Image.fromarray(pixels).save(tmp_path / "albedo.png")
    quads = grid_quads((0, 0, 0), (1, 0, 0), (0, 1, 0), 20, 20)
    path = author_stage(tmp_path / "floor.usda", [{"name": "Floor", "faces": quads}])
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Floor"))
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
    st.Set(Vt.Vec2fArray([(float(x), float(y)) for q in quads for x, y, _ in q]))
    bind_albedo_texture(stage, mesh, "albedo.png")
    stage.Save()
    scene = read_scene(path)
    assert scene.textures
    patches, rho, emission = _make_patches(scene, BakeSettings(), 0.3, None)
    per_triangle = _make_patches(scene, BakeSettings(cluster_cone_deg=None), 0.3, None)
    c = patches.clusters
    assert c is not None and patches.count < 100
    triangle_rho = per_triangle[1][np.argsort(per_triangle[0].triangle)]  # one patch per triangle, in scene order
    area = per_triangle[0].area[np.argsort(per_triangle[0].triangle)]
    owner = np.repeat(np.arange(patches.count), np.diff(c.member_start))
    k = owner - c.first_cluster
    member_area, member_rho = area[c.member_source_triangle], triangle_rho[c.member_source_triangle]
    expected = np.stack([np.bincount(k, weights=member_area * member_rho[:, ch]) for ch in range(3)], axis=1)
    expected /= np.bincount(k, weights=member_area)[:, None]
    np.testing.assert_allclose(rho[c.first_cluster :], expected, rtol=1e-9, atol=1e-12)
    assert rho[c.first_cluster :, 0].min() < 0.05 and rho[c.first_cluster :, 0].max() > 0.95  # the detail survives
    # A transport-cache hit re-reads the materials of stored patches: the same numbers, bit for bit.
    from warprad.clusters import patch_materials

    again_rho, again_emission = patch_materials(scene, patches)
    np.testing.assert_array_equal(again_rho, rho)
    np.testing.assert_array_equal(again_emission, emission)


def test_row_ids_rank_rows_as_numpy_unique():
    """ranking.row_ids (1-D sorts, mixed-radix keys) gives np.unique(axis=0)'s ranks, narrow and wide columns."""
    from warprad.ranking import row_ids

    rng = np.random.default_rng(3)
    for kind in range(4):
        rows = [
            rng.integers(-3, 3, (500, 5)),
            rng.integers(-(2**62), 2**62, (500, 3)),
            rng.normal(size=(500, 4)).view(np.int64),
            np.column_stack([rng.integers(0, 3, 500), rng.integers(-(10**15), 10**15, 500), rng.integers(0, 9, 500)]),
        ][kind]
        rows = np.concatenate([rows, rows[:200]])
        assert np.array_equal(row_ids(rows), np.unique(rows, axis=0, return_inverse=True)[1].reshape(-1))


def test_face_pairs_are_the_faces_meeting_on_each_welded_edge(tmp_path):
    """clusters._face_pairs on a floor of unwelded quads with a fin standing on a grid line (its bottom edges
    shared by three faces): per edge of welded positions, its faces in ascending order, each next pair."""
    from warprad.clusters import _face_pairs

    floor = grid_quads((0, 0, 0), (1, 0, 0), (0, 0, -1), 6, 6)
    fin = [[(0.5, 0, -z0), (0.5, 0, -z0 - 1 / 6), (0.5, 0.2, -z0 - 1 / 6), (0.5, 0.2, -z0)] for z0 in (0, 1 / 6)]
    scene = read_scene(author_stage(tmp_path / "fin.usda", [{"name": "Floor", "faces": floor + fin}]))
    faces_at = {}
    for t, corners in enumerate(scene.triangles):
        at = [tuple(np.round(scene.points[c], 9)) for c in corners]
        for i in range(3):
            faces_at.setdefault(frozenset((at[i], at[(i + 1) % 3])), set()).add(int(scene.triangle_face[t]))
    expected = set()
    for faces in faces_at.values():
        ordered = sorted(faces)
        expected |= set(zip(ordered[:-1], ordered[1:]))
    pairs = _face_pairs(scene, np.arange(len(scene.triangles)))
    assert sorted(map(tuple, pairs.tolist())) == sorted(expected)
    assert len(expected) == 2 * 6 * 5 + 1 + 2  # the floor's inner edges, the fin's, the fin on the floor


def test_the_scaling_benchmarks_stage_is_the_scene_it_names(tmp_path):
    """benchmarks.dense's scaling scene at n = 40: 2 (n^2 + 5 (n/5)^2) source triangles, the floor facing up and the
    block's five sides facing out of it, points shared between quads, read without a warning."""
    from benchmarks.dense import scaling_stage

    path = tmp_path / "scaling.usdc"
    triangles = scaling_stage(path, 40)
    scene = read_scene(path)
    assert len(scene.triangles) == triangles == 2 * (40 * 40 + 5 * 8 * 8) and not scene.warnings
    assert len(scene.points) < 1.1 * (41 * 41 + 5 * 9 * 9)  # shared, not one point per corner
    p = scene.points[scene.triangles]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    floor = scene.triangle_face < 40 * 40
    assert np.all(normal[floor, 1] > 0)
    assert np.all(np.einsum("ij,ij->i", normal[~floor], p[~floor].mean(axis=1) - [1.0, 0.2, -1.0]) > 0)


def test_a_plain_patch_beside_clusters_draws_the_rays_it_draws_without_them(tmp_path):
    """clusters.build_patches patches the faces outside clusters as a scene of their own; their seed keys are
    still the whole scene's (prim path, triangle in its mesh, sub-triangle): a floor face refined out of its
    cluster into one patch per triangle has the key, face and corners of that triangle's patch in a bake
    without clusters, and no plain patch shares its key (its random stream) with a cluster."""
    path = contact_stage(tmp_path / "contact.usda", 80, triangles_by_block=True)
    scene = read_scene(path)
    settings = BakeSettings(patch_size=0.1)
    centroid = face_centroids(scene)
    floor = np.abs(centroid[:, 1]) < 1e-9
    by_block = floor & _near_block(scene)
    clustered = _make_patches(scene, settings, 0.1, np.where(by_block, 4, 1))[0]
    per_triangle = _make_patches(scene, dataclasses.replace(settings, cluster_cone_deg=None), 0.1, None)[0]
    plain = np.flatnonzero(floor[clustered.face[: clustered.clusters.first_cluster]])
    assert len(plain) > 100
    order = np.argsort(per_triangle.seed_key)
    at = order[np.minimum(np.searchsorted(per_triangle.seed_key[order], clustered.seed_key[plain]), len(order) - 1)]
    np.testing.assert_array_equal(per_triangle.seed_key[at], clustered.seed_key[plain])
    np.testing.assert_array_equal(per_triangle.face[at], clustered.face[plain])
    np.testing.assert_array_equal(
        per_triangle.vertices[per_triangle.corners[at]], clustered.vertices[clustered.corners[plain]]
    )
    assert len(np.unique(clustered.seed_key)) == clustered.count


def _further_pilot(scene, settings, refinement):
    """(the last pilot, a further pilot at ``refinement`` keeping its rows, the same pilot tracing every row, the
    RowReuse between them): pipeline._solve's _Solved each, as pipeline._pilot_refinement makes them."""
    from warprad import pilot_reuse, pipeline
    from warprad.warp_setup import init_warp

    device = init_warp("cpu")
    pipeline.load_kernels(device)
    last = pipeline._solve(scene, settings, device, settings.patch_size, None, pipeline._Timer(), None)
    reused = pipeline._solve(scene, settings, device, settings.patch_size, refinement, pipeline._Timer(), None, last)
    full = pipeline._solve(scene, settings, device, settings.patch_size, refinement, pipeline._Timer(), None)
    reuse = pilot_reuse.row_reuse(
        scene,
        last.patches,
        last.ray_scene.member_cdf,
        last.transport.plan,
        full.patches,
        full.ray_scene.member_cdf,
        full.transport.plan,
    )
    return last, reused, full, reuse


@pytest.mark.parametrize("double_sided", [False, True])
def test_a_further_pilot_keeps_the_last_pilots_rows_and_traces_the_split_clusters_rows(tmp_path, double_sided):
    """warprad.pilot_reuse on the contact floor refined round the block (a further pilot: most patches the last
    pilot's), through pipeline._solve. The rows it traces are a full trace's rows bit for bit (form factors,
    fractions, emitter hits, direct coefficients); a kept row is the last pilot's row, its share of each split
    cluster carried onto the cluster's parts by face area (so summed over the parts it is the last pilot's F_ij,
    and its row sum is the last row's); every last-pilot patch's shares sum to 1. doubleSided, a back twin's
    shares go to its parts' twins. Other emitters: no reuse. The floor's faces by the block are triangles (half a
    quad's area): a split cluster's faces differ in area, and those split off alone become plain patches."""
    from warprad import pilot_reuse
    from warprad.sparse import csr_row_index

    path = contact_stage(tmp_path / "contact.usda", 80, triangles_by_block=True)
    if double_sided:
        stage = Usd.Stage.Open(str(path))
        UsdGeom.Mesh(stage.GetPrimAtPath("/World/Floor")).CreateDoubleSidedAttr(True)
        stage.Save()
    scene = read_scene(path)
    settings = BakeSettings(patch_size=0.1, rays_per_patch=32)
    last_pilot, reused, full_pilot, reuse = _further_pilot(scene, settings, np.where(_near_block(scene), 4, 1))
    last, patches = last_pilot.patches, full_pilot.patches
    assert reuse is not None and 0.5 * last.count < len(reuse.kept) < patches.count - 100
    _, key_count = np.unique(last.seed_key, return_counts=True)
    assert np.all(key_count == 1)  # every patch its own stream: a kept row is the same patch
    assert (patches.twin is not None and (patches.twin >= 0).any()) == double_sided

    columns = reuse.columns
    np.testing.assert_allclose(np.asarray(columns.sum(axis=1)).ravel(), 1.0, rtol=1e-12)
    kept_last = reuse.earlier_row[reuse.kept]
    np.testing.assert_array_equal(columns[kept_last].toarray()[np.arange(len(kept_last)), reuse.kept], 1.0)
    owner = np.zeros(patches.count, dtype=np.int64)  # the last-pilot patch each patch is (a part of)
    entry_row = csr_row_index(columns.indptr)
    owner[columns.indices] = entry_row
    assert np.bincount(columns.indices, minlength=patches.count).max() == 1  # each patch of one last patch
    split = np.setdiff1d(np.arange(last.count), kept_last)
    assert (np.diff(columns.indptr)[split] >= 2).sum() > 20  # split into parts (the others: the same patch anew)
    # A split cluster's share of each part: the part's faces' area over the cluster's.
    np.testing.assert_allclose(columns.data, patches.area[columns.indices] / last.area[entry_row], rtol=1e-9)
    if double_sided:
        front = split[(last.twin[split] > split)]
        np.testing.assert_array_equal(
            np.sort(patches.twin[columns[front].indices]), np.sort(columns[last.twin[front]].indices)
        )

    ff, full, last_ff = reused.form_factors, full_pilot.form_factors, last_pilot.form_factors
    dense, dense_full = _dense(ff), _dense(full)
    np.testing.assert_array_equal(dense[reuse.traced], dense_full[reuse.traced])
    for name in ("escaped", "blocked", "covered"):
        np.testing.assert_array_equal(getattr(ff, name)[reuse.traced], getattr(full, name)[reuse.traced])
        np.testing.assert_array_equal(getattr(ff, name)[reuse.kept], getattr(last_ff, name)[kept_last])
    traced_hits = np.isin(ff.emitter_hits.row, reuse.traced)
    full_traced_hits = np.isin(full.emitter_hits.row, reuse.traced)
    for name in ("row", "patch", "coefficient", "geometry"):
        np.testing.assert_array_equal(
            getattr(ff.emitter_hits, name)[traced_hits], getattr(full.emitter_hits, name)[full_traced_hits]
        )
    assert np.all(np.diff(ff.emitter_hits.row) >= 0) and (~traced_hits).sum() > 0
    d, d_full, d_last = (_dense_direct(s.transport.direct) for s in (reused, full_pilot, last_pilot))
    np.testing.assert_array_equal(d[reuse.traced], d_full[reuse.traced])
    np.testing.assert_array_equal(d[reuse.kept], d_last[kept_last])
    # A kept row is the last pilot's, carried: summed over each last patch's parts, the last row.
    carried = np.zeros((len(reuse.kept), last.count))
    np.add.at(carried, (slice(None), owner), dense[reuse.kept])
    np.testing.assert_allclose(carried, _dense(last_ff)[kept_last], rtol=1e-6, atol=1e-9)

    no_plan = pilot_reuse.row_reuse(
        scene,
        last,
        last_pilot.ray_scene.member_cdf,
        None,
        patches,
        full_pilot.ray_scene.member_cdf,
        reused.transport.plan,
    )
    assert no_plan is None


def test_a_further_pilot_with_kept_rows_finds_the_steps_a_full_trace_finds(tmp_path):
    """The pilot's approximation (warprad.pilot_reuse: a kept row receives a split cluster's parts by area share)
    leaves its judgement alone: on the contact floor refined round the block, the faces it finds steep are those
    a pilot tracing every row finds, and its patch radiosity is that pilot's within 0.2 % RMS and 2 % at most
    over the lit patches (measured 0.016 % and 0.44 %; the same rays give both, and the patches' own sampling
    noise at 32 rays is ~10 %)."""
    from warprad import pipeline

    scene = read_scene(contact_stage(tmp_path / "contact.usda", 80))
    settings = BakeSettings(patch_size=0.1, rays_per_patch=32)
    last, reused, full, reuse = _further_pilot(scene, settings, np.where(_near_block(scene), 4, 1))
    assert reuse is not None and len(reuse.kept) > 0.5 * last.patches.count
    steep = {
        name: pipeline._steep_faces(scene, s, settings.refine_threshold)
        for name, s in (("reuse", reused), ("full", full))
    }
    assert steep["full"].sum() > 50
    np.testing.assert_array_equal(steep["reuse"], steep["full"])
    lit = ~np.any(full.patch_emission > 0, axis=1) & (full.patch_radiosity[:, 0] > 0)  # not buried, not a lamp
    b_reuse, b_full = reused.patch_radiosity[lit, 0], full.patch_radiosity[lit, 0]
    assert np.sqrt(np.mean((b_reuse / b_full - 1) ** 2)) < 0.002 and np.abs(b_reuse / b_full - 1).max() < 0.02
    assert not np.array_equal(b_reuse, b_full)  # kept rows: not a full trace


def test_a_further_pilot_keeps_the_last_pilots_sun_and_dome_light_of_its_kept_rows(tmp_path):
    """Under a sun and a textured dome, a further pilot's light from outside (warprad.pilot_reuse.per_light_rows:
    the kept rows the last pilot's, the split clusters' parts traced) is a full pass's over its patches, bit for
    bit: a kept patch casts the same shadow and sky rays against the same surface (the regions are the scene's)."""
    from pxr import Sdf, UsdLux

    path, on_edge, lit_side = sun_edge_stage(tmp_path / "sun_edge.usda", 40)
    half_sky = np.full((32, 64, 3), 0.5, np.float32)
    half_sky[:16] = 2.0  # the upper hemisphere brighter
    stage = Usd.Stage.Open(str(path))
    dome = UsdLux.DomeLight.Define(stage, "/World/Sky")
    dome.CreateTextureFileAttr(Sdf.AssetPath(str(write_image(tmp_path / "half.exr", half_sky))))
    dome.CreateTextureFormatAttr("latlong")
    stage.Save()
    scene = read_scene(path)
    assert len(scene.distant_lights) == 1 and len(scene.textured_domes) == 1
    settings = BakeSettings(patch_size=0.1, rays_per_patch=32, dome_rays_per_patch=16)
    near_edge = np.abs((face_centroids(scene) - on_edge) @ lit_side) < 0.1
    last, reused, full, reuse = _further_pilot(scene, settings, np.where(near_edge, 4, 1))
    assert reuse is not None and len(reuse.kept) > 0.5 * last.patches.count and len(reuse.traced) > 20
    suns, full_suns = reused.transport.sun_exposures, full.transport.sun_exposures
    domes, full_domes = reused.transport.dome_light, full.transport.dome_light
    assert 0 < np.count_nonzero(full_suns[0][0]) < full.patches.count  # lit and shaded patches
    assert np.count_nonzero(full_domes[0][0][:, 0]) > 0.5 * full.patches.count  # the sky seen (not under the plate)
    for carried, whole in ((suns, full_suns), (domes, full_domes)):
        for carried_light, full_light in zip(carried, whole, strict=True):
            for carried_part, full_part in zip(carried_light, full_light, strict=True):
                np.testing.assert_array_equal(carried_part, full_part)
    assert not np.array_equal(reused.form_factors.values, full.form_factors.values)  # the rows were kept


def _dense(ff):
    """(n, n) F of a FormFactors."""
    import scipy.sparse

    return scipy.sparse.csr_matrix((ff.values, ff.indices, ff.indptr), shape=(ff.count, ff.count)).toarray()


def _dense_direct(c):
    """(n, groups, 4) the direct coefficients' sums, per row and emitter group."""
    from warprad.sparse import csr_row_index

    n, groups = len(c.indptr) - 1, int(c.group.max()) + 1 if len(c.group) else 1
    out = np.zeros((n, groups, 4))
    row = csr_row_index(c.indptr)
    for k, name in enumerate(("light", "light_square", "hemisphere", "hemisphere_square")):
        out[row, c.group, k] = getattr(c, name)
    return out


def test_the_memory_estimate_follows_the_refinement_into_clusters(tmp_path):
    """preflight's patch count after a refinement that split clusters down to single faces (factor 4 and more on
    the 12.5 mm contact floor) is an upper bound within 2x of the patches made: a refined clustered face shrinks
    its cluster, it is not cut k x factor times (which estimated 35 GB for a 1 M-triangle floor). On this stage of
    quads no face is meshed anew (warprad.polygons), so the estimate is the count made, unrefined and refined."""
    from warprad import pipeline, preflight
    from warprad.warp_setup import init_warp

    path = contact_stage(tmp_path / "contact.usda", 160)
    settings = BakeSettings(patch_size=0.1)
    scene = read_scene(path)
    refinement = pipeline._pilot_refinement(scene, settings, init_warp("cpu"), 0.1)
    assert refinement is not None and refinement.max() >= 4
    face_cluster, plain = pipeline._clusters_and_plain_refinement(scene, settings, 0.1, refinement)
    estimate = preflight.patch_count(scene, 0.1, plain, face_cluster)
    made = _make_patches(scene, settings, 0.1, refinement)[0].count
    assert made <= estimate <= 2 * made
    assert estimate == made
    unrefined = pipeline._face_clusters(scene, settings, 0.1)
    assert preflight.patch_count(scene, 0.1, None, unrefined) == _make_patches(scene, settings, 0.1, None)[0].count


def test_reclustering_after_a_refinement_splits_only_what_changed_and_equals_a_fresh_call(dense_boxes, monkeypatch):
    """cluster_faces on the 10 mm box (19,743 faces) at a sequence of refinements (none; a band of faces x 2, as a
    pilot refines the faces of a shadow edge; part of it x 4; a random pattern of 1, 2 and 4; none again): each call
    after the first re-splits only the initial components whose faces or factors changed (fewer faces than a fresh
    call splits), yet equals a fresh call bit for bit, clusters numbered by their lowest face."""
    from warprad import clusters

    path, _ = dense_boxes["quads10mm"]
    scene = read_scene(path)
    patch_size = BakeSettings().patch_size_rel * scene.diagonal()
    centroid = face_centroids(scene)
    lo, hi = scene.bounds()
    x = (centroid[:, 0] - lo[0]) / (hi[0] - lo[0])
    band = np.where((x > 0.4) & (x < 0.5), 2.0, 1.0)
    deeper = np.where((x > 0.42) & (x < 0.45), 4.0, band)
    rng = np.random.default_rng(5)
    random = rng.choice([1.0, 2.0, 4.0], size=scene.face_count, p=[0.85, 0.1, 0.05])
    split_sizes = []
    split_rounds = clusters._split_rounds
    monkeypatch.setattr(
        clusters, "_split_rounds", lambda labels, *rest: split_sizes.append(len(labels)) or split_rounds(labels, *rest)
    )
    clusters._last_partition.clear()
    # Share of a fresh call's split faces each call after the first may re-split: the band's and the deeper
    # part's components are a tenth of the faces or fewer (measured 8.5 % and 1.7 %); the random pattern, 15 %
    # of the faces scattered, touches half the components (measured 53 %), and so does the return to none.
    for refinement, share in ((None, 1.0), (band, 0.2), (deeper, 0.2), (random, 0.8), (None, 0.8)):
        split_sizes.clear()
        incremental, _ = cluster_faces(scene, patch_size, face_refinement=refinement)
        incremental_split = sum(split_sizes)
        clusters._last_partition.clear()
        split_sizes.clear()
        fresh, _ = cluster_faces(scene, patch_size, face_refinement=refinement)
        np.testing.assert_array_equal(incremental, fresh)
        assert split_sizes[0] >= (fresh >= 0).sum() and fresh.max() > 1000  # a fresh call splits every clustered face
        assert incremental_split <= share * split_sizes[0], (incremental_split, split_sizes[0])
        first_face = np.full(fresh.max() + 1, scene.face_count)
        np.minimum.at(first_face, fresh[fresh >= 0], np.flatnonzero(fresh >= 0))
        assert np.all(np.diff(first_face) > 0)  # canonical: cluster k + 1's lowest face above cluster k's


def _v_faces(height=0.05, alpha_deg=4.5, beta_deg=4.5):
    """Three faces meeting in a shallow valley along x = 0.41 (0.05 m above the floor, in one clustering cell at
    patch size 0.1): A (x 0.40-0.41, tilted alpha, a pentagon with a vertex at the middle of its right edge) and
    B, C (x 0.41-0.44, z halves, tilted beta the other way). All three break the 12-degree cone (A, a quarter
    of the area, 6.75 degrees off their mean), which splits off A alone; A with C alone is within it (5.4)."""
    ya = (0.41 - 0.40) * math.tan(math.radians(alpha_deg))
    yb = (0.44 - 0.41) * math.tan(math.radians(beta_deg))
    h = height
    a = [(0.40, h + ya, 0.40), (0.40, h + ya, 0.44), (0.41, h, 0.44), (0.41, h, 0.42), (0.41, h, 0.40)]
    b = [(0.41, h, 0.40), (0.41, h, 0.42), (0.44, h + yb, 0.42), (0.44, h + yb, 0.40)]
    c = [(0.41, h, 0.42), (0.41, h, 0.44), (0.44, h + yb, 0.44), (0.44, h + yb, 0.42)]
    return [a, b, c]


def test_a_further_pilot_keeps_its_rows_where_a_face_alone_joins_a_cluster(tmp_path):
    """A face no cluster takes at one refinement can join one at the next: the cone split A off B and C, and
    with B refined (and so apart) A and C make a cluster. A further pilot still keeps the last pilot's rows
    (without this, no reuse: the usd-wg Open Chess Set under a sky traced every row of every further pilot,
    17 s each instead of 1.3-1.8): the column of each of A's last plain patches goes whole to the cluster holding
    A now, every last-pilot patch's shares sum to 1, and the pilot finds the steps (9 faces) and the radiosity a
    pilot tracing every row finds (within the contact floor's 0.2 % RMS and 2 %; measured equal: it traces 2
    of 3,210 rows, and the 4 cm valley is small for the kept rows' 32 rays)."""
    from warprad import pipeline

    floor = grid_quads((0, 0, 0), (2, 0, 0), (0, 0, 2), 40, 40)
    floor = [q[::-1] for q in floor]  # facing up
    lamp = [[(0.35, 1.0, 0.35), (0.45, 1.0, 0.35), (0.45, 1.0, 0.45), (0.35, 1.0, 0.45)]]  # facing down
    path = author_stage(
        tmp_path / "valley.usda",
        [
            {"name": "Floor", "faces": floor, "diffuse": (0.5,) * 3},
            {"name": "Valley", "faces": _v_faces(), "diffuse": (0.5,) * 3, "shared_points": True},
            {"name": "Lamp", "faces": lamp, "emissive": (100,) * 3, "diffuse": (0,) * 3},
        ],
    )
    scene = read_scene(path)
    valley = next(m for m in scene.meshes if m.prim_path.endswith("Valley"))
    a, b, c = valley.first_face + np.arange(3)
    unrefined, _ = cluster_faces(scene, 0.1, CONE_DEG)
    assert unrefined[a] < 0 <= unrefined[b] == unrefined[c]
    refinement = np.ones(scene.face_count, dtype=np.int64)
    refinement[b] = 2
    settings = BakeSettings(patch_size=0.1, rays_per_patch=32)
    last, reused, full, reuse = _further_pilot(scene, settings, refinement)
    holder = full.patches.clusters.face_patch
    assert holder[a] >= 0 and holder[a] == holder[c] != holder[b]
    assert reuse is not None and len(reuse.kept) > 0.9 * last.patches.count
    columns = reuse.columns
    np.testing.assert_allclose(np.asarray(columns.sum(axis=1)).ravel(), 1.0, rtol=1e-12)
    a_patches = np.flatnonzero(last.patches.face == a)
    assert len(a_patches) == 3  # one per triangle of the pentagon: plain
    np.testing.assert_array_equal(columns[a_patches].toarray()[:, holder[a]], 1.0)
    steep = [pipeline._steep_faces(scene, s, settings.refine_threshold) for s in (reused, full)]
    assert steep[1].sum() > 0
    np.testing.assert_array_equal(steep[0], steep[1])
    lit = ~np.any(full.patch_emission > 0, axis=1) & (full.patch_radiosity[:, 0] > 0)
    ratio = reused.patch_radiosity[lit, 0] / full.patch_radiosity[lit, 0]
    assert np.sqrt(np.mean((ratio - 1) ** 2)) < 0.002 and np.abs(ratio - 1).max() < 0.02
    assert np.sqrt(np.mean((ratio - 1) ** 2)) < 0.002 and np.abs(ratio - 1).max() < 0.02
