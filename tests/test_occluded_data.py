"""Training data with camera occlusion: clean and occluded collections of one split mixed in one
PushDataset (distinct trial keys, a push's copies split together, groups kept apart) and a
world model trained on the mix (no MuJoCo)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from worldmodel import checkpoint as ckpt
from worldmodel.data import DataFormatError, EpisodeReader, EpisodeWriter, PushDataset
from worldmodel.data.dataset import occlusion_tag
from worldmodel.models.synthetic import write_synthetic_h5
from worldmodel.train import main

AFTER_CONTACT = {"occlusion": "after_contact", "occlusion_steps": 3}
TAG = "@occlusion=after_contact,occlusion_steps=3"


def collection(src: Path, dst: Path, kwargs: dict, first: int | None = None) -> Path:
    """The trials of ``src`` as a collection made with env kwargs ``kwargs`` stores them:
    the same names and arrays, trials 0 and 1 a mirrored group (0); with ``first``, the frames
    from ``first`` on grey and marked ``occluded`` (an occluded collection's mask)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    with (
        EpisodeReader(src) as r,
        EpisodeWriter(
            dst, scenario=r.attrs["scenario"], split=r.attrs["split"], env_config={"kwargs": kwargs}
        ) as w,
    ):
        for name in r.names:
            a = r.read(name)
            if first is not None:
                a["occluded"] = np.arange(len(a["image"])) >= first
                a["image"][a["occluded"]] = 77  # the occluder plate's grey
            w.write(a, index=int(name), group=0 if int(name) < 2 else -1)
    return dst


def raw_file(path: Path, n: int = 6, length: int = 8) -> Path:
    return write_synthetic_h5(path, n_trials=n, length=length)


def test_clean_and_occluded_copies_mix_with_distinct_keys_and_split_together(tmp_path):
    raw = raw_file(tmp_path / "raw.h5")
    collection(raw, tmp_path / "clean" / "a.h5", {})
    collection(raw, tmp_path / "occ" / "a.h5", AFTER_CONTACT, first=4)
    both = [tmp_path / "clean", tmp_path / "occ"]
    nz = PushDataset(both, context=2, horizon=3).normalizer
    mixed = PushDataset(both, context=2, horizon=3, split="all", normalizer=nz)
    keys = mixed.trial_keys
    assert len(keys) == 12 and len(set(keys)) == 12
    assert "synthetic/train/000000" in keys  # the clean collection's keys are unchanged
    assert f"synthetic/train/000000{TAG}" in keys
    # each copy's mirrored group is its own (a group is one push under mirrored patches)
    by_key = dict(zip(keys, mixed.trial_groups().tolist(), strict=True))
    g_clean, g_occ = by_key["synthetic/train/000000"], by_key[f"synthetic/train/000000{TAG}"]
    assert by_key["synthetic/train/000001"] == g_clean >= 0
    assert by_key[f"synthetic/train/000001{TAG}"] == g_occ >= 0 and g_occ != g_clean
    assert set(by_key.values()) == {-1, g_clean, g_occ}  # two groups, the rest in none
    # the split draws pushes: both copies of a push on one side, and the pushes in val are
    # those of the clean collection alone (same seed), so adding occluded copies moves none
    for seed in range(4):
        kw = dict(context=2, horizon=3, val_fraction=1 / 3, seed=seed)
        val = PushDataset(both, split="val", **kw).trial_keys
        train = PushDataset(both, split="train", **kw).trial_keys
        clean_val = PushDataset(tmp_path / "clean", split="val", **kw).trial_keys
        assert len(val) == 4 and len(train) == 8 and set(val).isdisjoint(train)
        assert sorted(k.split("@")[0] for k in val) == sorted(clean_val * 2)
    # an occluded item says which frames it hid; the clean copy's say none
    occ_items = [i for i in range(len(mixed)) if "@" in keys[mixed.locate(i)[0]]]
    for i in occ_items:
        start = mixed.locate(i)[1]
        want = np.arange(start, start + 5) >= 4
        np.testing.assert_array_equal(mixed[i]["occluded"].numpy(), want)
    assert not any(
        bool(mixed[i]["occluded"].any()) for i in range(len(mixed)) if i not in occ_items
    )


def test_a_trial_still_appears_once_per_occlusion_setting(tmp_path):
    raw = raw_file(tmp_path / "raw.h5")
    clean = collection(raw, tmp_path / "clean.h5", {})
    occ = collection(raw, tmp_path / "occ.h5", AFTER_CONTACT, first=4)
    twin = collection(raw, tmp_path / "twin.h5", AFTER_CONTACT, first=4)
    with pytest.raises(DataFormatError, match=rf"trial 'synthetic/train/000000{TAG}' also in"):
        PushDataset([occ, twin], context=2, horizon=3)
    with pytest.raises(DataFormatError, match=r"trial 'synthetic/train/000000' also in"):
        PushDataset([clean, raw], context=2, horizon=3)
    # another occlusion setting is another set of trials
    dropout = {"occlusion": "dropout", "occlusion_p": 0.1, "occlusion_burst": 5}
    drop = collection(raw, tmp_path / "drop.h5", dropout, first=2)
    ds = PushDataset([clean, occ, drop], context=2, horizon=3, val_fraction=0.2)
    assert len({t.key for t in ds.trials}) == len(ds.trials)
    assert occlusion_tag({"kwargs": dropout}) == (
        "occlusion=dropout,occlusion_burst=5,occlusion_p=0.1"
    )
    for unoccluded in ({}, {"kwargs": {"scenario": "visually_identical"}}, {"max_speed": 0.05}):
        assert occlusion_tag(unoccluded) == ""
    assert occlusion_tag({"kwargs": {"occlusion": "none"}}) == ""


def test_spots_trains_on_clean_and_occluded_collections_together(tmp_path, capsys):
    """``--data CLEAN OCCLUDED``: one run over both (the models see the occluder's frames as
    images; the batches carry the mask), its data fingerprint naming both files."""
    raw = raw_file(tmp_path / "raw.h5", n=8)
    collection(raw, tmp_path / "clean" / "a.h5", {})
    collection(raw, tmp_path / "occ" / "a.h5", AFTER_CONTACT, first=4)
    args = ["--model", "spots", "--data", str(tmp_path / "clean"), str(tmp_path / "occ"),
            "--out", str(tmp_path / "run"), "--epochs", "1", "--batch-size", "4",
            "--no-progress", "--threads", "1", "--pose-targets", "ground-truth"]  # fmt: skip
    for kv in ("nf=4", "g_dim=12", "rnn_size=12", "z_dim=3", "predictor_layers=1",
               "posterior_layers=1", "prior_layers=1", "horizon=3"):  # fmt: skip
        args += ["--set", kv]
    assert main(args) == 0
    assert "best val MAE" in capsys.readouterr().out
    _, _, meta = ckpt.load(tmp_path / "run" / "best")
    run = meta["extra"]["run"]
    assert [Path(p).name for p in run["data"]] == ["clean", "occ"]
    batch = next(
        iter(
            torch.utils.data.DataLoader(
                PushDataset([tmp_path / "clean", tmp_path / "occ"], context=2, horizon=3),
                batch_size=64,
            )
        )
    )
    assert batch["occluded"].dtype == torch.bool and bool(batch["occluded"].any())
    assert not bool(batch["occluded"].all())
