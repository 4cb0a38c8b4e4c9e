"""Dense OSQP-style ADMM with Ruiz scaling and a fixed ladder of cached factorisations.

Step-size strategy: :func:`prepare_admm` inverts P̄ + σI + ρ_k ĀᵀĀ (Gauss–Jordan,
:func:`spd_inverse`; the explicit inverse makes each x-update one matrix–vector product)
for a fixed ladder ρ_k = ρ·r^k, k = −K//2..K//2 (``QPSettings.rho``, ``n_rho``,
``rho_ratio``). Every ``check_every`` iterations ADMM picks the rung nearest to OSQP's
estimate ρ·sqrt((‖r_p‖/scale_p)/(‖r_d‖/scale_d)); nothing is refactorised at solve
time, so one :func:`prepare` serves every right-hand side. The first block runs on the
middle rung, known when tracing (one product per iteration); later blocks, whose rung is
per problem under vmap, multiply by every rung and select. Rows past a shrinking
horizon (lo = −inf, hi = +inf) need no special ρ: their multiplier stays 0.
After ADMM reaches a moderate tolerance (or at once from the warm start, with
``polish_after=0``), :func:`jilmpc.qp.kkt.polish` solves the active set's KKT system
exactly; if that fails ADMM continues with a tighter tolerance (``polish_rounds`` rounds).
Infeasibility: OSQP's tests on δy and δx at every check (:func:`_certificates`); when the
budget is spent without a verdict, the multipliers and their last step are each tried as a
Farkas certificate after projection onto null(A_Sᵀ) (:func:`_farkas`), since on some
infeasible LPs δy cycles instead of settling.

Iteration (scaled problem, reduced KKT form of OSQP):
    x̃ = (P̄ + σI + ρĀᵀĀ)⁻¹(σx − q̄ + Āᵀ(ρz − y)),  z̃ = Āx̃,
    x ← αx̃ + (1−α)x,  v = αz̃ + (1−α)z + y/ρ,  z ← prox_g(v),  y ← ρ(v − z),
with prox_g the projection onto [l̄, ū] on hard rows and, on soft rows,
Π(v) + (v − Π(v))·ρ/(ρ + w̄) (the prox of ½w̄·dist²).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from . import kkt
from .ipm import ipm
from .types import DUAL_INFEASIBLE, MAX_ITER, PRIMAL_INFEASIBLE, SOLVED

_MIN_SCALE, _MAX_SCALE = 1e-4, 1e4


def _limit(v):
    return jnp.where(v < _MIN_SCALE, 1.0, jnp.minimum(v, _MAX_SCALE))


def ruiz(H, A, iters):
    H, A = lax.stop_gradient(H), lax.stop_gradient(A)
    return _ruiz(H, A, iters)


def _ruiz(H, A, iters):
    """OSQP's modified Ruiz equilibration of [[H, Aᵀ], [A, 0]] plus cost scaling.

    Returns (D, E, c, P̄ = c·DHD, Ā = EAD). Depends on H and A only. Rows whose largest
    entry is below the passes' lower limit (1e-4, which the passes treat as zero) but not
    zero are first divided by it: otherwise a row scaled by 1e-6 stays at 1e-6.
    """
    n = H.shape[0]
    rmax = jnp.max(jnp.abs(A), axis=1, initial=0.0)
    e0 = jnp.where((rmax > 0) & (rmax < _MIN_SCALE), 1.0 / jnp.where(rmax > 0, rmax, 1.0), 1.0)
    A = A * e0[:, None]

    def body(_, st):
        D, E, c, P, As = st
        colP = jnp.max(jnp.abs(P), axis=0)
        colA = jnp.max(jnp.abs(As), axis=0, initial=0.0)
        d = 1.0 / jnp.sqrt(_limit(jnp.maximum(colP, colA)))
        e = 1.0 / jnp.sqrt(_limit(jnp.max(jnp.abs(As), axis=1, initial=0.0)))
        P = P * d[:, None] * d[None, :]
        As = As * e[:, None] * d[None, :]
        gamma = 1.0 / _limit(jnp.mean(jnp.max(jnp.abs(P), axis=0)))
        return D * d, E * e, c * gamma, P * gamma, As

    st = (jnp.ones(n, H.dtype), e0, jnp.asarray(1.0, H.dtype), H, A)
    D, E, c, P, As = lax.fori_loop(0, iters, body, st)
    return D, E, c, P, As


def spd_inverse(M):
    """Inverse of an SPD (n, n) matrix by Gauss–Jordan sweeps (no pivoting needed).

    Plain JAX (n rank-1 updates): vmaps into batched elementwise work, and avoids the
    matrix-right-hand-side triangular solve of cho_solve(L, I), which took 15-100 ms at
    n = 50 on the shared 2-core CPU. Error ~ eps·cond(M).
    """
    def sweep(k, B):
        p = B[k, k]
        row, col = B[k, :], B[:, k]
        B = B - jnp.outer(col, row) / p
        B = B.at[k, :].set(row / p).at[:, k].set(col / p)
        return B.at[k, k].set(-1.0 / p)

    return -lax.fori_loop(0, M.shape[0], sweep, M)


def prepare_admm(H, A, soft, settings):
    """Scale, then factorise the ADMM matrix for every rung of the ρ ladder."""
    n = H.shape[0]
    D, E, c, _, _ = ruiz(H, A, settings.scaling)
    P = c * (H * D[:, None] * D[None, :])       # differentiable in H, A (unrolled mode)
    As = A * E[:, None] * D[None, :]
    ws = c * soft / (E * E)
    K = settings.n_rho
    ks = jnp.arange(K, dtype=H.dtype) - (K // 2)
    rhos = settings.rho * settings.rho_ratio ** ks
    AtA = As.T @ As
    eye = jnp.eye(n, dtype=H.dtype)
    Kinv = jax.vmap(lambda r: spd_inverse(P + settings.sigma * eye + r * AtA))(rhos)
    return D, E, c, P, As, ws, Kinv, rhos


def _prox(v, l, u, rho, w):
    p = jnp.clip(v, l, u)
    return p + (v - p) * (rho / (rho + w))


def _admm_step(P, q, As, l, u, w, Kinv, k, rho, sigma, alpha, x, z, y):
    rhs = sigma * x - q + As.T @ (rho * z - y)
    if isinstance(k, int):   # rung known when tracing (the first block): one product
        xt = Kinv[k] @ rhs
    else:
        # every rung's product, then the lane's rung: one GEMM when vmapped over right-hand
        # sides with a shared preparation (instead of a per-lane gather of an n×n matrix)
        xt = (Kinv @ rhs)[k]
    zt = As @ xt
    xn = alpha * xt + (1.0 - alpha) * x
    zr = alpha * zt + (1.0 - alpha) * z
    v = zr + y / rho
    zn = _prox(v, l, u, rho, w)
    yn = rho * (v - zn)
    return xn, zn, yn


def _admm_residuals(pp, q, x, z, y):
    """Unscaled ADMM residuals: (prim, dual, prim_scale, dual_scale)."""
    D, E, c, P, As = pp.D, pp.E, pp.c, pp.P, pp.As
    Ax = As @ x
    prim = jnp.max(jnp.abs(Ax - z) / E, initial=0.0)
    ps = jnp.maximum(jnp.max(jnp.abs(Ax) / E, initial=0.0), jnp.max(jnp.abs(z) / E, initial=0.0))
    Px = P @ x
    Aty = As.T @ y
    dual = jnp.max(jnp.abs(Px + q + Aty) / D) / c
    ds = jnp.maximum(jnp.maximum(jnp.max(jnp.abs(Px) / D), jnp.max(jnp.abs(Aty) / D)),
                     jnp.max(jnp.abs(q) / D)) / c
    return prim, dual, ps, ds


def _on_bounds(hard, l, u, y):
    """A candidate certificate y restricted to the hard rows and each row's finite side."""
    y = jnp.where(hard, y, 0.0)
    y = jnp.where((y > 0) & ~jnp.isfinite(u), 0.0, y)
    return jnp.where((y < 0) & ~jnp.isfinite(l), 0.0, y)


