# The two commands of the README: `make demo` and `make test`. Both build their own virtual environment.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DATA ?= ../shared/data

.PHONY: help venv demo demo-csail test lint typecheck pytest bench clean

.DEFAULT_GOAL := help

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP) ## Create .venv and install openlamp with its test tools

# The main job on the built-in simulated mission: three robots in the real mine (its map ships with the
# package) joined to procedural tunnels, robots and base station replayed.
DEMO_OUT ?= out/demo

demo: $(STAMP) ## Simulate three robots in the real mine and run openlamp on them (out/demo)
	$(BIN)/lamp demo -o $(DEMO_OUT)

# The robust back-end alone on a real two-robot graph (CSAIL with 378 inter-robot closures, 250 false).
demo-csail: $(STAMP) ## The robust back-end alone on a real two-robot graph (needs ../shared/data)
	@test -d $(DATA) || { echo "make demo-csail needs the shared data folder at $(DATA) (set DATA=...)"; exit 2; }
	$(BIN)/lamp optimize $(DATA)/outliers/CSAIL_robot1.g2o $(DATA)/outliers/CSAIL_robot2.g2o \
		$(DATA)/outliers/CSAIL_interrobot_loop_closures_outliers.g2o -o $(DEMO_OUT)/csail_two_robots.g2o \
		--report $(DEMO_OUT)/csail_report.json --plot $(DEMO_OUT)/csail_two_robots.png

lint: $(STAMP) ## ruff check and ruff format --check
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

typecheck: $(STAMP) ## mypy (strict) on src/openlamp
	$(BIN)/mypy

pytest: $(STAMP) ## The test suite (real-data tests skip without ../shared/data)
	$(BIN)/pytest -q

test: lint typecheck pytest ## Everything CI runs: lint, typecheck, pytest

bench: $(STAMP) ## Every benchmark (prints ratios against baselines run in the same process)
	$(BIN)/python benchmarks/optimize.py
	$(BIN)/python benchmarks/robust.py
	$(BIN)/python benchmarks/simulate.py
	$(BIN)/python benchmarks/robot.py
	$(BIN)/python benchmarks/frontend.py
	$(BIN)/python benchmarks/descriptors.py
	$(BIN)/python benchmarks/map.py
	$(BIN)/python benchmarks/base.py --quick
	$(BIN)/python benchmarks/marginals.py --quick
	$(BIN)/python benchmarks/multirobot.py --quick
	$(BIN)/python benchmarks/seeds.py --quick
	$(BIN)/python benchmarks/evaluation.py
	$(BIN)/python benchmarks/resection.py
	$(BIN)/python benchmarks/replay.py --quick
	$(BIN)/python benchmarks/verification.py --lidars vlp16,os1-64,mid360
	$(BIN)/python benchmarks/sensors.py --quick
	$(BIN)/python benchmarks/untimed.py --robots 1 --duration 60
	$(BIN)/python benchmarks/degeneracy.py --poses 60
	$(BIN)/python benchmarks/large_graph.py --quick

clean: ## Remove the virtual environment and caches
	rm -rf $(VENV) build dist src/*.egg-info .mypy_cache .pytest_cache .ruff_cache

help: ## Show this list
	@echo "openlamp: make TARGET"
	@grep -E '^[a-zA-Z_-]+:.*## ' $(MAKEFILE_LIST) | sed -E 's/^([a-zA-Z_-]+):.*## (.*)/  \1\t\2/' | expand -t 14
