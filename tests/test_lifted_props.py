"""Hypothesis properties (bounded examples): lifted-matrix identities against loops and
the explicit simulation; the constrained ILMPC step's whole QP solution Δu^m, masked
horizon included, equal to the explicitly shrunk explicit-slack QP of tests/helpers
(ILMPCReference, OSQP) for random memories and times.

Tolerances: 1e-12 for the lifted identities (sums of a few products); 1e-6 for the QP
moves (jl.qp polished vs OSQP polished at 1e-11)."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import jilmpc as jl
from jilmpc.controllers import ILMPCBatch, ILMPCMemory
from jilmpc.lifted import cumulative_matrix, difference_matrix, horizon_matrices, lifted

from helpers import ILMPCReference, kalman, lifted_np, random_model, simulate_np


@settings(max_examples=6, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), nx=st.integers(1, 3), nu=st.integers(1, 2),
       ny=st.integers(1, 2), N=st.integers(1, 6), data=st.data())
def test_lifted_identities(seed, nx, nu, ny, N, data):
    rng = np.random.default_rng(seed)
    A, B, C = random_model(rng, nx, nu, ny)
    sys = jl.StateSpace(A, B, C)
    G, F = (np.asarray(M) for M in lifted(sys, N))
    Gl, Fl = lifted_np(sys, N)
    np.testing.assert_allclose(G, Gl, rtol=0, atol=1e-12)
    np.testing.assert_allclose(F, Fl, rtol=0, atol=1e-12)
    u = rng.standard_normal((N, nu))
    y = simulate_np(A, B, C, u)                                   # x(0) = 0: y(1..N) = G u
    np.testing.assert_allclose(G @ u.reshape(-1), y[1:].reshape(-1), rtol=0, atol=1e-12)
    p = data.draw(st.integers(1, N))
    m = data.draw(st.integers(1, p))
    Gh, Fh = (np.asarray(M) for M in horizon_matrices(sys, p, m))
    np.testing.assert_allclose(Gh, Gl[:p * ny, :m * nu], rtol=0, atol=1e-12)   # (2.29): a corner
    np.testing.assert_allclose(Fh, Fl[:p * ny], rtol=0, atol=1e-12)
    IL = np.asarray(cumulative_matrix(N, nu))
    D = np.asarray(difference_matrix(N, nu))
    np.testing.assert_allclose(IL @ D, np.eye(N * nu), rtol=0, atol=1e-12)    # sums ∘ differences
    np.testing.assert_allclose(D @ u.reshape(-1), np.diff(np.vstack([0 * u[:1], u]), axis=0).reshape(-1),
                               rtol=0, atol=1e-12)


_N, _P, _M = 9, 5, 3
_RNG = np.random.default_rng(17)
_A, _B, _C = random_model(_RNG, 2, 2, 2)
_K = kalman(_A, _B, _C)
_R = np.stack([np.sin(np.linspace(0.2, 2.5, _N)), 0.4 * np.ones(_N)], 1)
_KW = dict(p=_P, m=_M, Q=np.diag([1.0, 0.5]), S=0.01, R=0.05, P=0.02, W=0.1, E=60.0,
           u_bounds=(-0.7, 0.7), du_bounds=(-0.3, 0.3), Du_bounds=(-0.5, 0.5), y_bounds=(-0.5, 0.5))
_CTRL = jl.ILMPC(jl.StateSpace(_A, _B, _C), reference=_R, K=_K, **_KW)
_RUNNER = _CTRL.prepare()
_REF = ILMPCReference(_A, _B, _C, _K, _R, **_KW)


@eqx.filter_jit
def _step(runner, mem, bs, t, y):
    return runner.step(mem, bs, t, y, jnp.zeros(0))


@settings(max_examples=8, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), t=st.integers(0, _N - 1))
def test_constrained_step_solution_equals_explicitly_shrunk_qp(seed, t):
    rng = np.random.default_rng(seed)
    c, nu, ny, nx = _CTRL, 2, 2, _CTRL.n_x
    # a feasible state: |u_{k−1}| ≤ 0.12 and |u_k(τ) − u_{k−1}(τ)| ≤ 0.05 keep u = u_{k−1}
    # within every hard bound (|δu| ≤ 0.29 < 0.3); outputs far enough out to bind the soft rows
    y_prev = 0.4 * rng.standard_normal((_N + 1, ny))
    u_prev = 0.12 * rng.uniform(-1, 1, (_N, nu))
    u_cur = np.where(np.arange(_N)[:, None] < t, u_prev + 0.05 * rng.uniform(-1, 1, (_N, nu)), 0.0)
    Du = u_cur - u_prev
    du1 = Du[t - 1] if t >= 1 else np.zeros(nu)
    du2 = Du[t - 2] if t >= 2 else np.zeros(nu)
    dx_prev = 0.2 * rng.standard_normal(nx)
    y = 0.4 * rng.standard_normal(ny)
    mem = ILMPCMemory(y=jnp.asarray(y_prev), u=jnp.asarray(u_prev), d=jnp.zeros((_N + 1, 0)),
                      qx=jnp.zeros((_N, c.n_z)), qy=jnp.zeros((c.n_rows,)),
                      xh=jnp.zeros((0, nx)), v=jnp.zeros((0, nx)))
    bs = ILMPCBatch(y=jnp.zeros((_N + 1, ny)), u=jnp.asarray(u_cur), d=jnp.zeros((_N + 1, 0)),
                    dx=jnp.asarray(dx_prev), du1=jnp.asarray(du1), du2=jnp.asarray(du2),
                    u_last=jnp.asarray(u_cur[t - 1] if t else np.zeros(nu)),
                    qx=jnp.zeros((_N, c.n_z)), qy=jnp.zeros((2, c.n_rows)), xh=jnp.zeros((0, nx)))
    bs2, u, info = _step(_RUNNER, mem, bs, jnp.int32(t), jnp.asarray(y))
    assert int(info.status) == 0
    # (2.34) written out: Δx̂(t|t) from Δx̂(t−1|t−1), Δδu(t−1) and Δy(t) (prediction 0 at t = 0)
    Aa, Ba, Ca = _REF.Aa, _REF.Ba, _REF.Ca
    pred = Aa @ dx_prev + Ba @ (du1 - du2) if t else np.zeros(nx)
    dx = pred + _K @ (y - y_prev[t] - Ca @ pred)
    u_ref, sl_ref, moves = _REF.step(t, dx, y_prev, u_prev, np.zeros((_N + 1, 0)), u_cur,
                                     np.zeros((_N + 1, 0)), moves=True)
    mt = min(_M, _N - t)
    x = np.asarray(bs2.qx[t]).reshape(_M, nu)
    np.testing.assert_allclose(x[:mt], moves, rtol=0, atol=1e-6)       # the shrunk problem's moves
    np.testing.assert_allclose(x[mt:], 0.0, rtol=0, atol=1e-9)         # masked moves stay at 0
    np.testing.assert_allclose(np.asarray(u), u_ref, rtol=0, atol=1e-6)
    np.testing.assert_allclose(float(info.slack), sl_ref, rtol=0, atol=1e-6)
