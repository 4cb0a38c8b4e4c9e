"""Tests of jilmpc.qp against independent solvers (quadprog, OSQP), finite differences,
an unrolled fixed-iteration mode, and explicit Python loops.

Tolerances: x to relative 1e-7 of the reference (its own accuracy is ~1e-9 on these
problems) and KKT residuals ≤ 1e-8 (relative to the data scale); gradients to 1e-5
relative against central differences (step 1e-6, truncation error ~1e-10).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import quadprog

from jilmpc import qp

from helpers import jaxpr_eqns, osqp_solve

# ---------------------------------------------------------------- problem generators


def random_qp(rng, n, m, cond=None, scale=None):
    """Feasible strictly convex QP with mixed rows (eq, two-sided, one-sided, inactive)."""
    cond = 10 ** rng.uniform(0, 6) if cond is None else cond
    scale = 10 ** rng.uniform(-1, 1) if scale is None else scale
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    ev = np.logspace(0, -np.log10(cond), n) * scale
    H = (Q * ev) @ Q.T
    H = 0.5 * (H + H.T)
    A = rng.standard_normal((m, n))
    xf = rng.standard_normal(n)
    Ax = A @ xf
    kind = rng.integers(0, 5, m)          # 0 eq, 1 two-sided, 2 upper, 3 lower, 4 inactive
    n_eq = 0
    for i in range(m):                    # at most n//2 equalities (independent rows)
        if kind[i] == 0:
            n_eq += 1
            if n_eq > n // 2:
                kind[i] = 1
    lo = Ax - rng.uniform(0.0, 1.0, m)
    hi = Ax + rng.uniform(0.0, 1.0, m)
    lo = np.where(kind == 0, Ax, lo)
    hi = np.where(kind == 0, Ax, hi)
    lo = np.where((kind == 2) | (kind == 4), -np.inf, lo)
    hi = np.where((kind == 3) | (kind == 4), np.inf, hi)
    f = rng.standard_normal(n) * 3.0 * scale
    return H, f, A, lo, hi


def quadprog_ref(H, f, A, lo, hi):
    """Goldfarb–Idnani active-set reference (exact for strictly convex problems)."""
    eq = np.isfinite(lo) & np.isfinite(hi) & (lo == hi)
    up = np.isfinite(hi) & ~eq
    low = np.isfinite(lo) & ~eq
    C = np.concatenate([A[eq], -A[up], A[low]], axis=0)
    b = np.concatenate([lo[eq], -hi[up], lo[low]])
    if C.shape[0] == 0:
        return np.linalg.solve(H, -f)
    x = quadprog.solve_qp(H, -f, C.T, b, int(eq.sum()))[0]
    return x


def pad(H, f, A, lo, hi, n_pad, m_pad):
    n, m = H.shape[0], A.shape[0]
    Hp = np.eye(n_pad)
    Hp[:n, :n] = H
    fp = np.zeros(n_pad)
    fp[:n] = f
    Ap = np.zeros((m_pad, n_pad))
    Ap[:m, :n] = A
    lop = np.full(m_pad, -np.inf)
    hip = np.full(m_pad, np.inf)
    lop[:m], hip[:m] = lo, hi
    return Hp, fp, Ap, lop, hip


@jax.jit
def _batch_solve(H, f, A, lo, hi):
    return jax.vmap(qp.solve_prepared)(jax.vmap(qp.prepare)(H, A), f, lo, hi)


def _kkt(H, f, A, lo, hi, x, y):
    """Relative KKT residuals in NumPy (independent of the solver's own check)."""
    Ax = A @ x
    prim = np.max(np.maximum(np.maximum(Ax - hi, lo - Ax), 0.0), initial=0.0)
    dual = np.max(np.abs(H @ x + f + A.T @ y))
    yp, yn = np.maximum(y, 0.0), np.minimum(y, 0.0)
    with np.errstate(invalid="ignore"):
        comp = np.max(np.where(yp > 0, yp * (hi - Ax), 0.0) - np.where(yn < 0, yn * (Ax - lo), 0.0),
                      initial=0.0)
    ps = max(1.0, np.max(np.abs(Ax), initial=0.0))
    ds = max(1.0, np.max(np.abs(H @ x)), np.max(np.abs(f)))
    return prim / ps, dual / ds, comp / (ps * ds)


# ---------------------------------------------------------------- accuracy


def test_accuracy_300_random_problems():
    """300 problems, n in 1..120, m up to 6n, cond up to 1e6: x vs quadprog to 1e-7."""
    rng = np.random.default_rng(42)
    classes = [((1, 40), 40, 240, 280), ((41, 120), 120, 720, 20)]
    worst_err, worst_kkt, count, unsolved = 0.0, 0.0, 0, []
    for (n_lo, n_hi), n_pad, m_pad, k in classes:
        probs, refs, sizes = [], [], []
        for j in range(k):
            n = n_hi if j == 0 else int(rng.integers(n_lo, n_hi + 1))
            m = int(rng.integers(0, 6 * n + 1)) if j else 6 * n
            cond = 1e6 if j == 1 else None
            prob = random_qp(rng, n, m, cond=cond)
            refs.append(quadprog_ref(*prob))
            probs.append(pad(*prob, n_pad, m_pad))
            sizes.append((n, m, prob))
        stacked = [jnp.asarray(np.stack(z)) for z in zip(*probs, strict=True)]
        sol = _batch_solve(*stacked)
        status = np.asarray(sol.status)
        for j, (n, m, prob) in enumerate(sizes):
            x = np.asarray(sol.x[j, :n])
            y = np.asarray(sol.y[j, :m])
            err = np.max(np.abs(x - refs[j]), initial=0.0) / max(1.0, np.max(np.abs(refs[j])))
            if status[j] != qp.SOLVED:
                unsolved.append((n, m, int(status[j]), err))
                continue
            worst_err = max(worst_err, err)
            worst_kkt = max(worst_kkt, *_kkt(*prob, x, y))
            count += 1
    print(f"solved {count}/300, worst rel. error {worst_err:.2e}, worst KKT {worst_kkt:.2e}")
    assert count == 300, f"not SOLVED (n, m, status, err): {unsolved}"
    assert worst_err <= 1e-7, worst_err
    assert worst_kkt <= 1e-8, worst_kkt


def degenerate_qp(rng, n):
    """QP with a known solution x* at a degenerate vertex: 1.5n + 1 active rows (dependent),
    multipliers y* ≥ 0 (some zero: weakly active), f = −Hx* − A_Sᵀy*; plus inactive rows."""
    k, m_in = n + n // 2 + 1, 2 * n
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    H = (Q * np.logspace(0, -2, n)) @ Q.T
    H = 0.5 * (H + H.T)
    xs = rng.standard_normal(n)
    A = rng.standard_normal((k + m_in, n))
    ys = rng.uniform(0.1, 2.0, k) * (rng.uniform(size=k) > 0.25)
    sign = np.where(rng.uniform(size=k) > 0.5, 1.0, -1.0)     # upper (+) or lower (−) bound
    Ax = A @ xs
    lo = Ax - rng.uniform(0.2, 1.0, k + m_in)
    hi = Ax + rng.uniform(0.2, 1.0, k + m_in)
    lo[:k] = np.where(sign < 0, Ax[:k], lo[:k])
    hi[:k] = np.where(sign > 0, Ax[:k], hi[:k])
    f = -H @ xs - A[:k].T @ (sign * ys)
    return (H, f, A, lo, hi), xs


def test_degenerate_vertices_dependent_active_rows():
    """Known x* at vertices with more active rows than variables (non-unique y)."""
    rng = np.random.default_rng(21)
    probs = [degenerate_qp(rng, n) for n in (2, 3, 5, 9, 12, 16) for _ in range(3)]
    padded = [pad(*p, 16, 60) for p, _ in probs]
    sol = _batch_solve(*(jnp.asarray(np.stack(z)) for z in zip(*padded, strict=True)))
    assert np.all(np.asarray(sol.status) == qp.SOLVED)
    for j, (prob, xs) in enumerate(probs):
        n, m = prob[2].shape[1], prob[2].shape[0]
        x, y = np.asarray(sol.x[j, :n]), np.asarray(sol.y[j, :m])
        assert np.max(np.abs(x - xs)) <= 1e-7 * max(1.0, np.max(np.abs(xs))), n
        assert max(_kkt(*prob, x, y)) <= 1e-8, n


def test_matches_osqp_reference_and_box_path():
    rng = np.random.default_rng(1)
    for n, m in [(12, 40)]:
        prob = random_qp(rng, n, m, cond=1e4)
        sol = qp.solve(*prob)
        xr = osqp_solve(*prob)[0]
        assert int(sol.status) == qp.SOLVED
        np.testing.assert_allclose(sol.x, xr, rtol=0, atol=1e-7 * max(1, np.max(np.abs(xr))))
    # box-only: A=None and A=I take the FISTA path; compare with quadprog
    for n in (1, 12):
        H, f, _, _, _ = random_qp(rng, n, 0, cond=1e3)
        lo = -rng.uniform(0, 1, n)
        hi = rng.uniform(0, 1, n)
        lo[0] = -np.inf
        xr = quadprog_ref(H, f, np.eye(n), lo, hi)
        for A in (None, np.eye(n)):
            sol = qp.solve(H, f, A, lo, hi)
            assert int(sol.status) == qp.SOLVED
            np.testing.assert_allclose(sol.x, xr, rtol=0, atol=1e-8 * max(1, np.max(np.abs(xr))))
            assert sol.y.shape == (n,)
            assert float(sol.dual_residual) <= 1e-8 * max(1, np.max(np.abs(f)))


def test_soft_rows_equal_explicit_slack():
    """Soft rows (penalty ½w·dist²) equal the slack form min ½xᵀHx+fᵀx+½w s², lo−s ≤ Ax ≤ hi+s."""
    rng = np.random.default_rng(3)
    n, m = 8, 12
    H, f, A, lo, hi = random_qp(rng, n, m, cond=100.0)
    f = f * 20.0                           # push the solution against the soft rows
    soft = np.full(m, np.inf)
    soft[:5] = [0.5, 2.0, 10.0, 1.0, 3.0]
    lo[:5] = np.where(np.isfinite(lo[:5]), lo[:5], -1.0)
    hi[:5] = np.where(np.isfinite(hi[:5]), hi[:5], 1.0)
    hi[:5] = np.maximum(hi[:5], lo[:5])
    sol = qp.solve(H, f, A, lo, hi, soft=soft)
    assert int(sol.status) == qp.SOLVED
    k = 5                                  # explicit slacks s_i ≥ 0 for the soft rows
    Hs = np.zeros((n + k, n + k))
    Hs[:n, :n] = H
    Hs[n:, n:] = np.diag(soft[:5])
    fs = np.concatenate([f, np.zeros(k)])
    S = np.zeros((m, k))
    S[np.arange(5), np.arange(5)] = 1.0
    As = np.block([[A, np.zeros((m, k))], [A[:5], -S[:5]], [np.zeros((k, n)), np.eye(k)]])
    As[:5, n:] = -S[:5]                   # lo - s ≤ Ax for soft rows: Ax + s ≥ lo
    A_lo = np.concatenate([A[:5], np.eye(k)], axis=1)   # Ax + s ≥ lo
    A_hi = np.concatenate([A[:5], -np.eye(k)], axis=1)  # Ax - s ≤ hi
    Ah = np.concatenate([A[5:], np.zeros((m - 5, k))], axis=1)
    Aall = np.concatenate([Ah, A_lo, A_hi, np.concatenate([np.zeros((k, n)), np.eye(k)], 1)])
    lall = np.concatenate([lo[5:], lo[:5], np.full(k, -np.inf), np.zeros(k)])
    hall = np.concatenate([hi[5:], np.full(k, np.inf), hi[:5], np.full(k, np.inf)])
    xr = osqp_solve(Hs, fs, Aall, lall, hall)[0][:n]
    xq = quadprog_ref(Hs + 1e-14 * np.eye(n + k), fs, Aall, lall, hall)[:n]
    np.testing.assert_allclose(xq, xr, atol=1e-6)
    np.testing.assert_allclose(sol.x, xq, rtol=0, atol=1e-7 * max(1, np.max(np.abs(xq))))
    viol = np.maximum(np.maximum(A[:5] @ xq - hi[:5], lo[:5] - A[:5] @ xq), 0)
    assert np.max(viol) > 1e-3                                  # soft rows are really used
    y_expect = soft[:5] * (A[:5] @ np.asarray(sol.x) - np.clip(A[:5] @ np.asarray(sol.x),
                                                                lo[:5], hi[:5]))
    np.testing.assert_allclose(sol.y[:5], y_expect, atol=1e-7 * max(1, np.max(np.abs(y_expect))))


# ---------------------------------------------------------------- status and errors


def _finite(sol):
    return bool(np.all(np.isfinite(sol.x)) and np.all(np.isfinite(sol.y)))


def test_status_infeasible_unbounded_max_iter():
    # the small problems are padded (H = I on the extra variables, rows without bounds) into
    # the (12, 40) shape of test_matches_osqp_reference_and_box_path: one compiled solve
    H = np.eye(2)
    f = np.array([1.0, -1.0])
    A = np.array([[1.0, 1.0], [1.0, 1.0], [1.0, 0.0]])
    sol = qp.solve(*pad(H, f, A, np.array([1.0, -np.inf, -1.0]), np.array([np.inf, 0.0, 1.0]),
                        12, 40))
    assert int(sol.status) == qp.PRIMAL_INFEASIBLE and _finite(sol)
    # unbounded: H PSD, f pushes x[1] → -inf along a free direction
    Hs = np.diag([1.0, 0.0])
    sol = qp.solve(*pad(Hs, np.array([0.0, 1.0]), np.array([[1.0, 0.0]]), np.array([-1.0]),
                        np.array([1.0]), 12, 40))
    assert int(sol.status) == qp.DUAL_INFEASIBLE and _finite(sol)
    rng = np.random.default_rng(5)
    prob = random_qp(rng, 12, 40, cond=1e5)
    sol = qp.solve(*prob, settings=qp.QPSettings(max_iter=10, polish=False))
    assert int(sol.status) == qp.MAX_ITER and _finite(sol)
    assert int(sol.iterations) == 10


def test_bad_arguments_raise_before_tracing():
    H = np.eye(2)
    f = np.zeros(2)
    A = np.ones((1, 2))
    with pytest.raises(ValueError, match="symmetric"):
        qp.solve(np.array([[1.0, 2.0], [0.0, 1.0]]), f, A, [0.0], [1.0])
    with pytest.raises(ValueError, match="f must have shape"):
        qp.solve(H, np.zeros(3), A, [0.0], [1.0])
    with pytest.raises(ValueError, match="A must have shape"):
        qp.solve(H, f, np.ones((1, 3)), [0.0], [1.0])
    with pytest.raises(ValueError, match="lo must have shape"):
        qp.solve(H, f, A, [0.0, 0.0], [1.0])
    with pytest.raises(ValueError, match="lo > hi"):
        qp.solve(H, f, A, [2.0], [1.0])
    with pytest.raises(ValueError, match="square"):
        qp.solve(np.ones((2, 3)), f, A, [0.0], [1.0])
    with pytest.raises(ValueError, match="soft"):
        qp.solve(H, f, A, [0.0], [1.0], soft=[0.0])


# ---------------------------------------------------------------- batching, warm start


def test_vmap_1000_problems_equals_loop():
    rng = np.random.default_rng(7)
    n, m, K = 3, 5, 1000
    probs = [random_qp(rng, n, m, cond=10.0) for _ in range(K)]
    H, f, A, lo, hi = (jnp.asarray(np.stack(z)) for z in zip(*probs, strict=True))
    batched = _batch_solve(H, f, A, lo, hi)
    one = jax.jit(lambda *a: qp.solve_prepared(qp.prepare(a[0], a[2]), a[1], a[3], a[4]))
    # every 4th lane (250, spread over the batch) solved alone, one problem per call
    lanes = np.arange(0, K, 4)
    xs = np.stack([np.asarray(one(*(z[k] for z in (H, f, A, lo, hi))).x) for k in lanes])
    np.testing.assert_allclose(np.asarray(batched.x)[lanes], xs, rtol=0, atol=1e-10)
    assert np.all(np.asarray(batched.status) == qp.SOLVED)


def test_shared_preparation_and_warm_start():
    rng = np.random.default_rng(8)
    H, f, A, lo, hi = random_qp(rng, 12, 40, cond=1e2)
    fs = jnp.asarray(f)[None, :] * (1.0 + 0.1 * jnp.arange(16.0))[:, None]
    # one preparation shared by the 16 right-hand sides (in_axes None), one program
    shared = jax.vmap(qp.solve_prepared, in_axes=(None, 0, None, None))
    sols = jax.jit(lambda H, A, fs, lo, hi: shared(qp.prepare(H, A), fs, lo, hi))(H, A, fs, lo, hi)
    for k in (0, 7, 15):
        xr = quadprog_ref(H, np.asarray(fs[k]), A, lo, hi)
        np.testing.assert_allclose(sols.x[k], xr, atol=1e-8 * max(1, np.max(np.abs(xr))))
    cold = qp.solve(H, f, A, lo, hi)
    warm = qp.solve(H, f, A, lo, hi, x0=cold.x, y0=cold.y)
    assert int(warm.iterations) < int(cold.iterations)
    np.testing.assert_allclose(warm.x, cold.x, atol=1e-10)


# ---------------------------------------------------------------- differentiation


def _grad_problem():
    """Non-degenerate point: strictly complementary, active rows independent."""
    rng = np.random.default_rng(11)
    n, m = 5, 8
    H, f, A, lo, hi = random_qp(rng, n, m, cond=10.0, scale=1.0)
    lo[:2] = hi[:2]  # placeholders are fine; make sure no equality rows here
    lo[:2] = A[:2] @ np.zeros(n) - 1.0
    hi[:2] = A[:2] @ np.zeros(n) + 0.3
    return H, f * 2.0, A, lo, hi


def _loss(H, f, A, lo, hi, settings=qp.QPSettings()):
    sol = qp.solve_prepared(qp.prepare(H, A, settings=settings), f, lo, hi)
    w = jnp.arange(1.0, H.shape[0] + 1.0)
    return jnp.sum(w * sol.x) + 0.3 * jnp.sum(sol.x**2)


def test_implicit_gradient_matches_finite_differences_and_unrolled():
    H, f, A, lo, hi = (jnp.asarray(v) for v in _grad_problem())
    sol = qp.solve(H, f, A, lo, hi)
    y = np.asarray(sol.y)
    act = np.abs(y) > 1e-6
    slack = np.minimum(np.asarray(hi - A @ sol.x), np.asarray(A @ sol.x - lo))
    assert act.sum() >= 2 and np.all(np.abs(slack[~act]) > 1e-4)  # strictly complementary
    # one program gives the loss (for the differences) and its gradient
    vg = jax.jit(jax.value_and_grad(_loss, argnums=(0, 1, 2, 3, 4)))
    loss = lambda *a: vg(*a)[0]
    grads = vg(H, f, A, lo, hi)[1]
    eps = 1e-6
    rng = np.random.default_rng(0)
    names = ["H", "f", "A", "lo", "hi"]
    for i, g in enumerate(grads):
        args = [H, f, A, lo, hi]
        for _ in range(3):
            d = rng.standard_normal(args[i].shape)
            if i == 0:
                d = 0.5 * (d + d.T)
            if i >= 3:   # perturb only finite bounds
                d = np.where(np.isfinite(np.asarray(args[i])), d, 0.0)
            ap, am = list(args), list(args)
            ap[i] = args[i] + eps * d
            am[i] = args[i] - eps * d
            fd = (float(loss(*ap)) - float(loss(*am))) / (2 * eps)
            an = float(jnp.sum(g * d))
            assert abs(fd - an) <= 1e-5 * max(1.0, abs(fd)), (names[i], fd, an)
    unrolled = jax.jit(jax.grad(lambda *a: _loss(*a, qp.QPSettings(unroll=True, max_iter=400)),
                               argnums=(0, 1, 2, 3, 4)))(H, f, A, lo, hi)
    for g, gu, name in zip(grads, unrolled, names, strict=True):
        np.testing.assert_allclose(g, gu, rtol=1e-6, atol=1e-7, err_msg=name)


def test_soft_weight_gradient_matches_finite_differences():
    """d/dw of a loss of x through soft rows (penalty ½w·dist²) vs central differences."""
    rng = np.random.default_rng(3)
    n, m = 8, 12
    H, f, A, lo, hi = random_qp(rng, n, m, cond=100.0)
    f = f * 20.0
    lo[:5] = np.where(np.isfinite(lo[:5]), lo[:5], -1.0)
    hi[:5] = np.where(np.isfinite(hi[:5]), hi[:5], 1.0)
    hi[:5] = np.maximum(hi[:5], lo[:5])
    w0 = np.full(m, np.inf)
    w0[:5] = [0.5, 2.0, 10.0, 1.0, 3.0]
    H, f, A, lo, hi = (jnp.asarray(v) for v in (H, f, A, lo, hi))

    def loss(w, f):
        sol = qp.solve_prepared(qp.prepare(H, A, soft=w), f, lo, hi)
        return jnp.sum(jnp.arange(1.0, n + 1.0) * sol.x) + 0.3 * jnp.sum(sol.x ** 2)

    sol = qp.solve(H, f, A, lo, hi, soft=w0)
    Ax = np.asarray(A @ sol.x)
    dist = np.maximum(np.maximum(Ax - np.asarray(hi), np.asarray(lo) - Ax), 0.0)
    assert np.all(dist[:5][np.abs(np.asarray(sol.y[:5])) > 0] > 1e-3)   # soft rows in use
    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))   # loss values and gradient
    gw, gf = vg(jnp.asarray(w0), f)[1]
    assert np.all(np.asarray(gw[5:]) == 0.0) and np.all(np.isfinite(np.asarray(gw)))
    lj = lambda w, f: vg(w, f)[0]
    eps = 1e-6
    for i in range(5):
        wp, wm = w0.copy(), w0.copy()
        wp[i] += eps * w0[i]
        wm[i] -= eps * w0[i]
        fd = (float(lj(jnp.asarray(wp), f)) - float(lj(jnp.asarray(wm), f))) / (2 * eps * w0[i])
        an = float(gw[i])
        assert abs(fd - an) <= 1e-5 * max(1.0, abs(fd)), (i, fd, an)
    assert np.max(np.abs(np.asarray(gw[:5]))) > 1e-3     # the weights really matter here
    d = np.random.default_rng(0).standard_normal(n)    # f gradient with soft rows too
    fd = (float(lj(jnp.asarray(w0), f + eps * d)) - float(lj(jnp.asarray(w0), f - eps * d))) / (2 * eps)
    assert abs(fd - float(gf @ d)) <= 1e-5 * max(1.0, abs(fd))


