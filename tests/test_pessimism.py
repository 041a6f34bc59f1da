"""The cost's pessimism term (issue 24, item 4): an ensemble's disagreement (``pose_std``)
priced like goal error, hand-computed; off by default and for predictors without an ensemble,
bit for bit; refusals; the benchmark's --pessimism flag and its cache key."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import benchmarks.push_to_goal as ptg
from benchmarks.common import BenchConfig, make_controller
from controller.costs import CostConfig, GoalCost, disagreement
from controller.dynamics import DynamicsPredictor
from controller.predictors import OraclePredictor
from core.limits import DEFAULT_LIMITS
from envs.tasks import sample_task
from worldmodel.models.dynamics import DynamicsConfig, PoseDynamics, save_dynamics

GOAL = torch.tensor([0.10, 0.05, 0.3])
H = 3
# One std in each component: |(6 mm, 8 mm)| = 1 cm = 0.5 pos_scale, 2 deg = 0.2 yaw_scale.
STD = (0.006, 0.008, math.radians(2.0))
S_UNIT = 0.01 / 0.02 + 2.0 / 10.0  # s of STD in tolerance units: 0.7
# The terms of the cost before the option (GoalCost.terms' keys, in order).
OLD_TERMS = ["goal_final", "goal_progress", "approach", "slip", "contact_loss", "force",
             "smooth", "prior", "confidence"]  # fmt: skip


def cost(**kw) -> GoalCost:
    c = GoalCost(CostConfig(**kw).with_env(DEFAULT_LIMITS))
    c.set_state(GOAL, object_pose=torch.zeros(3), prev_action=torch.tensor([0.2, -0.1]))
    return c


def head_like(k: int = 2, std_scale=(0.0, 1.0)) -> dict:
    """A head's rollout of k candidates with the same mean path (H steps from the origin
    towards the goal, the fingertip behind) and member std growing along the horizon, candidate
    i's scaled by std_scale[i]."""
    frac = torch.arange(1, H + 1, dtype=torch.float32)[:, None] / H  # (H, 1)
    pose = (0.5 * GOAL * frac).expand(k, H, 3).clone()
    std = torch.tensor(STD)[None, None] * frac[None] * torch.tensor(std_scale)[:, None, None]
    ee = torch.tensor([-0.03, -0.02]).expand(k, H, 2).clone()
    return {"object_pose": pose, "pose_std": std, "ee_xy": ee}


def test_larger_disagreement_costs_kappa_times_the_scaled_std_more():
    kappa = 2.0
    preds, cand = head_like(), torch.full((2, H, 2), 0.3)
    c = cost(pessimism=kappa)
    total, terms = c(preds, cand), c.terms(preds, cand)
    # By hand: s_t = 0.7 * t / H, so s_{H-1} = 0.7 and mean_t s_t = 0.7 * 2 / 3; the goal
    # terms' weights (final 1.0, progress 0.5) -> 2 * (0.7 + 0.5 * 0.4667) = 1.8667.
    expect = kappa * (1.0 * S_UNIT + 0.5 * S_UNIT * 2 / 3)
    assert expect == pytest.approx(1.866667, abs=1e-6)
    assert terms["pessimism"].tolist() == pytest.approx([0.0, expect], abs=1e-5)
    for k in OLD_TERMS:  # equal means: every other term is the same for both
        assert torch.equal(terms[k][0], terms[k][1]), k
    assert float(total[1] - total[0]) == pytest.approx(expect, abs=1e-5)
    assert int(total.argmin()) == 0  # the planner's pick: the candidate the members agree on
    # The goal terms' own weights carry over: final only, weight 2 -> kappa * 2 * s_{H-1}.
    t = cost(pessimism=kappa, final_weight=2.0, progress_weight=0.0).terms(preds, cand)
    assert float(t["pessimism"][1]) == pytest.approx(kappa * 2.0 * S_UNIT, abs=1e-5)
    # The per-step s_t itself.
    s = disagreement(preds["pose_std"], CostConfig())
    np.testing.assert_allclose(s[1].numpy(), S_UNIT * np.arange(1, H + 1) / H, atol=1e-6)


def test_kappa_zero_is_the_cost_without_the_option_bit_for_bit():
    preds, cand = (
        head_like(std_scale=(0.5, 3.0)),
        torch.randn(2, H, 2, generator=torch.Generator().manual_seed(0)),
    )
    for c in (cost(), cost(pessimism=0.0)):
        terms = c.terms(preds, cand)
        assert list(terms) == OLD_TERMS  # no pessimism term while off
        old = torch.stack([terms[k] for k in OLD_TERMS]).sum(0)  # the cost before the option
        assert torch.equal(c(preds, cand), old)
        no_std = {k: v for k, v in preds.items() if k != "pose_std"}
        assert torch.equal(c(preds, cand), c(no_std, cand))
    assert float(cost(pessimism=0.1)(preds, cand)[1]) > float(old[1])  # on: it does count


