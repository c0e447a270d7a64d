"""The command line end to end, and bad input that loses nothing."""

import hashlib
import os
import subprocess
import sys

import numpy as np
from conftest import ROOT, author_stage
from PIL import Image

SQUARE = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
RHO_RANGE = "reflectance (diffuseColor or displayColor) must be within [0, 1]"


def run_cli(*args, cwd, **env_vars):
    env = dict(os.environ, PYTHONPATH=str(ROOT), **env_vars)
    return subprocess.run(
        [sys.executable, "-m", "warprad", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600
    )


def test_default_bakes_the_bundled_cornell_box(tmp_path):
    proc = run_cli(cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    for word in (
        "patches",
        "form-factor links",
        "rays cast",
        "gauss-seidel sweeps",
        "energy balance",
        "time per stage",
    ):
        assert word in proc.stdout
    assert "{" not in proc.stdout  # every summary field is filled in
    imbalance = float(proc.stdout.split("(imbalance ")[1].split(" %")[0])
    assert abs(imbalance) < 1.0
    assert (tmp_path / "cornell_box.radiosity.usda").is_file()
    image = np.asarray(Image.open(tmp_path / "cornell_box.radiosity.png").convert("RGB"), dtype=float)
    assert image.shape == (512, 512, 3)
    left, right = image[:, :100].mean(axis=(0, 1)), image[:, -100:].mean(axis=(0, 1))
    assert left[0] > left[1] and right[1] > right[0]  # red wall on the left, green on the right


def test_precompile_fills_the_kernel_cache_and_writes_nothing_else(tmp_path):
    cache = tmp_path / "cache"
    proc = run_cli("--precompile", cwd=tmp_path, WARP_CACHE_PATH=str(cache))
    assert proc.returncode == 0, proc.stderr
    assert str(cache) in proc.stdout.replace("\n", "")
    modules = {p.name.split("_")[1].removeprefix("warprad.") for p in cache.glob("*/wp_warprad.*")}
    assert modules == {"formfactors", "sparse", "solver", "preview", "sky", "direct", "dome", "clusters", "viewfactors"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache"]


def test_output_goes_beside_the_input_by_default(tmp_path):
    stage = author_stage(tmp_path / "lamp.usda", [{"name": "L", "faces": [SQUARE], "emissive": (1, 1, 1)}])
    proc = run_cli(str(stage), "--no-preview", "-q", "--rays-per-patch", "16", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lamp.radiosity.usda", "lamp.usda"]


def test_help_explains_every_knob(tmp_path):
    out = run_cli("--help", cwd=tmp_path).stdout
    for flag in (
        "--patch-size",
        "--patch-size-rel",
        "--rays-per-patch",
        "--tolerance",
        "--max-iterations",
        "--seed",
        "--refined-mesh",
        "--form-factors",
        "--refine-threshold",
        "--no-refine",
        "--link-threshold",
        "--emitter-samples",
    ):
        assert flag in out


def bad_inputs(tmp_path):
    good = author_stage(tmp_path / "good.usda", [{"name": "L", "faces": [SQUARE], "emissive": (1, 1, 1)}])
    (tmp_path / "notusd.usda").write_text("this is not a USD file\n")
    (tmp_path / "broken.usda").write_text(good.read_text()[: len(good.read_text()) // 2])
    (tmp_path / "empty.usda").write_text('#usda 1.0\ndef Xform "World" {}\n')
    (tmp_path / "text.txt").write_text("hello")
    (tmp_path / "nan.usda").write_text(good.read_text().replace("(1, 0, 0)", "(nan, 0, 0)", 1))
    (tmp_path / "inf.usda").write_text(good.read_text().replace("(1, 0, 0)", "(inf, 0, 0)", 1))
    (tmp_path / "range.usda").write_text(good.read_text().replace("[0, 1, 2, 3]", "[0, 1, 2, 9]"))
    for name, material in {
        "rho_over_one": {"diffuse": (1.2, 0.5, 0.5)},
        "negative_rho": {"diffuse": (0.5, -0.1, 0.5)},
        "nan_rho": {"diffuse": (0.5, 0.5, float("nan"))},
        "negative_e": {"emissive": (-1, 0, 0)},
        "nan_e": {"emissive": (float("nan"), 0, 0)},
    }.items():
        author_stage(tmp_path / f"{name}.usda", [{"name": "L", "faces": [SQUARE], **material}])
    facing = [(0, 0, 1), (0, 1, 1), (1, 1, 1), (1, 0, 1)]  # two glowing grey squares face to face: one sweep is too few
    glowing = {"diffuse": (0.5,) * 3, "emissive": (1, 1, 1)}
    author_stage(
        tmp_path / "slow.usda",
        [{"name": "A", "faces": [SQUARE], **glowing}, {"name": "B", "faces": [facing], **glowing}],
    )
    return {
        "rho > 1": ([str(tmp_path / "rho_over_one.usda")], RHO_RANGE),
        "rho < 0": ([str(tmp_path / "negative_rho.usda")], RHO_RANGE),
        "nan rho": ([str(tmp_path / "nan_rho.usda")], RHO_RANGE),
        "negative emission": ([str(tmp_path / "negative_e.usda")], "emissiveColor must be finite and >= 0"),
        "nan emission": ([str(tmp_path / "nan_e.usda")], "emissiveColor must be finite and >= 0"),
        "unwritable": ([str(good), "-o", "/proc/warprad.usda", "--no-preview"], "cannot write"),
        "missing": ([str(tmp_path / "nope.usda")], "no such file"),
        "not usd": ([str(tmp_path / "notusd.usda")], "cannot read USD"),
        "truncated": ([str(tmp_path / "broken.usda")], "cannot read USD"),
        "no meshes": ([str(tmp_path / "empty.usda")], "no visible meshes"),
        "extension": ([str(tmp_path / "text.txt")], "not a USD file"),
        "nan points": ([str(tmp_path / "nan.usda")], "points contain NaN or Inf"),
        "inf points": ([str(tmp_path / "inf.usda")], "points contain NaN or Inf"),
        "index range": ([str(tmp_path / "range.usda")], "out of range"),
        "output is input": ([str(good), "-o", str(good)], "output path is the input"),
        "missing folder": ([str(good), "-o", str(tmp_path / "no" / "o.usda")], "output folder does not exist"),
        "no convergence": ([str(tmp_path / "slow.usda"), "--max-iterations", "1", "--no-preview"], "did not converge"),
        "refine threshold": ([str(good), "--refine-threshold", "0"], "--refine-threshold must be > 0"),
        "link threshold": ([str(good), "--link-threshold", "-1"], "--link-threshold must be > 0"),
    }


def test_bad_input_gets_one_line_and_no_output(tmp_path):
    """Every row of the bad-input table (docs/method.md): exit status 2, one line ``warprad: error: [FILE: ]problem``
    naming the file at fault, nothing written."""
    cases = bad_inputs(tmp_path)
    snapshot = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in tmp_path.iterdir()}
    for name, (args, message) in cases.items():
        proc = run_cli(*args, cwd=tmp_path)
        assert proc.returncode == 2, (name, proc.returncode, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in proc.stderr, (name, proc.stderr)
        assert message in lines[0] and lines[0].startswith("warprad: error: "), (name, lines[0])
        if not name.endswith("threshold"):  # the flags' own errors name no file; the others the file at fault
            at_fault = args[args.index("-o") + 1] if "-o" in args else args[0]
            assert lines[0].startswith(f"warprad: error: {at_fault}: "), (name, lines[0])
    after = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in tmp_path.iterdir()}
    assert after == snapshot  # inputs untouched, no output written


def test_a_stage_without_light_bakes_black_with_a_warning(tmp_path):
    stage = author_stage(tmp_path / "dark.usda", [{"name": "Wall", "faces": [SQUARE], "diffuse": (0.5,) * 3}])
    proc = run_cli(str(stage), "--no-preview", "-q", cwd=tmp_path)
    assert proc.returncode == 0 and "warning" in proc.stderr and "no emissive surface" in proc.stderr
    from conftest import read_primvar

    values, _ = read_primvar(tmp_path / "dark.radiosity.usda", "/World/Wall")
    assert not values.any()


def test_white_reflectance_is_clamped_with_a_warning(tmp_path):
    stage = author_stage(
        tmp_path / "white.usda", [{"name": "L", "faces": [SQUARE], "diffuse": (1, 1, 1), "emissive": (1, 1, 1)}]
    )
    proc = run_cli(str(stage), "--no-preview", "-q", cwd=tmp_path)
    assert proc.returncode == 0 and "clamped to 0.999" in proc.stderr


def test_a_warning_met_again_prints_once_with_its_count():
    """The instances of one prototype (a PointInstancer's pawns) each warn of the same prim: the CLI prints each
    distinct warning once, first-met order, with its count where it came more than once."""
    from warprad.cli import distinct_warnings

    a, b = "/P/Render: reflectance above 0.999 clamped to 0.999", "/Q: 100 face(s) have zero area"
    assert distinct_warnings([a, b, a, a]) == [f"{a} (3 times)", b]
    assert distinct_warnings([]) == []
