"""The ray scene: the patches on a Warp device with a BVH over their ray surface,
and the lookup from a ray's hit to the patch it lands on.

Rays are traced against the ray surface (patches.ray_surface): the source
triangles, each holding its k x k patches, so a ray's cost does not grow with
the patch count where faces are large. The hit point's barycentrics give the
patch (``patch_at``). Coordinates are centred on the scene for float32 precision.
Every ray kernel (form factors, direct light, sky, view factors, preview) reads
the scene through ``PatchGeometry``.
"""

import numpy as np
import warp as wp

from .patches import Patches, column_lengths, corner_cross, ray_surface
from .sampling import point_on_triangle
from .warp_setup import FORWARD_ONLY, init_warp

wp.set_module_options(FORWARD_ONLY)

RAY_ESCAPED = -1  # the ray met nothing
RAY_BLOCKED = -2  # the ray met a back face (absorbed behind the surface)
# Triangles per BVH leaf: Warp's default. Smaller leaves trace a little faster but change
# which of two coplanar overlapping faces a ray meets first (docs/benchmarks.md).
BVH_LEAF_SIZE = 4
# Rays start this fraction of the scene diagonal off their patch: scene-relative, well above the
# float32 rounding of centred coordinates (~6e-8 x diagonal).
RAY_OFFSET_REL = 1e-5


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
    # Cluster patches (warprad.clusters): CSR patch -> ray members (FaceClusters.ray_member_*; empty rows
    # for the other patches), the ray members' area CDF within each cluster, and the ray surface's
    # corners (ray triangle t: ray_points[3t .. 3t + 2]).
    member_start: wp.array(dtype=wp.int32)
    member_triangle: wp.array(dtype=wp.int32)
    member_cdf: wp.array(dtype=float)
    ray_points: wp.array(dtype=wp.vec3)
    ray_offset: float
    max_distance: float


@wp.func
def is_cluster(geo: PatchGeometry, i: int) -> bool:
    return geo.member_start[i + 1] > geo.member_start[i]


@wp.func
def patch_point(geo: PatchGeometry, i: int, u: float, v: float):
    """(a point uniform over patch i for (u, v) uniform over the unit square, the unit normal there, a unit tangent).

    A triangle patch: its corners, its normal and its first edge. A cluster: the member triangle holding u
    in the members' area CDF, u rescaled within its bin, that triangle's own normal (negated on a back twin),
    and the patch's first edge laid into the member's plane: one tangent frame for every ray of the patch,
    so the patch's low-discrepancy directions keep their stratification across its members (a frame turning
    from member to member scrambles them into independent rays). Where that edge stands along the member's
    normal, the member's own first edge.
    """
    a = geo.corner0[i]
    b = geo.corner1[i]
    c = geo.corner2[i]
    n = geo.normals[i]
    edge = b - a
    tangent = edge
    w = u
    if is_cluster(geo, i):
        lo = geo.member_start[i]
        hi = geo.member_start[i + 1] - 1
        first = lo
        while lo < hi:
            mid = (lo + hi) // 2
            if geo.member_cdf[mid] < u:
                lo = mid + 1
            else:
                hi = mid
        previous = float(0.0)
        if lo > first:
            previous = geo.member_cdf[lo - 1]
        w = wp.clamp((u - previous) / wp.max(geo.member_cdf[lo] - previous, 1.0e-12), 0.0, 1.0)
        t = geo.member_triangle[lo]
        a = geo.ray_points[3 * t]
        b = geo.ray_points[3 * t + 1]
        c = geo.ray_points[3 * t + 2]
        m = wp.normalize(wp.cross(b - a, c - a))
        # The ray surface holds the front: a back twin's member faces the other way (its normal is the
        # front's negated, and the members lie within the cone of it).
        if wp.dot(m, n) < 0.0:
            m = -m
        n = m
        tangent = edge - m * wp.dot(edge, m)
        if wp.length_sq(tangent) <= 1.0e-6 * wp.length_sq(edge):
            tangent = b - a
    return point_on_triangle(a, b, c, w, v), n, wp.normalize(tangent)


@wp.func
def front_hit_distance(geo: PatchGeometry, origin: wp.vec3, d: wp.vec3):
    """(the patch whose front the ray hits first, or RAY_ESCAPED / RAY_BLOCKED; hit distance)."""
    hit, distance, normal = front_hit(geo, origin, d)
    return hit, distance


