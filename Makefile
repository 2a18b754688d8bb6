# Two commands do everything on a fresh machine: `make demo` (the main job) and `make test`.
SHELL := /bin/bash
.SHELLFLAGS := -eo pipefail -c
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
ALFRED ?= ../shared/data/alfred
export PYTHONUNBUFFERED := 1

VALID := $(ALFRED)/alfred-json_2.1.0-valid_seen.tar.xz
TRAIN := $(ALFRED)/alfred-json_2.1.0-train.tar.xz
VALID_BAGS := .cache/valid_seen_synth
RESULTS := .cache/results
HAPFI := $(VENV)/bin/hapfi

.PHONY: setup demo test lint colcon-check bench evaluate
.DEFAULT_GOAL := demo

$(STAMP): requirements.txt setup.py
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
	touch $(STAMP)

setup: $(STAMP)

## The main job: planner + player over ROS 2, the bundled bags replayed, the score table printed.
demo: setup
	$(HAPFI) demo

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

## Synthetic valid_seen episodes (all 820 annotations, 30 % with injected failures) for the visual rows.
$(VALID_BAGS): | setup
	$(HAPFI) synth --alfred-dir $(VALID) --split valid_seen --out $@ --failure-rate 0.3 --seed 1 --size 112

## Every number of the README's result tables (JSON per run in .cache/results/).
evaluate: setup $(VALID_BAGS)
	mkdir -p $(RESULTS)
	for target in location object; do \
	  for planner in film oracle-template; do \
	    $(HAPFI) evaluate --planner $$planner --navigate-target $$target --alfred-dir $(VALID) --json \
	      | tee $(RESULTS)/$$planner-$$target.txt | tail -1 > $(RESULTS)/$$planner-$$target.json; \
	  done; done
	for model in hapfi-lang hapfi-lang-object; do \
	  $(HAPFI) evaluate --checkpoint models/$$model --alfred-dir $(VALID) --json --plot $(RESULTS)/$$model.png \
	    | tee $(RESULTS)/$$model.txt | tail -1 > $(RESULTS)/$$model.json; done
	for model in hapfi-lang-synth hapfi-current hapfi-rgb-history hapfi-full; do \
	  $(HAPFI) evaluate --checkpoint models/$$model --bags $(VALID_BAGS) --json \
	    | tee $(RESULTS)/$$model-bags.txt | tail -1 > $(RESULTS)/$$model-bags.json; done
