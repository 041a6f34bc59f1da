"""Train a world model: ``python -m worldmodel.train`` (console script ``spots-train``).

Examples::

    python -m worldmodel.train --model spots --data data/vi_small --out runs/spots \\
        --preset small --epochs 20 --seed 0
    python -m worldmodel.train --model spots --data data/vi_small --out runs/spots --resume
    torchrun --nproc_per_node 2 -m worldmodel.train --model svg --data ... --out ...

Writes ``OUT/last`` (weights + optimizer / scheduler / RNG / loop state, every epoch and
every ``--save-every`` steps), ``OUT/best`` (best validation MAE), ``OUT/history.json``,
``OUT/history.csv`` and ``OUT/curves.png``.

Determinism: the data order of epoch e is a permutation drawn from ``seed`` and e; the
latent noise comes from torch's global RNG seeded with ``seed``, saved and restored on
``--resume`` together with the position inside the epoch, so a resumed run reproduces the
uninterrupted run's losses. Data parallel: each rank takes a contiguous slice of every
global batch and draws the global batch's noise (``WorldModel.noise_shard``), so with
batch-independent layers an N-process update equals the 1-process update on the global batch.
BatchNorm is per rank on CPU/gloo (as plain DDP); on CUDA it is converted to SyncBatchNorm.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import importlib
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, Sampler

if __package__ in (None, ""):  # `python worldmodel/train.py` from anywhere
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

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


@dataclass
class RunConfig:
    """One training run (the CLI's arguments)."""

    model: str
    out: Path
    data: list[str] = field(default_factory=list)
    preset: str = "small"
    epochs: int | None = None  # None: the preset's
    seed: int = 0
    batch_size: int | None = None  # global batch; None: the preset's
    lr: float | None = None
    patience: int | None = None
    lr_schedule: str = "constant"
    grad_clip: float = 0.0
    bf16: bool = False
    device: str = "auto"
    workers: int = 0
    threads: int | None = None
    resume: bool = False
    save_every: int = 0  # also save OUT/last every N steps (0: per epoch only)
    max_steps: int = 0  # stop (as if interrupted) after N steps in total (0: no limit)
    pose_targets: str = "none"  # none | batch | ground-truth | module:function
    val_fraction: float = 0.1
    data_seed: int = 0
    stride: int = 1
    sync_bn: bool = True
    progress: bool = True
    fit_readout: bool = False  # fit the pose readout of OUT/best instead of training
    overrides: dict[str, Any] = field(default_factory=dict)  # ModelConfig fields

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if self.model not in MODEL_NAMES:
            raise ValueError(f"model={self.model!r}; allowed: {MODEL_NAMES}")
        if self.preset not in PRESETS:
            raise ValueError(f"preset={self.preset!r}; allowed: {PRESETS}")
        if self.device not in ("auto", "cpu") and not self.device.startswith("cuda"):
            raise ValueError(f"device={self.device!r}; allowed: auto, cpu, cuda[:N]")
        for name in ("save_every", "max_steps", "workers", "stride"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)!r}; must be >= 0")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction={self.val_fraction!r}; must be in (0, 1)")
        p = self.pose_targets
        if p not in ("none", "batch", "ground-truth") and ":" not in p:
            raise ValueError(
                f"pose_targets={p!r}; allowed: none, batch, ground-truth or module:function"
            )


class GlobalBatchSampler(Sampler[list[int]]):
    """Global batches of a seeded per-epoch permutation; rank r takes the contiguous slice
    ``[r * B / W, (r + 1) * B / W)`` of each. Drops the last incomplete batch. Starts at
    batch ``start`` (resume inside an epoch)."""

    def __init__(
        self, n: int, global_batch: int, rank: int, world: int, seed: int, epoch: int, start: int
    ) -> None:
        if global_batch % world:
            raise ValueError(f"batch size {global_batch} is not divisible by {world} processes")
        if n < global_batch:
            raise ValueError(f"{n} training windows are fewer than one batch of {global_batch}")
        self.n, self.bg, self.rank, self.world = n, global_batch, rank, world
        self.seed, self.epoch, self.start = seed, epoch, start
        self.local = global_batch // world

    def batches_per_epoch(self) -> int:
        return self.n // self.bg

    def __len__(self) -> int:
        return max(0, self.batches_per_epoch() - self.start)

    def __iter__(self) -> Iterator[list[int]]:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        perm = torch.randperm(self.n, generator=g)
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


