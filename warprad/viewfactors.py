"""Deterministic view factors: the analytic point-to-triangle factor, integrated over the sender.

For view-factor work (``form_factors="analytic"``) the Monte Carlo rows of
warprad.formfactors are replaced, where the rays show a row to be unoccluded,
by

    F_ij = 1/A_i int_Ai F_dA(x)->j dA,   F_dA(x)->j = 1/(2 pi) sum_edges gamma_k n . (r_k+1 x r_k) / |r_k+1 x r_k|

(Lambert's contour formula for the part of triangle j in front of patch i's
plane; r_k are j's corners seen from x, gamma_k the angle between them). The
integral over i uses a 3-point rule on s x s sub-triangles, s from 1 (far) to
8 (near), 16 for pairs sharing a corner, by the centroid distance over i's longest edge, and the centroid
alone beyond FAR_RATIO. Only pairs j > i are integrated; F_ji = A_i F_ij / A_j
(reciprocity, exact for the analytic factors). On the 6 x 16 x 16 cube the
wall-to-wall factors come out within 3e-6 of Howell's values and patch rows
sum to 1 within 1e-4 (the log singularity along shared edges converges slowest).

Occlusion: the formula ignores it, so each row is checked against its rays.
In a row without occlusion the factors tile the visible hemisphere, and their
sum equals the rays' row sum (exactly 1 in a closed scene); where something
hides part of another patch, the unoccluded sum exceeds it. Rows whose sums
differ by more than ``tolerance`` (plus 3 standard errors of the rays' row
sum) keep their ray estimate. Cost is O(n^2) pair tests: this is for
engineering view-factor matrices of moderate size, not for production bakes.
"""

import os
from dataclasses import replace

import numpy as np
import scipy.sparse as sp
import warp as wp

from .errors import WarpradError
from .raytrace import PatchGeometry, RayScene
from .sparse import FormFactors, SparseRows, sparse_rows
from .warp_setup import FORWARD_ONLY, concatenated_row_ranges

wp.set_module_options(FORWARD_ONLY)

FAR_RATIO = 16.0  # beyond this centroid distance / longest edge of i, one point (the centroid) does
TOUCHING = wp.constant(16)  # pairs sharing a corner: F_dA varies like log(distance) near a shared edge
PLANE_EPS = 1e-6  # x the scene diagonal: corners this close to a plane lie on it


@wp.func
def edge_term(x: wp.vec3, n: wp.vec3, p: wp.vec3, q: wp.vec3) -> float:
    """gamma n . (r_q x r_p) / |r_q x r_p|, gamma the angle p-x-q (one edge of Lambert's contour sum)."""
    rp = p - x
    rq = q - x
    c = wp.cross(rq, rp)
    cosine = wp.dot(rp, rq)
    sine_sq = wp.dot(c, c)
    # Most pairs are far: the edge subtends a small angle, and gamma / sin(gamma) x cos(gamma)
    # = atan(t) / t (t = tan gamma) is a short series, with no atan2 or square root.
    # Truncated after t^6, its relative error is below t^8 / 9 < 3e-7 for t < 0.2.
    if cosine > 0.0 and sine_sq < 0.04 * cosine * cosine:
        t2 = sine_sq / (cosine * cosine)
        return wp.dot(n, c) / cosine * (1.0 - t2 * (1.0 / 3.0 - t2 * (0.2 - t2 / 7.0)))
    length = wp.sqrt(sine_sq)
    if length <= 1.0e-30:
        return 0.0
    return wp.atan2(length, cosine) * wp.dot(n, c) / length


@wp.func
def clipped_point_factor(
    x: wp.vec3, n: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3, da: float, db: float, dc: float
) -> float:
    """F from the point (x, n) to the part of triangle abc with plane distance d > 0 (Sutherland-Hodgman)."""
    if da > 0.0 and db > 0.0 and dc > 0.0:  # wholly in front: the common case
        return (edge_term(x, n, a, b) + edge_term(x, n, b, c) + edge_term(x, n, c, a)) / (2.0 * wp.pi)
    total = float(0.0)
    first = wp.vec3(0.0)
    prev = wp.vec3(0.0)
    emitted = int(0)
    for k in range(3):
        p = a
        dp = da
        q = b
        dq = db
        if k == 1:
            p = b
            dp = db
            q = c
            dq = dc
        elif k == 2:
            p = c
            dp = dc
            q = a
            dq = da
        for m in range(2):
            v = p
            emit = False
            if m == 0 and dp > 0.0:
                emit = True
            if m == 1 and (dp > 0.0) != (dq > 0.0):
                v = p + (q - p) * (dp / (dp - dq))
                emit = True
            if emit:
                if emitted == 0:
                    first = v
                else:
                    total += edge_term(x, n, prev, v)
                prev = v
                emitted += 1
    if emitted >= 3:
        total += edge_term(x, n, prev, first)
    return total / (2.0 * wp.pi)


