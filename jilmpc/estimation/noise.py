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

from .._misc import weight

__all__ = ["Noise"]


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
        for name, v in (("Qx", Qx), ("Qu", Qu), ("Rn", Rn)):  # PSD at its own size (sizes come later)
            weight(v, np.shape(v)[0] if np.ndim(v) else 1, f"Noise.{name}")
        self.Qx = jnp.asarray(Qx, dtype=float)
        self.Qu = jnp.asarray(Qu, dtype=float)
        self.Rn = jnp.asarray(Rn, dtype=float)

    def resolve(self, n_x: int, n_u: int, n_y: int, *, definite_Rn: bool = False):
        """The three covariances as matrices: (Qx (n_x, n_x), Qu (n_u, n_u), Rn (n_y, n_y)).

        Validated symmetric PSD (``Rn`` positive definite if ``definite_Rn``) when concrete.
        """
        return (
            weight(self.Qx, n_x, "Noise.Qx"),
            weight(self.Qu, n_u, "Noise.Qu"),
            weight(self.Rn, n_y, "Noise.Rn", definite_Rn),
        )
