"""Status codes shared by the QP solvers and the closed loop (one table for the library).

Every QP solve and every closed-loop step reports one ``int32`` code. A step's code in
:class:`jilmpc.Record` is the most severe of what happened at that step, in this order
(highest wins): ``NONFINITE`` > ``PLANT_FAILED`` > the QP's own status.

=====  ===================  ==============================================================
code   name                 meaning
=====  ===================  ==============================================================
0      SOLVED               KKT conditions met to the solver's tolerance
1      MAX_ITER             iteration budget spent; best iterate returned
2      PRIMAL_INFEASIBLE    certificate: no x meets the hard rows
3      DUAL_INFEASIBLE      certificate: the objective is unbounded below
4      NON_CONVEX           negative curvature found in H (the problem is not convex)
5      NONFINITE            a non-finite state, output or input, this step and every later
6      PLANT_FAILED         the plant could not advance (e.g. the ODE solver's step budget)
=====  ===================  ==============================================================
"""

from __future__ import annotations

SOLVED = 0
MAX_ITER = 1
PRIMAL_INFEASIBLE = 2
DUAL_INFEASIBLE = 3
NON_CONVEX = 4
NONFINITE = 5
PLANT_FAILED = 6

STATUS_NAMES = {
    SOLVED: "solved",
    MAX_ITER: "max_iter",
    PRIMAL_INFEASIBLE: "primal_infeasible",
    DUAL_INFEASIBLE: "dual_infeasible",
    NON_CONVEX: "non_convex",
    NONFINITE: "nonfinite",
    PLANT_FAILED: "plant_failed",
}

__all__ = ["SOLVED", "MAX_ITER", "PRIMAL_INFEASIBLE", "DUAL_INFEASIBLE", "NON_CONVEX",
           "NONFINITE", "PLANT_FAILED", "STATUS_NAMES"]
