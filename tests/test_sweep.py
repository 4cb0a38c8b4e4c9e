"""jl.sweep: sharding, chunking, key independence, resumable checkpoints, statistics.

References are independent: an explicit Python loop over ``fn(key_i, p)``
(``jax.random.split`` keys), NumPy statistics, and a fresh uninterrupted run.
"""

import os
import signal
import subprocess
import sys
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jilmpc import plotting
from jilmpc.plotting import plot_sweep
from jilmpc.sweep import grid, sweep, sweep_stats

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A cheap closed loop: scalar plant y = g u + d + noise, P-type ILC over K batches.
TOY = textwrap.dedent(
    """
    import jax, jax.numpy as jnp
    jax.config.update("jax_enable_x64", True)
    N, K = 12, 5
    r = jnp.sin(jnp.linspace(0.0, 3.0, N))

    def toy(key, params):
        gain = 0.5 if params is None else params["gain"]
        g = 0.8
        kd, kn = jax.random.split(key)
        d = 0.3 * jax.random.normal(kd, (N,))
        def batch(u, k):
            y = g * u + d + 0.01 * jax.random.normal(jax.random.fold_in(kn, k), (N,))
            e = r - y
            return u + gain * e, jnp.linalg.norm(e)
        _, norms = jax.lax.scan(batch, jnp.zeros(N), jnp.arange(K))
        return {"norm": norms, "y_end": g * jnp.ones(N)[-1] + d[-1]}
    """
)
_ns: dict = {}
exec(TOY, _ns)
toy = _ns["toy"]


def loop_reference(fn, key, n, params=None):
    fn = jax.jit(fn)
    keys = jax.random.split(key, n)
    if params is None:
        outs = [fn(keys[i], None) for i in range(n)]
        return jax.tree.map(lambda *x: np.stack(x), *outs)
    n_set = jax.tree.leaves(params)[0].shape[0]
    rows = []
    for p in range(n_set):
        pp = jax.tree.map(lambda a, p=p: jnp.asarray(a)[p], params)
        rows.append(jax.tree.map(lambda *x: np.stack(x), *[fn(keys[i], pp) for i in range(n)]))
    return jax.tree.map(lambda *x: np.stack(x), *rows)


