"""Train the touch step model (``worldmodel.models.touch_step``) on one-step touch samples.

    python benchmarks/dynamics_data.py --out data/touch/train --episodes 100 --seed 11 \\
        --suite turn-long-occluded --driver oracle-primitive --noise 0.2 --touch-steps 8 \\
        --every 40 --branches 32 --beliefs
    python benchmarks/train_touch.py --data data/touch/train --eval data/touch/eval \\
        --out runs/touch/additive --json results/touch/model_additive.json

Every sample is (state, action, patch hypothesis) -> (the box's pose change over the step, the
48 taxels it read), all hypotheses simulated from the same state (``dynamics_data.py
--touch-steps``). Only the seen patches are fitted: a training folder's unseen hypotheses are
refused, an ``--eval`` folder may hold them (the benchmark's corners), and is scored only.
Whole episodes are held out (``--val-fraction``).

Scores (held-out episodes, and each ``--eval`` folder per patch group, seen / unseen):

- ``pose_rmse_mm`` / ``yaw_rmse_deg`` of the one-step pose change, next to ``still_mm`` /
  ``still_deg`` ("the box stands still"); ``taxel_rmse_contact`` (N per value, samples in
  contact);
- ``patch_r2_taxels`` / ``patch_r2_pose``: how much of what the patch changes the model
  predicts. Per (state, action) in contact, each hypothesis' outcome minus the mean over the
  hypotheses is the patch's effect; R^2 = 1 - sum |effect_pred - effect_true|^2 / sum
  |effect_true|^2 (1: every patch's effect right; 0: no better than predicting no effect).
  This is what a filter needs to tell the patches apart;
- ``patch_top1``: per (state, action) in contact, how often the hypothesis whose predicted
  taxels are nearest the true patch's simulated ones is the true patch (one step, noise-free;
  chance 1 / hypotheses);
- ``carry_*``: the filter's dead reckoning (held out, and the ``--eval`` folders' seen group):
  from every step in contact the true pose carried 10 steps through the executed actions by
  the model's own changes under the episode's patch (``own``) and under "none", cm / deg at
  step 10, next to "the box stands still" (``still``).

The shipped model (``checkpoints/touch``): ``--out runs/touch/additive`` of the commands above
(the additive patch form, 20 epochs, 268 s on a 2-core AMD EPYC), copied.

The model is written to ``--out`` (config.json with provenance: the data files and their
sha256, the fit settings, history, scores, command, commit, machine, time; ``history.csv``;
``reproduce.npz``: 256 held-out inputs and the model's outputs, which a loaded model must
reproduce).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tqdm import tqdm

from benchmarks.provenance import code_version, machine_info
from core.cli import UsageError, cli_main, option
from core.io import atomic_path, check_writable, sha256_file, write_csv, write_json
from core.patches import FRICTION_PATCHES, SEEN_PATCHES
from worldmodel.models.touch_step import (
    POSE_DIM,
    TouchFitConfig,
    TouchStepConfig,
    TouchStepModel,
    apply_change,
    fit_touch_step,
    in_contact,
    patch_code,
    pose_targets,
    save_touch_step,
    score,
    touch_features,
)

PROG = "train_touch"
REPRODUCE_FILE = "reproduce.npz"
REPRODUCE_SAMPLES = 256
CARRY_STEPS = 10  # the dead-reckoning score's horizon (occlusion_tracking.py's)
TOUCH_KEYS = ("touch_ee_xy", "touch_obj", "touch_prev_action", "touch_actions", "touch_next",
              "touch_taxels", "touch_patches", "touch_step", "patch")  # fmt: skip


@dataclass
class TrainTouchConfig:
    """Data, model, budget, outputs."""

    data: list[Path] = option(
        nargs="+", help="touch-sample folders (dynamics_data.py --touch-steps)"
    )
    eval: list[Path] = option(
        default_factory=list, nargs="*", help="folders only scored (may hold the unseen corners)"
    )
    out: Path = option(Path("runs/touch"), help="the model's directory")
    members: int = option(3, help="ensemble members")
    patch_form: Literal["additive", "input"] = option(
        "additive",
        help="how the patch hypothesis enters (TouchStepConfig.patch_form): additive (a head per "
        "seen patch; a corner is the sum of its two edges' effects on the centre's) or as MLP "
        "inputs",
    )
    hidden: int = option(256, help="hidden width")
    layers: int = option(2, help="hidden layers")
    epochs: int = option(20, help="epochs")
    batch: int = option(2048, help="minibatch samples")
    lr: float = option(1e-3, help="Adam learning rate")
    val_fraction: float = option(0.15, help="held-out share of the episodes")
    seed: int = option(0, help="split, bootstrap and initialisation seed")
    threads: int = option(2, help="torch threads")
    json: Path | None = option(None, help="write the scores as JSON")

    def __post_init__(self) -> None:
        for name in ("members", "hidden", "layers", "epochs", "batch", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"--val-fraction {self.val_fraction}: allowed (0, 1)")


def load_touch_data(folders: list[Path]) -> tuple[list[dict[str, np.ndarray]], list[dict]]:
    """Each episode's touch arrays (``TOUCH_KEYS``) and the files read (name, sha256); a
    folder without touch samples, or whose episodes name other hypotheses, is refused."""
    episodes, files, names = [], [], None
    for folder in folders:
        paths = sorted(Path(folder).glob("episode-*.npz"))
        if not paths:
            raise UsageError(f"{folder}: no episode-*.npz (collect with dynamics_data.py "
                             "--touch-steps)")  # fmt: skip
        for p in paths:
            with np.load(p) as d:
                missing = [k for k in TOUCH_KEYS if k not in d.files]
                if missing:
                    raise UsageError(f"{p}: no touch samples ({missing} missing; collect with "
                                     "dynamics_data.py --touch-steps N)")  # fmt: skip
                ep = {k: d[k] for k in TOUCH_KEYS}
            got = [str(x) for x in ep["touch_patches"]]
            if names is not None and got != names:
                raise UsageError(f"{p}: hypotheses {got}; the folder's others {names}")
            names = got
            episodes.append(ep)
            files.append({"file": str(p), "sha256": sha256_file(p)})
        names = None  # folders may differ; episodes within one may not
    return episodes, files


def history(ep: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """What the episode's steps had just felt and done, (S, 48) taxels and (S, 3) box pose
    changes (its frame), from its consecutive touch rows: the taxels read at step t are those
    of step t - 1's executed action (the first sample) under the episode's own patch (the same
    simulation, bit for bit), the change is that of the recorded true poses; at the first step
    the reset's (no contact: 0 N; no motion)."""
    s = len(ep["touch_obj"])
    if not np.array_equal(ep["touch_step"], np.arange(s)):
        raise UsageError("touch rows are not every step of the episode (touch_step is not "
                         "0, 1, 2, ...); collect with dynamics_data.py --touch-steps")  # fmt: skip
    names = [str(x) for x in ep["touch_patches"]]
    onehot = np.asarray(ep["patch"])[0]
    own = FRICTION_PATCHES[int(np.argmax(onehot))] if onehot.any() else None
    if own not in names:
        raise UsageError(f"the episode's own patch {own!r} is not among its touch hypotheses "
                         f"{names}: its felt taxels cannot be read back")  # fmt: skip
    read = ep["touch_taxels"][:, names.index(own), 0].reshape(s, -1).astype(np.float64)
    felt = np.concatenate([np.zeros((1, read.shape[1])), read[:-1]])
    obj = np.asarray(ep["touch_obj"], np.float64)
    change = np.concatenate([np.zeros((1, 3)), pose_targets(obj[:-1], obj[1:])])
    return felt, change


