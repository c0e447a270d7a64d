"""Planar regions of clustered faces, traced as the few triangles of their union, and the point location
that finds the source triangle under a hit.

Rays cost what the BVH they traverse costs, and a dense mesh's BVH is deep. Where clustered source
faces are coplanar their union is a planar polygon, possibly with holes, and any triangulation of it
is the same surface: the same occlusion and the same hits. Its triangles need not follow the clusters'
staircase outlines (a cluster is a set of whole source faces): a region spans many clusters, its
triangles are few and well shaped, and a hit on it finds its patch by point location instead: the
source triangle under the hit point, through a uniform grid of cells over the region's plane, and that
triangle's patch (``Patches.ray_located_patch``).

The regions are the scene's, not a bake's: they cover the faces that the unrefined clustering puts in
clusters (warprad.clusters), which stay in clusters (down to one face) or, one-triangle faces, patches of
their triangle at any refinement, so the pilots and the bake share one region surface and only the located
triangles' patches change.

``planar_regions`` cuts those faces into regions: connected over shared edges whose faces lie within
the tolerance of each other's planes, then bisected until every member corner lies within the
tolerance of its region's plane (through its area centroid, along its area-weighted normal) and every
member faces that normal. ``ray_regions`` triangulates them (warprad.ray_merge.merge_coplanar, which
checks the result covers exactly the members' union; a region it refuses is bisected and tried again)
and builds the cell grids. Units: positions, tolerances and cell sizes in stage units.
"""

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import warp as wp

from .clusters import _bincount, _components, _pairs_among
from .patches import column_lengths, corner_cross
from .ranking import unique_ints
from .ray_merge import corner_offsets, rows_of
from .warp_setup import FORWARD_ONLY, host_array, init_warp, over_row_ranges

wp.set_module_options(FORWARD_ONLY)

MAX_SPLIT_ROUNDS = 40  # bisections of regions not yet planar; faces still in one after them are traced as they are
MAX_MERGE_ROUNDS = 4  # bisections of regions the triangulation refuses (a pinched or non-manifold boundary)
CELL_SCALE = 0.5  # cell side / the side of a square of a located triangle's mean area x 2 (half a quad's side)
MAX_CELLS_PER_TRIANGLE = 8  # a region whose bounding box holds more cells than this per triangle gets larger cells
MERGE_CHUNK = 1 << 19  # triangles per merge_coplanar call (whole regions): bounds its temporaries on dense meshes


@dataclass
class RayRegions:
    """The merged planar regions of a scene's clustered faces: their triangles (rows of the ray surface)
    and, per region, a uniform grid of square cells in its plane listing the located triangles (scene
    triangles) that overlap each cell. Plain data, the same for every Patches of one scene and patch size."""

    triangles: np.ndarray  # (R, 3, 3) float64 world positions: the regions' triangulations
    triangle_region: np.ndarray  # (R,) int64 region of each
    origin: np.ndarray  # (G, 3) float64: the corner of each region's cell grid
    axis_u: np.ndarray  # (G, 3) float64 unit, in the region's plane
    axis_v: np.ndarray  # (G, 3) float64 unit, in the plane, normal x axis_u
    cell_size: np.ndarray  # (G,) float64 side of a cell
    cells_u: np.ndarray  # (G,) int64 cells along axis_u
    cells_v: np.ndarray  # (G,) int64 cells along axis_v
    cell_first: np.ndarray  # (G,) int64 index of each region's first cell (row-major, v rows of u cells)
    cell_start: np.ndarray  # (C + 1,) int64 CSR cell -> entries
    cell_entry: np.ndarray  # (E,) int32 located triangle (index into located_triangle) of each entry
    located_triangle: np.ndarray  # (L,) int64 scene triangle, ascending
    located_xy: np.ndarray  # (L, 3, 2) float64 its corners in its region's (axis_u, axis_v) frame from origin

    @property
    def count(self) -> int:
        return int(len(self.origin))


