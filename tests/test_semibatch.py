"""Semi-batch reactor (4.78): dynamics against scipy's integrator, the feed gate, the
plant protocol under jit/vmap, and our linearisation against the thesis's model (4.79)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import jilmpc as jl
from jilmpc.plants import FeedGate, ODEPlant, SemiBatchReactor, linear_model


def _numpy_rhs(x, u):
    """(4.78) written out independently in NumPy (parameters from §4.4.4)."""
    T, CA, CB, CC, V = x
    Q, Tj = u
    r1 = 5.0969e16 * np.exp(-12305.0 / T) * CA * CB
    r2 = 2.2391e17 * np.exp(-13450.0 / T) * CB * CC
    return np.array([
        Q / V * (308.0 - T) - 3.75 / V * (T - Tj) + 28.5 * r1 + 20.5 * r2,
        -Q / V * CA - r1,
        Q / V * (0.9 - CB) - r1 - r2,
        -Q / V * CC + r1 - r2,
        Q,
    ])


def _batch(plant, u):
    state = plant.reset(jax.random.key(0), 1)

    def body(s, tu):
        t, ut = tu
        s = plant.step(s, ut, t)
        return s, plant.output(s, t + 1)[1]

    _, ys = jax.lax.scan(body, state, (jnp.arange(plant.N), u))
    return ys


def test_batch_matches_scipy_and_feed_gate():
    # Tolerance 1e-5 relative: both integrators run at rtol 1e-8..1e-10.
    N = 60
    plant = SemiBatchReactor(N=N)
    t = np.arange(N)
    u = np.stack([1.0 + 0.3 * np.sin(t / 7.0), 305.0 + 5.0 * np.cos(t / 11.0)], axis=1)
    ys = np.asarray(jax.jit(_batch)(plant, jnp.asarray(u)))
    x = np.array([298.0, 1.0, 0.0, 0.0, 50.0])
    ref = []
    for k in range(N):
        uk = u[k].copy()
        if k < 31:
            uk[0] = 0.0  # feed closed before t = 31 min
        x = solve_ivp(lambda s, z, uk=uk: _numpy_rhs(z, uk), (k, k + 1), x, method="DOP853",
                      rtol=1e-11, atol=1e-11).y[:, -1]
        ref.append([x[0], x[4] * x[3]])
    ref = np.array(ref)
    np.testing.assert_allclose(ys, ref, rtol=1e-6, atol=1e-6)
    # No feed before 31 min: yield stays exactly zero; it grows afterwards.
    assert np.all(ys[:31, 1] == 0.0)
    assert ys[40, 1] > 1.0


def test_protocol_vmap_noise_and_validation():
    plant = SemiBatchReactor(N=5, noise=jl.Noise(Rn=[0.01, 0.04]))
    assert isinstance(plant, ODEPlant) and isinstance(plant.gate, FeedGate)
    keys = jax.random.split(jax.random.key(1), 400)
    states = jax.vmap(plant.reset, in_axes=(0, None))(keys, 1)
    ym, yt = jax.vmap(plant.output, in_axes=(0, None))(states, 0)
    assert ym.shape == (400, 2)
    np.testing.assert_allclose(np.asarray(yt[0]), [298.0, 0.0])
    # Sample std of 400 draws: within ~4 standard errors of sqrt(Rn).
    np.testing.assert_allclose(np.std(np.asarray(ym - yt), axis=0), [0.1, 0.2], rtol=0.15)
    assert plant.measured_disturbance(plant.reset(keys[0], 1), 0).shape == (0,)   # one batch's state
    with pytest.raises(TypeError, match="unknown parameters"):
        SemiBatchReactor(k30=1.0)
    with pytest.raises(ValueError, match="x0"):
        SemiBatchReactor(x0=[298.0, 1.0, 0.0, 0.0, -1.0])


THESIS_AUG_A = np.array([
    [2.367, -1.300, -0.002, 0.088, 0.025],
    [1.631, -0.548, -0.003, 0.076, 0.027],
    [0.003, -0.003, 1, 1, 0],
    [0, 0, 0, 1, 0],
    [0, 0, 0, 0, 1],
])


def test_linearisation_against_thesis_model():
    """jax.jacfwd at (x_s, u_s) → ZOH → minimal realisation → incremental form (4.79).

    Structure agrees with the thesis: 5 states, two removed by the minimal
    realisation, 5 after augmentation, an integrator (eigenvalue 1) kept. The
    T_j → T Markov parameters agree to ~1 %; the Q_feed column and the two slow
    eigenvalues do not (the thesis's printed model is not reproducible from its
    stated operating point: see experiments/ch4_example4.py), so that is only reported.
    """
    from jilmpc_experiments.ch4_example4 import (
        U_S,
        X_S,
        compare_models,
        linearised_model,
        thesis_model,
    )

    lin = linearised_model()
    assert lin.n_x == 5 and lin.n_u == 2 and lin.n_y == 2
    np.testing.assert_allclose(np.asarray(lin.A[3:, 3:]), np.eye(2), atol=1e-12)
    thesis = thesis_model(augmented=True)
    np.testing.assert_allclose(np.asarray(thesis.A), THESIS_AUG_A)
    cmp = compare_models(lin, thesis, n=10)
    assert cmp["minimal_order"] == 3
    # Both have an (almost) pure integrator in the core model (yield ∝ ∫ C_B).
    assert abs(max(cmp["eig_linearised"]) - 1.0) < 1e-9
    assert abs(max(cmp["eig_thesis"]) - 1.0) < 1e-4
    M_lin, M_th = np.asarray(cmp["markov_linearised"]), np.asarray(cmp["markov_thesis"])
    np.testing.assert_allclose(M_lin[:, 0, 1], M_th[:, 0, 1], rtol=0.02)
    # Our model: at C_B = 0 the jacket temperature does not reach the yield.
    assert np.max(np.abs(M_lin[:, 1, 1])) < 1e-12
    # Sign agreement of the Q_feed → T and Q_feed → yield responses.
    assert np.all(M_lin[:, 0, 0] > 0) and np.all(M_th[:, 0, 0] > 0)
    assert np.all(M_lin[1:, 1, 0] > 0) and np.all(M_th[1:, 1, 0] > 0)
    assert jl.systems.incremental_observable(linear_model(SemiBatchReactor(), X_S, U_S))


def test_deviation_offsets():
    """u_offset/y_offset shift the protocol's input and output exactly."""
    N = 40
    u = jnp.stack([jnp.full(N, 1.0), jnp.full(N, 305.0)], axis=1)
    ys = _batch(SemiBatchReactor(N=N), u)
    off = SemiBatchReactor(N=N, u_offset=[0.0, 298.15], y_offset=[298.15, 0.0])
    ys_dev = _batch(off, u - jnp.array([[0.0, 298.15]]))
    np.testing.assert_allclose(np.asarray(ys_dev), np.asarray(ys - jnp.array([[298.15, 0.0]])),
                               atol=1e-9)


