"""Gradient-based tuning of controller weights through the differentiable closed loop.

``tune(loss, init, steps=...)`` minimises ``loss(weights)`` (or
``loss(weights, key)``) with an optax optimiser over an unconstrained
parametrisation ``θ`` of the weights, so that weights stay positive:

- ``LOG``:       w = exp(θ)                  (scalars, vectors: diagonal weights)
- ``SOFTPLUS``:  w = log(1 + exp(θ))         (gentler far from 0)
- ``CHOLESKY``:  W = L Lᵀ, L = tril(θ, −1) + diag(exp(diag θ))  (full SPD matrices)
- ``IDENTITY``:  w = θ                       (unconstrained entries)

``transform`` is one of these for every leaf, or a pytree prefix of ``init``
assigning one per subtree (e.g. ``{"Q": LOG, "W": CHOLESKY}``).

A closed-loop loss is typically built with ``closed_loop_loss``: design the
controller from the weights → simulate several batches for several
realisations → mean over realisations of Σ_k ‖e_k‖² + λ·Σ_k Σ_t ‖u_k(t) − u_k(t−1)‖².
Gradients pass through the QP by its implicit (KKT) derivative, in reverse or forward mode.
With one or two weight entries ``closed_loop_loss`` takes them in forward mode
(``gradient="auto"``, :func:`forward_gradient`): one tangent per entry, nothing stored, and
cheaper there than reverse mode (benchmarks/results_sweep.txt). ``remat="batch"``
checkpoints each batch of the simulation (``simulate(..., remat=True)``): the
backward pass stores only the controller memory between batches and each step's QP
solution (``jl.qp.SOLUTION_NAME``), and recomputes the rest of one batch at a time
(never a QP solve), so memory grows with K by one memory and K·N QP solutions (not by
K batches of per-step intermediates); ``remat="realisation"`` checkpoints each
realisation's whole simulation the same way (recomputed in the backward pass with all
its intermediates: it defers rather than bounds memory). Off by default.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree
from tqdm.auto import tqdm

from ._misc import as_key, as_positive_int, check_x64, concrete, positive_vector, weight
from .qp import SOLUTION_NAME
from .simulate import simulate as jl_simulate  # closed_loop_loss has a simulate= argument

__all__ = [
    "Transform", "LOG", "SOFTPLUS", "CHOLESKY", "IDENTITY", "TuneResult", "tune",
    "to_unconstrained", "from_unconstrained", "tracking_loss", "closed_loop_loss",
    "mean_over_realisations", "cholesky_to_theta", "theta_to_spd", "with_weights",
    "forward_gradient", "FORWARD_MAX_ENTRIES",
]


def _softplus_inv(w):
    w = jnp.asarray(w)
    return w + jnp.log(-jnp.expm1(-w))  # log(exp(w) - 1), stable for large w


def theta_to_spd(theta):
    """(n, n) unconstrained θ → SPD matrix L Lᵀ with L = tril(θ, −1) + diag(exp(diag θ))."""
    theta = jnp.asarray(theta)
    L = jnp.tril(theta, -1) + jnp.diag(jnp.exp(jnp.diag(theta)))
    return L @ L.T


def cholesky_to_theta(M):
    """Inverse of ``theta_to_spd``: θ = tril(L, −1) + diag(log diag L), L = chol(M)."""
    M = jnp.asarray(M)
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise ValueError(f"CHOLESKY needs a square matrix weight, got shape {M.shape}")
    L = jnp.linalg.cholesky(M)
    return jnp.tril(L, -1) + jnp.diag(jnp.log(jnp.diag(L)))


@dataclasses.dataclass(frozen=True)
class Transform:
    """Bijection between a positive weight (``to_weight(θ)``) and its free parameter θ."""

    name: str
    to_theta: Callable
    to_weight: Callable

    def __repr__(self) -> str:
        return f"Transform({self.name})"


LOG = Transform("log", jnp.log, jnp.exp)
SOFTPLUS = Transform("softplus", _softplus_inv, jax.nn.softplus)
CHOLESKY = Transform("cholesky", cholesky_to_theta, theta_to_spd)
IDENTITY = Transform("identity", lambda w: jnp.asarray(w), lambda t: t)


def _is_tr(x) -> bool:
    return isinstance(x, Transform)


def _check_init(init, transform) -> None:
    def chk(tr, sub):
        for leaf in jax.tree.leaves(sub):
            arr = np.asarray(leaf, dtype=np.float64)
            if tr in (LOG, SOFTPLUS) and not np.all(arr > 0):
                raise ValueError(
                    f"tune: initial weights under the {tr.name} transform must be > 0, got {arr}"
                )
            if tr is CHOLESKY and (arr.ndim != 2 or np.any(np.linalg.eigvalsh(arr) <= 0)):
                raise ValueError("tune: a CHOLESKY weight must be a symmetric positive definite "
                                 "matrix")
        return None

    jax.tree.map(chk, transform, init, is_leaf=_is_tr)


def to_unconstrained(weights, transform=LOG):
    """Weights pytree → free parameters θ (``transform`` a Transform or a prefix tree of them)."""
    return jax.tree.map(lambda tr, sub: jax.tree.map(tr.to_theta, sub), transform, weights,
                        is_leaf=_is_tr)


def from_unconstrained(theta, transform=LOG):
    """Free parameters θ → weights pytree (inverse of ``to_unconstrained``)."""
    return jax.tree.map(lambda tr, sub: jax.tree.map(tr.to_weight, sub), transform, theta,
                        is_leaf=_is_tr)


class TuneResult(NamedTuple):
    """Outcome of ``tune``.

    weights: final weights; best_weights: those with the lowest recorded loss;
    loss: (steps + 1,) loss at every iterate, the last after the final update;
    weights_history: weights pytree with a leading (steps + 1) axis;
    grad_norm: (steps,) ‖∂loss/∂θ‖₂ at each step; grads: ∂loss/∂θ (θ pytree with a
    leading (steps,) axis); theta: final free parameters.
    """

    weights: Any
    best_weights: Any
    loss: np.ndarray
    weights_history: Any
    grad_norm: np.ndarray
    grads: Any
    theta: Any


def tune(
    loss: Callable,
    init,
    *,
    optimizer=None,
    steps: int,
    key=None,
    transform=LOG,
    resample: bool = False,
    jit: bool = True,
    progress: bool = False,
    callback: Callable | None = None,
) -> TuneResult:
    """Minimise ``loss`` over positive weights by gradient descent with optax.

    Args:
        loss: ``loss(weights) -> scalar`` or, when ``key`` is given,
            ``loss(weights, key) -> scalar``; differentiable in ``weights``.
        init: initial weights (pytree of positive scalars / arrays).
        optimizer: an ``optax.GradientTransformation`` acting on θ
            (default ``optax.adam(0.05)``, i.e. ≈ 5 % relative steps under LOG).
        steps: number of optimiser updates (an ``int`` ≥ 0; floats are a TypeError).
        key: PRNG key passed to ``loss`` (an integer seed s means ``jax.random.key(s)``). With ``resample=False`` (default) the
            same key is used every step: a fixed set of training realisations,
            so the loss is deterministic. With ``resample=True`` step s uses
            ``jax.random.fold_in(key, s)`` (stochastic gradient descent).
        transform: ``LOG``, ``SOFTPLUS``, ``CHOLESKY``, ``IDENTITY`` or a prefix
            tree of them over ``init`` (module docstring).
        jit: compile the value-and-gradient step (once).
        progress: show a tqdm bar with the current loss.
        callback: ``callback(step, weights, loss_value)`` after each step, on host.

    Returns:
        TuneResult (losses, weights history, gradient norms). A non-finite loss or
        gradient at step s is a ``FloatingPointError`` naming step s.

    Example:
        >>> res = tune(lambda w: (w["q"] - 2.0) ** 2, {"q": 1.0}, steps=200,
        ...            optimizer=optax.adam(0.1))
        >>> round(float(res.weights["q"]), 3)
        2.0
    """
    check_x64()
    steps = as_positive_int(steps, "tune: steps", minimum=0)
    key = None if key is None else as_key(key, "tune: key")
    init = jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.result_type(float)), init)
    _check_init(init, transform)
    optimizer = optax.adam(0.05) if optimizer is None else optimizer
    theta = to_unconstrained(init, transform)

    def objective(th, k):
        w = from_unconstrained(th, transform)
        return loss(w) if k is None else loss(w, k)

    vg = jax.value_and_grad(objective)
    val_only = objective

    def step_fn(th, opt_state, k):
        val, g = vg(th, k)
        updates, opt_state = optimizer.update(g, opt_state, th)
        th = optax.apply_updates(th, updates)
        gnorm = jnp.sqrt(sum(jnp.sum(x * x) for x in jax.tree.leaves(g)))
        return th, opt_state, val, gnorm, g

    if jit:
        step_fn = jax.jit(step_fn)

    def key_at(s):
        if key is None:
            return None
        return jax.random.fold_in(key, s) if resample else key

    opt_state = optimizer.init(theta)
    losses, gnorms, hist, grads = [], [], [theta], []
    bar = tqdm(range(steps), disable=not progress, desc="tune")
    for s in bar:
        theta, opt_state, val, gn, g = step_fn(theta, opt_state, key_at(s))
        val, gn = float(val), float(gn)
        if not np.isfinite(val):
            raise FloatingPointError(f"tune: loss is {val} at step {s}; lower the learning rate "
                                     "or check the closed loop (QP status) at these weights")
        if not np.isfinite(gn):  # the loss at step s is finite but its gradient is not
            raise FloatingPointError(
                f"tune: the gradient is non-finite (norm {gn}) at step {s} (loss {val:.6g}, "
                f"weights {jax.tree.map(np.asarray, from_unconstrained(hist[-1], transform))}); "
                "check the closed loop (QP status, rec.first_failure) at these weights")
        losses.append(val)
        gnorms.append(gn)
        grads.append(g)
        hist.append(theta)
        if progress:
            bar.set_postfix(loss=f"{val:.5g}")
        if callback is not None:
            callback(s, from_unconstrained(hist[-2], transform), val)
    if jit:  # the compiled step's loss output at the final θ (no second compilation)
        losses.append(float(step_fn(theta, opt_state, key_at(steps))[2]))
    else:
        losses.append(float(val_only(theta, key_at(steps))))
    losses = np.asarray(losses)
    w_hist = jax.tree.map(lambda *x: np.stack([np.asarray(v) for v in x]),
                          *[from_unconstrained(t, transform) for t in hist])
    best = int(np.argmin(losses))
    best_w = jax.tree.map(lambda a: a[best], w_hist)
    final_w = jax.tree.map(lambda a: a[-1], w_hist)
    g_hist = (jax.tree.map(lambda *x: np.stack([np.asarray(v) for v in x]), *grads) if grads
              else jax.tree.map(lambda a: np.zeros((0,) + np.shape(a)), theta))
    return TuneResult(final_w, best_w, losses, w_hist, np.asarray(gnorms), g_hist, theta)


_WEIGHT_SIZE = {"Q": "n_y", "S": "n_u", "R": "n_u", "P": "n_u", "W": "n_u", "E": "n_y"}


def _checked_traced(w, name: str, strict: bool):
    """A traced weight guarded by ``eqx.error_if``: NaN/inf or a negative (``strict``:
    non-positive) scalar, vector entry or matrix diagonal raises at run time, naming it.
    (A negative diagonal entry is sufficient, not necessary, for a matrix not to be PSD; the
    full eigenvalue test runs on concrete weights only.)"""
    arr = jnp.asarray(w)
    diag = jnp.diagonal(arr) if arr.ndim == 2 else arr
    sign_bad = jnp.any(diag <= 0) if strict else jnp.any(diag < 0)
    bad = jnp.logical_not(jnp.all(jnp.isfinite(arr))) | sign_bad
    need = "> 0" if strict else ">= 0 (PSD)"
    return eqx.error_if(arr, bad, f"with_weights: {name} is NaN, inf or not {need} (a traced "
                        "weight, checked at run time); keep the weights positive, e.g. tune's LOG "
                        "transform")


def with_weights(ctrl, **weights):
    """Copy of an ``jl.ILMPC`` with weights replaced (traceable).

    Each of Q, S, R, P, W may be a scalar (× I), a vector (diagonal) or a
    matrix, as in ``jl.ILMPC``; E a scalar or an (n_y,) vector. They are normalised
    as ``jl.ILMPC`` does it (``weight``, ``positive_vector`` of ``jilmpc._misc``: traced
    values are shape-checked). Concrete weights are validated in Python (NaN, inf, a
    negative or indefinite weight, a wrong shape: ValueError naming it). Traced weights
    (inside jit/grad) are guarded by ``eqx.error_if``: NaN/inf or a negative scalar, entry
    or diagonal (E: non-positive) raises when the compiled function runs, naming the weight,
    so such a weight cannot pass silently. Use inside a loss: the controller's offline
    design runs in JAX when it is simulated, so gradients reach the weights.

    Example:
        >>> sys = jl.StateSpace([[0.9]], [[1.0]], [[1.0]], dt=1.0)
        >>> ctrl = jl.ILMPC(sys, reference=np.ones((10, 1)), p=5, m=3,
        ...                 noise=jl.Noise(Qx=1e-2, Qu=1e-2, Rn=1e-2))
        >>> np.round(with_weights(ctrl, W=0.5, E=10.0).W, 6)
        Array([[0.5]], dtype=float64)
        >>> plant = jl.LinearPlant(sys, N=10)
        >>> loss = lambda w: jnp.sum(jl.simulate(plant, with_weights(ctrl, W=w), 3, 0).e ** 2)
        >>> bool(jnp.isfinite(jax.grad(loss)(0.5)))
        True
        >>> with_weights(ctrl, W=-1.0)
        Traceback (most recent call last):
        ValueError: with_weights: W must be positive semidefinite (smallest eigenvalue -1)
    """
    names, vals = [], []
    for name, w in weights.items():
        if name not in _WEIGHT_SIZE:
            raise ValueError(f"with_weights: unknown weight {name!r}; valid: {sorted(_WEIGHT_SIZE)}")
        n = getattr(ctrl, _WEIGHT_SIZE[name])
        if concrete(w) is None:
            w = _checked_traced(w, name, strict=name == "E")
        if name == "E":
            vals.append(positive_vector(w, n, "with_weights: E"))
        else:
            vals.append(weight(w, n, f"with_weights: {name}"))
        names.append(name)
    if not names:
        return ctrl
    return eqx.tree_at(lambda c: tuple(getattr(c, nm) for nm in names), ctrl, tuple(vals))


def tracking_loss(rec, roughness: float = 0.0):
    """Σ_k ‖e_k‖² + λ·Σ_k Σ_{t≥1} ‖u_k(t) − u_k(t−1)‖² for one simulated record.

    rec: a record with ``e`` (K, N, n_y) and ``u`` (K, N, n_u) (``jl.simulate``).
    """
    e = jnp.asarray(rec.e)
    val = jnp.sum(e * e)
    if roughness:
        u = jnp.asarray(rec.u)
        du = u[:, 1:, :] - u[:, :-1, :]
        val = val + roughness * jnp.sum(du * du)
    return val


# "auto" takes the gradient in forward mode up to this many weight entries: each entry costs
# forward mode about one more loss, reverse mode's cost does not grow with them, and on
# benchmarks/sweep.py's closed loops the two cross between two and four entries
FORWARD_MAX_ENTRIES = 2


def forward_gradient(loss: Callable) -> Callable:
    """``loss(weights, key) -> scalar`` whose reverse-mode derivative (``jax.grad``,
    ``jax.value_and_grad``, :func:`tune`) is taken in forward mode.

    The gradient is the Jacobian row ∂loss/∂w by ``jax.jvp``, one tangent per scalar entry of
    ``weights`` (a ``vmap`` over the basis for more than one): nothing of the loss is stored
    for a backward pass, and the cost grows with the entries. ``key`` has no derivative.
    The wrapper is a ``jax.custom_vjp``: ``jax.jvp`` / ``jax.hessian`` of it raise (use the
    plain loss for those). Every step of ``loss`` must let forward mode through (jilmpc's QP
    does; a diffrax plant needs ``adjoint=diffrax.ForwardMode()``).
    """

    @jax.custom_vjp
    def wrapped(weights, key):
        return loss(weights, key)

    def fwd(weights, key):
        flat, unravel = ravel_pytree(weights)

        def push(t):
            return jax.jvp(lambda w: loss(w, key), (weights,), (unravel(t),))

        if flat.size == 1:
            val, d = push(jnp.ones_like(flat))
            d = jnp.reshape(d, (1,))
        else:  # the value does not depend on the tangent: computed once, unbatched
            val, d = jax.vmap(push, out_axes=(None, 0))(jnp.eye(flat.size, dtype=flat.dtype))
        return val, unravel(d.astype(flat.dtype))

    def bwd(grad, ct):
        return jax.tree.map(lambda g: ct * g, grad), None

    wrapped.defvjp(fwd, bwd)
    return wrapped


def closed_loop_loss(design: Callable, plant, n_batches: int, *, n_realisations: int = 1,
                     roughness: float = 0.0, remat: bool | str = False,
                     simulate: Callable | None = None, gradient: str = "auto") -> Callable:
    """Build ``loss(weights, key)``: mean over realisations of ``tracking_loss``.

    design: ``weights -> controller`` (traceable: the controller design is JAX).
    Realisation i uses ``jax.random.split(key, n_realisations)[i]``, so a fixed
    key is a fixed training set and another key gives held-out realisations.
    remat: False, ``"batch"`` (or True: ``jax.checkpoint`` per batch inside the
    simulation, bounds memory) or ``"realisation"`` (module docstring). A custom
    ``simulate`` must accept ``remat=`` for ``"batch"``.
    gradient: how ``jax.grad`` of the loss (and :func:`tune`) is taken: ``"reverse"``
    (reverse mode through the closed loop), ``"forward"`` (:func:`forward_gradient`: one
    forward-mode tangent per weight entry, no stored intermediates) or ``"auto"``
    (default): forward mode when the weights have at most ``FORWARD_MAX_ENTRIES`` (2)
    scalar entries, ``remat`` is False, ``simulate`` is jilmpc's and ``plant.forward_mode``
    (a diffrax plant under its default adjoint is reverse-only), else reverse. Values and
    gradients agree to rounding (~1e-12 relative); a ``"forward"`` loss has no
    ``jax.jvp`` of its own.
    """
    n_realisations = as_positive_int(n_realisations, "n_realisations")
    if remat is True:
        remat = "batch"
    if remat not in (False, "batch", "realisation"):
        raise ValueError(f"remat must be False, 'batch' or 'realisation', got {remat!r}")
    if gradient not in ("auto", "reverse", "forward"):
        raise ValueError(f"gradient must be 'auto', 'reverse' or 'forward', got {gradient!r}")
    if gradient == "forward" and remat:
        raise ValueError("remat bounds reverse mode's memory; gradient='forward' stores "
                         "nothing to bound: pass remat=False or gradient='reverse'")
    plant_forward = getattr(plant, "forward_mode", True)
    if gradient == "forward" and not plant_forward:
        raise ValueError(f"gradient='forward' needs a plant that forward mode passes through; "
                         f"this {type(plant).__name__} is reverse-only (an ODEPlant: pass "
                         "adjoint=diffrax.ForwardMode()), or use gradient='reverse'")
    forward_ok = not remat and simulate is None and plant_forward
    if simulate is None:
        simulate = jl_simulate

    def one(weights, k):
        kw = {"remat": True} if remat == "batch" else {}
        return tracking_loss(simulate(plant, design(weights), n_batches, k, **kw), roughness)

    if remat == "realisation":
        one = jax.checkpoint(one, policy=jax.checkpoint_policies.save_only_these_names(SOLUTION_NAME))

    def plain(weights, key):
        return mean_over_realisations(one, weights, key, n_realisations)

    by_forward = forward_gradient(plain)

    def loss(weights, key):
        entries = sum(int(np.size(w)) for w in jax.tree.leaves(weights))
        if gradient == "forward" or (gradient == "auto" and forward_ok
                                     and entries <= FORWARD_MAX_ENTRIES):
            return by_forward(weights, key)
        return plain(weights, key)

    return loss


def mean_over_realisations(one: Callable, weights, key, n: int):
    """Mean of ``one(weights, k)`` (a scalar) over the keys ``jax.random.split(key, n)``.

    The realisations run as one ``vmap``; a single one (n = 1, with the same key
    ``split(key, 1)[0]``) is called directly: a size-1 vmap of a closed loop adds tracing
    (batching rules) and compiling (batched loop predicates) and changes nothing else.

    Example:
        >>> from jilmpc.tune import mean_over_realisations
        >>> one = lambda w, k: w * jax.random.uniform(k)
        >>> key = jax.random.key(0)
        >>> u = jax.random.uniform(jax.random.split(key, 1)[0])
        >>> bool(mean_over_realisations(one, 2.0, key, 1) == 2.0 * u)
        True
    """
    n = as_positive_int(n, "n")
    keys = jax.random.split(key, n)
    if n == 1:
        return jnp.mean(one(weights, keys[0]))
    return jnp.mean(jax.vmap(one, in_axes=(None, 0))(weights, keys))
