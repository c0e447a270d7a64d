"""Default-settings accuracy, read back from the written USD layer."""

import numpy as np
import pytest
from conftest import author_stage, coaxial_disks_ff, parallel_rectangles_ff, perpendicular_rectangles_ff, read_primvar

import warprad
from benchmarks.peers import emitter_receiver_stage, pair_cases
from warprad.authoring import furnace_stage, glowing_wall_stage

# Tolerances: about twice the largest error over seeds 0-4 at the test's own settings (tools/measure_spreads.py;
# the figures, and how they were set: docs/testing.md). A bake is bit-identical for a seed, so they do not guard
# against flakes but against a change that reshuffles the rays; a 0.5 % bias in any estimator fails them.
TOL_PARALLEL = 0.0012  # seeds 0-4: -0.053 to +0.057 %
TOL_PERPENDICULAR = 0.0014  # -0.069 to +0.049 %
TOL_DISKS = 0.0009  # -0.041 to -0.004 % (the inscribed 128-gons' area is 0.04 % below the disks')
TOL_POWER = 0.0008  # +0.004 to +0.038 %
TOL_SMALL_LIGHT = 0.0003  # -0.004 to +0.013 % (hemisphere rays alone: +1.0 to +6.7 %)
TOL_NEAR_FIELD = {"quarter-size gap": 0.0022, "touching": 0.0032}  # -0.035 to +0.107 %; -0.120 to +0.155 %


def bake_and_read(stage_path, prim_path, **settings):
    result = warprad.bake(stage_path, **settings)
    out = stage_path.with_name("out.usda")
    result.write(out)
    return read_primvar(out, prim_path)[0], result


def test_analytic_references_match_the_catalogue():
    assert parallel_rectangles_ff(1, 1, 1) == pytest.approx(0.199825, abs=1e-6)
    assert perpendicular_rectangles_ff(1, 1, 1) == pytest.approx(0.200044, abs=1e-6)


def test_parallel_unit_squares_receiver_within_half_a_percent(two_squares):
    values, _ = bake_and_read(two_squares, "/World/Receiver")
    expected = 0.5 * parallel_rectangles_ff(1, 1, 1) * 1.0
    np.testing.assert_allclose(values[0], expected, rtol=TOL_PARALLEL)


def test_perpendicular_unit_squares_sharing_an_edge_within_half_a_percent(tmp_path):
    receiver, emitter, _ = pair_cases()["perpendicular squares"]  # z = 0 facing +z; x = 0 facing +x
    values, _ = bake_and_read(emitter_receiver_stage(tmp_path / "perp.usda", receiver, emitter), "/World/Receiver")
    np.testing.assert_allclose(values[0], 0.5 * perpendicular_rectangles_ff(1, 1, 1), rtol=TOL_PERPENDICULAR)


def test_coaxial_unit_disks_as_128_gons_within_half_a_percent(tmp_path):
    """Howell's coaxial disks (0.38197); the inscribed 128-gons' area is 0.04 % below the disks'."""
    receiver, emitter, _ = pair_cases()["coaxial disks"]
    values, _ = bake_and_read(emitter_receiver_stage(tmp_path / "disks.usda", receiver, emitter), "/World/Receiver")
    np.testing.assert_allclose(values[0], 0.5 * coaxial_disks_ff(1, 1, 1), rtol=TOL_DISKS)


def test_coaxial_128_gons_analytic_view_factor_within_a_tenth_of_a_percent(tmp_path):
    """Analytic mode on the remeshed n-gons (warprad.polygons): -0.022 % from the disks' value (deterministic)."""
    receiver, emitter, _ = pair_cases()["coaxial disks"]
    path = emitter_receiver_stage(tmp_path / "disks.usda", receiver, emitter)
    result = warprad.bake(path, form_factors="analytic", rays_per_patch=64, refine_threshold=None)
    assert result.form_factors.analytic.all()
    assert result.face_form_factors()[1, 0] == pytest.approx(coaxial_disks_ff(1, 1, 1), rel=0.0005)


def test_one_glowing_face_power_balance_within_half_a_percent(tmp_path):
    """Closed box, rho = 0.9 everywhere, one face emits: sum A B = sum A E / (1 - rho)."""
    stage = glowing_wall_stage(tmp_path / "power.usda", 0.9)
    values, result = bake_and_read(stage, "/World/Box")
    light, _ = read_primvar(stage.with_name("out.usda"), "/World/Light")
    total = values[:, 0].sum() + light[0, 0]  # unit faces
    np.testing.assert_allclose(total, 1.0 / (1.0 - 0.9), rtol=TOL_POWER)


