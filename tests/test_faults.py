"""Fault injection into the closed loop (#14 items 3 and 2, "Beyond the list"): a diverging
plant, a plant that returns NaN at a given step, a controller that returns NaN, an ODE
whose integrator runs out of steps, a QP out of iterations. Each yields a status in the
record (the most severe of NONFINITE > PLANT_FAILED > the QP's), a finite applied input,
``Record.ok`` / ``Record.first_failure`` saying where, and nothing raises inside jit."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jilmpc as jl
from jilmpc.status import MAX_ITER, NONFINITE, PLANT_FAILED, SOLVED

from helpers import kalman

A = np.array([[0.8, 0.1], [0.0, 0.6]])
B = np.array([[1.0], [0.5]])
C = np.array([[1.0, 0.3]])
N = 15
R_REF = np.sin(np.linspace(0.0, 3.0, N))[:, None]


def _ilmpc(**kw):
    return jl.ILMPC(jl.StateSpace(A, B, C), reference=R_REF, p=8, m=3, W=0.1, K=kalman(A, B, C), **kw)


def _first_nonfinite(a):
    """First index along axis 1 (time) of row 0 where any entry of a (K, T, n) is not finite."""
    bad = ~np.all(np.isfinite(np.asarray(a[0])), axis=-1)
    return int(np.argmax(bad)) if bad.any() else None


def test_diverging_closed_loop_is_nonfinite_from_the_first_bad_step():
    # x(t+1) = 1000 x − u: the model's input sign is wrong, so the unconstrained ILMPC
    # pushes the output away; |y| grows ~1e3 per step and overflows near t = 103
    Nd = 120
    plant = jl.LinearPlant(jl.StateSpace([[1000.0]], [[-1.0]], [[1.0]], dt=1.0), N=Nd)
    ctrl = jl.ILMPC(jl.StateSpace([[0.5]], [[1.0]], [[1.0]], dt=1.0), np.ones((Nd, 1)), p=5, m=5,
                    noise=jl.Noise(Qx=1e-2, Qu=1e-2, Rn=1e-2))
    rec = jl.simulate(plant, ctrl, 2, jax.random.key(0))
    t_inf = _first_nonfinite(rec.y)          # y = x: x(t_inf) is the first non-finite state
    assert t_inf is not None and 1 < t_inf <= Nd
    st = np.asarray(rec.status)
    # step t_inf − 1 produced the non-finite state; from it on every step of every batch
    assert np.all(st[0, :t_inf - 1] == SOLVED)
    assert np.all(st[0, t_inf - 1:] == NONFINITE) and np.all(st[1:] == NONFINITE)
    assert np.all(np.isfinite(np.asarray(rec.u)))          # the plant was never fed NaN/inf
    assert not rec.ok
    f = rec.first_failure
    assert (f.batch, f.t, f.status, f.name, f.lane) == (1, t_inf - 1, NONFINITE, "nonfinite", ())


def _nan_map(t_bad):
    """x(t+1) = 0.8 x + 0.5 u, except NaN at the step t = t_bad under a nonzero input (so the
    zero-input batch 0 that seeds the controller stays finite)."""
    def f(t, x, u, p):
        return jnp.where((t == t_bad) & (u[0] != 0.0), jnp.nan, 0.8 * x + 0.5 * u)
    return jl.MapPlant(f, jnp.zeros(1), N=N, dt=1.0)


def test_map_plant_nan_at_a_step():
    t_bad = 7
    plant = _nan_map(t_bad)
    ctrl = jl.ILMPC(jl.StateSpace([[0.8]], [[0.5]], [[1.0]]), reference=R_REF, p=8, m=3, W=0.1,
                    K=kalman(np.array([[0.8]]), np.array([[0.5]]), np.array([[1.0]])))
    rec = jl.simulate(plant, ctrl, 3, jax.random.key(0))
    st = np.asarray(rec.status)
    assert _first_nonfinite(rec.y) == t_bad + 1                       # x(8) is the NaN
    assert np.all(st[0, :t_bad] == SOLVED) and np.all(st[0, t_bad:] == NONFINITE)
    assert np.all(st[1:] == NONFINITE)
    u = np.asarray(rec.u)
    assert np.all(np.isfinite(u))
    # the controller's u(t > 7) is NaN (it sees y = NaN): the plant holds u(7), and in later
    # batches (NaN memory from the first sample) the held input is the batch's u(−1) = 0
    np.testing.assert_array_equal(u[0, t_bad + 1:], np.broadcast_to(u[0, t_bad], u[0, t_bad + 1:].shape))
    assert np.all(u[1:] == 0.0)
    assert rec.first_failure[:3] == (1, t_bad, NONFINITE)


class _NaNRunner(jl.controllers.AbstractRunner):
    t_bad: int = eqx.field(static=True)
    code: int = eqx.field(static=True)

    def init(self, y0, d0):
        return jnp.zeros(())

    def begin(self, mem):
        return jnp.zeros(())

    def step(self, mem, bs, t, y, d):
        u = jnp.where(t >= self.t_bad, jnp.nan, 0.1 * (t + 1.0))
        info = jl.controllers.StepInfo(jnp.zeros(()), jnp.int32(self.code), jnp.int32(1))
        return bs, jnp.reshape(u, (1,)), info

    def end(self, mem, bs, y, d):
        return mem

    def target(self, mem):
        return jnp.zeros((N, 1)), jnp.ones((N, 1))


class _NaNController(jl.AbstractController):
    """u(t) = 0.1 (t + 1), NaN from t = t_bad on: a controller that breaks mid-batch; every
    step reports the QP status ``code``."""

    t_bad: int = eqx.field(static=True)
    code: int = eqx.field(static=True, default=SOLVED)
    N: int = eqx.field(static=True, default=N)
    n_u: int = eqx.field(static=True, default=1)
    n_y: int = eqx.field(static=True, default=1)
    n_d: int = eqx.field(static=True, default=0)

    def prepare(self):
        return _NaNRunner(self.t_bad, self.code)


def test_nonfinite_controller_input_never_reaches_the_plant():
    t_bad = 5
    plant = jl.LinearPlant(jl.StateSpace([[0.9]], [[1.0]], [[1.0]], dt=1.0), N=N)
    rec = jl.simulate(plant, _NaNController(t_bad), 2, jax.random.key(0))
    u = np.asarray(rec.u)[..., 0]
    held = np.r_[0.1 * np.arange(1, t_bad + 1), np.full(N - t_bad, 0.1 * t_bad)]
    np.testing.assert_allclose(u, np.broadcast_to(held, u.shape), rtol=0, atol=1e-15)
    # the plant saw only the held inputs: its output is the explicit loop's
    x, y = 0.0, [0.0]
    for ut in held:
        x = 0.9 * x + ut
        y.append(x)
    np.testing.assert_allclose(np.asarray(rec.y)[0, :, 0], y, rtol=1e-13, atol=0)
    st = np.asarray(rec.status)
    assert np.all(st[0, :t_bad] == SOLVED) and np.all(st[0, t_bad:] == NONFINITE)
    assert np.all(st[1] == NONFINITE)                      # once bad, later batches stay bad
    assert rec.first_failure[:4] == (1, t_bad, NONFINITE, "nonfinite")


def _stiff_tank(T, max_steps):
    """dx/ds = −(1 + 1e6·[s ≥ T]) x + u: an explicit solver needs ~1e6·dt steps after s = T."""
    def f(s, x, u, p):
        return -(1.0 + 1e6 * (s >= T)) * x + u
    return jl.ODEPlant(f, jnp.array([1.0]), N=N, dt=1.0, max_steps=max_steps)


def test_ode_plant_out_of_steps_is_plant_failed_and_held():
    T = 6.5
    plant = _stiff_tank(T, max_steps=64)
    ctrl = jl.ILMPC(jl.StateSpace([[0.37]], [[0.63]], [[1.0]]), reference=R_REF, p=8, m=3, W=0.1,
                    K=kalman(np.array([[0.37]]), np.array([[0.63]]), np.array([[1.0]])))
    rec = jl.simulate(plant, ctrl, 1, jax.random.key(0))         # throw=False: no raise in jit
    st = np.asarray(rec.status)
    t_fail = 6                                       # the interval [6, 7) is the first stiff one
    assert np.all(st[:, :t_fail] == SOLVED)
    assert np.all(st[:, t_fail:] == PLANT_FAILED)
    y = np.asarray(rec.y)
    assert np.all(np.isfinite(y)) and np.all(np.isfinite(np.asarray(rec.u)))
    np.testing.assert_array_equal(y[:, t_fail + 1:], y[:, t_fail:t_fail + 1].repeat(N - t_fail, 1))
    f = rec.first_failure
    assert (f.batch, f.t, f.status, f.name) == (1, t_fail, PLANT_FAILED, "plant_failed")
    # without the stiff part the same plant integrates: y = e^{−t} under u = 0 (the
    # solver's atol = 1e-8 bounds the absolute error)
    ok = jl.plants.open_loop(_stiff_tank(1e9, 64), jnp.zeros((N, 1)), jax.random.key(0), 1)[1]
    np.testing.assert_allclose(np.asarray(ok)[:, 0], np.exp(-np.arange(N + 1.0)), rtol=0, atol=1e-8)


def test_ode_plant_failure_inside_jit_returns_status():
    plant = _stiff_tank(0.0, max_steps=4)
    s = plant.reset(jax.random.key(0), 1)
    s1 = jax.jit(lambda s_: plant.step(s_, jnp.ones(1), jnp.int32(0)))(s)
    assert int(plant.status(s1)) == PLANT_FAILED
    np.testing.assert_array_equal(np.asarray(s1.x), np.asarray(s.x))


def test_record_ok_and_first_failure_on_a_vmapped_record():
    plant = jl.LinearPlant(jl.StateSpace(A, B, C, dt=1.0), N=N)
    rec = jax.vmap(lambda k: jl.simulate(plant, _ilmpc(), 2, k))(jax.random.split(jax.random.key(0), 3))
    assert rec.status.shape == (3, 2, N)
    assert rec.ok and rec.first_failure is None
    st = np.zeros((3, 2, N), np.int32)
    st[2, 1, 4], st[1, 1, 9] = PLANT_FAILED, MAX_ITER
    bad = eqx.tree_at(lambda r: r.status, rec, jnp.asarray(st))
    assert not bad.ok
    assert bad.first_failure == (2, 9, MAX_ITER, "max_iter", (1,))   # first lane wins


def test_status_severity_nonfinite_over_plant_failed_over_qp():
    # every QP step says MAX_ITER; the stiff ODE fails from t = 6 (s ≥ 6.5) on; the
    # controller's u is NaN from t = 10 on
    rec = jl.simulate(_stiff_tank(6.5, max_steps=64), _NaNController(10, MAX_ITER), 1,
                      jax.random.key(0))
    expect = [MAX_ITER] * 6 + [PLANT_FAILED] * 4 + [NONFINITE] * (N - 10)
    np.testing.assert_array_equal(np.asarray(rec.status)[0], expect)
    assert np.all(np.isfinite(np.asarray(rec.u))) and np.all(np.isfinite(np.asarray(rec.y)))


# ------------------------------------------------ weights, keys, counts, float32, tune


def test_with_weights_concrete_bad_weights_raise_naming_the_weight():
    ctrl = _ilmpc()
    for kw, match in [(dict(W=-5.0), "W must be positive semidefinite"),
                      (dict(Q=np.nan), "Q contains NaN"),
                      (dict(R=np.ones(3)), "R as a vector must have length 1"),
                      (dict(E=0.0), "E must be a positive"),
                      (dict(S=[[1.0, 2.0], [2.0, 1.0]]), r"S must be \(1, 1\)")]:
        with pytest.raises(ValueError, match=match):
            jl.with_weights(ctrl, **kw)


@pytest.mark.parametrize("name,value", [("W", -5.0), ("W", np.nan), ("Q", -1.0), ("E", 0.0),
                                        ("P", [[-1.0]])])
def test_with_weights_traced_bad_weight_raises_at_run_time(name, value):
    ctrl = _ilmpc()
    f = jax.jit(lambda w: getattr(jl.with_weights(ctrl, **{name: w}), name))
    with pytest.raises(Exception, match=f"with_weights: {name} is NaN, inf or not"):
        jax.block_until_ready(f(jnp.asarray(value)))
    good = f(0.5 * jnp.ones_like(jnp.asarray(value)))     # a valid traced weight passes unchanged
    np.testing.assert_array_equal(np.asarray(good).ravel(), 0.5)


def test_integer_key_is_jax_random_key():
    plant = jl.LinearPlant(jl.StateSpace(A, B, C, dt=1.0), N=N)
    ctrl = _ilmpc()
    a = jl.simulate(plant, ctrl, 2, 3)
    b = jl.simulate(plant, ctrl, 2, jax.random.key(3))
    np.testing.assert_array_equal(np.asarray(a.y), np.asarray(b.y))
    for bad in (2.5, True, "0", jnp.zeros(3, jnp.uint32)):
        with pytest.raises(TypeError, match="key must be a PRNG key"):
            jl.simulate(plant, ctrl, 2, bad)


def test_one_integer_rule_for_counts():
    plant = jl.LinearPlant(jl.StateSpace(A, B, C, dt=1.0), N=N)
    ctrl = _ilmpc()
    assert jl.simulate(plant, ctrl, np.int64(2), 0).status.shape == (2, N)
    for bad in (2.0, 2.7, True):
        with pytest.raises(TypeError, match="n_batches must be an integer"):
            jl.simulate(plant, ctrl, bad, 0)
    with pytest.raises(ValueError, match="n_batches must be ≥ 1"):
        jl.simulate(plant, ctrl, 0, 0)
    for bad in (2.5, 3.0):
        with pytest.raises(TypeError, match="tune: steps must be an integer"):
            jl.tune(lambda w: w ** 2, 1.0, steps=bad)
    with pytest.raises(TypeError, match="tune: key must be a PRNG key"):
        jl.tune(lambda w, k: w ** 2, 1.0, steps=1, key=1.5)
    assert jl.tune(lambda w, k: w ** 2, 1.0, steps=np.int32(2), key=0).loss.shape == (3,)


def test_tune_names_the_step_of_a_nonfinite_gradient():
    # loss √|w − w_s| is finite (0) at w = w_s and its gradient is not: starting at w = 1 with
    # w_s = 1 the gradient at step 0 is inf (the old check saw the NaN loss at step 1)
    with pytest.raises(FloatingPointError, match=r"gradient is non-finite \(norm (inf|nan)\) at step 0 "):
        jl.tune(lambda w: jnp.sqrt(jnp.abs(w["q"] - 1.0)), {"q": 1.0}, steps=3)
    # later on the path: 0·√|w − w₂| adds 0 to the loss and to the gradient everywhere but at
    # w₂ (0·inf = NaN), the iterate of step 2 of the same run without it (bitwise the same path)
    w2 = jl.tune(lambda w: (w - 2.0) ** 2, 1.0, steps=3).weights_history[2]
    with pytest.raises(FloatingPointError, match=r"non-finite \(norm nan\) at step 2 "):
        jl.tune(lambda w: (w - 2.0) ** 2 + 0.0 * jnp.sqrt(jnp.abs(w - w2)), 1.0, steps=5)


_X32 = r"""
import warnings
import jax
import jilmpc as jl
with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter("always")
    sys = jl.StateSpace([[0.9]], [[1.0]], [[1.0]], dt=1.0)
    jl.LinearPlant(sys, N=5)
    jl.LinearPlant(sys, N=5)
    jl.MapPlant(lambda t, x, u, p: x + u, [0.0], N=5)
ws = [x for x in w if issubclass(x.category, jl.Float32Warning)]
assert issubclass(jl.Float32Warning, UserWarning)
print(len(ws), "jax_enable_x64" in str(ws[0].message), ws[0].filename.endswith("test_x32.py"))
"""


def test_float32_warns_once_with_the_fix(tmp_path):
    import subprocess
    import sys
    script = tmp_path / "test_x32.py"
    script.write_text(_X32)
    env = {k: v for k, v in __import__("os").environ.items() if k != "JAX_ENABLE_X64"}
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["1", "True", "True"]


def test_sweep_takes_an_integer_seed():
    def fn(k, p):
        return jax.random.normal(k)

    a = jl.sweep(fn, 0, 4)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(jl.sweep(fn, jax.random.key(0), 4)))
    with pytest.raises(TypeError, match="sweep: key must be a PRNG key"):
        jl.sweep(fn, 1.5, 4)
