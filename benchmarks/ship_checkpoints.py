"""Package trained runs as the repository's shipped checkpoints, with provenance and figures.

    make checkpoints                                          # collect, train, then this step
    python -m benchmarks.ship_checkpoints --runs runs/ship --out checkpoints [--names ...]

For every name, ``RUNS/<name>/best`` (config.json + model.safetensors, normaliser inside the
config) is copied to ``OUT/<name>/``, and ``OUT/<name>/provenance.json`` records where it comes
from: the command, the training command, the commit and the time it was trained at, the
training data (collection commands, data seed, the files' sha256), the training time, the
epochs and the best epoch's validation figures, and the **reproduce figures**: the checkpoint
evaluated on a small set collected afresh by a fixed command (``REPRODUCE``, 24 unseen-corner
trials of the control preset, seed 1), which ``tests/test_shipped_checkpoints.py`` collects
again and checks within ``TOLERANCE``.

Reproduce figures (``figures``): ``scene_mae`` / ``tactile_mae`` of the prior rollout over
the whole trial from its first ``c`` frames (the training's validation measure,
``WorldModel.evaluate_batch``, seed 0), and the pose-change readout's error against the true
object pose at steps 1, 5 and 10 with persistence's next to it
(``worldmodel.evaluation.belief``; cm / deg).
"""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from core.cli import UsageError, cli_main, option
from core.io import sha256_file, write_json
from envs.collect import main as collect_main
from worldmodel import checkpoint
from worldmodel.data.commanded import pose_input_of
from worldmodel.evaluation.belief import load_whole_trials, pose_change_errors

PROG = "ship_checkpoints"

NAMES = ("svg", "spots", "actp")
# The reproduce set: collected by `python -m envs.collect` with these arguments.
REPRODUCE = [
    "--scenario", "visually_identical", "--split", "test_unseen", "--preset", "control",
    "--episodes", "24", "--seed", "1", "--workers", "1",
]  # fmt: skip
TOLERANCE = {"rel": 0.02, "abs": 1e-4}  # per figure: |got - recorded| <= abs + rel * |recorded|
STEPS = (1, 5, 10)
COMMAND = "make checkpoints"

__all__ = ["COMMAND", "NAMES", "REPRODUCE", "TOLERANCE", "collect_reproduce_set", "figures"]


def collect_reproduce_set(out: Path) -> Path:
    """Collect the reproduce set into ``out`` (resumes; the same trials on every machine)."""
    rc = collect_main([*REPRODUCE, "--out", str(out), "--no-progress"])
    if rc != 0:
        raise RuntimeError(f"collecting the reproduce set failed (exit {rc})")
    return out / "visually_identical" / "test_unseen"


def figures(checkpoint_dir: Path, data: Path, threads: int = 2) -> dict[str, float]:
    """The recorded figures of one checkpoint on ``data`` (see the module doc)."""
    torch.set_num_threads(threads)
    model, norm, _ = checkpoint.load(checkpoint_dir)
    model.eval()
    batches, _ = load_whole_trials([data], model.context, norm, pose_input=pose_input_of(model))
    out: dict[str, float] = {}
    sums: dict[str, float] = {}
    n = 0
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for b in batches:
            for k, v in model.evaluate_batch(b, generator=g).items():
                sums[k] = sums.get(k, 0.0) + v * b["pose"].shape[0]
            n += b["pose"].shape[0]
    out.update({k: v / n for k, v in sums.items()})
    if getattr(model, "predicts_pose_change", False):
        e = pose_change_errors(model, batches, horizon=max(STEPS), every=4, seed=0)
        for s in STEPS:
            out[f"pose_change_cm_step{s}"] = 100 * float(e["pos"][:, s - 1].mean())
            out[f"pose_change_deg_step{s}"] = float(e["yaw"][:, s - 1].mean())
            out[f"still_cm_step{s}"] = 100 * float(e["pos_still"][:, s - 1].mean())
            out[f"still_deg_step{s}"] = float(e["yaw_still"][:, s - 1].mean())
    return out


def within_tolerance(got: float, recorded: float) -> bool:
    return abs(got - recorded) <= TOLERANCE["abs"] + TOLERANCE["rel"] * abs(recorded)


