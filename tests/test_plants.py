"""Tests for jilmpc.plants: linear plants with disturbances and noise, ODEPlant and
MapPlant, the batch reactor (2.72), linear models and step tests from a plant.

References: python-control's c2d + forced_response for the linear plants, explicit loops,
sample statistics for the noise, scipy's solve_ivp (Radau, DOP853) for the ODE plants,
central finite differences for gradients, closed forms for the linearisation.
"""

import control
import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import jilmpc as jl
from jilmpc.estimation import Noise
from jilmpc.identification import arx_second_order, identify_second_order
from jilmpc.plants import (
    BatchReactor,
    Disturbance,
    LinearPlant,
    MapPlant,
    ODEPlant,
    from_batch,
    linear_model,
    open_loop,
    step_test,
)
from jilmpc.systems import StateSpace, c2d, minimal_realization, polymul, tf2ss
from jilmpc_experiments import ch3_example

from helpers import jaxpr_eqns


def _open_loop(plant, key, k, u):
    ym, yt, _ = open_loop(plant, u, key, k)
    return ym, yt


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
    run = jax.jit(lambda key, k, u_: _open_loop(plant, key, k, u_))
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
        _, yt = _open_loop(plant, jax.random.key(0), k, jnp.asarray(u))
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
        _, yt = _open_loop(plant, jax.random.key(0), k, jnp.asarray(u))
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
    np.testing.assert_allclose(x1, A @ np.zeros(2) + np.asarray(sys.B) @ (u + s1.u_noise[0]) + s1.x_add[0],
                               rtol=0, atol=1e-15)


def test_a_zero_covariance_draws_nothing_and_leaves_the_other_draws_as_they_are():
    # each noise is drawn from its own key, so a plant without input noise (Qu = 0) draws
    # the same state and measurement noise as one with it, and draws no input noise at all
    # (two random_bits calls per batch instead of three); with no noise, none
    sys = StateSpace([[0.5, 0.1], [0.0, 0.3]], [[1.0], [0.5]], np.eye(2))
    with_u = LinearPlant(sys, N=8, noise=Noise(Qx=0.04, Qu=0.09, Rn=0.01))
    without_u = LinearPlant(sys, N=8, noise=Noise(Qx=0.04, Rn=0.01))
    key = jax.random.key(5)
    a, b = with_u.reset(key, 2), without_u.reset(key, 2)
    np.testing.assert_array_equal(b.x_add, a.x_add)
    np.testing.assert_array_equal(b.y_noise, a.y_noise)
    assert np.all(np.asarray(b.u_noise) == 0) and np.std(np.asarray(a.u_noise)) > 0.1
    draws = [sum(e.primitive.name == "random_bits" for e in jaxpr_eqns(jax.make_jaxpr(p.reset)(key, 2).jaxpr))
             for p in (with_u, without_u, LinearPlant(sys, N=8, noise=Noise()))]
    assert draws == [3, 2, 0]


