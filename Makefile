# tibin developer entry points. Every target that needs Python bootstraps .venv first
# (scripts/bootstrap.sh is a < 2 s no-op when nothing changed).
#
#   make demo     bootstrap, then the main job: train HHPPO (scripts/train_taichi.py, ~5 min on 2 cores)
#   make test     bootstrap, ruff check, ruff format --check, pytest -n 2 over tests/
#   make lint     ruff check + ruff format --check
#   make format   ruff format + ruff check --fix
#   make bench    benchmarks (env throughput, heuristics)
#   make clean    caches and build artefacts; `make distclean` also removes .venv
#
# TIBIN_SKIP_ROBOT=1 make test   skips the ManiSkill/SAPIEN extra and the Mesa/Vulkan step.

SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
.DEFAULT_GOAL := help

export TI_SKIP_VERSION_CHECK := ON

VENV ?= .venv
BIN := $(VENV)/bin
PYTEST_WORKERS ?= 2
PYTEST_ARGS ?=

.PHONY: help bootstrap demo test lint format bench clean distclean

help:
	@sed -n 's/^#   make /  make /p' $(firstword $(MAKEFILE_LIST))

bootstrap:
	@bash scripts/bootstrap.sh

demo: bootstrap
	$(BIN)/python scripts/train_taichi.py

test: bootstrap
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	@rc=0; $(BIN)/python -m pytest -n $(PYTEST_WORKERS) $(PYTEST_ARGS) tests/ || rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests (exit 5) -- failing" >&2; fi; \
	exit $$rc

lint: bootstrap
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: bootstrap
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: bootstrap
	$(BIN)/python benchmarks/env_throughput.py
	$(BIN)/python benchmarks/heuristics.py

clean:
	rm -rf build dist .pytest_cache .ruff_cache .hypothesis *.egg-info
	find . -path ./$(VENV) -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +

distclean: clean
	rm -rf $(VENV)