def test_forward_mode_is_the_transpose_of_reverse_mode():
    """jax.jvp through the QP's implicit derivative (a custom JVP whose KKT solve is a
    lax.custom_linear_solve) against reverse mode (its transpose): for random directions of
    every argument (H symmetric, finite bounds only, soft weights on the soft rows), the JVP
    of the loss equals ⟨∇loss, d⟩ to 1e-10 relative (the same two linear solves in another
    order; the refined KKT solve is exact to ~1e-13) and central differences to 1e-5 (the
    reverse-mode tests' tolerance: step 1e-6, truncation ~1e-12, rounding ~1e-10)."""
    rng = np.random.default_rng(3)
    n, m = 8, 12
    H, f, A, lo, hi = random_qp(rng, n, m, cond=100.0)
    f = f * 20.0
    lo[:5] = np.where(np.isfinite(lo[:5]), lo[:5], -1.0)
    hi[:5] = np.maximum(np.where(np.isfinite(hi[:5]), hi[:5], 1.0), lo[:5])
    w0 = np.full(m, np.inf)
    w0[:5] = [0.5, 2.0, 10.0, 1.0, 3.0]
    args = [jnp.asarray(v) for v in (H, f, A, lo, hi, w0)]

    def loss(H, f, A, lo, hi, w):
        sol = qp.solve_prepared(qp.prepare(H, A, soft=w), f, lo, hi)
        return jnp.sum(jnp.arange(1.0, n + 1.0) * sol.x) + 0.3 * jnp.sum(sol.x ** 2)

    sol = qp.solve(*args[:5], soft=w0)
    assert int(jnp.sum(sol.y != 0)) >= 2            # rows in the active set
    grads = jax.jit(jax.grad(loss, argnums=tuple(range(6))))(*args)
    jvp = jax.jit(lambda a, d: jax.jvp(loss, a, d))
    lossj = jax.jit(loss)
    for trial in range(3):
        d = [rng.standard_normal(np.shape(a)) for a in args]
        d[0] = 0.5 * (d[0] + d[0].T)
        d[3] = np.where(np.isfinite(lo), d[3], 0.0)
        d[4] = np.where(np.isfinite(hi), d[4], 0.0)
        d[5] = np.where(np.isfinite(w0), d[5] * w0, 0.0)
        if trial == 0:   # H alone: its tangent enters symmetrised, as its gradient
            d = [d[0]] + [np.zeros_like(v) for v in d[1:]]
        val, tangent = jvp(tuple(args), tuple(jnp.asarray(v) for v in d))
        inner = sum(float(jnp.sum(jnp.where(jnp.asarray(v) != 0, g * v, 0.0)))
                    for g, v in zip(grads, d, strict=True))
        assert abs(float(tangent) - inner) <= 1e-10 * max(1.0, abs(inner)), (trial, tangent, inner)
        eps = 1e-6
        plus = [a + eps * jnp.where(jnp.asarray(v) != 0, v, 0.0) for a, v in zip(args, d, strict=True)]
        minus = [a - eps * jnp.where(jnp.asarray(v) != 0, v, 0.0) for a, v in zip(args, d, strict=True)]
        fd = (float(lossj(*plus)) - float(lossj(*minus))) / (2 * eps)
        assert abs(fd - float(tangent)) <= 1e-5 * max(1.0, abs(fd)), (trial, fd, tangent)


