"""Tests for jilmpc.plants (linear plants with disturbances and noise; batch reactor (2.72)).

References: python-control's c2d + forced_response for the linear plants, explicit loops,
sample statistics for the noise, scipy's Radau integrator for the reactor.
"""

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jilmpc.estimation import Noise
from jilmpc.plants import Disturbance, LinearPlant, from_batch
from jilmpc.systems import StateSpace, polymul, tf2ss


def _dresp(num, den, dt, u):
    """python-control reference: ZOH-discretised TF driven by the sequence u (samples t = 0..)."""
    sysd = control.c2d(control.tf(num, den), dt, "zoh")
    return control.forced_response(sysd, np.arange(len(u)) * dt, u).outputs


def _case1_plant(N=160):
    # (2.64): 0.8/((5s+1)(3s+1)) u + 0.2/(2s+1) d¹ (every batch) + 0.2/(3s+1) d² (batch 11)
    d1 = np.sin(np.arange(N + 1) * 0.25 / 3.0)  # an arbitrary (N+1,) profile
    return LinearPlant(([0.8], polymul([5, 1], [3, 1]), 0.25), N=N, disturbances=(
        Disturbance(d1, through=([0.2], [2, 1])),
        Disturbance.step(1.0, at=40, through=([0.2], [3, 1]), batches=11),
    )), d1


def test_case1_plant_matches_control_forced_response():
    # Noise-free (2.64) with an arbitrary input: y = G u + G1 d¹ + [k = 11] G2 d², each
    # discretised by ZOH at 0.25 by python-control. Tolerance 1e-10 (expm round-off).
    N = 160
    plant, d1 = _case1_plant(N)
    rng = np.random.default_rng(0)
    u = rng.normal(size=(N, 1))
    yu = _dresp([0.8], polymul([5, 1], [3, 1]), 0.25, np.append(u[:, 0], 0.0))
    y1 = _dresp([0.2], [2, 1], 0.25, d1)
    d2 = (np.arange(N + 1) >= 40).astype(float)
    y2 = _dresp([0.2], [3, 1], 0.25, d2)
    run = jax.jit(lambda key, k, u_: plant.open_loop(key, k, u_))
    for k, expect in ((1, yu + y1), (10, yu + y1), (11, yu + y1 + y2), (12, yu + y1)):
        ym, yt = run(jax.random.key(0), k, jnp.asarray(u))
        assert yt.shape == (N + 1, 1)
        np.testing.assert_allclose(yt[:, 0], expect, rtol=0, atol=1e-10)
        np.testing.assert_allclose(ym, yt, atol=0)  # no noise


def test_mimo_2_69_plant_disturbance_on_both_outputs():
    # (2.69): 2x2 second-order TFs, d through 3/(200s²+30s+1) added to both outputs in batch 11.
    num = [[[1.9], [1.4]], [[1.2], [2.3]]]
    den = [[[240, 31, 1], [130, 23, 1]], [[180, 28, 1], [96, 20, 1]]]
    N = 100
    prof = np.where(np.arange(N + 1) >= 30, 1.0, 0.0)
    plant = LinearPlant((num, den, 1.0), N=N,
                        disturbances=(Disturbance(prof, through=([3], [200, 30, 1]), batches=[11]),))
    rng = np.random.default_rng(1)
    u = rng.normal(size=(N, 2))
    uu = np.vstack([u, [0, 0]])
    yu = np.array([[_dresp(num[i][j], den[i][j], 1.0, uu[:, j]) for j in range(2)] for i in range(2)]).sum(1)
    yd = _dresp([3], [200, 30, 1], 1.0, prof)
    for k, on in ((10, 0.0), (11, 1.0)):
        _, yt = plant.open_loop(jax.random.key(0), k, jnp.asarray(u))
        np.testing.assert_allclose(yt, yu.T + on * yd[:, None], rtol=0, atol=1e-9)


def test_state_channel_through_plant_Bd_and_measured():
    # tf2ss with n_d = 1 puts d into Bd; a state-channel Disturbance drives that column and is
    # reported by measured_disturbance. Compare with the same TF sum by python-control.
    N = 40
    sys = tf2ss([[[1.0], [0.5]]], [[[4, 1], [2, 1]]], dt=1.0, n_d=1)
    plant = LinearPlant(sys, N=N, disturbances=(
        Disturbance(2.0, at=5, channel="state", batches=from_batch(3), measured=True),))
    assert plant.n_d == 1
    u = np.cos(np.arange(N) / 4.0)[:, None]
    ref = _dresp([1.0], [4, 1], 1.0, np.append(u[:, 0], 0.0))
    refd = _dresp([0.5], [2, 1], 1.0, np.where(np.arange(N + 1) >= 5, 2.0, 0.0))
    for k, on in ((2, 0.0), (3, 1.0), (7, 1.0)):
        s = plant.reset(jax.random.key(0), k)
        np.testing.assert_allclose(plant.measured_disturbance(s, 6), [2.0 * on])
        _, yt = plant.open_loop(jax.random.key(0), k, jnp.asarray(u))
        np.testing.assert_allclose(yt[:, 0], ref + on * refd, atol=1e-10)


