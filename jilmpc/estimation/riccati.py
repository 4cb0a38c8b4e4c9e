"""Discrete algebraic Riccati equation and the steady-state Kalman gains (2.63).

* :func:`dare` — the same equation as ``scipy.linalg.solve_discrete_are(a, b, q, r)``,
  solved in pure JAX by the structure-preserving doubling algorithm (SDA). Derivatives
  come from implicit differentiation of the Riccati fixed point (a ``custom_jvp`` whose
  tangent solves a Stein equation), so ``jax.grad``/``jax.jvp`` work w.r.t. A, B, Q and R.
* :func:`kalman_gain` — the steady-state filter gain of (2.63) for a
  :class:`~jilmpc.systems.StateSpace`; :func:`incremental_kalman_gain` — the same on the
  augmented model (2.58)-(2.59) with Γ = blkdiag(Γ̄, I), W = blkdiag(Q_x, Q_u).

Validation happens in Python before tracing, when the arguments are concrete: weights
must be symmetric PSD (R_n positive definite) and a stabilising DARE solution must
exist, otherwise a ``ValueError`` names the culprit and the fix. Under
``jit``/``vmap``/``grad`` (traced arguments) these checks are skipped.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from .._misc import as_matrix, as_weight, concrete, weight
from ..systems import StateSpace, incremental
from .noise import Noise

__all__ = ["dare", "kalman_gain", "incremental_kalman_gain"]


# --- DARE by structure-preserving doubling -------------------------------------------


def _sda(A, G, H, max_iter: int, tol: float):
    """SDA for X = Aᵀ X (I + G X)⁻¹ A + H (Chu, Fan & Lin 2005). Returns (X, iterations, err)."""
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)

    def cond(c):
        i, _, _, _, err = c
        return (i < max_iter) & (err > tol)

    def body(c):
        i, Ak, Gk, Hk, _ = c
        W = eye + Gk @ Hk
        # (I + G H)⁻¹ [A, G] in one solve: two independent batched solves under vmap could
        # deadlock jaxlib 0.10's CPU pool (jl.after)
        V = jsl.lu_solve(jsl.lu_factor(W), jnp.concatenate([Ak, Gk], axis=1))
        V1, V2 = V[:, :n], V[:, n:]
        A1 = Ak @ V1
        G1 = Gk + Ak @ V2 @ Ak.T
        H1 = Hk + Ak.T @ Hk @ V1
        G1 = 0.5 * (G1 + G1.T)
        H1 = 0.5 * (H1 + H1.T)
        err = jnp.max(jnp.abs(H1 - Hk)) / jnp.maximum(jnp.max(jnp.abs(H1)), 1.0)
        err = jnp.where(jnp.isfinite(err), err, 0.0)  # a blow-up stops the loop (checked later)
        return i + 1, A1, G1, H1, err

    init = (jnp.asarray(0), A, G, H, jnp.asarray(jnp.inf, dtype=A.dtype))
    i, _, _, X, err = jax.lax.while_loop(cond, body, init)
    return X, i, err


def _stein(Acl, M, n_doublings: int = 48):
    """Solve X = Aclᵀ X Acl + M by Smith doubling (ρ(Acl) < 1); linear in M (transposable)."""

    def powers(P, _):
        return P @ P, P

    _, Ps = jax.lax.scan(powers, Acl, None, length=n_doublings)

    def acc(Y, P):
        return Y + P.T @ Y @ P, None

    Y, _ = jax.lax.scan(acc, M, Ps)
    return Y


def _gain(A, B, R, X):
    """K = (R + Bᵀ X B)⁻¹ Bᵀ X A, the DARE's optimal feedback."""
    S = R + B.T @ X @ B
    return jnp.linalg.solve(0.5 * (S + S.T), B.T @ X @ A)


@jax.custom_jvp
def _dare_core(A, B, Q, R):
    G = B @ jnp.linalg.solve(R, B.T)
    G = 0.5 * (G + G.T)
    X, _, _ = _sda(A, G, 0.5 * (Q + Q.T), max_iter=100, tol=1e-15)
    return X


