"""Train an RL baseline on ``TactilePushGoal-v0``: SAC or TQC with HER, or PPO.

    python benchmarks/train_rl.py --algo tqc --suite reach --steps 100000 --seed 0 --out runs/rl/tqc
    spots-train-rl --algo ppo --steps 200000 --out runs/rl/ppo        # the console script

Needs the ``rl`` extra (stable-baselines3, sb3-contrib). SAC/TQC learn off-policy from a HER
replay buffer (``future`` goals, ``--n-sampled-goal`` of them per transition) on one env; PPO
learns on-policy from ``--n-envs`` envs in spawned subprocesses (``SubprocVecEnv``). Training
tasks come from ``--suite`` (task seeds 0..``--task-pool``-1); every ``--eval-every`` steps
the deterministic policy runs ``--eval-episodes`` held-out tasks (task seeds from 1,000,000)
and the success rate (Wilson 95% CI), final position and yaw error go to ``curve.csv`` and
``curve.png``. The best evaluation's policy is exported to ``--out`` as ``policy.safetensors``
+ ``policy.json`` (no pickle; ``controller.rl.load_policy``) with its provenance;
``--save-zip`` adds SB3's own ``sb3_model.zip`` of the final model.

Resume: after every evaluation the run's state goes to ``--out``/resume/ (network and optimiser
weights and RNG states as a torch file loaded with ``weights_only=True``, the replay buffer as
an ``.npz`` loaded without pickle, and ``state.json`` with the curve so far and the files'
sha256). Rerunning the same command after an interruption continues from the last evaluation
(the steps since are redone; the training env is reseeded by the step reached, so the
continuation is deterministic but not the uninterrupted run's); ``--steps`` may be raised when
resuming an interrupted run, any other changed setting is refused by name. The finished run
writes ``run.json`` (its summary) and removes resume/; rerunning it then only prints the
summary.

Layout: the run config in :mod:`benchmarks.rl_config`, the SB3 env / model / evaluation and
the resume state in :mod:`benchmarks.rl_sb3`, ``--ship`` in :mod:`benchmarks.rl_ship`; this
module trains (the loop, the curve, the exports) and holds the CLI, and re-exports those names.

Defaults: rl-baselines3-zoo's FetchPush TQC entry (HER future, 4 sampled goals, gamma 0.95,
lr 1e-3, tau 0.05) scaled to 2 CPU cores: net 256x3 instead of 512x3, batch 256 instead of
2048, buffer 2e5 instead of 1e6; docs/rl.md gives the step counts per algorithm that fit 2 hours
(50k-60k for SAC/TQC, 200k for PPO, instead of the zoo's 1e6).
"""

from __future__ import annotations

import json
import platform
import shutil
import sys
import time
from datetime import datetime, timezone
from importlib.metadata import PackageNotFoundError, version
from importlib.util import find_spec
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from benchmarks.provenance import code_version
from benchmarks.rl_config import EVAL_TASK_OFFSET, TRAIN_TASK_OFFSET, TrainRLConfig, config_json
from benchmarks.rl_sb3 import (
    RESUME_DIR,
    ResumeError,
    build_model,
    check_same_run,
    evaluate,
    load_resume,
    make_env,
    save_resume,
)
from benchmarks.rl_ship import SHIPPED_FILES, ship_policy
from controller.rl import export_policy
from core.cli import UsageError, cli_main, parse_config
from core.io import atomic_path, atomic_write, check_writable_dir, write_csv

__all__ = [
    "CURVE_FIELDS",
    "EVAL_TASK_OFFSET",
    "PROG",
    "RESUME_DIR",
    "SHIPPED_FILES",
    "TRAIN_TASK_OFFSET",
    "ResumeError",
    "TrainRLConfig",
    "build_model",
    "check_same_run",
    "config_json",
    "evaluate",
    "load_resume",
    "main",
    "make_env",
    "parse_config",
    "plot_curve",
    "save_resume",
    "ship_policy",
    "train",
    "versions",
]

