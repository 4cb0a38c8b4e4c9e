"""Chapter 5, Example 1: stochastic ILC for random batch-varying references.

Plant (5.58) (ZOH of G(s) = 1.5/(16s² + 10s + 1), dt = 1) with Γ = [1, 1]ᵀ,
w ~ N(0, 0.01), v ~ N(0, 1.5), t = 0…500; references (5.59) redrawn every batch
(d_i ∈ U{20…90}); a unit step in batch 1. Three laws: deterministic (5.21)+(5.26),
approach 1 (batch-domain Kalman filter (5.40)-(5.42), Q = 0.01, R = 1.5) and
approach 2 (iterative OKID + ERA + OKID Kalman gain, filtered-output law (5.57)),
each over ``n_real`` noise realisations with ``vmap``; Fig. 5.8 repeats approach 2
with the Q-ILC gain (5.28), Q = I and growing R. The noise floor (5.60) is the
lower bound of ‖e_k‖.
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jilmpc as jl
from jilmpc import analysis
from jilmpc.estimation.batch_kalman import bkf_gains
from jilmpc.identification.ili import ili_init, ili_markov, ili_update
from jilmpc.lifted import block_toeplitz

from . import _figures
from .registry import (
    ThesisValue,
    at_most,
    boolean,
    list_of,
    nonneg,
    nonneg_int,
    one_of,
    positive_int,
    register,
)

A1 = np.array([[0.5145, -0.0460], [0.7359, 0.9745]])
B1 = np.array([[0.7359], [0.4082]])
C1 = np.array([[0.0, 0.0938]])
GAMMA1 = np.array([[1.0], [1.0]])

APPROACHES = ("deterministic", "batch", "time")
# ridge prior S_0 = σ_v²/σ_g² I for identification from measured outputs: σ_v² = 1.5 and
# σ_g ≈ 0.022, the order of the Markov parameters (rms of C A^i B, i < 100: 0.033); in a
# trial (N = 200, 8 realisations) prior 100 diverged, 3000 converged after a transient
MEASURED_RLS_PRIOR = 3000.0
LABELS = {"deterministic": "deterministic ILC (5.26)", "batch": "approach 1: batch-domain KF",
          "time": "approach 2: time-domain KF (OKID)"}


def reference_ch5(key: jax.Array, N: int, *, low: int = 20, high: int = 90, amplitude: float = 10.0):
    """Random BVRT of (5.59): r(t) = 10[sin(t/d₁) + sin²(t/d₂) + sin³(t/d₃)], d_i ∈ U{low..high}.

    Returns r(1..N) as (N,).

    >>> refs = jax.vmap(lambda k: reference_ch5(k, 200))(jax.random.split(jax.random.key(0), 13))
    """
    d = jax.random.randint(key, (3,), low, high + 1).astype(jnp.float64)
    t = jnp.arange(1, N + 1, dtype=jnp.float64)
    return amplitude * (jnp.sin(t / d[0]) + jnp.sin(t / d[1]) ** 2 + jnp.sin(t / d[2]) ** 3)


def controllers(refs, u1, *, p, p_obs, era_order, Q_bkf, R_bkf, ident, ili_method, okid_method,
                bkf_shared=None, ident_gain="pinv", rls_prior=0.0, R=None, approaches=APPROACHES):
    """The three approaches as ``jl.StochasticILC`` controllers for the references ``refs``."""
    gain = jl.RLS(rls_prior) if ident_gain == "rls" else ident_gain
    opts = {"deterministic": {"ident": jl.ILI(p, method=ili_method, gain=gain)},
            "batch": {"ident": jl.ILI(p, method=ili_method, gain=gain),
                      "kalman": jl.BatchKalman(Q_bkf, R_bkf, gains=bkf_shared)},
            "time": {"ident": jl.OKID(p_obs, order=era_order, method=okid_method, gain=gain)}}
    return {ap: jl.StochasticILC(ap, refs, u1, source=ident, R=R, **opts[ap]) for ap in approaches}


def batch_outputs(rec: jl.Record) -> dict:
    """Per-batch outputs of one realisation from its Record: ``error_norm`` ‖r_k − ỹ_k‖ on the
    measured outputs t = 1..N (what (5.60) bounds), ``true_error_norm`` without measurement
    noise, ``y`` (K, N q) measured y(1..N), ``u`` (K, N m)."""
    K = rec.u.shape[0]
    return {"error_norm": jnp.linalg.norm((rec.reference - rec.y_meas[:, 1:]).reshape(K, -1), axis=1),
            "true_error_norm": rec.error_norm, "y": rec.y_meas[:, 1:].reshape(K, -1),
            "u": rec.u.reshape(K, -1)}


def run_monte_carlo(plant, ctrls, n_batches, key, n_real):
    """``jl.simulate`` each controller over ``n_real`` noise keys (vmap); returns
    {approach: outputs (n_real, K, ...)} (see :func:`batch_outputs`) and the wall times."""
    keys = jax.random.split(key, n_real)
    out, timing = {}, {}
    for ap, ctrl in ctrls.items():
        f = eqx.filter_jit(jax.vmap(lambda c, k: batch_outputs(jl.simulate(plant, c, n_batches, k)),
                                    in_axes=(None, 0)))
        t0 = time.perf_counter()
        res = f(ctrl, keys)
        jax.block_until_ready(res)
        timing[ap] = time.perf_counter() - t0
        out[ap] = {k: np.asarray(v) for k, v in res.items()}
    return out, timing


def shared_gains(plant, u1, p, Q, R, K, method):
    """Batch-KF gains (5.40)-(5.41) from the model G_1 that (5.21) identifies from the
    noise-free response to the first input (the same in every realisation)."""
    N, m, q = plant.N, plant.n_u, plant.n_y
    u = jnp.asarray(u1).reshape(N, m)
    _, _, d = jl.open_loop(plant, u, jax.random.key(0), 1)       # d[:, :q]: noise-free y
    st = ili_update(ili_init(q, m, p), u, d[1:, :q], method=method)
    G1 = block_toeplitz(ili_markov(st, m), N)
    return jax.jit(bkf_gains, static_argnums=3)(G1, Q, R, K)


def first_batch_within(mean_norms: np.ndarray, level: float) -> int | None:
    """First 1-based batch from which the mean error norm stays ≤ level (None if never)."""
    ok = mean_norms <= level
    for k in range(len(ok)):
        if ok[k:].all():
            return k + 1
    return None


def summarise(out, floor, *, tail: int, skip: int = 0) -> dict:
    """Means/spreads of the error norms over realisations and the Monte-Carlo claims."""
    res = {}
    for ap, o in out.items():
        en = o["error_norm"][:, skip:]                      # (n_real, K)
        final = en[:, -tail:].mean(axis=1)                   # per realisation, last `tail` batches
        res[ap] = {
            "mean_error_norm": en.mean(axis=0).tolist(),
            "std_error_norm": en.std(axis=0).tolist(),
            "q10_error_norm": np.quantile(en, 0.1, axis=0).tolist(),
            "q90_error_norm": np.quantile(en, 0.9, axis=0).tolist(),
            "final_mean": float(final.mean()),
            "final_std": float(final.std()),
            "final_over_floor": float(final.mean() / floor),
            "batches_to_floor_10pct": first_batch_within(en.mean(axis=0), 1.1 * floor),
            "mean_true_error_norm": o["true_error_norm"][:, skip:].mean(axis=0).tolist(),
        }
    b, t, d = res.get("batch"), res.get("time"), res.get("deterministic")
    claims = {}
    if b and t:
        claims["kalman_within_10pct"] = bool(b["final_over_floor"] <= 1.1 and t["final_over_floor"] <= 1.1)
        kb, kt = b["batches_to_floor_10pct"], t["batches_to_floor_10pct"]
        claims["time_faster_than_batch"] = bool(kt is not None and (kb is None or kt < kb))
    if b and t and d:
        claims["deterministic_above_both"] = bool(d["final_mean"] > max(b["final_mean"], t["final_mean"]))
    res["claims"] = claims
    return res


def tracking_figures(t, y0, R, numbers, example: str) -> dict:
    """Realisation 0's measured outputs of batches 2-6 over their references, one figure per
    approach: y0 {approach: (K, N)}, R (K, N), numbers ((approach, "5_4"), ...)."""
    return {f"fig{num}_{ap}": _figures.tracking_stack(
        t, y0[ap], R, [2, 3, 4, 5, 6],
        title=f"Fig. {num.replace('_', '.')}: {LABELS[ap]} ({example}, realisation 0)")
        for ap, num in numbers}


def norms_figure(summary, floor, title):
    """Mean ‖e_k‖ per approach with its 10-90 % band over realisations and the noise floor."""
    return _figures.mean_bands(
        {LABELS[ap]: (summary[ap]["mean_error_norm"], summary[ap]["q10_error_norm"],
                      summary[ap]["q90_error_norm"]) for ap in APPROACHES if ap in summary},
        hline=(floor, f"noise floor (5.60) = {floor:.2f}"), title=title)


def monte_carlo_thesis_values(fig: str) -> tuple:
    """The report rows of the three Monte-Carlo claims of Ch. 5, read from ``fig``'s curves."""
    return (
        ThesisValue("approach 1 final ‖e‖ / floor", f"≈ 1 ({fig})", "batch.final_over_floor"),
        ThesisValue("approach 2 final ‖e‖ / floor", f"≈ 1 ({fig})", "time.final_over_floor"),
        ThesisValue("deterministic final ‖e‖ / floor", f"> 1 ({fig})", "deterministic.final_over_floor"),
        ThesisValue("approach 1 final ‖e‖, std over realisations", "—", "batch.final_std",
                    "mean over the last `tail` batches, per realisation; its mean is final_mean"),
        ThesisValue("approach 2 final ‖e‖, std over realisations", "—", "time.final_std"),
        ThesisValue("deterministic final ‖e‖, std over realisations", "—", "deterministic.final_std"),
        ThesisValue("approach 1: first batch within 10 % of the floor", "later than approach 2",
                    "batch.batches_to_floor_10pct", "mean over realisations stays ≤ 1.1 × floor from then"),
        ThesisValue("approach 2: first batch within 10 % of the floor", f"earlier ({fig})",
                    "time.batches_to_floor_10pct"),
        ThesisValue("both Kalman approaches within 10 % of the floor", "True", "claims.kalman_within_10pct"),
        ThesisValue("approach 2 faster than approach 1", "True", "claims.time_faster_than_batch"),
        ThesisValue("deterministic above both", "True", "claims.deterministic_above_both"),
    )


