"""Vector envs of TactilePush-v0 (gymnasium ``AsyncVectorEnv`` with spawn-started workers)."""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np

from envs.catalog import CLUSTER_SIZE

ENV_ID = "TactilePush-v0"


class PaddedObjectPoses(gym.Wrapper):
    """Pads ``info["object_poses"]`` (n, 3) to a fixed (6, 3) with NaN rows.

    A household cluster has 3-6 objects, and gymnasium's vector envs stack each ``info`` entry
    into one array, which needs the same shape in every worker. The first
    ``len(info["objects"])`` rows are the objects' poses (target first), the rest are NaN.
    """

    def _pad(self, info: dict) -> dict:
        poses = info["object_poses"]
        padded = np.full((CLUSTER_SIZE[1], 3), np.nan)
        padded[: len(poses)] = poses
        return {**info, "object_poses": padded}

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, self._pad(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._pad(info)


def _make(env_kwargs: dict) -> gym.Env:
    # A spawned worker unpickles this function by importing envs.vector, which imports the envs
    # package first: the id is registered there.
    return PaddedObjectPoses(gym.make(ENV_ID, **env_kwargs))


def make_vector_env(num_envs: int, context: str = "spawn", **env_kwargs) -> gym.vector.VectorEnv:
    """``AsyncVectorEnv`` of ``num_envs`` TactilePush-v0 envs (TimeLimit of 80 steps each).

    Workers start with ``context`` ("spawn" by default, or "forkserver"): a plain fork of a
    process that already rendered with EGL would hang, so "fork" is refused. Each env is
    wrapped in :class:`PaddedObjectPoses` so that household infos stack across workers.
    """
    if not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
    if context not in ("spawn", "forkserver"):
        raise ValueError(f"context must be 'spawn' or 'forkserver', got {context!r}")
    fn = functools.partial(_make, dict(env_kwargs))
    return gym.vector.AsyncVectorEnv([fn] * num_envs, context=context)
