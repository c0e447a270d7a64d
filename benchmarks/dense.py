"""Dense meshes (docs/dense-meshes.md): the cost follows the patch size, not the triangle count.

Usage: python -m benchmarks.dense [--big] [--skip-cornell] [--skip-tori] [--skip-scaling] [--repeat N]
       [--double-sided-tori] [--double-sided-scaling] [--out docs/bench]

1. The measured Cornell box as the 8 x 8-grid box (tools/make_cornell_dense.py, walls split 2 x 2
   per reference face, blocks whole) and with every face but the light cut into ~3 mm quads
   (``--big`` adds 1 mm; the 3 mm box also at ``refine_depth=0``, one refinement pass, and both traced
   through their source triangles, ``merge_coplanar_rays=False``): bake time (all stages but kernel
   loading; ``--repeat N``: the median of N runs), peak memory (VmHWM of a process of its own), patches,
   ray triangles, and RMS / max
   of the region means against Mitsuba (benchmarks/data/cornell_grid_mitsuba.json, benchmarks.validation's
   error). Target: the dense
   boxes within 2x of the 8 x 8 box's time and within the targets (RMS <= 1 %, max <= 3 %).
2. Subdivided tori on a floor under a dome and a sun, clustered against one patch per source
   triangle (``cluster_cone_deg=None``): time, memory, and the change of region means (each torus
   in 8 sectors x 2 halves, inner and outer; the floor in 4 x 4 cells). Target: >= 10x faster at
   <= 2 % RMS change. ``--double-sided-tori`` runs the same with the tori doubleSided (their faces
   cluster too, each cluster with a back twin; a face value is the mean of its two sides).
3. Scaling in source triangles: one scene (a 2 m floor and a 0.4 m block standing on it, every face cut
   into square quads of one size, under a sun and a dome) at about 100 k and 1 M source triangles
   (``--big`` adds 4 M), clustered bakes at the default patch size: time per stage, patches, peak
   memory, each also traced through its source triangles (``merge_coplanar_rays=False``). Target: time
   and memory flat in the triangle count once the clusters reach the patch size. ``--double-sided-scaling``
   runs it again with the floor doubleSided.

Prints a table, writes dense.json and dense.png into ``--out``: dense.json holds each section's rows
from its latest run (a section skipped keeps its rows there, each row names the command that made
it), the plot all of them. Sizes are chosen to finish in a few minutes on a 2-core machine; ``--big``
runs the larger rows.
"""

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CORNELL_DATA = ROOT.parent / "shared" / "data" / "cornell_box.json"

# One bake in a process of its own: its peak memory is its own (VmHWM, see benchmarks.run).
BAKE = """
import json, sys, time
import numpy as np
import warprad
from benchmarks.run import peak_rss_mb
settings = json.loads(sys.argv[2])
start, cpu = time.perf_counter(), time.process_time()
r = warprad.bake(sys.argv[1], **settings)
wall, cpu = time.perf_counter() - start, time.process_time() - cpu
np.save(sys.argv[3], r.face_radiosity)
print(json.dumps({"faces": r.scene.face_count, "triangles": len(r.scene.triangles), "patches": r.patches.count,
                  "ray_triangles": len(r.patches.ray_triangles),
                  "rays": r.summary["rays_cast"], "refined_faces": r.summary["refined_faces"],
                  "bake_s": sum(v for k, v in r.timings_s.items() if k != "kernel_load"), "wall_s": wall, "cpu_s": cpu,
                  "peak_mb": peak_rss_mb(), "timings_s": r.timings_s}))
"""


