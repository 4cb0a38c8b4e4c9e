"""jilmpc.qp.dual's working-set changes (one drop, then one add, per iteration, with q's
coefficients carried through the drop; x = x_u − Gᵀy as one dense product), against
quadprog (Goldfarb–Idnani in C, exact for strictly convex problems), and its gradient
through the implicit VJP under vmap against central differences.

Tolerances: 1e-10 on x relative to max(1, |x|∞): quadprog and the dual solve are both
exact active-set methods in float64 on problems with cond(H) ≲ 1e3, so they agree to
~1e-13; the margin covers the rounding of the rank-one updates over ≤ 40 changes.
"""

import jax
import jax.numpy as jnp
import numpy as np
import quadprog

from jilmpc.qp import dual
from jilmpc.qp.dual import prepare_dual, solve_dual
from jilmpc.qp.implicit import implicit_xy

from _hlo import has_source_frames, source_loop_depths


def quadprog_ref(H, f, A, lo, hi):
    """min ½xᵀHx + fᵀx s.t. lo ≤ A x ≤ hi (hard rows), by quadprog."""
    eq = np.isfinite(lo) & (lo == hi)
    up = np.isfinite(hi) & ~eq
    low = np.isfinite(lo) & ~eq
    C = np.concatenate([A[eq], -A[up], A[low]], axis=0)
    b = np.concatenate([lo[eq], -hi[up], lo[low]])
    return quadprog.solve_qp(H, -f, C.T, b, int(eq.sum()))[0]


def problem(rng, n=7, m=18):
    B = rng.standard_normal((n, n))
    H = B @ B.T + 0.5 * np.eye(n)
    A = rng.standard_normal((m, n))
    lo = -rng.uniform(0.1, 1.0, m)
    hi = rng.uniform(0.1, 1.0, m)
    lo[0] = hi[0] = 0.1           # an equality row
    lo[1] = -np.inf               # one-sided
    f = 4.0 * rng.standard_normal(n)
    return H, f, A, lo, hi


_batched = jax.jit(jax.vmap(lambda fac, f, lo, hi, y0: solve_dual(fac, f, lo, hi, y0, k_max=18,
                                                                  max_iter=60),
                            in_axes=(None, None, None, None, 0)))


def test_wrong_warm_sets_reach_quadprogs_solution():
    """Random warm sets of 4 rows (most of them wrong: rows to drop, rows to add, both
    sides) for 10 problems, each vmapped over 16 warm starts: every lane is accepted and
    equals quadprog."""
    rng = np.random.default_rng(11)
    n_drop = 0
    for _ in range(10):
        H, f, A, lo, hi = problem(rng)
        xr = quadprog_ref(H, f, A, lo, hi)
        y0 = rng.choice([-1.0, 1.0], size=(16, A.shape[0]))
        keep = np.argsort(rng.uniform(size=y0.shape), axis=1) < 4
        y0 = np.where(keep, y0, 0.0)
        x, y, ok, it = _batched(prepare_dual(H, A), f, lo, hi, jnp.asarray(y0))
        assert bool(jnp.all(ok))
        scale = max(1.0, float(np.abs(xr).max()))
        np.testing.assert_allclose(np.asarray(x), np.broadcast_to(xr, x.shape), rtol=0,
                                   atol=1e-10 * scale)
        x, y = np.asarray(x), np.asarray(y)
        assert np.max(np.abs(x @ H + f + y @ A)) < 1e-10 * max(1.0, np.abs(f).max())
        # lanes whose warm set held rows that are not active at the solution had to drop them
        final = y != 0
        n_drop += int(np.sum(np.any((y0 != 0) & ~final, axis=1)))
    assert n_drop > 50


