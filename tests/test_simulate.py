"""simulate: one compilation per configuration, record consistency, vmap over keys,
batch-0 convention, ILO observer and measured disturbances (Ch. 2.3.4, 4.2.3)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jilmpc as jl

from helpers import LinearTestPlant, kalman

TRACES = {"n": 0}


class CountingPlant(LinearTestPlant):
    """The noise-free test plant x(t+1) = A x + B u + w(t), y = C x; counts how often reset
    is traced."""

    def reset(self, key, k):
        TRACES["n"] += 1  # Python side effect: runs only while tracing
        return super().reset(key, k)


A = np.array([[0.8, 0.1], [0.0, 0.6]])
B = np.array([[1.0], [0.5]])
C = np.array([[1.0, 0.3]])
N = 15
R_REF = np.sin(np.linspace(0.0, 3.0, N))[:, None]


def test_no_recompile_and_record():
    plant = CountingPlant(A * 1.05, B * 1.2, C, N)
    ctrl = jl.ILMPC(jl.StateSpace(A, B, C), reference=R_REF, p=8, m=3, W=0.1, K=kalman(A, B, C))
    TRACES["n"] = 0
    rec = jl.simulate(plant, ctrl, 6, jax.random.key(0))
    n1 = TRACES["n"]
    assert n1 > 0
    ctrl2 = eqx.tree_at(lambda c: c.W, ctrl, 0.3 * jnp.eye(1))  # new weights, same structure
    rec2 = jl.simulate(plant, ctrl2, 6, jax.random.key(1))
    assert TRACES["n"] == n1  # no retrace / recompile
    assert not np.allclose(rec.u, rec2.u)
    # record fields
    assert rec.y.shape == (6, N + 1, 1) and rec.u.shape == (6, N, 1) and rec.e.shape == (6, N, 1)
    assert rec.slack.shape == rec.status.shape == rec.iterations.shape == (6, N)
    np.testing.assert_allclose(rec.e, R_REF[None] - rec.y[:, 1:], atol=1e-14)
    np.testing.assert_allclose(rec.du[:, 0], rec.u[:, 0], atol=1e-14)
    np.testing.assert_allclose(rec.du[:, 1:], np.diff(rec.u, axis=1), atol=1e-14)
    np.testing.assert_allclose(rec.error_norm, np.linalg.norm(rec.e.reshape(6, -1), axis=1), rtol=1e-13)
    np.testing.assert_allclose(rec.error_max, np.abs(rec.e).reshape(6, -1).max(1), rtol=1e-13)
    assert np.all(np.diff(np.asarray(rec.error_norm)) < 0)  # learning


def test_matches_explicit_python_loop_and_batch0():
    """The scans equal a plain Python loop over runner.init/begin/step/end, with batch 0
    the zero-input batch of the plant (here with a repetitive state disturbance)."""
    w = np.zeros((N, 2))
    w[3:, 0] = 0.05
    plant = CountingPlant(A * 1.05, B * 1.2, C, N, w=w)
    ctrl = jl.ILMPC(jl.StateSpace(A, B, C), reference=R_REF, p=8, m=3, W=0.1, K=kalman(A, B, C))
    rec = jl.simulate(plant, ctrl, 3, jax.random.key(0))
    runner = ctrl.prepare()
    step = eqx.filter_jit(lambda r_, *a: r_.step(*a))
    Ap, Bp = A * 1.05, B * 1.2
    x = np.zeros(2)
    y0 = [C @ x]
    for t in range(N):
        x = Ap @ x + w[t]
        y0.append(C @ x)
    mem = runner.init(jnp.asarray(np.array(y0)), jnp.zeros((N + 1, 0)))
    for k in range(3):
        bs = runner.begin(mem)
        x = np.zeros(2)
        us = []
        for t in range(N):
            bs, u, _ = step(runner, mem, bs, jnp.int32(t), jnp.asarray(C @ x), jnp.zeros(0))
            us.append(np.asarray(u))
            x = Ap @ x + Bp @ np.asarray(u) + w[t]
        mem = runner.end(mem, bs, jnp.asarray(C @ x), jnp.zeros(0))
        np.testing.assert_allclose(np.array(us), rec.u[k], atol=1e-10)


def test_vmap_over_keys_with_noise():
    noise = jl.Noise(Qx=1e-4, Rn=1e-4)
    plant = jl.LinearPlant(jl.StateSpace(A * 1.05, B * 1.2, C), N=N, noise=noise)
    ctrl = jl.ILMPC(jl.StateSpace(A, B, C), reference=R_REF, p=8, m=3, W=0.1,
                    noise=jl.Noise(Qx=0.1, Qu=1e-4, Rn=1e-4))
    keys = jax.random.split(jax.random.key(3), 4)
    keys = jnp.stack([keys[0], keys[1], keys[2], keys[0]])
    norms = jax.vmap(lambda k: jl.simulate(plant, ctrl, 5, k).error_norm)(keys)
    assert norms.shape == (4, 5)
    np.testing.assert_array_equal(norms[0], norms[3])  # same key, same realisation
    assert not np.allclose(norms[0], norms[1])  # realisations differ
    assert np.all(norms[:, -1] < 0.5 * norms[:, 0])


def test_fixed_controller_designed_once_when_traced():
    """A controller with concrete arrays is designed when simulate is traced, and the design
    enters the program as constants (not recomputed per call); with traced weights the
    design is part of the trace. Both give the eager run's inputs (explicit per-key loop)."""
    noise = jl.Noise(Qx=1e-4, Rn=1e-4)
    plant = jl.LinearPlant(jl.StateSpace(A * 1.05, B * 1.2, C), N=N, noise=noise)
    ctrl = jl.ILMPC(jl.StateSpace(A, B, C), reference=R_REF, p=8, m=3, W=0.1,
                    noise=jl.Noise(Qx=0.1, Qu=1e-4, Rn=1e-4), u_bounds=(-0.15, 0.15))
    gain = np.asarray(ctrl.prepare().mats["e"])   # (N, n_z, p n_y), stacked along t
    keys = jax.random.split(jax.random.key(5), 3)
    run = lambda k: jl.simulate(plant, ctrl, 3, k).u
    fixed = jax.make_jaxpr(jax.vmap(run))(keys)
    is_gain = lambda c: np.shape(c) == gain.shape and np.array_equal(np.asarray(c), gain)
    assert any(is_gain(c) for c in fixed.consts)
    tuned = lambda w, k: jl.simulate(plant, jl.with_weights(ctrl, W=w), 3, k).u
    assert not any(is_gain(c) for c in jax.make_jaxpr(tuned)(0.1, keys[0]).consts)
    u_vmap = jax.jit(jax.vmap(run))(keys)
    u_traced = jax.jit(jax.vmap(tuned, in_axes=(None, 0)))(0.1, keys)
    for i, k in enumerate(keys):
        u_eager = np.asarray(run(k))
        assert np.max(np.abs(u_eager)) > 0.15 - 1e-9    # the bound is reached
        np.testing.assert_allclose(u_vmap[i], u_eager, rtol=0, atol=1e-12)
        np.testing.assert_allclose(u_traced[i], u_eager, rtol=0, atol=1e-12)


