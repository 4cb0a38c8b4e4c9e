"""Chapter 1 ILC laws run by jl.ILCController under jl.simulate on a jl.LinearPlant,
against explicit lifted NumPy loops (e_k = r − G u_k − d) and closed forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jilmpc import analysis
from jilmpc.controllers import (
    ILCController,
    amann_law,
    arimoto_law,
    general_law,
    higher_order_law,
    lee_law,
    pid_law,
    pid_matrix,
    tao_law,
    tao_matrices,
    togai_yamano_law,
)
from jilmpc.plants import Disturbance, LinearPlant
from jilmpc.simulate import simulate
from jilmpc.systems import StateSpace

from helpers import lifted_np

PLANT = StateSpace([[-0.8, -0.2], [1.0, 0.0]], [0.5, 1.0], [1.0, 0.5])  # (1.19)
N = 12


def _G(sys=PLANT, n=N):
    return lifted_np(sys, n)[0]


def _ref(n=N, n_y=1):
    t = np.arange(1, n + 1)
    return np.concatenate([np.sin(0.4 * t + i)[:, None] for i in range(n_y)], axis=1).reshape(-1)


def _run(law, r, K, *, sys=PLANT, u1=0.0, d=None, key=0):
    """``law`` under jl.simulate on a LinearPlant of ``sys``: r and d lifted (N n_y,), d an
    output disturbance on y(1..N) (SISO); u1 = 0 by default (batch 1 = the zero input)."""
    n_y = sys.n_y
    n = r.shape[0] // n_y
    dist = () if d is None else (Disturbance(np.r_[0.0, d]),)
    plant = LinearPlant(sys, n, disturbances=dist)
    ctrl = ILCController(law, reference=jnp.reshape(r, (n, n_y)), n_u=sys.n_u, u1=u1)
    return simulate(plant, ctrl, K, jax.random.key(key))


def _lifted(rec):
    """(u (K, N n_u), e (K, N n_y)) of a Record, lifted per batch."""
    K = rec.u.shape[0]
    return np.asarray(rec.u).reshape(K, -1), np.asarray(rec.e).reshape(K, -1)


def _loop(G, r, T_u, T_e, K, u1=None, d=None):
    u = np.zeros(G.shape[1]) if u1 is None else u1
    d = np.zeros(G.shape[0]) if d is None else d
    norms = []
    for _ in range(K):
        e = r - G @ u - d
        norms.append(np.linalg.norm(e))
        u = T_u @ u + T_e @ e
    return np.array(norms)


def test_general_law_matches_explicit_loop():
    rng = np.random.default_rng(0)
    G = _G()
    r = _ref()
    T_u = np.eye(N) - 0.05 * rng.random((N, N))
    T_e = 0.5 * np.linalg.pinv(G)
    u1 = rng.normal(size=N)
    d = 0.1 * rng.normal(size=N)
    rec = _run(general_law(T_u, T_e), r, 15, u1=u1, d=d)
    U, E = _lifted(rec)
    assert U.shape == (15, N) and E.shape == (15, N)
    np.testing.assert_allclose(rec.error_norm, _loop(G, r, T_u, T_e, 15, u1, d), rtol=1e-12)
    np.testing.assert_array_equal(U[0], u1)
    np.testing.assert_allclose(E, r[None, :] - np.asarray(rec.y)[:, 1:, 0], atol=1e-14)
    # the applied inputs are the loop's u_k
    u = u1
    for k in range(15):
        np.testing.assert_allclose(U[k], u, rtol=1e-11, atol=1e-12)
        u = T_u @ u + T_e @ (r - G @ u - d)


def test_default_first_batch_learns_from_zero_input_batch():
    """u1=None: simulate's batch 0 (u ≡ 0) is the law's first batch, so batch k of the
    record is batch k + 1 of a loop that starts from u = 0 (the ILMPC's convention)."""
    G = _G()
    r = _ref()
    T_e = 0.5 * np.linalg.pinv(G)
    rec = _run(general_law(np.eye(N), T_e), r, 6, u1=None)
    np.testing.assert_allclose(rec.error_norm, _loop(G, r, np.eye(N), T_e, 7)[1:], rtol=1e-12)
    np.testing.assert_allclose(_lifted(rec)[0][0], T_e @ r, rtol=1e-12)
    assert int(np.max(np.asarray(rec.status))) == 0 and int(np.max(np.asarray(rec.iterations))) == 0
    np.testing.assert_allclose(rec.reference[:, :, 0], np.tile(r, (6, 1)), atol=0)


def test_lee_law_one_step_with_exact_model_and_R0():
    G = _G()
    r = _ref()
    rec = _run(lee_law(G, Q=1.0, R=0.0), r, 3)
    assert rec.error_norm[0] > 1.0
    assert rec.error_norm[1] < 1e-10  # exact inverse: zero error after one update
    # R > 0: monotone decrease (‖I − G(GᵀG+R)⁻¹Gᵀ‖₂ < 1)
    rec = _run(lee_law(G, Q=1.0, R=0.1), r, 20)
    assert np.all(np.diff(np.asarray(rec.error_norm)) < 0)
    T_e = np.linalg.solve(G.T @ G + 0.1 * np.eye(N), G.T)
    np.testing.assert_allclose(rec.error_norm, _loop(G, r, np.eye(N), T_e, 20), rtol=1e-10, atol=1e-12)


def test_amann_law_matches_closed_form():
    G = _G()
    r = _ref()
    Q, R = 2.0, np.linspace(4.0, 6.0, N)  # scalar Q, diagonal R as a vector
    rec = _run(amann_law(G, Q=Q, R=R), r, 10)
    T_e = np.diag(1.0 / R) @ G.T * Q
    np.testing.assert_allclose(rec.error_norm, _loop(G, r, np.eye(N), T_e, 10), rtol=1e-12)
    with pytest.raises(ValueError, match="positive definite"):
        amann_law(G, R=0.0)


def test_pid_law_equals_its_lifted_matrix_mimo():
    rng = np.random.default_rng(1)
    n_u, n_y, n = 2, 3, 6
    Phi, Gam, Psi = (rng.normal(size=(n_u, n_y)) for _ in range(3))
    law = pid_law(Phi, Gam, Psi, dt=0.5)
    T_e = np.asarray(pid_matrix(n, Phi, Gam, Psi, dt=0.5))
    assert T_e.shape == (n * n_u, n * n_y)
    u1 = rng.normal(size=n * n_u)
    e = rng.normal(size=n * n_y)
    u2, state = law.update(e, law.init(u1))
    np.testing.assert_allclose(u2, u1 + T_e @ e, atol=1e-13)
    assert int(state.k) == 1
    # explicit per-time formula
    E = e.reshape(n, n_y)
    Ep = np.vstack([np.zeros((1, n_y)), E[:-1]])
    ref = u1.reshape(n, n_u) + E @ Phi.T + (E - Ep) / 0.5 @ Gam.T + 0.5 * np.cumsum(E, 0) @ Psi.T
    np.testing.assert_allclose(u2.reshape(n, n_u), ref, atol=1e-13)


def test_arimoto_convergence_rate_is_one_minus_CB_gamma():
    G = _G()
    r = _ref()
    CB = 0.5 + 0.5  # C B of (1.19) = 1·0.5 + 0.5·1
    for gamma in (0.5, 1.5):
        T_e = np.asarray(pid_matrix(N, Gamma=gamma))
        M = analysis.ilc_input_map(G, T_e)
        np.testing.assert_allclose(analysis.spectral_radius(M), abs(1 - CB * gamma), atol=1e-14)
        rec = _run(arimoto_law(gamma), r, 200)
        assert rec.error_norm[-1] < 1e-6 * rec.error_norm[0]  # ρ < 1: converges
    rec = _run(arimoto_law(2.5), r, 60)  # ρ = 1.5 > 1
    assert rec.error_norm[-1] > 1e3 * rec.error_norm[0]


def test_togai_yamano_three_gains_C_identity():
    rng = np.random.default_rng(2)
    A = np.array([[0.6, 0.2], [-0.1, 0.5]])
    B = np.array([[1.0, 0.2], [0.1, 0.8]])
    sys = StateSpace(A, B, np.eye(2))
    n = 8
    G = lifted_np(sys, n)[0]
    r = rng.normal(size=2 * n)
    for method, kw in (("steepest", {"K": 0.8}), ("newton", {}), ("gauss_newton", {})):
        rec = _run(togai_yamano_law(B, method=method, **kw), r, 120, sys=sys)
        assert rec.error_norm[-1] < 1e-8 * rec.error_norm[0], method
    # steepest descent against the explicit lifted loop: T_e = I ⊗ K Bᵀ
    rec = _run(togai_yamano_law(B, method="steepest", K=0.8), r, 30, sys=sys)
    T_e = np.kron(np.eye(n), 0.8 * B.T)
    np.testing.assert_allclose(rec.error_norm, _loop(G, r, np.eye(2 * n), T_e, 30), rtol=1e-10)
    # gauss-newton = lifted pseudo-inverse of the one-step map: T_e = I ⊗ B⁻¹
    law = togai_yamano_law(B, method="gauss_newton")
    e = rng.normal(size=2 * n)
    u, _ = law.update(e, law.init(np.zeros(2 * n)))
    np.testing.assert_allclose(u, np.kron(np.eye(n), np.linalg.inv(B)) @ e, atol=1e-13)
    # newton step: exact minimiser of ‖e − α B Bᵀ e‖ per time
    law = togai_yamano_law(B, method="newton")
    u, _ = law.update(e, law.init(np.zeros(2 * n)))
    for t in range(n):
        et = e[2 * t : 2 * t + 2]
        g = B.T @ et
        alpha = g @ g / np.sum((B @ g) ** 2)
        np.testing.assert_allclose(u[2 * t : 2 * t + 2], alpha * g, atol=1e-13)
        # it is the line-search minimiser: derivative zero
        assert abs((et - alpha * B @ g) @ (B @ g)) < 1e-12
    with pytest.raises(ValueError, match="method"):
        togai_yamano_law(B, method="bogus")


def test_tao_law_and_converged_error_117():
    G = _G()
    r = _ref()
    CB = np.array([[1.0]])
    law = tao_law(CB, Q=1.0, R=0.05)
    T_u, T_e = (np.asarray(X) for X in tao_matrices(N, CB, Q=1.0, R=0.05))
    np.testing.assert_allclose(T_u, np.eye(N) / 1.05, atol=1e-15)
    rec = _run(law, r, 400)
    np.testing.assert_allclose(rec.error_norm, _loop(G, r, T_u, T_e, 400), rtol=1e-10, atol=1e-12)
    e_star = np.asarray(analysis.ilc_converged_error(G, T_e, r, T_u=T_u))
    # R > 0 on u: error converges, but not to zero, and to (1.17)
    assert np.linalg.norm(e_star) > 1e-3
    np.testing.assert_allclose(_lifted(rec)[1][-1], e_star, atol=1e-9)


def test_higher_order_law():
    G = _G()
    r = _ref()
    T_e = np.linalg.pinv(G)
    # n = 0 reduces to the general law
    rec0 = _run(higher_order_law(np.eye(N)[None], 0.6 * T_e[None]), r, 8)
    np.testing.assert_allclose(rec0.error_norm, _loop(G, r, np.eye(N), 0.6 * T_e, 8), rtol=1e-12)
    # n = 1 against an explicit loop
    L = np.stack([0.7 * np.eye(N), 0.3 * np.eye(N)])
    Gm = np.stack([0.5 * T_e, 0.2 * T_e])
    rec = _run(higher_order_law(L, Gm), r, 30)
    u_hist = [np.zeros(N), np.zeros(N)]
    e_hist = [np.zeros(N), np.zeros(N)]
    norms = []
    for _ in range(30):
        e = r - G @ u_hist[0]
        norms.append(np.linalg.norm(e))
        e_hist = [e, e_hist[0]]
        u = L[0] @ u_hist[0] + L[1] @ u_hist[1] + Gm[0] @ e_hist[0] + Gm[1] @ e_hist[1]
        u_hist = [u, u_hist[0]]
    np.testing.assert_allclose(rec.error_norm, norms, rtol=1e-10, atol=1e-12)
    rho = analysis.spectral_radius(analysis.hoilc_companion(G, L, Gm))
    assert rho < 1 and rec.error_norm[-1] < 1e-3 * rec.error_norm[0]


def test_vmap_over_references_and_gains_and_jit():
    G = jnp.asarray(_G())
    rs = jnp.stack([jnp.asarray(_ref()), 2 * jnp.asarray(_ref())])
    law = lee_law(G, R=0.1)
    rec = jax.vmap(lambda r: _run(law, r, 5))(rs)
    np.testing.assert_allclose(rec.error_norm[1], 2 * rec.error_norm[0], rtol=1e-12)  # linear in r
    gammas = jnp.array([0.3, 0.6, 0.9])
    norms = jax.jit(jax.vmap(lambda g: _run(arimoto_law(g), rs[0], 6).error_norm))(gammas)
    for i, g in enumerate(np.asarray(gammas)):
        np.testing.assert_allclose(norms[i], _run(arimoto_law(float(g)), rs[0], 6).error_norm,
                                   rtol=1e-12)
    # gradient w.r.t. a gain flows through the batch loop (vs central difference)
    f = lambda g: _run(arimoto_law(g), rs[0], 4).error_norm[-1]  # noqa: E731
    h = 1e-6
    fd = (f(0.5 + h) - f(0.5 - h)) / (2 * h)
    np.testing.assert_allclose(jax.grad(f)(0.5), fd, rtol=1e-6)


def test_law_validation():
    with pytest.raises(ValueError, match="T_u must be"):
        general_law(np.eye(3), np.ones((2, 3)))
    with pytest.raises(ValueError, match="at least one"):
        pid_law()
    with pytest.raises(ValueError, match="must have shape"):
        pid_law(Phi=np.ones((1, 2)), Gamma=np.ones((2, 2)))
    with pytest.raises(ValueError, match="positive definite"):
        lee_law(np.zeros((3, 3)), R=0.0)
    with pytest.raises(ValueError, match="reference"):
        ILCController(lee_law(_G(), R=0.1), reference=np.ones(N + 1))
    with pytest.raises(ValueError, match="u1 must be"):
        ILCController(lee_law(_G(), R=0.1), reference=np.ones(N), u1=np.ones(N + 1))
    with pytest.raises(ValueError, match="n_u"):
        ILCController(lee_law(_G(), R=0.1), reference=np.ones(N), n_u=2)
    with pytest.raises(TypeError, match="ILCLaw"):
        ILCController(_G(), reference=np.ones(N))
    with pytest.raises(ValueError, match="n_u"):  # the plant has 1 input, the controller 2
        simulate(LinearPlant(PLANT, N), ILCController(general_law(np.eye(2 * N), np.ones((2 * N, N))),
                                                       reference=np.ones(N), n_u=2), 2, jax.random.key(0))


def test_simulate_compiles_once_over_reference_and_gain():
    G = jnp.asarray(_G())
    traces = []

    @jax.jit
    def run(r, R):
        traces.append(1)
        return _run(lee_law(G, R=R), r, 4).error_norm

    run(jnp.asarray(_ref()), 0.1)
    out = run(2 * jnp.asarray(_ref()), 0.2)
    assert len(traces) == 1 and out.shape == (4,)
