"""How often the fast (latent) and the exact (pixel) planning modes pick the same action.

    python benchmarks/fast_vs_exact.py runs/spots/best [--episodes 4] [--steps 12]
        [--planner cem] [--horizon 5] [--population 256] [--iterations 1] [--seed 0]
        [--suite reach] [--json out.json]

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

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from benchmarks.arms import BUILTIN, check_predictor, label
from benchmarks.common import BenchConfig, PlannerOptions, get_env, make_controller, make_tasks
from core.cli import cli_main, option, parse_config
from core.io import check_writable, write_json
from envs.tasks import get_suite

PROG = "fast_vs_exact"


@dataclass
class FastVsExactConfig:
    """The checkpoint, the episodes and decisions compared, and both modes' planner."""

    checkpoint: str = option(help="a world-model checkpoint dir", positional=True)
    episodes: int = option(4, help="paired episodes (the benchmark's, unseen corner patches)")
    steps: int = option(12, help="decisions compared per episode")
    planner: PlannerOptions = option(
        default_factory=lambda: PlannerOptions(population=256, iterations=1),
        help="both modes' planner (the same budget and seed)",
    )
    seed: int = option(0, help="seed of the paired episodes")
    suite: str = option("reach", help="task suite (envs.tasks.SUITES)")
    tol: float = option(0.25, help="agreement radius (action units)")
    threads: int = option(1, help="torch threads")
    json: Path | None = option(None, help="write the summary and every decision as JSON")

    def __post_init__(self) -> None:
        for name in ("episodes", "steps", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")
        if not self.tol > 0:
            raise ValueError(f"--tol must be > 0, got {self.tol}")
        if self.checkpoint in BUILTIN:
            raise ValueError(
                f"checkpoint must be a world-model checkpoint directory, got {self.checkpoint!r}"
            )
        self.checkpoint = check_predictor(self.checkpoint)
        get_suite(self.suite)  # an unknown name: ValueError listing the known ones
        self.bench("fast")  # the planner's options check themselves
        if self.json is not None:
            check_writable(self.json, "--json")

    def bench(self, mode: str) -> BenchConfig:
        """The benchmark config of one planning mode."""
        return BenchConfig(
            predictor=[self.checkpoint], episodes=self.episodes, seed=self.seed,
            planner=self.planner, mode=mode,
        )  # fmt: skip


def parse_args(argv: list[str] | None = None) -> FastVsExactConfig:
    """The config from the command line (bad values: one line on stderr, exit 2)."""
    return parse_config(FastVsExactConfig, argv, prog=PROG, description=__doc__)


def run(a: FastVsExactConfig) -> dict:
    """Compare the modes decision by decision; prints the table, returns the summary."""
    torch.set_num_threads(a.threads)
    modes = {m: a.bench(m) for m in ("exact", "fast")}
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
        "population": a.planner.population,
        "iterations": a.planner.iterations,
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


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    return cli_main(FastVsExactConfig, run, argv, prog=PROG, description=__doc__, resumable=False)


if __name__ == "__main__":
    sys.exit(main())
