"""compare_runs: pairs a predictor's episodes across two push-to-goal runs; McNemar and the
paired t-test against scipy computed independently; mismatched tasks and bad input refused."""

import json

import numpy as np
import pytest
from scipy.stats import binomtest, ttest_rel

from benchmarks import compare_runs


def _run(path, successes, pos, predictor="svg", seeds=None, suite="turn"):
    eps = []
    for i, (s, p) in enumerate(zip(successes, pos, strict=True)):
        eps.append({
            "scenario": "visually_identical", "suite": suite, "predictor": predictor,
            "episode": i, "seed": (seeds or list(range(len(successes))))[i], "patch": "corner_fl",
            "start": [0.0, 0.1 * i, 0.0], "goal": [0.05, 0.1 * i, 0.3], "success": s,
            "pos_err_m": p, "yaw_err_deg": 10.0 * p,
        })  # fmt: skip
    path.write_text(json.dumps({"config": {}, "episodes": eps}))
    return path


def test_pairs_episodes_and_tests_against_scipy(tmp_path, capsys):
    sa = [True, True, True, False, True, False, True, True]
    sb = [False, False, True, False, False, False, True, False]
    pa = [0.01, 0.012, 0.015, 0.08, 0.011, 0.05, 0.01, 0.013]
    pb = [0.04, 0.05, 0.016, 0.09, 0.03, 0.06, 0.012, 0.05]
    a = _run(tmp_path / "a.json", sa, pa)
    b = _run(tmp_path / "b.json", sb, pb)
    out = tmp_path / "cmp.json"
    assert compare_runs.main([str(a), str(b), "--names", "fast", "exact", "--json", str(out)]) == 0
    assert "fast success" in capsys.readouterr().out
    (row,) = json.loads(out.read_text())["rows"]
    assert row["n"] == 8 and row["success_a"] == 0.75 and row["success_b"] == 0.25
    assert row["mcnemar"]["a_only"] == 4 and row["mcnemar"]["b_only"] == 0
    assert row["mcnemar"]["p_value"] == pytest.approx(binomtest(4, 4, 0.5).pvalue)
    assert row["pos_err_cm"]["a"] == pytest.approx(100 * np.mean(pa))
    assert row["pos_err_cm"]["p_value"] == pytest.approx(ttest_rel(pa, pb).pvalue)


def test_refuses_runs_of_different_tasks_and_unknown_predictors(tmp_path, capsys):
    a = _run(tmp_path / "a.json", [True, False], [0.01, 0.02])
    b = _run(tmp_path / "b.json", [True, True], [0.01, 0.02], seeds=[0, 7])
    assert compare_runs.main([str(a), str(b)]) == 2
    assert "episode 1: the runs' seed differ (1 vs 7); not the same task" in capsys.readouterr().err
    c = _run(tmp_path / "c.json", [True, False], [0.01, 0.02])
    assert compare_runs.main([str(a), str(c), "--predictor", "spots"]) == 2
    assert "--predictor spots: not in both runs (in both: svg)" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{")
    assert compare_runs.main([str(a), str(tmp_path / "bad.json")]) == 2
    assert "not valid JSON" in capsys.readouterr().err


def test_pairs_different_predictors_of_the_two_runs(tmp_path, capsys):
    sa = [True, True, False, True, False]
    sb = [False, True, False, False, True]
    a = _run(tmp_path / "a.json", sa, [0.01] * 5, predictor="svg")
    b = _run(tmp_path / "b.json", sb, [0.02] * 5, predictor="head:runs/x/spots")
    out = tmp_path / "cmp.json"
    argv = [str(a), str(b), "--pairs", "svg=head:runs/x/spots", "--json", str(out)]
    assert compare_runs.main(argv) == 0
    (row,) = json.loads(out.read_text())["rows"]
    assert row["predictor"] == "svg | head:runs/x/spots" and (row["a"], row["b"]) == (
        "svg",
        "head:runs/x/spots",
    )
    assert (row["mcnemar"]["a_only"], row["mcnemar"]["b_only"]) == (2, 1)
    assert row["mcnemar"]["p_value"] == pytest.approx(binomtest(2, 3, 0.5).pvalue)
    capsys.readouterr()
    assert compare_runs.main([str(a), str(b), "--pairs", "svg=spots"]) == 2
    err = capsys.readouterr().err
    assert "--pairs svg=spots: not in both runs" in err and "in b: head:runs/x/spots" in err
    assert compare_runs.main([str(a), str(b), "--pairs", "svg"]) == 2
    assert "--pairs 'svg': write A_PRED=B_PRED" in capsys.readouterr().err
