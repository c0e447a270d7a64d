"""Mutation testing: small, deliberate errors in the estimators, the solver and the input checks, each of which
the test suite has to catch.

    python tools/mutate.py [--list] [--only NAME ...] [--jobs N] [--timeout S] [--keep] [--markdown OUT.md]

Each mutation replaces one exact snippet of one file. It is applied to a fresh copy of the working tree in its own
temporary folder (the tree itself is never touched, so runs in parallel are safe), then
``python -m pytest -x -q <tests>`` runs there; the copy is deleted afterwards (``--keep`` keeps it). A mutation is
KILLED when a test fails, SURVIVED when every test passes, UNTESTED when pytest ran no test (all skipped or
deselected: the mutation proves nothing), STALE when its snippet is no longer in its file exactly
once (the code moved or changed: retarget the snippet), ERROR when pytest could not run the tests (exit status
other than 0 and 1), TIMEOUT past ``--timeout``. The exit status is 1 if any mutation survived, went untested or
went stale. The copy sits beside a link to the tree's ``../shared`` (where there is one), so tests that read the
shared data and assets run in the copy as they do in the tree.

Warp's kernel cache (WARP_CACHE_PATH) is shared by the copies: a mutated kernel module compiles once under its own
hash, and the others are reused.
"""

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
IGNORED = shutil.ignore_patterns(
    ".git", "__pycache__", ".venv", ".pytest_cache", ".hypothesis", "bench_out", "*.radiosity.*"
)

ESTIMATES = [
    "tests/test_accuracy.py",
    "tests/test_formfactors.py",
    "tests/test_cornell_reference.py",
    "tests/test_stability.py",
    "tests/test_usd_pipeline.py",
]
BAD_INPUT = ["tests/test_cli.py", "-k", "bad_input"]


@dataclass(frozen=True)
class Mutation:
    name: str
    path: str  # relative to the repository root
    original: str  # must occur exactly once in the file
    mutated: str
    tests: tuple  # pytest arguments: files, node ids, -k expressions
    why: str = ""


