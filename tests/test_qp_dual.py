"""jilmpc.qp.dual: the dual active-set solve over shared factors, against Clarabel.

Clarabel solves the same problems with the soft rows as explicit slacks (cost ½w s²,
lo − s ≤ a x ≤ hi + s) to 1e-11; the strictly convex problems have one solution, so x
must agree to 1e-8 (Clarabel's interior-point accuracy, far above the dual solve's
rounding).
"""

import clarabel
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp

from jilmpc.qp.dual import prepare_dual, solve_dual

from helpers import jaxpr_eqns


def clarabel_qp(H, f, A, lo, hi, soft):
    """min ½xᵀHx + fᵀx (+ ½Σ w s²) s.t. lo ≤ A x ≤ hi (soft rows: ± s), equalities exact."""
    n, m = H.shape[0], A.shape[0]
    sidx = [i for i in range(m) if np.isfinite(soft[i])]
    ns = len(sidx)
    P = np.zeros((n + ns, n + ns))
    P[:n, :n] = H
    for j, i in enumerate(sidx):
        P[n + j, n + j] = soft[i]
    q = np.concatenate([f, np.zeros(ns)])
    eq_rows, eq_b, in_rows, in_b = [], [], [], []
    for i in range(m):
        row = np.zeros(n + ns)
        row[:n] = A[i]
        if i in sidx:
            row[n + sidx.index(i)] = -1.0
        if lo[i] == hi[i] and i not in sidx:
            eq_rows.append(row)
            eq_b.append(hi[i])
            continue
        if np.isfinite(hi[i]):
            in_rows.append(row)
            in_b.append(hi[i])
        if np.isfinite(lo[i]):
            r2 = -row.copy()
            if i in sidx:
                r2[n + sidx.index(i)] = -1.0
            in_rows.append(r2)
            in_b.append(-lo[i])
    Ac = np.array(eq_rows + in_rows).reshape(-1, n + ns)
    b = np.array(eq_b + in_b)
    cones = ([clarabel.ZeroConeT(len(eq_rows))] if eq_rows else []) + [
        clarabel.NonnegativeConeT(len(in_rows))]
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = 1e-11
    sol = clarabel.DefaultSolver(sp.csc_matrix(np.triu(P)), q, sp.csc_matrix(Ac), b, cones, s).solve()
    assert str(sol.status) == "Solved"
    return np.asarray(sol.x)[:n]


def random_problem(rng, n=6, m=14):
    B = rng.standard_normal((n, n))
    H = B @ B.T + 0.1 * np.eye(n)
    A = rng.standard_normal((m, n))
    f = 3.0 * rng.standard_normal(n)
    lo = -rng.uniform(0.1, 1.0, m)
    hi = rng.uniform(0.1, 1.0, m)
    lo[0] = hi[0] = 0.2            # an equality row
    lo[1] = -np.inf                # one-sided
    lo[2], hi[2] = -np.inf, np.inf  # inactive
    soft = np.where(rng.uniform(size=m) < 0.3, 10.0, np.inf)
    soft[0] = np.inf
    return H, f, A, lo, hi, soft


_solve = jax.jit(solve_dual, static_argnames=("k_max", "max_iter"))


def test_random_qps_cold_start_match_clarabel():
    rng = np.random.default_rng(0)
    for _ in range(25):
        H, f, A, lo, hi, soft = random_problem(rng)
        x, y, ok, it = _solve(prepare_dual(H, A, soft), f, lo, hi, k_max=14, max_iter=40)
        assert bool(ok)
        xr = clarabel_qp(H, f, A, lo, hi, soft)
        np.testing.assert_allclose(np.asarray(x), xr, rtol=0, atol=1e-8 * max(1.0, np.abs(xr).max()))
        # stationarity with the returned multipliers, and their signs at the bounds
        x, y = np.asarray(x), np.asarray(y)
        assert np.max(np.abs(H @ x + f + A.T @ y)) < 1e-10 * max(1.0, np.abs(f).max())
        hard = ~np.isfinite(soft)
        assert np.all(np.abs(A @ x - hi)[hard & (y > 0)] < 1e-10)
        assert np.all(np.abs(A @ x - lo)[hard & (y < 0)] < 1e-10)


