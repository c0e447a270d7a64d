"""The sampling-noise estimate (warprad.noise): the formula, and the spread of bakes over seeds.

With independent rays (``sampler="random"``) the estimate is a standard error:
the patches' seed-to-seed standard deviation over 10 seeds has to match it
(median over patches and channels; 10 samples put that median at 0.96 sigma),
and the faces' to within the noise the solve passes between patches, which
the estimate leaves out. With the default Sobol rays it has to be an upper estimate.
"""

import numpy as np
import pytest
from conftest import CORNELL, author_stage, box_faces, grid_quads
from pxr import Gf, Usd, UsdLux

import warprad
from warprad.noise import face_noise, patch_noise
from warprad.sparse import FormFactors


def test_row_variance_is_that_of_the_rays_own_values():
    """Patch 0's 8 rays: 2 on patch 1, 2 on patch 2, 3 escape to the dome, 1 is blocked."""
    ff = FormFactors(
        np.array([0, 2, 2, 2]),
        np.array([1, 2], np.int32),
        np.array([0.25, 0.25], np.float32),
        escaped=np.array([0.375, 0, 0], np.float32),
        blocked=np.array([0.125, 0, 0], np.float32),
        rays_per_patch=8,
        rays_cast=24,
        covered=np.zeros(3, np.float32),
    )
    b = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 0.0], [4.0, 1.0, 0.5]])
    dome = np.array([1.0, 1.0, 2.0])
    rays = np.array([b[1], b[1], b[2], b[2], dome, dome, dome, np.zeros(3)])  # what each ray brings back
    rho = np.full((3, 3), 0.5)
    expected = 0.5 * rays.std(axis=0, ddof=1) / np.sqrt(8)  # the standard error of the mean of 8 rays
    sigma = patch_noise(ff, b, rho, dome)
    np.testing.assert_allclose(sigma[0], expected, rtol=1e-12)
    np.testing.assert_array_equal(sigma[1:], 0.0)  # rows without rays carry no noise
    ff.analytic = np.array([True, False, False])
    np.testing.assert_array_equal(patch_noise(ff, b, rho, dome), 0.0)  # analytic rows are exact
    extra = np.full((3, 3), 0.04)
    np.testing.assert_allclose(patch_noise(ff, b, rho, None, extra)[1], 0.5 * 0.2)  # other light's variance adds


def test_face_noise_adds_independent_patches_in_quadrature():
    sigma = np.array([[3.0] * 3, [4.0] * 3, [1.0] * 3])
    area = np.array([1.0, 1.0, 2.0])
    faces = face_noise(np.array([0, 0, 1]), area, np.array([0.0, 0.0, 0.5]), sigma, 2)
    np.testing.assert_allclose(faces[0], 5.0 / 2.0)  # sqrt(3^2 + 4^2) / 2
    np.testing.assert_allclose(faces[1], 0.5)  # half buried: only its visible half is noisy
    np.testing.assert_allclose(face_noise(np.array([0, 0, 1]), area, None, sigma, 2)[1], 1.0)  # nothing buried


def spread_and_estimate(path, sampler, seeds=10, **settings):
    """Median over non-emitting patches, and over faces, of (seed-to-seed standard deviation / mean estimate).

    Patches are the same in every bake (no refinement), so their spread is measured directly.
    """
    bakes = [warprad.bake(path, seed=seed, sampler=sampler, **settings) for seed in range(seeds)]
    ratios = []
    for values, estimates, emitting in (
        ("patch_radiosity", "patch_noise", bakes[0].patch_emission),
        ("face_radiosity", "face_noise", bakes[0].scene.face_emission),
    ):
        lit = ~np.any(emitting > 0, axis=1)
        spread = np.std([getattr(b, values) for b in bakes], axis=0, ddof=1)[lit]
        estimate = np.mean([getattr(b, estimates) for b in bakes], axis=0)[lit]
        keep = estimate > 1e-6 * estimate.max()
        ratios.append(float(np.median(spread[keep] / estimate[keep])))
    print(f"median spread / estimate: patches {ratios[0]:.3f}, faces {ratios[1]:.3f}")
    return ratios


COARSE_BOX = dict(patch_size_rel=1 / 12, rays_per_patch=256, refine_threshold=None)


