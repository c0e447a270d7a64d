"""Per-face outgoing radiance of usd_scenes/cornell_grid.usda by Mitsuba 3 path tracing.

Usage (Mitsuba is an optional benchmark dependency, not one of warprad's):

    pip install mitsuba                  # 3.x (made with 3.9.1, drjit 1.5.0)
    apt-get install -y libllvm19         # for the llvm_ad_rgb variant; Debian 12's libLLVM 14/15
                                         # crash compiling the path tracer's kernel
    python tools/mitsuba_reference.py [usd_scenes/cornell_grid.usda] [benchmarks/data/cornell_grid_mitsuba.json]
        [--variant llvm_ad_rgb|cuda_ad_rgb] [--target 0.001] [--seeds 8] [--budget-s 2400]

At the defaults it takes 200-310 s on one core of the 2-core CPU, depending on
the load beside it (213 M samples, deterministic for the seeds; relative
standard error rms 0.09 %, max 0.12 % over faces and channels).

Writes the JSON that tests/test_cornell_reference.py compares warprad with, so
the tests never need Mitsuba.

Geometry and materials are read from the USD stage with pxr (so the reference
cannot drift from the scene warprad bakes): every face of every Mesh becomes its
own Mitsuba mesh, fan-triangulated as Hydra (and warprad) do, with a one-sided
``diffuse`` BSDF of the face's bound UsdPreviewSurface ``diffuseColor``; faces
with an ``emissiveColor`` also get an ``area`` emitter of that radiance. There is
no environment (black background): light leaving through the open front is lost.
The scene is loaded with ``optimize=False`` so every face stays its own shape.

Measurement. A face's value is its area-mean outgoing radiance. Each sample is
the ray an orthographic sensor looking at the face along its inward normal would
trace, with the film exactly the face: a point uniform over the face's area
(triangle chosen by area), the ray starting ``EPS`` in front of it along the
triangle's normal and pointing back along -normal, radiance from the ``path``
integrator (``max_depth`` -1: unbounded, Russian roulette from depth 5; next
event estimation with MIS). Since the surfaces are Lambertian the direction does
not matter. This is a pixel-free film: no pixel straddles the face's edges and
no mask AOV is needed, for any face shape.

Noise. A pilot (``--pilot`` samples per face in ``--pilot-passes`` independent
passes) measures each face's per-sample relative standard deviation (its worst
channel); each face then gets the samples that bring its standard error to
``--target`` (relative, per channel), spread over ``--seeds`` independent seeds
(each a full pass over all faces with its own sampler seeds and face points);
faces still above 1.2 x target get top-up passes. The pilot is not part of the
final means. The standard error per face and channel is the pooled one,
sqrt(sample variance / n); the spread of the per-seed means gives a second
estimate, recorded as a check. ``convergence`` in the JSON gives the error
statistics (relative standard error over faces and channels: rms, median, max)
and the wall-clock time after 1, 2, 4, ... pilot passes (the same samples for
every face) and after each seed (samples allocated by the pilot); the error
falls as 1 / sqrt(samples), so the time to reach an error e is about
t(e0) x (e0 / e)^2 from any row.

Runs on one thread (``dr.set_thread_count(1)``) with the llvm variant.
"""

import argparse
import datetime
import hashlib
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np
from pxr import Usd, UsdGeom, UsdShade

ROOT = Path(__file__).resolve().parent.parent
EPS = 0.05  # how far in front of the face each ray starts, stage units (mm here; the box is 556 mm wide)
LANES = 1 << 20  # rays per kernel launch
MAX_REL_SE = 0.003  # the promise: every face and channel below 0.3 %
PILOT_SEED = 100  # pilot passes use seeds 100, 101, ...; the main passes 1, 2, ...


# ----------------------------------------------------------------------------- USD