def test_white_furnace_closed_box_rho_0_9_within_half_a_percent(tmp_path):
    """B = E / (1 - rho) whatever F is, while each row sums to 1: what is left is the solver's error, within its
    reported bound (3.3-3.6e-6 over seeds 0-4, errors 2.5e-7), once rho is the float32 USD stores
    (0.9 -> 0.89999998)."""
    values, result = bake_and_read(furnace_stage(tmp_path / "furnace.usda", 0.9), "/World/Box")
    assert values.shape == (6, 3)
    exact = 1.0 / (1.0 - float(np.float32(0.9)))
    assert np.abs(values / exact - 1).max() <= result.solve.relative_error_bound + 1e-7  # + the layer's float32 B
    assert result.summary["channels"] == 1  # grey scene: one channel solved


def test_cornell_box_floor_bleeds_the_wall_colours(tmp_path):
    """Floor faces next to the red wall are redder than those next to the green wall."""
    from conftest import CORNELL, grid_quads
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(CORNELL))
    floor = UsdGeom.Mesh(stage.GetPrimAtPath("/CornellBox/Floor"))
    quads = grid_quads((0, 0, 0), (556, 0, 0), (0, 0, 559.2), 4, 4)  # x = 556 is the red wall
    quads = [q[::-1] for q in quads]  # face up
    floor.GetPointsAttr().Set([tuple(map(float, p)) for q in quads for p in q])
    floor.GetFaceVertexCountsAttr().Set([4] * len(quads))
    floor.GetFaceVertexIndicesAttr().Set(list(range(4 * len(quads))))
    path = tmp_path / "cornell_grid.usda"
    stage.GetRootLayer().Export(str(path))
    values, _ = bake_and_read(path, "/CornellBox/Floor")
    columns = np.arange(16) % 4  # column 3 borders the red wall (x = 556), column 0 the green (x = 0)
    red_side, green_side = values[columns == 3].mean(axis=0), values[columns == 0].mean(axis=0)
    assert red_side[0] / red_side[1] > 1.1 * green_side[0] / green_side[1]
    assert green_side[1] / green_side[0] > 1.1 * red_side[1] / red_side[0]


def test_small_light_is_sampled_directly_and_matches_the_analytic_factor(tmp_path):
    """A 0.2 m light over a 0.2 m receiver in a 4 m floor: emitter sampling, not hemisphere luck."""
    from warprad.direct import SMALL_EMITTER_FRACTION

    s = 0.2
    floor = [[(-2, -2, -0.001), (2, -2, -0.001), (2, 2, -0.001), (-2, 2, -0.001)]]
    stage = author_stage(
        tmp_path / "small_light.usda",
        [
            {"name": "Receiver", "faces": [[(0, 0, 0), (s, 0, 0), (s, s, 0), (0, s, 0)]], "diffuse": (0.5,) * 3},
            {
                "name": "Light",
                "faces": [[(0, 0, 1), (0, s, 1), (s, s, 1), (s, 0, 1)]],
                "diffuse": (0, 0, 0),
                "emissive": (1, 1, 1),
            },
            {"name": "Floor", "faces": floor, "diffuse": (0.0,) * 3},
        ],
    )
    expected = 0.5 * parallel_rectangles_ff(s, s, 1)
    sampled = bake_and_read(stage, "/World/Receiver")[0][0]
    hemisphere_only = bake_and_read(stage, "/World/Receiver", emitter_samples_per_patch=0)[0][0]
    assert s * s < SMALL_EMITTER_FRACTION * 16  # the light counts as small here
    np.testing.assert_allclose(sampled, expected, rtol=TOL_SMALL_LIGHT)
    assert abs(sampled[0] / expected - 1) < abs(hemisphere_only[0] / expected - 1)


def _sphere_stage(tmp_path, n_lon, n_lat, emitting_rings):
    from warprad.authoring import sphere_light_stage

    return sphere_light_stage(tmp_path / "sphere.usda", n_lon, n_lat, emitting_rings)


def _face_errors(stage, expected, **settings):
    values, result = bake_and_read(stage, "/World/Rest", **settings)
    return values[:, 0] / expected - 1, result


