"""Form factors by cosine-weighted ray casting from each patch (Monte Carlo / QMC).

For patch i, ``rays_per_patch`` rays start at points spread over the patch and
leave in cosine-distributed directions; F_ij is the fraction of them whose
closest hit is the front of patch j. This estimates

    F_ij = 1/A_i  int_Ai int_Aj  cos(t_i) cos(t_j) / (pi r^2)  V dA_j dA_i

without evaluating the 1/r^2 kernel, so it stays finite for patches that share
an edge, each row sums to <= 1 (= 1 in a closed scene, less what leaks), and it
converges to the analytic value as rays grow. The 4-D sample (point on the
patch, direction) is a scrambled low-discrepancy sequence (warprad.sampling)
seeded from ``seed`` and the patch's identity (prim path, triangle,
sub-triangle), so results are deterministic per seed and converge faster than
independent random rays. Rays that hit a back face are
counted as blocked (absorbed behind the surface) unless the patch is double
sided, when its back-to-back twin receives them. A blocked ray whose origin is
buried (its normal and four 60-degree probes all meet back faces too, as
under a block standing on the floor) is "covered": it is left out, so F is
estimated over the patch's visible part only and a partly covered patch does
not pass a diluted radiosity on to what sees it. Rays that hit nothing are
escaped; neither is stored. Storage is CSR: only pairs that exchanged a ray.

When warprad.direct samples small emitters, the same hemisphere rays also
give their multiple-importance-sampling share of the direct light (see
``sampling.mis_coefficient``), so the hemisphere half of that estimate costs no
extra rays. Each such ray's coefficient is kept (``sparse.EmitterHits``) without the
emitter's radiance, so the estimate stays linear in it.
"""

from typing import NamedTuple

import numpy as np
import warp as wp

from .patches import Patches
from .raytrace import RAY_BLOCKED, RAY_ESCAPED, PatchGeometry, RayScene, front_hit, patch_point, row_patch
from .sampling import (
    SAMPLERS,
    SampledEmitters,
    cosine_direction,
    mis_coefficient,
    no_sampled_emitters,
    patch_sample,
)
from .settings import BakeSettings
from .sparse import EmitterHits, FormFactors, csr_entries
from .warp_setup import FORWARD_ONLY, RAYS_PER_LAUNCH, iter_row_ranges, row_list

wp.set_module_options(FORWARD_ONLY)

RAY_COVERED = -3  # started at a point buried under other geometry (e.g. floor under a block)
COVER_PROBE_TILT = 0.5  # cos of the probes' tilt from the normal (60 degrees)
COVER_PROBES = 5  # the normal and four tilted probes


@wp.kernel
def cast_patch_rays(
    geo: PatchGeometry,
    first_patch: int,
    rays_per_patch: int,
    seed: int,
    sampler: int,
    emitters: SampledEmitters,
    rows: wp.array(dtype=wp.int32),
    hit_patch: wp.array(dtype=wp.int32),
    emitter_coefficient: wp.array(dtype=float),
    emitter_geometry: wp.array(dtype=wp.vec2),
):
    """``sampler``: the position of a name in sampling.SAMPLERS. ``rows``: the patch of each row of the launch
    (empty: row i is patch i)."""
    tid = wp.tid()
    local = tid // rays_per_patch
    i = row_patch(rows, first_patch + local)
    n = geo.normals[i]
    if wp.length_sq(n) == 0.0:
        hit_patch[tid] = RAY_BLOCKED
        return
    u = patch_sample(sampler, seed, geo.seed_keys[i], tid - local * rays_per_patch, rays_per_patch)
    p, n, t = patch_point(geo, i, u[0], u[1])
    d = cosine_direction(u[2], u[3], n, t, wp.cross(n, t))
    origin = p + n * geo.ray_offset
    hit = RAY_BLOCKED
    distance = float(0.0)
    hit_normal = wp.vec3(0.0)
    # The ray (cast 0), then while everything met is a back face the cover probes
    # (1-5). One call site, because Warp inlines the ray query at each: probes in a
    # function of their own (an unrolled range() loop) make the module compile slower.
    cast = int(0)
    while cast <= COVER_PROBES:
        found, found_at, found_normal = front_hit(geo, origin, probe_direction(cast, d, n, t))
        if cast == 0:
            hit = found
            distance = found_at
            hit_normal = found_normal
        if found != RAY_BLOCKED:
            break
        cast += 1
    if cast > COVER_PROBES:
        hit = RAY_COVERED
    if hit >= 0 and emitters.light_samples > 0.0:
        if emitters.area_pdf[hit] > 0.0:
            cos_hit = -wp.dot(d, hit_normal)
            emitter_coefficient[tid] = mis_coefficient(emitters, hit, wp.dot(d, n), cos_hit, distance * distance, False)
            emitter_geometry[tid] = wp.vec2(wp.dot(d, n) * cos_hit, distance * distance)
    hit_patch[tid] = hit


