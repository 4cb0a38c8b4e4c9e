"""Where ch4-example1's closed-loop QP time goes: jl.qp.dual.solve_dual on the loop's own QPs.

benchmarks/sweep.py finds that the QP and its bounds take almost all of ch4-example1's
lane-step. This script splits that time. It runs the sweep once (256 realisations, K = 3,
as sweep.py) and records every step's QP data (f, lo, hi and the warm start y0 of each
lane) through a profiling hook on the controller's solve, a ``jax.debug.callback``, which
is slow (a minute or two). It then times ``solve_dual`` alone, vmapped over the lanes as
in the loop, at each recorded step:

* as in the loop (capacity, budget and the second tier of ``ILMPCRunner.dual_sizes``);
* with ``max_iter=0`` at the first capacity alone (``k_first`` where the runner passes one,
  which most steps start on; no climb, no second tier): building the warm set's (M_SS)⁻¹,
  its solution, the refinement and the KKT test, which is all that a lane whose warm set is
  optimal runs; the rest is the active-set iterations, which under vmap run, at each step,
  as many times as the slowest lane needs, and the climbs between capacities;
* the same from an empty set (y0 = None): what every lane pays whatever its set (x_u, the
  set's solution and next change, the KKT test), so that the difference is the warm
  set's build;
* from a cold start (y0 = None), to show what the warm start saves.

Each of those steps is a jitted call of its own, which also pays a per-call cost that
grows with the compiled program (branches not taken included) and that the closed loop pays
once per chunk; so the script also solves the captured QPs inside one program (a
``lax.scan`` over the steps) next to the closed loop itself, in the same rounds: as in the
loop, from an oracle warm start (each lane's own answer: no working-set change), that with
``max_iter=0``, and an empty set with ``max_iter=0``. It prints how much faster the closed
loop could be if its QP took only the oracle's or the empty set's time: the most that any
change to the warm start or the working-set iterations could gain.

It also prints the iteration counts (mean, the slowest lane's, the share of lane-steps
that end at the warm set) by batch, and, on the captured lane that takes the most
iterations (its right-hand side replicated over L lanes, perturbed by 1e-3 relative so
that each lane takes the same path), what an iteration costs per lane at L = 16 … 1024
and which fused XLA passes take the time at the loop's lane count (a ``jax.profiler``
trace; thunk durations per call). Usage: ``python benchmarks/profile_dual.py
[--lanes 256] [--repeats 5]``; prints only. Times are medians of interleaved repeats.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

sys.path.insert(0, str(Path(__file__).resolve().parent))
import sweep as sw  # noqa: E402
from profile_lines import EXECUTOR, thunk_times  # noqa: E402

import jilmpc as jl  # noqa: E402
from jilmpc.controllers import ilmpc  # noqa: E402
from jilmpc.qp.dual import solve_dual  # noqa: E402

jax.config.update("jax_enable_x64", True)


def capture(lanes: int, K: int):
    """The closed loop's per-step QP data: (plant, controller, dict of (lanes·K·N, ...) arrays
    (t, f, lo, hi, y0) in (batch, step, lane) order, the sweep's iteration counts (lanes, K,
    N))."""
    store = []
    solve = ilmpc.ILMPCRunner._solve

    def hooked(self, t, prep, f, lo, hi, x0, y0):
        jax.debug.callback(lambda *a: store.append([np.asarray(v) for v in a]), t, f, lo, hi, y0)
        return solve(self, t, prep, f, lo, hi, x0, y0)

    plant, ctrl, _ = sw.ch4_example1()
    fn = lambda k, p: jl.simulate(plant, ctrl, K, k).iterations
    ilmpc.ILMPCRunner._solve = hooked
    try:
        iters = jl.sweep(fn, jax.random.key(2), lanes, chunk_size=lanes, progress=False)
    finally:
        ilmpc.ILMPCRunner._solve = solve
        # the hooked program stays in jax's caches (keyed by the same plant and controller),
        # and a later closed loop would run its callback at every lane-step
        jax.clear_caches()
    data = {name: np.stack([s[i] for s in store]) for i, name in enumerate(("t", "f", "lo", "hi", "y0"))}
    return plant, ctrl, data, np.asarray(iters)


def groups(data, lanes: int, N: int):
    """The recorded QPs as (t, f, lo, hi, y0) groups of ``lanes`` right-hand sides."""
    out = []
    for t in range(N):
        idx = np.flatnonzero(data["t"] == t)
        for g in range(len(idx) // lanes):
            ii = idx[g * lanes:(g + 1) * lanes]
            out.append((jnp.asarray(t), *(jnp.asarray(data[k][ii]) for k in ("f", "lo", "hi", "y0"))))
    return out


def _replicated(qp, n, rng):
    """One QP's (f, y0) over n lanes, f perturbed by 1e-3 relative: (fs (n, n_z), ys (n, m))."""
    f, _, _, y0 = qp
    fs = jnp.asarray(np.asarray(f) * (1 + 1e-3 * rng.standard_normal((n, f.shape[0]))))
    return fs, jnp.asarray(np.tile(np.asarray(y0), (n, 1)))


