"""The ray scene: the patches on a Warp device with a BVH over their ray surface,
and the lookup from a ray's hit to the patch it lands on.

Rays are traced against the ray surface (patches.ray_surface): the source
triangles, each holding its k x k patches, so a ray's cost does not grow with
the patch count where faces are large; and where clustered faces are coplanar,
their regions' few triangles (warprad.ray_regions). The hit point's barycentrics
give the patch (``patch_at``): on a source triangle by its k x k grid, on a region
by point location, the source triangle under the hit point through the region's
cell grid (``locate``). Coordinates are centred on the scene for float32 precision.
Every ray kernel (form factors, direct light, sky, view factors, preview) reads
the scene through ``PatchGeometry``.
"""

import weakref

import numpy as np
import warp as wp

from .patches import Patches, ray_surface
from .sampling import point_on_triangle
from .warp_setup import FORWARD_ONLY, init_warp

wp.set_module_options(FORWARD_ONLY)

RAY_ESCAPED = -1  # the ray met nothing
RAY_BLOCKED = -2  # the ray met a back face (absorbed behind the surface)
# A hit on a region that no located triangle contains: float rounding on the region's rim, within the merge
# tolerance of the source triangles; the kernels count it as blocked.
RAY_UNLOCATED = -4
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
    # Cluster patches (warprad.clusters): CSR patch -> source members (FaceClusters.member_*; empty rows for
    # the other patches) with their area CDF within each cluster, and the scene's points (centred) and
    # triangles (triangle t: source_points[source_triangles[3t .. 3t + 2]]).
    member_start: wp.array(dtype=wp.int32)
    member_triangle: wp.array(dtype=wp.int32)
    member_cdf: wp.array(dtype=float)
    source_points: wp.array(dtype=wp.vec3)
    source_triangles: wp.array(dtype=wp.int32)
    # The ray surface's corners (ray triangle t: ray_points[3t .. 3t + 2]), and the scene triangle each row
    # of a cluster's members is (-1 for other rows).
    ray_points: wp.array(dtype=wp.vec3)
    ray_source_triangle: wp.array(dtype=wp.int32)
    # Planar regions (warprad.ray_regions.RayRegions): a row whose ray_first_patch is -1 - g is region g's;
    # its cell grid (origin, axes, cell side and counts, first cell), the cells' CSR of located triangles,
    # their scene triangles, corners in the region's frame (3 per triangle) and patches, and per cell the
    # one patch of all its located triangles (-1 where they have several).
    region_origin: wp.array(dtype=wp.vec3)
    region_u: wp.array(dtype=wp.vec3)
    region_v: wp.array(dtype=wp.vec3)
    region_cell_size: wp.array(dtype=float)
    region_cells_u: wp.array(dtype=wp.int32)
    region_cells_v: wp.array(dtype=wp.int32)
    region_cell_first: wp.array(dtype=wp.int32)
    cell_start: wp.array(dtype=wp.int32)
    cell_entry: wp.array(dtype=wp.int32)
    located_triangle: wp.array(dtype=wp.int32)
    located_xy: wp.array(dtype=wp.vec2)
    located_patch: wp.array(dtype=wp.int32)
    cell_patch: wp.array(dtype=wp.int32)
    ray_offset: float
    max_distance: float


@wp.func
def row_patch(rows: wp.array(dtype=wp.int32), row: int) -> int:
    """The patch of row ``row`` of a launch over the row list ``rows`` (warp_setup.row_list; empty: the row is
    the patch)."""
    if rows.shape[0] > 0:
        return rows[row]
    return row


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
        a = geo.source_points[geo.source_triangles[3 * t]]
        b = geo.source_points[geo.source_triangles[3 * t + 1]]
        c = geo.source_points[geo.source_triangles[3 * t + 2]]
        m = wp.normalize(wp.cross(b - a, c - a))
        # A back twin's members are its front's: they face the other way (its normal is the front's negated,
        # and the members lie within the cone of it).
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
    if hit == RAY_UNLOCATED:
        hit = RAY_BLOCKED
    elif query.result:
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
    """The patch under the point (u, v) of ray triangle ``face`` (Warp's barycentrics: weights of corners 0 and 1),
    or RAY_UNLOCATED on a region's rim outside every located triangle."""
    first = geo.ray_first_patch[face]
    if first < 0:
        region = -1 - first
        hit_point = ray_point(geo, face, u, v)
        alone = geo.cell_patch[region_cell(geo, region, hit_point)]
        if alone >= 0:
            return alone
        located, wa, wb = locate(geo, region, hit_point)
        if located < 0:
            return RAY_UNLOCATED
        return geo.located_patch[located]
    k = geo.ray_subdivisions[face]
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
def ray_point(geo: PatchGeometry, face: int, u: float, v: float) -> wp.vec3:
    """The point of ray triangle ``face`` at Warp's barycentrics (u, v): weights of corners 0 and 1."""
    return (
        geo.ray_points[3 * face] * u + geo.ray_points[3 * face + 1] * v + geo.ray_points[3 * face + 2] * (1.0 - u - v)
    )


