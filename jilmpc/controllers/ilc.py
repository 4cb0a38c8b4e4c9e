"""Classic ILC laws of Chapter 1 and the open-loop point-to-point ILC baseline
of Chapter 4, each a pure (init, update) pair over lifted vectors."""

from __future__ import annotations

# --- Chapter 1 laws ------------------------------------------------------------
#
# Every law is a pair of pure functions bundled in an :class:`ILCLaw` (as optax's
# GradientTransformation): ``state = law.init(u1)`` and
# ``u_next, state = law.update(e_k, state)``, over lifted vectors
# u = [u(0); …; u(N−1)] (N n_u,) and e = [e(1); …; e(N)] (N n_y,), e = r − y.
# Gains may be traced: build the law inside ``jit``/``vmap``/``grad`` to batch or
# differentiate over them. :func:`run_lifted` is the batch loop (``lax.scan``).

# isort: split
from collections.abc import Callable as _Callable  # noqa: E402
from typing import NamedTuple as _NamedTuple  # noqa: E402

import equinox as _eqx1  # noqa: E402
import jax as _jax1  # noqa: E402
import jax.numpy as _jnp1  # noqa: E402
import numpy as _np1  # noqa: E402


class ILCState(_eqx1.Module):
    """State of a Chapter 1 law between batches.

    u: (N n_u,) input to apply in the next batch; memory: law-specific pytree (the
    past inputs and errors of higher-order ILC, else ``()``); k: int32 number of
    updates so far.
    """

    u: _jax1.Array
    memory: tuple
    k: _jax1.Array


class ILCLaw(_NamedTuple):
    """An ILC law as a pure (init, update) pair.

    init(u1) -> ILCState, with u1 the (N n_u,) lifted input of batch 1;
    update(e_k, state) -> (u_{k+1}, state), with e_k the (N n_y,) lifted error of batch k.
    """

    init: _Callable
    update: _Callable


class LiftedRecord(_eqx1.Module):
    """Batch-wise record of :func:`run_lifted`: u (K, N n_u), y and e (K, N n_y),
    error_norm (K,) = ‖e_k‖₂ (batch k = 1..K is row k − 1)."""

    u: _jax1.Array
    y: _jax1.Array
    e: _jax1.Array
    error_norm: _jax1.Array


def _f64(x):
    return _jnp1.asarray(x, dtype=_jnp1.result_type(float))


def _is_concrete(*xs) -> bool:
    return not any(isinstance(x, _jax1.core.Tracer) for x in xs)


def _gain(value, shape: tuple[int, int], name: str):
    """Scalar (times I, square only), vector (diagonal) or matrix gain of ``shape``."""
    g = _f64(value)
    if g.ndim == 0:
        if shape[0] != shape[1]:
            raise ValueError(f"{name} must be a {shape} matrix (a scalar only fits a square gain)")
        return g * _jnp1.eye(shape[0])
    if g.ndim == 1:
        if shape[0] != shape[1] or g.shape[0] != shape[0]:
            raise ValueError(f"{name} as a vector must have length {shape[0]} (a diagonal gain)")
        return _jnp1.diag(g)
    if g.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(g.shape)}")
    if _is_concrete(g) and not bool(_np1.all(_np1.isfinite(_np1.asarray(g)))):
        raise ValueError(f"{name} contains NaN or inf")
    return g


def _lifted_weight1(value, n: int, name: str, *, definite: bool = False):
    """Lifted weight (scalar, (n,) or (n, n)); PSD (PD if ``definite``) checked when concrete."""
    W = _gain(value, (n, n), name)
    if _is_concrete(W):
        from .._misc import as_weight

        as_weight(_np1.asarray(W), n, name, definite=definite)
    return W


