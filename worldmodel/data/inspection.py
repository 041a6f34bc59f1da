"""Inspect pushing datasets: counts, shapes, value ranges, tactile statistics, a PNG sheet.

Every array of every episode is read in full, so a corrupted chunk (Fletcher-32 checksum),
a truncated file, a missing key, a wrong shape or a schema mismatch is reported with the
file, the episode and the problem (exit status 2). CLI::

    python -m worldmodel.data.inspection DIR_OR_FILE [...] [--png sheet.png] [--json out.json]

(``python -m envs.collect inspect`` runs the same code.)
"""

from __future__ import annotations

import sys
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from core.cli import UsageError, cli_main, option
from core.io import atomic_path, write_json
from worldmodel.data.schema import BRANCH_FIELDS, FIELDS, DataFormatError
from worldmodel.data.storage import EpisodeReader, find_files

PROG = "python -m worldmodel.data.inspection"
AXES = ("normal", "shear_x", "shear_y")
# A fingertip step that differs from the previous one by more than this (m) counts as a change
# of the action: how often the data show the fingertip's motion change, which a world model
# needs in order to learn how the object answers the actions (issue 10).
STEP_CHANGE_M = 1e-3


class _Range:
    def __init__(self) -> None:
        self.lo, self.hi, self.shapes, self.dtype = np.inf, -np.inf, set(), None

    def add(self, a: np.ndarray) -> None:
        self.shapes.add(tuple(a.shape[1:]))
        self.dtype = str(a.dtype)
        if a.size:
            self.lo = min(self.lo, float(a.min()))
            self.hi = max(self.hi, float(a.max()))


def _shape_union(shapes: set[tuple[int, ...]]) -> list[int | str]:
    """Trailing shapes seen across episodes; a dimension that varies prints as 'a..b'."""
    dims = list(zip(*shapes, strict=True))
    return [d[0] if len(set(d)) == 1 else f"{min(d)}..{max(d)}" for d in dims]


