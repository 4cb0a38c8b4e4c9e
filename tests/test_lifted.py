"""Tests for jilmpc.lifted against explicit loops and the thesis's Example 4.1."""

import jax
import numpy as np
import pytest

from jilmpc.lifted import (
    block_toeplitz,
    cumulative_matrix,
    difference_matrix,
    disturbance_matrix,
    extraction_matrix,
    extraction_vector,
    first_block,
    horizon_matrices,
    input_toeplitz,
    lifted,
    parse_points,
    stacked_identity,
)
from jilmpc.systems import StateSpace


def _sys(rng, n_x=3, n_u=2, n_y=2, n_d=1):
    A = rng.normal(size=(n_x, n_x))
    A = 0.9 * A / max(abs(np.linalg.eigvals(A)))
    return StateSpace(A, rng.normal(size=(n_x, n_u)), rng.normal(size=(n_y, n_x)),
                      Bd=rng.normal(size=(n_x, n_d)) if n_d else None)


def _simulate(sys, u, x0, d=None):
    A, B, C, Bd = (np.asarray(M) for M in (sys.A, sys.B, sys.C, sys.Bd))
    x, ys = x0, []
    for t in range(u.shape[0]):
        x = A @ x + B @ u[t] + (Bd @ d[t] if d is not None else 0.0)
        ys.append(C @ x)
    return np.concatenate(ys)  # [y(1); …; y(N)], time-major


def test_lifted_equals_simulation_mimo():
    rng = np.random.default_rng(0)
    sys = _sys(rng)
    N = 7
    G, F = lifted(sys, N)
    assert G.shape == (N * 2, N * 2) and F.shape == (N * 2, 3)
    u = rng.normal(size=(N, 2))
    x0 = rng.normal(size=3)
    # tolerance: explicit loop vs matrix product, rounding only
    np.testing.assert_allclose(G @ u.reshape(-1) + F @ x0, _simulate(sys, u, x0), atol=1e-12)


def test_lifted_blocks_explicit():
    rng = np.random.default_rng(1)
    sys = _sys(rng, n_d=0)
    A, B, C = (np.asarray(M) for M in (sys.A, sys.B, sys.C))
    N = 5
    G, F = lifted(sys, N)
    G, F = np.asarray(G), np.asarray(F)
    for i in range(N):
        np.testing.assert_allclose(F[2 * i : 2 * i + 2], C @ np.linalg.matrix_power(A, i + 1), atol=1e-14)
        for j in range(N):
            blk = G[2 * i : 2 * i + 2, 2 * j : 2 * j + 2]
            ref = C @ np.linalg.matrix_power(A, i - j) @ B if i >= j else np.zeros((2, 2))
            np.testing.assert_allclose(blk, ref, atol=1e-14)


def test_horizon_matrices_229():
    rng = np.random.default_rng(2)
    sys = _sys(rng, n_d=0)
    A, B, C = (np.asarray(M) for M in (sys.A, sys.B, sys.C))
    p, m = 6, 3
    G, F = horizon_matrices(sys, p, m)
    assert G.shape == (p * 2, m * 2) and F.shape == (p * 2, 3)
    Gfull, Ffull = lifted(sys, p)
    np.testing.assert_allclose(G, Gfull[:, : m * 2], atol=0)
    np.testing.assert_allclose(F, Ffull, atol=0)
    # last block of the last block row: C A^{p-m} B, as printed in (2.29)
    np.testing.assert_allclose(G[-2:, -2:], C @ np.linalg.matrix_power(A, p - m) @ B, atol=1e-14)
    with pytest.raises(ValueError, match="m .* must be ≤ p"):
        horizon_matrices(sys, 3, 4)


def test_disturbance_matrix_261():
    rng = np.random.default_rng(3)
    sys = _sys(rng, n_d=2)
    A, C, Bd = (np.asarray(M) for M in (sys.A, sys.C, sys.Bd))
    p, p_d = 5, 2
    Gd = np.asarray(disturbance_matrix(sys, p, p_d))
    assert Gd.shape == (p * 2, p_d * 2)
    for i in range(p):
        for j in range(p_d):
            ref = C @ np.linalg.matrix_power(A, i - j) @ Bd if i >= j else 0.0
            np.testing.assert_allclose(Gd[2 * i : 2 * i + 2, 2 * j : 2 * j + 2], ref, atol=1e-14)
    # the response to d(t), d(t+1) with later d = 0, by simulation (x0 = 0, u = 0)
    d = np.zeros((p, 2))
    d[:p_d] = rng.normal(size=(p_d, 2))
    y = _simulate(sys, np.zeros((p, 2)), np.zeros(3), d)
    np.testing.assert_allclose(Gd @ d[:p_d].reshape(-1), y, atol=1e-12)
    # hold=True: d(t+p_d-1) held to the end of the horizon
    Gh = np.asarray(disturbance_matrix(sys, p, p_d, hold=True))
    dh = d.copy()
    dh[p_d:] = d[p_d - 1]
    np.testing.assert_allclose(Gh @ d[:p_d].reshape(-1), _simulate(sys, np.zeros((p, 2)), np.zeros(3), dh),
                               atol=1e-12)
    assert disturbance_matrix(_sys(rng, n_d=0), 4, 1).shape == (8, 0)
    with pytest.raises(ValueError, match="p_d"):
        disturbance_matrix(sys, 3, 4)


