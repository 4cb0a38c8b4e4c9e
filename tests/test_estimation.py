"""Tests for jilmpc.estimation: DARE vs scipy, gains vs python-control, filter, ILO (4.31)-(4.33)."""

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

from jilmpc.estimation import ILO, KalmanFilter, Noise, dare, incremental_kalman_gain, kalman_gain
from jilmpc.systems import StateSpace, incremental


def _random_problem(rng, n, m, p):
    """A random stabilisable/detectable DARE problem (spectral radius of A in [0.5, 1.5])."""
    A = rng.normal(size=(n, n))
    A *= rng.uniform(0.5, 1.5) / max(abs(np.linalg.eigvals(A)))
    B = rng.normal(size=(n, m))
    Cq = rng.normal(size=(p, n))
    Q = Cq.T @ Cq + 1e-3 * np.eye(n)
    M = rng.normal(size=(m, m))
    R = M @ M.T + 0.1 * np.eye(m)
    return A, B, Q, R


# --- DARE ------------------------------------------------------------------------------


def test_dare_matches_scipy_on_random_problems():
    # 1e-9 relative to max|X|: SDA converges quadratically; float64 round-off is ~1e-13 here.
    rng = np.random.default_rng(0)
    for n, m, p in [(1, 1, 1), (3, 2, 1), (5, 3, 2)] * 6:  # few shapes: one compilation each
        A, B, Q, R = _random_problem(rng, n, m, p)
        X = np.asarray(dare(A, B, Q, R))
        Xs = sl.solve_discrete_are(A, B, Q, R)
        assert X.dtype == np.float64
        np.testing.assert_allclose(X, Xs, rtol=0, atol=1e-9 * max(1.0, np.abs(Xs).max()))


def test_dare_jit_and_vmap_over_covariances():
    rng = np.random.default_rng(1)
    A, B, Q, R = _random_problem(rng, 3, 2, 2)
    scales = jnp.array([0.1, 1.0, 10.0])
    f = jax.jit(jax.vmap(lambda s: dare(A, B, s * Q, R)))
    X = f(scales)
    for i, s in enumerate(np.asarray(scales)):
        Xs = sl.solve_discrete_are(A, B, s * Q, R)
        np.testing.assert_allclose(X[i], Xs, rtol=0, atol=1e-9 * np.abs(Xs).max())


def test_dare_gradient_matches_finite_differences():
    # Implicit differentiation (custom_jvp + Stein equation) vs central differences of scipy's
    # solution, h = 1e-6: truncation O(h²) ≈ 1e-12, round-off ≈ 1e-10 / h; tolerance 1e-6 relative.
    rng = np.random.default_rng(2)
    A, B, Q, R = _random_problem(rng, 3, 1, 2)
    W = rng.normal(size=(3, 3))  # a fixed weighting of X's entries

    def loss(A_, B_, Q_, R_):
        return jnp.sum(jnp.asarray(W) * dare(A_, B_, Q_, R_))

    grads = jax.grad(loss, argnums=(0, 1, 2, 3))(*(jnp.asarray(v) for v in (A, B, Q, R)))
    h = 1e-6
    for idx, (arr, g) in enumerate(zip((A, B, Q, R), grads, strict=True)):
        for pos in [(0, 0), tuple(s - 1 for s in arr.shape)]:
            args_p = [np.array(v, copy=True) for v in (A, B, Q, R)]
            args_m = [np.array(v, copy=True) for v in (A, B, Q, R)]
            args_p[idx][pos] += h
            args_m[idx][pos] -= h
            if idx >= 2:  # keep Q, R symmetric: perturb the symmetric pair, compare with the sum
                args_p[idx][pos[::-1]] = args_p[idx][pos]
                args_m[idx][pos[::-1]] = args_m[idx][pos]
            fd = (np.sum(W * sl.solve_discrete_are(*args_p)) - np.sum(W * sl.solve_discrete_are(*args_m))) / (2 * h)
            ad = float(g[pos]) if (idx < 2 or pos[0] == pos[1]) else float(g[pos] + g[pos[::-1]])
            assert abs(ad - fd) <= 1e-6 * max(1.0, abs(fd)), (idx, pos, ad, fd)


