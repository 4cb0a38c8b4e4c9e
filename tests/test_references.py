"""Closed-loop ILMPC paths against the explicit-loop reference of tests/helpers.py
(``ILMPCReference``: explicitly shrunk horizons, a loop prediction over the augmented
model, explicit slacks, OSQP), every step of every batch recomputed from the recorded
history: measured-disturbance feedforward (2.60)–(2.62) with p_d ∈ {1, 3}; a constrained
2×2 ILMPC (u, δu, Δu and soft y bounds, every weight); PTP ILMPC with y bounds; the ILO
(4.31)–(4.33) under constraints; and the ILO's one-step law written out.

Tolerances: 1e-9 on unconstrained steps (a linear solve each side); 1e-6 on constrained
steps (jl.qp's polished active-set answer vs OSQP polished at 1e-11: both exact on the
active set up to the conditioning of these small QPs)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jilmpc as jl

from helpers import ILMPCReference, LinearTestPlant, kalman, random_model, simulate_np


def _history(rec, A, B, C, N, Bd=None, dm=None):
    """(Y, U, D) of batches 0..K: batch 0 (u ≡ 0) simulated here by the explicit loop, batches
    1..K from the record (whose outputs are checked against the same loop)."""
    K = rec.u.shape[0]
    nu = B.shape[1]
    nd = 0 if Bd is None else Bd.shape[1]
    D = np.zeros((K + 1, N + 1, nd)) if dm is None else np.asarray(dm)[:K + 1]
    U = np.concatenate([np.zeros((1, N, nu)), np.asarray(rec.u)], axis=0)
    Y = np.stack([simulate_np(A, B, C, U[k], None if Bd is None else Bd, None if Bd is None
                              else D[k]) for k in range(K + 1)])
    np.testing.assert_allclose(np.asarray(rec.y_meas), Y[1:], rtol=0, atol=1e-12)
    return Y, U, D


def _compare(rec, ref, Y, U, D, atol):
    u_ref, sl_ref = ref.run(Y, U, D)
    assert np.all(np.asarray(rec.status) == 0)
    np.testing.assert_allclose(np.asarray(rec.u), u_ref, rtol=0, atol=atol)
    np.testing.assert_allclose(np.asarray(rec.slack), sl_ref, rtol=0, atol=atol)
    return u_ref, sl_ref


@pytest.mark.parametrize("pd,constrained", [(1, False), (3, True)])
def test_feedforward_measured_disturbance(pd, constrained):
    """(2.60)–(2.62): u_k(t) with a measured disturbance that changes from batch to batch
    (so Δd ≠ 0 in every batch) equals the reference's per-step solve; and the feedforward
    term matters: the same loop without Bd gives other inputs."""
    rng = np.random.default_rng(40 + pd)
    N, K = 12, 3
    A, B, C = random_model(rng, 2, 1, 1)
    Bd = np.array([[0.5], [-0.3]])
    dm = rng.uniform(-1.0, 1.0, (K + 1, N + 1, 1))
    plant = LinearTestPlant(A, B, C, N, Bd=Bd, dm=dm)
    r = np.sin(np.linspace(0.2, 2.5, N))[:, None]
    Kg = kalman(A, B, C)
    kw = dict(p=6, m=3, W=0.1, P=0.02)
    cons = dict(du_bounds=(-0.4, 0.4), u_bounds=(-1.5, 1.5)) if constrained else {}
    ctrl = jl.ILMPC(jl.StateSpace(A, B, C, Bd=Bd), reference=r, K=Kg, pd=pd, **kw, **cons)
    rec = jl.simulate(plant, ctrl, K, jax.random.key(0))
    Y, U, D = _history(rec, A, B, C, N, Bd, dm)
    ref = ILMPCReference(A, B, C, Kg, r, Bd=Bd, pd=pd, **kw, **cons)
    _compare(rec, ref, Y, U, D, 1e-6 if constrained else 1e-9)
    if constrained:  # the δu bound is active somewhere
        assert np.max(np.abs(np.asarray(rec.du))) > 0.4 - 1e-9
    # without the feedforward (Bd unknown to the controller) the inputs differ
    blind = ILMPCReference(A, B, C, Kg, r, **kw, **cons).run(Y, U, np.zeros((K + 1, N + 1, 0)))[0]
    assert np.max(np.abs(blind - np.asarray(rec.u))) > 1e-2


def test_constrained_mimo_closed_loop():
    """2×2 ILMPC with u, δu, Δu bounds and soft y bounds, every weight on, model mismatch:
    every u_k(t) and slack equals the explicit-slack reference; the y bound is active."""
    rng = np.random.default_rng(7)
    N, K = 10, 3
    A, B, C = random_model(rng, 3, 2, 2)
    Ap, Bp = A + 0.02 * rng.standard_normal(A.shape), B * 1.1
    plant = LinearTestPlant(Ap, Bp, C, N)
    r = np.stack([np.sin(np.linspace(0.3, 2.8, N)), 0.5 * np.cos(np.linspace(0.0, 2.0, N))], 1)
    Kg = kalman(A, B, C)
    kw = dict(p=5, m=3, Q=np.array([[1.5, 0.2], [0.2, 0.8]]), S=0.01, R=0.05, P=0.03,
              W=np.array([0.1, 0.2]), E=np.array([50.0, 80.0]),
              u_bounds=(-0.8, 0.9), du_bounds=(np.array([-0.3, -0.5]), np.array([0.4, 0.5])),
              Du_bounds=(-0.6, 0.6), y_bounds=(np.array([-0.6, -0.3]), np.array([0.7, 0.35])))
    ctrl = jl.ILMPC(jl.StateSpace(A, B, C), reference=r, K=Kg, **kw)
    rec = jl.simulate(plant, ctrl, K, jax.random.key(0))
    Y, U, D = _history(rec, Ap, Bp, C, N)
    _, sl = _compare(rec, ILMPCReference(A, B, C, Kg, r, **kw), Y, U, D, 1e-6)
    assert np.max(sl) > 1e-3                     # a soft output bound is violated somewhere
    du = np.asarray(rec.du)                      # δu_k(t), u_k(−1) = 0
    assert np.any(np.abs(du[..., 0] - 0.4) < 1e-9) or np.any(np.abs(du[..., 0] + 0.3) < 1e-9)


def _ptp_setup(rng, N):
    A, B, C = random_model(rng, 2, 1, 2)
    pts = [[(3, 0.8), (7, -0.4), (N, 0.5)], [(5, 0.3), (N, -0.2)]]
    r, z = np.zeros((N, 2)), np.zeros((N, 2))
    for i, pl in enumerate(pts):
        for t, v in pl:
            r[t - 1, i], z[t - 1, i] = v, 1.0
    return A, B, C, pts, r, z


def test_ptp_with_output_bounds():
    """PTP ILMPC (4.20)–(4.29): Q on the points only, soft y bounds on the whole horizon,
    u bounds; against the reference with an explicit point mask."""
    rng = np.random.default_rng(3)
    N, K = 10, 3
    A, B, C, pts, r, z = _ptp_setup(rng, N)
    plant = LinearTestPlant(A * 1.03, B * 0.9, C, N)
    Kg = kalman(A, B, C)
    kw = dict(p=6, m=4, Q=np.diag([1.0, 2.0]), S=0.01, R=0.05, P=0.02, W=0.05, E=200.0,
              u_bounds=(-1.0, 1.0), y_bounds=(-0.45, 0.45))
    ctrl = jl.ILMPC(jl.StateSpace(A, B, C), points=pts, N=N, K=Kg, **kw)
    rec = jl.simulate(plant, ctrl, K, jax.random.key(0))
    Y, U, D = _history(rec, A * 1.03, B * 0.9, C, N)
    _, sl = _compare(rec, ILMPCReference(A, B, C, Kg, r, mask=z, **kw), Y, U, D, 1e-6)
    assert np.max(sl) > 1e-3   # the 0.8 point lies beyond the 0.45 bound


def test_ilo_under_constraints():
    """The ILO observer (4.31)–(4.33) (L given) with δu and soft y bounds on a PTP problem:
    the reference runs its own ILO (x̂_k(t|t) by the explicit recursion, v learned between
    batches) and the same per-step QP."""
    rng = np.random.default_rng(5)
    N, K = 10, 4
    A, B, C, pts, r, z = _ptp_setup(rng, N)
    plant = LinearTestPlant(A * 0.97, B * 1.1, C, N)
    Kg = kalman(A, B, C)
    Ca = np.hstack([C, np.zeros((2, 1))])
    L = 0.7 * np.linalg.pinv(Ca)
    kw = dict(p=6, m=3, Q=1.0, R=0.02, P=0.02, W=0.05, E=300.0, du_bounds=(-0.5, 0.5),
              y_bounds=(-0.6, 0.6))
    ctrl = jl.ILMPC(jl.StateSpace(A, B, C), points=pts, N=N, K=Kg,
                    observer=jl.LearningObserver(L=L), **kw)
    rec = jl.simulate(plant, ctrl, K, jax.random.key(0))
    Y, U, D = _history(rec, A * 0.97, B * 1.1, C, N)
    _compare(rec, ILMPCReference(A, B, C, Kg, r, mask=z, L=L, **kw), Y, U, D, 1e-6)
    # the ILO path is not the Kalman path on this data (by 3e-4, far above the 1e-6 tolerance)
    kal = ILMPCReference(A, B, C, Kg, r, mask=z, **kw).run(Y, U, D)[0]
    assert np.max(np.abs(kal - np.asarray(rec.u))) > 1e-4


def test_ilo_one_step_law_written_out():
    """jl.estimation.ILO step / estimate_batch / learn against (4.31)–(4.33) written out
    (1e-13: the same few products in another order)."""
    rng = np.random.default_rng(9)
    n, nu, ny, nd, N = 3, 1, 2, 1, 6
    A, B = rng.standard_normal((n, n)) * 0.4, rng.standard_normal((n, nu))
    C, K, Bd = rng.standard_normal((ny, n)), 0.3 * rng.standard_normal((n, ny)), rng.standard_normal((n, nd))
    L = 0.8 * np.linalg.pinv(C)
    ilo = jl.estimation.ILO(A, B, C, K, L, Bd)
    y, u, d = rng.standard_normal((N + 1, ny)), rng.standard_normal((N, nu)), rng.standard_normal((N + 1, nd))
    v = rng.standard_normal((N, n))
    x = [K @ y[0]]                                            # x̂(0|0) = K y(0): no prediction, no v
    for t in range(1, N + 1):
        pred = A @ x[-1] + B @ u[t - 1] + Bd @ d[t - 1]       # (4.30)
        x.append(pred + K @ (y[t] - C @ pred) - v[t - 1])     # (4.31)
    x = np.array(x)
    np.testing.assert_allclose(np.asarray(ilo.estimate_batch(y, u, v, d)), x, rtol=0, atol=1e-13)
    for t in (0, 1, 4):
        xt = ilo.step(jnp.int32(t), x[max(t - 1, 0)], u[max(t - 1, 0)], y[t], v[max(t - 1, 0)],
                      d[max(t - 1, 0)])
        np.testing.assert_allclose(np.asarray(xt), x[t], rtol=0, atol=1e-13)
    v_next = np.array([v[t] - L @ (y[t + 1] - C @ x[t + 1]) for t in range(N)])   # (4.33)
    np.testing.assert_allclose(np.asarray(ilo.learn(v, y, x)), v_next, rtol=0, atol=1e-13)
