"""jilmpc.qp on faulty and degenerate problems (issues #14 items 1-2, #15, #17 item 5).

Non-convex H, non-finite f, empty rows and unbounded problems end in a ValueError naming
the argument (concrete data) or an honest status (traced data); degenerate families
(LPs, low-rank H, duplicated and badly scaled rows, infeasible/unbounded LPs) end SOLVED
with Clarabel's objective or with Clarabel's infeasibility verdict. The families are the
ones of ``benchmarks/qp.py --robust`` (which prints their success rates), fewer of each.
"""

import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jilmpc import qp

_spec = importlib.util.spec_from_file_location(
    "bench_qp", pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "qp.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

NEG = (-np.eye(2), np.array([0.1, 0.0]), np.array([[1.0, 1.0]]), np.array([-1.0]),
       np.array([1.0]))                       # issue #14: the maximum was reported SOLVED
SADDLE = np.diag([1.0, -1e-3])                # issue #14: the saddle was reported SOLVED


@jax.jit
def _traced(H, f, A, lo, hi):
    """qp.solve on traced data: no Python check runs, its prepare + solve_prepared report."""
    return qp.solve(H, f, A, lo, hi)


@jax.jit
def _traced_box(H, f, lo, hi):
    return qp.solve_prepared(qp.prepare(H), f, lo, hi)


# ------------------------------------------------------------------ non-convex H (#14.1)


@pytest.mark.parametrize("H, A", [(NEG[0], NEG[2]), (SADDLE, NEG[2]), (SADDLE, None),
                                  (-np.eye(2), None)])
def test_concrete_nonconvex_H_raises_naming_H(H, A):
    lo, hi = (NEG[3], NEG[4]) if A is not None else (-np.ones(2), np.ones(2))
    with pytest.raises(ValueError, match="H is not positive semidefinite"):
        qp.solve(H, NEG[1], A, lo, hi)


def test_traced_nonconvex_H_is_NON_CONVEX_never_SOLVED():
    f, A, lo, hi = (jnp.asarray(v) for v in NEG[1:])
    for H in (NEG[0], SADDLE):
        sol = _traced(jnp.asarray(H), f, A, lo, hi)
        assert int(sol.status) == qp.NON_CONVEX
        np.testing.assert_array_equal(np.asarray(sol.x), 0.0)   # documented: x = 0
        sol = _traced_box(jnp.asarray(H), f, -jnp.ones(2), jnp.ones(2))
        assert int(sol.status) == qp.NON_CONVEX


def test_vmapped_lanes_keep_their_own_verdict():
    """One non-convex lane in a vmapped batch: it says NON_CONVEX, the others are solved
    (x against the closed form of min ½|x|² + fᵀx s.t. x1 + x2 ≤ 1: x = −f, inactive)."""
    Hs = jnp.stack([jnp.eye(2), jnp.asarray(SADDLE), 2.0 * jnp.eye(2)])
    f = jnp.array([0.1, -0.2])
    sol = jax.vmap(_traced, in_axes=(0, None, None, None, None))(
        Hs, f, jnp.ones((1, 2)), jnp.array([-jnp.inf]), jnp.array([1.0]))
    np.testing.assert_array_equal(np.asarray(sol.status), [qp.SOLVED, qp.NON_CONVEX, qp.SOLVED])
    np.testing.assert_allclose(np.asarray(sol.x[0]), -np.asarray(f), atol=1e-12)
    np.testing.assert_allclose(np.asarray(sol.x[2]), -np.asarray(f) / 2, atol=1e-12)


def test_psd_singular_H_is_not_flagged():
    """H = BBᵀ (rank 2 of 6, eigenvalues −1e-16·‖H‖ by rounding) is convex: both the
    concrete check and the traced one accept it, and the answer matches Clarabel."""
    rng = np.random.default_rng(3)
    B = rng.standard_normal((6, 2))
    H = B @ B.T
    A = np.concatenate([np.eye(6), -np.eye(6)])
    lo, hi = np.full(12, -np.inf), np.ones(12)
    f = rng.standard_normal(6)
    for sol in (qp.solve(H, f, A, lo, hi), _traced(*(jnp.asarray(v) for v in (H, f, A, lo, hi)))):
        ok, ref, err = bench.robust_verdict(H, f, A, lo, hi, sol)
        assert ok, (int(sol.status), ref, err)
    assert int(jax.jit(qp.prepare)(jnp.asarray(H)).status) == qp.SOLVED


# ------------------------------------------------------------------ f, bounds, unbounded (#14.2)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_f(bad):
    f = np.array([bad, 0.0])
    with pytest.raises(ValueError, match="f contains NaN or inf"):
        qp.solve(np.eye(2), f, NEG[2], NEG[3], NEG[4])
    with pytest.raises(ValueError, match="f contains NaN or inf"):
        qp.solve(np.eye(2), f)
    sol = _traced(jnp.eye(2), jnp.asarray(f), *(jnp.asarray(v) for v in NEG[2:]))
    assert int(sol.status) == qp.NONFINITE           # was qp.MAX_ITER with a plausible x = 0
    sol = _traced_box(jnp.eye(2), jnp.asarray(f), -jnp.ones(2), jnp.ones(2))
    assert int(sol.status) == qp.NONFINITE


def test_f_shape_is_checked():
    with pytest.raises(ValueError, match=r"f must have shape \(2,\)"):
        qp.solve(np.eye(2), np.zeros(3))


@pytest.mark.parametrize("lo, hi, name", [(np.inf, np.inf, "lo = \\+inf"),
                                          (-np.inf, -np.inf, "hi = -inf"),
                                          (np.inf, 5.0, "lo = \\+inf")])
def test_empty_rows(lo, hi, name):
    f = np.array([1.0, 0.0])
    for A in (np.array([[0.0, 1.0], [1.0, 1.0]]), None):
        with pytest.raises(ValueError, match=name):
            qp.solve(np.eye(2), f, A, np.array([lo, -1.0]), np.array([hi, 1.0]))
    sol = _traced(jnp.eye(2), jnp.asarray(f), jnp.array([[0.0, 1.0], [1.0, 1.0]]),
                  jnp.array([lo, -1.0]), jnp.array([hi, 1.0]))
    assert int(sol.status) == qp.PRIMAL_INFEASIBLE   # was qp.MAX_ITER


def test_traced_lo_above_hi_is_primal_infeasible():
    sol = _traced_box(jnp.eye(2), jnp.ones(2), jnp.array([1.0, 0.0]), jnp.array([0.0, 1.0]))
    assert int(sol.status) == qp.PRIMAL_INFEASIBLE


def _box3(H2, f2, lo2, hi2):
    """A 2-variable box problem with a third variable of its own (H₃₃ = 1, f₃ = 0, bounds
    [−1, 1]: x₃ = 0), so that every box case below is one compiled n = 3 program."""
    H = np.zeros((3, 3))
    H[:2, :2], H[2, 2] = H2, 1.0
    return H, np.append(f2, 0.0), np.append(lo2, -1.0), np.append(hi2, 1.0)


def test_unbounded_box_problem_is_dual_infeasible():
    """H = 0 (and a rank-1 H), f with a descent direction no bound stops: the box (FISTA)
    path had no certificate and ran to MAX_ITER at x ≈ −7.7e302."""
    cases = [_box3(np.zeros((2, 2)), np.array([1.0, 0.0]), np.array([-np.inf, 0.0]),
                   np.array([np.inf, 1.0])),
             _box3(np.ones((2, 2)), np.array([1.0, -1.0]), np.full(2, -np.inf),
                   np.full(2, np.inf)),
             (np.zeros((3, 3)), np.array([0.0, -2.0, 1.0]), -np.ones(3),
              np.array([1.0, np.inf, 1.0]))]
    for H, f, lo, hi in cases:
        sol = qp.solve(H, f, None, lo, hi)
        assert int(sol.status) == qp.DUAL_INFEASIBLE
        assert np.all(np.isfinite(np.asarray(sol.x)))
    # no bounds at all (lo = hi = None) on H = 0: unbounded along −f
    sol = qp.solve(np.zeros((3, 3)), np.array([0.0, -2.0, 1.0]))
    assert int(sol.status) == qp.DUAL_INFEASIBLE
    # the same directions blocked by a bound: bounded, solved (x against the closed form)
    H, f, lo, hi = _box3(np.ones((2, 2)), np.array([1.0, -1.0]), np.array([-1.0, -np.inf]),
                         np.array([np.inf, 1.0]))
    sol = qp.solve(H, f, None, lo, hi)
    assert int(sol.status) == qp.SOLVED
    np.testing.assert_allclose(np.asarray(sol.x), [-1.0, 1.0, 0.0], atol=1e-12)
    # the general-A path certifies the same problem
    sol = qp.solve(np.zeros((2, 2)), np.array([1.0, 0.0]), np.array([[0.0, 1.0]]),
                   np.array([0.0]), np.array([1.0]))
    assert int(sol.status) == qp.DUAL_INFEASIBLE


# ------------------------------------------------------------------ degenerate families (#15)


@pytest.mark.parametrize("family", list(bench.ROBUST_FAMILIES))
def test_degenerate_family_against_clarabel(family):
    """8 problems per family: SOLVED with the objective within 1e-8 (relative, floor 1) of
    Clarabel's at tolerance 1e-10 (the answer of an exact method is accurate to ~1e-12;
    1e-8 leaves room for Clarabel's own accuracy), or Clarabel's infeasibility verdict.
    A MAX_ITER counts as a failure. Every SOLVED x also meets the documented KKT
    tolerance in qp.residuals, and each hard row to its own scale."""
    rng = np.random.default_rng(11)
    for k in range(8):
        H, f, A, lo, hi = bench.ROBUST_FAMILIES[family](rng)
        sol = qp.solve(H, f, A, lo, hi)
        ok, ref, err = bench.robust_verdict(H, f, A, lo, hi, sol)
        assert ok, f"{family} #{k}: status {int(sol.status)}, Clarabel {ref}, rel. error {err}"
        if int(sol.status) == qp.SOLVED:
            x = np.asarray(sol.x)
            Ax = A @ x
            viol = np.maximum(np.maximum(Ax - hi, lo - Ax), 0.0)
            size = np.maximum(np.abs(Ax), np.abs(A).max(axis=1) * np.abs(x).max())
            assert np.all(viol <= 1e-9 + 1e-9 * size)


def test_cycling_infeasible_lp_is_proved_infeasible():
    """Problem 35 of the infeasible family (seed 0): ADMM's δy cycles with the ρ ladder and
    OSQP's certificate test never fires (MAX_ITER before the end-of-budget Farkas check);
    Clarabel calls it primal infeasible, and so must the solver."""
    rng = np.random.default_rng(0)
    for _ in range(36):
        H, f, A, lo, hi = bench.fam_infeasible(rng)
    assert bench.ref_clarabel(H, f, A, lo, hi)[0] == qp.PRIMAL_INFEASIBLE
    assert int(qp.solve(H, f, A, lo, hi).status) == qp.PRIMAL_INFEASIBLE


def test_farkas_check_against_farkas_lemma():
    """_farkas accepts a perturbed certificate of two disjoint copies of one row (a, [0, 1])
    and (a, [2, 3]): y = (1, −1)·(1 + noise) has Aᵀy ≠ 0 until projected, support −1; and
    it never accepts any y for a feasible problem (Farkas: no certificate exists), here 200
    random y, also concentrated on two rows, for rows around a known feasible point."""
    from jilmpc.qp.admm import _farkas
    rng = np.random.default_rng(3)
    a = rng.standard_normal(4)
    A = np.stack([a, a, rng.standard_normal(4)])
    lo, hi = np.array([0.0, 2.0, -np.inf]), np.array([1.0, 3.0, np.inf])
    check = jax.jit(lambda A, l, u, y: _farkas(A, l, u, jnp.ones(len(l), bool), y))
    for noise in (0.0, 1e-3, 0.1):
        assert bool(check(A, lo, hi, np.array([1.0 + noise, -1.0, 0.0])))
    assert not bool(check(A, lo, hi, np.array([-1.0, 1.0, 0.0])))     # support +1
    A2 = rng.standard_normal((12, 5))
    Ax = A2 @ rng.standard_normal(5)
    lo2, hi2 = Ax - rng.uniform(0.0, 1.0, 12), Ax + rng.uniform(0.0, 1.0, 12)
    for k in range(200):
        y = rng.standard_normal(12) if k % 2 else np.where(np.arange(12) < 2,
                                                            rng.standard_normal(12), 0.0)
        assert not bool(check(A2, lo2, hi2, y))


# ------------------------------------------------------------------ interior-point fallback (#17.5)


def test_interior_point_fallback_is_what_solves():
    """25 ADMM iterations and one polish round: from so poor a point the active-set polish
    fails on these LPs (MAX_ITER with ipm_iter=0), so SOLVED can only come from the IPM
    fallback and its polish; the answer is checked against Clarabel's objective (1e-8
    relative, as above) and the KKT residuals against the tolerance."""
    tight = dict(max_iter=25, check_every=25, polish_after=25, polish_rounds=1)
    no_ipm = qp.QPSettings(**tight, ipm_iter=0)
    with_ipm = qp.QPSettings(**tight)
    rng = np.random.default_rng(0)
    forced = 0
    for _ in range(6):
        H, f, A, lo, hi = bench.fam_lp(rng)
        if int(qp.solve(H, f, A, lo, hi, settings=no_ipm).status) != qp.MAX_ITER:
            continue
        forced += 1
        sol = qp.solve(H, f, A, lo, hi, settings=with_ipm)
        ok, ref, err = bench.robust_verdict(H, f, A, lo, hi, sol)
        assert ok and int(sol.status) == qp.SOLVED, (int(sol.status), ref, err)
        prim, dual, comp, ps, ds = (float(v) for v in qp.residuals(
            H, f, A, lo, hi, np.full(len(lo), np.inf), sol.x, sol.y))
        assert prim <= 1e-9 + 1e-9 * ps and dual <= 1e-9 + 1e-9 * ds
    assert forced >= 3   # the premise: the polish alone fails on most of these