@wp.kernel
def level_pairs(
    pairs: wp.array2d(dtype=wp.int64),
    normal: wp.array(dtype=wp.vec3d),
    centroid: wp.array(dtype=wp.vec3d),
    tolerance: wp.float64,
    first: int,
    level: wp.array(dtype=wp.int8),
):
    """Pair ``first + tid``: 1 where each face's centroid lies within ``tolerance`` of the other's plane and
    the normals face the same side."""
    i = first + wp.tid()
    na = normal[pairs[i, 0]]
    nb = normal[pairs[i, 1]]
    d = centroid[pairs[i, 1]] - centroid[pairs[i, 0]]
    near_a = wp.abs(d[0] * na[0] + d[1] * na[1] + d[2] * na[2]) <= tolerance
    near_b = wp.abs(d[0] * nb[0] + d[1] * nb[1] + d[2] * nb[2]) <= tolerance
    level[i] = wp.int8(0)
    if near_a and near_b and na[0] * nb[0] + na[1] * nb[1] + na[2] * nb[2] > wp.float64(0.0):
        level[i] = wp.int8(1)


@wp.kernel
def triangle_reach_and_bend(
    corners: wp.array(dtype=wp.vec3d),
    face_row: wp.array(dtype=wp.int64),
    normal: wp.array(dtype=wp.vec3d),
    centroid: wp.array(dtype=wp.vec3d),
    first: int,
    reach: wp.array(dtype=wp.float64),
    bend: wp.array(dtype=wp.float64),
):
    """Triangle ``first + tid``: its corners' largest distance from its face's centroid and from its face's
    plane."""
    t = first + wp.tid()
    f = face_row[t]
    n = normal[f]
    c = centroid[f]
    far = wp.float64(0.0)
    off = wp.float64(0.0)
    for k in range(3):
        o = corners[3 * t + k] - c
        far = wp.max(far, o[0] * o[0] + o[1] * o[1] + o[2] * o[2])
        off = wp.max(off, wp.abs(o[0] * n[0] + o[1] * n[1] + o[2] * n[2]))
    reach[t] = wp.sqrt(far)
    bend[t] = off


ROWS_PER_LAUNCH = 1 << 18  # rows per launch of the per-pair and per-triangle kernels: balanced across the threads


def planar_regions(area, normal, centroid, pairs, pos, face_row, tolerance) -> np.ndarray:
    """(N,) int64 region of each of N faces (0 .. G - 1): connected over ``pairs`` (E, 2) of rows sharing an
    edge where each face's centroid lies within ``tolerance`` of the other's plane, then bisected until each
    region is planar (every corner within ``tolerance`` of its plane, every face facing its normal).

    ``area`` (N,), ``normal`` (N, 3) unit and ``centroid`` (N, 3): the faces' own; ``pos`` (T, 3, 3) the corners
    of their triangles and ``face_row`` (T,) the face (row) of each. Faces that no bisection makes planar end in
    regions of one face."""
    n = len(area)
    device = init_warp("cpu")
    normal_wp = host_array(normal, wp.vec3d, device)
    centroid_wp = host_array(centroid, wp.vec3d, device)
    if len(pairs):
        level = wp.empty(len(pairs), dtype=wp.int8, device=device)
        pairs_wp = host_array(pairs, wp.int64, device)

        def test(lo, hi):  # a range of pairs: each writes its own rows
            inputs = [pairs_wp, normal_wp, centroid_wp, float(tolerance), lo]
            wp.launch(level_pairs, dim=hi - lo, inputs=inputs, outputs=[level], device=device)

        over_row_ranges(device, __name__, len(pairs), ROWS_PER_LAUNCH, test)
        pairs = pairs[level.numpy().view(bool)]
    reach, bend = _reach_and_bend(normal_wp, centroid_wp, pos, face_row, device)
    labels = _components(np.zeros(n, dtype=np.int64), pairs, n)
    # Only the faces of labels cut in the last round can be in a bad label: each round looks at those alone.
    active, active_pairs = np.arange(n), pairs
    for cut_round in range(MAX_SPLIT_ROUNDS + 1):
        every = len(active) == n  # the first round's: every face, read in place
        local = unique_ints(labels if every else labels[active], inverse=True)[1]
        faces = [v if every else v[active] for v in (area, normal, centroid, reach, bend)]
        bad = _not_planar(local, *faces, tolerance)
        del faces
        if not bad.any():
            break
        keep = bad[local]
        rows = np.flatnonzero(keep)
        active_pairs = _pairs_among(active_pairs, rows, len(active))
        active = active[rows]
        if cut_round == MAX_SPLIT_ROUNDS:  # still not planar: each face alone
            labels[active] = labels.max() + 1 + np.arange(len(active))
            break
        cut = _bisect(unique_ints(local[rows], inverse=True)[1], None, area[active], centroid[active], active_pairs)
        labels[active] = labels.max() + 1 + cut
    # Numbered by each region's lowest face, as connected components are.
    labels = unique_ints(labels, inverse=True)[1]
    starts = _run_starts(labels)  # a run's first face is its lowest
    lowest = np.full(int(labels.max()) + 1, n, dtype=np.int64)
    np.minimum.at(lowest, labels[starts], starts)
    rank = np.empty_like(lowest)
    rank[np.argsort(lowest)] = np.arange(len(lowest))
    return rank[labels]


