"""Chapter 2, Case 3 (§2.4.3): ILMPC on the nonlinear batch reactor with an identified model.

Plant (2.72)–(2.73) (``jl.BatchReactor``, deviation variables about 25 °C), model
identified by least squares from a 1 °C step of T_j (26 °C) at 1-min sampling
(``jl.plants.step_test`` with a first-order hold, reported next to the thesis's (2.74)), p = 80,
m = 6, Q = I, Ch. 2's R = 0.1 (W here), Q_x = Q_u = 0.01 I, R_n = 1e-4 (2.75). A
disturbance filtered by 1/(2s+1) enters at the output: repetitive from batch 8, and the
same signal once more (non-repetitive) in batch 14. Open-loop Q-ILC (1.15) on the same
model is the baseline.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jilmpc import plotting
from jilmpc.controllers import ILMPC
from jilmpc.estimation import Noise
from jilmpc.plants import BatchReactor, Disturbance, from_batch, step_test
from jilmpc.simulate import simulate

from . import _figures
from .ch2_case1 import qilc
from .ch3_example import reference
from .registry import ThesisValue, at_most, finite, nonneg, nonneg_int, positive_int, register


def run(*, n_batches, N, p, m, W, d_size, t_dist, batch_rep, batch_nonrep, seed):
    """Identify (2.74), then ILMPC and open-loop Q-ILC on the reactor (2.72)-(2.73)."""
    arx = step_test(BatchReactor(u_offset=25.0, y_offset=25.0), step=1.0, hold="foh")
    model = arx.sys
    filt = ([1.0], [2.0, 1.0])
    dist = (Disturbance(d_size, at=int(t_dist), through=filt, batches=from_batch(batch_rep)),
            Disturbance(d_size, at=int(t_dist), through=filt, batches=batch_nonrep))
    plant = BatchReactor(N=N, u_offset=25.0, y_offset=25.0, disturbances=dist)
    r = reference(N)
    ctrl = ILMPC(model, reference=r, p=p, m=m, Q=1.0, W=W, noise=Noise(Qx=0.01, Qu=0.01, Rn=1e-4))
    key = jax.random.key(seed)
    rec = simulate(plant, ctrl, n_batches, key)
    rec_q = simulate(plant, qilc(model, r, W), n_batches, key)
    res = {"model": {"num": list(arx.num), "den": list(arx.den), "rms": float(arx.rms)},
           "error_norm": {"ilmpc": rec.error_norm, "qilc": rec_q.error_norm}}
    kn = batch_nonrep - 1
    if 2 <= batch_nonrep <= n_batches:
        res["nonrepetitive_batch"] = {
            "batch": batch_nonrep,
            "ilmpc_increase": float(rec.error_norm[kn] - rec.error_norm[kn - 1]),
            "qilc_increase": float(rec_q.error_norm[kn] - rec_q.error_norm[kn - 1])}
    res["u_range"] = [float(jnp.min(rec.u)), float(jnp.max(rec.u))]
    res["_record"] = rec
    res["_reference"] = np.r_[0.0, r[:, 0]]
    return res


def figures(res, cfg) -> dict:
    """Figs 2.9-2.12: the disturbance, batches around 8 and 14, convergence."""
    N, K, b8, b14 = cfg["N"], cfg["n_batches"], cfg["batch_rep"], cfg["batch_nonrep"]
    t = np.arange(N + 1, dtype=float)
    rec, rr = res["_record"], res["_reference"]
    y_label, u_label, t_label = "T − 25 (°C)", "T_j − 25 (°C)", "time (min)"
    label = f"repetitive (k ≥ {b8}) and non-repetitive (k = {b14})"
    return {
        "fig2_9_disturbance": _figures.disturbance_profile(
            t, {label: _figures.step_signal(N + 1, cfg["t_dist"], cfg["d_size"])},
            xlabel=t_label, ylabel="d (°C)"),
        "fig2_10_repetitive": _figures.outputs_inputs(
            t, rec.y, rec.u, _figures.batches_within((b8 - 1, b8, b8 + 2), K), reference=rr[:, None],
            ylabels=[y_label], ulabels=[u_label], xlabel=t_label,
            title=f"Fig. 2.10 repetitive disturbance from batch {b8}"),
        "fig2_11_nonrepetitive": plotting.batch_lines(
            t, np.asarray(rec.y)[..., 0], _figures.batches_within((b14 - 1, b14, b14 + 1), K),
            reference=rr, ylabel=y_label, xlabel=t_label,
            title="Fig. 2.11 non-repetitive disturbance"),
        "fig2_12_error_norms": _figures.convergence(
            {"ILMPC": res["error_norm"]["ilmpc"], "open-loop Q-ILC": res["error_norm"]["qilc"]},
            title="Fig. 2.12 convergence"),
    }


EXPERIMENT = register(
    "ch2-case3",
    description="Ch. 2 Case 3: ILMPC on the nonlinear batch reactor (2.72)-(2.75) with an identified "
                "model; repetitive disturbance from batch 8, non-repetitive at 14; Figs 2.9-2.12",
    params={"n_batches": 20, "N": 100, "p": 80, "m": 6, "W": 0.1, "d_size": 1.0, "t_dist": 30,
            "batch_rep": 8, "batch_nonrep": 14, "seed": 0},
    quick={"n_batches": 16},
    constraints={"n_batches": positive_int, "N": positive_int, "p": (positive_int, at_most("N")),
                 "m": (positive_int, at_most("p")), "W": nonneg, "d_size": finite,
                 "t_dist": (nonneg_int, at_most("N")), "batch_rep": positive_int,
                 "batch_nonrep": positive_int, "seed": nonneg_int},
    help={"n_batches": "number of batches", "N": "batch length (min)", "p": "prediction horizon",
          "m": "control horizon", "W": "weight on Δδu (Ch. 2's R)", "d_size": "disturbance step size (°C)",
          "t_dist": "disturbance start (min)", "batch_rep": "first batch of the repetitive disturbance",
          "batch_nonrep": "batch of the extra non-repetitive disturbance", "seed": "PRNG seed"},
    thesis=(ThesisValue("identified b1 (2.74)", "0.0436", "model.num.0", "least squares, 1 °C step"),
            ThesisValue("identified b2 (2.74)", "0.0425", "model.num.1", ""),
            ThesisValue("identified a1 (2.74)", "-0.9153", "model.den.1", ""),
            ThesisValue("identified a2 (2.74)", "0.0013", "model.den.2", "")),
    assumptions=(
        "Batch length not given: N = 100 min; reference as in ch3-example (T rises smoothly by 5 °C).",
        "Disturbance signal of Fig. 2.9 not given: a step of 1 °C at t = 30 min, through 1/(2s+1), "
        "added to T; present from batch 8 on, and once more (the same signal again) in batch 14.",
        "Model: step_test (least squares, 1 °C step, 40 samples, first-order hold) of the plant itself.",
        "The plant is noise-free (the covariances of (2.75) design the Kalman filter).",
    ),
    run=run,
    figures=figures,
)
