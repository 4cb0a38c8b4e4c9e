"""Continuous transfer-function matrices to discrete models: :func:`tf2ss` and :func:`polymul`.

Design-time NumPy (concrete coefficients); the realisation is discretised with :func:`c2d`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .forms import minimal_realization
from .statespace import StateSpace, c2d

__all__ = ["tf2ss", "polymul"]


def polymul(*factors) -> list[float]:
    """Product of polynomials in descending powers, e.g. ``polymul([5, 1], [3, 1]) == [15, 8, 1]``.

    For writing denominators such as (5s+1)(3s+1) of (2.64) in :func:`tf2ss`.

    Example:
        >>> polymul([5, 1], [3, 1])                 # (5s + 1)(3s + 1)
        [15.0, 8.0, 1.0]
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
    n_u = n_cols - n_d
    if n_x == 0:
        raise ValueError("the transfer-function matrix is identically zero; nothing to realise")
    cont = StateSpace(A, B[:, :n_u], C, dt=dt, Bd=B[:, n_u:] if n_d else None)
    if minimal:
        cont = minimal_realization(cont, tol)
    return c2d(cont.A, cont.B, cont.C, dt, Bd=cont.Bd if n_d else None)
