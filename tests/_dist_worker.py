"""One process of tests/test_distributed.py: the same small ``jl.sweep`` in every process.

    python tests/_dist_worker.py PROCESS_ID NUM_PROCESSES PORT OUT_DIR [CKPT_DIR STOP]

With NUM_PROCESSES > 1 the process joins ``jax.distributed`` over a localhost coordinator
(CPU collectives: gloo); the caller sets ``XLA_FLAGS=--xla_force_host_platform_device_count=2``
(two CPU devices per process). Writes OUT_DIR/p<PROCESS_ID>.npz: the sweep without a
checkpoint. With CKPT_DIR the process then runs the
sweep again with ``checkpoint_dir=CKPT_DIR``; STOP ≥ 0 holds process 0's ``os.replace`` of
chunk STOP (the chunk is written to its temporary file, not yet renamed) after creating
OUT_DIR/stopped, until the test kills the processes; STOP = -1 lets it finish and writes
OUT_DIR/ckpt<PROCESS_ID>.npz; STOP = -2 expects the sweep to refuse CKPT_DIR (ValueError)
and writes the message to OUT_DIR/refused<PROCESS_ID>.txt.
"""

import os
import sys
import threading
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jilmpc.sweep import sweep

N_T, N_BATCHES = 8, 4
N_REAL = 8
PARAMS = {"L": [0.4, 0.9]}
CHUNK = 4  # 16 items: 4 chunks of 4, one item per device with 2 processes of 2 devices


def realisation(key, params):
    """x⁺ = 0.7 x + 0.5 u + w, y = x + v (w, v Gaussian, w repeating over batches), under the
    P-type ILC u_{k+1} = u_k + L e_k; returns ‖e_k‖ per batch, the last input and the key's
    data (what the realisation was given)."""
    k_w, k_v = jax.random.split(key)
    w = 0.2 * jax.random.normal(k_w, (N_T,))
    ref = jnp.cos(jnp.arange(N_T) / 3.0)

    def plant(x, inputs):
        u, wt, vt = inputs
        return 0.7 * x + 0.5 * u + wt, x + vt

    def batch(u, k):
        v = 0.01 * jax.random.normal(jax.random.fold_in(k_v, k), (N_T,))
        _, y = jax.lax.scan(plant, jnp.zeros(()), (u, w, v))
        e = ref - y
        return u + params["L"] * e, jnp.sqrt(jnp.sum(e * e))

    u_last, norms = jax.lax.scan(batch, jnp.zeros(N_T), jnp.arange(N_BATCHES))
    return {"norm": norms, "u": u_last, "keys": jax.random.key_data(key)}


def run(checkpoint_dir=None):
    return sweep(realisation, jax.random.key(21), N_REAL, params=PARAMS, chunk_size=CHUNK,
                 checkpoint_dir=checkpoint_dir, progress=False)


def _hold_chunk(ckpt: Path, stop: int, marker: Path) -> None:
    real_replace = os.replace

    def held_replace(src, dst):
        if Path(dst).name.startswith("chunk_") and len(list(ckpt.glob("chunk_*"))) == stop:
            marker.touch()
            threading.Event().wait()  # until the test's SIGKILL
        return real_replace(src, dst)

    os.replace = held_replace


def main() -> None:
    pid, n_proc, port, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], Path(sys.argv[4])
    jax.config.update("jax_enable_x64", True)
    if n_proc > 1:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(coordinator_address=f"localhost:{port}",
                                   num_processes=n_proc, process_id=pid)
    assert jax.process_count() == n_proc and jax.process_index() == pid
    assert len(jax.devices()) == 2 * n_proc, jax.devices()
    np.savez(out / f"p{pid}.npz", **run())
    if len(sys.argv) > 5:
        ckpt, stop = Path(sys.argv[5]), int(sys.argv[6])
        if stop >= 0 and pid == 0:
            _hold_chunk(ckpt, stop, out / "stopped")
        if stop == -2:
            try:
                run(ckpt)
            except ValueError as exc:
                (out / f"refused{pid}.txt").write_text(str(exc))
            return
        np.savez(out / f"ckpt{pid}.npz", **run(ckpt))


if __name__ == "__main__":
    main()