@wp.func
def share_a_corner(ai: wp.vec3, bi: wp.vec3, ci: wp.vec3, aj: wp.vec3, bj: wp.vec3, cj: wp.vec3, eps: float) -> bool:
    closest = float(1.0e30)
    for k in range(3):
        p = ai
        if k == 1:
            p = bi
        elif k == 2:
            p = ci
        closest = wp.min(closest, wp.min(wp.length(p - aj), wp.min(wp.length(p - bj), wp.length(p - cj))))
    return closest <= eps


@wp.func
def patch_pair_factor(geo: PatchGeometry, i: int, j: int, plane_eps: float, far_ratio: float) -> float:
    """F_ij ignoring occlusion; 0 when j has nothing in front of i or i nothing in front of j."""
    ni = geo.normals[i]
    nj = geo.normals[j]
    ai = geo.corner0[i]
    bi = geo.corner1[i]
    ci = geo.corner2[i]
    aj = geo.corner0[j]
    bj = geo.corner1[j]
    cj = geo.corner2[j]
    da = wp.dot(aj - ai, ni)
    db = wp.dot(bj - ai, ni)
    dc = wp.dot(cj - ai, ni)
    if wp.max(da, wp.max(db, dc)) <= plane_eps:
        return 0.0
    if wp.max(wp.dot(ai - aj, nj), wp.max(wp.dot(bi - aj, nj), wp.dot(ci - aj, nj))) <= plane_eps:
        return 0.0
    h = wp.max(wp.length(bi - ai), wp.max(wp.length(ci - bi), wp.length(ai - ci)))
    centroid = (ai + bi + ci) / 3.0
    ratio = wp.length(centroid - (aj + bj + cj) / 3.0) / h
    if ratio > far_ratio:  # one point: the centroid
        if wp.dot(centroid - aj, nj) > 0.0:
            return clipped_point_factor(centroid, ni, aj, bj, cj, da, db, dc)
        return 0.0
    s = int(TOUCHING)
    if ratio > 6.0:
        s = 1
    elif ratio > 3.0:
        s = 2
    elif ratio > 1.5:
        s = 4
    elif not share_a_corner(ai, bi, ci, aj, bj, cj, plane_eps):
        s = 8
    u = (bi - ai) / float(s)
    v = (ci - ai) / float(s)
    total = float(0.0)
    for p in range(s):
        for q in range(s - p):
            for flip in range(2):
                if flip == 1 and p + q >= s - 1:
                    continue
                o = ai + u * float(p) + v * float(q)
                e1 = u
                e2 = v
                if flip == 1:
                    o = ai + u * float(p + 1) + v * float(q + 1)
                    e1 = -v
                    e2 = -u
                # 3-point rule (degree 2) on the sub-triangle o, o + e1, o + e2
                for r in range(3):
                    w1 = 1.0 / 6.0
                    w2 = 1.0 / 6.0
                    if r == 1:
                        w1 = 2.0 / 3.0
                    elif r == 2:
                        w2 = 2.0 / 3.0
                    x = o + e1 * w1 + e2 * w2
                    if wp.dot(x - aj, nj) > 0.0:  # x sees j's front
                        total += clipped_point_factor(x, ni, aj, bj, cj, da, db, dc)
    return total / float(3 * s * s)


@wp.kernel
def fill_pairs(
    geo: PatchGeometry,
    first: int,
    n: int,
    plane_eps: float,
    far_ratio: float,
    counts: wp.array(dtype=wp.int32),
    indices: wp.array(dtype=wp.int32),
    values: wp.array(dtype=wp.float32),
):
    """Row first + tid's factors to j > i, packed from the row's slot tid * n."""
    local = wp.tid()
    i = first + local
    slot = local * n
    if wp.length_sq(geo.normals[i]) > 0.0:
        for j in range(i + 1, n):
            if wp.length_sq(geo.normals[j]) > 0.0:
                f = patch_pair_factor(geo, i, j, plane_eps, far_ratio)
                if f > 0.0:
                    indices[slot] = j
                    values[slot] = f
                    slot += 1
    counts[local] = slot - local * n


def _rows(scene: RayScene, lo: int, hi: int, plane_eps: float):
    dev, n = scene.device, scene.count
    counts = wp.zeros(hi - lo, dtype=wp.int32, device=dev)
    indices = wp.empty((hi - lo) * n, dtype=wp.int32, device=dev)
    values = wp.empty((hi - lo) * n, dtype=wp.float32, device=dev)
    wp.launch(
        fill_pairs,
        dim=hi - lo,
        inputs=[scene.geometry, lo, n, plane_eps, FAR_RATIO],
        outputs=[counts, indices, values],
        device=dev,
    )
    count = counts.numpy()
    used = (np.arange(n)[None, :] < count[:, None]).reshape(-1)
    return count, indices.numpy()[used], values.numpy()[used]


