"""The open-loop point-to-point ILC baseline of Chapter 4."""

from __future__ import annotations

# --- Chapter 4: open-loop point-to-point ILC (thesis reference [16]) -----------

# isort: split
import equinox as _eqx  # noqa: E402
import jax as _jax  # noqa: E402
import jax.numpy as _jnp  # noqa: E402
import numpy as _np  # noqa: E402


class PTPILCState(_eqx.Module):
    """Batch-to-batch state of :class:`PTPILC`.

    u: (N, n_u) input trajectory to apply in the next batch; k: int32 number of
    updates so far; status: int32 QP status of the last update (0 = solved; always 0
    for the unconstrained law).
    """

    u: _jax.Array
    k: _jax.Array
    status: _jax.Array


class PTPILC(_eqx.Module):
    """Open-loop point-to-point norm-optimal ILC (direct tracking, thesis ref. [16]).

    No reference trajectory: the error is taken only at the reference points,
    ẽ_k = r̃ − Z y_k, and the next input u_{k+1} = u_k + Δu minimises

        ½‖ẽ_k − G̃ Δu‖²_Q̃ + ½‖u_k + Δu‖²_S + ½‖Δu‖²_P     (G̃ = Z G, model G: u → y),

    i.e. the PTP ILMPC cost (4.20) at t = 0 with p = m = N, R = 0 (this law cannot
    weight δu) and no feedback within the batch. Unconstrained it is the lifted law
    u_{k+1} = u_k + (G̃ᵀQ̃G̃ + S + P)⁻¹(G̃ᵀQ̃ẽ_k − S u_k). With bounds, as in Example 3,
    the same QP is solved once per batch with hard input (and δu) bounds and the
    thesis's soft output bounds y_lo − ε ≤ y_k + G Δu ≤ y_hi + ε, ½‖ε‖²_E, on the
    whole predicted output trajectory (via :func:`jilmpc.qp.solve`, ½E·dist²).

    Build with :func:`ptp_ilc`. Methods form an (init, update) pair:
    ``state = ilc.init(u0)``, run a batch with ``state.u``, ``state = ilc.update(state, y)``.
    """

    G: _jax.Array          # (N n_y, N n_u) model, u → y
    rows: tuple = _eqx.field(static=True)   # lifted point rows (0-based)
    r_tilde: _jax.Array    # (n_pts,)
    Q: _jax.Array          # (n_pts, n_pts)
    S: _jax.Array          # (N n_u, N n_u)
    H: _jax.Array          # (N n_u, N n_u)
    K_e: _jax.Array        # H⁻¹ G̃ᵀ Q̃
    K_u: _jax.Array        # H⁻¹ S
    A: _jax.Array          # (n_c, N n_u) constraint rows (finite bounds only)
    lo: _jax.Array         # (n_c,) constant parts of the bounds
    hi: _jax.Array
    soft: _jax.Array       # (n_c,) inf = hard, E = soft output row
    kind: _jax.Array       # (n_c,) 0 = u row, 1 = δu row, 2 = y row
    idx: _jax.Array        # (n_c,) index into u, δu or y for the shift by u_k / y_k
    u_prev: _jax.Array     # (n_u,) u(−1) for δu(0)
    prep: object           # jilmpc.qp.Prepared of (H, A, soft), or None (unconstrained)
    N: int = _eqx.field(static=True)
    n_u: int = _eqx.field(static=True)
    n_y: int = _eqx.field(static=True)
    constrained: bool = _eqx.field(static=True)

    def init(self, u0=None) -> PTPILCState:
        """State before batch 1: u_1 = u0 ((N, n_u), (n_u,) or scalar; default 0)."""
        u = _jnp.zeros((self.N, self.n_u)) if u0 is None else _jnp.broadcast_to(
            _jnp.asarray(u0, dtype=self.G.dtype), (self.N, self.n_u))
        return PTPILCState(u=u, k=_jnp.int32(0), status=_jnp.int32(0))

    def point_error(self, y) -> _jax.Array:
        """ẽ = r̃ − Z y for y (N, n_y) (t = 1..N) or (N+1, n_y) (t = 0..N)."""
        y = self._lift_y(y)
        return self.r_tilde - y[_np.asarray(self.rows)]

    def _lift_y(self, y):
        y = _jnp.asarray(y)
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
        e = self.r_tilde - ylift[_np.asarray(self.rows)]
        if not self.constrained:
            du = self.K_e @ e - self.K_u @ u
            status = _jnp.int32(0)
        else:
            from .. import qp as _qp

            f = -(self.G[_np.asarray(self.rows)].T @ (self.Q @ e)) + self.S @ u
            IL = _jnp.kron(_jnp.eye(self.N) - _jnp.eye(self.N, k=-1), _jnp.eye(self.n_u))
            d = IL @ u - _jnp.zeros_like(u).at[: self.n_u].set(self.u_prev)
            cur = _jnp.where(self.kind == 0, u[self.idx],
                             _jnp.where(self.kind == 1, d[self.idx], ylift[self.idx]))
            sol = _qp.solve_prepared(self.prep, f, self.lo - cur, self.hi - cur)
            du, status = sol.x, _jnp.asarray(sol.status, dtype=_jnp.int32)
        u_next = (u + du).reshape(self.N, self.n_u)
        return PTPILCState(u=u_next, k=state.k + 1, status=status)


