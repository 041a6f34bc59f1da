# Every target does its own setup: a fresh clone needs only `make bench` or `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml constraints.txt | cksum | cut -d' ' -f1)
export MUJOCO_GL ?= egl

.PHONY: setup bench test lint format clean checkpoints checkpoint-runs rl-baselines

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first and pinned: the constraints file keeps pip on the CPU wheel.
	$(PY) -m pip install --quiet -c constraints.txt torch
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev,rl]'
	rm -f $(VENV)/.installed-* && touch $@

setup: $(STAMP)

# The main job: the push-to-goal benchmark with its default settings. Finished episodes are
# cached in results/.cache/push_to_goal/ (keyed by config, checkpoints and code): after an
# interruption, `make bench` again resumes.
bench: $(STAMP)
	$(PY) benchmarks/push_to_goal.py --json results/push_to_goal.json --csv results/push_to_goal.csv --plots results/plots --gif results/gifs

# The test suite: lint, format check, pytest without the slow marker, then the tests marked
# numerics (results compared with stored ones) again under other CPU kernels than this
# machine's: ATen's default, numpy without the SIMD loops it dispatches at run time (those
# this CPU has), OpenBLAS' Nehalem, MKL's SSE4.2 and oneDNN's SSE4.1 kernels. No CPU with AVX2
# picks that mix by itself and every x86-64-v2 CPU (numpy's baseline) can run it, so a result
# that depends on the CPU fails here before another machine finds it: the old hash and
# exact-figure tests fail under it on the Intel Xeon as they did on the AMD EPYC
# (docs/experiments/2026-12-18-cross-cpu-tolerances.md).
NUMERICS_ENV := ATEN_CPU_CAPABILITY=default OPENBLAS_CORETYPE=Nehalem \
	MKL_ENABLE_INSTRUCTIONS=SSE4_2 ONEDNN_MAX_CPU_ISA=SSE41
NPY_DISPATCHED := from numpy._core._multiarray_umath import __cpu_dispatch__ as d, \
	__cpu_features__ as f; print(" ".join(x for x in d if f.get(x)))
test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest
	NPY_DISABLE_CPU_FEATURES="$$($(PY) -c '$(NPY_DISPATCHED)')" $(NUMERICS_ENV) \
		$(PY) -m pytest -m 'numerics and not slow'

lint: $(STAMP)
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

# The shipped world-model checkpoints (checkpoints/svg, spots, actp): collect the control data,
# train the three (SVG and SPOTS side by side, one thread each), then package the best epochs
# with their provenance and validation figures. Rerunning resumes: collection skips finished
# shards, training continues from runs/ship/<name>/last.
SHIP := runs/ship
SHIP_TRAIN := --preset small --data $(SHIP)/data/visually_identical/train --objective control \
	--pose-targets ground-truth --set delta_readout=true --batch-size 16 --epochs 20 --patience 1000 \
	--seed 0 --resume
# SVG and SPOTS decode frames through a copy mask over the last frame (docs/experiments/
# 2026-12-16-masked-scene-decoder.md); ACTP has no scene decoder.
SHIP_SCENE := --set scene_output=masked
checkpoint-runs: $(STAMP)
	$(PY) -m envs.collect --scenario visually_identical --split train --preset control --workers 2 --seed 0 --out $(SHIP)/data
	$(PY) -m envs.collect --scenario visually_identical --split test_unseen --preset control --workers 2 --seed 0 --out $(SHIP)/data
	$(PY) -m worldmodel.train --model svg $(SHIP_TRAIN) $(SHIP_SCENE) --threads 1 --out $(SHIP)/svg > $(SHIP)/svg.log 2>&1 & pid=$$!; \
	$(PY) -m worldmodel.train --model spots $(SHIP_TRAIN) $(SHIP_SCENE) --threads 1 --out $(SHIP)/spots > $(SHIP)/spots.log 2>&1; rc=$$?; \
	wait $$pid && test $$rc -eq 0
	$(PY) -m worldmodel.train --model actp $(SHIP_TRAIN) --threads 2 --out $(SHIP)/actp > $(SHIP)/actp.log 2>&1

checkpoints: checkpoint-runs
	$(PY) -m benchmarks.ship_checkpoints --runs $(SHIP) --out checkpoints

# The shipped RL baselines (checkpoints/rl/tqc, sac, ppo): the three runs of docs/rl.md, TQC and
# SAC side by side (one thread each), then PPO; each ships its best evaluation's policy. A rerun
# resumes each run from its last evaluation and only ships finished ones.
RL := runs/rl
rl-baselines: $(STAMP)
	mkdir -p $(RL)
	$(PY) benchmarks/train_rl.py --algo tqc --steps 70000 --seed 0 --out $(RL)/tqc --ship checkpoints/rl/tqc > $(RL)/tqc.log 2>&1 & pid=$$!; \
	$(PY) benchmarks/train_rl.py --algo sac --steps 55000 --seed 0 --out $(RL)/sac --ship checkpoints/rl/sac > $(RL)/sac.log 2>&1; rc=$$?; \
	wait $$pid && test $$rc -eq 0
	$(PY) benchmarks/train_rl.py --algo ppo --steps 200000 --learning-rate 3e-4 --seed 0 --out $(RL)/ppo --ship checkpoints/rl/ppo > $(RL)/ppo.log 2>&1

# The household experiment (issue 26, docs/worldmodel.md#household): household data (2,000
# training trials, the paper's 250 + 250 seen / unseen test clusters), the seven predictors at
# the small preset (SVG and SPOTS over 3 seeds) two at a time with one thread each, the paper's
# evaluation with paired intervals (results/household/), then checkpoints/household/svg, spots,
# actp. Every step skips what is done: after an interruption, `make household` again resumes.
.PHONY: household
household: $(STAMP)
	$(PY) benchmarks/household.py all

clean:
	rm -rf $(VENV) results .pytest_cache
