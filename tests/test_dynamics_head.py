"""Pose-space dynamics heads (issue 24): the ensemble, its training on a linear system, its
checkpoint, the state features and rungs, the predictor, the branch data and the training
script, and the head as a benchmark arm."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks import dynamics_data, train_dynamics
from benchmarks.arms import check_predictor, label
from benchmarks.common import BenchConfig, make_controller
from controller import run_episode
from controller.dynamics import (
    BLOCK_DIMS,
    RUNGS,
    DynamicsPredictor,
    build_features,
    rotate,
)
from core.cli import UsageError
from envs.tactile_push import TactilePushEnv
from envs.tasks import sample_task
from worldmodel.checkpoint import read_meta
from worldmodel.models.dynamics import (
    DynamicsConfig,
    FitConfig,
    PoseDynamics,
    fit_dynamics,
    load_dynamics,
    save_dynamics,
)

T = 4
REPO = Path(__file__).resolve().parents[1]


def cfg(**kw) -> DynamicsConfig:
    base = dict(feature_names=("a", "b", "c"), horizon=T, hidden=32, members=3)
    return DynamicsConfig(**(base | kw))


def linear_system(s: int = 120, k: int = 16, seed: int = 0):
    """Pose change = cumsum(gain(f) * a): x, y follow the action scaled by feature 0 (0.5 to
    1.5), yaw turns with feature 1 times the lateral action. The head must learn how the
    action's effect depends on the state."""
    rng = np.random.default_rng(seed)
    f = rng.uniform(-1, 1, (s, 3)).astype(np.float32)
    a = rng.uniform(-1, 1, (s, k, T, 2)).astype(np.float32)
    gain = (1.0 + 0.5 * f[:, 0])[:, None, None, None] * 0.01
    step = np.concatenate([gain * a, 0.05 * f[:, 1, None, None, None] * a[..., 1:]], -1)
    return f, a, np.cumsum(step, axis=2).astype(np.float32)


def test_head_shapes_and_the_horizon_it_refuses():
    m = PoseDynamics(cfg())
    y = m(torch.zeros(5, 3), torch.zeros(5, 7, T, 2))
    assert y.shape == (3, 5, 7, T, 3)
    mean, std = m.predict(torch.zeros(3), torch.zeros(9, T, 2))
    assert mean.shape == std.shape == (9, T, 3)
    with pytest.raises(ValueError, match=r"T=4.*got \(1, 9, 5, 2\)"):
        m.predict(torch.zeros(3), torch.zeros(9, 5, 2))
    with pytest.raises(ValueError, match=r"features must be \(S, 3\)"):
        m(torch.zeros(5, 4), torch.zeros(5, 7, T, 2))
    with pytest.raises(ValueError, match="members=0"):
        cfg(members=0)
    with pytest.raises(ValueError, match="frame='body'"):
        cfg(frame="body")


def test_fit_learns_a_state_dependent_linear_system_and_is_seeded():
    f, a, y = linear_system()
    fit = FitConfig(epochs=40, batch=256, lr=3e-3, seed=3)
    model, hist = fit_dynamics(cfg(), f, a, y, fit)
    still = float((y[:, :, -1] ** 2).sum(-1).mean())
    # Held-out states: far better than "stands still" (measured about 0.01 of it).
    assert hist[-1]["val_mse"] < 0.05 * still
    assert hist[-1]["train_mse"] < hist[0]["train_mse"]
    # The action's effect grows with feature 0 as the system's does.
    acts = torch.tensor(a[0, :1])
    lo, _ = model.predict(torch.tensor([-1.0, 0.0, 0.0]), acts)
    hi, _ = model.predict(torch.tensor([1.0, 0.0, 0.0]), acts)
    assert float(hi[0, -1, :2].abs().sum()) > float(lo[0, -1, :2].abs().sum())
    again, hist2 = fit_dynamics(cfg(), f, a, y, fit)
    assert hist2 == hist  # the same seed on the same machine: bit for bit
    for p, q in zip(model.state_dict().values(), again.state_dict().values(), strict=True):
        assert torch.equal(p, q)


