"""Commanded fingertip poses (issue 10): the path the actions asked for, rebuilt the same way
from a trial's actions (training data) and from the env's ``info["ee_target"]`` (control),
fed to models with ``pose_input="commanded"`` so the arm's yield to the contact forces (a
trace of what touch tells) is not in their input."""

from __future__ import annotations

import json

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch
from test_branches import BR, FRAMES

import benchmarks.belief_accuracy as ba
import envs  # noqa: F401  (registers the env ids)
import worldmodel as wm
from controller.predictors import WorldModelPredictor
from core.cli import parse_config
from core.limits import DEFAULT_LIMITS
from envs.collect import PushProtocol, collect_split
from worldmodel.checkpoint import save
from worldmodel.data import DataFormatError, PushDataset
from worldmodel.data.commanded import (
    CommandLimits,
    commanded_branch_poses,
    commanded_poses,
    limits_from_env_config,
    pose_input_of,
)
from worldmodel.evaluation.belief import load_whole_trials
from worldmodel.models.config import ModelConfig

LIM = CommandLimits.of(DEFAULT_LIMITS)


def test_commanded_poses_integrate_clip_and_keep_the_start_height_and_orientation():
    ee = np.zeros((4, 7))
    ee[0] = [0.212, 0.0, 0.022, 0.0, 0.7071, 0.7071, 0.0]
    ee[1:, :3] = [[0.3, 0.3, 0.5]] * 3  # whatever the arm did: not read after frame 0
    act = np.array([[1.0, 0.5], [3.0, -1.0], [1.0, 0.0], [9.0, 9.0]])  # last one unused
    out = commanded_poses(ee, act, LIM)
    step = DEFAULT_LIMITS.dt * DEFAULT_LIMITS.max_speed  # 5 mm at |u| = 1
    x1 = DEFAULT_LIMITS.ee_workspace[0][1]  # 0.22
    # by hand: +5 mm, then the clipped action 1 (not 3) stops at the workspace edge, 0.22
    np.testing.assert_allclose(out[:, 0], [0.212, 0.217, x1, x1], atol=1e-12)
    np.testing.assert_allclose(out[:, 1], [0.0, 0.5 * step, -0.5 * step, -0.5 * step])
    np.testing.assert_array_equal(out[:, 2:], np.broadcast_to(ee[0, 2:], (4, 5)))
    with pytest.raises(ValueError, match=r"need ee_pose \(T, 7\) and action \(T, 2\); got"):
        commanded_poses(ee, act[:3], LIM)
    with pytest.raises(ValueError, match=r"step=0.0 m per action unit; must be > 0"):
        CommandLimits(0.0, DEFAULT_LIMITS.ee_workspace)


def test_branch_poses_start_from_the_branch_frames_commanded_target():
    cmd = commanded_poses(np.tile([0.0, 0.0, 0.02, 1, 0, 0, 0], (5, 1)), np.ones((5, 2)), LIM)
    acts = np.zeros((2, 3, 4, 2))
    acts[1, 2] = [[-1, 0]] * 4
    out = commanded_branch_poses(cmd, np.array([1, 3]), acts, LIM)
    assert out.shape == (2, 3, 4, 7)
    np.testing.assert_allclose(out[0, :, :, :2], np.broadcast_to(cmd[1, :2], (3, 4, 2)))
    back = cmd[3, 0] - 0.005 * np.arange(1, 5)
    np.testing.assert_allclose(out[1, 2, :, 0], back, atol=1e-12)


