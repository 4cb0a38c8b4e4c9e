"""Implicit differentiation of the QP solution (custom VJP on the active-set KKT system).

At a solution (x, y) with active set S (rows with y_i ≠ 0; sign picks the bound b_i),
F(x, y; θ) = [Hx + f + A_Sᵀy_S; A_S x − E_S y_S − b_S] = 0 with E = diag(1/w) on soft
rows. By the implicit function theorem, with K = ∂F/∂(x, y_S) (symmetric) and
K [u; v] = [x̄; ȳ_S]:

    f̄ = −u,   H̄ = −½(u xᵀ + x uᵀ),   Ā_S = −(y_S uᵀ + v xᵀ),   b̄_S = v,

b̄ going to ``hi`` on rows at their upper bound and to ``lo`` at their lower bound.
A soft row (weight w_i, penalty ½w_i·dist², outside its interval) enters F through
−y_i/w_i, so  w̄_i = −v_i·y_i/w_i²  (zero on hard rows and inside the interval).
The solve uses the Schur complement of the masked, slightly regularised (quasi-definite)
system with two Cholesky factorisations, refined against the exact K, so degenerate points
(dependent active rows, y_i = 0 at a bound) give finite one-sided derivatives.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from .dual import _batch_max


@jax.custom_vjp
def implicit_xy(H, A, soft, f, lo, hi, x, y):
    """Identity on (x, y) whose VJP is the implicit-function VJP of the QP."""
    return x, y


def _fwd(H, A, soft, f, lo, hi, x, y):
    return (x, y), (H, A, soft, f, lo, hi, x, y)


def _kkt_adjoint(H, A, soft, x, y, xbar, ybar, n_refine=3):
    """Solve K [u; v] = [x̄; ȳ_S] with K = [[H, A_Sᵀ], [A_S, −E_S]] (inactive rows: v = 0).

    K is quasi-definite once regularised (H + σI ≻ 0, E_S + δI ≻ 0), so it is solved by the
    Schur complement S = A_S (H + σI)⁻¹ A_Sᵀ + E_S + δI with two Cholesky factorisations
    (n and |S|) instead of an LU of the (n + m) system, then refined against the exact K.
    The active rows are gathered into min(m, n) slots (independent hard rows number at most
    n; only soft or dependent rows make more), so the cost follows n, not m; a larger set is
    solved on all m rows masked, inside a ``lax.while_loop`` that runs only while some lane
    needs it. Without active rows K is H (v = 0): u is the same regularised, refined solve
    with H alone, which is what the row solve gives such a right-hand side; one of the two
    runs, by a conditional whose predicate under vmap is that some lane of the batch has an
    active row (unbatched, so a branch: the H-alone solve is not also run at steps with
    rows).
    """
    H, A, soft, xbar, ybar = (jnp.asarray(a) for a in (H, A, soft, xbar, ybar))
    n, m = H.shape[0], A.shape[0]
    act = y != 0
    k = min(m, n)

    def with_rows(_):
        if k == m:
            return _adjoint_rows(H, A, soft, act, jnp.arange(m), xbar, ybar, n_refine)
        pos = jnp.cumsum(act, dtype=jnp.int32) - 1
        idx = jnp.full((k,), m, jnp.int32).at[jnp.where(act, pos, k)].set(
            jnp.arange(m, dtype=jnp.int32), mode="drop")
        u, v = _adjoint_rows(H, A, soft, act, idx, xbar, ybar, n_refine)

        def all_rows(c):
            # the carried u passes a barrier with the data: a body whose inputs are all
            # loop-invariant is hoisted out of the loop by XLA and runs for every lane
            (h, a, w, ac, xb, yb), _ = lax.optimization_barrier(
                ((H, A, soft, act, xbar, ybar), c[0]))
            u2, v2 = _adjoint_rows(h, a, w, ac, jnp.arange(m), xb, yb, n_refine)
            return u2, v2, jnp.asarray(False)

        u, v, _ = lax.while_loop(lambda c: c[2], all_rows, (u, v, jnp.sum(act) > k))
        return u, v

    def free(_):
        u = _adjoint_free(H, xbar, n_refine)
        return u, jnp.zeros((m,), u.dtype)

    # one of the two solves: under vmap the predicate is whether any lane has an active row
    # (_batch_max, unbatched), so the conditional stays a branch; for a lane without active
    # rows the row solve is the free one (v = 0)
    some = _batch_max(jnp.any(act).astype(jnp.int32)) > 0
    u, v = lax.cond(some, with_rows, free, None)
    return u, v, act


def _regularisation(H, A=None):
    """(σ, δ): the shifts H + σI and E_S + δI that make K quasi-definite (1e-13 relative);
    without A, σ alone (δ None)."""
    hs = jnp.maximum(jnp.max(jnp.abs(H)), 1e-300)
    if A is None:
        return 1e-13 * hs, None
    as2 = jnp.maximum(jnp.max(jnp.abs(A), initial=0.0) ** 2, 1e-300)
    return 1e-13 * hs, 1e-13 * as2 / hs


def _adjoint_free(H, xbar, n_refine):
    """:func:`_adjoint_rows` without active rows: H u = x̄ by the Cholesky factor of H + σI,
    refined against H."""
    sig = _regularisation(H)[0]
    Lh = jnp.linalg.cholesky(H + sig * jnp.eye(H.shape[0], dtype=H.dtype))
    u = jax.scipy.linalg.cho_solve((Lh, True), xbar)
    for _ in range(n_refine):
        u = u + jax.scipy.linalg.cho_solve((Lh, True), xbar - H @ u)
    return jnp.where(jnp.isfinite(u), u, 0.0)


def _adjoint_rows(H, A, soft, act, idx, xbar, ybar, n_refine):
    """:func:`_kkt_adjoint` on the rows ``idx`` (slots; m marks an empty one), which must hold
    every active row. Returns (u (n,), v (m,), zero off the active rows)."""
    n, m = H.shape[0], A.shape[0]
    valid = idx < m
    ii = jnp.minimum(idx, m - 1)
    on = valid & act[ii]
    e = jnp.where(jnp.isfinite(soft), 1.0 / jnp.where(jnp.isfinite(soft), soft, 1.0), 0.0)
    sig, dlt = _regularisation(H, A)
    Am = A[ii] * on[:, None]
    es = e[ii]
    d_exact = jnp.where(on, es, 1.0)
    Lh = jnp.linalg.cholesky(H + sig * jnp.eye(n, dtype=H.dtype))
    W = jax.scipy.linalg.solve_triangular(Lh, Am.T, lower=True)          # L_h W = A_Sᵀ
    Ls = jnp.linalg.cholesky(W.T @ W + jnp.diag(jnp.where(on, es + dlt, 1.0)))

    def solve(r1, r2):
        t = jax.scipy.linalg.cho_solve((Lh, True), r1)
        v = jax.scipy.linalg.cho_solve((Ls, True), Am @ t - r2)
        return jax.scipy.linalg.cho_solve((Lh, True), r1 - Am.T @ v), v

    r1, r2 = xbar, jnp.where(on, ybar[ii], 0.0)
    u, v = solve(r1, r2)
    for _ in range(n_refine):
        du, dv = solve(r1 - H @ u - Am.T @ v, r2 - Am @ u + d_exact * v)
        u, v = u + du, v + dv
    u = jnp.where(jnp.isfinite(u), u, 0.0)
    v = jnp.where(on & jnp.isfinite(v), v, 0.0)
    return u, jnp.zeros((m,), H.dtype).at[jnp.where(on, idx, m)].add(v, mode="drop")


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