def _reach_and_bend(normal, centroid, pos, face_row, device):
    """((N,), (N,)): each face's corners' largest distance from its centroid and from its own plane, over its
    triangles ``pos`` (T, 3, 3) (``face_row`` (T,) the face of each, every face having some; ``normal`` and
    ``centroid``: the faces' own, as Warp arrays), per triangle by kernel triangle_reach_and_bend."""
    n, count = len(normal), len(pos)
    reach_t = wp.empty(count, dtype=wp.float64, device=device)
    bend_t = wp.empty(count, dtype=wp.float64, device=device)
    corners = host_array(pos.reshape(-1, 3), wp.vec3d, device)
    rows = host_array(face_row, wp.int64, device)

    def measure(lo, hi):  # a range of triangles: each writes its own rows
        inputs = [corners, rows, normal, centroid, lo]
        wp.launch(triangle_reach_and_bend, dim=hi - lo, inputs=inputs, outputs=[reach_t, bend_t], device=device)

    over_row_ranges(device, __name__, count, ROWS_PER_LAUNCH, measure)
    return (
        _run_extreme(reach_t.numpy(), face_row, n, np.maximum),
        _run_extreme(bend_t.numpy(), face_row, n, np.maximum),
    )


def _planes(labels, area, normal, centroid):
    """((G, 3) unit area-weighted normal, (G, 3) area centroid) of each label."""
    count = int(labels.max()) + 1
    total = np.maximum(_bincount(labels, weights=area, minlength=count), 1e-300)
    mean = np.stack([_bincount(labels, weights=area * normal[:, c], minlength=count) for c in range(3)], axis=1)
    length = np.linalg.norm(mean, axis=1)
    mean = np.divide(mean, length[:, None], out=np.zeros_like(mean), where=length[:, None] > 0)
    centre = np.stack([_bincount(labels, weights=area * centroid[:, c], minlength=count) for c in range(3)], axis=1)
    return mean, centre / total[:, None]


def _not_planar(labels, area, normal, centroid, reach, bend, tolerance) -> np.ndarray:
    """(G,) bool: labels of two or more faces with a corner possibly off their plane by more than ``tolerance``,
    or a face not facing the plane's normal.

    A corner p of face f (centroid c_f, normal n_f) lies off the plane (n, c) by |n . (p - c)|, at most
    |n . (c_f - c)| + |n - n_f| ``reach``_f + ``bend``_f: a bound per face, not per corner, and within a
    rounding of the exact height on the small faces this is for (|n - n_f| ~ 1e-7 on planar ones)."""
    count = int(labels.max()) + 1
    plane_normal, centre = _planes(labels, area, normal, centroid)
    starts = _run_starts(labels)
    n = rows_of(plane_normal, labels, starts)
    height = np.abs(np.einsum("fd,fd->f", centroid - rows_of(centre, labels, starts), n))
    height += column_lengths((n - normal).T) * reach + bend
    bad = _run_extreme(height, labels, count, np.maximum, starts) > tolerance
    bad[labels[np.einsum("fd,fd->f", normal, n) <= 0]] = True
    return bad & (np.bincount(labels, minlength=count) >= 2)


def _bisect(labels, bad, area, centroid, pairs) -> np.ndarray:
    """Labels with each ``bad`` one (every one where ``bad`` is None) cut at its area centroid across the axis its
    face centroids spread most along, then split into connected parts; faces no cut separates (coincident
    centroids) become their own."""
    count = int(labels.max()) + 1 if bad is None else len(bad)
    bad = np.ones(count, dtype=bool) if bad is None else bad
    starts = _run_starts(labels)
    spread = np.empty((count, 3))
    for c in range(3):
        along = np.ascontiguousarray(centroid[:, c])
        spread[:, c] = _run_extreme(along, labels, count, np.maximum, starts)
        spread[:, c] -= _run_extreme(along, labels, count, np.minimum, starts)
    axis = np.argmax(spread, axis=1)
    total = np.maximum(_bincount(labels, weights=area, minlength=count), 1e-300)
    along = centroid[np.arange(len(labels)), axis[labels]]
    centre = _bincount(labels, weights=area * along, minlength=count) / total
    side = (along > centre[labels]) & bad[labels]
    ones = np.bincount(labels, weights=side, minlength=count)
    stuck = bad & ((ones == 0) | (ones == np.bincount(labels, minlength=count)))
    out = 2 * labels + side
    alone = np.flatnonzero(stuck[labels])
    out[alone] = out.max() + 1 + np.arange(len(alone))
    return _components(out, pairs, len(labels))


