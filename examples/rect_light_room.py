"""A room lit only by a UsdLux RectLight, authored and baked.

    python examples/rect_light_room.py OUT_DIR

The light is a 0.5 x 0.5 m RectLight with normalize on (its power stays the
same if you resize it) under the ceiling of a 3 x 2.5 x 3 m room with a table.
"""

import sys
from pathlib import Path

from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade

import warprad


def box(stage, path, size, centre, colour, inward=False):
    (sx, sy, sz), (cx, cy, cz) = size, centre
    corners = [
        (cx + dx * sx / 2, cy + dy * sy / 2, cz + dz * sz / 2) for dz in (-1, 1) for dy in (-1, 1) for dx in (-1, 1)
    ]
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]  # outward
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(corners)
    mesh.CreateFaceVertexCountsAttr([4] * 6)
    mesh.CreateFaceVertexIndicesAttr([i for q in quads for i in (q[::-1] if inward else q)])
    mesh.CreateSubdivisionSchemeAttr("none")
    material = UsdShade.Material.Define(stage, path + "_Look")
    shader = UsdShade.Shader.Define(stage, path + "_Look/Surface")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*colour))
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)


def author(path: Path) -> Path:
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/Room").GetPrim())
    box(stage, "/Room/Walls", (3, 3, 2.5), (0, 0, 1.25), (0.7, 0.7, 0.65), inward=True)
    box(stage, "/Room/Table", (1.2, 0.8, 0.75), (0.4, -0.3, 0.375), (0.55, 0.35, 0.2))
    light = UsdLux.RectLight.Define(stage, "/Room/Light")
    light.CreateWidthAttr(0.5)
    light.CreateHeightAttr(0.5)
    light.CreateIntensityAttr(20.0)
    light.CreateNormalizeAttr(True)
    light.CreateEnableColorTemperatureAttr(True)
    light.CreateColorTemperatureAttr(4000.0)
    light.AddTranslateOp().Set(Gf.Vec3d(0, 0, 2.45))  # RectLights emit along -Z: down
    stage.Save()
    return path


def main(out_dir):
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stage = author(out_dir / "rect_light_room.usda")
    result = warprad.bake(stage)
    result.write(out_dir / "rect_light_room.radiosity.usda", out_dir / "rect_light_room.radiosity.png")
    print(result.summary["energy"])


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else ".")
