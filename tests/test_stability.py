"""Hard numerical cases: rho -> 1, touching patches, dynamic range, leaks, degenerate input."""

import numpy as np
import pytest
from conftest import (
    author_stage,
    box_faces,
    grid_quads,
    parallel_rectangles_ff,
    perpendicular_rectangles_ff,
    point_polygon_ff,
)

import warprad

SQUARE = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]  # faces +z
EMITTER_ABOVE = [(0, 0, 1), (0, 1, 1), (1, 1, 1), (1, 0, 1)]  # faces -z
TOL_TINY = 0.0012  # seeds 0-4 at TINY_SETTINGS: -0.057 to +0.047 % (tools/measure_spreads.py)


def furnace(tmp_path, rho):
    faces = [q for wall in box_faces() for q in wall]
    return author_stage(
        tmp_path / f"furnace_{rho}.usda",
        [{"name": "Box", "faces": faces, "diffuse": (rho,) * 3, "emissive": (1, 1, 1)}],
    )


@pytest.mark.parametrize("rho", [0.99, 0.999])
def test_furnace_converges_as_rho_approaches_one(tmp_path, rho):
    """At default settings: B = E / (1 - rho) while rows sum to 1, so the error left is the solver's, within its
    reported bound (6.2-6.7e-6 at 0.99, 7.5-8.2e-6 at 0.999 over seeds 0-4), once rho is what the bake reads: USD's
    float32 (0.99 is stored as 0.99000001: 1e-6 of B, all of the 9.6e-7 error seen at 0.99), clamped to MAX_RHO."""
    from warprad.usd_in import MAX_RHO

    result = warprad.bake(furnace(tmp_path, rho))
    exact = 1.0 / (1.0 - min(float(np.float32(rho)), MAX_RHO))
    assert np.abs(result.face_radiosity / exact - 1).max() <= result.solve.relative_error_bound
    assert result.solve.iterations < 100  # the coarse correction, not thousands of sweeps
    assert result.solve.relative_error_bound < 1e-5


def test_plain_gauss_seidel_needs_thousands_of_sweeps_at_rho_0_999(tmp_path):
    """Why the coarse correction is the default: same answer, far fewer sweeps."""
    path = furnace(tmp_path, 0.999)
    fast = warprad.bake(path, patch_size_rel=1 / 4, tolerance=1e-6)
    slow = warprad.bake(path, patch_size_rel=1 / 4, tolerance=1e-6, coarse_correction=False, max_iterations=20000)
    assert slow.solve.iterations > 50 * fast.solve.iterations
    np.testing.assert_allclose(fast.face_radiosity, slow.face_radiosity, rtol=1e-3)


# About twice the largest error over seeds 0-4 at each patch size: 0.36, 0.17, 0.040, 0.020 %
# (tools/measure_spreads.py).
TOL_CORNER = {4: 0.0072, 8: 0.0035, 16: 0.00081, 32: 0.00041}


@pytest.mark.parametrize("patch_size_rel", [1 / 4, 1 / 8, 1 / 16, 1 / 32])
def test_room_corner_converges_under_refinement(tmp_path, patch_size_rel):
    """Patches touching along the shared edge stay finite; every refinement is within TOL_CORNER, which shrinks with
    the patches (the default, 1/24, sits between the last two)."""
    emitter = [(0, 0, 0), (0, 1, 0), (0, 1, 1), (0, 0, 1)]  # x = 0, faces +x, shares the edge x = z = 0
    path = author_stage(
        tmp_path / "corner.usda",
        [
            {"name": "Floor", "faces": [SQUARE], "diffuse": (0.5,) * 3},
            {"name": "Wall", "faces": [emitter], "diffuse": (0, 0, 0), "emissive": (1, 1, 1)},
        ],
    )
    result = warprad.bake(path, patch_size_rel=patch_size_rel)
    assert np.all(np.isfinite(result.form_factors.values))
    np.testing.assert_allclose(
        result.face_radiosity[0, 0],
        0.5 * perpendicular_rectangles_ff(1, 1, 1),
        rtol=TOL_CORNER[round(1 / patch_size_rel)],
    )


def two_squares(tmp_path, name, scale=1.0, offset=(0, 0, 0), meters_per_unit=1.0):
    place = lambda face: [tuple(scale * np.asarray(p, float) + offset) for p in face]  # noqa: E731
    return author_stage(
        tmp_path / name,
        [
            {"name": "Receiver", "faces": [place(SQUARE)], "diffuse": (0.5,) * 3},
            {"name": "Emitter", "faces": [place(EMITTER_ABOVE)], "diffuse": (0, 0, 0), "emissive": (1, 1, 1)},
        ],
        meters_per_unit=meters_per_unit,
    )


