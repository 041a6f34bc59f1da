"""benchmarks/model_speed.py: the decision timing on untrained and trained checkpoints, the
machine reference and the argument errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

import worldmodel as wm
from benchmarks import model_speed
from benchmarks.provenance import machine_info
from worldmodel.checkpoint import save
from worldmodel.data import Normalizer

TINY = dict(nf=4, g_dim=12, rnn_size=12, z_dim=3, predictor_layers=1, posterior_layers=1,
            prior_layers=1, actp_hidden=10, te_hidden=8, te_out=5, horizon=3)  # fmt: skip
FAST = ["--k", "4", "--horizon", "2", "--min-time", "0", "--max-reps", "1", "--threads", "1"]


def test_machine_gflops_is_the_median_product_rate(monkeypatch):
    # A stubbed clock: the warm-up is untimed, then the products take 1, 3 and 2 ms, so the
    # median is 2 ms and the rate 2 n^3 flops / 2e-3 s.
    ticks = iter([0.0, 1e-3, 10.0, 10.003, 20.0, 20.002])
    monkeypatch.setattr(model_speed.time, "perf_counter", lambda: next(ticks))
    assert model_speed.machine_gflops(n=100, reps=3) == pytest.approx(2 * 100**3 / 2e-3 / 1e9)
    monkeypatch.undo()
    assert model_speed.machine_gflops(n=64, reps=2) > 0


def _checkpoint(tmp_path: Path, name: str) -> Path:
    torch.manual_seed(0)
    m = wm.make_model(name, "small", **TINY, delta_readout=True)
    # As the shipped checkpoints: a trained pose-change readout, which fast mode anchors at
    # the object pose estimated from the env's camera, so the timing runs on the real env.
    m.pose_readout_trained.fill_(True)
    m.delta_readout_trained.fill_(True)
    norm = Normalizer([1.0, 0.5, 0.5], [-0.2, -0.3, 0, 0, 0, 0, 0], [0.25, 0.3, 0.05, 1, 1, 1, 1])
    return save(tmp_path / name, m, norm)


def test_decision_times_trained_checkpoints(tmp_path, capsys):
    ckpt = _checkpoint(tmp_path, "spots")
    out = tmp_path / "speed.json"
    assert (
        model_speed.main(["--decision", "--checkpoints", str(ckpt), *FAST, "--json", str(out)]) == 0
    )
    rows = json.loads(out.read_text())
    assert [(r["model"], r["decision"]) for r in rows] == [("spots", "before"), ("spots", "after")]
    # A taxel model: the old path adds the 5-candidate finite-difference call, the new one
    # gets the Jacobian from the planning call itself.
    assert [r["model_calls"] for r in rows] == [[4, 5], [4]]
    for r in rows:
        assert r["checkpoint"] == str(ckpt) and r["preset"] is None
        assert r["ms_per_decision"] > 0 and r["ref_gflops"] > 0 and r["threads"] == 1
        assert r["cpu"] == machine_info()["cpu"] != ""
    assert "GFLOP/s" in capsys.readouterr().out


def test_decision_on_an_untrained_model_records_the_preset(tmp_path, monkeypatch):
    real = wm.make_model
    monkeypatch.setattr(wm, "make_model", lambda name, preset: real(name, preset, **TINY))
    out = tmp_path / "speed.json"
    argv = ["--decision", "--models", "svg", *FAST, "--json", str(out)]
    assert model_speed.main(argv) == 0
    rows = json.loads(out.read_text())
    assert [r["model_calls"] for r in rows] == [[4], [4]]  # no taxels, no Jacobian call
    assert {r["preset"] for r in rows} == {"small"} and {r["checkpoint"] for r in rows} == {None}


def test_bad_arguments_are_refused_with_the_value(tmp_path, capsys):
    assert model_speed.main(["--checkpoints", str(tmp_path)]) == 2
    assert "pass --decision with it" in capsys.readouterr().err
    assert model_speed.main(["--decision", "--checkpoints", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert f"--checkpoints {tmp_path / 'nope'}: not a checkpoint directory" in err
