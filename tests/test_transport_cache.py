"""The transport cache (warprad.transport_cache): a relight must write what a full bake writes.

Every relight here is compared with a full bake of the same changed stage made
without a cache: primvars:radiosity (and its noise) within 1e-6 relative, the
bound issue 16 sets (the relight sums stored iterates where the bake sweeps, so
they agree to float64 rounding, ~1e-15, not bit for bit). Changes the rays
depend on must miss, with the reason naming what changed; a damaged entry must
be a warning and a correct bake.
"""

import json
import threading
from pathlib import Path

import numpy as np
import pytest
from conftest import bind_albedo_texture, write_image
from pxr import Usd, UsdGeom

from warprad import transport_cache as tc
from warprad.pipeline import bake

BOX = Path(__file__).resolve().parents[1] / "warprad" / "data" / "cornell_box.usda"
FAST = {"patch_size_rel": 1.0 / 10.0, "rays_per_patch": 64, "refine_threshold": None}
RTOL = 1e-6

BASE = """#usda 1.0
(
    subLayers = [@{box}@]
)

over "CornellBox"
{{
    def RectLight "Key"
    {{
        float inputs:width = 100
        float inputs:height = 80
        float inputs:intensity = 20
        double3 xformOp:translate = (278, 450, 250)
        float xformOp:rotateX = -90
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateX"]
    }}

    def DomeLight "Sky"
    {{
        float inputs:intensity = 0.5
        color3f inputs:color = (0.6, 0.7, 1.0)
    }}

    def DistantLight "Sun"
    {{
        float inputs:intensity = 0.5
        bool inputs:normalize = 1
        float inputs:angle = 1
        float xformOp:rotateY = 180
        float xformOp:rotateX = -25
        uniform token[] xformOpOrder = ["xformOp:rotateY", "xformOp:rotateX"]
    }}
}}
"""


def _variant(folder: Path, name: str, body: str) -> Path:
    """A stage that sublayers the base stage and changes ``body`` (overs on /CornellBox)."""
    path = folder / f"{name}.usda"
    body = body.replace("{ ", "{\n").replace(" }", "\n}")  # .usda wants a block's lines on their own
    path.write_text(f'#usda 1.0\n(\n    subLayers = [@./base.usda@]\n)\n\nover "CornellBox"\n{{\n{body}\n}}\n')
    return path


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("relight")
    (folder / "base.usda").write_text(BASE.format(box=BOX.as_posix()))
    return folder


@pytest.fixture(scope="module")
def cache(scene_dir):
    """A cache folder holding the base stage's entry."""
    folder = scene_dir / "cache"
    first = bake(scene_dir / "base.usda", cache=folder, **FAST)
    assert first.summary["transport_cache"]["hit"] is False
    return folder


def _copy_cache(cache, tmp_path) -> Path:
    copy = tmp_path / "cache"
    copy.mkdir()
    for entry in cache.glob("*.wrtc"):
        (copy / entry.name).write_bytes(entry.read_bytes())
    return copy


def _assert_same_bake(relit, full):
    assert relit.patches.count == full.patches.count
    scale = np.abs(full.face_radiosity).max()
    np.testing.assert_allclose(relit.face_radiosity, full.face_radiosity, rtol=RTOL, atol=1e-12 * scale)
    np.testing.assert_allclose(relit.face_noise, full.face_noise, rtol=RTOL, atol=1e-12 * scale)
    np.testing.assert_allclose(relit.point_radiosity, full.point_radiosity, rtol=RTOL, atol=1e-12 * scale)
    assert relit.display_scale == pytest.approx(full.display_scale, rel=RTOL)
    assert relit.solve.iterations == full.solve.iterations


def _layer_radiosity(result, path) -> dict:
    result.write(path)
    stage = Usd.Stage.Open(str(path))
    return {
        str(p.GetPath()): np.array(UsdGeom.PrimvarsAPI(p).GetPrimvar("radiosity").Get())
        for p in stage.Traverse()
        if p.IsA(UsdGeom.Mesh)
    }


