"""MaterialX surfaces (inlined in USD and in .mtlx documents), UsdPrimvarReader inputs, light-link warnings."""

import numpy as np
import pytest
from conftest import EMITTER, author_stage, parallel_rectangles_ff, write_image
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt

import warprad
from warprad.usd_in import read_scene

SQUARE = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]


def srgb_decode(encoded):
    """The sRGB transfer function (IEC 61966-2-1), written out as the independent reference."""
    return np.where(encoded <= 0.04045, encoded / 12.92, ((encoded + 0.055) / 1.055) ** 2.4)


def floor_stage(tmp_path, name="floor.usda", emitter=True, uv=True):
    path = author_stage(tmp_path / name, [{"name": "Floor", "faces": [SQUARE]}] + ([EMITTER] if emitter else []))
    stage = Usd.Stage.Open(str(path))
    if uv:
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Floor"))
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(
            "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying
        )
        st.Set(Vt.Vec2fArray([(0, 0), (1, 0), (1, 1), (0, 1)]))
    return stage


def inline_surface(stage, node_id, inputs, mesh="/World/Floor", name="Mtlx"):
    """A Material whose outputs:mtlx:surface is a Shader with this MaterialX nodedef id and input values."""
    material = UsdShade.Material.Define(stage, f"/World/Looks/{name}")
    shader = UsdShade.Shader.Define(stage, f"/World/Looks/{name}/Surface")
    shader.CreateIdAttr(node_id)
    for input_name, (type_name, value) in inputs.items():
        shader.CreateInput(input_name, type_name).Set(value)
    material.CreateSurfaceOutput("mtlx").ConnectToSource(shader.ConnectableAPI(), "out")
    UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath(mesh)).Bind(material)
    return shader


C3, F1 = Sdf.ValueTypeNames.Color3f, Sdf.ValueTypeNames.Float


@pytest.mark.parametrize(
    "node_id, inputs, rho",
    [
        (
            "ND_standard_surface_surfaceshader",
            {"base": (F1, 0.5), "base_color": (C3, Gf.Vec3f(0.8, 0.6, 0.4))},
            (0.4, 0.3, 0.2),
        ),
        (
            "ND_open_pbr_surface_surfaceshader",
            {"base_weight": (F1, 0.25), "base_color": (C3, Gf.Vec3f(0.8, 0.6, 0.4))},
            (0.2, 0.15, 0.1),
        ),
        ("ND_open_pbr_surface_surfaceshader", {}, (0.8, 0.8, 0.8)),  # the nodedef's defaults: 1.0 x 0.8
        (
            "ND_standard_surface_surfaceshader",
            {"subsurface": (F1, 0.25), "subsurface_color": (C3, Gf.Vec3f(0.0, 1.0, 0.0))},
            (0.6, 0.85, 0.6),
        ),  # lerp(1 x 0.8, (0, 1, 0), 0.25)
        ("ND_gltf_pbr_surfaceshader", {"base_color": (C3, Gf.Vec3f(0.1, 0.2, 0.3))}, (0.1, 0.2, 0.3)),
        ("ND_UsdPreviewSurface_surfaceshader", {"diffuseColor": (C3, Gf.Vec3f(0.3, 0.2, 0.1))}, (0.3, 0.2, 0.1)),
    ],
)
def test_inlined_materialx_diffuse_albedo(tmp_path, node_id, inputs, rho):
    stage = floor_stage(tmp_path)
    inline_surface(stage, node_id, inputs)
    scene = read_scene(stage)
    np.testing.assert_allclose(scene.face_rho[0], rho, rtol=1e-6)
    assert not [w for w in scene.warnings if "Floor" in w or "Mtlx" in w]


def test_open_pbr_emission_luminance_lights_the_floor(tmp_path):
    """E = emission_luminance x emission_color (nits -> radiance 1:1): the floor reads rho F E per channel."""
    stage = floor_stage(tmp_path)
    floor = UsdShade.Material.Define(stage, "/World/Looks/Grey")
    grey = UsdShade.Shader.Define(stage, "/World/Looks/Grey/Surface")
    grey.CreateIdAttr("UsdPreviewSurface")
    grey.CreateInput("diffuseColor", C3).Set(Gf.Vec3f(0.5, 0.5, 0.5))
    floor.CreateSurfaceOutput().ConnectToSource(grey.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath("/World/Floor")).Bind(floor)
    inline_surface(
        stage,
        "ND_open_pbr_surface_surfaceshader",
        {"base_weight": (F1, 0.0), "emission_luminance": (F1, 2.0), "emission_color": (C3, Gf.Vec3f(1.0, 0.5, 0.25))},
        mesh="/World/Emitter",
        name="Glow",
    )
    stage.Save()
    result = warprad.bake(stage.GetRootLayer().realPath)
    np.testing.assert_allclose(result.scene.face_emission[1], (2.0, 1.0, 0.5))
    expected = 0.5 * parallel_rectangles_ff(1, 1, 1) * np.array([2.0, 1.0, 0.5])
    np.testing.assert_allclose(result.face_radiosity[0], expected, rtol=0.01)


