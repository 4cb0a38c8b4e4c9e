"""Root pytest configuration, shared by tests/ and the doctests of the jilmpc package.

float64 everywhere and rank promotion raises (as tests/conftest.py sets for the tests), so
that ``pytest --doctest-modules jilmpc/foo.py`` alone runs the examples as ``make test``
does. Docstring examples see ``np``, ``jnp``, ``jax`` and ``jl`` (= jilmpc) besides their
own module's names; everything else an example defines itself.
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jilmpc as jl

# jilmpc builds no arrays at import, so enabling float64 right after the imports is in time
# for every test and example; the figures of the plotting examples need no display.
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(autouse=True)
def _doctest_names(doctest_namespace):
    """Put np, jnp, jax and jl into every doctest's namespace."""
    doctest_namespace.update(np=np, jnp=jnp, jax=jax, jl=jl)


@pytest.fixture(autouse=True, scope="module")
def _drop_compiled_programs():
    """Drop every cached jit program after each test module (and each docstring module).

    An xdist worker that keeps all of a full run's compiled XLA programs maps more memory
    regions than Linux's default ``vm.max_map_count`` (65530) allows, and XLA then crashes
    while compiling; modules share almost no programs, so little is compiled twice.
    """
    yield
    jax.clear_caches()
