"""Linearisation of a continuous right-hand side by ``jax.jacfwd``: :func:`linearize`."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

__all__ = ["linearize"]


def linearize(f: Callable, x_s, u_s):
    """Jacobians of a continuous right-hand side ``dx/dt = f(x, u)`` at (x_s, u_s).

    Args:
        f: ``f(x, u) -> (n_x,)``, written in JAX.
        x_s: (n_x,) operating state; u_s: (n_u,) operating input (need not be a steady
            state, but usually is).

    Returns:
        ``(A_c, B_c)`` = (∂f/∂x, ∂f/∂u), shapes (n_x, n_x) and (n_x, n_u), by ``jax.jacfwd``.

    Example:
        >>> A_c, B_c = linearize(lambda x, u: -x**2 + u, jnp.array([1.0]), jnp.array([1.0]))
    """
    x_s = jnp.atleast_1d(jnp.asarray(x_s, dtype=jnp.result_type(float)))
    u_s = jnp.atleast_1d(jnp.asarray(u_s, dtype=jnp.result_type(float)))
    if x_s.ndim != 1 or u_s.ndim != 1:
        raise ValueError(f"x_s and u_s must be 1-D, got shapes {x_s.shape} and {u_s.shape}")
    out = jax.eval_shape(f, x_s, u_s)
    if out.shape != x_s.shape:
        raise ValueError(f"f(x, u) must return shape {x_s.shape} (same as x_s), got {out.shape}")
    A_c, B_c = jax.jacfwd(f, argnums=(0, 1))(x_s, u_s)
    return A_c, B_c
