"""The benchmark's NumPy + daqp reference loop (benchmarks/numpy_daqp_reference.py) is the
same controller as jl.simulate: trajectories agree for the same keys.

The reference is written another way (a Python loop over batches and time, NumPy
Kalman update, daqp's dual active set on the explicit-slack QP), so agreement checks
the loop the speed benchmark compares against, not the benchmark's speed (never
asserted).
"""

import importlib
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import jilmpc as jl

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
cases = importlib.import_module("sweep")
daqp_reference = importlib.import_module("numpy_daqp_reference")


@pytest.mark.parametrize("case", ["ch2_case2", "ch4_example1"])
def test_daqp_reference_matches_simulate(case):
    """2 batches, key 0. Both sides solve each QP exactly (jl.qp to its 1e-12 KKT
    acceptance, daqp an active-set solution at primal tolerance 1e-10), so inputs agree to
    1e-8 and outputs to 1e-9 (measured: 6e-13 / 1e-14 on ch2-case2, 9e-12 / 1e-13 on
    ch4-example1), far below the inputs' size (max |u| 6.3 and 20)."""
    plant, ctrl, _ = getattr(cases, case)()
    key = jax.random.key(0)
    rec = jl.simulate(plant, ctrl, 2, key)
    ref = daqp_reference.DaqpReference(ctrl)
    out = ref.run(plant, 2, key)
    assert out["u"].shape == np.asarray(rec.u).shape
    np.testing.assert_allclose(out["u"], np.asarray(rec.u), rtol=0, atol=1e-8)
    np.testing.assert_allclose(out["y"], np.asarray(rec.y), rtol=0, atol=1e-9)
    # every step solved one QP; daqp's own time is part of the wall time around it
    assert ref.n_qp == 2 * ctrl.N
    assert 0.0 < ref.solve_time <= ref.qp_wall


def test_sweep_benchmark_never_replaces_a_saved_result_unasked(tmp_path, monkeypatch):
    """benchmarks/sweep.py stops before running anything when its results file exists and
    neither --force nor --append is given (no terminal to ask at: pytest's stdin)."""
    saved = tmp_path / "results_sweep.txt"
    saved.write_text("earlier results\n")
    monkeypatch.setattr(sys.stdin, "isatty", lambda: False, raising=False)
    with pytest.raises(SystemExit, match="--force"):
        cases.main(["--out", str(saved), "--only", "ch2-case2"])
    assert saved.read_text() == "earlier results\n"
