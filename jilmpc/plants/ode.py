"""Nonlinear plants: :class:`ODEPlant` (dx/dt = f(t, x, u), integrated by diffrax over each
sampling interval with the input held) and :class:`MapPlant` (x(t+1) = f(t, x, u)).

Both take the user's own functions (static: hashed, compared by identity) and hold
their parameters as a separate pytree ``params`` (traced, so that ``jax.grad`` reaches
them), draw disturbances and noise like
:class:`~jilmpc.plants.LinearPlant` (:class:`~jilmpc.plants.Exogenous`), and are
:class:`~jilmpc.plants.AbstractPlant` s: jit/vmap/grad-able.
"""

from __future__ import annotations

import abc
from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._misc import as_matrix, as_positive_int, check_x64, concrete
from ..estimation import Noise
from ..status import PLANT_FAILED, SOLVED
from .base import ExogenousPlant
from .exogenous import Exogenous

__all__ = ["MapPlant", "ODEPlant"]


def _shape_of(tree):
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(jnp.shape(a), jnp.result_type(a)), tree)


def _vector(value, n: int, name: str) -> jax.Array:
    """A scalar (broadcast) or an (n,) offset as a float array (validated when concrete)."""
    if concrete(value) is None:
        return jnp.broadcast_to(jnp.asarray(value, dtype=float), (n,))
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    return jnp.asarray(as_matrix(arr, name, shape=(n,), ndim=1))


def _output_map(output, n_x: int):
    """``output`` as a function h(x) -> (n_y,): a callable, ``None`` (the state) or C (n_y, n_x)."""
    if output is None:
        return _Identity()
    if callable(output):
        return output
    try:
        C = as_matrix(output, "output", ndim=2)
    except (TypeError, ValueError) as exc:
        raise TypeError("output must be a callable h(x) -> (n_y,), None (y = x) or a matrix "
                        f"C (n_y, n_x = {n_x})") from exc
    if C.shape[1] != n_x:
        raise ValueError(f"output as a matrix must have n_x = {n_x} columns, got shape {C.shape}")
    return _Linear(tuple(map(tuple, C.tolist())))


class _Identity(eqx.Module):
    def __call__(self, x):
        return x


class _Linear(eqx.Module):
    C: tuple = eqx.field(static=True)   # hashable rows: the output map is a static field

    def __call__(self, x):
        return jnp.asarray(self.C, dtype=x.dtype) @ x


