"""Stages authored in the tests, and analytic reference values."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade

ROOT = Path(__file__).resolve().parent.parent
CORNELL = ROOT / "usd_scenes" / "cornell_box.usda"
sys.path.insert(0, str(ROOT))


def parallel_rectangles_ff(a, b, c):
    """Howell: directly opposed a x b rectangles at distance c."""
    x, y = a / c, b / c
    return 2 / (math.pi * x * y) * (
        math.log(math.sqrt((1 + x * x) * (1 + y * y) / (1 + x * x + y * y)))
        + x * math.sqrt(1 + y * y) * math.atan(x / math.sqrt(1 + y * y))
        + y * math.sqrt(1 + x * x) * math.atan(y / math.sqrt(1 + x * x))
        - x * math.atan(x)
        - y * math.atan(y)
    )


def perpendicular_rectangles_ff(l, w, h):
    """Howell: from A1 (width w) to A2 (width h), perpendicular, sharing an edge of length l."""
    H, W = h / l, w / l
    a = (1 + W * W) * (1 + H * H) / (1 + W * W + H * H)
    b = (W * W * (1 + W * W + H * H) / ((1 + W * W) * (W * W + H * H))) ** (W * W)
    c = (H * H * (1 + W * W + H * H) / ((1 + H * H) * (W * W + H * H))) ** (H * H)
    return (1 / (math.pi * W)) * (
        W * math.atan(1 / W) + H * math.atan(1 / H) - math.sqrt(H * H + W * W) * math.atan(1 / math.sqrt(H * H + W * W))
        + 0.25 * math.log(a * b * c)
    )


def grid_quads(origin, u, v, nu, nv):
    """nu x nv quads spanning origin + [0,1]u + [0,1]v, counter-clockwise around u x v."""
    o, u, v = (np.asarray(x, dtype=float) for x in (origin, u, v))
    return [
        [o + u * i / nu + v * j / nv, o + u * (i + 1) / nu + v * j / nv, o + u * (i + 1) / nu + v * (j + 1) / nv, o + u * i / nu + v * (j + 1) / nv]
        for j in range(nv)
        for i in range(nu)
    ]


def box_faces(size=1.0, inward=True, n=1):
    """The six walls of the cube [0, size]^3, each an n x n grid of quads facing in (or out)."""
    s = float(size)
    walls = [
        ((0, 0, 0), (s, 0, 0), (0, s, 0)), ((0, 0, s), (s, 0, 0), (0, s, 0)),
        ((0, 0, 0), (s, 0, 0), (0, 0, s)), ((0, s, 0), (s, 0, 0), (0, 0, s)),
        ((0, 0, 0), (0, s, 0), (0, 0, s)), ((s, 0, 0), (0, s, 0), (0, 0, s)),
    ]
    centre = np.full(3, s / 2)
    faces = []
    for origin, u, v in walls:
        quads = grid_quads(origin, u, v, n, n)
        into = np.dot(np.cross(u, v), centre - np.asarray(origin, float)) > 0
        faces.append([q if into == inward else q[::-1] for q in quads])
    return faces


def author_stage(path, meshes, meters_per_unit=1.0, up_axis="Y"):
    """Write a stage of meshes: dicts with name, faces, and optional diffuse,
    emissive, display_color, orientation, translate, scale."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    UsdGeom.SetStageUpAxis(stage, up_axis)
    root = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(root.GetPrim())
    for m in meshes:
        points, counts, indices = [], [], []
        for face in m["faces"]:
            counts.append(len(face))
            for p in face:
                indices.append(len(points))
                points.append(Gf.Vec3f(*map(float, p)))
        mesh = UsdGeom.Mesh.Define(stage, f"/World/{m['name']}")
        mesh.CreatePointsAttr(points)
        mesh.CreateFaceVertexCountsAttr(counts)
        mesh.CreateFaceVertexIndicesAttr(indices)
        if "orientation" in m:
            mesh.CreateOrientationAttr(m["orientation"])
        if "translate" in m:
            mesh.AddTranslateOp().Set(Gf.Vec3d(*m["translate"]))
        if "scale" in m:
            mesh.AddScaleOp().Set(Gf.Vec3f(*m["scale"]))
        if "display_color" in m:
            mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set([Gf.Vec3f(*m["display_color"])])
        if "diffuse" in m or "emissive" in m:
            material = UsdShade.Material.Define(stage, f"/World/Looks/{m['name']}")
            shader = UsdShade.Shader.Define(stage, f"/World/Looks/{m['name']}/Surface")
            shader.CreateIdAttr("UsdPreviewSurface")
            if "diffuse" in m:
                shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*m["diffuse"]))
            if "emissive" in m:
                shader.CreateInput("emissiveColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*m["emissive"]))
            material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
            UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    stage.GetRootLayer().Save()
    return Path(path)


def read_primvar(layer_path, prim_path, name="radiosity"):
    stage = Usd.Stage.Open(str(layer_path))
    primvar = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(prim_path)).GetPrimvar(name)
    return np.asarray(primvar.Get(), dtype=np.float64), primvar.GetInterpolation()


@pytest.fixture
def two_squares(tmp_path):
    """Emitter (E = 1, rho = 0) above a receiver (rho = 0.5), unit squares at distance 1."""
    receiver = [[(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]]
    emitter = [[(0, 0, 1), (0, 1, 1), (1, 1, 1), (1, 0, 1)]]
    return author_stage(tmp_path / "squares.usda", [
        {"name": "Receiver", "faces": receiver, "diffuse": (0.5, 0.5, 0.5)},
        {"name": "Emitter", "faces": emitter, "diffuse": (0, 0, 0), "emissive": (1, 1, 1)},
    ])
