"""Chapter 4, Example 4 (§4.4.4): PTP ILMPC of the nonlinear semi-batch reactor (4.78).

The plant is :func:`jilmpc.plants.SemiBatchReactor` (an ODEPlant, diffrax); the controller
model is either the thesis's printed linear model (4.79) or our own linearisation of
(4.78) (``model="linearised"``, :func:`jilmpc.plants.linear_model`): jax.jacfwd at
x_s = [298.15, 1, 0, 1, 100], u_s = [0, 298.15], ZOH at 1 min, minimal realisation,
incremental augmentation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import jilmpc as jl
from jilmpc.plants import SemiBatchReactor, linear_model
from jilmpc.qp import QPSettings
from jilmpc.systems import StateSpace, markov_parameters

from . import _figures
from .ch4_example1 import ilo_lifted_norm
from .registry import (
    ThesisValue,
    at_most,
    nonneg,
    nonneg_int,
    one_of,
    positive,
    positive_int,
    register,
)

X_S = (298.15, 1.0, 0.0, 1.0, 100.0)
U_S = (0.0, 298.15)

# (4.79), incremental form x = [x̄; u(t−1)], input δu.
_A79 = np.array([
    [2.367, -1.300, -0.002, 0.088, 0.025],
    [1.631, -0.548, -0.003, 0.076, 0.027],
    [0.003, -0.003, 1.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 0.0, 1.0],
])
_B79 = np.array([[0.088, 0.025], [0.076, 0.027], [1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
_C79 = np.array([[0.680, 0.734, 0.001, 0.0, 0.0], [-49.855, 46.189, 0.911, 0.0, 0.0]])


def thesis_model(*, augmented: bool = False) -> StateSpace:
    """The thesis's linear model (4.79).

    ``augmented=True``: the printed 5-state incremental model (input δu).
    ``augmented=False``: its core (Ā, B̄, C̄) with input u (3 states), from which
    :func:`jilmpc.systems.incremental` gives (4.79) back exactly.
    """
    if augmented:
        return StateSpace(_A79, _B79, _C79, dt=1.0)
    return StateSpace(_A79[:3, :3], _A79[:3, 3:], _C79[:, :3], dt=1.0)


def linearised_model(plant=None, *, augmented: bool = True) -> StateSpace:
    """Our linear model of (4.78) at (X_S, U_S): :func:`jilmpc.plants.linear_model` (jacfwd →
    ZOH → minimal realisation → incremental).

    Returns the 5-state incremental model if ``augmented`` (compare (4.79)), else the
    3-state minimal model with input u.
    """
    plant = SemiBatchReactor() if plant is None else plant
    return linear_model(plant, X_S, U_S, augmented=augmented)


def compare_models(lin: StateSpace, thesis: StateSpace, n: int = 10) -> dict:
    """Eigenvalues and Markov parameters of two incremental models of the reactor.

    The Markov parameters C Aⁱ B of an incremental model are the step-response
    coefficients of the core model; both are printed, with the minimal order of ours.
    """
    core = linearised_model(augmented=False)
    M_lin = np.asarray(markov_parameters(lin, n))
    M_th = np.asarray(markov_parameters(thesis, n))
    core_th = thesis_model()
    return {
        "minimal_order": core.n_x,
        "eig_linearised": sorted(np.linalg.eigvals(np.asarray(core.A)).real.tolist()),
        "eig_thesis": sorted(np.linalg.eigvals(np.asarray(core_th.A)).real.tolist()),
        "markov_linearised": M_lin.tolist(),
        "markov_thesis": M_th.tolist(),
        "markov_rel_diff": (np.abs(M_lin - M_th) / np.maximum(np.abs(M_th), 1e-3)).max(axis=0).tolist(),
    }


# --- the experiment ---------------------------------------------------------------

T_S = 298.15  # deviation offsets: x_s, u_s of (4.79); y_s = [T_s, 0]


def reactor_points(T_ref=308.15, T_end=303.15, yield_ref=42.0, t_from=30, t_to=80):
    """Reference points in deviation variables: T over t_from..t_to and at 100, yield at 100."""
    return [[(t, T_ref - T_S) for t in range(t_from, t_to + 1)] + [(100, T_end - T_S)],
            [(100, yield_ref)]]


def design(model, *, y_constraint=True, T_max=311.15, p0=100, m0=40, Q=1.0, S=0.0, R=0.01, P=0.02,
           E=1e5, observer="ilo", qp_max_iter=4000, points=None):
    """The PTP ILMPC of Example 4 with the constraints (4.80), in deviation variables."""
    us = np.array(U_S)
    y_bounds = (None, np.array([T_max - T_S, np.inf])) if y_constraint else None
    return jl.ILMPC(
        model, points=reactor_points() if points is None else points, N=100, p=p0, m=m0, Q=Q,
        S=S, R=R, P=P, E=E,
        u_bounds=(np.array([0.5, 293.15]) - us, np.array([1.5, 318.15]) - us),
        du_bounds=(np.array([-0.5, -3.0]), np.array([0.5, 3.0])), y_bounds=y_bounds,
        noise=jl.Noise(Qx=[0.1, 0.1, 0.1], Qu=[0.01, 0.01], Rn=[0.001, 0.001]),
        observer=observer, qp_settings=QPSettings(max_iter=qp_max_iter))


def best_constant_feed_yield(plant=None, T_ref=308.15, t_switch=85, T_end=303.15):
    """Terminal yield of the reactor under Q_feed = 1.5 L/min (its bound) from 31 min and a
    stiff proportional T_j law holding T at T_ref until t_switch, then T_end: an
    upper-bound probe of what (4.80) allows (the yield grows with Q_feed here)."""
    plant = SemiBatchReactor() if plant is None else plant
    Tt = jnp.where(jnp.arange(101) <= t_switch, T_ref, T_end)

    def body(s, t):
        Tj = jnp.clip(Tt[t + 1] + 20.0 * (Tt[t + 1] - s.x[0]), 293.15, 318.15)
        s = plant.step(s, jnp.array([1.5, Tj]), t)
        return s, plant.output(s, t + 1)[1]

    _, ys = jax.lax.scan(body, plant.reset(jax.random.key(0), 1), jnp.arange(100))
    return float(ys[-1, 1]), float(ys[:, 0].max())


def max_open_loop_yield(plant=None, *, T_weight=0.0, Q0=1.5, Tj0=300.0, maxiter=300):
    """Independent check of the admissible yield: maximise V·C_C(100) of the diffrax reactor
    over a piecewise-constant input (Q_feed on t = 31..99, T_j on t = 0..99) with
    scipy L-BFGS-B (gradients by jax through diffrax).

    Bounds (4.80): 0.5 ≤ Q_feed ≤ 1.5 L/min, 293.15 ≤ T_j ≤ 318.15 K as box bounds;
    |δQ_feed| ≤ 0.5, |δT_j| ≤ 3 K and T ≤ 311.15 K as quadratic penalties (weight 1e3).
    ``T_weight`` > 0 adds T_weight·Σ(T − T_ref)² over the reference points of
    :func:`reactor_points` (the thesis's temperature objective). Needs scipy.

    Returns:
        dict(yield_mol, T_max, T_point_error_max (K), Q (69,), Tj (100,), iterations).
    """
    from scipy.optimize import minimize  # scipy is a test dependency, not a runtime one

    plant = SemiBatchReactor(rtol=1e-7, atol=1e-7) if plant is None else plant
    N, nq = 100, 69
    pts = reactor_points()[0]
    mask = np.zeros(N, bool)
    T_ref = np.zeros(N)
    for t, v in pts:
        mask[t - 1], T_ref[t - 1] = True, v + T_S

    def outputs(z):
        Q = jnp.concatenate([jnp.full(N - nq, 0.5), z[:nq]])   # gated closed before 31 min

        def body(st, t):
            st = plant.step(st, jnp.stack([Q[t], z[nq + t]]), t)
            return st, plant.output(st, t + 1)[1]

        return jax.lax.scan(body, plant.reset(jax.random.key(0), 1), jnp.arange(N))[1]

    def cost(z):
        y = outputs(z)
        pen = lambda a: jnp.sum(jnp.maximum(a, 0.0) ** 2)   # noqa: E731
        J = -y[-1, 1] + T_weight * jnp.sum(jnp.where(mask, (y[:, 0] - T_ref) ** 2, 0.0))
        J += 1e3 * pen(y[:, 0] - 311.15)
        J += 1e3 * pen(jnp.abs(jnp.diff(jnp.concatenate([jnp.array([U_S[1]]), z[nq:]]))) - 3.0)
        return J + 1e3 * pen(jnp.abs(jnp.diff(z[:nq])) - 0.5)

    vg = jax.jit(jax.value_and_grad(cost))
    z0 = np.concatenate([np.full(nq, Q0), np.full(N, Tj0)])
    res = minimize(lambda z: tuple(np.asarray(a, float) for a in vg(z)), z0, jac=True,
                   method="L-BFGS-B", bounds=[(0.5, 1.5)] * nq + [(293.15, 318.15)] * N,
                   options=dict(maxiter=maxiter))
    y = np.asarray(jax.jit(outputs)(jnp.asarray(res.x)))
    return dict(yield_mol=float(y[-1, 1]), T_max=float(y[:, 0].max()),
                T_point_error_max=float(np.abs(y[mask, 0] - T_ref[mask]).max()),
                Q=res.x[:nq].tolist(), Tj=res.x[nq:].tolist(), iterations=int(res.nit))


def selectivity_ratio(T, plant=None):
    """κ(T) = k₂(T)/k₁(T) = (k₂₀/k₁₀)·exp(−(E₂ − E₁)/(R T)) of the reactions of (4.78).

    ``T`` in K (scalar or array); ``plant``: a :func:`~jilmpc.plants.SemiBatchReactor`
    (default: the printed parameters), whose k10, k20, E1_R, E2_R (E/R in K) are used.
    """
    p = (SemiBatchReactor() if plant is None else plant).params
    return (float(p["k20"]) / float(p["k10"])
            * np.exp(-(float(p["E2_R"]) - float(p["E1_R"])) / np.asarray(T, float)))


def yield_bound(plant=None, *, Tj_min=293.15) -> dict:
    """Upper bound on the yield n_C = V·C_C of (4.78) at any time, for any input with
    Q_feed ≥ 0 and T_j ≥ ``Tj_min`` (so for every input (4.80) admits).

    Derivation. With n_A = V C_A, n_C = V C_C and dV/dt = Q_feed, (4.78) gives
    dn_A/dt = −V r₁ and dn_C/dt = V (r₁ − r₂) (the feed carries B only), r₁ = k₁ C_A C_B,
    r₂ = k₂ C_B C_C. Wherever C_B > 0 the trajectory moves along n_A (decreasing) with

        d n_C / d n_A = −1 + κ(T) · n_C / n_A,    κ = k₂/k₁ (:func:`selectivity_ratio`),

    which depends on T only: not on the feed, the volume or C_B (where C_B = 0 nothing
    moves). Temperature: the reactions are exothermic (ΔH/ρC_p < 0) and dT/dt =
    Q/V (T_feed − T) − UA/(ρC_p V) (T − T_j) + heat, so T cannot fall below
    T_min = min(T(0), T_feed, Tj_min) = 293.15 K; E₂ > E₁ makes κ increase with T, so
    κ(T) ≥ κ_min = κ(T_min). Comparison: let c̄(n_A) solve the ratio ODE with κ ≡ κ_min
    from c̄(n_A0) = 0. Along any trajectory w = n_C − c̄(n_A) has
    dw/dt = (−dn_A/dt)(κ_min c̄ − κ n_C)/n_A ≤ −(−dn_A/dt) κ_min w / n_A (n_C ≥ 0, κ ≥ κ_min),
    w(0) = 0, so w ≤ 0: n_C(t) ≤ c̄(n_A(t)). The linear ODE dc̄/dn_A − κ c̄/n_A = −1 has
    c̄(a) = (a^κ n_A0^{1−κ} − a)/(1 − κ), maximal at a = n_A0 κ^{1/(1−κ)}, where

        n_C ≤ n_A0 · κ_min^{κ_min/(1−κ_min)}        (κ_min ≠ 1; n_C(0) = 0).

    At the printed parameters κ_min = 0.0884 and n_A0 = C_A(0) V(0) = 50 mol: ≈ 39.52 mol
    for any input whatsoever, below the thesis's 42.000. (At T = 308.15 K, the
    reference, the same formula gives 38.26 mol.)

    Args:
        plant: a :func:`~jilmpc.plants.SemiBatchReactor` (default: the printed parameters
            and initial state x0 = [298 K, 1, 0, 0 mol/L, 50 L]); its C_C(0) must be 0.
        Tj_min: the lowest jacket temperature the inputs may take (K), (4.80).

    Returns:
        dict(bound_mol, kappa_min, T_min (K), n_A0 (mol)).

    Example:
        >>> b = yield_bound()
        >>> print(f"{b['bound_mol']:.2f} mol, kappa_min = {b['kappa_min']:.4f}")
        39.52 mol, kappa_min = 0.0884
    """
    plant = SemiBatchReactor() if plant is None else plant
    p = {k: float(v) for k, v in plant.params.items()}
    T0, CA0, _, CC0, V0 = (float(v) for v in np.asarray(plant.x0))
    if CC0 != 0.0:
        raise ValueError(f"x0 must start without product (C_C(0) = 0), got C_C(0) = {CC0}")
    if p["dH1_rhoCp"] > 0 or p["dH2_rhoCp"] > 0 or p["E2_R"] < p["E1_R"]:
        raise ValueError("yield_bound needs exothermic reactions (dH1_rhoCp, dH2_rhoCp ≤ 0) "
                         "and E2_R ≥ E1_R (κ increasing in T)")
    T_min = min(T0, p["T_feed"], float(Tj_min))
    kappa = float(selectivity_ratio(T_min, plant))
    if abs(kappa - 1.0) < 1e-12:
        raise ValueError("κ_min = 1: the closed form n_A0 κ^{κ/(1−κ)} tends to n_A0/e; "
                         "not implemented")
    nA0 = CA0 * V0
    return dict(bound_mol=nA0 * kappa ** (kappa / (1.0 - kappa)), kappa_min=kappa,
                T_min=T_min, n_A0=nA0)


def _summ(rec):
    Y = np.asarray(rec.y)
    return {
        "terminal_yield": Y[:, 100, 1].tolist(),
        "T_max": (Y[:, :, 0].max(axis=1) + T_S).tolist(),
        "T_100": (Y[:, 100, 0] + T_S).tolist(),
        "error_max": np.asarray(rec.error_max).tolist(),
        "error_norm": np.asarray(rec.error_norm).tolist(),
        "slack_max": np.asarray(rec.slack).max(axis=1).tolist(),
        "qp_status_max": np.asarray(rec.status).max(axis=1).tolist(),
    }


def run(**cfg):
    """PTP ILMPC of the reactor (4.78)-(4.80): yields, temperatures, the linearisation."""
    plant = SemiBatchReactor(u_offset=U_S, y_offset=(T_S, 0.0))
    model = thesis_model() if cfg["model"] == "thesis" else linearised_model(augmented=False)
    if cfg["model"] not in ("thesis", "linearised"):
        raise ValueError("model must be 'thesis' or 'linearised'")
    kw = dict(p0=cfg["p0"], m0=cfg["m0"], R=cfg["R"], P=cfg["P"], E=cfg["E"],
              observer=cfg["observer"], qp_max_iter=cfg["qp_max_iter"])
    key = jax.random.key(cfg["seed"])
    K = cfg["n_batches"]
    ctrl = design(model, **kw)
    rec = jl.simulate(plant, ctrl, K, key)
    res = {"constrained": _summ(rec)}
    if cfg["observer"] == "ilo":
        res["ilo_lifted_norm"] = ilo_lifted_norm(ctrl)
    res["constrained"]["T_max_overall"] = max(res["constrained"]["T_max"])
    res["terminal_yield"] = res["constrained"]["terminal_yield"]
    res["error_max"] = res["constrained"]["error_max"]
    res["upper_bound_yield"], _ = best_constant_feed_yield()
    res["yield_bound"] = yield_bound()
    cmp = compare_models(linearised_model(), thesis_model(augmented=True), n=10)
    res["linearisation"] = cmp
    res["_records"] = {"constrained": rec}
    Ku = cfg["n_batches_unconstrained"]
    if Ku:
        rec_u = jl.simulate(plant, design(model, y_constraint=False, **kw), Ku, key)
        res["unconstrained"] = _summ(rec_u)
        res["_records"]["unconstrained"] = rec_u
    return res


def figures(res, cfg) -> dict:
    """Figs 4.11-4.13: temperature, yield and inputs per iteration, convergence, and the
    run without the output bound."""
    K, Ku = cfg["n_batches"], cfg["n_batches_unconstrained"]
    t = np.arange(101)
    recs = res["_records"]
    Y, U = np.asarray(recs["constrained"].y), np.asarray(recs["constrained"].u)
    show = _figures.batches_within((1, min(3, K), K), K)
    T_pts = reactor_points()[0]
    figs = {}
    figs["fig4_12_temperature"], figs["fig4_12_feed"] = _figures.output_input_figures(
        t, Y[:, :, 0] + T_S, U[:, :, 0] + U_S[0], show, ylabel="T (K)", ulabel="Q_feed (L/min)",
        y_bounds=(None, 311.15), points=([p for p, _ in T_pts], [v + T_S for _, v in T_pts]),
        xlabel="time (min)", title="Fig. 4.12")
    figs["fig4_12_yield"], figs["fig4_12_jacket"] = _figures.output_input_figures(
        t, Y[:, :, 1], U[:, :, 1] + U_S[1], show, ylabel="V·C_C (mol)", ulabel="T_j (K)",
        points=([100], [42.0]), xlabel="time (min)", title="Fig. 4.12")
    figs["fig4_13_convergence"] = _figures.convergence(
        {"max |e| at points": np.array(res["error_max"])}, ylabel="max |e_k| at points",
        title="Fig. 4.13")
    if "unconstrained" in recs:
        k = min(Ku, K)
        figs["fig4_11_output_constraint"] = _figures.final_batches(
            t, {f"T ≤ 311.15 K, iteration {k}": Y[k - 1, :, 0] + T_S,
                f"no output bound, iteration {Ku}": np.asarray(recs["unconstrained"].y)[-1, :, 0]
                + T_S}, bound=311.15, ylabel="T (K)", xlabel="time (min)",
            title="Fig. 4.11: with and without the output constraint")
    return figs


EXPERIMENT = register(
    "ch4-example4",
    description="PTP ILMPC of the nonlinear semi-batch reactor (4.78)-(4.80); figures 4.11-4.13; "
                "thesis model (4.79) or our linearisation",
    params=dict(n_batches=50, n_batches_unconstrained=5, model="thesis", observer="ilo",
                p0=100, m0=40, R=0.01, P=0.02, E=1e5, qp_max_iter=4000, seed=0),
    quick=dict(n_batches=3, n_batches_unconstrained=0, qp_max_iter=300),
    constraints=dict(n_batches=positive_int, n_batches_unconstrained=nonneg_int,
                     model=one_of("thesis", "linearised"), observer=one_of("kalman", "ilo"),
                     p0=(positive_int, at_most(100)), m0=(positive_int, at_most("p0")),
                     R=nonneg, P=nonneg, E=positive, qp_max_iter=positive_int, seed=nonneg_int),
    help=dict(model="'thesis' (4.79) or 'linearised' (ours: jacfwd, ZOH, minreal, incremental)",
              n_batches_unconstrained="iterations without T ≤ 311.15 K (Fig. 4.11; 0 skips)"),
    thesis=(
        ThesisValue("terminal yield, iteration 1 (mol)", "38.366", "constrained.terminal_yield.0",
                    "ours ≈ 38.00 (model (4.79), ILO; the Kalman loop the same)"),
        ThesisValue("terminal yield, iteration 3 (mol)", "41.107", "constrained.terminal_yield.2",
                    "ours ≈ 38.15: Q_feed already at its 1.5 L/min bound"),
        ThesisValue("terminal yield, iteration 50 (mol)", "42.000", "constrained.terminal_yield.49",
                    "unreachable in (4.78) as printed: an open-loop L-BFGS-B optimisation of "
                    "the input within (4.80) gives at most 38.30 mol with T free (two starts) "
                    "and 38.01 mol with T on the points (max_open_loop_yield, "
                    "tests/test_experiments_ch4.py); no input at all exceeds the bound "
                    "n_A0·κ^{κ/(1−κ)} ≈ 39.52 mol (yield_bound)"),
        ThesisValue("bound on the yield for any input with T_j ≥ 293.15 K (mol)", "—",
                    "yield_bound.bound_mol",
                    "d n_C/d n_A = −1 + κ(T) n_C/n_A, κ = k₂/k₁ independent of feed, volume "
                    "and C_B; T ≥ 293.15 K, so κ ≥ κ(293.15 K) = 0.0884 and n_C ≤ "
                    "n_A0·κ^{κ/(1−κ)} with n_A0 = 50 mol (yield_bound); the thesis's "
                    "iteration-1 38.366 already exceeds the open-loop optimum 38.30"),
        ThesisValue("peak T under the soft bound 311.15 K", "311.9 K", "constrained.T_max_overall",
                    "ours ≈ 308.4 K: heating does not raise the yield of our reactor, so the "
                    "controller never approaches the bound"),
        ThesisValue("eigenvalues of the core of (4.79)", "0.846, 0.973, 1.000",
                    "linearisation.eig_linearised", "ours at the printed x_s: 0.936 = "
                    "e^{−(k1 C_A + k2 C_C)} (C_B, 298.15 K), 0.963 = e^{−UA/(ρCp V)} (V = 100 L), "
                    "1 (V). Not a sampling-time change (rate ratio 6.0 vs 1.8). The T ← T_j "
                    "column agrees (step response within 1 % over 10 min), the feed column "
                    "not (10-40 %). Eigenvalues alone fit T ≈ 305 K, V ≈ 136 L, but there the "
                    "T ← T_j column breaks (0.24 vs 0.32 K/K at 10 min): the thesis's "
                    "linearisation point is not identifiable from the text"),
    ),
    assumptions=(
        "Deviation variables: the controller's u is [Q_feed, T_j] − u_s, u_s = [0, 298.15], and "
        "its y is [T − 298.15, V·C_C]; so batch 0 (u ≡ 0) is Q = 0, T_j = 298.15 K and u(−1) = u_s "
        "for the δu bounds (4.80).",
        "Reference points: T = 308.15 K at every minute t = 30..80 and 303.15 K at t = 100; "
        "V·C_C = 42 mol at t = 100. Q̃ = I on all of them.",
        "Kalman covariances diag(0.1, 0.1, 0.1, 0.01, 0.01): state block (0.1 × 3) and input "
        "block (0.01 × 2) of the augmented model; measurement diag(0.001, 0.001). "
        "Observer: the ILO (4.31)-(4.33) with L = Cᵀ(CCᵀ)⁻¹ of (4.79) as printed "
        "(‖I − GᵉL‖₂ = 0.0088, ilo_lifted_norm); observer='kalman' gives the same yields "
        "to 0.01 mol (38.00 / 38.15 / 38.16 at iterations 1 / 3 / 50).",
        "The plant has no noise; the feed is closed on every interval that starts before 31 min.",
        "(4.79) as printed is used as the incremental model (its core Ā, B̄, C̄ augmented by "
        "jl.ILMPC reproduces it exactly).",
    ),
    run=run,
    figures=figures,
)