def bake_in_process(path, settings, faces_out):
    proc = subprocess.run(
        [sys.executable, "-c", BAKE, str(path), json.dumps(settings), str(faces_out)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "bake failed")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def cornell_rows(folder: Path, big: bool, repeat: int = 1):
    """The Cornell rows; with ``repeat`` > 1 each case is baked that many times (cases interleaved, so the load
    falls on all alike) and the row is the run of median bake time, with every run's bake time in ``bake_s_runs``."""
    sys.path.insert(0, str(ROOT / "tools"))
    from make_cornell_dense import write

    from benchmarks.validation import FLOOR, MITSUBA_REFERENCE, rms_and_max
    from warprad.usd_in import read_scene

    reference = json.loads(MITSUBA_REFERENCE.read_text())
    # (case, the stage's make_cornell_dense arguments, bake settings): the 3 mm box also with one refinement
    # pass (refine_depth 0), the speed the further pilots cost against what they sharpen, and each also traced
    # through its source triangles (merge_coplanar_rays False), what the merged ray surface saves.
    cases = [
        ("8x8 grid", {"walls_split": 2}, {}),
        ("3 mm quads", {"size_mm": 3.0}, {}),
        ("3 mm quads, --no-ray-merge", {"size_mm": 3.0}, {"merge_coplanar_rays": False}),
        ("3 mm quads, --refine-depth 0", {"size_mm": 3.0}, {"refine_depth": 0}),
        (
            "3 mm quads, --refine-depth 0 --no-ray-merge",
            {"size_mm": 3.0},
            {"refine_depth": 0, "merge_coplanar_rays": False},
        ),
    ] + ([("1 mm quads", {"size_mm": 1.0}, {})] if big else [])
    runs, written = {name: [] for name, _, _ in cases}, {}
    for _ in range(repeat):
        for name, kw, settings in cases:
            key = json.dumps(kw, sort_keys=True)
            if key not in written:
                path = folder / f"cornell_{len(written)}.usda"
                written[key] = (path, write(path, data_path=CORNELL_DATA, **kw))
            path, regions = written[key]
            row = bake_in_process(path, settings, folder / "faces.npy")
            faces = np.load(folder / "faces.npy")
            row["rms"], row["max"] = rms_and_max(_region_errors(read_scene(path), faces, regions, reference, FLOOR))
            runs[name].append(row)
    rows = []
    for name, _, _ in cases:
        ordered = sorted(runs[name], key=lambda r: r["bake_s"])
        row = {"case": name, **ordered[(len(ordered) - 1) // 2]}
        if repeat > 1:
            row["bake_s_runs"] = [r["bake_s"] for r in runs[name]]
        rows.append(row)
        _print_row(
            row, f"{row['ray_triangles']:8d} ray triangles  RMS {100 * row['rms']:.2f} %  max {100 * row['max']:.2f} %"
        )
    return rows


def _region_errors(scene, face_radiosity, regions, reference, floor):
    """Relative errors of the non-emitting reference faces' area-weighted region means (as benchmarks.validation)."""
    area = _face_areas(scene)
    meshes = {m.prim_path: m for m in scene.meshes}
    ours, mean, emitting = [], [], []
    for prim_path, faces in reference["faces"].items():
        mesh, region = meshes[prim_path], regions[prim_path]
        span = slice(mesh.first_face, mesh.first_face + mesh.face_count)
        ours.append(_region_means(region, area[span], face_radiosity[span], len(faces)))
        emitting.append(
            np.bincount(region, weights=np.any(scene.face_emission[span] > 0, axis=1), minlength=len(faces)) > 0
        )
        mean += [f[0] for f in faces]
    ours, mean, emitting = np.concatenate(ours), np.array(mean), np.concatenate(emitting)
    return ((ours - mean) / np.maximum(mean, floor * mean.mean(axis=1, keepdims=True)))[~emitting]


def _face_areas(scene):
    p = scene.points[scene.triangles]
    tri = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    return np.bincount(scene.triangle_face, weights=tri, minlength=scene.face_count)


def _region_means(region, area, values, count):
    total = np.bincount(region, weights=area, minlength=count)
    return (
        np.stack(
            [np.bincount(region, weights=area * values[:, c], minlength=count) for c in range(values.shape[1])], axis=1
        )
        / np.maximum(total, 1e-300)[:, None]
    )


def torus_quads(centre, major, minor, n_around, n_tube):
    """(n_around n_tube, 4, 3) quads of a torus about +Y, wound counter-clockwise seen from outside."""
    u = 2 * np.pi * np.arange(n_around + 1) / n_around
    v = 2 * np.pi * np.arange(n_tube + 1) / n_tube
    uu, vv = np.meshgrid(u, v, indexing="ij")
    ring = major + minor * np.cos(vv)
    p = np.stack([ring * np.cos(uu), minor * np.sin(vv), ring * np.sin(uu)], axis=-1) + np.asarray(centre, dtype=float)
    i, j = np.meshgrid(np.arange(n_around), np.arange(n_tube), indexing="ij")
    i, j = i.reshape(-1), j.reshape(-1)
    quads = np.stack([p[i, j], p[i, j + 1], p[i + 1, j + 1], p[i + 1, j]], axis=1)
    outward = quads.mean(axis=1) - (
        np.asarray(centre)
        + np.stack(
            [major * np.cos(u[i] + np.pi / n_around), np.zeros(len(i)), major * np.sin(u[i] + np.pi / n_around)], axis=1
        )
    )
    normal = np.cross(quads[:, 1] - quads[:, 0], quads[:, 2] - quads[:, 0])
    flip = (normal * outward).sum(axis=1) < 0
    quads[flip] = quads[flip][:, ::-1]
    return quads


def tori_stage(path, n_around, n_tube, double_sided=False):
    """Three tori (major 0.3 m, minor 0.1 m) resting on a 3 m floor, under a dome and a sun; regions per face.
    ``double_sided``: the tori are doubleSided (each face a back, inside the tube, that nothing lights)."""
    from pxr import Gf, Usd, UsdGeom, UsdLux

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.Xform.Define(stage, "/World")
    regions = {}

    def mesh(name, quads, colour):
        points, index = np.unique(np.round(quads.reshape(-1, 3), 9), axis=0, return_inverse=True)
        _define_mesh(stage, name, points, index.reshape(-1, 4), colour)

    floor = np.array([[[-1.5, 0, 1.5], [1.5, 0, 1.5], [1.5, 0, -1.5], [-1.5, 0, -1.5]]])
    mesh("Floor", floor, (0.5, 0.5, 0.5))
    regions["/World/Floor"] = ("cells", None)
    for k, (x, z, colour) in enumerate(
        [(-0.75, 0.3, (0.7, 0.3, 0.2)), (0.0, -0.4, (0.3, 0.6, 0.3)), (0.75, 0.3, (0.6, 0.6, 0.7))]
    ):
        centre = np.array([x, 0.1, z])
        quads = torus_quads(centre, 0.3, 0.1, n_around, n_tube)
        mesh(f"Torus{k}", quads, colour)
        if double_sided:
            UsdGeom.Mesh(stage.GetPrimAtPath(f"/World/Torus{k}")).CreateDoubleSidedAttr(True)
        c = quads.mean(axis=1) - centre
        sector = np.floor((np.arctan2(c[:, 2], c[:, 0]) + np.pi) / (2 * np.pi) * 8).astype(np.int64) % 8
        outer = (np.hypot(c[:, 0], c[:, 2]) > 0.3).astype(np.int64)
        regions[f"/World/Torus{k}"] = ("sectors", 2 * sector + outer)
    dome = UsdLux.DomeLight.Define(stage, "/World/Sky")
    dome.CreateIntensityAttr(0.3)
    sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
    sun.CreateIntensityAttr(3.0)
    sun.CreateAngleAttr(0.53)
    UsdGeom.Xformable(sun).AddRotateXYZOp().Set(Gf.Vec3f(-50.0, 30.0, 0.0))
    stage.GetRootLayer().Save()
    return regions


def tori_region_means(scene, faces, regions):
    area = _face_areas(scene)
    out = []
    for m in scene.meshes:
        span = slice(m.first_face, m.first_face + m.face_count)
        kind, region = regions[m.prim_path]
        if kind == "cells":  # the floor is one face: its value
            out.append(faces[span])
        else:
            out.append(_region_means(region, area[span], faces[span], 16))
    return np.concatenate(out)


def tori_rows(folder: Path, big: bool, double_sided=False):
    from warprad.usd_in import read_scene

    n_around, n_tube = (400, 160) if big else (256, 96)
    path = folder / "tori.usda"
    regions = tori_stage(path, n_around, n_tube, double_sided)
    scene = read_scene(path)
    rows, means = [], {}
    label = f"tori {n_around}x{n_tube}" + (" doubleSided" if double_sided else "")
    for name, settings in (("clustered", {}), ("one patch per triangle", {"cluster_cone_deg": None})):
        row = bake_in_process(path, settings, folder / "faces.npy")
        means[name] = tori_region_means(scene, np.load(folder / "faces.npy"), regions)
        rows.append({"case": f"{label}: {name}", **row})
    base, ours = means["one patch per triangle"], means["clustered"]
    change = (ours - base) / np.maximum(base, 0.1 * base.mean(axis=1, keepdims=True))
    rows[0]["rms_change"], rows[0]["max_change"] = float(np.sqrt(np.mean(change**2))), float(np.abs(change).max())
    rows[0]["speedup"] = rows[1]["bake_s"] / rows[0]["bake_s"]
    rows[0]["cpu_speedup"] = rows[1]["cpu_s"] / rows[0]["cpu_s"]  # less moved by other jobs on the cores
    for row in rows:
        extra = (
            (
                f"region means {100 * row['rms_change']:.2f} % RMS, {100 * row['max_change']:.2f} % max from one patch "
                f"per triangle; {row['speedup']:.1f}x faster ({row['cpu_speedup']:.1f}x in CPU time)"
            )
            if "speedup" in row
            else ""
        )
        _print_row(row, extra)
    return rows


# Stages of BakeResult.timings_s summed into the scaling table's columns (kernel loading left out).
SCALING_STAGES = {
    "read": ("read_usd",),
    "clusters": ("clusters",),
    "pilot": ("refine_pilot",),
    "patches+BVH": ("patches", "bvh_build"),
    "rays": ("form_factors", "external_light", "direct_light"),
    "solve": ("solve", "noise"),
    "reconstruction": ("interpolate",),
}
# Floor quads per side for about 100 k, 1 M and 4 M source triangles (2.4 n^2: the floor's 2 n^2 and the
# block's five sides of (n / 5)^2 quads, two triangles each).
SCALING_SIDES = (204, 645)
SCALING_SIDES_BIG = (1291,)


def _grid(origin, u, v, nu, nv):
    """(points, (nu nv, 4) quad indices) of nu x nv quads spanning origin + [0,1]u + [0,1]v, counter-clockwise
    around u x v, points shared between neighbouring quads."""
    i, j = np.meshgrid(np.arange(nu + 1), np.arange(nv + 1), indexing="ij")
    points = (
        np.asarray(origin, float)
        + (i.reshape(-1, 1) / nu) * np.asarray(u, float)
        + (j.reshape(-1, 1) / nv) * np.asarray(v, float)
    )
    at = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    quads = np.stack([at[:-1, :-1], at[1:, :-1], at[1:, 1:], at[:-1, 1:]], axis=-1).reshape(-1, 4)
    return points, quads


def _define_mesh(stage, name, points, quads, colour, soup=False):
    """A UsdGeom.Mesh of quads at /World/<name> bound to a UsdPreviewSurface of diffuseColor ``colour``;
    ``soup``: each quad with four points of its own (a triangle soup's layout: the same surface)."""
    from pxr import Gf, Sdf, UsdGeom, UsdShade, Vt

    if soup:
        points, quads = points[quads.reshape(-1)], np.arange(quads.size).reshape(quads.shape)

    m = UsdGeom.Mesh.Define(stage, f"/World/{name}")
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(points, dtype=np.float32)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(quads), 4, np.int32)))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(quads.reshape(-1), dtype=np.int32)))
    material = UsdShade.Material.Define(stage, f"/World/Looks/{name}")
    shader = UsdShade.Shader.Define(stage, f"/World/Looks/{name}/Surface")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*colour))
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(m.GetPrim()).Bind(material)


