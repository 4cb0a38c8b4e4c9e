"""Point-to-point control (Chapter 4): the converged error e* (4.68), the open-loop
PTP ILC baseline of ref. [16], and the PTP ILMPC in closed loop (points at every time
= full reference, ILO y^e → 0, simulated error = e*, Theorem 4.3).

References are independent: an explicit lifted iteration of the unconstrained PTP
ILMPC law (4.57)–(4.61) written here with the thesis's incremental matrices, NumPy
normal equations, and OSQP for the constrained ILC update.
"""

import importlib.metadata

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jilmpc as jl
from jilmpc.analysis import ptp_converged_error, ptp_converged_error_lifted
from jilmpc.controllers import ptp_ilc
from jilmpc.lifted import parse_points
from jilmpc.plants import open_loop
from jilmpc.simulate import run_batch
from jilmpc.systems import StateSpace, polymul, tf2ss
from jilmpc_experiments._ch4_common import POINTS, siso

from helpers import abc, augment, difference_np, extraction_np, lifted_np, model_pair, osqp_solve


def _points(rng, n_y, N, n_per):
    pts = []
    for _ in range(n_y):
        ts = np.sort(rng.choice(np.arange(2, N + 1), size=n_per, replace=False))
        pts.append([(int(t), float(v)) for t, v in zip(ts, rng.uniform(-2, 2, n_per), strict=True)])
    return pts


def _thesis_iteration(plant, model, points, N, Q, S, R, P, n_iter):
    """Explicit lifted iteration of the unconstrained PTP ILMPC at t = 0, p = m = N.

    (4.57)-(4.58) with P kept: H = I_Lᵀ G̃ᵀ Q̃ G̃ I_L + S + I_Lᵀ R I_L + P,
    Δu_k = H⁻¹(I_Lᵀ G̃ᵀ Q̃ ẽ_{k−1} − S u_{k−1} − I_Lᵀ R I_L u_{k−1}), G̃ = Z G of the
    incremental model (δu → y); the plant output ỹ = Z G_p I_L u (x(0) = 0).
    """
    n_u, n_y = model.n_u, model.n_y
    times = [[t for t, _ in p] for p in points]
    Z = extraction_np(times, n_y, N)
    r = np.zeros(N * n_y)
    for i, p in enumerate(points):
        for t, v in p:
            r[(t - 1) * n_y + i] = v
    rt = Z @ r
    Gm = Z @ lifted_np(StateSpace(*augment(*abc(model))), N)[0]
    Gp = Z @ lifted_np(StateSpace(*augment(*abc(plant))), N)[0]
    IL = difference_np(N, n_u)
    Qm = Q * np.eye(rt.shape[0])
    Sm, Rm, Pm = (w * np.eye(N * n_u) for w in (S, R, P))
    H = IL.T @ Gm.T @ Qm @ Gm @ IL + Sm + IL.T @ Rm @ IL + Pm
    u = np.zeros(N * n_u)
    errs = []
    for _ in range(n_iter):
        e = rt - Gp @ IL @ u
        errs.append(np.max(np.abs(e)))
        u = u + np.linalg.solve(H, IL.T @ Gm.T @ Qm @ e - Sm @ u - IL.T @ Rm @ IL @ u)
    return rt - Gp @ IL @ u, np.array(errs)


@pytest.mark.parametrize("seed,n_x,n_u,n_y", [(0, 3, 1, 1), (1, 4, 2, 2), (2, 3, 2, 2)])
def test_converged_error_matches_explicit_iteration(seed, n_x, n_u, n_y):
    # 1e-8: the iteration contracts geometrically; 3000 sweeps leave < 1e-12.
    N = 12
    plant, model = model_pair(seed, n_x, n_u, n_y)
    pts = _points(np.random.default_rng(seed + 10), n_y, N, 3)
    S, R, P = 1e-2, 5e-2, 1e-2
    e_it, errs = _thesis_iteration(plant, model, pts, N, 1.0, S, R, P, 3000)
    e_star = np.asarray(ptp_converged_error(plant, model, pts, N=N, Q=1.0, S=S, R=R))
    assert np.all(np.isfinite(errs)) and abs(errs[-1] - errs[-2]) < 1e-13  # at its fixed point
    np.testing.assert_allclose(e_star, e_it, atol=1e-8)
    assert np.max(np.abs(e_star)) > 1e-4  # S, R > 0 leave an offset (Theorem 4.4)


