# Two set-up commands (README "Quick start"):
#   make figures   creates .venv and rebuilds every figure with `snakemake --cores 2`
#   make test      creates .venv and runs the test suite (unit tests + smoke workflow)
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
CORES  ?= 2
# `make figures CONFIG=config/smoke.yaml` runs another config (default: the Snakefile's config/config.yaml)
CONFIG ?=
SMK_CONFIG = $(if $(CONFIG),--configfile $(CONFIG),)
export NUMBA_CACHE_DIR ?= $(CURDIR)/.numba_cache
export MPLBACKEND = Agg

.PHONY: venv figures test test-fast test-slurm bench lint clean

$(BIN)/ecmfate: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

venv: $(BIN)/ecmfate

figures: venv
	$(BIN)/snakemake --cores $(CORES) $(SMK_CONFIG)
	$(BIN)/snakemake --cores $(CORES) $(SMK_CONFIG) --report results/report.html

test: venv
	$(BIN)/python -m pytest -q

test-fast: venv
	$(BIN)/python -m pytest -q -m "not slow"

# End-to-end: the smoke workflow on a private single-node Slurm through profiles/slurm, compared
# with a local run (root on Debian 12; installs slurm-wlm/munge if missing; ~8 min on 2 cores).
test-slurm: venv
	VENV=$(VENV) bash tests/slurm/run_slurm_test.sh

bench: venv
	$(BIN)/python benchmarks/bench_mechanics.py
	$(BIN)/python benchmarks/bench_quantifiers.py

lint: venv
	$(BIN)/ruff check src tests workflow benchmarks

clean:
	rm -rf .snakemake .numba_cache .pytest_cache
