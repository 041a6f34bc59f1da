"""Figures of the evaluation (matplotlib PNG, imageio GIF), as in the SPOTS paper.

- :func:`plot_metric_curves`: every metric against the horizon step, one line per model and
  ablation, shaded 95% confidence band, the training horizon marked.
- :func:`plot_taxel_traces`: true vs predicted force of the four centre taxels of the 4x4
  pad (normal, shear x, shear y) in newtons, context and prediction horizon.
- :func:`plot_frame_strips`: predicted frames at i+1 / i+3 / i+5 beside the ground truth,
  with the true object mask overlaid in yellow on the predictions (see :func:`object_mask`).
- :func:`write_prediction_gif`: ground truth and every model's rollout side by side.
- :func:`make_figures`: all of the above for one ``python -m worldmodel.evaluate`` run.
- :func:`plot_training_curves`: training loss and validation MAE per epoch (training).

Object mask (label free, from ground-truth frames only): a pixel belongs to the mask at step
i+k when the *true* frame i+k differs from the last context frame i by more than 0.1 (in
[0, 1] units) in any colour channel. It marks where the scene changed - the object's new
place, the place it left and the pusher - not a segmentation; a prediction that moved the
object correctly covers the yellow region with object colour, a static prediction leaves
the object where the mask has a hole.

Figures use matplotlib's object API with the Agg canvas (no pyplot state, no display) and
are written atomically (``core.io.atomic_path``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from core.io import atomic_path
from worldmodel.evaluation.windows import example_predictions, example_truth, pick_examples

CENTRE_TAXELS = ((1, 1), (1, 2), (2, 1), (2, 2))
AXES = ("normal", "shear x", "shear y")
MASK_THRESHOLD = 0.1
MASK_RGB = (1.0, 0.85, 0.0)
MASK_ALPHA = 0.5
METRIC_TITLES = {
    "scene_mae": "scene MAE",
    "scene_mse": "scene MSE",
    "scene_psnr": "scene PSNR (dB)",
    "scene_ssim": "scene SSIM",
    "tactile_mae": "tactile MAE (normalised)",
    "tactile_mae_n": "tactile MAE (N)",
}


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _series_name(row: Mapping[str, Any]) -> str:
    return row["label"] if row["ablation"] == "none" else f"{row['label']} ({row['ablation']})"


def plot_metric_curves(
    rows: Sequence[Mapping[str, Any]], path: str | Path, train_horizon: int | None = None
) -> Path:
    """One panel per metric: mean over trials at each step i+k with its 95% band.

    rows: evaluation rows with ``label``, ``ablation`` and ``per_step[metric] = {"mean": [h],
    "ci95": [h]}``.
    """
    metrics = [m for m in METRIC_TITLES if any(m in r["per_step"] for r in rows)]
    if not metrics:
        raise ValueError("plot_metric_curves: no per-step metrics in the rows")
    ncols = min(3, len(metrics))
    nrows = (len(metrics) + ncols - 1) // ncols
    fig = _figure(4.6 * ncols, 3.4 * nrows)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    styles = {"none": "-", "anaesthetised": "--", "occluded": ":"}
    colours = {}
    for ax, metric in zip(axes, metrics, strict=False):
        for r in rows:
            curve = r["per_step"].get(metric)
            if curve is None:
                continue
            mean = np.asarray(curve["mean"], dtype=float)
            half = np.nan_to_num(np.asarray(curve["ci95"], dtype=float), nan=0.0)
            steps = np.arange(1, len(mean) + 1)
            colour = colours.setdefault(r["label"], f"C{len(colours) % 10}")
            ax.plot(
                steps,
                mean,
                styles.get(r["ablation"], "-"),
                color=colour,
                label=_series_name(r),
                marker="o",
                ms=3,
            )
            finite = np.isfinite(mean)
            ax.fill_between(
                steps[finite],
                (mean - half)[finite],
                (mean + half)[finite],
                color=colour,
                alpha=0.15,
                lw=0,
            )
        if train_horizon:
            ax.axvline(train_horizon, color="k", lw=1.5, alpha=0.6)
        ax.set_title(METRIC_TITLES[metric])
        ax.set_xlabel("prediction step i+k")
        ax.grid(alpha=0.3)
    for ax in axes[len(metrics) :]:
        ax.set_visible(False)
    handles, labels = axes[0].get_legend_handles_labels()
    for ax in axes[1 : len(metrics)]:
        h, lab = ax.get_legend_handles_labels()
        for hh, ll in zip(h, lab, strict=True):
            if ll not in labels:
                handles.append(hh)
                labels.append(ll)
    fig.legend(
        handles,
        labels,
        loc="lower center",
        ncol=min(4, len(labels)),
        bbox_to_anchor=(0.5, -0.02 - 0.03 * ((len(labels) - 1) // 4)),
        frameon=False,
    )
    note = " (black line: training horizon)" if train_horizon else ""
    fig.suptitle(f"Prediction error over the horizon, mean and 95% CI over trials{note}")
    # fixed margins: tight_layout costs seconds per figure for no visible gain here
    fig.subplots_adjust(
        left=0.07,
        right=0.98,
        top=0.9,
        bottom=0.12 + 0.04 * ((len(labels) - 1) // 4),
        wspace=0.3,
        hspace=0.45,
    )
    return _save(fig, path)


def plot_taxel_traces(
    truth: Mapping[str, Any],
    preds: Mapping[str, Mapping[str, Any]],
    context: int,
    path: str | Path,
    train_horizon: int | None = None,
) -> Path:
    """True (black) and predicted force traces of the centre taxels, newtons.

    truth["tactile"]: (E, T, 4, 4, 3) N with T = context + h (optional "trial" names and
    "start" frames for the titles); preds[label]["tactile"]:
    (E, h, 4, 4, 3) N or None (models without taxel output are left out). One block of
    3 rows (normal, shear x, shear y) x 4 centre taxels per example window.
    """
    true = _np(truth["tactile"])
    n_ex, t_len = true.shape[:2]
    models = {k: _np(v["tactile"]) for k, v in preds.items() if v.get("tactile") is not None}
    steps = np.arange(t_len) - (context - 1)  # 0 = last context frame i
    fig = _figure(3.4 * len(CENTRE_TAXELS), 2.0 * 3 * n_ex)
    axes = fig.subplots(3 * n_ex, len(CENTRE_TAXELS), squeeze=False, sharex=True)
    for e in range(n_ex):
        for a, axis_name in enumerate(AXES):
            for j, (r, c) in enumerate(CENTRE_TAXELS):
                ax = axes[3 * e + a, j]
                ax.plot(steps, true[e, :, r, c, a], color="k", lw=2, label="ground truth")
                for m, (label, p) in enumerate(models.items()):
                    # start at the last true context value so the forecast reads as a continuation
                    y = np.concatenate([true[e, context - 1 : context, r, c, a], p[e, :, r, c, a]])
                    ax.plot(
                        steps[context - 1 :],
                        y,
                        color=f"C{m % 10}",
                        lw=1.3,
                        marker=".",
                        label=label,
                    )
                ax.axvline(0, color="grey", lw=0.8)
                if train_horizon:
                    ax.axvline(train_horizon, color="k", lw=1.5, alpha=0.6)
                ax.grid(alpha=0.3)
                if a == 0:
                    # "scenario/split/name" -> "split/name" keeps the title on one line
                    trial = (
                        "/".join(truth["trial"][e].split("/")[-2:])
                        if "trial" in truth
                        else f"window {e}"
                    )
                    st = int(_np(truth["start"])[e]) if "start" in truth else 0
                    ax.set_title(f"{trial} t0={st}: taxel ({r},{c})", fontsize=8)
                if j == 0:
                    ax.set_ylabel(f"{axis_name} (N)")
                if e == n_ex - 1 and a == 2:
                    ax.set_xlabel("step relative to i")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(
        handles,
        labels,
        loc="upper center",
        ncol=len(labels),
        frameon=False,
        bbox_to_anchor=(0.5, 1.0),
    )
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return _save(fig, path)


def object_mask(
    future: torch.Tensor | np.ndarray,
    last_context: torch.Tensor | np.ndarray,
    threshold: float = MASK_THRESHOLD,
) -> np.ndarray:
    """Changed-pixel mask of the true future frames.

    future: (h, 3, H, W) true frames i+1..i+h in [0, 1]; last_context: (3, H, W) frame i.
    Returns (h, H, W) bool: any channel differs by more than ``threshold``.
    """
    f, c = _np(future).astype(np.float32), _np(last_context).astype(np.float32)
    if f.ndim != 4 or f.shape[1:] != c.shape:
        raise ValueError(
            f"object_mask: need future (h, 3, H, W) and last_context (3, H, W), got "
            f"{f.shape} and {c.shape}"
        )
    return np.abs(f - c[None]).max(axis=1) > threshold


def overlay_mask(image: np.ndarray, mask: np.ndarray, alpha: float = MASK_ALPHA) -> np.ndarray:
    """image (H, W, 3) [0, 1] with ``mask`` (H, W) blended towards yellow."""
    out = image.copy()
    out[mask] = (1 - alpha) * out[mask] + alpha * np.asarray(MASK_RGB)
    return out


def _hwc(x: np.ndarray) -> np.ndarray:
    return np.clip(np.transpose(x, (1, 2, 0)), 0.0, 1.0)


def plot_frame_strips(
    truth: Mapping[str, Any],
    preds: Mapping[str, Mapping[str, Any]],
    context: int,
    steps: Sequence[int],
    path: str | Path,
) -> Path:
    """Ground truth and each model's predicted frames at the given steps (paper figures).

    truth["image"]: (E, T, 3, 64, 64); preds[label]["image"]: (E, h, 3, 64, 64) or None.
    Per example: a row of ground truth (first column: the last context frame i) and one row
    per model with the true object mask (yellow) blended into its predictions.
    """
    true = _np(truth["image"])
    n_ex, t_len = true.shape[:2]
    h = t_len - context
    steps = [k for k in steps if 1 <= k <= h]
    if not steps:
        raise ValueError(f"plot_frame_strips: no step of {steps} within the horizon {h}")
    models = {k: _np(v["image"]) for k, v in preds.items() if v.get("image") is not None}
    rows_per = 1 + len(models)
    ncols = 1 + len(steps)
    fig = _figure(1.7 * ncols + 1.2, 1.75 * rows_per * n_ex)
    axes = fig.subplots(rows_per * n_ex, ncols, squeeze=False)
    for e in range(n_ex):
        last = true[e, context - 1]
        mask = object_mask(true[e, context:], last)
        base = rows_per * e
        for col in range(ncols):
            for r in range(rows_per):
                axes[base + r, col].set_xticks([])
                axes[base + r, col].set_yticks([])
        axes[base, 0].imshow(_hwc(last), interpolation="nearest")
        axes[base, 0].set_title("context i", fontsize=8)
        axes[base, 0].set_ylabel("ground truth", fontsize=8)
        for col, k in enumerate(steps, start=1):
            axes[base, col].imshow(_hwc(true[e, context + k - 1]), interpolation="nearest")
            axes[base, col].set_title(f"i+{k}", fontsize=8)
        for r, (label, p) in enumerate(models.items(), start=1):
            axes[base + r, 0].set_ylabel(label, fontsize=8)
            axes[base + r, 0].axis("off")
            for col, k in enumerate(steps, start=1):
                img = overlay_mask(_hwc(p[e, k - 1]), mask[k - 1])
                axes[base + r, col].imshow(img, interpolation="nearest")
            # keep the label readable although the first cell is empty
            axes[base + r, 0].text(
                0.95,
                0.5,
                label,
                ha="right",
                va="center",
                fontsize=8,
                transform=axes[base + r, 0].transAxes,
            )
    fig.suptitle(
        "Predicted frames; yellow: pixels where the true scene changed since i", fontsize=9
    )
    fig.tight_layout(rect=(0, 0, 1, 0.98))
    return _save(fig, path)


def _to_uint8(x: np.ndarray, scale: int) -> np.ndarray:
    img = (np.clip(np.transpose(x, (1, 2, 0)), 0, 1) * 255 + 0.5).astype(np.uint8)
    return img.repeat(scale, axis=0).repeat(scale, axis=1)


def write_prediction_gif(
    truth: Mapping[str, Any],
    preds: Mapping[str, Mapping[str, Any]],
    context: int,
    path: str | Path,
    scale: int = 3,
    frame_ms: int = 300,
) -> Path:
    """Animated GIF: per example window a row of [ground truth | model 1 | model 2 ...].

    During the context the model columns show the true context frames (what the model saw);
    afterwards their own predictions. A header names the columns and the step.
    """
    import imageio.v3 as iio
    from PIL import Image, ImageDraw

    true = _np(truth["image"])
    n_ex, t_len = true.shape[:2]
    models = {k: _np(v["image"]) for k, v in preds.items() if v.get("image") is not None}
    names = ["truth", *models]
    tile = 64 * scale
    pad = 4
    header = 28
    width = len(names) * (tile + pad) + pad
    height = header + n_ex * (tile + pad) + pad
    frames = []
    for t in range(t_len):
        canvas = np.full((height, width, 3), 255, dtype=np.uint8)
        for e in range(n_ex):
            y = header + pad + e * (tile + pad)
            for col, name in enumerate(names):
                if col == 0 or t < context:
                    img = true[e, t]
                else:
                    img = models[name][e, t - context]
                x = pad + col * (tile + pad)
                canvas[y : y + tile, x : x + tile] = _to_uint8(img, scale)
        pil = Image.fromarray(canvas)
        draw = ImageDraw.Draw(pil)
        step = t - (context - 1)
        when = f"context i{step:+d}" if t < context else f"prediction i+{step}"
        if step == 0:
            when = "context i"
        draw.text((pad, 2), when, fill=(0, 0, 0))
        for col, name in enumerate(names):
            draw.text((pad + col * (tile + pad), 14), name[:30], fill=(0, 0, 160))
        frames.append(np.asarray(pil))
    path = Path(path)
    with atomic_path(path) as tmp:
        iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=frame_ms, loop=0)
    return path


def plot_training_curves(history: Mapping[str, Any], path: str | Path) -> Path | None:
    """Training loss and validation MAE per epoch of a ``history.json`` dict (None: no
    epoch finished yet, nothing written)."""
    ep = history["epochs"]
    if not ep:
        return None
    fig = _figure(9, 3.2)
    ax = fig.subplots(1, 2)
    ax[0].plot([r["epoch"] for r in ep], [r["train_loss"] for r in ep], "o-")
    ax[0].set(xlabel="epoch", ylabel="train loss", title=history["model"])
    for key in ("scene_mae", "tactile_mae"):
        if key in ep[0]:
            ax[1].plot([r["epoch"] for r in ep], [r[key] for r in ep], "o-", label=key)
    ax[1].set(xlabel="epoch", ylabel="validation MAE (prior)")
    ax[1].legend()
    fig.tight_layout()
    return _save(fig, Path(path))


# --- the evaluation figures (python -m worldmodel.evaluate) ---------------------------------


def make_figures(
    cfg: Any,
    loaded: list[Any],
    datasets: list[Any],
    passes: list[Any],
    rows: list[dict[str, Any]],
    indices: np.ndarray,
    context: int,
    device: torch.device,
    out: Path,
) -> list[Path]:
    """Metric curves of ``rows``; per ablation taxel traces, frame strips and the GIF of the
    example windows (most ground-truth contact, one per trial). Returns the written paths.
    ``cfg``, ``loaded``, ``passes``: ``worldmodel.evaluation.config`` records."""

    written: list[Path] = []
    train_h = int(getattr(loaded[0].model, "horizon", 0)) or None
    if cfg.plots:
        written.append(plot_metric_curves(rows, out / "metrics_vs_horizon.png", train_h))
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
                    plot_taxel_traces(
                        truth, preds, context, out / f"taxel_traces{suffix}.png", train_h
                    )
                )
            if any(p["image"] is not None for p in preds.values()):
                written.append(
                    plot_frame_strips(
                        truth, preds, context, cfg.strip_steps, out / f"frame_strips{suffix}.png"
                    )
                )
        if cfg.gif and any(p["image"] is not None for p in preds.values()):
            written.append(
                write_prediction_gif(truth, preds, context, out / f"predictions{suffix}.gif")
            )
    return written
