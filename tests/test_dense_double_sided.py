"""doubleSided dense meshes cluster (warprad.clusters): twins, per-side values, and the numbers they give."""

from dataclasses import replace

import numpy as np
import pytest
from conftest import author_stage, grid_quads, parallel_rectangles_ff
from pxr import Usd, UsdGeom
from test_dense import hit_patches

import warprad
from warprad.clusters import cluster_faces
from warprad.pipeline import _make_patches
from warprad.settings import BakeSettings
from warprad.usd_in import read_scene


def set_double_sided(path, *prims):
    stage = Usd.Stage.Open(str(path))
    for prim in prims:
        UsdGeom.Mesh(stage.GetPrimAtPath(prim)).CreateDoubleSidedAttr(True)
    stage.Save()
    return path


def floor_stage(path, n, double_sided):
    """A 1 m floor of n x n quads (y up), a 0.4 m lamp 0.5 m above its middle facing down."""
    lamp = [[(0.3, 0.5, -0.3), (0.3, 0.5, -0.7), (0.7, 0.5, -0.7), (0.7, 0.5, -0.3)]]
    author_stage(
        path,
        [
            {"name": "Floor", "faces": grid_quads((0, 0, 0), (1, 0, 0), (0, 0, -1), n, n), "diffuse": (0.5,) * 3},
            {"name": "Lamp", "faces": lamp, "diffuse": (0,) * 3, "emissive": (1,) * 3},
        ],
    )
    return set_double_sided(path, "/World/Floor") if double_sided else path


def triangle_areas(scene):
    p = scene.points[scene.triangles]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)


def test_a_dense_double_sided_floor_clusters_as_the_single_sided_one_with_a_twin_each(tmp_path):
    """64 x 64 quads (15.6 mm) at a 0.1 m patch size: the doubleSided floor's faces form the single-sided floor's
    clusters exactly, each with a back twin: twice the patches. Every source triangle lies in exactly one front
    patch; the fronts' areas and the backs' areas each sum to the mesh's; a twin is its front reversed (normal
    negated, the same members) with its own seed key."""
    single = read_scene(floor_stage(tmp_path / "single.usda", 64, False))
    double = read_scene(floor_stage(tmp_path / "double.usda", 64, True))
    clusters_single, _ = cluster_faces(single, 0.1)
    clusters_double, _ = cluster_faces(double, 0.1)
    np.testing.assert_array_equal(clusters_double, clusters_single)
    one, _, _ = _make_patches(single, BakeSettings(), 0.1, None)
    p, rho, emission = _make_patches(double, BakeSettings(), 0.1, None)
    c = p.clusters
    assert one.count < 0.1 * len(single.triangles)  # the floor clusters
    lamp = int((one.face == 64 * 64).sum())  # the lamp is single-sided: no twins
    assert p.count == 2 * one.count - lamp
    twin = p.twin
    front = np.flatnonzero((twin < 0) | (twin > np.arange(p.count)))
    back = np.flatnonzero((twin >= 0) & (twin < np.arange(p.count)))
    assert len(back) == one.count - lamp and np.all(p.face[back] < 64 * 64)
    np.testing.assert_array_equal(twin[twin[back]], back)
    # The triangle -> patch table, from the fronts' members: each source triangle once, in a front patch; the
    # planar regions locate each clustered triangle to that front patch (a back hit takes its twin).
    owner = np.repeat(np.arange(p.count), np.diff(c.member_start))
    front_rows = np.isin(owner, front)
    table = np.full(len(double.triangles), -1, dtype=np.int64)
    plain = np.setdiff1d(front, np.arange(c.first_cluster, p.count))
    table[p.triangle[plain]] = plain
    table[c.member_source_triangle[front_rows]] = owner[front_rows]
    assert np.all(np.isin(table, front))
    regions = p.ray_regions
    assert regions is not None and len(p.ray_triangles) < 0.01 * len(double.triangles)
    np.testing.assert_array_equal(p.ray_located_patch, table[regions.located_triangle])
    area = triangle_areas(double)
    covered = np.bincount(table, weights=area, minlength=p.count)
    on_floor = front[p.face[front] < 64 * 64]
    np.testing.assert_allclose(covered[on_floor], p.area[on_floor], rtol=1e-9)
    assert p.area[front].sum() == pytest.approx(area.sum(), rel=1e-12)
    assert p.area[back].sum() == pytest.approx(area[double.triangle_face < 64 * 64].sum(), rel=1e-12)
    # Rays at every floor triangle's centroid find its front patch from above and that patch's twin from below.
    floor = np.flatnonzero(double.triangle_face < 64 * 64)
    centroid = double.points[double.triangles[floor]].mean(axis=1)
    up = np.broadcast_to([0.0, 1.0, 0.0], centroid.shape)
    np.testing.assert_array_equal(hit_patches(double, p, centroid, up), table[floor])
    np.testing.assert_array_equal(hit_patches(double, p, centroid, -up), twin[table[floor]])
    # A twin: the front's members and area, its normal negated, its corners reversed, its own seed key.
    for k in back[back >= c.first_cluster][:50]:
        np.testing.assert_array_equal(c.member_source_triangle[owner == k], c.member_source_triangle[owner == twin[k]])
    np.testing.assert_allclose(p.normal[back], -p.normal[twin[back]])
    np.testing.assert_array_equal(p.vertices[p.corners[back]], p.vertices[p.corners[twin[back]]][:, ::-1])
    assert len(np.unique(p.seed_key)) == p.count
    np.testing.assert_array_equal(rho[back], rho[twin[back]])
    np.testing.assert_array_equal(emission[back], emission[twin[back]])


