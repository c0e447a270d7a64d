"""Direct light from small emitters by multiple importance sampling (MIS).

A hemisphere ray from a floor patch finds a small ceiling light only a few
times in 512, so the light it receives directly through F is noisy. For emitter
patches on *small* emitter faces (each below ``SMALL_EMITTER_FRACTION`` of the
scene's area), warprad instead estimates the direct incident radiance

    D_i = sum_{j small emitter} F_ij E_j

with two strategies combined by the power heuristic (Veach 1997): the
form-factor pass's cosine rays that hit those emitters (no extra rays), and
shadow rays to points sampled on the emitters in proportion to their power
(area x brightest channel); see ``sampling.mis_coefficient`` for the weights.
Far pairs get the low-noise emitter estimate, near pairs (where 1/r^2 blows
up) the bounded hemisphere one, with no distance threshold. The power
heuristic rather than the balance one, because the emitter estimate is nearly
noise-free far away (exactly so inside a sphere) and the balance heuristic
would still mix in the hemisphere rays' noise there. The solve is then only for the
rest: B = E_small + B', B' = E_other + rho (D + H_ext + F B'). Large emitters
(a glowing wall, the furnace) are sampled well by the hemisphere rays and
keep them.

The estimate is kept linear in the emitters' radiance: every sample's weight
per unit radiance (``sampling.mis_coefficient``) is summed per receiving patch
and *emitter group* (patches whose radiance is always equal: a UsdLux light, one
untextured face, else one patch), so D_i = sum_g C_ig E_g, and so is its
variance from sums of squared weights. The sampling itself (which emitter a
sample picks, the MIS weights) depends on the emitters' relative power
(area x brightest channel), fixed by ``plan_emitter_sampling``.
"""

from dataclasses import dataclass

import numpy as np
import warp as wp

from .noise import variance_of_mean
from .raytrace import PatchGeometry, RayScene, patch_point, row_patch
from .sampling import (
    DIRECT_LIGHT_STREAM,
    SAMPLERS,
    SampledEmitters,
    mis_coefficient,
    rotated_sample,
    sequence_rotation,
)
from .settings import BakeSettings
from .sparse import EmitterHits, FormFactors
from .warp_setup import FORWARD_ONLY, RAYS_PER_LAUNCH, over_row_ranges, row_list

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
    rows: wp.array(dtype=wp.int32),
    sample_patch: wp.array(dtype=wp.int32),
    sample_coefficient: wp.array(dtype=float),
):
    """Per shadow sample (row-major, light_samples per patch): the emitter patch met (-1: none)
    and its MIS weight per unit radiance (sampling.mis_coefficient)."""
    local = wp.tid()
    i = row_patch(rows, first + local)
    n = geo.normals[i]
    samples = int(em.light_samples)
    for s_index in range(samples):
        sample_patch[local * samples + s_index] = -1
    if wp.length_sq(n) == 0.0:
        return
    count = emitters.shape[0]
    stream = seed + DIRECT_LIGHT_STREAM
    r1, r2, r3, r4 = sequence_rotation(stream, geo.seed_keys[i])
    for s_index in range(samples):
        u = rotated_sample(sampler, r1, r2, r3, r4, stream ^ geo.seed_keys[i], s_index, samples)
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
        sample_patch[local * samples + s_index] = j
        sample_coefficient[local * samples + s_index] = mis_coefficient(em, j, cos_i, cos_j, r2_len, True)


@dataclass
class EmitterSampling:
    """The small emitters, the probability of each being sampled and the groups their radiance comes in."""

    small: np.ndarray  # (n,) bool: patches whose emission is sampled
    emitters: np.ndarray  # (m,) int32 their indices
    probability: np.ndarray  # (m,) float64, by power
    kernel_view: SampledEmitters
    group: np.ndarray  # (n,) int32 the emitter group of each sampled patch, -1 elsewhere
    group_count: int
    area_pdf: np.ndarray  # (n,) float32 what kernel_view.area_pdf holds
    cdf: np.ndarray  # (m,) float32 the emitters' cumulative probability, as the kernel searches it


@dataclass
class DirectCoefficients:
    """D_i = sum_g C_ig E_g in CSR over receiving patches i and emitter groups g (C dimensionless).

    Per (i, g), the sums over the MIS samples of each strategy of their weight
    per unit radiance and of its square: what the direct light and its
    variance are made of whatever the groups' radiance.
    """

    indptr: np.ndarray  # (n + 1,) int64
    group: np.ndarray  # (k,) int32
    light: np.ndarray  # (k,) float64 emitter samples: sum of weights
    light_square: np.ndarray  # (k,) float64 sum of squared weights
    hemisphere: np.ndarray  # (k,) float64 hemisphere rays: sum of weights
    hemisphere_square: np.ndarray  # (k,) float64
    light_samples: int
    hemisphere_rays: int


