"""UsdUVTexture inputs averaged per patch, and UVs and normals carried to the refined mesh."""

import numpy as np
import pytest
from conftest import EMITTER, author_stage, bind_albedo_texture, parallel_rectangles_ff, write_image
from PIL import Image
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt

import warprad

SQUARE = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]


def srgb_encode(linear):
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)


def textured_floor(tmp_path, pixels, varname="st"):
    Image.fromarray(pixels).save(tmp_path / "albedo.png")
    path = author_stage(tmp_path / "textured.usda", [{"name": "Floor", "faces": [SQUARE]}, EMITTER])
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Floor"))
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(
        varname, Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying
    )
    st.Set(Vt.Vec2fArray([(0, 0), (1, 0), (1, 1), (0, 1)]))
    mesh.CreateNormalsAttr([(0, 0, 1)] * 4)
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.faceVarying)
    bind_albedo_texture(stage, mesh, "albedo.png", varname)
    stage.Save()
    return path


def test_uniform_srgb_texture_equals_the_constant_colour(tmp_path):
    pixels = np.full((8, 8, 3), np.round(255 * srgb_encode(np.array(0.5))), dtype=np.uint8)
    result = warprad.bake(textured_floor(tmp_path, pixels))
    assert result.face_radiosity[0, 0] == pytest.approx(0.5 * parallel_rectangles_ff(1, 1, 1), rel=0.01)


def test_texture_detail_survives_in_the_patches(tmp_path):
    pixels = np.zeros((4, 8, 3), dtype=np.uint8)
    pixels[:, 4:] = 255  # right half white (u > 0.5), left half black
    result = warprad.bake(textured_floor(tmp_path, pixels, varname="uvs"))
    p = result.patches
    floor = p.face == 0
    u = p.vertices[p.corners][:, :, 0]  # u = x on this floor; keep clear of bilinear blending at pixel edges
    left = floor & np.all((u > 0.07) & (u < 0.43), axis=1)
    right = floor & np.all((u > 0.57) & (u < 0.93), axis=1)
    assert np.all(result.patch_rho[left] < 0.01) and np.all(result.patch_rho[right] > 0.99)
    assert not [w for w in result.scene.warnings if "outside [0, 1]" in w]  # sRGB white decodes to 1 + 2.4e-5
    assert result.patch_radiosity[left].max() == 0.0 and result.patch_radiosity[right].min() > 0.1
    # the face value is the area mean: about half the white floor's
    assert result.face_radiosity[0, 0] == pytest.approx(0.5 * 0.999 * parallel_rectangles_ff(1, 1, 1), rel=0.05)


def test_refined_mesh_carries_uvs_and_normals(tmp_path):
    pixels = np.full((2, 2, 3), 128, dtype=np.uint8)
    path = textured_floor(tmp_path, pixels)
    out = tmp_path / "o.usda"
    warprad.bake(path).write(out, refined_mesh=True)
    stage = Usd.Stage.Open(str(out))
    refined = UsdGeom.Mesh(stage.GetPrimAtPath("/WarpradRefined/World_Floor"))
    points = np.asarray(refined.GetPointsAttr().Get())
    indices = np.asarray(refined.GetFaceVertexIndicesAttr().Get())
    st = UsdGeom.PrimvarsAPI(refined).GetPrimvar("st")
    assert st.GetInterpolation() == "faceVarying"
    np.testing.assert_allclose(np.asarray(st.Get()), points[indices][:, :2], atol=1e-6)  # st = (x, y) on this floor
    normals = np.asarray(refined.GetNormalsAttr().Get())
    assert refined.GetNormalsInterpolation() == "faceVarying" and np.allclose(normals, (0, 0, 1))


