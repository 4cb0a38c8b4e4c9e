"""The thesis's reactors as :class:`~jilmpc.plants.ODEPlant` s: the batch reactor
(2.72)-(2.73) and the semi-batch reactor (4.78), each with its equations and parameters
here once; the Arrhenius terms e^{−E/(RT)} take T in K.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._misc import as_matrix, concrete
from ..estimation import Noise
from .ode import ODEPlant

__all__ = ["BatchReactor", "FeedGate", "SemiBatchReactor"]

KELVIN = 273.15

BATCH_REACTOR_PARAMS = dict(UA=0.09, dHV=-1.64, k0=2.53e19, E_R=13550.0)
SEMI_BATCH_PARAMS = dict(T_feed=308.0, CB_feed=0.9, UA_rhoCp=3.75, k10=5.0969e16, k20=2.2391e17,
                         E1_R=12305.0, E2_R=13450.0, dH1_rhoCp=-28.5, dH2_rhoCp=-20.5)


def batch_reactor_field(s, x, u, p):
    """(2.72): x = [T (°C), C_A (mol/L)], u = [T_j (°C)]; per minute.

    ``dT/dt = −UA (T − T_j) − dHV k0 e^{−E_R/T_K} C_A²``, ``dC_A/dt = −k0 e^{−E_R/T_K} C_A²``,
    T_K = T + 273.15 K (UA = UA/(M C_p), dHV = ΔH V/(M C_p); the thesis prints e^{E/RT},
    e^{−E/RT} is meant). The state stays in °C as in the thesis: the integrator's
    tolerances apply to T in °C.
    """
    del s
    T, CA = x[0], x[1]
    r = p["k0"] * jnp.exp(-p["E_R"] / (T + KELVIN)) * CA**2
    return jnp.stack([-p["UA"] * (T - u[0]) - p["dHV"] * r, -r])


def semi_batch_field(s, x, u, p):
    """(4.78): x = [T (K), C_A, C_B, C_C (mol/L), V (L)], u = [Q_feed (L/min), T_j (K)].

    A + B → C (r1), B + C → D (r2), B fed at CB_feed and T_feed; per minute.
    """
    del s
    T, CA, CB, CC, V = x[0], x[1], x[2], x[3], x[4]
    Q, Tj = u[0], u[1]
    r1 = p["k10"] * jnp.exp(-p["E1_R"] / T) * CA * CB
    r2 = p["k20"] * jnp.exp(-p["E2_R"] / T) * CB * CC
    dil = Q / V
    dT = (dil * (p["T_feed"] - T) - p["UA_rhoCp"] / V * (T - Tj)
          - p["dH1_rhoCp"] * r1 - p["dH2_rhoCp"] * r2)
    dCA = -dil * CA - r1
    dCB = dil * (p["CB_feed"] - CB) - r1 - r2
    dCC = -dil * CC + r1 - r2
    return jnp.stack([dT, dCA, dCB, dCC, Q])


def batch_reactor_output(x):
    """y = [T] (°C)."""
    return x[:1]


def semi_batch_output(x):
    """y = [T (K), V·C_C (mol)]."""
    return jnp.stack([x[0], x[4] * x[3]])


class FeedGate(eqx.Module):
    """Closes input ``channel`` on every sampling interval that starts before ``opens_at``.

    A gate for :class:`~jilmpc.plants.ODEPlant`: ``gate(u, s)`` with s the interval's start.

    Example:
        >>> FeedGate(31.0)(jnp.array([1.0, 300.0]), 30.0)
        Array([  0., 300.], dtype=float64)
    """

    opens_at: float = eqx.field(static=True)
    channel: int = eqx.field(static=True, default=0)

    def __call__(self, u, s):
        open_ = s >= self.opens_at - 1e-9
        return u.at[self.channel].set(jnp.where(open_, u[self.channel], 0.0))


def _scalars(names_values, positive=()) -> dict:
    out = {}
    for name, v in names_values:
        c = concrete(v)
        if c is not None and (c[0].ndim != 0 or not np.isfinite(c[0])):
            raise ValueError(f"{name} must be a finite scalar, got {v!r}")
        if c is not None and name in positive and c[0] < 0:
            raise ValueError(f"{name} must be ≥ 0, got {float(c[0])}")
        out[name] = jnp.asarray(v, dtype=float)
    return out


def BatchReactor(N: int = 100, *, dt: float = 1.0, UA=0.09, dHV=-1.64, k0=2.53e19, E_R=13550.0,
                 T0=25.0, CA0=0.9, u_offset=0.0, y_offset=0.0, disturbances=(),
                 noise: Noise | None = None, solver: diffrax.AbstractSolver | None = None,
                 rtol: float = 1e-8, atol: float = 1e-8, max_steps: int = 4096) -> ODEPlant:
    """Jacketed batch reactor with a second-order exothermic reaction A → B, (2.72)-(2.73).

    Input u = T_j (jacket temperature, manipulated directly), output y = T (reactor
    temperature), minutes; the signals are in °C like the thesis: u = T_j − ``u_offset``,
    y = T − ``y_offset`` (both default 0 °C; with 25 they match the identified model
    (2.74)). The state is [T (°C), C_A (mol/L)]. Each step integrates
    :func:`batch_reactor_field` over one interval with T_j held by diffrax (``solver``,
    default Tsit5: the reaction is fast only while C_A lasts and non-stiff at these
    parameters; diffrax.Kvaerno5() for hotter regimes). Disturbances and noise as in
    :class:`~jilmpc.plants.ODEPlant` (Qx on [T, C_A], Qu on T_j, Rn on T).

    Args:
        N: batch length (samples); dt: sampling interval (min, default 1).
        UA: UA/(M C_p) (1/min, 0.09); dHV: ΔH V/(M C_p) (K L/mol, −1.64);
        k0: (L/(mol min), 2.53e19); E_R: E/R (K, 13 550 as in (2.73); (3.31) prints 13 500);
        T0: T(0) (°C, 25); CA0: C_A(0) (mol/L, 0.9).

    Returns:
        an :class:`~jilmpc.plants.ODEPlant` (n_u = n_y = 1).

    Example:
        >>> plant = BatchReactor(N=100, u_offset=25.0, y_offset=25.0)
        >>> s = plant.reset(jax.random.key(0), 1)
        >>> s = plant.step(s, jnp.array([1.0]), 0)           # T_j = 26 °C for a minute
        >>> y_meas, y_true = plant.output(s, 1)              # T − 25 °C
    """
    v = _scalars((("UA", UA), ("dHV", dHV), ("k0", k0), ("E_R", E_R), ("T0", T0), ("CA0", CA0),
                  ("u_offset", u_offset), ("y_offset", y_offset)),
                 positive=("UA", "k0", "E_R", "CA0"))
    c = concrete(v["T0"])
    if c is not None and c[0] <= -KELVIN:
        raise ValueError(f"T0 is in °C and must be above −273.15, got {float(c[0])}")
    params = {name: v[name] for name in BATCH_REACTOR_PARAMS}
    return ODEPlant(batch_reactor_field, jnp.stack([v["T0"], v["CA0"]]), N=N, dt=dt, n_u=1,
                    output=batch_reactor_output, params=params, u_offset=v["u_offset"],
                    y_offset=v["y_offset"], disturbances=disturbances, noise=noise,
                    solver=solver, rtol=rtol, atol=atol, max_steps=max_steps)


def SemiBatchReactor(*, N: int = 100, dt: float = 1.0, feed_start: float = 31.0, x0=None,
                     u_offset=None, y_offset=None, disturbances=(), noise: Noise | None = None,
                     solver: diffrax.AbstractSolver | None = None, rtol: float = 1e-8,
                     atol: float = 1e-8, max_steps: int = 4096, **params) -> ODEPlant:
    """Jacketed semi-batch reactor with series-parallel reactions A+B→C, B+C→D (4.78).

    States x = [T, C_A, C_B, C_C, V] (K, mol/L, mol/L, mol/L, L); inputs
    u = [Q_feed (L/min), T_j (K)]; outputs y = [T, V·C_C] (K, mol). The feed is closed
    before ``feed_start`` (31 min): :class:`FeedGate` sets Q_feed to zero on every sampling
    interval that starts before it, whatever the controller asks for. Each step
    integrates :func:`semi_batch_field` over one interval with the input held (diffrax,
    Tsit5 by default, adaptive steps).

    Parameters are the thesis's (Example 4, §4.4.4, after [91]): ``T_feed``, ``CB_feed``,
    ``UA_rhoCp``, ``k10``, ``k20``, ``E1_R``, ``E2_R``, ``dH1_rhoCp``, ``dH2_rhoCp`` as
    keywords override them. ``noise``: a :class:`~jilmpc.estimation.Noise` (the thesis's
    plant is noise-free).

    Deviation variables: the protocol's input is u − ``u_offset`` and its output
    y − ``y_offset``; a controller on the linear deviation model (4.79) (batch 0 u ≡ 0,
    u(−1) = 0) uses ``SemiBatchReactor(u_offset=[0, 298.15], y_offset=[298.15, 0])``.
    Both default to zero (absolute variables).

    Returns:
        an :class:`~jilmpc.plants.ODEPlant` (n_u = n_y = 2).

    Example:
        >>> plant = SemiBatchReactor()
        >>> s = plant.reset(jax.random.key(0), 1)
        >>> s = plant.step(s, jnp.array([1.0, 300.0]), 0)
        >>> y_meas, y_true = plant.output(s, 1)
    """
    unknown = set(params) - set(SEMI_BATCH_PARAMS)
    if unknown:
        raise TypeError(f"SemiBatchReactor got unknown parameters {sorted(unknown)}; valid: "
                        f"{', '.join(SEMI_BATCH_PARAMS)}")
    p = _scalars(({**SEMI_BATCH_PARAMS, **params}).items())
    x0 = as_matrix([298.0, 1.0, 0.0, 0.0, 50.0] if x0 is None else x0, "x0", shape=(5,), ndim=1)
    if x0[0] <= 0 or x0[4] <= 0:
        raise ValueError("x0 must have a positive temperature T (K) and volume V (L)")
    u_offset = as_matrix(np.zeros(2) if u_offset is None else u_offset, "u_offset", shape=(2,), ndim=1)
    y_offset = as_matrix(np.zeros(2) if y_offset is None else y_offset, "y_offset", shape=(2,), ndim=1)
    return ODEPlant(semi_batch_field, jnp.asarray(x0), N=N, dt=dt, n_u=2, output=semi_batch_output,
                    params=p, gate=FeedGate(float(feed_start)), u_offset=u_offset, y_offset=y_offset,
                    disturbances=disturbances, noise=noise, solver=solver, rtol=rtol, atol=atol,
                    max_steps=max_steps)
