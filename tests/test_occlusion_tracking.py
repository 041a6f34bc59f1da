"""benchmarks/occlusion_tracking.py: the open-loop tracking rows of an occluded episode against
the physics (the true-patch carry is exact) and against an independent replay of the same
episode (what the camera last saw, computed from the frames and the env's info)."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch

import benchmarks.occlusion_tracking as ot
from benchmarks.common import get_env, make_controller, make_tasks
from controller import run_episode
from controller.base import Controller
from controller.baselines import HeuristicController
from core.cli import parse_config
from core.pose import MarkerPoseEstimator, PoseConfig

# heuristic pushes on turn, seed 1, episode 0: contact (and occlusion) from step 22 to the
# end, so 36 steps give the occluded frames 23-36 and the decision points 23-26
ARGV = ["--driver", "heuristic", "--heads", "vision", "--episodes", "1", "--max-steps", "36",
        "--workers", "1", "--bootstrap", "200"]  # fmt: skip


def test_cluster_bootstrap_resamples_whole_episodes():
    # three points of episode a at 0, one of b at 1: the pooled mean is 0.25; drawing
    # episodes, a quarter of the resamples are (b, b) = 1 and a quarter (a, a) = 0, so the 95%
    # interval is [0, 1] (resampling points would give about [0, 0.75])
    mean, lo, hi = ot.cluster_bootstrap([0, 0, 0, 1.0], ["a", "a", "a", "b"], 2000)
    assert (mean, lo, hi) == (0.25, 0.0, 1.0)
    again = ot.cluster_bootstrap([0, 0, 0, 1.0], ["a", "a", "a", "b"], 2000)
    assert again == (mean, lo, hi)  # one fixed resampling
    m, lo, hi = ot.cluster_bootstrap([1.0, 3.0, np.nan], [0, 0, 1], 500)  # nan left out
    assert m == 2.0 and math.isnan(lo) and math.isnan(hi)  # one episode: no interval
    m, lo, hi = ot.cluster_bootstrap([2.0, 2.0, 2.0], [0, 1, 2], 500)
    assert (m, lo, hi) == (2.0, 2.0, 2.0)
    assert all(math.isnan(x) for x in ot.cluster_bootstrap([], [], 500))


def test_pose_error_wraps_the_yaw():
    pos, yaw = ot.pose_error([0.03, 0.04, math.pi - 0.1], [0.0, 0.0, -math.pi + 0.1])
    assert pos == pytest.approx(5.0) and yaw == pytest.approx(math.degrees(0.2))


class _Replay(Controller):
    """The heuristic, keeping what the env showed and said after reset and every step."""

    def __init__(self) -> None:
        self.inner = HeuristicController()
        self.name = "replay"

    def reset(self, env, obs, info):
        self.inner.reset(env, obs, info)
        self.images, self.infos = [obs["image"].copy()], [info]

    def act(self, obs, info):
        return self.inner.act(obs, info)

    def observe(self, obs, info):
        self.images.append(obs["image"].copy())
        self.infos.append(info)


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    """The tracking run of ARGV and an independent replay of its episode."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("tracking")
    cfg = parse_config(ot.TrackingConfig, [*ARGV, "--json", str(out / "t.json"),
                                           "--csv", str(out / "t.csv")])  # fmt: skip
    report = ot.run(cfg)
    bench = cfg.bench()
    env = get_env("visually_identical", bench.object_set, bench.env_kwargs())
    task = make_tasks("visually_identical", cfg.suite, bench)[0]
    replay = _Replay()
    run_episode(env, replay, seed=task["seed"], options=task["task"], max_steps=task["budget"])
    estimator = MarkerPoseEstimator(env.unwrapped.camera_calibration(), PoseConfig())
    return report, replay, estimator, out


def test_the_decision_points_are_the_occluded_steps_with_ten_more(tracked):
    report, replay, _, _ = tracked
    ep = report["episodes"][0]
    occluded = [bool(i["occluded"]) for i in replay.infos]
    steps = len(replay.infos) - 1
    assert ep["steps"] == steps == 36
    assert ep["occluded_steps"] == report["occluded_steps"] == sum(occluded[1:]) == 14
    want = [t for t in range(steps + 1) if occluded[t] and t + 10 <= steps]
    assert [p["t"] for p in ep["points"]] == want == [23, 24, 25, 26]
    assert ep["decision_points"] == report["decision_points"] == 4


def test_the_true_patch_carry_is_exact(tracked):
    # a deterministic simulator and the exact robot state: the last seen state carried through
    # the executed actions with the true patch is the truth, to well below a micrometre
    points = tracked[0]["episodes"][0]["points"]
    for p in points:
        assert p["errors"]["oracle-vision-patch"]["pos_cm"] < 1e-4
        assert p["errors"]["oracle-vision-patch"]["yaw_deg"] < 1e-4
    # the blind carry does not know the corner patch: it drifts (0.03-0.07 cm here)
    assert max(p["errors"]["oracle-vision"]["pos_cm"] for p in points) > 0.01
    # the touch bracket: the heuristic's light push feels alike under several patches, so its
    # most probable hypothesis is first a wrong one (measured 0.25 and 0.51 cm off at the
    # first two points, the blind row 0.03 and 0.07), then the true one, whose carried state
    # is exact (the last point: 0, as the true-patch row)
    touch = [p["errors"]["oracle-vision-touch"] for p in points]
    assert touch[0]["pos_cm"] > 0.1 and touch[-1]["pos_cm"] < 1e-4 and touch[-1]["yaw_deg"] < 1e-4


