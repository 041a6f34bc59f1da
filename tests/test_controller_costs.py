"""Cost terms react in the right direction on hand-made predictions."""

import math

import pytest
import torch

from controller.costs import (
    CostConfig,
    GoalCost,
    goal_error,
    pessimistic,
    push_point,
    slip_terms,
    turn_offset,
)
from core.limits import DEFAULT_LIMITS, EnvLimits

GOAL = torch.tensor([0.10, 0.05, 0.3])
GOAL_NO_TURN = torch.tensor([0.10, 0.05, 0.0])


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
    # Tolerance units, success form: 0.8 rad off, on position: q + margin + shape * min(p, q).
    q = 0.8 / math.radians(10)
    assert float(t["goal_final"][2]) == pytest.approx(q + 0.5, rel=1e-4)
    # The paper-style sum: 0.8 / (10 deg) * yaw_weight.
    t = _cost(goal_form="sum").terms(_preds([(0.10, 0.05, -0.5)]), torch.zeros(1, 3, 2))
    assert float(t["goal_final"][0]) == pytest.approx(q * 0.5, rel=1e-4)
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
    c.set_state(GOAL_NO_TURN, object_pose=torch.zeros(3))  # no yaw error: centre contact
    behind = push_point(torch.zeros(2), GOAL[:2], 0.07)
    assert float(behind @ GOAL[:2]) < 0  # behind = on the far side from the goal
    near = 0.5 * behind  # on the push line, closer to the object
    ee = [behind.tolist(), near.tolist(), [0.2, 0.1], [-0.05, 0.1]]
    t = c.terms(_preds([(0, 0, 0)] * 4, ee=ee), torch.zeros(4, 3, 2))
    assert float(t["approach"][0]) < 1e-5 and float(t["approach"][1]) < 1e-5
    assert t["approach"][2] > t["approach"][3] > 1e-3  # off the line: penalised by distance
    c = _cost(pull=0.3)
    c.set_state(GOAL_NO_TURN, object_pose=torch.zeros(3))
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


def _const(pos_err: torch.Tensor, yaw_err: torch.Tensor, goal=GOAL_NO_TURN, h: int = 3):
    """Predictions holding the object at goal + (pos_err along x, yaw_err) for h steps."""
    k = pos_err.numel()
    pose = goal.expand(k, 3).clone()
    pose[:, 0] += pos_err
    pose[:, 2] += yaw_err
    return {"object_pose": pose[:, None].expand(k, h, 3).clone()}


def test_success_form_orders_every_passing_state_below_every_failing_one():
    c = _cost()
    c.set_state(GOAL_NO_TURN, object_pose=torch.zeros(3))
    # Dense grid of (position error, yaw error) pairs, avoiding the exact float boundary.
    pos = torch.linspace(0.0, 0.06, 121) + 1e-5
    yaw = torch.linspace(-math.radians(40), math.radians(40), 161) + 1e-5
    pp, yy = torch.meshgrid(pos, yaw, indexing="ij")
    cost = c(_const(pp.flatten(), yy.flatten()), torch.zeros(pp.numel(), 3, 2))
    passing = (pp.flatten() <= 0.02) & (yy.flatten().abs() <= math.radians(10))
    assert 0 < int(passing.sum()) < passing.numel()
    assert float(cost[passing].max()) < float(cost[~passing].min())
    assert float(cost[~passing].min()) - float(cost[passing].max()) > 0.5  # the margin
    # Progress still pays in each component on both sides of the boundary.
    grid = cost.reshape(121, 161)
    assert bool((torch.diff(grid[:, 120:], dim=0) > 0).all())  # yaw >= 0: worse with distance
    assert bool((torch.diff(grid[60:, 81:], dim=1) > 0).all())  # outside: worse with yaw
    # The two measured states: the old sum ranked the failing one first.
    states = (torch.tensor([0.005, 0.019]), torch.tensor([math.radians(13), math.radians(9)]))
    cand = torch.zeros(2, 3, 2)
    new = c.terms(_const(*states), cand)["goal_final"]
    assert new.tolist() == pytest.approx([1.3 + 0.5 + 0.25 * 0.25, 0.95 + 0.9 - 0.95 * 0.9])
    c_old = _cost(goal_form="sum")
    c_old.set_state(GOAL_NO_TURN, object_pose=torch.zeros(3))
    old = c_old.terms(_const(*states), cand)["goal_final"]
    assert old.tolist() == pytest.approx([0.25 + 0.5 * 1.3, 0.95 + 0.5 * 0.9], rel=1e-4)
    assert new[1] < new[0] and old[0] < old[1]


