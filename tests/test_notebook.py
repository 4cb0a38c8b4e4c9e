"""The example notebooks execute end to end (nbclient), each at a small size set through its
environment variables; a number each prints is checked against a jl.simulate run made here.

The kernel uses this run's XLA disk cache (root conftest.py): a program the notebook and
the test both compile (quickstart's first jl.simulate) is compiled once."""

import re
from pathlib import Path

import jax
import jax.numpy as jnp
import nbclient
import nbformat
import numpy as np

import jilmpc as jl

from helpers import compilation_cache_env

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
NOTEBOOK = EXAMPLES / "quickstart.ipynb"
SMALL = {"JILMPC_NB_N": "40", "JILMPC_NB_BATCHES": "3", "JILMPC_NB_REALISATIONS": "4",
         "JILMPC_NB_STEPS": "2"}
OWN_PLANT_REALISATIONS = 4


def _kernel_env(monkeypatch, sizes):
    """The notebook's sizes, CPU, no display, and this run's XLA disk cache for the kernel."""
    env = {**sizes, "MPLBACKEND": "Agg", "JAX_PLATFORMS": "cpu", **compilation_cache_env()}
    for k, v in env.items():
        monkeypatch.setenv(k, v)


def _execute(path: Path):
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(path.parent)}})
    client.execute()
    outputs = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                      for o in c.get("outputs", []))
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    return outputs, errors


def test_quickstart_notebook_runs(monkeypatch):
    # At the small size the notebook prints the error norms of its first jl.simulate run
    # (4 decimals); the same plant and ILMPC, built here at N = 40 and 3 batches, must give
    # them to that rounding (atol 5e-5 + 1e-12).
    _kernel_env(monkeypatch, SMALL)
    outputs, errors = _execute(NOTEBOOK)
    assert not errors
    assert "(4, 3)" in outputs  # the sweep's (realisations, batches)
    assert "W: 0.1 ->" in outputs
    m = re.search(r"error norms per batch: \[([^\]]*)\]", outputs)
    assert m is not None, outputs
    printed = np.array([float(v) for v in m.group(1).split()])
    N, K, dt = 40, 3, 0.25
    plant = jl.LinearPlant(([0.8], [15.0, 8.0, 1.0], dt), N=N, disturbances=(
        jl.Disturbance(1.0, through=([0.2], [2.0, 1.0])),
        jl.Disturbance(1.0, at=N // 4, through=([0.2], [3.0, 1.0]), batches=11),
    ), noise=jl.Noise(Qx=1e-6, Rn=1e-4))
    r = 1.0 - np.exp(-np.arange(1, N + 1) * dt / 8.0)
    ctrl = jl.ILMPC(jl.tf2ss([1.2], [12.0, 8.0, 1.0], dt), reference=r[:, None], p=N // 2, m=10,
                    Q=1.0, W=0.1, noise=jl.Noise(Qx=0.1, Qu=1e-4, Rn=1e-4))
    rec = jl.simulate(plant, ctrl, K, jax.random.key(0))
    assert printed.shape == (K,)
    np.testing.assert_allclose(printed, np.asarray(rec.error_norm), rtol=0, atol=5e-5 + 1e-12)


def _tanks(s, h, q, p):
    out1 = p["a1"] * jnp.sqrt(jnp.maximum(h[0], 0.0))
    out2 = p["a2"] * jnp.sqrt(jnp.maximum(h[1], 0.0))
    return jnp.stack([(q[0] - out1) / p["A1"], (out1 - out2) / p["A2"]])


def test_own_plant_notebook_runs_and_matches_simulate(monkeypatch):
    # The notebook prints ILMPC's error norm in the last batch of realisation 0 of its
    # sweep (key 1; 4 realisations here, 64 by default). The same plant and ILMPC, built
    # here, under one jl.simulate with that realisation's key must give the same number
    # (the sweep is a vmap of simulate: equal to rounding).
    _kernel_env(monkeypatch, {"JILMPC_NB_REALISATIONS": str(OWN_PLANT_REALISATIONS)})
    outputs, errors = _execute(EXAMPLES / "own_plant.ipynb")
    assert not errors
    for name in ("ILMPC", "Q-ILC", "PTP ILMPC"):
        assert re.search(rf"^{re.escape(name)} +mean error norm per batch", outputs, re.M)
    m = re.search(r"ILMPC, realisation 0, batch (\d+): (\S+)", outputs)
    assert m is not None, outputs
    K, printed = int(m.group(1)), float(m.group(2))
    N, dt, q_s = 40, 0.5, 0.4
    params = dict(a1=0.5, a2=0.4, A1=1.0, A2=1.5)
    h_s = jnp.array([(q_s / 0.5) ** 2, (q_s / 0.4) ** 2])
    plant = jl.ODEPlant(_tanks, h_s, N=N, dt=dt, params=params, output=lambda h: h[1:],
                        u_offset=q_s, y_offset=h_s[1], noise=jl.Noise(Qx=1e-6, Rn=1e-4),
                        rtol=1e-6, atol=1e-6)
    r = 0.5 * (1.0 - np.exp(-np.arange(1, N + 1) * dt / 4.0))[:, None] ** 2
    ctrl = jl.ILMPC(jl.linear_model(plant, h_s, [q_s]), reference=r, p=20, m=5, Q=1.0, W=0.1,
                    u_bounds=(-q_s, 1.0 - q_s), noise=jl.Noise(Qx=1e-3, Qu=1e-4, Rn=1e-4))
    key0 = jax.random.split(jax.random.key(1), OWN_PLANT_REALISATIONS)[0]
    rec = jl.simulate(plant, ctrl, K, key0)
    assert K == 8
    np.testing.assert_allclose(printed, float(rec.error_norm[-1]), rtol=1e-9)
