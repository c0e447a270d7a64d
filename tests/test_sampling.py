"""The ray-sample sequences: what makes them low-discrepancy, checked on their points."""

import numpy as np
import pytest
import warp as wp
from conftest import author_stage

from warprad.patches import make_patches
from warprad.sampling import patch_sample, shuffled_index
from warprad.settings import SAMPLERS
from warprad.usd_in import read_scene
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


def test_every_patch_of_a_finely_cut_large_quad_draws_its_own_stream(tmp_path):
    """A 10 m floor of one quad at patch size 0.1 m: each of its two triangles is cut 142 x 142 times, more
    than 4096 sub-triangles, whose numbers run past the bits of the sub-triangle in the seed key
    (patches.patch_seed_keys); the patches' keys, their random streams, are still all distinct (they were
    16,384 fewer than the patches: the two triangles' patches shared streams pairwise)."""
    floor = [[(0, 0, 0), (10, 0, 0), (10, 0, -10), (0, 0, -10)]]
    lamp = [[(4.9, 3, -4.9), (4.9, 3, -5.1), (5.1, 3, -5.1), (5.1, 3, -4.9)]]
    path = author_stage(
        tmp_path / "floor.usda",
        [
            {"name": "Floor", "faces": floor, "diffuse": (0.5,) * 3},
            {"name": "Lamp", "faces": lamp, "emissive": (10,) * 3},
        ],
    )
    patches = make_patches(read_scene(path), 0.1)
    assert patches.count > 2 * 4096
    assert len(np.unique(patches.seed_key)) == patches.count


def test_warp_is_initialised_once_when_threads_need_it_at_once(monkeypatch):
    """Threads of one bake (the clustering's BVH build beside its geometry launch) may be first to need Warp at
    the same time: a second wp.init() racing the first breaks the module load (a KeyError in Warp's module
    hashers). init_warp must initialise once."""
    import threading
    import time

    from warprad import warp_setup

    calls = []

    def slow_init():
        calls.append(threading.get_ident())
        time.sleep(0.05)  # the window a second thread used to enter

    monkeypatch.setattr(warp_setup, "_ready", False)
    monkeypatch.setattr(warp_setup, "_init_without_driver_warning", slow_init)
    monkeypatch.setattr(warp_setup.wp, "init", slow_init)
    threads = [threading.Thread(target=warp_setup.init_warp, args=("cpu",)) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1
