"""jl.sweep: sharding, chunking, key independence, resumable checkpoints, statistics.

References are independent: an explicit Python loop over ``fn(key_i, p)``
(``jax.random.split`` keys), NumPy statistics, and a fresh uninterrupted run.
"""

import hashlib
import importlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jilmpc as jl
from jilmpc import plotting
from jilmpc.plotting import plot_sweep
from jilmpc.sweep import grid, sweep, sweep_stats

sweep_module = importlib.import_module("jilmpc.sweep")  # jl.sweep is the function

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


def test_sweep_of_simulate_equals_a_loop_of_simulate_over_the_same_keys():
    """jl.sweep over jl.simulate (a noisy plant under ILMPC) equals jl.simulate called once
    per key in a Python loop, realisation i with key split(key, n)[i]; chunk 2 of 5 items
    also runs the padded last chunk."""
    A = np.array([[0.8, 0.1], [0.0, 0.6]])
    B, C, N = np.array([[1.0], [0.5]]), np.array([[1.0, 0.3]]), 8
    plant = jl.LinearPlant(jl.StateSpace(A * 1.05, B * 1.2, C), N=N,
                           noise=jl.Noise(Qx=1e-4, Rn=1e-4))
    ctrl = jl.ILMPC(jl.StateSpace(A, B, C), reference=np.sin(np.linspace(0.0, 3.0, N))[:, None],
                    p=4, m=2, W=0.1, noise=jl.Noise(Qx=0.1, Qu=1e-4, Rn=1e-4))

    def fn(k, p):
        rec = jl.simulate(plant, ctrl, 3, k)
        return {"y": rec.y, "u": rec.u, "status": rec.status}

    key = jax.random.key(14)
    out = sweep(fn, key, 5, chunk_size=2, progress=False)
    loop = [jl.simulate(plant, ctrl, 3, k) for k in jax.random.split(key, 5)]
    # vmapped vs one realisation per call: the same QP iterations per lane, equal to rounding (1e-12 abs, |y| ~ 1)
    np.testing.assert_allclose(out["y"], np.stack([r.y for r in loop]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(out["u"], np.stack([r.u for r in loop]), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(out["status"], np.stack([r.status for r in loop]))
    assert not np.allclose(out["y"][0], out["y"][1])  # the keys differ, so do the noises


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
    # one integer rule: a float count is an error, never truncated; NumPy integers are counts
    for bad in (2.7, True, "3"):
        with pytest.raises(TypeError, match="n must be an integer"):
            sweep(toy, jax.random.key(0), bad, progress=False)
    with pytest.raises(TypeError, match="chunk_size must be an integer"):
        sweep(toy, jax.random.key(0), 4, chunk_size=2.5, progress=False)
    out = sweep(toy, jax.random.key(0), np.int64(3), chunk_size=np.int32(2), progress=False)
    assert out["norm"].shape == (3, 5)
    for bad in (0.5, "0", jax.random.split(jax.random.key(0), 2)):
        with pytest.raises(TypeError, match="sweep: key"):
            sweep(toy, bad, 3, progress=False)
    legacy = sweep(toy, jax.random.PRNGKey(0), 3, chunk_size=2, progress=False)
    np.testing.assert_array_equal(legacy["norm"], out["norm"])  # the same stream as key(0)


def test_more_cpu_devices_than_cores_is_a_warning(monkeypatch):
    # a closed-loop grid sweep deadlocked in XLA's CPU runtime on 4 CPU devices of 2 cores;
    # sweep warns where the process has more CPU devices than cores, and still runs
    mod = importlib.import_module("jilmpc.sweep")
    f = lambda k, p: jax.random.normal(k, (2,))
    ref = sweep(f, jax.random.key(0), 4, progress=False)
    n_dev = len(jax.devices())
    monkeypatch.setattr(mod, "_cores", lambda: n_dev)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sweep(f, jax.random.key(0), 4, progress=False)
    monkeypatch.setattr(mod, "_cores", lambda: n_dev - 1)
    with pytest.warns(RuntimeWarning, match=f"{n_dev} CPU devices of this process on "
                                            f"{n_dev - 1} cores.*jax_num_cpu_devices"):
        out = sweep(f, jax.random.key(0), 4, progress=False)
    np.testing.assert_array_equal(out, ref)


def test_grid_work_on_params_alone_runs_once_per_block_and_matches_a_loop(tmp_path):
    """With a grid, a chunk vmaps blocks of realisations of one setting: what fn computes
    from params alone is batched over the blocks, not the items (the shape a callback sees),
    and every item equals the explicit loop, also when a resumed checkpoint's missing items
    start inside a block (chunk 2 → block 2, then chunk 3 → block 3 from item 2)."""
    seen = []

    def spy(a):
        seen.append(a.shape)
        return a

    def fn(k, p):
        g = jax.pure_callback(spy, jax.ShapeDtypeStruct((), jnp.float64), p["gain"] * 1.0,
                              vmap_method="expand_dims")
        return toy(k, {"gain": g})

    key = jax.random.key(9)
    params = {"gain": np.array([0.2, 0.5, 0.9])}
    ref = loop_reference(toy, key, 6, params)
    out = sweep(fn, key, 6, params=params, chunk_size=6, progress=False)
    # a chunk of 6 items is 1 block of 6 (n = 6): the callback sees the 1 block's parameter
    assert seen and set(seen) == {(1,)}, seen
    np.testing.assert_allclose(out["norm"], ref["norm"], rtol=0, atol=1e-12)
    plain = sweep(toy, key, 6, params=params, chunk_size=6, progress=False)  # no callback
    np.testing.assert_allclose(plain["norm"], ref["norm"], rtol=0, atol=1e-12)
    full = sweep(toy, key, 6, params=params, chunk_size=2, checkpoint_dir=tmp_path,
                 progress=False)
    assert [(c["lo"], c["hi"]) for c in _manifest(tmp_path)["chunks"]][:2] == [(0, 2), (2, 4)]
    _interrupt_after(tmp_path, 1)  # items 0-1 finished; item 2 is inside a block of 3
    resumed = sweep(toy, key, 6, params=params, chunk_size=3, checkpoint_dir=tmp_path,
                    progress=False)
    assert [(c["lo"], c["hi"]) for c in _manifest(tmp_path)["chunks"]][:3] == [
        (0, 2), (2, 3), (3, 6)]
    np.testing.assert_allclose(resumed["norm"], full["norm"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(resumed["norm"], ref["norm"], rtol=0, atol=1e-12)


def test_auto_chunk_fits_memory_budget_and_cpu_cap(tmp_path, monkeypatch):
    """chunk_size=None: the chunk XLA compiles fits memory_budget (its own memory analysis of
    a vmap of that many items, measured here), on CPU a chunk has at most 256 items, and it
    fits the CPU byte cap under the default budget, spread evenly over the chunks it makes."""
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
    # the CPU byte cap applies under the default budget (here set to 40 x one item's bytes)
    monkeypatch.setitem(sweep_module._MAX_AUTO_BYTES, "cpu", budget)
    capped = sweep(toy, key, 300, checkpoint_dir=tmp_path / "c", progress=False)
    chunk = json.loads((tmp_path / "c" / "manifest.json").read_text())["chunk_size"]
    assert 1 < chunk < 256 and compiled_bytes(chunk) <= budget
    # a shrunk chunk is spread evenly: the padded last chunk wastes less than one item per
    # chunk (the memory model alone gave 134 on the development VM: 3 x 134 for 300 items)
    n_chunks = -(-300 // chunk)
    assert n_chunks * chunk - 300 < n_chunks, (chunk, n_chunks)
    np.testing.assert_allclose(capped["norm"], whole["norm"], rtol=0, atol=1e-12)


def test_auto_chunk_of_a_grid_holds_few_settings(tmp_path):
    """chunk_size=None with a grid: on CPU at most 32 items per device, or one block where a
    setting's realisations are more (module constant), and the values those of a loop."""
    key = jax.random.key(5)
    n_dev = len(jax.devices())
    params = {"gain": np.linspace(0.2, 0.7, 20)}
    out = sweep(toy, key, 4, params=params, checkpoint_dir=tmp_path / "a", progress=False)
    cap = sweep_module._MAX_AUTO_GRID_PER_DEVICE["cpu"]
    assert _manifest(tmp_path / "a")["chunk_size"] == min(cap * n_dev, -(-80 // (4 * n_dev)) * 4 * n_dev)
    ref = loop_reference(toy, key, 4, params)
    np.testing.assert_allclose(out["norm"], ref["norm"], rtol=0, atol=1e-12)
    # 100 realisations per setting: one block (100 items) per device, more than the cap
    two = {"gain": np.array([0.3, 0.6])}
    sweep(toy, key, 100, params=two, checkpoint_dir=tmp_path / "b", progress=False)
    assert _manifest(tmp_path / "b")["chunk_size"] == 100 * n_dev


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


def _state(folder):
    """Every file in a checkpoint folder: name -> (bytes, mtime_ns)."""
    return {f.name: (f.read_bytes(), f.stat().st_mtime_ns) for f in sorted(folder.iterdir())}


def _chunks(folder):
    return sorted(f.name for f in folder.glob("chunk_*.npz"))


def _manifest(folder):
    return json.loads((folder / "manifest.json").read_text())


def test_checkpoint_reuse_and_changed_configuration(tmp_path):
    key = jax.random.key(5)
    first = sweep(toy, key, 6, chunk_size=2, checkpoint_dir=tmp_path, progress=False)
    assert len(_chunks(tmp_path)) == 3
    m = _manifest(tmp_path)
    assert [(c["lo"], c["hi"]) for c in m["chunks"]] == [(0, 2), (2, 4), (4, 6)]
    for c in m["chunks"]:  # the manifest's checksum is the file's SHA-256
        assert c["sha256"] == hashlib.sha256((tmp_path / c["file"]).read_bytes()).hexdigest()
    before = _state(tmp_path)
    again = sweep(toy, key, 6, chunk_size=2, checkpoint_dir=tmp_path, progress=False)
    np.testing.assert_array_equal(first["norm"], again["norm"])
    assert _state(tmp_path) == before  # loaded, nothing rewritten

    # another configuration: a closed-over constant (trace constants), the key, n, config
    shift = jnp.asarray(1.0)

    def shifted(k, p):
        return jax.tree.map(lambda x: x + shift, toy(k, p))

    for fn, k, n, extra in ((shifted, key, 6, None), (toy, jax.random.key(6), 6, None),
                            (toy, key, 7, None), (toy, key, 6, {"plant": "other"})):
        with pytest.raises(ValueError, match="overwrite=True") as err:
            sweep(fn, k, n, chunk_size=2, checkpoint_dir=tmp_path, config=extra, progress=False)
        assert str(tmp_path) in str(err.value) and "new checkpoint_dir" in str(err.value)
        assert _state(tmp_path) == before  # nothing deleted or overwritten
    # the user asks: the old checkpoint goes, the new configuration is computed and saved
    changed = sweep(shifted, key, 6, chunk_size=2, checkpoint_dir=tmp_path, overwrite=True,
                    progress=False)
    np.testing.assert_allclose(changed["norm"], first["norm"] + 1.0, rtol=0, atol=1e-12)
    assert len(_chunks(tmp_path)) == 3 and _state(tmp_path) != before
    back = sweep(toy, key, 6, chunk_size=2, checkpoint_dir=tmp_path, overwrite=True,
                 progress=False)
    np.testing.assert_array_equal(back["norm"], first["norm"])
    with pytest.raises(TypeError, match="overwrite"):
        sweep(toy, key, 6, checkpoint_dir=tmp_path, overwrite="yes", progress=False)
    # a checkpoint in the previous format (manifest without "format", chunk_00000.npz): refused
    old = tmp_path / "old"
    old.mkdir()
    (old / "manifest.json").write_text(json.dumps({"config_hash": "0" * 64, "n": 6, "done": [0]}))
    np.savez(old / "chunk_00000.npz", leaf_0=np.zeros(2), __config_hash__=np.asarray("0" * 64),
             __n_leaves__=np.asarray(1))
    before = _state(old)
    with pytest.raises(ValueError, match="older jilmpc"):
        sweep(toy, key, 6, chunk_size=2, checkpoint_dir=old, progress=False)
    assert _state(old) == before


def _interrupt_after(folder, n_chunks):
    """The folder as a run killed after its first n_chunks chunks leaves it (the manifest
    lists what was written before it; later chunk files never existed)."""
    m = _manifest(folder)
    for c in m["chunks"][n_chunks:]:
        (folder / c["file"]).unlink()
    m["chunks"] = m["chunks"][:n_chunks]
    (folder / "manifest.json").write_text(json.dumps(m))


def test_resume_with_another_chunk_size_keeps_finished_chunks(tmp_path):
    key = jax.random.key(8)
    full = sweep(toy, key, 10, chunk_size=2, checkpoint_dir=tmp_path, progress=False)
    _interrupt_after(tmp_path, 2)  # items 0-3 finished
    kept = _state(tmp_path)
    kept.pop("manifest.json")
    resumed = sweep(toy, key, 10, chunk_size=4, checkpoint_dir=tmp_path, progress=False)
    state = _state(tmp_path)
    assert all(state[name] == v for name, v in kept.items())  # finished chunks untouched
    assert [(c["lo"], c["hi"]) for c in _manifest(tmp_path)["chunks"]] == [
        (0, 2), (2, 4), (4, 8), (8, 10)]
    # per-item arithmetic does not depend on the chunk: bitwise equal
    np.testing.assert_array_equal(resumed["norm"], full["norm"])
    np.testing.assert_array_equal(resumed["y_end"], full["y_end"])


def _flip(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def _truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _empty(path):
    path.write_bytes(b"")


def _other_values(path):
    """A well-formed chunk of this sweep with wrong numbers: only the checksum can tell."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["leaf_0"] = arrays["leaf_0"] + 1.0
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


@pytest.mark.parametrize("damage", [_flip, _truncate, _empty, _other_values])
def test_corrupt_chunk_is_named_moved_aside_and_recomputed_alone(tmp_path, damage):
    key = jax.random.key(9)
    full = sweep(toy, key, 6, chunk_size=2, checkpoint_dir=tmp_path, progress=False)
    names = _chunks(tmp_path)
    bad = tmp_path / names[1]
    damage(bad)
    damaged = bad.read_bytes()
    before = _state(tmp_path)
    with pytest.warns(RuntimeWarning, match="corrupt") as rec:
        again = sweep(toy, key, 6, chunk_size=2, checkpoint_dir=tmp_path, progress=False)
    assert len(rec) == 1 and str(bad) in str(rec[0].message)
    np.testing.assert_array_equal(again["norm"], full["norm"])
    np.testing.assert_array_equal(again["y_end"], full["y_end"])
    state = _state(tmp_path)
    assert state[names[1] + ".corrupt-1"][0] == damaged  # kept for the user
    for name in (names[0], names[2]):
        assert state[name] == before[name]  # the good chunks were not recomputed
    assert state[names[1]] != before[names[1]]
    with warnings.catch_warnings():  # repaired: the next run is clean
        warnings.simplefilter("error")
        sweep(toy, key, 6, chunk_size=2, checkpoint_dir=tmp_path, progress=False)


@pytest.mark.parametrize("text", ["{not json", '{"config_hash": 3}', "[1, 2]", "", None])
def test_corrupt_or_missing_manifest_is_rebuilt_from_verified_chunks(tmp_path, text):
    key = jax.random.key(10)
    full = sweep(toy, key, 6, chunk_size=2, checkpoint_dir=tmp_path, progress=False)
    good = _manifest(tmp_path)
    chunks_before = {k: v for k, v in _state(tmp_path).items() if k.startswith("chunk_")}
    if text is None:
        (tmp_path / "manifest.json").unlink()
    else:
        (tmp_path / "manifest.json").write_text(text)
    with pytest.warns(RuntimeWarning, match="rebuilt from the chunks that verify") as rec:
        again = sweep(toy, key, 6, chunk_size=2, checkpoint_dir=tmp_path, progress=False)
    assert len(rec) == 1 and str(tmp_path) in str(rec[0].message)
    np.testing.assert_array_equal(again["norm"], full["norm"])
    state = _state(tmp_path)
    assert {k: v for k, v in state.items() if k.startswith("chunk_")} == chunks_before
    assert _manifest(tmp_path) == good  # rebuilt: same hash, ranges and checksums
    if text is not None:
        assert state["manifest.json.corrupt-1"][0] == text.encode()


def test_lost_manifest_and_corrupt_chunk_adopts_only_what_verifies(tmp_path):
    """Without the manifest's checksums a damaged chunk is still found (the zip's CRC-32, the
    stored configuration hash and item range), moved aside and recomputed."""
    key = jax.random.key(12)
    full = sweep(toy, key, 6, chunk_size=2, checkpoint_dir=tmp_path, progress=False)
    names = _chunks(tmp_path)
    (tmp_path / "manifest.json").unlink()
    _flip(tmp_path / names[2])
    with pytest.warns(RuntimeWarning) as rec:
        again = sweep(toy, key, 6, chunk_size=2, checkpoint_dir=tmp_path, progress=False)
    messages = sorted(str(w.message) for w in rec)
    assert len(messages) == 2 and str(tmp_path / names[2]) in messages[0]
    assert "no manifest.json" in messages[1]
    np.testing.assert_array_equal(again["norm"], full["norm"])
    assert (tmp_path / (names[2] + ".corrupt-1")).exists()
    assert [c["file"] for c in _manifest(tmp_path)["chunks"]] == names


def test_unlisted_chunk_is_adopted_listed_missing_chunk_recomputed(tmp_path):
    key = jax.random.key(13)
    full = sweep(toy, key, 8, chunk_size=2, checkpoint_dir=tmp_path, progress=False)
    m = _manifest(tmp_path)
    names = [c["file"] for c in m["chunks"]]
    # killed after a chunk's os.replace but before the manifest's: the chunk is on disk only
    m["chunks"] = m["chunks"][:-1]
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    # and an unfinished temporary file of that run
    (tmp_path / f".tmp-999-{names[0]}").write_bytes(b"partial")
    before = _state(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = sweep(toy, key, 8, chunk_size=2, checkpoint_dir=tmp_path, progress=False)
    np.testing.assert_array_equal(again["norm"], full["norm"])
    assert [c["file"] for c in _manifest(tmp_path)["chunks"]] == names
    assert _state(tmp_path)[names[-1]] == before[names[-1]]  # adopted, not recomputed
    assert not list(tmp_path.glob(".tmp-*"))
    # a listed chunk that is gone: named, recomputed
    (tmp_path / names[1]).unlink()
    with pytest.warns(RuntimeWarning, match="listed in manifest.json but missing") as rec:
        again = sweep(toy, key, 8, chunk_size=2, checkpoint_dir=tmp_path, progress=False)
    assert str(tmp_path / names[1]) in str(rec[0].message)
    np.testing.assert_array_equal(again["norm"], full["norm"])
    assert _chunks(tmp_path) == names


# The sweep is killed while it writes chunk STOP: its os.replace is held (the chunk's bytes
# are in the temporary file, fsynced, not yet renamed), a marker file says so, and the test
# sends SIGKILL. No sleeps: where the process stops does not depend on timing.
KILL_SCRIPT = TOY + textwrap.dedent(
    """
    import os, sys, threading
    import numpy as np
    from jilmpc.sweep import sweep

    ck, out, stop = sys.argv[1], sys.argv[2], int(sys.argv[3])
    real_replace = os.replace

    def held_replace(src, dst):
        if stop >= 0 and os.path.basename(dst).startswith("chunk_") and len(
                [f for f in os.listdir(ck) if f.startswith("chunk_")]) == stop:
            open(os.path.join(os.path.dirname(ck), "stopped"), "w").close()
            threading.Event().wait()  # until SIGKILL
        return real_replace(src, dst)

    os.replace = held_replace
    res = sweep(toy, jax.random.key(11), 16, chunk_size=2, checkpoint_dir=ck, progress=False)
    np.savez(out, norm=res["norm"], y_end=res["y_end"])
    """
)


def _env(**extra):
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    env.update(extra)
    return env


def test_killed_mid_write_then_resumed_equals_uninterrupted(tmp_path):
    script = tmp_path / "kill_sweep.py"
    script.write_text(KILL_SCRIPT)
    ck = tmp_path / "ck"
    marker = tmp_path / "stopped"
    proc = subprocess.Popen([sys.executable, str(script), str(ck), str(tmp_path / "a.npz"), "3"],
                            env=_env(), cwd=ROOT)
    try:
        deadline = time.time() + 120
        while not marker.exists():
            assert proc.poll() is None, "the sweep ended before it reached chunk 3"
            assert time.time() < deadline, "the sweep did not reach chunk 3 in 120 s"
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert len(_chunks(ck)) == 3  # chunks 0-2 finished, chunk 3 only in its temporary file
    assert len(list(ck.glob(".tmp-*"))) == 1
    assert len(_manifest(ck)["chunks"]) == 3
    finished = {k: v for k, v in _state(ck).items() if k.startswith("chunk_")}
    subprocess.run([sys.executable, str(script), str(ck), str(tmp_path / "resumed.npz"), "-1"],
                   env=_env(), cwd=ROOT, check=True)
    state = _state(ck)
    assert all(state[k] == v for k, v in finished.items())  # finished chunks were reused
    assert len(_chunks(ck)) == 8 and not list(ck.glob(".tmp-*"))
    resumed = np.load(tmp_path / "resumed.npz")
    full = sweep(toy, jax.random.key(11), 16, chunk_size=2, progress=False)  # uninterrupted
    np.testing.assert_array_equal(resumed["norm"], full["norm"])  # bitwise
    np.testing.assert_array_equal(resumed["y_end"], full["y_end"])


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

    # a per-item iteration count in a while loop, as a QP solver's: under vmap its predicate
    # reduces over the batch, which must stay on each device (no collective per iteration)
    def newton(key, params):
        a = 1.0 + 99.0 * jax.random.uniform(key)
        def body(c):
            x, k = c
            return 0.5 * (x + a / x), k + 1
        x, k = jax.lax.while_loop(lambda c: jnp.abs(c[0] ** 2 - a) > 1e-12 * a, body, (a, 0))
        return {"x": x, "k": k}

    loops = sweep(newton, key, 16, chunk_size=16, progress=False)
    loops1 = sweep(newton, key, 16, chunk_size=16, devices=jax.devices()[:1], progress=False)
    from jilmpc.sweep import _RUNNERS
    from jax.sharding import Mesh, NamedSharding, PartitionSpec
    (run4,) = [r for k, r in _RUNNERS[newton].items() if len(k[2]) == 4]
    kd = jax.random.key_data(jax.random.split(key, 16))
    kd = jax.device_put(kd, NamedSharding(Mesh(np.array(jax.devices()), ("d",)), PartitionSpec("d")))
    hlo = run4.lower(kd, None).compile().as_text()
    collectives = sum(hlo.count(op) for op in ("all-reduce", "all-gather", "collective-permute",
                                               "all-to-all"))
    np.savez(sys.argv[1], multi=multi["norm"], single=single["norm"], auto=auto["norm"],
             x=loops["x"], k=loops["k"], x1=loops1["x"], k1=loops1["k"],
             collectives=collectives, a=np.asarray([1.0 + 99.0 * jax.random.uniform(k)
                                                    for k in jax.random.split(key, 16)]))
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
    # per-item while loops: the same iterates on 4 devices as on one, each item's own count,
    # and the compiled chunk holds no cross-device collective
    np.testing.assert_array_equal(z["x"], z["x1"])
    np.testing.assert_array_equal(z["k"], z["k1"])
    np.testing.assert_allclose(z["x"], np.sqrt(z["a"]), rtol=1e-12)
    assert len(set(z["k"].tolist())) > 1
    assert int(z["collectives"]) == 0
