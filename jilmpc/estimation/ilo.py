"""The iterative learning observer (ILO) (4.30)-(4.33): a Kalman filter (2.34) along time
plus a correction learned from batch to batch."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._misc import concrete
from ..systems import StateSpace
from .kalman import KalmanFilter

__all__ = ["ILO"]


class ILO(eqx.Module):
    """Iterative learning observer (4.30)-(4.33).

    In batch k, with the memory v_k(t), t = 0..N−1 (an (N, n_x) array)::

        x̂_k(t|t−1) = A x̂_k(t−1|t−1) + B u_k(t−1) [+ Bd d_k(t−1)]
        x̂_k(t|t)   = x̂_k(t|t−1) + K (y_k(t) − C x̂_k(t|t−1)) − v_k(t−1)      (4.31)

    and between batches, with y^e_k(t) = y_k(t) − C x̂_k(t|t)::

        v_k(t) = v_{k−1}(t) − L y^e_{k−1}(t+1)                               (4.33)

    The output-estimation error then obeys x^e(t+1) = (A − KCA) x^e(t) + v(t),
    y^e = C x^e (4.32) and, by Theorem 4.1, y^e_k(t) → 0 for every t as k → ∞ if
    ρ(I − C L) < 1. The default L = Cᵀ(CCᵀ)⁻¹ gives C L = I (dead-beat in the batch
    direction). Batch 1 starts from v = 0 (:meth:`init_memory`). The time-wise part is a
    :class:`KalmanFilter` (``filter``); A, B, C, K, Bd are its matrices.

    Args:
        A, B, C, K: model and time-wise observer gain as in :class:`KalmanFilter`.
        L: (n_x, n_y) iteration-wise gain; ``None`` → Cᵀ(CCᵀ)⁻¹ (C must have full row rank).
        Bd: (n_x, n_d) measured-disturbance matrix or ``None``.

    Raises:
        ValueError: ρ(I − C L) ≥ 1 (Theorem 4.1), or C rank-deficient for the default L.

    Example:
        >>> ilo = ILO([[0.9]], [[1.0]], [[1.0]], [[0.5]])    # L = Cᵀ(CCᵀ)⁻¹ = 1
        >>> v = ilo.init_memory(5)                           # batch 1: v = 0, (N, n_x)
        >>> x = ilo.update(ilo.init(), jnp.array([1.0]), jnp.array([1.2]), v[0])  # t = 1
        >>> np.round(x, 6)             # x̂(1|0) = A·0 + B·1 = 1, then + K (1.2 − C·1)
        Array([1.1], dtype=float64)
        >>> ilo.update_memory(v, jnp.ones((5, 1))).shape    # after the batch, y^e (N, n_y)
        (5, 1)
    """

    filter: KalmanFilter
    L: jax.Array

    def __init__(self, A, B, C, K, L=None, Bd=None):
        kf = KalmanFilter(A, B, C, K, Bd)
        C = kf.C
        n_x, n_y = C.shape[1], C.shape[0]
        if L is None:
            cc = concrete(C)
            if cc is not None:
                CCt = cc[0] @ cc[0].T
                if np.linalg.matrix_rank(CCt) < n_y:
                    raise ValueError("the default L = Cᵀ(CCᵀ)⁻¹ needs C with full row rank; pass L explicitly")
            L = jnp.linalg.solve(C @ C.T, C).T
        else:
            L = jnp.asarray(L, dtype=float)
            if L.ndim == 1:
                L = L[:, None]
            if L.shape != (n_x, n_y):
                raise ValueError(f"L must be (n_x, n_y) = ({n_x}, {n_y}), got {L.shape}")
        conc = concrete(C, L)
        if conc is not None:
            rho = float(np.max(np.abs(np.linalg.eigvals(np.eye(n_y) - conc[0] @ conc[1]))))
            if not rho < 1.0:
                raise ValueError(
                    f"ILO gain L violates Theorem 4.1: ρ(I − C L) = {rho:.6g} ≥ 1; choose L with "
                    "ρ(I − C L) < 1, e.g. the default L = Cᵀ(CCᵀ)⁻¹"
                )
        self.filter, self.L = kf, L

    @classmethod
    def from_system(cls, sys: StateSpace, K, L=None) -> ILO:
        """ILO for ``sys`` (its A, B, C, Bd) with time-wise gain K and iteration-wise gain L."""
        return cls(sys.A, sys.B, sys.C, K, L, sys.Bd)

    A = property(lambda self: self.filter.A)
    B = property(lambda self: self.filter.B)
    C = property(lambda self: self.filter.C)
    K = property(lambda self: self.filter.K)
    Bd = property(lambda self: self.filter.Bd)

    @property
    def n_x(self) -> int:
        return self.filter.n_x

    def init(self, x0=None) -> jax.Array:
        """Initial estimate x̂_k(0|0): ``x0`` or zeros (n_x,)."""
        return self.filter.init(x0)

    def init_memory(self, N: int) -> jax.Array:
        """Memory of batch 1: v_1(t) = 0, t = 0..N−1, shape (N, n_x)."""
        return jnp.zeros((N, self.n_x), self.filter.A.dtype)

    def predict(self, x, u, d=None) -> jax.Array:
        """Time update (4.30): A x̂ + B u [+ Bd d]."""
        return self.filter.predict(x, u, d)

    def correct(self, x_pred, y, v_prev) -> jax.Array:
        """Measurement update (4.31) with the learning correction −v_k(t−1) (n_x,)."""
        return self.filter.correct(x_pred, y) - v_prev

    def update(self, x, u_prev, y, v_prev, d=None) -> jax.Array:
        """One in-batch step: predict with u_k(t−1), correct with y_k(t) and v_k(t−1)."""
        return self.correct(self.predict(x, u_prev, d), y, v_prev)

    def step(self, t, x, u_prev, y, v_prev, d_prev=None) -> jax.Array:
        """Time t of a batch (t may be traced): :meth:`update` for t ≥ 1; at t = 0 the
        prediction is x̂_k(0|−1) = 0 and there is no learning correction, so
        x̂_k(0|0) = K y_k(0) (``x``, ``u_prev``, ``v_prev``, ``d_prev`` ignored)."""
        first = t == 0
        xp = self.predict(x, u_prev, d_prev)
        xp = jnp.where(first, jnp.zeros_like(xp), xp)
        return self.correct(xp, y, jnp.where(first, jnp.zeros_like(v_prev), v_prev))

    def estimate_batch(self, y, u, v, d=None) -> jax.Array:
        """x̂_k(t|t), t = 0..N, of one batch by :meth:`step` (4.31).

        Args:
            y: (N+1, n_y) y_k(0..N). u: (N, n_u) u_k(0..N−1). v: (N, n_x) memory v_k.
            d: (N+1, n_d) measured disturbances or ``None``.

        Returns:
            (N+1, n_x); row t is x̂_k(t|t).
        """
        y, u, v = (jnp.asarray(a, dtype=float) for a in (y, u, v))
        N = u.shape[0]
        d = jnp.zeros((N + 1, self.filter.Bd.shape[1])) if d is None else jnp.asarray(d, dtype=float)

        def body(x, t):
            tm = jnp.maximum(t - 1, 0)
            xn = self.step(t, x, u[tm], y[t], v[tm], d[tm])
            return xn, xn

        _, xs = lax.scan(body, jnp.zeros(self.n_x, y.dtype), jnp.arange(N + 1))
        return xs

    def output_error(self, x, y) -> jax.Array:
        """y^e(t) = y(t) − C x̂(t|t)."""
        return y - self.filter.C @ x

    def update_memory(self, v_prev, ye_prev) -> jax.Array:
        """(4.33): v_k(t) = v_{k−1}(t) − L y^e_{k−1}(t+1), t = 0..N−1.

        Args:
            v_prev: (N, n_x) memory of batch k−1.
            ye_prev: (N, n_y) output-estimation errors of batch k−1 at t = 1..N
                (row t−1 holds y^e_{k−1}(t)).

        Returns:
            (N, n_x) memory of batch k.
        """
        return v_prev - ye_prev @ self.L.T

    def learn(self, v_prev, y, x) -> jax.Array:
        """(4.33) from a batch's data: y (N+1, n_y) y_{k−1}(0..N) and its estimates
        x (N+1, n_x) x̂_{k−1}(t|t); returns v_k (N, n_x) (y^e at t = 1..N)."""
        return self.update_memory(v_prev, y[1:] - x[1:] @ self.filter.C.T)