def _support_terms(l, u, y):
    """The terms u_i y_i⁺ + l_i y_i⁻ of y's support function (y on finite sides only)."""
    return (jnp.where(y > 0, kkt._finite_or(u, 0.0) * y, 0.0)
            + jnp.where(y < 0, kkt._finite_or(l, 0.0) * y, 0.0))


def _certificates(pp, q, l, u, dx, dy, s):
    """OSQP's primal (from δy) and dual (from δx) infeasibility tests."""
    D, E, c, P, As = pp.D, pp.E, pp.c, pp.P, pp.As
    dy = _on_bounds(~jnp.isfinite(pp.ws), l, u, dy)
    ny = jnp.max(jnp.abs(E * dy), initial=0.0)
    support = jnp.sum(_support_terms(l, u, dy))
    pinf = ((ny > 1e-30) & (jnp.max(jnp.abs(As.T @ dy) / D) <= s.eps_pinf * ny)
            & (support <= -s.eps_pinf * ny))
    nx = jnp.max(jnp.abs(D * dx))
    Adx = (As @ dx) / E
    tol = s.eps_dinf * nx
    cone = jnp.all(jnp.where(jnp.isfinite(u), Adx <= tol, True)
                   & jnp.where(jnp.isfinite(l), Adx >= -tol, True))
    dinf = ((nx > 1e-30) & (jnp.max(jnp.abs(P @ dx) / D) <= s.eps_dinf * c * nx)
            & (q @ dx <= -s.eps_dinf * c * nx) & cone)
    return pinf, dinf


