"""Tests for jilmpc.systems against scipy.signal / python-control and closed forms."""

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.signal

import jilmpc.systems
from jilmpc.systems import (
    StateSpace,
    c2d,
    incremental,
    incremental_observable,
    is_controllable,
    is_observable,
    linearize,
    markov,
    markov_parameters,
    minimal_realization,
    observable_form,
    polymul,
    tf2ss,
    van_loan,
    velocity,
    velocity_observable,
)
from jilmpc.systems import forms as sys_forms
from jilmpc.systems import impulse as sys_markov
from jilmpc.systems import linearization as sys_linearize
from jilmpc.systems import statespace as sys_statespace
from jilmpc.systems import transfer as sys_transfer

from helpers import random_stable


def _ref_markov_siso(num, den, dt, n):
    """C_d A_d^i B_d, i = 0..n-1, from scipy's own ZOH of the transfer function."""
    numd, dend, _ = scipy.signal.cont2discrete((num, den), dt, method="zoh")
    numd = np.atleast_1d(np.squeeze(numd))
    imp = np.zeros(n + 1)
    imp[0] = 1.0
    h = scipy.signal.lfilter(numd, dend, imp)
    return h[1:]  # h[0] = D = 0


def _random_stable_tf(rng, order):
    poles = []
    while len(poles) < order:
        if order - len(poles) >= 2 and rng.random() < 0.4:
            re, im = -rng.uniform(0.1, 2.0), rng.uniform(0.1, 2.0)
            poles += [re + 1j * im, re - 1j * im]
        else:
            poles.append(-rng.uniform(0.05, 3.0))
    den = np.real(np.poly(poles)) * rng.uniform(0.5, 5.0)
    num = rng.normal(size=rng.integers(1, order + 1))
    return num, den


# --- StateSpace ------------------------------------------------------------------


def test_statespace_shapes_and_vectors():
    sys = StateSpace([[-0.8, -0.2], [1.0, 0.0]], [0.5, 1.0], [1.0, 0.5])  # (1.19)
    assert (sys.n_x, sys.n_u, sys.n_y, sys.n_d) == (2, 1, 1, 0)
    assert sys.B.shape == (2, 1) and sys.C.shape == (1, 2) and sys.Bd.shape == (2, 0)
    assert sys.A.dtype == jnp.float64 and sys.dt == 1.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(A=np.ones((2, 3)), B=np.ones((2, 1)), C=np.ones((1, 2))), "A must be square"),
        (dict(A=np.eye(2), B=np.ones((3, 1)), C=np.ones((1, 2))), "B must have rows = 2"),
        (dict(A=np.eye(2), B=np.ones((2, 1)), C=np.ones((1, 3))), "C must have columns = 2"),
        (dict(A=np.eye(2), B=np.ones((2, 1)), C=np.ones((1, 2)), Bd=np.ones((3, 1))), "Bd must have rows"),
        (dict(A=[[np.nan]], B=[[1.0]], C=[[1.0]]), "A contains NaN"),
        (dict(A=[[1.0]], B=[[np.inf]], C=[[1.0]]), "B contains NaN"),
        (dict(A=[[1.0]], B=[[1.0]], C=[[1.0]], dt=-1.0), "dt must be finite and > 0"),
    ],
)
def test_statespace_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        StateSpace(**kwargs)


def test_statespace_is_pytree_and_jittable():
    sys = StateSpace(np.diag([0.5, 0.2]), np.ones((2, 1)), np.ones((1, 2)), dt=0.25)
    leaves = jax.tree_util.tree_leaves(sys)
    assert len(leaves) == 4  # dt static
    out = jax.jit(lambda s: s.C @ s.A @ s.B)(sys)
    np.testing.assert_allclose(out, [[0.7]], rtol=0, atol=1e-15)
    batched = jax.vmap(lambda a: StateSpace(a, sys.B, sys.C, dt=0.25).A.sum())(jnp.stack([sys.A, 2 * sys.A]))
    np.testing.assert_allclose(batched, [0.7, 1.4], atol=1e-15)


# --- c2d / tf2ss -----------------------------------------------------------------


