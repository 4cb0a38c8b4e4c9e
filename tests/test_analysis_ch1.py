"""Chapter 1 analysis (jilmpc.analysis, Ch. 1 section) against NumPy and simulation."""

import jax
import numpy as np
import pytest

from jilmpc import analysis
from jilmpc.controllers import ILCController, general_law
from jilmpc.plants import Disturbance, LinearPlant
from jilmpc.simulate import simulate
from jilmpc.systems import StateSpace

from helpers import lifted_np

PLANT = StateSpace([[-0.8, -0.2], [1.0, 0.0]], [0.5, 1.0], [1.0, 0.5])  # (1.19)
MODEL1 = StateSpace([[-0.7, -0.1], [0.9, 0.0]], [0.4, 0.9], [0.9, 0.4])  # (1.20)


def test_induced_norms_match_numpy():
    rng = np.random.default_rng(0)
    M = rng.normal(size=(7, 7))
    out = analysis.induced_norms(M)
    np.testing.assert_allclose(out["1"], np.abs(M).sum(0).max(), rtol=1e-14)
    np.testing.assert_allclose(out["inf"], np.abs(M).sum(1).max(), rtol=1e-14)
    np.testing.assert_allclose(out["2"], np.linalg.svd(M, compute_uv=False)[0], rtol=1e-13)
    np.testing.assert_allclose(out["rho"], np.abs(np.linalg.eigvals(M)).max(), rtol=1e-12)
    assert analysis.induced_norm(M, "inf") == out["inf"]
    with pytest.raises(ValueError, match="ord"):
        analysis.induced_norm(M, 3)


def test_spectral_radius_triangular_uses_diagonal():
    # lower-triangular Toeplitz with a repeated diagonal: eigvals would be off by ~eps^(1/N)
    N = 60
    G = lifted_np(PLANT, N)[0]
    Gm = lifted_np(MODEL1, N)[0]
    M = np.eye(N) - np.linalg.solve(Gm, G)
    exact = abs(1 - 1.0 / 0.72)  # 1 − CB_p / CB_m, CB_p = 1.0, CB_m = 0.9·0.4 + 0.4·0.9 = 0.72
    np.testing.assert_allclose(analysis.spectral_radius(M), exact, rtol=1e-10)
    # block version (2 × 2 blocks): eigenvalues of the diagonal blocks
    B = np.kron(np.tril(np.ones((4, 4))), np.array([[0.5, 0.1], [0.0, -0.3]]))
    np.testing.assert_allclose(analysis.spectral_radius(B, block=2), 0.5, rtol=1e-14)
    with pytest.raises(ValueError, match="block lower triangular"):
        analysis.spectral_radius(B.T, block=2)


def test_error_map_and_converged_error_vs_simulation():
    rng = np.random.default_rng(1)
    N = 10
    G = lifted_np(PLANT, N)[0]
    Gm = lifted_np(MODEL1, N)[0]
    r = np.sin(0.3 * np.arange(1, N + 1))
    d = 0.05 * rng.normal(size=N)
    T_e = 0.8 * np.linalg.pinv(Gm)
    # T_u = I: e_{k+1} = (I − T_s T_e) e_k
    Me = np.asarray(analysis.ilc_error_map(G, T_e))
    plant = LinearPlant(PLANT, N, disturbances=(Disturbance(np.r_[0.0, d]),))  # y = G u + d
    rec = simulate(plant, ILCController(general_law(np.eye(N), T_e), r, u1=0.0), 5, jax.random.key(0))
    E = np.asarray(rec.e)[..., 0]
    np.testing.assert_allclose(E[1:], E[:-1] @ Me.T, atol=1e-12)
    np.testing.assert_allclose(analysis.ilc_input_map(G, T_e), np.eye(N) - T_e @ G, atol=0)
    # T_u ≠ I (Q-filter): affine error recursion, differences follow M_e; limit (1.17)
    T_u = 0.95 * np.eye(N)
    Me = np.asarray(analysis.ilc_error_map(G, T_e, T_u=T_u))
    rec = simulate(plant, ILCController(general_law(T_u, T_e), r, u1=0.0), 300, jax.random.key(0))
    E = np.asarray(rec.e)[..., 0]
    dE = np.diff(E[:6], axis=0)
    np.testing.assert_allclose(dE[1:], dE[:-1] @ Me.T, atol=1e-11)
    e_star = np.asarray(analysis.ilc_converged_error(G, T_e, r, T_u=T_u, d=d))
    ref = (np.eye(N) - G @ np.linalg.solve(np.eye(N) - T_u + T_e @ G, T_e)) @ (r - d)  # (1.17)
    np.testing.assert_allclose(e_star, ref, atol=1e-13)
    assert analysis.spectral_radius(analysis.ilc_input_map(G, T_e, T_u)) < 1
    np.testing.assert_allclose(E[-1], e_star, atol=1e-10)
    assert np.linalg.norm(e_star) > 1e-3  # T_u ≠ I: nonzero converged error
    # T_u = I and invertible T_e T_s: zero converged error
    np.testing.assert_allclose(analysis.ilc_converged_error(G, T_e, r), 0.0, atol=1e-12)


def test_shapes_validated():
    with pytest.raises(ValueError, match="T_s must be"):
        analysis.ilc_input_map(np.eye(3), np.eye(2))
    with pytest.raises(ValueError, match="T_u must be"):
        analysis.ilc_input_map(np.eye(3), np.eye(3), np.eye(2))
    with pytest.raises(ValueError, match="square"):
        analysis.spectral_radius(np.ones((2, 3)))


def test_analysis_package_reexports():
    for name in analysis.__all__:
        assert getattr(analysis, name).__module__.startswith("jilmpc.analysis.")
    assert not hasattr(analysis, "ptp_points")  # one parser: jilmpc.lifted.parse_points
