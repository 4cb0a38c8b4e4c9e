# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
STAMP_RUN  := $(VENV)/.stamp-run
STAMP_TEST := $(VENV)/.stamp-test
STAMP_BENCH := $(VENV)/.stamp-bench

.PHONY: demo test bench lint docs clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip

# --no-compile: Python compiles each module's bytecode when it is first imported instead of
# pip compiling every installed file (half of the install's time: 69 s -> 33 s for [test])
$(STAMP_RUN): pyproject.toml | $(PY)
	$(PIP) install --quiet --no-compile -e .
	touch $@

$(STAMP_TEST): pyproject.toml | $(PY)
	$(PIP) install --quiet --no-compile -e ".[test]"
	touch $@ $(STAMP_RUN)

$(STAMP_BENCH): pyproject.toml | $(PY)
	$(PIP) install --quiet --no-compile -e ".[test,bench]"
	touch $@ $(STAMP_TEST) $(STAMP_RUN)

demo: $(STAMP_RUN)
	$(VENV)/bin/jilmpc reproduce --out results

# CI's suite: every test, including a quick run of every experiment (9-25 min on the
# 2-core dev VM, whose speed varies; the root conftest.py compiles the tests with XLA's
# fast-compile flags). --dist loadgroup keeps tests that share a compiled fixture
# (pytest.mark.xdist_group) on one worker; other tests are distributed as with load.
# Bytecode is cached even where the environment sets PYTHONDONTWRITEBYTECODE: the suite
# starts some 25 Python processes (workers, CLI and jax.distributed subprocesses,
# notebook kernels), and each would parse jax, scipy and the rest from source (on the dev
# VM a worker's imports take 10-11 s from source and 4.5 s from bytecode; jilmpc's 6.4 s
# and 3.3 s).
test: $(STAMP_TEST)
	env -u PYTHONDONTWRITEBYTECODE $(PY) -m pytest -n 2 --dist loadgroup --durations=25

bench: $(STAMP_BENCH)
	$(PY) benchmarks/qp.py
	$(PY) benchmarks/sweep.py
	$(PY) benchmarks/profile_dual.py
	$(PY) benchmarks/profile_lines.py --case ch2
	$(PY) benchmarks/profile_lines.py --case ch4

lint: $(STAMP_TEST)
	$(VENV)/bin/ruff check .

# The API reference site (mkdocs-material + mkdocstrings) into build/site; warnings are errors.
docs: $(STAMP_TEST)
	$(VENV)/bin/mkdocs build --strict

clean:
	rm -rf $(VENV) results .pytest_cache build/site