def test_c2d_matches_scipy():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3, 3)) - 2 * np.eye(3)
    B = rng.normal(size=(3, 2))
    C = rng.normal(size=(2, 3))
    Bd = rng.normal(size=(3, 1))
    sys = c2d(A, B, C, 0.3, Bd=Bd)
    Ad, BBd, *_ = scipy.signal.cont2discrete((A, np.hstack([B, Bd]), C, np.zeros((2, 3))), 0.3, "zoh")
    # tolerance: both are expm of the same block matrix; rounding only.
    np.testing.assert_allclose(sys.A, Ad, atol=1e-13)
    np.testing.assert_allclose(sys.B, BBd[:, :2], atol=1e-13)
    np.testing.assert_allclose(sys.Bd, BBd[:, 2:], atol=1e-13)
    np.testing.assert_allclose(sys.C, C, atol=0)


def test_c2d_first_order_closed_form():
    sys = c2d([[-2.0]], [[3.0]], [[1.0]], 0.5)
    np.testing.assert_allclose(sys.A, [[np.exp(-1.0)]], rtol=1e-14)
    np.testing.assert_allclose(sys.B, [[1.5 * (1 - np.exp(-1.0))]], rtol=1e-14)


def test_tf2ss_random_siso_markov_vs_scipy_and_control():
    rng = np.random.default_rng(1)
    for _ in range(12):
        order = int(rng.integers(1, 5))
        num, den = _random_stable_tf(rng, order)
        dt = float(rng.uniform(0.1, 1.0))
        sys = tf2ss(num.tolist(), den.tolist(), dt)
        assert sys.n_x == order
        M = np.asarray(markov_parameters(sys, 30))[:, 0, 0]
        ref = _ref_markov_siso(num, den, dt, 30)
        # tolerance 1e-12 (relative to the largest Markov parameter): same ZOH, rounding only
        scale = max(1.0, np.max(np.abs(ref)))
        np.testing.assert_allclose(M, ref, rtol=0, atol=1e-12 * scale)
        sd = control.c2d(control.tf(num, den), dt, method="zoh")
        ss = control.ss(sd)
        h = [(ss.C @ np.linalg.matrix_power(ss.A, i) @ ss.B).item() for i in range(30)]
        np.testing.assert_allclose(M, h, rtol=0, atol=1e-12 * scale)


def test_tf2ss_product_denominator():
    # 0.8/((5s+1)(3s+1)) of (2.64): second order, gain 0.8, poles e^{-dt/5}, e^{-dt/3}
    den = polymul([5, 1], [3, 1])
    assert den == [15.0, 8.0, 1.0]
    sys = tf2ss([0.8], den, dt=0.25)
    assert sys.n_x == 2
    eig = np.sort(np.linalg.eigvals(np.asarray(sys.A)).real)
    np.testing.assert_allclose(eig, np.sort(np.exp(-0.25 / np.array([5.0, 3.0]))), rtol=1e-13)
    dc = np.asarray(sys.C @ jnp.linalg.solve(jnp.eye(2) - sys.A, sys.B))
    np.testing.assert_allclose(dc, [[0.8]], rtol=1e-12)
    M = np.asarray(markov_parameters(sys, 40))[:, 0, 0]
    np.testing.assert_allclose(M, _ref_markov_siso([0.8], den, 0.25, 40), atol=1e-13)


def test_tf2ss_mimo_thesis_269_with_disturbance():
    num = [[[1.9], [1.4], [3.0]], [[1.2], [2.3], [3.0]]]
    den = [[[240, 31, 1], [130, 23, 1], [200, 30, 1]], [[180, 28, 1], [96, 20, 1], [200, 30, 1]]]
    sys = tf2ss(num, den, dt=1.0, n_d=1)
    assert (sys.n_u, sys.n_y, sys.n_d) == (2, 2, 1)
    # McMillan degree: poles 1/15, 1/16, 1/13, 1/18, 1/12, 1/8, 1/20 once, 1/10 with a rank-2 residue
    assert sys.n_x == 9
    M = np.asarray(markov_parameters(sys, 60))
    Md = np.asarray(markov_parameters(sys, 60, disturbance=True))
    for i in range(2):
        for j in range(3):
            ref = _ref_markov_siso(num[i][j], den[i][j], 1.0, 60)
            got = M[:, i, j] if j < 2 else Md[:, i, 0]
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    # without minimisation: one 2-state block per entry
    assert tf2ss(num, den, dt=1.0, n_d=1, minimal=False).n_x == 12


