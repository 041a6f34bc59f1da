"""``spots-train`` (``python -m worldmodel.train``): the command line of a training run.

The options are :class:`~worldmodel.training.config.TrainArgs`' fields (``core.cli``): usage
errors exit 2 with one line, Ctrl-C exits 130 with the hint to ``--resume``. The run folder's
rules are checked before any data is read.
"""

from __future__ import annotations

import sys

from core.cli import ArgumentParser, config_parser, parse_config, run_cli
from core.devices import resolve_device
from worldmodel.training import ddp
from worldmodel.training.config import RESUME_MAY_CHANGE, RunConfig, TrainArgs, build_model
from worldmodel.training.datasets import build_datasets, dataset_horizon
from worldmodel.training.loop import train
from worldmodel.training.readout import run_fit_readout
from worldmodel.training.resume import check_out

PROG = "spots-train"
DESCRIPTION = (
    "Train a world model: ``python -m worldmodel.train`` (console script ``spots-train``)."
)
_MAY_CHANGE = ", ".join(
    "--" + n.replace("_", "-")
    for n in RESUME_MAY_CHANGE
    if n not in ("resume", "overwrite", "fit_readout")
)
EPILOG = f"""\
run folder rules:
  a non-empty --out is refused unless --resume (continue OUT/last) or --overwrite (remove
  the previous run's best/, last/, history and curves first); --resume into an empty or
  missing --out starts fresh; --resume refuses a run trained on other data (file contents,
  context, horizon, stride, val fraction, data seed, ground truth) or other settings (model,
  preset, --set overrides, seed, batch size, lr, schedule, grad clip, bf16, pose targets,
  sync BN). These may change on --resume: {_MAY_CHANGE}.
"""


def build_parser() -> ArgumentParser:
    """The ``spots-train`` parser: RunConfig's options plus ``--set`` (:class:`TrainArgs`)."""
    return config_parser(TrainArgs, prog=PROG, description=DESCRIPTION, epilog=EPILOG)


def parse_args(argv: list[str] | None = None) -> RunConfig:
    """argv -> RunConfig; bad values exit 2 with one line (argparse's or RunConfig's)."""
    args = parse_config(TrainArgs, argv, prog=PROG, description=DESCRIPTION, epilog=EPILOG)
    return args.run_config()


def _main(argv: list[str] | None) -> int:
    cfg = parse_args(argv)
    if not cfg.fit_readout:
        # refusals before any data is read
        resolve_device(cfg.device, ddp.dist_env()[2])
        check_out(cfg)
    probe = build_model(cfg)
    labels = [f for f in ("mirror_weight", "patch_weight") if getattr(probe.config, f) > 0]
    if labels and cfg.pose_targets != "ground-truth":
        # without simulator labels these terms would silently never be computed
        raise ValueError(
            f"{' / '.join(labels)} > 0 need --pose-targets ground-truth (the simulator's "
            f"poses and patches); got --pose-targets {cfg.pose_targets}"
        )
    train_ds, val_ds, norm = build_datasets(
        cfg,
        probe.context,
        dataset_horizon(cfg, probe),
        probe.config.uses_branches,
        probe.config.pose_input,
    )
    del probe
    try:
        if cfg.fit_readout:
            run_fit_readout(cfg, train_ds, val_ds)
        else:
            train(cfg, train_ds, val_ds, norm)
    except KeyboardInterrupt:
        print(
            f"\nspots-train: interrupted; continue with the same command and --resume "
            f"({cfg.out / 'last'} holds the last save)",
            file=sys.stderr,
        )
        return 130
    return 0


def main(argv: list[str] | None = None) -> int:
    """The ``spots-train`` entry point: the exit status (0, 2 for bad input, 130 on Ctrl-C)."""
    try:
        return run_cli(lambda: _main(argv), PROG, user_errors=(ValueError,))
    finally:
        ddp.teardown()
