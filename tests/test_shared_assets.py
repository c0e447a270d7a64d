"""usd-wg public assets (../shared/assets) bake as a user would bake them, with the materials they author.

Each test skips when its asset folder is absent; bakes are coarse (a few seconds to ~20 s).
"""

from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
from pxr import Sdf, Usd, UsdGeom, UsdLux

import warprad
from warprad.report import energy_balance
from warprad.usd_in import read_scene

ASSETS = Path(__file__).resolve().parents[2] / "shared" / "assets"
SHADER_BALL = ASSETS / "StandardShaderBall" / "standard_shader_ball_scene.usda"
TEAPOT = ASSETS / "Teapot" / "Teapot.usd"
BOX = "/standard_shader_ball_scene/box"
# ACEScg (AP1, D60) -> linear Rec.709 (D65, Bradford), as published with the ACES transforms: the reference
# conversion, independent of the OpenColorIO config the reader uses.
ACESCG_TO_REC709 = np.array(
    [[1.70505, -0.62179, -0.08326], [-0.13026, 1.14080, -0.01055], [-0.02400, -0.12897, 1.15297]]
)


def needs(path):
    return pytest.mark.skipif(not path.exists(), reason=f"{path.parent.name} is not in ../shared/assets")


def mesh_faces(scene, prim_path):
    mesh = next(m for m in scene.meshes if m.prim_path == prim_path)
    return slice(mesh.first_face, mesh.first_face + mesh.face_count)


def exr_mean(path):
    pixels = oiio.ImageBuf(str(path)).get_pixels(oiio.FLOAT)
    return np.asarray(pixels, dtype=np.float64).reshape(-1, 3).mean(axis=0)


@needs(SHADER_BALL)
def test_shader_ball_walls_read_their_materialx_exr_images():
    """The box walls bind (purpose full) MaterialX materials whose base_color is an mtlximage on an EXR.

    The walls are neutral grey pixel by pixel, so the reference is the same
    whether the file is read as ACEScg (its name) or as linear Rec.709 (it is
    untagged): the ACEScg matrix's rows sum to 1 within 1e-5.
    """
    scene = read_scene(SHADER_BALL)
    for wall in ("back", "front", "left", "right", "top"):
        reference = ACESCG_TO_REC709 @ exr_mean(SHADER_BALL.parent / "maps" / f"wall_{wall}.ACEScg.exr")
        np.testing.assert_allclose(scene.face_rho[mesh_faces(scene, f"{BOX}/{wall}")], [reference] * 2, rtol=1e-4)
        assert 0.5 < reference[0] < 0.6  # the image, not the 0.8 default nor displayColor
    textured = {Path(t.path).name for kind, _, t in scene.textures if kind == "rho"}
    assert {f"wall_{w}.ACEScg.exr" for w in ("back", "front", "left", "right", "top")} <= textured
    # the missing ground map is one warning, and the ground keeps base_color's default (OpenPBR: 1 x 0.8)
    assert len([w for w in scene.warnings if "ground.ACEScg.exr" in w]) == 1
    np.testing.assert_allclose(
        scene.face_rho[mesh_faces(scene, "/standard_shader_ball_scene/ground/grid")], 0.8, rtol=1e-6
    )


@needs(SHADER_BALL)
@pytest.mark.parametrize(
    "example, model, rho",
    [
        ("mtlx_gold", "OpenPBRSurface", None),  # from the document, compared below
        ("mtlx_bubblegum", "standard_surface", (0.999, 0.22, 0.493)),  # subsurface 1: subsurface_color, red clamped
    ],
)
def test_shader_ball_binds_materials_from_mtlx_documents(example, model, rho):
    """The example materials are .mtlx documents USD cannot compose; the ball binds them by path."""
    stage = Usd.Stage.Open(str(SHADER_BALL))
    stage.GetPrimAtPath("/standard_shader_ball_scene").GetVariantSet("example_material").SetVariantSelection(example)
    stage.GetPrimAtPath("/standard_shader_ball_scene/materials/examples").GetVariantSet(
        "material_model"
    ).SetVariantSelection(model)
    scene = read_scene(stage)
    if rho is None:  # gold_openpbr.mtlx: base_weight x base_color, read back with MaterialX itself
        import MaterialX as mx

        document = mx.createDocument()
        mx.readFromXmlFile(document, str(SHADER_BALL.parent / "example_materials" / "gold_openpbr.mtlx"))
        shader = document.getNode("gold").getInput("surfaceshader").getConnectedNode()
        weight = shader.getInput("base_weight")
        rho = (float(weight.getValue()) if weight is not None else 1.0) * np.asarray(
            list(shader.getInput("base_color").getValue())
        )
    surface = scene.face_rho[mesh_faces(scene, "/standard_shader_ball_scene/shader_ball/material_surface")]
    np.testing.assert_allclose(surface, np.broadcast_to(rho, surface.shape), rtol=1e-5)
    assert not [w for w in scene.warnings if "examples/mtlx" in w]


@needs(SHADER_BALL)
def test_shader_ball_bakes_with_its_energy_balanced():
    result = warprad.bake(SHADER_BALL, patch_size_rel=0.05, rays_per_patch=64, refine_threshold=None)
    b = result.face_radiosity
    assert np.all(np.isfinite(b)) and b.min() >= -1e-6 * b.max()  # >= 0 up to the solver's tolerance
    walls = result.face_radiosity[mesh_faces(result.scene, f"{BOX}/back")]
    assert walls.min() > 0  # lit by the RectLights
    assert abs(energy_balance(result)["relative_imbalance"]) < 0.01


def lit_teapot(tmp_path):
    """Teapot.usd (no light of its own) under a uniform DomeLight of radiance 1, added in a layer above it."""
    layer = Sdf.Layer.CreateNew(str(tmp_path / "lit_teapot.usda"))
    layer.subLayerPaths.append(str(TEAPOT))
    stage = Usd.Stage.Open(layer)
    UsdLux.DomeLight.Define(stage, "/Sky").CreateIntensityAttr(1.0)
    stage.Save()
    return stage


@needs(TEAPOT)
def test_teapot_reads_its_primvar_reader_diffuse_and_bakes_under_a_dome(tmp_path):
    """diffuseColor <- UsdPrimvarReader_float3 'displayColor' (Ceramic, lime green): every face reads the primvar.

    Under a uniform sky of radiance L = 1 with no floor, B = rho (L x sky
    fraction + sum_j F_ij B_j) <= rho L per channel (every B_j <= rho L and the
    sky fraction plus the F_ij sum to at most 1), with equality on faces that
    see only sky: the lid's knob comes within a few percent of it.
    """
    stage = lit_teapot(tmp_path)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Teapot/Geometry"))
    primvar = np.asarray(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("displayColor").Get(), dtype=np.float64)
    assert primvar.shape == (1, 3)
    result = warprad.bake(stage, patch_size_rel=0.05, rays_per_patch=64, refine_threshold=None)
    scene = result.scene
    assert not [w for w in scene.warnings if "PrimvarReader" in w]
    np.testing.assert_allclose(scene.face_rho, np.broadcast_to(primvar, scene.face_rho.shape), rtol=1e-6)
    b = result.face_radiosity
    assert np.all(b[:, 2] == 0)  # rho_blue = 0
    assert b[:, 1].max() <= primvar[0, 1] * 1.02  # rho L, within the rays' noise
    assert b[:, 1].max() >= primvar[0, 1] * 0.9
    assert abs(energy_balance(result)["relative_imbalance"]) < 0.02
