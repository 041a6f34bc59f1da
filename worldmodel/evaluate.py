"""Evaluate world-model checkpoints as in the SPOTS paper's tables and figures.

``python -m worldmodel.evaluate --checkpoints CKPT [CKPT ...] --data PATH [PATH ...]``
(console script ``spots-evaluate``) rolls every checkpoint out on the same windows of the
same split (``context`` true frames, then ``horizon`` predicted ones from the learned prior,
conditioned on the recorded robot poses) and reports, per checkpoint and ablation:

- scene MAE, MSE, PSNR, SSIM averaged over the horizon and at i+5,
- tactile MAE (normalised units, as the paper) averaged over the horizon, at i+5 and i+15,
  and in newtons (through the normaliser's inverse),
- 95% Student-t confidence intervals over test *trials* (a trial's windows are averaged
  first, so overlapping windows of one trial count once), or with ``--group-runs`` over
  training runs of one model as in the paper,

as a markdown table on stdout and ``results.json`` / ``results.csv`` / ``per_step.csv`` in
``--out``, plus PNG plots and optionally a GIF (:mod:`worldmodel.plots`). Metrics come from
:mod:`worldmodel.metrics` only. See docs/evaluation.md.

Evaluation never shows a model the answer: the future frames of each window are zeroed in
the model's inputs, so only the ``context`` frames and the future robot poses reach it.
Ablations (applied to the inputs only; targets stay the true frames):
``anaesthetised`` - every taxel reads the trial's no-contact baseline
(``worldmodel.data.anaesthetise``); ``occluded`` - images are neutral grey
(``worldmodel.data.occlude``).

Interrupted runs resume: each (checkpoint, ablation) pass is stored in ``OUT/partial/`` under
a fingerprint of everything that determines it and is reused when the fingerprint matches.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import io
import json
import math
import os
import re
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

if __package__ in (None, ""):  # run as a file: python worldmodel/evaluate.py
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from worldmodel import metrics as M

ABLATIONS = ("none", "anaesthetised", "occluded")
SCENE_METRICS = ("scene_mae", "scene_mse", "scene_psnr", "scene_ssim")
TACTILE_METRICS = ("tactile_mae", "tactile_mae_n")
METRICS = SCENE_METRICS + TACTILE_METRICS
METRIC_TITLES = {
    "scene_mae": "MAE",
    "scene_mse": "MSE",
    "scene_psnr": "PSNR (dB)",
    "scene_ssim": "SSIM",
    "tactile_mae": "tactile MAE",
    "tactile_mae_n": "tactile MAE (N)",
}
HIGHER_IS_BETTER = {"scene_psnr", "scene_ssim"}
RESULTS_VERSION = 1


@dataclass
class EvalConfig:
    """Settings of one evaluation run (the CLI's arguments)."""

    checkpoints: list[str]
    data: list[str]
    out: str = "eval"
    split: str = "all"
    context: int | None = None  # None: the checkpoints' own context
    horizon: int = 15
    stride: int = 1
    val_fraction: float = 0.1
    split_seed: int = 0
    n_samples: int = 1
    max_windows: int | None = None
    batch_size: int = 32
    seed: int = 0
    ablation: str = "none"
    gif: bool = False
    plots: bool = True
    n_examples: int = 3
    steps: tuple[int, ...] = (5, 15)  # single steps reported in the tables (i+k)
    strip_steps: tuple[int, ...] = (1, 3, 5)
    labels: list[str] | None = None
    device: str = "auto"
    workers: int = 0
    confidence: float = 0.95
    progress: bool = True
    resume: bool = True
    persistence: bool = False  # add the copy-last-frame reference row
    threads: int | None = None  # torch intra-op threads (None: torch's default)
    group_runs: bool = False  # rows = training runs of one model, CI over runs (the paper's)

    def __post_init__(self) -> None:
        self.checkpoints = [str(c) for c in self.checkpoints]
        self.data = [str(d) for d in self.data]
        if not self.checkpoints:
            raise ValueError("need at least one checkpoint directory (--checkpoints)")
        if not self.data:
            raise ValueError("need at least one dataset path (--data)")
        if self.split not in ("train", "val", "all"):
            raise ValueError(f"split must be 'train', 'val' or 'all', got {self.split!r}")
        if self.ablation not in (*ABLATIONS, "all"):
            raise ValueError(
                f"ablation must be one of {(*ABLATIONS, 'all')}, got {self.ablation!r}"
            )
        for name in ("horizon", "stride", "n_samples", "batch_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if self.context is not None and (not isinstance(self.context, int) or self.context < 1):
            raise ValueError(f"context must be an integer >= 1 or None, got {self.context!r}")
        if self.max_windows is not None and self.max_windows < 1:
            raise ValueError(f"max_windows must be >= 1 or None, got {self.max_windows!r}")
        if self.threads is not None and (not isinstance(self.threads, int) or self.threads < 1):
            raise ValueError(f"threads must be an integer >= 1 or None, got {self.threads!r}")
        if self.n_examples < 0 or self.workers < 0:
            raise ValueError(
                f"n_examples and workers must be >= 0, got {self.n_examples}, {self.workers}"
            )
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence must be in (0, 1), got {self.confidence}")
        self.steps = tuple(int(s) for s in self.steps)
        self.strip_steps = tuple(int(s) for s in self.strip_steps)
        if any(s < 1 for s in self.steps + self.strip_steps):
            raise ValueError(f"steps are 1-based (i+1 is the first prediction), got {self.steps}")
        if self.labels is not None and len(self.labels) != len(self.checkpoints):
            raise ValueError(
                f"{len(self.labels)} labels for {len(self.checkpoints)} checkpoints; give one "
                "label per checkpoint"
            )
        if self.labels is not None and not self.group_runs:
            dup = sorted({x for x in self.labels if self.labels.count(x) > 1})
            if dup:
                raise ValueError(
                    f"duplicate labels {dup}; pass --group-runs to treat checkpoints that share "
                    "a label as training runs of one model"
                )
        if self.device not in ("auto", "cpu") and not self.device.startswith("cuda"):
            raise ValueError(f"device must be 'auto', 'cpu' or 'cuda[:N]', got {self.device!r}")

    @property
    def conditions(self) -> tuple[str, ...]:
        return ABLATIONS if self.ablation == "all" else (self.ablation,)

    def resolved_device(self) -> torch.device:
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        return torch.device(self.device)


@dataclass
class Loaded:
    """One checkpoint ready for evaluation."""

    label: str
    path: str
    model: Any
    normalizer: Any
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        cfg = getattr(self.model, "config", None)
        return str(getattr(cfg, "name", self.meta.get("model", type(self.model).__name__)))


@dataclass
class PassResult:
    """Per-window scores of one (checkpoint, ablation) pass.

    scores: metric -> (N, h) float64, NaN-free except PSNR (+inf for a perfect frame);
    metrics the model cannot produce are absent. episode, start: (N,) int64.
    """

    label: str
    ablation: str
    scores: dict[str, np.ndarray]
    episode: np.ndarray
    start: np.ndarray
    activity: np.ndarray  # (N,) ground-truth contact activity, for picking plot examples
    seconds: float = 0.0


# --- loading --------------------------------------------------------------------------------


def default_labels(paths: Sequence[str]) -> list[str]:
    """Directory names, made unique by prefixing parent folders where they clash."""
    parts = [Path(p).resolve().parts for p in paths]
    depth = 1
    while True:
        labels = ["/".join(pp[-depth:]) for pp in parts]
        if len(set(labels)) == len(labels) or depth >= max(len(pp) for pp in parts):
            return labels
        depth += 1


def load_checkpoint(path: str, device: torch.device) -> tuple[Any, Any, dict[str, Any]]:
    """``worldmodel.checkpoint.load`` (kept as a module attribute so tests can swap it)."""
    from worldmodel.checkpoint import load

    return load(path, map_location=device)


class Persistence:
    """Reference predictor: every future frame and taxel reading equals the last context one.

    Any model worth its training beats it; a table row of it shows how much of the error is
    just the scene standing still. Same rollout interface as ``WorldModel``.
    """

    predicts_images = True
    predicts_taxels = True
    horizon = 0

    def __init__(self, context: int):
        self.context = int(context)
        self.config = type("PersistenceConfig", (), {"name": "persistence"})()

    def rollout(
        self, batch: dict[str, torch.Tensor], mode: str = "prior", generator=None
    ) -> dict[str, torch.Tensor]:
        """batch: image (B, T, 3, 64, 64), tactile (B, T, 48) -> (B, T-c, ...) copies."""
        c, h = self.context, batch["pose"].shape[1] - self.context
        return {
            "image": batch["image"][:, c - 1 : c].expand(-1, h, -1, -1, -1),
            "tactile": batch["tactile"][:, c - 1 : c].expand(-1, h, -1),
        }


def add_persistence(loaded: list[Loaded]) -> list[Loaded]:
    """Append the persistence row, with the first checkpoint's normaliser and context."""
    first = loaded[0]
    model = Persistence(int(first.model.context))
    meta = {"model": "persistence", "files": {"persistence": 1}}
    return [*loaded, Loaded("persistence", "persistence", model, first.normalizer, meta)]


def load_all(cfg: EvalConfig, device: torch.device) -> list[Loaded]:
    labels = cfg.labels or default_labels(cfg.checkpoints)
    out = []
    for label, path in zip(labels, cfg.checkpoints, strict=True):
        model, normalizer, meta = load_checkpoint(path, device)
        if normalizer is None:
            raise ValueError(
                f"checkpoint {path} has no dataset normaliser; evaluation needs the one fitted "
                "on its training data"
            )
        out.append(Loaded(label, path, model, normalizer, meta or {}))
    return out


def resolve_context(cfg: EvalConfig, loaded: Sequence[Loaded]) -> int:
    contexts = {ld.label: int(ld.model.context) for ld in loaded}
    want = cfg.context if cfg.context is not None else next(iter(contexts.values()))
    bad = {k: v for k, v in contexts.items() if v != want}
    if bad:
        raise ValueError(
            f"context {want} does not match the checkpoints' context lengths {contexts}; "
            "models are compared on the same windows, so evaluate checkpoints with one context "
            "length per run"
        )
    return want


def make_dataset(cfg: EvalConfig, context: int, normalizer: Any):
    from worldmodel.data import PushDataset

    return PushDataset(
        cfg.data,
        context=context,
        horizon=cfg.horizon,
        stride=cfg.stride,
        split=cfg.split,
        val_fraction=cfg.val_fraction,
        normalizer=normalizer,
        seed=cfg.split_seed,
    )


def window_indices(n: int, max_windows: int | None) -> np.ndarray:
    """All windows, or ``max_windows`` evenly spaced ones (deterministic, spans all trials)."""
    if n == 0:
        raise ValueError(
            "the split has no window of context + horizon frames; use a shorter --horizon, "
            "another --split or more data"
        )
    if max_windows is None or max_windows >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_windows).round().astype(np.int64))


