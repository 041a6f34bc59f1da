"""TactilePushGoal-v0: SB3's env checker, batched goal rewards (wrapped yaw, equal to the step
reward), suite-drawn tasks, budgets, the privileged achieved goal and refusals."""

import math

import gymnasium as gym
import numpy as np
import pytest

import envs
from core.limits import DEFAULT_LIMITS
from envs.goal_env import OBS_SIZE, TactilePushGoalEnv, goal_reward
from envs.tactile_push import TactilePushEnv
from envs.tasks import SUITES, SuiteConfig, register_suite, sample_task

SHORT = "_test_goal_short"
if SHORT not in SUITES:
    register_suite(SuiteConfig(name=SHORT, budget=4, description="test: 4-step budget"))


@pytest.fixture(scope="module")
def goal_env():
    env = gym.make(envs.GOAL_ENV_ID, suite=SHORT, task_pool=4)
    yield env
    env.close()


def test_sb3_check_env_passes(goal_env):
    check_env = pytest.importorskip("stable_baselines3.common.env_checker").check_env
    check_env(goal_env.unwrapped, warn=True)
    space = goal_env.observation_space
    assert sorted(space.spaces) == ["achieved_goal", "desired_goal", "observation"]
    assert space["observation"].shape == (OBS_SIZE,) == (67,)


def test_compute_reward_is_batched_with_wrapped_yaw(goal_env):
    env = goal_env.unwrapped
    dg = np.array([[0.0, 0.0, math.pi - 0.01]] * 4)
    ag = np.array(
        [
            [0.0, 0.0, -math.pi + 0.01],  # 0.02 rad apart across the wrap: success
            [0.015, 0.0, 0.0],  # position fine, yaw off by ~180 deg
            [0.03, 0.0, math.pi - 0.01],  # 3 cm off
            [0.01, 0.01, math.pi - 0.01 - math.radians(9.0)],  # 1.4 cm, 9 deg: success
        ]
    )
    r = env.compute_reward(ag, dg, [{}] * 4)
    assert r.shape == (4,) and r.dtype == np.float32
    assert r.tolist() == [0.0, -1.0, -1.0, 0.0]
    r2 = env.compute_reward(ag.reshape(2, 2, 3), dg.reshape(2, 2, 3), None)
    assert r2.shape == (2, 2) and r2.reshape(-1).tolist() == r.tolist()
    dense = goal_reward(ag, dg, "dense", 0.02, 10.0)
    ref = -10 * np.linalg.norm(ag[:, :2] - dg[:, :2], axis=1) - np.array(
        [0.02, math.pi - 0.01, 0.0, math.radians(9.0)]
    )
    np.testing.assert_allclose(dense, ref, rtol=1e-5, atol=1e-6)
    assert env.compute_terminated(ag, dg, None).shape == (4,)
    assert env.compute_terminated(np.array([[0.5, 0.0, 0.0]]), dg[:1], None).tolist() == [True]
    assert not env.compute_truncated(ag, dg, None).any()
    with pytest.raises(ValueError, match=r"goals must be \(\.\.\., 3\)"):
        env.compute_reward(ag[:, :2], dg, None)


def test_step_reward_equals_compute_reward_and_budget_truncates(goal_env):
    obs, info = goal_env.reset(seed=3)
    assert info["budget"] == 4
    rng = np.random.default_rng(0)
    for t in range(4):
        obs, r, term, trunc, info = goal_env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        ref = goal_env.unwrapped.compute_reward(obs["achieved_goal"], obs["desired_goal"], info)
        assert r == float(ref) and r in (0.0, -1.0)
        assert not term and trunc == (t == 3)
    # Marker estimate vs the simulator pose (the markers are in view at the start).
    assert np.linalg.norm(obs["achieved_goal"][:2] - info["object_pose"][:2]) < 0.01
    assert obs["observation"][-1] == pytest.approx(info["pose_confidence"])


def test_tasks_come_from_the_suite_and_repeat_by_seed(goal_env):
    base = goal_env.unwrapped
    obs_a, info_a = goal_env.reset(seed=11)
    obs_b, info_b = goal_env.reset(seed=11)
    assert info_a["task_seed"] == info_b["task_seed"] and 0 <= info_a["task_seed"] < 4
    np.testing.assert_array_equal(obs_a["observation"], obs_b["observation"])
    # The goal is the suite's task of that seed.
    inner = envs.tactile_push.TactilePushEnv()
    task = sample_task(inner, SHORT, info_a["task_seed"])
    np.testing.assert_allclose(obs_a["desired_goal"], task.options["goal"], atol=1e-6)
    # A given task_seed, and a direct start (the benchmark's Task.options) give the same goal.
    _, info_c = goal_env.reset(options={"task_seed": 1_000_001})
    task = sample_task(inner, SHORT, 1_000_001)
    obs_d, _ = goal_env.reset(seed=task.seed, options=dict(task.options))
    np.testing.assert_allclose(obs_d["desired_goal"], task.options["goal"], atol=1e-6)
    np.testing.assert_allclose(base.raw_info["object_pose"], task.options["object_pose"], atol=1e-6)
    assert info_c["task_seed"] == 1_000_001
    inner.close()


