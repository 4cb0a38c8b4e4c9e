"""Chapter 3 example (§3.3): ILMPC with a δu weight R on the nonlinear batch reactor.

Plant (3.30)–(3.31) (``jl.BatchReactor`` with E/R = 13 500 K, deviation variables about
25 °C), model (3.32), p = 80, m = 10, Q = I. First run: R = 0.01, Ch. 3's S = 0.05 (P
here); an unknown output disturbance 2/(3s+1) (step) in batch 7 (Figs 3.1–3.4). Second
set: R ∈ {0.1, 0.01, 0} with S = 0.01 (Figs 3.5–3.6): R > 0 leaves a nonzero converged
error e* (3.26), R = 0 drives it to zero (Theorem 3.2). e* is evaluated with the plant
linearised (by ``jax.jacrev`` through the diffrax plant) about the last batch's input:
y ≈ y(u_K) + J (u − u_K), i.e. (3.26) with G_p I_L = J and r replaced by r − (y(u_K) − J u_K).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jilmpc import analysis, plotting
from jilmpc.controllers import ILMPC
from jilmpc.estimation import Noise
from jilmpc.plants import BatchReactor, Disturbance, open_loop
from jilmpc.simulate import simulate
from jilmpc.systems import StateSpace

from . import _figures
from .registry import at_least, at_most, finite, nonneg_int, positive_int, register


def reactor_model_thesis() -> StateSpace:
    """The thesis's identified reactor model (2.74) in the realisation (3.32) (dt = 1 min).

    ``A = [[0.9153, −0.0416], [0.0313, 0]]``, ``B = [1, 0]ᵀ``, ``C = [0.0436, 1.3600]``:
    (0.0436 z + 0.0426)/(z² − 0.9153 z + 0.0013), deviation variables u = T_j − 25 °C,
    y = T − 25 °C.
    """
    return StateSpace([[0.9153, -0.0416], [0.0313, 0.0]], [[1.0], [0.0]], [[0.0436, 1.3600]], dt=1.0)


def reference(N: int, size: float = 5.0, tau: float = 10.0) -> np.ndarray:
    """Assumed reference (N, 1) in °C above 25 °C: size·(1 − (1 + t/τ)e^{−t/τ}), t = 1..N min."""
    t = np.arange(1, N + 1, dtype=float)
    return (size * (1.0 - (1.0 + t / tau) * np.exp(-t / tau)))[:, None]


@eqx.filter_jit
def _response_and_jacobian(plant, u):
    """y(1..N) of the plant under u (N,) and its Jacobian dy/du (reverse mode through diffrax)."""

    def y_of(uu):
        return open_loop(plant, uu.reshape(-1, 1), jax.random.key(0), jnp.int32(1))[1][1:, 0]

    return y_of(u), jax.jacrev(y_of)(u)


def linearised_estar(ctrl, plant, u):
    """e* of (3.26) with the plant linearised about the input u (N, 1)."""
    y0, J = _response_and_jacobian(plant, jnp.asarray(u).reshape(-1))
    J = np.asarray(J)
    free = np.asarray(y0) - J @ np.asarray(u).reshape(-1)
    return analysis.ilmpc_converged_error(ctrl, J, free=free[:, None])


def run(*, N, n_batches_dist, n_batches_R, d_size, t_dist, batch_dist, seed):
    """The batch-7 disturbance run, then R ∈ {0.1, 0.01, 0} against e* (3.26)."""
    model = reactor_model_thesis()
    r = reference(N)
    noise = Noise(Qx=0.01, Qu=0.01, Rn=1e-4)
    dist = Disturbance(d_size, at=int(t_dist), through=([1.0], [3.0, 1.0]), batches=batch_dist)
    plant_d = BatchReactor(N=N, E_R=13500.0, u_offset=25.0, y_offset=25.0, disturbances=(dist,))
    plant = BatchReactor(N=N, E_R=13500.0, u_offset=25.0, y_offset=25.0)
    key = jax.random.key(seed)
    c1 = ILMPC(model, reference=r, p=80, m=10, Q=1.0, R=0.01, P=0.05, noise=noise)
    rec1 = simulate(plant_d, c1, n_batches_dist, key)
    res = {"disturbance_run": {"error_norm": rec1.error_norm, "batch": batch_dist}}
    kd = batch_dist - 1
    if 2 <= batch_dist <= n_batches_dist:
        res["disturbance_run"]["increase"] = float(rec1.error_norm[kd] - rec1.error_norm[kd - 1])
    runs, estars = {}, {}
    base = ILMPC(model, reference=r, p=80, m=10, Q=1.0, R=0.01, P=0.01, noise=noise)
    for R in (0.1, 0.01, 0.0):
        ctrl = eqx.tree_at(lambda c: c.R, base, R * jnp.eye(1))  # same structure: one compile
        rec = simulate(plant, ctrl, n_batches_R, key)
        es = linearised_estar(ctrl, plant, rec.u[-1])
        runs[f"R={R}"] = rec
        estars[f"R={R}"] = es
    res["R_runs"] = {
        name: {"error_norm": rec.error_norm, "estar_norm": float(np.linalg.norm(estars[name])),
               "final_error_norm": float(rec.error_norm[-1]),
               "final_vs_estar_max": float(np.max(np.abs(np.asarray(rec.e[-1]) - estars[name])))}
        for name, rec in runs.items()}
    res["_records"] = {"disturbance": rec1, **runs}
    res["_reference"] = np.r_[0.0, r[:, 0]]
    return res


def figures(res, cfg) -> dict:
    """Figs 3.1-3.6: the disturbance, its rejection, convergence, and the R runs."""
    N, bd, K1 = cfg["N"], cfg["batch_dist"], cfg["n_batches_dist"]
    t = np.arange(N + 1, dtype=float)
    recs, rr = dict(res["_records"]), res["_reference"]
    rec1 = recs.pop("disturbance")
    y1 = np.asarray(rec1.y)[..., 0]
    y_label, u_label, t_label = "T − 25 (°C)", "T_j − 25 (°C)", "time (min)"
    figs = {
        "fig3_1_disturbance": _figures.disturbance_profile(
            t, {f"d (batch {bd})": _figures.step_signal(N + 1, cfg["t_dist"], cfg["d_size"])},
            xlabel=t_label),
        "fig3_2_outputs": plotting.batch_lines(t, y1, [1, 2], reference=rr, ylabel=y_label,
                                               xlabel=t_label, title="Fig. 3.2 R = 0.01, S = 0.05"),
        "fig3_3_disturbance": plotting.batch_lines(
            t, y1, _figures.batches_within((bd - 1, bd, bd + 1), K1), reference=rr,
            ylabel=y_label, xlabel=t_label, title="Fig. 3.3 disturbance rejection"),
        "fig3_4_error_norms": _figures.convergence(rec1.error_norm, title="Fig. 3.4 convergence"),
    }
    figs["fig3_5_outputs_inputs"] = _figures.final_outputs_inputs(
        t, {n: np.asarray(rec.y)[-1, :, 0] for n, rec in recs.items()},
        {n: np.asarray(rec.u)[-1, :, 0] for n, rec in recs.items()}, reference=rr,
        ylabel=y_label, ulabel=u_label, xlabel=t_label, title="Fig. 3.5 last batch per R")
    figs["fig3_6_error_norms"] = _figures.convergence(
        {n: rec.error_norm for n, rec in recs.items()},
        levels={f"‖e*‖ {n}": v["estar_norm"] for n, v in res["R_runs"].items()},
        title="Fig. 3.6 convergence (S = 0.01)")
    return figs


EXPERIMENT = register(
    "ch3-example",
    description="Ch. 3 example: ILMPC with δu weight R on the batch reactor (3.30)-(3.32); "
                "disturbance rejection (batch 7) and converged error e* (3.26) vs R; Figs 3.1-3.6",
    params={"N": 100, "n_batches_dist": 10, "n_batches_R": 300, "d_size": 2.0, "t_dist": 40,
            "batch_dist": 7, "seed": 0},
    quick={"n_batches_dist": 8, "n_batches_R": 12},
    constraints={"N": (positive_int, at_least(80)),   # the horizon p = 80 of (3.30)
                 "n_batches_dist": positive_int, "n_batches_R": positive_int, "d_size": finite,
                 "t_dist": (nonneg_int, at_most("N")), "batch_dist": positive_int,
                 "seed": nonneg_int},
    help={"N": "batch length (min)", "n_batches_dist": "batches of the disturbance run",
          "n_batches_R": "batches of each R run", "d_size": "step size of the disturbance",
          "t_dist": "disturbance start (min)", "batch_dist": "batch with the disturbance",
          "seed": "PRNG seed"},
    assumptions=(
        "Batch length not given: N = 100 min (sampling 1 min).",
        "Reference not given: T rises smoothly by 5 °C above 25 °C, "
        "r(t) = 5(1 − (1 + t/10)e^{−t/10}).",
        "Disturbance: a step of size 2 at t = 40 min in batch 7, through 1/(3s+1), added to T.",
        "Kalman design not given in Ch. 3: Q_x = Q_u = 0.01 I, R_n = 1e-4 (as Case 3 (2.75)); "
        "the plant is noise-free.",
        "Ch. 3's S (on Δu) is P here; Q = I throughout.",
        "e* uses the plant linearised about the last batch's input (the plant is nonlinear).",
    ),
    run=run,
    figures=figures,
)
