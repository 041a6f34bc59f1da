"""env.unwrapped.limits: the one source of the env's control and sensing constants."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import envs
from core.limits import DEFAULT_LIMITS, EnvLimits
from envs.tactile_push import TactilePushEnv


def test_limits_exported_and_defaults():
    assert envs.EnvLimits is EnvLimits and envs.DEFAULT_LIMITS is DEFAULT_LIMITS
    assert envs.CONTROL_DT == DEFAULT_LIMITS.dt == 0.1
    env = gym.make(envs.ENV_ID, max_speed=0.03)
    lim = env.unwrapped.limits
    assert isinstance(lim, EnvLimits)
    assert lim == dataclasses.replace(DEFAULT_LIMITS, max_speed=0.03)
    assert env.unwrapped.max_speed == 0.03 and lim.step_length == pytest.approx(0.003)
    with pytest.raises(AttributeError):
        env.unwrapped.max_speed = 0.1  # read-only: limits is the single source
    env.close()


def test_env_reads_its_limits():
    """Swapping in other limits changes clipping, speed, contact and slip flags accordingly."""
    env = TactilePushEnv()
    opts = {"object_pose": (0.0, 0.0, 0.0), "ee_start": (-0.075, 0.0), "goal": (0.1, 0.0, 0.0)}
    env.reset(seed=0, options=opts)
    for _ in range(6):
        _, _, _, _, info = env.step(np.array([1.0, 0.0], np.float32))
    assert info["contact"]  # pushing the box
    env.limits = dataclasses.replace(env.limits, contact_threshold=1e6, slip_threshold=1e6)
    _, _, _, _, info = env.step(np.array([1.0, 0.0], np.float32))
    assert not info["contact"] and not info["slip"]
    # a narrower workspace clips the fingertip target
    env.limits = dataclasses.replace(DEFAULT_LIMITS, ee_workspace=((-0.2, -0.07), (-0.1, 0.1)))
    env.reset(seed=0, options={**opts, "ee_start": (-0.08, 0.0)})
    for _ in range(10):
        obs, *_ = env.step(np.array([1.0, 0.0], np.float32))
    assert obs["ee_pose"][0] == pytest.approx(-0.07, abs=0.003)
    with pytest.raises(ValueError, match=r"'ee_start'.*off the allowed region.*-0.07"):
        env.reset(seed=0, options={**opts, "ee_start": (-0.05, 0.0)})
    env.close()


def test_limits_setter_refuses_other_dt_and_types():
    env = TactilePushEnv()
    with pytest.raises(ValueError, match=r"limits.dt=0.2; the compiled scene fixes dt at 0.1 s"):
        env.limits = dataclasses.replace(DEFAULT_LIMITS, dt=0.2)
    with pytest.raises(ValueError, match=r"limits must be an envs\.EnvLimits, got dict"):
        env.limits = {"dt": 0.1}
    env.close()
