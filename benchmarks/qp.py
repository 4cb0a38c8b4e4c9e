# ruff: noqa: B023
"""Benchmarks of jilmpc.qp against quadprog, daqp, OSQP and qpax (prints tables; not a test).

1. The dense subset of the public mpc_qpbenchmark test set (benchmarks/data/, 60
   problems, Apache-2.0, see its README/LICENSE/NOTICE): success rate at the
   high-accuracy setting (primal residual, dual residual and duality gap all ≤ 1e-9)
   and shifted geometric mean runtime; vmapped throughput per family vs daqp looped.
2. ILMPC-shaped problems (n = 16, 40, 80; 4n rows: input bounds, input-rate bounds and
   2n output rows): single solves and vmapped over 64 / 1024 right-hand sides with a
   shared preparation; median time per solve, problems/s, error vs quadprog.
3. ``--robust``: degenerate families (random LPs with a known optimal vertex, H = BBᵀ of
   rank n/4, duplicated and sign-flipped rows, rows scaled 1e-6…1e6, infeasible and
   unbounded LPs): the share that ends SOLVED with the objective within 1e-8 (relative)
   of Clarabel's, or with Clarabel's infeasibility verdict. tests/test_qp_robust.py
   runs the same families, fewer of each.

Usage:  .venv/bin/python benchmarks/qp.py [--quick] [--robust [COUNT]]
"""

from __future__ import annotations

import argparse
import glob
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import clarabel  # noqa: E402
import daqp  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import osqp  # noqa: E402
import quadprog  # noqa: E402
import scipy.sparse as sp  # noqa: E402

from jilmpc import qp  # noqa: E402

DATA = os.path.join(os.path.dirname(__file__), "data", "mpc_qpbenchmark")
TOL = 1e-9
SHIFT = 1e-5        # shifted geometric mean shift: 10 µs
FAIL_TIME = 1.0     # time charged to a failed solve (s)


def timeit(fn, repeat):
    ts = []
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return out, float(np.median(ts))


def shgeom(ts):
    ts = np.asarray(ts)
    return float(np.exp(np.mean(np.log(ts + SHIFT))) - SHIFT)


# ------------------------------------------------------------------ solvers, G x ≤ h form


def s_quadprog(P, q, G, h):
    x, _, _, _, lam, _ = quadprog.solve_qp(P, -q, -G.T, -h, 0)
    return x, lam


def s_daqp(P, q, G, h):
    x, _, flag, info = daqp.solve(P, q, G, h, np.full_like(h, -1e30))
    return x, info["lam"]


def s_osqp(P, q, G, h):
    s = osqp.OSQP()
    s.setup(sp.csc_matrix(np.triu(P)), q, sp.csc_matrix(G), np.full_like(h, -np.inf), h,
            eps_abs=TOL, eps_rel=0.0, polishing=True, verbose=False, max_iter=100000)
    r = s.solve(raise_error=False)
    return r.x, r.y


def _qpax():
    """qpax, imported on first use: it is a bench extra, and the tests import this file."""
    import qpax

    return qpax


@jax.jit
def _qpax_solve(P, q, G, h):
    return _qpax().solve_qp(P, q, jnp.zeros((0, P.shape[0])), jnp.zeros(0), G, h,
                            solver_tol=1e-10, max_iter=50)


def s_qpax(P, q, G, h):
    out = _qpax_solve(P, q, G, h)
    jax.block_until_ready(out[0])
    return np.asarray(out[0]), np.asarray(out[2])


_jil = jax.jit(lambda P, q, G, h: qp.solve_prepared(qp.prepare(P, G), q, jnp.full_like(h, -jnp.inf),
                                                    h))


def s_jilmpc(P, q, G, h):
    sol = _jil(P, q, G, h)
    jax.block_until_ready(sol.x)
    return np.asarray(sol.x), np.asarray(sol.y)


SOLVERS = {"jilmpc": s_jilmpc, "quadprog": s_quadprog, "daqp": s_daqp, "osqp": s_osqp,
           "qpax": s_qpax}