@pytest.mark.parametrize("seed,n_u,n_y", [(3, 1, 1), (4, 2, 2)])
def test_converged_error_zero_without_S_R(seed, n_u, n_y):
    """Theorem 4.3: S = R = 0 ⇒ ẽ* = 0 (for any P, model mismatch included)."""
    N = 10
    plant, model = model_pair(seed, 3, n_u, n_y, mismatch=0.3)
    pts = _points(np.random.default_rng(seed), n_y, N, 3)
    e_star = np.asarray(ptp_converged_error(plant, model, pts, N=N))
    np.testing.assert_allclose(e_star, 0.0, atol=1e-10)
    e_it, errs = _thesis_iteration(plant, model, pts, N, 1.0, 0.0, 0.0, 1e-2, 2000)
    assert errs[0] > 0.1                                   # the points start far from reached
    np.testing.assert_allclose(e_it, 0.0, atol=1e-8)       # the explicit iteration agrees


def test_converged_error_free_response_and_u_prev():
    """x0 ≠ 0 and u(−1) ≠ 0: ẽ* equals the fixed point of the explicit law with both."""
    N = 8
    plant, model = model_pair(7, 2, 1, 1)
    pts = [[(3, 1.0), (8, -0.5)]]
    x0, up = np.array([0.4, -0.2]), np.array([0.3])
    S, R = 0.05, 0.1
    Gp, Fp = lifted_np(plant, N)
    Gm = lifted_np(model, N)[0]
    rp = parse_points(pts, 1, N)
    rows, rt = rp.rows, rp.r_tilde
    IL = np.asarray(difference_np(N, 1))
    Ia = np.zeros(N)
    Ia[0] = 1.0
    H = Gm[rows].T @ Gm[rows] + S * np.eye(N) + R * IL.T @ IL + 0.1 * np.eye(N)
    u = np.zeros(N)
    for _ in range(4000):
        e = rt - (Gp @ u + Fp @ x0)[rows]
        du = np.linalg.solve(H, Gm[rows].T @ e - S * u - R * IL.T @ (IL @ u - Ia * up[0]))
        u = u + du
    e_star, u_inf = ptp_converged_error(plant, model, pts, N=N, S=S, R=R, x0=x0, u_prev=up,
                                        return_input=True)
    np.testing.assert_allclose(np.asarray(e_star), e, atol=1e-9)
    np.testing.assert_allclose(np.asarray(u_inf)[:, 0], u, atol=1e-8)


def test_converged_error_is_differentiable_and_validates():

    N = 6
    plant, model = model_pair(5, 2, 1, 1)
    Gp, Gm = lifted_np(plant, N)[0], lifted_np(model, N)[0]
    rows = np.array([2, 5])
    rt = jnp.array([1.0, -1.0])

    def f(s):
        e = ptp_converged_error_lifted(Gp, Gm, rows, rt, jnp.eye(2), s * jnp.eye(N),
                                       0.01 * jnp.eye(N))
        return jnp.sum(e**2)

    g = jax.grad(f)(0.1)
    fd = (f(0.1 + 1e-6) - f(0.1 - 1e-6)) / 2e-6
    np.testing.assert_allclose(g, fd, rtol=1e-5)
    with pytest.raises(ValueError, match="outside"):
        ptp_converged_error(plant, model, [[(7, 1.0)]], N=N)
    with pytest.raises(ValueError, match="twice"):
        ptp_converged_error(plant, model, [[(2, 1.0), (2, 0.0)]], N=N)


# --- open-loop PTP ILC (ref. [16]) ------------------------------------------------------


