"""Gradients of the closed loop with respect to every ILMPC weight (Q, S, R, P, W, E)
against central finite differences in float64, with the soft output bounds active: on
the full-reference path with the Kalman observer (2.34) and on the PTP path (4.20) with
the ILO (4.31)–(4.33). jax.grad goes through the offline design, jl.qp's implicit
backward of each step's QP and both observers.

Each weight is scaled by a factor s_i around 1; d loss / d s_i by central differences
with h = 1e-5 (truncation O(h²) ≈ 1e-10 relative, rounding ≈ 1e-16/h relative; the QPs
are solved by the polished active-set step to ~1e-12, and no active set changes within
±h). Tolerance: rtol 1e-6 of the largest component."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jilmpc as jl

from helpers import LinearTestPlant, kalman, random_model

NAMES = ("Q", "S", "R", "P", "W", "E")


def _scaled(ctrl, s):
    return eqx.tree_at(lambda c: tuple(getattr(c, n) for n in NAMES), ctrl,
                       tuple(getattr(ctrl, n) * s[i] for i, n in enumerate(NAMES)))


def _check(plant, ctrl, n_batches):
    def loss(s):
        rec = jl.simulate(plant, _scaled(ctrl, s), n_batches, jax.random.key(0))
        return jnp.sum(rec.error_norm ** 2) + jnp.sum(rec.u ** 2), rec

    # one compiled program gives the gradient and the loss values of the differences
    f = jax.jit(jax.value_and_grad(loss, has_aux=True))
    ones = jnp.ones(len(NAMES))
    (_, rec), g = f(ones)
    g = np.asarray(g)
    assert np.all(np.asarray(rec.status) == 0)
    assert float(jnp.max(rec.slack)) > 1e-3          # the soft output bounds are active
    h = 1e-5
    fd = np.array([(float(f(ones.at[i].add(h))[0][0]) - float(f(ones.at[i].add(-h))[0][0]))
                   / (2 * h) for i in range(len(NAMES))])
    assert np.all(np.abs(fd) > 1e-6 * np.max(np.abs(fd)))   # every weight moves the loss
    np.testing.assert_allclose(g, fd, rtol=0, atol=1e-6 * np.max(np.abs(fd)))


def _full_reference_case(rng):
    """(plant, ctrl): the full-reference ILMPC with soft output and hard Δu bounds, N = 10."""
    N = 10
    A, B, C = random_model(rng, 2, 1, 1)
    plant = LinearTestPlant(A * 1.05, B * 1.15, C, N)
    r = np.sin(np.linspace(0.3, 2.6, N))[:, None]
    ctrl = jl.ILMPC(jl.StateSpace(A, B, C), reference=r, p=6, m=3, Q=1.0, S=0.02, R=0.05, P=0.03,
                    W=0.1, E=30.0, y_bounds=(-0.7, 0.75), du_bounds=(-1.0, 1.0), K=kalman(A, B, C))
    return plant, ctrl


def test_every_weight_full_reference_kalman():
    rng = np.random.default_rng(21)
    plant, ctrl = _full_reference_case(rng)
    _check(plant, ctrl, 2)


def test_every_weight_ptp_ilo():
    rng = np.random.default_rng(22)
    N = 10
    A, B, C = random_model(rng, 2, 1, 2)
    plant = LinearTestPlant(A * 0.97, B * 1.1, C, N)
    pts = [[(3, 0.9), (N, 0.4)], [(6, -0.5)]]
    Ca = np.hstack([C, np.zeros((2, 1))])
    ctrl = jl.ILMPC(jl.StateSpace(A, B, C), points=pts, N=N, p=6, m=3, Q=np.diag([1.0, 0.7]),
                    S=0.02, R=0.05, P=0.03, W=0.1, E=np.array([40.0, 20.0]), y_bounds=(-0.6, 0.6),
                    K=kalman(A, B, C), observer=jl.LearningObserver(L=0.7 * np.linalg.pinv(Ca)))
    _check(plant, ctrl, 2)


def test_grid_of_weight_gradients_equals_each_setting_alone():
    """jax.vmap over 4 weight settings of the closed loop's value_and_grad (the shape of a
    tuning sweep over a grid: each lane its own H, so each step forms its own dual factors
    B_t = A_t L_t⁻ᵀ, jilmpc.qp.dual.step_factors) equals each setting differentiated alone,
    to 1e-9 relative (the same QPs and active sets; batched products round differently)."""
    rng = np.random.default_rng(21)
    plant, ctrl = _full_reference_case(rng)

    def loss(s):
        rec = jl.simulate(plant, _scaled(ctrl, s), 2, jax.random.key(0))
        return jnp.sum(rec.error_norm ** 2) + jnp.sum(rec.u ** 2)

    S = jnp.asarray(1.0 + 0.3 * rng.uniform(-1.0, 1.0, (4, len(NAMES))))
    grid = jax.jit(jax.vmap(jax.value_and_grad(loss)))
    v, g = grid(S)
    alone = jax.jit(jax.value_and_grad(loss))
    for i in range(S.shape[0]):
        v1, g1 = alone(S[i])
        np.testing.assert_allclose(float(v[i]), float(v1), rtol=1e-9)
        np.testing.assert_allclose(np.asarray(g[i]), np.asarray(g1), rtol=0,
                                   atol=1e-9 * float(jnp.max(jnp.abs(g1))))