def _plain_init(u1):
    u1 = _f64(u1)
    if u1.ndim != 1:
        raise ValueError(f"u1 must be the lifted input (N n_u,), got shape {tuple(u1.shape)}")
    return ILCState(u=u1, memory=(), k=_jnp1.int32(0))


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
        >>> law = general_law(jnp.eye(N), jnp.linalg.pinv(G_model))
    """
    T_u, T_e = _f64(T_u), _f64(T_e)
    if T_u.ndim != 2 or T_u.shape[0] != T_u.shape[1] or T_e.ndim != 2 or T_e.shape[0] != T_u.shape[0]:
        raise ValueError(f"T_u must be (n, n) and T_e (n, m) with the same n; got {T_u.shape} and {T_e.shape}")

    def update(e, state):
        u = T_u @ state.u + T_e @ _f64(e)
        return u, ILCState(u=u, memory=state.memory, k=state.k + 1)

    return ILCLaw(_plain_init, update)


def _timewise_law(step: _Callable, n_y: int) -> ILCLaw:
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
    """
    gains = [g for g in (Phi, Gamma, Psi) if g is not None]
    if not gains:
        raise ValueError("give at least one of Phi, Gamma, Psi")
    shape = None
    for g in gains:
        if _jnp1.ndim(g) == 2:
            shape = tuple(_jnp1.shape(g))
    if shape is None:
        if n_u is None and n_y is None:
            ref = max(gains, key=_jnp1.ndim)
            n = _jnp1.shape(ref)[0] if _jnp1.ndim(ref) == 1 else 1
            shape = (n, n)
        else:
            shape = (n_u or n_y, n_y or n_u)
    P, D, In = (_gain(g, shape, nm) if g is not None else _jnp1.zeros(shape)
                for g, nm in ((Phi, "Phi"), (Gamma, "Gamma"), (Psi, "Psi")))
    ny = shape[1]
    E0 = _jnp1.zeros(ny) if e0 is None else _f64(e0).reshape(ny)
    dt = _f64(dt)

    def step(E):
        Eprev = _jnp1.concatenate([E0[None], E[:-1]], axis=0)
        Ecum = _jnp1.cumsum(E, axis=0)
        return E @ P.T + ((E - Eprev) / dt) @ D.T + (dt * Ecum) @ In.T

    return _timewise_law(step, ny)


def arimoto_law(Gamma, *, dt: float = 1.0, e0=None) -> ILCLaw:
    """Arimoto's D-type law (1.2) in discrete time: u_{k+1}(t) = u_k(t) + Γ (e_k(t+1) − e_k(t))/dt.

    e_k(0) = ``e0`` (default 0). Convergence needs ρ(I − CBΓ/dt) < 1, the discrete
    counterpart of (1.3). See :func:`pid_law` for the shapes.
    """
    return pid_law(Gamma=Gamma, dt=dt, e0=e0)


def pid_matrix(N: int, Phi=None, Gamma=None, Psi=None, *, n_u: int = 1, n_y: int = 1,
               dt: float = 1.0):
    """Lifted learning matrix T_e (N n_u, N n_y) of :func:`pid_law` (with e0 = 0)."""
    from ..lifted import cumulative_matrix, difference_matrix

    shape = (n_u, n_y)
    for g in (Phi, Gamma, Psi):
        if g is not None and _jnp1.ndim(g) == 2:
            shape = tuple(_jnp1.shape(g))
    P, D, In = (_gain(g, shape, nm) if g is not None else _jnp1.zeros(shape)
                for g, nm in ((Phi, "Phi"), (Gamma, "Gamma"), (Psi, "Psi")))
    I_N = _jnp1.eye(N)
    Dm = difference_matrix(N, 1)
    Cm = cumulative_matrix(N, 1)
    return _jnp1.kron(I_N, P) + _jnp1.kron(Dm, D) / dt + dt * _jnp1.kron(Cm, In)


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
            num = _jnp1.sum(g * g, axis=1)
            den = _jnp1.sum(Bg * Bg, axis=1)
            alpha = _jnp1.where(den > 0, num / _jnp1.where(den > 0, den, 1.0), 0.0)
            return alpha[:, None] * g
    elif method == "gauss_newton":
        G = _jnp1.linalg.pinv(B)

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
    Qm = _lifted_weight1(Q, n_y, "Q")
    Rm = _lifted_weight1(R, n_u, "R")
    H = B.T @ Qm @ B + Rm
    if _is_concrete(H) and _np1.linalg.eigvalsh(_np1.asarray(H)).min() <= 1e-12 * max(1.0, float(_jnp1.abs(H).max())):
        raise ValueError("BᵀQB + R must be positive definite: increase R or check B")
    return _jnp1.linalg.solve(H, B.T @ Qm @ B), _jnp1.linalg.solve(H, B.T @ Qm)


