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

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import warp as wp

from .patches import Patches
from .raytrace import RAY_BLOCKED, RAY_ESCAPED, PatchGeometry, RayScene, front_of, patch_point
from .sampling import (
    SAMPLERS,
    SampledEmitters,
    cosine_direction,
    mis_coefficient,
    no_sampled_emitters,
    patch_sample,
)
from .settings import BakeSettings
from .sparse import EmitterHits, FormFactors
from .warp_setup import FORWARD_ONLY, RAYS_PER_LAUNCH, iter_row_ranges

wp.set_module_options(FORWARD_ONLY)

RAY_COVERED = -3  # started at a point buried under other geometry (e.g. floor under a block)
COVER_PROBE_TILT = 0.5  # cos of the probes' tilt from the normal (60 degrees)
COVER_PROBES = 5  # the normal and four tilted probes


@wp.struct
class EarlierRays:
    """An earlier bake's first queries (formfactors.TracedRays) as cast_patch_rays reads them."""

    row: wp.array(dtype=wp.int32)  # per patch of this bake: the earlier row drawing the same rays, or -1
    face: wp.array(dtype=wp.int32)  # per earlier ray: the earlier ray triangle met, or -1
    query: wp.array(dtype=wp.vec3)  # per earlier ray: (u, v, t) there
    normal: wp.array(dtype=wp.vec3)  # per earlier ray: that triangle's normal
    face_map: wp.array(dtype=wp.int32)  # per earlier ray triangle: the same triangle's row here, or -1
    added_lo: wp.array(dtype=wp.vec3)  # padded boxes of this surface's ray triangles the earlier one lacked
    added_hi: wp.array(dtype=wp.vec3)
    added: int  # how many


@wp.func
def segment_meets_box(origin: wp.vec3, d: wp.vec3, reach: float, lo: wp.vec3, hi: wp.vec3) -> bool:
    """Whether origin + s d, 0 <= s <= reach, meets the box lo .. hi (slabs)."""
    near = float(0.0)
    far = reach
    for axis in range(3):
        if wp.abs(d[axis]) < 1.0e-30:
            if origin[axis] < lo[axis] or origin[axis] > hi[axis]:
                far = -1.0
        else:
            a = (lo[axis] - origin[axis]) / d[axis]
            b = (hi[axis] - origin[axis]) / d[axis]
            near = wp.max(near, wp.min(a, b))
            far = wp.min(far, wp.max(a, b))
    return near <= far


@wp.func
def earlier_query(earlier: EarlierRays, e: int, origin: wp.vec3, d: wp.vec3, max_distance: float):
    """(whether earlier ray ``e``'s query is this surface's for the same ray, ray triangle met here or -1,
    (u, v, t), the triangle's normal). It is where the triangle it met (or none) is one of this surface's and
    the ray up to that hit (or max_distance) meets no added triangle's box: the BVH would return the same
    closest triangle, and (u, v, t) and the normal are that triangle's and the ray's alone."""
    before = earlier.face[e]
    at = earlier.query[e]
    face = int(-1)
    usable = True
    reach = max_distance
    if before >= 0:
        face = earlier.face_map[before]
        reach = at[2]
        if face < 0:
            usable = False
    k = int(0)
    while usable and k < earlier.added:
        if segment_meets_box(origin, d, reach, earlier.added_lo[k], earlier.added_hi[k]):
            usable = False
        k += 1
    return usable, face, at, earlier.normal[e]


@wp.kernel
def cast_patch_rays(
    geo: PatchGeometry,
    first_patch: int,
    rays_per_patch: int,
    seed: int,
    sampler: int,
    emitters: SampledEmitters,
    earlier: EarlierRays,
    keep: int,
    hit_patch: wp.array(dtype=wp.int32),
    emitter_coefficient: wp.array(dtype=float),
    emitter_geometry: wp.array(dtype=wp.vec2),
    kept_face: wp.array(dtype=wp.int32),
    kept_query: wp.array(dtype=wp.vec3),
    kept_normal: wp.array(dtype=wp.vec3),
):
    """``sampler``: the position of a name in sampling.SAMPLERS.

    ``earlier``: an earlier bake's first queries, standing for this bake's where they are this bake's
    (``earlier_query``). ``keep``: keep this bake's first queries (``kept_*``: the ray triangle met or -1,
    (u, v, t), the triangle's normal) per ray of the whole bake.
    """
    tid = wp.tid()
    local = tid // rays_per_patch
    i = first_patch + local
    sample = tid - local * rays_per_patch
    n = geo.normals[i]
    if wp.length_sq(n) == 0.0:
        hit_patch[tid] = RAY_BLOCKED
        if keep != 0:
            kept_face[i * rays_per_patch + sample] = -1
        return
    earlier_ray = int(-1)
    if earlier.row[i] >= 0:
        earlier_ray = earlier.row[i] * rays_per_patch + sample
    u = patch_sample(sampler, seed, geo.seed_keys[i], sample, rays_per_patch)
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
        direction = probe_direction(cast, d, n, t)
        face = int(-1)
        at = wp.vec3(0.0)
        face_normal = wp.vec3(0.0)
        queried = False
        if cast == 0 and earlier_ray >= 0:
            queried, face, at, face_normal = earlier_query(earlier, earlier_ray, origin, direction, geo.max_distance)
        if not queried:
            query = wp.mesh_query_ray(geo.mesh, origin, direction, geo.max_distance)
            if query.result:
                face = query.face
                at = wp.vec3(query.u, query.v, query.t)
                face_normal = query.normal
        if cast == 0 and keep != 0:
            kept_face[i * rays_per_patch + sample] = face
            kept_query[i * rays_per_patch + sample] = at
            kept_normal[i * rays_per_patch + sample] = face_normal
        found, found_at, found_normal = front_of(geo, direction, face, at[0], at[1], at[2], face_normal)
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
    scene: RayScene, patches: Patches, settings: BakeSettings, emitters=None, progress=None
) -> FormFactors:
    """Estimate F by ``settings.rays_per_patch`` cosine rays a patch, drawn by ``settings.sampler`` from
    ``settings.seed``.

    ``emitters`` (a SampledEmitters from warprad.direct) also collects the rays' MIS share of direct light;
    ``progress(fraction)`` is called as ranges of rows finish.
    """
    return trace_form_factors(scene, patches, settings, emitters, progress)[0]