def test_dare_jvp_matches_grad():
    rng = np.random.default_rng(3)
    A, B, Q, R = _random_problem(rng, 2, 1, 1)
    dQ = np.array([[1.0, 0.3], [0.3, 0.5]])
    _, tangent = jax.jvp(lambda q: dare(A, B, q, R), (jnp.asarray(Q),), (jnp.asarray(dQ),))
    h = 1e-6
    fd = (sl.solve_discrete_are(A, B, Q + h * dQ, R) - sl.solve_discrete_are(A, B, Q - h * dQ, R)) / (2 * h)
    np.testing.assert_allclose(tangent, fd, rtol=0, atol=1e-6 * max(1.0, np.abs(fd).max()))


def test_dare_raises_without_stabilising_solution():
    # unstable mode 1.2 not reachable from B
    with pytest.raises(ValueError, match="not reachable"):
        dare(np.diag([1.2, 0.5]), np.array([[0.0], [1.0]]), np.eye(2), np.eye(1))
    # integrator mode not seen by Q (Q = diag(0, 1)): no stabilising solution
    with pytest.raises(ValueError, match="unit circle"):
        dare(np.diag([1.0, 0.5]), np.array([[1.0], [1.0]]), np.diag([0.0, 1.0]), np.eye(1))
    with pytest.raises(ValueError, match="positive definite"):
        dare(np.eye(2) * 0.5, np.ones((2, 1)), np.eye(2), np.zeros((1, 1)))
    with pytest.raises(ValueError, match="symmetric"):
        dare(np.eye(2) * 0.5, np.ones((2, 1)), np.array([[1.0, 0.5], [0.0, 1.0]]), np.eye(1))


# --- Kalman gains ---------------------------------------------------------------------


def test_kalman_gain_matches_dlqe():
    rng = np.random.default_rng(4)
    A = np.array([[0.9, 0.2, 0.0], [0.0, 0.7, 0.3], [0.1, 0.0, 1.05]])
    C = rng.normal(size=(2, 3))
    Gam = rng.normal(size=(3, 2))
    W = np.array([[0.2, 0.05], [0.05, 0.1]])
    Rn = np.diag([0.01, 0.02])
    sys = StateSpace(A, np.ones((3, 1)), C)
    K, P = kalman_gain(sys, W, Rn, Gam)
    L, Pc, _ = control.dlqe(A, Gam, C, W, Rn)  # predictor gain L = A K
    np.testing.assert_allclose(P, Pc, rtol=0, atol=1e-9 * np.abs(Pc).max())
    np.testing.assert_allclose(A @ np.asarray(K), L, rtol=0, atol=1e-9)
    # K is the filter gain of (2.63)
    np.testing.assert_allclose(K, Pc @ C.T @ np.linalg.inv(C @ Pc @ C.T + Rn), atol=1e-9)


def test_kalman_gain_raises_when_not_detectable():
    sys = StateSpace(np.diag([1.1, 0.5]), np.ones((2, 1)), [[0.0, 1.0]])
    with pytest.raises(ValueError, match="not detectable"):
        kalman_gain(sys, 0.1, 0.01)


def test_incremental_kalman_gain_matches_explicit_augmented_dare():
    # Case 1 model (2.65) at dt = 0.25 with (2.66)'s covariances
    model = StateSpace([[0.88, -0.1], [0.1, 0.95]], [[0.1], [0.02]], [[0.5, 1.0]], dt=0.25)
    noise = Noise(Qx=0.1, Qu=1e-4, Rn=1e-4)
    K, P = incremental_kalman_gain(model, noise, return_covariance=True)
    aug = incremental(model)
    A, C = np.asarray(aug.A), np.asarray(aug.C)
    Gam = np.eye(3)
    W = np.diag([0.1, 0.1, 1e-4])
    Ps = sl.solve_discrete_are(A.T, C.T, Gam @ W @ Gam.T, np.array([[1e-4]]))
    Ks = Ps @ C.T @ np.linalg.inv(C @ Ps @ C.T + 1e-4)
    np.testing.assert_allclose(P, Ps, rtol=0, atol=1e-9 * np.abs(Ps).max())
    np.testing.assert_allclose(K, Ks, rtol=0, atol=1e-9)
    # with Gamma_bar of one column and a scalar Qx
    Gb = np.array([[1.0], [0.5]])
    K2 = incremental_kalman_gain(model, Noise(Qx=0.3, Qu=0.01, Rn=0.02), Gamma_bar=Gb)
    Gam2 = np.block([[Gb, np.zeros((2, 1))], [np.zeros((1, 1)), np.eye(1)]])
    Ps2 = sl.solve_discrete_are(A.T, C.T, Gam2 @ np.diag([0.3, 0.01]) @ Gam2.T, np.array([[0.02]]))
    np.testing.assert_allclose(K2, Ps2 @ C.T / (C @ Ps2 @ C.T + 0.02), atol=1e-9)