def test_ilo_ptp_converges_to_points():
    """The ILO (4.31)-(4.33) (jl.LearningObserver, alias "ilo") with PTP points: error at the
    points → 0 (Theorem 4.2)."""
    pts = [[(5, 0.5), (10, 1.0), (15, 0.2)]]
    plant = jl.LinearPlant(jl.StateSpace(A * 1.05, B * 1.2, C), N=N)
    ctrl = jl.ILMPC(jl.StateSpace(A, B, C), points=pts, N=N, p=8, m=4, R=0.0, P=0.05, S=0.0,
                    W=0.0, K=kalman(A, B, C), observer=jl.LearningObserver())
    rec = jl.simulate(plant, ctrl, 40, jax.random.key(0))
    assert float(rec.error_max[-1]) < 1e-6 * float(rec.error_max[0])
    # e is zero off the points
    mask = np.zeros((N, 1))
    mask[[4, 9, 14]] = 1
    assert np.all(np.asarray(rec.e)[:, mask[:, 0] == 0] == 0)


def test_measured_disturbance_feedforward_helps():
    """(2.60)-(2.62): a measured state disturbance through Bd is compensated better when
    the controller knows Bd (perfect model, non-repetitive disturbance in batch 3)."""
    Bd = np.array([[0.5], [0.2]])
    sys = jl.StateSpace(A, B, C, Bd=Bd)
    dist = jl.Disturbance(1.0, at=4, channel="state", batches=3, measured=True)
    plant = jl.LinearPlant(sys, N=N, disturbances=(dist,))
    kw = dict(reference=R_REF, p=8, m=3, W=0.1, K=kalman(A, B, C))
    with_ff = jl.simulate(plant, jl.ILMPC(sys, pd=1, **kw), 4, jax.random.key(0))
    no_ff = jl.simulate(plant, jl.ILMPC(jl.StateSpace(A, B, C), **kw), 4, jax.random.key(0))
    assert float(with_ff.error_norm[2]) < 0.8 * float(no_ff.error_norm[2])


def test_shifted_warm_start_is_exact_on_a_perfect_model():
    """Warm start (step's shifted previous solution): with the exact model, no noise and the
    shrinking horizon p0 = m0 = N, the plan made at t−1 is optimal at t (principle of
    optimality: every cost term and constraint of (2.31)/(2.41)/(2.43) is per time step), so
    its shifted (x, y) is a fixed point of ADMM and every step t ≥ 1 stops at the first
    convergence check, with active input-rate and output bounds (3 blocks shifted)."""
    plant = CountingPlant(jnp.asarray(A), jnp.asarray(B), jnp.asarray(C), N)
    ref = np.ones((N, 1))
    ctrl = jl.ILMPC(jl.StateSpace(A, B, C), reference=ref, p=N, m=N, W=0.01, S=1e-4,
                    u_bounds=(-3.0, 0.9), du_bounds=(-0.3, 0.3), y_bounds=(-1.0, 0.95), E=100.0,
                    K=kalman(A, B, C), qp_method="general")
    rec = jl.simulate(plant, ctrl, 3, jax.random.key(0))
    assert np.all(np.asarray(rec.status) == 0)
    du = np.abs(np.asarray(rec.du))
    assert np.isclose(du.max(), 0.3, rtol=0, atol=1e-9)   # the δu bound is active
    assert float(np.max(rec.slack)) > 1e-4                 # and the soft output bound
    it = np.asarray(rec.iterations)
    check = ctrl.qp_settings.check_every
    np.testing.assert_array_equal(it[:, 1:], check)          # one ADMM block from the guess
    assert np.all(it[:, 0] >= check)