def samples(ep: dict[str, np.ndarray], patches: list[str] | None = None
            ) -> tuple[np.ndarray, np.ndarray, list[str]]:  # fmt: skip
    """Inputs (S, P, N, 62) and targets (S, P, N, 51) of an episode's touch samples, for its
    hypotheses among ``patches`` (None: all of them), and those hypotheses' names."""
    names = [str(x) for x in ep["touch_patches"]]
    keep = [i for i, n in enumerate(names) if patches is None or n in patches]
    codes = np.stack([patch_code(names[i]) for i in keep])  # (P, 3)
    felt, change = history(ep)
    ee = ep["touch_ee_xy"][:, None, None]
    obj = ep["touch_obj"][:, None, None]
    acts = ep["touch_actions"][:, None].astype(np.float64)
    prev = ep["touch_prev_action"][:, None, None]
    x = touch_features(ee, obj, prev, acts, codes[None, :, None], change[:, None, None],
                       felt[:, None, None])  # fmt: skip
    nxt = ep["touch_next"][:, keep]
    tax = ep["touch_taxels"][:, keep].reshape(*nxt.shape[:3], -1).astype(np.float64)
    y = np.concatenate([pose_targets(obj, nxt), tax], -1)
    return x, y.astype(np.float32), [names[i] for i in keep]


