"""An installed (not editable) warprad bakes its bundled Cornell box from an empty folder.

Builds the wheel, installs it with its dependencies into a fresh venv (no
system site-packages, nothing of this checkout on sys.path) and runs
``python -m warprad`` with no stage argument. It takes about a minute and needs
pip to find the dependencies (a local wheelhouse or index, or the network), so
it runs only with ``WARPRAD_TEST_WHEEL=1``; it skips when pip cannot install.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from pxr import Usd, UsdGeom

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.skipif(
    os.environ.get("WARPRAD_TEST_WHEEL") != "1", reason="builds and installs a wheel (~1 min); set WARPRAD_TEST_WHEEL=1"
)


def run(args, cwd, timeout=600):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def test_installed_wheel_bakes_the_bundled_box_in_an_empty_folder(tmp_path):
    # built from a copy: setuptools leaves build/ in the source tree, whose stale files a later wheel would carry
    source = tmp_path / "source"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(".git", "build", "*.egg-info", "__pycache__", ".venv"))
    wheels = tmp_path / "wheels"
    built = run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(source)], source)
    assert built.returncode == 0, built.stderr
    (wheel,) = wheels.glob("warprad-*.whl")
    venv = tmp_path / "venv"
    assert run([sys.executable, "-m", "venv", str(venv)], tmp_path).returncode == 0
    python = venv / "bin" / "python"
    installed = run([str(python), "-m", "pip", "install", "-q", str(wheel)], tmp_path)
    if installed.returncode != 0:
        pytest.skip(f"pip cannot install the dependencies here: {installed.stderr.strip().splitlines()[-1:]}")
    empty = tmp_path / "empty"
    empty.mkdir()
    where = run([str(python), "-c", "import warprad; print(warprad.__file__)"], empty)
    assert str(venv) in where.stdout, where.stdout + where.stderr  # the installed copy, not this checkout
    baked = run(
        [str(python), "-m", "warprad", "-q", "--patch-size-rel", "0.25", "--rays-per-patch", "64", "--no-refine"], empty
    )
    assert baked.returncode == 0, baked.stderr
    assert sorted(p.name for p in empty.iterdir()) == ["cornell_box.radiosity.png", "cornell_box.radiosity.usda"]
    layer = Usd.Stage.Open(str(empty / "cornell_box.radiosity.usda"))
    lit = [p for p in layer.Traverse() if p.IsA(UsdGeom.Mesh) and p.GetAttribute("primvars:radiosity").HasValue()]
    assert lit and max(max(v) for p in lit for v in p.GetAttribute("primvars:radiosity").Get()) > 0
