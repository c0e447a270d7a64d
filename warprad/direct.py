"""Direct light from small emitters by multiple importance sampling (MIS).

A hemisphere ray from a floor patch finds a small ceiling light only a few
times in 512, so the light it receives directly through F is noisy. For emitter
patches on *small* emitter faces (each below ``SMALL_EMITTER_FRACTION`` of the
scene's area), warprad instead estimates the direct incident radiance

    D_i = sum_{j small emitter} F_ij E_j

with two strategies combined by the power heuristic (Veach 1997): the
form-factor pass's cosine rays that hit those emitters (no extra rays), and
shadow rays to points sampled on the emitters in proportion to their power
(area x brightest channel); see ``sampling.mis_direct`` for the weights.
Far pairs get the low-noise emitter estimate, near pairs (where 1/r^2 blows
up) the bounded hemisphere one, with no distance threshold. The power
heuristic rather than the balance one, because the emitter estimate is nearly
noise-free far away (exactly so inside a sphere) and the balance heuristic
would still mix in the hemisphere rays' noise there. The solve is then only for the
rest: B = E_small + B', B' = E_other + rho (D + H_ext + F B'). Large emitters
(a glowing wall, the furnace) are sampled well by the hemisphere rays and
keep them.
"""

from dataclasses import dataclass

import numpy as np
import warp as wp

from .noise import variance_of_mean
from .raytrace import PatchGeometry, RayScene, patch_point
from .sampling import (
    DIRECT_LIGHT_STREAM,
    SAMPLERS,
    SampledEmitters,
    mis_direct,
    rotated_sample,
    sequence_rotation,
)
from .settings import BakeSettings
from .sparse import FormFactors
from .warp_setup import FORWARD_ONLY, RAYS_PER_LAUNCH, concatenated_row_ranges

wp.set_module_options(FORWARD_ONLY)

SMALL_EMITTER_FRACTION = 0.05


@wp.kernel
def sample_emitters(
    geo: PatchGeometry,
    em: SampledEmitters,
    emitters: wp.array(dtype=wp.int32),
    emitter_cdf: wp.array(dtype=float),
    seed: int,
    sampler: int,
    first: int,
    direct: wp.array(dtype=wp.vec3),
    direct_square: wp.array(dtype=wp.vec3),
):
    local = wp.tid()
    i = first + local
    n = geo.normals[i]
    total = wp.vec3(0.0)
    square = wp.vec3(0.0)
    if wp.length_sq(n) == 0.0:
        direct[local] = total
        direct_square[local] = square
        return
    count = emitters.shape[0]
    stream = seed + DIRECT_LIGHT_STREAM
    r1, r2, r3, r4 = sequence_rotation(stream, geo.seed_keys[i])
    for s_index in range(int(em.light_samples)):
        u = rotated_sample(sampler, r1, r2, r3, r4, stream ^ geo.seed_keys[i], s_index, int(em.light_samples))
        x, n, _tangent = patch_point(geo, i, u[0], u[1])
        # pick an emitter patch by power (binary search in the CDF)
        u3 = u[2]
        lo = int(0)
        hi = count - 1
        while lo < hi:
            mid = (lo + hi) // 2
            if emitter_cdf[mid] < u3:
                lo = mid + 1
            else:
                hi = mid
        j = emitters[lo]
        # a point on it, reusing u3's position within the chosen CDF bin
        previous = float(0.0)
        if lo > 0:
            previous = emitter_cdf[lo - 1]
        v = wp.clamp((u3 - previous) / wp.max(emitter_cdf[lo] - previous, 1.0e-12), 0.0, 1.0)
        y, n_j, _tangent_j = patch_point(geo, j, v, u[3])
        d = y - x
        r2_len = wp.dot(d, d)
        dist = wp.sqrt(r2_len)
        d = d / dist
        cos_i = wp.dot(n, d)
        cos_j = -wp.dot(n_j, d)
        if cos_i <= 0.0 or cos_j <= 0.0:
            continue
        # The shadow ray leaves the offset origin aimed at y itself and stops short of it: aimed along
        # d instead, parallel to x -> y, it meets the emitter's plane ray_offset / cos_i early, before
        # y, and near the emitter (or at grazing cos_i) it read the emitter as its own occluder.
        start = x + n * geo.ray_offset
        to_y = y - start
        reach = wp.length(to_y)
        if wp.mesh_query_ray_anyhit(geo.mesh, start, to_y / reach, reach * (1.0 - 1.0e-4)):
            continue
        sample = mis_direct(em, j, cos_i, cos_j, r2_len, True)
        total += sample
        square += wp.cw_mul(sample, sample)
    direct[local] = total
    direct_square[local] = square


