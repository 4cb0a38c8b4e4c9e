"""Hypothesis property: every QP the constrained ILMPC solves in closed loop satisfies
the KKT conditions of the QP written independently from the thesis equations.

Each example draws a 2×2 plant/model pair (``helpers.model_pair``), a reference, every
weight, and hard u, δu and soft y bounds scaled to batch 1's first plan so that they bind
(fixed shapes: N = 8, p = 5, m = 3, so one compile serves every example), and runs two
batches of ``jl.simulate``'s loop (its own ``run_batch``; the Record has no QP solutions,
the runner's memory has each step's whole Δu^m). For every step t of both batches the QP
is rebuilt by ``helpers.ILMPCReference.qp`` (explicitly shrunk horizons, a loop prediction
over the augmented model, explicit slacks ε, its own Kalman estimate Δx̂_k(t|t) from the
recorded data), and checked in NumPy at z = [Δu^{m_t}; ε(Δu^{m_t})], ε the optimal slack
of those moves, the applied input being u_{k−1}(t) + Δu(t):

* primal feasibility: lo − 1e-9 ≤ A z ≤ hi + 1e-9;
* stationarity with signed multipliers: Hz + f + Σ λ⁺_i a_i − Σ λ⁻_i a_i = 0 with
  λ± ≥ 0 on the rows within 1e-7 of their upper/lower bound (non-negative least squares,
  so a multiplier of the wrong sign cannot be used), residual ≤ 1e-8 (1 + ‖f‖∞);
* complementarity: the rows off their bounds carry no multiplier, λ_i · gap_i ≤ 1e-10
  on the others;
* the masked tail of Δu^m (beyond m_t) is 0, and the reported slack is max ε.

Tolerances: the controller returns a polished active-set solution; over 140 explored
draws the residuals were ≤ 5.7e-13 (stationarity), ≤ 2.5e-13 (feasibility) and ≤ 9e-14
(complementarity), so 1e-8, 1e-9 and 1e-10 leave margin for round-off, while moving z by
1e-3 along a random direction gave a residual ≥ 4.4e-3 (asserted > 1e-6 in every example:
the check can fail). Every example must have a hard input row active in its first QP (the
bounds are set so that the plan with the soft y bound alone breaks one; the QP is convex)
and a violated soft y bound somewhere (140 of 140 draws; u and δu rows both active in 129).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from jax import lax
from scipy.optimize import nnls

import jilmpc as jl
from jilmpc.plants import open_loop
from jilmpc.simulate import run_batch

from helpers import ILMPCReference, LinearTestPlant, abc, kalman, model_pair, osqp_solve

N, P_HOR, M_HOR, NU, NY, K_BATCHES = 8, 5, 3, 2, 2, 2
ACT, PRIMAL, STAT, COMP = 1e-7, 1e-9, 1e-8, 1e-10


@eqx.filter_jit
def _closed_loop(plant, ctrl, key):
    """``jl.simulate``'s loop written with its own pieces (``prepare``, batch 0 by
    ``open_loop``, ``init``, ``jilmpc.simulate.run_batch`` per batch, keys split alike),
    keeping what the record drops: each step's QP solution. Returns y0 (N+1, n_y) and, per
    batch 1..K, qx (K, N, n_z), y_meas (K, N+1, n_y), u (K, N, n_u), slack, status (K, N)."""
    runner = ctrl.prepare()
    keys = jax.random.split(key, K_BATCHES + 1)
    y0, _, d0 = open_loop(plant, jnp.zeros((plant.N, plant.n_u)), keys[0], jnp.int32(0))

    def batch(mem, kk):
        mem, (_, ym, u, sl, st, _) = run_batch(plant, runner, mem, kk[1], kk[0])
        return mem, (mem.qx, ym, u, sl, st)

    ks = jnp.arange(1, K_BATCHES + 1, dtype=jnp.int32)
    return y0, lax.scan(batch, runner.init(y0, d0), (ks, keys[1:]))[1]


def _kkt(q, z):
    """(primal violation, stationarity residual, complementarity) of the QP ``q`` at z."""
    H, f, A, lo, hi = q["H"], q["f"], q["A"], q["lo"], q["hi"]
    g = H @ z + f
    Az = A @ z
    gap_lo, gap_hi = Az - lo, hi - Az
    primal = max(0.0, float(np.max(-gap_lo)), float(np.max(-gap_hi)))
    up, dn = gap_hi <= ACT, gap_lo <= ACT
    M = np.hstack([A[up].T, -A[dn].T])
    if M.shape[1]:
        lam, _ = nnls(M, -g, maxiter=50 * M.shape[1])
        res = g + M @ lam
        comp = float(np.max(lam * np.concatenate([gap_hi[up], gap_lo[dn]])))
    else:
        res, comp = g, 0.0
    return primal, float(np.max(np.abs(res))) / (1.0 + float(np.max(np.abs(f)))), comp, (up, dn)


def _example(seed, amp, y_frac, u_frac, du_frac, q2, r, pw, w, s, e):
    """Run one drawn problem and check every QP; returns the worst residuals and, per
    block, the number of steps where it is active."""
    plant_sys, model = model_pair(seed, 2, NU, NY)
    A, B, C = abc(model)
    Ap, Bp, Cp = abc(plant_sys)
    rng = np.random.default_rng(seed + 1)
    tt = np.arange(1, N + 1)
    ref = amp * np.stack([np.sin(tt / 2.0 + rng.uniform(0, 2)), np.cos(tt / 3.0 + rng.uniform(0, 2))], 1)
    Kg = kalman(A, B, C)
    offset = 0.1 * rng.standard_normal(NY)
    wts = dict(p=P_HOR, m=M_HOR, Q=np.diag([1.0, q2]), S=s, R=r, P=pw, W=w, E=e)
    # bounds scaled to batch 1's first plan (the reference QP at t = 0 after the zero-input
    # batch 0, Δx̂ = 0: the controller's first QP), so that they bind whatever the drawn
    # gains: δu and u bounds to fractions of its largest move without bounds, the y bound to
    # a fraction of its largest predicted output under those input bounds
    Y0, Z0, U0 = np.tile(offset, (N + 1, 1)), np.zeros((N + 1, 0)), np.zeros((N, NU))

    def first_plan(**b):
        q = ILMPCReference(A, B, C, Kg, ref, **wts, **b).qp(0, np.zeros(2 + NU), Y0, U0, Z0, U0, Z0)
        x = osqp_solve(q["H"], q["f"], q["A"], q["lo"], q["hi"])[0] if b else -np.linalg.solve(q["H"], q["f"])
        u = x[:M_HOR * NU].reshape(M_HOR, NU)       # u = Δu (batch 0 has u ≡ 0)
        return u, np.diff(np.vstack([np.zeros(NU), u]), axis=0), q["y0"] + q["Yz"] @ x

    du_max = du_frac * np.max(np.abs(first_plan()[1]))
    u_max = u_frac * du_max
    y_max = y_frac * np.max(np.abs(first_plan(u_bounds=(-u_max, u_max), du_bounds=(-du_max, du_max))[2]))
    # the plan with the soft y bound alone must break a hard bound (then, the QP being convex,
    # a hard row is active in the controller's first QP): tighten the δu bound if it does not
    u_s, du_s, _ = first_plan(y_bounds=(-y_max, y_max))
    if np.max(np.abs(du_s)) <= du_max and np.max(np.abs(u_s)) <= u_max:
        du_max = 0.9 * np.max(np.abs(du_s))
    kw = dict(wts, u_bounds=(-u_max, u_max), du_bounds=(-du_max, du_max), y_bounds=(-y_max, y_max))
    ctrl = jl.ILMPC(model, reference=ref, K=Kg, **kw)
    plant = LinearTestPlant(Ap, Bp, Cp, N, d=offset)
    y0, outs = _closed_loop(plant, ctrl, jax.random.key(0))
    y0 = np.asarray(y0)
    QX, YM, UK, SL, ST = (np.asarray(a) for a in outs)
    assert np.all(ST == 0)                                   # every step SOLVED
    Y = np.concatenate([y0[None], YM])
    U = np.concatenate([np.zeros((1, N, NU)), UK])
    D = np.zeros((K_BATCHES + 1, N + 1, 0))
    refqp = ILMPCReference(A, B, C, Kg, ref, **kw)
    dX = refqp._estimates(Y, U, D)
    stats = {"u": 0, "du": 0, "y": 0, "primal": 0.0, "stat": 0.0, "comp": 0.0, "probe": np.inf}
    probe = np.random.default_rng(seed + 2)
    for k in range(1, K_BATCHES + 1):
        qx = QX[k - 1]
        for t in range(N):
            q = refqp.qp(t, dX[k - 1, t], Y[k - 1], U[k - 1], D[k - 1], U[k], D[k])
            mt = q["m_t"]
            du = qx[t, :mt * NU]
            np.testing.assert_allclose(qx[t, mt * NU:], 0.0, rtol=0, atol=1e-12)  # masked moves
            np.testing.assert_allclose(U[k, t], U[k - 1, t] + du[:NU], rtol=0, atol=1e-12)
            yhat = q["y0"] + q["Yz"][:, :mt * NU] @ du
            eps = np.maximum(0.0, np.maximum(yhat - y_max, -y_max - yhat))
            z = np.concatenate([du, eps])
            primal, stat, comp, (up, dn) = _kkt(q, z)
            where = f"batch {k}, t = {t}"
            assert primal <= PRIMAL, f"{where}: primal violation {primal:.3g}"
            assert stat <= STAT, f"{where}: stationarity residual {stat:.3g}"
            assert comp <= COMP, f"{where}: complementarity {comp:.3g}"
            np.testing.assert_allclose(SL[k - 1, t], np.max(eps), rtol=0, atol=1e-9)
            nm = mt * NU   # rows: u (m_t n_u), δu (m_t n_u), then the soft rows
            act = up | dn
            stats["u"] += int(np.any(act[:nm]))
            stats["du"] += int(np.any(act[nm:2 * nm]))
            stats["y"] += int(np.max(eps) > 1e-6)
            for key, v in (("primal", primal), ("stat", stat), ("comp", comp)):
                stats[key] = max(stats[key], v)
            if k == 1 and t == 0:
                stats["first"] = int(np.any(act[:2 * nm]))
            if t == 0:   # the check can fail: a point 1e-3 away is no KKT point
                p2, s2, _, _ = _kkt(q, z + 1e-3 * probe.standard_normal(z.shape))
                stats["probe"] = min(stats["probe"], max(p2, s2))
    return stats


@settings(max_examples=6, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**20), amp=st.floats(0.8, 1.5), y_frac=st.floats(0.3, 0.7),
       u_frac=st.floats(1.0, 2.0), du_frac=st.floats(0.15, 0.35), q2=st.floats(0.5, 2.0),
       r=st.floats(0.01, 0.1), pw=st.floats(0.01, 0.05), w=st.floats(0.05, 0.2),
       s=st.floats(0.0, 0.02), e=st.floats(20.0, 200.0))
def test_closed_loop_qps_satisfy_kkt(seed, amp, y_frac, u_frac, du_frac, q2, r, pw, w, s, e):
    stats = _example(seed, amp, y_frac, u_frac, du_frac, q2, r, pw, w, s, e)
    assert stats["probe"] > 1e-6                 # the check rejects a point 1e-3 away
    assert stats["first"] == 1, stats            # a hard input row is active at t = 0, k = 1
    assert stats["y"] >= 1, stats                # and a soft output bound is violated