def test_incremental_kalman_gain_needs_input_noise():
    model = StateSpace([[0.9]], [[0.1]], [[1.0]])
    with pytest.raises(ValueError, match="Qu"):
        incremental_kalman_gain(model, Noise(Qx=0.1, Qu=0.0, Rn=1e-4))
    with pytest.raises(ValueError, match="positive definite"):
        incremental_kalman_gain(model, Noise(Qx=0.1, Qu=1e-4, Rn=0.0))


def test_incremental_kalman_gain_differentiable_in_covariances():
    model = StateSpace([[0.9, 0.1], [0.0, 0.8]], [[0.0], [1.0]], [[1.0, 0.0]])

    def k0(log_qx):
        return incremental_kalman_gain(model, Noise(Qx=jnp.exp(log_qx), Qu=1e-3, Rn=1e-2))[0, 0]

    g = jax.grad(k0)(jnp.log(0.1))
    h = 1e-5
    k0j = jax.jit(k0)
    fd = (k0j(jnp.log(0.1) + h) - k0j(jnp.log(0.1) - h)) / (2 * h)
    assert abs(g - fd) < 1e-7 * max(1.0, abs(fd))


def test_noise_resolve_and_validation():
    Qx, Qu, Rn = Noise(Qx=[0.1, 0.2], Qu=1e-4, Rn=np.eye(1) * 1e-3).resolve(2, 1, 1)
    np.testing.assert_array_equal(Qx, np.diag([0.1, 0.2]))
    np.testing.assert_array_equal(Qu, [[1e-4]])
    np.testing.assert_array_equal(Rn, [[1e-3]])
    with pytest.raises(ValueError, match="semidefinite"):
        Noise(Qx=-1.0)
    with pytest.raises(ValueError, match="symmetric"):
        Noise(Rn=[[1.0, 0.2], [0.0, 1.0]])
    with pytest.raises(ValueError, match="length 3"):
        Noise(Qx=[0.1, 0.2]).resolve(3, 1, 1)


# --- the filter (2.34) -------------------------------------------------------------------


def test_kalman_filter_update_matches_explicit_loop():
    rng = np.random.default_rng(5)
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    B = np.array([[0.0], [1.0]])
    Bd = np.array([[0.5], [0.0]])
    C = np.array([[1.0, 0.0]])
    sys = StateSpace(A, B, C, Bd=Bd)
    kf = KalmanFilter.design(sys, W=0.1, Rn=0.01)
    K = np.asarray(kf.K)
    u = rng.normal(size=(20, 1))
    d = rng.normal(size=(20, 1))
    y = rng.normal(size=(21, 1))

    def body(x, inp):
        u_, d_, y_ = inp
        x = kf.update(x, u_, y_, d_)
        return x, x

    _, xs = jax.lax.scan(body, kf.init(), (jnp.asarray(u), jnp.asarray(d), jnp.asarray(y[1:])))
    x = np.zeros(2)
    for t in range(1, 21):
        xp = A @ x + B @ u[t - 1] + Bd @ d[t - 1]
        x = xp + K @ (y[t] - C @ xp)
        np.testing.assert_allclose(xs[t - 1], x, atol=1e-12)


def test_kalman_filter_gain_gives_steady_state_covariance():
    # With the gain of (2.63), the posterior covariance Σ = (I − KC) P and the prior P satisfy
    # P = A Σ Aᵀ + W (closed form of the Riccati recursion): checks K and P are consistent.
    A = np.array([[0.95, 0.2], [0.0, 0.7]])
    C = np.array([[1.0, 0.5]])
    K, P = kalman_gain(StateSpace(A, np.ones((2, 1)), C), W=[0.1, 0.05], Rn=0.02)
    K, P = np.asarray(K), np.asarray(P)
    Sigma = (np.eye(2) - K @ C) @ P
    np.testing.assert_allclose(A @ Sigma @ A.T + np.diag([0.1, 0.05]), P, atol=1e-12)


# --- ILO (4.31)-(4.33) ---------------------------------------------------------------------


def _ilo_setup():
    model = StateSpace([[0.8, 0.2], [-0.1, 0.7]], [[0.5], [1.0]], [[1.0, 0.3]])
    K, _ = kalman_gain(model, W=0.1, Rn=0.01)
    return model, np.asarray(K)