def test_matches_explicit_loop_and_chunking_invariant():
    key = jax.random.key(3)
    ref = loop_reference(toy, key, 7)
    for chunk in (None, 3, 100):
        out = sweep(toy, key, 7, chunk_size=chunk, progress=False)
        assert out["norm"].shape == (7, 5)
        # vmap vs unbatched: same arithmetic up to reduction order (1e-12 abs on O(1) norms)
        np.testing.assert_allclose(out["norm"], ref["norm"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(out["y_end"], ref["y_end"], rtol=0, atol=1e-12)
    a = sweep(toy, key, 7, chunk_size=2, progress=False)
    b = sweep(toy, key, 7, chunk_size=5, progress=False)
    np.testing.assert_array_equal(a["norm"], b["norm"])


def test_keys_independent_per_realisation():
    out = sweep(lambda k, p: jax.random.normal(k, (64,)), jax.random.key(0), 32,
                chunk_size=8, progress=False)
    assert len({tuple(np.round(row, 12)) for row in out}) == 32
    corr = np.corrcoef(out)
    off = corr[~np.eye(32, dtype=bool)]
    # 64 samples per row: |sample correlation| of independent rows is ~ 1/8; 0.6 is > 4.5 sigma
    assert np.max(np.abs(off)) < 0.6
    # a different n must not shift the first keys' streams in a hidden way: key i is split(key, n)[i]
    direct = jax.vmap(lambda k: jax.random.normal(k, (64,)))(jax.random.split(jax.random.key(0), 32))
    np.testing.assert_array_equal(out, np.asarray(direct))


def test_parameter_grid_order_and_shapes():
    g = grid({"gain": [0.2, 0.5], "m": [1, 2, 3]})
    np.testing.assert_array_equal(g["gain"], [0.2, 0.2, 0.2, 0.5, 0.5, 0.5])
    np.testing.assert_array_equal(g["m"], [1, 2, 3, 1, 2, 3])
    key = jax.random.key(1)
    out = sweep(toy, key, 4, params={"gain": [0.2, 0.5, 0.9]}, chunk_size=5, progress=False)
    assert out["norm"].shape == (3, 4, 5)
    ref = loop_reference(toy, key, 4, {"gain": np.array([0.2, 0.5, 0.9])})
    np.testing.assert_allclose(out["norm"], ref["norm"], rtol=0, atol=1e-12)
    # common random numbers: setting 0 equals a sweep of that setting alone
    alone = sweep(toy, key, 4, params={"gain": np.array([0.2])}, progress=False)
    np.testing.assert_array_equal(out["norm"][0], alone["norm"][0])
    # larger learning gain converges faster on the last batch (mean over keys)
    assert out["norm"][2, :, -1].mean() < out["norm"][0, :, -1].mean()


def test_bad_arguments():
    with pytest.raises(ValueError, match="leading axis"):
        sweep(toy, jax.random.key(0), 2, params={"gain": np.ones(3), "x": np.ones(2)},
              progress=False)
    with pytest.raises(ValueError, match="n must be"):
        sweep(toy, jax.random.key(0), 0, progress=False)
    with pytest.raises(ValueError, match="chunk_size"):
        sweep(toy, jax.random.key(0), 2, chunk_size=0, progress=False)


def test_auto_chunk_fits_memory_budget_and_cpu_cap(tmp_path):
    """chunk_size=None: the chunk XLA compiles fits memory_budget (its own memory analysis of
    a vmap of that many items, measured here), and on CPU a chunk has at most 256 items."""
    import json

    key = jax.random.key(4)

    def compiled_bytes(b):
        kd = jax.random.key_data(jax.random.split(key, b))
        f = jax.jit(jax.vmap(lambda k: toy(jax.random.wrap_key_data(k), None)))
        m = f.lower(kd).compile().memory_analysis()
        return m.temp_size_in_bytes + m.output_size_in_bytes + m.argument_size_in_bytes

    budget = 40 * compiled_bytes(1)
    out = sweep(toy, key, 300, memory_budget=budget, checkpoint_dir=tmp_path / "a",
                progress=False)
    chunk = json.loads((tmp_path / "a" / "manifest.json").read_text())["chunk_size"]
    assert 1 < chunk < 300 and compiled_bytes(chunk) <= budget
    whole = sweep(toy, key, 300, chunk_size=300, progress=False)
    np.testing.assert_allclose(out["norm"], whole["norm"], rtol=0, atol=1e-12)
    sweep(toy, key, 600, checkpoint_dir=tmp_path / "b", progress=False)  # default 2 GiB budget
    assert json.loads((tmp_path / "b" / "manifest.json").read_text())["chunk_size"] == 256


def test_stats_and_plot(tmp_path):
    v = np.random.default_rng(0).lognormal(size=(50, 6))
    s = sweep_stats(v, q=(0.1, 0.5, 0.9))
    np.testing.assert_allclose(s.mean, v.mean(0), rtol=1e-14)
    np.testing.assert_allclose(s.std, v.std(0, ddof=1), rtol=1e-14)
    np.testing.assert_allclose(s.quantiles[1], np.median(v, 0), rtol=1e-14)
    assert s.quantiles.shape == (3, 6) and s.n == 50
    assert set(s.as_dict()) == {"mean", "std", "quantiles", "n"}
    fig = plot_sweep(v)
    assert len(fig.axes[0].lines) == 1
    np.testing.assert_allclose(fig.axes[0].lines[0].get_ydata(), np.median(v, 0), rtol=1e-14)
    assert plotting.save(fig, tmp_path / "sweep.png") == [str(tmp_path / "sweep.png")]


def test_checkpoint_reuse_and_stale_configuration(tmp_path):
    key = jax.random.key(5)
    first = sweep(toy, key, 6, chunk_size=2, checkpoint_dir=tmp_path, progress=False)
    files = sorted(tmp_path.glob("chunk_*.npz"))
    assert len(files) == 3 and (tmp_path / "manifest.json").exists()
    stamp = {f: f.stat().st_mtime_ns for f in files}
    again = sweep(toy, key, 6, chunk_size=2, checkpoint_dir=tmp_path, progress=False)
    np.testing.assert_array_equal(first["norm"], again["norm"])
    assert {f: f.stat().st_mtime_ns for f in files} == stamp  # loaded, not recomputed

    # a changed closed-over constant changes the trace constants -> new hash, stale chunks dropped
    shift = jnp.asarray(1.0)
    changed = sweep(lambda k, p: jax.tree.map(lambda x: x + shift, toy(k, p)), key, 6,
                    chunk_size=2, checkpoint_dir=tmp_path, progress=False)
    np.testing.assert_allclose(changed["norm"], first["norm"] + 1.0, rtol=0, atol=1e-12)
    # a different key or n: recomputed too
    other = sweep(toy, jax.random.key(6), 6, chunk_size=2, checkpoint_dir=tmp_path, progress=False)
    assert not np.allclose(other["norm"], first["norm"])
    back = sweep(toy, key, 6, chunk_size=2, checkpoint_dir=tmp_path, progress=False)
    np.testing.assert_array_equal(back["norm"], first["norm"])


KILL_SCRIPT = TOY + textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from jilmpc.sweep import sweep

    def slow(x):
        time.sleep(0.25)
        return np.zeros(x.shape, x.dtype)

    def fn(key, params):
        out = toy(key, params)
        z = jax.pure_callback(slow, jax.ShapeDtypeStruct((), jnp.float64), out["norm"][0],
                              vmap_method="expand_dims")
        return {"norm": out["norm"] + z}

    res = sweep(fn, jax.random.key(11), 16, chunk_size=2, checkpoint_dir=sys.argv[1],
                progress=False)
    np.save(sys.argv[2], res["norm"])
    """
)


def _env(**extra):
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    env.update(extra)
    return env


def test_interrupted_then_resumed_equals_uninterrupted(tmp_path):
    script = tmp_path / "kill_sweep.py"
    script.write_text(KILL_SCRIPT)
    ck = tmp_path / "ck"
    proc = subprocess.Popen([sys.executable, str(script), str(ck), str(tmp_path / "a.npy")],
                            env=_env(), cwd=ROOT)
    deadline = time.time() + 90
    while time.time() < deadline and len(list(ck.glob("chunk_*.npz"))) < 2:
        time.sleep(0.02)
        assert proc.poll() is None, "sweep finished or crashed before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = sorted(ck.glob("chunk_*.npz"))
    assert 2 <= len(done) < 8, f"killed after {len(done)} of 8 chunks"
    stamp = {f: f.stat().st_mtime_ns for f in done}
    subprocess.run([sys.executable, str(script), str(ck), str(tmp_path / "resumed.npy")],
                   env=_env(), cwd=ROOT, check=True)
    assert {f: f.stat().st_mtime_ns for f in done} == stamp  # finished chunks were reused
    assert len(list(ck.glob("chunk_*.npz"))) == 8
    assert not list(ck.glob(".tmp-*"))
    subprocess.run([sys.executable, str(script), str(tmp_path / "ck2"), str(tmp_path / "full.npy")],
                   env=_env(), cwd=ROOT, check=True)
    np.testing.assert_array_equal(np.load(tmp_path / "resumed.npy"), np.load(tmp_path / "full.npy"))


SHARD_SCRIPT = TOY + textwrap.dedent(
    """
    import sys
    import numpy as np
    from jilmpc.sweep import sweep
    assert len(jax.devices()) == 4, jax.devices()
    key = jax.random.key(2)
    params = {"gain": [0.3, 0.6, 0.9]}
    multi = sweep(toy, key, 10, params=params, chunk_size=8, progress=False)
    single = sweep(toy, key, 10, params=params, chunk_size=8, devices=jax.devices()[:1],
                   progress=False)
    auto = sweep(toy, key, 10, params=params, progress=False)
    np.savez(sys.argv[1], multi=multi["norm"], single=single["norm"], auto=auto["norm"])
    """
)


def test_sharded_over_four_devices_equals_single_device(tmp_path):
    script = tmp_path / "shard_sweep.py"
    script.write_text(SHARD_SCRIPT)
    out = tmp_path / "shard.npz"
    subprocess.run([sys.executable, str(script), str(out)], cwd=ROOT, check=True,
                   env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=4"))
    z = np.load(out)
    assert z["multi"].shape == (3, 10, 5)
    np.testing.assert_allclose(z["multi"], z["single"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(z["auto"], z["single"], rtol=0, atol=1e-12)
    # and equal to this process's (1-device) run
    here = sweep(toy, jax.random.key(2), 10, params={"gain": [0.3, 0.6, 0.9]}, progress=False)
    np.testing.assert_allclose(z["multi"], here["norm"], rtol=0, atol=1e-12)
