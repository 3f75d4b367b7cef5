# The README's commands. Everything a fresh machine needs is installed by `make setup`.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
ESPADA := $(VENV)/bin/espada

export DVC_NO_ANALYTICS := 1
export PREFECT_SERVER_ANALYTICS_ENABLED := false
export PREFECT_HOME := $(CURDIR)/.prefect
export HF_HUB_OFFLINE := 1
export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

DEMO := data/sample

.PHONY: setup demo test lint format bench clean

$(VENV)/.installed: pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	@touch $@

setup: $(VENV)/.installed

demo: setup
	$(ESPADA) sample aloha --task transfer_cube --episodes 20 --seed 0 --jitter 0.3 --out $(DEMO)/raw
	$(ESPADA) info $(DEMO)/raw
	@echo "sample dataset: $(DEMO)/raw (LeRobot v3.0; ground truth in $(DEMO)/raw/sim/)"

test: setup
	$(PY) -m pytest -q

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

format: setup
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

bench: setup
	$(PY) benchmarks/reader.py
	$(PY) benchmarks/scale.py

clean:
	rm -rf $(DEMO) .pytest_cache .ruff_cache .mypy_cache
