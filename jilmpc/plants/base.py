"""The plant protocol (:class:`AbstractPlant`) and the one open-loop batch.

A plant is an ``eqx.Module`` that subclasses :class:`AbstractPlant`: its sizes are
static, its methods are pure and jit/vmap/grad-able (batch number ``k`` and ``key`` may
be traced). :func:`jilmpc.simulate` accepts any subclass.
"""


import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from equinox import AbstractVar
from jax import lax

__all__ = ["AbstractPlant", "open_loop"]


class AbstractPlant(eqx.Module):
    """A batch plant: reset at t = 0 of every batch, measured at t = 0..N, driven by
    u(t), t = 0..N−1, held over each sampling interval.

    Sizes (static): ``N`` samples per batch, ``n_u`` inputs, ``n_y`` outputs, ``n_d``
    measured disturbances, ``dt`` sampling interval.

    Methods:
        reset(key, k) -> state: batch k (1-based; 0 is the zero-input batch) at t = 0;
            draws that batch's noise and switches its disturbances.
        output(state, t) -> (y_meas, y_true): (n_y,) each, t in 0..N.
        measured_disturbance(state, t) -> (n_d,) (default: no measured disturbance).
        step(state, u, t) -> state: advance t → t+1 with u (n_u,) held (ZOH).
    """

    N: AbstractVar[int]
    n_u: AbstractVar[int]
    n_y: AbstractVar[int]
    n_d: AbstractVar[int]
    dt: AbstractVar[float]

    @abc.abstractmethod
    def reset(self, key, k):
        """State at t = 0 of batch k."""

    @abc.abstractmethod
    def output(self, state, t):
        """(y_meas, y_true) at time t, each (n_y,)."""

    @abc.abstractmethod
    def step(self, state, u, t):
        """State at t + 1 from u(t) (n_u,) held over [t, t+1)·dt."""

    def measured_disturbance(self, state, t) -> jax.Array:
        """Measured disturbances d(t) (n_d,); plants with n_d > 0 override this."""
        del state, t
        return jnp.zeros((self.n_d,))


def open_loop(plant: AbstractPlant, u, key, k):
    """One batch k of ``plant`` under the fixed input u (N, n_u).

    Returns:
        (y_meas, y_true, d): (N+1, n_y), (N+1, n_y), (N+1, n_d) at t = 0..N.

    Example:
        >>> ym, yt, d = open_loop(plant, jnp.zeros((plant.N, plant.n_u)), jax.random.key(0), 1)
    """
    N = plant.N
    state = plant.reset(key, k)

    def body(s, tu):
        t, ut = tu
        ym, yt = plant.output(s, t)
        d = jnp.reshape(plant.measured_disturbance(s, t), (plant.n_d,))
        return plant.step(s, ut, t), (ym, yt, d)

    sN, (ym, yt, d) = lax.scan(body, state, (jnp.arange(N, dtype=jnp.int32), jnp.asarray(u)))
    tN = jnp.int32(N)
    ymN, ytN = plant.output(sN, tN)
    dN = jnp.reshape(plant.measured_disturbance(sN, tN), (plant.n_d,))
    return (jnp.concatenate([ym, ymN[None]]), jnp.concatenate([yt, ytN[None]]),
            jnp.concatenate([d, dN[None]]))
