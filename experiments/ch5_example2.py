"""Chapter 5, Example 2: the linearised batch reactor (5.61)-(5.62) with three
reference types (normal, faster shut-down, faster start-up).

dT/dt and dC_A/dt of (5.61) with the values (5.62) (T₀ = 25 °C = 298.15 K in the
Arrhenius terms, e^{-E/RT₀}); output T (deviation, K), input the jacket
temperature T_j (deviation, K); ZOH at dt = 0.2 min, t = 0, 0.2, …, 100 (N = 500).
Continuous white noise w₁ ~ N(0, 1e-4), w₂ ~ N(0, 1e-3) (spectral densities) is
discretised by Van Loan's integral Q_d = ∫₀^dt e^{Aτ} Q_c e^{Aᵀτ} dτ; v ~ N(0, 0.1).
References: normal in batches 1-3, faster shut-down in 4-5, faster start-up in
6-7, repeated. A unit step and its response are known before batch 1 (a batch 0
that is not reported).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import jilmpc as jl
from jilmpc import analysis
from jilmpc.systems import c2d, van_loan

from .ch5_example1 import (
    controllers,
    monte_carlo_thesis_values,
    norms_figure,
    run_monte_carlo,
    shared_gains,
    summarise,
    tracking_figures,
)
from .registry import ThesisValue, at_most, finite, nonneg_int, one_of, positive_int, register

UA, DHV, K0, ER, T0, CA0 = 0.09, -1.64, 2.53e19, 13550.0, 298.15, 0.9
DT = 0.2
QC = np.diag([1e-4, 1e-3])
RV = 0.1
CYCLE = ("normal",) * 3 + ("shutdown",) * 2 + ("startup",) * 2


def reactor_continuous():
    """(A_c, B_c, C_c) of (5.61): states [T, C_A], input T_j, output T."""
    e = np.exp(-ER / T0)
    a11 = -K0 * DHV * ER * CA0**2 / T0**2 * e - UA
    a12 = -2.0 * DHV * K0 * CA0 * e
    a21 = -K0 * ER * CA0**2 / T0**2 * e
    a22 = -2.0 * K0 * CA0 * e
    return np.array([[a11, a12], [a21, a22]]), np.array([[UA], [0.0]]), np.array([[1.0, 0.0]])


def _ramp(t, t0, t1):
    s = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * s)


def reference_type(kind: str, N: int, amplitude: float) -> np.ndarray:
    """Smooth heat-up / hold / cool-down profile r(1..N) (deviation, K); see assumptions."""
    t = DT * np.arange(1, N + 1)
    T = DT * N
    heat, cool = {"normal": ((0, 0.25), (0.75, 1.0)), "shutdown": ((0, 0.25), (0.55, 0.75)),
                  "startup": ((0, 0.12), (0.75, 1.0))}[kind]
    return amplitude * (_ramp(t, heat[0] * T, heat[1] * T) - _ramp(t, cool[0] * T, cool[1] * T))


def run(*, N, n_batches, n_real, seed, p_ili, p_obs, era_order, ident, amplitude, tail) -> dict:
    """The three laws on the reactor (5.61)-(5.62) over the reference cycle; noise floor."""
    Ac, Bc, Cc = reactor_continuous()
    sysd = c2d(Ac, Bc, Cc, DT)
    A, B, C = (np.asarray(M) for M in (sysd.A, sysd.B, sysd.C))
    Qd = np.asarray(van_loan(Ac, QC, DT))
    plant = jl.stochastic_plant(A, B, C, np.eye(2), Qd, RV, N, dt=DT)
    types = {k: reference_type(k, N, amplitude) for k in ("normal", "shutdown", "startup")}
    kinds = ["normal"] + [CYCLE[k % len(CYCLE)] for k in range(n_batches + 1)]   # r_0..r_{K+1}
    refs = jnp.asarray(np.stack([types[k] for k in kinds]))
    floor = float(analysis.noise_floor(A, C, np.eye(2), Qd, RV, N))
    kw = dict(p=p_ili, p_obs=p_obs, era_order=era_order, Q_bkf=float(np.mean(np.diag(Qd))), R_bkf=RV,
              ident=ident, ili_method="chol", okid_method="chol")
    Ks = shared_gains(plant, jnp.ones(N), p_ili, kw["Q_bkf"], RV, n_batches + 1, "chol")
    out, timing = run_monte_carlo(plant, controllers(refs, jnp.ones(N), bkf_shared=Ks, **kw),
                                  n_batches + 1, jax.random.key(seed), n_real)
    res = summarise(out, floor, tail=tail, skip=1)
    res["noise_floor"] = floor
    res["sqrt2_floor"] = float(np.sqrt(2) * floor)
    res["Qd"] = Qd.tolist()
    res["timing_s"] = timing
    res["n_real"] = n_real
    res["reference_types"] = kinds[1:-1]

    res["error_norms_realisation0"] = {ap: out[ap]["error_norm"][0, 1:].tolist() for ap in out}
    res["_y0"] = {ap: out[ap]["y"][0][1:] for ap in out}   # batch 0 (the unit step) not shown
    res["_references"] = np.asarray(refs)[1:]
    return res


def figures(res, cfg) -> dict:
    """Figs 5.9-5.12: tracking per approach over the three reference types, mean error norms."""
    figs = tracking_figures(DT * np.arange(1, cfg["N"] + 1), res["_y0"], res["_references"],
                            (("deterministic", "5_9"), ("batch", "5_10"), ("time", "5_11")),
                            "Example 2")
    figs["fig5_12_error_norms"] = norms_figure(
        res, res["noise_floor"], f"Fig. 5.12: mean ‖e_k‖ over {cfg['n_real']} realisations")
    return figs


EXPERIMENT = register(
    "ch5-example2",
    description="Ch. 5 Example 2: linearised batch reactor (5.61)-(5.62) with normal / faster "
                "shut-down / faster start-up references; three approaches; Figs. 5.9-5.12",
    params={"N": 500, "n_batches": 21, "n_real": 32, "seed": 0, "p_ili": 300, "p_obs": 20, "era_order": 2,
            "ident": "deterministic", "amplitude": 10.0, "tail": 7},
    quick={"N": 500, "n_batches": 7, "n_real": 32, "tail": 3},
    constraints={"N": positive_int, "n_batches": positive_int, "n_real": positive_int,
                 "seed": nonneg_int, "p_ili": (positive_int, at_most("N")),
                 "p_obs": (positive_int, at_most("N")), "era_order": (positive_int, at_most("p_obs")),
                 "ident": one_of("deterministic", "true", "measured"), "amplitude": finite,
                 "tail": (positive_int, at_most("n_batches"))},
    help={"N": "samples (dt = 0.2 min; thesis 500)", "n_batches": "reported batches",
          "n_real": "noise realisations (vmap)", "p_ili": "Markov parameters identified by (5.21)",
          "p_obs": "OKID observer Markov parameters",
          "era_order": "ERA order", "ident": "output fed to identification",
          "amplitude": "reference plateau (K above T₀)",
          "tail": "final error = mean over the last `tail` batches"},
    thesis=(
        ThesisValue("noise floor ‖y‖ of (5.60)", "7.57", "noise_floor", "Van Loan discretisation"),
        *monte_carlo_thesis_values("Fig. 5.12"),
    ),
    assumptions=(
        "The thesis draws the three reference types only in figures: we use a cosine heat-up from 0 "
        "to `amplitude` K over 0-25 min, a hold, and a cosine cool-down over 75-100 min (normal); "
        "cool-down over 55-75 min (faster shut-down); heat-up over 0-12 min (faster start-up).",
        "Continuous noise intensities 1e-4, 1e-3 are spectral densities, discretised by Van Loan "
        "(gives 7.570 against the thesis's 7.57; Q_c·dt gives 7.5696, Q_c as a discrete covariance 9.30).",
        "Identification sees the noise-free response G_p u_k, as in Example 1 (see its assumptions); "
        "approach 2's Kalman gain comes from OKID on the measured outputs with p_obs = 20 (the true "
        "Kalman predictor has |λ| = 0.897, so 0.897^20 ≈ 0.11 of the observer is truncated; p_obs = 40 "
        "was 100× slower under vmap on CPU).",
        "(5.21) identifies p_ili = 300 Markov parameters (|λ(A)| = 0.98 per step: 0.98^300 ≈ 2e-3) "
        "by the Cholesky form of U_k^† (full row rank). With p = N the square U_k⁻¹ of a "
        "batch-varying input is numerically unstable (its inverse grows like |zero|^N): batch 3 "
        "overflows.",
        "Batch KF: Q = mean diag(Q_d) (the thesis gives none for this example), R = 0.1; P_0 → ∞; "
        "gains from the step-response model, shared by realisations (as Example 1).",
        "Batch 0 (unit step, not reported) gives the step response the thesis assumes known; its "
        "reference slot is the normal profile.",
    ),
    run=run,
    figures=figures,
)
