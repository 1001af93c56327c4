# Two commands: `make run` (the app on the bundled demo drive) and `make test` (ruff + every test).
# Both create and fill .venv themselves; they need only python3 and make.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run example test bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

SHARED_RIG := ../shared/reference/rigs/naplab_ntnu_kia_niro_8cam_rig.json

# the web app on the demo drive (simulated into sessions/demo/recording/ on first use)
run: $(STAMP)
	$(BIN)/annotator sessions/demo

# the CLI on the small bundled example: clicks -> fused positions -> errors against truth
example: $(STAMP)
	$(BIN)/geoloc locate --rig $(SHARED_RIG) --track examples/small/track.csv --clicks examples/small/clicks.csv --fuse --out examples/small/fused.csv
	$(BIN)/geoloc evaluate --estimates examples/small/fused.csv --truth examples/small/truth.csv

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python -m benchmarks.locate
	$(BIN)/python -m benchmarks.paper
	$(BIN)/python -m benchmarks.frames
	$(BIN)/python -m benchmarks.nvdb
	$(BIN)/python -m benchmarks.annotator
	$(BIN)/python -m benchmarks.map

clean:
	rm -rf $(VENV) .pytest_cache
