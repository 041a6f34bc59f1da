"""Readout heads on a world model's belief (ours, not in the paper) and their units.

- the object-pose readout ``pose_head`` (:class:`~.blocks.PoseReadout`): a scene embedding
  ``g (..., g_dim)`` -> ``(..., 4)`` = (x / s, y / s, cos yaw, sin yaw) of the target object,
  s = ``ModelConfig.pose_scale`` (:func:`pose_units` turns it into metres);
- the delta readout ``delta_head`` (:class:`~.blocks.DeltaReadout`, ``delta_readout``): the
  recurrent features (:func:`belief_features`, ``(B, rnn_size [+ actp_hidden]) [+ 2]``) ->
  the object's pose increment over the step ``(B, 3)`` = (dx / s, dy / s, dyaw)
  (:func:`delta_units`); the running sum is the pose change since the last observed frame;
- the patch head ``patch_head`` (``patch_weight > 0``): the same features without the step
  -> ``(B, 2)``, the hidden friction patch's grid cell.

Each head exists only when its config switch is on, so checkpoints of models without it keep
their state dict.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from .blocks import DeltaReadout, PoseReadout
from .config import ModelConfig


def pose_features(object_pose: Tensor) -> Tensor:
    """Object pose target ``(..., 3)`` x, y, yaw (or ``(..., 4)`` x, y, cos, sin) ->
    ``(..., 4)`` x, y, cos yaw, sin yaw."""
    if object_pose.shape[-1] == 4:
        return object_pose
    if object_pose.shape[-1] != 3:
        raise ValueError(
            f"object_pose must be (..., 3) x, y, yaw or (..., 4) x, y, cos, sin; "
            f"got {tuple(object_pose.shape)}"
        )
    yaw = object_pose[..., 2]
    return torch.stack([object_pose[..., 0], object_pose[..., 1], yaw.cos(), yaw.sin()], -1)


def pose_units(head: Tensor, scale: float) -> Tensor:
    """Pose readout ``(..., 4)`` (x / s, y / s, cos, sin) -> (x, y, cos, sin), x, y in m."""
    return torch.cat([head[..., :2] * scale, head[..., 2:]], -1) if scale != 1.0 else head


def delta_units(d: Tensor, scale: float) -> Tensor:
    """Delta readout ``(..., 3)`` (dx / s, dy / s, dyaw) -> (dx, dy, dyaw) in m, rad."""
    return torch.cat([d[..., :2] * scale, d[..., 2:]], -1)


def pose_xy_yaw(p: Tensor) -> Tensor:
    """Readout in units ``(..., 4)`` x, y, cos, sin -> ``(..., 3)`` x, y, yaw."""
    return torch.stack([p[..., 0], p[..., 1], torch.atan2(p[..., 3], p[..., 2])], -1)


def delta_reads(c: ModelConfig, pipeline: str) -> bool:
    """Whether the delta readout reads ``pipeline`` ("scene" or "tactile")."""
    exists = c.scene if pipeline == "scene" else c.tactile_pipeline
    return exists and c.delta_source in ("all", pipeline)


def belief_features(c: ModelConfig, st: dict[str, Any]) -> Tensor:
    """The recurrent features the delta readout (and the patch head) read, per
    ``delta_source``: the top frame-predictor LSTM output and / or ACTP's second LSTM
    output, (B, rnn_size [+ actp_hidden]), from the recurrent states ``st``."""
    feats = []
    if delta_reads(c, "scene"):
        feats.append(st["pred"][-1][0])
    if delta_reads(c, "tactile"):
        feats.append(st["actp"][1][0])
    return torch.cat(feats, 1)


def delta_features(c: ModelConfig, st: dict[str, Any], sa: Tensor) -> Tensor:
    """The delta readout's input: :func:`belief_features` plus, with ``delta_reads_step``,
    the step's scaled fingertip step (the last 2 of the state-action ``sa (B, sa_dim)``)."""
    feats = belief_features(c, st)
    if c.delta_reads_step:
        feats = torch.cat([feats, sa[:, -2:]], 1)
    return feats


def add_pose_head(model: nn.Module, c: ModelConfig) -> None:
    """Register ``pose_head`` on ``model`` (scene models with ``pose_readout``)."""
    if c.scene and c.pose_readout:
        model.pose_head = PoseReadout(c.g_dim)


def add_delta_heads(model: nn.Module, c: ModelConfig) -> None:
    """Register ``delta_head``, ``patch_head`` (``patch_weight > 0``) and the buffer
    ``delta_readout_trained`` on ``model`` (``delta_readout``)."""
    if not c.delta_readout:
        return
    step = 2 if c.delta_reads_step else 0
    d_in = (
        (c.rnn_size if delta_reads(c, "scene") else 0)
        + (c.actp_hidden if delta_reads(c, "tactile") else 0)
        + step
    )
    model.delta_head = DeltaReadout(d_in)
    if c.patch_weight > 0:
        model.patch_head = DeltaReadout(d_in - step, out_dim=2)
    model.register_buffer("delta_readout_trained", torch.zeros((), dtype=torch.bool))