def scaling_stage(path, n, double_sided_floor=False, soup=False):
    """A 2 m floor of n x n quads (y up) and a 0.4 m block standing on it (five sides of n/5 x n/5 quads, no
    bottom), under a normalized sun (irradiance 3, 0.53 degrees, 35 degrees from the zenith) and a dome of
    radiance 0.3. Written as a binary layer (.usdc), as production assets are. ``soup``: every quad has its own
    four points. Returns the source triangles."""
    from pxr import Gf, Usd, UsdGeom, UsdLux

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    _define_mesh(stage, "Floor", *_grid((0, 0, 0), (2, 0, 0), (0, 0, -2), n, n), (0.5, 0.5, 0.5), soup)
    if double_sided_floor:
        UsdGeom.Mesh(stage.GetPrimAtPath("/World/Floor")).CreateDoubleSidedAttr(True)
    m, s, x0, z0 = max(1, round(n / 5)), 0.4, 0.8, -1.2
    sides = [  # (origin, u, v) with u x v pointing out of the block
        ((x0, 0, z0 + s), (s, 0, 0), (0, s, 0)),
        ((x0, 0, z0), (0, s, 0), (s, 0, 0)),
        ((x0, s, z0), (0, 0, s), (s, 0, 0)),
        ((x0, 0, z0), (0, 0, s), (0, s, 0)),
        ((x0 + s, 0, z0), (0, s, 0), (0, 0, s)),
    ]
    points, quads = [], []
    for origin, u, v in sides:
        p, q = _grid(origin, u, v, m, m)
        quads.append(q + sum(len(x) for x in points))
        points.append(p)
    _define_mesh(stage, "Block", np.concatenate(points), np.concatenate(quads), (0.6, 0.4, 0.3), soup)
    dome = UsdLux.DomeLight.Define(stage, "/World/Sky")
    dome.CreateIntensityAttr(0.3)
    sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
    sun.CreateIntensityAttr(3.0)
    sun.CreateAngleAttr(0.53)
    sun.CreateNormalizeAttr(True)
    UsdGeom.Xformable(sun).AddRotateXYZOp().Set(Gf.Vec3f(-55.0, 20.0, 0.0))
    stage.GetRootLayer().Save()
    return 2 * (n * n + 5 * m * m)