def read_faces(usd_path):
    """[(prim_path, [face, ...])] in stage order; a face is a dict of world points, fan triangles, rho, emission."""
    stage = Usd.Stage.Open(str(usd_path))
    cache = UsdGeom.XformCache(Usd.TimeCode.Default())
    meshes = []
    for prim in Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies()):
        if not prim.IsA(UsdGeom.Mesh):
            continue
        mesh = UsdGeom.Mesh(prim)
        imageable = UsdGeom.Imageable(prim)
        if imageable.ComputeVisibility() == UsdGeom.Tokens.invisible or imageable.ComputePurpose() not in (
            UsdGeom.Tokens.default_,
            UsdGeom.Tokens.render,
        ):
            continue
        binding = UsdShade.MaterialBindingAPI(prim)
        assert not binding.GetMaterialBindSubsets(), f"{prim.GetPath()}: GeomSubset bindings are not handled here"
        assert not mesh.GetDoubleSidedAttr().Get(), f"{prim.GetPath()}: doubleSided meshes are not handled here"
        rho, emission = _material(binding.ComputeBoundMaterial()[0])
        world = np.array(cache.GetLocalToWorldTransform(prim), dtype=np.float64)
        points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64) @ world[:3, :3] + world[3, :3]
        flip = (mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded) != (np.linalg.det(world[:3, :3]) < 0)
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(), dtype=np.int64)
        indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int64)
        faces, start = [], 0
        for count in counts:
            corner = points[indices[start : start + count]]
            start += count
            tris = np.array([[0, k + 2, k + 1] if flip else [0, k + 1, k + 2] for k in range(count - 2)])
            faces.append({"points": corner, "tris": tris, "rho": rho, "emission": emission})
        meshes.append((str(prim.GetPath()), faces))
    return meshes


def _material(material):
    rho, emission = (0.18, 0.18, 0.18), (0.0, 0.0, 0.0)  # UsdPreviewSurface defaults, as warprad
    if material:
        shader = material.ComputeSurfaceSource()[0]
        for name in ("diffuseColor", "emissiveColor"):
            value = shader.GetInput(name).Get() if shader and shader.GetInput(name) else None
            if value is not None:
                if name == "diffuseColor":
                    rho = tuple(float(c) for c in value)
                else:
                    emission = tuple(float(c) for c in value)
    return rho, emission


def face_triangles(face):
    """(corners (T, 3, 3), unit normals (T, 3), areas (T,)) of a face's triangles."""
    tri = face["points"][face["tris"]]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(cross, axis=1)
    return tri, cross / length[:, None], 0.5 * length


# ----------------------------------------------------------------------------- Mitsuba


def build_scene(mi, dr, meshes):
    bsdfs = {}
    shapes = {}
    for prim_path, faces in meshes:
        for i, face in enumerate(faces):
            rho = face["rho"]
            if rho not in bsdfs:
                bsdfs[rho] = mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb", "value": list(rho)}})
            props = mi.Properties()
            props["bsdf"] = bsdfs[rho]
            if any(c > 0 for c in face["emission"]):
                props["emitter"] = mi.load_dict(
                    {"type": "area", "radiance": {"type": "rgb", "value": list(face["emission"])}}
                )
            name = f"{prim_path.strip('/').replace('/', '_')}_{i}"
            mesh = mi.Mesh(
                name,
                len(face["points"]),
                len(face["tris"]),
                props=props,
                has_vertex_normals=False,
                has_vertex_texcoords=False,
            )
            params = mi.traverse(mesh)
            params["vertex_positions"] = mi.Float(face["points"].astype(np.float32).ravel())
            params["faces"] = mi.UInt32(face["tris"].astype(np.uint32).ravel())
            params.update()
            shapes[name] = mesh
    return mi.load_dict({"type": "scene", **shapes}, optimize=False)


