"""No two LAPACK calls of the vmapped closed loop may run at once (jaxlib 0.10 CPU deadlock).

jaxlib 0.10's batched CPU LAPACK kernels block a pool thread while their pieces wait in
XLA's intra-op pool, so two independent batched LAPACK calls can deadlock a 2-thread pool
(the Ch. 5 hang; see tests/_hlo.py). These tests compile the Monte-Carlo and weight-sweep
shapes of the ILMPC loop, of the QP and of the three Chapter 5 approaches under jl.simulate
and check the compiled program for such pairs (jl.after chains them).
"""

import os
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jilmpc as jl
from jilmpc_experiments.ch5_example1 import reference_ch5

from _hlo import lapack_overlaps

DT = 0.25


def _case(points=False, **kw):
    N = 24
    plant = jl.LinearPlant(([0.8], [15.0, 8.0, 1.0], DT), N=N,
                           disturbances=(jl.Disturbance(1.0, through=([0.2], [2.0, 1.0])),),
                           noise=jl.Noise(Qx=1e-6, Rn=1e-4))
    model = jl.tf2ss([1.2], [12.0, 8.0, 1.0], DT)
    if points:
        ctrl = jl.ILMPC(model, points=[[(8, 0.5), (16, 1.0), (24, 0.0)]], N=N, p=12, m=4, Q=1.0,
                        R=1e-4, P=1e-4, E=100.0, y_bounds=(-0.2, 1.1), observer="ilo",
                        noise=jl.Noise(Qx=0.1, Qu=1e-4, Rn=1e-4))
    else:
        r = 1.0 - np.exp(-np.arange(1, N + 1) * DT / 8.0)
        ctrl = jl.ILMPC(model, reference=r[:, None], p=12, m=4, Q=1.0, W=0.1, E=100.0,
                        noise=jl.Noise(Qx=0.1, Qu=1e-4, Rn=1e-4),
                        **{"u_bounds": (-1.5, 1.5), "y_bounds": (-0.05, 1.05), **kw})
    return plant, ctrl


def _check(fn, *args):
    txt = jax.jit(fn).lower(*args).compile().as_text()
    assert txt.count('custom_call_target="lapack') >= 1      # the check sees LAPACK calls
    pairs = lapack_overlaps(txt)
    assert pairs == [], pairs[:3]


def test_vmapped_closed_loop_orders_its_lapack_calls():
    # a sweep over a weight re-designs the controller inside vmap (batched factorisations)
    # and runs the Monte-Carlo loop in the same program: the widest case of the ILMPC
    keys = jax.random.split(jax.random.key(0), 4)
    plant, ctrl = _case()
    _check(jax.vmap(lambda w, k: jl.simulate(plant, jl.with_weights(ctrl, W=w), 2, k).error_norm),
           jnp.linspace(0.05, 0.2, 4), keys)


def test_box_and_dual_paths_order_their_lapack_calls():
    # the input-bounds-only (box) QP and the dual active-set path: qp.prepare's eigvalsh and
    # status Cholesky, the design's LU and the dual factorisations, batched over the N steps,
    # had no data path between them (found in a full-suite HLO dump); the standalone
    # ctrl.prepare() program and the vmapped jl.simulate are both checked
    for kw in (dict(y_bounds=None), dict(y_bounds=None, qp_method="dual"), dict(qp_method="dual")):
        plant, c = _case(**kw)
        assert c.box == ("y_bounds" in kw)
        arrays, static = eqx.partition(c, eqx.is_array)
        _check(lambda a, s=static: eqx.filter(eqx.combine(a, s).prepare(), eqx.is_array), arrays)
    plant, c = _case(y_bounds=None, qp_method="dual")  # the widest loop: box QP and dual path
    _check(jax.vmap(lambda k: jl.simulate(plant, c, 2, k).error_norm),
           jax.random.split(jax.random.key(0), 4))


def test_vmapped_riccati_orders_its_lapack_calls():
    # SDA's two solves with one LU are one solve of [A, G] (vmapped over noise weights)
    A, B = jnp.array([[0.9, 0.2], [0.0, 0.7]]), jnp.array([[0.0], [1.0]])
    _check(jax.vmap(lambda q: jl.dare(A, B, q * jnp.eye(2), jnp.eye(1), check=False)),
           jnp.linspace(0.5, 2.0, 4))


def test_vmapped_ptp_loop_with_ilo_orders_its_lapack_calls():
    plant, ctrl = _case(points=True)
    keys = jax.random.split(jax.random.key(0), 4)
    _check(jax.vmap(lambda w, k: jl.simulate(plant, jl.with_weights(ctrl, R=w), 2, k).error_norm),
           jnp.linspace(1e-4, 1e-3, 4), keys)