def test_gradient_finite_at_degenerate_point_and_box_path():
    # degenerate: a bound is active with zero multiplier and two active rows coincide
    H = jnp.eye(2)
    f = jnp.array([-1.0, -1.0])
    A = jnp.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    lo = jnp.full(3, -jnp.inf)
    hi = jnp.array([0.5, 0.5, 1.0])            # row 3 weakly active: x2 = 1 with y = 0
    g = jax.jit(jax.grad(_loss, argnums=(0, 1, 2, 3, 4)))(H, f, A, lo, hi)
    assert all(bool(jnp.all(jnp.isfinite(v))) for v in g)

    def box_loss(f, hi):
        sol = qp.solve_prepared(qp.prepare(jnp.diag(jnp.array([2.0, 1.0, 3.0]))), f,
                                -jnp.ones(3), hi)
        return jnp.sum(sol.x * jnp.array([1.0, 2.0, 3.0]))

    f0 = jnp.array([-4.0, 0.5, 1.0])
    h0 = jnp.array([1.0, 1.0, 1.0])
    gf, gh = jax.jit(jax.grad(box_loss, argnums=(0, 1)))(f0, h0)
    # x = clip(-f/d, -1, hi): x1 = hi1 (active), x2 = -0.5, x3 = -1/3
    np.testing.assert_allclose(gf, [0.0, -2.0, -1.0], atol=1e-9)
    np.testing.assert_allclose(gh, [1.0, 0.0, 0.0], atol=1e-9)


