"""Chapter 4, Example 1 (§4.4.1, (4.69)–(4.72)): PTP ILMPC of a linear SISO plant with
plant–model mismatch and a step disturbance in iterations 14 and 15.

Plant 2.5/((20s+1)(15s+1)) + 1/(5s+1)·d, model 1.5/((18s+1)(15s+1)), N = 100, dt = 1;
points t = 20, 40, 60, 70, 80, 100 with values 0, 5, −3, −3, 3, 0; p0 = 100, m0 = 20,
Q̃ = I, S = 1e-6, R = P = 1e-4, E = 1e4, −20 ≤ u ≤ 20; Kalman gain from
diag(0.1, 0.1, 0.001) and 0.001, ILO gain L = Cᵀ(CCᵀ)⁻¹ (observer="ilo", as the
thesis). A second run adds −3.5 ≤ y ≤ 5.5 (4.72). The model is realised in observable
canonical form (see ``_ch4_common.siso``).
"""

from __future__ import annotations

import jax
import numpy as np

import jilmpc as jl
from jilmpc.analysis import ptp_converged_error

from . import _figures
from ._ch4_common import (
    POINTS,
    TIMES,
    VALUES,
    first_order_step,
    point_errors,
    siso,
    step_disturbance,
)
from .registry import (
    ThesisValue,
    above,
    at_most,
    boolean,
    finite,
    list_of,
    nonneg,
    nonneg_int,
    one_of,
    positive,
    positive_int,
    register,
)

PARAMS = dict(n_batches=30, disturbance_batches=[14, 15], disturbance_size=5.0, disturbance_time=35,
              observer="ilo", p0=100, m0=20, Q=1.0, S=1e-6, R=1e-4, P=1e-4, E=1e4,
              u_max=20.0, y_lo=-3.5, y_hi=5.5, constrained_run=True, seed=0)


def design(model, *, observer, p0, m0, Q, S, R, P, E, u_max, y_bounds=None, N=100):
    """The PTP ILMPC of Examples 1 and 3 (Kalman from diag(0.1, 0.1, 0.001), 0.001)."""
    return jl.ILMPC(model, points=POINTS, N=N, p=p0, m=m0, Q=Q, S=S, R=R, P=P, E=E,
                    u_bounds=(-u_max, u_max), y_bounds=y_bounds,
                    noise=jl.Noise(Qx=[0.1, 0.1], Qu=0.001, Rn=0.001), observer=observer)


def ilo_lifted_norm(ctrl) -> float:
    """‖I − GᵉL‖₂ of (4.38)–(4.39) for a jl.ILMPC with observer="ilo" (Aᵉ = A − KCA)."""
    A, C, K, L = (np.asarray(a) for a in (ctrl.A, ctrl.C, ctrl.K, ctrl.L))
    N, ny = ctrl.N, ctrl.n_y
    Ae = A - K @ C @ A
    M = np.eye(N * ny)
    P = np.eye(A.shape[0])
    for j in range(N):
        blk = C @ P @ L
        for i in range(j, N):
            M[i * ny:(i + 1) * ny, (i - j) * ny:(i - j + 1) * ny] -= blk
        P = Ae @ P
    return float(np.linalg.norm(M, 2))


def summarise(rec, prefix=""):
    """Per-batch error metrics at the reference points from a jl.simulate record."""
    e = point_errors(rec.y, POINTS, 1)
    return {
        f"{prefix}error_max": np.max(np.abs(e), axis=1).tolist(),
        f"{prefix}error_norm": np.linalg.norm(e, axis=1).tolist(),
        f"{prefix}y_max": np.asarray(rec.y)[:, :, 0].max(axis=1).tolist(),
        f"{prefix}y_min": np.asarray(rec.y)[:, :, 0].min(axis=1).tolist(),
        f"{prefix}qp_status_max": int(np.asarray(rec.status).max()),
    }


def run(**cfg):
    """PTP ILMPC (4.69)-(4.72): errors at the points, e* (4.68), the disturbed iterations."""
    N = 100
    plant_sys, model = siso(2.5, 20.0, 15.0), siso(1.5, 18.0, 15.0)
    w = first_order_step(cfg["disturbance_size"], cfg["disturbance_time"], 5.0, N)
    plant = jl.LinearPlant(plant_sys, N, disturbances=step_disturbance(
        cfg["disturbance_size"], cfg["disturbance_time"], cfg["disturbance_batches"]))
    kw = {k: cfg[k] for k in ("observer", "p0", "m0", "Q", "S", "R", "P", "E", "u_max")}
    K = cfg["n_batches"]
    ctrl = design(model, **kw)
    rec = jl.simulate(plant, ctrl, K, jax.random.key(cfg["seed"]))
    res = summarise(rec)
    if cfg["observer"] == "ilo":  # ‖I − GᵉL‖₂ of (4.38): per-batch bound on the growth of y^e
        res["ilo_lifted_norm"] = ilo_lifted_norm(ctrl)
    e = point_errors(rec.y, POINTS, 1)
    dist = [b for b in cfg["disturbance_batches"] if b <= K]
    before = (min(dist) - 1) if dist else K
    res["error_max_before_disturbance"] = res["error_max"][before - 1]
    res["batch_before_disturbance"] = before
    last = max((b for b in range(1, K + 1) if b not in dist), default=K)
    res["error_max_last_undisturbed"] = res["error_max"][last - 1]
    res["batch_last_undisturbed"] = last
    e_star = np.asarray(ptp_converged_error(plant_sys, model, POINTS, N=N, Q=cfg["Q"], S=cfg["S"],
                                            R=cfg["R"]))
    res["e_star"] = e_star.tolist()
    res["e_star_max"] = float(np.max(np.abs(e_star)))
    res["points"] = {"t": list(TIMES), "value": list(VALUES)}
    if dist:
        b = min(dist)
        late = [i for i, t in enumerate(TIMES) if t >= cfg["disturbance_time"] + 25]
        res["disturbed_batch"] = b
        res["disturbed_error_at_points"] = e[b - 1].tolist()
        res["disturbed_max_error_late_points"] = float(np.max(np.abs(e[b - 1, late])))
        res["disturbance_peak"] = float(np.max(np.abs(w)))
    res["_records"] = {"main": rec}
    if cfg["constrained_run"]:
        plant0 = jl.LinearPlant(plant_sys, N)
        rec_c = jl.simulate(plant0, design(model, y_bounds=(cfg["y_lo"], cfg["y_hi"]), **kw), K,
                            jax.random.key(cfg["seed"]))
        res["constrained"] = summarise(rec_c)
        res["constrained"]["slack_max"] = np.asarray(rec_c.slack).max(axis=1).tolist()
        res["_records"]["constrained"] = rec_c
    return res