def test_linear_model_is_jacfwd_zoh_minreal_incremental():
    """jl.linear_model of the reactor equals the steps done by hand with jilmpc.systems."""
    plant = SemiBatchReactor()
    x_s, u_s = jnp.asarray([298.15, 1.0, 0.0, 1.0, 100.0]), jnp.asarray([0.0, 298.15])
    A_c, B_c = jl.systems.linearize(lambda x, u: plant.function(0.0, x, u, plant.params), x_s, u_s)
    C_c = jax.jacfwd(plant.output_map)(x_s)
    # the Jacobian's T-row against central differences of the independent NumPy field
    h = 1e-6
    for j in range(5):
        e = np.zeros(5)
        e[j] = h
        fd = (_numpy_rhs(np.asarray(x_s) + e, np.asarray(u_s)) - _numpy_rhs(np.asarray(x_s) - e, np.asarray(u_s))) / (2 * h)
        np.testing.assert_allclose(np.asarray(A_c)[:, j], fd, rtol=1e-6, atol=1e-8)
    core = jl.systems.minimal_realization(jl.systems.c2d(A_c, B_c, C_c, dt=1.0))
    for aug, ref in ((False, core), (True, jl.systems.incremental(core))):
        m = linear_model(plant, x_s, u_s, augmented=aug)
        for a, b in ((m.A, ref.A), (m.B, ref.B), (m.C, ref.C)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