def ray_regions(pos, welded, face_row, area, normal, centroid, pairs, triangle, tolerance):
    """(RayRegions or None where no region merges): the planar regions of N faces, triangulated.

    ``pos`` (T, 3, 3): the faces' triangles' corners (counter-clockwise from the front), ``welded`` (T, 3)
    their welded point ids, ``face_row`` (T,) the face (0 .. N - 1) of each, ``triangle`` (T,) its scene
    triangle (ascending); ``area``, ``normal``, ``centroid`` (N, ...) and ``pairs`` (E, 2) the faces' own, as
    ``planar_regions`` reads them."""
    labels = planar_regions(area, normal, centroid, pairs, pos, face_row, tolerance)
    merged_parts, owner_parts, region_of_triangle = [], [], np.full(len(triangle), -1, dtype=np.int64)
    regions = 0
    todo = np.arange(len(area))
    for attempt in range(MAX_MERGE_ROUNDS + 1):
        rows = np.flatnonzero(np.isin(face_row, todo, assume_unique=False)) if attempt else np.arange(len(face_row))
        group_of_face = np.full(len(area), -1, dtype=np.int64)
        values, group_of_face[todo] = unique_ints(labels[todo], inverse=True)
        group = group_of_face[face_row[rows]]
        order = np.argsort(group, kind="stable")
        rows, group = rows[order], group[order]
        merged, triangles, owner = _merge_in_chunks(pos, welded, rows, group, len(values), tolerance)
        done = np.flatnonzero(merged)
        if len(done):
            number = np.full(len(values), -1, dtype=np.int64)
            number[done] = regions + np.arange(len(done))
            merged_parts.append(triangles)
            owner_parts.append(number[owner])
            region_of_triangle[rows[merged[group]]] = number[group[merged[group]]]
            regions += len(done)
        # What the triangulation refused and holds enough faces to be worth cutting again: bisected.
        refused = ~merged & (np.bincount(group_of_face[todo], minlength=len(values)) >= 4)
        if attempt == MAX_MERGE_ROUNDS or not refused.any():
            break
        todo = todo[refused[group_of_face[todo]]]
        local = unique_ints(labels[todo], inverse=True)[1]
        sub = _bisect(local, None, area[todo], centroid[todo], _pairs_among(pairs, todo, len(area)))
        labels[todo] = labels.max() + 1 + sub
    if not regions:
        return None
    located = np.flatnonzero(region_of_triangle >= 0)
    return _with_cells(
        np.concatenate(merged_parts),
        np.concatenate(owner_parts),
        pos,
        located,
        region_of_triangle[located],
        triangle[located],
        regions,
    )