PROG = "train_rl"
CURVE_FIELDS = [
    "steps", "wall_s", "episodes", "success_rate", "success_lo", "success_hi",
    "pos_err_cm", "yaw_err_deg", "train_success_rate",
]  # fmt: skip


def plot_curve(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["steps"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.plot(x, [r["success_rate"] for r in rows], "o-", label="held-out success")
    ax.fill_between(
        x, [r["success_lo"] for r in rows], [r["success_hi"] for r in rows], alpha=0.25,
        label="95% Wilson CI",
    )  # fmt: skip
    ax.set_ylim(0, 1)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate")
    ax.set_title(title)
    ax.legend(loc="upper left")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def versions() -> dict:
    out = {"python": platform.python_version()}
    for pkg in ("stable-baselines3", "sb3-contrib", "torch", "gymnasium", "mujoco"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def train(cfg: TrainRLConfig, argv: list[str] | None = None) -> dict:
    """Train, evaluate and export; returns {"curve": rows, "best": row, "out": path}."""
    from stable_baselines3.common.callbacks import BaseCallback  # optional: the rl extra

    try:
        check_writable_dir(cfg.out, "--out")
    except ValueError as e:
        raise UsageError(str(e)) from None
    summary_path = cfg.out / "run.json"
    if summary_path.is_file() and not (cfg.out / RESUME_DIR).exists():
        done_run = json.loads(summary_path.read_text())
        check_same_run(done_run["config"], cfg, summary_path)
        if done_run["num_timesteps"] >= cfg.steps:
            n = done_run["num_timesteps"]
            print(f"{cfg.out}: already trained ({n} steps); {done_run['line']}")
            if cfg.ship is not None:
                ship_policy(cfg.out, cfg.ship)
            return {"curve": done_run["rows"], "best": done_run["best"], "out": cfg.out}
    torch.set_num_threads(cfg.threads)
    model, _ = build_model(cfg)
    eval_env = make_env(cfg)
    rows: list[dict] = []
    best: dict = {}
    done: list[bool] = []
    wall_before = 0.0
    state = load_resume(model, cfg)
    if state is None and summary_path.is_file():  # extending a finished run
        raise UsageError(
            f"{cfg.out} holds a finished run without its resume state; to train longer, "
            "start a new --out"
        )
    if state is not None:
        rows, best, done = state["rows"], state["best"], state["done"]
        wall_before = rows[-1]["wall_s"] if rows else 0.0
        print(f"resuming {cfg.out} at {model.num_timesteps} steps")
    t0 = time.perf_counter() - wall_before
    command = "python benchmarks/train_rl.py " + " ".join(
        argv if argv is not None else sys.argv[1:]
    )
    bar = tqdm(total=cfg.steps, initial=model.num_timesteps, desc=f"train {cfg.algo}", unit="step")

    def run_eval(steps: int, train_success: float | None) -> None:
        res = evaluate(model, eval_env, cfg.eval_episodes)
        row = {"steps": steps, "wall_s": time.perf_counter() - t0, **res}
        row["train_success_rate"] = train_success
        rows.append(row)
        write_csv(cfg.out / "curve.csv", rows, fieldnames=CURVE_FIELDS)
        plot_curve(rows, cfg.out / "curve.png", f"{cfg.algo} on {cfg.suite} (seed {cfg.seed})")
        if not best or row["success_rate"] > best["success_rate"]:
            best.clear()
            best.update(row)
            provenance = {
                "smoke": cfg.smoke,
                "algo": cfg.algo,
                "steps": steps,
                "total_steps": cfg.steps,
                "eval_success": row["success_rate"],
                "eval_success_ci": [row["success_lo"], row["success_hi"]],
                "eval_episodes": cfg.eval_episodes,
                "eval_task_seeds": [EVAL_TASK_OFFSET, EVAL_TASK_OFFSET + cfg.eval_episodes - 1],
                "eval_pos_err_cm": row["pos_err_cm"],
                "eval_yaw_err_deg": row["yaw_err_deg"],
                "wall_s": row["wall_s"],
                "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "train_task_seeds": [TRAIN_TASK_OFFSET, TRAIN_TASK_OFFSET + cfg.task_pool - 1],
                "config": config_json(cfg),
                "command": command,
                "code_version": code_version(),
                "versions": versions(),
                "learning_curve": "curve.csv",
            }
            export_policy(model, cfg.out, cfg.algo, cfg.env_kwargs(), provenance)
        save_resume(model, cfg, rows, best, cb.done)
        bar.set_postfix_str(f"eval success {row['success_rate']:.2f}")

    class Progress(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            last = rows[-1]["steps"] if rows else 0
            self.next_eval = last + cfg.eval_every
            self.done: list[bool] = list(done)

        def _on_step(self) -> bool:
            bar.update(self.model.n_envs)
            for info, d in zip(self.locals["infos"], self.locals["dones"], strict=True):
                if d:
                    self.done.append(bool(info.get("is_success")))
            if self.num_timesteps >= self.next_eval:
                self.next_eval += cfg.eval_every
                recent = self.done[-50:]
                run_eval(self.num_timesteps, float(np.mean(recent)) if recent else None)
            return True

    cb = Progress()
    try:
        remaining = cfg.steps - model.num_timesteps
        if remaining > 0:
            model.learn(total_timesteps=remaining, callback=cb, reset_num_timesteps=state is None)
    finally:
        bar.close()
    if not rows or rows[-1]["steps"] < model.num_timesteps:
        recent = cb.done[-50:]
        run_eval(model.num_timesteps, float(np.mean(recent)) if recent else None)
    if cfg.save_zip:
        with atomic_path(cfg.out / "sb3_model.zip") as tmp:
            model.save(str(tmp))
    model.get_env().close()
    eval_env.close()
    line = (
        f"best held-out success {best['success_rate']:.2f} "
        f"[{best['success_lo']:.2f}, {best['success_hi']:.2f}] at {best['steps']} steps; "
        f"{model.num_timesteps} steps in {time.perf_counter() - t0:.0f} s"
    )
    with atomic_write(summary_path) as f:
        json.dump(
            {"config": config_json(cfg), "num_timesteps": int(model.num_timesteps),
             "wall_s": time.perf_counter() - t0, "best": dict(best), "rows": rows,
             "line": line, "command": command},
            f, indent=1,
        )  # fmt: skip
    shutil.rmtree(cfg.out / RESUME_DIR, ignore_errors=True)
    _print_table(rows)
    print(f"{line}; wrote {cfg.out}")
    if cfg.ship is not None:
        ship_policy(cfg.out, cfg.ship)
    return {"curve": rows, "best": dict(best), "out": cfg.out}


def _print_table(rows: list[dict]) -> None:
    print(f"{'steps':>8} {'wall s':>8} {'success':>8} {'95% CI':>14} {'pos cm':>7} {'yaw deg':>8}")
    for r in rows:
        ci = f"[{r['success_lo']:.2f}, {r['success_hi']:.2f}]"
        print(
            f"{r['steps']:>8} {r['wall_s']:>8.0f} {r['success_rate']:>8.2f} {ci:>14} "
            f"{r['pos_err_cm']:>7.2f} {r['yaw_err_deg']:>8.1f}"
        )


def check_rl_extra(cfg: TrainRLConfig) -> None:
    """Refuse (``UsageError``) an ``--algo`` whose packages (the ``rl`` extra) are missing."""
    needed = ["stable_baselines3"] + (["sb3_contrib"] if cfg.algo == "tqc" else [])
    missing = [m for m in needed if find_spec(m) is None]
    if missing:
        raise UsageError(
            f"--algo {cfg.algo} needs the rl extra ({missing[0]} is missing): "
            "pip install -c constraints.txt -e '.[rl]'"
        )


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""

    def body(cfg: TrainRLConfig) -> None:
        check_rl_extra(cfg)
        train(cfg, argv)

    return cli_main(
        TrainRLConfig,
        body,
        argv,
        prog=PROG,
        description=__doc__,
        user_errors=(ResumeError,),
        resumable=True,
    )


if __name__ == "__main__":
    sys.exit(main())
