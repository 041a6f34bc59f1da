"""Sensory ablations for evaluation: anaesthetised taxels and occluded images."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from worldmodel.data.normalize import Normalizer

GREY = 0.5


def anaesthetise(batch: Mapping[str, Any], normalizer: Normalizer) -> dict[str, Any]:
    """Copy of a PushDataset batch whose taxels read "no contact" throughout.

    Every frame's raw reading becomes the trial's first (no-contact) reading
    ``tactile_baseline``, so the normalised ``tactile`` is the no-contact value
    ``normalizer.tactile(baseline, baseline)`` (zeros). Other keys are shared, not copied.
    batch: raw_tactile (..., T, 4, 4, 3), tactile_baseline (..., 4, 4, 3).
    """
    missing = [k for k in ("raw_tactile", "tactile_baseline") if k not in batch]
    if missing:
        raise KeyError(f"anaesthetise needs a PushDataset batch with {missing}")
    out = dict(batch)
    base = batch["tactile_baseline"]
    raw = base[..., None, :, :, :].expand_as(batch["raw_tactile"]).clone()
    out["raw_tactile"] = raw
    out["tactile"] = normalizer.tactile(raw, base).to(batch["tactile"].dtype)
    return out


def occlude(batch: Mapping[str, Any]) -> dict[str, Any]:
    """Copy of a batch whose images are neutral grey (0.5 in [0, 1] units)."""
    if "image" not in batch:
        raise KeyError("occlude needs a batch with 'image'")
    out = dict(batch)
    out["image"] = torch.full_like(batch["image"], GREY)
    return out
