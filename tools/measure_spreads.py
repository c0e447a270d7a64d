"""Measure each accuracy test's error over seeds, at the settings the test runs, to set its tolerance.

    python tools/measure_spreads.py [--seeds 5] [--only FAMILY ...] [--json OUT.json]

A bake is bit-identical for a seed, so a test at seed 0 never flakes; what its
tolerance has to absorb is a legitimate change that reshuffles the rays (another
sampler, a new sample stream). docs/testing.md sets each tolerance at about twice
the largest error seen here over the seeds, and lists these figures.
"""

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from conftest import (  # noqa: E402
    CORNELL,
    author_stage,
    coaxial_disks_ff,
    parallel_rectangles_ff,
    perpendicular_rectangles_ff,
)

import warprad  # noqa: E402
from warprad.authoring import (  # noqa: E402
    furnace_stage,
    glowing_wall_stage,
    near_small_emitter_cases,
    small_emitter_stage,
    sphere_light_stage,
)
from warprad.direct import hemisphere_share  # noqa: E402

FAMILIES = {}


def family(fn):
    FAMILIES[fn.__name__] = fn
    return fn


def rel(value, expected):
    return float(value / expected - 1.0)


@family
def pairs(folder, seeds):
    from benchmarks.peers import emitter_receiver_stage, pair_cases

    out = {}
    for name, (receiver, emitter, reference) in pair_cases().items():
        path = emitter_receiver_stage(folder / f"{name.replace(' ', '_')}.usda", receiver, emitter)
        out[name] = [rel(warprad.bake(path, seed=s).face_radiosity[0, 0], 0.5 * reference) for s in seeds]
    return out


@family
def enclosures(folder, seeds):
    out = {"power balance rho 0.9": []}
    stage = glowing_wall_stage(folder / "power.usda", 0.9)
    for s in seeds:
        r = warprad.bake(stage, seed=s)
        total = r.face_radiosity[:, 0].sum()  # unit faces, the light's included
        out["power balance rho 0.9"].append(rel(total, 1.0 / (1.0 - 0.9)))
    for rho in (0.9, 0.99, 0.999):
        path = furnace_stage(folder / f"furnace_{rho}.usda", rho)
        errors, bounds = [], []
        for s in seeds:
            r = warprad.bake(path, seed=s)
            errors.append(float(np.abs(r.face_radiosity / (1.0 / (1.0 - rho)) - 1).max()))
            bounds.append(r.solve.relative_error_bound)
        out[f"furnace rho {rho}: max face |error|"] = errors
        out[f"furnace rho {rho}: solver error bound"] = bounds
    return out


@family
def cube(folder, seeds):
    from conftest import box_faces
    from test_formfactors import face_form_factors

    path = author_stage(
        folder / "cube.usda",
        [{"name": "Cube", "faces": [q for w in box_faces() for q in w], "diffuse": (0.5,) * 3, "emissive": (1, 1, 1)}],
    )
    opposite = {0: 1, 1: 0, 2: 3, 3: 2, 4: 5, 5: 4}
    worst = []
    for s in seeds:
        F, _ = face_form_factors(warprad.bake(path, seed=s))
        errs = [
            abs(
                F[i, j]
                / (parallel_rectangles_ff(1, 1, 1) if opposite[i] == j else perpendicular_rectangles_ff(1, 1, 1))
                - 1
            )
            for i in range(6)
            for j in range(6)
            if i != j
        ]
        worst.append(float(max(errs)))
    return {"cube face factors: worst of 30": worst}


@family
def corner(folder, seeds):
    square = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
    emitter = [(0, 0, 0), (0, 1, 0), (0, 1, 1), (0, 0, 1)]
    path = author_stage(
        folder / "corner.usda",
        [
            {"name": "Floor", "faces": [square], "diffuse": (0.5,) * 3},
            {"name": "Wall", "faces": [emitter], "diffuse": (0, 0, 0), "emissive": (1, 1, 1)},
        ],
    )
    out = {}
    for k in (4, 8, 16, 32):
        out[f"room corner 1/{k}"] = [
            rel(
                warprad.bake(path, patch_size_rel=1 / k, seed=s).face_radiosity[0, 0],
                0.5 * perpendicular_rectangles_ff(1, 1, 1),
            )
            for s in seeds
        ]
    return out


