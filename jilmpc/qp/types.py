"""Settings, solution and prepared-problem pytrees of :mod:`jilmpc.qp`."""

from __future__ import annotations

import equinox as eqx
from jaxtyping import Array, Float, Int

from ..status import (  # noqa: F401  (re-exported by jilmpc.qp)
    DUAL_INFEASIBLE,
    MAX_ITER,
    NON_CONVEX,
    NONFINITE,
    PRIMAL_INFEASIBLE,
    SOLVED,
    STATUS_NAMES,
)

# The checkpoint name (jax.ad_checkpoint.checkpoint_name) that every solve gives its
# solution (x, y, solver status). A jax.checkpoint whose policy saves it
# (jax.checkpoint_policies.save_only_these_names(SOLUTION_NAME), as simulate(remat=True)
# does) recomputes the rest in reverse mode but never the solve: the solve is in the
# program once, and the backward pass needs only the implicit VJP at the saved (x, y).
SOLUTION_NAME = "jilmpc.qp.solution"


class QPSettings(eqx.Module):
    """Solver settings (all static: they fix the traced program, never differentiated).

    Attributes:
        max_iter: most ADMM (or FISTA) iterations per solve, over all polish rounds.
        check_every: iterations between convergence / infeasibility checks (and ρ updates);
            each check costs about as much as a few iterations, so checks are sparse.
        eps_abs, eps_rel: tolerance of ``SOLVED`` on the unscaled KKT residuals
            (primal, dual, complementarity), OSQP's relative form.
        admm_eps: ADMM tolerance at which the first polish is tried; each later
            round divides it by 100 (never below eps_abs/eps_rel).
        polish_rounds: ADMM → polish rounds before giving up on polish.
        polish_after: the first round stops ADMM after this many iterations (or at
            admm_eps) and polishes; if that fails, the interior-point fallback runs.
            0 polishes the warm start (x0, y0) before any ADMM (for warm-started
            sequences whose active set rarely changes).
        rho: base ADMM step size in the Ruiz-scaled problem.
        n_rho, rho_ratio: the fixed ladder ρ·rho_ratio^k, k = −(n_rho//2)..n_rho//2,
            each inverted once in :func:`prepare`; ADMM switches rung by OSQP's rule.
        sigma, alpha: ADMM proximal term and over-relaxation.
        scaling: Ruiz equilibration passes (0 disables).
        polish: exact KKT solve on the active set detected after ADMM.
        ipm_iter: most interior-point iterations of the fallback that runs when the
            first polish fails (0 disables); refine_iter: iterative refinement steps
            per KKT solve; polish_delta / polish_sigma: its regularisation.
        eps_pinf, eps_dinf: infeasibility-certificate tolerances (OSQP's tests).
        unroll: differentiate by unrolled fixed-iteration autodiff (no early exit,
            no custom VJP) instead of the implicit-function VJP; for checking only.
    """

    max_iter: int = eqx.field(static=True, default=10000)
    check_every: int = eqx.field(static=True, default=25)
    eps_abs: float = eqx.field(static=True, default=1e-9)
    eps_rel: float = eqx.field(static=True, default=1e-9)
    admm_eps: float = eqx.field(static=True, default=1e-4)
    polish_rounds: int = eqx.field(static=True, default=3)
    polish_after: int = eqx.field(static=True, default=300)
    rho: float = eqx.field(static=True, default=0.1)
    n_rho: int = eqx.field(static=True, default=5)
    rho_ratio: float = eqx.field(static=True, default=10.0)
    sigma: float = eqx.field(static=True, default=1e-6)
    alpha: float = eqx.field(static=True, default=1.6)
    scaling: int = eqx.field(static=True, default=10)
    polish: bool = eqx.field(static=True, default=True)
    ipm_iter: int = eqx.field(static=True, default=40)
    refine_iter: int = eqx.field(static=True, default=8)
    polish_delta: float = eqx.field(static=True, default=1e-7)
    polish_sigma: float = eqx.field(static=True, default=1e-9)
    eps_pinf: float = eqx.field(static=True, default=1e-6)
    eps_dinf: float = eqx.field(static=True, default=1e-6)
    unroll: bool = eqx.field(static=True, default=False)


class QPSolution(eqx.Module):
    """Result of a QP solve.

    Attributes:
        x: (n,) primal solution.
        y: (m,) multipliers of ``lo ≤ A x ≤ hi``; y > 0 at an upper bound, y < 0 at a
            lower bound, so that H x + f + Aᵀ y = 0. Soft rows carry y = w·(A x − Π(A x)).
            For a box-only problem, m = n.
        status: int32 code of :mod:`jilmpc.status`: SOLVED, MAX_ITER, PRIMAL_INFEASIBLE,
            DUAL_INFEASIBLE, NON_CONVEX (H not PSD, or a soft weight < 0) or NONFINITE
            (NaN/inf in H, A or f, or NaN in lo, hi, soft; then x = 0 and y = 0).
            PRIMAL_INFEASIBLE is also given for an empty row (lo > hi, lo = +inf,
            hi = −inf) found in the data.
        iterations: int32 ADMM / FISTA iterations used.
        primal_residual: ‖hard-row bound violation‖∞ (unscaled).
        dual_residual: ‖H x + f + Aᵀ y‖∞ (unscaled).
    """

    x: Float[Array, " n"]
    y: Float[Array, " m"]
    status: Int[Array, ""]
    iterations: Int[Array, ""]
    primal_residual: Float[Array, ""]
    dual_residual: Float[Array, ""]


class Prepared(eqx.Module):
    """Everything of a QP that depends only on (H, A, soft): data, scaling, factors.

    ``H`` and ``A`` are kept raw so gradients flow through :func:`prepare` into
    :func:`solve_prepared`; the scaled matrices and factorisations are treated as
    constants by the implicit VJP (they get zero cotangent).
    """

    H: Float[Array, "n n"]
    A: Float[Array, "m n"]
    soft: Float[Array, " m"]          # weights, inf = hard row
    D: Float[Array, " n"]             # variable scaling (x = D x̄)
    E: Float[Array, " m"]             # row scaling (Ā = E A D)
    c: Float[Array, ""]               # cost scaling
    P: Float[Array, "n n"]            # scaled Hessian c·D H D
    As: Float[Array, "m n"]           # scaled constraint matrix
    ws: Float[Array, " m"]            # scaled soft weights c·w/E²
    Kinv: Float[Array, "k n n"]       # (P̄ + σI + ρ_k ĀᵀĀ)⁻¹ per ρ rung (ADMM) / unused (box)
    rhos: Float[Array, " k"]
    lip: Float[Array, ""]             # Lipschitz constant (box path)
    status: Int[Array, ""]            # SOLVED (0): H, A finite and H PSD; else NON_CONVEX/NONFINITE
    box: bool = eqx.field(static=True)
    settings: QPSettings = eqx.field(static=True)
