"""ILMPC and point-to-point ILMPC: one QP for Chapters 2, 3 and 4.

The decision variable at time t of batch k is the batch-wise input change over
the control horizon, Δu^m_k(t) = [Δu_k(t); …; Δu_k(t+m−1)], Δu_k(τ) = u_k(τ) − u_{k−1}(τ).
The prediction model (2.28)/(2.60)/(4.17) of the incremental model (2.2) is

    ŷ^p_k(t+1|t) = y^p_{k−1}(t+1) + G Δδu^m + F Δx̂_k(t|t) + G_d Δd^{p_d}_k(t),
    Δδu^m = I_L Δu^m − I_a Δu_k(t−1)                       (3.3), I_L of (3.4)

and the cost carries every weight of the thesis (DESIGN.md):

    J = ½‖r̃ − ŷ‖²_Q̃ + ½‖u^m‖²_S + ½‖δu^m‖²_R + ½‖Δu^m‖²_P + ½‖Δδu^m‖²_W + ½‖ε‖²_E

* Ch. 4 (4.20): Q̃ = Z^p(t+1)(I_p ⊗ Q)Z^p(t+1)ᵀ on the reference points, S, R, P, E.
* Ch. 3 (3.1): all points; its R is R here, its S (on Δu) is P here.
* Ch. 2 (2.31), (2.41): all points; its R (on Δδu) is W here, its S (on the slack) is E.

Constraints (2.43), (3.12), (4.29) are lo ≤ A Δu^m ≤ hi with blocks for u, δu, Δu and
the soft output bounds; the slack ε of (2.41) is eliminated: a soft row with weight E
in :mod:`jilmpc.qp` costs ½E·dist(ŷ, [y_min, y_max])², which is the optimal value of
the explicit slack form. The reported slack is max dist over the horizon.

Offline (``ILMPC.prepare``, pure JAX in the weights): for every t = 0..N−1 the
horizon-clipped matrices of the shrinking horizons (2.25), p_t = min(p0, N−t),
m_t = min(m0, N−t), kept at the fixed sizes p0, m0 by masking (masked variables get
an identity Hessian block and no coupling, masked rows get ±inf bounds and no
weight), the Hessian and the unconstrained gain, stacked along t, and the QP's
factors: for ``qp_method="dual"`` those of :mod:`jilmpc.qp.dual` (H_t⁻¹, L_t⁻¹ and
B_t = A_t L_t⁻ᵀ; under a weight grid's vmap each step forms its own B_t,
:func:`jilmpc.qp.dual.step_factors`), which every realisation shares, for ``"general"``
the preparation ``jax.vmap(qp.prepare)``. Online (``step``): the linear term, the QP
(dual active-set solve warm-started from the shifted previous multipliers, falling back to
``jl.qp.prepare`` + ``jl.qp.solve_prepared`` on the lanes where it is not accepted;
or the precomputed gain when there are no constraints), the
first move (the safe input of :class:`ILMPC` when the QP is not SOLVED), and the
batch-difference filter (2.34) (or the iterative learning observer (4.31)–(4.33)).

Observer (``observer=``): :class:`KalmanObserver` (alias ``"kalman"``) runs
``jl.estimation.KalmanFilter`` (2.34) on batch differences; :class:`LearningObserver`
(alias ``"ilo"``, ILO gain ``L`` in the object) runs ``jl.estimation.ILO``. The runner
holds the estimator object (``ILMPCRunner.estimator``) and calls its ``step``,
``estimate_batch`` and ``learn``.

ILO: the ILO (4.31) estimates the absolute state x̂_k(t|t) of the
incremental model (2.5) along time with the correction −v_k(t−1), and (4.33) learns v
between batches. The prediction (4.17) uses Δx̂_k(t|t) = x̂_k(t|t) − x̂_{k−1}(t|t), both
ILO estimates, x̂_{k−1} as batch k−1 made it (with v_{k−1}; ``ILMPCMemory.xh``). The
difference obeys the batch-difference recursion (2.34) plus L y^e_{k−1}(t) (from
v_k − v_{k−1} = −L y^e_{k−1}), so the loop equals the Kalman loop once y^e → 0
(Theorem 4.1), and it needs the ILO to converge without large transients: y^e_k =
(I − GᵉL) y^e_{k−1} (4.38, no mismatch) is nilpotent for CL = I but can grow by ‖I − GᵉL‖₂ per
batch first (2.6 for Example 1 in jl.tf2ss's scaled realization, where the loop
diverges; 0.013 in the observable canonical form, where it converges as the Kalman
loop). The default L = Cᵀ(CCᵀ)⁻¹ and Qx of ``noise`` are realization-dependent.
The first batch the ILO sees, batch 0, starts from v = 0 (as
``jl.estimation.ILO.init_memory``); batch 1 uses v_1 = −L y^e_0.

Batch 0 convention: batch 1 has no previous batch, so batch 0 is the zero-input batch
of the plant (u_0 ≡ 0); :func:`jilmpc.simulate` runs it and hands its measured
outputs to ``init``. Before t = 0 of every batch u_k(−1) = 0, Δu_k(−1) = 0 and
Δx̂_k(0|−1) = 0 (identical initial conditions).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.ad_checkpoint import checkpoint_name

from .. import qp
from .._misc import after, as_bounds, as_matrix, as_positive_int, positive_vector, weight
from ..estimation import ILO, KalmanFilter, incremental_kalman_gain
from ..lifted import disturbance_matrix, horizon_matrices, parse_points
from ..qp.dual import prepare_dual, solve_dual, step_factors
from ..qp.implicit import implicit_xy
from ..systems import StateSpace, incremental, incremental_observable
from .base import AbstractController, AbstractRunner, StepInfo, no_info

__all__ = ["ILMPC", "ILMPCRunner", "ILMPCMemory", "ILMPCBatch", "KalmanObserver",
           "LearningObserver"]



# --------------------------------------------------------------------------- helpers


def _spectral_radius(M) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(M)))) if M.size else 0.0


def _model_arrays(model):
    """(Ā, B̄, C̄, B̄d, dt) from a StateSpace-like object."""
    for name in ("A", "B", "C"):
        if not hasattr(model, name):
            raise TypeError("model must be a jl.StateSpace (discrete, D = 0) with A, B, C")
    A = as_matrix(model.A, "model.A")
    B = as_matrix(model.B, "model.B")
    C = as_matrix(model.C, "model.C")
    n = A.shape[0]
    if A.shape != (n, n) or B.shape[0] != n or C.shape[1] != n:
        raise ValueError(f"model shapes do not fit: A {A.shape}, B {B.shape}, C {C.shape}")
    Bd = getattr(model, "Bd", None)
    Bd = np.zeros((n, 0)) if Bd is None else np.asarray(Bd, dtype=np.float64).reshape(n, -1)
    return A, B, C, Bd, float(getattr(model, "dt", 1.0))


# --------------------------------------------------------------------------- observers


class KalmanObserver(eqx.Module):
    """``observer=`` of :class:`ILMPC`: the steady-state Kalman filter (2.34) on batch
    differences (Δx̂, Δδu, Δy, Δd) of the incremental model; alias ``"kalman"``.

    Example:
        >>> model = jl.StateSpace(jnp.array([[0.9]]), jnp.array([[0.5]]), jnp.array([[1.0]]))
        >>> noise = jl.Noise(Qx=0.1, Qu=1e-4, Rn=1e-4)
        >>> ctrl = jl.ILMPC(model, reference=jnp.ones((20, 1)), p=5, m=2, W=0.1, noise=noise,
        ...                 observer=jl.KalmanObserver())
        >>> type(ctrl.observer).__name__
        'KalmanObserver'
    """

    def build(self, A, B, C, K, Bd) -> KalmanFilter:
        """The estimator the runner uses: ``jl.estimation.KalmanFilter(A, B, C, K, Bd)``."""
        return KalmanFilter(A, B, C, K, Bd)


class LearningObserver(eqx.Module):
    """``observer=`` of :class:`ILMPC`: the iterative learning observer (4.31)–(4.33) on
    the absolute incremental state, Δx̂_k(t|t) = x̂_k(t|t) − x̂_{k−1}(t|t); alias ``"ilo"``.

    Args:
        L: (n_x + n_u, n_y) iteration-wise gain of (4.33) on the incremental state, with
            ρ(I − C L) < 1 (Theorem 4.1); ``None`` → Cᵀ(CCᵀ)⁻¹ of the incremental model.
            ``ILMPC`` stores the observer with its resolved gain.

    Example:
        >>> model = jl.StateSpace(jnp.array([[0.9]]), jnp.array([[0.5]]), jnp.array([[1.0]]))
        >>> noise = jl.Noise(Qx=0.1, Qu=1e-4, Rn=1e-4)
        >>> ctrl = jl.ILMPC(model, points=[(10, 1.0), (20, 0.5)], N=20, p=5, m=2, W=0.1,
        ...                 noise=noise, observer=jl.LearningObserver())
        >>> ctrl.L.shape                    # the default gain Cᵀ(CCᵀ)⁻¹ of the incremental model
        (2, 1)
    """

    L: jax.Array | None

    def __init__(self, L=None):
        self.L = None if L is None else jnp.asarray(as_matrix(L, "LearningObserver.L"))

    def build(self, A, B, C, K, Bd) -> ILO:
        """The estimator the runner uses: ``jl.estimation.ILO(A, B, C, K, L, Bd)`` (validates
        L by Theorem 4.1 and computes the default when the arguments are concrete)."""
        return ILO(A, B, C, K, self.L, Bd)


_OBSERVER_ALIASES = {"kalman": KalmanObserver, "ilo": LearningObserver}


def _as_observer(observer):
    if isinstance(observer, (KalmanObserver, LearningObserver)):
        return observer
    if isinstance(observer, str) and observer in _OBSERVER_ALIASES:
        return _OBSERVER_ALIASES[observer]()
    raise ValueError(f"observer must be jl.KalmanObserver(), jl.LearningObserver(L=...) or one "
                     f"of the aliases 'kalman', 'ilo'; got {observer!r}")


# --------------------------------------------------------------------------- runtime pytrees


class ILMPCMemory(eqx.Module):
    """What batch k keeps from batch k−1: measured outputs y (N+1, n_y), inputs
    u (N, n_u), measured disturbances d (N+1, n_d), QP solutions qx (N, n_z), the duals
    qy (n_rows,) of its t = 0 QP (the next batch's t = 0 warm start), and for the ILO the
    batch's own estimates xh (N+1, n_x) x̂_{k−1}(t|t) (made with v_{k−1}; y^e = y − C x̂)
    and the learning input v (N, n_x) = v_k of (4.33) for the next batch ((0, n_x) each
    without the ILO)."""

    y: jax.Array
    u: jax.Array
    d: jax.Array
    qx: jax.Array
    qy: jax.Array
    xh: jax.Array
    v: jax.Array


class ILMPCBatch(eqx.Module):
    """In-batch state: this batch's y, u, d so far; Δx̂(t−1|t−1); Δu(t−1), Δu(t−2);
    u(t−1); QP solutions qx (N, n_z); duals qy (2, n_rows): this batch's at t = 0 (for
    the next batch) and the previous step's (the warm start; only these two are kept, not
    an (N, n_rows) history that every batch would fill and carry); absolute estimates xh
    (ILO)."""

    y: jax.Array
    u: jax.Array
    d: jax.Array
    dx: jax.Array
    du1: jax.Array
    du2: jax.Array
    u_last: jax.Array
    qx: jax.Array
    qy: jax.Array
    xh: jax.Array


# --------------------------------------------------------------------------- controller


class ILMPC(AbstractController):
    """ILMPC / PTP ILMPC controller of Chapters 2–4 (one QP, see the module docstring).

    Args:
        model: ``jl.StateSpace`` (discrete, D = 0) of the plant model (2.1); its
            incremental form (2.2) is built here (must be observable, Prop. 2.1).
        reference: (N, n_y) (or (N,) for one output) r(1..N); or
        points: one list per output of (t, value), t in 1..N (4.1), as read by
            ``jl.lifted.parse_points`` (or its ``ReferencePoints``); needs ``N``.
        p, m: initial prediction and control horizons p0, m0 (2.25), 1 ≤ m ≤ p ≤ N.
        Q, S, R, P, W: weights (scalar, vector or matrix; symmetric PSD) on the
            error per output (n_y), on u, δu, Δu and Δδu per input (n_u).
        E: soft output-bound weight per output (scalar or (n_y,), > 0); the slack weight.
        u_bounds, du_bounds, Du_bounds, y_bounds: ``(lo, hi)`` scalars or vectors,
            ±inf allowed; bounds on u, δu (time increment), Δu (batch increment), y (soft).
        noise: ``jl.Noise(Qx, Qu, Rn)`` → steady-state gain (2.63) of the augmented
            model (2.58); or ``K`` (n_x + n_u, n_y) directly.
        observer: :class:`KalmanObserver` (2.34) on batch differences (alias "kalman"), or
            :class:`LearningObserver` (4.31)–(4.33) holding the ILO gain L (alias "ilo":
            default L = Cᵀ(CCᵀ)⁻¹ of the augmented model).
        Bd: (n_x, n_d) measured-disturbance input matrix (default: ``model.Bd``); pd:
            disturbance horizon p_d of (2.61)–(2.62); future disturbances are held at d_k(t).
        qp_settings: ``jl.qp.QPSettings`` for the constrained QP (default
            ``QPSettings(admm_eps=1e-3, polish_after=30, refine_iter=1)`` with output
            rows; ``polish_after=0`` (polish the shifted warm start first) without).
        qp_method: ``"dual"`` (default): each step's QP is solved by the dual active-set
            method of :mod:`jilmpc.qp.dual` over factors of H_t, A_t computed once offline
            and shared by every realisation, warm-started from the shifted previous
            multipliers and accepted only at the polish's tight KKT test; a step where it
            fails for want of capacity (more than n_z active rows, which soft output rows
            allow) is solved again at twice the capacity from its result, and a step still
            unsolved falls back to ``jl.qp.solve_prepared`` (``qp_settings``), as does every
            step under ``qp_settings.unroll``. ``"general"``: always
            ``jl.qp.solve_prepared`` (ADMM or box FISTA + polish).
        Gamma_bar: state-noise input Γ̄ of (2.56) for the gain design (default I).

    Shapes: n_x here is the incremental state size n̄_x + n_u.

    Safe input: when a step's QP is not SOLVED (PRIMAL_INFEASIBLE, MAX_ITER, NON_CONVEX,
    …) the applied input is the QP's best iterate u = u_{k−1}(t) + Δu(t) projected, per
    input, onto the hard bounds in priority order: the interval of the u bounds, narrowed
    to its intersection with the δu interval [u(t−1) + δu_lo, u(t−1) + δu_hi] when they
    intersect, then to the intersection with the Δu interval [u_{k−1}(t) + Δu_lo,
    u_{k−1}(t) + Δu_hi] when that intersects (u bounds win over δu over Δu). The status
    stays in the record (``Record.status``).

    Example:
        >>> model = jl.StateSpace(jnp.array([[0.9]]), jnp.array([[0.5]]), jnp.array([[1.0]]))
        >>> noise = jl.Noise(Qx=0.1, Qu=1e-4, Rn=1e-4)
        >>> ctrl = ILMPC(model, reference=jnp.ones((20, 1)), p=5, m=2, W=0.1, noise=noise)
        >>> rec = jl.simulate(jl.LinearPlant(model, N=20), ctrl, 3, jax.random.key(0))
        >>> rec.error_norm.shape, bool(rec.error_norm[-1] < rec.error_norm[0]), rec.ok
        ((3,), True, True)
    """

    # incremental model (2.2), (2.58) and its horizon matrices (2.29), (2.61)
    A: jax.Array
    B: jax.Array
    C: jax.Array
    Bd: jax.Array
    G0: jax.Array
    F0: jax.Array
    Gd0: jax.Array
    K: jax.Array
    observer: KalmanObserver | LearningObserver
    reference: jax.Array
    mask: jax.Array
    Q: jax.Array
    S: jax.Array
    R: jax.Array
    P: jax.Array
    W: jax.Array
    E: jax.Array
    u_lo: jax.Array
    u_hi: jax.Array
    du_lo: jax.Array
    du_hi: jax.Array
    Du_lo: jax.Array
    Du_hi: jax.Array
    y_lo: jax.Array
    y_hi: jax.Array
    qp_settings: object
    qp_method: str = eqx.field(static=True)
    N: int = eqx.field(static=True)
    p: int = eqx.field(static=True)
    m: int = eqx.field(static=True)
    n_u: int = eqx.field(static=True)
    n_y: int = eqx.field(static=True)
    n_x: int = eqx.field(static=True)
    n_d: int = eqx.field(static=True)
    pd: int = eqx.field(static=True)
    blocks: tuple = eqx.field(static=True)  # which constraint blocks exist: subset of u, du, Du, y
    dt: float = eqx.field(static=True)

    def __init__(self, model, reference=None, *, points=None, N=None, p=None, m=None,
                 Q=1.0, R=0.0, S=0.0, P=0.0, W=0.0, E=100.0, u_bounds=None, du_bounds=None,
                 Du_bounds=None, y_bounds=None, noise=None, K=None, observer="kalman", Bd=None,
                 pd=1, qp_settings=None, qp_method="dual", Gamma_bar=None):
        Ab, Bb, Cb, Bdb, dt = _model_arrays(model)
        nxb, nu, ny = Ab.shape[0], Bb.shape[1], Cb.shape[0]
        if Bd is not None:
            Bdb = as_matrix(Bd, "Bd")
            if Bdb.shape[0] != nxb:
                raise ValueError(f"Bd must have {nxb} rows (the model's states), got {Bdb.shape}")
        nd = Bdb.shape[1]
        # reference / points
        if (reference is None) == (points is None):
            raise ValueError("give exactly one of reference=(N, n_y) array or points=[[(t, v), ...]]")
        if reference is not None:
            r = np.asarray(reference, dtype=np.float64)
            if r.ndim == 1 and ny == 1:
                r = r[:, None]
            if r.ndim != 2 or r.shape[1] != ny:
                raise ValueError(f"reference must have shape (N, n_y={ny}), got {r.shape}")
            if not np.all(np.isfinite(r)):
                raise ValueError("reference contains NaN or inf")
            if N is not None and as_positive_int(N, "N") != r.shape[0]:
                raise ValueError(f"N={N} does not match reference length {r.shape[0]}")
            N = r.shape[0]
            z = np.ones_like(r)
        else:
            if N is None:
                raise ValueError("points= needs N= (the number of samples)")
            N = as_positive_int(N, "N")
            rp = parse_points(points, ny, N)
            r, z = rp.reference, rp.mask
        if p is None:
            raise ValueError("give the prediction horizon p (1 ≤ p ≤ N)")
        p = as_positive_int(p, "p")
        m = as_positive_int(p if m is None else m, "m")
        if p > N:
            raise ValueError(f"p={p} exceeds N={N}; use p ≤ N (horizons shrink near N, (2.25))")
        if m > p:
            raise ValueError(f"m={m} exceeds p={p}; the control horizon must satisfy m ≤ p")
        pd = as_positive_int(pd, "pd")
        if qp_method not in ("dual", "general"):
            raise ValueError(f"qp_method must be 'dual' or 'general', got {qp_method!r}")
        if pd > p:
            raise ValueError(f"pd={pd} exceeds p={p}")
        # incremental model (2.2)
        base = StateSpace(Ab, Bb, Cb, dt=dt, Bd=Bdb if nd else None)
        inc = incremental(base)
        Aa, Ba, Ca, Bda = (np.asarray(M, dtype=np.float64) for M in (inc.A, inc.B, inc.C, inc.Bd))
        nx = inc.n_x
        if not incremental_observable(base):
            raise ValueError(
                "the incremental model (2.2) is not observable (Prop. 2.1): (C̄, Ā) must be "
                "observable and [[Ā−I, B̄], [C̄, 0]] of full column rank (n_u ≤ n_y)")
        G0, F0 = horizon_matrices(inc, p, m)        # (2.29)
        Gd0 = disturbance_matrix(inc, p, pd)         # (2.61)
        # weights
        Qm = weight(Q, ny, "Q")
        Sm, Rm, Pm, Wm = (weight(v, nu, nm) for v, nm in ((S, "S"), (R, "R"), (P, "P"), (W, "W")))
        Ev = positive_vector(E, ny, "E")
        # bounds
        bnds, blocks = {}, []
        for name, b, n in (("u", u_bounds, nu), ("du", du_bounds, nu), ("Du", Du_bounds, nu),
                           ("y", y_bounds, ny)):
            lo, hi = as_bounds(b, n, f"{name}_bounds")
            bnds[name] = (lo, hi)
            if np.any(np.isfinite(lo)) or np.any(np.isfinite(hi)):
                blocks.append(name)
        # observer gain
        observer = _as_observer(observer)
        if (noise is None) == (K is None):
            raise ValueError("give exactly one of noise=jl.Noise(Qx, Qu, Rn) or K=(n_x+n_u, n_y) gain")
        if K is None:
            Km = np.asarray(incremental_kalman_gain(base, noise, Gamma_bar), dtype=np.float64)
        else:
            Km = as_matrix(K, "K")
        if Km.shape != (nx, ny):
            raise ValueError(f"K must have shape ({nx}, {ny}) for the incremental model, got {Km.shape}")
        rho = _spectral_radius(Aa - Km @ Ca @ Aa)
        if rho >= 1.0:
            raise ValueError(f"K does not stabilise the filter: ρ(A − KCA) = {rho:.4g} ≥ 1")
        if isinstance(observer, LearningObserver):  # Theorem 4.1 check and default L by the ILO
            observer = LearningObserver(observer.build(Aa, Ba, Ca, Km, Bda).L)
        if qp_settings is None and blocks:
            # the per-step QPs are warm-started from the shifted previous solution, so the
            # polish comes early (ADMM to 1e-3 or 30 iterations) with 1 refinement step per
            # polish solve (the polish's 1e-12 KKT test still accepts or rejects). With input
            # rows only (u, δu, Δu) the shifted guess's active set is the answer's, so the warm
            # start is polished before any ADMM; with output rows it often is not, and each
            # miss costs a tighter ADMM round, so ADMM goes first.
            qp_settings = qp.QPSettings(admm_eps=1e-3, polish_after=30 if "y" in blocks else 0,
                                        refine_iter=1)
        f = jnp.asarray
        self.A, self.B, self.C, self.Bd = f(Aa), f(Ba), f(Ca), f(Bda)
        self.G0, self.F0, self.Gd0 = f(G0), f(F0), f(Gd0)
        self.K, self.observer = f(Km), observer
        self.reference, self.mask = f(r), f(z)
        self.Q, self.S, self.R, self.P, self.W, self.E = f(Qm), f(Sm), f(Rm), f(Pm), f(Wm), f(Ev)
        self.u_lo, self.u_hi = f(bnds["u"][0]), f(bnds["u"][1])
        self.du_lo, self.du_hi = f(bnds["du"][0]), f(bnds["du"][1])
        self.Du_lo, self.Du_hi = f(bnds["Du"][0]), f(bnds["Du"][1])
        self.y_lo, self.y_hi = f(bnds["y"][0]), f(bnds["y"][1])
        self.qp_settings = qp_settings
        self.qp_method = qp_method
        self.N, self.p, self.m, self.n_u, self.n_y, self.n_x, self.n_d = N, p, m, nu, ny, nx, nd
        self.pd, self.blocks, self.dt = pd, tuple(blocks), dt
        # design-time check: every per-step Hessian positive definite
        H = np.asarray(_hessians(self))
        eig = np.min(np.linalg.eigvalsh(H))
        if not np.isfinite(eig) or eig <= 1e-12 * max(1.0, float(np.max(np.abs(H)))):
            raise ValueError(
                "the QP Hessian is singular at some time step: add weight on the input "
                "(W on Δδu, P on Δu, R on δu or S on u)")

    @property
    def L(self) -> jax.Array:
        """(n_x, n_y) ILO gain of (4.33) (:class:`LearningObserver`); zeros with the Kalman observer."""
        if isinstance(self.observer, LearningObserver):
            return self.observer.L
        return jnp.zeros((self.n_x, self.n_y))

    # -- static sizes
    @property
    def n_z(self) -> int:
        return self.m * self.n_u

    @property
    def box(self) -> bool:
        """Only u and Δu bounds: both act on Δu^m directly, so the QP is box-constrained
        (intersected bounds) and takes jl.qp's box path."""
        return bool(self.blocks) and set(self.blocks) <= {"u", "Du"}

    @property
    def n_rows(self) -> int:
        if self.box:
            return self.m * self.n_u
        sizes = {"u": self.m * self.n_u, "du": self.m * self.n_u, "Du": self.m * self.n_u,
                 "y": self.p * self.n_y}
        return sum(sizes[b] for b in self.blocks)

    @property
    def constrained(self) -> bool:
        return bool(self.blocks)

    def prepare(self) -> ILMPCRunner:
        """Offline design (pure JAX; differentiable in the weights): returns the runner."""
        return _prepare(self)

    def design(self):
        """The stacked per-step design (module docstring), jitted: H (N, n_z, n_z), the
        linear-term maps and unconstrained gains (dicts of (N, ...) arrays), the constraint
        matrices (N, n_rows, n_z) and the soft-row weights (n_rows,) (inf: hard row)."""
        return _design_jit(self)


