"""Split source faces into small flat triangular patches.

Each source face gets one subdivision count ``k`` (so the two halves of a
triangulated quad stay conforming) chosen so that no patch edge is longer than
the patch size; each of its triangles is cut into ``k * k`` similar triangles.
Flat faces the grid would cut into needles (n-gon disks, long strips, concave
faces with sliver ears) are meshed anew instead, by warprad.polygons.
Patch vertices are welded by position within a smoothing group: faces of one
mesh meeting at less than the crease angle. The welded mesh is what the
vertex radiosity is computed on and what ``--refined-mesh`` writes.
"""

import math
import zlib
from dataclasses import dataclass

import numpy as np
import trimesh

from .polygons import PatchPiece, lattice_remesh
from .scene import WELD_QUANTUM_REL, Scene


@dataclass
class Patches:
    vertices: np.ndarray  # (V, 3) float64 world positions of the welded patch vertices
    corners: np.ndarray  # (n, 3) int64 vertex indices per patch, counter-clockwise from the front
    face: np.ndarray  # (n,) int64 source face of each patch
    area: np.ndarray  # (n,) float64, stage units squared
    normal: np.ndarray  # (n, 3) float64 unit front normal (zero for degenerate patches)
    vertex_source_point: np.ndarray  # (V,) int64 scene point the vertex sits on, or -1
    patch_size: float  # longest allowed patch edge, stage units
    # Per-patch random-stream key from (prim path, triangle in mesh, sub-triangle):
    # the same patch draws the same rays whatever order the meshes come in.
    seed_key: np.ndarray  # (n,) uint32
    # Back-to-back twin of each patch of a doubleSided face, else -1.
    twin: np.ndarray | None = None
    # Source triangle of each patch and its corners' barycentric weights on that
    # triangle's corners (n, 3 corners, 3 weights): for UVs, normals and textures.
    triangle: np.ndarray | None = None
    bary: np.ndarray | None = None
    # The surface rays are traced against (warprad.formfactors): triangles whose union
    # is the front patches, fewer than the patches where source faces are large.
    # Ray triangle t is cut k = ray_subdivisions[t] times per edge into the patches
    # ray_first_patch[t] + (0 .. k^2 - 1), in _template order (k = 1: the patch itself).
    # None: each front patch is its own ray triangle.
    ray_triangles: np.ndarray | None = None  # (m, 3, 3) float64 world positions
    ray_first_patch: np.ndarray | None = None  # (m,) int64
    ray_subdivisions: np.ndarray | None = None  # (m,) int64
    # Planar regions of clustered faces (warprad.ray_regions.RayRegions): a ray triangle with
    # ray_first_patch -1 - g is region g's, and a hit there is located to the source triangle under it,
    # whose patch ray_located_patch holds (one per located triangle), or where the regions' cell holding
    # the hit lists triangles of one patch only, ray_cell_patch (one per cell, else -1); None: no region.
    ray_regions: object | None = None
    ray_located_patch: np.ndarray | None = None  # (L,) int64
    ray_cell_patch: np.ndarray | None = None  # (C,) int64
    # The scene triangle a ray triangle of a cluster's members is, -1 for the other rows (the preview's
    # per-point shading); None: no cluster.
    ray_source_triangle: np.ndarray | None = None  # (m,) int64
    # Clusters of small source faces, each one patch (warprad.clusters.FaceClusters); None: none.
    clusters: object | None = None
    # The further scene points a vertex sits on, beyond vertex_source_point: (K, 2) int64 rows (vertex, point),
    # where one smoothing group joins faces that do not share their points (Scene.welded_point_ids: one vertex
    # on their coincident points); None: none. vertex_point_pairs lists both.
    vertex_more_points: np.ndarray | None = None

    @property
    def count(self) -> int:
        return int(self.face.shape[0])


# A back twin's sample-stream key: its front's with these bits flipped, so the two sides draw their own rays.
BACK_SEED = np.uint32(0x5BD1E995)


