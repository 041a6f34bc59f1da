"""Reporting: per-trial and per-run aggregation with Student-t intervals, the markdown
tables, and ``results.json`` / ``results.csv`` / ``per_step.csv``."""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from core.io import write_text
from worldmodel import metrics as M
from worldmodel.evaluation.config import (
    HIGHER_IS_BETTER,
    METRIC_TITLES,
    METRICS,
    SCENE_METRICS,
    PassResult,
)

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


PAIRED_METRICS = ("scene_mae", "tactile_mae")


def paired_against(
    passes: Sequence[PassResult],
    reference: str,
    steps: Sequence[int],
    confidence: float,
    metrics: Sequence[str] = PAIRED_METRICS,
) -> list[dict[str, Any]]:
    """Per-trial paired differences, model - ``reference`` (e.g. persistence), per ablation.

    For every pass other than the reference's and every metric both have: the difference
    of the trials' means over the horizon (``<metric>``) and at step i+k (``<metric>@<k>``),
    each {"mean", "ci95", "p", "relative", "n_trials"} (Student-t interval and two-sided
    paired t-test p over trials; ``relative`` = mean difference / the reference's mean).
    Negative is the model better (lower error). Needs the same trials in both passes.
    """
    from scipy import stats

    # the reference's trial means, once per (ablation, metric) rather than once per model
    refs = {
        (r.ablation, name): per_trial(r.scores[name], r.episode)
        for r in passes
        if r.label == reference
        for name in metrics
        if name in r.scores
    }
    ref_ablations = {r.ablation for r in passes if r.label == reference}
    out = []
    for res in passes:
        if res.label == reference or res.ablation not in ref_ablations:
            continue
        entry: dict[str, Any] = {"label": res.label, "ablation": res.ablation, "against": reference}
        for name in metrics:
            if name not in res.scores or (res.ablation, name) not in refs:
                continue
            a, ta = per_trial(res.scores[name], res.episode)
            b, tb = refs[res.ablation, name]
            if not np.array_equal(ta, tb):
                raise ValueError(
                    f"{res.label} [{res.ablation}]: its trials differ from {reference}'s"
                )
            cols = {name: (a.mean(1), b.mean(1))}
            cols.update(
                {f"{name}@{k}": (a[:, k - 1], b[:, k - 1]) for k in steps if k <= a.shape[1]}
            )
            for key, (x, y) in cols.items():
                d = x - y
                mean, half = _ci(d, confidence)
                p = float(stats.ttest_1samp(d, 0.0).pvalue) if len(d) > 1 else math.nan
                base = float(y.mean())
                entry[key] = {
                    "mean": mean,
                    "ci95": half,
                    "p": p,
                    "relative": mean / base if base else math.nan,
                    "n_trials": len(d),
                }
        out.append(entry)
    return out


def paired_table(entries: list[dict[str, Any]], steps: Sequence[int], horizon: int) -> str:
    """Markdown table of :func:`paired_against` (difference [95% CI], relative, p)."""
    if not entries:
        return ""
    titles = {"scene_mae": "scene MAE", "tactile_mae": "tactile MAE"}
    cols = [("", f"i+1..{horizon}"), *[(f"@{k}", f"i+{k}") for k in steps if k <= horizon]]
    keys = [(f"{m}{s}", f"{titles[m]} {t}") for m in PAIRED_METRICS for s, t in cols]
    keys = [(k, h) for k, h in keys if any(k in e for e in entries)]
    ref = entries[0]["against"]
    lines = [
        f"**Paired per trial against {ref}** (model - {ref}: mean [95% CI], relative, "
        "paired t p; negative = lower error than the reference)",
        "",
        "| Model | Ablation | " + " | ".join(h for _, h in keys) + " |",
        "|---|---|" + "---|" * len(keys),
    ]
    for e in entries:
        cells = []
        for k, _ in keys:
            v = e.get(k)
            if v is None:
                cells.append("-")
                continue
            lo, hi = v["mean"] - v["ci95"], v["mean"] + v["ci95"]
            cells.append(
                f"{v['mean']:+.4f} [{lo:+.4f}, {hi:+.4f}], {100 * v['relative']:+.1f}%, "
                f"p = {v['p']:.2g}"
            )
        lines.append(f"| {e['label']} | {e['ablation']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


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
    write_text(paths["json"], json.dumps(_json_safe(doc), indent=1, allow_nan=False) + "\n")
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
    write_text(paths["csv"], buf.getvalue())
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["label", "ablation", "metric", "step", "mean", "ci95"])
    for r in rows:
        for metric, curve in r["per_step"].items():
            for k, (m, h) in enumerate(zip(curve["mean"], curve["ci95"], strict=True), start=1):
                w.writerow([r["label"], r["ablation"], metric, k, repr(m), repr(h)])
    write_text(paths["per_step"], buf.getvalue())
    return paths


def _summary_order(key: str) -> tuple[int, int]:
    base, _, step = key.partition("@")
    return METRICS.index(base) if base in METRICS else len(METRICS), int(step or 0)
