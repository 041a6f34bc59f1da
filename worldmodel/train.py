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

Determinism: the data order of epoch e is a permutation drawn from ``seed`` and e; the
latent noise comes from torch's global RNG seeded with ``seed``, saved and restored on
``--resume`` together with the position inside the epoch, so a resumed run reproduces the
uninterrupted run's losses. Data parallel: each rank takes a contiguous slice of every
global batch and draws the global batch's noise (``WorldModel.noise_shard``), so with
batch-independent layers an N-process update equals the 1-process update on the global batch.
BatchNorm is per rank on CPU/gloo (as plain DDP); on CUDA it is converted to SyncBatchNorm.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, Sampler

from core.cli import (
    ArgumentParser,
    UsageError,
    add_options,
    config_from_namespace,
    option,
    run_cli,
)
from core.devices import DEVICE_PATTERN, resolve_device
from core.io import sha256_file, write_csv, write_json
from worldmodel import __version__
from worldmodel import checkpoint as ckpt
from worldmodel.models import (
    MODEL_NAMES,
    PRESETS,
    WorldModel,
    count_parameters,
    make_model,
    train_config,
)

# What a run folder holds (``--overwrite`` removes exactly these).
RUN_OUTPUTS = ("best", "last", "history.json", "history.csv", "curves.png")
# RunConfig fields that may differ between a run and its ``--resume``: where and how fast
# it runs, how often it saves, and how long it goes on. Every other field must match.
RESUME_MAY_CHANGE = (
    "out",
    "data",  # the paths may move; the files' content is checked by the data fingerprint
    "device",
    "workers",
    "threads",
    "progress",
    "save_every",
    "max_steps",
    "epochs",
    "patience",
    "resume",
    "overwrite",
    "fit_readout",
)


@dataclass
class RunConfig:
    """One training run: the CLI's options, each declared once (type, default, help)."""

    model: str = option(help="model to train", choices=MODEL_NAMES)
    out: Path = option(help="run directory (OUT/best, OUT/last, OUT/history.json)")
    data: list[str] = option(
        default_factory=list, help="HDF5 dataset files or directories", metavar="PATH"
    )
    preset: str = option("small", help="model and optimiser size preset", choices=PRESETS)
    epochs: int | None = option(None, help="epochs (default: the preset's)")
    seed: int = option(0, help="seed of the initialisation, data order and latent noise")
    batch_size: int | None = option(
        None, help="global batch size over all processes (default: the preset's)"
    )
    lr: float | None = option(None, help="Adam learning rate (default: the preset's)")
    patience: int | None = option(
        None, help="early stopping patience in epochs (default: the preset's)"
    )
    lr_schedule: Literal["constant", "cosine"] = option(
        "constant", help="learning-rate schedule over the run's steps"
    )
    grad_clip: float = option(0.0, help="clip the gradient norm to this value (0: off)")
    bf16: bool = option(False, help="bfloat16 autocast")
    device: str = option("auto", help="auto (CUDA if present), cpu, cuda or cuda:N")
    workers: int = option(0, help="DataLoader worker processes")
    threads: int | None = option(None, help="torch intra-op threads (default: torch's)")
    resume: bool = option(False, help="continue the run in OUT from OUT/last")
    overwrite: bool = option(
        False, help="replace the run already in OUT (removes its best/, last/, history)"
    )
    save_every: int = option(0, help="also save OUT/last every N steps (0: per epoch only)")
    max_steps: int = option(
        0, help="stop (as if interrupted, resumable) after N steps in total (0: no limit)"
    )
    pose_targets: str = option(
        "none",
        help="object-pose readout targets: none | batch | ground-truth (simulator labels) | "
        "module:function mapping images (B,T,3,64,64) to (B,T,3) x, y, yaw",
    )
    val_fraction: float = option(0.1, help="fraction of the trials held out for validation")
    data_seed: int = option(0, help="seed of the train/validation split of the trials")
    stride: int = option(1, help="frames between the starts of consecutive windows")
    sync_bn: bool = option(True, help="CUDA data parallel: SyncBatchNorm across processes")
    progress: bool = option(True, help="progress bar")
    fit_readout: bool = option(
        False,
        help="instead of training: fit the pose readout of OUT/best on its frozen latents "
        "(needs --pose-targets) and write it back to OUT/best",
    )
    objective: Literal["paper", "control"] = option(
        "paper",
        help="paper: the paper's losses on windows of context + horizon; control: whole "
        "trials, filter to a random step, then an open-loop rollout of the model's overshoot "
        "steps (--set overshoot=N), losses on scene, taxels and the object's pose change",
    )
    window: int = option(
        0,
        help="objective control: frames per trial used, from its start (0: context + "
        "overshoot + 8)",
    )
    tactile_scaling: Literal["peak", "signed_log"] = option(
        "peak", help="taxel scaling of the normaliser (signed_log: robust to hard contacts)"
    )
    overrides: dict[str, Any] = option(
        default_factory=dict, help="ModelConfig field overrides (--set FIELD=VALUE)", cli=False
    )

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        self.data = list(self.data)
        if self.model not in MODEL_NAMES:
            raise ValueError(f"model={self.model!r}; allowed: {MODEL_NAMES}")
        if self.preset not in PRESETS:
            raise ValueError(f"preset={self.preset!r}; allowed: {PRESETS}")
        if not re.fullmatch(DEVICE_PATTERN, self.device):
            raise ValueError(f"device={self.device!r}; allowed: auto, cpu, cuda, cuda:N")
        for name in ("save_every", "max_steps", "workers", "stride", "window"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)!r}; must be >= 0")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction={self.val_fraction!r}; must be in (0, 1)")
        p = self.pose_targets
        if p not in ("none", "batch", "ground-truth") and ":" not in p:
            raise ValueError(
                f"pose_targets={p!r}; allowed: none, batch, ground-truth or module:function"
            )
        if self.objective != "control" and self.window:
            raise ValueError(f"window={self.window!r} is for --objective control only")
        if "objective" in self.overrides and self.overrides["objective"] != self.objective:
            raise ValueError(
                f"--set objective={self.overrides['objective']!r} contradicts "
                f"--objective {self.objective}; use --objective"
            )
        if self.resume and self.overwrite:
            raise ValueError(
                "--resume continues the run in OUT, --overwrite replaces it: give one of them"
            )