def _one_tier(fac, qp, k_max, max_iter):
    """The jitted solve of the replicated QP over its lanes, one tier."""
    _, lo, hi, _ = qp
    return jax.jit(jax.vmap(lambda g, y: solve_dual(fac, g, lo, hi, y, k_max=k_max,
                                                    max_iter=max_iter)))


def per_lane_iteration(fac, qp, sizes, lane_counts, repeats):
    """µs per lane and iteration of ``solve_dual`` (one tier) on one QP replicated over L
    lanes: (full − max_iter=0) / (iterations − 1) / L, medians of interleaved calls.
    Returns [(L, iterations, µs per lane-iteration, µs per lane at max_iter=0)]."""
    rng = np.random.default_rng(0)
    rows = []
    for n in lane_counts:
        fs, ys = _replicated(qp, n, rng)
        fns = {mi: _one_tier(fac, qp, sizes["k_max"], mi) for mi in (0, sizes["max_iter"])}
        its = int(np.asarray(fns[sizes["max_iter"]](fs, ys)[3]).max())
        jax.block_until_ready(fns[0](fs, ys))
        ts = {mi: [] for mi in fns}
        for _ in range(repeats):
            for mi, fn in fns.items():
                t0 = time.perf_counter()
                jax.block_until_ready(fn(fs, ys))
                ts[mi].append(time.perf_counter() - t0)
        t0, tf = (float(np.median(ts[mi])) for mi in fns)
        rows.append((n, its, (tf - t0) / max(its - 1, 1) / n * 1e6, t0 / n * 1e6))
    return rows


def xla_passes(fn, args, calls: int = 10, top: int = 12):
    """The fused XLA passes (thunks) that take the most time in ``fn(*args)``: a
    ``jax.profiler`` trace of ``calls`` calls; [(name, µs per call, runs per call)], or None
    where the profiler wrote no trace."""
    jax.block_until_ready(fn(*args))
    traced = thunk_times(fn, args, calls, skip=EXECUTOR)   # a while loop's row: its body
    if traced is None:
        return None
    dur, runs = traced
    return [(k, v / calls, runs[k] / calls) for k, v in dur.most_common(top)]


def step_solve(fac_all, kw):
    """One recorded step's vmapped solve, (t, f, lo, hi, y0) → (x, y, ok, iterations) over
    the lanes, with step t's factors of the stacked ``fac_all``; ``kw``: solve_dual's sizes,
    and ``cold=True`` for an empty warm set (y0 ignored)."""
    kw = dict(kw)
    cold = kw.pop("cold", False)

    def step(t, f, lo, hi, y0):
        fac = jax.tree.map(lambda a: a[t], fac_all)
        one = lambda f, lo, hi, y0: solve_dual(fac, f, lo, hi, None if cold else y0, **kw)
        return jax.vmap(one)(f, lo, hi, y0)
    return step


