"""Link storage against error on the Cornell grid: can storing fewer links beat casting fewer rays?

Issue 3 asks for "no storage for links below a threshold whose effect on the
answer is bounded and reported". The rays already store only pairs that
exchanged a ray (a pair with F_ij below 1 / rays_per_patch is stored with
probability ~ rays_per_patch x F_ij, unbiased), so any further cut has to beat
the plain knob, fewer rays, on bytes against error. Three are measured here,
each against Mitsuba (per-face RMS over faces and channels, benchmarks/data):

- fewer rays per patch (a link is an int32 column and a float32 F: 8 bytes);
- dropping links below a threshold (warprad's ``--link-threshold``);
- hierarchical cluster links, after Hanrahan, Salzman & Aupperle (1991), on
  the rays' own links: the coplanar patches of one mesh form a binary tree
  (median splits along the longest extent), and a link from patch i to patch j
  becomes one to the coarsest cluster C above j that looks small from i,
  ``2 r_C <= theta |x_i - x_C|`` (r_C: C's radius about its area centroid x_C).
  Order 0 gathers F_iC x C's area-mean B (8 bytes a link). Order 1 also keeps
  the link's first moment m_iC = sum_j F_ij (c_j - x_C) (c_j: patch centroids)
  and gathers F_iC <B>_C + m_iC . g_C, with g_C C's area-weighted least-squares
  gradient of B: exact where B is linear over C; 16 bytes a link (the moment's
  two in-plane components as float32).

Either cluster order gathers sum_j F_ij L_C(c_j) for a model L_C of B over C
(its mean, or its linear fit), so the change of row i's gather is at most
F_iC dev_C with dev_C = max_j in C |B_j - L_C(c_j)|. With
delta_i = rho_i sum_C F_iC dev_C (dev from the clustered answer),
|B_clustered - B_fine| <= (I - diag(rho) F)^-1 delta elementwise, since that
inverse is non-negative; ``max delta / (1 - q)`` bounds it without F. Both are
reported beside the measured change. This module is benchmark code: bake
does not cluster (see the README for why).
"""

from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

FINE_LINK_BYTES = 8  # int32 column + float32 F
MOMENT_LINK_BYTES = 16  # + the first moment's two in-plane float32 components


@dataclass
class ClusterTree:
    """Binary trees over coplanar patches of one mesh; cluster k is column n + k."""

    parent: np.ndarray  # (n + m,) int64 parent column, -1 at a root
    centre: np.ndarray  # (m, 3) area centroid x_C
    radius: np.ndarray  # (m,) max distance of a member patch's corner from x_C
    member_cluster: np.ndarray  # (memberships,) cluster of each (cluster, patch) membership
    member_patch: np.ndarray  # (memberships,) the patch
    mean: scipy.sparse.csr_matrix  # (m, n): <B>_C = mean @ B
    gradient: tuple  # 3 x (m, n): g_C = (gradient[0] @ B, ...), world axes

    @property
    def count(self) -> int:
        return len(self.radius)


def cluster_tree(patches, scene) -> ClusterTree:
    """Trees over each group of coplanar, same-facing patches of one mesh (twins apart)."""
    n = patches.count
    centroid = patches.vertices[patches.corners].mean(axis=1)
    mesh_of_face = np.repeat(np.arange(len(scene.meshes)), [m.face_count for m in scene.meshes])
    plane = np.round((patches.normal * centroid).sum(axis=1) / (1e-4 * scene.diagonal()))
    key = np.column_stack([mesh_of_face[patches.face], np.round(patches.normal * 1e3), plane])
    group = np.unique(key, axis=0, return_inverse=True)[1].reshape(-1)
    parent, members = np.full(n, -1, dtype=np.int64), []
    pending = [np.flatnonzero(group == g) for g in range(group.max() + 1)]
    parents = [-1] * len(pending)
    while pending:
        idx, up = pending.pop(), parents.pop()
        if len(idx) == 1:
            parent[idx[0]] = up
            continue
        node = n + len(members)
        members.append((idx, up))
        c = centroid[idx]
        order = idx[np.argsort(c[:, np.argmax(np.ptp(c, axis=0))], kind="stable")]
        half = len(order) // 2
        pending += [order[:half], order[half:]]
        parents += [node, node]
    parent = np.concatenate([parent, [up for _, up in members]])
    return _cluster_moments(patches, centroid, parent, [idx for idx, _ in members])