@_dare_core.defjvp
def _dare_jvp(primals, tangents):
    # Implicit differentiation of the Riccati fixed point. X = min_K (A−BK)ᵀX(A−BK) + KᵀRK + Q,
    # so by the envelope theorem dX = A_clᵀ dX A_cl + M with
    # M = dQ + Kᵀ dR K + (dA − dB K)ᵀ X A_cl + A_clᵀ X (dA − dB K): a Stein equation.
    A, B, Q, R = primals
    dA, dB, dQ, dR = tangents
    X = _dare_core(A, B, Q, R)
    K = _gain(A, B, R, X)
    Acl = A - B @ K
    E = dA - dB @ K
    XAcl = X @ Acl
    M = 0.5 * (dQ + dQ.T) + K.T @ (0.5 * (dR + dR.T)) @ K + E.T @ XAcl + XAcl.T @ E
    return X, _stein(Acl, M)


_dare_jit = jax.jit(_dare_core)


def _pbh_fails(A: np.ndarray, M: np.ndarray, lam: complex, side: str, tol: float) -> bool:
    """PBH test: is [A − λI, M] (side 'right') or [A − λI; M] (side 'below') rank deficient?"""
    n = A.shape[0]
    Al = A - lam * np.eye(n)
    blk = np.hstack([Al, M]) if side == "right" else np.vstack([Al, M])
    s = np.linalg.svd(blk, compute_uv=False)
    scale = max(1.0, float(np.max(np.abs(blk))))
    return bool(s[-1] <= tol * scale) if s.size >= n else True


def _check_stabilising(A, B, Q, *, names=("A", "B", "Q"), hint: str = "", tol: float = 1e-8,
                       reach_msg: str | None = None, see_msg: str | None = None):
    """Existence of a stabilising DARE solution: (A, B) stabilisable and no unit-circle mode of A
    unobservable through Q (Q ≥ 0, R > 0). Raises ValueError naming the offending mode."""
    reach_msg = reach_msg or ("the mode λ = {lam:.6g} (|λ| = {mod:.6g} ≥ 1) of " + names[0]
                              + " is not reachable from " + names[1])
    see_msg = see_msg or ("the mode λ = {lam:.6g} on the unit circle of " + names[0]
                          + " is not seen by " + names[2])
    for lv in np.linalg.eigvals(A):
        mod = abs(lv)
        if mod >= 1.0 - 1e-6 and _pbh_fails(A, B, lv, "right", tol):
            raise ValueError(("no stabilising DARE solution: " + reach_msg.format(lam=lv, mod=mod)
                              + ". " + hint).rstrip())
        if abs(mod - 1.0) < 1e-6 and _pbh_fails(A, Q, lv, "below", tol):
            raise ValueError(("no stabilising DARE solution: " + see_msg.format(lam=lv, mod=mod)
                              + ". " + hint).rstrip())


def _check_solution(A, B, Q, R, X, *, hint: str = ""):
    """After solving: finite, small relative residual, ρ(A − B K) < 1."""
    if not np.all(np.isfinite(X)):
        raise ValueError(f"no stabilising DARE solution (the doubling iteration diverged). {hint}".rstrip())
    K = np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A)
    rho = float(np.max(np.abs(np.linalg.eigvals(A - B @ K)))) if A.size else 0.0
    res = A.T @ X @ A - X - A.T @ X @ B @ K + Q
    scale = max(1.0, float(np.max(np.abs(X))), float(np.max(np.abs(Q))) if Q.size else 1.0)
    if rho >= 1.0 - 1e-12 or float(np.max(np.abs(res), initial=0.0)) > 1e-6 * scale:
        raise ValueError(
            f"no stabilising DARE solution (closed-loop spectral radius {rho:.6g}, residual "
            f"{float(np.max(np.abs(res), initial=0.0)):.3g}). {hint}".rstrip()
        )


