# Two commands: `make run` (the app on the bundled demo drive) and `make test` (ruff + every test).
# Both create and fill .venv themselves, from requirements.lock (exact versions with hashes); they need only python3
# and make. `make lock` re-resolves every dependency to its newest version and rewrites the lock (then `make test`).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
LOCK := requirements.lock
BENCH_LOCK := requirements-bench.lock

.PHONY: run example test bench lock screenshots load-test test-oldest clean

# pip installs exactly the locked files (--require-hashes), then this project itself without touching them
# (--no-deps, and --no-build-isolation so the build uses the locked setuptools instead of fetching one).
# --no-compile: byte-compiling every installed module took half the install (~30 s of ~60 s on a 2-core machine);
# Python compiles the modules it imports on first use instead.
# The benchmark-only peer (the `bench` extra) comes from its own lock, also without its declared dependencies,
# whose metadata is wrong (see requirements-bench.lock): `pip check` must find nothing else broken, and the peer
# must import with what requirements.lock installed.
$(STAMP): $(LOCK) $(BENCH_LOCK) pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --no-compile --require-hashes --no-deps -r $(LOCK)
	$(BIN)/python -m pip install -q --no-compile --require-hashes --no-deps -r $(BENCH_LOCK)
	$(BIN)/python -m pip install -q --no-deps --no-build-isolation -e .
	@$(BIN)/python -m pip check > $(VENV)/pip-check.txt || true; \
	  if grep -v -e '^No broken requirements found' -e '^cameratransform 1\.2\.1 ' $(VENV)/pip-check.txt; then \
	    echo "pip check: broken requirements (above)"; exit 1; fi
	$(BIN)/python -c "import cameratransform"
	touch $(STAMP)

SHARED_RIG := ../shared/reference/rigs/naplab_ntnu_kia_niro_8cam_rig.json

# the web app on the demo drive (simulated into sessions/demo/recording/ on first use):
#   make run PORT=8150                 the app on 8150, its live map on 8151 (the next port)
#   make run PORT=8150 MAP_PORT=8160   the map on a port of its own choosing
#   make run SESSION=sessions/mine ARGS="--recording /path/to/recording"
PORT ?= 8080
MAP_PORT ?=
SESSION ?= sessions/demo
ARGS ?=
run: $(STAMP)
	$(BIN)/annotator $(SESSION) --port $(PORT) $(if $(MAP_PORT),--map-port $(MAP_PORT)) $(ARGS)

# the CLI on the small bundled example: clicks -> fused positions -> errors against truth
example: $(STAMP)
	$(BIN)/geoloc locate --rig $(SHARED_RIG) --track examples/small/track.csv --clicks examples/small/clicks.csv --fuse --out examples/small/fused.csv
	$(BIN)/geoloc evaluate --estimates examples/small/fused.csv --truth examples/small/truth.csv

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

# re-resolve every dependency (pyproject.toml's ranges, the test and dev extras, the build's setuptools) to the
# newest release and rewrite the lock with hashes; then the bench extra's own lock (its exact pins' wheels and
# their hashes, no dependencies: see requirements-bench.lock); the venv is rebuilt from both by the next make
lock: $(STAMP)
	$(BIN)/pip-compile -q --upgrade --generate-hashes --allow-unsafe --strip-extras --all-build-deps \
	    --extra test --extra dev --no-emit-find-links --no-emit-index-url -o $(LOCK) pyproject.toml
	$(BIN)/python -m benchmarks.lock_bench $(BENCH_LOCK)
	rm -f $(STAMP)

# the full suite three times while two busy processes load both cores (tests/cpu_load.py starts and stops them)
load-test: $(STAMP)
	$(BIN)/python tests/cpu_load.py --runs 3 -- $(BIN)/python -m pytest -q

# the screenshots in docs/screenshots/ and the README: the browser tests marked `screenshot` (tests/e2e/conftest.py),
# which write only under temporary folders and copy their picture into $GEOLOC_SCREENSHOT_DIR when it is set
screenshots: $(STAMP)
	GEOLOC_SCREENSHOT_DIR=$(CURDIR)/docs/screenshots $(BIN)/python -m pytest -q -m screenshot tests/e2e

# the suite against the oldest versions pyproject.toml's ranges admit (requirements-oldest.txt), in .venv-oldest
test-oldest:
	test -x .venv-oldest/bin/python || $(PY) -m venv .venv-oldest
	.venv-oldest/bin/python -m pip install -q -r requirements-oldest.txt
	.venv-oldest/bin/python -m pip install -q --no-deps --require-hashes -r $(BENCH_LOCK)
	.venv-oldest/bin/python -m pip install -q --no-deps -e .
	.venv-oldest/bin/python -m pytest -q -p no:cacheprovider

bench: $(STAMP)
	$(BIN)/python -m benchmarks.locate
	$(BIN)/python -m benchmarks.paper
	$(BIN)/python -m benchmarks.frames
	$(BIN)/python -m benchmarks.nvdb
	$(BIN)/python -m benchmarks.annotator
	$(BIN)/python -m benchmarks.worklist
	$(BIN)/python -m benchmarks.map
	$(BIN)/python -m benchmarks.terrain
	$(BIN)/python -m benchmarks.campaign
	$(BIN)/python -m benchmarks.calibrate
	$(BIN)/python -m benchmarks.store
	$(BIN)/python -m benchmarks.peer

clean:
	rm -rf $(VENV) .venv-oldest .pytest_cache
