"""Observer/Kalman filter identification (OKID) learned over batches, Chapter 5.

Iterative OKID (5.43)-(5.48), recovery of the system and observer-gain Markov
parameters (5.51)-(5.52), the eigensystem realisation algorithm (ERA) for (A, B, C) and
the steady-state Kalman gain from the observer Markov parameters (approach 2's filter
(5.53)). Pure functions, ``jit``- and ``vmap``-able.

Shapes: q = n_y outputs, m = n_u inputs, N samples per batch, p observer Markov
parameters; u (N, m) holds u(0..N-1), y (N+1, q) holds y(0..N).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from .._misc import after, as_positive_int
from ..lifted import input_toeplitz
from ..systems import markov
from .ili import solve_right

__all__ = ["OKIDState", "okid_init", "okid_update", "observer_to_system", "era", "okid_kalman_gain"]


class OKIDState(eqx.Module):
    """Observer Markov parameters ḡ (q, p (m + q)) = [CB̄, CĀB̄, …] of (5.46)."""

    gbar: jax.Array


def okid_init(n_y: int, n_u: int, p: int) -> OKIDState:
    """Start (5.48) from zeros; p observer Markov parameters.

    >>> okid_init(1, 1, 20).gbar.shape
    (1, 40)
    """
    n_y, n_u, p = (as_positive_int(v, n) for v, n in ((n_y, "n_y"), (n_u, "n_u"), (p, "p")))
    return OKIDState(jnp.zeros((n_y, p * (n_u + n_y))))


def okid_update(state: OKIDState, u: jax.Array, y: jax.Array, *, rtol=None, method: str = "svd") -> OKIDState:
    """Iterative OKID (5.48): ḡ_k = ḡ_{k-1} + (Y_k − ḡ_{k-1}Ū_k) Ū_k^†.

    u: (N, m) = u(0..N-1); y: (N+1, q) = y(0..N) (y(0) enters ū(0) = [u(0); y(0)]).
    ``method`` for Ū_k^†: "svd", "gram" or "chol" (see :func:`jilmpc.identification.ili.solve_right`);
    noise-free data make Ū_k rank deficient (ARX relations), so use "svd" or "gram" there.

    Example:
        >>> u = jax.random.normal(jax.random.key(0), (30, 1))          # x(t+1) = 0.5 x + u, y = x
        >>> x = [0.0]
        >>> for t in range(30):
        ...     x.append(0.5 * x[-1] + float(u[t, 0]))
        >>> st = okid_update(okid_init(1, 1, 5), u, jnp.array(x)[:, None])
        >>> g, h = observer_to_system(st.gbar, 1, 4)
        >>> np.round(g[:, 0, 0], 6)                                     # C A^l B = 0.5^l
        Array([1.   , 0.5  , 0.25 , 0.125], dtype=float64)
    """
    N, m = u.shape
    q = y.shape[1]
    p = state.gbar.shape[1] // (m + q)
    ubar = jnp.concatenate([u, y[:N]], axis=1)
    U = input_toeplitz(ubar, p)
    resid = y[1:].T - state.gbar @ U
    return OKIDState(state.gbar + solve_right(resid, U, method, rtol))


def observer_to_system(gbar: jax.Array, n_u: int, L: int):
    """System Markov parameters (5.51)-(5.52) and observer-gain Markov parameters.

    gbar: (q, p (m + q)). Returns ``g`` (L, q, m) with g_l = C A^l B from
    g_l = ḡ⁽¹⁾_l + Σ_{i<l} ḡ⁽²⁾_i g_{l-i-1}, and ``h`` (L, q, q) with h_l = C A^l M
    from h_l = −ḡ⁽²⁾_l + Σ_{i<l} ḡ⁽²⁾_i h_{l-i-1} (ḡ⁽²⁾_l = −C Ā^l M), both with
    ḡ_l = 0 for l ≥ p. L may exceed p.

    Example:
        >>> gbar = jnp.array([[1.0, -0.2]])     # p = 1: ḡ⁽¹⁾_0 = C B = 1, ḡ⁽²⁾_0 = −C M = −0.2
        >>> g, h = observer_to_system(gbar, 1, 3)
        >>> np.round(g[:, 0, 0], 6), np.round(h[:, 0, 0], 6)      # g_l = 1, −0.2, 0.04 …
        (Array([ 1.  , -0.2 ,  0.04], dtype=float64), Array([ 0.2  , -0.04 ,  0.008], dtype=float64))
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

    Example:
        >>> A, B, C = era(jl.systems.markov([[0.5]], [[1.0]], [[1.0]], 10), 1)
        >>> np.round(A, 6), np.round(C @ B, 6)              # the pole and g_0 = CB
        (Array([[0.5]], dtype=float64), Array([[1.]], dtype=float64))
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

    Example:
        >>> A, C = jnp.array([[0.5]]), jnp.array([[1.0]])
        >>> h = (-0.3 * 0.5 ** jnp.arange(4))[:, None, None]        # h_l = C A^l M with M = −0.3
        >>> K, K_p = okid_kalman_gain(A, C, h)
        >>> np.round(K_p, 6), np.round(K, 6)                        # K_p = −M, K = A⁻¹ K_p
        (Array([[0.3]], dtype=float64), Array([[0.6]], dtype=float64))
    """
    L, q, _ = h.shape
    O = markov(A, jnp.eye(A.shape[0]), C, L).reshape(L * q, A.shape[0])
    M = jnp.linalg.lstsq(O, h.reshape(L * q, q))[0]
    Kp = -M
    # LU of A after the least squares (independent LAPACK calls must not overlap, see after)
    return jnp.linalg.solve(after(A, M), Kp), Kp
