"""Texture images through OpenImageIO (warprad.images): formats, bit depths, colour spaces, bad files."""

import struct
import zlib
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
from conftest import author_stage, write_image
from pxr import Sdf, Usd, UsdGeom, UsdShade, Vt

import warprad
from warprad import cli
from warprad.images import read_texture_image
from warprad.usd_in import DEFAULT_RHO

ASSETS = Path(__file__).resolve().parents[2] / "shared" / "assets"
SQUARE = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
CEILING = [(0, 0, 1), (0, 1, 1), (1, 1, 1), (1, 0, 1)]
# ACEScg (AP1, D60) -> linear Rec.709 (D65, Bradford): the ACES reference matrix (aces-dev, ACEScg to Rec.709 as
# published in the ACES OCIO configs), to the 5 decimals it is usually quoted with.
AP1_TO_REC709 = np.array([[1.70505, -0.62179, -0.08326], [-0.13026, 1.14080, -0.01055], [-0.02400, -0.12897, 1.15297]])


def srgb_decode(encoded):
    return np.where(encoded <= 0.04045, encoded / 12.92, ((encoded + 0.055) / 1.055) ** 2.4)


def crafted_png(path, width, height, idat: bytes):
    """A greyscale 8-bit PNG with the given header size and IDAT bytes."""

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", idat) + chunk(b"IEND", b""))
    return path


def bind_texture(stage, mesh_path, input_name, file_name):
    """Bind a UsdPreviewSurface whose ``input_name`` reads ``file_name`` through a UsdUVTexture over st = (x, y)."""
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(mesh_path))
    points = np.asarray(mesh.GetPointsAttr().Get())[np.asarray(mesh.GetFaceVertexIndicesAttr().Get())]
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
    st.Set(Vt.Vec2fArray([tuple(map(float, p[:2])) for p in points]))
    looks = f"/World/Looks{mesh.GetPrim().GetName()}"
    material = UsdShade.Material.Define(stage, looks)
    surface = UsdShade.Shader.Define(stage, f"{looks}/Surface")
    surface.CreateIdAttr("UsdPreviewSurface")
    if input_name == "emissiveColor":
        surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set((0, 0, 0))
    texture = UsdShade.Shader.Define(stage, f"{looks}/Texture")
    texture.CreateIdAttr("UsdUVTexture")
    texture.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(file_name)
    surface.CreateInput(input_name, Sdf.ValueTypeNames.Color3f).ConnectToSource(texture.ConnectableAPI(), "rgb")
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)


def textured_box(tmp_path, floor_file, ceiling_file, name="box.usda"):
    """A textured floor (diffuse) facing a textured emitting ceiling, unit squares at distance 1."""
    meshes = [{"name": "Floor", "faces": [SQUARE]}, {"name": "Ceiling", "faces": [CEILING]}]
    path = author_stage(tmp_path / name, meshes)
    stage = Usd.Stage.Open(str(path))
    bind_texture(stage, "/World/Floor", "diffuseColor", floor_file)
    bind_texture(stage, "/World/Ceiling", "emissiveColor", ceiling_file)
    stage.Save()
    return path


def test_sixteen_bit_png_bakes_as_its_eight_bit_rounding(tmp_path):
    # Gradients in 16 bits and the same rounded to 8 bits: both sRGB-encoded (auto), so the bakes differ
    # only by the 8-bit rounding: below 0.5/255 encoded, under 0.5 % of these linear means.
    y, x = np.mgrid[0:32, 0:32] / 31.0
    encoded = np.stack([0.3 + 0.6 * x, 0.5 + 0.4 * y, 0.2 + 0.5 * x * y], axis=2)
    for bits, scale, fmt in ((16, 65535, "uint16"), (8, 255, "uint8")):
        pixels = np.round(encoded * scale).astype(np.uint16 if bits == 16 else np.uint8)
        write_image(tmp_path / f"floor{bits}.png", pixels, fmt)
        write_image(tmp_path / f"ceiling{bits}.png", pixels, fmt)
    settings = {"refine_threshold": None, "rays_per_patch": 256}
    sixteen = warprad.bake(textured_box(tmp_path, "floor16.png", "ceiling16.png", "b16.usda"), **settings)
    eight = warprad.bake(textured_box(tmp_path, "floor8.png", "ceiling8.png", "b8.usda"), **settings)
    assert not sixteen.scene.warnings
    # the emitter's value is its texture's mean over the face (linear), independent of the bit depth
    linear_mean = srgb_decode(encoded).mean(axis=(0, 1))
    np.testing.assert_allclose(sixteen.face_radiosity[1], linear_mean, rtol=0.02)
    np.testing.assert_allclose(eight.face_radiosity, sixteen.face_radiosity, rtol=0.005)
    np.testing.assert_allclose(eight.patch_rho, sixteen.patch_rho, rtol=0.01, atol=1e-3)


