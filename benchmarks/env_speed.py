"""Speed of TactilePush-v0 per scenario: control steps/s in one process (image + taxels), the
median time of a ``reset``, the speed-up of an AsyncVectorEnv with 2 workers, and the cost of
``oracle_rollout`` (K=64 candidates x H=5 steps).

    python -m benchmarks.env_speed [--steps 300] [--scenario visually_identical household]
        [--json out.json] [--skip-vector] [--skip-oracle]
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np

import envs
from core.cli import UsageError, cli_main, option
from core.io import check_writable, write_json
from envs.tactile_push import TactilePushEnv

PROG = "env_speed"
BUILTIN = ("visually_identical", "household")


@dataclass
class SpeedConfig:
    steps: int = option(300, help="control steps per measurement (>= 10)")
    scenario: list[str] = option(
        default_factory=lambda: list(BUILTIN), help="scenarios to measure", choices=BUILTIN
    )
    seed: int = option(0, help="seed of the resets and random actions")
    resets: int = option(20, help="resets timed per scenario (>= 3)")
    json: Path | None = option(None, help="also write the figures here (JSON)")
    skip_vector: bool = option(False, help="skip the AsyncVectorEnv figure")
    skip_oracle: bool = option(False, help="skip the oracle_rollout figure")

    def __post_init__(self) -> None:
        if self.steps < 10:
            raise ValueError(f"--steps must be >= 10, got {self.steps}")
        if self.resets < 3:
            raise ValueError(f"--resets must be >= 3, got {self.resets}")


def reset_time(scenario: str, resets: int, seed: int) -> dict:
    """Median wall time of ``reset(seed=...)`` with sampled scenes (the first two are warm-up:
    renderer creation, model templates)."""
    env = TactilePushEnv(scenario)
    times = []
    for i in range(resets + 2):
        t0 = time.perf_counter()
        env.reset(seed=seed + i)
        times.append(time.perf_counter() - t0)
    env.close()
    t = np.array(times[2:])
    return {"reset_ms_median": float(1e3 * np.median(t)), "reset_ms_max": float(1e3 * t.max())}


def single_process(scenario: str, steps: int, seed: int) -> dict:
    env = gym.make(envs.ENV_ID, scenario=scenario)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for _ in range(5):  # warm-up: renderer creation
        env.step(rng.uniform(-1, 1, 2).astype(np.float32))
    times = []
    done = 0
    cpu0 = time.process_time()  # CPU time of this process (all its threads)
    while done < steps:
        t0 = time.perf_counter()
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        times.append(time.perf_counter() - t0)
        done += 1
        if term or trunc:
            env.reset()
    cpu = time.process_time() - cpu0
    env.close()
    times = np.array(times)
    return {
        "steps_per_s": float(1.0 / times.mean()),
        # CPU time per step: what the step costs when the process has the cores to itself
        # (wall-clock figures on a shared machine include waiting for other jobs)
        "cpu_ms_per_step": float(1e3 * cpu / steps),
        "ms_per_step_median": float(1e3 * np.median(times)),
        "ms_per_step_mean": float(1e3 * times.mean()),
    }


def vector(scenario: str, steps: int, seed: int, num_envs: int = 2) -> dict:
    venv = envs.make_vector_env(num_envs, scenario=scenario)
    rng = np.random.default_rng(seed)
    venv.reset(seed=[seed + i for i in range(num_envs)])
    for _ in range(5):
        venv.step(rng.uniform(-1, 1, (num_envs, 2)).astype(np.float32))
    n = max(1, steps // num_envs)
    t0 = time.perf_counter()
    for _ in range(n):
        venv.step(rng.uniform(-1, 1, (num_envs, 2)).astype(np.float32))
    dt = time.perf_counter() - t0
    venv.close()
    return {"num_envs": num_envs, "env_steps_per_s": float(n * num_envs / dt)}


def oracle(scenario: str, seed: int, k: int = 64, h: int = 5, repeats: int = 3) -> dict:
    env = TactilePushEnv(scenario)
    env.reset(seed=seed)
    for _ in range(3):
        env.step(np.array([1.0, 0.0], np.float32))
    actions = np.random.default_rng(seed).uniform(-1, 1, (k, h, 2))
    env.oracle_rollout(actions[:2])  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        env.oracle_rollout(actions)
        times.append(time.perf_counter() - t0)
    env.close()
    return {
        "K": k,
        "H": h,
        "ms": float(1e3 * min(times)),
        "ms_median": float(1e3 * np.median(times)),
    }


def measure(scenario: str, cfg: SpeedConfig) -> dict:
    result: dict = {"single": single_process(scenario, cfg.steps, cfg.seed)}
    result["reset"] = reset_time(scenario, cfg.resets, cfg.seed)
    if not cfg.skip_vector:
        result["vector"] = vector(scenario, cfg.steps, cfg.seed)
        result["vector"]["speedup"] = (
            result["vector"]["env_steps_per_s"] / result["single"]["steps_per_s"]
        )
    if not cfg.skip_oracle:
        result["oracle_rollout"] = oracle(scenario, cfg.seed)
    return result


def _rows(r: dict) -> list[tuple[str, str, str]]:
    s, z = r["single"], r["reset"]
    rows = [
        (
            "one process, image + taxels",
            f"{s['steps_per_s']:.0f} steps/s",
            f"median {s['ms_per_step_median']:.2f} ms/step wall, "
            f"{s['cpu_ms_per_step']:.2f} ms CPU/step (target >= 200 steps/s)",
        ),
        ("reset", f"{z['reset_ms_median']:.1f} ms", f"median (max {z['reset_ms_max']:.1f} ms)"),
    ]
    if "vector" in r:
        v = r["vector"]
        rows.append(
            (
                f"AsyncVectorEnv x{v['num_envs']}",
                f"{v['env_steps_per_s']:.0f} steps/s",
                f"speed-up {v['speedup']:.2f}x (target >= 1.6x)",
            )
        )
    if "oracle_rollout" in r:
        o = r["oracle_rollout"]
        rows.append(
            (
                f"oracle_rollout K={o['K']} H={o['H']}",
                f"{o['ms']:.0f} ms",
                f"median {o['ms_median']:.0f} ms",
            )
        )
    return rows


def run(cfg: SpeedConfig) -> dict:
    """Measure every scenario; print the figures and return them."""
    if cfg.json is not None:
        try:
            check_writable(cfg.json, "--json")
        except ValueError as e:
            raise UsageError(str(e)) from None
    result: dict = {
        "steps": cfg.steps,
        "seed": cfg.seed,
        "cpu_count": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
        "scenarios": {},
    }
    for scenario in cfg.scenario:
        r = measure(scenario, cfg)
        result["scenarios"][scenario] = r
        rows = _rows(r)
        width = max(len(x[0]) for x in rows)
        print(
            f"TactilePush-v0 speed ({scenario}, {cfg.steps} steps, seed {cfg.seed}, "
            f"{result['cpu_count']} CPUs, load {result['load_avg_1min']:.2f})"
        )
        for name, value, note in rows:
            print(f"  {name:<{width}}  {value:>14}  {note}")
        sys.stdout.flush()
    result["load_avg_1min_end"] = os.getloadavg()[0]
    if cfg.json is not None:
        write_json(cfg.json, result, indent=2)
    return result


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    return cli_main(SpeedConfig, run, argv, prog=PROG, description=__doc__, resumable=False)


if __name__ == "__main__":
    sys.exit(main())
