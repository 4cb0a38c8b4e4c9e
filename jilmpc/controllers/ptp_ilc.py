"""The open-loop point-to-point ILC of Chapter 4 (thesis ref. [16]) as a controller of
:func:`jilmpc.simulate`: :class:`PTPILC`, designed by :func:`ptp_ilc`."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._misc import as_bounds, as_matrix, as_weight, lifted_weight
from ..lifted import lifted, parse_points
from ..qp import prepare, solve_prepared
from .base import AbstractController, AbstractRunner, StepInfo

__all__ = ["PTPILC", "PTPILCState", "PTPILCRunner", "ptp_ilc"]


class PTPILCState(eqx.Module):
    """Batch-to-batch state of :class:`PTPILC`.

    u: (N, n_u) input trajectory to apply in the next batch; k: int32 number of
    updates so far; status, iterations: int32 QP status (0 = solved) and iterations of
    the last update; slack: max violation of the soft output bounds by the update's
    prediction y_k + G Δu (all 0 for the unconstrained law).
    """

    u: jax.Array
    k: jax.Array
    status: jax.Array
    iterations: jax.Array
    slack: jax.Array


class PTPILC(AbstractController):
    """Open-loop point-to-point norm-optimal ILC (direct tracking, thesis ref. [16]).

    No reference trajectory: the error is taken only at the reference points,
    ẽ_k = r̃ − Z y_k, and the next input u_{k+1} = u_k + Δu minimises

        ½‖ẽ_k − G̃ Δu‖²_Q̃ + ½‖u_k + Δu‖²_S + ½‖Δu‖²_P     (G̃ = Z G, model G: u → y),

    i.e. the PTP ILMPC cost (4.20) at t = 0 with p = m = N, R = 0 (this law cannot
    weight δu) and no feedback within the batch. Unconstrained it is the lifted law
    u_{k+1} = u_k + (G̃ᵀQ̃G̃ + S + P)⁻¹(G̃ᵀQ̃ẽ_k − S u_k). With bounds, as in Example 3,
    the same QP is solved once per batch with hard input (and δu) bounds and the
    thesis's soft output bounds y_lo − ε ≤ y_k + G Δu ≤ y_hi + ε, ½‖ε‖²_E, on the
    whole predicted output trajectory (via :func:`jilmpc.qp.solve_prepared`, ½E·dist²).

    Under :func:`jilmpc.simulate`, batch k replays u_k and, after the batch, learns
    u_{k+1} = :meth:`update` from its measured outputs. Every step of batch k reports
    the :class:`~jilmpc.controllers.StepInfo` (slack, status, iterations) of the update
    QP that computed u_k, solved after batch k − 1, so ``Record.status[k − 1, :]`` is
    that QP's status (0 for the unconstrained law and for a given ``u1`` in batch 1).
    The record's e is r̃ − Z y_k at the points and zero elsewhere.

    Build with :func:`ptp_ilc`. :meth:`init` and :meth:`update` are the law itself, a
    pure pair usable outside the loop: ``state = ilc.init(u0)``, run a batch with
    ``state.u``, ``state = ilc.update(state, y)``.
    """

    G: jax.Array           # (N n_y, N n_u) model, u → y
    rows: tuple = eqx.field(static=True)   # lifted point rows (0-based)
    r_tilde: jax.Array     # (n_pts,)
    reference: jax.Array   # (N, n_y) values at the points, zero elsewhere
    mask: jax.Array        # (N, n_y) 1 at the points
    Q: jax.Array           # (n_pts, n_pts)
    S: jax.Array           # (N n_u, N n_u)
    H: jax.Array           # (N n_u, N n_u)
    K_e: jax.Array         # H⁻¹ G̃ᵀ Q̃
    K_u: jax.Array         # H⁻¹ S
    A: jax.Array           # (n_c, N n_u) constraint rows (finite bounds only)
    lo: jax.Array          # (n_c,) constant parts of the bounds
    hi: jax.Array
    soft: jax.Array        # (n_c,) inf = hard, E = soft output row
    kind: jax.Array        # (n_c,) 0 = u row, 1 = δu row, 2 = y row
    idx: jax.Array         # (n_c,) index into u, δu or y for the shift by u_k / y_k
    u_prev: jax.Array      # (n_u,) u(−1) for δu(0)
    u1: jax.Array | None   # (N, n_u) input of batch 1, or None: learned from batch 0
    prep: object           # jilmpc.qp.Prepared of (H, A, soft), or None (unconstrained)
    N: int = eqx.field(static=True)
    n_u: int = eqx.field(static=True)
    n_y: int = eqx.field(static=True)
    n_d: int = eqx.field(static=True)
    constrained: bool = eqx.field(static=True)

    def init(self, u0=None) -> PTPILCState:
        """State before batch 1: u_1 = u0 ((N, n_u), (n_u,) or scalar; default 0)."""
        u = jnp.zeros((self.N, self.n_u)) if u0 is None else jnp.broadcast_to(
            jnp.asarray(u0, dtype=self.G.dtype), (self.N, self.n_u))
        z = jnp.int32(0)
        return PTPILCState(u=u, k=z, status=z, iterations=z, slack=jnp.zeros(()))

    def point_error(self, y) -> jax.Array:
        """ẽ = r̃ − Z y for y (N, n_y) (t = 1..N) or (N+1, n_y) (t = 0..N)."""
        y = self._lift_y(y)
        return self.r_tilde - y[np.asarray(self.rows)]

    def _lift_y(self, y):
        y = jnp.asarray(y)
        if y.shape == (self.N + 1, self.n_y):
            y = y[1:]
        if y.shape != (self.N, self.n_y):
            raise ValueError(f"y must be (N, n_y) = ({self.N}, {self.n_y}) for t = 1..N or "
                             f"(N+1, n_y), got {y.shape}")
        return y.reshape(-1)

    def update(self, state: PTPILCState, y) -> PTPILCState:
        """Learn from batch k's measured outputs y ((N, n_y), t = 1..N, or (N+1, n_y)).

        Returns the state holding u_{k+1}.
        """
        ylift = self._lift_y(y)
        u = state.u.reshape(-1)
        e = self.r_tilde - ylift[np.asarray(self.rows)]
        z = jnp.int32(0)
        if not self.constrained:
            du = self.K_e @ e - self.K_u @ u
            status, iterations, slack = z, z, jnp.zeros(())
        else:
            f = -(self.G[np.asarray(self.rows)].T @ (self.Q @ e)) + self.S @ u
            IL = jnp.kron(jnp.eye(self.N) - jnp.eye(self.N, k=-1), jnp.eye(self.n_u))
            d = IL @ u - jnp.zeros_like(u).at[: self.n_u].set(self.u_prev)
            cur = jnp.where(self.kind == 0, u[self.idx],
                            jnp.where(self.kind == 1, d[self.idx], ylift[self.idx]))
            lo, hi = self.lo - cur, self.hi - cur
            sol = solve_prepared(self.prep, f, lo, hi)
            du = sol.x
            status = jnp.asarray(sol.status, dtype=jnp.int32)
            iterations = jnp.asarray(sol.iterations, dtype=jnp.int32)
            Ax = self.A @ du
            dist = jnp.maximum(lo - Ax, 0.0) + jnp.maximum(Ax - hi, 0.0)
            slack = jnp.max(jnp.where(self.kind == 2, dist, 0.0))
        u_next = (u + du).reshape(self.N, self.n_u)
        return PTPILCState(u=u_next, k=state.k + 1, status=status, iterations=iterations, slack=slack)

    def prepare(self) -> PTPILCRunner:
        return PTPILCRunner(self)


class PTPILCRunner(AbstractRunner):
    """Runner of :class:`PTPILC`: the memory is its :class:`PTPILCState`, the in-batch
    state the measured outputs y_k(0..N) (N+1, n_y) collected so far."""

    ilc: PTPILC

    def init(self, y0, d0):
        if self.ilc.u1 is not None:
            return self.ilc.init(self.ilc.u1)
        # batch 0 (u_0 ≡ 0) is the first batch learned from, as the ILMPC's memory
        return self.ilc.update(self.ilc.init(), y0)

    def begin(self, mem):
        return jnp.zeros((self.ilc.N + 1, self.ilc.n_y))

    def step(self, mem, bs, t, y, d):
        return bs.at[t].set(y), mem.u[t], StepInfo(mem.slack, mem.status, mem.iterations)

    def end(self, mem, bs, y, d):
        return self.ilc.update(mem, bs.at[self.ilc.N].set(y))

    def target(self, mem):
        return self.ilc.reference, self.ilc.mask


def ptp_ilc(model, points, *, N: int, Q=1.0, S=0.0, P=0.0, u_bounds=None, du_bounds=None,
            y_bounds=None, E=1e4, u_prev=None, u1=None) -> PTPILC:
    """Design the open-loop PTP ILC of ref. [16] (see :class:`PTPILC`) for ``model``.

    Args:
        model: discrete :class:`jilmpc.StateSpace` (2.1) with inputs u (not incremental).
        points: ``[[(t, value), …] per output]``, 1 ≤ t ≤ N (rules of
            :func:`jilmpc.lifted.parse_points`).
        N: batch length.
        Q: Q̃ on the point errors (scalar, (n_pts,) or (n_pts, n_pts), lifted order).
        S: weight on u per step (scalar, (n_u,), (n_u, n_u)) or (N n_u)² lifted.
        P: weight on the batch change Δu per step, or lifted; H = G̃ᵀQ̃G̃ + S + P must be
            positive definite (give P > 0 unless the points fix every input).
        u_bounds, du_bounds: hard (lo, hi) per input on u(t) and δu(t) = u(t) − u(t−1).
        y_bounds: soft (lo, hi) per output on y(t), t = 1..N, with weight E (Example 3).
        E: soft-bound weight (> 0).
        u_prev: u(−1) for δu(0) (default zero).
        u1: input of batch 1 under :func:`jilmpc.simulate` ((N, n_u), (n_u,) or scalar).
            Default ``None``: u_1 is the update from the zero-input batch 0, so the ILC
            has seen the same data as an ILMPC before batch 1.

    Returns:
        A :class:`PTPILC` (an eqx.Module: jit/vmap over its arrays).

    Example:
        >>> sys = jl.StateSpace([[0.9]], [[1.0]], [[1.0]])
        >>> ilc = ptp_ilc(sys, [[(5, 1.0), (10, 0.0)]], N=10, P=1e-4)
        >>> rec = jl.simulate(jl.LinearPlant(sys, 10), ilc, 20, jax.random.key(0))
        >>> s = ilc.update(ilc.init(), jnp.zeros((10, 1)))      # the law outside the loop
    """
    n_u, n_y = model.n_u, model.n_y
    pts = parse_points(points, n_y, N)
    rows = pts.rows
    G = np.asarray(lifted(model, N)[0])
    Qm = as_weight(Q, rows.shape[0], "Q")
    Sm = np.asarray(lifted_weight(S, n_u, N, "S"))
    Pm = np.asarray(lifted_weight(P, n_u, N, "P"))
    Gt = G[rows]
    H = Gt.T @ Qm @ Gt + Sm + Pm
    H = 0.5 * (H + H.T)
    if not np.all(np.isfinite(H)):
        raise ValueError("G̃ᵀQ̃G̃ + S + P overflows float64: scale Q, S and P to moderate sizes")
    if np.min(np.linalg.eigvalsh(H)) <= 1e-12 * max(1.0, np.abs(H).max()):
        raise ValueError("G̃ᵀQ̃G̃ + S + P is singular: give P > 0 (or S > 0) so every input is "
                         "weighted")
    Hinv = np.linalg.inv(H)
    up = np.zeros(n_u) if u_prev is None else as_matrix(u_prev, "u_prev", shape=(n_u,), ndim=1)
    if u1 is not None:
        u1 = np.asarray(u1, dtype=np.float64)
        if u1.shape not in ((), (n_u,), (N, n_u)) or not np.all(np.isfinite(u1)):
            raise ValueError(f"u1 must be finite, ({N}, {n_u}), ({n_u},) or a scalar; got shape "
                             f"{u1.shape}")
        u1 = jnp.asarray(np.broadcast_to(u1, (N, n_u)))
    A_rows, lo, hi, soft, kind, idx = [], [], [], [], [], []
    IL = np.kron(np.eye(N) - np.eye(N, k=-1), np.eye(n_u))
    for code, bounds, name, n, mat in ((0, u_bounds, "u_bounds", n_u, np.eye(N * n_u)),
                                       (1, du_bounds, "du_bounds", n_u, IL),
                                       (2, y_bounds, "y_bounds", n_y, G)):
        if bounds is None:
            continue
        b_lo, b_hi = as_bounds(bounds, n, name)
        b_lo, b_hi = np.tile(b_lo, N), np.tile(b_hi, N)
        keep = np.flatnonzero(np.isfinite(b_lo) | np.isfinite(b_hi))
        A_rows.append(mat[keep])
        lo.append(b_lo[keep])
        hi.append(b_hi[keep])
        soft.append(np.full(keep.shape[0], float(E) if code == 2 else np.inf))
        kind.append(np.full(keep.shape[0], code))
        idx.append(keep)
    if not (np.isfinite(E) and E > 0):
        raise ValueError(f"E must be a positive soft-bound weight, got {E}")
    constrained = bool(A_rows) and sum(a.shape[0] for a in A_rows) > 0
    cat = (lambda xs, shape: np.concatenate(xs) if xs else np.zeros(shape))
    prep = None
    if constrained:  # H, A and the soft weights never change: scale and factorise once
        Acat = np.concatenate(A_rows)
        box = Acat.shape == (N * n_u, N * n_u) and np.array_equal(Acat, np.eye(N * n_u))
        prep = prepare(jnp.asarray(H), None if box else jnp.asarray(Acat),
                       soft=jnp.asarray(cat(soft, (0,))))
    return PTPILC(
        G=jnp.asarray(G), rows=tuple(int(r) for r in rows), r_tilde=jnp.asarray(pts.r_tilde),
        reference=jnp.asarray(pts.reference, dtype=float), mask=jnp.asarray(pts.mask, dtype=float),
        Q=jnp.asarray(Qm), S=jnp.asarray(Sm), H=jnp.asarray(H),
        K_e=jnp.asarray(Hinv @ Gt.T @ Qm), K_u=jnp.asarray(Hinv @ Sm),
        A=jnp.asarray(np.concatenate(A_rows) if A_rows else np.zeros((0, N * n_u))),
        lo=jnp.asarray(cat(lo, (0,))), hi=jnp.asarray(cat(hi, (0,))),
        soft=jnp.asarray(cat(soft, (0,))), kind=jnp.asarray(cat(kind, (0,)).astype(np.int32)),
        idx=jnp.asarray(cat(idx, (0,)).astype(np.int32)), u_prev=jnp.asarray(up), u1=u1, prep=prep,
        N=int(N), n_u=n_u, n_y=n_y, n_d=0, constrained=constrained,
    )
