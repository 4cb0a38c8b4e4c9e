"""Public entry points: :func:`solve`, :func:`prepare`, :func:`solve_prepared`."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .admm import admm_solve, prepare_admm
from .box import box_solve, prepare_box
from .implicit import implicit_xy
from .types import Prepared, QPSettings, QPSolution


def prepare(H, A=None, *, soft=None, settings: QPSettings = QPSettings()) -> Prepared:
    """Scale and factorise the parts of a QP that depend only on (H, A, soft).

    minimise ½xᵀHx + fᵀx  s.t.  lo ≤ A x ≤ hi. With ``A=None`` the problem is
    box-only (rows = variables) and takes the FISTA path; otherwise ADMM with a fixed,
    pre-factorised ρ ladder (see :mod:`jilmpc.qp.admm`). Pure JAX, no validation:
    jit- and vmap-able (the controller vmaps it over time steps).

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
        >>> solve_prepared(pp, jnp.array([1.0, -1.0]), jnp.array([0.0]), jnp.array([0.0])).x
    """
    H = jnp.asarray(H, dtype=jnp.result_type(float))
    n = H.shape[0]
    if A is None:
        soft = jnp.full((n,), jnp.inf, H.dtype) if soft is None else jnp.asarray(soft, H.dtype)
        D, P, ws, lip = prepare_box(H, soft, settings)
        eye = jnp.eye(n, dtype=H.dtype)
        return Prepared(H=H, A=eye, soft=soft, D=D, E=1.0 / D, c=jnp.asarray(1.0, H.dtype), P=P,
                        As=eye, ws=ws, Kinv=jnp.zeros((0, n, n), H.dtype),
                        rhos=jnp.zeros((0,), H.dtype), lip=lip, box=True, settings=settings)
    A = jnp.asarray(A, H.dtype)
    m = A.shape[0]
    soft = jnp.full((m,), jnp.inf, H.dtype) if soft is None else jnp.asarray(soft, H.dtype)
    D, E, c, P, As, ws, Kinv, rhos = prepare_admm(H, A, soft, settings)
    return Prepared(H=H, A=A, soft=soft, D=D, E=E, c=c, P=P, As=As, ws=ws, Kinv=Kinv, rhos=rhos,
                    lip=jnp.asarray(0.0, H.dtype), box=False, settings=settings)


def _clean(v):
    return jnp.where(jnp.isfinite(v), v, 0.0)


def solve_prepared(prepared: Prepared, f, lo=None, hi=None, x0=None, y0=None) -> QPSolution:
    """Solve the QP of ``prepared`` for a linear term and bounds; jit/vmap/grad-able.

    Args:
        prepared: from :func:`prepare`.
        f: (n,) linear term. lo, hi: (m,) bounds, ±inf allowed (both infinite: the row
            is inactive), None → unbounded on that side. x0, y0: warm start (n,), (m,).

    Returns:
        :class:`QPSolution`; x and y are differentiable w.r.t. H, A, soft (through
        ``prepared``), f, lo, hi by the implicit function theorem (or by unrolled
        autodiff when ``settings.unroll``). Never NaN: check ``status``.
    """
    pp = prepared
    dt = pp.H.dtype
    n, m = pp.A.shape[1], pp.A.shape[0]
    f = jnp.asarray(f, dt)
    lo = jnp.full((m,), -jnp.inf, dt) if lo is None else jnp.asarray(lo, dt)
    hi = jnp.full((m,), jnp.inf, dt) if hi is None else jnp.asarray(hi, dt)
    x0 = jnp.zeros((n,), dt) if x0 is None else _clean(jnp.asarray(x0, dt))
    y0 = jnp.zeros((m,), dt) if y0 is None else _clean(jnp.asarray(y0, dt))
    impl = box_solve if pp.box else admm_solve
    if pp.settings.unroll:
        out = impl(pp, f, lo, hi, x0, y0)
        x, y = _clean(out["x"]), _clean(out["y"])
    else:
        sg = jax.lax.stop_gradient
        out = impl(sg(pp), sg(f), sg(lo), sg(hi), x0, y0)
        x, y = sg(_clean(out["x"])), sg(_clean(out["y"]))
        x, y = implicit_xy(pp.H, pp.A, pp.soft, f, lo, hi, x, y)
    prim, dual = out["res"][0], out["res"][1]
    big = jnp.asarray(jnp.finfo(dt).max, dt)
    return QPSolution(x=x, y=y, status=out["status"], iterations=out["iterations"],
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
        ValueError: non-square or non-symmetric H, mismatched shapes, lo > hi,
            non-positive soft weights (checked in Python, before tracing).

    Example:
        >>> sol = solve(jnp.eye(2), jnp.array([1.0, 1.0]), jnp.eye(2), jnp.zeros(2), jnp.ones(2))
        >>> sol.x  # [0, 0]
    """
    Hs = np.shape(H)
    if len(Hs) != 2 or Hs[0] != Hs[1]:
        raise ValueError(f"H must be a square (n, n) matrix, got shape {Hs}")
    n = Hs[0]
    if np.shape(f) != (n,):
        raise ValueError(f"f must have shape ({n},) to match H, got {np.shape(f)}")
    if _concrete(H):
        Hn = np.asarray(H, dtype=np.float64)
        if not np.all(np.isfinite(Hn)):
            raise ValueError("H contains NaN or inf; pass finite values")
        scale = max(1.0, float(np.max(np.abs(Hn)))) if Hn.size else 1.0
        if not np.allclose(Hn, Hn.T, rtol=0.0, atol=1e-10 * scale):
            raise ValueError("H must be symmetric; pass (H + H.T) / 2")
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
    if _concrete(lo) and np.any(np.isnan(np.asarray(lo, dtype=np.float64))):
        raise ValueError("lo contains NaN")
    if _concrete(hi) and np.any(np.isnan(np.asarray(hi, dtype=np.float64))):
        raise ValueError("hi contains NaN")
    if _concrete(lo) and _concrete(hi):
        bad = np.asarray(lo, dtype=np.float64) > np.asarray(hi, dtype=np.float64)
        if np.any(bad):
            raise ValueError(f"lo > hi at row {int(np.argmax(bad))}; swap or fix the bounds")
    if _concrete(soft):
        sw = np.asarray(soft, dtype=np.float64)
        if np.any(np.isnan(sw)) or np.any(sw <= 0):
            raise ValueError("soft weights must be > 0 (use inf for a hard row)")
    if x0 is not None and np.shape(x0) != (n,):
        raise ValueError(f"x0 must have shape ({n},), got {np.shape(x0)}")
    if y0 is not None and np.shape(y0) != (m,):
        raise ValueError(f"y0 must have shape ({m},), got {np.shape(y0)}")
    if (A is not None and _concrete(A) and m == n
            and np.array_equal(np.asarray(A, dtype=np.float64), np.eye(n))):
        A = None  # box-only: FISTA path
    return _solve_jit(H, f, A, lo, hi, soft, x0, y0, settings)


@functools.partial(jax.jit, static_argnames=("settings",))
def _solve_jit(H, f, A, lo, hi, soft, x0, y0, settings):
    pp = prepare(H, A, soft=soft, settings=settings)
    return solve_prepared(pp, f, lo, hi, x0, y0)
