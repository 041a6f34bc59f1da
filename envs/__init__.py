"""Tactile pushing environments (gymnasium + MuJoCo): ``gymnasium.make("TactilePush-v0")``."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from gymnasium.envs.registration import register, registry

from envs.catalog import (
    FRICTION_PATCHES,
    HOUSEHOLD_CATALOG,
    MARKER_OFFSET,
    MARKER_RGB,
    SEEN_OBJECTS,
    SEEN_PATCHES,
    UNSEEN_OBJECTS,
    UNSEEN_PATCHES,
    ObjectSpec,
    marker_mask,
)
from envs.scene import CONTROL_DT, PHYSICS_DT

ENV_ID = "TactilePush-v0"
MAX_EPISODE_STEPS = 80

if ENV_ID not in registry:
    register(
        id=ENV_ID,
        entry_point="envs.tactile_push:TactilePushEnv",
        max_episode_steps=MAX_EPISODE_STEPS,
    )


def make_vector_env(num_envs: int, context: str = "spawn", **env_kwargs):
    """``AsyncVectorEnv`` of ``num_envs`` TactilePush-v0 envs (with the TimeLimit of 80 steps).

    Workers start with ``context`` ("spawn" by default, or "forkserver"): a plain fork of a
    process that already rendered with EGL would hang, so "fork" is refused.
    """
    import functools

    import gymnasium as gym

    if not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
    if context not in ("spawn", "forkserver"):
        raise ValueError(f"context must be 'spawn' or 'forkserver', got {context!r}")
    # "envs:" makes each worker import this package (and so register the id) before make().
    fn = functools.partial(gym.make, f"envs:{ENV_ID}", **env_kwargs)
    return gym.vector.AsyncVectorEnv([fn] * num_envs, context=context)


__all__ = [
    "CONTROL_DT",
    "ENV_ID",
    "FRICTION_PATCHES",
    "HOUSEHOLD_CATALOG",
    "MARKER_OFFSET",
    "MARKER_RGB",
    "MAX_EPISODE_STEPS",
    "PHYSICS_DT",
    "SEEN_OBJECTS",
    "SEEN_PATCHES",
    "UNSEEN_OBJECTS",
    "UNSEEN_PATCHES",
    "ObjectSpec",
    "make_vector_env",
    "marker_mask",
]
