"""Well-shaped patches for faces the k x k grid would cut into needles.

patches.py cuts every triangle of a face k x k times, k set by the face's
longest edge. That is right for squares and compact triangles, but it
multiplies slivers: a 128-gon disk, fan-triangulated, would become ~10^5
needle patches, and a 100:1 strip (trim, a plank's edge) 100 times the patches
its area needs. A flat face for which
the grid would make more than WASTE_RATIO times the patches of an equilateral
lattice is meshed anew instead: its boundary sampled at the lattice spacing,
the lattice inside (kept half a spacing clear of the boundary), and the
Delaunay triangulation of those points, which for a convex polygon covers it
exactly. A unit 128-gon disk at the default patch size (1/24 of the disk
pair's diagonal) gets 852 patches. A concave face (ear-clipped by usd_in, whose
ears can be slivers too) keeps the Delaunay triangles whose centroids lie inside
it, if they tile it exactly (their areas sum to the polygon's); else the grid.

Each new patch keeps a source triangle, the face's fan triangle holding its
centroid, and its corners' barycentric weights on that triangle. On a flat
face these extend affinely past the triangle, so UVs, normals and textures
interpolate as they would on the fan.
"""

from typing import NamedTuple

import numpy as np

from .scene import Scene

# Remesh where the grid would make more than this many times the lattice's patches:
# a 4:1 quad (grid 2.1x) is remeshed, the Cornell box's 2:1 block sides (1.25x) are not.
WASTE_RATIO = 2.0
PLANAR_TOLERANCE = 1e-6  # x (size + |coordinates|): corners this far off the face's plane make it not flat
CLEARANCE = 0.5  # lattice points this many spacings from the boundary and nearer are dropped
# Lattice spacing / patch size: equilateral patches of this side have the area of
# the k x k grid's right triangles on a square (a quarter of the patch size squared),
# and their longest edges, by the boundary, come to about 1.2 patch sizes.
LATTICE_SPACING = 0.76


class PatchPiece(NamedTuple):
    """Patches before welding, as the grid (patches.py) and the lattice (here) make them."""

    points: np.ndarray  # (P, 3) float64
    corners: np.ndarray  # (s, 3) int64 into points, counter-clockwise from the front
    source_point: np.ndarray  # (P,) int64 scene point under each point (the polygon's corners), else -1
    point_triangle: np.ndarray  # (P,) int64 a scene triangle of the face (for its smoothing group)
    patch_triangle: np.ndarray  # (s,) int64 the fan triangle holding each patch's centroid
    sub_index: np.ndarray  # (s,) int64 rank of the patch among those of its source triangle
    bary: np.ndarray  # (s, 3, 3) corner weights on the source triangle's corners


def lattice_remesh(scene: Scene, face_spacing: np.ndarray, grid_patches: np.ndarray) -> tuple[np.ndarray, list]:
    """(mask of remeshed faces (F,), their PatchPieces).

    ``face_spacing``: (F,) patch size per face; ``grid_patches``: (F,) patches the k x k grid would make.
    """
    order = np.argsort(scene.triangle_face, kind="stable")
    tri_count = np.bincount(scene.triangle_face, minlength=scene.face_count)
    first = np.concatenate([[0], np.cumsum(tri_count)[:-1]])
    spacing = LATTICE_SPACING * np.asarray(face_spacing, dtype=np.float64)
    # Area alone undercounts the lattice (its boundary ring), so this only preselects.
    lattice_lower = _face_area(scene) / (np.sqrt(3.0) / 4.0 * spacing**2)
    candidates = np.flatnonzero(
        (grid_patches > tri_count) & (grid_patches > WASTE_RATIO * np.maximum(lattice_lower, 1.0))
    )
    remeshed = np.zeros(scene.face_count, dtype=bool)
    pieces = []
    for face in candidates:
        triangles = order[first[face] : first[face] + tri_count[face]]
        piece = _remesh_face(scene, triangles, float(spacing[face]))
        if piece is not None and grid_patches[face] > WASTE_RATIO * len(piece.corners):
            remeshed[face] = True
            pieces.append(piece)
    return remeshed, pieces


