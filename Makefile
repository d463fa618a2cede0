# a2pr: the two commands of the README, and their pieces.
#   make run   set up (venv + package) and run the whole system embedded on this machine
#   make test  set up, lint (make lint: ruff + mypy) and run the test suite (what CI runs, via .ci/run)

PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.a2pr-installed

.PHONY: setup tools run lint test test-slow test-compose docs clean

setup: $(STAMP)

# pyproject.toml's ranges, resolved to constraints.txt's exact versions (what CI tests).
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt -e ".[all,dev]"
	touch $(STAMP)

# The main job, the embedded default: learner (gRPC 127.0.0.1:50051, /metrics :9101) + local Ray
# evaluators (/metrics :9102) + MCAP, an A2PR run and a TD3+BC run side by side on the
# multiple-target maze (made if missing), live progress until they end, then a picture (each
# final policy's paths, score and value error against steps), a verdict line (where each policy
# goes) and where the MCAP files and the metrics are.
run: setup
	$(BIN)/a2pr up --steps 5000 --checkpoint-every 1000 --eval-every 1000 --compare td3bc --exit-when-done

# Debian's prometheus/promtool and docker-compose for tests/deploy (a no-op when present).
tools:
	bash deploy/ci/install-tools.sh

# ruff (lint, then the formatter's check) and mypy over a2pr_core/ and services/ (pyproject.toml
# configures all three); make test runs it before pytest, so a lint or type error fails the test command.
lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

test: setup tools lint
	$(BIN)/python -m pytest -q

test-slow: setup tools
	$(BIN)/python -m pytest -q -m slow

# `docker compose up` for real (tests/deploy/test_compose_up.py; docs/deploy.md): Docker and
# debootstrap installed if missing, dockerd started if none runs, the images built, the stack up
# and checked end to end, then everything removed. Each step is logged with its time.
test-compose: setup tools
	bash deploy/ci/install-docker.sh
	$(BIN)/python -m pytest -q -s -m compose tests/deploy/test_compose_up.py

# The API reference of a2pr_core from its docstrings (pdoc), in docs/api/ (not committed);
# tests/test_api_docs.py builds it the same way and fails on an import error or a broken reference.
docs: setup
	$(BIN)/python scripts/build_api_docs.py --out docs/api

clean:
	rm -rf runs/learner
