"""Dense meshes (docs/dense-meshes.md): no light, no work; patches from clusters of small source faces."""

import numpy as np
import pytest

import warprad
from conftest import author_stage, grid_quads, read_primvar


def test_a_stage_where_nothing_emits_bakes_black_without_a_ray(tmp_path):
    """40,000 faces and no light: every value is exactly 0, known without patches, so nothing is cast."""
    floor = grid_quads((0, 0, 0), (1, 0, 0), (0, 0, -1), 200, 200)
    path = author_stage(tmp_path / "dark.usda", [{"name": "Floor", "faces": floor, "diffuse": (0.5,) * 3}])
    result = warprad.bake(path)
    assert result.summary["rays_cast"] == 0 and result.form_factors.rays_cast == 0 and result.patches.count == 0
    assert any("no emissive surface" in w for w in result.scene.warnings)
    # The bake's own work (all but reading the stage): no patching, no kernels. A loose bound, not a benchmark.
    assert sum(t for stage, t in result.timings_s.items() if stage != "read_usd") < 1.0, result.timings_s
    result.write(tmp_path / "dark.radiosity.usda", tmp_path / "dark.png")
    values, interpolation = read_primvar(tmp_path / "dark.radiosity.usda", "/World/Floor")
    assert interpolation == "uniform" and values.shape == (40000, 3) and not values.any()
    colours, interpolation = read_primvar(tmp_path / "dark.radiosity.usda", "/World/Floor", "displayColor")
    assert interpolation == "vertex" and colours.shape == (160000, 3) and not colours.any()
    from PIL import Image

    assert not np.asarray(Image.open(tmp_path / "dark.png")).any()
