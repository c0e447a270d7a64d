"""Solve (I - diag(rho) F) B = E by Gauss-Seidel sweeps in a Warp kernel.

B and E are outgoing radiance per patch and channel (the units of
``emissiveColor``); rho is per patch and channel. The system is strictly
diagonally dominant when rho < 1 and row sums <= 1, so the sweeps converge;
the contraction factor q = max_i rho_i sum_j F_ij bounds the true error:
``max|B - B*| <= max|residual| / (1 - q)``. F is float32 as estimated; B,
E, rho and all accumulation are float64.
"""

from dataclasses import dataclass

import numpy as np
import warp as wp

from .errors import WarpradError
from .formfactors import FormFactors
from .warp_setup import init_warp


@dataclass
class SolveResult:
    radiosity: np.ndarray  # (n, channels) float64 radiance
    iterations: int
    relative_residual: float  # max|E + rho F B - B| / max|E|
    relative_error_bound: float  # bound on max|B - B*| / max|B|
    contraction: float  # q = max_i rho_i * rowsum_i


@wp.kernel
def gauss_seidel_sweep(
    indptr: wp.array(dtype=wp.int32),
    indices: wp.array(dtype=wp.int32),
    values: wp.array(dtype=wp.float32),
    rho: wp.array2d(dtype=wp.float64),
    emission: wp.array2d(dtype=wp.float64),
    radiosity: wp.array2d(dtype=wp.float64),
):
    # One thread walks the rows in order: each row sees the rows above it
    # already updated, which is what makes this Gauss-Seidel and not Jacobi.
    n = indptr.shape[0] - 1
    channels = radiosity.shape[1]
    for i in range(n):
        for c in range(channels):
            gathered = wp.float64(0.0)
            self_factor = wp.float64(0.0)
            for k in range(indptr[i], indptr[i + 1]):
                j = indices[k]
                f = wp.float64(values[k])
                if j == i:
                    self_factor += f
                else:
                    gathered += f * radiosity[j, c]
            radiosity[i, c] = (emission[i, c] + rho[i, c] * gathered) / (wp.float64(1.0) - rho[i, c] * self_factor)


@wp.kernel
def radiosity_residual(
    indptr: wp.array(dtype=wp.int32),
    indices: wp.array(dtype=wp.int32),
    values: wp.array(dtype=wp.float32),
    rho: wp.array2d(dtype=wp.float64),
    emission: wp.array2d(dtype=wp.float64),
    radiosity: wp.array2d(dtype=wp.float64),
    residual: wp.array2d(dtype=wp.float64),
):
    i, c = wp.tid()
    gathered = wp.float64(0.0)
    for k in range(indptr[i], indptr[i + 1]):
        gathered += wp.float64(values[k]) * radiosity[indices[k], c]
    residual[i, c] = emission[i, c] + rho[i, c] * gathered - radiosity[i, c]


def solve_gauss_seidel(ff: FormFactors, rho, emission, tolerance=1e-5, max_iterations=10000, device="cpu", source=None) -> SolveResult:
    """Sweep until max|residual| <= tolerance * max|E|; raise if that never happens."""
    rho = np.ascontiguousarray(rho, dtype=np.float64)
    emission = np.ascontiguousarray(emission, dtype=np.float64)
    contraction = float(np.max(rho.max(axis=1) * ff.row_sums(), initial=0.0))
    scale = float(np.abs(emission).max(initial=0.0))
    if scale == 0.0:
        return SolveResult(np.zeros_like(emission), 0, 0.0, 0.0, contraction)
    if ff.nnz >= 2**31:
        raise WarpradError(source, f"{ff.nnz} form-factor links exceed the solver's int32 indexing")
    dev = init_warp(device)
    csr = [wp.array(a, device=dev) for a in (ff.indptr.astype(np.int32), ff.indices, ff.values)]
    rho_wp, e_wp = wp.array(rho, device=dev), wp.array(emission, device=dev)
    b_wp = wp.array(emission, device=dev)  # start from the emission: B >= E throughout
    r_wp = wp.zeros_like(b_wp)
    relative = np.inf
    for sweep in range(1, max_iterations + 1):
        wp.launch(gauss_seidel_sweep, dim=1, inputs=[*csr, rho_wp, e_wp, b_wp], device=dev)
        wp.launch(radiosity_residual, dim=emission.shape, inputs=[*csr, rho_wp, e_wp, b_wp], outputs=[r_wp], device=dev)
        relative = float(np.abs(r_wp.numpy()).max()) / scale
        if relative <= tolerance:
            b = b_wp.numpy()
            bound = relative * scale / max(1.0 - contraction, 1e-300) / max(float(np.abs(b).max()), 1e-300)
            return SolveResult(b, sweep, relative, bound, contraction)
    raise WarpradError(
        source,
        f"Gauss-Seidel did not converge: relative residual {relative:.3g} after {max_iterations} sweeps "
        f"(tolerance {tolerance:g}, contraction {contraction:.6f}); raise --max-iterations or --tolerance",
    )