def _adjoint_reference(H, A, soft, y, xbar, ybar):
    """K [u; v] = [x̄; ȳ_S] solved densely in NumPy, K = [[H, A_Sᵀ], [A_S, −E_S]]."""
    act = y != 0
    e = np.where(np.isfinite(soft), 1.0 / np.where(np.isfinite(soft), soft, 1.0), 0.0)
    As = A[act]
    K = np.block([[H, As.T], [As, -np.diag(e[act])]])
    sol = np.linalg.solve(K, np.concatenate([xbar, ybar[act]]))
    v = np.zeros(A.shape[0])
    v[act] = sol[H.shape[0]:]
    return sol[:H.shape[0]], v


def test_adjoint_on_gathered_active_rows_and_on_all_rows():
    """The implicit VJP's KKT solve gathers the active rows into n slots (m = 12 rows, n = 4
    here); a lane with more active rows (soft ones: 7 > n) is solved on all m rows, and one
    with none by H alone. Each, alone and as lanes of one vmap (also one where no lane has
    an active row), against NumPy's dense solve of K (1e-10 relative: K's
    condition number here is about 1e3, and the 1e-13 regularisation is refined away)."""
    from jilmpc.qp.implicit import _kkt_adjoint
    rng = np.random.default_rng(3)
    n, m = 4, 12
    B = rng.standard_normal((n, n))
    H = B @ B.T + n * np.eye(n)
    A = rng.standard_normal((m, n))
    soft = np.where(np.arange(m) < 4, np.inf, 5.0)       # rows 0-3 hard, 4-11 soft
    y_few = np.zeros(m)
    y_few[[1, 6, 9]] = [0.7, -1.3, 2.0]                  # 3 active rows ≤ n: gathered
    y_many = np.zeros(m)
    y_many[[0, 2, 4, 5, 7, 8, 10]] = rng.standard_normal(7)  # 7 active rows > n: all rows
    xbar, ybar = rng.standard_normal(n), rng.standard_normal(m)
    adj = jax.jit(lambda y: _kkt_adjoint(H, A, soft, jnp.zeros(n), y, xbar, ybar)[:2])
    lanes = jax.jit(jax.vmap(lambda y: _kkt_adjoint(H, A, soft, jnp.zeros(n), y, xbar, ybar)[:2]))
    y_none = np.zeros(m)                                 # no active row: K = H
    ys = (y_few, y_many, y_none, y_few)
    uv = lanes(jnp.stack(ys))
    u_free = lanes(jnp.stack([y_none, y_none]))          # no lane runs the row solves
    for i, y in enumerate(ys):
        u_ref, v_ref = _adjoint_reference(H, A, soft, y, xbar, ybar)
        got = [adj(jnp.asarray(y)), (uv[0][i], uv[1][i])]
        if not y.any():
            np.testing.assert_allclose(u_ref, np.linalg.solve(H, xbar), rtol=1e-14)
            got.append((u_free[0][0], u_free[1][0]))
        for u, v in got:
            np.testing.assert_allclose(np.asarray(u), u_ref, rtol=0, atol=1e-10 * np.abs(u_ref).max())
            np.testing.assert_allclose(np.asarray(v), v_ref, rtol=0, atol=1e-10 * np.abs(v_ref).max())


