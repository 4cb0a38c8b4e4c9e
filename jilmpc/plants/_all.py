"""Plants for closed-loop simulation: the plant protocol, linear plants with
disturbances and noise, and ODE plants integrated with diffrax.

Protocol (every plant is an ``eqx.Module``; all methods jit/vmap-able):
  plant.N, plant.n_u, plant.n_y, plant.n_d, plant.dt      static sizes
  plant.reset(key, k) -> state          batch k (1-based, may be traced) at t = 0;
                                        draws that batch's noise/disturbances
  plant.output(state, t) -> (y_meas, y_true)   (n_y,) each, t in 0..N
  plant.measured_disturbance(state, t) -> (n_d,)
  plant.step(state, u, t) -> state      advance t -> t+1, u (n_u,) held (ZOH)
"""

from __future__ import annotations

# --- linear plants, disturbances, noise --------------------------------------

# isort: split
from collections.abc import Sequence  # noqa: E402

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from .._misc import as_matrix, as_positive_int, concrete, psd_sqrt  # noqa: E402  # noqa: E402
from ..estimation import Noise  # noqa: E402
from ..systems import StateSpace, tf2ss  # noqa: E402
from .base import AbstractPlant, open_loop  # noqa: E402


def from_batch(k: int) -> slice:
    """Batch rule "batch k and every later one", e.g. ``Disturbance(..., batches=from_batch(8))``."""
    return slice(as_positive_int(k, "k"), None)


def _batch_rule(batches) -> tuple:
    """Normalise a batch rule to a hashable tuple: ('all',), ('in', ks) or ('range', a, b)."""
    if batches is None:
        return ("all",)
    if isinstance(batches, (slice, range)):
        if batches.step not in (None, 1):
            raise ValueError("batches as a slice/range must have step 1")
        start = 1 if batches.start is None else as_positive_int(batches.start, "batches.start")
        stop = 0 if batches.stop is None else as_positive_int(batches.stop, "batches.stop")
        return ("range", start, stop)
    if isinstance(batches, (int, np.integer)) and not isinstance(batches, bool):
        return ("in", (as_positive_int(batches, "batches"),))
    if isinstance(batches, Sequence) or isinstance(batches, np.ndarray):
        ks = tuple(sorted({as_positive_int(int(b) if isinstance(b, np.integer) else b, "batches[i]")
                           for b in batches}))
        if not ks:
            raise ValueError("batches is empty; pass None for every batch")
        return ("in", ks)
    raise TypeError(
        "batches must be None (every batch), a batch number, a sequence of batch numbers, or "
        f"slice(start, stop) / from_batch(k) for a range; got {type(batches).__name__}"
    )


def _active(rule: tuple, k) -> jax.Array:
    """Is a disturbance with batch rule ``rule`` present in batch k (1-based, may be traced)?"""
    k = jnp.asarray(k)
    if rule[0] == "all":
        return jnp.asarray(True)
    if rule[0] == "in":
        return jnp.any(k == jnp.asarray(rule[1]))
    _, start, stop = rule
    on = k >= start
    return on & (k < stop) if stop else on


def _split_proper(num, den, name: str):
    """(num, den) → (D, strictly proper num, den): D = lim_{s→∞} num/den."""
    n = np.trim_zeros(np.atleast_1d(np.asarray(num, dtype=np.float64)), "f")
    d = np.trim_zeros(np.atleast_1d(np.asarray(den, dtype=np.float64)), "f")
    if d.size == 0:
        raise ValueError(f"{name}: the denominator is zero")
    if n.size == 0:
        return 0.0, None, d
    if n.size > d.size:
        raise ValueError(f"{name}: improper transfer function (numerator degree > denominator degree)")
    if n.size < d.size:
        return 0.0, n, d
    D = n[0] / d[0]
    rest = np.trim_zeros((n - D * d)[1:], "f")
    return float(D), (rest if rest.size and np.any(rest) else None), d


