"""Write a dense Cornell box: every face of usd_scenes/cornell_grid.usda but the light cut into ~SIZE mm quads.

Usage: python tools/make_cornell_dense.py [SIZE_MM] [OUT.usda] [../shared/data/cornell_box.json]

Each 4 x 4-grid face of the walls (tools/make_cornell_grid.py, n = 4) and each block
face is cut bilinearly into m x l quads of about SIZE mm a side, so every dense face
lies inside one face of the Mitsuba reference (benchmarks/data/cornell_grid_mitsuba.json):
``regions(...)`` gives, per mesh, the reference face of each dense face, for region
means. The light stays one face. Same materials, camera and conventions as
tools/make_cornell_box.py; points are welded per mesh.
"""

import json
import math
import sys
from pathlib import Path

import numpy as np
from pxr import Usd, UsdGeom, UsdShade, Vt

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_cornell_box import COLOURS, LIGHT_RADIANCE, WALLS, add_camera, add_material  # noqa: E402
from make_cornell_grid import ceiling_grid, grid  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data" / "cornell_box.json"


def reference_faces(data):
    """Per mesh prim name, the faces of usd_scenes/cornell_grid.usda (4 x 4 walls, single block faces)."""
    steps = np.linspace(0.0, 1.0, 5)
    faces = {
        prim: ceiling_grid(data["ceiling"], data["light"], 4)
        if prim == "Ceiling"
        else grid(data[WALLS[prim]], steps, steps)
        for prim in WALLS
    }
    faces["Light"] = [data["light"]]
    faces["ShortBlock"], faces["TallBlock"] = data["short_block"], data["tall_block"]
    return faces


def cut(quad, size_mm):
    """The quad cut bilinearly into quads of about size_mm a side."""
    q = np.asarray(quad, dtype=float)
    m = max(1, math.ceil(max(np.linalg.norm(q[1] - q[0]), np.linalg.norm(q[2] - q[3])) / size_mm - 1e-9))
    n = max(1, math.ceil(max(np.linalg.norm(q[3] - q[0]), np.linalg.norm(q[2] - q[1])) / size_mm - 1e-9))
    u, v = np.meshgrid(np.linspace(0, 1, m + 1), np.linspace(0, 1, n + 1), indexing="xy")
    p = (
        ((1 - u) * (1 - v))[..., None] * q[0]
        + (u * (1 - v))[..., None] * q[1]
        + (u * v)[..., None] * q[2]
        + ((1 - u) * v)[..., None] * q[3]
    )
    i, j = np.meshgrid(np.arange(m), np.arange(n), indexing="xy")
    i, j = i.reshape(-1), j.reshape(-1)
    return np.stack([p[j, i], p[j, i + 1], p[j + 1, i + 1], p[j + 1, i]], axis=1)  # (m n, 4, 3), wound like quad


def split(quad, n):
    """The quad cut bilinearly into n x n quads."""
    q = np.asarray(quad, dtype=float)
    return (
        cut(
            q,
            max(
                np.linalg.norm(q[1] - q[0]),
                np.linalg.norm(q[2] - q[3]),
                np.linalg.norm(q[3] - q[0]),
                np.linalg.norm(q[2] - q[1]),
            )
            / n
            * (1 + 1e-9),
        )
        if n > 1
        else q[None]
    )


def dense_faces(data, size_mm=None, walls_split=None):
    """Per mesh prim name: ((faces, 4, 3) quads, (faces,) index of the reference face each lies in).

    ``walls_split``: instead of ~size_mm quads everywhere, each wall face of the 4 x 4 grid cut
    into walls_split x walls_split and the blocks left whole (walls_split 2: the 8 x 8-grid box).
    """
    out = {}
    for prim, faces in reference_faces(data).items():
        if walls_split:
            pieces = [split(f, walls_split) if prim in WALLS else np.asarray([f], dtype=float) for f in faces]
        else:
            pieces = [cut(f, size_mm) if prim != "Light" else np.asarray([f], dtype=float) for f in faces]
        out[prim] = (np.concatenate(pieces), np.repeat(np.arange(len(faces)), [len(p) for p in pieces]))
    return out


