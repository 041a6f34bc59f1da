# Every target does its own setup: a fresh clone needs only `make bench` or `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml constraints.txt | cksum | cut -d' ' -f1)
export MUJOCO_GL ?= egl

.PHONY: setup bench test lint format clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first and pinned: the constraints file keeps pip on the CPU wheel.
	$(PY) -m pip install --quiet -c constraints.txt torch
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev,rl]'
	rm -f $(VENV)/.installed-* && touch $@

setup: $(STAMP)

# The main job: the push-to-goal benchmark with its default settings. Finished episodes are
# cached in results/.cache/push_to_goal/ (keyed by config + code version): after an
# interruption, `make bench` again resumes.
bench: $(STAMP)
	$(PY) benchmarks/push_to_goal.py --json results/push_to_goal.json --csv results/push_to_goal.csv --plots results/plots --gif results/gifs

# The test suite (lint, format check, then pytest without the slow marker).
test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest

lint: $(STAMP)
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

clean:
	rm -rf $(VENV) results .pytest_cache
