"""Property suite for ``jilmpc.qp.solve`` (issue #14, "Beyond the list").

For random problems with a fault injected (NaN/inf at a random entry of H, f, A, lo, hi or
soft; a sign flip of H; lo > hi), the property is: a ValueError whose message names the
faulty argument, or (under jit, where nothing is checked in Python) the documented status.
For fault-free problems: the status is honest, i.e. SOLVED only if the KKT residuals of
``qp.residuals`` meet the tolerance (1e-9 absolute + 1e-9 relative, the defaults), an
infeasibility verdict only if Clarabel gives the same one, NON_CONVEX never, and no
MAX_ITER (these problems are small and well-posed). Shapes are few (n = 3 with m = 2 rows
or box-only, plus m = 0 and one large box case) so that each compiles once.
"""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_qp_robust import bench

from jilmpc import qp

N = 3
EPS = 1e-9      # QPSettings' eps_abs = eps_rel
FAULTS = ["none", "H", "f", "A", "lo", "hi", "soft", "flip", "swap"]
HYP = settings(max_examples=30, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


def problem(seed, box, with_soft):
    """A random convex QP: H = BBᵀ (rank 1..n) + 0 or 0.1·I, rows around a feasible
    point with some sides infinite, optional soft weights."""
    rng = np.random.default_rng(seed)
    B = rng.standard_normal((N, int(rng.integers(1, N + 1))))
    H = B @ B.T + rng.choice([0.0, 0.1]) * np.eye(N)
    A = None if box else rng.standard_normal((2, N))
    m = N if box else 2
    c = rng.standard_normal(m)
    lo = c - rng.uniform(0.1, 2.0, m)
    hi = c + rng.uniform(0.1, 2.0, m)
    lo[rng.uniform(size=m) < 0.25] = -np.inf
    hi[rng.uniform(size=m) < 0.25] = np.inf
    soft = np.where(rng.uniform(size=m) < 0.5, rng.uniform(0.1, 10.0, m), np.inf) \
        if with_soft else None
    return H, 3.0 * rng.standard_normal(N), A, lo, hi, soft


def inject(args, fault, where, value):
    """Put ``value`` (NaN/±inf) at entry ``where`` of the argument named ``fault``."""
    H, f, A, lo, hi, soft = (None if v is None else np.array(v, dtype=float) for v in args)
    d = dict(H=H, f=f, A=A, lo=lo, hi=hi, soft=soft)
    if fault == "flip":
        d["H"] = -H - 0.1 * np.eye(N)               # negative definite
    elif fault == "swap":
        i = where % len(lo)
        d["lo"][i], d["hi"][i] = 1.0, 0.0
    elif fault != "none":
        if d[fault] is None:                          # no A (box) or no soft: make one
            d[fault] = np.eye(N) if fault == "A" else np.full(len(lo), np.inf)
        flat = d[fault].reshape(-1)
        flat[where % flat.size] = value
    return d


def valid_fault(fault, value):
    """Whether the injected value is allowed data (lo = −inf, hi = +inf, soft = +inf)."""
    return ((fault == "lo" and value == -np.inf) or (fault == "hi" and value == np.inf)
            or (fault == "soft" and value == np.inf))


def expected_traced(fault, value):
    """The status solve_prepared documents for a fault found in traced data."""
    if fault in ("flip",) or (fault == "soft" and value == -np.inf):
        return qp.NON_CONVEX
    if fault == "swap" or (fault == "lo" and value == np.inf) or (
            fault == "hi" and value == -np.inf):
        return qp.PRIMAL_INFEASIBLE
    return qp.NONFINITE


def check_honest(d, sol):
    """SOLVED ⇒ residuals within tolerance; infeasible ⇒ Clarabel agrees; never MAX_ITER."""
    H, f, A, lo, hi, soft = (d[k] for k in ("H", "f", "A", "lo", "hi", "soft"))
    Am = np.eye(N) if A is None else A
    status = int(sol.status)
    assert status in (qp.SOLVED, qp.PRIMAL_INFEASIBLE, qp.DUAL_INFEASIBLE), status
    if status == qp.SOLVED:
        w = np.full(len(lo), np.inf) if soft is None else soft
        prim, dual, comp, ps, ds = (float(v) for v in qp.residuals(
            H, f, Am, lo, hi, w, sol.x, sol.y))
        assert prim <= EPS + EPS * ps and dual <= EPS + EPS * ds
        assert comp <= EPS + EPS * ds + (EPS + EPS * ps) * max(1.0, ds)
    if soft is None:
        ref, _ = bench.ref_clarabel(H, f, Am, lo, hi)
        assert status == ref, (status, ref)


@HYP
@given(seed=st.integers(0, 2**32 - 1), box=st.booleans(), with_soft=st.booleans(),
       fault=st.sampled_from(FAULTS), where=st.integers(0, 100),
       value=st.sampled_from([np.nan, np.inf, -np.inf]))
def test_solve_raises_naming_the_argument_or_is_honest(seed, box, with_soft, fault, where,
                                                       value):
    d = inject(problem(seed, box, with_soft), fault, where, value)
    args = (d["H"], d["f"], d["A"], d["lo"], d["hi"])
    if fault == "none" or (fault not in ("flip", "swap") and valid_fault(fault, value)):
        check_honest(d, qp.solve(*args, soft=d["soft"]))
        return
    with pytest.raises((ValueError, TypeError)) as err:
        qp.solve(*args, soft=d["soft"])
    name = "H" if fault == "flip" else ("lo|hi" if fault == "swap" else fault)
    assert re.search(rf"\b({name})\b", str(err.value)), (fault, str(err.value))


@jax.jit
def _traced(H, f, A, lo, hi, soft):
    return qp.solve_prepared(qp.prepare(H, A, soft=soft), f, lo, hi)


@jax.jit
def _traced_box(H, f, lo, hi, soft):
    return qp.solve_prepared(qp.prepare(H, soft=soft), f, lo, hi)


@HYP
@given(seed=st.integers(0, 2**32 - 1), box=st.booleans(), fault=st.sampled_from(FAULTS),
       where=st.integers(0, 100), value=st.sampled_from([np.nan, np.inf, -np.inf]))
def test_traced_faults_give_the_documented_status(seed, box, fault, where, value):
    """Under jit nothing raises: a fault gives its documented status (x = 0 for NaN/inf
    and non-convex data), never SOLVED; a fault-free problem is honest as above."""
    if box and fault == "A":
        fault = "f"
    d = inject(problem(seed, box, True), fault, where, value)
    j = {k: jnp.asarray(v) for k, v in d.items() if v is not None}
    sol = (_traced_box(j["H"], j["f"], j["lo"], j["hi"], j["soft"]) if box
           else _traced(j["H"], j["f"], j["A"], j["lo"], j["hi"], j["soft"]))
    if fault == "none" or (fault not in ("flip", "swap") and valid_fault(fault, value)):
        check_honest(d, sol)
        return
    want = expected_traced(fault, value)
    assert int(sol.status) == want, (fault, value, int(sol.status))
    if want != qp.PRIMAL_INFEASIBLE:   # documented: the bad data are not solved, x = 0
        np.testing.assert_array_equal(np.asarray(sol.x), 0.0)


def test_empty_and_bad_shapes():
    """n = 0 and ragged shapes raise naming the argument; m = 0 rows is an unconstrained
    QP (x = −H⁻¹f, closed form)."""
    with pytest.raises(ValueError, match=r"\bH\b"):
        qp.solve(np.zeros((0, 0)), np.zeros(0))
    with pytest.raises(ValueError, match=r"\bH\b"):
        qp.solve(np.zeros((2, 3)), np.zeros(2))
    with pytest.raises(ValueError, match=r"\bA\b"):
        qp.solve(np.eye(2), np.zeros(2), np.zeros((1, 3)))
    for name, kw in (("lo", dict(lo=np.zeros(3))), ("hi", dict(hi=np.zeros(3))),
                     ("soft", dict(soft=np.ones(3))), ("x0", dict(x0=np.zeros(3))),
                     ("y0", dict(y0=np.zeros(3)))):
        with pytest.raises(ValueError, match=rf"\b{name}\b"):
            qp.solve(np.eye(2), np.zeros(2), np.ones((1, 2)), **kw)
    H = np.array([[2.0, 0.5], [0.5, 1.0]])
    f = np.array([1.0, -1.0])
    sol = qp.solve(H, f, np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    assert int(sol.status) == qp.SOLVED and sol.y.shape == (0,)
    np.testing.assert_allclose(np.asarray(sol.x), -np.linalg.solve(H, f), atol=1e-12)


@settings(max_examples=3, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1))
def test_large_box_problem(seed):
    """n = 120 box-only, H = BBᵀ/n + 1e-3·I (one compile of the large shape): SOLVED with
    Clarabel's objective (1e-8 relative, as in test_qp_robust)."""
    rng = np.random.default_rng(seed)
    n = 120
    B = rng.standard_normal((n, n))
    H = B @ B.T / n + 1e-3 * np.eye(n)
    f = rng.standard_normal(n)
    lo, hi = -np.full(n, 0.1), np.full(n, 0.2)
    sol = qp.solve(H, f, None, lo, hi)
    ok, ref, err = bench.robust_verdict(H, f, np.eye(n), lo, hi, sol)
    assert ok, (int(sol.status), ref, err)
    assert int(sol.status) != qp.MAX_ITER