CHANGES = {
    # the brightest channel kept: the small emitters' power balance, and so their sampling, stays
    "light colour": '    over "Key" { color3f inputs:color = (1, 0.45, 0.2) }',
    "emissive face": '    over "Materials" { over "Light" { over "PreviewSurface" {\n'
    "        color3f inputs:emissiveColor = (17, 3, 9) } } }",
    "wall albedo": '    over "Materials" { over "Red" { over "PreviewSurface" {\n'
    "        color3f inputs:diffuseColor = (0.2, 0.6, 0.7) } } }",
    "dome intensity": '    over "Sky" { float inputs:intensity = 2.5 }',
    "sun intensity": '    over "Sun" { float inputs:intensity = 2 }',
}


def test_a_new_power_balance_casts_the_shadow_rays_anew(scene_dir, cache, tmp_path):
    """The key 3x brighter next to the ceiling light: the small emitters' sampling follows their power, so the
    relight samples them as a full bake would (shadow rays only; the hemisphere rays' weights from their geometry)."""
    stage = _variant(scene_dir, "key_brighter", '    over "Key" { float inputs:intensity = 60 }')
    relit = bake(stage, cache=_copy_cache(cache, tmp_path), **FAST)
    status = relit.summary["transport_cache"]
    assert (
        status["hit"]
        and status["emitters_resampled"] == "/CornellBox/Key, /CornellBox/Light"
        and status["solve"] == "full"
    ), status
    assert relit.summary["rays_cast"] == relit.patches.count * 32  # emitter samples: rays_per_patch / 2
    _assert_same_bake(relit, bake(stage, **FAST))


@pytest.mark.parametrize("change", list(CHANGES))
def test_a_relight_writes_what_a_full_bake_writes(change, scene_dir, cache, tmp_path):
    stage = _variant(scene_dir, change.replace(" ", "_"), CHANGES[change])
    relit = bake(stage, cache=cache, **FAST)
    status = relit.summary["transport_cache"]
    assert status["hit"] is True, status
    # reflectance changes need the solve itself; light changes re-solve from the stored iterates
    assert status["solve"] == ("full" if change == "wall albedo" else "from stored iterates")
    assert relit.summary["rays_cast"] == 0 and relit.timings_s.get("form_factors") is None  # no ray was cast
    full = bake(stage, **FAST)
    _assert_same_bake(relit, full)
    base = bake(scene_dir / "base.usda", cache=cache, **FAST)
    lit = ~np.any(full.scene.face_emission > 0, axis=1)
    assert (
        np.abs(base.face_radiosity - relit.face_radiosity)[lit].max() > 0.01 * base.face_radiosity[lit].max()
    )  # it changed
    written, expected = _layer_radiosity(relit, tmp_path / "relit.usda"), _layer_radiosity(full, tmp_path / "full.usda")
    assert written.keys() == expected.keys()
    for path in written:
        np.testing.assert_allclose(
            written[path], expected[path], rtol=RTOL, atol=1e-7 * np.abs(full.face_radiosity).max()
        )


@pytest.mark.parametrize(
    "change, body, reason",
    [
        (
            "move mesh",
            '    over "ShortBlock" { double3 xformOp:translate = (0, 0, 20)\n'
            '        uniform token[] xformOpOrder = ["xformOp:translate"] }',
            "geometry changed: /CornellBox/ShortBlock points",
        ),
        (
            "move light",
            '    over "Key" { double3 xformOp:translate = (300, 450, 250) }',
            "a light moved: /CornellBox/Key",
        ),
        ("turn sun", '    over "Sun" { float xformOp:rotateX = -35 }', "a light moved: /CornellBox/Sun"),
    ],
)
def test_a_change_the_rays_depend_on_misses_and_says_why(change, body, reason, scene_dir, cache, tmp_path):
    folder = _copy_cache(cache, tmp_path)
    stage = _variant(scene_dir, change.replace(" ", "_"), body)
    result = bake(stage, cache=folder, **FAST)
    status = result.summary["transport_cache"]
    assert status["hit"] is False and status["reason"].startswith(reason), status
    again = bake(stage, cache=folder, **FAST)  # the miss stored the new geometry
    assert again.summary["transport_cache"]["hit"] is True
    _assert_same_bake(again, result)


@pytest.mark.parametrize(
    "change, body, reason",
    [
        (
            "hide block",
            '    over "ShortBlock" { token visibility = "invisible" }',
            "geometry changed: prims added or removed (-/CornellBox/ShortBlock)",
        ),
        (
            "double sided",
            '    over "TallBlock" { uniform bool doubleSided = 1 }',
            "geometry changed: /CornellBox/TallBlock doubleSided",
        ),
    ],
)
def test_visibility_and_sidedness_are_part_of_the_key(change, body, reason, scene_dir, cache, tmp_path):
    stage = _variant(scene_dir, change.replace(" ", "_"), body)
    result = bake(stage, cache=_copy_cache(cache, tmp_path), **FAST)
    assert result.summary["transport_cache"]["reason"] == reason


