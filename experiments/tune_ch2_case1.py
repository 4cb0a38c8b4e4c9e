"""Experiment tune-ch2-case1: gradient tuning of the Case 1 weights (2.64)-(2.67).

Start from the thesis's constrained Case 1 design (p = 80, m = 10, Q = 1,
Ch. 2's R = 0.1 on Δδu — ``W`` here — and slack weight S = 100 — ``E`` here —,
−1.5 ≤ u ≤ 1.5, −0.05 ≤ y ≤ 1.05, Kalman design Q_x = 0.1, Q_u = R_n = 1e-4),
then minimise by Adam over log W the training loss

    L(W) = mean over training realisations of Σ_k ‖e_k‖² + λ·Σ_k Σ_t (u_k(t) − u_k(t−1))²

computed through the differentiable closed loop (design → QP with implicit
gradients → plant → Kalman filter, over all batches). A realisation draws the
plant's measurement/state noise and scales the two disturbances d¹ and d² by
independent factors in [1 − a, 1 + a]. The tuned weights are then evaluated on
held-out realisations (different keys) against the thesis's weights.
"""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np
import optax

import jilmpc as jl
from jilmpc.tune import mean_over_realisations

from . import _figures
from .registry import ThesisValue, at_most, nonneg, nonneg_int, positive, positive_int, register

ASSUMPTIONS = (
    "Reference r(t) = 1 − exp(−t·dt/8 s), t = 1..N: a reachable rise to the unit level (the "
    "thesis draws it only in Fig. 2.2; the output bound y ≤ 1.05 suggests a unit level).",
    "d¹ = a unit step at t = 0 in every batch through 0.2/(2s+1); d² = a unit step at t = 10 "
    "(sample 40) in batch 11 through 0.2/(3s+1) (shapes of Fig. 2.1 not in the text).",
    "Plant noise: measurement R_n = 1e-4, state Q_x = 1e-6 (the thesis gives only the "
    "controller's Kalman design); each realisation scales d¹ and d² by factors drawn "
    "uniformly in [1 − a, 1 + a] (a = dist_spread).",
    "Loss = mean over realisations of Σ_k ‖e_k‖² over all batches, plus roughness·Σ(Δ_t u)²; "
    "only W (Ch. 2's R) is tuned: Q = 1 fixes the scale, and the slack weight E (Ch. 2's S) "
    "stays at 100 because the QP's implicit gradient does not reach soft-row weights.",
)


def build(N: int = 160, p: int = 80, m: int = 10, W: float = 0.1, E: float = 100.0):
    """(plant, controller) of constrained Case 1: (2.64)-(2.67), dt = 0.25."""
    dt = 0.25
    plant = jl.LinearPlant(
        ([0.8], [15.0, 8.0, 1.0], dt), N=N,
        disturbances=(jl.Disturbance(1.0, through=([0.2], [2.0, 1.0])),
                      jl.Disturbance(1.0, at=40, through=([0.2], [3.0, 1.0]), batches=11)),
        noise=jl.Noise(Qx=1e-6, Rn=1e-4))
    model = jl.tf2ss([1.2], [12.0, 8.0, 1.0], dt)  # (2.65): (6s+1)(2s+1)
    r = 1.0 - np.exp(-np.arange(1, N + 1) * dt / 8.0)
    ctrl = jl.ILMPC(model, reference=r[:, None], p=p, m=m, Q=1.0, W=W, E=E,
                    u_bounds=(-1.5, 1.5), y_bounds=(-0.05, 1.05),
                    noise=jl.Noise(Qx=0.1, Qu=1e-4, Rn=1e-4))
    return plant, ctrl


def realisation(plant, ctrl, weights, key, n_batches: int, spread: float, roughness: float,
                remat: bool = False):
    """One realisation: (loss, per-batch ‖e_k‖₂) at ``weights`` = {"W": ...}; ``remat``:
    ``jax.checkpoint`` per batch (``jl.simulate(remat=True)``, for the gradient)."""
    kd, ks = jax.random.split(key)
    resp = plant.exo.out_resp
    scale = 1.0 + spread * jax.random.uniform(kd, (resp.shape[0],), minval=-1.0, maxval=1.0)
    pl = eqx.tree_at(lambda q: q.exo.out_resp, plant, resp * scale[:, None, None])
    rec = jl.simulate(pl, jl.with_weights(ctrl, W=weights["W"]), n_batches, ks, remat=remat)
    return jl.tracking_loss(rec, roughness), rec.error_norm


def make_loss(plant, ctrl, n_batches: int, n_real: int, spread: float, roughness: float):
    """loss(weights, key): mean over ``n_real`` realisations (keys split from ``key``,
    :func:`jilmpc.tune.mean_over_realisations`); checkpointed per batch so the gradient's
    memory does not grow with K's intermediates."""

    def one(weights, k):
        return realisation(plant, ctrl, weights, k, n_batches, spread, roughness, remat=True)[0]

    return lambda weights, key: mean_over_realisations(one, weights, key, n_real)


