"""Accuracy of a checkpoint's object-pose readout over the horizon, latent vs pixel rollout.

    python benchmarks/readout_accuracy.py runs/spots/best data/visually_identical/test_unseen
        [--stride 8] [--seed 0] [--json out.json]

For every window (context c, horizon h) of the trials, the model rolls out with its learned
prior twice: in latent mode (``decode=False``, the planner's fast path) and in pixel mode
(decoding each frame and encoding it again), and its pose readout is compared with the
simulator's true pose of the target object (the files' ``object_pose`` ground truth, used here
for evaluation only). The reference row "object stands still" repeats the last context pose.
A checkpoint with a trained pose-change readout (``delta_readout``, training for control) adds
the row "pose change (belief)": the context filtered by the belief API
(``WorldModel.rollout_belief``), the predicted change added to the last observed true pose
(the controller adds it to its marker estimate). ``--horizon`` evaluates more steps than the
model's training horizon (e.g. 10). Prints position error (cm) and yaw error (deg) per step.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from core.io import check_writable, write_json


def _yaw_err(a, b):
    return (a - b).add(math.pi).remainder(2 * math.pi).sub(math.pi).abs()


def main(argv=None) -> dict:
    import torch
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from worldmodel import checkpoint
    from worldmodel.data import PushDataset
    from worldmodel.data.commanded import pose_input_of

    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("data", nargs="+", type=Path, help="HDF5 files or directories")
    ap.add_argument("--stride", type=int, default=8, help="window stride")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0, help="seed of the prior's samples")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--horizon", type=int, default=None, help="steps after the context (default: model's)"
    )
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    if a.stride < 1 or a.batch_size < 1:
        ap.error(f"--stride and --batch-size must be >= 1, got {a.stride}, {a.batch_size}")
    if a.horizon is not None and a.horizon < 1:
        ap.error(f"--horizon must be >= 1, got {a.horizon}")
    if a.json is not None:
        try:
            check_writable(a.json, "--json")
        except ValueError as e:
            ap.error(str(e))
    torch.set_num_threads(a.threads)
    model, norm, _ = checkpoint.load(a.checkpoint)
    change = bool(getattr(model, "predicts_pose_change", False))
    if not model.predicts_object_pose and not change:
        ap.error(f"{a.checkpoint} has no trained object-pose readout (predicts_object_pose)")
    c, h = model.context, a.horizon or model.horizon
    ds = PushDataset(
        [str(p) for p in a.data], context=c, horizon=h, stride=a.stride, split="all",
        normalizer=norm, ground_truth=True, pose_input=pose_input_of(model),
    )  # fmt: skip
    rows = (("latent", "pixel") if model.predicts_object_pose else ()) + (
        ("change",) if change else ()
    )
    rows = (*rows, "still")
    pos = {k: torch.zeros(h, dtype=torch.float64) for k in rows}
    yaw = {k: torch.zeros(h, dtype=torch.float64) for k in rows}
    n = 0
    model.eval()
    for b in tqdm(DataLoader(ds, batch_size=a.batch_size), desc="windows", unit="batch"):
        true = b["target_pose"][:, c:].double()  # (B, h, 3) x, y, yaw
        last = b["target_pose"][:, c - 1 : c].double()
        if change:
            g = torch.Generator().manual_seed(a.seed)
            d = model.rollout_belief(b, generator=g)["pose_change"].double()
            p = last + d
            pos["change"] += (p[..., :2] - true[..., :2]).norm(dim=-1).sum(0)
            yaw["change"] += _yaw_err(p[..., 2], true[..., 2]).sum(0)
        for mode, decode in (("latent", False), ("pixel", True)):
            if mode not in rows:
                continue
            g = torch.Generator().manual_seed(a.seed)
            with torch.inference_mode():
                p = model.rollout(b, decode=decode, generator=g)["object_pose"].double()
            pos[mode] += (p[..., :2] - true[..., :2]).norm(dim=-1).sum(0)
            yaw[mode] += _yaw_err(torch.atan2(p[..., 3], p[..., 2]), true[..., 2]).sum(0)
        pos["still"] += (last[..., :2] - true[..., :2]).norm(dim=-1).sum(0)
        yaw["still"] += _yaw_err(last[..., 2], true[..., 2]).sum(0)
        n += true.shape[0]
    result = {
        k: {
            "pos_err_cm": [100 * float(v) / n for v in pos[k]],
            "yaw_err_deg": [math.degrees(float(v) / n) for v in yaw[k]],
        }
        for k in rows
    }
    names = {
        "latent": "latent (fast path)",
        "pixel": "pixel (exact)",
        "change": "pose change (belief)",
        "still": "object stands still",
    }
    print(f"{a.checkpoint}: {n} windows, readout vs true pose, cm / deg per step")
    print("| rollout | " + " | ".join(f"step {i + 1}" for i in range(h)) + " |")
    print("|---" * (h + 1) + "|")
    for k in rows:
        cells = [
            f"{p:.2f} / {y:.1f}"
            for p, y in zip(result[k]["pos_err_cm"], result[k]["yaw_err_deg"], strict=True)
        ]
        print(f"| {names[k]} | " + " | ".join(cells) + " |")
    out = {"checkpoint": str(a.checkpoint), "windows": n, "seed": a.seed, "rows": result}
    if a.json:
        write_json(a.json, out)
    return out


if __name__ == "__main__":
    main()
