"""A coarser ray surface that is the same surface: groups of coplanar triangles re-triangulated.

warprad.ray_regions cuts the clustered faces into planar regions and passes each one's triangles
here as a group (the "cluster" below: any group of member triangles). Where every member
corner lies within ``tolerance`` of the group's plane (through its area centroid, along
its area-weighted normal), the members' union is a planar polygon, possibly with holes,
and a triangulation of that polygon with fewer triangles covers exactly the same region:
the same occlusion and the same hits. ``merge_coplanar`` builds it:

1. boundary edges: the members' directed edges on welded points that no other member of
   the cluster uses (an interior edge is used twice, once each way: windings are
   consistent, usd_in checks; an edge used otherwise marks the cluster non-manifold);
2. chained into loops, ordered by pointer jumping; at a pinched vertex (two holes, or a hole
   and the outer boundary, touching at a corner) an arriving edge takes the leaving edge that
   turns least clockwise, so the loops stay simple;
3. collinear vertices dropped: a vertex within ``tolerance`` of the line through the
   kept vertices before and after it;
4. one loop of positive signed area (the outer boundary) and the rest negative (holes),
   triangulated by mapbox_earcut in the plane's 2-D coordinates;
5. earcut's triangles no higher than ``tolerance`` (ears on three collinear vertices) dropped;
6. accepted only where every earcut triangle has non-negative area, their total equals the kept
   polygon's (shoelace) area to ``AREA_REL``, that area is the members' projected area within
   ``AREA_REL`` plus ``tolerance`` x the kept perimeter (what the dropped vertices, each within
   ``tolerance`` of its chord, can move), and the count is fewer than the members'.

Anything off (non-planar, non-manifold, two outer loops, an earcut failure or
overlap) refuses the group: its members are traced. Units: positions and ``tolerance`` in stage units.
"""

import mapbox_earcut
import numpy as np
import scipy.sparse
from scipy.sparse.csgraph import connected_components

from .patches import column_lengths, corner_cross
from .raytrace import RAY_OFFSET_REL

# A cluster merges where every member corner lies within this fraction of the scene diagonal of its plane:
# a quarter of the ray offset, so a ray leaving the merged surface starts at least 0.75 offsets in front of the
# source triangles, and ~40 x the float32 rounding of stored USD points (~6e-8 x extent), so faces authored
# exactly planar in any orientation merge, and so do gently warped ones (the measured box's bilinear wall,
# its clusters 0.4-1.2e-6 x the diagonal off their planes; docs/dense-meshes.md).
MERGE_TOLERANCE_REL = 0.25 * RAY_OFFSET_REL
AREA_REL = 1e-9  # relative mismatch of the triangulated area that rejects a merge
MAX_KEEP_ROUNDS = 16  # rounds of putting back dropped vertices that stray from their kept neighbours' line


