"""Accuracy of a checkpoint's object-pose readout over the horizon, latent vs pixel rollout.

    python benchmarks/readout_accuracy.py runs/spots/best data/visually_identical/test_unseen
        [--stride 8] [--seed 0] [--json out.json]

For every window (context c, horizon h) of the trials, the model rolls out with its learned
prior twice: in latent mode (``decode=False``, the planner's fast path) and in pixel mode
(decoding each frame and encoding it again), and its pose readout is compared with the
simulator's true pose of the target object (the files' ``object_pose`` ground truth, used here
for evaluation only). The reference row "object stands still" repeats the last context pose.
A checkpoint with a trained pose-change readout (``delta_readout``, training for control) adds
the row "pose change (belief)": the context filtered by the belief API
(``WorldModel.rollout_belief``), the predicted change added to the last observed true pose
(the controller adds it to its marker estimate). ``--horizon`` evaluates more steps than the
model's training horizon (e.g. 10). Prints position error (cm) and yaw error (deg) per step.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from core.cli import UsageError, cli_main, option
from core.io import check_writable, write_json
from worldmodel import checkpoint
from worldmodel.data import PushDataset
from worldmodel.data.commanded import pose_input_of

PROG = "readout_accuracy"


@dataclass
class ReadoutConfig:
    """The checkpoint, the trials and the windows to score."""

    checkpoint: Path = option(help="checkpoint directory", positional=True)
    data: list[Path] = option(help="HDF5 files or directories", positional=True)
    stride: int = option(8, help="window stride")
    batch_size: int = option(32, help="windows per batch")
    seed: int = option(0, help="seed of the prior's samples")
    threads: int = option(1, help="torch threads")
    horizon: int | None = option(None, help="steps after the context (default: model's)")
    json: Path | None = option(None, help="also write the rows here (JSON)")

    def __post_init__(self) -> None:
        for name in ("stride", "batch_size", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}"
                )
        if self.horizon is not None and self.horizon < 1:
            raise ValueError(f"--horizon must be >= 1, got {self.horizon}")
        if not (Path(self.checkpoint) / "config.json").is_file():
            raise ValueError(
                f"checkpoint {self.checkpoint}: not a checkpoint directory (no config.json)"
            )


def _yaw_err(a, b):
    return (a - b).add(math.pi).remainder(2 * math.pi).sub(math.pi).abs()


def run(a: ReadoutConfig) -> dict:
    """Score the readout per step on every window; print the table and return the rows."""
    if a.json is not None:
        try:
            check_writable(a.json, "--json")
        except ValueError as e:
            raise UsageError(str(e)) from None
    torch.set_num_threads(a.threads)
    model, norm, _ = checkpoint.load(a.checkpoint)
    change = bool(getattr(model, "predicts_pose_change", False))
    if not model.predicts_object_pose and not change:
        raise UsageError(
            f"{a.checkpoint} has no trained object-pose readout (predicts_object_pose)"
        )
    c, h = model.context, a.horizon or model.horizon
    ds = PushDataset(
        [str(p) for p in a.data], context=c, horizon=h, stride=a.stride, split="all",
        normalizer=norm, ground_truth=True, pose_input=pose_input_of(model),
    )  # fmt: skip
    rows = (("latent", "pixel") if model.predicts_object_pose else ()) + (
        ("change",) if change else ()
    )
    rows = (*rows, "still")
    pos = {k: torch.zeros(h, dtype=torch.float64) for k in rows}
    yaw = {k: torch.zeros(h, dtype=torch.float64) for k in rows}
    n = 0
    model.eval()
    for b in tqdm(DataLoader(ds, batch_size=a.batch_size), desc="windows", unit="batch"):
        true = b["target_pose"][:, c:].double()  # (B, h, 3) x, y, yaw
        last = b["target_pose"][:, c - 1 : c].double()
        if change:
            g = torch.Generator().manual_seed(a.seed)
            d = model.rollout_belief(b, generator=g)["pose_change"].double()
            p = last + d
            pos["change"] += (p[..., :2] - true[..., :2]).norm(dim=-1).sum(0)
            yaw["change"] += _yaw_err(p[..., 2], true[..., 2]).sum(0)
        for mode, decode in (("latent", False), ("pixel", True)):
            if mode not in rows:
                continue
            g = torch.Generator().manual_seed(a.seed)
            with torch.inference_mode():
                p = model.rollout(b, decode=decode, generator=g)["object_pose"].double()
            pos[mode] += (p[..., :2] - true[..., :2]).norm(dim=-1).sum(0)
            yaw[mode] += _yaw_err(torch.atan2(p[..., 3], p[..., 2]), true[..., 2]).sum(0)
        pos["still"] += (last[..., :2] - true[..., :2]).norm(dim=-1).sum(0)
        yaw["still"] += _yaw_err(last[..., 2], true[..., 2]).sum(0)
        n += true.shape[0]
    result = {
        k: {
            "pos_err_cm": [100 * float(v) / n for v in pos[k]],
            "yaw_err_deg": [math.degrees(float(v) / n) for v in yaw[k]],
        }
        for k in rows
    }
    names = {
        "latent": "latent (fast path)",
        "pixel": "pixel (exact)",
        "change": "pose change (belief)",
        "still": "object stands still",
    }
    print(f"{a.checkpoint}: {n} windows, readout vs true pose, cm / deg per step")
    print("| rollout | " + " | ".join(f"step {i + 1}" for i in range(h)) + " |")
    print("|---" * (h + 1) + "|")
    for k in rows:
        cells = [
            f"{p:.2f} / {y:.1f}"
            for p, y in zip(result[k]["pos_err_cm"], result[k]["yaw_err_deg"], strict=True)
        ]
        print(f"| {names[k]} | " + " | ".join(cells) + " |")
    out = {"checkpoint": str(a.checkpoint), "windows": n, "seed": a.seed, "rows": result}
    if a.json:
        write_json(a.json, out)
    return out


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    return cli_main(ReadoutConfig, run, argv, prog=PROG, description=__doc__, resumable=False)


if __name__ == "__main__":
    sys.exit(main())
