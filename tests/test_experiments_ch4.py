"""Smoke tests of the Chapter 4 experiments (quick configs) and the thesis's claims."""

import numpy as np
import pytest

from jilmpc_experiments import run_experiment

from helpers import assert_thesis_rows_resolve

RANGE = 8.0  # reference values span −3..5 in Examples 1-3


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    return tmp_path_factory.mktemp("ch4")


def test_example1(out):
    s = run_experiment("ch4-example1", out, quick=True, figures=True)
    assert_thesis_rows_resolve("ch4-example1", s["results"])
    r = s["results"]
    em = np.array(r["error_max"])
    assert len(em) == 16 and r["batch_before_disturbance"] == 13
    # learning through iterations 1..13 (no disturbance): the max point error falls
    # below 1e-3 of the range (issue #5), towards its limit e* (4.68) (measured 0.0044
    # at iteration 13, e* = 0.0030)
    assert em[0] > 1.0
    assert em[12] < 1e-3 * RANGE and r["error_max_before_disturbance"] == em[12]
    assert r["e_star_max"] < em[12] < 2.0 * r["e_star_max"]
    assert np.all(np.diff(em[2:13]) < 0.002)  # no relapse once converged
    # the ILO of this realization contracts y^e every batch (4.38)
    assert r["ilo_lifted_norm"] < 0.1
    # iteration 14: a step of 5 through 1/(5s+1) at t = 35 is rejected within the
    # iteration: at the points t ≥ 60 the error stays < 10 % of the disturbance
    assert r["disturbance_peak"] > 4.9
    assert r["disturbed_max_error_late_points"] < 0.1 * 5.0
    # iteration 16 (no disturbance) recovers below the disturbed iteration's error
    assert em[15] < em[13]
    assert (out / "ch4-example1" / "fig4_3_convergence.png").exists()


def test_example2(out):
    s = run_experiment("ch4-example2", out, quick=True)
    assert_thesis_rows_resolve("ch4-example2", s["results"])
    runs = s["results"]["runs"]
    e0, e1 = np.array(runs["R=0"]["error_max"]), np.array(runs["R=0.1"]["error_max"])
    # R = 0: the points converge (Theorem 4.3) below 1e-3 of the range
    assert e0[-1] < 1e-3 * RANGE and runs["R=0"]["e_star_max"] < 1e-12
    # R = 0.1: a new trajectory with an offset e* > 0 (Theorem 4.4), approached by the run
    assert runs["R=0.1"]["e_star_max"] > 0.01
    assert abs(e1[-1] - runs["R=0.1"]["e_star_max"]) < 0.2 * runs["R=0.1"]["e_star_max"]
    # and a smoother input (smaller ‖δu‖)
    assert runs["R=0.1"]["du_norm_last"] < 0.8 * runs["R=0"]["du_norm_last"]


def test_example3(out):
    s = run_experiment("ch4-example3", out, quick=True)
    assert_thesis_rows_resolve("ch4-example3", s["results"])
    r = s["results"]
    mpc, ilc = np.array(r["ilmpc"]["error_max"]), np.array(r["ilc"]["error_max"])
    # PTP ILMPC below PTP ILC at iteration 2 and in the disturbed iteration 5
    assert mpc[1] < ilc[1]
    assert mpc[4] < ilc[4]
    # the open-loop ILC cannot react to the disturbance: its error jumps in iteration 5
    assert ilc[4] > 3.0 * ilc[3]
    # the ILC then "learns" the disturbance that is no longer there (iteration 6)
    assert ilc[5] > ilc[3]
    tps = r["time_per_step_s"]
    assert tps["ilmpc_per_time_step"] > 0 and tps["ilc_per_iteration"] > 0


def test_example4(out):
    s = run_experiment("ch4-example4", out, quick=True)
    # the quick configuration runs fewer than 50 iterations and computes no bound
    assert_thesis_rows_resolve("ch4-example4", s["results"], absent=(
        "terminal yield, iteration 50 (mol)",
        "bound on the yield for any input with T_j ≥ 293.15 K (mol)"))
    r = s["results"]
    y = np.array(r["terminal_yield"])
    # the yield rises over the iterations to what (4.78)-(4.80) allow: within 0.5 mol of
    # the probe with Q_feed at its bound and T held at the reference
    assert np.all(np.diff(y) > -1e-3)
    assert abs(y[-1] - r["upper_bound_yield"]) < 0.5
    # the thesis's 42 mol is above that bound for the reactor as printed
    assert r["upper_bound_yield"] < 40.0
    # every iteration's yield stays below the bound for any input (yield_bound, 39.52 mol)
    assert np.all(y < r["yield_bound"]["bound_mol"]) and r["yield_bound"]["bound_mol"] < 42.0
    assert r["linearisation"]["minimal_order"] == 3
    assert r["ilo_lifted_norm"] < 0.05  # the thesis's ILO on (4.79) contracts y^e (4.38)


