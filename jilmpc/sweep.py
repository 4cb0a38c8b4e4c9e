"""Monte-Carlo sweeps over PRNG keys and parameter grids: vmap, chunks, devices, resume.

``sweep(fn, key, n)`` evaluates ``fn(key_i, params_p)`` for ``n`` independent
realisations (keys ``jax.random.split(key, n)``) and, optionally, for every
parameter setting ``p`` of a grid, as one ``jax.vmap`` per chunk of work items.
Each chunk is laid out along a 1-D ``jax.sharding.Mesh`` over ``devices`` (axis
``"d"``) with ``NamedSharding`` and run by one ``jax.jit`` with
``in_shardings``/``out_shardings``: XLA partitions the batch, there is no
scheduler of ours. Several hosts: call ``jax.distributed.initialize()`` in every
process first; ``jax.devices()`` then lists the devices of all hosts, inputs are
assembled with ``jax.make_array_from_callback`` (each host holds the same keys)
and results are gathered with ``multihost_utils.process_allgather``, so every
process returns the full result (only process 0 writes checkpoints).

Work items are ordered parameter-major: item ``i`` is setting ``i // n`` with
realisation ``i % n``. The same ``n`` keys are used for every setting (common
random numbers), so differences between settings are not blurred by noise.
Realisation keys depend only on ``key`` and ``n``, never on chunking or devices,
so chunking and sharding do not change results.

Resuming: with ``checkpoint_dir`` every finished chunk is written atomically
(``chunk_00003.npz`` via a temporary file and ``os.replace``) together with a
JSON manifest. Both carry a configuration hash of: the traced computation of
``fn`` (its jaxpr with Python addresses removed, and the values of every array
it closes over, e.g. controller weights), the keys, the parameter values, ``n``
and the chunk size. A re-run with the same hash loads finished chunks and
computes only the rest, so an interrupted-then-resumed sweep returns exactly the
arrays of an uninterrupted one; a different hash discards the old chunks.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import re
import weakref
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as PS

__all__ = ["grid", "sweep", "sweep_stats", "SweepStats", "config_hash"]

DEFAULT_MEMORY_BUDGET = 2 * 2**30  # bytes per chunk when chunk_size is not given (an upper bound)
_MAX_AUTO_CHUNK = 4096
# Most items per device in an automatic chunk, by platform: on CPU the vmapped closed loop
# is fastest at 64-256 lanes and slower beyond, where the lanes' working set leaves the
# cache (benchmarks/results_sweep.txt).
_MAX_AUTO_PER_DEVICE = {"cpu": 256}
# fn -> {(key impl, has params, devices): {(chunk items, params structure, shapes): bytes}}:
# the compiled chunk's memory (arguments + outputs + temporaries) per chunk size
_CHUNK_MEMORY: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
# fn -> {(key impl, has params, devices): jitted vmapped runner}: a repeated sweep of the
# same fn reuses its compiled chunk function (XLA's cache is keyed by the jitted callable).
_RUNNERS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def grid(axes: Mapping[str, Sequence[Any]]) -> dict[str, np.ndarray]:
    """Cartesian product of parameter lists as a dict of stacked arrays.

    ``grid({"R": [0.1, 0.01], "m": [5, 10, 20]})`` gives 6 settings in
    ``itertools.product`` order (the last key varies fastest):
    ``{"R": [0.1, 0.1, 0.1, 0.01, 0.01, 0.01], "m": [5, 10, 20, 5, 10, 20]}``.
    A result of ``sweep`` over it reshapes to ``(2, 3, n, ...)``.

    Returns:
        dict of arrays with leading axis ``prod(len(v))``.
    """
    if not isinstance(axes, Mapping) or not axes:
        raise ValueError("grid: pass a non-empty dict {name: list of values}")
    names = list(axes)
    lists = []
    for name in names:
        vals = list(axes[name]) if not isinstance(axes[name], np.ndarray) else list(axes[name])
        if not vals:
            raise ValueError(f"grid: parameter {name!r} has no values")
        lists.append(vals)
    combos = list(itertools.product(*lists))
    return {name: np.stack([np.asarray(c[j]) for c in combos]) for j, name in enumerate(names)}


def _is_grid_spec(params) -> bool:
    return isinstance(params, Mapping) and bool(params) and all(
        isinstance(v, (list, tuple)) for v in params.values()
    )


def _typed_keys(key, n: int):
    if not jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.wrap_key_data(jnp.asarray(key, jnp.uint32))
    if key.shape != ():
        raise ValueError(f"sweep: key must be a single PRNG key, got shape {key.shape}")
    return jax.random.split(key, n)


def _hash_update_tree(h, tree) -> None:
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    h.update(str(treedef).encode())
    for leaf in leaves:
        arr = np.asarray(leaf)
        h.update(f"{arr.dtype}{arr.shape}".encode())
        h.update(np.ascontiguousarray(arr).tobytes())


def config_hash(fn: Callable, keys, params, n: int, chunk_size: int, extra: Any = None) -> str:
    """SHA-256 of the sweep configuration (see the module docstring)."""
    h = hashlib.sha256()
    h.update(f"jilmpc.sweep/1 n={n} chunk={chunk_size} x64={jax.config.jax_enable_x64}".encode())
    h.update(str(jax.random.key_impl(keys)).encode())
    h.update(np.ascontiguousarray(np.asarray(jax.random.key_data(keys))).tobytes())
    _hash_update_tree(h, params)
    k0 = keys[0]
    p0 = None if params is None else jax.tree.map(lambda a: jnp.asarray(a)[0], params)
    closed = jax.make_jaxpr(fn)(k0, p0)
    text = re.sub(r"0x[0-9a-fA-F]+", "0x", str(closed.jaxpr))
    h.update(text.encode())
    for c in closed.consts:
        try:
            arr = np.asarray(c)
        except Exception:  # opaque constants (e.g. typed keys)
            arr = np.asarray(jax.random.key_data(c))
        h.update(f"{arr.dtype}{arr.shape}".encode())
        h.update(np.ascontiguousarray(arr).tobytes())
    if extra is not None:
        h.update(json.dumps(extra, sort_keys=True, default=str).encode())
    return h.hexdigest()


def _auto_chunk(run_chunk, key_data, params, idx_n, devices, shard, total: int, budget: int,
                cache: dict) -> int:
    """Chunk size from XLA's memory analysis (arguments + outputs + temporaries) of the
    compiled chunk function itself.

    First the largest chunk wanted (all items, capped per device on CPU) is compiled; if it
    fits ``budget`` it is used, and its executable is the one the sweep then runs (no extra
    compile). Otherwise a second compile on ``n_dev`` items gives a linear model
    (fixed + per-item bytes) and the model's chunk is shrunk until its compiled program fits.
    Memory per chunk size is cached per function.
    """
    n_dev = len(devices)

    def used(size):
        probe = np.arange(size) % idx_n
        pp = None if params is None else jax.tree.map(
            lambda a: _put(a[np.zeros_like(probe)], shard), params)
        sig = (size, str(jax.tree.structure(pp)),
               tuple((a.shape, str(a.dtype)) for a in jax.tree.leaves(pp)))
        if sig not in cache:
            try:
                mem = run_chunk.lower(_put(key_data[probe], shard), pp).compile().memory_analysis()
                cache[sig] = float(mem.temp_size_in_bytes + mem.output_size_in_bytes
                                   + mem.argument_size_in_bytes)
            except Exception:  # pragma: no cover - memory analysis unavailable on this backend
                cache[sig] = 0.0
        return cache[sig]

    def round_dev(c):
        return max(n_dev, -(-int(c) // n_dev) * n_dev)

    cap = _MAX_AUTO_PER_DEVICE.get(devices[0].platform, _MAX_AUTO_CHUNK) * n_dev
    target = round_dev(min(total, cap, _MAX_AUTO_CHUNK))
    big = used(target)
    if big <= budget or target == n_dev:
        return target
    small = used(n_dev)
    slope = max((big - small) / (target - n_dev), 1.0)
    chunk = round_dev(min(target - n_dev, n_dev + (budget - small) // slope))
    while chunk > n_dev and used(chunk) > budget:
        chunk = round_dev(chunk * 3 // 4 // n_dev * n_dev)
    return chunk


def _put(arr: np.ndarray, sharding) -> jax.Array:
    if jax.process_count() == 1:
        return jax.device_put(arr, sharding)
    return jax.make_array_from_callback(arr.shape, sharding, lambda idx: arr[idx])


def _gather(tree):
    if jax.process_count() == 1:
        return jax.tree.map(np.asarray, tree)
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _atomic_savez(path: Path, arrays: dict) -> None:
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def sweep(
    fn: Callable,
    key,
    n: int,
    *,
    params=None,
    chunk_size: int | None = None,
    devices: Sequence | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
    progress: bool = True,
    memory_budget: int = DEFAULT_MEMORY_BUDGET,
    config: Any = None,
):
    """Evaluate ``fn(key_i, params_p)`` over ``n`` realisations (and a parameter grid).

    Args:
        fn: ``fn(key, params) -> pytree of arrays`` for ONE realisation and ONE
            setting (``params`` is ``None`` when no grid is given), e.g.
            ``lambda k, p: jl.simulate(plant, ctrl, 20, k).error_norm``. Must be
            jit/vmap-able.
        key: a PRNG key; realisation i uses ``jax.random.split(key, n)[i]``.
        n: number of realisations per setting.
        params: ``None``; a pytree whose leaves share a leading axis of P
            settings; or a dict of lists, expanded to their cartesian product by
            ``grid`` (P = product of the lengths).
        chunk_size: items per vmapped call (rounded up to a multiple of the
            device count). ``None``: sized so a chunk fits ``memory_budget`` bytes
            by XLA's memory analysis of the chunk function compiled for one item
            per device (arguments, outputs and temporaries, all counted per item),
            at most 256 items per device on CPU (larger vmaps run slower there).
        devices: devices to shard each chunk over (default ``jax.devices()``,
            all hosts' devices after ``jax.distributed.initialize``).
        checkpoint_dir: if given, finished chunks are saved there and reused by a
            re-run with the same configuration hash (module docstring).
        progress: draw a tqdm bar advancing once per chunk.
        memory_budget: bytes per chunk for the automatic chunk size.
        config: extra JSON-able data mixed into the configuration hash (use it
            for anything ``fn`` reads that the trace does not see).

    Returns:
        The pytree ``fn`` returns, with NumPy leaves of shape ``(n, ...)``
        (no ``params``) or ``(P, n, ...)``.

    Example:
        >>> out = sweep(lambda k, p: jax.random.normal(k, (3,)) * p["s"], key, 8,
        ...             params={"s": [1.0, 2.0]}, progress=False)   # (2, 8, 3)
    """
    from tqdm.auto import tqdm

    n = int(n)
    if n < 1:
        raise ValueError(f"sweep: n must be a positive integer, got {n}")
    if _is_grid_spec(params):
        params = grid(params)
    if params is not None:
        params = jax.tree.map(np.asarray, params)
        sizes = {leaf.shape[0] if leaf.ndim else None for leaf in jax.tree.leaves(params)}
        if len(sizes) != 1 or None in sizes:
            raise ValueError(
                "sweep: params leaves must share one leading axis (number of settings); "
                f"got leading sizes {sorted(map(str, sizes))}. Use a dict of lists for a grid."
            )
        n_set = sizes.pop()
    else:
        n_set = 1
    total = n_set * n

    keys = _typed_keys(key, n)
    impl = jax.random.key_impl(keys)
    key_data = np.asarray(jax.random.key_data(keys))

    devices = list(jax.devices() if devices is None else devices)
    n_dev = len(devices)
    mesh = Mesh(np.array(devices), ("d",))
    shard = NamedSharding(mesh, PS("d"))

    cache_key = (str(impl), params is None, tuple(devices))
    try:
        per_fn = _RUNNERS.setdefault(fn, {})
    except TypeError:  # fn not weak-referenceable: no reuse across calls
        per_fn = {}
    if cache_key not in per_fn:
        def one(kd, p):
            return fn(jax.random.wrap_key_data(kd, impl=impl), p)

        batched = jax.vmap(one, in_axes=(0, None if params is None else 0))
        in_sh = (shard, None if params is None else shard)
        per_fn[cache_key] = (batched, jax.jit(batched, in_shardings=in_sh, out_shardings=shard))
    batched, run_chunk = per_fn[cache_key]

    if chunk_size is None:
        try:
            mem_cache = _CHUNK_MEMORY.setdefault(fn, {}).setdefault(cache_key, {})
        except TypeError:
            mem_cache = {}
        chunk = _auto_chunk(run_chunk, key_data, params, n, devices, shard, total,
                            memory_budget, mem_cache)
    else:
        chunk = int(chunk_size)
        if chunk < 1:
            raise ValueError(f"sweep: chunk_size must be a positive integer, got {chunk_size}")
        chunk = -(-min(chunk, -(-total // n_dev) * n_dev) // n_dev) * n_dev
    n_chunks = -(-total // chunk)

    ckpt = None
    chash = None
    done: set[int] = set()
    if checkpoint_dir is not None:
        ckpt = Path(checkpoint_dir)
        ckpt.mkdir(parents=True, exist_ok=True)
        chash = config_hash(fn, keys, params, n, chunk, config)
        manifest = ckpt / "manifest.json"
        old = None
        if manifest.exists():
            try:
                old = json.loads(manifest.read_text())
            except (json.JSONDecodeError, OSError):
                old = None
        if old is None or old.get("config_hash") != chash:
            for f in ckpt.glob("chunk_*.npz"):
                f.unlink(missing_ok=True)
        for f in ckpt.glob(".tmp-*"):
            f.unlink(missing_ok=True)
        for i in range(n_chunks):
            if (ckpt / f"chunk_{i:05d}.npz").exists():
                done.add(i)

    out_struct = None
    pieces: list = [None] * n_chunks
    bar = tqdm(total=n_chunks, disable=not progress, desc="sweep", unit="chunk",
               initial=0, leave=False)
    try:
        for c in range(n_chunks):
            lo, hi = c * chunk, min((c + 1) * chunk, total)
            if c in done:
                with np.load(ckpt / f"chunk_{c:05d}.npz") as z:
                    if str(z["__config_hash__"]) == chash:
                        pieces[c] = [z[f"leaf_{j}"] for j in range(int(z["__n_leaves__"]))]
                        bar.update(1)
                        continue
            items = np.arange(lo, lo + chunk)
            items = np.minimum(items, total - 1)  # pad the last chunk by repetition
            kd = _put(key_data[items % n], shard)
            pp = None if params is None else jax.tree.map(
                lambda a, it=items: _put(a[it // n], shard), params)
            out = _gather(run_chunk(kd, pp))
            leaves, out_struct = jax.tree.flatten(out)
            leaves = [np.asarray(leaf)[: hi - lo] for leaf in leaves]
            pieces[c] = leaves
            if ckpt is not None and jax.process_index() == 0:
                arrays = {f"leaf_{j}": leaf for j, leaf in enumerate(leaves)}
                arrays["__config_hash__"] = np.asarray(chash)
                arrays["__n_leaves__"] = np.asarray(len(leaves))
                _atomic_savez(ckpt / f"chunk_{c:05d}.npz", arrays)
                _atomic_write_text(ckpt / "manifest.json", json.dumps({
                    "config_hash": chash, "n": n, "n_settings": n_set, "chunk_size": chunk,
                    "n_chunks": n_chunks,
                    "done": sorted(i for i in range(n_chunks)
                                   if (ckpt / f"chunk_{i:05d}.npz").exists()),
                }, indent=1))
            bar.update(1)
    finally:
        bar.close()

    if out_struct is None:  # every chunk came from disk: structure from a shape-only trace
        kd = jnp.asarray(key_data[:1])
        pp = None if params is None else jax.tree.map(lambda a: jnp.asarray(a)[:1], params)
        out_struct = jax.tree.structure(jax.eval_shape(batched, kd, pp))
    leaves = [np.concatenate([p[j] for p in pieces], axis=0) for j in range(len(pieces[0]))]
    if params is not None:
        leaves = [leaf.reshape((n_set, n) + leaf.shape[1:]) for leaf in leaves]
    return jax.tree.unflatten(out_struct, leaves)


class SweepStats(NamedTuple):
    """Per-batch statistics over realisations (axis 0 of the input)."""

    mean: np.ndarray
    std: np.ndarray
    quantiles: np.ndarray  # (len(q), ...) in the order of q
    q: tuple[float, ...]
    n: int

    def as_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist(),
                "quantiles": {str(q): v.tolist() for q, v in zip(self.q, self.quantiles, strict=True)},
                "n": self.n}


def sweep_stats(values, *, q: Sequence[float] = (0.05, 0.25, 0.5, 0.75, 0.95),
                axis: int = 0) -> SweepStats:
    """Mean, standard deviation (ddof=1) and quantiles over realisations.

    values: e.g. per-batch error norms ``(n_realisations, K)`` from a sweep of
    ``rec.error_norm``; statistics are taken along ``axis`` (the realisations),
    giving ``(K,)`` per statistic.
    """
    v = np.asarray(values, dtype=np.float64)
    n = v.shape[axis]
    std = v.std(axis=axis, ddof=1) if n > 1 else np.zeros_like(v.mean(axis=axis))
    return SweepStats(v.mean(axis=axis), std, np.quantile(v, list(q), axis=axis), tuple(q), n)
