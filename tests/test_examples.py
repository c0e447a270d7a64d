"""The examples run end to end and do what they say."""

import os
import subprocess
import sys

import numpy as np
from conftest import ROOT
from pxr import Usd, UsdGeom


def run_example(name, *args, cwd):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / name), *map(str, args)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_rect_light_room_is_lit_by_its_rect_light_alone(tmp_path):
    run_example("rect_light_room.py", tmp_path, cwd=tmp_path)
    stage = Usd.Stage.Open(str(tmp_path / "rect_light_room.radiosity.usda"))
    walls = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/Room/Walls")).GetPrimvar("radiosity").Get()
    assert np.asarray(walls).min() > 0
    assert (tmp_path / "rect_light_room.radiosity.png").is_file()


def test_instanced_props_and_a_shot_layer(tmp_path):
    out = run_example("instanced_props.py", tmp_path, cwd=tmp_path)
    assert out.count("instance ") == 5
    shot_dir = tmp_path / "shot"
    shot = run_example(
        "bake_shot.py", tmp_path / "instanced_props.usda", shot_dir, "--rays-per-patch", "128", cwd=tmp_path
    ).strip()
    stage = Usd.Stage.Open(shot)
    crates = [
        UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(f"/Set/Crate_{i}/Geom")).GetPrimvar("radiosity").Get() for i in range(3)
    ]
    assert all(c is not None for c in crates)
    assert not np.allclose(crates[0], crates[1])  # instances lit differently keep different bakes
    assert len(stage.GetPrimAtPath("/WarpradInstances").GetChildren()) == 5
    assert stage.GetRootLayer().customLayerData["bake"]["patches"] > 0
