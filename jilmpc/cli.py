"""The ``jilmpc`` command: list, run and reproduce the thesis experiments.

    jilmpc list
    jilmpc run NAME [--out DIR] [--batches K] [--set key=value ...] [--quick]
                    [--figures | --no-figures] [--svg]
    jilmpc run NAME --help          # the experiment's parameters, defaults and help
    jilmpc reproduce [--quick] [--only NAME ...] [--out results] [--figures | --no-figures]
                     [--svg]

Every run enables float64 (``jax_enable_x64``) and writes
``OUT/NAME/summary.json`` (schema version, configuration, package versions,
results) and the experiment's PNG figures (and SVG with ``--svg``); with
``--quick`` figures are written only when asked for (``--figures`` or ``--svg``).
``reproduce`` runs every registered experiment with a progress display and
writes ``OUT/report.md`` and a self-contained ``OUT/report.html``.

Every user mistake (unknown experiment, unknown or malformed ``--set``, a value the
experiment's constraints reject, an output folder that cannot be created or written)
exits with status 2 and a one-line message naming the parameter or path, before any
work and without creating anything. A closed-loop step that was not solved is a
``jilmpc: warning:`` line naming the experiment, the record, the batch, the step and the
status; summary.json counts them (``failures``).
"""

from __future__ import annotations

import argparse
import sys
import time
import traceback
import warnings
from collections.abc import Sequence
from pathlib import Path

from tqdm.auto import tqdm

from jilmpc_experiments import (
    REGISTRY,
    ClosedLoopWarning,
    check_out_root,
    resolve,
    run_experiment,
    thesis_rows,
    write_report,
)

_BATCH_KEYS = ("n_batches", "batches", "n_iterations", "iterations", "K")


class CLIError(Exception):
    """A user mistake: printed as one line, exit status 2."""


def _parse_sets(name: str, pairs: Sequence[str] | None) -> dict[str, str]:
    out = {}
    for item in pairs or ():
        key, sep, val = item.partition("=")
        if not sep or not key.strip():
            raise CLIError(f"{name}: --set expects key=value, got {item!r}")
        out[key.strip()] = val
    return out


def _experiment(name: str):
    if name not in REGISTRY:
        raise CLIError(f"unknown experiment {name!r}; valid: {', '.join(sorted(REGISTRY))}"
                       " (see `jilmpc list`)")
    return REGISTRY[name]


def _overrides(exp, sets: dict[str, str], batches: int | None, quick: bool) -> dict:
    if batches is not None:
        key = next((k for k in _BATCH_KEYS if k in exp.params), None)
        if key is None:
            raise CLIError(f"{exp.name}: --batches is not supported (no batch-count parameter; "
                           f"valid parameters: {', '.join(sorted(exp.params))})")
        if batches < 1:
            raise CLIError(f"{exp.name}: --batches must be a positive integer, got {batches}")
        sets = {key: str(batches), **sets}
    try:
        resolve(exp.name, sets, quick=quick)  # validate before running anything
    except (KeyError, ValueError) as exc:
        raise CLIError(str(exc.args[0] if exc.args else exc)) from None
    return sets


def _out_root(out: str, name: str | None = None) -> Path:
    try:
        return check_out_root(out, name)
    except ValueError as exc:
        raise CLIError(f"--out: {exc}") from None


