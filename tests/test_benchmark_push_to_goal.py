"""push_to_goal benchmark: statistics, refusals before any episode, output, pairing, cache and
resume (interruption, failed final write, code version), running as a script from anywhere."""

import csv
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("envs")
import benchmarks.arms as arms
import benchmarks.common as common
import benchmarks.provenance as provenance
import benchmarks.push_to_goal as ptg
import benchmarks.stats as bstats
from controller.planner_configs import (
    PLANNER_CONFIGS,
    CEMConfig,
    MPPIConfig,
    RandomShootingConfig,
)
from controller.planners import make_planner

stats = pytest.importorskip("scipy.stats")
ROOT = Path(__file__).resolve().parents[1]
SHORT = [
    "--predictor", "heuristic", "random", "--episodes", "2", "--max-steps", "6",
    "--suite", "reach",
]  # fmt: skip


def test_wilson_interval_reference_values():
    for k, n in ((7, 10), (0, 10), (10, 10), (3, 40)):
        ref = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        lo, hi = bstats.wilson_interval(k, n)
        assert lo == pytest.approx(ref.low, abs=1e-9) and hi == pytest.approx(ref.high, abs=1e-9)
    assert bstats.wilson_interval(0, 0) == (0.0, 1.0)
    # Exact at the ends (round-off put the upper bound of 10/10 at 0.9999999999999999 below
    # the rate, and the plot's error bars went negative).
    assert bstats.wilson_interval(10, 10)[1] == 1.0 and bstats.wilson_interval(0, 10)[0] == 0.0
    for k in range(11):
        lo, hi = bstats.wilson_interval(k, 10)
        assert lo <= k / 10 <= hi
    ref = stats.binomtest(7, 10).proportion_ci(confidence_level=0.9, method="wilson")
    assert bstats.wilson_interval(7, 10, level=0.9) == pytest.approx((ref.low, ref.high), abs=1e-9)


def test_plot_survives_intervals_that_end_at_the_rate(tmp_path):
    summary = {
        "visually_identical/reach": {
            "oracle": {"success_rate": 1.0, "success_ci": [0.72, 1.0 - 1e-16]}
        }
    }
    eps = [{"scenario": "visually_identical", "suite": "reach", "predictor": "oracle",
            "pos_err_m": 0.01, "yaw_err_deg": 3.0}]  # fmt: skip
    path = ptg.plot_summary(summary, eps, tmp_path)
    assert path == tmp_path / "push_to_goal.png" and path.stat().st_size > 1000
    assert [p.name for p in tmp_path.iterdir()] == ["push_to_goal.png"]  # no temporary left


def test_mean_ci_is_the_student_t_interval():
    x = [1.0, 2.5, 2.0, 4.0, 3.5]
    m, lo, hi = bstats.mean_ci(x)
    ref = stats.t.interval(0.95, len(x) - 1, loc=np.mean(x), scale=stats.sem(x))
    assert m == pytest.approx(2.6) and (lo, hi) == pytest.approx(ref, rel=1e-12)
    # Two values: the t quantile with 1 degree of freedom is 12.71, not the normal 1.96.
    m, lo, hi = bstats.mean_ci([0.0, 2.0])
    assert hi - m == pytest.approx(12.706204736174707 * 1.0, rel=1e-9)
    assert np.isnan(bstats.mean_ci([1.0])[1]) and np.isnan(bstats.mean_ci([])[0])


def _refused(argv, capsys, *, cache=None):
    rc = ptg.main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.count("\n") == 1 and err.startswith("push_to_goal: error: "), err
    if cache is not None:
        assert not list(Path(cache).glob("*.jsonl"))  # no episode ran
    return err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--population", "0"], "--population 0: allowed is an integer >= 2 (cem needs >= 2"),
        (["--population", "1"], "--population 1: allowed is an integer >= 2 (cem needs >= 2"),
        (
            ["--planner", "mppi", "--predictor", "oracle", "--population", "1"],
            "--population 1: allowed is an integer >= 2 (mppi needs >= 2",
        ),
        (
            ["--predictor", "oracle", "oracle-rs", "--population", "1"],
            "(cem and random_shooting need >= 2",
        ),
        (["--scenario", "household", "--patches", "center"], "--patches center: friction "),
        (["--predictor", "nonsense"], "--predictor 'nonsense': not one of oracle, oracle-blind"),
        (
            ["--scenario", "household", "--predictor", "oracle-blind"],
            "--predictor oracle-blind: information brackets plan on a copy",
        ),
        (["--episodes", "0"], "--episodes must be >= 1, got 0"),
        (["--device", "tpu9"], "--device 'tpu9'; allowed: auto, cpu, cuda, cuda:N"),
    ],
)
def test_bad_arguments_are_refused(argv, message, capsys):
    assert message in _refused(argv, capsys)


def test_population_minimum_is_what_each_planner_needs():
    # Each planner config's minimum runs through the benchmark; one less is refused with the
    # benchmark's message, which names the value and the planners' minimum.
    for planner, plan_cls in PLANNER_CONFIGS.items():
        need = plan_cls.MIN_POPULATION
        spec = "oracle-rs" if planner == "random_shooting" else "oracle"
        plan = common.PlannerOptions(name=planner, population=need)
        cfg = common.BenchConfig(predictor=[spec], planner=plan)
        p = make_planner(cfg.planner_config(spec))
        res = p.plan(lambda c: {}, lambda preds, c: (c**2).sum((1, 2)))
        assert res.actions.shape == (5, 2)
        bad = common.PlannerOptions(name=planner, population=need - 1)
        with pytest.raises(ValueError, match=rf"--population {need - 1}: allowed is an integer"):
            common.BenchConfig(predictor=[spec], planner=bad)
        with pytest.raises(ValueError, match=rf"population={need - 1}: allowed is an integer"):
            bad.config(model=False)  # the typed config refuses it itself
    # Random shooting alone (oracle-rs) accepts 1 (it scores population x iterations).
    one = common.BenchConfig(predictor=["oracle-rs"], planner=common.PlannerOptions(population=1))
    assert one.planner_config("oracle-rs") == RandomShootingConfig(horizon=5, population=2)