def test_solver_settings_are_not_part_of_the_key(scene_dir, cache):
    """A tighter tolerance needs sweeps the entry did not keep: still a hit, solved in full, as a bake solves."""
    stage = _variant(scene_dir, "tight", '    over "Sky" { float inputs:intensity = 1.5 }')
    relit = bake(stage, cache=cache, **dict(FAST, tolerance=1e-9))
    assert relit.summary["transport_cache"]["hit"] and relit.summary["transport_cache"]["solve"] == "full"
    _assert_same_bake(relit, bake(stage, **dict(FAST, tolerance=1e-9)))


def test_changed_ray_settings_miss(scene_dir, cache, tmp_path):
    folder = _copy_cache(cache, tmp_path)
    result = bake(scene_dir / "base.usda", cache=folder, **dict(FAST, rays_per_patch=32))
    assert result.summary["transport_cache"]["reason"] == "settings changed: rays_per_patch"
    assert len(list(folder.glob("*.wrtc"))) == 2  # one entry per key: both stay


@pytest.mark.parametrize(
    "damage, words",
    [
        ("corrupt", "checksum mismatch"),
        ("truncate", "truncated"),
        ("version", "another version"),
        ("garbage", "not a warprad"),
    ],
)
def test_a_damaged_entry_is_a_warning_and_a_correct_bake(damage, words, scene_dir, cache, tmp_path):
    folder = _copy_cache(cache, tmp_path)
    entry = next(folder.glob("*.wrtc"))
    data = bytearray(entry.read_bytes())
    if damage == "corrupt":
        data[len(data) // 2] ^= 0x40
    elif damage == "truncate":
        data = data[: len(data) - 1000]
    elif damage == "garbage":
        data[:8] = b"GARBAGE!"
    else:
        header, start = tc.read_header(entry)
        header["format"] = tc.FORMAT_VERSION + 1
        raw = json.dumps(header).encode()
        lead = tc.MAGIC + len(raw).to_bytes(8, "little") + raw + tc.zlib.crc32(raw).to_bytes(4, "little")
        arrays = bytes(data[start:])
        start = -(-len(lead) // tc.ALIGN) * tc.ALIGN
        data = bytearray(lead + bytes(start - len(lead)) + arrays)
    entry.write_bytes(bytes(data))
    result = bake(scene_dir / "base.usda", cache=folder, **FAST)
    warnings = [w for w in result.scene.warnings if "transport cache" in w]
    assert len(warnings) == 1 and words in warnings[0], result.scene.warnings
    assert result.summary["transport_cache"]["hit"] is False
    _assert_same_bake(result, bake(scene_dir / "base.usda", **FAST))
    assert bake(scene_dir / "base.usda", cache=folder, **FAST).summary["transport_cache"]["hit"] is True  # replaced


def test_refinement_is_reused_and_the_test_on_the_new_light_reported(scene_dir, tmp_path):
    """Every light twice as bright: the pilot (relative to the display level) refines the same faces."""
    settings = dict(FAST, refine_threshold=0.2)
    folder = tmp_path / "cache"
    made = bake(scene_dir / "base.usda", cache=folder, **settings)
    assert made.summary["refined_faces"] > 0
    stage = _variant(
        scene_dir,
        "twice",
        '    over "Key" { float inputs:intensity = 40 }\n    over "Sky" { float inputs:intensity = 1 }\n'
        '    over "Sun" { float inputs:intensity = 1 }\n'
        '    over "Materials" { over "Light" { over "PreviewSurface" {\n'
        "        color3f inputs:emissiveColor = (34, 24, 8) } } }",
    )
    relit = bake(stage, cache=folder, **settings)
    status = relit.summary["transport_cache"]
    assert status["hit"] and status["refinement_reused"] and status["refine_test_changed_faces"] == 0, status
    full = bake(stage, **settings)
    assert full.summary["refined_faces"] == relit.summary["refined_faces"]
    _assert_same_bake(relit, full)


def test_two_writers_at_once_leave_one_whole_entry(tmp_path):
    path = tmp_path / "entry.wrtc"
    arrays = [{"a": np.full(1 << 20, k, dtype=np.float64)} for k in range(4)]
    threads = [threading.Thread(target=tc.write_entry, args=(path, "key", {}, a, {})) for a in arrays]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    header, start = tc.read_header(path)
    values = tc.read_arrays(path, header, start)["a"]
    assert values.size == 1 << 20 and np.all(values == values[0]) and values[0] in range(4)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["entry.wrtc"]  # no temporary left


def test_pruning_keeps_the_newest_within_the_size(tmp_path):
    import os
    import time

    for k in range(3):
        tc.write_entry(tmp_path / f"{k}.wrtc", str(k), {}, {"a": np.zeros(1 << 17)}, {})  # 1 MB each
        os.utime(tmp_path / f"{k}.wrtc", (time.time() + k, time.time() + k))
    tc.TransportCache(tmp_path, max_gb=2.5e-3).prune()
    assert sorted(p.name for p in tmp_path.glob("*.wrtc")) == ["1.wrtc", "2.wrtc"]


def test_checksum_sees_a_flipped_bit_and_moved_blocks():
    data = np.random.default_rng(0).integers(0, 255, 3 * 8 * tc.CHECKSUM_BLOCK + 5, dtype=np.uint8)
    reference = tc.checksum(data)
    flipped = data.copy()
    flipped[-3] ^= 1
    block = 8 * tc.CHECKSUM_BLOCK
    swapped = np.concatenate([data[block : 2 * block], data[:block], data[2 * block :]])
    assert (
        tc.checksum(flipped) != reference
        and tc.checksum(swapped) != reference
        and tc.checksum(data.copy()) == reference
    )


def test_the_command_line_says_hit_or_miss_and_why(scene_dir, tmp_path):
    from test_cli import run_cli

    args = [
        str(scene_dir / "base.usda"),
        "-o",
        str(tmp_path / "out.usda"),
        "--no-preview",
        "--patch-size-rel",
        "0.1",
        "--rays-per-patch",
        "32",
        "--no-refine",
        "--cache",
        str(tmp_path / "cache"),
        "--cache-max-gb",
        "1",
    ]
    first = run_cli(*args, cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    assert "transport cache    miss (no entry for this stage and these settings yet): traced and stored" in first.stdout
    second = run_cli(*args, cwd=tmp_path)
    assert "transport cache    hit: re-solved with the stage's light and colour, no rays cast" in second.stdout, (
        second.stdout
    )
    third = run_cli(*args[:-4], "--rays-per-patch", "16", *args[-4:], cwd=tmp_path)
    assert "miss (settings changed: rays_per_patch)" in third.stdout, third.stdout
    bad = run_cli(*args[:-1], "0", cwd=tmp_path)
    assert bad.returncode == 2 and bad.stderr.strip() == "warprad: error: --cache-max-gb must be > 0"


def test_a_cache_path_that_is_a_file_is_a_clear_error(scene_dir, tmp_path):
    from warprad.errors import WarpradError

    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    with pytest.raises(WarpradError, match="the transport cache is not a folder"):
        bake(scene_dir / "base.usda", cache=blocker, **FAST)
    assert blocker.read_text() == ""


def test_an_emitting_face_that_stops_emitting_misses(scene_dir, cache, tmp_path):
    body = (
        '    over "Materials" { over "Light" { over "PreviewSurface" {\n'
        "        color3f inputs:emissiveColor = (0, 0, 0) } } }"
    )
    result = bake(_variant(scene_dir, "dark", body), cache=_copy_cache(cache, tmp_path), **FAST)
    assert result.summary["transport_cache"]["reason"] == (
        "emitters changed: /CornellBox/Light (which faces emit, or an emission texture)"
    )


def test_a_textured_dome_is_traced_once_and_its_map_is_in_the_key(scene_dir, tmp_path, monkeypatch):
    """Its light goes through its map (warprad.dome): other lights relight, the dome's own change misses."""
    sky = np.full((16, 32, 3), 0.3, np.float32)
    sky[:8] = 1.5
    write_image(tmp_path / "sky.exr", sky)
    textured = tmp_path / "textured.usda"
    textured.write_text(
        f'#usda 1.0\n(\n    subLayers = [@{(scene_dir / "base.usda").as_posix()}@]\n)\n\nover "CornellBox"\n{{\n'
        f'    over "Sky"\n    {{\n        asset inputs:texture:file = @{(tmp_path / "sky.exr").as_posix()}@\n'
        '        token inputs:texture:format = "latlong"\n    }\n}\n'
    )
    folder = tmp_path / "cache"
    made = bake(textured, cache=folder, **FAST)
    assert made.scene.textured_domes and made.summary["transport_cache"]["hit"] is False

    def over(name, body):
        path = tmp_path / f"{name}.usda"
        path.write_text(f'#usda 1.0\n(\n    subLayers = [@./textured.usda@]\n)\n\nover "CornellBox"\n{{\n{body}\n}}\n')
        return path

    key_colour = over("key", '    over "Key"\n    {\n        color3f inputs:color = (1, 0.3, 0.6)\n    }')
    relit = bake(key_colour, cache=folder, **FAST)
    assert relit.summary["transport_cache"]["hit"] is True
    _assert_same_bake(relit, bake(key_colour, **FAST))
    brighter = over("sky", '    over "Sky"\n    {\n        float inputs:intensity = 2\n    }')
    missed = bake(brighter, cache=folder, **FAST)
    assert missed.summary["transport_cache"]["reason"] == "a textured dome changed: /CornellBox/Sky"
    monkeypatch.setattr("warprad.dome.MAP_FILTERING", False)  # the same map read another way: traced anew
    nearest = bake(textured, cache=folder, **FAST)
    assert nearest.summary["transport_cache"]["reason"] == "a textured dome changed: /CornellBox/Sky"


# --- clustered patches (warprad.clusters): dense meshes relight too --------------------------------------------

DENSE = {"patch_size": 0.25, "rays_per_patch": 64, "refine_threshold": None}
DENSE_KEY = """#usda 1.0
(
    subLayers = [@./contact.usda@]
)

over "World"
{
    def RectLight "Key"
    {
        float inputs:width = 0.2
        float inputs:height = 0.2
        float inputs:intensity = 50
        double3 xformOp:translate = (1.5, 1.2, -1.5)
        float xformOp:rotateX = -90
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateX"]
    }
}
"""
DENSE_CHANGES = {
    "light colour": 'over "Key" {\ncolor3f inputs:color = (1, 0.4, 0.2)\n}',
    "floor albedo": 'over "Looks" {\nover "Floor" {\nover "Surface" {\ncolor3f inputs:diffuseColor = (0.3, 0.6, 0.45)'
    "\n}\n}\n}",
    "everything twice as bright": 'over "Key" {\nfloat inputs:intensity = 100\n}\n'
    'over "Looks" {\nover "Lamp" {\nover "Surface" {\ncolor3f inputs:emissiveColor = (200, 200, 200)\n}\n}\n}',
}


@pytest.fixture(scope="module")
def dense_dir(tmp_path_factory):
    """tests/test_dense.py's contact stage (a 2 m floor of 40 x 40 quads, a block, a small emissive lamp) with a
    RectLight: at patch size 0.25 the floor's quads form clusters."""
    from test_dense import contact_stage

    folder = tmp_path_factory.mktemp("dense_relight")
    contact_stage(folder / "contact.usda", n=40)
    (folder / "base.usda").write_text(DENSE_KEY)
    return folder


def _dense_variant(folder: Path, name: str, body: str) -> Path:
    path = folder / f"{name.replace(' ', '_')}.usda"
    path.write_text(f'#usda 1.0\n(\n    subLayers = [@./base.usda@]\n)\n\nover "World"\n{{\n{body}\n}}\n')
    return path


@pytest.mark.parametrize("change", ["light colour", "floor albedo"])
def test_a_clustered_bake_relights_as_a_full_bake(change, dense_dir, tmp_path):
    """The entry keeps Patches.clusters; a relight re-reads each cluster's material (clusters.patch_materials)
    and writes what a full bake writes: face, noise and point values and the layer within 1e-6 relative."""
    folder = tmp_path / "cache"
    made = bake(dense_dir / "base.usda", cache=folder, **DENSE)
    assert made.patches.clusters is not None and made.summary["transport_cache"]["hit"] is False
    assert len(list(folder.glob(f"*{tc.SUFFIX}"))) == 1
    stage = _dense_variant(dense_dir, change, DENSE_CHANGES[change])
    relit = bake(stage, cache=folder, **DENSE)
    status = relit.summary["transport_cache"]
    assert status["hit"] is True and relit.summary["rays_cast"] == 0, status
    assert status["solve"] == ("full" if change == "floor albedo" else "from stored iterates")
    fc, stored = relit.patches.clusters, made.patches.clusters
    assert fc is not None and fc.first_cluster == stored.first_cluster
    for name in (
        "face_patch",
        "member_start",
        "member_source_triangle",
        "face_pairs",
    ):
        np.testing.assert_array_equal(getattr(fc, name), getattr(stored, name))
    # The regions' ray surface and cell grids come back as they were stored (the relight traces none, but its
    # preview locates hits through them).
    assert made.patches.ray_regions is not None
    for name in ("triangles", "triangle_region", "origin", "cell_size", "cell_start", "cell_entry", "located_xy"):
        np.testing.assert_array_equal(getattr(relit.patches.ray_regions, name), getattr(made.patches.ray_regions, name))
    for name in ("ray_located_patch", "ray_cell_patch", "ray_source_triangle", "ray_first_patch"):
        np.testing.assert_array_equal(getattr(relit.patches, name), getattr(made.patches, name))
    full = bake(stage, **DENSE)
    np.testing.assert_array_equal(relit.patch_rho, full.patch_rho)
    np.testing.assert_array_equal(relit.patch_emission, full.patch_emission)
    _assert_same_bake(relit, full)
    lit = ~np.any(full.scene.face_emission > 0, axis=1)
    change_seen = np.abs(made.face_radiosity - relit.face_radiosity)[lit].max()
    assert change_seen > 0.01 * made.face_radiosity[lit].max()  # it changed
    written, expected = _layer_radiosity(relit, tmp_path / "relit.usda"), _layer_radiosity(full, tmp_path / "full.usda")
    assert written.keys() == expected.keys()
    for path in written:
        np.testing.assert_allclose(
            written[path], expected[path], rtol=RTOL, atol=1e-7 * np.abs(full.face_radiosity).max()
        )


@pytest.mark.parametrize("cone", [20.0, None])
def test_a_changed_cluster_cone_misses_and_says_why(cone, dense_dir, tmp_path):
    """The cone decides the patches (None: clustering off, one patch per triangle): in the key."""
    folder = tmp_path / "cache"
    bake(dense_dir / "base.usda", cache=folder, **DENSE)
    missed = bake(dense_dir / "base.usda", cache=folder, **dict(DENSE, cluster_cone_deg=cone))
    assert missed.summary["transport_cache"]["reason"] == "settings changed: cluster_cone_deg"
    again = bake(dense_dir / "base.usda", cache=folder, **dict(DENSE, cluster_cone_deg=cone))
    assert again.summary["transport_cache"]["hit"] is True
    _assert_same_bake(again, missed)


def test_a_clustered_hit_judges_refinement_with_the_clusters_rule(dense_dir, tmp_path):
    """The entry's refinement flags are clusters.faces_to_refine on the storing bake's solution (the rule its
    pilot ran; warprad.refine's rule reads clusters as their largest triangle and flags other faces), and every
    light twice as bright is a hit that refines the same faces as a full bake and equals it."""
    from warprad import clusters
    from warprad.refine import faces_to_refine

    # A threshold where the two rules flag different faces on this 64-ray bake (at 0.2 the merged ray surface's
    # samples happen to give equal flags; 0.25 differs merged or not).
    settings = dict(DENSE, refine_threshold=0.25)
    folder = tmp_path / "cache"
    made = bake(dense_dir / "base.usda", cache=folder, **settings)
    assert made.patches.clusters is not None and made.summary["refined_faces"] > 0
    (entry,) = folder.glob(f"*{tc.SUFFIX}")
    header, start = tc.read_header(entry)
    stored = tc.read_arrays(entry, header, start)["refine_flags"]
    level = 1.0 / made.display_scale
    rule = clusters.faces_to_refine(made.scene, made.patches, made.patch_radiosity, made.patch_emission, level, 0.25)
    np.testing.assert_array_equal(stored, rule)
    plain = faces_to_refine(made.patches, made.patch_radiosity, made.patch_emission, level, 0.25, made.scene.face_count)
    assert (plain != rule).any()  # the two rules differ here, so the check above can tell which one ran
    stage = _dense_variant(dense_dir, "everything twice as bright", DENSE_CHANGES["everything twice as bright"])
    relit = bake(stage, cache=folder, **settings)
    status = relit.summary["transport_cache"]
    assert status["hit"] and status["refinement_reused"] and status["refine_test_changed_faces"] == 0, status
    full = bake(stage, **settings)
    assert full.summary["refined_faces"] == relit.summary["refined_faces"] == made.summary["refined_faces"]
    _assert_same_bake(relit, full)


def test_a_clustered_floor_with_a_new_texture_relights_as_a_full_bake(dense_dir, tmp_path):
    """The floor's diffuseColor from a texture (u = x / 2, v = -z / 2), then another image: a hit (reflectance is
    not in the key) whose clusters read the new texture's area mean over their members, as a full bake's do."""
    from PIL import Image
    from pxr import Sdf, Vt

    for name, left, right in (("albedo.png", 40, 220), ("albedo2.png", 230, 30)):
        pixels = np.full((4, 8, 3), left, dtype=np.uint8)
        pixels[:, 4:] = right
        Image.fromarray(pixels).save(tmp_path / name)
    textured = tmp_path / "textured.usda"
    Usd.Stage.Open(str(dense_dir / "base.usda")).Export(str(textured))
    stage = Usd.Stage.Open(str(textured))
    floor = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Floor"))
    points = np.array(floor.GetPointsAttr().Get())[np.array(floor.GetFaceVertexIndicesAttr().Get())]
    st = UsdGeom.PrimvarsAPI(floor).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
    st.Set(Vt.Vec2fArray([(float(x / 2), float(-z / 2)) for x, _, z in points]))
    bind_albedo_texture(stage, floor, "albedo.png")
    stage.Save()
    folder = tmp_path / "cache"
    made = bake(textured, cache=folder, **DENSE)
    assert made.patches.clusters is not None and made.scene.textures
    swapped = tmp_path / "swapped.usda"
    swapped.write_text(
        '#usda 1.0\n(\n    subLayers = [@./textured.usda@]\n)\n\nover "World"\n{\nover "Looks" {\nover "Albedo" {\n'
        'over "Texture" {\nasset inputs:file = @albedo2.png@\n}\n}\n}\n}\n'
    )
    relit = bake(swapped, cache=folder, **DENSE)
    status = relit.summary["transport_cache"]
    assert status["hit"] is True and status["solve"] == "full" and relit.summary["rays_cast"] == 0, status
    full = bake(swapped, **DENSE)
    np.testing.assert_array_equal(relit.patch_rho, full.patch_rho)
    clusters = slice(full.patches.clusters.first_cluster, None)
    assert np.ptp(full.patch_rho[clusters, 0]) > 0.5  # the clusters read the texture (dark and light halves)
    assert np.abs(full.patch_rho - made.patch_rho).max() > 0.5  # and the new one
    _assert_same_bake(relit, full)


def test_a_double_sided_clustered_bake_relights_as_a_full_bake(dense_dir, tmp_path):
    """The contact stage's floor doubleSided: the entry keeps the twin clusters (Patches.twin, the members' rows
    repeated), and a relight writes each side's values (BakeResult.side_values) as a full bake does."""
    (dense_dir / "double_sided.usda").write_text(
        '#usda 1.0\n(\n    subLayers = [@./base.usda@]\n)\n\nover "World"\n{\n'
        '    over "Floor"\n    {\n        uniform bool doubleSided = 1\n    }\n}\n'
    )
    folder = tmp_path / "cache"
    made = bake(dense_dir / "double_sided.usda", cache=folder, **DENSE)
    p = made.patches
    assert p.clusters is not None and made.side_values is not None
    assert np.any(p.twin[p.clusters.first_cluster :] >= 0)
    body = DENSE_CHANGES["light colour"]
    stage = dense_dir / "double_sided_light.usda"
    stage.write_text(f'#usda 1.0\n(\n    subLayers = [@./double_sided.usda@]\n)\n\nover "World"\n{{\n{body}\n}}\n')
    relit = bake(stage, cache=folder, **DENSE)
    assert relit.summary["transport_cache"]["hit"] is True and relit.summary["rays_cast"] == 0
    np.testing.assert_array_equal(relit.patches.twin, p.twin)
    full = bake(stage, **DENSE)
    _assert_same_bake(relit, full)
    scale = np.abs(full.face_radiosity).max()
    for got, expected in zip(relit.side_values, full.side_values):
        np.testing.assert_allclose(got, expected, rtol=RTOL, atol=1e-12 * scale)
