# a2pr: the two commands of the README, and their pieces.
#   make run   set up (venv + package) and run the main job on the embedded default
#   make test  set up and run the test suite (what CI runs, via .ci/run)

PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.a2pr-installed

.PHONY: setup run test test-slow clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e ".[dev]"
	touch $(STAMP)

# The main job: a short A2PR training on a small dataset it makes itself, with a progress
# bar, checkpoints and the final normalized score.
run: setup
	$(BIN)/a2pr train --algo a2pr --task hopper-random --dataset hopper-random --dataset-size 50000 \
		--steps 5000 --eval-every 2500 --checkpoint-every 2500 --eval-episodes 5 --out runs/quickstart

test: setup
	$(BIN)/python -m pytest -q

test-slow: setup
	$(BIN)/python -m pytest -q -m slow

clean:
	rm -rf runs/quickstart