def _cem(population: int, elites: int, iterations: int = 2) -> CEMConfig:
    return CEMConfig(horizon=5, population=population, elites=elites, iterations=iterations)


@pytest.mark.parametrize(
    ("argv", "oracle", "model", "oracle_rs"),
    [
        # The default run: the oracles at K = 24, the world models at 64 (elites K // 6).
        ([], _cem(24, 4), _cem(64, 10), RandomShootingConfig(horizon=5, population=48)),
        # --quick: every arm at 16 (elites at least 2).
        (["--quick"], _cem(16, 2), _cem(16, 2), RandomShootingConfig(horizon=5, population=32)),
        # --full: the oracles at the models' budget.
        (["--full"], _cem(64, 10), _cem(64, 10), RandomShootingConfig(horizon=5, population=128)),
        # An explicit budget reaches every arm; random shooting gets population x iterations.
        (
            ["--population", "30", "--iterations", "3", "--horizon", "4"],
            CEMConfig(horizon=4, population=30, elites=5, iterations=3),
            CEMConfig(horizon=4, population=30, elites=5, iterations=3),
            RandomShootingConfig(horizon=4, population=90),
        ),
        (
            ["--planner", "mppi"],
            MPPIConfig(horizon=5, population=24, iterations=2),
            MPPIConfig(horizon=5, population=64, iterations=2),
            RandomShootingConfig(horizon=5, population=48),
        ),
    ],
)
def test_bench_config_builds_the_planner_configs_of_each_arm(argv, oracle, model, oracle_rs):
    cfg = ptg.parse_args(["--predictor", "oracle", "oracle-rs", "heuristic", *argv])
    assert cfg.planner_config("oracle") == cfg.planner_config("oracle-blind") == oracle
    assert cfg.planner_config("svg-latent") == cfg.planner_config("runs/x/best") == model
    # a head arm plans its trained horizon (10) with perturbations held 2 steps, whatever
    # --horizon says; the budget is the world models'
    head = dataclasses.replace(model, horizon=10, action_repeat=2)
    assert cfg.planner_config("svg") == cfg.planner_config("spots") == head
    assert cfg.planner_config("oracle-rs") == oracle_rs
    ctrl = common.make_controller("oracle", cfg, seed=3)  # what the controller plans with
    assert ctrl.planner.config == dataclasses.replace(oracle, seed=3)
    rs = common.make_controller("oracle-rs", cfg, seed=3)
    assert rs.planner.config == dataclasses.replace(oracle_rs, seed=3) and rs.config.prior is None


def test_planner_flags_and_defaults_are_the_benchmarks(capsys):
    with pytest.raises(SystemExit):
        ptg.parse_args(["--help"])
    text = capsys.readouterr().out
    for flag, default in (
        ("--planner {cem,mppi,random_shooting}", "MPC planner (default: cem)"),
        ("--horizon HORIZON", "planning horizon (steps) (default: 5)"),
        ("--iterations ITERATIONS", "planner iterations per step (default: 2)"),
        ("--population POPULATION", "(default 24 oracle, 64 models and full, quick 16)"),
    ):
        assert flag in text and default in " ".join(text.split()), (flag, default)
    assert common.BenchConfig().planner == common.PlannerOptions("cem", 5, None, 2)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this torch has CUDA")
def test_cuda_device_on_cpu_torch_is_refused(capsys):
    err = _refused(["--device", "cuda:0"], capsys)
    assert "--device cuda:0: CUDA is not available" in err