def dare(A, B, Q, R, *, check: bool = True, _names=("A", "B", "Q"), _hint: str = "",
         _msgs=(None, None)) -> jax.Array:
    """Stabilising solution X of the discrete algebraic Riccati equation (pure JAX).

    Solves ``Aᵀ X A − X − Aᵀ X B (R + Bᵀ X B)⁻¹ Bᵀ X A + Q = 0`` — the same equation and
    argument order as ``scipy.linalg.solve_discrete_are(a, b, q, r)`` — by the
    structure-preserving doubling algorithm (quadratic convergence, at most 100
    doublings, stopping at relative change 1e-15). For the filter Riccati equation of
    (2.63) call ``dare(A.T, C.T, Γ W Γᵀ, R_n)``.

    Differentiable (``jax.grad``, ``jax.jvp``) w.r.t. all four arguments by implicit
    differentiation of the fixed point: the tangent solves the Stein equation
    dX = A_clᵀ dX A_cl + M, A_cl = A − B K (not by unrolling the doubling steps).

    Args:
        A: (n, n). B: (n, m). Q: (n, n) symmetric PSD. R: (m, m) symmetric positive definite.
        check: with concrete arguments, validate shapes and weights, test that a
            stabilising solution exists (PBH tests on the modes with |λ| ≥ 1) before
            solving and verify the solution (residual, ρ(A − BK) < 1) after. Skipped
            automatically under tracing.

    Returns:
        X: (n, n) symmetric PSD stabilising solution.

    Raises:
        ValueError: bad shapes / weights, or no stabilising solution (an unstable mode not
            reachable from B, or a unit-circle mode not seen by Q).

    Example:
        >>> X = dare(jnp.array([[1.1]]), jnp.array([[1.0]]), jnp.array([[1.0]]), jnp.array([[1.0]]))
    """
    conc = concrete(A, B, Q, R) if check else None
    if conc is not None:
        An, Bn, Qn, Rn = conc
        An = as_matrix(An, _names[0])
        n = An.shape[0]
        if An.shape != (n, n):
            raise ValueError(f"{_names[0]} must be square, got {An.shape}")
        Bn = as_matrix(Bn, _names[1])
        if Bn.shape[0] != n:
            raise ValueError(f"{_names[1]} must have {n} rows, got shape {Bn.shape}")
        Qn = as_weight(Qn, n, _names[2])
        Rn = as_weight(Rn, Bn.shape[1], "R", definite=True)
        _check_stabilising(An, Bn, Qn, names=_names, hint=_hint, reach_msg=_msgs[0], see_msg=_msgs[1])
        A, B, Q, R = (jnp.asarray(v) for v in (An, Bn, Qn, Rn))
    X = _dare_jit(jnp.asarray(A, dtype=float), jnp.asarray(B, dtype=float),
                  jnp.asarray(Q, dtype=float), jnp.asarray(R, dtype=float))
    if conc is not None:
        _check_solution(np.asarray(A), np.asarray(B), np.asarray(Q), np.asarray(R), np.asarray(X),
                        hint=_hint)
    return X


# --- steady-state Kalman gain (2.63) ---------------------------------------------------


