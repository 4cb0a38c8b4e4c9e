"""ILMPC convergence: the batch map Φ (2.55), the converged error e* (3.26) / (3.29),
and the point-to-point converged error ẽ* (4.61)–(4.68).

Design-time analysis of a built ``jl.ILMPC`` (NumPy) and a pure-JAX lifted form of
(4.68) that can be differentiated.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._misc import as_matrix, as_weight, lifted_weight
from ..controllers.ilmpc import KalmanObserver
from ..lifted import lifted, parse_points
from ..systems import StateSpace

__all__ = [
    "ilmpc_batch_map",
    "ilmpc_converged_error",
    "converged_error_scalar",
    "ptp_converged_error_lifted",
    "ptp_converged_error",
]

# --- Chapters 2 and 3: ILMPC convergence matrix and converged error ---------


def _plant_lifted_np(plant_sys, N):
    """Lifted original-input plant matrix (N n_y, N n_u): y = G_p u (zero initial state).
    ``plant_sys`` may also be that matrix itself (e.g. a linearisation of a nonlinear plant)."""
    if isinstance(plant_sys, (np.ndarray, jax.Array)) and np.ndim(plant_sys) == 2:
        return np.asarray(plant_sys, dtype=float)
    if hasattr(plant_sys, "A") and hasattr(plant_sys, "B") and hasattr(plant_sys, "C"):
        sys = plant_sys if isinstance(plant_sys, StateSpace) else StateSpace(
            np.asarray(plant_sys.A), np.asarray(plant_sys.B), np.asarray(plant_sys.C))
        return np.asarray(lifted(sys, N)[0])
    raise TypeError("plant must be a jl.StateSpace or a plant with A, B, C (e.g. jl.LinearPlant)")


def ilmpc_batch_map(ctrl, plant) -> np.ndarray:
    """Φ of (2.55): e_k = Φ e_{k−1} for the unconstrained ILMPC on a linear plant.

    Follows (2.44)–(2.55) with the controller's own per-step gains (shrinking horizons
    (2.25) give a different learning gain H_t at every t): the law is
    Δu_k(t) = H^e_t e^p_{k−1}(t+1) + H^x_t Δx̂_k(t|t) + H^u_t Δu_k(t−1), the filter (2.44)
    Δx̂(t|t) = Σ A_K^i B_K Δδu(t−1−i) + Σ A_K^i K Δy(t−i), A_K = A − KCA, B_K = B − KCB,
    and Δy_k = G_p Δu_k (identical initial conditions, no noise). Lifting gives
    Δu_k = M e_{k−1} and Φ = I − G_p M, the same matrix as (2.55).

    Args:
        ctrl: ``jl.ILMPC`` with observer "kalman", no constraints and R = S = 0 (the law
            must depend on the previous batch only through e_{k−1}: Ch. 2's weights Q, W,
            plus P on Δu).
        plant: ``jl.StateSpace`` (or anything with A, B, C) of the true plant, or its
            lifted matrix (N n_y, N n_u).

    Returns:
        Φ (N n_y, N n_y) as NumPy.

    Example:
        >>> plant = jl.StateSpace([[0.9]], [[1.0]], [[1.0]])
        >>> model = jl.StateSpace([[0.85]], [[1.1]], [[1.0]])          # mismatched
        >>> ctrl = jl.ILMPC(model, reference=np.ones((5, 1)), p=5, m=5, Q=1.0, W=0.1,
        ...                 noise=jl.Noise(Qx=0.1, Qu=1e-4, Rn=1e-4))
        >>> Phi = ilmpc_batch_map(ctrl, plant)
        >>> Phi.shape, bool(jl.analysis.spectral_radius(Phi) < 1)     # e_k → 0
        ((5, 5), True)
    """
    if ctrl.constrained:
        raise ValueError("Φ (2.55) is for the unconstrained ILMPC: build the controller without bounds")
    if not isinstance(ctrl.observer, KalmanObserver):
        raise ValueError("Φ (2.55) is derived for the Kalman filter (2.34); observer must be 'kalman'")
    if np.any(np.asarray(ctrl.R)) or np.any(np.asarray(ctrl.S)):
        raise ValueError("with R or S nonzero the batch map depends on u_{k−1}, not only e_{k−1}: "
                         "use converged_error (3.26) instead")
    N, nu, ny, nx, p0 = ctrl.N, ctrl.n_u, ctrl.n_y, ctrl.n_x, ctrl.p
    runner = ctrl.prepare()
    g = {k: np.asarray(v) for k, v in runner.gains.items()}
    A, B, C, K = (np.asarray(a) for a in (ctrl.A, ctrl.B, ctrl.C, ctrl.K))
    AK, BK = A - K @ C @ A, B - K @ C @ B
    Gp = _plant_lifted_np(plant, N)
    if Gp.shape != (N * ny, N * nu):
        raise ValueError(f"plant lifted matrix {Gp.shape} does not fit the controller ({N * ny}, {N * nu})")
    Ge = np.zeros((N * nu, N * ny))
    Gx = np.zeros((N * nu, N * nx))
    Gu = np.zeros((N * nu, N * nu))
    for t in range(N):
        for j in range(p0):
            if t + j < N:
                Ge[t * nu:(t + 1) * nu, (t + j) * ny:(t + j + 1) * ny] = g["e"][t][:, j * ny:(j + 1) * ny]
        Gx[t * nu:(t + 1) * nu, t * nx:(t + 1) * nx] = g["x"][t]
        if t:
            Gu[t * nu:(t + 1) * nu, (t - 1) * nu:t * nu] = g["du"][t]
    # Δx̂(t|t), t = 0..N−1, from Δδu(0..t−1) and Δy(1..t)   (2.45)
    pw = [np.linalg.matrix_power(AK, i) for i in range(N)]
    Mxu = np.zeros((N * nx, N * nu))
    Mxy = np.zeros((N * nx, N * ny))
    for t in range(N):
        for tau in range(t):
            Mxu[t * nx:(t + 1) * nx, tau * nu:(tau + 1) * nu] = pw[t - 1 - tau] @ BK
        for s in range(1, t + 1):
            Mxy[t * nx:(t + 1) * nx, (s - 1) * ny:s * ny] = pw[t - s] @ K
    D = np.eye(N * nu) - np.eye(N * nu, k=-nu)  # Δδu = D Δu
    M = np.linalg.solve(np.eye(N * nu) - Gx @ (Mxu @ D + Mxy @ Gp) - Gu, Ge)
    return np.eye(N * ny) - Gp @ M


def ilmpc_converged_error(ctrl, plant, r=None, *, free=None) -> np.ndarray:
    """Converged error e* of (3.26) for the ILMPC with t = 0, m = p = N.

    e* = {I − G_p I_L (I − H_1 + H_2 G_p I_L)⁻¹ H_2}(r − y_free), with
    ℋ = I_Lᵀ Gᵀ Q G I_L + I_Lᵀ R I_L + S (3.18) (S on u, Ch. 4's; Ch. 3's S on Δu — P
    here — does not change e*), H_1 = I − ℋ⁻¹(I_Lᵀ R I_L + S), H_2 = ℋ⁻¹ I_Lᵀ Gᵀ Q (3.22),
    G the model's incremental lifted matrix (N, N), G_p I_L the plant's lifted matrix.
    Q is masked to the reference points for a PTP controller. ``free`` (N, n_y) is the
    plant's zero-input output y_free(1..N) (initial state, repetitive disturbance).
    ``plant`` is a ``jl.StateSpace`` or the plant's lifted matrix G_p I_L (N n_y, N n_u)
    (e.g. the Jacobian of a nonlinear plant's batch response).

    Returns:
        e* (N, n_y) (NumPy); converged error for t = 1..N.

    Example:
        >>> plant = jl.StateSpace([[0.9]], [[1.0]], [[1.0]])
        >>> model = jl.StateSpace([[0.85]], [[1.1]], [[1.0]])          # mismatched
        >>> ctrl = jl.ILMPC(model, reference=np.ones((5, 1)), p=5, m=5, Q=1.0,
        ...                 noise=jl.Noise(Qx=0.1, Qu=1e-4, Rn=1e-4))
        >>> e_star = ilmpc_converged_error(ctrl, plant)
        >>> e_star.shape, bool(np.all(np.abs(e_star) < 1e-9))   # 0 when R = 0 (Theorem 3.2)
        ((5, 1), True)
    """
    N, nu, ny = ctrl.N, ctrl.n_u, ctrl.n_y
    G = np.asarray(lifted(StateSpace(np.asarray(ctrl.A), np.asarray(ctrl.B), np.asarray(ctrl.C)), N)[0])
    GpIL = _plant_lifted_np(plant, N)
    IL = np.eye(N * nu) - np.eye(N * nu, k=-nu)
    z = np.asarray(ctrl.mask).reshape(-1)
    Qb = np.kron(np.eye(N), np.asarray(ctrl.Q)) * z[:, None] * z[None, :]
    Rb = np.kron(np.eye(N), np.asarray(ctrl.R))
    Sb = np.kron(np.eye(N), np.asarray(ctrl.S))
    GL = G @ IL
    Hc = GL.T @ Qb @ GL + IL.T @ Rb @ IL + Sb
    H1 = np.eye(N * nu) - np.linalg.solve(Hc, IL.T @ Rb @ IL + Sb)
    H2 = np.linalg.solve(Hc, GL.T @ Qb)
    rr = np.asarray(ctrl.reference if r is None else r, dtype=float).reshape(-1)
    if free is not None:
        rr = rr - np.asarray(free, dtype=float).reshape(-1)
    u_inf = np.linalg.solve(np.eye(N * nu) - H1 + H2 @ GpIL, H2 @ rr)
    return (z * (rr - GpIL @ u_inf)).reshape(N, ny)


def converged_error_scalar(G, Gp, Q, R, r):
    """(3.29): e* = (1 − G G_p Q / (G G_p Q + R)) r for N = 1, SISO (G model, G_p plant).

    Example:
        >>> converged_error_scalar(G=1.0, Gp=2.0, Q=1.0, R=0.0, r=1.0)     # R = 0: no error
        0.0
        >>> round(converged_error_scalar(G=1.0, Gp=2.0, Q=1.0, R=2.0, r=1.0), 6)   # 1 − 2/4
        0.5
    """
    return (1.0 - G * Gp * Q / (G * Gp * Q + R)) * r


# --- Chapter 4: point-to-point converged error ------------------------------


def ptp_converged_error_lifted(Gp, Gm, rows, r_tilde, Q, S, R, *, free=None, u_prev=None,
                               n_u: int = 1, return_input: bool = False):
    """Converged point error ẽ* of the PTP ILMPC in lifted form (4.61)–(4.68). Pure JAX.

    With full horizons (p = m = N at t = 0) and inactive constraints the batch-wise
    fixed point u∞ of (4.61) solves the stationarity of (4.20) at Δu = 0:

        (G̃_mᵀ Q̃ G̃_p + S + I_Lᵀ R I_L) u∞ = G̃_mᵀ Q̃ (r̃ − c̃) + I_Lᵀ R I_a u(−1),
        ẽ* = r̃ − c̃ − G̃_p u∞,

    where G̃ = Z G are the extracted rows of the lifted maps from the *absolute*
    input u = [u(0); …; u(N−1)] to y (G_p plant, G_m model; the thesis's G̃ I_L),
    c̃ = Z F_p x_p(0) the plant's free response and u(−1) the input held before the
    batch. With c̃ = 0 and u(−1) = 0 this is exactly (4.68). P and E drop out (Δu = 0
    and no active constraint at the fixed point). When S + I_LᵀRI_L is singular (e.g.
    S = R = 0) the matrix is rank-deficient and the thesis's inverse in (4.67) does not
    exist; every fixed point then has the same ẽ* and the minimum-norm u∞ is returned.

    Args:
        Gp, Gm: (N n_y, N n_u) lifted plant and model matrices (u → y).
        rows: (n_pts,) static 0-based lifted row indices of the reference points.
        r_tilde: (n_pts,) reference values; Q: (n_pts, n_pts) Q̃.
        S, R: (N n_u, N n_u) lifted weights on u and δu.
        free: (N n_y,) plant free response F_p x_p(0), or None (zero).
        u_prev: (n_u,) u(−1), or None (zero).
        n_u: inputs per step (static).
        return_input: also return u∞.

    Returns:
        ẽ* (n_pts,), or (ẽ*, u∞ (N n_u,)).

    Example:
        >>> Gp = jl.lifted(jl.StateSpace([[0.9]], [[1.0]], [[1.0]]), 4)[0]
        >>> Gm = jl.lifted(jl.StateSpace([[0.8]], [[1.2]], [[1.0]]), 4)[0]     # mismatched model
        >>> e = ptp_converged_error_lifted(Gp, Gm, [1, 3], jnp.array([1.0, 0.5]), jnp.eye(2),
        ...                                jnp.zeros((4, 4)), jnp.zeros((4, 4)))
        >>> e.shape, bool(jnp.all(jnp.abs(e) < 1e-9))                   # S = R = 0: ẽ* = 0
        ((2,), True)
        >>> e = ptp_converged_error_lifted(Gp, Gm, [1, 3], jnp.array([1.0, 0.5]), jnp.eye(2),
        ...                                jnp.eye(4), jnp.zeros((4, 4)))
        >>> bool(jnp.all(jnp.abs(e) > 1e-3))                            # a weight S on u: ẽ* ≠ 0
        True
    """
    rows = np.asarray(rows, dtype=int)
    Gpt, Gmt = Gp[rows], Gm[rows]
    NU = Gp.shape[1]
    N = NU // n_u
    IL = jnp.kron(jnp.eye(N) - jnp.eye(N, k=-1), jnp.eye(n_u))
    c = jnp.zeros(rows.shape[0]) if free is None else jnp.asarray(free)[rows]
    rhs = Gmt.T @ Q @ (r_tilde - c)
    if u_prev is not None:
        rhs = rhs + IL.T @ R[:, :n_u] @ jnp.asarray(u_prev)
    M = Gmt.T @ Q @ Gpt + S + IL.T @ R @ IL
    # With S = R = 0 (Theorem 4.3) M has rank n_pts only: the fixed points form an affine
    # set with the same point error; the minimum-norm one is taken (pinv, SVD).
    u_inf = jnp.linalg.pinv(M) @ rhs
    e = r_tilde - c - Gpt @ u_inf
    return (e, u_inf) if return_input else e


def ptp_converged_error(plant, model, points, *, N: int, Q=1.0, S=0.0, R=0.0, x0=None,
                        u_prev=None, return_input: bool = False):
    """Converged error ẽ* at the reference points of the PTP ILMPC (4.68), Theorem 4.4.

    Assumes full horizons (p0 = m0 = N), no noise, no disturbance and inactive
    constraints (A1–A3), the setting of Section 4.3.2. P and E do not enter.
    By Theorem 4.3, ẽ* = 0 when S = R = 0 (and the extracted plant/model product
    is invertible, i.e. the points are reachable).

    Args:
        plant, model: discrete :class:`jilmpc.StateSpace` systems (2.1) with inputs u
            (not the incremental form; the PTP ILMPC augments the model itself).
        points: ``[[(t, value), …] per output]`` as for ``jl.ILMPC(points=…)``.
        N: batch length.
        Q: Q̃ on the point errors: scalar, (n_pts,) or (n_pts, n_pts), in lifted order.
        S, R: weights on u and δu per time step (scalar, (n_u,), (n_u, n_u)) or as full
            (N n_u, N n_u) lifted matrices.
        x0: plant initial state (n_x,) (default zero, as in the thesis).
        u_prev: input u(−1) held before the batch (default zero).
        return_input: also return the converged input trajectory u∞ (N, n_u).

    Returns:
        ẽ* (n_pts,) ordered as the lifted rows (time-major, outputs within a time),
        or (ẽ*, u∞).

    Example:
        >>> sys = jl.StateSpace([[0.9]], [[1.0]], [[1.0]])
        >>> e = ptp_converged_error(sys, sys, [[(5, 1.0), (10, 0.0)]], N=10)   # S = R = 0
        >>> e.shape, bool(np.all(np.abs(e) < 1e-12))
        ((2,), True)
    """
    if plant.n_u != model.n_u or plant.n_y != model.n_y:
        raise ValueError(f"plant and model must have the same inputs/outputs: plant "
                         f"({plant.n_u}, {plant.n_y}), model ({model.n_u}, {model.n_y})")
    n_u, n_y = model.n_u, model.n_y
    rp = parse_points(points, n_y, N)
    rows, r_tilde = rp.rows, rp.r_tilde
    Qm = as_weight(Q, rows.shape[0], "Q")
    Sm = lifted_weight(S, n_u, N, "S")
    Rm = lifted_weight(R, n_u, N, "R")
    Gp, Fp = lifted(plant, N)
    Gm, _ = lifted(model, N)
    free = None if x0 is None else Fp @ jnp.asarray(as_matrix(x0, "x0", shape=(plant.n_x,), ndim=1))
    up = None if u_prev is None else jnp.asarray(as_matrix(u_prev, "u_prev", shape=(n_u,), ndim=1))
    out = ptp_converged_error_lifted(Gp, Gm, rows, jnp.asarray(r_tilde), jnp.asarray(Qm),
                                     jnp.asarray(Sm), jnp.asarray(Rm), free=free, u_prev=up,
                                     n_u=n_u, return_input=return_input)
    if return_input:
        return out[0], out[1].reshape(N, n_u)
    return out