def test_tf2ss_random_mimo_markov():
    rng = np.random.default_rng(2)
    n_y, n_u, dt = 2, 3, 0.4
    nums, dens = [], []
    for _ in range(n_y):
        nr, dr = [], []
        for _ in range(n_u):
            nn, dd = _random_stable_tf(rng, int(rng.integers(1, 4)))
            nr.append(nn.tolist())
            dr.append(dd.tolist())
        nums.append(nr)
        dens.append(dr)
    sys = tf2ss(nums, dens, dt)
    M = np.asarray(markov_parameters(sys, 40))
    for i in range(n_y):
        for j in range(n_u):
            ref = _ref_markov_siso(nums[i][j], dens[i][j], dt, 40)
            np.testing.assert_allclose(M[:, i, j], ref, rtol=0, atol=1e-12 * max(1, np.abs(ref).max()))


def test_tf2ss_zero_entry_and_errors():
    sys = tf2ss([[[1.0], [0.0]]], [[[2.0, 1.0], [1.0]]], dt=1.0)
    assert sys.n_x == 1 and sys.n_u == 2
    np.testing.assert_allclose(np.asarray(sys.B)[:, 1], 0.0, atol=1e-15)
    with pytest.raises(ValueError, match="not strictly proper"):
        tf2ss([1.0, 0.0], [1.0, 1.0], dt=1.0)
    with pytest.raises(ValueError, match="same number of rows"):
        tf2ss([[[1.0]], [[1.0]]], [[[1.0, 1.0]]], dt=1.0)
    with pytest.raises(ValueError, match="n_d"):
        tf2ss([1.0], [1.0, 1.0], dt=1.0, n_d=1)
    with pytest.raises(ValueError, match="dt"):
        tf2ss([1.0], [1.0, 1.0], dt=0.0)


# --- augmented forms and observability ---------------------------------------------


def _random_system(rng, n_x, n_u, n_y, n_d=0):
    """helpers.random_stable (ρ(A) = 0.9) as a StateSpace, with a random Bd when n_d > 0."""
    A, B, C = random_stable(rng, n_x, n_u, n_y, rho=0.9)
    Bd = rng.normal(size=(n_x, n_d)) if n_d else None
    return StateSpace(A, B, C, Bd=Bd)


def _simulate(sys, u, d=None, x0=None):
    A, B, C, Bd = (np.asarray(M) for M in (sys.A, sys.B, sys.C, sys.Bd))
    x = np.zeros(sys.n_x) if x0 is None else x0
    ys = []
    for t in range(u.shape[0]):
        ys.append(C @ x)
        x = A @ x + B @ u[t] + (Bd @ d[t] if d is not None else 0.0)
    ys.append(C @ x)
    return np.array(ys)


def test_incremental_and_velocity_reproduce_outputs():
    rng = np.random.default_rng(3)
    sys = _random_system(rng, 3, 2, 2, n_d=1)
    T = 15
    u = rng.normal(size=(T, 2))
    d = rng.normal(size=(T, 1))
    y = _simulate(sys, u, d)
    du = np.diff(np.vstack([np.zeros((1, 2)), u]), axis=0)  # u(-1) = 0
    dd = np.diff(np.vstack([np.zeros((1, 1)), d]), axis=0)
    inc = incremental(sys)
    assert (inc.n_x, inc.n_u, inc.n_y, inc.n_d) == (5, 2, 2, 1)
    np.testing.assert_allclose(_simulate(inc, du, d), y, atol=1e-12)
    vel = velocity(sys)
    assert (vel.n_x, vel.n_u, vel.n_y, vel.n_d) == (5, 2, 2, 1)
    # velocity form: state [δx(t); y(t)], from rest; input δu and δd
    np.testing.assert_allclose(_simulate(vel, du, dd), y, atol=1e-12)
    np.testing.assert_array_equal(inc.A[:3, 3:], sys.B)
    np.testing.assert_allclose(vel.A[3:, :3], sys.C @ sys.A, rtol=0, atol=1e-15)


def _hautus_observable(A, C):
    n = A.shape[0]
    for lam in np.linalg.eigvals(A):
        M = np.vstack([A - lam * np.eye(n), C])
        if np.linalg.matrix_rank(M, tol=1e-9) < n:
            return False
    return True


