# Newcomer entry points: `make run` and `make test`. Both set themselves up idempotently.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.stamp-installed
DEFAULT_SCENARIO := scenarios/default
PERIOD ?= afternoon

.PHONY: run test bench scenario redis-server chromium clean-scenarios

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	@$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	@touch $(STAMP)

$(DEFAULT_SCENARIO)/scenario.json: $(STAMP) simulator_bridge/scenario.py simulator_bridge/synthetic_city.py simulator_bridge/demand.py \
    simulator_bridge/calibration.py simulator_bridge/data/demand_profile.json models/network.py
	$(BIN)/edgeroute scenario build --default --out $(DEFAULT_SCENARIO)

scenario: $(DEFAULT_SCENARIO)/scenario.json

# Tests start their own throwaway redis-server on a free port; this only makes sure the binary exists.
redis-server:
	@command -v redis-server >/dev/null 2>&1 || { \
	  echo "installing Debian's redis-server"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq redis-server >/dev/null; }

# The browser tests (tests/service/test_ui_browser.py) and bench/ui.py drive Debian's chromium
# through Playwright, which never downloads a browser of its own.
chromium:
	@command -v chromium >/dev/null 2>&1 || { \
	  echo "installing Debian's chromium"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; }

run: $(DEFAULT_SCENARIO)/scenario.json
	EDGEROUTE_SCENARIO_DIR=$(DEFAULT_SCENARIO) EDGEROUTE_PERIOD=$(PERIOD) $(BIN)/edgeroute serve

# Two pytest workers, each test file on one of them (its module fixtures, e.g. the crop build, once);
# TEST_WORKERS=0 runs in one process.
TEST_WORKERS ?= 2
test: $(DEFAULT_SCENARIO)/scenario.json redis-server chromium
	$(BIN)/python -m pytest -q $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)

# Benchmarks write JSON under bench/ (figures quoted in README.md). The first run builds the LuST crop
# and full-map scenarios under scenarios/bench-* from ../shared/data/lust, which takes a while.
bench: $(DEFAULT_SCENARIO)/scenario.json redis-server chromium
	$(BIN)/python bench/foundation.py --out bench/foundation.json
	$(BIN)/python bench/planner.py
	$(BIN)/python bench/eta.py --scenario scenarios/bench-lust-crop --seeds 5002 5003 5004 5005 5006 5007 5008 5009 --out bench/eta.json
	$(BIN)/python bench/eta.py --scenario scenarios/default --seeds 5000 5001 5002 5003 --out bench/eta_default.json
	$(BIN)/python bench/training.py
	$(BIN)/python bench/service.py
	$(BIN)/python bench/overload.py
	$(BIN)/python bench/faults.py
	$(BIN)/python bench/drivers.py
	$(BIN)/python bench/ui.py
	$(BIN)/python bench/drivers_sumo.py --hours 8
	$(BIN)/python bench/drivers_sumo.py --hours 24 --periods morning afternoon evening --out bench/drivers_sumo_allday.json
	# Held-out drivers (issue 16): SUMO vehicle types and effort routing, fresh seed; about 15 minutes.
	$(BIN)/python bench/drivers_heldout.py
	$(BIN)/python bench/drivers_heldout.py --hours 1 --sample-hz 10 --out bench/drivers_heldout_10hz.json
	# The side-by-side with the code before streaming (bench/drivers_large.json) needs --baseline-tree (docs/trajectories.md).
	$(BIN)/python bench/drivers_large.py --modes streamed --out bench/drivers_large_streamed.json
	# Closed loop, one seed (about 5 minutes; docs/closed-loop.md gives the full run's command).
	$(BIN)/edgeroute fleet evaluate --scenario scenarios/bench-lust-crop --bundles bundles/lust-crop \
	    --levels calibrated=1.0,heavy=1.3 --shares 0.3 --seeds 5000 --window-s 600 --drain-s 600 --out bench/closed-loop

clean-scenarios:
	rm -rf scenarios
