"""benchmarks/household.py end to end on a tiny config (18 training trials, 4 per test set, one
epoch, SVG over two seeds, SPOTS and ACTP): every step's outputs, the seed averaging and the
pairing recomputed from the evaluation's own rows, a rerun that skips every step, a lost
record that reruns only its training, refusals of bad input and of steps whose inputs are
missing; and, once `make household` has shipped them, the reproduce test of
checkpoints/household/* (the checks of tests/test_shipped_checkpoints.py)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from benchmarks import household as hh
from benchmarks.ship_checkpoints import (
    NAMES,
    collect_reproduce_set,
    folder_problems,
    shipped_problems,
)
from worldmodel.evaluation.config import ABLATIONS

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "checkpoints" / "household"
TINY = ["--train-trials", "18", "--test-trials", "4", "--epochs", "1", "--seeds", "2"]
TINY += ["--models", "svg", "spots", "actp", "--multi-seed", "svg", "--paper-models", "spots"]
TINY += ["--no-plots"]


def tiny_config(tmp: Path, step: str = "all") -> hh.HouseholdConfig:
    where = ["--root", str(tmp / "runs"), "--results", str(tmp / "results")]
    return hh.parse_args([step, *where, "--checkpoints", str(tmp / "ckpt"), *TINY])


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("household")
    cfg = tiny_config(tmp)
    status = hh.run(cfg)
    return cfg, status


def test_every_step_runs_and_writes_its_outputs(pipeline):
    cfg, status = pipeline
    assert status["collect"] == {s: "ran" for s in ("train", "test_seen", "test_unseen")}
    trainings = {"train svg s0", "train svg s1", "train spots s0", "train actp s0"}
    trainings.add("train spots@paper s0")
    assert status["train"] == {name: "ran" for name in trainings}
    assert status["evaluate"] == {
        "evaluate test_seen": "ran",
        "evaluate test_unseen": "ran",
        "table": "ran",
    }
    assert status["ship"] == {n: "ran" for n in NAMES}
    for name in ("results.json", "results.csv", "per_step.csv", "paired.csv", "results.md"):
        assert (cfg.results / name).is_file(), name
    doc = json.loads((cfg.results / "results.json").read_text())
    assert set(doc["sets"]) == set(hh.TEST_SETS)
    assert {(r["model"], r["seed"]) for r in doc["training"]} == {
        ("svg", 0),
        ("svg", 1),
        ("spots", 0),
        ("actp", 0),
        ("spots@paper", 0),
    }
    paper = next(r for r in doc["training"] if r["model"] == "spots@paper")
    assert paper["objective"] == "paper"
    assert paper["run"] == str(cfg.root / "paper" / "s0" / "spots")
    argv = doc["protocol"]["train"]["spots@paper s0"]
    assert "--objective paper" in argv and "--pose-targets" not in argv
    assert "scene_output" not in argv
    assert "--objective control" in doc["protocol"]["train"]["spots s0"]
    control = [r for r in doc["training"] if r["objective"] == "control"]
    assert all(r["train_windows"] == 16 and r["val_windows"] == 2 for r in control)
    assert paper["train_windows"] == 16 * 3  # windows of 2 + 5 frames every 12 of 40
    assert folder_problems(cfg.checkpoints, NAMES, hh.shipped_set(cfg)) == []


def test_table_averages_the_seeds_and_pairs_per_trial(pipeline):
    """The seed-mean row is the mean of the seeds' rows of worldmodel.evaluate, and the pairs'
    mean differences are the differences of the rows' means (one set of trials for all)."""
    cfg, _ = pipeline
    doc = json.loads((cfg.results / "results.json").read_text())
    for split in hh.TEST_SETS:
        single = json.loads((cfg.results / split / "results.json").read_text())["results"]
        mean = {(r["label"], r["ablation"]): r["summary"] for r in single}
        rows = {(r["model"], r["ablation"]): r for r in doc["rows"] if r["label"].startswith(split)}
        assert sorted(rows) == sorted(
            (m, a)
            for m in ("svg", "spots", "actp", "spots@paper", "persistence")
            for a in ABLATIONS
        )
        assert rows["svg", "none"]["seeds"] == 2 and rows["spots", "none"]["seeds"] == 1
        for key in ("scene_mae", "scene_ssim@5", "scene_mae@15"):
            seeds = [mean[f"SVG s{s}", "none"][key]["mean"] for s in (0, 1)]
            assert rows["svg", "none"]["summary"][key]["mean"] == pytest.approx(np.mean(seeds))
        t = doc["sets"][split]
        vs = {(e["label"], e["ablation"]): e for e in t["against_persistence"]}
        for model, label, key in (("svg", "SVG", "scene_mae@5"), ("spots", "SPOTS", "tactile_mae")):
            want = rows[model, "none"]["summary"][key]["mean"]
            want -= rows["persistence", "none"]["summary"][key]["mean"]
            got = vs[label, "none"][key]
            assert got["mean"] == pytest.approx(want, abs=1e-12)
            assert got["n_trials"] == cfg.test_trials and 0 <= got["p"] <= 1
        between = {(e["label"], e["against"], e["ablation"]): e for e in t["between_models"]}
        assert set(between) == {
            (a, b, abl)
            for a, b in (("SPOTS", "SVG"), ("SPOTS", "ACTP"), ("SPOTS (paper)", "SPOTS"))
            for abl in ABLATIONS
        }
        assert "scene_mae" in between["SPOTS", "SVG", "none"]
        assert set(between["SPOTS", "ACTP", "none"]) - {"label", "against", "ablation"} == {
            f"tactile_mae{s}" for s in ("", "@1", "@5", "@15")
        }
        # SVG reads no taxels and ACTP no images: those ablations change nothing, no pair
        ablations = {(e["label"], e["ablation"]) for e in t["ablations"]}
        assert ablations == {
            ("SVG", "occluded"),
            ("SPOTS", "anaesthetised"),
            ("SPOTS", "occluded"),
            ("ACTP", "anaesthetised"),
            ("SPOTS (paper)", "anaesthetised"),
            ("SPOTS (paper)", "occluded"),
        }
    md = (cfg.results / "results.md").read_text()
    assert "| test_unseen | SVG | none | 2 |" in md and "against intact inputs" in md
    assert "| test_unseen | SPOTS (paper) | none | 1 |" in md