def pair_units(groups: np.ndarray) -> list[list[int]]:
    """Item indices in units of two: the two members of each mirrored-pair group
    (``groups (n,)`` int, -1 none; a group of other than two members counts as singles), then
    the singles two by two in index order, an odd one out last and alone."""
    groups = np.asarray(groups)
    members: dict[int, list[int]] = {}
    for i, g in enumerate(groups.tolist()):
        if g >= 0:
            members.setdefault(g, []).append(i)
    pairs = sorted(m for m in members.values() if len(m) == 2)
    paired = {i for m in pairs for i in m}
    singles = [i for i in range(len(groups)) if i not in paired]
    return pairs + [singles[k : k + 2] for k in range(0, len(singles), 2)]


class GlobalBatchSampler(Sampler[list[int]]):
    """Global batches of a seeded per-epoch permutation; rank r takes the contiguous slice
    ``[r * B / W, (r + 1) * B / W)`` of each. Drops the last incomplete batch. Starts at
    batch ``start`` (resume inside an epoch).

    With ``groups (n,)`` (each item's mirrored-pair group, -1 none) the permutation is over
    ``pair_units``, so both members of a pair land in the same rank's batch (the mirror
    loss compares them); needs an even per-rank batch."""

    def __init__(
        self,
        n: int,
        global_batch: int,
        rank: int,
        world: int,
        seed: int,
        epoch: int,
        start: int,
        groups: np.ndarray | None = None,
    ) -> None:
        if global_batch % world:
            raise ValueError(f"batch size {global_batch} is not divisible by {world} processes")
        if n < global_batch:
            raise ValueError(f"{n} training windows are fewer than one batch of {global_batch}")
        self.n, self.bg, self.rank, self.world = n, global_batch, rank, world
        self.seed, self.epoch, self.start = seed, epoch, start
        self.local = global_batch // world
        self.units = None
        if groups is not None:
            if len(groups) != n:
                raise ValueError(f"groups has {len(groups)} entries for {n} items")
            if self.local % 2:
                raise ValueError(
                    f"pairing mirrored trials needs an even batch per process; got "
                    f"{self.local} (batch size {global_batch} over {world} processes)"
                )
            self.units = pair_units(groups)

    def batches_per_epoch(self) -> int:
        return self.n // self.bg

    def __len__(self) -> int:
        return max(0, self.batches_per_epoch() - self.start)

    def __iter__(self) -> Iterator[list[int]]:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        if self.units is None:
            perm = torch.randperm(self.n, generator=g)
        else:  # whole units; an odd one out stays last, so no unit straddles a batch
            full = [u for u in self.units if len(u) == 2]
            odd = [u for u in self.units if len(u) != 2]
            order = torch.randperm(len(full), generator=g).tolist()
            perm = torch.tensor([i for k in order for i in full[k]] + [i for u in odd for i in u])
        for b in range(self.start, self.batches_per_epoch()):
            idx = perm[b * self.bg : (b + 1) * self.bg]
            yield idx[self.rank * self.local : (self.rank + 1) * self.local].tolist()


