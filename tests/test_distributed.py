"""jl.sweep over several processes: local CPU processes joined by ``jax.distributed``.

Each test starts P processes of tests/_dist_worker.py (a localhost coordinator, gloo CPU
collectives, two host devices each), all running the same sweep. The reference is the
single-process sweep of the same function in this process (one device); realisation keys
are compared with ``jax.random.split`` directly.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import _dist_worker as worker
import jax
import numpy as np

from helpers import compilation_cache_env

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WORKER = os.path.join(ROOT, "tests", "_dist_worker.py")
TIMEOUT_S = 180  # per group of processes; a hang (a lost collective) fails the test


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _start(n_proc, out, *extra):
    # the suite's XLA flags (root conftest.py) plus two host devices; this run's XLA disk
    # cache, so the processes of a group compile a shared program once between them
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=flags.strip(), **compilation_cache_env())
    port = str(_free_port())
    return [subprocess.Popen([sys.executable, WORKER, str(i), str(n_proc), port, str(out),
                              *map(str, extra)], cwd=ROOT, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            for i in range(n_proc)]


def _finish(procs):
    logs = []
    try:
        for p in procs:
            logs.append(p.communicate(timeout=TIMEOUT_S)[0])
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    for i, p in enumerate(procs):
        assert p.returncode == 0, f"process {i} exited with {p.returncode}:\n{logs[i][-4000:]}"


def _reference():
    ref = worker.run()
    keys = np.asarray(jax.random.key_data(jax.random.split(jax.random.key(21), worker.N_REAL)))
    return ref, keys


def _check_full_result(got, ref, keys):
    assert got["norm"].shape == (2, worker.N_REAL, worker.N_BATCHES)
    assert got["u"].shape == (2, worker.N_REAL, worker.N_T)
    # per-item arithmetic is the same program on other devices: equal to rounding (1e-12 abs
    # on O(1) norms and inputs)
    np.testing.assert_allclose(got["norm"], ref["norm"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got["u"], ref["u"], rtol=0, atol=1e-12)
    # realisation keys do not depend on the process count: item (p, i) got split(key, n)[i]
    np.testing.assert_array_equal(got["keys"], np.broadcast_to(keys, got["keys"].shape))


def test_two_and_three_processes_equal_one(tmp_path):
    """...and a checkpoint of another configuration is refused by every process (process 0
    reads the directory, the others learn it from process 0 instead of waiting forever)."""
    ref, keys = _reference()
    other = {"format": "jilmpc.sweep-checkpoint/2", "config_hash": "0" * 64, "chunks": []}
    for n_proc in (2, 3):
        out, ckpt = tmp_path / f"p{n_proc}", tmp_path / f"ck{n_proc}"
        out.mkdir()
        ckpt.mkdir()
        (ckpt / "manifest.json").write_text(json.dumps(other))
        _finish(_start(n_proc, out, ckpt, -2))
        results = [np.load(out / f"p{i}.npz") for i in range(n_proc)]
        for got in results:  # every process holds the full result
            _check_full_result(got, ref, keys)
        for got in results[1:]:
            np.testing.assert_array_equal(got["norm"], results[0]["norm"])
        refused = [(out / f"refused{i}.txt").read_text() for i in range(n_proc)]
        assert "overwrite=True" in refused[0] and str(ckpt) in refused[0]
        assert all("process 0 could not use" in r for r in refused[1:])
        assert json.loads((ckpt / "manifest.json").read_text()) == other
        assert sorted(f.name for f in ckpt.iterdir()) == ["manifest.json"]


def test_two_process_checkpoint_killed_midway_resumes_as_one_process(tmp_path):
    """Two processes write a checkpoint (process 0 alone writes); both are killed while
    process 0 writes chunk 2; one process (two devices) resumes from the same directory."""
    ref, keys = _reference()
    out, ckpt = tmp_path / "two", tmp_path / "ck"
    out.mkdir()
    procs = _start(2, out, ckpt, 2)
    try:
        deadline = time.time() + TIMEOUT_S
        while not (out / "stopped").exists():
            for i, p in enumerate(procs):
                assert p.poll() is None, f"process {i} ended before chunk 2:\n{p.stdout.read()}"
            assert time.time() < deadline, "the two processes did not reach chunk 2"
            time.sleep(0.05)
    finally:
        for p in procs:
            p.send_signal(signal.SIGKILL)
            p.wait()
    two = np.load(out / "p0.npz")  # the same processes' uninterrupted sweep
    _check_full_result(two, ref, keys)
    finished = {f.name: (f.read_bytes(), f.stat().st_mtime_ns) for f in ckpt.glob("chunk_*.npz")}
    assert len(finished) == 2 and len(list(ckpt.glob(".tmp-*"))) == 1

    one = tmp_path / "one"
    one.mkdir()
    _finish(_start(1, one, ckpt, -1))
    resumed = np.load(one / "ckpt0.npz")
    for name, (data, mtime) in finished.items():  # the two processes' chunks were reused
        assert (ckpt / name).read_bytes() == data and (ckpt / name).stat().st_mtime_ns == mtime
    assert len(list(ckpt.glob("chunk_*.npz"))) == 4 and not list(ckpt.glob(".tmp-*"))
    # identical to the uninterrupted two-process sweep, bit for bit
    np.testing.assert_array_equal(resumed["norm"], two["norm"])
    np.testing.assert_array_equal(resumed["u"], two["u"])
    np.testing.assert_array_equal(resumed["keys"], two["keys"])
