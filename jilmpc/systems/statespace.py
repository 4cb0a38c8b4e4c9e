"""Discrete state-space models: :class:`StateSpace`, zero-order-hold :func:`c2d` and the
Van Loan discretisation :func:`van_loan` of a continuous white-noise covariance.

Pure JAX: ``c2d`` and ``van_loan`` can be traced in the matrices.
"""

from __future__ import annotations

import numbers

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

__all__ = ["StateSpace", "c2d", "van_loan"]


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


def van_loan(Ac, Qc, dt: float) -> jax.Array:
    """Discrete covariance of continuous white noise, Q_d = ∫₀^dt e^{A τ} Q_c e^{Aᵀ τ} dτ.

    Van Loan's method: with M = [[−A, Q_c], [0, Aᵀ]] dt and E = expm(M),
    Q_d = E₂₂ᵀ E₁₂ (E₂₂ = e^{Aᵀ dt}), returned symmetrised. Traceable in Ac, Qc.

    Args:
        Ac: (n, n) continuous state matrix; Qc: (n, n) spectral density of the noise
            (per unit time); dt: sampling interval (> 0).

    Returns:
        (n, n) Q_d.

    Example:
        >>> van_loan([[-1.0]], [[2.0]], 0.5)   # q (1 − e^{2 a dt}) / (−2 a) = 1 − e^{−1}
        Array([[0.63212056]], dtype=float64)
    """
    Ac = jnp.asarray(Ac, dtype=jnp.result_type(float))
    Qc = jnp.asarray(Qc, dtype=jnp.result_type(float))
    if Ac.ndim != 2 or Ac.shape[0] != Ac.shape[1]:
        raise ValueError(f"Ac must be a square (n, n) matrix, got shape {tuple(Ac.shape)}")
    n = Ac.shape[0]
    if Qc.shape != (n, n):
        raise ValueError(f"Qc must be ({n}, {n}) like Ac, got shape {tuple(Qc.shape)}")
    if isinstance(dt, bool) or not isinstance(dt, numbers.Real) or not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite real number > 0, got {dt!r}")
    M = jnp.block([[-Ac, Qc], [jnp.zeros((n, n)), Ac.T]])
    E = jsl.expm(M * dt)
    Qd = E[n:, n:].T @ E[:n, n:]
    return 0.5 * (Qd + Qd.T)