def _dist_env() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


def _pose_target_fn(spec: str) -> Callable[[dict[str, torch.Tensor]], torch.Tensor | None]:
    """How a batch gets its ``object_pose (B, T, 3)`` readout target (x, y, yaw of the
    target object), or None to train without one."""
    if spec == "none":
        return lambda batch: None
    if spec == "batch":  # the dataset already gives (B, T, 3|4)
        return lambda batch: batch.get("object_pose")
    if spec == "ground-truth":  # simulator labels: PushDataset(ground_truth=True) target_pose

        def gt(batch: dict[str, torch.Tensor]) -> torch.Tensor:
            if "target_pose" in batch:
                return batch["target_pose"]
            if "object_pose" in batch and batch["object_pose"].dim() == 4:
                return batch["object_pose"][:, :, 0]  # (B, T, n, 3): the target is object 0
            raise ValueError("pose_targets='ground-truth' but the batch has no target_pose")

        return gt
    mod, _, fn = spec.partition(":")
    try:
        f = getattr(importlib.import_module(mod), fn)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"pose_targets={spec!r}: cannot import ({e})") from None
    # user function: images (B, T, 3, 64, 64) float [0, 1] -> (B, T, 3) x, y, yaw
    return lambda batch: torch.as_tensor(f(batch["image"]), dtype=torch.float32)


def _git_commit() -> str | None:
    try:
        r = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() or None


def _to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {
        k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()
    }


def validate(
    model: WorldModel, dataset: Dataset, batch_size: int, device: torch.device, seed: int
) -> dict[str, float]:
    """Test-time (learned prior) MAEs over a dataset, averaged per window. Uses its own
    seeded generator, so it never touches the training RNG stream."""
    model.eval()
    gen = torch.Generator(device=device).manual_seed(seed)
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False)
    sums: dict[str, float] = {}
    n = 0
    with torch.no_grad():
        for batch in loader:
            batch = _to_device(batch, device)
            b = batch["pose"].shape[0]
            for k, v in model.evaluate_batch(batch, generator=gen).items():
                sums[k] = sums.get(k, 0.0) + v * b
            n += b
    model.train()
    res = {k: v / max(n, 1) for k, v in sums.items()}
    res["val_mae"] = res["scene_mae"] if "scene_mae" in res else res["tactile_mae"]
    return res


def _write_history(out: Path, history: dict[str, Any]) -> None:
    write_json(out / "history.json", history)
    rows = history["epochs"]
    if rows:
        write_csv(out / "history.csv", rows, fieldnames=sorted({k for r in rows for k in r}))


# --- setup: device, run folder, fingerprint ------------------------------------------------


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
        extra = {**self.extra_base, **self.st, **(extra or {})}
        ckpt.save(self.cfg.out / "last", self.model, self.normalizer, extra, self.state_dict())


def _fresh_state() -> dict[str, Any]:
    return {"epoch": 0, "step": 0, "global_step": 0, "best": math.inf, "bad": 0,
            "ep_loss_sum": 0.0, "ep_steps": 0}  # fmt: skip


