# Everything bootstraps .venv on a fresh machine: python3 (3.11+), make and git are all it needs.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: install test lint demo bench clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	-$(BIN)/rerun analytics disable >/dev/null 2>&1
	@touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports

test: $(STAMP) lint
	$(BIN)/python -m pytest -q -p no:cacheprovider

demo: $(STAMP)
	$(BIN)/exo up --scenario abrupt-stop --duration 20 \
	    --run-dir runs/demo --report runs/demo/report.json --rerun-save runs/demo/demo.rrd

bench: $(STAMP)
	$(BIN)/exo bench --out runs/bench.json

clean:
	rm -rf runs .pytest_cache .hypothesis
