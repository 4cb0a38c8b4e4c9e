"""The one closed loop: ``lax.scan`` over time inside ``lax.scan`` over batches.

Any :class:`~jilmpc.plants.AbstractPlant` under any
:class:`~jilmpc.controllers.AbstractController` (protocols in those modules), checked
once in Python before tracing.

Run-time faults are statuses, never exceptions inside jit. A step's code in
``Record.status`` is the most severe of (highest first) ``NONFINITE`` (a non-finite
output y(t), measured disturbance d(t) or controller input u(t), or a non-finite plant
state; from that step on, to the end of the run: once bad, every later step of the batch
and of all later batches is ``NONFINITE``), ``PLANT_FAILED`` (``plant.status``: the plant
could not advance and held its state) and the controller's QP status. A non-finite u(t)
from the controller never reaches the plant: the plant receives the last finite input of
that batch (zero before the first, the u_k(−1) = 0 convention), and ``Record.u`` is the
input the plant received.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ._misc import as_key, as_positive_int, check_x64
from .controllers.base import AbstractController
from .plants.base import AbstractPlant, open_loop
from .qp import SOLUTION_NAME
from .status import NONFINITE, PLANT_FAILED, SOLVED, STATUS_NAMES

__all__ = ["Failure", "Record", "simulate", "run_batch"]


class Failure(NamedTuple):
    """The first step of a :class:`Record` whose status is not ``SOLVED``.

    batch: k (1-based, row k−1 of the record); t: the sample (0..N−1); status: the code
    (``jilmpc.status``); name: its name (``STATUS_NAMES``); lane: the index tuple into the
    record's leading (vmapped) axes, ``()`` for a plain record.
    """

    batch: int
    t: int
    status: int
    name: str
    lane: tuple = ()


class Record(eqx.Module):
    """Result of :func:`simulate` for K batches (batch k is row k−1).

    y (K, N+1, n_y) true outputs y_k(0..N); y_meas (K, N+1, n_y) measured outputs;
    u (K, N, n_u) inputs u_k(0..N−1) the plant received; du (K, N, n_u) δu_k(t) = u_k(t) −
    u_k(t−1), u_k(−1) = 0; e (K, N, n_y) e_k(t) = r(t) − y_k(t) for t = 1..N (zero off the
    reference points for PTP control); slack (K, N) max output-bound violation of the QP's
    prediction; status (K, N) the step's ``jilmpc.status`` code (0 solved; the most severe
    of NONFINITE > PLANT_FAILED > the QP's status, module docstring); iterations (K, N);
    error_norm (K,) ‖e_k‖₂; error_max (K,) max|e_k| (both over the reference points);
    reference (K, N, n_y) r_k(1..N) of each batch (constant unless the controller's
    reference varies by batch, Ch. 5).

    On the host, :attr:`ok` says whether every step was solved and :attr:`first_failure`
    gives the first one that was not. A vmapped record (leading axes before K) works too:
    ``ok`` covers every lane, ``first_failure`` is the first failing lane in row-major
    order (its ``lane`` field), then its first failing step.
    """

    y: jax.Array
    y_meas: jax.Array
    u: jax.Array
    du: jax.Array
    e: jax.Array
    slack: jax.Array
    status: jax.Array
    iterations: jax.Array
    error_norm: jax.Array
    error_max: jax.Array
    reference: jax.Array

    @property
    def ok(self) -> bool:
        """True when every step of every batch (and lane) has status ``SOLVED`` (host-side)."""
        return bool(np.all(np.asarray(self.status) == SOLVED))

    @property
    def first_failure(self) -> Failure | None:
        """``None`` if :attr:`ok`, else the first non-``SOLVED`` step as a :class:`Failure`
        (first lane in row-major order, then batch, then t; host-side)."""
        st = np.asarray(self.status)
        bad = np.argwhere(st != SOLVED)   # row-major: lanes, then k, then t
        if bad.size == 0:
            return None
        idx = tuple(int(i) for i in bad[0])
        code = int(st[idx])
        return Failure(batch=idx[-2] + 1, t=idx[-1], status=code,
                       name=STATUS_NAMES.get(code, f"unknown({code})"), lane=idx[:-2])


def _check(plant, controller, n_batches) -> int:
    if not isinstance(plant, AbstractPlant):
        raise TypeError(f"plant must subclass jilmpc.plants.AbstractPlant, got {type(plant).__name__}")
    if not isinstance(controller, AbstractController):
        raise TypeError("controller must subclass jilmpc.controllers.AbstractController, got "
                        f"{type(controller).__name__}")
    n_batches = as_positive_int(n_batches, "n_batches")
    for name in ("N", "n_u", "n_y"):
        if getattr(controller, name) != getattr(plant, name):
            raise ValueError(f"plant.{name} = {getattr(plant, name)} but controller.{name} = "
                             f"{getattr(controller, name)}")
    if controller.n_d and controller.n_d != plant.n_d:
        raise ValueError(f"controller expects {controller.n_d} measured disturbances, plant has "
                         f"{plant.n_d}")
    return n_batches


def _finite(*xs) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in xs]))


def _worst(bad, plant_code, qp_code) -> jax.Array:
    """The step's code: NONFINITE if ``bad``, else PLANT_FAILED if the plant says so, else the QP's."""
    code = jnp.where(plant_code == PLANT_FAILED, PLANT_FAILED, qp_code)
    return jnp.where(bad, NONFINITE, code).astype(jnp.int32)


def run_batch(plant, runner, mem, key, k, bad=False):
    """One closed-loop batch k: returns (mem, per-step outputs (y_true, y_meas, u, slack,
    status, iterations)).

    ``bad``: a non-finite value was seen before this batch (every step is then
    ``NONFINITE``); a batch ends bad exactly when its last status is ``NONFINITE``.
    """
    N = plant.N
    state = plant.reset(key, k)
    bs = runner.begin(mem)

    def body(carry, t):
        state, bs, u_last, bad = carry
        y_meas, y_true = plant.output(state, t)
        d = plant.measured_disturbance(state, t)
        bs, u, info = runner.step(mem, bs, t, y_meas, d)
        u = jnp.reshape(u, (plant.n_u,))
        u_finite = jnp.all(jnp.isfinite(u))
        u = jnp.where(u_finite, u, u_last).astype(u_last.dtype)   # never feed the plant NaN/inf
        state = plant.step(state, u, t)
        code = plant.status(state)
        bad = bad | ~u_finite | ~_finite(y_meas, y_true, d) | (code == NONFINITE)
        return (state, bs, u, bad), (y_meas, y_true, u, info.slack, _worst(bad, code, info.status),
                                     info.iterations)

    u0 = jnp.zeros((plant.n_u,), jnp.result_type(float))
    carry = (state, bs, u0, jnp.asarray(bad, dtype=bool))
    (state, bs, _, bad), (ym, yt, u, sl, st, it) = lax.scan(body, carry, jnp.arange(N, dtype=jnp.int32))
    ymN, ytN = plant.output(state, jnp.int32(N))
    dN = plant.measured_disturbance(state, jnp.int32(N))
    bad = bad | ~_finite(ymN, ytN, dN)   # y_k(N) belongs to the last step
    st = st.at[-1].set(jnp.where(bad, jnp.int32(NONFINITE), st[-1]))
    mem = runner.end(mem, bs, ymN, dN)
    ym = jnp.concatenate([ym, ymN[None]], axis=0)
    yt = jnp.concatenate([yt, ytN[None]], axis=0)
    return mem, (yt, ym, u, sl, st, it)


@eqx.filter_jit
def _simulate(plant, runner, n_batches, key, remat):
    keys = jax.random.split(key, n_batches + 1)
    y0, _, d0 = open_loop(plant, jnp.zeros((plant.N, plant.n_u)), keys[0], jnp.int32(0))
    mem = runner.init(y0, d0)

    def batch(carry, kk):
        mem, bad = carry
        k, key_k = kk
        ref, mask = runner.target(mem)
        mem, out = run_batch(plant, runner, mem, key_k, k, bad)
        return (mem, out[4][-1] == NONFINITE), (*out, ref, mask)

    if remat:  # reverse mode keeps only the memory between batches and each step's QP
        # solution, and recomputes the rest of each batch (not its QP solves)
        batch = jax.checkpoint(batch, policy=jax.checkpoint_policies.save_only_these_names(SOLUTION_NAME))

    _, (yt, ym, u, sl, st, it, ref, mask) = lax.scan(
        batch, (mem, jnp.asarray(False)), (jnp.arange(1, n_batches + 1, dtype=jnp.int32), keys[1:]))
    e = mask * (ref - yt[:, 1:])
    du = jnp.diff(jnp.concatenate([jnp.zeros_like(u[:, :1]), u], axis=1), axis=1)
    flat = e.reshape(n_batches, -1)
    return Record(y=yt, y_meas=ym, u=u, du=du, e=e, slack=sl, status=st, iterations=it,
                  error_norm=jnp.linalg.norm(flat, axis=1), error_max=jnp.max(jnp.abs(flat), axis=1), reference=ref)


def simulate(plant, controller, n_batches: int, key, *, remat: bool = False) -> Record:
    """Run ``n_batches`` closed-loop batches of ``controller`` on ``plant``.

    Batch 0 is the zero-input batch (u_0 ≡ 0) whose measured outputs seed the
    controller's memory (batch 1 has no previous batch); batches 1..K are recorded.
    One jit compilation per (plant, controller structure, n_batches, remat); ``vmap``
    over ``key`` for Monte-Carlo runs. A controller whose arrays are concrete is designed
    (``controller.prepare()``) once when ``simulate`` is called, also inside ``jit``/``vmap``
    (``jax.ensure_compile_time_eval``): the design then enters the traced program as
    constants, and a sweep's calls (and devices) do not recompute it. With traced weights
    (tuning, a grid) the design is part of the trace and differentiable.

    Args:
        plant: an :class:`~jilmpc.plants.AbstractPlant`.
        controller: an :class:`~jilmpc.controllers.AbstractController`.
        n_batches: K, static: an ``int`` or NumPy integer ≥ 1 (floats and bools are a
            TypeError).
        key: ``jax.random`` key (an integer seed s means ``jax.random.key(s)``); batch k
            uses the (k+1)-th of ``split(key, K + 1)``.
        remat: ``jax.checkpoint`` the body of the scan over batches: reverse-mode
            gradients store the controller memory between batches (K × one memory)
            and each step's QP solution (``jl.qp.SOLUTION_NAME``) instead of every time
            step's intermediates of all K batches, and recompute the rest of one batch
            at a time (no QP is solved again). Same values and gradients; static.

    Returns:
        :class:`Record`; a non-finite value or a failed plant step is a status in it
        (module docstring), never an exception inside jit. Check ``rec.ok`` /
        ``rec.first_failure`` on the host.

    Example:
        >>> sys = jl.StateSpace([[0.9]], [[1.0]], [[1.0]], dt=1.0)
        >>> plant = jl.LinearPlant(sys, N=20)
        >>> ctrl = jl.ILMPC(sys, reference=np.ones((20, 1)), p=5, m=3,
        ...                 noise=jl.Noise(Qx=1e-2, Qu=1e-2, Rn=1e-2))
        >>> rec = jl.simulate(plant, ctrl, 5, jax.random.key(0))
        >>> rec.error_norm.shape, rec.ok, rec.first_failure
        ((5,), True, None)
    """
    check_x64()
    n_batches = _check(plant, controller, n_batches)
    key = as_key(key)
    if not isinstance(remat, bool):
        raise TypeError(f"remat must be True or False, got {remat!r}")
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(controller)):
        runner = controller.prepare()  # traced weights (tuning, a grid): in the caller's trace
    else:
        # a fixed controller: its offline design runs now, once, also when simulate is being
        # traced (jl.sweep, vmap over keys), and enters the trace as constants instead of
        # being recomputed by every call (and by every device) of the compiled program
        with jax.ensure_compile_time_eval():
            runner = controller.prepare()
    return _simulate(plant, runner, n_batches, key, remat)