def _face_area(scene: Scene) -> np.ndarray:
    a, b, c = (scene.points[scene.triangles[:, k]] for k in range(3))
    return np.bincount(
        scene.triangle_face, weights=0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1), minlength=scene.face_count
    )


def boundary_loop(corners: np.ndarray) -> np.ndarray | None:
    """The one boundary cycle of triangles ``corners`` (m, 3), in their winding; None if there is not exactly one."""
    directed = np.concatenate([corners[:, [0, 1]], corners[:, [1, 2]], corners[:, [2, 0]]])
    inner = {(int(a), int(b)) for a, b in directed}
    following = {}
    for a, b in directed:
        if (int(b), int(a)) not in inner:
            if int(a) in following:
                return None  # the boundary touches itself
            following[int(a)] = int(b)
    if not following:
        return None
    loop = [next(iter(following))]
    while len(loop) <= len(following):
        step = following.get(loop[-1])
        if step is None or step == loop[0]:
            break
        loop.append(step)
    return np.array(loop, dtype=np.int64) if len(loop) == len(following) else None


def _remesh_face(scene: Scene, triangles: np.ndarray, spacing: float) -> PatchPiece | None:
    loop = boundary_loop(scene.triangles[triangles])
    if loop is None or len(loop) < 3:
        return None
    corners3 = scene.points[loop]
    frame = _plane_frame(scene.points[scene.triangles[triangles]])
    if frame is None:
        return None
    origin, u, v, normal = frame
    size = float(np.ptp(corners3, axis=0).max())
    # Relative to the size, and to the coordinates too: USD points are float32.
    if np.abs((corners3 - origin) @ normal).max() > PLANAR_TOLERANCE * (size + np.abs(corners3).max()):
        return None  # not flat
    corners2 = np.stack([(corners3 - origin) @ u, (corners3 - origin) @ v], axis=1)
    convex = _is_convex(corners2, size)
    if not convex and not _signed_area(corners2) > 0:
        return None
    edge_points3, edge_points2 = _edge_samples(corners3, corners2, spacing)
    inner2 = _lattice_inside(corners2, spacing) if convex else _lattice_inside_concave(corners2, spacing)
    points2 = np.concatenate([corners2, edge_points2, inner2])
    points3 = np.concatenate([corners3, edge_points3, origin + inner2[:, :1] * u + inner2[:, 1:] * v])
    patch_corners = _delaunay(points2, spacing)
    if patch_corners is not None and not convex:
        patch_corners = _inside_only(points2, patch_corners, corners2)
    if patch_corners is None:
        return None
    source_tri, bary = _source_triangles(scene, triangles, loop, corners2, points2, patch_corners)
    source_point = np.concatenate([loop, np.full(len(points2) - len(loop), -1, dtype=np.int64)])
    return PatchPiece(
        points3,
        patch_corners,
        source_point,
        np.full(len(points2), triangles[0]),
        source_tri,
        _rank_within(source_tri),
        bary,
    )


def _plane_frame(triangle_positions):
    """(origin, u, v, front normal) of the face's plane, or None if it has no area."""
    a, b, c = triangle_positions[:, 0], triangle_positions[:, 1], triangle_positions[:, 2]
    summed = np.cross(b - a, c - a).sum(axis=0)
    length = np.linalg.norm(summed)
    if not length > 0:
        return None
    normal = summed / length
    origin = triangle_positions[0, 0]
    edge = triangle_positions[0, 1] - origin
    u = edge - normal * (edge @ normal)
    if not np.linalg.norm(u) > 0:
        return None
    u /= np.linalg.norm(u)
    return origin, u, np.cross(normal, u), normal


def _is_convex(corners2, size) -> bool:
    """Counter-clockwise and no reflex corner (collinear corners allowed)."""
    d1 = np.roll(corners2, -1, axis=0) - corners2
    d2 = np.roll(d1, -1, axis=0)
    turn = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    return bool(np.all(turn >= -1e-12 * size * size))


