"""Environment demo: straight pushes in TactilePush-v0, saved as a GIF with a summary table.

    python -m envs.demo                                   # the box with three friction patches
    python -m envs.demo --scenario household --seeds 0 1 2
    python envs/demo.py --patches corner_bl corner_br --steps 40 --out results/env_demo

Writes ``OUT/<scenario>.gif`` (rendered frames, one panel per run, side by side),
``OUT/<scenario>_obs.png`` (the 64 x 64 observations at the start and the end of each run,
scaled x4) and ``OUT/<scenario>_summary.json``; prints the summary table.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
from tqdm import tqdm

from envs.catalog import FRICTION_PATCHES
from envs.tactile_push import TactilePushEnv
from envs.video import write_video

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
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument(
        "--scenario", default="visually_identical", choices=["visually_identical", "household"]
    )
    p.add_argument(
        "--patches",
        nargs="+",
        default=["corner_fl", "corner_fr", "none"],
        help=f"visually_identical: friction patches to compare ({FRICTION_PATCHES})",
    )
    p.add_argument(
        "--seeds",
        nargs="+",
        type=int,
        default=[0, 1, 2],
        help="household: one sampled scene per seed",
    )
    p.add_argument("--steps", type=int, default=30, help="control steps per push (10 per second)")
    p.add_argument("--render-size", type=int, default=240)
    p.add_argument("--out", type=Path, default=Path("results/env_demo"))
    args = p.parse_args(argv)
    if args.steps < 1:
        p.error(f"--steps must be >= 1, got {args.steps}")
    bad = [x for x in args.patches if x not in FRICTION_PATCHES]
    if bad:
        p.error(f"unknown patch(es) {bad}; allowed: {FRICTION_PATCHES}")

    env = TactilePushEnv(args.scenario, render_mode="rgb_array", render_size=args.render_size)
    if args.scenario == "visually_identical":
        runs = {f"patch={x}": ({**BOX_PUSH, "friction_patch": x}, 0) for x in args.patches}
    else:
        runs = {f"seed={s}": (None, s) for s in args.seeds}
    results = {}
    for name, (options, seed) in tqdm(runs.items(), desc="pushes"):
        results[name] = run(env, options, seed, args.steps)
    env.close()

    args.out.mkdir(parents=True, exist_ok=True)
    n = max(len(r["frames"]) for r in results.values())
    panels = [r["frames"] + [r["frames"][-1]] * (n - len(r["frames"])) for r in results.values()]
    video = [np.concatenate([p[t] for p in panels], axis=1) for t in range(n)]
    gif = write_video(video, args.out / f"{args.scenario}.gif", fps=10)
    rows = [np.concatenate(r["obs"], axis=1) for r in results.values()]
    strip = np.kron(np.concatenate(rows, axis=0), np.ones((4, 4, 1), np.uint8))
    import imageio.v2 as imageio

    png = args.out / f"{args.scenario}_obs.png"
    tmp = png.with_name(".tmp_" + png.name)
    imageio.imwrite(tmp, strip, format="PNG")
    os.replace(tmp, png)
    summary = {
        name: {k: v for k, v in r.items() if k not in ("frames", "obs")}
        for name, r in results.items()
    }
    meta = {"scenario": args.scenario, "steps": args.steps, "runs": summary}
    js = args.out / f"{args.scenario}_summary.json"
    js.with_name(".tmp_" + js.name).write_text(json.dumps(meta, indent=2))
    os.replace(js.with_name(".tmp_" + js.name), js)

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
    main()
