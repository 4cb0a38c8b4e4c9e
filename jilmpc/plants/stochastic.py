"""The linear stochastic batch plant of Chapter 5 (5.32), under the plant protocol.

x(t+1) = A x(t) + B u(t) + Γ w(t), y(t) = C x(t) + v(t), x(0) = 0 every batch, so the
lifted outputs are y_k(1..N) = G_p u_k + G_w w_k + v_k(1..N) (5.32), y_k(0) = v_k(0).
Batch k's w (N, n_w) ~ N(0, Q_w) and v (N+1, n_y) ~ N(0, R_v) are drawn in ``reset(key, k)``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._misc import as_matrix, as_positive_int, as_weight, check_x64, psd_sqrt
from .base import AbstractPlant

__all__ = ["StochasticPlant", "StochasticPlantState", "stochastic_plant"]


class StochasticPlantState(eqx.Module):
    """State of one batch: X (2, n_x) = [x; x_det], the state and its noise-free part (the
    response to u alone), the batch's state noise Γw (N, n_x) and measurement noise v (N+1, n_y)."""

    X: jax.Array
    Gw: jax.Array
    v: jax.Array


class StochasticPlant(AbstractPlant):
    """Linear stochastic plant (5.32) with x(0) = 0; build with :func:`stochastic_plant`.

    ``output`` gives (y_meas, y_true) = (C x + v, C x). The measured disturbances are the
    noise-free outputs the identification of Chapter 5 may be fed (the thesis's
    assumption, see :class:`jilmpc.StochasticILC`): d(t) = [C x_det(t); C x(t)] (n_d = 2 n_y),
    the response to u alone (G_p u_k of (5.34)) and the output with state noise but no
    measurement noise. Controllers with n_d = 0 ignore them.
    """

    A: jax.Array            # (n_x, n_x)
    B: jax.Array            # (n_x, n_u)
    C: jax.Array            # (n_y, n_x)
    Gamma: jax.Array        # (n_x, n_w)
    Lw: jax.Array           # (n_w, n_w), Lw Lwᵀ = Q_w
    Lv: jax.Array           # (n_y, n_y), Lv Lvᵀ = R_v
    N: int = eqx.field(static=True)
    n_u: int = eqx.field(static=True)
    n_y: int = eqx.field(static=True)
    n_w: int = eqx.field(static=True)
    n_d: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)

    def reset(self, key, k):
        """x(0) = 0 and batch k's draws: w = ξ_w Lwᵀ, v = ξ_v Lvᵀ from ``split(key)``; w enters as Γw."""
        del k
        kw, kv = jax.random.split(key)
        w = jax.random.normal(kw, (self.N, self.n_w)) @ self.Lw.T
        v = jax.random.normal(kv, (self.N + 1, self.n_y)) @ self.Lv.T
        return StochasticPlantState(jnp.zeros((2, self.A.shape[0])), w @ self.Gamma.T, v)

    def output(self, state, t):
        y = self.C @ state.X[0]
        return y + state.v[t], y

    def measured_disturbance(self, state, t):
        del t
        return (state.X[::-1] @ self.C.T).ravel()

    def step(self, state, u, t):
        noise = jnp.zeros_like(state.X).at[0].set(state.Gw[t])
        X = state.X @ self.A.T + (self.B @ u)[None, :] + noise
        return StochasticPlantState(X, state.Gw, state.v)


def stochastic_plant(A, B, C, Gamma, Qw, Rv, N: int, *, dt: float = 1.0) -> StochasticPlant:
    """Validate (A, B, C, Γ) and the noise covariances Q_w (n_w), R_v (n_y) of (5.32).

    Q_w may be singular (PSD), R_v must be positive definite; scalars mean times I,
    vectors a diagonal. ``dt`` is the sampling interval (units of the model).

    Example:
        >>> plant = stochastic_plant([[0.9]], [[1.0]], [[1.0]], [[1.0]], 0.01, 1.5, N=50)
        >>> ym, yt, d = jl.open_loop(plant, jnp.ones((50, 1)), jax.random.key(0), 1)
    """
    check_x64()
    A = as_matrix(A, "A")
    n = A.shape[0]
    if A.shape != (n, n):
        raise ValueError(f"A must be square, got {A.shape}")
    B, C, G = as_matrix(B, "B"), as_matrix(C, "C"), as_matrix(Gamma, "Gamma")
    if B.shape[0] != n or C.shape[1] != n or G.shape[0] != n:
        raise ValueError("B and Gamma need n_x rows and C n_x columns (n_x = A.shape[0])")
    N = as_positive_int(N, "N")
    if not (isinstance(dt, (int, float)) and dt > 0):
        raise ValueError(f"dt must be a positive number, got {dt!r}")
    Qw = as_weight(Qw, G.shape[1], "Qw")
    Rv = as_weight(Rv, C.shape[0], "Rv", definite=True)
    q = C.shape[0]
    return StochasticPlant(jnp.asarray(A), jnp.asarray(B), jnp.asarray(C), jnp.asarray(G),
                           psd_sqrt(jnp.asarray(Qw)), psd_sqrt(jnp.asarray(Rv)), N, B.shape[1], q,
                           G.shape[1], 2 * q, float(dt))