def _signed_area(corners2) -> float:
    x, y = corners2[:, 0], corners2[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _inside(points2, corners2) -> np.ndarray:
    """Even-odd point-in-polygon test, vectorised over the edges."""
    a, b = corners2, np.roll(corners2, -1, axis=0)
    x, y = points2[:, :1], points2[:, 1:]
    spans = (a[None, :, 1] > y) != (b[None, :, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        crossing_x = a[None, :, 0] + (y - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (
            b[None, :, 1] - a[None, :, 1]
        )
    return (np.count_nonzero(spans & (x < crossing_x), axis=1) % 2) == 1


def _distance_to_edges(points2, corners2) -> np.ndarray:
    a, b = corners2, np.roll(corners2, -1, axis=0)
    d = b - a
    t = np.clip(
        ((points2[:, None, :] - a[None]) * d[None]).sum(axis=2) / np.maximum((d * d).sum(axis=1), 1e-300)[None],
        0.0,
        1.0,
    )
    return np.linalg.norm(points2[:, None, :] - (a[None] + t[:, :, None] * d[None]), axis=2).min(axis=1)


def _lattice_inside_concave(corners2, spacing):
    """The equilateral lattice over the bounding box, kept where inside and CLEARANCE * spacing clear of every edge."""
    row_step = spacing * np.sqrt(3.0) / 2.0
    lo, hi = corners2.min(axis=0), corners2.max(axis=0)
    y = np.arange(lo[1], hi[1] + row_step, row_step)
    x = np.arange(lo[0], hi[0] + spacing, spacing)
    grid = np.stack(
        np.broadcast_arrays(x[None, :] + 0.5 * spacing * (np.arange(len(y)) % 2)[:, None], y[:, None]), axis=2
    ).reshape(-1, 2)
    keep = np.zeros(len(grid), dtype=bool)
    chunk = max(1, (1 << 20) // len(corners2))  # points x edges temporaries stay a few MB
    for start in range(0, len(grid), chunk):
        part = grid[start : start + chunk]
        keep[start : start + chunk] = _inside(part, corners2) & (
            _distance_to_edges(part, corners2) > CLEARANCE * spacing
        )
    return grid[keep]


def _inside_only(points2, triangles, corners2):
    """The Delaunay triangles inside a concave polygon, or None unless they tile it exactly.

    Delaunay covers the convex hull; the triangles over the notches go by their
    centroids. A triangle that straddles the boundary (a boundary segment that is
    not a Delaunay edge, possible by a reflex corner) shows as a wrong total
    area, and the face then keeps the grid.
    """
    inside = triangles[_inside(points2[triangles].mean(axis=1), corners2)]
    p = points2[inside]
    area = (
        0.5
        * np.abs(
            (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
            - (p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0])
        ).sum()
    )
    target = _signed_area(corners2)
    return inside if abs(area - target) <= 1e-9 * target else None


def _edge_samples(corners3, corners2, spacing):
    """Points along each edge, at most ``spacing`` apart (the corners themselves excluded)."""
    out3, out2 = [], []
    for i in range(len(corners2)):
        j = (i + 1) % len(corners2)
        pieces = int(np.ceil(np.linalg.norm(corners2[j] - corners2[i]) / spacing - 1e-9))
        t = (np.arange(1, max(pieces, 1)) / max(pieces, 1))[:, None]
        out3.append(corners3[i] + t * (corners3[j] - corners3[i]))
        out2.append(corners2[i] + t * (corners2[j] - corners2[i]))
    return np.concatenate(out3), np.concatenate(out2)


def _lattice_inside(corners2, spacing):
    """Equilateral lattice points at least CLEARANCE * spacing inside every edge (a convex, CCW polygon).

    Each lattice row meets the polygon shrunk by the clearance in one interval,
    found from the edges' half-planes: O(rows x edges), not O(points x edges).
    """
    a, b = corners2, np.roll(corners2, -1, axis=0)
    length = np.linalg.norm(b - a, axis=1)
    keep = length > 0
    inward = np.stack([-(b - a)[keep, 1], (b - a)[keep, 0]], axis=1) / length[keep, None]
    bound = (inward * a[keep]).sum(axis=1) + CLEARANCE * spacing  # inward . p >= bound on every edge
    row_step = spacing * np.sqrt(3.0) / 2.0
    lo, hi = corners2.min(axis=0), corners2.max(axis=0)
    y = np.arange(lo[1], hi[1] + row_step, row_step)
    rhs = bound[None, :] - inward[None, :, 1] * y[:, None]  # inward_x * x >= rhs, per row and edge
    nx = inward[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        left = np.where(nx > 1e-12, rhs / nx, -np.inf).max(axis=1)
        right = np.where(nx < -1e-12, rhs / nx, np.inf).min(axis=1)
    flat = np.abs(nx) <= 1e-12
    right[np.any(flat & (rhs > 0), axis=1)] = -np.inf  # a horizontal edge's clearance excludes the row
    offset = lo[0] + 0.5 * spacing * (np.arange(len(y)) % 2)
    first = np.ceil((left - offset) / spacing)
    count = np.maximum(np.floor((right - offset) / spacing) - first + 1, 0).astype(np.int64)
    row = np.repeat(np.arange(len(y)), count)
    step = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    return np.stack([offset[row] + (first[row] + step) * spacing, y[row]], axis=1)


def _delaunay(points2, spacing):
    """Counter-clockwise Delaunay triangles of the points, without zero-area ones."""
    from scipy.spatial import Delaunay, QhullError

    try:
        tris = Delaunay(points2).simplices.astype(np.int64)
    except QhullError:  # degenerate input: the grid will do
        return None
    p = points2[tris]
    area2 = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 1, 1] - p[:, 0, 1]) * (
        p[:, 2, 0] - p[:, 0, 0]
    )
    tris[area2 < 0] = tris[area2 < 0][:, [0, 2, 1]]
    return tris[np.abs(area2) > 1e-12 * spacing * spacing]


def _source_triangles(scene, triangles, loop, corners2, points2, patch_corners):
    """Per patch: the fan triangle holding its centroid (most inside), and its corners' weights on it."""
    position = {int(p): k for k, p in enumerate(loop)}
    fan2 = corners2[np.vectorize(position.get)(scene.triangles[triangles])]  # (T, 3, 2)
    edges = np.stack([fan2[:, 1] - fan2[:, 0], fan2[:, 2] - fan2[:, 0]], axis=2)  # (T, 2, 2) columns b - a, c - a
    usable = (
        np.abs(np.linalg.det(edges)) > 1e-12 * np.ptp(corners2, axis=0).max() ** 2
    )  # collinear corners: empty triangles
    inverse = np.zeros_like(edges)
    inverse[usable] = np.linalg.inv(edges[usable])
    centroid = points2[patch_corners].mean(axis=1)
    best = np.empty(len(centroid), dtype=np.int64)
    chunk = max(1, (1 << 20) // len(fan2))  # patches x triangles x 3 weights stays ~25 MB
    for lo in range(0, len(centroid), chunk):
        lam = np.einsum("tij,ptj->pti", inverse, centroid[lo : lo + chunk, None, :] - fan2[None, :, 0])
        least = np.minimum(1.0 - lam.sum(axis=2), lam.min(axis=2))  # the smallest barycentric weight
        best[lo : lo + chunk] = np.argmax(np.where(usable[None], least, -np.inf), axis=1)
    rel = points2[patch_corners] - fan2[best][:, None, 0]  # (P, 3 corners, 2)
    lam_c = np.einsum("pij,pcj->pci", inverse[best], rel)
    return triangles[best], np.concatenate([1.0 - lam_c.sum(axis=2, keepdims=True), lam_c], axis=2)


def _rank_within(groups):
    """0, 1, 2, ... within each group value, in order of appearance."""
    order = np.argsort(groups, kind="stable")
    sorted_groups = groups[order]
    starts = np.flatnonzero(np.r_[True, sorted_groups[1:] != sorted_groups[:-1]])
    rank = np.empty(len(groups), dtype=np.int64)
    rank[order] = np.arange(len(groups)) - np.repeat(starts, np.diff(np.r_[starts, len(groups)]))
    return rank
