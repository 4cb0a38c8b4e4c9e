"""jl.tune: positivity transforms, convergence on a closed-form problem, and the
closed-loop tuning gradient against central finite differences (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jilmpc as jl
from jilmpc.controllers import ILMPC
from jilmpc.estimation import Noise
from jilmpc.simulate import simulate
from jilmpc.tune import (
    CHOLESKY,
    IDENTITY,
    LOG,
    SOFTPLUS,
    closed_loop_loss,
    from_unconstrained,
    mean_over_realisations,
    to_unconstrained,
    tune,
    with_weights,
)
from jilmpc_experiments import run_experiment

from helpers import LinearTestPlant, assert_thesis_rows_resolve


def test_transforms_round_trip_and_positive():
    rng = np.random.default_rng(0)
    M = rng.normal(size=(3, 3))
    M = M @ M.T + 0.5 * np.eye(3)
    w = {"q": jnp.asarray(0.3), "v": jnp.asarray([1e-3, 2.0, 40.0]), "M": jnp.asarray(M)}
    tr = {"q": LOG, "v": SOFTPLUS, "M": CHOLESKY}
    th = to_unconstrained(w, tr)
    back = from_unconstrained(th, tr)
    for name in w:
        np.testing.assert_allclose(back[name], w[name], rtol=1e-12, atol=1e-14)
    # any θ maps to a positive weight / SPD matrix
    th2 = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=np.shape(a)) * 5.0), th)
    w2 = from_unconstrained(th2, tr)
    assert float(w2["q"]) > 0 and np.all(np.asarray(w2["v"]) > 0)
    assert np.min(np.linalg.eigvalsh(np.asarray(w2["M"]))) > 0
    np.testing.assert_array_equal(from_unconstrained(jnp.asarray(-2.0), IDENTITY), -2.0)


def test_tune_converges_to_closed_form_optimum():
    # loss(q, r) = (q - 2)^2 + (log r - log 0.5)^2 : optimum q = 2, r = 0.5
    loss = lambda w: (w["q"] - 2.0) ** 2 + (jnp.log(w["r"]) - jnp.log(0.5)) ** 2
    res = tune(loss, {"q": 1.0, "r": 3.0}, optimizer=optax.adam(0.05), steps=300)
    assert res.loss.shape == (301,) and res.grad_norm.shape == (300,)
    assert res.weights_history["q"].shape == (301,)
    np.testing.assert_allclose(float(res.weights["q"]), 2.0, rtol=1e-3)
    np.testing.assert_allclose(float(res.weights["r"]), 0.5, rtol=1e-3)
    assert res.loss[-1] < 1e-5 < res.loss[0]
    assert float(res.best_weights["q"]) == pytest.approx(float(res.weights["q"]), rel=1e-3)


def test_tune_rejects_nonpositive_init_and_uses_keys():
    with pytest.raises(ValueError, match="must be > 0"):
        tune(lambda w: w ** 2, -1.0, steps=1)
    seen = []
    res = tune(lambda w, k: w * jax.random.normal(k, ()) ** 2, 1.0, steps=3, key=jax.random.key(0),
               resample=True, jit=False, callback=lambda s, w, v: seen.append(v))
    assert len(seen) == 3 and len(set(seen)) == 3  # fresh key per step
    fixed = tune(lambda w, k: w * jax.random.normal(k, ()) ** 2, 1.0, steps=2,
                 key=jax.random.key(0), optimizer=optax.sgd(0.0))
    assert fixed.loss[0] == fixed.loss[1] == fixed.loss[2]  # same training realisation each step
    assert res.loss.shape == (4,)


# --- closed loop: small constrained ILMPC on a mismatched plant with noise ------------------


def _case():
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[1.0, 0.0]])
    N = 10
    plant = LinearTestPlant(1.05 * A, B, C, N, d=[0.1], sigma=0.01)
    r = np.sin(np.linspace(0.0, 3.0, N))[:, None]
    ctrl = ILMPC(jl.StateSpace(A, B, C, dt=1.0), reference=r, p=4, m=2, W=0.1, S=0.01,
                    E=100.0, u_bounds=(-0.6, 0.6), noise=Noise(Qx=0.1, Qu=1e-4, Rn=1e-3))
    return plant, ctrl


def test_closed_loop_gradient_matches_finite_differences_and_tuning_lowers_loss():
    plant, ctrl = _case()
    design = lambda w: with_weights(ctrl, W=w["W"], S=w["S"])
    loss = closed_loop_loss(design, plant, 3, n_realisations=2, roughness=0.1)
    key = jax.random.key(1)
    w0 = {"W": jnp.asarray(0.1), "S": jnp.asarray(0.01)}
    res = tune(loss, w0, key=key, steps=3, optimizer=optax.adam(0.3))
    assert res.loss[-1] < res.loss[0]  # a run lowers the training loss
    # Adam's first step in θ = log W is −lr·sign(∂loss/∂θ) exactly (bias-corrected m̂/√v̂ = ±1)
    g0 = float(res.grads["W"][0])
    np.testing.assert_allclose(float(res.weights_history["W"][1]), 0.1 * np.exp(-0.3 * np.sign(g0)),
                               rtol=1e-6)

    # the same loss written out by hand (vmap over the two realisations), plus max |u|
    @jax.jit
    def f(th):
        w = from_unconstrained(th, LOG)
        recs = jax.vmap(lambda k: simulate(plant, design(w), 3, k))(jax.random.split(key, 2))
        du = recs.u[:, :, 1:] - recs.u[:, :, :-1]
        val = (jnp.sum(recs.e ** 2) + 0.1 * jnp.sum(du ** 2)) / 2
        return val, jnp.max(jnp.abs(recs.u)), jnp.max(recs.status)

    th0 = to_unconstrained(w0, LOG)
    val0, umax, status = f(th0)
    assert float(umax) == pytest.approx(0.6, abs=1e-6)  # the input bound is active: constrained
    assert int(status) == 0
    assert float(val0) == pytest.approx(res.loss[0], rel=1e-12)
    # gradient at step 0 (w.r.t. θ = log w) against central differences
    for name in w0:
        h = 1e-4  # step in log-weight: truncation O(h^2) ~ 1e-8 relative, rounding ~ 1e-16/h
        tp = dict(th0, **{name: th0[name] + h})
        tm = dict(th0, **{name: th0[name] - h})
        fd = (f(tp)[0] - f(tm)[0]) / (2 * h)
        np.testing.assert_allclose(float(res.grads[name][0]), float(fd), rtol=1e-4)


def test_mean_over_realisations_one_key_and_many():
    # n = 1 calls the function directly on split(key, 1)[0], n = 3 vmaps it: both are the
    # mean of an explicit loop over the keys, in value and gradient, and n = 1 equals the
    # size-1 vmap that n > 1 would take
    one = lambda w, k: jnp.sin(w["a"] * jax.random.normal(k, (3,))).sum() * w["b"] ** 2
    w0, key = {"a": jnp.asarray(0.7), "b": jnp.asarray(1.3)}, jax.random.key(5)
    vmapped = lambda w, n: jnp.mean(jax.vmap(one, in_axes=(None, 0))(w, jax.random.split(key, n)))
    for n in (1, 3):
        v, g = jax.value_and_grad(lambda w, n=n: mean_over_realisations(one, w, key, n))(w0)
        keys = jax.random.split(key, n)
        loop = np.mean([float(one(w0, k)) for k in keys])
        np.testing.assert_allclose([float(v), float(vmapped(w0, n))], loop, rtol=1e-14)
        grads = [jax.grad(one)(w0, k) for k in keys]
        for name in w0:
            np.testing.assert_allclose(float(g[name]), np.mean([float(d[name]) for d in grads]),
                                       rtol=1e-14)
    # closed_loop_loss (which takes its mean over realisations from this function) checks
    # the count when the loss is built
    plant, ctrl = _case()
    for bad, err in ((0, ValueError), (2.0, TypeError)):
        with pytest.raises(err, match="n_realisations"):
            closed_loop_loss(lambda w: with_weights(ctrl, W=w), plant, 2, n_realisations=bad)


def test_per_batch_remat_same_gradient_less_memory():
    """simulate(remat=True) / closed_loop_loss(remat="batch"): jax.checkpoint over batches
    gives the gradient of the plain loss (to 1e-12) with a smaller compiled temporary
    buffer (XLA's memory analysis of the jitted value_and_grad), K = 16 batches; the saved
    QP solutions (jl.qp.SOLUTION_NAME) keep every solver loop out of the recomputation: the
    remat program has one while loop more than the plain one, the batch's time-step scan
    that it runs again (without the policy it held the solvers' loops twice: 31 against 20).
    remat="realisation" (each realisation's simulation checkpointed; lowered only) recomputes
    four of the simulation's scans and none of the solvers' loops: four while loops more
    than the plain program (without the policy, 15 more)."""
    plant, ctrl = _case()
    design = lambda w: with_weights(ctrl, W=w["W"], S=w["S"])
    w0 = {"W": jnp.asarray(0.1), "S": jnp.asarray(0.01)}
    key = jax.random.key(1)
    out = {}
    for remat in (False, "batch"):
        loss = closed_loop_loss(design, plant, 16, n_realisations=2, roughness=0.1, remat=remat,
                                gradient="reverse")
        lowered = jax.jit(jax.value_and_grad(loss)).lower(w0, key)
        compiled = lowered.compile()
        out[remat] = (compiled(w0, key), compiled.memory_analysis().temp_size_in_bytes,
                      lowered.as_text().count("stablehlo.while"))
    (v0, g0), temp0, loops0 = out[False]
    (v1, g1), temp1, loops1 = out["batch"]
    loss = closed_loop_loss(design, plant, 16, n_realisations=2, roughness=0.1,
                            remat="realisation")
    loops2 = jax.jit(jax.value_and_grad(loss)).lower(w0, key).as_text().count("stablehlo.while")
    assert loops1 == loops0 + 1 and loops2 == loops0 + 4 and loops0 > 0, (loops0, loops1, loops2)
    np.testing.assert_allclose(float(v1), float(v0), rtol=1e-12)
    for name in w0:
        np.testing.assert_allclose(float(g1[name]), float(g0[name]), rtol=1e-12)
    assert temp1 < 0.8 * temp0, (temp1, temp0)
    with pytest.raises(ValueError, match="remat"):
        closed_loop_loss(design, plant, 2, remat="time")
    with pytest.raises(TypeError, match="remat"):
        simulate(plant, ctrl, 2, key, remat="batch")


def test_experiment_tune_ch2_case1_quick(tmp_path):
    s = run_experiment("tune-ch2-case1", tmp_path, quick=True, figures=True)
    r, cfg = s["results"], s["config"]
    assert assert_thesis_rows_resolve("tune-ch2-case1", r) == 3
    W, per = r["weights_history"]["W"], r["train_loss"]["per_step"]
    assert len(W) == len(per) == cfg["steps"] + 1 and W[0] == pytest.approx(cfg["W0"], rel=1e-14)
    # Adam's first step in log W has length lr exactly (bias-corrected m̂/√v̂ = ±1 up to its
    # eps); its sign (W down) is the code's own gradient, backed by the loss falling there
    assert W[1] == pytest.approx(cfg["W0"] * np.exp(-cfg["lr"]), rel=1e-6) and per[1] < per[0]
    best = int(np.argmin(per))  # the tuned W is the iterate with the least training loss
    assert best > 0 and r["tuned_weights"]["W"] == W[best] and r["train_loss"]["after"] == per[best]
    assert r["train_loss"]["after"] < r["train_loss"]["before"]
    assert r["test_loss"]["after"] < r["test_loss"]["before"]  # held-out realisations improve
    assert (tmp_path / "tune-ch2-case1" / "loss_per_step.png").exists()


def test_forward_and_reverse_mode_gradients_agree_and_auto_picks_by_entries():
    """closed_loop_loss(gradient=...): the forward-mode gradient (jl.tune.forward_gradient:
    one tangent per weight entry; a vmap over the basis for several) equals reverse mode's
    on the constrained closed loop (input bound active) to 1e-10 relative (the same implicit
    KKT solves; rounding differs with the order of the products), for one entry, two and
    three. "auto" is forward mode (a custom VJP, so jax.jvp of it raises) for at most
    FORWARD_MAX_ENTRIES entries and reverse mode (jax.jvp passes) beyond."""
    from jilmpc.tune import FORWARD_MAX_ENTRIES
    plant, ctrl = _case()
    key = jax.random.key(1)
    sets = ({"W": jnp.asarray(0.1)},
            {"W": jnp.asarray(0.1), "S": jnp.asarray(0.01)},
            {"W": jnp.asarray(0.1), "S": jnp.asarray(0.01), "Q": jnp.asarray([1.0])})
    for w0 in sets:
        design = lambda w: with_weights(ctrl, **w)
        out = {}
        for mode in ("reverse", "forward", "auto"):
            loss = closed_loop_loss(design, plant, 3, n_realisations=2, roughness=0.1,
                                    gradient=mode)
            out[mode] = jax.jit(jax.value_and_grad(loss))(w0, key)
            entries = sum(np.size(v) for v in w0.values())
            forward = mode == "forward" or (mode == "auto" and entries <= FORWARD_MAX_ENTRIES)
            if forward:
                with pytest.raises(TypeError, match="custom_vjp"):
                    jax.jvp(lambda w, loss=loss: loss(w, key), (w0,), (w0,))
            else:
                jax.jvp(lambda w, loss=loss: loss(w, key), (w0,), (w0,))
        (v_r, g_r), (v_f, g_f), (v_a, g_a) = out["reverse"], out["forward"], out["auto"]
        np.testing.assert_allclose([float(v_f), float(v_a)], float(v_r), rtol=1e-14)
        for name in w0:
            scale = float(jnp.max(jnp.abs(g_r[name])))
            assert scale > 0
            np.testing.assert_allclose(np.asarray(g_f[name]), np.asarray(g_r[name]), rtol=0,
                                       atol=1e-10 * scale, err_msg=name)
            np.testing.assert_allclose(np.asarray(g_a[name]), np.asarray(g_r[name]), rtol=0,
                                       atol=1e-10 * scale, err_msg=name)


def test_gradient_mode_is_checked_when_the_loss_is_built():
    plant, ctrl = _case()
    design = lambda w: with_weights(ctrl, W=w)
    with pytest.raises(ValueError, match="gradient must be"):
        closed_loop_loss(design, plant, 2, gradient="adjoint")
    with pytest.raises(ValueError, match="remat=False"):
        closed_loop_loss(design, plant, 2, gradient="forward", remat="batch")
    tank = jl.ODEPlant(lambda s, h, q, p: q - 0.5 * jnp.sqrt(h), jnp.array([1.0]), N=4, dt=0.5)
    assert not tank.forward_mode
    with pytest.raises(ValueError, match="ForwardMode"):
        closed_loop_loss(design, tank, 2, gradient="forward")