def scaling_rows(folder: Path, big: bool, double_sided_floor=False):
    """Each size at the defaults, then traced through its source triangles (``merge_coplanar_rays=False``,
    the case named ``... --no-ray-merge``; the plot shows the default rows)."""
    rows = []
    label = "doubleSided floor scaling" if double_sided_floor else "scaling"
    for n in SCALING_SIDES + (SCALING_SIDES_BIG if big else ()):
        path = folder / f"scaling_{n}.usdc"
        triangles = scaling_stage(path, n, double_sided_floor)
        for merge in (True, False):
            row = bake_in_process(path, {} if merge else {"merge_coplanar_rays": False}, folder / "faces.npy")
            assert row["triangles"] == triangles, (row["triangles"], triangles)
            row["stages_s"] = {
                column: sum(row["timings_s"].get(k, 0.0) for k in keys) for column, keys in SCALING_STAGES.items()
            }
            case = f"{label}: {triangles / 1e6:.2f} M triangles" + ("" if merge else ", --no-ray-merge")
            rows.append({"case": case, "merge_coplanar_rays": merge, **row})
            stages = "  ".join(f"{k} {v:5.1f}" for k, v in row["stages_s"].items())
            _print_row(rows[-1], f"{row['ray_triangles']:8d} ray triangles  {stages}")
    return rows


