# Two commands do everything on a fresh machine: `make demo` (the main job) and `make test`.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
ALFRED ?= ../shared/data/alfred
export PYTHONUNBUFFERED := 1

.PHONY: setup demo test lint colcon-check bench
.DEFAULT_GOAL := demo

$(STAMP): requirements.txt setup.py
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
	touch $(STAMP)

setup: $(STAMP)

## The main job.
demo: setup
	$(VENV)/bin/hapfi data stats --alfred-dir test/fixtures/alfred --split train

lint: setup
	$(VENV)/bin/ruff check .

colcon-check: setup
	bash test/colcon_check.sh

test: setup
	$(VENV)/bin/ruff check .
	$(PY) -m pytest
	bash test/colcon_check.sh

bench: setup
	$(PY) benchmarks/run_all.py
