"""Episode files, the training loader, the normaliser and the ablations (no MuJoCo)."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from worldmodel.data import (
    SCHEMA_VERSION,
    DataFormatError,
    EpisodeReader,
    EpisodeWriter,
    Normalizer,
    PushDataset,
    anaesthetise,
    occlude,
)
from worldmodel.data.inspection import main as inspect_main

T = 12


def synthetic_episode(seed: int, length: int = T, n_obj: int = 1) -> dict[str, np.ndarray]:
    """Arrays in the schema with values that differ per seed (tactile has a contact bump)."""
    rng = np.random.default_rng(seed)
    tactile = rng.normal(0.0, 0.01, (length, 4, 4, 3)).astype(np.float32) + np.float32(seed)
    tactile[length // 2 :, 1:3, 1:3, 0] += rng.uniform(1, 3)
    return {
        "image": rng.integers(0, 256, (length, 64, 64, 3), dtype=np.uint8),
        "tactile": tactile,
        "joint_pos": rng.normal(size=(length, 7)),
        "ee_pose": np.cumsum(rng.normal(0, 0.01, (length, 7)), 0) + seed,
        "action": rng.uniform(-1, 1, (length, 2)).astype(np.float32),
        "object_pose": rng.normal(size=(length, n_obj, 3)),
        "contact": rng.random(length) > 0.5,
        "slip": rng.random(length) > 0.8,
    }


def write_file(path: Path, seeds: list[int], split: str = "train", length: int = T) -> Path:
    with EpisodeWriter(
        path, scenario="synthetic", split=split, seed=0, env_config={"max_speed": 0.05}
    ) as w:
        for s in seeds:
            w.write(synthetic_episode(s, length), index=s, friction_patch="none", objects=["box"])
    return path


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# --- storage ---------------------------------------------------------------------------


def test_round_trip_attributes_and_reproducible_bytes(tmp_path):
    a = write_file(tmp_path / "a.h5", [3, 4, 5])
    b = write_file(tmp_path / "b.h5", [3, 4, 5])
    assert sha(a) == sha(b)  # no timestamps: reruns reproduce files exactly
    assert not list(tmp_path.glob("*.tmp*"))
    with EpisodeReader(a) as r:
        assert r.names == ["000003", "000004", "000005"]
        assert r.lengths == [T] * 3
        assert r.attrs["schema_version"] == SCHEMA_VERSION
        assert r.attrs["scenario"] == "synthetic" and r.attrs["split"] == "train"
        assert r.attrs["env_config"] == {"max_speed": 0.05}
        assert r.attrs["package_version"] != "unknown"
        got = r.read("000004")
        want = synthetic_episode(4)
        assert set(got) == set(want)
        for k in want:
            assert got[k].dtype == want[k].dtype
            np.testing.assert_array_equal(got[k], want[k])
        part = r.read("000004", ["image"], slice(2, 5))["image"]
        np.testing.assert_array_equal(part, want["image"][2:5])
        ep = r.episode_attrs("000004")
        assert ep["objects"] == ["box"] and ep["friction_patch"] == "none" and ep["index"] == 4
        # images are chunked per frame: one frame reads without touching the others
        with h5py.File(a, "r") as f:
            assert f["episodes/000004/image"].chunks == (1, 64, 64, 3)
            assert f["episodes/000004/image"].compression == "gzip"


def test_occluded_mask_round_trip_and_files_without_it_read_all_false(tmp_path):
    mask = np.zeros(T, bool)
    mask[4:9] = True
    old = write_file(tmp_path / "old.h5", [1])  # written without the mask, as before it existed
    with EpisodeWriter(tmp_path / "new.h5", scenario="synthetic", split="val", seed=0) as w:
        w.write({**synthetic_episode(2), "occluded": mask.astype(np.uint8)}, index=2)
    with EpisodeReader(old) as r:
        assert "occluded" not in r.read("000001")  # all keys: what the file holds
        got = r.read("000001", ["occluded", "contact"])
        assert got["occluded"].dtype == np.bool_ and got["occluded"].shape == (T,)
        assert not got["occluded"].any()
        assert r.read("000001", ["occluded"], slice(3, 7))["occluded"].shape == (4,)
    with EpisodeReader(tmp_path / "new.h5") as r:
        got = r.read("000002", ["occluded"])["occluded"]
        assert got.dtype == np.bool_  # the writer casts an integer mask to the schema's bool
        np.testing.assert_array_equal(got, mask)
        np.testing.assert_array_equal(
            r.read("000002", ["occluded"], slice(3, 7))["occluded"], mask[3:7]
        )
    with (
        EpisodeWriter(tmp_path / "bad.h5", scenario="s", split="train") as w,
        pytest.raises(DataFormatError, match=r"'occluded' has 11 frames but other arrays have 12"),
    ):
        w.write({**synthetic_episode(0), "occluded": mask[:-1]}, index=0)
    # PushDataset items carry the window of the mask, all False from the old file, silently
    # (a warning per item of an old collection would bury the log)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        nz = PushDataset(old, context=2, horizon=3, val_fraction=0.0).normalizer
        paths = [old, tmp_path / "new.h5"]
        ds = PushDataset(paths, context=2, horizon=3, split="all", normalizer=nz)
        for i in range(len(ds)):
            ti, start = ds.locate(i)
            want = mask[start : start + 5] if ds.trials[ti].name == "000002" else np.zeros(5, bool)
            assert ds[i]["occluded"].dtype == torch.bool
            np.testing.assert_array_equal(ds[i]["occluded"].numpy(), want)
        batch = next(iter(DataLoader(ds, batch_size=len(ds), shuffle=False)))
    assert batch["occluded"].shape == (len(ds), 5) and batch["occluded"].dtype == torch.bool
    # 8 windows of the new trial overlap its 5 hidden frames by 1, 2, 3, 4, 5, 4, 3, 2 frames
    assert int(batch["occluded"].sum()) == 24


def test_inspect_reports_the_occluded_fraction_old_files_counting_as_unoccluded(tmp_path, capsys):
    mask = np.zeros(T, bool)
    mask[2:5] = True
    write_file(tmp_path / "d" / "old.h5", [0, 1])  # no mask: 24 frames, none occluded
    with EpisodeWriter(tmp_path / "d" / "new.h5", scenario="synthetic", split="train") as w:
        w.write({**synthetic_episode(2), "occluded": mask}, index=2)
    out = tmp_path / "r.json"
    assert inspect_main([str(tmp_path / "d"), "--json", str(out)]) == 0
    assert json.loads(out.read_text())["occluded_fraction"] == pytest.approx(3 / 36)
    assert "camera occluded in 8.3% of frames" in capsys.readouterr().out
    # a collection without the mask reports no fraction (it was not recorded)
    assert inspect_main([str(tmp_path / "d" / "old.h5"), "--json", str(out)]) == 0
    assert "occluded_fraction" not in json.loads(out.read_text())
    assert "camera occluded" not in capsys.readouterr().out


def test_writer_exception_leaves_no_file(tmp_path):
    path = tmp_path / "x.h5"
    with (
        pytest.raises(RuntimeError, match="boom"),
        EpisodeWriter(path, scenario="s", split="train") as w,
    ):
        w.write(synthetic_episode(0), index=0)
        raise RuntimeError("boom")
    assert not path.exists() and not list(tmp_path.iterdir())


def test_writer_rejects_bad_arrays(tmp_path):
    ep = synthetic_episode(0)
    with EpisodeWriter(tmp_path / "x.h5", scenario="s", split="train") as w:
        bad = dict(ep, tactile=ep["tactile"].reshape(T, 48))
        with pytest.raises(
            DataFormatError,
            match=r"'tactile' has shape \(12, 48\), expected "
            r"\(T, 4, 4, 3\)",
        ):
            w.write(bad, index=0)
        with pytest.raises(DataFormatError, match=r"missing keys \['image'\]"):
            w.write({k: v for k, v in ep.items() if k != "image"}, index=0)
        with pytest.raises(DataFormatError, match="'action' has 11 frames"):
            w.write(dict(ep, action=ep["action"][:-1]), index=0)
        with pytest.raises(DataFormatError, match="unknown keys"):
            w.write(dict(ep, colour=ep["image"]), index=0)
        w.write(ep, index=0)
        with pytest.raises(ValueError, match="written twice"):
            w.write(ep, index=0)


def _corrupt(path: Path, how: str) -> None:
    if how == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
        return
    with h5py.File(path, "r+") as f:
        g = f["episodes/000001"]
        if how == "missing_key":
            del g["tactile"]
        elif how == "wrong_shape":
            del g["image"]
            g.create_dataset("image", data=np.zeros((T, 32, 32, 3), np.uint8))
        elif how == "schema":
            f.attrs["schema_version"] = SCHEMA_VERSION + 98
        elif how == "chunk":
            off = g["image"].id.get_chunk_info(5).byte_offset
    if how == "chunk":  # flip bytes inside one compressed image chunk
        with open(path, "r+b") as fh:
            fh.seek(off + 10)
            fh.write(b"\x00\xff" * 16)


BAD = {
    "truncated": r"corrupted or truncated HDF5 file",
    "missing_key": r"episode '000001': missing keys \['tactile'\]",
    "wrong_shape": r"episode '000001': 'image' has shape \(12, 32, 32, 3\), expected "
    r"\(T, 64, 64, 3\)",
    "schema": rf"schema version {SCHEMA_VERSION + 98} does not match this code's schema "
    rf"version {SCHEMA_VERSION}",
    "chunk": r"episode '000001': cannot read 'image': corrupted data",
}


@pytest.mark.parametrize("how", list(BAD))
def test_bad_files_are_refused_by_loader_and_inspect(tmp_path, how, capsys):
    path = write_file(tmp_path / "bad.h5", [0, 1, 2])
    _corrupt(path, how)
    if how == "chunk":  # structure is intact: only reading the data finds it
        ds = PushDataset(
            path,
            context=2,
            horizon=3,
            split="all",
            normalizer=Normalizer([1, 1, 1], [0] * 7, [1] * 7),
        )
        with pytest.raises(DataFormatError, match=BAD[how]) as e:
            for i in range(len(ds)):
                ds[i]
    else:
        with pytest.raises(DataFormatError, match=BAD[how]) as e:
            PushDataset(path, context=2, horizon=3)
    assert str(path) in str(e.value)
    assert inspect_main([str(path), "--png", str(tmp_path / "s.png")]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and len(__import__("re").findall(BAD[how], err)) == 1


def test_inspect_reports_counts_and_writes_sheet(tmp_path, capsys):
    write_file(tmp_path / "d" / "a.h5", [0, 1])
    write_file(tmp_path / "d" / "b.h5", [2], split="val")
    out = tmp_path / "r.json"
    assert inspect_main([str(tmp_path / "d"), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "episodes 3" in text and "frames 36" in text
    report = json.loads(out.read_text())
    assert report["by_split"] == {"synthetic/train": 2, "synthetic/val": 1}
    assert report["arrays"]["tactile"]["shape"] == ["T", 4, 4, 3]
    assert report["arrays"]["image"]["max"] <= 255
    assert (tmp_path / "d" / "inspect.png").stat().st_size > 10_000


def test_inspect_counts_the_fingertip_step_changes(tmp_path, capsys):
    ep = synthetic_episode(0, 12)
    # 3 mm steps along x, then along y from step 6 on: one change of |(-3, 3)| mm
    xy = np.array([[0.003 * min(t, 6), 0.003 * max(t - 6, 0)] for t in range(12)])
    ep["ee_pose"] = ep["ee_pose"].copy()
    ep["ee_pose"][:, :2] = xy
    path = tmp_path / "d" / "a.h5"
    path.parent.mkdir()
    with EpisodeWriter(path, scenario="synthetic", split="train", seed=0, env_config={}) as w:
        w.write(ep, index=0, protocol="varied")
    out = tmp_path / "r.json"
    assert inspect_main([str(path.parent), "--json", str(out)]) == 0
    f = json.loads(out.read_text())["fingertip_step_change"]
    assert f["threshold_m"] == 1e-3
    assert f["fraction_above"] == pytest.approx(1 / 10)  # 11 steps, 10 changes, one of them
    assert f["p90_m"] == pytest.approx(np.percentile([0] * 9 + [0.003 * 2**0.5], 90))
    assert json.loads(out.read_text())["protocols"] == {"varied": 1}
    assert "fingertip step changes by > 1 mm in 10.0% of steps" in capsys.readouterr().out


# --- loader ----------------------------------------------------------------------------


@pytest.fixture
def two_files(tmp_path):
    write_file(tmp_path / "d" / "a.h5", list(range(0, 6)), length=T)
    write_file(tmp_path / "d" / "b.h5", list(range(6, 10)), length=T + 3)
    return tmp_path / "d"


def test_split_by_trial_and_window_bookkeeping(two_files):
    tr = PushDataset(two_files, context=2, horizon=3, stride=2, split="train", seed=1)
    va = PushDataset(two_files, context=2, horizon=3, stride=2, split="val", seed=1)
    al = PushDataset(
        two_files, context=2, horizon=3, stride=2, split="all", normalizer=tr.normalizer
    )
    assert len(va.trials) == 1 and len(tr.trials) == 9  # round(0.1 * 10)
    assert set(tr.trial_keys).isdisjoint(va.trial_keys)
    assert sorted(tr.trial_keys + va.trial_keys) == sorted(al.trial_keys)
    # windows: (T - 5) // 2 + 1 per trial
    assert len(al) == 6 * ((T - 5) // 2 + 1) + 4 * ((T + 3 - 5) // 2 + 1)
    # every window of val belongs to its val trial
    assert {va.trials[va.locate(i)[0]].key for i in range(len(va))} == set(va.trial_keys)
    # order of paths does not change the split; the seed does
    files = sorted(two_files.glob("*.h5"))
    assert PushDataset(files[::-1], split="val", seed=1).trial_keys == va.trial_keys
    others = {tuple(PushDataset(two_files, split="val", seed=s).trial_keys) for s in range(6)}
    assert len(others) > 1
    # items are the right frames of the right trial
    trial, start = al.locate(len(al) - 1)
    assert (trial, start) == (9, 10)
    item = al[len(al) - 1]
    raw = synthetic_episode(9, T + 3)
    assert item["start"].item() == 10 and item["episode"].item() == 9
    np.testing.assert_array_equal(item["raw_tactile"].numpy(), raw["tactile"][10:15])
    np.testing.assert_array_equal(item["tactile_baseline"].numpy(), raw["tactile"][0])
    np.testing.assert_allclose(
        item["image"].numpy(), raw["image"][10:15].transpose(0, 3, 1, 2) / 255.0, atol=1e-7
    )
    assert item["image"].shape == (5, 3, 64, 64) and item["tactile"].shape == (5, 48)
    assert item["pose"].shape == (5, 7) and item["pose"].dtype == torch.float32
    with pytest.raises(IndexError):
        al[len(al)]


def test_loader_argument_errors(two_files):
    with pytest.raises(ValueError, match=r"split must be one of \('train', 'val', 'all'\)"):
        PushDataset(two_files, split="test")
    with pytest.raises(ValueError, match="context must be an integer >= 1, got 0"):
        PushDataset(two_files, context=0)
    with pytest.raises(ValueError, match="needs the normalizer fitted on the training"):
        PushDataset(two_files, split="all")
    with pytest.raises(DataFormatError, match="no such file or directory"):
        PushDataset(two_files / "nope")


def test_windows_longer_than_every_trial_and_empty_splits_are_refused(two_files):
    with pytest.raises(
        ValueError,
        match=rf"split 'train' has no window: context\+horizon = 2\+100 = 102 frames, but "
        rf"the longest of its 9 trial\(s\) \(2 file\(s\)\) has {T + 3} frames",
    ):
        PushDataset(two_files, context=2, horizon=100, seed=1)
    # exactly the longest trial: one window per long trial, none from the short ones
    ds = PushDataset(two_files, context=2, horizon=T + 1, seed=1, split="all",
                     normalizer=PushDataset(two_files, seed=1).normalizer)  # fmt: skip
    assert len(ds) == 4
    one = two_files.parent / "one"
    write_file(one / "a.h5", [0], length=T)
    with pytest.raises(
        ValueError, match=r"split 'val' is empty: 1 trial\(s\) in 1 file\(s\), val_fraction=0.1"
    ):
        PushDataset(one, split="val")


def test_normaliser_fitted_on_train_only_and_exactly_invertible(two_files):
    tr = PushDataset(two_files, context=2, horizon=3, split="train", val_fraction=0.3)
    va = PushDataset(two_files, context=2, horizon=3, split="val", val_fraction=0.3)
    assert va.normalizer == tr.normalizer  # val reuses the statistics of train
    train_eps = [tr.episode(i) for i in range(len(tr.trials))]
    val_eps = [va.episode(i) for i in range(len(va.trials))]
    ref = Normalizer.fit(train_eps)
    assert ref == tr.normalizer and ref.n_trials == 7
    assert Normalizer.fit(train_eps + val_eps) != tr.normalizer
    # independent reference for the statistics
    peak = np.max(
        [np.abs(e["tactile"] - e["tactile"][0]).reshape(-1, 3).max(0) for e in train_eps], axis=0
    )
    np.testing.assert_allclose(tr.normalizer.tactile_scale, peak)
    lo = np.min([e["ee_pose"].min(0) for e in train_eps], axis=0)
    np.testing.assert_allclose(tr.normalizer.pose_min, lo)
    # ranges on train, zero at the first frame, JSON round trip, exact inverse
    items = [tr[i] for i in range(0, len(tr), 3)]
    assert max(float(it["tactile"].abs().max()) for it in items) <= 1.0 + 1e-6
    assert all(0 <= float(it["pose"].min()) and float(it["pose"].max()) <= 1 for it in items)
    first = tr[0]
    assert first["start"] == 0 and float(first["tactile"][0].abs().max()) == 0.0
    back = Normalizer.from_dict(json.loads(json.dumps(tr.normalizer.to_dict())))
    assert back == tr.normalizer
    for it in items:
        raw = back.tactile_inverse(it["tactile"], it["tactile_baseline"])
        torch.testing.assert_close(raw, it["raw_tactile"], rtol=2e-7, atol=4e-6)
        torch.testing.assert_close(
            back.pose_inverse(it["pose"]), it["raw_pose"], rtol=1e-6, atol=1e-6
        )
    x = np.random.default_rng(0).normal(size=(3, 5, 7))
    np.testing.assert_allclose(back.pose_inverse(back.pose(x)), x, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="normalizer version"):
        Normalizer.from_dict({"version": 99})


def test_dataloader_workers_match_single_process(two_files):
    ds = PushDataset(two_files, context=2, horizon=3, stride=3)
    one = list(DataLoader(ds, batch_size=4, num_workers=0))
    two = list(DataLoader(ds, batch_size=4, num_workers=2))
    assert len(one) == len(two)
    for a, b in zip(one, two, strict=True):
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


def test_ablations(two_files):
    ds = PushDataset(two_files, context=2, horizon=3, ground_truth=True)
    batch = next(iter(DataLoader(ds, batch_size=3, shuffle=False)))
    assert batch["target_pose"].shape == (3, 5, 3) and batch["contact"].dtype == torch.bool
    raw = synthetic_episode(int(ds.trials[0].name))
    np.testing.assert_allclose(
        batch["target_pose"][0].numpy(), raw["object_pose"][:5, 0], rtol=1e-6
    )
    numb = anaesthetise(batch, ds.normalizer)
    assert torch.equal(
        numb["raw_tactile"], batch["tactile_baseline"][:, None].expand(-1, 5, -1, -1, -1)
    )
    assert float(numb["tactile"].abs().max()) == 0.0 and numb["tactile"].shape == (3, 5, 48)
    assert float(batch["tactile"].abs().max()) > 0.1  # the original batch is untouched
    assert torch.equal(numb["image"], batch["image"])
    blind = occlude(batch)
    assert torch.all(blind["image"] == 0.5) and torch.equal(blind["tactile"], batch["tactile"])
    assert float(batch["image"].std()) > 0.1
    # every frame hidden, every frame marked; the batch's own mask is untouched
    assert blind["occluded"].dtype == torch.bool and blind["occluded"].shape == (3, 5)
    assert bool(blind["occluded"].all()) and not bool(batch["occluded"].any())


def test_occlude_marks_exactly_the_frames_it_hides(two_files):
    ds = PushDataset(two_files, context=2, horizon=3)
    batch = next(iter(DataLoader(ds, batch_size=3, shuffle=False)))
    data_mask = torch.zeros(3, 5, dtype=torch.bool)
    data_mask[0, 1] = True  # a frame the collection's camera occlusion hid
    batch["occluded"] = data_mask
    hide = torch.zeros(3, 5, dtype=torch.bool)
    hide[:, 3:] = True
    hide[2, 0] = True
    out = occlude(batch, hide)
    grey = (out["image"] == 0.5).flatten(2).all(-1)  # (B, T): the frame is uniform grey
    assert torch.equal(grey, hide)
    assert torch.equal(out["image"][~hide], batch["image"][~hide])
    assert torch.equal(out["occluded"], hide | data_mask)
    assert int(out["occluded"].sum()) == 3 * 2 + 1 + 1
    assert not bool(batch["occluded"][:, 3:].any())  # the input batch is unchanged
    # a (T,) mask hides those frames of every window; a batch without a mask gets one
    del batch["occluded"]
    last = torch.tensor([False, False, False, False, True])
    out = occlude(batch, last)
    assert torch.equal(out["occluded"], last.expand(3, 5))
    assert torch.equal((out["image"] == 0.5).flatten(2).all(-1), last.expand(3, 5))
    out["occluded"][0, 0] = True  # the returned mask is the caller's own, not a view
    assert not bool(last[0])
    with pytest.raises(
        ValueError, match=r"frames must be a bool tensor \(\.\.\., T\), got a torch.float32"
    ):
        occlude(batch, torch.ones(3, 5))
    with pytest.raises(ValueError, match=r"frames of shape \(4,\) do not broadcast .* \(3, 5\)"):
        occlude(batch, torch.ones(4, dtype=torch.bool))


def test_data_package_needs_no_simulator():
    code = (
        "import sys, worldmodel.data as d\n"
        "d.PushDataset, d.Normalizer, d.import_real, d.inspect_dataset, d.anaesthetise\n"
        "import worldmodel.data.shards\n"
        "bad = sorted(m for m in ('mujoco', 'gymnasium', 'envs') if m in sys.modules)\n"
        "assert not bad, bad\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code],
        cwd=Path(__file__).resolve().parents[1],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