def test_warm_start_from_the_answer_needs_one_iteration():
    rng = np.random.default_rng(1)
    H, f, A, lo, hi, soft = random_problem(rng)
    fac = prepare_dual(H, A, soft)
    x, y, ok, _ = _solve(fac, f, lo, hi, k_max=14, max_iter=40)
    assert bool(ok) and np.sum(np.asarray(y) != 0) >= 2
    x2, y2, ok2, it2 = _solve(fac, f, lo, hi, y, k_max=14, max_iter=40)
    assert bool(ok2) and int(it2) == 1
    np.testing.assert_allclose(np.asarray(x2), np.asarray(x), atol=1e-12)


def test_box_problem_matches_clarabel():
    rng = np.random.default_rng(2)
    n = 8
    B = rng.standard_normal((n, n))
    H = B @ B.T + 0.5 * np.eye(n)
    f = 4.0 * rng.standard_normal(n)
    lo, hi = -np.ones(n), 0.5 * np.ones(n)
    x, y, ok, _ = _solve(prepare_dual(H), f, lo, hi, k_max=n, max_iter=3 * n)
    assert bool(ok)
    xr = clarabel_qp(H, f, np.eye(n), lo, hi, np.full(n, np.inf))
    np.testing.assert_allclose(np.asarray(x), xr, atol=1e-8)


def test_vmap_over_right_hand_sides_equals_single_solves():
    rng = np.random.default_rng(3)
    H, f, A, lo, hi, soft = random_problem(rng)
    fac = prepare_dual(H, A, soft)
    fs = 3.0 * rng.standard_normal((5, H.shape[0]))
    xs, _, oks, _ = jax.vmap(lambda g: solve_dual(fac, g, lo, hi, k_max=14, max_iter=40))(fs)
    assert bool(jnp.all(oks))
    for g, xv in zip(fs, np.asarray(xs), strict=True):
        x1, _, _, _ = _solve(fac, g, lo, hi, k_max=14, max_iter=40)
        np.testing.assert_allclose(xv, np.asarray(x1), atol=1e-13)


@pytest.mark.parametrize("case", ["capacity", "indefinite", "infeasible", "budget"])
def test_failures_are_reported_not_ok(case):
    rng = np.random.default_rng(4)
    H, f, A, lo, hi, soft = random_problem(rng)
    k_max, max_iter = 14, 40
    if case == "capacity":       # the solution has more active rows than the capacity
        x, y, ok, _ = _solve(prepare_dual(H, A, soft), f, lo, hi, k_max=14, max_iter=40)
        assert bool(ok)
        k_max = int(np.sum(np.asarray(y) != 0)) - 1
    elif case == "indefinite":
        H = H - 2.0 * np.max(np.linalg.eigvalsh(H)) * np.eye(H.shape[0])
    elif case == "infeasible":   # a x ≥ 1 and a x ≤ −1 on the same hard row direction
        A = np.vstack([A, A[3:4], A[3:4]])
        lo = np.concatenate([lo, [1.0, -np.inf]])
        hi = np.concatenate([hi, [np.inf, -1.0]])
        soft = np.concatenate([soft, [np.inf, np.inf]])
        k_max = 16
    else:
        max_iter = 1
    _, _, ok, _ = _solve(prepare_dual(H, A, soft), f, lo, hi, k_max=k_max, max_iter=max_iter)
    assert not bool(ok)


def _soft_objective(H, f, A, lo, hi, soft, z):
    """½zᵀHz + fᵀz + ½Σ w·dist(a_iᵀz, [lo_i, hi_i])² over the soft rows."""
    Az = A @ z
    sr = np.isfinite(soft)
    dz = (Az - np.clip(Az, lo, hi))[sr]
    return 0.5 * z @ H @ z + f @ z + 0.5 * np.sum(soft[sr] * dz ** 2)


