"""Losses that ask the belief for what only the trial itself reveals (issue 10): the
mirrored-pair loss (both members of a mirrored group, the same push under mirrored hidden
patches, in one batch; the loss on the difference of their predicted pose changes) and the
patch head (the hidden patch's grid cell regressed from the belief)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_belief import TINY, control_batch
from test_branches import BR, FRAMES, _wrap, branch_batch

import worldmodel as wm
from envs.collect import PushProtocol, collect_split
from worldmodel.data import PushDataset
from worldmodel.data.dataset import patch_cell
from worldmodel.train import GlobalBatchSampler, pair_units


def test_pair_units_keep_pairs_and_pack_the_rest_two_by_two():
    groups = np.array([-1, 0, 3, 0, -1, -1, 3, 5, -1])
    # group 5 has one member here (its partner is in the other split): a single
    assert pair_units(groups) == [[1, 3], [2, 6], [0, 4], [5, 7], [8]]
    assert pair_units(np.array([0, 0, 0])) == [[0, 1], [2]]  # a group of three: singles


def test_sampler_puts_both_members_in_one_rank_batch_and_repeats_under_its_seed():
    rng = np.random.default_rng(0)
    groups = np.full(40, -1)
    members = rng.permutation(40)[:24].reshape(12, 2)
    for g, (i, j) in enumerate(members):
        groups[i] = groups[j] = g
    for rank in (0, 1):
        s = GlobalBatchSampler(40, 8, rank, 2, seed=3, epoch=1, start=0, groups=groups)
        batches = list(s)
        assert len(batches) == 5 and all(len(b) == 4 for b in batches)
        assert batches == list(GlobalBatchSampler(40, 8, rank, 2, 3, 1, 0, groups=groups))
        for b in batches:
            for i in b:
                if groups[i] >= 0:
                    partner = set(np.flatnonzero(groups == groups[i]).tolist()) - {i}
                    assert partner <= set(b), (b, i)
    a = [i for b in GlobalBatchSampler(40, 8, 0, 1, 3, 1, 0, groups=groups) for i in b]
    assert sorted(a) == list(range(40))  # every item once per epoch
    other = [i for b in GlobalBatchSampler(40, 8, 0, 1, 3, 2, 0, groups=groups) for i in b]
    assert other != a  # another epoch, another order
    # resuming at batch 2 gives the same remaining batches
    full = list(GlobalBatchSampler(40, 8, 0, 1, 3, 1, 0, groups=groups))
    assert list(GlobalBatchSampler(40, 8, 0, 1, 3, 1, 2, groups=groups)) == full[2:]
    # without groups: the plain permutation, as before
    plain = list(GlobalBatchSampler(40, 8, 0, 1, 3, 1, 0))
    perm = torch.randperm(40, generator=torch.Generator().manual_seed(3 * 1_000_003 + 1))
    assert plain == [perm[k * 8 : (k + 1) * 8].tolist() for k in range(5)]


def test_sampler_refuses_odd_rank_batches_and_mismatched_groups():
    with pytest.raises(ValueError, match=r"even batch per process; got 3 \(batch size 6 over 2"):
        GlobalBatchSampler(40, 6, 0, 2, 0, 0, 0, groups=np.full(40, -1))
    with pytest.raises(ValueError, match=r"groups has 39 entries for 40 items"):
        GlobalBatchSampler(40, 8, 0, 1, 0, 0, 0, groups=np.full(39, -1))


@pytest.fixture(scope="module")
def mirrored(tmp_path_factory):
    root = tmp_path_factory.mktemp("mirrored")
    # shards of one trial: the members of a group lie in different files
    collect_split("visually_identical", "train", 6, root, protocol=PushProtocol(frames=FRAMES),
                  progress=False, kind="mirrored", branches=BR, shard_size=1)  # fmt: skip
    return root / "visually_identical" / "train"


def test_dataset_numbers_groups_across_files_and_items_carry_them(mirrored):
    ds = PushDataset(mirrored, context=2, horizon=10, split="all", ground_truth=True,
                     whole_trials=True, normalizer=_norm(mirrored))  # fmt: skip
    assert len(ds.files) == 6
    assert ds.trial_groups().tolist() == [0, 0, 1, 1, 2, 2]
    assert [int(ds[i]["group"]) for i in range(6)] == [0, 0, 1, 1, 2, 2]
    assert ds.item_groups().tolist() == [0, 0, 1, 1, 2, 2]
    train = PushDataset(mirrored, context=2, horizon=10, ground_truth=True, whole_trials=True,
                        val_fraction=0.2)  # fmt: skip
    # one trial went to val: its partner is a group of one in train
    counts = np.bincount(train.trial_groups())
    assert sorted(counts.tolist()) == [1, 2, 2]
    windows = PushDataset(mirrored, context=2, horizon=3, stride=4, ground_truth=True,
                          split="all", normalizer=ds.normalizer)  # fmt: skip
    per_trial = len(windows) // 6
    assert windows.item_groups().tolist() == np.repeat([0, 0, 1, 1, 2, 2], per_trial).tolist()


def _norm(path):
    return PushDataset(path, context=2, horizon=10, ground_truth=True, whole_trials=True,
                       val_fraction=0.2).normalizer  # fmt: skip


@pytest.mark.parametrize("on", ["pose", "yaw"])
def test_mirror_term_equals_an_independent_computation(on):
    """ACTP (deterministic): the mirror term of the pair (rows 0, 2) is the mean of the open
    loop's and the branches' MSE of (change_a - change_b), predicted against true (x, y and
    yaw, or with mirror_on="yaw" the yaw alone)."""
    torch.manual_seed(0)
    m = wm.make_model("actp", "small", **TINY, objective="control", overshoot=3,
                      delta_readout=True, branch_weight=1.0, mirror_weight=2.0,
                      mirror_on=on)  # fmt: skip
    m.eval()
    m.delta_readout_trained.fill_(True)
    batch = {**branch_batch(B=4), "group": torch.tensor([0, -1, 0, 1])}  # group 1: one row
    batch["branch_pose"][2] = batch["branch_pose"][0]  # members share their branches' actions
    batch["pose"][2] = batch["pose"][0]
    loss, terms = m.loss_control(batch)
    assert terms["t0"] == 3.0
    s = m.config.pose_scale
    ol, br = {}, {}
    op = batch["object_pose"].double().numpy()
    for b in (0, 2):
        st = m.initial_state(1)
        for t in range(3):
            st = m.observe(st, {"tactile": batch["tactile"][b, t], "pose": batch["pose"][b, t]})
        p = m.imagine(st, batch["pose"][b, 3:6][None])["pose_change"][0].double().numpy()
        ol[b] = (p, op[b, 3:6] - op[b, 2])
        p = m.imagine(st, batch["branch_pose"][b, 1])["pose_change"].double().numpy()
        br[b] = (p, batch["branch_object_pose"][b, 1].double().numpy() - op[b, 2])

    def sq(d):
        (pa, ta), (pb, tb) = d[0], d[2]
        e = (pa - pb) - (ta - tb)
        full = np.concatenate([e[..., :2] / s, _wrap(e[..., 2:])], -1) ** 2
        return full if on == "pose" else full[..., 2]

    want = 0.5 * (sq(ol).mean() + sq(br).mean())
    assert terms["mirror"] == pytest.approx(want, rel=1e-4)
    # the term enters the loss with its weight
    m2 = wm.make_model("actp", "small", **TINY, objective="control", overshoot=3,
                       delta_readout=True, branch_weight=1.0)  # fmt: skip
    m2.load_state_dict(m.state_dict())
    m2.eval()
    loss2, _ = m2.loss_control(batch)
    assert float((loss - loss2).detach()) == pytest.approx(2.0 * want, rel=1e-4)


def test_no_pair_in_the_batch_gives_no_term_and_the_switch_is_validated():
    m = wm.make_model("spots", "small", **TINY, objective="control", overshoot=3,
                      delta_readout=True, mirror_weight=1.0).train()  # fmt: skip
    batch = branch_batch(B=3)
    for groups in ([-1, -1, -1], [0, 1, 2], [4, 4, 4]):
        _, terms = m.loss_control({**batch, "group": torch.tensor(groups)})
        assert "mirror" not in terms, groups
    _, terms = m.loss_control({**batch, "group": torch.tensor([-1, 7, 7])})
    assert terms["mirror"] > 0  # open loop only: this model has no branch losses
    with pytest.raises(ValueError, match=r"mirror_weight > 0 needs each trial's group"):
        m.loss_control(batch)
    with pytest.raises(ValueError, match=r"mirror_weight > 0 needs delta_readout=True and "
                       r"objective='control'; got delta_readout=False"):  # fmt: skip
        wm.model_config("svg", objective="control", mirror_weight=1.0)
    with pytest.raises(ValueError, match=r"mirror_on='x'; allowed: 'pose', 'yaw'"):
        wm.model_config("svg", mirror_on="x")
    with pytest.raises(ValueError, match=r"mirror_weight=-0.5; must be >= 0"):
        wm.model_config("svg", mirror_weight=-0.5)


def test_training_cli_pairs_the_members(mirrored, tmp_path, capsys):
    from worldmodel.train import main as train_main

    out = tmp_path / "run"
    argv = ["--model", "actp", "--preset", "small", "--data", str(mirrored), "--out", str(out),
            "--objective", "control", "--pose-targets", "ground-truth", "--set",
            "delta_readout=true", "--set", "overshoot=4", "--set", "branch_contrast=100",
            "--set", "mirror_weight=10", "--window", "12", "--batch-size", "4", "--epochs", "1",
            "--val-fraction", "0.2", "--threads", "1", "--no-progress"]  # fmt: skip
    assert train_main(argv) == 0
    hist = json.loads((out / "history.json").read_text())
    # 5 training trials = two pairs and a single: the one batch of 4 holds a pair
    assert "mirror" in hist["step_terms"][-1] and hist["step_terms"][-1]["mirror"] > 0
    capsys.readouterr()
    i = argv.index("ground-truth")
    bad = [
        *argv[:i],
        "none",
        *argv[i + 1 :],
        "--set",
        "patch_weight=1",
        "--out",
        str(tmp_path / "r2"),
    ]
    assert train_main(bad) == 2
    assert "mirror_weight / patch_weight > 0 need --pose-targets ground-truth" in (
        capsys.readouterr().err
    )


# --- patch head ---------------------------------------------------------------------------


def test_patch_cells_follow_the_catalog():
    from core.patches import PATCH_CELLS

    assert patch_cell("edge_l").tolist() == [0.0, 1.0]
    assert patch_cell("corner_br").tolist() == [-1.0, -1.0]
    assert patch_cell("none").tolist() == [0.0, 0.0]
    for name, cell in PATCH_CELLS.items():
        assert patch_cell(name).tolist() == list(cell or (0, 0)), name
    assert np.isnan(patch_cell("")).all() and np.isnan(patch_cell("felt")).all()


def test_dataset_items_carry_the_trials_patch_cell(mirrored):
    from worldmodel.data import EpisodeReader

    ds = PushDataset(mirrored, context=2, horizon=10, split="all", ground_truth=True,
                     whole_trials=True, normalizer=_norm(mirrored))  # fmt: skip
    for i, t in enumerate(ds.trials):
        with EpisodeReader(ds.files[t.file]) as r:
            patch = r.episode_attrs(t.name)["friction_patch"]
        assert t.patch == patch
        np.testing.assert_array_equal(ds[i]["patch_cell"].numpy(), patch_cell(patch))
    # the members of a group have different patches
    assert ds.trials[0].patch != ds.trials[1].patch
    assert "patch_cell" not in PushDataset(mirrored, context=2, horizon=10, split="all",
                                           normalizer=ds.normalizer)[0]  # fmt: skip


def test_patch_term_equals_an_independent_computation_and_trains_the_belief():
    torch.manual_seed(0)
    m = wm.make_model("actp", "small", **TINY, objective="control", overshoot=3,
                      delta_readout=True, branch_weight=1.0, patch_weight=0.5)  # fmt: skip
    m.eval()
    cells = torch.tensor([[1.0, -1.0], [float("nan"), float("nan")], [0.0, 1.0]])
    batch = {**branch_batch(B=3), "patch_cell": cells}
    loss, terms = m.loss_control(batch)
    t0 = int(terms["t0"])
    sq = []
    for b in (0, 2):  # row 1 has no known patch
        st = m.initial_state(1)
        for t in range(t0):
            st = m.observe(st, {"tactile": batch["tactile"][b, t], "pose": batch["pose"][b, t]})
            if t > 0:  # the filter's steps that predict frames 1 .. t0-1
                p = m.patch_head(m._belief_features(st)).detach().double().numpy()[0]
                sq.append((p - cells[b].double().numpy()) ** 2)
    assert terms["patch"] == pytest.approx(np.mean(sq), rel=1e-4)
    m2 = wm.make_model("actp", "small", **TINY, objective="control", overshoot=3,
                       delta_readout=True, branch_weight=1.0)  # fmt: skip
    assert not hasattr(m2, "patch_head")  # off: the state dict of older checkpoints
    m2.load_state_dict({k: v for k, v in m.state_dict().items() if "patch_head" not in k})
    m2.eval()
    loss2, _ = m2.loss_control(batch)
    assert float((loss - loss2).detach()) == pytest.approx(0.5 * terms["patch"], rel=1e-4)
    # SPOTS: the patch loss alone reaches the tactile pipeline and the frame predictor
    s = wm.make_model("spots", "small", **TINY, objective="control", overshoot=3,
                      delta_readout=True, delta_weight=0.0, tactile_weight=0.0,
                      patch_weight=1.0).train()  # fmt: skip
    terms_only = {**control_batch(B=3, T=8), "patch_cell": torch.tensor([[0.0, 1.0]] * 3)}
    torch.manual_seed(2)
    _, t = s.loss_control(terms_only)
    s.zero_grad()
    torch.manual_seed(2)
    s.loss_control(terms_only)[0].backward()
    assert t["patch"] > 0
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in s.actp.parameters())


def test_patch_switch_is_validated_and_needs_the_label():
    m = wm.make_model("spots", "small", **TINY, objective="control", overshoot=3,
                      delta_readout=True, patch_weight=1.0)  # fmt: skip
    with pytest.raises(ValueError, match=r"patch_weight > 0 needs each trial's patch_cell"):
        m.loss_control(branch_batch(B=2))
    nan = {**branch_batch(B=2), "patch_cell": torch.full((2, 2), float("nan"))}
    assert "patch" not in m.loss_control(nan)[1]  # no known patch: no term
    with pytest.raises(ValueError, match=r"patch_weight > 0 needs delta_readout=True and "
                       r"objective='control'; got delta_readout=False"):  # fmt: skip
        wm.model_config("spots", objective="control", patch_weight=1.0)
    with pytest.raises(ValueError, match=r"patch_weight=-1; must be >= 0"):
        wm.model_config("spots", patch_weight=-1)