class Disturbance(eqx.Module):
    """A disturbance signal d_k(t), switched per batch, optionally filtered, added to a plant.

    The per-batch signal is a step (``signal`` a scalar: size ``signal`` from sample ``at`` on)
    or an arbitrary profile (``signal`` an (N+1,) array of d(t), t = 0..N). It passes through
    its own continuous transfer function ``through = (num, den)`` (descending powers of s),
    discretised by zero-order hold at the plant's sampling interval with zero initial state
    at the start of every batch (``None``: no filter), and enters

    * ``channel="output"``: y(t) += direction · s(t) (``direction`` (n_y,), default all ones);
    * ``channel="state"``: x(t+1) += direction · s(t) (``direction`` (n_x,); default the i-th
      column of the plant's Bd for the i-th state disturbance without a direction).

    ``batches`` says in which batches it is present: ``None`` (every batch: repetitive),
    a batch number or a list (e.g. ``11``: non-repetitive, only batch 11), or a range
    ``slice(8, None)`` / :func:`from_batch` ``(8)`` (batch 8 on). ``measured=True`` makes the
    filtered signal s(t) available through ``plant.measured_disturbance``.

    Thesis cases (dt the plant's): (2.64) ``Disturbance(d1, through=([0.2], [2, 1]))``,
    ``Disturbance(d2, through=([0.2], [3, 1]), batches=11)``; (2.69)
    ``Disturbance(d, through=([3], [200, 30, 1]), batches=11)`` on both outputs; Ch. 3
    ``Disturbance(2.0, through=([1], [3, 1]), batches=7)``; (4.69)
    ``Disturbance(5.0, at=35, through=([1], [5, 1]), batches=[14, 15])``.

    Example:
        >>> d2 = Disturbance(1.0, at=40, through=([0.2], [3, 1]), batches=11)
    """

    signal: jax.Array
    direction: jax.Array | None
    at: int = eqx.field(static=True)
    through: tuple | None = eqx.field(static=True)
    channel: str = eqx.field(static=True)
    batches: tuple = eqx.field(static=True)
    measured: bool = eqx.field(static=True)

    def __init__(self, signal=1.0, *, at: int = 0, through=None, channel: str = "output",
                 direction=None, batches=None, measured: bool = False):
        sig = jnp.asarray(signal, dtype=float)
        if sig.ndim > 1:
            raise ValueError(f"signal must be a scalar step size or a 1-D (N+1,) profile, got shape {sig.shape}")
        conc = concrete(sig)
        if conc is not None and not np.all(np.isfinite(conc[0])):
            raise ValueError("signal contains NaN or inf")
        self.signal = sig
        if isinstance(at, bool) or not isinstance(at, (int, np.integer)) or at < 0:
            raise ValueError(f"at must be a sample index ≥ 0 (the step starts at y(at)), got {at!r}")
        self.at = int(at)
        if through is not None:
            try:
                num, den = through
            except (TypeError, ValueError) as exc:
                raise TypeError("through must be None or a pair (num, den) of coefficient lists") from exc
            _split_proper(num, den, "through")  # validates
            through = (tuple(float(c) for c in np.atleast_1d(num)), tuple(float(c) for c in np.atleast_1d(den)))
        self.through = through
        if channel not in ("output", "state"):
            raise ValueError(f"channel must be 'output' or 'state', got {channel!r}")
        self.channel = channel
        self.direction = None if direction is None else jnp.asarray(
            as_matrix(direction, "direction", ndim=1) if concrete(direction) is not None else direction,
            dtype=float)
        self.batches = _batch_rule(batches)
        self.measured = bool(measured)

    @classmethod
    def step(cls, size, at: int = 0, **kwargs) -> Disturbance:
        """A step of ``size`` from sample ``at`` on (same keywords as the constructor)."""
        return cls(size, at=at, **kwargs)

    def active(self, k) -> jax.Array:
        """True in the batches where this disturbance is present (k 1-based, may be traced)."""
        return _active(self.batches, k)

    def profile(self, N: int) -> jax.Array:
        """The raw signal d(t), t = 0..N, shape (N+1,)."""
        if self.signal.ndim == 0:
            return jnp.where(jnp.arange(N + 1) >= self.at, self.signal, 0.0)
        if self.signal.shape[0] != N + 1:
            raise ValueError(f"a disturbance profile must have N+1 = {N + 1} samples (t = 0..N), "
                             f"got {self.signal.shape[0]}")
        return self.signal

    def response(self, N: int, dt: float) -> jax.Array:
        """The signal s(t) entering the plant, t = 0..N: the profile through ``through`` (ZOH at dt)."""
        d = self.profile(N)
        if self.through is None:
            return d
        D, num, den = _split_proper(*self.through, "through")
        out = D * d
        if num is None:
            return out
        f = tf2ss(list(num), list(den), dt, minimal=False)

        def body(x, dt_):
            return f.A @ x + f.B[:, 0] * dt_, f.C[0] @ x

        _, s = jax.lax.scan(body, jnp.zeros(f.n_x), d)
        return out + s



def _assemble_disturbances(disturbances, N, dt, n_x, n_y, Bd):
    """Responses of the disturbances (zero batch rules applied later) and their batch rules."""
    out, out_rules, st, st_rules, meas, meas_rules = [], [], [], [], [], []
    bd_col = 0
    for i, d in enumerate(disturbances):
        s = d.response(N, dt)  # (N+1,)
        if d.channel == "output":
            dirn = jnp.ones(n_y) if d.direction is None else d.direction
            if dirn.shape != (n_y,):
                raise ValueError(f"disturbances[{i}].direction must have n_y = {n_y} entries for an "
                                 f"output disturbance, got shape {dirn.shape}")
            out.append(s[:, None] * dirn[None, :])
            out_rules.append(d.batches)
        else:
            if d.direction is None:
                if bd_col >= Bd.shape[1]:
                    raise ValueError(
                        f"disturbances[{i}] is a state disturbance without direction, but the plant's "
                        f"Bd has only {Bd.shape[1]} column(s); pass direction=(n_x,) or a sys with Bd")
                dirn = Bd[:, bd_col]
                bd_col += 1
            else:
                dirn = d.direction
            if dirn.shape != (n_x,):
                raise ValueError(f"disturbances[{i}].direction must have n_x = {n_x} entries for a "
                                 f"state disturbance, got shape {dirn.shape}")
            st.append(s[:-1, None] * dirn[None, :])
            st_rules.append(d.batches)
        if d.measured:
            meas.append(s)
            meas_rules.append(d.batches)
    return (jnp.stack(out) if out else jnp.zeros((0, N + 1, n_y)), tuple(out_rules),
            jnp.stack(st) if st else jnp.zeros((0, N, n_x)), tuple(st_rules),
            jnp.stack(meas) if meas else jnp.zeros((0, N + 1)), tuple(meas_rules))


def _noise_factors(noise, n_x, n_u, n_y):
    """(noisy, Sx, Su, Sn) with S Sᵀ = Q_x, Q_u, R_n of a Noise (zeros for None)."""
    if noise is None:
        return False, jnp.zeros((n_x, n_x)), jnp.zeros((n_u, n_u)), jnp.zeros((n_y, n_y))
    if not isinstance(noise, Noise):
        raise TypeError(f"noise must be a jilmpc.Noise or None, got {type(noise).__name__}")
    Qx, Qu, Rn = noise.resolve(n_x, n_u, n_y)
    return True, psd_sqrt(Qx), psd_sqrt(Qu), psd_sqrt(Rn)