def inspect_dataset(
    paths: str | Path | Iterable[str | Path], png: str | Path | None = None, n_sample: int = 4
) -> dict[str, Any]:
    """Read and check everything under ``paths``; return a JSON-able report, write a sheet."""
    files = find_files(paths)
    ranges = {k: _Range() for k in (*FIELDS, *BRANCH_FIELDS)}
    groups: Counter[str] = Counter()
    patches: Counter[str] = Counter()
    objects: Counter[str] = Counter()
    lengths: list[int] = []
    tac_sum = np.zeros(3)
    tac_sq = np.zeros(3)
    tac_peak = np.zeros(3)
    tac_n = 0
    contact = slip = gt_frames = 0
    occluded: int | None = None  # occluded frames; None: no file holds the mask
    step_changes: list[np.ndarray] = []
    protocols: Counter[str] = Counter()
    samples: list[tuple[str, dict[str, np.ndarray]]] = []
    units = set()
    for path in files:
        with EpisodeReader(path) as r:
            units.add(str(r.attrs.get("tactile_units", "")))
            group = f"{r.attrs['scenario']}/{r.attrs['split']}"
            for name in r.names:
                arrays = r.read(name)
                attrs = r.episode_attrs(name)
                groups[group] += 1
                lengths.append(len(arrays["image"]))
                for k, a in arrays.items():
                    ranges[k].add(a)
                    if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
                        raise DataFormatError(path, f"{k!r} holds NaN or inf values", name)
                d = (arrays["tactile"] - arrays["tactile"][0]).reshape(-1, 3).astype(np.float64)
                tac_sum += d.sum(0)
                tac_sq += (d**2).sum(0)
                tac_peak = np.maximum(tac_peak, np.abs(d).max(0))
                tac_n += len(d)
                if "contact" in arrays:
                    contact += int(arrays["contact"].sum())
                    slip += int(arrays["slip"].sum()) if "slip" in arrays else 0
                    gt_frames += len(arrays["contact"])
                if "occluded" in arrays:
                    occluded = (occluded or 0) + int(arrays["occluded"].sum())
                steps = np.diff(arrays["ee_pose"][:, :2].astype(np.float64), axis=0)
                step_changes.append(np.linalg.norm(np.diff(steps, axis=0), axis=1))
                if attrs.get("protocol"):
                    protocols[str(attrs["protocol"])] += 1
                if attrs.get("friction_patch"):
                    patches[str(attrs["friction_patch"])] += 1
                for o in attrs.get("objects") or []:
                    objects[str(o)] += 1
                if len(samples) < n_sample:
                    samples.append((f"{path.name}:{name}", arrays))
    mean = tac_sum / max(tac_n, 1)
    std = np.sqrt(np.maximum(tac_sq / max(tac_n, 1) - mean**2, 0.0))
    report: dict[str, Any] = {
        "files": len(files),
        "episodes": len(lengths),
        "frames": int(sum(lengths)),
        "episode_length": {"min": min(lengths), "max": max(lengths)},
        "by_split": dict(sorted(groups.items())),
        "arrays": {
            k: {
                "shape": ["M" if k in BRANCH_FIELDS else "T", *_shape_union(v.shapes)],
                "dtype": v.dtype,
                "min": v.lo,
                "max": v.hi,
            }
            for k, v in ranges.items()
            if v.dtype is not None
        },
        "tactile_units": sorted(units),
        "tactile_minus_first_frame": {
            ax: {"mean": float(mean[i]), "std": float(std[i]), "max_abs": float(tac_peak[i])}
            for i, ax in enumerate(AXES)
        },
    }
    dv = np.concatenate(step_changes) if step_changes else np.zeros(0)
    if dv.size:
        report["fingertip_step_change"] = {
            "threshold_m": STEP_CHANGE_M,
            "fraction_above": float((dv > STEP_CHANGE_M).mean()),
            "median_m": float(np.median(dv)),
            "p90_m": float(np.percentile(dv, 90)),
        }
    if protocols:
        report["protocols"] = dict(sorted(protocols.items()))
    if gt_frames:
        report["contact_fraction"] = contact / gt_frames
        report["slip_fraction"] = slip / gt_frames
    if occluded is not None:  # files without the mask count as all-False (schema.ABSENT_FALSE)
        report["occluded_fraction"] = occluded / report["frames"]
    if patches:
        report["friction_patches"] = dict(sorted(patches.items()))
    if objects:
        report["objects"] = dict(sorted(objects.items()))
    if png is not None:
        report["png"] = str(write_sheet(samples, png))
    return report


