"""What a model's belief predicts about the object: its pose-change readout on whole trials.

A trial is filtered through the belief API (``WorldModel.rollout_belief``: one teacher-forced
step per observed frame from the trial's first frame), then the prior imagines ``horizon``
steps with the trial's own future fingertip poses; the pose-change readout (relative to the
last observed frame) is compared with the simulator's true change. "The object stands still"
(persistence) predicts no change, so its error is the size of the true change.

Used by ``benchmarks/belief_accuracy.py`` (the issue-10 tables) and
``benchmarks.ship_checkpoints`` (the shipped checkpoints' recorded figures).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from worldmodel.data import PushDataset

KEYS = ("image", "tactile", "pose", "raw_tactile", "tactile_baseline", "target_pose", "contact")

__all__ = [
    "KEYS",
    "load_whole_trials",
    "pose_change_errors",
    "predict_change",
    "rotation_signs",
    "wrap",
]


def wrap(a):
    """Angles wrapped to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def load_whole_trials(
    paths: Iterable[str | Path],
    context: int,
    normalizer: Any,
    batch_size: int = 25,
    pose_input: str = "measured",
) -> tuple[list[dict[str, torch.Tensor]], np.ndarray]:
    """Every trial of ``paths`` whole, in batches (the ``KEYS`` of ``PushDataset`` items, in
    the checkpoint's ``normalizer`` and ``pose_input``), and each trial's mirrored-pair
    ``group`` (-1: none). The trials must all have one length (as one collected split has)."""
    from torch.utils.data import DataLoader

    files = [str(p) for p in paths]
    kw = dict(
        split="all",
        normalizer=normalizer,
        ground_truth=True,
        whole_trials=True,
        pose_input=pose_input,
    )
    lengths = {t.length for t in PushDataset(files, context=context, horizon=0, **kw).trials}
    if len(lengths) != 1:
        raise ValueError(f"trials of several lengths {sorted(lengths)}; pass one length's files")
    ds = PushDataset(files, context=context, horizon=lengths.pop() - context, **kw)
    loader = DataLoader(ds, batch_size=batch_size, shuffle=False)
    return [{k: b[k] for k in KEYS} for b in loader], ds.trial_groups()


def predict_change(
    model, batch: dict, rows, observed: int, horizon: int, seed: int, samples: int = 1
):
    """Pose change (n, horizon, 3) (dx m, dy m, dyaw rad) of ``batch[rows]`` after filtering
    their first ``observed`` frames; the noise seeded by ``seed``. ``samples`` > 1 averages
    that many filter + prior draws: the belief's expected change rather than one sample's."""
    if not isinstance(samples, int) or samples < 1:
        raise ValueError(f"samples={samples!r}; must be an int >= 1")
    sub = {k: batch[k][rows, : observed + horizon] for k in ("image", "tactile", "pose")}
    g = torch.Generator().manual_seed(seed)
    total = None
    with torch.no_grad():
        for _ in range(samples):
            d = model.rollout_belief(sub, observed=observed, generator=g)["pose_change"].double()
            total = d if total is None else total + d
            if not model.config.stochastic:  # every draw is the same
                return total
    return total / samples


def pose_change_errors(
    model,
    batches: list[dict],
    horizon: int = 10,
    every: int = 4,
    seed: int = 0,
    samples: int = 1,
) -> dict[str, np.ndarray]:
    """Per-trial errors of the pose-change readout and of persistence, (n_trials, horizon).

    Observation points o = c, c + every, ... while o + horizon frames exist; per trial the
    errors are averaged over its points; ``samples``: see :func:`predict_change`. Returns
    ``pos`` and ``pos_still`` (m), ``yaw`` and ``yaw_still`` (deg)."""
    c = model.context
    out: dict[str, list] = {"pos": [], "yaw": [], "pos_still": [], "yaw_still": []}
    for b in batches:
        tp = b["target_pose"].double()  # (B, T, 3)
        B, T = tp.shape[:2]
        points = list(range(c, T - horizon + 1, every))
        if not points:
            raise ValueError(f"trials of {T} frames are too short for {horizon} steps after {c}")
        acc = {k: torch.zeros(B, horizon, dtype=torch.float64) for k in out}
        for o in points:
            d = predict_change(model, b, slice(None), o, horizon, seed, samples)
            true = tp[:, o : o + horizon] - tp[:, o - 1 : o]
            true[..., 2] = wrap(true[..., 2])
            acc["pos"] += (d[..., :2] - true[..., :2]).norm(dim=-1)
            acc["yaw"] += wrap(d[..., 2] - true[..., 2]).abs()
            acc["pos_still"] += true[..., :2].norm(dim=-1)
            acc["yaw_still"] += true[..., 2].abs()
        for k in out:
            out[k].append(acc[k] / len(points))
    res = {k: torch.cat(v).numpy() for k, v in out.items()}
    for k in ("yaw", "yaw_still"):
        res[k] = np.degrees(res[k])
    return res


def rotation_signs(
    model,
    batches: list[dict],
    horizon: int = 10,
    onset_delay: int = 5,
    seed: int = 0,
    samples: int = 1,
) -> list[tuple[int, float, float]]:
    """Per trial with a contact onset t_c (first frame in contact) and o = t_c + onset_delay
    inside [c, T - horizon]: (trial index, predicted yaw change, true yaw change) over the
    ``horizon`` steps after frame o - 1 (rad). Trials without such an o are left out."""
    c = model.context
    recs: list[tuple[int, float, float]] = []
    base = 0
    for b in batches:
        tp = b["target_pose"].double()
        B, T = tp.shape[:2]
        contact = b["contact"].bool()
        onset = torch.where(contact.any(1), contact.float().argmax(1), torch.full((B,), -1))
        obs_at = onset + onset_delay
        ok = (onset >= 0) & (obs_at >= c) & (obs_at <= T - horizon)
        for o in sorted({int(x) for x in obs_at[ok]}):
            rows = torch.nonzero(ok & (obs_at == o)).flatten()
            d = predict_change(model, b, rows, o, horizon, seed, samples)
            true = wrap(tp[rows, o - 1 + horizon, 2] - tp[rows, o - 1, 2])
            for r, p, t in zip(rows.tolist(), d[:, -1, 2].tolist(), true.tolist(), strict=True):
                recs.append((base + r, p, t))
        base += B
    return sorted(recs)
