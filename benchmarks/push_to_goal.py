"""Push-to-goal benchmark: closed-loop pushing with each predictor on paired episodes.

    python benchmarks/push_to_goal.py                       # oracles, baselines, SVG, SPOTS
    python benchmarks/push_to_goal.py --predictor oracle runs/spots/best --mode exact
    python -m benchmarks.push_to_goal --quick --json out.json --csv out.csv --plots p --gif g

Every predictor faces the same episodes (initial state, friction patch, goal): goals are made
reachable by simulating a scripted push from the start (``envs.tasks.sample_task``). The
default suites of the box are ``turn`` and ``turn-occluded`` (the same tasks, the camera hidden
from the first contact to the end). An episode succeeds when the env reports success (position
within 2 cm and yaw within 10 deg): under the suite's success rule ``reached`` at any step
within the time limit (it then ends), under ``final`` at the last step of the whole budget.
Each suite brings its occlusion and rule; ``--occlusion*`` and ``--success-rule`` replace them
(with one printed line where they replace a suite's own non-default setting).

Before the first episode every output path is checked writable and every checkpoint is loaded
(integrity checked); a problem is one line naming the path, exit status 2. Every finished
episode is appended to the cache ``<cache-dir>/<key>.jsonl`` (default
``results/.cache/push_to_goal/``), the key being a hash of the run config, the checkpoints and
the code (the git objects of the code paths plus uncommitted changes to them: a docs-only
commit keeps the cache), so an interrupted run (Ctrl-C: exit 130) or a failed final write
loses no episode: rerunning the same command resumes, and edited code never reuses old
episodes.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw
from tqdm import tqdm

from benchmarks.arms import (
    BUILTIN,
    MODEL_ARMS,
    TOUCH_FILTER_ARMS,
    arm_checkpoint,
    head_arm,
    is_head,
    is_policy,
    label,
    policy_dir,
)
from benchmarks.common import (
    BenchConfig,
    get_env,
    group_name,
    head_world_models,
    make_controller,
    make_tasks,
    primitive_continuation,
    touch_model_dir,
)
from benchmarks.provenance import code_key, code_version, machine_info
from benchmarks.stats import paired_tests, summarise
from controller import run_episode
from controller.dynamics import DynamicsPredictor
from controller.predictors import PatchBelief, WorldModelPredictor
from controller.rl import PolicyError, load_policy, policy_files
from core.cli import UsageError, cli_main, parse_config
from core.io import (
    atomic_path,
    check_writable,
    check_writable_dir,
    sha256_bytes,
    write_csv,
    write_json,
)
from envs.video import write_video  # writes to a temporary name, then moves it into place
from worldmodel.checkpoint import CheckpointError, read_meta
from worldmodel.models.dynamics import read_dynamics_meta
from worldmodel.models.touch_step import load_touch_step

PROG = "push_to_goal"
__all__ = ["BenchConfig", "main", "parse_args", "run"]


def parse_args(argv: list[str] | None = None) -> BenchConfig:
    """The run config from the command line (bad values: one line on stderr, exit 2)."""
    return parse_config(BenchConfig, argv, prog=PROG, description=__doc__)


# ------------------------------------------------------------------------------- preflight
def preflight(cfg: BenchConfig) -> dict:
    """Check every output path and load every checkpoint before any episode runs.

    Returns the checkpoints' identities ({spec: {file: sha256}}) for the cache key. Raises
    UsageError naming the first bad path or checkpoint.
    """
    try:
        for path, what in ((cfg.json, "--json"), (cfg.csv, "--csv")):
            if path is not None:
                check_writable(path, what)
        for path, what in ((cfg.plots, "--plots"), (cfg.gif, "--gif")):
            if path is not None:
                check_writable_dir(path, what)
        check_writable_dir(cfg.cache_dir, "--cache-dir")
    except ValueError as e:
        raise UsageError(str(e)) from None
    idents = {}
    for spec in [*cfg.predictor, *([cfg.prior_policy] if cfg.prior_policy else [])]:
        if is_policy(spec):
            try:  # loads the weights and checks their sha256 against policy.json
                load_policy(policy_dir(spec))
            except PolicyError as e:
                raise UsageError(str(e)) from None
            idents[spec] = policy_files(policy_dir(spec))
            continue
        if is_head(spec):
            head, cont = head_arm(spec)[0], primitive_continuation(spec)
            try:  # loads the head (sha256 checked) and the world models its blocks read
                DynamicsPredictor(head, head_world_models(head), device=cfg.device,
                                  continuation=cont)  # fmt: skip
            except (ValueError, RuntimeError) as e:
                raise UsageError(f"head {spec}: {e}") from None
            idents[spec] = read_dynamics_meta(head)["files"]
            if spec in TOUCH_FILTER_ARMS:  # its touch model decides the episodes too
                touch = touch_model_dir(spec, cfg)
                try:
                    meta = load_touch_step(touch)[1]
                except ValueError as e:
                    raise UsageError(f"{spec}: touch model {touch}: {e}") from None
                idents[spec] = {**idents[spec], **{
                    f"touch/{k}": v for k, v in meta["files"].items()}}  # fmt: skip
            if cont is not None:  # its later chunks' head decides the episodes too
                idents[spec] = {**idents[spec], **{
                    f"continuation/{k}": v for k, v in read_dynamics_meta(cont)["files"].items()
                }}  # fmt: skip
            continue
        if spec in BUILTIN and spec not in MODEL_ARMS:
            continue
        ckpt = arm_checkpoint(spec)
        try:
            # Loads and verifies config and weights (sha256), and checks the mode fits.
            WorldModelPredictor(ckpt, mode=cfg.mode, n_samples=cfg.samples, device=cfg.device)
            idents[spec] = read_meta(ckpt)["files"]
        except CheckpointError as e:
            raise UsageError(str(e)) from None
        except (ValueError, RuntimeError) as e:
            raise UsageError(f"checkpoint {spec}: {e}") from None
    return idents


def cache_key(cfg: BenchConfig, checkpoints: dict, version: str) -> str:
    """Hash of everything that decides the episodes: run config, checkpoints, code key."""
    blob = {"config": cfg.run_config(), "checkpoints": checkpoints, "code": version}
    return sha256_bytes(json.dumps(blob, sort_keys=True, default=str).encode())[:16]


def read_cache(path: Path) -> dict[tuple, dict]:
    done: dict[tuple, dict] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by an interruption
            done[(rec["scenario"], rec["suite"], rec["predictor"], rec["episode"])] = rec
    return done


# ---------------------------------------------------------------------------------- workers
def _ignore_sigint() -> None:
    # Ctrl-C is handled once, by the main process (which terminates the workers).
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_job(job: dict, cfg_dict: dict) -> dict:
    """One episode of one predictor (runs in a worker process)."""
    cfg = BenchConfig(**cfg_dict)
    # The cores are shared out among the workers (one worker: every core, as a robot would).
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // cfg.workers))
    # the suite's env options and rule, resolved once in the main process (make_tasks)
    env = get_env(job["scenario"], cfg.object_set, job["env_kwargs"])
    ctrl = make_controller(job["predictor"], cfg, seed=job["seed"])
    t0 = time.perf_counter()
    log = run_episode(
        env, ctrl, seed=job["seed"], options=job["task"], max_steps=job["budget"],
        record=job["record"], success_rule=job["success_rule"],
    )  # fmt: skip
    keys = ("scenario", "suite", "predictor", "episode", "seed", "patch", "budget", "env_kwargs",
            "success_rule")  # fmt: skip
    rec = {k: job[k] for k in keys}
    rec["task_yaw_change_deg"] = job["yaw_change"]
    rec["task_distance_m"] = job["distance"]
    rec.update(log.summary)
    rec["goal"] = job["task"]["goal"]
    rec["start"] = job["task"]["object_pose"]
    rec["wall_s"] = time.perf_counter() - t0
    rec["plan_ms"] = [s["plan_ms"] for s in log.steps]
    pred = getattr(ctrl, "predictor", None)
    post = pred.posterior() if isinstance(pred, PatchBelief) else None
    if post is not None:  # a touch filter: what touch told it about the patch
        named = pred.confident
        rec["touch_patch"] = max(post, key=post.get)
        rec["touch_hypothesis"] = pred.best_hypothesis()
        rec["touch_p_true"] = post.get(job["patch"])
        rec["touch_confident_step"] = None if named is None else named[0]
        rec["touch_confident_patch"] = None if named is None else named[1]
        contact = [s["t"] + 1 for s in log.steps if s["contact"]]
        rec["first_contact_step"] = contact[0] if contact else None
    rec["tactile_pred_mae"] = _mean([s.get("tactile_pred_mae") for s in log.steps])
    rec["pose_pred_err_m"] = _mean([s.get("pose_pred_err_m") for s in log.steps])
    if job["record"]:
        rec["frames"] = np.stack(log.frames)
        rec["goal_outline_px"] = goal_outline_px(env, job["task"]["goal"])
    return rec


def goal_outline_px(env, goal) -> list[list[float]]:
    """The target's outline at the goal pose, in pixels (u, v) of the 64 x 64 camera (through
    the camera calibration's homography on the marker-top plane): the GIFs' ghost."""
    base = env.unwrapped
    pts = base.target_outline(goal)
    hom = np.asarray(base.camera_calibration()["homography"])
    uvw = np.c_[pts, np.ones(len(pts))] @ hom.T
    return (uvw[:, :2] / uvw[:, 2:]).tolist()


def _run_job_star(args: tuple[dict, dict]) -> dict:
    return run_job(*args)


def _mean(xs):
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


# ------------------------------------------------------------------------------------ output
def print_tables(summary: dict, paired: dict | None = None) -> None:
    for group, rows in summary.items():
        print(f"\n## {group}")
        head = (
            f"{'predictor':<22} {'n':>3} {'success (95% CI)':>22} {'reached':>7} "
            f"{'pos err cm':>10} {'yaw err deg':>11} {'slip/ep':>8} {'c.loss/ep':>9} "
            f"{'plan ms med/p95':>16} {'filter/ep':>9} {'fallb/ep':>8}"
        )
        print(head)
        print("-" * len(head))
        for name, s in rows.items():
            lo, hi = s["success_ci"]
            succ = f"{s['success_rate']:.2f} [{lo:.2f}, {hi:.2f}]"
            plan = f"{s['plan_ms_median']:.1f}/{s['plan_ms_p95']:.1f}"
            print(
                f"{label(name):<22} {s['episodes']:>3} {succ:>22} {s['reached_rate']:>7.2f} "
                f"{s['pos_err_cm']:>10.2f} "
                f"{s['yaw_err_deg']:>11.1f} {s['slip_per_episode']:>8.2f} "
                f"{s['contact_losses_per_episode']:>9.2f} {plan:>16} "
                f"{s['filter_interventions']:>9.2f} {s['filter_fallbacks']:>8.2f}"
            )
        tests = (paired or {}).get(group, {})
        if tests:
            print("\npaired (exact McNemar on the same episodes): A-only / B-only, p")
            for pair, t in tests.items():
                print(f"  {pair:<44} {t['a_only']:>3} / {t['b_only']:<3} p={t['p_value']:.3g}")


def plot_summary(summary: dict, episodes: list[dict], out_dir: Path) -> Path:
    import matplotlib  # heavy (about 0.5 s, in every worker too): only for --plots

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after use("Agg"): no display needed

    scen = list(summary)
    fig, axes = plt.subplots(len(scen), 3, figsize=(13, 3.6 * len(scen)), squeeze=False)
    for r, sc in enumerate(scen):
        names = list(summary[sc])
        x = np.arange(len(names))
        labels = [label(n) for n in names]
        rate = [summary[sc][n]["success_rate"] for n in names]
        # Error bars from the interval; never negative (matplotlib refuses them).
        lo = [max(0.0, rate[i] - summary[sc][n]["success_ci"][0]) for i, n in enumerate(names)]
        hi = [max(0.0, summary[sc][n]["success_ci"][1] - rate[i]) for i, n in enumerate(names)]
        ax = axes[r, 0]
        ax.bar(x, rate, yerr=[lo, hi], capsize=4, color="tab:blue")
        ax.set_ylim(0, 1)
        ax.set_ylabel("success rate (95% Wilson CI)")
        ax.set_title(f"{sc}: success")
        for col, key, scale, unit in (
            (1, "pos_err_m", 100.0, "cm"),
            (2, "yaw_err_deg", 1.0, "deg"),
        ):
            ax = axes[r, col]
            data = [
                [
                    scale * e[key]
                    for e in episodes
                    if group_name(e["scenario"], e["suite"]) == sc and e["predictor"] == n
                ]
                for n in names
            ]
            ax.boxplot(data, showmeans=True)
            ax.set_xticks(x + 1)
            ax.set_xticklabels(labels, rotation=20)
            ax.set_ylabel(f"final {'position' if col == 1 else 'yaw'} error ({unit})")
            ax.axhline(2.0 if col == 1 else 10.0, color="grey", ls="--", lw=1)
            ax.set_title(f"{sc}: final {'position' if col == 1 else 'yaw'} error")
        axes[r, 0].set_xticks(x)
        axes[r, 0].set_xticklabels(labels, rotation=20)
    fig.tight_layout()
    path = out_dir / "push_to_goal.png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return path


def gif_path(cfg: BenchConfig, scenario: str, suite: str, predictor: str) -> Path:
    return cfg.gif / f"{scenario}__{suite}__{label(predictor).replace('/', '_')}.gif"


def write_gif(frames, path: Path, goal_outline: list | None = None) -> None:
    """Frames upscaled 4x (nearest), with the goal pose drawn as a ghost outline."""
    arr = np.asarray(frames, dtype=np.uint8)
    scale = 4
    arr = arr.repeat(scale, axis=1).repeat(scale, axis=2)  # 64 -> 256 px, nearest neighbour
    if goal_outline:
        # pixel centres sit at integers: u (64 px) -> (u + 0.5) * scale - 0.5 (256 px)
        poly = [((u + 0.5) * scale - 0.5, (v + 0.5) * scale - 0.5) for u, v in goal_outline]
        out = []
        for frame in arr:
            img = Image.fromarray(frame)
            ImageDraw.Draw(img).polygon(poly, outline=(255, 255, 255), width=2)
            out.append(np.asarray(img))
        arr = np.stack(out)
    write_video(list(arr), path, fps=10)


# --------------------------------------------------------------------------------------- run
def run(cfg: BenchConfig) -> dict:
    """Run (or resume) the benchmark; returns {"config", "summary", "episodes"}."""
    checkpoints = preflight(cfg)
    version = code_version()
    key = cache_key(cfg, checkpoints, code_key())
    cache = cfg.cache_dir / f"{key}.jsonl"
    done = read_cache(cache)
    if done:
        print(f"resuming: {len(done)} episodes cached in {cache}")
    t0 = time.perf_counter()
    jobs = []
    groups = [(sc, su) for sc in cfg.scenario for su in cfg.suites_for(sc)]
    settings = {su: cfg.suite_settings(su) for su in cfg.suites()}
    for s in settings.values():
        if s.override:
            print(s.override)
    for sc, su in groups:
        for t in make_tasks(sc, su, cfg):
            for p in cfg.predictor:
                # Episode 0 runs again (deterministically) only to record a missing GIF.
                record = cfg.gif is not None and t["episode"] == 0
                if (sc, su, p, t["episode"]) in done and not (
                    record and not gif_path(cfg, sc, su, p).exists()
                ):
                    continue
                jobs.append({**t, "scenario": sc, "predictor": p, "record": record})
    records = dict(done)
    cfg_dict = dict(cfg.__dict__)  # rebuilt (and re-validated) in each worker

    def finish(rec: dict) -> None:
        frames = rec.pop("frames", None)
        outline = rec.pop("goal_outline_px", None)
        rec["config_key"] = key
        rec["code_version"] = version
        k = (rec["scenario"], rec["suite"], rec["predictor"], rec["episode"])
        if k not in done:
            with cache.open("a") as f:  # one JSON line per episode, appended as it ends
                f.write(json.dumps(rec) + "\n")
        records[k] = rec
        if frames is not None:
            path = gif_path(cfg, rec["scenario"], rec["suite"], rec["predictor"])
            write_gif(frames, path, outline)
        bar.set_postfix_str(f"{label(rec['predictor'])} ep{rec['episode']} ok={rec['success']}")
        bar.update(1)

    # Ctrl-C is remembered as well as raised: a KeyboardInterrupt that lands in a finaliser is
    # swallowed by Python ("Exception ignored in ..."), and the run must stop all the same.
    interrupted: list[bool] = []

    def on_sigint(signum, frame):
        interrupted.append(True)
        raise KeyboardInterrupt

    def check_interrupt() -> None:
        if interrupted:
            raise KeyboardInterrupt

    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, on_sigint) if main_thread else None
    # The bar only after the handler: once it shows, Ctrl-C is handled (a process started with
    # SIGINT ignored, as a shell's background job is, would otherwise drop an early one).
    bar = tqdm(total=len(jobs), desc="push_to_goal episodes", unit="ep")
    try:
        if cfg.workers == 1 or len(jobs) <= 1:
            for job in jobs:
                finish(run_job(job, cfg_dict))
                check_interrupt()
        else:
            pool = mp.get_context("spawn").Pool(min(cfg.workers, len(jobs)), _ignore_sigint)
            try:
                for rec in pool.imap_unordered(_run_job_star, [(j, cfg_dict) for j in jobs]):
                    check_interrupt()
                    finish(rec)
                pool.close()
            finally:
                pool.terminate()
                pool.join()
        check_interrupt()
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, previous)
        bar.close()
    recs = sorted(
        records.values(),
        key=lambda r: (
            groups.index((r["scenario"], r["suite"])), cfg.predictor.index(r["predictor"]),
            r["episode"],
        ),
    )  # fmt: skip
    summary, paired = {}, {}
    for sc, su in groups:
        block = [r for r in recs if r["scenario"] == sc and r["suite"] == su]
        summary[group_name(sc, su)] = {
            p: summarise([r for r in block if r["predictor"] == p]) for p in cfg.predictor
        }
        paired[group_name(sc, su)] = paired_tests(block, cfg.predictor)
    print_tables(summary, paired)
    print(f"\n{len(recs)} episodes in {time.perf_counter() - t0:.0f} s (seed {cfg.seed})")
    episodes_out = [{k: v for k, v in r.items() if k != "plan_ms"} for r in recs]
    config = cfg.run_config() | {"code_version": version, "cache": str(cache)}
    # what each group ran with (the suite's settings, or the command line's replacing them)
    config["suite_settings"] = {
        group_name(sc, su): {"env_kwargs": settings[su].env_kwargs,
                             "success_rule": settings[su].success_rule}
        for sc, su in groups
    }  # fmt: skip
    config["machine"] = machine_info()  # the plan times' hardware
    result = {"config": config, "summary": summary, "paired": paired, "episodes": episodes_out}
    if cfg.json is not None:
        write_json(cfg.json, result)
        print(f"wrote {cfg.json}")
    if cfg.csv is not None:
        keys = dict.fromkeys(c for r in episodes_out for c in r)  # the union, first seen first
        cols = [c for c in keys if c not in ("goal", "start")] + ["goal", "start"]
        rows = [
            {c: json.dumps(r[c]) if isinstance(r.get(c), list | dict) else r.get(c) for c in cols}
            for r in episodes_out
        ]
        write_csv(cfg.csv, rows, fieldnames=cols)
        print(f"wrote {cfg.csv}")
    if cfg.plots is not None:
        print(f"wrote {plot_summary(summary, recs, cfg.plots)}")
    if cfg.gif is not None:
        for sc, su in groups:
            for p in cfg.predictor:
                print(f"gif {gif_path(cfg, sc, su, p)}")
    return result


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    return cli_main(BenchConfig, run, argv, prog=PROG, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