def make_patches(
    scene: Scene, patch_size: float, crease_angle_deg: float = 30.0, face_refinement=None, whole=None
) -> Patches:
    """``face_refinement``: optional (F,) integer factor on each face's subdivision count. ``whole``: where
    ``scene`` holds some of another scene's triangles (clusters.build_patches: the faces outside clusters),
    (that scene, the index there of each of ``scene``'s triangles): the patches' triangles and seed keys are
    the whole scene's, so a patch draws the rays it would draw there."""
    tri_pos = scene.points[scene.triangles]  # (T, 3, 3)
    refinement = (
        np.ones(scene.face_count, dtype=np.int64)
        if face_refinement is None
        else np.asarray(face_refinement, dtype=np.int64)
    )
    k_per_tri = (
        face_subdivisions(tri_pos, scene.triangle_face, scene.face_count, patch_size) * refinement[scene.triangle_face]
    )
    grid_patches = np.bincount(scene.triangle_face, weights=k_per_tri**2, minlength=scene.face_count)
    remeshed, lattice_pieces = lattice_remesh(scene, patch_size / refinement, grid_patches)
    gridded = ~remeshed[scene.triangle_face]
    welded = (scene if whole is None else whole[0]).welded_point_ids()  # the whole scene's: its points are ours
    group = _smoothing_groups(scene, math.radians(crease_angle_deg), welded)
    grid_groups = list(_by_value(k_per_tri, gridded))
    pieces = [_subdivide(tri_pos[sel], scene.triangles[sel], int(k), sel) for k, sel in grid_groups] + lattice_pieces
    points = np.concatenate([p.points for p in pieces])
    offsets = np.cumsum([0] + [len(p.points) for p in pieces[:-1]])
    corners = np.concatenate([p.corners + offset for p, offset in zip(pieces, offsets)])
    join = lambda field: np.concatenate([getattr(p, field) for p in pieces])  # noqa: E731
    patch_tri, bary = join("patch_triangle"), join("bary")
    vertices, remap, vertex_source, more_points = _weld(
        points, group[join("point_triangle")], join("source_point"), scene.diagonal()
    )
    corners = remap[corners]
    pos = vertices[corners]
    cross = np.cross(pos[:, 1] - pos[:, 0], pos[:, 2] - pos[:, 0])
    length = np.linalg.norm(cross, axis=1)
    normal = np.divide(cross, length[:, None], out=np.zeros_like(cross), where=length[:, None] > 0)
    face = scene.triangle_face[patch_tri]
    key_scene, patch_tri = (scene, patch_tri) if whole is None else (whole[0], whole[1][patch_tri])
    seed_key = patch_seed_keys(key_scene, patch_tri, join("sub_index"))
    patches = Patches(vertices, corners, face, 0.5 * length, normal, vertex_source, patch_size, seed_key)
    patches.twin = np.full(patches.count, -1, dtype=np.int64)
    patches.triangle, patches.bary = patch_tri, bary
    patches.vertex_more_points = more_points
    _set_ray_surface(patches, tri_pos, grid_groups)
    if scene.face_double_sided is not None and scene.face_double_sided.any():
        _add_back_sides(patches, np.flatnonzero(scene.face_double_sided[patches.face]))
    return patches


def _set_ray_surface(p: Patches, tri_pos, grid_groups):
    """Gridded source triangles trace as themselves; lattice patches (after them) as their own triangles."""
    first, grid_tris, ks, firsts = 0, [], [], []
    for k, sel in grid_groups:
        grid_tris.append(tri_pos[sel])
        ks.append(np.full(len(sel), k))
        firsts.append(first + np.arange(len(sel)) * k * k)
        first += len(sel) * k * k
    lattice = np.arange(first, p.count)
    p.ray_triangles = np.concatenate(grid_tris + [p.vertices[p.corners[lattice]]])
    p.ray_subdivisions = np.concatenate(ks + [np.ones(len(lattice), dtype=np.int64)]).astype(np.int64)
    p.ray_first_patch = np.concatenate(firsts + [lattice]).astype(np.int64)