class _NonlinearPlant(ExogenousPlant):
    """What :class:`ODEPlant` and :class:`MapPlant` share: the user's functions, offsets,
    exogenous signals, the protocol's reset/output and the applied input."""

    function: Callable = eqx.field(static=True)
    output_map: Callable = eqx.field(static=True)
    gate: Callable | None = eqx.field(static=True)
    params: object
    x0: jax.Array
    u_offset: jax.Array
    y_offset: jax.Array
    exo: Exogenous
    N: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    n_u: int = eqx.field(static=True)
    n_y: int = eqx.field(static=True)

    def _setup(self, name, function, x0, *, n_u, N, dt, output, params, gate, u_offset, y_offset,
               disturbances, noise, t_probe):
        """Validate and store the shared fields (called from the subclasses' __init__)."""
        check_x64()
        if not callable(function):
            raise TypeError(f"{name} must be a callable f(t, x, u, params), got {type(function).__name__}")
        if gate is not None and not callable(gate):
            raise TypeError(f"gate must be None or a callable gate(u, t) -> u, got {type(gate).__name__}")
        if noise is not None and not isinstance(noise, Noise):
            raise TypeError(f"noise must be a jilmpc.Noise or None, got {type(noise).__name__}")
        self.N = as_positive_int(N, "N")
        try:
            dt = float(dt)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"dt must be a positive number (the sampling interval), got {dt!r}") from exc
        if not dt > 0.0:
            raise ValueError(f"dt must be a positive sampling interval, got {dt}")
        self.dt = dt
        self.n_u = as_positive_int(n_u, "n_u")
        if concrete(x0) is not None:
            x0 = as_matrix(np.atleast_1d(np.asarray(x0, dtype=np.float64)), "x0", ndim=1)
        self.x0 = jnp.atleast_1d(jnp.asarray(x0, dtype=float))
        n_x = self.x0.shape[0]
        self.function, self.gate, self.params = function, gate, params
        self.output_map = _output_map(output, n_x)
        self.u_offset = _vector(u_offset, self.n_u, "u_offset")
        x_s = jax.ShapeDtypeStruct((n_x,), self.x0.dtype)
        u_s = jax.ShapeDtypeStruct((self.n_u,), self.x0.dtype)
        try:
            fx = jax.eval_shape(function, t_probe, x_s, u_s, _shape_of(params))
        except Exception as exc:
            raise TypeError(f"{name}(t, x, u, params) failed on x of shape ({n_x},) and u of shape "
                            f"({self.n_u},): {exc}; pass n_u= matching the input") from exc
        if getattr(fx, "shape", None) != (n_x,):
            raise ValueError(f"{name}(t, x, u, params) must return shape ({n_x},) like x0, got "
                             f"{getattr(fx, 'shape', type(fx).__name__)}")
        if gate is not None:
            g = jax.eval_shape(gate, u_s, jax.ShapeDtypeStruct((), self.x0.dtype))
            if getattr(g, "shape", None) != (self.n_u,):
                raise ValueError(f"gate(u, t) must return shape ({self.n_u},) like u, got "
                                 f"{getattr(g, 'shape', type(g).__name__)}")
        y = jax.eval_shape(self.output_map, x_s)
        if getattr(y, "shape", None) is None or len(y.shape) != 1:
            raise ValueError(f"output(x) must return a 1-D (n_y,) array, got "
                             f"{getattr(y, 'shape', type(y).__name__)}")
        self.n_y = int(y.shape[0])
        self.y_offset = _vector(y_offset, self.n_y, "y_offset")
        self.exo = Exogenous(disturbances, noise, self.N, self.dt, n_x, self.n_u, self.n_y,
                             jnp.zeros((n_x, 0)))

    def measure(self, x) -> jax.Array:
        """h(x) − y_offset (n_y,)."""
        return self.output_map(x) - self.y_offset

    def applied_input(self, u, t) -> jax.Array:
        """The input the plant receives on sample interval t: gate(u + u_offset, t·dt)."""
        u = jnp.asarray(u, dtype=self.x0.dtype).reshape(self.n_u) + self.u_offset
        if self.gate is None:
            return u
        return self.gate(u, jnp.asarray(t, dtype=self.x0.dtype) * self.dt)

    @abc.abstractmethod
    def transition(self, x, u, t):
        """x(t+1) from x(t) under the applied input u (n_u,) on interval t (no noise)."""

    def transition_status(self, x, u, t):
        """(x(t+1), status code) under the applied input u: :meth:`transition` and ``SOLVED``."""
        return self.transition(x, u, t), jnp.int32(SOLVED)

    def advance(self, x, u, t) -> jax.Array:
        """x(t+1) under the protocol's input u: the applied input is gate(u + u_offset, t·dt)."""
        return self.transition(x, self.applied_input(u, t), t)

    def advance_status(self, x, u, t):
        """(x(t+1), status code) under the protocol's input u (the closed loop's step)."""
        return self.transition_status(x, self.applied_input(u, t), t)

    def _inputs(self, u) -> jax.Array:
        u = jnp.asarray(u, dtype=self.x0.dtype)
        u = u.reshape(-1, self.n_u) if u.ndim <= 1 else u
        if u.ndim != 2 or u.shape[1] != self.n_u:
            raise ValueError(f"u must have shape (n, n_u = {self.n_u}), got {u.shape}")
        return u

    def _response(self, advance, inputs, x0):
        """y(t) − y_offset, t = 0..n, of x(t+1) = advance(x, t, *inputs[t]) from x0."""
        x0 = self.x0 if x0 is None else jnp.asarray(x0, dtype=self.x0.dtype).reshape(self.n_x)

        def body(x, t_in):
            x1 = advance(x, *t_in)
            return x1, self.output_map(x1)

        ts = jnp.arange(inputs[0].shape[0], dtype=jnp.int32)
        _, ys = jax.lax.scan(body, x0, (ts, *inputs))
        return jnp.concatenate([self.output_map(x0)[None], ys]) - self.y_offset[None]