def figures(res, cfg) -> dict:
    """Figs 4.1-4.4: early iterations, the disturbed iterations, convergence, output bounds."""
    K, N = cfg["n_batches"], 100
    t = np.arange(N + 1)
    pts = (list(TIMES), list(VALUES))
    recs = res["_records"]
    Y, U = np.asarray(recs["main"].y)[:, :, 0], np.asarray(recs["main"].u)[:, :, 0]
    early = _figures.batches_within((1, 2, 3), K)
    figs = {}
    figs["fig4_1_output"], figs["fig4_1_input"] = _figures.output_input_figures(
        t, Y, U, early, points=pts, title="Fig. 4.1: early iterations")
    around = _figures.batches_within(range(13, 18), K)
    if around:
        figs["fig4_2_output"], figs["fig4_2_input"] = _figures.output_input_figures(
            t, Y, U, around, points=pts, title="Fig. 4.2: disturbance in iterations 14-15")
    figs["fig4_3_convergence"] = _figures.convergence(
        {"max |e| at points": np.array(res["error_max"])}, ylabel="max |e_k| at points",
        title="Fig. 4.3", hline=(res["e_star_max"], "max |e*| (4.68)"))
    if "constrained" in recs:
        rec_c = recs["constrained"]
        figs["fig4_4_output_constrained"], figs["fig4_4_input_constrained"] = (
            _figures.output_input_figures(
                t, np.asarray(rec_c.y)[:, :, 0], np.asarray(rec_c.u)[:, :, 0], early, points=pts,
                y_bounds=(cfg["y_lo"], cfg["y_hi"]), title="Fig. 4.4: with -3.5 <= y <= 5.5"))
    return figs


EXPERIMENT = register(
    "ch4-example1",
    description="PTP ILMPC, linear SISO plant with mismatch and a step disturbance (4.69)-(4.72); "
                "figures 4.1-4.4",
    params=PARAMS,
    quick=dict(n_batches=16, constrained_run=False),
    constraints=dict(n_batches=positive_int, disturbance_batches=list_of(positive_int, min_len=0),
                     disturbance_size=finite, disturbance_time=(nonneg_int, at_most(100)),
                     observer=one_of("kalman", "ilo"), p0=(positive_int, at_most(100)),
                     m0=(positive_int, at_most("p0")), Q=positive, S=nonneg, R=nonneg, P=nonneg,
                     E=positive, u_max=positive, y_lo=finite, y_hi=(finite, above("y_lo")),
                     constrained_run=boolean, seed=nonneg_int),
    help=dict(n_batches="iterations", disturbance_batches="iterations with the step disturbance",
              observer="'kalman' (batch-difference filter 2.34) or 'ilo' (4.31)-(4.33)",
              constrained_run="also run with the soft output bounds (4.72) (Fig. 4.4)"),
    thesis=(
        ThesisValue("max |e| at points converges (Fig. 4.3, log scale)", "figure only",
                    "error_max_last_undisturbed", "limit e* (4.68) in e_star_max; 1e-3 of the "
                    "range is 0.008"),
        ThesisValue("iteration 14: disturbance rejected within the iteration (Fig. 4.2)",
                    "qualitative", "disturbed_max_error_late_points", "max |e| at t ≥ 60"),
    ),
    assumptions=(
        "The disturbance d is a step of size 5 from t = 35 through 1/(5s+1) (ZOH), added "
        "to the output in iterations 14 and 15 only; no measurement noise in the plant.",
        "The Kalman covariances diag(0.1, 0.1, 0.001) are the state (0.1, 0.1) and input "
        "(0.001) blocks of the augmented model (2.58); measurement variance 0.001.",
        "Observer: the thesis's ILO (4.31)-(4.33), L = Cᵀ(CCᵀ)⁻¹, and (4.17) with "
        "Δx̂_k(t|t) = x̂_k(t|t) − x̂_{k−1}(t|t) of two ILO estimates.",
        "Realization (not printed in the thesis): the model is in observable canonical form "
        "of its ZOH transfer function (y = x_1), so diag(0.1, 0.1) is in output units. In "
        "jl.tf2ss's scaled realization (C ≈ [0.0056, 0]) the same covariances give a slow "
        "filter (max |e| 0.038 at iteration 13, 0.027 at 30 with the Kalman loop) and an ILO "
        "whose y^e grows ‖I − GᵉL‖₂ = 2.6× per batch (the ILO loop diverges); here "
        "‖I − GᵉL‖₂ = 0.013 and max |e| < 1e-3 of the range (0.008) from iteration 5 "
        "(0.0044 at 13).",
        "The output-constrained run (4.72) has no disturbance; batch 0 (the plant under u ≡ 0) "
        "seeds the controller's memory.",
    ),
    run=run,
    figures=figures,
)