def ray_surface(p: Patches):
    """(triangles (m, 3, 3), first patch (m,), subdivisions (m,)) of the surface rays are traced against."""
    if p.ray_triangles is not None:
        return p.ray_triangles, p.ray_first_patch, p.ray_subdivisions
    front = np.flatnonzero((p.twin < 0) | (np.arange(p.count) < p.twin)) if p.twin is not None else np.arange(p.count)
    return p.vertices[p.corners[front]], front, np.ones(len(front), dtype=np.int64)


def _add_back_sides(p: Patches, front):
    """Give each patch of a doubleSided face a reversed twin with its own vertices."""
    used, local = np.unique(p.corners[front], return_inverse=True)
    n, v = p.count, len(p.vertices)
    p.vertices = np.concatenate([p.vertices, p.vertices[used]])
    p.vertex_source_point = np.concatenate([p.vertex_source_point, p.vertex_source_point[used]])
    if p.vertex_more_points is not None:  # the back vertices sit on their fronts' points too
        more = p.vertex_more_points
        copied = more[np.isin(more[:, 0], used)]
        copied = np.column_stack([v + np.searchsorted(used, copied[:, 0]), copied[:, 1]])
        p.vertex_more_points = np.concatenate([more, copied])
    p.corners = np.concatenate([p.corners, v + local.reshape(-1, 3)[:, ::-1]])
    p.face = np.concatenate([p.face, p.face[front]])
    p.area = np.concatenate([p.area, p.area[front]])
    p.normal = np.concatenate([p.normal, -p.normal[front]])
    p.seed_key = np.concatenate([p.seed_key, p.seed_key[front] ^ BACK_SEED])
    p.triangle = np.concatenate([p.triangle, p.triangle[front]])
    p.bary = np.concatenate([p.bary, p.bary[front][:, ::-1]])
    p.twin = np.concatenate([p.twin, front])
    p.twin[front] = n + np.arange(len(front))


def patch_seed_keys(scene: Scene, patch_tri, sub_index):
    """(n,) uint32 sample-stream key of each patch from its prim path, triangle and sub-triangle: the same
    patch draws the same rays whatever the mesh order."""
    first_faces = np.array([m.first_face for m in scene.meshes])
    tri_mesh = np.searchsorted(first_faces, scene.triangle_face, side="right") - 1
    first_tri = np.searchsorted(tri_mesh, np.arange(len(scene.meshes)))  # triangles are grouped by mesh
    path_hash = np.array([zlib.crc32(m.prim_path.encode()) for m in scene.meshes], dtype=np.uint64)
    mesh = tri_mesh[patch_tri]
    x = path_hash[mesh] << np.uint64(32)
    x ^= (patch_tri - first_tri[mesh]).astype(np.uint64) << np.uint64(12)
    sub = sub_index.astype(np.uint64)
    x ^= sub & np.uint64(0xFFF)
    # A triangle cut into more than 4096 patches (k > 64): the sub-triangle's higher bits would fall on the
    # next triangles' (the patches of two triangles sharing streams), so they enter mixed instead.
    high = sub >> np.uint64(12)
    x ^= np.where(high > 0, _splitmix64(high), np.uint64(0))
    return (_splitmix64(x) >> np.uint64(32)).astype(np.uint32)


def _splitmix64(x):
    with np.errstate(over="ignore"):
        x = x + np.uint64(0x9E3779B97F4A7C15)
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(31))


def face_grid_sizes(tri_pos, triangle_face, face_count, patch_size) -> np.ndarray:
    """(F,) float k of each face's k x k grids: its longest triangle edge over ``patch_size``, rounded up, at least 1
    (float, so that an absurd patch size gives a large number rather than an int64 overflow)."""
    face_edge = np.zeros(face_count)
    if len(triangle_face):
        edges = longest_edges(tri_pos)
        starts = np.flatnonzero(np.concatenate([[True], triangle_face[1:] != triangle_face[:-1]]))
        if np.all(triangle_face[starts[1:]] > triangle_face[starts[:-1]]):  # grouped by face, in order
            face_edge[triangle_face[starts]] = np.maximum.reduceat(edges, starts)
        else:
            np.maximum.at(face_edge, triangle_face, edges)
    return grid_sizes_of_edges(face_edge, patch_size)


