"""benchmarks/readout_accuracy.py on a synthetic dataset and an untrained small SPOTS: the
"object stands still" row equals an independent computation, and both rollout rows exist."""

import math

import numpy as np
import torch

import benchmarks.readout_accuracy as ra
import worldmodel as wm
from core.cli import parse_config
from worldmodel.checkpoint import save
from worldmodel.data import EpisodeReader, Normalizer
from worldmodel.models.synthetic import write_synthetic_h5


def _run(argv: list[str]) -> dict:
    return ra.run(parse_config(ra.ReadoutConfig, argv))


def test_rows_and_reference(tmp_path, capsys):
    data = tmp_path / "syn.h5"
    write_synthetic_h5(data, n_trials=3, length=8)
    torch.manual_seed(0)
    model = wm.make_model("spots", preset="small")
    norm = Normalizer([1.0, 0.5, 0.5], [-1, -1, -1, -1, -1, -1, -1], [1, 1, 1, 1, 1, 1, 1])
    ck = tmp_path / "ck"
    save(ck, model, norm)
    assert ra.main([str(ck), str(data)]) == 2  # no trained readout yet: a clear usage error
    assert "has no trained object-pose readout" in capsys.readouterr().err
    model.pose_readout_trained.fill_(True)
    save(ck, model, norm)
    out = _run([str(ck), str(data), "--stride", "1", "--json", str(tmp_path / "r.json")])
    c, h = model.context, model.horizon
    # independent reference: last context pose vs each future pose, over all windows
    pos, n = np.zeros(h), 0
    with EpisodeReader(data) as r:
        for name in r.names:
            op = r.read(name)["object_pose"][:, 0]
            for s in range(len(op) - c - h + 1):
                last, fut = op[s + c - 1], op[s + c : s + c + h]
                pos += np.linalg.norm(fut[:, :2] - last[:2], axis=1)
                n += 1
    assert out["windows"] == n
    np.testing.assert_allclose(out["rows"]["still"]["pos_err_cm"], 100 * pos / n, rtol=1e-5)
    for k in ("latent", "pixel"):
        assert len(out["rows"][k]["pos_err_cm"]) == h
        assert all(0 <= y <= 180 for y in out["rows"][k]["yaw_err_deg"])
        assert all(math.isfinite(p) for p in out["rows"][k]["pos_err_cm"])
    assert (tmp_path / "r.json").exists()


def test_pose_change_row_adds_the_change_to_the_last_observed_pose(tmp_path):
    data = tmp_path / "syn.h5"
    write_synthetic_h5(data, n_trials=3, length=9)
    torch.manual_seed(0)
    model = wm.make_model("spots", preset="small", delta_readout=True, pose_readout=False)
    model.delta_readout_trained.fill_(True)
    norm = Normalizer([1.0, 0.5, 0.5], [-1, -1, -1, -1, -1, -1, -1], [1, 1, 1, 1, 1, 1, 1])
    ck = tmp_path / "ck"
    with torch.no_grad():  # a head that predicts "no change": the row equals "still"
        model.delta_head.net[-1].weight.zero_()
        model.delta_head.net[-1].bias.zero_()
    save(ck, model, norm)
    out = _run([str(ck), str(data), "--stride", "1", "--horizon", "6"])
    assert set(out["rows"]) == {"change", "still"}
    assert len(out["rows"]["change"]["pos_err_cm"]) == 6
    np.testing.assert_allclose(
        out["rows"]["change"]["pos_err_cm"], out["rows"]["still"]["pos_err_cm"], rtol=1e-9
    )
    with torch.no_grad():  # a constant 1 cm step in x per step: errors differ from "still"
        model.delta_head.net[-1].bias.copy_(torch.tensor([0.1, 0.0, 0.0]))  # x / pose_scale
    save(ck, model, norm)
    moved = _run([str(ck), str(data), "--stride", "1", "--horizon", "6"])
    assert moved["rows"]["change"]["pos_err_cm"] != out["rows"]["still"]["pos_err_cm"]
    assert ra.main([str(ck), str(data), "--horizon", "0"]) == 2