def test_standard_surface_emission_is_weight_times_colour(tmp_path):
    stage = floor_stage(tmp_path)
    inline_surface(
        stage,
        "ND_standard_surface_surfaceshader",
        {"emission": (F1, 3.0), "emission_color": (C3, Gf.Vec3f(0.5, 0.25, 1.0))},
    )
    np.testing.assert_allclose(read_scene(stage).face_emission[0], (1.5, 0.75, 3.0))


def test_image_node_through_a_nodegraph_is_averaged_per_patch(tmp_path):
    """base_color <- nodegraph output <- ND_image_color3 (srgb_texture) <- ND_texcoord_vector2: black, then 0.5."""
    encoded = 128
    pixels = np.zeros((4, 8, 3), dtype=np.uint8)
    pixels[:, 4:] = encoded
    write_image(tmp_path / "half.png", pixels, "uint8")
    stage = floor_stage(tmp_path)
    surface = inline_surface(stage, "ND_standard_surface_surfaceshader", {"base": (F1, 1.0)})
    graph = UsdShade.NodeGraph.Define(stage, "/World/Looks/Mtlx/Graph")
    image = UsdShade.Shader.Define(stage, "/World/Looks/Mtlx/Graph/Image")
    image.CreateIdAttr("ND_image_color3")
    file_input = image.CreateInput("file", Sdf.ValueTypeNames.Asset)
    file_input.Set("half.png")
    file_input.GetAttr().SetColorSpace("srgb_texture")
    texcoord = UsdShade.Shader.Define(stage, "/World/Looks/Mtlx/Graph/UV")
    texcoord.CreateIdAttr("ND_texcoord_vector2")
    image.CreateInput("texcoord", Sdf.ValueTypeNames.Float2).ConnectToSource(texcoord.ConnectableAPI(), "out")
    graph.CreateOutput("colour", C3).ConnectToSource(image.ConnectableAPI(), "out")
    surface.CreateInput("base_color", C3).ConnectToSource(graph.ConnectableAPI(), "colour")
    stage.Save()
    result = warprad.bake(stage.GetRootLayer().realPath)
    linear = float(srgb_decode(encoded / 255))
    # OpenColorIO decodes in float32: 2e-5 from the float64 formula
    np.testing.assert_allclose(result.scene.face_rho[0], 0.5 * linear, rtol=1e-4)  # the image's mean as the face value
    p = result.patches
    u = p.vertices[p.corners][:, :, 0]
    floor = p.face == 0
    left = floor & np.all((u > 0.07) & (u < 0.43), axis=1)
    right = floor & np.all((u > 0.57) & (u < 0.93), axis=1)
    assert left.any() and right.any()
    assert np.all(result.patch_rho[left] < 1e-9)
    np.testing.assert_allclose(result.patch_rho[right], linear, rtol=1e-4)


MTLX_DOC = """<?xml version="1.0"?>
<materialx version="1.39" colorspace="lin_rec709">
  <nodegraph name="NG_tiles">
    <tiledimage name="tiles" type="color3">
      <input name="file" type="filename" value="stripes.png" colorspace="srgb_texture" />
      <input name="uvtiling" type="vector2" value="2, 1" />
    </tiledimage>
    <output name="out" type="color3" nodename="tiles" />
  </nodegraph>
  <standard_surface name="tiled_surface" type="surfaceshader">
    <input name="base" type="float" value="0.5" />
    <input name="base_color" type="color3" nodegraph="NG_tiles" output="out" />
  </standard_surface>
  <surfacematerial name="tiled" type="material">
    <input name="surfaceshader" type="surfaceshader" nodename="tiled_surface" />
  </surfacematerial>
  <open_pbr_surface name="lamp_surface" type="surfaceshader">
    <input name="emission_luminance" type="float" value="4" />
    <input name="emission_color" type="color3" value="0.25, 0.5, 1" />
  </open_pbr_surface>
  <surfacematerial name="lamp" type="material">
    <input name="surfaceshader" type="surfaceshader" nodename="lamp_surface" />
  </surfacematerial>
</materialx>
"""


