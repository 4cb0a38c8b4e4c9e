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

# --- batch reactor (2.72)-(2.73) and step-test identification ----------------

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


class SemiBatchReactor(_eqx.Module):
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
        from ._checks import as_matrix, as_positive_int, as_weight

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
