"""Monte-Carlo sweeps over PRNG keys and parameter grids: vmap, chunks, devices, processes, resume.

``sweep(fn, key, n)`` evaluates ``fn(key_i, params_p)`` for ``n`` independent
realisations (keys ``jax.random.split(key, n)``) and, optionally, for every
parameter setting ``p`` of a grid, as one ``jax.vmap`` per chunk of work items.
Each chunk is laid out along a 1-D ``jax.sharding.Mesh`` over ``devices`` (axis
``"d"``) with ``NamedSharding`` and run by one ``jax.jit`` of a ``jax.shard_map``:
every device runs the vmapped ``fn`` on its own slice of the chunk, and the devices
never communicate, because the items are independent. (Left to XLA's automatic
partitioning, a ``lax.while_loop`` whose predicate reduces over the batch, such as a QP
solver's iteration loop, becomes a cross-device collective at every iteration, and every
device runs as many iterations as the slowest item of the whole chunk.) There is no
scheduler of ours. On a CPU, ``jax.config.update("jax_num_cpu_devices", os.cpu_count())``
before the first array makes one device per core, and a sweep then runs one slice per
core (README, "Performance").

Several processes (hosts): call ``jax.distributed.initialize()`` in every process
first and run the same ``sweep`` call in each; ``jax.devices()`` then lists the
devices of all processes, inputs are assembled with ``jax.make_array_from_callback``
(each process holds the same keys) and results are gathered with
``multihost_utils.process_allgather``, so every process returns the full result.

Work items are ordered parameter-major: item ``i`` is setting ``i // n`` with
realisation ``i % n``. The same ``n`` keys are used for every setting (common
random numbers), so differences between settings are not blurred by noise.
Realisation keys depend only on ``key`` and ``n``, never on chunking, devices or
the number of processes.

With a grid, a chunk is a vmap over blocks of ``r`` realisations of one setting (``r``
the largest divisor of ``n`` that fits a chunk) of a vmap over the block's realisations,
whose parameters are not batched: what ``fn`` computes from ``params`` alone (a
controller's offline design and factorisations) is computed once per block, not once
per item, and in the block's closed loops it is shared (a matrix–matrix product over
realisations, not a batched matrix–vector product). Chunks therefore start at multiples
of ``r``.

Checkpoints (``checkpoint_dir``): every finished chunk of items ``[lo, hi)`` is
written as ``chunk_<lo>_<hi>.npz`` (a temporary file, fsync, ``os.replace``), then
``manifest.json`` (written the same way) records the configuration hash and each
chunk's item range and SHA-256. The configuration hash covers the traced
computation of ``fn`` (its jaxpr with Python addresses removed, and the values of
every array it closes over, e.g. controller weights), the keys, the parameter
values, ``n`` and ``config``; the chunk size and the devices are not part of it,
because they do not change what an item computes. A re-run with the same hash
loads every chunk that verifies (checksum, readable, same hash, shapes) and
computes only the missing items, so an interrupted-then-resumed sweep returns the
arrays of an uninterrupted one, also with another chunk size or process count.
Faults are repaired, never hidden: a chunk that fails its checksum or cannot be
read is named in a ``RuntimeWarning``, renamed ``<name>.corrupt-<k>`` and its items
recomputed; a manifest that cannot be read is renamed the same way and rebuilt from
the chunks that verify. A finished chunk is deleted only with ``overwrite=True``;
a directory holding another configuration's checkpoint is a ``ValueError``. With
several processes, process 0 alone reads and writes the directory and broadcasts
what it loaded, so the other processes need not see it.
"""

from __future__ import annotations

import hashlib
import io
import itertools
import json
import os
import re
import warnings
import weakref
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as PS
from tqdm.auto import tqdm

from ._misc import as_key, as_positive_int

__all__ = ["grid", "sweep", "sweep_stats", "SweepStats", "config_hash"]

