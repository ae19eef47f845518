# Set-up and the two entry points. Every target creates and fills .venv on first use.
#   make demo   the main job: bring the services up and drive the robot end to end
#   make test   the whole test suite (what CI runs, after make lint)
#   make lint   ruff's lint and format checks (configured in pyproject.toml)
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# e.g. --index-url https://download.pytorch.org/whl/cpu for a CPU-only torch on a machine without the local wheel
TORCH_PIP_ARGS ?=
export MUJOCO_GL ?= egl

.PHONY: demo test lint setup protos browser

setup: $(STAMP) browser

$(STAMP): pyproject.toml packages/homer-client/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# torch first. Where pip finds a local CPU wheel of torch 2.13.0 it takes that; elsewhere PyPI's
	# build (CUDA on Linux) comes, unless TORCH_PIP_ARGS names another index (see the README).
	$(BIN)/pip install -q $(TORCH_PIP_ARGS) torch==2.13.0 || $(BIN)/pip install -q $(TORCH_PIP_ARGS) torch
	$(BIN)/pip install -q -e packages/homer-client -e '.[policy,molmo,teleop,annotate,dev,ray]'
	touch $(STAMP)

# Headless Chromium for the browser tests of `homer teleop` and `homer annotate` (Debian's packages,
# as root); where it cannot be installed those tests are skipped, and say so.
browser:
	@command -v chromium >/dev/null && command -v chromedriver >/dev/null || \
	  { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && \
	    { apt-get install -y -q chromium chromium-driver >/dev/null 2>&1 || \
	      { apt-get update -q >/dev/null 2>&1 && apt-get install -y -q chromium chromium-driver >/dev/null 2>&1; }; }; } || \
	  echo "chromium and chromedriver are not installed: the browser tests will be skipped"

demo: $(STAMP)
	$(BIN)/homer demo

test: $(STAMP) browser
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

protos: $(STAMP)
	$(BIN)/python protos/generate.py

# Not part of `make test`: needs a Docker engine. Builds the CPU image, runs the compose stack and a
# two-episode evaluation through it, tears it down (services/docker/compose_check.sh).
.PHONY: compose-check
compose-check:
	services/docker/compose_check.sh