def test_two_I_L_and_I_a_I_m():
    m, n_u = 4, 2
    IL = np.asarray(cumulative_matrix(m, n_u))
    D = np.asarray(difference_matrix(m, n_u))
    Im = np.asarray(stacked_identity(m, n_u))
    Ia = np.asarray(first_block(m, n_u))
    assert IL.shape == D.shape == (8, 8) and Im.shape == Ia.shape == (8, 2)
    np.testing.assert_allclose(IL @ D, np.eye(8), atol=0)  # inverses of each other
    rng = np.random.default_rng(4)
    u_prev = rng.normal(size=2)
    du = rng.normal(size=(m, 2))
    u = u_prev + np.cumsum(du, axis=0)
    np.testing.assert_allclose(Im @ u_prev + IL @ du.reshape(-1), u.reshape(-1), atol=1e-14)  # (2.35)
    np.testing.assert_allclose(D @ u.reshape(-1) - Ia @ u_prev, du.reshape(-1), atol=1e-14)  # (4.22)
    np.testing.assert_array_equal(Ia[:2], np.eye(2))
    np.testing.assert_array_equal(Ia[2:], 0.0)
    np.testing.assert_array_equal(D[2:4, 0:2], -np.eye(2))


def test_example_4_1_exact():
    times = [[2, 4], [2, 5]]  # (4.9)
    z = np.asarray(extraction_vector(times, n_y=2, N=5))
    np.testing.assert_array_equal(z, [0, 0, 1, 1, 0, 0, 1, 0, 0, 1])  # (4.13)
    # Ψ^1 = {3, 7}, Ψ^2 = {4, 10}, Ψ = {3, 4, 7, 10} (4.10)-(4.12), 1-based
    np.testing.assert_array_equal(np.flatnonzero(z) + 1, [3, 4, 7, 10])
    Z = np.asarray(extraction_matrix(times, n_y=2, N=5))
    Z_thesis = np.zeros((4, 10))
    for r, c in enumerate([3, 4, 7, 10]):
        Z_thesis[r, c - 1] = 1.0
    np.testing.assert_array_equal(Z, Z_thesis)  # (4.14)
    Zp = np.asarray(extraction_matrix(times, n_y=2, N=5, t=2, p=2))
    np.testing.assert_array_equal(Zp, [[0, 0, 1, 0]])  # (4.15)-(4.16)
    # Z y picks y^1(2), y^2(2), y^1(4), y^2(5)
    y = np.arange(1.0, 11.0)
    np.testing.assert_array_equal(Z @ y, [3, 4, 7, 10])


def test_extraction_window_past_end_and_padding():
    times = [[2, 4], [2, 5]]
    Zp = np.asarray(extraction_matrix(times, n_y=2, N=5, t=3, p=4))  # window y(4..7), past N
    assert Zp.shape == (2, 8)
    np.testing.assert_array_equal(np.flatnonzero(Zp.sum(0)), [0, 3])  # y^1(4), y^2(5)
    Zpad = np.asarray(extraction_matrix(times, n_y=2, N=5, t=3, p=4, pad_rows=4))
    assert Zpad.shape == (4, 8)
    np.testing.assert_array_equal(Zpad[:2], Zp)
    np.testing.assert_array_equal(Zpad[2:], 0)
    assert extraction_matrix(times, 2, 5, t=0, p=1).shape == (0, 2)
    # SISO flat list, empty output list
    np.testing.assert_array_equal(extraction_vector([1, 3], n_y=1, N=3), [1, 0, 1])
    np.testing.assert_array_equal(extraction_vector([[], [3]], n_y=2, N=3), [0, 0, 0, 0, 0, 1])


@pytest.mark.parametrize(
    "times, match",
    [
        ([[0, 4], [2, 5]], "outside 1..N"),
        ([[2, 6], [2, 5]], "outside 1..N"),
        ([[4, 2], [2, 5]], "not sorted"),
        ([[2, 2], [2, 5]], "duplicated"),
        ([[2, 4]], "expected n_y = 2"),
    ],
)
def test_extraction_validation(times, match):
    with pytest.raises(ValueError, match=match):
        extraction_matrix(times, n_y=2, N=5)


def test_extraction_validation_types_and_window():
    with pytest.raises(TypeError, match="integers"):
        extraction_vector([[2.5], [1]], n_y=2, N=5)
    with pytest.raises(ValueError, match="both t and p"):
        extraction_matrix([[2], [3]], 2, 5, t=1)
    with pytest.raises(ValueError, match="t must be"):
        extraction_matrix([[2], [3]], 2, 5, t=5, p=1)
    with pytest.raises(ValueError, match="pad_rows"):
        extraction_matrix([[2], [3]], 2, 5, pad_rows=1)


