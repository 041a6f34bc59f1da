"""The typed run config of ``spots-train``: :class:`RunConfig` (one field per option, checked in
``__post_init__``), :class:`TrainArgs` (the command line: RunConfig's options plus the
repeatable ``--set FIELD=VALUE``), and the run's model (:func:`build_model`).

``RESUME_MAY_CHANGE`` names the fields a ``--resume`` may change; every other field is part of
the run's settings fingerprint (:mod:`worldmodel.training.resume`).
"""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from core.cli import option
from core.devices import DEVICE_PATTERN
from worldmodel.models import MODEL_NAMES, PRESETS, WorldModel, make_model

# RunConfig fields that may differ between a run and its ``--resume``: where and how fast
# it runs, how often it saves, and how long it goes on. Every other field must match.
RESUME_MAY_CHANGE = (
    "out",
    "data",  # the paths may move; the files' content is checked by the data fingerprint
    "device",
    "workers",
    "threads",
    "progress",
    "save_every",
    "max_steps",
    "epochs",
    "patience",
    "resume",
    "overwrite",
    "fit_readout",
)


@dataclass
class RunConfig:
    """One training run: the CLI's options, each declared once (type, default, help)."""

    model: str = option(help="model to train", choices=MODEL_NAMES)
    out: Path = option(help="run directory (OUT/best, OUT/last, OUT/history.json)")
    data: list[str] = option(
        default_factory=list, help="HDF5 dataset files or directories", metavar="PATH"
    )
    preset: str = option("small", help="model and optimiser size preset", choices=PRESETS)
    epochs: int | None = option(None, help="epochs (default: the preset's)")
    seed: int = option(0, help="seed of the initialisation, data order and latent noise")
    batch_size: int | None = option(
        None, help="global batch size over all processes (default: the preset's)"
    )
    lr: float | None = option(None, help="Adam learning rate (default: the preset's)")
    patience: int | None = option(
        None, help="early stopping patience in epochs (default: the preset's)"
    )
    lr_schedule: Literal["constant", "cosine"] = option(
        "constant", help="learning-rate schedule over the run's steps"
    )
    grad_clip: float = option(0.0, help="clip the gradient norm to this value (0: off)")
    bf16: bool = option(False, help="bfloat16 autocast")
    device: str = option("auto", help="auto (CUDA if present), cpu, cuda or cuda:N")
    workers: int = option(0, help="DataLoader worker processes")
    threads: int | None = option(None, help="torch intra-op threads (default: torch's)")
    resume: bool = option(False, help="continue the run in OUT from OUT/last")
    overwrite: bool = option(
        False, help="replace the run already in OUT (removes its best/, last/, history)"
    )
    save_every: int = option(0, help="also save OUT/last every N steps (0: per epoch only)")
    max_steps: int = option(
        0, help="stop (as if interrupted, resumable) after N steps in total (0: no limit)"
    )
    pose_targets: str = option(
        "none",
        help="object-pose readout targets: none | batch | ground-truth (simulator labels) | "
        "module:function mapping images (B,T,3,64,64) to (B,T,3) x, y, yaw",
    )
    val_fraction: float = option(0.1, help="fraction of the trials held out for validation")
    data_seed: int = option(0, help="seed of the train/validation split of the trials")
    stride: int = option(1, help="frames between the starts of consecutive windows")
    sync_bn: bool = option(True, help="CUDA data parallel: SyncBatchNorm across processes")
    progress: bool = option(True, help="progress bar")
    fit_readout: bool = option(
        False,
        help="instead of training: fit the pose readout of OUT/best on its frozen latents "
        "(needs --pose-targets) and write it back to OUT/best",
    )
    objective: Literal["paper", "control"] = option(
        "paper",
        help="paper: the paper's losses on windows of context + horizon; control: whole "
        "trials, filter to a random step, then an open-loop rollout of the model's overshoot "
        "steps (--set overshoot=N), losses on scene, taxels and the object's pose change",
    )
    window: int = option(
        0,
        help="objective control: frames per trial used, from its start (0: context + "
        "overshoot + 8)",
    )
    tactile_scaling: Literal["peak", "signed_log"] = option(
        "peak", help="taxel scaling of the normaliser (signed_log: robust to hard contacts)"
    )
    overrides: dict[str, Any] = option(
        default_factory=dict, help="ModelConfig field overrides (--set FIELD=VALUE)", cli=False
    )

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        self.data = list(self.data)
        if self.model not in MODEL_NAMES:
            raise ValueError(f"model={self.model!r}; allowed: {MODEL_NAMES}")
        if self.preset not in PRESETS:
            raise ValueError(f"preset={self.preset!r}; allowed: {PRESETS}")
        if not re.fullmatch(DEVICE_PATTERN, self.device):
            raise ValueError(f"device={self.device!r}; allowed: auto, cpu, cuda, cuda:N")
        for name in ("save_every", "max_steps", "workers", "stride", "window"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)!r}; must be >= 0")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction={self.val_fraction!r}; must be in (0, 1)")
        p = self.pose_targets
        if p not in ("none", "batch", "ground-truth") and ":" not in p:
            raise ValueError(
                f"pose_targets={p!r}; allowed: none, batch, ground-truth or module:function"
            )
        if self.objective != "control" and self.window:
            raise ValueError(f"window={self.window!r} is for --objective control only")
        if "objective" in self.overrides and self.overrides["objective"] != self.objective:
            raise ValueError(
                f"--set objective={self.overrides['objective']!r} contradicts "
                f"--objective {self.objective}; use --objective"
            )
        if self.resume and self.overwrite:
            raise ValueError(
                "--resume continues the run in OUT, --overwrite replaces it: give one of them"
            )


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``--set`` items ``FIELD=VALUE`` -> {FIELD: VALUE}, VALUE read as JSON where it is JSON
    (``g_dim=64`` -> 64, ``delta_readout=true`` -> True) and as the string otherwise."""
    res = {}
    for it in items:
        key, sep, val = it.partition("=")
        if not sep:
            raise ValueError(f"--set {it!r}: expected FIELD=VALUE")
        try:
            res[key] = json.loads(val)
        except json.JSONDecodeError:
            res[key] = val
    return res


@dataclass
class TrainArgs(RunConfig):
    """The ``spots-train`` command line: RunConfig's options plus ``--set``, which fills
    ``overrides`` (a bad item is a usage error, exit 2). :meth:`run_config` is the run."""

    set: list[str] = option(
        default_factory=list,
        repeat=True,
        metavar="FIELD=VALUE",
        help="ModelConfig field override, VALUE as JSON (e.g. --set g_dim=64); repeatable",
    )

    def __post_init__(self) -> None:
        self.overrides = parse_overrides(self.set)
        super().__post_init__()

    def run_config(self) -> RunConfig:
        """The RunConfig these arguments give (``--set`` only as its ``overrides``)."""
        return RunConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(RunConfig)})


def build_model(cfg: RunConfig) -> WorldModel:
    """The run's model: its preset, ``--objective`` and ``--set`` overrides."""
    return make_model(cfg.model, cfg.preset, **{"objective": cfg.objective, **cfg.overrides})
