"""Smoke tests of the Chapter 5 experiments (quick configs) and the thesis's claims.

Quick configs: Example 1 with N = 200 (t = 0..200) and 12 batches, Example 2 with
N = 500 and 7 reported batches, both over 32 noise realisations (vmap). The
claims checked: both Kalman approaches end within 10 % above the noise floor
(5.60); the time-domain approach gets there in fewer batches; the deterministic
law stays above both (it sits near √2 × floor: it re-injects the last batch's
noise); Q-ILC converges worse as R grows (Fig. 5.8). The two quick runs are
marked slow (together ~6 min on the shared 2-core machine); the noise-floor test
runs by default.
"""

import numpy as np
import pytest

from experiments import run_experiment
from experiments.ch5_example1 import A1, C1, GAMMA1
from experiments.ch5_example2 import DT, QC, RV, reactor_continuous, van_loan
from jilmpc import analysis
from jilmpc.systems import c2d


def test_noise_floors_against_thesis():
    nf1 = float(analysis.noise_floor(A1, C1, GAMMA1, 0.01, 1.5, 500))
    assert abs(nf1 - 27.49) / 27.49 < 0.005          # 27.41 (0.3 % below the printed 27.49)
    Ac, Bc, Cc = reactor_continuous()
    sysd = c2d(Ac, Bc, Cc, DT)
    nf2 = float(analysis.noise_floor(np.asarray(sysd.A), np.asarray(sysd.C), np.eye(2),
                                     van_loan(Ac, QC, DT), RV, 500))
    assert abs(nf2 - 7.57) < 0.01                     # 7.570


def _check_claims(r, n_batches):
    for ap in ("deterministic", "batch", "time"):
        assert len(r[ap]["mean_error_norm"]) == n_batches
        assert np.all(np.isfinite(r[ap]["mean_error_norm"]))
    floor = r["noise_floor"]
    assert r["batch"]["final_over_floor"] <= 1.10
    assert r["time"]["final_over_floor"] <= 1.10
    assert r["time"]["batches_to_floor_10pct"] < (r["batch"]["batches_to_floor_10pct"] or 10**9)
    assert r["deterministic"]["final_mean"] > max(r["batch"]["final_mean"], r["time"]["final_mean"])
    assert r["deterministic"]["final_mean"] > 1.25 * floor
    assert all(r["claims"].values()), r["claims"]


@pytest.fixture(scope="module")
def ex1(tmp_path_factory):
    return run_experiment("ch5-example1", tmp_path_factory.mktemp("ch5"), quick=True)


@pytest.mark.slow  # ~130 s here under load (32 realisations × 3 approaches + Q-ILC sweep)
def test_example1_quick_claims(ex1):
    r = ex1["results"]
    assert r["n_real"] >= 32
    _check_claims(r, 12)
    assert r["qilc_final"]["10.0"] > r["qilc_final"]["0.0"]
    assert len(r["figures"]) == 5


@pytest.mark.slow  # ~240 s here under load (N = 500, p_ili = 300, 32 realisations)
def test_example2_quick_claims(tmp_path):
    s = run_experiment("ch5-example2", tmp_path, quick=True)
    r = s["results"]
    assert r["n_real"] >= 32
    assert abs(r["noise_floor"] - 7.57) < 0.01
    _check_claims(r, 7)
    assert len(r["figures"]) == 4