def test_ptp_ilc_update_and_fixed_point():
    """Unconstrained update = normal equations; its limit = e* of (4.68) with R = 0."""
    N = 10
    plant, model = model_pair(11, 3, 2, 2)
    pts = _points(np.random.default_rng(1), 2, N, 2)
    S, P = 1e-2, 1e-2
    ilc = ptp_ilc(model, pts, N=N, Q=1.0, S=S, P=P)
    Gp = lifted_np(plant, N)[0]
    Gm = lifted_np(model, N)[0]
    rp = parse_points(pts, 2, N)
    rows, rt = rp.rows, rp.r_tilde
    state = ilc.init()
    update = jax.jit(type(ilc).update)  # the design is a pytree argument: no recompiles
    u_ref = np.zeros(N * 2)
    for _ in range(400):
        y = Gp @ np.asarray(state.u).reshape(-1)
        e = rt - y[rows]
        u_ref = u_ref + np.linalg.solve(Gm[rows].T @ Gm[rows] + (S + P) * np.eye(2 * N),
                                        Gm[rows].T @ e - S * u_ref)
        state = update(ilc, state, jnp.asarray(y.reshape(N, 2)))
        np.testing.assert_allclose(np.asarray(state.u).reshape(-1), u_ref, atol=1e-9)
    e_star = np.asarray(ptp_converged_error(plant, model, pts, N=N, S=S, R=0.0))
    np.testing.assert_allclose(rt - (Gp @ u_ref)[rows], e_star, atol=1e-8)
    assert int(state.k) == 400


def _point_rows(points, n_y):
    """0-based lifted rows (t−1)·n_y + i of the points and their values, time-major."""
    entries = sorted(((t - 1) * n_y + i, v) for i, p in enumerate(points) for t, v in p)
    return np.array([r for r, _ in entries]), np.array([v for _, v in entries])


def test_ptp_ilc_under_simulate_matches_lifted_loop():
    """jl.simulate(LinearPlant, PTPILC) = an explicit lifted loop of the normal equations:
    u_1 is the update from the zero-input batch 0, e_k = r̃ − Z G_p u_k; the record's e is
    zero off the points and its status/iterations are 0 (no QP)."""
    N, K = 10, 25
    plant, model = model_pair(11, 3, 2, 2)
    pts = _points(np.random.default_rng(1), 2, N, 2)
    S, P = 1e-2, 1e-2
    ilc = ptp_ilc(model, pts, N=N, Q=1.0, S=S, P=P)
    rec = jl.simulate(jl.LinearPlant(plant, N), ilc, K, jax.random.key(0))
    Gp = lifted_np(plant, N)[0]
    Gm = lifted_np(model, N)[0]
    rows, rt = _point_rows(pts, 2)
    H = Gm[rows].T @ Gm[rows] + (S + P) * np.eye(2 * N)
    u = np.zeros(2 * N)
    U, norms = [], []
    for k in range(K + 1):  # k = 0: the zero-input batch, not recorded
        e = rt - (Gp @ u)[rows]
        if k:
            U.append(u)
            norms.append(np.linalg.norm(e))
        u = u + np.linalg.solve(H, Gm[rows].T @ e - S * u)
    np.testing.assert_allclose(np.asarray(rec.u).reshape(K, -1), np.array(U), atol=1e-9)
    np.testing.assert_allclose(rec.error_norm, norms, rtol=1e-9, atol=1e-12)
    E = np.asarray(rec.e).reshape(K, -1)
    off = np.setdiff1d(np.arange(2 * N), rows)
    assert np.all(E[:, off] == 0)
    np.testing.assert_allclose(E[:, rows], rt[None] - np.array(U) @ Gp[rows].T, atol=1e-9)
    assert int(np.max(np.asarray(rec.status))) == 0 and int(np.max(np.asarray(rec.iterations))) == 0
    # u1 given: batch 1 applies it, batch 0 is not learned from
    rec1 = jl.simulate(jl.LinearPlant(plant, N), ptp_ilc(model, pts, N=N, S=S, P=P, u1=0.0), 2,
                       jax.random.key(0))
    np.testing.assert_allclose(rec1.u[0], 0.0, atol=0)
    np.testing.assert_allclose(rec1.u[1].reshape(-1), U[0], atol=1e-9)