def test_the_env_reports_its_target_and_the_rebuilt_path_matches_it():
    env = gym.make("TactilePush-v0", scenario="visually_identical")
    obs, info = env.reset(seed=3)
    ee0, t0 = obs["ee_pose"].copy(), info["ee_target"][:2].copy()
    assert np.linalg.norm(ee0[:2] - t0) < 1e-3  # the IK start
    rng = np.random.default_rng(0)
    toward = info["object_pose"][:2] - ee0[:2]
    toward /= np.linalg.norm(toward)
    acts = np.zeros((16, 2))
    acts[:15] = toward + rng.normal(0, 0.2, (15, 2))  # a push into the box, a little jittered
    measured, targets, contact = [ee0], [info["ee_target"][:2]], []
    for u in acts[:15]:
        obs, _, _, _, info = env.step(u.astype(np.float32))
        measured.append(obs["ee_pose"].copy())
        targets.append(info["ee_target"][:2].copy())
        contact.append(info["contact"])
    env.close()
    assert any(contact)
    cmd = commanded_poses(np.array(measured), acts, CommandLimits.of(env.unwrapped.limits))
    np.testing.assert_allclose(cmd[:, :2], ee0[:2] + (np.array(targets) - t0), atol=1e-12)
    lag = np.linalg.norm(np.array(measured)[1:, :2] - cmd[1:, :2], axis=1)
    assert 1e-4 < lag.max() < 3e-3  # the arm lags the target by a fraction of a millimetre


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """One mirrored pair (the same start and actions, mirrored patches), with branches."""
    root = tmp_path_factory.mktemp("pair")
    collect_split("visually_identical", "train", 2, root, protocol=PushProtocol(frames=FRAMES),
                  progress=False, kind="mirrored", branches=BR)  # fmt: skip
    return root / "visually_identical" / "train"


def _ds(path, pose_input, normalizer=None, branches=True):
    nz = normalizer or PushDataset(path, val_fraction=0.5).normalizer
    return PushDataset(path, context=2, horizon=FRAMES - 2, split="all", ground_truth=True,
                       whole_trials=True, branches=branches, pose_input=pose_input,
                       normalizer=nz)  # fmt: skip


def test_dataset_feeds_the_commanded_path_and_the_pairs_measured_paths_differ(pair):
    meas = _ds(pair, "measured")
    cmd = _ds(pair, "commanded", meas.normalizer)
    nz = meas.normalizer
    a, b = meas[0], meas[1]
    ca, cb = cmd[0], cmd[1]
    assert int(a["group"]) == int(b["group"]) >= 0
    with h5py.File(cmd.files[0], "r") as f:
        lim = limits_from_env_config(f.attrs["env_config"])
    assert lim == LIM
    for m, c in ((a, ca), (b, cb)):
        ee, act, br_act = _arrays(cmd, m, ("ee_pose", "action", "branch_action"))
        want = commanded_poses(ee, act, LIM)
        np.testing.assert_allclose(c["pose"].numpy(), nz.pose(want), atol=1e-5)
        np.testing.assert_array_equal(c["raw_pose"].numpy(), m["raw_pose"].numpy())
        np.testing.assert_array_equal(c["tactile"].numpy(), m["tactile"].numpy())
        br = commanded_branch_poses(want, m["branch_start"].numpy(), br_act, LIM)
        np.testing.assert_allclose(c["branch_pose"].numpy(), nz.pose(br), atol=1e-5)
    # the pair: one command stream, so one commanded path; the arms' measured paths part
    # after contact (each yields to its own patch), and the taxels differ
    np.testing.assert_array_equal(ca["pose"].numpy(), cb["pose"].numpy())
    np.testing.assert_array_equal(ca["branch_pose"].numpy(), cb["branch_pose"].numpy())
    first = int(np.argmax(a["contact"].numpy()))
    assert first > 0
    np.testing.assert_array_equal(a["raw_pose"][:first], b["raw_pose"][:first])
    assert (a["raw_pose"][first:] - b["raw_pose"][first:]).abs().max() > 1e-6
    assert not torch.equal(a["tactile"], b["tactile"])


def _arrays(ds, item, keys):
    """The item's trial's arrays as stored (float64 poses)."""
    trial = ds.trials[int(item["episode"])]
    with h5py.File(ds.files[trial.file], "r") as f:
        return [f["episodes"][trial.name][k][()] for k in keys]