def _cluster_moments(patches, centroid, parent, members) -> ClusterTree:
    n, m = patches.count, len(members)
    sizes = np.array([len(idx) for idx in members])
    cluster = np.repeat(np.arange(m), sizes)
    patch = np.concatenate(members) if members else np.zeros(0, dtype=np.int64)
    area = patches.area[patch]
    total = np.bincount(cluster, weights=area, minlength=m)
    weight = area / total[cluster]
    centre = np.stack(
        [np.bincount(cluster, weights=weight * centroid[patch, a], minlength=m) for a in range(3)], axis=1
    )
    offset = centroid[patch] - centre[cluster]
    corner_reach = np.linalg.norm(patches.vertices[patches.corners[patch]] - centre[cluster][:, None], axis=2).max(
        axis=1
    )
    radius = np.zeros(m)
    np.maximum.at(radius, cluster, corner_reach)
    second = np.zeros((m, 3, 3))
    np.add.at(second, cluster, weight[:, None, None] * offset[:, :, None] * offset[:, None, :])
    # The members are coplanar: the second moment has rank 2 and its pseudo-inverse the in-plane gradient.
    coefficient = np.einsum("kab,kb->ka", np.linalg.pinv(second, rcond=1e-9)[cluster], weight[:, None] * offset)
    matrix = lambda values: scipy.sparse.csr_matrix((values, (cluster, patch)), shape=(m, n))  # noqa: E731
    return ClusterTree(
        parent, centre, radius, cluster, patch, matrix(weight), tuple(matrix(coefficient[:, a]) for a in range(3))
    )


def cluster_columns(ff, centroid, tree: ClusterTree, theta: float) -> np.ndarray:
    """Each link's column: its patch, or the coarsest cluster above it with 2 r_C <= theta |x_i - x_C|."""
    n = ff.count
    rows = ff.row_index()
    chosen = ff.indices.astype(np.int64)
    candidate = tree.parent[chosen]
    active = np.flatnonzero(candidate >= 0)
    while active.size:
        c = candidate[active]
        small = 2.0 * tree.radius[c - n] <= theta * np.linalg.norm(centroid[rows[active]] - tree.centre[c - n], axis=1)
        chosen[active[small]] = c[small]
        candidate[active] = np.where(small, tree.parent[c], -1)
        active = active[small & (candidate[active] >= 0)]
    return chosen


@dataclass
class ClusteredLinks:
    """F with cluster links: fine part (n, n), cluster part (n, m), and (order 1) the links' moments."""

    fine: scipy.sparse.csr_matrix
    to_cluster: scipy.sparse.csr_matrix
    moments: tuple  # 3 x (n, m), empty at order 0
    tree: ClusterTree
    centroid: np.ndarray  # (n, 3) patch centroids, where the order-1 model is evaluated

    @property
    def links(self) -> int:
        return self.fine.nnz + self.to_cluster.nnz

    @property
    def bytes(self) -> int:
        per_cluster_link = MOMENT_LINK_BYTES if self.moments else FINE_LINK_BYTES
        return FINE_LINK_BYTES * self.fine.nnz + per_cluster_link * self.to_cluster.nnz

    def gather(self, b):
        """sum_j F_ij B_j as the cluster links estimate it, for B of shape (n,) or (n, channels)."""
        out = self.fine @ b + self.to_cluster @ (self.tree.mean @ b)
        for moment, gradient in zip(self.moments, self.tree.gradient):
            out += moment @ (gradient @ b)
        return out

    def deviation(self, b):
        """(m, channels) dev_C = max over C's patches of |B_j - L_C(c_j)| for B (n, channels)."""
        t = self.tree
        model = (t.mean @ b)[t.member_cluster]
        if self.moments:
            centroid_offset = self.centroid[t.member_patch] - t.centre[t.member_cluster]
            for a, gradient in enumerate(t.gradient):
                model += centroid_offset[:, a : a + 1] * (gradient @ b)[t.member_cluster]
        dev = np.zeros((t.count, b.shape[1]))
        np.maximum.at(dev, t.member_cluster, np.abs(b[t.member_patch] - model))
        return dev