def soup_scaling_rows(folder: Path, big: bool):
    """Each size with its points shared and as a triangle soup (every quad its own four points): what welding
    the soup costs, and that it bakes the same face values (their largest difference printed)."""
    rows = []
    for n in SCALING_SIDES + (SCALING_SIDES_BIG if big else ()):
        faces = {}
        for soup in (False, True):
            path = folder / f"scaling_{n}_{'soup' if soup else 'shared'}.usdc"
            triangles = scaling_stage(path, n, soup=soup)
            row = bake_in_process(path, {}, folder / "faces.npy")
            faces[soup] = np.load(folder / "faces.npy")
            points = "a triangle soup" if soup else "shared points"
            rows.append({"case": f"scaling, {points}: {triangles / 1e6:.2f} M triangles", **row})
            _print_row(rows[-1], f"reconstruction {row['timings_s'].get('interpolate', 0.0):5.2f} s")
        difference = np.abs(faces[True] - faces[False]).max()
        print(f"  faces' largest difference, soup against shared points: {difference:.3g}")
    return rows


def _print_row(row, extra):
    print(
        f"  {row['case']:40s} {row['faces']:9d} faces {row['patches']:8d} patches {row['bake_s']:8.1f} s "
        f"{row['peak_mb']:7.0f} MB  {extra}",
        flush=True,
    )