def test_warm_sets_one_row_off_reach_quadprogs_solution():
    """The solution's working set with one active row taken out and one inactive row put in
    (the closed loop's common case; the warm phase adds a violated row before dropping a
    wrong-sign one), hard rows only, for 40 problems: every solve is accepted and equals
    quadprog, and on average it needs under 6 iterations (the warm set's solution counted)."""
    rng = np.random.default_rng(12)
    solve = jax.jit(solve_dual, static_argnames=("k_max", "max_iter"))
    its = []
    for _ in range(40):
        H, f, A, lo, hi = problem(rng)
        xr = quadprog_ref(H, f, A, lo, hi)
        fac = prepare_dual(H, A)
        _, y, ok, _ = solve(fac, f, lo, hi, k_max=18, max_iter=60)
        y = np.asarray(y)
        act, out = np.flatnonzero(y), np.flatnonzero((y == 0) & np.isfinite(hi))
        assert bool(ok) and len(act) >= 2
        y0 = y.copy()
        y0[rng.choice(act)] = 0.0
        y0[rng.choice(out)] = 1.0
        x, _, ok, it = solve(fac, f, lo, hi, jnp.asarray(y0), k_max=18, max_iter=60)
        assert bool(ok)
        np.testing.assert_allclose(np.asarray(x), xr, rtol=0, atol=1e-10 * max(1.0, np.abs(xr).max()))
        its.append(int(it))
    assert np.mean(its) < 6, its


def test_dependent_violated_row_takes_the_pure_dual_step():
    """a₃ = a₁ + a₂ with hi₃ < hi₁ + hi₂: from the warm set {a₁, a₂} (both at their upper
    bound) row 3 is violated and dependent on the set, so the solve must free a₁ or a₂ by a
    pure dual step before row 3 enters; the answer equals quadprog's."""
    rng = np.random.default_rng(5)
    n = 5
    B = rng.standard_normal((n, n))
    H = B @ B.T + np.eye(n)
    a1, a2 = rng.standard_normal(n), rng.standard_normal(n)
    A = np.stack([a1, a2, a1 + a2, rng.standard_normal(n)])
    lo = np.array([-np.inf, -np.inf, -np.inf, -5.0])
    hi = np.array([1.0, 1.0, 1.5, 5.0])
    f = -20.0 * H @ np.linalg.lstsq(A[:2], np.array([2.0, 2.0]), rcond=None)[0]
    xr = quadprog_ref(H, f, A, lo, hi)
    assert abs(xr @ A[2] - 1.5) < 1e-9           # row 3 is active at the solution
    fac = prepare_dual(H, A)
    x0, _, ok0, _ = solve_dual(fac, f, lo, hi, jnp.array([1.0, 1.0, 0.0, 0.0]), k_max=4,
                               max_iter=20)
    # the warm set {a1, a2} alone is not feasible for row 3: the dependent branch is needed
    xs = np.linalg.solve(np.block([[H, A[:2].T], [A[:2], np.zeros((2, 2))]]),
                         np.concatenate([-f, hi[:2]]))[:n]
    assert xs @ A[2] > hi[2] + 0.1
    assert bool(ok0)
    np.testing.assert_allclose(np.asarray(x0), xr, rtol=0, atol=1e-10 * max(1.0, np.abs(xr).max()))


