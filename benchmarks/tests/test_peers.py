"""benchmarks.peers: the cube geometry and the wall-level aggregation, without the peers; the peers where installed."""

import numpy as np
import pytest
import scipy.sparse

from benchmarks.peers import ADJACENT, OPPOSITE, cube_face_level, cube_quads, pair_cases


def _newell(quad):
    p = np.asarray(quad, float)
    return 0.5 * np.cross(p, np.roll(p, -1, axis=0)).sum(axis=0)  # area-weighted normal, right-handed winding


@pytest.mark.parametrize("n", [1, 3])
def test_cube_quads_are_the_closed_cube_facing_in(n):
    quads = cube_quads(n)
    assert len(quads) == 6 * n * n
    normals = np.array([_newell(q) for q in quads])
    centroids = np.array([np.mean(q, axis=0) for q in quads])
    assert np.linalg.norm(normals, axis=1).sum() == pytest.approx(6.0)
    assert np.all(np.einsum("ij,ij->i", normals, 0.5 - centroids) > 0)
    walls = np.arange(6 * n * n) // (n * n)  # quads k n^2 ... belong to wall k, all on one plane
    for k in range(6):
        axis = np.flatnonzero(np.abs(normals[walls == k].sum(axis=0)) > 1e-9)
        assert len(axis) == 1 and np.ptp(centroids[walls == k, axis[0]]) == 0


def _synthetic(n, walls):
    """A patch matrix spreading wall A's factor to wall B over B's patches in proportion to area."""
    quads = cube_quads(n)
    areas = np.array([np.linalg.norm(_newell(q)) for q in quads])
    wall = np.arange(len(quads)) // (n * n)
    wall_area = np.bincount(wall, areas)
    F = walls[wall[:, None], wall[None, :]] * (areas / wall_area[wall])[None, :]
    return F, areas


def test_cube_face_level_on_a_known_matrix():
    n, opposite = 2, OPPOSITE + 0.01
    a, b = np.meshgrid(range(6), range(6), indexing="ij")
    walls = np.where(a == b, 0.0, np.where(a // 2 == b // 2, opposite, (1 - opposite) / 4))
    F, areas = _synthetic(n, walls)
    for matrix in (F, scipy.sparse.csr_matrix(F)):
        level = cube_face_level(matrix, areas, n)
        np.testing.assert_allclose(level["walls"], walls, atol=1e-12)
        assert level["opposite_max_abs_error"] == pytest.approx(0.01)
        assert level["adjacent_max_abs_error"] == pytest.approx(abs((1 - opposite) / 4 - ADJACENT))
        assert level["row_sum_max_dev"] == pytest.approx(0.0, abs=1e-12)
        assert level["self_max"] == 0.0
    # Rows in another order, mapped back to their quads as warprad's patches.face does.
    order = np.random.default_rng(0).permutation(len(areas))
    shuffled = cube_face_level(F[np.ix_(order, order)], areas[order], n, quad_of=order)
    np.testing.assert_allclose(shuffled["walls"], walls, atol=1e-12)


def test_pyviewfactor_matches_howell():
    pytest.importorskip("pyviewfactor")
    from benchmarks.peers import pvf_pair

    for receiver, emitter, reference in list(pair_cases().values())[:2]:
        assert pvf_pair(receiver, emitter) == pytest.approx(reference, rel=1e-5)


def test_raystrack_cube_rows_close():
    pytest.importorskip("raystrack")
    from benchmarks.peers import rs_matrix

    F, rays = rs_matrix(cube_quads(1), 64, 2)
    assert rays == 6 * 2 * 16 * 64  # replicates x emission cells x rays per cell, per wall
    level = cube_face_level(F, np.ones(6), 1)
    assert level["row_sum_max_dev"] < 1e-6 and level["max_abs_error"] < 0.02