@dataclass
class TracedRays:
    """Each cosine ray's first query of the ray surface in a bake (row i's rays at i x rays_per_patch ..):
    the ray triangle met (-1: none), Warp's (u, v) and the distance t there, the triangle's normal; with
    what a later bake needs to tell which of its rows draw the same rays on the same surface."""

    face: wp.array  # (n x rays_per_patch,) int32
    query: wp.array  # (n x rays_per_patch,) vec3 (u, v, t)
    normal: wp.array  # (n x rays_per_patch,) vec3
    patches: Patches
    rays_per_patch: int
    seed: int
    sampler: str
    member_cdf: np.ndarray  # RayScene.member_cdf: where a cluster's rays start, with its members
    centring: tuple  # RayScene.centre (bytes) and diagonal: the float32 coordinates and ray offset queried


def trace_form_factors(
    scene: RayScene, patches: Patches, settings: BakeSettings, emitters=None, progress=None, earlier=None, keep=False
):
    """(FormFactors as compute_form_factors gives them, TracedRays of this bake where ``keep``, else None).

    ``earlier``: an earlier bake's TracedRays, with the same rays a patch, seed and sampler and the same
    regions and centring. A row whose patch it holds too (``same_ray_rows``: the same rays) takes each ray's
    first query from it where that query is this surface's (kernel function ``earlier_query``: the triangle
    met is still a ray triangle, and no ray triangle added since lies near the ray before it), instead of
    from the BVH. That gives what tracing again gives, bit for bit (but where a ray meets two triangles at one
    distance, on a shared edge: either is the closest); cover probes are cast again.
    """
    emitters = emitters or no_sampled_emitters(scene.device)
    rays_per_patch, seed, sampler = settings.rays_per_patch, settings.seed, settings.sampler
    n = patches.count
    done = [0]
    centring = (scene.centre.tobytes(), scene.diagonal)
    dummy_int, dummy_vec3 = (wp.zeros(1, dtype=t, device=scene.device) for t in (wp.int32, wp.vec3))
    this_bake = (rays_per_patch, seed, sampler, centring)
    usable = (
        earlier is not None
        and (earlier.rays_per_patch, earlier.seed, earlier.sampler, earlier.centring) == this_bake
        and earlier.patches.ray_regions is patches.ray_regions
    )
    earlier_rays = _earlier_rays(earlier if usable else None, scene, patches, dummy_int, dummy_vec3)
    rays = n * rays_per_patch
    kept = (
        (
            wp.empty(rays, dtype=wp.int32, device=scene.device),
            wp.empty(rays, dtype=wp.vec3, device=scene.device),
            wp.empty(rays, dtype=wp.vec3, device=scene.device),
        )
        if keep
        else (dummy_int, dummy_vec3, dummy_vec3)
    )
    sampler_index = SAMPLERS.index(sampler)

    def run(lo, hi):
        result = _cast_range(scene, (lo, hi), rays_per_patch, seed, sampler_index, emitters, earlier_rays, keep, kept)
        done[0] += hi - lo
        if progress:
            progress(done[0] / n)
        return result

    rows = max(1, RAYS_PER_LAUNCH // rays_per_patch)
    ff = _assemble(iter_row_ranges(scene.device, __name__, n, rows, run), n, rays_per_patch)
    if emitters.light_samples <= 0:
        ff.emitter_hits = None
    traced = None
    if keep:
        traced = TracedRays(
            *kept,
            patches=patches,
            rays_per_patch=rays_per_patch,
            seed=seed,
            sampler=sampler,
            member_cdf=scene.member_cdf,
            centring=centring,
        )
    return ff, traced


def _earlier_rays(earlier, scene: RayScene, patches: Patches, dummy_int, dummy_vec3) -> EarlierRays:
    """The kernel's view of ``earlier`` (TracedRays of the same rays and centring, or None) for ``patches``:
    no row takes an earlier query where there is none, the ray triangles are unknown or too many were added."""
    view = EarlierRays()
    view.row = wp.array(np.full(patches.count, -1, dtype=np.int32), dtype=wp.int32, device=scene.device)
    view.face = view.face_map = dummy_int
    view.query = view.normal = view.added_lo = view.added_hi = dummy_vec3
    view.added = 0
    if earlier is None or earlier.patches.ray_triangles is None or patches.ray_triangles is None:
        return view
    change = _surface_change(earlier.patches.ray_triangles, patches.ray_triangles, scene)
    if change is None:
        return view
    face_map, added_lo, added_hi = change
    rows = same_ray_rows(earlier.patches, earlier.member_cdf, patches, scene.member_cdf)
    as_int32 = lambda a: wp.array(a.astype(np.int32), dtype=wp.int32, device=scene.device)  # noqa: E731
    view.row, view.face_map = as_int32(rows), as_int32(face_map)
    view.face, view.query, view.normal = earlier.face, earlier.query, earlier.normal
    if len(added_lo):
        view.added_lo = wp.array(added_lo.astype(np.float32), dtype=wp.vec3, device=scene.device)
        view.added_hi = wp.array(added_hi.astype(np.float32), dtype=wp.vec3, device=scene.device)
    view.added = len(added_lo)
    return view


# Rays re-use an earlier query only where at most this many ray triangles were added since (each such ray is
# tested against every added triangle's box), and where the surfaces differ in at most twice as many rows.
MAX_ADDED_RAY_TRIANGLES = 64


def _surface_change(before: np.ndarray, now: np.ndarray, scene: RayScene):
    """How the ray surface ``now`` (ray triangles, (m, 3, 3) float64) differs from ``before``: (per row of
    ``before`` the same triangle's row in ``now`` or -1, the lower and upper corners of the boxes of the rows of
    ``now`` that ``before`` lacks, in the RayScene's centred coordinates, padded), or None where the surfaces
    differ in row count or more than MAX_ADDED_RAY_TRIANGLES rows. A triangle is the same where its three
    corners are, in order (Warp's (u, v) refer to them). Only the rows that differ at their position are
    matched among themselves (a pilot's refinement reorders a few rows), so this costs a comparison of the two
    surfaces; a triangle held twice among them counts as removed and added."""
    if before is now:
        return np.arange(len(before)), np.zeros((0, 3)), np.zeros((0, 3))
    if before.shape != now.shape:
        return None
    moved = np.flatnonzero(np.any((before != now).reshape(len(now), 9), axis=1))
    if len(moved) > 2 * MAX_ADDED_RAY_TRIANGLES:
        return None
    face_map = np.arange(len(before))
    face_map[moved] = -1
    as_key = lambda a: np.ascontiguousarray(a.reshape(len(a), 9)).view(np.dtype((np.void, 9 * a.itemsize))).reshape(-1)  # noqa: E731
    distinct, inverse = np.unique(np.concatenate([as_key(before[moved]), as_key(now[moved])]), return_inverse=True)
    inverse = inverse.reshape(-1)
    in_before, in_now = inverse[: len(moved)], inverse[len(moved) :]
    once = (np.bincount(in_before, minlength=len(distinct)) == 1) & (np.bincount(in_now, minlength=len(distinct)) == 1)
    row_now = np.full(len(distinct), -1, dtype=np.int64)
    row_now[in_now] = moved
    face_map[moved] = np.where(once[in_before], row_now[in_before], -1)
    added = moved[~once[in_now]]
    if len(added) > MAX_ADDED_RAY_TRIANGLES:
        return None
    corners = now[added] - scene.centre
    # Padded well beyond float32 rounding of the centred coordinates: a ray that grazes an added triangle's
    # box is traced again, so the test only has to be conservative.
    pad = 1e-5 * scene.diagonal
    return face_map, corners.min(axis=1) - pad, corners.max(axis=1) + pad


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
        flat_a, flat_b = _csr_rows(a.member_start, old), _csr_rows(b.member_start, rows)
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


def _csr_rows(start, rows) -> np.ndarray:
    """The entries of CSR rows ``rows`` (``start``: (n + 1,) row starts), row after row."""
    length = start[rows + 1] - start[rows]
    first = np.repeat(start[rows] - np.concatenate([[0], np.cumsum(length)[:-1]]), length)
    return first + np.arange(int(length.sum()))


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


def _cast_range(
    scene: RayScene, bounds, rays_per_patch, seed, sampler: int, emitters, earlier, keep, kept
) -> RangeRays:
    lo, hi = bounds
    hits = wp.empty((hi - lo) * rays_per_patch, dtype=wp.int32, device=scene.device)
    coefficient = wp.zeros(hits.shape[0], dtype=float, device=scene.device)
    geometry = wp.zeros(hits.shape[0], dtype=wp.vec2, device=scene.device)
    wp.launch(
        cast_patch_rays,
        dim=hits.shape[0],
        inputs=[scene.geometry, lo, rays_per_patch, seed, sampler, emitters, earlier, int(keep)],
        outputs=[hits, coefficient, geometry, *kept],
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
