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
import matplotlib.pyplot as plt
import numpy as np

from jilmpc import analysis, plotting
from jilmpc.controllers import ILMPC
from jilmpc.estimation import Noise
from jilmpc.plants import BatchReactor, Disturbance, open_loop
from jilmpc.simulate import simulate
from jilmpc.systems import StateSpace

from .registry import register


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


@register(
    "ch3-example",
    description="Ch. 3 example: ILMPC with δu weight R on the batch reactor (3.30)-(3.32); "
                "disturbance rejection (batch 7) and converged error e* (3.26) vs R; Figs 3.1-3.6",
    params={"N": 100, "n_batches_dist": 10, "n_batches_R": 300, "d_size": 2.0, "t_dist": 40,
            "batch_dist": 7, "seed": 0, "figures": True},
    quick={"n_batches_dist": 8, "n_batches_R": 12, "figures": False},
    help={"N": "batch length (min)", "n_batches_dist": "batches of the disturbance run",
          "n_batches_R": "batches of each R run", "d_size": "step size of the disturbance",
          "t_dist": "disturbance start (min)", "batch_dist": "batch with the disturbance",
          "seed": "PRNG seed", "figures": "write PNG figures"},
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
)
def run(out_dir, *, N, n_batches_dist, n_batches_R, d_size, t_dist, batch_dist, seed, figures):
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
    if figures:
        t = np.arange(N + 1, dtype=float)
        tu = np.arange(N, dtype=float)
        rr = np.r_[0.0, r[:, 0]]
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        sig = np.where(np.arange(N + 1) >= t_dist, d_size, 0.0)
        ax.step(t, sig, where="post", label=f"d (batch {batch_dist})")
        ax.set_xlabel("time (min)")
        ax.set_ylabel("d")
        ax.grid(alpha=0.3)
        ax.legend()
        plotting.save(fig, out_dir / "fig3_1_disturbance")
        plotting.save(plotting.batch_lines(t, rec1.y[..., 0], [1, 2], reference=rr, ylabel="T − 25 (°C)",
                                           xlabel="time (min)", title="Fig. 3.2 R = 0.01, S = 0.05"),
                      out_dir / "fig3_2_outputs")
        kk = [k for k in (batch_dist - 1, batch_dist, batch_dist + 1) if 1 <= k <= n_batches_dist]
        plotting.save(plotting.batch_lines(t, rec1.y[..., 0], kk, reference=rr, ylabel="T − 25 (°C)",
                                           xlabel="time (min)", title="Fig. 3.3 disturbance rejection"),
                      out_dir / "fig3_3_disturbance")
        plotting.save(plotting.error_norms(rec1.error_norm, title="Fig. 3.4 convergence"),
                      out_dir / "fig3_4_error_norms")
        fig, axs = plt.subplots(2, 1, figsize=(6.4, 6.0))
        for name, rec in runs.items():
            axs[0].plot(t, rec.y[-1, :, 0], label=name)
            axs[1].step(tu, rec.u[-1, :, 0], where="post", label=name)
        axs[0].plot(t, rr, "k--", label="reference")
        axs[0].set_ylabel("T − 25 (°C)")
        axs[1].set_ylabel("T_j − 25 (°C)")
        axs[1].set_xlabel("time (min)")
        for a in axs:
            a.grid(alpha=0.3)
            a.legend(fontsize=8)
        fig.tight_layout()
        plotting.save(fig, out_dir / "fig3_5_outputs_inputs")
        fig = plotting.error_norms({n: rec.error_norm for n, rec in runs.items()},
                                   title="Fig. 3.6 convergence (S = 0.01)")
        ax = fig.axes[0]
        for name in runs:
            ax.axhline(max(np.linalg.norm(estars[name]), 1e-16), ls=":", lw=1.0)
        plotting.save(fig, out_dir / "fig3_6_error_norms")
    return res
