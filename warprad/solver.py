"""Solve (I - diag(rho) F) B = E by Gauss-Seidel sweeps in a Warp kernel.

B and E are outgoing radiance per patch and channel (the units of
``emissiveColor``); rho is per patch and channel. The system is strictly
diagonally dominant when rho < 1 and row sums <= 1, so the sweeps converge;
the contraction factor q = max_i rho_i sum_j F_ij bounds the true error:
``max|B - B*| <= max|residual| / (1 - q)``, whatever method produced B.

As rho -> 1 plain sweeps slow down (about log(tol) / log(rho) of them) because
the slowest error is the nearly uniform 'ambient' mode that every sweep only
shrinks by ~rho. ``coarse_correction`` removes that mode after each sweep:
a one-unknown-per-channel Galerkin correction B += c with
c = sum_i A_i r_i / sum_i A_i (1 - rho_i s_i) (r the residual, s the row sums),
which makes a closed room at rho = 0.999 converge in a few sweeps.

Methods: "gauss-seidel" (default; "sor" with ``omega`` != 1 over-relaxes) runs
its rows in order on one thread, "jacobi" updates all rows in parallel. Each
row's links are read once for all its channels (1 or 3), and the residual that
decides when to stop is computed on every CPU core.
Precision: F is stored as float32, which is exact for its values (hit counts
/ rays_per_patch, dyadic when rays_per_patch is a power of two, and any count
below 2^24). B, E, rho and every sum are float64 by default: in float32 the
rounding of B (~6e-8 B) is amplified by 1 / (1 - rho), so at rho = 0.999 the
residual stalls near 1e-4 of E and the solve cannot reach a 1e-5 tolerance
(``precision="float32"`` exists to show this; see tests/test_stability.py).
"""

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import warp as wp

from .errors import WarpradError
from .formfactors import FormFactors, SparseRows, sparse_rows
from .warp_setup import FORWARD_ONLY, init_warp, over_row_ranges

wp.set_module_options(FORWARD_ONLY)

METHODS = ("gauss-seidel", "sor", "jacobi")
# Below this many links a residual pass (~3 ns a link) is shorter than starting the
# threads that would share it (~1.5 ms): a 588-patch furnace's 723 sweeps took 1.55 s
# threaded against 0.63 s on one core.
PARALLEL_RESIDUAL_LINKS = 1 << 20


@dataclass
class SolveResult:
    radiosity: np.ndarray  # (n, channels) float64 radiance
    iterations: int
    relative_residual: float  # max|E + rho F B - B| / max|E|
    relative_error_bound: float  # bound on max|B - B*| / max|B|
    contraction: float  # q = max_i rho_i * rowsum_i
    method: str = "gauss-seidel"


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


@wp.func
def solved(rho: wp.array2d(dtype=Any), emission: wp.array2d(dtype=Any), i: int, c: int, gathered: Any, self_factor: Any):
    """Row i solved for B_i with the other B_j held: (E_i + rho_i sum_j F_ij B_j) / (1 - rho_i F_ii)."""
    return (emission[i, c] + rho[i, c] * gathered) / (type(gathered)(1.0) - rho[i, c] * self_factor)


@wp.kernel
def gauss_seidel_sweep(
    rows: SparseRows,
    rho: wp.array2d(dtype=Any),
    emission: wp.array2d(dtype=Any),
    omega: Any,
    radiosity: wp.array2d(dtype=Any),
):
    # One thread walks the rows in order: each row sees the rows above it
    # already updated, which is what makes this Gauss-Seidel and not Jacobi.
    n = rows.indptr.shape[0] - 1
    for i in range(n):
        g0, g1, g2, self_factor = gather(rows, radiosity, i, 1)
        for c in range(radiosity.shape[1]):
            row = solved(rho, emission, i, c, channel(c, g0, g1, g2), self_factor)
            radiosity[i, c] = radiosity[i, c] + omega * (row - radiosity[i, c])


