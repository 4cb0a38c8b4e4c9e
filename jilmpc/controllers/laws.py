"""Classic ILC laws of Chapter 1 as pure (init, update) pairs over lifted vectors, and
:class:`ILCController`, which runs any of them under :func:`jilmpc.simulate`.

Every law is an :class:`ILCLaw` (as optax's GradientTransformation):
``state = law.init(u1)`` and ``u_next, state = law.update(e_k, state)``, over lifted
vectors u = [u(0); …; u(N−1)] (N n_u,) and e = [e(1); …; e(N)] (N n_y,), e = r − y.
Gains may be traced: build the law inside ``jit``/``vmap``/``grad`` to batch or
differentiate over them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._misc import as_positive_int, concrete, weight
from ..lifted import cumulative_matrix, difference_matrix
from .base import AbstractController, AbstractRunner, no_info

__all__ = [
    "ILCLaw", "ILCState", "ILCController", "ILCRunner", "general_law", "pid_law", "arimoto_law",
    "pid_matrix", "togai_yamano_law", "tao_law", "tao_matrices", "amann_law", "lee_law",
    "higher_order_law",
]


class ILCState(eqx.Module):
    """State of a Chapter 1 law between batches.

    u: (N n_u,) input to apply in the next batch; memory: law-specific pytree (the
    past inputs and errors of higher-order ILC, else ``()``); k: int32 number of
    updates so far.
    """

    u: jax.Array
    memory: tuple
    k: jax.Array


class ILCLaw(NamedTuple):
    """An ILC law as a pure (init, update) pair.

    init(u1) -> ILCState, with u1 the (N n_u,) lifted input of batch 1;
    update(e_k, state) -> (u_{k+1}, state), with e_k the (N n_y,) lifted error of batch k.

    Example:
        >>> law = pid_law(Phi=1.0)                        # any law: an (init, update) pair
        >>> state = law.init(jnp.zeros(2))
        >>> u2, state = law.update(jnp.array([0.5, 0.25]), state)
        >>> u2, int(state.k)
        (Array([0.5 , 0.25], dtype=float64), 1)
    """

    init: Callable
    update: Callable


def _f64(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


def _gain(value, shape: tuple[int, int], name: str):
    """Scalar (times I, square only), vector (diagonal) or matrix gain of ``shape``."""
    g = _f64(value)
    if g.ndim == 0:
        if shape[0] != shape[1]:
            raise ValueError(f"{name} must be a {shape} matrix (a scalar only fits a square gain)")
        return g * jnp.eye(shape[0])
    if g.ndim == 1:
        if shape[0] != shape[1] or g.shape[0] != shape[0]:
            raise ValueError(f"{name} as a vector must have length {shape[0]} (a diagonal gain)")
        return jnp.diag(g)
    if g.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(g.shape)}")
    if concrete(g) is not None and not bool(np.all(np.isfinite(np.asarray(g)))):
        raise ValueError(f"{name} contains NaN or inf")
    return g


def _plain_init(u1):
    u1 = _f64(u1)
    if u1.ndim != 1:
        raise ValueError(f"u1 must be the lifted input (N n_u,), got shape {tuple(u1.shape)}")
    return ILCState(u=u1, memory=(), k=jnp.int32(0))


def _split(e, n_y: int, name: str = "e"):
    e = _f64(e)
    if e.ndim != 1 or e.shape[0] % n_y:
        raise ValueError(f"{name} must be a lifted (N n_y,) vector with n_y = {n_y}, got shape {tuple(e.shape)}")
    return e.reshape(-1, n_y)


def general_law(T_u, T_e) -> ILCLaw:
    """The general lifted law u_{k+1} = T_u u_k + T_e e_k (1.16).

    Args:
        T_u: (N n_u, N n_u) input filter (the identity for the classic laws).
        T_e: (N n_u, N n_y) learning matrix.

    Example (Example 1.1, law (1.23)):
        >>> G = jl.lifted(jl.StateSpace([[0.9]], [[1.0]], [[1.0]]), 4)[0]   # exact model
        >>> law = general_law(jnp.eye(4), jnp.linalg.pinv(G))
        >>> state = law.init(jnp.zeros(4))                        # u_1 = 0, so e_1 = r
        >>> u2, state = law.update(jnp.ones(4), state)
        >>> np.round(G @ u2, 6)                                   # one batch to e_2 = 0
        Array([1., 1., 1., 1.], dtype=float64)
    """
    T_u, T_e = _f64(T_u), _f64(T_e)
    if T_u.ndim != 2 or T_u.shape[0] != T_u.shape[1] or T_e.ndim != 2 or T_e.shape[0] != T_u.shape[0]:
        raise ValueError(f"T_u must be (n, n) and T_e (n, m) with the same n; got {T_u.shape} and {T_e.shape}")

    def update(e, state):
        u = T_u @ state.u + T_e @ _f64(e)
        return u, ILCState(u=u, memory=state.memory, k=state.k + 1)

    return ILCLaw(_plain_init, update)


def _timewise_law(step: Callable, n_y: int) -> ILCLaw:
    """u_{k+1}(t) = u_k(t) + step(E)(t), E = (N, n_y) errors e(1..N); step returns (N, n_u)."""

    def update(e, state):
        du = step(_split(e, n_y))
        u = state.u + du.reshape(-1)
        return u, ILCState(u=u, memory=state.memory, k=state.k + 1)

    return ILCLaw(_plain_init, update)


def pid_law(Phi=None, Gamma=None, Psi=None, *, n_u: int | None = None, n_y: int | None = None,
            dt: float = 1.0, e0=None) -> ILCLaw:
    """Arimoto's PID-type law (1.4) in discrete time.

    Each term is taken one step ahead, since e(t+1) is the first error u(t) affects:

        u_{k+1}(t) = u_k(t) + Φ e_k(t+1) + Γ (e_k(t+1) − e_k(t))/dt + Ψ dt Σ_{τ=1}^{t+1} e_k(τ),

    for t = 0..N−1, with e_k(0) = ``e0`` (default 0: the initial state is reset to the
    reference). Lifted: T_e = :func:`pid_matrix` (a (1.16) law with T_u = I).

    Args:
        Phi, Gamma, Psi: (n_u, n_y) gains (``None`` = 0; scalars/vectors allowed when
            n_u = n_y). Give ``n_u``/``n_y`` if all are scalars.
        dt: sampling interval of the derivative and integral.
        e0: (n_y,) error at t = 0.

    Example:
        >>> law = pid_law(Phi=0.5)                       # P-type: u_{k+1}(t) = u_k(t) + 0.5 e_k(t+1)
        >>> u, state = law.update(jnp.array([1.0, 2.0, 3.0]), law.init(jnp.zeros(3)))
        >>> u
        Array([0.5, 1. , 1.5], dtype=float64)
    """
    gains = [g for g in (Phi, Gamma, Psi) if g is not None]
    if not gains:
        raise ValueError("give at least one of Phi, Gamma, Psi")
    shape = None
    for g in gains:
        if jnp.ndim(g) == 2:
            shape = tuple(jnp.shape(g))
    if shape is None:
        if n_u is None and n_y is None:
            ref = max(gains, key=jnp.ndim)
            n = jnp.shape(ref)[0] if jnp.ndim(ref) == 1 else 1
            shape = (n, n)
        else:
            shape = (n_u or n_y, n_y or n_u)
    P, D, In = (_gain(g, shape, nm) if g is not None else jnp.zeros(shape)
                for g, nm in ((Phi, "Phi"), (Gamma, "Gamma"), (Psi, "Psi")))
    ny = shape[1]
    E0 = jnp.zeros(ny) if e0 is None else _f64(e0).reshape(ny)
    dt = _f64(dt)

    def step(E):
        Eprev = jnp.concatenate([E0[None], E[:-1]], axis=0)
        Ecum = jnp.cumsum(E, axis=0)
        return E @ P.T + ((E - Eprev) / dt) @ D.T + (dt * Ecum) @ In.T

    return _timewise_law(step, ny)


def arimoto_law(Gamma, *, dt: float = 1.0, e0=None) -> ILCLaw:
    """Arimoto's D-type law (1.2) in discrete time: u_{k+1}(t) = u_k(t) + Γ (e_k(t+1) − e_k(t))/dt.

    e_k(0) = ``e0`` (default 0). Convergence needs ρ(I − CBΓ/dt) < 1, the discrete
    counterpart of (1.3). See :func:`pid_law` for the shapes.

    Example:
        >>> law = arimoto_law(1.0)                       # e_k(t+1) − e_k(t), e_k(0) = 0
        >>> u, state = law.update(jnp.array([1.0, 3.0, 6.0]), law.init(jnp.zeros(3)))
        >>> u
        Array([1., 2., 3.], dtype=float64)
    """
    return pid_law(Gamma=Gamma, dt=dt, e0=e0)


def pid_matrix(N: int, Phi=None, Gamma=None, Psi=None, *, n_u: int = 1, n_y: int = 1,
               dt: float = 1.0):
    """Lifted learning matrix T_e (N n_u, N n_y) of :func:`pid_law` (with e0 = 0).

    Example:
        >>> pid_matrix(3, Phi=0.5, Gamma=1.0)            # 0.5 I + the difference matrix
        Array([[ 1.5,  0. ,  0. ],
               [-1. ,  1.5,  0. ],
               [ 0. , -1. ,  1.5]], dtype=float64)
    """
    shape = (n_u, n_y)
    for g in (Phi, Gamma, Psi):
        if g is not None and jnp.ndim(g) == 2:
            shape = tuple(jnp.shape(g))
    P, D, In = (_gain(g, shape, nm) if g is not None else jnp.zeros(shape)
                for g, nm in ((Phi, "Phi"), (Gamma, "Gamma"), (Psi, "Psi")))
    I_N = jnp.eye(N)
    Dm = difference_matrix(N, 1)
    Cm = cumulative_matrix(N, 1)
    return jnp.kron(I_N, P) + jnp.kron(Dm, D) / dt + dt * jnp.kron(Cm, In)


def togai_yamano_law(B, *, method: str = "steepest", K=1.0) -> ILCLaw:
    """Togai–Yamano's optimal learning law (1.6)–(1.10): u_{k+1}(t) = u_k(t) + G_t e_k(t+1).

    With e = r − y (this library's sign; the thesis prints the signs of e = y − r) the
    gains that decrease ½ e(t+1)ᵀ e(t+1) are

    * ``"steepest"`` (1.8): G = K Bᵀ (K a scalar or (n_u, n_u) step size);
    * ``"newton"`` (1.9): G_t = α_t Bᵀ with the exact line-search step
      α_t = ‖Bᵀe(t+1)‖² / ‖B Bᵀ e(t+1)‖² (the thesis prints ‖e‖²/‖BᵀBe‖², which is not
      dimensionally consistent; this is the minimiser of ‖e − α BBᵀe‖ it stands for);
    * ``"gauss_newton"`` (1.10): G = (BᵀB)⁻¹Bᵀ (the pseudo-inverse).

    Args:
        B: (n_y, n_u) one-step input-to-output map: B when C = I as in [22], C B in general.

    Example:
        >>> law = togai_yamano_law([[2.0]], method="gauss_newton")   # G = B⁺ = 1/2
        >>> law.update(jnp.array([1.0, 4.0]), law.init(jnp.zeros(2)))[0]
        Array([0.5, 2. ], dtype=float64)
        >>> law = togai_yamano_law([[2.0]], K=0.1)                    # steepest: G = K Bᵀ = 0.2
        >>> law.update(jnp.array([1.0, 4.0]), law.init(jnp.zeros(2)))[0]
        Array([0.2, 0.8], dtype=float64)
    """
    B = _f64(B)
    if B.ndim == 1:
        B = B.reshape(-1, 1)
    if B.ndim != 2:
        raise ValueError(f"B must be an (n_y, n_u) matrix, got shape {tuple(B.shape)}")
    n_y, n_u = B.shape
    if method == "steepest":
        G = _gain(K, (n_u, n_u), "K") @ B.T

        def step(E):
            return E @ G.T
    elif method == "newton":

        def step(E):
            g = E @ B                                 # rows: (Bᵀ e)ᵀ
            Bg = g @ B.T
            num = jnp.sum(g * g, axis=1)
            den = jnp.sum(Bg * Bg, axis=1)
            alpha = jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 0.0)
            return alpha[:, None] * g
    elif method == "gauss_newton":
        G = jnp.linalg.pinv(B)

        def step(E):
            return E @ G.T
    else:
        raise ValueError(f"method must be 'steepest', 'newton' or 'gauss_newton', got {method!r}")
    return _timewise_law(step, n_y)


def _tao_gains(B, Q, R):
    """(K_u, K_e) = (BᵀQB + R)⁻¹(BᵀQB, BᵀQ) of (1.11), (n_u, n_u) and (n_u, n_y)."""
    B = _f64(B)
    if B.ndim == 1:
        B = B.reshape(-1, 1)
    n_y, n_u = B.shape
    Qm = weight(Q, n_y, "Q")
    Rm = weight(R, n_u, "R")
    H = B.T @ Qm @ B + Rm
    if concrete(H) is not None and np.linalg.eigvalsh(np.asarray(H)).min() <= 1e-12 * max(1.0, float(jnp.abs(H).max())):
        raise ValueError("BᵀQB + R must be positive definite: increase R or check B")
    return jnp.linalg.solve(H, B.T @ Qm @ B), jnp.linalg.solve(H, B.T @ Qm)


def tao_law(B, Q=1.0, R=0.0) -> ILCLaw:
    """Tao et al.'s input-penalised law (1.11).

    u_{k+1}(t) minimises ½ e_{k+1}(t+1)ᵀQ e_{k+1}(t+1) + ½ u_{k+1}(t)ᵀR u_{k+1}(t) with the
    one-step prediction e_{k+1}(t+1) = e_k(t+1) − B (u_{k+1}(t) − u_k(t)):

        u_{k+1}(t) = (BᵀQB + R)⁻¹ (BᵀQB u_k(t) + BᵀQ e_k(t+1)).

    A (1.16) law with T_u ≠ I: for R > 0 the error does not go to zero, see (1.17).

    Args:
        B: (n_y, n_u) one-step map (C B); Q: (n_y)² weight; R: (n_u)² weight, BᵀQB + R ≻ 0.

    Example:
        >>> law = tao_law([[1.0]], Q=1.0, R=1.0)         # (1 + 1)⁻¹ (u_k + e_k(t+1))
        >>> law.update(jnp.array([1.0, 3.0]), law.init(jnp.array([1.0, 1.0])))[0]
        Array([1., 2.], dtype=float64)
    """
    Ku, Ke = _tao_gains(B, Q, R)
    n_u, n_y = Ke.shape

    def update(e, state):
        E = _split(e, n_y)
        U = state.u.reshape(-1, n_u)
        u = (U @ Ku.T + E @ Ke.T).reshape(-1)
        return u, ILCState(u=u, memory=state.memory, k=state.k + 1)

    return ILCLaw(_plain_init, update)


def tao_matrices(N: int, B, Q=1.0, R=0.0):
    """Lifted (T_u, T_e) of :func:`tao_law` over N steps, for the (1.16)/(1.17) analysis.

    Example:
        >>> T_u, T_e = tao_matrices(2, [[1.0]], Q=1.0, R=1.0)
        >>> np.diag(T_u), np.diag(T_e)
        (array([0.5, 0.5]), array([0.5, 0.5]))
    """
    Ku, Ke = _tao_gains(B, Q, R)
    I_N = jnp.eye(N)
    return jnp.kron(I_N, Ku), jnp.kron(I_N, Ke)


def amann_law(G, Q=1.0, R=1.0) -> ILCLaw:
    """Amann et al.'s law (1.15): u_{k+1} = u_k + R⁻¹GᵀQ e_k.

    Args:
        G: (N n_y, N n_u) lifted model (1.13); Q: lifted output weight; R: lifted input-
            change weight (positive definite). Scalars, vectors (diagonals) or matrices.

    Example:
        >>> law = amann_law(jnp.eye(2), Q=1.0, R=2.0)    # u_{k+1} = u_k + e_k / 2
        >>> law.update(jnp.array([1.0, -2.0]), law.init(jnp.ones(2)))[0]
        Array([1.5, 0. ], dtype=float64)
    """
    G = _f64(G)
    Qm = weight(Q, G.shape[0], "Q")
    Rm = weight(R, G.shape[1], "R", definite=True)
    return general_law(jnp.eye(G.shape[1]), jnp.linalg.solve(Rm, G.T @ Qm))


def lee_law(G, Q=1.0, R=0.0) -> ILCLaw:
    """Lee et al.'s Q-ILC law (1.15): u_{k+1} = u_k + (GᵀQG + R)⁻¹GᵀQ e_k, the minimiser of
    (1.14) with the model e_{k+1} = e_k − G Δu.

    Args:
        G: (N n_y, N n_u) lifted model; Q, R: lifted weights with GᵀQG + R ≻ 0.

    Example:
        >>> G = jl.lifted(jl.StateSpace([[0.9]], [[1.0]], [[1.0]]), 3)[0]
        >>> law = lee_law(G, Q=1.0, R=0.0)               # R = 0 and an exact G: e_2 = 0
        >>> u2, _ = law.update(jnp.ones(3), law.init(jnp.zeros(3)))
        >>> np.round(G @ u2, 6)
        Array([1., 1., 1.], dtype=float64)
    """
    G = _f64(G)
    Qm = weight(Q, G.shape[0], "Q")
    Rm = weight(R, G.shape[1], "R")
    H = G.T @ Qm @ G + Rm
    if concrete(H) is not None and np.linalg.eigvalsh(np.asarray(0.5 * (H + H.T))).min() <= 1e-12 * max(1.0, float(jnp.abs(H).max())):
        raise ValueError("GᵀQG + R must be positive definite: give R > 0 or a G of full column rank")
    return general_law(jnp.eye(G.shape[1]), jnp.linalg.solve(H, G.T @ Qm))


def higher_order_law(Lambdas, Gammas) -> ILCLaw:
    """Higher-order ILC (1.18): u_{k+1} = Σ_{j=0}^{n} Λ_{k−j} u_{k−j} + Σ_{j=0}^{n} Γ_{k−j} e_{k−j}.

    Args:
        Lambdas: (n+1, N n_u, N n_u), Lambdas[j] multiplies u_{k−j}.
        Gammas: (n+1, N n_u, N n_y), Gammas[j] multiplies e_{k−j}.

    Before batch 1 the past inputs are taken equal to u_1 and the past errors as zero.
    With n = 0 this is :func:`general_law` (T_u = Λ_0, T_e = Γ_0).

    Example:
        >>> n = 2                                        # n = 1: u_{k+1} = ½u_k + ½u_{k−1} + ½e_k
        >>> law = higher_order_law(jnp.stack([0.5 * jnp.eye(n), 0.5 * jnp.eye(n)]),
        ...                        jnp.stack([0.5 * jnp.eye(n), jnp.zeros((n, n))]))
        >>> state = law.init(jnp.ones(n))                # the past input is taken equal to u_1
        >>> u2, state = law.update(jnp.array([2.0, 0.0]), state)
        >>> u2
        Array([2., 1.], dtype=float64)
    """
    L, Gm = _f64(Lambdas), _f64(Gammas)
    if L.ndim != 3 or Gm.ndim != 3 or L.shape[0] != Gm.shape[0] or L.shape[1] != Gm.shape[1] \
            or L.shape[1] != L.shape[2]:
        raise ValueError(f"Lambdas must be (n+1, N n_u, N n_u) and Gammas (n+1, N n_u, N n_y); "
                         f"got {L.shape} and {Gm.shape}")
    depth, m = L.shape[0], Gm.shape[2]

    def init(u1):
        s = _plain_init(u1)
        return ILCState(u=s.u, memory=(jnp.tile(s.u, (depth, 1)), jnp.zeros((depth, m))), k=s.k)

    def update(e, state):
        hu, he = state.memory
        he = jnp.concatenate([_f64(e)[None], he[:-1]], axis=0)
        u = jnp.einsum("jab,jb->a", L, hu) + jnp.einsum("jab,jb->a", Gm, he)
        hu = jnp.concatenate([u[None], hu[:-1]], axis=0)
        return u, ILCState(u=u, memory=(hu, he), k=state.k + 1)

    return ILCLaw(init, update)




# --- running a law in the closed loop ------------------------------------------


class ILCRunner(AbstractRunner):
    """Runner of :class:`ILCController`: the memory is the law's :class:`ILCState`, the
    in-batch state the measured outputs y_k(0..N) (N+1, n_y) collected so far."""

    law: ILCLaw
    reference: jax.Array
    u1: jax.Array | None
    N: int = eqx.field(static=True)
    n_u: int = eqx.field(static=True)
    n_y: int = eqx.field(static=True)

    def _update(self, state, y):
        """The law's update from the measured outputs y (N+1, n_y), t = 0..N."""
        return self.law.update((self.reference - y[1:]).reshape(-1), state)[1]

    def init(self, y0, d0):
        if self.u1 is not None:
            return self.law.init(self.u1.reshape(-1))
        # batch 0 (u_0 ≡ 0) is the law's first batch: u_1 is its update from e_0
        return self._update(self.law.init(jnp.zeros(self.N * self.n_u)), y0)

    def begin(self, mem):
        return jnp.zeros((self.N + 1, self.n_y))

    def step(self, mem, bs, t, y, d):
        return bs.at[t].set(y), mem.u.reshape(self.N, self.n_u)[t], no_info()

    def end(self, mem, bs, y, d):
        return self._update(mem, bs.at[self.N].set(y))

    def target(self, mem):
        return self.reference, jnp.ones_like(self.reference)


class ILCController(AbstractController):
    """An open-loop batch-to-batch :class:`ILCLaw` as a controller of :func:`jilmpc.simulate`.

    Batch k applies the stored input u_k(t) open loop (no feedback within the batch:
    ``step`` replays it, every step's :class:`~jilmpc.controllers.StepInfo` is
    :func:`~jilmpc.controllers.no_info`); after the batch, e_k = r − y_k from the measured
    outputs y_k(1..N) and u_{k+1} = ``law.update(e_k)``.

    Args:
        law: an :class:`ILCLaw` for lifted vectors of N n_u inputs and N n_y errors.
        reference: r(1..N), (N, n_y) (a 1-D (N,) array is one output).
        n_u: inputs per step (default: from ``u1``, else n_y).
        u1: input of batch 1, (N, n_u), (N n_u,) lifted or a scalar. Default ``None``:
            the zero-input batch 0 of :func:`jilmpc.simulate` is the law's first batch
            (u_0 ≡ 0) and u_1 is its update from e_0, so batch 1 has learned from batch 0
            as :class:`~jilmpc.ILMPC` has. With ``u1`` given, batch 0 is not used.

    Example (Lee's Q-ILC (1.15) on the model's lifted matrix):
        >>> plant = jl.StateSpace([[0.9]], [[1.0]], [[1.0]])
        >>> model = jl.StateSpace([[0.85]], [[1.1]], [[1.0]])          # mismatched
        >>> G = jl.lifted(model, 10)[0]
        >>> ctrl = ILCController(lee_law(G, Q=1.0, R=0.01), reference=np.ones(10))
        >>> rec = jl.simulate(jl.LinearPlant(plant, 10), ctrl, 20, jax.random.key(0))
        >>> rec.error_norm.shape, bool(rec.error_norm[-1] < 1e-6 * rec.error_norm[0])
        ((20,), True)
    """

    law: ILCLaw
    reference: jax.Array
    u1: jax.Array | None
    N: int = eqx.field(static=True)
    n_u: int = eqx.field(static=True)
    n_y: int = eqx.field(static=True)
    n_d: int = eqx.field(static=True)

    def __init__(self, law: ILCLaw, reference, *, n_u: int | None = None, u1=None):
        if not isinstance(law, ILCLaw):
            raise TypeError(f"law must be an ILCLaw (e.g. jl.lee_law(G)), got {type(law).__name__}")
        try:
            r = _f64(reference)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"reference must be an (N, n_y) array of numbers, got {type(reference).__name__}") from exc
        if r.ndim == 1:
            r = r[:, None]
        if r.ndim != 2 or r.shape[0] < 1:
            raise ValueError(f"reference must be r(1..N) of shape (N, n_y), got {tuple(r.shape)}")
        if concrete(r) is not None and not bool(np.all(np.isfinite(np.asarray(r)))):
            raise ValueError("reference contains NaN or inf")
        N, n_y = r.shape
        if u1 is not None:
            try:
                u = _f64(u1)
            except (TypeError, ValueError) as exc:
                raise TypeError(f"u1 must be an (N, n_u) array of numbers, got {type(u1).__name__}") from exc
            if n_u is None:  # from u1's shape: (N, n_u) or (N n_u,); a scalar fits n_u = n_y
                n_u = u.shape[1] if u.ndim == 2 else (max(u.shape[0] // N, 1) if u.ndim == 1 else n_y)
            if u.ndim == 0:
                u = jnp.full((N, n_u), u)
            elif u.ndim == 1 and u.shape[0] == N * n_u:
                u = u.reshape(N, n_u)
            if u.shape != (N, n_u):
                raise ValueError(f"u1 must be ({N}, {n_u}), lifted ({N * n_u},) or a scalar, got "
                                 f"shape {tuple(_f64(u1).shape)}")
            u1 = u
        n_u = n_y if n_u is None else as_positive_int(n_u, "n_u")
        state = jax.eval_shape(law.init, jax.ShapeDtypeStruct((N * n_u,), r.dtype))
        try:
            out = jax.eval_shape(law.update, jax.ShapeDtypeStruct((N * n_y,), r.dtype), state)[0]
        except (TypeError, ValueError) as exc:
            raise ValueError(f"law does not fit N = {N}, n_u = {n_u}, n_y = {n_y} (from the "
                             f"reference and n_u/u1): {exc}") from exc
        if out.shape != (N * n_u,):
            raise ValueError(f"law's update returns shape {out.shape}, not the lifted input "
                             f"({N * n_u},): give n_u (or u1) of the plant")
        self.law, self.reference, self.u1 = law, r, u1
        self.N, self.n_u, self.n_y, self.n_d = int(N), int(n_u), int(n_y), 0

    def prepare(self) -> ILCRunner:
        return ILCRunner(self.law, self.reference, self.u1, self.N, self.n_u, self.n_y)
