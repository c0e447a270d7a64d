"""A further pilot's rows taken from the last pilot where its patches are the last pilot's.

The refinement's further pilots (warprad.pipeline) bake the pilot again at a finer refinement to tell which
of the clusters just split are still steep. Most of a further pilot's patches are the last pilot's: only the
clusters it split are new, each now a few smaller clusters (or single faces). A row whose patch the last pilot
held (formfactors.same_ray_rows: the same rays from the same patch) keeps the last pilot's row: its form
factors, its escaped, blocked and covered fractions, its hemisphere rays' emitter hits and its direct-light
coefficients. Its columns are carried onto this pilot's patches: a column that is still a patch of its own
stays one, a split cluster's column goes to the patches of its faces by area share (F_ij A_f / A_j for each
face f of j, to the patch holding f, or to each of f's own patches where f is alone now), a split plain
patch's to the finer patches of its triangle lying in it (each its area over j's; where its face was cut
otherwise, to all the face's patches by area; where a cluster holds its face now, to that cluster whole), and a
back twin's to its parts' twins. The suns' exposures and textured domes' light of a kept row are kept too. Only
the new patches' rows are traced, with the rays a full trace gives them.

That is the pilot's approximation, not a trace: a kept row receives from a split cluster the area mean of its
parts' radiosity where tracing again would weigh each part by its own form factor. The pilot judges steps on
the parts, whose rows are traced, against their neighbours; what it gets wrong is the second bounce through
the kept rows. The bake traces every row.

Where the patches changed otherwise (a face of a split patch with no patch now, other small emitters or
emitter sampling), there is no reuse (None) and the pilot traces every row.
"""

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse

from .direct import DirectCoefficients
from .formfactors import same_ray_rows
from .sparse import EmitterHits, FormFactors, csr_entries, ranks


@dataclass
class RowReuse:
    """How a pilot's rows come from the last pilot's: (n,) ``earlier_row`` per patch (-1: traced) and
    ``columns`` (n_last x n CSR): each last-pilot patch's share of each patch here (1 where it is the same
    patch; a split cluster's faces' area shares)."""

    earlier_row: np.ndarray
    columns: scipy.sparse.csr_matrix

    @cached_property
    def kept(self) -> np.ndarray:
        """The patches whose row is the last pilot's (ascending)."""
        return np.flatnonzero(self.earlier_row >= 0)

    @cached_property
    def traced(self) -> np.ndarray:
        """The patches whose row is traced (ascending)."""
        return np.flatnonzero(self.earlier_row < 0)

    @cached_property
    def last_to_here(self) -> np.ndarray:
        """(n_last,) each last-pilot patch that is a patch here, its index here (-1: split)."""
        return _last_to_here(self.earlier_row, self.columns.shape[0])

    def rows(self, last_values, traced_values, dtype=np.float64) -> np.ndarray:
        """Per-patch values (n, ...): the kept rows' from the last pilot's ``last_values`` (n_last, ...), the traced
        rows' ``traced_values`` (len(traced), ...)."""
        out = np.zeros((len(self.earlier_row),) + np.shape(traced_values)[1:], dtype=dtype)
        out[self.kept] = last_values[self.earlier_row[self.kept]]
        out[self.traced] = traced_values
        return out


def _last_to_here(earlier_row, last_count) -> np.ndarray:
    kept = np.flatnonzero(earlier_row >= 0)
    out = np.full(last_count, -1, dtype=np.int64)
    out[earlier_row[kept]] = kept
    return out


def row_reuse(scene, last_patches, last_cdf, last_plan, patches, cdf, plan) -> RowReuse | None:
    """The RowReuse of a pilot on ``patches`` (with RayScene.member_cdf ``cdf`` and direct.EmitterSampling
    ``plan``, or None) from the last pilot's, or None where its patches changed otherwise than by clusters
    split into the patches of their faces (see the module doc)."""
    if last_patches.clusters is None or patches.clusters is None:
        return None
    earlier_row = same_ray_rows(last_patches, last_cdf, patches, cdf)
    last_to_here = _last_to_here(earlier_row, last_patches.count)
    if not _same_emitters(last_plan, plan, last_to_here):
        return None
    columns = _carried_columns(scene, last_patches, patches, last_to_here)
    if columns is None:
        return None
    return RowReuse(earlier_row, columns)


