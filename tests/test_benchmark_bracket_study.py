"""benchmarks/bracket_study.py: paired bracket episodes, resume, report, refusals."""

from __future__ import annotations

import json

from benchmarks import bracket_study as bs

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