def test_pose_input_is_validated_and_other_sources_are_refused(pair, tmp_path):
    with pytest.raises(ValueError, match=r"pose_input='planned'; allowed are measured, commanded"):
        _ds(pair, "planned")
    with pytest.raises(ValueError, match=r"pose_input='planned'; allowed: 'measured', 'commanded'"):
        ModelConfig(pose_input="planned")
    copy = tmp_path / "real.h5"
    copy.write_bytes(next(pair.glob("*.h5")).read_bytes())
    with h5py.File(copy, "r+") as f:
        f.attrs["env_config"] = json.dumps({"entry_point": "robot_driver:Panda"})
    with pytest.raises(DataFormatError, match=r"entry_point='robot_driver:Panda'"):
        _ds(copy, "commanded", _ds(pair, "measured").normalizer, branches=False)
    assert pose_input_of(object()) == "measured"  # models without a config (persistence)


def _models(tmp_path):
    """The same weights saved as a measured-pose and as a commanded-pose checkpoint."""
    from worldmodel.data import Normalizer

    norm = Normalizer([1.0, 0.5, 0.5], [-0.2, -0.3, 0.0, 0, 0, 0, 0], [0.25, 0.3, 0.05, 1, 1, 1, 1])
    out = {}
    for pose_input in ("measured", "commanded"):
        torch.manual_seed(0)
        m = wm.make_model("spots", preset="small", delta_readout=True, pose_input=pose_input)
        m.delta_readout_trained.fill_(True)
        save(tmp_path / pose_input, m, norm)
        out[pose_input] = tmp_path / pose_input
    return out


def test_belief_accuracy_commanded_ablation_equals_a_model_trained_on_commanded_poses(
    pair, tmp_path
):
    ck = _models(tmp_path)
    argv = [str(pair), "--models", f"m={ck['measured']}", f"c={ck['commanded']}",
            "--ablation", "none", "commanded", "anaesthetised+commanded", "--horizon",
            "4", "--steps", "1", "4", "--every", "4", "--threads", "1"]  # fmt: skip
    rep = ba.run(parse_config(ba.BeliefConfig, argv))
    rows = {(r["model"], r["ablation"]): r for r in rep["rows"]}
    # a commanded model has nothing left to take away by the commanded ablations
    assert set(rows) == {("m", "none"), ("m", "commanded"), ("m", "anaesthetised+commanded"),
                         ("c", "none")}  # fmt: skip

    def errors(r):
        return [(c["pos"]["model"], c["yaw"]["model"]) for c in r["steps"].values()]

    assert errors(rows["m", "commanded"]) == errors(rows["c", "none"])
    assert errors(rows["m", "commanded"]) != errors(rows["m", "none"])
    model, norm, _ = wm.checkpoint.load(ck["commanded"])
    batches, _ = load_whole_trials([pair], model.context, norm, pose_input=pose_input_of(model))
    ref = _ds(pair, "commanded", norm, branches=False)
    np.testing.assert_array_equal(batches[0]["pose"][1].numpy(), ref[1]["pose"].numpy())


def _obs(x):
    return {
        "image": np.zeros((64, 64, 3), np.uint8),
        "tactile": np.zeros((4, 4, 3), np.float32),
        "ee_pose": np.array([x, 0.01, 0.022, 0.0, 0.7071, 0.7071, 0.0]),
    }


class _Env:
    unwrapped = type("Unwrapped", (), {"limits": DEFAULT_LIMITS})()


