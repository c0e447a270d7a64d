"""Stages authored in the tests, and analytic reference values."""

from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdGeom

from benchmarks.analytic import coaxial_disks_ff, parallel_rectangles_ff, perpendicular_rectangles_ff  # noqa: F401
from warprad.authoring import author_stage, block_on_floor, box_faces, grid_quads  # noqa: F401

ROOT = Path(__file__).resolve().parent.parent
# A black unit square at z = 1 facing down onto the unit square at z = 0, emitting E = 1.
EMITTER = {
    "name": "Emitter",
    "faces": [[(0, 0, 1), (0, 1, 1), (1, 1, 1), (1, 0, 1)]],
    "diffuse": (0, 0, 0),
    "emissive": (1, 1, 1),
}
CORNELL = ROOT / "warprad" / "data" / "cornell_box.usda"


def read_primvar(layer_path, prim_path, name="radiosity"):
    stage = Usd.Stage.Open(str(layer_path))
    primvar = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(prim_path)).GetPrimvar(name)
    return np.asarray(primvar.Get(), dtype=np.float64), primvar.GetInterpolation()


@pytest.fixture
def two_squares(tmp_path):
    """Emitter (E = 1, rho = 0) above a receiver (rho = 0.5), unit squares at distance 1."""
    receiver = [[(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]]
    emitter = [[(0, 0, 1), (0, 1, 1), (1, 1, 1), (1, 0, 1)]]
    return author_stage(
        tmp_path / "squares.usda",
        [
            {"name": "Receiver", "faces": receiver, "diffuse": (0.5, 0.5, 0.5)},
            {"name": "Emitter", "faces": emitter, "diffuse": (0, 0, 0), "emissive": (1, 1, 1)},
        ],
    )


def power_received(tmp_path, variants: dict, light: dict) -> list:
    """sum A B on the receiver, under ``light``, for each way of authoring it (name -> faces), exact view factors."""
    import warprad

    received = []
    for name, faces in variants.items():
        path = author_stage(
            tmp_path / f"{name}.usda", [{"name": "Receiver", "faces": faces, "diffuse": (0.5,) * 3}, light]
        )
        r = warprad.bake(path, form_factors="analytic", refine_threshold=None)
        receiver = r.patches.face < len(faces)
        received.append(float((r.patches.area * r.patch_radiosity[:, 0])[receiver].sum()))
    return received


def point_polygon_ff(x, normal, polygon):
    """Lambert's contour integral: the factor from a differential area at ``x`` (unit ``normal``) to a planar
    polygon (k, 3) wholly in front of it and unoccluded, 1/(2 pi) |sum_k gamma_k n . (v_k x v_k+1) / |v_k x v_k+1||.
    ``x`` (3,) gives a float; (N, 3) points give (N,) factors."""
    x = np.asarray(x, dtype=np.float64)
    v = np.asarray(polygon, dtype=np.float64) - x[..., None, :]
    w = np.roll(v, -1, axis=-2)
    cross = np.cross(v, w)
    length = np.linalg.norm(cross, axis=-1)
    gamma = np.arctan2(length, np.einsum("...ij,...ij->...i", v, w))
    along_normal = cross @ np.asarray(normal, dtype=np.float64) / np.maximum(length, 1e-300)
    factor = np.abs(np.sum(gamma * along_normal, axis=-1)) / (2 * np.pi)
    return float(factor) if x.ndim == 1 else factor


def located_regions(regions) -> np.ndarray:
    """(L,) the region of each located triangle of a warprad.ray_regions.RayRegions: the one whose cells list it
    (a region's cells are one block of the grid, ``cell_first`` on)."""
    out = np.full(len(regions.located_triangle), -1, dtype=np.int64)
    for g in range(regions.count):
        first, last = regions.cell_first[g], regions.cell_first[g] + regions.cells_u[g] * regions.cells_v[g]
        out[regions.cell_entry[regions.cell_start[first] : regions.cell_start[last]]] = g
    return out


def bind_albedo_texture(stage, mesh, file, varname="st"):
    """Bind ``mesh`` a UsdPreviewSurface whose diffuseColor is a UsdUVTexture of ``file`` read through the
    ``varname`` primvar (/World/Looks/Albedo)."""
    from pxr import Sdf, UsdShade

    material = UsdShade.Material.Define(stage, "/World/Looks/Albedo")
    surface = UsdShade.Shader.Define(stage, "/World/Looks/Albedo/Surface")
    surface.CreateIdAttr("UsdPreviewSurface")
    texture = UsdShade.Shader.Define(stage, "/World/Looks/Albedo/Texture")
    texture.CreateIdAttr("UsdUVTexture")
    texture.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(file)
    reader = UsdShade.Shader.Define(stage, "/World/Looks/Albedo/UV")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.Token).Set(varname)
    texture.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(texture.ConnectableAPI(), "rgb")
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)


def write_image(path, pixels, format_name="float"):
    """Write ``pixels`` (H, W[, C]) with OpenImageIO in ``format_name`` ("float", "half", "uint8", "uint16"),
    the values as given (unassociated alpha: nothing is unpremultiplied on write)."""
    import OpenImageIO as oiio

    pixels = np.ascontiguousarray(pixels)
    h, w = pixels.shape[:2]
    channels = 1 if pixels.ndim == 2 else pixels.shape[2]
    spec = oiio.ImageSpec(w, h, channels, format_name)
    spec.attribute("oiio:UnassociatedAlpha", 1)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec), oiio.geterror()
    assert out.write_image(pixels), out.geterror()
    out.close()
    return path
