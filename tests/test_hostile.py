"""Hostile input (issue 17): outputs, transactions, lights, sizes, float32 range, composition, mesh order.

Each refusal is checked as the command line shows it: exit 2, one line
``warprad: error: PATH: MESSAGE`` with no traceback, and the input (and any
previous output) unchanged. The CLI runs in-process (``warprad.cli.main``) so
that writes can be made to fail and signals can land mid-write.
"""

import errno
import hashlib
import os
import signal
import socket
import stat
from pathlib import Path

import numpy as np
import pytest
from conftest import CORNELL, author_stage, box_faces
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux

import warprad
from warprad import cli, files, preflight
from warprad.errors import WarpradError
from warprad.usd_in import read_scene

SQUARE = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
FAST = ["-q", "--rays-per-patch", "16", "--no-refine"]


def squares(path, scale=1.0, offset=0.0):
    """A receiver (rho 0.5) under an emitter (E = 1), unit squares one apart, times ``scale`` plus ``offset``."""
    place = lambda face: [tuple(offset + scale * c for c in p) for p in face]  # noqa: E731
    return author_stage(
        path,
        [
            {"name": "Receiver", "faces": [place(SQUARE)], "diffuse": (0.5,) * 3},
            {
                "name": "Emitter",
                "faces": [place([(0, 0, 1), (0, 1, 1), (1, 1, 1), (1, 0, 1)])],
                "diffuse": (0, 0, 0),
                "emissive": (1, 1, 1),
            },
        ],
    )


def snapshot(folder: Path) -> dict:
    """Every entry under ``folder``: its kind and, for regular files, mode and content hash."""
    out = {}
    for p in sorted(folder.rglob("*")):
        st = os.lstat(p)
        kind = stat.S_IFMT(st.st_mode)
        digest = (
            hashlib.sha256(p.read_bytes()).hexdigest()
            if stat.S_ISREG(st.st_mode)
            else os.readlink(p)
            if p.is_symlink()
            else ""
        )
        out[str(p.relative_to(folder))] = (kind, stat.S_IMODE(st.st_mode), digest)
    return out


def run(capfd, *args):
    """(exit status, stderr lines) of the command line run in this process."""
    code = cli.main([str(a) for a in args])
    return code, capfd.readouterr().err.strip().splitlines()


def assert_refused(capfd, args, message, folder=None):
    before = snapshot(folder) if folder else None
    code, lines = run(capfd, *args)
    assert code == 2, (args, lines)
    assert len(lines) == 1 and lines[0].startswith("warprad: error: "), lines
    assert "Traceback" not in lines[0] and message in lines[0], (message, lines[0])
    if folder:
        assert snapshot(folder) == before  # nothing written, nothing replaced
    return lines[0]


def temporaries(folder: Path) -> list:
    return sorted(p.name for p in folder.rglob("*.tmp"))


# ---- 1, 5: where outputs may go ----


def test_outputs_that_are_not_regular_files_are_refused_before_the_bake(tmp_path, capfd):
    stage = squares(tmp_path / "in.usda")
    os.mkfifo(tmp_path / "fifo.usda")
    server = socket.socket(socket.AF_UNIX)
    server.bind(str(tmp_path / "sock.usda"))
    (tmp_path / "folder.usda").mkdir()
    try:
        assert_refused(capfd, [stage, "-o", "/dev/null", "--no-preview"], "output path is a character device", tmp_path)
        assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
        assert_refused(capfd, [stage, "-o", tmp_path / "fifo.usda", "--no-preview"], "output path is a FIFO", tmp_path)
        assert_refused(
            capfd, [stage, "-o", tmp_path / "sock.usda", "--no-preview"], "output path is a socket", tmp_path
        )
        assert_refused(capfd, [stage, "-o", tmp_path / "folder.usda"], "output path is a folder", tmp_path)
        assert_refused(capfd, [stage, "--preview", "/dev/null"], "preview path is a character device", tmp_path)
        assert_refused(
            capfd,
            [stage, "--no-preview", "--export-form-factors", tmp_path / "fifo.usda"],
            "form factors path is a FIFO",
            tmp_path,
        )
    finally:
        server.close()


