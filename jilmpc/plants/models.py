"""Models from a plant: linearisation at an operating point and step-test identification,
both returning a :class:`~jilmpc.systems.StateSpace` (the latter inside an ARXModel).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._misc import as_positive_int
from ..identification.step_test import ARXModel, identify_second_order
from ..systems import StateSpace, c2d, incremental, linearize, minimal_realization
from .linear import LinearPlant
from .ode import MapPlant, ODEPlant

__all__ = ["linear_model", "step_test"]


def linear_model(plant, x_op, u_op, *, t_op: float = 0.0, minimal: bool = True,
                 augmented: bool = False, tol: float = 1e-9) -> StateSpace:
    """The discrete linear model of a plant about an operating point (x_op, u_op).

    :class:`~jilmpc.plants.ODEPlant`: (A_c, B_c) = ∂f/∂(x, u) of the vector field at
    (t_op, x_op, u_op) by ``jax.jacfwd`` (:func:`~jilmpc.systems.linearize`),
    C = ∂h/∂x at x_op, then ZOH at the plant's dt (:func:`~jilmpc.systems.c2d`).
    :class:`~jilmpc.plants.MapPlant`: (A, B) = ∂f/∂(x, u) of the map directly (t_op the
    sample index). Then :func:`~jilmpc.systems.minimal_realization` (``minimal``) and the
    incremental model x̃ = [x; u(t−1)] with input δu that ILMPC uses
    (:func:`~jilmpc.systems.incremental`, ``augmented``). The gate is not applied.

    Args:
        plant: an ODEPlant or a MapPlant (a LinearPlant returns its own system).
        x_op: (n_x,) operating state; u_op: (n_u,) operating input as the vector field
            receives it (absolute: the protocol's u + u_offset).

    Returns:
        :class:`~jilmpc.systems.StateSpace` in deviation variables δx, δu, δy about
        (x_op, u_op, h(x_op)), dt = plant.dt.

    Example:
        >>> model = jl.linear_model(jl.SemiBatchReactor(), [298.15, 1, 0, 1, 100], [0, 298.15])
    """
    if isinstance(plant, LinearPlant):
        sys = plant.system
    elif isinstance(plant, (ODEPlant, MapPlant)):
        x_op = jnp.atleast_1d(jnp.asarray(x_op, dtype=float))
        u_op = jnp.atleast_1d(jnp.asarray(u_op, dtype=float))
        if x_op.shape != (plant.n_x,):
            raise ValueError(f"x_op must have shape (n_x,) = ({plant.n_x},), got {x_op.shape}")
        if u_op.shape != (plant.n_u,):
            raise ValueError(f"u_op must have shape (n_u,) = ({plant.n_u},), got {u_op.shape}")
        if isinstance(plant, ODEPlant):
            t = jnp.asarray(t_op, dtype=float)
        else:
            t = jnp.asarray(t_op, dtype=jnp.int32)
        A, B = linearize(lambda x, u: plant.function(t, x, u, plant.params), x_op, u_op)
        C = jax.jacfwd(plant.output_map)(x_op)
        if isinstance(plant, ODEPlant):
            sys = c2d(A, B, C, dt=plant.dt)
        else:
            sys = StateSpace(A, B, C, dt=plant.dt)
    else:
        raise TypeError("plant must be a jilmpc ODEPlant, MapPlant or LinearPlant, got "
                        f"{type(plant).__name__}")
    if minimal:
        sys = minimal_realization(sys, tol=tol)
    return incremental(sys) if augmented else sys


@eqx.filter_jit
def _response(plant, u, hold, u_before):
    if isinstance(plant, ODEPlant):
        return plant.response(u, hold=hold, u_before=u_before)
    return plant.response(u)


def step_test(plant, step: float = 1.0, *, u0=0.0, n_samples: int = 40, hold: str = "zoh",
              baseline: bool = True, u_index: int = 0, y_index: int = 0) -> ARXModel:
    """Identify a second-order model like (2.74) from a step test on a plant.

    Runs the noise- and disturbance-free plant from x0 (:meth:`ODEPlant.response`) with
    input ``u_index`` stepped from ``u0`` to ``u0 + step`` at t = 0 (the other inputs held
    at 0, all in the protocol's deviation coordinates) and fits output ``y_index`` with
    :func:`jilmpc.identification.identify_second_order`.

    Args:
        plant: an :class:`~jilmpc.plants.ODEPlant` or :class:`~jilmpc.plants.MapPlant`.
        step, u0: step size and the input without the step (plant input units).
        n_samples: samples n of the test. hold: ``"zoh"``, or ``"foh"`` for an ODEPlant
            (the input interpolated linearly between samples, one sample late; with it the
            batch reactor gives the two equal numerator coefficients of (2.74)).
        baseline: subtract the response to u ≡ ``u0``.

    Returns:
        :class:`~jilmpc.identification.ARXModel` (``.sys`` a StateSpace at the plant's dt).

    Example:
        >>> arx = step_test(jl.BatchReactor(u_offset=25.0, y_offset=25.0), 1.0, hold="foh")
        >>> np.round(arx.num, 4), np.round(arx.den, 4)
        (array([0.0444, 0.0445]), array([ 1.    , -0.8978, -0.013 ]))
    """
    if not isinstance(plant, (ODEPlant, MapPlant)):
        raise TypeError(f"plant must be a jilmpc ODEPlant or MapPlant, got {type(plant).__name__}")
    if hold not in ("zoh", "foh"):
        raise ValueError(f"hold must be 'zoh' or 'foh', got {hold!r}")
    if hold == "foh" and not isinstance(plant, ODEPlant):
        raise ValueError("hold='foh' needs a continuous plant (ODEPlant); a MapPlant is driven "
                         "sample by sample: use hold='zoh'")
    i = as_positive_int(u_index, "u_index", minimum=0)
    j = as_positive_int(y_index, "y_index", minimum=0)
    if i >= plant.n_u or j >= plant.n_y:
        raise ValueError(f"u_index must be < n_u = {plant.n_u} and y_index < n_y = {plant.n_y}, "
                         f"got u_index={i}, y_index={j}")
    u0 = float(u0)
    u_before = np.zeros(plant.n_u)
    u_before[i] = u0

    def f(u):
        U = jnp.zeros((u.shape[0], plant.n_u)).at[:, i].set(jnp.asarray(u))
        return np.asarray(_response(plant, U, hold, jnp.asarray(u_before)))[:, j]

    return identify_second_order(f, step, u0=u0, n_samples=n_samples, baseline=baseline, dt=plant.dt)
