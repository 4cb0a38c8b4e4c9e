"""Implicit differentiation of the QP solution (custom VJP on the active-set KKT system).

At a solution (x, y) with active set S (rows with y_i ≠ 0; sign picks the bound b_i),
F(x, y; θ) = [Hx + f + A_Sᵀy_S; A_S x − E_S y_S − b_S] = 0 with E = diag(1/w) on soft
rows. By the implicit function theorem, with K = ∂F/∂(x, y_S) (symmetric) and
K [u; v] = [x̄; ȳ_S]:

    f̄ = −u,   H̄ = −½(u xᵀ + x uᵀ),   Ā_S = −(y_S uᵀ + v xᵀ),   b̄_S = v,

b̄ going to ``hi`` on rows at their upper bound and to ``lo`` at their lower bound.
A soft row (weight w_i, penalty ½w_i·dist², outside its interval) enters F through
−y_i/w_i, so  w̄_i = −v_i·y_i/w_i²  (zero on hard rows and inside the interval).
The solve is a dense LU of the masked (n+m) system, slightly regularised and
refined, so degenerate points (dependent active rows, y_i = 0 at a bound) give
finite one-sided derivatives.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


@jax.custom_vjp
def implicit_xy(H, A, soft, f, lo, hi, x, y):
    """Identity on (x, y) whose VJP is the implicit-function VJP of the QP."""
    return x, y


def _fwd(H, A, soft, f, lo, hi, x, y):
    return (x, y), (H, A, soft, f, lo, hi, x, y)


def _kkt_adjoint(H, A, soft, x, y, xbar, ybar, n_refine=3):
    n = H.shape[0]
    act = y != 0
    e = jnp.where(jnp.isfinite(soft), 1.0 / jnp.where(jnp.isfinite(soft), soft, 1.0), 0.0)
    hs = jnp.maximum(jnp.max(jnp.abs(H)), 1e-300)
    as2 = jnp.maximum(jnp.max(jnp.abs(A), initial=0.0) ** 2, 1e-300)
    sig = 1e-13 * hs
    dlt = 1e-13 * as2 / hs
    Am = A * act[:, None]

    def build(reg):
        top = jnp.concatenate([H + reg * sig * jnp.eye(n, dtype=H.dtype), Am.T], axis=1)
        diag = jnp.where(act, -(e + reg * dlt), -1.0)
        bot = jnp.concatenate([Am, jnp.diag(diag)], axis=1)
        return jnp.concatenate([top, bot], axis=0)

    K = build(0.0)
    Kr = build(1.0)
    rhs = jnp.concatenate([xbar, jnp.where(act, ybar, 0.0)])
    lu = jax.scipy.linalg.lu_factor(Kr)
    z = jax.scipy.linalg.lu_solve(lu, rhs)
    for _ in range(n_refine):
        z = z + jax.scipy.linalg.lu_solve(lu, rhs - K @ z)
    z = jnp.where(jnp.isfinite(z), z, 0.0)
    return z[:n], jnp.where(act, z[n:], 0.0), act


def _bwd(res, ct):
    H, A, soft, f, lo, hi, x, y = res
    xbar, ybar = ct
    u, v, act = _kkt_adjoint(H, A, soft, x, y, xbar, ybar)
    fbar = -u
    Hbar = -0.5 * (jnp.outer(u, x) + jnp.outer(x, u))
    Abar = -(jnp.outer(y, u) + jnp.outer(v, x))
    hibar = jnp.where(act & (y > 0), v, 0.0)
    lobar = jnp.where(act & (y < 0), v, 0.0)
    fin = jnp.isfinite(soft)
    wsafe = jnp.where(fin, soft, 1.0)
    wbar = jnp.where(act & fin, -v * y / (wsafe * wsafe), 0.0)
    z = jnp.zeros_like
    return (Hbar, Abar, wbar, fbar, lobar, hibar, z(x), z(y))


implicit_xy.defvjp(_fwd, _bwd)
