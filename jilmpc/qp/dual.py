"""Dual active-set solve over factors shared by every right-hand side (one H, one A).

minimise ½xᵀHx + fᵀx  s.t.  lo ≤ A x ≤ hi  (soft rows: ½·w·dist(a_iᵀx, [lo_i, hi_i])²),
for many (f, lo, hi) with the same H ≻ 0, A and soft weights, as in a closed loop where
every realisation solves the same step's QP. :func:`prepare_dual` factorises once:

    L⁻¹ and H⁻¹ (from the Cholesky factor L, H = L Lᵀ),   B = A L⁻ᵀ,

and the dual matrix M = A H⁻¹ Aᵀ + E = B Bᵀ + E, E = diag(1/w) on soft rows (0 on hard
rows: the soft penalty regularises the dual by 1/w), is never formed: the solve reads only
the entries M_Sp = B_S B_pᵀ of the rows it adds and the diagonal d = diag(M). (M is m × m
per step; across a weight sweep's settings it would be the largest array by far.)
On a working set S (row i at bound b_i, the upper one when y_i > 0) the KKT system of
:mod:`jilmpc.qp.kkt` reduces to the dual system

    (M_SS) y_S = A_S x_u − b_S,   x = x_u − L⁻ᵀ B_Sᵀ y_S,   x_u = −H⁻¹ f,

where a warm start gives no rows and x_u meets every bound, (x_u, 0) itself, accepted at
the KKT test below without a working set; otherwise :func:`solve_dual` costs, per
right-hand side, two products with H⁻¹-sized matrices,
one with A, and a small elimination on the gathered M_SS (fixed capacity ``k_max``,
masked). The working set is updated by the primal–dual active-set rule (rows with
wrong-sign multipliers leave, violated rows enter; Hintermüller, Ito & Kunisch 2002)
from a warm start (the signs of a previous y), until it repeats; a warm set that is not
dual feasible first takes in up to two violated rows (its wrong signs are most often those
of a missing row) before wrong-sign rows leave. A result is accepted
only at the tight KKT test of the polish (relative 1e-12 on the unscaled residuals,
:func:`jilmpc.qp.kkt.kkt_ok`); otherwise ``ok`` is False (budget, capacity or a
singular M_SS) and the caller falls back to :func:`jilmpc.qp.solve_prepared`. Soft rows
let the working set grow past n (only hard rows must be independent); ``k_wide`` solves
such a right-hand side again at a larger capacity, from the first solve's multipliers
(from the warm start itself when it has more than ``k_max`` rows), only where a lane
needs it; ``k_first`` adds a smaller capacity to start from where the warm sets are small
(under vmap one capacity for the batch, that of its largest warm set). Under vmap the
working-set changes run in a loop that compacts: once at most a quarter of the lanes are
unfinished, only those run on, gathered into a smaller batch (``_loop``), so a step does
not cost every lane its slowest lane's changes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from . import kkt

__all__ = ["DualFactors", "prepare_dual", "solve_dual", "step_factors"]

_TIGHT = 1e-12   # the polish's acceptance test (kkt.polish)
_SET_TOL = 1e-14  # relative margin below which a row neither enters nor leaves
_GAMMA_TOL = 1e-12  # a row whose Schur complement is below this (relative) is dependent
_WARM_ADDS = 2      # most rows a warm set not yet dual feasible takes in before it drops
_WARM_GAMMA = 1e-6  # ... each well independent of the set (relative Schur complement)
_RUNG_ROOM = 2      # rows the first rung holds beyond the warm set (the batch's largest)
# the working-set loop's compaction under vmap (_loop): each level gathers the unfinished
# lanes into a batch of 1/_COMPACT_DIV the size, down to _COMPACT_LOW lanes, from batches of
# _COMPACT_MIN lanes or more, counted over a grid's settings × realisations (solve_dual alone
# on ch4-example1's captured QPs, 256 lanes: 0.89x of the plain loop; 128 lanes: within the
# spread; the 64 x 4 weight grid 0.90x; benchmarks/results_sweep.txt)
_COMPACT_DIV = 4
_COMPACT_LOW = 8
_COMPACT_MIN = 32


class _Change(NamedTuple):
    """The next working-set change, decided on a set's own solution (``_solve``'s decide)."""

    jb: jax.Array          # slot of the first blocking multiplier on the way to the solution
    step: jax.Array        # step length towards the set's solution, in [0, 1]
    partial: jax.Array     # a pending row and a step < 1 (the blocking row leaves)
    any_wrong: jax.Array   # a multiplier of the set has the wrong sign
    jw: jax.Array          # slot of the worst wrong-sign multiplier
    q: jax.Array           # the most violated row off the set
    optimal: jax.Array
    violated: jax.Array    # row q is violated beyond the set margin


class DualFactors(eqx.Module):
    """The factors of one (H, A, soft) shared by every right-hand side (module docstring).

    Attributes:
        H, A, soft: (n, n), (m, n), (m,) the problem data (soft: inf on hard rows).
        Hinv: (n, n) H⁻¹. Linv: (n, n) L⁻¹. B: (m, n) A L⁻ᵀ (M = B Bᵀ + diag(e);
            A H⁻¹ = B L⁻¹ is not stored: a set's rows of it are B_S L⁻¹).
            d: (m,) diag(M). e: (m,) 1/w on soft rows, 0 on hard rows.
        box: A = I (row values are x itself; no product with A).
    """

    H: jax.Array
    A: jax.Array
    soft: jax.Array
    Hinv: jax.Array
    Linv: jax.Array
    B: jax.Array
    d: jax.Array
    e: jax.Array
    box: bool = eqx.field(static=True)


def prepare_dual(H, A=None, soft=None) -> DualFactors:
    """Factorise (H, A, soft) for :func:`solve_dual`; pure JAX (vmap it over time steps).

    Args:
        H: (n, n) symmetric positive definite (a singular or indefinite H gives non-finite
            factors, and every :func:`solve_dual` then reports ``ok = False``).
        A: (m, n) constraint matrix, or None for box constraints on x (A = I).
        soft: None or (m,) weights (inf: hard row), as in :func:`jilmpc.qp.prepare`.

    Returns:
        :class:`DualFactors`.

    Example:
        >>> from jilmpc.qp.dual import prepare_dual
        >>> fac = prepare_dual(jnp.eye(2), jnp.ones((1, 2)))
        >>> print(np.round(np.asarray(fac.B @ fac.B.T + jnp.diag(fac.e)), 6))   # M
        [[2.]]
    """
    H = jnp.asarray(H, dtype=jnp.result_type(float))
    n = H.shape[0]
    box = A is None
    A = jnp.eye(n, dtype=H.dtype) if box else jnp.asarray(A, H.dtype)
    m = A.shape[0]
    soft = jnp.full((m,), jnp.inf, H.dtype) if soft is None else jnp.asarray(soft, H.dtype)
    fin = jnp.isfinite(soft)
    e = jnp.where(fin, 1.0 / jnp.where(fin, soft, 1.0), 0.0)
    sg = lax.stop_gradient
    L = jnp.linalg.cholesky(sg(H))
    Linv = jax.scipy.linalg.solve_triangular(L, jnp.eye(n, dtype=H.dtype), lower=True)
    Hinv = Linv.T @ Linv
    B, d = _rows(Linv, sg(A), sg(e), box)
    return DualFactors(H=H, A=A, soft=soft, Hinv=Hinv, Linv=Linv, B=B, d=d, e=sg(e), box=box)


def _rows(Linv, A, e, box):
    """B = A L⁻ᵀ and d = diag(M) = diag(B Bᵀ) + e."""
    B = Linv.T if box else A @ Linv.T
    # the Gram form (M_Sp = B_S B_pᵀ, diag B_i B_iᵀ + e_i) keeps the Schur complements γ of
    # M_SS ≥ 0 to rounding, which the dependence test reads at 1e-12 (A H⁻¹ Aᵀ does not)
    return B, jnp.sum(B * B, axis=1) + e


def step_factors(stack: DualFactors, t) -> DualFactors:
    """Step t of factors stacked over time steps (a vmap of :func:`prepare_dual`): the
    stored (B_t, d_t) where L_t⁻¹ and A_t are shared by the batch, formed from them where
    they are batched (under a vmap over a weight grid's settings, each lane its own H): the
    grid then reads no stacked (N, m, n) B per setting, and that table is dead code. Writing
    and reading it back costs a grid more than each step's own product (the table's batched
    layout is a transpose of the product's); a shared stack is read as it is, since forming
    B_t at each step would cost a closed loop of few lanes a large part of each step (one
    realisation of ch4-example4, n_z = 80, 360 rows: 1.25× the time;
    benchmarks/results_sweep.txt). :func:`solve_dual` applies the same rule again inside its
    working-set loop, so that a grid forms B_t only at the steps where a lane needs that
    solve; where solve_dual is what reads the result, the product formed here is dead code.

    Args:
        stack: :class:`DualFactors` with a leading step axis. t: the step (int or scalar).

    Returns:
        :class:`DualFactors` of step t.
    """
    return _formed(jax.tree.map(lambda a: a[t], stack))


def _formed(fac: DualFactors, anchor=None) -> DualFactors:
    """fac with (B, d) as stored where L⁻¹ and A are shared by the batch, formed from them
    where they are batched (:func:`step_factors`). With ``anchor`` (a value carried by a
    loop that this runs in), L⁻¹ and A pass a ``lax.optimization_barrier`` with it before
    the product, so that XLA does not hoist the product out of the loop."""
    sg = lax.stop_gradient
    box = fac.box
    tied = anchor is not None
    anchor = jnp.zeros(()) if anchor is None else anchor

    @jax.custom_batching.custom_vmap
    def rows(Linv, A, e, B, d, anchor):
        return B, d

    @rows.def_vmap
    def rule(axis_size, in_batched, Linv, A, e, B, d, anchor):
        lb, ab, eb, bb, db, _ = in_batched
        if not (lb or ab):
            # bound again, so that a vmap around this one applies this rule too (a grid's
            # settings around each setting's realisations, where only the anchor is batched
            # at the inner level)
            return rows(Linv, A, e, B, d, anchor), (bb, db)
        if tied:
            Linv, A, e, _ = lax.optimization_barrier((Linv, A, e, anchor))
        Linv, A, e = _broadcast((Linv, A, e), (lb, ab, eb), axis_size)
        out = jax.vmap(lambda li, a, ee: _rows(li, a, ee, box))(Linv, A, e)
        return out, (True, True)

    B, d = rows(*sg((fac.Linv, fac.A, fac.e, fac.B, fac.d, anchor)))
    return eqx.tree_at(lambda f: (f.B, f.d), fac, (B, d))


def _arg(x, best):
    """jnp.argmax / jnp.argmin of a 1-D x (best: jnp.max / jnp.min) as two plain reductions,
    the extreme value and the first index holding it (a NaN counts as the extreme, as in
    jnp.argmax): under vmap XLA's CPU backend runs the (value, index) reduction of argmax as
    one slow pass."""
    b = best(x)
    hit = (x == b) | (x != x)
    return jnp.min(jnp.where(hit, jnp.arange(x.shape[0], dtype=jnp.int32), x.shape[0] - 1))


def _coeffs(B, Ninv, rows_k, p):
    """Row p's column on the set, u = M_Sp = B_S B_pᵀ (zero on empty slots; p is not in
    the set, so E adds nothing), and its coefficients w = Ninv u. Ninv = (M_SS)⁻¹ in slot
    coordinates, zero on empty slots' rows and columns."""
    valid = rows_k >= 0
    u = jnp.where(valid, B[jnp.maximum(rows_k, 0)] @ B[p], 0.0)
    return u, Ninv @ u


def _independent(gam, mpp, full, tol):
    """Row p may enter: a free slot and a Schur complement gam = mpp − uᵀw > tol·|mpp|."""
    return (gam > tol * jnp.abs(mpp)) & ~full & jnp.isfinite(gam)


def _border(Ninv, rows_k, p, u, w, mpp, tol):
    """Bordered update of Ninv = (M_SS)⁻¹ (slot coordinates, zero on empty slots) for row
    p entering the first free slot s, from u = M_Sp, w = Ninv u (w_s = 0) and mpp = M_pp:
    Ninv + w'w'ᵀ/γ with w' = w − e_s and γ = mpp − uᵀw, one rank-one update.
    Returns (Ninv, rows_k, ok, full): ok False when there is no free slot (full) or p is
    (numerically) dependent on the set (γ ≤ tol·|mpp|)."""
    k = rows_k.shape[0]
    valid = rows_k >= 0
    s = _arg(valid.astype(jnp.int32), jnp.min)
    gam = mpp - u @ w
    ok = _independent(gam, mpp, jnp.all(valid), tol)
    es = jnp.arange(k) == s
    wq = jnp.where(es, -1.0, w)
    gi = jnp.where(ok, 1.0 / jnp.where(ok, gam, 1.0), 0.0)
    return Ninv + jnp.outer(wq, wq) * gi, jnp.where(ok & es, p, rows_k), ok, jnp.all(valid)


def _drop(Ninv, rows_k, slot, w=None):
    """Ninv with the slot's row removed (Schur complement), the slot emptied. With w (a
    row's coefficients Ninv u on the set) also its coefficients on the smaller set,
    w − Ninv[:, j] w_j / Ninv[j, j] (zero at j), so no second product is needed."""
    k = rows_k.shape[0]
    es = jnp.arange(k) == slot
    col = Ninv[:, slot]
    piv = jnp.where(col[slot] != 0, col[slot], 1.0)
    keep = jnp.where(es, 0.0, 1.0)
    Nn = (Ninv - jnp.outer(col, col) / piv) * jnp.outer(keep, keep)
    if w is None:
        return Nn, jnp.where(es, -1, rows_k)
    return Nn, jnp.where(es, -1, rows_k), jnp.where(es, 0.0, w - col * (w[slot] / piv))


def solve_dual(fac: DualFactors, f, lo, hi, y0=None, *, k_max: int, max_iter: int,
               k_wide: int | None = None, wide_iter: int | None = None,
               k_first: int | None = None):
    """Dual active-set solve of one right-hand side (module docstring); jit/vmap-able.

    A right-hand side whose warm start gives an empty set and whose x_u = −H⁻¹f meets every
    bound is answered by (x_u, 0) where that passes the KKT test (one iteration); the
    working-set solve runs inside a ``lax.while_loop`` whose predicate is that some
    right-hand side is not so answered. The working set S starts from the warm start and
    its inverse (M_SS)⁻¹ is built by
    bordered updates; then each iteration (Goldfarb–Idnani) makes one change and solves
    on the new set: on the way from the iterate to S's own solution (a pending row p just
    added) it moves to the first multiplier that reaches zero and drops that row; at S's
    solution (a full step) it drops a wrong-sign row (only while the warm set is not dual
    feasible, and after that set has taken in up to two violated rows, each well
    independent of it while its hard rows leave a direction of x free) or adds the most
    violated row, or stops (optimal). A row dependent on hard
    rows of S first takes a pure dual step (x fixed) that frees one of them. Each change is
    a rank-one update of (M_SS)⁻¹; the test for the next change runs on the new set's
    solution in the same iteration, so a lane needs one iteration per change.

    Args:
        fac: from :func:`prepare_dual`.
        f: (n,) linear term; lo, hi: (m,) bounds (±inf allowed, both infinite: inactive).
        y0: (m,) warm start; the signs of its entries give the first working set (rows
            with a finite bound on that side only). None: start from the empty set.
        k_max: capacity of the working set (static); a larger set gives ``ok = False``.
        max_iter: most working-set changes after the warm set is built (static).
        k_wide: a second capacity (static, > k_max) for a right-hand side the first solve
            does not accept: solved again at k_wide from the first solve's multipliers
            (its working set kept; from y0 when the warm set has more than k_max rows,
            and then the first solve stops at once), inside a ``lax.while_loop`` whose
            predicate is that need, so that under vmap no lane pays for it unless one needs
            it. Soft rows are why:
            only hard rows must be independent, so more than n rows can be active.
        wide_iter: the second solve's iteration budget (default 2·k_wide + 8).
        k_first: a smaller capacity (static, < k_max) to start on: the solve runs at
            k_first where the warm set with two rows more fits it (under vmap: every
            lane's; the batch's largest warm set picks one capacity for all its lanes, a
            branch, not a select of both), else at k_max, and a right-hand side the
            k_first solve does not accept is solved again at k_max from its multipliers, as
            k_wide after k_max. The passes over (M_SS)⁻¹ are k × k per lane, and in a
            closed loop most steps' sets are far smaller than n (ch4-example1: 3.7 rows on
            average, k_max = 20). None: start at k_max.

    Returns:
        (x (n,), y (m,), ok, iterations): y > 0 at an upper bound (H x + f + Aᵀy = 0);
        ``ok`` is the tight KKT test (relative 1e-12); iterations: 1 (the warm set's
        solution) + the working-set changes, of every capacity solved at. Not
        differentiable: wrap the result with :func:`jilmpc.qp.implicit.implicit_xy`.

    Example:
        >>> from jilmpc.qp.dual import prepare_dual, solve_dual
        >>> fac = prepare_dual(jnp.eye(2), jnp.ones((1, 2)))
        >>> x, y, ok, it = solve_dual(fac, jnp.array([-1.0, -1.0]), jnp.array([-jnp.inf]),
        ...                           jnp.array([1.0]), k_max=1, max_iter=5)
        >>> print(np.round(np.asarray(x), 6), np.round(np.asarray(y), 6), bool(ok), int(it))
        [0.5 0.5] [0.5] True 2
    """
    fac = fac_in = lax.stop_gradient(fac)
    dt = fac.Hinv.dtype
    f, lo, hi = (lax.stop_gradient(jnp.asarray(a, dt)) for a in (f, lo, hi))
    m = fac.A.shape[0]
    y0 = jnp.zeros((m,), dt) if y0 is None else lax.stop_gradient(jnp.asarray(y0, dt))
    tiers = k_wide is not None and _capacity(k_wide, m) > _capacity(k_max, m)
    if tiers:
        wide_iter = 2 * int(k_wide) + 8 if wide_iter is None else int(wide_iter)
    # products as row vector × matrixᵀ: under vmap the lanes stay the leading axis of the
    # result (M @ x gives an (m, lanes) product that every later pass reads transposed)
    xu = -(f @ fac.Hinv.T)
    v = xu if fac.box else xu @ fac.A.T

    caps = _rungs(k_first, k_max, k_wide if tiers else None, m)
    last = len(caps) - 1

    def at(fac, j, yw):
        """The solve at capacity caps[j] (j unbatched) from the warm start yw; below the
        last rung a warm set larger than the rung stops at once, its yw kept."""
        def rung(c, skip, budget):
            def go(yw):
                x, y, ok, it, over = _solve(fac, f, lo, hi, yw, xu, v, c, budget,
                                            skip_over=skip)
                return x, jnp.where(over & skip, yw, y), ok, it
            return go
        budgets = [wide_iter if tiers and j_ == last else max_iter for j_ in range(last + 1)]
        return lax.switch(j, [rung(c, j_ < last, b)
                              for j_, (c, b) in enumerate(zip(caps, budgets, strict=True))], yw)

    def general(carry):
        # the carried warm start passes a barrier: a body whose inputs are all loop-invariant
        # is hoisted out of the loop by XLA's invariant code motion and runs for every lane
        *_, yb = carry
        yb = lax.optimization_barrier(yb)
        # B and d are formed here where the factors are batched (a weight grid; _formed), so
        # a step whose lanes all take x_u forms none (the product step_factors formed before
        # the loop is then dead code)
        fac = _formed(fac_in, anchor=yb)
        if last == 0:
            x, y, ok, it = at(fac, 0, yb)
            return x, y, ok, it, jnp.asarray(False), yb
        # the first rung: the smallest that holds the warm set and _RUNG_ROOM rows more (of
        # every lane under vmap: _batch_max), at most k_max; a lane not accepted on a rung
        # is solved again on the next from its multipliers (a warm set too large for the
        # rung: from yb), inside a while loop whose predicate is that need
        n_all = jnp.sum(_warm_rows(fac, lo, hi, yb)[2], dtype=jnp.int32)
        need = jnp.minimum(n_all + _RUNG_ROOM, _capacity(k_max, m))
        j0 = jnp.sum(jnp.asarray(caps, jnp.int32) < need, dtype=jnp.int32)

        def climb(c):
            _, yw, _, itw, j = c
            j = _batch_max(j) + 1
            x, y, ok, it = at(fac, j, lax.optimization_barrier(yw))
            return x, y, ok, itw + it, j

        x, y, ok, it, _ = lax.while_loop(
            lambda c: ~c[2] & (c[4] < last), climb,
            (xu, yb, jnp.asarray(False), jnp.asarray(0, jnp.int32), j0 - 1))
        return x, y, ok, it, jnp.asarray(False), yb

    # the unconstrained minimiser x_u with y = 0 where the warm set is empty and x_u
    # violates no row (decide's test on the empty set) and passes the KKT test: the answer
    # the working-set solve would give, without it. The solve runs inside a while loop whose
    # predicate is that a lane is not so answered (under vmap, only at the steps where one
    # is not: in an unconstrained stretch of a closed loop no lane pays for it)
    viol, tr = _violations(v, lo, hi, jnp.zeros((m,), bool))
    ok = ~jnp.any(_warm_rows(fac, lo, hi, y0)[2]) & ~(jnp.max(viol) > tr)
    ok = ok & kkt.kkt_ok(kkt.residuals(fac.H, f, fac.A, lo, hi, fac.soft, xu, None, Ax=v),
                         _TIGHT, _TIGHT)
    carry = (xu, jnp.zeros((m,), dt), ok, jnp.asarray(1, jnp.int32), ~ok, y0)
    x, y, ok, it, _, _ = lax.while_loop(lambda c: c[4], general, carry)
    return x, y, ok, it


def _warm_rows(fac, lo, hi, y0):
    """(eq, wup, wact): the hard equality rows, the rows the warm start y0 puts at their
    upper bound (with the equality rows), and all its rows (a finite bound on the side of
    y0's sign): the working set :func:`_solve` starts from."""
    eq = (fac.e == 0) & (lo == hi) & jnp.isfinite(lo)
    wup = ((y0 > 0) & jnp.isfinite(hi)) | eq
    return eq, wup, wup | ((y0 < 0) & jnp.isfinite(lo))


def _violations(rt, lo, hi, ins):
    """(viol, margin): each row's bound violation off the set (``ins``: rows in it; 0
    there) and the set margin below which a row does not count (1e-14 of the row values)."""
    tr = _SET_TOL * jnp.maximum(1.0, jnp.max(jnp.abs(rt), initial=0.0))
    return jnp.where(ins, 0.0, jnp.maximum(rt - hi, lo - rt)), tr


def _capacity(k_max, m):
    """The working set's slots for a capacity request: 1 … m (static)."""
    return max(1, min(int(k_max), m))


def _solve(fac, f, lo, hi, y0, xu, v, k_max, max_iter, skip_over=False):
    """One solve at capacity k_max (:func:`solve_dual` without the second tier), on the
    gradient-stopped factors and right-hand side (float arrays, y0 (m,)) it prepares, with
    x_u = −H⁻¹f and its row values v = A x_u. Returns (x, y, ok, iterations, over): over,
    the warm set has more than k_max rows (with ``skip_over`` such a solve stops at once,
    not accepted; else the set is cut)."""
    H, Linv, B, dM, e, A = fac.H, fac.Linv, fac.B, fac.d, fac.e, fac.A
    dt = Linv.dtype
    m, n = A.shape
    k = _capacity(k_max, m)
    hard = e == 0
    eq, wup, wact = _warm_rows(fac, lo, hi, y0)
    fin_hi, fin_lo = jnp.isfinite(hi), jnp.isfinite(lo)
    bhi, blo = jnp.where(fin_hi, hi, 0.0), jnp.where(fin_lo, lo, 0.0)

    def rows(x):
        return x if fac.box else x @ A.T

    def cols(y):
        return y if fac.box else y @ A

    n_all = jnp.sum(wact, dtype=jnp.int32)
    over = n_all > k
    n_warm = jnp.where(over & skip_over, 0, jnp.minimum(n_all, k))
    pos = jnp.cumsum(wact, dtype=jnp.int32) - 1
    warm = jnp.zeros((k,), jnp.int32).at[jnp.where(wact, pos, k)].set(
        jnp.arange(m, dtype=jnp.int32), mode="drop")
    rows0 = jnp.full((k,), -1, jnp.int32)
    N0 = jnp.zeros((k, k), dt)

    # the warm set's rows of B in warm order, gathered once (src: the warm index each slot
    # holds)
    Bw = B[warm]

    def build(c):
        i, Ninv, rows_k, src = c
        p = warm[i]
        u = jnp.where(rows_k >= 0, (Bw @ Bw[i])[jnp.maximum(src, 0)], 0.0)
        Nn, rn, _, _ = _border(Ninv, rows_k, p, u, Ninv @ u, dM[p], _GAMMA_TOL)
        # a dependent row is skipped (its slot stays empty)
        return i + 1, Nn, rn, jnp.where(rn != rows_k, i, src)

    _, N0, rows0, _ = lax.while_loop(lambda c: c[0] < n_warm, build,
                                     (jnp.asarray(0, jnp.int32), N0, rows0, rows0))
    up0 = wup   # side of each row while in the set

    def scatter(rows_k, yk):
        """The slot values yk as a full (m,) vector (zero off the set)."""
        valid = rows_k >= 0
        return jnp.zeros((m,), dt).at[jnp.where(valid, rows_k, m)].add(yk, mode="drop")

    consts = (A, B, Linv, dM, hard, eq, lo, hi, bhi, blo, xu, v)

    def cond(c):
        dec, bad, it = c[10:13]
        return ~dec.optimal & ~bad & (it < max_iter)

    def kernels(K):
        """solve_set, decide and the loop's body over the arrays K (consts): explicit, so
        that the loop's batching rule (_loop) can gather them with the lanes' carries."""
        A, B, Linv, dM, hard, eq, lo, hi, bhi, blo, xu, v = K

        def rows(x):
            return x if fac.box else x @ A.T

        def solve_set(Ninv, rows_k, up):
            valid = rows_k >= 0
            ri = jnp.maximum(rows_k, 0)
            b = jnp.where(up[ri], bhi[ri], blo[ri])
            yk = Ninv @ jnp.where(valid, v[ri] - b, 0.0)
            yk = jnp.where(valid, yk, 0.0)
            xk = xu - (yk @ B[ri]) @ Linv      # G_Sᵀ y_S = L⁻ᵀ B_Sᵀ y_S
            return yk, xk, rows(xk)

        def decide(rows_k, up, yc, p, yt, rt):
            """The next change from the set's own solution (yt, rt) and the iterate yc: with a
            pending row p, the step towards (yt, rt) and its first blocking row; at the set's
            solution (no pending row, or a full step to it) its worst wrong-sign row, else the
            most violated row q, else optimal."""
            valid = rows_k >= 0
            ri = jnp.maximum(rows_k, 0)
            sup, seq = up[ri], eq[ri]
            ty = _SET_TOL * jnp.maximum(1.0, jnp.max(jnp.abs(yt), initial=0.0))
            # pending row p: the first multiplier of S that reaches zero blocks (its row leaves)
            blocking = valid & ~seq & (rows_k != p) & ((sup & (yt < 0)) | (~sup & (yt > 0)))
            ratio = jnp.where(blocking, yc / jnp.where(blocking, yc - yt, 1.0), jnp.inf)
            jb = _arg(ratio, jnp.min)
            step = jnp.clip(ratio[jb], 0.0, 1.0)
            partial = (p >= 0) & (step < 1.0)
            wrong = valid & ~seq & ((sup & (yt < -ty)) | (~sup & (yt > ty)))
            any_wrong = jnp.any(wrong)
            jw = _arg(jnp.where(wrong, jnp.abs(yt), -1.0), jnp.max)
            ins = jnp.zeros((m,), bool).at[ri].max(valid)
            viol, tr = _violations(rt, lo, hi, ins)
            q = _arg(viol, jnp.max)
            violated = viol[q] > tr
            optimal = ~partial & ~any_wrong & ~violated
            return _Change(jb, step, partial, any_wrong, jw, q, optimal, violated)

        def body(c):
            Ninv, rows_k, up, yc, x, r, p, yt, xt, rt, dec, bad, it, wphase = c
            jb, step, partial, any_wrong, jw, q, _, violated = dec
            # a finished lane (under vmap it runs on masked) keeps its set, so that (M_SS)⁻¹,
            # its rows and sides need no select (_loop's kept)
            go = cond(c)
            valid = rows_k >= 0
            ri = jnp.maximum(rows_k, 0)
            has_p = p >= 0
            # q's coefficients on the current set: independent (enters), dependent on hard rows
            # of S (a pure dual step first frees one of them), or no free slot
            u, w = _coeffs(B, Ninv, rows_k, q)
            mqq = dM[q]
            gam = mqq - u @ w
            full = jnp.all(valid)
            ok_add = _independent(gam, mqq, full, _GAMMA_TOL)
            free = ~partial
            # warm phase (the set not yet dual feasible, at most _WARM_ADDS times): a violated
            # row enters before any wrong-sign row leaves, as a change of the set (the iterate
            # jumps to the new set's solution; no pending row). A shifted closed-loop warm set
            # one row off has wrong-sign multipliers because that row is missing: one add and
            # one drop instead of dropping most of the set one by one and adding it back. Only
            # a row well independent of the set, and only while the set's hard rows (q counted)
            # leave a direction of x free: a set pushed to a vertex by guesses is where
            # near-dependent rows spoil (M_SS)⁻¹
            n_hard = jnp.sum(valid & hard[ri]) + hard[q]
            wadd = ((wphase > 0) & free & any_wrong & violated & ~full & (n_hard < n)
                    & (gam > _WARM_GAMMA * jnp.abs(mqq)))
            # the one change of this iteration: at the set's solution drop a wrong-sign row or
            # add q; on the way to it (partial step) drop the blocking row
            adding = free & (~any_wrong | wadd) & go
            drop_slot = jnp.where(partial, jb, jw)
            dropping = (partial | (free & any_wrong & ~wadd)) & go
            dependent = adding & ~ok_add & ~full
            # q dependent on hard rows of S (a_q = A_Sᵀw): a pure dual step moves y_S by −σ t w
            # and y_q by σ t (x unchanged) until a row of S leaves; then q enters (pending)
            sig = jnp.where(rt[q] > hi[q], 1.0, -1.0)
            sw = sig * w
            seq = eq[ri]
            tdep = jnp.where(valid & ~seq & (yt * sw > 0), yt / jnp.where(sw != 0, sw, 1.0), jnp.inf)
            jd = _arg(tdep, jnp.min)
            tstar = tdep[jd]
            # at most one drop, then at most one add (both for a dependent q), each a rank-one
            # update of (M_SS)⁻¹; q's coefficients come through the drop (no second product)
            slot = jnp.where(dependent, jd, drop_slot)
            do_drop = dropping | dependent
            Nd, rd, wd = _drop(Ninv, rows_k, slot, w)
            es = jnp.arange(k) == slot
            Nb = jnp.where(do_drop, Nd, Ninv)
            rb = jnp.where(do_drop, rd, rows_k)
            ub = jnp.where(do_drop & es, 0.0, u)
            wb = jnp.where(do_drop, wd, w)
            Na, ra, ok2, _ = _border(Nb, rb, q, ub, wb, mqq, _GAMMA_TOL)
            ydep = jnp.where(jnp.arange(k) == jd, 0.0, yt - tstar * sw)
            ydep = jnp.where(ra == q, sig * tstar, ydep)
            dep_fail = dependent & (~jnp.isfinite(tstar) | ~ok2)
            Ninv = jnp.where(adding, Na, Nb)
            rows_n = jnp.where(adding, ra, rb)
            up = jnp.where(adding, up.at[q].set(rt[q] > hi[q]), up)
            # the iterate: the set's solution, or the partial step towards it
            yp = yc + step * (yt - yc)
            yp = jnp.where(jnp.arange(k) == jb, 0.0, yp)
            new_y = jnp.where(partial, yp, yt)
            new_x = jnp.where(partial, x + step * (xt - x), xt)
            new_r = jnp.where(partial, r + step * (rt - r), rt)
            # a new row keeps its slot's multiplier at 0 until the next step moves it
            new_y = jnp.where(adding, jnp.where(rows_n == q, 0.0, new_y), new_y)
            new_y = jnp.where(dependent, ydep, new_y)
            new_p = jnp.where(adding & ~wadd, q, jnp.where(has_p & ~partial, -1, p))
            # the new set's own solution and the next change
            yt, xt, rt = solve_set(Ninv, rows_n, up)
            # a warm-phase add: the iterate is the new set's solution
            new_y, new_x, new_r = (jnp.where(wadd, a, b)
                                   for a, b in ((yt, new_y), (xt, new_x), (rt, new_r)))
            dec = decide(rows_n, up, new_y, new_p, yt, rt)
            # the warm phase ends at the first dual-feasible set (then Goldfarb–Idnani steps)
            wphase = jnp.where(dec.any_wrong, wphase - wadd, 0)
            return (Ninv, rows_n, up, new_y, new_x, new_r, new_p, yt, xt, rt, dec,
                    bad | (adding & full) | dep_fail, it + 1, wphase)

        return solve_set, decide, body

    solve_set, decide, _ = kernels(consts)

    # the warm set's own solution: when it is optimal (the common case in a closed loop)
    # no lane enters the loop
    y1, x1, r1 = solve_set(N0, rows0, up0)
    p0 = jnp.asarray(-1, jnp.int32)
    d0 = decide(rows0, up0, y1, p0, y1, r1)
    c0 = (N0, rows0, up0, y1, x1, r1, p0, y1, x1, r1, d0,
          over & skip_over, jnp.asarray(0, jnp.int32), jnp.where(d0.any_wrong, _WARM_ADDS, 0))
    Ninv, rows_k, up, _, _, _, _, yc, x, r, dec, bad, it, _ = _loop(
        lambda c, K: kernels(K)[2](c), lambda c, K: cond(c), c0, consts, kept=3)
    done = dec.optimal
    it = it + jnp.where(over & skip_over, 0, 1)   # the warm set's solution counts as one
    # the final set's solution is accepted at the tight KKT test as it is; a lane that fails
    # it gets one step of iterative refinement on the set's KKT system (module docstring of
    # jilmpc.qp.kkt) and is tested again, inside a while loop whose predicate is that need
    # (under vmap no lane pays for it unless one needs it). The step is solved through the
    # same Schur complement: with the stationarity residual r1 = −(Hx + f + A_Sᵀy_S) and the
    # set's r2 = b_S + e_S y_S − A_S x,
    #     M_SS δy = G_S r1 − r2,   δx = H⁻¹ r1 − G_Sᵀ δy,   G_S = A_S H⁻¹ = B_S L⁻¹.
    # Both residuals are needed: x = x_u − G_Sᵀ y loses digits to cancellation when
    # x_u = −H⁻¹f is far larger than x (strongly active rows), and a correction of y alone
    # through G_S would leave H·G_Sᵀ − A_Sᵀ's rounding in the stationarity residual
    reached = done & ~bad

    def accept(x, yk, Ax=None):
        # multipliers within the set margin of the wrong sign are zero (weakly active rows)
        y = scatter(rows_k, yk)
        y = jnp.where(hard & ~eq, jnp.where(up, jnp.maximum(y, 0.0), jnp.minimum(y, 0.0)), y)
        res = kkt.residuals(H, f, A, lo, hi, fac.soft, x, y, Ax=Ax)
        return y, reached & kkt.kkt_ok(res, _TIGHT, _TIGHT)

    def refine(c):
        x, yk, _, _, _ = c
        # the set passes a barrier with the carried x: what depends on the set alone (the
        # gathers of its rows) would be hoisted out of this loop and run where no lane refines
        x, rk = lax.optimization_barrier((x, rows_k))
        vk, rik = rk >= 0, jnp.maximum(rk, 0)
        r1 = -(x @ H.T + f + cols(scatter(rk, yk)))
        r2 = jnp.where(vk, jnp.where(up[rik], bhi[rik], blo[rik]) + e[rik] * yk - r[rik], 0.0)
        Bs, s = B[rik], r1 @ Linv.T                       # G_S r1 = B_S L⁻¹ r1
        dy = Ninv @ jnp.where(vk, s @ Bs.T - r2, 0.0)     # zero on empty slots (Ninv's rows)
        x = x + (s - dy @ Bs) @ Linv                      # H⁻¹ r1 − G_Sᵀ δy
        y, ok = accept(x, yk + dy)
        return x, yk + dy, y, ok, jnp.asarray(False)

    # r is the final set's row values A x, as solve_set computed them with x
    y, ok = accept(x, yc, r)
    x, _, y, ok, _ = lax.while_loop(lambda c: c[4], refine, (x, yc, y, ok, reached & ~ok))
    return x, y, ok, it, over


def _rungs(k_first, k_max, k_wide, m):
    """The capacities a solve climbs (static, increasing): k_first where it is below k_max,
    k_max, and k_wide (the second tier) where given."""
    k = _capacity(k_max, m)
    first = {_capacity(k_first, m)} if k_first is not None else set()
    wide = {_capacity(k_wide, m)} if k_wide is not None else set()
    return tuple(sorted({c for c in first if c < k} | {k} | wide))


@jax.custom_batching.custom_vmap
def _batch_max(j):
    """j itself; under vmap its maximum over the batch, unbatched (through nested vmaps, the
    maximum over all of them): the rung that every lane of a batch solves on, so that the
    rung's ``lax.switch`` stays a branch and is not a select of every rung's solve."""
    return j


@_batch_max.def_vmap
def _batch_max_rule(axis_size, in_batched, j):
    (batched,) = in_batched
    return (_batch_max(jnp.max(j, axis=0)) if batched else j), False


def _broadcast(tree, batched, size):
    """The leaves of ``tree`` not batched (``batched`` False) broadcast to a leading ``size``."""
    return jax.tree.map(
        lambda a, b: a if b else jnp.broadcast_to(a, (size, *jnp.shape(a))), tree, batched)


def _sizes(lanes):
    """The batch of each compaction level: a quarter of the one before (static)."""
    sizes = [lanes]
    while lanes >= _COMPACT_MIN and sizes[-1] // _COMPACT_DIV >= _COMPACT_LOW:
        sizes.append(sizes[-1] // _COMPACT_DIV)
    return sizes


class _Fns(NamedTuple):
    """A lane's loop (:func:`_loop`): body(c, consts) while cond(c, consts); the first
    ``kept`` leaves of the carry tuple are those body returns unchanged where cond is false."""

    body: Callable
    cond: Callable
    kept: int


def _masked(fns, vbody, vcond, K):
    """One masked step of a batch: the unfinished lanes take their change, the rest stay
    (a select of the carry's leaves after the body's first ``fns.kept``, which the body
    keeps itself: a select of (M_SS)⁻¹ is a pass of its own over the batch's largest leaf)."""
    def step(c):
        act = vcond(c, K)
        new = vbody(c, K)
        rest = jax.tree.map(
            lambda a, b: jnp.where(act.reshape(act.shape + (1,) * (a.ndim - act.ndim)), a, b),
            new[fns.kept:], c[fns.kept:])
        return (*new[:fns.kept], *rest)
    return step


def _level(fns, vbody, vcond, c, K, nxt, compact):
    """One level: the batch's masked steps until at most ``nxt`` lanes are unfinished (all
    of them finished when ``nxt`` is None), then ``compact(c, idx)`` with ``idx`` the first
    ``nxt`` lanes of the flattened batch, the unfinished ones first (skipped when none is)."""
    step = _masked(fns, vbody, vcond, K)
    if nxt is None:
        return lax.while_loop(lambda c: jnp.any(vcond(c, K)), step, c)
    c = lax.while_loop(lambda c: jnp.sum(vcond(c, K)) > nxt, step, c)
    act = vcond(c, K).reshape(-1)
    return lax.cond(jnp.any(act), lambda c: compact(c, jnp.argsort(~act, stable=True)[:nxt]),
                    lambda c: c, c)


def _levels(fns, c, K, kb, sizes, j=0):
    """Run a flat batch of sizes[j] lanes (carries c, consts K batched where kb) until at
    most sizes[j + 1] are unfinished, then those gathered (level j + 1), scattered back."""
    kax = tuple(0 if b else None for b in kb)
    vbody = jax.vmap(fns.body, in_axes=(0, kax))
    vcond = jax.vmap(fns.cond, in_axes=(0, kax))

    def compact(c, idx):
        sub = jax.tree.map(lambda a: a[idx], c)
        Ks = tuple(a[idx] if b else a for a, b in zip(K, kb, strict=True))
        sub = _levels(fns, sub, Ks, kb, sizes, j + 1)
        return jax.tree.map(lambda a, b: a.at[idx].set(b), c, sub)

    nxt = sizes[j + 1] if j + 1 < len(sizes) else None
    return _level(fns, vbody, vcond, c, K, nxt, compact)


def _grid_levels(fns, c, K, kb, ko, sets, block):
    """A batch of ``sets`` × ``block`` lanes (a vmap over settings of a vmap over each
    setting's lanes: carries c (sets, block, ...), consts K batched over the lanes where kb
    and over the settings where ko) run as that nested batch, so a setting's consts stay
    shared by its lanes, until at most a quarter of all the lanes are unfinished; those are
    gathered, each with its own consts, into a flat batch (:func:`_levels`), scattered back."""
    iax = tuple(0 if b else None for b in kb)
    oax = tuple(0 if b else None for b in ko)
    vbody = jax.vmap(jax.vmap(fns.body, in_axes=(0, iax)), in_axes=(0, oax))
    vcond = jax.vmap(jax.vmap(fns.cond, in_axes=(0, iax)), in_axes=(0, oax))
    lanes = sets * block
    sizes = _sizes(lanes)

    def lane_consts(a, i, o, idx):
        if i and o:
            return a.reshape(lanes, *a.shape[2:])[idx]
        if o:
            return a[idx // block]
        return a[idx % block] if i else a

    def compact(c, idx):
        flat = jax.tree.map(lambda a: a.reshape(lanes, *a.shape[2:]), c)
        sub = jax.tree.map(lambda a: a[idx], flat)
        Ks = tuple(lane_consts(a, i, o, idx) for a, i, o in zip(K, kb, ko, strict=True))
        kf = tuple(i or o for i, o in zip(kb, ko, strict=True))
        sub = _levels(fns, sub, Ks, kf, sizes, 1)
        flat = jax.tree.map(lambda a, b: a.at[idx].set(b), flat, sub)
        return jax.tree.map(lambda a: a.reshape(sets, block, *a.shape[1:]), flat)

    return _level(fns, vbody, vcond, c, K, sizes[1] if len(sizes) > 1 else None, compact)


def _loop(body_fn, cond_fn, c0, consts, kept=0):
    """``lax.while_loop`` of one lane's working-set changes (body_fn(c, consts) while
    cond_fn(c, consts)) from its carry c0 (a tuple), with a batching rule that compacts;
    body_fn returns the first ``kept`` leaves of the carry unchanged where cond_fn is false
    (under vmap they are not selected back).

    Under vmap a plain while loop runs every lane at every iteration until the slowest is
    done, and in a closed loop most lanes make no change or one (ch4-example1: the mean lane
    2.0 iterations, 0.62 of the slowest of 128). Here the batch of all the lanes runs
    until at most a quarter of them are unfinished; those are gathered (carries and their
    own consts) into a batch of a quarter the size, which runs the same way, down to
    ``_COMPACT_LOW`` lanes, and each level's results are scattered back (:func:`_levels`).
    The lanes' answers are those of the plain loop (each lane's iterations are the same; its
    arithmetic may differ in the last bits where XLA tiles a product of another batch size
    differently). A batch below ``_COMPACT_MIN`` lanes (a grid's inner vmap over one
    setting's realisations) compacts only under a vmap around it (the grid's settings),
    across all the settings' lanes (:func:`_grid_levels`)."""

    fns = _Fns(body_fn, cond_fn, kept)

    @jax.custom_batching.custom_vmap
    def run(c0, consts):
        return lax.while_loop(lambda c: cond_fn(c, consts), lambda c: body_fn(c, consts), c0)

    @run.def_vmap
    def rule(axis_size, in_batched, c0, consts):
        cb, kb = in_batched
        c0, kb = _broadcast(c0, cb, axis_size), tuple(kb)
        if axis_size >= _COMPACT_MIN:
            c = _levels(fns, c0, consts, kb, _sizes(axis_size))
        else:
            c = _block(fns, kb, axis_size)(c0, consts)
        return c, jax.tree.map(lambda _: True, c)

    return run(c0, consts)


def _block(fns, kb, block):
    """The loop of one small batch of ``block`` lanes (consts batched where kb): a masked
    while loop; under a vmap over such batches (settings), :func:`_grid_levels`."""

    @jax.custom_batching.custom_vmap
    def run(c, K):
        return _levels(fns, c, K, kb, [block])

    @run.def_vmap
    def rule(sets, in_batched, c, K):
        cb, ko = in_batched
        c = _grid_levels(fns, _broadcast(c, cb, sets), K, kb, tuple(ko), sets, block)
        return c, jax.tree.map(lambda _: True, c)

    return run
