# The two commands of the README. Both create .venv on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: run run-config test typecheck-tree bench model clean install uninstall

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

## run: the main job on the simulated cell (calibrate, then stream) for 20 s
## (DURATION=0: until Ctrl-C), its log in logs/ kept under LOG_MAX_MB (a 20 s run
## writes about 1.5 GB: docs/logging.md); the Modbus server on MODBUS_PORT and the
## live view on LIVE_PORT (another checkout, or a busy port: other numbers)
LOG_MAX_MB ?= 2000
MODBUS_PORT ?= 5020
LIVE_PORT ?= 8765
RUN_CONFIG ?= build/make-run.toml
run: $(STAMP) run-config
	$(BIN)/tofcell run --config $(RUN_CONFIG) --camera 'sim://default?realtime=1' --live \
	  --modbus-port $(MODBUS_PORT) --live-port $(LIVE_PORT) --duration $(or $(DURATION),20)

## run-config: the configuration make run passes: the log's cap (log.max_total_mb) and
## files of a quarter of it (log.max_file_mb), so that the cap holds more than one
run-config:
	mkdir -p $(dir $(RUN_CONFIG))
	printf '# written by make run: logs/ under LOG_MAX_MB\n[log]\nmax_total_mb = %s\nmax_file_mb = %s\n' \
	  $(LOG_MAX_MB) $$(( $(LOG_MAX_MB) / 4 > 0 ? $(LOG_MAX_MB) / 4 : 1 )) > $(RUN_CONFIG)

## test: lint (ruff), types (mypy) and the whole test suite (two pytest processes:
## pytest-xdist -n 2; one file alone: .venv/bin/pytest -q tests/FILE)
test: $(STAMP) typecheck-tree
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/pytest -q -n 2

## typecheck-tree: the tofcell namespace as links to the folders, for mypy (which cannot
## follow the editable install's import hook)
typecheck-tree:
	mkdir -p build/typecheck/tofcell
	for d in app hw calib models; do ln -sfn ../../../$$d build/typecheck/tofcell/$$d; done

## bench: every benchmark (about 2 hours; numbers go to docs/benchmarks.md by hand)
bench: $(STAMP)
	$(BIN)/python benchmarks/sim_speed.py
	$(BIN)/python benchmarks/calibration_accuracy.py
	$(BIN)/python benchmarks/accuracy.py --seeds 2
	$(BIN)/python benchmarks/area_table.py
	$(BIN)/python benchmarks/cell_size.py
	$(BIN)/python benchmarks/speed.py --frames 30 --repeat 3
	$(BIN)/python benchmarks/classification.py --test-seeds 2
	$(BIN)/python benchmarks/sinks.py
	$(BIN)/python benchmarks/teach_fragments.py
	$(BIN)/python benchmarks/foreign.py
	$(BIN)/python benchmarks/robustness.py --cells 20
	$(BIN)/python benchmarks/modbus_load.py
	$(BIN)/python benchmarks/logging_cost.py
	$(BIN)/python benchmarks/startup.py
	$(BIN)/python benchmarks/service_exposure.py
	$(BIN)/python benchmarks/soak.py

## model: rebuild models/default, the shipped tool classifier, the way an operator
## teaches one: a simulated run per tool class (random stable poses and yaw, seed 1),
## a calibration of the empty cell, then tofcell train (about 15 minutes)
MODEL_CLASSES := u_channel rod_washers plate helmet extrusion formwork_panel angle_bracket
TEACH := build/teach
model: $(STAMP)
	mkdir -p $(TEACH)
	$(BIN)/tofcell sim --scenario empty --seed 1 --duration 1 --out $(TEACH)/empty.mcap
	$(BIN)/tofcell calibrate --input $(TEACH)/empty.mcap --out $(TEACH)/calibration.json
	for k in $(MODEL_CLASSES); do \
	  $(BIN)/tofcell sim --scenario tools --kinds $$k --count 10 --duration 40 --seed 1 \
	    --out $(TEACH)/$$k.mcap || exit 1; \
	done
	$(BIN)/tofcell train $(foreach k,$(MODEL_CLASSES),--class $(k)=$(TEACH)/$(k).mcap) \
	  --calibration $(TEACH)/calibration.json --with-dimensions --overwrite --out models/default

## install: the systemd service on this machine (as root): a venv in SERVICE_VENV with
## tofcell from this checkout, then tofcell install-service (docs/service.md); uninstall
## removes the service (keeping configuration, calibration and logs) and the venv
SERVICE_VENV ?= /opt/tofcell/venv
install:
	$(PYTHON) -m venv $(SERVICE_VENV)
	$(SERVICE_VENV)/bin/python -m pip install --quiet .
	$(SERVICE_VENV)/bin/tofcell install-service --venv $(SERVICE_VENV)

uninstall:
	$(SERVICE_VENV)/bin/tofcell install-service --uninstall
	rm -rf $(SERVICE_VENV)

## clean: the venv, tool caches and numba's kernel caches (an index written under an
## old module name fails to load after a move: 'No module named ...')
clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache build/typecheck
	find app hw calib models -name '*.nbi' -delete -o -name '*.nbc' -delete
