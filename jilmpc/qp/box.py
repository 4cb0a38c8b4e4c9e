"""Box-only QPs (A = I): accelerated projected gradient (FISTA with restart) + polish.

minimise ½xᵀHx + fᵀx  s.t. lo ≤ x ≤ hi (soft rows: ½·w·dist(x, [lo, hi])² in the
smooth part). The problem is Jacobi-scaled (x = D x̄, D = diag(H)^{-1/2}), which keeps
the box a box; the step is 1/L with L = λ_max(P̄) + max soft w̄, computed once in
:func:`prepare_box`. FISTA uses O'Donoghue–Candès gradient restart. Its iterate seeds
the same active-set polish as the ADMM path (:func:`jilmpc.qp.kkt.polish`, A = I).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

from . import kkt
from .ipm import ipm
from .types import DUAL_INFEASIBLE, MAX_ITER, SOLVED


def prepare_box(H, soft, settings):
    """Jacobi scaling and Lipschitz constant of the box problem (depends on H only)."""
    d = jnp.diag(H)
    D = jnp.where(d > 1e-12 * jnp.maximum(jnp.max(jnp.abs(d)), 1e-300), 1.0 / jnp.sqrt(
        jnp.where(d > 0, d, 1.0)), 1.0)
    P = H * D[:, None] * D[None, :]
    ws = soft * D * D
    wmax = jnp.max(jnp.where(jnp.isfinite(ws), ws, 0.0), initial=0.0)
    lip = jnp.linalg.eigvalsh(P)[-1] + wmax
    # P̄ has a unit diagonal unless H ≈ 0 (then λ_max ≥ 1 is still a valid bound, and a step
    # of 1 keeps an unbounded descent finite long enough for the certificate)
    return D, P, ws, jnp.maximum(lip, 1.0)


def box_solve(pp, f, lo, hi, x0, y0):
    """FISTA then polish for a :class:`~jilmpc.qp.types.Prepared` of box kind."""
    s = pp.settings
    D, P, ws = pp.D, pp.P, pp.ws
    n = P.shape[0]
    eye = jnp.eye(n, dtype=P.dtype)
    q = D * f
    l, u = lo / D, hi / D
    hard = ~jnp.isfinite(ws)
    w = jnp.where(hard, 0.0, ws)
    e = jnp.where(hard, 0.0, 1.0 / jnp.where(hard, 1.0, ws))
    lip = pp.lip
    del y0  # the box path re-derives multipliers from the gradient

    def grad(v):
        return P @ v + q + w * (v - jnp.clip(v, l, u))

    def proj(v):
        return jnp.where(hard, jnp.clip(v, l, u), v)

    def mult(x):
        g = P @ x + q
        at_u = hard & (x >= u) & (g < 0)
        at_l = hard & (x <= l) & (g > 0)
        return jnp.where(at_u | at_l, -g, w * (x - jnp.clip(x, l, u)))

    def fista(k, st):
        x, v, t = st
        xn = proj(v - grad(v) / lip)
        tn = 0.5 * (1.0 + jnp.sqrt(1.0 + 4.0 * t * t))
        restart = (v - xn) @ (xn - x) > 0
        vn = jnp.where(restart, xn, xn + ((t - 1.0) / tn) * (xn - x))
        return xn, vn, jnp.where(restart, 1.0, tn)

    x = proj(x0 / D)

    def unscale(xs, ys):
        return D * xs, ys / D

    def full_res(xs, ys):
        xo, yo = unscale(xs, ys)
        return kkt.residuals(pp.H, f, pp.A, lo, hi, pp.soft, xo, yo)

    def do_polish(xs, ys=None):
        ys = mult(xs) if ys is None else ys
        xp, yp, _ = kkt.polish(P, q, eye, l, u, e, xs, ys, settings=s)
        return xp, yp

    if s.unroll:
        x, _, _ = lax.fori_loop(0, s.max_iter, fista, (x, x, jnp.asarray(1.0, P.dtype)))
        y = mult(x)
        if s.polish:
            x, y = do_polish(x)
        res = full_res(x, y)
        status = jnp.where(kkt.kkt_ok(res, s.eps_abs, s.eps_rel), SOLVED, MAX_ITER)
        xo, yo = unscale(x, y)
        return dict(x=xo, y=yo, status=status.astype(jnp.int32),
                    iterations=jnp.asarray(s.max_iter, jnp.int32), res=res)

    ce = max(1, min(s.check_every, s.max_iter))   # iterations per check
    n_blocks = max(1, -(-s.max_iter // ce))

    first = max(0, -(-s.polish_after // ce))   # 0: polish the warm start first

    def cond(st):
        return (~st[4]) & (st[3] < jnp.where(st[6] == 0, min(first, n_blocks), n_blocks))

    fl, fu = jnp.isfinite(l), jnp.isfinite(u)

    def unbounded(dx):
        # dual-infeasibility certificate from one block's step dx (Jacobi-scaled, OSQP's
        # test): P̄ dx ≈ 0, q̄ᵀdx < 0 and dx in the recession cone of the box (soft rows
        # too: their penalty grows as dx²), each to eps_dinf·‖dx‖∞
        tol = s.eps_dinf * jnp.max(jnp.abs(dx))
        cone = jnp.all(jnp.where(fu, dx <= tol, True) & jnp.where(fl, dx >= -tol, True))
        return (tol > 1e-300) & (jnp.max(jnp.abs(P @ dx)) <= tol) & (q @ dx <= -tol) & cone

    def body(st):
        x, v, t, b, _, tol, r, streak = st
        xn, v, t = lax.fori_loop(0, ce, fista, (x, v, t))
        fp = jnp.max(jnp.abs(xn - proj(xn - grad(xn))) * D, initial=0.0)
        scale = jnp.maximum(jnp.max(jnp.abs(xn * D), initial=0.0), 1.0)
        conv = fp <= tol * scale
        # two certificates in a row (one block of a long descent could pass by chance)
        streak = jnp.where(~conv & unbounded(xn - x), streak + 1, 0)
        return xn, v, t, b + 1, conv | (streak >= 2), tol, r, streak

    def outer_cond(st):
        return (~st["done"]) & (st["round"] < s.polish_rounds) & (st["blocks"] < n_blocks)

    def outer_body(st):
        tol = jnp.maximum(s.admm_eps * 0.01 ** st["round"].astype(f.dtype),
                          min(s.eps_abs, s.eps_rel))
        x, v, t, b, _, _, _, streak = lax.while_loop(
            cond, body, (st["x"], st["v"], st["t"], st["blocks"], st["done"], tol,
                         st["round"], st["streak"]))
        dinf = streak >= 2
        y = mult(x)
        res = full_res(x, y)
        ok = kkt.kkt_ok(res, s.eps_abs, s.eps_rel)
        bx, by = x, y
        if s.polish:
            use_ipm = (st["round"] == 0) & (s.ipm_iter > 0)

            def stage_body(c):
                k = c[0]
                xi, yi = ipm(P, q, eye, l, u, ws, x, max_iter=s.ipm_iter,
                             active=(k == 1) & ~c[3] & use_ipm)
                xp, yp = do_polish(jnp.where(k == 1, xi, x), jnp.where(k == 1, yi, y))
                return k + 1, xp, yp, kkt.kkt_ok(full_res(xp, yp), s.eps_abs, s.eps_rel)

            def stage_cond(c):
                return (c[0] == 0) | ((c[0] == 1) & ~c[3] & use_ipm)

            c0 = (jnp.asarray(0, jnp.int32), x, y, jnp.asarray(False))
            _, xp, yp, ok_p = lax.while_loop(stage_cond, stage_body, c0)
            bx = jnp.where(ok_p | ~ok, xp, x)
            by = jnp.where(ok_p | ~ok, yp, y)
            ok = ok | ok_p
        bx = jnp.where(dinf & ~ok, x, bx)
        by = jnp.where(dinf & ~ok, y, by)
        return dict(x=x, v=v, t=t, blocks=b, bx=bx, by=by, done=ok | dinf,
                    dinf=dinf & ~ok, round=st["round"] + 1, streak=streak)

    st = dict(x=x, v=x, t=jnp.asarray(1.0, P.dtype), blocks=jnp.asarray(0, jnp.int32),
              bx=x, by=mult(x), done=jnp.asarray(False), dinf=jnp.asarray(False),
              round=jnp.asarray(0, jnp.int32), streak=jnp.asarray(0, jnp.int32))
    st = lax.while_loop(outer_cond, outer_body, st)
    res = full_res(st["bx"], st["by"])
    status = jnp.where(st["dinf"], DUAL_INFEASIBLE,
                       jnp.where(st["done"], SOLVED, MAX_ITER)).astype(jnp.int32)
    xo, yo = unscale(st["bx"], st["by"])
    return dict(x=xo, y=yo, status=status, iterations=(st["blocks"] * ce).astype(
        jnp.int32), res=res)
