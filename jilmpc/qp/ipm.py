"""Dense primal–dual interior point (Mehrotra predictor–corrector): the robust fallback.

Used when ADMM's active set does not polish (cold, ill-conditioned problems). Every row
gets a variable v_i ∈ [lo_i, hi_i] with a_iᵀx = v_i (hard) or a cost ½w_i(a_iᵀx − v_i)²
(soft); the bounds carry log barriers with duals z_l, z_u. Eliminating v and z per row
leaves one n×n system per iteration,

    (P + Aᵀ Σ̃ A) x⁺ = −q − Aᵀ(b̃ − Σ̃ v),   y⁺ = Σ̃ (A x⁺ − v) + b̃,

with Σ = z_l/s_l + z_u/s_u (Σ̃ = wΣ/(w + Σ) on soft rows), factorised once per
iteration and used for predictor and corrector. Equality rows (lo = hi) are a
penalty with Σ = 1/δ; rows with no finite bound drop out (Σ = 0). Its iterate seeds
:func:`jilmpc.qp.kkt.polish`, which gives the exact answer.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from . import kkt

_DELTA_EQ = 1e-10   # equality rows: penalty 1/δ
DEBUG = False


def ipm(P, q, A, lo, hi, w, x, *, max_iter, active):
    """Run at most ``max_iter`` IPM iterations (none if ``active`` is False).

    Args: scaled data; w (m,) soft weights (inf = hard); x start. Returns (x, y).
    """
    n = P.shape[0]
    fl, fu = jnp.isfinite(lo), jnp.isfinite(hi)
    eq = fl & fu & (hi - lo <= 1e-12 * jnp.maximum(1.0, jnp.abs(lo)))
    fl, fu = fl & ~eq, fu & ~eq
    soft = jnp.isfinite(w)
    ws = jnp.where(soft, w, 0.0)
    l0 = jnp.where(fl, lo, 0.0)
    u0 = jnp.where(fu, hi, 0.0)
    Ax = A @ x
    width = jnp.where(fl & fu, hi - lo, jnp.inf)
    beta = jnp.minimum(1.0, 0.25 * width)
    v = jnp.where(fl, jnp.maximum(Ax, l0 + beta), Ax)
    v = jnp.where(fu, jnp.minimum(v, u0 - beta), v)
    v = jnp.where(eq, jnp.where(jnp.isfinite(lo), lo, 0.0), v)
    sl = jnp.where(fl, v - l0, 1.0)
    su = jnp.where(fu, u0 - v, 1.0)
    zl = jnp.where(fl, 1.0, 0.0)
    zu = jnp.where(fu, 1.0, 0.0)
    nb = jnp.maximum(jnp.sum(fl) + jnp.sum(fu), 1)
    eye = jnp.eye(n, dtype=P.dtype)
    scale = jnp.maximum(1.0, jnp.max(jnp.abs(q)))

    def mu_of(sl, su, zl, zu):
        return (jnp.sum(jnp.where(fl, zl * sl, 0.0)) + jnp.sum(jnp.where(fu, zu * su, 0.0))) / nb

    def direction(L, x, v, sl, su, zl, zu, Sig, wt, rl, ru):
        # rl, ru: target complementarity terms (σμ − corr); b = z_u − z_l + g
        g = jnp.where(fu, (ru - zu * su) / su, 0.0) - jnp.where(fl, (rl - zl * sl) / sl, 0.0)
        b = jnp.where(eq, 0.0, zu - zl + g)
        bt = jnp.where(soft, b * ws / (Sig + ws), b)
        rhs = -q - A.T @ (bt - wt * v)
        xn = jax.scipy.linalg.cho_solve((L, True), rhs)
        for _ in range(2):   # refine against the unformed operator P + AᵀΣ̃A
            r = rhs - (P @ xn + A.T @ (wt * (A @ xn)))
            xn = xn + jax.scipy.linalg.cho_solve((L, True), r)
        yn = wt * (A @ xn - v) + bt
        dv_soft = jnp.where(Sig > 0, (yn - b) / jnp.where(Sig > 0, Sig, 1.0), A @ xn - v)
        dv = jnp.where(eq, 0.0, jnp.where(soft, dv_soft, A @ xn - v))
        dzl = jnp.where(fl, (rl - zl * sl) / sl - zl / sl * dv, 0.0)
        dzu = jnp.where(fu, (ru - zu * su) / su + zu / su * dv, 0.0)
        return xn - x, dv, dzl, dzu, yn

    def max_step(s, ds, mask):
        r = jnp.where(mask & (ds < 0), -s / jnp.where(ds < 0, ds, -1.0), jnp.inf)
        return jnp.min(r, initial=jnp.inf)

    def step_len(sl, su, zl, zu, dv, dzl, dzu):
        a = jnp.minimum(jnp.minimum(max_step(sl, dv, fl), max_step(su, -dv, fu)),
                        jnp.minimum(max_step(zl, dzl, fl), max_step(zu, dzu, fu)))
        return a

    def body(st):
        x, v, sl, su, zl, zu, y, k = st[:8]
        Sig = jnp.where(fl, zl / sl, 0.0) + jnp.where(fu, zu / su, 0.0)
        Sig = jnp.where(eq, 1.0 / _DELTA_EQ, Sig)
        wt = jnp.where(soft, ws * Sig / (ws + Sig), Sig)
        M = P + 1e-12 * eye + (A.T * wt[None, :]) @ A
        L = jnp.linalg.cholesky(M)
        mu = mu_of(sl, su, zl, zu)
        zero = jnp.zeros_like(v)

        def pc(j, c):
            # j = 0: affine predictor (σ = 0); j = 1: Mehrotra corrector
            rl, ru, _, _, _, _, _ = c
            dx, dv, dzl, dzu, yn = direction(L, x, v, sl, su, zl, zu, Sig, wt, rl, ru)
            a_aff = jnp.minimum(1.0, step_len(sl, su, zl, zu, dv, dzl, dzu))
            mu_aff = mu_of(sl + a_aff * dv, su - a_aff * dv, zl + a_aff * dzl, zu + a_aff * dzu)
            sigma = jnp.clip((mu_aff / jnp.maximum(mu, 1e-300)) ** 3, 0.0, 1.0)
            rl = jnp.where(j == 0, sigma * mu - dv * dzl, rl)
            ru = jnp.where(j == 0, sigma * mu + dv * dzu, ru)
            return rl, ru, dx, dv, dzl, dzu, yn

        c0 = (zero, zero, jnp.zeros_like(x), zero, zero, zero, zero)
        _, _, dx, dv, dzl, dzu, yn = lax.fori_loop(0, 2, pc, c0)
        a = jnp.minimum(1.0, 0.99 * step_len(sl, su, zl, zu, dv, dzl, dzu))
        ok = jnp.all(jnp.isfinite(dx)) & jnp.all(jnp.isfinite(dv)) & jnp.isfinite(a)
        a = jnp.where(ok, a, 0.0)
        x = x + a * jnp.where(ok, dx, 0.0)
        v = v + a * jnp.where(ok, dv, 0.0)
        sl = jnp.where(fl, sl + a * jnp.where(ok, dv, 0.0), 1.0)
        su = jnp.where(fu, su - a * jnp.where(ok, dv, 0.0), 1.0)
        zl = zl + a * jnp.where(ok, dzl, 0.0)
        zu = zu + a * jnp.where(ok, dzu, 0.0)
        y = jnp.where(ok, y + a * (yn - y), y)
        mu = mu_of(sl, su, zl, zu)
        pr, du, co, _, _ = kkt.residuals(P, q, A, lo, hi, w, x, y)
        merit = jnp.maximum(jnp.maximum(pr, du), co) + mu
        merit = jnp.where(jnp.isfinite(merit), merit, jnp.inf)
        better = merit < st[10]
        bx = jnp.where(better, x, st[9][0])
        by = jnp.where(better, y, st[9][1])
        done = (mu <= 1e-14 * scale) | ~ok
        if DEBUG:
            jax.debug.print('k={k} mu={mu} a={a} merit={me} pr={pr} du={du} co={co}', k=k, mu=mu, a=a, me=merit, pr=pr, du=du, co=co)
        return (x, v, sl, su, zl, zu, y, k + 1, done, (bx, by),
                jnp.where(better, merit, st[10]))

    y = jnp.zeros_like(v)
    st = (x, v, sl, su, zl, zu, y, jnp.asarray(0, jnp.int32), ~active, (x, y),
          jnp.asarray(jnp.inf, P.dtype))
    st = lax.while_loop(lambda s: (~s[8]) & (s[7] < max_iter), body, st)
    return st[9]
