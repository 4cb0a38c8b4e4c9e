"""The steady-state Kalman filter (2.34) as predict / correct / update.

``x̂(t|t−1) = A x̂(t−1|t−1) + B u(t−1) + Bd d(t−1)``,
``x̂(t|t) = x̂(t|t−1) + K (y(t) − C x̂(t|t−1))``, with the gain K of
:func:`~jilmpc.estimation.kalman_gain` or any K that makes A − KCA stable.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._misc import concrete
from ..systems import StateSpace
from .riccati import kalman_gain

__all__ = ["KalmanFilter"]


def _filter_matrices(A, B, C, K, Bd):
    """(A, B, C, K, Bd) as float arrays with checked shapes (vectors read as one column/row)."""
    A = jnp.asarray(A, dtype=float)
    n_x = A.shape[0]
    if A.ndim != 2 or A.shape != (n_x, n_x):
        raise ValueError(f"A must be square (n_x, n_x), got {A.shape}")
    B = jnp.asarray(B, dtype=float)
    if B.ndim == 1:
        B = B[:, None]
    C = jnp.asarray(C, dtype=float)
    if C.ndim == 1:
        C = C[None, :]
    if B.shape[0] != n_x:
        raise ValueError(f"B must have n_x = {n_x} rows, got {B.shape}")
    if C.ndim != 2 or C.shape[1] != n_x:
        raise ValueError(f"C must be (n_y, n_x = {n_x}), got {C.shape}")
    K = jnp.asarray(K, dtype=float)
    if K.ndim == 1:
        K = K[:, None]
    if K.shape != (n_x, C.shape[0]):
        raise ValueError(f"K must be (n_x, n_y) = ({n_x}, {C.shape[0]}), got {K.shape}")
    Bd = jnp.zeros((n_x, 0)) if Bd is None else jnp.asarray(Bd, dtype=float)
    if Bd.ndim == 1:
        Bd = Bd[:, None]
    if Bd.shape[0] != n_x:
        raise ValueError(f"Bd must have n_x = {n_x} rows, got {Bd.shape}")
    conc = concrete(A, B, C, K, Bd)
    if conc is not None and not all(np.all(np.isfinite(v)) for v in conc):
        raise ValueError("KalmanFilter/ILO matrices contain NaN or inf")
    return A, B, C, K, Bd


class KalmanFilter(eqx.Module):
    """Steady-state Kalman filter (2.34) as predict / correct / update.

    ``x̂(t|t−1) = A x̂(t−1|t−1) + B u(t−1) + Bd d(t−1)``,
    ``x̂(t|t) = x̂(t|t−1) + K (y(t) − C x̂(t|t−1))``.
    In ILMPC the signals are batch differences (Δx̂, Δδu, Δy, Δd) of the augmented
    model; the filter does not care what they are. Build it from a model with
    :meth:`from_system` or design it with :meth:`design`.

    Args:
        A, B, C, K: (n_x, n_x), (n_x, n_u), (n_y, n_x) and (n_x, n_y) matrices.
        Bd: (n_x, n_d) or ``None``.

    Example:
        >>> kf = KalmanFilter.design(StateSpace([[0.9]], [[1.0]], [[1.0]]), W=0.1, Rn=0.01)
        >>> x = kf.init()
        >>> x = kf.update(x, jnp.array([1.0]), jnp.array([0.5]))
    """

    A: jax.Array
    B: jax.Array
    C: jax.Array
    K: jax.Array
    Bd: jax.Array

    def __init__(self, A, B, C, K, Bd=None):
        self.A, self.B, self.C, self.K, self.Bd = _filter_matrices(A, B, C, K, Bd)

    @classmethod
    def from_system(cls, sys: StateSpace, K) -> KalmanFilter:
        """Filter for ``sys`` (its A, B, C, Bd) with the given gain K (n_x, n_y)."""
        return cls(sys.A, sys.B, sys.C, K, sys.Bd)

    @classmethod
    def design(cls, sys: StateSpace, W, Rn, Gamma=None) -> KalmanFilter:
        """Filter for ``sys`` with the steady-state gain of :func:`kalman_gain`."""
        K, _ = kalman_gain(sys, W, Rn, Gamma)
        return cls.from_system(sys, K)

    @property
    def n_x(self) -> int:
        return self.A.shape[0]

    def init(self, x0=None) -> jax.Array:
        """Initial estimate x̂(0|0): ``x0`` or zeros (n_x,)."""
        return jnp.zeros(self.n_x, self.A.dtype) if x0 is None else jnp.asarray(x0, self.A.dtype)

    def predict(self, x, u, d=None) -> jax.Array:
        """Time update x̂(t|t−1) = A x̂(t−1|t−1) + B u(t−1) [+ Bd d(t−1)]."""
        xp = self.A @ x + self.B @ u
        return xp if d is None else xp + self.Bd @ d

    def correct(self, x_pred, y) -> jax.Array:
        """Measurement update x̂(t|t) = x̂(t|t−1) + K (y(t) − C x̂(t|t−1))."""
        return x_pred + self.K @ (y - self.C @ x_pred)

    def update(self, x, u_prev, y, d=None) -> jax.Array:
        """One step of (2.34): predict with u(t−1) [, d(t−1)] then correct with y(t)."""
        return self.correct(self.predict(x, u_prev, d), y)

    def step(self, t, x, u_prev, y, d_prev=None) -> jax.Array:
        """Time t of a batch (t may be traced): :meth:`update` for t ≥ 1; at t = 0 the
        prediction is x̂(0|−1) = 0 (identical initial conditions), so x̂(0|0) = K y(0)
        and ``x``, ``u_prev``, ``d_prev`` are ignored."""
        pred = self.predict(x, u_prev, d_prev)
        return self.correct(jnp.where(t == 0, jnp.zeros_like(pred), pred), y)