@eqx.filter_jit
def _prepare(c: ILMPC) -> ILMPCRunner:
    H, mats, gains, Acon, soft = _design(c)
    prep = None
    dual = None
    if c.constrained:
        settings = c.qp_settings
        H = after(H, gains)  # the QP's factorisations wait for the gains' LU (jl.after)
        if c.qp_method == "dual" and not settings.unroll:
            # the general solver's preparation is made only where a lane falls back (_solve)
            dual = jax.vmap(lambda h, a: prepare_dual(h, None if c.box else a,
                                                      None if c.box else soft))(H, Acon)
        elif c.box:
            prep = jax.vmap(lambda h: qp.prepare(h, None, settings=settings))(H)
        else:
            prep = jax.vmap(lambda h, a: qp.prepare(h, a, soft=soft, settings=settings))(H, Acon)
    estimator = c.observer.build(c.A, c.B, c.C, c.K, c.Bd)
    return ILMPCRunner(c, mats, gains, Acon, prep, estimator, dual)


def _masks(N, p0, m0, ny, nu):
    t = np.arange(N)
    pt, mt = np.minimum(p0, N - t), np.minimum(m0, N - t)
    row = np.repeat(np.arange(p0)[None, :] < pt[:, None], ny, axis=1).astype(np.float64)
    col = np.repeat(np.arange(m0)[None, :] < mt[:, None], nu, axis=1).astype(np.float64)
    # window index of y(t+1+j) in the (N, ·) arrays whose row i is time i+1: t + j (pad beyond N)
    win = t[:, None] + np.arange(p0)[None, :]
    return row, col, win