def test_standing_still_is_the_displacement_since_the_camera_last_saw_it(tracked):
    report, replay, estimator, _ = tracked
    poses = [np.asarray(i["object_pose"], np.float64) for i in replay.infos]
    occluded = [bool(i["occluded"]) for i in replay.infos]
    # the last confident marker estimate up to each step, from the frames themselves
    marker, last = [], None
    for img in replay.images:
        est = estimator(torch.from_numpy(np.ascontiguousarray(img)))
        if float(est["confidence"]) >= 0.3 or last is None:
            last = est["pose"].double().numpy()
        marker.append(last)
    for p in report["episodes"][0]["points"]:
        t = p["t"]
        seen = max(s for s in range(t + 1) if not occluded[s])
        assert p["since_seen"] == t - seen == t - 22
        true = poses[t + 10]
        move = true - poses[seen]
        err = p["errors"]["still-true"]
        assert err["pos_cm"] == pytest.approx(100 * np.linalg.norm(move[:2]), abs=1e-9)
        assert err["yaw_deg"] == pytest.approx(
            abs(math.degrees(math.remainder(move[2], math.tau))), abs=1e-9
        )
        off = true - marker[t]
        err = p["errors"]["still"]
        assert err["pos_cm"] == pytest.approx(100 * np.linalg.norm(off[:2]), abs=1e-9)
        assert err["yaw_deg"] == pytest.approx(
            abs(math.degrees(math.remainder(off[2], math.tau))), abs=1e-9
        )
        assert err["pos_cm"] > 1.0  # the box moved while the camera was blind (1.48 cm)


def test_the_summary_json_and_csv(tracked):
    report, _, _, out = tracked
    rows = ["still", "still-true", "oracle-vision", "oracle-vision-patch", "oracle-vision-touch",
            "vision"]  # fmt: skip
    assert report["rows"] == rows
    saved = json.loads((out / "t.json").read_text())
    assert {"config", "rows", "summary", "occluded_steps", "decision_points", "episodes",
            "wall_s"} <= set(saved)  # fmt: skip
    assert saved["occluded_steps"] == 14 and saved["decision_points"] == 4
    assert {"points", "pos_err_cm", "yaw_err_deg"} == set(saved["summary"]["rows"]["vision"])
    ci = saved["summary"]["rows"]["vision"]["pos_err_cm"]["ci"]
    assert len(ci) == 2 and all(math.isnan(x) for x in ci)  # one episode: no interval
    pairs = set(saved["summary"]["paired"])
    assert pairs == {f"{r} - {b}" for b in ("still", "oracle-vision") for r in rows if r != b}
    points = report["episodes"][0]["points"]
    for r in rows:
        mean = report["summary"]["rows"][r]["pos_err_cm"]["mean"]
        assert mean == pytest.approx(np.mean([p["errors"][r]["pos_cm"] for p in points]))
    s = report["summary"]
    diff = s["paired"]["vision - oracle-vision"]["yaw_err_deg"]["mean"]
    want = (
        s["rows"]["vision"]["yaw_err_deg"]["mean"]
        - s["rows"]["oracle-vision"]["yaw_err_deg"]["mean"]
    )
    assert diff == pytest.approx(want)
    with open(out / "t.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert [int(r["t"]) for r in table] == [23, 24, 25, 26]
    assert float(table[0]["still-true_pos_cm"]) == pytest.approx(
        points[0]["errors"]["still-true"]["pos_cm"]
    )
    assert {f"{r}_{k}" for r in rows for k in ("pos_cm", "yaw_deg")} <= set(table[0])


def test_the_reporting_seed_is_noted(capsys):
    argv = ["--driver", "idle", "--heads", "--episodes", "1", "--max-steps", "2", "--workers",
            "1", "--seed", "0"]  # fmt: skip
    assert ot.main(argv) == 0
    err = capsys.readouterr().err
    assert "--seed 0 is the reporting seed" in err
    assert ot.main(argv[:-2]) == 0  # the tuning default: no note
    assert "reporting seed" not in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--episodes", "0"], "--episodes must be >= 1, got 0"),
        (["--seed", "-1"], "--seed must be >= 0, got -1"),
        (["--bootstrap", "10"], "--bootstrap must be >= 100, got 10"),
        (["--heads", "oracle"], "--heads oracle: not a dynamics head"),
        (["--heads", "vision", "vision"], "--heads names a head twice"),
        (["--heads", "vision", "--horizon", "5"], "--horizon 5: head vision predicts exactly 10"),
        (["--driver", "nonsense"], "nonsense"),
        (["--occlusion", "none"], "invalid choice: 'none'"),
        (["--occlusion-steps", "0"], "occlusion_steps must be an integer >= 1"),
        (["--suite", "bogus"], "bogus"),
    ],
)
def test_bad_arguments_are_refused(argv, message, capsys):
    assert ot.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("occlusion_tracking: error:") and message in err, err


def test_an_unwritable_output_is_refused(tmp_path, capsys):
    assert ot.main(["--heads", "vision", "--json", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err


def test_the_heads_state_options_reach_the_heads():
    cfg = parse_config(ot.TrackingConfig, ["--heads", "spots", "--no-head-carry",
                                           "--unseen-frames", "filter"])  # fmt: skip
    bench = cfg.bench()
    assert bench.head_carry is False and bench.unseen_frames == "filter"
    pred = make_controller("spots", bench, seed=0).predictor
    assert not pred.carry and pred.tracker.unseen == "filter"
    default = parse_config(ot.TrackingConfig, []).bench()
    assert default.head_carry is True and default.unseen_frames == "hold"