def test_vmapped_gradient_through_the_implicit_vjp_matches_central_differences():
    """d(cᵀx)/d f for 3 right-hand sides, jax.vmap(jax.grad) through solve_dual +
    implicit_xy, against central differences of the solve itself. Inside one active set x
    is affine in f, so the differences are exact up to rounding: step 1e-5 and tolerance
    1e-7 relative (rounding ~1e-16 / 1e-5 of |x|)."""
    rng = np.random.default_rng(7)
    H, f, A, lo, hi = problem(rng)
    soft = np.where(np.arange(A.shape[0]) % 3 == 2, 50.0, np.inf)
    fac = prepare_dual(H, A, soft)
    c = jnp.asarray(rng.standard_normal(H.shape[0]))

    def x_of(g):
        x, y, ok, _ = solve_dual(fac, g, lo, hi, k_max=7, max_iter=40)
        return implicit_xy(fac.H, fac.A, fac.soft, g, lo, hi, x, y)[0], ok

    fs = jnp.asarray(f[None, :] + 0.3 * rng.standard_normal((3, H.shape[0])))
    grads = jax.jit(jax.vmap(jax.grad(lambda g: c @ x_of(g)[0])))(fs)
    xs, oks = jax.jit(jax.vmap(x_of))(fs)
    assert bool(jnp.all(oks))
    assert int(jnp.max(jnp.sum(jnp.abs(A @ xs.T - hi[:, None]) < 1e-9, axis=0))) >= 1
    h = 1e-5
    eye = np.eye(H.shape[0])
    plus = jax.jit(jax.vmap(lambda g: c @ x_of(g)[0]))
    fd = np.stack([(np.asarray(plus(fs + h * eye[j][None, :])) - np.asarray(plus(fs - h * eye[j][None, :]))) / (2 * h)
                   for j in range(H.shape[0])], axis=1)
    np.testing.assert_allclose(np.asarray(grads), fd, rtol=1e-7, atol=1e-7 * np.abs(fd).max())


def test_unconstrained_lanes_take_x_u_and_the_rest_are_solved_beside_them():
    """Lanes whose warm start is empty and whose unconstrained minimiser x_u = −H⁻¹f meets
    every bound are answered by x_u, y = 0 and one iteration; beside them under vmap a lane
    that violates a row, one with a warm set and one with a soft row outside its bounds are
    solved as alone. Against the closed form (np.linalg.solve) and quadprog. (Before the
    working set is touched the answer is exact to the rounding of H⁻¹f: 1e-12.)"""
    rng = np.random.default_rng(5)
    n, m = 6, 14
    for _ in range(5):
        Bm = rng.standard_normal((n, n))
        H = Bm @ Bm.T + 0.5 * np.eye(n)
        A = rng.standard_normal((m, n))
        f = rng.standard_normal((5, n))
        xu = -np.linalg.solve(H, f.T).T
        r = xu @ A.T
        lo, hi = np.tile(r.min(0) - 0.5, (5, 1)), np.tile(r.max(0) + 0.5, (5, 1))
        hi[1, 3] = r[1, 3] - 0.3             # lane 1: x_u violates row 3
        y0 = np.zeros((5, m))
        y0[2, 5] = 1.0                       # lane 2: a warm set (row 5 not active)
        soft = np.full(m, np.inf)
        soft[7] = 50.0
        lo[3, 7] = r[3, 7] + 0.2             # lane 3: a soft row below its bound
        fac = prepare_dual(H, A, soft)
        x, y, ok, it = jax.jit(jax.vmap(lambda fac, f, lo, hi, y0: solve_dual(
            fac, f, lo, hi, y0, k_max=m, max_iter=40), in_axes=(None, 0, 0, 0, 0)))(
                fac, f, lo, hi, y0)
        x, y, it = np.asarray(x), np.asarray(y), np.asarray(it)
        assert bool(jnp.all(ok))
        for i in (0, 2, 4):                  # the unconstrained optimum (lane 2 from its set)
            np.testing.assert_allclose(x[i], xu[i], rtol=0, atol=1e-12 * max(1, np.abs(xu[i]).max()))
            assert np.all(y[i] == 0.0)
        assert it[0] == it[4] == 1 and it[2] > 1
        xr = quadprog_ref(H, f[1], A, lo[1], hi[1])
        np.testing.assert_allclose(x[1], xr, rtol=0, atol=1e-10 * max(1, np.abs(xr).max()))
        assert y[1, 3] > 0 and it[1] > 1
        # the soft row: its penalty pulls the answer off x_u, y_7 = w·(a_7ᵀx − lo_7) < 0
        assert y[3, 7] < 0 and np.abs(x[3] - xu[3]).max() > 1e-3
        np.testing.assert_allclose(y[3, 7], 50.0 * (A[7] @ x[3] - lo[3, 7]), rtol=1e-10)
        np.testing.assert_allclose(H @ x[3] + f[3] + A.T @ y[3], 0.0, atol=1e-10)


