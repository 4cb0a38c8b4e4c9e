"""Design-time validation shared by every module (raised in Python, before tracing).

Errors name the argument and say how to fix it, in the manner of python-control's
``_check_shape``. The ``as_*`` validators run on concrete values only (``concrete`` tells
whether a value is); ``weight``, ``lifted_weight`` and ``positive_vector`` also accept
traced values (validated when concrete, else only shape-checked).
"""

from __future__ import annotations

import os
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np


def as_matrix(value, name: str, *, shape: tuple[int, ...] | None = None, ndim: int = 2) -> np.ndarray:
    """Return ``value`` as a finite float64 NumPy array of ``ndim`` dims (and ``shape``)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be array-like of numbers, got {type(value).__name__}") from exc
    if arr.ndim == 0 and ndim == 2:
        arr = arr.reshape(1, 1)
    if arr.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-D, got shape {arr.shape}")
    if shape is not None and arr.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf; pass finite values")
    return arr


def as_weight(value, n: int, name: str, *, definite: bool = False, tol: float = 1e-10) -> np.ndarray:
    """Weight or covariance as an (n, n) symmetric PSD (PD if ``definite``) matrix.

    Accepts a scalar (times I), a length-n vector (diagonal) or an (n, n) matrix.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a scalar, vector or matrix of numbers") from exc
    if arr.ndim == 0:
        mat = float(arr) * np.eye(n)
    elif arr.ndim == 1:
        if arr.shape[0] != n:
            raise ValueError(f"{name} as a vector must have length {n}, got {arr.shape[0]}")
        mat = np.diag(arr)
    elif arr.ndim == 2:
        if arr.shape != (n, n):
            raise ValueError(f"{name} must be ({n}, {n}), got {arr.shape}")
        mat = arr
    else:
        raise ValueError(f"{name} must be a scalar, a vector or a matrix, got {arr.ndim}-D")
    if not np.all(np.isfinite(mat)):
        raise ValueError(f"{name} contains NaN or inf")
    scale = max(1.0, float(np.max(np.abs(mat)))) if mat.size else 1.0
    if not np.allclose(mat, mat.T, atol=tol * scale, rtol=0.0):
        raise ValueError(f"{name} must be symmetric; pass (M + M.T) / 2")
    if n:
        try:
            eig_min = float(np.min(np.linalg.eigvalsh(0.5 * (mat + mat.T))))
        except np.linalg.LinAlgError as exc:  # e.g. entries near the float64 overflow
            raise ValueError(f"{name}: its eigenvalues cannot be computed (entries up to "
                             f"{scale:.3g}); scale it to a moderate size") from exc
        if definite and eig_min <= tol * scale:
            raise ValueError(f"{name} must be positive definite (smallest eigenvalue {eig_min:.3g})")
        if eig_min < -tol * scale:
            raise ValueError(f"{name} must be positive semidefinite (smallest eigenvalue {eig_min:.3g})")
    return 0.5 * (mat + mat.T)


def weight(value, n: int, name: str, definite: bool = False) -> jax.Array:
    """Weight or covariance as an (n, n) jnp matrix, safe inside a trace.

    Concrete values are validated by :func:`as_weight` (symmetric PSD, PD if
    ``definite``); a traced value is only shape-checked and built with jnp: a scalar
    times I, a length-n vector as the diagonal, or an (n, n) matrix, symmetrised.

    Example:
        >>> weight([1.0, 2.0], 2, "Q")
        Array([[1., 0.],
               [0., 2.]], dtype=float64)
    """
    conc = concrete(value)
    if conc is not None:
        return jnp.asarray(as_weight(conc[0], n, name, definite=definite))
    arr = jnp.asarray(value)
    if arr.ndim == 0:
        return arr * jnp.eye(n, dtype=arr.dtype)
    if arr.ndim == 1:
        if arr.shape[0] != n:
            raise ValueError(f"{name} as a vector must have length {n}, got {arr.shape[0]}")
        return jnp.diag(arr)
    if arr.shape != (n, n):
        raise ValueError(f"{name} must be ({n}, {n}), got {arr.shape}")
    return 0.5 * (arr + arr.T)