def _same_emitters(last_plan, plan, last_to_here) -> bool:
    """Whether both pilots sample the same small emitters alike (the same patches, probabilities, groups and
    area densities): then a kept row's emitter hits and direct coefficients are this pilot's."""
    if last_plan is None or plan is None:
        return last_plan is None and plan is None
    view, last_view = plan.kernel_view, last_plan.kernel_view
    return (
        len(plan.emitters) == len(last_plan.emitters)
        and np.array_equal(last_to_here[last_plan.emitters], plan.emitters)
        and np.array_equal(last_plan.probability, plan.probability)
        and last_plan.group_count == plan.group_count
        and np.array_equal(last_plan.group[last_plan.emitters], plan.group[plan.emitters])
        and np.array_equal(last_plan.area_pdf[last_plan.emitters], plan.area_pdf[plan.emitters])
        and (view.light_samples, view.hemisphere_rays) == (last_view.light_samples, last_view.hemisphere_rays)
    )


def _carried_columns(scene, last, patches, last_to_here):
    """(n_last x n) CSR of the column shares: a last-pilot patch that is a patch here, 1 to it; a gone cluster,
    to the patches of its faces (_cluster_shares); a gone plain patch, to the plain patches of its face here
    (_plain_shares); a gone back twin, to the twins of its front's patches here. None where a face of a gone
    cluster or plain patch has no patch here, or a twin has none."""
    n_last, n = last.count, patches.count
    same = np.flatnonzero(last_to_here >= 0)
    gone = np.flatnonzero(last_to_here < 0)
    last_twin = last.twin if last.twin is not None else np.full(n_last, -1)
    twin = patches.twin if patches.twin is not None else np.full(n, -1)
    is_back = (last_twin >= 0) & (last_twin < np.arange(n_last))
    fronts, backs = gone[~is_back[gone]], gone[is_back[gone]]
    plain = np.arange(patches.clusters.first_cluster)
    plain_front = plain[(twin[plain] < 0) | (twin[plain] > plain)]
    first_cluster = last.clusters.first_cluster
    parts = [
        _cluster_shares(scene, last, patches, fronts[fronts >= first_cluster], plain_front),
        _plain_shares(last, patches, fronts[fronts < first_cluster], plain_front),
    ]
    if any(part is None for part in parts):
        return None
    owner = np.concatenate([part[0] for part in parts])
    now = np.concatenate([part[1] for part in parts])
    share = np.concatenate([part[2] for part in parts])
    rows, cols, values = [same, owner], [last_to_here[same], now], [np.ones(len(same)), share]
    # A gone back twin goes where its front's faces went, to those patches' twins; one whose front is the
    # same patch here (its own rays differ: its members' CDF rounded otherwise) to that patch's twin.
    back_gone = last_twin[owner] >= 0
    back_gone[back_gone] = last_to_here[last_twin[owner[back_gone]]] < 0
    front_kept = backs[last_to_here[last_twin[backs]] >= 0]
    to = np.concatenate([twin[now[back_gone]], twin[last_to_here[last_twin[front_kept]]]])
    if np.any(to < 0):
        return None
    rows += [last_twin[owner[back_gone]], front_kept]
    cols.append(to)
    values += [share[back_gone], np.ones(len(front_kept))]
    return scipy.sparse.csr_matrix(
        (np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))), shape=(n_last, n)
    )


def _cluster_shares(scene, last, patches, gone, plain_front):
    """(gone cluster, patch here, share) per face of the ``gone`` clusters and patch of that face here: the
    face's cluster here, its area over the gone cluster's; or, where the face is no cluster's now (alone at
    factor 1 after its cluster's other faces were refined), each of its plain patches, its area over the gone
    cluster's (the face's patches tile the face). None where such a face has no plain patch."""
    from .clusters import _scene_triangle_areas

    face_area = np.bincount(scene.triangle_face, weights=_scene_triangle_areas(scene), minlength=scene.face_count)
    faces = np.flatnonzero(np.isin(last.clusters.face_patch, gone))
    owner = last.clusters.face_patch[faces]
    now = patches.clusters.face_patch[faces]
    clustered = now >= 0
    alone = faces[~clustered]
    face_of_patch, patch = _matching_pairs(plain_front, patches.face[plain_front], alone, alone)
    if len(np.unique(face_of_patch)) != len(alone):
        return None
    alone_owner = last.clusters.face_patch[face_of_patch]
    return (
        np.concatenate([owner[clustered], alone_owner]),
        np.concatenate([now[clustered], patch]),
        np.concatenate(
            [face_area[faces[clustered]] / last.area[owner[clustered]], patches.area[patch] / last.area[alone_owner]]
        ),
    )


