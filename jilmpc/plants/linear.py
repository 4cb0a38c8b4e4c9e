"""Linear batch plants x(t+1) = A x + B u, y = C x, with disturbances and noise."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._misc import as_matrix, as_positive_int, check_x64, concrete
from ..estimation import Noise
from ..systems import StateSpace, tf2ss
from .base import ExogenousPlant
from .exogenous import Exogenous

__all__ = ["LinearPlant"]


def _as_plant_system(sys, dt) -> StateSpace:
    if isinstance(sys, StateSpace):
        if dt is not None and float(dt) != sys.dt:
            raise ValueError(f"dt={dt} differs from the StateSpace's dt={sys.dt}")
        return sys
    if isinstance(sys, (tuple, list)) and len(sys) in (2, 3):
        if len(sys) == 3:
            num, den, dt3 = sys
            if dt is not None and float(dt) != float(dt3):
                raise ValueError(f"dt={dt} differs from the transfer function's dt={dt3}")
            dt = dt3
        else:
            num, den = sys
        if dt is None:
            raise ValueError("a transfer-function plant needs a sampling interval: (num, den, dt) or dt=")
        return tf2ss(num, den, float(dt))
    raise TypeError("sys must be a jilmpc.StateSpace or a continuous transfer function (num, den, dt)")


class LinearPlant(ExogenousPlant):
    """Linear batch plant with repetitive / non-repetitive disturbances and noise.

    ``x(t+1) = A x(t) + B (u(t) + w^u(t)) + w^x(t) + Σ state disturbances``,
    ``y(t) = C x(t) + Σ output disturbances``, ``y_meas(t) = y(t) + n(t)``, x(0) = x0 in
    every batch. The noises are drawn in :meth:`reset` from its key: w^x ~ N(0, Q_x)
    (n_x), w^u ~ N(0, Q_u) (n_u; zero unless given), n ~ N(0, R_n) (n_y), white in t and
    independent across batches. Disturbances are :class:`~jilmpc.plants.Disturbance`
    modules. A :class:`~jilmpc.plants.AbstractPlant`; every method is jit/vmap-able (k and
    key traced).

    Args:
        sys: a discrete :class:`~jilmpc.systems.StateSpace`, or a continuous transfer
            function ``(num, den, dt)`` (python-control's ``num[i][j]`` convention,
            discretised by ZOH with :func:`~jilmpc.systems.tf2ss`).
        N: batch length (samples); u(t), t = 0..N−1, y(t), t = 0..N.
        x0: initial state (n_x,) of every batch (default zeros).
        disturbances: a sequence of :class:`~jilmpc.plants.Disturbance`.
        noise: :class:`~jilmpc.estimation.Noise` (Qx on the plant state, Qu on the input,
            Rn on the measurement) or ``None`` for a noise-free plant.
        dt: sampling interval when ``sys`` is ``(num, den)``.

    Example:
        >>> den = [15.0, 8.0, 1.0]                                         # (5s+1)(3s+1)
        >>> plant = LinearPlant(([0.8], den, 0.25), N=160, disturbances=(
        ...     jl.Disturbance(1.0, through=([0.2], [2, 1])),             # d¹, every batch
        ...     jl.Disturbance(1.0, at=40, through=([0.2], [3, 1]), batches=11)))  # d², batch 11
        >>> s = plant.reset(jax.random.key(0), 1)
        >>> y_meas, y_true = plant.output(s, 0)
        >>> y_meas.shape, plant.n_x
        ((1,), 2)
    """

    A: jax.Array
    B: jax.Array
    C: jax.Array
    Bd: jax.Array
    x0: jax.Array
    exo: Exogenous
    N: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)

    def __init__(self, sys, N: int, *, x0=None, disturbances=(), noise: Noise | None = None, dt=None):
        check_x64()
        sys = _as_plant_system(sys, dt)
        self.N = as_positive_int(N, "N")
        self.dt = float(sys.dt)
        self.A, self.B, self.C, self.Bd = sys.A, sys.B, sys.C, sys.Bd
        n_x, n_u, n_y = sys.n_x, sys.n_u, sys.n_y
        if x0 is None:
            self.x0 = jnp.zeros(n_x)
        else:
            self.x0 = jnp.asarray(as_matrix(x0, "x0", shape=(n_x,), ndim=1)
                                  if concrete(x0) is not None else x0, dtype=float)
        self.exo = Exogenous(disturbances, noise, self.N, self.dt, n_x, n_u, n_y, sys.Bd)

    @property
    def n_u(self) -> int:
        return self.B.shape[1]

    @property
    def n_y(self) -> int:
        return self.C.shape[0]

    @property
    def system(self) -> StateSpace:
        """The plant's (A, B, C, Bd) as a StateSpace."""
        return StateSpace(self.A, self.B, self.C, dt=self.dt, Bd=self.Bd if self.Bd.shape[1] else None)

    def measure(self, x) -> jax.Array:
        """y = C x (n_y,)."""
        return self.C @ x

    def advance(self, x, u, t) -> jax.Array:
        """x(t+1) = A x + B u."""
        return self.A @ x + self.B @ u
