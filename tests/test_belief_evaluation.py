"""worldmodel.evaluation.belief and benchmarks/belief_accuracy.py on synthetic trials and an
untrained small SPOTS: the persistence rows equal an independent computation, the model rows
follow the readout, the rotation-sign records pick the right frames, and bad input is refused."""

import math

import numpy as np
import pytest
import torch

import benchmarks.belief_accuracy as ba
import worldmodel as wm
from core.cli import parse_config
from worldmodel.checkpoint import save
from worldmodel.data import EpisodeReader, Normalizer
from worldmodel.evaluation.belief import (
    load_whole_trials,
    pose_change_errors,
    predict_change,
    rotation_signs,
    wrap,
)
from worldmodel.models.synthetic import write_synthetic_h5

NORM = Normalizer([1.0, 0.5, 0.5], [-1, -1, -1, -1, -1, -1, -1], [1, 1, 1, 1, 1, 1, 1])


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("belief")
    write_synthetic_h5(d / "syn.h5", n_trials=4, length=16)
    torch.manual_seed(0)
    model = wm.make_model("spots", preset="small", delta_readout=True)
    model.delta_readout_trained.fill_(True)
    save(d / "ck", model, NORM)
    return d, model.eval()


def _object_poses(path):
    with EpisodeReader(path) as r:
        return [r.read(n)["object_pose"][:, 0] for n in r.names]