def test_fit_refuses_mismatched_arrays():
    f, a, y = linear_system(s=4, k=2)
    with pytest.raises(ValueError, match="must share S"):
        fit_dynamics(cfg(), f[:3], a, y)
    with pytest.raises(ValueError, match=r"targets \(S, K, T, 3\) expected"):
        fit_dynamics(cfg(), f, a, y[..., :2])


def test_checkpoint_round_trip_and_refusals(tmp_path):
    f, a, y = linear_system(s=20, k=4)
    model, _ = fit_dynamics(cfg(), f, a, y, FitConfig(epochs=2, seed=0))
    d = save_dynamics(tmp_path / "head", model, {"rung": "x"})
    back, meta = load_dynamics(d)
    assert meta["extra"] == {"rung": "x"} and back.config == model.config
    x = (torch.tensor(f[0]), torch.tensor(a[0]))
    assert torch.equal(model.predict(*x)[0], back.predict(*x)[0])
    save_dynamics(d, model, {"rung": "y"})  # overwriting swaps the folder in whole
    assert load_dynamics(d)[1]["extra"] == {"rung": "y"}
    w = d / "model.safetensors"
    w.write_bytes(w.read_bytes()[:-10])
    with pytest.raises(ValueError, match="sha256 differs"):
        load_dynamics(d)
    with pytest.raises(ValueError, match="not a dynamics-head directory"):
        load_dynamics(tmp_path / "nothing")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="format 'other'"):
        load_dynamics(tmp_path / "bad")


def raw_state(rng) -> dict:
    return {
        "ee_xy": rng.normal(size=2) * 0.05,
        "obj_true": np.array([*rng.normal(size=2) * 0.05, rng.uniform(-3, 3)]),
        "obj_vision": np.array([*rng.normal(size=2) * 0.05, rng.uniform(-3, 3)]),
        "vision_stale": 2.0,
        "taxels": rng.normal(size=(4, 4, 3)),
        "prev_action": rng.uniform(-1, 1, 2),
        "patch": np.eye(10)[3],
        "belief_spots": rng.normal(size=7),
        "belief_actp": rng.normal(size=7),
    }


def turned(raw: dict, phi: float) -> dict:
    """The same scene rotated by phi about the table's origin."""
    out = dict(raw)
    out["ee_xy"] = rotate(raw["ee_xy"], phi)
    for k in ("obj_true", "obj_vision"):
        out[k] = np.array([*rotate(raw[k][:2], phi), raw[k][2] + phi])
    out["prev_action"] = rotate(raw["prev_action"], phi)
    return out


def test_features_have_the_documented_sizes_and_are_rotation_invariant_in_the_object_frame():
    raw = raw_state(np.random.default_rng(0))
    for rung, blocks in RUNGS.items():
        if any(b.startswith("belief:svg") for b in blocks):
            continue
        f = build_features(raw, blocks, "object")
        dims = sum(BLOCK_DIMS.get(b, 7) for b in blocks)
        assert f.shape == (dims,), rung
    blocks = ("rel_true", "rel_vision", "prev_action")  # the geometric blocks
    f0 = build_features(raw, blocks, "object")
    f1 = build_features(turned(raw, 0.7), blocks, "object")
    np.testing.assert_allclose(f0, f1, atol=1e-6)
    # In the world frame the same scene turned reads differently.
    assert not np.allclose(build_features(raw, blocks, "world"),
                           build_features(turned(raw, 0.7), blocks, "world"))  # fmt: skip
    with pytest.raises(ValueError, match="unknown feature block 'nope'"):
        build_features(raw, ("nope",), "object")
    with pytest.raises(ValueError, match="needs raw\\['belief_svg'\\]"):
        build_features(raw, ("belief:svg",), "object")