def test_adjoint_runs_one_of_its_two_solves():
    """Under vmap the implicit VJP's KKT solve is one branch of a conditional on whether any
    lane has an active row (an unbatched predicate, so it stays a cond and is not a select of
    both): every Cholesky factorisation sits inside the conditional, and a step with active
    rows does not also factorise H for the solve by H alone."""
    from jilmpc.qp.implicit import _kkt_adjoint
    rng = np.random.default_rng(4)
    n, m = 4, 6
    B = rng.standard_normal((n, n))
    H, A, soft = B @ B.T + n * np.eye(n), rng.standard_normal((m, n)), np.full(m, np.inf)
    ys = np.zeros((3, m))
    ys[0, 2] = 1.0
    fn = jax.vmap(lambda y: _kkt_adjoint(H, A, soft, jnp.zeros(n), y, jnp.ones(n), jnp.ones(m))[:2])
    jaxpr = jax.make_jaxpr(fn)(jnp.asarray(ys)).jaxpr
    names = [e.primitive.name for e in jaxpr_eqns(jaxpr, skip=("cond", "while", "scan"))]
    inside = [e.primitive.name for e in jaxpr_eqns(jaxpr)]
    assert "cond" in names
    assert "cholesky" not in names
    assert inside.count("cholesky") >= 2    # the H-alone solve's and the row solve's