def clustered_links(ff, centroid, tree: ClusterTree, theta: float, order: int) -> ClusteredLinks:
    n = ff.count
    rows = ff.row_index()
    values = ff.values.astype(np.float64)
    column = cluster_columns(ff, centroid, tree, theta)
    fine = column < n
    fine_part = scipy.sparse.csr_matrix((values[fine], (rows[fine], column[fine])), shape=(n, n))
    lumped = ~fine
    cluster = column[lumped] - n
    as_matrix = lambda w: scipy.sparse.csr_matrix((w, (rows[lumped], cluster)), shape=(n, tree.count))  # noqa: E731 (sums duplicates)
    moments = ()
    if order == 1:
        offset = centroid[ff.indices[lumped]] - tree.centre[cluster]
        moments = tuple(as_matrix(values[lumped] * offset[:, a]) for a in range(3))
    return ClusteredLinks(fine_part, as_matrix(values[lumped]), moments, tree, centroid)


def solve_system(gather, rho, rhs):
    """B = rhs + rho * gather(B) per channel by BiCGSTAB (rtol 1e-11), from B = rhs."""
    out = np.zeros_like(rhs)
    for c in range(rhs.shape[1]):
        r = rho[:, c]
        operator = scipy.sparse.linalg.LinearOperator(
            (len(r), len(r)), matvec=lambda b, r=r: b - r * gather(b), dtype=np.float64
        )
        out[:, c], info = scipy.sparse.linalg.bicgstab(operator, rhs[:, c], x0=rhs[:, c], rtol=1e-11, maxiter=5000)
        if info != 0:
            raise RuntimeError(f"BiCGSTAB did not converge (info {info})")
    return out


def clustered_bake(result, theta: float, order: int, tree: ClusterTree | None = None):
    """(face radiosity (F, 3), ClusteredLinks, change and bounds dict) for a bake's links clustered.

    The system solved is the bake's own: its emission term is recovered as
    E = B - rho F B from the bake's solution (exact up to the solver's residual).
    """
    from warprad.interpolate import face_values

    ff, p = result.form_factors, result.patches
    centroid = p.vertices[p.corners].mean(axis=1)
    tree = tree or cluster_tree(p, result.scene)
    fine_b = np.broadcast_to(result.solve.radiosity, (p.count, 3)).astype(np.float64)
    rho = result.patch_rho
    matrix = ff.to_scipy().astype(np.float64)
    emission = fine_b - rho * (matrix @ fine_b)
    links = clustered_links(ff, centroid, tree, theta, order)
    b = solve_system(links.gather, rho, emission)
    delta = rho * (links.to_cluster @ links.deviation(b))
    bound = solve_system(lambda x: matrix @ x, rho, delta)
    scale = float(np.abs(fine_b).max())
    change = {
        "max_change": float(np.abs(b - fine_b).max()) / scale,
        "elementwise_bound": float(bound.max()) / scale,
        "global_bound": float(delta.max()) / max(1.0 - result.solve.contraction, 1e-300) / scale,
        "bound_holds": bool(np.all(np.abs(b - fine_b) <= bound * (1 + 1e-6) + 1e-9 * scale)),
    }
    patch_b = b + (result.patch_radiosity - fine_b)  # small emitters' own emission, added back after the solve
    covered = ff.covered[:, None]
    faces = face_values(
        p.face, p.area, (1 - covered) * patch_b + covered * result.patch_emission, result.scene.face_count
    )
    return faces, links, change


