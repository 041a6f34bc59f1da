"""The learned touch filter (issue 25): the touch step model (features, fit, checkpoint), its
one-step counterfactual data, its training script, the filter's bookkeeping and the benchmark
arm ``vision-touch-primitive``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import benchmarks.common as common
import benchmarks.occlusion_tracking as ot
import benchmarks.push_to_goal as ptg
from benchmarks import dynamics_data, train_touch
from benchmarks.arms import TOUCH_FILTER_ARMS, check_predictor, is_primitive
from controller import run_episode
from controller.baselines import HeuristicController
from controller.predictors import TOUCH_HYPOTHESES, PatchPosterior
from controller.touch_filter import Hypotheses, TouchFilterPredictor, patch_grid
from core.cli import parse_config
from core.patches import SEEN_PATCHES
from envs.tasks import sample_task
from worldmodel.models.touch_step import (
    TOUCH_FEATURES,
    TouchFitConfig,
    TouchStepConfig,
    TouchStepModel,
    apply_change,
    fit_touch_step,
    load_touch_step,
    patch_code,
    pose_targets,
    save_touch_step,
    score,
    touch_features,
)

REPO = Path(__file__).resolve().parents[1]
VISION_HEAD = REPO / "checkpoints" / "heads" / "vision"


def _rot(xy, a):
    c, s = np.cos(a), np.sin(a)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def test_features_are_rotation_equivariant_and_pose_changes_round_trip():
    rng = np.random.default_rng(0)
    ee, obj = rng.uniform(-0.2, 0.2, (5, 2)), rng.uniform(-0.2, 0.2, (5, 3))
    prev, act = rng.uniform(-1, 1, (5, 2)), rng.uniform(-1, 1, (5, 2))
    codes = np.stack([patch_code(p) for p in ("none", "center", "corner_fl", "edge_r", "edge_b")])
    change, felt = rng.uniform(-0.003, 0.003, (5, 3)), rng.uniform(0, 1, (5, 48))
    f = touch_features(ee, obj, prev, act, codes, change, felt)
    assert f.shape == (5, len(TOUCH_FEATURES)) == (5, 62) and f.dtype == np.float32
    np.testing.assert_allclose(f[:, 11:14], change * [1e3, 1e3, 180 / np.pi], rtol=1e-6)
    np.testing.assert_allclose(f[:, 14:], felt, rtol=1e-6)
    # The whole scene turned by 0.7 rad about the origin: every feature but the frame is equal.
    a = 0.7
    g = touch_features(_rot(ee, a), np.concatenate([_rot(obj[:, :2], a), obj[:, 2:] + a], 1),
                       _rot(prev, a), _rot(act, a), codes, change, felt)  # fmt: skip
    rest = [i for i, n in enumerate(TOUCH_FEATURES) if not n.startswith("frame")]
    np.testing.assert_allclose(f[:, rest], g[:, rest], atol=1e-6)
    np.testing.assert_allclose(g[:, 2], np.cos(obj[:, 2] + a), atol=1e-6)
    # A box at yaw 90 deg moved 1 cm along world +x moved along its own -y.
    np.testing.assert_allclose(
        pose_targets([0, 0, np.pi / 2], [0.01, 0, np.pi / 2 + 0.1]), [0, -0.01, 0.1], atol=1e-12
    )
    nxt = obj + rng.uniform(-0.02, 0.02, obj.shape)
    back = apply_change(obj, pose_targets(obj, nxt))
    np.testing.assert_allclose(back[:, :2], nxt[:, :2], atol=1e-12)
    np.testing.assert_allclose(np.cos(back[:, 2] - nxt[:, 2]), 1.0, atol=1e-12)


def test_patch_codes_put_the_corners_between_the_seen_cells():
    np.testing.assert_array_equal(patch_code("none"), [0, 0, 0])
    np.testing.assert_array_equal(patch_code("center"), [0, 0, 1])
    np.testing.assert_array_equal(patch_code("corner_fl"), [1, 1, 1])
    np.testing.assert_array_equal(patch_code("edge_r"), [0, -1, 1])
    with pytest.raises(ValueError, match="unknown friction patch 'corner'"):
        patch_code("corner")
    with pytest.raises(ValueError, match="members=0"):
        TouchStepConfig(members=0)
    with pytest.raises(ValueError, match="unknown friction patch"):
        TouchStepConfig(patches=("edge_x",))


def _linear_data(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A known map: the pose change and the taxels linear in the features; taxels zero for
    half the samples (out of contact)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, len(TOUCH_FEATURES))).astype(np.float32)
    codes = np.stack([patch_code(p) for p in SEEN_PATCHES])
    x[:, 8:11] = codes[rng.integers(len(codes), size=n)]  # a seen hypothesis per sample
    w = np.random.default_rng(99).normal(0, 1, (len(TOUCH_FEATURES), 51))
    w[14:] *= 0.1  # the felt taxels matter less than the geometry
    y = x @ w
    y[:, :3] *= 1e-3  # mm-sized steps, as the box's
    y[x[:, 0] < 0, 3:] = 0.0
    return x, y.astype(np.float32)


def test_fit_learns_a_known_map_sets_sigma_and_round_trips(tmp_path):
    xt, yt = _linear_data(4000, 0)
    xv, yv = _linear_data(500, 1)
    cfg = TouchStepConfig(hidden=64, members=2, patches=("none", "center"))
    model, hist = fit_touch_step(cfg, xt, yt, xv, yv, TouchFitConfig(epochs=30, batch=256))
    s = score(model, xv, yv)
    assert len(hist) == 30 and hist[-1] == {"epoch": 30, **s}
    assert s["pose_rmse_mm"] < 0.2 * s["still_mm"]  # predicting no change: 1.0
    rms = np.sqrt(np.mean(yv[xv[:, 0] >= 0, 3:] ** 2))  # the taxels' scale in contact
    assert 0 < s["taxel_rmse_contact"] < 0.4 * rms  # the mean as the prediction: about 1.0
    assert s["contact_share"] == pytest.approx(0.5, abs=0.06)
    assert model.config.taxel_sigma == pytest.approx(s["taxel_rmse_contact"])
    out = save_touch_step(tmp_path / "m", model, {"note": "test"})
    loaded, meta = load_touch_step(out)
    assert loaded.config == model.config and meta["extra"] == {"note": "test"}
    np.testing.assert_array_equal(loaded.predict(xv)[0], model.predict(xv)[0])
    with pytest.raises(ValueError, match=r"features must be \(N, 62\)"):
        model(torch.zeros(3, 10))
    # A dynamics head's directory is not a touch model; changed weights are refused.
    with pytest.raises(ValueError, match="spots-mpc-dynamics-head"):
        load_touch_step(VISION_HEAD)
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    w = bad / "model.safetensors"
    w.write_bytes(w.read_bytes()[:-8] + b"\0" * 8)
    with pytest.raises(ValueError, match="sha256 differs"):
        load_touch_step(bad)
    with pytest.raises(ValueError, match=r"no config\.json; not a touch-step-model directory"):
        load_touch_step(tmp_path)


@pytest.fixture(scope="module")
def touch_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("touch") / "d"
    argv = ["--out", str(out), "--episodes", "2", "--max-steps", "40", "--every", "40",
            "--branches", "32", "--touch-steps", "4", "--beliefs", "--workers", "1",
            "--suite", "turn-long-occluded"]  # fmt: skip
    assert dynamics_data.main(argv) == 0
    return out, argv


def test_touch_samples_are_the_simulators_steps_under_each_hypothesis(touch_data, capsys):
    out, argv = touch_data
    with np.load(out / "episode-00000.npz") as d:
        n = 40
        assert d["touch_actions"].shape == (n, 4, 2) and d["touch_next"].shape == (n, 6, 4, 3)
        assert d["touch_taxels"].shape == (n, 6, 4, 4, 4, 3)
        assert list(d["touch_patches"]) == list(SEEN_PATCHES)
        np.testing.assert_array_equal(d["touch_step"], np.arange(n))
        # The first sample is the executed action: under the episode's own patch ("center",
        # the first of the cycle) its outcome is the next recorded state, bit for bit.
        own = list(SEEN_PATCHES).index("center")
        np.testing.assert_array_equal(d["touch_next"][:-1, own, 0], d["touch_obj"][1:])
        np.testing.assert_allclose(d["touch_prev_action"][1:], d["touch_actions"][:-1, 0],
                                   atol=1e-6)  # fmt: skip
        # What the episode felt, read back from its own patch's executed samples.
        felt, change = train_touch.history(dict(d))
        np.testing.assert_array_equal(felt[0], 0.0)
        np.testing.assert_array_equal(felt[1:], d["touch_taxels"][:-1, own, 0].reshape(n - 1, 48))
        np.testing.assert_array_equal(change[1:], pose_targets(d["touch_obj"][:-1],
                                                               d["touch_obj"][1:]))  # fmt: skip
        # The pushes touch the box, and another patch reads otherwise somewhere.
        tax = d["touch_taxels"]
        assert np.abs(tax).max() > 0.05
        assert np.abs(tax - tax[:, own : own + 1]).max() > 1e-4
    assert dynamics_data.main([*argv[:-2], "--touch-steps", "5", "--suite",
                               "turn-long-occluded"]) == 2  # fmt: skip
    assert "collected with other settings" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--touch-patches"):
        dynamics_data.DynamicsDataConfig(out=out, touch_steps=2, touch_patches=["x"])
    with pytest.raises(ValueError, match="--touch-steps must be >= 0"):
        dynamics_data.DynamicsDataConfig(out=out, touch_steps=-1)
    # Off by default: the manifest keys of older folders are kept.
    assert "touch_steps" not in dynamics_data.DynamicsDataConfig(out=out).manifest()


@pytest.fixture(scope="module")
def touch_model(touch_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("touch_model")
    argv = ["--data", str(touch_data[0]), "--out", str(out / "m"), "--epochs", "2",
            "--members", "2", "--hidden", "32", "--val-fraction", "0.5", "--threads", "1",
            "--json", str(out / "scores.json")]  # fmt: skip
    assert train_touch.main(argv) == 0
    return out / "m", out / "scores.json"


def test_train_touch_writes_a_model_that_reproduces_its_record(touch_data, touch_model, tmp_path,
                                                               capsys):  # fmt: skip
    model_dir, scores = touch_model
    model, meta = load_touch_step(model_dir)
    assert model.config.patches == tuple(SEEN_PATCHES) and model.config.taxel_sigma > 0
    ex = meta["extra"]
    assert len(ex["data"]) == 2 and all(len(f["sha256"]) == 64 for f in ex["data"])
    assert ex["train_episodes"] == 1 and len(ex["history"]) == 2 and ex["code_version"]
    with np.load(model_dir / "reproduce.npz") as r:
        np.testing.assert_array_equal(model.predict(r["features"])[0], r["predicted"])
    res = json.loads(scores.read_text())
    held = res["scores"]["held_out"]
    assert held["hypotheses"] == list(SEEN_PATCHES) and held["contact_samples"] > 0
    assert 0 <= held["patch_top1"] <= 1 and held["taxel_rmse_contact"] == pytest.approx(
        model.config.taxel_sigma
    )
    # The dead-reckoning score's "stands still" row, recomputed from the held-out episode.
    (val,) = ex["val_episodes"]
    with np.load(touch_data[0] / f"episode-{val:05d}.npz") as d:
        ep = dict(d)
    felt, _ = train_touch.history(ep)
    starts = [t for t in range(len(felt) - 10) if np.abs(felt[t]).max() > 0]
    obj = ep["touch_obj"]
    still = np.mean([np.linalg.norm(obj[t, :2] - obj[t + 10, :2]) for t in starts]) * 100
    assert held["carry_starts"] == len(starts) > 0
    assert held["carry_still_cm"] == pytest.approx(still)
    assert np.isfinite(held["carry_own_cm"]) and np.isfinite(held["carry_none_deg"])
    # A folder with an unseen hypothesis is refused as training data, and scored as --eval.
    ev = tmp_path / "ev"
    ev.mkdir()
    with np.load(touch_data[0] / "episode-00001.npz") as d:
        arrays = dict(d)
    arrays["touch_patches"] = np.array(["corner_fl", *SEEN_PATCHES[1:]])
    np.savez(ev / "episode-00000.npz", **arrays)
    capsys.readouterr()
    assert train_touch.main(["--data", str(ev), "--out", str(tmp_path / "x")]) == 2
    assert "pass such folders as --eval" in capsys.readouterr().err
    argv = ["--data", str(touch_data[0]), "--eval", str(ev), "--out", str(tmp_path / "y"),
            "--epochs", "1", "--members", "1", "--hidden", "16",
            "--val-fraction", "0.5"]  # fmt: skip
    assert train_touch.main(argv) == 0
    got = load_touch_step(tmp_path / "y")[1]["extra"]["scores"]
    assert {"ev:seen", "ev:all", "ev:unseen"} <= set(got)
    assert got["ev:all"]["hypotheses"][0] == "corner_fl"
    assert train_touch.main(["--data", str(tmp_path / "nothing")]) == 2


class _Stub:
    """A touch model whose prediction is known: "center" predicts the felt taxels, every other
    hypothesis 0.2 N more on every value; the pose change is (1 + ix) mm along the box's x for
    a hypothesis with a patch, none without."""

    def __init__(self, felt):
        self.felt = felt

    def predict(self, f):
        code = f[:, 8:11].astype(np.float64)
        out = np.zeros((len(f), 51))
        out[:, 0] = 1e-3 * (1 + code[:, 0]) * code[:, 2]
        centre = np.all(code == [0, 0, 1], 1)
        out[:, 3:] = self.felt[0][None] + np.where(centre, 0.0, 0.2)[:, None]
        return out, np.zeros_like(out)


def test_the_filter_weighs_carries_and_restarts_as_documented(occluded_env, touch_model):
    env = occluded_env
    pred = TouchFilterPredictor(VISION_HEAD, touch_model[0], sigma=0.05, chain=True,
                                hypotheses=TOUCH_HYPOTHESES)  # fmt: skip
    felt = [np.zeros(48)]
    pred.touch = _Stub(felt)
    task = sample_task(env, "turn-long-occluded", 100001, friction_patch="corner_fl")
    obs, info = env.reset(seed=100001, options=dict(task.options))
    pred.reset(env, obs, info)
    heur = HeuristicController()
    heur.reset(env, obs, info)
    codes = np.stack([patch_code(p) for p in TOUCH_HYPOTHESES])
    expect_logw = np.zeros(len(TOUCH_HYPOTHESES))
    poses = pred.carried_poses()
    occluded, touched = 0, 0
    for step in range(30):
        u, _log = heur.act(obs, info)
        obs, _r, _te, _tr, info = env.step(u)
        before = felt[0]
        felt[0] = np.asarray(obs["tactile"], np.float64).reshape(-1)
        pred.observe(obs, info)
        heur.observe(obs, info)
        if np.abs(felt[0]).max() > 0 or np.abs(before).max() > 0:  # touch: the weights move
            touched = touched or step + 1
            wrong = -48 * 0.2**2 / (2 * 0.05**2)
            expect_logw += np.where(np.all(codes == [0, 0, 1], 1), 0.0, wrong)
        np.testing.assert_allclose(pred._posterior.log_weights, expect_logw)
        raw = pred.tracker.raw()
        if info["occluded"]:
            occluded += 1
            steps = 1e-3 * (1 + codes[:, 0]) * codes[:, 2]
            poses = poses + np.stack([np.cos(poses[:, 2]) * steps, np.sin(poses[:, 2]) * steps,
                                      np.zeros(len(steps))], 1)  # fmt: skip
            np.testing.assert_allclose(pred.carried_poses(), poses, atol=1e-12)
            # The planning head starts from the most probable hypothesis' pose ("center").
            centre = poses[TOUCH_HYPOTHESES.index("center")]
            np.testing.assert_allclose(raw["obj_vision"], centre, atol=1e-12)
        else:
            poses = np.tile(raw["obj_vision"], (len(TOUCH_HYPOTHESES), 1))
            np.testing.assert_array_equal(pred.carried_poses(), poses)
    assert occluded >= 5  # the heuristic reaches the box within 30 steps
    post = pred.posterior()
    # Named at the first step with touch (counted from reset), not before.
    assert max(post, key=post.get) == "center" and pred.confident == (touched, "center")
    assert touched > 5


def test_bad_input_and_the_arm_is_wired(touch_model):
    with pytest.raises(ValueError, match="anaesthetised=True is refused"):
        TouchFilterPredictor(VISION_HEAD, touch_model[0], anaesthetised=True)
    with pytest.raises(ValueError, match="touch_channels='pressure'"):
        TouchFilterPredictor(VISION_HEAD, touch_model[0], touch_channels="pressure")
    with pytest.raises(ValueError, match=r"sigma=-1\.0"):
        TouchFilterPredictor(VISION_HEAD, touch_model[0], sigma=-1.0)
    with pytest.raises(ValueError, match="--touch-sigma"):
        common.BenchConfig(touch_sigma=0.0)
    assert "vision-touch-primitive" in TOUCH_FILTER_ARMS and is_primitive("vision-touch-primitive")
    assert check_predictor("vision-touch-primitive") == "vision-touch-primitive"
    cfg = common.BenchConfig(predictor=["vision-touch-primitive"], touch_model=touch_model[0],
                             touch_sigma=0.3, touch_channels="normal")  # fmt: skip
    ctrl = common.make_controller("vision-touch-primitive", cfg, seed=0)
    assert isinstance(ctrl.predictor, TouchFilterPredictor)
    assert ctrl.predictor.sigma == 0.3 and len(ctrl.predictor._values) == 16
    seen = common.BenchConfig(predictor=["vision-touch-primitive"], touch_model=touch_model[0],
                              touch_hypotheses="seen")  # fmt: skip
    pred = common.make_controller("vision-touch-primitive", seen, seed=0).predictor
    assert pred.hypotheses.labels == ("none", "center", "edge_f", "edge_b", "edge_l", "edge_r")
    alone = common.BenchConfig(predictor=["vision-touch-primitive"], touch_model=touch_model[0],
                               touch_hypotheses="none")  # fmt: skip
    alone_pred = common.make_controller("vision-touch-primitive", alone, seed=0).predictor
    assert alone_pred.hypotheses.labels == ("none",)  # the carry without inference
    grid = common.BenchConfig(predictor=["vision-touch-primitive"], touch_model=touch_model[0],
                              touch_hypotheses="grid")  # fmt: skip
    grid_pred = common.make_controller("vision-touch-primitive", grid, seed=0).predictor
    assert len(grid_pred.hypotheses.labels) == 51
    assert "touch_hypotheses" not in grid.run_config()  # the default
    assert "touch_strengths" not in grid.run_config()
    named = common.BenchConfig(predictor=["vision-touch-primitive"], touch_model=touch_model[0],
                               touch_hypotheses="all")  # fmt: skip
    assert (
        common.make_controller("vision-touch-primitive", named, seed=0).predictor.hypotheses.labels
        == TOUCH_HYPOTHESES
    )
    assert named.run_config()["touch_hypotheses"] == "all"
    fine = common.BenchConfig(predictor=["vision-touch-primitive"], touch_model=touch_model[0],
                              touch_hypotheses="grid", touch_strengths=[0.25, 1.0])  # fmt: skip
    assert len(common.make_controller("vision-touch-primitive", fine, seed=0)
               .predictor.hypotheses.labels) == 51  # fmt: skip
    assert fine.run_config()["touch_strengths"] == [0.25, 1.0]
    mean = common.BenchConfig(predictor=["vision-touch-primitive"], touch_model=touch_model[0],
                              touch_estimate="mean")  # fmt: skip
    assert (
        common.make_controller("vision-touch-primitive", mean, seed=0).predictor.estimate == "mean"
    )
    assert mean.run_config()["touch_estimate"] == "mean"
    assert (
        "touch_estimate"
        not in common.BenchConfig(predictor=["vision-touch-primitive"]).run_config()
    )
    with pytest.raises(ValueError, match=r"estimate='median'; allowed: \('map', 'mean'\)"):
        TouchFilterPredictor(VISION_HEAD, touch_model[0], estimate="median")
    with pytest.raises(ValueError, match="needs --touch-hypotheses grid, not 'all'"):
        common.BenchConfig(touch_hypotheses="all", touch_strengths=[0.5])
    with pytest.raises(ValueError, match=r"--touch-strengths must be .* got \[0.5, -1.0\]"):
        common.BenchConfig(touch_hypotheses="grid", touch_strengths=[0.5, -1.0])
    keys = cfg.run_config()
    assert keys["touch_sigma"] == 0.3 and "touch_model" in keys
    plain = common.BenchConfig(predictor=["vision-touch-primitive"]).run_config()
    assert "touch_sigma" not in plain and "touch_model" not in plain  # defaults: old keys


def test_an_episode_of_the_arm_records_what_touch_told(touch_model):
    cfg = common.BenchConfig(predictor=["vision-touch-primitive"], suite=["turn-long-occluded"],
                             seed=1, episodes=1, max_steps=25,
                             touch_model=touch_model[0])  # fmt: skip
    (job,) = common.make_tasks("visually_identical", "turn-long-occluded", cfg)
    job = {**job, "scenario": "visually_identical", "predictor": cfg.predictor[0],
           "record": False}  # fmt: skip
    rec = ptg.run_job(job, dict(cfg.__dict__))
    assert rec["steps"] == 25 and rec["touch_patch"] in TOUCH_HYPOTHESES
    assert 0 <= rec["touch_p_true"] <= 1 and rec["first_contact_step"] is not None
    grid = patch_grid()  # the default hypotheses: the label of a cell and strength
    assert rec["touch_hypothesis"] in grid.labels


def test_without_occlusion_the_filter_plans_as_vision_primitive(vi_env, touch_model):
    # The filter replaces the head's carry only while the camera is hidden: on a camera that
    # sees every frame, the two arms drive the fingertip and the box alike, bit for bit.
    cfg = common.BenchConfig(predictor=["vision-touch-primitive"], touch_model=touch_model[0])
    task = sample_task(vi_env, "turn", 100002, friction_patch="corner_br")
    logs = []
    for arm in ("vision-primitive", "vision-touch-primitive"):
        ctrl = common.make_controller(arm, cfg, seed=0)
        logs.append(run_episode(vi_env, ctrl, seed=100002, options=dict(task.options),
                                max_steps=20))  # fmt: skip
    ee = [np.array([s["obs"]["ee_xy"] for s in log.steps]) for log in logs]
    box = [np.array([s["object_pose"] for s in log.steps]) for log in logs]
    assert len(ee[0]) == 20 and np.linalg.norm(ee[0][-1] - ee[0][0]) > 0.02  # it moved
    np.testing.assert_array_equal(ee[0], ee[1])
    np.testing.assert_array_equal(box[0], box[1])
    assert sum(ctrl.predictor.posterior().values()) == pytest.approx(1.0)


def test_occlusion_tracking_scores_the_filter_beside_the_vision_head(touch_model):
    # The heuristic's episode of the tracking tests (36 steps, 4 decision points): the filter's
    # row is the vision head from the filter's carried pose, scored at every point.
    argv = ["--driver", "heuristic", "--heads", "vision", "vision-touch-primitive",
            "--touch-model", str(touch_model[0]), "--episodes", "1", "--max-steps", "36",
            "--workers", "1", "--bootstrap", "200"]  # fmt: skip
    report = ot.run(parse_config(ot.TrackingConfig, argv))
    points = report["episodes"][0]["points"]
    assert len(points) == 4
    for p in points:
        e = p["errors"]["vision-touch-primitive"]
        assert np.isfinite(e["pos_cm"]) and np.isfinite(e["yaw_deg"])
    assert "vision-touch-primitive" in report["rows"]


def test_the_additive_patch_form_makes_a_corner_the_sum_of_its_edges():
    rng = np.random.default_rng(3)
    base = rng.uniform(-1, 1, (7, len(TOUCH_FEATURES))).astype(np.float32)

    def at(model, patch):
        x = base.copy()
        x[:, 8:11] = patch_code(patch)
        return model.predict(x)[0]

    torch.manual_seed(0)
    lin = TouchStepModel(TouchStepConfig(hidden=16, members=2))
    for corner, (a, b) in {"corner_fl": ("edge_f", "edge_l"),
                           "corner_br": ("edge_b", "edge_r")}.items():  # fmt: skip
        np.testing.assert_allclose(at(lin, corner), at(lin, a) + at(lin, b) - at(lin, "center"),
                                   atol=1e-5)  # fmt: skip
    # The patch code is no MLP input of the additive form; every seen patch has its own head.
    assert lin.members[0][0].in_features == len(TOUCH_FEATURES) - 3
    assert lin.members[0][-1].out_features == 6 * 51
    # front and back are two heads, not one sign-flipped one
    d_front = at(lin, "edge_f") - at(lin, "center")
    d_back = at(lin, "edge_b") - at(lin, "center")
    assert np.abs(d_front + d_back).max() > 1e-3
    free = TouchStepModel(TouchStepConfig(hidden=16, members=2, patch_form="input"))
    gap = at(free, "corner_fl") - (at(free, "edge_f") + at(free, "edge_l") - at(free, "center"))
    exact = at(lin, "corner_fl") - (at(lin, "edge_f") + at(lin, "edge_l") - at(lin, "center"))
    assert np.abs(gap).max() > 100 * np.abs(exact).max()  # the input form is not additive
    with pytest.raises(ValueError, match="patch_form='quadratic'"):
        TouchStepConfig(patch_form="quadratic")


def test_the_patch_grid_scales_the_named_patches_and_reports_them_by_their_nearest_cell():
    grid = patch_grid(levels=5, strengths=(0.5, 1.0))
    assert len(grid.labels) == 1 + 2 * 25 and grid.labels[0] == grid.patches[0] == "none"
    codes = dict(zip(grid.labels, grid.codes, strict=True))
    full = {lab: code for lab, code in codes.items() if lab.endswith("x1")}
    for name, label in {"corner_fl": "cell(+1.00,+1.00)x1", "edge_r": "cell(+0.00,-1.00)x1",
                        "center": "cell(+0.00,+0.00)x1"}.items():  # fmt: skip
        np.testing.assert_array_equal(full[label], patch_code(name))  # strength 1: the named code
    by_label = dict(zip(grid.labels, grid.patches, strict=True))
    assert by_label["cell(+0.50,+1.00)x0.5"] == "edge_l"  # |0.5| rounds to 0
    assert by_label["cell(-1.00,+0.50)x1"] == "edge_b"
    assert by_label["cell(-1.00,-1.00)x0.5"] == "corner_br"
    # Under the additive model a patch at strength s is the named patch's effect scaled by s.
    torch.manual_seed(0)
    model = TouchStepModel(TouchStepConfig(hidden=16, members=2))
    x = np.random.default_rng(5).uniform(-1, 1, (6, len(TOUCH_FEATURES))).astype(np.float32)

    def at(code):
        xx = x.copy()
        xx[:, 8:11] = code
        return model.predict(xx)[0]

    half = codes["cell(+1.00,-1.00)x0.5"]
    none, corner = at(patch_code("none")), at(patch_code("corner_fr"))
    np.testing.assert_allclose(at(half), none + 0.5 * (corner - none), atol=1e-5)
    with pytest.raises(ValueError, match="levels=1"):
        patch_grid(levels=1)
    with pytest.raises(ValueError, match=r"strengths=\(0\.0,\)"):
        patch_grid(strengths=(0.0,))
    with pytest.raises(ValueError, match=r"one \(3,\) code and one patch per label"):
        Hypotheses(("a", "b"), np.zeros((2, 3)), ("none",))
    with pytest.raises(ValueError, match="unknown friction patch 'edge_x'"):
        Hypotheses(("a",), np.zeros((1, 3)), ("edge_x",))


def test_a_posterior_over_many_hypotheses_reports_their_patches_summed():
    post = PatchPosterior(("a", "b", "c"), ("none", "edge_l", "edge_l"))
    best = post.update(np.log([0.2, 0.4, 0.4]))
    assert best == 1 and post.confident is None  # the first of equals; edge_l 0.8 < 0.9
    np.testing.assert_allclose(list(post.as_dict().values()), [0.2, 0.8])
    assert list(post.as_dict()) == ["none", "edge_l"]
    post.update(np.log([0.25, 0.5, 1.0]))  # each hypothesis' weight x its likelihood
    p = np.array([0.05, 0.2, 0.4]) / 0.65
    np.testing.assert_allclose(post.probabilities(), p)
    # Neither edge_l hypothesis reaches 0.9 alone; their patch does (0.92), at step 2.
    assert post.best == 2 and post.confident == (2, "edge_l")
    np.testing.assert_allclose(post.as_dict()["edge_l"], p[1] + p[2])
    with pytest.raises(ValueError, match="2 patches for 3 hypotheses"):
        PatchPosterior(("a", "b", "c"), ("none", "edge_l"))


def test_the_mean_estimate_is_the_posteriors_mean_pose(occluded_env, touch_model):
    env = occluded_env
    three = ("none", "edge_l", "edge_r")
    pred = TouchFilterPredictor(VISION_HEAD, touch_model[0], hypotheses=three, estimate="mean",
                                chain=True)  # fmt: skip
    task = sample_task(env, "turn-long-occluded", 100001, friction_patch="corner_fl")
    obs, info = env.reset(seed=100001, options=dict(task.options))
    pred.reset(env, obs, info)
    pred._poses = np.array([[0.1, 0.0, np.pi - 0.1], [0.2, 0.1, -np.pi + 0.1], [0.4, 0.3, 0.0]])
    pred._posterior.log_weights = np.log([0.25, 0.25, 0.5])
    # x, y weighted; the yaws +-(pi - 0.1) average to pi (not 0), then pull toward 0 by half
    np.testing.assert_allclose(pred.mean_pose()[:2], [0.275, 0.175])
    c = 0.5 * np.cos(np.pi - 0.1) + 0.5
    np.testing.assert_allclose(pred.mean_pose()[2], np.arctan2(0.0, c), atol=1e-12)
    pred._posterior.log_weights = np.log([0.5, 0.5, 1e-300])
    np.testing.assert_allclose(abs(pred.mean_pose()[2]), np.pi, atol=1e-12)