def test_independent_rays_spread_as_estimated_in_the_cornell_box():
    """The box's small light goes through MIS (both strategies' variances) and every wall through F."""
    patches, faces = spread_and_estimate(CORNELL, "random", **COARSE_BOX)
    assert (
        0.9 <= patches <= 1.05
    )  # 0.96-0.97 over four sets of 10 seeds: the median of 10-sample deviations is 0.96 sigma
    assert 0.8 <= faces <= 1.4  # 1.04-1.23: the noise patches pass on to each other does not average out over a face


def test_default_sobol_rays_spread_less_than_estimated():
    patches, faces = spread_and_estimate(CORNELL, "sobol", **COARSE_BOX)
    assert patches <= 0.6 and faces <= 0.8  # 0.39-0.40 and 0.31-0.45


@pytest.fixture(scope="module")
def sun_and_sky(tmp_path_factory):
    """A block on a floor of 6 x 6 faces under a 30-degree sun and a dome: wide penumbrae and escaping rays."""
    folder = tmp_path_factory.mktemp("sun")
    floor = [list(map(tuple, q)) for q in grid_quads((-1.5, -1.5, 0), (3, 0, 0), (0, 3, 0), 6, 6)]
    block = [[tuple(np.asarray(p) - (0.25, 0.25, 0)) for p in q] for wall in box_faces(0.5, inward=False) for q in wall]
    path = author_stage(
        folder / "sun.usda",
        [
            {"name": "Floor", "faces": floor, "diffuse": (0.6,) * 3},
            {"name": "Block", "faces": block, "diffuse": (0.4,) * 3},
        ],
        up_axis="Z",
    )
    stage = Usd.Stage.Open(str(path))
    sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
    sun.CreateIntensityAttr(2.0)
    sun.CreateAngleAttr(30.0)
    sun.AddRotateXYZOp().Set(Gf.Vec3f(40, 0, 30))
    UsdLux.DomeLight.Define(stage, "/World/Sky").CreateIntensityAttr(0.5)
    stage.Save()
    return path


@pytest.mark.parametrize("sun_rays", [4, 256])
def test_independent_rays_spread_as_estimated_under_sun_and_sky(sun_and_sky, sun_rays):
    """With 4 sun rays a patch the sun's own noise dominates in the penumbrae, with 256 the sky's
    (each left out, the spread reads 1.4-1.9x the estimate)."""
    patches, faces = spread_and_estimate(
        sun_and_sky,
        "random",
        patch_size_rel=1 / 16,
        rays_per_patch=128,
        sun_rays_per_patch=sun_rays,
        refine_threshold=None,
    )
    assert 0.9 <= patches <= 1.1  # 1.00-1.02 over three sets of 10 seeds, each sun-ray count
    assert 0.8 <= faces <= 1.4  # 0.96-1.03


def test_noise_is_in_the_summary_and_the_layer(tmp_path):
    result = warprad.bake(CORNELL, **COARSE_BOX)
    assert 0 < result.summary["face_noise_relative_median"] <= result.summary["face_noise_relative_max"] < 0.1
    result.write(tmp_path / "out.usda")
    stage = Usd.Stage.Open(str(tmp_path / "out.usda"))
    mesh = result.scene.meshes[0]
    written = np.array(stage.GetPrimAtPath(mesh.prim_path).GetAttribute("primvars:radiosityNoise").Get())
    np.testing.assert_allclose(
        written, result.face_noise[mesh.first_face : mesh.first_face + mesh.face_count], rtol=1e-6
    )


def test_a_dark_face_is_judged_against_one_percent_of_white_not_its_own_value():
    """relative_face_noise: a face at 1e-9 of white carrying 1 % of white as its standard error (a face at a block's
    foot that carries its cluster's noise) reads 100 % against the 1 % floor, not 1e9 %; a face brighter than the
    floor keeps its own relative error; emitters and unlit faces are left out."""
    from warprad.noise import relative_face_noise

    white = 2.0
    values = np.array([[1.0, 0.5, 0.2], [1e-9 * white, 0.0, 0.0], [5.0, 5.0, 5.0], [0.0, 0.0, 0.0]])
    sigma = np.array([[0.01, 0.02, 0.0], [0.01 * white, 0.0, 0.0], [9.0, 9.0, 9.0], [1.0, 1.0, 1.0]])
    emitting = np.array([False, False, True, False])
    median, worst = relative_face_noise(sigma, values, emitting, white)
    assert worst == pytest.approx(1.0)  # 0.01 white / (0.01 white)
    assert median == pytest.approx(0.5 * (0.02 + 1.0))  # the bright face: its largest sigma over its largest value
    assert relative_face_noise(sigma, values, emitting)[1] == pytest.approx(1e7)  # without a display level: unbounded
