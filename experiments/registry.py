"""Registry of thesis experiments: one declarative shape for all of them.

An experiment module calls :func:`register` once with

* its configuration: ``params`` (defaults), ``quick`` (overrides of ``--quick``),
  ``help``, ``thesis`` rows (a number printed in the thesis and the dotted key of
  jilmpc's value in the results) and ``assumptions``;
* ``run(**cfg) -> dict``: computes only (no files). Keys starting with ``"_"`` may
  carry arrays or records for the figures; they are not written to summary.json;
* ``figures(results, cfg) -> dict[str, Figure]`` (optional): matplotlib figures by
  file stem, built from the shared helpers (``jilmpc.plotting``, ``._figures``).

:func:`run_experiment` resolves and validates the configuration, runs with float64
enabled, writes ``summary.json`` atomically (schema version, configuration, seed,
package versions, results, figure files) and saves the figures (PNG, and SVG
with ``svg=True``). Figures are the registry's switch, not a parameter: on by
default, off for quick configurations unless asked for.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import os
import platform
import tempfile
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jilmpc import plotting

SCHEMA_VERSION = 2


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
):
    """Register an experiment under ``name`` and return its :class:`Experiment`.

    Example::

        EXPERIMENT = register("ch9-demo", description="...", params={"n_batches": 10},
                              quick={"n_batches": 3}, run=run, figures=figures)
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
    exp = Experiment(name, description, run, figures, dict(params), dict(quick or {}),
                     dict(help or {}), tuple(thesis), tuple(assumptions))
    REGISTRY[name] = exp
    return exp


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
    return cfg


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
    """
    jax.config.update("jax_enable_x64", True)
    cfg = resolve(name, overrides, quick=quick)
    exp = REGISTRY[name]
    draw = (svg or not quick) if figures is None else bool(figures)
    out_dir = Path(out_root) / name
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = exp.run(**cfg)
    elapsed = time.perf_counter() - t0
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
        "results": _jsonable(public(results)),
    }
    _write_atomic(out_dir / "summary.json", json.dumps(summary, indent=2))
    return summary