@family
def tiny(folder, seeds):
    e = 1e-3
    path = author_stage(
        folder / "tiny.usda",
        [
            {"name": "Receiver", "faces": [[(0, 0, 0), (e, 0, 0), (e, e, 0), (0, e, 0)]], "diffuse": (0.5,) * 3},
            {
                "name": "Emitter",
                "faces": [[(0, 0, 1), (0, 1, 1), (1, 1, 1), (1, 0, 1)]],
                "diffuse": (0, 0, 0),
                "emissive": (1, 1, 1),
            },
        ],
    )
    from test_stability import TINY_SETTINGS, tiny_square_factor

    exact = tiny_square_factor(e)
    return {
        "1 mm square, 4096 rays, against the corner's 0.138532": [
            rel(warprad.bake(path, rays_per_patch=4096, seed=s).face_radiosity[0, 0], 0.5 * 0.138532) for s in seeds
        ],
        "1 mm square, the test's settings, against the square's factor": [
            rel(warprad.bake(path, seed=s, **TINY_SETTINGS).face_radiosity[0, 0], 0.5 * exact) for s in seeds
        ],
    }


@family
def small_light(folder, seeds):
    s_ = 0.2
    floor = [[(-2, -2, -0.001), (2, -2, -0.001), (2, 2, -0.001), (-2, 2, -0.001)]]
    path = author_stage(
        folder / "small_light.usda",
        [
            {"name": "Receiver", "faces": [[(0, 0, 0), (s_, 0, 0), (s_, s_, 0), (0, s_, 0)]], "diffuse": (0.5,) * 3},
            {
                "name": "Light",
                "faces": [[(0, 0, 1), (0, s_, 1), (s_, s_, 1), (s_, 0, 1)]],
                "diffuse": (0, 0, 0),
                "emissive": (1, 1, 1),
            },
            {"name": "Floor", "faces": floor, "diffuse": (0.0,) * 3},
        ],
    )
    expected = 0.5 * parallel_rectangles_ff(s_, s_, 1)
    return {
        "0.2 m light at 1 m, MIS": [rel(warprad.bake(path, seed=s).face_radiosity[0, 0], expected) for s in seeds],
        "0.2 m light at 1 m, hemisphere only": [
            rel(warprad.bake(path, seed=s, emitter_samples_per_patch=0).face_radiosity[0, 0], expected) for s in seeds
        ],
    }


@family
def near(folder, seeds):
    out = {}
    for name, (receiver, emitter, abc) in near_small_emitter_cases().items():
        factor = parallel_rectangles_ff(*abc) if name != "touching" else perpendicular_rectangles_ff(*abc)
        path = small_emitter_stage(folder / f"near_{name.replace(' ', '_')}.usda", receiver, emitter)
        errors, hemisphere = [], []
        for s in seeds:
            r = warprad.bake(path, seed=s)
            errors.append(rel(r.face_radiosity[0, 0], 0.5 * factor))
            on = r.patches.face == 0
            hemisphere.append(
                float(
                    (r.patches.area[on] * hemisphere_share(r.form_factors, r.patch_emission)[on, 0]).sum()
                    / (r.patches.area[on] * r.patch_radiosity[on, 0] / 0.5).sum()
                )
            )
        out[f"near field, {name}"] = errors
        out[f"near field, {name}: hemisphere rays' share of D"] = hemisphere
    return out


@family
def sphere(folder, seeds):
    out = {}
    stage, expected = sphere_light_stage(folder / "sphere_half.usda", 64, 32, 16)
    cap, cap_expected = sphere_light_stage(folder / "sphere_cap.usda", 64, 32, 2)
    for key in ("half: max", "half: mean", "cap: rms", "cap: max from 4 rings", "cap: max next to it"):
        out[f"sphere {key}"] = []
    for s in seeds:
        err = warprad.bake(stage, seed=s).face_radiosity[-1024:, 0] / expected - 1
        out["sphere half: max"].append(float(np.abs(err).max()))
        out["sphere half: mean"].append(float(err.mean()))
        r = warprad.bake(cap, seed=s)
        rest = [m for m in r.scene.meshes if m.prim_path == "/World/Rest"][0]
        err = r.face_radiosity[rest.first_face : rest.first_face + rest.face_count, 0] / cap_expected - 1
        ring = np.arange(err.size) // 64
        out["sphere cap: rms"].append(float(np.sqrt(np.mean(err**2))))
        out["sphere cap: max from 4 rings"].append(float(np.abs(err[ring >= 4]).max()))
        out["sphere cap: max next to it"].append(float(np.abs(err[ring == 0]).max()))
    return out