def tao_law(B, Q=1.0, R=0.0) -> ILCLaw:
    """Tao et al.'s input-penalised law (1.11).

    u_{k+1}(t) minimises ½ e_{k+1}(t+1)ᵀQ e_{k+1}(t+1) + ½ u_{k+1}(t)ᵀR u_{k+1}(t) with the
    one-step prediction e_{k+1}(t+1) = e_k(t+1) − B (u_{k+1}(t) − u_k(t)):

        u_{k+1}(t) = (BᵀQB + R)⁻¹ (BᵀQB u_k(t) + BᵀQ e_k(t+1)).

    A (1.16) law with T_u ≠ I: for R > 0 the error does not go to zero, see (1.17).

    Args:
        B: (n_y, n_u) one-step map (C B); Q: (n_y)² weight; R: (n_u)² weight, BᵀQB + R ≻ 0.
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
    """Lifted (T_u, T_e) of :func:`tao_law` over N steps, for the (1.16)/(1.17) analysis."""
    Ku, Ke = _tao_gains(B, Q, R)
    I_N = _jnp1.eye(N)
    return _jnp1.kron(I_N, Ku), _jnp1.kron(I_N, Ke)


def amann_law(G, Q=1.0, R=1.0) -> ILCLaw:
    """Amann et al.'s law (1.15): u_{k+1} = u_k + R⁻¹GᵀQ e_k.

    Args:
        G: (N n_y, N n_u) lifted model (1.13); Q: lifted output weight; R: lifted input-
            change weight (positive definite). Scalars, vectors (diagonals) or matrices.
    """
    G = _f64(G)
    Qm = _lifted_weight1(Q, G.shape[0], "Q")
    Rm = _lifted_weight1(R, G.shape[1], "R", definite=True)
    return general_law(_jnp1.eye(G.shape[1]), _jnp1.linalg.solve(Rm, G.T @ Qm))


def lee_law(G, Q=1.0, R=0.0) -> ILCLaw:
    """Lee et al.'s Q-ILC law (1.15): u_{k+1} = u_k + (GᵀQG + R)⁻¹GᵀQ e_k, the minimiser of
    (1.14) with the model e_{k+1} = e_k − G Δu.

    Args:
        G: (N n_y, N n_u) lifted model; Q, R: lifted weights with GᵀQG + R ≻ 0.
    """
    G = _f64(G)
    Qm = _lifted_weight1(Q, G.shape[0], "Q")
    Rm = _lifted_weight1(R, G.shape[1], "R")
    H = G.T @ Qm @ G + Rm
    if _is_concrete(H) and _np1.linalg.eigvalsh(_np1.asarray(0.5 * (H + H.T))).min() <= 1e-12 * max(1.0, float(_jnp1.abs(H).max())):
        raise ValueError("GᵀQG + R must be positive definite: give R > 0 or a G of full column rank")
    return general_law(_jnp1.eye(G.shape[1]), _jnp1.linalg.solve(H, G.T @ Qm))


def higher_order_law(Lambdas, Gammas) -> ILCLaw:
    """Higher-order ILC (1.18): u_{k+1} = Σ_{j=0}^{n} Λ_{k−j} u_{k−j} + Σ_{j=0}^{n} Γ_{k−j} e_{k−j}.

    Args:
        Lambdas: (n+1, N n_u, N n_u), Lambdas[j] multiplies u_{k−j}.
        Gammas: (n+1, N n_u, N n_y), Gammas[j] multiplies e_{k−j}.

    Before batch 1 the past inputs are taken equal to u_1 and the past errors as zero.
    With n = 0 this is :func:`general_law` (T_u = Λ_0, T_e = Γ_0).
    """
    L, Gm = _f64(Lambdas), _f64(Gammas)
    if L.ndim != 3 or Gm.ndim != 3 or L.shape[0] != Gm.shape[0] or L.shape[1] != Gm.shape[1] \
            or L.shape[1] != L.shape[2]:
        raise ValueError(f"Lambdas must be (n+1, N n_u, N n_u) and Gammas (n+1, N n_u, N n_y); "
                         f"got {L.shape} and {Gm.shape}")
    depth, m = L.shape[0], Gm.shape[2]

    def init(u1):
        s = _plain_init(u1)
        return ILCState(u=s.u, memory=(_jnp1.tile(s.u, (depth, 1)), _jnp1.zeros((depth, m))), k=s.k)

    def update(e, state):
        hu, he = state.memory
        he = _jnp1.concatenate([_f64(e)[None], he[:-1]], axis=0)
        u = _jnp1.einsum("jab,jb->a", L, hu) + _jnp1.einsum("jab,jb->a", Gm, he)
        hu = _jnp1.concatenate([u[None], hu[:-1]], axis=0)
        return u, ILCState(u=u, memory=(hu, he), k=state.k + 1)

    return ILCLaw(init, update)


def run_lifted(law: ILCLaw, G, r, n_batches: int, *, u1=None, d=None) -> LiftedRecord:
    """Run ``law`` on the lifted plant y_k = G u_k + d for ``n_batches`` batches (``lax.scan``).

    Args:
        law: an :class:`ILCLaw`.
        G: (N n_y, N n_u) lifted plant (1.13) (T_s of (1.16)).
        r: (N n_y,) lifted reference r(1..N).
        n_batches: K (static).
        u1: (N n_u,) input of batch 1 (default 0).
        d: (N n_y,) free response F x(0) plus any repetitive disturbance (default 0).

    Returns:
        :class:`LiftedRecord` with u_k, y_k, e_k = r − y_k and ‖e_k‖₂ for k = 1..K.
        Pure: ``jax.vmap`` over r, d, u1 or gains (built inside the mapped function).
    """
    G, r = _f64(G), _f64(r)
    if G.ndim != 2 or r.shape != (G.shape[0],):
        raise ValueError(f"G must be (N n_y, N n_u) and r (N n_y,); got {G.shape} and {r.shape}")
    u1 = _jnp1.zeros(G.shape[1]) if u1 is None else _f64(u1)
    d = _jnp1.zeros(G.shape[0]) if d is None else _f64(d)
    if u1.shape != (G.shape[1],) or d.shape != (G.shape[0],):
        raise ValueError(f"u1 must be ({G.shape[1]},) and d ({G.shape[0]},); got {u1.shape} and {d.shape}")

    def batch(state, _):
        y = G @ state.u + d
        e = r - y
        _, new = law.update(e, state)
        return new, (state.u, y, e)

    _, (U, Y, E) = _jax1.lax.scan(batch, law.init(u1), None, length=int(n_batches))
    return LiftedRecord(u=U, y=Y, e=E, error_norm=_jnp1.linalg.norm(E, axis=1))


# --- Chapter 4: open-loop point-to-point ILC (thesis reference [16]) -----------

# isort: split
import equinox as _eqx  # noqa: E402
import jax as _jax  # noqa: E402
import jax.numpy as _jnp  # noqa: E402
import numpy as _np  # noqa: E402


class PTPILCState(_eqx.Module):
    """Batch-to-batch state of :class:`PTPILC`.

    u: (N, n_u) input trajectory to apply in the next batch; k: int32 number of
    updates so far; status: int32 QP status of the last update (0 = solved; always 0
    for the unconstrained law).
    """

    u: _jax.Array
    k: _jax.Array
    status: _jax.Array


class PTPILC(_eqx.Module):
    """Open-loop point-to-point norm-optimal ILC (direct tracking, thesis ref. [16]).

    No reference trajectory: the error is taken only at the reference points,
    ẽ_k = r̃ − Z y_k, and the next input u_{k+1} = u_k + Δu minimises

        ½‖ẽ_k − G̃ Δu‖²_Q̃ + ½‖u_k + Δu‖²_S + ½‖Δu‖²_P     (G̃ = Z G, model G: u → y),

    i.e. the PTP ILMPC cost (4.20) at t = 0 with p = m = N, R = 0 (this law cannot
    weight δu) and no feedback within the batch. Unconstrained it is the lifted law
    u_{k+1} = u_k + (G̃ᵀQ̃G̃ + S + P)⁻¹(G̃ᵀQ̃ẽ_k − S u_k). With bounds, as in Example 3,
    the same QP is solved once per batch with hard input (and δu) bounds and the
    thesis's soft output bounds y_lo − ε ≤ y_k + G Δu ≤ y_hi + ε, ½‖ε‖²_E, on the
    whole predicted output trajectory (via :func:`jilmpc.qp.solve`, ½E·dist²).

    Build with :func:`ptp_ilc`. Methods form an (init, update) pair:
    ``state = ilc.init(u0)``, run a batch with ``state.u``, ``state = ilc.update(state, y)``.
    """

    G: _jax.Array          # (N n_y, N n_u) model, u → y
    rows: tuple = _eqx.field(static=True)   # lifted point rows (0-based)
    r_tilde: _jax.Array    # (n_pts,)
    Q: _jax.Array          # (n_pts, n_pts)
    S: _jax.Array          # (N n_u, N n_u)
    H: _jax.Array          # (N n_u, N n_u)
    K_e: _jax.Array        # H⁻¹ G̃ᵀ Q̃
    K_u: _jax.Array        # H⁻¹ S
    A: _jax.Array          # (n_c, N n_u) constraint rows (finite bounds only)
    lo: _jax.Array         # (n_c,) constant parts of the bounds
    hi: _jax.Array
    soft: _jax.Array       # (n_c,) inf = hard, E = soft output row
    kind: _jax.Array       # (n_c,) 0 = u row, 1 = δu row, 2 = y row
    idx: _jax.Array        # (n_c,) index into u, δu or y for the shift by u_k / y_k
    u_prev: _jax.Array     # (n_u,) u(−1) for δu(0)
    prep: object           # jilmpc.qp.Prepared of (H, A, soft), or None (unconstrained)
    N: int = _eqx.field(static=True)
    n_u: int = _eqx.field(static=True)
    n_y: int = _eqx.field(static=True)
    constrained: bool = _eqx.field(static=True)

    def init(self, u0=None) -> PTPILCState:
        """State before batch 1: u_1 = u0 ((N, n_u), (n_u,) or scalar; default 0)."""
        u = _jnp.zeros((self.N, self.n_u)) if u0 is None else _jnp.broadcast_to(
            _jnp.asarray(u0, dtype=self.G.dtype), (self.N, self.n_u))
        return PTPILCState(u=u, k=_jnp.int32(0), status=_jnp.int32(0))

    def point_error(self, y) -> _jax.Array:
        """ẽ = r̃ − Z y for y (N, n_y) (t = 1..N) or (N+1, n_y) (t = 0..N)."""
        y = self._lift_y(y)
        return self.r_tilde - y[_np.asarray(self.rows)]

    def _lift_y(self, y):
        y = _jnp.asarray(y)
        if y.shape == (self.N + 1, self.n_y):
            y = y[1:]
        if y.shape != (self.N, self.n_y):
            raise ValueError(f"y must be (N, n_y) = ({self.N}, {self.n_y}) for t = 1..N or "
                             f"(N+1, n_y), got {y.shape}")
        return y.reshape(-1)

    def update(self, state: PTPILCState, y) -> PTPILCState:
        """Learn from batch k's measured outputs y ((N, n_y), t = 1..N, or (N+1, n_y)).

        Returns the state holding u_{k+1}.
        """
        ylift = self._lift_y(y)
        u = state.u.reshape(-1)
        e = self.r_tilde - ylift[_np.asarray(self.rows)]
        if not self.constrained:
            du = self.K_e @ e - self.K_u @ u
            status = _jnp.int32(0)
        else:
            from .. import qp as _qp

            f = -(self.G[_np.asarray(self.rows)].T @ (self.Q @ e)) + self.S @ u
            IL = _jnp.kron(_jnp.eye(self.N) - _jnp.eye(self.N, k=-1), _jnp.eye(self.n_u))
            d = IL @ u - _jnp.zeros_like(u).at[: self.n_u].set(self.u_prev)
            cur = _jnp.where(self.kind == 0, u[self.idx],
                             _jnp.where(self.kind == 1, d[self.idx], ylift[self.idx]))
            sol = _qp.solve_prepared(self.prep, f, self.lo - cur, self.hi - cur)
            du, status = sol.x, _jnp.asarray(sol.status, dtype=_jnp.int32)
        u_next = (u + du).reshape(self.N, self.n_u)
        return PTPILCState(u=u_next, k=state.k + 1, status=status)


def ptp_ilc(model, points, *, N: int, Q=1.0, S=0.0, P=0.0, u_bounds=None, du_bounds=None,
            y_bounds=None, E=1e4, u_prev=None) -> PTPILC:
    """Design the open-loop PTP ILC of ref. [16] (see :class:`PTPILC`) for ``model``.

    Args:
        model: discrete :class:`jilmpc.StateSpace` (2.1) with inputs u (not incremental).
        points: ``[[(t, value), …] per output]``, 1 ≤ t ≤ N.
        N: batch length.
        Q: Q̃ on the point errors (scalar, (n_pts,) or (n_pts, n_pts), lifted order).
        S: weight on u per step (scalar, (n_u,), (n_u, n_u)) or (N n_u)² lifted.
        P: weight on the batch change Δu per step, or lifted; H = G̃ᵀQ̃G̃ + S + P must be
            positive definite (give P > 0 unless the points fix every input).
        u_bounds, du_bounds: hard (lo, hi) per input on u(t) and δu(t) = u(t) − u(t−1).
        y_bounds: soft (lo, hi) per output on y(t), t = 1..N, with weight E (Example 3).
        E: soft-bound weight (> 0).
        u_prev: u(−1) for δu(0) (default zero).

    Returns:
        A :class:`PTPILC` (an eqx.Module: jit/vmap over its arrays).

    Example:
        >>> sys = jl.StateSpace([[0.9]], [[1.0]], [[1.0]])
        >>> ilc = ptp_ilc(sys, [[(5, 1.0), (10, 0.0)]], N=10, P=1e-4)
        >>> s = ilc.init(); s = ilc.update(s, jnp.zeros((10, 1)))
    """
    from .._misc import as_bounds, as_matrix, as_weight
    from ..analysis import _lifted_weight, ptp_points
    from ..lifted import lifted

    n_u, n_y = model.n_u, model.n_y
    _, rows, r_tilde = ptp_points(points, n_y, N)
    G = _np.asarray(lifted(model, N)[0])
    Qm = as_weight(Q, rows.shape[0], "Q")
    Sm = _lifted_weight(S, n_u, N, "S")
    Pm = _lifted_weight(P, n_u, N, "P")
    Gt = G[rows]
    H = Gt.T @ Qm @ Gt + Sm + Pm
    H = 0.5 * (H + H.T)
    if _np.min(_np.linalg.eigvalsh(H)) <= 1e-12 * max(1.0, _np.abs(H).max()):
        raise ValueError("G̃ᵀQ̃G̃ + S + P is singular: give P > 0 (or S > 0) so every input is "
                         "weighted")
    Hinv = _np.linalg.inv(H)
    up = _np.zeros(n_u) if u_prev is None else as_matrix(u_prev, "u_prev", shape=(n_u,), ndim=1)
    A_rows, lo, hi, soft, kind, idx = [], [], [], [], [], []
    IL = _np.kron(_np.eye(N) - _np.eye(N, k=-1), _np.eye(n_u))
    for code, bounds, name, n, mat in ((0, u_bounds, "u_bounds", n_u, _np.eye(N * n_u)),
                                       (1, du_bounds, "du_bounds", n_u, IL),
                                       (2, y_bounds, "y_bounds", n_y, G)):
        if bounds is None:
            continue
        b_lo, b_hi = as_bounds(bounds, n, name)
        b_lo, b_hi = _np.tile(b_lo, N), _np.tile(b_hi, N)
        keep = _np.flatnonzero(_np.isfinite(b_lo) | _np.isfinite(b_hi))
        A_rows.append(mat[keep])
        lo.append(b_lo[keep])
        hi.append(b_hi[keep])
        soft.append(_np.full(keep.shape[0], float(E) if code == 2 else _np.inf))
        kind.append(_np.full(keep.shape[0], code))
        idx.append(keep)
    if not (_np.isfinite(E) and E > 0):
        raise ValueError(f"E must be a positive soft-bound weight, got {E}")
    constrained = bool(A_rows) and sum(a.shape[0] for a in A_rows) > 0
    cat = (lambda xs, shape: _np.concatenate(xs) if xs else _np.zeros(shape))
    prep = None
    if constrained:  # H, A and the soft weights never change: scale and factorise once
        from .. import qp as _qp

        Acat = _np.concatenate(A_rows)
        box = Acat.shape == (N * n_u, N * n_u) and _np.array_equal(Acat, _np.eye(N * n_u))
        prep = _qp.prepare(_jnp.asarray(H), None if box else _jnp.asarray(Acat),
                           soft=_jnp.asarray(cat(soft, (0,))))
    return PTPILC(
        G=_jnp.asarray(G), rows=tuple(int(r) for r in rows), r_tilde=_jnp.asarray(r_tilde),
        Q=_jnp.asarray(Qm), S=_jnp.asarray(Sm), H=_jnp.asarray(H),
        K_e=_jnp.asarray(Hinv @ Gt.T @ Qm), K_u=_jnp.asarray(Hinv @ Sm),
        A=_jnp.asarray(_np.concatenate(A_rows) if A_rows else _np.zeros((0, N * n_u))),
        lo=_jnp.asarray(cat(lo, (0,))), hi=_jnp.asarray(cat(hi, (0,))),
        soft=_jnp.asarray(cat(soft, (0,))), kind=_jnp.asarray(cat(kind, (0,)).astype(_np.int32)),
        idx=_jnp.asarray(cat(idx, (0,)).astype(_np.int32)), u_prev=_jnp.asarray(up), prep=prep,
        N=int(N), n_u=n_u, n_y=n_y, constrained=constrained,
    )


class ILCRecord(_eqx.Module):
    """Batch-wise record of an open-loop ILC run (:func:`simulate_ilc`).

    y, y_meas: (K, N+1, n_y); u: (K, N, n_u); e_points: (K, n_pts) point errors
    r̃ − Z y_k (true outputs); error_norm, error_max: (K,) ‖ẽ_k‖₂ and max|ẽ_k|;
    status: (K,) QP status of the update after each batch.
    """

    y: _jax.Array
    y_meas: _jax.Array
    u: _jax.Array
    e_points: _jax.Array
    error_norm: _jax.Array
    error_max: _jax.Array
    status: _jax.Array


def run_open_loop(plant, u, key, k):
    """One batch of ``plant`` (plant protocol) under the fixed input u (N, n_u).

    Returns (y_meas, y_true), each (N+1, n_y), t = 0..N.
    """
    state = plant.reset(key, k)
    y0m, y0 = plant.output(state, 0)

    def body(s, tu):
        t, ut = tu
        s = plant.step(s, ut, t)
        return s, plant.output(s, t + 1)

    _, (ym, yt) = _jax.lax.scan(body, state, (_jnp.arange(plant.N, dtype=_jnp.int32), u))
    return _jnp.concatenate([y0m[None], ym]), _jnp.concatenate([y0[None], yt])


def simulate_ilc(plant, ilc: PTPILC, n_batches: int, key, *, u0=None,
                 first_batch: int = 1) -> ILCRecord:
    """Run the open-loop PTP ILC on ``plant`` for ``n_batches`` batches (lax.scan, jit).

    Each batch k applies u_k open loop, measures y_k (with the plant's noise) and
    updates u_{k+1} = ilc.update(state, y_k). Batches are numbered ``first_batch``,
    ``first_batch + 1``, … (the plant's ``reset(key, k)`` sees k); ``first_batch=0``
    makes the first one the zero-input batch 0 of :func:`jilmpc.simulate` when u0 = 0.
    Batch keys: ``jax.random.split(key, n_batches)``.
    """
    if plant.N != ilc.N:
        raise ValueError(f"plant.N = {plant.N} differs from the ILC's N = {ilc.N}")
    if isinstance(n_batches, bool) or not isinstance(n_batches, int) or n_batches < 1:
        raise ValueError(f"n_batches must be a positive int, got {n_batches!r}")
    return _simulate_ilc(plant, ilc, n_batches, key, u0, int(first_batch))


@_eqx.filter_jit
def _simulate_ilc(plant, ilc, n_batches, key, u0, first_batch):
    keys = _jax.random.split(key, n_batches)
    rows = _np.asarray(ilc.rows)

    def batch(state, kk):
        k, bkey = kk
        ym, yt = run_open_loop(plant, state.u, bkey, k)
        new = ilc.update(state, ym)
        e = ilc.r_tilde - yt[1:].reshape(-1)[rows]
        return new, (yt, ym, state.u, e, new.status)

    ks = _jnp.arange(first_batch, first_batch + n_batches, dtype=_jnp.int32)
    _, (y, ym, u, e, status) = _jax.lax.scan(batch, ilc.init(u0), (ks, keys))
    return ILCRecord(y=y, y_meas=ym, u=u, e_points=e, error_norm=_jnp.linalg.norm(e, axis=1),
                     error_max=_jnp.max(_jnp.abs(e), axis=1), status=status)