def test_ilo_default_L_and_theorem_4_1_validation():
    model, K = _ilo_setup()
    ilo = ILO.from_system(model, K)
    C = np.asarray(model.C)
    np.testing.assert_allclose(ilo.L, C.T @ np.linalg.inv(C @ C.T), atol=1e-14)
    with pytest.raises(ValueError, match="Theorem 4.1"):
        ILO.from_system(model, K, L=np.array([[2.0], [0.0]]))  # I − CL = −1
    ILO.from_system(model, K, L=np.array([[0.5], [0.0]]))  # ρ = 0.5: accepted


def test_ilo_lifted_form_4_34():
    # With plant = model, y^e_k = G^e v_k + F^e x^e_0 (4.34): explicit lifted matrices.
    model, K = _ilo_setup()
    ilo = ILO.from_system(model, K)
    A, B, C = (np.asarray(m) for m in (model.A, model.B, model.C))
    N = 6
    Ae = A - K @ C @ A
    rng = np.random.default_rng(6)
    v = rng.normal(size=(N, 2))
    x0 = np.array([1.0, -0.5])
    u = rng.normal(size=(N, 1))
    x, xh, ye = x0.copy(), np.zeros(2), []
    for t in range(1, N + 1):
        x = A @ x + B @ u[t - 1]
        xh = np.asarray(ilo.update(jnp.asarray(xh), jnp.asarray(u[t - 1]), jnp.asarray(C @ x),
                                   jnp.asarray(v[t - 1])))
        ye.append(np.asarray(ilo.output_error(xh, C @ x)))
    Ge = np.zeros((N, 2 * N))
    Fe = np.zeros((N, 2))
    for i in range(N):
        Fe[i] = C @ np.linalg.matrix_power(Ae, i + 1)
        for j in range(i + 1):
            Ge[i, 2 * j : 2 * j + 2] = C @ np.linalg.matrix_power(Ae, i - j)
    np.testing.assert_allclose(np.concatenate(ye), Ge @ v.reshape(-1) + Fe @ x0, atol=1e-12)


def test_ilo_output_error_vanishes_for_every_t_under_mismatch():
    # Model (A, B, C) vs a different plant with an initial-state error; the same input every
    # batch. A plain Kalman filter leaves y^e(t) ≠ 0 at early t in every batch; the ILO
    # drives max_t |y^e_k(t)| to round-off (dead-beat in ≤ N batches with L = Cᵀ(CCᵀ)⁻¹).
    model, K = _ilo_setup()
    Ap = np.array([[0.85, 0.25], [-0.15, 0.6]])
    Bp = np.array([[0.7], [0.9]])
    Cp = np.array([[1.1, 0.2]])
    xp0 = np.array([2.0, -1.0])
    N = 12
    u = np.sin(np.arange(N) / 3.0)[:, None]
    y = [Cp @ xp0]
    x = xp0
    for t in range(N):
        x = Ap @ x + Bp @ u[t]
        y.append(Cp @ x)
    y = np.array(y)  # (N+1, 1), repeats every batch
    ilo = ILO.from_system(model, K)
    kf = KalmanFilter.from_system(model, K)

    def run_batch(v):
        xh, xk, ye, yk = ilo.init(), kf.init(), [], []
        for t in range(1, N + 1):
            xh = ilo.update(xh, u[t - 1], y[t], v[t - 1])
            xk = kf.update(xk, u[t - 1], y[t])
            ye.append(ilo.output_error(xh, y[t]))
            yk.append(y[t] - model.C @ xk)
        return jnp.stack(ye), jnp.stack(yk)

    v = ilo.init_memory(N)
    errs = []
    for _ in range(2 * N):
        ye, ye_kf = run_batch(v)
        errs.append(float(jnp.max(jnp.abs(ye))))
        v = ilo.update_memory(v, ye)
    assert float(jnp.max(jnp.abs(ye_kf))) > 1e-2  # the plain filter keeps an early-t error
    assert errs[0] > 1e-2
    assert errs[-1] < 1e-9
    # explicit check of (4.33) on the last update
    v2 = ilo.update_memory(v, ye)
    np.testing.assert_allclose(v2, np.asarray(v) - np.asarray(ye) @ np.asarray(ilo.L).T, atol=1e-14)