def ptp_ilc(model, points, *, N: int, Q=1.0, S=0.0, P=0.0, u_bounds=None, du_bounds=None,
            y_bounds=None, E=1e4, u_prev=None) -> PTPILC:
    """Design the open-loop PTP ILC of ref. [16] (see :class:`PTPILC`) for ``model``.

    Args:
        model: discrete :class:`jilmpc.StateSpace` (2.1) with inputs u (not incremental).
        points: ``[[(t, value), …] per output]``, 1 ≤ t ≤ N.
        N: batch length.
        Q: Q̃ on the point errors (scalar, (n_pts,) or (n_pts, n_pts), lifted order).
        S: weight on u per step (scalar, (n_u,), (n_u, n_u)) or (N n_u)² lifted.
        P: weight on the batch change Δu per step, or lifted; H = G̃ᵀQ̃G̃ + S + P must be
            positive definite (give P > 0 unless the points fix every input).
        u_bounds, du_bounds: hard (lo, hi) per input on u(t) and δu(t) = u(t) − u(t−1).
        y_bounds: soft (lo, hi) per output on y(t), t = 1..N, with weight E (Example 3).
        E: soft-bound weight (> 0).
        u_prev: u(−1) for δu(0) (default zero).

    Returns:
        A :class:`PTPILC` (an eqx.Module: jit/vmap over its arrays).

    Example:
        >>> sys = jl.StateSpace([[0.9]], [[1.0]], [[1.0]])
        >>> ilc = ptp_ilc(sys, [[(5, 1.0), (10, 0.0)]], N=10, P=1e-4)
        >>> s = ilc.init(); s = ilc.update(s, jnp.zeros((10, 1)))
    """
    from .._misc import as_bounds, as_matrix, as_weight
    from ..analysis import _lifted_weight, ptp_points
    from ..lifted import lifted

    n_u, n_y = model.n_u, model.n_y
    _, rows, r_tilde = ptp_points(points, n_y, N)
    G = _np.asarray(lifted(model, N)[0])
    Qm = as_weight(Q, rows.shape[0], "Q")
    Sm = _lifted_weight(S, n_u, N, "S")
    Pm = _lifted_weight(P, n_u, N, "P")
    Gt = G[rows]
    H = Gt.T @ Qm @ Gt + Sm + Pm
    H = 0.5 * (H + H.T)
    if _np.min(_np.linalg.eigvalsh(H)) <= 1e-12 * max(1.0, _np.abs(H).max()):
        raise ValueError("G̃ᵀQ̃G̃ + S + P is singular: give P > 0 (or S > 0) so every input is "
                         "weighted")
    Hinv = _np.linalg.inv(H)
    up = _np.zeros(n_u) if u_prev is None else as_matrix(u_prev, "u_prev", shape=(n_u,), ndim=1)
    A_rows, lo, hi, soft, kind, idx = [], [], [], [], [], []
    IL = _np.kron(_np.eye(N) - _np.eye(N, k=-1), _np.eye(n_u))
    for code, bounds, name, n, mat in ((0, u_bounds, "u_bounds", n_u, _np.eye(N * n_u)),
                                       (1, du_bounds, "du_bounds", n_u, IL),
                                       (2, y_bounds, "y_bounds", n_y, G)):
        if bounds is None:
            continue
        b_lo, b_hi = as_bounds(bounds, n, name)
        b_lo, b_hi = _np.tile(b_lo, N), _np.tile(b_hi, N)
        keep = _np.flatnonzero(_np.isfinite(b_lo) | _np.isfinite(b_hi))
        A_rows.append(mat[keep])
        lo.append(b_lo[keep])
        hi.append(b_hi[keep])
        soft.append(_np.full(keep.shape[0], float(E) if code == 2 else _np.inf))
        kind.append(_np.full(keep.shape[0], code))
        idx.append(keep)
    if not (_np.isfinite(E) and E > 0):
        raise ValueError(f"E must be a positive soft-bound weight, got {E}")
    constrained = bool(A_rows) and sum(a.shape[0] for a in A_rows) > 0
    cat = (lambda xs, shape: _np.concatenate(xs) if xs else _np.zeros(shape))
    prep = None
    if constrained:  # H, A and the soft weights never change: scale and factorise once
        from .. import qp as _qp

        Acat = _np.concatenate(A_rows)
        box = Acat.shape == (N * n_u, N * n_u) and _np.array_equal(Acat, _np.eye(N * n_u))
        prep = _qp.prepare(_jnp.asarray(H), None if box else _jnp.asarray(Acat),
                           soft=_jnp.asarray(cat(soft, (0,))))
    return PTPILC(
        G=_jnp.asarray(G), rows=tuple(int(r) for r in rows), r_tilde=_jnp.asarray(r_tilde),
        Q=_jnp.asarray(Qm), S=_jnp.asarray(Sm), H=_jnp.asarray(H),
        K_e=_jnp.asarray(Hinv @ Gt.T @ Qm), K_u=_jnp.asarray(Hinv @ Sm),
        A=_jnp.asarray(_np.concatenate(A_rows) if A_rows else _np.zeros((0, N * n_u))),
        lo=_jnp.asarray(cat(lo, (0,))), hi=_jnp.asarray(cat(hi, (0,))),
        soft=_jnp.asarray(cat(soft, (0,))), kind=_jnp.asarray(cat(kind, (0,)).astype(_np.int32)),
        idx=_jnp.asarray(cat(idx, (0,)).astype(_np.int32)), u_prev=_jnp.asarray(up), prep=prep,
        N=int(N), n_u=n_u, n_y=n_y, constrained=constrained,
    )


