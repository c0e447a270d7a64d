"""Write warprad/data/cornell_box.usda from the measured Cornell box data.

Usage: python tools/make_cornell_box.py [../shared/data/cornell_box.json] [warprad/data/cornell_box.usda]

The data's light is coplanar with the ceiling; here the ceiling is cut: it is
four quads around a hole that the light fills exactly, so nothing overlaps and
no energy is lost to z-fighting. mm, Y up; walls face into the box, blocks
face out (checked below). RGB values are the commonly used ones from the
data's notes; the light also reflects like the white walls.
"""

import json
import sys
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade

ROOT = Path(__file__).resolve().parent.parent
COLOURS = {"white": (0.725, 0.71, 0.68), "red": (0.63, 0.065, 0.05), "green": (0.14, 0.45, 0.091)}
LIGHT_RADIANCE = (17.0, 12.0, 4.0)


def normal(quad):
    q = np.asarray(quad, dtype=float)
    n = np.cross(q[1] - q[0], q[2] - q[0])
    return n / np.linalg.norm(n)


def ceiling_around_light(ceiling, light):
    # Pair each outer corner with the nearest light corner, then bridge consecutive pairs.
    outer = [np.asarray(p, float) for p in ceiling]
    inner = [min(light, key=lambda q: np.linalg.norm(np.subtract(q, o)[[0, 2]])) for o in outer]
    return [[outer[i], outer[(i + 1) % 4], inner[(i + 1) % 4], inner[i]] for i in range(4)]


def add_mesh(stage, path, quads, material):
    points, indices = [], []
    for quad in quads:
        for p in quad:
            key = tuple(float(c) for c in np.round(np.asarray(p, dtype=float), 6))
            if key not in points:
                points.append(key)
            indices.append(points.index(key))
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr([Gf.Vec3f(*p) for p in points])
    mesh.CreateFaceVertexCountsAttr([4] * len(quads))
    mesh.CreateFaceVertexIndicesAttr(indices)
    mesh.CreateSubdivisionSchemeAttr("none")
    mesh.CreateExtentAttr(UsdGeom.PointBased.ComputeExtent(mesh.GetPointsAttr().Get()))
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)


def add_material(stage, name, diffuse, emissive=None):
    material = UsdShade.Material.Define(stage, f"/CornellBox/Materials/{name}")
    shader = UsdShade.Shader.Define(stage, f"/CornellBox/Materials/{name}/PreviewSurface")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*diffuse))
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
    if emissive:
        shader.CreateInput("emissiveColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*emissive))
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    return material


def add_camera(stage, cam):
    camera = UsdGeom.Camera.Define(stage, "/CornellBox/Camera")
    camera.CreateFocalLengthAttr(cam["focal_length_mm"])
    camera.CreateHorizontalApertureAttr(cam["film_mm"][0])
    camera.CreateVerticalApertureAttr(cam["film_mm"][1])
    camera.CreateClippingRangeAttr(Gf.Vec2f(10.0, 10000.0))
    xform = UsdGeom.Xformable(camera)
    xform.AddTranslateOp().Set(Gf.Vec3d(*cam["position"]))
    xform.AddRotateYOp().Set(180.0)  # USD cameras look down -Z; the data looks down +Z


WALLS = {
    "Floor": "floor",
    "Ceiling": "ceiling",
    "BackWall": "back_wall",
    "RedWall": "red_wall",
    "GreenWall": "green_wall",
}
CENTRE = np.array([278.0, 274.4, 279.6])  # inside the box


def single_faces(prim, data):
    """The walls as the data's quads, the ceiling cut around the light."""
    return ceiling_around_light(data["ceiling"], data["light"]) if prim == "Ceiling" else [data[WALLS[prim]]]


def build_stage(data, wall_quads, documentation) -> str:
    """The Cornell box as USDA text; ``wall_quads(prim, data)`` gives each wall's faces."""
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 0.001)
    root = UsdGeom.Xform.Define(stage, "/CornellBox")
    stage.SetDefaultPrim(root.GetPrim())
    stage.GetRootLayer().documentation = documentation
    UsdGeom.Scope.Define(stage, "/CornellBox/Materials")
    mats = {name: add_material(stage, name.capitalize(), rgb) for name, rgb in COLOURS.items()}
    light_mat = add_material(stage, "Light", COLOURS["white"], LIGHT_RADIANCE)
    for prim in WALLS:
        quads = wall_quads(prim, data)
        for q in quads:
            assert np.dot(normal(q), CENTRE - np.mean(q, axis=0)) > 0, f"{prim} must face into the box"
        colour = "red" if prim == "RedWall" else "green" if prim == "GreenWall" else "white"
        add_mesh(stage, f"/CornellBox/{prim}", quads, mats[colour])
    assert normal(data["light"])[1] < -0.99, "the light must face down"
    add_mesh(stage, "/CornellBox/Light", [data["light"]], light_mat)
    for prim, key in (("ShortBlock", "short_block"), ("TallBlock", "tall_block")):
        quads = data[key]
        block_centre = np.mean([np.mean(q, axis=0) for q in quads], axis=0)
        for q in quads:
            assert np.dot(normal(q), np.mean(q, axis=0) - block_centre) > 0, f"{prim} faces must face out"
        add_mesh(stage, f"/CornellBox/{prim}", quads, mats["white"])
    add_camera(stage, data["camera"])
    return stage.GetRootLayer().ExportToString()


def main(data_path, out_path):
    data = json.loads(Path(data_path).read_text())
    doc = (
        "Cornell box from the Cornell Program of Computer Graphics' measured data (mm, Y up), "
        "written by tools/make_cornell_box.py"
    )
    Path(out_path).write_text(build_stage(data, single_faces, doc))
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main(
        sys.argv[1] if len(sys.argv) > 1 else ROOT.parent / "shared" / "data" / "cornell_box.json",
        sys.argv[2] if len(sys.argv) > 2 else ROOT / "warprad" / "data" / "cornell_box.usda",
    )
