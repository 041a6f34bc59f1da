"""How much a model's fingertip-pose input tells the two members of a mirrored pair apart,
next to how much its taxels do: the size of the second touch channel.

    python benchmarks/yield_channel.py runs/ship/data/visually_identical/test_unseen \\
        --checkpoint checkpoints/spots [--after 5] [--json results/yield_channel.json]

The members of a mirrored pair (collection groups) get the same start and the same actions
under mirrored hidden patches, so any difference in a model's inputs is what the contact did.
For every pair whose members touch the object, over the ``--after`` frames from the first
contact frame of either member: the largest absolute difference between the members, per
fingertip-pose dimension (x, y, z, qw, qx, qy, qz) and over the 48 taxels, in the model's
input units (the checkpoint's normaliser) and in raw units (mm for x, y, z; 1e-3 for the
quaternion components; N for the taxels). Rows: the measured poses (what a
``pose_input="measured"`` model reads), the commanded poses (``pose_input="commanded"``,
``worldmodel.data.commanded``: one command stream, so no difference at all) and the
taxels. Median and 90th percentile over the pairs.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.cli import UsageError, cli_main, option
from core.io import check_writable, write_json
from worldmodel import checkpoint
from worldmodel.data import PushDataset

PROG = "yield_channel"

DIMS = ("x", "y", "z", "qw", "qx", "qy", "qz")
RAW_SCALE = np.array([1e3, 1e3, 1e3, 1e3, 1e3, 1e3, 1e3])  # m -> mm, quaternion -> 1e-3


def _largest(x, y, frames: slice, axis=0) -> np.ndarray:
    """max |x - y| over ``frames`` (and the other ``axis``) of two members' (T, ...) inputs."""
    return (x[frames] - y[frames]).abs().amax(axis).double().numpy()


def pair_differences(data, normalizer, after: int) -> dict[str, np.ndarray]:
    """Per pair (n, ...): ``measured`` / ``commanded`` (n, 7) normalised pose differences,
    ``measured_raw`` (n, 7) in raw units (``RAW_SCALE``), ``tactile`` / ``tactile_raw`` (n,)
    the largest taxel difference (normalised / N), all the largest over the ``after`` frames
    from the pair's first contact frame."""
    kw = dict(context=1, horizon=0, split="all", normalizer=normalizer, ground_truth=True,
              whole_trials=True)  # fmt: skip
    lengths = {t.length for t in PushDataset(data, **kw).trials}
    if len(lengths) != 1:
        raise ValueError(f"trials of several lengths {sorted(lengths)}; pass one length's files")
    kw["horizon"] = lengths.pop() - 1
    meas = PushDataset(data, **kw)
    cmd = PushDataset(data, pose_input="commanded", **kw)
    groups = meas.trial_groups()
    out: dict[str, list] = {k: [] for k in ("measured", "commanded", "measured_raw", "tactile",
                                             "tactile_raw")}  # fmt: skip
    for g in np.unique(groups[groups >= 0]):
        members = np.flatnonzero(groups == g)
        if len(members) != 2:
            continue  # a member in another split or file set
        i, j = (int(m) for m in members)
        a, b = meas[i], meas[j]
        touched = (a["contact"] | b["contact"]).numpy()
        if not touched.any():
            continue
        w = slice(int(np.argmax(touched)), int(np.argmax(touched)) + after)
        ca, cb = cmd[i], cmd[j]
        out["measured"].append(_largest(a["pose"], b["pose"], w))
        out["commanded"].append(_largest(ca["pose"], cb["pose"], w))
        out["measured_raw"].append(_largest(a["raw_pose"], b["raw_pose"], w) * RAW_SCALE)
        out["tactile"].append(float(_largest(a["tactile"], b["tactile"], w, (0, 1))))
        out["tactile_raw"].append(
            float(_largest(a["raw_tactile"], b["raw_tactile"], w, (0, 1, 2, 3)))
        )
    if not out["measured"]:
        raise ValueError(f"{data}: no mirrored pair whose members touch the object")
    return {k: np.asarray(v) for k, v in out.items()}


def summary(d: dict[str, np.ndarray]) -> dict:
    def stats(x):
        return {"median": np.median(x, 0).tolist(), "p90": np.quantile(x, 0.9, 0).tolist()}

    return {"pairs": len(d["measured"]), "dims": list(DIMS),
            **{k: stats(v) for k, v in d.items()}}  # fmt: skip


@dataclass
class YieldConfig:
    """The mirrored-pair trials, whose input units, and the frames compared."""

    data: list[Path] = option(help="HDF5 files or directories with pairs", positional=True)
    checkpoint: Path = option(help="whose input units to use")
    after: int = option(5, help="frames from the first contact")
    json: Path | None = option(None, help="also write the report here (JSON)")

    def __post_init__(self) -> None:
        if self.after < 1:
            raise ValueError(f"--after must be >= 1, got {self.after}")
        if not (Path(self.checkpoint) / "config.json").is_file():
            raise ValueError(f"--checkpoint {self.checkpoint} is not a checkpoint directory")


def run(a: YieldConfig) -> dict:
    """Measure the pairs' input differences; print the table and return the report."""
    if a.json is not None:
        try:
            check_writable(a.json, "--json")
        except ValueError as e:
            raise UsageError(str(e)) from None
    _, norm, _ = checkpoint.load(a.checkpoint)
    rep = summary(pair_differences([str(p) for p in a.data], norm, a.after))
    rep["config"] = {"data": [str(p) for p in a.data], "checkpoint": str(a.checkpoint),
                     "after": a.after}  # fmt: skip
    print(f"{rep['pairs']} mirrored pairs, the {a.after} frames from the first contact: "
          "largest member difference, median [90th percentile]")  # fmt: skip
    print("| input | " + " | ".join(DIMS) + " | taxels (max of 48) |")
    print("|---" * (len(DIMS) + 2) + "|")

    def cells(key):
        m, p = rep[key]["median"], rep[key]["p90"]
        return [
            f"{x:.3g} [{y:.3g}]" for x, y in zip(np.atleast_1d(m), np.atleast_1d(p), strict=True)
        ]

    tac, tac_raw = cells("tactile")[0], cells("tactile_raw")[0]
    print("| measured pose, model units | " + " | ".join(cells("measured")) + f" | {tac} |")
    print("| commanded pose, model units | " + " | ".join(cells("commanded")) + " | |")
    print("| measured pose, mm / 1e-3 | " + " | ".join(cells("measured_raw")) + f" | {tac_raw} N |")
    if a.json:
        write_json(a.json, rep)
    return rep


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    return cli_main(YieldConfig, run, argv, prog=PROG, description=__doc__, resumable=False)


if __name__ == "__main__":
    sys.exit(main())
