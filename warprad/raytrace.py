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

from .patches import Patches, ray_surface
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
    ray_offset: float
    max_distance: float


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
            (ray_triangles.reshape(-1, 3) - self.centre).astype(np.float32), dtype=wp.vec3, device=self.device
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