def _design(c: ILMPC):
    """Stacked per-step design: H (N, n_z, n_z), linear-term maps, unconstrained gains,
    constraint matrices (N, n_rows, n_z) and soft weights (n_rows,)."""
    N, p0, m0, nu, ny = c.N, c.p, c.m, c.n_u, c.n_y
    nz = m0 * nu
    row, col, win = _masks(N, p0, m0, ny, nu)
    mpad = jnp.concatenate([c.mask, jnp.zeros((p0, ny))], axis=0)
    zq = mpad[win].reshape(N, p0 * ny) * jnp.asarray(row)
    IL = np.eye(nz) - np.eye(nz, k=-nu)  # (3.4)
    Ia = np.eye(nz, nu)

    def per_t(ry, cu, z):
        Gt = c.G0 * ry[:, None] * cu[None, :]
        Ft = c.F0 * ry[:, None]
        Gdt = c.Gd0 * ry[:, None]
        ILt = IL * cu[:, None] * cu[None, :]
        # Q_t = kron(I_p0, Q) ⊙ z zᵀ is block diagonal: GLᵀ Q_t by its p0 (n_y × n_y) blocks
        # (a dense (p0 n_y)² product per step otherwise, in every sweep's design)
        zb = z.reshape(p0, ny)
        Qb = c.Q[None] * zb[:, :, None] * zb[:, None, :]

        def blk(Wn):
            return jnp.kron(jnp.eye(m0), Wn) * cu[:, None] * cu[None, :]

        S_, R_, P_, W_ = blk(c.S), blk(c.R), blk(c.P), blk(c.W)
        GL = Gt @ ILt
        GQ = jnp.einsum("ipb,pba->ipa", GL.T.reshape(nz, p0, ny), Qb).reshape(nz, p0 * ny)
        H = GQ @ GL + S_ + ILt.T @ R_ @ ILt + P_ + ILt.T @ W_ @ ILt + jnp.diag(1.0 - cu)
        H = 0.5 * (H + H.T)
        mats = dict(
            e=-GQ,                                   # e^p_{k-1}(t+1)      (p0 n_y)
            x=GQ @ Ft,                               # Δx̂_k(t|t)           (n_x)
            du=-GQ @ (Gt @ Ia) - ILt.T @ W_ @ Ia,    # Δu_k(t−1)           (n_u)
            um=S_ + ILt.T @ R_ @ ILt,                # u^m_{k−1}(t)        (m0 n_u)
            ul=-ILt.T @ R_ @ Ia,                     # u_k(t−1)            (n_u)
            d=GQ @ Gdt,                              # Δd^{pd}_k(t)        (pd n_d)
        )
        first = jnp.linalg.solve(H, jnp.asarray(Ia)).T  # (n_u, n_z) first rows of H⁻¹
        gains = {k: -first @ v for k, v in mats.items()}
        rows = []
        for b in c.blocks:
            rows.append({"u": jnp.diag(cu), "du": ILt, "Du": jnp.diag(cu), "y": GL}[b])
        Acon = jnp.concatenate(rows, axis=0) if rows else jnp.zeros((0, nz))
        extra = dict(G=Gt, F=Ft, Gd=Gdt, IL=ILt)
        return H, mats, gains, Acon, extra

    H, mats, gains, Acon, extra = jax.vmap(per_t)(jnp.asarray(row), jnp.asarray(col), zq)
    mats = {**mats, **extra, "row": jnp.asarray(row), "col": jnp.asarray(col)}
    soft = []
    for b in c.blocks:
        soft.append(jnp.full(m0 * nu, jnp.inf) if b != "y" else jnp.tile(c.E, p0))
    soft = jnp.concatenate(soft) if soft else jnp.zeros((0,))
    return H, mats, gains, Acon, soft