# --- one batch ------------------------------------------------------------------------------


def model_inputs(
    batch: dict[str, torch.Tensor], context: int, ablation: str, normalizer: Any
) -> dict[str, torch.Tensor]:
    """What a model may see of a batch: the context frames (ablated) and all robot poses.

    batch: a collated PushDataset batch. Returns image (B, T, 3, 64, 64), tactile (B, T, 48)
    and pose (B, T, 7), with the future frames (t >= context) of image and tactile zeroed.
    """
    if ablation == "anaesthetised":
        from worldmodel.data import anaesthetise

        batch = anaesthetise(batch, normalizer)
    elif ablation == "occluded":
        from worldmodel.data import occlude

        batch = occlude(batch)
    elif ablation != "none":
        raise ValueError(f"ablation must be one of {ABLATIONS}, got {ablation!r}")
    inputs = {"pose": batch["pose"]}
    for key in ("image", "tactile"):
        x = batch[key].clone()
        x[:, context:] = 0.0
        inputs[key] = x
    return inputs


def predict_windows(
    model: Any,
    inputs: dict[str, torch.Tensor],
    context: int,
    n_samples: int,
    generator: torch.Generator | None,
) -> dict[str, torch.Tensor | None]:
    """Roll a model out on a batch of windows, each from its own context.

    inputs: image (B, T, 3, 64, 64), tactile (B, T, 48), pose (B, T, 7), normalised.
    Returns image (n, B, h, 3, 64, 64) | None and tactile (n, B, h, 48) | None, h = T - c.
    Uses ``model.rollout(batch, mode="prior")`` (batched over windows) when the model has
    it, otherwise the contract's ``model.predict`` once per window (K = 1).
    """
    b = inputs["pose"].shape[0]
    h = inputs["pose"].shape[1] - context
    out: dict[str, torch.Tensor | None] = {}
    if hasattr(model, "rollout"):
        tiled = {k: v.repeat(n_samples, *([1] * (v.dim() - 1))) for k, v in inputs.items()}
        r = model.rollout(tiled, mode="prior", generator=generator)
        for key in ("image", "tactile"):
            v = r.get(key)
            out[key] = None if v is None else v.float().unflatten(0, (n_samples, b))
    else:
        per: dict[str, list[torch.Tensor]] = {"image": [], "tactile": []}
        for i in range(b):
            ctx = {k: v[i, :context] for k, v in inputs.items()}
            r = model.predict(ctx, inputs["pose"][i : i + 1, context:], n_samples, generator)
            for key in per:
                if r.get(key) is not None:
                    per[key].append(r[key].float())
        for key, vals in per.items():
            out[key] = torch.stack(vals, 1) if vals else None
    for key, v in out.items():
        if v is not None and tuple(v.shape[:3]) != (n_samples, b, h):
            raise RuntimeError(
                f"model returned {key} of shape {tuple(v.shape)}; expected "
                f"({n_samples}, {b}, {h}, ...) for {b} windows, {n_samples} samples, horizon {h}"
            )
    return out


