# Everything a fresh machine needs: `make demo` (the quick Q-CP-versus-baselines comparison) and
# `make test` (the test suite). Both create the virtual environment .venv on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python

.PHONY: demo test test-slow test-all docs bench setup clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# the CPU build of torch first: an unpinned torch would pull a multi-GB CUDA build
	$(PY) -m pip install --quiet "torch==2.13.0"
	$(PY) -m pip install --quiet -e ".[dev]"
	# marl-eval, which reads the record's export back in the tests: its own pins (pandas 1.4, neptune)
	# do not fit this environment, and its checks need none of them
	$(PY) -m pip install --quiet --no-deps "id-marl-eval==0.0.4" "colorama>=0.4"
	touch $@

setup: $(VENV)/.installed

demo: setup
	$(PY) -m eval paper --quick --out results/quick

# the default tier, one pytest worker per core (pytest-xdist; about 3 minutes on 2 cores with numba's
# cache warm, 8 from a fresh clone, most of it numba compiling the search for the test games); the
# slow tier (tests over ~20 s: whole sweeps, training runs, the installed wheel, Ray clusters) runs
# in CI too, also on every core: tests/conftest.py keeps the quick sweep's and Ray's tests on one
# worker, and the installed wheel's on one
test: setup
	$(PY) -m pytest -q -m "not slow" -n auto

test-slow: setup
	$(PY) -m pytest -q -m slow -n auto --dist loadgroup

test-all: setup
	$(PY) -m pytest -q

# the docs site (Sphinx + MyST + furo) in build/docs/, warnings as errors
docs: setup
	$(PY) -m sphinx -W --keep-going -q -b html docs build/docs
	@echo "open build/docs/index.html"

bench: setup
	$(PY) -m benchmarks --quick

clean:
	rm -rf $(VENV) results runs build dist *.egg-info
