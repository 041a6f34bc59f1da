"""``--fit-readout``: fit the object-pose readout head of a trained model on its frozen
test-time latents (:func:`fit_pose_readout`) and write it back to ``OUT/best``
(:func:`run_fit_readout`, with the fit's provenance in its config.json).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch
from torch.utils.data import DataLoader, Dataset

from core.devices import resolve_device
from worldmodel import checkpoint as ckpt
from worldmodel.models import WorldModel
from worldmodel.training.config import RunConfig
from worldmodel.training.datasets import pose_target_fn, to_device


def _readout_features(
    model: WorldModel, dataset: Dataset, pose_fn: Callable, batch_size: int, device, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Test-time latents of a dataset with their pose targets: the latent fast path's
    predicted embeddings and the true frames' encodings, (N, g_dim) and (N, 3|4)."""
    model.eval()
    gen = torch.Generator(device=device).manual_seed(seed)
    xs, ys = [], []
    c = model.context
    with torch.no_grad():
        for batch in DataLoader(dataset, batch_size=batch_size, shuffle=False):
            target = pose_fn(batch)
            if target is None:
                raise ValueError("fitting the readout needs --pose-targets other than 'none'")
            batch = to_device(batch, device)
            r = model.rollout(batch, mode="prior", decode=False, with_targets=True, generator=gen)
            t = target[:, c:].to(device)
            for feat in (r["g"], r["h_target"]):
                xs.append(feat.flatten(0, 1).float())
                ys.append(t.flatten(0, 1).float())
    return torch.cat(xs), torch.cat(ys)


def fit_pose_readout(
    model: WorldModel,
    train_ds: Dataset,
    val_ds: Dataset,
    pose_fn: Callable,
    batch_size: int = 64,
    epochs: int = 200,
    lr: float = 3e-3,
    device: torch.device | str = "cpu",
    seed: int = 0,
) -> dict[str, float]:
    """Fit the object-pose readout head on a trained, frozen model: collect the test-time
    latents (latent fast path and true-frame encodings) once, then regress the head on that
    cache (seconds). Returns validation MSEs before and after (``pose_loss`` units)."""
    if not (model.config.scene and model.config.pose_readout):
        raise ValueError(f"model {model.config.name!r} has no pose readout head")
    device = torch.device(device)
    x, y = _readout_features(model, train_ds, pose_fn, batch_size, device, seed)
    xv, yv = _readout_features(model, val_ds, pose_fn, batch_size, device, seed)
    head = model.pose_head

    def val_mse() -> float:
        with torch.no_grad():
            return float(model.pose_loss(model._pose_units(head(xv)), yv))

    before = val_mse()
    opt = torch.optim.Adam(head.parameters(), lr=lr)
    g = torch.Generator().manual_seed(seed)
    best, best_state = before, {k: v.clone() for k, v in head.state_dict().items()}
    for _ in range(epochs):
        perm = torch.randperm(len(x), generator=g)
        for i in range(0, len(x), 256):
            idx = perm[i : i + 256]
            loss = model.pose_loss(model._pose_units(head(x[idx])), y[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        v = val_mse()
        if v < best:  # keep the head with the best validation error
            best, best_state = v, {k: t.clone() for k, t in head.state_dict().items()}
    head.load_state_dict(best_state)
    model.pose_readout_trained.fill_(True)
    return {"val_pose_mse_before": before, "val_pose_mse_after": best, "rows": len(x)}


def run_fit_readout(cfg: RunConfig, train_ds: Dataset, val_ds: Dataset) -> dict[str, float]:
    """``--fit-readout``: fit OUT/best's readout and save it back (provenance in config.json)."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    model, norm, meta = ckpt.load(cfg.out / "best", map_location=device, expected=cfg.model)
    if "pose_scale" in cfg.overrides:  # the head is refitted, so its units may change
        model.config = dataclasses.replace(
            model.config, pose_scale=float(cfg.overrides["pose_scale"])
        )
    stats = fit_pose_readout(
        model, train_ds, val_ds, pose_target_fn(cfg.pose_targets), device=device, seed=cfg.seed
    )
    extra = {**meta.get("extra", {}), "readout_fit": {**stats, "pose_targets": cfg.pose_targets}}
    ckpt.save(cfg.out / "best", model, norm, extra=extra)
    print(
        f"fitted the pose readout of {cfg.out / 'best'} on {stats['rows']} latents: validation "
        f"MSE {stats['val_pose_mse_before']:.4f} -> {stats['val_pose_mse_after']:.4f}"
    )
    return stats
