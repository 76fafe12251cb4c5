# Quick start: `make demo` runs the main job on the shipped defaults; `make test` runs the checks.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH_VERSION := 2.13.0
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip
	$(BIN)/python -m pip install "torch==$(TORCH_VERSION)"
	$(BIN)/python -m pip install -e ".[dev]"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/hydranext demo

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: lint
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -q
	HYDRANEXT_NOTEBOOK_MODE=small OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -q --nbmake --nbmake-timeout=600 notebooks

bench: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(BIN)/hydranext bench trackers --json runs/bench_trackers.json

clean:
	rm -rf $(VENV) build *.egg-info
