"""Root pytest configuration, shared by tests/ and the doctests of the jilmpc package.

float64 everywhere and rank promotion raises (as tests/conftest.py sets for the tests), so
that ``pytest --doctest-modules jilmpc/foo.py`` alone runs the examples as ``make test``
does. Docstring examples see ``np``, ``jnp``, ``jax`` and ``jl`` (= jilmpc) besides their
own module's names; everything else an example defines itself.
"""

import os
import shutil
import tempfile
import uuid

# The suite compiles some thousand small XLA programs that then run for milliseconds, so
# XLA's CPU compile is most of its time. Tests compile with the legacy fusion emitters at
# backend optimisation level 0: the same HLO with the same float semantics, compiled in
# about half the time (the README's Tests section has the suite's times). The library, the
# command and the benchmarks keep XLA's defaults. Set before any backend starts; a flag
# already in XLA_FLAGS is left as given, and JILMPC_TEST_XLA_DEFAULTS=1 runs the suite with
# XLA's defaults. xdist workers, subprocesses and notebook kernels inherit it.
_FAST_COMPILE = {"--xla_cpu_use_fusion_emitters": "false", "--xla_backend_optimization_level": "0"}
if os.environ.get("JILMPC_TEST_XLA_DEFAULTS") != "1":
    _flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = " ".join(
        [_flags] + [f"{k}={v}" for k, v in _FAST_COMPILE.items() if k not in _flags]).strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

# importing jilmpc sets PJRT_NPROC=4 (jl.widen_cpu_pool); xdist workers, subprocesses and
# notebook kernels inherit the widened CPU pool
import jilmpc as jl  # noqa: E402

# jilmpc builds no arrays at import, so enabling float64 right after the imports is in time
# for every test and example; the figures of the plotting examples need no display.
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
os.environ.setdefault("MPLBACKEND", "Agg")


def _cache_dir(run):
    return os.path.join(tempfile.gettempdir(), f"jilmpc-xla-cache-{run}")


# One XLA compilation cache per test run, shared by its xdist workers, new each run: modules
# drop their compiled programs (see below) and the two workers compile many of the same
# programs (a closed loop, a QP of one shape); with a disk cache each is compiled once per
# run. Keyed by xdist's run id, so a run never reads an earlier run's programs and its
# timings stay those of a clean checkout. A run without xdist gets a directory of its own.
_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID") or uuid.uuid4().hex
jax.config.update("jax_compilation_cache_dir", _cache_dir(_RUN))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


def pytest_configure(config):
    """xdist's controller fixes the run id its workers get, so it can remove their cache."""
    if not hasattr(config, "workerinput") and hasattr(config.option, "testrunuid"):
        if config.option.testrunuid is None:
            config.option.testrunuid = _RUN


def pytest_sessionfinish(session):
    """The run's cache goes with the run (removed by xdist's controller or the lone process)."""
    if not hasattr(session.config, "workerinput"):
        shutil.rmtree(_cache_dir(_RUN), ignore_errors=True)


@pytest.fixture(autouse=True)
def _doctest_names(doctest_namespace):
    """Put np, jnp, jax and jl into every doctest's namespace."""
    doctest_namespace.update(np=np, jnp=jnp, jax=jax, jl=jl)


@pytest.fixture(autouse=True, scope="module")
def _drop_compiled_programs():
    """Drop every cached jit program after each test module (and each docstring module).

    An xdist worker that keeps all of a full run's compiled XLA programs maps more memory
    regions than Linux's default ``vm.max_map_count`` (65530) allows, and XLA then crashes
    while compiling; a program a later module needs again loads from the run's disk cache.
    """
    yield
    jax.clear_caches()