def test_predictors_without_an_ensemble_are_unchanged_by_the_weight():
    cand = torch.full((2, H, 2), 0.3)
    oracle_like = {k: v for k, v in head_like().items() if k != "pose_std"}
    tac = torch.zeros(2, H, 4, 4, 3)
    tac[..., 0] = 0.3
    latent_like = {**oracle_like, "tactile": tac, "pose_confidence": torch.full((2, H), 0.9)}
    for preds in (oracle_like, latent_like):
        off, on = cost(), cost(pessimism=5.0)
        assert torch.equal(on(preds, cand), off(preds, cand))
        assert "pessimism" not in on.terms(preds, cand)


def test_refusals_name_the_value_and_the_allowed_range():
    for bad in (-0.5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=rf"pessimism must be a finite number >= 0, got {bad}"):
            CostConfig(pessimism=bad)
        with pytest.raises(
            ValueError, match=rf"--pessimism must be a finite number >= 0, got {bad}"
        ):
            BenchConfig(predictor=["oracle"], pessimism=bad)
    c, cand = cost(pessimism=1.0), torch.zeros(2, H, 2)
    with pytest.raises(ValueError, match=r"pose_std must be \(K, H, 3\).*got \(2, 3, 2\)"):
        c({**head_like(), "pose_std": torch.zeros(2, H, 2)}, cand)
    with pytest.raises(
        ValueError, match=r"pose_std gives \(K, H\) = \(2, 2\); object_pose gives \(2, 3\)"
    ):
        c({**head_like(), "pose_std": torch.zeros(2, 2, 3)}, cand)
    with pytest.raises(ValueError, match="pose_std must be >= 0"):
        c({**head_like(), "pose_std": -torch.ones(2, H, 3)}, cand)


def test_cli_flag_reaches_every_mpc_arm_and_keeps_default_cache_keys(capsys):
    cfg = ptg.parse_args(["--predictor", "oracle", "vision", "heuristic", "--pessimism", "0.5"])
    assert cfg.pessimism == 0.5 and cfg.run_config()["pessimism"] == 0.5
    for arm in ("oracle", "vision"):  # the oracle has no pose_std: the term stays off there
        assert make_controller(arm, cfg, seed=0).config.cost.pessimism == 0.5
    base = ptg.parse_args(["--predictor", "oracle", "vision", "heuristic"])
    assert base.pessimism == 0.0 and "pessimism" not in base.run_config()
    assert make_controller("vision", base, seed=0).config.cost == CostConfig()
    same = BenchConfig(predictor=["oracle", "vision", "heuristic"], pessimism=0.0)
    assert set(cfg.run_config()) - set(base.run_config()) == {"pessimism"}
    key = ptg.cache_key(base, {}, "v")
    assert ptg.cache_key(same, {}, "v") == key != ptg.cache_key(cfg, {}, "v")
    with pytest.raises(SystemExit) as exit_:
        ptg.parse_args(["--predictor", "oracle", "--pessimism", "nan"])
    assert exit_.value.code == 2
    assert "--pessimism must be a finite number >= 0, got nan" in capsys.readouterr().err


def disagreeing_head(tmp_path, offsets):
    """A head whose members each predict a constant per-step increment (decoder zeroed)."""
    blocks = ("rel_true", "prev_action", "frame")
    names = tuple(f"{b}[{i}]" for b, n in (("rel_true", 4), ("prev_action", 2), ("frame", 2))
                  for i in range(n))  # fmt: skip
    model = PoseDynamics(DynamicsConfig(feature_names=names, horizon=5, hidden=32,
                                        members=len(offsets), blocks=blocks))  # fmt: skip
    with torch.no_grad():
        for m, off in zip(model.members, offsets, strict=True):
            m.decoder[-1].weight.zero_()
            m.decoder[-1].bias.copy_(torch.tensor(off).repeat(5))
    return save_dynamics(tmp_path / "disagree", model, {"rung": "test"})


def test_dynamics_predictor_std_is_priced_and_the_oracles_rollout_is_not(vi_env, tmp_path):
    # Two members, per-step increments (1, 0, 0.02) cm/rad and (3, 0, 0) cm/rad: population
    # std (1 cm, 0, 0.01 rad) per step, t steps -> s_t = t (0.01 / 0.02 + 0.01 / yaw_scale).
    head = disagreeing_head(tmp_path, [(0.01, 0.0, 0.02), (0.03, 0.0, 0.0)])
    task = sample_task(vi_env, "turn", 7, friction_patch="center")
    obs, info = vi_env.reset(seed=7, options=dict(task.options))
    cand = torch.zeros(2, 5, 2)
    pred = DynamicsPredictor(head)
    pred.reset(vi_env, obs, info)
    out = pred.rollout(cand)
    c = cost(pessimism=1.5)
    c.set_state(obs["desired_goal"], object_pose=info["object_pose"])
    s = np.arange(1, 6) * (0.5 + 0.01 / math.radians(10.0))
    expect = 1.5 * (1.0 * s[-1] + 0.5 * s.mean())
    assert c.terms(out, cand)["pessimism"].tolist() == pytest.approx([expect] * 2, rel=1e-5)
    oracle = OraclePredictor("true")
    oracle.reset(vi_env, obs, info)
    truth = oracle.rollout(torch.zeros(2, 3, 2))
    assert "pose_std" not in truth
    off = cost()
    off.set_state(obs["desired_goal"], object_pose=info["object_pose"])
    assert torch.equal(c(truth, torch.zeros(2, 3, 2)), off(truth, torch.zeros(2, 3, 2)))