def zero_head(tmp_path, blocks=("rel_true", "prev_action", "frame"), offset=(0.0, 0.0, 0.0)):
    """A head whose output is a constant increment ``offset`` per step (decoder zeroed)."""
    names = tuple(f"{b}[{i}]" for b in blocks for i in range(BLOCK_DIMS[b]))
    model = PoseDynamics(cfg(feature_names=names, horizon=5, blocks=blocks, members=2))
    with torch.no_grad():
        for m in model.members:
            last = m.decoder[-1]
            last.weight.zero_()
            last.bias.copy_(torch.tensor(offset).repeat(5))
    return save_dynamics(tmp_path / "zero", model, {"rung": "test"})


def test_predictor_adds_the_change_to_the_anchor_in_the_objects_frame(vi_env, tmp_path):
    head = zero_head(tmp_path, offset=(0.01, 0.0, 0.02))  # 1 cm along the box's x per step
    pred = DynamicsPredictor(head)
    task = sample_task(vi_env, "turn", 7, friction_patch="center")
    obs, info = vi_env.reset(seed=7, options=dict(task.options))
    pred.reset(vi_env, obs, info)
    out = pred.rollout(torch.zeros(3, 5, 2))
    pose = np.asarray(info["object_pose"])
    assert out["object_pose"].shape == (3, 5, 3) and out["ee_xy"].shape == (3, 5, 2)
    steps = np.arange(1, 6)[:, None]
    expect_xy = pose[:2] + 0.01 * steps * np.array([np.cos(pose[2]), np.sin(pose[2])])
    np.testing.assert_allclose(out["object_pose"][0, :, :2].numpy(), expect_xy, atol=1e-6)
    yaw = np.arctan2(np.sin(pose[2] + 0.02 * steps[:, 0]), np.cos(pose[2] + 0.02 * steps[:, 0]))
    np.testing.assert_allclose(out["object_pose"][0, :, 2].numpy(), yaw, atol=1e-6)
    assert float(out["pose_std"].abs().max()) == 0.0  # identical members agree
    # Its own current-pose estimate: one step ahead with the fingertip held still.
    np.testing.assert_allclose(pred.current_pose()[:2], expect_xy[0], atol=1e-6)
    np.testing.assert_allclose(pred.current_pose()[2], yaw[0], atol=1e-6)
    with pytest.raises(ValueError, match="predicts exactly 5 steps"):
        pred.rollout(torch.zeros(3, 4, 2))


@pytest.fixture(scope="module")
def branch_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("branches") / "d"
    argv = ["--out", str(out), "--episodes", "2", "--max-steps", "6", "--every", "2",
            "--branches", "32", "--directions", "12", "--horizon", "5", "--beliefs",
            "--workers", "1"]  # fmt: skip
    assert dynamics_data.main(argv) == 0
    return out, argv


def test_branch_data_files_resume_and_refuse_other_settings(branch_data, capsys):
    out, argv = branch_data
    with np.load(out / "episode-00000.npz") as d:
        assert d["actions"].shape == (3, 32, 5, 2)  # steps 0, 2, 4 of 6
        assert d["outcome"].shape == (3, 32, 5, 3) and d["contact"].shape == (3, 32, 5)
        assert d["taxels"].shape == (3, 4, 4, 3) and d["goal"].shape == (3,)
        np.testing.assert_array_equal(d["step"], [0, 2, 4])
        # The first 24 branches are the straight pushes (2 speeds x 12 directions), held.
        assert np.allclose(np.linalg.norm(d["actions"][:, :12], axis=-1), 0.5, atol=1e-6)
        assert np.allclose(d["actions"][:, :24, 0], d["actions"][:, :24, -1])
    capsys.readouterr()
    assert dynamics_data.main(argv) == 0  # a rerun skips what is there
    assert "0 of 2 episodes to collect" in capsys.readouterr().out
    assert dynamics_data.main([*argv[:-2], "--noise", "0.1", "--workers", "1"]) == 2
    assert "collected with other settings" in capsys.readouterr().err
    assert dynamics_data.main(["--out", str(out), "--seed", "0"]) == 2
    assert dynamics_data.main(["--out", str(out), "--patches", "corner_fl"]) == 2
    # Another episode end is another collection; the default keeps older manifests' keys.
    assert dynamics_data.main([*argv[:-2], "--success-rule", "final", "--workers", "1"]) == 2
    assert "collected with other settings" in capsys.readouterr().err
    cfg = dynamics_data.DynamicsDataConfig(out=out, success_rule="final")
    assert cfg.manifest()["success_rule"] == "final"
    assert "success_rule" not in dynamics_data.DynamicsDataConfig(out=out).manifest()


