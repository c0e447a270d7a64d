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


def planar_regions(area, normal, centroid, pairs, pos, face_row, tolerance) -> np.ndarray:
    """(N,) int64 region of each of N faces (0 .. G - 1): connected over ``pairs`` (E, 2) of rows sharing an
    edge where each face's centroid lies within ``tolerance`` of the other's plane, then bisected until each
    region is planar (every corner within ``tolerance`` of its plane, every face facing its normal).

    ``area`` (N,), ``normal`` (N, 3) unit and ``centroid`` (N, 3): the faces' own; ``pos`` (T, 3, 3) the corners
    of their triangles and ``face_row`` (T,) the face (row) of each. Faces that no bisection makes planar end in
    regions of one face."""
    n = len(area)
    level = np.empty(len(pairs), dtype=bool)

    def test(first, chunk=1 << 18):  # writes its own rows only
        a, b = pairs[first : first + chunk, 0], pairs[first : first + chunk, 1]
        d = centroid[b] - centroid[a]
        normal_a, normal_b = normal[a], normal[b]
        near = (np.abs(_dot3(d, normal_a)) <= tolerance) & (np.abs(_dot3(d, normal_b)) <= tolerance)
        level[first : first + chunk] = near & (_dot3(normal_a, normal_b) > 0)

    _on_threads(test, range(0, len(pairs), 1 << 18))
    pairs = pairs[level]
    reach, bend = _reach_and_bend(normal, centroid, pos, face_row)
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


def _reach_and_bend(normal, centroid, pos, face_row, chunk=1 << 18):
    """((N,), (N,)): each face's corners' largest distance from its centroid and from its own plane, over its
    triangles ``pos`` (T, 3, 3) (``face_row`` (T,) the face of each, every face having some), a chunk of
    triangles at a time (on one thread per core)."""
    n = len(normal)
    reach_t, bend_t = np.empty(len(pos)), np.empty(len(pos))

    def measure(first):  # writes its own rows only
        rows = slice(first, first + chunk)
        offset = corner_offsets(pos[rows], centroid[face_row[rows]])
        # The square root of the largest square: the root is monotonic, so the same as the largest root.
        reach_t[rows] = np.sqrt(_max3(offset[..., 0] ** 2 + offset[..., 1] ** 2 + offset[..., 2] ** 2))
        bend_t[rows] = _max3(np.abs(np.einsum("tcd,td->tc", offset, normal[face_row[rows]])))

    _on_threads(measure, range(0, len(pos), chunk))
    return _run_extreme(reach_t, face_row, n, np.maximum), _run_extreme(bend_t, face_row, n, np.maximum)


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
    # Each entry as one key, cell x L + located triangle, sorted in place: by cell, then triangle.
    key = _overlapping_cells(xy, located_region, size, cells_u, cells_v, cell_first[:-1])
    key.sort()
    cell_entry = np.empty(len(key), dtype=np.int32)

    def split(first, chunk=1 << 20):  # writes its own rows only: the entry's triangle, and its cell in place
        rows = slice(first, first + chunk)
        cell_entry[rows] = key[rows] % len(located)
        key[rows] //= len(located)

    _on_threads(split, range(0, len(key), 1 << 20))
    cell_start = np.concatenate([[0], np.cumsum(np.bincount(key, minlength=int(cell_first[-1])))])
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


