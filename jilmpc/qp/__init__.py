"""Dense convex QP solvers in JAX: exact, batched, differentiable, with status codes.

minimise ½xᵀHx + fᵀx  s.t.  lo ≤ A x ≤ hi (equality, one-sided, inactive and soft rows).
General A: OSQP-style ADMM (Ruiz scaling, over-relaxation, infeasibility certificates,
a fixed ladder of cached inverses) plus active-set polish; box-only: FISTA plus
the same polish. Gradients by the implicit function theorem (custom VJP).

Faults are never SOLVED: concrete bad data raise a ValueError in :func:`solve` (naming
the argument: non-PSD H, NaN/inf, lo > hi, empty rows); traced data give a status
(NON_CONVEX and NONFINITE from :func:`prepare`, NONFINITE/PRIMAL_INFEASIBLE from the
right-hand side in :func:`solve_prepared`), an unbounded problem DUAL_INFEASIBLE.
"""

from .api import prepare, solve, solve_prepared
from .kkt import residuals
from .types import (
    DUAL_INFEASIBLE,
    MAX_ITER,
    NON_CONVEX,
    NONFINITE,
    PRIMAL_INFEASIBLE,
    SOLUTION_NAME,
    SOLVED,
    STATUS_NAMES,
    Prepared,
    QPSettings,
    QPSolution,
)

__all__ = [
    "solve", "prepare", "solve_prepared", "residuals", "QPSettings", "QPSolution", "Prepared",
    "SOLVED", "MAX_ITER", "PRIMAL_INFEASIBLE", "DUAL_INFEASIBLE", "NON_CONVEX", "NONFINITE",
    "STATUS_NAMES", "SOLUTION_NAME",
]