def metrics(P, q, G, h, x, z):
    if x is None or not np.all(np.isfinite(x)):
        return np.inf, np.inf, np.inf
    z = np.asarray(z)
    prim = np.max(np.maximum(G @ x - h, 0.0))
    dual = np.max(np.abs(P @ x + q + G.T @ z))
    gap = abs(x @ P @ x + q @ x + h @ z)
    if np.any(z < -TOL):
        dual = max(dual, -np.min(z))
    return prim, dual, gap


def load():
    probs = []
    for path in sorted(glob.glob(os.path.join(DATA, "*.npz"))):
        d = np.load(path, allow_pickle=True)
        probs.append((os.path.basename(path)[:-4], d["P"].astype(float), d["q"].astype(float),
                      d["G"].astype(float), d["h"].astype(float)))
    return probs


def bench_qpbenchmark(quick):
    probs = load()
    if quick:
        probs = [p for p in probs if p[0][-1] in "01"]
    repeat = 3 if quick else 5
    print(f"\n## 1. mpc_qpbenchmark dense subset ({len(probs)} problems), high accuracy "
          f"(primal, dual, gap ≤ {TOL:g})\n")
    rows = {}
    for name, fn in SOLVERS.items():
        ok, times, worst = 0, [], [0.0, 0.0, 0.0]
        for _, P, q, G, h in probs:
            try:
                fn(P, q, G, h)                      # warm-up / compile
                (x, z), t = timeit(lambda: fn(P, q, G, h), repeat)  # noqa: B023
                m = metrics(P, q, G, h, x, z)
            except Exception:  # noqa: BLE001 - a peer's failure is a failed solve
                m, t = (np.inf,) * 3, FAIL_TIME
            good = max(m) <= TOL
            ok += good
            times.append(t if good else FAIL_TIME)
            worst = [max(a, b) for a, b in zip(worst, m, strict=True)]
        rows[name] = (100.0 * ok / len(probs), shgeom(times), worst, float(np.median(times)))
    best = min(r[1] for r in rows.values())
    print("| solver | success % | shifted geo. mean (s) | relative | median (s) | "
          "worst primal / dual / gap |")
    print("|---|---|---|---|---|---|")
    for name, (succ, sg, w, med) in rows.items():
        print(f"| {name} | {succ:.1f} | {sg:.3e} | {sg / best:.2f} | {med:.3e} | "
              f"{w[0]:.1e} / {w[1]:.1e} / {w[2]:.1e} |")

    print("\nVmapped throughput per family (jilmpc: one jit(vmap) call over the family; "
          "daqp: Python loop)\n")
    print("| family | problems | n | m | jilmpc vmapped (problems/s) | success % | "
          "daqp looped (problems/s) | ratio |")
    print("|---|---|---|---|---|---|---|---|")
    fam_fn = jax.jit(jax.vmap(lambda P, q, G, h: qp.solve_prepared(
        qp.prepare(P, G), q, jnp.full_like(h, -jnp.inf), h)))
    for fam in ("LIPMWALK", "WHLIPBAL"):
        fp = [p for p in probs if p[0].startswith(fam)]
        if not fp:
            continue
        P, q, G, h = (jnp.asarray(np.stack([p[i] for p in fp])) for i in range(1, 5))
        jax.block_until_ready(fam_fn(P, q, G, h).x)
        sol, t = timeit(lambda: jax.block_until_ready(fam_fn(P, q, G, h)), repeat)  # noqa: B023
        ok = sum(max(metrics(*p[1:], np.asarray(sol.x[i]), np.asarray(sol.y[i]))) <= TOL
                 for i, p in enumerate(fp))
        t0 = time.perf_counter()
        for _ in range(repeat):
            for p in fp:
                s_daqp(*p[1:])
        td = (time.perf_counter() - t0) / repeat
        print(f"| {fam} | {len(fp)} | {fp[0][1].shape[0]} | {fp[0][3].shape[0]} | "
              f"{len(fp) / t:.0f} | {100.0 * ok / len(fp):.0f} | {len(fp) / td:.0f} | "
              f"{(len(fp) / t) / (len(fp) / td):.2f} |")