def test_residual_scales_are_those_of_the_sums():
    """jl.qp.residuals against NumPy: dual_scale = max(‖Hx‖, ‖|A|ᵀ|y|‖, ‖f‖) (multipliers
    that cancel in Aᵀy count at their size), prim_scale = max(‖Ax‖, ‖Π(Ax)‖ on hard rows),
    and a soft row's complementarity divided by max(1, w / max(1, dual_scale))."""
    rng = np.random.default_rng(7)
    n, m = 4, 6
    H = np.eye(n)
    A = rng.standard_normal((m, n))
    A[1] = A[0]                          # a duplicated row: y₀ = −y₁ = 1e5 cancel in Aᵀy
    lo, hi = -np.ones(m), np.ones(m)
    soft = np.array([np.inf, np.inf, 1e4, 2.0, np.inf, np.inf])
    x = rng.standard_normal(n)
    y = np.array([1e5, -1e5, 3.0, -0.5, 0.0, 0.2])
    f = rng.standard_normal(n)
    prim, dual, comp, ps, ds = (float(v) for v in qp.residuals(H, f, A, lo, hi, soft, x, y))
    Ax = A @ x
    hard = ~np.isfinite(soft)
    np.testing.assert_allclose(ds, max(np.abs(H @ x).max(), (np.abs(A).T @ np.abs(y)).max(),
                                       np.abs(f).max()), rtol=1e-14)
    np.testing.assert_allclose(ps, max(np.abs(Ax).max(), np.abs(np.clip(Ax, lo, hi))[hard].max()),
                               rtol=1e-14)
    np.testing.assert_allclose(dual, np.abs(H @ x + f + A.T @ y).max(), rtol=1e-9)
    w = np.where(hard, 0.0, soft)
    c_soft = np.abs(y - w * (Ax - np.clip(Ax, lo, hi))) / np.maximum(1.0, w / max(1.0, ds))
    gap = np.where(y > 0, np.abs(hi - Ax), np.abs(Ax - lo))
    c_hard = np.abs(y) * gap
    np.testing.assert_allclose(comp, np.max(np.where(hard, c_hard, c_soft)), rtol=1e-12)
    assert ds > 1e5                      # the cancelling pair sets the scale