class FaceSampler:
    """Uniform points over each face's area, the rays that look at them, and the radiance along them."""

    def __init__(self, mi, dr, scene, faces, max_depth, rr_depth):
        self.mi, self.dr, self.scene = mi, dr, scene
        self.integrator = mi.load_dict({"type": "path", "max_depth": max_depth, "rr_depth": rr_depth})
        self.sampler = mi.load_dict({"type": "independent"})
        self.tris = [face_triangles(f) for f in faces]

    def rays(self, counts, rng):
        """Origins, directions and face index for ``counts[f]`` samples of face f."""
        origins, directions, index = [], [], []
        for f, n in enumerate(counts):
            if n == 0:
                continue
            tri, nrm, area = self.tris[f]
            t = rng.choice(len(area), size=n, p=area / area.sum())
            r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
            p = (1 - r1)[:, None] * tri[t, 0] + (r1 * (1 - r2))[:, None] * tri[t, 1] + (r1 * r2)[:, None] * tri[t, 2]
            origins.append(p + EPS * nrm[t])
            directions.append(-nrm[t])
            index.append(np.full(n, f))
        return np.concatenate(origins), np.concatenate(directions), np.concatenate(index)

    def radiance(self, origins, directions, seed, check_hits=False):
        mi, dr = self.mi, self.dr
        n = len(origins)
        ray = mi.Ray3f(mi.Point3f(*(origins.T.astype(np.float32))), mi.Vector3f(*(directions.T.astype(np.float32))))
        misses = 0
        if check_hits:  # the first hit must be the face itself, EPS away
            pi = self.scene.ray_intersect_preliminary(ray)
            t = np.asarray(pi.t)
            misses = int(np.count_nonzero(np.abs(t - EPS) > 0.01 * EPS + 1e-3))
        self.sampler.seed(seed, n)
        spec, valid, _ = self.integrator.sample(self.scene, self.sampler, mi.RayDifferential3f(ray))
        colour = mi.Color3f(spec)
        dr.eval(colour)
        out = np.stack([np.asarray(colour.x), np.asarray(colour.y), np.asarray(colour.z)], axis=1).astype(np.float64)
        assert np.all(np.isfinite(out)), "non-finite radiance"
        return out, misses


class Tally:
    """Per-face sums, sums of squares and counts, float64."""

    def __init__(self, faces):
        self.n = np.zeros(faces)
        self.s = np.zeros((faces, 3))
        self.s2 = np.zeros((faces, 3))

    def add(self, index, values):
        self.n += np.bincount(index, minlength=len(self.n))
        for c in range(3):
            self.s[:, c] += np.bincount(index, weights=values[:, c], minlength=len(self.n))
            self.s2[:, c] += np.bincount(index, weights=values[:, c] ** 2, minlength=len(self.n))

    def merge(self, other):
        self.n += other.n
        self.s += other.s
        self.s2 += other.s2

    def mean(self):
        return self.s / np.maximum(self.n, 1)[:, None]

    def stderr(self):
        n = np.maximum(self.n, 2)[:, None]
        var = np.maximum(self.s2 / n - (self.s / n) ** 2, 0.0) * n / (n - 1)
        return np.sqrt(var / n)

    def rel_stderr(self):
        return self.stderr() / np.maximum(np.abs(self.mean()), 1e-300)


def run_pass(fs, counts, seed, rng_seed, check_hits=False):
    """One independent pass: ``counts[f]`` samples of every face; sampler seeds seed * 1000 + launch."""
    tally = Tally(len(counts))
    origins, directions, index = fs.rays(counts, np.random.default_rng(rng_seed))
    misses = 0
    for k, start in enumerate(range(0, len(origins), LANES)):
        sl = slice(start, start + LANES)
        values, m = fs.radiance(origins[sl], directions[sl], seed * 1000 + k, check_hits)
        misses += m
        tally.add(index[sl], values)
    return tally, misses


def stats(rel):
    return {"rms": float(np.sqrt(np.mean(rel**2))), "median": float(np.median(rel)), "max": float(rel.max())}


