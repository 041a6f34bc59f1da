"""Counterfactual branches (issue 10): other action sequences rolled out from a trial's
simulator state, stored with the trial, loaded as batches and trained on (branch losses)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch
from test_belief import TINY, control_batch

import worldmodel as wm
from envs.collect import (
    BranchProtocol,
    CollectSpec,
    PushProtocol,
    branch_actions,
    collect_split,
    main,
    make_episode,
)
from worldmodel.data import DataFormatError, EpisodeReader, EpisodeWriter, PushDataset

FRAMES = 14
BR = BranchProtocol(n=3, horizon=4, starts=(1, 4, 7))


def spec(kind: str = "straight", branches: BranchProtocol = BR, split: str = "train"):
    return CollectSpec(
        "visually_identical", split, 0, PushProtocol(frames=FRAMES), kind, branches=branches
    )


# --- collection --------------------------------------------------------------------------


def test_branches_leave_the_trial_unchanged_and_the_trials_own_actions_reproduce_it():
    plain, _ = make_episode(spec(branches=BranchProtocol()), 0)
    arrays, _ = make_episode(spec(), 0)
    assert not any(k.startswith("branch_") for k in plain)
    for k, v in plain.items():
        np.testing.assert_array_equal(arrays[k], v, err_msg=k)
    assert arrays["branch_start"].tolist() == [1, 4, 7]
    assert arrays["branch_action"].shape == (3, 3, 4, 2)
    assert arrays["branch_tactile"].shape == (3, 3, 4, 4, 4, 3)
    assert arrays["branch_object_pose"].shape == (3, 3, 4, 3)
    # the branches are the trial's actions plus noise: they differ, and so do their outcomes
    m = 1
    own = arrays["action"][4:8]
    assert np.abs(arrays["branch_action"][m] - own).max() > 0.05
    # zero noise: every branch is the trial's own continuation, bit for bit (the rollout is
    # the simulator itself, started from the trial's state at the branch point)
    same, _ = make_episode(spec(branches=BranchProtocol(n=2, horizon=4, starts=(1, 4, 7),
                                                        noise=(0.0, 0.0))), 0)  # fmt: skip
    for m, b in enumerate(same["branch_start"]):
        for k in range(2):
            np.testing.assert_array_equal(same["branch_action"][m, k], same["action"][b : b + 4])
            np.testing.assert_array_equal(
                same["branch_object_pose"][m, k], same["object_pose"][b + 1 : b + 5, 0]
            )
            np.testing.assert_array_equal(
                same["branch_tactile"][m, k], same["tactile"][b + 1 : b + 5]
            )
            np.testing.assert_array_equal(
                same["branch_ee_pose"][m, k], same["ee_pose"][b + 1 : b + 5]
            )
            np.testing.assert_array_equal(
                same["branch_contact"][m, k], same["contact"][b + 1 : b + 5]
            )


def test_branch_noise_statistics_and_hold():
    rng = np.random.default_rng(0)
    base = np.zeros((12, 2), np.float32)
    cfg = BranchProtocol(n=400, horizon=12, noise=(0.2, 0.2), hold=(3, 3))
    acts = branch_actions(rng, base, cfg)
    assert acts.shape == (400, 12, 2) and acts.dtype == np.float32
    # each draw is held for 3 steps, then a new one
    np.testing.assert_array_equal(acts[:, 0], acts[:, 2])
    assert np.all(acts[:, 2] != acts[:, 3])
    assert float(acts.std()) == pytest.approx(0.2, rel=0.05)
    big = branch_actions(rng, base + 0.9, BranchProtocol(n=50, horizon=12, noise=(2.0, 2.0)))
    assert big.max() == 1.0 and big.min() == -1.0  # clipped to the action box


def test_mirrored_members_share_their_branch_actions():
    a, attrs_a = make_episode(spec("mirrored"), 0)
    b, attrs_b = make_episode(spec("mirrored"), 1)
    assert attrs_a["group"] == attrs_b["group"] == 0
    assert attrs_a["friction_patch"] != attrs_b["friction_patch"]
    np.testing.assert_array_equal(a["branch_action"], b["branch_action"])
    c, _ = make_episode(spec("mirrored"), 2)  # another group, other branches
    assert not np.array_equal(a["branch_action"], c["branch_action"])


def test_branch_protocol_errors_name_the_value():
    with pytest.raises(ValueError, match=r"branches must be an integer >= 0, got -1"):
        BranchProtocol(n=-1)
    with pytest.raises(ValueError, match=r"distinct increasing integers >= 0, got \[3, 1\]"):
        BranchProtocol(n=2, starts=(3, 1))
    with pytest.raises(ValueError, match=r"branch noise must satisfy 0 <= low <= high <= 2"):
        BranchProtocol(n=2, noise=(0.5, 0.1))
    with pytest.raises(ValueError, match=r"need trials of more than 17 frames, got 14"):
        spec(branches=BranchProtocol(n=2, horizon=10, starts=(7,)))


def test_cli_collects_branches_and_refuses_bad_values(tmp_path, capsys):
    argv = ["--split", "train", "--episodes", "2", "--frames", str(FRAMES), "--out",
            str(tmp_path), "--branches", "2", "--branch-horizon", "4", "--branch-starts", "2",
            "6", "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    with EpisodeReader(tmp_path / "visually_identical" / "train" / "train-00000.h5") as r:
        conf = r.attrs["collection"]["branches"]
        assert conf == {"n": 2, "horizon": 4, "starts": [2, 6], "noise": [0.1, 0.8], "hold": [1, 3]}
        assert r.read(r.names[0], ["branch_start"])["branch_start"].tolist() == [2, 6]
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["--branches", "2", "--branch-starts", "30", "--out", str(tmp_path)])
    assert e.value.code == 2
    assert "need trials of more than 40 frames, got 40" in capsys.readouterr().err


# --- storage -----------------------------------------------------------------------------


def _arrays(T=12, M=2, N=3, H=4):
    rng = np.random.default_rng(0)
    a = {
        "image": rng.integers(0, 255, (T, 64, 64, 3), dtype=np.uint8),
        "tactile": rng.random((T, 4, 4, 3), dtype=np.float32),
        "joint_pos": rng.random((T, 7)),
        "ee_pose": rng.random((T, 7)),
        "action": rng.random((T, 2), dtype=np.float32),
        "object_pose": rng.random((T, 1, 3)),
        "contact": rng.random(T) > 0.5,
        "slip": np.zeros(T, bool),
        "branch_start": np.array([1, 5][:M], np.int64),
        "branch_action": rng.random((M, N, H, 2), dtype=np.float32),
        "branch_ee_pose": rng.random((M, N, H, 7)),
        "branch_object_pose": rng.random((M, N, H, 3)),
        "branch_tactile": rng.random((M, N, H, 4, 4, 3), dtype=np.float32),
        "branch_contact": rng.random((M, N, H)) > 0.5,
    }
    return a


def test_branch_arrays_round_trip_and_bad_layouts_are_refused(tmp_path):
    a = _arrays()
    with EpisodeWriter(tmp_path / "x.h5", scenario="visually_identical", split="train") as w:
        w.write(a, index=0)
    with EpisodeReader(tmp_path / "x.h5") as r:
        back = r.read(r.names[0])
    for k, v in a.items():
        np.testing.assert_array_equal(back[k], v, err_msg=k)
        assert back[k].dtype == v.dtype
    cases = [
        ({"branch_contact": None}, r"branch arrays incomplete: missing \['branch_contact'\]"),
        ({"branch_tactile": np.zeros((2, 3, 5, 4, 4, 3), np.float32)},
         r"'branch_tactile' has shape \(2, 3, 5, 4, 4, 3\), expected \(2, 3, 4, 4, 4, 3\)"),
        ({"branch_start": np.array([1, 8])},
         r"branch_start \[1, 8\] with H=4 steps must lie in \[0, 7\] for a 12-frame trial"),
        ({"branch_start": np.array([1])}, r"'branch_action' has shape \(2, 3, 4, 2\), "
         r"expected \(M=1, N, H, 2\)"),
    ]  # fmt: skip
    for i, (change, message) in enumerate(cases):
        bad = {**a, **change}
        bad = {k: v for k, v in bad.items() if v is not None}
        with EpisodeWriter(tmp_path / f"b{i}.h5", scenario="visually_identical", split="t") as w:
            with pytest.raises(DataFormatError, match=message):
                w.write(bad, index=0)


# --- dataset -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def branched(tmp_path_factory):
    root = tmp_path_factory.mktemp("branched")
    collect_split("visually_identical", "train", 4, root, protocol=PushProtocol(frames=FRAMES),
                  progress=False, kind="mixed", branches=BR, shard_size=2)  # fmt: skip
    return root / "visually_identical" / "train"


def test_dataset_items_carry_the_branches_normalised_like_the_trial(branched):
    ds = PushDataset(branched, context=2, horizon=10, ground_truth=True, whole_trials=True,
                     branches=True, val_fraction=0.25)  # fmt: skip
    item = ds[0]
    assert item["branch_start"].tolist() == [1, 4, 7]
    assert item["branch_pose"].shape == (3, 3, 4, 7)
    assert item["branch_tactile"].shape == (3, 3, 4, 48)
    assert item["branch_object_pose"].shape == (3, 3, 4, 3)
    raw = ds.episode(0)
    nz = ds.normalizer
    np.testing.assert_allclose(
        item["branch_pose"][1, 2].numpy(), nz.pose(raw["branch_ee_pose"][1, 2]), rtol=1e-6
    )
    np.testing.assert_allclose(
        item["branch_tactile"][2, 0].numpy(),
        nz.tactile(raw["branch_tactile"][2, 0], raw["tactile"][0]),
        rtol=1e-5, atol=1e-6,
    )  # fmt: skip
    assert ds.branch_config["n"] == 3
    batch = torch.utils.data.default_collate([ds[0], ds[1]])
    assert batch["branch_pose"].shape == (2, 3, 3, 4, 7)


def test_dataset_refuses_missing_or_mixed_branches(branched, tmp_path):
    with pytest.raises(ValueError, match=r"branches=True needs whole_trials=True and "
                       r"ground_truth=True"):  # fmt: skip
        PushDataset(branched, ground_truth=True, branches=True)
    short = PushProtocol(frames=FRAMES)
    collect_split("visually_identical", "test_seen", 2, tmp_path, protocol=short, progress=False)
    plain = tmp_path / "visually_identical" / "test_seen"
    with pytest.raises(DataFormatError, match=r"the file holds no branches \(collect with "
                       r"--branches N\)"):  # fmt: skip
        PushDataset([branched, plain], context=2, horizon=10, ground_truth=True,
                    whole_trials=True, branches=True)  # fmt: skip
    other = BranchProtocol(n=2, horizon=4, starts=(1, 4, 7))
    collect_split("visually_identical", "test_unseen", 2, tmp_path,
                  protocol=PushProtocol(frames=FRAMES), progress=False, branches=other)  # fmt: skip
    with pytest.raises(DataFormatError, match=r"branch configuration .* differs from"):
        PushDataset([branched, tmp_path / "visually_identical" / "test_unseen"], context=2,
                    horizon=10, ground_truth=True, whole_trials=True, branches=True)  # fmt: skip


# --- model -------------------------------------------------------------------------------


def branch_batch(B=2, T=8, M=2, N=4, H=3, seed=0):
    """test_belief's control batch plus branches at frames 0 and 2 (only 2 leaves the context
    of 2 frames in)."""
    g = torch.Generator().manual_seed(seed + 1)
    return {
        **control_batch(B, T, seed),
        "branch_start": torch.tensor([[0, 2]] * B),
        "branch_pose": torch.rand(B, M, N, H, 7, generator=g),
        "branch_tactile": torch.rand(B, M, N, H, 48, generator=g) * 2 - 1,
        "branch_object_pose": torch.rand(B, M, N, H, 3, generator=g) * 0.1
        + torch.tensor([0.0, 0.0, 3.1]),  # yaws near pi: the wrap is exercised
    }


def _wrap(x):
    return np.arctan2(np.sin(x), np.cos(x))


def test_branch_losses_equal_imagine_from_the_filtered_belief():
    """ACTP (deterministic): the branch terms are the planner's imagine() from the belief that
    has observed frames 0 .. branch start, against independently computed targets."""
    torch.manual_seed(0)
    m = wm.make_model("actp", "small", **TINY, objective="control", overshoot=3,
                      delta_readout=True, branch_weight=1.0, branch_contrast=1.0)  # fmt: skip
    m.eval()
    m.delta_readout_trained.fill_(True)
    batch = branch_batch()
    _, terms = m.loss_control(batch)
    assert terms["t0"] == 3.0
    pose_sq, contrast_sq, tac_sq = [], [], []  # ACTP's taxel loss: MSE
    for b in range(2):
        st = m.initial_state(1)
        for t in range(3):
            st = m.observe(st, {"tactile": batch["tactile"][b, t], "pose": batch["pose"][b, t]})
        pred = m.imagine(st, batch["branch_pose"][b, 1])  # (N, H, ...)
        p = pred["pose_change"].double().numpy()
        tgt = (
            batch["branch_object_pose"][b, 1].double().numpy()
            - batch["object_pose"][b, 2].double().numpy()
        )
        tgt[..., 2] = _wrap(tgt[..., 2])
        s = m.config.pose_scale
        err = np.concatenate([(p - tgt)[..., :2] / s, _wrap((p - tgt)[..., 2:])], -1)
        pose_sq.append(err**2)
        pc, tc = p - p.mean(0), tgt - tgt.mean(0)
        err = np.concatenate([(pc - tc)[..., :2] / s, _wrap((pc - tc)[..., 2:])], -1)
        contrast_sq.append(err**2)
        tac_sq.append((pred["tactile"].numpy() - batch["branch_tactile"][b, 1].numpy()) ** 2)
    assert terms["branch_pose"] == pytest.approx(np.mean(pose_sq), rel=1e-4)
    assert terms["branch_contrast"] == pytest.approx(np.mean(contrast_sq), rel=1e-4)
    assert terms["branch_tactile"] == pytest.approx(np.mean(tac_sq), rel=1e-4)


@pytest.mark.parametrize("name", ["svg", "spots"])
def test_branch_contrast_is_zero_for_identical_branches_and_trains_the_delta_head(name):
    torch.manual_seed(0)
    m = wm.make_model(name, "small", **TINY, objective="control", overshoot=3,
                      delta_readout=True, step_input=50.0, branch_contrast=1.0).train()  # fmt: skip
    batch = branch_batch()
    same = {**batch}
    for k in ("branch_pose", "branch_tactile", "branch_object_pose"):
        same[k] = batch[k][:, :, :1].expand_as(batch[k]).clone()
    torch.manual_seed(1)
    _, terms = m.loss_control(same)
    assert terms["branch_contrast"] < 1e-12  # common random numbers: identical predictions
    m.zero_grad()
    torch.manual_seed(1)
    _, terms = m.loss_control(batch)
    assert terms["branch_contrast"] > 0
    # the contrast alone reaches the pose-change head (branch_weight = 0)
    m2 = wm.make_model(name, "small", **TINY, objective="control", overshoot=3,
                       delta_readout=True, step_input=50.0, branch_contrast=1.0,
                       delta_weight=0.0).train()  # fmt: skip
    m2.load_state_dict(m.state_dict())
    m2.zero_grad()
    torch.manual_seed(1)
    loss2, _ = m2.loss_control(batch)
    loss2.backward()
    assert m2.delta_head.net[0].weight.grad.abs().sum() > 0


def test_branch_switches_are_validated_and_need_branch_data():
    with pytest.raises(
        ValueError,
        match=r"branch_weight / branch_contrast > 0 need "
        r"delta_readout=True and objective='control'; got delta_readout=False",
    ):
        wm.model_config("spots", objective="control", branch_weight=1.0)  # fmt: skip
    with pytest.raises(ValueError, match=r"branch_contrast=-1.0; must be >= 0"):
        wm.model_config("spots", branch_contrast=-1.0)
    m = wm.make_model("spots", "small", **TINY, objective="control", overshoot=3,
                      delta_readout=True, branch_weight=1.0)  # fmt: skip
    batch = {k: v for k, v in branch_batch().items() if not k.startswith("branch_")}
    with pytest.raises(ValueError, match=r"need branch_pose, branch_tactile"):
        m.loss_control(batch)
    batch = branch_batch()
    batch["branch_start"] = torch.tensor([[0, 6]] * 2)
    with pytest.raises(ValueError, match=r"no branch start \[0, 6\] leaves the context"):
        m.loss_control(batch)


def test_training_cli_reads_the_branches(branched, tmp_path, capsys):
    from worldmodel.train import main as train_main

    out = tmp_path / "run"
    argv = ["--model", "actp", "--preset", "small", "--data", str(branched), "--out", str(out),
            "--objective", "control", "--pose-targets", "ground-truth", "--set",
            "delta_readout=true", "--set", "overshoot=4", "--set", "branch_contrast=100",
            "--window", "12", "--batch-size", "2", "--epochs", "1", "--val-fraction", "0.25",
            "--threads", "1", "--no-progress"]  # fmt: skip
    assert train_main(argv) == 0
    hist = json.loads((out / "history.json").read_text())
    assert "branch_contrast" in hist["step_terms"][-1]
    capsys.readouterr()
    i = argv.index("ground-truth")
    code = train_main([*argv[:i], "none", *argv[i + 1 :], "--out", str(tmp_path / "r2")])
    assert code == 2
    assert "branch losses (branch_weight / branch_contrast) need --pose-targets ground-truth" in (
        capsys.readouterr().err
    )
    with h5py.File(next(branched.glob("*.h5"))) as f:
        assert "branches" in json.loads(f.attrs["collection"])
