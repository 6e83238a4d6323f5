# Fresh clone, two commands: `make run` and `make test`. Both build .venv from
# requirements.txt first when it is missing or older than that file.
SHELL := /bin/bash
VENV := .venv
# Jazzy's own Python (3.12) where present, else python3. A pyenv shim that cannot run is skipped.
PYTHON_CANDIDATES := python3.12 $(wildcard $(HOME)/.pyenv/versions/3.12*/bin/python3.12) python3
BASE_PYTHON := $(firstword $(foreach p,$(PYTHON_CANDIDATES),$(shell $(p) -c 'import sys; print(sys.executable)' 2>/dev/null)))
PY := $(VENV)/bin/python
STAMP := $(VENV)/.requirements-installed

# Every ROS process started from here keeps to loopback.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export PYTHONPATH := $(CURDIR)$(if $(PYTHONPATH),:$(PYTHONPATH))
ROS_DOMAIN_ID ?= 42
export ROS_DOMAIN_ID

PARAMS ?= config/conveyor.yaml
# `make run CONTROLLER=1` also starts the example PID controller beside the simulator;
# `make run SCOPE=0` leaves out the live scope (conveyorctl scope on 127.0.0.1:$(SCOPE_PORT)).
CONTROLLER ?= 0
SCOPE ?= 1
SCOPE_PORT ?= 8080
# the scope's browser test drives Debian's chromium (Playwright never downloads a browser)
CHROMIUM := /usr/bin/chromium
PYTEST_ARGS ?=

.PHONY: run test lint venv figures benchmark clean

venv: $(STAMP)

$(STAMP): requirements.txt setup.py setup.cfg
	@test -n "$(BASE_PYTHON)" || { echo "error: no python3.12 or python3 found"; exit 1; }
	@echo "creating $(VENV) with $(BASE_PYTHON)"
	@test -x $(PY) || $(BASE_PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.txt
	@# this package itself, editable: its console scripts (conveyor-model, simulator, ...) in
	@# $(VENV)/bin, and `python -m conveyor_ros...` from any directory
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	@touch $@

run: $(STAMP)
	@pids=; \
	if [ "$(CONTROLLER)" = 1 ]; then \
	  $(PY) -m conveyor_ros.nodes.pid_controller --ros-args --params-file $(PARAMS) & pids="$$pids $$!"; \
	fi; \
	if [ "$(SCOPE)" = 1 ]; then \
	  $(PY) -m conveyor_ros.conveyorctl.cli scope --port $(SCOPE_PORT) & pids="$$pids $$!"; \
	fi; \
	trap 'kill -INT $$pids 2>/dev/null; wait' EXIT; \
	$(PY) -m conveyor_ros.nodes.simulator --ros-args --params-file $(PARAMS)

figures: $(STAMP)
	$(PY) -m conveyor_ros.cli paper --out out/paper

$(CHROMIUM):
	apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium

# ruff (config in ruff.toml): lint and import order
lint: $(STAMP)
	$(VENV)/bin/ruff check .

# Two phases: the tests side by side on TEST_WORKERS workers (each file on one worker, so its shared
# set-up is made once, the longest files first: test/conftest.py's LONGEST_FIRST, kept by
# --no-loadscope-reorder, which would otherwise hand out files by their number of tests and
# leave the long two-test ones to the end), then the few marked solo, alone. Exit status 5 is "nothing selected"
# (e.g. PYTEST_ARGS='-k recording' selects no solo test): not a failure.
TEST_WORKERS ?= 2
test: $(STAMP) $(CHROMIUM)
	$(VENV)/bin/ruff check .
	$(PY) -m pytest test -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder -m "not solo" --durations=15 $(PYTEST_ARGS) || [ $$? -eq 5 ]
	$(PY) -m pytest test -m solo --durations=5 $(PYTEST_ARGS) || [ $$? -eq 5 ]

benchmark: $(STAMP)
	$(PY) benchmarks/plant_speed.py

clean:
	rm -rf $(VENV) build install log out .pytest_cache