def _mix(rules, resp, k):
    if not rules:
        return jnp.zeros(resp.shape[1:], resp.dtype)
    act = jnp.stack([_active(r, k) for r in rules]).astype(resp.dtype)
    return jnp.tensordot(act, resp, axes=1)


class LinearPlantState(eqx.Module):
    """State of one batch of a plant with :class:`Exogenous` signals (drawn at reset).

    x (n_x,): plant state at the current t. y_dist (N+1, n_y): output disturbances;
    y_noise (N+1, n_y): measurement noise; x_add (N, n_x): state disturbances plus state
    noise entering x(t+1); u_noise (N, n_u): input noise; d_meas (N+1, n_d): measured
    disturbances; k: the batch number.
    """

    x: jax.Array
    y_dist: jax.Array
    y_noise: jax.Array
    x_add: jax.Array
    u_noise: jax.Array
    d_meas: jax.Array
    k: jax.Array


class Exogenous(eqx.Module):
    """The disturbances and noise of a plant, drawn once per batch (shared by the plants).

    Holds the disturbances' responses (each through its own transfer function, with its
    batch rule) and the square roots S Sᵀ = Q_x, Q_u, R_n of the noise covariances.
    :meth:`reset` draws batch k's signals: output disturbances (N+1, n_y), measurement
    noise (N+1, n_y), state additions (N, n_x), input noise (N, n_u) and the measured
    disturbances (N+1, n_d). Built by the plants from ``disturbances=`` and ``noise=``.
    """

    disturbances: tuple
    out_resp: jax.Array  # (n_out, N+1, n_y)
    state_resp: jax.Array  # (n_state, N, n_x)
    meas_resp: jax.Array  # (n_d, N+1)
    Sx: jax.Array
    Su: jax.Array
    Sn: jax.Array
    out_rules: tuple = eqx.field(static=True)
    state_rules: tuple = eqx.field(static=True)
    meas_rules: tuple = eqx.field(static=True)
    noisy: bool = eqx.field(static=True)
    N: int = eqx.field(static=True)

    def __init__(self, disturbances, noise: Noise | None, N: int, dt: float, n_x: int, n_u: int,
                 n_y: int, Bd: jax.Array):
        if isinstance(disturbances, Disturbance):
            disturbances = (disturbances,)
        disturbances = tuple(disturbances)
        for i, d in enumerate(disturbances):
            if not isinstance(d, Disturbance):
                raise TypeError(f"disturbances[{i}] must be a jilmpc.Disturbance, got {type(d).__name__}")
        self.disturbances = disturbances
        self.N = N
        (self.out_resp, self.out_rules, self.state_resp, self.state_rules, self.meas_resp,
         self.meas_rules) = _assemble_disturbances(disturbances, N, dt, n_x, n_y, Bd)
        self.noisy, self.Sx, self.Su, self.Sn = _noise_factors(noise, n_x, n_u, n_y)

    @property
    def n_d(self) -> int:
        return len(self.meas_rules)

    def reset(self, x0: jax.Array, key, k) -> LinearPlantState:
        """Batch k's state at t = 0 from x0, with everything random or batch-switched drawn."""
        k = jnp.asarray(k, dtype=jnp.int32)
        N, n_x, n_u, n_y = self.N, self.Sx.shape[0], self.Su.shape[0], self.Sn.shape[0]
        if self.noisy:
            kx, ku, kn = jax.random.split(key, 3)
            wx = jax.random.normal(kx, (N, n_x)) @ self.Sx.T
            wu = jax.random.normal(ku, (N, n_u)) @ self.Su.T
            vn = jax.random.normal(kn, (N + 1, n_y)) @ self.Sn.T
        else:
            wx, wu, vn = jnp.zeros((N, n_x)), jnp.zeros((N, n_u)), jnp.zeros((N + 1, n_y))
        if self.meas_rules:
            act = jnp.stack([_active(r, k) for r in self.meas_rules]).astype(self.meas_resp.dtype)
            d_meas = (act[:, None] * self.meas_resp).T
        else:
            d_meas = jnp.zeros((N + 1, 0))
        return LinearPlantState(x=x0, y_dist=_mix(self.out_rules, self.out_resp, k), y_noise=vn,
                                x_add=_mix(self.state_rules, self.state_resp, k) + wx, u_noise=wu,
                                d_meas=d_meas, k=k)


def _as_plant_system(sys, dt) -> StateSpace:
    if isinstance(sys, StateSpace):
        if dt is not None and float(dt) != sys.dt:
            raise ValueError(f"dt={dt} differs from the StateSpace's dt={sys.dt}")
        return sys
    if isinstance(sys, (tuple, list)) and len(sys) in (2, 3):
        if len(sys) == 3:
            num, den, dt3 = sys
            if dt is not None and float(dt) != float(dt3):
                raise ValueError(f"dt={dt} differs from the transfer function's dt={dt3}")
            dt = dt3
        else:
            num, den = sys
        if dt is None:
            raise ValueError("a transfer-function plant needs a sampling interval: (num, den, dt) or dt=")
        return tf2ss(num, den, float(dt))
    raise TypeError("sys must be a jilmpc.StateSpace or a continuous transfer function (num, den, dt)")