def test_prop_2_1_and_2_2_agree_with_direct_tests():
    rng = np.random.default_rng(4)
    for n_x, n_u, n_y in [(3, 1, 1), (3, 2, 2), (4, 1, 2), (3, 2, 1), (2, 3, 1)]:
        for _ in range(3):
            sys = _random_system(rng, n_x, n_u, n_y)
            inc, vel = incremental(sys), velocity(sys)
            direct_inc = _hautus_observable(np.asarray(inc.A), np.asarray(inc.C))
            assert incremental_observable(sys) == direct_inc == is_observable(inc.A, inc.C)
            assert velocity_observable(sys) == _hautus_observable(np.asarray(vel.A), np.asarray(vel.C))
            assert velocity_observable(sys) == is_observable(vel.A, vel.C)
            # Remark 2.1: n_u > n_y loses observability of (2.2); velocity form keeps it
            if n_u > n_y:
                assert not incremental_observable(sys)
                assert velocity_observable(sys)
            else:
                assert incremental_observable(sys)


def test_remark_2_1_rank_deficient_B_and_zero_at_one():
    # B without full column rank: (2.2) unobservable although n_u = n_y
    A = np.diag([0.5, 0.3])
    C = np.eye(2)
    sys = StateSpace(A, np.array([[1.0, 2.0], [1.0, 2.0]]), C)
    assert is_observable(A, C)
    assert not incremental_observable(sys)
    assert velocity_observable(sys)
    # transmission zero at z = 1: [[A − I, B], [C, 0]] rank-deficient
    sys2 = StateSpace([[0.5, 0.0], [0.0, 0.2]], [[1.0], [-1.0]], [[0.5, 0.8]])
    # G(1) = C (I − A)^{-1} B = 0.5·2 − 0.8·1.25 = 0
    assert not incremental_observable(sys2)
    assert not _hautus_observable(np.asarray(incremental(sys2).A), np.asarray(incremental(sys2).C))
    # unobservable base system: both forms unobservable
    sys3 = StateSpace(np.diag([0.5, 0.3]), [[1.0], [1.0]], [[1.0, 0.0]])
    assert not velocity_observable(sys3) and not incremental_observable(sys3)


def test_is_controllable_close_poles():
    # discrete poles very close to 1 (dt/τ small): a plain ctrb matrix is ill-conditioned
    sys = tf2ss([[[1.0], [1.0]]], [[polymul([100, 1], [90, 1], [80, 1]), polymul([70, 1], [60, 1])]], dt=0.05)
    assert sys.n_x == 5
    assert is_controllable(sys.A, sys.B) and is_observable(sys.A, sys.C)
    # the False case among the same close poles: a sixth state at one of the existing poles
    # that the input does not reach (and the output does not see), mixed by a random
    # similarity T so that no row or column of B or C is zero
    A, B, C = (np.asarray(M) for M in (sys.A, sys.B, sys.C))
    pole = np.real(np.linalg.eigvals(A))[0]
    T = np.random.default_rng(0).normal(size=(6, 6)) + 3 * np.eye(6)
    A6 = T @ scipy.linalg.block_diag(A, pole) @ np.linalg.inv(T)
    B6, C6 = T @ np.vstack([B, np.zeros((1, 2))]), np.hstack([C, np.zeros((1, 1))]) @ np.linalg.inv(T)
    assert np.min(np.abs(B6)) > 1e-6 and np.min(np.abs(C6)) > 1e-9
    assert not is_controllable(A6, B6) and not is_observable(A6, C6)


# --- minimal realisation -------------------------------------------------------------


