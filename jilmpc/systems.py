"""Discrete linear state-space models and the transformations the thesis uses.

* :class:`StateSpace` — a frozen, validated pytree ``x(t+1) = A x + B u + Bd d``,
  ``y = C x`` (D = 0), sampling interval ``dt`` static.
* :func:`c2d` — zero-order-hold discretisation by the matrix exponential of the
  augmented block matrix; :func:`tf2ss` — continuous transfer-function matrix
  (python-control's ``num[i][j]``, ``den[i][j]`` convention) to a discrete model.
* :func:`incremental` (2.2) and :func:`velocity` (2.14) augmented forms, with the
  observability tests of Proposition 2.1 / 2.2 and Remark 2.1.
* :func:`minimal_realization` (orthogonal staircase), :func:`linearize`
  (``jax.jacfwd`` of an ODE right-hand side), :func:`markov` / :func:`markov_parameters`.

Design-time functions (``tf2ss``, ``minimal_realization``, the observability
tests) work on concrete values in NumPy; ``c2d``, ``incremental``, ``velocity``,
``markov_parameters`` and ``linearize`` are pure JAX and can be traced.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from ._misc import as_matrix

__all__ = [
    "StateSpace",
    "c2d",
    "tf2ss",
    "polymul",
    "incremental",
    "velocity",
    "is_observable",
    "is_controllable",
    "incremental_observable",
    "velocity_observable",
    "minimal_realization",
    "linearize",
    "markov",
    "markov_parameters",
]


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _check_array(value, name: str, shape: tuple[int | None, int | None], *, vector_as: str):
    """Shape/finite check that tolerates tracers (shape only); returns a jnp float array.

    ``vector_as`` says how a 1-D input is read: ``"column"`` (n,) → (n, 1) or ``"row"``.
    """
    if _is_traced(value) or isinstance(value, jax.Array):
        arr = jnp.asarray(value)
        if not jnp.issubdtype(arr.dtype, jnp.floating):
            arr = arr.astype(jnp.result_type(float))
    else:
        try:
            np_arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"{name} must be array-like of numbers, got {type(value).__name__}") from exc
        arr = np_arr
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1:
        arr = arr.reshape(-1, 1) if vector_as == "column" else arr.reshape(1, -1)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D matrix, got shape {tuple(arr.shape)}")
    for axis, want in enumerate(shape):
        if want is not None and arr.shape[axis] != want:
            raise ValueError(
                f"{name} must have {'rows' if axis == 0 else 'columns'} = {want} to match the "
                f"other matrices, got shape {tuple(arr.shape)}"
            )
    if not _is_traced(arr):
        if not bool(np.all(np.isfinite(np.asarray(arr)))):
            raise ValueError(f"{name} contains NaN or inf; pass finite values")
    return jnp.asarray(arr, dtype=jnp.result_type(float))


class StateSpace(eqx.Module):
    """Discrete LTI model ``x(t+1) = A x(t) + B u(t) + Bd d(t)``, ``y(t) = C x(t)`` (D = 0).

    The plant/model form (1.5)/(2.1) of the thesis. A frozen pytree: the matrices
    are leaves (so ``jit``/``vmap``/``grad`` see them), ``dt`` is static.

    Args:
        A: (n_x, n_x) state matrix.
        B: (n_x, n_u) input matrix; a 1-D (n_x,) array is read as one column.
        C: (n_y, n_x) output matrix; a 1-D (n_x,) array is read as one row.
        dt: sampling interval (> 0), in the time unit of the continuous model.
        Bd: (n_x, n_d) measured-disturbance matrix, or ``None`` for n_d = 0
            (stored as a zero-width (n_x, 0) array).

    Example:
        >>> sys = StateSpace([[-0.8, -0.2], [1.0, 0.0]], [0.5, 1.0], [1.0, 0.5])   # (1.19)
        >>> sys.n_x, sys.n_u, sys.n_y, sys.n_d
        (2, 1, 1, 0)
    """

    A: jax.Array
    B: jax.Array
    C: jax.Array
    Bd: jax.Array
    dt: float = eqx.field(static=True)

    def __init__(self, A, B, C, dt: float = 1.0, Bd=None):
        A = _check_array(A, "A", (None, None), vector_as="row")
        n_x = A.shape[0]
        if A.shape != (n_x, n_x):
            raise ValueError(f"A must be square (n_x, n_x), got shape {tuple(A.shape)}")
        B = _check_array(B, "B", (n_x, None), vector_as="column")
        C = _check_array(C, "C", (None, n_x), vector_as="row")
        if Bd is None:
            Bd = jnp.zeros((n_x, 0))
        else:
            Bd = _check_array(Bd, "Bd", (n_x, None), vector_as="column")
        if B.shape[1] < 1:
            raise ValueError("B must have at least one column (n_u ≥ 1)")
        if C.shape[0] < 1:
            raise ValueError("C must have at least one row (n_y ≥ 1)")
        if isinstance(dt, bool) or not isinstance(dt, numbers.Real):
            raise TypeError(f"dt must be a positive real number (static), got {type(dt).__name__}")
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be finite and > 0, got {dt}")
        self.A, self.B, self.C, self.Bd = A, B, C, Bd
        self.dt = float(dt)

    @property
    def n_x(self) -> int:
        return self.A.shape[-1]

    @property
    def n_u(self) -> int:
        return self.B.shape[-1]

    @property
    def n_y(self) -> int:
        return self.C.shape[-2]

    @property
    def n_d(self) -> int:
        return self.Bd.shape[-1]


# --- continuous → discrete ---------------------------------------------------


def c2d(A, B, C, dt: float, Bd=None) -> StateSpace:
    """Zero-order-hold discretisation of ``dx/dt = A x + B u + Bd d``, ``y = C x``.

    Uses ``expm([[A, B, Bd], [0, 0, 0]] dt) = [[A_d, B_d, Bd_d], [0, I, 0], [0, 0, I]]``
    (inputs held constant over each interval). Pure JAX (traceable in A, B, C, Bd).

    Args:
        A, B, C, Bd: continuous matrices, shapes as in :class:`StateSpace`.
        dt: sampling interval (> 0).

    Returns:
        The discrete :class:`StateSpace` with the same ``C`` and ``dt``.

    Example:
        >>> sys = c2d([[-1.0]], [[1.0]], [[1.0]], dt=0.5)   # A_d = e^{-0.5}, B_d = 1 - e^{-0.5}
    """
    cont = StateSpace(A, B, C, dt=dt, Bd=Bd)  # validates shapes
    n_x, n_u, n_d = cont.n_x, cont.n_u, cont.n_d
    n = n_x + n_u + n_d
    M = jnp.zeros((n, n))
    M = M.at[:n_x, :n_x].set(cont.A)
    M = M.at[:n_x, n_x : n_x + n_u].set(cont.B)
    M = M.at[:n_x, n_x + n_u :].set(cont.Bd)
    E = jsl.expm(M * dt)
    return StateSpace(
        E[:n_x, :n_x], E[:n_x, n_x : n_x + n_u], cont.C, dt=dt,
        Bd=E[:n_x, n_x + n_u :] if n_d else None,
    )


def polymul(*factors) -> list[float]:
    """Product of polynomials in descending powers, e.g. ``polymul([5, 1], [3, 1]) == [15, 8, 1]``.

    For writing denominators such as (5s+1)(3s+1) of (2.64) in :func:`tf2ss`.
    """
    out = np.array([1.0])
    for i, f in enumerate(factors):
        out = np.polymul(out, _poly(f, f"factors[{i}]"))
    return out.tolist()


def _poly(value, name: str) -> np.ndarray:
    try:
        arr = np.atleast_1d(np.asarray(value, dtype=np.float64))
    except (TypeError, ValueError) as exc:
        raise TypeError(
            f"{name} must be a list of coefficients (descending powers of s), got {value!r}"
        ) from exc
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D list of coefficients, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    nz = np.flatnonzero(arr)
    return arr[nz[0] :] if nz.size else np.zeros(1)


def _depth(x) -> int:
    if isinstance(x, (str, bytes)):
        raise TypeError("transfer-function coefficients must be numbers, not strings")
    if isinstance(x, np.ndarray):
        return x.ndim
    if isinstance(x, Sequence):
        return 1 + (max((_depth(v) for v in x), default=0))
    return 0


def _as_tf_matrix(num, den):
    """Normalise num/den to (n_y, n_u) nested lists of 1-D arrays."""
    if _depth(num) <= 1 and _depth(den) <= 1:
        return [[_poly(num, "num")]], [[_poly(den, "den")]]
    if _depth(num) not in (2, 3) or _depth(den) not in (2, 3):
        raise ValueError(
            "num and den must be SISO coefficient lists, or MIMO nested lists num[i][j], den[i][j] "
            "(output i, input j) whose entries are coefficient lists"
        )
    n_y = len(num)
    if n_y == 0 or len(den) != n_y:
        raise ValueError(f"num and den must have the same number of rows (outputs): {len(num)} vs {len(den)}")
    n_u = len(num[0])
    N_out, D_out = [], []
    for i in range(n_y):
        if len(num[i]) != n_u or len(den[i]) != n_u:
            raise ValueError(
                f"row {i} of num/den must have {n_u} entries (one per input), got "
                f"{len(num[i])} and {len(den[i])}"
            )
        N_out.append([_poly(num[i][j], f"num[{i}][{j}]") for j in range(n_u)])
        D_out.append([_poly(den[i][j], f"den[{i}][{j}]") for j in range(n_u)])
    return N_out, D_out


def _siso_controllable(n: np.ndarray, d: np.ndarray, name: str):
    """Controller canonical form of a strictly proper n(s)/d(s): (A, b, c)."""
    if np.all(d == 0):
        raise ValueError(f"den{name} is zero")
    if np.all(n == 0):
        return np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0))
    if len(n) >= len(d):
        raise ValueError(
            f"entry {name} is not strictly proper (numerator degree {len(n) - 1} ≥ denominator degree "
            f"{len(d) - 1}); StateSpace has D = 0, so only strictly proper transfer functions are allowed"
        )
    a = d / d[0]
    bn = n / d[0]
    k = len(a) - 1
    A = np.zeros((k, k))
    A[0, :] = -a[1:]
    if k > 1:
        A[1:, :-1] = np.eye(k - 1)
    b = np.zeros((k, 1))
    b[0, 0] = 1.0
    c = np.zeros((1, k))
    c[0, k - len(bn) :] = bn
    return A, b, c


def tf2ss(num, den, dt: float, *, n_d: int = 0, minimal: bool = True, tol: float = 1e-9) -> StateSpace:
    """Continuous transfer-function matrix → discrete :class:`StateSpace` by zero-order hold.

    ``num[i][j]``, ``den[i][j]`` are coefficient lists in descending powers of s of the
    transfer function from input j to output i (python-control's convention); a SISO
    system may be given as two plain lists. Each entry is realised in controller
    canonical form, the entries are block-combined, reduced to a minimal realisation
    (in continuous time, if ``minimal``) and discretised with :func:`c2d`.

    Args:
        num, den: the transfer-function matrix. Each entry must be strictly proper.
            Products such as (5s+1)(3s+1) can be written ``polymul([5, 1], [3, 1])``.
        dt: sampling interval (> 0).
        n_d: the last ``n_d`` input columns are measured disturbances: they go into ``Bd``
            (as in (2.64) / (2.69), where d enters through its own transfer functions).
        minimal: remove uncontrollable/unobservable states (e.g. a denominator shared
            by a column of entries).
        tol: relative rank tolerance for the minimal realisation.

    Returns:
        Discrete :class:`StateSpace` with ``n_u = columns − n_d`` and ``Bd`` of width ``n_d``.

    Example:
        >>> sys = tf2ss([0.8], polymul([5, 1], [3, 1]), dt=1.0)   # 0.8/((5s+1)(3s+1)) of (2.64)
        >>> sys.n_x
        2
    """
    N_, D_ = _as_tf_matrix(num, den)
    n_y, n_cols = len(N_), len(N_[0])
    if isinstance(n_d, bool) or not isinstance(n_d, (int, np.integer)) or not 0 <= n_d < n_cols:
        raise ValueError(f"n_d must be an integer in [0, {n_cols - 1}] (number of input columns − 1), got {n_d!r}")
    blocks = []
    for i in range(n_y):
        for j in range(n_cols):
            A, b, c = _siso_controllable(N_[i][j], D_[i][j], f"[{i}][{j}]")
            blocks.append((i, j, A, b, c))
    n_x = sum(blk[2].shape[0] for blk in blocks)
    A = np.zeros((n_x, n_x))
    B = np.zeros((n_x, n_cols))
    C = np.zeros((n_y, n_x))
    pos = 0
    for i, j, a, b, c in blocks:
        k = a.shape[0]
        A[pos : pos + k, pos : pos + k] = a
        B[pos : pos + k, j : j + 1] = b
        C[i : i + 1, pos : pos + k] = c
        pos += k
    if minimal and n_x:
        A, B, C = _minimal(A, B, C, tol)
    n_u = n_cols - n_d
    if A.shape[0] == 0:
        raise ValueError("the transfer-function matrix is identically zero; nothing to realise")
    return c2d(A, B[:, :n_u], C, dt, Bd=B[:, n_u:] if n_d else None)


# --- augmented forms (Section 2.2.1) -------------------------------------------


def incremental(sys: StateSpace) -> StateSpace:
    """Augmented incremental (delta-input) model (2.2) / (2.58).

    State ``[x̄(t); u(t−1)]``, input ``δu(t) = u(t) − u(t−1)``::

        A = [[Ā, B̄], [0, I]],  B = [[B̄], [I]],  C = [C̄, 0],  Bd = [[B̄d], [0]].

    Returns:
        :class:`StateSpace` with n_x + n_u states, the same n_u, n_y, n_d and dt.
    """
    n_x, n_u, n_y, n_d = sys.n_x, sys.n_u, sys.n_y, sys.n_d
    A = jnp.block([[sys.A, sys.B], [jnp.zeros((n_u, n_x)), jnp.eye(n_u)]])
    B = jnp.concatenate([sys.B, jnp.eye(n_u)], axis=0)
    C = jnp.concatenate([sys.C, jnp.zeros((n_y, n_u))], axis=1)
    Bd = jnp.concatenate([sys.Bd, jnp.zeros((n_u, n_d))], axis=0)
    return StateSpace(A, B, C, dt=sys.dt, Bd=Bd if n_d else None)


def velocity(sys: StateSpace) -> StateSpace:
    """Velocity-form augmented model (2.14).

    State ``[δx̄(t); y(t)]``, input ``δu(t)``::

        A = [[Ā, 0], [C̄Ā, I]],  B = [[B̄], [C̄B̄]],  C = [0, I],  Bd = [[B̄d], [C̄B̄d]]

    (the disturbance, if any, then enters as its increment δd(t)).

    Returns:
        :class:`StateSpace` with n_x + n_y states.
    """
    n_x, n_y, n_d = sys.n_x, sys.n_y, sys.n_d
    A = jnp.block([[sys.A, jnp.zeros((n_x, n_y))], [sys.C @ sys.A, jnp.eye(n_y)]])
    B = jnp.concatenate([sys.B, sys.C @ sys.B], axis=0)
    C = jnp.concatenate([jnp.zeros((n_y, n_x)), jnp.eye(n_y)], axis=1)
    Bd = jnp.concatenate([sys.Bd, sys.C @ sys.Bd], axis=0)
    return StateSpace(A, B, C, dt=sys.dt, Bd=Bd if n_d else None)


# --- controllability / observability ------------------------------------------


def _reachable_basis(A: np.ndarray, B: np.ndarray, tol: float) -> np.ndarray:
    """Orthonormal basis (n, r) of the reachable subspace of (A, B), orthogonal staircase.

    Each step adds the directions of ``A @ (newest directions)`` orthogonal to those
    found so far; ranks are decided by SVD against ``tol · max(‖A‖, ‖B‖, 1)``, so
    nearly-equal Krylov vectors (poles close to 1 in discrete time) do not cause
    false rank drops as a plain controllability matrix would.
    """
    n = A.shape[0]
    if n == 0:
        return np.zeros((0, 0))
    scale = max(np.linalg.norm(A, 2), np.linalg.norm(B, 2) if B.size else 0.0, 1.0)
    thresh = tol * scale
    Q = np.zeros((n, 0))
    P = np.eye(n)  # orthonormal complement of span(Q)
    gen = B
    while P.shape[1] > 0 and gen.shape[1] > 0:
        proj = P.T @ gen
        U, s, _ = np.linalg.svd(proj, full_matrices=True)
        r = int(np.sum(s > thresh))
        if r == 0:
            break
        new = P @ U[:, :r]
        Q = np.concatenate([Q, new], axis=1)
        P = P @ U[:, r:]
        gen = A @ new
    return Q


def is_controllable(A, B, *, tol: float = 1e-9) -> bool:
    """True if (A, B) is controllable (reachable subspace of full dimension)."""
    A = as_matrix(A, "A")
    B = as_matrix(np.reshape(B, (-1, 1)) if np.ndim(B) == 1 else B, "B")
    if A.shape[0] != A.shape[1] or B.shape[0] != A.shape[0]:
        raise ValueError(f"A must be (n, n) and B (n, m); got {A.shape} and {B.shape}")
    return _reachable_basis(A, B, tol).shape[1] == A.shape[0]


def is_observable(A, C, *, tol: float = 1e-9) -> bool:
    """True if (C, A) is observable (the dual of :func:`is_controllable`).

    Args:
        A: (n, n); C: (p, n) (a 1-D C is read as one row).
        tol: relative rank tolerance.
    """
    A = as_matrix(A, "A")
    C = as_matrix(np.atleast_2d(C) if np.ndim(C) == 1 else C, "C")
    if A.shape[0] != A.shape[1] or C.shape[1] != A.shape[0]:
        raise ValueError(f"A must be (n, n) and C (p, n); got {A.shape} and {C.shape}")
    return _reachable_basis(A.T, C.T, tol).shape[1] == A.shape[0]


def _full_column_rank(M: np.ndarray, tol: float) -> bool:
    if M.shape[1] == 0:
        return True
    s = np.linalg.svd(M, compute_uv=False)
    return M.shape[0] >= M.shape[1] and s[-1] > tol * max(1.0, s[0])


def incremental_observable(sys: StateSpace, *, tol: float = 1e-9) -> bool:
    """Proposition 2.1: the incremental model (2.2) of ``sys`` is observable iff (C̄, Ā) is
    observable and ``[[Ā − I, B̄], [C̄, 0]]`` (2.6) has full column rank.

    Remark 2.1: this fails whenever n_u > n_y or B̄ lacks full column rank.
    """
    A, B, C = (np.asarray(M) for M in (sys.A, sys.B, sys.C))
    M = np.block([[A - np.eye(sys.n_x), B], [C, np.zeros((sys.n_y, sys.n_u))]])
    return is_observable(A, C, tol=tol) and _full_column_rank(M, tol)


def velocity_observable(sys: StateSpace, *, tol: float = 1e-9) -> bool:
    """Proposition 2.2: the velocity model (2.14) of ``sys`` is observable iff (C̄, Ā) is
    observable and ``[[Ā − I, 0], [C̄Ā, 0], [0, I]]`` (2.16) has full column rank."""
    A, C = np.asarray(sys.A), np.asarray(sys.C)
    n_x, n_y = sys.n_x, sys.n_y
    M = np.block([
        [A - np.eye(n_x), np.zeros((n_x, n_y))],
        [C @ A, np.zeros((n_y, n_y))],
        [np.zeros((n_y, n_x)), np.eye(n_y)],
    ])
    return is_observable(A, C, tol=tol) and _full_column_rank(M, tol)


# --- minimal realisation --------------------------------------------------------


def _minimal(A, B, C, tol):
    Q = _reachable_basis(A, B, tol)
    A, B, C = Q.T @ A @ Q, Q.T @ B, C @ Q
    P = _reachable_basis(A.T, C.T, tol)
    return P.T @ A @ P, P.T @ B, C @ P


def minimal_realization(sys: StateSpace, tol: float = 1e-9) -> StateSpace:
    """Remove uncontrollable (from [B, Bd]) and unobservable states by orthogonal projection.

    The reachable subspace of (A, [B Bd]) is found by an orthogonal staircase, then the
    observable subspace of the reduced system; the result has the same Markov
    parameters ``C Aⁱ B`` and ``C Aⁱ Bd`` (to rounding) and the same ``dt``.

    Args:
        sys: a concrete (not traced) :class:`StateSpace`.
        tol: relative rank tolerance.
    """
    A, B, C, Bd = (np.asarray(M) for M in (sys.A, sys.B, sys.C, sys.Bd))
    n_u = sys.n_u
    Am, Bm, Cm = _minimal(A, np.concatenate([B, Bd], axis=1), C, tol)
    if Am.shape[0] == 0:
        raise ValueError("sys has no controllable and observable states (zero transfer function)")
    return StateSpace(Am, Bm[:, :n_u], Cm, dt=sys.dt, Bd=Bm[:, n_u:] if sys.n_d else None)


# --- linearisation and Markov parameters ---------------------------------------


def linearize(f: Callable, x_s, u_s):
    """Jacobians of a continuous right-hand side ``dx/dt = f(x, u)`` at (x_s, u_s).

    Args:
        f: ``f(x, u) -> (n_x,)``, written in JAX.
        x_s: (n_x,) operating state; u_s: (n_u,) operating input (need not be a steady
            state, but usually is).

    Returns:
        ``(A_c, B_c)`` = (∂f/∂x, ∂f/∂u), shapes (n_x, n_x) and (n_x, n_u), by ``jax.jacfwd``.

    Example:
        >>> A_c, B_c = linearize(lambda x, u: -x**2 + u, jnp.array([1.0]), jnp.array([1.0]))
    """
    x_s = jnp.atleast_1d(jnp.asarray(x_s, dtype=jnp.result_type(float)))
    u_s = jnp.atleast_1d(jnp.asarray(u_s, dtype=jnp.result_type(float)))
    if x_s.ndim != 1 or u_s.ndim != 1:
        raise ValueError(f"x_s and u_s must be 1-D, got shapes {x_s.shape} and {u_s.shape}")
    out = jax.eval_shape(f, x_s, u_s)
    if out.shape != x_s.shape:
        raise ValueError(f"f(x, u) must return shape {x_s.shape} (same as x_s), got {out.shape}")
    A_c, B_c = jax.jacfwd(f, argnums=(0, 1))(x_s, u_s)
    return A_c, B_c


def markov(A, B, C, n: int) -> jax.Array:
    """Markov parameters ``C Aⁱ B``, i = 0..n−1, of raw matrices (1.12)/(5.13).

    Args:
        A: (n_x, n_x); B: (n_x, n_u); C: (n_y, n_x) (arrays, may be traced).
        n: how many (static Python int ≥ 1).

    Returns:
        (n, n_y, n_u) array, by one ``lax.scan`` over the powers of A.

    Example:
        >>> markov([[0.5]], [[1.0]], [[2.0]], 3)[:, 0, 0]
        Array([2. , 1. , 0.5], dtype=float64)
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    A, B, C = (_as_float(M) for M in (A, B, C))

    def step(X, _):
        return A @ X, C @ X

    _, M = jax.lax.scan(step, B, None, length=int(n))
    return M


def _as_float(M) -> jax.Array:
    M = jnp.asarray(M)
    return M if jnp.issubdtype(M.dtype, jnp.floating) else M.astype(jnp.result_type(float))


def markov_parameters(sys: StateSpace, n: int, *, disturbance: bool = False) -> jax.Array:
    """Markov parameters ``C Aⁱ B`` for i = 0..n−1 (``C Aⁱ Bd`` if ``disturbance``).

    Args:
        sys: the model; n: how many (static Python int ≥ 1).

    Returns:
        (n, n_y, n_u) array (n_d in place of n_u if ``disturbance``), :func:`markov` of
        ``(sys.A, sys.B or sys.Bd, sys.C)``.
    """
    return markov(sys.A, sys.Bd if disturbance else sys.B, sys.C, n)