class LinearPlant(AbstractPlant):
    """Linear batch plant with repetitive / non-repetitive disturbances and noise.

    ``x(t+1) = A x(t) + B (u(t) + w^u(t)) + w^x(t) + Σ state disturbances``,
    ``y(t) = C x(t) + Σ output disturbances``, ``y_meas(t) = y(t) + n(t)``, x(0) = x0 in
    every batch. The noises are drawn in :meth:`reset` from its key: w^x ~ N(0, Q_x)
    (n_x), w^u ~ N(0, Q_u) (n_u; zero unless given), n ~ N(0, R_n) (n_y), white in t and
    independent across batches. Disturbances are :class:`Disturbance` modules. Implements
    the plant protocol of this module; every method is jit/vmap-able (k and key traced).

    Args:
        sys: a discrete :class:`~jilmpc.systems.StateSpace`, or a continuous transfer
            function ``(num, den, dt)`` (python-control's ``num[i][j]`` convention,
            discretised by ZOH with :func:`~jilmpc.systems.tf2ss`).
        N: batch length (samples); u(t), t = 0..N−1, y(t), t = 0..N.
        x0: initial state (n_x,) of every batch (default zeros).
        disturbances: a sequence of :class:`Disturbance`.
        noise: :class:`~jilmpc.estimation.Noise` (Qx on the plant state, Qu on the input,
            Rn on the measurement) or ``None`` for a noise-free plant.
        dt: sampling interval when ``sys`` is ``(num, den)``.

    Example:
        >>> den = [15.0, 8.0, 1.0]                                         # (5s+1)(3s+1)
        >>> plant = LinearPlant(([0.8], den, 0.25), N=160, disturbances=(
        ...     Disturbance(1.0, through=([0.2], [2, 1])),                # d¹, every batch
        ...     Disturbance(1.0, at=40, through=([0.2], [3, 1]), batches=11)))   # d², batch 11
        >>> s = plant.reset(jax.random.key(0), 1)
        >>> y_meas, y_true = plant.output(s, 0)
    """

    A: jax.Array
    B: jax.Array
    C: jax.Array
    Bd: jax.Array
    x0: jax.Array
    exo: Exogenous
    N: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)

    def __init__(self, sys, N: int, *, x0=None, disturbances=(), noise: Noise | None = None, dt=None):
        sys = _as_plant_system(sys, dt)
        self.N = as_positive_int(N, "N")
        self.dt = float(sys.dt)
        self.A, self.B, self.C, self.Bd = sys.A, sys.B, sys.C, sys.Bd
        n_x, n_u, n_y = sys.n_x, sys.n_u, sys.n_y
        if x0 is None:
            self.x0 = jnp.zeros(n_x)
        else:
            self.x0 = jnp.asarray(as_matrix(x0, "x0", shape=(n_x,), ndim=1)
                                  if concrete(x0) is not None else x0, dtype=float)
        self.exo = Exogenous(disturbances, noise, self.N, self.dt, n_x, n_u, n_y, sys.Bd)

    @property
    def n_x(self) -> int:
        return self.A.shape[0]

    @property
    def n_u(self) -> int:
        return self.B.shape[1]

    @property
    def n_y(self) -> int:
        return self.C.shape[0]

    @property
    def n_d(self) -> int:
        return self.exo.n_d

    @property
    def disturbances(self) -> tuple:
        return self.exo.disturbances

    @property
    def system(self) -> StateSpace:
        """The plant's (A, B, C, Bd) as a StateSpace."""
        return StateSpace(self.A, self.B, self.C, dt=self.dt, Bd=self.Bd if self.Bd.shape[1] else None)

    def reset(self, key, k) -> LinearPlantState:
        """State at t = 0 of batch k (1-based, may be traced): draws this batch's noise."""
        return self.exo.reset(self.x0, key, k)

    def output(self, state: LinearPlantState, t):
        """(y_meas, y_true) at time t (0..N), each (n_y,)."""
        y = self.C @ state.x + state.y_dist[t]
        return y + state.y_noise[t], y

    def measured_disturbance(self, state: LinearPlantState, t) -> jax.Array:
        """The measured disturbances d(t) (n_d,) (filtered signals of ``measured=True`` ones)."""
        return state.d_meas[t]

    def step(self, state: LinearPlantState, u, t) -> LinearPlantState:
        """Advance t → t+1 with u(t) (n_u,) held."""
        x = self.A @ state.x + self.B @ (u + state.u_noise[t]) + state.x_add[t]
        return eqx.tree_at(lambda s: s.x, state, x)

    def open_loop(self, key, k, u):
        """Run batch k open loop with the input sequence u (N, n_u).

        Returns:
            (y_meas, y_true), each (N+1, n_y), t = 0..N.
        """
        ym, yt, _ = open_loop(self, u, key, k)
        return ym, yt


# --- batch reactor (2.72)-(2.73) and step-test identification ----------------

# isort: split
from typing import NamedTuple  # noqa: E402

import diffrax  # noqa: E402

KELVIN = 273.15


BatchReactorState = LinearPlantState
"""State of one batch of :class:`BatchReactor`: x (2,) = [T (°C), C_A (mol/L)], the rest as
:class:`LinearPlantState` (n_x = 2, n_u = n_y = 1)."""


