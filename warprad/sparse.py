"""The sparse form-factor matrix: CSR storage, the kernels' view of it, and row products.

F is stored by rows (CSR): row i holds F_ij (dimensionless, the fraction of the
power leaving patch i that reaches patch j) for the patches j that patch i's rays
reached, and nothing for the pairs that exchanged no ray. Values are float32,
exact for ray counts (dyadic at a power-of-two ray count); sums are float64.
"""

import os
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import numpy as np
import warp as wp

from .warp_setup import FORWARD_ONLY, init_warp, over_row_ranges

wp.set_module_options(FORWARD_ONLY)

ROW_SUM_BLOCK_LINKS = 1 << 20  # links per block of FormFactors.row_sums: an 8 MB float64 temporary
# Below this many links a pass over the rows (~3 ns a link) is shorter than starting the
# threads that would share it (~1.5 ms), so it runs on one core.
PARALLEL_ROW_LINKS = 1 << 20


def csr_row_index(indptr: np.ndarray) -> np.ndarray:
    """(nnz,) the row of every stored link of a CSR matrix with row starts ``indptr``."""
    return np.repeat(np.arange(len(indptr) - 1), np.diff(indptr))


def csr_entries(indptr: np.ndarray, rows) -> np.ndarray:
    """The entry indices of CSR rows ``rows`` (``indptr``: (n + 1,) row starts), row after row."""
    length = indptr[rows + 1] - indptr[rows]
    return np.repeat(indptr[rows], length) + ranks(length)


def ranks(lengths) -> np.ndarray:
    """0 .. length - 1 for each of ``lengths``, one after another."""
    lengths = np.asarray(lengths, dtype=np.int64)
    start = np.cumsum(lengths) - lengths
    return np.arange(int(lengths.sum())) - np.repeat(start, lengths)


class EmitterHits(NamedTuple):
    """The hemisphere rays that met a sampled emitter patch: one entry per ray, in row order."""

    row: np.ndarray  # (h,) int64 the patch that cast the ray
    patch: np.ndarray  # (h,) int32 the emitter patch it met
    coefficient: np.ndarray  # (h,) float32 its MIS share of direct light per unit radiance (sampling.mis_coefficient)
    # (h, 2) float32 (cos_i cos_j, r^2): what the share is made of with the emitters' sampling
    # probabilities, for a relight that samples them anew (direct.reweighted_hits).
    geometry: np.ndarray


@dataclass
class FormFactors:
    """Sparse F in CSR: row i holds F_ij for the patches j that patch i sees."""

    indptr: np.ndarray  # (n + 1,) int64
    indices: np.ndarray  # (nnz,) int32
    values: np.ndarray  # (nnz,) float32, fraction of row i's rays landing on j
    escaped: np.ndarray  # (n,) float32 fraction of rays that hit nothing
    blocked: np.ndarray  # (n,) float32 fraction of rays that hit a back face
    rays_per_patch: int
    rays_cast: int
    # Fraction of each patch buried under other geometry (rays from there all met
    # back faces, as do normal and tilted probes): F, escaped and blocked are per
    # ray from the visible part, which is what other patches see.
    covered: np.ndarray | None = None  # (n,) float32
    # The hemisphere rays' MIS shares of direct light from sampled emitters
    # (warprad.direct sums them per emitter group); None when no emitter is sampled.
    emitter_hits: EmitterHits | None = None
    # Row mass of the links dropped below a link threshold (drop_small_links); None if none.
    dropped: np.ndarray | None = None  # (n,) float64
    # Rows given their analytic (contour-integral) values by warprad.viewfactors; None if none.
    analytic: np.ndarray | None = None  # (n,) bool

    @property
    def count(self) -> int:
        return len(self.indptr) - 1

    @property
    def nnz(self) -> int:
        return int(self.indptr[-1])

    def row_sums(self) -> np.ndarray:
        """sum_j F_ij per row, accumulated in float64 a block of rows at a time
        (casting all of F to float64 at once would touch an nnz-sized temporary)."""
        sums = np.zeros(self.count)
        filled = np.diff(self.indptr) > 0  # reduceat reads an empty row as its next element
        row = 0
        while row < self.count:
            end = int(np.searchsorted(self.indptr, self.indptr[row] + ROW_SUM_BLOCK_LINKS, side="right")) - 1
            end = min(max(end, row + 1), self.count)
            lo, hi = self.indptr[row], self.indptr[end]
            rows = np.flatnonzero(filled[row:end]) + row
            if rows.size:
                sums[rows] = np.add.reduceat(self.values[lo:hi].astype(np.float64), self.indptr[rows] - lo)
            row = end
        return sums

    def row_index(self) -> np.ndarray:
        """(nnz,) the row i of every stored link F_ij."""
        return csr_row_index(self.indptr)

    def to_scipy(self):
        import scipy.sparse

        return scipy.sparse.csr_matrix((self.values, self.indices, self.indptr), shape=(self.count, self.count))