def _farkas(As, l, u, hard, y):
    """Whether y, projected onto null(Asᵀ) within its own support, proves the scaled
    problem's hard rows l ≤ As x ≤ u infeasible (Farkas' lemma); traced, no LAPACK.

    ADMM's OSQP test (:func:`_certificates`) reads the certificate off δy, which on some
    infeasible LPs cycles (period ~100 iterations) instead of settling, so that test never
    fires. Here a candidate y (the diverging multipliers, or δy) is restricted to the hard
    rows and the finite side of each bound, then y' = y − A_S w with w the least-squares
    solution of A_Sᵀ A_S w = A_Sᵀ y (conjugate gradients, two passes, S = y's support).
    Accepted when y' keeps to finite bounds on S, ‖Asᵀy'‖∞ ≤ 1e-12·‖|As|ᵀ|y'|‖∞ and its
    support Σ u_i y'_i⁺ + l_i y'_i⁻ ≤ −1e-6·Σ|b_i y'_i|. Then every feasible x would have
    ‖x‖₁ ≥ 1e6·Σ|b_i y'_i| / ‖|As|ᵀ|y'|‖∞ (≈ 10⁶ times the scale the bounds give x), since
    support(y') ≥ y'ᵀAs x = (Asᵀy')ᵀx: no x within that radius is feasible.
    """
    y = _on_bounds(hard, l, u, y)
    S = y != 0
    Am = jnp.where(S[:, None], As, 0.0)
    reg = 1e-14 * jnp.maximum(jnp.sum(Am * Am), 1e-300)   # A_S may be rank-deficient

    def cg(b):   # (A_SᵀA_S + reg I) w = b, n steps
        def body(_, c):
            w, r, p, rr = c
            Ap = Am.T @ (Am @ p) + reg * p
            pAp = p @ Ap
            a = rr / jnp.where(pAp > 0, pAp, 1.0)
            w, r = w + a * p, r - a * Ap
            rn = r @ r
            return w, r, r + (rn / jnp.where(rr > 0, rr, 1.0)) * p, rn
        return lax.fori_loop(0, As.shape[1], body, (jnp.zeros_like(b), b, b, b @ b))[0]

    yp = y
    for _ in range(2):   # the second pass removes the first's rounding
        yp = yp - Am @ cg(Am.T @ yp)
    terms = _support_terms(l, u, yp)
    # y' is zero off S by construction; the projection may still flip a sign onto an
    # infinite side
    valid = jnp.all(jnp.where(yp > 0, jnp.isfinite(u), True)
                    & jnp.where(yp < 0, jnp.isfinite(l), True))
    scale = jnp.max(jnp.abs(As).T @ jnp.abs(yp), initial=0.0)
    return (valid & (scale > 0) & (jnp.max(jnp.abs(As.T @ yp), initial=0.0) <= 1e-12 * scale)
            & (jnp.sum(terms) <= -1e-6 * jnp.sum(jnp.abs(terms))))