MUTATIONS = [
    Mutation(
        "cosine-bias-0.995",
        "warprad/sampling.py",
        "    x = r * wp.cos(phi)\n    y = r * wp.sin(phi)",
        "    x = 0.995 * r * wp.cos(phi)\n    y = 0.995 * r * wp.sin(phi)",
        tuple(ESTIMATES),
        "cosine rays leaning 0.5 % towards the normal (pair factors +0.25 %)",
    ),
    Mutation(
        "cosine-bias-0.99",
        "warprad/sampling.py",
        "    x = r * wp.cos(phi)\n    y = r * wp.sin(phi)",
        "    x = 0.99 * r * wp.cos(phi)\n    y = 0.99 * r * wp.sin(phi)",
        tuple(ESTIMATES),
        "the same, 1 %",
    ),
    Mutation(
        "ray-origins-not-uniform",
        "warprad/sampling.py",
        "    s = wp.sqrt(u)",
        "    s = u",
        ("tests/test_formfactors.py", *ESTIMATES[:1]),
        "origins crowd a corner of each patch: rows no longer reciprocal",
    ),
    Mutation(
        "sobol-origins-unshuffled",
        "warprad/sampling.py",
        "    origin = sobol_pair(shuffled_index(i, wp.uint32(count), r1), r2, r3)",
        "    origin = sobol_pair(i, r2, r3)",
        ("tests/test_sampling.py",),
        "origin and direction pairs correlated",
    ),
    Mutation(
        "mis-hemisphere-share-dropped",
        "warprad/formfactors.py",
        "            emitter_coefficient[tid] = mis_coefficient(emitters, hit, wp.dot(d, n), cos_hit,"
        " distance * distance, False)",
        "            emitter_coefficient[tid] = 0.0 * mis_coefficient(emitters, hit, wp.dot(d, n), cos_hit,"
        " distance * distance, False)",
        ("tests/test_accuracy.py",),
        "the cosine rays' MIS share of small-emitter light lost (the near field's)",
    ),
    Mutation(
        "direct-drops-hemisphere-share",
        "warprad/direct.py",
        "    return (light + share) / part * seen, variance / part**2 * seen",
        "    return light / part * seen, variance / part**2 * seen",
        ("tests/test_accuracy.py", "-k", "next_to_a_small_emitter"),
        "the near-field test alone: D without the cosine rays' share",
    ),
    Mutation(
        "mis-emitter-samples-dropped-near-field",
        "warprad/direct.py",
        "        sample_coefficient[local * samples + s_index] = mis_coefficient(em, j, cos_i, cos_j, r2_len, True)",
        "        sample_coefficient[local * samples + s_index] = 0.0 * mis_coefficient(em, j, cos_i, cos_j, r2_len,"
        " True)",
        ("tests/test_accuracy.py", "-k", "next_to_a_small_emitter"),
        "the near-field test alone: D without the emitter samples",
    ),
    Mutation(
        "mis-emitter-samples-dropped",
        "warprad/direct.py",
        "        sample_coefficient[local * samples + s_index] = mis_coefficient(em, j, cos_i, cos_j, r2_len, True)",
        "        sample_coefficient[local * samples + s_index] = 0.0 * mis_coefficient(em, j, cos_i, cos_j, r2_len,"
        " True)",
        ("tests/test_accuracy.py",),
        "the emitter samples' MIS share lost (the far field's)",
    ),
    Mutation(
        "emitter-pdf-2-percent-high",
        "warprad/direct.py",
        "    area_pdf[emitters] = probability / patches.area[emitters]",
        "    area_pdf[emitters] = 1.02 * probability / patches.area[emitters]",
        ("tests/test_accuracy.py",),
        "the MIS weights use a pdf 2 % off the one sampled",
    ),
    Mutation(
        "shadow-ray-parallel-to-x-y",
        "warprad/direct.py",
        "start, to_y / reach, reach * (1.0 - 1.0e-4)",
        "start, d, dist * (1.0 - 1.0e-4) - geo.ray_offset",
        ("tests/test_accuracy.py",),
        "the emitter samples' shadow rays as they were before issue 18: they met the emitter",
    ),
    Mutation(
        "reflectance-x0.995",
        "warprad/usd_in.py",
        "    return np.minimum(rho, MAX_RHO)",
        "    return 0.995 * np.minimum(rho, MAX_RHO)",
        tuple(ESTIMATES),
        "every reflectance 0.5 % low",
    ),
    Mutation(
        "blocked-rays-count-as-self",
        "warprad/formfactors.py",
        "    hits = hits.numpy().reshape(hi - lo, rays_per_patch)\n",
        "    hits = hits.numpy().reshape(hi - lo, rays_per_patch)\n"
        "    hits = np.where(hits == RAY_BLOCKED, np.arange(lo, hi, dtype=hits.dtype)[:, None], hits)\n",
        ("tests/test_properties.py", "tests/test_formfactors.py", "tests/test_stability.py"),
        "F_ii not zero",
    ),
    Mutation(
        "buried-origins-not-left-out",
        "warprad/formfactors.py",
        "        hit = RAY_COVERED",
        "        hit = RAY_BLOCKED",
        ("tests/test_stability.py",),
        "rays from under a block count as blocked: a covered floor passes on diluted light",
    ),
    Mutation(
        "link-bound-5x-small",
        "warprad/report.py",
        "    return worst / max(1.0 - result.solve.contraction, 1e-300)",
        "    return worst / 5 / max(1.0 - result.solve.contraction, 1e-300)",
        ("tests/test_formfactors.py", "-k", "link"),
    ),
    Mutation(
        "link-bound-3x-large",
        "warprad/report.py",
        "    return worst / max(1.0 - result.solve.contraction, 1e-300)",
        "    return 3 * worst / max(1.0 - result.solve.contraction, 1e-300)",
        ("tests/test_formfactors.py", "-k", "link"),
    ),
    Mutation(
        "cluster-bound-3x-large",
        "benchmarks/links.py",
        "    bound = solve_system(lambda x: matrix @ x, rho, delta)",
        "    bound = solve_system(lambda x: matrix @ x, rho, 3 * delta)",
        ("benchmarks/tests/test_links.py",),
    ),
    Mutation(
        "solver-error-bound-10x-small",
        "warprad/solver.py",
        "    return relative_residual * scale / max(1.0 - contraction, 1e-300)",
        "    return 0.1 * relative_residual * scale / max(1.0 - contraction, 1e-300)",
        ("tests/test_solver.py", "tests/test_stability.py", "-k", "bound or furnace"),
    ),
    Mutation(
        "gauss-seidel-runs-jacobi",
        "warprad/solver.py",
        '        if method == "jacobi":',
        '        if method != "sor":',
        ("tests/test_solver.py",),
        "the default method reads last sweep's values: same answer, more sweeps",
    ),
    Mutation(
        "coarse-correction-off",
        "warprad/solver.py",
        "        if coarse_correction:",
        "        if False:",
        ("tests/test_stability.py", "-k", "furnace"),
    ),
    Mutation(
        "vertex-extrapolation-sign",
        "warprad/interpolate.py",
        "mean[b] + t[:, None] * (mean[b] - mean[e])",
        "mean[b] - t[:, None] * (mean[b] - mean[e])",
        ("tests/test_interpolate.py",),
    ),
    Mutation(
        "face-value-unweighted",
        "warprad/interpolate.py",
        "weights=patch_area * patch_values[:, c]",
        "weights=patch_values[:, c]",
        ("tests/test_interpolate.py",),
    ),
    Mutation(
        "dome-ignores-escape-fraction",
        "warprad/sky.py",
        "        incident += escaped[:, None].astype(np.float64) * scene.dome_radiance[None, :]",
        "        incident += np.ones_like(escaped)[:, None] * scene.dome_radiance[None, :]",
        ("tests/test_usd_pipeline.py", "-k", "dome"),
    ),
    Mutation(
        "sun-without-cosine",
        "warprad/sky.py",
        "                total += facing\n",
        "                total += 1.0\n",
        ("tests/test_usd_pipeline.py", "-k", "sun"),
    ),
    Mutation(
        "analytic-mirror-areas-swapped",
        "warprad/viewfactors.py",
        "area[lower.indices[k]] / area[i]",
        "area[i] / area[lower.indices[k]]",
        ("tests/test_viewfactors.py",),
        "reciprocity A_i F_ij = A_j F_ji applied the wrong way round",
    ),
    Mutation(
        "sphere-light-not-scaled",
        "warprad/usd_lights.py",
        "        sphere.apply_scale(",
        "        0 and sphere.apply_scale(",
        ("tests/test_usd_pipeline.py", "-k", "sphere_light"),
        "the inscribed icosphere, 1.9 % short of the sphere's area",
    ),
    Mutation(
        "disk-light-not-scaled",
        "warprad/usd_lights.py",
        " * POLYGON_TO_CIRCLE_AREA**0.5",
        "",
        ("tests/test_usd_pipeline.py", "-k", "disk"),
        "the inscribed 32-gon, 0.64 % short of the disk's area",
    ),
    Mutation(
        "ray-merge-ignores-planarity",
        "warprad/ray_merge.py",
        "(height > tolerance) | ~facing",
        "~facing",
        ("tests/test_ray_surface.py",),
        "a bent cluster traced as the flat triangulation of its boundary: occlusion changes",
    ),
    Mutation(
        "cluster-ray-frame-per-member",
        "warprad/raytrace.py",
        "        tangent = edge - m * wp.dot(edge, m)\n",
        "        tangent = b - a\n",
        ("tests/test_dense.py", "-k", "stratified"),
        "each member's own edge as the tangent: the patch's QMC directions scrambled, 1.5 x the factor error",
    ),
    Mutation(
        "cell-drops-grazing-triangles",
        "warprad/ray_regions.py",
        "        slack[k] = wp.float64(1e-9) * h * spread\n",
        "        slack[k] = wp.float64(0.25) * h * spread\n",
        ("tests/test_ray_surface.py", "-k", "every_point"),
        "a cell misses the triangles that cross only its corner: hits there find no patch or the wrong one",
    ),
    Mutation(
        "pinch-takes-first-edge",
        "warprad/ray_merge.py",
        "        nxt[arriving[best][first]] = leaving[best][first]\n",
        "",
        ("tests/test_ray_surface.py", "-k", "flat_dense"),
        "a pinched boundary chained the wrong way: the region is refused and split, its faces traced one by one",
    ),
    Mutation(
        "mixed-cell-taken-as-pure",
        "warprad/ray_regions.py",
        "            if located_patch[cell_entry[e]] != patch:\n                patch = wp.int64(-1)\n",
        "            if located_patch[cell_entry[e]] != patch:\n                patch = patch\n",
        ("tests/test_dense.py", "-k", "triangle_to_patch"),
        "a cell holding two patches' triangles answers with its first one's: hits near cluster borders misplaced",
    ),
    Mutation(
        "locate-reads-one-weight",
        "warprad/raytrace.py",
        "            score = wp.min(wa, wp.min(wb, wc))",
        "            score = wa",
        ("tests/test_dense.py", "-k", "triangle_to_patch"),
        "point location takes a triangle the hit is outside of: the wrong source triangle and patch",
    ),
    Mutation(
        "refined-face-not-located",
        "warprad/clusters.py",
        "        triangle_patch[plain.triangle[plain.ray_first_patch[single]]] = plain.ray_first_patch[single]\n",
        "",
        ("tests/test_ray_surface.py", "-k", "share"),
        "a clustered face refined into single-triangle patches keeps no located patch: hits there find none",
    ),
    Mutation(
        "twin-member-normal-not-turned",
        "warprad/raytrace.py",
        "        if wp.dot(m, n) < 0.0:\n            m = -m\n",
        "",
        ("tests/test_dense_double_sided.py",),
        "a doubleSided cluster's back twin shoots its rays from the front",
    ),
    Mutation(
        "double-sided-face-reads-front-only",
        "warprad/clusters.py",
        "        face_out = 0.5 * (face_out + face_back)",
        "        face_out = face_out",
        ("tests/test_dense_double_sided.py",),
        "a clustered doubleSided face's value is the mean of its two sides, as a plain one's",
    ),
    Mutation("exit-status-1", "warprad/cli.py", "        return 2\n", "        return 1\n", BAD_INPUT),
    Mutation("negative-reflectance-accepted", "warprad/usd_in.py", " or np.any(rho < 0) or ", " or ", BAD_INPUT),
    Mutation(
        "inf-points-accepted",
        "warprad/usd_in.py",
        "        if not np.all(np.isfinite(points)):",
        "        if np.any(np.isnan(points)):",
        BAD_INPUT,
    ),
    Mutation("negative-emission-accepted", "warprad/usd_in.py", "or np.any(emission < 0):", ":", BAD_INPUT),
    Mutation(
        "sub-triangle-bits-overlap-the-triangle",
        "warprad/patches.py",
        "    x ^= np.where(high > 0, _splitmix64(high), np.uint64(0))",
        "    x ^= high << np.uint64(12)",
        ("tests/test_sampling.py", "-k", "finely_cut_large_quad"),
        "a triangle's sub-triangles past 4096 take the next triangles' seed keys: their patches share streams",
    ),
    Mutation(
        "refined-single-faces-back-to-per-triangle",
        "warprad/clusters.py",
        "        grouped |= (face_factor > 1) & many_triangles",
        "        grouped |= (face_factor > 1) & many_triangles & False",
        ("tests/test_dense.py", "-k", "one_quad_is_one_patch"),
        "a face refinement splits off alone goes back to a patch per triangle",
    ),
    Mutation(
        "plain-seed-keys-from-the-subset",
        "warprad/patches.py",
        "    key_scene, patch_tri = (scene, patch_tri) if whole is None else (whole[0], whole[1][patch_tri])\n"
        '    seed_key = patch_seed_keys(key_scene, patch_tri, join("sub_index"))',
        '    seed_key = patch_seed_keys(scene, patch_tri, join("sub_index"))\n'
        "    key_scene, patch_tri = (scene, patch_tri) if whole is None else (whole[0], whole[1][patch_tri])",
        ("tests/test_dense.py", "-k", "plain_patch_beside_clusters"),
        "the faces outside clusters draw their seeds by their rank among them: keys shared with clusters",
    ),
    Mutation(
        "pilot-shares-split-clusters-by-face-count",
        "warprad/pilot_reuse.py",
        "[face_area[faces[clustered]] / last.area[owner[clustered]],",
        "[1.0 / np.bincount(owner[clustered])[owner[clustered]],",
        ("tests/test_dense.py", "-k", "further_pilot_keeps"),
        "a further pilot's kept row shares a split cluster's column among its faces equally, not by area",
    ),
    Mutation(
        "traced-rows-ignore-their-patches",
        "warprad/formfactors.py",
        "    i = row_patch(rows, first_patch + local)\n",
        "    i = first_patch + local\n",
        ("tests/test_dense.py", "-k", "further_pilot_keeps"),
        "a trace of some rows casts the rays of the first patches instead of those rows' patches",
    ),
    Mutation(
        "shadow-rows-ignore-their-patches",
        "warprad/direct.py",
        "    i = row_patch(rows, first + local)\n",
        "    i = first + local\n",
        ("tests/test_dense.py", "-k", "further_pilot_keeps"),
        "the shadow rays of some rows start on the first patches instead of those rows' patches",
    ),
    Mutation(
        "sun-rows-ignore-their-patches",
        "warprad/sky.py",
        "    i = row_patch(rows, first + local)\n",
        "    i = first + local\n",
        ("tests/test_dense.py", "-k", "sun_and_dome_light_of_its_kept_rows"),
        "a further pilot's sun rays start on the first patches instead of the split clusters' parts",
    ),
    Mutation(
        "dome-rows-ignore-their-patches",
        "warprad/dome.py",
        "    i = row_patch(rows, first + local)\n",
        "    i = first + local\n",
        ("tests/test_dense.py", "-k", "sun_and_dome_light_of_its_kept_rows"),
        "a further pilot's sky rays start on the first patches instead of the split clusters' parts",
    ),
    Mutation(
        "refine-compares-unwelded-points",
        "warprad/clusters.py",
        "    welded = scene.welded_point_ids()\n    sides, point_count",
        "    welded = np.arange(len(scene.points))\n    sides, point_count",
        ("tests/test_dense.py", "-k", "clustered_refinement_rule"),
        "a cluster meets the plain patches beside it only through shared scene points: never on an unwelded mesh",
    ),
    Mutation(
        "recut-skips-bordering-components",
        "warprad/clusters.py",
        "    recut[old_component[row[pairs[is_changed[pairs].any(axis=1)]].reshape(-1)]] = True\n",
        "",
        ("tests/test_dense.py", "-k", "reclustering_after_a_refinement"),
        "a re-clustering keeps a component that only borders a refined face: it never merges into the re-cut one",
    ),
    Mutation(
        "patch-estimate-skips-cluster-zero",
        "warprad/preflight.py",
        "        outside = np.flatnonzero(face_cluster[tri_face] < 0)",
        "        outside = np.flatnonzero(face_cluster[tri_face] <= 0)",
        ("tests/test_dense.py", "-k", "memory_estimate"),
        "the memory estimate grids the first cluster's triangles as plain patches",
    ),
    Mutation(
        "smoothing-groups-by-point-index",
        "warprad/patches.py",
        "        adjacency = trimesh.graph.face_adjacency(faces=welded_point_ids[corners])\n",
        "        adjacency = trimesh.graph.face_adjacency(faces=corners)\n",
        ("tests/test_interpolate.py", "-k", "do_not_share_their_points"),
        "faces that do not share their points never smooth into each other (a triangle soup bakes faceted)",
    ),
    Mutation(
        "split-point-copies-read-one-vertex",
        "warprad/patches.py",
        "    more_points = np.unique(np.column_stack([on[more], point[more]]), axis=0) if more.any() else None\n",
        "    more_points = None\n",
        ("tests/test_interpolate.py", "-k", "do_not_share_their_points"),
        "a vertex on several coincident scene points gives its value to one of them (the others read 0)",
    ),
    Mutation(
        "split-points-average-across-creases",
        "warprad/patches.py",
        "    key = np.concatenate([group[:, None], np.round(points / quantum).astype(np.int64)], axis=1)\n",
        "    key = np.concatenate([0 * group[:, None], np.round(points / quantum).astype(np.int64)], axis=1)\n",
        ("tests/test_interpolate.py", "-k", "crease"),
        "patch vertices weld across creases: the copies of a point split at a crease all read the sides' mean",
    ),
    Mutation(
        "cluster-points-by-point-index",
        "warprad/clusters.py",
        "    canon = scene.smooth_point_copies(crease_angle_deg)\n    corner_point",
        "    canon = None\n    corner_point",
        ("tests/test_interpolate.py", "-k", "do_not_share_their_points and 40"),
        "the clusters' reconstruction reads each point copy from its own triangles only: steps at cluster borders",
    ),
    Mutation(
        "plain-votes-by-point-index",
        "warprad/pipeline.py",
        "    canon = scene.smooth_point_copies(crease_angle_deg)\n    near = np.flatnonzero",
        "    canon = None\n    near = np.flatnonzero",
        ("tests/test_interpolate.py", "-k", "do_not_share_their_points and 40"),
        "where clusters meet plain patches, a point copy of a clustered face takes no plain vote",
    ),
    Mutation(
        "smooth-copies-across-creases",
        "warprad/scene.py",
        "        smooth = cos_between > math.cos(math.radians(crease_angle_deg))\n",
        "        smooth = cos_between > -2.0\n",
        ("tests/test_interpolate.py", "-k", "clustered_point_split_at_a_crease"),
        "the clusters' reconstruction gathers the copies of a point split at a hard edge: the edge smeared",
    ),
    Mutation(
        "reuse-misses-faces-joining-clusters",
        "warprad/pilot_reuse.py",
        "    holder = patches.clusters.face_patch[last.face[gone]]\n",
        "    holder = np.full(len(gone), -1)\n",
        ("tests/test_dense.py", "-k", "face_alone_joins"),
        "a further pilot traces every row where a face no cluster took joins one (a production asset's pilots)",
    ),
    Mutation(
        "face-bounds-miss-a-corner",
        "warprad/clusters.py",
        "    wp.atomic_max(face_hi, f, wp.max(wp.max(a, b), c))\n",
        "    wp.atomic_max(face_hi, f, wp.max(a, b))\n",
        ("tests/test_dense.py", "-k", "face_geometry_kernel"),
        "a face's bounds leave out its third corner: clusters outgrow the extent limit",
    ),
    Mutation(
        "cell-ranges-share-cursors",
        "warprad/ray_regions.py",
        "        running += range_count\n",
        "",
        ("tests/test_ray_surface.py", "-k", "every_point"),
        "each core's range of triangles lists from the first range's cursors: the later ranges overwrite its entries",
    ),
    Mutation(
        "warp-initialised-twice",
        "warprad/warp_setup.py",
        "            if not _ready:\n                if str(device)",
        "            if True:\n                if str(device)",
        ("tests/test_sampling.py", "-k", "initialised_once"),
        "two threads first to need Warp both initialise it: the second init breaks the first's module load",
    ),
]