def _overlapping_cells(xy, region, size, cells_u, cells_v, cell_first, chunk=1 << 17):
    """(P,) int64 key, cell x L + located triangle (L = len(``xy``)), of each triangle's cells: those its bounding
    box overlaps with positive area that no edge of it separates (2-D separating axes), a chunk of triangles at a
    time (the chunks on one thread per core). A cell a triangle only touches along its border does not list it: a
    point of the cell's interior in it is in the cell's own triangles."""

    def chunk_keys(start):
        keys = []
        t = xy[start : start + chunk]
        r = region[start : start + chunk]
        h = size[r]
        # The corners' coordinates as contiguous columns: x[k], y[k] of corner k.
        x = [np.ascontiguousarray(t[:, k, 0]) for k in range(3)]
        y = [np.ascontiguousarray(t[:, k, 1]) for k in range(3)]
        last_u, last_v = cells_u[r] - 1, cells_v[r] - 1
        i0 = np.clip(np.floor(np.minimum(np.minimum(x[0], x[1]), x[2]) / h), 0, last_u).astype(np.int64)
        i1 = np.clip(np.ceil(np.maximum(np.maximum(x[0], x[1]), x[2]) / h) - 1, i0, last_u).astype(np.int64)
        j0 = np.clip(np.floor(np.minimum(np.minimum(y[0], y[1]), y[2]) / h), 0, last_v).astype(np.int64)
        j1 = np.clip(np.ceil(np.maximum(np.maximum(y[0], y[1]), y[2]) / h) - 1, j0, last_v).astype(np.int64)
        width, height = i1 - i0 + 1, j1 - j0 + 1
        # Widest boxes first: the triangles with a column a are a prefix, so each column works on slices.
        order = np.argsort(-width, kind="stable")
        i0, j0, width, height, h, r = i0[order], j0[order], width[order], height[order], h[order], r[order]
        x, y = [v[order] for v in x], [v[order] for v in y]
        orient = np.sign((x[1] - x[0]) * (y[2] - y[0]) - (x[2] - x[0]) * (y[1] - y[0]))
        # Per edge, for a point p inside where n . p >= offset (n the inward normal, for either winding): the
        # reach n . (cell centre) + h/2 (|n_x| + |n_y|) - offset of the box's first cell, and its steps per cell.
        centre_u, centre_v, half = i0 + 0.5, j0 + 0.5, 0.5 * h
        edges = []
        for k in range(3):
            px, py, qx, qy = x[k], y[k], x[(k + 1) % 3], y[(k + 1) % 3]
            nx, ny = -(qy - py) * orient, (qx - px) * orient
            spread = np.abs(nx) + np.abs(ny)
            first = nx * centre_u * h + ny * centre_v * h + half * spread - (nx * px + ny * py)
            edges.append((first, nx * h, ny * h, 1e-9 * h * spread))
        degenerate = orient == 0
        # The key of each row's first cell, and its step per row of cells: cell a, b of a box is key + b x step + a x L.
        row_key = (cell_first[r] + j0 * cells_u[r] + i0) * len(xy) + start + order
        row_step = cells_u[r] * len(xy)
        for a in range(int(width.max())):
            m = int(np.searchsorted(-width, -a, side="left"))  # rows with width > a
            # Each edge's reach at column a, the rows b of it add their steps to.
            columns = [(first[:m] + a * step_u[:m], step_v[:m], slack[:m]) for first, step_u, step_v, slack in edges]
            for b in range(int(height[:m].max())):
                # The box overlaps the triangle unless, for some edge, even its corner farthest along the inward
                # normal is not strictly inside; a degenerate triangle is listed in its whole box.
                keep = np.ones(m, dtype=bool)
                for column, step_v, slack in columns:
                    keep &= column + b * step_v > slack
                keep |= degenerate[:m]
                keep &= height[:m] > b
                rows = np.flatnonzero(keep)
                keys.append(row_key[rows] + (b * row_step[rows] + a * len(xy)))
        return keys

    parts = _on_threads(chunk_keys, range(0, len(xy), chunk))
    return np.concatenate([key for part in parts for key in part])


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


def _dot3(a, b):
    """(N,) row dot products of the (N, 3) ``a`` and ``b``: (a * b).sum(axis=1)'s products and its sum's order,
    from columns (a reduction over a short axis is slow)."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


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
    patch = host_array(np.ascontiguousarray(located_patch, dtype=np.int64), wp.int64, device)
    entry = host_array(np.ascontiguousarray(regions.cell_entry, dtype=np.int32), wp.int32, device)
    start = host_array(np.ascontiguousarray(regions.cell_start, dtype=np.int64), wp.int64, device)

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
