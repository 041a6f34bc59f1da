"""benchmarks/ranking_accuracy.py: the ranking metrics against independent computations, and
the probe on a real episode, where a "model" that is the simulator itself must rank
perfectly and a world model must give bounded figures for every decision point."""

import json

import numpy as np
import pytest
import torch
from scipy.stats import rankdata

import benchmarks.ranking_accuracy as ra
from controller.costs import CostConfig, GoalCost
from core.cli import parse_config


def test_spearman_and_regret_against_hand_computations():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=12), rng.normal(size=12)
    ranks = np.corrcoef(rankdata(a), rankdata(b))[0, 1]  # Pearson of the ranks
    assert ra.spearman(a, b) == pytest.approx(ranks, abs=1e-12)
    assert ra.spearman(np.ones(5), b[:5]) == 0.0  # a constant prediction carries no order
    assert np.isnan(ra.spearman(b[:5], np.ones(5)))  # nothing to order: left out
    true = np.array([3.0, 1.0, 2.0, 5.0, 4.0])  # best 1, median 3, worst 5
    assert ra.regret(true, true) == 0.0 and ra.regret_abs(true, true) == 0.0
    assert ra.regret(np.array([0, 9, 9, 9, 9.0]), true) == pytest.approx(1.0)  # picks the 3
    assert ra.regret(np.array([9, 9, 9, 0, 9.0]), true) == pytest.approx(2.0)  # picks the 5
    assert ra.regret_abs(np.array([9, 9, 9, 0, 9.0]), true) == 4.0  # 5 - 1, cost units
    assert np.isnan(ra.regret(true, np.ones(5)))
    assert ra.ratio(1.0, 4.0) == 0.25 and np.isnan(ra.ratio(1.0, 0.0))


def test_the_diverse_set_straight_pushes_and_macros():
    H = 5
    pushes = ra.straight_pushes(H, 32, [0.5, 1.0])
    assert pushes.shape == (64, H, 2)
    assert torch.equal(pushes, pushes[:, :1].expand(-1, H, -1))  # held over the horizon
    norms = pushes[:, 0].norm(dim=1)
    assert torch.allclose(norms[:32], torch.full((32,), 0.5))
    assert torch.allclose(norms[32:], torch.ones(32))
    angles = torch.atan2(pushes[32:, 0, 1], pushes[32:, 0, 0])
    assert torch.allclose(torch.diff(torch.remainder(angles, 2 * np.pi)),
                          torch.full((31,), 2 * np.pi / 32), atol=1e-5)  # fmt: skip
    angle, speed = ra.macro_plan(H, 12, [0.5, 1.0])
    again = ra.macro_plan(H, 12, [0.5, 1.0])
    assert np.array_equal(angle, again[0]) and np.array_equal(speed, again[1])  # a fixed set
    assert set(np.unique(speed)) <= {0.5, 1.0}
    assert np.all(np.abs(angle[:, 0]) <= np.radians(45))
    holds = set()
    for a in angle:
        change = np.flatnonzero(np.diff(a) != 0) + 1  # the steps where the macro turns
        assert len(change) >= 1  # H = 5 with holds of 2-3: at least one turn
        hold = int(change[0])
        holds.add(hold)
        assert list(change) == list(range(hold, H, hold))
        turns = np.degrees(np.abs(np.diff(a)[change - 1]))
        assert np.all((turns >= 30) & (turns <= 90))
    assert holds == {2, 3}
    u = ra.macros(angle, speed, aim=np.pi / 2)  # aimed along +y
    assert u.shape == (12, H, 2)
    assert torch.allclose(u.norm(dim=2), torch.as_tensor(speed, dtype=torch.float32))
    assert torch.all(u[:, 0, 1] >= np.cos(np.radians(45)) * u[:, 0].norm(dim=1) - 1e-6)


def _preds(yaw_end: np.ndarray, x_end: np.ndarray) -> dict:
    K = len(yaw_end)
    pose = torch.zeros(K, 3, 3)
    pose[:, -1, 0] = torch.as_tensor(x_end, dtype=torch.float32)
    pose[:, -1, 2] = torch.as_tensor(yaw_end, dtype=torch.float32)
    return {"object_pose": pose, "ee_xy": torch.zeros(K, 3, 2)}