def window_scores(
    pred: dict[str, torch.Tensor | None],
    batch: dict[str, torch.Tensor],
    context: int,
    normalizer: Any,
) -> dict[str, torch.Tensor]:
    """Per-window, per-step scores, each averaged over the latent samples.

    pred: image (n, B, h, 3, 64, 64) | None, tactile (n, B, h, 48) | None.
    Returns metric -> (B, h) float64 for the metrics the model produces.
    """
    res: dict[str, torch.Tensor] = {}
    if pred.get("image") is not None:
        p = pred["image"].clamp(0.0, 1.0)
        t = batch["image"][:, context:].to(p.device, p.dtype).expand_as(p)
        for name, fn in (
            ("scene_mae", M.mae),
            ("scene_mse", M.mse),
            ("scene_psnr", M.psnr),
            ("scene_ssim", M.ssim),
        ):
            res[name] = fn(p, t).double().mean(0)
    if pred.get("tactile") is not None:
        p = pred["tactile"]
        t = batch["tactile"][:, context:].to(p.device, p.dtype)
        res["tactile_mae"] = M.tactile_mae(p, t.expand_as(p)).double().mean(0)
        base = batch["tactile_baseline"].to(p.device, p.dtype)
        p_n = normalizer.tactile_inverse(p, base)  # (n, B, h, 4, 4, 3) newtons
        t_n = batch["raw_tactile"][:, context:].to(p.device, p.dtype)
        res["tactile_mae_n"] = M.tactile_mae(p_n, t_n.expand_as(p_n)).double().mean(0)
    return {k: v.cpu() for k, v in res.items()}