@wp.func
def front_hit(geo: PatchGeometry, origin: wp.vec3, d: wp.vec3):
    """``front_hit_distance`` and the surface normal there: the patch's, or for a cluster its hit member
    triangle's (reversed where the ray meets a doubleSided cluster's back, its twin)."""
    query = wp.mesh_query_ray(geo.mesh, origin, d, geo.max_distance)
    hit = RAY_ESCAPED
    distance = float(0.0)
    normal = wp.vec3(0.0)
    if query.result:
        hit = patch_at(geo, query.face, query.u, query.v)
        distance = query.t
        normal = geo.normals[hit]
        if is_cluster(geo, hit):
            normal = wp.normalize(query.normal)
        if wp.dot(d, normal) >= 0.0:
            hit = geo.twins[hit]  # the back of a double-sided patch is its twin
            if hit >= 0:
                if is_cluster(geo, hit):
                    normal = -normal  # a twin cluster: the hit member's back
                else:
                    normal = geo.normals[hit]
        if hit < 0:
            hit = RAY_BLOCKED
    return hit, distance, normal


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


class RayScene:
    """The patches on a Warp device, centred on the origin for float32 precision, with
    the BVH of their ray surface (``mesh``) and the kernels' view of both (``geometry``)."""

    def __init__(self, patches: Patches, device):
        self.device = init_warp(device)
        lo, hi = patches.vertices.min(axis=0), patches.vertices.max(axis=0)
        self.centre = 0.5 * (lo + hi)
        self.diagonal = float(np.linalg.norm(hi - lo)) or 1.0
        local = (patches.vertices - self.centre).astype(np.float32)
        ray_triangles, ray_first_patch, ray_subdivisions = ray_surface(patches)
        self.points = wp.array(
            _centred_float32(ray_triangles.reshape(-1, 3), self.centre), dtype=wp.vec3, device=self.device
        )
        self.mesh = wp.Mesh(
            points=self.points,
            indices=wp.array(np.arange(3 * len(ray_triangles), dtype=np.int32), device=self.device),
            bvh_leaf_size=BVH_LEAF_SIZE,
        )
        self.count = patches.count
        self.ray_offset = RAY_OFFSET_REL * self.diagonal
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
        g.ray_points = self.points
        start, member, cdf = _members(patches, ray_triangles)
        g.member_start = wp.array(start, dtype=wp.int32, device=self.device)
        g.member_triangle = wp.array(member, dtype=wp.int32, device=self.device)
        g.member_cdf = wp.array(cdf, dtype=float, device=self.device)


def _centred_float32(points, centre, rows_per_chunk=1 << 18):
    """(N, 3) float32 ``points - centre``, rounded from the float64 difference as ``astype`` rounds it, a chunk of
    rows at a time: no float64 temporary the size of the ray surface."""
    out = np.empty(points.shape, dtype=np.float32)
    for lo in range(0, len(points), rows_per_chunk):
        np.subtract(points[lo : lo + rows_per_chunk], centre, out=out[lo : lo + rows_per_chunk], casting="same_kind")
    return out


def _triangle_areas(ray_triangles, lo, hi):
    """(hi - lo,) areas of the (m, 3, 3) ``ray_triangles[lo:hi]``, np.cross's and np.linalg.norm's arithmetic
    from coordinate columns, the rows read in place (no (m, 3, 3) gather)."""
    return 0.5 * column_lengths(corner_cross(ray_triangles[lo:hi]))


def _members(patches: Patches, ray_triangles):
    """(ray member start (n + 1,), ray member triangle (R,), area CDF within each patch (R,)) for the kernels:
    a cluster's ray members (clusters.FaceClusters: its source triangles, or their coplanar union re-triangulated);
    one dummy member where no patch is a cluster (Warp arrays cannot be empty here)."""
    c = patches.clusters
    if c is None:
        return np.zeros(patches.count + 1, np.int32), np.zeros(1, np.int32), np.ones(1, np.float32)
    start = c.ray_member_start
    # The ray members' rows are one block of the ray surface (a doubleSided cluster's twin lists its front's
    # rows again): areas over the block, read in place, then gathered per member.
    lo, hi = int(c.ray_member_triangle.min()), int(c.ray_member_triangle.max()) + 1
    area = _triangle_areas(ray_triangles, lo, hi)[c.ray_member_triangle - lo]
    owner = np.repeat(np.arange(patches.count), np.diff(start))
    running = np.cumsum(area)
    before = np.concatenate([[0.0], running])[start[:-1]][owner]  # running total before each patch's first
    total = np.bincount(owner, weights=area, minlength=patches.count)[owner]
    cdf = np.divide(running - before, total, out=np.ones_like(area), where=total > 0)
    cdf[start[1:][np.diff(start) > 0] - 1] = 1.0  # the last member closes each CDF exactly
    return start.astype(np.int32), c.ray_member_triangle.astype(np.int32), cdf.astype(np.float32)