def test_decision_stats_of_a_perfect_and_a_mirrored_prediction():
    cost = GoalCost(CostConfig())
    cost.set_state(goal=[0.1, 0.0, 0.5], object_pose=[0.0, 0.0, 0.0], in_contact=True)
    cand = torch.zeros(4, 3, 2)
    yaw = np.radians([10.0, -10.0, 20.0, 1.0])
    x = np.array([0.02, 0.04, 0.06, 0.08])
    truth = _preds(yaw, x)
    s = ra.decision_stats(cost, cand, truth, truth, np.zeros(3), min_yaw=2.0)
    assert s["rho_goal"] == pytest.approx(1.0) and s["regret_goal"] == 0.0
    assert s["regret_goal_abs"] == 0.0 and s["regret_goal_range"] == 0.0
    assert s["spread_ratio_cm"] == 1.0 and s["spread_ratio_deg"] == 1.0
    assert s["yaw_sign"] == 1.0 and s["pos_err_cm"] == 0.0 and s["yaw_err_deg"] == 0.0
    assert s["pos_still_cm"] == pytest.approx(100 * x.mean(), rel=1e-6)
    assert s["yaw_still_deg"] == pytest.approx(np.degrees(np.abs(yaw)).mean(), rel=1e-5)
    # the candidates' spread: RMS distance from the mean final position, std of the turns
    assert s["spread_true_cm"] == pytest.approx(100 * np.std(x), rel=1e-5)
    assert s["spread_true_deg"] == pytest.approx(np.std([10.0, -10.0, 20.0, 1.0]), rel=1e-5)
    assert s["spread_pred_cm"] == s["spread_true_cm"]
    mirrored = ra.decision_stats(cost, cand, truth, _preds(-yaw, x), np.zeros(3), min_yaw=2.0)
    assert mirrored["spread_pred_deg"] == pytest.approx(s["spread_true_deg"], rel=1e-6)
    assert mirrored["spread_ratio_deg"] == pytest.approx(1.0, rel=1e-6)
    assert mirrored["spread_ratio_cm"] == 1.0  # the positions are right
    # a still prediction: no spread, the goal cost of every candidate alike (rho 0); the pick
    # (the first candidate, x = 2 cm) is the worst, so its regret is the whole range
    still = ra.decision_stats(cost, cand, truth, _preds(0 * yaw, 0 * x), np.zeros(3), 2.0)
    assert still["spread_ratio_cm"] == 0.0 and still["spread_ratio_deg"] == 0.0
    assert still["rho_goal"] == 0.0
    t_goal = sum(v for k, v in ra.cost_terms(cost, truth, cand).items() if k in ra.GOAL_TERMS)
    assert still["regret_goal_abs"] == pytest.approx(t_goal[0] - t_goal.min())
    assert still["regret_goal_range"] == pytest.approx((t_goal[0] - t_goal.min()) / np.ptp(t_goal))
    assert mirrored["yaw_sign"] == 0.0  # the 1 deg turn is not counted
    # in contact with still candidates only the goal terms vary: they carry the whole ranking
    assert s["goal_share"] == 1.0
    # the smoothness term (0.02 x sum of squared action changes) outweighs the goal terms
    # and orders the candidates exactly against them: the goal terms carry nothing
    t_goal = sum(v for k, v in ra.cost_terms(cost, truth, cand).items() if k in ra.GOAL_TERMS)
    jerk = torch.zeros(4, 3, 2)
    jerk[:, 1, 0] = torch.as_tensor(50.0 * (t_goal.max() - t_goal) + 1.0).sqrt()
    rev = ra.decision_stats(cost, jerk, truth, truth, np.zeros(3), min_yaw=2.0)
    assert rev["goal_share"] == 0.0 and rev["rho_cost"] == pytest.approx(1.0)
    assert mirrored["yaw_err_deg"] == pytest.approx(2 * np.degrees(np.abs(yaw)).mean(), rel=1e-5)