def small_emitter_patches(scene, patches, patch_emission) -> np.ndarray:
    """Emitting patches whose face is small next to the scene (boolean mask)."""
    face_area = np.bincount(patches.face, weights=patches.area, minlength=scene.face_count)
    small_face = face_area < SMALL_EMITTER_FRACTION * patches.area.sum()
    return np.any(patch_emission > 0, axis=1) & small_face[patches.face] & (patches.area > 0)


def emitter_groups(scene, patches, small) -> tuple[np.ndarray, int]:
    """((n,) group per sampled patch, -1 elsewhere; group count): patches whose radiance is always equal.

    A UsdLux light's faces share one radiance, an untextured face has one; a
    patch of a face with an emission texture is a group of its own.
    """
    owner = np.full(scene.face_count, -1, dtype=np.int64)  # a light's faces: the light's first face
    for mesh in scene.meshes:
        if mesh.output == "light":
            owner[mesh.first_face : mesh.first_face + mesh.face_count] = mesh.first_face
    textured = np.zeros(scene.face_count, dtype=bool)
    for kind, faces, _ in scene.textures:
        if kind == "emission":
            textured[faces] = True
    sampled = np.flatnonzero(small)
    face = patches.face[sampled]
    identity = np.where(textured[face], scene.face_count + sampled, np.where(owner[face] >= 0, owner[face], face))
    _, group = np.unique(identity, return_inverse=True)
    groups = np.full(patches.count, -1, dtype=np.int32)
    groups[sampled] = group
    return groups, int(group.max()) + 1 if group.size else 0


def plan_emitter_sampling(
    scene, patches, patch_emission, light_samples: int, rays_per_patch: int, device
) -> EmitterSampling | None:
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
    area_pdf = area_pdf.astype(np.float32)
    em.area_pdf = wp.array(area_pdf, dtype=float, device=device)
    em.light_samples, em.hemisphere_rays = float(light_samples), float(rays_per_patch)
    group, group_count = emitter_groups(scene, patches, small)
    return EmitterSampling(
        small,
        emitters.astype(np.int32),
        probability,
        em,
        group,
        group_count,
        area_pdf,
        np.cumsum(probability).astype(np.float32),
    )


def group_radiance(plan_group, group_count: int, patch_emission) -> np.ndarray:
    """(G, 3) each emitter group's radiance (its patches all have the same)."""
    radiance = np.zeros((group_count, 3))
    sampled = np.flatnonzero(plan_group >= 0)
    radiance[plan_group[sampled]] = patch_emission[sampled]
    return radiance


