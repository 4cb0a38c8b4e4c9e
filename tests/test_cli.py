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
from jilmpc import Record, cli, plotting
from jilmpc.status import NONFINITE, PRIMAL_INFEASIBLE
from jilmpc_experiments import fmt_value, registry, thesis_rows

FAKE = "zz-test-fake"
BROKEN = "zz-test-broken"
FAILING = "zz-test-failing-steps"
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
        constraints={"n_batches": (registry.positive_int, registry.at_most(50)),
                     "gain": registry.positive, "label": registry.one_of("a", "b c"),
                     "seed": (registry.nonneg_int, registry.at_most("n_batches"))},
    )
    registry.register(BROKEN, description="always fails", params={"x": 1}, run=broken)
    yield
    registry.REGISTRY.pop(FAKE, None)
    registry.REGISTRY.pop(BROKEN, None)


def _record(status) -> Record:
    """A Record of K = 3 batches, N = 4 steps, with the given (3, 4) status codes."""
    K, N = 3, 4
    z = np.zeros
    return Record(y=z((K, N + 1, 1)), y_meas=z((K, N + 1, 1)), u=z((K, N, 1)), du=z((K, N, 1)),
                  e=z((K, N, 1)), slack=z((K, N)), status=np.asarray(status, np.int32),
                  iterations=z((K, N), np.int32), error_norm=z(K), error_max=z(K),
                  reference=z((K, N, 1)))


@pytest.fixture
def failing():
    """An experiment whose results hold one clean record and one with three unsolved steps:
    PRIMAL_INFEASIBLE at batch 2, t = 1 first, then NONFINITE twice in batch 3."""
    bad = np.zeros((3, 4), int)
    bad[1, 1] = PRIMAL_INFEASIBLE
    bad[2, 2:] = NONFINITE
    registry.register(FAILING, description="closed loop with unsolved steps",
                      params={"n_batches": 3}, constraints={"n_batches": registry.positive_int},
                      run=lambda n_batches: {"score": 1.0,
                                             "_records": {"clean": _record(np.zeros((3, 4))),
                                                          "bad": _record(bad)}})
    yield
    registry.REGISTRY.pop(FAILING, None)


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


@pytest.mark.parametrize(
    "sets, message",
    [
        (["n_batches=0"], "n_batches=0: must be a positive integer"),
        (["n_batches=51"], "n_batches=51: must be ≤ 50"),
        (["gain=nan"], "gain=nan: must be a finite number > 0"),
        (["gain=-1"], "gain=-1.0: must be a finite number > 0"),
        (["gain=inf"], "gain=inf: must be a finite number > 0"),
        (["label=zz"], "label='zz': must be one of 'a', 'b c'"),
        (["seed=4", "n_batches=3"], "seed=4: must be ≤ n_batches = 3"),   # across parameters
    ],
)
def test_constraint_violations_exit_2_naming_the_parameter(fake, tmp_path, capsys, sets, message):
    argv = ["run", FAKE, "--out", str(tmp_path / "out")]
    for item in sets:
        argv += ["--set", item]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith(f"jilmpc: error: {FAKE}: ") and message in err, err
    assert list(tmp_path.iterdir()) == []  # no output folder


def test_bad_output_paths_exit_2_before_any_work(fake, tmp_path, capsys):
    afile = tmp_path / "a-file"
    afile.write_text("x")
    for out, message in [("/dev/null/x", "'/dev/null' is not a directory"),
                         (str(afile), "exists and is not a directory"),
                         (str(afile / "sub" / "dir"), "is not a directory")]:
        for argv in (["run", FAKE, "--out", out], ["reproduce", "--only", FAKE, "--out", out,
                                                   "--no-progress"]):
            assert cli.main(argv) == 2, argv
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and err.startswith("jilmpc: error: --out: "), err
            assert message in err and out in err, err
    (tmp_path / FAKE).write_text("in the way")   # OUT/NAME is a file
    assert cli.main(["run", FAKE, "--out", str(tmp_path)]) == 2
    assert "exists and is not a directory" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file", FAKE]   # nothing created


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0,
                    reason="root may write to any folder, whatever its mode")
