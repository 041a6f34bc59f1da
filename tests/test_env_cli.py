"""CLIs of envs/ (demo, env_speed): run from any folder, one-line errors, atomic outputs."""

import json
import os
import subprocess
import sys

import pytest

from benchmarks import env_speed
from core.cli import parse_config


def _run(args, cwd):
    env = {**os.environ, "MUJOCO_GL": "egl"}
    env.pop("PYTHONPATH", None)  # the package is installed: no path edits needed
    return subprocess.run(
        [sys.executable, "-m", *args], cwd=cwd, env=env, capture_output=True, text=True
    )


def test_demo_runs_from_anywhere_and_writes_its_files(tmp_path):
    out = tmp_path / "demo"
    p = _run(
        ["envs.demo", "--patches", "none", "--steps", "2", "--render-size", "32", "--out", out],
        cwd=tmp_path,
    )
    assert p.returncode == 0, p.stderr
    assert {f.name for f in out.iterdir()} == {
        "visually_identical.gif",
        "visually_identical_obs.png",
        "visually_identical_summary.json",
    }
    meta = json.loads((out / "visually_identical_summary.json").read_text())
    assert meta["steps"] == 2 and list(meta["runs"]) == ["patch=none"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--steps", "0"], "--steps must be >= 1, got 0"),
        (["--patches", "corner"], "invalid choice: 'corner'"),
        (["--render-size", "8"], "--render-size must be in [16, 2048], got 8"),
    ],
)
def test_demo_bad_values_one_line_exit_2(tmp_path, args, message):
    p = _run(["envs.demo", *args, "--out", str(tmp_path)], cwd=tmp_path)
    assert p.returncode == 2
    assert message in p.stderr and p.stderr.count("\n") == 1
    assert p.stderr.startswith("python -m envs.demo: error: ")


def test_env_speed_reports_reset_time_for_each_scenario(tmp_path, capsys):
    out = tmp_path / "speed.json"
    argv = ["--steps", "10", "--resets", "3", "--skip-vector", "--skip-oracle", "--json", str(out)]
    res = env_speed.run(parse_config(env_speed.SpeedConfig, argv))
    assert set(res["scenarios"]) == {"visually_identical", "household"}
    for r in res["scenarios"].values():
        assert r["reset"]["reset_ms_median"] > 0 and r["single"]["steps_per_s"] > 0
    assert json.loads(out.read_text())["steps"] == 10
    text = capsys.readouterr().out
    assert text.count("  reset ") == 2
    assert env_speed.main(["--steps", "5"]) == 2
    assert "env_speed: error: --steps must be >= 10, got 5" in capsys.readouterr().err