def _lanes(rng, fac, f, lo, hi, n_lanes, n_cold, solve):
    """n_lanes right-hand sides around f: n_cold of them (at random places) from an empty
    warm start, the rest warm-started at their own answer (the loop makes no change)."""
    fs = f + 3.0 * rng.standard_normal((n_lanes, f.shape[0]))
    cold = rng.permutation(n_lanes)[:n_cold]
    y0 = np.stack([np.zeros(lo.shape[0]) if i in cold else
                   np.asarray(solve(fac, g, jnp.zeros(lo.shape[0]))[1]) for i, g in enumerate(fs)])
    return fs, y0, cold


def test_compacted_loop_under_vmap_equals_each_lane_solved_alone(monkeypatch):
    """Under vmap the working-set loop compacts (jilmpc.qp.dual._loop): once at most a
    quarter of the lanes are unfinished, only those run on, gathered into a smaller batch.
    64 lanes of one problem, 48 warm-started at their own answer (no change) and 16 cold
    (several changes each), so the loop runs 64 lanes and then 16: every lane's x, y, ok and
    iteration count equal the same lane solved alone (jit without vmap: the plain while
    loop), x and y to the file's 1e-10: a lane's rank-one updates are the same, but XLA
    orders the sums of a batched product otherwise than an unbatched one (4e-12 relative
    here). The same under a second vmap over two problems (a weight grid's settings ×
    realisations), 2 × 40 lanes."""
    rng = np.random.default_rng(21)
    kw = dict(k_max=18, max_iter=60)
    alone = jax.jit(lambda fac, f, y0, lo, hi: solve_dual(fac, f, lo, hi, y0, **kw))

    def check(fac, fs, y0, lo, hi, out, cold):
        x, y, ok, it = (np.asarray(a) for a in out)
        assert ok.all()
        # the loop's premise: a quarter of the lanes make several changes, nearly all others
        # none (a warm start at an answer with weakly active rows may make a few)
        assert it[cold].min() > 2 and np.mean(np.delete(it, cold) == 1) >= 0.9
        for i in range(fs.shape[0]):
            x1, y1, ok1, it1 = alone(fac, fs[i], y0[i], lo, hi)
            scale = max(1.0, float(np.abs(x1).max()))
            np.testing.assert_allclose(x[i], x1, rtol=0, atol=1e-10 * scale)
            np.testing.assert_allclose(y[i], y1, rtol=0, atol=1e-10 * max(1.0, float(np.abs(y1).max())))
            assert bool(ok1) and int(it1) == int(it[i])

    H, f, A, lo, hi = problem(rng)
    fac = prepare_dual(H, A)
    solve = lambda fac, g, y0: alone(fac, g, y0, lo, hi)
    fs, y0, cold = _lanes(rng, fac, 3.0 * f, lo, hi, 64, 16, solve)
    lanes_fn = lambda: jax.vmap(lambda fac, f, y0, lo, hi: solve_dual(fac, f, lo, hi, y0, **kw),
                                in_axes=(None, 0, 0, None, None))
    lanes = jax.jit(lanes_fn())
    check(fac, fs, y0, lo, hi, lanes(fac, fs, y0, lo, hi), cold)
    # the compaction is in the program (its gather order is a stable sort of the lanes'
    # unfinished flags), and not below _COMPACT_MIN lanes
    program = lambda: str(jax.make_jaxpr(lanes_fn())(fac, fs, y0, lo, hi))   # traced anew
    assert "sort[" in program()
    monkeypatch.setattr(dual, "_COMPACT_MIN", 10**9)
    assert "sort[" not in program()
    monkeypatch.undo()

    probs = [problem(rng) for _ in range(2)]
    facs = [prepare_dual(H, A) for H, _, A, _, _ in probs]
    sets = [_lanes(rng, fc, 3.0 * p[1], p[3], p[4], 40, 8,
                   lambda fac, g, y0, p=p: alone(fac, g, y0, p[3], p[4]))
            for fc, p in zip(facs, probs, strict=True)]
    stack = lambda *a: jax.tree.map(lambda *b: jnp.stack(b), *a)
    grid = jax.jit(jax.vmap(lanes))
    out = grid(stack(*facs), jnp.stack([s[0] for s in sets]), jnp.stack([s[1] for s in sets]),
               jnp.stack([p[3] for p in probs]), jnp.stack([p[4] for p in probs]))
    for j in range(2):
        check(facs[j], sets[j][0], sets[j][1], probs[j][3], probs[j][4],
              [a[j] for a in out], sets[j][2])


