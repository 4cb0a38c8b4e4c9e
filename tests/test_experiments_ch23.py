"""Smoke tests of the Ch. 2–3 experiments (quick configs) with the thesis's claims as numbers."""

import numpy as np
import pytest

from jilmpc_experiments import run_experiment

from helpers import assert_thesis_rows_resolve


def run_with_figures(name, out, n_figures):
    """The quick configuration with its figures: the results, after checking the files."""
    s = run_experiment(name, out, quick=True, figures=True)
    assert_thesis_rows_resolve(name, s["results"])
    assert len(s["figures"]) == n_figures
    assert all((out / name / f).is_file() for f in s["figures"])
    return s["results"]


@pytest.fixture(scope="module")
def case1(tmp_path_factory):
    return run_with_figures("ch2-case1", tmp_path_factory.mktemp("c1"), 7)


def test_case1_learning_and_disturbance(case1):
    en = np.asarray(case1["error_norm"]["unconstrained"])
    # error norm falls batch over batch while nothing new disturbs (batches 1..10)
    assert np.all(np.diff(en[:10]) < 0)
    assert en[9] < 0.2 * en[0]
    # d² in batch 11: rejected within the batch (much smaller rise than open-loop Q-ILC) ...
    db = case1["disturbance_batch"]
    assert db["ilmpc_increase"] < 0.5 * db["qilc_increase"]
    assert db["ilmpc_norm"] < db["qilc_norm"]
    # ... and its effect decays in the following batch
    assert en[11] < en[10]


def test_case1_constraints(case1):
    c = case1["constrained"]
    assert c["qp_status_max"] == 0
    assert np.max(c["u_max"]) <= 1.5 + 1e-6
    y_max, slack = np.asarray(c["y_max"]), np.asarray(c["slack_max"])
    # y ≤ 1.05 up to the reported slack in every batch without a new (unmeasured) disturbance
    for k in range(len(y_max)):
        if k != 10:
            assert y_max[k] <= 1.05 + slack[k] + 1e-6
    assert np.asarray(case1["error_norm"]["constrained"])[9] < np.asarray(case1["error_norm"]["constrained"])[0]


def test_case2_constraints_and_rejection(tmp_path):
    res = run_with_figures("ch2-case2", tmp_path, 3)
    assert np.max(res["u_abs_max"]) <= 15 + 1e-6
    assert np.max(res["du_abs_max"]) <= 5 + 1e-6
    assert res["qp_status_max"] == 0
    en = np.asarray(res["error_norm"]["ilmpc"])
    assert np.all(np.diff(en[:10]) < 0)
    db = res["disturbance_batch"]
    assert db["ilmpc_increase"] < 0.1 * db["qilc_increase"]
    assert en[12] < en[10]  # gone two batches later


def test_ch3_example(tmp_path):
    res = run_with_figures("ch3-example", tmp_path, 6)
    en = np.asarray(res["disturbance_run"]["error_norm"])
    assert np.all(np.diff(en[:6]) < 0)
    assert en[7] < en[6]  # the batch-7 disturbance's effect decays in batch 8
    runs = res["R_runs"]
    # nonzero R leaves a nonzero converged error equal to e* (3.26)
    for name in ("R=0.1", "R=0.01"):
        assert runs[name]["estar_norm"] > 0.1
        assert runs[name]["final_vs_estar_max"] < 1e-3 * runs[name]["estar_norm"]  # 12 batches
    # bigger R, bigger e* (3.29); R = 0: e* = 0 (Theorem 3.2) and the error keeps falling below it
    assert runs["R=0.1"]["estar_norm"] > runs["R=0.01"]["estar_norm"] > runs["R=0.0"]["estar_norm"]
    assert runs["R=0.0"]["estar_norm"] < 1e-9
    assert runs["R=0.0"]["final_error_norm"] < runs["R=0.01"]["final_error_norm"]


def test_case3_reactor(tmp_path):
    res = run_with_figures("ch2-case3", tmp_path, 4)
    en = np.asarray(res["error_norm"]["ilmpc"])
    assert np.all(np.diff(en[:7]) < 0)  # batches 1..7: learning
    assert en[7] > en[6]  # the repetitive disturbance appears in batch 8 ...
    assert np.all(np.diff(en[7:13]) < 0)  # ... and is learned away (batches 8..13)
    nb = res["nonrepetitive_batch"]
    assert nb["ilmpc_increase"] < 0.2 * nb["qilc_increase"]  # rejected within batch 14
    assert en[15] < en[14] < en[13]  # carried over to 15 (learning), decaying
    num, den = res["model"]["num"], res["model"]["den"]
    np.testing.assert_allclose(num, [0.0436, 0.0425], atol=3e-3)  # (2.74)
    assert abs(den[1] + 0.9153) < 0.05