@wp.func
def probe_direction(cast: int, ray: wp.vec3, n: wp.vec3, t: wp.vec3) -> wp.vec3:
    """Cast 0 is the ray; the cover probes are the normal (1) and four 60-degree tilts (2-5)."""
    if cast == 0:
        return ray
    if cast == 1:
        return n
    side = t
    if cast == 3:
        side = wp.cross(n, t)
    elif cast == 4:
        side = -t
    elif cast == 5:
        side = -wp.cross(n, t)
    return COVER_PROBE_TILT * n + wp.sqrt(1.0 - COVER_PROBE_TILT * COVER_PROBE_TILT) * side


def compute_form_factors(
    scene: RayScene, patches: Patches, settings: BakeSettings, emitters=None, progress=None, rows=None
) -> FormFactors:
    """Estimate F by ``settings.rays_per_patch`` cosine rays a patch, drawn by ``settings.sampler`` from
    ``settings.seed``.

    ``emitters`` (a SampledEmitters from warprad.direct) also collects the rays' MIS share of direct light;
    ``progress(fraction)`` is called as ranges of rows finish. ``rows``: trace only these patches (ascending):
    row r of the result (and of its emitter hits) is then patch rows[r], each with the rays it draws in a
    full trace; the columns are the patches.
    """
    emitters = emitters or no_sampled_emitters(scene.device)
    rays_per_patch, seed, sampler = settings.rays_per_patch, settings.seed, settings.sampler
    n = patches.count if rows is None else len(rows)
    launch_rows = row_list(rows, scene.device)
    done = [0]

    def run(lo, hi):
        result = _cast_range(scene, (lo, hi), rays_per_patch, seed, SAMPLERS.index(sampler), emitters, launch_rows)
        done[0] += hi - lo
        if progress:
            progress(done[0] / n)
        return result

    rows_per_launch = max(1, RAYS_PER_LAUNCH // rays_per_patch)
    ff = _assemble(iter_row_ranges(scene.device, __name__, n, rows_per_launch, run), n, rays_per_patch)
    if emitters.light_samples <= 0:
        ff.emitter_hits = None
    return ff


def same_ray_rows(earlier: Patches, earlier_cdf, patches: Patches, cdf) -> np.ndarray:
    """(n,) int64: for each patch of ``patches``, the row of ``earlier`` whose patch draws the same rays (the
    same seed key, corner positions, normal and, for a cluster, the same source members in the same order with
    the same area CDF ``earlier_cdf`` / ``cdf``, RayScene.member_cdf: kernel cast_patch_rays and
    raytrace.patch_point read nothing else of a patch), -1 where none does."""
    out = np.full(patches.count, -1, dtype=np.int64)
    if earlier.count == 0 or patches.count == 0:
        return out
    keys, order = np.unique(earlier.seed_key, return_index=True)
    counts = np.bincount(np.searchsorted(keys, earlier.seed_key), minlength=len(keys))
    at = np.minimum(np.searchsorted(keys, patches.seed_key), len(keys) - 1)
    rows = np.flatnonzero((keys[at] == patches.seed_key) & (counts[at] == 1))  # a key the earlier rows hold once
    old = order[at[rows]]
    same = np.all(earlier.normal[old] == patches.normal[rows], axis=1) & np.all(
        earlier.vertices[earlier.corners[old]] == patches.vertices[patches.corners[rows]], axis=(1, 2)
    )
    same &= _members_of(earlier, old) == _members_of(patches, rows)
    rows, old = rows[same], old[same]
    if earlier.clusters is not None and patches.clusters is not None:
        a, b = earlier.clusters, patches.clusters
        flat_a, flat_b = csr_entries(a.member_start, old), csr_entries(b.member_start, rows)
        differs = (a.member_source_triangle[flat_a] != b.member_source_triangle[flat_b]) | (
            earlier_cdf[flat_a] != cdf[flat_b]
        )
        owner = np.repeat(np.arange(len(rows)), np.diff(a.member_start)[old])
        kept = np.bincount(owner[differs], minlength=len(rows)) == 0
        rows, old = rows[kept], old[kept]
    out[rows] = old
    return out


def _members_of(patches: Patches, rows) -> np.ndarray:
    """(len(rows),) source members of each patch (0 for a plain patch)."""
    if patches.clusters is None:
        return np.zeros(len(rows), dtype=np.int64)
    return np.diff(patches.clusters.member_start)[rows]


class RangeRays(NamedTuple):
    """What one range of rows' rays give: its links, and per row the fractions and the MIS share."""

    links_per_row: np.ndarray
    columns: np.ndarray
    values: np.ndarray
    escaped: np.ndarray
    blocked: np.ndarray
    covered: np.ndarray
    # The rays that met a sampled emitter: their row (global), the emitter patch, the MIS coefficient,
    # cos_i cos_j and the squared distance.
    emitter_row: np.ndarray
    emitter_patch: np.ndarray
    emitter_coefficient: np.ndarray
    emitter_geometry: np.ndarray


def _cast_range(scene: RayScene, bounds, rays_per_patch, seed, sampler: int, emitters, rows) -> RangeRays:
    lo, hi = bounds
    hits = wp.empty((hi - lo) * rays_per_patch, dtype=wp.int32, device=scene.device)
    coefficient = wp.zeros(hits.shape[0], dtype=float, device=scene.device)
    geometry = wp.zeros(hits.shape[0], dtype=wp.vec2, device=scene.device)
    wp.launch(
        cast_patch_rays,
        dim=hits.shape[0],
        inputs=[scene.geometry, lo, rays_per_patch, seed, sampler, emitters, rows],
        outputs=[hits, coefficient, geometry],
        device=scene.device,
    )
    hits = hits.numpy().reshape(hi - lo, rays_per_patch)
    covered = (hits == RAY_COVERED).sum(axis=1)
    uncovered = np.maximum(rays_per_patch - covered, 1)  # rays from the patch's visible part
    escaped = (hits == RAY_ESCAPED).sum(axis=1) / uncovered
    blocked = (hits == RAY_BLOCKED).sum(axis=1) / uncovered
    # Sorted, a row's hits are runs of one patch each (misses, negative, come first): its links.
    ordered = np.sort(hits, axis=1)
    first = np.ones(ordered.shape, dtype=bool)
    first[:, 1:] = ordered[:, 1:] != ordered[:, :-1]
    first &= ordered >= 0
    row, start = np.nonzero(first)
    flat = row * rays_per_patch + start
    ends = np.minimum(
        np.append(flat[1:], ordered.size), (row + 1) * rays_per_patch
    )  # a run ends at the next or at its row's end
    counts = ends - flat
    cols = ordered.reshape(-1)[flat]
    values = (counts / uncovered[row]).astype(np.float32)
    links_per_row = np.bincount(row, minlength=hi - lo)
    coefficient = coefficient.numpy()
    met = np.flatnonzero(coefficient > 0)
    return RangeRays(
        links_per_row,
        cols,
        values,
        escaped,
        blocked,
        covered / rays_per_patch,
        lo + met // rays_per_patch,
        hits.reshape(-1)[met],
        coefficient[met],
        geometry.numpy()[met],
    )


def _assemble(parts, n, rays_per_patch) -> FormFactors:
    """FormFactors (with the rays' emitter hits) from the ranges' outputs, each range's links
    copied into place as it arrives and then freed.

    The link arrays are reserved at one link per ray, the most there can be, and
    only the part written is ever touched, so the links are held once (a
    concatenation at the end would hold them twice, and touch a second copy).
    """
    indices, values = np.empty(n * rays_per_patch, dtype=np.int32), np.empty(n * rays_per_patch, dtype=np.float32)
    per_row = {
        field: []
        for field in (
            "links_per_row",
            "escaped",
            "blocked",
            "covered",
            "emitter_row",
            "emitter_patch",
            "emitter_coefficient",
            "emitter_geometry",
        )
    }
    nnz = 0
    for part in parts:
        links = len(part.columns)
        indices[nnz : nnz + links], values[nnz : nnz + links] = part.columns, part.values
        nnz += links
        for field, rows in per_row.items():
            rows.append(getattr(part, field))
    join = lambda field, dtype: (
        np.concatenate(per_row[field]).astype(dtype, copy=False) if per_row[field] else np.zeros(0, dtype)
    )  # noqa: E731
    ff = FormFactors(
        indptr=np.concatenate([[0], np.cumsum(join("links_per_row", np.int64))]).astype(np.int64),
        indices=indices[:nnz],
        values=values[:nnz],
        escaped=join("escaped", np.float32),
        blocked=join("blocked", np.float32),
        rays_per_patch=rays_per_patch,
        rays_cast=n * rays_per_patch,
        covered=join("covered", np.float32),
        emitter_hits=EmitterHits(
            join("emitter_row", np.int64),
            join("emitter_patch", np.int32),
            join("emitter_coefficient", np.float32),
            join("emitter_geometry", np.float32).reshape(-1, 2),
        ),
    )
    return ff