def setup(cfg: RunConfig, train_ds: Dataset, val_ds: Dataset, normalizer: Any = None) -> Run:
    """Device, process group, model, optimiser, schedule and provenance of a fresh run."""
    rank, world, local_rank = _dist_env()
    device = resolve_device(cfg.device, local_rank)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    given = (("lr", cfg.lr), ("batch_size", cfg.batch_size), ("epochs", cfg.epochs),
             ("patience", cfg.patience), ("lr_schedule", cfg.lr_schedule),
             ("grad_clip", cfg.grad_clip))  # fmt: skip
    tcfg = train_config(cfg.model, cfg.preset, **{k: v for k, v in given if v is not None})
    torch.manual_seed(cfg.seed)  # same on every rank: same init and the same noise stream
    model = build_model(cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr, betas=tcfg.betas)
    groups = train_ds.item_groups() if model.config.mirror_weight > 0 else None
    probe = GlobalBatchSampler(
        len(train_ds), tcfg.batch_size, rank, world, cfg.seed, 0, 0, groups=groups
    )
    steps_per_epoch = probe.batches_per_epoch()
    if tcfg.lr_schedule == "cosine":
        sched: Any = torch.optim.lr_scheduler.CosineAnnealingLR(
            opt, T_max=max(1, steps_per_epoch * tcfg.epochs)
        )
    else:
        sched = torch.optim.lr_scheduler.ConstantLR(opt, factor=1.0, total_iters=0)
    net: torch.nn.Module = model
    if world > 1:
        model.noise_shard = (rank, world)
        if device.type == "cuda" and cfg.sync_bn:
            net = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        uses_pose = cfg.pose_targets != "none" and model.config.pose_readout
        net = torch.nn.parallel.DistributedDataParallel(
            net,
            device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=(
                (model.config.scene and model.config.pose_readout) or model.config.delta_readout
            )
            and not uses_pose,
        )
    extra_base = {
        "run": {
            k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(cfg).items()
        },
        "train_config": dataclasses.asdict(tcfg),
        "fingerprint": {
            "data": data_fingerprint(cfg, train_ds, val_ds),
            "settings": settings_fingerprint(cfg, tcfg),
        },
        "world_size": world,
        "git_commit": _git_commit(),
        "package_version": __version__,
        "n_train_windows": len(train_ds),
        "n_val_windows": len(val_ds),
        "parameters": count_parameters(model),
    }
    return Run(cfg=cfg, tcfg=tcfg, rank=rank, world=world, device=device, model=model,
               net=net, opt=opt, sched=sched, pose_fn=_pose_target_fn(cfg.pose_targets),
               train_ds=train_ds, val_ds=val_ds, normalizer=normalizer,
               steps_per_epoch=steps_per_epoch, extra_base=extra_base, st=_fresh_state(),
               history={"model": cfg.model, "epochs": [], "steps": []},
               t_start=time.time())  # fmt: skip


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
    run.st = {**_fresh_state(), **ts["loop"]}
    run.history = json.loads(ts["history"])
    if run.rank == 0:
        print(f"resumed {last} at epoch {run.st['epoch']} step {run.st['step']}", flush=True)


# --- the loop -------------------------------------------------------------------------------


def train_epoch(run: Run) -> bool:
    """The remaining steps of the current epoch; True when stopped by --max-steps (OUT/last
    saved at that step)."""
    cfg, st, tcfg = run.cfg, run.st, run.tcfg
    groups = run.train_ds.item_groups() if run.model.config.mirror_weight > 0 else None
    sampler = GlobalBatchSampler(
        len(run.train_ds), tcfg.batch_size, run.rank, run.world, cfg.seed, st["epoch"],
        st["step"], groups=groups,
    )  # fmt: skip
    # A private generator: the loader must not draw from the global RNG (it would shift
    # the latent-noise stream between an interrupted and an uninterrupted run).
    loader = DataLoader(
        run.train_ds,
        batch_sampler=sampler,
        num_workers=cfg.workers,
        generator=torch.Generator(),
        persistent_workers=False,
    )
    bar = None
    if run.rank == 0 and cfg.progress:
        from tqdm import tqdm

        bar = tqdm(
            total=run.steps_per_epoch,
            initial=st["step"],
            desc=f"{cfg.model} epoch {st['epoch'] + 1}/{tcfg.epochs}",
            dynamic_ncols=True,
        )
    autocast = torch.autocast(run.device.type, dtype=torch.bfloat16, enabled=cfg.bf16)
    run.model.train()
    t0, seen = time.time(), 0
    try:
        for batch in loader:
            pose = run.pose_fn(batch)
            batch.pop("object_pose", None)
            if pose is not None:
                batch["object_pose"] = pose
            batch = _to_device(batch, run.device)
            with autocast:
                loss, terms = run.net(batch)
            run.opt.zero_grad(set_to_none=True)
            loss.backward()
            if tcfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(run.model.parameters(), tcfg.grad_clip)
            run.opt.step()
            run.sched.step()
            st["step"] += 1
            st["global_step"] += 1
            st["ep_loss_sum"] += terms["loss"]
            st["ep_steps"] += 1
            run.history["steps"].append(terms["loss"])
            run.history.setdefault("step_terms", []).append(terms)
            seen += batch["pose"].shape[0] * run.world
            if bar is not None:
                rate = seen / max(time.time() - t0, 1e-9)
                bar.set_postfix(
                    {**{k: f"{v:.4f}" for k, v in terms.items()}, "seq/s": f"{rate:.1f}"}
                )
                bar.update(1)
            interrupt = bool(cfg.max_steps) and st["global_step"] >= cfg.max_steps
            periodic = cfg.save_every and st["global_step"] % cfg.save_every == 0
            if run.rank == 0 and (interrupt or periodic):
                run.save_last()
            if interrupt:
                return True
    finally:
        if bar is not None:
            bar.close()
    return False