def _save_last(out: Path, model: WorldModel, norm: Any, extra: dict, state: dict) -> None:
    ckpt.save(out / "last", model, norm, extra=extra, training_state=state)


def _write_history(out: Path, history: dict[str, Any]) -> None:
    tmp = out / "history.json.tmp"
    tmp.write_text(json.dumps(history, indent=1) + "\n")
    os.replace(tmp, out / "history.json")
    rows = history["epochs"]
    if rows:
        keys = sorted({k for r in rows for k in r})
        tmp = out / "history.csv.tmp"
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(rows)
        os.replace(tmp, out / "history.csv")


def _plot(out: Path, history: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = history["epochs"]
    if not ep:
        return
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
    ax[0].plot([r["epoch"] for r in ep], [r["train_loss"] for r in ep], "o-")
    ax[0].set(xlabel="epoch", ylabel="train loss", title=history["model"])
    for key in ("scene_mae", "tactile_mae"):
        if key in ep[0]:
            ax[1].plot([r["epoch"] for r in ep], [r[key] for r in ep], "o-", label=key)
    ax[1].set(xlabel="epoch", ylabel="validation MAE (prior)")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=110)
    plt.close(fig)


def train(
    cfg: RunConfig, train_ds: Dataset, val_ds: Dataset, normalizer: Any = None
) -> dict[str, Any]:
    """Run (or resume) a training run on ready datasets; returns the summary dict."""
    rank, world, local_rank = _dist_env()
    if cfg.device == "auto":
        device = torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(cfg.device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    tcfg = train_config(
        cfg.model,
        cfg.preset,
        **{
            k: v
            for k, v in (
                ("lr", cfg.lr),
                ("batch_size", cfg.batch_size),
                ("epochs", cfg.epochs),
                ("patience", cfg.patience),
                ("lr_schedule", cfg.lr_schedule),
                ("grad_clip", cfg.grad_clip),
            )
            if v is not None
        },
    )
    torch.manual_seed(cfg.seed)  # same on every rank: same init and the same noise stream
    model = make_model(cfg.model, cfg.preset, **cfg.overrides).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr, betas=tcfg.betas)
    probe = GlobalBatchSampler(len(train_ds), tcfg.batch_size, rank, world, cfg.seed, 0, 0)
    steps_per_epoch = probe.batches_per_epoch()
    if tcfg.lr_schedule == "cosine":
        sched: Any = torch.optim.lr_scheduler.CosineAnnealingLR(
            opt, T_max=max(1, steps_per_epoch * tcfg.epochs)
        )
    else:
        sched = torch.optim.lr_scheduler.ConstantLR(opt, factor=1.0, total_iters=0)
    pose_fn = _pose_target_fn(cfg.pose_targets)
    out = cfg.out
    st: dict[str, Any] = {"epoch": 0, "step": 0, "global_step": 0, "best": math.inf, "bad": 0}
    history: dict[str, Any] = {"model": cfg.model, "epochs": [], "steps": []}
    if cfg.resume and (out / "last").exists():
        ckpt.load_state_dict_into(model, out / "last")
        ts = ckpt.load_training_state(out / "last")
        opt.load_state_dict(ts["optimizer"])
        sched.load_state_dict(ts["scheduler"])
        torch.set_rng_state(ts["rng_cpu"])
        if device.type == "cuda" and ts.get("rng_cuda") is not None:
            torch.cuda.set_rng_state(ts["rng_cuda"], device)
        st = dict(ts["loop"])
        history = json.loads(ts["history"])
        if rank == 0:
            print(f"resumed {out / 'last'} at epoch {st['epoch']} step {st['step']}", flush=True)
    elif cfg.resume and rank == 0:
        print(f"--resume: no {out / 'last'} yet, starting fresh", flush=True)
    out.mkdir(parents=True, exist_ok=True)

    net: torch.nn.Module = model
    if world > 1:
        model.noise_shard = (rank, world)
        if device.type == "cuda" and cfg.sync_bn:
            net = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        uses_pose = cfg.pose_targets != "none" and model.config.pose_readout
        net = torch.nn.parallel.DistributedDataParallel(
            net,
            device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=model.config.scene
            and model.config.pose_readout
            and not uses_pose,
        )
    extra_base = {
        "run": {
            k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(cfg).items()
        },
        "train_config": dataclasses.asdict(tcfg),
        "world_size": world,
        "git_commit": _git_commit(),
        "package_version": __version__,
        "n_train_windows": len(train_ds),
        "n_val_windows": len(val_ds),
        "parameters": count_parameters(model),
    }

    def state_dict() -> dict[str, Any]:
        return {
            "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(),
            "rng_cpu": torch.get_rng_state(),
            "rng_cuda": torch.cuda.get_rng_state(device) if device.type == "cuda" else None,
            "loop": dict(st),
            "history": json.dumps(history),
        }

    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16)
    stopped = "epochs"
    t_start = time.time()
    while st["epoch"] < tcfg.epochs:
        sampler = GlobalBatchSampler(
            len(train_ds), tcfg.batch_size, rank, world, cfg.seed, st["epoch"], st["step"]
        )
        # A private generator: the loader must not draw from the global RNG (it would shift
        # the latent-noise stream between an interrupted and an uninterrupted run).
        loader = DataLoader(
            train_ds,
            batch_sampler=sampler,
            num_workers=cfg.workers,
            generator=torch.Generator(),
            persistent_workers=False,
        )
        bar = None
        if rank == 0 and cfg.progress:
            from tqdm import tqdm

            bar = tqdm(
                total=steps_per_epoch,
                initial=st["step"],
                desc=f"{cfg.model} epoch {st['epoch'] + 1}/{tcfg.epochs}",
                dynamic_ncols=True,
            )
        model.train()
        ep_sum, ep_n, t0, seen = 0.0, 0, time.time(), 0
        for batch in loader:
            pose = pose_fn(batch)
            batch.pop("object_pose", None)
            if pose is not None:
                batch["object_pose"] = pose
            batch = _to_device(batch, device)
            with autocast:
                loss, terms = net(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if tcfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
            opt.step()
            sched.step()
            st["step"] += 1
            st["global_step"] += 1
            history["steps"].append(terms["loss"])
            ep_sum += terms["loss"]
            ep_n += 1
            seen += batch["pose"].shape[0] * world
            if bar is not None:
                rate = seen / max(time.time() - t0, 1e-9)
                bar.set_postfix(
                    {**{k: f"{v:.4f}" for k, v in terms.items()}, "seq/s": f"{rate:.1f}"}
                )
                bar.update(1)
            interrupt = cfg.max_steps and st["global_step"] >= cfg.max_steps
            if rank == 0 and (
                interrupt or (cfg.save_every and st["global_step"] % cfg.save_every == 0)
            ):
                _save_last(out, model, normalizer, {**extra_base, **st}, state_dict())
            if interrupt:
                stopped = "max_steps"
                break
        if bar is not None:
            bar.close()
        if stopped == "max_steps":
            break
        st["epoch"] += 1
        st["step"] = 0
        val = validate(model, val_ds, tcfg.batch_size // world or 1, device, cfg.seed)
        improved = val["val_mae"] < st["best"]
        if improved:
            st["best"], st["bad"] = val["val_mae"], 0
        else:
            st["bad"] += 1
        row = {
            "epoch": st["epoch"],
            "train_loss": ep_sum / max(ep_n, 1),
            **val,
            "lr": opt.param_groups[0]["lr"],
            "time_s": time.time() - t_start,
        }
        history["epochs"].append(row)
        if rank == 0:
            extra = {**extra_base, **st, "val": val}
            if improved:
                ckpt.save(out / "best", model, normalizer, extra=extra)
            _save_last(out, model, normalizer, extra, state_dict())
            _write_history(out, history)
            msg = " ".join(f"{k}={v:.5g}" for k, v in row.items() if isinstance(v, float))
            print(f"epoch {st['epoch']}: {msg}{' (best)' if improved else ''}", flush=True)
        if st["bad"] >= tcfg.patience:
            stopped = "early_stopping"
            break
    summary = {
        "model": cfg.model,
        "preset": cfg.preset,
        "epochs_done": st["epoch"],
        "global_step": st["global_step"],
        "best_val_mae": st["best"],
        "stopped": stopped,
        "out": str(out),
        "parameters": count_parameters(model),
        "history": history,
    }
    if rank == 0:
        _write_history(out, history)
        if stopped != "max_steps":
            _plot(out, history)
            _print_summary(summary)
    return summary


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


def build_datasets(cfg: RunConfig, context: int, horizon: int) -> tuple[Dataset, Dataset, Any]:
    """Train / validation ``PushDataset`` of the run's files (split by trial; normaliser fit
    on the training trials only)."""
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
    )
    train_ds = PushDataset(cfg.data, split="train", **kw)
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


def parse_args(argv: list[str] | None = None) -> RunConfig:
    p = argparse.ArgumentParser(prog="spots-train", description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True, choices=MODEL_NAMES)
    p.add_argument("--data", nargs="+", default=[], help="HDF5 files or directories")
    p.add_argument("--out", required=True, type=Path, help="run directory")
    p.add_argument("--preset", default="small", choices=PRESETS)
    p.add_argument("--epochs", type=int)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=int, help="global batch size (all processes)")
    p.add_argument("--lr", type=float)
    p.add_argument("--patience", type=int, help="early stopping patience (epochs)")
    p.add_argument("--lr-schedule", default="constant", choices=("constant", "cosine"))
    p.add_argument("--grad-clip", type=float, default=0.0)
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast")
    p.add_argument("--device", default="auto", help="auto (CUDA if present), cpu, cuda:N")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--threads", type=int, help="torch intra-op threads")
    p.add_argument("--resume", action="store_true", help="continue OUT/last")
    p.add_argument("--save-every", type=int, default=0, help="also save OUT/last every N steps")
    p.add_argument("--max-steps", type=int, default=0, help="stop after N steps (resumable)")
    p.add_argument(
        "--pose-targets",
        default="none",
        help="object-pose readout targets: none | batch | ground-truth (simulator labels) | "
        "module:function mapping images (B,T,3,64,64) to (B,T,3) x, y, yaw",
    )
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--data-seed", type=int, default=0, help="seed of the trial split")
    p.add_argument("--stride", type=int, default=1, help="window stride")
    p.add_argument("--no-sync-bn", action="store_true", help="CUDA DDP: keep per-rank BN")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--fit-readout",
        action="store_true",
        help="instead of training: fit the pose readout of OUT/best on its frozen latents "
        "(needs --pose-targets) and write it back to OUT/best",
    )
    p.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE", help="ModelConfig override"
    )
    a = p.parse_args(argv)
    return RunConfig(
        model=a.model,
        out=a.out,
        data=a.data,
        preset=a.preset,
        epochs=a.epochs,
        seed=a.seed,
        batch_size=a.batch_size,
        lr=a.lr,
        patience=a.patience,
        lr_schedule=a.lr_schedule,
        grad_clip=a.grad_clip,
        bf16=a.bf16,
        device=a.device,
        workers=a.workers,
        threads=a.threads,
        resume=a.resume,
        save_every=a.save_every,
        max_steps=a.max_steps,
        pose_targets=a.pose_targets,
        val_fraction=a.val_fraction,
        data_seed=a.data_seed,
        stride=a.stride,
        sync_bn=not a.no_sync_bn,
        progress=not a.no_progress,
        overrides=_parse_overrides(a.set),
        fit_readout=a.fit_readout,
    )


def run_fit_readout(cfg: RunConfig, train_ds: Dataset, val_ds: Dataset) -> dict[str, float]:
    """``--fit-readout``: fit OUT/best's readout and save it back (provenance in config.json)."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = torch.device(
        ("cuda" if torch.cuda.is_available() else "cpu") if cfg.device == "auto" else cfg.device
    )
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


def main(argv: list[str] | None = None) -> int:
    try:
        cfg = parse_args(argv)
        probe = make_model(cfg.model, cfg.preset, **cfg.overrides)
        train_ds, val_ds, norm = build_datasets(cfg, probe.context, probe.horizon)
        del probe
        if cfg.fit_readout:
            run_fit_readout(cfg, train_ds, val_ds)
        else:
            train(cfg, train_ds, val_ds, norm)
    except (ValueError, ckpt.CheckpointError) as e:
        print(f"spots-train: error: {e}", file=sys.stderr)
        return 2
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