def test_persistence_rows_equal_an_independent_computation(setup):
    d, model = setup
    batches, groups = load_whole_trials([d / "syn.h5"], model.context, NORM, batch_size=3)
    assert [b["image"].shape[:2] for b in batches] == [(3, 16), (1, 16)]
    assert groups.tolist() == [-1] * 4
    H, every = 4, 3
    e = pose_change_errors(model, batches, horizon=H, every=every, seed=0)
    assert e["pos"].shape == e["yaw_still"].shape == (4, H)
    c = model.context
    for i, op in enumerate(_object_poses(d / "syn.h5")):
        points = range(c, 16 - H + 1, every)
        ref_p = np.mean(
            [np.linalg.norm(op[o : o + H, :2] - op[o - 1, :2], axis=1) for o in points], 0
        )
        ref_y = np.mean([np.abs(wrap(op[o : o + H, 2] - op[o - 1, 2])) for o in points], 0)
        np.testing.assert_allclose(e["pos_still"][i], ref_p, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(e["yaw_still"][i], np.degrees(ref_y), rtol=1e-5, atol=1e-5)
    # the model row is the readout's error: a zero readout would equal persistence
    assert not np.allclose(e["pos"], e["pos_still"])
    again = pose_change_errors(model, batches, horizon=H, every=every, seed=0)
    np.testing.assert_array_equal(again["pos"], e["pos"])  # seeded: repeatable


def test_samples_average_successive_draws_of_one_seeded_generator(setup):
    d, model = setup
    batch = load_whole_trials([d / "syn.h5"], model.context, NORM, batch_size=4)[0][0]
    sub = {k: batch[k][:, :8] for k in ("image", "tactile", "pose")}
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        draws = [
            model.rollout_belief(sub, observed=4, generator=g)["pose_change"] for _ in range(3)
        ]
    assert not torch.equal(draws[0], draws[1])  # a stochastic model: the draws differ
    mean = predict_change(model, batch, slice(None), 4, 4, seed=3, samples=3)
    torch.testing.assert_close(mean, torch.stack(draws).double().mean(0), atol=1e-9, rtol=0)
    one = predict_change(model, batch, slice(None), 4, 4, seed=3)
    torch.testing.assert_close(one, draws[0].double(), atol=0, rtol=0)
    with pytest.raises(ValueError, match=r"samples=0; must be an int >= 1"):
        predict_change(model, batch, slice(None), 4, 4, seed=3, samples=0)


def test_rotation_signs_use_the_contact_onset(setup):
    d, model = setup
    batches, _ = load_whole_trials([d / "syn.h5"], model.context, NORM, batch_size=2)
    H, delay = 3, 2
    recs = rotation_signs(model, batches, horizon=H, onset_delay=delay, seed=0)
    with EpisodeReader(d / "syn.h5") as r:
        trials = [r.read(n) for n in r.names]
    expect = []
    for i, tr in enumerate(trials):
        onset = int(np.argmax(tr["contact"])) if tr["contact"].any() else -1
        o = onset + delay
        if onset >= 0 and model.context <= o <= 16 - H:
            op = tr["object_pose"][:, 0]
            expect.append((i, wrap(op[o - 1 + H, 2] - op[o - 1, 2])))
    assert [r[0] for r in recs] == [i for i, _ in expect]
    np.testing.assert_allclose([r[2] for r in recs], [t for _, t in expect], atol=1e-6)
    assert all(math.isfinite(r[1]) for r in recs)


def _run(argv: list[str]) -> dict:
    return ba.run(parse_config(ba.BeliefConfig, argv))


def test_cli_table_and_errors(setup, tmp_path, capsys):
    d, _ = setup
    out = _run(
        [str(d / "syn.h5"), "--models", f"spots={d / 'ck'},{d / 'ck'}", "--horizon", "4",
         "--steps", "1", "4", "--every", "3", "--onset-delay", "2", "--ablation", "none",
         "anaesthetised", "--json", str(tmp_path / "r.json"), "--threads", "1"]
    )  # fmt: skip
    rows = {(r["model"], r["ablation"]): r for r in out["rows"]}
    assert set(rows) == {("spots", "none"), ("spots", "anaesthetised")}
    r = rows["spots", "none"]
    assert len(r["checkpoints"]) == 2 and r["trials"] == 4
    p = r["steps"][4]["pos"]
    # two copies of one checkpoint: the paired difference is model - still, per trial
    assert p["diff"] == pytest.approx(p["model"] - p["still"], rel=1e-6)
    assert p["reduction_pct"] == pytest.approx(-100 * p["diff"] / p["still"])
    assert (tmp_path / "r.json").is_file()
    assert "Rotation sign on mirrored pairs" in capsys.readouterr().out
    assert out["paired"] == []  # one model: nothing to pair
    assert ba.main([str(d / "syn.h5"), "--models", "spots"]) == 2  # not NAME=DIR
    assert "--models 'spots': expected NAME=DIR" in capsys.readouterr().err
    assert ba.main([str(d / "syn.h5"), "--models", f"spots={d / 'ck'}", "--steps", "11"]) == 2
    assert "allowed are 1 .. --horizon" in capsys.readouterr().err
    assert ba.main([str(d / "syn.h5"), "--models", f"spots={d / 'ck'}", "--samples", "0"]) == 2
    assert "--samples must be >= 1, got 0" in capsys.readouterr().err


def test_paired_rows_are_per_trial_differences_against_the_first_model(setup, tmp_path, capsys):
    d, _ = setup
    torch.manual_seed(1)
    other = wm.make_model("spots", preset="small", delta_readout=True)
    other.delta_readout_trained.fill_(True)
    save(d / "ck2", other, NORM)
    out = _run(
        [str(d / "syn.h5"), "--models", f"a={d / 'ck'}", f"same={d / 'ck'}", f"b={d / 'ck2'}",
         "--horizon", "4", "--steps", "1", "4", "--every", "3", "--onset-delay", "2",
         "--threads", "1"]
    )  # fmt: skip
    rows = {r["model"]: r for r in out["rows"]}
    paired = {r["model"]: r for r in out["paired"]}
    assert set(paired) == {"same", "b"} and all(r["baseline"] == "a" for r in out["paired"])
    same = paired["same"]["steps"][4]
    assert same["pos_cm"]["diff"] == 0 and same["yaw_deg"]["diff"] == 0
    assert paired["same"]["rotation_sign"]["p_value"] == 1.0
    for k in (1, 4):  # the mean of per-trial differences is the difference of the means
        got = paired["b"]["steps"][k]
        want = rows["b"]["steps"][k]["pos"]["model"] - rows["a"]["steps"][k]["pos"]["model"]
        assert got["pos_cm"]["diff"] == pytest.approx(want, abs=1e-9)
        want = rows["b"]["steps"][k]["yaw"]["model"] - rows["a"]["steps"][k]["yaw"]["model"]
        assert got["yaw_deg"]["diff"] == pytest.approx(want, abs=1e-9)
        lo, hi = got["pos_cm"]["ci"]
        assert lo <= got["pos_cm"]["diff"] <= hi and hi > lo
    assert "Paired per trial against the first model" in capsys.readouterr().out
