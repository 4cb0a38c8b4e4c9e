"""Markov parameters C Aⁱ B: :func:`markov` of raw matrices, :func:`markov_parameters` of a model.

Pure JAX (one ``lax.scan``), traceable in the matrices.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .statespace import StateSpace

__all__ = ["markov", "markov_parameters"]


def markov(A, B, C, n: int) -> jax.Array:
    """Markov parameters ``C Aⁱ B``, i = 0..n−1, of raw matrices (1.12)/(5.13).

    Args:
        A: (n_x, n_x); B: (n_x, n_u); C: (n_y, n_x) (arrays, may be traced).
        n: how many (static Python int ≥ 1).

    Returns:
        (n, n_y, n_u) array, by one ``lax.scan`` over the powers of A.

    Example:
        >>> markov([[0.5]], [[1.0]], [[2.0]], 3)[:, 0, 0]
        Array([2. , 1. , 0.5], dtype=float64)
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    A, B, C = (_as_float(M) for M in (A, B, C))

    def step(X, _):
        return A @ X, C @ X

    _, M = jax.lax.scan(step, B, None, length=int(n))
    return M


def _as_float(M) -> jax.Array:
    M = jnp.asarray(M)
    return M if jnp.issubdtype(M.dtype, jnp.floating) else M.astype(jnp.result_type(float))


def markov_parameters(sys: StateSpace, n: int, *, disturbance: bool = False) -> jax.Array:
    """Markov parameters ``C Aⁱ B`` for i = 0..n−1 (``C Aⁱ Bd`` if ``disturbance``).

    Args:
        sys: the model; n: how many (static Python int ≥ 1).

    Returns:
        (n, n_y, n_u) array (n_d in place of n_u if ``disturbance``), :func:`markov` of
        ``(sys.A, sys.B or sys.Bd, sys.C)``.

    Example:
        >>> sys = jl.StateSpace([[0.5]], [[1.0]], [[2.0]], Bd=[[1.0]])
        >>> markov_parameters(sys, 3)[:, 0, 0]                    # C Aⁱ B = 2 · 0.5ⁱ
        Array([2. , 1. , 0.5], dtype=float64)
        >>> markov_parameters(sys, 2, disturbance=True)[:, 0, 0]  # C Aⁱ Bd
        Array([2., 1.], dtype=float64)
    """
    return markov(sys.A, sys.Bd if disturbance else sys.B, sys.C, n)
