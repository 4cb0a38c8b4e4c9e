"""Monte-Carlo closed-loop speed of jl.sweep against NumPy per-step loops, and its floor.

For two configurations — ``ch2-case2`` (constrained MIMO, (2.68)-(2.71)) and
``ch4-example1`` (PTP ILMPC, (4.69)-(4.72) with output bounds) — this prints:

* batch simulations per second (realisations × batches / wall time) and the lane-step
  time (one realisation, one time step) of ``jl.sweep(simulate)`` at 1, 64, 256 and
  1024 realisations (jl.sweep's automatic chunks, all devices), against two NumPy
  per-step loops of the same controller: NumPy + daqp (benchmarks/numpy_daqp_reference.py,
  the reference) and NumPy + OSQP (benchmarks/numpy_osqp_reference.py); both loop, so
  their rates do not depend on the number of realisations; compile time separately;
* the daqp loop's time split: daqp's own solve time (C) against the rest of the loop,
  and jl's lane-step time over daqp's solve time of the same QP;
* a floor per case: the FLOPs of the minimal per-lane-step work (forming f from the
  design maps, one solve with a precomputed H_t⁻¹, one product A_t z) over the float64
  GEMM rate measured in this run, and the measured lane-step time over it;
* a profile per phase: the same sweep with the QP removed (the controller without
  bounds) and with the plant alone (open-loop batches), as lane-step times;
* the cost of one tuning gradient (value_and_grad of jl.closed_loop_loss, 8
  realisations, w.r.t. one weight) relative to one evaluation of the loss: by the default
  (gradient="auto", forward mode for one entry), by reverse mode, and by reverse mode with
  the per-batch ``jax.checkpoint`` (time, XLA temp memory, gradient difference);
* a weight sweep: 64 settings (R × P, 8 × 8) × 4 realisations of ch4-example1 by
  ``jl.sweep`` over a ``jl.grid`` (each lane its own H), against the daqp loop over
  the same settings (its per-setting design and solver set-up included);
* the lane-step time of ch4-example4 (the nonlinear reactor, diffrax in the loop) at
  1, 64 and 256 realisations;
* the maximum trajectory difference between jl.simulate and each reference.

jl.sweep runs on ``--cpu-devices`` CPU devices (default one per core, set by
``jax_num_cpu_devices`` before the first array; jl.sweep gives each device its own slice of
a chunk), and each case's table and the goals also give the lane-step time on one device.

Usage: ``python benchmarks/sweep.py [--quick]``; the full output is also written to
``benchmarks/results_sweep.txt`` (``--quick``: tiny sizes, a smoke run of every part,
only printed unless ``--out`` is given). An existing results file is replaced only after a
yes at the terminal or with ``--force``. Times are medians of repeats in one process, each
of at least 3 calls and of as many more as sum to 2 s. The goals' ratios against daqp are
also measured paired: 7 rounds, each timing jl.sweep and the daqp loop one after the other
(so the machine's speed, which drifts over the minutes of a run, is the same for both), with
the median and range of the rounds' ratios.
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
import jax.numpy as jnp
import numpy as np
from numpy_daqp_reference import DaqpReference
from numpy_osqp_reference import ReferenceILMPC

import jilmpc as jl
from jilmpc.plants import SemiBatchReactor, open_loop
from jilmpc_experiments import ch4_example4 as ex4

jax.config.update("jax_enable_x64", True)


def ch2_case2(bounds: bool = True):
    """(2.68)-(2.71): MIMO, -15 ≤ u ≤ 15, |δu| ≤ 5, p = 60, m = 8, W = 0.005; d in batch 11.

    ``bounds=False``: the same controller without constraints (no QP; the phase profile).
    """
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
    lims = dict(u_bounds=(-15.0, 15.0), du_bounds=(-5.0, 5.0)) if bounds else {}
    ctrl = jl.ILMPC(model, reference=r, p=60, m=8, Q=1.0, W=0.005,
                    noise=jl.Noise(Qx=0.01, Qu=0.01, Rn=1e-4), **lims)
    return plant, ctrl, "W"


def ch4_example1(bounds: bool = True):
    """(4.69)-(4.72): PTP ILMPC, points (20, 0) … (100, 0), p0 = 100, m0 = 20, output bounds.

    ``bounds=False``: the same controller without constraints (no QP; the phase profile).
    """
    N = 100
    plant = jl.LinearPlant(([2.5], [300.0, 35.0, 1.0], 1.0), N=N, disturbances=(
        jl.Disturbance(5.0, at=35, through=([1.0], [5.0, 1.0]), batches=[14, 15]),),
        noise=jl.Noise(Qx=1e-6, Rn=1e-4))
    model = jl.tf2ss([1.5], [270.0, 33.0, 1.0], 1.0)
    pts = [[(20, 0.0), (40, 5.0), (60, -3.0), (70, -3.0), (80, 3.0), (100, 0.0)]]
    lims = dict(u_bounds=(-20.0, 20.0), y_bounds=(-3.5, 5.5)) if bounds else {}
    ctrl = jl.ILMPC(model, points=pts, N=N, p=100, m=20, Q=1.0, S=1e-6, R=1e-4, P=1e-4, E=1e4,
                    noise=jl.Noise(Qx=[0.1, 0.1], Qu=1e-3, Rn=1e-3), **lims)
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


def _more(ts, repeats: int, min_time: float) -> bool:
    """Another timed call: fewer than ``repeats`` so far, or their sum below ``min_time``
    seconds (at most 200 calls)."""
    return len(ts) < repeats or (sum(ts) < min_time and len(ts) < 200)


def _median_time(fn, repeats: int, cpu: bool = False, min_time: float = 0.0):
    """Median wall time of at least ``repeats`` calls, and more until they sum to
    ``min_time`` seconds (at most 200: a median of 3 short calls moves with every stall of
    the machine), and, with ``cpu``, the median process CPU time (all threads, less
    sensitive than wall time to other processes on the cores)."""
    ts, cs = [], []
    while _more(ts, repeats, min_time):
        c0, t0 = time.process_time(), time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    return (statistics.median(ts), statistics.median(cs)) if cpu else statistics.median(ts)


def gemm_rate(m: int, k: int, n: int, repeats: int = 5) -> float:
    """float64 FLOP/s of a dense (m × k)(k × n) product: the best of NumPy (BLAS) and a
    jitted jnp.dot, each the median of ``repeats`` timings of a loop of products."""
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((m, k)), rng.standard_normal((k, n))
    reps = max(1, int(2e8 / (2 * m * k * n)))
    dot = jax.jit(lambda a, b: a @ b)
    ja, jb = jnp.asarray(a), jnp.asarray(b)
    jax.block_until_ready(dot(ja, jb))

    def loop(f, x, y):
        def run():
            for _ in range(reps):
                out = f(x, y)
            return out
        return run

    t = min(_median_time(loop(np.dot, a, b), repeats), _median_time(loop(dot, ja, jb), repeats))
    return 2.0 * m * k * n * reps / t


def floor_flops(ctrl) -> dict:
    """FLOPs of the minimal per-lane-step work at the widest t: f = Σ_n M_n v_n over the
    design maps, z = H_t⁻¹ f with H_t⁻¹ precomputed, A_t z."""
    _, mats, _, Acon, _ = ctrl.design()
    nz = ctrl.n_z
    n_in = sum(int(np.asarray(mats[n]).shape[2]) for n in ("e", "x", "du", "um", "ul", "d"))
    m = int(np.asarray(Acon).shape[1]) if ctrl.constrained else 0
    return {"f": 2 * nz * n_in, "solve": 2 * nz * nz, "Az": 2 * m * nz, "n_in": n_in,
            "total": 2 * nz * n_in + 2 * nz * nz + 2 * m * nz}


def _sweep_rates(fn, sizes, repeats, steps, key=2, repeat_up_to=256, one_device=False,
                 min_time=0.0):
    """[(n, batch sims/s, per CPU-s, compile s, lane-step s, lane-step s on one device)] of
    jl.sweep(fn) at each n (all devices; with ``one_device`` and more than one device, also
    on ``jax.devices()[:1]``, else None), and the output of the first call; ``steps``:
    (batches, N) of one realisation; one warm call (not the median of ``repeats``) above
    ``repeat_up_to`` realisations (and at most ``min_time`` s of calls, :func:`_median_time`)."""
    K, N = steps
    rows, out0 = [], None
    for n in sizes:
        reps, least = (repeats, min_time) if n <= repeat_up_to else (1, 0.0)
        call = lambda n=n, d=None: jl.sweep(fn, jax.random.key(key), n, devices=d, progress=False)
        t0 = time.perf_counter()
        out = call()
        first = time.perf_counter() - t0
        out0 = out if out0 is None else out0
        warm, cpu = _median_time(call, reps, cpu=True, min_time=least)
        one = None
        if one_device and len(jax.devices()) > 1 and n <= repeat_up_to:
            d1 = jax.devices()[:1]
            call(n, d1)
            one = _median_time(lambda n=n, d1=d1, call=call: call(n, d1), reps,
                               min_time=least) / (n * K * N)
        rows.append((n, n * K / warm, n * K / cpu, first - warm, warm / (n * K * N), one))
    return rows, out0


def _ref_rate(ref, plant, K, n_real, repeats, min_time=0.0):
    """Median batch sims/s of at least ``repeats`` runs of a reference loop over ``n_real``
    realisations, and more until they sum to ``min_time`` s (and, for daqp, the fraction of
    its wall time in daqp's own solve and in the solve call)."""
    keys = jax.random.split(jax.random.key(1), n_real)
    ts, split = [], []
    while _more(ts, repeats, min_time):
        if isinstance(ref, DaqpReference):
            ref.reset_timers()
        t0 = time.perf_counter()
        with _quiet_stdout():
            for k in keys:
                ref.run(plant, K, k)
        ts.append(time.perf_counter() - t0)
        if isinstance(ref, DaqpReference):
            split.append((ref.solve_time / ts[-1], ref.qp_wall / ts[-1],
                          ref.solve_time / max(ref.n_qp, 1), ref.iterations / max(ref.n_qp, 1)))
    i = int(np.argsort(ts)[len(ts) // 2])
    return n_real * K / ts[i], (split[i] if split else None)


def _check(y, u, out):
    """max |Δy|, max |Δu| of one realisation against a reference's run."""
    return float(np.max(np.abs(y - out["y"]))), float(np.max(np.abs(u - out["u"])))


def bench(name, build, sizes, K, ref_real, repeats, lines, *, full_grad=True, profile_n=256,
          rate=None, min_time=0.0, rounds=0):
    plant, ctrl, wname = build()
    key = jax.random.key(0)
    N = ctrl.N

    def fn(k, p):
        rec = jl.simulate(plant, ctrl, K, k)
        return rec.y, rec.u

    rows, (ys, us) = _sweep_rates(fn, sizes, repeats, (K, N), one_device=True,
                                  min_time=min_time)

    # agreement of the sweep's realisation 0 with both references, same key
    k0 = jax.random.split(jax.random.key(2), sizes[0])[0]
    daqp_ref, osqp_ref = DaqpReference(ctrl, cold=True), ReferenceILMPC(ctrl)
    d_dy, d_du = _check(ys[0], us[0], daqp_ref.run(plant, K, k0))
    t_cold = daqp_ref.cold_time / daqp_ref.n_qp  # the same QPs solved from scratch
    daqp_ref.cold = False
    with _quiet_stdout():
        o_dy, o_du = _check(ys[0], us[0], osqp_ref.run(plant, K, k0))
    u_scale = float(np.max(np.abs(us[0])))

    daqp_rate, (f_solve, f_call, t_qp, it_qp) = _ref_rate(daqp_ref, plant, K, ref_real, repeats,
                                                          min_time)
    osqp_rate, _ = _ref_rate(osqp_ref, plant, K, ref_real, repeats, min_time)

    # floor: minimal per-lane-step FLOPs over the GEMM rate of the lane-batched f product
    fl = floor_flops(ctrl)
    g_rate = gemm_rate(256, fl["n_in"], ctrl.n_z) if rate is None else rate
    floor_s = fl["total"] / g_rate

    # phase profile: without the QP (no bounds), the plant alone (open-loop batches)
    prof = None
    if profile_n:
        _, ctrl_free, _ = build(bounds=False)
        fn_free = lambda k, p: jl.simulate(plant, ctrl_free, K, k).error_norm
        u0 = jnp.zeros((N, plant.n_u))

        def fn_plant(k, p):
            ks = jax.random.split(k, K + 1)
            return jnp.stack([open_loop(plant, u0, ks[b], b)[0][-1, 0] for b in range(1, K + 1)])

        known = {r[0]: r[4] for r in rows}
        prof = [known[profile_n] if f is fn and profile_n in known
                else _sweep_rates(f, (profile_n,), repeats, (K, N), min_time=min_time)[0][0][4]
                for f in (fn, fn_free, fn_plant)]

    # tuning gradient vs forward (8 realisations)
    tg = tf = None
    remat_line = None
    if full_grad:
        # the default gradient (gradient="auto": forward mode for this one weight entry) and
        # reverse mode's, both against the same forward
        loss = jl.closed_loop_loss(lambda w: jl.with_weights(ctrl, **{wname: w}), plant, K,
                                   n_realisations=8)
        loss_rev = jl.closed_loop_loss(lambda w: jl.with_weights(ctrl, **{wname: w}), plant, K,
                                       n_realisations=8, gradient="reverse")
        w0 = jnp.asarray(float(np.asarray(getattr(ctrl, wname))[0, 0]) or 1e-3)
        f = jax.jit(loss)
        g = jax.jit(jax.value_and_grad(loss))
        g_rev = jax.jit(jax.value_and_grad(loss_rev))
        t0 = time.perf_counter()
        jax.block_until_ready(f(w0, key))
        cf = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(g(w0, key))
        cg = time.perf_counter() - t0
        tf = _median_time(lambda: f(w0, key), repeats, min_time=min_time)
        tg = _median_time(lambda: g(w0, key), repeats, min_time=min_time)
        jax.block_until_ready(g_rev(w0, key))
        tg_rev = _median_time(lambda: g_rev(w0, key), repeats, min_time=min_time)
        g_fwd = float(g(w0, key)[1])
        g_diff = abs(float(g_rev(w0, key)[1]) - g_fwd) / abs(g_fwd)
        # the ratio once more in rounds, each the forward's median then the gradient's over a
        # quarter of min_time (the machine's speed drifts between the two medians above)
        grad_rounds, rev_rounds = [], []
        for _ in range(rounds):
            tfr = _median_time(lambda: f(w0, key), 1, min_time=min_time / 4)
            grad_rounds.append(_median_time(lambda: g(w0, key), 1, min_time=min_time / 4) / tfr)
            rev_rounds.append(_median_time(lambda: g_rev(w0, key), 1, min_time=min_time / 4) / tfr)
        grad_paired = _spread(grad_rounds) if grad_rounds else None
        rev_paired = _spread(rev_rounds) if rev_rounds else None
        # tune's memory-bounded loss: jax.checkpoint per batch (simulate(remat=True))
        loss_r = jl.closed_loop_loss(lambda w: jl.with_weights(ctrl, **{wname: w}), plant, K,
                                     n_realisations=8, remat="batch")
        cg_r = jax.jit(jax.value_and_grad(loss_r)).lower(w0, key).compile()
        cg_0 = g_rev.lower(w0, key).compile()
        tr = _median_time(lambda: cg_r(w0, key), repeats, min_time=min_time)
        vr, gr = cg_r(w0, key)
        v0, g0 = g_rev(w0, key)
        remat_line = (f"  reverse mode with remat='batch': value_and_grad {tr * 1e3:.1f} ms → ratio "
                      f"{tr / tf:.2f}; XLA temp memory "
                      f"{cg_r.memory_analysis().temp_size_in_bytes / 2**20:.1f} MiB vs "
                      f"{cg_0.memory_analysis().temp_size_in_bytes / 2**20:.1f} MiB without; "
                      f"|Δgrad|/|grad| = {abs(float(gr) - float(g0)) / abs(float(g0)):.1e}")

    at = [r for r in rows if r[0] <= 256][-1]  # the goal's row: 256 realisations (or fewer)
    lane = at[4]
    # the goals' ratios once more from alternating calls (the machine's speed drifts over the
    # minutes between the measurements above): per round, jl.sweep at the goal's row, the
    # daqp loop and one realisation's QPs solved from scratch by daqp
    paired = None
    if rounds:
        cold_ref = DaqpReference(ctrl, cold=True)
        sweep_at = lambda: jl.sweep(fn, jax.random.key(2), at[0], progress=False)
        keys = jax.random.split(jax.random.key(1), ref_real)
        x_daqp, x_cold = [], []
        ref_loop = lambda: [daqp_ref.run(plant, K, k) for k in keys]
        for _ in range(rounds):   # each a median of calls summing to a quarter of min_time
            ts = _median_time(sweep_at, 1, min_time=min_time / 4)
            tr = _median_time(ref_loop, 1, min_time=min_time / 4)
            cold_ref.reset_timers()
            cold_ref.run(plant, K, keys[0])
            x_daqp.append(at[0] * tr / (ref_real * ts))
            x_cold.append(ts / (at[0] * K * N) / (cold_ref.cold_time / cold_ref.n_qp))
        paired = {"x_daqp": _spread(x_daqp), "over_cold": _spread(x_cold), "rounds": rounds}
    lines.append(f"\n## {name}: N = {N}, K = {K} batches per realisation, n_z = {ctrl.n_z}, "
                 f"{ctrl.n_rows} constraint rows, blocks {ctrl.blocks}")
    lines.append(f"trajectories vs jl.sweep's realisation 0 (K = {K}; max |u| = {u_scale:.3g}): "
                 f"NumPy + daqp max |Δy| = {d_dy:.1e}, |Δu| = {d_du:.1e}; "
                 f"NumPy + OSQP |Δy| = {o_dy:.1e}, |Δu| = {o_du:.1e}")
    lines.append(f"NumPy + daqp reference: {daqp_rate:10.1f} batch sims/s (median of ≥ {repeats} runs "
                 f"of {ref_real} realisations, ≥ {min_time:g} s in all); daqp's own solve {100 * f_solve:.1f} % of its wall "
                 f"time, the solve call (update + solve + Python) {100 * f_call:.1f} %, the rest of "
                 f"the loop {100 * (1 - f_call):.1f} %; daqp solve {t_qp * 1e6:.2f} µs per QP "
                 f"({it_qp:.1f} iterations, warm from the previous active set at that t); the same QPs "
                 f"from scratch (daqp.solve, set-up + solve): {t_cold * 1e6:.2f} µs")
    lines.append(f"NumPy + OSQP loop:      {osqp_rate:10.1f} batch sims/s (eps 1e-10, polished)")
    n_dev = len(jax.devices())
    lines.append(f"| realisations | jl.sweep batch sims/s | × daqp loop | × OSQP loop | "
                 f"sims per CPU-s | lane-step (µs), {n_dev} devices | lane-step (µs), 1 device "
                 f"| compile (s) |")
    lines.append("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n, r, cr, comp, ls, one in rows:
        lines.append(f"| {n} | {r:,.1f} | {r / daqp_rate:,.1f} | {r / osqp_rate:,.1f} | "
                     f"{cr:,.1f} | {ls * 1e6:.2f} | {'—' if one is None else f'{one * 1e6:.2f}'} "
                     f"| {comp:.1f} |")
    lines.append(f"lane-step at {at[0]} realisations / daqp's solve of the same QP: "
                 f"{lane / t_qp:.3g} warm, {lane / t_cold:.3g} from scratch "
                 f"(goal ≤ {0.25 if 'ch2' in name else 0.02})")
    if paired:
        (xm, xa, xb), (cm, ca, cb) = paired["x_daqp"], paired["over_cold"]
        lines.append(f"paired ({rounds} rounds, each jl.sweep at {at[0]} realisations and the "
                     f"daqp loop over {ref_real} realisations (medians of calls summing to "
                     f"{min_time / 4:g} s), then one realisation's QPs solved from scratch by "
                     f"daqp): × daqp loop {xm:,.1f} (rounds {xa:,.1f}–"
                     f"{xb:,.1f}); lane-step / daqp's solve from scratch {cm:.3g} ({ca:.3g}–"
                     f"{cb:.3g})")
    lines.append(f"floor: {fl['total']:,} FLOPs per lane-step (f: {fl['f']:,}, H⁻¹ solve: "
                 f"{fl['solve']:,}, A z: {fl['Az']:,}) / {g_rate / 1e9:.2f} GFLOP/s "
                 f"(float64 GEMM 256 × {fl['n_in']} × {ctrl.n_z}, this run) = "
                 f"{floor_s * 1e6:.3f} µs; lane-step / floor = {lane / floor_s:.0f} (goal ≤ 10)")
    if prof:
        full, free, plant_only = prof
        lines.append(f"phase profile ({profile_n} realisations, lane-step µs; variants of the "
                     f"same sweep): whole loop {full * 1e6:.2f}; without the QP (same controller, "
                     f"no bounds: forming f by the unconstrained gains, estimation, plant) "
                     f"{free * 1e6:.2f}; plant alone (open-loop batches) {plant_only * 1e6:.2f} → "
                     f"QP and its bounds {(full - free) * 1e6:.2f} ({100 * (full - free) / full:.0f} %), "
                     f"step forming + estimation {(free - plant_only) * 1e6:.2f} "
                     f"({100 * (free - plant_only) / full:.0f} %), plant + loop "
                     f"{plant_only * 1e6:.2f} ({100 * plant_only / full:.0f} %)")
    if full_grad:
        lines.append(f"tuning gradient ({wname}, 8 realisations; closed_loop_loss's default "
                     f"gradient='auto', here forward mode): value_and_grad {tg * 1e3:.1f} ms "
                     f"vs the loss {tf * 1e3:.1f} ms → ratio {tg / tf:.2f} (goal ≤ 3); compile "
                     f"{cg:.1f} s vs {cf:.1f} s")
        lines.append(f"  reverse mode (gradient='reverse'): value_and_grad {tg_rev * 1e3:.1f} ms → "
                     f"ratio {tg_rev / tf:.2f}; |Δgrad|/|grad| forward vs reverse {g_diff:.1e}")
        if grad_paired:
            gm, ga, gb = grad_paired
            rm, ra, rb = rev_paired
            lines.append(f"  paired ({rounds} rounds, each the loss's, then the forward-mode "
                         f"and the reverse-mode gradient's median of calls summing to "
                         f"{min_time / 4:g} s): ratio {gm:.2f} (rounds {ga:.2f}–{gb:.2f}); "
                         f"reverse {rm:.2f} ({ra:.2f}–{rb:.2f})")
        lines.append(remat_line)
    lane1 = at[5]
    x_daqp1 = None if lane1 is None else 1.0 / (lane1 * N) / daqp_rate  # batch sims/s ratio
    if lane1 is not None:
        lines.append(f"on one device ({at[0]} realisations): lane-step {lane1 * 1e6:.2f} µs, "
                     f"{x_daqp1:,.1f}× the daqp loop, "
                     f"{lane1 / t_cold:.3g} of daqp's solve from scratch, {lane1 / floor_s:.0f}× "
                     f"the floor; {n_dev} devices / 1 device = {lane / lane1:.2f}")
    return {"daqp_rate": daqp_rate, "osqp_rate": osqp_rate, "rows": rows, "lane": lane,
            "lane1": lane1, "x_daqp1": x_daqp1, "t_cold": t_cold, "floor_s": floor_s,
            "lane_over_qp": lane / t_qp, "lane_over_cold": lane / t_cold, "floor_ratio": lane / floor_s,
            "grad_ratio": tg / tf if full_grad else None,
            "grad_paired": grad_paired if full_grad else None,
            "grad_ratio_rev": tg_rev / tf if full_grad else None,
            "grad_paired_rev": rev_paired if full_grad else None,
            "at": at[0], "rate": g_rate, "paired": paired}


def _spread(values):
    """(median, min, max) of a list of per-round ratios."""
    return statistics.median(values), min(values), max(values)


def weight_sweep(n_w, n_real, K, ref_settings, repeats, lines, min_time=0.0, rounds=0):
    """ch4-example1 over an (R, P) grid: jl.sweep over jl.grid against the daqp loop."""
    plant, ctrl, _ = ch4_example1()
    side = int(round(n_w ** 0.5))
    Rs, Ps = np.logspace(-5, -3, side).tolist(), np.logspace(-5, -3, side).tolist()
    grid = jl.grid({"R": Rs, "P": Ps})

    def fn(k, p):
        out = jl.simulate(plant, jl.with_weights(ctrl, R=p["R"], P=p["P"]), K, k)
        return out.y, out.iterations

    sweep_of = lambda params, d=None, c=None: jl.sweep(fn, jax.random.key(3), n_real,
                                                       params=params, devices=d, chunk_size=c,
                                                       progress=False)
    call = lambda: sweep_of(grid)
    t0 = time.perf_counter()
    y, iters = call()
    first = time.perf_counter() - t0
    warm = _median_time(call, repeats, min_time=min_time)
    per_s = lambda t: side * side * n_real * K / t   # batch sims/s of a sweep taking t
    rate = per_s(warm)
    # smaller chunks than jl.sweep's automatic ones for a grid (32 items per device), for
    # comparison: a chunk's steps wait for its hardest settings (jl.sweep's chunk_size)
    small = 8 * len(jax.devices())
    sweep_of(grid, None, small)
    warm_small = _median_time(lambda: sweep_of(grid, None, small), repeats, min_time=min_time)
    warm1 = None
    if len(jax.devices()) > 1:
        d1 = jax.devices()[:1]
        sweep_of(grid, d1)
        warm1 = _median_time(lambda: sweep_of(grid, d1), repeats, min_time=min_time)
    # where the time goes: the settings' design alone (vmapped as jl.sweep runs it), and the
    # same sweep with every setting at the controller's own weights (each lane its own
    # factors, the QPs of the shared-H case); under vmap a step costs its slowest lane's
    # iterations, so their sum over the steps is printed for both
    def factors(r, p):   # what depends on the weights (the rest is shared by the settings)
        run = jl.with_weights(ctrl, R=r, P=p).prepare()
        return run.gains, run.dual.Hinv, run.dual.Linv   # a grid's steps form their own B

    design = jax.jit(jax.vmap(factors))
    rp = (jnp.asarray(grid["R"]), jnp.asarray(grid["P"]))
    jax.block_until_ready(design(*rp))
    t_design = _median_time(lambda: design(*rp), repeats, min_time=min_time)
    own = {"R": np.full(side * side, float(np.ravel(ctrl.R)[0])),
           "P": np.full(side * side, float(np.ravel(ctrl.P)[0]))}
    _, iters_own = sweep_of(own)
    t_own = _median_time(lambda: sweep_of(own), repeats, min_time=min_time)
    slowest = lambda it: int(np.asarray(it).reshape(-1, K, ctrl.N).max(axis=0).sum())
    # the daqp loop over the first settings: design + solver set-up per setting, then the loops.
    # One unmeasured setting (the last) runs first: the design's JAX functions compile once per
    # controller structure, and jl.sweep's rate above excludes its compilation too
    keys = jax.random.split(jax.random.key(3), n_real)
    with _quiet_stdout():
        DaqpReference(jl.with_weights(ctrl, R=grid["R"][-1], P=grid["P"][-1])).run(plant, 1, keys[0])
    dev = [0.0]

    def ref_loop():
        t0 = time.perf_counter()
        for i in range(ref_settings):
            ref = DaqpReference(jl.with_weights(ctrl, R=grid["R"][i], P=grid["P"][i]))
            for j, k in enumerate(keys):
                out = ref.run(plant, K, k)
                dev[0] = max(dev[0], float(np.max(np.abs(out["y"] - np.asarray(y)[i, j]))))
        return time.perf_counter() - t0

    # the median of several loops, as the other references' rates: one loop's time moves by
    # up to 2x with the machine's state after the sweeps above
    ref_t = _median_time(ref_loop, repeats, min_time=min_time)
    ref_rate = ref_settings * n_real * K / ref_t
    # the ratio once more from alternating calls (jl.sweep's automatic chunks, the daqp loop),
    # each side the median of two calls or more (summing to a quarter of min_time)
    pair = lambda: (side * side * _median_time(ref_loop, 2, min_time=min_time / 4)
                    / (ref_settings * _median_time(call, 2, min_time=min_time / 4)))
    paired = _spread([pair() for _ in range(rounds)]) if rounds else None
    dev = dev[0]
    lines.append(f"\n## weight sweep: ch4-example1, {side} × {side} settings of (R, P) in "
                 f"[1e-5, 1e-3] × {n_real} realisations, K = {K}")
    lines.append(f"jl.sweep over jl.grid (each lane its own H): {rate:,.1f} batch sims/s "
                 f"(compile {first - warm:.1f} s); NumPy + daqp loop over {ref_settings} of the "
                 f"settings (design and set-up included, after one warm-up setting; median of "
                 f"≥ {repeats} loops): "
                 f"{ref_rate:,.2f} batch sims/s → "
                 f"{rate / ref_rate:,.1f}× (goal ≥ 30); max |Δy| on those settings {dev:.1e}")
    if paired:
        lines.append(f"paired ({rounds} rounds, each the median of ≥ 2 jl.sweep calls and "
                     f"of ≥ 2 daqp loops over "
                     f"the {ref_settings} settings): {paired[0]:,.1f}× (rounds {paired[1]:,.1f}–"
                     f"{paired[2]:,.1f})")
    lines.append(f"with chunk_size={small} (8 items per device) instead of the automatic "
                 f"chunks: {warm_small:.2f} s → {per_s(warm_small) / ref_rate:,.1f}× the daqp loop")
    if warm1 is not None:
        lines.append(f"on one device: {warm1:.2f} s against {warm:.2f} s on "
                     f"{len(jax.devices())} → {per_s(warm1) / ref_rate:,.1f}× the daqp loop")
    lines.append(f"where jl.sweep's {warm:.2f} s go: the {side * side} settings' design "
                 f"(ILMPC.prepare's gains, H⁻¹ and L⁻¹, vmapped) {t_design:.2f} s; the same "
                 f"sweep with every setting at R = {own['R'][0]:g}, P = {own['P'][0]:g} "
                 f"{t_own:.2f} s; the slowest lane's "
                 f"iterations summed over the {K} × {ctrl.N} steps: {slowest(iters):,} on the "
                 f"grid, {slowest(iters_own):,} at those weights")
    return {"ratio": rate / ref_rate, "small": small, "paired": paired,
            "ratio_small": per_s(warm_small) / ref_rate,
            "ratio1": None if warm1 is None else per_s(warm1) / ref_rate}


def example4_lane_steps(sizes, K, repeats, lines):
    """ch4-example4 (diffrax reactor, thesis model (4.79), ILO): lane-step time of jl.sweep."""
    plant = SemiBatchReactor(u_offset=ex4.U_S, y_offset=(ex4.T_S, 0.0))
    ctrl = ex4.design(ex4.thesis_model(), qp_max_iter=300)
    fn = lambda k, p: jl.simulate(plant, ctrl, K, k).error_norm
    rows, _ = _sweep_rates(fn, sizes, repeats, (K, ctrl.N), key=4, repeat_up_to=1)
    lines.append(f"\n## ch4-example4 (nonlinear reactor, diffrax Tsit5 in the loop; model (4.79), "
                 f"ILO, qp_max_iter 300 as its quick run): N = {ctrl.N}, K = {K}, n_z = {ctrl.n_z}, "
                 f"{ctrl.n_rows} rows")
    lines.append("one warm call above 1 realisation")
    lines.append("| realisations | batch sims/s | lane-step (µs) | compile (s) |")
    lines.append("|---:|---:|---:|---:|")
    for n, r, _, comp, ls, _ in rows:
        lines.append(f"| {n} | {r:,.2f} | {ls * 1e6:,.1f} | {comp:.1f} |")
    return rows


def _confirm_replace(path: Path) -> None:
    """A saved result is replaced only when asked: a yes at the terminal, or --force."""
    if sys.stdin.isatty():
        if input(f"{path} exists; replace it? [y/N] ").strip().lower() in ("y", "yes"):
            return
        raise SystemExit(f"{path} kept; nothing run")
    raise SystemExit(f"{path} exists: pass --force to replace it, --append to add to it, or "
                     "--out to write elsewhere")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="smoke run at tiny sizes (2 realisations, 1 batch, 2 × 2 weights; no "
                         "gradient, phase profile or ch4-example4 unless --only names it)")
    ap.add_argument("--out", default=None,
                    help="results file (default benchmarks/results_sweep.txt; none with --quick)")
    ap.add_argument("--only", nargs="+",
                    choices=["ch2-case2", "ch4-example1", "weights", "ch4-example4"])
    ap.add_argument("--sizes", nargs="+", type=int, help="realisation counts (default 1 64 256 1024)")
    ap.add_argument("--append", action="store_true", help="append to --out instead of replacing it")
    ap.add_argument("--force", action="store_true", help="replace an existing --out without asking")
    ap.add_argument("--cpu-devices", type=int, default=os.cpu_count() or 1,
                    help="CPU devices jl.sweep shards over (default: one per core; the tables "
                         "also give one device's lane-step)")
    args = ap.parse_args(argv)
    q = args.quick
    if args.out is None and not q:
        args.out = str(Path(__file__).with_name("results_sweep.txt"))
    if args.out and Path(args.out).exists() and not (args.append or args.force):
        _confirm_replace(Path(args.out))
    try:
        jax.config.update("jax_num_cpu_devices", max(1, args.cpu_devices))  # before any array
    except RuntimeError:  # jax already started (called from a program): its devices stay
        print(f"--cpu-devices ignored: jax has started with {len(jax.devices())} device(s)")
    sizes = tuple(args.sizes) if args.sizes else ((2,) if q else (1, 64, 256, 1024))
    K = 1 if q else 3
    repeats = 1 if q else 3
    min_time, rounds = (0.0, 1) if q else (2.0, 7)  # each timing's least total; paired rounds
    dev = jax.devices()
    peak = gemm_rate(512, 512, 512)
    lines = [f"# benchmarks/sweep.py{' --quick' if q else ''}  ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})",
             f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores "
             f"({platform.platform()}), jax {jax.__version__} on {dev[0].platform} × {len(dev)} "
             f"({dev[0].device_kind}); float64 GEMM 512³ {peak / 1e9:.2f} GFLOP/s",
             f"batch sims/s = realisations × batches / wall time (median of ≥ {repeats} warm calls "
             f"summing to ≥ {min_time:g} s; one warm call at 1024 realisations); lane-step = "
             "wall time / (realisations × batches × N); per CPU-s: / process CPU time (all "
             "threads); jl.sweep's automatic chunks; "
             "compile = first call − warm call; references loop in Python (median of runs)"]
    prev = (Path(args.out).read_text() if args.out and args.append and Path(args.out).exists()
            else "")
    want = lambda n: not args.only or n in args.only
    res = {}

    def flush():
        if args.out:
            Path(args.out).write_text(prev + "\n".join(lines) + "\n")  # partial results survive

    for name, build in (("ch2-case2", ch2_case2), ("ch4-example1", ch4_example1)):
        if want(name):
            res[name] = bench(name, build, sizes, K, 1 if q else 2, repeats, lines,
                              full_grad=not q, profile_n=0 if q else 256, min_time=min_time,
                              rounds=rounds)
            flush()
    if want("weights"):
        res["weights"] = weight_sweep(4 if q else 64, 1 if q else 4, K, 1 if q else 2, repeats,
                                      lines, min_time, rounds)
        flush()
    if (not q or args.only) and want("ch4-example4"):
        example4_lane_steps((1,) if q else (1, 64, 256), 1, repeats, lines)
        flush()
    n_dev = len(dev)
    lines.append("\n## goals (issue #15), this run")
    lines.append(f"| measure | {n_dev} devices (--cpu-devices) | 1 device | goal |")
    lines.append("|---|---:|---:|---|")
    one = lambda v, fmt: "—" if v is None else format(v, fmt)
    pair = lambda r, k, fmt: "—" if r["paired"] is None else format(r["paired"][k][0], fmt)
    for name, goal in (("ch2-case2", "≥ 40"), ("ch4-example1", "≥ 100")):
        if name in res:
            r = res[name]
            at = [x for x in r["rows"] if x[0] == r["at"]][0]
            lines.append(f"| {name}, {r['at']} realisations, × NumPy + daqp loop (paired) | "
                         f"{at[1] / r['daqp_rate']:.1f} ({pair(r, 'x_daqp', '.1f')}) | "
                         f"{one(r['x_daqp1'], '.1f')} | {goal} |")
    for name, goal in (("ch2-case2", "≤ 0.25"), ("ch4-example1", "≤ 0.02")):
        if name in res:
            r = res[name]
            c1 = None if r["lane1"] is None else r["lane1"] / r["t_cold"]
            lines.append(f"| {name}: lane-step / daqp's QP solve (warm; from scratch (paired)) | "
                         f"{r['lane_over_qp']:.3g}; {r['lane_over_cold']:.3g} "
                         f"({pair(r, 'over_cold', '.3g')}) | "
                         f"{one(c1, '.3g')} (from scratch) | {goal} |")
    for name in ("ch2-case2", "ch4-example1"):
        if name in res:
            r = res[name]
            f1 = None if r["lane1"] is None else r["lane1"] / r["floor_s"]
            lines.append(f"| {name}: lane-step / floor | {r['floor_ratio']:.0f} | {one(f1, '.0f')} "
                         f"| ≤ 10 |")
    if "weights" in res:
        w = res["weights"]
        wp = "—" if w["paired"] is None else f"{w['paired'][0]:.1f}"
        lines.append(f"| weight sweep, × NumPy + daqp loop (automatic chunks (paired); "
                     f"chunk_size={w['small']}) | {w['ratio']:.1f} ({wp}); {w['ratio_small']:.1f} | "
                     f"{one(w['ratio1'], '.1f')} (automatic) | ≥ 30 |")
    for name in ("ch2-case2", "ch4-example1"):
        if res.get(name, {}).get("grad_ratio"):
            gp, rp = res[name]["grad_paired"], res[name]["grad_paired_rev"]
            lines.append(f"| {name}: tuning gradient / loss (paired), default (forward mode); "
                         f"reverse mode | {res[name]['grad_ratio']:.2f} "
                         f"({'—' if gp is None else f'{gp[0]:.2f}'}); "
                         f"{res[name]['grad_ratio_rev']:.2f} "
                         f"({'—' if rp is None else f'{rp[0]:.2f}'}) | (no sweep) | ≤ 3 |")
    flush()
    print("\n".join(lines))


if __name__ == "__main__":
    main()
