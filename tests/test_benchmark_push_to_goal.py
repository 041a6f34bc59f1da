"""push_to_goal benchmark: statistics, output format, pairing, resume."""

import importlib.util
import json
from pathlib import Path

import pytest

pytest.importorskip("envs")
ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location(
    "push_to_goal", ROOT / "benchmarks" / "push_to_goal.py"
)
ptg = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ptg)


def test_wilson_interval_reference_values():
    stats = pytest.importorskip("scipy.stats")
    for k, n in ((7, 10), (0, 10), (10, 10), (3, 40)):
        ref = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        lo, hi = ptg.wilson_interval(k, n)
        assert lo == pytest.approx(ref.low, abs=1e-9) and hi == pytest.approx(ref.high, abs=1e-9)
    assert ptg.wilson_interval(0, 0) == (0.0, 1.0)


def test_bad_predictor_is_refused():
    with pytest.raises(SystemExit):
        ptg.parse_args(["--predictor", "nonsense"])


def test_run_writes_json_csv_plot_and_resumes(tmp_path, capsys):
    out = tmp_path / "r.json"
    argv = [
        "--predictor",
        "heuristic",
        "random",
        "--episodes",
        "2",
        "--max-steps",
        "6",
        "--workers",
        "1",
        "--json",
        str(out),
        "--csv",
        str(tmp_path / "r.csv"),
        "--plots",
        str(tmp_path / "plots"),
        "--gif",
        str(tmp_path / "gifs"),
    ]
    res = ptg.main(argv)
    text = capsys.readouterr().out
    assert "success (95% CI)" in text and "heuristic" in text
    data = json.loads(out.read_text())
    s = data["summary"]["visually_identical"]
    assert set(s) == {"heuristic", "random"}
    for key in (
        "success_rate",
        "success_ci",
        "pos_err_cm",
        "yaw_err_deg",
        "slip_per_episode",
        "plan_ms_median",
        "plan_ms_p95",
        "filter_interventions",
    ):
        assert key in s["random"]
    eps = data["episodes"]
    assert len(eps) == 4
    # Paired: both predictors saw the same seeds, patches and goals.
    by = {(e["predictor"], e["episode"]): e for e in eps}
    for i in range(2):
        a, b = by[("heuristic", i)], by[("random", i)]
        assert a["seed"] == b["seed"] and a["goal"] == b["goal"] and a["patch"] == b["patch"]
    assert {e["patch"] for e in eps} == {"corner_fl", "corner_fr"}
    assert (tmp_path / "r.csv").read_text().count("\n") == 5
    assert (tmp_path / "plots" / "push_to_goal.png").stat().st_size > 1000
    assert (tmp_path / "gifs" / "visually_identical__random.gif").exists()
    # Resume: a rerun with the same config finds every episode cached.
    cache = Path(str(out) + ".episodes.jsonl")
    assert len(cache.read_text().splitlines()) == 4
    again = ptg.main(argv)
    assert len(cache.read_text().splitlines()) == 4
    assert again["summary"] == res["summary"]