def run(*, N, n_batches, n_real, seed, p_ili, p_obs, era_order, ident, qilc_R, qilc_real,
        qilc_batches, tail, measured_check) -> dict:
    """The three laws over n_real noise realisations, the noise floor (5.60), Fig. 5.8's Q-ILC."""
    plant = jl.stochastic_plant(A1, B1, C1, GAMMA1, 0.01, 1.5, N)
    key = jax.random.key(seed)
    kr, kn, kq, km = jax.random.split(key, 4)
    refs = jax.vmap(lambda k: reference_ch5(k, N))(jax.random.split(kr, n_batches + 1))
    u1 = jnp.ones(N)
    floor = float(analysis.noise_floor(A1, C1, GAMMA1, 0.01, 1.5, N))
    kw = dict(p=p_ili, p_obs=p_obs, era_order=era_order, Q_bkf=0.01, R_bkf=1.5, ident=ident,
              ili_method="chol", okid_method="chol")
    Ks = shared_gains(plant, u1, p_ili, 0.01, 1.5, n_batches, "chol")
    out, timing = run_monte_carlo(plant, controllers(refs, u1, bkf_shared=Ks, **kw), n_batches, kn, n_real)
    res = summarise(out, floor, tail=tail)
    res["noise_floor"] = floor
    res["noise_floor_t0_to_N"] = float(np.sqrt(floor**2 + 1.5))
    res["sqrt2_floor"] = float(np.sqrt(2) * floor)
    res["timing_s"] = timing
    res["n_real"] = n_real

    # Fig. 5.8: approach 2 with Q-ILC gains (5.28), Q = I, growing R (one compile, vmap over R)
    qref = refs[: qilc_batches + 1]
    qkeys = jax.random.split(kq, qilc_real)
    Rs = jnp.asarray(qilc_R, dtype=jnp.float64)

    def q_run(R, key):
        ctrl = controllers(qref, u1, R=R, approaches=("time",), **kw)["time"]
        return batch_outputs(jl.simulate(plant, ctrl, qilc_batches, key))["error_norm"]

    qn = np.asarray(jax.jit(jax.vmap(jax.vmap(q_run, (None, 0)), (0, None)))(Rs, qkeys)).mean(axis=1)
    qres = {str(r): qn[i] for i, r in enumerate(qilc_R)}
    res["qilc"] = {R: v.tolist() for R, v in qres.items()}
    finals = [float(np.mean(v[-3:])) for v in qres.values()]
    res["qilc_final"] = dict(zip(qres, finals, strict=True))
    res["claims"]["qilc_worse_with_R"] = bool(all(a < b for a, b in zip(finals[:-1], finals[1:], strict=True)))

    if measured_check:
        # identification from measured outputs: (5.21)/(5.48) as printed (U_k^†, each batch
        # alone) and accumulated over batches (rls_update with a ridge prior), 8 realisations
        res["ident_measured_check"] = {}
        for gain, prior in (("pinv", 0.0), ("rls", MEASURED_RLS_PRIOR)):
            ctrls = controllers(refs, u1, bkf_shared=Ks,
                                **{**kw, "ident": "measured", "ident_gain": gain, "rls_prior": prior})
            chk, _ = run_monte_carlo(plant, ctrls, n_batches, km, 8)
            entry = {"rls_prior": prior}
            for ap, o in chk.items():
                en = o["error_norm"]
                med = np.nan_to_num(np.median(en, axis=0), nan=np.inf) / floor
                fin = en[:, -tail:].mean(axis=1)
                entry[ap] = {
                    "log10_median_over_floor_per_batch": np.log10(med).tolist(),
                    "final_over_floor_median": float(np.nan_to_num(np.median(fin), nan=np.inf) / floor),
                    "diverged_fraction": float(np.mean(~np.isfinite(fin) | (fin > 10 * floor))),
                }
            res["ident_measured_check"][gain] = entry

    # per-batch error norms of realisation 0 (for the report)
    res["error_norms_realisation0"] = {ap: out[ap]["error_norm"][0].tolist() for ap in out}
    res["_y0"] = {ap: out[ap]["y"][0] for ap in out}
    res["_references"] = np.asarray(refs)
    return res