@wp.func
def mirrored(lower: SparseRows, area: wp.array(dtype=wp.float64), i: int, k: int) -> wp.float32:
    """F_ij from F_ji (row j of the upper half, read here as row i of its transpose): A_j F_ji / A_i."""
    return wp.float32(wp.float64(lower.values[k]) * area[lower.indices[k]] / area[i])


@wp.kernel
def analytic_row_sums(
    upper: SparseRows, lower: SparseRows, area: wp.array(dtype=wp.float64), sums: wp.array(dtype=wp.float64)
):
    i = wp.tid()
    total = wp.float64(0.0)
    for k in range(lower.indptr[i], lower.indptr[i + 1]):
        total += wp.float64(mirrored(lower, area, i, k))
    for k in range(upper.indptr[i], upper.indptr[i + 1]):
        total += wp.float64(upper.values[k])
    sums[i] = total


@wp.kernel
def merge_rows(
    upper: SparseRows,
    lower: SparseRows,
    area: wp.array(dtype=wp.float64),
    rays: SparseRows,
    use_analytic: wp.array(dtype=wp.int32),
    out: SparseRows,
):
    """Row i from the analytic halves (columns < i, then > i: already in order) or from the rays."""
    i = wp.tid()
    o = out.indptr[i]
    if use_analytic[i] != 0:
        for k in range(lower.indptr[i], lower.indptr[i + 1]):
            out.indices[o] = lower.indices[k]
            out.values[o] = mirrored(lower, area, i, k)
            o += 1
        for k in range(upper.indptr[i], upper.indptr[i + 1]):
            out.indices[o] = upper.indices[k]
            out.values[o] = upper.values[k]
            o += 1
    else:
        for k in range(rays.indptr[i], rays.indptr[i + 1]):
            out.indices[o] = rays.indices[k]
            out.values[o] = rays.values[k]
            o += 1


def analytic_rows(ray_ff: FormFactors, scene: RayScene, patch_area: np.ndarray, tolerance: float = 1e-3):
    """FormFactors with the unoccluded rows replaced by their analytic values (marked in ``analytic``).

    ``patch_area``: (n,) the patches' areas (Patches.area), for reciprocity.
    Assembly runs in two row kernels: nnz-sized NumPy/SciPy temporaries cost
    more than the arithmetic, and their page faults made its time vary 2x.
    """
    n, dev = scene.count, scene.device
    step = max(1, min(256, n // (4 * (os.cpu_count() or 1)), (1 << 22) // max(n, 1)))  # a chunk holds step x n slots
    plane_eps = PLANE_EPS * scene.diagonal
    counts, cols, vals = concatenated_row_ranges(dev, __name__, n, step, lambda lo, hi: _rows(scene, lo, hi, plane_eps))
    indptr = np.concatenate([[0], np.cumsum(counts)])
    if 2 * indptr[-1] >= 2**31:
        raise WarpradError(
            None, f"{2 * indptr[-1]} analytic view-factor links exceed int32 indexing: use fewer patches"
        )
    # Row j's factors to i > j, read as CSC, are column i: the other half's sources, in order.
    transposed = sp.csr_matrix((vals, cols, indptr), shape=(n, n)).tocsc()
    upper = sparse_rows(indptr, cols, vals, dev)
    lower = sparse_rows(transposed.indptr, transposed.indices, transposed.data, dev)
    analytic_count = counts + np.diff(transposed.indptr)
    area = wp.array(np.maximum(np.asarray(patch_area, dtype=np.float64), 1e-300), dtype=wp.float64, device=dev)
    sums = wp.zeros(n, dtype=wp.float64, device=dev)
    wp.launch(analytic_row_sums, dim=n, inputs=[upper, lower, area], outputs=[sums], device=dev)
    ray_sum = ray_ff.row_sums()
    standard_error = np.sqrt(np.clip(ray_sum * (1 - ray_sum), 0, None) / ray_ff.rays_per_patch)
    unoccluded = np.abs(sums.numpy() - ray_sum) <= tolerance + 3 * standard_error
    if ray_ff.covered is not None:
        unoccluded &= ray_ff.covered == 0
    out_indptr = np.concatenate([[0], np.cumsum(np.where(unoccluded, analytic_count, np.diff(ray_ff.indptr)))]).astype(
        np.int64
    )
    out = sparse_rows(out_indptr, np.empty(out_indptr[-1], np.int32), np.empty(out_indptr[-1], np.float32), dev)
    rays = sparse_rows(ray_ff.indptr, ray_ff.indices, ray_ff.values, dev)
    wp.launch(
        merge_rows,
        dim=n,
        inputs=[upper, lower, area, rays, wp.array(unoccluded.astype(np.int32), device=dev)],
        outputs=[out],
        device=dev,
    )
    return replace(
        ray_ff, indptr=out_indptr, indices=out.indices.numpy(), values=out.values.numpy(), analytic=unoccluded
    )
