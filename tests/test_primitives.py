"""Push-primitive planning (controller.primitives): the geometry of the routes around the box,
the candidates' actions, the score, the receding-horizon choice on a toy dynamics, and the
simulator oracle arm on a real task."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from benchmarks.common import BenchConfig, get_env, make_controller, make_tasks
from controller import run_episode
from controller.primitives import (
    PrimitiveConfig,
    PrimitiveController,
    push_primitives,
    route,
    score,
    segment_hits_box,
)

STEP = 0.005  # m per step at |action| = 1 (dt 0.1 s x 0.05 m/s)


def test_segment_box_intersection():
    half = np.array([1.0, 0.5])
    assert segment_hits_box(np.array([-2.0, 0.0]), np.array([2.0, 0.0]), half)
    assert not segment_hits_box(np.array([-2.0, 0.6]), np.array([2.0, 0.6]), half)
    assert not segment_hits_box(np.array([-2.0, 0.5]), np.array([2.0, 0.5]), half)  # grazing
    assert segment_hits_box(np.array([0.0, 0.0]), np.array([0.1, 0.1]), half)  # inside
    assert not segment_hits_box(np.array([1.5, 1.0]), np.array([3.0, -1.0]), half)


def grown(cfg: PrimitiveConfig) -> np.ndarray:
    return np.asarray(cfg.half_extents) + cfg.finger_radius


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.0])
def test_routes_are_direct_when_clear_and_go_round_the_box_otherwise(yaw):
    cfg = PrimitiveConfig()
    box = np.array([0.03, -0.02, yaw])
    rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    world = lambda p: rot @ np.asarray(p) + box[:2]  # noqa: E731
    a, b = world([-0.09, 0.0]), world([-0.09, 0.05])  # both behind the -x face
    assert len(route(a, b, box, cfg)) == 2
    a, b = world([-0.09, 0.0]), world([0.09, 0.0])  # from behind to the front: blocked
    path = route(a, b, box, cfg)
    assert len(path) == 4 and np.allclose(path[0], a) and np.allclose(path[-1], b)
    for p, q in itertools.pairwise(path):
        assert not segment_hits_box(rot.T @ (p - box[:2]), rot.T @ (q - box[:2]), grown(cfg))


def test_candidates_reach_their_contact_point_then_push_into_the_face():
    cfg = PrimitiveConfig(offsets=(0.3,), angles=(0.0,), directions=4)
    box = np.array([0.0, 0.0, 0.0])
    ee = np.array([-0.12, 0.0])
    cand = push_primitives(box, ee, STEP, cfg)
    # From behind the -x face only that face's route leaves >= 4 pushing steps of the 40:
    # one face push, 4 straight pushes, stay.
    assert cand.shape == (1 + 4 + 1, cfg.lookahead, 2)
    assert np.all(np.abs(cand) <= 1.0) and np.all(cand[-1] == 0)
    np.testing.assert_allclose(cand[1], np.repeat([[cfg.push_speed, 0.0]], cfg.lookahead, 0))
    # The face push: the approach ends at the pre-contact point of the -x face at +0.3 of its
    # half length, and the push runs along +x at push_speed to the end.
    pre = np.array([-(0.0505 + cfg.finger_radius + cfg.standoff), 0.3 * 0.0805])
    path = np.cumsum(cand[0], 0) * STEP + ee
    pushing = np.flatnonzero(np.all(np.isclose(cand[0], [cfg.push_speed, 0.0]), 1))
    first = pushing[0]
    assert np.allclose(path[first - 1], pre, atol=1e-9)
    assert np.all(np.diff(pushing) == 1) and pushing[-1] == cfg.lookahead - 1
    assert first == math.ceil(np.linalg.norm(pre - ee) / STEP)  # straight there at full speed
    # With a longer lookahead the far faces' routes round the box fit too.
    assert len(push_primitives(box, ee, STEP, PrimitiveConfig(
        offsets=(0.3,), angles=(0.0,), directions=4, lookahead=120))) == 4 + 4 + 1  # fmt: skip


def test_score_is_the_best_steps_max_norm_error_plus_time():
    goal = np.array([0.0, 0.0, 0.0])
    pose = np.zeros((3, 4, 3))
    pose[0, :, 0] = [0.04, 0.03, 0.01, 0.02]  # reaches 0.5 (in tolerance units) at step 2
    pose[1, :, 2] = math.radians(20)  # 2.0 every step
    pose[2, 1, 0] = np.nan
    c, t = score(pose, goal, 0.02, math.radians(10), 0.01)
    assert c[0] == pytest.approx(0.5 + 0.02) and t[0] == 2
    assert c[1] == pytest.approx(2.0) and t[1] == 0
    assert c[2] == pytest.approx(0.0)  # step 0 at the goal; the unstable step costs inf only
    pose[2] = np.nan
    assert score(pose, goal, 0.02, math.radians(10), 0.01)[0][2] == math.inf


class ToyEnv:
    """What PrimitiveController.reset reads from an env: limits and success tolerances."""

    class unwrapped:
        success_pos_tol, success_yaw_tol = 0.02, 10.0
        dt, max_speed, ee_workspace = 0.1, 0.05, ((-1.0, 1.0), (-1.0, 1.0))


def test_the_controller_executes_the_best_candidate_and_replans_on_schedule(monkeypatch):
    import controller.primitives as prim

    monkeypatch.setattr(prim, "env_limits", lambda env: ToyEnv.unwrapped)
    calls = []

    def dynamics(cand):  # the box moves with the fingertip's displacement (a glued box)
        calls.append(cand.copy())
        pose = np.zeros((*cand.shape[:2], 3))
        pose[..., :2] = np.cumsum(cand, 1) * STEP
        return pose

    cfg = PrimitiveConfig(replan=3, lookahead=10, directions=8)
    ctrl = PrimitiveController(dynamics, cfg)
    obs = {"desired_goal": np.array([0.03, 0.0, 0.0])}
    info = {"object_pose": np.zeros(3), "ee_target": np.array([-0.07, 0.0, 0.02])}
    ctrl.reset(ToyEnv, obs, info)
    u0, log = ctrl.act(obs, info)
    expected, at = score(dynamics(calls[0]), obs["desired_goal"], 0.02, math.radians(10), 0.003)
    del calls[1:]
    best = int(np.argmin(expected))
    chosen = calls[0][best].copy()
    chosen[at[best] + 1 :] = 0.0  # it reaches the goal: it stays from then on
    assert log["planned"] and np.allclose(u0, chosen[0])
    assert log["plan_cost"] == pytest.approx(expected.min())
    # The straight push along +x reaches the goal: it (or one as good) is chosen.
    assert expected.min() < 1.0 and u0[0] > 0
    # The push brings the box onto the goal (3 cm at 4 mm a step) well inside the lookahead.
    assert 3 <= at[best] < cfg.lookahead - 1 and np.any(calls[0][best][at[best] + 1 :] != 0)
    for t in range(1, 6):
        u, log = ctrl.act(obs, info)
        assert log["planned"] == (t % 3 == 0)
        if not log["planned"]:
            assert np.allclose(u, chosen[t])
    assert len(calls) == 2  # planned at steps 0 and 3; the kept plan is a candidate again


@pytest.mark.parametrize(
    "kw, msg",
    [
        ({"offsets": (1.0,)}, "offsets must lie in (-1, 1)"),
        ({"angles": (2.0,)}, "angles must lie in (-pi/2, pi/2)"),
        ({"push_speed": 1.5}, "at most 1"),
        ({"replan": 0}, "replan must be >= 1, got 0"),
        ({"lookahead": 4, "replan": 6}, "lookahead must be >= 2 and >= replan"),
        ({"clearance": 0.0}, "clearance must be > 0, got 0.0"),
        ({"half_extents": (0.05, -1.0)}, "half_extents must be two sizes > 0"),
    ],
)
def test_bad_configs_are_refused_with_the_value(kw, msg):
    with pytest.raises(ValueError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        PrimitiveConfig(**kw)


def test_the_simulator_arm_reaches_a_turn_task_and_names_itself():
    cfg = BenchConfig(predictor=["oracle-primitive"], suite=["turn"], seed=1, episodes=2)
    job = make_tasks("visually_identical", "turn", cfg)[1]
    env = get_env("visually_identical", cfg.object_set, job["env_kwargs"])
    ctrl = make_controller("oracle-primitive", cfg, seed=job["seed"])
    assert ctrl.name == "oracle-primitive"
    log = run_episode(env, ctrl, seed=job["seed"], options=job["task"], max_steps=job["budget"])
    assert log.summary["success"], log.summary
    planned = [s for s in log.steps if s["planned"]]
    assert len(planned) == math.ceil(len(log.steps) / ctrl.config.replan)
    blind = make_controller("oracle-primitive-blind", cfg, seed=job["seed"])
    vision = make_controller("oracle-primitive-vision", cfg, seed=job["seed"])
    assert blind.predictor.belief == "blind" and not blind.predictor.vision_only
    assert vision.predictor.vision_only and vision.name == "oracle-primitive-vision"


def test_head_arms_plan_primitives_on_chained_heads():
    from benchmarks.arms import PRIMITIVE_HEADS, check_predictor, plans

    cfg = BenchConfig(predictor=["vision-primitive"], suite=["turn"], seed=1, episodes=1)
    for spec in PRIMITIVE_HEADS:
        assert check_predictor(spec) == spec and not plans(spec)
    ctrl = make_controller("spots-primitive-anaesthetised", cfg, seed=0)
    assert isinstance(ctrl, PrimitiveController) and ctrl.predictor.chain
    assert ctrl.predictor.anaesthetised and ctrl.name == "spots-primitive-anaesthetised"
    with pytest.raises(ValueError, match="spots-primitive: push primitives are laid out on the"):
        BenchConfig(predictor=["spots-primitive"], scenario=["household"])
    job = make_tasks("visually_identical", "turn", cfg)[0]
    env = get_env("visually_identical", cfg.object_set, job["env_kwargs"])
    ctrl = make_controller("vision-primitive", cfg, seed=job["seed"])
    seen = []
    rollout = ctrl.predictor.rollout
    ctrl.dynamics = lambda c: (seen.append(c.shape), rollout(c)["object_pose"].numpy())[1]
    log = run_episode(env, ctrl, seed=job["seed"], options=job["task"], max_steps=12)
    # Whole 40-step primitives, predicted by the 10-step head, every `replan` steps.
    assert seen and all(s[1] == ctrl.config.lookahead == 40 for s in seen)
    assert len(seen) == math.ceil(len(log.steps) / ctrl.config.replan)
    assert ctrl.predictor.head.config.horizon == 10