def test_train_script_writes_loadable_heads_that_run_as_a_benchmark_arm(branch_data, tmp_path,
                                                                        vi_env):  # fmt: skip
    out, _ = branch_data
    res = train_dynamics.run(train_dynamics.TrainDynamicsConfig(
        data=[out], rungs=["true", "vision"], out=tmp_path / "heads", horizon=5, members=2,
        hidden=16, epochs=2, threads=1, val_fraction=0.34, json=tmp_path / "r.json",
    ))  # fmt: skip
    assert [r["rung"] for r in res["rows"]] == ["true", "vision"]
    assert json.loads((tmp_path / "r.json").read_text())["rows"][1]["rung"] == "vision"
    head, meta = load_dynamics(tmp_path / "heads" / "true")
    assert meta["extra"]["rung"] == "true" and len(meta["extra"]["data"]) == 2
    assert head.config.blocks == RUNGS["true"] and head.config.horizon == 5
    with np.load(tmp_path / "heads" / "true" / "reproduce.npz") as r:
        assert r["features"].shape[0] == len(r["states"]) >= 1
        again = head.predict(torch.from_numpy(r["features"][0]), torch.from_numpy(r["actions"][0]))
        np.testing.assert_array_equal(again[0].numpy(), r["predicted"][0])
    spec = f"head:{tmp_path / 'heads' / 'vision'}"
    assert check_predictor(spec) == spec and label(spec) == "head:heads/vision"
    bench = BenchConfig(predictor=[spec], workers=1)
    ctrl = make_controller(spec, bench, seed=0)
    assert ctrl.planner.config.horizon == 5  # the head's horizon, not --horizon
    assert ctrl.planner.config.action_repeat == 2  # a head's default macro actions
    assert make_controller("oracle", bench, seed=0).planner.config.action_repeat == 1
    task = sample_task(vi_env, "turn", 3, friction_patch="center")
    log = run_episode(vi_env, ctrl, seed=3, options=dict(task.options), max_steps=3)
    assert len(log.steps) == 3 and np.isfinite(log.steps[0]["cost"])
    with pytest.raises(ValueError, match=r"no config\.json"):
        check_predictor(f"head:{tmp_path}")


def test_a_head_without_its_world_models_identity_is_refused(tmp_path):
    names = tuple(f"belief:spots[{i}]" for i in range(3))
    model = PoseDynamics(cfg(feature_names=names, blocks=("belief:spots",), members=2))
    d = save_dynamics(tmp_path / "old", model, {"world_models": {"spots": "checkpoints/spots"}})
    with pytest.raises(ValueError, match=r"has no checkpoint_id .* retrain the head"):
        DynamicsPredictor(d)
    d = save_dynamics(tmp_path / "none", model, {})
    with pytest.raises(ValueError, match="no world model recorded for 'spots'"):
        DynamicsPredictor(d)


class _CountingWorldModel:
    """Stands in for a WorldModelPredictor: counts the frames it is fed."""

    def __init__(self):
        self.fed = 0
        self.frames: list[str] = []
        self.model = type("M", (), {"state": {"h": torch.zeros(1, 4)}})()

    def reset(self, env, obs, info):
        self.fed = 1

    def observe(self, obs, info, frame="observed"):
        self.fed += 1
        self.frames.append(frame)


