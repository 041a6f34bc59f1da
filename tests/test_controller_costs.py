"""Cost terms react in the right direction on hand-made predictions."""

import math

import pytest
import torch

from controller.costs import CostConfig, GoalCost, push_point, slip_terms
from envs.limits import DEFAULT_LIMITS, EnvLimits

GOAL = torch.tensor([0.10, 0.05, 0.3])


def _preds(poses, ee=None, tactile=None):
    """poses: list of (x, y, yaw) final poses -> K candidates, H=3 steps linearly from origin."""
    p = torch.tensor(poses, dtype=torch.float32)[:, None, :]
    frac = torch.tensor([1 / 3, 2 / 3, 1.0])[None, :, None]
    out = {"object_pose": p * frac}
    if ee is not None:
        out["ee_xy"] = torch.tensor(ee, dtype=torch.float32)[:, None, :].expand(-1, 3, -1)
    if tactile is not None:
        out["tactile"] = tactile
    return out


def _cost(**kw):
    c = GoalCost(CostConfig(**kw).with_env(DEFAULT_LIMITS))
    c.set_state(GOAL, object_pose=torch.zeros(3))
    return c


def test_goal_terms_prefer_closer_final_pose_and_yaw():
    c = _cost()
    cand = torch.zeros(3, 3, 2)
    t = c.terms(_preds([(0.10, 0.05, 0.3), (0.05, 0.02, 0.3), (0.10, 0.05, -0.5)]), cand)
    assert float(t["goal_final"][0]) == pytest.approx(0.0, abs=1e-6)
    assert t["goal_final"][1] > t["goal_final"][0] and t["goal_final"][2] > t["goal_final"][0]
    # Tolerance units: 0.8 rad off = 0.8 / (10 deg) * yaw_weight.
    assert float(t["goal_final"][2]) == pytest.approx(0.8 / math.radians(10) * 0.5, rel=1e-4)
    total = c(_preds([(0.10, 0.05, 0.3), (0.05, 0.02, 0.3)]), torch.zeros(2, 3, 2))
    assert total[0] < total[1]


def test_progress_prefers_getting_there_earlier():
    c = _cost(final_weight=0.0)
    early = {"object_pose": GOAL.expand(1, 3, 3).clone()}
    late = {"object_pose": torch.stack([torch.zeros(3), torch.zeros(3), GOAL])[None]}
    cand = torch.zeros(1, 3, 2)
    assert c.terms(early, cand)["goal_progress"] < c.terms(late, cand)["goal_progress"]
    assert float(c.terms(early, cand)["goal_final"]) == 0.0


def test_approach_term_pulls_fingertip_behind_object():
    c = _cost(pull=0.0)
    behind = push_point(torch.zeros(2), GOAL[:2], 0.07)
    assert float(behind @ GOAL[:2]) < 0  # behind = on the far side from the goal
    near = 0.5 * behind  # on the push line, closer to the object
    ee = [behind.tolist(), near.tolist(), [0.2, 0.1], [-0.05, 0.1]]
    t = c.terms(_preds([(0, 0, 0)] * 4, ee=ee), torch.zeros(4, 3, 2))
    assert float(t["approach"][0]) < 1e-5 and float(t["approach"][1]) < 1e-5
    assert t["approach"][2] > t["approach"][3] > 1e-3  # off the line: penalised by distance
    c = _cost(pull=0.3)
    t = c.terms(_preds([(0, 0, 0)] * 2, ee=ee[:2]), torch.zeros(2, 3, 2))
    assert t["approach"][1] < t["approach"][0]  # the pull draws it into contact
    c.set_state(GOAL, object_pose=GOAL)  # at the goal: no approach shaping
    assert (
        float(c.terms(_preds([(0, 0, 0)], ee=[[0.2, 0.1]]), torch.zeros(1, 3, 2))["approach"]) == 0
    )


def _tac(normal, shear, k=1):
    t = torch.zeros(k, 3, 4, 4, 3)
    t[..., 1, :, 0] = normal  # one row of 4 taxels
    t[..., 1, :, 1] = shear
    return t