def mtlx_stage(tmp_path, arc="reference", document="looks.mtlx"):
    """Floor bound to the document's material "tiled", the emitter to "lamp", through a USD arc to the document.

    reference/payload: /World/Looks/mtlx brings the document's /MaterialX/Materials, bindings name
    /World/Looks/mtlx/<material>; per-material: each /World/Looks/<material> references
    </MaterialX/Materials/<material>>; sublayer: the root layer sublayers the document, bindings name
    /MaterialX/Materials/<material> (usdMtlx's own paths).
    """
    pixels = np.zeros((2, 16, 3), dtype=np.uint8)
    pixels[:, 8:] = 255  # right half white; bilinear lookups blend over half a pixel (u +- 1/64 tiled twice)
    write_image(tmp_path / "stripes.png", pixels, "uint8")
    (tmp_path / "looks.mtlx").write_text(MTLX_DOC)
    stage = floor_stage(tmp_path)
    scope = stage.DefinePrim("/World/Looks/mtlx")
    if arc == "reference":
        scope.GetReferences().AddReference(document, "/MaterialX/Materials")
    elif arc == "payload":
        scope.GetPayloads().AddPayload(document, "/MaterialX/Materials")
    elif arc == "sublayer":
        stage.GetRootLayer().subLayerPaths.append(document)
    for mesh, material in (("/World/Floor", "tiled"), ("/World/Emitter", "lamp")):
        target = f"/World/Looks/mtlx/{material}"
        if arc == "per-material":
            target = f"/World/Looks/{material}"
            stage.DefinePrim(target).GetReferences().AddReference(document, f"/MaterialX/Materials/{material}")
        elif arc == "sublayer":
            target = f"/MaterialX/Materials/{material}"
        binding = UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath(mesh))
        binding.GetPrim().CreateRelationship("material:binding").SetTargets([target])
    UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Floor")).CreatePrimvar(
        "displayColor", Sdf.ValueTypeNames.Color3fArray, UsdGeom.Tokens.constant
    ).Set([(0.1, 0.2, 0.3)])
    stage.Save()
    return stage.GetRootLayer().realPath


@pytest.mark.parametrize("arc", ["reference", "payload", "per-material", "sublayer"])
def test_material_of_an_uncomposed_mtlx_document(tmp_path, arc):
    """USD cannot compose the .mtlx; the binding resolves to the document's material by name."""
    result = warprad.bake(mtlx_stage(tmp_path, arc))
    scene = result.scene
    np.testing.assert_allclose(scene.face_emission[1], (1.0, 2.0, 4.0))  # 4 nits x (0.25, 0.5, 1)
    np.testing.assert_allclose(scene.face_rho[0], 0.25, rtol=1e-4)  # 0.5 x the stripes' mean (OCIO: float32)
    p = result.patches
    u = p.vertices[p.corners][:, :, 0]
    floor = p.face == 0
    # tiled twice along u: black on u in (0, 0.25) and (0.5, 0.75), white on the other quarters
    dark = floor & (np.all((u > 0.03) & (u < 0.22), axis=1) | np.all((u > 0.53) & (u < 0.72), axis=1))
    lit = floor & (np.all((u > 0.28) & (u < 0.47), axis=1) | np.all((u > 0.78) & (u < 0.97), axis=1))
    assert dark.any() and lit.any()
    assert np.all(result.patch_rho[dark] < 1e-9)
    np.testing.assert_allclose(result.patch_rho[lit], 0.5, rtol=1e-4)
    assert not [w for w in scene.warnings if "mtlx" in w.lower() or "MaterialX" in w]


def test_missing_mtlx_document_warns_once_and_falls_back_to_display_color(tmp_path):
    path = mtlx_stage(tmp_path, document="absent.mtlx")
    stage = Usd.Stage.Open(path)
    stage.GetPrimAtPath("/World/Emitter").GetRelationship("material:binding").SetTargets(["/World/Looks/mtlx/tiled"])
    scene = read_scene(stage)  # two meshes bound to the one material
    np.testing.assert_allclose(scene.face_rho[0], (0.1, 0.2, 0.3), rtol=1e-6)
    warned = [w for w in scene.warnings if "absent.mtlx" in w]
    assert len(warned) == 1 and "/World/Looks/mtlx/tiled" in warned[0]


def test_material_absent_from_the_document_warns(tmp_path):
    path = mtlx_stage(tmp_path)
    stage = Usd.Stage.Open(path)
    stage.GetPrimAtPath("/World/Floor").GetRelationship("material:binding").SetTargets(["/World/Looks/mtlx/nothing"])
    scene = read_scene(stage)
    np.testing.assert_allclose(scene.face_rho[0], (0.1, 0.2, 0.3), rtol=1e-6)
    assert [w for w in scene.warnings if "/World/Looks/mtlx/nothing" in w and "looks.mtlx" in w]