def lifted_weight(value, n: int, N: int, name: str, definite: bool = False) -> jax.Array:
    """Lifted weight (N n, N n) over a batch of N steps, safe inside a trace.

    A per-step weight (scalar, (n,) or (n, n), as :func:`weight`) gives kron(I_N, W);
    an (N n, N n) matrix is taken as the lifted weight itself (for N > 1; with N = 1
    the two readings coincide).

    Example:
        >>> lifted_weight(2.0, 1, 3, "S")
        Array([[2., 0., 0.],
               [0., 2., 0.],
               [0., 0., 2.]], dtype=float64)
    """
    n = as_positive_int(n, "n")
    N = as_positive_int(N, "N")
    try:
        shape = np.shape(value)
    except ValueError:  # a ragged list: ``weight`` names it
        shape = None
    if N > 1 and shape == (N * n, N * n):
        return weight(value, N * n, name, definite)
    return jnp.kron(jnp.eye(N), weight(value, n, name, definite))


def positive_vector(value, n: int, name: str) -> jax.Array:
    """Diagonal weight (e.g. the slack weight E) as a positive (n,) jnp vector.

    A scalar is repeated n times. Concrete values must be finite and > 0 (ValueError
    naming ``name``); a traced value is only shape-checked.

    Example:
        >>> positive_vector(100.0, 2, "E")
        Array([100., 100.], dtype=float64)
    """
    conc = concrete(value)
    arr = jnp.asarray(value if conc is None else conc[0])
    if arr.ndim == 0:
        arr = jnp.full(n, arr, dtype=arr.dtype)
    if arr.shape != (n,):
        raise ValueError(f"{name} must be a positive finite scalar or ({n},) vector (a diagonal "
                         f"weight), got shape {tuple(arr.shape)}")
    if conc is not None and not (np.all(np.isfinite(np.asarray(arr))) and np.all(np.asarray(arr) > 0)):
        raise ValueError(f"{name} must be a positive finite scalar or ({n},) vector (a diagonal "
                         "weight); pass entries > 0")
    return arr


def as_bounds(bounds, n: int, name: str) -> tuple[np.ndarray, np.ndarray]:
    """``None`` or ``(lo, hi)`` with scalars or length-n vectors (±inf allowed) → two (n,) arrays."""
    if bounds is None:
        return np.full(n, -np.inf), np.full(n, np.inf)
    try:
        lo, hi = bounds
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a pair (lo, hi) or None") from exc
    out = []
    for side, v in (("lo", lo), ("hi", hi)):
        fill = -np.inf if side == "lo" else np.inf
        arr = np.full(n, fill) if v is None else np.asarray(v, dtype=np.float64)
        if arr.ndim == 0:
            arr = np.full(n, float(arr))
        if arr.shape != (n,):
            raise ValueError(f"{name} {side} must be a scalar or have length {n}, got shape {arr.shape}")
        if np.any(np.isnan(arr)):
            raise ValueError(f"{name} {side} contains NaN")
        out.append(arr)
    if np.any(out[0] > out[1]):
        raise ValueError(f"{name}: lo > hi at index {int(np.argmax(out[0] > out[1]))}; swap or fix the bounds")
    return out[0], out[1]