def test_shipped_household_checkpoints_reproduce_and_a_changed_figure_is_caught(pipeline, tmp_path):
    cfg, _ = pipeline
    shipped = hh.shipped_set(cfg)
    data = collect_reproduce_set(tmp_path / "repro", shipped)
    assert shipped_problems(cfg.checkpoints / "spots", "spots", data, shipped) == []
    prov = json.loads((cfg.checkpoints / "spots" / "provenance.json").read_text())
    assert prov["command"].startswith("python benchmarks/household.py all --root ")
    assert prov["data"]["collect"] == [hh.collect_command(cfg, "train")]
    bad = tmp_path / "spots"
    shutil.copytree(cfg.checkpoints / "spots", bad)
    prov["reproduce"]["figures"]["tactile_mae"] *= 1.15  # beyond the set's 10 %
    (bad / "provenance.json").write_text(json.dumps(prov))
    problems = shipped_problems(bad, "spots", data, shipped)
    assert len(problems) == 1 and "tactile_mae" in problems[0], problems


def test_a_rerun_skips_every_step_and_a_lost_record_reruns_only_its_training(pipeline, capsys):
    cfg, _ = pipeline
    outputs = [cfg.results / "results.json", cfg.checkpoints / "svg" / "provenance.json"]
    before = [p.stat().st_mtime_ns for p in outputs]
    status = hh.run(cfg)
    assert {item: s for step in status.values() for item, s in step.items() if s != "skipped"} == {}
    assert [p.stat().st_mtime_ns for p in outputs] == before
    hh.stamp_path(cfg, "train_svg_s1").unlink()
    status = hh.run(hh.HouseholdConfig(**{**vars(cfg), "step": "train"}))
    assert status["train"]["train svg s1"] == "ran"
    assert {s for name, s in status["train"].items() if name != "train svg s1"} == {"skipped"}
    capsys.readouterr()
    assert hh.run(cfg)["evaluate"]["table"] == "skipped"  # the finished run's weights held


