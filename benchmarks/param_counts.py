"""Parameter counts of the seven world models at the paper's sizes next to Table 1.

    python benchmarks/param_counts.py [--preset paper|small] [--json out.json]

Counts exclude our object-pose readout head (not in the paper; shown separately). Models are
built on the meta device, so this takes about a second.

Why ours differ from Table 1 (all by < 0.02%):
- SVG, SVG-TE, SVTG: exactly +2 * g_dim (512 / 512 / 1024) - the affine weights of the
  encoder's final BatchNorm (before its Tanh), which the notes' DCGAN-64 encoder has; the
  table's counts are consistent with an encoder without that layer.
- SPOTS, SPOTS-small, SPOTS-SOP: the same +2 * g_dim, plus exactly +3,200 = 2 LSTMs x 4 x
  400: we give both LSTM cells of the in-SPOTS ACTP the two bias vectors of PyTorch's LSTM;
  the table's counts are consistent with one bias vector per LSTM.
- ACTP is not in Table 1.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import torch

import worldmodel as wm
from core.cli import cli_main, option
from core.io import write_json
from worldmodel.models.config import PAPER_PARAM_COUNTS as TABLE1

PROG = "param_counts"


@dataclass
class CountsConfig:
    """The preset to count and where to write the rows."""

    preset: str = option("paper", help="model sizes", choices=wm.PRESETS)
    json: Path | None = option(None, help="also write the rows as JSON")


def counts(preset: str) -> list[dict]:
    rows = []
    for name in wm.MODEL_NAMES:
        with torch.device("meta"):
            m = wm.make_model(name, preset)
        ours = wm.count_parameters(m)
        aux = wm.count_parameters(m, exclude_aux=False) - ours
        paper = TABLE1.get(name) if preset == "paper" else None
        rows.append(
            {
                "model": name,
                "ours": ours,
                "pose_readout": aux,
                "paper": paper,
                "diff": None if paper is None else ours - paper,
                "diff_pct": None if paper is None else 100.0 * (ours - paper) / paper,
            }
        )
    return rows


def run(cfg: CountsConfig) -> list[dict]:
    """Print the table (ours vs Table 1) and return its rows."""
    rows = counts(cfg.preset)
    print(f"| model ({cfg.preset}) | ours | Table 1 | diff | diff % | + pose readout |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        paper = "-" if r["paper"] is None else f"{r['paper']:,}"
        diff = "-" if r["diff"] is None else f"{r['diff']:+,}"
        pct = "-" if r["diff_pct"] is None else f"{r['diff_pct']:+.4f}"
        print(
            f"| {r['model']} | {r['ours']:,} | {paper} | {diff} | {pct} | {r['pose_readout']:,} |"
        )
    bad = [r["model"] for r in rows if r["diff_pct"] is not None and abs(r["diff_pct"]) > 10]
    if bad:
        print(f"differences over 10%: {bad}")
    if cfg.json:
        write_json(cfg.json, rows)
    return rows


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    return cli_main(CountsConfig, run, argv, prog=PROG, description=__doc__, resumable=False)


if __name__ == "__main__":
    sys.exit(main())
