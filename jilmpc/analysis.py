"""Convergence analysis: batch-to-batch error maps, Φ (2.55), converged errors e*
(1.17, 3.26, 4.68), noise floor (5.60) and error-norm metrics.

Sections are kept in chapter order; each function gives its equation number.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# --- Chapter 1: lifted ILC error maps ---------------------------------------

# --- Chapters 2 and 3: ILMPC convergence matrix and converged error ---------

# --- Chapter 4: point-to-point converged error ------------------------------


def ptp_points(points, n_y: int, N: int):
    """Split ``points=[[(t, value), …] per output]`` into ψ^i and r̃ (4.1)–(4.5).

    Args:
        points: one list per output of (time, value) pairs, 1 ≤ time ≤ N; a SISO
            reference may be given as a flat list of pairs.
        n_y, N: outputs and batch length.

    Returns:
        ``(times, rows, r_tilde)``: times[i] = sorted ψ^i (lists of ints, the
        ``times`` of :func:`jilmpc.lifted.extraction_matrix`); rows = 0-based lifted
        indices of the points in lifted (time-major) order, (n_pts,) int array;
        r_tilde = the reference values in that order, (n_pts,) float64.

    Example:
        >>> ptp_points([[(2, 1.0), (4, 2.0)], [(2, 3.0)]], n_y=2, N=5)[1]
        array([2, 3, 6])
    """
    if isinstance(points, (str, bytes)) or not hasattr(points, "__len__"):
        raise TypeError("points must be a list with one list of (t, value) pairs per output")
    points = list(points)
    if n_y == 1 and points and np.ndim(points[0]) == 1:
        points = [points]  # SISO: a flat list of (t, value) pairs
    if len(points) != n_y:
        raise ValueError(f"points must have one list of (t, value) pairs per output: expected "
                         f"{n_y}, got {len(points)}")
    times, entries = [], []
    for i, pts in enumerate(points):
        pairs = sorted((int(t), float(v)) for t, v in pts)
        for t, v in pairs:
            if not 1 <= t <= N:
                raise ValueError(f"points[{i}] has time {t} outside 1..N = 1..{N}")
            if not np.isfinite(v):
                raise ValueError(f"points[{i}] has a non-finite value at t = {t}")
        ts = [t for t, _ in pairs]
        if len(set(ts)) != len(ts):
            raise ValueError(f"points[{i}] lists a time twice; give each reference time once")
        times.append(ts)
        entries += [((t - 1) * n_y + i, v) for t, v in pairs]
    if not entries:
        raise ValueError("points holds no reference point; give at least one (t, value)")
    entries.sort()
    rows = np.array([r for r, _ in entries], dtype=int)
    return times, rows, np.array([v for _, v in entries])


def _lifted_weight(W, n_u: int, N: int, name: str) -> np.ndarray:
    """Per-step weight (scalar, (n_u,), (n_u, n_u)) → kron(I_N, W); or a full (N n_u)² matrix."""
    from ._checks import as_weight

    arr = np.asarray(W, dtype=np.float64)
    if arr.ndim == 2 and arr.shape == (N * n_u, N * n_u) and N > 1:
        return as_weight(arr, N * n_u, name)
    return np.kron(np.eye(N), as_weight(arr, n_u, name))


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
        >>> ptp_converged_error(sys, sys, [[(5, 1.0), (10, 0.0)]], N=10)   # S = R = 0
        Array([0., 0.], dtype=float64)
    """
    from ._checks import as_matrix, as_weight
    from .lifted import lifted

    if plant.n_u != model.n_u or plant.n_y != model.n_y:
        raise ValueError(f"plant and model must have the same inputs/outputs: plant "
                         f"({plant.n_u}, {plant.n_y}), model ({model.n_u}, {model.n_y})")
    n_u, n_y = model.n_u, model.n_y
    _, rows, r_tilde = ptp_points(points, n_y, N)
    Qm = as_weight(Q, rows.shape[0], "Q")
    Sm = _lifted_weight(S, n_u, N, "S")
    Rm = _lifted_weight(R, n_u, N, "R")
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

# --- Chapter 5: noise floor -------------------------------------------------


def output_covariance(A, C, Gamma, Qw, Rv, N: int) -> jax.Array:
    """Output covariance R_y(t), t = 1..N, of (5.60) for x(0) = 0.

    R_y(t) = Σ_{i=0}^{t-1} C A^i Γ Q Γᵀ (Aᵀ)^i Cᵀ + R. A (n, n), C (q, n), Γ (n, n_w),
    Qw (n_w, n_w) state noise, Rv (q, q) measurement noise (scalars/vectors accepted).
    Returns (N, q, q).
    """
    from ._checks import as_matrix, as_positive_int, as_weight

    A = as_matrix(A, "A")
    C = as_matrix(C, "C")
    Gamma = as_matrix(Gamma, "Gamma")
    N = as_positive_int(N, "N")
    if A.shape[0] != A.shape[1] or C.shape[1] != A.shape[0] or Gamma.shape[0] != A.shape[0]:
        raise ValueError("output_covariance: A must be (n, n), C (q, n), Gamma (n, n_w)")
    Qw = jnp.asarray(as_weight(Qw, Gamma.shape[1], "Qw"))
    Rv = jnp.asarray(as_weight(Rv, C.shape[0], "Rv"))
    A, C, Gamma = jnp.asarray(A), jnp.asarray(C), jnp.asarray(Gamma)
    W = Gamma @ Qw @ Gamma.T

    def step(X, _):
        X = A @ X @ A.T + W
        return X, C @ X @ C.T + Rv

    _, Ry = jax.lax.scan(step, jnp.zeros_like(A), None, length=N)
    return Ry


def noise_floor(A, C, Gamma, Qw, Rv, N: int) -> jax.Array:
    """Lower bound of the error norm (5.60): √E[yᵀy] = √trace(diag{R_y(1..N)}).

    The part of ‖r_k − ỹ_k‖ no controller can remove (state and measurement noise).
    Example 1 of Ch. 5 (A, C of (5.58), Γ = [1, 1]ᵀ, Q = 0.01, R = 1.5, N = 500)
    gives 27.41 (the thesis prints 27.49).

    >>> float(noise_floor([[0.5]], [[1.0]], [[0.0]], 0.0, 1.0, 4))
    2.0
    """
    Ry = output_covariance(A, C, Gamma, Qw, Rv, N)
    return jnp.sqrt(jnp.sum(jnp.trace(Ry, axis1=1, axis2=2)))
