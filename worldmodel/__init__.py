"""Vision + touch world models (SPOTS paper): models, training, checkpoints, inference.

Importing ``worldmodel`` pulls in torch and the model code only; ``worldmodel.data``,
``worldmodel.train``, ``worldmodel.evaluate`` and ``worldmodel.inference`` load on use.
This package never imports MuJoCo, gymnasium or ``envs``.
"""

from __future__ import annotations

__version__ = "0.1.0"

from .models import (
    MODEL_NAMES,
    PRESETS,
    ModelConfig,
    TrainConfig,
    WorldModel,
    count_parameters,
    make_model,
    model_config,
    train_config,
)

__all__ = [
    "MODEL_NAMES",
    "PRESETS",
    "ModelConfig",
    "TrainConfig",
    "WorldModel",
    "__version__",
    "count_parameters",
    "make_model",
    "model_config",
    "train_config",
]
