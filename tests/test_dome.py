"""Textured dome lights (warprad.dome): orientation, radiance, MIS sampling and its noise estimate."""

from pathlib import Path

import numpy as np
import pytest
from conftest import author_stage, write_image
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux

import warprad
from warprad import cli
from warprad.dome import radiance_pyramid

ASSETS = Path(__file__).resolve().parents[2] / "shared" / "assets"
RHO = 0.5
# Plates 40 units apart: each blocks < 1e-3 sr of the others' sky.
SPACING = 40.0


def pixel_directions(height, width):
    """(H, W, 3) unit direction at each lat-long pixel centre in the dome's frame, as OpenEXR defines the layout:
    the top row at latitude +pi/2 (+Y), longitude +pi at the left edge, -pi at the right, 0 towards +Z,
    pi/2 towards +X."""
    latitude = np.pi / 2 - np.pi * (np.arange(height) + 0.5) / height
    longitude = np.pi - 2 * np.pi * (np.arange(width) + 0.5) / width
    lat, lon = np.meshgrid(latitude, longitude, indexing="ij")
    return np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], axis=2)


def pixel_solid_angles(height, width):
    edges = np.pi * np.arange(height + 1) / height
    return np.repeat((2 * np.pi * (np.cos(edges[:-1]) - np.cos(edges[1:])) / width)[:, None], width, axis=1)


