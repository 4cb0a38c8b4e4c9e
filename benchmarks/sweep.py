"""Monte-Carlo closed-loop throughput of jl.sweep vs a NumPy + OSQP per-step loop.

For two configurations — ``ch2-case2`` (constrained MIMO, (2.68)-(2.71)) and
``ch4-example1`` (PTP ILMPC, (4.69)-(4.72) with output bounds) — this prints:

* batch simulations per second (realisations × batches / wall time) of
  ``jl.sweep(simulate)`` with 1, 64, 256 and 1024 realisations (jl.sweep's
  automatic chunks, all devices), and of the NumPy + OSQP reference (benchmarks/numpy_osqp_reference.py,
  same controller; its rate does not depend on the number of realisations, it
  loops), median of repeats, with the ratio; also per CPU-second of the process
  (robust to other processes sharing the cores);
* compile time of the jitted sweep (first call minus a warm call), separately;
* the cost of one tuning gradient (value_and_grad of the mean tracking loss over
  8 realisations w.r.t. the weights) relative to one forward evaluation, and with
  tune's per-batch ``jax.checkpoint`` (time, XLA temp memory, gradient difference);
* the maximum trajectory difference between jl.simulate and the reference.

Usage: ``python benchmarks/sweep.py [--quick]``; the full table is also written to
``benchmarks/results_sweep.txt`` (``--quick`` only prints, unless ``--out`` is given).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from numpy_osqp_reference import ReferenceILMPC  # noqa: E402

import jilmpc as jl  # noqa: E402


def ch2_case2():
    """(2.68)-(2.71): MIMO, -15 ≤ u ≤ 15, |δu| ≤ 5, p = 60, m = 8, W = 0.005; d in batch 11."""
    N = 100
    num = [[[1.9], [1.4]], [[1.2], [2.3]]]
    den = [[[240, 31, 1], [130, 23, 1]], [[180, 28, 1], [96, 20, 1]]]
    plant = jl.LinearPlant((num, den, 1.0), N=N, disturbances=(
        jl.Disturbance(1.0, at=30, through=([3.0], [200.0, 30.0, 1.0]), batches=11),),
        noise=jl.Noise(Qx=1e-6, Rn=1e-4))
    model = jl.tf2ss([[[2.3], [1.7]], [[1.7], [2.8]]],
                     [[[300, 35, 1], [110, 21, 1]], [[225, 30, 1], [117, 22, 1]]], 1.0)
    t = np.arange(1, N + 1)
    r = np.stack([1.0 - np.exp(-t / 10.0), 0.5 * (1.0 - np.exp(-t / 15.0))], axis=1)
    ctrl = jl.ILMPC(model, reference=r, p=60, m=8, Q=1.0, W=0.005, u_bounds=(-15.0, 15.0),
                    du_bounds=(-5.0, 5.0), noise=jl.Noise(Qx=0.01, Qu=0.01, Rn=1e-4))
    return plant, ctrl, "W"


def ch4_example1():
    """(4.69)-(4.72): PTP ILMPC, points (20, 0) … (100, 0), p0 = 100, m0 = 20, output bounds."""
    N = 100
    plant = jl.LinearPlant(([2.5], [300.0, 35.0, 1.0], 1.0), N=N, disturbances=(
        jl.Disturbance(5.0, at=35, through=([1.0], [5.0, 1.0]), batches=[14, 15]),),
        noise=jl.Noise(Qx=1e-6, Rn=1e-4))
    model = jl.tf2ss([1.5], [270.0, 33.0, 1.0], 1.0)
    pts = [[(20, 0.0), (40, 5.0), (60, -3.0), (70, -3.0), (80, 3.0), (100, 0.0)]]
    ctrl = jl.ILMPC(model, points=pts, N=N, p=100, m=20, Q=1.0, S=1e-6, R=1e-4, P=1e-4, E=1e4,
                    u_bounds=(-20.0, 20.0), y_bounds=(-3.5, 5.5),
                    noise=jl.Noise(Qx=[0.1, 0.1], Qu=1e-3, Rn=1e-3))
    return plant, ctrl, "R"


class _quiet_stdout:
    """Silence OSQP's C-level prints (file descriptor 1) inside the block."""

    def __enter__(self):
        sys.stdout.flush()
        self.saved = os.dup(1)
        self.null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(self.null, 1)

    def __exit__(self, *exc):
        os.dup2(self.saved, 1)
        os.close(self.null)
        os.close(self.saved)


