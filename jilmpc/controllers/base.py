"""The controller protocol: :class:`AbstractController` and its :class:`AbstractRunner`.

A controller is an ``eqx.Module`` holding its design inputs; ``prepare()`` is the offline
design (pure JAX, differentiable in the array fields) and returns a runner, whose four
methods :func:`jilmpc.simulate` calls in its scans:

    mem = runner.init(y0, d0)                 batch 0 (u ≡ 0): y0 (N+1, n_y), d0 (N+1, n_d)
    bs = runner.begin(mem)                    in-batch state at t = 0 of batch k
    bs, u, info = runner.step(mem, bs, t, y, d)   at t = 0..N−1: y_k(t), d_k(t) → u_k(t)
    mem = runner.end(mem, bs, y, d)           after the batch: y_k(N), d_k(N) → memory for k+1
    r, z = runner.target(mem)                 batch k's reference (N, n_y) and 0/1 mask

An open-loop batch-to-batch law (Chapter 1, the PTP ILC of Chapter 4) is a controller
whose ``step`` replays the stored input and whose ``end`` applies the batch update.
"""


import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from equinox import AbstractVar

__all__ = ["AbstractController", "AbstractRunner", "StepInfo", "no_info"]


class StepInfo(eqx.Module):
    """Per-step diagnostics: slack = max output-bound violation of the prediction,
    QP status (``jl.qp.SOLVED`` = 0, …) and QP iterations (0 and 0 without a QP)."""

    slack: jax.Array
    status: jax.Array
    iterations: jax.Array


def no_info() -> StepInfo:
    """The :class:`StepInfo` of a step that solves no QP."""
    z = jnp.zeros((), jnp.int32)
    return StepInfo(jnp.zeros(()), z, z)


class AbstractRunner(eqx.Module):
    """A prepared controller (module docstring for the protocol)."""

    @abc.abstractmethod
    def init(self, y0, d0):
        """Memory before batch 1 from the zero-input batch 0."""

    @abc.abstractmethod
    def begin(self, mem):
        """In-batch state at t = 0."""

    @abc.abstractmethod
    def step(self, mem, bs, t, y, d):
        """(bs, u (n_u,), StepInfo) at time t."""

    @abc.abstractmethod
    def end(self, mem, bs, y, d):
        """Memory for the next batch."""

    @abc.abstractmethod
    def target(self, mem):
        """(reference (N, n_y), mask (N, n_y)) of the batch about to run."""


class AbstractController(eqx.Module):
    """A controller for :func:`jilmpc.simulate`: static sizes ``N``, ``n_u``, ``n_y``,
    ``n_d`` (measured disturbances it uses) and the offline design ``prepare()``."""

    N: AbstractVar[int]
    n_u: AbstractVar[int]
    n_y: AbstractVar[int]
    n_d: AbstractVar[int]

    @abc.abstractmethod
    def prepare(self) -> AbstractRunner:
        """Offline design: the runner."""
