"""WorldModelPredictor on a freshly built (untrained) small SPOTS checkpoint: the adapter, not
the model's skill: shapes, units, pose integration, exact vs fast mode, planning through it."""

import numpy as np
import pytest
import torch

from controller.costs import CostConfig, GoalCost
from controller.planner_configs import CEMConfig
from controller.planners import CEMPlanner
from controller.predictors import WorldModelPredictor
from core.pose import MarkerPoseEstimator

wm = pytest.importorskip("worldmodel")
from core.limits import DEFAULT_LIMITS  # noqa: E402
from worldmodel.checkpoint import save  # noqa: E402
from worldmodel.data import Normalizer  # noqa: E402


class _Env:
    # What the predictors read from an env: its limits (speed, dt, workspace).
    unwrapped = type("Unwrapped", (), {"limits": DEFAULT_LIMITS})()


ENV = _Env()

from toys import CALIB, CamEnv  # noqa: E402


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


_CamEnv = CamEnv


def _count_calls(p):
    calls = []
    inner = p.model.imagine

    def counted(*a, **k):
        calls.append(a[0].shape[0])
        return inner(*a, **k)

    p.model.imagine = counted
    return calls


@pytest.mark.numerics
def test_episode_memory_filters_every_step_and_context_memory_does_not(ckpt):
    def rollout_with_draws(p, cand):
        """The rollout and the rows of each latent noise draw it made."""
        inner, rows = p.model.model._randn, []

        def spy(n, *a, **k):
            rows.append(n)
            return inner(n, *a, **k)

        p.model.model._randn = spy
        try:
            return p.rollout(cand)["tactile"], rows
        finally:
            del p.model.model._randn

    ep = WorldModelPredictor(ckpt, mode="exact")
    ep.reset(ENV, _obs(), {})
    assert ep.model.state["t"] == 1
    for i in range(4):
        ep.observe(_obs(0.002 * (i + 1)), {})
    assert ep.model.state["t"] == 5
    cand = torch.zeros(2, 3, 2)
    a, draws_ep = rollout_with_draws(ep, cand)
    cx = WorldModelPredictor(ckpt, mode="exact", memory="context")
    cx.reset(ENV, _obs(), {})
    for i in range(4):
        cx.observe(_obs(0.002 * (i + 1)), {})
    b, draws_cx = rollout_with_draws(cx, cand)
    assert a.shape == b.shape == (2, 3, 4, 4, 3)
    # Common random numbers: one noise row per imagined step, shared by both candidates; the
    # old path draws one per candidate. Asserted on the draws, exactly: the two identical
    # candidates' predictions are two rows of one batch, and batched kernels need not give
    # identical rows (MKL's SSE4.2 GEMM, torch's on an AMD EPYC, differs by 1.5e-8 here; the
    # other kernels of docs/experiments/2026-12-18-cross-cpu-tolerances.md by 0). Independent
    # noise moves this untrained model's taxels by as little (1.5e-8), so the values alone
    # could not tell the two paths apart.
    assert draws_ep == [1, 1, 1]
    assert draws_cx[-3:] == [2, 2, 2]
    torch.testing.assert_close(a[0], a[1], rtol=0, atol=1e-6)
    assert (a - b).abs().max() > 1e-6  # the belief remembers more than the last 2 frames
    with pytest.raises(ValueError, match="memory must be 'episode' or 'context', got 'none'"):
        WorldModelPredictor(ckpt, memory="none")


def test_taxel_jacobian_comes_with_the_rollout_and_matches_finite_differences(ckpt):
    from controller.safety import linearise_taxels

    p = WorldModelPredictor(ckpt, mode="fast", seed=2)
    p.reset(ENV, _obs(), {})
    p.observe(_obs(0.004), {})
    cand = torch.tensor([[[0.3, -0.2], [0.1, 0.0]], [[-0.5, 0.4], [0.0, 0.0]]])
    out = p.rollout(cand)
    assert out["tactile_jacobian"].shape == (2, 4, 4, 3, 2)
    for k in range(2):
        f0, jac = linearise_taxels(lambda c: p.rollout(c)["tactile"], cand[k], eps=1e-3)
        np.testing.assert_allclose(out["tactile"][k, 0].reshape(16, 3).numpy(), f0, atol=1e-5)
        got = out["tactile_jacobian"][k].reshape(16, 3, 2).numpy()
        np.testing.assert_allclose(got, jac, atol=5e-3 * max(1.0, np.abs(jac).max()))
    assert np.abs(out["tactile_jacobian"].numpy()).max() > 0
    # at the workspace edge the clip holds the fingertip: no gradient along that axis
    p.obs = {**p.obs, "ee_pose": np.array([DEFAULT_LIMITS.ee_workspace[0][1], 0.01, 0.022,
                                           0.0, 0.7071, 0.7071, 0.0])}  # fmt: skip
    edge = p.rollout(torch.tensor([[[0.5, 0.2]]]))["tactile_jacobian"]
    assert float(edge[..., 0].abs().max()) == 0.0 and float(edge[..., 1].abs().max()) > 0


def test_mpc_uses_the_predictors_jacobian_without_an_extra_call(ckpt, monkeypatch):
    import controller.mpc as mpc

    def no_fd(*a, **k):
        raise AssertionError("finite differences called")

    monkeypatch.setattr(mpc, "linearise_taxels", no_fd)
    p = WorldModelPredictor(ckpt, mode="fast")
    plan = CEMConfig(horizon=3, population=6, elites=2, iterations=2)
    ctrl = mpc.MPCController(p, mpc.MPCConfig(planner=plan))
    obs = {**_obs(), "desired_goal": np.array([0.1, 0.0, 0.0])}
    ctrl.reset(_CamEnv(), obs, {})
    calls = _count_calls(p)
    u, log = ctrl.act(obs, {})
    assert calls == [6, 6]  # the planner's two iterations, nothing else
    assert np.all(np.abs(u) <= 1) and log["filter_status"] != "off"


def test_fast_mode_pose_change_is_added_to_the_last_observed_pose(tmp_path):
    torch.manual_seed(0)
    model = wm.make_model("spots", preset="small", delta_readout=True)
    model.delta_readout_trained.fill_(True)
    norm = Normalizer([1.0, 0.5, 0.5], [-0.2, -0.3, 0.0, 0, 0, 0, 0], [0.25, 0.3, 0.05, 1, 1, 1, 1])
    save(tmp_path / "d", model, norm)
    p = WorldModelPredictor(tmp_path / "d", mode="fast")
    assert p.use_pose_change
    p.reset(_CamEnv(), _obs(), {})
    p.anchor = np.array([0.05, -0.02, 0.3])
    cand = torch.rand(3, 4, 2) * 2 - 1
    out = p.rollout(cand)
    raw = p.model.imagine(p.future_poses(cand), seed=p.seed)["pose_change"]
    np.testing.assert_allclose(out["object_pose"].numpy(), raw.numpy() + p.anchor, atol=1e-6)
    with pytest.raises(ValueError, match="camera_calibration"):
        WorldModelPredictor(tmp_path / "d", mode="fast").reset(ENV, _obs(), {})