def _plain_shares(last, patches, gone, plain_front):
    """(gone plain patch, patch here, share) for the plain front patches here on the ``gone`` patches' faces.
    Where the face's patches here are a finer cut of its gone ones (each centroid, in barycentric weights of
    its triangle, in one gone patch on that triangle, and every gone patch holding one), each goes to the gone
    patch holding it, its area over that patch's; on another face (cut otherwise: a small quad's diagonal
    turned), every gone patch of the face goes to all its patches here, each its area over theirs; where a
    cluster here holds the face, the gone patch goes to it, share 1. None where a gone patch's face has no
    patch here."""
    # A gone patch whose face a cluster holds now (a face no cluster took at the last pilot's refinement that
    # one takes at this one's) lies wholly in that cluster: its column goes there whole.
    holder = patches.clusters.face_patch[last.face[gone]]
    into_cluster = gone[holder >= 0], holder[holder >= 0], np.ones(int(np.count_nonzero(holder >= 0)))
    gone = gone[holder < 0]
    if len(gone) == 0:
        return into_cluster
    faces = np.unique(last.face[gone])
    candidates = plain_front[np.isin(patches.face[plain_front], faces)]
    if not np.array_equal(np.unique(patches.face[candidates]), faces):
        return None
    # Containment: the gone patches on each candidate's triangle.
    pair_new, pair_old = _matching_pairs(gone, last.triangle[gone], candidates, patches.triangle[candidates])
    inside = _in_triangle(patches.bary[pair_new].mean(axis=1), last.bary[pair_old])
    pair_new, pair_old = pair_new[inside], pair_old[inside]
    holders = np.bincount(np.searchsorted(candidates, pair_new), minlength=len(candidates))
    face_rank = np.searchsorted(faces, patches.face[candidates])
    nested = np.bincount(face_rank, weights=holders != 1, minlength=len(faces)) == 0
    held = np.zeros(last.count, dtype=bool)
    held[pair_old] = True
    nested &= np.bincount(np.searchsorted(faces, last.face[gone]), weights=~held[gone], minlength=len(faces)) == 0
    nested_pair = nested[np.searchsorted(faces, patches.face[pair_new])]
    owner, now = [pair_old[nested_pair]], [pair_new[nested_pair]]
    share = [patches.area[now[0]] / last.area[owner[0]]]
    # Other faces: every gone patch to every patch of its face, by area.
    loose_new = candidates[~nested[face_rank]]
    loose_old = gone[~nested[np.searchsorted(faces, last.face[gone])]]
    if len(loose_old):
        a, b = _matching_pairs(loose_new, patches.face[loose_new], loose_old, last.face[loose_old])
        new_rank = np.searchsorted(faces, patches.face[loose_new])
        face_total = np.bincount(new_rank, weights=patches.area[loose_new], minlength=len(faces))
        owner.append(a)
        now.append(b)
        share.append(patches.area[b] / face_total[np.searchsorted(faces, patches.face[b])])
    owner.append(into_cluster[0])
    now.append(into_cluster[1])
    share.append(into_cluster[2])
    return np.concatenate(owner), np.concatenate(now), np.concatenate(share)


def _matching_pairs(rows, keys, query, query_keys):
    """(query row, row): every pair of a row of ``query`` and a row of ``rows`` whose keys are equal."""
    order = np.argsort(keys, kind="stable")
    rows, keys = rows[order], keys[order]
    lo = np.searchsorted(keys, query_keys, side="left")
    hi = np.searchsorted(keys, query_keys, side="right")
    return np.repeat(query, hi - lo), rows[np.repeat(lo, hi - lo) + ranks(hi - lo)]


def _in_triangle(point, corners, tolerance=1e-9) -> np.ndarray:
    """(m,) whether each barycentric ``point`` (m, 3) lies in the triangle of barycentric ``corners`` (m, 3, 3)
    (rows its corners), within ``tolerance``: in the plane of the first two weights."""
    a, b, c = corners[:, 0, :2], corners[:, 1, :2], corners[:, 2, :2]
    p = point[:, :2]

    def side(u, v, w):
        return (v[:, 0] - u[:, 0]) * (w[:, 1] - u[:, 1]) - (w[:, 0] - u[:, 0]) * (v[:, 1] - u[:, 1])

    total = side(a, b, c)
    s0, s1, s2 = side(b, c, p) / total, side(c, a, p) / total, side(a, b, p) / total
    return (s0 >= -tolerance) & (s1 >= -tolerance) & (s2 >= -tolerance)


