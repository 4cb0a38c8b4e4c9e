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

from ..status import NONFINITE, SOLVED
from .exogenous import Exogenous, PlantState

__all__ = ["AbstractPlant", "ExogenousPlant", "open_loop"]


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
        status(state) -> int32 scalar: the ``jilmpc.status`` code of the step that made
            ``state`` (default ``SOLVED``). A plant that cannot advance (an integrator out
            of steps) returns a finite state (e.g. the previous one held) and reports
            ``PLANT_FAILED`` here; :func:`jilmpc.simulate` records it at that step. It must
            not raise inside jit.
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

    def status(self, state) -> jax.Array:
        """Status code (int32) of the step that produced ``state``; plants that can fail override."""
        del state
        return jnp.int32(SOLVED)

    @property
    def forward_mode(self) -> bool:
        """Whether forward-mode derivatives (``jax.jvp``) pass through :meth:`step` and
        :meth:`output` (default True). A plant with a reverse-only ``custom_vjp`` inside says
        False; :func:`jilmpc.closed_loop_loss` then differentiates in reverse mode."""
        return True


class ExogenousPlant(AbstractPlant):
    """A plant whose disturbances and noise are an :class:`~jilmpc.plants.Exogenous` drawn
    in ``reset``: x(t+1) = advance(x, u + w^u(t), t) + w^x(t) + state disturbances,
    y = measure(x) + output disturbances, y_meas = y + n(t), x(0) = x0 in every batch.

    Subclasses give ``x0``, ``exo``, ``measure(x) -> (n_y,)`` and ``advance(x, u, t)``
    (the state after sampling interval t under the input u held over it).
    """

    x0: AbstractVar[jax.Array]
    exo: AbstractVar[Exogenous]

    @abc.abstractmethod
    def measure(self, x) -> jax.Array:
        """The disturbance- and noise-free output y(x) (n_y,)."""

    @abc.abstractmethod
    def advance(self, x, u, t) -> jax.Array:
        """x(t+1) from x(t) under u (n_u,) held over [t, t+1)·dt (no state noise)."""

    def advance_status(self, x, u, t):
        """(x(t+1), status code): :meth:`advance` and ``SOLVED``; plants that can fail
        to advance override this (returning a finite x and ``PLANT_FAILED``)."""
        return self.advance(x, u, t), jnp.int32(SOLVED)

    @property
    def n_x(self) -> int:
        return self.x0.shape[0]

    @property
    def n_d(self) -> int:
        return self.exo.n_d

    @property
    def disturbances(self) -> tuple:
        return self.exo.disturbances

    def reset(self, key, k) -> PlantState:
        """State at t = 0 of batch k (1-based, may be traced): x0 and this batch's draws."""
        return self.exo.reset(self.x0, key, k)

    def output(self, state: PlantState, t):
        """(y_meas, y_true) at time t (0..N), each (n_y,)."""
        y = self.measure(state.x) + state.y_dist[t]
        return y + state.y_noise[t], y

    def measured_disturbance(self, state: PlantState, t) -> jax.Array:
        """The measured disturbances d(t) (n_d,) (filtered signals of ``measured=True`` ones)."""
        return state.d_meas[t]

    def step(self, state: PlantState, u, t) -> PlantState:
        """Advance t → t+1 with u(t) (n_u,) plus input noise held; state noise added after."""
        u = jnp.reshape(jnp.asarray(u, dtype=self.x0.dtype), (self.n_u,)) + state.u_noise[t]
        x, code = self.advance_status(state.x, u, t)
        return eqx.tree_at(lambda s: (s.x, s.status), state, (x + state.x_add[t], code))

    def status(self, state: PlantState) -> jax.Array:
        """The status of the last step: ``NONFINITE`` if x is not finite, ``PLANT_FAILED`` if
        the plant could not advance, else ``SOLVED``."""
        return jnp.where(jnp.all(jnp.isfinite(state.x)), state.status, jnp.int32(NONFINITE))


def open_loop(plant: AbstractPlant, u, key, k):
    """One batch k of ``plant`` under the fixed input u (N, n_u).

    Returns:
        (y_meas, y_true, d): (N+1, n_y), (N+1, n_y), (N+1, n_d) at t = 0..N.

    Example:
        >>> plant = jl.LinearPlant(jl.StateSpace([[0.5]], [[1.0]], [[1.0]], dt=1.0), N=3)
        >>> ym, yt, d = open_loop(plant, jnp.ones((plant.N, plant.n_u)), jax.random.key(0), 1)
        >>> np.round(yt[:, 0], 6), d.shape
        (Array([0.  , 1.  , 1.5 , 1.75], dtype=float64), (4, 0))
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
