"""Chapter 4, Example 3 (§4.4.3): PTP ILMPC against the open-loop PTP ILC of ref. [16].

Example 1's plant, model and weights with R = 0 (the PTP ILC cannot weight δu). A step
disturbance (size 5 at t = 35 through 1/(5s+1)) enters iteration 5 (Fig. 4.8). Then both
run under the soft output bounds −3.5 ≤ y ≤ 5.5 (Fig. 4.10), the PTP ILC with the
same soft-bound handling applied to its whole-batch prediction y_k + G Δu.
"""

from __future__ import annotations

import time

import jax
import numpy as np

import jilmpc as jl
from jilmpc.controllers import ptp_ilc

from . import _figures
from ._ch4_common import (
    POINTS,
    TIMES,
    VALUES,
    point_errors,
    siso,
    step_disturbance,
)
from .ch4_example1 import design
from .registry import (
    ThesisValue,
    above,
    at_most,
    boolean,
    finite,
    nonneg,
    nonneg_int,
    one_of,
    positive,
    positive_int,
    register,
)


def run_ilc(plant, model, K, *, S, P, Q, u_max, y_bounds=None, E=1e4, key):
    """PTP ILC for K iterations under jl.simulate; iteration 1 uses the update from the
    zero-input batch 0, as the ILMPC's memory does, so both controllers have seen the same
    data before iteration 1. Returns (ilc, record of iterations 1..K, seconds per batch of
    a compiled run: K + 1 open-loop batches, K + 1 QP updates)."""
    ilc = ptp_ilc(model, POINTS, N=plant.N, Q=Q, S=S, P=P, u_bounds=(-u_max, u_max),
                  y_bounds=y_bounds, E=E)
    rec = jl.simulate(plant, ilc, K, key)
    jax.block_until_ready(rec.y)
    t0 = time.perf_counter()
    jax.block_until_ready(jl.simulate(plant, ilc, K, key).y)
    dt = (time.perf_counter() - t0) / (K + 1)
    return ilc, rec, dt


def timed_simulate(plant, ctrl, K, key):
    """jl.simulate and the seconds per time step of a second (compiled) run."""
    rec = jl.simulate(plant, ctrl, K, key)
    jax.block_until_ready(rec.y)
    t0 = time.perf_counter()
    jax.block_until_ready(jl.simulate(plant, ctrl, K, key).y)
    return rec, (time.perf_counter() - t0) / (K * plant.N)


def run(**cfg):
    """PTP ILMPC against PTP ILC: errors at the points, compute time, soft output bounds."""
    N = 100
    plant_sys, model = siso(2.5, 20.0, 15.0), siso(1.5, 18.0, 15.0)
    plant = jl.LinearPlant(plant_sys, N, disturbances=step_disturbance(
        cfg["disturbance_size"], cfg["disturbance_time"], [cfg["disturbance_batch"]]))
    K = cfg["n_batches"]
    key = jax.random.key(cfg["seed"])
    mpc_kw = dict(observer=cfg["observer"], p0=cfg["p0"], m0=cfg["m0"], Q=cfg["Q"], S=cfg["S"],
                  R=0.0, P=cfg["P"], E=cfg["E"], u_max=cfg["u_max"])
    ilc_kw = dict(S=cfg["S"], P=cfg["P"], Q=cfg["Q"], u_max=cfg["u_max"], E=cfg["E"])
    ctrl = design(model, **mpc_kw)
    rec, t_mpc = timed_simulate(plant, ctrl, K, key)
    ilc, rec_ilc, t_ilc = run_ilc(plant, model, K, key=key, **ilc_kw)
    e_mpc, e_ilc = point_errors(rec.y, POINTS, 1), point_errors(rec_ilc.y, POINTS, 1)
    res = {
        "ilmpc": {"error_max": np.max(np.abs(e_mpc), axis=1).tolist(),
                  "error_norm": np.linalg.norm(e_mpc, axis=1).tolist()},
        "ilc": {"error_max": np.max(np.abs(e_ilc), axis=1).tolist(),
                "error_norm": np.linalg.norm(e_ilc, axis=1).tolist()},
        "points": {"t": list(TIMES), "value": list(VALUES)},
    }
    b = cfg["disturbance_batch"]
    if b <= K:
        res["error_max_ratio_ilc_over_ilmpc_disturbed"] = (
            res["ilc"]["error_max"][b - 1] / res["ilmpc"]["error_max"][b - 1])
    res["time_per_step_s"] = {"ilmpc_per_time_step": t_mpc, "ilc_per_iteration": t_ilc,
                              "ilc_per_time_step": t_ilc / N}
    res["_records"] = {"main": (rec, rec_ilc)}
    if cfg["constrained_run"]:
        Kc = cfg["constrained_batches"]
        yb = (cfg["y_lo"], cfg["y_hi"])
        plant0 = jl.LinearPlant(plant_sys, N)
        rec_c = jl.simulate(plant0, design(model, y_bounds=yb, **mpc_kw), Kc, key)
        _, rec_ci, _ = run_ilc(plant0, model, Kc, key=key, y_bounds=yb, **ilc_kw)
        res["constrained"] = {}
        for name, r in (("ilmpc", rec_c), ("ilc", rec_ci)):
            Y = np.asarray(r.y)[:, :, 0]
            e = point_errors(r.y, POINTS, 1)
            res["constrained"][name] = {
                "error_max": np.max(np.abs(e), axis=1).tolist(),
                "y_max": Y.max(axis=1).tolist(), "y_min": Y.min(axis=1).tolist(),
                "violation_max": np.maximum(Y - yb[1], yb[0] - Y).clip(0).max(axis=1).tolist(),
            }
        res["_records"]["constrained"] = (rec_c, rec_ci)
    return res


