"""Chapter 1, Example 1.1: model-inversion ILC u_{k+1} = u_k + T_e^i e_k (1.23) with three models.

Plant (1.19), models (1.20)–(1.22), terminal time N = 100, zero initial state.
T_s is the plant's lifted matrix and T_e^i the pseudo-inverse of model i's lifted
matrix, both the impulse-response (Markov-parameter) Toeplitz matrix G of (1.12),
which the thesis calls the "step response matrix". With these, the convergence
measure ‖I − T_e^i T_s‖₂ of (1.24) prints as 0.5745, 0.9977 and 2.7664. (Lifted
*step*-response matrices, G times the cumulative-sum I_L, give 0.5745, 0.9977 and
2.5090, so the third number identifies the impulse-response matrices.)

Model 3 has a non-minimum-phase zero at z = 12.15, so its lifted matrix is singular
to working precision (one singular value 5·10⁻¹⁸ of the largest, condition number
2·10¹⁷). The pseudo-inverse drops exactly that singular value for any relative
tolerance between 1e-15 and 1e-6 (both NumPy's and JAX's defaults, and MATLAB's
``pinv``), giving 2.7664; the exact inverse would give ~6·10¹⁰⁸.

The reference of Fig. 1.2 is not given in the text. We use one period of a sine,
r(t) = sin(2πt/N), t = 0..N (r(0) = 0, matching the zero initial state).

Thesis claims checked: models 1 and 2 converge (error norm falls by orders of
magnitude; model 2 slowly, ‖·‖₂ = 0.9977 just below 1), model 3 diverges.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jilmpc import analysis, plotting
from jilmpc.controllers import ILCController, general_law
from jilmpc.lifted import cumulative_matrix, lifted
from jilmpc.plants import LinearPlant
from jilmpc.simulate import simulate
from jilmpc.systems import StateSpace

from . import _figures
from .registry import ThesisValue, positive_int, register


def plant() -> StateSpace:
    """Plant (1.19) (its C printed without the x(t); C = [1, 0.5])."""
    return StateSpace([[-0.8, -0.2], [1.0, 0.0]], [0.5, 1.0], [1.0, 0.5])


def models() -> dict[str, StateSpace]:
    """Models (1.20)–(1.22)."""
    return {
        "model1": StateSpace([[-0.7, -0.1], [0.9, 0.0]], [0.4, 0.9], [0.9, 0.4]),
        "model2": StateSpace([[-0.8, -0.5], [1.3, 0.0]], [0.5, 1.0], [10.0, 0.5]),
        "model3": StateSpace([[-0.7, -0.1], [0.9, 0.0]], [0.4, 0.9], [-1.0, 0.4]),
    }


def reference(N: int) -> np.ndarray:
    """Assumed reference of Fig. 1.2: r(t) = sin(2πt/N), t = 0..N, shape (N+1,)."""
    t = np.arange(N + 1)
    return np.sin(2 * np.pi * t / N)


def run(*, N: int, n_batches: int) -> dict:
    """Run Example 1.1 for all three models; return norms (1.24) and per-batch error norms."""
    Ts = lifted(plant(), N)[0]
    r_full = reference(N)
    r = jnp.asarray(r_full[1:, None])
    names = list(models())
    Gms = [lifted(m, N)[0] for m in models().values()]
    Tes = jnp.stack([jnp.linalg.pinv(Gm) for Gm in Gms])

    # the plant (1.19) in the closed loop, whose lifted map is T_s; one vmapped run over
    # the three learning matrices; u_1 = 0 (batch 0 of simulate is not learned from)
    def run_law(Te):
        ctrl = ILCController(general_law(jnp.eye(N), Te), reference=r, u1=0.0)
        return simulate(LinearPlant(plant(), N), ctrl, n_batches, jax.random.key(0))

    rec = jax.vmap(run_law)(Tes)

    IL = cumulative_matrix(N, 1)
    norms, norms_1, norms_inf, rho, step_norms, cond = {}, {}, {}, {}, {}, {}
    for name, Gm, Te in zip(names, Gms, Tes, strict=True):
        M = analysis.ilc_input_map(Ts, Te)
        norms[name] = float(analysis.induced_norm(M, 2))
        norms_1[name] = float(analysis.induced_norm(M, 1))
        norms_inf[name] = float(analysis.induced_norm(M, np.inf))
        rho[name] = float(analysis.spectral_radius(M))
        step_norms[name] = float(analysis.induced_norm(
            analysis.ilc_input_map(Ts @ IL, jnp.linalg.pinv(Gm @ IL)), 2))
        cond[name] = float(np.linalg.cond(np.asarray(Gm)))

    err = {name: np.asarray(rec.error_norm[i]) for i, name in enumerate(names)}
    ratio = {name: float(err[name][-1] / err[name][0]) for name in names}
    converges = {name: bool(ratio[name] < 1e-1 and np.all(np.diff(err[name]) < 0)) for name in names}
    diverges = {name: bool(ratio[name] > 10.0) for name in names}

    return {
        "norms": norms,
        "norms_printed": {k: f"{v:.4f}" for k, v in norms.items()},
        "norms_1": norms_1,
        "norms_inf": norms_inf,
        "spectral_radius": rho,
        "step_response_variant_norms": step_norms,
        "model_condition_number": cond,
        "error_norms": {k: v.tolist() for k, v in err.items()},
        "final_to_initial_error_ratio": ratio,
        "converges": converges,
        "diverges": diverges,
        "reference": "r(t) = sin(2*pi*t/N), t = 0..N (assumed; Fig. 1.2 not in the text)",
        "_y": np.asarray(rec.y)[..., 0],  # (3, K, N+1): y(0..N) per model
        "_reference": r_full,
    }


def figures(res, cfg) -> dict:
    """Figs 1.2-1.7: the reference, each model's outputs per batch, the error norms."""
    N, K = cfg["N"], cfg["n_batches"]
    t = np.arange(N + 1)
    r_full = res["_reference"]
    err = {k: np.asarray(v) for k, v in res["error_norms"].items()}
    figs = {"fig1_2_reference": _figures.final_batches(
        t, {"r(t) = sin(2πt/N)": r_full}, ylabel="r(t)",
        title="Fig. 1.2: reference trajectory (assumed)")}
    for i, (name, fig_no) in enumerate(zip(err, ("1_3", "1_4", "1_5"), strict=True)):
        batches = _figures.batches_within((1, 2, 3, 5, K) if name != "model3" else (1, 2, 3, 4), K)
        figs[f"fig{fig_no}_{name}"] = plotting.batch_lines(
            t, res["_y"][i], batches, reference=r_full, ylabel="y",
            title=f"Fig. {fig_no.replace('_', '.')}: result with the "
                  f"{('1st', '2nd', '3rd')[i]} model")
    figs["fig1_6_convergence_models12"] = _figures.convergence(
        {"1st model": err["model1"], "2nd model": err["model2"]},
        title="Fig. 1.6: convergence with the 1st and 2nd models")
    figs["fig1_7_convergence_model3"] = _figures.convergence(
        {"3rd model": err["model3"]}, title="Fig. 1.7: convergence with the 3rd model (diverges)")
    return figs


