"""Implicit differentiation of the QP solution (custom JVP on the active-set KKT system).

At a solution (x, y) with active set S (rows with y_i ≠ 0; sign picks the bound b_i),
F(x, y; θ) = [Hx + f + A_Sᵀy_S; A_S x − E_S y_S − b_S] = 0 with E = diag(1/w) on soft
rows. By the implicit function theorem, with K = ∂F/∂(x, y_S) (symmetric),

    K [dx; dy_S] = −[dH x + df + dA_Sᵀ y_S;  dA_S x + (dw_S / w_S²)·y_S − db_S],

db_i being d(hi_i) on rows at their upper bound and d(lo_i) at their lower bound (dH enters
symmetrised, ½(dH + dHᵀ)); dy = 0 off S. A soft row (weight w_i, penalty ½w_i·dist²,
outside its interval) enters F through −y_i/w_i. The rule is linear in the tangents, and
the solve is a ``lax.custom_linear_solve`` with K symmetric, so forward mode (``jax.jvp``,
``jax.jacfwd``) and reverse mode (its transpose) both pass through it. Transposed, with
K [u; v] = [x̄; ȳ_S]:

    f̄ = −u,   H̄ = −½(u xᵀ + x uᵀ),   Ā_S = −(y_S uᵀ + v xᵀ),   b̄_S = v,   w̄_S = −v·y/w².

The solve uses the Schur complement of the masked, slightly regularised (quasi-definite)
system with two Cholesky factorisations, refined against the exact K, so degenerate points
(dependent active rows, y_i = 0 at a bound) give finite one-sided derivatives.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from .dual import _batch_max


@jax.custom_jvp
def implicit_xy(H, A, soft, f, lo, hi, x, y):
    """Identity on (x, y) whose derivative is the implicit-function derivative of the QP
    (module docstring): H (n, n), A (m, n), soft (m,) weights (inf: hard row), f (n,),
    lo, hi (m,), x (n,), y (m,) the solver's solution (no derivative of its own)."""
    return x, y


@implicit_xy.defjvp
def _jvp(primals, tangents):
    H, A, soft, f, lo, hi, x, y = primals
    dH, dA, dsoft, df, dlo, dhi, _, _ = tangents
    return (x, y), _tangent(H, A, soft, x, y, dH, dA, dsoft, df, dlo, dhi)


# Checkpointed: in reverse mode the backward pass recomputes the masks and scaled duals from
# (H, A, soft, x, y), which it needs anyway, instead of a closed loop's forward scan storing
# three more (lanes, m) arrays per step
@jax.checkpoint
def _tangent(H, A, soft, x, y, dH, dA, dsoft, df, dlo, dhi):
    """(dx, dy) of the module docstring's rule: K [dx; dy_S] = −r, dy = 0 off S."""
    act = y != 0
    fin = jnp.isfinite(soft)
    wsafe = jnp.where(fin, soft, 1.0)
    # dH x as a product and a sum, not a matrix product: transposed under vmap with H shared
    # by the lanes, H̄ is a sum of the lanes' outer products (one fused reduction), not a
    # matrix product over the lanes
    r1 = jnp.sum(0.5 * (dH + dH.T) * x[None, :], axis=1) + df + dA.T @ y   # dA_Sᵀ y_S
    db = jnp.where(y > 0, dhi, jnp.where(y < 0, dlo, 0.0))
    r2 = jnp.where(act, dA @ x + jnp.where(fin, dsoft * y / (wsafe * wsafe), 0.0) - db, 0.0)

    n = H.shape[0]

    def matvec(z):   # K on S, the identity off S (where right-hand sides are zero)
        u, v = z[:n], z[n:]
        e = jnp.where(fin, 1.0 / wsafe, 0.0)
        return jnp.concatenate([H @ u + A.T @ jnp.where(act, v, 0.0),
                                jnp.where(act, A @ u - e * v, v)])

    def solve(_, b):
        u, v, _ = _kkt_adjoint(H, A, soft, x, y, b[:n], b[n:])
        return jnp.concatenate([u, v])

    # one right-hand side: in reverse mode a custom_linear_solve's right-hand side must be
    # linear throughout, and r1 or r2 alone is a constant where only f or only the rows'
    # data carry a derivative
    z = lax.custom_linear_solve(matvec, jnp.concatenate([r1, r2]), solve, symmetric=True)
    return -z[:n], -jnp.where(act, z[n:], 0.0)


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