def _both(recs, batches, title, pts) -> tuple:
    """(output, input) figures of the PTP ILMPC (solid) against the PTP ILC (dashed)."""
    t = np.arange(recs[0].y.shape[1])
    runs = [{name: np.asarray(getattr(r, arr))[:, :, 0] for name, r in zip(
        ("PTP ILMPC", "PTP ILC"), recs, strict=True)} for arr in ("y", "u")]
    return (_figures.compare_batches(t, runs[0], batches, points=pts, title=f"{title} (output)"),
            _figures.compare_batches(t[:-1], runs[1], batches, ylabel="u",
                                     title=f"{title} (input)"))


def figures(res, cfg) -> dict:
    """Figs 4.7-4.10: iterations 1-2, the disturbed iteration, convergence, output bounds."""
    K, b = cfg["n_batches"], cfg["disturbance_batch"]
    pts = (list(TIMES), list(VALUES))
    recs = res["_records"]
    figs = {}
    figs["fig4_7_output"], figs["fig4_7_input"] = _both(
        recs["main"], _figures.batches_within((1, 2), K), "Fig. 4.7: iterations 1 and 2", pts)
    figs["fig4_8_output"], figs["fig4_8_input"] = _both(
        recs["main"], _figures.batches_within(range(b - 1, b + 3), K), "Fig. 4.8: disturbance",
        pts)
    figs["fig4_9_convergence"] = _figures.convergence(
        {"PTP ILMPC": np.array(res["ilmpc"]["error_max"]),
         "PTP ILC": np.array(res["ilc"]["error_max"])},
        ylabel="max |e_k| at points", title="Fig. 4.9")
    if "constrained" in recs:
        Kc = cfg["constrained_batches"]
        figs["fig4_10_output"], figs["fig4_10_input"] = _both(
            recs["constrained"], _figures.batches_within((1, 2, Kc), Kc),
            "Fig. 4.10: soft output bounds", pts)
    return figs


EXPERIMENT = register(
    "ch4-example3",
    description="PTP ILMPC vs open-loop PTP ILC [16], R = 0; disturbance in iteration 5; output "
                "bounds; figures 4.7-4.10 and per-step compute time",
    params=dict(n_batches=20, disturbance_batch=5, disturbance_size=5.0, disturbance_time=35,
                observer="ilo", p0=100, m0=20, Q=1.0, S=1e-6, P=1e-4, E=1e4, u_max=20.0,
                y_lo=-3.5, y_hi=5.5, constrained_run=True, constrained_batches=5, seed=0),
    quick=dict(n_batches=6, constrained_run=False),
    constraints=dict(n_batches=positive_int, disturbance_batch=positive_int, disturbance_size=finite,
                     disturbance_time=(nonneg_int, at_most(100)), observer=one_of("kalman", "ilo"),
                     p0=(positive_int, at_most(100)), m0=(positive_int, at_most("p0")),
                     Q=positive, S=nonneg, P=nonneg, E=positive, u_max=positive, y_lo=finite,
                     y_hi=(finite, above("y_lo")), constrained_run=boolean,
                     constrained_batches=positive_int, seed=nonneg_int),
    help=dict(constrained_run="also compare both under the soft output bounds (Fig. 4.10)"),
    thesis=(
        ThesisValue("PTP ILMPC converges faster and rejects the disturbance (Figs. 4.7-4.9)",
                    "qualitative", "error_max_ratio_ilc_over_ilmpc_disturbed"),
        ThesisValue("PTP ILMPC takes longer to compute (QP every step)", "qualitative",
                    "time_per_step_s"),
    ),
    assumptions=(
        "The PTP ILC of ref. [16] is the norm-optimal direct PTP law with the PTP ILMPC's "
        "Q̃ = I, S = 1e-6 and P = 1e-4 (its weight on Δu), no R, −20 ≤ u ≤ 20, one QP per "
        "iteration on the whole batch.",
        "Both controllers first see batch 0 (u ≡ 0); the ILC's iteration 1 input is its "
        "update from that batch.",
        "Output constraints for the PTP ILC: y_lo − ε ≤ y_k + G Δu ≤ y_hi + ε on t = 1..N, "
        "½‖ε‖²_E, E = 1e4, as the thesis applies its soft-bound technique to it.",
        "Observer of the PTP ILMPC: the ILO with L = Cᵀ(CCᵀ)⁻¹ and the model in observable "
        "canonical form, as in Example 1 (see ch4-example1).",
        "Compute time: wall time of a second (compiled) run divided by iterations × N for the "
        "PTP ILMPC (plant included, negligible), and by iterations for the PTP ILC (one "
        "open-loop batch + one QP update each); this machine's CPU.",
    ),
    run=run,
    figures=figures,
)
