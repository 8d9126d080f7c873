# One entry point for a fresh clone: `make all` sets up and runs the main job, `make test` runs the tests.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
WORK ?= work

.PHONY: setup all test test-slow soak bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	# The pinned CPU build first: an open range would pull a multi-GB CUDA build.
	$(BIN)/pip install torch==2.13.0

$(VENV)/.installed: $(BIN)/python pyproject.toml runtime/pyproject.toml
	$(BIN)/pip install -e ./runtime -e '.[dev]'
	touch $@

setup: $(VENV)/.installed

all: setup
	$(BIN)/python -m plop_deploy.pipeline --work $(WORK)

test: setup
	$(BIN)/python -m pytest -q

test-slow: setup
	$(BIN)/python -m pytest -q -m slow

clean:
	rm -rf $(VENV) $(WORK)
