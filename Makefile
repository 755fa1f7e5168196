# Two commands for a newcomer (see README):  make run   |   make test
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-test

.PHONY: run test test-fast lint bench clean-venv

$(VENV)/bin/python:
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

$(STAMP): pyproject.toml | $(VENV)/bin/python
	$(PY) -m pip install -q -e '.[test]'
	touch $@

run: $(STAMP)
	$(VENV)/bin/rrma-console

lint: $(STAMP)
	$(VENV)/bin/ruff check core hardware console bench tests examples
	$(VENV)/bin/mypy core hardware console bench

# two workers, a module to each at a time (module fixtures stay in one process); then the
# browser modules alone, one after the other (beside the numerics, software WebGL pages fell
# minutes behind: CI runs failed waiting for a page); then the tests that measure the
# loop's wall-clock timing, alone; see README "Tests"
XDIST := -n 2 --dist loadfile --no-loadscope-reorder

# the numba kernels compiled once (cached in __pycache__) before the workers and the
# processes the tests spawn, which would otherwise each compile them on a fresh checkout
KERNELS := $(PY) -c "import core.localization.model; from core import compiled; compiled.warm_up()"

test: $(STAMP) lint
	$(KERNELS)
	$(PY) -m pytest -q $(XDIST) -m "not timing and not browser"
	$(PY) -m pytest -q -m "browser and not timing"
	$(PY) -m pytest -q -m timing

# while working: no browser, no process of its own (emulator, loop process, Dask, scripts)
test-fast: $(STAMP)
	$(KERNELS)
	$(PY) -m pytest -q $(XDIST) -m "not browser and not slow and not timing"

clean-venv:
	rm -rf $(VENV)
