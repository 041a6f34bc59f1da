"""What the belief knows: pose-change prediction against persistence, and the rotation's sign
on mirrored-patch pairs, per trial with paired 95% confidence intervals, over training seeds.

    python benchmarks/belief_accuracy.py runs/ship/data/visually_identical/test_unseen \\
        --models svg=checkpoints/svg,runs/svg_s1/best spots=checkpoints/spots,runs/spots_s1/best \\
        --json results/belief_accuracy.json

Both measures filter each whole trial through the belief API (``WorldModel.rollout_belief``:
one teacher-forced step per observed frame from the trial's first frame, then the prior
imagines the rest with the trial's own future fingertip poses), and compare the pose-change
readout with the simulator's true object pose (ground truth, evaluation only).

- **Pose change vs persistence.** At observation points ``o = c, c + every, ...`` (while
  ``o + horizon`` frames exist) the predicted change of the object pose k steps ahead
  (relative to frame o - 1) against the true change; persistence ("the object stands still")
  predicts no change, so its error is the true change. Per trial the errors are averaged over
  its observation points; the table gives, per step k, the model's and persistence's mean
  error and the paired difference model - persistence with its 95% t interval over trials
  (with several seeds: each trial's error averaged over the seeds first), and the reduction in
  percent (the interval divided by persistence's mean).
- **Rotation sign.** Trials of mirrored pairs (collection attribute ``group`` >= 0: the same
  start and pushes under mirrored hidden patches, only touch tells them apart) whose object
  turns by at least ``--min-yaw-deg`` over the ``horizon`` steps after the observation point
  ``o = contact onset + --onset-delay`` (0.5 s at dt = 0.1 s): is the sign of the predicted
  yaw change right? Accuracy with a Wilson interval (chance is 0.5), per seed and pooled.
- ``--ablation anaesthetised`` also runs every tactile model with the taxels held at the
  trial's no-contact reading (``worldmodel.data.anaesthetise``), a check that touch is read.
  ``commanded`` feeds a measured-pose model the commanded fingertip path instead
  (``worldmodel.data.commanded``): the measured path yields to the contact forces, so it
  carries a trace of what the taxels tell; ``anaesthetised+commanded`` takes both away.
  Models trained on commanded poses (``pose_input="commanded"``) never see the measured path
  and skip the ``commanded`` ablations.
- **Paired against the first model** (with two or more models): per trial, each model's error
  minus the first model's (same ablation; 95% t interval over trials), and an exact McNemar
  test on the rotation-sign trials both score.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from benchmarks.stats import mcnemar, mean_ci, wilson_interval
from core.cli import UsageError, cli_main, option
from core.io import check_writable, write_json
from worldmodel import checkpoint
from worldmodel.data import anaesthetise
from worldmodel.data.commanded import pose_input_of
from worldmodel.evaluation.belief import load_whole_trials, pose_change_errors, rotation_signs

PROG = "belief_accuracy"
ABLATIONS = ["none", "anaesthetised", "commanded", "anaesthetised+commanded"]


def parse_models(items: list[str]) -> dict[str, list[Path]]:
    """``NAME=DIR[,DIR...]`` (one directory per training seed) -> {name: [dirs]}."""
    out: dict[str, list[Path]] = {}
    for item in items:
        name, sep, dirs = item.partition("=")
        if not sep or not name or not dirs:
            raise ValueError(f"--models {item!r}: expected NAME=DIR[,DIR...]")
        paths = [Path(d) for d in dirs.split(",") if d]
        for p in paths:
            if not (p / "config.json").is_file():
                raise ValueError(f"--models {item!r}: {p} is not a checkpoint directory")
        out[name] = paths
    return out


@dataclass
class BeliefConfig:
    """The test trials, the models (one checkpoint per training seed) and the measures."""

    data: list[Path] = option(help="HDF5 files or directories (test split)", positional=True)
    models: list[str] = option(help="NAME=DIR[,DIR...] per model", nargs="+")
    horizon: int = option(10, help="steps imagined")
    steps: list[int] = option(default_factory=lambda: [1, 5, 10], help="steps reported", nargs="+")
    every: int = option(4, help="frames between observation points")
    onset_delay: int = option(5, help="steps after contact onset")
    min_yaw_deg: float = option(2.0, help="smallest turn counted")
    ablation: list[str] = option(
        default_factory=lambda: ["none"], help="input ablations", choices=ABLATIONS, nargs="+"
    )
    batch_size: int = option(25, help="trials per batch")
    seed: int = option(0, help="seed of the prior's samples")
    samples: int = option(
        1, help="noise draws averaged per prediction (the belief's expected change)"
    )
    threads: int = option(2, help="torch threads")
    json: Path | None = option(None, help="also write the report here (JSON)")

    def __post_init__(self) -> None:
        for name in ("horizon", "every", "batch_size", "threads", "samples"):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}"
                )
        if self.onset_delay < 0:
            raise ValueError(f"--onset-delay must be >= 0, got {self.onset_delay}")
        bad = [s for s in self.steps if not 1 <= s <= self.horizon]
        if bad:
            raise ValueError(f"--steps {bad}: allowed are 1 .. --horizon ({self.horizon})")
        self.model_dirs()  # NAME=DIR[,DIR...] with checkpoint directories

    def model_dirs(self) -> dict[str, list[Path]]:
        """{name: [checkpoint dirs]} from ``--models``."""
        return parse_models(self.models)


def evaluate_checkpoint(model, norm, batches, args: BeliefConfig, ablation: str) -> dict:
    """Per-trial pose-change errors (n_trials, H) and rotation-sign records of one model."""
    if "anaesthetised" in ablation.split("+"):
        batches = [anaesthetise(b, norm) for b in batches]
    r = pose_change_errors(model, batches, args.horizon, args.every, args.seed, args.samples)
    r["sign"] = rotation_signs(
        model, batches, args.horizon, args.onset_delay, args.seed, args.samples
    )
    return r


def run(a: BeliefConfig) -> dict:
    """Score every (model, seed, ablation); print the tables and return the report."""
    if a.json is not None:
        try:
            check_writable(a.json, "--json")
        except ValueError as e:
            raise UsageError(str(e)) from None
    torch.set_num_threads(a.threads)
    results: dict = {}
    runs = [(n, p, ab) for n, ps in a.model_dirs().items() for ab in a.ablation for p in ps]
    for name, path, ablation in tqdm(runs, desc="checkpoints", unit="ckpt"):
        model, norm, _ = checkpoint.load(path)
        if not getattr(model, "predicts_pose_change", False):
            raise UsageError(f"{path}: no trained pose-change readout (delta_readout)")
        parts = ablation.split("+")
        pose_input = pose_input_of(model)
        if ("anaesthetised" in parts and not model.needs_tactile) or (
            "commanded" in parts and pose_input == "commanded"
        ):
            continue  # nothing to take away
        model.eval()
        # in this checkpoint's normalisation
        batches, groups = load_whole_trials(
            a.data,
            model.context,
            norm,
            a.batch_size,
            pose_input="commanded" if "commanded" in parts else pose_input,
        )
        r = evaluate_checkpoint(model, norm, batches, a, ablation)
        r["groups"] = groups
        results.setdefault((name, ablation), []).append((str(path), r))
    report = summarise(results, a)
    print_report(report, a)
    if a.json:
        write_json(a.json, report)
    return report


def summarise(results: dict, a: BeliefConfig) -> dict:
    rows = []
    per_row: dict = {}  # (name, ablation) -> (pos, yaw, {trial: sign right})
    for (name, ablation), runs in results.items():
        seeds = [r for _, r in runs]
        still_p, still_y = seeds[0]["pos_still"], seeds[0]["yaw_still"]
        pos = np.mean([r["pos"] for r in seeds], 0)  # (trials, H): seeds averaged per trial
        yaw = np.mean([r["yaw"] for r in seeds], 0)
        steps = {}
        for k in a.steps:
            i = k - 1
            cell = {}
            for what, m, s, unit in (("pos", pos, still_p, 100.0), ("yaw", yaw, still_y, 1.0)):
                diff = (m[:, i] - s[:, i]) * unit
                mean, lo, hi = mean_ci(diff)
                base = float(s[:, i].mean()) * unit
                per_seed = [
                    100 * (1 - float(r[what][:, i].mean()) / float(s[:, i].mean())) for r in seeds
                ]
                cell[what] = {
                    "model": float(m[:, i].mean()) * unit,
                    "still": base,
                    "diff": mean,
                    "diff_ci": [lo, hi],
                    "reduction_pct": -100 * mean / base,
                    "reduction_ci": [-100 * hi / base, -100 * lo / base],
                    "reduction_per_seed_pct": per_seed,
                }
            steps[k] = cell
        sign_rows = []  # per seed: {trial: sign right} of the counted mirrored-pair trials
        for r in seeds:
            g = r["groups"]
            sign_rows.append(
                {
                    row: (p > 0) == (t > 0)
                    for row, p, t in r["sign"]
                    if g[row] >= 0 and abs(math.degrees(t)) >= a.min_yaw_deg
                }
            )
        pooled = [x for s in sign_rows for x in s.values()]
        k = int(sum(pooled))
        per_row[name, ablation] = (pos, yaw, sign_rows[0])
        rows.append(
            {
                "model": name,
                "ablation": ablation,
                "checkpoints": [p for p, _ in runs],
                "trials": int(pos.shape[0]),
                "steps": steps,
                "rotation_sign": {
                    "n": len(pooled),
                    "accuracy": k / len(pooled) if pooled else None,
                    "ci": list(wilson_interval(k, len(pooled))) if pooled else None,
                    "per_seed": [
                        float(np.mean(list(s.values()))) if s else None for s in sign_rows
                    ],
                    "n_per_seed": [len(s) for s in sign_rows],
                },
            }
        )
    return {
        "config": json.loads(json.dumps(asdict(a), default=str)),
        "rows": rows,
        "paired": paired_against_first(per_row, a.steps),
    }


def paired_against_first(per_row: dict, steps: list[int]) -> list[dict]:
    """Each model minus the first model of the same ablation, per trial: position (cm) and
    yaw (deg) error differences at ``steps`` with 95% t intervals, and McNemar on the
    rotation-sign trials both score (the first seed's records)."""
    out = []
    names = list(dict.fromkeys(n for n, _ in per_row))
    for ablation in dict.fromkeys(ab for _, ab in per_row):
        here = [n for n in names if (n, ablation) in per_row]
        for name in here[1:]:
            (pa, ya, sa), (pb, yb, sb) = per_row[here[0], ablation], per_row[name, ablation]
            cell = {}
            for k in steps:
                i = k - 1
                dp = mean_ci((pb[:, i] - pa[:, i]) * 100.0)
                dy = mean_ci(yb[:, i] - ya[:, i])
                cell[k] = {
                    "pos_cm": {"diff": dp[0], "ci": [dp[1], dp[2]]},
                    "yaw_deg": {"diff": dy[0], "ci": [dy[1], dy[2]]},
                }
            trials = sorted(set(sa) & set(sb))
            out.append(
                {
                    "model": name,
                    "baseline": here[0],
                    "ablation": ablation,
                    "steps": cell,
                    "rotation_sign": mcnemar([sb[t] for t in trials], [sa[t] for t in trials]),
                }
            )
    return out


def print_report(report: dict, a: BeliefConfig) -> None:
    print("\n## Pose change vs persistence (per trial, paired; cm / deg)")
    head = "| model | ablation | seeds | " + " | ".join(
        f"step {k}: model / still / reduction [95% CI]" for k in a.steps
    )
    print(head + " |")
    print("|---" * (3 + len(a.steps)) + "|")
    for r in report["rows"]:
        cells = []
        for k in a.steps:
            p, y = r["steps"][k]["pos"], r["steps"][k]["yaw"]
            cells.append(
                f"{p['model']:.2f} / {p['still']:.2f} cm, {p['reduction_pct']:+.0f}% "
                f"[{p['reduction_ci'][0]:+.0f}, {p['reduction_ci'][1]:+.0f}]; "
                f"{y['model']:.1f} / {y['still']:.1f} deg, {y['reduction_pct']:+.0f}% "
                f"[{y['reduction_ci'][0]:+.0f}, {y['reduction_ci'][1]:+.0f}]"
            )
        print(f"| {r['model']} | {r['ablation']} | {len(r['checkpoints'])} | " + " | ".join(cells))
    print(
        f"\n## Rotation sign on mirrored pairs ({a.onset_delay} steps after contact onset, "
        f"turns >= {a.min_yaw_deg} deg over {a.horizon} steps)"
    )
    print("| model | ablation | n | accuracy [95% CI] | per seed |")
    print("|---|---|---|---|---|")
    for r in report["rows"]:
        s = r["rotation_sign"]
        if not s["n"]:
            print(f"| {r['model']} | {r['ablation']} | 0 | - | - |")
            continue
        per = ", ".join("-" if v is None else f"{v:.2f}" for v in s["per_seed"])
        print(
            f"| {r['model']} | {r['ablation']} | {s['n']} | {s['accuracy']:.2f} "
            f"[{s['ci'][0]:.2f}, {s['ci'][1]:.2f}] | {per} |"
        )

    if report["paired"]:
        print("\n## Paired per trial against the first model (model - first; 95% CI)")
        print(
            "| model - first | ablation | "
            + " | ".join(f"step {k}: position cm; yaw deg" for k in a.steps)
            + " | rotation sign: model-only / first-only, McNemar p |"
        )
        print("|---" * (3 + len(a.steps)) + "|")
        for r in report["paired"]:
            cells = []
            for k in a.steps:
                p, y = r["steps"][k]["pos_cm"], r["steps"][k]["yaw_deg"]
                cells.append(
                    f"{p['diff']:+.2f} [{p['ci'][0]:+.2f}, {p['ci'][1]:+.2f}]; "
                    f"{y['diff']:+.2f} [{y['ci'][0]:+.2f}, {y['ci'][1]:+.2f}]"
                )
            m = r["rotation_sign"]
            print(
                f"| {r['model']} - {r['baseline']} | {r['ablation']} | "
                + " | ".join(cells)
                + f" | {m['a_only']} / {m['b_only']}, p = {m['p_value']:.3g} |"
            )


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    return cli_main(BeliefConfig, run, argv, prog=PROG, description=__doc__, resumable=False)


if __name__ == "__main__":
    sys.exit(main())
