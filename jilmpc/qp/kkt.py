"""KKT residuals, the fixed-size masked KKT solve, and the active-set polish.

The KKT conditions of  min ½xᵀHx + fᵀx  s.t. lo ≤ A x ≤ hi  (soft rows: penalty
½·w·dist(A x, [lo, hi])²) with the sign convention y > 0 at an upper bound are

    H x + f + Aᵀ y = 0,
    hard row i:  lo_i ≤ a_iᵀx ≤ hi_i,  y_i ≥ 0 ⟂ hi_i − a_iᵀx,  −y_i ≥ 0 ⟂ a_iᵀx − lo_i,
    soft row i:  y_i = w_i (a_iᵀx − Π_[lo_i, hi_i](a_iᵀx)).

On an active set S (row i at bound b_i) they are the linear system

    [ H     A_Sᵀ ] [x  ]   [ −f  ]
    [ A_S  −E_S  ] [y_S] = [ b_S ],     E = diag(1/w) (0 on hard rows),  y_i = 0 off S,

which :func:`masked_kkt_solve` solves with a fixed size (inactive rows masked) by a
regularised, reduced Cholesky factorisation plus iterative refinement.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from .types import NON_CONVEX, NONFINITE, SOLVED

_BIG = 1e300
RHO0, GROW, RMAX = 1e3, 100.0, 1e8
CURVATURE_RTOL = 1e-8   # traced convexity test: P + 1e-8·max|P_ij|·I must factorise




def _finite_or(v, fill):
    return jnp.where(jnp.isfinite(v), v, fill)


def data_status(P, A, soft):
    """Status of the (H, A, soft) part of a QP, found once per :func:`jilmpc.qp.prepare`.

    NONFINITE if P or A hold NaN/inf or soft holds NaN; NON_CONVEX if a soft weight
    is negative or P has negative curvature beyond ``CURVATURE_RTOL`` relative to its largest
    entry (the Cholesky factorisation of P + CURVATURE_RTOL·max|P_ij|·I fails; P may be the
    scaled D H D, which has the inertia of H); else SOLVED (0). int32, traceable.
    """
    P, A, soft = (lax.stop_gradient(v) for v in (P, A, soft))
    finite = jnp.all(jnp.isfinite(P)) & jnp.all(jnp.isfinite(A)) & ~jnp.any(jnp.isnan(soft))
    Pc = jnp.where(finite, P, 0.0)
    scale = jnp.maximum(jnp.max(jnp.abs(Pc), initial=0.0), 1e-150)   # H = 0 is convex
    n = P.shape[0]
    L = jnp.linalg.cholesky(Pc + CURVATURE_RTOL * scale * jnp.eye(n, dtype=P.dtype))
    convex = jnp.all(jnp.isfinite(L)) & ~jnp.any(soft < 0)
    return jnp.where(finite, jnp.where(convex, SOLVED, NON_CONVEX), NONFINITE).astype(jnp.int32)


def residuals(H, f, A, lo, hi, soft, x, y, *, Ax=None):
    """Unscaled KKT residuals (primal, dual, complementarity) and their scales.

    ``y=None`` stands for zero multipliers (no products with A then), ``Ax`` for the row
    values A x when they are at hand.

    Returns (prim, dual, comp, prim_scale, dual_scale): ‖·‖∞ norms, where
    prim is the hard-row bound violation, dual = ‖Hx + f + Aᵀy‖∞, comp the larger of
    |y_i|·(distance of a_iᵀx to the bound y_i claims) on hard rows and
    |y_i − w_i·(a_iᵀx − Π(a_iᵀx))| / max(1, w_i / max(1, dual_scale)) on soft rows.

    prim_scale = max(‖Ax‖∞, ‖Π(Ax)‖∞ on hard rows); dual_scale = max(‖Hx‖∞, ‖|A|ᵀ|y|‖∞,
    ‖f‖∞). The componentwise |A|ᵀ|y|: a float64 sum is exact to about 1e-16 times the sum
    of its terms' magnitudes, not of its result, and with large multipliers that cancel in
    Aᵀy (a strongly active set, |y| ≈ 1e5 against ‖Aᵀy‖ ≈ 5) no x, y meets a 1e-12 test
    relative to ‖Aᵀy‖∞. (Not |H||x|: an iterate running off along a null direction of H
    would then pass as converged.)

    The soft rows' divisor: the rounding of a_iᵀx reaches y_i − w_i(a_iᵀx − Π) multiplied
    by w_i, so with a large weight (w = 1e4 on |a_iᵀx| ≈ 40) the unscaled residual cannot
    meet a 1e-12 relative test in float64 either. Divided by it, the test of :func:`kkt_ok`
    on a heavy soft row reads |a_iᵀx − Π − y_i/w_i| ≲ tol_p + tol_d: the soft row held to
    the primal tolerance of a hard row, in the primal's units.

    Example:
        >>> H, f, A = jnp.eye(2), jnp.array([1.0, -1.0]), jnp.ones((1, 2))
        >>> lo, hi, soft = jnp.array([0.0]), jnp.array([0.0]), jnp.array([jnp.inf])
        >>> sol = jl.qp.solve(H, f, A, lo, hi)
        >>> [round(float(r), 6) for r in residuals(H, f, A, lo, hi, soft, sol.x, sol.y)]
        [0.0, 0.0, 0.0, 0.0, 1.0]
    """
    Ax = x @ A.T if Ax is None else Ax   # row form: lanes-major under vmap (qp.dual)
    hard = ~jnp.isfinite(soft)
    viol = jnp.maximum(jnp.maximum(Ax - hi, lo - Ax), 0.0)
    prim = jnp.max(jnp.where(hard, viol, 0.0), initial=0.0)
    Hx = x @ H.T
    zero = y is None
    y = jnp.zeros_like(Ax) if zero else y
    dual = jnp.max(jnp.abs(Hx + f if zero else Hx + f + y @ A), initial=0.0)
    yp = jnp.maximum(y, 0.0)
    yn = jnp.minimum(y, 0.0)
    gap_hi = jnp.where(jnp.isfinite(hi), jnp.abs(hi - Ax), _BIG)
    gap_lo = jnp.where(jnp.isfinite(lo), jnp.abs(Ax - lo), _BIG)
    c_hard = jnp.where(yp > 0, yp * gap_hi, 0.0) + jnp.where(yn < 0, -yn * gap_lo, 0.0)
    proj = jnp.clip(Ax, lo, hi)
    w = _finite_or(soft, 0.0)
    prim_scale = jnp.maximum(jnp.max(jnp.abs(Ax), initial=0.0),
                             jnp.max(jnp.where(hard, jnp.abs(proj), 0.0), initial=0.0))
    ay = 0.0 if zero else jnp.max(jnp.abs(y) @ jnp.abs(A), initial=0.0)
    dual_scale = jnp.maximum(jnp.maximum(jnp.max(jnp.abs(Hx), initial=0.0), ay),
                             jnp.max(jnp.abs(f), initial=0.0))
    c_soft = jnp.abs(y - w * (Ax - proj)) / jnp.maximum(1.0, w / jnp.maximum(1.0, dual_scale))
    comp = jnp.max(jnp.where(hard, c_hard, c_soft), initial=0.0)
    return prim, dual, comp, prim_scale, dual_scale


def kkt_ok(res, eps_abs, eps_rel):
    """Whether residuals from :func:`residuals` meet the OSQP-style tolerance."""
    prim, dual, comp, ps, ds = res
    tol_p = eps_abs + eps_rel * ps
    tol_d = eps_abs + eps_rel * ds
    ok = (prim <= tol_p) & (dual <= tol_d) & (comp <= tol_d + tol_p * jnp.maximum(1.0, ds))
    return ok & jnp.isfinite(prim) & jnp.isfinite(dual) & jnp.isfinite(comp)


def rows_ok(A, lo, hi, soft, x, eps_abs, eps_rel):
    """Row-wise primal test: each hard row's bound violation is at most
    eps_abs + eps_rel·max(|a_iᵀx|, |its finite bounds|, ‖a_i‖∞‖x‖∞).

    Unlike the ∞-norm test of :func:`kkt_ok` (one scale for all rows), it does not change
    when a row and its bounds are multiplied by a constant, so a row scaled by 1e-6 next to
    one scaled by 1e6 is held to its own size. Scalar bool, traceable.
    """
    Ax = A @ x
    hard = ~jnp.isfinite(soft)
    viol = jnp.maximum(jnp.maximum(Ax - hi, lo - Ax), 0.0)
    size = jnp.maximum(jnp.maximum(jnp.abs(Ax), jnp.max(jnp.abs(A), axis=1, initial=0.0)
                                   * jnp.max(jnp.abs(x), initial=0.0)),
                       jnp.maximum(jnp.abs(_finite_or(lo, 0.0)), jnp.abs(_finite_or(hi, 0.0))))
    return jnp.all(jnp.where(hard, viol <= eps_abs + eps_rel * size, True))


def masked_kkt_solve(P, A, e, act, rx, ry, *, sigma, delta, n_refine, x0=None, y0=None):
    """Solve ``[[P, A_Sᵀ], [A_S, −E_S]] [x; y_S] = [rx; ry_S]`` with y = 0 off S.

    Fixed size: ``act`` (m,) bool masks S. Factorises the regularised reduced matrix
    M = P + σI + Aᵀ diag(act/(e + δ)) A once and refines ``n_refine`` times against
    the unregularised system (converges to a solution when it is singular). The
    refinement is a proximal-point iteration, so started from a guess (x0, y0) it ends
    at a solution near y0: with dependent active rows (y not unique) it keeps the
    signs of a valid guess instead of the min-norm y. Returns (x, y), y zero off S.
    """
    n = P.shape[0]
    inv = jnp.where(act, 1.0 / (e + delta), 0.0)
    M = P + sigma * jnp.eye(n, dtype=P.dtype) + (A.T * inv[None, :]) @ A
    L = jnp.linalg.cholesky(M)

    def reg_solve(bx, by):
        by = jnp.where(act, by, 0.0)
        dx = jax.scipy.linalg.cho_solve((L, True), bx + A.T @ (inv * by))
        dy = inv * (A @ dx - by)
        return dx, dy

    def true_apply(x, y):
        return P @ x + A.T @ y, jnp.where(act, A @ x - e * y, 0.0)

    def body(_, xy):
        x, y = xy
        kx, ky = true_apply(x, y)
        dx, dy = reg_solve(rx - kx, ry - ky)
        return x + dx, y + dy

    if x0 is None:
        return lax.fori_loop(0, n_refine, body, reg_solve(rx, ry))
    # from a guess the first pass is a refinement step too: one traced solve
    return lax.fori_loop(0, n_refine + 1, body, (x0, jnp.where(act, y0, 0.0)))


def active_set(A, lo, hi, x, y, c=1.0):
    """Primal–dual active-set guess: (at_upper, at_lower) masks (m,) bool."""
    Ax = A @ x
    up = (y + c * (Ax - hi)) > 0
    low = (y + c * (Ax - lo)) < 0
    return up, low & ~up


def polish(P, q, A, lo, hi, e, x, y, *, settings, rounds=8):
    """Active-set polish: exact KKT solves on a primal–dual active-set sequence.

    The first set is OSQP's rule from (x, y) (row i at its upper bound if
    y_i + (a_iᵀx − hi_i) > 0, at its lower bound if y_i + (a_iᵀx − lo_i) < 0); each solve
    is :func:`masked_kkt_solve` (fixed size, iterative refinement). While the tight KKT
    test fails, the same rule is re-applied to the polished pair (the primal–dual
    active-set / semismooth-Newton step of Hintermüller, Ito & Kunisch 2002: rows with
    wrong-sign multipliers leave, violated rows enter), at most ``rounds`` times; a
    repeated set drops its worst wrong-sign row instead (degenerate, dependent rows).
    The pair with the smallest KKT residual is returned. Returns (x, y, ok) with ``ok``
    the tight test (relative 1e-12) on the given (scaled) data.
    """
    sg = lax.stop_gradient
    hard = e == 0
    eqr = lo == hi
    soft_w = jnp.where(e > 0, 1.0 / jnp.where(e > 0, e, 1.0), jnp.inf)

    def solve(up, low, xg, yg):
        b = jnp.where(up, _finite_or(hi, 0.0), jnp.where(low, _finite_or(lo, 0.0), 0.0))
        return masked_kkt_solve(P, A, e, up | low, -q, b, sigma=settings.polish_sigma,
                                delta=settings.polish_delta, n_refine=settings.refine_iter,
                                x0=xg, y0=yg)

    def judge(xe, ye):
        res = residuals(P, q, A, lo, hi, soft_w, xe, ye)
        mer = jnp.maximum(jnp.maximum(res[0], res[1]), res[2])
        mer = jnp.where(jnp.isfinite(mer), mer, jnp.inf)
        return kkt_ok(res, 1e-12, 1e-12) & rows_ok(A, lo, hi, soft_w, xe, 1e-12, 1e-12), mer

    def next_set(up, low, xe, ye):
        nu, nl = active_set(A, lo, hi, xe, ye)
        nu, nl = sg(nu), sg(nl)
        same = jnp.all(nu == up) & jnp.all(nl == low)
        # PDAS fixed point but not optimal: drop the worst wrong-sign row (degenerate set)
        tol = 1e-12 * jnp.maximum(1.0, jnp.max(jnp.abs(ye), initial=0.0))
        wrong = hard & ~eqr & ((up & (ye < -tol)) | (low & (ye > tol)))
        worst = jnp.argmax(jnp.where(wrong, jnp.abs(ye), -1.0)) if ye.shape[0] else 0   # m = 0
        drop = (jnp.arange(ye.shape[0]) == worst) & jnp.any(wrong)
        nu = jnp.where(same, up & ~drop, nu)
        nl = jnp.where(same, low & ~drop, nl)
        stuck = same & ~jnp.any(wrong)
        return nu, nl, stuck

    def body(c):
        # round 0 solves on the first set from (x, y); each later round on the next set.
        # One solve in the loop, not a first one before it: the KKT factorisation and its
        # refinement are traced (and compiled) once.
        up, low, xe, ye, ok, mer, bx, by, bm, stuck, k = c
        first = k == 0
        nu, nl, nstuck = next_set(up, low, xe, ye)
        up, low = jnp.where(first, up, nu), jnp.where(first, low, nl)
        stuck = ~first & nstuck
        xn, yn = solve(up, low, xe, ye)
        okn, mern = judge(xn, yn)
        better = first | okn | (mern < bm)
        bx = jnp.where(better & ~ok, xn, bx)
        by = jnp.where(better & ~ok, yn, by)
        bm = jnp.where(better & ~ok, mern, bm)
        return up, low, xn, yn, ok | okn, mern, bx, by, bm, stuck, k + 1

    up, low = sg(active_set(A, lo, hi, x, y))
    xs, ys = sg(x), sg(y)
    inf = jnp.asarray(jnp.inf, q.dtype)
    c0 = (up, low, xs, ys, jnp.asarray(False), inf, xs, ys, inf, jnp.asarray(False),
          jnp.asarray(0, jnp.int32))
    if settings.unroll:   # reverse-differentiable: fixed trip count, guarded body
        def guarded(_, c):
            new = body(c)
            run = ~c[4] & ~c[9]
            return jax.tree.map(lambda a, b: jnp.where(run, a, b), new, c)
        c = lax.fori_loop(0, rounds + 1, guarded, c0)
    else:
        c = lax.while_loop(lambda c: ~c[4] & ~c[9] & (c[10] <= rounds), body, c0)
    return c[6], c[7], c[4]