class BatchReactor(AbstractPlant):
    """Jacketed batch reactor with a second-order exothermic reaction A → B, (2.72)-(2.73).

    ``dT/dt = −(UA/MC_p)(T − T_j) − (ΔHV/MC_p) k_0 e^{−E/(R T_K)} C_A²``,
    ``dC_A/dt = −k_0 e^{−E/(R T_K)} C_A²``, T_K = T + 273.15 K. The thesis prints
    e^{E/RT}; e^{−E/RT} is meant. Input u = T_j (jacket temperature, °C, manipulated
    directly), output y = T (reactor temperature, °C), minutes. Each :meth:`step`
    integrates the ODE over one sampling interval with T_j held (ZOH) by diffrax:
    ``solver="tsit5"`` (default; explicit 5th order, adaptive PID steps: the reaction is
    fast only while C_A lasts and measured non-stiff at these parameters) or ``"kvaerno5"``
    (implicit, for much hotter regimes). Implements the plant protocol of this module.

    Deviation variables: the protocol's input is u = T_j − ``u_offset`` and its output
    y = T − ``y_offset`` (both default 0 °C: absolute temperatures). With
    ``u_offset = y_offset = 25`` the signals match the identified model (2.74).
    Disturbances (e.g. Case 3's signal through 1/(2s+1) added to the output) and noise
    work as in :class:`LinearPlant` (Qx on [T, C_A] after each interval, Qu on T_j, Rn on T).

    Args:
        N: batch length (samples); dt: sampling interval (min, default 1).
        UA: UA/(M C_p) (1/min, 0.09); dHV: ΔH V/(M C_p) (K L/mol, −1.64);
        k0: (L/(mol min), 2.53e19); E_R: E/R (K, 13 550 as in (2.73); (3.31) prints 13 500);
        T0: T(0) (°C, 25); CA0: C_A(0) (mol/L, 0.9).

    Example:
        >>> plant = BatchReactor(N=100, u_offset=25.0, y_offset=25.0)
        >>> s = plant.reset(jax.random.key(0), 1)
        >>> s = plant.step(s, jnp.array([1.0]), 0)           # T_j = 26 °C for a minute
        >>> y_meas, y_true = plant.output(s, 1)              # T − 25 °C
    """

    UA: jax.Array
    dHV: jax.Array
    k0: jax.Array
    E_R: jax.Array
    x0: jax.Array
    u_offset: jax.Array
    y_offset: jax.Array
    exo: Exogenous
    N: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    solver: str = eqx.field(static=True)
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)

    def __init__(self, N: int = 100, *, dt: float = 1.0, UA=0.09, dHV=-1.64, k0=2.53e19, E_R=13550.0,
                 T0=25.0, CA0=0.9, u_offset=0.0, y_offset=0.0, disturbances=(),
                 noise: Noise | None = None, solver: str = "tsit5", rtol: float = 1e-8,
                 atol: float = 1e-8):
        self.N = as_positive_int(N, "N")
        if not float(dt) > 0:
            raise ValueError(f"dt must be a positive sampling interval (min), got {dt}")
        self.dt = float(dt)
        vals = {}
        for name, v in (("UA", UA), ("dHV", dHV), ("k0", k0), ("E_R", E_R), ("T0", T0), ("CA0", CA0),
                        ("u_offset", u_offset), ("y_offset", y_offset)):
            c = concrete(v)
            if c is not None and (c[0].ndim != 0 or not np.isfinite(c[0])):
                raise ValueError(f"{name} must be a finite scalar, got {v!r}")
            vals[name] = jnp.asarray(v, dtype=float)
        for name in ("UA", "k0", "E_R", "CA0"):
            c = concrete(vals[name])
            if c is not None and c[0] < 0:
                raise ValueError(f"{name} must be ≥ 0, got {float(c[0])}")
        c = concrete(vals["T0"])
        if c is not None and c[0] <= -KELVIN:
            raise ValueError(f"T0 is in °C and must be above −273.15, got {float(c[0])}")
        self.UA, self.dHV, self.k0, self.E_R = vals["UA"], vals["dHV"], vals["k0"], vals["E_R"]
        self.x0 = jnp.stack([vals["T0"], vals["CA0"]])
        self.u_offset, self.y_offset = vals["u_offset"], vals["y_offset"]
        if solver not in ("tsit5", "kvaerno5"):
            raise ValueError(f"solver must be 'tsit5' or 'kvaerno5', got {solver!r}")
        self.solver = solver
        self.rtol, self.atol = float(rtol), float(atol)
        self.exo = Exogenous(disturbances, noise, self.N, self.dt, 2, 1, 1, jnp.zeros((2, 0)))

    n_u = property(lambda self: 1)
    n_y = property(lambda self: 1)
    n_x = property(lambda self: 2)
    n_d = property(lambda self: self.exo.n_d)
    disturbances = property(lambda self: self.exo.disturbances)

    # -- model --------------------------------------------------------------------
    def rhs(self, x, Tj):
        """dx/dt of (2.72) at x = [T (°C), C_A (mol/L)] and jacket temperature T_j (°C); per minute."""
        T, CA = x[0], x[1]
        r = self.k0 * jnp.exp(-self.E_R / (T + KELVIN)) * CA**2
        return jnp.stack([-self.UA * (T - Tj) - self.dHV * r, -r])

    def _interval(self, x, a, b):
        """Integrate over one interval with T_j(s) moving linearly from a to b (a = b: ZOH)."""
        dt = self.dt

        def field(s, x_, args):
            return self.rhs(x_, args[0] + (args[1] - args[0]) * (s / dt))

        solver = diffrax.Tsit5() if self.solver == "tsit5" else diffrax.Kvaerno5()
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(field), solver, t0=0.0, t1=dt, dt0=dt / 4.0, y0=x, args=(a, b),
            stepsize_controller=diffrax.PIDController(rtol=self.rtol, atol=self.atol),
            saveat=diffrax.SaveAt(t1=True), max_steps=4096,
        )
        return sol.ys[-1]

    def simulate(self, u, *, hold: str = "zoh", u_before=None, x0=None) -> jax.Array:
        """Noise/disturbance-free response y(t) = T(t) − y_offset, t = 0..n, to u (n,) or (n, 1).

        ``hold="zoh"``: T_j = u(t) + u_offset on [t, t+1) (the plant protocol). ``hold="foh"``:
        T_j moves linearly from u(t−1) at time t to u(t) at time t+1 (u(−1) = ``u_before``,
        default u(0)) — a first-order hold one sample late, as when a step test's input is
        interpolated linearly between samples; it reproduces the two equal numerator
        coefficients of (2.74).
        """
        u = jnp.asarray(u, dtype=float).reshape(-1) + self.u_offset
        if hold == "zoh":
            a = u
        elif hold == "foh":
            ub = u[0] if u_before is None else jnp.asarray(u_before, dtype=float) + self.u_offset
            a = jnp.concatenate([jnp.reshape(ub, (1,)), u[:-1]])
        else:
            raise ValueError(f"hold must be 'zoh' or 'foh', got {hold!r}")
        x0 = self.x0 if x0 is None else jnp.asarray(x0, dtype=float)

        def body(x, ab):
            x1 = self._interval(x, ab[0], ab[1])
            return x1, x1[0]

        _, T = jax.lax.scan(body, x0, (a, u))
        return jnp.concatenate([x0[:1], T]) - self.y_offset

    # -- plant protocol -----------------------------------------------------------
    def reset(self, key, k) -> BatchReactorState:
        """State at t = 0 of batch k (1-based, may be traced): [T0, CA0] and this batch's draws."""
        return self.exo.reset(self.x0, key, k)

    def output(self, state: BatchReactorState, t):
        """(y_meas, y_true) at time t (0..N), each (1,): T − y_offset (°C) plus disturbances."""
        y = state.x[:1] - self.y_offset + state.y_dist[t]
        return y + state.y_noise[t], y

    def measured_disturbance(self, state: BatchReactorState, t) -> jax.Array:
        """Measured disturbances d(t) (n_d,)."""
        return state.d_meas[t]

    def step(self, state: BatchReactorState, u, t) -> BatchReactorState:
        """Integrate (2.72) over [t dt, (t+1) dt] with T_j = u + u_offset held (ZOH)."""
        Tj = jnp.asarray(u, dtype=float).reshape(-1)[0] + state.u_noise[t, 0] + self.u_offset
        x = self._interval(state.x, Tj, Tj) + state.x_add[t]
        return eqx.tree_at(lambda s: s.x, state, x)

    def open_loop(self, key, k, u):
        """Run batch k open loop with u (N, 1): (y_meas, y_true), each (N+1, 1)."""
        ym, yt, _ = open_loop(self, u, key, k)
        return ym, yt