# ------------------------------------------------------------------ ILMPC-shaped problems


def ilmpc_problem(n, rng, K):
    """ILMPC-like QP: Δu over a horizon of n, tracking cost through a lifted SISO model.

    Rows: n input bounds (cumulative I_L Δu), n Δu bounds and 2n output bounds on
    G I_L Δu (two outputs, row-scaled copies): m = 4n, half of them output rows, and a
    random half of the output rows masked inactive (±inf) per right-hand side.
    Returns H, A and K right-hand sides (f, lo, hi).
    """
    a = 0.9
    g = (1 - a) * a ** np.arange(n)                        # Markov parameters of a lag
    Gm = np.array([[g[i - j] if i >= j else 0.0 for j in range(n)] for i in range(n)])
    IL = np.tril(np.ones((n, n)))
    Gy = Gm @ IL
    H = Gy.T @ Gy + 0.05 * np.eye(n)
    n_out = 2 * n
    Zy = np.concatenate([Gy] * 2, axis=0)[:n_out] * (1.0 + 0.1 * rng.standard_normal((n_out, 1)))
    A = np.concatenate([IL, np.eye(n), Zy], axis=0)
    m = A.shape[0]
    fs, los, his = [], [], []
    for _ in range(K):
        r = 1.0 + 0.5 * np.sin(np.linspace(0, 3, n) + rng.uniform(0, 3))
        e = r - 0.2 * rng.standard_normal()
        f = -Gy.T @ e
        lo = np.concatenate([np.full(n, -0.2), np.full(n, -0.15), np.full(n_out, -np.inf)])
        hi = np.concatenate([np.full(n, 1.2), np.full(n, 0.15), np.full(n_out, 1.3)])
        mask = rng.uniform(size=n_out) < 0.5               # half the output rows inactive
        hi[2 * n:] = np.where(mask, np.inf, hi[2 * n:])
        fs.append(f)
        los.append(lo)
        his.append(hi)
    return H, A, np.stack(fs), np.stack(los), np.stack(his), m


def ref_quadprog(H, f, A, lo, hi):
    up, low = np.isfinite(hi), np.isfinite(lo)
    C = np.concatenate([-A[up], A[low]], axis=0)
    b = np.concatenate([-hi[up], lo[low]])
    return quadprog.solve_qp(H, -f, C.T, b, 0)[0]


