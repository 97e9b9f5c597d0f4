# Two commands set everything up on a fresh machine:
#   make demo   creates .venv on first use, installs vlasteer into it and runs `vlasteer demo`
#   make test   the same set-up, then the test suite
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
export OMP_NUM_THREADS ?= 1
export MKL_NUM_THREADS ?= 1

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e ".[dev,ray,qwen,libero]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/vlasteer demo $(ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check src tests bench
	$(BIN)/ruff format --check src tests bench

bench: $(STAMP)
	$(BIN)/python bench/env_speed.py --json docs/results/env_speed.json

clean:
	rm -rf $(VENV) build *.egg-info
