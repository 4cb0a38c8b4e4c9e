"""The jilmpc command: list, run (with --set/--batches/--svg/--help), reproduce and its report."""

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

import jilmpc_experiments
from jilmpc import cli, plotting
from jilmpc_experiments import fmt_value, registry, thesis_rows

FAKE = "zz-test-fake"
BROKEN = "zz-test-broken"
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def fake():
    def run(n_batches, gain, label, seed):
        norms = [float(np.exp(-gain * k)) for k in range(n_batches)]
        return {"error_norm": norms, "stats": {"final": norms[-1]}, "label": label, "seed": seed,
                "_norms": np.asarray(norms)}

    def figures(res, cfg):
        assert isinstance(res["_norms"], np.ndarray) and cfg["seed"] == res["seed"]
        return {"norms": plotting.error_norms(res["_norms"])}

    def broken(x):
        raise RuntimeError("deliberate failure\nsecond line")

    registry.register(
        FAKE, description="fake experiment for the CLI tests",
        params={"n_batches": 5, "gain": 0.5, "label": "a", "seed": 0},
        quick={"n_batches": 3}, help={"gain": "decay rate per batch"},
        thesis=(registry.ThesisValue("final norm", "0.1353", "stats.final", "e^{-0.5·4}"),
                registry.ThesisValue("absent", "1.0", "stats.nope", "missing key")),
        assumptions=("a fake assumption",), run=run, figures=figures,
    )
    registry.register(BROKEN, description="always fails", params={"x": 1}, run=broken)
    yield
    registry.REGISTRY.pop(FAKE, None)
    registry.REGISTRY.pop(BROKEN, None)


