"""Instanced props: instanceable references and a PointInstancer, each instance baked apart.

    python examples/instanced_props.py OUT_DIR

Three crates reference one prototype as instanceable prims and a
PointInstancer scatters five more, all under a ceiling light. In the output
layer the instanceable crates are de-instanced (instanceable = false) so each
carries its own primvars, and the scattered ones are written as meshes under
/WarpradInstances with the PointInstancer hidden.
"""

import sys
from pathlib import Path

from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade

import warprad


def crate_prototype(stage):
    stage.CreateClassPrim("/Prototypes")
    mesh = UsdGeom.Mesh.Define(stage, "/Prototypes/Crate/Geom")
    corners = [(x, y, z) for z in (0, 0.4) for y in (-0.2, 0.2) for x in (-0.2, 0.2)]
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]  # outward
    mesh.CreatePointsAttr(corners)
    mesh.CreateFaceVertexCountsAttr([4] * 6)
    mesh.CreateFaceVertexIndicesAttr([i for q in quads for i in q])
    mesh.CreateDisplayColorPrimvar().Set([(0.6, 0.45, 0.3)])


def author(path: Path) -> Path:
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/Set").GetPrim())
    crate_prototype(stage)
    floor = UsdGeom.Mesh.Define(stage, "/Set/Floor")
    floor.CreatePointsAttr([(-3, -3, 0), (3, -3, 0), (3, 3, 0), (-3, 3, 0)])
    floor.CreateFaceVertexCountsAttr([4])
    floor.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    floor.CreateDisplayColorPrimvar().Set([(0.7, 0.7, 0.7)])
    lamp = UsdGeom.Mesh.Define(stage, "/Set/Lamp")
    lamp.CreatePointsAttr([(-1, -1, 3), (-1, 1, 3), (1, 1, 3), (1, -1, 3)])  # faces down
    lamp.CreateFaceVertexCountsAttr([4])
    lamp.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    look = UsdShade.Material.Define(stage, "/Set/LampLook")
    shader = UsdShade.Shader.Define(stage, "/Set/LampLook/Surface")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("emissiveColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(5, 5, 5))
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(0, 0, 0))
    look.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(lamp.GetPrim()).Bind(look)
    for i, x in enumerate((-1.5, 0.0, 1.5)):
        crate = UsdGeom.Xform.Define(stage, f"/Set/Crate_{i}")
        crate.AddTranslateOp().Set(Gf.Vec3d(x, -1.5, 0))
        crate.GetPrim().GetReferences().AddInternalReference("/Prototypes/Crate")
        crate.GetPrim().SetInstanceable(True)
    scatter = UsdGeom.PointInstancer.Define(stage, "/Set/Scatter")
    proto = UsdGeom.Xform.Define(stage, "/Set/Scatter/Prototypes/Crate")
    proto.GetPrim().GetReferences().AddInternalReference("/Prototypes/Crate")
    scatter.CreatePrototypesRel().SetTargets([proto.GetPath()])
    scatter.CreateProtoIndicesAttr([0] * 5)
    scatter.CreatePositionsAttr([(x, 1.5, 0) for x in (-2.0, -1.0, 0.0, 1.0, 2.0)])
    stage.Save()
    return path


def main(out_dir):
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    result = warprad.bake(author(out_dir / "instanced_props.usda"))
    result.write(out_dir / "instanced_props.radiosity.usda", out_dir / "instanced_props.radiosity.png")
    for mesh in result.scene.meshes:
        print(
            f"{mesh.prim_path:45s} {mesh.output:8s} "
            f"{result.face_radiosity[mesh.first_face : mesh.first_face + mesh.face_count].mean():.4f}"
        )


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else ".")
