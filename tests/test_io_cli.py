"""core.io (atomic writes, checksums, writability) and core.cli (dataclass CLIs)."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pytest

from core import io
from core.cli import UsageError, cli_main, option, parse_config, run_cli


def test_atomic_write_replaces_only_on_success(tmp_path):
    p = tmp_path / "a.json"
    io.write_json(p, {"x": 1})
    assert json.loads(p.read_text()) == {"x": 1}
    with pytest.raises(RuntimeError), io.atomic_write(p) as f:
        f.write("half")
        raise RuntimeError("crash mid-write")
    assert json.loads(p.read_text()) == {"x": 1}  # the old file survives
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.json"]  # no temp left behind


def test_atomic_path_keeps_suffix_and_creates_parents(tmp_path):
    target = tmp_path / "deep" / "plot.png"
    with io.atomic_path(target) as tmp:
        assert tmp.suffix == ".png" and tmp.parent == target.parent
        tmp.write_bytes(b"png")
    assert target.read_bytes() == b"png"


def test_write_csv_columns_union_in_order(tmp_path):
    p = tmp_path / "r.csv"
    io.write_csv(p, [{"a": 1, "b": 2}, {"b": 3, "c": 4}])
    assert p.read_text().splitlines() == ["a,b,c", "1,2,", ",3,4"]


def test_sha256_matches_hashlib(tmp_path):
    data = os.urandom(3 << 20)  # over several 1 MiB chunks
    p = tmp_path / "blob"
    p.write_bytes(data)
    assert io.sha256_file(p) == hashlib.sha256(data).hexdigest() == io.sha256_bytes(data)


def test_check_writable_names_the_path(tmp_path):
    assert io.check_writable(tmp_path / "new" / "x.csv") == tmp_path / "new" / "x.csv"
    assert not (tmp_path / "new" / "x.csv").exists()  # the probe does not create the target
    with pytest.raises(ValueError, match=r"--csv /proc/x\.csv: cannot write there"):
        io.check_writable("/proc/x.csv", "--csv")
    with pytest.raises(ValueError, match="is a directory"):
        io.check_writable(tmp_path, "--json")
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="exists and is not a directory"):
        io.check_writable_dir(tmp_path / "file", "--plots")


@dataclass
class _Cfg:
    model: str = option(help="model name", choices=("svg", "spots"))
    out: Path = option(Path("runs/x"), help="output directory")
    epochs: int | None = option(None, help="epochs (None: the preset's)")
    data: list[str] = option(default_factory=list, help="dataset files")
    tol: tuple[float, ...] = option((0.02, 10.0), help="tolerances")
    resume: bool = option(False, help="continue the run")
    mode: Literal["fast", "exact"] = option("fast", help="planning mode")

    def __post_init__(self) -> None:
        if self.epochs is not None and self.epochs < 1:
            raise ValueError(f"epochs={self.epochs}; must be >= 1")


def test_parse_config_types_and_defaults():
    cfg = parse_config(_Cfg, ["--model", "svg", "--data", "a", "b", "--tol", "1", "2", "--resume"])
    assert cfg == _Cfg(model="svg", data=["a", "b"], tol=(1.0, 2.0), resume=True)
    assert parse_config(_Cfg, ["--model", "spots", "--no-resume", "--epochs", "3"]).epochs == 3
    assert parse_config(_Cfg, ["--model", "spots"]).out == Path("runs/x")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--model", "svg", "--epochs", "0"], "epochs=0; must be >= 1"),  # __post_init__
        (["--model", "x"], "invalid choice: 'x'"),
        ([], "the following arguments are required: --model"),
        (["--model", "svg", "--mode", "slow"], "invalid choice: 'slow'"),
    ],
)
def test_parse_config_errors_are_one_line_exit_2(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        parse_config(_Cfg, argv, prog="prog")
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("prog: error: ") and message in err


def test_every_option_has_help_in_the_parser(capsys):
    with pytest.raises(SystemExit):
        parse_config(_Cfg, ["--help"], prog="prog")
    text = capsys.readouterr().out
    for flag in ("--model", "--out", "--epochs", "--data", "--tol", "--resume", "--mode"):
        assert flag in text
    assert "(default: runs/x)" in text and "(default: off)" in text


def test_run_cli_maps_usage_errors_and_interrupts(capsys):
    def bad():
        raise UsageError("--population 1; allowed: >= 2")

    def interrupted():
        raise KeyboardInterrupt

    def bug():
        raise KeyError("a real bug")

    assert run_cli(bad, "bench") == 2
    assert capsys.readouterr().err == "bench: error: --population 1; allowed: >= 2\n"
    assert run_cli(interrupted, "bench") == 130
    assert capsys.readouterr().err.strip() == (
        "bench: interrupted, rerun the same command to resume"
    )
    assert run_cli(lambda: None, "bench") == 0
    with pytest.raises(KeyError):  # not a user error: the traceback stays
        run_cli(bug, "bench")


def test_cli_main_returns_the_exit_status_and_ignores_results(capsys):
    seen = []

    def body(cfg: _Cfg) -> dict:
        seen.append(cfg)
        if cfg.out == Path("bad"):
            raise UsageError(f"--out {cfg.out}: not allowed")
        if cfg.out == Path("stop"):
            raise KeyboardInterrupt
        return {"results": 1}  # a script's results: not an exit status

    assert cli_main(_Cfg, body, ["--model", "svg"], prog="p") == 0
    assert seen == [_Cfg(model="svg")]
    assert cli_main(_Cfg, body, ["--help"], prog="p") == 0
    assert "--model" in capsys.readouterr().out
    assert cli_main(_Cfg, body, ["--model", "svg", "--epochs", "0"], prog="p") == 2
    assert capsys.readouterr().err == "p: error: epochs=0; must be >= 1 (see --help)\n"
    assert cli_main(_Cfg, body, ["--model", "svg", "--out", "bad"], prog="p") == 2
    assert capsys.readouterr().err == "p: error: --out bad: not allowed\n"
    assert cli_main(_Cfg, body, ["--model", "svg", "--out", "stop"], prog="p") == 130
    assert cli_main(_Cfg, lambda cfg: 3, ["--model", "svg"], prog="p") == 3
    assert len(seen) == 3  # bodies run only after a good parse


@dataclass
class _Budget:
    """A group of options shared by several configs (a nested config)."""

    name: Literal["cem", "mppi"] = option("cem", flag="--planner", help="planner")
    population: int | None = option(None, help="candidates", unset="default: the run's")
    iterations: int = option(2, help="iterations")

    def __post_init__(self) -> None:
        if self.iterations < 1:
            raise ValueError(f"--iterations must be >= 1, got {self.iterations}")


@dataclass
class _Run:
    name: str = option("run", help="run name")  # the group's field of the same name: no clash
    budget: _Budget = option(default_factory=_Budget, help="the planning budget")
    seeds: tuple[int, ...] = option((0,), help="seeds")


@dataclass
class _Study:
    budget: _Budget = option(
        default_factory=lambda: _Budget(name="mppi", population=24),
        help="the study's budget",
        exclude=("name",),
    )


def test_nested_config_is_an_option_group_with_its_own_defaults(capsys):
    assert parse_config(_Run, []) == _Run()
    cfg = parse_config(_Run, ["--planner", "mppi", "--population", "5", "--name", "x"])
    assert cfg == _Run(name="x", budget=_Budget(name="mppi", population=5, iterations=2))
    assert parse_config(_Run, ["--seeds", "1", "2"]).seeds == (1, 2)
    # Another config gives the same group other defaults and leaves a field out.
    assert parse_config(_Study, []).budget == _Budget(name="mppi", population=24, iterations=2)
    assert parse_config(_Study, ["--population", "8"]).budget == _Budget("mppi", 8, 2)
    with pytest.raises(SystemExit):
        parse_config(_Study, ["--help"], prog="study")
    text = capsys.readouterr().out
    assert "budget:\n  the study's budget" in text and "candidates (default: 24)" in text
    assert "--planner" not in text and "the run's" not in text
    with pytest.raises(SystemExit):
        parse_config(_Run, ["--help"], prog="run")
    text = capsys.readouterr().out
    assert "budget:\n  the planning budget" in text and "--planner {cem,mppi}" in text
    assert "iterations (default: 2)" in text and "--population POPULATION" in text
    assert "candidates (default: the run's)" in text  # what leaving it unset means


@pytest.mark.parametrize(
    ("cls", "argv", "message"),
    [
        (_Run, ["--iterations", "0"], "--iterations must be >= 1, got 0"),  # the group's check
        (_Run, ["--planner", "pso"], "invalid choice: 'pso'"),
        (_Study, ["--planner", "cem"], "unrecognized arguments: --planner cem"),
    ],
)
def test_nested_config_errors_are_one_line_exit_2(cls, argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        parse_config(cls, argv, prog="prog")
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("prog: error: ") and message in err


def test_io_and_cli_import_without_torch():
    code = "import sys, core.io, core.cli; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