@eqx.filter_jit
def _hessians(c):
    return _design(c)[0]


_design_jit = eqx.filter_jit(_design)


def _meas(d, n_d, lead=()):
    """Measured disturbances as (*lead, n_d); a controller without Bd ignores the plant's."""
    if n_d == 0:
        return jnp.zeros((*lead, 0))
    return jnp.asarray(d, float).reshape(*lead, n_d)


def _window(a, t, length):
    """Rows t..t+length−1 of a zero-padded copy of a (T, n) → flat (length n,)."""
    pad = jnp.concatenate([a, jnp.zeros((length, a.shape[1]), a.dtype)], axis=0)
    return lax.dynamic_slice_in_dim(pad, t, length, axis=0).reshape(-1)


class ILMPCRunner(AbstractRunner):
    """Prepared ILMPC (offline design stacked along t) implementing the controller
    protocol of :mod:`jilmpc.simulate`: ``init``, ``begin``, ``step``, ``end``."""

    ctrl: ILMPC
    mats: dict
    gains: dict
    Acon: jax.Array
    prep: object
    estimator: KalmanFilter | ILO
    dual: object = None

    def target(self, mem):
        """The fixed reference r(1..N) and mask (all ones, or the points of (4.6))."""
        del mem
        return self.ctrl.reference, self.ctrl.mask

    # ---- protocol
    def init(self, y0, d0) -> ILMPCMemory:
        """Memory after batch 0 (u ≡ 0): y0 (N+1, n_y) measured, d0 (N+1, n_d)."""
        c = self.ctrl
        u0 = jnp.zeros((c.N, c.n_u))
        v0 = jnp.zeros((c.N, c.n_x))
        y0 = jnp.asarray(y0, float)
        d0 = _meas(d0, c.n_d, (c.N + 1,))
        est = self.estimator
        if isinstance(est, ILO):
            du0 = jnp.diff(jnp.concatenate([jnp.zeros((1, c.n_u)), u0], axis=0), axis=0)  # δu
            xh = est.estimate_batch(y0, du0, v0, d0)
            v = est.learn(v0, y0, xh)   # v_1 = −L y^e_0
        else:
            xh = v = jnp.zeros((0, c.n_x))
        return ILMPCMemory(y=y0, u=u0, d=d0, qx=jnp.zeros((c.N, c.n_z)),
                           qy=jnp.zeros((c.n_rows,)), xh=xh, v=v)

    def begin(self, mem: ILMPCMemory) -> ILMPCBatch:
        c = self.ctrl
        z = jnp.zeros
        return ILMPCBatch(y=z((c.N + 1, c.n_y)), u=z((c.N, c.n_u)), d=z((c.N + 1, c.n_d)),
                          dx=z(c.n_x), du1=z(c.n_u), du2=z(c.n_u), u_last=z(c.n_u),
                          qx=z((c.N, c.n_z)), qy=z((2, c.n_rows)), xh=z(mem.xh.shape))

    def _estimate(self, mem, bs, t, y):
        """(Δx̂_k(t|t), ILO estimates): Δx̂ by the estimator's step on batch differences
        (2.34), or with the ILO x̂_k(t|t) − x̂_{k−1}(t|t) of (4.31) (module docstring),
        x̂_k(t|t) stored at row t."""
        est = self.estimator
        tm = jnp.maximum(t - 1, 0)
        if isinstance(est, ILO):
            du_prev = bs.u_last - jnp.where(t >= 2, bs.u[jnp.maximum(t - 2, 0)], 0.0)  # δu_k(t−1)
            x = est.step(t, bs.xh[tm], du_prev, y, mem.v[tm], bs.d[tm])
            return x - mem.xh[t], bs.xh.at[t].set(x)
        # Δδu_k(t−1), Δy_k(t), Δd_k(t−1)
        dx = est.step(t, bs.dx, bs.du1 - bs.du2, y - mem.y[t], bs.d[tm] - mem.d[tm])
        return dx, bs.xh

    def step(self, mem: ILMPCMemory, bs: ILMPCBatch, t, y, d):
        """Time t of batch k: measure y_k(t) (n_y,) and d_k(t) (n_d,), return (bs, u_k(t), info)."""
        c = self.ctrl
        nu, p0, m0 = c.n_u, c.p, c.m
        y = jnp.asarray(y, float)
        d = _meas(d, c.n_d)
        bs = eqx.tree_at(lambda b: (b.y, b.d), bs, (bs.y.at[t].set(y), bs.d.at[t].set(d)))
        dx, xh = self._estimate(mem, bs, t, y)
        e_prev = c.reference - mem.y[1:]
        vec = dict(
            e=_window(e_prev, t, p0),
            x=dx,
            du=bs.du1,
            um=_window(mem.u, t, m0),
            ul=bs.u_last,
            d=(d[None, :] - lax.dynamic_slice_in_dim(
                jnp.concatenate([mem.d, jnp.zeros((c.pd, c.n_d))], axis=0), t, c.pd, axis=0)).reshape(-1),
        )
        if not c.constrained:
            g = jax.tree.map(lambda a: a[t], self.gains)
            du = sum(vec[k] @ g[k].T for k in vec)
            info = no_info()
            qx, qy = bs.qx, bs.qy
        else:
            M = jax.tree.map(lambda a: a[t], self.mats)
            # products as vector @ mapᵀ here and in _bounds: under vmap the lanes stay the
            # leading axis (map @ vector gives (n_z, lanes), which every pass after it reads
            # transposed: the bounds' assembly, their finiteness test, the QP)
            f = sum(vec[k] @ M[k].T for k in ("e", "x", "du", "um", "ul", "d"))
            lo, hi, ysl = self._bounds(M, vec, _window(mem.y[1:], t, p0))
            if c.box:  # intersect the u and Δu boxes (both on Δu^m)
                nb = len(c.blocks)
                lo, hi = lo.reshape(nb, c.n_z).max(0), hi.reshape(nb, c.n_z).min(0)
                ysl = jnp.zeros(c.n_z, bool)
            prep = None if self.prep is None else jax.tree.map(lambda a: a[t], self.prep)
            # warm start: the previous step's (x, y) shifted one move along the horizon
            # (_shift); at t = 0 the previous batch's t = 0 solution
            tp = jnp.maximum(t - 1, 0)
            x0 = jnp.where(t == 0, mem.qx[0], self._shift(bs.qx[tp], rows=False))
            y0 = jnp.where(t == 0, mem.qy, self._shift(bs.qy[1], rows=True))
            qx_t, qy_t, status, iters = self._solve(t, prep, f, lo, hi, x0, y0)
            du = qx_t[:nu]
            Ax = qx_t if c.box else qx_t @ self.Acon[t].T
            dist = jnp.maximum(lo - Ax, 0.0) + jnp.maximum(Ax - hi, 0.0)
            slack = jnp.max(jnp.where(ysl, dist, 0.0)) if c.n_rows else jnp.zeros(())
            info = StepInfo(slack, status, iters)
            # the duals are warm starts only, kept without a derivative
            yk = lax.stop_gradient(qy_t)
            qx, qy = bs.qx.at[t].set(qx_t), jnp.stack([jnp.where(t == 0, yk, bs.qy[0]), yk])
        u = mem.u[t] + du
        if c.constrained and set(c.blocks) & {"u", "du", "Du"}:
            u = jnp.where(info.status == qp.SOLVED, u, self._safe_input(mem.u[t], bs.u_last, u))
            du = u - mem.u[t]
        bs = ILMPCBatch(y=bs.y, u=bs.u.at[t].set(u), d=bs.d, dx=dx, du1=du, du2=bs.du1, u_last=u,
                        qx=qx, qy=qy, xh=xh)
        return bs, u, info

    def _solve(self, t, prep, f, lo, hi, x0, y0):
        """The step's QP: (x, y, status, iterations). With ``qp_method="dual"`` the dual
        active-set solve on the shared factors (with soft output rows, a second tier at twice
        the capacity); lanes it does not solve run
        ``jl.qp.solve_prepared`` inside a ``lax.while_loop`` whose predicate is that need
        (under vmap no lane pays for it when none needs it). Gradients: the implicit
        function VJP at the returned (x, y)."""
        c = self.ctrl
        if self.dual is None:
            sol = qp.solve_prepared(prep, f, lo, hi, x0=x0, y0=y0)
            return sol.x, sol.y, jnp.asarray(sol.status, jnp.int32), jnp.asarray(sol.iterations, jnp.int32)
        sg = lax.stop_gradient
        fac = step_factors(self.dual, t)
        settings = c.qp_settings
        # the solve has no derivative of its own (implicit_xy gives it): stopped inputs keep
        # forward mode's tangents out of its loops
        sf, slo, shi = sg(f), sg(lo), sg(hi)
        x, y, ok, it = solve_dual(sg(fac), sf, slo, shi, sg(y0), **self.dual_sizes())
        data = sg((fac.H, fac.A, fac.soft))

        # The general solver's preparation and solve, only where a lane needs them. Their
        # inputs pass a barrier with the carried warm start, which the body replaces: XLA's
        # while-loop invariant code motion hoists out of the loop, to run at every step,
        # whatever depends only on loop-invariant inputs (with (f, lo, hi) outside the
        # barrier, the solve's test of its data)
        def fallback(carry):
            *_, gx, gy = carry
            (h, a, soft), (qf, qlo, qhi), gx, gy = lax.optimization_barrier(
                (data, (sf, slo, shi), gx, gy))
            spp = (qp.prepare(h, None, settings=settings) if c.box
                   else qp.prepare(h, a, soft=soft, settings=settings))
            sol = qp.solve_prepared(spp, qf, qlo, qhi, x0=gx, y0=gy)
            return (sol.x, sol.y, jnp.asarray(sol.status, jnp.int32),
                    jnp.asarray(sol.iterations, jnp.int32), jnp.asarray(False), sol.x, sol.y)

        carry = (x, y, jnp.asarray(qp.SOLVED, jnp.int32), it, ~ok, sg(x0), sg(y0))
        x, y, status, it, *_ = lax.while_loop(lambda cr: cr[4], fallback, carry)
        x, y, status = checkpoint_name((sg(x), sg(y), status), qp.SOLUTION_NAME)
        x, y = implicit_xy(fac.H, fac.A, fac.soft, f, lo, hi, x, y)
        return x, y, status, it

    def dual_sizes(self) -> dict:
        """The static capacities and budgets :meth:`_solve` passes to
        :func:`jilmpc.qp.dual.solve_dual` (``k_max``, ``max_iter``, ``k_wide``, ``wide_iter``,
        ``k_first``)."""
        c = self.ctrl
        max_iter = c.qp_settings.max_iter
        k_max = min(c.n_rows, c.n_z)
        # a cold start adds each active row once and may drop a few: 2 k_max + 8 changes
        budget = max(1, min(2 * k_max + 8, max_iter))
        # with soft output rows more than n_z rows can be active (only hard rows must be
        # independent): a lane that fails for want of capacity is solved again at 2·k_max
        # from its result (solve_dual's second tier), which accepted every such lane of the
        # weight sweep in benchmarks/sweep.py (ch4-example1, R and P down to 1e-5)
        k_wide = min(c.n_rows, 2 * k_max) if "y" in c.blocks else None
        wide_iter = None if k_wide is None else max(1, min(2 * k_wide + 8, max_iter))
        # most closed-loop steps' sets are far smaller than n_z: a first capacity of 0.6 k_max
        # from k_max = 16, where a step's sets fit it (ch4-example1's 256-realisation sweep:
        # 0.85x; 10 and 8 rows were no faster than 12; benchmarks/results_sweep.txt)
        k_first = -(-3 * k_max // 5) if k_max >= 16 else None
        return dict(k_max=k_max, max_iter=budget, k_wide=k_wide, wide_iter=wide_iter,
                    k_first=k_first)

    def _safe_input(self, u_prev_batch, u_last, u):
        """u projected onto the hard u / δu / Δu intervals in that priority (class docstring)."""
        c = self.ctrl
        lo, hi = c.u_lo, c.u_hi
        for blo, bhi in ((u_last + c.du_lo, u_last + c.du_hi),
                         (u_prev_batch + c.Du_lo, u_prev_batch + c.Du_hi)):
            nlo, nhi = jnp.maximum(lo, blo), jnp.minimum(hi, bhi)
            meet = nlo <= nhi
            lo, hi = jnp.where(meet, nlo, lo), jnp.where(meet, nhi, hi)
        return jnp.clip(u, lo, hi)

    def _shift(self, v, rows: bool):
        """Shift a QP solution at t−1 to a guess at t: Δu^m (n_z,) drops Δu(t−1) and appends
        0; multipliers (n_rows,) shift each block by one time (n_u rows for u/δu/Δu, n_y for
        the outputs) and append 0."""
        c = self.ctrl
        if not rows or c.box:
            return jnp.concatenate([v[c.n_u:], jnp.zeros(c.n_u, v.dtype)])
        out, i = [], 0
        for b in c.blocks:
            size, s = (c.p * c.n_y, c.n_y) if b == "y" else (c.m * c.n_u, c.n_u)
            out.append(jnp.concatenate([v[i + s:i + size], jnp.zeros(s, v.dtype)]))
            i += size
        return jnp.concatenate(out)

    def _bounds(self, M, vec, yprev):
        """lo, hi (n_rows,) of (2.43)/(3.12)/(4.29) and the mask of soft output rows."""
        c = self.ctrl
        nu, m0, p0 = c.n_u, c.m, c.p
        cu = M["col"] > 0
        ry = M["row"] > 0
        inf = jnp.inf
        los, his, ys = [], [], []
        um = vec["um"]
        for b in c.blocks:
            if b == "u":
                lo, hi = jnp.tile(c.u_lo, m0) - um, jnp.tile(c.u_hi, m0) - um
                mk = cu
            elif b == "du":
                base = um @ M["IL"].T - jnp.pad(vec["ul"], (0, (m0 - 1) * nu))  # u(t−1) on the first move
                lo, hi = jnp.tile(c.du_lo, m0) - base, jnp.tile(c.du_hi, m0) - base
                mk = cu
            elif b == "Du":
                lo, hi = jnp.tile(c.Du_lo, m0), jnp.tile(c.Du_hi, m0)
                mk = cu
            else:
                base = (yprev - vec["du"] @ M["G"][:, :nu].T + vec["x"] @ M["F"].T
                        + vec["d"] @ M["Gd"].T)
                lo, hi = jnp.tile(c.y_lo, p0) - base, jnp.tile(c.y_hi, p0) - base
                mk = ry
            los.append(jnp.where(mk, lo, -inf))
            his.append(jnp.where(mk, hi, inf))
            ys.append(jnp.full(lo.shape, b == "y"))
        return jnp.concatenate(los), jnp.concatenate(his), jnp.concatenate(ys)

    def end(self, mem: ILMPCMemory, bs: ILMPCBatch, y, d) -> ILMPCMemory:
        """After the last input: measure y_k(N), d_k(N); return the memory for batch k+1."""
        c = self.ctrl
        yN = jnp.asarray(y, float)
        Y = bs.y.at[c.N].set(yN)
        D = bs.d.at[c.N].set(_meas(d, c.n_d))
        xh, v = mem.xh, mem.v
        if isinstance(self.estimator, ILO):
            bs2 = eqx.tree_at(lambda b: (b.y, b.d), bs, (Y, D))
            _, xh = self._estimate(mem, bs2, c.N, yN)          # x̂_k(t|t), t = 0..N
            v = self.estimator.learn(mem.v, Y, xh)             # v_{k+1} (4.33)
        return ILMPCMemory(y=Y, u=bs.u, d=D, qx=bs.qx, qy=bs.qy[0], xh=xh, v=v)