def end_epoch(run: Run) -> bool:
    """Validate, record the epoch, save OUT/best (if better) and OUT/last; True when early
    stopping ends the run."""
    st = run.st
    st["epoch"] += 1
    st["step"] = 0
    bs = run.tcfg.batch_size // run.world or 1
    val = validate(run.model, run.val_ds, bs, run.device, run.cfg.seed)
    improved = val["val_mae"] < st["best"]
    if improved:
        st["best"], st["bad"] = val["val_mae"], 0
    else:
        st["bad"] += 1
    row = {
        "epoch": st["epoch"],
        "train_loss": st["ep_loss_sum"] / max(st["ep_steps"], 1),
        **val,
        "lr": run.opt.param_groups[0]["lr"],
        "time_s": time.time() - run.t_start,
    }
    st["ep_loss_sum"], st["ep_steps"] = 0.0, 0
    run.history["epochs"].append(row)
    if run.rank == 0:
        if improved:
            extra = {**run.extra_base, **st, "val": val}
            ckpt.save(run.cfg.out / "best", run.model, run.normalizer, extra=extra)
        run.save_last({"val": val})
        _write_history(run.cfg.out, run.history)
        msg = " ".join(f"{k}={v:.5g}" for k, v in row.items() if isinstance(v, float))
        print(f"epoch {st['epoch']}: {msg}{' (best)' if improved else ''}", flush=True)
    return st["bad"] >= run.tcfg.patience


def finish(run: Run, stopped: str) -> dict[str, Any]:
    """Write the history (and the curves of a finished run); the run's summary dict."""
    st = run.st
    summary = {
        "model": run.cfg.model,
        "preset": run.cfg.preset,
        "epochs_done": st["epoch"],
        "global_step": st["global_step"],
        "best_val_mae": st["best"],
        "stopped": stopped,
        "out": str(run.cfg.out),
        "parameters": count_parameters(run.model),
        "history": run.history,
    }
    if run.rank == 0:
        _write_history(run.cfg.out, run.history)
        if stopped != "max_steps":
            from worldmodel.plots import plot_training_curves

            plot_training_curves(run.history, run.cfg.out / "curves.png")
            _print_summary(summary)
    return summary


def train(
    cfg: RunConfig, train_ds: Dataset, val_ds: Dataset, normalizer: Any = None
) -> dict[str, Any]:
    """Run (or resume) a training run on ready datasets; returns the summary dict.

    Refuses a non-empty ``cfg.out`` unless resuming or overwriting (:func:`prepare_out`)
    and a resume on other data or settings (:func:`check_resumable`)."""
    rank, _, _ = _dist_env()
    resuming = prepare_out(cfg, rank)
    run = setup(cfg, train_ds, val_ds, normalizer)
    if resuming:
        resume(run)
    cfg.out.mkdir(parents=True, exist_ok=True)
    stopped = "epochs"
    while run.st["epoch"] < run.tcfg.epochs:
        if train_epoch(run):
            stopped = "max_steps"
            break
        if end_epoch(run):
            stopped = "early_stopping"
            break
    return finish(run, stopped)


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
            batch = _to_device(batch, device)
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


def _print_summary(summary: dict[str, Any]) -> None:
    rows = summary["history"]["epochs"]
    keys = [
        k
        for k in ("epoch", "train_loss", "scene_mae", "tactile_mae", "time_s")
        if rows and k in rows[0]
    ]
    print(
        f"\n{summary['model']} ({summary['preset']}): stopped by {summary['stopped']}, "
        f"best val MAE {summary['best_val_mae']:.5f}, checkpoints in {summary['out']}"
    )
    if rows:
        print("| " + " | ".join(keys) + " |")
        print("|" + "---|" * len(keys))
        for r in rows:
            print(
                "| "
                + " | ".join(f"{r[k]:.5g}" if isinstance(r[k], float) else str(r[k]) for k in keys)
                + " |"
            )