def _check_soft_qp(H, A, soft, f, lo, hi, x, y):
    """A heavy-soft-row QP's answer: x within 1e-5 of Clarabel's (its interior point reaches
    about 1e-7 of max|x| on these), an objective no larger than Clarabel's, and the KKT
    residuals in NumPy, each against the float64 size of the sum it is made of."""
    xr = clarabel_qp(H, f, A, lo, hi, soft)
    x, y = np.asarray(x), np.asarray(y)
    np.testing.assert_allclose(x, xr, rtol=0, atol=1e-5 * np.abs(xr).max())
    obj, obj_ref = (_soft_objective(H, f, A, lo, hi, soft, z) for z in (x, xr))
    assert obj <= obj_ref + 1e-14 * abs(obj_ref)
    hard = ~np.isfinite(soft)
    Ax = A @ x
    assert np.max(np.abs(H @ x + f + A.T @ y)) <= 1e-12 * (1 + np.max(np.abs(A).T @ np.abs(y)))
    assert np.max(np.maximum(np.maximum(Ax - hi, lo - Ax), 0)[hard]) <= 1e-12 * (1 + np.abs(Ax).max())
    dist = Ax - np.clip(Ax, lo, hi)
    assert np.max(np.abs(dist - y / np.where(hard, 1.0, soft))[~hard]) <= 2e-12 * (1 + np.abs(Ax).max())


def test_closed_loop_qps_with_heavy_soft_rows_are_solved_to_clarabel():
    """Four QPs of ch4-example1's closed loop at R = 1e-3, P = 1e-5 (tests/data, captured from
    jl.simulate): soft output rows of weight 1e4 at |a_iᵀx| ≈ 40, multipliers up to 7e4 that
    cancel in Aᵀy (‖Aᵀy‖ ≈ 5), x_u = −H⁻¹f three times x. The dual solve used to reject them
    (its refinement recomputed x = x_u − G_Sᵀy, and the KKT test asked for 1e-12 relative to
    ‖Aᵀy‖∞ and to 1 on w-amplified soft residuals, below float64's rounding of the sums), so
    every lane of a sweep ran the general solver at that step. Now accepted at capacity
    n_z = 20. Clarabel's interior point reaches only about 1e-7 of max|x| on these (its
    objective is above the dual solve's in all four), so the check is: x within 1e-5 of
    Clarabel's, an objective no larger than Clarabel's, and the KKT conditions in NumPy."""
    for i, (H, A, soft, f, lo, hi, y0) in enumerate(_qps("heavy")):
        x, y, ok, _ = _solve(prepare_dual(H, A, soft), f, lo, hi, y0, k_max=20, max_iter=48)
        assert bool(ok), i
        _check_soft_qp(H, A, soft, f, lo, hi, x, y)


_solve_tiers = jax.jit(solve_dual, static_argnames=("k_max", "max_iter", "k_wide", "wide_iter",
                                                   "k_first"))
_LOOP = dict(k_max=20, max_iter=48, k_wide=40, wide_iter=88)   # ILMPCRunner.dual_sizes, n_z = 20


def _qps(name):
    d = np.load(__file__.rsplit("/", 1)[0] + f"/data/dual_ch4_{name}_qps.npz")
    keys = ("H", "A", "soft", "f", "lo", "hi", "y0")
    return [tuple(d[k][i] for k in keys) for i in range(d["f"].shape[0])]