def test_minimal_realization_removes_states_keeps_markov():
    rng = np.random.default_rng(5)
    base = _random_system(rng, 3, 2, 2, n_d=1)
    # add an uncontrollable state and an unobservable one
    A = scipy.linalg.block_diag(np.asarray(base.A), 0.4, -0.3)
    B = np.vstack([np.asarray(base.B), np.zeros((1, 2)), rng.normal(size=(1, 2))])
    Bd = np.vstack([np.asarray(base.Bd), np.zeros((1, 1)), rng.normal(size=(1, 1))])
    C = np.hstack([np.asarray(base.C), rng.normal(size=(2, 1)), np.zeros((2, 1))])
    T = rng.normal(size=(5, 5))  # hide the structure with a similarity transform
    Ti = np.linalg.inv(T)
    big = StateSpace(T @ A @ Ti, T @ B, C @ Ti, Bd=T @ Bd)
    red = minimal_realization(big)
    assert red.n_x == 3 and red.n_d == 1
    np.testing.assert_allclose(markov_parameters(red, 20), markov_parameters(base, 20), atol=1e-11)
    np.testing.assert_allclose(markov_parameters(red, 20, disturbance=True),
                               markov_parameters(base, 20, disturbance=True), atol=1e-11)
    # already minimal: unchanged size
    assert minimal_realization(base).n_x == 3


# --- linearize / markov ----------------------------------------------------------------


def test_linearize_matches_analytic_jacobian():
    # reactor-like: dx1 = -k1(T) x1, dx2 = k1 x1 - k2(T) x2, T = u
    def f(x, u):
        k1 = 4e3 * jnp.exp(-2500.0 / u[0])
        k2 = 6.2e5 * jnp.exp(-5000.0 / u[0])
        return jnp.stack([-k1 * x[0] ** 2, k1 * x[0] ** 2 - k2 * x[1]])

    x_s, u_s = jnp.array([0.6, 0.3]), jnp.array([340.0])
    A_c, B_c = linearize(f, x_s, u_s)
    T = 340.0
    k1, k2 = 4e3 * np.exp(-2500.0 / T), 6.2e5 * np.exp(-5000.0 / T)
    dk1, dk2 = k1 * 2500.0 / T**2, k2 * 5000.0 / T**2
    A_ref = np.array([[-2 * k1 * 0.6, 0.0], [2 * k1 * 0.6, -k2]])
    B_ref = np.array([[-dk1 * 0.36], [dk1 * 0.36 - dk2 * 0.3]])
    np.testing.assert_allclose(A_c, A_ref, rtol=1e-13)
    np.testing.assert_allclose(B_c, B_ref, rtol=1e-12)
    with pytest.raises(ValueError, match="must return shape"):
        linearize(lambda x, u: x[:1], x_s, u_s)


def test_markov_parameters_explicit_powers():
    rng = np.random.default_rng(6)
    sys = _random_system(rng, 3, 2, 2)
    M = np.asarray(markov_parameters(sys, 6))
    A, B, C = (np.asarray(X) for X in (sys.A, sys.B, sys.C))
    for i in range(6):
        np.testing.assert_allclose(M[i], C @ np.linalg.matrix_power(A, i) @ B, atol=1e-14)


def test_markov_raw_arrays_explicit_loop_and_traced():
    rng = np.random.default_rng(16)
    A = 0.5 * rng.normal(size=(4, 4))
    B = rng.normal(size=(4, 3))
    C = rng.normal(size=(2, 4))
    M = np.asarray(markov(A, B, C, 7))
    assert M.shape == (7, 2, 3)
    X = B.copy()
    for i in range(7):
        np.testing.assert_allclose(M[i], C @ X, atol=1e-13)
        X = A @ X
    # traceable in the matrices; markov_parameters is markov of (A, B or Bd, C)
    Mj = jax.jit(lambda a, b, c: markov(a, b, c, 7))(A, B, C)
    np.testing.assert_allclose(Mj, M, atol=1e-14)
    sys = StateSpace(A, B, C, Bd=B[:, :1])
    np.testing.assert_array_equal(markov_parameters(sys, 7), markov(sys.A, sys.B, sys.C, 7))
    np.testing.assert_array_equal(markov_parameters(sys, 7, disturbance=True),
                                  markov(sys.A, sys.Bd, sys.C, 7))
    with pytest.raises(ValueError, match="n must be a positive int"):
        markov(A, B, C, 0)