def plot(rows, out: Path):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("  (matplotlib not installed: no plot)")
        return
    fig, (left, middle, right) = plt.subplots(1, 3, figsize=(16, 4.5))
    box = [r for r in rows if r.get("section", _section(r)) == "cornell"]
    for r in box:  # a legend, not annotations: the 3 mm cases lie close together
        left.scatter(
            r["bake_s"], 100 * r["rms"], s=40, label=f"{r['case']} ({r['patches']} patches, {r['peak_mb']:.0f} MB)"
        )
    if box:
        left.legend(fontsize=7, loc="lower right")
    left.set_xlabel("bake time (s)")
    left.set_ylabel("RMS of region means vs Mitsuba (%)")
    left.set_title("Cornell box: 8 x 8 grid vs dense quads")
    left.set_xscale("log")
    left.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # the minor labels overlap
    tori = [r for r in rows if r.get("section", _section(r)) in ("tori", "tori_double_sided")]
    middle.bar(
        [
            ("clustered" if r["case"].endswith("clustered") else "per triangle")
            + ("\ndoubleSided" if "doubleSided" in r["case"] else "")
            for r in tori
        ],
        [r["bake_s"] for r in tori],
    )
    middle.tick_params(axis="x", labelsize=8)
    middle.set_ylabel("bake time (s)")
    middle.set_yscale("log")
    middle.set_title(tori[0]["case"].split(": ")[0].replace(" doubleSided", "") if tori else "tori")
    scaling = sorted(
        (r for r in rows if r.get("section") == "scaling" and r.get("merge_coplanar_rays", True)),
        key=lambda r: r["triangles"],
    )
    if scaling:
        triangles = np.array([r["triangles"] for r in scaling], dtype=float)
        bottom = np.zeros(len(scaling))
        for column in SCALING_STAGES:
            seconds = np.array([r["stages_s"][column] for r in scaling])
            right.bar(np.arange(len(scaling)), seconds, bottom=bottom, label=column)
            bottom += seconds
        right.set_xticks(
            np.arange(len(scaling)),
            [f"{t / 1e6:.1f} M triangles\n{r['patches']} patches" for t, r in zip(triangles, scaling)],
            fontsize=8,
        )
        right.set_ylabel("bake time by stage (s)")
        right.legend(fontsize=7, loc="upper left")
        memory = right.twinx()
        memory.plot(np.arange(len(scaling)), [r["peak_mb"] / 1000 for r in scaling], "ko-")
        memory.set_ylabel("peak memory (GB, black)")
        right.set_title("clustered bakes by source triangles")
    fig.tight_layout()
    fig.savefig(out / "dense.png", dpi=120)
    print(f"  wrote {out / 'dense.png'}")


def _section(row):
    """The section of a row written before rows named theirs."""
    return "tori" if row["case"].startswith("tori") else "scaling" if row["case"].startswith("scaling") else "cornell"


