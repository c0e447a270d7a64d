"""Peer view-factor libraries on warprad's form-factor cases, for ``python -m benchmarks``.

Peers: pyviewfactor (exact SA-30 contour integration of polygon pairs, Numba)
and raystrack (quasi Monte Carlo cosine ray tracing, Numba), both optional.
Times are wall-clock seconds on this machine, measured after a warm-up on a
tiny case, so Numba compilation is excluded and reported as ``warmup_s``.
Errors are relative to Howell's analytic factors, |F / reference - 1|; the
128-gon "disks" are compared with the true disks, which their area (0.04 %
below) shifts by about 1.8e-4. Matrices here are row = sender: F[i, j] is the
fraction of the power leaving i that reaches j. Both peers run Numba threads on
all cores; raystrack launches thousands of small parallel regions, so other
work on the machine slows it several-fold: each row records the load average.
"""

import importlib
import importlib.metadata
import math
import os
import time

import numpy as np

from benchmarks.analytic import coaxial_disks_ff, parallel_rectangles_ff, perpendicular_rectangles_ff
from warprad.authoring import author_stage, box_faces

OPPOSITE, ADJACENT = parallel_rectangles_ff(1, 1, 1), perpendicular_rectangles_ff(1, 1, 1)
SQUARE = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
RING = np.linspace(0, 2 * math.pi, 128, endpoint=False)  # the inscribed 128-gon of the disks case


def available() -> dict:
    """Peer name -> installed version, or None where it does not import."""
    out = {}
    for name in ("pyviewfactor", "raystrack"):
        try:
            importlib.import_module(name)
            out[name] = importlib.metadata.version(name)
        except ImportError:
            out[name] = None
    return out


def pair_cases() -> dict:
    """name -> (receiver, emitter, reference): the pair cases that benchmarks.run.build_cases, the peers and the tests
    share."""

    def disk(z):
        return [(math.cos(a), math.sin(a), z) for a in RING]

    return {
        "parallel squares": (SQUARE, [(0, 0, 1), (0, 1, 1), (1, 1, 1), (1, 0, 1)], OPPOSITE),
        "perpendicular squares": (SQUARE, [(0, 0, 0), (0, 1, 0), (0, 1, 1), (0, 0, 1)], ADJACENT),
        "coaxial disks": (disk(0.0), disk(1.0)[::-1], coaxial_disks_ff(1, 1, 1)),
    }


def emitter_receiver_stage(path, receiver, emitter):
    """Receiver (rho = 0.5) and emitter (E = 1, rho = 0) polygons as a stage: B_receiver = 0.5 F."""
    return author_stage(
        path,
        [
            {"name": "Receiver", "faces": [receiver], "diffuse": (0.5,) * 3},
            {"name": "Emitter", "faces": [emitter], "diffuse": (0, 0, 0), "emissive": (1, 1, 1)},
        ],
    )


def cube_quads(n: int) -> list:
    """The unit cube's walls, n x n quads each (6 n^2, wall k = quads k n^2 ...), counter-clockwise seen from inside."""
    return [[tuple(float(c) for c in p) for p in q] for wall in box_faces(1.0, inward=True, n=n) for q in wall]