def test_ptp_ilc_constrained_under_simulate_reports_its_update():
    """Constrained PTP ILC in the loop: every step of batch k reports the QP that made u_k
    (status 0, iterations ≥ 0), and its slack is the soft-bound violation of that QP's
    prediction y_{k−1} + G Δu, computed here from the lifted plant and model."""
    N, K = 12, 4
    plant, model = model_pair(13, 2, 1, 1)
    pts = [[(4, 2.0), (8, -2.0), (12, 0.0)]]
    lo, hi = -1.2, 1.5
    ilc = ptp_ilc(model, pts, N=N, P=1e-3, u_bounds=(-0.8, 0.8), y_bounds=(lo, hi), E=1e3)
    rec = jl.simulate(jl.LinearPlant(plant, N), ilc, K, jax.random.key(0))
    Gp = lifted_np(plant, N)[0]
    Gm = lifted_np(model, N)[0]
    U = np.asarray(rec.u)[:, :, 0]
    assert np.all(np.asarray(rec.status) == 0)
    assert np.all(np.abs(U) <= 0.8 + 1e-7)
    assert np.sum(np.abs(U) > 0.8 - 1e-7) >= 2  # the u bound binds (not vacuous)
    for k in range(1, K):  # the update after batch k (row k − 1) made batch k + 1's input
        y_pred = Gp @ U[k - 1] + Gm @ (U[k] - U[k - 1])
        viol = np.max(np.maximum(np.maximum(y_pred - hi, lo - y_pred), 0.0))
        np.testing.assert_allclose(np.asarray(rec.slack)[k], viol, atol=1e-7)
        assert np.all(np.asarray(rec.slack)[k] == np.asarray(rec.slack)[k, 0])
    assert np.max(np.asarray(rec.slack)) > 1e-4  # the soft bounds bind (not vacuous)


def test_ptp_ilc_constrained_update_matches_osqp():
    """One constrained update (hard u, δu bounds; soft y bounds, weight E) vs OSQP on the
    explicit-slack QP of (4.24)–(4.29) (t = 0, p = m = N). Tolerance 1e-5 (OSQP, polished)."""
    N = 12
    plant, model = model_pair(13, 2, 1, 1)
    pts = [[(4, 2.0), (8, -2.0), (12, 0.0)]]
    E = 1e3
    ilc = ptp_ilc(model, pts, N=N, P=1e-3, u_bounds=(-1.1, 1.1), du_bounds=(-0.9, 0.9),
                  y_bounds=(-1.2, 1.5), E=E)
    u_k = 0.5 * np.sin(np.arange(N))
    state = ilc.init(u_k[:, None])
    y_k = lifted_np(plant, N)[0] @ u_k
    new = ilc.update(state, jnp.asarray(y_k[:, None]))
    assert int(new.status) == 0
    # explicit slack QP over z = [Δu; ε]
    G = lifted_np(model, N)[0]
    rp = parse_points(pts, 1, N)
    rows, rt = rp.rows, rp.r_tilde
    e = rt - y_k[rows]
    H = G[rows].T @ G[rows] + 1e-3 * np.eye(N)
    f = -G[rows].T @ e
    IL = np.asarray(difference_np(N, 1))
    Hz = np.block([[H, np.zeros((N, N))], [np.zeros((N, N)), E * np.eye(N)]])
    fz = np.concatenate([f, np.zeros(N)])
    I, O = np.eye(N), np.zeros((N, N))
    A = np.block([[I, O], [IL, O], [G, -I], [G, I], [O, I]])
    du_k = IL @ u_k
    lo = np.concatenate([-1.1 - u_k, -0.9 - du_k, np.full(N, -np.inf), -1.2 - y_k, np.zeros(N)])
    hi = np.concatenate([1.1 - u_k, 0.9 - du_k, 1.5 - y_k, np.full(N, np.inf), np.full(N, np.inf)])
    ref = osqp_solve(Hz, fz, A, lo, hi)[0]
    np.testing.assert_allclose(np.asarray(new.u)[:, 0], u_k + ref[:N], atol=1e-5)
    # every block binds in the reference solution: u, δu (hard) and a soft y bound (ε > 0)
    u_ref = u_k + ref[:N]
    assert np.any(np.abs(np.abs(u_ref) - 1.1) < 1e-7)
    assert np.any(np.abs(np.abs(IL @ u_ref) - 0.9) < 1e-7)
    assert np.max(ref[N:]) > 1e-4
    # the unconstrained step would have violated the bounds (the test is not vacuous)
    free = ptp_ilc(model, pts, N=N, P=1e-3).update(state, jnp.asarray(y_k[:, None]))
    assert np.max(np.abs(np.asarray(free.u) - np.asarray(new.u))) > 1e-2