def _median_time(fn, repeats: int, cpu: bool = False):
    """Median wall time of ``repeats`` calls (and, with ``cpu``, the median process CPU
    time: all threads, less sensitive than wall time to other processes on the cores)."""
    ts, cs = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    return (statistics.median(ts), statistics.median(cs)) if cpu else statistics.median(ts)


def bench(name, build, sizes, K, ref_real, repeats, lines, full_grad=True):
    plant, ctrl, wname = build()
    key = jax.random.key(0)

    # agreement with the reference, same keys
    ref = ReferenceILMPC(ctrl)
    rec = jl.simulate(plant, ctrl, K, key)
    with _quiet_stdout():
        out = ref.run(plant, K, key)
    dy = float(np.max(np.abs(np.asarray(rec.y) - out["y"])))
    du = float(np.max(np.abs(np.asarray(rec.u) - out["u"])))
    u_scale = float(np.max(np.abs(out["u"])))

    # reference throughput (loops: rate independent of the number of realisations)
    keys = jax.random.split(jax.random.key(1), ref_real)
    t_ref, c_ref = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        with _quiet_stdout():
            for k in keys:
                ref.run(plant, K, k)
        t_ref.append(time.perf_counter() - t0)
        c_ref.append(time.process_time() - c0)
    ref_rate = ref_real * K / statistics.median(t_ref)
    ref_cpu_rate = ref_real * K / statistics.median(c_ref)

    fn = lambda k, p: jl.simulate(plant, ctrl, K, k).error_norm
    rows = []
    for n in sizes:
        # jl.sweep's automatic chunks (memory budget; at most 256 realisations per CPU chunk)
        call = lambda n=n: jl.sweep(fn, jax.random.key(2), n, progress=False)
        t0 = time.perf_counter()
        call()
        first = time.perf_counter() - t0
        warm, cpu = _median_time(call, repeats if n <= 256 else 1, cpu=True)
        rows.append((n, n * K / warm, n * K / cpu, first - warm))

    # tuning gradient vs forward (8 realisations)
    loss = jl.closed_loop_loss(lambda w: jl.with_weights(ctrl, **{wname: w}), plant, K,
                               n_realisations=8)
    w0 = jnp.asarray(float(np.asarray(getattr(ctrl, wname))[0, 0]) or 1e-3)
    f = jax.jit(loss)
    g = jax.jit(jax.value_and_grad(loss))
    t0 = time.perf_counter()
    jax.block_until_ready(f(w0, key))
    cf = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(g(w0, key))
    cg = time.perf_counter() - t0
    tf = _median_time(lambda: f(w0, key), repeats)
    tg = _median_time(lambda: g(w0, key), repeats)
    remat_line = None
    if full_grad:  # tune's memory-bounded loss: jax.checkpoint per batch (simulate(remat=True))
        loss_r = jl.closed_loop_loss(lambda w: jl.with_weights(ctrl, **{wname: w}), plant, K,
                                     n_realisations=8, remat="batch")
        cg_r = jax.jit(jax.value_and_grad(loss_r)).lower(w0, key).compile()
        cg_0 = g.lower(w0, key).compile()
        tr = _median_time(lambda: cg_r(w0, key), repeats)
        vr, gr = cg_r(w0, key)
        v0, g0 = g(w0, key)
        remat_line = (f"  with remat='batch': value_and_grad {tr * 1e3:.1f} ms → ratio {tr / tf:.2f}; "
                      f"XLA temp memory {cg_r.memory_analysis().temp_size_in_bytes / 2**20:.1f} MiB "
                      f"vs {cg_0.memory_analysis().temp_size_in_bytes / 2**20:.1f} MiB without; "
                      f"|Δgrad|/|grad| = {abs(float(gr) - float(g0)) / abs(float(g0)):.1e}")

    lines.append(f"\n## {name}: N = {ctrl.N}, K = {K} batches per realisation, n_z = {ctrl.n_z}, "
                 f"{ctrl.n_rows} constraint rows, blocks {ctrl.blocks}")
    lines.append(f"max |y_jl − y_ref| = {dy:.2e}, max |u_jl − u_ref| = {du:.2e} "
                 f"(relative to max |u| = {u_scale:.3g}: {du / u_scale:.1e}; K = {K}, key 0)")
    lines.append(f"NumPy + OSQP reference: {ref_rate:10.1f} batch sims/s, {ref_cpu_rate:.1f} per "
                 f"CPU-second (median of {repeats} runs of {ref_real} realisations)")
    lines.append("| realisations | jl.sweep batch sims/s | × reference | sims per CPU-s | "
                 "× reference (CPU) | compile (s) |")
    lines.append("|---:|---:|---:|---:|---:|---:|")
    for n, rate, crate, comp in rows:
        lines.append(f"| {n} | {rate:,.1f} | {rate / ref_rate:,.1f} | {crate:,.1f} | "
                     f"{crate / ref_cpu_rate:,.1f} | {comp:.1f} |")
    lines.append(f"tuning gradient ({wname}, 8 realisations): value_and_grad {tg * 1e3:.1f} ms vs "
                 f"forward {tf * 1e3:.1f} ms → ratio {tg / tf:.2f}; compile {cg:.1f} s vs {cf:.1f} s")
    if remat_line:
        lines.append(remat_line)
    return {"dy": dy, "du": du, "ref_rate": ref_rate, "rows": rows, "grad_ratio": tg / tf}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="sizes 1, 64; K = 2, fewer repeats, no remat gradient (a few minutes)")
    ap.add_argument("--out", default=None,
                    help="results file (default benchmarks/results_sweep.txt; none with --quick)")
    ap.add_argument("--only", nargs="+", choices=["ch2-case2", "ch4-example1"])
    ap.add_argument("--sizes", nargs="+", type=int, help="realisation counts (default 1 64 256 1024)")
    ap.add_argument("--append", action="store_true", help="append to --out instead of replacing it")
    args = ap.parse_args(argv)
    sizes = (1, 64) if args.quick else (1, 64, 256, 1024)
    if args.sizes:
        sizes = tuple(args.sizes)
    K = 2 if args.quick else 3
    repeats = 2 if args.quick else 3
    ref_real = 1 if args.quick else 2
    dev = jax.devices()
    lines = [f"# benchmarks/sweep.py{' --quick' if args.quick else ''}",
             f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, "
             f"jax {jax.__version__} on {dev[0].platform} × {len(dev)} ({dev[0].device_kind})",
             "batch sims/s = realisations × batches / wall time (median of warm calls; one warm "
             "call at 1024 realisations); per CPU-s: / process CPU time (all threads); "
             "jl.sweep's automatic chunks (≤ 256 realisations per CPU chunk); "
             "compile = first call − warm call"]
    cases = {"ch2-case2": ch2_case2, "ch4-example1": ch4_example1}
    if args.out is None and not args.quick:
        args.out = str(Path(__file__).with_name("results_sweep.txt"))
    prev = (Path(args.out).read_text() if args.out and args.append and Path(args.out).exists()
            else "")
    for name, build in cases.items():
        if args.only and name not in args.only:
            continue
        bench(name, build, sizes, K, ref_real, repeats, lines, full_grad=not args.quick)
        if args.out:
            Path(args.out).write_text(prev + "\n".join(lines) + "\n")  # partial results survive
    print("\n".join(lines))


if __name__ == "__main__":
    main()
