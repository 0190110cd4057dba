# wmjax: `make experiment` runs the default (cpu) experiment, `make test` the test suite.
# Both create .venv and install the package (editable, with the dev and analysis extras) when it is missing
# or older than pyproject.toml.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-dev
BENCH_STAMP := $(VENV)/.installed-bench
SECTION ?=
ARGS ?=

LOCK   := constraints.txt

.PHONY: install lock experiment supp1 supp2 methods methods-sweep smoke test golden bench lint format clean

# Every package at the exact version of the lock (constraints.txt: the versions tested), installed
# by uv (itself pinned by the lock): 20 s against pip's 46 s from a clean clone (docs/timings.md).
# --compile-bytecode as pip does: where PYTHONDONTWRITEBYTECODE is set, nothing compiles later,
# and every process (the tests start hundreds) would compile jax's sources again, 2 s each.
$(STAMP): pyproject.toml $(LOCK)
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -c $(LOCK) uv
	$(BIN)/python -m uv pip install --quiet --compile-bytecode --python $(BIN)/python \
		-c $(LOCK) -e '.[dev,analysis]'
	@touch $(STAMP)

# The PyTorch reference of the benchmarks (CPU wheel; not needed to run or test wmjax).
$(BENCH_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -c $(LOCK) -e '.[dev,analysis,bench]'
	@touch $(BENCH_STAMP)

# Refresh the lock: resolve pyproject.toml's ranges afresh in a throw-away venv and pin what it got.
lock:
	rm -rf .lock-venv
	$(PYTHON) -m venv .lock-venv
	.lock-venv/bin/python -m pip install --quiet --upgrade pip
	.lock-venv/bin/python -m pip install --quiet -e '.[dev,analysis,bench]'
	( echo "# make lock: exact versions of every dependency; make install installs these."; \
	  .lock-venv/bin/python -m pip freeze --exclude-editable | LC_ALL=C sort ) > $(LOCK).tmp
	mv $(LOCK).tmp $(LOCK)
	rm -rf .lock-venv

install: $(STAMP)

experiment: $(STAMP)
	$(BIN)/python -m wmjax.run --preset cpu $(ARGS)

# The paper's supplementary experiments at the cpu preset (V on 13 games; see README for times).
supp1: $(STAMP)
	$(BIN)/python -m wmjax.run --preset cpu --experiment supp1 $(ARGS)

supp2: $(STAMP)
	$(BIN)/python -m wmjax.run --preset cpu --experiment supp2 $(ARGS)

# World-model pseudo-rehearsal against the field's baselines (docs/methods.md), M only.
methods: $(STAMP)
	$(BIN)/python -m wmjax.run --preset cpu --experiment methods $(ARGS)

# The λ sweep that chose the penalty baselines' defaults, on three games outside the main ones.
methods-sweep: $(STAMP)
	$(BIN)/python -m wmjax.run --preset cpu --experiment methods_sweep $(ARGS)

smoke: $(STAMP)
	$(BIN)/python -m wmjax.run --preset smoke $(ARGS)

# Two pytest-xdist workers, whole files to each, the long files first (tests/conftest.py: LONG_FILES,
# and the session's shared runs).
test: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadfile --no-loadscope-reorder

# Regenerate tests/golden/smoke.json (the smoke run's pinned numbers) from a fresh smoke run;
# commit it with a message that says why the numbers moved (WHY is kept in the file).
golden: $(STAMP)
	$(BIN)/python tests/golden_smoke.py --why "$(WHY)"

bench: $(BENCH_STAMP)
	$(BIN)/python -m bench $(if $(SECTION),--section $(SECTION))

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) .lock-venv runs/smoke data/smoke bench.json .pytest_cache .ruff_cache