def test_ptp_ilc_validation():
    model = StateSpace([[0.9]], [[1.0]], [[1.0]])
    with pytest.raises(ValueError, match="singular"):
        ptp_ilc(model, [[(3, 1.0)]], N=5)
    with pytest.raises(ValueError, match="lo > hi"):
        ptp_ilc(model, [[(3, 1.0)]], N=5, P=1e-3, u_bounds=(1.0, -1.0))
    ilc = ptp_ilc(model, [[(3, 1.0)]], N=5, P=1e-3)
    with pytest.raises(ValueError, match="must be"):
        ilc.update(ilc.init(), jnp.zeros((4, 1)))
    assert jl.__version__ == importlib.metadata.version("jilmpc")


# --- PTP ILMPC in closed loop (jl.ILMPC + jl.simulate) ----------------------------------


def _closed_loop(plant, model, pts, N, n_batches, *, observer="kalman", **w):

    ctrl = jl.ILMPC(model, points=pts, N=N, p=N, m=N, noise=jl.Noise(Qx=0.1, Qu=0.01, Rn=0.01),
                    observer=observer, **w)
    rec = jl.simulate(jl.LinearPlant(plant, N), ctrl, n_batches, jax.random.key(0))
    rows = np.flatnonzero(np.asarray(ctrl.mask).reshape(-1))
    return ctrl, rec, np.asarray(rec.e).reshape(n_batches, -1)[:, rows]


@pytest.mark.parametrize("seed,n_x,n_u,n_y", [(0, 3, 1, 1), (1, 4, 2, 2)])
def test_closed_loop_error_equals_e_star(seed, n_x, n_u, n_y):
    """p0 = m0 = N, no noise: the simulated point error → ẽ* of (4.68) to 1e-8 (both
    observers), and → 0 with S = R = 0 (Theorem 4.3)."""
    N = 12
    plant, model = model_pair(seed, n_x, n_u, n_y)
    pts = _points(np.random.default_rng(seed + 10), n_y, N, 3)
    S, R = 1e-2, 5e-2
    e_star = np.asarray(ptp_converged_error(plant, model, pts, N=N, S=S, R=R))
    assert np.max(np.abs(e_star)) > 1e-3
    for observer in ("kalman", "ilo"):
        _, _, e = _closed_loop(plant, model, pts, N, 120, observer=observer, S=S, R=R, P=1e-2)
        np.testing.assert_allclose(e[-1], e_star, atol=1e-8)
    _, _, e0 = _closed_loop(plant, model, pts, N, 120, P=1e-2)
    assert np.max(np.abs(e0[0])) > 1e-2
    np.testing.assert_allclose(e0[-1], 0.0, atol=1e-8)


def test_points_at_every_time_equal_full_reference():
    """points = every (t, r(t)) gives exactly the ILMPC of reference = r (same QP)."""
    N = 15
    plant, model = model_pair(21, 3, 2, 2)
    r = np.stack([np.sin(np.arange(1, N + 1) / 3.0), np.cos(np.arange(1, N + 1) / 4.0)], axis=1)
    pts = [[(t, float(r[t - 1, i])) for t in range(1, N + 1)] for i in range(2)]

    kw = dict(N=N, p=10, m=4, Q=1.0, R=1e-3, P=1e-2, noise=jl.Noise(Qx=0.1, Qu=0.01, Rn=0.01))
    recs = [jl.simulate(jl.LinearPlant(plant, N), c, 6, jax.random.key(0))
            for c in (jl.ILMPC(model, reference=r, **kw), jl.ILMPC(model, points=pts, **kw))]
    np.testing.assert_allclose(np.asarray(recs[1].y), np.asarray(recs[0].y), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(recs[1].error_norm), np.asarray(recs[0].error_norm),
                               atol=1e-12)