@eqx.filter_jit
def _simulate_jit(plant, u, hold, u_before):
    return plant.simulate(u, hold=hold, u_before=u_before)


class ARXModel(NamedTuple):
    """A discrete second-order model y(t) = (b1 z + b2)/(z² + a1 z + a2) u(t) from least squares.

    num = (b1, b2), den = (1, a1, a2) in powers of z; dt the sampling interval; sys its
    :class:`~jilmpc.systems.StateSpace` in controller canonical form
    (A = [[−a1, −a2], [1, 0]], B = [1, 0]ᵀ, C = [b1, b2]); rms the fit's residual RMS.
    """

    num: tuple
    den: tuple
    dt: float
    sys: StateSpace
    rms: float

    @property
    def gain(self) -> float:
        """Steady-state gain (b1 + b2)/(1 + a1 + a2)."""
        return (self.num[0] + self.num[1]) / (1.0 + self.den[1] + self.den[2])


def arx_second_order(u, y, dt: float = 1.0) -> ARXModel:
    """Least-squares fit of y(t+1) = −a1 y(t) − a2 y(t−1) + b1 u(t) + b2 u(t−1).

    Args:
        u: (n,) input deviations u(0..n−1) (u(−1) = 0); y: (n+1,) output deviations
            y(0..n) with y(0) = 0 (y(−1) = 0), e.g. a step response.
        dt: sampling interval.

    Returns:
        :class:`ARXModel`.
    """
    u = np.asarray(u, dtype=np.float64).reshape(-1)
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    n = u.size
    if y.size != n + 1:
        raise ValueError(f"y must have len(u) + 1 = {n + 1} samples, got {y.size}")
    if n < 4:
        raise ValueError("need at least 4 samples for a second-order fit")
    yp = np.concatenate([[0.0], y])  # yp[t+1] = y(t), yp[0] = y(−1) = 0
    up = np.concatenate([[0.0], u])
    Phi = np.column_stack([-yp[1 : n + 1], -yp[0:n], up[1 : n + 1], up[0:n]])
    theta, *_ = np.linalg.lstsq(Phi, y[1:], rcond=None)
    a1, a2, b1, b2 = (float(v) for v in theta)
    rms = float(np.sqrt(np.mean((Phi @ theta - y[1:]) ** 2)))
    sys = StateSpace([[-a1, -a2], [1.0, 0.0]], [[1.0], [0.0]], [[b1, b2]], dt=float(dt))
    return ARXModel(num=(b1, b2), den=(1.0, a1, a2), dt=float(dt), sys=sys, rms=rms)