def plate(center, normal):
    """A unit square facing ``normal`` (counter-clockwise seen from its front)."""
    normal = np.asarray(normal, dtype=float)
    helper = np.array([1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(helper, normal)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    c = np.asarray(center, dtype=float)
    return [tuple(c + a * e1 + b * e2) for a, b in ((-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5))]


def plates_stage(path, normals, up_axis):
    meshes = [
        {"name": f"Plate{k}", "faces": [plate((SPACING * k, 0, 0), n)], "diffuse": (RHO,) * 3}
        for k, n in enumerate(normals)
    ]
    return author_stage(path, meshes, up_axis=up_axis)


def add_dome(path, texture, light_type="DomeLight", pole_axis=None, rotate_x=None, intensity=1.0):
    stage = Usd.Stage.Open(str(path))
    light = (UsdLux.DomeLight_1 if light_type == "DomeLight_1" else UsdLux.DomeLight).Define(stage, "/World/Sky")
    light.CreateTextureFileAttr(Sdf.AssetPath(str(texture)))
    light.CreateTextureFormatAttr("latlong")
    light.CreateIntensityAttr(intensity)
    if pole_axis:
        light.CreatePoleAxisAttr(pole_axis)
    if rotate_x is not None:
        UsdGeom.Xformable(light).AddRotateXOp().Set(rotate_x)
    stage.Save()
    return path


def bake_plates(path, **overrides):
    settings = {"refine_threshold": None, "patch_size": 0.25, "rays_per_patch": 64}
    return warprad.bake(path, **(settings | overrides))


@pytest.fixture
def half_sky(tmp_path):
    sky = np.full((32, 64, 3), 0.5, np.float32)
    sky[:16] = 2.0  # the upper hemisphere (rows above the equator)
    return write_image(tmp_path / "half.exr", sky)


@pytest.mark.parametrize(
    "up_axis, light_type, pole_axis, rotate_x, up",
    [
        ("Y", "DomeLight", None, None, (0, 1, 0)),
        ("Z", "DomeLight_1", None, None, (0, 0, 1)),  # poleAxis "scene" on a Z-up stage
        ("Y", "DomeLight_1", "Z", None, (0, 0, 1)),
        ("Y", "DomeLight_1", "Y", None, (0, 1, 0)),
        (
            "Z",
            "DomeLight",
            None,
            90.0,
            (0, 0, 1),
        ),  # a plain DomeLight's pole is its +Y, turned onto +Z by its transform
    ],
)
def test_half_bright_sky_on_plates_facing_up_down_and_sideways(
    tmp_path, half_sky, up_axis, light_type, pole_axis, rotate_x, up
):
    # H = 1/pi int L cos over the plate's hemisphere: all upper sky (2.0), all lower (0.5), half each (1.25)
    up = np.array(up, dtype=float)
    side = np.array([1.0, 0, 0]) if up[0] == 0 else np.array([0, 0, 1.0])
    plates = plates_stage(tmp_path / "plates.usda", [up, -up, side, -side], up_axis)
    path = add_dome(plates, half_sky, light_type, pole_axis, rotate_x)
    result = bake_plates(path)
    assert not [w for w in result.scene.warnings if "Sky" in w]
    np.testing.assert_allclose(result.face_radiosity[:, 0] / RHO, [2.0, 0.5, 1.25, 1.25], rtol=0.01)
    assert result.summary["face_noise_relative_max"] > 0  # the sky pass reports its own noise


def test_intensity_exposure_and_colour_scale_the_map(tmp_path, half_sky):
    path = add_dome(plates_stage(tmp_path / "plates.usda", [(0, 1, 0)], "Y"), half_sky, intensity=3.0)
    stage = Usd.Stage.Open(str(path))
    light = UsdLux.DomeLight(stage.GetPrimAtPath("/World/Sky"))
    light.CreateExposureAttr(-1.0)
    light.CreateColorAttr(Gf.Vec3f(1.0, 0.5, 0.25))
    stage.Save()
    result = bake_plates(path)
    np.testing.assert_allclose(result.face_radiosity[0] / RHO, 2.0 * 3.0 * 0.5 * np.array([1.0, 0.5, 0.25]), rtol=0.01)


def test_bright_disc_in_the_map_matches_a_distant_light(tmp_path):
    # A 5-degree disc of radiance 2000 at latitude 50, longitude 30 (towards +X and +Z) on a black sky.
    height, width = 128, 256
    directions = pixel_directions(height, width)
    sun = np.array(
        [
            np.cos(np.radians(50)) * np.sin(np.radians(30)),
            np.sin(np.radians(50)),
            np.cos(np.radians(50)) * np.cos(np.radians(30)),
        ]
    )
    disc = directions @ sun > np.cos(np.radians(5))
    sky = np.zeros((height, width, 3), np.float32)
    sky[disc] = 2000.0
    texture = write_image(tmp_path / "disc.exr", sky)
    normals = [(0, 1, 0), (1, 0, 0), (0, 0, 1), (-1, 0, 0)]
    dome_result = bake_plates(add_dome(plates_stage(tmp_path / "dome.usda", normals, "Y"), texture))
    # the map's own irradiance on each plate, pixel by pixel: the independent reference
    solid_angle = pixel_solid_angles(height, width)
    reference = [
        RHO * float((sky[..., 0] * solid_angle * np.maximum(directions @ np.array(n, float), 0)).sum()) / np.pi
        for n in normals
    ]
    np.testing.assert_allclose(dome_result.face_radiosity[:3, 0], reference[:3], rtol=0.02)
    assert dome_result.face_radiosity[3, 0] == 0.0  # the disc is behind the -X plate
    # a DistantLight of the same irradiance (normalize: intensity is the irradiance facing it) along the same direction
    path = plates_stage(tmp_path / "sun.usda", normals, "Y")
    stage = Usd.Stage.Open(str(path))
    light = UsdLux.DistantLight.Define(stage, "/World/Sun")
    light.CreateIntensityAttr(float((sky[disc, 0] * solid_angle[disc]).sum()))
    light.CreateNormalizeAttr(True)
    light.CreateAngleAttr(10.0)
    e1 = np.cross([0, 1, 0], sun)
    e1 /= np.linalg.norm(e1)
    rows = [list(e1) + [0], list(np.cross(sun, e1)) + [0], list(sun) + [0], [0, 0, 0, 1]]  # local +Z towards the sun
    UsdGeom.Xformable(light).AddTransformOp().Set(Gf.Matrix4d(rows))
    stage.Save()
    sun_result = bake_plates(path)
    np.testing.assert_allclose(dome_result.face_radiosity[:3, 0], sun_result.face_radiosity[:3, 0], rtol=0.02)


@pytest.mark.parametrize("height, width", [(64, 128), (48, 96)])  # 48 x 96 stops at 3 x 6 (an odd side)
def test_pyramid_levels_keep_the_maps_solid_angle_weighted_mean(height, width):
    rng = np.random.default_rng(3)
    radiance = rng.lognormal(0.0, 1.5, (height, width, 3))
    texels, offsets, widths, heights = radiance_pyramid(radiance)
    assert [(h, w) for h, w in zip(heights, widths)][:2] == [(height, width), (height // 2, width // 2)]
    assert heights[-1] % 2 or widths[-1] % 2 or heights[-1] == 1  # it halves while both sides are even
    texels = texels.astype(np.float64)

    def weighted_mean(level, h):  # solid angle of a lat-long row: proportional to sin(theta) at its centre
        sin_theta = np.sin(np.pi * (np.arange(h) + 0.5) / h)
        return (level * sin_theta[:, None, None]).sum(axis=(0, 1)) / (sin_theta.sum() * level.shape[1])

    expected = weighted_mean(radiance, height)
    edges = np.cos(np.pi * np.arange(height + 1) / height)
    band = edges[:-1] - edges[1:]  # each level-0 row's exact solid angle / (2 pi / W)
    for offset, h, w in zip(offsets, heights, widths):
        level = texels[offset : offset + h * w].reshape(h, w, 3)
        np.testing.assert_allclose(weighted_mean(level, h), expected, rtol=1e-6)
        # and each texel is the exact-area mean of the level-0 pixels under it
        fy, fx = height // h, width // w
        area = np.repeat(band[:, None], width, axis=1)[..., None]
        exact = (radiance * area).reshape(h, fy, w, fx, 3).sum(axis=(1, 3)) / area.reshape(h, fy, w, fx, 1).sum(
            axis=(1, 3)
        )
        np.testing.assert_allclose(level, exact, rtol=1e-5)


def test_filtering_a_pixel_checkerboard_keeps_its_mean_and_lowers_the_noise(tmp_path, monkeypatch):
    # 0.5 / 1.5 alternating pixels: every row's mean is 1.0, so H = 1.0 facing up (and down)
    rows, columns = np.indices((64, 128))
    sky = np.where((rows + columns) % 2 == 0, 0.5, 1.5)[..., None].repeat(3, axis=2).astype(np.float32)
    path = add_dome(
        plates_stage(tmp_path / "plates.usda", [(0, 1, 0)], "Y"), write_image(tmp_path / "checker.exr", sky)
    )

    def bakes(filtered):  # independent rays, 16 seeds: each patch's spread over seeds is its noise
        monkeypatch.setattr("warprad.dome.MAP_FILTERING", filtered)
        runs = [bake_plates(path, sampler="random", seed=seed, dome_rays_per_patch=64) for seed in range(16)]
        return np.array([r.face_radiosity[0, 0] for r in runs]), np.array([r.patch_radiosity[:, 0] for r in runs])

    filtered_faces, filtered_patches = bakes(True)
    nearest_faces, nearest_patches = bakes(False)
    # the mean over seeds: a face's own noise is 1 % (64 rays x 16 patches)
    np.testing.assert_allclose(filtered_faces.mean() / RHO, 1.0, rtol=0.01)  # measured 0.9985
    np.testing.assert_allclose(nearest_faces.mean() / RHO, 1.0, rtol=0.01)
    filtered_spread = np.median(filtered_patches.std(axis=0, ddof=1))
    nearest_spread = np.median(nearest_patches.std(axis=0, ddof=1))
    # measured 0.0310 against 0.0432 (0.72x; 0.71x over 64 seeds): the cosine rays read the texels' mean, the
    # map rays' weights still follow the level-0 pdf
    assert filtered_spread < 0.85 * nearest_spread


def test_filtering_blurs_no_light_in_from_below_a_plates_horizon(tmp_path, half_sky):
    # the sky's edge lies on both plates' horizons: a footprint reaching across it would read the other half
    # (measured: the downward plate 0.5037 without the horizon bound on the footprint, 0.5001 with it)
    path = add_dome(plates_stage(tmp_path / "plates.usda", [(0, 1, 0), (0, -1, 0)], "Y"), half_sky)
    np.testing.assert_allclose(bake_plates(path).face_radiosity[:, 0] / RHO, [2.0, 0.5], rtol=2e-3)


def test_dome_noise_estimate_matches_the_seed_to_seed_spread(tmp_path, half_sky):
    # independent rays: a patch's standard error from its own samples should be the spread of its value over seeds
    path = add_dome(plates_stage(tmp_path / "plates.usda", [(1, 0, 0), (0.6, 0.8, 0)], "Y"), half_sky)
    runs = [bake_plates(path, sampler="random", seed=seed, dome_rays_per_patch=32) for seed in range(8)]
    spread = np.array([r.patch_radiosity[:, 0] for r in runs]).std(axis=0, ddof=1)
    estimate = np.mean([r.patch_noise[:, 0] for r in runs], axis=0)
    assert 0.8 < np.median(spread / estimate) < 1.25  # measured 1.01 over 32 seeds
    faces = np.array([r.face_radiosity[:, 0] for r in runs]).std(axis=0, ddof=1)
    assert np.all((faces > 0.5 * runs[0].face_noise[:, 0]) & (faces < 2.0 * runs[0].face_noise[:, 0]))


def test_unsupported_texture_format_is_a_uniform_dome_with_a_warning(tmp_path, half_sky):
    path = add_dome(plates_stage(tmp_path / "plates.usda", [(0, 1, 0)], "Y"), half_sky)
    stage = Usd.Stage.Open(str(path))
    UsdLux.DomeLight(stage.GetPrimAtPath("/World/Sky")).GetTextureFormatAttr().Set("cubeMapVerticalCross")
    stage.Save()
    result = bake_plates(path)
    assert any("cubeMapVerticalCross" in w and "uniform" in w for w in result.scene.warnings)
    np.testing.assert_allclose(result.face_radiosity[0, 0] / RHO, 1.0, rtol=0.01)  # intensity 1 all around


def test_a_stage_lit_only_by_dome_light_1_is_not_black(tmp_path):
    path = plates_stage(tmp_path / "plates.usda", [(0, 1, 0)], "Y")
    stage = Usd.Stage.Open(str(path))
    UsdLux.DomeLight_1.Define(stage, "/World/Sky").CreateIntensityAttr(2.0)
    stage.Save()
    result = bake_plates(path)
    assert not result.scene.warnings
    np.testing.assert_allclose(result.face_radiosity[0, 0] / RHO, 2.0, rtol=1e-6)  # uniform: escaped rays, exact here


@pytest.mark.skipif(not (ASSETS / "McUsd" / "McUsd.usda").is_file(), reason="shared assets absent")
def test_mcusd_bakes_with_its_dome_texture(tmp_path, capsys):
    source = ASSETS / "McUsd" / "McUsd.usda"
    out = tmp_path / "McUsd.radiosity.usda"
    code = cli.main(
        [
            str(source),
            "-o",
            str(out),
            "--no-refine",
            "--rays-per-patch",
            "64",
            "--dome-rays-per-patch",
            "64",
            "--resolution",
            "256",
            "-q",
        ]
    )
    err = capsys.readouterr().err
    assert code == 0 and "texture:file" not in err and "internal error" not in err and "uniform" not in err
    assert out.is_file() and out.with_suffix(".png").is_file()
    assert Sdf.Layer.FindOrOpen(str(out)).customLayerData["warprad"]["settings"]["dome_rays_per_patch"] == 64
    (dome,) = warprad.usd_in.read_scene(source).textured_domes
    assert dome.radiance.shape == (128, 128, 3) and dome.prim_path == "/McUsd/Lights/DomeLight"
    # the 8-bit map decoded from sRGB (auto) x intensity 1: against Pillow's bytes and the sRGB curve
    from PIL import Image

    with Image.open(ASSETS / "McUsd" / "McUsd_materials" / "tex" / "_domelight.png") as image:
        encoded = np.asarray(image.convert("RGB"), dtype=np.float64) / 255
    linear = np.where(encoded <= 0.04045, encoded / 12.92, ((encoded + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(dome.radiance, linear, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("rotate_x", [None, 90.0])
def test_the_preview_reads_the_dome_as_the_sky_pass_does(tmp_path, rotate_x):
    """warprad.dome.radiance_towards at each texel centre's direction returns that texel (OpenEXR lat-long in the
    dome's frame, the light's transform included); a preview shows it where primary rays leave the scene."""
    from warprad.dome import radiance_towards
    from warprad.preview import auto_camera, render_preview, tone_map

    sky = np.random.default_rng(3).random((16, 32, 3)).astype(np.float32)
    texture = write_image(tmp_path / "sky.exr", sky)
    path = add_dome(plates_stage(tmp_path / "plates.usda", [(0, 1, 0)], "Y"), texture, rotate_x=rotate_x)
    result = warprad.bake(path, rays_per_patch=64)
    scene = result.scene
    (dome,) = scene.textured_domes
    directions = pixel_directions(16, 32).reshape(-1, 3) @ dome.to_world.T  # dome frame -> world
    np.testing.assert_allclose(radiance_towards(None, [dome], directions), sky.reshape(-1, 3), rtol=1e-6)
    image = render_preview(result, resolution=64)
    # The top-left pixel's primary ray (it misses the plate): through the pixel's centre of a 64 x 64 image.
    camera = scene.camera or auto_camera(*scene.bounds(), scene.up_axis)
    corner = (
        np.asarray(camera.forward)
        + (1 / 64 - 1) * camera.tan_half_width * np.asarray(camera.right)
        + (1 - 1 / 64) * camera.tan_half_height * np.asarray(camera.up)
    )
    expected = radiance_towards(None, [dome], (corner / np.linalg.norm(corner))[None])
    assert np.array_equal(image[0, 0], tone_map(expected, result.display_scale)[0])