def add_dense_mesh(stage, path, quads, material):
    flat = quads.reshape(-1, 3)
    points, index = np.unique(np.round(flat, 6), axis=0, return_inverse=True)
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(quads), 4, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(index.reshape(-1).astype(np.int32)))
    mesh.CreateSubdivisionSchemeAttr("none")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)


def write(out_path, size_mm=None, data_path=DATA, walls_split=None):
    """Write the stage (see dense_faces); returns {prim path: (faces,) reference face index} for region means."""
    data = json.loads(Path(data_path).read_text())
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 0.001)
    root = UsdGeom.Xform.Define(stage, "/CornellBox")
    stage.SetDefaultPrim(root.GetPrim())
    how = (
        f"walls cut into {4 * walls_split} x {4 * walls_split} grids"
        if walls_split
        else f"every face but the light cut into ~{size_mm} mm quads"
    )
    stage.GetRootLayer().documentation = (
        f"Cornell box (measured data, mm, Y up), {how} inside the faces of usd_scenes/cornell_grid.usda, "
        "written by tools/make_cornell_dense.py"
    )
    UsdGeom.Scope.Define(stage, "/CornellBox/Materials")
    mats = {name: add_material(stage, name.capitalize(), rgb) for name, rgb in COLOURS.items()}
    mats["light"] = add_material(stage, "Light", COLOURS["white"], LIGHT_RADIANCE)
    colour = {"RedWall": "red", "GreenWall": "green", "Light": "light"}
    regions = {}
    for prim, (quads, region) in dense_faces(data, size_mm, walls_split).items():
        add_dense_mesh(stage, f"/CornellBox/{prim}", quads, mats[colour.get(prim, "white")])
        regions[f"/CornellBox/{prim}"] = region
    add_camera(stage, data["camera"])
    stage.GetRootLayer().Export(str(out_path))
    return regions


def region_errors(result, regions, reference):
    """(F_ref,) names and (F_ref, 3) relative errors of the area-weighted region means against the reference,
    non-emitting regions only, with benchmarks.validation's floor on the denominator."""
    from benchmarks.validation import FLOOR

    scene = result.scene
    tri_pos = scene.points[scene.triangles]
    tri_area = 0.5 * np.linalg.norm(np.cross(tri_pos[:, 1] - tri_pos[:, 0], tri_pos[:, 2] - tri_pos[:, 0]), axis=1)
    face_area = np.bincount(scene.triangle_face, weights=tri_area, minlength=scene.face_count)
    meshes = {m.prim_path: m for m in scene.meshes}
    names, ours, mean, emitting = [], [], [], []
    for prim_path, faces in reference["faces"].items():
        mesh, region = meshes[prim_path], regions[prim_path]
        span = slice(mesh.first_face, mesh.first_face + mesh.face_count)
        area = face_area[span]
        total = np.bincount(region, weights=area, minlength=len(faces))
        ours.append(
            np.stack(
                [
                    np.bincount(region, weights=area * result.face_radiosity[span, c], minlength=len(faces))
                    for c in range(3)
                ],
                axis=1,
            )
            / total[:, None]
        )
        emitting.append(
            np.bincount(region, weights=np.any(scene.face_emission[span] > 0, axis=1), minlength=len(faces)) > 0
        )
        names += [f"{prim_path}[{i}]" for i in range(len(faces))]
        mean += [f[0] for f in faces]
    ours, mean, emitting = np.concatenate(ours), np.array(mean), np.concatenate(emitting)
    rel = (ours - mean) / np.maximum(mean, FLOOR * mean.mean(axis=1, keepdims=True))
    return [n for n, e in zip(names, emitting) if not e], rel[~emitting]


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("size_mm", nargs="?", type=float, default=3.0, help="quad side, mm (default 3)")
    parser.add_argument("out", nargs="?", help="stage to write (default cornell_dense_<SIZE>mm.usda)")
    parser.add_argument("data", nargs="?", default=str(DATA), help="the measured box (default %(default)s)")
    args = parser.parse_args()
    out = Path(args.out or f"cornell_dense_{args.size_mm:g}mm.usda")
    faces = write(out, args.size_mm, args.data)
    print(f"wrote {out}: {sum(len(r) for r in faces.values())} faces")