def patch_scores(model: TouchStepModel, x: np.ndarray, y: np.ndarray,
                 names: list[str]) -> dict[str, float]:  # fmt: skip
    """``patch_r2_taxels``, ``patch_r2_pose`` and ``patch_top1`` (module docstring) of samples
    x (S, P, N, 62), y (S, P, N, 51) over their P hypotheses ``names``, in contact (any
    hypothesis' taxels nonzero)."""
    s, p, n = y.shape[:3]
    pred = model.predict(x.reshape(-1, x.shape[-1]))[0].reshape(s, p, n, -1)
    yy = y.astype(np.float64)
    c = in_contact(yy[..., POSE_DIM:]).any(1)  # (S, N)
    pred, yy = pred.transpose(0, 2, 1, 3)[c], yy.transpose(0, 2, 1, 3)[c]  # (C, P, 51)
    if len(yy) == 0:
        return {"patch_r2_taxels": float("nan"), "patch_r2_pose": float("nan"),
                "patch_top1": float("nan"), "contact_samples": 0}  # fmt: skip

    def r2(block: slice) -> float:
        et = yy[..., block] - yy[..., block].mean(1, keepdims=True)
        ep = pred[..., block] - pred[..., block].mean(1, keepdims=True)
        return float(1 - np.sum((ep - et) ** 2) / max(np.sum(et**2), 1e-30))

    # (C, true P, hypothesis P): distance of each hypothesis' prediction to each true outcome
    tax_p, tax_t = pred[..., POSE_DIM:], yy[..., POSE_DIM:]
    d = np.sum((tax_t[:, :, None] - tax_p[:, None]) ** 2, -1)
    top1 = float(np.mean(np.argmin(d, -1) == np.arange(p)[None]))
    return {"patch_r2_taxels": r2(slice(POSE_DIM, None)), "patch_r2_pose": r2(slice(0, POSE_DIM)),
            "patch_top1": top1, "contact_samples": len(yy), "hypotheses": names}  # fmt: skip


