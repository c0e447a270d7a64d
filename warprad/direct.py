"""Direct light from small emitters by sampling the emitters (next-event estimation).

A hemisphere ray from a floor patch finds a small ceiling light only a few
times in 512, so the light it receives directly is noisy. For emitter patches on
*small* emitter faces (each below ``SMALL_EMITTER_FRACTION`` of the scene's
area), warprad instead estimates the direct incident radiance

    D_i = sum_{j small emitter} F_ij E_j

with shadow rays to points sampled on those emitters in proportion to their
power (area x brightest channel), and solves only for the rest:
B = E_small + B', B' = E_other + rho (D + H_ext + F B'). Pairs whose centroids
are closer than ``NEAR_PATCHES`` patch sizes keep the hemisphere estimate
(F_ij E_j from the stored F), where 1/r^2 would make the sampled estimate
ill-behaved; every pair is counted by exactly one of the two estimators.
Large emitters (a glowing wall, the furnace) are sampled well by the hemisphere
rays and keep them.
"""

import numpy as np
import warp as wp

from .formfactors import STEP_1, STEP_2, STEP_3, STEP_4, PatchGeometry, RayScene, kronecker, point_on_triangle, sequence_rotation

SMALL_EMITTER_FRACTION = 0.05
NEAR_PATCHES = 2.5


@wp.kernel
def sample_emitters(
    geo: PatchGeometry,
    centroids: wp.array(dtype=wp.vec3),
    emitters: wp.array(dtype=wp.int32),
    emitter_cdf: wp.array(dtype=float),
    emitter_weight: wp.array(dtype=wp.vec3),
    near_distance: float,
    samples: int,
    seed: int,
    direct: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    n = geo.normals[i]
    total = wp.vec3(0.0)
    if wp.length_sq(n) == 0.0:
        direct[i] = total
        return
    r1, r2, r3, r4 = sequence_rotation(seed + 104729, geo.seed_keys[i])
    count = emitters.shape[0]
    for s_index in range(samples):
        index = wp.uint32(s_index)
        x = point_on_triangle(geo.corner0[i], geo.corner1[i], geo.corner2[i], kronecker(r1, STEP_1, index), kronecker(r2, STEP_2, index))
        # pick an emitter patch by power (binary search in the CDF)
        u3 = kronecker(r3, STEP_3, index)
        lo = int(0)
        hi = count - 1
        while lo < hi:
            mid = (lo + hi) // 2
            if emitter_cdf[mid] < u3:
                lo = mid + 1
            else:
                hi = mid
        j = emitters[lo]
        if j == i or wp.length(centroids[j] - centroids[i]) < near_distance:
            continue  # near pairs are counted from the hemisphere rays
        # a point on it, reusing u3's position within the chosen CDF bin
        previous = float(0.0)
        if lo > 0:
            previous = emitter_cdf[lo - 1]
        v = wp.clamp((u3 - previous) / wp.max(emitter_cdf[lo] - previous, 1.0e-12), 0.0, 1.0)
        y = point_on_triangle(geo.corner0[j], geo.corner1[j], geo.corner2[j], v, kronecker(r4, STEP_4, index))
        d = y - x
        r2_len = wp.dot(d, d)
        dist = wp.sqrt(r2_len)
        d = d / dist
        cos_i = wp.dot(n, d)
        cos_j = -wp.dot(geo.normals[j], d)
        if cos_i <= 0.0 or cos_j <= 0.0:
            continue
        start = x + n * geo.ray_offset
        if wp.mesh_query_ray_anyhit(geo.mesh, start, d, dist * (1.0 - 1.0e-4) - geo.ray_offset):
            continue
        # E_j cos cos / (pi r^2) divided by the pdf (p_j / A_j): emitter_weight holds E_j A_j / p_j
        total += emitter_weight[lo] * (cos_i * cos_j / (wp.pi * r2_len))
    direct[i] = total / float(samples)


def small_emitter_patches(scene, patches, patch_emission) -> np.ndarray:
    """Emitting patches whose face is small next to the scene (boolean mask)."""
    face_area = np.bincount(patches.face, weights=patches.area, minlength=scene.face_count)
    small_face = face_area < SMALL_EMITTER_FRACTION * patches.area.sum()
    return np.any(patch_emission > 0, axis=1) & small_face[patches.face] & (patches.area > 0)


def direct_incident(scene, patches, ff, ray_scene: RayScene, patch_emission, samples_per_patch: int, seed: int):
    """(mask of the small-emitter patches, (n, 3) direct incident radiance from them), or None."""
    small = small_emitter_patches(scene, patches, patch_emission)
    if not small.any() or samples_per_patch <= 0:
        return None
    emitters = np.flatnonzero(small)
    power = patches.area[emitters] * patch_emission[emitters].max(axis=1)
    probability = power / power.sum()
    centroids = patches.vertices[patches.corners].mean(axis=1)
    near_distance = NEAR_PATCHES * patches.patch_size
    dev = ray_scene.device
    direct = wp.zeros(patches.count, dtype=wp.vec3, device=dev)
    wp.launch(
        sample_emitters,
        dim=patches.count,
        inputs=[
            ray_scene.geometry,
            wp.array((centroids - ray_scene.centre).astype(np.float32), dtype=wp.vec3, device=dev),
            wp.array(emitters.astype(np.int32), device=dev),
            wp.array(np.cumsum(probability).astype(np.float32), device=dev),
            wp.array((patch_emission[emitters] * (patches.area[emitters] / probability)[:, None]).astype(np.float32), dtype=wp.vec3, device=dev),
            float(near_distance), int(samples_per_patch), int(seed),
        ],
        outputs=[direct],
        device=dev,
    )
    # Buried points' shadow rays all meet back faces: rescale to the visible part, as F is.
    visible = 1.0 - ff.covered.astype(np.float64) if ff.covered is not None else np.ones(patches.count)
    d = direct.numpy().astype(np.float64) / np.maximum(visible, 1e-12)[:, None] * (visible > 0)[:, None]
    # near pairs: the hemisphere estimate F_ij E_j from the stored links
    rows = np.repeat(np.arange(ff.count), np.diff(ff.indptr))
    cols = ff.indices
    near = small[cols] & (np.linalg.norm(centroids[rows] - centroids[cols], axis=1) < near_distance)
    for c in range(3):
        d[:, c] += np.bincount(rows[near], weights=ff.values[near] * patch_emission[cols[near], c], minlength=ff.count)
    return small, d