def _merge_in_chunks(pos, welded, rows, group, count, tolerance, chunk=MERGE_CHUNK):
    """ray_merge.merge_coplanar of the triangles ``rows`` of ``pos`` and ``welded`` in ``group`` (sorted, 0 ..
    ``count`` - 1), a run of whole groups of at most about ``chunk`` triangles (and a share of them per CPU core)
    at a time, the runs on one thread per core (NumPy's loops and sorts release the GIL): each group's result is
    its own, so the result is the one call's, and the edge keys and sorts of a dense mesh stay a chunk's size."""
    from .ray_merge import merge_coplanar

    chunk = max(1, min(chunk, -(-len(rows) // (os.cpu_count() or 1))))
    edges = np.searchsorted(group, np.arange(count + 1))
    cuts = [0]
    while cuts[-1] < count:  # the next cut: the last group boundary within a chunk of rows (one group at least)
        cut = int(np.searchsorted(edges, edges[cuts[-1]] + chunk, side="right")) - 1
        cuts.append(min(max(cuts[-1] + 1, cut), count))

    def merge(lo, hi):
        part = rows[edges[lo] : edges[hi]]
        merged, triangles, owner = merge_coplanar(
            pos[part], welded[part], group[edges[lo] : edges[hi]] - lo, hi - lo, tolerance
        )
        return merged, triangles, owner + lo

    parts = _on_threads(lambda run: merge(*run), list(zip(cuts[:-1], cuts[1:])))
    return tuple(np.concatenate([part[k] for part in parts]) for k in range(3))


def _with_cells(
    triangles, triangle_region, pos, located, located_region, located_triangle, count, chunk=1 << 18
) -> RayRegions:
    """RayRegions of the merged ``triangles`` and the located (source) triangles they stand for (rows ``located``
    of the corners ``pos``), with each region's cell grid: square cells of ``CELL_SCALE`` x sqrt(2 x its located
    triangles' mean area) (at most ``MAX_CELLS_PER_TRIANGLE`` cells per triangle over its bounding box), each
    listing the located triangles overlapping it. The located corners are read a chunk of rows at a time."""
    order = np.argsort(triangle_region, kind="stable")
    triangles, triangle_region = triangles[order], triangle_region[order]
    # Each region's frame: its merged triangles' normal (they are its plane's), and two axes in the plane.
    cross = 0.5 * corner_cross(triangles)
    normal = np.stack([_bincount(triangle_region, weights=cross[c], minlength=count) for c in range(3)], axis=1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    helper = np.where(np.abs(normal[:, :1]) > 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
    axis_u = np.cross(normal, helper)
    axis_u /= np.linalg.norm(axis_u, axis=1, keepdims=True)
    axis_v = np.cross(normal, axis_u)
    some_row = np.empty(count, dtype=np.int64)
    some_row[located_region] = np.arange(len(located_region))
    anchor = pos[located[some_row], 0]  # a point of each region
    xy, located_area = np.empty((len(located), 3, 2)), np.empty(len(located))
    # Located rows that are one run of scene rows (every clustered face merged) are read as slices of pos.
    run = len(located) > 0 and int(located[-1] - located[0]) + 1 == len(located)

    def measure(first):  # writes its own rows only; returns their least and most (u, v) per region
        rows = slice(first, first + chunk)
        end = min(first + chunk, len(located))
        corners = pos[located[0] + first : located[0] + end] if run else pos[located[rows]]
        region = located_region[rows]
        starts = _run_starts(region)
        rel = corner_offsets(corners, rows_of(anchor, region, starts))
        xy[rows, :, 0] = np.einsum("tcd,td->tc", rel, rows_of(axis_u, region, starts))
        xy[rows, :, 1] = np.einsum("tcd,td->tc", rel, rows_of(axis_v, region, starts))
        located_area[rows] = 0.5 * column_lengths(corner_cross(corners))
        lo = [_run_extreme(_min3(xy[rows, :, c]), region, count, np.minimum, starts) for c in range(2)]
        hi = [_run_extreme(_max3(xy[rows, :, c]), region, count, np.maximum, starts) for c in range(2)]
        return np.stack(lo, axis=1), np.stack(hi, axis=1)

    bounds = _on_threads(measure, range(0, len(located), chunk))
    lo = np.minimum.reduce([chunk_lo for chunk_lo, _ in bounds])
    hi = np.maximum.reduce([chunk_hi for _, chunk_hi in bounds])
    located_count = np.bincount(located_region, minlength=count)
    mean_area = _bincount(located_region, weights=located_area, minlength=count) / np.maximum(located_count, 1)
    size = CELL_SCALE * np.sqrt(2.0 * mean_area)
    extent = np.maximum(hi - lo, 1e-300)
    budget = MAX_CELLS_PER_TRIANGLE * located_count
    size = np.maximum(size, np.sqrt(extent[:, 0] * extent[:, 1] / budget))
    size = np.maximum(size, extent.max(axis=1) / (1 << 20))  # keeps the cell counts within int32 in any case
    cells_u = np.maximum(np.ceil(extent[:, 0] / size).astype(np.int64), 1)
    cells_v = np.maximum(np.ceil(extent[:, 1] / size).astype(np.int64), 1)
    cell_first = np.concatenate([[0], np.cumsum(cells_u * cells_v)])

    def shift(first):  # writes its own rows only
        rows = slice(first, first + chunk)
        xy[rows] -= lo[located_region[rows]][:, None]

    _on_threads(shift, range(0, len(located), chunk))
    origin = anchor + lo[:, :1] * axis_u + lo[:, 1:] * axis_v
    cell_start, cell_entry = _overlapping_cells(xy, located_region, size, cells_u, cells_v, cell_first)
    return RayRegions(
        triangles,
        triangle_region,
        origin,
        axis_u,
        axis_v,
        size,
        cells_u,
        cells_v,
        cell_first[:-1],
        cell_start,
        cell_entry,
        located_triangle,
        xy,
    )


@wp.kernel
def list_triangle_cells(
    xy: wp.array(dtype=wp.vec2d),
    region: wp.array(dtype=wp.int64),
    cell_size: wp.array(dtype=wp.float64),
    cells_u: wp.array(dtype=wp.int64),
    cells_v: wp.array(dtype=wp.int64),
    cell_first: wp.array(dtype=wp.int64),
    first: int,
    cell_count: wp.array(dtype=wp.int32),
    cursor: wp.array(dtype=wp.int64),
    cell_entry: wp.array(dtype=wp.int32),
    fill: int,
):
    """Located triangle ``first + tid``'s cells (see _overlapping_cells): counted into ``cell_count`` (``fill``
    0), or listed at ``cursor`` (each cell's next free entry) in ``cell_entry``. A launch covers a range of
    triangles: on a CPU one serial loop, so a range lists its triangles in ascending order; on a GPU in any."""
    t = first + wp.tid()
    r = region[t]
    h = cell_size[r]
    last_u = wp.float64(cells_u[r] - wp.int64(1))
    last_v = wp.float64(cells_v[r] - wp.int64(1))
    p0 = xy[3 * t]
    p1 = xy[3 * t + 1]
    p2 = xy[3 * t + 2]
    zero = wp.float64(0.0)
    i0 = wp.clamp(wp.floor(wp.min(wp.min(p0[0], p1[0]), p2[0]) / h), zero, last_u)
    i1 = wp.clamp(wp.ceil(wp.max(wp.max(p0[0], p1[0]), p2[0]) / h) - wp.float64(1.0), i0, last_u)
    j0 = wp.clamp(wp.floor(wp.min(wp.min(p0[1], p1[1]), p2[1]) / h), zero, last_v)
    j1 = wp.clamp(wp.ceil(wp.max(wp.max(p0[1], p1[1]), p2[1]) / h) - wp.float64(1.0), j0, last_v)
    signed = (p1[0] - p0[0]) * (p2[1] - p0[1]) - (p2[0] - p0[0]) * (p1[1] - p0[1])
    orient = wp.sign(signed)
    degenerate = signed == zero
    centre_u = i0 + wp.float64(0.5)
    centre_v = j0 + wp.float64(0.5)
    half = wp.float64(0.5) * h
    # Per edge, for a point p inside where n . p >= offset (n the inward normal, for either winding): the
    # reach n . (cell centre) + h/2 (|n_x| + |n_y|) - offset at the box's first cell, and its steps per cell.
    reach = wp.vec3d()
    step_u = wp.vec3d()
    step_v = wp.vec3d()
    slack = wp.vec3d()
    for k in range(3):
        p = p0
        q = p1
        if k == 1:
            p = p1
            q = p2
        elif k == 2:
            p = p2
            q = p0
        nx = -(q[1] - p[1]) * orient
        ny = (q[0] - p[0]) * orient
        spread = wp.abs(nx) + wp.abs(ny)
        reach[k] = nx * centre_u * h + ny * centre_v * h + half * spread - (nx * p[0] + ny * p[1])
        step_u[k] = nx * h
        step_v[k] = ny * h
        slack[k] = wp.float64(1e-9) * h * spread
    width = wp.int64(i1 - i0) + wp.int64(1)
    height = wp.int64(j1 - j0) + wp.int64(1)
    row_first = cell_first[r] + wp.int64(j0) * cells_u[r] + wp.int64(i0)
    for a_index in range(int(width)):
        a = wp.float64(a_index)
        c0 = reach[0] + a * step_u[0]
        c1 = reach[1] + a * step_u[1]
        c2 = reach[2] + a * step_u[2]
        for b_index in range(int(height)):
            b = wp.float64(b_index)
            # The box overlaps the triangle unless, for some edge, even its corner farthest along the inward
            # normal is not strictly inside; a degenerate triangle is listed in its whole box.
            keep = c0 + b * step_v[0] > slack[0] and c1 + b * step_v[1] > slack[1] and c2 + b * step_v[2] > slack[2]
            if keep or degenerate:
                cell = row_first + wp.int64(b_index) * cells_u[r] + wp.int64(a_index)
                if fill == 0:
                    wp.atomic_add(cell_count, cell, 1)
                else:
                    cell_entry[wp.atomic_add(cursor, cell, wp.int64(1))] = wp.int32(t)


@wp.kernel
def sort_cell_entries(cell_start: wp.array(dtype=wp.int64), first: int, cell_entry: wp.array(dtype=wp.int32)):
    """Cell ``first + tid``'s entries in ascending order (insertion sort: a cell lists a few triangles)."""
    c = first + wp.tid()
    lo = cell_start[c]
    end = cell_start[c + 1]
    i = lo + wp.int64(1)
    while i < end:
        value = cell_entry[i]
        j = i
        while j > lo and cell_entry[j - wp.int64(1)] > value:
            cell_entry[j] = cell_entry[j - wp.int64(1)]
            j -= wp.int64(1)
        cell_entry[j] = value
        i += wp.int64(1)


def _overlapping_cells(xy, region, size, cells_u, cells_v, cell_first, device="cpu"):
    """((C + 1,) int64 cell starts, (E,) int32 located triangle of each entry): each cell's located triangles,
    ascending, where a triangle lists the cells its bounding box (``xy`` (L, 3, 2) corners in its region's cell
    frame; ``region`` (L,) its region; cell ``size``, ``cells_u`` x ``cells_v`` cells from ``cell_first`` (G + 1,)
    per region) overlaps with positive area that no edge of it separates (2-D separating axes). A cell a triangle
    only touches along its border does not list it: a point of the cell's interior in it is in the cell's own
    triangles.

    A counting sort (kernel list_triangle_cells): on a CPU one range of triangles per core, each counted into
    its own counts and listed from its own cursors, after the ranges before it, so the lists come out ascending;
    on a GPU one range with atomic cursors, then each cell's list sorted (kernel sort_cell_entries)."""
    device = init_warp(device)
    count, cells = len(xy), int(cell_first[-1])
    if count >= 1 << 31:
        raise ValueError("ray_regions: more located triangles than int32 entries hold")
    inputs = [
        host_array(xy.reshape(-1, 2), wp.vec2d, device),
        host_array(region, wp.int64, device),
        host_array(size, wp.float64, device),
        host_array(cells_u, wp.int64, device),
        host_array(cells_v, wp.int64, device),
        host_array(cell_first, wp.int64, device),
    ]
    per_range = max(1, -(-count // ((os.cpu_count() or 1) if device.is_cpu else 1)))
    firsts = list(range(0, count, per_range))
    counts = {lo: wp.zeros(cells, dtype=wp.int32, device=device) for lo in firsts}
    # What a pass does not use (Warp arrays cannot be None): the counting pass's cursors and entries, the
    # listing pass's counts.
    unused_int64, unused_int32 = wp.zeros(1, dtype=wp.int64, device=device), wp.zeros(1, dtype=wp.int32, device=device)

    def count_range(lo, hi):
        wp.launch(
            list_triangle_cells,
            dim=hi - lo,
            inputs=[*inputs, lo, counts[lo], unused_int64, unused_int32, 0],
            device=device,
        )

    over_row_ranges(device, __name__, count, per_range, count_range)
    range_counts = [counts.pop(lo).numpy().astype(np.int64) for lo in firsts]
    cell_start = np.zeros(cells + 1, dtype=np.int64)
    np.cumsum(np.sum(range_counts, axis=0) if firsts else np.zeros(cells, np.int64), out=cell_start[1:])
    cursors, running = {}, cell_start[:-1].copy()
    for lo, range_count in zip(firsts, range_counts):
        cursors[lo] = wp.array(running, dtype=wp.int64, device=device)
        running += range_count
    del range_counts, running
    cell_entry = wp.empty(int(cell_start[-1]), dtype=wp.int32, device=device)

    def fill_range(lo, hi):  # each range writes from its own cursors: entries no other range writes
        wp.launch(
            list_triangle_cells,
            dim=hi - lo,
            inputs=[*inputs, lo, unused_int32, cursors[lo], cell_entry, 1],
            device=device,
        )

    over_row_ranges(device, __name__, count, per_range, fill_range)
    if not device.is_cpu:
        sort_cell_lists(cell_start, cell_entry, device)
    return cell_start, cell_entry.numpy()


def sort_cell_lists(cell_start, cell_entry, device) -> None:
    """Sort each cell's entries of the ``cell_entry`` (Warp array) in place (kernel sort_cell_entries)."""
    start = host_array(cell_start, wp.int64, device)

    def launch(lo, hi):  # a range of cells: each sorts its own entries
        wp.launch(sort_cell_entries, dim=hi - lo, inputs=[start, lo], outputs=[cell_entry], device=device)

    over_row_ranges(device, __name__, len(cell_start) - 1, CELLS_PER_LAUNCH, launch)


def _on_threads(work, items) -> list:
    """[work(item) for item in items], the items on one thread per CPU core where there are several: NumPy's
    loops and sorts release the GIL, so chunks of array work overlap. Each call must write only its own rows."""
    items = list(items)
    workers = min(os.cpu_count() or 1, len(items))
    if workers <= 1:
        return [work(item) for item in items]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(work, items))


def _run_starts(label):
    """Indices where a run of equal consecutive ``label`` values starts (ray_merge.rows_of's ``starts``)."""
    return np.flatnonzero(np.r_[True, label[1:] != label[:-1]])


def _run_extreme(values, label, count, ufunc, starts=None):
    """(count,) ``ufunc`` (np.minimum or np.maximum) of ``values`` per ``label`` (+-inf for a label without
    rows): reduced over runs of equal consecutive labels first (a region's triangles and a bisected label's
    faces mostly come in runs), then over the runs; ``starts``: _run_starts(label), where the caller has it.
    Where the runs' labels increase (sorted labels) each label has one run and takes it as it is: ufunc.at is
    slow, and the extreme of one value and the infinity is that value."""
    starts = _run_starts(label) if starts is None else starts
    out = np.full(count, np.inf if ufunc is np.minimum else -np.inf)
    run_label, width = label[starts], len(values) // max(len(starts), 1)
    even = len(values) == width * len(starts) and 1 <= width <= 4
    if even and np.array_equal(starts, np.arange(0, len(values), width)):
        # Runs of one short length (a face's triangles on a mesh of quads or of triangles): reduced across
        # strided columns, as reduceat's per-run calls cost more than such runs hold.
        reduced = values[::width].copy()
        for k in range(1, width):
            ufunc(reduced, values[k::width], out=reduced)
    else:
        reduced = ufunc.reduceat(values, starts)
    if np.all(run_label[1:] > run_label[:-1]):
        out[run_label] = reduced
    else:
        ufunc.at(out, run_label, reduced)
    return out


def _min3(v):
    return np.minimum(np.minimum(v[:, 0], v[:, 1]), v[:, 2])


def _max3(v):
    return np.maximum(np.maximum(v[:, 0], v[:, 1]), v[:, 2])


@wp.kernel
def patch_of_cells(
    located_patch: wp.array(dtype=wp.int64),
    cell_entry: wp.array(dtype=wp.int32),
    cell_start: wp.array(dtype=wp.int64),
    first: int,
    cell_patch: wp.array(dtype=wp.int64),
):
    """Cell ``first + tid``: the patch all its listed located triangles belong to, -1 where they belong to
    several or it lists none (a launch covers a range of cells)."""
    c = first + wp.tid()
    e = cell_start[c]
    end = cell_start[c + 1]
    patch = wp.int64(-1)
    if e < end:
        patch = located_patch[cell_entry[e]]
        e += wp.int64(1)
        while e < end:
            if located_patch[cell_entry[e]] != patch:
                patch = wp.int64(-1)
                e = end
            e += wp.int64(1)
    cell_patch[c] = patch


CELLS_PER_LAUNCH = 1 << 20  # cells per launch of patch_of_cells: the launches balance across the CPU threads


def cell_patches(regions: RayRegions, located_patch, device="cpu") -> np.ndarray:
    """(C,) int64 per cell the patch all its located triangles belong to (``located_patch`` (L,): each one's),
    -1 where they belong to several or the cell lists none: a hit in such a cell is located triangle by triangle."""
    device = init_warp(device)
    count = len(regions.cell_start) - 1
    out = wp.empty(count, dtype=wp.int64, device=device)
    patch = host_array(located_patch, wp.int64, device)
    entry = host_array(regions.cell_entry, wp.int32, device)
    start = host_array(regions.cell_start, wp.int64, device)

    def launch(lo, hi):
        wp.launch(patch_of_cells, dim=hi - lo, inputs=[patch, entry, start, lo], outputs=[out], device=device)

    over_row_ranges(device, __name__, count, CELLS_PER_LAUNCH, launch)
    return out.numpy()


def covered(regions: RayRegions | None, triangle_count: int) -> np.ndarray:
    """(T,) bool: scene triangles a region stands for (traced through its triangles, located there)."""
    out = np.zeros(triangle_count, dtype=bool)
    if regions is not None:
        out[regions.located_triangle] = True
    return out
