"""Chapter 5: the output covariance of the stochastic batch model and the noise floor
of the error norm (5.60).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._misc import as_matrix, as_positive_int, as_weight

__all__ = ["output_covariance", "noise_floor"]


def output_covariance(A, C, Gamma, Qw, Rv, N: int) -> jax.Array:
    """Output covariance R_y(t), t = 1..N, of (5.60) for x(0) = 0.

    R_y(t) = Σ_{i=0}^{t-1} C A^i Γ Q Γᵀ (Aᵀ)^i Cᵀ + R. A (n, n), C (q, n), Γ (n, n_w),
    Qw (n_w, n_w) state noise, Rv (q, q) measurement noise (scalars/vectors accepted).
    Returns (N, q, q).

    Example:
        >>> Ry = output_covariance([[0.5]], [[1.0]], [[1.0]], 1.0, 0.1, 3)   # Σ 0.25^i + 0.1
        >>> np.round(Ry[:, 0, 0], 6)
        Array([1.1   , 1.35  , 1.4125], dtype=float64)
    """
    A = as_matrix(A, "A")
    C = as_matrix(C, "C")
    Gamma = as_matrix(Gamma, "Gamma")
    N = as_positive_int(N, "N")
    if A.shape[0] != A.shape[1] or C.shape[1] != A.shape[0] or Gamma.shape[0] != A.shape[0]:
        raise ValueError("output_covariance: A must be (n, n), C (q, n), Gamma (n, n_w)")
    Qw = jnp.asarray(as_weight(Qw, Gamma.shape[1], "Qw"))
    Rv = jnp.asarray(as_weight(Rv, C.shape[0], "Rv"))
    A, C, Gamma = jnp.asarray(A), jnp.asarray(C), jnp.asarray(Gamma)
    W = Gamma @ Qw @ Gamma.T

    def step(X, _):
        X = A @ X @ A.T + W
        return X, C @ X @ C.T + Rv

    _, Ry = jax.lax.scan(step, jnp.zeros_like(A), None, length=N)
    return Ry


def noise_floor(A, C, Gamma, Qw, Rv, N: int) -> jax.Array:
    """Lower bound of the error norm (5.60): √E[yᵀy] = √trace(diag{R_y(1..N)}).

    The part of ‖r_k − ỹ_k‖ no controller can remove (state and measurement noise).
    Example 1 of Ch. 5 (A, C of (5.58), Γ = [1, 1]ᵀ, Q = 0.01, R = 1.5, N = 500)
    gives 27.41 (the thesis prints 27.49; t = 0..N gives 27.44, a stationary x(0) 27.414:
    27.49 needs Q ≈ 0.0375, or is one sampled noise vector's norm, std ≈ 0.87).

    >>> float(noise_floor([[0.5]], [[1.0]], [[0.0]], 0.0, 1.0, 4))
    2.0
    """
    Ry = output_covariance(A, C, Gamma, Qw, Rv, N)
    return jnp.sqrt(jnp.sum(jnp.trace(Ry, axis1=1, axis2=2)))
