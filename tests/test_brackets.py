"""Information brackets: oracle rollouts on a planning copy whose hidden patch differs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from controller.predictors import OraclePredictor
from core.patches import FRICTION_PATCHES, mirror_patch
from envs.tactile_push import TactilePushEnv

START = dict(object_pose=(0.0, 0.0, 0.0), ee_start=(-0.075, 0.02))


def test_mirror_patch_swaps_left_and_right():
    assert mirror_patch("corner_fl") == "corner_fr" and mirror_patch("corner_br") == "corner_bl"
    assert mirror_patch("edge_l") == "edge_r"
    for p in ("center", "edge_f", "edge_b", "none"):
        assert mirror_patch(p) == p
    assert all(mirror_patch(mirror_patch(p)) == p for p in FRICTION_PATCHES)
    with pytest.raises(ValueError, match="unknown friction patch 'corner'"):
        mirror_patch("corner")


def _push(n: int = 12) -> np.ndarray:
    return np.tile(np.array([[0.8, 0.0]]), (1, n, 1))


def test_belief_rollout_equals_an_env_with_that_patch_and_restores_the_model(vi_env):
    other = TactilePushEnv("visually_identical")
    try:
        vi_env.reset(seed=0, options={**START, "friction_patch": "corner_fl"})
        friction = vi_env.model.geom_friction.copy()
        believed = vi_env.oracle_rollout(_push(), belief={"friction_patch": "corner_fr"})
        assert np.array_equal(vi_env.model.geom_friction, friction)  # restored exactly
        true = vi_env.oracle_rollout(_push())
        other.reset(seed=0, options={**START, "friction_patch": "corner_fr"})
        truly = other.oracle_rollout(_push())
        assert np.array_equal(believed["object_pose"], truly["object_pose"])
        assert np.array_equal(believed["tactile"], truly["tactile"])
        # The belief matters: the mirrored patch turns the box the other way.
        dyaw_true = true["object_pose"][0, -1, 2]
        dyaw_believed = believed["object_pose"][0, -1, 2]
        assert np.sign(dyaw_true) == -np.sign(dyaw_believed) and abs(dyaw_true) > 0.02
    finally:
        other.close()


def test_real_episode_is_bit_identical_after_belief_rollouts(vi_env):
    def episode(with_beliefs: bool) -> np.ndarray:
        vi_env.reset(seed=0, options={**START, "friction_patch": "corner_bl"})
        poses = []
        for _ in range(10):
            if with_beliefs:
                vi_env.oracle_rollout(_push(3), belief={"friction_patch": "none"})
                vi_env.oracle_rollout(_push(3), belief={"friction_patch": "corner_br"})
            _, _, _, _, info = vi_env.step(np.array([0.8, 0.0], np.float32))
            poses.append(vi_env.get_sim_state().copy())
        assert info["friction_patch"] == "corner_bl"
        return np.array(poses)

    assert np.array_equal(episode(False), episode(True))


def test_beliefs_are_refused_where_nothing_is_hidden(hh_env, vi_env):
    hh_env.reset(seed=0)
    with pytest.raises(ValueError, match="not a hidden setting of scenario 'household'"):
        hh_env.oracle_rollout(_push(2), belief={"friction_patch": "none"})
    vi_env.reset(seed=0)
    with pytest.raises(ValueError, match="unknown friction_patch 'sand' in the planning belief"):
        vi_env.oracle_rollout(_push(2), belief={"friction_patch": "sand"})


def test_oracle_predictor_beliefs(vi_env, hh_env):
    assert [OraclePredictor(b).name for b in ("true", "blind", "mirror")] == [
        "oracle",
        "oracle-blind",
        "oracle-mirror",
    ]
    with pytest.raises(ValueError, match=r"belief='psychic'; allowed: \('true', 'blind'"):
        OraclePredictor("psychic")
    obs, info = vi_env.reset(seed=0, options={**START, "friction_patch": "corner_fl"})
    mirror = OraclePredictor("mirror")
    mirror.reset(vi_env, obs, info)
    assert mirror._belief == {"friction_patch": "corner_fr"}
    blind = OraclePredictor("blind")
    blind.reset(vi_env, obs, info)
    assert blind._belief == {"friction_patch": "none"}
    obs, info = hh_env.reset(seed=0)
    with pytest.raises(ValueError, match="needs a scenario with a hidden friction patch"):
        OraclePredictor("blind").reset(hh_env, obs, info)


def test_oracle_macro_actions_look_further_ahead(vi_env):
    obs, info = vi_env.reset(seed=0, options={**START, "friction_patch": "corner_fl"})
    pred = OraclePredictor("true", repeat=3)
    pred.reset(vi_env, obs, info)
    rng = np.random.default_rng(0)
    cand = rng.uniform(-1, 1, (4, 2, 2)).astype(np.float32)
    out = pred.rollout(torch.as_tensor(cand))
    full = vi_env.oracle_rollout(np.repeat(cand.astype(np.float64), 3, axis=1))
    assert out["object_pose"].shape == (4, 2, 3)
    assert np.array_equal(
        out["object_pose"].numpy(), full["object_pose"][:, 2::3].astype(np.float32)
    )
    one = pred.rollout(torch.as_tensor(cand[:, :1]))  # the filter's one-step call: not repeated
    assert np.array_equal(
        one["tactile"].numpy(), vi_env.oracle_rollout(cand[:, :1].astype(np.float64))["tactile"]
    )
    with pytest.raises(ValueError, match="repeat=0; must be an integer >= 1"):
        OraclePredictor(repeat=0)