def admm_solve(pp, f, lo, hi, x0, y0):
    """Solve with a :class:`~jilmpc.qp.types.Prepared` (ADMM kind). Returns a dict."""
    s = pp.settings
    D, E, c, P, As, ws = pp.D, pp.E, pp.c, pp.P, pp.As, pp.ws
    D, E, c = (lax.stop_gradient(v) for v in (D, E, c))   # solution is scale-free
    ws = c * pp.soft / (E * E)    # = pp.ws, differentiable in soft (unrolled mode)
    q = c * D * f
    l, u = E * lo, E * hi
    e = jnp.where(jnp.isfinite(ws), 1.0 / ws, 0.0)
    K = s.n_rho
    mid = K // 2
    x = x0 / D
    y = c * y0 / E
    z = As @ x
    z = _prox(z + y / pp.rhos[mid], l, u, pp.rhos[mid], ws)

    def step(k, x, z, y):
        return _admm_step(P, q, As, l, u, ws, pp.Kinv, k, pp.rhos[k], s.sigma, s.alpha, x, z, y)

    def unscale(x, y):
        return D * x, E * y / c

    def full_res(xs, ys):
        xo, yo = unscale(xs, ys)
        return kkt.residuals(pp.H, f, pp.A, lo, hi, pp.soft, xo, yo)

    def solved(res, xs):   # the ∞-norm KKT test and the row-wise primal test
        return (kkt.kkt_ok(res, s.eps_abs, s.eps_rel)
                & kkt.rows_ok(pp.A, lo, hi, pp.soft, D * xs, s.eps_abs, s.eps_rel))

    def merit(res):
        prim, dual, comp, _, _ = res
        m_ = jnp.maximum(jnp.maximum(prim, dual), comp)
        return jnp.where(jnp.isfinite(m_), m_, jnp.inf)

    def do_polish(x, y, fixed=False):
        xp, yp, _ = kkt.polish(P, q, As, l, u, e, x, y, settings=s)
        return xp, yp

    ce = max(1, min(s.check_every, s.max_iter))   # iterations per check
    n_blocks = max(1, -(-s.max_iter // ce))

    def block(k, x, z, y):
        def body(_, st):
            x, z, y, _, _ = st
            xn, zn, yn = step(k, x, z, y)
            return xn, zn, yn, xn - x, yn - y
        zero = (jnp.zeros_like(x), jnp.zeros_like(y))
        return lax.fori_loop(0, ce, body, (x, z, y) + zero)

    first = max(0, -(-s.polish_after // ce))   # 0: polish the warm start before any ADMM

    def inner_cond(st):
        limit = jnp.where(st["round"] == 0, min(first, n_blocks), n_blocks)
        return (~st["stop"]) & (~st["done"]) & (st["blocks"] < limit)

    def inner_body(st):
        x, z, y, dx, dy = block(st["rung"], st["x"], st["z"], st["y"])
        prim, dual, ps, ds = _admm_residuals(pp, q, x, z, y)
        tol = st["tol"]
        conv = (prim <= tol + tol * ps) & (dual <= tol + tol * ds)
        pinf, dinf = _certificates(pp, q, l, u, dx, dy, s)
        ratio = jnp.sqrt((prim / jnp.maximum(ps, 1e-30) + 1e-30)
                         / (dual / jnp.maximum(ds, 1e-30) + 1e-30))
        rho_est = pp.rhos[st["rung"]] * ratio
        k_new = jnp.round(jnp.log(rho_est / s.rho) / jnp.log(s.rho_ratio)) + mid
        k_new = jnp.where(jnp.isfinite(k_new), k_new, st["rung"])
        k_new = jnp.clip(k_new, 0, K - 1).astype(jnp.int32)
        finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(y))
        infeas = jnp.where(pinf, PRIMAL_INFEASIBLE, jnp.where(dinf, DUAL_INFEASIBLE, -1))
        return dict(st, x=x, z=z, y=y, dx=dx, dy=dy, rung=k_new, blocks=st["blocks"] + 1,
                    stop=conv | pinf | dinf | ~finite, conv=conv, infeas=infeas.astype(jnp.int32))

    if s.unroll:
        st = dict(x=x, z=z, y=y, dx=jnp.zeros_like(x), dy=jnp.zeros_like(y),
                  rung=jnp.asarray(mid, jnp.int32), blocks=jnp.asarray(0, jnp.int32),
                  stop=jnp.asarray(False), conv=jnp.asarray(False),
                  infeas=jnp.asarray(-1, jnp.int32), tol=jnp.asarray(0.0, f.dtype))
        st = lax.fori_loop(0, n_blocks, lambda _, st: inner_body(st), st)
        x, y = st["x"], st["y"]
        if s.polish:
            x, y = do_polish(x, y)
        res = full_res(x, y)
        status = jnp.where(solved(res, x), SOLVED, MAX_ITER)
        xo, yo = unscale(x, y)
        return dict(x=xo, y=yo, status=status.astype(jnp.int32),
                    iterations=jnp.asarray(n_blocks * ce, jnp.int32), res=res)

    def outer_cond(st):   # round 0 always runs (polish_after = 0: it only polishes the warm start)
        return ((~st["done"]) & (st["round"] < s.polish_rounds)
                & ((st["round"] == 0) | (st["blocks"] < n_blocks)))

    def outer_body(st):
        tol = jnp.maximum(s.admm_eps * 0.01 ** st["round"].astype(f.dtype),
                          min(s.eps_abs, s.eps_rel))
        st = lax.while_loop(inner_cond, inner_body, dict(st, tol=tol, stop=jnp.asarray(False)))
        infeasible = st["infeas"] >= 0
        res_a = full_res(st["x"], st["y"])
        ok_a = solved(res_a, st["x"])
        best_x, best_y, best_m = st["bx"], st["by"], st["bm"]
        m_a = merit(res_a)
        take = m_a < best_m
        best_x = jnp.where(take, st["x"], best_x)
        best_y = jnp.where(take, st["y"], best_y)
        best_m = jnp.where(take, m_a, best_m)
        ok = ok_a
        if s.polish:
            use_ipm = ~infeasible & (st["round"] == 0) & (s.ipm_iter > 0)

            def stage_body(c):
                k = c[0]
                # stage 0 polishes ADMM's point; stage 1 runs the IPM first
                xi, yi = ipm(P, q, As, l, u, ws, st["x"], max_iter=s.ipm_iter,
                             active=(k == 1) & ~c[4] & use_ipm)
                xs_ = jnp.where(k == 1, xi, st["x"])
                ys_ = jnp.where(k == 1, yi, st["y"])
                xp, yp = do_polish(xs_, ys_)
                res_p = full_res(xp, yp)
                return k + 1, xp, yp, res_p, solved(res_p, xp), xs_, ys_

            def stage_cond(c):
                return (c[0] == 0) | ((c[0] == 1) & ~c[4] & use_ipm)

            c0 = (jnp.asarray(0, jnp.int32), st["x"], st["y"], res_a, jnp.asarray(False),
                  st["x"], st["y"])
            _, xp, yp, res_p, ok_p, _, _ = lax.while_loop(stage_cond, stage_body, c0)
            m_p = merit(res_p)
            take = (m_p < best_m) | ok_p
            best_x = jnp.where(take, xp, best_x)
            best_y = jnp.where(take, yp, best_y)
            best_m = jnp.where(take, m_p, best_m)
            ok = ok | ok_p
        status = jnp.where(infeasible, st["infeas"], jnp.where(ok, SOLVED, MAX_ITER))
        return dict(st, bx=best_x, by=best_y, bm=best_m, done=ok | infeasible,
                    status=status.astype(jnp.int32), round=st["round"] + 1)

    m = As.shape[0]
    st = dict(x=x, z=z, y=y, dx=jnp.zeros_like(x), dy=jnp.zeros(m, f.dtype),
              rung=jnp.asarray(mid, jnp.int32), blocks=jnp.asarray(0, jnp.int32),
              stop=jnp.asarray(False), conv=jnp.asarray(False),
              infeas=jnp.asarray(-1, jnp.int32), tol=jnp.asarray(s.admm_eps, f.dtype),
              round=jnp.asarray(0, jnp.int32), done=jnp.asarray(False),
              status=jnp.asarray(MAX_ITER, jnp.int32), bx=x, by=y,
              bm=jnp.asarray(jnp.inf, f.dtype))
    st = lax.while_loop(outer_cond, outer_body, st)
    # the budget is spent: the multipliers (diverging if the rows are infeasible) or their
    # last step may still prove primal infeasibility (_farkas)
    hard = ~jnp.isfinite(pp.ws)
    proof = jax.vmap(lambda c: _farkas(As, l, u, hard, c))(jnp.stack([st["y"], st["dy"]]))
    st = dict(st, status=jnp.where((st["status"] == MAX_ITER) & jnp.any(proof),
                                   PRIMAL_INFEASIBLE, st["status"]).astype(jnp.int32))
    infeasible = (st["status"] == PRIMAL_INFEASIBLE) | (st["status"] == DUAL_INFEASIBLE)
    xs = jnp.where(infeasible, st["x"], st["bx"])
    ys = jnp.where(infeasible, st["y"], st["by"])
    xo, yo = unscale(xs, ys)
    return dict(x=xo, y=yo, status=st["status"],
                iterations=(st["blocks"] * ce).astype(jnp.int32), res=full_res(xs, ys))