def contact_activity(batch: dict[str, torch.Tensor], context: int) -> torch.Tensor:
    """(B,) mean |normal force - no-contact baseline| over the future frames, newtons."""
    d = batch["raw_tactile"][:, context:, ..., 0] - batch["tactile_baseline"][:, None, ..., 0]
    return d.abs().mean(dim=(1, 2, 3)).double()


# --- one pass -------------------------------------------------------------------------------


def _fingerprint(cfg: EvalConfig, ld: Loaded, ablation: str, context: int, n: int) -> str:
    ckpt = Path(ld.path)
    files = ld.meta.get("files") if isinstance(ld.meta, dict) else None
    weights = files if files else {p.name: p.stat().st_mtime_ns for p in sorted(ckpt.glob("*"))}
    data = []
    for p in cfg.data:
        path = Path(p)
        for f in sorted(path.rglob("*")) if path.is_dir() else [path]:
            if f.is_file():
                st = f.stat()
                data.append([str(f.resolve()), st.st_size, st.st_mtime_ns])
    key = {
        "version": RESULTS_VERSION,
        "checkpoint": str(ckpt.resolve()),
        "weights": weights,
        "data": data,
        "ablation": ablation,
        "context": context,
        "n_windows": n,
        **{
            k: getattr(cfg, k)
            for k in (
                "split",
                "horizon",
                "stride",
                "val_fraction",
                "split_seed",
                "n_samples",
                "max_windows",
                "batch_size",
                "seed",
            )
        },
    }
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()


def _partial_path(out: Path, index: int, label: str, ablation: str) -> Path:
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", label)
    return out / "partial" / f"{index:02d}-{safe}__{ablation}.npz"


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)


def _load_partial(path: Path, fingerprint: str, label: str, ablation: str) -> PassResult | None:
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["fingerprint"]) != fingerprint:
                return None
            scores = {k[len("score_") :]: z[k] for k in z.files if k.startswith("score_")}
            return PassResult(
                label,
                ablation,
                scores,
                z["episode"],
                z["start"],
                z["activity"],
                float(z["seconds"]),
            )
    except (OSError, ValueError, KeyError):
        # A damaged cache file is recomputed, never half-used.
        return None


def evaluate_pass(
    cfg: EvalConfig,
    ld: Loaded,
    dataset: Any,
    indices: np.ndarray,
    context: int,
    ablation: str,
    device: torch.device,
) -> PassResult:
    """Score one checkpoint under one ablation on the chosen windows."""
    from torch.utils.data import DataLoader, Subset

    loader = DataLoader(
        Subset(dataset, indices.tolist()),
        batch_size=cfg.batch_size,
        shuffle=False,
        num_workers=cfg.workers,
    )
    gen = torch.Generator(device=device).manual_seed(cfg.seed)
    chunks: dict[str, list[torch.Tensor]] = {}
    episode, start, activity = [], [], []
    if hasattr(ld.model, "eval"):
        ld.model.eval()
    t0 = time.perf_counter()
    bar = _progress(loader, cfg.progress, f"{ld.label} [{ablation}]")
    with torch.inference_mode():
        for batch in bar:
            inputs = {
                k: v.to(device)
                for k, v in model_inputs(batch, context, ablation, ld.normalizer).items()
            }
            pred = predict_windows(ld.model, inputs, context, cfg.n_samples, gen)
            for k, v in window_scores(pred, batch, context, ld.normalizer).items():
                chunks.setdefault(k, []).append(v)
            episode.append(batch["episode"])
            start.append(batch["start"])
            activity.append(contact_activity(batch, context))
            if hasattr(bar, "set_postfix") and "scene_mae" in chunks:
                bar.set_postfix(scene_mae=f"{float(torch.cat(chunks['scene_mae']).mean()):.4f}")
    if not chunks:
        raise RuntimeError(f"{ld.label}: the model predicted neither images nor taxels")
    return PassResult(
        ld.label,
        ablation,
        {k: torch.cat(v).numpy() for k, v in chunks.items()},
        torch.cat(episode).numpy(),
        torch.cat(start).numpy(),
        torch.cat(activity).numpy(),
        time.perf_counter() - t0,
    )


def _progress(it, enabled: bool, desc: str):
    if not enabled:
        return it
    from tqdm import tqdm

    return tqdm(it, desc=desc, unit="batch", dynamic_ncols=True, leave=False)


# --- aggregation ----------------------------------------------------------------------------