DEFAULT_MEMORY_BUDGET = 2 * 2**30  # bytes per chunk when chunk_size is not given (an upper bound)
_MAX_AUTO_CHUNK = 4096
# Most items per device in an automatic chunk, by platform: on CPU the vmapped closed loop
# is fastest at 64-256 lanes and slower beyond, where the lanes' working set leaves the
# cache (benchmarks/results_sweep.txt).
_MAX_AUTO_PER_DEVICE = {"cpu": 256}
# Most lanes per device in a parameter grid's automatic chunk, by platform, unless one block
# (one setting's realisations) is larger. A grid's lanes carry their settings' own factors,
# and a grid's settings differ in how many solver iterations they need (the loop compacts
# the unfinished lanes, but a chunk's steps still wait for its hardest settings), so larger
# chunks run slower; below about 32 lanes a step's fixed per-pass cost dominates instead
# (benchmarks/results_sweep.txt: ch4-example1's 64 × 4 weight grid and a 64 × 4 grid of
# ch2-case2)
_MAX_AUTO_GRID_PER_DEVICE = {"cpu": 32}
# Largest compiled chunk in an automatic chunk (bytes, XLA's memory analysis), by platform: on
# CPU a chunk whose lanes carry large data of their own runs faster in fewer lanes (a weight
# grid of ch4-example1, each lane its own factors: 1.15 GiB at 256 lanes, 1.3-1.6x faster in
# chunks of 64-128; benchmarks/results_sweep.txt), while sweeps that share their factors
# stay below it
_MAX_AUTO_BYTES = {"cpu": 512 * 2**20}
# fn -> {(key impl, has params, devices): {(chunk items, params structure, shapes): bytes}}:
# the compiled chunk's memory (arguments + outputs + temporaries) per chunk size
_CHUNK_MEMORY: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
# fn -> {(key impl, has params, devices): jitted vmapped runner}: a repeated sweep of the
# same fn reuses its compiled chunk function (XLA's cache is keyed by the jitted callable).
_RUNNERS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_FORMAT = "jilmpc.sweep-checkpoint/2"  # in the manifest and in every configuration hash
_MANIFEST = "manifest.json"


def grid(axes: Mapping[str, Sequence[Any]]) -> dict[str, np.ndarray]:
    """Cartesian product of parameter lists as a dict of stacked arrays.

    The settings come in ``itertools.product`` order (the last key varies fastest); a
    result of ``sweep`` over them reshapes to ``(len(axes[k0]), len(axes[k1]), ..., n, ...)``.

    Returns:
        dict of arrays with leading axis ``prod(len(v))``.

    Example:
        >>> g = jl.grid({"R": [0.1, 0.01], "m": [5, 10, 20]})
        >>> g["R"].tolist(), g["m"].tolist()
        ([0.1, 0.1, 0.1, 0.01, 0.01, 0.01], [5, 10, 20, 5, 10, 20])
    """
    if not isinstance(axes, Mapping) or not axes:
        raise ValueError("grid: pass a non-empty dict {name: list of values}")
    names = list(axes)
    lists = []
    for name in names:
        vals = list(axes[name])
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
    """``split(key, n)`` as typed keys; ``key`` comes from ``as_key`` (a legacy uint32 key
    is wrapped first)."""
    if not jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.wrap_key_data(key)
    return jax.random.split(key, n)


def _hash_update_tree(h, tree) -> None:
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    h.update(str(treedef).encode())
    for leaf in leaves:
        arr = np.asarray(leaf)
        h.update(f"{arr.dtype}{arr.shape}".encode())
        h.update(np.ascontiguousarray(arr).tobytes())


