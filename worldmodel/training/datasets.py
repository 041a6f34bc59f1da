"""What a run trains on: the train / validation ``PushDataset`` of its files, the window length
its objective needs, each batch's object-pose readout target, and batches moved to the device.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

import torch
from torch.utils.data import Dataset

from worldmodel import data as push_data  # PushDataset looked up per call (tests substitute it)
from worldmodel.models import WorldModel
from worldmodel.training.config import RunConfig

PoseTargetFn = Callable[[dict[str, torch.Tensor]], torch.Tensor | None]


def pose_target_fn(spec: str) -> PoseTargetFn:
    """How a batch gets its ``object_pose (B, T, 3)`` readout target (x, y, yaw of the
    target object), or None to train without one."""
    if spec == "none":
        return lambda batch: None
    if spec == "batch":  # the dataset already gives (B, T, 3|4)
        return lambda batch: batch.get("object_pose")
    if spec == "ground-truth":  # simulator labels: PushDataset(ground_truth=True) target_pose

        def gt(batch: dict[str, torch.Tensor]) -> torch.Tensor:
            if "target_pose" in batch:
                return batch["target_pose"]
            if "object_pose" in batch and batch["object_pose"].dim() == 4:
                return batch["object_pose"][:, :, 0]  # (B, T, n, 3): the target is object 0
            raise ValueError("pose_targets='ground-truth' but the batch has no target_pose")

        return gt
    mod, _, fn = spec.partition(":")
    try:
        f = getattr(importlib.import_module(mod), fn)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"pose_targets={spec!r}: cannot import ({e})") from None
    # user function: images (B, T, 3, 64, 64) float [0, 1] -> (B, T, 3) x, y, yaw
    return lambda batch: torch.as_tensor(f(batch["image"]), dtype=torch.float32)


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    """The batch's tensors on ``device`` (other values as they are)."""
    return {
        k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()
    }


def dataset_horizon(cfg: RunConfig, model: WorldModel) -> int:
    """Frames after the context per training window: the model's horizon (paper) or the
    rest of ``--window`` (control; default context + overshoot + 8)."""
    c = model.config
    if cfg.objective == "paper":
        return c.horizon
    window = cfg.window or c.context + c.overshoot + 8
    if window < c.context + c.overshoot:
        raise ValueError(
            f"--window {window} is shorter than context + overshoot = {c.context + c.overshoot}"
        )
    return window - c.context


def build_datasets(
    cfg: RunConfig,
    context: int,
    horizon: int,
    branches: bool = False,
    pose_input: str = "measured",
) -> tuple[Dataset, Dataset, Any]:
    """Train / validation ``PushDataset`` of the run's files (split by trial; normaliser fit
    on the training trials only); ``branches``: items carry the counterfactual branches
    (models with ``branch_weight`` / ``branch_contrast``); ``pose_input``: the model's
    ``ModelConfig.pose_input`` (measured or commanded fingertip poses)."""
    if not cfg.data:
        raise ValueError("--data: give at least one dataset file or directory")
    gt = cfg.pose_targets == "ground-truth"
    kw = dict(
        context=context,
        horizon=horizon,
        stride=cfg.stride,
        val_fraction=cfg.val_fraction,
        seed=cfg.data_seed,
        ground_truth=gt,
        whole_trials=cfg.objective == "control",
        branches=branches,
        pose_input=pose_input,
    )
    if branches and not gt:
        raise ValueError(
            "branch losses (branch_weight / branch_contrast) need --pose-targets ground-truth"
        )
    dataset = push_data.PushDataset
    train_ds = dataset(cfg.data, split="train", tactile_scaling=cfg.tactile_scaling, **kw)
    val_ds = dataset(cfg.data, split="val", normalizer=train_ds.normalizer, **kw)
    return train_ds, val_ds, train_ds.normalizer