def test_unwritable_outputs_are_refused_before_any_episode(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(ptg, "make_tasks", _no_episodes)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    cache = tmp_path / "cache"
    base = [*SHORT, "--cache-dir", str(cache)]
    for flag, path, message in (
        ("--json", blocker / "r.json", f"--json {blocker / 'r.json'}: cannot write there"),
        ("--csv", tmp_path, f"--csv {tmp_path}: is a directory"),
        ("--plots", blocker, f"--plots {blocker}: exists and is not a directory"),
        ("--gif", blocker / "g", f"--gif {blocker / 'g'}: cannot write there"),
    ):
        assert message in _refused([*base, flag, str(path)], capsys, cache=cache)
    err = _refused([*SHORT, "--cache-dir", str(blocker)], capsys)
    assert f"--cache-dir {blocker}: exists and is not a directory" in err


def _no_episodes(*a, **k):
    raise AssertionError("an episode was prepared before the preflight checks")


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    import worldmodel as wm
    from worldmodel.checkpoint import save
    from worldmodel.data import Normalizer

    torch.manual_seed(0)
    model = wm.make_model("spots", preset="small")
    norm = Normalizer(
        [1.0, 0.5, 0.5], [-0.2, -0.3, 0.0, -1, -1, -1, -1], [0.25, 0.3, 0.05, 1, 1, 1, 1]
    )
    d = tmp_path_factory.mktemp("ck") / "spots_small"
    save(d, model, norm)
    return d


def test_bad_checkpoints_are_refused_naming_them(ckpt, tmp_path, capsys, monkeypatch):
    import shutil

    monkeypatch.setattr(ptg, "make_tasks", _no_episodes)
    bad = tmp_path / "bad"
    shutil.copytree(ckpt, bad)
    w = bad / "model.safetensors"
    data = bytearray(w.read_bytes())
    data[-10] ^= 0xFF  # one flipped bit of a weight
    w.write_bytes(bytes(data))
    cache = tmp_path / "cache"
    argv = ["--predictor", "heuristic", str(bad), "--cache-dir", str(cache)]
    err = _refused(argv, capsys, cache=cache)
    assert f"checkpoint {bad}: model.safetensors is corrupted" in err
    # Mismatched: this model has no trained pose readout, so it cannot plan in fast mode.
    err = _refused([*argv[:1], str(ckpt), *argv[3:], "--mode", "fast"], capsys, cache=cache)
    assert f"checkpoint {ckpt}: mode='fast' needs a checkpoint with a trained" in err


def test_cache_key_covers_config_checkpoints_and_code_version():
    cfg = common.BenchConfig(predictor=["heuristic"])
    k = ptg.cache_key(cfg, {}, "git:abc")
    assert k == ptg.cache_key(common.BenchConfig(predictor=["heuristic"], workers=1), {}, "git:abc")
    assert k == ptg.cache_key(
        common.BenchConfig(predictor=["heuristic"], json=Path("x")), {}, "git:abc"
    )
    assert k != ptg.cache_key(cfg, {}, "git:abc+dirty:0123")
    assert k != ptg.cache_key(common.BenchConfig(predictor=["heuristic"], seed=1), {}, "git:abc")
    assert k != ptg.cache_key(cfg, {"ck": {"model.safetensors": "00"}}, "git:abc")


def test_code_version_git_and_fallback(monkeypatch):
    v = provenance.code_version()
    assert v.startswith("git:") and len(v.split("+")[0]) == 4 + 40

    def no_git(*a, **k):
        raise FileNotFoundError("git")

    monkeypatch.setattr(provenance.subprocess, "run", no_git)
    from importlib.metadata import version

    assert provenance.code_version() == f"package:{version('spots-mpc')}"


def test_code_key_ignores_docs_commits_but_not_code_changes(tmp_path):
    import subprocess

    def git(*args):
        subprocess.run(
            ["git", "-c", "user.name=t", "-c", "user.email=t@t", *args],
            cwd=tmp_path, check=True, capture_output=True,
        )  # fmt: skip

    (tmp_path / "envs").mkdir()
    (tmp_path / "envs" / "a.py").write_text("x = 1\n")
    (tmp_path / "README.md").write_text("docs\n")
    git("init", "-q")
    git("add", ".")
    git("commit", "-qm", "one")
    key, version = provenance.code_key(tmp_path), provenance.code_version(tmp_path)
    assert key.startswith("code:") and version.startswith("git:")
    (tmp_path / "README.md").write_text("more docs\n")
    git("commit", "-qam", "docs only")
    assert provenance.code_key(tmp_path) == key  # the cache survives a docs commit
    assert provenance.code_version(tmp_path) != version  # the provenance names the new commit
    (tmp_path / "envs" / "a.py").write_text("x = 2\n")
    dirty = provenance.code_key(tmp_path)
    assert dirty != key and "+dirty:" in provenance.code_version(tmp_path)
    git("commit", "-qam", "code")
    committed = provenance.code_key(tmp_path)
    assert committed not in (key, dirty)
    (tmp_path / "envs" / "new.py").write_text("y = 0\n")  # untracked code counts too
    assert provenance.code_key(tmp_path) != committed


def test_run_writes_json_csv_plot_gif_and_resumes(tmp_path, capsys, monkeypatch):
    out = tmp_path / "r.json"
    cache = tmp_path / "cache"
    argv = [
        *SHORT, "--workers", "1", "--json", str(out), "--csv", str(tmp_path / "r.csv"),
        "--plots", str(tmp_path / "plots"), "--gif", str(tmp_path / "gifs"),
        "--cache-dir", str(cache),
    ]  # fmt: skip
    res = ptg.run(ptg.parse_args(argv))
    text = capsys.readouterr().out
    assert "success (95% CI)" in text and "heuristic" in text
    data = json.loads(out.read_text())
    assert data["config"]["code_version"] == provenance.code_version()
    assert data["config"]["machine"] == provenance.machine_info()  # the plan times' hardware
    s = data["summary"]["visually_identical/reach"]
    assert set(s) == {"heuristic", "random"}
    for key in (
        "success_rate", "success_ci", "reached_rate", "pos_err_cm", "pos_err_cm_ci", "yaw_err_deg",
        "yaw_err_deg_ci", "slip_per_episode", "plan_ms_median", "plan_ms_p95",
        "filter_interventions",
    ):  # fmt: skip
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
    assert (tmp_path / "gifs" / "visually_identical__reach__random.gif").exists()
    # The cache: one file named by the key, one line per episode.
    (file,) = cache.glob("*.jsonl")
    assert len(file.read_text().splitlines()) == 4
    assert data["config"]["cache"] == str(file)
    # Resume: a rerun with the same config and code runs no episode.
    monkeypatch.setattr(ptg, "run_job", _no_episodes)
    again = ptg.run(ptg.parse_args(argv))
    assert len(file.read_text().splitlines()) == 4
    assert again["summary"] == res["summary"]
    assert "resuming: 4 episodes cached" in capsys.readouterr().out


def test_interrupted_or_failed_run_loses_no_episode(tmp_path, capsys, monkeypatch):
    cache = tmp_path / "cache"
    argv = [*SHORT, "--workers", "1", "--cache-dir", str(cache), "--json", str(tmp_path / "r.json")]
    real = ptg.run_job
    calls = []

    def interrupt_after_two(job, cfg):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append((job["predictor"], job["episode"]))
        return real(job, cfg)

    monkeypatch.setattr(ptg, "run_job", interrupt_after_two)
    assert ptg.main(argv) == 130
    err = capsys.readouterr().err
    assert "push_to_goal: interrupted, rerun the same command to resume" in err
    assert "Traceback" not in err
    (file,) = cache.glob("*.jsonl")
    assert len(file.read_text().splitlines()) == 2
    # The rerun runs only the two missing episodes; then the final write fails (disk full).
    calls.clear()
    monkeypatch.setattr(ptg, "run_job", lambda job, cfg: calls.append(1) or real(job, cfg))

    def disk_full(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ptg, "write_json", disk_full)
    with pytest.raises(OSError, match="No space left"):
        ptg.run(ptg.parse_args(argv))
    assert len(calls) == 2 and len(file.read_text().splitlines()) == 4
    # ... and after the failed write nothing runs again.
    monkeypatch.undo()
    monkeypatch.setattr(ptg, "run_job", _no_episodes)
    assert len(ptg.run(ptg.parse_args(argv))["episodes"]) == 4


def test_no_sys_path_edits_in_benchmarks_and_their_tests():
    files = [*ROOT.glob("benchmarks/*.py"), *ROOT.glob("tests/test_benchmark_*.py")]
    owned = [f for f in files if f.name != "env_speed.py"]  # the env engineer's benchmark
    assert len(owned) >= 8
    for f in owned:
        if f == Path(__file__):
            continue
        assert "sys.path" not in f.read_text().replace("``sys.path``", ""), f


def _script(args, cwd, **kw):
    env = {**os.environ, "MUJOCO_GL": "egl"}
    env.pop("PYTHONPATH", None)
    return subprocess.run(
        [sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, **kw
    )


def test_runs_as_a_script_and_as_a_module_from_any_directory(tmp_path):
    r = _script([str(ROOT / "benchmarks" / "push_to_goal.py"), "--help"], tmp_path)
    assert r.returncode == 0 and "--cache-dir" in r.stdout, r.stderr
    r = _script(["-m", "benchmarks.push_to_goal", "--population", "0"], tmp_path)
    assert r.returncode == 2
    assert r.stderr == (
        "push_to_goal: error: --population 0: allowed is an integer >= 2 (cem needs >= 2; omit "
        "it for the default) (see --help)\n"
    )


def test_ctrl_c_ends_with_one_line_and_exit_130(tmp_path):
    env = {**os.environ, "MUJOCO_GL": "egl"}
    argv = [
        sys.executable, "-m", "benchmarks.push_to_goal", "--predictor", "oracle",
        "--episodes", "4", "--workers", "2", "--population", "8", "--cache-dir", str(tmp_path),
        "--suite", "reach",
    ]  # fmt: skip
    # Started with SIGINT ignored, as a shell's background job (CI's, nohup's) is: Python then
    # installs no handler of its own, so only the benchmark's handles the signal, and it must be
    # in place once the progress bar shows (it was not, and an early Ctrl-C was dropped).
    ignore = lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)  # noqa: E731
    p = subprocess.Popen(argv, cwd=tmp_path, env=env, stderr=subprocess.PIPE, text=True,
                         preexec_fn=ignore)  # fmt: skip
    seen = ""
    while "push_to_goal episodes" not in seen:  # the progress bar: episodes are running
        ch = p.stderr.read(1)
        assert ch, seen
        seen += ch
    p.send_signal(signal.SIGINT)
    rest = p.stderr.read()
    assert p.wait(timeout=60) == 130, rest
    assert "push_to_goal: interrupted, rerun the same command to resume" in rest
    assert "Traceback" not in seen + rest and "KeyboardInterrupt" not in seen + rest


def test_household_alone_needs_no_patches_and_config_is_not_mutated():
    from benchmarks.push_to_goal import parse_args

    cfg = parse_args(["--scenario", "household"])
    assert cfg.patches is None  # what the user gave stays; defaults are derived
    vi = parse_args([])
    assert vi.patches is None and vi.patch_cycle == [
        "corner_fl",
        "corner_fr",
        "corner_bl",
        "corner_br",
    ]
    assert dataclasses.replace(cfg) == cfg  # rebuilding the config passes its own checks


def test_brackets_and_idle_run_on_the_same_paired_episodes(tmp_path):
    from benchmarks.push_to_goal import main

    out = tmp_path / "r.json"
    argv = ["--predictor", "oracle-blind", "oracle-mirror", "idle", "--episodes", "1"]
    argv += ["--population", "4", "--iterations", "1", "--max-steps", "3", "--json", str(out)]
    argv += ["--cache-dir", str(tmp_path / "cache"), "--suite", "reach"]
    assert main(argv) == 0
    res = json.loads(out.read_text())
    eps = res["episodes"]
    assert sorted({e["predictor"] for e in eps}) == ["idle", "oracle-blind", "oracle-mirror"]
    assert len({json.dumps([e["seed"], e["start"], e["goal"]]) for e in eps}) == 1  # paired
    idle = next(e for e in eps if e["predictor"] == "idle")
    start_err = np.linalg.norm(np.subtract(idle["start"][:2], idle["goal"][:2]))
    assert idle["pos_err_m"] == pytest.approx(start_err, abs=1e-3)  # the box did not move
    assert not idle["success"] and idle["steps"] == 3


def test_mcnemar_is_the_exact_two_sided_binomial_on_discordant_pairs():
    from math import comb

    a = [True] * 9 + [False] * 3 + [True] * 5 + [False] * 3
    b = [False] * 9 + [True] * 3 + [True] * 5 + [False] * 3
    t = bstats.mcnemar(a, b)
    assert (t["n"], t["a_only"], t["b_only"]) == (20, 9, 3)
    ref = min(1.0, 2 * sum(comb(12, k) for k in range(4)) / 2**12)  # 0.146
    assert t["p_value"] == pytest.approx(ref, rel=1e-12)
    assert bstats.mcnemar([True, False], [True, False])["p_value"] == 1.0
    assert bstats.mcnemar([True] * 8, [False] * 8)["p_value"] == pytest.approx(2 / 2**8)
    with pytest.raises(ValueError, match="equal lengths, got 2 and 1"):
        bstats.mcnemar([True, False], [True])


def test_paired_tests_cover_every_pair_on_shared_episodes():
    recs = [
        {"predictor": p, "episode": e, "success": s}
        for p, res in (("oracle", [1, 1, 1, 0]), ("random", [0, 0, 1, 0]), ("idle", [0, 0, 0]))
        for e, s in enumerate(res)
    ]
    out = bstats.paired_tests(recs, ["oracle", "random", "idle"])
    assert list(out) == ["oracle vs random", "oracle vs idle", "random vs idle"]
    assert out["oracle vs random"] == {"n": 4, "a_only": 2, "b_only": 0, "p_value": 0.5}
    assert out["random vs idle"]["n"] == 3  # only the episodes both ran


def test_unknown_or_mismatched_suites_are_refused(capsys):
    err = _refused(["--suite", "everest"], capsys)
    assert "suite='everest'; allowed: " in err and "reach" in err


def test_goal_ghost_outline_frames_the_object_and_is_drawn(vi_env, tmp_path):
    from matplotlib.path import Path as Polygon
    from PIL import Image

    from envs.catalog import marker_mask

    obs, info = vi_env.reset(seed=0, options={"object_pose": (0.02, -0.03, 0.4)})
    outline = ptg.goal_outline_px(vi_env, info["object_pose"])  # the object's own pose
    assert len(outline) == 4
    poly = Polygon(outline)
    for which in ("a", "b"):
        v, u = np.nonzero(marker_mask(obs["image"], which))
        assert len(u) and poly.contains_points(np.c_[u, v]).all()  # markers inside the outline
    frames = np.stack([obs["image"]] * 2)
    ptg.write_gif(frames, tmp_path / "plain.gif")
    ptg.write_gif(frames, tmp_path / "ghost.gif", outline)
    plain = np.asarray(Image.open(tmp_path / "plain.gif").convert("RGB"))
    ghost = np.asarray(Image.open(tmp_path / "ghost.gif").convert("RGB"))
    assert plain.shape == ghost.shape == (256, 256, 3)
    changed = np.any(plain != ghost, axis=-1)
    assert 100 < changed.sum() < 5000  # a thin outline, not a filled box


def test_default_run_is_the_turn_suites_with_their_brackets():
    cfg = common.BenchConfig()
    assert cfg.scenario == ["visually_identical"]
    assert cfg.suites_for("visually_identical") == cfg.suites() == ["turn", "turn-long-occluded"]
    assert cfg.suites_for("household") == ["reach"]
    # each suite with its own occlusion and rule; the reporting run has both suites too
    assert cfg.suite_settings("turn") == ({}, "reached", None)
    occluded = {"occlusion": "after_contact", "occlusion_steps": None}
    assert cfg.suite_settings("turn-occluded") == (occluded, "final", None)
    assert common.BenchConfig(full=True).suites() == ["turn", "turn-occluded",
                                                      "turn-long-occluded"]  # fmt: skip
    assert cfg.suite_settings("turn-long-occluded") == (occluded, "final", None)
    assert ptg.parse_args(["--suite", "turn"]).suites() == ["turn"]
    assert cfg.predictor == [
        "oracle-primitive", "oracle-primitive-blind", "heuristic", "random", "idle",
        "svg-primitive", "spots-primitive",
    ]  # fmt: skip
    assert cfg.mode == "fast"  # the shipped checkpoints plan in the real-time mode
    assert cfg.max_steps is None  # each task's budget


def test_full_run_config():
    cfg = common.BenchConfig(full=True)
    assert cfg.episodes == 100 and "oracle-mirror" in cfg.predictor
    # the vision-only bracket of turn-occluded, and every RL baseline with its taxels zeroed
    assert "oracle-vision" in cfg.predictor
    assert {"rl:sac", "rl:sac+anaesthetised", "rl:tqc+anaesthetised"} <= set(cfg.predictor)
    primitive = {"oracle-primitive", "oracle-primitive-blind", "oracle-primitive-vision",
                 "oracle-primitive-touch"}  # fmt: skip
    assert primitive <= set(cfg.predictor)  # the brackets planned over push primitives
    heads = {"vision-primitive", "svg-primitive", "spots-primitive", "vision-touch-primitive"}
    assert heads <= set(cfg.predictor)  # and the head arms planned over them
    household = common.BenchConfig(full=True, scenario=["household"]).predictor
    patch = {"oracle-blind", "oracle-mirror", "oracle-vision", "oracle-vision-touch"}
    assert not {*patch, *primitive, *heads} & set(household)
    with pytest.raises(ValueError, match="oracle-primitive: push primitives are laid out on the"):
        common.BenchConfig(predictor=["oracle-primitive"], scenario=["household"])
    assert cfg.planner_config("oracle").population == 64
    assert common.BenchConfig().planner_config("oracle").population == 24
    with pytest.raises(ValueError, match="--quick and --full exclude each other"):
        common.BenchConfig(full=True, quick=True)


def test_oracle_repeat_reaches_the_brackets():
    cfg = common.BenchConfig(predictor=["oracle-blind"], oracle_repeat=3)
    ctrl = common.make_controller("oracle-blind", cfg, seed=0)
    assert ctrl.predictor.repeat == 3 and ctrl.predictor.belief == "blind"
    with pytest.raises(ValueError, match="--oracle-repeat must be >= 1, got 0"):
        common.BenchConfig(oracle_repeat=0)


def test_approach_weight_reaches_every_mpc_arm_and_keeps_default_cache_keys():
    BenchConfig, make_controller = common.BenchConfig, common.make_controller
    base = BenchConfig(predictor=["oracle", "heuristic"])
    off = BenchConfig(predictor=["oracle", "heuristic"], approach_weight=0.0)
    assert "approach_weight" not in base.run_config()  # the default keys runs as before
    assert off.run_config()["approach_weight"] == 0.0
    assert make_controller("oracle", off, seed=0).config.cost.approach_weight == 0.0
    assert make_controller("oracle", base, seed=0).config.cost.approach_weight == 1.0
    with pytest.raises(ValueError, match="--approach-weight must be >= 0, got -1"):
        BenchConfig(predictor=["oracle"], approach_weight=-1.0)


def test_success_rule_reaches_the_loop_and_keeps_default_cache_keys():
    BenchConfig = common.BenchConfig
    base = BenchConfig(predictor=["heuristic"])
    final = BenchConfig(predictor=["heuristic"], success_rule="final", max_steps=6)
    assert "success_rule" not in base.run_config()  # the default keys runs as before
    assert final.run_config()["success_rule"] == "final"
    assert ptg.parse_args(["--success-rule", "final"]).success_rule == "final"
    # Under "final" every episode runs its whole budget and records whether it ever reached.
    (job,) = [j for j in common.make_tasks("visually_identical", "reach", final)[:1]]
    job = {**job, "scenario": "visually_identical", "predictor": "heuristic", "record": False}
    rec = ptg.run_job(job, dict(final.__dict__))
    assert rec["steps"] == 6 and rec["reached"] is False and rec["success"] is False
    with pytest.raises(SystemExit):
        ptg.parse_args(["--success-rule", "end"])


def test_summary_reached_rate_counts_episodes_ever_within_the_tolerances():
    base = {"pos_err_m": 0.01, "yaw_err_deg": 1.0, "slip_events": 0, "filter_fallbacks": 0,
            "filter_interventions": 0, "steps": 5, "plan_ms": [1.0]}  # fmt: skip
    eps = [
        {**base, "success": True, "reached": True},
        {**base, "success": False, "reached": True},  # reached, then pushed off (final rule)
        {**base, "success": False, "reached": False},
        {**base, "success": True},  # a record from before the field: its success
    ]
    s = bstats.summarise(eps)
    assert s["success_rate"] == 0.5 and s["reached_rate"] == 0.75


# BenchConfig(predictor=["heuristic"]).run_config() as the code gave it before the suites
# carried their occlusion and rule (recorded at da080d3): the cache keys of the runs that leave
# the occlusion and rule to the suites stay what they were.
DEFAULT_RUN_CONFIG = {
    "predictor": ["heuristic"], "scenario": ["visually_identical"], "patches": None,
    "suite": None, "object_set": "unseen", "episodes": 10, "seed": 0, "quick": False,
    "full": False, "max_steps": None,
    "planner": {"name": "cem", "horizon": 5, "population": None, "iterations": 2,
                "action_repeat": None},
    "oracle_repeat": 1, "prior": "none", "prior_policy": None, "mode": "fast", "samples": 1,
    "device": "cpu",
}  # fmt: skip


def test_run_configs_and_cache_keys_of_runs_without_the_new_suite_are_unchanged():
    assert common.BenchConfig(predictor=["heuristic"]).run_config() == DEFAULT_RUN_CONFIG
    turn = ptg.parse_args(["--predictor", "heuristic", "--suite", "turn"]).run_config()
    assert turn == {**DEFAULT_RUN_CONFIG, "suite": ["turn"]}  # today's run, as before
    # the command line's settings key the cache as they did (recorded at da080d3 too) ...
    occ = ["--suite", "turn", "--occlusion", "after_contact", "--success-rule", "final"]
    rc = ptg.parse_args(["--predictor", "heuristic", *occ]).run_config()
    assert {k: rc[k] for k in (*common.OCCLUSION_FIELDS, "success_rule")} == {
        "occlusion": "after_contact", "occlusion_steps": None, "occlusion_p": None,
        "occlusion_burst": None, "success_rule": "final",
    }  # fmt: skip
    # ... the explicit defaults of a suite without occlusion as well (left out)
    explicit = ["--suite", "turn", "--occlusion", "none", "--success-rule", "reached"]
    assert ptg.parse_args(["--predictor", "heuristic", *explicit]).run_config() == turn

    def key(*argv):
        return ptg.cache_key(ptg.parse_args(["--predictor", "heuristic", *argv]), {}, "git:abc")

    # the suite's own settings given again: the same episodes, the same key; any other
    # setting on the occluded suite: another key
    plain = key("--suite", "turn-occluded")
    assert plain == key("--suite", "turn-occluded", "--occlusion", "after_contact",
                        "--success-rule", "final")  # fmt: skip
    assert plain != key("--suite", "turn")
    assert len({plain, key("--suite", "turn-occluded", "--occlusion", "none"),
                key("--suite", "turn-occluded", "--success-rule", "reached"),
                key("--suite", "turn-occluded", "--occlusion-steps", "10")}) == 4  # fmt: skip


def test_suite_run_settings_take_the_suites_unless_the_command_line_sets_them():
    srs = common.suite_run_settings
    hidden = {"occlusion": "after_contact", "occlusion_steps": None}
    assert srs("turn-occluded") == (hidden, "final", None)
    assert srs("turn-occluded", "after_contact", success_rule="final").override is None
    # only the frames given: the suite's mode for 10 frames
    ten = srs("turn-occluded", occlusion_steps=10)
    assert ten.env_kwargs == {"occlusion": "after_contact", "occlusion_steps": 10}
    assert ten.override == (
        "suite turn-occluded: the command line's occlusion after_contact (occlusion_steps=10) "
        "replaces the suite's after_contact (occlusion_steps=None)"
    )
    both = srs("turn-occluded", "none", success_rule="reached")
    assert both == ({}, "reached", (
        "suite turn-occluded: the command line's occlusion none replaces the suite's "
        "after_contact (occlusion_steps=None); its success rule reached replaces the suite's final"
    ))  # fmt: skip
    # a suite that leaves the camera on: settings on top of it are no override to report
    assert srs("turn", "dropout", success_rule="final") == (
        {"occlusion": "dropout", "occlusion_p": 0.1, "occlusion_burst": 5}, "final", None,
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"occlusion_steps applies to occlusion='after_contact' "
                       r"only, got occlusion_steps=10 with occlusion='none' \(occlusion 'none' is "
                       r"suite turn's\)"):  # fmt: skip
        srs("turn", occlusion_steps=10)
    with pytest.raises(ValueError, match=r"success_rule='end'; allowed: \('reached', 'final'\)"):
        srs("turn", success_rule="end")
    # a run's suites that disagree on the env options have no one env_kwargs()
    cfg = common.BenchConfig(predictor=["heuristic"])
    assert cfg.env_kwargs("turn") == {} and cfg.env_kwargs("turn-occluded") == hidden
    with pytest.raises(ValueError, match="the suites turn, turn-long-occluded run with different"):
        cfg.env_kwargs()


def _spy_episodes(monkeypatch, module):
    """Wrap ``module.run_episode``: records per episode its keyword arguments and, per step,
    (info["occluded"], info["contact"], the frame's pixel std)."""
    real, seen = module.run_episode, []

    def spy(env, ctrl, **kw):
        steps = []
        seen.append({"env": env, "kw": kw, "steps": steps})
        observe = ctrl.observe

        def observing(obs, info):
            steps.append((bool(info["occluded"]), bool(info["contact"]),
                          float(np.asarray(obs["image"]).std())))  # fmt: skip
            return observe(obs, info)

        ctrl.observe = observing
        return real(env, ctrl, **kw)

    monkeypatch.setattr(module, "run_episode", spy)
    return seen


def test_the_occluded_suite_hides_the_camera_after_contact_and_judges_the_last_step(
    tmp_path, capsys, monkeypatch
):
    seen = _spy_episodes(monkeypatch, ptg)
    # --seed 7: the heuristic's first contact on this task is at step 13 of 18
    argv = ["--suite", "turn-occluded", "--episodes", "1", "--max-steps", "18", "--predictor",
            "heuristic", "--seed", "7", "--workers", "1", "--json", str(tmp_path / "r.json"),
            "--csv", str(tmp_path / "r.csv"), "--cache-dir", str(tmp_path / "cache")]  # fmt: skip
    ptg.run(ptg.parse_args(argv))
    assert "the command line" not in capsys.readouterr().out  # the suite's own settings
    data = json.loads((tmp_path / "r.json").read_text())
    hidden = {"occlusion": "after_contact", "occlusion_steps": None}
    assert data["config"]["suite_settings"] == {
        "visually_identical/turn-occluded": {"env_kwargs": hidden, "success_rule": "final"}
    }
    (ep,) = data["episodes"]
    assert (ep["suite"], ep["env_kwargs"], ep["success_rule"]) == ("turn-occluded", hidden, "final")
    assert ep["steps"] == 18 and not ep["reached"]
    with (tmp_path / "r.csv").open() as f:
        (row,) = csv.DictReader(f)
    assert json.loads(row["env_kwargs"]) == hidden and row["success_rule"] == "final"
    (run,) = seen
    assert run["kw"]["success_rule"] == "final" and run["env"].unwrapped.occlusion.mode == (
        "after_contact"
    )
    occluded, contact, spread = zip(*run["steps"], strict=True)
    first = contact.index(True)
    assert first == 13 and len(occluded) == 18
    # seen up to the first contact, hidden from its frame to the end: one grey plate
    assert occluded == (False,) * first + (True,) * (18 - first)
    assert min(spread[:first]) > 40 and max(spread[first:]) == 0.0


def test_the_command_line_replaces_a_suites_settings_with_one_printed_line(tmp_path, capsys):
    argv = ["--suite", "turn-occluded", "--occlusion", "none", "--success-rule", "reached",
            "--episodes", "1", "--max-steps", "2", "--predictor", "heuristic", "--workers", "1",
            "--json", str(tmp_path / "r.json"), "--cache-dir", str(tmp_path / "cache")]  # fmt: skip
    cfg = ptg.parse_args(argv)
    ptg.run(cfg)
    out = capsys.readouterr().out
    line = ("suite turn-occluded: the command line's occlusion none replaces the suite's "
            "after_contact (occlusion_steps=None); its success rule reached replaces the "
            "suite's final")  # fmt: skip
    assert out.count(line) == 1, out
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["config"]["suite_settings"]["visually_identical/turn-occluded"] == {
        "env_kwargs": {}, "success_rule": "reached",
    }  # fmt: skip
    assert (data["config"]["occlusion"], data["config"]["success_rule"]) == ("none", "reached")
    ep = data["episodes"][0]
    assert (ep["env_kwargs"], ep["success_rule"], ep["steps"]) == ({}, "reached", 2)


def test_the_default_suites_are_two_groups_in_tables_json_plots_gifs_and_pairing(tmp_path, capsys):
    argv = ["--predictor", "heuristic", "random", "--episodes", "1", "--max-steps", "2",
            "--workers", "1", "--json", str(tmp_path / "r.json"), "--plots", str(tmp_path / "p"),
            "--gif", str(tmp_path / "g"), "--cache-dir", str(tmp_path / "cache")]  # fmt: skip
    res = ptg.run(ptg.parse_args(argv))
    out = capsys.readouterr().out
    groups = ["visually_identical/turn", "visually_identical/turn-long-occluded"]
    assert [g for g in groups if f"## {g}" in out] == groups
    assert list(res["summary"]) == list(res["paired"]) == groups
    for g in groups:
        assert set(res["summary"][g]) == {"heuristic", "random"}
        assert res["paired"][g]["heuristic vs random"]["n"] == 1  # paired within the group
    eps = res["episodes"]
    assert [(e["suite"], e["predictor"]) for e in eps] == [
        ("turn", "heuristic"), ("turn", "random"),
        ("turn-long-occluded", "heuristic"), ("turn-long-occluded", "random"),
    ]  # fmt: skip
    # each group's own tasks (turn-long's longer pushes), run with each suite's own settings
    assert eps[0]["goal"] != eps[2]["goal"] and abs(eps[2]["task_yaw_change_deg"]) >= 60
    assert [(e["env_kwargs"].get("occlusion"), e["success_rule"]) for e in eps] == [
        (None, "reached"), (None, "reached"),
        ("after_contact", "final"), ("after_contact", "final"),
    ]  # fmt: skip
    gifs = {p.name for p in (tmp_path / "g").iterdir()}
    assert gifs == {f"visually_identical__{su}__{p}.gif" for su in ("turn", "turn-long-occluded")
                    for p in ("heuristic", "random")}  # fmt: skip
    from PIL import Image

    with Image.open(tmp_path / "p" / "push_to_goal.png") as png:  # one row of panels per group
        assert png.size[1] == round(3.6 * len(groups) * 110)


def test_unseen_frames_reach_the_heads_and_key_the_cache_only_when_set():
    cfg = common.BenchConfig(predictor=["svg"], unseen_frames="predict")
    ctrl = common.make_controller("svg", cfg, seed=0)
    assert ctrl.predictor.tracker.unseen == "predict"
    assert cfg.run_config()["unseen_frames"] == "predict"
    default = common.BenchConfig(predictor=["svg"])
    assert "unseen_frames" not in default.run_config()  # cache keys as before the option
    assert common.make_controller("svg", default, seed=0).predictor.tracker.unseen == "hold"
    assert common.make_controller("svg", default, seed=0).predictor.carry
    stale = common.BenchConfig(predictor=["svg"], head_carry=False, unseen_frames="filter")
    pred = common.make_controller("svg", stale, seed=0).predictor
    assert not pred.carry and pred.tracker.unseen == "filter"
    assert stale.run_config()["head_carry"] is False and "head_carry" not in default.run_config()
    assert ptg.parse_args(["--no-head-carry"]).head_carry is False


def test_a_head_finds_the_world_models_its_record_names(tmp_path):
    """head_world_models resolves the recorded checkpoint (a shipped name or a directory), and
    the block's name for heads recorded before the checkpoint was."""
    spots = arms.CHECKPOINTS / "spots"
    ident = json.loads((spots / "config.json").read_text())["checkpoint_id"]
    head = arms.CHECKPOINTS / "heads" / "spots"
    meta = json.loads((head / "config.json").read_text())
    for record, want in (
        ({"checkpoint": "spots", "checkpoint_id": ident}, spots),
        ({"checkpoint": str(tmp_path / "wm" / "spots"), "checkpoint_id": ident},
         tmp_path / "wm" / "spots"),
        ("checkpoints/spots", spots),  # an old record: the block's name
    ):  # fmt: skip
        d = tmp_path / "head"
        shutil.rmtree(d, ignore_errors=True)
        shutil.copytree(head, d)
        meta["extra"]["world_models"] = {"spots": record}
        (d / "config.json").write_text(json.dumps(meta))
        assert common.head_world_models(d) == {"spots": want}


def test_household_runs_put_the_household_checkpoints_in_the_model_arms(tmp_path, monkeypatch):
    """A household-only run's model arms are MPC on checkpoints/household/<name> (latent
    rollouts); the box heads' arms without a household twin are left out."""
    from benchmarks import arms

    shipped = tmp_path / "checkpoints"
    for name in ("svg", "spots"):
        (shipped / "household").mkdir(parents=True, exist_ok=True)
        (shipped / "household" / name).symlink_to(arms.CHECKPOINTS / name)
    (shipped / "heads").symlink_to(arms.CHECKPOINTS / "heads")  # the box arms' heads
    monkeypatch.setattr(arms, "CHECKPOINTS", shipped)
    cfg = common.BenchConfig(scenario=["household"])
    assert cfg.predictor == ["oracle", "heuristic", "random", "idle", "household-svg",
                             "household-spots"]  # fmt: skip
    full = common.BenchConfig(scenario=["household"], full=True).predictor
    assert "household-spots-anaesthetised" in full
    assert not {"svg", "spots", "vision", "svg-slip-guard", "spots-anaesthetised"} & set(full)
    ctrl = common.make_controller("household-spots-anaesthetised", cfg, seed=0)
    assert ctrl.predictor.anaesthetised
    assert arms.arm_checkpoint("household-spots") == shipped / "household" / "spots"
    # a run with both scenarios keeps the box arms (one predictor list for every group)
    both = common.BenchConfig(scenario=["visually_identical", "household"]).predictor
    assert "svg" in both and "household-svg" not in both
    # push primitives are laid out on the box's faces: such runs plan per step (CEM) instead
    assert both == ["oracle", "heuristic", "random", "idle", "svg", "spots"]
    assert not any(arms.is_primitive(p) for p in full)
    monkeypatch.setattr(arms, "CHECKPOINTS", tmp_path / "none")
    with pytest.raises(ValueError, match=r"household-svg: its shipped checkpoint .* is missing"):
        common.BenchConfig(scenario=["household"])
