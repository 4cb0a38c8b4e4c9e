"""Smoke test of experiment ch1-example-1-1 (Example 1.1): numbers of (1.24) and the claims."""

import json

import numpy as np

from jilmpc_experiments import REGISTRY, run_experiment


def test_example_1_1_quick(tmp_path):
    summary = run_experiment("ch1-example-1-1", tmp_path, quick=True, figures=True)
    res = summary["results"]
    # (1.24), printed to 4 decimals in the thesis
    assert res["norms_printed"] == {"model1": "0.5745", "model2": "0.9977", "model3": "2.7664"}
    for row in REGISTRY["ch1-example-1-1"].thesis:
        key = row.key.split(".")[1]
        assert f"{res['norms'][key]:.4f}" == row.thesis
    # lifted step-response matrices would not reproduce the third value
    assert f"{res['step_response_variant_norms']['model3']:.4f}" == "2.5090"
    K = summary["config"]["n_batches"]
    err = {k: np.asarray(v) for k, v in res["error_norms"].items()}
    assert all(v.shape == (K,) for v in err.values())
    # models 1 and 2 converge (monotonically), model 3 diverges
    for name in ("model1", "model2"):
        assert np.all(np.diff(err[name]) < 0), name
        assert err[name][-1] < 1e-2 * err[name][0], name
    assert err["model1"][-1] < 1e-4 * err["model1"][0]
    assert err["model3"][-1] > 1e2 * err["model3"][0]
    assert res["converges"] == {"model1": True, "model2": True, "model3": False}
    assert res["diverges"] == {"model1": False, "model2": False, "model3": True}
    # first batch u = 0: ‖e_1‖ = ‖r‖ for the sine reference (N/2 · 1 = 50 → √50)
    np.testing.assert_allclose(err["model1"][0], np.sqrt(50.0), rtol=1e-12)
    saved = json.loads((tmp_path / "ch1-example-1-1" / "summary.json").read_text())
    assert saved["results"]["norms_printed"]["model3"] == "2.7664"
    assert len(summary["figures"]) == 6
    assert all((tmp_path / "ch1-example-1-1" / p.split("/")[-1]).exists() for p in summary["figures"])