def test_goal_error_form_and_continuity():
    cfg = CostConfig()
    p = torch.tensor([0.0, 0.5, 1.0, 1.0, 0.3, 2.0, 1.0 + 1e-6])
    q = torch.tensor([0.0, 0.5, 0.2, 1.0, 1.0, 0.4, 0.0])
    g = goal_error(p, q, cfg)
    ref = [0.0, 0.75, 1.0, 1.0, 1.0, 2.0 + 0.5 + 0.25 * 0.4, 1.0 + 0.5]
    assert g.tolist() == pytest.approx(ref, abs=1e-5)
    # Outside it is continuous across the p = q switch of the dominant component.
    a, b = torch.tensor([1.5 - 1e-4, 1.5 + 1e-4]), torch.tensor([1.5, 1.5])
    assert float((goal_error(a, b, cfg) - goal_error(b, a, cfg)).abs().max()) < 1e-3


def test_low_confidence_cannot_buy_goal_progress():
    gen = torch.Generator().manual_seed(0)
    k, h = 400, 5
    now = torch.tensor([-0.02, 0.06, -0.2])
    goal = GOAL
    # B claims progress fractions f (any order), with its markers vanishing (conf <= 0.3);
    # A keeps the object visible and makes the same or less progress (lam * f).
    f = torch.rand(k, h, generator=gen)
    lam = torch.rand(k, 1, generator=gen)
    lam[:40] = 1.0  # exactly the same progress
    b = now + f[..., None] * (goal - now)
    a = now + (lam * f)[..., None] * (goal - now)
    conf_b = 0.3 * torch.rand(k, h, generator=gen)
    cand = torch.zeros(k, h, 2)

    def costs(cfg):
        c = GoalCost(cfg.with_env(DEFAULT_LIMITS))
        c.set_state(goal, object_pose=now)
        ca = c({"object_pose": a, "pose_confidence": torch.ones(k, h)}, cand)
        cb = c({"object_pose": b, "pose_confidence": conf_b}, cand)
        return ca, cb

    ca, cb = costs(CostConfig())
    assert bool((cb > ca).all())
    # Without the pessimism (every confidence trusted) B wins often: the test can fail.
    ca, cb = costs(CostConfig(conf_low=0.0, conf_high=1e-6))
    assert int((cb < ca).sum()) > k // 2


def test_pessimistic_goal_numbers():
    cfg = CostConfig()
    g = torch.tensor([[1.0, 0.2, 0.2, 3.0], [1.0, 0.2, 0.2, 0.2]])
    conf = torch.tensor([[0.0, 0.5, 1.0, 0.0], [1.0, 0.2, 0.9, 0.6]])
    out = pessimistic(g, conf, 2.0, cfg)
    # Row 0: vanished -> keeps 2.0; half trusted (w = 0.5) -> 0.2 + 0.5 * 1.8; seen again ->
    # honest 0.2; a worse prediction is never improved by low confidence.
    assert out[0].tolist() == pytest.approx([2.0, 1.1, 0.2, 3.0])
    # Row 1: w = 1, 0, 1, 0.75.
    assert out[1].tolist() == pytest.approx([1.0, 1.0, 0.2, 0.2])
    assert pessimistic(g, None, 2.0, cfg) is g


def _push_turn(offset: float) -> float:
    """Yaw change (rad) of the paper's box pushed along +x for 25 steps at `offset` (m, +y)."""
    from envs.tactile_push import TactilePushEnv

    env = TactilePushEnv("visually_identical")
    opts = {"object_pose": [0.05, 0.0, 0.0], "ee_start": [-0.06, offset], "goal": [0.15, 0, 0]}
    env.reset(seed=0, options=opts)
    for _ in range(25):
        _, _, _, _, info = env.step(torch.tensor([1.0, 0.0]).numpy())
    env.close()
    return float(info["object_pose"][2])


def test_turn_offset_numbers():
    cfg = CostConfig()
    err = torch.tensor([0.0, 3.0, 5.0, 20.0, -20.0, 40.0]) * math.pi / 180
    assert turn_offset(err, cfg).tolist() == pytest.approx(
        [0.0, 0.0, 0.0, 0.03 * 15 / 25, -0.03 * 15 / 25, 0.03], abs=1e-7
    )