def per_trial(scores: np.ndarray, episode: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, h) window scores -> (n_trials, h) trial means and the sorted trial ids."""
    trials = np.unique(episode)
    means = np.stack([scores[episode == t].mean(axis=0) for t in trials])
    return means, trials


def _ci(values: np.ndarray, confidence: float) -> tuple[float, float]:
    mean, half = M.confidence_interval(torch.from_numpy(values), confidence, dim=0)
    return float(mean), float(half)


def summarise(res: PassResult, steps: Sequence[int], confidence: float) -> dict[str, Any]:
    """Table entries and per-step curves of one pass (means over trials, t-intervals).

    Summary keys: ``<metric>`` (average over the horizon) and ``<metric>@<k>`` (step i+k,
    for the requested k within the horizon), each {"mean", "ci95", "n_trials"}.
    """
    summary: dict[str, dict[str, float]] = {}
    curves: dict[str, dict[str, list[float]]] = {}
    for name, scores in res.scores.items():
        trial_means, trials = per_trial(scores, res.episode)
        n = len(trials)
        mean, half = _ci(trial_means.mean(axis=1), confidence)
        summary[name] = {"mean": mean, "ci95": half, "n_trials": n}
        for k in steps:
            if k <= scores.shape[1]:
                mean, half = _ci(trial_means[:, k - 1], confidence)
                summary[f"{name}@{k}"] = {"mean": mean, "ci95": half, "n_trials": n}
        m, h = M.confidence_interval(torch.from_numpy(trial_means), confidence, dim=0)
        curves[name] = {"mean": m.tolist(), "ci95": h.tolist()}
    return {"summary": summary, "per_step": curves}


def group_runs(
    runs: list[dict[str, Any]], by_label: bool, confidence: float
) -> list[dict[str, Any]]:
    """Combine rows of several training runs of one model (the paper's ± over 10 runs).

    Runs are grouped by label (``by_label``) or by model name, per ablation. Each run's value
    is its mean over trials; the group's value is the mean over runs ± the Student-t
    half-width over runs (NaN for a single run). Per-step curves likewise.
    """
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in runs:
        groups.setdefault((r["label"] if by_label else r["model"], r["ablation"]), []).append(r)
    out = []
    for (label, ablation), members in groups.items():
        keys = [k for k in members[0]["summary"] if all(k in m["summary"] for m in members)]
        summary = {}
        for k in keys:
            vals = torch.tensor([m["summary"][k]["mean"] for m in members], dtype=torch.float64)
            mean, half = M.confidence_interval(vals, confidence)
            summary[k] = {
                "mean": float(mean),
                "ci95": float(half),
                "n_trials": members[0]["summary"][k]["n_trials"],
                "n_runs": len(members),
            }
        per_step = {}
        for k in members[0]["per_step"]:
            if all(k in m["per_step"] for m in members):
                vals = torch.tensor(
                    [m["per_step"][k]["mean"] for m in members], dtype=torch.float64
                )
                mean, half = M.confidence_interval(vals, confidence, dim=0)
                per_step[k] = {"mean": mean.tolist(), "ci95": half.tolist()}
        out.append(
            {
                "label": label,
                "model": members[0]["model"],
                "checkpoint": ";".join(m["checkpoint"] for m in members),
                "ablation": ablation,
                "n_windows": members[0]["n_windows"],
                "n_trials": members[0]["n_trials"],
                "n_runs": len(members),
                "seconds": sum(m["seconds"] for m in members),
                "summary": summary,
                "per_step": per_step,
            }
        )
    return out


# --- tables and files -----------------------------------------------------------------------


def _fmt(mean: float, half: float, metric: str) -> str:
    if not math.isfinite(mean):
        return f"{mean}"
    digits = 2 if metric.startswith("scene_psnr") else 4
    ci = "n/a" if not math.isfinite(half) else f"{half:.1e}"
    return f"{mean:.{digits}f} ± {ci}"


def table_columns(kind: str, steps: Sequence[int], horizon: int) -> list[tuple[str, str]]:
    """(summary key, header) of the scene or tactile table."""
    if kind == "scene":
        # As the paper's scene tables: the horizon average and the first single step (i+5).
        cols = [(m, f"{METRIC_TITLES[m]} i+1..{horizon}") for m in SCENE_METRICS]
        first = [k for k in steps if k <= horizon][:1]
        cols += [(f"{m}@{k}", f"{METRIC_TITLES[m]} i+{k}") for k in first for m in SCENE_METRICS]
        return cols
    cols = [("tactile_mae", f"MAE i+1..{horizon}")]
    cols += [(f"tactile_mae@{k}", f"MAE i+{k}") for k in steps if k <= horizon]
    cols += [("tactile_mae_n", f"MAE (N) i+1..{horizon}")]
    return cols


def markdown_tables(
    rows: list[dict[str, Any]], steps: Sequence[int], horizon: int, ci_over: str = "trials"
) -> str:
    """Scene and tactile tables; the best value per column within one ablation is bold."""
    parts = []
    for kind, title in (("scene", "Scene prediction"), ("tactile", "Tactile prediction")):
        cols = table_columns(kind, steps, horizon)
        have = [r for r in rows if any(c in r["summary"] for c, _ in cols)]
        if not have:
            continue
        best: dict[tuple[str, str], float] = {}
        for r in have:
            for c, _ in cols:
                if c in r["summary"]:
                    v = r["summary"][c]["mean"]
                    base = c.split("@")[0]
                    key = (r["ablation"], c)
                    better = (
                        key not in best
                        or (base in HIGHER_IS_BETTER and v > best[key])
                        or (base not in HIGHER_IS_BETTER and v < best[key])
                    )
                    if better:
                        best[key] = v
        head = ["Model", "Ablation", "Trials", *(h for _, h in cols)]
        lines = [
            f"**{title}** (mean ± 95% CI half-width over {ci_over})",
            "",
            "| " + " | ".join(head) + " |",
            "|" + "|".join(["---"] * len(head)) + "|",
        ]
        for r in have:
            cells = [r["label"], r["ablation"], str(r["n_trials"])]
            for c, _ in cols:
                s = r["summary"].get(c)
                if s is None:
                    cells.append("-")
                    continue
                txt = _fmt(s["mean"], s["ci95"], c)
                multi = sum(1 for o in have if o["ablation"] == r["ablation"] and c in o["summary"])
                if multi > 1 and s["mean"] == best[(r["ablation"], c)]:
                    txt = f"**{txt}**"
                cells.append(txt)
            lines.append("| " + " | ".join(cells) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _json_safe(x: Any) -> Any:
    # Strict JSON has no inf/nan; keep them readable as strings.
    if isinstance(x, float) and not math.isfinite(x):
        return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    return x


def write_results(out: Path, doc: dict[str, Any], rows: list[dict[str, Any]]) -> dict[str, Path]:
    """results.json (everything), results.csv (one row per model x ablation), per_step.csv."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": out / "results.json",
        "csv": out / "results.csv",
        "per_step": out / "per_step.csv",
    }
    _write_text(paths["json"], json.dumps(_json_safe(doc), indent=1, allow_nan=False) + "\n")
    keys = sorted({k for r in rows for k in r["summary"]}, key=_summary_order)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(
        ["label", "model", "checkpoint", "ablation", "n_windows", "n_trials"]
        + [f"{k}_{s}" for k in keys for s in ("mean", "ci95")]
    )
    for r in rows:
        vals = []
        for k in keys:
            s = r["summary"].get(k)
            vals += ["", ""] if s is None else [repr(s["mean"]), repr(s["ci95"])]
        w.writerow(
            [
                r["label"],
                r["model"],
                r["checkpoint"],
                r["ablation"],
                r["n_windows"],
                r["n_trials"],
                *vals,
            ]
        )
    _write_text(paths["csv"], buf.getvalue())
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["label", "ablation", "metric", "step", "mean", "ci95"])
    for r in rows:
        for metric, curve in r["per_step"].items():
            for k, (m, h) in enumerate(zip(curve["mean"], curve["ci95"], strict=True), start=1):
                w.writerow([r["label"], r["ablation"], metric, k, repr(m), repr(h)])
    _write_text(paths["per_step"], buf.getvalue())
    return paths


