"""Analytic view factors (form_factors="analytic"): Howell's values to 1e-5, reciprocity, occlusion left to the rays."""

import numpy as np
import pytest
from conftest import author_stage, box_faces, parallel_rectangles_ff, perpendicular_rectangles_ff

import warprad


@pytest.fixture(scope="module")
def cube(tmp_path_factory):
    """The unit cube, 8 x 8 quads per wall, each quad two patches."""
    path = tmp_path_factory.mktemp("cube") / "cube.usda"
    author_stage(
        path,
        [
            {
                "name": "Cube",
                "faces": [q for w in box_faces(n=8) for q in w],
                "diffuse": (0.5,) * 3,
                "emissive": (1, 1, 1),
            }
        ],
    )
    return warprad.bake(path, form_factors="analytic", patch_size=0.18, refine_threshold=None)


def test_cube_walls_match_howell_to_1e_5(cube):
    ff, p = cube.form_factors, cube.patches
    assert ff.analytic.all() and p.count == 6 * 64 * 2
    face = cube.face_form_factors().toarray()
    wall = np.arange(6 * 64) // 64
    walls = np.array([[face[wall == a][:, wall == b].sum() / 64 for b in range(6)] for a in range(6)])
    opposite = np.arange(6) ^ 1  # box_faces lists opposite walls in pairs
    expected = np.full((6, 6), perpendicular_rectangles_ff(1, 1, 1))
    expected[np.arange(6), opposite] = parallel_rectangles_ff(1, 1, 1)
    np.fill_diagonal(expected, 0.0)
    np.testing.assert_allclose(walls, expected, atol=1e-5)
    np.testing.assert_allclose(ff.row_sums(), 1.0, atol=1e-4)


def test_cube_matrix_is_exactly_reciprocal(cube):
    F = cube.form_factors.to_scipy().toarray()
    flow = cube.patches.area[:, None] * F
    np.testing.assert_allclose(flow, flow.T, rtol=1e-5, atol=1e-12)


def test_parallel_squares_receiver_to_1e_5(two_squares):
    result = warprad.bake(two_squares, form_factors="analytic")
    assert result.form_factors.analytic.all()
    np.testing.assert_allclose(result.face_radiosity[0], 0.5 * parallel_rectangles_ff(1, 1, 1), rtol=2e-5)


def test_occluded_rows_keep_their_rays(tmp_path):
    """A block inside a lit box hides walls from each other: those rows keep the Monte Carlo estimate."""
    walls = box_faces(size=4.0, n=2)
    block = [q[::-1] for w in box_faces(size=1.0) for q in w]  # outward
    path = author_stage(
        tmp_path / "room.usda",
        [
            {"name": "Room", "faces": [q for w in walls[1:] for q in w], "diffuse": (0.5,) * 3},
            {"name": "Light", "faces": walls[0], "diffuse": (0.5,) * 3, "emissive": (1, 1, 1)},
            {"name": "Block", "faces": block, "diffuse": (0.5,) * 3, "translate": (1.5, 1.5, 1.5)},
        ],
    )
    rays = warprad.bake(path, refine_threshold=None)
    analytic = warprad.bake(path, refine_threshold=None, form_factors="analytic")
    mask = analytic.form_factors.analytic
    assert 0.05 < mask.mean() < 0.95
    # rows left to the rays are exactly the rays' rows
    ray_rows, ana_rows = rays.form_factors.to_scipy(), analytic.form_factors.to_scipy()
    kept = np.flatnonzero(~mask)
    assert abs(ray_rows[kept] - ana_rows[kept]).max() == 0
    # the block's own faces see the whole room unhidden: analytic
    block_patches = analytic.patches.face >= analytic.scene.meshes[2].first_face
    assert mask[block_patches].all()
    np.testing.assert_allclose(analytic.face_radiosity, rays.face_radiosity, rtol=0.02)
    assert abs(analytic.summary["energy"]["relative_imbalance"]) < 0.01