def test_far_from_origin_and_in_millimetres_give_the_same_answer(tmp_path):
    metres = warprad.bake(two_squares(tmp_path, "m.usda")).face_radiosity[0, 0]
    far = warprad.bake(two_squares(tmp_path, "far.usda", offset=(1e5, -1e5, 1e5))).face_radiosity[0, 0]
    millimetres = warprad.bake(two_squares(tmp_path, "mm.usda", scale=1000.0, meters_per_unit=0.001)).face_radiosity[
        0, 0
    ]
    assert far == pytest.approx(metres, rel=2e-3)
    assert millimetres == pytest.approx(metres, rel=2e-3)
    assert metres == pytest.approx(0.5 * parallel_rectangles_ff(1, 1, 1), rel=0.0012)  # test_accuracy.TOL_PARALLEL


# One patch per triangle (patch area 5e-7 m^2 under 0.5 m^2), so that the few receiver rows can take many rays.
TINY_SETTINGS = {"patch_size_rel": 1.0, "rays_per_patch": 1 << 16}


def tiny_square_factor(e, n=16):
    """The factor from the square [0, e]^2 (z = 0, facing +z) to the unit square at height 1 above it, by Lambert's
    contour integral at n x n points: the corner's differential factor 0.138532 at e -> 0 (0.138675 at e = 1 mm)."""
    grid = (np.arange(n) + 0.5) / n * e
    return float(np.mean([point_polygon_ff((x, y, 0), (0, 0, 1), EMITTER_ABOVE) for x in grid for y in grid]))


def test_areas_a_million_apart(tmp_path):
    """A 1 mm square under the corner of a 1 m emitter, patch areas 1e6 apart, against the square's own
    factor (at 4096 rays and the default patches it read -0.09 to +0.53 % over seeds 0-4)."""
    e = 1e-3
    path = author_stage(
        tmp_path / "tiny.usda",
        [
            {"name": "Receiver", "faces": [[(0, 0, 0), (e, 0, 0), (e, e, 0), (0, e, 0)]], "diffuse": (0.5,) * 3},
            {"name": "Emitter", "faces": [EMITTER_ABOVE], "diffuse": (0, 0, 0), "emissive": (1, 1, 1)},
        ],
    )
    result = warprad.bake(path, **TINY_SETTINGS)
    assert result.patches.area.max() / result.patches.area.min() > 0.99e6
    assert result.face_radiosity[0, 0] == pytest.approx(0.5 * tiny_square_factor(e), rel=TOL_TINY)


def test_no_light_leaks_through_closed_seams(tmp_path):
    """A lit closed room standing on the ground: nothing gets out through its seams."""
    room = [q for wall in box_faces() for q in wall]
    light = [
        (0.4, 0.4, 0.999),
        (0.4, 0.6, 0.999),
        (0.6, 0.6, 0.999),
        (0.6, 0.4, 0.999),
    ]  # faces -z, just under the roof
    ground = grid_quads((-1, -1, 0), (3, 0, 0), (0, 3, 0), 3, 3)  # z = 0, faces +z, around the room
    del ground[4]  # the room's own floor is there
    path = author_stage(
        tmp_path / "room.usda",
        [
            {"name": "Room", "faces": room, "diffuse": (0.8,) * 3},
            {"name": "Light", "faces": [light], "diffuse": (0, 0, 0), "emissive": (10, 10, 10)},
            {"name": "Ground", "faces": ground, "diffuse": (0.8,) * 3},
        ],
    )
    result = warprad.bake(path)
    assert np.all(result.face_radiosity[result.scene.meshes[2].first_face :] == 0.0)
    assert result.face_radiosity[:6].min() > 0.1
    assert abs(result.summary["energy"]["relative_imbalance"]) < 0.01


def test_block_resting_on_the_floor_shadows_what_it_covers(tmp_path):
    block = [
        [tuple(np.asarray(p) * 0.5 + (0.25, 0.25, 0)) for p in q] for wall in box_faces(inward=False) for q in wall
    ]
    floor = grid_quads((0, 0, 0), (1, 0, 0), (0, 1, 0), 4, 4)
    path = author_stage(
        tmp_path / "block.usda",
        [
            {"name": "Floor", "faces": floor, "diffuse": (0.5,) * 3},
            {"name": "Block", "faces": block, "diffuse": (0.5,) * 3},
            {
                "name": "Emitter",
                "faces": [[(x, y, 2) for x, y, _ in EMITTER_ABOVE]],
                "diffuse": (0, 0, 0),
                "emissive": (1, 1, 1),
            },
        ],
    )
    result = warprad.bake(path)
    covered = [5, 6, 9, 10]  # the floor faces under [0.25, 0.75]^2
    assert np.all(result.face_radiosity[covered] == 0.0)
    assert np.all(np.delete(result.face_radiosity[:16], covered, axis=0) > 0)
    assert abs(result.summary["energy"]["relative_imbalance"]) < 0.01