def merge_coplanar(pos, welded, cluster, cluster_count, tolerance):
    """Re-triangulate the planar clusters' members.

    ``pos``: (M, 3, 3) member triangle corners, counter-clockwise from the front, grouped by
    ``cluster`` (M,) (sorted, 0 .. cluster_count - 1); ``welded``: (M, 3) int64 welded point id of
    each corner (equal ids: one position). Returns (merged (K,) bool, triangles (R, 3, 3), their
    cluster (R,) sorted): the replacement triangles of the merged clusters only.
    """
    none = (np.zeros(cluster_count, dtype=bool), np.zeros((0, 3, 3)), np.zeros(0, dtype=np.int64))
    if len(pos) == 0:
        return none
    cross = corner_cross(pos)  # (3, M)
    twice_area = column_lengths(cross)
    normal = np.stack([np.bincount(cluster, weights=cross[c], minlength=cluster_count) for c in range(3)], axis=1)
    length = np.linalg.norm(normal, axis=1)
    ok = length > 0
    normal = np.divide(normal, length[:, None], out=np.zeros_like(normal), where=ok[:, None])
    weight = np.maximum(np.bincount(cluster, weights=twice_area, minlength=cluster_count), 1e-300)
    centre = np.stack(
        [
            np.bincount(
                cluster,
                weights=twice_area * ((pos[:, 0, c] + pos[:, 1, c] + pos[:, 2, c]) / 3),
                minlength=cluster_count,
            )
            for c in range(3)
        ],
        axis=1,
    )
    centre /= weight[:, None]
    # Planar: every corner within the tolerance of the plane; every member facing the plane's front.
    runs = np.flatnonzero(np.r_[True, cluster[1:] != cluster[:-1]])  # each cluster's first member (sorted)
    member_normal = rows_of(normal, cluster, runs)
    height = np.abs(np.einsum("mcd,md->mc", corner_offsets(pos, rows_of(centre, cluster, runs)), member_normal))
    height = np.maximum(np.maximum(height[:, 0], height[:, 1]), height[:, 2])
    # Twice each member's area along the plane's normal.
    projected = cross[0] * member_normal[:, 0] + cross[1] * member_normal[:, 1] + cross[2] * member_normal[:, 2]
    del member_normal, cross
    facing = projected > 0
    ok[cluster[(height > tolerance) | ~facing]] = False
    ok &= np.bincount(cluster, minlength=cluster_count) >= 3  # two triangles (a quad) cannot get fewer
    rows = np.flatnonzero(ok[cluster])
    if not len(rows):
        return none
    if len(rows) < len(pos):
        edges = _boundary_edges(welded[rows], cluster[rows], pos[rows], cluster_count, ok)
    else:  # every member's cluster is left: the arrays as they are, not copies
        edges = _boundary_edges(welded, cluster, pos, cluster_count, ok)
    if edges is None:
        return none
    e_cluster, e_start, e_end, e_point = edges
    # 2-D coordinates in each cluster's plane.
    n = normal[e_cluster]
    helper = np.where(np.abs(n[:, :1]) > 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
    tangent = np.cross(n, helper)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    bitangent = np.cross(n, tangent)
    rel = e_point - centre[e_cluster]
    xy = np.stack([(rel * tangent).sum(axis=1), (rel * bitangent).sum(axis=1)], axis=1)
    loops = _loops(e_cluster, e_start, e_end, xy, ok)
    if loops is None:
        return none
    order, loop, ok = loops
    e_cluster, e_point, xy = e_cluster[order], e_point[order], xy[order]
    kept, loop_ok = _drop_collinear(xy, loop, tolerance)
    np.logical_and.at(ok, e_cluster, loop_ok[loop])
    # Outer loop first (positive signed area), then the holes; exactly one outer loop per cluster.
    loop_count = int(loop.max()) + 1
    nxt = np.arange(len(xy)) + 1
    loop_first = np.searchsorted(loop, np.arange(loop_count))
    loop_end = np.r_[loop_first[1:], len(xy)]
    nxt[loop_end - 1] = loop_first
    shoelace = xy[:, 0] * xy[nxt, 1] - xy[nxt, 0] * xy[:, 1]
    signed = 0.5 * np.bincount(loop, weights=shoelace, minlength=loop_count)
    loop_cluster = e_cluster[loop_first]
    outer = signed > 0
    outers = np.bincount(loop_cluster[outer], minlength=cluster_count)
    ok &= outers == 1
    member_area = 0.5 * np.bincount(cluster, weights=projected, minlength=cluster_count)
    member_count = np.bincount(cluster, minlength=cluster_count)
    # The rings earcut reads: per cluster its outer loop's kept vertices in order, then each hole's.
    vertex = np.flatnonzero(kept & ok[e_cluster])
    if not len(vertex):  # no cluster left to merge (each pinched, non-manifold or degenerate)
        return none
    vertex = vertex[np.lexsort((vertex, loop[vertex], ~outer[loop[vertex]], e_cluster[vertex]))]
    ring_cluster, ring_loop = e_cluster[vertex], loop[vertex]
    ring_xy = xy[vertex]
    cluster_start = np.searchsorted(ring_cluster, np.arange(cluster_count + 1))
    ring_start = np.flatnonzero(np.r_[True, ring_loop[1:] != ring_loop[:-1]])
    ring_end = np.r_[ring_start[1:], len(vertex)]
    following = np.arange(1, len(vertex) + 1)
    following[ring_end - 1] = ring_start
    # The kept polygon: its signed area (holes negative) and perimeter per cluster.
    shoelace = ring_xy[:, 0] * ring_xy[following, 1] - ring_xy[following, 0] * ring_xy[:, 1]
    polygon = 0.5 * np.bincount(ring_cluster, weights=shoelace, minlength=cluster_count)
    side = ring_xy[following] - ring_xy
    perimeter = np.bincount(ring_cluster, weights=np.hypot(side[:, 0], side[:, 1]), minlength=cluster_count)
    rings = np.bincount(ring_cluster[ring_start], minlength=cluster_count)
    expected = np.diff(cluster_start) + 2 * (rings - 1) - 2
    ends_of = np.searchsorted(ring_cluster[ring_start], np.arange(cluster_count + 1))
    merging = np.flatnonzero(ok & (expected < member_count))
    pieces = []
    for k in merging:  # one earcut call per cluster: the only per-cluster Python
        lo, hi = cluster_start[k], cluster_start[k + 1]
        ends = (ring_end[ends_of[k] : ends_of[k + 1]] - lo).astype(np.uint32)
        pieces.append(mapbox_earcut.triangulate_float64(ring_xy[lo:hi], ends).astype(np.int64) + lo)
    if not pieces:
        return none
    made = np.array([len(piece) // 3 for piece in pieces])
    index = np.concatenate(pieces).reshape(-1, 3)
    owner = np.repeat(merging, made)
    ok[:] = False
    ok[merging] = made == expected[merging]
    area = _signed_areas(ring_xy[index])
    # earcut's winding is its own: the front is counter-clockwise in the plane.
    flip = np.bincount(owner, weights=area, minlength=cluster_count)[owner] < 0
    index[flip] = index[flip][:, ::-1]
    area[flip] = -area[flip]
    # The triangulation covers the kept polygon exactly (its area, every triangle counter-clockwise): no
    # overlap, no flipped or missing triangle. The kept polygon is the members' union up to the dropped
    # vertices, each within the tolerance of its chord: its area within tolerance x perimeter of the members'.
    scale = AREA_REL * member_area
    lowest = np.full(cluster_count, np.inf)
    np.minimum.at(lowest, owner, area)
    ok &= lowest >= -scale
    ok &= np.abs(np.bincount(owner, weights=area, minlength=cluster_count) - polygon) <= scale
    ok &= np.abs(polygon - member_area) <= scale + tolerance * perimeter
    # earcut's ears on three collinear kept vertices (a straight run through a staircase corner) have no area
    # but float rounding's, and no normal: dropped where their height is within the tolerance (a strip that
    # thin is within the tolerance of the neighbours' edges, as a dropped vertex is).
    t = ring_xy[index]
    longest = np.max(np.linalg.norm(t - np.roll(t, 1, axis=1), axis=2), axis=1)
    keep = ok[owner] & (2.0 * area > tolerance * longest)
    if not keep.any():
        return none
    return ok, e_point[vertex[index[keep]]], owner[keep]


def corner_offsets(corners, point):
    """(T, 3, 3) ``corners`` less each row's (T, 3) ``point``: corners - point[:, None], the same differences,
    subtracted as contiguous (T, 9) rows (a broadcast over the short corner axis is slow)."""
    return (corners.reshape(-1, 9) - np.tile(point, 3)).reshape(-1, 3, 3)


def rows_of(table, label, starts):
    """``table[label]`` for labels that come in runs (``starts``: where each run begins): each run's row of
    ``table`` repeated along it, a copy per run rather than a gather per row."""
    return np.repeat(table[label[starts]], np.diff(np.r_[starts, len(label)]), axis=0)


def _signed_areas(t):
    """(T,) signed areas of (T, 3, 2) triangles, positive counter-clockwise."""
    return 0.5 * (
        (t[:, 1, 0] - t[:, 0, 0]) * (t[:, 2, 1] - t[:, 0, 1]) - (t[:, 2, 0] - t[:, 0, 0]) * (t[:, 1, 1] - t[:, 0, 1])
    )


def _boundary_edges(welded, cluster, pos, cluster_count, ok):
    """(edge cluster, start point id, end point id, start position (E, 3)) of the clusters' boundary edges;
    clusters with an edge used otherwise than once or once each way are cleared in ``ok``."""
    start = welded.reshape(-1)
    end = welded[:, [1, 2, 0]].reshape(-1)
    edge_cluster = np.repeat(cluster, 3)
    point = pos.reshape(-1, 3)
    low, high = np.minimum(start, end), np.maximum(start, end)
    # One int64 key per undirected edge within its cluster: (cluster, low, high) as mixed-radix digits where
    # they fit (one argsort), else a lexicographic sort of the three.
    width = int(start.max()) + 1  # each row's ends are its starts, rotated
    if cluster_count * width * width < 1 << 62:
        key = (edge_cluster * width + low) * width + high
        # Stable: the members' edges come in mesh order, nearly sorted, which the stable sort runs through faster;
        # the order within a key is immaterial (the tests below read a group's edges either way round).
        order = np.argsort(key, kind="stable")
        key = key[order]
        new = np.r_[True, key[1:] != key[:-1]]
    else:
        order = np.lexsort((high, low, edge_cluster))
        rows = np.stack([edge_cluster[order], low[order], high[order]], axis=1)
        new = np.r_[True, np.any(rows[1:] != rows[:-1], axis=1)]
    first = np.flatnonzero(new)
    count = np.diff(np.r_[first, len(new)])
    # Used twice: once each way (the second's start is the first's end).
    twice = count == 2
    a, b = order[first[twice]], order[first[twice] + 1]
    manifold = np.ones(len(count), dtype=bool)
    manifold[twice] = start[a] == end[b]
    manifold &= count <= 2
    ok[edge_cluster[order[first[~manifold]]]] = False
    boundary = order[first[count == 1]]
    boundary = boundary[ok[edge_cluster[boundary]]]
    if not len(boundary):
        return None
    boundary.sort()
    return edge_cluster[boundary], start[boundary], end[boundary], point[boundary]


def _loops(e_cluster, e_start, e_end, xy, ok):
    """(order of the edges loop by loop, each in boundary order; (E,) loop of each ordered edge; ``ok`` with
    clusters whose boundary does not chain cleared), or None where no cluster is left.

    Where the boundary is pinched (a vertex starting several boundary edges: two holes, or a hole and the outer
    boundary, touching at a corner) an edge arriving there continues along the edge leaving it that turns
    least clockwise from the way back (``xy`` (E, 2): each edge's start in the plane): the loops stay simple,
    touching at the vertex, each with the members on its left."""
    count = len(e_cluster)
    order = np.lexsort((e_start, e_cluster))
    sorted_key = np.stack([e_cluster, e_start], axis=1)[order]
    end_key = np.stack([e_cluster, e_end], axis=1)
    lo = _search_rows(sorted_key, end_key)
    hi = _search_rows(sorted_key, end_key, side="right")
    found = hi > lo
    np.logical_and.at(ok, e_cluster[~found], False)
    nxt = np.where(found, order[np.minimum(lo, count - 1)], np.arange(count))
    pinched = np.flatnonzero(hi - lo > 1)
    if len(pinched):
        # Every (arriving edge, leaving edge) pair at a pinched vertex; the least clockwise turn wins.
        width = (hi - lo)[pinched]
        arriving = np.repeat(pinched, width)
        leaving = order[
            np.arange(width.sum()) - np.repeat(np.cumsum(width) - width, width) + np.repeat(lo[pinched], width)
        ]
        vertex = xy[leaving]
        back = xy[arriving] - vertex
        out = xy[nxt[leaving]] - vertex  # a leaving edge's end: where its successor starts (same welded point)
        turn = np.mod(np.arctan2(back[:, 1], back[:, 0]) - np.arctan2(out[:, 1], out[:, 0]), 2 * np.pi)
        turn[turn == 0] = 2 * np.pi
        best = np.lexsort((turn, arriving))
        first = np.r_[True, arriving[best][1:] != arriving[best][:-1]]
        nxt[arriving[best][first]] = leaving[best][first]
    ends = np.bincount(nxt[found], minlength=count)
    np.logical_and.at(ok, e_cluster, ends == 1)
    keep = ok[e_cluster]
    if not keep.any():
        return None
    # Only the good clusters' edges: there every edge has one successor and one predecessor (a permutation).
    edges = np.flatnonzero(keep)
    local = np.full(count, -1, dtype=np.int64)
    local[edges] = np.arange(len(edges))
    succ = local[nxt[edges]]
    graph = scipy.sparse.coo_matrix(
        (np.ones(len(edges), np.int8), (np.arange(len(edges)), succ)), shape=(len(edges),) * 2
    )
    _, loop = connected_components(graph, directed=False)
    root = np.full(loop.max() + 1, len(edges), dtype=np.int64)
    np.minimum.at(root, loop, np.arange(len(edges)))
    # List ranking: cut each loop before its root, then pointer jumping counts the steps to the loop's last edge.
    pred = np.empty(len(edges), dtype=np.int64)
    pred[succ] = np.arange(len(edges))
    link = succ.copy()
    last = pred[root]
    link[last] = last
    rank = (link != np.arange(len(edges))).astype(np.int64)
    while True:
        jumped = link[link]
        if np.array_equal(jumped, link):
            break
        rank += rank[link]
        link = jumped
    size = np.bincount(loop)
    position = size[loop] - 1 - rank
    ordered = np.lexsort((position, loop))
    return edges[ordered], loop[ordered], ok


def _search_rows(sorted_rows, rows, side="left"):
    """Index of each (cluster, point) row of ``rows`` in the lexicographically sorted ``sorted_rows``
    (where it would go if absent; ``side`` as np.searchsorted's)."""
    width = int(max(sorted_rows[:, 1].max(), rows[:, 1].max())) + 1
    flat = sorted_rows[:, 0] * width + sorted_rows[:, 1]
    return np.searchsorted(flat, rows[:, 0] * width + rows[:, 1], side=side)


def _drop_collinear(xy, loop, tolerance):
    """((V,) bool kept vertices, (L,) bool loop still has 3 or more). Vertex i of a loop (in order) is dropped
    where it lies within ``tolerance`` of the line through the kept vertices before and after it; a loop
    starts at a vertex that is kept (one not within the tolerance of its neighbours' line)."""
    count = len(xy)
    loop_count = int(loop.max()) + 1
    first = np.searchsorted(loop, np.arange(loop_count))
    end = np.r_[first[1:], count]
    index = np.arange(count)
    prev = index - 1
    prev[first] = end - 1
    nxt = index + 1
    nxt[end - 1] = first
    kept = _line_distance(xy, prev, nxt, index) > tolerance
    loop_ok = np.bincount(loop, weights=kept, minlength=loop_count) >= 3
    for _ in range(MAX_KEEP_ROUNDS):
        # The kept vertices before and after each vertex, cyclically within its loop.
        marked = np.where(kept, index, -1)
        before = np.maximum.accumulate(marked)
        last_kept = np.full(loop_count, -1)
        np.maximum.at(last_kept, loop, marked)
        wrap = before < first[loop]
        before = np.maximum(np.where(wrap, last_kept[loop], before), 0)
        marked = np.where(kept, index, count)
        after = np.minimum.accumulate(marked[::-1])[::-1]
        first_kept = np.full(loop_count, count)
        np.minimum.at(first_kept, loop, marked)
        after = np.minimum(np.where(after >= end[loop], first_kept[loop], after), count - 1)
        # A kept vertex compares against itself: distance 0.
        before = np.where(kept, prev, before)
        after = np.where(kept, nxt, after)
        stray = ~kept & (_line_distance(xy, before, after, index) > tolerance)
        if not stray.any():
            return kept, loop_ok
        kept |= stray
    np.logical_and.at(loop_ok, loop, False)
    return kept, loop_ok


def _line_distance(xy, a, b, i):
    """Distance of points ``xy[i]`` from the lines through ``xy[a]`` and ``xy[b]`` (from ``xy[a]`` if they coincide)."""
    d = xy[b] - xy[a]
    r = xy[i] - xy[a]
    length = np.hypot(d[:, 0], d[:, 1])
    across = np.abs(d[:, 0] * r[:, 1] - d[:, 1] * r[:, 0])
    return np.where(length > 0, across / np.maximum(length, 1e-300), np.hypot(r[:, 0], r[:, 1]))