def test_vmapped_qp_orders_its_lapack_calls():
    rng = np.random.default_rng(0)
    n, m, b = 6, 10, 4
    M = rng.standard_normal((b, n, n))
    H = M @ np.swapaxes(M, 1, 2) + np.eye(n)
    f, A = rng.standard_normal((b, n)), rng.standard_normal((b, m, n))
    lo, hi = -np.ones((b, m)), np.ones((b, m))
    _check(jax.vmap(lambda *a: jl.qp.solve(*a).x), H, f, A, lo, hi)


def test_lapack_calls_in_the_chapter5_approaches_run_one_at_a_time():
    """The intermittent hang of the Ch. 5 Monte-Carlo runs: jaxlib 0.10's batched LAPACK
    kernels block a pool thread while their pieces wait in XLA's intra-op pool; two such
    calls ready at once on a 2-thread pool deadlock (gdb: both pool threads in
    jax::ParallelBatchMap → BlockingCounter::Wait, one in dpotrf, one in dgesdd). The
    compiled vmapped jl.simulate of each approach must therefore order every LAPACK call
    after the previous one."""
    A = [[0.5145, -0.0460], [0.7359, 0.9745]]
    N, K = 30, 3
    plant = jl.stochastic_plant(A, [[0.7359], [0.4082]], [[0.0, 0.0938]], [[1.0], [1.0]], 0.01, 1.5, N)
    refs = jax.vmap(lambda k: reference_ch5(k, N))(jax.random.split(jax.random.key(1), K + 1))
    keys = jax.random.split(jax.random.key(0), 4)
    okid = dict(p=6, L=10)
    # defaults, the experiments' methods (chol) with Q-ILC, and the accumulated identification
    cases = [("deterministic", dict(ident=jl.ILI(10))), ("batch", dict(ident=jl.ILI(10))),
             ("time", dict(ident=jl.OKID(**okid))),
             ("time", dict(ident=jl.OKID(**okid, method="chol"), R=0.1)),
             ("batch", dict(ident=jl.ILI(10, method="chol", gain="rls"), source="measured")),
             ("time", dict(ident=jl.OKID(**okid, gain="rls")))]
    for ap, kw in cases:
        ctrl = jl.StochasticILC(ap, refs, jnp.ones(N), **kw)
        txt = jax.jit(jax.vmap(lambda k, c=ctrl: jl.simulate(plant, c, K, k).y_meas)).lower(keys).compile().as_text()
        assert txt.count('custom_call_target="lapack') >= 2, (ap, kw)    # the check sees them
        assert lapack_overlaps(txt) == [], (ap, kw, lapack_overlaps(txt)[:3])
    # the detector itself: two independent batched factorisations are reported
    g = jax.jit(jax.vmap(lambda M: (jnp.linalg.cholesky(M), jnp.linalg.eigh(M)[0])))
    assert len(lapack_overlaps(g.lower(jnp.stack([jnp.eye(3)] * 2)).compile().as_text())) == 1


_THREE_INDEPENDENT = """
import os, sys
import jilmpc  # widens the pool (jl.widen_cpu_pool) before jax starts its CPU backend
from jax._src import xla_bridge
assert not xla_bridge._backends, "importing jilmpc started a jax backend"
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
@jax.jit
def f(a, b):       # three batched LAPACK calls with no data path between them
    return (jnp.linalg.cholesky(a).sum() + jnp.linalg.svd(b)[1].sum()
            + jnp.linalg.eigh(a)[0].sum())
x = jax.random.normal(jax.random.key(0), (64, 40, 40))
spd = x @ x.mT + 40.0 * jnp.eye(40)
for _ in range(200):
    f(spd, x).block_until_ready()
print(os.environ["PJRT_NPROC"], jax.devices()[0].platform)
"""


def test_widened_pool_runs_independent_batched_lapack_calls():
    """Importing jilmpc widens XLA's CPU pool (jl.widen_cpu_pool), the guard for programs
    jl.after does not order (gradients, user code): this program hung on the 2-core dev VM
    with PJRT_NPROC=2 (XLA's default there; its four-call variant in 3 of 3 runs), and
    finished in ~4.5 s in 3 of 3 runs with 4 threads. A regression hangs until the timeout
    instead of passing."""
    env = {k: v for k, v in os.environ.items() if k != "PJRT_NPROC"}
    env["JAX_PLATFORMS"] = "cpu"
    res = subprocess.run([sys.executable, "-c", _THREE_INDEPENDENT], capture_output=True,
                         text=True, timeout=180, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split() == [str(max(jl._misc.CPU_POOL_THREADS, os.cpu_count() or 1)), "cpu"]