@family
def cornell(folder, seeds):
    from benchmarks.validation import load_reference, relative_errors, rms_and_max

    reference = load_reference(ROOT / "benchmarks" / "data" / "cornell_grid_mitsuba.json")
    out = {"Cornell grid: RMS": [], "Cornell grid: max": []}
    for s in seeds:
        rms, peak = rms_and_max(
            relative_errors(warprad.bake(ROOT / "usd_scenes" / "cornell_grid.usda", seed=s), reference)[1]
        )
        out["Cornell grid: RMS"].append(rms)
        out["Cornell grid: max"].append(peak)
    return out


@family
def lights(folder, seeds):
    from pxr import Gf
    from test_usd_pipeline import (
        add_light,
        floor_under,
        partial_sky_stage,
        sphere_light_floor,
        tessellated_factor,
        tilted_sun_stage,
    )

    out = {}
    rect = floor_under(folder, "RectLight", intensity=2.0, exposure=1.0, color=Gf.Vec3f(1, 0.5, 0.25))
    out["RectLight"] = [
        rel(warprad.bake(rect, seed=s).face_radiosity[0, 0], 0.5 * parallel_rectangles_ff(1, 1, 1) * 4.0) for s in seeds
    ]
    sides = 64
    disk = [(math.cos(a), math.sin(a), 0.0) for a in np.linspace(0, 2 * math.pi, sides, endpoint=False)]
    disk_path = author_stage(
        folder / "disk.usda", [{"name": "Floor", "faces": [disk], "diffuse": (0.5,) * 3}], up_axis="Z"
    )
    add_light(disk_path, "DiskLight", radius=1.0)
    exact = warprad.bake(disk_path, form_factors="analytic").face_radiosity[0, 0]
    out["DiskLight: analytic mode vs circles"] = [rel(exact, 0.5 * coaxial_disks_ff(1, 1, 1))]
    out["DiskLight vs its polygons' analytic factor"] = [
        rel(warprad.bake(disk_path, seed=s).face_radiosity[0, 0], exact) for s in seeds
    ]
    sphere_path = sphere_light_floor(folder)
    ray, vs_sphere = [], []
    for s in seeds:
        r = warprad.bake(sphere_path, rays_per_patch=8192, seed=s)
        ray.append(rel(r.face_radiosity[0, 0], 0.5 * 8.0 * tessellated_factor(r, "/World/SphereLight", 0.02)))
        vs_sphere.append(rel(r.face_radiosity[0, 0], 0.5 * 8.0 * (0.5 / 2) ** 2))
    out["SphereLight vs the icosphere's factor"] = ray
    out["SphereLight vs the sphere's (r/d)^2"] = vs_sphere
    out["icosphere factor vs the sphere's"] = [rel(tessellated_factor(r, "/World/SphereLight", 0.02), (0.5 / 2) ** 2)]
    sky = partial_sky_stage(folder)
    out["DomeLight under a unit square"] = [
        rel(warprad.bake(sky, seed=s).face_radiosity[0, 0], 0.5 * 2.0 * (1 - parallel_rectangles_ff(1, 1, 1)))
        for s in seeds
    ]
    sun = tilted_sun_stage(folder)
    out["DistantLight at 60 degrees"] = [
        rel(warprad.bake(sun, seed=s).face_radiosity[0, 0], 0.5 * 3.0 * 0.5 / math.pi) for s in seeds
    ]
    return out