@wp.kernel
def jacobi_sweep(
    rows: SparseRows,
    rho: wp.array2d(dtype=Any),
    emission: wp.array2d(dtype=Any),
    radiosity: wp.array2d(dtype=Any),
    updated: wp.array2d(dtype=Any),
):
    i = wp.tid()
    g0, g1, g2, self_factor = gather(rows, radiosity, i, 1)
    for c in range(radiosity.shape[1]):
        updated[i, c] = solved(rho, emission, i, c, channel(c, g0, g1, g2), self_factor)


@wp.kernel
def radiosity_residual(
    rows: SparseRows,
    rho: wp.array2d(dtype=Any),
    emission: wp.array2d(dtype=Any),
    radiosity: wp.array2d(dtype=Any),
    first_row: int,
    residual: wp.array2d(dtype=Any),
):
    i = first_row + wp.tid()
    g0, g1, g2, self_factor = gather(rows, radiosity, i, 0)
    for c in range(radiosity.shape[1]):
        residual[i, c] = emission[i, c] + rho[i, c] * channel(c, g0, g1, g2) - radiosity[i, c]


@wp.kernel
def multiply_rows(rows: SparseRows, x: wp.array2d(dtype=wp.float64), first_row: int, out: wp.array2d(dtype=wp.float64)):
    i = first_row + wp.tid()
    g0, g1, g2, self_factor = gather(rows, x, i, 0)
    for c in range(x.shape[1]):
        out[i, c] = channel(c, g0, g1, g2)


def form_factor_product(ff: FormFactors, x, device="cpu") -> np.ndarray:
    """F @ x in float64 for x of shape (n,), (n, 1) or (n, 3), straight from F's float32 links.

    scipy would first cast the links to float64: an nnz-sized temporary whose
    first touch took 2.5 s at 30 M links on this machine, against ~0.1 s here.
    """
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

    _over_rows(dev, ff.count, ff.nnz, launch)
    return out.numpy().reshape(x.shape)