def write_sheet(
    samples: list[tuple[str, dict[str, np.ndarray]]], png: str | Path, n_frames: int = 6
) -> Path:
    """PNG: per sample episode, evenly spaced frames and its baseline-free taxel traces."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    rows = max(len(samples), 1)
    fig, axes = plt.subplots(
        rows,
        n_frames + 1,
        figsize=(2 * n_frames + 4, 2.1 * rows),
        squeeze=False,
        gridspec_kw={"width_ratios": [1] * n_frames + [2.5]},
    )
    for row, (label, arrays) in enumerate(samples):
        T = len(arrays["image"])
        for col, t in enumerate(np.linspace(0, T - 1, n_frames).round().astype(int)):
            ax = axes[row, col]
            ax.imshow(arrays["image"][t])
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"t={t}", fontsize=8)
            if col == 0:
                ax.set_ylabel(label, fontsize=7)
        d = (arrays["tactile"] - arrays["tactile"][0]).reshape(T, 16, 3)
        ax = axes[row, -1]
        for taxel in range(16):
            ax.plot(d[:, taxel, 0], color="tab:red", lw=0.6, alpha=0.6)
            ax.plot(d[:, taxel, 1], color="tab:blue", lw=0.6, alpha=0.6)
            ax.plot(d[:, taxel, 2], color="tab:green", lw=0.6, alpha=0.6)
        ax.set_title("taxels - first frame (red normal, blue shear x, green shear y)", fontsize=7)
        ax.tick_params(labelsize=7)
        ax.set_xlabel("frame", fontsize=7)
    fig.tight_layout()
    with atomic_path(png) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    plt.close(fig)
    return png


def format_report(report: dict[str, Any]) -> str:
    lines = [
        f"files {report['files']}   episodes {report['episodes']}   frames {report['frames']}"
        f"   episode length {report['episode_length']['min']}..{report['episode_length']['max']}",
        "episodes by scenario/split: "
        + ", ".join(f"{k} {v}" for k, v in report["by_split"].items()),
        "",
        f"{'array':<12} {'shape':<18} {'dtype':<8} {'min':>12} {'max':>12}",
    ]
    for k, a in report["arrays"].items():
        shape = "(" + ", ".join(map(str, a["shape"])) + ")"
        lines.append(f"{k:<12} {shape:<18} {a['dtype']:<8} {a['min']:>12.4g} {a['max']:>12.4g}")
    lines += ["", f"tactile minus first frame ({', '.join(report['tactile_units'])}):"]
    for ax, s in report["tactile_minus_first_frame"].items():
        lines.append(
            f"  {ax:<8} mean {s['mean']:>10.4g}  std {s['std']:>10.4g}  "
            f"max |.| {s['max_abs']:>10.4g}"
        )
    if "contact_fraction" in report:
        lines.append(
            f"contact in {100 * report['contact_fraction']:.1f}% of frames, slip in "
            f"{100 * report['slip_fraction']:.1f}%"
        )
    if "occluded_fraction" in report:
        lines.append(f"camera occluded in {100 * report['occluded_fraction']:.1f}% of frames")
    if "fingertip_step_change" in report:
        f = report["fingertip_step_change"]
        lines.append(
            f"fingertip step changes by > {1e3 * f['threshold_m']:.0f} mm in "
            f"{100 * f['fraction_above']:.1f}% of steps (median {1e3 * f['median_m']:.2f} mm, "
            f"p90 {1e3 * f['p90_m']:.2f} mm)"
        )
    if "protocols" in report:
        lines.append("protocols: " + ", ".join(f"{k} {v}" for k, v in report["protocols"].items()))
    if "friction_patches" in report:
        lines.append(
            "friction patches: "
            + ", ".join(f"{k} {v}" for k, v in report["friction_patches"].items())
        )
    if "objects" in report:
        lines.append("objects: " + ", ".join(f"{k} {v}" for k, v in report["objects"].items()))
    if "png" in report:
        lines.append(f"sheet: {report['png']}")
    return "\n".join(lines)


@dataclass
class InspectConfig:
    """The datasets to read in full and where the sheet and the report go."""

    paths: list[Path] = option(help="dataset files or directories", positional=True)
    png: Path | None = option(
        None,
        help="sample sheet to write (default: inspect.png in the first directory, "
        "or FILE.inspect.png)",
    )
    json: Path | None = option(None, help="also write the report as JSON")
    samples: int = option(4, help="episodes shown in the sheet")

    def __post_init__(self) -> None:
        if self.samples < 0:
            raise ValueError(f"--samples must be >= 0, got {self.samples}")

    def sheet_path(self) -> Path:
        """``--png``, or beside the first path."""
        first = Path(self.paths[0])
        if self.png is not None:
            return Path(self.png)
        return (
            first / "inspect.png"
            if first.is_dir()
            else first.with_name(first.name + ".inspect.png")
        )


def run_inspect(cfg: InspectConfig) -> None:
    """Read everything, print the report, write the sheet (and the JSON)."""
    png = cfg.sheet_path()
    try:
        report = inspect_dataset(cfg.paths, png=png, n_sample=cfg.samples)
    except OSError as e:  # e.g. a read-only dataset folder for the default sheet path
        raise UsageError(
            f"cannot write the sample sheet {png} ({e}); choose one with --png"
        ) from None
    print(format_report(report))
    if cfg.json:
        write_json(cfg.json, report)


def main(
    argv: list[str] | None = None,
    *,
    prog: str = PROG,
    description: str = __doc__,
) -> int:
    """The CLI (also ``python -m envs.collect inspect``): 0 on success, 2 for bad input or a
    dataset problem (one line on stderr naming the file, the episode and the problem)."""
    return cli_main(
        InspectConfig,
        run_inspect,
        argv,
        prog=prog,
        description=description,
        user_errors=(DataFormatError,),
        resumable=False,
    )


if __name__ == "__main__":
    sys.exit(main())