class ILCRecord(_eqx.Module):
    """Batch-wise record of an open-loop ILC run (:func:`simulate_ilc`).

    y, y_meas: (K, N+1, n_y); u: (K, N, n_u); e_points: (K, n_pts) point errors
    r̃ − Z y_k (true outputs); error_norm, error_max: (K,) ‖ẽ_k‖₂ and max|ẽ_k|;
    status: (K,) QP status of the update after each batch.
    """

    y: _jax.Array
    y_meas: _jax.Array
    u: _jax.Array
    e_points: _jax.Array
    error_norm: _jax.Array
    error_max: _jax.Array
    status: _jax.Array


def run_open_loop(plant, u, key, k):
    """One batch of ``plant`` (plant protocol) under the fixed input u (N, n_u).

    Returns (y_meas, y_true), each (N+1, n_y), t = 0..N.
    """
    state = plant.reset(key, k)
    y0m, y0 = plant.output(state, 0)

    def body(s, tu):
        t, ut = tu
        s = plant.step(s, ut, t)
        return s, plant.output(s, t + 1)

    _, (ym, yt) = _jax.lax.scan(body, state, (_jnp.arange(plant.N, dtype=_jnp.int32), u))
    return _jnp.concatenate([y0m[None], ym]), _jnp.concatenate([y0[None], yt])


def simulate_ilc(plant, ilc: PTPILC, n_batches: int, key, *, u0=None,
                 first_batch: int = 1) -> ILCRecord:
    """Run the open-loop PTP ILC on ``plant`` for ``n_batches`` batches (lax.scan, jit).

    Each batch k applies u_k open loop, measures y_k (with the plant's noise) and
    updates u_{k+1} = ilc.update(state, y_k). Batches are numbered ``first_batch``,
    ``first_batch + 1``, … (the plant's ``reset(key, k)`` sees k); ``first_batch=0``
    makes the first one the zero-input batch 0 of :func:`jilmpc.simulate` when u0 = 0.
    Batch keys: ``jax.random.split(key, n_batches)``.
    """
    if plant.N != ilc.N:
        raise ValueError(f"plant.N = {plant.N} differs from the ILC's N = {ilc.N}")
    if isinstance(n_batches, bool) or not isinstance(n_batches, int) or n_batches < 1:
        raise ValueError(f"n_batches must be a positive int, got {n_batches!r}")
    return _simulate_ilc(plant, ilc, n_batches, key, u0, int(first_batch))


@_eqx.filter_jit
def _simulate_ilc(plant, ilc, n_batches, key, u0, first_batch):
    keys = _jax.random.split(key, n_batches)
    rows = _np.asarray(ilc.rows)

    def batch(state, kk):
        k, bkey = kk
        ym, yt = run_open_loop(plant, state.u, bkey, k)
        new = ilc.update(state, ym)
        e = ilc.r_tilde - yt[1:].reshape(-1)[rows]
        return new, (yt, ym, state.u, e, new.status)

    ks = _jnp.arange(first_batch, first_batch + n_batches, dtype=_jnp.int32)
    _, (y, ym, u, e, status) = _jax.lax.scan(batch, ilc.init(u0), (ks, keys))
    return ILCRecord(y=y, y_meas=ym, u=u, e_points=e, error_norm=_jnp.linalg.norm(e, axis=1),
                     error_max=_jnp.max(_jnp.abs(e), axis=1), status=status)