def identify_second_order(plant, step: float = 1.0, *, u0=None, n_samples: int = 40,
                          hold: str = "foh", baseline: bool = True) -> ARXModel:
    """Step-test identification of a second-order discrete model like (2.74).

    Runs the plant from its initial state with the input held at ``u0`` + ``step`` from
    t = 0 (the thesis: T_j stepped to 26 °C, i.e. by 1 °C from T(0) = 25 °C, 1-min
    samples), forms deviations Δy (minus the response to u ≡ ``u0`` if ``baseline``, so
    that the reaction's own heat release is not attributed to the input; else minus
    y(0)), and fits :func:`arx_second_order` by least squares.

    Args:
        plant: a :class:`BatchReactor` (uses :meth:`BatchReactor.simulate` with ``hold``),
            or a callable ``f(u) -> y`` mapping an (n,) input to the (n+1,) output.
        step: step size in input units (°C for the reactor).
        u0: input before/without the step (protocol units); default the reactor's T(0) in
            input coordinates (25 °C − u_offset); required for a callable.
        n_samples: number of samples n of the test (40 min at dt = 1).
        hold: ``"foh"`` (default; the one-sample-late first-order hold of
            :meth:`BatchReactor.simulate`, which reproduces (2.74)) or ``"zoh"``.
        baseline: subtract the response to the constant input ``u0``.

    Returns:
        :class:`ARXModel` (``.num``, ``.den``, ``.sys``). The thesis's (2.74) is
        (0.0436 z + 0.0425)/(z² − 0.9153 z + 0.0013).

    Example:
        >>> model = identify_second_order(BatchReactor(), step=1.0)
        >>> model.num, model.den
    """
    n = as_positive_int(n_samples, "n_samples", minimum=4)
    if isinstance(plant, BatchReactor):
        if u0 is None:
            u0 = float(np.asarray(plant.x0[0] - plant.u_offset))
        dt = plant.dt

        def f(u):
            return _simulate_jit(plant, u, hold, float(u0))
    elif callable(plant):
        if u0 is None:
            raise ValueError("u0 (the input without the step) is required when plant is a callable")
        if hold != "zoh":
            raise ValueError("a callable plant is driven sample by sample: use hold='zoh'")
        f, dt = plant, 1.0
    else:
        raise TypeError("plant must be a BatchReactor or a callable f(u) -> y")
    u_step = np.full(n, float(u0) + float(step))
    y = np.asarray(f(jnp.asarray(u_step)), dtype=np.float64).reshape(-1)
    if baseline:
        y = y - np.asarray(f(jnp.full(n, float(u0))), dtype=np.float64).reshape(-1)
    else:
        y = y - y[0]
    return arx_second_order(np.full(n, float(step)), y, dt)


def reactor_model_thesis() -> StateSpace:
    """The thesis's identified reactor model (2.74) in the realisation (3.32) (dt = 1 min).

    ``A = [[0.9153, −0.0416], [0.0313, 0]]``, ``B = [1, 0]ᵀ``, ``C = [0.0436, 1.3600]``:
    (0.0436 z + 0.0426)/(z² − 0.9153 z + 0.0013), deviation variables u = T_j − 25 °C,
    y = T − 25 °C.
    """
    return StateSpace([[0.9153, -0.0416], [0.0313, 0.0]], [[1.0], [0.0]], [[0.0436, 1.3600]], dt=1.0)


# --- semi-batch reactor (4.78) ----------------------------------------------

# isort: split
import diffrax as _dfx  # noqa: E402
import equinox as _eqx  # noqa: E402
import jax as _jax  # noqa: E402
import jax.numpy as _jnp  # noqa: E402
import numpy as _np  # noqa: E402


class SemiBatchState(_eqx.Module):
    """State of one batch of :class:`SemiBatchReactor`.

    x: (5,) reactor state [T (K), C_A, C_B, C_C (mol/L), V (L)];
    noise: (N+1, 2) measurement noise added to y(t), t = 0..N.
    """

    x: _jax.Array
    noise: _jax.Array


