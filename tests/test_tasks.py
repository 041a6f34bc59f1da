"""envs.tasks: suites of reachable push-to-goal tasks."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from envs.tactile_push import TactilePushEnv
from envs.tasks import (
    SUCCESS_RULES,
    SUITES,
    SuiteConfig,
    get_suite,
    register_suite,
    sample_task,
)


def test_reach_suite_is_registered_and_unknown_names_list_the_known():
    assert "reach" in SUITES and get_suite("reach").budget == 80
    with pytest.raises(ValueError, match=r"suite='nope'; allowed: .*reach"):
        get_suite("nope")
    with pytest.raises(ValueError, match="already registered"):
        register_suite(SuiteConfig("reach"))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"push_steps": (10, 5)}, r"push_steps=\(10, 5\); need integers 1 <= lo <= hi"),
        ({"speed": 1.5}, r"speed=1.5; allowed: \(0, 1\]"),
        ({"min_travel": 0.1, "max_distance": 0.05}, "need 0 <= min_travel < max_distance"),
        ({"min_yaw_change": 200.0}, r"min_yaw_change=200.0; allowed: \[0, 180\)"),
        ({"budget": 0}, "budget=0; must be >= 1"),
        ({"budget": None, "budget_factor": 0.5}, "budget_factor=0.5; must be >= 1"),
        (
            {"occlusion": "sometimes"},
            r"occlusion must be one of \('none', 'after_contact', "
            r"'dropout'\), got 'sometimes'",
        ),
        (
            {"occlusion_steps": 5},
            "occlusion_steps applies to occlusion='after_contact' only, "
            "got occlusion_steps=5 with occlusion='none'",
        ),
        (
            {"occlusion": "after_contact", "occlusion_steps": 0},
            "occlusion_steps must be an integer >= 1 or None",
        ),
        ({"success_rule": "end"}, r"success_rule='end'; allowed: \('reached', 'final'\)"),
    ],
)
def test_suite_config_refuses_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SuiteConfig("bad", **kwargs)


def test_sample_task_is_deterministic_and_reachable(vi_env):
    a = sample_task(vi_env, "reach", 5, friction_patch="corner_br")
    b = sample_task(vi_env, "reach", 5, friction_patch="corner_br")
    assert a == b
    assert a.options["friction_patch"] == "corner_br" and a.budget == 80
    assert set(a.options) == {"object_pose", "ee_start", "goal", "friction_patch"}
    assert 15 <= a.push_steps <= 30 and a.distance >= 0.03
    # Replaying the scripted push from the task's start reaches its goal.
    _, info = vi_env.reset(seed=0, options=dict(a.options))
    assert np.allclose(info["object_pose"], a.options["object_pose"])
    for _ in range(a.push_steps):
        _, _, _, _, info = vi_env.step(np.asarray(a.meta["action"], dtype=np.float32))
    assert np.allclose(info["object_pose"], a.options["goal"], atol=1e-6)
    assert info["is_success"]
    assert a.to_dict()["options"]["goal"] == list(a.options["goal"])


def test_rotation_bound_and_budget_factor(vi_env):
    turn = SuiteConfig(
        "turn-test", push_steps=(30, 40), min_yaw_change=15.0, budget=None, max_tries=40
    )
    for seed in range(2):
        t = sample_task(vi_env, turn, seed, friction_patch="corner_fl")
        assert abs(t.yaw_change) >= 15.0
        assert t.budget == math.ceil(2.0 * t.push_steps)
        dyaw = math.degrees(t.options["goal"][2] - t.options["object_pose"][2])
        assert math.isclose((dyaw + 180) % 360 - 180, t.yaw_change, abs_tol=1e-9)


def test_impossible_suite_says_why(vi_env):
    never = SuiteConfig("never", push_steps=(1, 1), min_travel=0.05, max_tries=2)
    with pytest.raises(
        RuntimeError,
        match=r"suite 'never': no scripted push from seed 0 met its bounds in 2 tries "
        r"\(too short: 2\)",
    ):
        sample_task(vi_env, never, 0)


def test_suite_for_another_scenario_is_refused(hh_env):
    box_only = SuiteConfig("box-only", scenario="visually_identical")
    with pytest.raises(ValueError, match="is for scenario 'visually_identical', the env is"):
        sample_task(hh_env, box_only, 0)
    t = sample_task(hh_env, "reach", 0)
    assert t.options["objects"] and "friction_patch" not in t.options


def test_fingertip_start_on_the_workspace_edge_is_kept_inside(vi_env):
    # Seed 1_000_011 starts the fingertip on the workspace's x edge; the measured pose sat a
    # rounding error outside it and reset refused the task's own ee_start.
    t = sample_task(vi_env, "reach", 1_000_011)
    (x0, x1), (y0, y1) = vi_env.unwrapped.limits.ee_workspace
    ex, ey = t.options["ee_start"]
    assert x0 <= ex <= x1 and y0 <= ey <= y1
    assert ex == pytest.approx(x0, abs=1e-6)


def test_household_tasks_whose_cluster_does_not_fit_are_resampled(hh_env):
    # The benchmark's first ten household seeds include starts whose sampled cluster cannot be
    # placed again from the reset options (an attempt then counts as refused, not a crash).
    for seed in range(10):
        t = sample_task(hh_env, "reach", seed)
        _, info = hh_env.reset(seed=t.seed, options=dict(t.options))
        assert list(info["objects"]) == list(t.options["objects"])


def test_turn_long_suite_meets_its_bounds(vi_env):
    # The occluded suites' candidate: 60-80 step pushes turning >= 60 deg within 15 cm.
    t = sample_task(vi_env, "turn-long", 100_000, friction_patch="corner_fl")
    assert 60 <= t.push_steps <= 80 and abs(t.yaw_change) >= 60.0
    assert 0.03 <= t.distance <= 0.15 and t.budget == math.ceil(1.3 * t.push_steps)


def test_a_suite_carries_its_occlusion_and_success_rule():
    # one tuple of rules for the suites and the closed loop
    from controller import loop

    assert loop.SUCCESS_RULES is SUCCESS_RULES == ("reached", "final")
    plain = SUITES["turn"]
    assert (plain.occlusion, plain.occlusion_steps, plain.success_rule) == ("none", None, "reached")
    assert plain.env_kwargs() == {}
    some = SuiteConfig("some", occlusion="after_contact", occlusion_steps=4)
    assert some.env_kwargs() == {"occlusion": "after_contact", "occlusion_steps": 4}
    assert SuiteConfig("drop", occlusion="dropout").env_kwargs() == {
        "occlusion": "dropout", "occlusion_p": 0.1, "occlusion_burst": 5,
    }  # fmt: skip


def test_turn_occluded_is_turn_hidden_after_contact_and_judged_at_the_end(vi_env):
    occ = get_suite("turn-occluded")
    assert occ.env_kwargs() == {"occlusion": "after_contact", "occlusion_steps": None}
    assert occ.success_rule == "final"
    assert occ.description == (
        "turn, with the camera hidden from the first contact to the end; success judged at "
        "the last step"
    )
    # the same distribution: every sampling field is turn's
    same = ("scenario", "push_steps", "speed", "max_lateral", "min_travel", "max_distance",
            "min_yaw_change", "budget", "budget_factor", "max_tries")  # fmt: skip
    assert {f: getattr(occ, f) for f in same} == {f: getattr(SUITES["turn"], f) for f in same}
    # ... so the same tasks for the same seed and patch, sampled on the occluded env too
    # (occlusion is visual only; sample_task reads no suite name)
    occluded = TactilePushEnv("visually_identical", **occ.env_kwargs())
    try:
        for seed, patch in ((0, "corner_fl"), (1, "corner_br")):
            a = sample_task(vi_env, "turn", seed, friction_patch=patch)
            b = sample_task(occluded, "turn-occluded", seed, friction_patch=patch)
            assert (a.suite, b.suite) == ("turn", "turn-occluded")
            assert dict(a.options) == dict(b.options) and a.options["friction_patch"] == patch
            assert (a.budget, a.push_steps, a.distance, a.yaw_change, dict(a.meta)) == (
                b.budget, b.push_steps, b.distance, b.yaw_change, dict(b.meta),
            )  # fmt: skip
    finally:
        occluded.close()


def test_turn_long_occluded_is_turn_long_hidden_within_the_episode_limit(vi_env):
    occ = get_suite("turn-long-occluded")
    assert occ.env_kwargs() == {"occlusion": "after_contact", "occlusion_steps": None}
    assert occ.success_rule == "final" and occ.budget == 80
    same = ("scenario", "push_steps", "speed", "max_lateral", "min_travel", "max_distance",
            "min_yaw_change", "max_tries")  # fmt: skip
    long = SUITES["turn-long"]
    assert {f: getattr(occ, f) for f in same} == {f: getattr(long, f) for f in same}
    a = sample_task(vi_env, "turn-long", 100_000, friction_patch="corner_fl")
    b = sample_task(vi_env, "turn-long-occluded", 100_000, friction_patch="corner_fl")
    assert dict(a.options) == dict(b.options)  # the same tasks
    assert a.budget == math.ceil(1.3 * a.push_steps) > 80 and b.budget == 80
    # what cuts turn-long's longer budgets in the benchmark's registered env
    assert gym.spec("TactilePush-v0").max_episode_steps == 80


def test_reach_tries_past_twenty_starts():
    """Seed 86 on corner_bl (episode 86 of a 100-episode reach run): the first 20 starts'
    pushes all stay under 3 cm; the 21st is a task."""
    env = TactilePushEnv("visually_identical")
    task = sample_task(env, "reach", seed=86, friction_patch="corner_bl")
    assert task.meta["attempt"] == 20 and task.distance >= 0.03
