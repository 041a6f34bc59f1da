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

Layout: this module loads the checkpoints, runs the passes and holds the CLI (generated from
``EvalConfig``); the parts live in :mod:`worldmodel.evaluation` - ``config`` (settings and
records), ``windows`` (windows, ablations, rollouts, scores, example windows), ``cache``
(``OUT/partial``), ``report`` (aggregation, tables, JSON/CSV) - and the figures in
:mod:`worldmodel.plots`. The names below are re-exported, so ``from worldmodel.evaluate
import EvalConfig, run, markdown_tables, ...`` keeps working.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from core.cli import ArgumentParser, cli_main, config_parser, parse_config
from core.io import write_text
from worldmodel.checkpoint import load
from worldmodel.data.commanded import pose_input_of
from worldmodel.evaluation.cache import fingerprint, load_partial, partial_path, save_partial
from worldmodel.evaluation.config import (
    ABLATIONS,
    HIGHER_IS_BETTER,
    METRIC_TITLES,
    METRICS,
    RESULTS_VERSION,
    SCENE_METRICS,
    TACTILE_METRICS,
    EvalConfig,
    Loaded,
    PassResult,
)
from worldmodel.evaluation.report import (
    group_runs,
    markdown_tables,
    paired_against,
    paired_table,
    per_trial,
    summarise,
    table_columns,
    write_results,
)
from worldmodel.evaluation.windows import (
    contact_activity,
    example_predictions,
    example_truth,
    make_dataset,
    model_inputs,
    pick_examples,
    predict_windows,
    window_indices,
    window_scores,
)
from worldmodel.plots import make_figures

__all__ = [
    "ABLATIONS",
    "HIGHER_IS_BETTER",
    "METRICS",
    "METRIC_TITLES",
    "RESULTS_VERSION",
    "SCENE_METRICS",
    "TACTILE_METRICS",
    "EvalConfig",
    "Loaded",
    "PassResult",
    "Persistence",
    "add_persistence",
    "build_parser",
    "contact_activity",
    "default_labels",
    "evaluate_pass",
    "example_predictions",
    "example_truth",
    "group_runs",
    "load_all",
    "load_checkpoint",
    "main",
    "make_dataset",
    "make_figures",
    "markdown_tables",
    "model_inputs",
    "per_trial",
    "pick_examples",
    "predict_windows",
    "resolve_context",
    "run",
    "summarise",
    "table_columns",
    "window_indices",
    "window_scores",
    "write_results",
]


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


# --- one pass -------------------------------------------------------------------------------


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
    return tqdm(it, desc=desc, unit="batch", dynamic_ncols=True, leave=False)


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
    datasets = [make_dataset(cfg, context, ld.normalizer, pose_input_of(ld.model)) for ld in loaded]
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
            fp = fingerprint(cfg, ld, ablation, context, len(indices))
            ppath = partial_path(out, i, ld.label, ablation)
            res = load_partial(ppath, fp, ld.label, ablation) if cfg.resume else None
            if res is None:
                res = evaluate_pass(cfg, ld, ds, indices, context, ablation, device)
                save_partial(ppath, fp, res)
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
    paired = None
    if cfg.persistence and not cfg.group_runs:
        paired = paired_against(passes, "persistence", cfg.steps, cfg.confidence)
        doc["paired_against_persistence"] = paired
    paths = write_results(out, doc, rows)
    figures: list[Path] = []
    if cfg.plots or cfg.gif:
        figures = make_figures(cfg, loaded, datasets, passes, rows, indices, context, device, out)
    table = markdown_tables(rows, cfg.steps, cfg.horizon, ci_over)
    if paired:
        table += "\n" + paired_table(paired, cfg.steps, cfg.horizon)
    write_text(out / "results.md", table)
    echo("")
    echo(table)
    echo(f"wrote {', '.join(str(p) for p in [*paths.values(), out / 'results.md', *figures])}")
    return doc


# --- CLI ------------------------------------------------------------------------------------


PROG = "spots-evaluate"
DESCRIPTION = "Evaluate world-model checkpoints (SPOTS paper tables, ablations, plots)."


def build_parser() -> ArgumentParser:
    """The ``spots-evaluate`` parser, generated from ``EvalConfig`` (the one ``main`` uses)."""
    return config_parser(EvalConfig, prog=PROG, description=DESCRIPTION)


def parse_args(argv: Sequence[str] | None = None) -> EvalConfig:
    """argv -> EvalConfig; bad values exit 2 with one line (argparse's or EvalConfig's)."""
    return parse_config(EvalConfig, argv, prog=PROG, description=DESCRIPTION)


def main(argv: Sequence[str] | None = None) -> int:
    """The CLI: 0 on success; a bad setting, checkpoint or data file: one line and exit 2,
    not a traceback; Ctrl-C: one line, exit 130 (rerunning reuses the finished passes in
    OUT/partial)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    return cli_main(
        EvalConfig,
        lambda cfg: run(cfg, argv=[PROG, *argv]),
        argv,
        prog=PROG,
        description=DESCRIPTION,
        user_errors=(ValueError,),
    )


if __name__ == "__main__":
    sys.exit(main())
