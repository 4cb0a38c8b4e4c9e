"""Tests for jilmpc.identification (ILI (5.15)-(5.21), RLS, OKID + ERA) against explicit
loops, least-squares closed forms and scipy's DARE."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

from jilmpc.identification import ili, okid
from jilmpc.lifted import block_toeplitz, input_toeplitz
from jilmpc.systems import markov

from helpers import markov_np, random_stable, simulate_np


def test_lifted_and_toeplitz_against_loops():
    rng = np.random.default_rng(0)
    A, B, C = random_stable(rng, 3, 2, 2)
    N = 7
    G = np.asarray(block_toeplitz(markov(A, B, C, N), N))
    u = rng.normal(size=(N, 2))
    y = simulate_np(A, B, C, u)
    np.testing.assert_allclose(G @ u.ravel(), y[1:].ravel(), atol=1e-12)   # (5.2)-(5.5)
    U = np.asarray(input_toeplitz(jnp.asarray(u), N))
    g_row = markov_np(A, B, C, N).transpose(1, 0, 2).reshape(2, 2 * N)
    np.testing.assert_allclose(g_row @ U, y[1:].T, atol=1e-12)             # (5.11)


def test_ili_recovers_markov_noiseless_siso_one_batch():
    rng = np.random.default_rng(1)
    A, B, C = random_stable(rng, 4, 1, 1)
    N = 25
    st = ili.ili_init(1, 1, N)
    for k in range(3):                                   # exact after one batch, stays exact (5.21)
        u = rng.normal(size=(N, 1))
        st = ili.ili_update(st, jnp.asarray(u), jnp.asarray(simulate_np(A, B, C, u)[1:]))
        err = np.max(np.abs(np.asarray(ili.ili_markov(st, 1)) - markov_np(A, B, C, N)))
        assert err < 1e-8, (k, err)


def test_ili_recovers_markov_noiseless_mimo():
    # m = 2 inputs: one batch gives q N equations, so identify p = 20 < N / m Markov
    # parameters (U_k of (5.14) with its first p block rows, full row rank); with
    # ρ(A) = 0.3 the neglected tail is ≤ 0.3^20 ≈ 3e-11 relative.
    rng = np.random.default_rng(1)
    A, B, C = random_stable(rng, 4, 2, 3, rho=0.3)
    N, p = 60, 20
    st = ili.ili_init(3, 2, p)
    for k in range(2):
        u = rng.normal(size=(N, 2))
        st = ili.ili_update(st, jnp.asarray(u), jnp.asarray(simulate_np(A, B, C, u)[1:]))
        err = np.max(np.abs(np.asarray(ili.ili_markov(st, 2)) - markov_np(A, B, C, p)))
        assert err < 1e-8, (k, err)


def test_ili_pinv_handles_zero_first_input():
    # u(0) = 0: U_k is singular, U_k^† still gives a model consistent with the data
    # and a second (rich) batch completes it (Theorem 5.2 with ‖I − U U^†‖ ≤ 1).
    rng = np.random.default_rng(2)
    A, B, C = random_stable(rng, 2, 1, 1)
    N = 15
    u = rng.normal(size=(N, 1))
    u[0] = 0.0
    st = ili.ili_update(ili.ili_init(1, 1, N), jnp.asarray(u), jnp.asarray(simulate_np(A, B, C, u)[1:]))
    assert np.all(np.isfinite(np.asarray(st.g)))
    U = np.asarray(input_toeplitz(jnp.asarray(u), N))
    np.testing.assert_allclose(np.asarray(st.g) @ U, simulate_np(A, B, C, u)[1:].T, atol=1e-9)
    u2 = rng.normal(size=(N, 1))
    st = ili.ili_update(st, jnp.asarray(u2), jnp.asarray(simulate_np(A, B, C, u2)[1:]))
    assert np.max(np.abs(np.asarray(st.g)[0] - markov_np(A, B, C, N)[:, 0, 0])) < 1e-8


def test_okid_and_era_noiseless_mimo():
    rng = np.random.default_rng(3)
    n, m, q = 3, 2, 2
    A, B, C = random_stable(rng, n, m, q, rho=0.7)
    N, p, L = 150, 6, 20
    u = rng.normal(size=(N, m))
    y = simulate_np(A, B, C, u)
    st = okid.okid_update(okid.okid_init(q, m, p), jnp.asarray(u), jnp.asarray(y))
    g, h = okid.observer_to_system(st.gbar, m, L)                         # (5.51)-(5.52)
    ref = markov_np(A, B, C, L)
    assert np.max(np.abs(np.asarray(g) - ref)) < 1e-8
    Ae, Be, Ce = okid.era(g, n)
    assert np.max(np.abs(np.asarray(markov(Ae, Be, Ce, L)) - ref)) < 1e-8


def test_okid_kalman_gain_matches_dare():
    """Noisy data: OKID's gain vs the DARE gain of the true covariances.

    Compared basis-free through C A^l K_p (l = 0..3) and C K. One record of
    N = 20 000 samples, p = 15 (the true predictor A − K_p C has |λ| ≤ 0.43, so
    0.43^15 ≈ 3e-6 truncation). Over seeds 0-3 the relative error was 0.3-2.8 %
    (least-squares spread ~ 1/√N times the noise-to-signal ratio); tolerance 8 %.
    """
    A = np.array([[0.8, 0.3], [0.0, 0.5]])
    B = np.array([[1.0], [0.5]])
    C = np.array([[1.0, 0.0]])
    Qw, Rv = np.diag([0.2, 0.2]), 0.1
    P = sl.solve_discrete_are(A.T, C.T, Qw, np.array([[Rv]]))
    Kf = P @ C.T / (C @ P @ C.T + Rv)
    Kp = A @ Kf
    ref = np.array([(C @ np.linalg.matrix_power(A, i) @ Kp).item() for i in range(4)])
    N = 20000
    rng = np.random.default_rng(0)
    u = rng.normal(size=(N, 1))
    w = rng.normal(size=(N, 2)) @ np.linalg.cholesky(Qw).T
    v = rng.normal(size=(N + 1, 1)) * np.sqrt(Rv)
    y = simulate_np(A, B, C, u, np.eye(2), w, v)
    st = okid.okid_update(okid.okid_init(1, 1, 15), jnp.asarray(u), jnp.asarray(y))
    g, h = okid.observer_to_system(st.gbar, 1, 20)
    Ae, Be, Ce = okid.era(g, 2)
    Ke, Kpe = okid.okid_kalman_gain(Ae, Ce, h)
    Ae, Ce, Ke, Kpe = map(np.asarray, (Ae, Ce, Ke, Kpe))
    est = np.array([(Ce @ np.linalg.matrix_power(Ae, i) @ Kpe).item() for i in range(4)])
    assert np.max(np.abs(est - ref)) / np.max(np.abs(ref)) < 0.08
    assert abs((Ce @ Ke).item() - (C @ Kf).item()) / (C @ Kf).item() < 0.08


def test_rls_identification_is_least_squares_over_all_batches():
    rng = np.random.default_rng(7)
    A, B, C = random_stable(rng, 3, 1, 2)
    N, p, K = 30, 8, 6
    gt = markov_np(A, B, C, p).transpose(1, 0, 2).reshape(2, p)
    Us, Ys = [], []
    st0 = ili.rls_init(2, p)
    st, stl = st0, ili.rls_init(2, p, prior=5.0)
    for k in range(K):
        u = rng.normal(size=(N, 1))
        y = simulate_np(A, B, C, u, v=0.3 * rng.normal(size=(N + 1, 2)))[1:]
        U = input_toeplitz(jnp.asarray(u), p)
        st, stl = ili.rls_update(st, U, jnp.asarray(y.T)), ili.rls_update(stl, U, jnp.asarray(y.T))
        Us.append(np.asarray(U))
        Ys.append(y.T)
        if k == 0:   # S_0 = 0: the first batch is (5.21)
            st1 = ili.ili_update(ili.ili_init(2, 1, p), jnp.asarray(u), jnp.asarray(y))
            np.testing.assert_allclose(np.asarray(st.g), np.asarray(st1.g), atol=1e-10)
    Ua, Ya = np.hstack(Us), np.hstack(Ys)
    g_ls = np.linalg.lstsq(Ua.T, Ya.T, rcond=None)[0].T                       # stacked least squares
    np.testing.assert_allclose(np.asarray(st.g), g_ls, atol=1e-10)
    g_ridge = np.linalg.solve(Ua @ Ua.T + 5.0 * np.eye(p), Ua @ Ya.T).T       # ridge closed form
    np.testing.assert_allclose(np.asarray(stl.g), g_ridge, atol=1e-10)
    # noise averages down: (5.21) keeps the last batch's error, the accumulated fit ~1/sqrt(K)
    e_pinv = np.linalg.norm(np.linalg.lstsq(Us[-1].T, Ys[-1].T, rcond=None)[0].T - gt)
    assert np.linalg.norm(np.asarray(st.g) - gt) < 0.6 * e_pinv
    with pytest.raises(ValueError, match="prior"):
        ili.rls_init(2, p, prior=-1.0)
    with pytest.raises(ValueError, match="g0"):
        ili.rls_init(2, p, g0=np.zeros((2, p + 1)))