def test_float_exr_reads_back_exactly(tmp_path):
    values = np.random.default_rng(1).normal(1.0, 3.0, (8, 16, 3)).astype(np.float32)  # > 1 and < 0: HDR data
    path = write_image(tmp_path / "data.exr", values, "float")
    pixels = read_texture_image(path, "auto", warnings := [])
    assert not warnings and pixels.dtype == np.float32
    np.testing.assert_array_equal(pixels, values)
    # a linear file named lin_rec709 (the working space) is not converted either
    np.testing.assert_array_equal(read_texture_image(path, "lin_rec709", []), values)


def test_radiance_hdr_reads_as_linear_float(tmp_path):
    # powers of two share RGBE exponents exactly: the file holds them without rounding
    values = np.array([[[2.0, 0.5, 1.0], [8.0, 4.0, 0.25]]], dtype=np.float32)
    pixels = read_texture_image(write_image(tmp_path / "sky.hdr", values, "float"), "auto", warnings := [])
    assert not warnings
    np.testing.assert_array_equal(pixels, values)


def test_acescg_exr_converts_to_lin_rec709(tmp_path):
    ap1 = np.array([0.2, 0.4, 0.6], dtype=np.float32)
    path = write_image(tmp_path / "colour.ACEScg.exr", np.tile(ap1, (2, 2, 1)), "float")
    expected = AP1_TO_REC709 @ ap1
    for name in ("acescg", "ACEScg", "lin_ap1"):
        pixels = read_texture_image(path, name, [])
        np.testing.assert_allclose(pixels[0, 0], expected, atol=2e-5)
    white = write_image(tmp_path / "white.exr", np.ones((1, 1, 3), np.float32), "float")
    # the same white after the adaptation D60 -> D65
    np.testing.assert_allclose(read_texture_image(white, "acescg", [])[0, 0], 1.0, atol=1e-4)


def test_srgb_raw_and_auto_on_eight_bit(tmp_path):
    path = write_image(tmp_path / "grey.png", np.full((2, 2, 3), 128, np.uint8), "uint8")
    code = 128 / 255
    # OpenColorIO's CPU path evaluates the curve with a fast pow (2e-5 relative here); 8-bit steps are 1e-2
    for name in ("sRGB", "srgb_texture", "auto"):
        np.testing.assert_allclose(read_texture_image(path, name, [])[0, 0], srgb_decode(code), rtol=1e-4)
    np.testing.assert_allclose(read_texture_image(path, "raw", [])[0, 0], code, rtol=1e-6)


def test_grey_png_expands_to_rgb_and_alpha_is_kept(tmp_path):
    grey_alpha = np.zeros((2, 2, 2), np.uint8)
    grey_alpha[..., 0], grey_alpha[..., 1] = 128, 51  # grey at 20 % alpha: not premultiplied on read
    path = write_image(tmp_path / "ga.png", grey_alpha, "uint8")
    pixels = read_texture_image(path, "raw", [])
    assert pixels.shape == (2, 2, 4)
    np.testing.assert_allclose(pixels[0, 0], [128 / 255] * 3 + [0.2], rtol=1e-6)
    # colour converted, alpha not
    expected = [srgb_decode(128 / 255)] * 3 + [0.2]
    np.testing.assert_allclose(read_texture_image(path, "sRGB", [])[0, 0], expected, rtol=1e-4)


def test_non_finite_pixels_read_as_zero_with_a_warning(tmp_path):
    values = np.ones((2, 2, 3), np.float32)
    values[0, 0, 0], values[1, 1, 2] = np.nan, np.inf
    pixels = read_texture_image(write_image(tmp_path / "nan.exr", values, "float"), "auto", warnings := [])
    assert len(warnings) == 1 and "non-finite" in warnings[0] and "nan.exr" in warnings[0]
    assert pixels[0, 0, 0] == 0 and pixels[1, 1, 2] == 0 and pixels[0, 1].tolist() == [1, 1, 1]