def cube_face_level(F, areas, n, quad_of=None) -> dict:
    """Aggregate a patch matrix on cube_quads(n) to the 6 walls: F_AB = sum_{i in A} A_i sum_{j in B} F_ij / A_A.

    quad_of maps each row to its cube_quads index (warprad's patches.face); by default row i is quad i.
    """
    import scipy.sparse

    areas = np.asarray(areas, float)
    quad = np.arange(len(areas)) if quad_of is None else np.asarray(quad_of)
    wall = quad // (n * n)
    S = scipy.sparse.csr_matrix((np.ones(len(wall)), (np.arange(len(wall)), wall)), shape=(len(wall), 6))
    F = scipy.sparse.csr_matrix(F)
    walls = np.asarray((S.T @ scipy.sparse.diags(areas) @ F @ S).todense()) / np.bincount(wall, areas, 6)[:, None]
    a, b = np.meshgrid(range(6), range(6), indexing="ij")
    opposite, adjacent = (a != b) & (a // 2 == b // 2), a // 2 != b // 2  # box_faces pairs walls 0-1, 2-3, 4-5
    out = {
        "opposite_max_abs_error": float(np.abs(walls[opposite] - OPPOSITE).max()),
        "adjacent_max_abs_error": float(np.abs(walls[adjacent] - ADJACENT).max()),
        "self_max": float(np.abs(np.diag(walls)).max()),
        "row_sum_max_dev": float(np.abs(np.asarray(F.sum(axis=1)).ravel() - 1).max()),
        "walls": walls,
    }
    out["max_abs_error"] = max(out["opposite_max_abs_error"], out["adjacent_max_abs_error"])
    out["max_rel_error"] = max(out["opposite_max_abs_error"] / OPPOSITE, out["adjacent_max_abs_error"] / ADJACENT)
    return out


def _pv_mesh(polys):
    import pyvista as pv

    sizes = [len(p) for p in polys]
    starts = np.cumsum([0, *sizes[:-1]])
    faces = np.concatenate([[k, *range(s, s + k)] for k, s in zip(sizes, starts)])
    return pv.PolyData(np.concatenate([np.asarray(p, float) for p in polys]), faces=faces)


def pvf_pair(receiver, emitter):
    """F(emitter -> receiver); the windings must face each other or pyviewfactor returns 0."""
    import pyviewfactor as pvf

    return pvf.compute_viewfactor(_pv_mesh([receiver]), _pv_mesh([emitter]))


def pvf_matrix(polys):
    import pyviewfactor as pvf

    return pvf.compute_viewfactor_matrix(_pv_mesh(polys)).T  # pyviewfactor stores F[i, j] = F(j -> i)


def rs_matrix(polys, rays_per_cell, replicates=2, senders=None, seed=1):
    """Rows of raystrack's matrix (front sides) and the rays cast: per sender and replicate,
    rays_per_cell x its emission cells (max(4, ceil(sqrt(16 area)))^2 at the default density 16)."""
    import raystrack as rs

    ids = [f"p{i}" for i in range(len(polys))]
    fan = [
        np.array([[0, i, i + 1] for i in range(1, len(p) - 1)], np.int32) for p in polys
    ]  # raystrack: winding = front
    scene = rs.Scene.from_meshes({s: rs.Mesh(np.asarray(p, np.float32), f) for s, p, f in zip(ids, polys, fan)})
    # tolerance 0 and a fixed replicate count: a fixed ray budget, rather than early stopping, sets the cost
    options = rs.SolveOptions(
        rs.Sampling(rays_per_cell=rays_per_cell, seed=seed),
        rs.Accuracy(max_replicates=replicates, min_replicates=replicates, tolerance=0.0),
    )
    senders = ids if senders is None else [ids[i] for i in senders]
    with rs.Solver(scene, device="cpu", auto_tune=False) as solver:
        result = solver.solve(rs.Query.matrix(senders, receiver_sides=("front",)), options)
    column = {c: k for k, c in enumerate(result.channels)}
    return result.dense()[:, [column[rs.Channel("surface", s, "front")] for s in ids]], result.cumulative_rays


def _timed(call, *args, repeats=1, **kwargs):
    """The last result, with the median wall time, CPU / wall time (about the cores busy) and the machine's load."""
    walls, cpus, load = [], [], os.getloadavg()[0]  # the 1-minute load before: other work on the machine skews times
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        out = call(*args, **kwargs)
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return out, {"time_s": float(np.median(walls)), "cores": sum(cpus) / sum(walls), "load": load}


def _warmup(tool):
    """Import and compile on small cases; raystrack's kernels without and with its BVH (used from 512 triangles)."""
    r, e, _ = pair_cases()["parallel squares"]
    start = time.perf_counter()
    if tool == "pyviewfactor":
        pvf_pair(r, e), pvf_matrix(cube_quads(1))
    else:
        rs_matrix([r, e], 4, 2), rs_matrix(cube_quads(7), 1, 1)
    return time.perf_counter() - start


def _cube_row(F, n, **row):
    level = cube_face_level(F, np.full(6 * n * n, 1.0 / (n * n)), n)
    return {
        "case": f"cube {6 * n * n} patches",
        "error": level["max_rel_error"],
        "abs_error": level["max_abs_error"],
        "row_sum_max_dev": level["row_sum_max_dev"],
        "note": "error: the worst wall-level factor; one run",
        **row,
    }


def _pvf_rows(sizes):
    rows = []
    for case, (r, e, ref) in pair_cases().items():
        f, stats = _timed(pvf_pair, r, e, repeats=5)
        rows.append(
            {"case": case, "setting": "compute_viewfactor", "error": abs(f / ref - 1), "note": "median of 5", **stats}
        )
    for n in sizes:
        F, stats = _timed(pvf_matrix, cube_quads(n))
        rows.append(_cube_row(F, n, setting="compute_viewfactor_matrix", **stats))
    return rows


def _rs_rows(cube_settings):
    rows = []
    for case, (r, e, ref) in pair_cases().items():
        for rpc in (16, 64, 256, 1024, 4096):
            runs = [_timed(rs_matrix, [r, e], rpc, senders=[1], seed=s) for s in (1, 2, 3)]  # the emitter's row
            error = np.sqrt(np.mean([(F[0, 0] / ref - 1) ** 2 for (F, _), _ in runs]))
            rows.append(
                {
                    "case": case,
                    "setting": f"rays_per_cell={rpc}, 2 replicates",
                    "rays": runs[0][0][1],
                    "error": float(error),
                    "note": "median time, RMS error over 3 seeds",
                    **runs[0][1],
                    "time_s": float(np.median([stats["time_s"] for _, stats in runs])),
                }
            )
    for n, rpc in cube_settings:
        (F, rays), stats = _timed(rs_matrix, cube_quads(n), rpc)
        rows.append(_cube_row(F, n, setting=f"rays_per_cell={rpc}, 2 replicates", rays=rays, **stats))
    return rows


def run_peers(quick: bool = False) -> list:
    """Rows {tool, case, setting, time_s, error, ...} for each installed peer; also warmup_s, cores, load, rays, note.

    quick: an 8 x 8 per wall cube only (about 15 s on an idle 2-core machine); else also 16 x 16 (about 4 minutes).
    """
    sizes = [8] if quick else [8, 16]
    # raystrack's cube time is per-sender scheduling overhead, nearly flat in rays: few points, far apart
    cube = [(8, 16), (8, 256)] + ([] if quick else [(8, 4), (8, 64), (8, 1024), (16, 16), (16, 256)])
    rows = []
    for tool, make in (("pyviewfactor", lambda: _pvf_rows(sizes)), ("raystrack", lambda: _rs_rows(sorted(cube)))):
        if available()[tool]:
            warmup = _warmup(tool)
            rows += [{"tool": tool, "warmup_s": warmup, **row} for row in make()]
    return rows


def warprad_rows(folder, quick: bool = False) -> list:
    """warprad on the same cases, rows as run_peers': Monte Carlo at defaults and analytic view factors.

    The cube is one mesh of cube_quads(n), each quad two patches (patch size just
    above the quad's diagonal); the error is at wall level from the face matrix.
    Times are bake seconds without kernel compile, medians of 3 runs.
    """
    import warprad
    from benchmarks.run import bake_seconds

    rows = []
    settings = {"rays, default": {}, "analytic": {"form_factors": "analytic", "rays_per_patch": 64}}
    for case, (receiver, emitter, ref) in pair_cases().items():
        path = emitter_receiver_stage(folder / f"peer_{case.replace(' ', '_')}.usda", receiver, emitter)
        for name, setting in settings.items():
            runs = [warprad.bake(path, seed=s, refine_threshold=None, **setting) for s in range(3)]
            error = np.sqrt(np.mean([(r.face_form_factors()[1, 0] / ref - 1) ** 2 for r in runs]))
            rows.append(
                {
                    "tool": "warprad",
                    "case": case,
                    "setting": name,
                    "time_s": float(np.median([bake_seconds(r) for r in runs])),
                    "error": float(error),
                    "note": "RMS error over 3 seeds",
                }
            )
    for n in [8] if quick else [8, 16]:
        path = author_stage(
            folder / f"peer_cube_{n}.usda", [{"name": "Cube", "faces": cube_quads(n), "diffuse": (0.5,) * 3}]
        )
        for name, setting in settings.items():
            runs = [
                warprad.bake(
                    path,
                    refine_threshold=None,
                    patch_size=1.01 * math.sqrt(2) / n,
                    trace_without_light=True,  # an unlit cube: its view factors are the product
                    **setting,
                )
                for _ in range(3)
            ]
            rows.append(
                _cube_row(
                    runs[-1].face_form_factors(),
                    n,
                    tool="warprad",
                    setting=name,
                    rays=runs[-1].form_factors.rays_cast,
                    time_s=float(np.median([bake_seconds(r) for r in runs])),
                )
                | {"note": "median time of 3 runs"}
            )
    return rows


def cube_head_to_head(folder, n: int = 16, rounds: int = 3) -> dict:
    """warprad's analytic matrix against pyviewfactor's on the 6 x n x n cube, timed in turn round by round.

    Each round times one warprad bake (bake seconds, kernels compiled) and then one
    pyviewfactor matrix, so a slow spell of the machine touches both; the ratio
    reported is the median of the rounds' ratios. None when pyviewfactor is missing.
    """
    if not available()["pyviewfactor"]:
        return None
    import warprad
    from benchmarks.run import bake_seconds

    path = author_stage(
        folder / f"head_to_head_{n}.usda", [{"name": "Cube", "faces": cube_quads(n), "diffuse": (0.5,) * 3}]
    )
    settings = {
        "refine_threshold": None,
        "patch_size": 1.01 * math.sqrt(2) / n,
        "form_factors": "analytic",
        "rays_per_patch": 64,
        "trace_without_light": True,  # nothing emits in the cube: the view factors are the product
    }
    warprad.bake(path, **settings)  # compile and warm up both
    _warmup("pyviewfactor")
    ours, theirs = [], []
    for _ in range(rounds):
        ours.append(bake_seconds(warprad.bake(path, **settings)))
        theirs.append(_timed(pvf_matrix, cube_quads(n))[1]["time_s"])
    ratios = np.array(theirs) / np.array(ours)
    return {
        "patches": 6 * n * n,
        "rounds": rounds,
        "warprad_s": ours,
        "pyviewfactor_s": theirs,
        "ratio_median": float(np.median(ratios)),
        "ratio_min": float(ratios.min()),
        "ratio_max": float(ratios.max()),
    }