@pytest.fixture(scope="module")
def best_yield():
    """Open-loop optimum of V·C_C(100) over inputs within (4.80), T free (scipy L-BFGS-B
    through the diffrax reactor), and the constant-feed probe."""
    from jilmpc_experiments.ch4_example4 import best_constant_feed_yield, max_open_loop_yield

    return max_open_loop_yield(maxiter=200), best_constant_feed_yield()[0]


def test_example4_admissible_yield(best_yield):
    """Independent of the controller: no input within (4.80) (T ≤ 311.15 K soft) gives the
    printed reactor more than ≈ 38.3 mol (measured 38.298 from two starts), the probe
    (Q_feed = 1.5, T held at 308.15 K) is within 0.1 mol of it."""
    opt, probe = best_yield
    assert probe - 1e-3 <= opt["yield_mol"] < 38.5
    assert opt["yield_mol"] - probe < 0.1
    assert opt["T_max"] < 311.2
    assert min(opt["Q"][-20:]) > 1.49  # the feed sits at its bound: more feed, more yield


def test_example4_yield_bound_closed_form():
    """yield_bound is n_A0·κ^{κ/(1−κ)} at κ = (k₂₀/k₁₀)e^{−(E₂−E₁)/(R·293.15 K)} of the printed
    parameters, and the maximum over n_A of a direct numerical integration of the ratio ODE
    d n_C/d n_A = −1 + κ n_C/n_A (κ held at its T-extreme, scipy Radau at rtol 1e-11) agrees
    to 1e-8 relative (the integrator's tolerance, with margin)."""
    from scipy.integrate import solve_ivp

    from jilmpc_experiments.ch4_example4 import yield_bound

    b = yield_bound()
    kappa = 2.2391e17 / 5.0969e16 * np.exp(-(13450.0 - 12305.0) / 293.15)  # printed k_i0, E_i/R
    assert b["T_min"] == 293.15 and b["n_A0"] == 50.0  # jacket bound; C_A(0) V(0) = 1 · 50
    assert abs(b["kappa_min"] - kappa) < 1e-14 * kappa
    closed = 50.0 * kappa ** (kappa / (1.0 - kappa))
    assert abs(b["bound_mol"] - closed) < 1e-12 * closed
    sol = solve_ivp(lambda a, c: -1.0 + kappa * c / a, (50.0, 1e-6), [0.0], method="Radau",
                    rtol=1e-11, atol=1e-12, dense_output=True)
    a = np.linspace(50.0, 1e-3, 200001)
    c = sol.sol(a)[0]
    assert abs(c.max() - closed) < 1e-8 * closed
    # the maximiser of the closed form: n_A = n_A0 κ^{1/(1−κ)} (grid step 2.5e-4 mol)
    assert abs(a[c.argmax()] - 50.0 * kappa ** (1.0 / (1.0 - kappa))) < 1e-3
    assert 39.5 < closed < 39.55 < 42.0  # the issue's ≈ 39.5 mol; below the thesis's 42


def test_example4_yield_bound_vs_optimum(best_yield):
    """The open-loop optimum (≈ 38.30 mol, L-BFGS-B through diffrax) and the constant-feed
    probe respect the bound: no input can beat n_A0·κ_min^{κ_min/(1−κ_min)}."""
    from jilmpc_experiments.ch4_example4 import yield_bound

    opt, probe = best_yield
    b = yield_bound()["bound_mol"]
    assert probe <= opt["yield_mol"] + 1e-3 < b
    assert b - opt["yield_mol"] < 1.5  # the bound is not vacuous: within 1.5 mol of the optimum


@pytest.mark.xfail(reason="thesis: yield 42.000 mol at iteration 50; the reactor (4.78) with the "
                          "printed parameters and (4.80) cannot exceed ≈ 38.3 mol (open-loop "
                          "optimum, see report), and no input whatsoever can exceed "
                          "n_A0·κ^{κ/(1−κ)} ≈ 39.52 mol: d n_C/d n_A = −1 + κ(T) n_C/n_A with "
                          "κ = k₂/k₁ ≥ κ(293.15 K), T ≥ 293.15 K (yield_bound)", strict=True)
def test_example4_thesis_yield(best_yield):
    assert best_yield[0]["yield_mol"] > 42.0 - 0.01
