"""From patch radiosity to face values and smooth vertex values.

Face value: area-weighted mean of the face's patches (radiance, as B).
Vertex value (Cohen & Greenberg 1985): an interior vertex takes the mean of the
patches that share it; a boundary vertex b is extrapolated from the mean B_m of
its patches (taken at their mean centroid c) away from its nearest interior
neighbour e (a vertex of one of b's patches): ``B_b = B_m + t (B_m - B_e)``, t being where b projects on the
line e -> c in units of |c - e|. On a quad grid t = 1 and this is the classic
rule ``B_b = B_1 + B_2 - B_e`` (corner: ``2 B_1 - B_e``). Values are clamped >= 0.
"""

import numpy as np


def face_values(patch_face, patch_area, patch_values, face_count) -> np.ndarray:
    weights = np.bincount(patch_face, weights=patch_area, minlength=face_count)
    counts = np.bincount(patch_face, minlength=face_count)
    out = np.zeros((face_count, patch_values.shape[1]))
    for c in range(patch_values.shape[1]):
        weighted = np.bincount(patch_face, weights=patch_area * patch_values[:, c], minlength=face_count)
        plain = np.bincount(patch_face, weights=patch_values[:, c], minlength=face_count)
        # A face whose patches all have zero area still gets their plain mean.
        out[:, c] = np.where(weights > 0, weighted / np.where(weights > 0, weights, 1), plain / np.maximum(counts, 1))
    return out


def vertex_radiosity(corners, vertices, patch_values, stencil=None) -> np.ndarray:
    """Cohen-Greenberg vertex values for polygonal patches ``corners`` (n, k); ``stencil``: theirs from
    ``vertex_stencil`` when the caller keeps it (it is geometry alone)."""
    flat, counts, b, e, t = stencil if stencil is not None else vertex_stencil(corners, vertices)
    owner = np.repeat(np.arange(corners.shape[0]), corners.shape[1])
    mean = np.stack(
        [
            np.bincount(flat, weights=patch_values[owner, c], minlength=len(vertices))
            for c in range(patch_values.shape[1])
        ],
        axis=1,
    )
    mean /= np.maximum(counts, 1)[:, None]
    values = mean.copy()
    values[b] = mean[b] + t[:, None] * (mean[b] - mean[e])
    return np.maximum(values, 0.0)


def vertex_stencil(corners, vertices):
    """(corner vertices flat, patches per vertex, boundary vertices b, their interior neighbours e, the
    clipped extrapolation t of each b): the geometric part of ``vertex_radiosity``."""
    n, k = corners.shape
    flat = corners.reshape(-1)
    owner = np.repeat(np.arange(n), k)
    counts = np.bincount(flat, minlength=len(vertices))
    centroid_sum = np.zeros_like(vertices)
    np.add.at(centroid_sum, flat, vertices[corners].mean(axis=1)[owner])
    centroid = centroid_sum / np.maximum(counts, 1)[:, None]

    edges = np.sort(np.stack([corners, np.roll(corners, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    unique_edges, uses = np.unique(edges, axis=0, return_counts=True)
    boundary = np.zeros(len(vertices), dtype=bool)
    boundary[unique_edges[uses == 1].reshape(-1)] = True
    b, e = _nearest_interior_neighbour(corners, boundary, vertices)
    toward = centroid[b] - vertices[e]
    t = np.einsum("ij,ij->i", vertices[b] - centroid[b], toward) / np.maximum(
        np.einsum("ij,ij->i", toward, toward), 1e-300
    )
    return flat, counts, b, e, np.clip(t, 0.0, 2.0)


def _nearest_interior_neighbour(corners, boundary, vertices):
    """For each boundary vertex, the nearest interior vertex of a patch it belongs to."""
    k = corners.shape[1]
    pairs = np.concatenate([corners[:, [a, c]] for a in range(k) for c in range(k) if a != c])
    candidates = pairs[boundary[pairs[:, 0]] & ~boundary[pairs[:, 1]]]
    if len(candidates) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    dist = np.linalg.norm(vertices[candidates[:, 0]] - vertices[candidates[:, 1]], axis=1)
    candidates = candidates[np.lexsort((dist, candidates[:, 0]))]
    first = np.unique(candidates[:, 0], return_index=True)[1]
    return candidates[first, 0], candidates[first, 1]


def source_point_values(vertex, point, vertex_values, point_count) -> np.ndarray:
    """Per scene point: mean of the patch vertices sitting on it (across creases), from the (K,) ``vertex`` and
    ``point`` pairs of patches.vertex_point_pairs; 0 where none sits."""
    out = np.zeros((point_count, vertex_values.shape[1]))
    np.add.at(out, point, vertex_values[vertex])
    counts = np.bincount(point, minlength=point_count)
    return out / np.maximum(counts, 1)[:, None]