def _over_rows(device, count: int, links: int, launch):
    """``launch(lo, hi)`` over [0, count) rows: one range per CPU core from PARALLEL_RESIDUAL_LINKS links up, else one."""
    threads = (os.cpu_count() or 1) if links >= PARALLEL_RESIDUAL_LINKS else 1
    over_row_ranges(device, __name__, count, -(-count // threads), launch)


@wp.kernel
def add_per_channel(correction: wp.array(dtype=Any), radiosity: wp.array2d(dtype=Any)):
    i, c = wp.tid()
    radiosity[i, c] = radiosity[i, c] + correction[c]


def _declare_overloads(scalar):
    """Instantiate the generic kernels for one precision (float64 ships precompiled with the module)."""
    matrix = wp.array2d(dtype=scalar)
    wp.overload(gauss_seidel_sweep, {"rho": matrix, "emission": matrix, "omega": scalar, "radiosity": matrix})
    wp.overload(jacobi_sweep, {"rho": matrix, "emission": matrix, "radiosity": matrix, "updated": matrix})
    wp.overload(radiosity_residual, {"rho": matrix, "emission": matrix, "radiosity": matrix, "first_row": int, "residual": matrix})
    wp.overload(add_per_channel, {"correction": wp.array(dtype=scalar), "radiosity": matrix})


_declare_overloads(wp.float64)
PRECISIONS = {"float64": (np.float64, wp.float64), "float32": (np.float32, wp.float32)}


class _System:
    """The CSR system on a device, with the host-side pieces the stopping rule needs."""

    def __init__(self, ff: FormFactors, row_sums, rho, emission, area, device, precision):
        self.device = init_warp(device)
        self.np_type, self.wp_type = PRECISIONS[precision]
        self.csr = sparse_rows(ff.indptr, ff.indices, ff.values, self.device)
        self.rho = wp.array(rho.astype(self.np_type), device=self.device)
        self.emission = wp.array(emission.astype(self.np_type), device=self.device)
        self.shape = emission.shape
        weights = np.ones(ff.count) if area is None else np.asarray(area, dtype=np.float64)
        self.weights = weights
        # sum_i A_i (1 - rho_i s_i) per channel: the coarse operator R K P.
        self.coarse_diagonal = weights @ (1.0 - rho * row_sums[:, None])

    def residual(self, radiosity, out):
        """E + rho F B - B, its rows split over the CPU cores (each range writes only its own)."""

        def rows(lo, hi):
            inputs = [self.csr, self.rho, self.emission, radiosity, lo]
            wp.launch(radiosity_residual, dim=hi - lo, inputs=inputs, outputs=[out], device=self.device)

        _over_rows(self.device, self.shape[0], self.csr.indices.shape[0], rows)
        return out.numpy()

    def correct(self, residual, radiosity):
        shift = (self.weights @ residual) / np.maximum(self.coarse_diagonal, 1e-300)
        wp.launch(add_per_channel, dim=self.shape, inputs=[wp.array(shift.astype(self.np_type), device=self.device)], outputs=[radiosity], device=self.device)


def solve_radiosity(ff: FormFactors, rho, emission, tolerance=1e-5, max_iterations=10000, device="cpu", source=None,
                    method="gauss-seidel", omega=1.0, coarse_correction=True, area=None, precision="float64") -> SolveResult:
    """Iterate until max|residual| <= tolerance * max|E|; raise if that never happens."""
    if precision not in PRECISIONS:
        raise WarpradError(source, f"unknown solver precision '{precision}' (choose from {', '.join(PRECISIONS)})")
    if method not in METHODS:
        raise WarpradError(source, f"unknown solver method '{method}' (choose from {', '.join(METHODS)})")
    rho = np.ascontiguousarray(rho, dtype=np.float64)
    emission = np.ascontiguousarray(emission, dtype=np.float64)
    if emission.ndim != 2 or emission.shape[1] not in (1, 3):
        raise WarpradError(source, f"radiosity needs 1 (grey) or 3 (RGB) channels per patch, not shape {emission.shape}")
    row_sums = ff.row_sums()
    contraction = float(np.max(rho.max(axis=1) * row_sums, initial=0.0))
    scale = float(np.abs(emission).max(initial=0.0))
    if scale == 0.0:
        return SolveResult(np.zeros_like(emission), 0, 0.0, 0.0, contraction, method)
    if ff.nnz >= 2**31:
        raise WarpradError(source, f"{ff.nnz} form-factor links exceed the solver's int32 indexing")
    system = _System(ff, row_sums, rho, emission, area, device, precision)
    relative = np.inf
    for sweep, b, residual in _sweeps(system, emission, method, omega, coarse_correction, max_iterations):
        relative = float(np.abs(residual).max()) / scale
        if relative <= tolerance:
            values = b.numpy().astype(np.float64)
            return SolveResult(values, sweep, relative, error_bound(relative, scale, contraction, values), contraction, method)
    raise WarpradError(
        source,
        f"{method} did not converge: relative residual {relative:.3g} after {max_iterations} sweeps "
        f"(tolerance {tolerance:g}, contraction {contraction:.6f}); raise --max-iterations or --tolerance",
    )


def error_bound(relative_residual: float, scale: float, contraction: float, radiosity) -> float:
    """Bound on max|B - B*| / max|B| from the relative residual (see the module docstring)."""
    return relative_residual * scale / max(1.0 - contraction, 1e-300) / max(float(np.abs(radiosity).max()), 1e-300)


def _sweeps(system, emission, method, omega, coarse_correction, sweeps):
    """(sweep, B, residual) after each sweep, from B = E; the coarse correction is applied when the
    caller asks for the next. One loop for the solve and for ``sweep_history``: the same arithmetic."""
    b = wp.array(emission.astype(system.np_type), device=system.device)  # start from the emission: B >= E throughout
    spare, r_wp = wp.zeros_like(b), wp.zeros_like(b)
    relax = system.wp_type(omega if method == "sor" else 1.0)
    for sweep in range(1, sweeps + 1):
        if method == "jacobi":
            wp.launch(jacobi_sweep, dim=system.shape[0], inputs=[system.csr, system.rho, system.emission, b], outputs=[spare], device=system.device)
            b, spare = spare, b
        else:
            wp.launch(gauss_seidel_sweep, dim=1, inputs=[system.csr, system.rho, system.emission, relax], outputs=[b], device=system.device)
        residual = system.residual(b, r_wp)
        yield sweep, b, residual
        if coarse_correction:
            # Correct only between sweeps: the answer always comes from a sweep, so
            # a patch that sees nothing keeps exactly B = E.
            system.correct(residual, b)


def sweep_history(ff: FormFactors, rho, emission, sweeps: int, device="cpu", method="gauss-seidel", omega=1.0,
                  coarse_correction=True, area=None):
    """((sweeps, n, 3) B after each sweep, (sweeps, n, 3) its residual) of ``solve_radiosity``'s float64
    iteration, run for exactly ``sweeps`` sweeps. Every sweep, the correction and the residual are linear
    in E, so for E = sum_m a_m E_m the iterates are sum_m a_m (those of E_m): warprad.transport_cache
    re-solves for new light from these."""
    rho = np.ascontiguousarray(rho, dtype=np.float64)
    emission = np.ascontiguousarray(emission, dtype=np.float64)
    system = _System(ff, ff.row_sums(), rho, emission, area, device, "float64")
    values, residuals = np.zeros((sweeps,) + emission.shape), np.zeros((sweeps,) + emission.shape)
    for sweep, b, residual in _sweeps(system, emission, method, omega, coarse_correction, sweeps):
        values[sweep - 1], residuals[sweep - 1] = b.numpy(), residual
    return values, residuals


def solve_gauss_seidel(ff, rho, emission, tolerance=1e-5, max_iterations=10000, device="cpu", source=None, **options):
    return solve_radiosity(ff, rho, emission, tolerance, max_iterations, device, source, "gauss-seidel", **options)


def solve_progressive(ff: FormFactors, rho, emission, area, tolerance=1e-5, max_shots=1_000_000) -> SolveResult:
    """Progressive refinement (Southwell shooting, Cohen et al. 1988), a NumPy reference.

    Repeatedly shoots the patch with the most unshot power A_i dB_i, using
    reciprocity (F_ji = A_i F_ij / A_j) to spread it along row i of F; stops when
    the largest unshot power is below ``tolerance`` x the emitted power. Because
    it relies on reciprocity, it solves the transpose of the gathering system:
    with estimated F its answer differs from Gauss-Seidel's by the estimator's
    reciprocity error.
    """
    rho = np.asarray(rho, dtype=np.float64)
    b = np.array(emission, dtype=np.float64)
    unshot = b.copy()
    area = np.asarray(area, dtype=np.float64)
    power = area * unshot.sum(axis=1)
    emitted = float(power.sum())
    shots = 0
    while shots < max_shots and emitted > 0:
        i = int(np.argmax(power))
        if power[i] <= tolerance * emitted:
            break
        lo, hi = ff.indptr[i], ff.indptr[i + 1]
        j = ff.indices[lo:hi]
        gain = rho[j] * ((area[i] * ff.values[lo:hi]) / np.maximum(area[j], 1e-300))[:, None] * unshot[i]
        b[j] += gain
        unshot[j] += gain
        unshot[i] = 0.0
        power[j] = area[j] * unshot[j].sum(axis=1)
        power[i] = 0.0
        shots += 1
    relative = float(power.max(initial=0.0)) / emitted if emitted > 0 else 0.0
    return SolveResult(b, shots, relative, float("nan"), float(np.max(rho.max(axis=1) * ff.row_sums(), initial=0.0)), "progressive")
