"""Shared pieces of the Chapter 4 experiments: the systems of Examples 1–3, a linear
plant with an additive output disturbance in chosen batches, and figure helpers."""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jilmpc.systems import StateSpace, polymul, tf2ss

# Example 1/3 (4.69)-(4.72) and Example 2 (4.73)-(4.76): reference points.
TIMES = (20, 40, 60, 70, 80, 100)
VALUES = (0.0, 5.0, -3.0, -3.0, 3.0, 0.0)
POINTS = [[(t, v) for t, v in zip(TIMES, VALUES, strict=True)]]


def siso(gain: float, tau1: float, tau2: float, dt: float = 1.0) -> StateSpace:
    """gain / ((tau1 s + 1)(tau2 s + 1)) discretised by ZOH."""
    return tf2ss([[[gain]]], [[polymul([tau1, 1.0], [tau2, 1.0])]], dt=dt)


def first_order_step(size: float, start: int, tau: float, N: int, dt: float = 1.0) -> np.ndarray:
    """Output of 1/(tau s + 1) (ZOH) driven by a step of ``size`` at t = ``start``: (N+1,)."""
    a = np.exp(-dt / tau)
    w = np.zeros(N + 1)
    for t in range(N):
        w[t + 1] = a * w[t] + (1.0 - a) * (size if t >= start else 0.0)
    return w


class PlantState(eqx.Module):
    x: jax.Array
    k: jax.Array


class DisturbedLinearPlant(eqx.Module):
    """Linear plant y = C x + w(t) with an additive output disturbance w in some batches.

    Implements the plant protocol of :mod:`jilmpc.plants` (noise-free, as the
    thesis's Chapter 4 examples). ``signal`` (N+1, n_y) is added to y(t) in every
    batch listed in ``batches`` (1-based); e.g. a step through 1/(5s+1) (4.69).
    """

    sys: StateSpace
    signal: jax.Array
    batches: jax.Array
    N: int = eqx.field(static=True)
    n_u: int = eqx.field(static=True)
    n_y: int = eqx.field(static=True)
    n_d: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)

    def __init__(self, sys, N, signal=None, batches=()):
        self.sys, self.N = sys, int(N)
        self.n_u, self.n_y, self.n_d, self.dt = sys.n_u, sys.n_y, 0, sys.dt
        sig = np.zeros((N + 1, sys.n_y)) if signal is None else np.asarray(signal, float)
        self.signal = jnp.asarray(sig.reshape(N + 1, sys.n_y))
        self.batches = jnp.asarray(np.asarray(list(batches) or [-1], dtype=np.int32))

    def reset(self, key, k):
        del key
        return PlantState(x=jnp.zeros(self.sys.n_x), k=jnp.asarray(k, jnp.int32))

    def output(self, state, t):
        on = jnp.any(self.batches == state.k)
        y = self.sys.C @ state.x + jnp.where(on, self.signal[t], 0.0)
        return y, y

    def measured_disturbance(self, state, t):
        del state, t
        return jnp.zeros((0,))

    def step(self, state, u, t):
        del t
        return PlantState(x=self.sys.A @ state.x + self.sys.B @ jnp.asarray(u), k=state.k)


def point_errors(rec_y, points, n_y: int) -> np.ndarray:
    """(K, n_pts) errors r̃ − y_k at the reference points from true outputs (K, N+1, n_y)."""
    Y = np.asarray(rec_y)
    out = []
    for i, pts in enumerate(points):
        for t, v in pts:
            out.append(v - Y[:, t, i])
    return np.stack(out, axis=1)


def timed(fn, *args, repeat: int = 1):
    """(result, seconds per call after compilation) of a jitted function."""
    res = jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    for _ in range(repeat):
        res = jax.block_until_ready(fn(*args))
    return res, (time.perf_counter() - t0) / repeat