def test_a_read_only_output_is_refused_and_left_as_it_is(tmp_path, capfd):
    stage = squares(tmp_path / "in.usda")
    old = tmp_path / "out.usda"
    old.write_text("previous\n")
    old.chmod(0o444)
    line = assert_refused(capfd, [stage, "-o", old, "--no-preview"], "output file is read-only (mode 0444)", tmp_path)
    assert str(old) in line
    assert old.read_text() == "previous\n" and stat.S_IMODE(old.stat().st_mode) == 0o444


def test_outputs_that_collide_with_each_other_or_the_input_are_refused(tmp_path, capfd):
    stage = squares(tmp_path / "in.usda")
    out = tmp_path / "x.usda"
    (tmp_path / "link.usda").symlink_to(stage)
    (tmp_path / "old.usda").write_text("previous\n")
    os.link(tmp_path / "old.usda", tmp_path / "hard.png")
    (tmp_path / "preview_link.png").symlink_to(out)
    cases = {
        "-o = --preview": ([stage, "-o", out, "--preview", out], "preview path is the same file as the output path"),
        "-o = npz": (
            [stage, "-o", out, "--no-preview", "--export-form-factors", out],
            "form factors path is the same file as the output path",
        ),
        "preview = npz": (
            [stage, "-o", out, "--preview", tmp_path / "p.png", "--export-form-factors", tmp_path / "p.png"],
            "form factors path is the same file as the preview path",
        ),
        "preview is a link to -o": (
            [stage, "-o", out, "--preview", tmp_path / "preview_link.png"],
            "same file as the output",
        ),
        "hard link": (
            [stage, "-o", tmp_path / "old.usda", "--preview", tmp_path / "hard.png"],
            "same file as the output",
        ),
        "-o links to the input": ([stage, "-o", tmp_path / "link.usda"], "output path is the input file"),
        "relative spelling of the input": (
            [stage, "-o", tmp_path / "sub" / ".." / "in.usda"],
            "output path is the input file",
        ),
    }
    (tmp_path / "sub").mkdir()
    for args, message in cases.values():
        assert_refused(capfd, args, message, tmp_path)
    assert not out.exists()


def test_an_output_onto_a_layer_the_stage_is_made_of_is_refused(tmp_path, capfd):
    base = squares(tmp_path / "base.usda")
    shot = tmp_path / "shot.usda"
    shot.write_text("#usda 1.0\n(\n    subLayers = [@./base.usda@]\n)\n")
    line = assert_refused(
        capfd, [shot, "-o", base, *FAST], "output path is a layer the input stage is composed of", tmp_path
    )
    assert str(base) in line