@pytest.mark.parametrize("damage", ["truncated", "garbage", "missing", "unknown colour space"])
def test_unreadable_image_is_one_warning(tmp_path, damage):
    good = write_image(tmp_path / "good.png", np.full((16, 16, 3), 200, np.uint8), "uint8").read_bytes()
    path = tmp_path / "bad.png"
    if damage == "truncated":
        path.write_bytes(good[: len(good) // 2])
    elif damage == "garbage":
        path.write_bytes(b"not an image at all" * 20)
    elif damage == "unknown colour space":
        path.write_bytes(good)
    space = "no_such_space" if damage == "unknown colour space" else "auto"
    assert read_texture_image(path, space, warnings := []) is None
    assert len(warnings) == 1 and "bad.png" in warnings[0] and "fallback" in warnings[0]


def test_corrupt_texture_in_a_bake_warns_and_uses_the_fallback(tmp_path, capsys):
    noise = np.random.default_rng(2).integers(0, 256, (64, 64, 3), dtype=np.uint8)  # so that the cut falls in IDAT
    good = write_image(tmp_path / "good.png", noise, "uint8").read_bytes()
    (tmp_path / "cut.png").write_bytes(good[: len(good) // 2])
    path = textured_box(tmp_path, "cut.png", "good.png")
    out = tmp_path / "out.usda"
    code = cli.main([str(path), "-o", str(out), "--no-preview", "-q", "--no-refine", "--rays-per-patch", "64"])
    err = capsys.readouterr().err
    assert code == 0 and "internal error" not in err
    assert err.count("cut.png") == 1 and "cannot decode" in err and "libpng" not in err
    metadata = Sdf.Layer.FindOrOpen(str(out)).customLayerData["warprad"]
    assert metadata["working_color_space"] == "lin_rec709"
    # the floor's diffuseColor is connected and has no value of its own: UsdPreviewSurface's default
    scene = warprad.usd_in.read_scene(path)
    np.testing.assert_allclose(scene.face_rho[0], DEFAULT_RHO)
    assert [kind for kind, _, _ in scene.textures] == ["emission"]


def test_pixel_bomb_is_refused_from_its_header(tmp_path):
    # 8192 x 8192 grey pixels of 0 (67 Mpx, 64 MB decoded) in a 65 KB file: a valid zlib stream, so the
    # only thing that can refuse it before decoding is the header check against the 64-Mpx budget.
    width = 8192
    path = crafted_png(tmp_path / "bomb.png", width, width, zlib.compress(bytes((width + 1) * width), 9))
    assert path.stat().st_size < 100_000
    assert read_texture_image(path, "auto", warnings := []) is None
    assert len(warnings) == 1 and "8192 x 8192" in warnings[0] and "64-megapixel" in warnings[0]
    # a header claiming 20000 x 20000 with a 12-byte stream
    claim = crafted_png(tmp_path / "claim.png", 20000, 20000, zlib.compress(b"\0" * 64))
    assert read_texture_image(claim, "auto", []) is None


def test_budget_is_a_setting(tmp_path, capsys):
    path = write_image(tmp_path / "small.png", np.full((64, 64, 3), 255, np.uint8), "uint8")
    assert read_texture_image(path, "auto", [], max_megapixels=0.0041) is not None  # 4096 pixels
    assert read_texture_image(path, "auto", warnings := [], max_megapixels=0.004) is None
    assert "0.004-megapixel" in warnings[0]
    assert cli.main(["--max-texture-megapixels", "0", "-o", str(tmp_path / "o.usda")]) == 2
    assert "--max-texture-megapixels must be > 0" in capsys.readouterr().err


def test_over_budget_image_reads_a_mip_level_within_it(tmp_path):
    flat = oiio.ImageBuf(np.full((256, 256, 3), 0.25, np.float32))
    path = tmp_path / "flat.tx.exr"
    assert oiio.ImageBufAlgo.make_texture(oiio.MakeTxTexture, flat, str(path)), oiio.geterror()
    pixels = read_texture_image(path, "auto", warnings := [], max_megapixels=0.02)
    assert pixels.shape == (128, 128, 3) and np.allclose(pixels, 0.25)
    assert len(warnings) == 1 and "MIP level 1" in warnings[0]


@pytest.mark.skipif(not (ASSETS / "StandardShaderBall" / "maps").is_dir(), reason="shared assets absent")
def test_shader_ball_exrs_read():
    maps = sorted((ASSETS / "StandardShaderBall" / "maps").glob("*.exr"))
    assert maps
    for path in maps:
        space = "acescg" if "ACEScg" in path.name else "lin_rec709"
        pixels = read_texture_image(path, space, warnings := [])
        assert not warnings and pixels.ndim == 3 and pixels.shape[2] in (3, 4), path.name
        assert np.all(np.isfinite(pixels)), path.name
    neutral = read_texture_image(ASSETS / "StandardShaderBall" / "maps" / "neutral.ACEScg.exr", "acescg", [])
    # a neutral grey stays grey through AP1 -> Rec.709 (the matrix's rows sum to 1)
    rgb = neutral.mean(axis=(0, 1))
    np.testing.assert_allclose(rgb, rgb.mean(), rtol=1e-3)