def test_carry_moves_the_vision_pose_by_the_heads_own_step_under_occlusion(tmp_path):
    env = TactilePushEnv("visually_identical", occlusion="after_contact")
    blocks = ("rel_vision", "prev_action", "frame")
    head = zero_head(tmp_path, blocks=blocks, offset=(0.01, 0.0, 0.0))  # 1 cm / step
    opts = {"object_pose": (0.0, 0.0, 0.0), "ee_start": (-0.075, 0.02), "friction_patch": "none"}
    push = np.array([0.8, 0.0], np.float32)
    poses = {}
    for carry in (True, False):
        pred = DynamicsPredictor(head, carry=carry)
        obs, info = env.reset(seed=0, options=opts)
        pred.reset(env, obs, info)
        wm = _CountingWorldModel()
        pred.tracker.world_models = {"fake": wm}  # counts what a belief would be fed
        pred.tracker.unseen = "hold" if carry else "filter"
        seen, hidden, row = None, 0, []
        for _ in range(14):
            obs, _, _, _, info = env.step(push)
            pred.observe(obs, info)
            raw = pred.tracker.raw()
            if info["occluded"]:
                hidden += 1
            else:
                seen = raw["obj_vision"].copy()
            row.append((raw["obj_vision"].copy(), raw["vision_stale"]))
        assert hidden >= 4
        poses[carry] = (seen, row, hidden, wm.fed)
    seen, row, hidden, fed = poses[True]
    # Carried: every hidden step adds the head's 1 cm along the box's x (yaw 0: world +x),
    # and the features read it as a seen pose.
    xs = [p[0] for p, _ in row[-hidden:]]
    np.testing.assert_allclose(np.diff([seen[0], *xs]), 0.01, atol=1e-6)
    assert all(stale == 0 for _, stale in row)
    assert fed == 14 - hidden  # beliefs held on the hidden frames (reset's frame not counted)
    seen, row, hidden, fed = poses[False]
    assert all(np.array_equal(p, seen) for p, _ in row[-hidden:])  # the stale marker pose
    assert [s for _, s in row[-hidden:]] == list(range(1, hidden + 1))
    assert fed == 14
    env.close()


@pytest.mark.parametrize("unseen", ["filter", "hold", "predict"])
def test_unseen_frames_reach_the_world_models_as_configured(tmp_path, unseen):
    """filter: every frame observed; hold: occluded frames not fed; predict: fed as
    'predicted' (the model's own frame in place of the occluder's)."""
    env = TactilePushEnv("visually_identical", occlusion="after_contact")
    head = zero_head(tmp_path, blocks=("rel_vision", "prev_action", "frame"))
    opts = {"object_pose": (0.0, 0.0, 0.0), "ee_start": (-0.075, 0.02), "friction_patch": "none"}
    pred = DynamicsPredictor(head, unseen=unseen)
    obs, info = env.reset(seed=0, options=opts)
    pred.reset(env, obs, info)
    wm = _CountingWorldModel()
    pred.tracker.world_models = {"fake": wm}
    hidden = []
    for _ in range(14):
        obs, _, _, _, info = env.step(np.array([0.8, 0.0], np.float32))
        pred.observe(obs, info)
        hidden.append(bool(info["occluded"]))
    assert sum(hidden) >= 4
    expected = {
        "filter": ["observed"] * 14,
        "hold": ["observed"] * (14 - sum(hidden)),
        "predict": ["predicted" if h else "observed" for h in hidden],
    }[unseen]
    assert wm.frames == expected
    with pytest.raises(ValueError, match="unseen='x'; allowed: \\('filter', 'hold', 'predict'\\)"):
        DynamicsPredictor(head, unseen="x")


