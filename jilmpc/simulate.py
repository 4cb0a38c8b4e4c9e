"""The one closed loop: ``lax.scan`` over time inside ``lax.scan`` over batches.

Any :class:`~jilmpc.plants.AbstractPlant` under any
:class:`~jilmpc.controllers.AbstractController` (protocols in those modules), checked
once in Python before tracing.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from ._misc import as_positive_int
from .controllers.base import AbstractController
from .plants.base import AbstractPlant, open_loop

__all__ = ["Record", "simulate", "run_batch"]


class Record(eqx.Module):
    """Result of :func:`simulate` for K batches (batch k is row k−1).

    y (K, N+1, n_y) true outputs y_k(0..N); y_meas (K, N+1, n_y) measured outputs;
    u (K, N, n_u) inputs u_k(0..N−1); du (K, N, n_u) δu_k(t) = u_k(t) − u_k(t−1), u_k(−1) = 0;
    e (K, N, n_y) e_k(t) = r(t) − y_k(t) for t = 1..N (zero off the reference points for
    PTP control); slack (K, N) max output-bound violation of the QP's prediction;
    status (K, N) QP status (0 solved); iterations (K, N); error_norm (K,) ‖e_k‖₂;
    error_max (K,) max|e_k| (both over the reference points); reference (K, N, n_y) r_k(1..N)
    of each batch (constant unless the controller's reference varies by batch, Ch. 5).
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


@eqx.filter_jit
def _simulate(plant, controller, n_batches, key, remat):
    runner = controller.prepare()
    keys = jax.random.split(key, n_batches + 1)
    y0, _, d0 = open_loop(plant, jnp.zeros((plant.N, plant.n_u)), keys[0], jnp.int32(0))
    mem = runner.init(y0, d0)

    def batch(mem, kk):
        k, key_k = kk
        ref, mask = runner.target(mem)
        mem, out = run_batch(plant, runner, mem, key_k, k)
        return mem, (*out, ref, mask)

    if remat:  # reverse mode keeps only the memory between batches, recomputes each batch
        batch = jax.checkpoint(batch)

    _, (yt, ym, u, sl, st, it, ref, mask) = lax.scan(
        batch, mem, (jnp.arange(1, n_batches + 1, dtype=jnp.int32), keys[1:]))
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
    over ``key`` for Monte-Carlo runs.

    Args:
        plant: an :class:`~jilmpc.plants.AbstractPlant`.
        controller: an :class:`~jilmpc.controllers.AbstractController`.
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
    n_batches = _check(plant, controller, n_batches)
    if not isinstance(remat, bool):
        raise TypeError(f"remat must be True or False, got {remat!r}")
    return _simulate(plant, controller, n_batches, key, remat)
