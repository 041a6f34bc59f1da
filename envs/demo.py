"""Environment demo: straight pushes in TactilePush-v0, saved as a GIF with a summary table.

    python -m envs.demo                                   # the box with three friction patches
    python -m envs.demo --scenario household --seeds 0 1 2
    python -m envs.demo --patches corner_bl corner_br --steps 40 --out results/env_demo

Writes ``OUT/<scenario>.gif`` (rendered frames, one panel per run, side by side),
``OUT/<scenario>_obs.png`` (the 64 x 64 observations at the start and the end of each run,
scaled x4) and ``OUT/<scenario>_summary.json``; prints the summary table.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
from tqdm import tqdm

from core.cli import option, parse_config, run_cli
from core.io import atomic_path, check_writable_dir, write_json
from core.patches import FRICTION_PATCHES
from envs.tactile_push import TactilePushEnv
from envs.video import write_video


@dataclass
class DemoConfig:
    scenario: str = option(
        "visually_identical",
        help="scenario to push in",
        choices=("visually_identical", "household"),
    )
    patches: list[str] = option(
        default_factory=lambda: ["corner_fl", "corner_fr", "none"],
        help="visually_identical: friction patches to compare",
        choices=FRICTION_PATCHES,
    )
    seeds: list[int] = option(
        default_factory=lambda: [0, 1, 2], help="household: one sampled scene per seed"
    )
    steps: int = option(30, help="control steps per push (10 per second)")
    render_size: int = option(240, help="side of the rendered frames (px, 16-2048)")
    out: Path = option(Path("results/env_demo"), help="output folder")

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"--steps must be >= 1, got {self.steps}")
        if not 16 <= self.render_size <= 2048:
            raise ValueError(f"--render-size must be in [16, 2048], got {self.render_size}")
        if not self.patches or not self.seeds:
            raise ValueError("--patches and --seeds need at least one value")
        check_writable_dir(self.out, "--out")


BOX_PUSH = {"object_pose": (0.0, 0.0, 0.0), "ee_start": (-0.075, 0.0), "goal": (0.12, 0.0, 0.0)}


def run(env: TactilePushEnv, options: dict | None, seed: int, steps: int) -> dict:
    """One straight push from the start towards the target's centre; returns frames + figures."""
    obs, info = env.reset(seed=seed, options=options)
    direction = info["object_pose"][:2] - obs["ee_pose"][:2]
    action = (direction / np.linalg.norm(direction)).astype(np.float32)
    frames, first = [env.render()], obs["image"]
    normal, contact, slip = [], 0, 0
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(action)
        frames.append(env.render())
        normal.append(float(obs["tactile"][..., 0].sum()))
        contact += info["contact"]
        slip += info["slip"]
        if terminated or truncated:
            break
    return {
        "frames": frames,
        "obs": (first, obs["image"]),
        "final_pose": [float(v) for v in info["object_pose"]],
        "final_yaw_deg": math.degrees(info["object_pose"][2]),
        "mean_normal_N": float(np.mean(normal)),
        "contact_steps": int(contact),
        "slip_steps": int(slip),
        "pos_err": float(info["pos_err"]),
    }


def main(argv: list[str] | None = None) -> dict:
    args = parse_config(DemoConfig, argv, prog="python -m envs.demo", description=__doc__)
    env = TactilePushEnv(args.scenario, render_mode="rgb_array", render_size=args.render_size)
    if args.scenario == "visually_identical":
        runs = {f"patch={x}": ({**BOX_PUSH, "friction_patch": x}, 0) for x in args.patches}
    else:
        runs = {f"seed={s}": (None, s) for s in args.seeds}
    results = {}
    for name, (options, seed) in tqdm(runs.items(), desc="pushes"):
        results[name] = run(env, options, seed, args.steps)
    env.close()

    n = max(len(r["frames"]) for r in results.values())
    panels = [r["frames"] + [r["frames"][-1]] * (n - len(r["frames"])) for r in results.values()]
    video = [np.concatenate([p[t] for p in panels], axis=1) for t in range(n)]
    gif = write_video(video, args.out / f"{args.scenario}.gif", fps=10)
    rows = [np.concatenate(r["obs"], axis=1) for r in results.values()]
    strip = np.kron(np.concatenate(rows, axis=0), np.ones((4, 4, 1), np.uint8))
    png = args.out / f"{args.scenario}_obs.png"
    with atomic_path(png) as tmp:
        imageio.imwrite(tmp, strip, format="PNG")
    summary = {
        name: {k: v for k, v in r.items() if k not in ("frames", "obs")}
        for name, r in results.items()
    }
    meta = {"scenario": args.scenario, "steps": args.steps, "runs": summary}
    js = args.out / f"{args.scenario}_summary.json"
    write_json(js, meta, indent=2)

    print(
        f"\n{'run':<18} {'final yaw':>10} {'final x, y (m)':>18} {'mean N':>8} "
        f"{'contact':>8} {'slip':>5}"
    )
    for name, r in summary.items():
        x, y, _ = r["final_pose"]
        print(
            f"{name:<18} {r['final_yaw_deg']:>9.1f}° {f'{x:+.3f}, {y:+.3f}':>18} "
            f"{r['mean_normal_N']:>8.2f} {r['contact_steps']:>8d} {r['slip_steps']:>5d}"
        )
    print(f"\nwrote {gif}, {png}, {js}")
    return meta


if __name__ == "__main__":
    sys.exit(run_cli(lambda: main() and None, "python -m envs.demo", resumable=False))
