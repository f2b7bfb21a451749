# The quickstart is `make demo` and `make test`; each sets up .venv on first use.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.lt3d-installed
STORE ?= data

.PHONY: demo test lint typecheck unit bench-ingest clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/lt3d synth $(STORE)/synth --scenes 10 --samples-per-scene 20 --seed 0
	$(BIN)/lt3d ingest nuscenes $(STORE)/synth --version v1.0-mini --name synth --store $(STORE)
	$(BIN)/lt3d info synth --store $(STORE)
	$(BIN)/lt3d detect sim-lidar --dataset synth --split mini_val --store $(STORE) --key-out $(STORE)/keys/sim-lidar
	$(BIN)/lt3d evaluate "$$(cat $(STORE)/keys/sim-lidar)" --dataset synth --split mini_val --preset lt3d --out $(STORE)/eval/sim-lidar --store $(STORE)
	$(BIN)/lt3d detect sim-camera-2d --dataset synth --split mini_val --store $(STORE) --key-out $(STORE)/keys/sim-camera-2d
	$(BIN)/lt3d detect sim-camera-3d --dataset synth --split mini_val --store $(STORE) --key-out $(STORE)/keys/sim-camera-3d
	$(BIN)/lt3d ablate --dataset synth --split mini_val --store $(STORE) --lidar "$$(cat $(STORE)/keys/sim-lidar)" --camera-2d "$$(cat $(STORE)/keys/sim-camera-2d)" --camera-3d "$$(cat $(STORE)/keys/sim-camera-3d)"

lint: $(STAMP)
	$(BIN)/ruff check lt3d tests bench scripts
	$(BIN)/lint-imports

typecheck: $(STAMP)
	$(BIN)/mypy

unit: $(STAMP)
	$(BIN)/pytest -n 2 -m "not slow and not reference"

test: lint typecheck unit

bench-ingest: $(STAMP)
	bash bench/refenv.sh
	$(BIN)/python bench/ingest_vs_devkit.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
