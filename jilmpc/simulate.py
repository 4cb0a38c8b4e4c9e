"""Closed-loop batch simulation: ``lax.scan`` over time inside ``lax.scan`` over batches.

Controller protocol (any ``eqx.Module``; ``jl.ILMPC`` implements it, and so can an
open-loop ILC law):

    runner = controller.prepare()
        Offline design, traced inside :func:`simulate` so gradients with respect to the
        controller's array fields flow; computed once per call and shared by every batch
        (and, under ``vmap`` over keys, by every realisation). The runner has
    runner.reference (N, n_y), runner.mask (N, n_y)
        reference r(1..N) and the 0/1 mask of the points where the error counts (all ones
        for full-trajectory tracking; the reference points (4.6) for PTP control).
    runner.init(y0, d0) -> mem
        Memory before batch 1 from batch 0, the zero-input batch (u_0 ≡ 0) run on the
        plant: y0 (N+1, n_y) measured outputs, d0 (N+1, n_d) measured disturbances.
    runner.begin(mem) -> bs
        In-batch state at t = 0 of the next batch.
    runner.step(mem, bs, t, y, d) -> (bs, u, info)
        At time t (int32, 0..N−1): measure y_k(t) (n_y,) and d_k(t) (n_d,), return u_k(t)
        (n_u,) and ``info`` with fields slack, status, iterations (scalars).
    runner.end(mem, bs, y, d) -> mem
        After the last input: y_k(N), d_k(N); memory for batch k+1.

Plant protocol: see :mod:`jilmpc.plants` (reset/output/measured_disturbance/step).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["Record", "simulate", "run_batch"]


class Record(eqx.Module):
    """Result of :func:`simulate` for K batches (batch k is row k−1).

    y (K, N+1, n_y) true outputs y_k(0..N); y_meas (K, N+1, n_y) measured outputs;
    u (K, N, n_u) inputs u_k(0..N−1); du (K, N, n_u) δu_k(t) = u_k(t) − u_k(t−1), u_k(−1) = 0;
    e (K, N, n_y) e_k(t) = r(t) − y_k(t) for t = 1..N (zero off the reference points for
    PTP control); slack (K, N) max output-bound violation of the QP's prediction;
    status (K, N) QP status (0 solved); iterations (K, N); error_norm (K,) ‖e_k‖₂;
    error_max (K,) max|e_k| (both over the reference points).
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


def _check(plant, controller, n_batches):
    for name in ("reset", "output", "measured_disturbance", "step", "N", "n_u", "n_y"):
        if not hasattr(plant, name):
            raise TypeError(f"plant lacks {name!r}: it must implement the plant protocol (jilmpc.plants)")
    if not hasattr(controller, "prepare"):
        raise TypeError("controller must implement the controller protocol (prepare() -> runner)")
    if isinstance(n_batches, bool) or not isinstance(n_batches, int) or n_batches < 1:
        raise ValueError(f"n_batches must be a positive int, got {n_batches!r}")
    for name in ("N", "n_u", "n_y"):
        cv = getattr(controller, name, None)
        if cv is not None and cv != getattr(plant, name):
            raise ValueError(f"plant.{name} = {getattr(plant, name)} but controller.{name} = {cv}")
    cd = getattr(controller, "n_d", None)
    if cd and cd != getattr(plant, "n_d", 0):
        raise ValueError(f"controller expects {cd} measured disturbances, plant has {getattr(plant, 'n_d', 0)}")


def run_batch(plant, runner, mem, key, k):
    """One closed-loop batch k: returns (mem, per-step outputs)."""
    N = plant.N
    state = plant.reset(key, k)
    bs = runner.begin(mem)

    def body(carry, t):
        state, bs = carry
        y_meas, y_true = plant.output(state, t)
        d = plant.measured_disturbance(state, t)
        bs, u, info = runner.step(mem, bs, t, y_meas, d)
        state = plant.step(state, u, t)
        return (state, bs), (y_meas, y_true, u, info.slack, info.status, info.iterations)

    (state, bs), (ym, yt, u, sl, st, it) = lax.scan(body, (state, bs), jnp.arange(N, dtype=jnp.int32))
    ymN, ytN = plant.output(state, jnp.int32(N))
    dN = plant.measured_disturbance(state, jnp.int32(N))
    mem = runner.end(mem, bs, ymN, dN)
    ym = jnp.concatenate([ym, ymN[None]], axis=0)
    yt = jnp.concatenate([yt, ytN[None]], axis=0)
    return mem, (yt, ym, u, sl, st, it)