def run(*, N, p, m, n_batches, n_train, n_test, steps, lr, dist_spread, roughness, seed, W0, E):
    """Tune W on ``n_train`` realisations, evaluate thesis and tuned W on ``n_test`` others."""
    plant, ctrl = build(N, p, m, W0, E)
    loss = make_loss(plant, ctrl, n_batches, n_train, dist_spread, roughness)
    key_train, key_test = jax.random.split(jax.random.key(seed))
    res = jl.tune(loss, {"W": float(W0)}, optimizer=optax.adam(lr), steps=steps, key=key_train)
    W_tuned = float(res.best_weights["W"])

    # held-out realisations (other keys), both weight settings in one sharded sweep
    out = jl.sweep(lambda k, w: realisation(plant, ctrl, w, k, n_batches, dist_spread, roughness),
                   key_test, n_test, params={"W": [float(W0), W_tuned]}, progress=False)
    test_loss, norms = np.asarray(out[0]), np.asarray(out[1])  # (2, n_test), (2, n_test, K)
    before, after = float(test_loss[0].mean()), float(test_loss[1].mean())
    stats = [jl.sweep_stats(norms[i]).as_dict() for i in range(2)]
    return {
        "initial_weights": {"W": float(W0), "E": float(E)},
        "tuned_weights": {"W": W_tuned, "E": float(E)},
        "train_loss": {"before": float(res.loss[0]), "after": float(np.min(res.loss)),
                       "per_step": res.loss.tolist()},
        "test_loss": {"before": before, "after": after,
                      "relative_change": (after - before) / before,
                      "per_realisation_before": test_loss[0].tolist(),
                      "per_realisation_after": test_loss[1].tolist()},
        "weights_history": {"W": np.asarray(res.weights_history["W"]).tolist()},
        "grad_norm": res.grad_norm.tolist(),
        "error_norm": {"thesis_weights": stats[0], "tuned_weights": stats[1]},
        "_heldout_norms": norms,
    }


def figures(res, cfg):
    """Training loss per Adam iterate; held-out ‖e_k‖₂ bands with thesis and tuned W."""
    W0, W = res["initial_weights"]["W"], res["tuned_weights"]["W"]
    norms = res["_heldout_norms"]
    return {
        "loss_per_step": _figures.convergence(
            {"training loss": np.asarray(res["train_loss"]["per_step"])},
            xlabel="iterate (1: initial W)", ylabel="training loss",
            title="tune-ch2-case1: training loss per Adam step"),
        "heldout_error_norms": _figures.quantile_bands(
            {f"thesis W = {W0:g} (median)": norms[0], f"tuned W = {W:.4g} (median)": norms[1]},
            title="held-out realisations: ‖e_k‖₂ per batch"),
    }


EXPERIMENT = register(
    "tune-ch2-case1",
    description="Gradient tuning (optax Adam on log W) of constrained Case 1's Δδu weight "
                "through the differentiable closed loop; held-out evaluation with jl.sweep",
    params={"N": 160, "p": 80, "m": 10, "n_batches": 12, "n_train": 4, "n_test": 16,
            "steps": 15, "lr": 0.2, "dist_spread": 0.5, "roughness": 0.0, "seed": 0,
            "W0": 0.1, "E": 100.0},
    quick={"N": 80, "p": 40, "n_batches": 4, "n_train": 1, "n_test": 4, "steps": 3, "lr": 0.4},
    constraints={"N": positive_int, "p": (positive_int, at_most("N")),
                 "m": (positive_int, at_most("p")), "n_batches": positive_int,
                 "n_train": positive_int, "n_test": positive_int, "steps": positive_int,
                 "lr": positive, "dist_spread": nonneg, "roughness": nonneg, "seed": nonneg_int,
                 "W0": positive, "E": positive},
    help={"N": "samples per batch (40 / 0.25 = 160)", "p": "prediction horizon p0",
          "m": "control horizon m0", "n_batches": "batches K per realisation",
          "n_train": "training realisations", "n_test": "held-out realisations",
          "steps": "Adam steps", "lr": "Adam learning rate (on log W)",
          "dist_spread": "disturbance sizes drawn in [1-a, 1+a]",
          "roughness": "λ on Σ (u(t) - u(t-1))²", "seed": "PRNG seed",
          "W0": "initial W (thesis (2.66): R = 0.1)", "E": "slack weight (thesis: S = 100)"},
    thesis=(
        ThesisValue("Ch. 2 R (weight on Δδu), start → tuned", "0.1", "tuned_weights.W",
                    "thesis (2.66) vs gradient-tuned on training realisations"),
        ThesisValue("held-out loss, thesis weights", "—", "test_loss.before",
                    "mean Σ_k ‖e_k‖² over held-out realisations"),
        ThesisValue("held-out loss, tuned weights", "—", "test_loss.after",
                    "lower than with the thesis weights"),
    ),
    assumptions=ASSUMPTIONS,
    run=run,
    figures=figures,
)
