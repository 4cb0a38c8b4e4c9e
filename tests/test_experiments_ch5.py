"""Smoke tests of the Chapter 5 experiments (quick configs) and the thesis's claims.

Quick configs: Example 1 with N = 200 (t = 0..200) and 12 batches, Example 2 with
N = 500 and 7 reported batches, both over 32 noise realisations (vmap). The
claims checked: both Kalman approaches end within 10 % above the noise floor
(5.60); the time-domain approach gets there in fewer batches; the deterministic
law stays above both (it sits near √2 × floor: it re-injects the last batch's
noise); Q-ILC converges worse as R grows (Fig. 5.8). Both run by default: ~40 s
(Example 1) and ~90 s (Example 2) wall on the shared, loaded 2-core machine, 25 s
and 45 s of CPU. Example 2 runs in a subprocess with a timeout: it is the
configuration that used to hang in XLA's CPU runtime (see jl.after), so a
regression fails here instead of stalling the suite.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jilmpc import analysis
from jilmpc.systems import c2d, van_loan
from jilmpc_experiments import run_experiment
from jilmpc_experiments.ch5_example1 import A1, C1, GAMMA1
from jilmpc_experiments.ch5_example2 import DT, QC, RV, reactor_continuous

from helpers import assert_thesis_rows_resolve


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
    return run_experiment("ch5-example1", tmp_path_factory.mktemp("ch5"), quick=True, figures=True)


def test_example1_quick_claims(ex1):
    r = ex1["results"]
    assert_thesis_rows_resolve("ch5-example1", r)
    assert r["n_real"] >= 32
    _check_claims(r, 12)
    assert r["qilc_final"]["10.0"] > r["qilc_final"]["0.0"]
    assert len(ex1["figures"]) == 5


def test_example2_quick_claims(tmp_path):
    cmd = [sys.executable, "-c", "import sys; from jilmpc.cli import main; sys.exit(main(sys.argv[1:]))",
           "run", "ch5-example2", "--quick", "--figures", "--out", str(tmp_path)]
    # ~45 s of CPU; it used to hang ~3 runs in 5 (batched LAPACK calls deadlocking XLA's pool)
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=Path(__file__).parents[1])
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads((tmp_path / "ch5-example2" / "summary.json").read_text())
    r = s["results"]
    assert_thesis_rows_resolve("ch5-example2", r)
    assert r["n_real"] >= 32
    assert abs(r["noise_floor"] - 7.57) < 0.01
    _check_claims(r, 7)
    assert len(s["figures"]) == 4
