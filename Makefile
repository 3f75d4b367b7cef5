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


.PHONY: setup ffmpeg-libs lock demo test test-fast test-random lint format bench clean

# Installs exactly requirements.lock (every package pinned, with its hashes), then the project itself.
$(VENV)/.installed: pyproject.toml requirements.lock
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) .ci/lock.py check
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q --require-hashes -r requirements.lock
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	@touch $@

setup: $(VENV)/.installed ffmpeg-libs

# torchcodec, lerobot's default video decoder (lerobot-train, lerobot-dataset-viz), needs Debian's FFmpeg
# libraries; installed where this machine allows it (root and apt-get), otherwise said, not failed:
# espada's printed training command then reads videos with pyav.
FFMPEG_LIBS := libavdevice59 libavfilter8
ffmpeg-libs:
	@if dpkg-query -W -f='$${Status}\n' $(FFMPEG_LIBS) 2>/dev/null | grep -vq "install ok installed" \
	    || ! dpkg-query -W $(FFMPEG_LIBS) >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing $(FFMPEG_LIBS) (FFmpeg for torchcodec)"; \
	    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $(FFMPEG_LIBS) \
	      || echo "make setup: could not install $(FFMPEG_LIBS); torchcodec will not load (videos read with pyav; lerobot-dataset-viz cannot decode videos)"; \
	  else \
	    echo "make setup: $(FFMPEG_LIBS) are not installed and this is not a root shell with apt-get; ask an administrator for 'apt-get install $(FFMPEG_LIBS)'. Until then torchcodec does not load: espada prints --dataset.video_backend=pyav for training and lerobot-dataset-viz cannot decode videos"; \
	  fi; \
	fi

# Resolve pyproject.toml's dependencies (and the dev extra) again into requirements.lock, preferring the
# versions it already pins (uv pip compile: seconds). Run it after editing a dependency; commit both.
lock:
	@test -x $(PY) || { echo "no $(PY): make setup first (or PY=python3.11 make lock with uv installed)"; exit 1; }
	$(PY) .ci/lock.py compile

demo: setup
	$(ESPADA) run
	$(ESPADA) evaluate segments --pred data/05_propagate --truth data/01_sample
	$(ESPADA) plot segments --segments data/05_propagate --truth data/01_sample --relations data/03_relations --out reports/timelines.png --episodes 0,1,2
	$(ESPADA) lineage data/06_compile
	$(ESPADA) report
	@echo
	@echo "sample dataset (LeRobot v3.0, ground truth in sim/): data/01_sample"
	@echo "relations: data/03_relations   seed labels: data/04_seed_labels   propagated labels: data/05_propagate"
	@echo "compiled LeRobot dataset (replicas.parquet, compile.json): data/06_compile"
	@echo "label timelines: reports/timelines.png   run report: reports/ (latest run-*.html)"

test: setup
	$(PY) -m pytest -q

# The inner loop: everything but the end-to-end tests marked slow (counts and times: docs/project/testing.md).
test-fast: setup
	$(PY) -m pytest -q -m "not slow" -x

# The fast subset in three fixed random orders (pytest-randomly: test order and the random/numpy seeds a
# test starts from): a test that needs another to run first, or one that leaves state behind, fails here.
RANDOM_SEEDS ?= 1 2 3
test-random: setup
	@for seed in $(RANDOM_SEEDS); do \
	  echo "== pytest -p randomly --randomly-seed=$$seed"; \
	  $(PY) -m pytest -q -m "not slow" -x -p randomly --randomly-seed=$$seed || exit 1; \
	done

lint: setup
	$(PY) .ci/lock.py check
	$(PY) .ci/structure.py
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy
	$(MAKE) --no-print-directory docs

format: setup
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

# The documentation site (mkdocs.yml, docs/), built with --strict into a git-ignored folder; part of lint.
.PHONY: docs
docs: setup
	$(PY) -m mkdocs build --strict --quiet --site-dir build/site

bench: setup
	$(PY) benchmarks/reader.py
	$(PY) benchmarks/scale.py

clean:
	rm -rf data/0[1-6]_* reports .pytest_cache .ruff_cache .mypy_cache