@wp.struct
class SparseRows:
    """A CSR matrix (F, or a part of it) as the kernels read it; int32 row starts: nnz < 2^31."""

    indptr: wp.array(dtype=wp.int32)
    indices: wp.array(dtype=wp.int32)
    values: wp.array(dtype=wp.float32)


def sparse_rows(indptr, indices, values, device) -> SparseRows:
    """The kernels' view of a CSR matrix. On the CPU it aliases the NumPy arrays where
    their dtypes already match, so the links are not held twice."""
    rows = SparseRows()
    rows.indptr = wp.array(np.asarray(indptr, dtype=np.int32), dtype=wp.int32, device=device, copy=False)
    rows.indices = wp.array(np.asarray(indices, dtype=np.int32), dtype=wp.int32, device=device, copy=False)
    rows.values = wp.array(np.asarray(values, dtype=np.float32), dtype=wp.float32, device=device, copy=False)
    return rows


def drop_small_links(ff: FormFactors, threshold: float) -> FormFactors:
    """F without the links below ``threshold`` (dimensionless); their row mass goes to ``dropped``.

    Dropping mass d_i from row i changes the solution by at most
    max_i(rho_i d_i) max|B| / (1 - q) (q: the solver's contraction), which is
    what the bake reports. With one ray = 1 / rays_per_patch of a row, any
    threshold above that drops single-ray links, which at default settings
    hold about half of each row's mass: a bias, not noise.
    """
    rows = csr_row_index(ff.indptr)
    keep = ff.values >= threshold
    dropped = np.bincount(rows[~keep], weights=ff.values[~keep].astype(np.float64), minlength=ff.count)
    indptr = np.concatenate([[0], np.cumsum(np.bincount(rows[keep], minlength=ff.count))]).astype(np.int64)
    return replace(ff, indptr=indptr, indices=ff.indices[keep], values=ff.values[keep], dropped=dropped)


@wp.func
def gather(rows: SparseRows, radiosity: wp.array2d(dtype=Any), i: int, skip_self: int):
    """(sum_j F_ij B_j for channels 0, 1, 2 over j != i when skip_self, F_ii), in B's precision.

    One pass over the row serves every channel (1 or 3): the links are read once.
    """
    zero = type(radiosity[i, 0])(0.0)
    g0 = zero
    g1 = zero
    g2 = zero
    self_factor = zero
    rgb = radiosity.shape[1] == 3
    for k in range(rows.indptr[i], rows.indptr[i + 1]):
        j = rows.indices[k]
        f = type(zero)(rows.values[k])
        if j == i and skip_self != 0:
            self_factor += f
        else:
            g0 += f * radiosity[j, 0]
            if rgb:
                g1 += f * radiosity[j, 1]
                g2 += f * radiosity[j, 2]
    return g0, g1, g2, self_factor


@wp.func
def channel(c: int, g0: Any, g1: Any, g2: Any):
    g = g0
    if c == 1:
        g = g1
    elif c == 2:
        g = g2
    return g


@wp.kernel
def multiply_rows(rows: SparseRows, x: wp.array2d(dtype=wp.float64), first_row: int, out: wp.array2d(dtype=wp.float64)):
    i = first_row + wp.tid()
    g0, g1, g2, self_factor = gather(rows, x, i, 0)
    for c in range(x.shape[1]):
        out[i, c] = channel(c, g0, g1, g2)


def form_factor_product(ff: FormFactors, x, device="cpu") -> np.ndarray:
    """F @ x in float64 for x of shape (n,), (n, 1) or (n, 3), straight from F's float32 links
    (scipy would first cast the links to an nnz-sized float64 temporary)."""
    x = np.asarray(x, dtype=np.float64)
    columns = x.reshape(len(x), -1)
    if columns.shape[1] not in (1, 3):
        raise ValueError(f"form_factor_product takes 1 or 3 columns, not {columns.shape[1]}")
    dev = init_warp(device)
    rows = sparse_rows(ff.indptr, ff.indices, ff.values, dev)
    x_wp = wp.array(np.ascontiguousarray(columns), dtype=wp.float64, device=dev)
    out = wp.zeros_like(x_wp)

    def launch(lo, hi):
        wp.launch(multiply_rows, dim=hi - lo, inputs=[rows, x_wp, lo], outputs=[out], device=dev)

    over_rows(dev, __name__, ff.count, ff.nnz, launch)
    return out.numpy().reshape(x.shape)


def over_rows(device, module: str, count: int, links: int, launch):
    """``launch(lo, hi)`` over [0, count) rows of a matrix with ``links`` stored links, the kernels in ``module``:
    one range per CPU core from PARALLEL_ROW_LINKS links up, else one."""
    threads = (os.cpu_count() or 1) if links >= PARALLEL_ROW_LINKS else 1
    over_row_ranges(device, module, count, -(-count // threads), launch)
