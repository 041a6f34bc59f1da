"""WorldModelPredictor on a freshly built (untrained) small SPOTS checkpoint: the adapter, not
the model's skill: shapes, units, pose integration, exact vs fast mode, planning through it."""

import numpy as np
import pytest
import torch

from controller.costs import CostConfig, GoalCost
from controller.planners import CEMConfig, CEMPlanner
from controller.predictors import WorldModelPredictor
from worldmodel.pose import MarkerPoseEstimator

wm = pytest.importorskip("worldmodel")
from envs.limits import DEFAULT_LIMITS  # noqa: E402
from worldmodel.checkpoint import save  # noqa: E402
from worldmodel.data import Normalizer  # noqa: E402


class _Env:
    # What the predictors read from an env: its limits (speed, dt, workspace).
    unwrapped = type("Unwrapped", (), {"limits": DEFAULT_LIMITS})()


ENV = _Env()

CALIB = {
    "width": 64,
    "height": 64,
    "homography": [[-12.5, 82.0, 31.5], [61.75, 0.0, 27.5], [-0.4, 0.0, 1.0]],
    "marker_rgb": {"a": [255, 0, 255], "b": [0, 255, 255]},
    "marker_offset": 0.04,
}


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    torch.manual_seed(0)
    model = wm.make_model("spots", preset="small")
    model.pose_readout_trained.fill_(True)  # lets the fast path run (weights are untrained)
    norm = Normalizer([1.0, 0.5, 0.5], [-0.2, -0.3, 0.0, 0, 0, 0, 0], [0.25, 0.3, 0.05, 1, 1, 1, 1])
    d = tmp_path_factory.mktemp("ck") / "spots_small"
    save(d, model, norm)
    return d


def _obs(x=0.0):
    rng = np.random.default_rng(0)
    return {
        "image": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
        "tactile": np.zeros((4, 4, 3), np.float32),
        "ee_pose": np.array([x, 0.01, 0.022, 0.0, 0.7071, 0.7071, 0.0]),
    }


def test_exact_and_fast_modes_shapes_and_units(ckpt):
    cand = torch.rand(3, 2, 2) * 2 - 1
    ex = WorldModelPredictor(ckpt, mode="exact")
    ex.reset(ENV, _obs(), {})
    ex.observe(_obs(0.005), {})
    out = ex.rollout(cand)
    assert out["image"].shape == (3, 2, 64, 64, 3)
    assert 0.0 <= float(out["image"].min()) and float(out["image"].max()) <= 255.0
    assert out["tactile"].shape == (3, 2, 4, 4, 3)
    fut = ex.future_poses(cand)
    np.testing.assert_allclose(fut[:, 0, :2], 0.005 * cand[:, 0].numpy() + [0.005, 0.01], atol=1e-6)
    np.testing.assert_allclose(fut[..., 2:], np.broadcast_to(_obs()["ee_pose"][2:], (3, 2, 5)))
    fa = WorldModelPredictor(ckpt, mode="fast")
    fa.reset(ENV, _obs(), {})
    o2 = fa.rollout(cand)
    assert o2["object_pose"].shape == (3, 2, 3) and "image" not in o2
    assert o2["tactile"].shape == (3, 2, 4, 4, 3)
    # Same model, same seed: the taxel predictions of the two modes come from the same latents
    # only when no frame is re-encoded; at least they are finite and deterministic.
    assert torch.isfinite(o2["tactile"]).all()
    assert torch.equal(fa.rollout(cand)["tactile"], o2["tactile"])


def test_plans_through_the_model_deterministically(ckpt):
    p = WorldModelPredictor(ckpt, mode="exact", seed=1)
    p.reset(ENV, _obs(), {})

    def plan_once():
        cost = GoalCost(CostConfig().with_env(DEFAULT_LIMITS), MarkerPoseEstimator(CALIB))
        cost.set_state([0.1, 0.0, 0.0], [0.05, 0.0, 0.0])
        pl = CEMPlanner(CEMConfig(horizon=1, population=3, elites=2, iterations=1))
        return pl.plan(p.rollout, cost)

    a, b = plan_once(), plan_once()
    assert torch.equal(a.actions, b.actions) and np.isfinite(a.cost)


def test_bad_mode_and_missing_checkpoint(ckpt, tmp_path):
    with pytest.raises(ValueError, match="mode must be 'exact' or 'fast', got 'pixel'"):
        WorldModelPredictor(ckpt, mode="pixel")
    with pytest.raises((ValueError, FileNotFoundError)):
        WorldModelPredictor(tmp_path / "nothing")