def _trace_config(fn: Callable, keys, params, n: int, extra: Any):
    """(configuration hash, ``fn``'s output shapes for one item) from one trace of ``fn``."""
    h = hashlib.sha256()
    h.update(f"{_FORMAT} n={n} x64={jax.config.jax_enable_x64}".encode())
    h.update(str(jax.random.key_impl(keys)).encode())
    h.update(np.ascontiguousarray(np.asarray(jax.random.key_data(keys))).tobytes())
    _hash_update_tree(h, params)
    p0 = None if params is None else jax.tree.map(lambda a: jnp.asarray(a)[0], params)
    closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(keys[0], p0)
    h.update(re.sub(r"0x[0-9a-fA-F]+", "0x", str(closed.jaxpr)).encode())
    for c in closed.consts:
        try:
            arr = np.asarray(c)
        except Exception:  # opaque constants (e.g. typed keys)
            arr = np.asarray(jax.random.key_data(c))
        h.update(f"{arr.dtype}{arr.shape}".encode())
        h.update(np.ascontiguousarray(arr).tobytes())
    if extra is not None:
        h.update(json.dumps(extra, sort_keys=True, default=str).encode())
    return h.hexdigest(), out_shape


def config_hash(fn: Callable, keys, params, n: int, extra: Any = None) -> str:
    """SHA-256 (hex) of a sweep's configuration: what ``checkpoint_dir`` resumes on.

    ``keys`` are the ``n`` realisation keys, ``params`` the stacked settings (or
    ``None``), ``extra`` the JSON-able ``config`` of :func:`sweep`. Covers ``fn``'s
    jaxpr (Python addresses removed) and the arrays it closes over, the keys, the
    parameter values, ``n``, ``extra`` and x64; not the chunk size or the devices.

    Example:
        >>> from jilmpc.sweep import config_hash
        >>> keys = jax.random.split(jax.random.key(0), 4)
        >>> a = config_hash(lambda k, p: jax.random.normal(k), keys, None, 4)
        >>> b = config_hash(lambda k, p: 2.0 * jax.random.normal(k), keys, None, 4)
        >>> len(a), a == b
        (64, False)
    """
    return _trace_config(fn, keys, params, n, extra)[0]