def test_unwritable_output_folder_exits_2(fake, tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    try:
        assert cli.main(["run", FAKE, "--out", str(locked / "out")]) == 2
        assert "is not writable" in capsys.readouterr().err
        assert list(locked.iterdir()) == []
    finally:
        locked.chmod(0o700)


@pytest.mark.parametrize(
    "name, sets, message",
    [
        ("ch2-case1", ["n_batches=0"], "n_batches=0: must be a positive integer"),
        ("ch2-case1", ["W=nan"], "W=nan: must be a finite number ≥ 0"),
        ("ch2-case1", ["p=1000"], "p=1000: must be ≤ 160"),
        ("ch2-case1", ["m=90"], "m=90: must be ≤ p = 80"),
        ("ch4-example4", ["model=other"], "model='other': must be one of 'thesis', 'linearised'"),
        ("ch5-example1", ["p_ili=300", "N=200"], "p_ili=300: must be ≤ N = 200"),
        ("ch3-example", ["N=50"], "N=50: must be ≥ 80"),
    ],
)
def test_thesis_experiments_reject_bad_values_before_work(tmp_path, capsys, name, sets, message):
    """The issue's cases on the registered experiments: each is refused by its constraints
    (in-process, so nothing runs: a run would take seconds to minutes)."""
    argv = ["run", name, "--out", str(tmp_path)]
    for item in sets:
        argv += ["--set", item]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and name in err, err
    assert list(tmp_path.iterdir()) == []


def test_every_parameter_of_every_experiment_is_constrained():
    """A new parameter needs its check; register() already refuses defaults (and quick
    configurations) that fail their own checks."""
    for exp in registry.REGISTRY.values():
        if not exp.name.startswith("zz-test"):
            assert set(exp.constraints) == set(exp.params), exp.name


def test_register_rejects_bad_constraints():
    with pytest.raises(ValueError, match="default or quick configuration fails"):
        registry.register("zz-test-c1", description="", params={"n": 0},
                          constraints={"n": registry.positive_int}, run=lambda n: {})
    with pytest.raises(ValueError, match="fails its own constraints: n=2: must be ≤ 1"):
        registry.register("zz-test-c2", description="", params={"n": 1}, quick={"n": 2},
                          constraints={"n": registry.at_most(1)}, run=lambda n: {})
    with pytest.raises(ValueError, match="which are not parameters"):
        registry.register("zz-test-c3", description="", params={"n": 1},
                          constraints={"k": registry.positive_int}, run=lambda n: {})
    with pytest.raises(TypeError, match="check"):
        registry.register("zz-test-c4", description="", params={"n": 1},
                          constraints={"n": "positive"}, run=lambda n: {})
    assert not {f"zz-test-c{i}" for i in range(1, 5)} & set(registry.REGISTRY)


def test_checks_accept_and_refuse():
    """Each check on values on both sides of its boundary (bools are not integers)."""
    cases = [(registry.positive_int, [1, np.int64(7)], [0, -1, 1.0, True, "1"]),
             (registry.nonneg_int, [0, 3], [-1, 0.5, False]),
             (registry.positive, [1e-300, 2], [0, -1.0, float("nan"), float("inf"), True]),
             (registry.nonneg, [0.0, 5], [-1e-12, float("nan"), float("-inf")]),
             (registry.finite, [-3.0, 0], [float("nan"), float("inf"), "x"]),
             (registry.boolean, [True, False], [0, 1, "true"]),
             (registry.list_of(registry.positive), [[1.0], [2, 3]], [[], [1, 0], 1.0]),
             (registry.list_of(registry.positive_int, min_len=0), [[]], [[0]])]
    for check, good, bad in cases:
        assert [check(v, {}) for v in good] == [None] * len(good), check
        assert all(isinstance(check(v, {}), str) for v in bad), check
    assert registry.at_most("p")(5, {"p": 5}) is None and registry.at_most("p")(6, {"p": 5})
    assert registry.at_least(80)(80, {}) is None and registry.at_least(80)(79, {})
    assert registry.above("lo")(1.0, {"lo": 0.5}) is None and registry.above("lo")(0.5, {"lo": 0.5})


def test_run_experiment_validates_python_overrides_too(fake, tmp_path):
    with pytest.raises(ValueError, match="n_batches=0: must be a positive integer"):
        registry.run_experiment(FAKE, tmp_path, {"n_batches": 0})
    with pytest.raises(ValueError, match="output path '/dev/null/x' cannot be created"):
        registry.run_experiment(FAKE, "/dev/null/x")
    assert list(tmp_path.iterdir()) == []


def test_a_run_that_raises_leaves_no_folder(fake, tmp_path):
    with pytest.raises(RuntimeError, match="deliberate failure"):
        registry.run_experiment(BROKEN, tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_unsolved_closed_loop_steps_warn_and_are_counted(failing, tmp_path, capsys):
    with pytest.warns(registry.ClosedLoopWarning) as caught:
        summary = registry.run_experiment(FAILING, tmp_path / "py")
    assert len(caught) == 1   # one warning per failing record; the clean one is silent
    msg = str(caught[0].message)
    assert msg == (f"{FAILING}: 3 closed-loop step(s) not solved in _records.bad; first at "
                   "batch 2, t = 1: status 2 primal_infeasible")
    assert summary["failures"] == {"count": 3, "records": [
        {"record": "_records.bad", "count": 3, "batch": 2, "t": 1, "status": 2,
         "name": "primal_infeasible", "lane": []}]}
    on_disk = json.loads((tmp_path / "py" / FAILING / "summary.json").read_text())
    assert on_disk["failures"]["count"] == 3

    assert cli.main(["run", FAILING, "--out", str(tmp_path / "cli")]) == 0
    captured = capsys.readouterr()
    assert captured.err == f"jilmpc: warning: {msg}\n"
    assert "3 closed-loop step(s) not solved" in captured.out
    assert cli.main(["reproduce", "--only", FAILING, "--out", str(tmp_path / "rep"),
                     "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert f"jilmpc: warning: {msg}" in err and "3 closed-loop step(s) not solved" in err
    assert "| ok, 3 unsolved steps |" in (tmp_path / "rep" / "report.md").read_text()


def test_clean_records_give_no_warning(fake, tmp_path, recwarn):
    summary = registry.run_experiment(FAKE, tmp_path)
    assert summary["failures"] == {"count": 0, "records": []}
    assert not [w for w in recwarn if issubclass(w.category, registry.ClosedLoopWarning)]


def test_bad_value_subprocess_exit_2_one_line(tmp_path):
    """The console entry point end to end: exit 2, one stderr line, no folder."""
    res = subprocess.run([sys.executable, "-m", "jilmpc.cli", "run", "ch2-case1", "--set",
                          "n_batches=0", "--out", str(tmp_path / "out")],
                         capture_output=True, text=True, timeout=300,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert res.returncode == 2
    assert res.stderr == "jilmpc: error: ch2-case1: n_batches=0: must be a positive integer\n"
    assert list(tmp_path.iterdir()) == []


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


def _results_with(dotted: str, value):
    """A results dict holding ``value`` at a dotted key (digit parts become list indices)."""
    parts = dotted.split(".")
    leaf = value
    for part in reversed(parts[1:]):
        leaf = [None] * int(part) + [leaf] if part.isdigit() else {part: leaf}
    return {parts[0]: leaf}


def test_thesis_rows_read_each_value_from_its_key():
    """Each row shows the value at its ThesisValue's key, and '— (missing)' when the results
    lack it (the check that every key is present in a real run is in the experiment tests,
    helpers.assert_thesis_rows_resolve)."""
    missing = fmt_value(None)
    for exp in registry.REGISTRY.values():
        assert [row[2] for row in thesis_rows(exp, {})] == [missing] * len(exp.thesis)
        for i, tv in enumerate(exp.thesis):
            rows = thesis_rows(exp, _results_with(tv.key, 1.25))
            assert rows[i][2] == fmt_value(1.25, tv.thesis) != missing
            others = [row[2] for j, row in enumerate(rows) if exp.thesis[j].key != tv.key]
            assert others == [missing] * len(others)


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