def in_program(plant, ctrl, fac_all, sizes, data, L: int, K: int, repeats: int):
    """The captured QPs solved inside one program (a ``lax.scan`` over the K·N steps of L
    lanes, each step's factors indexed in it, as the closed loop does), and the closed loop
    itself (``jl.sweep`` of the captured realisations, one chunk of L), timed in interleaved
    rounds: a jitted call per step (the table above) also pays a per-call cost that grows with
    the size of the compiled program, branches not taken included, which the closed loop pays
    once per chunk. Variants: the loop's solve from its time-shifted warm start; from an
    oracle warm start (each lane's own answer, so that no working-set change is made); that
    with ``max_iter=0`` at the first capacity (the oracle's set built, solved and tested, no
    loop); and from an empty set with ``max_iter=0`` (what every lane pays, whatever its set).
    Returns {variant: µs per lane-step (median)}, with the closed loop's under "closed loop"."""
    N = ctrl.N
    n_steps = K * N
    ts = jnp.asarray(np.asarray(data["t"]).reshape(n_steps, L)[:, 0])
    qp = [jnp.asarray(np.asarray(data[k]).reshape(n_steps, L, -1)) for k in ("f", "lo", "hi", "y0")]

    def make(kw):
        step = step_solve(fac_all, kw)

        @jax.jit
        def run(ts, f, lo, hi, y0):
            def body(acc, a):
                x, y, ok, it = step(*a)
                return acc + jnp.sum(x), (y, ok, it)
            return lax.scan(body, jnp.zeros(()), (ts, f, lo, hi, y0))
        return run

    loop = make(sizes)
    _, (y_star, ok, _) = loop(ts, *qp)
    if not bool(np.all(np.asarray(ok))):
        print("(some captured QPs were not accepted: the oracle rows below start from them too)")
    first = sizes.get("k_first") or sizes["k_max"]
    bare = make(dict(k_max=first, max_iter=0))
    oracle = [*qp[:3], y_star]
    variants = {
        "as in the loop": (loop, qp),
        "oracle warm start, as in the loop": (loop, oracle),
        "oracle warm start, max_iter=0": (bare, oracle),
        "empty set, max_iter=0": (make(dict(k_max=first, max_iter=0, cold=True)), qp),
    }
    fn = lambda k, p: jl.simulate(plant, ctrl, K, k).iterations
    calls = {"closed loop": lambda: jl.sweep(fn, jax.random.key(2), L, chunk_size=L, progress=False)}
    calls.update({name: (lambda f=f, a=a: f(ts, *a)) for name, (f, a) in variants.items()})
    for call in calls.values():
        jax.block_until_ready(call())
    times = {name: [] for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(call())
            times[name].append((time.perf_counter() - t0) / (n_steps * L) * 1e6)
    return {name: float(np.median(v)) for name, v in times.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lanes", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    K, L = 3, args.lanes
    t0 = time.perf_counter()
    plant, ctrl, data, iters = capture(L, K)
    print(f"captured {len(data['t'])} lane-step QPs in {time.perf_counter() - t0:.0f} s")
    runner = ctrl.prepare()
    fac_all = runner.dual
    sizes = runner.dual_sizes()    # as the closed loop's solve passes them
    k_max, budget, k_wide = sizes["k_max"], sizes["max_iter"], sizes["k_wide"]
    first = sizes.get("k_first") or k_max   # the capacity most steps start on
    variants = {
        "as in the loop": sizes,
        "warm set only (max_iter=0)": dict(k_max=first, max_iter=0),
        "empty set only (y0 = None, max_iter=0)": dict(k_max=first, max_iter=0, cold=True),
        "cold start (y0 = None)": dict(sizes, cold=True),
    }

    def make(kw):
        return jax.jit(step_solve(fac_all, kw))

    gs = groups(data, L, ctrl.N)
    steps = {name: make(kw) for name, kw in variants.items()}
    stats = {}
    for name, step in steps.items():
        res = [step(*g) for g in gs]
        stats[name] = (np.mean([np.asarray(r[2]) for r in res]),
                       np.mean([np.asarray(r[3]).max() for r in res]))

    def timed(step):
        t0 = time.perf_counter()
        for g in gs:
            out = step(*g)
        jax.block_until_ready(out)
        return (time.perf_counter() - t0) / (len(gs) * L) * 1e6

    times = {name: [] for name in steps}
    for _ in range(args.repeats):
        for name, step in steps.items():
            times[name].append(timed(step))
    med = {name: float(np.median(v)) for name, v in times.items()}

    print(f"\nch4-example1, {L} lanes, K = {K}: jl.qp.dual.solve_dual alone on the loop's QPs "
          f"(capacities {first} → {k_max} → {k_wide}, budget {budget}; the max_iter=0 rows at "
          f"{first} alone; {len(gs)} vmapped steps)")
    print("| variant | µs per lane-step | accepted | slowest lane's iterations (mean over steps) |")
    print("|---|---:|---:|---:|")
    for name in steps:
        print(f"| {name} | {med[name]:.2f} | {stats[name][0]:.4f} | {stats[name][1]:.2f} |")
    loop, warm = med["as in the loop"], med["warm set only (max_iter=0)"]
    empty = med["empty set only (y0 = None, max_iter=0)"]
    print(f"→ of {loop:.2f} µs: the iterations and climbs {loop - warm:.2f} ({(loop - warm) / loop:.0%}), "
          f"building the warm set's (M_SS)⁻¹ {warm - empty:.2f} ({(warm - empty) / loop:.0%}), "
          f"and {empty:.2f} ({empty / loop:.0%}) that every lane pays with an empty set "
          "(x_u, the set's solution and next change, the KKT test)")
    it = iters.astype(float)                       # (lanes, K, N), as the sweep recorded them
    inp = in_program(plant, ctrl, fac_all, sizes, data, L, K, args.repeats)
    closed, qp_loop = inp["closed loop"], inp["as in the loop"]
    print(f"\nin one program (lax.scan over the {K * ctrl.N} captured steps of {L} lanes, one "
          f"device) against the closed loop itself (jl.sweep, {L} realisations, one chunk), "
          f"{args.repeats} interleaved rounds")
    print("| variant | µs per lane-step | of the closed loop's lane-step | of 'as in the loop' |")
    print("|---|---:|---:|---:|")
    for name, us in inp.items():
        print(f"| {name} | {us:.2f} | {us / closed:.2f} | {us / qp_loop:.2f} |")
    # the QP's share of the closed loop: its time in one program, at most the loop's own
    share = min(qp_loop, closed)
    for name in ("oracle warm start, max_iter=0", "empty set, max_iter=0"):
        r = inp[name] / qp_loop
        print(f"→ with its QP at '{name}' ({r:.2f} of its time as in the loop) the closed loop "
              f"would be at most {closed / (closed - share * (1 - r)):.2f}× faster")
    print("iterations per lane-step by batch (1 = the warm set was optimal): mean "
          + ", ".join(f"{v:.2f}" for v in it.mean(axis=(0, 2)))
          + "; slowest of the lanes, mean over steps "
          + ", ".join(f"{v:.2f}" for v in it.max(axis=0).mean(axis=1))
          + "; share ending at the warm set "
          + ", ".join(f"{v:.0%}" for v in (it <= 1).mean(axis=(0, 2))))

    # the captured lane with the most iterations that one tier accepts, replicated
    single = make(dict(k_max=k_max, max_iter=budget))
    best = None
    for g in gs:
        _, _, ok, its = single(*g)
        its = np.where(np.asarray(ok), np.asarray(its), -1)
        if best is None or its.max() > best[0]:
            best = (int(its.max()), g, int(its.argmax()))
    n_it, g, lane = best
    fac = jax.tree.map(lambda a: a[g[0]], fac_all)
    qp = tuple(a[lane] for a in g[1:])
    rows = per_lane_iteration(fac, qp, sizes, sorted({16, 64, L, 4 * L}), 2 * args.repeats + 1)
    print(f"\nper lane and iteration: the captured lane with the most iterations at one tier "
          f"(t = {int(g[0])}, {n_it} iterations, warm set of "
          f"{int(np.sum(np.asarray(qp[3]) != 0))} rows), replicated over L lanes")
    print("| lanes L | iterations | µs per lane-iteration | µs per lane at max_iter=0 |")
    print("|---:|---:|---:|---:|")
    for n, its, per_it, base in rows:
        print(f"| {n} | {its} | {per_it:.2f} | {base:.2f} |")
    passes = xla_passes(_one_tier(fac, qp, k_max, budget), _replicated(qp, L, np.random.default_rng(0)))
    if passes is None:
        print("no profiler trace was written: the XLA pass split is not available here")
        return
    print(f"\nXLA passes of that solve at {L} lanes (jax.profiler trace, 10 calls; a while "
          "loop's row holds its whole body, nested loops and passes have rows of their own)")
    print("| pass (thunk) | µs per call | runs per call |")
    print("|---|---:|---:|")
    for name, us, runs in passes:
        print(f"| {name} | {us:.1f} | {runs:.1f} |")


if __name__ == "__main__":
    main()
