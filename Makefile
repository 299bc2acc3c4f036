# The two commands of the README: `make demo` and `make test`. Both build their own virtual environment.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DATA ?= ../shared/data

.PHONY: venv demo demo-csail test lint typecheck pytest bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

# The main job on the built-in simulated mission: three robots in the real mine joined to procedural
# tunnels (procedural tunnels alone when the mine map is not found), robots and base station replayed.
DEMO_OUT ?= out/demo

demo: $(STAMP)
	$(BIN)/lamp demo -o $(DEMO_OUT)

# The robust back-end alone on a real two-robot graph (CSAIL with 378 inter-robot closures, 250 false).
demo-csail: $(STAMP)
	@test -d $(DATA) || { echo "make demo-csail needs the shared data folder at $(DATA) (set DATA=...)"; exit 2; }
	$(BIN)/lamp optimize $(DATA)/outliers/CSAIL_robot1.g2o $(DATA)/outliers/CSAIL_robot2.g2o \
		$(DATA)/outliers/CSAIL_interrobot_loop_closures_outliers.g2o -o $(DEMO_OUT)/csail_two_robots.g2o \
		--report $(DEMO_OUT)/csail_report.json --plot $(DEMO_OUT)/csail_two_robots.png

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

typecheck: $(STAMP)
	$(BIN)/mypy

pytest: $(STAMP)
	$(BIN)/pytest -q

test: lint typecheck pytest

bench: $(STAMP)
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
	$(BIN)/python benchmarks/seeds.py --quick --max-closure-sigma 1 --rotation-scale 1
	$(BIN)/python benchmarks/evaluation.py
	$(BIN)/python benchmarks/resection.py
	$(BIN)/python benchmarks/replay.py --quick

clean:
	rm -rf $(VENV) build dist src/*.egg-info .mypy_cache .pytest_cache .ruff_cache
