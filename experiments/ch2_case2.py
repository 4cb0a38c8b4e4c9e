"""Chapter 2, Case 2 (§2.4.2): constrained ILMPC on a 2×2 MIMO plant.

Plant (2.69) with a disturbance 3/(200s²+30s+1) on both outputs in batch 11, model
(2.70), N = 100 (sampling 1), p = 60, m = 8, Q = I, Ch. 2's R = 0.005 (W here),
Q_x = Q_u = 0.01 I, R_n = 1e-4 I (2.71); −15 ≤ u_i ≤ 15, −5 ≤ δu_i ≤ 5 (2.68).
Compared in batch 11 with open-loop Q-ILC (1.15) on the same model (Fig. 2.8's claim:
rejected within the batch, gone two batches later).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jilmpc.controllers import ILMPC
from jilmpc.estimation import Noise
from jilmpc.plants import Disturbance, LinearPlant
from jilmpc.simulate import simulate
from jilmpc.systems import tf2ss

from . import _figures
from .ch2_case1 import qilc
from .registry import at_most, finite, nonneg, nonneg_int, positive_int, register

PLANT_NUM = [[[1.9], [1.4]], [[1.2], [2.3]]]
PLANT_DEN = [[[240.0, 31.0, 1.0], [130.0, 23.0, 1.0]], [[180.0, 28.0, 1.0], [96.0, 20.0, 1.0]]]
MODEL_NUM = [[[2.3], [1.7]], [[1.7], [2.8]]]
MODEL_DEN = [[[300.0, 35.0, 1.0], [110.0, 21.0, 1.0]], [[225.0, 30.0, 1.0], [117.0, 22.0, 1.0]]]


def reference(N: int, tau: float = 3.0) -> np.ndarray:
    """Assumed reference (N, 2): set-points 1 and 0.5 approached as 1 − e^{−t/τ}, τ = 3, t = 1..N."""
    t = np.arange(1, N + 1, dtype=float)[:, None]
    return np.array([[1.0, 0.5]]) * (1.0 - np.exp(-t / tau))


def run(*, n_batches, N, p, m, W, d_size, t_dist, batch_dist, seed):
    """Constrained 2×2 ILMPC (2.68)-(2.71) and open-loop Q-ILC; norms and bound checks."""
    dist = Disturbance(d_size, at=int(t_dist), through=([3.0], [200.0, 30.0, 1.0]), batches=batch_dist)
    plant = LinearPlant((PLANT_NUM, PLANT_DEN, 1.0), N=N, disturbances=(dist,))
    model = tf2ss(MODEL_NUM, MODEL_DEN, 1.0)
    r = reference(N)
    ctrl = ILMPC(model, reference=r, p=p, m=m, Q=1.0, W=W,
                 noise=Noise(Qx=0.01, Qu=0.01, Rn=1e-4), u_bounds=(-15.0, 15.0), du_bounds=(-5.0, 5.0))
    key = jax.random.key(seed)
    rec = simulate(plant, ctrl, n_batches, key)
    rec_q = simulate(plant, qilc(model, r, W), n_batches, key)
    res = {
        "error_norm": {"ilmpc": rec.error_norm, "qilc": rec_q.error_norm},
        "u_abs_max": jnp.max(jnp.abs(rec.u), axis=(1, 2)),
        "du_abs_max": jnp.max(jnp.abs(rec.du), axis=(1, 2)),
        "qp_status_max": int(jnp.max(rec.status)),
        "iterations_mean": float(jnp.mean(rec.iterations)),
    }
    kd = batch_dist - 1
    if 2 <= batch_dist <= n_batches:
        res["disturbance_batch"] = {
            "batch": batch_dist,
            "ilmpc_increase": float(rec.error_norm[kd] - rec.error_norm[kd - 1]),
            "qilc_increase": float(rec_q.error_norm[kd] - rec_q.error_norm[kd - 1])}
    res["_record"] = rec
    res["_reference"] = np.concatenate([r[:1], r])  # (N+1, 2): r(0) drawn as r(1)
    return res


def figures(res, cfg) -> dict:
    """Figs 2.6-2.8: the disturbance, outputs and inputs around batch 11, convergence."""
    N, K, bd = cfg["N"], cfg["n_batches"], cfg["batch_dist"]
    t = np.arange(N + 1, dtype=float)
    rec = res["_record"]
    kk = _figures.batches_within((1, bd - 1, bd, bd + 1), K)
    return {
        "fig2_6_disturbance": _figures.disturbance_profile(
            t, {f"d (batch {bd})": _figures.step_signal(N + 1, cfg["t_dist"], cfg["d_size"])}),
        "fig2_7_outputs_inputs": _figures.outputs_inputs(
            t, rec.y, rec.u, kk, reference=res["_reference"], u_bounds=(-15.0, 15.0),
            title="Fig. 2.7 constrained MIMO ILMPC"),
        "fig2_8_error_norms": _figures.convergence(
            {"ILMPC": res["error_norm"]["ilmpc"], "open-loop Q-ILC": res["error_norm"]["qilc"]},
            title="Fig. 2.8 convergence"),
    }


EXPERIMENT = register(
    "ch2-case2",
    description="Ch. 2 Case 2: constrained 2x2 MIMO ILMPC (2.68)-(2.71), disturbance in batch 11; "
                "Figs 2.6-2.8",
    params={"n_batches": 20, "N": 100, "p": 60, "m": 8, "W": 0.005, "d_size": 1.0, "t_dist": 30,
            "batch_dist": 11, "seed": 0},
    quick={"n_batches": 13},
    constraints={"n_batches": positive_int, "N": positive_int, "p": (positive_int, at_most("N")),
                 "m": (positive_int, at_most("p")), "W": nonneg, "d_size": finite,
                 "t_dist": (nonneg_int, at_most("N")), "batch_dist": positive_int,
                 "seed": nonneg_int},
    help={"n_batches": "number of batches", "N": "batch length (samples, dt = 1)",
          "p": "prediction horizon", "m": "control horizon", "W": "weight on Δδu (Ch. 2's R)",
          "d_size": "disturbance step size", "t_dist": "disturbance start sample",
          "batch_dist": "batch with the disturbance", "seed": "PRNG seed"},
    assumptions=(
        "Reference not given: set-points y1 = 1, y2 = 0.5 approached fast, r(t) = sp·(1 − e^{−t/3}) "
        "(the input-movement bounds then bind early in the batch, as Fig. 2.7 describes).",
        "Disturbance of Fig. 2.6 not given: a unit step at t = 30 in batch 11, through "
        "3/(200s²+30s+1), added to both outputs.",
        "The plant is noise-free (the covariances of (2.71) design the Kalman filter).",
        "Open-loop Q-ILC baseline: Lee's law (1.15) on model (2.70) with Q = I and W.",
    ),
    run=run,
    figures=figures,
)