def training_command(run: dict[str, Any]) -> str:
    """The ``worldmodel.train`` command line of a run (from its saved run config)."""
    parts = ["python -m worldmodel.train", f"--model {run['model']}", f"--preset {run['preset']}"]
    parts += [f"--data {' '.join(run['data'])}", f"--out {run['out']}"]
    parts += [f"--objective {run['objective']}", f"--pose-targets {run['pose_targets']}"]
    parts += [f"--set {k}={json.dumps(v)}" for k, v in sorted(run["overrides"].items())]
    for k in ("batch_size", "epochs", "patience", "seed", "threads", "stride"):
        parts.append(f"--{k.replace('_', '-')} {run[k]}")
    if run.get("tactile_scaling", "peak") != "peak":
        parts.append(f"--tactile-scaling {run['tactile_scaling']}")
    return " ".join(parts)


def provenance(name: str, run_dir: Path, repro: dict[str, float]) -> dict[str, Any]:
    meta = json.loads((run_dir / "best" / "config.json").read_text())
    extra = meta["extra"]
    hist = json.loads((run_dir / "history.json").read_text())
    epochs = hist["epochs"]
    run = extra["run"]
    data = extra["fingerprint"]["data"]
    return {
        "name": name,
        "model": meta["model"],
        "parameters": extra.get("parameters"),
        "command": COMMAND,
        "training_command": training_command(run),
        "git_commit": extra.get("git_commit"),
        "trained_until": dt.datetime.fromtimestamp(
            (run_dir / "best" / "model.safetensors").stat().st_mtime, dt.UTC
        ).isoformat(timespec="seconds"),
        "packaged": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, torch threads "
        f"{run['threads']} (SVG and SPOTS trained side by side)",
        "torch": meta.get("torch_version"),
        "data": {
            "collect": [
                "python -m envs.collect --scenario visually_identical --split train "
                "--preset control --workers 2 --seed 0 --out runs/ship/data"
            ],
            "data_seed": data["data_seed"],
            "trials": {"train": extra["n_train_windows"], "val": extra["n_val_windows"]},
            "files": data["files"],
        },
        "training": {
            "seconds": float(epochs[-1]["time_s"]),
            "epochs": len(epochs),
            "best_epoch": extra["epoch"],
            "steps": extra["global_step"],
        },
        "validation": extra["val"],
        "reproduce": {
            "collect": "python -m envs.collect " + " ".join(REPRODUCE) + " --out DIR",
            "figures": repro,
            "tolerance": TOLERANCE,
        },
        "files": {
            f: sha256_file(run_dir / "best" / f) for f in ("config.json", "model.safetensors")
        },
    }


def _replace_dir(src: Path, dst: Path) -> None:
    """Move the finished folder ``src`` to ``dst``, replacing an older one."""
    old = dst.with_name(f".{dst.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    if dst.exists():
        dst.rename(old)
    src.rename(dst)
    shutil.rmtree(old, ignore_errors=True)


def ship(runs: Path, out: Path, names: list[str], threads: int = 2) -> dict[str, Any]:
    missing = [n for n in names if not (runs / n / "best" / "config.json").is_file()]
    if missing:
        raise UsageError(f"no trained run for {missing} in {runs} (run `make checkpoint-runs`)")
    shipped = {}
    with tempfile.TemporaryDirectory() as tmp:
        data = collect_reproduce_set(Path(tmp))
        for name in names:
            src = runs / name / "best"
            repro = figures(src, data, threads)
            prov = provenance(name, runs / name, repro)
            out.mkdir(parents=True, exist_ok=True)
            part = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=out))
            try:  # the folder appears whole or not at all
                for f in ("config.json", "model.safetensors"):
                    shutil.copy2(src / f, part / f)
                shutil.copy2(runs / name / "history.csv", part / "history.csv")
                write_json(part / "provenance.json", prov)
                _replace_dir(part, out / name)
            finally:
                shutil.rmtree(part, ignore_errors=True)
            shipped[name] = prov
            print(f"{name}: {json.dumps(repro, indent=None)}")
    return shipped


@dataclass
class ShipConfig:
    """Where the trained runs are, where the shipped checkpoints go, and which."""

    runs: Path = option(Path("runs/ship"), help="trained run folders")
    out: Path = option(Path("checkpoints"), help="shipped folder")
    names: list[str] = option(
        default_factory=lambda: list(NAMES), help="runs to ship", choices=NAMES, nargs="+"
    )
    threads: int = option(2, help="torch threads of the reproduce figures")

    def __post_init__(self) -> None:
        if self.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {self.threads}")


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    return cli_main(
        ShipConfig,
        lambda cfg: ship(cfg.runs, cfg.out, cfg.names, cfg.threads),
        argv,
        prog=PROG,
        description=__doc__,
        resumable=False,  # the reproduce set is collected into a temporary folder
    )


if __name__ == "__main__":
    sys.exit(main())
