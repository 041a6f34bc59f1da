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


def occlude(batch: Mapping[str, Any], frames: torch.Tensor | None = None) -> dict[str, Any]:
    """Copy of a batch whose images are neutral grey (0.5 in [0, 1] units) on the hidden
    frames, with the ``occluded`` mask True there: the frames the data's own camera occlusion
    hid stay marked, so ``occluded`` says exactly which frames show nothing of the object.

    batch: image (..., T, 3, 64, 64), optionally occluded (..., T) bool.
    frames: (..., T) bool (broadcastable), the frames to hide; None: every frame (the
    evaluation's ``occluded`` ablation). Other keys are shared, not copied.
    """
    if "image" not in batch:
        raise KeyError("occlude needs a batch with 'image'")
    image = batch["image"]
    lead = image.shape[:-3]  # (..., T)
    if frames is None:
        hide = torch.ones(lead, dtype=torch.bool, device=image.device)
    else:
        if not (torch.is_tensor(frames) and frames.dtype == torch.bool):
            got = f"a {frames.dtype} tensor" if torch.is_tensor(frames) else type(frames).__name__
            raise ValueError(f"occlude: frames must be a bool tensor (..., T), got {got}")
        try:
            hide = torch.broadcast_to(frames.to(image.device), lead).clone()  # not the caller's
        except RuntimeError:
            raise ValueError(
                f"occlude: frames of shape {tuple(frames.shape)} do not broadcast to the "
                f"images' (..., T) = {tuple(lead)}"
            ) from None
    out = dict(batch)
    out["image"] = torch.where(hide[..., None, None, None], torch.full_like(image, GREY), image)
    before = batch.get("occluded")
    out["occluded"] = hide if before is None else before.to(torch.bool) | hide
    return out
