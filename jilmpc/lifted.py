"""Lifted (batch-wise) matrices: the block-Toeplitz builders (lower: G of Markov
parameters; upper: the input data matrix U_k of (5.14)), G, F (1.12)/(2.19),
horizon-clipped G, F (2.29), G_d (2.61), the two different I_L of the thesis, I_a,
I_m; the one reference-point parser :func:`parse_points` (4.1)–(4.6) and the
point-to-point extraction vector/matrix z, Z, Z^p(t+1) (4.3)–(4.8).

Lifted vectors stack time-major: ``y = [y(1); y(2); …; y(N)]`` with each y(t) of
length n_y, ``u = [u(0); …; u(N−1)]``. Sizes are static Python ints; the matrix
builders return jnp float64 arrays (with x64 enabled), :func:`parse_points` NumPy.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._misc import as_positive_int
from .systems import StateSpace, markov_parameters

__all__ = [
    "block_toeplitz",
    "input_toeplitz",
    "lifted",
    "horizon_matrices",
    "disturbance_matrix",
    "cumulative_matrix",
    "difference_matrix",
    "stacked_identity",
    "first_block",
    "ReferencePoints",
    "parse_points",
    "extraction_vector",
    "extraction_matrix",
]


def block_toeplitz(g, rows: int, cols: int | None = None) -> jax.Array:
    """Lower block-Toeplitz matrix of Markov parameters, G of (1.12)/(2.29)/(5.3).

    Block (i, j) = g[i − j] for i ≥ j, else 0; a g with fewer than ``rows`` entries is
    zero-padded (block (i, j) = 0 for i − j ≥ len(g)).

    Args:
        g: (L, q, m) Markov parameters g[0], g[1], … (may be traced).
        rows: block rows (static int ≥ 1); cols: block columns (static, default ``rows``).

    Returns:
        (rows·q, cols·m) array.

    Example:
        >>> block_toeplitz(jnp.array([[[1.0]], [[2.0]]]), 3)
        Array([[1., 0., 0.],
               [2., 1., 0.],
               [0., 2., 1.]], dtype=float64)
    """
    rows = as_positive_int(rows, "rows")
    cols = rows if cols is None else as_positive_int(cols, "cols")
    g = jnp.asarray(g)
    if g.ndim != 3:
        raise ValueError(f"g must be (L, q, m) Markov parameters, got shape {g.shape}")
    L, q, m = g.shape
    if L < rows:
        g = jnp.concatenate([g, jnp.zeros((rows - L, q, m), g.dtype)], axis=0)
    i = np.arange(rows)[:, None]
    j = np.arange(cols)[None, :]
    idx = np.clip(i - j, 0, None)
    blocks = jnp.where(jnp.asarray(i >= j)[:, :, None, None], g[idx], 0.0)  # (rows, cols, q, m)
    return blocks.transpose(0, 2, 1, 3).reshape(rows * q, cols * m)


def input_toeplitz(u, p: int) -> jax.Array:
    """Upper block-Toeplitz data matrix U_k of (5.14) with p block rows (p = N: square).

    u: (N, m) = u(0..N-1). Block row i, column j is u(j - i) for j ≥ i, else 0;
    returns (m p, N), so that Y_k = g U_k with Y_k = [y(1) … y(N)] (q, N) and
    g = [CB, CAB, …] (q, m p). With ū = [u; y] this is Ū_k of (5.47).

    Example:
        >>> input_toeplitz(jnp.array([[1.0], [2.0], [3.0]]), 2)
        Array([[1., 2., 3.],
               [0., 1., 2.]], dtype=float64)
    """
    p = as_positive_int(p, "p")
    u = jnp.asarray(u)
    if u.ndim != 2:
        raise ValueError(f"u must be (N, m) inputs, one row per time, got shape {u.shape}")
    N, m = u.shape
    idx = jnp.arange(N)[None, :] - jnp.arange(p)[:, None]        # (p, N): j - i
    blocks = jnp.where((idx >= 0)[:, :, None], u[jnp.clip(idx, 0, N - 1)], 0.0)  # (p, N, m)
    return blocks.transpose(0, 2, 1).reshape(p * m, N)


def _observability_stack(sys: StateSpace, p: int) -> jax.Array:
    """[C A; C A²; …; C A^p], (p n_y, n_x)."""

    def step(X, _):
        X = sys.A @ X
        return X, sys.C @ X

    _, CA = jax.lax.scan(step, jnp.eye(sys.n_x), None, length=p)
    return CA.reshape(p * sys.n_y, sys.n_x)


def lifted(sys: StateSpace, N: int):
    """Lifted batch model ``y = G u + F x(0)`` over one batch of length N (1.12)/(1.13)/(2.19).

    Args:
        sys: discrete model (A, B, C).
        N: batch length (static int ≥ 1).

    Returns:
        ``(G, F)``: G (N n_y, N n_u) block lower-triangular Toeplitz of the Markov
        parameters, block (i, j) = C A^{i−j} B; F (N n_y, n_x) = [C A; …; C A^N].

    Example:
        >>> G, F = lifted(StateSpace([[0.5]], [[1.0]], [[1.0]]), 3)
        >>> G[2, 0]   # C A² B
        Array(0.25, dtype=float64)
    """
    N = as_positive_int(N, "N")
    return horizon_matrices(sys, N, N)


def horizon_matrices(sys: StateSpace, p: int, m: int):
    """Prediction-horizon matrices G (p n_y, m n_u) and F (p n_y, n_x) of (2.29).

    G keeps the first m block columns of the p-step lifted matrix (last column
    C A^{p−m} B … as printed); F = [C A; C A²; …; C A^p].

    Args:
        p: prediction horizon (≥ 1); m: control horizon (1 ≤ m ≤ p).

    Example:
        >>> G, F = horizon_matrices(jl.StateSpace([[0.5]], [[1.0]], [[1.0]]), p=3, m=2)
        >>> G                                   # the first m = 2 block columns of (1.12)
        Array([[1.  , 0.  ],
               [0.5 , 1.  ],
               [0.25, 0.5 ]], dtype=float64)
        >>> F[:, 0]                             # C A, C A², C A³
        Array([0.5  , 0.25 , 0.125], dtype=float64)
    """
    p = as_positive_int(p, "p")
    m = as_positive_int(m, "m")
    if m > p:
        raise ValueError(f"m (control horizon, {m}) must be ≤ p (prediction horizon, {p})")
    return _horizon(sys, p, m)


@eqx.filter_jit
def _horizon(sys, p, m):
    """(G, F) of :func:`horizon_matrices` as one compiled program per (structure, p, m):
    a constructor called eagerly dispatches it once, not its dozens of operations."""
    M = markov_parameters(sys, p)
    return block_toeplitz(M, p, m), _observability_stack(sys, p)


def disturbance_matrix(sys: StateSpace, p: int, p_d: int, *, hold: bool = False) -> jax.Array:
    """Disturbance prediction matrix G_d (p n_y, p_d n_d) of (2.61), from ``sys.Bd``.

    Block (i, j) = C A^{i−j} B_d for i ≥ j (as printed, future d after the last of the
    p_d given values contributes nothing). With ``hold=True`` the last block column
    instead also carries the effect of holding d(t+p_d−1) for the rest of the horizon
    (block (i, p_d−1) = Σ_{l=0}^{i−p_d+1} C A^l B_d), the thesis's "the current
    measured disturbance is used for future disturbance" when p_d = 1.

    Args:
        sys: model with n_d ≥ 0 disturbance columns (n_d = 0 gives a (p n_y, 0) array).
        p: prediction horizon; p_d: disturbance horizon (1 ≤ p_d ≤ p).

    Example:
        >>> sys = jl.StateSpace([[0.5]], [[1.0]], [[1.0]], Bd=[[1.0]])
        >>> disturbance_matrix(sys, 3, 1)[:, 0]              # only d(t) acts
        Array([1.  , 0.5 , 0.25], dtype=float64)
        >>> disturbance_matrix(sys, 3, 1, hold=True)[:, 0]   # d(t) held over the horizon
        Array([1.  , 1.5 , 1.75], dtype=float64)
    """
    p = as_positive_int(p, "p")
    p_d = as_positive_int(p_d, "p_d")
    if p_d > p:
        raise ValueError(f"p_d (disturbance horizon, {p_d}) must be ≤ p (prediction horizon, {p})")
    if sys.n_d == 0:
        return jnp.zeros((p * sys.n_y, 0))
    return _disturbance(sys, p, p_d, hold)


@eqx.filter_jit
def _disturbance(sys, p, p_d, hold):
    """G_d of :func:`disturbance_matrix`, one compiled program (see :func:`_horizon`)."""
    M = markov_parameters(sys, p, disturbance=True)
    Gd = block_toeplitz(M, p, p_d)
    if hold:
        cum = jnp.cumsum(M, axis=0)  # cum[l] = Σ_{q≤l} C A^q Bd
        i = np.arange(p)
        idx = np.clip(i - (p_d - 1), 0, None)
        last = cum[idx] * jnp.asarray((i >= p_d - 1).astype(np.float64))[:, None, None]
        Gd = Gd.at[:, (p_d - 1) * sys.n_d :].set(last.reshape(p * sys.n_y, sys.n_d))
    return Gd


def cumulative_matrix(m: int, n_u: int) -> jax.Array:
    """I_L of (2.39): block lower-triangular matrix of identities, (m n_u, m n_u).

    Maps increments to sums: ``u^m = I_m u(t−1) + I_L δu^m`` (2.35).

    Example:
        >>> cumulative_matrix(3, 1)
        Array([[1., 0., 0.],
               [1., 1., 0.],
               [1., 1., 1.]], dtype=float64)
        >>> bool(jnp.allclose(cumulative_matrix(3, 2) @ difference_matrix(3, 2), jnp.eye(6)))
        True
    """
    m = as_positive_int(m, "m")
    n_u = as_positive_int(n_u, "n_u")
    return jnp.kron(jnp.tril(jnp.ones((m, m))), jnp.eye(n_u))


def difference_matrix(m: int, n_u: int) -> jax.Array:
    """I_L of (3.4)/(4.23): I on the block diagonal, −I below it, (m n_u, m n_u).

    Maps values to first differences: ``δu^m = I_L u^m − I_a u(t−1)`` (4.22).
    The inverse of :func:`cumulative_matrix`.

    Example:
        >>> difference_matrix(3, 1) @ jnp.array([1.0, 3.0, 6.0])      # first differences
        Array([1., 2., 3.], dtype=float64)
    """
    m = as_positive_int(m, "m")
    n_u = as_positive_int(n_u, "n_u")
    return jnp.kron(jnp.eye(m) - jnp.eye(m, k=-1), jnp.eye(n_u))


def stacked_identity(m: int, n_u: int) -> jax.Array:
    """I_m of (2.39): m identities stacked, (m n_u, n_u).

    Example:
        >>> stacked_identity(2, 2)
        Array([[1., 0.],
               [0., 1.],
               [1., 0.],
               [0., 1.]], dtype=float64)
    """
    m = as_positive_int(m, "m")
    n_u = as_positive_int(n_u, "n_u")
    return jnp.tile(jnp.eye(n_u), (m, 1))


def first_block(m: int, n_u: int) -> jax.Array:
    """I_a of (3.4): an identity on top of zeros, (m n_u, n_u).

    Example:
        >>> first_block(3, 1)[:, 0]
        Array([1., 0., 0.], dtype=float64)
    """
    m = as_positive_int(m, "m")
    n_u = as_positive_int(n_u, "n_u")
    return jnp.zeros((m * n_u, n_u)).at[:n_u].set(jnp.eye(n_u))


# --- point-to-point extraction (Section 4.2.1) ----------------------------------


class ReferencePoints(NamedTuple):
    """Reference points of a point-to-point problem (4.1)–(4.6), as parsed by :func:`parse_points`.

    Attributes:
        times: ``times[i]`` = ψ^i, the increasing reference times (ints in 1..N) of output i.
        values: ``values[i]`` = r̃^i, the reference values at ``times[i]``.
        reference: (N, n_y) NumPy; row t−1 is time t, zeros off the points (4.2).
        mask: (N, n_y) NumPy 0/1; z of (4.6) reshaped (``mask.reshape(-1)`` is z).
        rows: (n_pts,) int NumPy; lifted row indices (t−1)·n_y + i of the points, in
            lifted (time-major) order.
        r_tilde: (n_pts,) NumPy; r̃ of (4.5), the values in the order of ``rows``.

    Example:
        >>> rp = parse_points([[(2, 1.0), (4, 0.5)]], n_y=1, N=4)
        >>> rp.times, rp.rows.tolist(), rp.r_tilde.tolist(), rp.mask[:, 0].tolist()
        (((2, 4),), [1, 3], [1.0, 0.5], [0.0, 1.0, 0.0, 1.0])
    """

    times: tuple[tuple[int, ...], ...]
    values: tuple[tuple[float, ...], ...]
    reference: np.ndarray
    mask: np.ndarray
    rows: np.ndarray
    r_tilde: np.ndarray


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _is_list(v) -> bool:
    return isinstance(v, (Sequence, np.ndarray)) and not isinstance(v, (str, bytes))


def _is_pair(v) -> bool:
    return _is_list(v) and len(v) == 2 and np.ndim(v[0]) == 0


def _parse(points, n_y: int, N: int, *, arg: str, pairs: bool) -> ReferencePoints:
    """The one parser: entries ``(t, value)`` (``pairs``) or bare times ψ^i (values 0)."""
    n_y = as_positive_int(n_y, "n_y")
    N = as_positive_int(N, "N")
    what = "(t, value) pairs" if pairs else "reference times ψ^i"
    if not _is_list(points):
        raise TypeError(f"{arg} must be a list with one list of {what} per output")
    points = list(points)
    if n_y == 1 and points and (_is_pair(points[0]) if pairs else np.ndim(points[0]) == 0):
        points = [points]  # SISO given as a flat list
    if len(points) != n_y:
        raise ValueError(f"{arg} must have one list of {what} per output: expected n_y = {n_y} "
                         f"lists, got {len(points)}")
    times, values = [], []
    for i, entries in enumerate(points):
        if not _is_list(entries):
            raise TypeError(f"{arg}[{i}] must be a list of {what}, got {type(entries).__name__}")
        ts, vs = [], []
        for entry in entries:
            if pairs:
                if not _is_pair(entry):
                    raise TypeError(f"{arg}[{i}] entries must be (t, value) pairs, got {entry!r}")
                t, v = entry
            else:
                t, v = entry, 0.0
            if not _is_int(t):
                raise TypeError(f"{arg}[{i}] must hold integers (time indices in 1..N = 1..{N}), "
                                f"got time {t!r}")
            t = int(t)
            if not 1 <= t <= N:
                raise ValueError(f"{arg}[{i}] has time {t} outside 1..N = 1..{N}; reference "
                                 "times must satisfy 0 < t ≤ N")
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise TypeError(f"{arg}[{i}]: the value at time {t} must be a number, "
                                f"got {v!r}") from None
            if not np.isfinite(v):
                raise ValueError(f"{arg}[{i}]: the value at time {t} is not finite")
            ts.append(t)
            vs.append(v)
        if len(set(ts)) != len(ts):
            dup = sorted({t for t in ts if ts.count(t) > 1})
            raise ValueError(f"{arg}[{i}] has duplicated times {dup} (given twice); list each "
                             "reference time once")
        if ts != sorted(ts):
            raise ValueError(f"{arg}[{i}] times {ts} are not sorted; give ψ^i in increasing "
                             "order (4.1)")
        times.append(tuple(ts))
        values.append(tuple(vs))
    if not any(times):
        raise ValueError(f"{arg} holds no reference point; give at least one")
    reference = np.zeros((N, n_y))
    mask = np.zeros((N, n_y))
    for i, (ts, vs) in enumerate(zip(times, values, strict=True)):
        for t, v in zip(ts, vs, strict=True):
            reference[t - 1, i] = v
            mask[t - 1, i] = 1.0
    rows = np.flatnonzero(mask.reshape(-1))
    return ReferencePoints(tuple(times), tuple(values), reference, mask, rows,
                           reference.reshape(-1)[rows])


def parse_points(points, n_y: int, N: int) -> ReferencePoints:
    """Parse point-to-point reference points (4.1)–(4.6): the one set of rules.

    Args:
        points: one list per output of ``(t, value)`` pairs (ψ^i and r̃^i of (4.1)):
            integer t in 1..N, increasing, no time twice, finite values, at least one
            point in all; an output may have none (``[]``). For n_y = 1 a flat list of
            pairs is accepted. A :class:`ReferencePoints` is returned as it is (after a
            size check).
        n_y: number of outputs; N: batch length.

    Returns:
        :class:`ReferencePoints` (times, values, reference (N, n_y), mask (N, n_y), rows,
        r_tilde).

    Raises:
        ValueError: naming ``points[i]`` and the rule it breaks (TypeError for a wrong type).

    Example (Example 4.1's times):
        >>> rp = parse_points([[(2, 1.0), (4, 0.5)], [(2, 0.0), (5, 1.0)]], n_y=2, N=5)
        >>> rp.rows, rp.r_tilde
        (array([2, 3, 6, 9]), array([1. , 0. , 0.5, 1. ]))
    """
    if isinstance(points, ReferencePoints):
        if points.reference.shape != (N, n_y):
            raise ValueError(f"points were parsed for (N, n_y) = {points.reference.shape}, "
                             f"not ({N}, {n_y})")
        return points
    return _parse(points, n_y, N, arg="points", pairs=True)


def _times_mask(times, n_y: int, N: int) -> np.ndarray:
    """z of (4.6), (n_y N,), from ``times`` (ψ^i per output) or a :class:`ReferencePoints`."""
    if isinstance(times, ReferencePoints):
        return parse_points(times, n_y, N).mask.reshape(-1)
    return _parse(times, n_y, N, arg="times", pairs=False).mask.reshape(-1)


def extraction_vector(times, n_y: int, N: int) -> jax.Array:
    """The 0/1 vector z (4.6) marking the reference points in a lifted output vector.

    Args:
        times: ``times[i]`` = ψ^i, the increasing reference times (ints in 1..N) of output
            i (4.1); an output may have none (``[]``). For n_y = 1 a flat list is accepted.
            The rules are those of :func:`parse_points`; a :class:`ReferencePoints` is
            accepted too.
        n_y: number of outputs; N: batch length.

    Returns:
        (n_y N,) array; entry n_y t − (n_y − i) (1-based) is 1 for each t ∈ ψ^i (4.3).

    Example (4.13):
        >>> extraction_vector([[2, 4], [2, 5]], n_y=2, N=5)
        Array([0., 0., 1., 1., 0., 0., 1., 0., 0., 1.], dtype=float64)
    """
    return jnp.asarray(_times_mask(times, n_y, N))


def extraction_matrix(times, n_y: int, N: int, t: int | None = None, p: int | None = None,
                      *, pad_rows: int | None = None) -> jax.Array:
    """Extraction matrix Z (4.8) or its horizon version Z^p(t+1) (4.7)–(4.8).

    Z has one row per reference point, in lifted order, with a single 1 in the column
    of that point: ``Z y`` picks the outputs at the reference points.
    With ``t`` and ``p`` given, the rows/columns are restricted to the window
    ``y(t+1), …, y(t+p)``: z^p(t+1) = [z_{n_y t+1} … z_{n_y t + n_y p}]; positions beyond
    N (a window running past the end of the batch) count as no reference point.

    Args:
        times: reference times per output, as in :func:`extraction_vector`.
        n_y, N: outputs and batch length.
        t: current time (0 ≤ t ≤ N − 1), with p: prediction horizon (≥ 1).
        pad_rows: if given, append zero rows to this many rows (static shapes across t;
            zero rows add nothing to a quadratic cost). Must be ≥ the number of points.

    Returns:
        Z (n_pts, n_y N), or Z^p(t+1) (n_pts_in_window, n_y p).

    Example (Example 4.1, (4.14) and (4.16)):
        >>> extraction_matrix([[2, 4], [2, 5]], n_y=2, N=5).shape
        (4, 10)
        >>> extraction_matrix([[2, 4], [2, 5]], n_y=2, N=5, t=2, p=2)
        Array([[0., 0., 1., 0.]], dtype=float64)
    """
    z = _times_mask(times, n_y, N)
    if (t is None) != (p is None):
        raise ValueError("give both t and p for Z^p(t+1), or neither for the full Z")
    if t is not None:
        if isinstance(t, bool) or not isinstance(t, (int, np.integer)) or not 0 <= t <= N - 1:
            raise ValueError(f"t must be an integer time in 0..N−1 = 0..{N - 1}, got {t!r}")
        p = as_positive_int(p, "p")
        zp = np.zeros(n_y * p)
        seg = z[n_y * t : n_y * (t + p)]
        zp[: seg.shape[0]] = seg
        z = zp
    cols = np.flatnonzero(z)
    rows = cols.shape[0] if pad_rows is None else int(pad_rows)
    if rows < cols.shape[0]:
        raise ValueError(f"pad_rows = {pad_rows} is smaller than the number of reference points ({cols.shape[0]})")
    Z = np.zeros((rows, z.shape[0]))
    Z[np.arange(cols.shape[0]), cols] = 1.0
    return jnp.asarray(Z)
