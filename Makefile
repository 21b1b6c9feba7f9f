# bopbench — two commands do the whole set-up on a fresh machine:
#   make setup   (creates .venv, installs system libs where root, torch (CPU build unless an NVIDIA GPU is
#                 present; TORCH=cpu|cuda to choose), the project and its test, dinov2 and docs extras; OSMESA=1: OSMesa too)
#   make test    (runs the whole test suite; runs `make setup` first if needed)
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
export PYOPENGL_PLATFORM ?= egl
export EGL_PLATFORM ?= surfaceless
export MPLBACKEND ?= Agg

DATASET ?= synth
# BOP_ROOT: the folder holding the datasets; the BOP toolkit's BOP_PATH is honoured too.
BOP_ROOT ?= $(or $(BOP_PATH),./data/bop)
SEGMENTATION ?=
CONFIG ?=
WORKERS ?=
OUT ?= out
EXPERIMENT ?= bopbench
SYNTH_ROOT ?= ./data/synth-default

# The stamp depends on pyproject.toml and on this checkout's path (the install is editable).
STAMP := $(VENV)/.installed-$(shell (cat pyproject.toml; echo $(CURDIR)) | sha1sum | cut -c1-12)

.PHONY: setup test perf bench report ui docs clean sysdeps

setup: $(STAMP)

sysdeps:
	@bash .ci/sysdeps.sh

$(STAMP): pyproject.toml
	@bash .ci/sysdeps.sh
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip setuptools wheel
	@# torch first: the CUDA build where an NVIDIA GPU is present, else a CPU build (TORCH=cpu|cuda to choose)
	@bash .ci/install_torch.sh $(PY)
	$(PIP) install -q -e ".[test,dinov2,docs]"
	@# OSMesa (opt-in, OSMESA=1) needs PyOpenGL >= 3.1.4, past pyrender's ==3.1.0 pin (pip check then
	@# reports that pin); EGL, the default, renders with 3.1.0.
	$(if $(filter 1,$(OSMESA)),$(PIP) install -q --upgrade "PyOpenGL>=3.1.7",)
	$(if $(filter 1,$(OSMESA)),,$(PIP) check)
	@rm -f $(VENV)/.installed-*
	@touch $@
	@echo "bopbench installed in $(VENV)"

# The suite on PYTEST_WORKERS processes (pytest-xdist; 0: one process), whole files per worker (their
# module fixtures are built once), the 25 slowest tests listed at the end; PYTEST_ARGS: more options.
PYTEST_WORKERS ?= 2
test: setup
	$(PY) -m pytest -q $(if $(filter-out 0,$(PYTEST_WORKERS)),-n $(PYTEST_WORKERS) --dist loadfile,) --durations=25 $(PYTEST_ARGS)

perf: setup
	$(PY) benchmarks/run_all.py $(PERF_ARGS)

# DATASET=core (the seven core BOP datasets) or DATASET=a,b: every dataset in one DAG, the leaderboard table.
comma := ,
BENCH_DATASETS_ARG = $(if $(or $(findstring $(comma),$(DATASET)),$(filter core,$(DATASET))),--datasets,--dataset) $(DATASET)
bench: setup
	$(VENV)/bin/bopbench bench $(BENCH_DATASETS_ARG) --bop-root $(BOP_ROOT) --synth-root $(SYNTH_ROOT) \
		--out $(OUT) --experiment $(EXPERIMENT) $(if $(SEGMENTATION),--segmentation $(SEGMENTATION),) \
		$(if $(CONFIG),--config $(CONFIG),) $(if $(WORKERS),--workers $(WORKERS),) $(BENCH_ARGS)

# The bench's store: $MLFLOW_TRACKING_URI when set (bench tracks there), else $(OUT)/mlflow.db.
report: setup
	$(VENV)/bin/bopbench report --experiment $(EXPERIMENT) --tracking-uri "$${MLFLOW_TRACKING_URI:-sqlite:///$(OUT)/mlflow.db}" \
		--out $(OUT)/report

ui: setup
	MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false $(VENV)/bin/mlflow ui --host 127.0.0.1 --port 5000 --workers 1 \
		--backend-store-uri sqlite:///$(OUT)/mlflow.db

# The documentation site (MkDocs, Material theme) into build/site/: strict (a broken link, a missing page or a
# broken anchor fails), the reference pages generated from the code, every internal link of the HTML checked.
docs: setup
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --quiet

clean:
	rm -rf .bopbench-cache $(OUT) build *.egg-info