def build_model(cfg: RunConfig) -> WorldModel:
    """The run's model: its preset, ``--objective`` and ``--set`` overrides."""
    return make_model(cfg.model, cfg.preset, **{"objective": cfg.objective, **cfg.overrides})


def dataset_horizon(cfg: RunConfig, model: WorldModel) -> int:
    """Frames after the context per training window: the model's horizon (paper) or the
    rest of ``--window`` (control; default context + overshoot + 8)."""
    c = model.config
    if cfg.objective == "paper":
        return c.horizon
    window = cfg.window or c.context + c.overshoot + 8
    if window < c.context + c.overshoot:
        raise ValueError(
            f"--window {window} is shorter than context + overshoot = {c.context + c.overshoot}"
        )
    return window - c.context


def build_datasets(
    cfg: RunConfig,
    context: int,
    horizon: int,
    branches: bool = False,
    pose_input: str = "measured",
) -> tuple[Dataset, Dataset, Any]:
    """Train / validation ``PushDataset`` of the run's files (split by trial; normaliser fit
    on the training trials only); ``branches``: items carry the counterfactual branches
    (models with ``branch_weight`` / ``branch_contrast``); ``pose_input``: the model's
    ``ModelConfig.pose_input`` (measured or commanded fingertip poses)."""
    from worldmodel.data import PushDataset

    if not cfg.data:
        raise ValueError("--data: give at least one dataset file or directory")
    gt = cfg.pose_targets == "ground-truth"
    kw = dict(
        context=context,
        horizon=horizon,
        stride=cfg.stride,
        val_fraction=cfg.val_fraction,
        seed=cfg.data_seed,
        ground_truth=gt,
        whole_trials=cfg.objective == "control",
        branches=branches,
        pose_input=pose_input,
    )
    if branches and not gt:
        raise ValueError(
            "branch losses (branch_weight / branch_contrast) need --pose-targets ground-truth"
        )
    train_ds = PushDataset(cfg.data, split="train", tactile_scaling=cfg.tactile_scaling, **kw)
    val_ds = PushDataset(cfg.data, split="val", normalizer=train_ds.normalizer, **kw)
    return train_ds, val_ds, train_ds.normalizer


def _parse_overrides(items: list[str]) -> dict[str, Any]:
    res = {}
    for it in items:
        key, sep, val = it.partition("=")
        if not sep:
            raise ValueError(f"--set {it!r}: expected FIELD=VALUE")
        try:
            res[key] = json.loads(val)
        except json.JSONDecodeError:
            res[key] = val
    return res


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
    """The ``spots-train`` parser: RunConfig's options plus ``--set``."""
    import argparse

    p = ArgumentParser(
        prog="spots-train",
        description=__doc__.split("\n")[0],
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_options(p, RunConfig)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="ModelConfig field override, VALUE as JSON (e.g. --set g_dim=64); repeatable",
    )
    return p


def parse_args(argv: list[str] | None = None) -> RunConfig:
    """argv -> RunConfig; bad values exit 2 with one line (argparse's or RunConfig's)."""
    p = build_parser()
    ns = p.parse_args(argv)
    try:
        return config_from_namespace(RunConfig, ns, overrides=_parse_overrides(ns.set))
    except (ValueError, TypeError) as e:
        p.error(str(e))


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
        model, train_ds, val_ds, _pose_target_fn(cfg.pose_targets), device=device, seed=cfg.seed
    )
    extra = {**meta.get("extra", {}), "readout_fit": {**stats, "pose_targets": cfg.pose_targets}}
    ckpt.save(cfg.out / "best", model, norm, extra=extra)
    print(
        f"fitted the pose readout of {cfg.out / 'best'} on {stats['rows']} latents: validation "
        f"MSE {stats['val_pose_mse_before']:.4f} -> {stats['val_pose_mse_after']:.4f}"
    )
    return stats


def _main(argv: list[str] | None) -> int:
    cfg = parse_args(argv)
    if not cfg.fit_readout:
        # refusals before any data is read
        resolve_device(cfg.device, _dist_env()[2])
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
    try:
        return run_cli(lambda: _main(argv), "spots-train", user_errors=(ValueError,))
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


if __name__ == "__main__":
    sys.exit(main())
