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
    assert ra.spearman(np.ones(5), b[:5]) == 0.0  # a constant cost carries no order
    true = np.array([3.0, 1.0, 2.0, 5.0, 4.0])  # best 1, median 3
    assert ra.regret(true, true) == 0.0
    assert ra.regret(np.array([0, 9, 9, 9, 9.0]), true) == pytest.approx(1.0)  # picks the 3
    assert ra.regret(np.array([9, 9, 9, 0, 9.0]), true) == pytest.approx(2.0)  # picks the 5
    assert np.isnan(ra.regret(true, np.ones(5)))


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
    assert s["yaw_sign"] == 1.0 and s["pos_err_cm"] == 0.0 and s["yaw_err_deg"] == 0.0
    assert s["pos_still_cm"] == pytest.approx(100 * x.mean(), rel=1e-6)
    assert s["yaw_still_deg"] == pytest.approx(np.degrees(np.abs(yaw)).mean(), rel=1e-5)
    # the candidates' spread: RMS distance from the mean final position, std of the turns
    assert s["spread_true_cm"] == pytest.approx(100 * np.std(x), rel=1e-5)
    assert s["spread_true_deg"] == pytest.approx(np.std([10.0, -10.0, 20.0, 1.0]), rel=1e-5)
    assert s["spread_pred_cm"] == s["spread_true_cm"]
    mirrored = ra.decision_stats(cost, cand, truth, _preds(-yaw, x), np.zeros(3), min_yaw=2.0)
    assert mirrored["spread_pred_deg"] == pytest.approx(s["spread_true_deg"], rel=1e-6)
    assert mirrored["yaw_sign"] == 0.0  # the 1 deg turn is not counted
    assert mirrored["yaw_err_deg"] == pytest.approx(2 * np.degrees(np.abs(yaw)).mean(), rel=1e-5)


def test_probe_on_real_episodes(tmp_path, capsys):
    argv = ["--driver", "oracle", "--models", "oracle", "svg", "--episodes", "2", "--every", "2",
            "--population", "8", "--max-steps", "6", "--workers", "1", "--json",
            str(tmp_path / "r.json")]  # fmt: skip
    out = ra.run(parse_config(ra.RankingConfig, argv))
    rows = out["summary"]["all"]["rows"]
    assert rows["oracle"]["decisions"] == rows["svg"]["decisions"] == 2 * 3  # steps 0, 2, 4
    # the simulator as a "model" is the truth: perfect order, no regret, no pose error
    assert rows["oracle"]["rho_cost"]["mean"] == pytest.approx(1.0)
    assert rows["oracle"]["regret_cost"]["mean"] == 0.0
    assert rows["oracle"]["pos_err_cm"]["mean"] == 0.0
    assert rows["oracle"]["spread_pred_cm"]["mean"] == rows["oracle"]["spread_true_cm"]["mean"]
    assert -1.0 <= rows["svg"]["rho_cost"]["mean"] <= 1.0
    assert rows["svg"]["pos_err_cm"]["mean"] > 0
    paired = out["summary"]["all"]["paired"]["svg - oracle"]
    assert paired["rho_cost"]["mean"] == pytest.approx(
        rows["svg"]["rho_cost"]["mean"] - 1.0, abs=1e-9
    )
    saved = json.loads((tmp_path / "r.json").read_text())
    assert saved["summary"]["all"]["rows"]["svg"]["decisions"] == 6
    assert "Candidate ranking against the simulator" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["--population", "1"],
            "--population must be >= 2 (a ranking needs two candidates), got 1",
        ),
        (["--every", "0"], "--every must be >= 1, got 0"),
        (["--models", "nonsense"], "nonsense"),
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
    assert bench.planner == ra.PlannerOptions(population=12)  # cem, horizon 5, 2 iterations
    driver = ra.make_controller(cfg.driver, bench, seed=0)
    assert (driver.planner.config.population, driver.planner.config.elites) == (12, 2)
    assert parse_config(ra.RankingConfig, ["--models", "oracle"]).planner.population == 64
