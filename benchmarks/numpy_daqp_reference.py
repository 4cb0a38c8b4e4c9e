"""The loop a careful user would write: NumPy + daqp, one QP per time step.

The same online ILMPC loop as benchmarks/numpy_osqp_reference.py (:class:`ReferenceLoop`:
linear term, bounds, Kalman update on batch differences, plant update in NumPy) with
daqp, a dual active-set QP solver in C, in place of OSQP. The soft output rows are
explicit slacks as there; the variables are ordered v = [s; z] so that s ≥ 0 are daqp's
simple bounds (its first bounds act on the first variables):

    min ½ zᵀH_t z + fᵀz + ½ sᵀ diag(E) s
    s.t. lo_h ≤ A_h z ≤ hi_h,   A_s z + s ≥ lo_s,   A_s z − s ≤ hi_s,   s ≥ 0.

One ``daqp.Model`` per t is set up once (H_t and A_t never change); every solve only
updates f and the bounds, and daqp starts from the active set of its previous solve at
that t (the previous batch's, or the previous realisation's), its warm start. The loop
counts daqp's own solve time (``info["solve_time"]``, C only) and the wall time of the
Python call around it (``qp_wall``), so a run can be split into solver and the rest; with
``cold=True`` it also solves every QP a second time from scratch (``daqp.solve``, no warm
start) and counts that solve's time, its set-up (the factorisation of H_t) included, as
``cold_time`` apart.
"""

from __future__ import annotations

import time

import daqp
import numpy as np
from numpy_osqp_reference import ReferenceLoop


class DaqpReference(ReferenceLoop):
    """:class:`ReferenceLoop` with daqp (primal tolerance ``primal_tol``), one warm model per t.

    Attributes after ``run``: ``solve_time`` (s, daqp's C solve time summed),
    ``qp_wall`` (s, wall time of the ``solve_qp`` calls: update + solve + Python),
    ``n_qp`` (QPs solved), ``iterations`` (daqp iterations summed), ``cold_time`` (s, the
    cold solves' set-up + solve time summed, with ``cold``). ``reset_timers()`` zeroes them.
    """

    def __init__(self, ctrl, *, primal_tol: float = 1e-10, cold: bool = False):
        self.primal_tol, self.cold = primal_tol, cold
        self.reset_timers()
        super().__init__(ctrl)

    def reset_timers(self):
        self.solve_time = self.qp_wall = self.cold_time = 0.0
        self.n_qp = self.iterations = 0

    def setup_solvers(self):
        nz, ns = self.c.n_z, self.ns
        self.models, self.matrices = [], []
        for t in range(self.c.N):
            Ah, As, E = self.rows(t)
            Hb = np.zeros((ns + nz, ns + nz))
            Hb[:ns, :ns] = np.diag(E)
            Hb[ns:, ns:] = self.H[t]
            I = np.eye(ns)
            Ab = np.block([[np.zeros((Ah.shape[0], ns)), Ah], [I, As], [-I, As]])
            m = ns + Ab.shape[0]
            model = daqp.Model()
            flag, _ = model.setup(Hb, np.zeros(ns + nz), Ab, np.full(m, np.inf),
                                  np.full(m, -np.inf))
            if flag < 0:
                raise RuntimeError(f"daqp setup failed at t={t}: exit flag {flag}")
            model.settings = {"primal_tol": self.primal_tol}
            self.models.append(model)
            self.matrices.append((Hb, Ab))

    def solve_qp(self, t, f, lo, hi):
        w0 = time.perf_counter()
        h, ns = self.hard, self.ns
        up = np.concatenate([np.full(ns, np.inf), hi[h], np.full(ns, np.inf), hi[~h]])
        low = np.concatenate([np.zeros(ns), lo[h], lo[~h], np.full(ns, -np.inf)])
        model = self.models[t]
        model.update(f=np.concatenate([np.zeros(ns), f]), bupper=up, blower=low)
        x, _, flag, info = model.solve()
        if flag < 1:
            raise RuntimeError(f"daqp failed at t={t}: exit flag {flag}")
        self.solve_time += info["solve_time"]
        self.iterations += info["iterations"]
        self.n_qp += 1
        self.qp_wall += time.perf_counter() - w0
        if self.cold:
            Hb, Ab = self.matrices[t]
            _, _, flag, info = daqp.solve(Hb, np.concatenate([np.zeros(ns), f]), Ab, up, low,
                                          primal_tol=self.primal_tol)
            if flag < 1:
                raise RuntimeError(f"daqp (cold) failed at t={t}: exit flag {flag}")
            self.cold_time += info["setup_time"] + info["solve_time"]  # factorisation included
        return x[ns:]
