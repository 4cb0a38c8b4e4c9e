"""Shared pieces of the Chapter 4 experiments: the systems of Examples 1–3, the step
disturbance of (4.69) for jl.LinearPlant, and helpers."""

from __future__ import annotations

import time

import jax
import numpy as np

import jilmpc as jl
from jilmpc.systems import StateSpace, observable_form, polymul, tf2ss

# Example 1/3 (4.69)-(4.72) and Example 2 (4.73)-(4.76): reference points.
TIMES = (20, 40, 60, 70, 80, 100)
VALUES = (0.0, 5.0, -3.0, -3.0, 3.0, 0.0)
POINTS = [[(t, v) for t, v in zip(TIMES, VALUES, strict=True)]]


def siso(gain: float, tau1: float, tau2: float, dt: float = 1.0) -> StateSpace:
    """gain / ((tau1 s + 1)(tau2 s + 1)) discretised by ZOH, in observable canonical form.

    The thesis does not print the realization behind its Kalman covariances and its
    ILO gain L = Cᵀ(CCᵀ)⁻¹ (§4.4.1), and both depend on it: in jl.tf2ss's scaled
    realization (C ≈ [0.0056, 0]) diag(0.1, 0.1) is tiny in output units, the filter
    is slow and the ILO's y^e grows ‖I − GᵉL‖₂ = 2.6× per batch before it vanishes; in
    this form (y = x_1) Example 1 converges in a few iterations and ‖I − GᵉL‖₂ = 0.013.
    """
    return observable_form(tf2ss([[[gain]]], [[polymul([tau1, 1.0], [tau2, 1.0])]], dt=dt))


def first_order_step(size: float, start: int, tau: float, N: int, dt: float = 1.0) -> np.ndarray:
    """Output of 1/(tau s + 1) (ZOH) driven by a step of ``size`` at t = ``start``: (N+1,)."""
    a = np.exp(-dt / tau)
    w = np.zeros(N + 1)
    for t in range(N):
        w[t + 1] = a * w[t] + (1.0 - a) * (size if t >= start else 0.0)
    return w


def step_disturbance(size: float, at: int, batches) -> tuple:
    """The output disturbance of (4.69): a step of ``size`` from t = ``at`` through 1/(5s+1)
    (ZOH), in the listed batches only, as a ``disturbances=`` tuple for jl.LinearPlant."""
    batches = [int(b) for b in batches]
    if not batches:
        return ()
    return (jl.Disturbance(float(size), at=int(at), through=([1.0], [5.0, 1.0]), batches=batches),)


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
