"""How often the fast (latent) and the exact (pixel) planning modes pick the same action.

    python benchmarks/fast_vs_exact.py runs/spots/best [--episodes 4] [--steps 12]
        [--population 256] [--iterations 1] [--seed 0] [--suite reach] [--json out.json]

Both modes plan with the same checkpoint, planner, cost, filter and seed from the same
observations: on each of the benchmark's paired episodes (``benchmarks.common.make_tasks``, unseen
corner patches) the env is driven by the *exact* mode's action, and at every step the fast mode
also plans from the same observation history (each mode keeps its own warm start, as it would
in closed loop). Per decision it records the distance between the two planned first actions
(action units, the box is [-1, 1]^2) and whether they agree (distance < --tol), the cosine of
the angle between them, and both modes' plan + filter times. The success-rate difference of the
modes comes from ``push_to_goal.py --mode fast`` vs ``--mode exact`` on the same episodes.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks.common import (
    BUILTIN,
    BenchConfig,
    check_predictor,
    get_env,
    label,
    make_controller,
    make_tasks,
)
from core.cli import ArgumentParser
from core.io import check_writable, write_json


def parse_args(argv=None) -> argparse.Namespace:
    ap = ArgumentParser(
        prog="fast_vs_exact",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("checkpoint", help="a world-model checkpoint dir")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--steps", type=int, default=12, help="decisions compared per episode")
    ap.add_argument("--population", type=int, default=256)
    ap.add_argument("--iterations", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--suite", default="reach", help="task suite (envs.tasks.SUITES)")
    ap.add_argument("--tol", type=float, default=0.25, help="agreement radius (action units)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    for name in ("episodes", "steps", "population", "iterations", "threads"):
        if getattr(a, name) < 1:
            ap.error(f"--{name} must be >= 1, got {getattr(a, name)}")
    if not a.tol > 0:
        ap.error(f"--tol must be > 0, got {a.tol}")
    if a.checkpoint in BUILTIN:
        ap.error(f"checkpoint must be a world-model checkpoint directory, got {a.checkpoint!r}")
    try:
        a.checkpoint = check_predictor(a.checkpoint)
        from envs.tasks import get_suite

        get_suite(a.suite)  # an unknown name: ValueError listing the known ones
        if a.json is not None:
            check_writable(a.json, "--json")
    except ValueError as e:
        ap.error(str(e))
    return a


def main(argv=None) -> dict:
    import torch
    from tqdm import tqdm

    a = parse_args(argv)
    torch.set_num_threads(a.threads)
    modes = {
        m: BenchConfig(
            predictor=[a.checkpoint], episodes=a.episodes, seed=a.seed,
            population=a.population, iterations=a.iterations, mode=m,
        )
        for m in ("exact", "fast")
    }  # fmt: skip
    tasks = make_tasks("visually_identical", a.suite, modes["exact"])
    env = get_env("visually_identical", modes["exact"].object_set)
    rows = []
    bar = tqdm(total=a.episodes * a.steps, desc="fast vs exact", unit="decision")
    for job in tasks:
        ctrl = {m: make_controller(a.checkpoint, cfg, seed=job["seed"]) for m, cfg in modes.items()}
        obs, info = env.reset(seed=job["seed"], options=job["task"])
        for c in ctrl.values():
            c.reset(env, obs, info)
        for t in range(a.steps):
            out = {}
            for m, c in ctrl.items():
                t0 = time.perf_counter()
                u, log = c.act(obs, info)
                out[m] = (np.asarray(log["u_plan"]), u, 1e3 * (time.perf_counter() - t0))
            d = float(np.linalg.norm(out["fast"][0] - out["exact"][0]))
            nf, ne = np.linalg.norm(out["fast"][0]), np.linalg.norm(out["exact"][0])
            cos = float(out["fast"][0] @ out["exact"][0] / (nf * ne)) if nf * ne > 1e-9 else 1.0
            rows.append(
                {
                    "episode": job["episode"],
                    "t": t,
                    "patch": job["patch"],
                    "u_fast": out["fast"][0].tolist(),
                    "u_exact": out["exact"][0].tolist(),
                    "distance": d,
                    "agree": d < a.tol,
                    "cosine": cos,
                    "fast_ms": out["fast"][2],
                    "exact_ms": out["exact"][2],
                }
            )
            obs, _, terminated, truncated, info = env.step(out["exact"][1].astype(np.float32))
            for c in ctrl.values():
                c.observe(obs, info)
            bar.update(1)
            if terminated or truncated:
                break
    bar.close()
    dist = np.array([r["distance"] for r in rows])
    summary = {
        "checkpoint": a.checkpoint,
        "decisions": len(rows),
        "agreement_rate": float(np.mean([r["agree"] for r in rows])),
        "tol": a.tol,
        "distance_median": float(np.median(dist)),
        "distance_mean": float(dist.mean()),
        "cosine_mean": float(np.mean([r["cosine"] for r in rows])),
        "fast_ms_median": float(np.median([r["fast_ms"] for r in rows])),
        "exact_ms_median": float(np.median([r["exact_ms"] for r in rows])),
        "population": a.population,
        "iterations": a.iterations,
        "seed": a.seed,
    }
    print("| checkpoint | decisions | agree (< tol) | distance median / mean | mean cosine "
          "| fast ms | exact ms |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    s = summary
    print(
        f"| {label(a.checkpoint)} | {s['decisions']} | {s['agreement_rate']:.2f} "
        f"(tol {a.tol}) | {s['distance_median']:.3f} / {s['distance_mean']:.3f} "
        f"| {s['cosine_mean']:.2f} | {s['fast_ms_median']:.0f} | {s['exact_ms_median']:.0f} |"
    )
    if a.json:
        write_json(a.json, {"summary": summary, "decisions": rows})
        print(f"wrote {a.json}")
    return summary


if __name__ == "__main__":
    main()
