"""BakeSettings refuses what the command line refuses, with the same messages, before any work."""

import pytest

import warprad
from warprad.errors import WarpradError
from warprad.settings import FORM_FACTOR_METHODS, SAMPLERS, SOLVER_METHODS, SOLVER_PRECISIONS, BakeSettings

BAD = {
    "rays_per_patch": (0, "--rays-per-patch must be an integer >= 1"),
    "patch_size_rel": (0.0, "--patch-size-rel must be > 0"),
    "patch_size": (-1.0, "--patch-size must be > 0"),
    "tolerance": (float("nan"), "--tolerance must be > 0"),
    "max_iterations": (2.5, "--max-iterations must be an integer >= 1"),
    "form_factors": ("exact", "--form-factors must be one of rays, analytic"),
    "sampler": ("halton", "--sampler must be one of sobol, kronecker, random"),
    "solver": ("cg", "--solver must be one of gauss-seidel, sor, jacobi"),
    "sor_omega": (2.0, "--sor-omega must be in (0, 2)"),
    "solver_precision": ("float16", "--solver-precision must be one of float64, float32"),
    "emitter_samples_per_patch": (-1, "--emitter-samples must be an integer >= 0"),
    "refine_threshold": (0, "--refine-threshold must be > 0"),
    "refine_factor": (1, "--refine-factor must be an integer >= 2"),
    "refine_depth": (-1, "--refine-depth must be an integer >= 0"),
    "link_threshold": (-1.0, "--link-threshold must be > 0"),
    "sun_rays_per_patch": (0, "--sun-rays-per-patch must be an integer >= 1"),
    "dome_rays_per_patch": (0, "--dome-rays-per-patch must be an integer >= 1"),
    "max_texture_megapixels": (0.0, "--max-texture-megapixels must be > 0"),
    "seed": (1.5, "--seed must be an integer"),
    "time": (float("inf"), "--time must be a finite time code"),
    "crease_angle_deg": (200.0, "--crease-angle must be in [0, 180] degrees"),
    "coarse_correction": ("yes", "--no-coarse-correction must be True or False"),
    "device": ("", "--device must name a Warp device"),
    "max_memory_gb": (0.0, "--max-memory must be > 0"),
    "strict": ("no", "--strict must be True or False"),
    "trace_without_light": ("no", "--trace-without-light must be True or False"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_each_bad_field_is_refused_with_its_flag_and_field(name):
    value, message = BAD[name]
    with pytest.raises(WarpradError) as caught:
        BakeSettings(**{name: value})
    assert message in str(caught.value) and f"BakeSettings.{name}" in str(caught.value)


def test_the_api_refuses_before_reading_the_stage(tmp_path):
    """bake() checks its settings first: a missing stage is not even looked at."""
    with pytest.raises(WarpradError, match="--rays-per-patch must be an integer >= 1"):
        warprad.bake(tmp_path / "absent.usda", rays_per_patch=0)
    with pytest.raises(WarpradError, match="--patch-size-rel must be > 0"):
        warprad.bake(tmp_path / "absent.usda", patch_size_rel=0)


def test_defaults_and_every_allowed_value_are_accepted():
    BakeSettings()
    for field, allowed in (
        ("form_factors", FORM_FACTOR_METHODS),
        ("sampler", SAMPLERS),
        ("solver", SOLVER_METHODS),
        ("solver_precision", SOLVER_PRECISIONS),
    ):
        for value in allowed:
            assert getattr(BakeSettings(**{field: value}), field) == value
    assert (
        BakeSettings(
            patch_size=None, refine_threshold=None, link_threshold=None, emitter_samples_per_patch=0
        ).refine_threshold
        is None
    )


def test_the_cli_offers_the_allowed_values_settings_define():
    from warprad.cli import build_parser

    actions = {a.dest: a for a in build_parser()._actions}
    assert tuple(actions["sampler"].choices) == SAMPLERS
    assert tuple(actions["form_factors"].choices) == FORM_FACTOR_METHODS
    assert tuple(actions["solver"].choices) == SOLVER_METHODS
    assert tuple(actions["solver_precision"].choices) == SOLVER_PRECISIONS