def link_storage(grid_stage, reference, seeds=(0, 1, 2), quick=False) -> list:
    """Rows of (method, knob, links, MB, RMS and max error against Mitsuba, bound) on the Cornell grid, per method."""
    import warprad
    from benchmarks.validation import relative_errors, rms_and_max

    def errors(result, faces=None):
        rel = relative_errors(result if faces is None else replace(result, face_radiosity=faces), reference)[1]
        return rms_and_max(rel)

    samples = {}
    rays = (256, 512) if quick else (128, 256, 512, 1024)
    for seed in seeds:
        for n_rays in rays:
            r = warprad.bake(grid_stage, rays_per_patch=n_rays, seed=seed)
            samples.setdefault(("rays", n_rays), []).append({"links": r.form_factors.nnz, "error": errors(r)})
            if n_rays != 512:
                continue
            cut = warprad.bake(grid_stage, seed=seed, link_threshold=1.5 / n_rays)
            samples.setdefault(("drop single-ray links", 1.5 / n_rays), []).append(
                {
                    "links": cut.form_factors.nnz,
                    "error": errors(cut),
                    "global_bound": cut.summary["link_threshold_error_bound"],
                }
            )
            tree = cluster_tree(r.patches, r.scene)
            for order in (0, 1):
                for theta in (0.5,) if quick else (0.25, 0.5, 1.0):
                    faces, links, change = clustered_bake(r, theta, order, tree)
                    samples.setdefault((f"clusters, order {order}", theta), []).append(
                        {"links": links.links, "bytes": links.bytes, "error": errors(r, faces), **change}
                    )
    return [_summary_row(method, knob, runs) for (method, knob), runs in samples.items()]


def _summary_row(method, knob, runs) -> dict:
    row = {
        "method": method,
        "knob": knob,
        "links": int(np.median([s["links"] for s in runs])),
        "mb": float(np.median([s.get("bytes", FINE_LINK_BYTES * s["links"]) for s in runs])) / 1e6,
        "rms_error": float(np.sqrt(np.mean([s["error"][0] ** 2 for s in runs]))),
        "max_error": float(np.max([s["error"][1] for s in runs])),
        "seeds": len(runs),
    }
    for key in ("max_change", "elementwise_bound", "global_bound"):
        if key in runs[0]:
            row[key] = float(np.max([s[key] for s in runs]))
    if "bound_holds" in runs[0]:
        row["bound_holds"] = all(s["bound_holds"] for s in runs)
    return row


def print_link_storage(rows):
    print(
        f"  {'method':24s} {'knob':>8s} {'links':>9s} {'MB':>6s} {'RMS':>7s} {'max':>7s}  change / bound (max|dB| / "
        "max B)"
    )
    for r in rows:
        bound = (
            f"  {r['max_change']:.1e} / {r['elementwise_bound']:.1e} (global {r['global_bound']:.1e})"
            if "max_change" in r
            else (f"  - / global {r['global_bound']:.1e}" if "global_bound" in r else "")
        )
        print(
            f"  {r['method']:24s} {r['knob']:8.4g} {r['links']:9d} {r['mb']:6.1f} {100 * r['rms_error']:6.2f}% "
            f"{100 * r['max_error']:6.2f}%{bound}"
        )


def plot_link_storage(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = sorted((r for r in rows if r["method"] == method), key=lambda r: r["mb"])
        ax.plot([r["mb"] for r in mine], [100 * r["rms_error"] for r in mine], "o-", label=method)
        for r in mine:
            ax.annotate(
                f"{r['knob']:.4g}",
                (r["mb"], 100 * r["rms_error"]),
                fontsize=7,
                xytext=(3, 3),
                textcoords="offset points",
            )
    ax.set_xlabel("form-factor links, MB")
    ax.set_ylabel("RMS per-face error against Mitsuba, %")
    ax.set_yscale("log")
    ax.set_title(
        "Cornell grid: link storage against error\n(labels: rays per patch, link threshold, theta)", fontsize=10
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