def figures(res, cfg) -> dict:
    """Figs 5.4-5.8: tracking per approach, mean error norms, approach 2 with Q-ILC gains."""
    floor = res["noise_floor"]
    figs = tracking_figures(np.arange(1, cfg["N"] + 1), res["_y0"], res["_references"],
                            (("deterministic", "5_4"), ("batch", "5_5"), ("time", "5_6")),
                            "Example 1")
    figs["fig5_7_error_norms"] = norms_figure(
        res, floor, f"Fig. 5.7: mean ‖e_k‖ over {cfg['n_real']} realisations (10-90 % bands)")
    figs["fig5_8_qilc"] = _figures.convergence(
        {f"R = {r}": np.asarray(v) for r, v in res["qilc"].items()},
        hline=(floor, "noise floor"), title="Fig. 5.8: approach 2 with Q-ILC (5.28), Q = I")
    return figs


EXPERIMENT = register(
    "ch5-example1",
    description="Ch. 5 Example 1: deterministic, batch-domain and time-domain Kalman ILC for random "
                "batch-varying references (5.58)-(5.59), Monte-Carlo over noise, Figs. 5.4-5.8",
    params={"N": 500, "n_batches": 30, "n_real": 32, "seed": 0, "p_ili": 100, "p_obs": 20,
            "era_order": 2, "ident": "deterministic", "qilc_R": [0.0, 0.1, 1.0, 10.0],
            "qilc_real": 4, "qilc_batches": 12, "tail": 5, "measured_check": True},
    quick={"N": 200, "n_batches": 12, "n_real": 32, "qilc_real": 4, "qilc_batches": 8, "tail": 4,
           "measured_check": False},
    constraints={"N": positive_int, "n_batches": positive_int, "n_real": positive_int,
                 "seed": nonneg_int, "p_ili": (positive_int, at_most("N")),
                 "p_obs": (positive_int, at_most("N")), "era_order": (positive_int, at_most("p_obs")),
                 "ident": one_of("deterministic", "true", "measured"), "qilc_R": list_of(nonneg),
                 "qilc_real": positive_int, "qilc_batches": positive_int,
                 "tail": (positive_int, at_most("n_batches")), "measured_check": boolean},
    help={"N": "samples per batch (thesis 500)", "n_batches": "batches K",
          "n_real": "noise realisations (vmap)", "p_ili": "Markov parameters identified by (5.21)",
          "p_obs": "observer Markov parameters of OKID (5.46)", "era_order": "ERA model order",
          "ident": "output fed to identification: deterministic | true | measured",
          "qilc_R": "Q-ILC input weights R (Fig. 5.8; 0 = the law (5.26))",
          "qilc_real": "realisations for Fig. 5.8", "qilc_batches": "batches for Fig. 5.8",
          "tail": "final error = mean over the last `tail` batches",
          "measured_check": "also run (5.21)+(5.26) with identification on measured outputs"},
    thesis=(
        ThesisValue("noise floor ‖y‖ of (5.60)", "27.49", "noise_floor",
                    "(5.60) as printed; the thesis and the full run use N = 500, --quick a shorter N"),
        *monte_carlo_thesis_values("Fig. 5.7"),
    ),
    assumptions=(
        "Identification data: the thesis's Fig. 5.4 (good tracking from batch 2 after a unit-step "
        "batch 1) is impossible with the stated noise if (5.21) sees measured outputs: one unit-step "
        "batch determines each Markov parameter with std ≈ √3 ≈ 1.7 (CB = 0.038). We feed the "
        "identification ((5.21) and OKID for (A, B, C)) the noise-free response G_p u_k (the y_k = "
        "G_{k-1}u_k of (5.34)); 'ident' switches to 'true'/'measured'. ident_measured_check runs "
        "all three laws on measured outputs, with U_k^† as printed (each batch identifies "
        "from itself alone: diverges) and with the identification accumulated over batches "
        "(jl.RLS(3000): identification.ili.rls_update, ridge prior 3000): converges after a large transient in batches 2-4. "
        "Approach 2's Kalman gain comes from OKID on the measured outputs.",
        "(5.21) identifies p_ili = 100 Markov parameters (U_k's first 100 block rows; CA^100B/CB ≈ 4e-6).",
        "Batch KF: P⁻ → ∞ before batch 1, so Ê_1 = Ẽ_1 and P_1 = R; Q = 0.01 I, R = 1.5 I as printed. "
        "Its covariance recursion uses G_1 (identified from the noise-free step response, the same "
        "in every realisation; later G_k differ by < 1e-5), computed once and shared (bkf_gains).",
        "U_k^† of (5.21) via the Cholesky factor of U_kU_kᵀ (U_k has full row rank; equal to the "
        "SVD pseudo-inverse, faster); OKID on measured data likewise, on noise-free data via the "
        "Gram eigendecomposition with truncation (Ū_k is rank deficient there).",
        "ERA order 2 from 20 recovered Markov parameters; OKID with p = 20 observer parameters; if the "
        "identified filter A − KCA is unstable its gain is set to 0 (model output).",
        "The error norm is ‖r_k − ỹ_k‖ on measured outputs t = 1..N (what (5.60) bounds); references "
        "are one fixed random sequence (seed), noise varies over realisations.",
        "(5.60) as printed gives 27.41 for N = 500 (27.44 with t = 0..500); the thesis prints 27.49. "
        "No reading of (5.60) found gives 27.49: a stationary x(0) gives 27.414, the exact ZOH "
        "matrices (C = 0.09375) 27.414, w as continuous noise (Van Loan) 27.414; the references "
        "(d_i) do not enter. State noise adds only 0.003 to the per-sample variance 1.5; 27.49 "
        "would need Q ≈ 0.0375 instead of 0.01. The norm of one sampled noise vector has std "
        "≈ 0.87 around 27.41, so a value computed from a simulated realisation would fit.",
    ),
    run=run,
    figures=figures,
)
