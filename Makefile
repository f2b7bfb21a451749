# The quickstart is `make demo` and `make test`; each sets up .venv on first use.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.lt3d-installed
STORE ?= data

.PHONY: demo test lint typecheck unit browser bench-ingest models clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0  # the CPU build; an unpinned torch pulls a CUDA one
	$(BIN)/python -m pip install -q -e '.[dev]'
	@touch $(STAMP)

# The main job: the shipped `synth` benchmark (synthetic world, simulated detectors) through the
# Prefect flow; it ends with the method table and the report's path. A second `make demo`
# takes everything from the cache.
# Then `synth-learned`: the same world with lt3d's shipped learned LiDAR and 2D detectors (real
# CPU inference; one ingest serves both).
demo: $(STAMP)
	LT3D_LOG_LEVEL=WARNING $(BIN)/lt3d benchmark synth --store $(STORE)
	LT3D_LOG_LEVEL=WARNING $(BIN)/lt3d benchmark synth-learned --store $(STORE)

lint: $(STAMP)
	$(BIN)/ruff check lt3d flows tests bench scripts
	$(BIN)/lint-imports

typecheck: $(STAMP)
	$(BIN)/mypy

# The report test renders the HTML in headless Chromium: Debian's package, installed when absent
# and possible (root with apt); otherwise that one test is skipped and says why.
browser:
	@command -v chromium >/dev/null 2>&1 || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null \
	  && apt-get install -y -q chromium >/dev/null 2>&1 || echo "note: chromium not installed"; }

unit: $(STAMP) browser
	$(BIN)/pytest -n 2 --dist loadgroup -m "not slow and not reference"

test: lint typecheck unit

# Retrain the shipped checkpoints (lt3d/models/weights/) with the commands in their cards, on the
# synthetic world of seed 1 (the demo's world is seed 0); CPU, about half an hour on 2 cores.
models: $(STAMP)
	LT3D=$(BIN)/lt3d bash scripts/train_models.sh

bench-ingest: $(STAMP)
	bash bench/refenv.sh
	$(BIN)/python bench/ingest_vs_devkit.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
