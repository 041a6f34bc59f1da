"""Shipping a finished RL run (``benchmarks/train_rl.py --ship DEST``): its best policy,
learning curve and summary copied to ``DEST`` with a README generated from the policy's
provenance (the shipped baselines under ``checkpoints/rl/``)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from controller.rl import load_policy
from core.cli import UsageError
from core.io import atomic_path, atomic_write

# What --ship copies from a finished run (plus a generated README.md).
SHIPPED_FILES = ("policy.json", "policy.safetensors", "curve.csv", "curve.png", "run.json")


def ship_policy(run_dir: Path, dest: Path) -> Path:
    """Copy a finished run's best policy, learning curve and summary to ``dest`` (each file
    atomically) with a README generated from the provenance; the policy is loaded first, so
    a damaged export is refused rather than shipped."""
    run_dir, dest = Path(run_dir), Path(dest)
    missing = [f for f in SHIPPED_FILES if not (run_dir / f).is_file()]
    if missing:
        raise UsageError(f"--ship: {run_dir} is not a finished run (missing {', '.join(missing)})")
    load_policy(run_dir)  # checks format and the weights' sha256
    dest.mkdir(parents=True, exist_ok=True)
    for f in SHIPPED_FILES:
        with atomic_path(dest / f) as tmp:
            shutil.copyfile(run_dir / f, tmp)
    meta = json.loads((run_dir / "policy.json").read_text())
    prov, run = meta["provenance"], json.loads((run_dir / "run.json").read_text())
    lo, hi = prov["eval_success_ci"]
    lines = [
        f"# rl:{dest.name} - {prov['algo'].upper()} on TactilePushGoal-v0 "
        f"({meta['env']['suite']} tasks)",
        "",
        "| | |",
        "|---|---|",
        f"| held-out success (best evaluation) | {prov['eval_success']:.2f} [{lo:.2f}, {hi:.2f}] "
        f"on {prov['eval_episodes']} tasks (task seeds "
        f"{prov['eval_task_seeds'][0]}..{prov['eval_task_seeds'][1]}) |",
        f"| reached at | {prov['steps']} of {run['num_timesteps']} steps |",
        f"| final error | {prov['eval_pos_err_cm']:.2f} cm / {prov['eval_yaw_err_deg']:.1f} deg |",
        f"| training wall time | {run['wall_s'] / 60:.0f} min |",
        f"| exported by | `{prov['command']}` |",
    ]
    if run["command"] != prov["command"]:
        lines.append(f"| run ended by | `{run['command']}` |")
    lines += [
        f"| shipped by | the same command with `--ship {dest}` |",
        "",
        "The best of the run's evaluations on the same held-out tasks is an optimistic estimate;",
        "the benchmark's rows (docs/rl.md) are measured on other tasks.",
        "",
        "- `policy.safetensors` + `policy.json`: the deterministic actor, loaded without pickle by",
        "  `controller.rl.load_policy` (sha256 checked); `policy.json` holds the env settings and",
        "  the provenance (command, code version, time, task seeds, package versions).",
        f"- `curve.csv` / `curve.png`: the learning curve (held-out success every "
        f"{prov['config']['eval_every']} steps,",
        "  Wilson 95% CIs); `run.json`: the run's summary.",
        "",
        "`tests/test_rl.py::test_shipped_policy_reproduces_its_recorded_figures` re-evaluates it",
        "on the same held-out tasks and matches the recorded figures.",
    ]
    text = "\n".join(lines) + "\n"
    with atomic_write(dest / "README.md") as f:
        f.write(text)
    print(f"shipped {run_dir} -> {dest}")
    return dest
