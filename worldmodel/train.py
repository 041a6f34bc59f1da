"""Train a world model: ``python -m worldmodel.train`` (console script ``spots-train``).

Examples::

    python -m worldmodel.train --model spots --data data/vi_small --out runs/spots \\
        --preset small --epochs 20 --seed 0
    python -m worldmodel.train --model spots --data data/vi_small --out runs/spots --resume
    torchrun --nproc_per_node 2 -m worldmodel.train --model svg --data ... --out ...

Writes ``OUT/last`` (weights + optimizer / scheduler / RNG / loop state, every epoch and
every ``--save-every`` steps), ``OUT/best`` (best validation MAE), ``OUT/history.json``,
``OUT/history.csv`` and ``OUT/curves.png``. A non-empty ``OUT`` is refused unless
``--resume`` (continue ``OUT/last``, refused on other data or settings: see
:func:`check_resumable`, ``RESUME_MAY_CHANGE``) or ``--overwrite`` (replace the run).

The trainer lives in :mod:`worldmodel.training` (config, datasets, sampler, ddp, resume,
loop, readout, cli); this module is its public face and re-exports its names.
"""

from __future__ import annotations

import sys

from worldmodel.training.cli import EPILOG, build_parser, main, parse_args
from worldmodel.training.config import (
    RESUME_MAY_CHANGE,
    RunConfig,
    TrainArgs,
    build_model,
    parse_overrides,
)
from worldmodel.training.datasets import build_datasets, dataset_horizon, pose_target_fn
from worldmodel.training.loop import end_epoch, finish, setup, train, train_epoch, validate
from worldmodel.training.readout import fit_pose_readout, run_fit_readout
from worldmodel.training.resume import (
    RUN_OUTPUTS,
    Run,
    check_out,
    check_resumable,
    data_fingerprint,
    prepare_out,
    resume,
    settings_fingerprint,
)
from worldmodel.training.sampler import GlobalBatchSampler, pair_units

_pose_target_fn = pose_target_fn  # the name before the split into worldmodel.training

__all__ = [
    "EPILOG",
    "RESUME_MAY_CHANGE",
    "RUN_OUTPUTS",
    "GlobalBatchSampler",
    "Run",
    "RunConfig",
    "TrainArgs",
    "build_datasets",
    "build_model",
    "build_parser",
    "check_out",
    "check_resumable",
    "data_fingerprint",
    "dataset_horizon",
    "end_epoch",
    "finish",
    "fit_pose_readout",
    "main",
    "pair_units",
    "parse_args",
    "parse_overrides",
    "pose_target_fn",
    "prepare_out",
    "resume",
    "run_fit_readout",
    "settings_fingerprint",
    "setup",
    "train",
    "train_epoch",
    "validate",
]

if __name__ == "__main__":
    sys.exit(main())