def test_branch_data_names_its_world_models_and_heads_refuse_mixed_ones(tmp_path, capsys):
    """dynamics_data.py records the checkpoint behind each belief in its manifest (a resume
    with another is refused); train_dynamics.py records those, falls back to the shipped
    checkpoint for folders without the record, and refuses folders of two checkpoints."""
    shipped = read_meta(REPO / "checkpoints" / "spots")["checkpoint_id"]
    got = dynamics_data.belief_models([str(REPO / "checkpoints" / "spots")])
    assert got == {"spots": {"checkpoint": str(REPO / "checkpoints" / "spots"),
                             "checkpoint_id": shipped}}  # fmt: skip
    with pytest.raises(UsageError, match="two world models named 'spots'"):
        dynamics_data.belief_models(["spots", str(REPO / "checkpoints" / "spots")])
    old, new, other = tmp_path / "old", tmp_path / "new", tmp_path / "other"
    for folder, wms in (
        (old, None),
        (new, got),
        (other, {"spots": {"checkpoint": "x/spots", "checkpoint_id": "abc"}}),
    ):
        folder.mkdir()
        doc = {"config": {}} if wms is None else {"config": {}, "world_models": wms}
        (folder / "manifest.json").write_text(json.dumps(doc))
    assert train_dynamics.belief_checkpoints([old], ["spots"])["spots"]["checkpoint_id"] == shipped
    assert train_dynamics.belief_checkpoints([old, new], ["spots"]) == {"spots": {
        "checkpoint": "spots", "checkpoint_id": shipped}}  # fmt: skip
    assert train_dynamics.belief_checkpoints([other], ["spots"])["spots"]["checkpoint"] == "x/spots"
    with pytest.raises(UsageError, match=r"beliefs came from x/spots \(id abc\)"):
        train_dynamics.belief_checkpoints([new, other], ["spots"])
    with pytest.raises(UsageError, match="records no belief of 'svg'"):
        train_dynamics.belief_checkpoints([new], ["svg"])
    # a collection resumed with a retrained world model under the same name is refused
    out = tmp_path / "d"
    argv = ["--out", str(out), "--episodes", "1", "--max-steps", "2", "--branches", "32",
            "--directions", "12", "--horizon", "2", "--beliefs", "--workers", "1"]  # fmt: skip
    assert dynamics_data.main(argv) == 0
    doc = json.loads((out / "manifest.json").read_text())
    assert doc["world_models"] == {}
    doc["world_models"] = {"spots": {"checkpoint": "spots", "checkpoint_id": "old"}}
    (out / "manifest.json").write_text(json.dumps(doc))
    capsys.readouterr()
    assert dynamics_data.main(argv) == 2
    assert "beliefs came from other world-model checkpoints" in capsys.readouterr().err


def test_a_head_driver_takes_its_unseen_frames_setting(tmp_path):
    """--driver-unseen-frames reaches the driver's benchmark config and the manifest (left out
    at the default and for the heuristic, so older folders still resume)."""
    cfg = dynamics_data.DynamicsDataConfig(out=tmp_path, driver="spots",
                                           driver_unseen_frames="filter")  # fmt: skip
    assert dynamics_data._bench(cfg).unseen_frames == "filter"
    assert cfg.manifest()["driver_unseen_frames"] == "filter"
    assert "driver_unseen_frames" not in dynamics_data.DynamicsDataConfig(
        out=tmp_path, driver="spots").manifest()  # fmt: skip
    assert "driver_unseen_frames" not in dynamics_data.DynamicsDataConfig(out=tmp_path).manifest()


def random_head(tmp_path, members: int, blocks=("rel_vision", "prev_action", "frame")) -> Path:
    """An untrained head (seeded random weights, scaled up so its output depends visibly on
    the state and the actions)."""
    torch.manual_seed(3)
    names = tuple(f"{b}[{i}]" for b in blocks for i in range(BLOCK_DIMS[b]))
    model = PoseDynamics(cfg(feature_names=names, horizon=5, blocks=blocks, members=members))
    model.target_scale.fill_(0.004)
    model.feature_std.fill_(0.01)  # a cm of relative pose moves the output visibly
    return save_dynamics(tmp_path / f"random{members}", model, {"rung": "test"})


