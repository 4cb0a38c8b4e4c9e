"""Public entry points: :func:`solve`, :func:`prepare`, :func:`solve_prepared`."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name

from .._misc import after
from . import kkt
from .admm import admm_solve, prepare_admm
from .box import box_solve, prepare_box
from .implicit import implicit_xy
from .types import (
    NONFINITE,
    PRIMAL_INFEASIBLE,
    SOLUTION_NAME,
    SOLVED,
    Prepared,
    QPSettings,
    QPSolution,
)

PSD_RTOL = 1e-10   # solve's concrete check: λ_min(H) ≥ −PSD_RTOL·‖H‖₂


def prepare(H, A=None, *, soft=None, settings: QPSettings = QPSettings()) -> Prepared:
    """Scale and factorise the parts of a QP that depend only on (H, A, soft).

    minimise ½xᵀHx + fᵀx  s.t.  lo ≤ A x ≤ hi. With ``A=None`` the problem is
    box-only (rows = variables) and takes the FISTA path; otherwise ADMM with a fixed,
    pre-factorised ρ ladder (see :mod:`jilmpc.qp.admm`). Pure JAX, no Python validation:
    jit- and vmap-able (the controller vmaps it over time steps). Instead it records a
    status, once per preparation (not per solve): NONFINITE if H or A hold NaN/inf (or
    soft NaN), NON_CONVEX if a soft weight is < 0 or H has negative curvature beyond
    1e-8 relative to its largest scaled entry (:func:`jilmpc.qp.kkt.data_status`); every
    :func:`solve_prepared` of such a preparation returns that status with x = 0.

    Args:
        H: (n, n) symmetric PSD Hessian.
        A: (m, n) constraint matrix, or None for box constraints on x.
        soft: None or (m,) weights (n, for the box path); jnp.inf marks a hard row,
            finite w > 0 adds ½·w·dist(a_iᵀx, [lo_i, hi_i])² instead of the bound.
        settings: :class:`QPSettings` (static).

    Returns:
        :class:`Prepared` pytree holding H, A (for gradients), scaling and factors.

    Example:
        >>> pp = prepare(jnp.eye(2), jnp.ones((1, 2)))
        >>> sol = solve_prepared(pp, jnp.array([1.0, -1.0]), jnp.array([0.0]), jnp.array([0.0]))
        >>> np.round(sol.x, 6), int(sol.status)
        (Array([-1.,  1.], dtype=float64), 0)
        >>> int(prepare(-jnp.eye(2), jnp.ones((1, 2))).status) == jl.status.NON_CONVEX
        True
    """
    H = jnp.asarray(H, dtype=jnp.result_type(float))
    n = H.shape[0]
    if A is None:
        soft = jnp.full((n,), jnp.inf, H.dtype) if soft is None else jnp.asarray(soft, H.dtype)
        D, P, ws, lip = prepare_box(H, soft, settings)
        eye = jnp.eye(n, dtype=H.dtype)
        return Prepared(H=H, A=eye, soft=soft, D=D, E=1.0 / D, c=jnp.asarray(1.0, H.dtype), P=P,
                        As=eye, ws=ws, Kinv=jnp.zeros((0, n, n), H.dtype),
                        rhos=jnp.zeros((0,), H.dtype), lip=lip,
                        # after: the status Cholesky waits for prepare_box's eigvalsh (jl.after)
                        status=kkt.data_status(after(H, lip), eye, soft), box=True,
                        settings=settings)
    A = jnp.asarray(A, H.dtype)
    m = A.shape[0]
    soft = jnp.full((m,), jnp.inf, H.dtype) if soft is None else jnp.asarray(soft, H.dtype)
    D, E, c, P, As, ws, Kinv, rhos = prepare_admm(H, A, soft, settings)
    return Prepared(H=H, A=A, soft=soft, D=D, E=E, c=c, P=P, As=As, ws=ws, Kinv=Kinv, rhos=rhos,
                    lip=jnp.asarray(0.0, H.dtype), status=kkt.data_status(P, A, soft), box=False,
                    settings=settings)


def _clean(v):
    return jnp.where(jnp.isfinite(v), v, 0.0)


def _data_flag(prep_status, f, lo, hi):
    """The status a QP's data force before any iteration (SOLVED: none), int32."""
    nonfinite = ~jnp.all(jnp.isfinite(f)) | jnp.any(jnp.isnan(lo)) | jnp.any(jnp.isnan(hi))
    empty = jnp.any(lo > hi) | jnp.any(lo == jnp.inf) | jnp.any(hi == -jnp.inf)
    flag = jnp.where(nonfinite, NONFINITE, jnp.where(empty, PRIMAL_INFEASIBLE, SOLVED))
    return jnp.where(prep_status != SOLVED, prep_status, flag).astype(jnp.int32)