def test_protocol_under_jit_vmap_traced_batch():
    # the batch number k is traced under jit + vmap and switches d² (from t = 5, batch 11
    # only) on and off: batch 11 differs from batches 10 and 12 by exactly d²'s response
    # 0.2/(3s+1) (python-control, ZOH), the others equal each other. Tolerance 1e-10.
    N = 20
    d1 = np.sin(np.arange(N + 1) * 0.25 / 3.0)
    plant = LinearPlant(([0.8], polymul([5, 1], [3, 1]), 0.25), N=N, disturbances=(
        Disturbance(d1, through=([0.2], [2, 1])),
        Disturbance.step(1.0, at=5, through=([0.2], [3, 1]), batches=11)))

    @jax.jit
    def batch_output(key, k):
        return _open_loop(plant, key, k, jnp.zeros((N, 1)))[1][:, 0]

    ks = jnp.array([10, 11, 12], dtype=jnp.int32)
    ys = np.asarray(jax.vmap(batch_output)(jax.random.split(jax.random.key(0), 3), ks))
    assert ys.shape == (3, N + 1)
    y1 = _dresp([0.2], [2, 1], 0.25, d1)
    y2 = _dresp([0.2], [3, 1], 0.25, (np.arange(N + 1) >= 5).astype(float))
    assert np.max(np.abs(y2)) > 0.1
    np.testing.assert_allclose(ys[0], y1, rtol=0, atol=1e-10)
    np.testing.assert_allclose(ys[1], y1 + y2, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(ys[2], ys[0])
    assert (plant.n_u, plant.n_y, plant.n_d, plant.dt, plant.N) == (1, 1, 0, 0.25, N)


# --- batch reactor (2.72)-(2.73) ------------------------------------------------------------


def _reactor_rhs(Tj, E_R=13550.0):
    def f(_, x):
        k = 2.53e19 * np.exp(-E_R / (x[0] + 273.15))
        return [-0.09 * (x[0] - Tj) + 1.64 * k * x[1] ** 2, -k * x[1] ** 2]

    return f


def test_batch_reactor_matches_scipy_radau():
    # ZOH jacket temperature profile over 30 min, Radau at rtol 1e-11 as the reference;
    # diffrax Tsit5 at rtol = atol = 1e-8 per interval → tolerance 1e-6 °C / mol/L.
    N = 30
    plant = BatchReactor(N=N)
    Tj = 25.0 + 15.0 * np.sin(np.arange(N) / 6.0)
    run = jax.jit(lambda u: _open_loop(plant, jax.random.key(0), 1, u))
    ym, yt = run(jnp.asarray(Tj)[:, None])
    x = np.array([25.0, 0.9])
    ref = [x[0]]
    for t in range(N):
        x = solve_ivp(_reactor_rhs(Tj[t]), (0.0, 1.0), x, method="Radau", rtol=1e-11, atol=1e-12).y[:, -1]
        ref.append(x[0])
    np.testing.assert_allclose(yt[:, 0], ref, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(ym, yt)
    # the reaction heats the reactor above the jacket at first (exothermic, e^{−E/RT})
    assert float(yt[1, 0]) > 25.4


def test_batch_reactor_deviation_variables_disturbance_and_noise_vmap():
    # u_offset = y_offset = 25: protocol signals are deviations. Case 3's disturbance:
    # a step through 1/(2s+1) added to the output from batch 8 on; Rn on the measurement.
    N = 12
    dist = Disturbance(1.0, at=3, through=([1], [2, 1]), batches=from_batch(8))
    plant = BatchReactor(N=N, u_offset=25.0, y_offset=25.0, disturbances=(dist,), noise=Noise(Rn=1e-4))
    u = jnp.ones((N, 1))  # T_j = 26 °C

    @jax.jit
    def batch(key, k):
        return _open_loop(plant, key, k, u)

    keys = jax.random.split(jax.random.key(0), 3)
    ym, yt = jax.vmap(batch)(keys, jnp.array([7, 8, 9], dtype=jnp.int32))
    t = np.arange(N + 1)
    bump = np.where(t >= 3, 1 - np.exp(-(t - 3) / 2.0), 0.0)
    np.testing.assert_allclose(yt[1, :, 0] - yt[0, :, 0], bump, atol=1e-12)
    np.testing.assert_allclose(yt[2], yt[1], atol=1e-12)
    noise = np.asarray(ym - yt)
    assert 0.003 < noise.std() < 0.02 and np.all(noise[0] != noise[1])
    np.testing.assert_allclose(yt[0, :, 0], plant.response(u[:, 0])[:, 0], atol=1e-12)


def test_arx_second_order_recovers_exact_difference_equation():
    a1, a2, b1, b2 = -1.2, 0.35, 0.3, 0.1
    u = np.random.default_rng(0).normal(size=30)
    y = np.zeros(31)
    for t in range(30):
        y[t + 1] = -a1 * y[t] - a2 * (y[t - 1] if t else 0) + b1 * u[t] + b2 * (u[t - 1] if t else 0)
    m = arx_second_order(u, y, dt=1.0)
    np.testing.assert_allclose(m.den, (1.0, a1, a2), atol=1e-10)
    np.testing.assert_allclose(m.num, (b1, b2), atol=1e-10)
    # its StateSpace has the same transfer function
    z = 1.3 + 0.2j
    sys = m.sys
    G = (np.asarray(sys.C) @ np.linalg.solve(z * np.eye(2) - np.asarray(sys.A), np.asarray(sys.B)))[0, 0]
    assert abs(G - (b1 * z + b2) / (z**2 + a1 * z + a2)) < 1e-12


def test_identification_without_reaction_is_the_exact_foh_model():
    # C_A(0) = 0 leaves dT/dt = −0.09 (T − T_j): with the one-sample-late FOH input the exact
    # discrete model is (b1 z + b2)/(z (z − e^{−0.09})), b1 = 1 − (1 − e^{−0.09})/0.09,
    # b2 = 1 − e^{−0.09} − b1 (tolerance 1e-7: integrator error).
    m = step_test(BatchReactor(CA0=0.0), step=1.0, u0=25.0, n_samples=20, hold="foh")
    p = np.exp(-0.09)
    b1 = 1 - (1 - p) / 0.09
    np.testing.assert_allclose(m.num, (b1, (1 - p) - b1), atol=1e-7)
    np.testing.assert_allclose(m.den, (1.0, -p, 0.0), atol=1e-7)


def test_identification_reproduces_thesis_model_2_74():
    # Step of T_j from 25 °C to 26 °C (T(0) = 25 °C, C_A(0) = 0.9), 1-min samples, 40 samples,
    # baseline (T_j ≡ 25 °C) subtracted, one-sample-late FOH input. We obtain
    #   (0.0444 z + 0.0445) / (z² − 0.8978 z − 0.0130)      (ours)
    #   (0.0436 z + 0.0425) / (z² − 0.9153 z + 0.0013)      (2.74)
    # Same structure (b1 ≈ b2, one dominant pole ≈ e^{−0.09}, a second pole near 0, unit
    # gain); the thesis's exact experiment (integrator, input interpolation, fit window) is
    # not stated, so the tolerances are those differences (≤ 0.002 on b, ≤ 0.02 on a).
    m = step_test(BatchReactor(), step=1.0, u0=25.0, n_samples=40, hold="foh")
    thesis_num, thesis_den = (0.0436, 0.0425), (1.0, -0.9153, 0.0013)
    assert abs(m.num[0] - thesis_num[0]) < 0.0015 and abs(m.num[1] - thesis_num[1]) < 0.0025
    assert abs(m.den[1] - thesis_den[1]) < 0.02 and abs(m.den[2] - thesis_den[2]) < 0.02
    assert abs(m.gain - 1.0) < 0.01
    poles = np.roots(m.den)
    # (2.74)'s poles are 0.9139 and 0.0014; ours 0.9120 and −0.0142
    assert abs(max(abs(poles)) - 0.9139) < 0.005 and min(abs(poles)) < 0.02
    # the thesis model's realisation (3.32) has transfer function (2.74)
    sys = ch3_example.reactor_model_thesis()
    A, B, C = (np.asarray(v) for v in (sys.A, sys.B, sys.C))
    np.testing.assert_allclose(np.poly(A), thesis_den, atol=2e-5)
    # numerator c1 z + c2 a21 of C (zI − A)⁻¹ B: 0.0436 z + 1.36·0.0313 = 0.0436 z + 0.04257
    num = [float(C[0, 0]), float(C[0, 1] * A[1, 0])]
    np.testing.assert_allclose(num, thesis_num, atol=1.5e-4)


# --- ODEPlant, MapPlant ---------------------------------------------------------------------


def _vdp(s, x, u, p):
    """A forced, time-varying Van der Pol oscillator (not in the thesis)."""
    return jnp.stack([x[1], p["mu"] * (1.0 - x[0] ** 2) * x[1] - x[0] + u[0] + 0.3 * jnp.sin(s)])


def _vdp_np(mu, u0):
    return lambda s, x: [x[1], mu * (1.0 - x[0] ** 2) * x[1] - x[0] + u0 + 0.3 * np.sin(s)]


def _vdp_plant(mu=0.8, **kw):
    kw = dict(N=25, dt=0.4, output=lambda x: x[:1], params=dict(mu=mu), rtol=1e-11, atol=1e-11) | kw
    return ODEPlant(_vdp, jnp.array([1.0, 0.0]), **kw)


def _vdp_reference(u, mu=0.8, dt=0.4, gate_until=None):
    x, ys = np.array([1.0, 0.0]), [1.0]
    for t, ut in enumerate(u):
        ua = 0.0 if gate_until is not None and t * dt < gate_until else ut
        x = solve_ivp(_vdp_np(mu, ua), (t * dt, (t + 1) * dt), x, method="DOP853", rtol=1e-12,
                      atol=1e-13).y[:, -1]
        ys.append(x[0])
    return np.array(ys)


def test_odeplant_matches_solve_ivp_each_interval():
    # Each interval [t dt, (t+1) dt] integrated with u held and the field's own time s:
    # DOP853 at rtol 1e-12 against diffrax at 1e-11 (Tsit5, and Kvaerno5 passed as an object).
    u = np.cos(np.arange(25) / 3.0)
    ref = _vdp_reference(u)
    for kw, tol in ((dict(), 1e-8), (dict(solver=diffrax.Kvaerno5()), 1e-7)):
        plant = _vdp_plant(**kw)
        ym, yt, d = jax.jit(open_loop)(plant, jnp.asarray(u)[:, None], jax.random.key(0), 1)
        np.testing.assert_allclose(yt[:, 0], ref, rtol=0, atol=tol)
        np.testing.assert_array_equal(ym, yt)
        assert d.shape == (26, 0)
    # a constant step-size controller is passed through (RK4-like accuracy at dt0 = dt/40)
    plant = _vdp_plant(rtol=None, atol=None, stepsize_controller=diffrax.ConstantStepSize(), dt0=0.01)
    _, yt, _ = open_loop(plant, jnp.asarray(u)[:, None], jax.random.key(0), 1)
    np.testing.assert_allclose(yt[:, 0], ref, rtol=0, atol=1e-8)


def test_odeplant_gate_offsets_and_response():
    # gate(u, s) closes the input on intervals starting before s = 2.0; offsets shift u and y.
    u = 0.5 + np.sin(np.arange(25) / 4.0)

    def gate(ua, s):
        return jnp.where(s >= 2.0 - 1e-9, ua, 0.0)

    plant = _vdp_plant(gate=gate, u_offset=0.25, y_offset=1.0)
    _, yt, _ = open_loop(plant, jnp.asarray(u)[:, None] - 0.25, jax.random.key(0), 1)
    ref = _vdp_reference(u, gate_until=2.0)
    np.testing.assert_allclose(yt[:, 0], ref - 1.0, rtol=0, atol=1e-8)
    np.testing.assert_allclose(plant.response(u - 0.25)[:, 0], yt[:, 0], atol=1e-12)
    np.testing.assert_allclose(plant.applied_input(jnp.array([0.0]), 4), [0.0])  # s = 1.6
    np.testing.assert_allclose(plant.applied_input(jnp.array([0.0]), 5), [0.25])  # s = 2.0


def test_odeplant_grad_of_simulate_against_finite_differences():
    # d/dmu of a closed-loop loss through jl.simulate (diffrax inside lax.scan inside the
    # batch scan) and of an open-loop loss, against central differences (h = 1e-5).
    model = linear_model(_vdp_plant(), [0.0, 0.0], [0.0])
    ctrl = jl.ILMPC(model, reference=0.3 * np.ones((25, 1)), p=10, m=3, Q=1.0, W=0.1,
                    noise=Noise(Qx=0.01, Qu=0.01, Rn=1e-3))

    def loss(mu):
        rec = jl.simulate(_vdp_plant(mu=mu, rtol=1e-10, atol=1e-10), ctrl, 2, jax.random.key(0))
        return jnp.sum(rec.error_norm**2)

    def loss_open(mu):
        _, yt, _ = open_loop(_vdp_plant(mu=mu), jnp.full((25, 1), 0.2), jax.random.key(0), 1)
        return jnp.sum(yt**2)

    for f, rtol in ((loss_open, 1e-6), (loss, 1e-4)):
        vg = jax.jit(jax.value_and_grad(f))   # one compile gives values and gradient; mu traced
        g = float(vg(jnp.asarray(0.8))[1])
        h = 1e-5
        fd = (float(vg(jnp.asarray(0.8 + h))[0]) - float(vg(jnp.asarray(0.8 - h))[0])) / (2 * h)
        assert abs(g - fd) <= rtol * abs(fd), (g, fd)


def _mapf(t, x, u, p):
    return jnp.stack([p[0] * x[0] + 0.1 * jnp.tanh(x[1]) + u[0], p[1] * x[1] - 0.05 * x[0] ** 2 + 0.5 * u[0]])


def test_mapplant_matches_explicit_loop_with_noise_and_disturbance():
    # x(t+1) = f(t, x, u + w^u) + w^x + state disturbance, y = h(x) − y_offset + output
    # disturbance, y_meas = y + n: an explicit Python loop over the draws of reset.
    N = 15
    dist = (Disturbance(0.5, at=4, batches=from_batch(2)),
            Disturbance(0.2, at=2, channel="state", direction=[1.0, 0.0], measured=True))
    plant = MapPlant(_mapf, jnp.array([0.2, -0.1]), N=N, output=lambda x: jnp.stack([x[0] + x[1] ** 2]),
                     params=jnp.array([0.9, 0.7]), y_offset=0.1, disturbances=dist,
                     noise=Noise(Qx=1e-3, Qu=1e-2, Rn=1e-4))
    assert (plant.n_x, plant.n_u, plant.n_y, plant.n_d) == (2, 1, 1, 1)
    u = np.sin(np.arange(N) / 2.0)
    key = jax.random.key(7)
    for k in (1, 2):
        s = plant.reset(key, k)
        ym, yt, d = open_loop(plant, jnp.asarray(u)[:, None], key, k)
        x = np.array([0.2, -0.1])
        p = np.array([0.9, 0.7])
        for t in range(N + 1):
            y = x[0] + x[1] ** 2 - 0.1 + (0.5 if (k >= 2 and t >= 4) else 0.0)
            np.testing.assert_allclose(yt[t, 0], y, atol=1e-12)
            np.testing.assert_allclose(ym[t, 0], y + float(s.y_noise[t, 0]), atol=1e-12)
            np.testing.assert_allclose(d[t, 0], 0.2 if t >= 2 else 0.0, atol=1e-15)
            if t < N:
                ua = u[t] + float(s.u_noise[t, 0])
                x = np.array([p[0] * x[0] + 0.1 * np.tanh(x[1]) + ua,
                              p[1] * x[1] - 0.05 * x[0] ** 2 + 0.5 * ua])
                x = x + np.asarray(s.x_add[t])
        assert float(jnp.std(s.x_add[:, 1])) > 0.0   # the drawn state noise
    # without noise, x_add is the state disturbance alone
    quiet = MapPlant(_mapf, jnp.array([0.2, -0.1]), N=N, params=jnp.array([0.9, 0.7]), disturbances=dist)
    xa = np.asarray(quiet.reset(key, 1).x_add)
    np.testing.assert_array_equal(xa, np.stack([np.where(np.arange(N) >= 2, 0.2, 0.0), np.zeros(N)], 1))


def test_plants_vmap_over_keys_and_traced_batch():
    plant = MapPlant(_mapf, jnp.zeros(2), N=10, params=jnp.array([0.9, 0.7]), noise=Noise(Rn=0.01),
                     disturbances=(Disturbance(1.0, batches=3),))
    keys = jax.random.split(jax.random.key(0), 4)
    run = jax.jit(jax.vmap(lambda key, k: open_loop(plant, jnp.ones((10, 1)), key, k)[:2]))
    ym, yt = run(keys, jnp.array([1, 2, 3, 4], dtype=jnp.int32))
    assert ym.shape == (4, 11, 2)
    np.testing.assert_allclose(yt[2] - yt[1], 1.0, atol=1e-12)   # batch 3 only
    np.testing.assert_allclose(yt[3], yt[1], atol=0)
    assert float(jnp.std(ym - yt)) > 0.05


def test_ode_plant_forward_mode_adjoint():
    """adjoint=diffrax.ForwardMode() lets jax.jvp through the integration (the default
    RecursiveCheckpointAdjoint is reverse-only: forward_mode False, jax.jvp raises): the JVP
    of the outputs in mu and in the inputs equals reverse mode's gradient under the default
    adjoint, to 1e-8 relative (both differentiate the same adaptive steps, which at rtol
    1e-11 are accurate to ~1e-10 of the outputs' scale)."""
    u = jnp.asarray(0.5 * np.sin(np.arange(25) / 3.0))[:, None]
    du = jnp.asarray(np.cos(np.arange(25) / 4.0))[:, None]
    key = jax.random.key(0)

    def outputs(plant_of, mu, u):
        return jnp.sum(jl.plants.open_loop(plant_of(mu), u, key, 1)[1][:, 0] ** 2)

    fwd = lambda mu: _vdp_plant(mu, adjoint=diffrax.ForwardMode())
    rev = lambda mu: _vdp_plant(mu)
    assert fwd(0.8).forward_mode and not rev(0.8).forward_mode
    tangent = jax.jit(lambda mu, u: jax.jvp(lambda m, v: outputs(fwd, m, v), (mu, u),
                                            (jnp.ones(()), du))[1])(jnp.asarray(0.8), u)
    g_mu, g_u = jax.jit(jax.grad(lambda m, v: outputs(rev, m, v), argnums=(0, 1)))(
        jnp.asarray(0.8), u)
    want = float(g_mu) + float(jnp.sum(g_u * du))
    assert abs(float(tangent) - want) <= 1e-8 * abs(want), (float(tangent), want)
    with pytest.raises(TypeError, match="custom_vjp"):
        jax.jvp(lambda m: outputs(rev, m, u), (jnp.asarray(0.8),), (jnp.ones(()),))
    with pytest.raises(TypeError, match="diffrax adjoint"):
        _vdp_plant(adjoint="forward")


def test_ode_and_map_plant_bad_input():
    f = _vdp
    x0 = jnp.array([1.0, 0.0])
    with pytest.raises(ValueError, match="must return shape"):
        ODEPlant(lambda s, x, u, p: x[:1], x0, N=5, dt=0.1)
    with pytest.raises(TypeError, match="n_u"):
        ODEPlant(lambda s, x, u, p: x + u @ jnp.ones((2, 2)), x0, N=5, dt=0.1)
    with pytest.raises(TypeError, match="diffrax solver object"):
        ODEPlant(f, x0, N=5, dt=0.1, params=dict(mu=1.0), solver="tsit5")
    with pytest.raises(ValueError, match="not both"):
        ODEPlant(f, x0, N=5, dt=0.1, params=dict(mu=1.0), rtol=1e-6,
                 stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-6))
    with pytest.raises(ValueError, match="dt must be a positive"):
        ODEPlant(f, x0, N=5, dt=0.0, params=dict(mu=1.0))
    with pytest.raises(ValueError, match="N must be"):
        ODEPlant(f, x0, N=0, dt=0.1, params=dict(mu=1.0))
    with pytest.raises(ValueError, match="gate"):
        ODEPlant(f, x0, N=5, dt=0.1, params=dict(mu=1.0), gate=lambda u, s: jnp.zeros(3))
    with pytest.raises(ValueError, match="output"):
        ODEPlant(f, x0, N=5, dt=0.1, params=dict(mu=1.0), output=lambda x: x[0])
    with pytest.raises(ValueError, match="columns"):
        ODEPlant(f, x0, N=5, dt=0.1, params=dict(mu=1.0), output=np.ones((1, 3)))
    with pytest.raises(TypeError, match="noise"):
        ODEPlant(f, x0, N=5, dt=0.1, params=dict(mu=1.0), noise=0.1)
    with pytest.raises(ValueError, match="u_offset"):
        ODEPlant(f, x0, N=5, dt=0.1, params=dict(mu=1.0), u_offset=[0.0, 1.0])
    with pytest.raises(ValueError, match="NaN"):
        MapPlant(_mapf, [0.0, np.nan], N=5, params=jnp.ones(2))
    with pytest.raises(TypeError, match="callable"):
        MapPlant("f", [0.0, 0.0], N=5)
    plant = _vdp_plant()
    with pytest.raises(ValueError, match="hold"):
        plant.response(np.zeros(4), hold="cubic")
    with pytest.raises(ValueError, match="n_u = 1"):
        plant.response(np.zeros((4, 2)))


# --- models from a plant --------------------------------------------------------------------


def test_linear_model_of_ode_map_and_linear_plants():
    # Tank dh/dt = (q − a√h)/S at (h, q) = (1, a): A_c = −a/(2S√h), B_c = 1/S; ZOH closed form.
    a, S, dt = 0.5, 2.0, 0.5
    tank = ODEPlant(lambda s, h, q, p: (q - p["a"] * jnp.sqrt(h)) / p["S"], jnp.array([1.0]), N=10,
                    dt=dt, params=dict(a=a, S=S))
    m = linear_model(tank, [1.0], [a])
    Ac, Bc = -a / (2 * S), 1.0 / S
    np.testing.assert_allclose(m.A, [[np.exp(Ac * dt)]], rtol=1e-14)
    np.testing.assert_allclose(m.B, [[(np.exp(Ac * dt) - 1) / Ac * Bc]], rtol=1e-12)
    np.testing.assert_allclose(m.C, [[1.0]])
    assert m.dt == dt
    inc = linear_model(tank, [1.0], [a], augmented=True)
    np.testing.assert_allclose(inc.A, jl.incremental(m).A, atol=0)
    # linear field A x + B u with an unobservable state: c2d as python-control, then minreal
    A = np.array([[-1.0, 0.5, 0.0], [0.0, -2.0, 0.0], [0.0, 0.0, -3.0]])
    B = np.array([[0.0], [1.0], [1.0]])
    C = np.array([[1.0, 0.0, 0.0]])
    lin = ODEPlant(lambda s, x, u, p: p[0] @ x + p[1] @ u, jnp.zeros(3), N=5, dt=0.2,
                   params=(jnp.asarray(A), jnp.asarray(B)), output=C)
    full = linear_model(lin, np.zeros(3), [0.0], minimal=False)
    ref = control.c2d(control.ss(A, B, C, 0), 0.2, "zoh")
    np.testing.assert_allclose(full.A, ref.A, atol=1e-12)
    np.testing.assert_allclose(full.B, ref.B, atol=1e-12)
    small = linear_model(lin, np.zeros(3), [0.0])
    assert small.n_x == 2
    np.testing.assert_allclose(jl.markov_parameters(small, 6), jl.markov_parameters(full, 6), atol=1e-12)
    # MapPlant: the Jacobians of the map itself, no discretisation
    mp = MapPlant(_mapf, jnp.zeros(2), N=5, params=jnp.array([0.9, 0.7]))
    mm = linear_model(mp, [0.5, 0.2], [0.0], minimal=False)
    np.testing.assert_allclose(mm.A, [[0.9, 0.1 / np.cosh(0.2) ** 2], [-0.05, 0.7]], atol=1e-14)
    np.testing.assert_allclose(mm.B, [[1.0], [0.5]], atol=0)
    # a LinearPlant gives its own system back (minimal)
    lp = LinearPlant(StateSpace([[0.5]], [[1.0]], [[2.0]]), N=4)
    np.testing.assert_allclose(linear_model(lp, None, None).C, [[2.0]])
    np.testing.assert_allclose(minimal_realization(c2d(A, B, C, dt=0.2)).A, small.A, atol=1e-12)
    with pytest.raises(ValueError, match="x_op"):
        linear_model(tank, [1.0, 2.0], [a])
    with pytest.raises(TypeError, match="ODEPlant"):
        linear_model(object(), [1.0], [a])


def test_step_test_recovers_a_second_order_map_plant():
    # y(t+1) = 1.2 y(t) − 0.35 y(t−1) + 0.3 u(t) + 0.1 u(t−1) as a 2-state MapPlant, step from u0:
    # the exact coefficients (a1, a2) = (−1.2, 0.35), (b1, b2) = (0.3, 0.1); and the generic
    # identify_second_order on the same response given as an array.
    A = jnp.array([[1.2, -0.35], [1.0, 0.0]])
    plant = MapPlant(lambda t, x, u, p: A @ x + jnp.array([1.0, 0.0]) * u[0], jnp.zeros(2), N=30,
                     output=lambda x: jnp.stack([0.3 * x[0] + 0.1 * x[1]]))
    m = step_test(plant, step=2.0, u0=0.0, n_samples=30)
    np.testing.assert_allclose(m.den, (1.0, -1.2, 0.35), atol=1e-10)
    np.testing.assert_allclose(m.num, (0.3, 0.1), atol=1e-10)
    assert isinstance(m.sys, StateSpace) and m.sys.dt == 1.0
    y = plant.response(np.full(30, 2.0))[:, 0]
    m2 = identify_second_order(np.asarray(y), step=2.0)
    np.testing.assert_allclose(m2.num, m.num, atol=1e-12)
    with pytest.raises(ValueError, match="foh"):
        step_test(plant, hold="foh")
    with pytest.raises(TypeError, match="ODEPlant or MapPlant"):
        step_test(LinearPlant(StateSpace([[0.5]], [[1.0]], [[2.0]]), N=4))
