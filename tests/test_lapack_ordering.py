"""No two LAPACK calls of the vmapped closed loop may run at once (jaxlib 0.10 CPU deadlock).

jaxlib 0.10's batched CPU LAPACK kernels block a pool thread while their pieces wait in
XLA's intra-op pool, so two independent batched LAPACK calls can deadlock a 2-thread pool
(the Ch. 5 hang; see tests/_hlo.py). These tests compile the Monte-Carlo and weight-sweep
shapes of the ILMPC loop and of the QP and check the compiled program for such pairs.
"""

import jax
import jax.numpy as jnp
import numpy as np
from _hlo import lapack_overlaps

import jilmpc as jl

DT = 0.25


def _case(points=False):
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
                        u_bounds=(-1.5, 1.5), y_bounds=(-0.05, 1.05),
                        noise=jl.Noise(Qx=0.1, Qu=1e-4, Rn=1e-4))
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
