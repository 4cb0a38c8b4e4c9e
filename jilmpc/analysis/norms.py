"""Convergence measures of batch-to-batch maps: the spectral radius ρ (asymptotic
convergence, Theorem 2.1) and the induced norms ‖·‖_{1,2,∞} (monotone convergence,
(1.24), Theorem 2.2).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["spectral_radius", "induced_norm", "induced_norms", "batch_map_norms"]


def spectral_radius(M, *, block: int | None = None, tri_tol: float = 1e-12) -> jax.Array:
    """ρ(M) = max |λ_i(M)| of a square matrix (asymptotic convergence iff ρ < 1).

    Lifted ILC maps are (block) lower triangular with repeated diagonal blocks, whose
    eigenvalues ``eigvals`` computes only to about eps^(1/N). So: with ``block = b`` M is
    taken as block lower triangular with b × b diagonal blocks (checked when concrete)
    and ρ comes from those blocks; without it, a concrete M that is lower triangular up
    to ``tri_tol`` · max|M| (rounding, e.g. from a pseudo-inverse) uses its diagonal;
    anything else goes through ``jnp.linalg.eigvals``.

    Example:
        >>> M = jnp.array([[0.5, 0.0], [3.0, -0.8]])        # lower triangular: ρ from the diagonal
        >>> round(float(spectral_radius(M)), 6)
        0.8
        >>> round(float(spectral_radius(jnp.array([[0.0, 1.0], [-0.25, 0.0]]))), 6)   # λ = ±0.5i
        0.5
    """
    M = jnp.asarray(M)
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise ValueError(f"M must be square, got shape {tuple(M.shape)}")
    n = M.shape[0]
    concrete = not isinstance(M, jax.core.Tracer)
    if block is None and concrete and n:
        Mn = np.asarray(M)
        if np.max(np.abs(np.triu(Mn, 1)), initial=0.0) <= tri_tol * max(1.0, np.max(np.abs(Mn))):
            block = 1
    if block is not None:
        b = int(block)
        if b < 1 or n % b:
            raise ValueError(f"block must be a positive divisor of the size {n}, got {block!r}")
        nb = n // b
        if concrete:
            Mn = np.asarray(M).reshape(nb, b, nb, b)
            upper = np.triu(np.ones((nb, nb), dtype=bool), 1)
            if np.any(np.abs(Mn.transpose(0, 2, 1, 3)[upper]) > tri_tol * max(1.0, np.max(np.abs(Mn)))):
                raise ValueError("M is not block lower triangular with the given block size")
        diag = M.reshape(nb, b, nb, b)[np.arange(nb), :, np.arange(nb), :]  # (nb, b, b)
        if b == 1:
            return jnp.max(jnp.abs(diag.reshape(-1)))
        return jnp.max(jnp.abs(jnp.linalg.eigvals(diag)))
    return jnp.max(jnp.abs(jnp.linalg.eigvals(M)))


def induced_norm(M, ord=2) -> jax.Array:
    """Induced (operator) norm ‖M‖_i for i ∈ {1, 2, ∞} (monotone convergence iff < 1).

    1: max column abs sum; 2: largest singular value; ∞ (``jnp.inf`` or ``"inf"``): max row
    abs sum.

    Example:
        >>> M = jnp.array([[1.0, -2.0], [0.5, 0.0]])
        >>> [round(float(induced_norm(M, o)), 6) for o in (1, jnp.inf)]   # column / row abs sums
        [2.0, 3.0]
    """
    M = jnp.asarray(M)
    if M.ndim != 2:
        raise ValueError(f"M must be a matrix, got shape {tuple(M.shape)}")
    key = {1: 1, "1": 1, 2: 2, "2": 2, np.inf: np.inf, "inf": np.inf}.get(ord)
    if key is None:
        raise ValueError(f"ord must be 1, 2 or inf, got {ord!r}")
    return jnp.linalg.norm(M, ord=key)


def induced_norms(M) -> dict:
    """{"rho": ρ(M), "1": ‖M‖₁, "2": ‖M‖₂, "inf": ‖M‖_∞} (square M).

    Example:
        >>> {k: round(float(v), 6) for k, v in induced_norms(jnp.diag(jnp.array([0.5, -0.9]))).items()}
        {'rho': 0.9, '1': 0.9, '2': 0.9, 'inf': 0.9}
    """
    return {"rho": spectral_radius(M), "1": induced_norm(M, 1), "2": induced_norm(M, 2),
            "inf": induced_norm(M, np.inf)}


def batch_map_norms(Phi) -> dict:
    """ρ(Φ) (Theorem 2.1) and ‖Φ‖_{1,2,∞} (Theorem 2.2) as floats: keys rho, 1, 2, inf.

    Example:
        >>> norms = batch_map_norms(np.array([[0.5, 0.0], [1.0, 0.5]]))   # ρ < 1 but ‖Φ‖₂ > 1
        >>> round(norms["rho"], 6), norms["2"] > 1
        (0.5, True)
    """
    Phi = np.asarray(Phi)
    return {"rho": float(np.max(np.abs(np.linalg.eigvals(Phi)))),
            "1": float(np.linalg.norm(Phi, 1)), "2": float(np.linalg.norm(Phi, 2)),
            "inf": float(np.linalg.norm(Phi, np.inf))}
