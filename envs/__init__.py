"""Tactile pushing environments (gymnasium + MuJoCo): ``gymnasium.make("TactilePush-v0")``."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from gymnasium.envs.registration import register, registry

from core.limits import DEFAULT_LIMITS, EnvLimits
from core.patches import FRICTION_PATCHES, SEEN_PATCHES, UNSEEN_PATCHES
from envs.catalog import (
    HOUSEHOLD_CATALOG,
    MARKER_OFFSET,
    MARKER_RGB,
    SEEN_OBJECTS,
    UNSEEN_OBJECTS,
    ObjectSpec,
    marker_mask,
)
from envs.scene import CONTROL_DT, PHYSICS_DT
from envs.vector import PaddedObjectPoses, make_vector_env

ENV_ID = "TactilePush-v0"
GOAL_ENV_ID = "TactilePushGoal-v0"
MAX_EPISODE_STEPS = 80

if ENV_ID not in registry:
    register(
        id=ENV_ID,
        entry_point="envs.tactile_push:TactilePushEnv",
        max_episode_steps=MAX_EPISODE_STEPS,
    )
if GOAL_ENV_ID not in registry:
    # Goal convention for HER (envs.goal_env); episodes end at the task's budget as well.
    register(
        id=GOAL_ENV_ID,
        entry_point="envs.goal_env:TactilePushGoalEnv",
        max_episode_steps=MAX_EPISODE_STEPS,
    )


__all__ = [
    "CONTROL_DT",
    "DEFAULT_LIMITS",
    "ENV_ID",
    "FRICTION_PATCHES",
    "GOAL_ENV_ID",
    "HOUSEHOLD_CATALOG",
    "MARKER_OFFSET",
    "MARKER_RGB",
    "MAX_EPISODE_STEPS",
    "PHYSICS_DT",
    "SEEN_OBJECTS",
    "SEEN_PATCHES",
    "UNSEEN_OBJECTS",
    "UNSEEN_PATCHES",
    "EnvLimits",
    "ObjectSpec",
    "PaddedObjectPoses",
    "make_vector_env",
    "marker_mask",
]
