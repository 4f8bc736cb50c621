# SACPlanner Edge. `make demo` and `make test` set everything up on a fresh machine.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench lint venv clean browser

$(STAMP): pyproject.toml requirements-ros2.txt $(wildcard deploy/ros2/interfaces/*/*)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[sim,edge,train,dev,ros2]' -r requirements-ros2.txt
	$(BIN)/python deploy/ros2/build_interfaces.py
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/sacplanner render --scenario c1 --out demo/
	$(BIN)/sacplanner demo --robots 3 --planner sac --out demo/ --json demo/outcome.json

# The dashboard's browser test drives Debian's Chromium through Playwright (no browser download).
browser:
	@command -v chromium >/dev/null || (apt-get update -qq && apt-get install -y -qq chromium)

test: $(STAMP) browser
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -q --timeout=120 -n 3 --dist loadgroup tests

bench: $(STAMP)
	$(BIN)/sacplanner bench costmap --json bench/out/costmap.json
	$(BIN)/sacplanner bench polar --json bench/out/polar.json
	$(BIN)/sacplanner bench env --json bench/out/env.json
	$(BIN)/sacplanner bench train --json bench/out/train.json
	$(BIN)/sacplanner bench policy --json bench/out/policy.json
	$(BIN)/sacplanner bench planners --json bench/out/planners.json
	$(BIN)/sacplanner bench ros2_latency --json bench/out/ros2_latency.json
	$(BIN)/sacplanner bench latency --sweep 1,10,50,100 --rate 5 --duration 20 --json bench/out/latency.json
	$(BIN)/sacplanner bench fleet --sizes 1,10,50,100 --rate 5 --duration 20 --find-capacity --json bench/out/fleet.json --png bench/out/fleet.png

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) demo bench/out