def test_true_achieved_goal_and_dense_reward_match_the_base_env():
    env = TactilePushGoalEnv(suite=SHORT, achieved_goal="true", reward_type="dense")
    obs, info = env.reset(seed=0)
    for _ in range(3):
        obs, r, _, _, info = env.step(np.array([0.5, 0.2], np.float32))
        np.testing.assert_allclose(obs["achieved_goal"], info["object_pose"], atol=1e-6)
        assert r == pytest.approx(info["reward_pos"] + info["reward_yaw"], abs=1e-5)
        assert obs["observation"][-1] == 1.0
    env.close()


def test_image_obs_adds_top_level_keys():
    env = TactilePushGoalEnv(suite=SHORT, image_obs=True)
    obs, _ = env.reset(seed=0)
    assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
    assert obs["tactile"].shape == (4, 4, 3)
    assert env.observation_space.contains(obs)
    env.close()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"reward_type": "shaped"}, "reward_type='shaped'; allowed: sparse, dense"),
        ({"achieved_goal": "gps"}, "achieved_goal='gps'; allowed: marker, true"),
        ({"task_pool": 0}, "task_pool=0; allowed: None or an integer >= 1"),
        ({"suite": "nope"}, "suite='nope'; allowed:"),
    ],
)
def test_bad_arguments_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        TactilePushGoalEnv(**kwargs)


def test_base_env_arguments_reach_the_inner_env():
    env = gym.make(
        envs.GOAL_ENV_ID,
        suite=SHORT,
        scenario="household",
        object_set="unseen",
        max_speed=0.03,
        success_pos_tol=0.05,
    )
    base = env.unwrapped
    assert (base.inner.scenario, base.inner.object_set) == ("household", "unseen")
    assert base.limits.max_speed == base.inner.max_speed == 0.03
    # the sparse reward uses the inner env's tolerance: 4 cm off succeeds at 5 cm, not at 2 cm
    assert base.success_pos_tol == 0.05
    assert base.compute_reward(np.array([0.04, 0.0, 0.0]), np.zeros(3), None) == 0.0
    env.close()
    # without them, the base env's defaults (core.limits.EnvLimits) hold
    plain = TactilePushGoalEnv(suite=SHORT)
    assert plain.limits == DEFAULT_LIMITS and plain.inner.scenario == "visually_identical"
    assert plain.compute_reward(np.array([0.04, 0.0, 0.0]), np.zeros(3), None) == -1.0
    plain.close()


@pytest.mark.parametrize(
    "kwargs",
    [
        {"max_speed": -1.0},
        {"success_yaw_tol": float("nan")},
        {"scenario": "kitchen"},
        {"scenario": "household", "friction_patch": "center"},
    ],
)
def test_bad_base_env_arguments_get_the_base_envs_message(kwargs):
    with pytest.raises(ValueError) as base_error:
        TactilePushEnv(**kwargs)
    with pytest.raises(ValueError) as goal_error:
        gym.make(envs.GOAL_ENV_ID, suite=SHORT, **kwargs)
    assert str(goal_error.value) == str(base_error.value) and str(base_error.value)


def test_unknown_arguments_name_the_allowed_ones():
    with pytest.raises(TypeError, match=r"argument\(s\) \['speed'\]; allowed: suite, .*"):
        TactilePushGoalEnv(suite=SHORT, speed=0.03)
    with pytest.raises(TypeError, match=r"TactilePushEnv's scenario, object_set, .*max_speed"):
        TactilePushGoalEnv(speed=0.03)


def test_bad_reset_options_are_refused(goal_env):
    with pytest.raises(ValueError, match="task_seed=-1; allowed: an integer >= 0"):
        goal_env.reset(options={"task_seed": -1})
    with pytest.raises(ValueError, match="task_seed samples a task, the other keys give one"):
        goal_env.reset(options={"task_seed": 1, "goal": [0.0, 0.0, 0.0]})


def test_a_failing_task_seed_is_replaced_by_a_derived_one(monkeypatch):
    import envs.goal_env as ge

    real = ge.sample_task
    calls = []

    def flaky(env, suite, seed, friction_patch=None):
        calls.append(seed)
        if seed == 7:
            raise ValueError("reset option 'ee_start' = (-0.17, 0.0) is off the allowed region")
        return real(env, suite, seed, friction_patch=friction_patch)

    monkeypatch.setattr(ge, "sample_task", flaky)
    env = TactilePushGoalEnv(suite=SHORT)
    _, info = env.reset(options={"task_seed": 7})
    assert calls == [7, 7 + 1_000_003] and info["task_seed"] == 7 + 1_000_003
    monkeypatch.setattr(ge, "sample_task", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("x")))
    with pytest.raises(RuntimeError, match="no task from seed 3 or 4 derived seeds"):
        env.reset(options={"task_seed": 3})
    env.close()
