"""The run's checkpoints and the rules of its run folder.

``OUT/last`` holds the weights with the optimiser, schedule, RNG and loop state (saved every
epoch and every ``--save-every`` steps), ``OUT/best`` the best validation MAE's weights; both
are written atomically by :func:`worldmodel.checkpoint.save`. A non-empty ``OUT`` is refused
unless ``--resume`` (continue ``OUT/last``) or ``--overwrite`` (remove the previous run's
``RUN_OUTPUTS``): :func:`check_out`, :func:`prepare_out`. A resume is refused when the data or
the settings differ from the saved run's fingerprint (:func:`check_resumable`; the fields that
may change are ``RESUME_MAY_CHANGE``). :class:`Run` is the state a resume restores.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import Dataset

from core.cli import UsageError
from core.io import sha256_file
from worldmodel import checkpoint as ckpt
from worldmodel.models import WorldModel
from worldmodel.training.config import RESUME_MAY_CHANGE, RunConfig

# What a run folder holds (``--overwrite`` removes exactly these).
RUN_OUTPUTS = ("best", "last", "history.json", "history.csv", "curves.png")


def check_out(cfg: RunConfig) -> bool:
    """Check what OUT holds against --resume / --overwrite, changing nothing; True when the
    run resumes OUT/last.

    Refuses (``UsageError``) a non-empty OUT without --resume or --overwrite (nothing of a
    finished run is replaced by accident) and --resume into a non-empty OUT without
    ``last/``.
    """
    out = cfg.out
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a directory")
    held = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    shown = ", ".join(held[:6]) + (", ..." if len(held) > 6 else "")
    if cfg.resume:
        if (out / "last").is_dir():
            return True
        if held:
            raise UsageError(
                f"--resume: {out} has no last/ checkpoint to resume from but is not empty "
                f"({shown}); choose another --out, or replace it with --overwrite"
            )
    elif held and not cfg.overwrite:
        raise UsageError(
            f"--out {out} is not empty ({shown}); pass --resume to continue the run there, "
            "--overwrite to replace it, or choose another --out"
        )
    return False


def prepare_out(cfg: RunConfig, rank: int = 0) -> bool:
    """:func:`check_out`, then on rank 0: the notice of a fresh --resume, or --overwrite's
    removal of the previous run's outputs (``RUN_OUTPUTS`` only, nothing else in OUT)."""
    resuming = check_out(cfg)
    if rank != 0 or resuming:
        return resuming
    out = cfg.out
    if cfg.resume:
        print(f"--resume: {out} is empty or missing, starting fresh", flush=True)
    elif cfg.overwrite and out.is_dir() and any(out.iterdir()):
        removed = [name for name in RUN_OUTPUTS if (out / name).exists()]
        for name in removed:
            path = out / name
            shutil.rmtree(path) if path.is_dir() else path.unlink()
        print(f"--overwrite: removed {', '.join(removed) or 'nothing'} from {out}", flush=True)
    return False


def _jsonable(x: Any) -> Any:
    """Tuples -> lists etc.: the form a value has after a round trip through config.json."""
    return json.loads(json.dumps(x))


def data_fingerprint(cfg: RunConfig, train_ds: Dataset, val_ds: Dataset) -> dict[str, Any]:
    """What the run's windows are made of: the data files (name, size, sha256; not the
    path, so the data may move), the window shape and the split. For other datasets (e.g.
    ``SyntheticPushDataset``) their class and public scalar settings."""
    fp: dict[str, Any] = {"dataset": type(train_ds).__name__}
    files = getattr(train_ds, "files", None)
    if files is not None:
        fp["files"] = [
            {"name": Path(f).name, "bytes": Path(f).stat().st_size, "sha256": sha256_file(f)}
            for f in files
        ]
    else:
        fp["settings"] = {
            k: v
            for k, v in sorted(vars(train_ds).items())
            if not k.startswith("_") and isinstance(v, (bool, int, float, str))
        }
    fp.update(
        context=getattr(train_ds, "context", None),
        horizon=getattr(train_ds, "horizon", None),
        stride=getattr(train_ds, "stride", cfg.stride),
        val_fraction=getattr(train_ds, "val_fraction", cfg.val_fraction),
        data_seed=getattr(train_ds, "seed", cfg.data_seed),
        ground_truth=getattr(train_ds, "ground_truth", cfg.pose_targets == "ground-truth"),
        train_windows=len(train_ds),
        val_windows=len(val_ds),
    )
    return _jsonable(fp)