def test_ilo_iteration_map_4_38_and_deadbeat():
    # Same input and measurements every batch (plant ≠ model): the ILO's errors obey
    # y^e_k = (I − GᵉL) y^e_{k−1} (4.38) with Gᵉ of (4.36) built here from powers of
    # Aᵉ = A − KCA, and with L = Cᵀ(CCᵀ)⁻¹ (CL = I, (4.39) strictly lower triangular)
    # the first k samples are zero after k updates (dead-beat along the batches).
    model, K = _ilo_setup()
    A, C = np.asarray(model.A), np.asarray(model.C)
    Ap, Bp, Cp = np.array([[0.9, 0.1], [0.0, 0.5]]), np.array([[0.3], [1.2]]), np.array([[0.8, 0.5]])
    N = 8
    u = np.cos(np.arange(N) / 2.0)[:, None]
    y, x = [np.zeros(1)], np.array([1.0, 0.5])
    for t in range(N):
        x = Ap @ x + Bp @ u[t]
        y.append(Cp @ x)
    ilo = ILO.from_system(model, K)
    L = np.asarray(ilo.L)
    Ae = A - K @ C @ A
    GeL = np.zeros((N, N))
    for i in range(N):
        for j in range(i + 1):
            GeL[i, j] = (C @ np.linalg.matrix_power(Ae, i - j) @ L).item()
    M = np.eye(N) - GeL
    assert np.allclose(np.diag(M), 0.0, atol=1e-14)

    v, prev = ilo.init_memory(N), None
    for k in range(1, N + 2):
        xh, ye = ilo.init(), []
        for t in range(1, N + 1):
            xh = ilo.update(xh, u[t - 1], y[t], v[t - 1])
            ye.append(float(ilo.output_error(xh, y[t])[0]))
        ye = np.array(ye)
        if prev is not None:
            np.testing.assert_allclose(ye, M @ prev, atol=1e-12)
            np.testing.assert_allclose(ye[: k - 1], 0.0, atol=1e-12)
        else:
            assert np.min(np.abs(ye)) > 1e-3
        prev = ye
        v = ilo.update_memory(v, ye[:, None])
    np.testing.assert_allclose(prev, 0.0, atol=1e-12)


def test_ilo_batch_pass_step_and_learn_match_explicit_loop():
    # The pieces the ILMPC runner uses: ILO.step (x̂(0|−1) = 0 and no correction at t = 0),
    # ILO.estimate_batch (a whole batch) and ILO.learn ((4.33) from y and x̂), with a
    # measured disturbance, against (4.31)/(4.33) written out; KalmanFilter.step likewise.
    model, K = _ilo_setup()
    A, B, C = (np.asarray(m) for m in (model.A, model.B, model.C))
    Bd = np.array([[0.3], [-0.2]])
    ilo = ILO(A, B, C, K, Bd=Bd)
    kf = KalmanFilter(A, B, C, K, Bd)
    rng = np.random.default_rng(8)
    N = 7
    y, u, v, d = (rng.normal(size=s) for s in ((N + 1, 1), (N, 1), (N, 2), (N + 1, 1)))
    x, xs, xk, xks = np.zeros(2), [], np.zeros(2), []
    for t in range(N + 1):
        pred = np.zeros(2) if t == 0 else A @ x + B @ u[t - 1] + Bd @ d[t - 1]
        x = pred + K @ (y[t] - C @ pred) - (np.zeros(2) if t == 0 else v[t - 1])
        xs.append(x)
        predk = np.zeros(2) if t == 0 else A @ xk + B @ u[t - 1] + Bd @ d[t - 1]
        xk = predk + K @ (y[t] - C @ predk)
        xks.append(xk)
    xs, xks = np.array(xs), np.array(xks)
    xb = np.asarray(ilo.estimate_batch(jnp.asarray(y), jnp.asarray(u), jnp.asarray(v), jnp.asarray(d)))
    np.testing.assert_allclose(xb, xs, atol=1e-13)
    for t in (0, 3):
        tm = max(t - 1, 0)
        np.testing.assert_allclose(ilo.step(t, xs[tm], u[tm], y[t], v[tm], d[tm]), xs[t], atol=1e-13)
        np.testing.assert_allclose(kf.step(t, xks[tm], u[tm], y[t], d[tm]), xks[t], atol=1e-13)
    L = np.asarray(ilo.L)
    v_next = v - (y[1:] - xs[1:] @ C.T) @ L.T
    np.testing.assert_allclose(ilo.learn(jnp.asarray(v), jnp.asarray(y), jnp.asarray(xb)), v_next,
                               atol=1e-13)
