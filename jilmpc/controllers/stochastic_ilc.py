"""Chapter 5: stochastic ILC for batch-varying reference trajectories (BVRT).

The learning laws (5.26)/(5.28), the time-domain filtered output (5.53)-(5.57), the
random references (5.59), and the three approaches as one open-loop batch-to-batch
controller, :class:`StochasticILC` (its ``step`` replays the stored input u_k, its ``end``
identifies and computes u_{k+1}), run by :func:`jilmpc.simulate`:

* "deterministic": identification (5.21) + the law (5.26);
* "batch" (approach 1): (5.21) + the batch-domain Kalman filter (5.40)-(5.42);
* "time" (approach 2): iterative OKID (5.48) + (5.51) + ERA + the OKID Kalman gain +
  the filtered-output law (5.53)-(5.57).

Shapes: q = n_y outputs, m = n_u inputs, N samples per batch; lifted vectors are the
``ravel()`` of time-major (N, ·) signals, u_k(0..N-1) and y_k(1..N).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jax import lax

from .._misc import after, as_positive_int, concrete
from ..estimation.batch_kalman import BatchKFState, bkf_correct, bkf_init, bkf_predict
from ..identification.ili import ILIState, ili_init, ili_markov, ili_update, rls_init, rls_update
from ..identification.okid import era, observer_to_system, okid_init, okid_kalman_gain, okid_update
from ..lifted import block_toeplitz, input_toeplitz
from ..systems import markov
from .base import AbstractController, AbstractRunner, no_info

__all__ = [
    "learning_gain", "ilc_update", "convergence_residual", "filtered_output", "filter_matrices",
    "RLS", "ILI", "OKID", "BatchKalman", "StochasticILC", "StochasticILCMemory",
    "StochasticILCRunner",
]


# --------------------------------------------------------------------------- ILC laws


def learning_gain(G, Q=None, R=None) -> jax.Array:
    """Learning gain H of (5.26) (``Q = R = None``) or of Q-ILC (5.28).

    (5.26): H = (GᵀG)⁻¹Gᵀ (computed as the least-squares pseudo-inverse);
    (5.28): H = (GᵀQG + R)⁻¹GᵀQ, Q (Nq, Nq), R (Nm, Nm) as arrays.
    O(N³): for the online law use :func:`ilc_update`.

    >>> learning_gain(jnp.eye(2) * 2.0)
    Array([[0.5, 0. ],
           [0. , 0.5]], dtype=float64)
    """
    G = jnp.asarray(G)
    if R is None:
        return jnp.linalg.pinv(G) if Q is None else jnp.linalg.solve(G.T @ Q @ G, G.T @ Q)
    Qm = jnp.eye(G.shape[0]) if Q is None else Q
    return jnp.linalg.solve(G.T @ Qm @ G + R, G.T @ Qm)


def ilc_update(u: jax.Array, G: jax.Array, E: jax.Array, *, R=None) -> jax.Array:
    """ILC for BVRT: u_{k+1} = u_k + H_k E_k, E_k = r_{k+1} − y_k (5.8, 5.26, 5.28).

    u: (N m,) lifted input; G: (N q, N m) model G_k; E: (N q,). ``R`` None gives
    (5.26): for a square G (m = q) this is the triangular solve G_k⁻¹E_k (equal
    to (GᵀG)⁻¹GᵀE, O(N²)); otherwise least squares. With ``R`` (scalar or
    (N m, N m)) it is the Q-ILC law (5.28) with Q = I (O(N³)).

    Example:
        >>> G = jnp.array([[1.0, 0.0], [0.5, 1.0]])
        >>> u = ilc_update(jnp.zeros(2), G, jnp.array([1.0, 1.5]))       # (5.26): G⁻¹ E
        >>> u, np.round(G @ u, 6)
        (Array([1., 1.], dtype=float64), Array([1. , 1.5], dtype=float64))
    """
    if R is None:
        if G.shape[0] == G.shape[1]:
            return u + jsl.solve_triangular(G, E, lower=True)
        return u + jnp.linalg.lstsq(G, E)[0]
    Rm = R * jnp.eye(G.shape[1]) if jnp.ndim(R) == 0 else R
    # the LU of GᵀG + R after whatever produced E (LAPACK calls in sequence, see jl.after)
    return u + jnp.linalg.solve(after(G.T @ G + Rm, E), G.T @ E)


def convergence_residual(Gp, H) -> jax.Array:
    """‖I − G_p H_k‖₂ (Theorem 5.1: BVRT tracking converges for every Δr only if 0).

    Example:
        >>> G = jnp.array([[1.0, 0.0], [0.5, 1.0]])
        >>> round(float(convergence_residual(G, learning_gain(G))), 6)  # exact model: 0
        0.0
    """
    Gp = jnp.asarray(Gp)
    return jnp.linalg.norm(jnp.eye(Gp.shape[0]) - Gp @ jnp.asarray(H), 2)


# --------------------------------------------------------------------------- approach 2's filter


def filtered_output(A, B, C, K, u: jax.Array, y: jax.Array) -> jax.Array:
    """Filtered output ŷ_k(1..N) of (5.53)-(5.54), x̂(0) = 0 as in (5.55).

    x̂(t) = A_K x̂(t-1) + B_K u(t-1) + K y(t), A_K = A − KCA, B_K = B − KCB;
    u: (N, m); y: (N+1, q) or (N, q) holding y(1..N). Returns (N, q). O(N n²).

    Example:
        >>> A, B, C = jnp.array([[0.5]]), jnp.array([[1.0]]), jnp.array([[1.0]])
        >>> y = jnp.array([[0.0], [1.0], [1.5]])                          # y(0..2) of u = 1
        >>> filtered_output(A, B, C, jnp.array([[1.0]]), jnp.ones((2, 1)), y)  # K C = I: ŷ = y
        Array([[1. ],
               [1.5]], dtype=float64)
    """
    yy = y[1:] if y.shape[0] == u.shape[0] + 1 else y
    AK = A - K @ C @ A
    BK = B - K @ C @ B

    def step(x, uy):
        ut, yt = uy
        x = AK @ x + BK @ ut + K @ yt
        return x, C @ x

    _, yh = lax.scan(step, jnp.zeros(A.shape[0]), (u, yy))
    return yh


def filter_matrices(A, B, C, K, N: int):
    """Lifted filter (5.55)-(5.56): ŷ = Ḡ u + K̄ y with Ḡ from C A_K^i B_K, K̄ from C A_K^i K.

    Example:
        >>> A, B, C = jnp.array([[0.5]]), jnp.array([[1.0]]), jnp.array([[1.0]])
        >>> Gbar, Kbar = filter_matrices(A, B, C, jnp.array([[1.0]]), 3)  # K C = I: A_K = B_K = 0
        >>> np.round(Gbar, 6).sum(), np.round(Kbar, 6)
        (Array(0., dtype=float64), Array([[1., 0., 0.],
               [0., 1., 0.],
               [0., 0., 1.]], dtype=float64))
    """
    AK = A - K @ C @ A
    BK = B - K @ C @ B
    return block_toeplitz(markov(AK, BK, C, N), N), block_toeplitz(markov(AK, K, C, N), N)


# --------------------------------------------------------------------------- options


class RLS(eqx.Module):
    """Identification accumulated over batches (:func:`jilmpc.identification.ili.rls_update`):
    (5.15) with H_k^M = U_kᵀS_k^†, S_0 = ``prior``·I, forgetting ``forget`` ∈ (0, 1].
    The string "pinv" instead is U_k^† as printed ((5.21)/(5.48): each batch alone).

    Example:
        >>> RLS(prior=10.0, forget=0.95)
        RLS(prior=10.0, forget=0.95)
        >>> ILI(50, gain=RLS()).rls                 # ILI and OKID take it as their gain
        RLS()
    """

    prior: float = eqx.field(static=True, default=0.0)
    forget: float = eqx.field(static=True, default=1.0)

    def __check_init__(self):
        if not (np.isfinite(self.prior) and self.prior >= 0):
            raise ValueError(f"RLS prior must be finite and >= 0, got {self.prior}")
        if not (0 < self.forget <= 1):
            raise ValueError(f"RLS forget must be in (0, 1], got {self.forget}")


def _gain(gain):
    if gain == "pinv" or gain is None:
        return None
    if gain == "rls":
        return RLS()
    if isinstance(gain, RLS):
        return gain
    raise ValueError(f"gain (ident_gain) must be 'pinv', 'rls' or a jl.RLS(prior, forget), got {gain!r}")


class ILI(eqx.Module):
    """Iterative learning identification (5.21) of approaches "deterministic" and "batch".

    p Markov parameters; ``method`` for U_k^†: "pinv"/"svd" (SVD), "chol", "gram" or
    "solve" (see :func:`jilmpc.identification.ili.ili_update`); ``rtol`` its truncation;
    ``g0`` (p, q, m) Markov parameters known before batch 1 (kept for the first update;
    the prior mean with RLS); ``gain``: "pinv" (U_k^†) or :class:`RLS` ("rls" = ``RLS()``).

    Example:
        >>> ILI(100, method="chol")
        ILI(p=100, method='chol', rtol=None, g0=None, rls=None)
    """

    p: int = eqx.field(static=True)
    method: str = eqx.field(static=True)
    rtol: float | None = eqx.field(static=True)
    g0: jax.Array | None
    rls: RLS | None

    def __init__(self, p: int, *, method: str = "pinv", rtol=None, g0=None, gain="pinv"):
        self.p = as_positive_int(p, "p")
        if method not in ("pinv", "svd", "chol", "gram", "solve"):
            raise ValueError(f"method (ili_method) must be 'pinv', 'gram', 'chol' or 'solve', got {method!r}")
        self.method = "svd" if method == "pinv" else method
        self.rtol = None if rtol is None else float(rtol)
        self.g0 = None if g0 is None else jnp.asarray(g0, dtype=jnp.float64)
        self.rls = _gain(gain)
        if self.rls is not None and self.method == "solve":
            raise ValueError("gain='rls' (ident_gain) needs method 'pinv', 'gram' or 'chol' (not 'solve')")


class OKID(eqx.Module):
    """Iterative OKID (5.48) + (5.51) + ERA + OKID Kalman gain of approach 2.

    ``p`` observer Markov parameters, ERA of ``order`` from ``L`` recovered Markov
    parameters; ``method`` "svd" (both OKIDs by SVD) or "chol" (the measured-data OKID by
    Cholesky of the Gram matrix, the identification OKID by its eigendecomposition);
    ``gain`` "pinv" or :class:`RLS` as for :class:`ILI`.

    Example:
        >>> OKID(p=20, order=2, L=20, method="chol")
        OKID(p=20, order=2, L=20, method='chol', rls=None)
    """

    p: int = eqx.field(static=True)
    order: int = eqx.field(static=True)
    L: int = eqx.field(static=True)
    method: str = eqx.field(static=True)
    rls: RLS | None

    def __init__(self, p: int = 20, *, order: int = 2, L: int = 20, method: str = "svd", gain="pinv"):
        self.p = as_positive_int(p, "p")
        self.order = as_positive_int(order, "order")
        self.L = as_positive_int(L, "L")
        if 2 * (self.L // 2) < self.order:
            raise ValueError(f"ERA of order {order} needs L ≥ 2·order Markov parameters, got L = {L}")
        if method not in ("svd", "chol"):
            raise ValueError(f"method (okid_method) must be 'svd' or 'chol', got {method!r}")
        self.method = method
        self.rls = _gain(gain)


class BatchKalman(eqx.Module):
    """Batch-domain Kalman filter of approach 1 (5.40)-(5.41): process covariance ``Q``
    (scalar or (N m, N m)), measurement covariance ``R`` (scalar or (N q, N q)); ``gains``:
    optional (K, N q, N q) from :func:`jilmpc.estimation.batch_kalman.bkf_gains`, a
    covariance recursion shared by all realisations (O(N²) per batch); None runs the full
    filter with each batch's G_k (O(N³) per batch).

    Example:
        >>> BatchKalman(0.01, 1.5)
        BatchKalman(Q=f64[], R=f64[], gains=None)
    """

    Q: jax.Array
    R: jax.Array
    gains: jax.Array | None

    def __init__(self, Q=0.01, R=1.5, *, gains=None):
        self.Q = jnp.asarray(Q, dtype=jnp.float64)
        self.R = jnp.asarray(R, dtype=jnp.float64)
        self.gains = None if gains is None else jnp.asarray(gains, dtype=jnp.float64)


# --------------------------------------------------------------------------- the controller


APPROACHES = ("deterministic", "batch", "time")
SOURCES = ("deterministic", "true", "measured")


class StochasticILC(AbstractController):
    """The three Chapter 5 approaches as an open-loop batch-to-batch controller.

    Batch k (1-based) replays the stored input u_k (u_1 = ``u1``); after it, ``end``
    identifies from the batch's data and applies the law for r_{k+1}. ``refs`` (K+1, N q)
    holds r_1..r_{K+1} (``target`` gives batch k's r_k, recorded in ``Record.reference``).
    ``source``: the output fed to the identification: "deterministic" (G_p u_k, the
    noise-free response), "true" (with state noise) or "measured"; the first two read the
    plant's measured disturbances d = [noise-free y, true y] (:class:`jilmpc.StochasticPlant`),
    so the controller's n_d is 2 n_y then, 0 for "measured". Approach 2 also runs OKID on
    the measured outputs for its Kalman gain (the noise statistics live only there). ``R``:
    None for the law (5.26), or the Q-ILC input weight of (5.28) with Q = I (may be traced).

    Args:
        approach: "deterministic" ((5.21) + (5.26)), "batch" (approach 1: (5.21) +
            (5.40)-(5.42)) or "time" (approach 2: OKID (5.48) + ERA + OKID Kalman gain +
            (5.53)-(5.57)).
        refs: (K+1, N q) or (K+1, N, q) references r_1..r_{K+1}, t = 1..N.
        u1: (N,) or (N, m) first-batch input (the thesis: a unit step).
        ident: :class:`ILI` (deterministic, batch; default ``ILI(N)``) or :class:`OKID`
            (time; default ``OKID()``).
        kalman: :class:`BatchKalman` for approach "batch" (default ``BatchKalman()``).
        source: "deterministic", "true" or "measured" identification data.
        R: None or the Q-ILC weight (5.28) (scalar or (N m, N m)).

    Example:
        >>> plant = jl.stochastic_plant([[0.9]], [[1.0]], [[1.0]], [[1.0]], 0.01, 1.5, N=40)
        >>> refs = jax.random.normal(jax.random.key(1), (6, 40))           # r_1..r_6 (K + 1, N q)
        >>> ctrl = jl.StochasticILC("batch", refs, jnp.ones(40))
        >>> rec = jl.simulate(plant, ctrl, 5, jax.random.key(2))
        >>> rec.y.shape, rec.u.shape, rec.error_norm.shape
        ((5, 41, 1), (5, 40, 1), (5,))
    """

    refs: jax.Array
    u1: jax.Array
    ident: ILI | OKID
    kalman: BatchKalman | None
    R: jax.Array | None
    approach: str = eqx.field(static=True)
    source: str = eqx.field(static=True)
    N: int = eqx.field(static=True)
    n_u: int = eqx.field(static=True)
    n_y: int = eqx.field(static=True)
    n_d: int = eqx.field(static=True)

    def __init__(self, approach: str, refs, u1, *, ident: ILI | OKID | None = None,
                 kalman: BatchKalman | None = None, source: str = "deterministic", R=None):
        if approach not in APPROACHES:
            raise ValueError(f"approach must be 'deterministic', 'batch' or 'time', got {approach!r}")
        if source not in SOURCES:
            raise ValueError(f"source (ident) must be 'deterministic', 'true' or 'measured', got {source!r}")
        u1 = jnp.asarray(u1, dtype=jnp.float64)
        if u1.ndim == 1:
            u1 = u1[:, None]
        if u1.ndim != 2:
            raise ValueError(f"u1 must be (N,) or (N, m), got shape {u1.shape}")
        N, m = u1.shape
        refs = jnp.asarray(refs, dtype=jnp.float64)
        if refs.ndim == 3:
            refs = refs.reshape(refs.shape[0], -1)
        if refs.ndim != 2 or refs.shape[1] % N or refs.shape[0] < 2:
            raise ValueError(f"refs must be (K+1, N q) with N = {N} (u1's length) and K ≥ 1, got {refs.shape}")
        q = refs.shape[1] // N
        if approach == "time":
            ident = OKID() if ident is None else ident
            if not isinstance(ident, OKID):
                raise TypeError(f"approach 'time' identifies by jl.OKID(...), got {type(ident).__name__}")
        else:
            ident = ILI(N) if ident is None else ident
            if not isinstance(ident, ILI):
                raise TypeError(f"approach {approach!r} identifies by jl.ILI(p, ...), got {type(ident).__name__}")
            if ident.method == "solve" and (m != 1 or ident.p != N):
                raise ValueError("ILI method 'solve' needs n_u = 1 and p = N (square U_k); use 'pinv'")
            if ident.g0 is not None and ident.g0.shape != (ident.p, q, m):
                raise ValueError(f"ILI g0 must have shape {(ident.p, q, m)}, got {ident.g0.shape}")
        if approach == "batch":
            kalman = BatchKalman() if kalman is None else kalman
            if not isinstance(kalman, BatchKalman):
                raise TypeError(f"kalman must be a jl.BatchKalman(Q, R, gains=...), got {type(kalman).__name__}")
            if kalman.gains is not None and (kalman.gains.ndim != 3 or kalman.gains.shape[1:] != (N * q, N * q)):
                raise ValueError(f"BatchKalman gains must be (K, {N * q}, {N * q}), got {kalman.gains.shape}")
        elif kalman is not None:
            raise ValueError(f"kalman applies to approach 'batch' only, not {approach!r}")
        if R is not None:
            R = jnp.asarray(R, dtype=jnp.float64)
            c = concrete(R)
            if R.ndim not in (0, 2) or (R.ndim == 2 and R.shape != (N * m, N * m)):
                raise ValueError(f"R must be a scalar or ({N * m}, {N * m}), got shape {R.shape}")
            if c is not None and not np.all(np.isfinite(c[0])):
                raise ValueError("R contains NaN or inf")
        n_d = 0 if source == "measured" else 2 * q
        self.refs, self.u1, self.ident, self.kalman, self.R = refs, u1.reshape(-1), ident, kalman, R
        self.approach, self.source, self.N, self.n_u, self.n_y, self.n_d = approach, source, N, m, q, n_d

    def prepare(self) -> StochasticILCRunner:
        return StochasticILCRunner(self)


class StochasticILCMemory(eqx.Module):
    """Memory between batches: k (the 1-based batch about to run), its input u_k (N m,),
    the identification state (ILIState / RLSState, or the pair of OKID states: noise-free
    data, measured data) and the batch Kalman filter's (E, P, G_{k-1}, u_{k-1}) (approach 1)."""

    k: jax.Array
    u: jax.Array
    ident: object
    kf: object


class StochasticILCRunner(AbstractRunner):
    """Runner of :class:`StochasticILC`; the in-batch state is the batch's measured
    outputs (N+1, q) and measured disturbances (N+1, n_d), filled as they arrive."""

    ctrl: StochasticILC

    def init(self, y0, d0):
        del y0, d0                                   # batch 0 (u ≡ 0) is not used
        c = self.ctrl
        N, m, q = c.N, c.n_u, c.n_y
        idt = c.ident
        if c.approach == "time":
            r = idt.p * (m + q)
            if idt.rls is not None:
                ident = tuple(rls_init(q, r, prior=idt.rls.prior) for _ in range(2))
            else:
                ident = (okid_init(q, m, idt.p), okid_init(q, m, idt.p))
        else:
            ident = ili_init(q, m, idt.p, idt.g0)
            if idt.rls is not None:
                ident = rls_init(q, m * idt.p, prior=idt.rls.prior, g0=ident.g)
        kf = ()
        if c.approach == "batch":
            shared = c.kalman.gains is not None
            kf = {"E": jnp.zeros(N * q), "P": jnp.zeros((0,) if shared else (N * q, N * q)),
                  "G_prev": jnp.zeros((N * q, N * m)), "u_prev": jnp.zeros(N * m)}
        return StochasticILCMemory(jnp.int32(1), c.u1, ident, kf)

    def begin(self, mem):
        c = self.ctrl
        return (jnp.zeros((c.N + 1, c.n_y)), jnp.zeros((c.N + 1, c.n_d)))

    def step(self, mem, bs, t, y, d):
        c = self.ctrl
        ys, ds = bs
        ys = ys.at[t].set(y)
        if c.n_d:
            ds = ds.at[t].set(d[: c.n_d])
        return (ys, ds), mem.u.reshape(c.N, c.n_u)[t], no_info()

    def target(self, mem):
        c = self.ctrl
        r = c.refs[mem.k - 1].reshape(c.N, c.n_y)
        return r, jnp.ones_like(r)

    def end(self, mem, bs, y, d):
        c = self.ctrl
        N, m, q = c.N, c.n_u, c.n_y
        ys, ds = bs
        y_meas = ys.at[N].set(y)
        if c.n_d:
            ds = ds.at[N].set(d[: c.n_d])
        yid = {"measured": y_meas, "deterministic": ds[:, :q], "true": ds[:, q: 2 * q]}[c.source]
        u = mem.u
        um = u.reshape(N, m)
        r_next = c.refs[mem.k]
        first = mem.k == 1
        idt = c.ident

        def law(G, E):
            return ilc_update(u, G, E, R=c.R)

        def rls_step(st, ubar, yy):                  # ubar (N, ·) regressors, yy (N, q) = y(1..N)
            return rls_update(st, input_toeplitz(ubar, st.g.shape[1] // ubar.shape[1]), yy.T,
                              forget=idt.rls.forget)

        if c.approach == "time":
            # LAPACK calls in sequence (see jl.after): OKID, measured OKID, ERA, Kalman gain, law
            ok, okm = mem.ident
            if idt.rls is not None:
                ok = rls_step(ok, jnp.concatenate([um, yid[:N]], axis=1), yid[1:])
                okm = rls_step(okm, *after((jnp.concatenate([um, y_meas[:N]], axis=1), y_meas[1:]), ok.g))
                gb, gbm = ok.g, okm.g
            else:
                ok = okid_update(ok, um, yid, method="gram" if idt.method != "svd" else "svd")
                okm = okid_update(okm, *after((um, y_meas), ok.gbar), method=idt.method)
                gb, gbm = ok.gbar, okm.gbar
            g, _ = observer_to_system(gb, m, idt.L)
            A, B, C = era(after(g, gbm), idt.order)
            _, hm = observer_to_system(gbm, m, idt.L)
            Kf, _ = okid_kalman_gain(A, C, hm)
            # keep the filter stable: fall back to the model output (K = 0) otherwise
            rho = jnp.max(jnp.abs(jnp.linalg.eigvals(A - Kf @ C @ A)))
            Kf = jnp.where(rho < 1.0, Kf, jnp.zeros_like(Kf))
            G = block_toeplitz(markov(A, B, C, N), N)
            yhat = filtered_output(A, B, C, Kf, um, y_meas).ravel()
            return StochasticILCMemory(mem.k + 1, law(G, r_next - yhat), (ok, okm), mem.kf)

        if idt.rls is not None:
            ili = rls_step(mem.ident, um, yid[1:])
        else:
            ili = ili_update(mem.ident, um, yid[1:], rtol=idt.rtol, method=idt.method)
            if idt.g0 is not None:   # a model known before batch 1: keep it for the first update
                ili = jax.tree.map(lambda a, b: jnp.where(first, b, a), ili, mem.ident)
        G = block_toeplitz(ili_markov(ILIState(ili.g), m), N)
        E_tilde = r_next - y_meas[1:].ravel()
        if c.approach == "deterministic":
            return StochasticILCMemory(mem.k + 1, law(G, E_tilde), ili, mem.kf)
        kf, kal = mem.kf, c.kalman
        # (5.40) from batch k-1's posterior, then (5.41) with this batch's Ẽ_k
        if kal.gains is None:
            prior = BatchKFState(kf["E"], kf["P"])
            pred = bkf_predict(after(prior, ili.g), kf["G_prev"], kf["u_prev"], r_next, kal.Q)
            post = bkf_correct(pred, E_tilde, kal.R)
            post = jax.tree.map(lambda a, b: jnp.where(first, b, a), post, bkf_init(E_tilde, kal.R))
            P = post.P
        else:
            Em = -kf["E"] + r_next - kf["G_prev"] @ kf["u_prev"]
            post = BatchKFState(Em + kal.gains[mem.k - 1] @ (E_tilde - Em), kf["P"])
            P = kf["P"]
        kf = {"E": post.E, "P": P, "G_prev": G, "u_prev": u}
        return StochasticILCMemory(mem.k + 1, law(G, post.E), ili, kf)
