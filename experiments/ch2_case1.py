"""Chapter 2, Case 1 (§2.4.1): unconstrained and constrained ILMPC on a linear SISO plant.

Plant (2.64): y = 0.8/((5s+1)(3s+1)) u + 0.2/(2s+1) d¹ + 0.2/(3s+1) d², model (2.65)
1.2/((6s+1)(2s+1)), terminal time 40 with sampling 0.25 (N = 160), p = 80, m = 10,
Q = I, Ch. 2's R = 0.1 (W here), Kalman design Q_x = 0.1 I, Q_u = R_n = 1e-4 (2.66).
d¹ is present in every batch, d² only in batch 11. Constrained run (2.67):
−1.5 ≤ u ≤ 1.5, −0.05 ≤ y ≤ 1.05 with slack weight 100 (E here).

The baseline "plain open-loop Q-ILC" is Lee's law (1.15) on the same model,
u_k = u_{k−1} + (GᵀQG + W)⁻¹GᵀQ e_{k−1} (lifted, no feedback within a batch), run on the
same plant with the same disturbances: in batch 11 it cannot react to d².
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from jilmpc import plotting
from jilmpc.controllers import ILMPC, ILCController, lee_law
from jilmpc.estimation import Noise
from jilmpc.lifted import lifted
from jilmpc.plants import Disturbance, LinearPlant
from jilmpc.simulate import simulate
from jilmpc.systems import tf2ss

from . import _figures
from .registry import at_most, finite, nonneg, nonneg_int, positive, positive_int, register

DT = 0.25


def qilc(model, reference, W: float) -> ILCController:
    """The open-loop Q-ILC baseline: Lee's law (1.15) on ``model``'s lifted matrix G with
    Q = I and R = W, u_k = u_{k−1} + (GᵀQG + W)⁻¹GᵀQ e_{k−1}; batch 1 learns from the
    zero-input batch 0, as the ILMPC does."""
    r = np.asarray(reference, dtype=float)
    G = lifted(model, r.shape[0])[0]
    return ILCController(lee_law(G, Q=1.0, R=W), reference=r, n_u=model.n_u)


def plant_model(N: int, d1: float, d2: float, t1: float, t2: float, batch2: int, rn: float):
    """Plant (2.64) with d¹ (every batch) and d² (batch ``batch2``) and model (2.65)."""
    dist = (Disturbance(d1, at=int(round(t1 / DT)), through=([0.2], [2.0, 1.0])),
            Disturbance(d2, at=int(round(t2 / DT)), through=([0.2], [3.0, 1.0]), batches=batch2))
    noise = Noise(Rn=rn) if rn > 0 else None
    plant = LinearPlant(([0.8], [15.0, 8.0, 1.0], DT), N=N, disturbances=dist, noise=noise)
    model = tf2ss([1.2], [12.0, 8.0, 1.0], DT)
    return plant, model


def reference(N: int, tau: float = 3.0) -> np.ndarray:
    """Assumed reference (N, 1): the critically damped set-point change to 1,
    r(t) = 1 − (1 + t/τ)e^{−t/τ}, τ = 3, t = 1..N (times in time units, step 0.25)."""
    tt = np.arange(1, N + 1) * DT
    return (1.0 - (1.0 + tt / tau) * np.exp(-tt / tau))[:, None]


def run(*, n_batches, p, m, W, E, d1, d2, t_d1, t_d2, batch_d2, Rn_plant, seed):
    """Unconstrained and constrained ILMPC and open-loop Q-ILC on plant (2.64); per-batch norms."""
    N = int(round(40 / DT))
    plant, model = plant_model(N, d1, d2, t_d1, t_d2, batch_d2, Rn_plant)
    r = reference(N)
    noise = Noise(Qx=0.1, Qu=1e-4, Rn=1e-4)
    key = jax.random.key(seed)
    unc = ILMPC(model, reference=r, p=p, m=m, Q=1.0, W=W, noise=noise)
    con = ILMPC(model, reference=r, p=p, m=m, Q=1.0, W=W, E=E, noise=noise,
                u_bounds=(-1.5, 1.5), y_bounds=(-0.05, 1.05))
    q_ilc = qilc(model, r, W)
    timing = {}
    t0 = time.perf_counter()
    rec_u = jax.block_until_ready(simulate(plant, unc, n_batches, key))
    timing["unconstrained_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    rec_c = jax.block_until_ready(simulate(plant, con, n_batches, key))
    timing["constrained_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    rec_q = jax.block_until_ready(simulate(plant, q_ilc, n_batches, key))
    timing["qilc_s"] = time.perf_counter() - t0
    kd = batch_d2 - 1
    res = {
        "N": N,
        "timing_incl_compile": timing,
        "error_norm": {"unconstrained": rec_u.error_norm, "constrained": rec_c.error_norm,
                       "qilc": rec_q.error_norm},
        "constrained": {"y_max": jnp.max(rec_c.y[:, 1:, 0], axis=1), "slack_max": jnp.max(rec_c.slack, axis=1),
                        "u_max": jnp.max(jnp.abs(rec_c.u[..., 0]), axis=1),
                        "qp_status_max": int(jnp.max(rec_c.status)),
                        "iterations_mean": float(jnp.mean(rec_c.iterations))},
        "unconstrained_y_max": jnp.max(rec_u.y[:, 1:, 0], axis=1),
    }
    if 2 <= batch_d2 <= n_batches:
        res["disturbance_batch"] = {
            "batch": batch_d2,
            "ilmpc_increase": float(rec_u.error_norm[kd] - rec_u.error_norm[kd - 1]),
            "qilc_increase": float(rec_q.error_norm[kd] - rec_q.error_norm[kd - 1]),
            "ilmpc_norm": float(rec_u.error_norm[kd]), "qilc_norm": float(rec_q.error_norm[kd]),
        }
    res["_records"] = {"unconstrained": rec_u, "constrained": rec_c}
    res["_reference"] = np.r_[0.0, r[:, 0]]
    return res


def figures(res, cfg) -> dict:
    """Figs 2.1-2.5: disturbances, outputs/inputs per batch, convergence, constrained run."""
    N, K, b2 = res["N"], cfg["n_batches"], cfg["batch_d2"]
    t = np.arange(N + 1) * DT
    rr = res["_reference"]
    (Yu, Uu), (Yc, Uc) = ((np.asarray(rec.y)[..., 0], np.asarray(rec.u)[..., 0])
                          for rec in res["_records"].values())
    ks = _figures.batches_within((1, 2, 5, 10), K)
    figs = {"fig2_1_disturbances": _figures.disturbance_profile(t, {
        "d¹ (all batches)": _figures.step_signal(N + 1, round(cfg["t_d1"] / DT), cfg["d1"]),
        f"d² (batch {b2})": _figures.step_signal(N + 1, round(cfg["t_d2"] / DT), cfg["d2"])})}
    figs["fig2_2_outputs"], figs["fig2_2_inputs"] = _figures.output_input_figures(
        t, Yu, Uu, ks, reference=rr, title="Fig. 2.2 ILMPC")
    figs["fig2_3_nonrepetitive"] = plotting.batch_lines(
        t, Yu, _figures.batches_within((b2 - 1, b2, b2 + 1), K), reference=rr, ylabel="y",
        title="Fig. 2.3 non-repetitive d²")
    err = res["error_norm"]
    figs["fig2_4_error_norms"] = _figures.convergence(
        {"ILMPC": err["unconstrained"], "ILMPC constrained": err["constrained"],
         "open-loop Q-ILC": err["qilc"]}, title="Fig. 2.4 convergence")
    figs["fig2_5_constrained"], figs["fig2_5_inputs"] = _figures.output_input_figures(
        t, Yc, Uc, ks, reference=rr, y_bounds=(-0.05, 1.05), u_bounds=(-1.5, 1.5),
        title="Fig. 2.5 constrained")
    return figs


EXPERIMENT = register(
    "ch2-case1",
    description="Ch. 2 Case 1: SISO ILMPC under mismatch, repetitive d¹ and non-repetitive d² "
                "(batch 11); unconstrained and constrained (2.67); Figs 2.1-2.5",
    params={"n_batches": 20, "p": 80, "m": 10, "W": 0.1, "E": 100.0, "d1": 1.0, "d2": 1.0,
            "t_d1": 10.0, "t_d2": 20.0, "batch_d2": 11, "Rn_plant": 0.0, "seed": 0},
    quick={"n_batches": 12},
    constraints={"n_batches": positive_int, "p": (positive_int, at_most(160)),
                 "m": (positive_int, at_most("p")), "W": nonneg, "E": positive, "d1": finite,
                 "d2": finite, "t_d1": (nonneg, at_most(40.0)), "t_d2": (nonneg, at_most(40.0)),
                 "batch_d2": positive_int, "Rn_plant": nonneg, "seed": nonneg_int},
    help={"n_batches": "number of batches K", "p": "prediction horizon p0", "m": "control horizon m0",
          "W": "weight on Δδu (Ch. 2's R)", "E": "slack weight (Ch. 2's S) of the constrained run",
          "d1": "size of the repetitive step d¹", "d2": "size of the non-repetitive step d²",
          "t_d1": "time d¹ steps (time units)", "t_d2": "time d² steps (time units)",
          "batch_d2": "the batch with d²", "Rn_plant": "plant measurement-noise variance (0: none)",
          "seed": "PRNG seed"},
    assumptions=(
        "Reference not given in the text: a set-point change from 0 to 1 (which the constraint "
        "y ≤ 1.05 of (2.67) suggests), smoothed as r(t) = 1 − (1 + t/3)e^{−t/3} so that it "
        "starts with zero value and slope like the second-order plant.",
        "Disturbance shapes of Fig. 2.1 not given: d¹ a unit step at time 10 in every batch, "
        "d² a unit step at time 20 in batch 11, each through its filter of (2.64) at the output.",
        "The plant is noise-free (the noise covariances of (2.66) design the Kalman filter only).",
        "Batch 0 (before batch 1) is the plant under u ≡ 0, as in every jilmpc ILMPC run.",
        "Plain open-loop Q-ILC baseline: Lee's law (1.15) with the same model, Q and weight W.",
    ),
    run=run,
    figures=figures,
)
