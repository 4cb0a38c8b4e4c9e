"""Tests for jilmpc.bvrt (Ch. 5) against explicit loops, scipy and closed forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl
from _hlo import lapack_overlaps

from jilmpc import analysis, bvrt


def random_stable(rng, n, m, q, rho=0.8):
    A = rng.normal(size=(n, n))
    A *= rho / np.max(np.abs(np.linalg.eigvals(A)))
    return A, rng.normal(size=(n, m)), rng.normal(size=(q, n))


def simulate(A, B, C, u, Gamma=None, w=None, v=None):
    """Explicit loop: y(0..N) for x(0) = 0."""
    N = u.shape[0]
    x = np.zeros(A.shape[0])
    y = np.zeros((N + 1, C.shape[0]))
    for t in range(N + 1):
        y[t] = C @ x + (0 if v is None else v[t])
        if t < N:
            x = A @ x + B @ u[t] + (0 if w is None else Gamma @ w[t])
    return y


def markov_np(A, B, C, L):
    return np.stack([C @ np.linalg.matrix_power(A, i) @ B for i in range(L)])


def test_lifted_and_toeplitz_against_loops():
    rng = np.random.default_rng(0)
    A, B, C = random_stable(rng, 3, 2, 2)
    N = 7
    G = np.asarray(bvrt.lifted_from_markov(bvrt.markov_of(A, B, C, N), N))
    u = rng.normal(size=(N, 2))
    y = simulate(A, B, C, u)
    np.testing.assert_allclose(G @ u.ravel(), y[1:].ravel(), atol=1e-12)   # (5.2)-(5.5)
    U = np.asarray(bvrt.input_toeplitz(jnp.asarray(u), N))
    g_row = markov_np(A, B, C, N).transpose(1, 0, 2).reshape(2, 2 * N)
    np.testing.assert_allclose(g_row @ U, y[1:].T, atol=1e-12)             # (5.11)


def test_ili_recovers_markov_noiseless_siso_one_batch():
    rng = np.random.default_rng(1)
    A, B, C = random_stable(rng, 4, 1, 1)
    N = 25
    st = bvrt.ili_init(1, 1, N)
    for k in range(3):                                   # exact after one batch, stays exact (5.21)
        u = rng.normal(size=(N, 1))
        st = bvrt.ili_update(st, jnp.asarray(u), jnp.asarray(simulate(A, B, C, u)[1:]))
        err = np.max(np.abs(np.asarray(bvrt.ili_markov(st, 1)) - markov_np(A, B, C, N)))
        assert err < 1e-8, (k, err)


def test_ili_recovers_markov_noiseless_mimo():
    # m = 2 inputs: one batch gives q N equations, so identify p = 20 < N / m Markov
    # parameters (U_k of (5.14) with its first p block rows, full row rank); with
    # ρ(A) = 0.3 the neglected tail is ≤ 0.3^20 ≈ 3e-11 relative.
    rng = np.random.default_rng(1)
    A, B, C = random_stable(rng, 4, 2, 3, rho=0.3)
    N, p = 60, 20
    st = bvrt.ili_init(3, 2, p)
    for k in range(2):
        u = rng.normal(size=(N, 2))
        st = bvrt.ili_update(st, jnp.asarray(u), jnp.asarray(simulate(A, B, C, u)[1:]))
        err = np.max(np.abs(np.asarray(bvrt.ili_markov(st, 2)) - markov_np(A, B, C, p)))
        assert err < 1e-8, (k, err)


def test_ili_pinv_handles_zero_first_input():
    # u(0) = 0: U_k is singular, U_k^† still gives a model consistent with the data
    # and a second (rich) batch completes it (Theorem 5.2 with ‖I − U U^†‖ ≤ 1).
    rng = np.random.default_rng(2)
    A, B, C = random_stable(rng, 2, 1, 1)
    N = 15
    u = rng.normal(size=(N, 1))
    u[0] = 0.0
    st = bvrt.ili_update(bvrt.ili_init(1, 1, N), jnp.asarray(u), jnp.asarray(simulate(A, B, C, u)[1:]))
    assert np.all(np.isfinite(np.asarray(st.g)))
    U = np.asarray(bvrt.input_toeplitz(jnp.asarray(u), N))
    np.testing.assert_allclose(np.asarray(st.g) @ U, simulate(A, B, C, u)[1:].T, atol=1e-9)
    u2 = rng.normal(size=(N, 1))
    st = bvrt.ili_update(st, jnp.asarray(u2), jnp.asarray(simulate(A, B, C, u2)[1:]))
    assert np.max(np.abs(np.asarray(st.g)[0] - markov_np(A, B, C, N)[:, 0, 0])) < 1e-8


def test_okid_and_era_noiseless_mimo():
    rng = np.random.default_rng(3)
    n, m, q = 3, 2, 2
    A, B, C = random_stable(rng, n, m, q, rho=0.7)
    N, p, L = 150, 6, 20
    u = rng.normal(size=(N, m))
    y = simulate(A, B, C, u)
    st = bvrt.okid_update(bvrt.okid_init(q, m, p), jnp.asarray(u), jnp.asarray(y))
    g, h = bvrt.observer_to_system(st.gbar, m, L)                         # (5.51)-(5.52)
    ref = markov_np(A, B, C, L)
    assert np.max(np.abs(np.asarray(g) - ref)) < 1e-8
    Ae, Be, Ce = bvrt.era(g, n)
    assert np.max(np.abs(np.asarray(bvrt.markov_of(Ae, Be, Ce, L)) - ref)) < 1e-8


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
    y = simulate(A, B, C, u, np.eye(2), w, v)
    st = bvrt.okid_update(bvrt.okid_init(1, 1, 15), jnp.asarray(u), jnp.asarray(y))
    g, h = bvrt.observer_to_system(st.gbar, 1, 20)
    Ae, Be, Ce = bvrt.era(g, 2)
    Ke, Kpe = bvrt.okid_kalman_gain(Ae, Ce, h)
    Ae, Ce, Ke, Kpe = map(np.asarray, (Ae, Ce, Ke, Kpe))
    est = np.array([(Ce @ np.linalg.matrix_power(Ae, i) @ Kpe).item() for i in range(4)])
    assert np.max(np.abs(est - ref)) / np.max(np.abs(ref)) < 0.08
    assert abs((Ce @ Ke).item() - (C @ Kf).item()) / (C @ Kf).item() < 0.08


def test_theorem_5_1_and_qilc():
    rng = np.random.default_rng(4)
    A, B, C = random_stable(rng, 2, 1, 1)
    N = 20
    G = bvrt.lifted_from_markov(bvrt.markov_of(A, B, C, N), N)
    H = bvrt.learning_gain(G)
    assert float(bvrt.convergence_residual(G, H)) < 1e-8                 # G_p H = I
    # deterministic law: the next batch tracks the new reference exactly (5.10)
    u = jnp.asarray(rng.normal(size=N))
    y = G @ u
    r_next = jnp.asarray(rng.normal(size=N))
    u2 = bvrt.ilc_update(u, G, r_next - y)
    np.testing.assert_allclose(np.asarray(G @ u2), np.asarray(r_next), atol=1e-8)
    np.testing.assert_allclose(np.asarray(u2), np.asarray(u + H @ (r_next - y)), atol=1e-8)
    # Q-ILC (5.28): nonzero residual, growing with R (5.29)-(5.31)
    res = [float(bvrt.convergence_residual(G, bvrt.learning_gain(G, R=r * jnp.eye(N))))
           for r in (1e-3, 1e-2, 1e-1)]
    assert 0 < res[0] < res[1] < res[2] < 1
    u3 = bvrt.ilc_update(u, G, r_next - y, R=1e-2)
    np.testing.assert_allclose(
        np.asarray(u3), np.asarray(u + bvrt.learning_gain(G, R=1e-2 * jnp.eye(N)) @ (r_next - y)), atol=1e-9)


def test_batch_kalman_filter_equations():
    rng = np.random.default_rng(5)
    n = 6
    G = np.tril(rng.normal(size=(n, n)))
    P0 = np.eye(n) * 0.7
    E0, u, r2, Et = (rng.normal(size=n) for _ in range(4))
    Q, R = 0.01, 1.5
    pred = bvrt.bkf_predict(bvrt.BatchKFState(jnp.asarray(E0), jnp.asarray(P0)), jnp.asarray(G),
                            jnp.asarray(u), jnp.asarray(r2), Q)
    Pm = P0 + Q * G @ G.T                                                 # (5.40)
    np.testing.assert_allclose(np.asarray(pred.E), -E0 + r2 - G @ u, atol=1e-12)
    np.testing.assert_allclose(np.asarray(pred.P), Pm, atol=1e-12)
    post = bvrt.bkf_correct(pred, jnp.asarray(Et), R)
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
    yh = np.asarray(bvrt.filtered_output(A, B, C, K, jnp.asarray(u), jnp.asarray(y)))
    x = np.zeros(3)
    ref = []
    for t in range(1, N + 1):                                             # (5.53)
        xm = A @ x + B @ u[t - 1]
        x = xm + K @ (y[t] - C @ xm)
        ref.append(C @ x)
    np.testing.assert_allclose(yh, np.array(ref), atol=1e-12)
    Gb, Kb = bvrt.filter_matrices(A, B, C, K, N)                          # (5.55)-(5.56)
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
    # Monte-Carlo: E‖y‖² of pure noise through the lifted plant
    plant = bvrt.BVRTPlant.from_matrices(A, np.zeros((2, 1)), C, Gam, 0.01, 1.5, 500)
    keys = jax.random.split(jax.random.key(0), 400)
    ym = jax.vmap(lambda k: plant.run(jnp.zeros(500), k)[0][1:].ravel())(keys)
    mc = np.sqrt(np.mean(np.sum(np.asarray(ym) ** 2, axis=1)))
    assert abs(mc - nf) / nf < 0.01                                       # 400 draws: ~0.2 % std


def test_simulate_bvrt_small_vmap():
    A = np.array([[0.5145, -0.0460], [0.7359, 0.9745]])
    B = np.array([[0.7359], [0.4082]])
    C = np.array([[0.0, 0.0938]])
    N, K = 40, 5
    plant = bvrt.BVRTPlant.from_matrices(A, B, C, [[1.0], [1.0]], 0.01, 1.5, N)
    refs = jax.vmap(lambda k: bvrt.reference_ch5(k, N))(jax.random.split(jax.random.key(1), K + 1))
    keys = jax.random.split(jax.random.key(2), 3)
    for ap in ("deterministic", "batch", "time"):
        out = jax.vmap(lambda k, ap=ap: bvrt.simulate_bvrt(plant, refs, jnp.ones(N), k, approach=ap, p=N))(keys)
        assert out["error_norm"].shape == (3, K)
        assert np.all(np.isfinite(np.asarray(out["error_norm"])))
        # from batch 2 on the error is at the noise level, far below the step batch
        assert np.all(np.asarray(out["error_norm"])[:, 2:] < 0.5 * np.asarray(out["error_norm"])[:, :1])
    with pytest.raises(ValueError, match="approach"):
        bvrt.simulate_bvrt(plant, refs, jnp.ones(N), keys[0], approach="kalman", p=N)
    with pytest.raises(ValueError, match="ident"):
        bvrt.simulate_bvrt(plant, refs, jnp.ones(N), keys[0], approach="time", p=N, ident="x")


# ---------------------------------------------------------------- LAPACK ordering (the XLA CPU hang)


def test_after_is_exact_and_keeps_nan_out():
    x = {"a": jnp.array([1.5, -0.0, 3e300]), "i": jnp.arange(3)}
    for dep in (jnp.array([2.0, 1.0]), jnp.array([jnp.nan]), jnp.array([jnp.inf]), (jnp.ones(2), jnp.zeros(1))):
        y = bvrt.after(x, dep)
        np.testing.assert_array_equal(np.asarray(y["a"]), np.asarray(x["a"]))     # bit-exact values
        np.testing.assert_array_equal(np.asarray(y["i"]), np.arange(3))


def test_lapack_calls_in_simulate_bvrt_run_one_at_a_time():
    """The intermittent hang of the Ch. 5 Monte-Carlo runs: jaxlib 0.10's batched LAPACK
    kernels block a pool thread while their pieces wait in XLA's intra-op pool; two such
    calls ready at once on a 2-thread pool deadlock (gdb: both pool threads in
    jax::ParallelBatchMap → BlockingCounter::Wait, one in dpotrf, one in dgesdd). The
    compiled scan body must therefore order every LAPACK call after the previous one."""
    A = [[0.5145, -0.0460], [0.7359, 0.9745]]
    N, K = 30, 3
    plant = bvrt.BVRTPlant.from_matrices(A, [[0.7359], [0.4082]], [[0.0, 0.0938]], [[1.0], [1.0]], 0.01, 1.5, N)
    refs = jax.vmap(lambda k: bvrt.reference_ch5(k, N))(jax.random.split(jax.random.key(1), K + 1))
    keys = jax.random.split(jax.random.key(0), 4)
    # defaults, the experiments' methods (chol) with Q-ILC, and the accumulated identification
    cases = [("batch", {}), ("time", {}), ("time", dict(ili_method="chol", okid_method="chol", R_qilc=0.1)),
             ("batch", dict(ili_method="chol", ident_gain="rls", ident="measured")),
             ("time", dict(ident_gain="rls"))]
    for ap, kw in cases:
        f = jax.jit(jax.vmap(lambda k, ap=ap, kw=kw: bvrt.simulate_bvrt(
            plant, refs, jnp.ones(N), k, approach=ap, p=10, p_obs=6, era_L=10, **kw)))
        txt = f.lower(keys).compile().as_text()
        assert txt.count('custom_call_target="lapack') >= 2, (ap, kw)    # the check sees them
        assert lapack_overlaps(txt) == [], (ap, kw, lapack_overlaps(txt)[:3])
    # the detector itself: two independent batched factorisations are reported
    g = jax.jit(jax.vmap(lambda M: (jnp.linalg.cholesky(M), jnp.linalg.eigh(M)[0])))
    assert len(lapack_overlaps(g.lower(jnp.stack([jnp.eye(3)] * 2)).compile().as_text())) == 1


def test_rls_identification_is_least_squares_over_all_batches():
    rng = np.random.default_rng(7)
    A, B, C = random_stable(rng, 3, 1, 2)
    N, p, K = 30, 8, 6
    gt = markov_np(A, B, C, p).transpose(1, 0, 2).reshape(2, p)
    Us, Ys = [], []
    st0 = bvrt.rls_init(2, p)
    st, stl = st0, bvrt.rls_init(2, p, prior=5.0)
    for k in range(K):
        u = rng.normal(size=(N, 1))
        y = simulate(A, B, C, u, v=0.3 * rng.normal(size=(N + 1, 2)))[1:]
        U = bvrt.input_toeplitz(jnp.asarray(u), p)
        st, stl = bvrt.rls_update(st, U, jnp.asarray(y.T)), bvrt.rls_update(stl, U, jnp.asarray(y.T))
        Us.append(np.asarray(U))
        Ys.append(y.T)
        if k == 0:   # S_0 = 0: the first batch is (5.21)
            st1 = bvrt.ili_update(bvrt.ili_init(2, 1, p), jnp.asarray(u), jnp.asarray(y))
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
        bvrt.rls_init(2, p, prior=-1.0)
    with pytest.raises(ValueError, match="g0"):
        bvrt.rls_init(2, p, g0=np.zeros((2, p + 1)))


def test_simulate_bvrt_rls_options():
    A = np.array([[0.5145, -0.0460], [0.7359, 0.9745]])
    N, K = 40, 6
    plant = bvrt.BVRTPlant.from_matrices(A, [[0.7359], [0.4082]], [[0.0, 0.0938]], [[1.0], [1.0]], 0.01, 1.5, N)
    refs = jax.vmap(lambda k: bvrt.reference_ch5(k, N))(jax.random.split(jax.random.key(1), K + 1))
    keys = jax.random.split(jax.random.key(2), 2)
    # noise-free identification with p = N: every batch fits exactly, so accumulating the
    # fit over batches changes nothing
    for ap in ("deterministic", "batch"):
        a = jax.vmap(lambda k, ap=ap: bvrt.simulate_bvrt(plant, refs, jnp.ones(N), k, approach=ap, p=N))(keys)
        b = jax.vmap(lambda k, ap=ap: bvrt.simulate_bvrt(plant, refs, jnp.ones(N), k, approach=ap, p=N,
                                                        ident_gain="rls"))(keys)
        np.testing.assert_allclose(np.asarray(b["error_norm"]), np.asarray(a["error_norm"]), rtol=1e-4)
    # approach 2 with OKID accumulated over batches (noise-free Ū_k is rank deficient, the
    # observer is not unique, so only its tracking is compared): at the noise level from batch 2
    c = jax.vmap(lambda k: bvrt.simulate_bvrt(plant, refs, jnp.ones(N), k, approach="time", p=N,
                                              ident_gain="rls"))(keys)["error_norm"]
    assert np.all(np.asarray(c)[:, 1:] < 0.2 * np.asarray(c)[:, :1])
    with pytest.raises(ValueError, match="ident_gain"):
        bvrt.simulate_bvrt(plant, refs, jnp.ones(N), keys[0], approach="batch", p=20, ident_gain="kalman")
    with pytest.raises(ValueError, match="solve"):
        bvrt.simulate_bvrt(plant, refs, jnp.ones(N), keys[0], approach="batch", p=N, ident_gain="rls",
                           ili_method="solve")