def carry_scores(model: TouchStepModel, episodes: list[dict], horizon: int = CARRY_STEPS
                 ) -> dict[str, float]:  # fmt: skip
    """Dead reckoning as the filter does it: from every step t at which the fingertip feels
    the box, the true pose carried through the executed actions t .. t + horizon - 1 by the
    model's own predicted changes (fed the felt taxels and its own last change), under the
    episode's own patch and under "none"; mean error at t + horizon (cm, deg), next to "the
    box stands still" there."""
    err: dict[str, list[np.ndarray]] = {"own": [], "none": [], "still": []}
    for ep in episodes:
        s = len(ep["touch_obj"])
        felt, change = history(ep)
        starts = np.flatnonzero(in_contact(felt[: max(s - horizon, 0)]))
        if len(starts) == 0:
            continue
        own = FRICTION_PATCHES[int(np.argmax(np.asarray(ep["patch"])[0]))]
        true = np.asarray(ep["touch_obj"], np.float64)
        for key, patch in (("own", own), ("none", "none")):
            pose, last = true[starts].copy(), change[starts].copy()
            for k in range(horizon):
                t = starts + k
                f = touch_features(ep["touch_ee_xy"][t], pose, ep["touch_prev_action"][t],
                                   ep["touch_actions"][t, 0].astype(np.float64),
                                   patch_code(patch)[None], last, felt[t])  # fmt: skip
                last = model.predict(f)[0][:, :POSE_DIM]
                pose = apply_change(pose, last)
            err[key].append(pose - true[starts + horizon])
        err["still"].append(true[starts] - true[starts + horizon])
    out: dict[str, float] = {"carry_starts": int(sum(len(e) for e in err["still"]))}
    for key, parts in err.items():
        e = np.concatenate(parts) if parts else np.full((1, 3), np.nan)
        out[f"carry_{key}_cm"] = 100 * float(np.mean(np.linalg.norm(e[:, :2], axis=1)))
        yaw = np.arctan2(np.sin(e[:, 2]), np.cos(e[:, 2]))
        out[f"carry_{key}_deg"] = float(np.degrees(np.mean(np.abs(yaw))))
    return out


def flat(a: np.ndarray) -> np.ndarray:
    return a.reshape(-1, a.shape[-1])