def solve_prepared(prepared: Prepared, f, lo=None, hi=None, x0=None, y0=None) -> QPSolution:
    """Solve the QP of ``prepared`` for a linear term and bounds; jit/vmap/grad-able.

    Args:
        prepared: from :func:`prepare`.
        f: (n,) linear term. lo, hi: (m,) bounds, ±inf allowed (both infinite: the row
            is inactive), None → unbounded on that side. x0, y0: warm start (n,), (m,).

    Returns:
        :class:`QPSolution`; x and y are differentiable w.r.t. H, A, soft (through
        ``prepared``), f, lo, hi by the implicit function theorem (or by unrolled
        autodiff when ``settings.unroll``). Never NaN: check ``status``. Faults in the
        data give a status: the preparation's NON_CONVEX / NONFINITE, or NONFINITE for a
        NaN/inf in f or NaN in lo, hi, each with x = 0, y = 0 (the bad data are not
        solved); else PRIMAL_INFEASIBLE for an empty row (lo > hi, lo = +inf or
        hi = −inf), with the best iterate of the problem without the infinite-bound
        rows.

    Example:
        >>> pp = prepare(jnp.eye(2))   # box-only
        >>> sol = solve_prepared(pp, jnp.array([jnp.nan, 0.0]), -jnp.ones(2), jnp.ones(2))
        >>> jl.status.STATUS_NAMES[int(sol.status)], np.round(sol.x, 6)
        ('nonfinite', Array([0., 0.], dtype=float64))
    """
    pp = prepared
    dt = pp.H.dtype
    n, m = pp.A.shape[1], pp.A.shape[0]
    f = jnp.asarray(f, dt)
    lo = jnp.full((m,), -jnp.inf, dt) if lo is None else jnp.asarray(lo, dt)
    hi = jnp.full((m,), jnp.inf, dt) if hi is None else jnp.asarray(hi, dt)
    flag = _data_flag(pp.status, f, lo, hi)
    bad = (flag != SOLVED) & (flag != PRIMAL_INFEASIBLE)
    # NaN/inf data or a non-convex H: solve f = 0, no bounds, x0 = 0 instead (done at once,
    # x = 0); an empty row is only reported: the rows lo = +inf / hi = −inf are dropped,
    # rows with lo > hi stay (x is ADMM's best iterate, continuous in the data)
    f = jnp.where(bad, 0.0, f)
    lo = jnp.where(bad | (lo == jnp.inf), -jnp.inf, lo)
    hi = jnp.where(bad | (hi == -jnp.inf), jnp.inf, hi)
    x0 = jnp.zeros((n,), dt) if x0 is None else _clean(jnp.asarray(x0, dt))
    y0 = jnp.zeros((m,), dt) if y0 is None else _clean(jnp.asarray(y0, dt))
    x0 = jnp.where(bad, 0.0, x0)
    y0 = jnp.where(bad, 0.0, y0)
    impl = box_solve if pp.box else admm_solve
    if pp.settings.unroll:
        out = impl(pp, f, lo, hi, x0, y0)
        x, y = _clean(out["x"]), _clean(out["y"])
    else:
        sg = jax.lax.stop_gradient
        out = impl(sg(pp), sg(f), sg(lo), sg(hi), x0, y0)
        x, y = sg(_clean(out["x"])), sg(_clean(out["y"]))
        x, y, out["status"] = checkpoint_name((x, y, out["status"]), SOLUTION_NAME)
        x, y = implicit_xy(pp.H, pp.A, pp.soft, f, lo, hi, x, y)
    x = jnp.where(bad, 0.0, x)
    y = jnp.where(bad, 0.0, y)
    status = jnp.where(flag != SOLVED, flag, out["status"]).astype(jnp.int32)
    prim, dual = out["res"][0], out["res"][1]
    big = jnp.asarray(jnp.finfo(dt).max, dt)
    prim = jnp.where(bad, big, prim)
    dual = jnp.where(bad, big, dual)
    return QPSolution(x=x, y=y, status=status, iterations=out["iterations"],
                      primal_residual=jax.lax.stop_gradient(jnp.where(jnp.isfinite(prim), prim, big)),
                      dual_residual=jax.lax.stop_gradient(jnp.where(jnp.isfinite(dual), dual, big)))