def test_chained_rollout_restarts_each_chunk_from_its_own_prediction(vi_env, tmp_path):
    task = sample_task(vi_env, "turn", 3, friction_patch="center")
    obs, info = vi_env.reset(seed=3, options=dict(task.options))
    rng = np.random.default_rng(0)
    cand = rng.uniform(-1, 1, (4, 12, 2))  # 2 chunks of 5 and a padded third
    pred = DynamicsPredictor(random_head(tmp_path, members=1), chain=True)
    pred.reset(vi_env, obs, info)
    out = pred.rollout(torch.as_tensor(cand, dtype=torch.float32))
    assert out["object_pose"].shape == (4, 12, 3) and out["pose_std"].shape == (4, 12, 3)
    chained = out["object_pose"].double().numpy()
    # An independent chain by hand: _predict from the current state, then from a state built
    # on each candidate's predicted pose, commanded fingertip and last action.
    raw = pred.tracker.raw()
    first, _ = pred._predict(raw, torch.as_tensor(cand[:, :5]))
    np.testing.assert_allclose(chained[:, :5], first, atol=1e-5)
    ee = pred.ee_xy(torch.as_tensor(cand)).double().numpy()
    for j in range(4):
        state = {**raw, "obj_vision": first[j, -1], "vision_stale": 0.0, "ee_xy": ee[j, 4],
                 "prev_action": cand[j, 4]}  # fmt: skip
        second, _ = pred._predict(state, torch.as_tensor(cand[j : j + 1, 5:10]))
        np.testing.assert_allclose(chained[j, 5:10], second[0], atol=1e-5)
    # Chaining matters: the second chunk differs from predicting it from the current state.
    from_now, _ = pred._predict(raw, torch.as_tensor(cand[:, 5:10]))
    assert np.abs(chained[:, 5:10] - (from_now - raw["obj_vision"] + first[:, -1:])).max() > 1e-4
    # A partial chunk is padded with still actions (the head reads its whole chunk at once):
    # a 7-step rollout is the 12-step one of the same candidates held still after step 7.
    short = pred.rollout(torch.as_tensor(cand[:, :7], dtype=torch.float32))["object_pose"]
    still = cand.copy()
    still[:, 7:] = 0.0
    padded = pred.rollout(torch.as_tensor(still, dtype=torch.float32))["object_pose"]
    np.testing.assert_allclose(short.numpy(), padded[:, :7].numpy(), atol=1e-6)
    # Without chain=True another length is refused as before.
    plain = DynamicsPredictor(random_head(tmp_path, members=1))
    plain.reset(vi_env, obs, info)
    with pytest.raises(ValueError, match="predicts exactly 5 steps"):
        plain.rollout(torch.as_tensor(cand, dtype=torch.float32))


def test_chained_ensemble_chains_each_member_and_matches_rollout_at_the_horizon(vi_env, tmp_path):
    task = sample_task(vi_env, "turn", 4, friction_patch="center")
    obs, info = vi_env.reset(seed=4, options=dict(task.options))
    cand = np.random.default_rng(1).uniform(-1, 1, (3, 10, 2))
    pred = DynamicsPredictor(random_head(tmp_path, members=3), chain=True)
    pred.reset(vi_env, obs, info)
    at_t = pred.rollout(torch.as_tensor(cand[:, :5], dtype=torch.float32))  # the plain path
    mean, std = pred.rollout_chained(cand[:, :5])
    np.testing.assert_allclose(mean, at_t["object_pose"].numpy(), atol=1e-5)
    np.testing.assert_allclose(std, at_t["pose_std"].numpy(), atol=1e-6)
    mean, std = pred.rollout_chained(cand)
    # Member by member: the mean of three single-member chains with the same weights.
    members = []
    for i in range(3):
        solo = DynamicsPredictor(random_head(tmp_path, members=3), chain=True)
        solo.head.members = torch.nn.ModuleList([solo.head.members[i]])
        solo.reset(vi_env, obs, info)
        members.append(solo.rollout_chained(cand)[0])
    stack = np.stack(members)
    np.testing.assert_allclose(mean[..., :2], stack[..., :2].mean(0), atol=1e-5)
    th = float(pred.tracker.raw()["obj_vision"][2])  # the std is in the box's frame
    np.testing.assert_allclose(std[..., :2], rotate(stack[..., :2], -th).std(0), atol=1e-5)
    assert float(std[:, 5:, :2].max()) > 1e-5  # the members disagree


