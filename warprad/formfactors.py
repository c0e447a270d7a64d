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
extra rays. Each such ray's coefficient is kept (``EmitterHits``) without the
emitter's radiance, so the estimate stays linear in it.
"""

from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
import warp as wp

from .patches import Patches, ray_surface
from .sampling import SAMPLERS, SampledEmitters, cosine_direction, mis_coefficient, no_sampled_emitters, patch_sample, point_on_triangle
from .warp_setup import FORWARD_ONLY, init_warp, iter_row_ranges

wp.set_module_options(FORWARD_ONLY)

RAY_ESCAPED = -1
RAY_BLOCKED = -2
RAY_COVERED = -3  # started at a point buried under other geometry (e.g. floor under a block)
COVER_PROBE_TILT = 0.5  # cos of the probes' tilt from the normal (60 degrees)
COVER_PROBES = 5  # the normal and four tilted probes
# Rays per kernel launch: small enough that the launches balance across the CPU threads
# (3 launches on 2 cores left one idle a third of the time), large next to the ~30 us launch cost.
RAYS_PER_LAUNCH = 1 << 18
# Triangles per BVH leaf: Warp's default. 2 cast the form-factor rays 6-9 % faster on the
# bundled box, the Cornell grid and a 56 k-patch box (closest-hit on the box's ray surface
# +21 %), but it changes which of two coplanar overlapping faces a ray meets first, and
# the energy imbalance of a decal lying on a floor went from 0.57 % to 1.47 %.
BVH_LEAF_SIZE = 4
ROW_SUM_BLOCK_LINKS = 1 << 20  # links per block of FormFactors.row_sums: an 8 MB float64 temporary


class EmitterHits(NamedTuple):
    """The hemisphere rays that met a sampled emitter patch: one entry per ray, in row order."""

    row: np.ndarray  # (h,) int64 the patch that cast the ray
    patch: np.ndarray  # (h,) int32 the emitter patch it met
    coefficient: np.ndarray  # (h,) float32 its MIS share of direct light per unit emitter radiance (mis_coefficient)


@dataclass
class FormFactors:
    """Sparse F in CSR: row i holds F_ij for the patches j that patch i sees."""

    indptr: np.ndarray  # (n + 1,) int64
    indices: np.ndarray  # (nnz,) int32
    values: np.ndarray  # (nnz,) float32, fraction of row i's rays landing on j
    escaped: np.ndarray  # (n,) float32 fraction of rays that hit nothing
    blocked: np.ndarray  # (n,) float32 fraction of rays that hit a back face
    rays_per_patch: int
    rays_cast: int
    # Fraction of each patch buried under other geometry (rays from there all met
    # back faces, as do normal and tilted probes): F, escaped and blocked are per
    # ray from the visible part, which is what other patches see.
    covered: np.ndarray | None = None  # (n,) float32
    # The hemisphere rays' MIS shares of direct light from sampled emitters
    # (warprad.direct sums them per emitter); None when no emitter is sampled.
    emitter_hits: EmitterHits | None = None
    # Row mass of the links dropped below a link threshold (drop_small_links); None if none.
    dropped: np.ndarray | None = None  # (n,) float64
    # Rows given their analytic (contour-integral) values by warprad.viewfactors; None if none.
    analytic: np.ndarray | None = None  # (n,) bool

    @property
    def count(self) -> int:
        return len(self.indptr) - 1

    @property
    def nnz(self) -> int:
        return int(self.indptr[-1])

    def row_sums(self) -> np.ndarray:
        """sum_j F_ij per row, accumulated in float64 a block of rows at a time.

        Casting all of F to float64 at once took 1.2 s at 30 M links on this
        machine, nearly all of it the first touch of the 240 MB temporary.
        """
        sums = np.zeros(self.count)
        filled = np.diff(self.indptr) > 0  # reduceat reads an empty row as its next element
        row = 0
        while row < self.count:
            end = int(np.searchsorted(self.indptr, self.indptr[row] + ROW_SUM_BLOCK_LINKS, side="right")) - 1
            end = min(max(end, row + 1), self.count)
            lo, hi = self.indptr[row], self.indptr[end]
            rows = np.flatnonzero(filled[row:end]) + row
            if rows.size:
                sums[rows] = np.add.reduceat(self.values[lo:hi].astype(np.float64), self.indptr[rows] - lo)
            row = end
        return sums

    def to_scipy(self):
        import scipy.sparse

        return scipy.sparse.csr_matrix((self.values, self.indices, self.indptr), shape=(self.count, self.count))


@wp.struct
class SparseRows:
    """A CSR matrix (F, or a part of it) as the kernels read it; int32 row starts: nnz < 2^31."""

    indptr: wp.array(dtype=wp.int32)
    indices: wp.array(dtype=wp.int32)
    values: wp.array(dtype=wp.float32)


def sparse_rows(indptr, indices, values, device) -> SparseRows:
    """The kernels' view of a CSR matrix. On the CPU it aliases the NumPy arrays where
    their dtypes already match: no second copy of the links (at 81,832 patches the
    bake's peak memory went from 1321 to 1095 MB)."""
    rows = SparseRows()
    rows.indptr = wp.array(np.asarray(indptr, dtype=np.int32), dtype=wp.int32, device=device, copy=False)
    rows.indices = wp.array(np.asarray(indices, dtype=np.int32), dtype=wp.int32, device=device, copy=False)
    rows.values = wp.array(np.asarray(values, dtype=np.float32), dtype=wp.float32, device=device, copy=False)
    return rows


def drop_small_links(ff: FormFactors, threshold: float) -> FormFactors:
    """F without the links below ``threshold`` (dimensionless); their row mass goes to ``dropped``.

    Dropping mass d_i from row i changes the solution by at most
    max_i(rho_i d_i) max|B| / (1 - q) (q: the solver's contraction), which is
    what the bake reports. With one ray = 1 / rays_per_patch of a row, any
    threshold above that drops single-ray links, which at default settings
    hold about half of each row's mass: a bias, not noise.
    """
    rows = np.repeat(np.arange(ff.count), np.diff(ff.indptr))
    keep = ff.values >= threshold
    dropped = np.bincount(rows[~keep], weights=ff.values[~keep].astype(np.float64), minlength=ff.count)
    indptr = np.concatenate([[0], np.cumsum(np.bincount(rows[keep], minlength=ff.count))]).astype(np.int64)
    return replace(ff, indptr=indptr, indices=ff.indices[keep], values=ff.values[keep], dropped=dropped)


@wp.struct
class PatchGeometry:
    """The patches as the kernels see them: centred float32 coordinates, and the BVH
    of the ray surface (patches.ray_surface) with the patches each of its triangles holds."""

    mesh: wp.uint64
    ray_first_patch: wp.array(dtype=wp.int32)
    ray_subdivisions: wp.array(dtype=wp.int32)
    corner0: wp.array(dtype=wp.vec3)
    corner1: wp.array(dtype=wp.vec3)
    corner2: wp.array(dtype=wp.vec3)
    normals: wp.array(dtype=wp.vec3)
    seed_keys: wp.array(dtype=wp.int32)
    twins: wp.array(dtype=wp.int32)
    ray_offset: float
    max_distance: float


@wp.kernel
def cast_patch_rays(
    geo: PatchGeometry,
    first_patch: int,
    rays_per_patch: int,
    seed: int,
    sampler: int,
    emitters: SampledEmitters,
    hit_patch: wp.array(dtype=wp.int32),
    emitter_coefficient: wp.array(dtype=float),
):
    """``sampler``: the position of a name in sampling.SAMPLERS."""
    tid = wp.tid()
    local = tid // rays_per_patch
    i = first_patch + local
    n = geo.normals[i]
    if wp.length_sq(n) == 0.0:
        hit_patch[tid] = RAY_BLOCKED
        return
    u = patch_sample(sampler, seed, geo.seed_keys[i], tid - local * rays_per_patch, rays_per_patch)
    a = geo.corner0[i]
    p = point_on_triangle(a, geo.corner1[i], geo.corner2[i], u[0], u[1])
    t = wp.normalize(geo.corner1[i] - a)
    d = cosine_direction(u[2], u[3], n, t, wp.cross(n, t))
    origin = p + n * geo.ray_offset
    hit = RAY_BLOCKED
    distance = float(0.0)
    # The ray (cast 0), then while everything met is a back face the cover probes
    # (1-5). One call site: Warp inlines the ray query at each, and with the probes
    # in their own function (a range() loop, unrolled) the module took 3.4-3.6 s to
    # compile instead of 2.4-2.5 s.
    cast = int(0)
    while cast <= COVER_PROBES:
        found, found_at = front_hit_distance(geo, origin, probe_direction(cast, d, n, t))
        if cast == 0:
            hit = found
            distance = found_at
        if found != RAY_BLOCKED:
            break
        cast += 1
    if cast > COVER_PROBES:
        hit = RAY_COVERED
    if hit >= 0 and emitters.light_samples > 0.0:
        if emitters.area_pdf[hit] > 0.0:
            emitter_coefficient[tid] = mis_coefficient(emitters, hit, wp.dot(d, n), -wp.dot(d, geo.normals[hit]), distance * distance,
                                                       False)
    hit_patch[tid] = hit


@wp.func
def front_hit_distance(geo: PatchGeometry, origin: wp.vec3, d: wp.vec3):
    """(the patch whose front the ray hits first, or RAY_ESCAPED / RAY_BLOCKED; hit distance)."""
    query = wp.mesh_query_ray(geo.mesh, origin, d, geo.max_distance)
    hit = RAY_ESCAPED
    distance = float(0.0)
    if query.result:
        hit = patch_at(geo, query.face, query.u, query.v)
        distance = query.t
        if wp.dot(d, geo.normals[hit]) >= 0.0:
            hit = geo.twins[hit]  # the back of a double-sided patch is its twin
        if hit < 0:
            hit = RAY_BLOCKED
    return hit, distance


@wp.func
def patch_at(geo: PatchGeometry, face: int, u: float, v: float) -> int:
    """The patch under the point (u, v) of ray triangle ``face`` (Warp's barycentrics: weights of corners 0 and 1)."""
    k = geo.ray_subdivisions[face]
    first = geo.ray_first_patch[face]
    if k == 1:
        return first
    # Grid coordinates of patches._template: i steps towards corner 1, j towards corner 2.
    x = v * float(k)
    y = (1.0 - u - v) * float(k)
    i = wp.clamp(int(wp.floor(x)), 0, k - 1)
    j = wp.clamp(int(wp.floor(y)), 0, k - 1 - i)
    upper = 0
    if i + j < k - 1 and (x - float(i)) + (y - float(j)) > 1.0:
        upper = 1
    return first + i * (2 * k - i) + 2 * j + upper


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


class RayScene:
    """The patches on a Warp device, centred on the origin for float32 precision.

    Rays are traced against the ray surface (patches.ray_surface): the source
    triangles, each holding its k x k patches, so a ray's cost does not grow
    with the patch count where faces are large (the bundled box: 386 triangles
    for 8234 patches). The hit point's barycentrics give the patch (patch_at).
    """

    def __init__(self, patches: Patches, device):
        self.device = init_warp(device)
        lo, hi = patches.vertices.min(axis=0), patches.vertices.max(axis=0)
        self.centre = 0.5 * (lo + hi)
        self.diagonal = float(np.linalg.norm(hi - lo)) or 1.0
        local = (patches.vertices - self.centre).astype(np.float32)
        ray_triangles, ray_first_patch, ray_subdivisions = ray_surface(patches)
        self.points = wp.array((ray_triangles.reshape(-1, 3) - self.centre).astype(np.float32), dtype=wp.vec3, device=self.device)
        self.mesh = wp.Mesh(points=self.points, indices=wp.array(np.arange(3 * len(ray_triangles), dtype=np.int32), device=self.device),
                            bvh_leaf_size=BVH_LEAF_SIZE)
        self.count = patches.count
        # Scene-relative, well above float32 rounding of centred coordinates (~6e-8 * diagonal).
        self.ray_offset = 1e-5 * self.diagonal
        self.max_distance = 4.0 * self.diagonal
        corners = local[patches.corners]
        twin = patches.twin if patches.twin is not None else np.full(patches.count, -1)
        as_vec3 = lambda a: wp.array(np.ascontiguousarray(a, dtype=np.float32), dtype=wp.vec3, device=self.device)  # noqa: E731
        g = self.geometry = PatchGeometry()
        g.mesh, g.ray_offset, g.max_distance = self.mesh.id, self.ray_offset, self.max_distance
        g.ray_first_patch = wp.array(ray_first_patch.astype(np.int32), dtype=wp.int32, device=self.device)
        g.ray_subdivisions = wp.array(ray_subdivisions.astype(np.int32), dtype=wp.int32, device=self.device)
        g.corner0, g.corner1, g.corner2 = (as_vec3(corners[:, c]) for c in range(3))
        g.normals = as_vec3(patches.normal)
        g.seed_keys = wp.array(patches.seed_key.view(np.int32), dtype=wp.int32, device=self.device)
        g.twins = wp.array(twin.astype(np.int32), dtype=wp.int32, device=self.device)


def compute_form_factors(patches: Patches, rays_per_patch: int, seed: int = 0, device="cpu", progress=None, ray_scene=None,
                         sampler="sobol", emitters=None) -> FormFactors:
    """Estimate F by cosine rays; ``sampler`` is one of sampling.SAMPLERS.

    ``emitters`` (a SampledEmitters from warprad.direct) also collects the rays' MIS share of direct light.
    """
    scene = ray_scene or RayScene(patches, device)
    emitters = emitters or no_sampled_emitters(scene.device)
    n = patches.count
    done = [0]

    def run(lo, hi):
        result = _cast_range(scene, (lo, hi), rays_per_patch, seed, SAMPLERS.index(sampler), emitters)
        done[0] += hi - lo
        if progress:
            progress(done[0] / n)
        return result

    ff = _assemble(iter_row_ranges(scene.device, __name__, n, max(1, RAYS_PER_LAUNCH // rays_per_patch), run), n, rays_per_patch)
    if emitters.light_samples <= 0:
        ff.emitter_hits = None
    return ff


class RangeRays(NamedTuple):
    """What one range of rows' rays give: its links, and per row the fractions and the MIS share."""

    links_per_row: np.ndarray
    columns: np.ndarray
    values: np.ndarray
    escaped: np.ndarray
    blocked: np.ndarray
    covered: np.ndarray
    emitter_row: np.ndarray  # rays that met a sampled emitter: their row (global), the emitter patch, the MIS coefficient
    emitter_patch: np.ndarray
    emitter_coefficient: np.ndarray


def _cast_range(scene: RayScene, bounds, rays_per_patch, seed, sampler: int, emitters) -> RangeRays:
    lo, hi = bounds
    hits = wp.empty((hi - lo) * rays_per_patch, dtype=wp.int32, device=scene.device)
    coefficient = wp.zeros(hits.shape[0], dtype=float, device=scene.device)
    wp.launch(
        cast_patch_rays,
        dim=hits.shape[0],
        inputs=[scene.geometry, lo, rays_per_patch, seed, sampler, emitters],
        outputs=[hits, coefficient],
        device=scene.device,
    )
    hits = hits.numpy().reshape(hi - lo, rays_per_patch)
    coefficient = coefficient.numpy()
    met = np.flatnonzero(coefficient > 0)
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
    ends = np.minimum(np.append(flat[1:], ordered.size), (row + 1) * rays_per_patch)  # a run ends at the next or at its row's end
    counts = ends - flat
    cols = ordered.reshape(-1)[flat]
    values = (counts / uncovered[row]).astype(np.float32)
    links_per_row = np.bincount(row, minlength=hi - lo)
    return RangeRays(links_per_row, cols, values, escaped, blocked, covered / rays_per_patch, lo + met // rays_per_patch,
                     hits.reshape(-1)[met], coefficient[met])


def _assemble(parts, n, rays_per_patch) -> FormFactors:
    """FormFactors (with the rays' emitter hits) from the ranges' outputs, each range's links
    copied into place as it arrives and then freed.

    The link arrays are reserved at one link per ray, the most there can be, and
    only the part written is ever touched. Concatenating the ranges at the end
    instead held the links twice, and on this machine the first touch of the
    concatenation's 240 MB at 30 M links took 2.3 s, with the cores idle.
    """
    indices, values = np.empty(n * rays_per_patch, dtype=np.int32), np.empty(n * rays_per_patch, dtype=np.float32)
    per_row = {field: [] for field in ("links_per_row", "escaped", "blocked", "covered", "emitter_row", "emitter_patch", "emitter_coefficient")}
    nnz = 0
    for part in parts:
        links = len(part.columns)
        indices[nnz:nnz + links], values[nnz:nnz + links] = part.columns, part.values
        nnz += links
        for field, rows in per_row.items():
            rows.append(getattr(part, field))
    join = lambda field, dtype: np.concatenate(per_row[field]).astype(dtype, copy=False) if per_row[field] else np.zeros(0, dtype)  # noqa: E731
    ff = FormFactors(
        indptr=np.concatenate([[0], np.cumsum(join("links_per_row", np.int64))]).astype(np.int64),
        indices=indices[:nnz],
        values=values[:nnz],
        escaped=join("escaped", np.float32),
        blocked=join("blocked", np.float32),
        rays_per_patch=rays_per_patch,
        rays_cast=n * rays_per_patch,
        covered=join("covered", np.float32),
        emitter_hits=EmitterHits(join("emitter_row", np.int64), join("emitter_patch", np.int32), join("emitter_coefficient", np.float32)),
    )
    return ff