def bench_ilmpc(quick):
    rng = np.random.default_rng(0)
    sizes = (16, 40) if quick else (16, 40, 80)
    batches = (64,) if quick else (64, 1024)
    print("\n## 2. ILMPC-shaped QPs (m = 4n rows: n input, n rate, 2n output rows; "
          "half the output rows masked inactive)\n")
    print("| n | m | solver | mode | median time/solve (s) | problems/s | max rel. error |")
    print("|---|---|---|---|---|---|---|")
    for n in sizes:
        Kmax = max(batches)
        H, A, F, LO, HI, m = ilmpc_problem(n, rng, Kmax)
        refs = np.stack([ref_quadprog(H, F[k], A, LO[k], HI[k]) for k in range(Kmax)])

        def err(X, K):
            R = refs[:K]
            return float(np.max(np.abs(np.asarray(X) - R) / np.maximum(1.0, np.abs(R).max())))

        def row(name, mode, t, e):
            print(f"| {n} | {m} | {name} | {mode} | {t:.2e} | {1.0 / t:.0f} | {e:.1e} |")

        Kl = 16 if quick else 64
        pp = jax.jit(qp.prepare)(H, A)
        one = jax.jit(qp.solve_prepared)
        one(pp, F[0], LO[0], HI[0]).x.block_until_ready()
        ts, X = [], []
        for k in range(Kl):
            t0 = time.perf_counter()
            s = one(pp, F[k], LO[k], HI[k])
            s.x.block_until_ready()
            ts.append(time.perf_counter() - t0)
            X.append(np.asarray(s.x))
        row("jilmpc", "single (jit)", float(np.median(ts)), err(np.stack(X), Kl))
        many = jax.jit(jax.vmap(qp.solve_prepared, in_axes=(None, 0, 0, 0)))
        for K in batches:
            args = (pp, jnp.asarray(F[:K]), jnp.asarray(LO[:K]), jnp.asarray(HI[:K]))
            many(*args).x.block_until_ready()
            s, t = timeit(lambda: jax.block_until_ready(many(*args)), 3)  # noqa: B023
            row("jilmpc", f"vmap {K}", t / K, err(s.x, K))
        ts, X = [], []
        for k in range(Kl):
            t0 = time.perf_counter()
            x, _, _, _ = daqp.solve(H, F[k], A, HI[k], LO[k])
            ts.append(time.perf_counter() - t0)
            X.append(x)
        row("daqp", "looped", float(np.median(ts)), err(np.stack(X), Kl))
        so = osqp.OSQP()
        so.setup(sp.csc_matrix(np.triu(H)), F[0], sp.csc_matrix(A), LO[0], HI[0], eps_abs=1e-9,
                 eps_rel=1e-9, polishing=True, verbose=False, max_iter=100000, warm_starting=True)
        so.solve(raise_error=False)
        ts, X = [], []
        for k in range(Kl):
            t0 = time.perf_counter()
            so.update(q=F[k], l=LO[k], u=HI[k])
            r = so.solve(raise_error=False)
            ts.append(time.perf_counter() - t0)
            X.append(r.x)
        row("osqp", "looped, warm", float(np.median(ts)), err(np.stack(X), Kl))
        big = 1e6                                          # qpax has no ±inf: clip to ±1e6
        Gq = np.concatenate([A, -A], axis=0)
        qv = jax.jit(jax.vmap(lambda f, h: _qpax().solve_qp(
            jnp.asarray(H), f, jnp.zeros((0, n)), jnp.zeros(0), jnp.asarray(Gq), h,
            solver_tol=1e-10, max_iter=50)[0]))
        for K in batches:
            hq = np.concatenate([np.minimum(HI[:K], big), np.minimum(-LO[:K], big)], axis=1)
            args = (jnp.asarray(F[:K]), jnp.asarray(hq))
            qv(*args).block_until_ready()
            X, t = timeit(lambda: jax.block_until_ready(qv(*args)), 3)  # noqa: B023
            row("qpax", f"vmap {K}", t / K, err(X, K))


# ------------------------------------------------------------------ degenerate families

REL_OBJ = 1e-8      # objective agreement with Clarabel (relative, floor 1)


def ref_clarabel(H, f, A, lo, hi):
    """Clarabel (interior point, tolerances 1e-10) on lo ≤ A x ≤ hi.

    Returns (status, objective): status a jilmpc.qp code (SOLVED, PRIMAL_INFEASIBLE,
    DUAL_INFEASIBLE, Clarabel's "Almost…" verdicts counted as the same; MAX_ITER for
    anything else Clarabel reports).
    """
    eq = np.isfinite(lo) & (lo == hi)
    up = np.isfinite(hi) & ~eq
    low = np.isfinite(lo) & ~eq
    M = np.concatenate([A[eq], A[up], -A[low]], axis=0)
    b = np.concatenate([hi[eq], hi[up], -lo[low]])
    cones = [clarabel.ZeroConeT(int(eq.sum()))] if eq.any() else []
    if up.any() or low.any():
        cones.append(clarabel.NonnegativeConeT(int(up.sum() + low.sum())))
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-10
    st.max_iter = 500
    sol = clarabel.DefaultSolver(sp.csc_matrix(np.triu(H)), f, sp.csc_matrix(M), b, cones,
                                 st).solve()
    code = {"Solved": qp.SOLVED, "PrimalInfeasible": qp.PRIMAL_INFEASIBLE,
            "DualInfeasible": qp.DUAL_INFEASIBLE}.get(str(sol.status).removeprefix("Almost"),
                                                      qp.MAX_ITER)
    return code, float(sol.obj_val)