def kalman_gain(sys: StateSpace, W, Rn, Gamma=None):
    """Steady-state Kalman gain K and prior covariance P of (2.63).

    ``P = A P Aᵀ − A P Cᵀ (C P Cᵀ + R_n)⁻¹ C P Aᵀ + Γ W Γᵀ``,  ``K = P Cᵀ (C P Cᵀ + R_n)⁻¹``
    for ``x(t+1) = A x + B u + Γ w``, ``y = C x + n``, E[w wᵀ] = W, E[n nᵀ] = R_n. K is
    the measurement-update (filter) gain used in (2.34); python-control's ``dlqe``
    predictor gain is ``A K``.

    Args:
        sys: discrete :class:`~jilmpc.systems.StateSpace` (A, C used).
        W: state-noise covariance, scalar / (n_w,) / (n_w, n_w), PSD.
        Rn: measurement-noise covariance, scalar / (n_y,) / (n_y, n_y), positive definite.
        Gamma: (n_x, n_w) noise input matrix; ``None`` means I (n_w = n_x).

    Returns:
        (K (n_x, n_y), P (n_x, n_x)).

    Raises:
        ValueError: (A, C) not detectable, or a unit-circle mode not excited by Γ W Γᵀ.

    Example:
        >>> K, P = kalman_gain(StateSpace([[0.9]], [[1.0]], [[1.0]]), W=0.1, Rn=0.01)
    """
    A, C = sys.A, sys.C
    n_x, n_y = sys.n_x, sys.n_y
    if Gamma is None:
        Gamma = jnp.eye(n_x)
    else:
        gc = concrete(Gamma)
        if gc is not None:
            Gamma = jnp.asarray(as_matrix(gc[0], "Gamma"))
        Gamma = jnp.asarray(Gamma, dtype=float)
        if Gamma.ndim != 2 or Gamma.shape[0] != n_x:
            raise ValueError(f"Gamma must be (n_x={n_x}, n_w), got shape {Gamma.shape}")
    Wm = weight(W, Gamma.shape[1], "W")
    Rm = weight(Rn, n_y, "Rn", definite=True)
    Qm = Gamma @ Wm @ Gamma.T
    hint = ("A Kalman filter needs (A, C) detectable and every integrating / unit-circle mode "
            "driven by the noise Γ W Γᵀ (for incremental models: a positive input-noise "
            "covariance Qu).")
    msgs = ("the mode λ = {lam:.6g} (|λ| = {mod:.6g} ≥ 1) of A is not observable from C, so "
            "(A, C) is not detectable",
            "the mode λ = {lam:.6g} on the unit circle of A is not excited by the state noise Γ W Γᵀ")
    P = dare(A.T, C.T, Qm, Rm, _names=("Aᵀ", "Cᵀ", "Γ W Γᵀ"), _hint=hint, _msgs=msgs)
    S = C @ P @ C.T + Rm
    K = jnp.linalg.solve(0.5 * (S + S.T), C @ P).T
    return K, P


def incremental_kalman_gain(model: StateSpace, noise: Noise, Gamma_bar=None, *,
                            return_covariance: bool = False):
    """Kalman gain of (2.63) for the augmented incremental model (2.58)-(2.59).

    The augmented model is :func:`~jilmpc.systems.incremental` ``(model)`` with state
    [x̄(t); u(t−1)], noise input Γ = blkdiag(Γ̄, I_{n_u}) and covariance
    W = blkdiag(Q_x, Q_u) of (2.57); R_n is the measurement-noise covariance.

    Args:
        model: the (non-augmented) model x̄(t+1) = Ā x̄ + B̄ u, y = C̄ x̄.
        noise: :class:`Noise` with Qx (n_w̄ = Γ̄'s columns, default n_x), Qu (n_u) and Rn (n_y, > 0).
        Gamma_bar: (n_x, n_w̄) state-noise input Γ̄ of (2.56); ``None`` means I.
        return_covariance: also return the prior covariance P.

    Returns:
        K: (n_x + n_u, n_y), or (K, P) if ``return_covariance``.

    Example:
        >>> model = StateSpace([[0.9]], [[0.1]], [[1.0]])
        >>> K = incremental_kalman_gain(model, Noise(Qx=0.1, Qu=1e-4, Rn=1e-4))   # (2.66)
        >>> K.shape
        (2, 1)
    """
    if not isinstance(noise, Noise):
        raise TypeError(f"noise must be a jilmpc.Noise, got {type(noise).__name__}")
    n_x, n_u = model.n_x, model.n_u
    if Gamma_bar is None:
        Gb = jnp.eye(n_x)
    else:
        gc = concrete(Gamma_bar)
        Gb = jnp.asarray(as_matrix(gc[0], "Gamma_bar")) if gc is not None else jnp.asarray(Gamma_bar)
        if Gb.ndim != 2 or Gb.shape[0] != n_x:
            raise ValueError(f"Gamma_bar must be (n_x={n_x}, n_w), got shape {Gb.shape}")
    n_w = Gb.shape[1]
    Qx, Qu, Rn = noise.resolve(n_w, n_u, model.n_y, definite_Rn=True)
    aug = incremental(model)
    Gamma = jnp.block([[Gb, jnp.zeros((n_x, n_u))], [jnp.zeros((n_u, n_w)), jnp.eye(n_u)]])
    W = jnp.block([[Qx, jnp.zeros((n_w, n_u))], [jnp.zeros((n_u, n_w)), Qu]])
    K, P = kalman_gain(aug, W, Rn, Gamma)
    return (K, P) if return_covariance else K