@dataclass
class EmitterSampling:
    """The small emitters and the probability of each being sampled."""

    small: np.ndarray  # (n,) bool: patches whose emission is sampled
    emitters: np.ndarray  # (m,) int32 their indices
    probability: np.ndarray  # (m,) float64, by power
    kernel_view: SampledEmitters


def small_emitter_patches(scene, patches, patch_emission) -> np.ndarray:
    """Emitting patches whose face is small next to the scene (boolean mask)."""
    face_area = np.bincount(patches.face, weights=patches.area, minlength=scene.face_count)
    small_face = face_area < SMALL_EMITTER_FRACTION * patches.area.sum()
    return np.any(patch_emission > 0, axis=1) & small_face[patches.face] & (patches.area > 0)


def plan_emitter_sampling(scene, patches, patch_emission, light_samples: int, rays_per_patch: int, device) -> EmitterSampling | None:
    """What to sample, before the form-factor pass (its rays take their MIS share); None if nothing."""
    small = small_emitter_patches(scene, patches, patch_emission)
    if not small.any() or light_samples <= 0:
        return None
    emitters = np.flatnonzero(small)
    power = patches.area[emitters] * patch_emission[emitters].max(axis=1)
    probability = power / power.sum()
    area_pdf = np.zeros(patches.count)
    area_pdf[emitters] = probability / patches.area[emitters]
    em = SampledEmitters()
    em.area_pdf = wp.array(area_pdf.astype(np.float32), dtype=float, device=device)
    em.emission = wp.array(np.where(small[:, None], patch_emission, 0).astype(np.float32), dtype=wp.vec3, device=device)
    em.light_samples, em.hemisphere_rays = float(light_samples), float(rays_per_patch)
    return EmitterSampling(small, emitters.astype(np.int32), probability, em)


def direct_incident(plan: EmitterSampling, ff: FormFactors, ray_scene: RayScene, settings: BakeSettings):
    """((n, 3) direct incident radiance D from the small emitters, both MIS strategies, per visible area;
    (n, 3) the variance of its estimate, radiance^2).

    Each strategy's estimate is a sum of n independent samples Y: n^2 times the
    variance of their mean (noise.variance_of_mean).
    """
    dev, seed, sampler = ray_scene.device, settings.seed, settings.sampler
    emitters = wp.array(plan.emitters, device=dev)
    cdf = wp.array(np.cumsum(plan.probability).astype(np.float32), device=dev)

    def sample(lo, hi):
        direct, square = wp.zeros(hi - lo, dtype=wp.vec3, device=dev), wp.zeros(hi - lo, dtype=wp.vec3, device=dev)
        inputs = [ray_scene.geometry, plan.kernel_view, emitters, cdf, int(seed), SAMPLERS.index(sampler), lo]
        wp.launch(sample_emitters, dim=hi - lo, inputs=inputs, outputs=[direct, square], device=dev)
        return direct.numpy(), square.numpy()

    rows = max(1, RAYS_PER_LAUNCH // max(1, int(plan.kernel_view.light_samples)))
    light, light_square = (part.astype(np.float64) for part in concatenated_row_ranges(dev, __name__, ff.count, rows, sample))
    variance = (_sum_variance(light, light_square, plan.kernel_view.light_samples)
                + _sum_variance(ff.emitter_share, ff.emitter_share_square, plan.kernel_view.hemisphere_rays))
    # Buried points' rays all meet back faces: rescale to the visible part, as F is.
    visible = 1.0 - ff.covered.astype(np.float64) if ff.covered is not None else np.ones(ff.count)
    seen, part = (visible > 0)[:, None], np.maximum(visible, 1e-12)[:, None]
    return (light + ff.emitter_share) / part * seen, variance / part**2 * seen


def _sum_variance(total, square, samples):
    """Variance of a sum of ``samples`` independent terms, from their sum and their sum of squares."""
    n = float(samples)
    return n * n * variance_of_mean(total / n, square / n, n)