def settings_fingerprint(cfg: RunConfig, tcfg: Any) -> dict[str, Any]:
    """The settings a resumed run must share with the saved one: every RunConfig field not
    in ``RESUME_MAY_CHANGE`` plus the resolved optimiser settings (preset defaults filled
    in; epochs and patience may be extended)."""
    run = {
        f.name: getattr(cfg, f.name)
        for f in dataclasses.fields(cfg)
        if f.name not in RESUME_MAY_CHANGE
        # data-level fields are in the data fingerprint, optimiser ones resolved below
        and f.name not in ("val_fraction", "data_seed", "stride")
        and f.name not in ("lr", "batch_size", "lr_schedule", "grad_clip")
    }
    opt = {k: v for k, v in dataclasses.asdict(tcfg).items() if k not in ("epochs", "patience")}
    return _jsonable({**run, **opt})


def _describe(key: str, value: Any) -> str:
    if key == "files" and isinstance(value, list):
        return "[" + ", ".join(f"{f['name']} ({f['bytes']} B, sha256 {f['sha256'][:12]})"
                               for f in value) + "]"  # fmt: skip
    return repr(value)


def check_resumable(path: Path, saved: dict[str, Any] | None, now: dict[str, Any]) -> None:
    """Refuse to resume ``path`` when its fingerprint differs from this run's; the message
    names every differing field with both values."""
    if saved is None:
        print(f"--resume: {path} predates run fingerprints; not checked", flush=True)
        return
    diffs = []
    for part in ("data", "settings"):
        a, b = saved.get(part, {}), now[part]
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key):
                diffs.append(
                    f"{key}: saved {_describe(key, a.get(key))}, now {_describe(key, b.get(key))}"
                )
    if diffs:
        raise UsageError(
            f"--resume: {path} was trained on other data or settings ({'; '.join(diffs)}); "
            "rerun with the saved values, choose another --out, or replace the run with "
            "--overwrite"
        )


def fresh_state() -> dict[str, Any]:
    """The loop counters of a run that has not taken a step."""
    return {"epoch": 0, "step": 0, "global_step": 0, "best": math.inf, "bad": 0,
            "ep_loss_sum": 0.0, "ep_steps": 0}  # fmt: skip


@dataclass
class Run:
    """A run in progress: what setup built and the epoch functions advance."""

    cfg: RunConfig
    tcfg: Any
    rank: int
    world: int
    device: torch.device
    model: WorldModel
    net: torch.nn.Module
    opt: torch.optim.Optimizer
    sched: Any
    pose_fn: Callable[[dict[str, torch.Tensor]], torch.Tensor | None]
    train_ds: Dataset
    val_ds: Dataset
    normalizer: Any
    steps_per_epoch: int
    extra_base: dict[str, Any]
    # loop counters; ep_loss_sum / ep_steps are the running sums of the current epoch, saved
    # with them so a resumed epoch's train_loss averages all of its steps
    st: dict[str, Any]
    history: dict[str, Any]
    t_start: float

    def state_dict(self) -> dict[str, Any]:
        """Everything besides the weights that an exact resume needs."""
        cuda = self.device.type == "cuda"
        return {
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
            "rng_cpu": torch.get_rng_state(),
            "rng_cuda": torch.cuda.get_rng_state(self.device) if cuda else None,
            "loop": dict(self.st),
            "history": json.dumps(self.history),
        }

    def save_last(self, extra: dict[str, Any] | None = None) -> None:
        """OUT/last: the weights with this state (:func:`resume` continues from it)."""
        extra = {**self.extra_base, **self.st, **(extra or {})}
        ckpt.save(self.cfg.out / "last", self.model, self.normalizer, extra, self.state_dict())

    def save_best(self, val: dict[str, float]) -> None:
        """OUT/best: the weights of the best validation MAE so far (``val``: its MAEs)."""
        extra = {**self.extra_base, **self.st, "val": val}
        ckpt.save(self.cfg.out / "best", self.model, self.normalizer, extra=extra)


def resume(run: Run) -> None:
    """Load OUT/last (weights, optimiser, schedule, RNG, loop counters, history) into
    ``run`` after checking that it was trained on the same data with the same settings."""
    last = run.cfg.out / "last"
    meta = ckpt.read_meta(last)
    check_resumable(last, meta.get("extra", {}).get("fingerprint"), run.extra_base["fingerprint"])
    ckpt.load_state_dict_into(run.model, last)
    ts = ckpt.load_training_state(last)
    run.opt.load_state_dict(ts["optimizer"])
    run.sched.load_state_dict(ts["scheduler"])
    torch.set_rng_state(ts["rng_cpu"])
    if run.device.type == "cuda" and ts.get("rng_cuda") is not None:
        torch.cuda.set_rng_state(ts["rng_cuda"], run.device)
    run.st = {**fresh_state(), **ts["loop"]}
    run.history = json.loads(ts["history"])
    if run.rank == 0:
        print(f"resumed {last} at epoch {run.st['epoch']} step {run.st['step']}", flush=True)