class ODEPlant(_NonlinearPlant):
    """A continuous nonlinear batch plant dx/dt = f(s, x, u, params), sampled every dt.

    Each :meth:`step` integrates the ODE from s = t·dt to (t+1)·dt with the applied input
    held (ZOH) by :func:`diffrax.diffeqsolve`: ``solver`` (a diffrax solver object,
    default ``diffrax.Tsit5()``), adaptive steps by ``diffrax.PIDController(rtol, atol)``
    unless a ``stepsize_controller`` is given, first step ``dt0`` (default dt/4), at most
    ``max_steps`` steps per interval. The plant's input u is in deviation from
    ``u_offset``: the field receives u_a = gate(u + u_offset, t·dt) (``gate=None``: u +
    u_offset), e.g. a feed valve closed before some time; outputs y = h(x) − ``y_offset``.
    Disturbances and noise as in :class:`~jilmpc.plants.LinearPlant`: ``noise`` Qx is added
    to x after each interval, Qu to u before the gate, Rn to the measured y; state
    disturbances need a ``direction`` (n_x,).

    Args:
        vector_field: ``f(s, x, u, params) -> dx/ds`` (n_x,), written in JAX; s the time.
        x0: (n_x,) initial state of every batch.
        n_u: number of inputs (static). N: batch length; dt: sampling interval.
        output: ``h(x) -> (n_y,)``, a matrix C (y = C x) or ``None`` (y = x).
        params: a pytree passed to f (its arrays may be traced, e.g. differentiated).
        gate: ``gate(u, s) -> u`` (n_u,) at the interval's start s = t·dt, or ``None``.
        u_offset, y_offset: scalars or (n_u,), (n_y,) deviation offsets.
        disturbances, noise: :class:`~jilmpc.plants.Disturbance` s and a
            :class:`~jilmpc.estimation.Noise`, drawn in :meth:`reset`.
        solver, rtol, atol, stepsize_controller, dt0, max_steps: passed to diffrax.
        adjoint: how diffrax differentiates each interval's solve (default
            ``diffrax.RecursiveCheckpointAdjoint()``: reverse mode only).
            ``diffrax.ForwardMode()`` lets forward mode through (:attr:`forward_mode`), so
            that :func:`jilmpc.closed_loop_loss` can take a tuning gradient by it.

    Example:
        >>> tank = jl.ODEPlant(lambda s, h, q, p: (q - p["a"] * jnp.sqrt(h)) / p["A"],
        ...                    jnp.array([1.0]), params=dict(a=0.5, A=2.0), N=50, dt=0.5)
        >>> ym, yt, d = jl.plants.open_loop(tank, jnp.full((50, 1), 0.6), jax.random.key(0), 1)
    """

    solver: diffrax.AbstractSolver = eqx.field(static=True)
    stepsize_controller: diffrax.AbstractStepSizeController = eqx.field(static=True)
    dt0: float = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    adjoint: diffrax.AbstractAdjoint = eqx.field(static=True)

    def __init__(self, vector_field, x0, *, N: int, dt: float, n_u: int = 1, output=None,
                 params=None, gate=None, u_offset=0.0, y_offset=0.0, disturbances=(),
                 noise: Noise | None = None, solver: diffrax.AbstractSolver | None = None,
                 rtol: float | None = None, atol: float | None = None,
                 stepsize_controller: diffrax.AbstractStepSizeController | None = None,
                 dt0: float | None = None, max_steps: int = 4096,
                 adjoint: diffrax.AbstractAdjoint | None = None):
        self._setup("vector_field", vector_field, x0, n_u=n_u, N=N, dt=dt, output=output,
                    params=params, gate=gate, u_offset=u_offset, y_offset=y_offset,
                    disturbances=disturbances, noise=noise,
                    t_probe=jax.ShapeDtypeStruct((), jnp.result_type(float)))
        solver = diffrax.Tsit5() if solver is None else solver
        if not isinstance(solver, diffrax.AbstractSolver):
            raise TypeError("solver must be a diffrax solver object, e.g. diffrax.Tsit5() or "
                            f"diffrax.Kvaerno5(), got {type(solver).__name__}")
        self.solver = solver
        if stepsize_controller is None:
            rtol = 1e-8 if rtol is None else float(rtol)
            atol = 1e-8 if atol is None else float(atol)
            if not (rtol > 0.0 and atol > 0.0):
                raise ValueError(f"rtol and atol must be positive, got rtol={rtol}, atol={atol}")
            stepsize_controller = diffrax.PIDController(rtol=rtol, atol=atol)
        elif rtol is not None or atol is not None:
            raise ValueError("pass either rtol/atol (for the default PIDController) or a "
                             "stepsize_controller, not both")
        if not isinstance(stepsize_controller, diffrax.AbstractStepSizeController):
            raise TypeError("stepsize_controller must be a diffrax step-size controller, e.g. "
                            "diffrax.PIDController(rtol=1e-8, atol=1e-8), got "
                            f"{type(stepsize_controller).__name__}")
        self.stepsize_controller = stepsize_controller
        self.dt0 = self.dt / 4.0 if dt0 is None else float(dt0)
        if not self.dt0 > 0.0:
            raise ValueError(f"dt0 must be a positive first step, got {dt0}")
        self.max_steps = as_positive_int(max_steps, "max_steps")
        adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
        if not isinstance(adjoint, diffrax.AbstractAdjoint):
            raise TypeError("adjoint must be a diffrax adjoint object, e.g. "
                            "diffrax.RecursiveCheckpointAdjoint() or diffrax.ForwardMode(), got "
                            f"{type(adjoint).__name__}")
        self.adjoint = adjoint

    @property
    def forward_mode(self) -> bool:
        """True under ``adjoint=diffrax.ForwardMode()`` (diffrax's other adjoints are
        reverse-mode only)."""
        return isinstance(self.adjoint, diffrax.ForwardMode)

    def _integrate(self, x, t, field, args):
        """(x((t+1)·dt), status): ``PLANT_FAILED`` with x held when diffrax does not reach t1.

        ``throw=False``: a failed solve (``max_steps`` spent, step size underflow, a
        non-finite field) must not raise inside jit; ``sol.result`` says whether it failed.
        """
        t0 = jnp.asarray(t, dtype=self.x0.dtype) * self.dt
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(field), self.solver, t0=t0, t1=t0 + self.dt, dt0=self.dt0, y0=x,
            args=args, stepsize_controller=self.stepsize_controller,
            saveat=diffrax.SaveAt(t1=True), max_steps=self.max_steps, adjoint=self.adjoint,
            throw=False)
        ok = sol.result == diffrax.RESULTS.successful
        return (jnp.where(ok, sol.ys[-1], x),
                jnp.where(ok, jnp.int32(SOLVED), jnp.int32(PLANT_FAILED)))

    def transition_status(self, x, u, t):
        """(x(t+1), status): integrate over [t·dt, (t+1)·dt] with u (n_u,) held; on failure
        x(t) held and ``PLANT_FAILED``."""
        return self._integrate(x, t, lambda s, x_, u_: self.function(s, x_, u_, self.params), u)

    def transition(self, x, u, t):
        """Integrate over [t·dt, (t+1)·dt] with the applied input u (n_u,) held (x(t) held
        if the integration fails; :meth:`transition_status` says so)."""
        return self.transition_status(x, u, t)[0]

    def advance_linear(self, x, a, b, t):
        """Integrate over [t·dt, (t+1)·dt] with the applied input moving linearly from a to b."""
        t0 = jnp.asarray(t, dtype=self.x0.dtype) * self.dt

        def field(s, x_, ab):
            return self.function(s, x_, ab[0] + (ab[1] - ab[0]) * ((s - t0) / self.dt), self.params)

        return self._integrate(x, t, field, (a, b))[0]

    def response(self, u, *, hold: str = "zoh", u_before=None, x0=None) -> jax.Array:
        """Noise- and disturbance-free response y(t) − y_offset, t = 0..n, to u (n, n_u).

        ``hold="zoh"``: u(t) held on [t, t+1)·dt (as :meth:`step`). ``hold="foh"``: the
        input moves linearly from u(t−1) at t·dt to u(t) at (t+1)·dt (u(−1) = ``u_before``,
        default u(0)), a first-order hold one sample late, as when a step test's input is
        interpolated between samples. Returns (n+1, n_y). ``x0`` defaults to the plant's.
        """
        u = self._inputs(u)
        if hold == "zoh":
            return self._response(lambda x, t, ut: self.advance(x, ut, t),
                                  (u,), x0)
        if hold != "foh":
            raise ValueError(f"hold must be 'zoh' or 'foh', got {hold!r}")
        ub = u[:1] if u_before is None else jnp.asarray(u_before, dtype=self.x0.dtype).reshape(1, self.n_u)

        def adv(x, t, u_prev, ut):
            return self.advance_linear(x, self.applied_input(u_prev, t), self.applied_input(ut, t), t)

        return self._response(adv, (jnp.concatenate([ub, u[:-1]]), u), x0)