def test_unreadable_input_warns_once_per_material_and_uses_the_inputs_value(tmp_path):
    stage = floor_stage(tmp_path)
    author = UsdGeom.Mesh.Define(stage, "/World/Floor2")
    author.CreatePointsAttr([(0, 0, 0.5), (1, 0, 0.5), (1, 1, 0.5)])
    author.CreateFaceVertexCountsAttr([3])
    author.CreateFaceVertexIndicesAttr([0, 1, 2])
    surface = inline_surface(stage, "ND_standard_surface_surfaceshader", {"base": (F1, 1.0)})
    UsdShade.MaterialBindingAPI.Apply(author.GetPrim()).Bind(
        UsdShade.Material(stage.GetPrimAtPath("/World/Looks/Mtlx"))
    )
    noise = UsdShade.Shader.Define(stage, "/World/Looks/Mtlx/Noise")
    noise.CreateIdAttr("ND_noise2d_color3")
    colour = surface.CreateInput("base_color", C3)
    colour.Set(Gf.Vec3f(0.3, 0.4, 0.5))
    colour.ConnectToSource(noise.ConnectableAPI(), "out")
    scene = read_scene(stage)
    np.testing.assert_allclose(scene.face_rho[[0, -1]], [(0.3, 0.4, 0.5)] * 2, rtol=1e-6)  # Floor, Floor2
    warned = [w for w in scene.warnings if "noise2d" in w]
    assert len(warned) == 1 and "/World/Looks/Mtlx" in warned[0]