def _run_reporting_failures(name: str, out: Path, sets=None, **kw) -> dict:
    """run_experiment, with its ClosedLoopWarnings printed as one ``jilmpc: warning:`` line
    each (other warnings pass through as usual)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ClosedLoopWarning)
        summary = run_experiment(name, out, sets, **kw)
    for w in caught:
        if issubclass(w.category, ClosedLoopWarning):
            tqdm.write(f"jilmpc: warning: {w.message}", file=sys.stderr)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    return summary


def _experiment_help(exp) -> str:
    lines = [f"usage: jilmpc run {exp.name} [--out DIR] [--batches K] [--set key=value ...] "
             "[--quick] [--figures | --no-figures] [--svg]", "", exp.description, "",
             "parameters (--set key=value):"]
    width = max((len(k) for k in exp.params), default=0)
    for key, default in exp.params.items():
        quick = f" [quick: {exp.quick[key]!r}]" if key in exp.quick else ""
        hint = exp.help.get(key, "")
        lines.append(f"  {key:<{width}}  default {default!r}{quick}" + (f"  — {hint}" if hint else ""))
    if exp.figures is not None:
        lines += ["", "figures: PNG (and SVG with --svg), not with --quick unless --figures"]
    if exp.assumptions:
        lines += ["", "assumptions:"] + [f"  - {a}" for a in exp.assumptions]
    return "\n".join(lines)


def _cmd_list(args) -> int:
    names = sorted(REGISTRY)
    width = max((len(n) for n in names), default=0)
    for n in names:
        print(f"{n:<{width}}  {REGISTRY[n].description}")
    return 0


def _cmd_run(args, parser_run) -> int:
    if args.name is None:
        if args.help:
            parser_run.print_help()
            return 0
        raise CLIError("run: give an experiment name (see `jilmpc list`)")
    exp = _experiment(args.name)
    if args.help:
        print(_experiment_help(exp))
        return 0
    sets = _overrides(exp, _parse_sets(exp.name, args.set), args.batches, args.quick)
    out = _out_root(args.out, exp.name)
    summary = _run_reporting_failures(exp.name, out, sets, quick=args.quick,
                                      figures=args.figures, svg=args.svg)
    out_dir = out / exp.name
    n_bad = summary["failures"]["count"]
    print(f"{exp.name}: done in {summary['elapsed_s']:.1f} s -> {out_dir / 'summary.json'}"
          + (f" and {len(summary['figures'])} figure files" if summary["figures"] else "")
          + (f"; {n_bad} closed-loop step(s) not solved" if n_bad else ""))
    rows = thesis_rows(exp, summary["results"])
    if rows:
        w = max(len(r[0]) for r in rows)
        for q, thesis, ours, _ in rows:
            print(f"  {q:<{w}}  thesis {thesis:>12}   jilmpc {ours}")
    return 0


def _cmd_reproduce(args) -> int:
    names = sorted(REGISTRY)
    if args.only:
        for n in args.only:
            _experiment(n)
        names = [n for n in names if n in set(args.only)]
    out = _out_root(args.out)
    entries = []
    t_all = time.perf_counter()
    bar = tqdm(names, desc="reproduce", unit="exp", file=sys.stderr, disable=not args.progress)
    for name in bar:
        bar.set_postfix_str(name)
        exp = REGISTRY[name]
        t0 = time.perf_counter()
        summary, err = None, None
        try:
            summary = _run_reporting_failures(name, out, quick=args.quick,
                                              figures=args.figures, svg=args.svg)
        except Exception as exc:  # one failing experiment must not stop the report
            err = f"{type(exc).__name__}: {exc}".splitlines()[0]
            (out / name).mkdir(parents=True, exist_ok=True)
            (out / name / "error.txt").write_text(traceback.format_exc())
        dt = time.perf_counter() - t0
        entries.append({"experiment": exp, "summary": summary, "error": err, "elapsed_s": dt})
        n_bad = 0 if summary is None else summary["failures"]["count"]
        tqdm.write(f"{'ok    ' if err is None else 'FAILED'} {name} ({dt:.1f} s)"
                   + ("" if err is None else f": {err}")
                   + (f", {n_bad} closed-loop step(s) not solved" if n_bad else ""),
                   file=sys.stderr)
    total = time.perf_counter() - t_all
    md, page = write_report(out, entries, quick=args.quick, elapsed_s=total)
    n_fail = sum(e["error"] is not None for e in entries)
    print(f"reproduced {len(entries) - n_fail}/{len(entries)} experiments in {total:.1f} s "
          f"-> {md}, {page}")
    return 1 if n_fail else 0


def build_parser() -> tuple[argparse.ArgumentParser, argparse.ArgumentParser]:
    parser = argparse.ArgumentParser(
        prog="jilmpc", description="Iterative learning MPC (thesis reproduction) in JAX.")
    sub = parser.add_subparsers(dest="command", metavar="{list,run,reproduce}")
    sub.add_parser("list", help="list the registered experiments")
    run = sub.add_parser("run", help="run one experiment", add_help=False,
                         description="Run one experiment; `jilmpc run NAME --help` lists its "
                                     "parameters.")
    run.add_argument("name", nargs="?", metavar="NAME")
    run.add_argument("-h", "--help", action="store_true", help="show help (of NAME if given)")
    run.add_argument("--out", default="results", help="output root (default: results)")
    run.add_argument("--batches", type=int, default=None, help="number of batches K")
    run.add_argument("--set", action="append", metavar="KEY=VALUE",
                     help="override a parameter (repeatable)")
    run.add_argument("--quick", action="store_true", help="the experiment's quick configuration")
    run.add_argument("--figures", action=argparse.BooleanOptionalAction, default=None,
                     help="write the figures (default: yes, but not with --quick)")
    run.add_argument("--svg", action="store_true", help="also write SVG figures")
    rep = sub.add_parser("reproduce", help="run every experiment and write the report")
    rep.add_argument("--quick", action="store_true", help="fewer batches (minutes, not hours)")
    rep.add_argument("--only", nargs="+", metavar="NAME", help="only these experiments")
    rep.add_argument("--out", default="results", help="output root (default: results)")
    rep.add_argument("--figures", action=argparse.BooleanOptionalAction, default=None,
                     help="write the figures (default: yes, but not with --quick)")
    rep.add_argument("--svg", action="store_true", help="also write SVG figures")
    rep.add_argument("--no-progress", dest="progress", action="store_false",
                     help="no progress bar")
    return parser, run


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``jilmpc`` console script; returns the exit status."""
    parser, parser_run = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "list":
            return _cmd_list(args)
        if args.command == "run":
            return _cmd_run(args, parser_run)
        if args.command == "reproduce":
            return _cmd_reproduce(args)
        parser.print_help()
        return 0
    except CLIError as exc:
        print(f"jilmpc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jilmpc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
