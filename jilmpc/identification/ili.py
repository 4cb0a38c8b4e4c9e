"""Iterative learning identification of Markov parameters (5.15)-(5.21), Chapter 5.

Pure ``init``/``update`` pairs, ``jit``- and ``vmap``-able: (5.21) with the SVD
pseudo-inverse U_k^† (or its Gram/Cholesky forms) and its accumulation over batches
(recursive least squares, (5.15) with H_k^M = U_kᵀ S_k^†).

Shapes: q = n_y outputs, m = n_u inputs, N samples per batch, p identified Markov
parameters; u (N, m) holds u(0..N-1), y (N, q) holds y(1..N).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from .._misc import as_positive_int
from ..lifted import input_toeplitz

__all__ = ["ILIState", "ili_init", "ili_update", "ili_markov", "RLSState", "rls_init", "rls_update",
           "solve_right", "METHODS"]

METHODS = ("svd", "gram", "chol", "solve")


class ILIState(eqx.Module):
    """Iterative learning identification state: g (q, m p) = [g_0 … g_{p-1}] of (5.13)."""

    g: jax.Array


def ili_init(n_y: int, n_u: int, p: int, g0=None) -> ILIState:
    """Start (5.21) from ``g0`` (p, q, m) Markov parameters, or zeros.

    >>> ili_init(1, 1, 3).g.shape
    (1, 3)
    """
    n_y, n_u, p = (as_positive_int(v, n) for v, n in ((n_y, "n_y"), (n_u, "n_u"), (p, "p")))
    if g0 is None:
        return ILIState(jnp.zeros((n_y, n_u * p)))
    g0 = jnp.asarray(g0, dtype=jnp.float64)
    if g0.shape != (p, n_y, n_u):
        raise ValueError(f"g0 must have shape {(p, n_y, n_u)}, got {g0.shape}")
    return ILIState(g0.transpose(1, 0, 2).reshape(n_y, p * n_u))


def solve_right(resid: jax.Array, U: jax.Array, method: str, rtol=None) -> jax.Array:
    """resid @ U^† for a wide data matrix U (r, N) (rows = regressors), resid (q, N).

    "svd": SVD pseudo-inverse (singular values ≤ rtol·σ_max dropped, jax's default rtol);
    "gram": U^† = Uᵀ(UUᵀ)^† from the eigendecomposition of the Gram matrix (same
    truncation rule on σ² = eigenvalues, relative tolerance rtol² with default (1e-7)²),
    handles rank deficiency; "chol": Uᵀ(UUᵀ)⁻¹ by Cholesky (U of full row rank). The Gram
    forms cost O(N r²) instead of an SVD of U.

    Example:
        >>> U = jnp.array([[1.0, 1.0, 1.0], [0.0, 1.0, 1.0]])      # (r, N) = (2, 3)
        >>> resid = jnp.array([[2.0, 3.0]]) @ U
        >>> [np.round(solve_right(resid, U, m), 6).tolist() for m in ("svd", "gram", "chol")]
        [[[2.0, 3.0]], [[2.0, 3.0]], [[2.0, 3.0]]]
    """
    if method == "svd":
        return resid @ jnp.linalg.pinv(U, rtol=rtol)
    Gm = U @ U.T
    b = U @ resid.T
    if method == "chol":
        return jsl.cho_solve(jsl.cho_factor(Gm, lower=True), b).T
    if method == "gram":
        w, V = jnp.linalg.eigh(Gm)
        tol = (1e-7 if rtol is None else rtol) ** 2 * w[-1]
        wi = jnp.where(w > tol, 1.0 / jnp.where(w > tol, w, 1.0), 0.0)
        return (V @ (wi[:, None] * (V.T @ b))).T
    raise ValueError(f"method must be 'svd', 'gram' or 'chol', got {method!r}")


def ili_update(state: ILIState, u: jax.Array, y: jax.Array, *, rtol=None, method: str = "svd") -> ILIState:
    """One batch of iterative learning identification (5.21).

    g_{k+1} = g_k + (Y_k − g_k U_k) U_k^†, U_k of (5.14) (:func:`jilmpc.lifted.input_toeplitz`).

    u: (N, m) inputs u(0..N-1); y: (N, q) outputs y(1..N). ``rtol``: singular values
    below rtol·σ_max are dropped (None: jax's default, ~N·eps). With p = N and
    u(0) ≠ 0 one noiseless batch gives the exact g_p. ``method``: "svd" (U_k^† by SVD,
    any rank), "chol" (U_k^† = U_kᵀ(U_kU_kᵀ)⁻¹ by a Cholesky factorisation of the
    (m p)² Gram matrix: the same matrix when U_k has full row rank, e.g. p ≤ N with u(0)
    nonsingular; several times faster for p ≪ N), "gram" (its eigendecomposition, rank
    deficiency allowed) or "solve" (m = 1, p = N: U_k square upper triangular, g = Y_k U_k⁻¹
    by a triangular solve, O(N²)). Returns the new :class:`ILIState`.

    >>> st = ili_update(ili_init(1, 1, 2), jnp.ones((2, 1)), jnp.array([[1.0], [1.5]]))
    >>> st.g           # g_0 = 1, g_1 = 0.5
    Array([[1. , 0.5]], dtype=float64)
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    N, m = u.shape
    p = state.g.shape[1] // m
    if method == "solve":
        if m != 1 or p != N:
            raise ValueError(f"method='solve' needs n_u = 1 and p = N (square U_k), got n_u = {m}, "
                             f"p = {p}, N = {N}; use 'svd' or 'chol'")
        # g U = Y  <=>  Uᵀ gᵀ = Yᵀ (U square upper triangular for m = 1)
        return ILIState(jsl.solve_triangular(input_toeplitz(u, N), y, trans="T", lower=False).T)
    U = input_toeplitz(u, p)
    resid = y.T - state.g @ U
    return ILIState(state.g + solve_right(resid, U, method, rtol))


def ili_markov(state: ILIState, n_u: int) -> jax.Array:
    """The identified Markov parameters as (p, q, m).

    Example:
        >>> st = ili_update(ili_init(1, 1, 2), jnp.ones((2, 1)), jnp.array([[1.0], [1.5]]))
        >>> ili_markov(st, 1)[:, 0, 0]                            # g_0, g_1
        Array([1. , 0.5], dtype=float64)
    """
    q, pm = state.g.shape
    return state.g.reshape(q, pm // n_u, n_u).transpose(1, 0, 2)


class RLSState(eqx.Module):
    """Accumulated identification: estimate g (q, r) and information matrix S (r, r)."""

    g: jax.Array
    S: jax.Array


def rls_init(n_y: int, n_rows: int, *, prior: float = 0.0, g0=None) -> RLSState:
    """Start :func:`rls_update` with S_0 = prior·I and g_0 = ``g0`` (q, r) or zeros.

    ``prior`` = σ_v²/σ_g² is a ridge (Gaussian prior g ~ N(g0, σ_g² I) under output
    noise σ_v²); 0 makes the first batch exactly (5.21).

    >>> rls_init(1, 4, prior=10.0).S.shape
    (4, 4)
    """
    n_y, n_rows = as_positive_int(n_y, "n_y"), as_positive_int(n_rows, "n_rows")
    if not (np.isfinite(prior) and prior >= 0):
        raise ValueError(f"prior must be finite and >= 0, got {prior}")
    g = jnp.zeros((n_y, n_rows)) if g0 is None else jnp.asarray(g0, dtype=jnp.float64)
    if g.shape != (n_y, n_rows):
        raise ValueError(f"g0 must have shape {(n_y, n_rows)}, got {g.shape}")
    return RLSState(g, prior * jnp.eye(n_rows))


def rls_update(state: RLSState, U: jax.Array, Y: jax.Array, *, forget: float = 1.0, rtol=None) -> RLSState:
    """(5.15) with the accumulating gain H_k^M = U_kᵀ S_k^†, S_k = λ S_{k-1} + U_k U_kᵀ.

    g_k = g_{k-1} + (Y_k − g_{k-1}U_k) U_kᵀ S_k^† is the least-squares fit to all batches
    so far (recursive least squares, the Kalman filter of constant Markov parameters;
    λ = ``forget`` < 1 discounts old batches). With S_0 = 0 the first batch equals
    (5.21); (5.21) itself restarts from one batch every time, so with noisy Y_k its error
    never averages down. U: (r, N) data matrix (:func:`jilmpc.lifted.input_toeplitz`, or
    Ū_k of (5.47)); Y: (q, N). S^† by eigendecomposition, eigenvalues ≤ rtol²·max dropped
    (rtol default 1e-7), so rank-deficient early batches are handled.

    Example:
        >>> state = rls_init(1, 2)                                 # two Markov parameters, S_0 = 0
        >>> for k in range(2):                                      # two noise-free batches
        ...     U = input_toeplitz(jax.random.normal(jax.random.key(k), (6, 1)), 2)
        ...     state = rls_update(state, U, jnp.array([[1.0, 0.5]]) @ U)
        >>> np.round(state.g, 6)
        Array([[1. , 0.5]], dtype=float64)
    """
    S = forget * state.S + U @ U.T
    resid = Y - state.g @ U
    w, V = jnp.linalg.eigh(S)
    tol = (1e-7 if rtol is None else rtol) ** 2 * w[-1]
    wi = jnp.where(w > tol, 1.0 / jnp.where(w > tol, w, 1.0), 0.0)
    return RLSState(state.g + ((resid @ U.T) @ V) * wi[None, :] @ V.T, S)
