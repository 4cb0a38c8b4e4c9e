"""Noise covariances Q_x, Q_u, R_n of the stochastic model (2.56)-(2.57).

Each is a scalar (times I), a vector (a diagonal) or a matrix; :meth:`Noise.resolve`
turns them into matrices once the sizes are known. Validation happens in Python when
the values are concrete (symmetric PSD, R_n positive definite where asked); under
``jit``/``vmap``/``grad`` only the shapes are checked.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._misc import as_weight, concrete

__all__ = ["Noise", "covariance", "check_covariance"]


def covariance(value, n: int, name: str, *, definite: bool = False) -> jax.Array:
    """Scalar / (n,) / (n, n) covariance → (n, n) matrix; validated (as_weight) when concrete."""
    conc = concrete(value)
    if conc is not None:
        return jnp.asarray(as_weight(conc[0], n, name, definite=definite))
    arr = jnp.asarray(value)
    if arr.ndim == 0:
        return arr * jnp.eye(n, dtype=arr.dtype)
    if arr.ndim == 1:
        if arr.shape[0] != n:
            raise ValueError(f"{name} as a vector must have length {n}, got {arr.shape[0]}")
        return jnp.diag(arr)
    if arr.shape != (n, n):
        raise ValueError(f"{name} must be ({n}, {n}), got {arr.shape}")
    return 0.5 * (arr + arr.T)


def check_covariance(value, name: str) -> None:
    """Size-independent PSD check of a scalar / vector / matrix covariance (concrete only)."""
    conc = concrete(value)
    if conc is None:
        return
    arr = conc[0]
    if arr.ndim > 2:
        raise ValueError(f"{name} must be a scalar, a vector (diagonal) or a matrix, got {arr.ndim}-D")
    n = 1 if arr.ndim == 0 else arr.shape[0]
    if arr.ndim == 2 and arr.shape[0] != arr.shape[1]:
        raise ValueError(f"{name} must be a square matrix, got shape {arr.shape}")
    if arr.ndim == 1 and np.any(arr < 0):
        raise ValueError(f"{name} as a vector is a diagonal of variances: entries must be ≥ 0")
    as_weight(arr, n, name)


class Noise(eqx.Module):
    """Covariances of the stochastic model (2.56)-(2.57).

    Q_x: state noise w^x (through Γ̄), Q_u: input noise w^u (the fictitious noise the
    thesis adds "for solvability of the Riccati equation"), R_n: measurement noise n.
    Each is a scalar (times I), a vector (a diagonal) or a matrix; sizes are fixed by
    the consumer through :meth:`resolve`. A controller uses it to design its Kalman
    gain (:func:`incremental_kalman_gain`); a plant draws its noise from it.

    Example:
        >>> noise = Noise(Qx=0.1, Qu=1e-4, Rn=1e-4)          # (2.66)
        >>> Qx, Qu, Rn = noise.resolve(n_x=2, n_u=1, n_y=1)
        >>> Qx.shape, Qu.shape, Rn.shape
        ((2, 2), (1, 1), (1, 1))
    """

    Qx: jax.Array
    Qu: jax.Array
    Rn: jax.Array

    def __init__(self, Qx=0.0, Qu=0.0, Rn=0.0):
        for name, v in (("Qx", Qx), ("Qu", Qu), ("Rn", Rn)):
            check_covariance(v, f"Noise.{name}")
        self.Qx = jnp.asarray(Qx, dtype=float)
        self.Qu = jnp.asarray(Qu, dtype=float)
        self.Rn = jnp.asarray(Rn, dtype=float)

    def resolve(self, n_x: int, n_u: int, n_y: int, *, definite_Rn: bool = False):
        """The three covariances as matrices: (Qx (n_x, n_x), Qu (n_u, n_u), Rn (n_y, n_y)).

        Validated symmetric PSD (``Rn`` positive definite if ``definite_Rn``) when concrete.
        """
        return (
            covariance(self.Qx, n_x, "Noise.Qx"),
            covariance(self.Qu, n_u, "Noise.Qu"),
            covariance(self.Rn, n_y, "Noise.Rn", definite=definite_Rn),
        )
