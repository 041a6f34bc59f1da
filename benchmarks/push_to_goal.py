"""Push-to-goal benchmark: closed-loop pushing with each predictor on paired episodes.

    python benchmarks/push_to_goal.py                       # oracle, heuristic, random
    python benchmarks/push_to_goal.py --predictor oracle runs/spots/best --mode fast
    python benchmarks/push_to_goal.py --quick --json out.json --csv out.csv --plots plots --gif gifs

Every predictor faces the same episodes (initial state, friction patch, goal): goals are made
reachable by simulating a scripted push from the start (``controller.mpc.sample_reachable_task``).
An episode succeeds when the env reports success (position within 2 cm and yaw within 10 deg)
within the time limit; it then ends. Episode results are cached next to the JSON output
(``<json>.episodes.jsonl``), so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

BUILTIN = ("oracle", "oracle-rs", "heuristic", "random")
SCENARIOS = ("visually_identical", "household")


# ---------------------------------------------------------------------------------- statistics
def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def summarise(episodes: list[dict]) -> dict:
    """Per-predictor summary of episode records (the JSON "summary" entry)."""
    n = len(episodes)
    k = sum(bool(e["success"]) for e in episodes)
    plan = np.concatenate([np.asarray(e["plan_ms"], dtype=np.float64) for e in episodes])
    return {
        "episodes": n,
        "success_rate": k / n if n else float("nan"),
        "success_ci": list(wilson_interval(k, n)),
        "pos_err_cm": float(np.mean([100 * e["pos_err_m"] for e in episodes])),
        "yaw_err_deg": float(np.mean([e["yaw_err_deg"] for e in episodes])),
        "slip_per_episode": float(np.mean([e["slip_events"] for e in episodes])),
        "plan_ms_median": float(np.median(plan)) if plan.size else float("nan"),
        "plan_ms_p95": float(np.percentile(plan, 95)) if plan.size else float("nan"),
        "filter_interventions": float(np.mean([e["filter_interventions"] for e in episodes])),
        "steps": float(np.mean([e["steps"] for e in episodes])),
    }


def label(spec: str) -> str:
    """Short display name: built-ins as they are, checkpoints as parent/name ("spots/best")."""
    return spec if spec in BUILTIN else "/".join(Path(spec).parts[-2:])


# ------------------------------------------------------------------------------- controllers
def planner_kwargs(args, model: bool) -> dict:
    kw = {
        "horizon": args.horizon,
        "population": args.population or (64 if model else 24),
        "iterations": args.iterations,
    }
    if args.planner == "cem":
        kw["elites"] = max(2, kw["population"] // 6)
    if args.planner == "random_shooting":
        kw = {"horizon": args.horizon, "population": kw["population"] * kw["iterations"]}
    return kw


def make_controller(spec: str, args, seed: int):
    """A controller for a --predictor value."""
    from controller.costs import CostConfig
    from controller.mpc import HeuristicController, MPCConfig, MPCController, RandomController
    from controller.predictors import OraclePredictor, WorldModelPredictor
    from controller.safety import SafetyConfig
    from envs.tactile_push import EE_WORKSPACE

    safety = SafetyConfig(
        workspace_low=(EE_WORKSPACE[0][0], EE_WORKSPACE[1][0]),
        workspace_high=(EE_WORKSPACE[0][1], EE_WORKSPACE[1][1]),
        mu_limit=CostConfig().mu_limit,  # the slip limit calibrated to the taxels (costs.py)
    )
    if spec == "heuristic":
        return HeuristicController()
    if spec == "random":
        return RandomController(seed=seed)
    if spec in ("oracle", "oracle-rs"):
        planner = "random_shooting" if spec == "oracle-rs" else args.planner
        a = argparse.Namespace(**{**vars(args), "planner": planner})
        # Random shooting stays the pure "same budget, no optimiser, no prior" baseline.
        prior = None if spec == "oracle-rs" else _prior(args)
        cfg = MPCConfig(
            planner=planner, planner_kwargs=planner_kwargs(a, False), safety=safety, prior=prior
        )
        ctrl = MPCController(OraclePredictor(), cfg, seed=seed)
        ctrl.name = spec
        return ctrl
    pred = WorldModelPredictor(spec, mode=args.mode, n_samples=args.samples, seed=seed)
    cfg = MPCConfig(
        planner=args.planner,
        planner_kwargs=planner_kwargs(args, True),
        safety=safety,
        prior=_prior(args),
    )
    return MPCController(pred, cfg, seed=seed)


def _prior(args) -> str | None:
    # Old argument dicts (resumed runs) have no "prior": they planned without one.
    p = getattr(args, "prior", "none")
    return None if p == "none" else p


def check_predictor(spec: str) -> str:
    if spec in BUILTIN:
        return spec
    p = Path(spec)
    if p.is_dir() and (p / "config.json").exists():
        return str(p)
    raise argparse.ArgumentTypeError(
        f"--predictor {spec!r}: not one of {BUILTIN} and not a checkpoint directory "
        "(a folder with config.json + model.safetensors)"
    )


# ------------------------------------------------------------------------------------ workers
_ENVS: dict = {}


def _env(scenario: str, object_set: str):
    import gymnasium as gym

    import envs  # noqa: F401 - registers TactilePush-v0

    key = (scenario, object_set)
    if key not in _ENVS:
        _ENVS[key] = gym.make("TactilePush-v0", scenario=scenario, object_set=object_set)
    return _ENVS[key]


def run_job(job: dict, args_dict: dict) -> dict:
    """One episode of one predictor (runs in a worker process)."""
    import torch

    from controller.mpc import run_episode

    torch.set_num_threads(1)
    args = argparse.Namespace(**args_dict)
    env = _env(job["scenario"], args.object_set)
    ctrl = make_controller(job["predictor"], args, seed=job["seed"])
    t0 = time.perf_counter()
    log = run_episode(
        env,
        ctrl,
        seed=job["seed"],
        options=job["task"],
        max_steps=args.max_steps,
        record=job["record"],
    )
    rec = {k: job[k] for k in ("scenario", "predictor", "episode", "seed", "patch")}
    rec.update(log.summary)
    rec["goal"] = job["task"]["goal"]
    rec["start"] = job["task"]["object_pose"]
    rec["wall_s"] = time.perf_counter() - t0
    rec["plan_ms"] = [s["plan_ms"] for s in log.steps]
    rec["tactile_pred_mae"] = _mean([s.get("tactile_pred_mae") for s in log.steps])
    rec["pose_pred_err_m"] = _mean([s.get("pose_pred_err_m") for s in log.steps])
    if job["record"]:
        rec["frames"] = np.stack(log.frames).tolist()
    return rec


def _mean(xs):
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


# -------------------------------------------------------------------------------------- tasks
def make_tasks(scenario: str, args) -> list[dict]:
    """The paired episodes of a scenario: seed, patch and reachable goal of each."""
    from controller.mpc import sample_reachable_task

    env = _env(scenario, args.object_set)
    tasks = []
    for i in range(args.episodes):
        seed = args.seed * 100_000 + i
        patch = args.patches[i % len(args.patches)] if scenario == "visually_identical" else None
        task = sample_reachable_task(env, seed, friction_patch=patch)
        tasks.append({"episode": i, "seed": seed, "patch": patch, "task": task})
    return tasks


# ------------------------------------------------------------------------------------- output
def atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def print_tables(summary: dict) -> None:
    for scenario, rows in summary.items():
        print(f"\n## {scenario}")
        head = (
            f"{'predictor':<22} {'n':>3} {'success (95% CI)':>22} {'pos err cm':>10} "
            f"{'yaw err deg':>11} {'slip/ep':>8} {'plan ms med/p95':>16} {'filter/ep':>9}"
        )
        print(head)
        print("-" * len(head))
        for name, s in rows.items():
            lo, hi = s["success_ci"]
            succ = f"{s['success_rate']:.2f} [{lo:.2f}, {hi:.2f}]"
            plan = f"{s['plan_ms_median']:.1f}/{s['plan_ms_p95']:.1f}"
            print(
                f"{label(name):<22} {s['episodes']:>3} {succ:>22} {s['pos_err_cm']:>10.2f} "
                f"{s['yaw_err_deg']:>11.1f} {s['slip_per_episode']:>8.2f} {plan:>16} "
                f"{s['filter_interventions']:>9.2f}"
            )


def plot_summary(summary: dict, episodes: list[dict], out_dir: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    scen = list(summary)
    fig, axes = plt.subplots(len(scen), 3, figsize=(13, 3.6 * len(scen)), squeeze=False)
    for r, sc in enumerate(scen):
        names = list(summary[sc])
        x = np.arange(len(names))
        labels = [label(n) for n in names]
        rate = [summary[sc][n]["success_rate"] for n in names]
        lo = [summary[sc][n]["success_rate"] - summary[sc][n]["success_ci"][0] for n in names]
        hi = [summary[sc][n]["success_ci"][1] - summary[sc][n]["success_rate"] for n in names]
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
                [scale * e[key] for e in episodes if e["scenario"] == sc and e["predictor"] == n]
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
    tmp = path.with_name("tmp_" + path.name)
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
    plt.close(fig)
    return path


def write_gif(frames: list, path: Path) -> None:
    from envs.video import write_video

    arr = np.asarray(frames, dtype=np.uint8)
    arr = arr.repeat(4, axis=1).repeat(4, axis=2)  # 64 -> 256 px, nearest neighbour
    path.parent.mkdir(parents=True, exist_ok=True)
    write_video(list(arr), path, fps=10)


# --------------------------------------------------------------------------------------- main
def parse_args(argv=None) -> argparse.Namespace:
    import envs

    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--predictor",
        nargs="+",
        type=check_predictor,
        default=["oracle", "heuristic", "random"],
        help=f"any of {BUILTIN} or checkpoint directories (default: oracle heuristic random)",
    )
    ap.add_argument("--scenario", nargs="+", choices=SCENARIOS, default=["visually_identical"])
    corners = [p for p in envs.UNSEEN_PATCHES if p.startswith("corner")]
    ap.add_argument(
        "--patches",
        nargs="+",
        choices=envs.FRICTION_PATCHES,
        default=corners,
        help=f"friction patches cycled over the episodes (default: unseen corners {corners})",
    )
    ap.add_argument("--object-set", choices=("seen", "unseen"), default="unseen")
    ap.add_argument("--episodes", type=int, default=None, help="per scenario (default 10, quick 2)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--quick", action="store_true", help="2 episodes, 40 steps, small planner")
    ap.add_argument("--max-steps", type=int, default=None, help="default 80 (quick 40)")
    ap.add_argument("--planner", choices=("cem", "mppi", "random_shooting"), default="cem")
    ap.add_argument("--horizon", type=int, default=5)
    ap.add_argument("--population", type=int, default=None, help="default 24 oracle, 64 models")
    ap.add_argument("--iterations", type=int, default=2)
    ap.add_argument(
        "--prior",
        choices=("heuristic", "none"),
        default="none",
        help="MPC prior policy: seed the planner with the heuristic's action, or none (default)",
    )
    ap.add_argument("--mode", choices=("exact", "fast"), default="exact", help="checkpoints")
    ap.add_argument("--samples", type=int, default=1, help="latent samples per candidate")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--csv", type=Path)
    ap.add_argument("--plots", type=Path, help="folder for push_to_goal.png")
    ap.add_argument("--gif", type=Path, help="folder for one GIF per predictor (episode 0)")
    args = ap.parse_args(argv)
    if args.episodes is None:
        args.episodes = 2 if args.quick else 10
    if args.max_steps is None:
        args.max_steps = 40 if args.quick else 80
    if args.quick and args.population is None:
        args.population = 16
    for name in ("episodes", "workers", "max_steps", "horizon", "iterations", "samples"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    return args


def main(argv=None) -> dict:
    from tqdm import tqdm

    args = parse_args(argv)
    args_dict = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    config = {
        k: args_dict[k]
        for k in (
            "predictor",
            "scenario",
            "patches",
            "object_set",
            "episodes",
            "seed",
            "max_steps",
            "planner",
            "horizon",
            "population",
            "iterations",
            "mode",
            "samples",
            "quick",
            "prior",
        )
    }
    key = hashlib.sha1(json.dumps(config, sort_keys=True).encode()).hexdigest()[:12]
    cache = Path(str(args.json) + ".episodes.jsonl") if args.json else None
    done: dict[tuple, dict] = {}
    if cache is not None and cache.exists():
        for line in cache.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by an interruption
            if rec.get("config_key") == key:
                done[(rec["scenario"], rec["predictor"], rec["episode"])] = rec
    t0 = time.perf_counter()
    jobs = []
    for sc in args.scenario:
        for t in make_tasks(sc, args):
            for p in args.predictor:
                if (sc, p, t["episode"]) in done:
                    continue
                jobs.append(
                    {
                        **t,
                        "scenario": sc,
                        "predictor": p,
                        "record": bool(args.gif) and t["episode"] == 0,
                    }
                )
    records = list(done.values())
    frames: dict[str, list] = {}
    bar = tqdm(total=len(jobs), desc="push_to_goal episodes", unit="ep")

    def finish(rec: dict) -> None:
        if "frames" in rec:
            frames[f"{rec['scenario']}__{label(rec['predictor']).replace('/', '_')}"] = rec.pop(
                "frames"
            )
        rec["config_key"] = key
        records.append(rec)
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            with cache.open("a") as f:
                f.write(json.dumps(rec) + "\n")
        bar.set_postfix_str(f"{label(rec['predictor'])} ep{rec['episode']} ok={rec['success']}")
        bar.update(1)

    if args.workers == 1:
        for job in jobs:
            finish(run_job(job, args_dict))
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn")) as pool:
            futs = [pool.submit(run_job, job, args_dict) for job in jobs]
            for f in as_completed(futs):
                finish(f.result())
    bar.close()
    records.sort(
        key=lambda r: (
            args.scenario.index(r["scenario"]),
            args.predictor.index(r["predictor"]),
            r["episode"],
        )
    )
    summary = {
        sc: {
            p: summarise([r for r in records if r["scenario"] == sc and r["predictor"] == p])
            for p in args.predictor
        }
        for sc in args.scenario
    }
    print_tables(summary)
    print(f"\n{len(records)} episodes in {time.perf_counter() - t0:.0f} s (seed {args.seed})")
    episodes_out = [{k: v for k, v in r.items() if k != "plan_ms"} for r in records]
    result = {"config": config, "summary": summary, "episodes": episodes_out}
    if args.json:
        atomic_write(args.json, json.dumps(result, indent=1))
        print(f"wrote {args.json}")
    if args.csv:
        cols = [c for c in episodes_out[0] if c not in ("goal", "start")] + ["goal", "start"]
        args.csv.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.csv.with_name(args.csv.name + ".tmp")
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=cols)
            w.writeheader()
            for r in episodes_out:
                w.writerow(
                    {c: json.dumps(r[c]) if isinstance(r.get(c), list) else r.get(c) for c in cols}
                )
        os.replace(tmp, args.csv)
        print(f"wrote {args.csv}")
    if args.plots:
        print(f"wrote {plot_summary(summary, records, args.plots)}")
    if args.gif:
        for name, fr in frames.items():
            path = args.gif / f"{name}.gif"
            write_gif(fr, path)
            print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
