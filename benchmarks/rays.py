"""Ray throughput of Warp's BVH queries against Embree, on the same rays and mesh (for ``python -m benchmarks``).

Rates are millions of rays per second, wall clock, one core unless a key
says all cores (disjoint halves launched from threads: Warp's CPU launch
releases the GIL). Embree is called through trimesh (embreex), one core.
"""

import os
import time

import numpy as np
import warp as wp

from warprad.cli import DEFAULT_STAGE as CORNELL
from warprad.warp_setup import FORWARD_ONLY

wp.set_module_options(FORWARD_ONLY)


@wp.kernel
def _closest_kernel(
    mesh: wp.uint64,
    origins: wp.array(dtype=wp.vec3),
    dirs: wp.array(dtype=wp.vec3),
    max_t: float,
    hit: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    q = wp.mesh_query_ray(mesh, origins[i], dirs[i], max_t)
    hit[i] = wp.where(q.result, q.face, -1)


@wp.kernel
def _anyhit_kernel(
    mesh: wp.uint64,
    origins: wp.array(dtype=wp.vec3),
    dirs: wp.array(dtype=wp.vec3),
    max_t: float,
    hit: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    hit[i] = wp.where(wp.mesh_query_ray_anyhit(mesh, origins[i], dirs[i], max_t), 1, 0)


def _threaded_launch(kernel, mesh, max_t, o, d, hit, n):
    """Disjoint ranges, one per core, launched from threads (Warp's CPU launch releases the GIL)."""
    from warprad.warp_setup import over_row_ranges

    def run(lo, hi):
        wp.launch(kernel, dim=hi - lo, inputs=[mesh.id, o[lo:hi], d[lo:hi], max_t], outputs=[hit[lo:hi]])

    over_row_ranges(wp.get_device("cpu"), __name__, n, -(-n // (os.cpu_count() or 1)), run)


def _timed(call):
    start = time.perf_counter()
    call()
    wp.synchronize()
    return time.perf_counter() - start


def ray_throughput(quick):
    """Warp closest-hit and any-hit against Embree on the same rays, per core, on two meshes.

    "patches": every patch a triangle (279 k on the full run), Warp's BVH against
    Embree's on one mesh. "ray surface": what the bake traces (patches.ray_surface:
    the box's gridded source triangles and its remeshed faces' patches), both again. Each rate is the median over
    rounds that take every measurement in turn, so a slow spell of this shared
    machine touches all of them alike.
    """
    from warprad.patches import make_patches, ray_surface
    from warprad.raytrace import BVH_LEAF_SIZE, RayScene
    from warprad.usd_in import read_scene

    scene = read_scene(CORNELL)
    patches = make_patches(scene, scene.diagonal() / (100 if quick else 180))
    rs = RayScene(patches, "cpu")
    rng = np.random.default_rng(0)
    n = 200_000 if quick else 1_000_000
    lo, hi = patches.vertices.min(axis=0), patches.vertices.max(axis=0)
    origins = (rng.uniform(lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo), (n, 3)) - rs.centre).astype(np.float32)
    dirs = rng.normal(size=(n, 3))
    dirs = (dirs / np.linalg.norm(dirs, axis=1, keepdims=True)).astype(np.float32)
    o, d = wp.array(origins, dtype=wp.vec3), wp.array(dirs, dtype=wp.vec3)
    hit = wp.zeros(n, dtype=wp.int32)
    surfaces = {
        "patches": (patches.vertices[patches.corners] - rs.centre),
        "ray surface": ray_surface(patches)[0] - rs.centre,
    }
    out = {"rays": n, "rounds": 2 if quick else 5} | {f"{name} triangles": len(tris) for name, tris in surfaces.items()}
    runs = {}
    for surface, tris in surfaces.items():
        flat = tris.reshape(-1, 3).astype(np.float32)
        mesh = wp.Mesh(
            points=wp.array(flat, dtype=wp.vec3),
            indices=wp.array(np.arange(len(flat), dtype=np.int32)),
            bvh_leaf_size=BVH_LEAF_SIZE,
        )
        for name, kernel in (("warp closest-hit", _closest_kernel), ("warp any-hit", _anyhit_kernel)):
            launch = lambda kernel=kernel, mesh=mesh: wp.launch(
                kernel, dim=n, inputs=[mesh.id, o, d, rs.max_distance], outputs=[hit]
            )  # noqa: E731
            launch()  # compile, warm up
            runs[f"{surface}: {name}"] = launch
            runs[f"{surface}: {name}, all cores"] = lambda kernel=kernel, mesh=mesh: _threaded_launch(
                kernel, mesh, rs.max_distance, o, d, hit, n
            )
        runs |= _embree_runs(surface, flat, origins, dirs, out)
    seconds = {name: [] for name in runs}
    for _ in range(out["rounds"]):
        for name, run in runs.items():
            seconds[name].append(_timed(run))
    return out | {name: n / float(np.median(times)) / 1e6 for name, times in seconds.items()}


def _embree_runs(surface, flat_points, origins, dirs, out) -> dict:
    try:
        import trimesh
        from trimesh.ray.ray_pyembree import RayMeshIntersector
    except ImportError as exc:
        out["embree"] = f"not installed ({exc})"
        return {}
    mesh = trimesh.Trimesh(flat_points.astype(np.float64), np.arange(len(flat_points)).reshape(-1, 3), process=False)
    embree = RayMeshIntersector(mesh)
    runs = {}
    for name, call in (("embree closest-hit", embree.intersects_first), ("embree any-hit", embree.intersects_any)):
        call(origins[:1000], dirs[:1000])
        runs[f"{surface}: {name}"] = lambda call=call: call(origins, dirs)
    return runs