def test_ilo_output_estimation_error_vanishes():
    """ILO (4.31)-(4.33): y^e_k(t) = y_k(t) − C x̂_k(t|t) → 0 at every t, including the
    first samples where the plain time-wise filter (4.30) leaves an error (plant–model
    mismatch, x̂(0|−1) = 0)."""
    N = 12
    plant, model = model_pair(1, 4, 2, 2)
    pts = _points(np.random.default_rng(11), 2, N, 3)
    ctrl = jl.ILMPC(model, points=pts, N=N, p=N, m=N, P=1e-2,
                    noise=jl.Noise(Qx=0.1, Qu=0.01, Rn=0.01), observer="ilo")
    pl = jl.LinearPlant(plant, N)
    runner = ctrl.prepare()
    y0, _, d0 = open_loop(pl, jnp.zeros((pl.N, pl.n_u)), jax.random.key(0), 0)
    mem = runner.init(y0, d0)
    step = jax.jit(lambda m, k: run_batch(pl, runner, m, jax.random.key(1), k)[0])
    A, B, C, K = (np.asarray(a) for a in (ctrl.A, ctrl.B, ctrl.C, ctrl.K))
    assert isinstance(runner.estimator, jl.ILO)          # the loop runs estimation's ILO
    ye_ilo, ye_plain = [], []
    for k in range(1, 41):
        v_prev = mem.v
        mem = step(mem, k)
        y, u = np.asarray(mem.y), np.asarray(mem.u)
        ye_ilo.append(np.max(np.abs(y - np.asarray(mem.xh) @ C.T)))
        du = np.diff(np.concatenate([np.zeros((1, 2)), u]), axis=0)
        if k in (1, 40):  # the in-batch steps equal the ILO's whole-batch pass and (4.33)
            np.testing.assert_allclose(mem.xh, runner.estimator.estimate_batch(mem.y, du, v_prev),
                                       atol=1e-10)
            np.testing.assert_allclose(mem.v, runner.estimator.learn(v_prev, mem.y, mem.xh),
                                       atol=1e-12)
        x, errs = np.zeros(A.shape[0]), []
        for t in range(N + 1):  # plain filter (4.30), same K, no iteration-wise input
            pred = np.zeros_like(x) if t == 0 else A @ x + B @ du[t - 1]
            x = pred + K @ (y[t] - C @ pred)
            errs.append(np.max(np.abs(y[t] - C @ x)))
        ye_plain.append(errs)
    assert ye_ilo[0] > 1e-3
    assert ye_ilo[-1] < 1e-8
    assert max(ye_plain[-1][:3]) > 1e-3  # the plain filter's early-time error stays


def _lifted_ilo_norm(ctrl, N):
    """‖I − GᵉL‖₂ of (4.39), built here from the Markov-like blocks C Aᵉʲ L (SISO)."""
    A, Ca, K, La = (np.asarray(a) for a in (ctrl.A, ctrl.C, ctrl.K, ctrl.L))
    Ae = A - K @ Ca @ A
    h = [(Ca @ np.linalg.matrix_power(Ae, j) @ La).item() for j in range(N)]
    GeL = sum(np.eye(N, k=-j) * h[j] for j in range(N))  # Gᵉ L of (4.36)
    return np.linalg.norm(np.eye(N) - GeL, 2)