def test_probe_on_real_episodes(tmp_path, capsys):
    # steps 22, 25, 28 of two turn episodes: the fingertip reaches the box near step 25
    argv = ["--driver", "oracle", "--models", "oracle", "oracle-blind", "--episodes", "2",
            "--start-step", "22", "--every", "3", "--population", "8", "--max-steps", "29",
            "--directions", "16", "--macros", "4", "--workers", "1",
            "--json", str(tmp_path / "r.json")]  # fmt: skip
    out = ra.run(parse_config(ra.RankingConfig, argv))
    for set_name in ra.SETS:
        rows = out["summary"][set_name]["all"]["rows"]
        assert rows["oracle"]["decisions"] == rows["oracle-blind"]["decisions"] == 2 * 3
        assert out["summary"][set_name]["contact"]["rows"]["oracle"]["decisions"] >= 1
        # the simulator as a "model" is the truth: perfect order, no regret, the same spread
        ora = rows["oracle"]
        assert ora["rho_goal"]["n"] >= 4  # decision points where the box moves
        assert ora["rho_goal"]["mean"] == pytest.approx(1.0)
        assert ora["rho_goal"]["ci"] == pytest.approx([1.0, 1.0])
        assert ora["regret_goal_abs"]["mean"] == 0.0 and ora["regret_goal_range"]["mean"] == 0.0
        assert ora["spread_ratio_cm"]["mean"] == pytest.approx(1.0)
        assert ora["spread_ratio_deg"]["mean"] == pytest.approx(1.0)
        assert ora["yaw_sign"]["mean"] == 1.0 and ora["pos_err_cm"]["mean"] == 0.0
        # the blind simulator (uniform friction) does not know the patch: it orders worse
        # (here rho 0.60 and regret 0.20 of the range on the planner's close candidates; rho
        # 0.95 and a position spread ratio of 1.07 on the diverse set)
        blind = rows["oracle-blind"]
        assert blind["pos_err_cm"]["mean"] > 0
        if set_name == "planner":
            assert blind["rho_goal"]["mean"] < 0.85
            assert blind["regret_goal_range"]["mean"] > 0.05
        else:
            assert blind["rho_goal"]["mean"] < 0.99
            assert abs(blind["spread_ratio_cm"]["mean"] - 1) > 0.03
        paired = out["summary"][set_name]["all"]["paired"]["oracle-blind - oracle"]
        assert paired["rho_goal"]["mean"] == pytest.approx(blind["rho_goal"]["mean"] - 1.0)
    ep = out["episodes"][0]
    assert ep["decisions"] == {"planner": 3, "diverse": 3}
    assert [r["step"] for r in ep["records"]["diverse"]["oracle"]] == [22, 25, 28]
    saved = json.loads((tmp_path / "r.json").read_text())
    assert saved["summary"]["diverse"]["all"]["rows"]["oracle-blind"]["decisions"] == 6
    printed = capsys.readouterr().out
    assert "diverse candidates vs the simulator, contact decision points" in printed
    assert "planner candidates vs the simulator, all decision points" in printed


def test_a_world_model_on_the_diverse_set():
    # one episode's first steps (no box motion yet): bounded figures from the model's rollouts
    argv = ["--models", "svg-latent", "--sets", "diverse", "--episodes", "1", "--max-steps", "4",
            "--population", "8", "--directions", "8", "--macros", "2",
            "--workers", "1"]  # fmt: skip
    out = ra.run(parse_config(ra.RankingConfig, argv))
    rec = out["episodes"][0]["records"]["diverse"]["svg-latent"]
    assert [r["step"] for r in rec] == [0, 2]
    assert all(r["pos_err_cm"] > 0 and r["spread_pred_cm"] >= 0 for r in rec)
    assert list(out["summary"]) == ["diverse"]


def test_the_probe_scores_only_the_sets_asked_for():
    cfg = parse_config(ra.RankingConfig, ["--models", "oracle", "--sets", "diverse"])
    assert cfg.sets == ["diverse"] and (cfg.directions, cfg.speeds, cfg.macros) == (
        32,
        [0.5, 1.0],
        12,
    )
    plan = ra.diverse_plan(5, cfg.directions, cfg.speeds, cfg.macros)
    assert plan["pushes"].shape == (64, 5, 2) and plan["angle"].shape == (12, 5)
    driver = ra.make_controller(cfg.driver, cfg.bench(), seed=0)
    with pytest.raises(ValueError, match="no diverse set"):
        ra.RankingProbe(driver, {}, 1, 2.0, ["diverse"])


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["--population", "1"],
            "--population must be >= 2 (a ranking needs two candidates), got 1",
        ),
        (["--every", "0"], "--every must be >= 1, got 0"),
        (["--directions", "0"], "--directions must be >= 1, got 0"),
        (["--macros", "-1"], "--macros must be >= 0, got -1"),
        (["--start-step", "-2"], "--start-step must be >= 0, got -2"),
        (["--speeds", "0.5", "1.5"], "--speeds must lie in (0, 1], got [1.5]"),
        (["--sets", "diverse", "diverse"], "--sets names a set twice"),
        (["--sets", "bogus"], "bogus"),
        (["--models", "nonsense"], "nonsense"),
        (["--models", "spots", "--horizon", "5"], "--horizon 5: head arm spots predicts"),
        (
            ["--driver", "oracle-primitive", "--models", "oracle-primitive-blind"],
            "it is probed on its own candidates, --sets planner",
        ),
        (
            ["--driver", "oracle-primitive", "--models", "svg", "--sets", "planner"],
            "--models svg: a primitive driver's candidates are whole primitives",
        ),
    ],
)
def test_bad_arguments_are_refused(argv, message, capsys):
    assert ra.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("ranking_accuracy: error: ") and err.count("\n") == 1
    assert message in err


