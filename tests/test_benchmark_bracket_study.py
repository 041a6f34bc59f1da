"""benchmarks/bracket_study.py: paired bracket episodes, resume, report, refusals."""

from __future__ import annotations

import json

from benchmarks import bracket_study as bs
from controller.planner_configs import CEMConfig
from core.cli import parse_config

TINY = [
    "--tasks", "1", "--push-steps", "10", "12", "--min-yaw-deg", "0", "--min-dist-cm", "0.5",
    "--max-dist-cm", "20", "--brackets", "true", "blind", "--population", "4",
    "--iterations", "1", "--budget-factor", "1.0",
]  # fmt: skip


def test_tiny_study_runs_paired_brackets_resumes_and_reports(tmp_path, capsys):
    out = tmp_path / "log.jsonl"
    assert bs.main([*TINY, "--out", str(out)]) == 0
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["bracket"] for r in rows] == ["true", "blind"]
    assert rows[0]["seed"] == rows[1]["seed"] == 1000 and rows[0]["belief"] == rows[0]["patch"]
    assert rows[1]["belief"] == "none" and rows[0]["budget"] == rows[1]["budget"]
    assert bs.main([*TINY, "--out", str(out)]) == 0  # resumes: nothing new to run
    assert len(out.read_text().splitlines()) == 2
    capsys.readouterr()
    assert bs.main(["--report", "--out", str(out)]) == 0
    assert "| 1 |" in capsys.readouterr().out


def test_study_seeds_are_kept_apart_from_reporting_seeds(capsys):
    assert bs.main(["--seed", "5"]) == 2
    assert "study seeds must be >= 1000 (0-999: reporting)" in capsys.readouterr().err


def test_design_keys_are_those_of_the_logged_studies():
    # The planner options moved into the benchmark's shared group; the design (and so the key
    # every logged episode is filed under) keeps its flat fields.
    assert bs.design_key(bs.StudyConfig().design()) == "ba5bba9f5dc3"
    cfg = parse_config(bs.StudyConfig, ["--population", "8", "--iterations", "1", "--horizon", "4"])
    d = cfg.design()
    assert (d["population"], d["iterations"], d["horizon"], d["repeat"]) == (8, 1, 4, 1)
    assert "planner" not in d and bs.design_key(d) == "8274d20fb119"
    assert bs.command_for(d, 3) == (
        "python -m benchmarks.bracket_study --tasks 3 --horizon 4 --population 8 --iterations 1"
    )


def test_brackets_are_the_benchmarks_oracle_mpcs():
    cfg = bs.StudyConfig(planner=bs.PlannerOptions(population=8, iterations=1), repeat=2)
    ctrl = bs.make_controller("oracle-mirror", cfg.bench(), seed=1000)
    assert ctrl.name == "oracle-mirror" and ctrl.predictor.belief == "mirror"
    assert ctrl.predictor.repeat == 2
    assert ctrl.planner.config == CEMConfig(
        horizon=5, population=8, elites=2, iterations=1, seed=1000
    )


def test_population_is_refused_by_the_cem_config(capsys):
    assert bs.main(["--population", "1"]) == 2
    err = capsys.readouterr().err
    assert "--population 1: allowed is an integer >= 2 (cem needs >= 2" in err
    assert bs.main(["--planner", "mppi"]) == 2  # the study plans with CEM only
    assert "unrecognized arguments: --planner mppi" in capsys.readouterr().err
