"""Evaluation windows: which windows are scored, what a model may see of them (ablations),
its rollouts and the per-window scores, and the example windows of the figures."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from worldmodel import metrics as M
from worldmodel.data import PushDataset, anaesthetise, occlude
from worldmodel.evaluation.config import ABLATIONS, EvalConfig, Loaded


def make_dataset(cfg: EvalConfig, context: int, normalizer: Any, pose_input: str = "measured"):
    """The evaluation windows in one checkpoint's normalisation and fingertip poses."""

    return PushDataset(
        cfg.data,
        context=context,
        horizon=cfg.horizon,
        stride=cfg.stride,
        split=cfg.split,
        val_fraction=cfg.val_fraction,
        normalizer=normalizer,
        seed=cfg.split_seed,
        pose_input=pose_input,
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
        batch = anaesthetise(batch, normalizer)
    elif ablation == "occluded":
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
