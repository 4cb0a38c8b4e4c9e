"""Registry of thesis experiments: one declarative shape for all of them.

An experiment module calls :func:`register` once with

* its configuration: ``params`` (defaults), ``quick`` (overrides of ``--quick``),
  ``help``, ``thesis`` rows (a number printed in the thesis and the dotted key of
  jilmpc's value in the results) and ``assumptions``;
* ``run(**cfg) -> dict``: computes only (no files). Keys starting with ``"_"`` may
  carry arrays or records for the figures; they are not written to summary.json;
* ``figures(results, cfg) -> dict[str, Figure]`` (optional): matplotlib figures by
  file stem, built from the shared helpers (``jilmpc.plotting``, ``._figures``);
* ``constraints``: per parameter, a check (or a tuple of checks) ``check(value, cfg) ->
  None | str`` that returns what is wrong (``"must be a positive integer"``) or None;
  ``cfg`` is the whole resolved configuration, so a check may compare parameters
  (:func:`at_most`). The checks below cover the common cases.

:func:`resolve` coerces ``--set`` strings to the defaults' types and runs every check, so
a bad value is one ValueError naming the parameter before anything is computed.
:func:`run_experiment` resolves, checks the output folder (:func:`check_out_root`: nothing
is created on a user error), runs with float64 enabled, then writes ``summary.json``
atomically (schema version, configuration, seed, package versions, results, figure files,
closed-loop failures) and saves the figures (PNG, and SVG with ``svg=True``). Figures are
the registry's switch, not a parameter: on by default, off for quick configurations unless
asked for. A closed-loop step that was not solved (a ``jl.Record`` among the results whose
``ok`` is False) is a :class:`ClosedLoopWarning` naming the experiment, the record, the
batch, the step and the status, and is counted in ``summary["failures"]``.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import math
import numbers
import os
import platform
import tempfile
import time
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jilmpc import plotting
from jilmpc.simulate import Record
from jilmpc.status import SOLVED

# 3: summary["failures"] (closed-loop steps not solved)
SCHEMA_VERSION = 3

Check = Callable[[Any, Mapping[str, Any]], "str | None"]


class ClosedLoopWarning(RuntimeWarning):
    """A closed-loop step of an experiment was not solved (``jl.Record.ok`` is False)."""


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_real(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def positive_int(v, cfg=None):
    """Check: an integer ≥ 1."""
    return None if _is_int(v) and v >= 1 else "must be a positive integer"


def nonneg_int(v, cfg=None):
    """Check: an integer ≥ 0."""
    return None if _is_int(v) and v >= 0 else "must be an integer ≥ 0"


def finite(v, cfg=None):
    """Check: a finite number."""
    return None if _is_real(v) and math.isfinite(v) else "must be a finite number"


def positive(v, cfg=None):
    """Check: a finite number > 0."""
    return None if _is_real(v) and math.isfinite(v) and v > 0 else "must be a finite number > 0"


def nonneg(v, cfg=None):
    """Check: a finite number ≥ 0."""
    return None if _is_real(v) and math.isfinite(v) and v >= 0 else "must be a finite number ≥ 0"


def one_of(*choices) -> Check:
    """Check: one of ``choices``."""
    def check(v, cfg=None):
        return None if v in choices else f"must be one of {', '.join(map(repr, choices))}"
    return check


def _compare(bound, ok: Callable[[Any, Any], bool], sign: str) -> Check:
    def check(v, cfg):
        b = cfg[bound] if isinstance(bound, str) else bound
        if not _is_real(v) or not _is_real(b):
            return None   # the type checks of the parameters report this
        if ok(v, b):
            return None
        return f"must be {sign} {bound} = {b}" if isinstance(bound, str) else f"must be {sign} {b}"
    return check


def at_most(bound) -> Check:
    """Check: ≤ ``bound``, a number or the name of another parameter (e.g. ``m ≤ p``)."""
    return _compare(bound, lambda v, b: v <= b, "≤")


def at_least(bound) -> Check:
    """Check: ≥ ``bound``, a number or the name of another parameter."""
    return _compare(bound, lambda v, b: v >= b, "≥")


def above(bound) -> Check:
    """Check: > ``bound``, a number or the name of another parameter (e.g. ``y_hi > y_lo``)."""
    return _compare(bound, lambda v, b: v > b, ">")


def boolean(v, cfg=None):
    """Check: True or False."""
    return None if isinstance(v, (bool, np.bool_)) else "must be true or false"


def list_of(check: Check, *, min_len: int = 1) -> Check:
    """Check: a list of at least ``min_len`` items, each passing ``check``."""
    def check_list(v, cfg):
        if not isinstance(v, (list, tuple)) or len(v) < min_len:
            return f"must be a list of at least {min_len} item(s)"
        for item in v:
            msg = check(item, cfg)
            if msg:
                return f"item {item!r} {msg}"
        return None
    return check_list


def _checks(c) -> tuple:
    return tuple(c) if isinstance(c, (list, tuple)) else (c,)


@dataclasses.dataclass(frozen=True)
class ThesisValue:
    """One number the thesis prints, and where jilmpc's value sits in the results."""

    quantity: str
    thesis: str
    key: str  # dotted path into the results dict, e.g. "norms.model1"
    note: str = ""


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A registered experiment: configuration, ``run(**cfg) -> results`` and
    ``figures(results, cfg) -> {stem: Figure}`` (None: no figures)."""

    name: str
    description: str
    run: Callable[..., dict]
    figures: Callable[[Mapping[str, Any], Mapping[str, Any]], dict] | None
    params: Mapping[str, Any]
    quick: Mapping[str, Any]
    help: Mapping[str, str]
    thesis: tuple[ThesisValue, ...]
    assumptions: tuple[str, ...]
    constraints: Mapping[str, tuple[Check, ...]] = dataclasses.field(default_factory=dict)


REGISTRY: dict[str, Experiment] = {}


def register(
    name: str,
    *,
    description: str,
    params: Mapping[str, Any],
    run: Callable[..., dict],
    figures: Callable[[Mapping[str, Any], Mapping[str, Any]], dict] | None = None,
    quick: Mapping[str, Any] | None = None,
    help: Mapping[str, str] | None = None,
    thesis: tuple[ThesisValue, ...] = (),
    assumptions: tuple[str, ...] = (),
    constraints: Mapping[str, Check | tuple[Check, ...]] | None = None,
):
    """Register an experiment under ``name`` and return its :class:`Experiment`.

    ``constraints``: ``{parameter: check or (check, ...)}`` (see the module docstring);
    the defaults and the quick configuration must pass them.

    Example::

        EXPERIMENT = register("ch9-demo", description="...", params={"n_batches": 10, "p": 5},
                              quick={"n_batches": 3}, run=run, figures=figures,
                              constraints={"n_batches": positive_int,
                                           "p": (positive_int, at_most(100))})
    """
    if name in REGISTRY:
        raise ValueError(f"experiment {name!r} registered twice")
    if not callable(run) or (figures is not None and not callable(figures)):
        raise TypeError(f"{name}: run (and figures, when given) must be functions")
    unknown = set(quick or {}) - set(params)
    if unknown:
        raise ValueError(f"{name}: quick overrides {sorted(unknown)} are not parameters")
    reserved = {"figures", "svg"} & set(params)
    if reserved:
        raise ValueError(f"{name}: {sorted(reserved)} are run_experiment's switches, not "
                         "parameters; drop them from params")
    checks = {k: _checks(c) for k, c in (constraints or {}).items()}
    unknown = set(checks) - set(params)
    if unknown:
        raise ValueError(f"{name}: constraints on {sorted(unknown)}, which are not parameters")
    if not all(callable(c) for cs in checks.values() for c in cs):
        raise TypeError(f"{name}: each constraint must be a function check(value, cfg)")
    exp = Experiment(name, description, run, figures, dict(params), dict(quick or {}),
                     dict(help or {}), tuple(thesis), tuple(assumptions), checks)
    for cfg in (exp.params, {**exp.params, **exp.quick}):
        problems = _problems(exp, cfg)
        if problems:
            raise ValueError(f"{name}: the default or quick configuration fails its own "
                             f"constraints: {'; '.join(problems)}")
    REGISTRY[name] = exp
    return exp


def _problems(exp: Experiment, cfg: Mapping[str, Any]) -> list[str]:
    """One ``key=value: what is wrong`` per parameter that fails a check."""
    out = []
    for key, checks in exp.constraints.items():
        for check in checks:
            msg = check(cfg[key], cfg)
            if msg:
                out.append(f"{key}={cfg[key]!r}: {msg}")
                break
    return out


def coerce(name: str, key: str, raw: str, default: Any) -> Any:
    """Parse a ``--set key=value`` string to the type of the default; clear error otherwise."""
    try:
        if isinstance(default, bool):
            low = raw.strip().lower()
            if low not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError
            return low in ("true", "1", "yes")
        if isinstance(default, int):
            return int(raw)
        if isinstance(default, float):
            return float(raw)
        if isinstance(default, (list, tuple)):
            val = json.loads(raw)
            if not isinstance(val, list):
                raise ValueError
            return type(default)(val)
        if default is None:
            return json.loads(raw)
        return raw
    except (ValueError, json.JSONDecodeError):
        raise ValueError(
            f"{name}: --set {key}={raw!r} is not a valid {type(default).__name__} "
            f"(default {default!r})"
        ) from None


def resolve(name: str, overrides: Mapping[str, Any] | None = None, *, quick: bool = False) -> dict:
    """Defaults, then quick overrides, then user overrides (validated)."""
    if name not in REGISTRY:
        raise KeyError(f"unknown experiment {name!r}; valid: {', '.join(sorted(REGISTRY))}")
    exp = REGISTRY[name]
    cfg = dict(exp.params)
    if quick:
        cfg.update(exp.quick)
    for key, val in (overrides or {}).items():
        if key not in exp.params:
            hint = (" (figures and svg are run_experiment's figures=/svg= switches, "
                    "--figures/--svg on the command line)" if key in ("figures", "svg") else "")
            raise ValueError(
                f"{name}: unknown parameter {key!r}; valid: {', '.join(sorted(exp.params))}{hint}"
            )
        cfg[key] = coerce(name, key, val, exp.params[key]) if isinstance(val, str) else val
    problems = _problems(exp, cfg)
    if problems:
        raise ValueError(f"{name}: {problems[0]}")
    return cfg


def check_out_root(out_root: str | Path, name: str | None = None) -> Path:
    """Check, creating nothing, that ``out_root`` (and ``out_root/name``) can be created and
    written; return it as a Path. ValueError naming the path otherwise."""
    root = Path(out_root)
    for path in ([root] if name is None else [root, root / name]):
        if path.exists() and not path.is_dir():
            raise ValueError(f"output path {str(path)!r} exists and is not a directory")
    probe = root / name if name is not None else root
    parent = probe
    while not parent.exists():
        if parent.parent == parent:
            break
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"output path {str(root)!r} cannot be created: {str(parent)!r} is not "
                         "a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"output path {str(root)!r} is not writable (no write permission on "
                         f"{str(parent)!r})")
    return root


def records(results: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Record]]:
    """Every ``jl.Record`` in ``results`` (dicts and lists, any depth), with its dotted key."""
    out = []
    items = results.items() if isinstance(results, Mapping) else enumerate(results)
    for key, val in items:
        path = f"{prefix}{key}"
        if isinstance(val, Record):
            out.append((path, val))
        elif isinstance(val, (Mapping, list, tuple)):
            out += records(val, path + ".")
    return out


def closed_loop_failures(name: str, results: Mapping[str, Any]) -> dict:
    """``{"count": failed steps in all records, "records": [one entry per failing record]}``;
    warns (:class:`ClosedLoopWarning`) once per record with a failed step."""
    entries = []
    for path, rec in records(results):
        if rec.ok:
            continue
        first = rec.first_failure
        count = int(np.sum(np.asarray(rec.status) != SOLVED))
        lane = f" (lane {list(first.lane)})" if first.lane else ""
        warnings.warn(f"{name}: {count} closed-loop step(s) not solved in {path}; first at "
                      f"batch {first.batch}, t = {first.t}{lane}: status {first.status} "
                      f"{first.name}", ClosedLoopWarning, stacklevel=3)
        entries.append({"record": path, "count": count, "batch": first.batch, "t": first.t,
                        "status": first.status, "name": first.name, "lane": list(first.lane)})
    return {"count": sum(e["count"] for e in entries), "records": entries}


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("jilmpc", "jax", "jaxlib", "numpy", "optax", "diffrax", "equinox", "matplotlib"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "shape") and hasattr(obj, "dtype"):
        arr = np.asarray(obj)
        return arr.item() if arr.ndim == 0 else arr.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def public(results: Mapping[str, Any]) -> dict:
    """The results without the figure-only entries (top-level keys starting with "_")."""
    return {k: v for k, v in results.items() if not str(k).startswith("_")}


def lookup(results: Mapping[str, Any], dotted: str) -> Any:
    """Follow a dotted key (list indices allowed) into a results dict; None if absent."""
    cur: Any = results
    for part in dotted.split("."):
        if isinstance(cur, Mapping) and part in cur:
            cur = cur[part]
        elif isinstance(cur, list) and part.lstrip("-").isdigit() and -len(cur) <= int(part) < len(cur):
            cur = cur[int(part)]
        else:
            return None
    return cur


def _write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_figures(figs: Mapping[str, Any], out_dir: Path, *, svg: bool = False) -> list[str]:
    """Save ``{stem: Figure}`` as ``out_dir/stem.png`` (and ``.svg``); names relative to out_dir."""
    files = []
    for stem, fig in figs.items():
        files += [Path(p).name for p in plotting.save(fig, out_dir / stem, svg=svg)]
    return files


def run_experiment(
    name: str, out_root: str | Path = "results", overrides: Mapping[str, Any] | None = None,
    *, quick: bool = False, figures: bool | None = None, svg: bool = False,
) -> dict:
    """Run one experiment; write ``out_root/name/summary.json`` (and its figures); return
    the summary.

    figures: save the experiment's figures; None (default): yes unless ``quick``, or
    when ``svg`` asks for them. svg: also write each figure as SVG beside its PNG.

    A bad configuration or output path is a ValueError before any work, and a run that
    raises leaves no folder behind: ``out_root/name`` is created only once the results exist.
    """
    jax.config.update("jax_enable_x64", True)
    cfg = resolve(name, overrides, quick=quick)
    exp = REGISTRY[name]
    draw = (svg or not quick) if figures is None else bool(figures)
    out_dir = check_out_root(out_root, name) / name
    t0 = time.perf_counter()
    results = exp.run(**cfg)
    elapsed = time.perf_counter() - t0
    failures = closed_loop_failures(name, results)
    out_dir.mkdir(parents=True, exist_ok=True)
    files: list[str] = []
    t0 = time.perf_counter()
    if draw and exp.figures is not None:
        files = save_figures(exp.figures(results, cfg), out_dir, svg=svg)
    summary = {
        "schema_version": SCHEMA_VERSION,
        "experiment": name,
        "config": _jsonable(cfg),
        "quick": quick,
        "seed": _jsonable(cfg.get("seed")),
        "versions": _versions(),
        "elapsed_s": elapsed,
        "figures_s": time.perf_counter() - t0,
        "figures": files,
        "failures": failures,
        "results": _jsonable(public(results)),
    }
    _write_atomic(out_dir / "summary.json", json.dumps(summary, indent=2))
    return summary