def _summary_order(key: str) -> tuple[int, int]:
    base, _, step = key.partition("@")
    return METRICS.index(base) if base in METRICS else len(METRICS), int(step or 0)


# --- examples for the figures ---------------------------------------------------------------


def pick_examples(activity: np.ndarray, episode: np.ndarray, n: int) -> list[int]:
    """Positions (into the evaluated windows) of the ``n`` windows with most contact activity,
    at most one per trial (ground truth only, so the choice is the same for every model)."""
    order = np.lexsort((np.arange(len(activity)), -activity))
    chosen, seen = [], set()
    for i in order:
        if int(episode[i]) in seen:
            continue
        chosen.append(int(i))
        seen.add(int(episode[i]))
        if len(chosen) == n:
            break
    return chosen


def example_predictions(
    cfg: EvalConfig,
    ld: Loaded,
    dataset: Any,
    windows: Sequence[int],
    context: int,
    ablation: str,
    device: torch.device,
) -> dict[str, Any]:
    """First latent sample of the model on the example windows, in display units.

    Returns image (E, h, 3, 64, 64) [0, 1] | None and tactile (E, h, 4, 4, 3) N | None.
    """
    from torch.utils.data import default_collate

    batch = default_collate([dataset[int(i)] for i in windows])
    gen = torch.Generator(device=device).manual_seed(cfg.seed)
    with torch.inference_mode():
        inputs = {
            k: v.to(device)
            for k, v in model_inputs(batch, context, ablation, ld.normalizer).items()
        }
        pred = predict_windows(ld.model, inputs, context, 1, gen)
    image = None if pred["image"] is None else pred["image"][0].clamp(0, 1).cpu()
    tactile = None
    if pred["tactile"] is not None:
        tactile = ld.normalizer.tactile_inverse(pred["tactile"][0].cpu(), batch["tactile_baseline"])
    return {"image": image, "tactile": tactile}