def test_capacity_failures_are_solved_by_the_wider_second_solve():
    """Three QPs of ch4-example1's weight sweep (benchmarks/sweep.py, R and P in [1e-5, 1e-3];
    tests/data, captured from jl.simulate). Two have more than n_z = 20 active rows at the
    solution (31 and 22; soft output rows of weight 1e4: only hard rows must be independent)
    and warm sets of more than 20 rows: at capacity 20 the solve fails with any iteration
    budget, and with ``k_wide=40`` the warm set goes whole to the second solve, from y0 (the
    first stops at once). The third (12 active rows, a warm set of 11) is solved at capacity
    20. Each answer is checked as in the heavy-soft-row test (_check_soft_qp)."""
    over = 0
    for i, (H, A, soft, f, lo, hi, y0) in enumerate(_qps("capacity")):
        fac = prepare_dual(H, A, soft)
        x, y, ok, it = _solve_tiers(fac, f, lo, hi, y0, **_LOOP)
        assert bool(ok), i
        _check_soft_qp(H, A, soft, f, lo, hi, x, y)
        _, _, ok1, it1 = _solve_tiers(fac, f, lo, hi, y0, k_max=20, max_iter=300)
        n_active, n_warm = int(np.sum(np.asarray(y) != 0)), int(np.sum(y0 != 0))
        assert bool(ok1) == (n_active <= 20), i
        if n_warm > 20:
            over += 1
            x2, _, ok2, it2 = _solve_tiers(fac, f, lo, hi, y0, k_max=40, max_iter=88)
            assert bool(ok2) and int(it) == int(it2), i
            np.testing.assert_allclose(np.asarray(x), np.asarray(x2), rtol=0,
                                       atol=1e-12 * np.abs(np.asarray(x2)).max())
        else:
            assert int(it) == int(it1), i
    assert over == 2


def test_second_solve_starts_from_the_first_solves_multipliers():
    """The first capacity QP from a warm set cut to 15 of its 29 rows: the first solve (capacity
    20) runs out of room on the way to the 31-row solution; the second starts from its
    multipliers, so the iterations add up and x is that solve's."""
    H, A, soft, f, lo, hi, y0 = _qps("capacity")[0]
    y0 = np.where(np.cumsum(y0 != 0) <= 15, y0, 0.0)
    fac = prepare_dual(H, A, soft)
    _, y1, ok1, it1 = _solve_tiers(fac, f, lo, hi, y0, k_max=20, max_iter=48)
    assert not bool(ok1)
    x, y, ok, it = _solve_tiers(fac, f, lo, hi, y0, **_LOOP)
    x2, _, ok2, it2 = _solve_tiers(fac, f, lo, hi, y1, k_max=40, max_iter=88)
    assert bool(ok) and bool(ok2) and int(it) == int(it1) + int(it2)
    np.testing.assert_allclose(np.asarray(x), np.asarray(x2), rtol=0,
                               atol=1e-12 * np.abs(np.asarray(x2)).max())  # two compilations
    _check_soft_qp(H, A, soft, f, lo, hi, x, y)


def _cut(y0, rows):
    """y0 with only its first ``rows`` nonzero entries kept (a smaller warm set)."""
    return np.where(np.cumsum(y0 != 0) <= rows, y0, 0.0)


def _chain(fac, f, lo, hi, y0, caps, budgets):
    """The rung climb written by hand: single-capacity solves (no k_first, no second tier),
    each from the multipliers of the one before it, until one is accepted."""
    it, y = 0, y0
    for c, b in zip(caps, budgets, strict=True):
        x, y, ok, i = _solve_tiers(fac, f, lo, hi, y, k_max=c, max_iter=b)
        it += int(i)
        if bool(ok):
            break
    return x, y, bool(ok), it


