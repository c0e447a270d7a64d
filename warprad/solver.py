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
residual stalls around 1e-3 of E and the solve cannot reach a 1e-5 tolerance
(``precision="float32"`` exists to show this; see tests/test_stability.py).
"""

from dataclasses import dataclass
from typing import Any

import numpy as np
import warp as wp

from .errors import WarpradError
from .settings import BakeSettings
from .sparse import FormFactors, SparseRows, channel, gather, over_rows, sparse_rows
from .warp_setup import FORWARD_ONLY, init_warp

wp.set_module_options(FORWARD_ONLY)


@dataclass
class SolveResult:
    radiosity: np.ndarray  # (n, channels) float64 radiance
    iterations: int
    relative_residual: float  # max|E + rho F B - B| / max|E|
    relative_error_bound: float  # bound on max|B - B*| / max|B|
    contraction: float  # q = max_i rho_i * rowsum_i
    method: str = "gauss-seidel"


@wp.func
def solved(
    rho: wp.array2d(dtype=Any), emission: wp.array2d(dtype=Any), i: int, c: int, gathered: Any, self_factor: Any
):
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
def add_per_channel(correction: wp.array(dtype=Any), radiosity: wp.array2d(dtype=Any)):
    i, c = wp.tid()
    radiosity[i, c] = radiosity[i, c] + correction[c]


def _declare_overloads(scalar):
    """Instantiate the generic kernels for one precision (float64 ships precompiled with the module)."""
    matrix = wp.array2d(dtype=scalar)
    wp.overload(gauss_seidel_sweep, {"rho": matrix, "emission": matrix, "omega": scalar, "radiosity": matrix})
    wp.overload(jacobi_sweep, {"rho": matrix, "emission": matrix, "radiosity": matrix, "updated": matrix})
    wp.overload(
        radiosity_residual,
        {"rho": matrix, "emission": matrix, "radiosity": matrix, "first_row": int, "residual": matrix},
    )
    wp.overload(add_per_channel, {"correction": wp.array(dtype=scalar), "radiosity": matrix})


_declare_overloads(wp.float64)
PRECISIONS = {"float64": (np.float64, wp.float64), "float32": (np.float32, wp.float32)}  # settings.SOLVER_PRECISIONS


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

        over_rows(self.device, __name__, self.shape[0], self.csr.indices.shape[0], rows)
        return out.numpy()

    def correct(self, residual, radiosity):
        shift = (self.weights @ residual) / np.maximum(self.coarse_diagonal, 1e-300)
        wp.launch(
            add_per_channel,
            dim=self.shape,
            inputs=[wp.array(shift.astype(self.np_type), device=self.device)],
            outputs=[radiosity],
            device=self.device,
        )


def solve_radiosity(
    ff: FormFactors, rho, emission, settings: BakeSettings | None = None, area=None, source=None
) -> SolveResult:
    """Iterate until max|residual| <= tolerance * max|E|; raise if that never happens.

    ``settings`` gives the method (``solver``, ``sor_omega``, ``coarse_correction``,
    ``solver_precision``), the stopping rule (``tolerance``, ``max_iterations``) and
    the device; ``area`` (n,) weights the coarse correction (None: equal weights);
    ``source`` names the stage in errors.
    """
    settings = settings or BakeSettings()
    method, omega, tolerance, max_iterations = (
        settings.solver,
        settings.sor_omega,
        settings.tolerance,
        settings.max_iterations,
    )
    rho = np.ascontiguousarray(rho, dtype=np.float64)
    emission = np.ascontiguousarray(emission, dtype=np.float64)
    if emission.ndim != 2 or emission.shape[1] not in (1, 3):
        raise WarpradError(
            source, f"radiosity needs 1 (grey) or 3 (RGB) channels per patch, not shape {emission.shape}"
        )
    row_sums = ff.row_sums()
    contraction = float(np.max(rho.max(axis=1) * row_sums, initial=0.0))
    scale = float(np.abs(emission).max(initial=0.0))
    if scale == 0.0:
        return SolveResult(np.zeros_like(emission), 0, 0.0, 0.0, contraction, method)
    if ff.nnz >= 2**31:
        raise WarpradError(source, f"{ff.nnz} form-factor links exceed the solver's int32 indexing")
    system = _System(ff, row_sums, rho, emission, area, settings.device, settings.solver_precision)
    relative = np.inf
    for sweep, b, residual in _sweeps(system, emission, method, omega, settings.coarse_correction, max_iterations):
        relative = float(np.abs(residual).max()) / scale
        if relative <= tolerance:
            values = b.numpy().astype(np.float64)
            bound = error_bound(relative, scale, contraction, values)
            return SolveResult(values, sweep, relative, bound, contraction, method)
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
            wp.launch(
                jacobi_sweep,
                dim=system.shape[0],
                inputs=[system.csr, system.rho, system.emission, b],
                outputs=[spare],
                device=system.device,
            )
            b, spare = spare, b
        else:
            wp.launch(
                gauss_seidel_sweep,
                dim=1,
                inputs=[system.csr, system.rho, system.emission, relax],
                outputs=[b],
                device=system.device,
            )
        residual = system.residual(b, r_wp)
        yield sweep, b, residual
        if coarse_correction:
            # Correct only between sweeps: the answer always comes from a sweep, so
            # a patch that sees nothing keeps exactly B = E.
            system.correct(residual, b)


def sweep_history(ff: FormFactors, rho, emission, sweeps: int, settings: BakeSettings, area=None):
    """((sweeps, n, 3) B after each sweep, (sweeps, n, 3) its residual) of ``solve_radiosity``'s float64
    iteration with ``settings``' method, run for exactly ``sweeps`` sweeps. Every sweep, the correction
    and the residual are linear in E, so for E = sum_m a_m E_m the iterates are sum_m a_m (those of
    E_m): warprad.transport_cache re-solves for new light from these."""
    rho = np.ascontiguousarray(rho, dtype=np.float64)
    emission = np.ascontiguousarray(emission, dtype=np.float64)
    system = _System(ff, ff.row_sums(), rho, emission, area, settings.device, "float64")
    values, residuals = np.zeros((sweeps,) + emission.shape), np.zeros((sweeps,) + emission.shape)
    method, omega, coarse = settings.solver, settings.sor_omega, settings.coarse_correction
    for sweep, b, residual in _sweeps(system, emission, method, omega, coarse, sweeps):
        values[sweep - 1], residuals[sweep - 1] = b.numpy(), residual
    return values, residuals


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
    return SolveResult(
        b, shots, relative, float("nan"), float(np.max(rho.max(axis=1) * ff.row_sums(), initial=0.0)), "progressive"
    )
