"""Vision + touch world models (SPOTS paper): models, training, checkpoints, inference.

Importing ``worldmodel`` loads nothing heavy: the model API (``make_model``, ``WorldModel``,
...) loads torch and the model code on first use, so ``worldmodel.data`` (the dataset
format, shared with ``envs.collect``) imports without torch. This package imports only
``core`` below it, and never MuJoCo, gymnasium or ``envs``.
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

_MODEL_API = (
    "MODEL_NAMES",
    "PRESETS",
    "ModelConfig",
    "TrainConfig",
    "WorldModel",
    "count_parameters",
    "make_model",
    "model_config",
    "train_config",
)

__all__ = ["__version__", *_MODEL_API]


def __getattr__(name: str) -> Any:
    if name in _MODEL_API:
        from . import models  # heavy: loads torch, only on first use of the model API

        return getattr(models, name)
    raise AttributeError(f"module 'worldmodel' has no attribute {name!r}")