@wp.func
def region_cell(geo: PatchGeometry, region: int, x: wp.vec3) -> int:
    """The cell of region ``region``'s grid holding the point ``x`` of its plane (the nearest where x is outside)."""
    r = x - geo.region_origin[region]
    size = geo.region_cell_size[region]
    cells_u = geo.region_cells_u[region]
    iu = wp.clamp(int(wp.floor(wp.dot(r, geo.region_u[region]) / size)), 0, cells_u - 1)
    iv = wp.clamp(int(wp.floor(wp.dot(r, geo.region_v[region]) / size)), 0, geo.region_cells_v[region] - 1)
    return geo.region_cell_first[region] + iv * cells_u + iu


@wp.func
def locate(geo: PatchGeometry, region: int, x: wp.vec3):
    """(located triangle under ``x`` on region ``region``, or -1; its barycentric weights of corners 0 and 1 there).

    The cell holding x lists the triangles overlapping it; the first that contains x (every weight >= 0) is
    taken, else the one x lies least outside of (x within float rounding of two triangles' shared edge, or of
    the rim: a merged region's outline is the members' within the merge tolerance).
    """
    r = x - geo.region_origin[region]
    px = wp.dot(r, geo.region_u[region])
    py = wp.dot(r, geo.region_v[region])
    cell = region_cell(geo, region, x)
    best = int(-1)
    best_score = float(-1.0e30)
    best_a = float(0.0)
    best_b = float(0.0)
    e = geo.cell_start[cell]
    end = geo.cell_start[cell + 1]
    while e < end:
        t = geo.cell_entry[e]
        a = geo.located_xy[3 * t]
        b = geo.located_xy[3 * t + 1]
        c = geo.located_xy[3 * t + 2]
        det = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])
        if det != 0.0:
            wb = ((px - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (py - a[1])) / det
            wc = ((b[0] - a[0]) * (py - a[1]) - (px - a[0]) * (b[1] - a[1])) / det
            wa = 1.0 - wb - wc
            score = wp.min(wa, wp.min(wb, wc))
            if score > best_score:
                best = t
                best_score = score
                best_a = wa
                best_b = wb
                if score >= 0.0:
                    e = end
        e += 1
    return best, best_a, best_b


class RayScene:
    """The patches on a Warp device, centred on the origin for float32 precision, with
    the BVH of their ray surface (``mesh``) and the kernels' view of both (``geometry``).

    ``scene``: the Scene the patches were made from, needed where they have clusters (a cluster's
    rays start on its member source triangles)."""

    def __init__(self, patches: Patches, device, scene=None):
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
        as_int32 = lambda a: wp.array(np.ascontiguousarray(a, dtype=np.int32), dtype=wp.int32, device=self.device)  # noqa: E731
        g = self.geometry = PatchGeometry()
        g.mesh, g.ray_offset, g.max_distance = self.mesh.id, self.ray_offset, self.max_distance
        g.ray_first_patch = as_int32(ray_first_patch)
        g.ray_subdivisions = as_int32(ray_subdivisions)
        g.corner0, g.corner1, g.corner2 = (as_vec3(corners[:, c]) for c in range(3))
        g.normals = as_vec3(patches.normal)
        g.seed_keys = wp.array(patches.seed_key.view(np.int32), dtype=wp.int32, device=self.device)
        g.twins = as_int32(twin)
        g.ray_points = self.points
        source = patches.ray_source_triangle if patches.ray_source_triangle is not None else np.full(1, -1)
        g.ray_source_triangle = as_int32(source)
        if patches.clusters is not None and scene is None:
            raise ValueError("RayScene: patches with clusters need the scene they were made from")
        # What depends on the scene (and its regions) alone is the same for the pilots and the bake: kept.
        shared = _scene_arrays(patches, scene, self.centre, as_vec3, as_int32, self.device)
        start, member, cdf = _members(patches, scene)
        self.member_cdf = cdf  # (M,) float32 area CDF of each cluster's members, as the kernels read it
        g.member_start, g.member_triangle = as_int32(start), as_int32(member)
        g.member_cdf = wp.array(cdf, dtype=float, device=self.device)
        g.source_points, g.source_triangles = shared["source_points"], shared["source_triangles"]
        _set_regions(g, patches, shared, as_vec3, as_int32, self.device)


def _scene_arrays(patches: Patches, scene, centre, as_vec3, as_int32, device) -> dict:
    """The device arrays of ``scene`` (its points centred on ``centre``, its triangles) and of the
    patches' regions (warprad.ray_regions) that every RayScene of one scene shares: made once, kept (one entry,
    dropped with the scene) while the scene, the centre, the device and the regions are the same. Dummies where
    the patches have no clusters or no regions (Warp arrays cannot be empty here)."""
    regions = patches.ray_regions if patches.clusters is not None else None
    key = (centre.tobytes(), str(device), id(regions))
    if patches.clusters is None:
        return {"source_points": as_vec3(np.zeros((1, 3))), "source_triangles": as_int32(np.zeros(3)), "regions": None}
    entry = _last_scene_arrays.get("value")
    if entry is not None and entry[0]() is scene and entry[1] == key and entry[2]["regions"] is regions:
        return entry[2]
    shared = {
        "source_points": as_vec3(_centred_float32(scene.points, centre)),
        "source_triangles": as_int32(scene.triangles.reshape(-1)),
        "regions": regions,
    }
    if regions is not None:
        if len(regions.cell_entry) >= 1 << 31 or len(regions.cell_start) >= 1 << 31:
            raise ValueError("RayScene: the regions' cell grids exceed int32 indices")
        shared["region_origin"] = as_vec3(regions.origin - centre)
        shared["region_u"], shared["region_v"] = as_vec3(regions.axis_u), as_vec3(regions.axis_v)
        shared["region_cell_size"] = wp.array(regions.cell_size.astype(np.float32), dtype=float, device=device)
        shared["region_cells_u"], shared["region_cells_v"] = as_int32(regions.cells_u), as_int32(regions.cells_v)
        shared["region_cell_first"] = as_int32(regions.cell_first)
        shared["cell_start"], shared["cell_entry"] = as_int32(regions.cell_start), as_int32(regions.cell_entry)
        shared["located_triangle"] = as_int32(regions.located_triangle)
        shared["located_xy"] = wp.array(
            np.ascontiguousarray(regions.located_xy.reshape(-1, 2), dtype=np.float32), dtype=wp.vec2, device=device
        )
    _last_scene_arrays["value"] = (weakref.ref(scene, _drop_scene_arrays), key, shared)
    return shared


_last_scene_arrays: dict = {}  # the last scene's shared device arrays (see _scene_arrays)


def _drop_scene_arrays(scene_ref):
    """Drop the kept arrays of a scene that is gone (they are the size of its triangles)."""
    entry = _last_scene_arrays.get("value")
    if entry is not None and entry[0] is scene_ref:
        del _last_scene_arrays["value"]


REGION_FIELDS = (
    "region_origin",
    "region_u",
    "region_v",
    "region_cell_size",
    "region_cells_u",
    "region_cells_v",
    "region_cell_first",
    "cell_start",
    "cell_entry",
    "located_triangle",
    "located_xy",
)


def _set_regions(g: PatchGeometry, patches: Patches, shared, as_vec3, as_int32, device):
    """The planar regions' cell grids and located triangles (warprad.ray_regions) on ``g``: the scene's shared
    arrays and the patches' own located and cell patches; one dummy each without regions."""
    if shared["regions"] is None:
        g.region_origin = g.region_u = g.region_v = as_vec3(np.zeros((1, 3)))
        g.region_cell_size = wp.array(np.ones(1, np.float32), dtype=float, device=device)
        g.region_cells_u = g.region_cells_v = g.region_cell_first = as_int32(np.zeros(1))
        g.cell_start, g.cell_entry = as_int32(np.zeros(2)), as_int32(np.zeros(1))
        g.located_triangle = g.located_patch = g.cell_patch = as_int32(np.full(1, -1))
        g.located_xy = wp.array(np.zeros((3, 2), np.float32), dtype=wp.vec2, device=device)
        return
    for name in REGION_FIELDS:
        setattr(g, name, shared[name])
    g.located_patch = as_int32(patches.ray_located_patch)
    g.cell_patch = as_int32(patches.ray_cell_patch)


def _centred_float32(points, centre, rows_per_chunk=1 << 18):
    """(N, 3) float32 ``points - centre``, rounded from the float64 difference as ``astype`` rounds it, a chunk of
    rows at a time: no float64 temporary the size of the ray surface."""
    out = np.empty(points.shape, dtype=np.float32)
    for lo in range(0, len(points), rows_per_chunk):
        np.subtract(points[lo : lo + rows_per_chunk], centre, out=out[lo : lo + rows_per_chunk], casting="same_kind")
    return out


def _members(patches: Patches, scene):
    """(member start (n + 1,), member scene triangle (M,), area CDF within each patch (M,)) for the kernels:
    a cluster's source members (clusters.FaceClusters), their areas the scene's triangle areas (clusters'
    per-scene cache, the ones build_patches sums); one dummy member where no patch is a cluster (Warp arrays
    cannot be empty here)."""
    c = patches.clusters
    if c is None:
        return np.zeros(patches.count + 1, np.int32), np.zeros(1, np.int32), np.ones(1, np.float32)
    from .clusters import _scene_triangle_areas

    start = c.member_start
    area = _scene_triangle_areas(scene)[c.member_source_triangle]
    owner = np.repeat(np.arange(patches.count), np.diff(start))
    running = np.cumsum(area)
    before = np.concatenate([[0.0], running])[start[:-1]][owner]  # running total before each patch's first
    total = np.bincount(owner, weights=area, minlength=patches.count)[owner]
    cdf = np.divide(running - before, total, out=np.ones_like(area), where=total > 0)
    cdf[start[1:][np.diff(start) > 0] - 1] = 1.0  # the last member closes each CDF exactly
    return start.astype(np.int32), c.member_source_triangle.astype(np.int32), cdf.astype(np.float32)
