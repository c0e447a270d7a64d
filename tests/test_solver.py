"""Gauss-Seidel against a direct solve, and its stopping rules."""

import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.linalg

from warprad.errors import WarpradError
from warprad.settings import BakeSettings
from warprad.solver import solve_radiosity
from warprad.sparse import FormFactors, form_factor_product


def form_factors_of(csr) -> FormFactors:
    """A scipy CSR matrix as FormFactors (nothing escaped or blocked)."""
    n = csr.shape[0]
    zeros = np.zeros(n, np.float32)
    return FormFactors(
        csr.indptr.astype(np.int64), csr.indices.astype(np.int32), csr.data.astype(np.float32), zeros, zeros, 0, 0
    )


def solve_gauss_seidel(ff, rho, emission, **settings):
    return solve_radiosity(ff, rho, emission, BakeSettings(**settings))


def random_system(n=60, channels=3, seed=1, rho_max=0.95):
    rng = np.random.default_rng(seed)
    dense = rng.random((n, n)) * (rng.random((n, n)) < 0.2)
    np.fill_diagonal(dense, 0.0)
    dense /= np.maximum(dense.sum(axis=1, keepdims=True), 1e-12) / rng.uniform(0.5, 1.0, (n, 1))
    csr = scipy.sparse.csr_matrix(dense.astype(np.float32))
    ff = form_factors_of(csr)
    rho = rng.uniform(0.1, rho_max, (n, channels))
    emission = rng.uniform(0, 1, (n, channels)) * (rng.random((n, 1)) < 0.3)
    return ff, csr, rho, emission


def test_gauss_seidel_matches_direct_solve():
    ff, csr, rho, emission = random_system()
    result = solve_gauss_seidel(ff, rho, emission, tolerance=1e-10)
    for c in range(3):
        system = scipy.sparse.identity(ff.count) - scipy.sparse.diags(rho[:, c]) @ csr.astype(np.float64)
        direct = scipy.sparse.linalg.spsolve(system.tocsc(), emission[:, c])
        np.testing.assert_allclose(result.radiosity[:, c], direct, rtol=1e-8, atol=1e-12)
    assert result.iterations > 1
    assert result.relative_residual <= 1e-10


@pytest.mark.parametrize("channels", [1, 3])
@pytest.mark.parametrize("method, omega", [("gauss-seidel", 1.0), ("sor", 1.3), ("jacobi", 1.0)])
def test_every_method_and_channel_count_matches_direct_solve(method, omega, channels):
    ff, csr, rho, emission = random_system(channels=channels, seed=4)
    result = solve_radiosity(ff, rho, emission, BakeSettings(tolerance=1e-11, solver=method, sor_omega=omega))
    for c in range(channels):
        system = scipy.sparse.identity(ff.count) - scipy.sparse.diags(rho[:, c]) @ csr.astype(np.float64)
        direct = scipy.sparse.linalg.spsolve(system.tocsc(), emission[:, c])
        np.testing.assert_allclose(result.radiosity[:, c], direct, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("shape", [(60,), (60, 1), (60, 3)])
def test_form_factor_product_is_the_float64_matrix_product(monkeypatch, shape):
    """On one thread and on the CPU's threads (the threshold lowered so that a small F is split)."""
    from warprad import sparse

    ff, csr, _, _ = random_system(seed=7)
    x = np.random.default_rng(2).random(shape)
    expected = csr.astype(np.float64) @ x
    np.testing.assert_allclose(form_factor_product(ff, x), expected, rtol=1e-12)
    monkeypatch.setattr(sparse, "PARALLEL_ROW_LINKS", 1)
    product = form_factor_product(ff, x)
    assert product.shape == shape
    np.testing.assert_allclose(product, expected, rtol=1e-12)
    with pytest.raises(ValueError, match="1 or 3 columns"):
        form_factor_product(ff, np.ones((60, 2)))


def test_two_channels_are_refused():
    ff, _, rho, emission = random_system(channels=2)
    with pytest.raises(WarpradError, match="1 \\(grey\\) or 3 \\(RGB\\) channels"):
        solve_gauss_seidel(ff, rho, emission)


def test_error_bound_bounds_the_true_error():
    ff, csr, rho, emission = random_system(seed=2)
    loose = solve_gauss_seidel(ff, rho, emission, tolerance=1e-3)
    exact = solve_gauss_seidel(ff, rho, emission, tolerance=1e-12).radiosity
    true_error = np.abs(loose.radiosity - exact).max() / np.abs(exact).max()
    assert true_error <= loose.relative_error_bound * 1.0001


def test_non_convergence_is_an_error():
    ff, _, rho, emission = random_system()
    with pytest.raises(WarpradError, match="did not converge"):
        solve_gauss_seidel(ff, rho, emission, tolerance=1e-12, max_iterations=2)


def test_no_emission_gives_black_without_iterating():
    ff, _, rho, emission = random_system()
    result = solve_gauss_seidel(ff, rho, np.zeros_like(emission))
    assert result.iterations == 0 and not result.radiosity.any()


def test_progressive_refinement_solves_the_shooting_system():
    """With exactly reciprocal F (A_i F_ij = A_j F_ji), shooting and gathering agree."""
    from warprad.solver import solve_progressive

    rng = np.random.default_rng(5)
    n = 40
    area = rng.uniform(0.5, 2.0, n)
    sym = rng.random((n, n)) * (rng.random((n, n)) < 0.3)
    sym = sym + sym.T
    np.fill_diagonal(sym, 0)
    sym /= sym.sum(axis=1).max() / area.min()  # A_i F_ij = sym_ij keeps every row sum below 1
    dense = sym / area[:, None]
    csr = scipy.sparse.csr_matrix(dense.astype(np.float32))
    ff = form_factors_of(csr)
    rho = np.full((n, 1), 0.8)
    emission = (rng.random((n, 1)) < 0.2).astype(float)
    shot = solve_progressive(ff, rho, emission, area, tolerance=1e-10)
    gathered = solve_gauss_seidel(ff, rho, emission, tolerance=1e-12)
    np.testing.assert_allclose(shot.radiosity, gathered.radiosity, rtol=1e-5, atol=1e-9)


def test_gauss_seidel_sweeps_use_the_rows_already_updated():
    """Each Gauss-Seidel row reads the rows above it from this sweep: for a nonnegative iteration matrix that
    converges faster than Jacobi (Stein-Rosenberg), here in well under two thirds of its sweeps."""
    ff, _, rho, emission = random_system(seed=3)
    gs = solve_radiosity(ff, rho, emission, BakeSettings(tolerance=1e-10, coarse_correction=False))
    jacobi = solve_radiosity(ff, rho, emission, BakeSettings(tolerance=1e-10, coarse_correction=False, solver="jacobi"))
    print(f"sweeps: gauss-seidel {gs.iterations}, jacobi {jacobi.iterations}")
    assert gs.method == "gauss-seidel" and gs.iterations < 0.67 * jacobi.iterations