def _zero_batch(plant, key):
    """Batch 0: the plant under u ≡ 0 → measured outputs (N+1, n_y), disturbances (N+1, n_d)."""
    N = plant.N
    state = plant.reset(key, jnp.int32(0))
    u0 = jnp.zeros(plant.n_u)

    def body(state, t):
        y_meas, _ = plant.output(state, t)
        d = plant.measured_disturbance(state, t)
        return plant.step(state, u0, t), (y_meas, d)

    state, (ym, d) = lax.scan(body, state, jnp.arange(N, dtype=jnp.int32))
    ymN, _ = plant.output(state, jnp.int32(N))
    dN = plant.measured_disturbance(state, jnp.int32(N))
    return (jnp.concatenate([ym, ymN[None]], axis=0),
            jnp.concatenate([jnp.reshape(d, (N, plant.n_d)), jnp.reshape(dN, (1, plant.n_d))], axis=0))


@eqx.filter_jit
def _simulate(plant, controller, n_batches, key, remat):
    runner = controller.prepare()
    keys = jax.random.split(key, n_batches + 1)
    y0, d0 = _zero_batch(plant, keys[0])
    mem = runner.init(y0, d0)

    def batch(mem, kk):
        k, key_k = kk
        return run_batch(plant, runner, mem, key_k, k)

    if remat:  # reverse mode keeps only the memory between batches, recomputes each batch
        batch = jax.checkpoint(batch)

    _, (yt, ym, u, sl, st, it) = lax.scan(
        batch, mem, (jnp.arange(1, n_batches + 1, dtype=jnp.int32), keys[1:]))
    mask = jnp.asarray(runner.mask)
    e = mask[None] * (jnp.asarray(runner.reference)[None] - yt[:, 1:])
    du = jnp.diff(jnp.concatenate([jnp.zeros_like(u[:, :1]), u], axis=1), axis=1)
    flat = e.reshape(n_batches, -1)
    return Record(y=yt, y_meas=ym, u=u, du=du, e=e, slack=sl, status=st, iterations=it,
                  error_norm=jnp.linalg.norm(flat, axis=1), error_max=jnp.max(jnp.abs(flat), axis=1))


def simulate(plant, controller, n_batches: int, key, *, remat: bool = False) -> Record:
    """Run ``n_batches`` closed-loop batches of ``controller`` on ``plant``.

    Batch 0 is the zero-input batch (u_0 ≡ 0) whose measured outputs seed the
    controller's memory (batch 1 has no previous batch); batches 1..K are recorded.
    One jit compilation per (plant, controller structure, n_batches, remat); ``vmap``
    over ``key`` for Monte-Carlo runs.

    Args:
        plant: a plant (protocol in :mod:`jilmpc.plants`).
        controller: a controller with ``prepare()`` (protocol in this module's docstring).
        n_batches: K, static.
        key: ``jax.random`` key; batch k uses the (k+1)-th of ``split(key, K + 1)``.
        remat: ``jax.checkpoint`` the body of the scan over batches: reverse-mode
            gradients store the controller memory between batches (K × one memory)
            instead of every time step's intermediates of all K batches, and recompute
            one batch at a time (about one extra forward pass). Same values and
            gradients; static.

    Returns:
        :class:`Record`.

    Example:
        >>> rec = simulate(plant, ctrl, 20, jax.random.key(0))
        >>> rec.error_norm.shape
        (20,)
    """
    _check(plant, controller, n_batches)
    if not isinstance(remat, bool):
        raise TypeError(f"remat must be True or False, got {remat!r}")
    return _simulate(plant, controller, int(n_batches), key, remat)