def _concrete(v):
    return v is not None and not isinstance(v, jax.core.Tracer)


def solve(H, f, A=None, lo=None, hi=None, *, soft=None, x0=None, y0=None,
          settings: QPSettings = QPSettings()) -> QPSolution:
    """Solve  min ½xᵀHx + fᵀx  s.t.  lo ≤ A x ≤ hi  (validated; then prepare + solve).

    Rows may be equalities (lo = hi), one-sided (±inf), inactive (both infinite) or
    soft (``soft[i]`` finite: penalty ½·w·dist(a_iᵀx, [lo_i, hi_i])², the same as an
    explicit slack s with lo − s ≤ a_iᵀx ≤ hi + s and cost ½ w s²). ``A=None`` with
    bounds, or A = I, means box constraints on x (FISTA path).

    Args:
        H: (n, n) symmetric PSD. f: (n,). A: (m, n) or None. lo, hi: (m,) (or (n,) for
            A = None), None → ∓inf. soft: None or (m,) weights (inf = hard).
        x0, y0: optional warm start. settings: :class:`QPSettings`.

    Returns:
        :class:`QPSolution` with x, y (H x + f + Aᵀy = 0, y > 0 at upper bounds),
        status, iterations and residuals.

    Raises:
        ValueError: (checked in Python, before tracing, on concrete arguments) non-square,
            non-symmetric, non-finite or non-PSD H (smallest eigenvalue below
            −1e-10·‖H‖₂: the QP is not convex), NaN/inf in f or A, mismatched shapes,
            NaN in lo/hi, lo = +inf or hi = −inf (an empty row), lo > hi, soft
            weights ≤ 0 or NaN. Traced arguments (under jit/vmap) are checked by
            :func:`prepare` and :func:`solve_prepared` instead, which return a status
            (NON_CONVEX, NONFINITE, PRIMAL_INFEASIBLE) with x = 0.

    Example:
        >>> sol = solve(jnp.eye(2), jnp.array([1.0, 1.0]), jnp.eye(2), jnp.zeros(2), jnp.ones(2))
        >>> np.round(sol.x, 6), int(sol.status)
        (Array([0., 0.], dtype=float64), 0)
        >>> lp = solve(jnp.zeros((1, 1)), jnp.array([1.0]), jnp.ones((1, 1)), None, jnp.ones(1))
        >>> jl.status.STATUS_NAMES[int(lp.status)]   # x → −inf lowers the cost without end
        'dual_infeasible'
    """
    Hs = np.shape(H)
    if len(Hs) != 2 or Hs[0] != Hs[1]:
        raise ValueError(f"H must be a square (n, n) matrix, got shape {Hs}")
    n = Hs[0]
    if n == 0:
        raise ValueError("H is (0, 0): a QP needs at least one variable")
    if np.shape(f) != (n,):
        raise ValueError(f"f must have shape ({n},) to match H, got {np.shape(f)}")
    if _concrete(H):
        Hn = np.asarray(H, dtype=np.float64)
        if not np.all(np.isfinite(Hn)):
            raise ValueError("H contains NaN or inf; pass finite values")
        scale = max(1.0, float(np.max(np.abs(Hn)))) if Hn.size else 1.0
        if not np.allclose(Hn, Hn.T, rtol=0.0, atol=1e-10 * scale):
            raise ValueError("H must be symmetric; pass (H + H.T) / 2")
        lam = np.linalg.eigvalsh(0.5 * (Hn + Hn.T))
        if lam[0] < -PSD_RTOL * max(abs(lam[0]), abs(lam[-1])):
            raise ValueError(
                f"H is not positive semidefinite (smallest eigenvalue {lam[0]:.3g}, largest "
                f"{lam[-1]:.3g}): the QP is not convex; pass a PSD H (e.g. add a multiple of "
                "the identity, or use a non-convex solver)")
    if _concrete(f) and not np.all(np.isfinite(np.asarray(f, dtype=np.float64))):
        raise ValueError("f contains NaN or inf; pass finite values")
    if A is not None:
        As = np.shape(A)
        if len(As) != 2 or As[1] != n:
            raise ValueError(f"A must have shape (m, {n}), got {As}")
        m = As[0]
        if _concrete(A) and not np.all(np.isfinite(np.asarray(A, dtype=np.float64))):
            raise ValueError("A contains NaN or inf; pass finite values")
    else:
        m = n
    for name, v in (("lo", lo), ("hi", hi), ("soft", soft)):
        if v is not None and np.shape(v) != (m,):
            raise ValueError(f"{name} must have shape ({m},) (one per row of A), got {np.shape(v)}")
    if _concrete(lo):
        lon = np.asarray(lo, dtype=np.float64)
        if np.any(np.isnan(lon)):
            raise ValueError("lo contains NaN; use -inf for a row without a lower bound")
        if np.any(lon == np.inf):
            raise ValueError(f"lo = +inf at row {int(np.argmax(lon == np.inf))}: no x meets it; "
                             "use -inf for a row without a lower bound")
    if _concrete(hi):
        hin = np.asarray(hi, dtype=np.float64)
        if np.any(np.isnan(hin)):
            raise ValueError("hi contains NaN; use +inf for a row without an upper bound")
        if np.any(hin == -np.inf):
            raise ValueError(f"hi = -inf at row {int(np.argmax(hin == -np.inf))}: no x meets "
                             "it; use +inf for a row without an upper bound")
    if _concrete(lo) and _concrete(hi):
        bad = np.asarray(lo, dtype=np.float64) > np.asarray(hi, dtype=np.float64)
        if np.any(bad):
            raise ValueError(f"lo > hi at row {int(np.argmax(bad))}; swap or fix the bounds")
    if _concrete(soft):
        sw = np.asarray(soft, dtype=np.float64)
        if np.any(np.isnan(sw)) or np.any(sw <= 0):
            raise ValueError("soft weights must be > 0 (use inf for a hard row)")
    for name, v, k in (("x0", x0, n), ("y0", y0, m)):
        if v is not None and np.shape(v) != (k,):
            raise ValueError(f"{name} must have shape ({k},), got {np.shape(v)}")
    if (A is not None and _concrete(A) and m == n
            and np.array_equal(np.asarray(A, dtype=np.float64), np.eye(n))):
        A = None  # box-only: FISTA path
    return _solve_jit(H, f, A, lo, hi, soft, x0, y0, settings)


@functools.partial(jax.jit, static_argnames=("settings",))
def _solve_jit(H, f, A, lo, hi, soft, x0, y0, settings):
    pp = prepare(H, A, soft=soft, settings=settings)
    return solve_prepared(pp, f, lo, hi, x0, y0)
