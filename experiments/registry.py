"""Registry of thesis experiments: each module registers a ``run`` function.

An experiment is ``run(out_dir: pathlib.Path, **params) -> dict``: it writes its
figures into ``out_dir`` and returns a JSON-serialisable result dict. The
registry validates parameter overrides, runs it with float64 enabled, and
writes ``summary.json`` (schema version, configuration, package versions,
seed, results). ``thesis`` rows pair a number printed in the thesis with a
dotted key into the results, for the reproduction report.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import platform
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

SCHEMA_VERSION = 1


@dataclasses.dataclass(frozen=True)
class ThesisValue:
    """One number the thesis prints, and where jilmpc's value sits in the results."""

    quantity: str
    thesis: str
    key: str  # dotted path into the results dict, e.g. "norms.model1"
    note: str = ""


@dataclasses.dataclass(frozen=True)
class Experiment:
    name: str
    description: str
    run: Callable[..., dict]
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
    quick: Mapping[str, Any] | None = None,
    help: Mapping[str, str] | None = None,
    thesis: tuple[ThesisValue, ...] = (),
    assumptions: tuple[str, ...] = (),
):
    """Decorator: register ``run(out_dir, **params)`` under ``name``."""

    def deco(fn: Callable[..., dict]) -> Callable[..., dict]:
        if name in REGISTRY:
            raise ValueError(f"experiment {name!r} registered twice")
        unknown = set(quick or {}) - set(params)
        if unknown:
            raise ValueError(f"{name}: quick overrides {sorted(unknown)} are not parameters")
        REGISTRY[name] = Experiment(
            name, description, fn, dict(params), dict(quick or {}), dict(help or {}),
            tuple(thesis), tuple(assumptions),
        )
        return fn

    return deco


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
            raise ValueError(
                f"{name}: unknown parameter {key!r}; valid: {', '.join(sorted(exp.params))}"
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
    import numpy as np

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


def run_experiment(
    name: str, out_root: str | Path = "results", overrides: Mapping[str, Any] | None = None,
    *, quick: bool = False,
) -> dict:
    """Run one experiment; write ``out_root/name/summary.json``; return the summary."""
    import jax

    jax.config.update("jax_enable_x64", True)
    cfg = resolve(name, overrides, quick=quick)
    out_dir = Path(out_root) / name
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = REGISTRY[name].run(out_dir, **cfg)
    elapsed = time.perf_counter() - t0
    summary = {
        "schema_version": SCHEMA_VERSION,
        "experiment": name,
        "config": _jsonable(cfg),
        "quick": quick,
        "versions": _versions(),
        "elapsed_s": elapsed,
        "results": _jsonable(results),
    }
    tmp = out_dir / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2))
    tmp.replace(out_dir / "summary.json")
    return summary