def run(cfg: TrainTouchConfig) -> dict:
    if cfg.json is not None:
        check_writable(cfg.json, "--json")
    torch.set_num_threads(cfg.threads)
    episodes, files = load_touch_data(cfg.data)
    unseen = sorted({str(n) for ep in episodes for n in ep["touch_patches"]} - set(SEEN_PATCHES))
    if unseen:
        raise UsageError(f"--data holds hypotheses {unseen} outside the seen patches "
                         f"{list(SEEN_PATCHES)}; pass such folders as --eval")  # fmt: skip
    if len(episodes) < 2:
        raise UsageError(f"--data: {len(episodes)} episode; need >= 2 (one is held out)")
    order = np.random.default_rng(cfg.seed).permutation(len(episodes))
    n_val = max(1, round(cfg.val_fraction * len(episodes)))
    val_eps, train_eps = sorted(order[:n_val].tolist()), sorted(order[n_val:].tolist())
    parts = {i: samples(episodes[i]) for i in range(len(episodes))}
    names = parts[0][2]
    xt = np.concatenate([flat(parts[i][0]) for i in train_eps])
    yt = np.concatenate([flat(parts[i][1]) for i in train_eps])
    xv = np.concatenate([flat(parts[i][0]) for i in val_eps])
    yv = np.concatenate([flat(parts[i][1]) for i in val_eps])
    print(f"{len(xt)} training samples ({len(train_eps)} episodes), {len(xv)} held out "
          f"({len(val_eps)}); hypotheses {names}")  # fmt: skip
    mc = TouchStepConfig(hidden=cfg.hidden, layers=cfg.layers, members=cfg.members,
                         patch_form=cfg.patch_form,
                         patches=tuple(names))  # fmt: skip
    fit = TouchFitConfig(epochs=cfg.epochs, batch=cfg.batch, lr=cfg.lr, seed=cfg.seed)
    bar = tqdm(total=cfg.epochs, desc=PROG)

    def tick(epoch, row):
        bar.update(1)
        bar.set_postfix(pose_mm=f"{row['pose_rmse_mm']:.3f}",
                        taxel=f"{row['taxel_rmse_contact']:.4f}")  # fmt: skip

    t0 = time.perf_counter()
    model, history = fit_touch_step(mc, xt, yt, xv, yv, fit, progress=tick)
    bar.close()
    wall = time.perf_counter() - t0
    scores = {"held_out": {**score(model, xv, yv), **patch_scores(
        model, np.concatenate([parts[i][0] for i in val_eps]),
        np.concatenate([parts[i][1] for i in val_eps]), names),
        **carry_scores(model, [episodes[i] for i in val_eps])}}  # fmt: skip
    eval_files = []
    for folder in cfg.eval:
        eps, fl = load_touch_data([folder])
        eval_files += fl
        for group, keep in (("seen", list(SEEN_PATCHES)), ("all", None)):
            got = [samples(ep, keep) for ep in eps]
            x, y = np.concatenate([g[0] for g in got]), np.concatenate([g[1] for g in got])
            scores[f"{Path(folder).name}:{group}"] = {
                **score(model, flat(x), flat(y)),
                **patch_scores(model, x, y, got[0][2]),
            }
        scores[f"{Path(folder).name}:seen"].update(carry_scores(model, eps))
        unseen_only = [samples(ep, [n for n in map(str, ep["touch_patches"])
                                    if n not in SEEN_PATCHES]) for ep in eps]  # fmt: skip
        if unseen_only and unseen_only[0][2]:
            x = np.concatenate([g[0] for g in unseen_only])
            y = np.concatenate([g[1] for g in unseen_only])
            scores[f"{Path(folder).name}:unseen"] = score(model, flat(x), flat(y))
    extra = {
        "data": files,
        "eval_data": eval_files,
        "train_episodes": len(train_eps),
        "val_episodes": val_eps,
        "fit": asdict(fit),
        "history": history,
        "scores": scores,
        "train_wall_s": wall,
        "command": " ".join(sys.argv),
        "code_version": code_version(),
        "machine": machine_info(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    out = save_touch_step(cfg.out, model, extra)
    write_csv(out / "history.csv", history)
    keep = np.random.default_rng(cfg.seed).permutation(len(xv))[:REPRODUCE_SAMPLES]
    with atomic_path(out / REPRODUCE_FILE) as tmp:
        np.savez_compressed(tmp, features=xv[keep], targets=yv[keep],
                            predicted=model.predict(xv[keep])[0])  # fmt: skip
    print(f"wrote {out} (taxel_sigma {model.config.taxel_sigma:.4f} N, {wall:.0f} s)")
    print(f"\n{'set':<22}{'pose mm':>8}{'still':>7}{'yaw deg':>8}{'still':>7}{'taxel N':>8}"
          f"{'R2 tax':>8}{'R2 pose':>8}{'top1':>6}   "
          "carry10 cm/deg: own / none / still")  # fmt: skip
    nan = float("nan")
    for name, r in scores.items():
        carry = " / ".join(f"{r.get(f'carry_{k}_cm', nan):.2f} {r.get(f'carry_{k}_deg', nan):.1f}"
                           for k in ("own", "none", "still"))  # fmt: skip
        print(f"{name:<22}{r['pose_rmse_mm']:>8.3f}{r['still_mm']:>7.3f}{r['yaw_rmse_deg']:>8.3f}"
              f"{r['still_deg']:>7.3f}{r['taxel_rmse_contact']:>8.4f}"
              f"{r.get('patch_r2_taxels', nan):>8.2f}{r.get('patch_r2_pose', nan):>8.2f}"
              f"{r.get('patch_top1', nan):>6.2f}   {carry}")  # fmt: skip
    result = {"config": asdict(cfg), "samples": len(xt), "train_s": wall, "scores": scores,
              "taxel_sigma": model.config.taxel_sigma}  # fmt: skip
    if cfg.json is not None:
        write_json(cfg.json, json.loads(json.dumps(result, default=str)))
        print(f"wrote {cfg.json}")
    return result


def main(argv: list[str] | None = None) -> int:
    return cli_main(TrainTouchConfig, run, argv, prog=PROG, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
