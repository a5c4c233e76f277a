# Two set-up commands (README "Quick look"):
#   make figures   creates .venv and rebuilds every figure with `snakemake --cores 2`
#   make test      creates .venv and runs the test suite (unit tests + smoke workflow)
# and, for maintainers, after a finished run:
#   make record-run   keeps the run's claims in docs/last-run/ and rewrites the README's
#                     "Does it reproduce the paper?" section from them
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
CORES  ?= 2
# `make figures CONFIG=config/smoke.yaml` runs another config (default: the Snakefile's config/config.yaml)
CONFIG ?=
SMK_CONFIG = $(if $(CONFIG),--configfile $(CONFIG),)
export NUMBA_CACHE_DIR ?= $(CURDIR)/.numba_cache
export MPLBACKEND = Agg

.PHONY: venv figures test test-fast test-slurm record-run bench lint clean

$(BIN)/ecmfate: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

venv: $(BIN)/ecmfate

figures: venv
	$(BIN)/snakemake --cores $(CORES) $(SMK_CONFIG)
	$(BIN)/snakemake --cores $(CORES) $(SMK_CONFIG) --report results/report.html

# the tests run on TEST_WORKERS processes (pytest-xdist): the smoke workflow's tests first on one, the rest
# beside them, each test module on one worker (tests/conftest.py; --no-loadscope-reorder keeps that order
# instead of sending the modules with the most tests first); TEST_WORKERS=0 runs them in this process
TEST_WORKERS ?= 2
PYTEST = $(BIN)/python -m pytest -q $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder)

test: venv
	$(PYTEST)

test-fast: venv
	$(PYTEST) -m "not slow"

# End-to-end: the smoke workflow on a private single-node Slurm through profiles/slurm, compared
# with a local run (root on Debian 12; installs slurm-wlm/munge if missing; docs/cluster.md).
test-slurm: venv
	VENV=$(VENV) bash tests/slurm/run_slurm_test.sh

# After a finished run of CONFIG (the same CONFIG as `make figures`; empty for the paper's study):
# docs/last-run/ gets its claims table, the outcome of every grid point and run.json (config, model
# version, commit, dates; WALL_SECONDS if given, NOTE if given), and the README's section between
# <!-- reproduce:start ... --> and <!-- reproduce:end --> is rewritten from them. Commit both.
record-run: venv
	$(BIN)/ecmfate record-run --config config/config.yaml $(CONFIG) \
		$(if $(WALL_SECONDS),--wall-seconds $(WALL_SECONDS)) $(if $(NOTE),--note "$(NOTE)")

bench: venv
	$(BIN)/python benchmarks/bench_mechanics.py
	$(BIN)/python benchmarks/bench_quantifiers.py

lint: venv
	$(BIN)/ruff check src tests workflow benchmarks

clean:
	rm -rf .snakemake .numba_cache .pytest_cache
