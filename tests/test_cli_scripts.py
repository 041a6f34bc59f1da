"""Every script of the project is a ``core.cli`` dataclass CLI: ``--help`` exits 0, a bad value
exits 2 with one line ``prog: error: ...`` that names the value (run in-process through each
script's ``main``), and no module but ``core/cli.py`` builds an argparse parser itself."""

from __future__ import annotations

import ast
import importlib
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("core", "worldmodel", "envs", "controller", "benchmarks", "tests")

# Every entry point -> (argv with one clearly bad value, the value as the message names it).
# A benchmark with a main that is missing here fails test_every_benchmark_script_is_listed.
BAD = {
    "benchmarks.belief_accuracy": (["d.h5", "--models", "a=b", "--horizon", "-7"], "-7"),
    "benchmarks.bracket_study": (["--tasks", "-7"], "-7"),
    "benchmarks.compare_runs": (["nowhere-7.json", "b.json"], "nowhere-7.json"),
    "benchmarks.household": (["all", "--epochs", "-7"], "-7"),
    "benchmarks.occlusion_tracking": (["--episodes", "-7"], "-7"),
    "benchmarks.data_speed": (["--workers", "-7"], "-7"),
    "benchmarks.dynamics_data": (["--out", "o", "--episodes", "-7"], "-7"),
    "benchmarks.env_speed": (["--steps", "-7"], "-7"),
    "benchmarks.fast_vs_exact": (["ck", "--episodes", "-7"], "-7"),
    "benchmarks.model_speed": (["--k", "-7"], "-7"),
    "benchmarks.param_counts": (["--preset", "huge"], "'huge'"),
    "benchmarks.push_to_goal": (["--horizon", "-7"], "-7"),
    "benchmarks.qp_speed": (["--n", "-7"], "-7"),
    "benchmarks.ranking_accuracy": (["--models", "svg", "--episodes", "-7"], "-7"),
    "benchmarks.readout_accuracy": (["ck", "d.h5", "--stride", "-7"], "-7"),
    "benchmarks.ship_checkpoints": (["--threads", "-7"], "-7"),
    "benchmarks.train_dynamics": (["--data", "d", "--epochs", "-7"], "-7"),
    "benchmarks.train_touch": (["--data", "d", "--members", "-7"], "-7"),
    "benchmarks.touch_information": (["d", "--folds", "-7"], "-7"),
    "benchmarks.train_rl": (["--out", "x", "--steps", "-7"], "-7"),
    "benchmarks.yield_channel": (["d.h5", "--checkpoint", "ck", "--after", "-7"], "-7"),
    "envs.collect": (["--workers", "-7"], "-7"),
    "envs.demo": (["--steps", "-7"], "-7"),
    "worldmodel.train": (["--model", "nope", "--data", "d", "--out", "o"], "'nope'"),
    "worldmodel.evaluate": (["--checkpoints", "a", "--data", "b", "--horizon", "-7"], "-7"),
    "worldmodel.data.importer": (["src", "out.h5", "--dt", "-7"], "-7"),
    "worldmodel.data.inspection": (["d.h5", "--samples", "-7"], "-7"),
}


def _exit_status(main, argv: list[str]) -> int:
    """``main(argv)``'s exit status, whether returned or raised as ``SystemExit``."""
    try:
        rc = main(argv)
    except SystemExit as e:
        return int(e.code or 0)
    assert isinstance(rc, int) and not isinstance(rc, bool), f"main returned {rc!r}"
    return rc


def test_every_benchmark_script_is_listed():
    scripts = {
        f"benchmarks.{p.stem}"
        for p in (ROOT / "benchmarks").glob("*.py")
        if re.search(r"^def main\(", p.read_text(), re.M)
    }
    assert scripts == {m for m in BAD if m.startswith("benchmarks.")}


@pytest.mark.parametrize("module", sorted(BAD))
def test_help_exits_0_and_a_bad_value_exits_2_with_one_line(module, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # relative paths in the bad argv never touch the checkout
    main = importlib.import_module(module).main
    assert _exit_status(main, ["--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: ") and "--help" in out
    argv, value = BAD[module]
    assert _exit_status(main, argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert re.match(r"\S.*: error: ", err) and value in err, err
    assert list(tmp_path.iterdir()) == []  # refused before anything is written


def test_train_rl_runs_as_a_script_with_the_same_flags(tmp_path):
    env = {**os.environ, "MUJOCO_GL": "egl"}
    env.pop("PYTHONPATH", None)
    script = str(ROOT / "benchmarks" / "train_rl.py")
    p = subprocess.run(
        [sys.executable, script, "--out", "x", "--gamma", "1.5"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode == 2
    assert p.stderr == "train_rl: error: --gamma 1.5: allowed (0, 1] (see --help)\n"


def _argparse_imports(path: Path) -> list[int]:
    tree = ast.parse(path.read_text(), filename=str(path))
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import) and any(
            a.name.split(".")[0] == "argparse" for a in node.names
        ):
            lines.append(node.lineno)
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "argparse":
            lines.append(node.lineno)
    return lines


def test_only_core_cli_imports_argparse():
    found = [
        f"{p.relative_to(ROOT)}:{line}"
        for pkg in PACKAGES
        for p in sorted((ROOT / pkg).rglob("*.py"))
        if p != ROOT / "core" / "cli.py"
        for line in _argparse_imports(p)
    ]
    assert found == [], "argparse outside core/cli.py (use core.cli's dataclass CLI): " + ", ".join(
        found
    )
