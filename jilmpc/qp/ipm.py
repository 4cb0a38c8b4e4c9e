"""Dense primal–dual interior point (Mehrotra predictor–corrector): the robust fallback.

Used when ADMM's active set does not polish (cold, ill-conditioned problems). Every row
gets a variable v_i ∈ [lo_i, hi_i] with a_iᵀx − v_i − e_i y_i = 0 (e = 1/w on soft rows,
0 on hard rows); the bounds carry log barriers with duals z_l, z_u, and y = z_u − z_l.
Newton steps are taken in increment form (the right-hand side holds the current
residuals r_x = P x + q + Aᵀy and r_p = A x − v − e y), so the dense solve's error
scales with the step, not with x, and does not stall once Σ = z/s is large.
Eliminating dv, dz per row leaves one n×n system per iteration,

    (P + Aᵀ Σ̃ A) dx + A_eqᵀ dy_eq = −r_x − Aᵀ(Σ̃ r_p + h),   A_eq dx = −r_p,eq,
    dy = Σ̃ (A dx + r_p) + h,

with Σ = z_l/s_l + z_u/s_u, Σ̃ = Σ/(1 + eΣ) (= w on soft rows with lo = hi, where v
is pinned), h the centring term. Equality rows (lo = hi, hard) are constraints with multiplier y_eq, factorised as a 1/δ penalty and
refined against the exact saddle system. The factor serves predictor and corrector.
Its best iterate seeds :func:`jilmpc.qp.kkt.polish`, which gives the exact answer.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from . import kkt

_DELTA_EQ = 1e-10   # equality rows: regularisation of the factor (removed by refinement)
DEBUG = False


def ipm(P, q, A, lo, hi, w, x, *, max_iter, active):
    """Run at most ``max_iter`` IPM iterations (none if ``active`` is False).

    Args: scaled data; w (m,) soft weights (inf = hard); x (n,) start.
    Returns (x, y), the iterate of smallest KKT residual + μ.
    """
    n = P.shape[0]
    soft = jnp.isfinite(w)
    ws = jnp.where(soft, w, 0.0)
    e = jnp.where(soft, 1.0 / jnp.where(soft, w, 1.0), 0.0)
    fl, fu = jnp.isfinite(lo), jnp.isfinite(hi)
    pin = fl & fu & (hi - lo <= 1e-12 * jnp.maximum(1.0, jnp.abs(lo)))   # lo = hi: v = lo
    eq = pin & ~soft                 # hard equality: a constraint with multiplier y_eq
    fl, fu = fl & ~pin, fu & ~pin
    l0 = jnp.where(fl, lo, 0.0)
    u0 = jnp.where(fu, hi, 0.0)
    Ax = A @ x
    width = jnp.where(fl & fu, hi - lo, jnp.inf)
    beta = jnp.minimum(1.0, 0.25 * width)
    v = jnp.where(fl, jnp.maximum(Ax, l0 + beta), Ax)
    v = jnp.where(fu, jnp.minimum(v, u0 - beta), v)
    v = jnp.where(pin, jnp.where(jnp.isfinite(lo), lo, 0.0), v)
    sl = jnp.where(fl, v - l0, 1.0)
    su = jnp.where(fu, u0 - v, 1.0)
    zl = jnp.where(fl, 1.0, 0.0)
    zu = jnp.where(fu, 1.0, 0.0)
    y = zu - zl
    nb = jnp.maximum(jnp.sum(fl) + jnp.sum(fu), 1)
    eye = jnp.eye(n, dtype=P.dtype)
    scale = jnp.maximum(1.0, jnp.max(jnp.abs(q)))
    inv_eq = jnp.where(eq, 1.0 / _DELTA_EQ, 0.0)

    def mu_of(sl, su, zl, zu):
        return (jnp.sum(jnp.where(fl, zl * sl, 0.0)) + jnp.sum(jnp.where(fu, zu * su, 0.0))) / nb

    def reg_solve(L, b1, b2):
        dx = jax.scipy.linalg.cho_solve((L, True), b1 + A.T @ (inv_eq * b2))
        return dx, inv_eq * (A @ dx - b2)

    def body(st):
        x, v, sl, su, zl, zu, y, k = st[:8]
        Sig = jnp.where(fl, zl / sl, 0.0) + jnp.where(fu, zu / su, 0.0)
        St = jnp.where(eq, 0.0, jnp.where(pin, ws, Sig / (1.0 + e * Sig)))   # Σ̃
        frac = jnp.where(eq, 0.0, 1.0 / (1.0 + e * Sig))      # Σ̃/Σ
        M = P + 1e-12 * eye + (A.T * (St + inv_eq)[None, :]) @ A
        L = jnp.linalg.cholesky(M)
        rx = P @ x + q + A.T @ y
        rp = jnp.where(eq, A @ x - v, A @ x - v - e * y)
        mu = mu_of(sl, su, zl, zu)

        def direction(rl, ru):
            # rl, ru: target complementarity (σμ − corrector); g: the dλ offset per row
            g = jnp.where(fu, (ru - zu * su) / su, 0.0) - jnp.where(fl, (rl - zl * sl) / sl, 0.0)
            h = frac * g
            b1 = -rx - A.T @ jnp.where(eq, 0.0, St * rp + h)
            b2 = jnp.where(eq, -rp, 0.0)
            dx, dye = reg_solve(L, b1, b2)
            for _ in range(2):   # refine against the exact saddle system
                k1 = P @ dx + A.T @ (St * (A @ dx) + dye)
                cx, cy = reg_solve(L, b1 - k1, b2 - jnp.where(eq, A @ dx, 0.0))
                dx, dye = dx + cx, dye + cy
            dy = jnp.where(eq, dye, St * (A @ dx + rp) + h)
            has = fl | fu
            dv = jnp.where(pin, 0.0, jnp.where(has, (dy - g) / jnp.where(has, Sig, 1.0),
                                              A @ dx + rp - e * dy))
            dzl = jnp.where(fl, (rl - zl * sl) / sl - zl / sl * dv, 0.0)
            dzu = jnp.where(fu, (ru - zu * su) / su + zu / su * dv, 0.0)
            return dx, dv, dzl, dzu, dy

        def max_step(s, ds, mask):
            r = jnp.where(mask & (ds < 0), -s / jnp.where(ds < 0, ds, -1.0), jnp.inf)
            return jnp.min(r, initial=jnp.inf)

        def step_len(dv, dzl, dzu):
            return jnp.minimum(jnp.minimum(max_step(sl, dv, fl), max_step(su, -dv, fu)),
                               jnp.minimum(max_step(zl, dzl, fl), max_step(zu, dzu, fu)))

        def stage(_, c):
            # pass 0: the affine predictor (targets 0); pass 1: the corrector, with the
            # targets pass 0 derived from its direction: one traced direction (and its
            # solves) for both, which every closed loop carrying the fallback compiles
            d = direction(*c[:2])
            _, dva, dzla, dzua, _ = d
            a_aff = jnp.minimum(1.0, step_len(dva, dzla, dzua))
            mu_aff = mu_of(sl + a_aff * dva, su - a_aff * dva, zl + a_aff * dzla,
                           zu + a_aff * dzua)
            sigma = jnp.clip((mu_aff / jnp.maximum(mu, 1e-300)) ** 3, 0.0, 1.0)
            return sigma * mu - dva * dzla, sigma * mu + dva * dzua, d

        zero = jnp.zeros_like(v)
        d0 = (jnp.zeros_like(x), zero, zero, zero, zero)
        _, _, (dx, dv, dzl, dzu, dy) = lax.fori_loop(0, 2, stage, (zero, zero, d0))
        a = jnp.minimum(1.0, 0.99 * step_len(dv, dzl, dzu))
        ok = (jnp.all(jnp.isfinite(dx)) & jnp.all(jnp.isfinite(dv)) & jnp.all(jnp.isfinite(dy))
              & jnp.isfinite(a))
        a = jnp.where(ok, a, 0.0)

        def upd(z, dz):
            return z + a * jnp.where(ok, dz, 0.0)

        x, v, y = upd(x, dx), upd(v, dv), upd(y, dy)
        sl = jnp.where(fl, upd(sl, dv), 1.0)
        su = jnp.where(fu, upd(su, -dv), 1.0)
        zl, zu = upd(zl, dzl), upd(zu, dzu)
        mu = mu_of(sl, su, zl, zu)
        pr, du, co, _, _ = kkt.residuals(P, q, A, lo, hi, w, x, y)
        merit = jnp.maximum(jnp.maximum(pr, du), co) + mu
        merit = jnp.where(jnp.isfinite(merit), merit, jnp.inf)
        better = merit < st[10]
        bx = jnp.where(better, x, st[9][0])
        by = jnp.where(better, y, st[9][1])
        done = (mu <= 1e-15 * scale) | ~ok
        if DEBUG:
            jax.debug.print('k={k} mu={mu} a={a} merit={me} pr={pr} du={du} co={co}', k=k, mu=mu,
                            a=a, me=merit, pr=pr, du=du, co=co)
        return (x, v, sl, su, zl, zu, y, k + 1, done, (bx, by),
                jnp.where(better, merit, st[10]))

    st = (x, v, sl, su, zl, zu, y, jnp.asarray(0, jnp.int32), ~active, (x, y),
          jnp.asarray(jnp.inf, P.dtype))
    st = lax.while_loop(lambda s: (~s[8]) & (s[7] < max_iter), body, st)
    return st[9]