def test_first_capacity_climbs_to_k_max_and_k_wide_where_the_set_outgrows_it():
    """``k_first``: the first capacity QP from a warm set cut to 8 of its 29 rows (its
    solution has 31 active rows). Alone, the warm set with two rows more fits k_first = 12,
    so the solve starts there and climbs 12 → 20 → 40: its iterations are those of the three
    single-capacity solves chained by hand, each from the one before's multipliers, and x is
    the last one's. Beside a lane whose warm set has 15 rows (17 > 12), under vmap, the batch
    starts at 20 for both lanes: the cut lane's climb is then 20 → 40. A lane whose set fits
    k_first gives the k_max solve's answer and iteration count (the third QP: 12 active
    rows from a warm set cut to 9)."""
    qps = _qps("capacity")
    kw = dict(_LOOP, k_first=12)
    H, A, soft, f, lo, hi, y0 = qps[0]
    fac = prepare_dual(H, A, soft)
    small = _cut(y0, 8)
    x, y, ok, it = _solve_tiers(fac, f, lo, hi, small, **kw)
    xr, _, okr, itr = _chain(fac, f, lo, hi, small, (12, 20, 40), (48, 48, 88))
    assert bool(ok) and okr and int(it) == itr
    np.testing.assert_allclose(np.asarray(x), np.asarray(xr), rtol=0,
                               atol=1e-12 * np.abs(np.asarray(xr)).max())
    _check_soft_qp(H, A, soft, f, lo, hi, x, y)

    lanes = jnp.asarray(np.stack([small, _cut(y0, 15)]))
    fan = lambda a: jnp.asarray(np.stack([a, a]))
    vx, _, vok, vit = jax.jit(jax.vmap(
        lambda fc, f, lo, hi, y0: solve_dual(fc, f, lo, hi, y0, **kw)))(
        jax.tree.map(lambda a: jnp.stack([a, a]), fac), fan(f), fan(lo), fan(hi), lanes)
    xb, _, okb, itb = _chain(fac, f, lo, hi, small, (20, 40), (48, 88))
    assert bool(np.all(vok)) and okb and int(vit[0]) == itb != itr
    # the batched program rounds its products otherwise (XLA tiles a batch's products
    # differently), and the 31-row set's M_SS (soft rows of weight 1e4) carries that to
    # about 1e-12 of max|x| (both answers pass the 1e-12 KKT test)
    np.testing.assert_allclose(np.asarray(vx[0]), np.asarray(xb), rtol=0,
                               atol=1e-11 * np.abs(np.asarray(xb)).max())

    H, A, soft, f, lo, hi, y0 = qps[2]
    fac = prepare_dual(H, A, soft)
    y9 = _cut(y0, 9)
    x, y, ok, it = _solve_tiers(fac, f, lo, hi, y9, **kw)
    x20, _, ok20, it20 = _solve_tiers(fac, f, lo, hi, y9, **_LOOP)
    assert bool(ok) and bool(ok20) and int(it) == int(it20)
    assert int(np.sum(np.asarray(y) != 0)) == 12
    # the same changes on (M_SS)⁻¹ of 12 and of 20 slots: the k × k products sum in another
    # order, and x = x_u − G_Sᵀy cancels (x_u is several times x), so the last digits differ
    np.testing.assert_allclose(np.asarray(x), np.asarray(x20), rtol=0,
                               atol=1e-11 * np.abs(np.asarray(x20)).max())


def _conds(jaxpr):
    """The number of branches of every ``cond`` in a jaxpr and the jaxprs inside it."""
    return [len(e.params["branches"]) for e in jaxpr_eqns(jaxpr) if e.primitive.name == "cond"]


def test_batch_picks_one_capacity_for_all_its_lanes_through_nested_vmaps():
    """Under vmap, and under a vmap of a vmap (a weight grid's settings × realisations), the
    capacity is the largest lane's (``_batch_max`` reduces over every batch axis), so the
    rungs' ``lax.switch`` stays a cond of three branches (k_first, k_max, k_wide); a batched
    index would make it a select of all three solves."""
    from jilmpc.qp import dual

    x = jnp.arange(12.0).reshape(3, 4) % 5
    out = jax.vmap(jax.vmap(dual._batch_max))(x)
    np.testing.assert_array_equal(np.asarray(out), np.full((3, 4), 4.0))
    np.testing.assert_array_equal(np.asarray(jax.vmap(dual._batch_max)(x[0])), np.full(4, 3.0))
    H, A, soft, f, lo, hi, y0 = _qps("capacity")[2]
    fac = prepare_dual(H, A, soft)
    one = lambda f, y0: solve_dual(fac, f, lo, hi, y0, **dict(_LOOP, k_first=12))
    grid = jax.make_jaxpr(jax.vmap(jax.vmap(one)))(jnp.ones((2, 3, 20)), jnp.ones((2, 3, 120)))
    assert 3 in _conds(grid.jaxpr)
    assert 3 not in _conds(jax.make_jaxpr(jax.vmap(
        lambda f, y0: solve_dual(fac, f, lo, hi, y0, **_LOOP)))(jnp.ones((3, 20)),
                                                              jnp.ones((3, 120))).jaxpr)