class SemiBatchReactor(AbstractPlant):
    """Jacketed semi-batch reactor with series-parallel reactions A+B→C, B+C→D (4.78).

    States x = [T, C_A, C_B, C_C, V] (K, mol/L, mol/L, mol/L, L); inputs
    u = [Q_feed (L/min), T_j (K)]; outputs y = [T, V·C_C] (K, mol). The feed is
    closed before ``feed_start`` (31 min): Q_feed is zero on every sampling
    interval that starts before it, whatever the controller asks for. Each
    ``step`` integrates the ODE over one sampling interval with the input held
    (ZOH) by diffrax (Tsit5, adaptive steps). Arrhenius terms are e^{−E/(RT)}.

    Parameters are the thesis's (Example 4, §4.4.4, after [91]); ``Rn`` is an
    optional measurement-noise covariance (scalar, (2,) or (2, 2); default 0,
    as in the thesis). Implements the plant protocol of this module.

    Deviation variables: with ``u_offset`` = u_s the protocol's input is u − u_s
    (the reactor receives u + u_s), and with ``y_offset`` = y_s its outputs are
    y − y_s. A controller on a linear deviation model (4.79), whose batch 0 is
    u ≡ 0 and whose u(−1) = 0, then sees u_s as the input before the batch:
    ``SemiBatchReactor(u_offset=[0, 298.15], y_offset=[298.15, 0])``. Both default
    to zero (absolute variables).

    Example:
        >>> plant = SemiBatchReactor()
        >>> s = plant.reset(jax.random.key(0), 1)
        >>> s = plant.step(s, jnp.array([1.0, 300.0]), 0)
        >>> y_meas, y_true = plant.output(s, 1)
    """

    T_feed: float = 308.0
    CB_feed: float = 0.9
    UA_rhoCp: float = 3.75
    k10: float = 5.0969e16
    k20: float = 2.2391e17
    E1_R: float = 12305.0
    E2_R: float = 13450.0
    dH1_rhoCp: float = -28.5
    dH2_rhoCp: float = -20.5
    x0: _jax.Array = _eqx.field(default_factory=lambda: _jnp.array([298.0, 1.0, 0.0, 0.0, 50.0]))
    u_offset: _jax.Array = _eqx.field(default_factory=lambda: _jnp.zeros(2))
    y_offset: _jax.Array = _eqx.field(default_factory=lambda: _jnp.zeros(2))
    Rn_chol: _jax.Array = _eqx.field(default_factory=lambda: _jnp.zeros((2, 2)))
    N: int = _eqx.field(static=True, default=100)
    dt: float = _eqx.field(static=True, default=1.0)
    feed_start: float = _eqx.field(static=True, default=31.0)
    rtol: float = _eqx.field(static=True, default=1e-8)
    atol: float = _eqx.field(static=True, default=1e-8)
    n_u: int = _eqx.field(static=True, default=2)
    n_y: int = _eqx.field(static=True, default=2)
    n_d: int = _eqx.field(static=True, default=0)

    def __init__(self, *, N: int = 100, dt: float = 1.0, feed_start: float = 31.0, x0=None, Rn=0.0,
                 u_offset=None, y_offset=None, rtol: float = 1e-8, atol: float = 1e-8, **params):
        from .._misc import as_matrix, as_positive_int, as_weight

        self.N = as_positive_int(N, "N")
        if not (float(dt) > 0.0):
            raise ValueError(f"dt must be a positive sampling interval in minutes, got {dt}")
        self.dt = float(dt)
        self.feed_start = float(feed_start)
        self.rtol, self.atol = float(rtol), float(atol)
        self.n_u, self.n_y, self.n_d = 2, 2, 0
        names = ("T_feed", "CB_feed", "UA_rhoCp", "k10", "k20", "E1_R", "E2_R", "dH1_rhoCp",
                 "dH2_rhoCp")
        unknown = set(params) - set(names)
        if unknown:
            raise TypeError(f"SemiBatchReactor got unknown parameters {sorted(unknown)}; valid: "
                            f"{', '.join(names)}")
        defaults = dict(T_feed=308.0, CB_feed=0.9, UA_rhoCp=3.75, k10=5.0969e16, k20=2.2391e17,
                        E1_R=12305.0, E2_R=13450.0, dH1_rhoCp=-28.5, dH2_rhoCp=-20.5)
        defaults.update(params)
        for name in names:
            setattr(self, name, float(defaults[name]))
        x0 = [298.0, 1.0, 0.0, 0.0, 50.0] if x0 is None else x0
        x0 = as_matrix(x0, "x0", shape=(5,), ndim=1)
        if x0[0] <= 0 or x0[4] <= 0:
            raise ValueError("x0 must have a positive temperature T (K) and volume V (L)")
        self.x0 = _jnp.asarray(x0)
        self.u_offset = _jnp.asarray(as_matrix(_np.zeros(2) if u_offset is None else u_offset,
                                               "u_offset", shape=(2,), ndim=1))
        self.y_offset = _jnp.asarray(as_matrix(_np.zeros(2) if y_offset is None else y_offset,
                                               "y_offset", shape=(2,), ndim=1))
        Rn = as_weight(Rn, 2, "Rn")
        self.Rn_chol = _jnp.asarray(_np.linalg.cholesky(Rn + 1e-14 * _np.eye(2))
                                    if _np.any(Rn) else _np.zeros((2, 2)))

    # -- model ------------------------------------------------------------------
    def rhs(self, x, u):
        """Continuous right-hand side dx/dt = f(x, u) of (4.78), feed gate not applied.

        x: (5,) [T, C_A, C_B, C_C, V]; u: (2,) [Q_feed, T_j]. Returns (5,) per minute.
        """
        T, CA, CB, CC, V = x[0], x[1], x[2], x[3], x[4]
        Q, Tj = u[0], u[1]
        r1 = self.k10 * _jnp.exp(-self.E1_R / T) * CA * CB
        r2 = self.k20 * _jnp.exp(-self.E2_R / T) * CB * CC
        dil = Q / V
        dT = (dil * (self.T_feed - T) - self.UA_rhoCp / V * (T - Tj)
              - self.dH1_rhoCp * r1 - self.dH2_rhoCp * r2)
        dCA = -dil * CA - r1
        dCB = dil * (self.CB_feed - CB) - r1 - r2
        dCC = -dil * CC + r1 - r2
        return _jnp.stack([dT, dCA, dCB, dCC, Q])

    @staticmethod
    def output_map(x):
        """Outputs y = [T, V·C_C] (K, mol) of a state x (5,)."""
        return _jnp.stack([x[0], x[4] * x[3]])

    # -- plant protocol ---------------------------------------------------------
    def reset(self, key, k):
        """State at t = 0 of batch k (1-based; unused: every batch starts from x0)."""
        del k
        white = _jax.random.normal(key, (self.N + 1, 2), dtype=self.x0.dtype)
        return SemiBatchState(x=self.x0, noise=white @ self.Rn_chol.T)

    def output(self, state, t):
        """(y_meas, y_true) at time t (0..N); y = [T, V·C_C]."""
        y = self.output_map(state.x) - self.y_offset
        return y + state.noise[t], y

    def measured_disturbance(self, state, t):
        """No measured disturbances: zeros((0,))."""
        del state, t
        return _jnp.zeros((0,), dtype=self.x0.dtype)

    def gated_input(self, u, t):
        """The input the reactor receives on [t, t+1)·dt: u + u_offset, Q_feed = 0 before
        ``feed_start``."""
        u = _jnp.asarray(u, dtype=self.x0.dtype) + self.u_offset
        open_ = _jnp.asarray(t, dtype=self.x0.dtype) * self.dt >= self.feed_start - 1e-9
        return _jnp.stack([_jnp.where(open_, u[0], 0.0), u[1]])

    def step(self, state, u, t):
        """Integrate (4.78) over [t·dt, (t+1)·dt] with [Q_feed, T_j] = u + u_offset held."""
        ug = self.gated_input(u, t)
        t0 = _jnp.asarray(t, dtype=self.x0.dtype) * self.dt
        sol = _dfx.diffeqsolve(
            _dfx.ODETerm(lambda s, x, args: self.rhs(x, args)), _dfx.Tsit5(), t0=t0,
            t1=t0 + self.dt, dt0=self.dt / 4.0, y0=state.x, args=ug,
            stepsize_controller=_dfx.PIDController(rtol=self.rtol, atol=self.atol),
            saveat=_dfx.SaveAt(t1=True), max_steps=4096,
        )
        return SemiBatchState(x=sol.ys[-1], noise=state.noise)