def apply(tree: Path, m: Mutation) -> bool:
    path = tree / m.path
    text = path.read_text() if path.exists() else ""
    if text.count(m.original) != 1:
        return False
    path.write_text(text.replace(m.original, m.mutated))
    return True


def first_failure(output: str) -> str:
    found = re.search(r"^(?:FAILED|ERROR) (.+?)(?: - |$)", output, re.M)
    return found.group(1) if found else ""


def run(m: Mutation, timeout: float, keep: bool) -> dict:
    start = time.perf_counter()
    folder = Path(tempfile.mkdtemp(prefix=f"warprad-mutant-{m.name}-"))
    tree = folder / "repo"
    try:
        shutil.copytree(ROOT, tree, ignore=IGNORED)
        if (ROOT.parent / "shared").is_dir():  # the copy's ../shared is the tree's: tests read it, never write
            (folder / "shared").symlink_to(ROOT.parent / "shared")
        if not apply(tree, m):
            return {"status": "STALE", "detail": f"snippet not found exactly once in {m.path}", "seconds": 0.0}
        env = dict(os.environ, PYTHONPATH=str(tree), PYTHONDONTWRITEBYTECODE="1")
        command = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *m.tests]
        try:
            proc = subprocess.run(command, cwd=tree, env=env, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return {"status": "TIMEOUT", "detail": f"over {timeout:.0f} s", "seconds": time.perf_counter() - start}
        output = proc.stdout + proc.stderr
        status = {0: "SURVIVED", 1: "KILLED"}.get(proc.returncode, "ERROR")
        if status == "SURVIVED" and not re.search(r"\b\d+ passed\b", output):
            status = "UNTESTED"
        detail = first_failure(output) if status == "KILLED" else (output.strip().splitlines() or [""])[-1]
        return {"status": status, "detail": detail, "seconds": time.perf_counter() - start}
    finally:
        if keep:
            print(f"kept {tree}", file=sys.stderr)
        else:
            shutil.rmtree(folder, ignore_errors=True)


def table(rows) -> str:
    lines = [
        "| mutation | file | what it breaks | tests run | result | first failing test | s |",
        "|---|---|---|---|---|---|---|",
    ]
    for m, r in rows:
        lines.append(
            f"| {m.name} | {m.path} | {m.why or '-'} | {' '.join(m.tests)} | {r['status']} | {r['detail'] or '-'} | "
            f"{r['seconds']:.0f} |"
        )
    return "\n".join(lines)


def check_imports_from_copy():
    """The copies must import their own warprad, not an installed one."""
    with tempfile.TemporaryDirectory() as folder:
        tree = Path(folder) / "repo"
        shutil.copytree(ROOT, tree, ignore=IGNORED)
        env = dict(os.environ, PYTHONPATH=str(tree))
        found = subprocess.run(
            [sys.executable, "-c", "import warprad; print(warprad.__file__)"],
            cwd=tree,
            env=env,
            capture_output=True,
            text=True,
        ).stdout.strip()
        if not found.startswith(str(tree)):
            sys.exit(f"mutate: the copy imports warprad from {found!r}, not from the copy")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--list", action="store_true", help="list the mutations and exit")
    parser.add_argument("--only", action="append", metavar="NAME", help="run only this mutation (repeatable)")
    parser.add_argument("--jobs", type=int, default=1, help="mutations run at once, each in its own copy (default 1)")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per mutation (default 1800)")
    parser.add_argument("--keep", action="store_true", help="keep the mutated copies")
    parser.add_argument("--markdown", type=Path, help="also write the result table here")
    args = parser.parse_args(argv)
    names = [m.name for m in MUTATIONS]
    assert len(set(names)) == len(names), "mutation names must be unique"
    if args.list:
        for m in MUTATIONS:
            print(f"{m.name:32s} {m.path:26s} {' '.join(m.tests)}")
        return 0
    unknown = sorted(set(args.only or []) - set(names))
    if unknown:
        parser.error(f"unknown mutation(s): {', '.join(unknown)} (see --list)")
    chosen = [m for m in MUTATIONS if not args.only or m.name in args.only]
    check_imports_from_copy()

    def one(m):
        result = run(m, args.timeout, args.keep)
        print(f"{m.name:32s} {result['status']:8s} {result['seconds']:6.0f} s  {result['detail']}", flush=True)
        return m, result

    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        rows = list(pool.map(one, chosen))
    text = table(rows)
    print(text)
    if args.markdown:
        args.markdown.write_text(text + "\n")
    return int(any(r["status"] in ("SURVIVED", "UNTESTED", "STALE") for _, r in rows))


if __name__ == "__main__":
    sys.exit(main())
