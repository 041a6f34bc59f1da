"""benchmarks/fast_vs_exact.py: argument errors, and one tiny end-to-end comparison on an
untrained small SPOTS checkpoint (the bookkeeping, not the model's skill)."""

import json

import numpy as np
import pytest
import torch

import benchmarks.fast_vs_exact as fve
from controller.planner_configs import MPPIConfig

wm = pytest.importorskip("worldmodel")
from worldmodel.checkpoint import save  # noqa: E402
from worldmodel.data import Normalizer  # noqa: E402


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    torch.manual_seed(0)
    model = wm.make_model("spots", preset="small")
    model.pose_readout_trained.fill_(True)  # lets the fast path run (weights are untrained)
    norm = Normalizer(
        [1.0, 0.5, 0.5], [-0.2, -0.3, 0.0, -1, -1, -1, -1], [0.25, 0.3, 0.05, 1, 1, 1, 1]
    )
    d = tmp_path_factory.mktemp("ck") / "spots_small"
    save(d, model, norm)
    return d


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["oracle"], "world-model checkpoint directory"),
        (["{ck}", "--episodes", "0"], "--episodes must be >= 1, got 0"),
        (["{ck}", "--tol", "0"], "--tol must be > 0"),
        (["{ck}", "--suite", "nope"], "suite='nope'; allowed: "),
    ],
)
def test_argument_errors(ckpt, capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        fve.parse_args([a.format(ck=ckpt) for a in argv])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_compares_both_modes_per_decision(ckpt, tmp_path):
    out = tmp_path / "fve.json"
    s = fve.run(
        fve.parse_args(
            [str(ckpt), "--episodes", "1", "--steps", "2", "--population", "4", "--json", str(out)]
        )
    )
    doc = json.loads(out.read_text())
    rows = doc["decisions"]
    assert s["decisions"] == len(rows) == 2
    for r in rows:
        d = np.linalg.norm(np.subtract(r["u_fast"], r["u_exact"]))
        assert r["distance"] == pytest.approx(d)
        assert r["agree"] == (d < s["tol"])
        assert -1.0 - 1e-9 <= r["cosine"] <= 1.0 + 1e-9
        assert r["fast_ms"] > 0 and r["exact_ms"] > 0
    assert s["agreement_rate"] == pytest.approx(np.mean([r["agree"] for r in rows]))


def test_both_modes_plan_with_the_shared_planner_options(ckpt, capsys):
    cfg = fve.parse_args([str(ckpt), "--planner", "mppi", "--horizon", "3"])
    assert cfg.planner == fve.PlannerOptions("mppi", 3, 256, 1)  # the script's defaults kept
    for mode in ("exact", "fast"):
        ctrl = fve.make_controller(cfg.checkpoint, cfg.bench(mode), seed=4)
        assert ctrl.planner.config == MPPIConfig(horizon=3, population=256, iterations=1, seed=4)
        assert ctrl.predictor.mode == mode
    assert fve.main([str(ckpt), "--population", "1"]) == 2  # MPPI / CEM need two candidates
    assert "--population 1: allowed is an integer >= 2" in capsys.readouterr().err
