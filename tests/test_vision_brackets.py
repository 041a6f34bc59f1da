"""Vision-only oracle brackets: the oracle that knows only what the camera saw, its object
belief carried forward through occluded frames by the simulator (blind or true patch)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import benchmarks.common as common
import benchmarks.push_to_goal as ptg
from controller import CEMConfig, MPCConfig, MPCController, run_episode
from controller.predictors import OraclePredictor
from envs import physics

START = dict(object_pose=(0.0, 0.0, 0.0), ee_start=(-0.075, 0.02))
PUSH = np.array([0.8, 0.0], np.float32)


def _mpc(predictor: OraclePredictor) -> MPCController:
    plan = CEMConfig(horizon=4, population=12, iterations=1, elites=3)
    return MPCController(predictor, MPCConfig(planner=plan), seed=1)


def _actions(env, predictor: OraclePredictor, patch: str, steps: int = 10) -> np.ndarray:
    log = run_episode(
        env,
        _mpc(predictor),
        seed=0,
        options={**START, "goal": (0.06, 0.0, 0.3), "friction_patch": patch},
        max_steps=steps,
        stop_on_success=False,
    )
    return np.array([s["u"] for s in log.steps])


def test_names_and_bad_input(vi_env):
    names = [OraclePredictor(b, vision_only=True).name for b in ("true", "blind", "mirror")]
    assert names == ["oracle-vision-patch", "oracle-vision", "oracle-vision-mirror"]

    obs, info = vi_env.reset(seed=0, options=START)
    info.pop("occluded")
    with pytest.raises(ValueError, match="needs an env whose info has 'occluded'"):
        OraclePredictor("blind", vision_only=True).reset(vi_env, obs, info)


def test_rollout_from_a_given_state_equals_the_rollout_taken_in_it(vi_env):
    vi_env.reset(seed=0, options={**START, "friction_patch": "corner_br"})
    push = np.tile(PUSH.astype(np.float64), (2, 6, 1))
    then = vi_env.get_sim_state()
    ref = vi_env.oracle_rollout(push, belief={"friction_patch": "none"})
    for _ in range(9):
        vi_env.step(PUSH)
    now = vi_env.get_sim_state()
    got = vi_env.oracle_rollout(push, belief={"friction_patch": "none"}, state=then)
    assert np.array_equal(vi_env.get_sim_state(), now)  # the env is restored exactly
    for k in ref:
        assert np.array_equal(ref[k], got[k]), k
    assert not np.array_equal(vi_env.oracle_rollout(push)["object_pose"], got["object_pose"])


@pytest.mark.parametrize("belief", ["true", "blind"])
def test_without_occlusion_it_plans_like_the_oracle_bit_for_bit(vi_env, belief):
    # Every frame is seen, so the belief is the truth and the rollouts start from the true
    # state: the same actions as the oracle (or oracle-blind) of the same belief, bit for bit.
    torch.set_num_threads(1)
    ref = _actions(vi_env, OraclePredictor(belief), "corner_fl")
    vision = _actions(vi_env, OraclePredictor(belief, vision_only=True), "corner_fl")
    assert np.array_equal(ref, vision)
    assert np.abs(ref).max() > 0.1  # it did move


def _pose_errors(env, patch: str, steps: int = 14) -> tuple[list[bool], np.ndarray]:
    """Straight push under after_contact occlusion: (occluded per step, (steps, 2 beliefs,
    2) position (m) and |yaw| (rad) error of the blind and the true-patch belief)."""
    obs, info = env.reset(seed=0, options={**START, "friction_patch": patch})
    preds = [OraclePredictor("blind", vision_only=True), OraclePredictor("true", vision_only=True)]
    for p in preds:
        p.reset(env, obs, info)
    occluded, errs = [], []
    for _ in range(steps):
        obs, _, _, _, info = env.step(PUSH)
        for p in preds:
            p.observe(obs, info)
        occluded.append(info["occluded"])
        true = info["object_pose"]
        row = []
        for p in preds:
            b = true if p.objects is None else physics.pose_from_qpos(p.objects[0, :7])
            row.append([np.linalg.norm(b[:2] - true[:2]), abs(physics.wrap(b[2] - true[2]))])
        errs.append(row)
    return occluded, np.array(errs)


def test_under_occlusion_the_blind_belief_drifts_and_the_true_patch_carries_exactly(
    occluded_env,
):
    # Measured (corner_fl, 0.8 push): contact and occlusion from step 7; after 8 occluded
    # steps the blind belief is 1.5 cm and 0.26 rad off. The true-patch belief carries the
    # last seen state through the executed actions exactly (deterministic simulator, the robot
    # state from proprioception): error 0 to the bit, so oracle-vision-patch plans like the
    # oracle here; the touch-relevant gap is oracle minus oracle-vision.
    occluded, err = _pose_errors(occluded_env, "corner_fl")
    n = sum(occluded)
    assert occluded[-n:] == [True] * n and n >= 6
    assert np.all(err[:-n] == 0)  # seen frames: the truth
    blind, patch = err[-1, 0], err[-1, 1]
    assert blind[0] > 0.008 and blind[1] > 0.15
    assert np.all(err[-n:, 1] == 0)
    assert err[-1, 0, 1] > err[-n + 1, 0, 1] > 0  # the blind drift grows
    assert patch[1] == 0


def test_under_occlusion_the_patch_bracket_plans_like_the_oracle_and_the_blind_one_does_not(
    occluded_env,
):
    torch.set_num_threads(1)
    steps = 14
    oracle = _actions(occluded_env, OraclePredictor("true"), "corner_fl", steps)
    patch = _actions(occluded_env, OraclePredictor("true", vision_only=True), "corner_fl", steps)
    blind = _actions(occluded_env, OraclePredictor("blind"), "corner_fl", steps)
    vision = _actions(occluded_env, OraclePredictor("blind", vision_only=True), "corner_fl", steps)
    assert np.array_equal(oracle, patch)
    # Planned from the drifted belief once the push is occluded (before: the same actions).
    first = int(np.flatnonzero(np.any(blind != vision, axis=1))[0])
    assert 3 <= first < steps


def test_belief_upkeep_leaves_the_real_episode_bit_identical(occluded_env):
    def states(track: bool) -> np.ndarray:
        obs, info = occluded_env.reset(seed=0, options={**START, "friction_patch": "corner_bl"})
        pred = OraclePredictor("blind", vision_only=True)
        pred.reset(occluded_env, obs, info)
        out = []
        for _ in range(10):
            if track:
                pred.rollout(torch.zeros(2, 3, 2))
            obs, _, _, _, info = occluded_env.step(PUSH)
            if track:
                pred.observe(obs, info)
            out.append(occluded_env.get_sim_state())
        assert info["occluded"] and (pred.objects is not None) == track
        return np.array(out)

    assert np.array_equal(states(False), states(True))


def test_benchmark_arms_and_occlusion_options(capsys):
    arms = ["--predictor", "oracle-vision", "oracle-vision-patch"]
    cfg = ptg.parse_args([*arms, "--occlusion", "after_contact", "--occlusion-steps", "10"])
    assert cfg.env_kwargs() == {"occlusion": "after_contact", "occlusion_steps": 10}
    assert cfg.run_config()["occlusion"] == "after_contact"
    preds = [common.make_controller(p, cfg, seed=0).predictor for p in cfg.predictor]
    assert [(p.name, p.belief, p.vision_only) for p in preds] == [
        ("oracle-vision", "blind", True),
        ("oracle-vision-patch", "true", True),
    ]
    env = common.get_env("visually_identical", "unseen", cfg.env_kwargs())
    assert env.unwrapped.occlusion.mode == "after_contact"
    assert common.get_env("visually_identical", "unseen", {}) is not env
    dropout = ptg.parse_args([*arms, "--occlusion", "dropout", "--occlusion-p", "0.2"])
    assert dropout.env_kwargs() == {
        "occlusion": "dropout",
        "occlusion_p": 0.2,
        "occlusion_burst": 5,
    }
    # the oracle brackets' planning budget, not the world models'
    assert cfg.planner_config("oracle-vision") == cfg.planner_config("oracle")
    # the occlusion options apply to every suite of the run (the default: turn, turn-occluded)
    assert cfg.env_kwargs("turn") == cfg.env_kwargs("turn-occluded") == cfg.env_kwargs()
    # without them each suite keeps its own, and the run config (and so the episode cache key)
    # is as before
    plain = ptg.parse_args(["--predictor", "oracle"])
    assert plain.env_kwargs("turn") == {} and "occlusion" not in plain.run_config()
    for argv, message in [
        (["--occlusion", "after_contact", "--occlusion-p", "0.2"], "occlusion_p applies to"),
        (["--scenario", "household", "--predictor", "oracle-vision"], "information brackets"),
    ]:
        with pytest.raises(SystemExit):
            ptg.parse_args(argv)
        assert message in capsys.readouterr().err


def test_under_occlusion_the_cost_reads_the_predictors_own_current_pose(occluded_env):
    # The camera's last confident pose goes stale once the push is hidden; the MPC's cost then
    # reads the predictor's estimate: the oracle's truth, the brackets' carried state (the true
    # patch carries exactly, the blind one drifts). Seen frames: the camera's pose.
    opts = {**START, "goal": (0.06, 0.0, 0.3), "friction_patch": "corner_fl"}
    for pred in (OraclePredictor("true"), OraclePredictor("true", vision_only=True),
                 OraclePredictor("blind", vision_only=True)):  # fmt: skip
        log = run_episode(occluded_env, _mpc(pred), seed=0, options=opts, max_steps=22,
                          stop_on_success=False)  # fmt: skip
        truth = [np.asarray(opts["object_pose"])] + [
            np.asarray(s["object_pose"]) for s in log.steps
        ]
        hidden = [s["pose_confidence"] < 0.3 for s in log.steps]
        assert 4 <= sum(hidden) < len(hidden)
        for t, s in enumerate(log.steps):
            assert s["pose_source"] == ("predictor" if hidden[t] else "camera")
            err = np.abs(np.asarray(s["pose_estimate"]) - truth[t])[:2].max()
            if hidden[t] and pred.belief == "true":
                assert err < 1e-9  # the truth, or the true patch carried exactly
        if pred.belief == "blind":
            last = np.abs(np.asarray(log.steps[-1]["pose_estimate"]) - truth[-2])
            assert last[:2].max() > 1e-4  # the blind carry drifts from the truth
    seen = OraclePredictor("blind", vision_only=True)
    obs, info = occluded_env.reset(seed=0, options=opts)
    seen.reset(occluded_env, obs, info)
    assert seen.current_pose() is None  # sees: no estimate of its own


def test_occluded_pose_camera_keeps_the_stale_camera_pose(occluded_env):
    opts = {**START, "goal": (0.06, 0.0, 0.3), "friction_patch": "corner_fl"}
    plan = CEMConfig(horizon=4, population=12, iterations=1, elites=3)
    ctrl = MPCController(OraclePredictor("true"), MPCConfig(planner=plan, occluded_pose="camera"))
    log = run_episode(occluded_env, ctrl, seed=0, options=opts, max_steps=22,
                      stop_on_success=False)  # fmt: skip
    hidden = [s for s in log.steps if s["pose_confidence"] < 0.3]
    assert hidden and all(s["pose_source"] == "camera" for s in hidden)
    assert len({tuple(s["pose_estimate"]) for s in hidden}) == 1  # the last confident one
    with pytest.raises(ValueError, match=r"occluded_pose must be one of \('predictor', 'camera'\)"):
        MPCConfig(occluded_pose="belief")
    cfg = common.BenchConfig(predictor=["oracle"], occluded_pose="camera")
    assert "occluded_pose" in cfg.run_config()
    assert "occluded_pose" not in common.BenchConfig(predictor=["oracle"]).run_config()
    assert common.make_controller("oracle", cfg, seed=0).config.occluded_pose == "camera"