class MapPlant(_NonlinearPlant):
    """A discrete nonlinear batch plant x(t+1) = f(t, x, u, params), y = h(x).

    The input, offsets, gate, disturbances and noise as in :class:`ODEPlant` (the gate
    receives t·dt); f receives the sample index t (int32) and the applied input.

    Example:
        >>> logistic = jl.MapPlant(lambda t, x, u, p: x + p * x * (1 - x) + u,
        ...                        jnp.array([0.1]), params=0.3, N=30, dt=1.0)
    """

    def __init__(self, step_fn, x0, *, N: int, dt: float = 1.0, n_u: int = 1, output=None,
                 params=None, gate=None, u_offset=0.0, y_offset=0.0, disturbances=(),
                 noise: Noise | None = None):
        self._setup("step_fn", step_fn, x0, n_u=n_u, N=N, dt=dt, output=output, params=params,
                    gate=gate, u_offset=u_offset, y_offset=y_offset, disturbances=disturbances,
                    noise=noise, t_probe=jax.ShapeDtypeStruct((), jnp.int32))

    def transition(self, x, u, t):
        """f(t, x, u, params) with the applied input u (n_u,)."""
        return self.function(jnp.asarray(t, dtype=jnp.int32), x, u, self.params)

    def response(self, u, *, x0=None) -> jax.Array:
        """Noise- and disturbance-free response y(t) − y_offset, t = 0..n, to u (n, n_u)."""
        return self._response(lambda x, t, ut: self.advance(x, ut, t),
                              (self._inputs(u),), x0)
