# pitdispatch: `make demo` and `make test` each set up .venv when missing.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# pip >= 25 shows build-backend warnings even with -q; this one is setuptools' notice that
# an editable install is being made, on every install (the filter matches that text only)
QUIET_EDITABLE := PYTHONWARNINGS='ignore:Editable installation'

.PHONY: demo demo-secure test lint bench bench-dispatcher bench-sim bench-traffic bench-memory bench-reliability paper clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install -q --upgrade pip
	$(QUIET_EDITABLE) $(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/pitdispatch demo

demo-secure: $(STAMP)
	$(BIN)/pitdispatch demo --secure

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 -q --durations=15

lint: $(STAMP)
	$(BIN)/ruff check planner dispatcher fleet_sim tests bench
	$(BIN)/mypy
	$(BIN)/lint-imports --no-cache

bench: $(STAMP)
	$(QUIET_EDITABLE) $(BIN)/pip install -q -e '.[dev,bench]'
	$(BIN)/python -m bench.planner

bench-dispatcher: $(STAMP)
	$(BIN)/python -m bench.dispatcher

bench-sim: $(STAMP)
	$(BIN)/python -m bench.sim

bench-traffic: $(STAMP)
	$(BIN)/python -m bench.traffic

bench-memory: $(STAMP)
	$(BIN)/python -m bench.memory

bench-reliability: $(STAMP)
	$(BIN)/python -m bench.reliability

paper: $(STAMP)
	$(BIN)/python -m bench.paper

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