@family
def bounds(folder, seeds):
    out = {"link threshold, glowing wall: bound / change": [], "link threshold, furnace: bound / change": []}
    wall = glowing_wall_stage(folder / "box.usda", 0.5, n=2)
    furnace = furnace_stage(folder / "furnace.usda", 0.9)
    for s in seeds:
        for key, path in (("glowing wall", wall), ("furnace", furnace)):
            full = warprad.bake(path, rays_per_patch=256, refine_threshold=None, seed=s)
            cut = warprad.bake(path, rays_per_patch=256, refine_threshold=None, link_threshold=1.5 / 256, seed=s)
            change = np.abs(cut.patch_radiosity - full.patch_radiosity).max() / np.abs(full.patch_radiosity).max()
            out[f"link threshold, {key}: bound / change"].append(
                float(cut.summary["link_threshold_error_bound"] / change)
            )
    from benchmarks.links import cluster_tree, clustered_bake

    for order in (0, 1):
        out[f"cluster order {order}: elementwise bound / change"] = []
        out[f"cluster order {order}: global bound / change"] = []
    for s in seeds:
        result = warprad.bake(CORNELL, patch_size_rel=1 / 10, rays_per_patch=128, refine_threshold=None, seed=s)
        tree = cluster_tree(result.patches, result.scene)
        for order in (0, 1):
            change = clustered_bake(result, 1.0, order, tree)[2]
            out[f"cluster order {order}: elementwise bound / change"].append(
                change["elementwise_bound"] / change["max_change"]
            )
            out[f"cluster order {order}: global bound / change"].append(change["global_bound"] / change["max_change"])
    return out


@family
def dense(folder, seeds):
    """tests/test_dense.py: the sun's shadow edge (clustered / per-triangle 10-90 % width) and the contact
    shadow's rings (clustered / per-triangle - 1), at the floor sizes the tests run."""
    import test_dense as t

    out = {}
    for n in (40, 80):
        path, on_edge, lit_side = t.sun_edge_stage(folder / f"edge{n}.usda", n)
        ratios, errors = [], []
        for s in seeds:
            bakes = [
                warprad.bake(path, patch_size=0.1, cluster_cone_deg=None, refine_threshold=None, seed=s),
                warprad.bake(path, patch_size=0.1, seed=s),
            ]
            scene = bakes[1].scene
            exact = t.lit_fractions(scene, n, on_edge, lit_side)
            offset, inner = t.floor_face_offsets(scene, n, on_edge, lit_side)
            near = inner & (np.abs(offset) < 2)
            widths = []
            for result in bakes:
                b = result.face_radiosity[: n * n, 0]
                lit, shade = np.median(b[inner & (offset > 4)]), np.median(b[inner & (offset < -4)])
                step = (b - shade) / (lit - shade)
                widths.append(t.edge_width(offset[inner], step[inner]))
                errors.append(float(np.sqrt(np.mean((step - exact)[near] ** 2))))
            ratios.append(widths[1] / widths[0] - 1)
        out[f"sun edge, {n} x {n} quads: clustered / per-triangle width - 1"] = ratios
        out[f"sun edge, {n} x {n} quads: RMS vs lit fractions (both bakes)"] = errors
    for n in (80, 160):
        path = t.contact_stage(folder / f"contact{n}.usda", n)
        worst = []
        for s in seeds:
            reference = t.ring_means(
                warprad.bake(path, patch_size=0.1, cluster_cone_deg=None, refine_threshold=None, seed=s), n
            )
            refined = t.ring_means(warprad.bake(path, patch_size=0.1, seed=s), n)
            worst.append(float(np.abs(refined / reference - 1).max()))
        out[f"contact shadow, {n} x {n} quads: worst ring vs per triangle"] = worst
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--only", nargs="*", choices=sorted(FAMILIES), default=None)
    parser.add_argument("--json", type=Path, default=None, help="merge the figures into this JSON file")
    args = parser.parse_args(argv)
    seeds = list(range(args.seeds))
    results = json.loads(args.json.read_text()) if args.json and args.json.exists() else {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.only or FAMILIES:
            start = time.perf_counter()
            folder = Path(tmp) / name
            folder.mkdir()
            figures = FAMILIES[name](folder, seeds)
            results.update(figures)
            for key, values in figures.items():
                v = np.asarray(values, dtype=float)
                shown = np.array2string(v, precision=5, max_line_width=200)
                print(f"{key:58s} max|.| {np.abs(v).max():.3e}  values {shown}", flush=True)
            print(f"-- {name}: {time.perf_counter() - start:.0f} s", flush=True)
            if args.json:
                args.json.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
