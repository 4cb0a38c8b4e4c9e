"""Chapter 5: stochastic ILC for batch-varying reference trajectories (BVRT).

Pieces, each a pure function (``init``/``update`` pairs where there is state),
``jit``- and ``vmap``-able, so a Monte-Carlo run is a ``vmap`` over noise keys of
a ``lax.scan`` over batches:

* lifted Markov matrices from Markov parameters (5.3) and the input Toeplitz
  matrices U_k (5.14) / Ū_k (5.47);
* iterative learning identification of the Markov parameters (5.15)-(5.21) with
  the SVD pseudo-inverse U_k^†;
* the ILC laws for BVRT: deterministic (5.26) and Q-ILC (5.28); the convergence
  test of Theorem 5.1 (G_p H_k = I);
* approach 1: the batch-domain Kalman filter (5.39)-(5.42);
* approach 2: OKID learned iteratively (5.43)-(5.48), recovery of the system and
  observer-gain Markov parameters (5.51)-(5.52), ERA for (A, B, C), the steady-
  state Kalman gain from the observer Markov parameters, and the time-domain
  filtered output (5.53)-(5.56) for the law (5.57);
* :func:`simulate_bvrt`: the three approaches on a lifted linear stochastic plant
  (5.32), one realisation (``vmap`` it over keys).

Shapes: q = n_y outputs, m = n_u inputs, N samples per batch. Signals are
time-major: u (N, m) holds u(0..N-1), y (N+1, q) holds y(0..N) (or (N, q) for
y(1..N) where stated); lifted vectors are their ``ravel()``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jax import lax

from ._misc import as_matrix, as_positive_int, as_weight

__all__ = [
    "ILIState", "ili_init", "ili_update", "ili_markov", "RLSState", "rls_init", "rls_update",
    "lifted_from_markov", "input_toeplitz", "markov_of",
    "learning_gain", "ilc_update", "convergence_residual",
    "BatchKFState", "bkf_init", "bkf_predict", "bkf_correct", "bkf_gains",
    "OKIDState", "okid_init", "okid_update", "observer_to_system", "era",
    "okid_kalman_gain", "filtered_output", "filter_matrices",
    "BVRTPlant", "simulate_bvrt", "reference_ch5", "after",
]


# --------------------------------------------------------------------------- LAPACK ordering


def after(x, dep):
    """``x`` (any pytree), made to depend on ``dep``; numerically ``x`` exactly.

    Why: jaxlib 0.10's CPU LAPACK kernels (potrf, syevd, gesdd, getrf, trsm, …) split a
    vmapped batch over XLA's intra-op thread pool and block until the pieces are done.
    XLA's CPU runtime runs independent operations concurrently on the same pool, so
    when as many batched LAPACK calls as the pool has threads are ready at once, every
    pool thread waits for work queued behind it and the program hangs (seen in the
    Ch. 5 Monte-Carlo runs). Chaining every LAPACK call in a scan body through
    ``after`` leaves at most one of them running, which cannot deadlock. The
    dependency is ``x + 0·s`` with s a finite scalar taken from ``dep`` (a NaN or inf
    in ``dep`` is replaced by 0, so it does not leak into ``x``); XLA does not fold
    ``0·s`` for floats, so the dependency survives compilation. Integer leaves of ``x``
    are returned untied.
    """
    leaves = [jnp.ravel(a)[:1] for a in jax.tree.leaves(dep)]
    s = jnp.sum(jnp.concatenate(leaves)) if leaves else jnp.zeros(())
    s = jnp.where(jnp.isfinite(s), s, 0.0)

    def tie(a):
        a = jnp.asarray(a)
        return a + (0.0 * s).astype(a.dtype) if jnp.issubdtype(a.dtype, jnp.inexact) else a

    return jax.tree.map(tie, x)


# --------------------------------------------------------------------------- lifted helpers


def markov_of(A, B, C, L: int) -> jax.Array:
    """Markov parameters C A^i B, i = 0..L-1, as (L, q, m) (5.13)."""
    A, B, C = jnp.asarray(A), jnp.asarray(B), jnp.asarray(C)

    def step(X, _):
        return A @ X, C @ X

    _, g = lax.scan(step, B, None, length=L)
    return g


def lifted_from_markov(g: jax.Array, N: int) -> jax.Array:
    """Lower block-Toeplitz lifted matrix (5.3) from Markov parameters g (L, q, m).

    Block (i, j) = g[i - j] for 0 ≤ i - j < L, else 0. Returns (N q, N m).

    >>> G = lifted_from_markov(jnp.ones((3, 1, 1)), 4)   # doctest: +SKIP
    """
    L, q, m = g.shape
    gz = jnp.concatenate([g, jnp.zeros((max(N - L, 0), q, m), g.dtype)], axis=0)[:N]
    idx = jnp.arange(N)[:, None] - jnp.arange(N)[None, :]
    blocks = jnp.where((idx >= 0)[:, :, None, None], gz[jnp.clip(idx, 0, N - 1)], 0.0)
    return blocks.transpose(0, 2, 1, 3).reshape(N * q, N * m)


def input_toeplitz(u: jax.Array, p: int) -> jax.Array:
    """Upper block-Toeplitz data matrix U_k of (5.14) with p block rows (p = N: square).

    u: (N, m) = u(0..N-1). Block row i, column j is u(j - i) for j ≥ i, else 0;
    returns (m p, N), so that Y_k = g U_k with Y_k = [y(1) … y(N)] (q, N) and
    g = [CB, CAB, …] (q, m p). With ū = [u; y] this is Ū_k of (5.47).
    """
    N, m = u.shape
    idx = jnp.arange(N)[None, :] - jnp.arange(p)[:, None]        # (p, N): j - i
    blocks = jnp.where((idx >= 0)[:, :, None], u[jnp.clip(idx, 0, N - 1)], 0.0)  # (p, N, m)
    return blocks.transpose(0, 2, 1).reshape(p * m, N)


def _row_to_markov(g_row: jax.Array, m: int) -> jax.Array:
    q, pm = g_row.shape
    return g_row.reshape(q, pm // m, m).transpose(1, 0, 2)


# --------------------------------------------------------------------------- (5.15)-(5.21)


class ILIState(eqx.Module):
    """Iterative learning identification state: g (q, m p) = [g_0 … g_{p-1}] of (5.13)."""

    g: jax.Array


def ili_init(n_y: int, n_u: int, p: int, g0=None) -> ILIState:
    """Start (5.21) from ``g0`` (p, q, m) Markov parameters, or zeros."""
    n_y, n_u, p = (as_positive_int(v, n) for v, n in ((n_y, "n_y"), (n_u, "n_u"), (p, "p")))
    if g0 is None:
        return ILIState(jnp.zeros((n_y, n_u * p)))
    g0 = jnp.asarray(g0, dtype=jnp.float64)
    if g0.shape != (p, n_y, n_u):
        raise ValueError(f"g0 must have shape {(p, n_y, n_u)}, got {g0.shape}")
    return ILIState(g0.transpose(1, 0, 2).reshape(n_y, p * n_u))


def _pinv(U: jax.Array, rtol) -> jax.Array:
    # SVD pseudo-inverse (numpy/jax convention: singular values ≤ rtol·σ_max dropped).
    return jnp.linalg.pinv(U, rtol=rtol)


def _right_solve(resid: jax.Array, U: jax.Array, method: str, rtol) -> jax.Array:
    """resid @ U^† for a wide data matrix U (rows = regressors).

    "svd": SVD pseudo-inverse; "gram": U^† = Uᵀ(UUᵀ)^† from the eigendecomposition of
    the Gram matrix (same truncation rule on σ² = eigenvalues, relative tolerance
    rtol² with default (1e-7)²), handles rank deficiency; "chol": Uᵀ(UUᵀ)⁻¹ by Cholesky
    (U of full row rank). The Gram forms cost O(N r²) instead of an SVD of U.
    """
    if method == "svd":
        return resid @ _pinv(U, rtol)
    Gm = U @ U.T
    b = U @ resid.T
    if method == "chol":
        return jsl.cho_solve(jsl.cho_factor(Gm, lower=True), b).T
    if method == "gram":
        w, V = jnp.linalg.eigh(Gm)
        tol = (1e-7 if rtol is None else rtol) ** 2 * w[-1]
        wi = jnp.where(w > tol, 1.0 / jnp.where(w > tol, w, 1.0), 0.0)
        return (V @ (wi[:, None] * (V.T @ b))).T
    raise ValueError(f"method must be 'svd', 'gram' or 'chol', got {method!r}")


def ili_update(state: ILIState, u: jax.Array, y: jax.Array, *, rtol=None, method: str = "svd") -> ILIState:
    """One batch of iterative learning identification (5.21).

    g_{k+1} = g_k + (Y_k − g_k U_k) U_k^†, with U_k^† the SVD pseudo-inverse.

    u: (N, m) inputs u(0..N-1); y: (N, q) outputs y(1..N). ``rtol``: singular
    values below rtol·σ_max are dropped (None: jax's default, ~N·eps).
    With p = N and u(0) ≠ 0 one noiseless batch gives the exact g_p.
    ``method``: "svd" (U_k^† by SVD, any rank) or "chol" (U_k^† = U_kᵀ(U_kU_kᵀ)⁻¹ by a
    Cholesky factorisation of the (m p)² Gram matrix: the same matrix when U_k has
    full row rank, e.g. p ≤ N with u(0) nonsingular; several times faster for p ≪ N).
    Returns the new :class:`ILIState`.
    """
    if method not in ("svd", "chol", "gram"):
        raise ValueError(f"method must be 'svd', 'gram' or 'chol', got {method!r}")
    m = u.shape[1]
    p = state.g.shape[1] // m
    U = input_toeplitz(u, p)
    resid = y.T - state.g @ U
    return ILIState(state.g + _right_solve(resid, U, method, rtol))


class RLSState(eqx.Module):
    """Accumulated identification: estimate g (q, r) and information matrix S (r, r)."""

    g: jax.Array
    S: jax.Array


def rls_init(n_y: int, n_rows: int, *, prior: float = 0.0, g0=None) -> RLSState:
    """Start :func:`rls_update` with S_0 = prior·I and g_0 = ``g0`` (q, r) or zeros.

    ``prior`` = σ_v²/σ_g² is a ridge (Gaussian prior g ~ N(g0, σ_g² I) under output
    noise σ_v²); 0 makes the first batch exactly (5.21).
    """
    n_y, n_rows = as_positive_int(n_y, "n_y"), as_positive_int(n_rows, "n_rows")
    if not (np.isfinite(prior) and prior >= 0):
        raise ValueError(f"prior must be finite and >= 0, got {prior}")
    g = jnp.zeros((n_y, n_rows)) if g0 is None else jnp.asarray(g0, dtype=jnp.float64)
    if g.shape != (n_y, n_rows):
        raise ValueError(f"g0 must have shape {(n_y, n_rows)}, got {g.shape}")
    return RLSState(g, prior * jnp.eye(n_rows))


def rls_update(state: RLSState, U: jax.Array, Y: jax.Array, *, forget: float = 1.0, rtol=None) -> RLSState:
    """(5.15) with the accumulating gain H_k^M = U_kᵀ S_k^†, S_k = λ S_{k-1} + U_k U_kᵀ.

    g_k = g_{k-1} + (Y_k − g_{k-1}U_k) U_kᵀ S_k^† is the least-squares fit to all batches
    so far (recursive least squares, the Kalman filter of constant Markov parameters;
    λ = ``forget`` < 1 discounts old batches). With S_0 = 0 the first batch equals
    (5.21); (5.21) itself restarts from one batch every time, so with noisy Y_k its error
    never averages down. U: (r, N) data matrix (:func:`input_toeplitz`, or Ū_k of
    (5.47)); Y: (q, N). S^† by eigendecomposition, eigenvalues ≤ rtol²·max dropped
    (rtol default 1e-7), so rank-deficient early batches are handled.
    """
    S = forget * state.S + U @ U.T
    resid = Y - state.g @ U
    w, V = jnp.linalg.eigh(S)
    tol = (1e-7 if rtol is None else rtol) ** 2 * w[-1]
    wi = jnp.where(w > tol, 1.0 / jnp.where(w > tol, w, 1.0), 0.0)
    return RLSState(state.g + ((resid @ U.T) @ V) * wi[None, :] @ V.T, S)


def ili_markov(state: ILIState, n_u: int) -> jax.Array:
    """The identified Markov parameters as (p, q, m)."""
    return _row_to_markov(state.g, n_u)


# --------------------------------------------------------------------------- ILC laws


def learning_gain(G, Q=None, R=None) -> jax.Array:
    """Learning gain H of (5.26) (``Q = R = None``) or of Q-ILC (5.28).

    (5.26): H = (GᵀG)⁻¹Gᵀ (computed as the least-squares pseudo-inverse);
    (5.28): H = (GᵀQG + R)⁻¹GᵀQ, Q (Nq, Nq), R (Nm, Nm) as arrays.
    O(N³): for the online law use :func:`ilc_update`.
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
    """
    if R is None:
        if G.shape[0] == G.shape[1]:
            return u + jsl.solve_triangular(G, E, lower=True)
        return u + jnp.linalg.lstsq(G, E)[0]
    Rm = R * jnp.eye(G.shape[1]) if jnp.ndim(R) == 0 else R
    # the LU of GᵀG + R after whatever produced E (LAPACK calls in sequence, see after)
    return u + jnp.linalg.solve(after(G.T @ G + Rm, E), G.T @ E)


def convergence_residual(Gp, H) -> jax.Array:
    """‖I − G_p H_k‖₂ (Theorem 5.1: BVRT tracking converges for every Δr only if 0)."""
    Gp = jnp.asarray(Gp)
    return jnp.linalg.norm(jnp.eye(Gp.shape[0]) - Gp @ jnp.asarray(H), 2)


# --------------------------------------------------------------------------- approach 1


class BatchKFState(eqx.Module):
    """Batch-domain Kalman filter of (5.39)-(5.41): estimate Ê_k (N q,) and covariance P_k."""

    E: jax.Array
    P: jax.Array


def bkf_init(E_tilde: jax.Array, R) -> BatchKFState:
    """First batch: an uninformative prior (P⁻ → ∞) gives Ê_1 = Ẽ_1 and P_1 = R.

    R: scalar or (N q, N q) measurement-noise covariance of (5.34).
    """
    n = E_tilde.shape[0]
    Rm = R * jnp.eye(n) if jnp.ndim(R) == 0 else jnp.asarray(R)
    return BatchKFState(E_tilde, Rm)


def bkf_predict(state: BatchKFState, G: jax.Array, u: jax.Array, r_next: jax.Array, Q) -> BatchKFState:
    """Batch update (5.40): Ê⁻_{k+1} = −Ê_k + r_{k+2} − G_k u_k, P⁻_{k+1} = P_k + G_k Q G_kᵀ.

    u: u_k (N m,); r_next: r_{k+2} (N q,); Q: scalar or (N m, N m).
    """
    GQG = Q * (G @ G.T) if jnp.ndim(Q) == 0 else G @ Q @ G.T
    return BatchKFState(-state.E + r_next - G @ u, state.P + GQG)


def bkf_correct(pred: BatchKFState, E_tilde: jax.Array, R) -> BatchKFState:
    """Measurement update (5.41): K = P⁻(P⁻ + R)⁻¹, Ê = Ê⁻ + K(Ẽ − Ê⁻), P = (I − K)P⁻.

    Uses a Cholesky factorisation of P⁻ + R (symmetric positive definite).
    """
    n = pred.E.shape[0]
    Rm = R * jnp.eye(n) if jnp.ndim(R) == 0 else R
    S = pred.P + Rm
    cf = jsl.cho_factor(S, lower=True)
    # K = P S^{-1} (P, S symmetric) -> K^T = S^{-1} P
    Kt = jsl.cho_solve(cf, pred.P)
    E = pred.E + Kt.T @ (E_tilde - pred.E)
    P = pred.P - Kt.T @ pred.P
    return BatchKFState(E, 0.5 * (P + P.T))


def bkf_gains(G: jax.Array, Q, R, K: int) -> jax.Array:
    """Kalman gains K_1..K_K of (5.40)-(5.41) for a fixed model G, shared by realisations.

    The covariance recursion of the batch-domain filter does not depend on the data,
    only on G_k; when every realisation uses the same G (or a model known in advance)
    the O(N³) part is computed once here: K_1 = I (P⁻_1 → ∞, so P_1 = R), then
    P⁻_k = P_{k-1} + G Q Gᵀ, K_k = P⁻_k(P⁻_k + R)⁻¹, P_k = (I − K_k)P⁻_k.
    Returns (K, N q, N q).
    """
    n = G.shape[0]
    Rm = R * jnp.eye(n) if jnp.ndim(R) == 0 else R
    GQG = Q * (G @ G.T) if jnp.ndim(Q) == 0 else G @ Q @ G.T

    def step(P, _):
        Pm = P + GQG
        cf = jsl.cho_factor(Pm + Rm, lower=True)
        Kt = jsl.cho_solve(cf, Pm)
        P = Pm - Kt.T @ Pm
        return 0.5 * (P + P.T), Kt.T

    _, Ks = lax.scan(step, Rm, None, length=K - 1)
    return jnp.concatenate([jnp.eye(n)[None], Ks], axis=0)


# --------------------------------------------------------------------------- approach 2: OKID


class OKIDState(eqx.Module):
    """Observer Markov parameters ḡ (q, p (m + q)) = [CB̄, CĀB̄, …] of (5.46)."""

    gbar: jax.Array


def okid_init(n_y: int, n_u: int, p: int) -> OKIDState:
    """Start (5.48) from zeros; p observer Markov parameters."""
    n_y, n_u, p = (as_positive_int(v, n) for v, n in ((n_y, "n_y"), (n_u, "n_u"), (p, "p")))
    return OKIDState(jnp.zeros((n_y, p * (n_u + n_y))))


def okid_update(state: OKIDState, u: jax.Array, y: jax.Array, *, rtol=None, method: str = "svd") -> OKIDState:
    """Iterative OKID (5.48): ḡ_k = ḡ_{k-1} + (Y_k − ḡ_{k-1}Ū_k) Ū_k^†.

    u: (N, m) = u(0..N-1); y: (N+1, q) = y(0..N) (y(0) enters ū(0) = [u(0); y(0)]).
    ``method`` for Ū_k^†: "svd", "gram" or "chol" (see :func:`ili_update`); noise-free
    data make Ū_k rank deficient (ARX relations), so use "svd" or "gram" there.
    """
    N, m = u.shape
    q = y.shape[1]
    p = state.gbar.shape[1] // (m + q)
    ubar = jnp.concatenate([u, y[:N]], axis=1)
    U = input_toeplitz(ubar, p)
    resid = y[1:].T - state.gbar @ U
    return OKIDState(state.gbar + _right_solve(resid, U, method, rtol))


def observer_to_system(gbar: jax.Array, n_u: int, L: int):
    """System Markov parameters (5.51)-(5.52) and observer-gain Markov parameters.

    gbar: (q, p (m + q)). Returns ``g`` (L, q, m) with g_l = C A^l B from
    g_l = ḡ⁽¹⁾_l + Σ_{i<l} ḡ⁽²⁾_i g_{l-i-1}, and ``h`` (L, q, q) with h_l = C A^l M
    from h_l = −ḡ⁽²⁾_l + Σ_{i<l} ḡ⁽²⁾_i h_{l-i-1} (ḡ⁽²⁾_l = −C Ā^l M), both with
    ḡ_l = 0 for l ≥ p. L may exceed p.
    """
    q = gbar.shape[0]
    m = n_u
    p = gbar.shape[1] // (m + q)
    blocks = gbar.reshape(q, p, m + q).transpose(1, 0, 2)       # (p, q, m+q)
    pad = jnp.zeros((max(L - p, 0), q, m + q))
    blocks = jnp.concatenate([blocks, pad], axis=0)[:L]
    g1, g2 = blocks[:, :, :m], blocks[:, :, m:]
    g = jnp.zeros((L, q, m))
    h = jnp.zeros((L, q, q))

    def body(l, gh):
        g, h = gh
        i = jnp.arange(L)
        valid = (i < l)[:, None, None]
        # Σ_{i<l} ḡ2_i X_{l-1-i}
        Xg = g[jnp.clip(l - 1 - i, 0, L - 1)]
        Xh = h[jnp.clip(l - 1 - i, 0, L - 1)]
        sg = jnp.sum(jnp.where(valid, jnp.einsum("iab,ibc->iac", g2, Xg), 0.0), axis=0)
        sh = jnp.sum(jnp.where(valid, jnp.einsum("iab,ibc->iac", g2, Xh), 0.0), axis=0)
        return g.at[l].set(g1[l] + sg), h.at[l].set(-g2[l] + sh)

    g, h = lax.fori_loop(0, L, body, (g, h))
    return g, h


def era(g: jax.Array, n: int, alpha: int | None = None, beta: int | None = None):
    """Eigensystem realisation algorithm: (A, B, C) of order n from g (L, q, m), g_l = C A^l B.

    Hankel matrices H(0) = [g_{i+j}], H(1) = [g_{i+j+1}] with α block rows and β
    block columns (default α = β = L // 2, needs α + β ≤ L); SVD H(0) = U Σ Vᵀ,
    A = Σ_n^{-1/2} U_nᵀ H(1) V_n Σ_n^{-1/2}, B = Σ_n^{1/2} V_nᵀ[:, :m],
    C = U_n[:q] Σ_n^{1/2} (balanced realisation).
    """
    L, q, m = g.shape
    alpha = L // 2 if alpha is None else alpha
    beta = (L - alpha) if beta is None else beta
    if alpha + beta > L:
        raise ValueError(f"era: alpha + beta = {alpha + beta} needs at least that many Markov parameters, got L = {L}")
    idx = jnp.arange(alpha)[:, None] + jnp.arange(beta)[None, :]

    def hankel(shift):
        blk = g[jnp.clip(idx + shift, 0, L - 1)]                # (α, β, q, m)
        return blk.transpose(0, 2, 1, 3).reshape(alpha * q, beta * m)

    H0, H1 = hankel(0), hankel(1)
    Uh, s, Vt = jnp.linalg.svd(H0, full_matrices=False)
    Un, Vn, sn = Uh[:, :n], Vt[:n].T, jnp.sqrt(s[:n])
    A = (Un / sn[None, :]).T @ H1 @ (Vn / sn[None, :])
    B = (sn[:, None] * Vn.T)[:, :m]
    C = (Un * sn[None, :])[:q, :]
    return A, B, C


def okid_kalman_gain(A: jax.Array, C: jax.Array, h: jax.Array):
    """Steady-state Kalman gains from observer-gain Markov parameters h_l = C A^l M.

    Least squares M = O_L^† [h_0; …; h_{L-1}] with O_L = [C; CA; …; CA^{L-1}] in the
    basis of (A, C). The identified observer Ā = A + MC is the Kalman predictor
    A − K_p C (OKID, Juang et al. 1993), so K_p = −M and the filter gain of (5.53)
    is K = A⁻¹K_p. Returns (K (n, q), K_p (n, q)).
    """
    L, q, _ = h.shape
    O = markov_of(A, jnp.eye(A.shape[0]), C, L).reshape(L * q, A.shape[0])
    M = jnp.linalg.lstsq(O, h.reshape(L * q, q))[0]
    Kp = -M
    # LU of A after the least squares (independent LAPACK calls must not overlap, see after)
    return jnp.linalg.solve(after(A, M), Kp), Kp


def filtered_output(A, B, C, K, u: jax.Array, y: jax.Array) -> jax.Array:
    """Filtered output ŷ_k(1..N) of (5.53)-(5.54), x̂(0) = 0 as in (5.55).

    x̂(t) = A_K x̂(t-1) + B_K u(t-1) + K y(t), A_K = A − KCA, B_K = B − KCB;
    u: (N, m); y: (N+1, q) or (N, q) holding y(1..N). Returns (N, q). O(N n²).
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
    """Lifted filter (5.55)-(5.56): ŷ = Ḡ u + K̄ y with Ḡ from C A_K^i B_K, K̄ from C A_K^i K."""
    AK = A - K @ C @ A
    BK = B - K @ C @ B
    return lifted_from_markov(markov_of(AK, BK, C, N), N), lifted_from_markov(markov_of(AK, K, C, N), N)


# --------------------------------------------------------------------------- references (5.59)


def reference_ch5(key: jax.Array, N: int, *, low: int = 20, high: int = 90, amplitude: float = 10.0):
    """Random BVRT of (5.59): r(t) = 10[sin(t/d₁) + sin²(t/d₂) + sin³(t/d₃)], d_i ∈ U{low..high}.

    Returns r(1..N) as (N,).
    """
    d = jax.random.randint(key, (3,), low, high + 1).astype(jnp.float64)
    t = jnp.arange(1, N + 1, dtype=jnp.float64)
    return amplitude * (jnp.sin(t / d[0]) + jnp.sin(t / d[1]) ** 2 + jnp.sin(t / d[2]) ** 3)


# --------------------------------------------------------------------------- simulation


class BVRTPlant(eqx.Module):
    """Lifted linear stochastic plant (5.32), x(0) = 0, for Monte-Carlo over noise keys.

    y_k(1..N) = G_p u_k + G_w w_k + v_k(1..N), y_k(0) = v_k(0), with w (N, n_w) ~ N(0, Qw),
    v (N+1, q) ~ N(0, Rv). Build with :meth:`from_matrices`.
    """

    Gp: jax.Array            # (N q, N m)
    Gw: jax.Array            # (N q, N n_w)
    Lw: jax.Array            # chol(Qw)
    Lv: jax.Array            # chol(Rv)
    N: int = eqx.field(static=True)
    n_u: int = eqx.field(static=True)
    n_y: int = eqx.field(static=True)
    n_w: int = eqx.field(static=True)

    @classmethod
    def from_matrices(cls, A, B, C, Gamma, Qw, Rv, N: int) -> BVRTPlant:
        """Validate and lift (A, B, C, Γ) with noise covariances Qw (n_w), Rv (q)."""
        A = as_matrix(A, "A")
        n = A.shape[0]
        if A.shape != (n, n):
            raise ValueError(f"A must be square, got {A.shape}")
        B = as_matrix(B, "B")
        C = as_matrix(C, "C")
        G = as_matrix(Gamma, "Gamma")
        if B.shape[0] != n or C.shape[1] != n or G.shape[0] != n:
            raise ValueError("B, Gamma need n_x rows and C n_x columns (n_x = A.shape[0])")
        N = as_positive_int(N, "N")
        Qw = as_weight(Qw, G.shape[1], "Qw")
        Rv = as_weight(Rv, C.shape[0], "Rv", definite=True)
        Gp = lifted_from_markov(markov_of(A, B, C, N), N)
        Gw = lifted_from_markov(markov_of(A, G, C, N), N)
        Lw = np.linalg.cholesky(Qw + 1e-300 * np.eye(Qw.shape[0])) if np.any(Qw) else np.zeros_like(Qw)
        return cls(Gp, Gw, jnp.asarray(Lw), jnp.asarray(np.linalg.cholesky(Rv)), N,
                   B.shape[1], C.shape[0], G.shape[1])

    def run(self, u: jax.Array, key: jax.Array):
        """One batch: u (N m,) lifted → (y_meas (N+1, q) for t = 0..N, y_det (N q,), y_true (N q,))."""
        kw, kv = jax.random.split(key)
        w = jax.random.normal(kw, (self.N, self.n_w)) @ self.Lw.T
        v = jax.random.normal(kv, (self.N + 1, self.n_y)) @ self.Lv.T
        y_det = self.Gp @ u
        y_true = y_det + self.Gw @ w.ravel()
        y_meas = jnp.concatenate([v[:1], y_true.reshape(self.N, self.n_y) + v[1:]], axis=0)
        return y_meas, y_det, y_true


def simulate_bvrt(
    plant: BVRTPlant, refs: jax.Array, u1: jax.Array, key: jax.Array, *, approach: str,
    p: int, p_obs: int = 20, era_order: int = 2, era_L: int = 20, Q_bkf=0.01, R_bkf=1.5,
    R_qilc=None, ident: str = "deterministic", g0=None, ili_method: str = "pinv", ili_rtol=None,
    bkf_shared=None, okid_method: str = "svd", ident_gain: str = "pinv", rls_prior: float = 0.0,
    rls_forget: float = 1.0,
):
    """Run K batches of one approach on one noise realisation (``vmap`` over ``key``).

    refs: (K + 1, N q) lifted references r_1..r_{K+1}; u1: (N m,) first-batch
    input (the thesis: a unit step). approach: "deterministic" ((5.21) + (5.26)),
    "batch" (approach 1: (5.21) + (5.40)-(5.42)) or "time" (approach 2: iterative
    OKID (5.48) + (5.51) + ERA + OKID Kalman gain + (5.53)-(5.57)). ``R_qilc``
    replaces the learning gain by Q-ILC (5.28) with Q = I.

    ident: the output the identification ((5.21), (5.48)) is fed: "deterministic"
    (G_p u_k, the noise-free response), "true" (with state noise) or "measured".
    Approach 2 also runs OKID on the measured outputs for its Kalman gain (the
    noise statistics live only there); the realisation (A, B, C) comes from ERA
    on the identification OKID. g0: optional (p, q, m) Markov parameters known
    before batch 1 (a step response); ili_method "pinv" (SVD U_k^†), "chol" (the
    same for full-row-rank U_k, via the Gram matrix, see :func:`ili_update`) or
    "solve" (p = N, u_k(0) ≠ 0: U_k^† = U_k⁻¹ by a triangular solve, O(N²)).

    ident_gain: "pinv" (U_k^† as printed, (5.21)/(5.48): each batch re-identifies from that
    batch alone) or "rls" (:func:`rls_update`: (5.15) with H_k^M = U_kᵀS_k^†, the least
    squares over all batches so far, S_0 = rls_prior·I, forgetting rls_forget; g0 is then
    the prior mean). With measured outputs only "rls" averages the noise down.
    okid_method: "svd" (both OKIDs by SVD) or "chol" (measured-data OKID by Cholesky
    of the Gram matrix, noise-free-data OKID by its eigendecomposition).
    bkf_shared: optional (K, N q, N q) gains from :func:`bkf_gains` (approach 1 with
    a covariance recursion shared by all realisations, O(N²) per batch); None runs
    the full filter (5.40)-(5.41) with each realisation's G_k (O(N³) per batch).

    Returns a dict of per-batch arrays: ``error_norm`` ‖r_k − ỹ_k‖ (K,) on the
    measured outputs (what (5.60) bounds), ``true_error_norm`` without measurement
    noise, ``y`` (K, N q) measured y(1..N), ``u`` (K, N m).
    """
    if approach not in ("deterministic", "batch", "time"):
        raise ValueError(f"approach must be 'deterministic', 'batch' or 'time', got {approach!r}")
    if ident not in ("deterministic", "true", "measured"):
        raise ValueError(f"ident must be 'deterministic', 'true' or 'measured', got {ident!r}")
    if ili_method not in ("pinv", "chol", "gram", "solve"):
        raise ValueError(f"ili_method must be 'pinv', 'gram', 'chol' or 'solve', got {ili_method!r}")
    if ident_gain not in ("pinv", "rls"):
        raise ValueError(f"ident_gain must be 'pinv' or 'rls', got {ident_gain!r}")
    if ident_gain == "rls" and ili_method == "solve":
        raise ValueError("ident_gain='rls' needs ili_method 'pinv', 'gram' or 'chol' (not 'solve')")
    if ili_method == "solve" and (plant.n_u != 1 or p != plant.N):
        raise ValueError("ili_method='solve' needs n_u = 1 and p = N (square U_k); use 'pinv'")
    N, m, q = plant.N, plant.n_u, plant.n_y
    K = refs.shape[0] - 1
    keys = jax.random.split(key, K)

    def ident_y(y_meas, y_det, y_true):
        if ident == "deterministic":
            return jnp.concatenate([jnp.zeros((1, q)), y_det.reshape(N, q)])
        if ident == "true":
            return jnp.concatenate([jnp.zeros((1, q)), y_true.reshape(N, q)])
        return y_meas

    def ili_step(ili, u, y):
        if ili_method == "solve":
            U = input_toeplitz(u, N)
            # g U = Y  <=>  Uᵀ gᵀ = Yᵀ (U square upper triangular for m = 1)
            return ILIState(jsl.solve_triangular(U, y, trans="T", lower=False).T)
        return ili_update(ili, u, y, rtol=ili_rtol, method="svd" if ili_method == "pinv" else ili_method)

    rls = ident_gain == "rls"

    def rls_step(st_, ubar, y):          # ubar (N, ·) regressors, y (N, q) = y(1..N)
        return rls_update(st_, input_toeplitz(ubar, st_.g.shape[1] // ubar.shape[1]), y.T,
                          forget=rls_forget)

    def law(u, G, E):
        return ilc_update(u, G, E, R=R_qilc)

    st0 = {"u": u1}
    if approach == "time":
        n = era_order
        if rls:
            st0.update(okid=rls_init(q, p_obs * (m + q), prior=rls_prior),
                       okid_meas=rls_init(q, p_obs * (m + q), prior=rls_prior))
        else:
            st0.update(okid=okid_init(q, m, p_obs), okid_meas=okid_init(q, m, p_obs))
    else:
        st0["ili"] = ili_init(q, m, p, g0)
        if rls:
            st0["ili"] = rls_init(q, m * p, prior=rls_prior, g0=st0["ili"].g)
    if approach == "batch":
        st0.update(E=jnp.zeros(N * q), P=jnp.zeros((N * q, N * q) if bkf_shared is None else (0,)),
                   G_prev=jnp.zeros((N * q, N * m)), u_prev=jnp.zeros(N * m))

    def body(st, xs):
        k, kk = xs                                                # k = 0-based batch index
        u = st["u"]
        y_meas, y_det, y_true = plant.run(u, kk)
        y1 = y_meas[1:].ravel()
        r_k, r_next = refs[k], refs[k + 1]
        yid = ident_y(y_meas, y_det, y_true)
        new = dict(st)
        aux = {}
        if approach == "time":
            # LAPACK calls in sequence (see after): OKID, measured OKID, ERA, Kalman gain, law
            if rls:
                um = u.reshape(N, m)
                okid = rls_step(st["okid"], jnp.concatenate([um, yid[:N]], axis=1), yid[1:])
                okm = rls_step(st["okid_meas"], *after(
                    (jnp.concatenate([um, y_meas[:N]], axis=1), y_meas[1:]), okid.g))
                gb, gbm = okid.g, okm.g
            else:
                okid = okid_update(st["okid"], u.reshape(N, m), yid,
                                   method="gram" if okid_method != "svd" else "svd")
                okm = okid_update(st["okid_meas"], *after((u.reshape(N, m), y_meas), okid.gbar),
                                  method=okid_method)
                gb, gbm = okid.gbar, okm.gbar
            g, _ = observer_to_system(gb, m, era_L)
            A, B, C = era(after(g, gbm), n)
            _, hm = observer_to_system(gbm, m, era_L)
            Kf, _ = okid_kalman_gain(A, C, hm)
            # keep the filter stable: fall back to the model output (K = 0) otherwise
            rho = jnp.max(jnp.abs(jnp.linalg.eigvals(A - Kf @ C @ A)))
            Kf = jnp.where(rho < 1.0, Kf, jnp.zeros_like(Kf))
            new.update(okid=okid, okid_meas=okm)
            G = lifted_from_markov(markov_of(A, B, C, N), N)
            yhat = filtered_output(A, B, C, Kf, u.reshape(N, m), y_meas).ravel()
            new["u"] = law(u, G, r_next - yhat)
            aux["CK"] = C @ Kf
        else:
            if rls:
                ili = rls_step(st["ili"], u.reshape(N, m), yid[1:])
            else:
                ili = ili_step(st["ili"], u.reshape(N, m), yid[1:])
                if g0 is not None:   # a model known before batch 1: keep it for the first update
                    ili = jax.tree.map(lambda a, b: jnp.where(k == 0, b, a), ili, st["ili"])
            new["ili"] = ili
            G = lifted_from_markov(ili_markov(ili, m), N)
            E_tilde = r_next - y1
            if approach == "deterministic":
                new["u"] = law(u, G, E_tilde)
            else:
                # (5.40) from batch k-1's posterior, then (5.41) with this batch's Ẽ_k
                if bkf_shared is None:
                    prior = BatchKFState(st["E"], st["P"])
                    pred = bkf_predict(after(prior, ili.g), st["G_prev"], st["u_prev"], r_next, Q_bkf)
                    post = bkf_correct(pred, E_tilde, R_bkf)
                    first = bkf_init(E_tilde, R_bkf)
                    post = jax.tree.map(lambda a, b: jnp.where(k == 0, b, a), post, first)
                    new.update(E=post.E, P=post.P, G_prev=G, u_prev=u)
                else:
                    Em = -st["E"] + r_next - st["G_prev"] @ st["u_prev"]
                    post = BatchKFState(Em + bkf_shared[k] @ (E_tilde - Em), st["P"])
                    new.update(E=post.E, G_prev=G, u_prev=u)
                new["u"] = law(u, G, post.E)
        out = {
            "error_norm": jnp.linalg.norm(r_k - y1),
            "true_error_norm": jnp.linalg.norm(r_k - y_true),
            "y": y1,
            "u": u,
            **aux,
        }
        return new, out

    _, outs = lax.scan(body, st0, (jnp.arange(K), keys))
    return outs