def test_grid_of_small_batches_compacts_across_settings(monkeypatch):
    """A weight grid's lanes are a vmap over settings of a vmap over each setting's few
    realisations, too few to compact alone (below _COMPACT_MIN); the loop compacts across
    all the settings' lanes instead (jilmpc.qp.dual._grid_levels), each gathered lane with
    its own setting's consts. 8 settings × 4 lanes, one or two cold lanes per setting: (a)
    every setting its own problem, bounds per setting; (b) one problem for all, bounds per
    lane shared by the settings, f per setting and lane. Each lane's x, y, ok and iteration
    count equal the lane solved alone (tolerances: the previous test's)."""
    rng = np.random.default_rng(23)
    kw = dict(k_max=18, max_iter=60)
    alone = jax.jit(lambda fac, f, y0, lo, hi: solve_dual(fac, f, lo, hi, y0, **kw))
    stack = lambda *a: jax.tree.map(lambda *b: jnp.stack(b), *a)
    sets, block = 8, 4

    def run(fac_ax, bound_in, bound_out):
        inner = jax.vmap(lambda fac, f, y0, lo, hi: solve_dual(fac, f, lo, hi, y0, **kw),
                         in_axes=(None, 0, 0, bound_in, bound_in))
        return jax.vmap(inner, in_axes=(fac_ax, 0, 0, bound_out, bound_out))

    def lanes_of(fac, f, lo, hi):
        """block lanes around f, one or two of them cold."""
        fs = f + 3.0 * rng.standard_normal((block, f.shape[0]))
        cold = rng.permutation(block)[:rng.integers(1, 3)]
        lo_i = lambda i: lo[i] if lo.ndim == 2 else lo
        hi_i = lambda i: hi[i] if hi.ndim == 2 else hi
        m = lo.shape[-1]
        y0 = np.stack([np.zeros(m) if i in cold else
                       np.asarray(alone(fac, fs[i], jnp.zeros(m), lo_i(i), hi_i(i))[1])
                       for i in range(block)])
        return fs, y0

    probs = [problem(rng) for _ in range(sets)]
    facs = [prepare_dual(H, A) for H, _, A, _, _ in probs]
    H0, f0, A0, lo0, hi0 = probs[0]
    lo_b = lo0 - rng.uniform(0.0, 0.2, (block, lo0.shape[0]))
    hi_b = hi0 + rng.uniform(0.0, 0.2, (block, hi0.shape[0]))
    lo_b[:, 0] = hi_b[:, 0] = 0.1
    cases = {
        "own problems": (run(0, None, 0), stack(*facs), [p[3] for p in probs],
                         [p[4] for p in probs], facs, [p[1] for p in probs]),
        "one problem": (run(None, 0, None), facs[0], lo_b, hi_b, [facs[0]] * sets,
                        [3.0 * f0 + rng.standard_normal(f0.shape) for _ in range(sets)]),
    }
    for name, (fn, fac_in, lo_in, hi_in, fac_list, f_list) in cases.items():
        per_set = lo_in if isinstance(lo_in, list) else None
        lanes = [lanes_of(fac_list[j], 3.0 * f_list[j],
                          per_set[j] if per_set else lo_b, hi_in[j] if per_set else hi_b)
                 for j in range(sets)]
        fs, y0 = jnp.stack([a for a, _ in lanes]), jnp.stack([b for _, b in lanes])
        lo_a = jnp.stack(lo_in) if per_set else lo_in
        hi_a = jnp.stack(hi_in) if per_set else hi_in
        x, y, ok, it = (np.asarray(a) for a in jax.jit(fn)(fac_in, fs, y0, lo_a, hi_a))
        assert ok.all(), name
        assert (it > 2).sum() >= sets and (it == 1).sum() >= sets, (name, it)
        for j in range(sets):
            for i in range(block):
                lo_ji = lo_a[j] if per_set else lo_a[i]
                hi_ji = hi_a[j] if per_set else hi_a[i]
                x1, y1, ok1, it1 = alone(fac_list[j], fs[j, i], y0[j, i], lo_ji, hi_ji)
                np.testing.assert_allclose(x[j, i], x1, rtol=0,
                                           atol=1e-10 * max(1.0, float(np.abs(x1).max())))
                np.testing.assert_allclose(y[j, i], y1, rtol=0,
                                           atol=1e-10 * max(1.0, float(np.abs(y1).max())))
                assert bool(ok1) and int(it1) == int(it[j, i]), (name, j, i)
        # the compaction is the grid's (each setting's 4 lanes alone do not compact)
        program = lambda fn=fn, a=(fac_in, fs, y0, lo_a, hi_a): str(jax.make_jaxpr(
            lambda *args: fn(*args))(*a))
        assert "sort[" in program(), name
        monkeypatch.setattr(dual, "_COMPACT_MIN", 10**9)
        assert "sort[" not in program(), name
        monkeypatch.undo()