def test_sphere_interior_every_face_gets_the_area_fraction_of_a_large_light(tmp_path):
    """Half the sphere emits, from 1024 faces small enough to be sampled: each of the
    1024 receiving faces within issue 3's 0.5 % (measured max 0.34-0.47 % over seeds
    0-4, RMS 0.10-0.11 %; it was 0.9-1.0 % with the Kronecker sampler and rays/4
    emitter samples), and their mean, which the noise leaves alone (+0.026 to +0.030 %),
    within 0.06 %: a bias of a tenth of a percent fails it."""
    stage, expected = _sphere_stage(tmp_path, 64, 32, 16)
    err, _ = _face_errors(stage, expected)
    rms = np.sqrt(np.mean(err**2))
    print(
        f"sphere, half emitting: RMS {100 * rms:.3f} %, max {100 * np.abs(err).max():.3f} %, mean "
        f"{100 * err.mean():+.3f} %"
    )
    assert np.abs(err).max() <= 0.005 and abs(err.mean()) <= 0.0006


def test_sphere_interior_small_light_by_multiple_importance_sampling(tmp_path):
    """A 1 % polar cap light: MIS gives the faces the area fraction; hemisphere rays alone are 20x noisier.

    The ring touching the cap is worst (measured 3.2-4.5 % over seeds 0-4): its
    light comes at grazing angles from the facets just across the edge, where both
    strategies are weak (rare hemisphere hits; a 1/r^2-like emitter-sampling
    integrand). From 4 rings on faces read 0.46-0.57 % at most: emitter-sampling
    noise (256 samples per patch) while the cap still fills a wide cone. RMS 0.23-0.27 %.
    """
    stage, expected = _sphere_stage(tmp_path, 64, 32, 2)
    err, result = _face_errors(stage, expected)
    assert result.form_factors.emitter_hits is not None  # the cap is a small light: sampled
    ring = np.arange(err.size) // 64  # 0: the ring touching the cap
    rms, touching, far = np.sqrt(np.mean(err**2)), np.abs(err[ring == 0]).max(), np.abs(err[ring >= 4]).max()
    print(
        f"sphere, cap light: RMS {100 * rms:.3f} %, max {100 * touching:.3f} % next to it, {100 * far:.3f} % from 4 "
        "rings on"
    )
    assert rms <= 0.005 and far <= 0.01 and touching <= 0.09
    hemisphere_only, _ = _face_errors(stage, expected, emitter_samples_per_patch=0)
    assert np.sqrt(np.mean(hemisphere_only**2)) > 10 * rms


@pytest.mark.parametrize("case", ["quarter-size gap", "touching"])
def test_receiver_next_to_a_small_emitter_needs_both_strategies(tmp_path, case):
    """A 0.2 m square receiver a quarter of its size under a 0.2 m square small emitter, and one touching it along an
    edge (perpendicular), over a black floor that makes the emitter small (Howell's factors 0.63204 and 0.20004).

    Close to the emitter the emitter samples' weight fades (their pdf per solid angle grows as r^2) and the hemisphere
    rays' share carries the light; farther off the samples do. Each strategy brings more than 10 % of the receiver's
    direct light here (the hemisphere rays 0.80 and 0.46 of it over seeds 0-4), so leaving either out fails.
    """
    from warprad.authoring import near_small_emitter_cases, small_emitter_stage
    from warprad.direct import hemisphere_share

    receiver, emitter, abc = near_small_emitter_cases()[case]
    factor = parallel_rectangles_ff(*abc) if case != "touching" else perpendicular_rectangles_ff(*abc)
    values, result = bake_and_read(small_emitter_stage(tmp_path / "near.usda", receiver, emitter), "/World/Receiver")
    on = result.patches.face == 0
    share = hemisphere_share(result.form_factors, result.patch_emission)
    hemisphere = (result.patches.area[on] * share[on, 0]).sum()
    direct = (result.patches.area[on] * result.patch_radiosity[on, 0] / 0.5).sum()
    error = values[0, 0] / (0.5 * factor) - 1
    print(f"{case}: {100 * error:+.3f} %, hemisphere rays' share {hemisphere / direct:.2f}")
    assert 0.1 < hemisphere / direct < 0.9
    np.testing.assert_allclose(values[0], 0.5 * factor, rtol=TOL_NEAR_FIELD[case])