def as_positive_int(value, name: str, *, minimum: int = 1) -> int:
    """The one integer rule for counts and sizes: a Python ``int`` or NumPy integer ≥
    ``minimum``, returned as ``int``.

    Rejected with a TypeError naming ``name``: ``bool`` (``True`` is not a count) and
    every float, also an integral one such as ``2.0`` (a float count is usually a
    computed value that was meant to be rounded, which the caller should do explicitly).

    Example:
        >>> as_positive_int(np.int64(3), "n")
        3
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        hint = "; round it explicitly, e.g. round(x)" if isinstance(value, (float, np.floating)) else ""
        raise TypeError(f"{name} must be an integer, got {type(value).__name__} {value!r}{hint}")
    if value < minimum:
        raise ValueError(f"{name} must be ≥ {minimum}, got {value}")
    return int(value)


def as_key(key, name: str = "key"):
    """A PRNG key: ``jax.random.key(...)`` or legacy ``jax.random.PRNGKey(...)`` keys pass
    unchanged (also traced ones); a Python or NumPy integer seed becomes
    ``jax.random.key(seed)`` (the same random stream as ``PRNGKey(seed)``). Anything else
    (a float, bool, string, an array of several keys) is a TypeError naming ``name``.

    Example:
        >>> as_key(0).dtype
        key<fry>
    """
    if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
        return jax.random.key(int(key))
    if isinstance(key, np.ndarray):
        key = jnp.asarray(key)
    if isinstance(key, (jax.Array, jax.core.Tracer)):
        dtype = key.dtype
        if jnp.issubdtype(dtype, jax.dtypes.prng_key) and key.shape == ():
            return key
        if dtype == jnp.uint32 and key.shape == (2,):
            return key
    raise TypeError(f"{name} must be a PRNG key (jax.random.key(seed)) or an integer seed, got "
                    f"{type(key).__name__}{' of shape ' + str(key.shape) if hasattr(key, 'shape') else ''}")


class Float32Warning(UserWarning):
    """jilmpc used with ``jax_enable_x64`` off: arrays are float32 and the QP degrades."""


_X64_WARNED = []


def check_x64() -> None:
    """Warn once per process (:class:`Float32Warning`) when JAX's x64 mode is off.

    Called by the entry points (simulate, tune, the plant constructors); the numerics are
    written for float64 (QP tolerances, Riccati solutions, lifted matrices).
    """
    if jax.config.jax_enable_x64 or _X64_WARNED:
        return
    _X64_WARNED.append(True)
    # point the warning at the user's line: skip the frames of jilmpc, equinox and jax
    internal = tuple(os.path.dirname(sys.modules[m].__file__) + os.sep
                     for m in ("jilmpc", "equinox", "jax") if m in sys.modules)
    level, frame = 1, sys._getframe(1)
    while frame is not None and frame.f_code.co_filename.startswith(internal):
        level, frame = level + 1, frame.f_back
    warnings.warn("jilmpc runs in float32 because JAX's x64 mode is off; the QP and the "
                  "estimators lose accuracy (e.g. QP steps end at MAX_ITER). Call "
                  'jax.config.update("jax_enable_x64", True) before creating any array.',
                  Float32Warning, stacklevel=level + 1)


def concrete(*xs):
    """NumPy copies of ``xs`` if every one is concrete, else ``None`` (inside a trace).

    A value that is not numeric (a string, a ragged list) is passed through unconverted,
    so that the validator the caller runs next raises its TypeError naming the argument.
    """
    out = []
    for x in xs:
        if isinstance(x, jax.core.Tracer):
            return None
        try:
            out.append(np.asarray(x, dtype=np.float64))
        except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
            return None
        except (TypeError, ValueError):
            out.append(x)
    return out


def psd_sqrt(M: jax.Array) -> jax.Array:
    """A factor S with S Sᵀ = M for a symmetric PSD M (eigen-decomposition; PSD allowed)."""
    if M.shape[0] == 0:
        return M
    w, V = jnp.linalg.eigh(0.5 * (M + M.T))
    return V * jnp.sqrt(jnp.clip(w, 0.0))[None, :]


CPU_POOL_THREADS = 4


def widen_cpu_pool(threads: int = CPU_POOL_THREADS) -> None:
    """Size XLA's CPU intra-op thread pool to at least ``threads`` (``PJRT_NPROC``), unless set.

    Why: the deadlock that :func:`after` avoids needs as many batched LAPACK calls ready at
    once as the pool has threads, and XLA sizes the pool from the core count (2 on a 2-core
    runner, where two independent vmapped factorisations anywhere in a program can hang it).
    With 4 threads, 4 would have to be ready together; the library orders its own calls with
    :func:`after`, so what is left are gradients and user code. A machine with 4 or more
    cores keeps XLA's default; a wider pool is slower on 2 cores (README, "Fixed — CI
    stalled"). The setting takes effect only if it is made before jax starts its CPU backend
    (the first array), and child processes inherit it; an explicit ``PJRT_NPROC`` is left
    alone. ``import jilmpc`` calls it; a script that starts jax before importing jilmpc can
    set ``PJRT_NPROC`` itself.
    """
    os.environ.setdefault("PJRT_NPROC", str(max(int(threads), os.cpu_count() or 1)))


def after(x, dep):
    """``x`` (any pytree), made to depend on ``dep``; numerically ``x`` exactly (public: ``jl.after``).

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

    Example:
        >>> M, M2 = 2.0 * jnp.eye(2), jnp.diag(jnp.array([1.0, 3.0]))
        >>> L = jnp.linalg.cholesky(M)
        >>> w = jnp.linalg.eigvalsh(after(M2, L))      # eigh starts after the Cholesky
        >>> np.round(w, 6)
        Array([1., 3.], dtype=float64)
    """
    leaves = [jnp.ravel(a)[:1] for a in jax.tree.leaves(dep)]
    s = jnp.sum(jnp.concatenate(leaves)) if leaves else jnp.zeros(())
    s = jnp.where(jnp.isfinite(s), s, 0.0)

    def tie(a):
        a = jnp.asarray(a)
        return a + (0.0 * s).astype(a.dtype) if jnp.issubdtype(a.dtype, jnp.inexact) else a

    return jax.tree.map(tie, x)