def test_coplanar_overlapping_faces_keep_the_energy_balance(tmp_path):
    faces = [q for wall in box_faces() for q in wall]
    overlap = [(0.2, 0.2, 0.0), (0.7, 0.2, 0.0), (0.7, 0.7, 0.0), (0.2, 0.7, 0.0)]
    overlap = (
        overlap
        if np.cross(np.subtract(overlap[1], overlap[0]), np.subtract(overlap[2], overlap[0]))[2] > 0
        else overlap[::-1]
    )
    path = author_stage(
        tmp_path / "overlap.usda",
        [
            {"name": "Box", "faces": faces, "diffuse": (0.5,) * 3, "emissive": (1, 1, 1)},
            {"name": "Decal", "faces": [overlap], "diffuse": (0.5,) * 3, "emissive": (1, 1, 1)},
        ],
    )
    result = warprad.bake(path)
    assert np.all(np.isfinite(result.face_radiosity))
    assert abs(result.summary["energy"]["relative_imbalance"]) < 0.01
    np.testing.assert_allclose(result.face_radiosity[:6], 2.0, rtol=0.02)  # still a furnace: E / (1 - rho)


def test_degenerate_geometry_gets_values_and_warnings(tmp_path):
    faces = [
        SQUARE,
        [(0, 0, 0.5), (1, 0, 0.5), (2, 0, 0.5)],  # zero area (collinear)
        [(0, 0, 0.2), (1, 0, 0.2), (1, 1e-7, 0.2)],  # sliver
        [(0, 0, 0.3), (0, 0, 0.3), (1, 0, 0.3), (1, 1, 0.3)],  # duplicate vertex
        [(1, 0, 0), (1, 1, 0), (1, 1, -1)],  # non-manifold: a third face on the square's edge
        [(0, 1, 0.1), (1, 1, 0.1), (1, 0, 0.1), (0, 0, 0.1)],  # flipped: faces down
    ]
    path = author_stage(
        tmp_path / "degenerate.usda",
        [
            {"name": "Mess", "faces": faces, "diffuse": (0.5,) * 3},
            {"name": "Emitter", "faces": [EMITTER_ABOVE], "diffuse": (0, 0, 0), "emissive": (1, 1, 1)},
        ],
    )
    result = warprad.bake(path)
    out = tmp_path / "o.usda"
    result.write(out, tmp_path / "o.png")
    assert result.face_radiosity.shape[0] == len(faces) + 1
    assert np.all(np.isfinite(result.face_radiosity)) and np.all(np.isfinite(result.point_radiosity))
    assert any("zero area" in w for w in result.scene.warnings)
    assert result.face_radiosity[5].max() == 0.0  # the flipped face sees only the square's back
    assert result.face_radiosity[3].max() > 0.05  # the face with a duplicate vertex is lit
    assert "nan" not in out.read_text().lower()


def test_double_sided_surfaces_receive_on_both_sides(tmp_path):
    below = [(0, 0, -1), (1, 0, -1), (1, 1, -1), (0, 1, -1)]  # faces +z, up at the square
    single = author_stage(
        tmp_path / "single.usda",
        [
            {"name": "Sheet", "faces": [SQUARE[::-1]], "diffuse": (0.5,) * 3},  # faces down, away from the emitter
            {"name": "Emitter", "faces": [EMITTER_ABOVE], "diffuse": (0, 0, 0), "emissive": (1, 1, 1)},
            {"name": "Under", "faces": [below], "diffuse": (0.5,) * 3},
        ],
    )
    assert warprad.bake(single).face_radiosity[0, 0] < 1e-3
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(single))
    UsdGeom.Mesh(stage.GetPrimAtPath("/World/Sheet")).CreateDoubleSidedAttr(True)
    double = tmp_path / "double.usda"
    stage.GetRootLayer().Export(str(double))
    result = warprad.bake(double)
    # The lit top reads rho F E, the unlit bottom ~0: the face value is their mean.
    assert result.face_radiosity[0, 0] == pytest.approx(0.5 * 0.5 * parallel_rectangles_ff(1, 1, 1), rel=0.05)
    twin = result.patches.twin
    sheet = np.flatnonzero((result.patches.face == 0) & (twin >= 0))
    up = sheet[result.patches.normal[sheet, 2] > 0]
    assert np.all(result.patch_radiosity[up, 0] > 0) and np.all(result.patch_radiosity[twin[up], 0] == 0)
    assert result.face_radiosity[2, 0] == 0.0  # the sheet is still opaque
    assert abs(result.summary["energy"]["relative_imbalance"]) < 0.01


