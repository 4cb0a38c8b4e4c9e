"""Step-test identification of a second-order discrete model, as (2.74) from the reactor.

Generic: the response comes from a callable u ↦ y or as arrays (running a step test on
a plant with a given hold is :func:`jilmpc.plants.step_test`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._misc import as_positive_int
from ..systems import StateSpace

__all__ = ["ARXModel", "arx_second_order", "identify_second_order"]


class ARXModel(NamedTuple):
    """A discrete second-order model y(t) = (b1 z + b2)/(z² + a1 z + a2) u(t) from least squares.

    num = (b1, b2), den = (1, a1, a2) in powers of z; dt the sampling interval; sys its
    :class:`~jilmpc.systems.StateSpace` in controller canonical form
    (A = [[−a1, −a2], [1, 0]], B = [1, 0]ᵀ, C = [b1, b2]); rms the fit's residual RMS.

    Example:
        >>> sys = jl.StateSpace([[1.2, -0.35], [1.0, 0.0]], [[1.0], [0.0]], [[0.1, 0.05]])
        >>> m = ARXModel(num=(0.1, 0.05), den=(1.0, -1.2, 0.35), dt=1.0, sys=sys, rms=0.0)
        >>> round(m.gain, 6)                        # (b1 + b2)/(1 + a1 + a2) = 0.15/0.15
        1.0
    """

    num: tuple
    den: tuple
    dt: float
    sys: StateSpace
    rms: float

    @property
    def gain(self) -> float:
        """Steady-state gain (b1 + b2)/(1 + a1 + a2)."""
        return (self.num[0] + self.num[1]) / (1.0 + self.den[1] + self.den[2])


def arx_second_order(u, y, dt: float = 1.0) -> ARXModel:
    """Least-squares fit of y(t+1) = −a1 y(t) − a2 y(t−1) + b1 u(t) + b2 u(t−1).

    Args:
        u: (n,) input deviations u(0..n−1) (u(−1) = 0); y: (n+1,) output deviations
            y(0..n) with y(0) = 0 (y(−1) = 0), e.g. a step response.
        dt: sampling interval.

    Returns:
        :class:`ARXModel`.

    Example:
        The step response of y(t+1) = 1.2 y(t) − 0.35 y(t−1) + 0.1 u(t) + 0.05 u(t−1):

        >>> y = np.zeros(21)
        >>> for t in range(20):
        ...     y[t + 1] = 1.2 * y[t] - 0.35 * (y[t - 1] if t else 0.0) + 0.1 + (0.05 if t else 0.0)
        >>> m = arx_second_order(np.ones(20), y, dt=1.0)
        >>> np.round(m.den, 6), np.round(m.num, 6), m.sys.n_x
        (array([ 1.  , -1.2 ,  0.35]), array([0.1 , 0.05]), 2)
    """
    u = np.asarray(u, dtype=np.float64).reshape(-1)
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    n = u.size
    if y.size != n + 1:
        raise ValueError(f"y must have len(u) + 1 = {n + 1} samples, got {y.size}")
    if n < 4:
        raise ValueError("need at least 4 samples for a second-order fit")
    yp = np.concatenate([[0.0], y])  # yp[t+1] = y(t), yp[0] = y(−1) = 0
    up = np.concatenate([[0.0], u])
    Phi = np.column_stack([-yp[1 : n + 1], -yp[0:n], up[1 : n + 1], up[0:n]])
    theta, *_ = np.linalg.lstsq(Phi, y[1:], rcond=None)
    a1, a2, b1, b2 = (float(v) for v in theta)
    rms = float(np.sqrt(np.mean((Phi @ theta - y[1:]) ** 2)))
    sys = StateSpace([[-a1, -a2], [1.0, 0.0]], [[1.0], [0.0]], [[b1, b2]], dt=float(dt))
    return ARXModel(num=(b1, b2), den=(1.0, a1, a2), dt=float(dt), sys=sys, rms=rms)


def identify_second_order(response, step: float = 1.0, *, u0: float = 0.0, n_samples: int = 40,
                          baseline: bool = True, dt: float = 1.0) -> ARXModel:
    """Step-test identification of a second-order discrete model like (2.74).

    Steps the input from ``u0`` to ``u0 + step`` at t = 0 (the thesis: T_j from 25 °C to
    26 °C, 1-min samples), forms the deviation Δy (minus the response to u ≡ ``u0`` if
    ``baseline``, so that a drift of the plant's own is not attributed to the input; else
    minus y(0)) and fits :func:`arx_second_order` by least squares.

    Args:
        response: a callable ``f(u) -> y`` mapping an (n,) input sequence u(0..n−1) to the
            (n+1,) output y(0..n); or the (n+1,) step response itself (an array, then
            ``baseline`` is not available and n = len − 1).
        step: step size in input units. u0: the input without the step.
        n_samples: number of samples n of the test (for a callable).
        baseline: subtract the response to the constant input ``u0`` (callable only).
        dt: sampling interval of the samples.

    Returns:
        :class:`ARXModel` (``.num``, ``.den``, ``.sys`` a :class:`~jilmpc.systems.StateSpace`).

    Example:
        A plant given as a function of its input sequence (here the ARX model of
        :func:`arx_second_order`'s example, plus a constant offset the baseline removes):

        >>> def plant(u):
        ...     y = np.full(len(u) + 1, 3.0)
        ...     for t in range(len(u)):
        ...         y[t + 1] = (3.0 + 1.2 * (y[t] - 3.0) - 0.35 * (y[t - 1] - 3.0 if t else 0.0)
        ...                     + 0.1 * u[t] + 0.05 * (u[t - 1] if t else 0.0))
        ...     return y
        >>> m = identify_second_order(plant, step=1.0, u0=0.0)
        >>> np.round(m.den, 6), np.round(m.num, 6), round(m.gain, 6)
        (array([ 1.  , -1.2 ,  0.35]), array([0.1 , 0.05]), 1.0)
    """
    try:
        step, u0 = float(step), float(u0)
    except (TypeError, ValueError) as exc:
        raise TypeError("step and u0 must be numbers (a single-input step test)") from exc
    if callable(response):
        n = as_positive_int(n_samples, "n_samples", minimum=4)
        y = np.asarray(response(np.full(n, u0 + step)), dtype=np.float64).reshape(-1)
        if y.size != n + 1:
            raise ValueError(f"response(u) must return n_samples + 1 = {n + 1} outputs y(0..n) "
                             f"for one output, got {y.size}")
        if baseline:
            y = y - np.asarray(response(np.full(n, u0)), dtype=np.float64).reshape(-1)
        else:
            y = y - y[0]
    else:
        try:
            y = np.asarray(response, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise TypeError("response must be a callable f(u) -> y or the (n+1,) step response "
                            f"as an array, got {type(response).__name__}") from exc
        y = y - y[0]
        n = y.size - 1
    return arx_second_order(np.full(n, step), y, dt)
