"""Before/after regression check: every experiment's quick numbers and the closed-loop
trajectories of benchmarks/sweep.py's cases.

    python benchmarks/regression.py snapshot DIR      # run everything, write DIR/
    python benchmarks/regression.py compare OLD NEW   # every number: rel 1e-9, trajectories 1e-10

``snapshot`` runs each registered experiment's quick configuration (as ``jilmpc
reproduce --quick``) into DIR/results/NAME/summary.json, and the sweep benchmark's two
cases (ch2-case2, ch4-example1: ``jl.simulate`` for 4 batches, key 0) into
DIR/trajectories.npz. Run it once on the commit before a change (e.g. from a
``git worktree`` with ``PYTHONPATH`` pointing at it) and once after; ``compare`` walks
both summaries and lists every number that differs by more than the tolerance
(relative, with an absolute floor of 1e-12 for values near zero), and exits 1 if any does.
Timing fields (``elapsed_s``, anything named ``*time*``/``*_s``), versions, figure paths
and the ``figures`` switch are skipped.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
SKIP_KEYS = {"elapsed_s", "versions", "time_s", "seconds", "wall_s", "compile_s", "figures", "files"}


def _skip(key: str) -> bool:
    k = key.lower()
    return k in SKIP_KEYS or k.endswith("_s") or "time" in k or "elapsed" in k


def snapshot(out: Path, only=None) -> None:
    sys.path.insert(0, str(HERE))
    from sweep import ch2_case2, ch4_example1

    try:
        from jilmpc_experiments import REGISTRY, run_experiment
    except ImportError:  # layout before the restructure
        from experiments import REGISTRY, run_experiment
    import jilmpc as jl

    out.mkdir(parents=True, exist_ok=True)
    for name in sorted(REGISTRY):
        if only and name not in only:
            continue
        print(f"[regression] {name}", flush=True)
        run_experiment(name, out / "results", quick=True)
    arrays = {}
    for case, build in (("ch2-case2", ch2_case2), ("ch4-example1", ch4_example1)):
        plant, ctrl, _ = build()
        rec = jl.simulate(plant, ctrl, 4, jax.random.key(0))
        for field in ("y", "y_meas", "u", "e", "error_norm"):
            arrays[f"{case}.{field}"] = np.asarray(getattr(rec, field))
    np.savez(out / "trajectories.npz", **arrays)


def _walk(a, b, path, rtol, bad, counts):
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if _skip(str(k)):
                continue
            if k not in a or k not in b:
                bad.append((f"{path}.{k}", "missing in " + ("old" if k not in a else "new")))
                continue
            _walk(a[k], b[k], f"{path}.{k}", rtol, bad, counts)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            bad.append((path, f"length {len(a)} vs {len(b)}"))
            return
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _walk(x, y, f"{path}[{i}]", rtol, bad, counts)
    elif isinstance(a, bool) or isinstance(b, bool) or isinstance(a, str) or a is None:
        counts[1] += 1
        if a != b:
            bad.append((path, f"{a!r} vs {b!r}"))
    elif isinstance(a, (int, float)) and isinstance(b, (int, float)):
        counts[0] += 1
        if math.isnan(a) and math.isnan(b):
            return
        if not math.isclose(a, b, rel_tol=rtol, abs_tol=1e-12):
            bad.append((path, f"{a!r} vs {b!r} (rel {abs(a - b) / max(abs(a), abs(b), 1e-300):.2e})"))
    else:
        counts[1] += 1
        if a != b:
            bad.append((path, f"{a!r} vs {b!r}"))


def compare(old: Path, new: Path, rtol: float, ttol: float, only=None) -> int:
    bad, counts = [], [0, 0]
    names = sorted({p.parent.name for p in (old / "results").glob("*/summary.json")}
                   | {p.parent.name for p in (new / "results").glob("*/summary.json")})
    names = [n for n in names if not only or n in only]
    for name in names:
        fo, fn = old / "results" / name / "summary.json", new / "results" / name / "summary.json"
        if not fo.exists() or not fn.exists():
            bad.append((name, "summary missing in " + ("old" if not fo.exists() else "new")))
            continue
        a, b = json.loads(fo.read_text()), json.loads(fn.read_text())
        _walk(a["results"], b["results"], name, rtol, bad, counts)
        _walk(a["config"], b["config"], name + ".config", rtol, bad, counts)
    to, tn = np.load(old / "trajectories.npz"), np.load(new / "trajectories.npz")
    worst = {}
    for k in sorted(set(to.files) | set(tn.files)):
        if k not in to.files or k not in tn.files:
            bad.append((k, "trajectory missing"))
            continue
        x, y = to[k], tn[k]
        d = float(np.max(np.abs(x - y))) if x.shape == y.shape else math.inf
        worst[k] = d
        if not d <= ttol:
            bad.append((k, f"max |old − new| = {d:.3e} > {ttol:g}"))
    print(f"{counts[0]} numbers and {counts[1]} other values in {len(names)} summaries compared "
          f"at rel {rtol:g}; trajectories at abs {ttol:g}:")
    for k, d in worst.items():
        print(f"  {k}: max |old − new| = {d:.2e}")
    for path, why in bad:
        print(f"DIFF {path}: {why}")
    print("OK: no differences" if not bad else f"{len(bad)} differences")
    return 1 if bad else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("snapshot")
    s.add_argument("out", type=Path)
    s.add_argument("--only", nargs="+", help="experiment names (default: all)")
    c = sub.add_parser("compare")
    c.add_argument("old", type=Path)
    c.add_argument("new", type=Path)
    c.add_argument("--rtol", type=float, default=1e-9)
    c.add_argument("--ttol", type=float, default=1e-10)
    c.add_argument("--only", nargs="+", help="experiment names (default: all)")
    args = ap.parse_args(argv)
    if args.cmd == "snapshot":
        snapshot(args.out, args.only)
        return 0
    return compare(args.old, args.new, args.rtol, args.ttol, args.only)


if __name__ == "__main__":
    raise SystemExit(main())