def test_list_subprocess():
    res = subprocess.run([sys.executable, "-m", "jilmpc.cli", "list"], capture_output=True,
                         text=True, timeout=300, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert res.returncode == 0, res.stderr
    for name in registry.REGISTRY:
        if name not in (FAKE, BROKEN):
            assert name in res.stdout


def test_run_with_overrides_batches_and_svg(fake, tmp_path, capsys):
    rc = cli.main(["run", FAKE, "--out", str(tmp_path), "--set", "gain=0.25", "--batches", "4",
                   "--set", "label=b c", "--svg"])
    assert rc == 0
    summary = json.loads((tmp_path / FAKE / "summary.json").read_text())
    assert summary["schema_version"] == registry.SCHEMA_VERSION
    assert summary["config"] == {"n_batches": 4, "gain": 0.25, "label": "b c", "seed": 0}
    assert "jax" in summary["versions"]
    np.testing.assert_allclose(summary["results"]["error_norm"], np.exp(-0.25 * np.arange(4)))
    assert (tmp_path / FAKE / "norms.png").exists() and (tmp_path / FAKE / "norms.svg").exists()
    assert summary["figures"] == ["norms.png", "norms.svg"] and summary["seed"] == 0
    assert "_norms" not in summary["results"]  # figure-only entries stay out of the summary
    out = capsys.readouterr().out
    assert "final norm" in out and "thesis" in out


def test_run_quick_and_help(fake, tmp_path, capsys):
    assert cli.main(["run", FAKE, "--quick", "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / FAKE / "summary.json").read_text())["config"]["n_batches"] == 3
    assert not (tmp_path / FAKE / "norms.svg").exists()
    assert not (tmp_path / FAKE / "norms.png").exists()  # quick: no figures unless asked
    assert cli.main(["run", FAKE, "--quick", "--figures", "--out", str(tmp_path)]) == 0
    assert (tmp_path / FAKE / "norms.png").exists() and not (tmp_path / FAKE / "norms.svg").exists()
    capsys.readouterr()
    assert cli.main(["run", FAKE, "--help"]) == 0
    out = capsys.readouterr().out
    for token in ("n_batches", "default 5", "[quick: 3]", "gain", "default 0.5",
                  "decay rate per batch", "a fake assumption"):
        assert token in out
    assert cli.main(["run", "--help"]) == 0


@pytest.mark.parametrize(
    "argv, message",
    [
        (["run", "no-such-experiment"], "unknown experiment 'no-such-experiment'"),
        (["run", FAKE, "--set", "nope=1"], "unknown parameter 'nope'"),
        (["run", FAKE, "--set", "gain=fast"], "not a valid float"),
        (["run", FAKE, "--set", "n_batches=2.5"], "not a valid int"),
        (["run", FAKE, "--set", "gain"], "--set expects key=value"),
        (["run", FAKE, "--batches", "0"], "--batches must be a positive integer"),
        (["run", BROKEN, "--batches", "3"], "--batches is not supported"),
        (["reproduce", "--only", "nothing-here"], "unknown experiment 'nothing-here'"),
    ],
)
def test_bad_input_exits_nonzero_with_one_line(fake, tmp_path, capsys, argv, message):
    rc = cli.main(argv + (["--out", str(tmp_path)] if argv[0] == "run" else []))
    assert rc == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert message in err
    assert not (tmp_path / FAKE).exists()  # nothing ran


def test_unknown_name_subprocess_has_no_traceback():
    res = subprocess.run([sys.executable, "-m", "jilmpc.cli", "run", "no-such-experiment"],
                         capture_output=True, text=True, timeout=300,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and "Traceback" not in res.stderr
    assert "valid:" in res.stderr


def test_reproduce_writes_report(fake, tmp_path, capsys):
    rc = cli.main(["reproduce", "--quick", "--figures", "--only", FAKE, BROKEN, "--out",
                   str(tmp_path), "--no-progress"])
    assert rc == 1  # BROKEN failed, but the report is still written
    md = (tmp_path / "report.md").read_text()
    page = (tmp_path / "report.html").read_text()
    assert "| quantity | thesis | jilmpc | note |" in md
    assert f"| final norm | 0.1353 | {np.exp(-0.5 * 2):.4f} | e^{{-0.5·4}} |" in md
    assert "| absent | 1.0 | — (missing) | missing key |" in md
    assert "a fake assumption" in md and f"]({FAKE}/norms.png)" in md
    assert "FAILED" in md and "deliberate failure" in md and "second line" not in md
    assert "data:image/png;base64," in page and "<td>0.1353</td>" in page
    assert (tmp_path / BROKEN / "error.txt").read_text().count("Traceback") == 1
    assert cli.main(["reproduce", "--quick", "--only", FAKE, "--out", str(tmp_path / "b"),
                     "--no-progress"]) == 0
    # a quick reproduction writes no figures, and its report embeds none (not stale ones)
    assert not (tmp_path / "b" / FAKE / "norms.png").exists()
    assert "data:image/png" not in (tmp_path / "b" / "report.html").read_text()


def test_value_formatting():
    assert fmt_value(0.574512, "0.5745") == "0.5745"
    assert fmt_value(42.0004, "42.000") == "42.000"
    assert fmt_value(311.87, "311.9") == "311.9"
    assert fmt_value(3, "3") == "3"
    assert fmt_value(1.23456e-6, "0.001") == "1.2346e-06"
    assert fmt_value([1.0, 2.0], "0.5") == "[1.0, 2.0]"
    assert fmt_value(None, "1") == "— (missing)"


def test_every_registered_thesis_number_gets_a_row():
    for exp in registry.REGISTRY.values():
        assert len(thesis_rows(exp, {})) == len(exp.thesis)


def test_figures_and_svg_are_switches_not_parameters(fake, tmp_path):
    with pytest.raises(ValueError, match="run_experiment's figures=/svg= switches"):
        registry.run_experiment(FAKE, tmp_path, {"figures": True})
    with pytest.raises(ValueError, match="switches, not parameters"):
        registry.register("zz-test-reserved", description="", params={"figures": True},
                          run=lambda figures: {})
    assert "zz-test-reserved" not in registry.REGISTRY


def test_every_package_folder_is_installed():
    """pyproject's explicit package list (needed for the jilmpc_experiments mapping) names
    every folder of Python files under jilmpc/, and maps experiments/ to jilmpc_experiments."""
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert tool["package-dir"] == {"jilmpc_experiments": "experiments"}
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "jilmpc").rglob("*.py")}
    assert set(tool["packages"]) == found | {"jilmpc_experiments"}


def test_every_experiment_module_is_imported():
    """jilmpc_experiments/__init__ imports each experiment module (each registers one)."""
    mods = {p.stem for p in (ROOT / "experiments").glob("*.py")
            if not p.stem.startswith("_") and p.stem != "registry"}
    assert {m for m in mods if not hasattr(jilmpc_experiments, m)} == set()
    assert len(registry.REGISTRY) >= len(mods)
