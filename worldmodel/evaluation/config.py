"""Evaluation settings and records: ``EvalConfig`` declares each CLI option once."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch

from core.cli import option
from core.devices import DEVICE_PATTERN, resolve_device

ABLATIONS = ("none", "anaesthetised", "occluded")
SCENE_METRICS = ("scene_mae", "scene_mse", "scene_psnr", "scene_ssim")
TACTILE_METRICS = ("tactile_mae", "tactile_mae_n")
METRICS = SCENE_METRICS + TACTILE_METRICS
METRIC_TITLES = {
    "scene_mae": "MAE",
    "scene_mse": "MSE",
    "scene_psnr": "PSNR (dB)",
    "scene_ssim": "SSIM",
    "tactile_mae": "tactile MAE",
    "tactile_mae_n": "tactile MAE (N)",
}
HIGHER_IS_BETTER = {"scene_psnr", "scene_ssim"}
RESULTS_VERSION = 1


@dataclass
class EvalConfig:
    """Settings of one evaluation run; each field is a ``spots-evaluate`` option."""

    checkpoints: list[str] = option(
        help="checkpoint directories (config.json + model.safetensors), side by side",
        metavar="DIR",
    )
    data: list[str] = option(
        help="HDF5 files or directories of the evaluation data", metavar="PATH"
    )
    out: str = option("eval", help="output directory")
    split: Literal["train", "val", "all"] = option(
        "all",
        help="trials to use: 'all' for a held-out test set, 'val' for the validation trials "
        "of a training set (same --val-fraction/--split-seed)",
    )
    context: int | None = option(None, help="context frames (default: the checkpoints' own)")
    horizon: int = option(15, help="predicted frames (beyond the training horizon of 5)")
    stride: int = option(1, help="step between window starts")
    val_fraction: float = option(0.1, help="validation fraction of the trial split")
    split_seed: int = option(0, help="seed of the trial split")
    n_samples: int = option(1, help="latent samples per window; scores are averaged over them")
    max_windows: int | None = option(
        None, help="evaluate this many evenly spaced windows instead of all"
    )
    batch_size: int = option(32, help="windows per batch")
    seed: int = option(0, help="seed of the prior's samples")
    ablation: str = option(
        "none", help="input ablation(s) to evaluate", choices=(*ABLATIONS, "all")
    )
    gif: bool = option(False, help="also write an animated GIF of predictions")
    plots: bool = option(True, help="write the PNG figures")
    n_examples: int = option(3, help="example windows in the figures")
    steps: tuple[int, ...] = option(
        (5, 15), help="single steps i+k reported in the tables", nargs="+", metavar="K"
    )
    strip_steps: tuple[int, ...] = option(
        (1, 3, 5), help="prediction steps shown in the frame strips", nargs="+", metavar="K"
    )
    labels: list[str] | None = option(
        None, help="table labels, one per checkpoint", nargs="+", metavar="LABEL"
    )
    device: str = option("auto", help="auto | cpu | cuda[:N]")
    workers: int = option(0, help="DataLoader worker processes")
    confidence: float = option(0.95, help="confidence level of the Student-t intervals")
    progress: bool = option(True, help="progress bars")
    resume: bool = option(
        True, help="reuse passes whose OUT/partial results match (--no-resume: recompute)"
    )
    persistence: bool = option(
        False, help="add a reference row that repeats the last context frame and taxels"
    )
    threads: int | None = option(
        None, help="torch intra-op threads (default: torch's; 1 is best on a busy CPU)"
    )
    group_runs: bool = option(
        False,
        help="checkpoints sharing a --labels label (or, without --labels, a model name) are "
        "training runs of one model: one row per model, ± over runs",
    )

    def __post_init__(self) -> None:
        self.checkpoints = [str(c) for c in self.checkpoints]
        self.data = [str(d) for d in self.data]
        if not self.checkpoints:
            raise ValueError("need at least one checkpoint directory (--checkpoints)")
        if not self.data:
            raise ValueError("need at least one dataset path (--data)")
        if self.split not in ("train", "val", "all"):
            raise ValueError(f"split must be 'train', 'val' or 'all', got {self.split!r}")
        if self.ablation not in (*ABLATIONS, "all"):
            raise ValueError(
                f"ablation must be one of {(*ABLATIONS, 'all')}, got {self.ablation!r}"
            )
        for name in ("horizon", "stride", "n_samples", "batch_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if self.context is not None and (not isinstance(self.context, int) or self.context < 1):
            raise ValueError(f"context must be an integer >= 1 or None, got {self.context!r}")
        if self.max_windows is not None and self.max_windows < 1:
            raise ValueError(f"max_windows must be >= 1 or None, got {self.max_windows!r}")
        if self.threads is not None and (not isinstance(self.threads, int) or self.threads < 1):
            raise ValueError(f"threads must be an integer >= 1 or None, got {self.threads!r}")
        if self.n_examples < 0 or self.workers < 0:
            raise ValueError(
                f"n_examples and workers must be >= 0, got {self.n_examples}, {self.workers}"
            )
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence must be in (0, 1), got {self.confidence}")
        self.steps = tuple(int(s) for s in self.steps)
        self.strip_steps = tuple(int(s) for s in self.strip_steps)
        if any(s < 1 for s in self.steps + self.strip_steps):
            raise ValueError(f"steps are 1-based (i+1 is the first prediction), got {self.steps}")
        if self.labels is not None and len(self.labels) != len(self.checkpoints):
            raise ValueError(
                f"{len(self.labels)} labels for {len(self.checkpoints)} checkpoints; give one "
                "label per checkpoint"
            )
        if self.labels is not None and not self.group_runs:
            dup = sorted({x for x in self.labels if self.labels.count(x) > 1})
            if dup:
                raise ValueError(
                    f"duplicate labels {dup}; pass --group-runs to treat checkpoints that share "
                    "a label as training runs of one model"
                )
        if not re.fullmatch(DEVICE_PATTERN, self.device):
            raise ValueError(f"device must be 'auto', 'cpu' or 'cuda[:N]', got {self.device!r}")

    @property
    def conditions(self) -> tuple[str, ...]:
        return ABLATIONS if self.ablation == "all" else (self.ablation,)

    def resolved_device(self) -> torch.device:
        """The torch device; a CUDA device on a CPU-only torch is a one-line UsageError."""
        return resolve_device(self.device)


@dataclass
class Loaded:
    """One checkpoint ready for evaluation."""

    label: str
    path: str
    model: Any
    normalizer: Any
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        cfg = getattr(self.model, "config", None)
        return str(getattr(cfg, "name", self.meta.get("model", type(self.model).__name__)))


@dataclass
class PassResult:
    """Per-window scores of one (checkpoint, ablation) pass.

    scores: metric -> (N, h) float64, NaN-free except PSNR (+inf for a perfect frame);
    metrics the model cannot produce are absent. episode, start: (N,) int64.
    """

    label: str
    ablation: str
    scores: dict[str, np.ndarray]
    episode: np.ndarray
    start: np.ndarray
    activity: np.ndarray  # (N,) ground-truth contact activity, for picking plot examples
    seconds: float = 0.0