def grid_sizes_of_edges(longest_edge, patch_size) -> np.ndarray:
    """(F,) float k of the faces' k x k grids from each face's longest triangle edge (``face_grid_sizes``' rule)."""
    return np.maximum(np.ceil(longest_edge / patch_size - 1e-9), 1.0)


def longest_edges(tri_pos) -> np.ndarray:
    """(T,) length of each triangle's longest edge, (T, 3, 3) corner positions in; the value np.linalg.norm
    gives (the squares summed x, y, z), from coordinate columns rather than a (T, 3, 3) difference."""
    x, y, z = np.moveaxis(tri_pos, 2, 0)

    def squared(i, j):
        dx, dy, dz = x[:, i] - x[:, j], y[:, i] - y[:, j], z[:, i] - z[:, j]
        return dx * dx + dy * dy + dz * dz

    return np.sqrt(np.maximum(np.maximum(squared(0, 2), squared(1, 0)), squared(2, 1)))


def corner_cross(pos) -> np.ndarray:
    """(3, m) x, y, z of (b - a) x (c - a) for the (m, 3, 3) triangle corners ``pos`` (a, b, c), from
    coordinate columns: np.cross's arithmetic without (m, 3) difference temporaries."""
    a = [pos[:, 1, c] - pos[:, 0, c] for c in range(3)]
    b = [pos[:, 2, c] - pos[:, 0, c] for c in range(3)]
    return np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def column_lengths(v) -> np.ndarray:
    """(m,) Euclidean length of each column of the (3, m) ``v`` (``corner_cross``'s layout): np.linalg.norm's sum."""
    return np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def face_subdivisions(tri_pos, triangle_face, face_count, patch_size):
    """(T,) k of each triangle's k x k grid: its face's (face_grid_sizes)."""
    return face_grid_sizes(tri_pos, triangle_face, face_count, patch_size).astype(np.int64)[triangle_face]


def _by_value(values, selected):
    for value in np.unique(values[selected]):
        yield value, np.flatnonzero((values == value) & selected)


def _template(k: int):
    """Barycentric grid (i, j) / k and the sub-triangles over it, counter-clockwise."""
    ij = np.array([(i, j) for i in range(k + 1) for j in range(k + 1 - i)], dtype=np.int64)
    index = {tuple(p): n for n, p in enumerate(ij)}
    tris = []
    for i in range(k):
        for j in range(k - i):
            tris.append((index[i, j], index[i + 1, j], index[i, j + 1]))
            if i + j < k - 1:
                tris.append((index[i + 1, j], index[i + 1, j + 1], index[i, j + 1]))
    return ij, np.array(tris, dtype=np.int64)


def _subdivide(tri_pos, tri_points, k, triangles) -> PatchPiece:
    """Triangles ``triangles`` (m,) cut k x k times each: a piece with the fields of polygons.PatchPiece."""
    ij, sub = _template(k)
    weights = np.stack([1.0 - ij.sum(axis=1) / k, ij[:, 0] / k, ij[:, 1] / k], axis=1)  # on corners a, b, c
    pts = np.einsum("gc,mcd->mgd", weights, tri_pos)
    m, g = len(tri_pos), len(ij)
    corners = sub[None] + (np.arange(m) * g)[:, None, None]
    src = np.full((m, g), -1, dtype=np.int64)
    for grid_index, corner in ((0, 0), (g - 1, 1), (k, 2)):
        src[:, grid_index] = tri_points[:, corner]
    return PatchPiece(
        pts.reshape(-1, 3),
        corners.reshape(-1, 3),
        src.reshape(-1),
        np.repeat(triangles, g),
        np.repeat(triangles, len(sub)),
        np.tile(np.arange(len(sub)), m),
        np.tile(weights[sub], (m, 1, 1)),
    )


