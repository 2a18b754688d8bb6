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
RENDER_VERSION := $(shell sed -n 's/^RENDER_VERSION = \([0-9]*\).*/\1/p' hapfi_ros/alfred/render.py)
## The Table 1 protocol: 150 valid_seen episodes, failures in half of them, rendered per seed (300 px, and
## 112 px for seed 11); the folder names carry the renderer's version, so stale renders are never reused.
PROTOCOL := .cache/protocol-r$(RENDER_VERSION)
PROTOCOL_SEEDS := 11 12 13
RESULTS := .cache/results
HAPFI := $(VENV)/bin/hapfi
## The real ROS 2 tools for the pip-only machines (ros2 CLI, launch, vision_msgs): `make ros-tools`, then
## `source .ros-ws/setup.bash`. The tests that use them skip with a reason where the folder is missing.
ROS_TOOLS ?= ../shared/ros
export HAPFI_ROS_TOOLS := $(abspath $(ROS_TOOLS))

.PHONY: setup demo test lint colcon-check ros-tools bench evaluate
.DEFAULT_GOAL := demo

$(STAMP): requirements.txt setup.py
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
	touch $(STAMP)

setup: $(STAMP)

## The main job: planner + player over ROS 2, the bundled bags (every 5th episode of the Table 1 protocol)
## replayed, the score table printed; then the same planner closed loop through the bundled episodes
## (alfred_sim, failures injected), tasks completed; both beside the full protocol's figures (about a minute).
demo: setup
	$(HAPFI) demo

lint: setup
	$(VENV)/bin/ruff check .

colcon-check: setup
	bash test/colcon_check.sh

## .venv + .ros-ws/: the ros2 command, launch, vision_msgs and this checkout's package (fast when nothing changed).
ros-tools: setup
	bash test/ros_tools.sh

## ros-tools only where $(ROS_TOOLS) exists: without it the tests of the ros2 CLI and launch skip.
test: setup $(if $(wildcard $(ROS_TOOLS)/wheels),ros-tools)
	@[ -d $(ROS_TOOLS)/wheels ] || echo "make test: $(ROS_TOOLS) not found: the ros2 CLI and launch tests skip"
	$(VENV)/bin/ruff check .
	$(PY) -m pytest
	bash test/colcon_check.sh

bench: setup
	$(PY) benchmarks/run_all.py

$(PROTOCOL)/seed%: | setup
	$(HAPFI) synth --alfred-dir $(VALID) --split valid_seen --out $@ --limit 150 --failure-rate 0.5 --seed $*

$(PROTOCOL)/size112: | setup
	$(HAPFI) synth --alfred-dir $(VALID) --split valid_seen --out $@ --limit 150 --failure-rate 0.5 --seed 11 \
	  --size 112

VISUAL_ROWS := hapfi-lang-synth hapfi-current hapfi-rgb-history hapfi-boxes hapfi-full

## Every number of the README's result tables (JSON per run in .cache/results/).
evaluate: setup $(foreach seed,$(PROTOCOL_SEEDS),$(PROTOCOL)/seed$(seed)) $(PROTOCOL)/size112
	mkdir -p $(RESULTS)
	for target in location object; do \
	  for planner in film oracle-template; do for alignment in history index; do \
	    $(HAPFI) evaluate --planner $$planner --alignment $$alignment --navigate-target $$target \
	      --alfred-dir $(VALID) --json | tee $(RESULTS)/$$planner-$$alignment-$$target.txt \
	      | tail -1 > $(RESULTS)/$$planner-$$alignment-$$target.json; \
	  done; done; done
	for model in hapfi-lang hapfi-lang-object; do \
	  $(HAPFI) evaluate --checkpoint models/$$model --alfred-dir $(VALID) --json --plot $(RESULTS)/$$model.png \
	    | tee $(RESULTS)/$$model.txt | tail -1 > $(RESULTS)/$$model.json; done
	for model in $(VISUAL_ROWS); do \
	  for bags in $(foreach seed,$(PROTOCOL_SEEDS),seed$(seed)) size112; do \
	    $(HAPFI) evaluate --checkpoint models/$$model --bags $(PROTOCOL)/$$bags --json \
	      | tee $(RESULTS)/$$model-$$bags.txt | tail -1 > $(RESULTS)/$$model-$$bags.json; done; \
	  $(HAPFI) evaluate --checkpoint models/$$model --bags $(PROTOCOL)/seed11 --json --ablate frames \
	    | tee $(RESULTS)/$$model-seed11-ablate.txt | tail -1 > $(RESULTS)/$$model-seed11-ablate.json; done
	$(PY) benchmarks/table1.py $(RESULTS)