def test_thesis_disturbance_filters_closed_form():
    # Step responses through first-order filters at the samples: a(1 − e^{−t dt/τ}) from the step.
    N = 60
    cases = [  # (size, at, num, den, dt): Ch. 3 1/(3s+1) size 2; (4.69) 1/(5s+1) size 5 at t=35;
        (2.0, 0, [1], [3, 1], 1.0),  # Case 3 1/(2s+1)
        (5.0, 35, [1], [5, 1], 1.0),
        (1.0, 10, [1], [2, 1], 1.0),
    ]
    for size, at, num, den, dt in cases:
        d = Disturbance(size, at=at, through=(num, den))
        s = np.asarray(d.response(N, dt))
        t = np.arange(N + 1)
        expect = np.where(t >= at, size * (1 - np.exp(-(t - at) * dt / den[0])), 0.0)
        np.testing.assert_allclose(s, expect, atol=1e-12)
    # biproper filter: D + strictly proper part
    d = Disturbance(1.0, through=([2, 1], [1, 1]))
    s = np.asarray(d.response(10, 1.0))
    np.testing.assert_allclose(s, 1.0 + np.exp(-np.arange(11.0)), atol=1e-12)  # 2 − 1/(s+1)


def test_batch_rules():
    rules = [(None, [1, 1, 1, 1]), (11, [0, 1, 0, 0]), ((11, 14), [0, 1, 0, 1]),
             (from_batch(12), [0, 0, 1, 1]), (slice(11, 13), [0, 1, 1, 0])]
    ks = jnp.array([10, 11, 12, 14])
    for rule, expect in rules:
        d = Disturbance(1.0, batches=rule)
        np.testing.assert_array_equal(jax.vmap(d.active)(ks), np.array(expect, bool))
    with pytest.raises(ValueError):
        Disturbance(1.0, batches=0)
    with pytest.raises(ValueError, match="N\\+1"):
        LinearPlant(StateSpace([[0.5]], [[1.0]], [[1.0]]), N=5, disturbances=(Disturbance(np.ones(4)),))
    with pytest.raises(ValueError, match="Bd"):
        LinearPlant(StateSpace([[0.5]], [[1.0]], [[1.0]]), N=5,
                    disturbances=(Disturbance(1.0, channel="state"),))


def test_noise_statistics_and_vmap_over_keys():
    # Rn on the output, Qx on the state, Qu on the input; sample covariances over
    # 4000 batches × samples: relative error ≲ 3/sqrt(n) ≈ 2% → tolerance 6%.
    A = np.array([[0.5, 0.1], [0.0, 0.3]])
    sys = StateSpace(A, [[1.0], [0.5]], [[1.0, 0.0], [0.0, 1.0]])
    Qx = np.array([[0.04, 0.01], [0.01, 0.02]])
    Rn = np.array([0.01, 0.005])
    plant = LinearPlant(sys, N=8, noise=Noise(Qx=Qx, Qu=0.09, Rn=Rn))
    keys = jax.random.split(jax.random.key(3), 4000)
    states = jax.jit(jax.vmap(plant.reset, in_axes=(0, None)))(keys, 2)
    vn = np.asarray(states.y_noise).reshape(-1, 2)
    np.testing.assert_allclose(np.cov(vn.T), np.diag(Rn), atol=0.06 * Rn.max())
    wx = np.asarray(states.x_add).reshape(-1, 2)
    np.testing.assert_allclose(np.cov(wx.T), Qx, atol=0.06 * Qx.max())
    assert abs(np.var(np.asarray(states.u_noise)) - 0.09) < 0.06 * 0.09
    # same key → same draw; y_meas − y_true is the drawn measurement noise
    s1, s2 = plant.reset(keys[0], 1), plant.reset(keys[0], 1)
    np.testing.assert_array_equal(s1.y_noise, s2.y_noise)
    ym, yt = plant.output(s1, 3)
    np.testing.assert_allclose(ym - yt, s1.y_noise[3], atol=1e-15)
    # one step of the state recursion with all noises, explicitly
    u = jnp.array([0.7])
    x1 = plant.step(s1, u, 0).x
    np.testing.assert_allclose(x1, A @ np.zeros(2) + np.asarray(sys.B) @ (u + s1.u_noise[0]) + s1.x_add[0])


def test_protocol_under_jit_vmap_traced_batch():
    plant, _ = _case1_plant(N=20)

    @jax.jit
    def batch_output(key, k):
        return plant.open_loop(key, k, jnp.zeros((20, 1)))[1][:, 0]

    ks = jnp.array([10, 11], dtype=jnp.int32)
    ys = jax.vmap(batch_output)(jax.random.split(jax.random.key(0), 2), ks)
    assert ys.shape == (2, 21)
    assert float(jnp.max(jnp.abs(ys[1] - ys[0]))) == 0.0  # d² starts at t = 40 > N = 20
    assert plant.n_u == 1 and plant.n_y == 1 and plant.n_d == 0 and plant.dt == 0.25 and plant.N == 20