def to_json(out):
    """Indented JSON with one line per convergence row, per face in 'faces' and per mesh in 'samples'."""

    def lines(items, indent):
        return ",\n".join(f"{indent}{item}" for item in items)

    faces = [f"  {json.dumps(k)}: [\n{lines(map(json.dumps, v), '   ')}\n  ]" for k, v in out["faces"].items()]
    parts = [
        ' "metadata": ' + json.dumps(out["metadata"], indent=1).replace("\n", "\n "),
        ' "convergence": [\n' + lines(map(json.dumps, out["convergence"]), "  ") + "\n ]",
        ' "samples": {\n'
        + lines((f"{json.dumps(k)}: {json.dumps(v)}" for k, v in out["samples"].items()), "  ")
        + "\n }",
        ' "faces": {\n' + ",\n".join(faces) + "\n }",
    ]
    return "{\n" + ",\n".join(parts) + "\n}\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("usd", nargs="?", default=ROOT / "usd_scenes" / "cornell_grid.usda", type=Path)
    parser.add_argument("out", nargs="?", default=ROOT / "benchmarks" / "data" / "cornell_grid_mitsuba.json", type=Path)
    parser.add_argument(
        "--variant",
        default="llvm_ad_rgb",
        choices=("llvm_ad_rgb", "cuda_ad_rgb"),
        help="a vectorised RGB variant (the rays are traced as wavefronts; scalar_rgb would need a Python loop)",
    )
    parser.add_argument(
        "--target", type=float, default=0.001, help="relative standard error aimed at per face and channel"
    )
    parser.add_argument("--seeds", type=int, default=8, help="independent passes the main samples are split into")
    parser.add_argument("--pilot", type=int, default=16384, help="samples per face in the pilot")
    parser.add_argument("--pilot-passes", type=int, default=16, help="independent passes the pilot is split into")
    parser.add_argument("--max-depth", type=int, default=-1)
    parser.add_argument("--rr-depth", type=int, default=5)
    parser.add_argument("--budget-s", type=float, default=2400.0, help="stop topping up after this wall-clock time")
    args = parser.parse_args(argv)
    target = min(args.target, 0.8 * MAX_REL_SE)

    import drjit as dr
    import mitsuba as mi

    mi.set_variant(args.variant)
    dr.set_thread_count(1)
    t0 = time.perf_counter()
    meshes = read_faces(args.usd)
    faces = [f for _, fl in meshes for f in fl]
    scene = build_scene(mi, dr, meshes)
    fs = FaceSampler(mi, dr, scene, faces, args.max_depth, args.rr_depth)
    F = len(faces)
    print(
        f"{F} faces in {len(meshes)} meshes, Mitsuba {mi.__version__} {args.variant}, scene built in "
        f"{time.perf_counter() - t0:.1f} s"
    )

    convergence = []
    pilot, misses = Tally(F), 0
    for j in range(args.pilot_passes):  # error vs samples at uniform counts: 1, 2, 4, ... pilot passes
        tally, m = run_pass(
            fs,
            np.full(F, args.pilot // args.pilot_passes),
            seed=PILOT_SEED + j,
            rng_seed=PILOT_SEED + j,
            check_hits=True,
        )
        pilot.merge(tally)
        misses += m
        if (j + 1) & j == 0 or j + 1 == args.pilot_passes:
            n = int(pilot.n[0])
            convergence.append(
                {
                    "pass": f"pilot seeds {PILOT_SEED}..{PILOT_SEED + j} (not in the result)",
                    "samples_per_face": [n, n],
                    "total_samples": int(pilot.n.sum()),
                    "wall_clock_s": round(time.perf_counter() - t0, 2),
                    "rel_stderr": stats(pilot.rel_stderr()),
                }
            )
    rel = pilot.rel_stderr()
    assert misses <= 1e-4 * pilot.n.sum(), f"{misses} of {int(pilot.n.sum())} pilot rays first hit another face"
    t_pilot = time.perf_counter() - t0
    print(
        f"pilot: {int(pilot.n[0])} samples per face, {misses} rays first hit another face, rel. stderr {stats(rel)}, "
        f"{t_pilot:.1f} s"
    )

    # samples for the target, per face, from the worst channel's per-sample relative std
    sigma = rel.max(axis=1) * np.sqrt(pilot.n)
    per_seed = np.ceil((sigma / target) ** 2 / args.seeds / 256).astype(np.int64) * 256
    print(
        f"main: {args.seeds} seeds x {int(per_seed.sum())} samples ({per_seed.min()}..{per_seed.max()} per face and "
        "seed)"
    )
    total = Tally(F)
    seed_means = []
    seeds = []
    for k in range(1, args.seeds + 1):
        tally, _ = run_pass(fs, per_seed, seed=k, rng_seed=k)
        total.merge(tally)
        seed_means.append(tally.mean())
        seeds.append(k)
        rel = total.rel_stderr()
        t = time.perf_counter() - t0
        convergence.append(
            {
                "pass": f"after seed {k}",
                "samples_per_face": [int(total.n.min()), int(total.n.max())],
                "total_samples": int(total.n.sum()),
                "wall_clock_s": round(t, 2),
                "wall_clock_without_pilot_s": round(t - t_pilot, 2),
                "rel_stderr": stats(rel),
            }
        )
        print(f"seed {k}: rel. stderr rms {stats(rel)['rms']:.5f} max {rel.max():.5f}, {t:.1f} s", flush=True)
    seed_spread = np.std(seed_means, axis=0, ddof=1) / math.sqrt(len(seed_means))

    k = args.seeds
    while total.rel_stderr().max() > 1.2 * target and time.perf_counter() - t0 < args.budget_s:
        k += 1  # top up the faces above the target
        rel = total.rel_stderr().max(axis=1)
        need = np.where(rel > target, np.ceil(total.n * ((rel / target) ** 2 - 1) / 256) * 256, 0)
        tally, _ = run_pass(fs, need.astype(np.int64), seed=k, rng_seed=k)
        total.merge(tally)
        seeds.append(k)
        t = time.perf_counter() - t0
        rel = total.rel_stderr()
        convergence.append(
            {
                "pass": f"top-up seed {k} ({int(np.count_nonzero(need))} faces)",
                "samples_per_face": [int(total.n.min()), int(total.n.max())],
                "total_samples": int(total.n.sum()),
                "wall_clock_s": round(t, 2),
                "rel_stderr": stats(rel),
            }
        )
        print(
            f"top-up seed {k}: {int(np.count_nonzero(need))} faces, rel. stderr max {rel.max():.5f}, {t:.1f} s",
            flush=True,
        )

    wall = time.perf_counter() - t0
    mean, se, rel = total.mean(), total.stderr(), total.rel_stderr()
    ratio = seed_spread / np.maximum(se * np.sqrt(total.n / (per_seed * args.seeds))[:, None], 1e-300)
    print(
        f"final: rel. stderr rms {stats(rel)['rms']:.5f} max {rel.max():.5f} (face {int(np.argmax(rel.max(axis=1)))}); "
        f"seed-spread / pooled stderr median {np.median(ratio):.3f}; {int(total.n.sum())} samples; {wall:.1f} s"
    )
    assert rel.max() <= MAX_REL_SE, f"standard error {rel.max():.4f} above {MAX_REL_SE} (raise --budget-s)"

    out = {
        "metadata": {
            "what": "per-face area-mean outgoing radiance (RGB, units of emissiveColor) of the USD stage below, "
            "by Mitsuba 3 path tracing; 'faces' maps each Mesh prim path to one "
            "[[R, G, B] mean, [R, G, B] standard error] per USD face, in face order",
            "usd": str(Path(args.usd).resolve().relative_to(ROOT))
            if Path(args.usd).resolve().is_relative_to(ROOT)
            else str(args.usd),
            "usd_sha256": hashlib.sha256(Path(args.usd).read_bytes()).hexdigest(),
            "script": "tools/mitsuba_reference.py",
            "command": " ".join(["python tools/mitsuba_reference.py", *(argv if argv is not None else sys.argv[1:])]),
            "mitsuba_version": mi.__version__,
            "drjit_version": dr.__version__,
            "variant": args.variant,
            "llvm_version": ".".join(map(str, dr.detail.llvm_version())) if args.variant.startswith("llvm") else None,
            "threads": 1,
            "integrator": {"type": "path", "max_depth": args.max_depth, "rr_depth": args.rr_depth},
            "measurement": f"uniform area samples per face, ray from {EPS} stage units in front along -normal "
            "(an orthographic sensor whose film is exactly the face)",
            "samples_per_face": {"min": int(total.n.min()), "max": int(total.n.max()), "total": int(total.n.sum())},
            "seeds": seeds,
            "seed_note": "pass k uses sampler seeds k * 1000 + launch and numpy default_rng(k) for the face points; "
            f"the pilot (seeds {PILOT_SEED}.., not in the result) sets the samples per face",
            "target_rel_stderr": target,
            "rel_stderr": stats(rel),
            "seed_spread_over_pooled_stderr_median": float(np.median(ratio)),
            "wall_clock_s": round(wall, 1),
            "machine": "2-core CPU (one thread used)",
            "cpu": platform.processor() or platform.machine(),
            "date": datetime.date.today().isoformat(),
        },
        "convergence": convergence,
        "samples": {},
        "faces": {},
    }
    f = 0
    for prim_path, fl in meshes:
        out["faces"][prim_path] = [
            [[float(f"{v:.6g}") for v in mean[f + i]], [float(f"{v:.3g}") for v in se[f + i]]] for i in range(len(fl))
        ]
        out["samples"][prim_path] = [int(total.n[f + i]) for i in range(len(fl))]
        f += len(fl)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(to_json(out))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
