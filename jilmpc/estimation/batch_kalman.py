"""Batch-domain Kalman filter of the tracking error, Chapter 5 approach 1 (5.39)-(5.42).

The error Ê_k of batch k is the state of a random walk over batches (5.39): the
prediction (5.40) carries it to the next batch's reference and input, the correction
(5.41) weighs the measured error Ẽ_k against it. Pure functions, ``jit``- and
``vmap``-able; lifted vectors of length N q.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax import lax

__all__ = ["BatchKFState", "bkf_init", "bkf_predict", "bkf_correct", "bkf_gains"]


def _cov(R, n):
    return R * jnp.eye(n) if jnp.ndim(R) == 0 else jnp.asarray(R)


class BatchKFState(eqx.Module):
    """Batch-domain Kalman filter of (5.39)-(5.41): estimate Ê_k (N q,) and covariance P_k."""

    E: jax.Array
    P: jax.Array


def bkf_init(E_tilde: jax.Array, R) -> BatchKFState:
    """First batch: an uninformative prior (P⁻ → ∞) gives Ê_1 = Ẽ_1 and P_1 = R.

    R: scalar or (N q, N q) measurement-noise covariance of (5.34).

    >>> bkf_init(jnp.zeros(3), 1.5).P.shape
    (3, 3)
    """
    return BatchKFState(E_tilde, _cov(R, E_tilde.shape[0]))


def bkf_predict(state: BatchKFState, G: jax.Array, u: jax.Array, r_next: jax.Array, Q) -> BatchKFState:
    """Batch update (5.40): Ê⁻_{k+1} = −Ê_k + r_{k+2} − G_k u_k, P⁻_{k+1} = P_k + G_k Q G_kᵀ.

    G: (N q, N m) model G_k; u: u_k (N m,); r_next: r_{k+2} (N q,); Q: scalar or (N m, N m).

    Example:
        >>> st = bkf_init(jnp.zeros(2), 1.0)                        # Ê_1 = 0, P_1 = I
        >>> pred = bkf_predict(st, jnp.eye(2), jnp.ones(2), 2.0 * jnp.ones(2), 1.0)
        >>> pred.E, jnp.diag(pred.P)                                # −0 + 2 − 1; I + G Q Gᵀ
        (Array([1., 1.], dtype=float64), Array([2., 2.], dtype=float64))
    """
    GQG = Q * (G @ G.T) if jnp.ndim(Q) == 0 else G @ Q @ G.T
    return BatchKFState(-state.E + r_next - G @ u, state.P + GQG)


def bkf_correct(pred: BatchKFState, E_tilde: jax.Array, R) -> BatchKFState:
    """Measurement update (5.41): K = P⁻(P⁻ + R)⁻¹, Ê = Ê⁻ + K(Ẽ − Ê⁻), P = (I − K)P⁻.

    Uses a Cholesky factorisation of P⁻ + R (symmetric positive definite).

    Example:
        >>> pred = BatchKFState(jnp.ones(2), 2.0 * jnp.eye(2))
        >>> st = bkf_correct(pred, jnp.zeros(2), 2.0)              # K = 2 (2 + 2)⁻¹ = ½
        >>> st.E, jnp.diag(st.P)
        (Array([0.5, 0.5], dtype=float64), Array([1., 1.], dtype=float64))
    """
    S = pred.P + _cov(R, pred.E.shape[0])
    cf = jsl.cho_factor(S, lower=True)
    # K = P S^{-1} (P, S symmetric) -> K^T = S^{-1} P
    Kt = jsl.cho_solve(cf, pred.P)
    E = pred.E + Kt.T @ (E_tilde - pred.E)
    P = pred.P - Kt.T @ pred.P
    return BatchKFState(E, 0.5 * (P + P.T))


def bkf_gains(G: jax.Array, Q, R, K: int) -> jax.Array:
    """Kalman gains K_1..K_K of (5.40)-(5.41) for a fixed model G, shared by realisations.

    The covariance recursion of the batch-domain filter does not depend on the data,
    only on G_k; when every realisation uses the same G (or a model known in advance)
    the O(N³) part is computed once here: K_1 = I (P⁻_1 → ∞, so P_1 = R), then
    P⁻_k = P_{k-1} + G Q Gᵀ, K_k = P⁻_k(P⁻_k + R)⁻¹, P_k = (I − K_k)P⁻_k.
    K is static. Returns (K, N q, N q).

    >>> bkf_gains(jnp.eye(2), 0.01, 1.5, 3).shape
    (3, 2, 2)
    """
    n = G.shape[0]
    Rm = _cov(R, n)
    GQG = Q * (G @ G.T) if jnp.ndim(Q) == 0 else G @ Q @ G.T

    def step(P, _):
        Pm = P + GQG
        cf = jsl.cho_factor(Pm + Rm, lower=True)
        Kt = jsl.cho_solve(cf, Pm)
        P = Pm - Kt.T @ Pm
        return 0.5 * (P + P.T), Kt.T

    _, Ks = lax.scan(step, Rm, None, length=K - 1)
    return jnp.concatenate([jnp.eye(n)[None], Ks], axis=0)