def test_c2d_and_lifted_are_differentiable():
    # d/da of the ZOH gain b_d = (e^{a dt} − 1)/a · b at a = −1, dt = 0.5 (closed form)
    from jilmpc.lifted import lifted

    def bd(a):
        return c2d(jnp.reshape(a, (1, 1)), [[2.0]], [[1.0]], 0.5).B[0, 0]

    a, dt = -1.0, 0.5
    exact = 2.0 * (dt * np.exp(a * dt) * a - (np.exp(a * dt) - 1.0)) / a**2
    np.testing.assert_allclose(jax.grad(bd)(a), exact, rtol=1e-10)
    # gradient of a lifted-matrix entry w.r.t. A: d(C A² B)/dA = Cᵀ (A B)ᵀ + (Cᵀ C A ... ) by FD
    sys = StateSpace([[0.5, 0.1], [0.0, 0.3]], [[1.0], [0.5]], [[1.0, -1.0]])
    f = lambda A: lifted(StateSpace(A, sys.B, sys.C), 4)[0][3, 1]  # noqa: E731  C A² B
    g = np.asarray(jax.grad(f)(sys.A))
    h = 1e-6
    fd = np.zeros((2, 2))
    for i in range(2):
        for j in range(2):
            E = np.zeros((2, 2))
            E[i, j] = h
            fd[i, j] = (f(sys.A + E) - f(sys.A - E)) / (2 * h)
    np.testing.assert_allclose(g, fd, atol=1e-8)


def test_van_loan_closed_form_and_quadrature():
    # scalar: ∫₀^dt e^{2aτ} q dτ = q (e^{2 a dt} − 1) / (2a)
    a, q, dt = -0.7, 2.5, 0.3
    np.testing.assert_allclose(van_loan([[a]], [[q]], dt), [[q * np.expm1(2 * a * dt) / (2 * a)]],
                               rtol=1e-13)
    # matrix: trapezoidal quadrature of scipy.linalg.expm(A τ) Q expm(A τ)ᵀ
    rng = np.random.default_rng(21)
    A = rng.normal(size=(3, 3)) - 2 * np.eye(3)
    X = rng.normal(size=(3, 3))
    Q = X @ X.T
    taus = np.linspace(0.0, 0.5, 2001)
    vals = np.stack([scipy.linalg.expm(A * t) @ Q @ scipy.linalg.expm(A * t).T for t in taus])
    ref = np.trapezoid(vals, taus, axis=0) if hasattr(np, "trapezoid") else np.trapz(vals, taus, axis=0)
    Qd = np.asarray(van_loan(A, Q, 0.5))
    np.testing.assert_allclose(Qd, ref, rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(Qd, Qd.T)
    # the discrete covariance recursion: Q_d(2 dt) = Φ Q_d(dt) Φᵀ + Q_d(dt), Φ = e^{A dt}
    Phi = scipy.linalg.expm(A * 0.25)
    Q1 = np.asarray(van_loan(A, Q, 0.25))
    np.testing.assert_allclose(Qd, Phi @ Q1 @ Phi.T + Q1, rtol=1e-11, atol=1e-13)
    with pytest.raises(ValueError, match="Qc must be"):
        van_loan(A, np.eye(2), 0.5)
    with pytest.raises(ValueError, match="dt must be"):
        van_loan(A, Q, 0.0)


def test_observable_form_same_markov_parameters():
    rng = np.random.default_rng(22)
    sys = _random_system(rng, 3, 1, 1)
    obs = observable_form(sys)
    np.testing.assert_array_equal(obs.C, [[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(markov_parameters(obs, 12), markov_parameters(sys, 12), atol=1e-12)
    # A in observable companion form: first column −a (the characteristic polynomial)
    np.testing.assert_allclose(np.asarray(obs.A)[:, 0], -np.poly(np.asarray(sys.A))[1:], atol=1e-13)
    np.testing.assert_array_equal(np.asarray(obs.A)[:-1, 1:], np.eye(2))
    with pytest.raises(ValueError, match="SISO"):
        observable_form(_random_system(rng, 3, 2, 1))


def test_systems_package_reexports():
    """Every public name of the systems modules is re-exported by the package, from its module."""
    names = set()
    for mod in (sys_forms, sys_linearize, sys_markov, sys_statespace, sys_transfer):
        names |= set(mod.__all__)
        for name in mod.__all__:
            assert getattr(jilmpc.systems, name) is getattr(mod, name)
    assert {"StateSpace", "c2d", "tf2ss", "polymul", "incremental", "velocity", "is_observable",
            "is_controllable", "incremental_observable", "velocity_observable",
            "minimal_realization", "linearize", "markov_parameters", "markov", "van_loan",
            "observable_form"} <= names
