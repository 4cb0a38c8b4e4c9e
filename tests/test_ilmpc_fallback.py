"""ILMPC's per-step QP: the dual active-set path (qp_method="dual") against the general
solver (qp_method="general", ADMM / FISTA + polish), its fallback lanes, its gradients,
and the safe input applied when a QP is not SOLVED (#14 item 4).

Both methods accept a QP only at (or, for the general solver's status, near) the tight
KKT test, and H ≻ 0, so the closed loops must agree to rounding: 1e-9 on u and y.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jilmpc as jl
from jilmpc.status import MAX_ITER, PRIMAL_INFEASIBLE, SOLVED

from _hlo import has_source_frames, lapack_loop_depths, source_loop_depths
from helpers import kalman

A = np.array([[0.8, 0.1], [0.0, 0.6]])
B = np.array([[1.0], [0.5]])
C = np.array([[1.0, 0.3]])
N = 15
R_REF = np.sin(np.linspace(0.0, 3.0, N))[:, None]


def _ilmpc(**kw):
    return jl.ILMPC(jl.StateSpace(A, B, C), reference=R_REF, p=8, m=3, W=0.1, K=kalman(A, B, C), **kw)


def _plant():
    return jl.LinearPlant(jl.StateSpace(A, B, C, dt=1.0), N=N, noise=jl.Noise(Qx=1e-4, Rn=1e-4))


def _both(**kw):
    return _ilmpc(qp_method="general", **kw), _ilmpc(qp_method="dual", **kw)


# input-rate and soft output bounds: two tests use the same compiled vmapped loops (one
# per method), built once by a module fixture; the xdist group keeps both tests on one
# worker (make test runs xdist with --dist loadgroup)
RATE_AND_SOFT = dict(u_bounds=(-1.0, 0.8), du_bounds=(-0.15, 0.15), y_bounds=(-2.0, 0.9), E=50.0)
KEYS4 = jax.random.split(jax.random.key(0), 4)


@pytest.fixture(scope="module")
def rate_and_soft_loops():
    """{"general", "dual"}: jl.simulate over KEYS4 (vmapped, 3 batches), compiled."""
    out = {}
    for c in _both(**RATE_AND_SOFT):
        loop = jax.jit(jax.vmap(lambda k, c=c: jl.simulate(_plant(), c, 3, k)))
        out[c.qp_method] = loop.lower(KEYS4).compile()
    return out


@pytest.mark.xdist_group("rate_and_soft_loops")
def test_dual_equals_general_with_input_rate_and_soft_output_bounds(rate_and_soft_loops):
    rg, rd = (rate_and_soft_loops[m](KEYS4) for m in ("general", "dual"))
    assert np.all(np.asarray(rd.status) == SOLVED) and np.all(np.asarray(rg.status) == SOLVED)
    assert np.isclose(np.abs(np.asarray(rd.du)).max(), 0.15, atol=1e-9)   # δu bound active
    np.testing.assert_allclose(np.asarray(rd.u), np.asarray(rg.u), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(rd.y), np.asarray(rg.y), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(rd.slack), np.asarray(rg.slack), rtol=0, atol=1e-9)


def test_capacity_failures_take_the_wide_tier_and_equal_general(monkeypatch):
    # tight soft output bounds: the solve's working set must grow past n_z = 3 rows (only
    # the hard rows must be independent); every such step must be accepted by the second
    # solve at capacity 6 (no lane left for the general solver), and the loop must equal
    # the general solver's
    import jilmpc.qp.dual as dual
    calls = []
    one = dual._solve

    def spy(fac, f, lo, hi, y0, xu, v, k_max, max_iter, skip_over=False):
        out = one(fac, f, lo, hi, y0, xu, v, k_max, max_iter, skip_over)
        jax.debug.callback(lambda ok, k=k_max: calls.append((k, bool(ok))), out[2])
        return out

    monkeypatch.setattr(dual, "_solve", spy)
    jax.clear_caches()   # the spy is seen only by a fresh trace (no cached jaxpr of the loop)
    kw = dict(u_bounds=(-1.0, 0.8), du_bounds=(-0.15, 0.15), y_bounds=(-0.2, 0.2), E=1e3)
    gen, dual_c = _both(**kw)
    rd = jl.simulate(_plant(), dual_c, 3, jax.random.key(0))
    rg = jl.simulate(_plant(), gen, 3, jax.random.key(0))
    first = [ok for k, ok in calls if k == 3]
    wide = [ok for k, ok in calls if k == 6]
    # the first solve runs at most once a step (not where the unconstrained minimiser
    # answers), the second exactly where it fails
    assert 0 < len(first) <= 3 * N and 0 < len(wide) == first.count(False) and all(wide)
    assert np.all(np.asarray(rd.status) == SOLVED)
    np.testing.assert_allclose(np.asarray(rd.u), np.asarray(rg.u), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(rd.y), np.asarray(rg.y), rtol=0, atol=1e-9)


def test_box_path_dual_equals_general():
    gen, dual = _both(u_bounds=(-0.3, 0.3), Du_bounds=(-0.2, 0.2))
    assert dual.box
    rg, rd = (jl.simulate(_plant(), c, 3, jax.random.key(1)) for c in (gen, dual))
    assert np.all(np.asarray(rd.status) == SOLVED)
    u = np.asarray(rd.u)
    batch_du = np.diff(np.concatenate([np.zeros_like(u[:1]), u]), axis=0)
    assert np.isclose(np.abs(u).max(), 0.3, atol=1e-9) or np.isclose(np.abs(batch_du).max(), 0.2, atol=1e-9)
    np.testing.assert_allclose(np.asarray(rd.u), np.asarray(rg.u), rtol=0, atol=1e-9)


def test_gradient_through_the_dual_path_equals_general_and_finite_differences():
    kw = dict(u_bounds=(-1.0, 0.8), du_bounds=(-0.25, 0.25), y_bounds=(-2.0, 0.9), E=50.0)
    gen, dual = _both(**kw)
    plant = _plant()

    def loss_of(c):
        def loss(w):
            rec = jl.simulate(plant, jl.with_weights(c, W=w), 2, jax.random.key(3))
            return jnp.sum(rec.e ** 2)
        return jax.jit(loss)

    w0 = jnp.asarray(0.1)
    gd = float(jax.grad(loss_of(dual))(w0))
    h = 1e-5
    lg = loss_of(gen)     # the general path's own gradient is checked in test_gradients.py
    fd = (float(lg(w0 + h)) - float(lg(w0 - h))) / (2 * h)
    # central differences of the general path's loss (the same closed loop to 1e-12):
    # O(h²) plus active-set changes inside ±h (none here), so 1e-4 relative
    assert abs(gd - fd) <= 1e-4 * max(1.0, abs(fd))


@pytest.mark.xdist_group("rate_and_soft_loops")
def test_the_general_solve_stays_inside_the_fallback_loop(rate_and_soft_loops):
    # XLA's while-loop invariant code motion hoists a loop body whose inputs are all
    # loop-invariant: the fallback's general solve then ran at every step for every lane.
    # Compiled (loops: 1 the batches, 2 the time steps, 3 the fallback), every LAPACK call
    # of the general path's solve must sit exactly one while loop deeper in the dual path,
    # and the rest of the dual path's loop calls are the fallback's own preparation (made
    # there, not offline: qp.prepare's data-status Cholesky) at depth 3; none at depth 1-2.
    depths = []
    for method in ("general", "dual"):
        text = rate_and_soft_loops[method].as_text()
        depths.append(sorted(d for *_, d in lapack_loop_depths(text) if d > 0))
    general, dual = depths
    assert general and min(general) > 2 and min(dual) >= 3
    rest = list(dual)
    for d in general:
        rest.remove(d + 1)  # ValueError: a call of the general solve not one loop deeper
    assert rest == [3]
    # nor any part of it that reads the QP's data: solve_prepared's test of the step's f, lo,
    # hi (non-finite values, empty bounds; jilmpc/qp/api.py's _data_flag) is hoisted to the
    # time step's loop (depth 2) unless those inputs pass the fallback's barrier too
    text = rate_and_soft_loops["dual"].as_text()
    if not has_source_frames(text):
        pytest.skip("this XLA prints no stack-frame tables in the compiled HLO")
    flag = [d for *_, d in source_loop_depths(text, "jilmpc/qp/api.py", "_data_flag")]
    assert flag and min(flag) >= 3, sorted(set(flag))


def test_fallback_lane_equals_the_lane_run_alone():
    # lane 0 feasible, lane 1 infeasible at the start (u ≥ 1 but |δu| ≤ 0.01 from u(−1) = 0):
    # its QPs fall back to the general solver; vmapped over the controllers' bounds
    c_ok = _ilmpc(u_bounds=(-1.0, 2.0), du_bounds=(-0.5, 0.5), qp_method="dual")
    c_bad = _ilmpc(u_bounds=(1.0, 2.0), du_bounds=(-0.01, 0.01), qp_method="dual")
    stacked = jax.tree.map(lambda a, b: jnp.stack([a, b]) if isinstance(a, jax.Array) else a,
                           c_ok, c_bad)
    plant = _plant()
    both = jax.vmap(lambda c: jl.simulate(plant, c, 2, jax.random.key(0)))(stacked)
    for i, c in enumerate((c_ok, c_bad)):
        alone = jl.simulate(plant, c, 2, jax.random.key(0))
        np.testing.assert_allclose(np.asarray(both.u[i]), np.asarray(alone.u), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(np.asarray(both.status[i]), np.asarray(alone.status))
    assert np.all(np.asarray(both.status[0]) == SOLVED)
    assert np.any(np.asarray(both.status[1]) == PRIMAL_INFEASIBLE)


def _check_safe(rec, u_lo, u_hi, du_lo, du_hi):
    """Applied u within the u bounds always; within the δu bound of u(t−1) wherever that
    interval meets the u bounds (u(−1) = 0 at the start of every batch)."""
    u = np.asarray(rec.u)[..., 0]
    assert np.all(u >= u_lo - 1e-12) and np.all(u <= u_hi + 1e-12)
    prev = np.concatenate([np.zeros_like(u[:, :1]), u[:, :-1]], axis=1)
    meet = (prev + du_lo <= u_hi) & (prev + du_hi >= u_lo)
    du = u - prev
    assert np.all(du[meet] >= du_lo - 1e-12) and np.all(du[meet] <= du_hi + 1e-12)
    return meet


def test_infeasible_hard_bounds_apply_the_safe_input():
    # the example: u ∈ [1, 2], |δu| ≤ 0.01 from u(−1) = 0 is infeasible for ~100 steps
    for method in ("dual", "general"):
        ctrl = _ilmpc(u_bounds=(1.0, 2.0), du_bounds=(-0.01, 0.01), qp_method=method)
        rec = jl.simulate(_plant(), ctrl, 2, jax.random.key(0))
        st = np.asarray(rec.status)
        assert np.all(st[:, 0] == PRIMAL_INFEASIBLE)
        meet = _check_safe(rec, 1.0, 2.0, -0.01, 0.01)
        assert not meet[:, 0].any()                         # t = 0: only the u bound holds
        u = np.asarray(rec.u)[..., 0]
        np.testing.assert_allclose(u[:, 0], 1.0, atol=1e-12)   # projection onto [1, 2]


def test_max_iter_qp_applies_the_safe_input_and_keeps_the_status():
    # one dual iteration (a cold start needs more) and one ADMM iteration without polish
    lo, hi, dlo, dhi = -0.3, 0.3, -0.1, 0.1
    ctrl = _ilmpc(u_bounds=(lo, hi), du_bounds=(dlo, dhi), qp_method="dual",
                  qp_settings=jl.qp.QPSettings(max_iter=1, polish_after=1, polish=False))
    rec = jl.simulate(_plant(), ctrl, 2, jax.random.key(0))
    st = np.asarray(rec.status)
    assert np.any(st == MAX_ITER) and np.all(np.isin(st, [SOLVED, MAX_ITER]))
    _check_safe(rec, lo, hi, dlo, dhi)
    assert ctrl.qp_method == "dual"
