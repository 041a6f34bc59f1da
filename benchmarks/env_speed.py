"""Speed of TactilePush-v0: control steps/s in one process (image + taxels), the speed-up of an
AsyncVectorEnv with 2 workers, and the cost of ``oracle_rollout`` (K=64 candidates x H=5 steps).

    python benchmarks/env_speed.py [--steps 300] [--scenario visually_identical] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np

import envs
from envs.tactile_push import TactilePushEnv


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


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--steps", type=int, default=300, help="control steps per measurement")
    p.add_argument(
        "--scenario", default="visually_identical", choices=["visually_identical", "household"]
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    p.add_argument("--skip-vector", action="store_true", help="skip the AsyncVectorEnv figure")
    p.add_argument("--skip-oracle", action="store_true", help="skip the oracle_rollout figure")
    args = p.parse_args(argv)
    if args.steps < 10:
        p.error(f"--steps must be >= 10, got {args.steps}")

    result: dict = {
        "scenario": args.scenario,
        "steps": args.steps,
        "seed": args.seed,
        "cpu_count": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
    }
    result["single"] = single_process(args.scenario, args.steps, args.seed)
    if not args.skip_vector:
        result["vector"] = vector(args.scenario, args.steps, args.seed)
        result["vector"]["speedup"] = (
            result["vector"]["env_steps_per_s"] / result["single"]["steps_per_s"]
        )
    if not args.skip_oracle:
        result["oracle_rollout"] = oracle(args.scenario, args.seed)

    s = result["single"]
    rows = [
        (
            "one process, image + taxels",
            f"{s['steps_per_s']:.0f} steps/s",
            f"median {s['ms_per_step_median']:.2f} ms/step wall, "
            f"{s['cpu_ms_per_step']:.2f} ms CPU/step (target >= 200 steps/s)",
        ),
    ]
    if "vector" in result:
        v = result["vector"]
        rows.append(
            (
                f"AsyncVectorEnv x{v['num_envs']}",
                f"{v['env_steps_per_s']:.0f} steps/s",
                f"speed-up {v['speedup']:.2f}x (target >= 1.6x)",
            )
        )
    if "oracle_rollout" in result:
        o = result["oracle_rollout"]
        rows.append(
            (
                f"oracle_rollout K={o['K']} H={o['H']}",
                f"{o['ms']:.0f} ms",
                f"median {o['ms_median']:.0f} ms",
            )
        )
    width = max(len(r[0]) for r in rows)
    print(
        f"TactilePush-v0 speed ({args.scenario}, {args.steps} steps, seed {args.seed}, "
        f"{result['cpu_count']} CPUs, load {result['load_avg_1min']:.2f})"
    )
    for name, value, note in rows:
        print(f"  {name:<{width}}  {value:>14}  {note}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.json.with_name(args.json.name + ".tmp")
        tmp.write_text(json.dumps(result, indent=2))
        os.replace(tmp, args.json)
    return result


if __name__ == "__main__":
    main()
