"""Exogenous signals of a plant: disturbances switched per batch and noise, drawn in ``reset``.

:class:`Disturbance` (a step or profile, optionally filtered, on the output or the state),
its batch rules (:func:`from_batch`), and :class:`Exogenous`, which every plant holds and
which draws one batch's signals into a :class:`PlantState`.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._misc import as_matrix, as_positive_int, concrete, psd_sqrt
from ..estimation import Noise
from ..status import SOLVED
from ..systems import tf2ss

__all__ = ["Disturbance", "Exogenous", "PlantState", "from_batch"]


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
        try:
            sig = jnp.asarray(signal, dtype=float)
        except (TypeError, ValueError) as exc:
            raise TypeError("signal must be a number (a step size) or a 1-D (N+1,) array of "
                            f"numbers, got {type(signal).__name__}") from exc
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
    """(drawn, Sx, Su, Sn) with S Sᵀ = Q_x, Q_u, R_n of a Noise (zeros for None). drawn
    (static): which of the three a batch draws, all but a covariance that is concretely
    zero, whose draw would be zeros (each is drawn from its own key, so the others' draws
    are the same either way)."""
    if noise is None:
        return (False,) * 3, jnp.zeros((n_x, n_x)), jnp.zeros((n_u, n_u)), jnp.zeros((n_y, n_y))
    if not isinstance(noise, Noise):
        raise TypeError(f"noise must be a jilmpc.Noise or None, got {type(noise).__name__}")
    covs = noise.resolve(n_x, n_u, n_y)
    drawn = tuple((c := concrete(Q)) is None or bool(np.any(c[0] != 0)) for Q in covs)
    return (drawn, *(psd_sqrt(Q) for Q in covs))


def _mix(rules, resp, k):
    if not rules:
        return jnp.zeros(resp.shape[1:], resp.dtype)
    act = jnp.stack([_active(r, k) for r in rules]).astype(resp.dtype)
    return jnp.tensordot(act, resp, axes=1)


class PlantState(eqx.Module):
    """State of one batch of a plant with :class:`Exogenous` signals (drawn at reset).

    x (n_x,): plant state at the current t. y_dist (N+1, n_y): output disturbances;
    y_noise (N+1, n_y): measurement noise; x_add (N, n_x): state disturbances plus state
    noise entering x(t+1); u_noise (N, n_u): input noise; d_meas (N+1, n_d): measured
    disturbances; k: the batch number; status: the ``jilmpc.status`` code of the last step
    (``SOLVED``, or ``PLANT_FAILED`` when the plant could not advance).
    """

    x: jax.Array
    y_dist: jax.Array
    y_noise: jax.Array
    x_add: jax.Array
    u_noise: jax.Array
    d_meas: jax.Array
    k: jax.Array
    status: jax.Array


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
    drawn: tuple = eqx.field(static=True)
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
        self.drawn, self.Sx, self.Su, self.Sn = _noise_factors(noise, n_x, n_u, n_y)

    @property
    def n_d(self) -> int:
        return len(self.meas_rules)

    def reset(self, x0: jax.Array, key, k) -> PlantState:
        """Batch k's state at t = 0 from x0, with everything random or batch-switched drawn."""
        k = jnp.asarray(k, dtype=jnp.int32)
        N, n_x, n_u, n_y = self.N, self.Sx.shape[0], self.Su.shape[0], self.Sn.shape[0]
        shapes = ((N, n_x), (N, n_u), (N + 1, n_y))
        keys = jax.random.split(key, 3) if any(self.drawn) else (None,) * 3
        # a zero covariance draws nothing (a draw is most of a linear plant's batch)
        wx, wu, vn = (jax.random.normal(kk, sh) @ S.T if on else jnp.zeros(sh)
                      for on, kk, sh, S in zip(self.drawn, keys, shapes, (self.Sx, self.Su, self.Sn),
                                               strict=True))
        if self.meas_rules:
            act = jnp.stack([_active(r, k) for r in self.meas_rules]).astype(self.meas_resp.dtype)
            d_meas = (act[:, None] * self.meas_resp).T
        else:
            d_meas = jnp.zeros((N + 1, 0))
        return PlantState(x=x0, y_dist=_mix(self.out_rules, self.out_resp, k), y_noise=vn,
                                x_add=_mix(self.state_rules, self.state_resp, k) + wx, u_noise=wu,
                                d_meas=d_meas, k=k, status=jnp.int32(SOLVED))
