"""Chapter 1: lifted ILC batch-to-batch maps of the general law (1.16), its converged
input and error (1.17), and the companion matrix of higher-order ILC (1.18).

Pure JAX on lifted matrices (T_s the plant, T_e the learning matrix, T_u the input filter).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = [
    "ilc_input_map",
    "ilc_error_map",
    "ilc_converged_input",
    "ilc_converged_error",
    "hoilc_companion",
]


def _ilc_mats(T_s, T_e, T_u):
    T_s, T_e = jnp.asarray(T_s), jnp.asarray(T_e)
    if T_s.ndim != 2 or T_e.ndim != 2 or T_e.shape != (T_s.shape[1], T_s.shape[0]):
        raise ValueError(f"T_s must be (N n_y, N n_u) and T_e (N n_u, N n_y); got {T_s.shape} "
                         f"and {T_e.shape}")
    n = T_s.shape[1]
    T_u = jnp.eye(n) if T_u is None else jnp.asarray(T_u)
    if T_u.shape != (n, n):
        raise ValueError(f"T_u must be ({n}, {n}), got {tuple(T_u.shape)}")
    return T_s, T_e, T_u


def ilc_input_map(T_s, T_e, T_u=None) -> jax.Array:
    """Batch-to-batch input map T_u − T_e T_s of the law (1.16) on the plant y = T_s u.

    u_{k+1} = (T_u − T_e T_s) u_k + T_e (r − d); the thesis's convergence condition is
    ‖T_u − T_e T_s‖_i < 1 (‖I − T_e T_s‖₂ in Example 1.1, (1.24)). T_u defaults to I.

    Example:
        >>> T_s = jl.lifted(jl.StateSpace([[0.5]], [[1.0]], [[1.0]]), 3)[0]
        >>> M = ilc_input_map(T_s, 0.5 * jnp.linalg.inv(T_s))       # half a model inversion
        >>> np.round(M, 6)
        Array([[0.5, 0. , 0. ],
               [0. , 0.5, 0. ],
               [0. , 0. , 0.5]], dtype=float64)
    """
    T_s, T_e, T_u = _ilc_mats(T_s, T_e, T_u)
    return T_u - T_e @ T_s


def ilc_error_map(T_s, T_e, T_u=None) -> jax.Array:
    """Batch-to-batch error map of (1.16): e_{k+1} = M_e e_k (+ a constant if T_u ≠ I).

    T_u = I (default): M_e = I − T_s T_e (any T_s). Otherwise T_s must be square and
    invertible and M_e = T_s (T_u − T_e T_s) T_s⁻¹, similar to :func:`ilc_input_map`.

    Example:
        >>> T_s = jl.lifted(jl.StateSpace([[0.5]], [[1.0]], [[1.0]]), 3)[0]
        >>> round(float(jl.analysis.induced_norm(ilc_error_map(T_s, 0.5 * jnp.eye(3)), 2)), 6) < 1
        True
    """
    T_s, T_e, T_uu = _ilc_mats(T_s, T_e, T_u)
    if T_u is None:
        return jnp.eye(T_s.shape[0]) - T_s @ T_e
    if T_s.shape[0] != T_s.shape[1]:
        raise ValueError("with T_u ≠ I the error recursion needs a square, invertible T_s")
    M = T_uu - T_e @ T_s
    return T_s @ jnp.linalg.solve(T_s.T, M.T).T


def ilc_converged_input(T_s, T_e, r, T_u=None, d=None) -> jax.Array:
    """u* = (I − T_u + T_e T_s)⁻¹ T_e (r − d), the fixed point of (1.16) on y = T_s u + d.

    Example:
        >>> T_s = jl.lifted(jl.StateSpace([[0.5]], [[1.0]], [[1.0]]), 3)[0]
        >>> u = ilc_converged_input(T_s, 0.5 * jnp.eye(3), jnp.ones(3))
        >>> np.round(T_s @ u, 6)                                     # T_u = I: y* = r
        Array([1., 1., 1.], dtype=float64)
    """
    T_s, T_e, T_u = _ilc_mats(T_s, T_e, T_u)
    c = jnp.asarray(r) - (0.0 if d is None else jnp.asarray(d))
    return jnp.linalg.solve(jnp.eye(T_s.shape[1]) - T_u + T_e @ T_s, T_e @ c)


def ilc_converged_error(T_s, T_e, r, T_u=None, d=None) -> jax.Array:
    """Converged error (1.17): e* = (I − T_s (I − T_u + T_e T_s)⁻¹ T_e)(r − d).

    Valid when ρ(T_u − T_e T_s) < 1; zero when T_u = I and T_e T_s is invertible.

    Example:
        >>> T_s = jl.lifted(jl.StateSpace([[0.5]], [[1.0]], [[1.0]]), 3)[0]
        >>> e = ilc_converged_error(T_s, 0.5 * jnp.eye(3), jnp.ones(3), T_u=0.9 * jnp.eye(3))
        >>> e.shape, bool(jnp.all(e > 0))        # a forgetting T_u ≠ I leaves an error
        ((3,), True)
    """
    T_s = jnp.asarray(T_s)
    c = jnp.asarray(r) - (0.0 if d is None else jnp.asarray(d))
    return c - T_s @ ilc_converged_input(T_s, T_e, r, T_u=T_u, d=d)


def hoilc_companion(T_s, Lambdas, Gammas) -> jax.Array:
    """Block companion matrix of higher-order ILC (1.18) on y = T_s u.

    u_{k+1} = Σ_j (Λ_j − Γ_j T_s) u_{k−j} + const, so the stacked history
    [u_k; …; u_{k−n}] evolves by this ((n+1) N n_u)² matrix; ρ < 1 ⇔ convergence.

    Example:
        >>> T_s = jnp.eye(2)                         # y = u, a second-order law (n = 1)
        >>> C = hoilc_companion(T_s, jnp.stack([0.5 * jnp.eye(2), 0.5 * jnp.eye(2)]),
        ...                     jnp.stack([0.6 * jnp.eye(2), 0.2 * jnp.eye(2)]))
        >>> C.shape, bool(jl.analysis.spectral_radius(C) < 1)
        ((4, 4), True)
    """
    T_s, L, G = jnp.asarray(T_s), jnp.asarray(Lambdas), jnp.asarray(Gammas)
    n1, m = L.shape[0], L.shape[1]
    top = jnp.concatenate([L[j] - G[j] @ T_s for j in range(n1)], axis=1)
    if n1 == 1:
        return top
    shift = jnp.concatenate([jnp.eye((n1 - 1) * m), jnp.zeros(((n1 - 1) * m, m))], axis=1)
    return jnp.concatenate([top, shift], axis=0)