def example_truth(dataset: Any, windows: Sequence[int]) -> dict[str, Any]:
    """Ground truth of the example windows: image (E, T, 3, 64, 64), tactile (E, T, 4, 4, 3) N,
    start (E,) first frame, trial: E trial keys."""
    from torch.utils.data import default_collate

    batch = default_collate([dataset[int(i)] for i in windows])
    return {
        "image": batch["image"],
        "tactile": batch["raw_tactile"],
        "start": batch["start"],
        "trial": [dataset.trial_keys[int(e)] for e in batch["episode"]],
    }


# --- the whole run --------------------------------------------------------------------------


def run(
    cfg: EvalConfig,
    loaded: list[Loaded] | None = None,
    argv: Sequence[str] | None = None,
    echo: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Evaluate every checkpoint x ablation; write tables, files and plots to ``cfg.out``.

    ``loaded``: already-loaded checkpoints (otherwise ``cfg.checkpoints`` are loaded).
    Returns the results document (as written to results.json).
    """
    device = cfg.resolved_device()
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    if loaded is None:
        loaded = load_all(cfg, device)
    if cfg.persistence:
        if any(ld.label == "persistence" for ld in loaded):
            raise ValueError("the label 'persistence' is reserved for --persistence; rename it")
        loaded = add_persistence(loaded)
    context = resolve_context(cfg, loaded)
    datasets = [make_dataset(cfg, context, ld.normalizer) for ld in loaded]
    ref = datasets[0]
    for ld, ds in zip(loaded, datasets, strict=True):
        if len(ds) != len(ref) or ds.trial_keys != ref.trial_keys:
            raise ValueError(f"{ld.label}: its dataset windows differ from {loaded[0].label}'s")
    indices = window_indices(len(ref), cfg.max_windows)
    out.mkdir(parents=True, exist_ok=True)  # only once checkpoints and data are known good
    echo(
        f"evaluating {len(loaded)} checkpoint(s) x {len(cfg.conditions)} condition(s) on "
        f"{len(indices)} windows of {len(ref.trial_keys)} trials (split={cfg.split}, "
        f"context={context}, horizon={cfg.horizon}, samples={cfg.n_samples}, device={device})"
    )
    passes: list[PassResult] = []
    rows: list[dict[str, Any]] = []
    for i, (ld, ds) in enumerate(zip(loaded, datasets, strict=True)):
        for ablation in cfg.conditions:
            fp = _fingerprint(cfg, ld, ablation, context, len(indices))
            ppath = _partial_path(out, i, ld.label, ablation)
            res = _load_partial(ppath, fp, ld.label, ablation) if cfg.resume else None
            if res is None:
                res = evaluate_pass(cfg, ld, ds, indices, context, ablation, device)
                _save_npz(
                    ppath,
                    {
                        "fingerprint": np.array(fp),
                        "episode": res.episode,
                        "start": res.start,
                        "activity": res.activity,
                        "seconds": np.array(res.seconds),
                        **{f"score_{k}": v for k, v in res.scores.items()},
                    },
                )
            else:
                echo(f"{ld.label} [{ablation}]: reusing {ppath}")
            passes.append(res)
            agg = summarise(res, cfg.steps, cfg.confidence)
            rows.append(
                {
                    "label": ld.label,
                    "model": ld.name,
                    "checkpoint": str(ld.path),
                    "ablation": ablation,
                    "n_windows": len(res.episode),
                    "n_trials": len(np.unique(res.episode)),
                    "seconds": res.seconds,
                    "windows_per_s": len(res.episode) / res.seconds if res.seconds > 0 else None,
                    **agg,
                }
            )
    runs = None
    ci_over = "trials"
    if cfg.group_runs:
        runs = rows
        rows = group_runs(runs, by_label=cfg.labels is not None, confidence=cfg.confidence)
        ci_over = "training runs"
    doc = {
        "results_version": RESULTS_VERSION,
        "command": list(argv) if argv is not None else None,
        "config": dataclasses.asdict(cfg),
        "context": context,
        "horizon": cfg.horizon,
        "confidence": cfg.confidence,
        "ci": (
            "Student-t over training runs (each run: mean over trials)"
            if cfg.group_runs
            else "Student-t over trials (per-trial means of the window scores)"
        ),
        "psnr": "data range 1 (add 48.13 dB to compare with the paper's peak-255 values)",
        "trials": ref.trial_keys,
        "results": rows,
        **({"runs": runs} if runs is not None else {}),
    }
    paths = write_results(out, doc, rows)
    figures: list[Path] = []
    if cfg.plots or cfg.gif:
        figures = make_figures(cfg, loaded, datasets, passes, rows, indices, context, device, out)
    table = markdown_tables(rows, cfg.steps, cfg.horizon, ci_over)
    _write_text(out / "results.md", table)
    echo("")
    echo(table)
    echo(f"wrote {', '.join(str(p) for p in [*paths.values(), out / 'results.md', *figures])}")
    return doc


def make_figures(
    cfg: EvalConfig,
    loaded: list[Loaded],
    datasets: list[Any],
    passes: list[PassResult],
    rows: list[dict[str, Any]],
    indices: np.ndarray,
    context: int,
    device: torch.device,
    out: Path,
) -> list[Path]:
    """Metric curves of ``rows``; per ablation taxel traces, frame strips and the GIF of the
    example windows (most ground-truth contact, one per trial). Returns the written paths."""
    from worldmodel import plots

    written: list[Path] = []
    train_h = int(getattr(loaded[0].model, "horizon", 0)) or None
    if cfg.plots:
        written.append(plots.plot_metric_curves(rows, out / "metrics_vs_horizon.png", train_h))
    if cfg.n_examples == 0:
        return written
    first = passes[0]
    pos = pick_examples(first.activity, first.episode, cfg.n_examples)
    windows = [int(indices[p]) for p in pos]
    truth = example_truth(datasets[0], windows)
    for ablation in cfg.conditions:
        preds: dict[str, Any] = {}
        for ld, ds in zip(loaded, datasets, strict=True):
            if ld.label not in preds:  # with --group-runs: the first run of each model
                preds[ld.label] = example_predictions(
                    cfg, ld, ds, windows, context, ablation, device
                )
        suffix = "" if ablation == "none" else f"_{ablation}"
        if cfg.plots:
            if any(p["tactile"] is not None for p in preds.values()):
                written.append(
                    plots.plot_taxel_traces(
                        truth, preds, context, out / f"taxel_traces{suffix}.png", train_h
                    )
                )
            if any(p["image"] is not None for p in preds.values()):
                written.append(
                    plots.plot_frame_strips(
                        truth, preds, context, cfg.strip_steps, out / f"frame_strips{suffix}.png"
                    )
                )
        if cfg.gif and any(p["image"] is not None for p in preds.values()):
            written.append(
                plots.write_prediction_gif(truth, preds, context, out / f"predictions{suffix}.gif")
            )
    return written


# --- CLI ------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="spots-evaluate",
        description="Evaluate world-model checkpoints (SPOTS paper tables, ablations, plots).",
    )
    p.add_argument(
        "--checkpoints",
        nargs="+",
        required=True,
        metavar="DIR",
        help="checkpoint directories (config.json + model.safetensors), side by side",
    )
    p.add_argument("--labels", nargs="+", default=None, help="table labels, one per checkpoint")
    p.add_argument(
        "--data",
        nargs="+",
        required=True,
        metavar="PATH",
        help="HDF5 files or directories of the evaluation data",
    )
    p.add_argument(
        "--split",
        default="all",
        choices=("train", "val", "all"),
        help="trials to use: 'all' for a held-out test set (default), 'val' for the "
        "validation trials of a training set (same --val-fraction/--split-seed)",
    )
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--split-seed", type=int, default=0, help="seed of the trial split")
    p.add_argument(
        "--context", type=int, default=None, help="context frames (default: the checkpoints' own)"
    )
    p.add_argument(
        "--horizon",
        type=int,
        default=15,
        help="predicted frames (default 15, beyond the training horizon of 5)",
    )
    p.add_argument("--stride", type=int, default=1, help="step between window starts")
    p.add_argument(
        "--n-samples",
        type=int,
        default=1,
        help="latent samples per window; scores are averaged over samples",
    )
    p.add_argument(
        "--max-windows",
        type=int,
        default=None,
        help="evaluate this many evenly spaced windows instead of all",
    )
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--seed", type=int, default=0, help="seed of the prior's samples")
    p.add_argument("--out", default="eval", help="output directory")
    p.add_argument("--ablation", default="none", choices=(*ABLATIONS, "all"))
    p.add_argument("--gif", action="store_true", help="also write an animated GIF of predictions")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--n-examples", type=int, default=3, help="example windows in the figures")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda[:N]")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch intra-op threads (default: torch's; 1 is best on a busy CPU)",
    )
    p.add_argument(
        "--no-resume",
        action="store_true",
        help="recompute passes even when OUT/partial holds matching results",
    )
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--group-runs",
        action="store_true",
        help="checkpoints sharing a --labels label (or, without --labels, a model name) are "
        "training runs of one model: one row per model, ± over runs",
    )
    p.add_argument(
        "--persistence",
        action="store_true",
        help="add a reference row that repeats the last context frame and taxels",
    )
    return p


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    return EvalConfig(
        checkpoints=args.checkpoints,
        data=args.data,
        out=args.out,
        split=args.split,
        context=args.context,
        horizon=args.horizon,
        stride=args.stride,
        val_fraction=args.val_fraction,
        split_seed=args.split_seed,
        n_samples=args.n_samples,
        max_windows=args.max_windows,
        batch_size=args.batch_size,
        seed=args.seed,
        ablation=args.ablation,
        gif=args.gif,
        plots=not args.no_plots,
        n_examples=args.n_examples,
        labels=args.labels,
        device=args.device,
        workers=args.workers,
        progress=not args.no_progress,
        resume=not args.no_resume,
        persistence=args.persistence,
        threads=args.threads,
        group_runs=args.group_runs,
    )


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg = config_from_args(args)
    except ValueError as e:
        parser.error(str(e))
    try:
        run(cfg, argv=["spots-evaluate", *argv])
    except ValueError as e:  # bad checkpoint, data file or setting: a message, not a traceback
        print(f"spots-evaluate: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
