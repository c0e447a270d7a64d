"""Large convex n-gons are meshed anew (warprad.polygons): well-shaped patches that tile the face exactly."""

import math

import numpy as np
import pytest
from conftest import author_stage, power_received

from warprad.patches import make_patches
from warprad.polygons import LATTICE_SPACING, boundary_loop
from warprad.usd_in import read_scene

RING = [(math.cos(2 * math.pi * k / 128), math.sin(2 * math.pi * k / 128), 0.0) for k in range(128)]
DISK_AREA = 0.5 * 128 * math.sin(2 * math.pi / 128)  # the inscribed 128-gon's


def smallest_angles_deg(pos):
    out = []
    for k in range(3):
        a, b = pos[:, (k + 1) % 3] - pos[:, k], pos[:, (k + 2) % 3] - pos[:, k]
        cos = (a * b).sum(axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        out.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return np.min(out, axis=0)


@pytest.fixture(scope="module")
def disk(tmp_path_factory):
    path = author_stage(
        tmp_path_factory.mktemp("disk") / "disk.usda", [{"name": "Disk", "faces": [RING], "diffuse": (0.5,) * 3}]
    )
    scene = read_scene(path)
    return scene, make_patches(scene, 0.1)


def test_disk_patches_tile_the_polygon_with_well_shaped_triangles(disk):
    scene, p = disk
    pos = p.vertices[p.corners]
    edges = np.linalg.norm(pos - np.roll(pos, 1, axis=1), axis=2)
    # A fan of 126 slivers, each cut k x k = 20 x 20 times, would be 50,400 patches.
    assert p.count < 0.05 * 126 * 20 * 20
    assert p.count == pytest.approx(DISK_AREA / (0.25 * (LATTICE_SPACING * 0.1) ** 2 * math.sqrt(3)), rel=0.15)
    assert p.area.sum() == pytest.approx(scene_area(scene), rel=1e-12)  # USD's float32 points: not quite DISK_AREA
    assert edges.max() <= 1.25 * p.patch_size
    assert smallest_angles_deg(pos).min() > 15.0
    np.testing.assert_allclose(p.normal, np.tile([0.0, 0.0, 1.0], (p.count, 1)), atol=1e-12)  # front side kept


def test_corner_weights_on_the_source_triangle_rebuild_the_patch_corners(disk):
    """What UVs, normals and textures are interpolated with: affine on the plane, so exact."""
    scene, p = disk
    rebuilt = np.einsum("nck,nkd->ncd", p.bary, scene.points[scene.triangles[p.triangle]])
    np.testing.assert_allclose(rebuilt, p.vertices[p.corners], atol=1e-12)
    assert p.bary.mean(axis=1).min() > -1e-9  # the centroid lies in its source triangle


def test_every_polygon_corner_is_a_patch_vertex_on_its_scene_point(disk):
    scene, p = disk
    mapped = p.vertex_source_point >= 0
    np.testing.assert_array_equal(np.sort(p.vertex_source_point[mapped]), np.arange(128))
    np.testing.assert_allclose(p.vertices[mapped], scene.points[p.vertex_source_point[mapped]], atol=1e-12)


def test_seed_keys_stay_distinct(disk):
    _, p = disk
    assert len(np.unique(p.seed_key)) == p.count


def test_refinement_halves_the_spacing(disk):
    scene, p = disk
    finer = make_patches(scene, 0.1, face_refinement=np.array([2]))
    assert 3.5 < finer.count / p.count < 4.5


def test_boundary_loop_of_a_fan_is_the_polygon_in_order():
    fan = np.array([[0, k, k + 1] for k in range(1, 7)])
    np.testing.assert_array_equal(boundary_loop(fan), np.arange(8))
    assert boundary_loop(np.array([[0, 1, 2], [0, 3, 4]])) is None  # two triangles touching at a corner


def grid_count(corners, patch_size):
    """Patches of the k x k grid on a fan-triangulated face: (corners - 2) k^2, k from its longest edge."""
    c = np.asarray(corners, dtype=float)
    longest = max(np.linalg.norm(c[i] - c[j]) for i in range(len(c)) for j in (0, i - 1))
    return (len(c) - 2) * math.ceil(longest / patch_size - 1e-9) ** 2


@pytest.mark.parametrize(
    "corners, why",
    [
        (
            [(0, 0, 0), (2, 0, 0), (2, 1, 0), (1, 1, 0), (1, 2, 0), (0, 2, 0)],
            "an L: its ears are compact, the grid as economical",
        ),
        ([(0, 0, 0), (2, 0, 0), (2.5, 1, 0.4), (2, 2, 0), (0, 2, 0)], "not flat"),
        ([(0, 0, 0), (0.04, 0, 0), (0.05, 0.02, 0), (0.04, 0.04, 0), (0, 0.04, 0)], "smaller than one patch"),
        ([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], "a square: the grid is as economical"),
        ([(0, 0, 0), (2, 0, 0), (2, 1, 0), (0, 1, 0)], "2:1, as the Cornell box's block sides"),
    ],
)
def test_other_faces_keep_the_grid(tmp_path, corners, why):
    scene = read_scene(
        author_stage(tmp_path / "face.usda", [{"name": "Face", "faces": [corners], "diffuse": (0.5,) * 3}])
    )
    p = make_patches(scene, 0.1)
    assert p.count == grid_count(corners, 0.1), why
    assert p.area.sum() == pytest.approx(scene_area(scene), rel=1e-9)


def test_a_long_strip_is_remeshed(tmp_path):
    """10 x 0.5: the grid's k follows the long edge, so it would make 20 times the patches."""
    corners = [(0, 0, 0), (10, 0, 0), (10, 0.5, 0), (0, 0.5, 0)]
    scene = read_scene(
        author_stage(tmp_path / "strip.usda", [{"name": "Strip", "faces": [corners], "diffuse": (0.5,) * 3}])
    )
    p = make_patches(scene, 0.1)
    pos = p.vertices[p.corners]
    assert p.count < 0.15 * grid_count(corners, 0.1)
    assert p.area.sum() == pytest.approx(scene_area(scene), rel=1e-12)
    assert np.linalg.norm(pos - np.roll(pos, 1, axis=1), axis=2).max() <= 1.25 * 0.1
    assert smallest_angles_deg(pos).min() > 15.0


def scene_area(scene):
    a, b, c = (scene.points[scene.triangles[:, k]] for k in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()


def test_lattice_rows_find_exactly_the_points_clear_of_every_edge():
    """The per-row intervals against a brute-force test of every lattice point on every edge."""
    from warprad.polygons import CLEARANCE, _lattice_inside

    rng = np.random.default_rng(5)
    angles = np.sort(rng.uniform(0, 2 * np.pi, 9))
    polygon = np.stack([np.cos(angles) * 2.0, np.sin(angles) * 1.3], axis=1)  # convex, counter-clockwise
    spacing = 0.17
    found = _lattice_inside(polygon, spacing)
    y = np.arange(polygon[:, 1].min(), polygon[:, 1].max() + spacing, spacing * np.sqrt(3) / 2)
    x = polygon[:, 0].min() + spacing * np.arange(-2, 40)
    grid = np.array([(xi + 0.5 * spacing * (r % 2), yr) for r, yr in enumerate(y) for xi in x])
    a, b = polygon, np.roll(polygon, -1, axis=0)
    edge = b - a
    left = edge[None, :, 0] * (grid[:, None, 1] - a[None, :, 1]) - edge[None, :, 1] * (grid[:, None, 0] - a[None, :, 0])
    expected = grid[np.all(left / np.linalg.norm(edge, axis=1) >= CLEARANCE * spacing, axis=1)]
    assert len(found) == len(expected) > 50
    np.testing.assert_allclose(found[np.lexsort(found.T)], expected[np.lexsort(expected.T)], atol=1e-12)


@pytest.mark.parametrize("orientation, front", [("rightHanded", 1.0), ("leftHanded", -1.0)])
def test_remeshed_double_sided_disk_keeps_winding_and_twins(tmp_path, orientation, front):
    from pxr import Usd, UsdGeom

    path = author_stage(
        tmp_path / "disk.usda", [{"name": "Disk", "faces": [RING], "diffuse": (0.5,) * 3, "orientation": orientation}]
    )
    stage = Usd.Stage.Open(str(path))
    UsdGeom.Mesh(stage.GetPrimAtPath("/World/Disk")).CreateDoubleSidedAttr(True)
    stage.Save()
    scene = read_scene(path)
    p = make_patches(scene, 0.1)
    sides = p.twin >= 0
    assert sides.all() and np.array_equal(p.twin[p.twin], np.arange(p.count))
    half = p.count // 2
    np.testing.assert_allclose(p.normal[:half, 2], front)  # the side the authored winding faces
    np.testing.assert_allclose(p.normal[half:, 2], -front)
    assert p.area[:half].sum() == pytest.approx(scene_area(scene), rel=1e-12)


# A comb: a 0.3 spine and three 0.3-wide teeth, 3 long. Ear-clipped, its teeth become long
# slivers, which the k x k grid would cut into ~2000 needles at a 0.25 patch size.
COMB = [
    (0, 0, 0),
    (3.3, 0, 0),
    (3.3, 3, 0),
    (3.0, 3, 0),
    (3.0, 0.3, 0),
    (2.0, 0.3, 0),
    (2.0, 3, 0),
    (1.7, 3, 0),
    (1.7, 0.3, 0),
    (0.3, 0.3, 0),
    (0.3, 3, 0),
    (0, 3, 0),
]
COMB_PIECES = [[(0, 0, 0), (3.3, 0, 0), (3.3, 0.3, 0), (0, 0.3, 0)]] + [
    [(x, 0.3, 0), (x + 0.3, 0.3, 0), (x + 0.3, 3, 0), (x, 3, 0)] for x in (0.0, 1.7, 3.0)
]


def test_a_concave_comb_gets_the_lattice_inside_it_only(tmp_path):
    from warprad.polygons import _inside

    scene = read_scene(author_stage(tmp_path / "comb.usda", [{"name": "Comb", "faces": [COMB], "diffuse": (0.5,) * 3}]))
    p = make_patches(scene, 0.25)
    pos = p.vertices[p.corners]
    assert p.count < 0.2 * 1960  # the grid over the ears: 1960 patches, edge aspect up to 25
    assert p.area.sum() == pytest.approx(scene_area(scene), rel=1e-9)  # tiles the comb: nothing over the gaps
    assert np.all(_inside(pos.mean(axis=1)[:, :2], np.asarray(COMB)[:, :2]))
    assert np.linalg.norm(pos - np.roll(pos, 1, axis=1), axis=2).max() <= 1.4 * 0.25
    assert smallest_angles_deg(pos).min() > 10.0
    rebuilt = np.einsum("nck,nkd->ncd", p.bary, scene.points[scene.triangles[p.triangle]])
    np.testing.assert_allclose(rebuilt, pos, atol=1e-9)  # UVs and textures interpolate as on the ears


def test_a_concave_comb_bakes_like_its_rectangles(tmp_path):
    light = {
        "name": "Light",
        "faces": [[(0, 0, 1), (0, 3, 1), (3.3, 3, 1), (3.3, 0, 1)]],
        "diffuse": (0, 0, 0),
        "emissive": (1, 1, 1),
    }
    one, pieces = power_received(tmp_path, {"one": [COMB], "pieces": COMB_PIECES}, light)
    assert one == pytest.approx(pieces, rel=2e-3)


def test_a_concave_face_whose_lattice_does_not_tile_it_keeps_the_grid(tmp_path, monkeypatch):
    from warprad import polygons

    monkeypatch.setattr(
        polygons, "_inside_only", lambda points2, triangles, corners2: None
    )  # as if a triangle straddled an edge
    scene = read_scene(author_stage(tmp_path / "comb.usda", [{"name": "Comb", "faces": [COMB], "diffuse": (0.5,) * 3}]))
    p = make_patches(scene, 0.25)
    assert p.count == 1960
    assert p.area.sum() == pytest.approx(scene_area(scene), rel=1e-9)


def test_inside_only_refuses_triangles_that_straddle_the_boundary():
    from warprad.polygons import _inside_only

    square = np.array([(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)])
    points = np.concatenate([square, [(1.5, 0.5)]])
    halves = np.array([[0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(
        _inside_only(points, np.concatenate([halves, [[1, 4, 2]]]), square), halves
    )  # outside: dropped
    assert _inside_only(points, np.array([[0, 1, 2], [0, 4, 3]]), square) is None  # centroid inside, reaching out
