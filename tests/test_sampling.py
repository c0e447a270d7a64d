"""The ray-sample sequences: what makes them low-discrepancy, checked on their points."""

import numpy as np
import pytest
import warp as wp

from warprad.sampling import patch_sample, shuffled_index
from warprad.settings import SAMPLERS
from warprad.warp_setup import init_warp


@wp.kernel
def draw(sampler: int, count: int, key: int, points: wp.array(dtype=wp.vec4), order: wp.array(dtype=wp.int32)):
    i = wp.tid()
    points[i] = patch_sample(sampler, 7, key, i, count)
    order[i] = wp.int32(shuffled_index(wp.uint32(i), wp.uint32(count), wp.uint32(key + 12345)))


def samples(sampler: str, count: int, key: int = 3):
    init_warp("cpu")
    points, order = wp.zeros(count, dtype=wp.vec4), wp.zeros(count, dtype=wp.int32)
    wp.launch(draw, dim=count, inputs=[SAMPLERS.index(sampler), count, key], outputs=[points, order])
    return points.numpy().astype(np.float64), order.numpy()


@pytest.mark.parametrize("count", [1, 100, 512, 1000])
def test_shuffled_index_is_a_permutation(count):
    assert sorted(samples("sobol", count)[1]) == list(range(count))


def test_sobol_pairs_are_a_0_m_2_net():
    """512 = 2^9 points: every pair fills each of the 2^a x 2^(9-a) boxes exactly once."""
    points, _ = samples("sobol", 512)
    for pair in (points[:, :2], points[:, 2:]):
        for a in range(10):
            cells = np.floor(pair[:, 0] * 2**a) * 2 ** (9 - a) + np.floor(pair[:, 1] * 2 ** (9 - a))
            assert np.bincount(cells.astype(int), minlength=512).max() == 1


def test_sobol_origin_and_direction_pairs_are_not_correlated():
    points, _ = samples("sobol", 4096)
    correlation = np.corrcoef(points.T)
    assert np.abs(correlation[:2, 2:]).max() < 0.05  # independent: ~1/sqrt(4096) = 0.016


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_every_sampler_is_uniform_and_differs_per_patch(sampler):
    a, _ = samples(sampler, 4096, key=3)
    b, _ = samples(sampler, 4096, key=4)
    assert np.all((a >= 0) & (a < 1))
    np.testing.assert_allclose(a.mean(axis=0), 0.5, atol=0.02)
    np.testing.assert_allclose(a.var(axis=0), 1 / 12, atol=0.005)
    assert not np.allclose(a, b)