def test_shifted_warm_set_one_row_off_is_repaired_in_a_few_changes():
    """Two QPs of the weight sweep's closed loop (R = 2.7e-4, P = 1e-5, batch 3, t = 1 and 5;
    tests/data, captured from jl.simulate), warm-started as in the loop from the previous
    step's shifted multipliers. The warm sets (27 and 26 rows) differ from the solutions'
    (27 and 25) by one or two rows, the hard input row at the end of the active stretch moved
    the wrong way by the shift, and without it the warm set's multipliers have the wrong
    sign on many soft rows (|y| up to 2.5e3). The warm phase adds the violated row before
    it drops any: at most 8 iterations, where dropping first took 35 and 38 (17 rows
    dropped one by one and added back). Answers checked as in the heavy-soft-row test."""
    for i, (H, A, soft, f, lo, hi, y0) in enumerate(_qps("shifted")):
        x, y, ok, it = _solve_tiers(prepare_dual(H, A, soft), f, lo, hi, y0, **_LOOP)
        assert bool(ok) and int(it) <= 8, (i, int(it))
        _check_soft_qp(H, A, soft, f, lo, hi, x, y)


def test_wide_solve_under_vmap_changes_only_the_lanes_that_need_it():
    # one capacity-failure QP among lanes the first solve accepts: those lanes' answers are
    # the single-tier solve's, the failing lane's its solve alone (to the rounding of two
    # compilations)
    H, A, soft, f, lo, hi, y0 = _qps("capacity")[0]
    fac = prepare_dual(H, A, soft)
    rng = np.random.default_rng(0)
    fs = np.stack([f] + [f * (1 + 0.01 * rng.standard_normal(f.shape)) for _ in range(3)])
    one = jax.jit(jax.vmap(lambda g: solve_dual(fac, g, lo, hi, y0, k_max=20, max_iter=48)))
    two = jax.jit(jax.vmap(lambda g: solve_dual(fac, g, lo, hi, y0, k_max=20, max_iter=48,
                                                k_wide=40, wide_iter=88)))
    (x1, _, ok1, _), (x2, _, ok2, _) = one(fs), two(fs)
    ok1 = np.asarray(ok1)
    assert not ok1[0] and np.all(np.asarray(ok2))
    tol = 1e-12 * np.abs(np.asarray(x1)).max()
    np.testing.assert_allclose(np.asarray(x2)[ok1], np.asarray(x1)[ok1], rtol=0, atol=tol)
    alone = jax.jit(lambda g: solve_dual(fac, g, lo, hi, y0, k_max=20, max_iter=48, k_wide=40,
                                         wide_iter=88))(fs[0])
    # the wide solve's 40-row set: the two compilations round its Gram entries B_S B_pᵀ
    # (a batched and a single product) differently, and the set's M_SS carries that
    # rounding into x at ~1e-12 relative (each answer passes the 1e-12 KKT test)
    np.testing.assert_allclose(np.asarray(x2)[0], np.asarray(alone[0]), rtol=0, atol=10 * tol)


def test_arg_matches_jnp_argmax_and_argmin_with_ties_nans_and_infs():
    """qp.dual's argmax/argmin as two plain reductions: the first extreme index, a NaN first
    (jnp.argmax's rule), also under vmap and on booleans as int32 (the free-slot search)."""
    from jilmpc.qp.dual import _arg

    rng = np.random.default_rng(3)
    rows = [rng.integers(-2, 3, 9).astype(float) for _ in range(40)]   # many ties
    rows += [np.full(9, -np.inf), np.full(9, np.inf), np.array([1.0, np.nan, 3.0, np.nan] + [0.0] * 5),
             np.array([-np.inf, 2.0, np.inf, np.inf, 0.0, 1.0, 2.0, 3.0, 4.0])]
    X = jnp.asarray(np.stack(rows))
    for best, ref in ((jnp.max, jnp.argmax), (jnp.min, jnp.argmin)):
        got = jax.jit(jax.vmap(lambda x, best=best: _arg(x, best)))(X)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(jax.vmap(ref)(X)))
    B = jnp.asarray(rng.random((30, 7)) < 0.7)
    got = jax.vmap(lambda b: _arg(b.astype(jnp.int32), jnp.min))(B)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(jax.vmap(jnp.argmin)(B)))