def test_residuals_with_zero_multipliers_given_as_none():
    """jl.qp.residuals(..., y=None, Ax=...) against NumPy at y = 0: no products with A, the
    row values taken as given (here A x itself and, to show they are read, a shifted copy:
    the primal residual is then that copy's violation)."""
    rng = np.random.default_rng(3)
    n, m = 5, 8
    Bm = rng.standard_normal((n, n))
    H, A = Bm @ Bm.T + np.eye(n), rng.standard_normal((m, n))
    x, f = rng.standard_normal(n), rng.standard_normal(n)
    Ax = A @ x
    lo, hi = Ax - 0.3, Ax + 0.3
    hi[2] = Ax[2] - 0.1                  # a hard row violated by 0.1
    soft = np.full(m, np.inf)
    soft[5] = 7.0
    lo[5] = Ax[5] + 0.2                  # a soft row 0.2 below its bound
    got = [float(v) for v in qp.residuals(H, f, A, lo, hi, soft, x, None, Ax=jnp.asarray(Ax))]
    ref = [float(v) for v in qp.residuals(H, f, A, lo, hi, soft, x, np.zeros(m))]
    np.testing.assert_allclose(got, ref, rtol=1e-15, atol=0)
    np.testing.assert_allclose(got[:2], [0.1, np.abs(H @ x + f).max()], rtol=1e-12)
    np.testing.assert_allclose(got[2], 7.0 * 0.2 / max(1.0, 7.0 / max(1.0, got[4])), rtol=1e-12)
    shifted = [float(v) for v in qp.residuals(H, f, A, lo, hi, soft, x, None,
                                              Ax=jnp.asarray(Ax + 0.5))]
    assert np.isclose(shifted[0], 0.6, rtol=1e-12)   # row 2: (Ax + 0.5) − (Ax − 0.1)
