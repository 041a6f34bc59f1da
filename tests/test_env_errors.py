"""Clean one-line refusals at the env's boundary: footprints off the table, options a scenario
does not use, stepping a finished episode."""

import math

import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs  # noqa: F401 - registers the id
from envs.tactile_push import TactilePushEnv

PUSH = dict(object_pose=(0.0, 0.0, 0.0), ee_start=(-0.075, 0.0), goal=(0.1, 0.0, 0.0))


def test_box_footprint_over_the_table_edge_is_refused(vi_env):
    # centre (0.35, 0.4) is inside the allowed centre region, but the box's half extents
    # (0.0505, 0.0805) reach x = 0.4005 > 0.40 and y = 0.4805 > 0.45
    with pytest.raises(
        ValueError,
        match=r"'object_pose' = \(0.35, 0.4, 0\) puts object 'box' over the table edge: its "
        r"footprint \(half extents rotated by the yaw\) spans x in \[0.2995, 0.4005\], "
        r"y in \[0.3195, 0.4805\] m; the table top is x in \[-0.4, 0.4\], y in \[-0.45, 0.45\]",
    ):
        vi_env.reset(seed=0, options={"object_pose": (0.35, 0.4, 0)})
    # rotated by 90 deg the long side lies along x: 0.34 + 0.0805 > 0.40
    with pytest.raises(ValueError, match=r"'object_pose'.*x in \[0.2595, 0.4205\]"):
        vi_env.reset(seed=0, options={"object_pose": (0.34, 0.0, math.pi / 2)})
    _, info = vi_env.reset(seed=0, options={"object_pose": (0.34, 0.0, 0.0)})  # fits unrotated
    np.testing.assert_allclose(info["object_pose"], [0.34, 0.0, 0.0], atol=1e-9)
    with pytest.raises(ValueError, match=r"'goal' = \(0.35, -0.4, 0\) puts object 'box' over"):
        vi_env.reset(seed=0, options={**PUSH, "goal": (0.35, -0.4, 0)})


def test_round_household_footprint_uses_the_radius(hh_env):
    objs = ["bowl", "sponge"]  # bowl: a cylinder of radius 0.08
    with pytest.raises(
        ValueError, match=r"'goal' = \(0.33, 0, 0\) puts object 'bowl'.*\(radius\).*0.41\]"
    ):
        hh_env.reset(seed=0, options={"objects": objs, "goal": (0.33, 0.0, 0.0)})
    with pytest.raises(ValueError, match=r"'object_pose'.*'cracker_box'.*half extents"):
        hh_env.reset(seed=0, options={"objects": ["cracker_box"], "object_pose": (0.0, 0.4, 0)})
    _, info = hh_env.reset(seed=0, options={"objects": objs, "goal": (0.3, 0.0, 0.0)})
    assert info["target"] == "bowl"


def test_options_a_scenario_ignores_are_refused_with_its_name(vi_env, hh_env):
    cases = [
        (
            hh_env,
            {"friction_patch": "center"},
            "'friction_patch' does not apply to scenario "
            "'household' (used by scenario(s) ['visually_identical'])",
        ),
        (
            vi_env,
            {"objects": ["mug"]},
            "'objects' does not apply to scenario "
            "'visually_identical' (used by scenario(s) ['household'])",
        ),
        (
            vi_env,
            {"object_set": "unseen"},
            "'object_set' does not apply to scenario 'visually_identical' (a constructor argument)",
        ),
        (
            vi_env,
            {"speed": 1},
            "unknown reset option(s) ['speed'] for scenario "
            "'visually_identical'; allowed: ('object_pose', 'ee_start', 'goal', 'friction_patch')",
        ),
    ]
    for env, opts, msg in cases:
        with pytest.raises(ValueError) as exc:
            env.reset(seed=0, options=opts)
        assert msg in str(exc.value) and "\n" not in str(exc.value)
    with pytest.raises(
        ValueError,
        match=r"friction_patch applies to scenario\(s\) "
        r"\['visually_identical'\] only, got friction_patch='center' with "
        r"scenario='household'",
    ):
        TactilePushEnv("household", friction_patch="center")


def test_step_before_reset_and_after_the_end_raise():
    env = TactilePushEnv()
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        env.step(np.zeros(2, np.float32))
    env.reset(seed=0, options=PUSH)
    for _ in range(3):
        env.step(np.zeros(2, np.float32))
    a = env._obj["box"].qadr
    env.data.qpos[a] = 0.5  # carry the box past the table edge
    mujoco.mj_forward(env.model, env.data)
    _, _, term, trunc, _ = env.step(np.zeros(2, np.float32))
    assert term and not trunc
    with pytest.raises(
        RuntimeError,
        match=r"the episode ended at step 4 \(terminated: the target left the table\); "
        r"call reset\(\) to start a new one",
    ):
        env.step(np.zeros(2, np.float32))
    env.reset(seed=0, options=PUSH)  # a reset starts a new episode
    _, _, term, _, _ = env.step(np.zeros(2, np.float32))
    assert not term
    # restoring a live state makes the episode steppable again
    state = env.get_sim_state()
    env.data.qpos[a] = 0.5
    mujoco.mj_forward(env.model, env.data)
    assert env.step(np.zeros(2, np.float32))[2]
    env.set_sim_state(state)
    assert not env.step(np.zeros(2, np.float32))[2]
    check_env(env, skip_render_check=True)  # gymnasium's checker still passes
    env.close()