def test_slip_terms_directions():
    cfg = CostConfig(mu_limit=0.6).with_env(DEFAULT_LIMITS)  # an explicit, kept override
    assert cfg.mu_limit == 0.6 and cfg.max_normal == DEFAULT_LIMITS.taxel_max_normal
    low = slip_terms(_tac(1.0, 0.3), cfg, pushing=True)
    high = slip_terms(_tac(1.0, 0.9), cfg, pushing=True)
    assert float(low["slip"]) == 0.0
    # Normal-weighted mean excess ratio per step, summed over the 3 steps.
    assert float(high["slip"]) == pytest.approx(3 * (0.9 - 0.6), rel=1e-5)
    # A lightly loaded fringe taxel with a huge ratio barely counts next to a loaded contact.
    fringe = _tac(2.0, 0.0)
    fringe[..., 0, 0, 0], fringe[..., 0, 0, 1] = 0.06, 0.5  # ratio 8.3 on 0.06 N
    ref = 3 * (0.5 - 0.6 * 0.06) / (4 * 2.0 + 0.06)
    assert float(slip_terms(fringe, cfg, True)["slip"]) == pytest.approx(ref, rel=1e-5)
    # Shear on taxels out of contact does not count.
    assert float(slip_terms(_tac(0.01, 0.9), cfg, pushing=True)["slip"]) == 0.0
    lost = slip_terms(_tac(0.0, 0.0), cfg, pushing=True)
    assert float(lost["contact_loss"]) == pytest.approx(3.0)
    assert float(slip_terms(_tac(0.0, 0.0), cfg, pushing=False)["contact_loss"]) == 0.0
    assert float(slip_terms(_tac(0.5, 0.0), cfg, pushing=True)["contact_loss"]) == 0.0
    assert float(slip_terms(_tac(9.0, 0.0), cfg, True)["force"]) == pytest.approx(12.0)
    assert float(slip_terms(_tac(7.0, 0.0), cfg, True)["force"]) == 0.0


def test_slip_and_smoothness_enter_the_cost():
    c = _cost()
    c.set_state(GOAL, object_pose=torch.zeros(3), prev_action=[0.5, 0.0], in_contact=True)
    tac = torch.cat([_tac(1.0, 0.2), _tac(1.0, 2.0)])  # ratio 2.0 > the default mu_limit 1.5
    preds = _preds([(0.1, 0.05, 0.3)] * 2, tactile=tac)
    smooth = torch.tensor([[0.5, 0.0]]).repeat(3, 1)
    cost = c(preds, torch.stack([smooth, smooth]))
    assert cost[1] > cost[0]
    jerky = torch.tensor([[-0.5, 0.0], [0.5, 0.0], [-0.5, 0.0]])
    t = c.terms(_preds([(0.1, 0.05, 0.3)] * 2), torch.stack([smooth, jerky]))
    assert float(t["smooth"][0]) == 0.0 and float(t["smooth"][1]) == pytest.approx(0.02 * 3)
    assert torch.allclose(
        sum(t.values()), c(_preds([(0.1, 0.05, 0.3)] * 2), torch.stack([smooth, jerky]))
    )


def test_needs_pose_or_image_and_validates():
    c = _cost()
    with pytest.raises(ValueError, match="need 'object_pose' or 'image'"):
        c({"tactile": _tac(1, 0)}, torch.zeros(1, 3, 2))
    with pytest.raises(ValueError, match="need a MarkerPoseEstimator"):
        c({"image": torch.zeros(1, 3, 64, 64, 3)}, torch.zeros(1, 3, 2))
    with pytest.raises(ValueError, match="slip_weight must be a finite number >= 0, got -1"):
        CostConfig(slip_weight=-1)


def test_prior_term_penalises_first_action_deviation_only():
    c = _cost(prior_weight=0.5)
    preds = _preds([(0, 0, 0)] * 3)
    cand = torch.zeros(3, 3, 2)
    cand[1, 0] = torch.tensor([0.2, -0.6])  # first action equals the prior
    cand[2, 1:] = 1.0  # later steps off the prior: not penalised by this term
    assert float(c.terms(preds, cand)["prior"].abs().max()) == 0.0  # no prior set: off
    c.set_state(GOAL, object_pose=torch.zeros(3), prior_action=[0.2, -0.6])
    t = c.terms(preds, cand)["prior"]
    ref = 0.5 * (0.2**2 + 0.6**2)
    assert float(t[0]) == pytest.approx(ref, rel=1e-5)
    assert float(t[1]) == pytest.approx(0.0, abs=1e-7)
    assert float(t[2]) == pytest.approx(ref, rel=1e-5)


def test_taxel_limits_come_from_the_env():
    lim = EnvLimits(
        taxel_mu_limit=1.2, taxel_contact_threshold=0.1, taxel_min_normal=0.3, taxel_max_normal=6
    )
    cfg = CostConfig().with_env(lim)
    assert (cfg.mu_limit, cfg.contact_threshold, cfg.min_normal, cfg.max_normal) == (
        1.2, 0.1, 0.3, 6.0,
    )  # fmt: skip
    assert cfg.unbound == [] and CostConfig().unbound == [
        "mu_limit", "contact_threshold", "min_normal", "max_normal",
    ]  # fmt: skip
    # 7 N is over this env's 6 N cap (it was under the default 8 N one).
    assert float(slip_terms(_tac(7.0, 0.0), cfg, True)["force"]) == pytest.approx(12.0)
    msg = "CostConfig is not bound to an env: mu_limit, contact_threshold, min_normal, max_normal"
    with pytest.raises(RuntimeError, match=msg):
        slip_terms(_tac(1.0, 0.0), CostConfig(), True)
    with pytest.raises(ValueError, match="env limits object lack"):
        CostConfig().with_env(object())