def direct_coefficients(
    plan: EmitterSampling, ff: FormFactors, ray_scene: RayScene, settings: BakeSettings, rows=None
) -> DirectCoefficients:
    """The MIS samples of both strategies summed per receiving patch and emitter group: shadow rays to
    points sampled on the emitters (cast here), and the form-factor pass's hemisphere rays that met them.
    ``rows``: the patches of ``ff``'s rows where it holds only those (formfactors.compute_form_factors' rows);
    the coefficients' row r is then patch rows[r]."""
    dev, seed, sampler = ray_scene.device, settings.seed, settings.sampler
    emitters = wp.array(plan.emitters, device=dev)
    cdf = wp.array(plan.cdf, device=dev)
    samples = int(plan.kernel_view.light_samples)
    groups = plan.group_count
    launch_rows = row_list(rows, dev)

    def sample(lo, hi):
        patch = wp.empty((hi - lo) * samples, dtype=wp.int32, device=dev)
        coefficient = wp.zeros((hi - lo) * samples, dtype=float, device=dev)
        inputs = [ray_scene.geometry, plan.kernel_view, emitters, cdf, int(seed), SAMPLERS.index(sampler), lo]
        inputs.append(launch_rows)
        wp.launch(sample_emitters, dim=hi - lo, inputs=inputs, outputs=[patch, coefficient], device=dev)
        patch, coefficient = patch.numpy(), coefficient.numpy()
        met = np.flatnonzero(patch >= 0)
        return _per_group(lo + met // samples, plan.group[patch[met]], coefficient[met].astype(np.float64), groups)

    rows = max(1, RAYS_PER_LAUNCH // max(1, samples))
    parts = over_row_ranges(dev, __name__, ff.count, rows, sample)
    light = [np.concatenate([p[k] for p in parts]) for k in range(4)]
    none = EmitterHits(
        np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros(0, np.float32), np.zeros((0, 2), np.float32)
    )
    hits = ff.emitter_hits if ff.emitter_hits is not None else none
    hemisphere = _per_group(hits.row, plan.group[hits.patch], hits.coefficient.astype(np.float64), groups)
    key = np.concatenate([light[0], hemisphere[0]])
    unique, slot = np.unique(key, return_inverse=True)
    sums = np.zeros((4, unique.size))
    sums[0, slot[: light[0].size]], sums[1, slot[: light[0].size]] = light[2], light[3]
    sums[2, slot[light[0].size :]], sums[3, slot[light[0].size :]] = hemisphere[2], hemisphere[3]
    row = unique // max(groups, 1)
    indptr = np.concatenate([[0], np.cumsum(np.bincount(row, minlength=ff.count))]).astype(np.int64)
    group = (unique % max(groups, 1)).astype(np.int32)
    return DirectCoefficients(indptr, group, *sums, samples, int(plan.kernel_view.hemisphere_rays))


def hemisphere_share(ff: FormFactors, patch_emission) -> np.ndarray:
    """(n, 3) the sum over each patch's hemisphere rays of their MIS share of the small emitters' direct light
    (radiance; before the rescaling to the patch's visible part), for the emission ``patch_emission``."""
    hits = ff.emitter_hits
    if hits is None:
        return np.zeros((ff.count, 3))
    weights = hits.coefficient.astype(np.float64)[:, None] * np.asarray(patch_emission, dtype=np.float64)[hits.patch]
    return np.stack([np.bincount(hits.row, weights=weights[:, c], minlength=ff.count) for c in range(3)], axis=1)


def reweighted_hits(plan: EmitterSampling, hits: EmitterHits) -> EmitterHits:
    """``hits`` with their MIS coefficients for ``plan``'s sampling probabilities: sampling.mis_coefficient
    from each ray's stored cos_i cos_j and r^2 (in float64, rounded to float32 as the kernel stores it)."""
    em = plan.kernel_view
    cosines, r2 = hits.geometry[:, 0].astype(np.float64), hits.geometry[:, 1].astype(np.float64)
    a = em.hemisphere_rays * cosines
    b = em.light_samples * np.pi * plan.area_pdf[hits.patch].astype(np.float64) * r2
    return hits._replace(coefficient=(cosines * a / (a * a + b * b)).astype(np.float32))


def _per_group(row, group, coefficient, groups: int):
    """(key = row x groups + group, sorted and unique; row; sum of coefficients; sum of squares) of the samples."""
    key = row.astype(np.int64) * max(groups, 1) + group
    if np.all(key[1:] >= key[:-1]):  # one group, or rows of one group each: runs already in order
        starts = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]])) if key.size else np.zeros(0, np.int64)
        unique = key[starts]
        sums = np.add.reduceat(coefficient, starts) if key.size else np.zeros(0)
        squares = np.add.reduceat(coefficient * coefficient, starts) if key.size else np.zeros(0)
        return unique, unique // max(groups, 1), sums, squares
    unique, slot = np.unique(key, return_inverse=True)
    return (
        unique,
        unique // max(groups, 1),
        np.bincount(slot, weights=coefficient, minlength=unique.size),
        np.bincount(slot, weights=coefficient * coefficient, minlength=unique.size),
    )


def direct_incident(coefficients: DirectCoefficients, radiance, covered):
    """((n, 3) direct incident radiance D from the small emitters, both MIS strategies, per visible area;
    (n, 3) the variance of its estimate, radiance^2), for the emitter groups' (G, 3) ``radiance``.

    Each strategy's estimate is a sum of n independent samples Y: n^2 times the
    variance of their mean (noise.variance_of_mean).
    """
    c = coefficients
    n = len(c.indptr) - 1
    row = np.repeat(np.arange(n), np.diff(c.indptr))
    e = np.asarray(radiance, dtype=np.float64)[c.group]

    def per_row(weights):
        return np.stack([np.bincount(row, weights=weights[:, k], minlength=n) for k in range(3)], axis=1)

    light, light_square = per_row(c.light[:, None] * e), per_row(c.light_square[:, None] * e * e)
    share, share_square = per_row(c.hemisphere[:, None] * e), per_row(c.hemisphere_square[:, None] * e * e)
    variance = _sum_variance(light, light_square, c.light_samples) + _sum_variance(
        share, share_square, c.hemisphere_rays
    )
    # Buried points' rays all meet back faces: rescale to the visible part, as F is.
    visible = 1.0 - covered.astype(np.float64) if covered is not None else np.ones(n)
    seen, part = (visible > 0)[:, None], np.maximum(visible, 1e-12)[:, None]
    return (light + share) / part * seen, variance / part**2 * seen


def _sum_variance(total, square, samples):
    """Variance of a sum of ``samples`` independent terms, from their sum and their sum of squares."""
    n = float(samples)
    return n * n * variance_of_mean(total / n, square / n, n)