def test_ilo_example1_default_L():
    """Ex. 1 of §4.4.1 ((4.69)-(4.70), its weights and Kalman design), the thesis's ILO
    (4.31)-(4.33) with the default L = Cᵀ(CCᵀ)⁻¹ in the loop through (4.17),
    Δx̂_k(t|t) = x̂_k(t|t) − x̂_{k−1}(t|t), model in observable canonical form:

    * y^e_k(t) = y_k(t) − C x̂_k(t|t) → 0 for every t, also at t = 1..3 where the plain
      time-wise filter (4.30) on the same data keeps an error;
    * the loop converges (the 1e-3-of-range bar with (4.71) is in test_experiments_ch4)
      and approaches the batch-difference Kalman loop (2.34) as y^e → 0 (the two Δx̂
      differ by L y^e_{k−1}; batch 1 is identical: batch 0, u ≡ 0, has y^e = 0);
    * in jl.tf2ss's scaled realization the same L and covariances give ‖I − GᵉL‖₂ = 2.6:
      y^e grows before it vanishes and the loop diverges (measured 1.4 → 7e7 in 20 batches).
    Without the ±20 input bound (4.71) (the gain path, ~4× faster).
    """
    N, n_batches = 100, 12
    plant, model = siso(2.5, 20.0, 15.0), siso(1.5, 18.0, 15.0)
    kw = dict(points=POINTS, N=N, p=100, m=20, Q=1.0, S=1e-6, R=1e-4, P=1e-4, E=1e4,
              noise=jl.Noise(Qx=[0.1, 0.1], Qu=0.001, Rn=0.001))
    pl = jl.LinearPlant(plant, N)
    ilo = jl.ILMPC(model, observer="ilo", **kw)
    A, B, Ca, K = (np.asarray(a) for a in (ilo.A, ilo.B, ilo.C, ilo.K))
    np.testing.assert_allclose(np.asarray(ilo.L), Ca.T / (Ca @ Ca.T), atol=1e-15)
    assert _lifted_ilo_norm(ilo, N) < 0.05                      # measured 0.013

    runner = ilo.prepare()
    y0, _, d0 = open_loop(pl, jnp.zeros((pl.N, pl.n_u)), jax.random.key(0), 0)
    mem = runner.init(y0, d0)
    step = jax.jit(lambda m, k: run_batch(pl, runner, m, jax.random.key(1), k)[0])
    ys, ye, plain = [], [], []
    for k in range(1, n_batches + 1):
        mem = step(mem, k)
        y, u = np.asarray(mem.y), np.asarray(mem.u)
        ys.append(y)
        ye.append(np.abs(y - np.asarray(mem.xh) @ Ca.T)[:, 0])   # t = 0..N
        du = np.diff(np.concatenate([np.zeros((1, 1)), u]), axis=0)
        x, e = np.zeros(A.shape[0]), []
        for t in range(N + 1):  # plain filter (4.30), same K, no iteration-wise input
            pred = np.zeros_like(x) if t == 0 else A @ x + B @ du[t - 1]
            x = pred + K @ (y[t] - Ca @ pred)
            e.append(abs(y[t, 0] - (Ca @ x)[0]))
        plain.append(e)
    ys, ye, plain = np.array(ys), np.array(ye), np.array(plain)
    # plant-model mismatch: y^e_k = (I − GᵉL) y^e_{k−1} + (a term in Δu_k), so it vanishes
    # as the input converges (measured max_t 3.6e-4 → 7.4e-6), while (4.30) alone keeps
    # its error at t = 1..3 (1.0e-4 → 8.6e-5)
    assert ye[-1].max() < 0.05 * ye[0].max()
    assert np.all(np.diff(ye.max(axis=1)) < 0)
    assert plain[-1, 1:4].max() > 0.5 * plain[0, 1:4].max()
    assert ye[-1].max() < 0.15 * plain[-1, 1:4].max()
    err = np.array([max(abs(y[t, 0] - v) for t, v in POINTS[0]) for y in ys])
    assert err[0] > 0.5 and err[-1] < 0.02 * err[0]                # measured 0.66 → 0.0081
    kf = jl.simulate(pl, jl.ILMPC(model, observer="kalman", **kw), n_batches, jax.random.key(1))
    d = np.abs(ys - np.asarray(kf.y)).max(axis=(1, 2))   # measured 0, 5.2e-4, 5.6e-4, …, 2.1e-4
    assert d[0] < 1e-12 and d.max() < 1e-3 and d[-1] < 0.5 * d[2]

    scaled = tf2ss([[[1.5]]], [[polymul([18.0, 1.0], [15.0, 1.0])]], dt=1.0)
    bad = jl.ILMPC(scaled, observer="ilo", **kw)
    assert _lifted_ilo_norm(bad, N) > 2.0                          # measured 2.60
    rec = jl.simulate(pl, bad, 8, jax.random.key(1))
    assert np.asarray(rec.error_max)[-1] > 10.0 * np.asarray(rec.error_max)[0]
