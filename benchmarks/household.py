"""The paper's household experiment (issue 26) sized for a 2-core CPU: household data, the seven
predictors trained on it, the paper's evaluation on seen and unseen object clusters, and the
shipped household checkpoints.

    make household                                   # = python benchmarks/household.py all
    python benchmarks/household.py collect | train | evaluate | ship | all [options]

Steps (each skips the work that is done and complete, so rerunning any of them resumes):

- ``collect``: household training trials (clusters of ``envs.SEEN_OBJECTS``; by default the
  first ``--train-trials`` of the paper preset's 5,000, straight pushes) and the paper's test
  sets, ``test_seen`` (new clusters of seen objects) and ``test_unseen`` (clusters of
  ``envs.UNSEEN_OBJECTS``), 250 straight pushes each, into ``ROOT/data/household/<split>``
  (``python -m envs.collect``; a split's shards resume);
- ``train``: the seven predictors at the small preset with the shipped checkpoints' control
  recipe (``--objective control --pose-targets ground-truth --set delta_readout=true``, the
  scene models with ``--set scene_output=masked``), ``--multi-seed`` models (SVG, SPOTS) over
  ``--seeds`` seeds and the others at seed 0, ``--parallel`` trainings at once with one torch
  thread each (``python -m worldmodel.train ... --resume`` into ``ROOT/s<seed>/<model>``, logs
  in ``ROOT/logs/``); the longest trainings start first; ``--paper-models`` (SVG, SPOTS, ACTP)
  also with the paper's objective and architecture at seed 0 (``PAPER_RECIPE``: ``--objective
  paper``, no pose readout, no copy mask) into ``ROOT/paper/s0/<model>``, labelled
  "SVG (paper) s0", ...;
- ``evaluate``: ``python -m worldmodel.evaluate`` on each test set (both at once): 2 context +
  15 predicted frames, every checkpoint and the persistence row, no ablation, anaesthetised
  and occluded, into ``RESULTS/<split>/``; then the household table: per model (the seeds'
  per-window scores averaged) scene MAE, PSNR, SSIM and tactile MAE over i+1..15 and at i+1,
  i+5, i+15 with 95% intervals over trials, each paired per trial against persistence, between
  models (``PAIRS``) and against the model's own intact inputs (the ablations), with Student-t
  95% intervals (:func:`worldmodel.evaluation.report.paired_against`), plus the mean over seeds
  with its interval over seeds; ``RESULTS/results.json``, ``results.csv``, ``per_step.csv``,
  ``paired.csv``, ``results.md``, printed at the end;
- ``ship``: the seed-0 SVG, SPOTS and ACTP as ``CHECKPOINTS/<name>/`` with provenance and
  reproduce figures (:func:`benchmarks.ship_checkpoints.ship` with :func:`shipped_set`: 24
  unseen-cluster trials collected afresh, ``REPRODUCE``); a folder whose weights are the
  run's already is left alone.

What is done is recorded in ``ROOT/.done/<item>.json`` with the command and the digest of its
inputs; an item whose record or output differs runs again (trainings and evaluations resume
from what they left). docs/worldmodel.md#household has the protocol and its budget.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from benchmarks.provenance import machine_info
from benchmarks.ship_checkpoints import NAMES as SHIP_NAMES
from benchmarks.ship_checkpoints import ShippedSet, ship
from core.cli import UsageError, cli_main, option, parse_config
from core.io import sha256_bytes, sha256_file, write_csv, write_json, write_text
from envs.collect import main as collect_main
from worldmodel.checkpoint import read_meta
from worldmodel.evaluation.cache import fingerprint, load_partial, partial_path
from worldmodel.evaluation.config import EvalConfig, Loaded, PassResult
from worldmodel.evaluation.report import (
    group_runs,
    paired_against,
    paired_table,
    summarise,
    write_results,
)
from worldmodel.models import MODEL_NAMES

PROG = "household"
SCENARIO = "household"
TEST_SETS = ("test_seen", "test_unseen")
# The household reproduce figures move more across CPU kernels than the box set's: the
# clusters' contacts amplify the kernels' last digits. Measured 2026-12-25 on the AMD EPYC:
# recorded natively, then under `make test`'s numerics settings the largest change was 4.6%
# (ACTP's yaw error at step 5; SVG 2.4% at step 10), so the set allows 10%
# (docs/experiments/2026-12-25-household-experiment.md).
HOUSEHOLD_REL_TOLERANCE = 0.10
HORIZON = 15  # the paper evaluates 15 predicted frames (trained on 5)
STEPS = (1, 5, 15)
CONFIDENCE = 0.95
DISPLAY = {
    "svg": "SVG",
    "svg_te": "SVG-TE",
    "svtg": "SVTG",
    "spots": "SPOTS",
    "spots_small": "SPOTS-small",
    "spots_sop": "SPOTS-SOP",
    "actp": "ACTP",
    "persistence": "persistence",
}
# The shipped checkpoints' control recipe (Makefile SHIP_TRAIN) at the small preset; the scene
# models decode through the copy mask (SHIP_SCENE), ACTP has no scene decoder.
RECIPE = (
    "--preset", "small", "--objective", "control", "--pose-targets", "ground-truth",
    "--set", "delta_readout=true", "--batch-size", "16", "--patience", "1000",
)  # fmt: skip
SCENE = ("--set", "scene_output=masked")
# The paper's training at the same size and budget: its objective (scene + tactile
# reconstruction and the KL terms) on windows of 2 + 5 frames, its decoders (no copy mask), no
# pose readout. Windows start every 12 frames (3 per 40-frame trial): 1,800 x 3 x 7 = 37,800
# frames an epoch, about the control recipe's 1,800 x 20 = 36,000 (at stride 1 it would be 12x).
PAPER_RECIPE = (
    "--preset", "small", "--objective", "paper", "--batch-size", "16", "--patience", "1000",
    "--stride", "12",
)  # fmt: skip
PAPER = "paper"  # the objective of --paper-models' runs; a model's variant key is "<model>@paper"
# Single-thread time per epoch relative to SVG's (1 epoch on 40 household trials, each model
# alone, 2026-12-24, 2-core AMD EPYC: docs/worldmodel.md#household): only the order the
# trainings start in (longest first, so the two lanes end together).
COST = {"svtg": 1.57, "spots": 1.19, "spots_small": 1.10, "spots_sop": 1.09,
        "svg_te": 1.07, "svg": 1.0, "actp": 0.1}  # fmt: skip
# Model pairs compared per trial, (model, reference): the paper's claims on tactile models
# against the vision-only SVG, the SPOTS variants against SPOTS, and taxels against ACTP.
# Each model of --paper-models is also paired against its control-recipe twin, and the paper
# objective's SPOTS against its SVG and ACTP (the paper's own comparison).
PAIRS = (
    ("spots", "svg"), ("spots_small", "svg"), ("spots_sop", "svg"), ("svg_te", "svg"),
    ("svtg", "svg"), ("spots_small", "spots"), ("spots_sop", "spots"), ("svtg", "spots"),
    ("spots", "actp"), ("spots_small", "actp"), ("spots_sop", "actp"), ("svtg", "actp"),
    *((f"{m}@{PAPER}", m) for m in MODEL_NAMES),
    (f"spots@{PAPER}", f"svg@{PAPER}"), (f"spots@{PAPER}", f"actp@{PAPER}"),
)  # fmt: skip
PAIR_METRICS = ("scene_mae", "scene_psnr", "scene_ssim", "tactile_mae")
# The reproduce set of the shipped household checkpoints (python -m envs.collect arguments).
REPRODUCE = (
    "--scenario", "household", "--split", "test_unseen", "--episodes", "24", "--seed", "1",
    "--workers", "1",
)  # fmt: skip
MIN_TRAIN_TRIALS = 18  # 16 to train (one batch of the recipe's 16) + 2 to validate
STEP_NAMES = ("collect", "train", "evaluate", "ship", "all")
TRAIN_PROTOCOLS = ("straight", "varied", "exploratory")  # mirrored pairs need the box


class StepFailed(RuntimeError):
    """A collection, training or evaluation subprocess failed (its log says why)."""


@dataclass
class HouseholdConfig:
    """The household experiment: what to collect, train, evaluate and ship, and where."""

    step: Literal["collect", "train", "evaluate", "ship", "all"] = option(
        help="the step to run (all: collect, train, evaluate, ship)", positional=True
    )
    root: Path = option(Path("runs/household"), help="data, training runs, logs, done records")
    results: Path = option(Path("results/household"), help="evaluation outputs")
    checkpoints: Path = option(Path("checkpoints/household"), help="shipped checkpoints")
    train_trials: int = option(2000, help="training trials (a tenth of them validate)")
    test_trials: int = option(250, help="trials of each test set (the paper's: 250)")
    protocol: Literal["straight", "varied", "exploratory"] = option(
        "straight",
        help="push protocol of the training trials (the test sets are the paper's straight "
        "pushes); another protocol needs another --root, since a collection folder keeps one",
    )
    epochs: int = option(5, help="training epochs of every model")
    seeds: int = option(3, help="training seeds of the --multi-seed models (others: seed 0)")
    models: list[str] = option(
        default_factory=lambda: list(MODEL_NAMES), help="models to train", choices=MODEL_NAMES
    )
    multi_seed: list[str] = option(
        default_factory=lambda: ["svg", "spots"],
        help="models trained over --seeds seeds",
        choices=MODEL_NAMES,
    )
    paper_models: list[str] = option(
        default_factory=lambda: ["svg", "spots", "actp"],
        nargs="*",
        help="models also trained with the paper's objective and decoders (seed 0); none: "
        "give the flag alone",
        choices=MODEL_NAMES,
    )
    parallel: int = option(2, help="trainings and evaluations at once, one torch thread each")
    workers: int = option(2, help="collection processes")
    stride: int = option(8, help="evaluation: frames between window starts")
    plots: bool = option(True, help="evaluation figures")

    def __post_init__(self) -> None:
        self.root, self.results = Path(self.root), Path(self.results)
        self.checkpoints = Path(self.checkpoints)
        self.models, self.multi_seed = list(self.models), list(self.multi_seed)
        self.paper_models = list(self.paper_models)
        if self.step not in STEP_NAMES:
            raise ValueError(f"step {self.step!r}; allowed: {', '.join(STEP_NAMES)}")
        if self.protocol not in TRAIN_PROTOCOLS:
            raise ValueError(f"protocol {self.protocol!r}; allowed: {', '.join(TRAIN_PROTOCOLS)}")
        for name in ("epochs", "seeds", "parallel", "workers", "stride", "test_trials"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be an integer >= 1, got {v!r}")
        if not isinstance(self.train_trials, int) or self.train_trials < MIN_TRAIN_TRIALS:
            raise ValueError(
                f"--train-trials must be an integer >= {MIN_TRAIN_TRIALS} (a tenth validate, the "
                f"rest must fill one batch of 16), got {self.train_trials!r}"
            )
        fields = (
            ("models", self.models),
            ("multi-seed", self.multi_seed),
            ("paper-models", self.paper_models),
        )
        for field, names in fields:
            bad = [m for m in names if m not in MODEL_NAMES]
            if bad or len(set(names)) != len(names):
                raise ValueError(
                    f"--{field} {names}: unknown or repeated names; allowed: "
                    f"{', '.join(MODEL_NAMES)}, each once"
                )
        if not self.models:
            raise ValueError("--models: give at least one model")
        extra = [m for m in self.multi_seed if m not in self.models]
        if extra:
            raise ValueError(f"--multi-seed {extra} not among --models {self.models}")


# --- what is done ---------------------------------------------------------------------------


def folder_digest(path: Path) -> str:
    """sha256 of a collection folder's manifest and its shards' names, sizes and times: it
    changes when a shard is written, replaced or removed."""
    items = [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in sorted(path.glob("*.h5"))]
    manifest = path / "manifest.json"
    text = manifest.read_text() if manifest.is_file() else ""
    return sha256_bytes(json.dumps([text, items]).encode())


def stamp_path(cfg: HouseholdConfig, item: str) -> Path:
    return cfg.root / ".done" / f"{item}.json"


def is_done(stamp: Path, key: dict[str, Any]) -> bool:
    """Whether ``stamp`` records ``key`` (the command and its inputs' digests)."""
    try:
        return json.loads(stamp.read_text()) == json.loads(json.dumps(key))
    except (OSError, json.JSONDecodeError):
        return False


def mark_done(stamp: Path, key: dict[str, Any]) -> None:
    stamp.parent.mkdir(parents=True, exist_ok=True)
    write_json(stamp, key)


# --- collection -----------------------------------------------------------------------------


def data_dir(cfg: HouseholdConfig, split: str) -> Path:
    return cfg.root / "data" / SCENARIO / split


def collect_args(cfg: HouseholdConfig) -> dict[str, list[str]]:
    """split -> its ``python -m envs.collect`` arguments but ``--workers`` (the data do not
    depend on them)."""
    out = {}
    for split in ("train", *TEST_SETS):
        n = cfg.train_trials if split == "train" else cfg.test_trials
        args = ["--scenario", SCENARIO, "--split", split, "--episodes", str(n)]
        if split == "train" and cfg.protocol != "straight":
            args += ["--protocol", cfg.protocol]
        out[split] = [*args, "--seed", "0", "--out", str(cfg.root / "data")]
    return out


def collect_command(cfg: HouseholdConfig, split: str) -> str:
    """The collection command of ``split`` as a shell line."""
    args = [*collect_args(cfg)[split], "--workers", str(cfg.workers)]
    return shlex.join(["python", "-m", "envs.collect", *args])


def _digest(cfg: HouseholdConfig, split: str) -> str | None:
    d = data_dir(cfg, split)
    return folder_digest(d) if d.is_dir() else None


def collect_record(cfg: HouseholdConfig, split: str) -> tuple[Path, dict[str, Any]]:
    """(done record, what it must hold) of a split: its arguments and its folder's digest."""
    key = {"args": collect_args(cfg)[split], "data": _digest(cfg, split)}
    return stamp_path(cfg, f"collect_{split}"), key


def collect(cfg: HouseholdConfig) -> dict[str, str]:
    """Collect every split not recorded as complete; split -> "ran" or "skipped"."""
    status = {}
    for split, args in collect_args(cfg).items():
        stamp, key = collect_record(cfg, split)
        if key["data"] is not None and is_done(stamp, key):
            print(f"collect {split}: done, skipped ({data_dir(cfg, split)})", flush=True)
            status[split] = "skipped"
            continue
        print(f"collect {split}: {collect_command(cfg, split)}", flush=True)
        rc = collect_main([*args, "--workers", str(cfg.workers), "--no-progress"])
        if rc != 0:
            raise StepFailed(f"collecting household {split} failed (exit {rc})")
        mark_done(*collect_record(cfg, split))
        status[split] = "ran"
    return status


def require_data(cfg: HouseholdConfig, splits: Sequence[str]) -> None:
    missing = [s for s in splits if not is_done(*collect_record(cfg, s))]
    if missing:
        raise UsageError(
            f"household data {missing} not collected (or changed since) in "
            f"{cfg.root / 'data'}; run `python benchmarks/household.py collect` with the same "
            "options first"
        )


# --- subprocess jobs ------------------------------------------------------------------------


@dataclass(frozen=True)
class Job:
    """One subprocess: its command, log, output and the record that says it is done."""

    name: str
    argv: tuple[str, ...]
    log: Path
    output: Path  # exists when the job has finished
    stamp: Path
    key: dict[str, Any]

    def done(self) -> bool:
        return self.output.exists() and is_done(self.stamp, self.key)


def one_thread_env() -> dict[str, str]:
    """The environment of a side-by-side subprocess: one thread for every math library."""
    env = dict(os.environ)
    env.update({k: "1" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")})
    return env


def run_jobs(jobs: Sequence[Job], parallel: int) -> tuple[dict[str, str], list[Job]]:
    """Run the jobs not yet done, ``parallel`` at a time, in the given order; a failed job
    does not stop the others. Returns (name -> "ran" / "skipped" / "failed", failed jobs).
    On Ctrl-C the running ones get SIGINT (the trainer saves OUT/last) and are waited for."""
    status: dict[str, str] = {}
    pending = []
    for job in jobs:
        if job.done():
            print(f"{job.name}: done, skipped ({job.output})", flush=True)
            status[job.name] = "skipped"
        else:
            pending.append(job)
    running: dict[subprocess.Popen, tuple[Job, Any, float]] = {}
    failed: list[Job] = []
    env = one_thread_env()
    try:
        while pending or running:
            while pending and len(running) < parallel:
                job = pending.pop(0)
                job.log.parent.mkdir(parents=True, exist_ok=True)
                fh = open(job.log, "a")  # a resumed job appends to its log
                print(f"{job.name}: started, {shlex.join(job.argv[1:])} > {job.log}", flush=True)
                proc = subprocess.Popen(job.argv, stdout=fh, stderr=subprocess.STDOUT, env=env)
                running[proc] = (job, fh, time.monotonic())
            time.sleep(0.2)
            for proc in [p for p in running if p.poll() is not None]:
                job, fh, t0 = running.pop(proc)
                fh.close()
                secs = time.monotonic() - t0
                if proc.returncode == 0 and job.output.exists():
                    mark_done(job.stamp, job.key)
                    status[job.name] = "ran"
                    print(f"{job.name}: finished in {secs:.0f} s", flush=True)
                else:
                    status[job.name] = "failed"
                    failed.append(job)
                    tail = job.log.read_text().splitlines()[-5:]
                    print(
                        f"{job.name}: FAILED (exit {proc.returncode}) after {secs:.0f} s; "
                        f"{job.log} ends:\n  " + "\n  ".join(tail),
                        flush=True,
                    )
    except KeyboardInterrupt:
        # A Ctrl-C at the terminal reached the children too; signal those it did not reach
        # (the driver alone was interrupted), once, so that a trainer saving OUT/last is not
        # interrupted twice.
        deadline = time.monotonic() + 2.0
        while any(p.poll() is None for p in running) and time.monotonic() < deadline:
            time.sleep(0.1)
        for proc in running:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc, (_, fh, _) in running.items():
            proc.wait()
            fh.close()
        raise
    return status, failed


# --- training -------------------------------------------------------------------------------


def variant(model: str) -> tuple[str, str]:
    """A run's model key -> (model, objective): "svg" -> ("svg", "control"), "svg@paper" ->
    ("svg", "paper")."""
    name, _, objective = model.partition("@")
    return name, objective or "control"


def display(model: str) -> str:
    """A model key's table name: "SPOTS-small", "SVG (paper)", "persistence"."""
    name, objective = variant(model)
    return DISPLAY[name] + ("" if objective == "control" else f" ({objective})")


def runs_of(cfg: HouseholdConfig) -> list[tuple[str, int]]:
    """(model key, seed) of every training, longest first (``COST``; seeds in order): the
    control recipe's runs, then ``--paper-models``' as "<model>@paper" at seed 0."""
    runs = [(m, s) for m in cfg.models for s in range(cfg.seeds if m in cfg.multi_seed else 1)]
    runs += [(f"{m}@{PAPER}", 0) for m in cfg.paper_models]
    return sorted(runs, key=lambda r: (-COST[variant(r[0])[0]], r[1], r[0]))


def run_dir(cfg: HouseholdConfig, model: str, seed: int) -> Path:
    name, objective = variant(model)
    return (cfg.root if objective == "control" else cfg.root / objective) / f"s{seed}" / name


def _run_name(model: str, seed: int) -> str:
    """ "svg s0", "svg@paper s0": the job's name and (with "_") its log and record."""
    return f"{model} s{seed}"


def train_argv(cfg: HouseholdConfig, model: str, seed: int) -> list[str]:
    """The ``python -m worldmodel.train`` arguments of one training (without the interpreter)."""
    name, objective = variant(model)
    argv = ["-m", "worldmodel.train", "--model", name]
    if objective == "control":
        argv += [*RECIPE, *(SCENE if name != "actp" else ())]
    else:
        argv += PAPER_RECIPE
    argv += ["--epochs", str(cfg.epochs), "--seed", str(seed)]
    argv += ["--data", str(data_dir(cfg, "train"))]
    return [*argv, "--out", str(run_dir(cfg, model, seed)), "--threads", "1", "--no-progress"]


def train_jobs(cfg: HouseholdConfig) -> list[Job]:
    data = _digest(cfg, "train")
    jobs = []
    for model, seed in runs_of(cfg):
        argv = train_argv(cfg, model, seed)
        item = _run_name(model, seed).replace(" ", "_")
        jobs.append(
            Job(
                name=f"train {_run_name(model, seed)}",
                argv=(sys.executable, *argv, "--resume"),
                log=cfg.root / "logs" / f"train_{item}.log",
                output=run_dir(cfg, model, seed) / "best" / "config.json",
                stamp=stamp_path(cfg, f"train_{item}"),
                key={"argv": argv, "data": data},
            )
        )
    return jobs


def training_summary(cfg: HouseholdConfig) -> list[dict[str, Any]]:
    """Per finished training: epochs, the best epoch's validation figures, seconds."""
    rows = []
    for model, seed in runs_of(cfg):
        d = run_dir(cfg, model, seed)
        if not (d / "history.json").is_file() or not (d / "best" / "config.json").is_file():
            continue
        epochs = json.loads((d / "history.json").read_text())["epochs"]
        extra = read_meta(d / "best")["extra"]
        rows.append(
            {
                "model": model,
                "objective": variant(model)[1],
                "seed": seed,
                "run": str(d),
                "epochs": len(epochs),
                "best_epoch": extra["epoch"],
                "val": extra["val"],
                "seconds": float(epochs[-1]["time_s"]) if epochs else None,
                # the control objective trains on one window per trial (its whole start),
                # the paper's on every window of its length
                "train_windows": extra["n_train_windows"],
                "val_windows": extra["n_val_windows"],
            }
        )
    return rows


def train(cfg: HouseholdConfig) -> dict[str, str]:
    require_data(cfg, ["train"])
    status, failed = run_jobs(train_jobs(cfg), cfg.parallel)
    print("\n| model | seed | epochs | best epoch | val MAE | seconds |\n|---|---|---|---|---|---|")
    for r in training_summary(cfg):
        val, secs = r["val"].get("val_mae", float("nan")), r["seconds"] or 0.0
        cells = [r["model"], r["seed"], r["epochs"], r["best_epoch"], f"{val:.4f}", f"{secs:.0f}"]
        print("| " + " | ".join(map(str, cells)) + " |")
    if failed:
        raise StepFailed(
            f"{len(failed)} training(s) failed: {', '.join(j.name for j in failed)}; see their "
            "logs, then rerun `python benchmarks/household.py train` (the others are kept)"
        )
    return status


def require_runs(cfg: HouseholdConfig, runs: Sequence[tuple[str, int]]) -> None:
    by_name = {j.name: j for j in train_jobs(cfg)}
    missing = [f"{m} s{s}" for m, s in runs if not by_name[f"train {m} s{s}"].done()]
    if missing:
        raise UsageError(
            f"trainings {missing} are not finished in {cfg.root}; run "
            "`python benchmarks/household.py train` with the same options first"
        )


# --- evaluation -----------------------------------------------------------------------------


def labels_of(cfg: HouseholdConfig) -> list[tuple[str, Path]]:
    """(label, checkpoint) of every training, in ``MODEL_NAMES`` order, the control recipe's
    first: "SVG s0", ..., "SVG (paper) s0", ... (the evaluation's result cache is by position,
    so the paper runs come last and adding them keeps the others' passes)."""
    order = sorted(
        runs_of(cfg),
        key=lambda r: (variant(r[0])[1] != "control", MODEL_NAMES.index(variant(r[0])[0]), r[1]),
    )
    return [(f"{display(m)} s{s}", run_dir(cfg, m, s) / "best") for m, s in order]


def eval_argv(cfg: HouseholdConfig, split: str) -> list[str]:
    labelled = labels_of(cfg)
    argv = ["-m", "worldmodel.evaluate", "--checkpoints", *(str(p) for _, p in labelled)]
    argv += ["--labels", *(label for label, _ in labelled), "--data", str(data_dir(cfg, split))]
    argv += ["--horizon", str(HORIZON), "--stride", str(cfg.stride), "--seed", "0"]
    argv += ["--steps", *map(str, STEPS), "--ablation", "all", "--persistence"]
    argv += ["--threads", "1", "--no-progress", "--plots" if cfg.plots else "--no-plots"]
    return [*argv, "--out", str(cfg.results / split)]


def _checkpoint_digests(cfg: HouseholdConfig) -> dict[str, str]:
    return {label: sha256_file(p / "config.json") for label, p in labels_of(cfg)}


def eval_jobs(cfg: HouseholdConfig) -> list[Job]:
    ckpts = _checkpoint_digests(cfg)
    return [
        Job(
            name=f"evaluate {split}",
            argv=(sys.executable, *eval_argv(cfg, split)),
            log=cfg.root / "logs" / f"evaluate_{split}.log",
            output=cfg.results / split / "results.json",
            stamp=stamp_path(cfg, f"evaluate_{split}"),
            key={"argv": eval_argv(cfg, split), "checkpoints": ckpts, "data": _digest(cfg, split)},
        )
        for split in TEST_SETS
    ]


def load_passes(out: Path) -> tuple[dict[str, Any], list[PassResult]]:
    """The passes of a finished ``worldmodel.evaluate`` run in ``out`` (its results.json and
    the OUT/partial cache, each checked against its fingerprint)."""
    doc = json.loads((out / "results.json").read_text())
    cfg = EvalConfig(**doc["config"])
    n_windows = {(r["label"], r["ablation"]): r["n_windows"] for r in doc["results"]}
    entries = [
        (label, path, read_meta(path))
        for label, path in zip(cfg.labels, cfg.checkpoints, strict=True)
    ]
    # as worldmodel.evaluate.add_persistence records it
    entries.append(
        ("persistence", "persistence", {"model": "persistence", "files": {"persistence": 1}})
    )
    passes = []
    for i, (label, path, meta) in enumerate(entries):
        ld = Loaded(label, path, None, None, meta)
        for ablation in cfg.conditions:
            fp = fingerprint(cfg, ld, ablation, doc["context"], n_windows[label, ablation])
            res = load_partial(partial_path(out, i, label, ablation), fp, label, ablation)
            if res is None:
                raise RuntimeError(
                    f"{out}: the pass {label} [{ablation}] is missing or stale; rerun "
                    "`python benchmarks/household.py evaluate`"
                )
            passes.append(res)
    return doc, passes


def seed_mean(passes: Sequence[PassResult], label: str) -> PassResult:
    """One pass whose per-window scores are the mean over the seeds' passes (same windows)."""
    first = passes[0]
    for p in passes[1:]:
        if not (np.array_equal(p.episode, first.episode) and np.array_equal(p.start, first.start)):
            raise ValueError(f"{p.label} [{p.ablation}]: its windows differ from {first.label}'s")
    scores = {k: np.mean([p.scores[k] for p in passes], axis=0) for k in first.scores}
    return PassResult(
        label,
        first.ablation,
        scores,
        first.episode,
        first.start,
        first.activity,
        sum(p.seconds for p in passes),
    )


def model_of(label: str) -> str:
    """ "SPOTS-small s0" -> "spots_small"; "SVG (paper) s0" -> "svg@paper"; "persistence" ->
    "persistence" (the inverse of ``display``)."""
    keys = [m + suffix for m in DISPLAY for suffix in ("", f"@{PAPER}")]
    return {display(k): k for k in keys}[label.rsplit(" s", 1)[0]]


def compare(split: str, passes: Sequence[PassResult]) -> dict[str, Any]:
    """The household table of one test set from its passes (see the module doc)."""
    by: dict[tuple[str, str], list[PassResult]] = {}
    for p in passes:
        by.setdefault((model_of(p.label), p.ablation), []).append(p)
    merged = {k: seed_mean(v, display(k[0])) for k, v in by.items()}
    rows = []
    for (model, ablation), res in merged.items():
        rows.append(
            {
                "label": f"{split}/{res.label}",
                "model": model,
                "checkpoint": ";".join(p.label for p in by[model, ablation]),
                "ablation": ablation,
                "seeds": len(by[model, ablation]),
                "n_windows": len(res.episode),
                "n_trials": len(np.unique(res.episode)),
                **summarise(res, STEPS, CONFIDENCE),
            }
        )
    pairs = paired_against(list(merged.values()), "persistence", STEPS, CONFIDENCE, PAIR_METRICS)
    between = []
    for a, b in PAIRS:
        got = [r for (m, _), r in merged.items() if m in (a, b)]
        if any(m == a for m, _ in merged) and any(m == b for m, _ in merged):
            between += [
                e
                for e in paired_against(got, display(b), STEPS, CONFIDENCE, PAIR_METRICS)
                if e["label"] == display(a) and len(e) > 3
            ]
    ablations = []
    for (model, ablation), res in merged.items():
        intact = merged.get((model, "none"))
        if ablation == "none" or model == "persistence" or intact is None:
            continue
        if all(np.array_equal(res.scores[k], intact.scores[k]) for k in res.scores):
            continue  # the model does not read what the ablation removes (SVG's taxels)
        renamed = dataclasses.replace(res, label=f"{res.label} ({ablation})", ablation="none")
        for e in paired_against([renamed, intact], res.label, STEPS, CONFIDENCE, PAIR_METRICS):
            ablations.append(
                {
                    **e,
                    "label": res.label,
                    "ablation": ablation,
                    "against": "intact inputs",
                }
            )
    return {
        "rows": rows,
        "against_persistence": pairs,
        "between_models": between,
        "ablations": ablations,
    }


def over_seeds(doc: dict[str, Any]) -> list[dict[str, Any]]:
    """The models trained over several seeds: mean over seeds ± the interval over seeds."""
    rows = doc["results"]
    labels: dict[str, set[str]] = {}
    for r in rows:
        labels.setdefault(r["model"], set()).add(r["label"])
    multi = {m for m, held in labels.items() if len(held) > 1}
    grouped = group_runs([r for r in rows if r["model"] in multi], False, CONFIDENCE)
    return [{k: v for k, v in r.items() if k != "per_step"} for r in grouped]


def _at(metric: str) -> list[str]:
    """The summary keys of ``metric`` over the horizon and at every step of ``STEPS``."""
    return [metric, *(f"{metric}@{k}" for k in STEPS)]


def _cell(s: dict[str, float] | None, digits: int = 4) -> str:
    if s is None:
        return "-"
    return f"{s['mean']:.{digits}f} ± {s['ci95']:.1e}"


def _vs(e: dict[str, Any] | None, key: str) -> str:
    v = (e or {}).get(key)
    if v is None:
        return "-"
    lo, hi = v["mean"] - v["ci95"], v["mean"] + v["ci95"]
    return f"{v['mean']:+.4f} [{lo:+.4f}, {hi:+.4f}] ({100 * v['relative']:+.1f}%)"


def markdown(sets: dict[str, dict[str, Any]], seeds: dict[str, int]) -> str:
    """The household tables: scene and tactile per set, model and ablation, then the pairs."""
    span = f"i+1..{HORIZON}"
    seed_text = ", ".join(f"{display(m)} {n}" for m, n in seeds.items() if n > 1) or "none"
    lines = [
        f"**Household, scene** (2 + {HORIZON} frames; mean ± 95% CI half-width over trials; "
        f"models over several seeds ({seed_text}): their per-window scores averaged; "
        "- persistence: paired per trial, mean [95% CI] (relative))",
        "",
        f"| set | model | ablation | seeds | MAE {span} | MAE i+1 | MAE i+5 | MAE i+15 "
        f"| PSNR {span} | SSIM {span} | SSIM i+5 | MAE - persistence {span} |",
        "|" + "---|" * 12,
    ]
    tactile = [
        "",
        "**Household, taxels** (normalised units, as the paper's Table 4)",
        "",
        f"| set | model | ablation | seeds | MAE {span} | MAE i+1 | MAE i+5 | MAE i+15 "
        f"| MAE - persistence {span} |",
        "|" + "---|" * 9,
    ]
    for split, t in sets.items():
        vs = {(e["label"], e["ablation"]): e for e in t["against_persistence"]}
        for r in t["rows"]:
            s, name = r["summary"], display(r["model"])
            head = f"| {split} | {name} | {r['ablation']} | {r['seeds']} | "
            e = vs.get((name, r["ablation"]))
            if "scene_mae" in s:
                cells = [_cell(s.get(k)) for k in _at("scene_mae")]
                cells += [_cell(s.get("scene_psnr"), 2), _cell(s.get("scene_ssim"))]
                cells += [_cell(s.get("scene_ssim@5")), _vs(e, "scene_mae")]
                lines.append(head + " | ".join(cells) + " |")
            if "tactile_mae" in s:
                cells = [_cell(s.get(k)) for k in _at("tactile_mae")]
                tactile.append(head + " | ".join([*cells, _vs(e, "tactile_mae")]) + " |")
    out = "\n".join(lines + tactile) + "\n"
    for split, t in sets.items():
        for kind, title in (("between_models", "between models"), ("ablations", "ablations")):
            if t[kind]:
                out += f"\n{split}, {title}:\n\n" + paired_table(t[kind], STEPS, HORIZON)
    return out


def paired_rows(sets: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Every paired comparison as long-format CSV rows."""
    rows = []
    for split, t in sets.items():
        for kind in ("against_persistence", "between_models", "ablations"):
            for e in t[kind]:
                for metric in [k for k in e if k not in ("label", "ablation", "against")]:
                    v = e[metric]
                    rows.append(
                        {
                            "set": split,
                            "kind": kind,
                            "model": e["label"],
                            "ablation": e["ablation"],
                            "against": e["against"],
                            "metric": metric,
                            "mean": v["mean"],
                            "ci95": v["ci95"],
                            "low": v["mean"] - v["ci95"],
                            "high": v["mean"] + v["ci95"],
                            "p": v["p"],
                            "relative": v["relative"],
                            "n_trials": v["n_trials"],
                        }
                    )
    return rows


def evaluate(cfg: HouseholdConfig) -> dict[str, str]:
    """Evaluate every checkpoint on both test sets, then write and print the household table."""
    require_data(cfg, TEST_SETS)
    require_runs(cfg, runs_of(cfg))
    jobs = eval_jobs(cfg)
    status, failed = run_jobs(jobs, min(cfg.parallel, len(jobs)))
    if failed:
        raise StepFailed(
            f"evaluation failed: {', '.join(j.name for j in failed)}; see their logs, then rerun "
            "`python benchmarks/household.py evaluate` (finished passes are reused)"
        )
    inputs = {j.name: j.key for j in jobs}
    combined = cfg.results / "results.json"
    if status and all(s == "skipped" for s in status.values()) and _same_inputs(combined, inputs):
        print(f"household table: done, skipped ({combined})\n", flush=True)
        print((cfg.results / "results.md").read_text(), flush=True)
        return {**status, "table": "skipped"}
    sets, docs = {}, {}
    for split in TEST_SETS:
        docs[split], passes = load_passes(cfg.results / split)
        sets[split] = compare(split, passes)
        sets[split]["over_seeds"] = over_seeds(docs[split])
        sets[split]["trials"] = len(docs[split]["trials"])
    seeds = {m: (cfg.seeds if m in cfg.multi_seed else 1) for m in cfg.models}
    doc = {
        "what": "household experiment (issue 26), benchmarks/household.py",
        "command": driver_command(cfg),
        "protocol": {
            "collect": {s: collect_command(cfg, s) for s in collect_args(cfg)},
            "train": {
                _run_name(m, s): shlex.join(["python", *train_argv(cfg, m, s)])
                for m, s in runs_of(cfg)
            },
            "evaluate": {s: shlex.join(["python", *eval_argv(cfg, s)]) for s in TEST_SETS},
            "seeds": seeds,
            "horizon": HORIZON,
            "steps": list(STEPS),
        },
        "machine": machine_info(),
        "training": training_summary(cfg),
        "inputs": inputs,
        "note": "paired differences are model - reference: negative is lower error for MAE, "
        "lower quality for PSNR and SSIM; intervals: Student-t 95% over trials",
        "sets": {s: {k: v for k, v in t.items() if k != "rows"} for s, t in sets.items()},
    }
    rows = [r for t in sets.values() for r in t["rows"]]
    doc["rows"] = rows
    write_results(cfg.results, doc, rows)  # results.json, results.csv, per_step.csv
    write_csv(cfg.results / "paired.csv", paired_rows(sets))
    table = markdown(sets, seeds)
    write_text(cfg.results / "results.md", table)
    print("\n" + table, flush=True)
    print(f"wrote {cfg.results}/results.json, results.csv, per_step.csv, paired.csv, results.md")
    return {**status, "table": "ran"}


def _same_inputs(path: Path, inputs: dict[str, Any]) -> bool:
    try:
        return json.loads(path.read_text()).get("inputs") == json.loads(json.dumps(inputs))
    except (OSError, json.JSONDecodeError):
        return False


# --- shipping -------------------------------------------------------------------------------


def driver_command(cfg: HouseholdConfig) -> str:
    """``make household`` for the defaults, else this script's command line."""
    default = HouseholdConfig(step=cfg.step)
    flags = []
    for f in dataclasses.fields(cfg):
        v, d = getattr(cfg, f.name), getattr(default, f.name)
        if f.name == "step" or v == d:
            continue
        flag = "--" + f.name.replace("_", "-")
        if isinstance(v, bool):
            flags.append(flag if v else "--no-" + f.name.replace("_", "-"))
        else:
            flags += [flag, *(map(str, v) if isinstance(v, list) else [str(v)])]
    if not flags and cfg.step == "all":
        return "make household"
    return shlex.join(["python", "benchmarks/household.py", cfg.step, *flags])


def shipped_set(cfg: HouseholdConfig) -> ShippedSet:
    """The household checkpoints as a :class:`ShippedSet` (their provenance and reproduce set)."""
    return ShippedSet(
        command=driver_command(cfg),
        collect=(collect_command(cfg, "train"),),
        reproduce=REPRODUCE,
        trained=f"{cfg.parallel} household trainings side by side, one torch thread each",
        rel_tolerance=HOUSEHOLD_REL_TOLERANCE,
    )


def ship_household(cfg: HouseholdConfig) -> dict[str, str]:
    """Ship the seed-0 SVG, SPOTS and ACTP not yet shipped with their run's weights."""
    names = [n for n in SHIP_NAMES if n in cfg.models]
    if not names:
        print(f"ship: none of {list(SHIP_NAMES)} among --models, nothing to ship", flush=True)
        return {}
    require_runs(cfg, [(n, 0) for n in names])
    runs = cfg.root / "s0"
    status, todo = {}, []
    for name in names:
        prov = cfg.checkpoints / name / "provenance.json"
        want = sha256_file(runs / name / "best" / "model.safetensors")
        held = json.loads(prov.read_text())["files"] if prov.is_file() else {}
        if held.get("model.safetensors") == want:
            print(f"ship {name}: done, skipped ({cfg.checkpoints / name})", flush=True)
            status[name] = "skipped"
        else:
            todo.append(name)
    if todo:
        ship(
            runs,
            cfg.checkpoints,
            todo,
            threads=1,
            shipped=shipped_set(cfg),
            train_hint="python benchmarks/household.py train",
        )
        status.update({n: "ran" for n in todo})
    return status


# --- the CLI --------------------------------------------------------------------------------


def run(cfg: HouseholdConfig) -> dict[str, dict[str, str]]:
    """Run ``cfg.step`` (``all``: every step in order); step -> item -> "ran" / "skipped"."""
    steps = {"collect": collect, "train": train, "evaluate": evaluate, "ship": ship_household}
    todo = list(steps) if cfg.step == "all" else [cfg.step]
    out = {}
    for name in todo:
        t0 = time.monotonic()
        out[name] = steps[name](cfg)
        print(f"== {name}: {time.monotonic() - t0:.0f} s", flush=True)
    return out


def parse_args(argv: Sequence[str] | None = None) -> HouseholdConfig:
    """argv -> HouseholdConfig (bad values exit 2 with one line)."""
    return parse_config(HouseholdConfig, argv, prog=PROG, description=__doc__)


def _run_cli(cfg: HouseholdConfig) -> int:
    try:
        run(cfg)
    except StepFailed as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 1 when a collection, training or evaluation failed (one line
    naming it and its log), 2 for bad input (one line), 130 on Ctrl-C (rerun to resume)."""
    return cli_main(HouseholdConfig, _run_cli, argv, prog=PROG, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