def test_clusters_never_mix_double_sided_and_single_sided_faces(tmp_path):
    """One mesh whose faces are doubleSided in a checkerboard of 75 mm squares (usd_in sets it per mesh; the
    scene's per-face flag allows more): no cluster holds both kinds, though both kinds cluster."""
    n = 40
    scene = read_scene(floor_stage(tmp_path / "floor.usda", n, False))
    i, j = np.divmod(np.arange(n * n), n)
    flag = np.zeros(scene.face_count, dtype=bool)
    flag[: n * n] = ((i // 3) + (j // 3)) % 2 == 1  # 75 mm squares: across the 0.1 m cluster cells
    mixed = replace(scene, face_double_sided=flag)
    cluster, _ = cluster_faces(mixed, 0.2)
    plain, _ = cluster_faces(scene, 0.2)
    for labels in (cluster, plain):
        assert (labels >= 0).sum() > 0.9 * n * n
    kinds = np.zeros((cluster.max() + 1, 2), dtype=np.int64)
    np.add.at(kinds, (cluster[cluster >= 0], flag[cluster >= 0].astype(np.int64)), 1)
    assert np.all((kinds[:, 0] == 0) | (kinds[:, 1] == 0))
    # Without the rule the 0.2 m patch size would join faces across the checkerboard.
    kinds_plain = np.zeros((plain.max() + 1, 2), dtype=np.int64)
    np.add.at(kinds_plain, (plain[plain >= 0], flag[plain >= 0].astype(np.int64)), 1)
    assert np.any((kinds_plain[:, 0] > 0) & (kinds_plain[:, 1] > 0))
    p, _, _ = _make_patches(mixed, BakeSettings(), 0.2, None)
    twinned = np.zeros(scene.face_count, dtype=bool)
    has = p.clusters.face_patch >= 0
    twinned[has] = p.twin[p.clusters.face_patch[has]] >= 0
    np.testing.assert_array_equal(twinned[has], flag[has])


# --- bakes: a sheet under a parallel emitter, a panel lit from one side -------------------------------------


def facing_squares_stage(path, n):
    """A doubleSided unit square of n x n quads at y = 0 facing up (rho 0.5), a black unit square 1 above facing
    down onto it, emitting E = 1; nothing else: the sheet's top sees the emitter, its bottom nothing."""
    sheet = grid_quads((0, 0, 0), (1, 0, 0), (0, 0, -1), n, n)
    emitter = [[(0, 1, 0), (0, 1, -1), (1, 1, -1), (1, 1, 0)]]
    author_stage(
        path,
        [
            {"name": "Sheet", "faces": sheet, "diffuse": (0.5,) * 3},
            {"name": "Emitter", "faces": emitter, "diffuse": (0,) * 3, "emissive": (1,) * 3},
        ],
    )
    return set_double_sided(path, "/World/Sheet")


def side_means(result, faces):
    """(front, back) area-weighted mean B over the patches of ``faces``: a patch is a back where it is its twin's
    later copy (patches._add_back_sides, clusters.build_patches)."""
    p = result.patches
    back = (p.twin >= 0) & (p.twin < np.arange(p.count))
    on = np.isin(p.face, faces) | _cluster_on(p, faces)
    out = []
    for side in (~back, back):
        sel = on & side
        out.append((p.area[sel] * result.patch_radiosity[sel, 0]).sum() / p.area[sel].sum())
    return out


def _cluster_on(p, faces):
    """Clusters (and their twins) holding any of ``faces``; a cluster's ``face`` is its largest member's."""
    on = np.zeros(p.count, dtype=bool)
    if p.clusters is not None:
        fp = p.clusters.face_patch[faces]
        fp = fp[fp >= 0]
        on[fp] = True
        on[p.twin[fp][p.twin[fp] >= 0]] = True
    return on


def panel_stage(path, n):
    """A doubleSided 1 m panel of n x n quads standing at x = 0 (y 0.1 .. 1.1, z -0.5 .. 0.5), its front facing
    -x towards a 0.3 m lamp (E = 10) 1.5 m up at x = -0.6; a 3 m floor (one face) under both: the panel's back
    sees only the floor beyond it, lit past the panel's edges."""
    panel = grid_quads((0, 0.1, -0.5), (0, 0, 1), (0, 1, 0), n, n)  # z x y = -x
    lamp = [[(-0.75, 1.5, -0.15), (-0.45, 1.5, -0.15), (-0.45, 1.5, 0.15), (-0.75, 1.5, 0.15)]]
    floor = [[(-1.5, 0, 1.5), (1.5, 0, 1.5), (1.5, 0, -1.5), (-1.5, 0, -1.5)]]
    author_stage(
        path,
        [
            {"name": "Panel", "faces": panel, "diffuse": (0.6,) * 3},
            {"name": "Lamp", "faces": lamp, "diffuse": (0,) * 3, "emissive": (10,) * 3},
            {"name": "Floor", "faces": floor, "diffuse": (0.5,) * 3},
        ],
    )
    return set_double_sided(path, "/World/Panel")


def panel_regions(result, n, side, cells=4):
    """One side's value (0 front, 1 back) on the panel in cells x cells regions (by y and z), area-weighted over
    its faces: a clustered bake's per-side face values (BakeResult.side_values), else the side's patches."""
    scene = result.scene
    faces = np.arange(n * n)
    i, j = faces % n, faces // n  # along z, along y
    region = (j * cells // n) * cells + i * cells // n
    if result.side_values is not None:
        value = result.side_values[0][side][faces, 0]
    else:
        p = result.patches
        is_back = (p.twin >= 0) & (p.twin < np.arange(p.count))
        chosen = (is_back if side else ~is_back) & (p.face < n * n)
        weight = np.bincount(p.face[chosen], weights=p.area[chosen], minlength=n * n)
        value = np.bincount(p.face[chosen], weights=p.area[chosen] * result.patch_radiosity[chosen, 0], minlength=n * n)
        value = value / weight
    area = np.bincount(scene.triangle_face, weights=triangle_areas(scene), minlength=scene.face_count)[faces]
    return np.bincount(region, weights=area * value, minlength=cells * cells) / np.bincount(
        region, weights=area, minlength=cells * cells
    )


def test_a_double_sided_dense_sheet_under_a_parallel_emitter_reads_howells_factor_on_its_front_only(tmp_path):
    """32 x 32 quads, clustered (about 1,900 sheet patches, both sides, against 4,096 per triangle): the front
    reads rho F E with F Howell's parallel-squares factor (0.19982), by its patches and by its form-factor rows;
    the back receives nothing, exactly; a face reads the mean of its two sides; the energy balances.

    Measured over seeds 0-4: the front within -0.17 % .. +0.27 % of rho F E (one patch per triangle: -0.09 % ..
    +0.12 %), the energy imbalance below 2.3e-4. Tolerance 0.6 %: twice the largest."""
    n = 32
    path = facing_squares_stage(tmp_path / "facing.usda", n)
    r = warprad.bake(path, patch_size=0.1)
    p = r.patches
    sheet = np.arange(n * n)
    assert p.clusters is not None and p.count < 0.7 * (2 * 2 * n * n)
    factor = parallel_rectangles_ff(1, 1, 1)
    front, back = side_means(r, sheet)
    assert front == pytest.approx(0.5 * factor, rel=0.006)
    assert back == 0.0
    # The rows: a front cluster's rays reach the emitter by F, a back twin's never.
    is_back = (p.twin >= 0) & (p.twin < np.arange(p.count))
    on_sheet = _cluster_on(p, sheet) | np.isin(p.face, sheet)
    emitter = np.flatnonzero(p.face == n * n)
    to_emitter = np.asarray(r.form_factors.to_scipy()[:, emitter].sum(axis=1)).reshape(-1)
    fronts, backs = np.flatnonzero(on_sheet & ~is_back), np.flatnonzero(on_sheet & is_back)
    assert (p.area[fronts] * to_emitter[fronts]).sum() / p.area[fronts].sum() == pytest.approx(factor, rel=0.006)
    assert to_emitter[backs].max() == 0.0 and r.patch_radiosity[backs].max() == 0.0
    # A doubleSided face's value is the mean of its sides (today's convention for plain doubleSided patches).
    face_area = np.bincount(r.scene.triangle_face, weights=triangle_areas(r.scene), minlength=r.scene.face_count)
    face_mean = (face_area[sheet] * r.face_radiosity[sheet, 0]).sum() / face_area[sheet].sum()
    assert face_mean == pytest.approx(0.5 * front, rel=1e-3)
    face_sides, point_sides = r.side_values
    assert (
        face_sides[1][sheet].max() == 0.0
        and point_sides[1][r.scene.triangles[r.scene.triangle_face < n * n]].max() == 0.0
    )
    np.testing.assert_allclose(0.5 * (face_sides[0][sheet] + face_sides[1][sheet]), r.face_radiosity[sheet])
    assert abs(r.summary["energy"]["relative_imbalance"]) < 1e-3
    # --refined-mesh writes both sides, each with its own values: the up-facing triangles read the front.
    out = tmp_path / "facing.radiosity.usda"
    r.write(out, refined_mesh=True)
    layer = Usd.Stage.Open(str(out))
    mesh = UsdGeom.Mesh(layer.GetPrimAtPath("/WarpradRefined/World_Sheet"))
    points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    corners = points[np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    values = np.asarray(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("radiosity").Get(), dtype=np.float64)[:, 0]
    up, down = cross[:, 1] > 0, cross[:, 1] < 0
    assert up.sum() == down.sum() == 2 * n * n and values[down].max() == 0.0
    area = 0.5 * np.linalg.norm(cross, axis=1)
    assert (area[up] * values[up]).sum() / area[up].sum() == pytest.approx(front, rel=1e-3)


def test_the_preview_shows_each_side_of_a_double_sided_cluster(tmp_path):
    """The lit sheet from above shows its front's values, from below its back's: black (painting the points'
    both-sides mean would show it half as bright)."""
    import math

    from warprad.preview import render_preview
    from warprad.scene import Camera

    n = 32
    r = warprad.bake(facing_squares_stage(tmp_path / "facing.usda", n), patch_size=0.1)
    tan = math.tan(math.radians(20.0))

    def view(y, forward, result=r):
        up = np.array([0.0, 0.0, -1.0])
        right = np.cross(forward, up)
        camera = Camera(np.array([0.5, y, -0.5]), forward, np.cross(right, forward), right, tan, tan)
        return render_preview(replace(result, scene=replace(r.scene, camera=camera)), resolution=64).astype(float)

    above, below = view(2.5, np.array([0.0, -1.0, 0.0])), view(-1.5, np.array([0.0, 1.0, 0.0]))
    assert above[20:44, 20:44].min() > 50  # the sheet fills the middle of both views
    assert below.max() == 0.0
    # Without the sides the twin would show the points' mean: the view from below does meet the sheet.
    mean_painted = view(-1.5, np.array([0.0, 1.0, 0.0]), replace(r, side_values=None))
    assert np.median(mean_painted[20:44, 20:44]) > 50  # (its plain patches, refined single faces, black)


def test_a_double_sided_dense_panel_lit_from_one_side_reads_each_side_as_one_patch_per_triangle(tmp_path):
    """40 x 40 quads (25 mm): the front, lit by the lamp, and the back, lit only by the floor beyond the panel
    (170 x darker), in 4 x 4 regions each, clustered against one patch per triangle (``cluster_cone_deg=None``).

    Measured over seeds 0-4 against the per-triangle bake at seed 0: front RMS 0.06-0.08 %, max 0.22 %; back
    RMS 3.1-4.1 %, max 10 %, its whole mean within 1.0 % (the back's clusters, 16 x fewer patches than its
    triangles, each see the bright floor through fewer rays: per triangle the back's regions move 0.6-0.8 %
    RMS from seed to seed). Tolerances twice the largest: front RMS 0.2 %; back RMS 8.5 %, mean 2.1 %."""
    n = 40
    path = panel_stage(tmp_path / "panel.usda", n)
    clustered = warprad.bake(path, patch_size=0.1)
    per_triangle = warprad.bake(path, patch_size=0.1, cluster_cone_deg=None)
    assert clustered.patches.clusters is not None and clustered.side_values is not None
    rms = lambda a, b: float(np.sqrt(np.mean((a / b - 1) ** 2)))  # noqa: E731
    front, back = panel_regions(clustered, n, 0), panel_regions(clustered, n, 1)
    front_ref, back_ref = panel_regions(per_triangle, n, 0), panel_regions(per_triangle, n, 1)
    assert back_ref.max() < 0.05 * front_ref.min()  # the back is not the front
    assert rms(front, front_ref) < 0.002
    assert rms(back, back_ref) < 0.085
    assert back.mean() == pytest.approx(back_ref.mean(), rel=0.021)


def test_a_sun_shadow_edge_on_the_back_of_a_double_sided_floor_is_refined_as_on_a_front(tmp_path):
    """tests/test_dense.py's sun edge on a 40 x 40-quad floor turned over (leftHanded) and doubleSided: its front
    faces down into nothing, the edge falls on its back. The pilot finds the step on the back twins (twins are
    compared with the twins of their front's neighbours), so the edge is as sharp as one patch per triangle.

    Measured over seeds 0-4: 10-90 % width 0.805-0.819 faces clustered, 0.813-0.827 per triangle (ratio
    0.982-1.005), RMS against the exact lit fractions 0.019-0.021 for both; unrefined 1.66-1.69 faces, RMS 0.143
    (3,108 patches clustered, 2,380 unrefined, 7,980 per triangle). Tolerances as the front's test: 1.02, 0.025."""
    from test_dense import sun_edge_bakes, sun_edge_stage

    n = 40
    path, on_edge, lit_side = sun_edge_stage(tmp_path / "sun_edge.usda", n)
    stage = Usd.Stage.Open(str(path))
    floor = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Floor"))
    floor.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    floor.CreateDoubleSidedAttr(True)
    stage.Save()
    bakes, width, error, _ = sun_edge_bakes(path, n, on_edge, lit_side)  # a face value: its sides' mean
    clustered = bakes["clustered"]
    fronts = clustered.side_values[0][0][: n * n]
    assert fronts.max() == 0.0  # the lit side is the back
    assert clustered.patches.count < 0.6 * bakes["per triangle"].patches.count
    assert clustered.summary["refined_faces"] > 0
    assert error["per triangle"] < 0.025 and error["clustered"] < 0.025
    assert width["clustered"] <= 1.02 * width["per triangle"]
    assert width["unrefined"] > 1.5 * width["per triangle"] and error["unrefined"] > 0.1


def test_a_twin_reconstructs_its_own_values_as_its_front_does(tmp_path):
    """clusters.source_values on a doubleSided floor with each twin's value twice its front's (random values, three
    channels): the twins' centroids, links and limiter are their fronts', and the reconstruction is linear and
    scale-free in the values, so each side's face and point values are the front's, times two on the back; a face
    reads the mean of its sides."""
    from warprad.clusters import cluster_twins, source_values

    scene = read_scene(floor_stage(tmp_path / "double.usda", 48, True))
    p, _, _ = _make_patches(scene, BakeSettings(), 0.1, None)
    twin = p.twin
    back = (twin >= 0) & (twin < np.arange(p.count))
    assert np.any(cluster_twins(p) >= 0)
    values = np.random.default_rng(7).uniform(0.2, 1.0, (p.count, 3))
    values[back] = 2.0 * values[twin[back]]
    faces, points, _, (face_sides, point_sides) = source_values(scene, p, values, sides=True)
    clustered = p.clusters.face_patch >= 0
    assert clustered.sum() > 0.9 * 48 * 48
    np.testing.assert_allclose(face_sides[1][clustered], 2.0 * face_sides[0][clustered], rtol=1e-9)
    np.testing.assert_allclose(faces[clustered], 1.5 * face_sides[0][clustered], rtol=1e-9)
    on = np.unique(scene.triangles[clustered[scene.triangle_face]])
    np.testing.assert_allclose(point_sides[1][on], 2.0 * point_sides[0][on], rtol=1e-9)
    np.testing.assert_allclose(points[on], 1.5 * point_sides[0][on], rtol=1e-9)
    # The values do vary over a side (the check is not of constants).
    assert np.ptp(face_sides[0][clustered, 0]) > 0.3