def test_the_predictor_feeds_a_commanded_checkpoint_the_commanded_path(tmp_path):
    ck = _models(tmp_path)
    fed = []
    p = WorldModelPredictor(ck["commanded"], mode="exact")
    assert p.pose_input == "commanded"
    p.model.observe = lambda obs, generator=None, frame="observed": fed.append(
        obs["ee_pose"].copy()
    )
    target0 = np.array([0.0995, 0.0100, 0.022])  # the IK start is 0.5 mm off the target
    p.reset(_Env(), _obs(0.1), {"ee_target": target0})
    # the arm lags its target by 0.4 mm and tilts; the model reads the target's path
    obs = _obs(0.1046)
    obs["ee_pose"][3:] = [0.01, 0.7, 0.71, 0.0]
    p.observe(obs, {"ee_target": target0 + np.array([0.005, 0.001, 0.0])})
    np.testing.assert_allclose(fed[0], _obs(0.1)["ee_pose"])
    np.testing.assert_allclose(fed[1], [0.105, 0.011, 0.022, 0.0, 0.7071, 0.7071, 0.0])
    fut = p.future_poses(torch.ones(2, 3, 2))
    np.testing.assert_allclose(fut[0, :, 0], 0.105 + 0.005 * np.arange(1, 4), atol=1e-7)
    np.testing.assert_allclose(fut[0, :, 2:], np.broadcast_to(fed[1][2:], (3, 5)))
    m = WorldModelPredictor(ck["measured"], mode="exact")
    assert m.pose_input == "measured"
    m.reset(_Env(), _obs(0.1), {})  # a measured-pose model needs no target
    m.observe(obs, {})
    np.testing.assert_allclose(m.future_poses(torch.ones(1, 1, 2))[0, 0, 3:], obs["ee_pose"][3:])
    with pytest.raises(ValueError, match=r"commanded fingertip poses .* info has no 'ee_target'"):
        WorldModelPredictor(ck["commanded"], mode="exact").reset(_Env(), _obs(0.1), {})


def test_training_reads_the_pose_input_from_the_model_config(pair, tmp_path, monkeypatch):
    import worldmodel.data.dataset as dataset_module
    from worldmodel.train import main as train_main

    seen = []

    class Recording(PushDataset):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            seen.append(self.pose_input)

    monkeypatch.setattr(dataset_module, "PushDataset", Recording)
    out = tmp_path / "run"
    argv = ["--model", "actp", "--preset", "small", "--data", str(pair), "--out", str(out),
            "--objective", "control", "--pose-targets", "ground-truth", "--set",
            "delta_readout=true", "--set", "overshoot=4", "--set", 'pose_input="commanded"',
            "--window", "12", "--batch-size", "1", "--max-steps", "1", "--val-fraction", "0.5",
            "--threads", "1", "--no-progress"]  # fmt: skip
    assert train_main(argv) == 0
    assert seen == ["commanded", "commanded"]  # train and validation
    model, _, _ = wm.checkpoint.load(out / "last")
    assert pose_input_of(model) == "commanded"


def test_yield_channel_measures_the_pairs_input_differences(pair, tmp_path, capsys):
    import benchmarks.yield_channel as yc

    ck = _models(tmp_path)
    rep = yc.run(yc.YieldConfig([pair], ck["measured"], after=5, json=tmp_path / "y.json"))
    assert rep["pairs"] == 1 and json.loads((tmp_path / "y.json").read_text())["pairs"] == 1
    # an independent computation from the items
    _, norm, _ = wm.checkpoint.load(ck["measured"])
    a, b = _ds(pair, "measured", norm)[0], _ds(pair, "measured", norm)[1]
    t0 = int(np.argmax((a["contact"] | b["contact"]).numpy()))
    want = (a["pose"][t0 : t0 + 5] - b["pose"][t0 : t0 + 5]).abs().amax(0).numpy()
    np.testing.assert_allclose(rep["measured"]["median"], want, rtol=1e-6)
    np.testing.assert_array_equal(rep["commanded"]["median"], np.zeros(7))
    assert max(rep["measured"]["median"]) > 0 and rep["tactile"]["median"] > 0
    assert "| commanded pose, model units | 0 [0] |" in capsys.readouterr().out
    assert yc.main([str(pair), "--checkpoint", str(tmp_path), "--after", "5"]) == 2
    assert "is not a checkpoint directory" in capsys.readouterr().err
