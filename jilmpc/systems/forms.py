"""Augmented forms and structural tests: :func:`incremental` (2.2), :func:`velocity` (2.14),
their observability tests (Propositions 2.1 / 2.2, Remark 2.1), :func:`is_controllable`,
:func:`is_observable`, :func:`minimal_realization` (orthogonal staircase) and
:func:`observable_form` (observable canonical form of a SISO model).

``incremental`` and ``velocity`` are pure JAX; the tests and realisations work on
concrete values in NumPy.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._misc import as_matrix
from .statespace import StateSpace

__all__ = [
    "incremental",
    "velocity",
    "is_observable",
    "is_controllable",
    "incremental_observable",
    "velocity_observable",
    "minimal_realization",
    "observable_form",
]


# --- augmented forms (Section 2.2.1) -------------------------------------------


def incremental(sys: StateSpace) -> StateSpace:
    """Augmented incremental (delta-input) model (2.2) / (2.58).

    State ``[x̄(t); u(t−1)]``, input ``δu(t) = u(t) − u(t−1)``::

        A = [[Ā, B̄], [0, I]],  B = [[B̄], [I]],  C = [C̄, 0],  Bd = [[B̄d], [0]].

    Returns:
        :class:`StateSpace` with n_x + n_u states, the same n_u, n_y, n_d and dt.

    Example:
        >>> inc = incremental(jl.StateSpace([[0.9]], [[1.0]], [[1.0]]))
        >>> np.asarray(inc.A), np.asarray(inc.B), np.asarray(inc.C)
        (array([[0.9, 1. ],
               [0. , 1. ]]), array([[1.],
               [1.]]), array([[1., 0.]]))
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

    Example:
        >>> vel = velocity(jl.StateSpace([[0.9]], [[1.0]], [[2.0]]))
        >>> np.asarray(vel.A), np.asarray(vel.B), np.asarray(vel.C)
        (array([[0.9, 0. ],
               [1.8, 1. ]]), array([[1.],
               [2.]]), array([[0., 1.]]))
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
    """True if (A, B) is controllable (reachable subspace of full dimension).

    Example:
        >>> is_controllable([[1.0, 1.0], [0.0, 1.0]], [0.0, 1.0])   # a double integrator
        True
        >>> is_controllable(np.eye(2), [1.0, 0.0])                  # the second state is unreachable
        False
    """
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

    Example:
        >>> is_observable([[1.0, 1.0], [0.0, 1.0]], [1.0, 0.0])     # position sees velocity
        True
        >>> is_observable(np.eye(2), [1.0, 0.0])
        False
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

    Example:
        >>> incremental_observable(jl.StateSpace([[0.9]], [[1.0]], [[1.0]]))
        True
        >>> incremental_observable(jl.StateSpace([[0.9]], [[1.0, 1.0]], [[1.0]]))   # n_u > n_y
        False
    """
    A, B, C = (np.asarray(M) for M in (sys.A, sys.B, sys.C))
    M = np.block([[A - np.eye(sys.n_x), B], [C, np.zeros((sys.n_y, sys.n_u))]])
    return bool(is_observable(A, C, tol=tol) and _full_column_rank(M, tol))


def velocity_observable(sys: StateSpace, *, tol: float = 1e-9) -> bool:
    """Proposition 2.2: the velocity model (2.14) of ``sys`` is observable iff (C̄, Ā) is
    observable and ``[[Ā − I, 0], [C̄Ā, 0], [0, I]]`` (2.16) has full column rank.

    Example:
        >>> velocity_observable(jl.StateSpace([[0.9]], [[1.0]], [[1.0]]))
        True
        >>> velocity_observable(jl.StateSpace(np.diag([0.5, 0.8]), [[1.0], [1.0]], [[1.0, 0.0]]))
        False
    """
    A, C = np.asarray(sys.A), np.asarray(sys.C)
    n_x, n_y = sys.n_x, sys.n_y
    M = np.block([
        [A - np.eye(n_x), np.zeros((n_x, n_y))],
        [C @ A, np.zeros((n_y, n_y))],
        [np.zeros((n_y, n_x)), np.eye(n_y)],
    ])
    return bool(is_observable(A, C, tol=tol) and _full_column_rank(M, tol))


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

    Example:
        >>> sys = jl.StateSpace([[0.5, 0.0], [0.0, 0.8]], [[1.0], [0.0]], [[1.0, 1.0]])
        >>> m = minimal_realization(sys)          # the pole at 0.8 is not reachable from u
        >>> m.n_x, np.round(m.A, 6), np.round(m.C @ m.B, 6)
        (1, Array([[0.5]], dtype=float64), Array([[1.]], dtype=float64))
    """
    A, B, C, Bd = (np.asarray(M) for M in (sys.A, sys.B, sys.C, sys.Bd))
    n_u = sys.n_u
    Am, Bm, Cm = _minimal(A, np.concatenate([B, Bd], axis=1), C, tol)
    if Am.shape[0] == 0:
        raise ValueError("sys has no controllable and observable states (zero transfer function)")
    return StateSpace(Am, Bm[:, :n_u], Cm, dt=sys.dt, Bd=Bm[:, n_u:] if sys.n_d else None)


# --- observable canonical form ---------------------------------------------------


def observable_form(sys: StateSpace) -> StateSpace:
    """Observable canonical form of a discrete SISO system: x(t+1) = A x + b u, y = x_1.

    A = [[−a1, 1, 0, …], [−a2, 0, 1, …], …, [−an, 0, …, 0]] with det(zI − A) =
    zⁿ + a1 zⁿ⁻¹ + … + an, C = [1, 0, …, 0], and b from the Markov parameters h_k = C A^{k−1} B:
    b_k = h_k + Σ_{j<k} a_j h_{k−j}. Same transfer function; the first state is the output,
    so a state covariance such as diag(0.1, 0.1) of §4.4.1 is in output units.

    Args:
        sys: a concrete SISO :class:`StateSpace` (n_u = n_y = 1).

    Returns:
        :class:`StateSpace` with the same dt and Markov parameters (to rounding).

    Example:
        >>> observable_form(StateSpace([[0.5, 0.0], [1.0, 0.2]], [1.0, 0.0], [0.0, 1.0])).C
        Array([[1., 0.]], dtype=float64)
    """
    A, B, C = (np.asarray(a, dtype=np.float64) for a in (sys.A, sys.B, sys.C))
    if B.shape[1] != 1 or C.shape[0] != 1:
        raise ValueError("observable_form needs a SISO system (n_u = n_y = 1)")
    n = A.shape[0]
    a = np.real(np.poly(A))[1:]
    h = [(C @ np.linalg.matrix_power(A, k) @ B).item() for k in range(n)]
    b = [h[k] + sum(a[j] * h[k - 1 - j] for j in range(k)) for k in range(n)]
    Ao = np.zeros((n, n))
    Ao[:, 0] = -a
    Ao[:-1, 1:] = np.eye(n - 1)
    return StateSpace(Ao, np.array(b)[:, None], np.eye(1, n), dt=sys.dt)
