# Two entry points on a fresh machine (each sets itself up first):
#   make demo   replay the default sample bag through pgo_node, write MCAP + Rerun logs, print the summary
#   make test   ruff + the whole pytest suite
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PGO_DATASETS ?= $(abspath ../shared/datasets)
BAG ?= bags/garage_sim.mcap
OUT ?= out

export PGO_DATASETS
# private DDS domain on loopback, so parallel runs on one machine never hear each other
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST

.PHONY: setup test lint demo bench clean optima

# setup also builds the ROS 2 interface packages that are not wheels on the registry (scripts/interfaces/:
# tf2_msgs) with cmake into the venv prefix (scripts/build_interfaces.sh; needs cmake and a C/C++ compiler)
INTERFACES_STAMP := $(VENV)/.interfaces-installed
setup: $(STAMP) $(INTERFACES_STAMP)

$(INTERFACES_STAMP): $(STAMP) requirements-interfaces.txt scripts/build_interfaces.sh $(shell find scripts/interfaces -type f)
	bash scripts/build_interfaces.sh $(VENV)

$(STAMP): requirements.txt requirements-test.txt setup.py
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip setuptools wheel
	$(PY) -m pip install --quiet -r requirements-test.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

lint: setup
	$(VENV)/bin/ruff check .

# Fail fast: a test over TEST_TIMEOUT seconds fails with its name (pytest-timeout), tracebacks are short,
# the slowest tests and the suite's wall time are printed.
TEST_TIMEOUT ?= 120
test: lint
	@start=$$(date +%s); \
	$(PY) -m pytest -q --tb=short --timeout=$(TEST_TIMEOUT) --durations=15 test; status=$$?; \
	echo "test suite wall time: $$(( $$(date +%s) - start )) s (per-test timeout $(TEST_TIMEOUT) s)"; \
	exit $$status

demo: setup
	mkdir -p $(OUT)
	$(VENV)/bin/pgo-chordal replay $(BAG) --fast --mcap $(OUT)/demo.mcap --rerun $(OUT)/demo.rrd

clean:
	rm -rf $(VENV) build install log $(OUT) *.egg-info

# docs/optima.md: chordal vs standard optimum on the public benchmarks
# docs/performance.md: ours vs g2o vs GTSAM on the public benchmarks (~15 min)
bench: setup
	$(VENV)/bin/pgo-chordal bench --datasets tinyGrid3D,smallGrid3D,parking-garage,sphere2500,torus3D,garage-sim --repeats 5 --tts-repeats 3 --out $(OUT)/bench

optima: setup
	$(PY) scripts/compare_optima.py --datasets $(PGO_DATASETS) --out docs/optima.md