@pytest.mark.parametrize(
    "argv, value",
    [
        (["all", "--epochs", "0"], "0"),
        (["all", "--train-trials", "17"], "17"),
        (["train", "--models", "svg", "--multi-seed", "spots"], "['spots']"),
        (["all", "--models", "svg", "svg"], "['svg', 'svg']"),
        (["all", "--paper-models", "svg", "svg"], "['svg', 'svg']"),
        (["all", "--paper-models", "vae"], "'vae'"),
        (["all", "--protocol", "mirrored"], "'mirrored'"),
        (["fly"], "'fly'"),
    ],
)
def test_bad_input_exits_2_with_one_line_naming_it(argv, value, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert hh.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("household: error: ") and value in err, err
    assert list(tmp_path.iterdir()) == []


def test_steps_refuse_missing_inputs(tmp_path, capsys):
    cfg = tiny_config(tmp_path, "train")
    assert hh.main(["train", "--root", str(tmp_path / "runs"), *TINY]) == 2
    assert "not collected" in capsys.readouterr().err
    with pytest.raises(
        hh.UsageError,
        match=r"trainings \['spots s0', 'spots@paper s0', 'svg s0', 'svg s1', 'actp s0'\] are not",
    ):
        hh.require_runs(cfg, hh.runs_of(cfg))


# --- the shipped household checkpoints (`make household`) ----------------------------------

needs_shipped = pytest.mark.skipif(
    not SHIPPED.joinpath("spots").exists(), reason="checkpoints/household not shipped yet"
)
HOUSEHOLD = hh.shipped_set(hh.HouseholdConfig(step="all"))


@pytest.fixture(scope="module")
def household_reproduce_set(tmp_path_factory):
    return collect_reproduce_set(tmp_path_factory.mktemp("household_repro"), HOUSEHOLD)


@needs_shipped
def test_household_checkpoints_are_small_and_complete():
    assert folder_problems(SHIPPED, NAMES, HOUSEHOLD) == []


# The set's tolerance is its own (HOUSEHOLD_REL_TOLERANCE: 10 % + 1e-4, measured across kernels);
# `make test`'s numerics run checks the figures under other CPU kernels.
@needs_shipped
@pytest.mark.numerics
@pytest.mark.parametrize("name", NAMES)
def test_household_checkpoint_reproduces_its_recorded_figures(name, household_reproduce_set):
    assert shipped_problems(SHIPPED / name, name, household_reproduce_set, HOUSEHOLD) == []


def test_paper_variants_name_their_runs_labels_and_commands():
    cfg = hh.HouseholdConfig(step="all")
    assert ("svg@paper", 0) in hh.runs_of(cfg) and ("actp@paper", 0) in hh.runs_of(cfg)
    for key in ("svg", "spots_small", "svg@paper", "actp@paper"):
        assert hh.model_of(f"{hh.display(key)} s0") == key
    assert hh.display("spots@paper") == "SPOTS (paper)"
    assert hh.variant("actp") == ("actp", "control")
    assert hh.run_dir(cfg, "spots@paper", 0) == Path("runs/household/paper/s0/spots")
    # the control runs' commands (their done records' keys) are what `make household` ran
    assert " ".join(hh.train_argv(cfg, "svg", 1)) == (
        "-m worldmodel.train --model svg --preset small --objective control --pose-targets "
        "ground-truth --set delta_readout=true --batch-size 16 --patience 1000 --set "
        "scene_output=masked --epochs 5 --seed 1 --data runs/household/data/household/train "
        "--out runs/household/s1/svg --threads 1 --no-progress"
    )
    # the paper runs come after the control ones: the evaluation's cache is by position
    labels = [label for label, _ in hh.labels_of(cfg)]
    assert labels[-3:] == ["SVG (paper) s0", "SPOTS (paper) s0", "ACTP (paper) s0"]
    assert hh.labels_of(hh.parse_args(["all", "--paper-models"]))[-1][0] == "ACTP s0"
