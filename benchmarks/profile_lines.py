"""Where a closed loop's time goes, by source line: benchmarks/sweep.py's cases, traced.

``jl.simulate`` of ch2-case2 or ch4-example1 (``benchmarks/sweep.py``'s configurations,
K = 3), vmapped over L realisations and jitted, is compiled and timed, then traced with
``jax.profiler`` for a few calls. Each XLA thunk of the trace (a fused pass, a product, a
loop's condition; not the span of a while loop or a conditional, which holds its body's
thunks) is attributed through the compiled program's stack-frame tables to a source line of
jilmpc: the innermost frame of the package that the thunk's instruction was
traced from (tests/_hlo.py reads the tables), and the outermost frame in
``controllers/ilmpc.py`` (the line of the controller's step: its QP, bounds, estimate,
linear term; the innermost line where the thunk is not the controller's, as the plant's
noise draws). It prints both tables, µs per lane-step and share of the traced thunk time.

Read it with three cautions:

* a fusion carries the frame of its root instruction, so a pass that also computes its
  producers (a bound's assembly fused into its violation test) lands on the root's line;
* the thunks of ``jl.qp.dual.solve_dual``'s batched working-set loop are all attributed to
  the ``_loop`` call (a ``custom_vmap`` rule runs under the frame of its call site);
* with XLA's intra-op pool a thunk's duration counts the time it waits for the pool's
  threads, so the sum of the thunks exceeds the wall time. Run with
  ``XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"`` for
  durations of one thread each (the ranking, not the speed, is what this is for).

Usage: ``python benchmarks/profile_lines.py [--case ch2|ch4] [--lanes 256] [--top 30]``;
one device (the thunks of two devices interleave in one trace); prints only.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import sweep as sw  # noqa: E402

import jilmpc as jl  # noqa: E402

from _hlo import container_instructions, instruction_frames, source_frames  # noqa: E402

jax.config.update("jax_enable_x64", True)
# every frame of a traced instruction in the compiled program's tables (the default keeps the
# innermost 10, which for the QP's passes stops short of the controller's step)
jax.config.update("jax_traceback_in_locations_limit", 100)

# spans of the executor and of Python (a call's whole execution, its argument transfer),
# not thunks of the compiled program
EXECUTOR = ("$", "end: ", "ThunkExecutor", "PjitFunction", "CommonPjRt", "Slinky",
            "ExecuteReplicated", "shard_args")
# and spans of Python's conversions
_CONTAINERS = EXECUTOR + ("np.asarray",)


def thunk_times(fn, args, calls: int, skip=_CONTAINERS, names=frozenset()):
    """(µs, runs): Counters by thunk name over ``calls`` traced calls of ``fn(*args)`` (spans
    whose name starts with one of ``skip``, or is one of ``names``, left out), or None where
    no trace was written."""
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp):
            for _ in range(calls):
                jax.block_until_ready(fn(*args))
        files = list(Path(tmp).rglob("*.trace.json.gz"))
        if not files:
            return None
        events = json.load(gzip.open(files[0]))
    events = events["traceEvents"] if isinstance(events, dict) else events
    dur, runs = collections.Counter(), collections.Counter()
    for e in events:
        name = e.get("name", "")
        if e.get("ph") == "X" and not name.startswith(tuple(skip)) and name not in names:
            dur[name] += e.get("dur", 0)
            runs[name] += 1
    return dur, runs


def by_line(text, dur, package="/jilmpc/"):
    """(innermost, phase): Counters of µs by the innermost ``package`` frame (file:line
    function) and by the outermost controllers/ilmpc.py frame of each thunk's instruction."""
    frames = source_frames(text)
    names = {}
    for (_, name), fid in instruction_frames(text).items():
        names.setdefault(name, fid)
    # a thunk is named after its HLO instruction; a fusion's frame is its root's
    inner, phase = collections.Counter(), collections.Counter()
    for name, us in dur.items():
        chain = [f for f in frames.get(names.get(name), ()) if package in f[0]]
        if not chain:   # an instruction XLA made (a copy, a layout change) carries none
            inner["(no jilmpc frame)"] += us
            phase["(no jilmpc frame)"] += us
            continue
        f, fn, ln = chain[0]
        inner[f"{f.split(package)[-1]}:{ln} {fn}"] += us
        ctl = [c for c in chain if c[0].endswith("controllers/ilmpc.py")]
        f, fn, ln = ctl[-1] if ctl else chain[0]    # outside the controller: the plant's line
        phase[f"{f.split(package)[-1]}:{ln} {fn}"] += us
    return inner, phase


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=("ch2", "ch4"), default="ch4")
    ap.add_argument("--lanes", type=int, default=256)
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--calls", type=int, default=3)
    args = ap.parse_args(argv)
    K, L = 3, args.lanes
    plant, ctrl, _ = (sw.ch2_case2 if args.case == "ch2" else sw.ch4_example1)()
    run = jax.jit(jax.vmap(lambda k: jl.simulate(plant, ctrl, K, k).error_norm))
    keys = jax.random.split(jax.random.key(0), L)
    t0 = time.perf_counter()
    compiled = run.lower(keys).compile()
    print(f"{args.case}, {L} realisations, K = {K}: compiled in {time.perf_counter() - t0:.1f} s")
    text = compiled.as_text()
    jax.block_until_ready(compiled(keys))
    ts = []
    for _ in range(5):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(keys))
        ts.append(time.perf_counter() - t0)
    lane_steps = L * K * ctrl.N
    print(f"lane-step {statistics.median(ts) / lane_steps * 1e6:.3f} µs (median of 5 calls)")
    traced = thunk_times(compiled, (keys,), args.calls, names=container_instructions(text))
    if traced is None:
        print("no profiler trace was written: the split is not available here")
        return
    dur = traced[0]
    total = sum(dur.values())
    per = lambda us: us / args.calls / lane_steps
    print(f"traced thunks: {per(total):.3f} µs per lane-step in all ({args.calls} calls)")
    inner, phase = by_line(text, dur)
    for title, table in (("the controller's step (outermost controllers/ilmpc.py frame)", phase),
                         ("innermost jilmpc source line", inner)):
        print(f"\n| {title} | µs per lane-step | share |")
        print("|---|---:|---:|")
        for label, us in table.most_common(args.top):
            print(f"| {label} | {per(us):.4f} | {us / total:.1%} |")


if __name__ == "__main__":
    main()