def _smoothing_groups(scene: Scene, crease_rad: float, welded_point_ids) -> np.ndarray:
    """(T,) int64 smoothing group of each triangle: connected over shared edges whose faces' normals differ
    by less than ``crease_rad``, within one mesh. An edge is shared where its corners' ``welded_point_ids``
    (Scene.welded_point_ids) are: faces that do not share their points smooth into each other as faces that
    do. trimesh's functions, not a Trimesh: its cached properties re-hash the corner arrays on every access."""
    group = np.zeros(len(scene.triangles), dtype=np.int64)
    next_label = 0
    for mesh in scene.meshes:
        sel = np.flatnonzero(
            (scene.triangle_face >= mesh.first_face) & (scene.triangle_face < mesh.first_face + mesh.face_count)
        )
        if sel.size == 0:
            continue
        corners = scene.triangles[sel]
        adjacency = trimesh.graph.face_adjacency(faces=welded_point_ids[corners])
        unit, valid = trimesh.triangles.normals(scene.points[corners])
        normals = np.zeros((len(sel), 3))  # a degenerate triangle's is zero, as in Trimesh.face_normals
        normals[valid] = unit
        smooth = adjacency[trimesh.geometry.vector_angle(normals[adjacency]) < crease_rad]
        labels = trimesh.graph.connected_component_labels(smooth, node_count=len(sel))
        group[sel] = labels + next_label
        next_label += int(labels.max()) + 1
    return group


def _weld(points, group, source_point, diagonal):
    """(vertices, remap of ``points`` onto them, (V,) one scene point per vertex or -1, (K, 2) (vertex, point)
    rows of the further scene points a vertex sits on, or None): ``points`` welded within each smoothing group
    at a WELD_QUANTUM_REL x ``diagonal`` quantum, as Scene.welded_point_ids. A vertex sits on several scene points
    where its group joins faces that do not share their points."""
    quantum = max(diagonal, 1e-30) * WELD_QUANTUM_REL
    key = np.concatenate([group[:, None], np.round(points / quantum).astype(np.int64)], axis=1)
    _, first, remap = np.unique(key, axis=0, return_index=True, return_inverse=True)
    remap = remap.reshape(-1)
    vertex_source = np.full(len(first), -1, dtype=np.int64)
    has_source = source_point >= 0
    on, point = remap[has_source], source_point[has_source]
    vertex_source[on] = point
    more = point != vertex_source[on]
    more_points = np.unique(np.column_stack([on[more], point[more]]), axis=0) if more.any() else None
    return points[first], remap, vertex_source, more_points


def vertex_point_pairs(patches: Patches, vertices=None) -> tuple[np.ndarray, np.ndarray]:
    """((K,) vertex, (K,) scene point): every scene point each patch vertex sits on (vertex_source_point and
    vertex_more_points), of the vertices where the (V,) bool ``vertices`` is set, or of all."""
    vertex = np.flatnonzero(patches.vertex_source_point >= 0)
    point = patches.vertex_source_point[vertex]
    if patches.vertex_more_points is not None:
        vertex = np.concatenate([vertex, patches.vertex_more_points[:, 0]])
        point = np.concatenate([point, patches.vertex_more_points[:, 1]])
    if vertices is not None:
        keep = vertices[vertex]
        vertex, point = vertex[keep], point[keep]
    return vertex, point


def corner_attribute(patches: Patches, per_triangle_corner) -> np.ndarray:
    """Interpolate a (T, 3, d) per-triangle-corner attribute to the patches' corners: (n, 3, d)."""
    return np.einsum("nck,nkd->ncd", patches.bary, per_triangle_corner[patches.triangle])


def empty_patches(patch_size: float) -> Patches:
    """No patches (and an empty ray surface): what a stage with nothing to trace, or a scene of clusters only, holds."""
    p = Patches(
        np.zeros((0, 3)),
        np.zeros((0, 3), np.int64),
        np.zeros(0, np.int64),
        np.zeros(0),
        np.zeros((0, 3)),
        np.zeros(0, np.int64),
        patch_size,
        np.zeros(0, np.uint32),
        twin=np.zeros(0, np.int64),
        triangle=np.zeros(0, np.int64),
        bary=np.zeros((0, 3, 3)),
    )
    p.ray_triangles, p.ray_first_patch, p.ray_subdivisions = (
        np.zeros((0, 3, 3)),
        np.zeros(0, np.int64),
        np.zeros(0, np.int64),
    )
    return p