def _kept_rows(path: Path, sections_run):
    """The rows of ``path`` (dense.json) of the sections not run this time: each section's rows are its last run's."""
    if not path.exists():
        return []
    return [r for r in json.loads(path.read_text()) if r.get("section", _section(r)) not in sections_run]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--big", action="store_true", help="add the 1 mm box, the larger tori and the 4 M-triangle scaling row"
    )
    parser.add_argument("--out", default=str(ROOT / "docs" / "bench"), help="folder for dense.json and dense.png")
    parser.add_argument("--skip-cornell", action="store_true")
    parser.add_argument("--skip-tori", action="store_true")
    parser.add_argument("--skip-scaling", action="store_true")
    parser.add_argument(
        "--repeat", type=int, default=1, help="bake each Cornell case this many times and keep the median's run"
    )
    parser.add_argument(
        "--double-sided-tori", action="store_true", help="also the tori section with the tori doubleSided"
    )
    parser.add_argument(
        "--double-sided-scaling", action="store_true", help="also the scaling section with its floor doubleSided"
    )
    parser.add_argument(
        "--soup-scaling",
        action="store_true",
        help="also the scaling stage as a triangle soup beside it sharing its points (the weld's cost)",
    )
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, sections_run = [], []
    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_cornell:
            if not CORNELL_DATA.exists():
                print(f"  {CORNELL_DATA} missing: no Cornell rows")
            else:
                print("Cornell box (region means of the 4 x 4-grid reference faces):")
                rows += cornell_rows(Path(tmp), args.big, args.repeat)
                sections_run.append("cornell")
                base = rows[0]
                for r in rows[1:]:
                    print(
                        f"  {r['case']}: {r['bake_s'] / base['bake_s']:.2f}x the 8x8 box's time (target <= 2), "
                        f"{r['peak_mb'] / base['peak_mb']:.2f}x its memory"
                    )
        if not args.skip_tori:
            print("Tori under a dome and a sun:")
            rows += [{**r, "section": "tori"} for r in tori_rows(Path(tmp), args.big)]
            sections_run.append("tori")
        if args.double_sided_tori:
            print("The tori doubleSided (each face a back twin inside the tube):")
            rows += [{**r, "section": "tori_double_sided"} for r in tori_rows(Path(tmp), args.big, double_sided=True)]
            sections_run.append("tori_double_sided")
        if not args.skip_scaling:
            print("Scaling in source triangles (floor and block under a sun and a dome, clustered; stages in s):")
            rows += [{**r, "section": "scaling"} for r in scaling_rows(Path(tmp), args.big)]
            sections_run.append("scaling")
            base = next(r for r in rows if r["case"].startswith("scaling"))
            for r in rows:
                if r["case"].startswith("scaling") and r is not base and r["merge_coplanar_rays"]:
                    print(
                        f"  {r['case']}: {r['triangles'] / base['triangles']:.1f}x the triangles, "
                        f"{r['bake_s'] / base['bake_s']:.2f}x the time, {r['peak_mb'] / base['peak_mb']:.2f}x the "
                        f"memory, {r['patches'] / base['patches']:.2f}x the patches"
                    )
        if args.double_sided_scaling:
            print("The scaling stage with its floor doubleSided (each floor cluster a back twin):")
            rows += [
                {**r, "section": "scaling_double_sided"}
                for r in scaling_rows(Path(tmp), args.big, double_sided_floor=True)
            ]
            sections_run.append("scaling_double_sided")
        if args.soup_scaling:
            print("The scaling stage as a triangle soup against it sharing its points:")
            rows += [{**r, "section": "scaling_soup"} for r in soup_scaling_rows(Path(tmp), args.big)]
            sections_run.append("scaling_soup")
    command = "python -m benchmarks.dense " + " ".join(sys.argv[1:] if argv is None else argv)
    rows = [{**r, "section": r.get("section", "cornell"), "command": command.strip()} for r in rows]
    rows = _kept_rows(out / "dense.json", sections_run) + rows
    (out / "dense.json").write_text(json.dumps(rows, indent=1, default=float))
    print(f"  wrote {out / 'dense.json'}")
    if rows:
        plot(rows, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