def _vertex_lp(rng, n, m):
    """LP (H = 0) with a known, nondegenerate optimal vertex: n rows active with y* ≠ 0.

    x* random, n random rows tight at x* (upper or lower bound), the others with slack
    0.5–2 on both sides, f = −A_Sᵀy* (signs matching the bounds), so x* is the unique
    optimum (the rows are in general position).
    """
    A = rng.standard_normal((m, n))
    Ax = A @ rng.standard_normal(n)
    act = rng.choice(m, n, replace=False)
    sign = rng.choice([-1.0, 1.0], n)
    ys = np.zeros(m)
    ys[act] = sign * rng.uniform(0.5, 2.0, n)
    hi = Ax + rng.uniform(0.5, 2.0, m)
    lo = Ax - rng.uniform(0.5, 2.0, m)
    hi[act[sign > 0]] = Ax[act[sign > 0]]
    lo[act[sign < 0]] = Ax[act[sign < 0]]
    return np.zeros((n, n)), -A.T @ ys, A, lo, hi


def fam_lp(rng):
    """Random LP, n = 8, m = 20, known optimal vertex."""
    return _vertex_lp(rng, 8, 20)


def fam_low_rank(rng):
    """H = BBᵀ of rank 4 (n = 16), box rows [−1, 1]-or-wider plus 24 random rows
    (30 % one-sided) around a feasible point; f random: the optimum is on the bounds."""
    n, m = 16, 24
    B = rng.standard_normal((n, n // 4))
    A = np.concatenate([np.eye(n), rng.standard_normal((m, n))])
    Ax = A @ rng.uniform(-0.5, 0.5, n)
    lo = Ax - rng.uniform(0.1, 2.0, n + m)
    hi = Ax + rng.uniform(0.1, 2.0, n + m)
    lo[n:][rng.uniform(size=m) < 0.3] = -np.inf
    lo[:n], hi[:n] = np.minimum(lo[:n], -1.0), np.maximum(hi[:n], 1.0)
    return B @ B.T, 3.0 * rng.standard_normal(n), A, lo, hi


def fam_duplicated(rng):
    """The vertex LP (n = 8, 16 rows; H = 0 or rank 4) with 8 rows repeated: exact copies,
    sign-flipped copies (bounds swapped) and copies scaled by 2 or 1e-3, shuffled; the
    active rows' multipliers are not unique."""
    H, f, A, lo, hi = _vertex_lp(rng, 8, 16)
    if rng.uniform() < 0.5:
        B = rng.standard_normal((8, 4))
        H = B @ B.T
    idx = rng.choice(16, 8)
    s = rng.choice([-1.0, 1.0, 2.0, 1e-3], 8)
    lod = np.where(s > 0, lo[idx], hi[idx]) * s
    hid = np.where(s > 0, hi[idx], lo[idx]) * s
    p = rng.permutation(24)
    return (H, f, np.concatenate([A, A[idx] * s[:, None]])[p], np.concatenate([lo, lod])[p],
            np.concatenate([hi, hid])[p])


def fam_scaled(rng):
    """The LP or low-rank family with every row (and its bounds) scaled by 10^U(−6, 6)."""
    H, f, A, lo, hi = (fam_lp if rng.uniform() < 0.5 else fam_low_rank)(rng)
    s = 10.0 ** rng.uniform(-6.0, 6.0, A.shape[0])
    return H, f, A * s[:, None], lo * s, hi * s


def fam_infeasible(rng):
    """The vertex LP (n = 8, m = 20) made primal infeasible (a row repeated with an interval
    disjoint from its own) or, half of the time, unbounded but feasible: the vertex LP in
    7 variables plus an 8th that no row holds, with f descending along it, all under a
    random rotation."""
    if rng.uniform() < 0.5:
        H, f, A, lo, hi = _vertex_lp(rng, 8, 20)
        i, j = rng.choice(20, 2, replace=False)
        A, lo, hi = A.copy(), lo.copy(), hi.copy()
        A[j], lo[j], hi[j] = A[i], hi[i] + 0.1, hi[i] + 1.0
        return H, f, A, lo, hi
    H, f, A, lo, hi = _vertex_lp(rng, 7, 20)
    A = np.concatenate([np.zeros((20, 1)), A], axis=1)
    f = np.concatenate([[rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 2.0)], f])
    Q, _ = np.linalg.qr(rng.standard_normal((8, 8)))
    return np.zeros((8, 8)), Q.T @ f, A @ Q, lo, hi


ROBUST_FAMILIES = {"lp_vertex": fam_lp, "low_rank_H": fam_low_rank,
                   "duplicated_rows": fam_duplicated, "scaled_rows": fam_scaled,
                   "infeasible_or_unbounded": fam_infeasible}


def robust_verdict(H, f, A, lo, hi, sol):
    """(ok, ref_status, rel_obj_error) of a jilmpc.qp solution against Clarabel.

    ok: Clarabel solved it and jilmpc says SOLVED with the objective within REL_OBJ, or
    both report the same infeasibility. A MAX_ITER, a wrong verdict or an objective off
    by more than REL_OBJ is a failure.
    """
    ref, obj = ref_clarabel(H, f, A, lo, hi)
    st = int(sol.status)
    if ref != qp.SOLVED:
        return st == ref, ref, np.nan
    x = np.asarray(sol.x)
    err = abs(0.5 * x @ H @ x + f @ x - obj) / max(1.0, abs(obj))
    return st == qp.SOLVED and err <= REL_OBJ, ref, err


def robust_run(name, count, seed=0):
    """Solve ``count`` problems of family ``name``; returns the list of verdicts."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        H, f, A, lo, hi = ROBUST_FAMILIES[name](rng)
        sol = qp.solve(H, f, A, lo, hi)
        out.append(robust_verdict(H, f, A, lo, hi, sol) + (int(sol.status), int(sol.iterations)))
    return out


def bench_robust(count):
    print(f"\n## 3. Degenerate families ({count} problems each, seed 0): jilmpc.qp.solve at "
          f"its defaults vs Clarabel (objective within {REL_OBJ:g} relative, or the same "
          "infeasibility verdict)\n")
    print("| family | problems | success % | jilmpc SOLVED / PRIMAL_INF / DUAL_INF / "
          "MAX_ITER | Clarabel solved / infeasible | worst rel. objective error | "
          "median iterations |")
    print("|---|---|---|---|---|---|---|")
    for name in ROBUST_FAMILIES:
        v = robust_run(name, count)
        ok = sum(r[0] for r in v)
        sts = [r[3] for r in v]
        nref = sum(r[1] == qp.SOLVED for r in v)
        errs = [r[2] for r in v if np.isfinite(r[2])]
        cnt = " / ".join(str(sts.count(c)) for c in (qp.SOLVED, qp.PRIMAL_INFEASIBLE,
                                                     qp.DUAL_INFEASIBLE, qp.MAX_ITER))
        print(f"| {name} | {count} | {100.0 * ok / count:.1f} | {cnt} | {nref} / "
              f"{count - nref} | {max(errs, default=0.0):.1e} | "
              f"{int(np.median([r[4] for r in v]))} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer problems and sizes")
    ap.add_argument("--robust", nargs="?", type=int, const=100, default=None, metavar="COUNT",
                    help="only the degenerate families, COUNT problems each (default 100)")
    args = ap.parse_args()
    print(f"# jilmpc.qp benchmarks  ({platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPU cores, jax {jax.__version__}, {jax.devices()[0].platform})")
    if args.robust is not None:
        bench_robust(args.robust)
        return
    bench_qpbenchmark(args.quick)
    bench_ilmpc(args.quick)


if __name__ == "__main__":
    main()