def _auto_chunk(run_chunk, key_data, params, idx_n, devices, shard, total: int, budget: int,
                cache: dict, block: int = 1) -> int:
    """Chunk size from XLA's memory analysis (arguments + outputs + temporaries) of the
    compiled chunk function itself.

    First the largest chunk wanted (all items, at most :func:`_auto_cap`'s cap, with a grid's
    when ``params`` are given) is compiled; if it fits ``budget`` (on CPU at most
    ``_MAX_AUTO_BYTES``) it is used, and its executable is the one the sweep then runs (no
    extra compile). Otherwise a second compile on one unit
    (block × devices) of items gives a linear model (fixed + per-item bytes) and the model's
    chunk is shrunk until its compiled program fits; a shrunk chunk is evened out over the
    chunks it makes (the last chunk is padded to the chunk size, so 256 items in chunks of at
    most 112 run as 3 × 88, not 3 × 112).
    Memory per chunk size is cached per function. Chunks are multiples of ``block`` × the
    device count.
    """
    unit = len(devices) * block
    budget = min(budget, _MAX_AUTO_BYTES.get(devices[0].platform, budget))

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

    def round_unit(c):
        return max(unit, -(-int(c) // unit) * unit)

    cap = _auto_cap(devices, None if params is None else block)
    target = round_unit(min(total, max(cap, unit)))
    big = used(target)
    if big <= budget or target == unit:
        return target

    def even(c):   # the same number of chunks, as equal as units allow (less padding)
        return round_unit(-(-total // -(-total // c)))

    small = used(unit)
    slope = max((big - small) / (target - unit), 1.0)
    chunk = even(round_unit(min(target - unit, unit + (budget - small) // slope)))
    while chunk > unit and used(chunk) > budget:
        chunk = even(round_unit(chunk * 3 // 4 // unit * unit))
    return chunk


def _cores() -> int:
    """The core count the advice of one CPU device per core uses (``os.cpu_count()``)."""
    return os.cpu_count() or 1


def _oversubscribed(devices) -> str | None:
    """The warning for more CPU devices of this process than it has cores, else None.

    A closed-loop grid sweep deadlocked inside XLA's CPU runtime when it ran on 4 or 8 CPU
    devices of a 2-core machine (jax 0.10.2): an executing device waited in the runtime's
    ``BlockUntilReady`` while every pool thread idled. The same sweep finished on 2 devices
    (benchmarks/results_sweep.txt).
    """
    mine = jax.process_index()
    local = sum(1 for d in devices if d.platform == "cpu" and d.process_index == mine)
    cores = _cores()
    if local <= cores:
        return None
    return (f"sweep: {local} CPU devices of this process on {cores} cores. XLA's CPU runtime "
            "has deadlocked with more CPU devices than cores (a grid sweep, 4 devices on 2 "
            "cores); give jax at most one per core: jax.config.update('jax_num_cpu_devices', "
            "os.cpu_count()) before the first array.")


def _auto_cap(devices, block: int | None = None) -> int:
    """Most items in an automatic chunk: the platform's cap per device, at most 4096; with a
    grid's ``block`` (realisations per setting), also the grid cap per device or one block."""
    platform = devices[0].platform
    per = _MAX_AUTO_PER_DEVICE.get(platform, _MAX_AUTO_CHUNK)
    if block is not None and platform in _MAX_AUTO_GRID_PER_DEVICE:
        per = min(per, max(_MAX_AUTO_GRID_PER_DEVICE[platform], block))
    return min(per * len(devices), _MAX_AUTO_CHUNK)


def _put(arr: np.ndarray, sharding) -> jax.Array:
    if jax.process_count() == 1:
        return jax.device_put(arr, sharding)
    return jax.make_array_from_callback(arr.shape, sharding, lambda idx: arr[idx])


def _gather(tree):
    if jax.process_count() == 1:
        return jax.tree.map(np.asarray, tree)
    return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


def _broadcast_from_0(arrays: list[np.ndarray]) -> list[np.ndarray]:
    """Process 0's arrays on every process, bit for bit (sent as bytes: the broadcast is a
    sum with the other processes' zeros, which would turn -0.0 into +0.0)."""
    if jax.process_count() == 1:
        return arrays
    raw = [np.ascontiguousarray(a).reshape(-1).view(np.uint8) for a in arrays]
    got = multihost_utils.broadcast_one_to_all(raw)
    return [np.array(g, np.uint8).view(a.dtype).reshape(a.shape) for g, a in zip(got, arrays, strict=True)]


def _fsync_dir(path: Path) -> None:
    if hasattr(os, "O_DIRECTORY"):  # POSIX: make the rename itself durable
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader sees the old file or the whole new one."""
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _move_aside(path: Path) -> Path:
    """Rename ``path`` to ``<name>.corrupt-<k>`` with the first unused k (kept for the user)."""
    k = 1
    while path.with_name(f"{path.name}.corrupt-{k}").exists():
        k += 1
    aside = path.with_name(f"{path.name}.corrupt-{k}")
    os.replace(path, aside)
    return aside


def _chunk_name(lo: int, hi: int) -> str:
    return f"chunk_{lo:09d}_{hi:09d}.npz"


class _Chunk(NamedTuple):
    lo: int
    hi: int
    sha256: str
    leaves: list


class _Checkpoint:
    """One checkpoint directory as process 0 sees it (the module docstring's rules)."""

    def __init__(self, path: Path, chash: str, total: int, specs: list, meta: dict):
        self.path, self.chash, self.total, self.specs, self.meta = path, chash, total, specs, meta
        self.entries: dict[str, dict] = {}  # file name -> {"lo", "hi", "sha256"}

    def changed(self) -> ValueError:
        return ValueError(
            f"sweep: checkpoint_dir {self.path} holds the checkpoint of another configuration "
            "(fn, the arrays it closes over, key, n, params or config differ, or an older "
            "jilmpc wrote it); pass overwrite=True to delete it and start again, or choose a "
            "new checkpoint_dir")

    def _warn(self, message: str) -> None:
        warnings.warn(f"sweep: {message}", RuntimeWarning, stacklevel=5)  # the caller of sweep

    def open(self, overwrite: bool) -> list[_Chunk]:
        """Prepare the directory and return the finished chunks that verify."""
        self.path.mkdir(parents=True, exist_ok=True)
        for tmp in self.path.glob(".tmp-*"):  # a write an interrupted run did not finish
            tmp.unlink(missing_ok=True)
        manifest = self.path / _MANIFEST
        files = sorted(self.path.glob("chunk_*.npz"))
        if overwrite:
            for f in files:
                f.unlink()
            manifest.unlink(missing_ok=True)
            return []
        listed, unreadable = self._read_manifest()
        if unreadable is not None:
            aside = _move_aside(manifest)
            self._warn(f"checkpoint manifest {manifest} is unreadable ({unreadable}); moved to "
                       f"{aside.name}, rebuilt from the chunks that verify")
        elif listed is None and files:
            self._warn(f"checkpoint_dir {self.path} has chunk files but no {_MANIFEST}; "
                       "rebuilt from the chunks that verify")
        entries = {} if listed is None else listed["chunks"]
        covered = np.zeros(self.total, bool)
        loaded = []
        for f in files:
            chunk, why = self._verify(f, entries.get(f.name))
            if why is not None:
                aside = _move_aside(f)
                self._warn(f"checkpoint chunk {f} is corrupt ({why}); moved to {aside.name}, "
                           "its items are recomputed")
            elif not covered[chunk.lo:chunk.hi].any():  # (an overlapping file is left alone)
                covered[chunk.lo:chunk.hi] = True
                loaded.append(chunk)
                self.entries[f.name] = {"lo": chunk.lo, "hi": chunk.hi, "sha256": chunk.sha256}
        for name in sorted(set(entries) - {f.name for f in files}):
            self._warn(f"checkpoint chunk {self.path / name} is listed in {_MANIFEST} but "
                       "missing; its items are recomputed")
        if listed is None or set(entries) != set(self.entries):
            self._write_manifest()
        return loaded

    def _read_manifest(self):
        """(manifest, None), (None, None) if there is none, or (None, why it is unreadable);
        a readable manifest of another configuration or format raises ``changed()``."""
        path = self.path / _MANIFEST
        if not path.exists():
            return None, None
        try:
            m = json.loads(path.read_text())
            chash, fmt = m["config_hash"], m.get("format")
            if not isinstance(chash, str):
                raise TypeError("config_hash is not a string")
            chunks = {} if fmt != _FORMAT else {
                str(c["file"]): {"lo": int(c["lo"]), "hi": int(c["hi"]), "sha256": str(c["sha256"])}
                for c in m["chunks"]}
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            return None, f"{type(exc).__name__}: {exc}"
        if fmt != _FORMAT or chash != self.chash:
            raise self.changed()
        return {"config_hash": chash, "chunks": chunks}, None

    def _verify(self, path: Path, entry: dict | None):
        """(chunk, None) if ``path`` is a finished chunk of this sweep, else (None, why); a
        readable chunk of another configuration raises ``changed()``."""
        data = path.read_bytes()
        digest = hashlib.sha256(data).hexdigest()
        if entry is not None and entry["sha256"] != digest:
            return None, f"its SHA-256 is not the one in {_MANIFEST}"
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                stored = str(z["__config_hash__"])
                if stored == self.chash:
                    lo, hi = (int(v) for v in z["__range__"])
                    leaves = [z[f"leaf_{j}"] for j in range(int(z["__n_leaves__"]))]
        except Exception as exc:  # a damaged zip or .npy raises BadZipFile, EOFError, zlib.error, ...
            return None, f"unreadable: {type(exc).__name__}: {exc}"
        if stored != self.chash:
            raise self.changed()
        if not (0 <= lo < hi <= self.total) or path.name != _chunk_name(lo, hi) or (
                entry is not None and (entry["lo"], entry["hi"]) != (lo, hi)):
            return None, f"its item range [{lo}, {hi}) does not fit its name or the sweep"
        if len(leaves) != len(self.specs) or any(
                leaf.shape != (hi - lo, *s.shape) or leaf.dtype != s.dtype
                for leaf, s in zip(leaves, self.specs, strict=False)):
            return None, "its arrays do not have the shapes of this sweep's output"
        return _Chunk(lo, hi, digest, leaves), None

    def write(self, lo: int, hi: int, leaves: list) -> None:
        arrays = {f"leaf_{j}": leaf for j, leaf in enumerate(leaves)}
        arrays["__config_hash__"] = np.asarray(self.chash)
        arrays["__n_leaves__"] = np.asarray(len(leaves))
        arrays["__range__"] = np.asarray([lo, hi])
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        data = buf.getvalue()
        name = _chunk_name(lo, hi)
        _atomic_write(self.path / name, data)
        self.entries[name] = {"lo": lo, "hi": hi, "sha256": hashlib.sha256(data).hexdigest()}
        self._write_manifest()

    def _write_manifest(self) -> None:
        chunks = [{"file": name, **e} for name, e in sorted(self.entries.items(), key=lambda x: x[1]["lo"])]
        manifest = {"format": _FORMAT, "config_hash": self.chash, **self.meta, "chunks": chunks}
        _atomic_write(self.path / _MANIFEST, json.dumps(manifest, indent=1).encode())


def _open_checkpoint(path: Path, chash: str, total: int, specs: list, meta: dict,
                     overwrite: bool):
    """Process 0 opens the checkpoint; every process gets (checkpoint or None, covered items,
    loaded values (total, ...) per output leaf)."""
    store, loaded, failure = None, [], None
    if jax.process_index() == 0:
        store = _Checkpoint(path, chash, total, specs, meta)
        try:
            loaded = store.open(overwrite)
        except (ValueError, OSError) as exc:
            failure = exc
    if jax.process_count() > 1:
        (code,) = _broadcast_from_0([np.asarray([failure is not None], np.uint8)])
        if code[0] and failure is None:
            raise ValueError(f"sweep: process 0 could not use checkpoint_dir {path} (its error "
                             "says why); nothing was computed")
    if failure is not None:
        raise failure
    covered = np.zeros(total, bool)
    values = [np.zeros((total, *s.shape), s.dtype) for s in specs]
    for ch in loaded:
        covered[ch.lo:ch.hi] = True
        for v, leaf in zip(values, ch.leaves, strict=True):
            v[ch.lo:ch.hi] = leaf
    (covered,) = _broadcast_from_0([covered])
    if covered.any():
        values = _broadcast_from_0(values)
    return store, covered, values


def _pieces(missing: np.ndarray, chunk: int, block: int = 1) -> list[tuple[int, int]]:
    """Contiguous runs of the ``missing`` items, split into ranges [lo, hi) that fit one
    chunk starting at the block boundary below lo (hi − (lo − lo mod block) ≤ chunk)."""
    out = []
    if missing.size == 0:
        return out
    for run in np.split(missing, np.flatnonzero(np.diff(missing) != 1) + 1):
        s, end = int(run[0]), int(run[-1]) + 1
        while s < end:
            e = min(end, s - s % block + chunk)
            out.append((s, e))
            s = e
    return out


def _block(n: int, most: int) -> int:
    """The largest divisor of n that is at most ``most`` (realisations per block)."""
    return max(d for d in range(1, min(n, max(most, 1)) + 1) if n % d == 0)


def _nested(one: Callable, block: int) -> Callable:
    """Chunk function over flat items (C, ...) as a vmap over C/block blocks of a vmap over
    each block's realisations; the parameters are those of each block's first item (all
    its items share them) and are not batched inside the block."""
    inner = jax.vmap(one, in_axes=(0, None))

    def run(kd, p):
        c = kd.shape[0]
        kb = kd.reshape(c // block, block, *kd.shape[1:])
        pb = jax.tree.map(lambda a: a.reshape(c // block, block, *a.shape[1:])[:, 0], p)
        out = jax.vmap(inner)(kb, pb)
        return jax.tree.map(lambda a: a.reshape(c, *a.shape[2:]), out)

    return run


def sweep(
    fn: Callable,
    key,
    n: int,
    *,
    params=None,
    chunk_size: int | None = None,
    devices: Sequence | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
    overwrite: bool = False,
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
        key: a PRNG key or an integer seed (``jax.random.key(seed)``); realisation
            i uses ``jax.random.split(key, n)[i]``.
        n: number of realisations per setting (an integer ≥ 1).
        params: ``None``; a pytree whose leaves share a leading axis of P
            settings; or a dict of lists, expanded to their cartesian product by
            ``grid`` (P = product of the lengths).
        chunk_size: items per vmapped call (rounded up to a multiple of the
            device count; with a grid, of the device count × the block size of the
            module docstring, a divisor of ``n`` at most chunk_size / devices).
            ``None``: sized so a chunk fits ``memory_budget`` bytes
            by XLA's memory analysis of the chunk function compiled for one item
            per device (arguments, outputs and temporaries, all counted per item),
            at most 256 items per device and 512 MiB on CPU (larger vmaps run slower
            there; the byte cap shrinks chunks whose items carry large data of their own,
            such as a weight grid's per-setting factors). With a grid, on CPU also at most
            32 items per device or one block: a closed loop's steps wait for the chunk's
            hardest settings (the solver compacts its unfinished lanes, but not to none),
            and settings differ in difficulty (ch4-example1's 64 × 4 weight grid ran in
            about 0.6–0.8× the time of 128 items per device before the compaction and
            0.91× after it, a ch2-case2 grid in 0.8×; benchmarks/results_sweep.txt).
            Pass ``chunk_size`` to choose otherwise.
        devices: devices to shard each chunk over (default ``jax.devices()``,
            all processes' devices after ``jax.distributed.initialize``); each runs
            its own slice, with no communication between them. On a CPU,
            ``jax_num_cpu_devices`` (module docstring) makes one device per core; more
            CPU devices than cores is a ``RuntimeWarning`` (XLA's CPU runtime has
            deadlocked so).
        checkpoint_dir: if given, finished chunks are saved there and a re-run
            with the same configuration computes only the items not yet saved
            (module docstring: checksums, repair of corrupt files, several
            processes).
        overwrite: delete a checkpoint already in ``checkpoint_dir`` and start
            again. Without it a checkpoint of another configuration is a
            ``ValueError`` and nothing there is touched.
        progress: draw a tqdm bar advancing once per computed chunk.
        memory_budget: bytes per chunk for the automatic chunk size.
        config: extra JSON-able data mixed into the configuration hash (use it
            for anything ``fn`` reads that the trace does not see).

    Returns:
        The pytree ``fn`` returns, with NumPy leaves of shape ``(n, ...)``
        (no ``params``) or ``(P, n, ...)``, the same on every process.

    Example:
        >>> f = lambda k, p: jax.random.normal(k, (3,)) * p["s"]
        >>> out = jl.sweep(f, jax.random.key(0), 8, params={"s": [1.0, 2.0]}, progress=False)
        >>> out.shape
        (2, 8, 3)
        >>> bool(np.all(out[1] == 2.0 * out[0]))           # common random numbers
        True
        >>> keys = jax.random.split(jax.random.key(0), 8)  # realisation i: key split(key, n)[i]
        >>> bool(np.allclose(out[0, 5], jax.random.normal(keys[5], (3,)), rtol=0, atol=1e-15))
        True
    """
    n = as_positive_int(n, "sweep: n")
    if chunk_size is not None:
        chunk_size = as_positive_int(chunk_size, "sweep: chunk_size")
    memory_budget = as_positive_int(memory_budget, "sweep: memory_budget")
    if not isinstance(overwrite, bool):
        raise TypeError(f"sweep: overwrite must be True or False, got {overwrite!r}")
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

    keys = _typed_keys(as_key(key, "sweep: key"), n)
    impl = jax.random.key_impl(keys)
    key_data = np.asarray(jax.random.key_data(keys))

    devices = list(jax.devices() if devices is None else devices)
    n_dev = len(devices)
    if (why := _oversubscribed(devices)) is not None:
        warnings.warn(why, RuntimeWarning, stacklevel=2)
    mesh = Mesh(np.array(devices), ("d",))
    shard = NamedSharding(mesh, PS("d"))

    if params is None:
        block = 1
    else:
        most = _auto_cap(devices) if chunk_size is None else chunk_size
        block = _block(n, most // n_dev)
    cache_key = (str(impl), params is None, tuple(devices), block)
    try:
        per_fn = _RUNNERS.setdefault(fn, {})
    except TypeError:  # fn not weak-referenceable: no reuse across calls
        per_fn = {}
    if cache_key not in per_fn:
        def one(kd, p):
            return fn(jax.random.wrap_key_data(kd, impl=impl), p)

        if params is None:
            batched = jax.vmap(one, in_axes=(0, None))
        else:
            batched = _nested(one, block)
        # each device its own slice, no collectives (module docstring); check_vma=False:
        # fn's loops need not mark their carries as varying over the mesh axis
        specs = (PS("d"), PS() if params is None else PS("d"))
        per_fn[cache_key] = jax.jit(jax.shard_map(batched, mesh=mesh, in_specs=specs,
                                                  out_specs=PS("d"), check_vma=False))
    run_chunk = per_fn[cache_key]

    if chunk_size is None:
        try:
            mem_cache = _CHUNK_MEMORY.setdefault(fn, {}).setdefault(cache_key, {})
        except TypeError:
            mem_cache = {}
        chunk = _auto_chunk(run_chunk, key_data, params, n, devices, shard, total,
                            memory_budget, mem_cache, block)
    else:
        unit = block * n_dev
        chunk = -(-min(chunk_size, -(-total // unit) * unit) // unit) * unit

    store, out_struct, values = None, None, None
    covered = np.zeros(total, bool)
    if checkpoint_dir is not None:
        chash, out_shape = _trace_config(fn, keys, params, n, config)
        out_struct = jax.tree.structure(out_shape)
        meta = {"n": n, "n_settings": n_set, "total": total, "chunk_size": chunk}
        store, covered, values = _open_checkpoint(Path(checkpoint_dir), chash, total,
                                                  jax.tree.leaves(out_shape), meta, overwrite)

    todo = _pieces(np.flatnonzero(~covered), chunk, block)
    with tqdm(total=len(todo), disable=not progress, desc="sweep", unit="chunk",
              leave=False) as bar:
        for lo, hi in todo:
            base = lo - lo % block
            # pad by repetition; a block keeps one setting (its items or copies of lo, hi − 1)
            items = np.clip(np.arange(base, base + chunk), lo, hi - 1)
            kd = _put(key_data[items % n], shard)
            pp = None if params is None else jax.tree.map(
                lambda a, it=items: _put(a[it // n], shard), params)
            leaves, out_struct = jax.tree.flatten(_gather(run_chunk(kd, pp)))
            leaves = [leaf[lo - base: hi - base] for leaf in leaves]
            if values is None:
                values = [np.empty((total, *leaf.shape[1:]), leaf.dtype) for leaf in leaves]
            for v, leaf in zip(values, leaves, strict=True):
                v[lo:hi] = leaf
            if store is not None:
                store.write(lo, hi, leaves)
            bar.update(1)

    if params is not None:
        values = [v.reshape((n_set, n, *v.shape[1:])) for v in values]
    return jax.tree.unflatten(out_struct, values)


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

    Example:
        >>> s = jl.sweep_stats(np.array([[1.0, 10.0], [2.0, 20.0], [4.0, 30.0]]), q=(0.5,))
        >>> np.round(s.mean, 6).tolist(), s.quantiles.tolist(), s.n
        ([2.333333, 20.0], [[2.0, 20.0]], 3)
        >>> round(float(s.std[1]), 6)
        10.0
    """
    v = np.asarray(values, dtype=np.float64)
    n = v.shape[axis]
    std = v.std(axis=axis, ddof=1) if n > 1 else np.zeros_like(v.mean(axis=axis))
    return SweepStats(v.mean(axis=axis), std, np.quantile(v, list(q), axis=axis), tuple(q), n)
