"""examples/quickstart.ipynb executes end to end (nbclient), at a small size."""

import os
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK = Path(__file__).resolve().parent.parent / "examples" / "quickstart.ipynb"
SMALL = {"JILMPC_NB_N": "40", "JILMPC_NB_BATCHES": "3", "JILMPC_NB_REALISATIONS": "4",
         "JILMPC_NB_STEPS": "2", "MPLBACKEND": "Agg", "JAX_PLATFORMS": "cpu"}


def test_quickstart_notebook_runs(monkeypatch):
    for k, v in SMALL.items():
        monkeypatch.setenv(k, v)
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOK.parent)}})
    client.execute()
    outputs = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                      for o in c.get("outputs", []))
    assert "error norms per batch" in outputs
    assert "(4, 3)" in outputs  # the sweep's (realisations, batches)
    assert "W: 0.1 ->" in outputs
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    assert os.environ["JILMPC_NB_N"] == "40"
