"""Smoke test of experiment ch1-example-1-1 (Example 1.1): numbers of (1.24) and the claims."""

import json

import numpy as np

from jilmpc_experiments import REGISTRY, run_experiment
from jilmpc_experiments import ch1_example_1_1 as ch1

from helpers import assert_thesis_rows_resolve, lifted_np


def test_example_1_1_quick(tmp_path):
    summary = run_experiment("ch1-example-1-1", tmp_path, quick=True, figures=True)
    res = summary["results"]
    assert assert_thesis_rows_resolve("ch1-example-1-1", res) == 3
    # (1.24), printed to 4 decimals in the thesis
    assert res["norms_printed"] == {"model1": "0.5745", "model2": "0.9977", "model3": "2.7664"}
    for row in REGISTRY["ch1-example-1-1"].thesis:
        key = row.key.split(".")[1]
        assert f"{res['norms'][key]:.4f}" == row.thesis
    # lifted step-response matrices would not reproduce the third value: 2.5090 is pinned
    # from the code's own output (the thesis prints no such number); numpy backs it and the
    # three norms (1.24), ‖I − G_m⁺ G_p‖₂ and ‖I − (G_m I_L)⁺ G_p I_L‖₂ with loop-built
    # lifted matrices (rtol 1e-10: two SVDs of the same matrices)
    assert f"{res['step_response_variant_norms']['model3']:.4f}" == "2.5090"
    N = summary["config"]["N"]
    Gp = lifted_np(ch1.plant(), N)[0]
    IL = np.tril(np.ones((N, N)))
    for name, model in ch1.models().items():
        Gm = lifted_np(model, N)[0]
        n2 = np.linalg.norm(np.eye(N) - np.linalg.pinv(Gm) @ Gp, 2)
        ns = np.linalg.norm(np.eye(N) - np.linalg.pinv(Gm @ IL) @ Gp @ IL, 2)
        np.testing.assert_allclose(res["norms"][name], n2, rtol=1e-10)
        np.testing.assert_allclose(res["step_response_variant_norms"][name], ns, rtol=1e-10)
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
