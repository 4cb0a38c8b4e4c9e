"""Chapter 4, Example 2 (§4.4.2, (4.73)–(4.76)): the weight R on δu shapes the output
trajectory between the reference points.

Plant 2.5/((4s+1)(2s+1)), model 1.5/((5s+1)(3s+1)), N = 100, dt = 1; p0 = 100, m0 = 50,
Q̃ = I, S = 0, P = 0.05, R = 0 and R = 0.1; points as in Example 1; no constraints.
"""

from __future__ import annotations

import jax
import numpy as np

import jilmpc as jl
from jilmpc.analysis import ptp_converged_error

from . import _figures
from ._ch4_common import POINTS, TIMES, VALUES, point_errors, siso
from .registry import (
    ThesisValue,
    at_most,
    list_of,
    nonneg,
    nonneg_int,
    one_of,
    positive,
    positive_int,
    register,
)


def run(**cfg):
    """PTP ILMPC for each R in R_values: errors at the points, e*, input roughness."""
    N = 100
    plant_sys, model = siso(2.5, 4.0, 2.0), siso(1.5, 5.0, 3.0)
    plant = jl.LinearPlant(plant_sys, N)
    K = cfg["n_batches"]
    runs, records = {}, []
    for R in cfg["R_values"]:
        ctrl = jl.ILMPC(model, points=POINTS, N=N, p=cfg["p0"], m=cfg["m0"], Q=cfg["Q"], S=cfg["S"],
                        R=R, P=cfg["P"], noise=jl.Noise(Qx=[0.1, 0.1], Qu=0.001, Rn=0.001),
                        observer=cfg["observer"])
        rec = jl.simulate(plant, ctrl, K, jax.random.key(cfg["seed"]))
        e = point_errors(rec.y, POINTS, 1)
        U = np.asarray(rec.u)[:, :, 0]
        e_star = np.asarray(ptp_converged_error(plant_sys, model, POINTS, N=N, S=cfg["S"], R=R))
        key = f"R={R:g}"
        runs[key] = {
            "error_max": np.max(np.abs(e), axis=1).tolist(),
            "error_norm": np.linalg.norm(e, axis=1).tolist(),
            "e_star_max": float(np.max(np.abs(e_star))),
            # input roughness: ‖δu‖₂ of the last iteration (R smooths the input)
            "du_norm_last": float(np.linalg.norm(np.diff(np.concatenate([[0.0], U[-1]])))),
            "u_max_abs_last": float(np.max(np.abs(U[-1]))),
        }
        records.append(rec)
    return {"runs": runs, "points": {"t": list(TIMES), "value": list(VALUES)}, "_records": records}


def figures(res, cfg) -> dict:
    """Figs 4.5 (R = 0) and 4.6 (R = 0.1): outputs and inputs of iterations 1, 2, K; convergence."""
    K, N = cfg["n_batches"], 100
    t = np.arange(N + 1)
    pts = (list(TIMES), list(VALUES))
    show = _figures.batches_within((1, 2, K), K)
    figs = {}
    for R, rec in zip(cfg["R_values"], res["_records"], strict=True):
        fig = "4_5" if R == 0 else "4_6"
        stem = f"fig{fig}_{{}}_R{R:g}".replace(".", "p")
        figs[stem.format("output")], figs[stem.format("input")] = _figures.output_input_figures(
            t, np.asarray(rec.y)[:, :, 0], np.asarray(rec.u)[:, :, 0], show, points=pts,
            title=f"Fig. {fig.replace('_', '.')}: R = {R:g}")
    figs["convergence"] = _figures.convergence(
        {k: np.array(v["error_max"]) for k, v in res["runs"].items()},
        ylabel="max |e_k| at points", title="Example 2 convergence")
    return figs


EXPERIMENT = register(
    "ch4-example2",
    description="PTP ILMPC with R = 0 and R = 0.1 (4.73)-(4.76); figures 4.5, 4.6",
    params=dict(n_batches=30, R_values=[0.0, 0.1], observer="ilo", p0=100, m0=50, Q=1.0, S=0.0,
                P=0.05, seed=0),
    quick=dict(n_batches=12),
    constraints=dict(n_batches=positive_int, R_values=list_of(nonneg),
                     observer=one_of("kalman", "ilo"), p0=(positive_int, at_most(100)),
                     m0=(positive_int, at_most("p0")), Q=positive, S=nonneg, P=nonneg,
                     seed=nonneg_int),
    help=dict(R_values="the weights on δu compared", observer="'kalman' or 'ilo'"),
    thesis=(
        ThesisValue("R = 0: output passes through the points at iteration 30 (Fig. 4.5)", "≈ 0",
                    "runs.R=0.error_max.-1", "read from the figure"),
    ),
    assumptions=(
        "E = 0 in (4.75) is immaterial (no output bounds); jl.ILMPC's default E is used.",
        "Kalman gain and ILO as in Example 1 (as the thesis says): state (0.1, 0.1), input "
        "0.001, measurement 0.001, L = Cᵀ(CCᵀ)⁻¹, model in observable canonical form.",
        "No input constraints are stated for this example; none are applied.",
    ),
    run=run,
    figures=figures,
)