def test_turning_contact_side_matches_the_env():
    # Measured: pushing along +x to the +y (left) of the centre turns the box clockwise.
    left, right = _push_turn(0.03), _push_turn(-0.03)
    assert left < -0.2 and right > 0.2
    goal = torch.tensor([0.12, 0.0, 0.0])
    ee = [[-0.09, 0.02], [-0.09, 0.0], [-0.09, -0.02]]  # left of, at, right of the centre
    cand = torch.zeros(3, 3, 2)
    for yaw_deg in (20.0, -20.0, 0.0):
        yaw = math.radians(yaw_deg)
        c = _cost()
        c.set_state(goal, object_pose=torch.tensor([0.0, 0.0, yaw]))
        preds = _preds([(0.0, 0.0, yaw)] * 3, ee=ee)
        preds["object_pose"] = torch.tensor([0.0, 0.0, yaw]).expand(3, 3, 3).clone()
        a = c.terms(preds, cand)["approach"]
        if yaw_deg == 0:
            assert float(a[1]) < float(a[0]) and float(a[0]) == pytest.approx(float(a[2]))
            continue
        best = int(a.argmin())
        turn = {0: left, 2: right}[best]  # the env's turn when pushed on the preferred side
        assert math.copysign(1, turn) == -math.copysign(1, yaw_deg)  # reduces the yaw error
        assert best == (0 if yaw_deg > 0 else 2)


def test_approach_gating_follows_success():
    ee = [[-0.09, 0.0]]
    preds = {"object_pose": torch.tensor([0.12, 0.0, 0.4]).expand(1, 3, 3).clone()}
    preds["ee_xy"] = torch.tensor(ee).expand(1, 3, 2).clone()
    c = _cost()
    goal = torch.tensor([0.12, 0.0, 0.0])
    # Position within tolerance, yaw 23 deg off: the fingertip is still drawn to the turning
    # contact (the old cost switched off within pos_scale of the goal).
    c.set_state(goal, object_pose=torch.tensor([0.125, 0.0, 0.4]))
    assert float(c.terms(preds, torch.zeros(1, 3, 2))["approach"]) > 1.0
    c.set_state(goal, object_pose=torch.tensor([0.125, 0.0, 0.1]))  # passes: off
    assert float(c.terms(preds, torch.zeros(1, 3, 2))["approach"]) == 0.0
    c.set_state(goal, object_pose=torch.tensor([0.0, 0.0, 0.4]), in_contact=True)  # touching
    assert float(c.terms(preds, torch.zeros(1, 3, 2))["approach"]) == 0.0


def test_every_term_nonnegative_and_sums_to_cost():
    gen = torch.Generator().manual_seed(3)
    k, h = 64, 4
    preds = {
        "object_pose": torch.rand(k, h, 3, generator=gen) * torch.tensor([0.2, 0.2, 3.0]) - 0.1,
        "pose_confidence": torch.rand(k, h, generator=gen),
        "ee_xy": torch.rand(k, h, 2, generator=gen) * 0.3 - 0.15,
        "tactile": torch.rand(k, h, 4, 4, 3, generator=gen) * 3,
    }
    cand = torch.rand(k, h, 2, generator=gen) * 2 - 1
    for form in ("success", "sum"):
        c = _cost(goal_form=form)
        c.set_state(GOAL, object_pose=torch.zeros(3), prev_action=[0.1, 0.2], prior_action=[1, 0])
        t = c.terms(preds, cand)
        assert all(bool((v >= 0).all()) for v in t.values())
        assert float(t["approach"].max()) > 0 and float(t["confidence"].min()) > 0
        assert torch.allclose(sum(t.values()), c(preds, cand))


def test_config_refusals():
    with pytest.raises(ValueError, match=r"goal_form must be one of \('success', 'sum'\), got 'x'"):
        CostConfig(goal_form="x")
    with pytest.raises(ValueError, match=r"need 0 <= conf_low < conf_high <= 1, got conf_low=0\.8"):
        CostConfig(conf_low=0.8)
    with pytest.raises(ValueError, match=r"need turn_start_deg < turn_full_deg, got 40\.0 and 30"):
        CostConfig(turn_start_deg=40.0)
    with pytest.raises(ValueError, match="margin must be a finite number >= 0, got nan"):
        CostConfig(margin=float("nan"))