def test_gradient_over_a_grid_of_small_batches_equals_each_setting_alone():
    """jax.vmap over 8 settings of jax.grad of a loss over a setting's 4 lanes (the shape of
    a weight grid's tuning gradients, where the loop compacts across the settings) through
    solve_dual + implicit_xy: each setting's value and gradient equal the same setting
    differentiated alone (no vmap over settings: a plain batch of 4, no compaction), to
    1e-10 relative (the lanes' iterations are the same; only the sums of batched products
    round otherwise)."""
    rng = np.random.default_rng(29)
    sets, block = 8, 4
    probs = [problem(rng) for _ in range(sets)]
    facs = [prepare_dual(H, A) for H, _, A, _, _ in probs]
    stack = lambda *a: jax.tree.map(lambda *b: jnp.stack(b), *a)
    fac_s = stack(*facs)
    lo_s, hi_s = jnp.stack([p[3] for p in probs]), jnp.stack([p[4] for p in probs])
    f_s = jnp.stack([3.0 * p[1] + 3.0 * rng.standard_normal((block, p[1].shape[0])) for p in probs])
    c = jnp.asarray(rng.standard_normal(probs[0][0].shape[0]))

    def loss(s, fac, fl, lo, hi):
        def x_of(g):
            x, y, _, _ = solve_dual(fac, g, lo, hi, k_max=18, max_iter=60)
            return implicit_xy(fac.H, fac.A, fac.soft, g, lo, hi, x, y)[0]
        return jnp.sum(jax.vmap(lambda g: c @ x_of(s * g))(fl))

    s0 = jnp.asarray(rng.uniform(0.8, 1.2, sets))
    vg = jax.value_and_grad(loss)
    grid_fn = lambda: jax.vmap(vg)
    v, g = jax.jit(grid_fn())(s0, fac_s, f_s, lo_s, hi_s)
    assert "sort[" in str(jax.make_jaxpr(grid_fn())(s0, fac_s, f_s, lo_s, hi_s))
    # the lanes' changes differ (so the compacted level runs: some lanes go on after three
    # quarters of them are done)
    its = jax.jit(jax.vmap(jax.vmap(lambda fac, g, lo, hi: solve_dual(
        fac, g, lo, hi, k_max=18, max_iter=60)[3], in_axes=(None, 0, None, None))))(
            fac_s, s0[:, None, None] * f_s, lo_s, hi_s)
    assert int(jnp.sum(its > jnp.sort(its.ravel())[3 * sets * block // 4])) >= 1
    alone = jax.jit(vg)
    for j in range(sets):
        v1, g1 = alone(s0[j], facs[j], f_s[j], lo_s[j], hi_s[j])
        np.testing.assert_allclose(float(v[j]), float(v1), rtol=1e-10)
        np.testing.assert_allclose(float(g[j]), float(g1), rtol=1e-10)


def test_step_factors_form_a_batched_stacks_rows_at_the_step():
    """jilmpc.qp.dual.step_factors on factors stacked over 5 steps: shared, it returns the
    stored step; under a vmap over 4 settings of H (a weight grid) it forms B_t and d_t at
    the step, and a loop over the steps compiles with no stacked (4, 5, m, n) B; under a vmap over
    the soft weights only, B stays the stored one. Against numpy: B Bᵀ + E = A H⁻¹ Aᵀ + E
    to 1e-12 relative (float64 Cholesky and inverse of H with cond ≲ 1e2)."""
    rng = np.random.default_rng(31)
    S, T, n, m = 4, 5, 6, 11

    def spd():
        X = rng.standard_normal((n, n))
        return X @ X.T + np.eye(n)

    Hs = np.stack([np.stack([spd() for _ in range(T)]) for _ in range(S)])
    A = rng.standard_normal((T, m, n))
    soft = np.where(np.arange(m) < 4, np.inf, 1e3)
    prep = jax.vmap(lambda h, a, w: prepare_dual(h, a, w), in_axes=(0, 0, None))

    def at(H, w, t):
        fac = dual.step_factors(prep(H, jnp.asarray(A), w), t)
        return fac.B, fac.d

    def reference(H, t, w):
        e = np.where(np.isfinite(w), 1.0 / np.where(np.isfinite(w), w, 1.0), 0.0)
        return A[t] @ np.linalg.inv(H) @ A[t].T + np.diag(e)

    t = 3
    stack = prep(jnp.asarray(Hs[0]), jnp.asarray(A), jnp.asarray(soft))
    B0, d0 = at(jnp.asarray(Hs[0]), jnp.asarray(soft), t)
    assert np.array_equal(np.asarray(B0), np.asarray(stack.B[t]))
    grid = jax.jit(jax.vmap(at, in_axes=(0, None, None)))
    Bg, dg = (np.asarray(a) for a in grid(jnp.asarray(Hs), jnp.asarray(soft), t))
    for s in range(S):
        M = reference(Hs[s, t], t, soft)
        scale = np.abs(M).max()
        np.testing.assert_allclose(Bg[s] @ Bg[s].T + np.diag(dg[s] - np.sum(Bg[s] ** 2, 1)), M,
                                   rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(dg[s], np.diag(M), rtol=0, atol=1e-12 * scale)
    # in a loop over the steps (as in a closed loop) a plain index of the stack would read
    # the stacked table (f64[S,T,m,n] in the program, checked on that form)
    def program(get):
        def sums(H):
            st = prep(H, jnp.asarray(A), jnp.asarray(soft))
            return jax.lax.map(lambda t: jnp.sum(get(st, t).B), jnp.arange(T))
        return jax.jit(jax.vmap(sums)).lower(jnp.asarray(Hs)).compile().as_text()

    table = f"f64[{S},{T},{m},{n}]"
    assert table in program(lambda st, t: jax.tree.map(lambda a: a[t], st))
    assert table not in program(dual.step_factors)
    # soft weights per setting, H shared: the stored B, d with each setting's e
    ws = np.stack([np.where(np.isfinite(soft), soft * (s + 1), np.inf) for s in range(S)])
    Bw, dw = jax.jit(jax.vmap(at, in_axes=(None, 0, None)))(jnp.asarray(Hs[0]), jnp.asarray(ws), t)
    for s in range(S):
        assert np.array_equal(np.asarray(Bw[s]), np.asarray(stack.B[t]))
        np.testing.assert_allclose(np.asarray(dw[s]), np.diag(reference(Hs[0, t], t, ws[s])),
                                   rtol=1e-12)


def test_a_grid_forms_each_steps_rows_inside_the_solve_only_where_a_lane_needs_them():
    """Under a vmap over settings of H (each lane its own factors), B_t = A_t L_t⁻ᵀ is formed
    inside the solve's working-set loop, not before it: the compiled program's top level
    holds no (S, m, n) product (the one step_factors would form there is dead code), while the
    loop does. The answers equal each setting solved alone (numpy's A H⁻¹ Aᵀ in the
    KKT check of _kkt_ok_np); some lanes have active rows, some take x_u."""
    rng = np.random.default_rng(7)
    S, T, n, m, t = 4, 3, 6, 11, 1

    def spd():
        X = rng.standard_normal((n, n))
        return X @ X.T + np.eye(n)

    Hs = jnp.asarray(np.stack([np.stack([spd() for _ in range(T)]) for _ in range(S)]))
    A = jnp.asarray(rng.standard_normal((T, m, n)))
    stacks = jax.vmap(jax.vmap(lambda h, a: prepare_dual(h, a)), in_axes=(0, None))(Hs, A)
    fs = jnp.asarray(rng.standard_normal((S, n)) * np.array([[0.01], [3.0], [0.01], [3.0]]))
    lo, hi = -jnp.ones(m), jnp.ones(m)
    kw = dict(k_max=n, max_iter=30)
    one = lambda st, f: solve_dual(dual.step_factors(st, t), f, lo, hi, None, **kw)
    run = jax.jit(jax.vmap(one))
    text = run.lower(stacks, fs).compile().as_text()
    entry = text[text.index("\nENTRY"):]
    entry = entry[:entry.index("\n}")]
    # B_t: a product of shape (S, m, n) (A_t, sliced at the top level, has that shape too)
    def products(hlo):
        return [ln for ln in hlo.splitlines() if f"= f64[{S},{m},{n}]" in ln and "dot_general" in ln]

    assert products(text) and not products(entry)
    # and the refinement's gathers of the set's rows run inside its loop (only where a lane
    # refines), not hoisted to the solve around it: no shallower than the loop's KKT test (its
    # reductions read the carried x, so they cannot leave the loop)
    if has_source_frames(text):   # (XLA versions that print the tables)
        refine = source_loop_depths(text, "jilmpc/qp/dual.py", "_solve.<locals>.refine")
        gathers = [d for _, name, d in refine if "gather" in name]
        tests = [d for _, name, d in refine if name.startswith("reduce")]
        assert gathers and tests and min(gathers) >= min(tests), (sorted(set(gathers)), min(tests))
    # the same under a vmap over settings of a vmap over each setting's 2 realisations
    # (jl.sweep over a grid), the factors shared by a setting's realisations
    nested = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0))))
    text = nested.lower(stacks, jnp.stack([fs, fs], axis=1)).compile().as_text()
    entry = text[text.index("\nENTRY"):]
    assert products(text) and not products(entry[:entry.index("\n}")])
    x, y, ok, it = run(stacks, fs)
    assert bool(np.all(ok))
    active = np.sum(np.asarray(y) != 0, axis=1)
    assert np.any(active == 0) and np.any(active > 0)
    alone = jax.jit(lambda fac, f: solve_dual(fac, f, lo, hi, None, **kw))
    for s in range(S):
        xs, ys, oks, _ = alone(prepare_dual(Hs[s, t], A[t]), fs[s])
        assert bool(oks)
        np.testing.assert_allclose(np.asarray(x[s]), np.asarray(xs), rtol=0,
                                   atol=1e-12 * max(1.0, float(np.abs(xs).max())))
        np.testing.assert_allclose(np.asarray(y[s]), np.asarray(ys), rtol=0,
                                   atol=1e-12 * max(1.0, float(np.abs(ys).max())))
