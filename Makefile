# Two entry points for a fresh machine: `make run` (the main job) and `make test` (the test suite).
# Both create the virtual environment and install the project (torch pinned to 2.13.0, a CPU build).
VENV ?= .venv
PY := $(VENV)/bin/python
ARGS ?=

.PHONY: setup run test lint bench docs

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $@

setup: $(VENV)/.installed

run: setup
	$(VENV)/bin/lakefleet up $(ARGS)

test: setup
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q --durations=15 $(ARGS)

lint: setup
	$(VENV)/bin/ruff check .

bench: setup
	$(VENV)/bin/lakefleet bench env

# The viewer screenshots and figures in docs/ (needs Chromium and a screenshot tool: see deploy/screenshots.py)
docs: setup
	$(PY) -m deploy.screenshots --out docs $(ARGS)