def form_factors(reuse: RowReuse, last: FormFactors, traced: FormFactors) -> FormFactors:
    """The pilot's FormFactors: the kept rows the last pilot's with their columns carried, the traced rows
    ``traced``'s (compute_form_factors of ``reuse.traced``, its row r patch traced[r])."""
    kept, n = reuse.kept, len(reuse.earlier_row)
    last_rows = reuse.earlier_row[kept]
    f_last = scipy.sparse.csr_matrix((last.values, last.indices, last.indptr), shape=(last.count, last.count))
    carried = (f_last[last_rows] @ reuse.columns).tocsr()
    f_traced = scipy.sparse.csr_matrix((traced.values, traced.indices, traced.indptr), shape=(traced.count, n))
    order = np.argsort(np.concatenate([kept, reuse.traced]), kind="stable")
    whole = scipy.sparse.vstack([carried, f_traced], format="csr")[order]
    whole.sort_indices()

    def per_row(name):
        return reuse.rows(getattr(last, name), getattr(traced, name), np.float32)

    return FormFactors(
        indptr=whole.indptr.astype(np.int64),
        indices=whole.indices.astype(np.int32),
        values=whole.data.astype(np.float32),
        escaped=per_row("escaped"),
        blocked=per_row("blocked"),
        rays_per_patch=traced.rays_per_patch,
        rays_cast=traced.rays_cast,
        covered=per_row("covered"),
        emitter_hits=_hits(reuse, last.emitter_hits, traced.emitter_hits),
    )


def _hits(reuse: RowReuse, last: EmitterHits | None, traced: EmitterHits | None) -> EmitterHits | None:
    """The kept rows' emitter hits (rows and emitter patches carried; the emitters are the same patches) and
    the traced rows', in row order."""
    if last is None and traced is None:
        return None
    here = reuse.last_to_here
    parts = []
    if last is not None:
        keep = here[last.row] >= 0
        parts.append((here[last.row[keep]], here[last.patch[keep]], last.coefficient[keep], last.geometry[keep]))
    if traced is not None:
        parts.append((reuse.traced[traced.row], traced.patch, traced.coefficient, traced.geometry))
    row = np.concatenate([p[0] for p in parts])
    order = np.argsort(row, kind="stable")
    return EmitterHits(
        row[order].astype(np.int64),
        np.concatenate([p[1] for p in parts])[order].astype(np.int32),
        np.concatenate([p[2] for p in parts])[order].astype(np.float32),
        np.concatenate([p[3] for p in parts]).reshape(-1, 2)[order].astype(np.float32),
    )


def per_light_rows(reuse: RowReuse, last: list, traced: list) -> list:
    """The pilot's per-patch light from outside (sky.sun_exposures, sky.textured_dome_light: per light a tuple of
    per-patch arrays): the kept rows the last pilot's, the traced rows ``traced``'s (the same of
    ``reuse.traced``)."""
    return [
        tuple(reuse.rows(before, now) for before, now in zip(last_light, traced_light))
        for last_light, traced_light in zip(last, traced)
    ]


def coefficients(reuse: RowReuse, last: DirectCoefficients, traced: DirectCoefficients) -> DirectCoefficients:
    """The pilot's direct coefficients: the kept rows the last pilot's (same emitter groups), the traced rows
    ``traced``'s (direct_coefficients of ``reuse.traced``)."""
    kept, last_rows = reuse.kept, reuse.earlier_row[reuse.kept]
    length = reuse.rows(np.diff(last.indptr), np.diff(traced.indptr), np.int64)
    indptr = np.concatenate([[0], np.cumsum(length)]).astype(np.int64)
    source_last = csr_entries(last.indptr, last_rows)
    source_traced = csr_entries(traced.indptr, np.arange(len(reuse.traced)))
    at_last = csr_entries(indptr, kept)
    at_traced = csr_entries(indptr, reuse.traced)

    def joined(name, dtype):
        out = np.zeros(int(indptr[-1]), dtype=dtype)
        out[at_last] = getattr(last, name)[source_last]
        out[at_traced] = getattr(traced, name)[source_traced]
        return out

    return DirectCoefficients(
        indptr,
        joined("group", np.int32),
        joined("light", np.float64),
        joined("light_square", np.float64),
        joined("hemisphere", np.float64),
        joined("hemisphere_square", np.float64),
        traced.light_samples,
        traced.hemisphere_rays,
    )
