"""World models of the SPOTS paper: SVG, SVG-TE, SVTG, SPOTS, SPOTS-small, SPOTS-SOP, ACTP."""

from __future__ import annotations

import dataclasses
from typing import Any

from .config import MODEL_NAMES, PRESETS, ModelConfig, TrainConfig, model_config, train_config
from .world_model import WorldModel, pose_features


def make_model(
    name_or_config: str | ModelConfig, preset: str = "paper", **overrides: Any
) -> WorldModel:
    """Build a world model by name (``"svg"``, ``"svg_te"``, ``"svtg"``, ``"spots"``,
    ``"spots_small"``, ``"spots_sop"``, ``"actp"``) at ``preset`` ``"paper"`` or ``"small"``
    with :class:`ModelConfig` field overrides, or from a ready ``ModelConfig``."""
    if isinstance(name_or_config, ModelConfig):
        if overrides:
            name_or_config = dataclasses.replace(name_or_config, **overrides)
        return WorldModel(name_or_config)
    if not isinstance(name_or_config, str):
        raise TypeError(
            f"make_model takes a model name or a ModelConfig, got {type(name_or_config).__name__}"
        )
    return WorldModel(model_config(name_or_config, preset, **overrides))


def count_parameters(model: WorldModel, exclude_aux: bool = True) -> int:
    """Trainable parameters; ``exclude_aux`` leaves out our pose-readout head (not in the
    paper) so counts compare with Table 1."""
    return sum(
        p.numel()
        for n, p in model.named_parameters()
        if p.requires_grad and not (exclude_aux and n.startswith("pose_head."))
    )


__all__ = [
    "MODEL_NAMES",
    "PRESETS",
    "ModelConfig",
    "TrainConfig",
    "WorldModel",
    "count_parameters",
    "make_model",
    "model_config",
    "pose_features",
    "train_config",
]