def test_a_symlinked_output_writes_its_target_and_stays_a_link(tmp_path, capfd):
    stage = squares(tmp_path / "in.usda")
    target_dir = tmp_path / "real"
    target_dir.mkdir()
    (target_dir / "out.usda").write_text("previous\n")
    (tmp_path / "out.usda").symlink_to(target_dir / "out.usda")
    (tmp_path / "dangling.png").symlink_to(target_dir / "new.png")
    code, lines = run(capfd, stage, "-o", tmp_path / "out.usda", "--preview", tmp_path / "dangling.png", *FAST)
    assert code == 0, lines
    assert (tmp_path / "out.usda").is_symlink() and (tmp_path / "dangling.png").is_symlink()
    assert "primvars:radiosity" in (target_dir / "out.usda").read_text()
    assert (target_dir / "new.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert temporaries(tmp_path) == []


def test_a_symlink_onto_another_filesystem_writes_there(tmp_path, capfd):
    other = Path("/dev/shm")
    if not other.is_dir() or os.stat(other).st_dev == os.stat(tmp_path).st_dev or not os.access(other, os.W_OK):
        pytest.skip("no writable second filesystem at /dev/shm")
    stage = squares(tmp_path / "in.usda")
    target = other / f"warprad-test-{os.getpid()}.usda"
    (tmp_path / "out.usda").symlink_to(target)
    try:
        code, lines = run(capfd, stage, "-o", tmp_path / "out.usda", "--no-preview", *FAST)
        assert code == 0, lines  # the temporary went beside the target, so no cross-device rename
        assert "primvars:radiosity" in target.read_text()
        assert not list(other.glob(f".{target.name}.*.tmp"))
    finally:
        target.unlink(missing_ok=True)


def test_an_unwritable_folder_is_found_before_the_bake(tmp_path, capfd, monkeypatch):
    stage = squares(tmp_path / "in.usda")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        if os.access(locked, os.W_OK):
            pytest.skip("running as a user who can write anywhere")
        monkeypatch.setattr("warprad.pipeline.bake", lambda *a, **k: pytest.fail("the bake ran"))
        assert_refused(
            capfd, [stage, "-o", locked / "out.usda", "--no-preview"], "cannot write: Permission denied", tmp_path
        )
    finally:
        locked.chmod(0o755)


# ---- 6: all outputs of a run or none ----


@pytest.fixture
def previous_run(tmp_path, capfd):
    """A stage baked once with all three outputs: (stage, output args, snapshot of the folder)."""
    stage = squares(tmp_path / "in.usda")
    outputs = [
        "-o",
        tmp_path / "out.usda",
        "--preview",
        tmp_path / "out.png",
        "--export-form-factors",
        tmp_path / "ff.npz",
    ]
    code, lines = run(capfd, stage, *outputs, *FAST, "--seed", "1")
    assert code == 0, lines
    return stage, outputs, snapshot(tmp_path)


def _fail_on_call(monkeypatch, module, name, call, action):
    """Make ``module.name`` run ``action`` on its ``call``-th call (1-based), the original otherwise."""
    original = getattr(module, name)
    calls = []

    def wrapped(*args, **kwargs):
        calls.append(1)
        if len(calls) == call:
            return action(original, *args, **kwargs)
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, wrapped)
    return calls