def test_the_driver_plans_with_the_shared_planner_options():
    cfg = parse_config(ra.RankingConfig, ["--models", "oracle", "--population", "12"])
    bench = cfg.bench()
    # cem, 2 iterations, the heads' lookahead: 10 steps, perturbations held 2
    assert bench.planner == ra.PlannerOptions(horizon=10, population=12, action_repeat=2)
    driver = ra.make_controller(cfg.driver, bench, seed=0)
    assert (driver.planner.config.population, driver.planner.config.elites) == (12, 2)
    assert (driver.planner.config.horizon, driver.planner.config.action_repeat) == (10, 2)
    assert parse_config(ra.RankingConfig, ["--models", "oracle"]).planner.population == 64


def test_primitive_stats_score_with_the_primitive_planners_score():
    goal = np.array([0.1, 0.0, 0.0])
    tols = (0.02, np.radians(10.0))
    steps = np.linspace(0.0, 1.0, 8)[None, :, None]
    # Four candidates moving the box along x by 0.02 / 0.05 / 0.10 / -0.05 m over 8 steps.
    ends = np.array([0.02, 0.05, 0.10, -0.05])[:, None, None]
    pose = np.concatenate([ends * steps, np.zeros((4, 8, 2))], -1)
    truth = {"object_pose": pose}
    start = np.zeros(3)
    same = ra.primitive_stats(None, truth, truth, start, goal, tols, 0.003, 2.0)
    assert same["rho_goal"] == pytest.approx(1.0) and same["regret_goal_abs"] == 0.0
    assert same["spread_ratio_cm"] == pytest.approx(1.0) and same["pos_err_cm"] == 0.0
    assert np.isnan(same["rho_cost"]) and np.isnan(same["goal_share"])
    # A prediction that swaps the best candidate (the only one within the tolerances) and the
    # worst (it pushes the box away): the pick is the worst candidate.
    swapped = {"object_pose": pose[[0, 1, 3, 2]]}
    out = ra.primitive_stats(None, truth, swapped, start, goal, tols, 0.003, 2.0)
    true_score = ra.score(pose, goal, *tols, 0.003)[0]
    assert true_score[2] < 1.0 < true_score[1] < true_score[0] < true_score[3]
    assert out["regret_goal_abs"] == pytest.approx(true_score[3] - true_score[2])
    assert out["regret_goal_range"] == pytest.approx(1.0)
    # true ranks (3, 2, 1, 4), predicted (3, 2, 4, 1): 1 - 6 * 18 / (4 * 15)
    assert out["rho_goal"] == pytest.approx(-0.8)


def test_probe_of_a_primitive_driver_on_its_own_candidates():
    argv = ["--driver", "oracle-primitive", "--models", "oracle-primitive",
            "oracle-primitive-blind", "--sets", "planner", "--episodes", "1",
            "--max-steps", "13", "--workers", "1"]  # fmt: skip
    out = ra.run(parse_config(ra.RankingConfig, argv))
    ep = out["episodes"][0]
    # it plans at steps 0, 6 and 12 (replan 6): one decision point each
    assert [r["step"] for r in ep["records"]["planner"]["oracle-primitive"]] == [0, 6, 12]
    rows = out["summary"]["planner"]["all"]["rows"]
    ora, blind = rows["oracle-primitive"], rows["oracle-primitive-blind"]
    assert ora["rho_goal"]["mean"] == pytest.approx(1.0) and ora["regret_goal_abs"]["mean"] == 0
    assert ora["spread_true_cm"]["mean"] > 1.0  # whole primitives move the box centimetres
    assert blind["pos_err_cm"]["mean"] > 0
