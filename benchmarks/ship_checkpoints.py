"""Package trained runs as the repository's shipped checkpoints, with provenance and figures.

    make checkpoints                                          # collect, train, then this step
    python -m benchmarks.ship_checkpoints --runs runs/ship --out checkpoints [--names ...]

The command line ships the box set (``BOX``: ``checkpoints/svg``, ``spots``, ``actp``);
``benchmarks/household.py ship`` calls :func:`ship` with its own :class:`ShippedSet`
(``checkpoints/household/``). A set names the command that makes it, its training data's
collection commands and its reproduce set.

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
from collections.abc import Sequence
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
# What a shipped folder holds, and the size budget of a set (the box set's: <= 20 MB in all).
FILES = ("config.json", "history.csv", "model.safetensors", "provenance.json")
BUDGET_BYTES = 20 * 2**20


@dataclass(frozen=True)
class ShippedSet:
    """One set of shipped checkpoints: how it is made and on what its figures are checked.

    command: the command that makes the set (provenance ``command``); collect: the training
    data's collection commands; reproduce: the ``python -m envs.collect`` arguments of the
    reproduce set (they must name ``--scenario`` and ``--split``); trained: how the runs
    shared the machine (appended to provenance ``machine``); budget_bytes: the set's size
    budget; rel_tolerance: the relative part of the set's reproduce tolerance
    (``tolerance``; the absolute part is ``TOLERANCE``'s), measured across CPU kernels.
    """

    command: str
    collect: tuple[str, ...]
    reproduce: tuple[str, ...]
    trained: str
    budget_bytes: int = BUDGET_BYTES
    rel_tolerance: float = TOLERANCE["rel"]

    @property
    def tolerance(self) -> dict[str, float]:
        """Per figure: |got - recorded| <= abs + rel * |recorded| (provenance records it)."""
        return {"rel": self.rel_tolerance, "abs": TOLERANCE["abs"]}

    def __post_init__(self) -> None:
        for flag in ("--scenario", "--split"):
            if flag not in self.reproduce[:-1]:
                raise ValueError(f"reproduce arguments {list(self.reproduce)} lack {flag} VALUE")

    def _arg(self, flag: str) -> str:
        return self.reproduce[self.reproduce.index(flag) + 1]

    def reproduce_dir(self, out: Path) -> Path:
        """Where ``collect_reproduce_set(out, self)`` puts the trials: OUT/<scenario>/<split>."""
        return out / self._arg("--scenario") / self._arg("--split")

    @property
    def reproduce_command(self) -> str:
        """The reproduce set's collection command, as provenance records it."""
        return "python -m envs.collect " + " ".join(self.reproduce) + " --out DIR"


# The box set: checkpoints/svg, spots, actp (`make checkpoints`).
BOX = ShippedSet(
    command=COMMAND,
    collect=(
        "python -m envs.collect --scenario visually_identical --split train "
        "--preset control --workers 2 --seed 0 --out runs/ship/data",
    ),
    reproduce=tuple(REPRODUCE),
    trained="SVG and SPOTS trained side by side",
)

__all__ = [
    "BOX",
    "BUDGET_BYTES",
    "COMMAND",
    "FILES",
    "NAMES",
    "REPRODUCE",
    "TOLERANCE",
    "ShippedSet",
    "collect_reproduce_set",
    "figures",
    "folder_problems",
    "ship",
    "shipped_problems",
]


def collect_reproduce_set(out: Path, shipped: ShippedSet = BOX) -> Path:
    """Collect the set's reproduce set into ``out`` (resumes; the same trials on every
    machine); returns its folder."""
    rc = collect_main([*shipped.reproduce, "--out", str(out), "--no-progress"])
    if rc != 0:
        raise RuntimeError(f"collecting the reproduce set failed (exit {rc})")
    return shipped.reproduce_dir(out)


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


def within_tolerance(got: float, recorded: float, tolerance: dict = TOLERANCE) -> bool:
    return abs(got - recorded) <= tolerance["abs"] + tolerance["rel"] * abs(recorded)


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


def provenance(
    name: str, run_dir: Path, repro: dict[str, float], shipped: ShippedSet = BOX
) -> dict[str, Any]:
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
        "command": shipped.command,
        "training_command": training_command(run),
        "git_commit": extra.get("git_commit"),
        "trained_until": dt.datetime.fromtimestamp(
            (run_dir / "best" / "model.safetensors").stat().st_mtime, dt.UTC
        ).isoformat(timespec="seconds"),
        "packaged": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, torch threads "
        f"{run['threads']} ({shipped.trained})",
        "torch": meta.get("torch_version"),
        "data": {
            "collect": list(shipped.collect),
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
            "collect": shipped.reproduce_command,
            "figures": repro,
            "tolerance": shipped.tolerance,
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


def ship(
    runs: Path,
    out: Path,
    names: Sequence[str],
    threads: int = 2,
    shipped: ShippedSet = BOX,
    train_hint: str = "make checkpoint-runs",
) -> dict[str, Any]:
    """Package ``RUNS/<name>/best`` as ``OUT/<name>/`` for every name (see the module doc);
    returns each name's provenance. train_hint: the command a missing run asks for."""
    missing = [n for n in names if not (runs / n / "best" / "config.json").is_file()]
    if missing:
        raise UsageError(f"no trained run for {missing} in {runs} (run `{train_hint}`)")
    done = {}
    with tempfile.TemporaryDirectory() as tmp:
        data = collect_reproduce_set(Path(tmp), shipped)
        for name in names:
            src = runs / name / "best"
            repro = figures(src, data, threads)
            prov = provenance(name, runs / name, repro, shipped)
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
            done[name] = prov
            print(f"{name}: {json.dumps(repro, indent=None)}")
    return done


def folder_problems(root: Path, names: Sequence[str], shipped: ShippedSet = BOX) -> list[str]:
    """What is wrong with the shipped folders ``ROOT/<name>``: files other than ``FILES``, a
    total size over the set's budget. Empty when complete."""
    problems, total = [], 0
    for name in names:
        d = root / name
        held = sorted(p.name for p in d.iterdir()) if d.is_dir() else []
        if held != sorted(FILES):
            problems.append(f"{d}: holds {held}, expected {sorted(FILES)}")
        total += sum(p.stat().st_size for p in d.iterdir() if p.is_file()) if held else 0
    if total > shipped.budget_bytes:
        problems.append(f"{root}: {total} bytes in all, over the budget of {shipped.budget_bytes}")
    return problems


def shipped_problems(
    d: Path, name: str, data: Path, shipped: ShippedSet = BOX, threads: int = 1
) -> list[str]:
    """Every way the shipped checkpoint ``d`` fails its provenance: it loads (config checksum,
    weights' sha256) as model ``name``, its files' recorded sha256 hold, the provenance is
    complete (commands, commit, data seed 0, training time) and names the set's reproduce
    command and ``TOLERANCE``, it predicts the pose change (and images, but for ACTP), and its
    figures on the reproduce set ``data`` are its recorded ones within ``TOLERANCE``. Empty
    when it reproduces."""
    prov = json.loads((d / "provenance.json").read_text())
    model, _, meta = checkpoint.load(d)  # raises CheckpointError on a damaged checkpoint
    problems = []
    if not meta["model"] == prov["model"] == name:
        problems.append(f"model: checkpoint {meta['model']!r}, provenance {prov['model']!r}")
    problems += [
        f"{f}: sha256 differs from provenance"
        for f, digest in prov["files"].items()
        if sha256_file(d / f) != digest
    ]
    keys = ("command", "training_command", "git_commit", "trained_until", "data")
    problems += [f"provenance {k!r} is empty" for k in keys if not prov.get(k)]
    if prov["data"]["data_seed"] != 0 or not prov["training"]["seconds"] > 0:
        problems.append(f"data seed {prov['data']['data_seed']}, {prov['training']} trained")
    if prov["reproduce"]["tolerance"] != shipped.tolerance:
        problems.append(f"tolerance {prov['reproduce']['tolerance']}, not {shipped.tolerance}")
    if prov["reproduce"]["collect"] != shipped.reproduce_command:
        problems.append(f"reproduce set {prov['reproduce']['collect']!r}, not this set's")
    if name != "actp" and not model.predicts_images:
        problems.append("predicts no images")
    if not model.predicts_pose_change:
        problems.append("predicts no pose change")
    got = figures(d, data, threads=threads)
    want = prov["reproduce"]["figures"]
    if set(got) != set(want):
        problems.append(f"figures {sorted(got)}, recorded {sorted(want)}")
    bad = {k: (got[k], v) for k, v in want.items()
           if k in got and not within_tolerance(got[k], v, shipped.tolerance)}  # fmt: skip
    if bad:
        problems.append(f"figures off their recorded values (got, recorded): {bad}")
    return problems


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
