"""Tests for the shared weight helpers of jilmpc._misc against explicit constructions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jilmpc._misc import as_weight, lifted_weight, positive_vector, weight


def test_weight_forms_concrete_and_traced():
    M = np.array([[2.0, 0.5], [0.5, 1.0]])
    for value, ref in ((3.0, 3.0 * np.eye(2)), ([1.0, 2.0], np.diag([1.0, 2.0])), (M, M)):
        np.testing.assert_array_equal(weight(value, 2, "Q"), ref)
        np.testing.assert_array_equal(weight(value, 2, "Q"), as_weight(value, 2, "Q"))
        traced = jax.jit(lambda v: weight(v, 2, "Q"))(jnp.asarray(value))
        np.testing.assert_array_equal(traced, ref)
    with pytest.raises(ValueError, match="positive semidefinite"):
        weight(-1.0, 2, "Q")
    with pytest.raises(ValueError, match="positive definite"):
        weight(0.0, 2, "R", definite=True)
    with pytest.raises(ValueError, match="length 2"):
        jax.jit(lambda v: weight(v, 2, "Q"))(jnp.ones(3))


def test_lifted_weight_is_block_diagonal_or_given():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(2, 2))
    W = X @ X.T
    N = 4
    L = np.asarray(lifted_weight(W, 2, N, "S"))
    ref = np.zeros((2 * N, 2 * N))
    for t in range(N):
        ref[2 * t : 2 * t + 2, 2 * t : 2 * t + 2] = W
    np.testing.assert_allclose(L, ref, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(lifted_weight(0.5, 1, N, "S"), 0.5 * np.eye(N))
    np.testing.assert_array_equal(lifted_weight([1.0, 2.0], 2, 2, "S"), np.diag([1.0, 2.0, 1.0, 2.0]))
    Y = rng.normal(size=(2 * N, 2 * N))
    full = Y @ Y.T
    np.testing.assert_allclose(lifted_weight(full, 2, N, "S"), full, rtol=0, atol=1e-14)
    traced = jax.jit(lambda w: lifted_weight(w, 2, N, "S"))(jnp.asarray(W))
    np.testing.assert_allclose(traced, ref, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="S must be"):
        lifted_weight(np.eye(3), 2, N, "S")


def test_positive_vector():
    np.testing.assert_array_equal(positive_vector(100.0, 3, "E"), [100.0, 100.0, 100.0])
    np.testing.assert_array_equal(positive_vector([1.0, 2.0], 2, "E"), [1.0, 2.0])
    np.testing.assert_array_equal(jax.jit(lambda e: positive_vector(e, 2, "E"))(3.0), [3.0, 3.0])
    for bad in (0.0, [1.0, -1.0], np.inf):
        with pytest.raises(ValueError, match="E must be a positive finite"):
            positive_vector(bad, 2, "E")
    with pytest.raises(ValueError, match=r"\(2,\) vector"):
        positive_vector([1.0, 2.0, 3.0], 2, "E")
