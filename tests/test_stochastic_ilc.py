"""Tests for the Chapter 5 controllers (jilmpc.controllers.stochastic_ilc), the batch-domain
Kalman filter, the stochastic plant (5.32) and jl.after, against explicit loops and closed forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import toeplitz

import jilmpc as jl
from jilmpc import analysis
from jilmpc.controllers import stochastic_ilc as silc
from jilmpc.estimation import batch_kalman as bk
from jilmpc.lifted import block_toeplitz
from jilmpc.systems import markov
from jilmpc_experiments.ch5_example1 import reference_ch5

from helpers import markov_np, random_stable, simulate_np


def test_theorem_5_1_and_qilc():
    rng = np.random.default_rng(4)
    A, B, C = random_stable(rng, 2, 1, 1)
    N = 20
    G = block_toeplitz(markov(A, B, C, N), N)
    H = silc.learning_gain(G)
    assert float(silc.convergence_residual(G, H)) < 1e-8                 # G_p H = I
    # deterministic law: the next batch tracks the new reference exactly (5.10)
    u = jnp.asarray(rng.normal(size=N))
    y = G @ u
    r_next = jnp.asarray(rng.normal(size=N))
    u2 = silc.ilc_update(u, G, r_next - y)
    np.testing.assert_allclose(np.asarray(G @ u2), np.asarray(r_next), atol=1e-8)
    np.testing.assert_allclose(np.asarray(u2), np.asarray(u + H @ (r_next - y)), atol=1e-8)
    # Q-ILC (5.28): nonzero residual, growing with R (5.29)-(5.31)
    res = [float(silc.convergence_residual(G, silc.learning_gain(G, R=r * jnp.eye(N))))
           for r in (1e-3, 1e-2, 1e-1)]
    assert 0 < res[0] < res[1] < res[2] < 1
    u3 = silc.ilc_update(u, G, r_next - y, R=1e-2)
    np.testing.assert_allclose(
        np.asarray(u3), np.asarray(u + silc.learning_gain(G, R=1e-2 * jnp.eye(N)) @ (r_next - y)), atol=1e-9)


def test_batch_kalman_filter_equations():
    rng = np.random.default_rng(5)
    n = 6
    G = np.tril(rng.normal(size=(n, n)))
    P0 = np.eye(n) * 0.7
    E0, u, r2, Et = (rng.normal(size=n) for _ in range(4))
    Q, R = 0.01, 1.5
    pred = bk.bkf_predict(bk.BatchKFState(jnp.asarray(E0), jnp.asarray(P0)), jnp.asarray(G),
                            jnp.asarray(u), jnp.asarray(r2), Q)
    Pm = P0 + Q * G @ G.T                                                 # (5.40)
    np.testing.assert_allclose(np.asarray(pred.E), -E0 + r2 - G @ u, atol=1e-12)
    np.testing.assert_allclose(np.asarray(pred.P), Pm, atol=1e-12)
    post = bk.bkf_correct(pred, jnp.asarray(Et), R)
    K = Pm @ np.linalg.inv(Pm + R * np.eye(n))                            # (5.41)
    Em = -E0 + r2 - G @ u
    np.testing.assert_allclose(np.asarray(post.E), Em + K @ (Et - Em), atol=1e-10)
    np.testing.assert_allclose(np.asarray(post.P), (np.eye(n) - K) @ Pm, atol=1e-10)


def test_filtered_output_lifted_and_loop():
    rng = np.random.default_rng(6)
    A, B, C = random_stable(rng, 3, 2, 2)
    K = 0.1 * rng.normal(size=(3, 2))
    N = 12
    u = rng.normal(size=(N, 2))
    y = rng.normal(size=(N + 1, 2))
    yh = np.asarray(silc.filtered_output(A, B, C, K, jnp.asarray(u), jnp.asarray(y)))
    x = np.zeros(3)
    ref = []
    for t in range(1, N + 1):                                             # (5.53)
        xm = A @ x + B @ u[t - 1]
        x = xm + K @ (y[t] - C @ xm)
        ref.append(C @ x)
    np.testing.assert_allclose(yh, np.array(ref), atol=1e-12)
    Gb, Kb = silc.filter_matrices(A, B, C, K, N)                          # (5.55)-(5.56)
    np.testing.assert_allclose(np.asarray(Gb @ u.ravel() + Kb @ y[1:].ravel()), yh.ravel(), atol=1e-12)


def test_noise_floor_against_explicit_sum():
    A = np.array([[0.5145, -0.0460], [0.7359, 0.9745]])
    C = np.array([[0.0, 0.0938]])
    Gam = np.array([[1.0], [1.0]])
    h = markov_np(A, Gam, C, 500)[:, 0, 0]                               # C A^i Γ
    tot = sum(0.01 * np.sum(h[:t] ** 2) + 1.5 for t in range(1, 501))  # (5.60) as printed
    nf = float(analysis.noise_floor(A, C, Gam, 0.01, 1.5, 500))
    assert abs(nf - np.sqrt(tot)) < 1e-9
    assert abs(nf - 27.49) / 27.49 < 0.005                                # thesis: 27.49
    # Monte-Carlo: E‖y‖² of pure noise through the plant (5.32)
    plant = jl.stochastic_plant(A, np.zeros((2, 1)), C, Gam, 0.01, 1.5, 500)
    keys = jax.random.split(jax.random.key(0), 400)
    ym = jax.vmap(lambda k: jl.open_loop(plant, jnp.zeros((500, 1)), k, 1)[0][1:].ravel())(keys)
    mc = np.sqrt(np.mean(np.sum(np.asarray(ym) ** 2, axis=1)))
    assert abs(mc - nf) / nf < 0.01                                       # 400 draws: ~0.2 % std


A5 = np.array([[0.5145, -0.0460], [0.7359, 0.9745]])
B5 = np.array([[0.7359], [0.4082]])
C5 = np.array([[0.0, 0.0938]])


def _example(N, K):
    plant = jl.stochastic_plant(A5, B5, C5, [[1.0], [1.0]], 0.01, 1.5, N)
    refs = jax.vmap(lambda k: reference_ch5(k, N))(jax.random.split(jax.random.key(1), K + 1))
    return plant, refs


def _norms(rec, K):
    """Measured-output error norms ‖r_k − ỹ_k(1..N)‖ (n_keys, K) of vmapped jl.simulate records."""
    return np.asarray(jnp.linalg.norm((rec.reference - rec.y_meas[:, :, 1:]).reshape(
        rec.u.shape[0], K, -1), axis=2))


# One vmapped closed loop per controller (each a separate compile), shared by
# test_simulate_small_vmap and test_simulate_rls_options: N = 40, K = 6 batches, 3 noise keys.
N_RUN, K_RUN = 40, 6
CONTROLLERS = {
    "deterministic": dict(approach="deterministic", ident=lambda: jl.ILI(N_RUN)),
    "batch": dict(approach="batch", ident=lambda: jl.ILI(N_RUN)),
    "time": dict(approach="time", ident=lambda: None),
    "deterministic-rls": dict(approach="deterministic", ident=lambda: jl.ILI(N_RUN, gain="rls")),
    "batch-rls": dict(approach="batch", ident=lambda: jl.ILI(N_RUN, gain="rls")),
    "time-rls": dict(approach="time", ident=lambda: jl.OKID(gain="rls")),
}


@pytest.fixture(scope="module")
def runs():
    """(refs, get): get(name) is the vmapped jl.Record (3 keys) of CONTROLLERS[name],
    computed on first use."""
    plant, refs = _example(N_RUN, K_RUN)
    keys = jax.random.split(jax.random.key(2), 3)
    cache = {}

    def get(name):
        if name not in cache:
            c = CONTROLLERS[name]
            ctrl = jl.StochasticILC(c["approach"], refs, jnp.ones(N_RUN), ident=c["ident"]())
            cache[name] = jax.vmap(lambda k: jl.simulate(plant, ctrl, K_RUN, k))(keys)
        return cache[name]

    return refs, get


def test_stochastic_plant_against_loop():
    rng = np.random.default_rng(8)
    N = 30
    plant = jl.stochastic_plant(A5, B5, C5, [[1.0], [1.0]], 0.01, 1.5, N)
    u = rng.normal(size=(N, 1))
    ym, yt, d = (np.asarray(a) for a in jl.open_loop(plant, jnp.asarray(u), jax.random.key(3), 1))
    np.testing.assert_allclose(d[:, :1], simulate_np(A5, B5, C5, u), atol=1e-12)   # noise-free part
    np.testing.assert_allclose(d[:, 1:], yt, atol=0)
    assert ym[0, 0] != 0 and yt[0, 0] == 0                                 # y(0) = v(0), x(0) = 0
    G = np.asarray(block_toeplitz(markov(A5, B5, C5, N), N))
    np.testing.assert_allclose(G @ u.ravel(), d[1:, 0], atol=1e-12)       # (5.32) lifted


def test_deterministic_law_against_numpy_loop():
    """Approach "deterministic" with p = N, noise-free identification: G_k = G_p exactly,
    so u_{k+1} = u_k + G_p⁻¹(r_{k+1} − ỹ_k) (5.26) with the batch's measured outputs.

    "Exactly" holds in exact arithmetic: in floating point each batch's identification
    residual Y_k − g_k U_k is rounding, which U_k^† amplifies by up to κ(U_k), and the law
    by κ(G_p). N = 10 keeps every κ(U_k) below 1e7 (asserted), so the rounding bound
    κ(G_p)·κ(U_k)·eps is below 4e-7 and the measured difference about 3e-13; 1e-9 sits
    between. (At N = 30, κ(U_k) reaches 1e17 from the third batch and the comparison
    agrees only to ~5e-8, depending on the SVD's rounding.)"""
    N, K = 10, 4
    plant, refs = _example(N, K)
    rec = jl.simulate(plant, jl.StochasticILC("deterministic", refs, jnp.ones(N)), K, jax.random.key(5))
    G = np.asarray(block_toeplitz(markov(A5, B5, C5, N), N))
    u, R = np.ones(N), np.asarray(refs)
    for k in range(K):
        assert np.linalg.cond(toeplitz(u, np.zeros(N))) < 1e7   # U_k (transposed)
        np.testing.assert_allclose(np.asarray(rec.u[k, :, 0]), u, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(np.asarray(rec.reference[k, :, 0]), R[k], atol=0)
        u = u + np.linalg.solve(G, R[k + 1] - np.asarray(rec.y_meas[k, 1:, 0]))


def test_simulate_small_vmap(runs):
    refs, get = runs
    N, K = N_RUN, K_RUN
    for ap in ("deterministic", "batch", "time"):
        en = _norms(get(ap), K)
        assert en.shape == (3, K)
        assert np.all(np.isfinite(en))
        # from batch 2 on the error is at the noise level, far below the step batch
        assert np.all(en[:, 2:] < 0.5 * en[:, :1])
    with pytest.raises(ValueError, match="approach"):
        jl.StochasticILC("kalman", refs, jnp.ones(N))
    with pytest.raises(ValueError, match="ident"):
        jl.StochasticILC("time", refs, jnp.ones(N), source="x")
    with pytest.raises(TypeError, match="OKID"):
        jl.StochasticILC("time", refs, jnp.ones(N), ident=jl.ILI(N))
    with pytest.raises(ValueError, match="refs"):
        jl.StochasticILC("batch", refs[:, :-1], jnp.ones(N))


def test_simulate_rls_options(runs):
    _, get = runs
    N, K = N_RUN, K_RUN
    # noise-free identification with p = N: every batch fits exactly, so accumulating the
    # fit over batches changes nothing
    for ap in ("deterministic", "batch"):
        a, b = _norms(get(ap), K), _norms(get(f"{ap}-rls"), K)
        np.testing.assert_allclose(b, a, rtol=1e-4)
    # approach 2 with OKID accumulated over batches (noise-free Ū_k is rank deficient, the
    # observer is not unique, so only its tracking is compared): at the noise level from batch 2
    c = _norms(get("time-rls"), K)
    assert np.all(c[:, 1:] < 0.2 * c[:, :1])
    with pytest.raises(ValueError, match="ident_gain"):
        jl.ILI(20, gain="kalman")
    with pytest.raises(ValueError, match="solve"):
        jl.ILI(N, gain="rls", method="solve")
    with pytest.raises(ValueError, match="prior"):
        jl.RLS(prior=-1.0)


def test_after_is_exact_and_keeps_nan_out():
    x = {"a": jnp.array([1.5, -0.0, 3e300]), "i": jnp.arange(3)}
    for dep in (jnp.array([2.0, 1.0]), jnp.array([jnp.nan]), jnp.array([jnp.inf]), (jnp.ones(2), jnp.zeros(1))):
        y = jl.after(x, dep)
        np.testing.assert_array_equal(np.asarray(y["a"]), np.asarray(x["a"]))     # bit-exact values
        np.testing.assert_array_equal(np.asarray(y["i"]), np.arange(3))