def test_reflectance_texels_above_one_are_clipped_with_a_warning(tmp_path):
    """A float EXR albedo with texels at 2 bakes as the same texture clipped to 1 (and warns); it is not refused."""
    texels = np.full((4, 8, 3), 0.25, np.float32)
    texels[:, 4:] = 2.0  # right half brighter than white

    def bake_with(name, pixels):
        folder = tmp_path / name
        folder.mkdir()
        path = textured_floor(folder, np.zeros((1, 1, 3), np.uint8))
        write_image(folder / "albedo.exr", pixels)
        path.write_text(path.read_text().replace("@albedo.png@", "@albedo.exr@"))
        return warprad.bake(path)

    bright = bake_with("bright", texels)
    clipped = bake_with("clipped", np.minimum(texels, 1.0))
    warnings = [w for w in bright.scene.warnings if "albedo.exr" in w]
    assert len(warnings) == 1 and "outside [0, 1]" in warnings[0], bright.scene.warnings
    assert not [w for w in clipped.scene.warnings if "albedo.exr" in w]
    assert bright.patch_rho.max() <= 0.999 and np.array_equal(bright.patch_rho, clipped.patch_rho)
    assert np.array_equal(bright.face_radiosity, clipped.face_radiosity)
    assert bright.scene.face_rho[0] == pytest.approx(clipped.scene.face_rho[0])  # the fallback: the clipped mean


def test_an_unreadable_texture_gives_its_authored_fallback(tmp_path):
    """UsdUVTexture: a missing file gives inputs:fallback (no scale or bias), baking as that constant colour."""
    path = textured_floor(tmp_path, np.zeros((1, 1, 3), np.uint8))
    stage = Usd.Stage.Open(str(path))
    texture = UsdShade.Shader(stage.GetPrimAtPath("/World/Looks/Albedo/Texture"))
    texture.GetInput("file").Set("missing.png")
    texture.CreateInput("fallback", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(0.6, 0.4, 0.2, 1.0))
    texture.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(0.5, 0.5, 0.5, 1.0))
    stage.Save()
    result = warprad.bake(path)
    warnings = [w for w in result.scene.warnings if "missing.png" in w]
    assert len(warnings) == 1 and "inputs:fallback" in warnings[0], result.scene.warnings
    np.testing.assert_allclose(result.scene.face_rho[0], (0.6, 0.4, 0.2), rtol=1e-6)
    floor = result.patch_rho[result.patches.face == 0]
    np.testing.assert_allclose(floor, np.broadcast_to((0.6, 0.4, 0.2), floor.shape), rtol=1e-6)
    expected = np.array([0.6, 0.4, 0.2]) * parallel_rectangles_ff(1, 1, 1)
    np.testing.assert_allclose(result.face_radiosity[0], expected, rtol=0.01)


def test_a_material_bound_to_many_meshes_reads_its_texture_once(tmp_path):
    """Three meshes share one textured material: one image in memory (one Texture), one warning for its texels
    above 1, and each mesh's face value is that texture's clipped mean."""
    texels = np.full((4, 8, 3), 0.25, np.float32)
    texels[:, 4:] = 2.0
    write_image(tmp_path / "albedo.exr", texels)
    squares = [{"name": f"M{i}", "faces": [[(x + 2 * i, y, 0) for x, y, _ in SQUARE]]} for i in range(3)]
    path = author_stage(tmp_path / "shared.usda", squares + [EMITTER])
    stage = Usd.Stage.Open(str(path))
    for i in range(3):
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"/World/M{i}"))
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(
            "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying
        )
        st.Set(Vt.Vec2fArray([(0, 0), (1, 0), (1, 1), (0, 1)]))
        if i == 0:
            bind_albedo_texture(stage, mesh, "albedo.exr")
        else:
            material = UsdShade.Material(stage.GetPrimAtPath("/World/Looks/Albedo"))
            UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    stage.Save()
    scene = warprad.usd_in.read_scene(path)
    assert len(scene.textures) == 3 and all(t is scene.textures[0][2] for _, _, t in scene.textures)
    assert scene.textures[0][2].image.max() == 1.0
    assert len([w for w in scene.warnings if "albedo.exr" in w]) == 1
    np.testing.assert_allclose(scene.face_rho[:3], np.full((3, 3), 0.625), rtol=1e-6)  # (0.25 + 1) / 2