def test_open_scene_reports_the_escaping_energy(tmp_path):
    result = warprad.bake(two_squares(tmp_path, "open.usda"))
    energy = result.summary["energy"]
    assert energy["escaped"] > 0.5 * energy["emitted"]
    total = energy["absorbed"] + energy["escaped"] + energy["blocked"]
    assert total == pytest.approx(energy["emitted"], rel=0.01)


def test_b_is_never_below_e(tmp_path):
    result = warprad.bake(furnace(tmp_path, 0.5))
    assert np.all(result.patch_radiosity >= 1.0 - 1e-12)


def test_float64_accumulation_is_what_reaches_tolerance_at_rho_0_999(tmp_path):
    """float32 sums stall: rounding of B ~ 6e-8 B is amplified by 1 / (1 - rho) = 1000."""
    path = furnace(tmp_path, 0.999)
    exact = 1.0 / (1.0 - 0.999)
    double = warprad.bake(path, patch_size_rel=1 / 8, tolerance=1e-5)
    assert np.abs(double.face_radiosity / exact - 1).max() < 1e-6
    with pytest.raises(warprad.WarpradError, match="did not converge"):
        warprad.bake(path, patch_size_rel=1 / 8, tolerance=1e-5, solver_precision="float32", max_iterations=200)
    single = warprad.bake(path, patch_size_rel=1 / 8, tolerance=1e-2, solver_precision="float32")
    assert np.abs(single.face_radiosity / exact - 1).max() > 100 * np.abs(double.face_radiosity / exact - 1).max()


def test_flipped_faces_in_a_closed_mesh_are_warned_about(tmp_path):
    walls = [q for wall in box_faces() for q in wall]
    walls[3] = walls[3][::-1]
    path = author_stage(
        tmp_path / "flipped.usda", [{"name": "Box", "faces": walls, "diffuse": (0.5,) * 3, "emissive": (1, 1, 1)}]
    )
    result = warprad.bake(path)
    assert any("flipped normals" in w for w in result.scene.warnings)
    assert np.all(np.isfinite(result.face_radiosity))
    consistent = author_stage(
        tmp_path / "ok.usda", [{"name": "Box", "faces": [q for w in box_faces() for q in w], "emissive": (1, 1, 1)}]
    )
    assert not any("flipped" in w for w in warprad.bake(consistent).scene.warnings)


def test_a_floor_running_under_a_block_equals_one_cut_around_it(tmp_path):
    """Buried floor must not dilute the light the visible floor passes on (covered rays)."""
    block = [[tuple(np.asarray(p) * 0.5 + (0.5, 0.5, 0)) for p in q] for wall in box_faces(inward=False) for q in wall]
    emitter = {
        "name": "E",
        "faces": [[(-1, -1, 2), (-1, 2, 2), (2, 2, 2), (2, -1, 2)]],
        "diffuse": (0, 0, 0),
        "emissive": (1, 1, 1),
    }
    whole = [[(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]]
    cut = grid_quads((0, 0, 0), (1, 0, 0), (0, 1, 0), 2, 2)[:3]  # the quarter under the block left out
    values = {}
    for name, floor in (("whole", whole), ("cut", cut)):
        path = author_stage(
            tmp_path / f"{name}.usda",
            [
                {"name": "Floor", "faces": floor, "diffuse": (0.8,) * 3},
                {"name": "Block", "faces": block, "diffuse": (0.8,) * 3},
                emitter,
            ],
        )
        result = warprad.bake(path)
        block_mesh = result.scene.meshes[1]
        values[name] = result.face_radiosity[block_mesh.first_face : block_mesh.first_face + 6, 0]
        if name == "whole":
            assert result.form_factors.covered[result.patches.face == 0].mean() == pytest.approx(0.25, abs=0.01)
    np.testing.assert_allclose(values["whole"], values["cut"], rtol=0.01)  # Monte Carlo noise: other patches