def test_block_toeplitz_explicit_loop_padding_and_cols():
    rng = np.random.default_rng(11)
    for L, rows, cols in ((6, 6, None), (3, 6, None), (8, 5, 3), (2, 4, 4)):
        g = rng.normal(size=(L, 2, 3))
        T = np.asarray(block_toeplitz(g, rows, cols))
        c = rows if cols is None else cols
        ref = np.zeros((rows * 2, c * 3))
        for i in range(rows):
            for j in range(c):
                if i >= j and i - j < L:
                    ref[2 * i : 2 * i + 2, 3 * j : 3 * j + 3] = g[i - j]
        np.testing.assert_array_equal(T, ref)
    gj = jax.jit(lambda g: block_toeplitz(g, 4))(g)
    np.testing.assert_array_equal(gj, block_toeplitz(g, 4))
    with pytest.raises(ValueError, match="g must be"):
        block_toeplitz(np.ones((3, 2)), 3)


def test_input_toeplitz_explicit_loop():
    rng = np.random.default_rng(12)
    N, m = 6, 2
    u = rng.normal(size=(N, m))
    for p in (N, 3):
        U = np.asarray(input_toeplitz(u, p))
        ref = np.zeros((m * p, N))
        for i in range(p):
            for j in range(N):
                if j >= i:
                    ref[m * i : m * i + m, j] = u[j - i]
        np.testing.assert_array_equal(U, ref)
    # Y_k = g U_k reproduces the convolution y(t) = Σ_i g_i u(t−1−i), t = 1..N
    g = rng.normal(size=(N, 1, m))
    grow = g.transpose(1, 0, 2).reshape(1, N * m)
    y = grow @ np.asarray(input_toeplitz(u, N))
    for t in range(1, N + 1):
        assert abs(y[0, t - 1] - sum(g[i, 0] @ u[t - 1 - i] for i in range(t))) < 1e-12


def test_parse_points_explicit_loop():
    rng = np.random.default_rng(13)
    N, n_y = 9, 3
    pts = [[(int(t), float(rng.normal())) for t in sorted(rng.choice(np.arange(1, N + 1), 3, replace=False))]
           for _ in range(n_y)]
    pts[1] = []  # an output without points
    rp = parse_points(pts, n_y, N)
    ref, mask, entries = np.zeros((N, n_y)), np.zeros((N, n_y)), []
    for i, out in enumerate(pts):
        for t, v in out:
            ref[t - 1, i], mask[t - 1, i] = v, 1.0
            entries.append(((t - 1) * n_y + i, v))
    entries.sort()
    np.testing.assert_array_equal(rp.reference, ref)
    np.testing.assert_array_equal(rp.mask, mask)
    np.testing.assert_array_equal(rp.rows, [r for r, _ in entries])
    np.testing.assert_array_equal(rp.r_tilde, [v for _, v in entries])
    assert rp.times == tuple(tuple(t for t, _ in out) for out in pts)
    assert rp.values == tuple(tuple(v for _, v in out) for out in pts)
    # z of (4.6) and Z of (4.8) are the mask and the rows
    np.testing.assert_array_equal(extraction_vector(rp.times, n_y, N), mask.reshape(-1))
    np.testing.assert_array_equal(extraction_vector(rp, n_y, N), mask.reshape(-1))
    Z = np.asarray(extraction_matrix(rp.times, n_y, N))
    np.testing.assert_array_equal(Z @ ref.reshape(-1), rp.r_tilde)
    assert parse_points(rp, n_y, N) is rp
    # SISO flat list of pairs, NumPy integer times
    flat = parse_points([(np.int64(2), 1.0), (4, -1.0)], 1, 5)
    np.testing.assert_array_equal(flat.rows, [1, 3])
    assert flat.times == ((2, 4),)


@pytest.mark.parametrize(
    "points, err, match",
    [
        ("abc", TypeError, "points must be a list"),
        ([[(2, 1.0)]], ValueError, "expected n_y = 2"),
        ([[(2, 1.0)], 3], TypeError, r"points\[1\] must be a list"),
        ([[(2, 1.0)], [(3,)]], TypeError, r"points\[1\] entries must be \(t, value\) pairs"),
        ([[(2.0, 1.0)], []], TypeError, r"points\[0\] must hold integers"),
        ([[(True, 1.0)], []], TypeError, r"points\[0\] must hold integers"),
        ([[(0, 1.0)], []], ValueError, r"points\[0\] has time 0 outside 1..N"),
        ([[], [(6, 1.0)]], ValueError, r"points\[1\] has time 6 outside 1..N"),
        ([[(2, 1.0), (2, 0.0)], []], ValueError, r"points\[0\] has duplicated times \[2\]"),
        ([[(3, 1.0), (2, 0.0)], []], ValueError, r"points\[0\] times \[3, 2\] are not sorted"),
        ([[(2, np.nan)], []], ValueError, r"points\[0\]: the value at time 2 is not finite"),
        ([[(2, "x")], []], TypeError, r"points\[0\]: the value at time 2 must be a number"),
        ([[], []], ValueError, "no reference point"),
    ],
)
def test_parse_points_rules(points, err, match):
    with pytest.raises(err, match=match):
        parse_points(points, n_y=2, N=5)
