"""The straightforward reference a user would write: NumPy + OSQP, one QP per time step.

Same controller as ``jl.ILMPC`` with the Kalman observer (2.34): the offline design
(per-step Hessians, linear-term maps, constraint matrices, unconstrained gains) is
taken from the controller once and converted to NumPy; the online loop — linear
term, bounds, one QP solve per time step (soft output rows as explicit slack
variables s ≥ 0, the form of (2.41)), Kalman update on batch differences, plant
update — is plain Python/NumPy. The plant's per-batch draws (disturbances and noise)
come from ``plant.reset(key, k)`` so trajectories can be compared with ``jl.simulate``
for the same key. Only ``jl.LinearPlant`` is supported (``x+ = A x + B(u + w^u) +
x_add``, ``y = C x + y_dist + v``).

:class:`ReferenceLoop` is that loop with the QP solver left open (``setup_solvers``,
``solve_qp``); :class:`ReferenceILMPC` solves with OSQP, benchmarks/numpy_daqp_reference.py
with daqp.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import osqp
import scipy.sparse as sp

import jilmpc as jl


def _design_numpy(ctrl):
    H, mats, gains, Acon, soft = ctrl.design()
    to = lambda t: jax.tree.map(np.asarray, t)
    return to(H), to(mats), to(gains), np.asarray(Acon), np.asarray(soft)


def _window(a, t, length):
    pad = np.concatenate([a, np.zeros((length, a.shape[1]))], axis=0)
    return pad[t:t + length].reshape(-1)


class ReferenceLoop:
    """NumPy implementation of the online ILMPC step; the QP solver is the subclass's.

    A subclass builds its solvers in ``setup_solvers()`` (called once, when the
    controller is constrained; ``self.hard`` marks the hard rows, ``self.ns`` counts
    the soft ones, each with one slack) and solves step t's QP in
    ``solve_qp(t, f, lo, hi) -> z`` (f: linear term (n_z,), lo/hi: row bounds (n_rows,),
    ±inf where a row is off).
    """

    def __init__(self, ctrl):
        if not isinstance(ctrl.observer, jl.KalmanObserver):
            raise ValueError("the reference implements the Kalman observer only")
        self.c = c = ctrl
        self.H, self.mats, self.gains, self.Acon, self.soft = _design_numpy(ctrl)
        self.A, self.B, self.C, self.Bd, self.K = (np.asarray(a) for a in (c.A, c.B, c.C, c.Bd, c.K))
        self.r = np.asarray(c.reference)
        self.lims = {n: (np.asarray(getattr(c, n + "_lo")), np.asarray(getattr(c, n + "_hi")))
                     for n in ("u", "du", "Du", "y")}
        if c.constrained:
            self.hard = ~np.isfinite(self.soft)
            self.ns = int((~self.hard).sum())
            self.setup_solvers()

    def rows(self, t):
        """Step t's hard rows A_h, soft rows A_s, and the soft rows' slack weights E."""
        At = self.Acon[t]
        return At[self.hard], At[~self.hard], self.soft[~self.hard]

    def setup_solvers(self):
        raise NotImplementedError

    def solve_qp(self, t, f, lo, hi):
        raise NotImplementedError


    def _bounds(self, M, vec, yprev):
        c = self.c
        nu, m0, p0 = c.n_u, c.m, c.p
        cu, ry = M["col"] > 0, M["row"] > 0
        los, his = [], []
        um = vec["um"]
        for b in c.blocks:
            lo_b, hi_b = self.lims[b]
            if b == "u":
                lo, hi, mk = np.tile(lo_b, m0) - um, np.tile(hi_b, m0) - um, cu
            elif b == "du":
                base = M["IL"] @ um - np.eye(m0 * nu, nu) @ vec["ul"]
                lo, hi, mk = np.tile(lo_b, m0) - base, np.tile(hi_b, m0) - base, cu
            elif b == "Du":
                lo, hi, mk = np.tile(lo_b, m0), np.tile(hi_b, m0), cu
            else:
                base = yprev - M["G"][:, :nu] @ vec["du"] + M["F"] @ vec["x"] + M["Gd"] @ vec["d"]
                lo, hi, mk = np.tile(lo_b, p0) - base, np.tile(hi_b, p0) - base, ry
            los.append(np.where(mk, lo, -np.inf))
            his.append(np.where(mk, hi, np.inf))
        return np.concatenate(los), np.concatenate(his)

    def run(self, plant, n_batches: int, key) -> dict:
        """Closed loop over ``n_batches`` batches (batch 0 = zero input, as jl.simulate)."""
        c = self.c
        N, nu, ny, nd, p0, m0 = c.N, c.n_u, c.n_y, c.n_d, c.p, c.m
        Ap, Bp, Cp = (np.asarray(a) for a in (plant.A, plant.B, plant.C))
        keys = jax.random.split(key, n_batches + 1)

        def draws(k):
            s = plant.reset(keys[k], jnp.int32(k))
            return {f: np.asarray(getattr(s, f)) for f in
                    ("x", "y_dist", "y_noise", "x_add", "u_noise", "d_meas")}

        s = draws(0)
        x = s["x"].copy()
        Y0 = np.zeros((N + 1, ny))
        for t in range(N):
            Y0[t] = Cp @ x + s["y_dist"][t] + s["y_noise"][t]
            x = Ap @ x + Bp @ s["u_noise"][t] + s["x_add"][t]
        Y0[N] = Cp @ x + s["y_dist"][N] + s["y_noise"][N]
        mem_y, mem_u, mem_d = Y0, np.zeros((N, nu)), s["d_meas"].reshape(N + 1, nd)
        out_y, out_u = [], []
        for k in range(1, n_batches + 1):
            s = draws(k)
            x = s["x"].copy()
            by, bu, bd = np.zeros((N + 1, ny)), np.zeros((N, nu)), np.zeros((N + 1, nd))
            ytrue = np.zeros((N + 1, ny))
            dx, du1, du2, u_last = np.zeros(c.n_x), np.zeros(nu), np.zeros(nu), np.zeros(nu)
            e_prev = self.r - mem_y[1:]
            dpad = np.concatenate([mem_d, np.zeros((c.pd, nd))], axis=0)
            for t in range(N):
                yt = Cp @ x + s["y_dist"][t]
                ytrue[t] = yt
                y = yt + s["y_noise"][t]
                d = s["d_meas"][t].reshape(nd)
                by[t], bd[t] = y, d
                if t == 0:
                    pred = np.zeros(c.n_x)
                else:
                    pred = self.A @ dx + self.B @ (du1 - du2) + self.Bd @ (bd[t - 1] - mem_d[t - 1])
                dx = pred + self.K @ (y - mem_y[t] - self.C @ pred)
                vec = {"e": _window(e_prev, t, p0), "x": dx, "du": du1,
                       "um": _window(mem_u, t, m0), "ul": u_last,
                       "d": (d[None, :] - dpad[t:t + c.pd]).reshape(-1)}
                if not c.constrained:
                    du = sum(self.gains[n][t] @ vec[n] for n in vec)
                else:
                    M = {n: a[t] for n, a in self.mats.items()}
                    f = sum(M[n] @ vec[n] for n in ("e", "x", "du", "um", "ul", "d"))
                    lo, hi = self._bounds(M, vec, _window(mem_y[1:], t, p0))
                    du = self.solve_qp(t, f, lo, hi)[:nu]
                u = mem_u[t] + du
                bu[t] = u
                du2, du1, u_last = du1, du, u
                x = Ap @ x + Bp @ (u + s["u_noise"][t]) + s["x_add"][t]
            ytrue[N] = Cp @ x + s["y_dist"][N]
            by[N] = ytrue[N] + s["y_noise"][N]
            bd[N] = s["d_meas"][N].reshape(nd)
            mem_y, mem_u, mem_d = by, bu, bd
            out_y.append(ytrue)
            out_u.append(bu)
        y = np.stack(out_y)
        e = self.r[None] - y[:, 1:]
        return {"y": y, "u": np.stack(out_u), "e": e,
                "error_norm": np.linalg.norm(e.reshape(n_batches, -1), axis=1)}


class ReferenceILMPC(ReferenceLoop):
    """:class:`ReferenceLoop` with OSQP (eps 1e-10, polished, warm-started): one OSQP
    object per t, variables (z, s)."""

    def __init__(self, ctrl, *, eps: float = 1e-10):
        self.eps = eps
        super().__init__(ctrl)

    def setup_solvers(self):
        nz, ns = self.c.n_z, self.ns
        self.solvers = []
        for t in range(self.c.N):
            Ah, As, E = self.rows(t)
            P = sp.block_diag([sp.csc_matrix(self.H[t]), sp.diags(E)])
            I = sp.eye(ns)
            Z = sp.csc_matrix((ns, nz))
            Abig = sp.vstack([
                sp.hstack([sp.csc_matrix(Ah), sp.csc_matrix((Ah.shape[0], ns))]),
                sp.hstack([sp.csc_matrix(As), I]),
                sp.hstack([sp.csc_matrix(As), -I]),
                sp.hstack([Z, I]),
            ]).tocsc()
            m = Abig.shape[0]
            prob = osqp.OSQP()
            prob.setup(sp.triu(P).tocsc(), np.zeros(nz + ns), Abig, -np.inf * np.ones(m),
                       np.inf * np.ones(m), eps_abs=self.eps, eps_rel=self.eps, polishing=True,
                       max_iter=200000, verbose=False, warm_starting=True)
            self.solvers.append(prob)

    def solve_qp(self, t, f, lo, hi):
        h = self.hard
        l = np.concatenate([lo[h], lo[~h], np.full(self.ns, -np.inf), np.zeros(self.ns)])
        u = np.concatenate([hi[h], np.full(self.ns, np.inf), hi[~h], np.full(self.ns, np.inf)])
        prob = self.solvers[t]
        prob.update(q=np.concatenate([f, np.zeros(self.ns)]), l=l, u=u)
        res = prob.solve()
        if res.info.status_val not in (1, 2):  # solved / solved inaccurate
            raise RuntimeError(f"OSQP failed at t={t}: {res.info.status}")
        return res.x[: self.c.n_z]