EXPERIMENT = register(
    "ch1-example-1-1",
    description="Example 1.1: model-inversion ILC (1.23) with three models; norms (1.24), Figs 1.2-1.7",
    params={"N": 100, "n_batches": 30},
    quick={"n_batches": 12},
    constraints={"N": positive_int, "n_batches": positive_int},
    help={
        "N": "terminal time (batch length); the thesis uses 100",
        "n_batches": "number of batches K",
    },
    thesis=(
        ThesisValue("‖I − T_e^1 T_s‖₂ (1.24)", "0.5745", "norms.model1", "2-norm of the input map"),
        ThesisValue("‖I − T_e^2 T_s‖₂ (1.24)", "0.9977", "norms.model2", "2-norm of the input map"),
        ThesisValue("‖I − T_e^3 T_s‖₂ (1.24)", "2.7664", "norms.model3",
                    "pinv drops model 3's one numerically zero singular value"),
    ),
    assumptions=(
        "Reference of Fig. 1.2 not in the text: r(t) = sin(2πt/N), t = 0..N.",
        "T_s and the matrices inverted for T_e^i are the lifted impulse-response (Markov) "
        "matrices G of (1.12); lifted step-response matrices would give 2.5090, not 2.7664, "
        "for model 3.",
        "T_e^i = pinv(G_i) with the default relative tolerance; model 3's G is singular to "
        "working precision (nonminimum-phase zero at 12.15) and any tolerance in 1e-15..1e-6 "
        "gives the same result.",
        "u_1 = 0 (zero input in the first batch).",
    ),
    run=run,
    figures=figures,
)
