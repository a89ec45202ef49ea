# Set-up and the two entry points of the README.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
export MPLBACKEND := Agg

.PHONY: setup demo lint test clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch==2.13.0 is the CPU wheel on this machine's disk; a bare "torch" may pull CUDA.
	$(PY) -m pip install --quiet -e '.[test,neural,cluster]'
	touch $@

setup: $(VENV)/.installed

demo: setup
	$(VENV)/bin/hndr demo --out out/demo

# ruff (lint) and mypy (types) over the packages, then the test suite.
lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy hndr_classic hndr_neural compare

test: lint
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) out .pytest_cache