def test_a_continuation_head_predicts_the_later_chunks(vi_env, tmp_path):
    task = sample_task(vi_env, "turn", 5, friction_patch="center")
    obs, info = vi_env.reset(seed=5, options=dict(task.options))
    cand = np.random.default_rng(2).uniform(-1, 1, (3, 10, 2))
    own = random_head(tmp_path / "own", 1, blocks=("rel_vision", "taxels", "prev_action", "frame"))
    cont = random_head(tmp_path / "cont", 1)  # another feature set: other weights
    pred = DynamicsPredictor(own, chain=True, continuation=cont)
    pred.reset(vi_env, obs, info)
    out = pred.rollout_chained(cand)[0]
    raw = pred.tracker.raw()
    first, _ = pred._predict(raw, torch.as_tensor(cand[:, :5]))
    np.testing.assert_allclose(out[:, :5], first, atol=1e-5)  # the head's own first chunk
    ee = pred.ee_xy(torch.as_tensor(cand)).double().numpy()
    by_cont = DynamicsPredictor(cont)
    by_cont.reset(vi_env, obs, info)
    for j in range(3):
        state = {**raw, "obj_vision": first[j, -1], "vision_stale": 0.0, "ee_xy": ee[j, 4],
                 "prev_action": cand[j, 4]}  # fmt: skip
        second, _ = by_cont._predict(state, torch.as_tensor(cand[j : j + 1, 5:]))
        np.testing.assert_allclose(out[j, 5:], second[0], atol=1e-5)
    without = DynamicsPredictor(own, chain=True)
    without.reset(vi_env, obs, info)
    assert np.abs(without.rollout_chained(cand)[0][:, 5:] - out[:, 5:]).max() > 1e-4
    # A continuation that reads a belief, or has another horizon or member count, is refused.
    with pytest.raises(ValueError, match="it must match the head's"):
        DynamicsPredictor(own, continuation=random_head(tmp_path / "three", 3))
    names = tuple(f"belief:svg[{i}]" for i in range(4))
    with_belief = PoseDynamics(cfg(feature_names=names, horizon=5, blocks=("belief:svg",),
                                   members=1))  # fmt: skip
    path = save_dynamics(tmp_path / "belief", with_belief, {"rung": "test"})
    with pytest.raises(ValueError, match="a continuation reads no world model's belief"):
        DynamicsPredictor(own, continuation=path)


def test_chained_chunks_can_read_the_training_mean_for_what_no_head_predicts(vi_env, tmp_path):
    task = sample_task(vi_env, "turn", 6, friction_patch="center")
    obs, info = vi_env.reset(seed=6, options=dict(task.options))
    cand = np.random.default_rng(3).uniform(-1, 1, (2, 10, 2))
    blocks = ("rel_vision", "taxels", "prev_action", "frame")
    head = random_head(tmp_path, 1, blocks=blocks)
    pred = DynamicsPredictor(head, chain=True, chain_unpredicted="mean")
    pred.reset(vi_env, obs, info)
    with torch.no_grad():
        pred.head.feature_mean[5:53] = torch.linspace(-0.5, 0.5, 48)  # taxels' mean, N
    out = pred.rollout_chained(cand)[0]
    raw = pred.tracker.raw()
    first, _ = pred._predict(raw, torch.as_tensor(cand[:, :5]))
    ee = pred.ee_xy(torch.as_tensor(cand)).double().numpy()
    mean_taxels = np.linspace(-0.5, 0.5, 48).reshape(4, 4, 3)
    for j in range(2):
        state = {**raw, "obj_vision": first[j, -1], "vision_stale": 0.0, "ee_xy": ee[j, 4],
                 "prev_action": cand[j, 4], "taxels": mean_taxels}  # fmt: skip
        second, _ = pred._predict(state, torch.as_tensor(cand[j : j + 1, 5:]))
        np.testing.assert_allclose(out[j, 5:], second[0], atol=1e-5)
    with pytest.raises(ValueError, match="chain_unpredicted='zero'; allowed"):
        DynamicsPredictor(head, chain_unpredicted="zero")