def primvar_reader_stage(tmp_path, reader_id, primvar_type, values, interpolation, varname="tint", fallback=None):
    faces = [[(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], [(1, 0, 0), (2, 0, 0), (2, 1, 0), (1, 1, 0)]]
    path = author_stage(tmp_path / "tinted.usda", [{"name": "Floor", "faces": faces}, EMITTER])
    stage = Usd.Stage.Open(str(path))
    mesh = stage.GetPrimAtPath("/World/Floor")
    if values is not None:
        UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("tint", primvar_type, interpolation).Set(values)
    material = UsdShade.Material.Define(stage, "/World/Looks/Tinted")
    surface = UsdShade.Shader.Define(stage, "/World/Looks/Tinted/Surface")
    surface.CreateIdAttr("UsdPreviewSurface")
    reader = UsdShade.Shader.Define(stage, "/World/Looks/Tinted/Reader")
    reader.CreateIdAttr(reader_id)
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set(varname)
    if fallback is not None:
        reader.CreateInput("fallback", fallback[0]).Set(fallback[1])
    surface.CreateInput("diffuseColor", C3).ConnectToSource(reader.ConnectableAPI(), "result")
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(mesh).Bind(material)
    return stage


@pytest.mark.parametrize(
    "reader_id, primvar_type, values, interpolation, expected",
    [
        (
            "UsdPrimvarReader_float3",
            Sdf.ValueTypeNames.Color3fArray,
            [(0.1, 0.2, 0.3), (0.4, 0.5, 0.6)],
            "uniform",
            [(0.1, 0.2, 0.3), (0.4, 0.5, 0.6)],
        ),
        ("UsdPrimvarReader_float", Sdf.ValueTypeNames.FloatArray, [0.25], "constant", [(0.25,) * 3] * 2),
        # vertex values: each face the mean of its four corners (the points are not shared between faces here)
        (
            "UsdPrimvarReader_float",
            Sdf.ValueTypeNames.FloatArray,
            [0.1, 0.2, 0.3, 0.4, 0.5, 0.5, 0.5, 0.9],
            "vertex",
            [(0.25,) * 3, (0.6,) * 3],
        ),
        (
            "UsdPrimvarReader_float2",
            Sdf.ValueTypeNames.Float2Array,
            [(0.2, 0.4)] * 8,
            "faceVarying",
            [(0.2, 0.4, 0.0)] * 2,
        ),
    ],
)
def test_primvar_reader_on_diffuse_color(tmp_path, reader_id, primvar_type, values, interpolation, expected):
    scene = read_scene(primvar_reader_stage(tmp_path, reader_id, primvar_type, values, interpolation))
    np.testing.assert_allclose(scene.face_rho[:2], expected, rtol=1e-6)
    assert not [w for w in scene.warnings if "Reader" in w]


def test_primvar_reader_fallback_when_the_primvar_is_absent(tmp_path):
    stage = primvar_reader_stage(
        tmp_path,
        "UsdPrimvarReader_float3",
        None,
        None,
        None,
        fallback=(Sdf.ValueTypeNames.Float3, Gf.Vec3f(0.7, 0.6, 0.5)),
    )
    np.testing.assert_allclose(read_scene(stage).face_rho[:2], [(0.7, 0.6, 0.5)] * 2, rtol=1e-6)


def test_light_link_exclusion_warns_once_naming_the_light(tmp_path):
    stage = floor_stage(tmp_path, emitter=False)
    other = UsdGeom.Mesh.Define(stage, "/World/Other")
    other.CreatePointsAttr([(0, 0, 0.5), (1, 0, 0.5), (1, 1, 0.5)])
    other.CreateFaceVertexCountsAttr([3])
    other.CreateFaceVertexIndicesAttr([0, 1, 2])
    light = UsdLux.RectLight.Define(stage, "/World/Lamp")
    light.AddTranslateOp().Set(Gf.Vec3d(0.5, 0.5, 1))
    UsdLux.LightAPI(light).GetLightLinkCollectionAPI().GetExcludesRel().AddTarget("/World/Floor")
    shadows = UsdLux.LightAPI(light).GetShadowLinkCollectionAPI()
    shadows.CreateIncludeRootAttr(False)
    shadows.GetIncludesRel().AddTarget("/World/Floor")  # shadows only the floor: /World/Other is left out
    scene = read_scene(stage)
    warned = [w for w in scene.warnings if "light linking" in w]
    assert len(warned) == 1 and warned[0].startswith("/World/Lamp:")
    assert "lightLink excludes /World/Floor" in warned[0] and "shadowLink excludes /World/Other" in warned[0]


def test_no_light_link_warning_by_default(tmp_path):
    stage = floor_stage(tmp_path, emitter=False)
    UsdLux.RectLight.Define(stage, "/World/Lamp").AddTranslateOp().Set(Gf.Vec3d(0.5, 0.5, 1))
    assert not [w for w in read_scene(stage).warnings if "light linking" in w]


def test_geompropvalue_on_base_color_reads_the_primvar_per_face(tmp_path):
    """base_color <- ND_geompropvalue_color3 'tint' (uniform): rho = base x the face's primvar."""
    stage = primvar_reader_stage(
        tmp_path,
        "UsdPrimvarReader_float3",
        Sdf.ValueTypeNames.Color3fArray,
        [(0.2, 0.4, 0.6), (0.8, 0.6, 0.4)],
        "uniform",
    )
    surface = inline_surface(stage, "ND_standard_surface_surfaceshader", {"base": (F1, 0.5)})
    reader = UsdShade.Shader.Define(stage, "/World/Looks/Mtlx/Tint")
    reader.CreateIdAttr("ND_geompropvalue_color3")
    reader.CreateInput("geomprop", Sdf.ValueTypeNames.String).Set("tint")
    surface.CreateInput("base_color", C3).ConnectToSource(reader.ConnectableAPI(), "out")
    scene = read_scene(stage)
    np.testing.assert_allclose(scene.face_rho[:2], [(0.1, 0.2, 0.3), (0.4, 0.3, 0.2)], rtol=1e-6)


@pytest.mark.parametrize("default", [None, Gf.Vec3f(0.6, 0.4, 0.2)])
def test_a_missing_image_gives_its_authored_default_else_the_inputs_value(tmp_path, default):
    """MaterialX: an image that cannot be read gives the node's default; unauthored, base_color's own value."""
    stage = floor_stage(tmp_path)
    surface = inline_surface(
        stage, "ND_standard_surface_surfaceshader", {"base": (F1, 1.0), "base_color": (C3, Gf.Vec3f(0.3, 0.3, 0.3))}
    )
    image = UsdShade.Shader.Define(stage, "/World/Looks/Mtlx/Image")
    image.CreateIdAttr("ND_image_color3")
    image.CreateInput("file", Sdf.ValueTypeNames.Asset).Set("missing.png")
    if default is not None:
        image.CreateInput("default", C3).Set(default)
    surface.GetInput("base_color").ConnectToSource(image.ConnectableAPI(), "out")
    stage.Save()
    scene = read_scene(stage.GetRootLayer().realPath)
    expected = (0.3, 0.3, 0.3) if default is None else tuple(default)
    np.testing.assert_allclose(scene.face_rho[0], expected, rtol=1e-6)
    warnings = [w for w in scene.warnings if "missing.png" in w]
    assert len(warnings) == 1 and ("default" in warnings[0]) == (default is not None), scene.warnings