def _disk_full(original, *args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_a_failed_png_write_leaves_the_previous_outputs_and_no_temporaries(tmp_path, capfd, previous_run, monkeypatch):
    stage, outputs, before = previous_run
    from PIL import Image

    _fail_on_call(monkeypatch, Image.Image, "save", 1, _disk_full)
    line = assert_refused(capfd, [stage, *outputs, *FAST], "cannot write: No space left on device")
    assert str(tmp_path / "out.png") in line
    assert snapshot(tmp_path) == before and temporaries(tmp_path) == []


def test_a_failed_npz_write_leaves_the_previous_outputs(tmp_path, capfd, previous_run, monkeypatch):
    stage, outputs, before = previous_run
    _fail_on_call(monkeypatch, files.os, "fsync", 3, _disk_full)  # layer, preview, then the npz
    line = assert_refused(capfd, [stage, *outputs, *FAST], "cannot write: No space left on device")
    assert str(tmp_path / "ff.npz") in line
    assert snapshot(tmp_path) == before and temporaries(tmp_path) == []


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_a_signal_while_writing_leaves_the_previous_outputs(tmp_path, capfd, previous_run, monkeypatch, signum):
    stage, outputs, before = previous_run
    from PIL import Image

    def signal_then_write(original, *args, **kwargs):
        os.kill(os.getpid(), signum)  # lands while the PNG's temporary is being written
        return original(*args, **kwargs)

    _fail_on_call(monkeypatch, Image.Image, "save", 1, signal_then_write)
    code, lines = run(capfd, stage, *outputs, *FAST)
    assert code == 128 + signum
    assert lines == [f"warprad: interrupted ({signal.Signals(signum).name}); nothing was written"]
    assert snapshot(tmp_path) == before and temporaries(tmp_path) == []


def test_a_signal_during_the_renames_waits_until_all_are_done(tmp_path, capfd, previous_run, monkeypatch):
    stage, outputs, before = previous_run

    def signal_then_rename(original, *args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        return original(*args, **kwargs)

    names = ("out.usda", "out.png", "ff.npz")
    inodes = [os.stat(tmp_path / name).st_ino for name in names]
    _fail_on_call(monkeypatch, files.os, "replace", 1, signal_then_rename)
    code, lines = run(capfd, stage, *outputs, *FAST, "--seed", "2")
    assert code == 128 + signal.SIGTERM
    assert lines == ["warprad: interrupted (SIGTERM); the outputs were written"]
    replaced = [name for name, inode in zip(names, inodes, strict=True) if os.stat(tmp_path / name).st_ino != inode]
    assert replaced == list(names)  # all three renamed before the signal was acted on
    assert snapshot(tmp_path)["out.usda"] != before["out.usda"] and temporaries(tmp_path) == []


def test_a_failed_rename_puts_back_the_files_already_renamed(tmp_path, capfd, previous_run, monkeypatch):
    stage, outputs, before = previous_run
    _fail_on_call(monkeypatch, files.os, "replace", 2, lambda original, *a, **k: _disk_full(original))
    assert_refused(capfd, [stage, *outputs, *FAST, "--seed", "2"], "cannot write")
    assert snapshot(tmp_path) == before and temporaries(tmp_path) == []


def test_write_atomic_keeps_the_replaced_files_mode(tmp_path):
    target = tmp_path / "f.bin"
    target.write_bytes(b"old")
    target.chmod(0o640)
    files.write_atomic(target, lambda f: f.write(b"new"))
    assert target.read_bytes() == b"new" and stat.S_IMODE(target.stat().st_mode) == 0o640
    with pytest.raises(WarpradError, match="cannot write: No space left on device"):
        files.write_atomic(target, lambda f: _disk_full(None))
    assert target.read_bytes() == b"new" and temporaries(tmp_path) == []


# ---- 4: lights ----


def light_stage(path, kind, **inputs):
    """The squares stage plus one UsdLux light of ``kind`` at /World/Light with the given inputs."""
    squares(path)
    stage = Usd.Stage.Open(str(path))
    light = getattr(UsdLux, kind).Define(stage, "/World/Light")
    for name, value in inputs.items():
        attr = light.GetPrim().GetAttribute(f"inputs:{name}")
        if not attr:
            attr = light.GetPrim().CreateAttribute(f"inputs:{name}", Sdf.ValueTypeNames.Float)
        attr.Set(Gf.Vec3f(*value) if isinstance(value, tuple) else value)
    stage.GetRootLayer().Save()
    return path


LIGHT_TYPES = ("DomeLight", "DistantLight", "RectLight", "DiskLight", "SphereLight", "CylinderLight")
NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize("kind", LIGHT_TYPES)
def test_lights_with_impossible_inputs_are_refused_naming_the_prim(tmp_path, capfd, kind):
    bad = {
        "intensity": (-1.0, "inputs:intensity must be >= 0 (it is -1)"),
        "intensity_nan": (NAN, "inputs:intensity must be finite (it is nan)"),
        "exposure": (INF, "inputs:exposure must be finite"),
        "color": ((1.0, -0.5, 1.0), "inputs:color must be >= 0 (it is (1, -0.5, 1))"),
        "color_nan": ((1.0, NAN, 1.0), "inputs:color must be finite"),
        "diffuse": (-2.0, "inputs:diffuse must be >= 0"),
    }
    for name, (value, message) in bad.items():
        path = light_stage(tmp_path / f"{kind}_{name}.usda", kind, **{name.split("_")[0]: value})
        line = assert_refused(capfd, [path, "--no-preview"], message, tmp_path)
        assert f"{path}: /World/Light: " in line


def test_light_sizes_and_angles_out_of_range_are_refused(tmp_path, capfd):
    cases = {
        ("DistantLight", "angle", -1.0): "inputs:angle must be within [0, 180] (it is -1)",
        ("DistantLight", "angle", NAN): "inputs:angle must be finite",
        ("DistantLight", "angle", 200.0): "inputs:angle must be within [0, 180]",
        ("RectLight", "width", -1.0): "inputs:width must be >= 0",
        ("DiskLight", "radius", NAN): "inputs:radius must be finite",
        ("SphereLight", "radius", -0.1): "inputs:radius must be >= 0",
        ("CylinderLight", "length", INF): "inputs:length must be finite",
    }
    for (kind, name, value), message in cases.items():
        path = light_stage(tmp_path / f"{kind}_{name}_{value}.usda", kind, **{name: value})
        assert_refused(capfd, [path, "--no-preview"], message, tmp_path)
    path = light_stage(tmp_path / "cold.usda", "DomeLight", enableColorTemperature=True, colorTemperature=-5.0)
    assert_refused(capfd, [path, "--no-preview"], "inputs:colorTemperature must be > 0", tmp_path)


@pytest.mark.parametrize("exposure", [200.0, 2000.0])
def test_a_light_whose_radiance_overflows_float32_is_refused(tmp_path, capfd, exposure):
    path = light_stage(tmp_path / "bright.usda", "DomeLight", exposure=exposure)
    line = assert_refused(capfd, [path, "--no-preview"], "the light's radiance", tmp_path)
    assert "where the radiosity would overflow the float32 outputs" in line and "/World/Light" in line


def test_a_negative_exposure_dims_the_dome(tmp_path):
    """Negative exposure is a dimmer light, not an error: B is linear in the dome, so the dome's share of the
    receiver's radiosity at 2^-3 is an eighth of its share at 2^0 (same rays, same seed)."""
    bake = lambda path: warprad.bake(path, rays_per_patch=64, refine_threshold=None, tolerance=1e-10)  # noqa: E731
    none = bake(squares(tmp_path / "none.usda"))
    full = bake(light_stage(tmp_path / "full.usda", "DomeLight", exposure=0.0))
    dim = bake(light_stage(tmp_path / "dim.usda", "DomeLight", exposure=-3.0))
    np.testing.assert_allclose(dim.scene.dome_radiance, full.scene.dome_radiance / 8, rtol=1e-12)
    receiver = full.patches.face == 0
    full_share = full.patch_radiosity[receiver] - none.patch_radiosity[receiver]
    dim_share = dim.patch_radiosity[receiver] - none.patch_radiosity[receiver]
    assert full_share.min() > 0
    np.testing.assert_allclose(dim_share, full_share / 8, rtol=1e-6)


# ---- 7: degenerate topology ----


def raw_mesh_stage(path, counts, indices, holes=None):
    stage = Usd.Stage.CreateNew(str(path))
    mesh = UsdGeom.Mesh.Define(stage, "/World/M")
    mesh.CreatePointsAttr([Gf.Vec3f(*p) for p in SQUARE + [(0.5, 0.5, 1)]])
    mesh.CreateFaceVertexCountsAttr(counts)
    mesh.CreateFaceVertexIndicesAttr(indices)
    if holes is not None:
        mesh.CreateHoleIndicesAttr(holes)
    stage.GetRootLayer().Save()
    return path


def test_stages_with_nothing_to_bake_or_self_contradicting_counts_get_one_line(tmp_path, capfd):
    lines_only = raw_mesh_stage(tmp_path / "lines.usda", [2, 2], [0, 1, 2, 3])
    all_holes = raw_mesh_stage(tmp_path / "holes.usda", [4], [0, 1, 2, 3], holes=[0])
    negative = raw_mesh_stage(tmp_path / "negative.usda", [-1, 5], [0, 1, 2, 3])
    for path in (lines_only, all_holes):
        assert_refused(
            capfd, [path, "--no-preview"], "no polygon of three or more vertices that is not a hole", tmp_path
        )
    assert_refused(
        capfd, [negative, "--no-preview"], "/World/M: faceVertexCounts has a negative count (-1) at face 0", tmp_path
    )


# ---- 8: sizes that must fail fast ----


def test_a_patch_size_that_cannot_fit_fails_before_any_allocation(tmp_path, capfd, monkeypatch):
    monkeypatch.setattr("warprad.pipeline.init_warp", lambda *a: pytest.fail("got as far as loading kernels"))
    monkeypatch.setattr("warprad.pipeline.make_patches", lambda *a, **k: pytest.fail("got as far as cutting patches"))
    line = assert_refused(
        capfd, [CORNELL, "-o", tmp_path / "o.usda", "--patch-size", "1e-4"], "patches at patch size 0.0001", tmp_path
    )
    needed = float(line.split("would need about ")[1].split(" GB")[0])
    patches = float(line.split(f"{CORNELL}: ")[1].split(" patches")[0])
    # The box's 19 faces (555 mm walls) at 1e-4 mm: about 2 x (5.55e6)^2 patches per wall; each costs BYTES_PER_PATCH
    # and its 512 links BYTES_PER_LINK each.
    assert patches > 1e14
    assert needed == pytest.approx(
        patches * (preflight.BYTES_PER_PATCH + 512 * preflight.BYTES_PER_LINK) / 1e9, rel=1e-2
    )


def test_a_stage_too_big_to_read_fails_before_its_points_are_read(tmp_path, capfd, monkeypatch):
    n = 200
    stage = Usd.Stage.CreateNew(str(tmp_path / "big.usdc"))
    mesh = UsdGeom.Mesh.Define(stage, "/Big")
    mesh.CreateFaceVertexCountsAttr(np.full(n * n, 4, dtype=np.int32).tolist())
    mesh.CreateFaceVertexIndicesAttr(np.zeros(4 * n * n, dtype=np.int32).tolist())
    mesh.CreatePointsAttr([Gf.Vec3f(0, 0, 0)])
    stage.GetRootLayer().Save()
    monkeypatch.setattr("warprad.usd_in._MeshReader.add", lambda *a, **k: pytest.fail("read a mesh"))
    line = assert_refused(
        capfd,
        [tmp_path / "big.usdc", "--max-memory", "0.1", "--rays-per-patch", "64", "--no-clusters"],
        f"{2 * n * n} triangles (one patch each at least, 64 rays per patch)",
        tmp_path,
    )
    triangles = 2 * n * n  # at least one patch each: read, patch and 64 links per triangle
    needed = triangles * (preflight.READ_BYTES_PER_TRIANGLE + preflight.BYTES_PER_PATCH + 64 * preflight.BYTES_PER_LINK)
    assert f"would need about {needed / 1e9:.3g} GB" in line and "over the 0.1 GB budget (--max-memory)" in line
    # With clusters (the default) small faces may share patches: before reading, only reading them counts.
    line = assert_refused(
        capfd, [tmp_path / "big.usdc", "--max-memory", "0.05"], f"{triangles} triangles would need", tmp_path
    )
    assert f"would need about {triangles * preflight.READ_BYTES_PER_TRIANGLE / 1e9:.3g} GB" in line


def test_the_patch_estimate_bounds_the_bake_it_predicts(tmp_path):
    """On the Cornell box the estimate bounds the patches from above, by 19 % (2916 for 2446: the faces
    meshed anew by warprad.polygons get fewer than the grid's k^2 per triangle), and the links too."""
    result = warprad.bake(CORNELL, patch_size_rel=1 / 16, rays_per_patch=64, refine_threshold=None)
    predicted = preflight.patch_count(result.scene, result.patches.patch_size)
    assert result.patches.count <= predicted <= 1.25 * result.patches.count
    assert predicted * min(64, predicted) >= result.form_factors.nnz
    with pytest.raises(WarpradError, match="over the 1e-06 GB budget"):
        warprad.bake(CORNELL, max_memory_gb=1e-6)


# ---- 9: float32 range ----


def test_scenes_beyond_float32s_range_are_refused(tmp_path, capfd):
    for scale in (1e13, 1e-14):
        path = squares(tmp_path / f"s{scale:g}.usda", scale)
        assert_refused(capfd, [path, "--no-preview"], "outside what float32 ray tracing can resolve", tmp_path)


@pytest.mark.parametrize(
    ("scale", "offset", "warned"),
    [
        (1.0, 0.0, None),
        (1e6, 0.0, None),
        (1e12, 0.0, "near the limits of float32"),
        (1e-13, 0.0, "near the limits of float32"),
        (1.0, 1e3, "rounded to"),
        (1.0, 1.0, None),
    ],
)
def test_scenes_near_float32s_limits_get_a_warning(tmp_path, scale, offset, warned):
    from warprad.raytrace import RAY_OFFSET_REL

    scene = read_scene(squares(tmp_path / "s.usda", scale, offset))
    preflight.check_float32_range(scene, RAY_OFFSET_REL)
    precision = [w for w in scene.warnings if "float32" in w]
    if warned is None:
        assert precision == []
    else:
        assert len(precision) >= 1 and warned in precision[0]


def test_an_offset_moved_into_a_transform_keeps_its_precision(tmp_path):
    from warprad.raytrace import RAY_OFFSET_REL

    path = author_stage(
        tmp_path / "t.usda", [{"name": "R", "faces": [SQUARE], "translate": (1e3, 1e3, 1e3), "emissive": (1,) * 3}]
    )
    scene = read_scene(path)
    preflight.check_float32_range(scene, RAY_OFFSET_REL)
    assert not [w for w in scene.warnings if "float32" in w]


# ---- 10: composition and unreadable USD ----


def composed_stage(folder: Path) -> Path:
    squares(folder / "base.usda")
    path = folder / "shot.usda"
    path.write_text("""#usda 1.0
(
    subLayers = [@./base.usda@, @./missing_sub.usda@]
)
over "World" (
    references = @./missing_ref.usda@
)
{
    over "Receiver" (
        payload = @./missing_payload.usda@
    ) {}
}
""")
    return path


def test_missing_composition_arcs_are_warnings_naming_asset_and_prim(tmp_path, capfd):
    path = composed_stage(tmp_path)
    code, lines = run(capfd, path, "-o", tmp_path / "o.usda", *FAST, "--no-preview")
    assert code == 0
    composition = [line for line in lines if "composition:" in line]
    assert len(composition) == 3 and all(
        line.startswith(f"warprad: warning: {path}: composition: ") for line in composition
    )
    text = "\n".join(composition)
    assert "missing_sub.usda" in text and "/World: " in text and "missing_ref.usda" in text
    assert "/World/Receiver: " in text and "missing_payload.usda" in text
    assert not any("_ReportErrors" in line for line in lines)  # USD's raw warnings are not printed as well


def test_strict_makes_composition_problems_errors(tmp_path, capfd):
    path = composed_stage(tmp_path)
    line = assert_refused(capfd, [path, "--strict", "--no-preview"], "composition error: ", tmp_path)
    assert "(and 2 more)" in line
    with pytest.raises(WarpradError, match="composition error"):
        warprad.bake(path, strict=True)


def test_a_file_that_is_not_usd_reports_the_reason(tmp_path, capfd):
    (tmp_path / "bad.usda").write_text("this is not a USD file\n")
    line = assert_refused(capfd, [tmp_path / "bad.usda"], "cannot read USD: ", tmp_path)
    assert "is not a valid usda layer" in line and "pxrInternal" not in line and "line 323" not in line


# ---- 12: mesh order ----


def test_mesh_order_changes_values_only_within_the_solvers_error_bound(tmp_path):
    """Rays are keyed per patch, so reversing the prims changes only the Gauss-Seidel order: the two answers
    differ by no more than the sum of the two solves' relative error bounds (measured: 9e-8 of max B at the
    default tolerance, bounds 6e-6 each; 3e-14 at 1e-12), as docs/input-errors.md states."""
    walls = box_faces(n=2)
    meshes = [
        {"name": f"W{i}", "faces": wall, "diffuse": (0.7,) * 3, **({"emissive": (1,) * 3} if i == 0 else {})}
        for i, wall in enumerate(walls)
    ]
    forward, backward = author_stage(tmp_path / "f.usda", meshes), author_stage(tmp_path / "b.usda", meshes[::-1])

    def by_name(path, tolerance):
        result = warprad.bake(path, rays_per_patch=64, refine_threshold=None, tolerance=tolerance)
        faces = {
            m.prim_path: result.face_radiosity[m.first_face : m.first_face + m.face_count] for m in result.scene.meshes
        }
        return faces, result.summary["solver_relative_error_bound"]

    for tolerance in (1e-5, 1e-12):
        (a, bound_a), (b, bound_b) = by_name(forward, tolerance), by_name(backward, tolerance)
        assert sorted(a) == sorted(b)
        worst = max(float(np.abs(a[k] - b[k]).max()) for k in a) / max(float(np.abs(v).max()) for v in a.values())
        assert worst <= bound_a + bound_b, (tolerance, worst, bound_a, bound_b)
