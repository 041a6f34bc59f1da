"""The training loop: :func:`setup` builds a :class:`~worldmodel.training.resume.Run` (device,
process group, model, optimiser, schedule, provenance), :func:`train_epoch` takes its steps,
:func:`end_epoch` validates, saves and decides on early stopping, :func:`finish` writes the
history, the curves and the summary; :func:`train` is the whole run.

Determinism: the data order of epoch e is a permutation drawn from ``seed`` and e; the latent
noise comes from torch's global RNG seeded with ``seed``, saved and restored on ``--resume``
together with the position inside the epoch, so a resumed run reproduces the uninterrupted
run's losses. Validation draws from its own seeded generator, never from that stream.
"""

from __future__ import annotations

import dataclasses
import subprocess
import time
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from core.devices import resolve_device
from core.io import write_csv, write_json
from worldmodel import __version__
from worldmodel.models import WorldModel, count_parameters, train_config
from worldmodel.plots import plot_training_curves
from worldmodel.training import ddp
from worldmodel.training.config import RunConfig, build_model
from worldmodel.training.datasets import pose_target_fn, to_device
from worldmodel.training.resume import (
    Run,
    data_fingerprint,
    fresh_state,
    prepare_out,
    resume,
    settings_fingerprint,
)
from worldmodel.training.sampler import GlobalBatchSampler


def git_commit() -> str | None:
    """The commit of this checkout (None outside git): provenance of the checkpoints."""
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
            batch = to_device(batch, device)
            b = batch["pose"].shape[0]
            for k, v in model.evaluate_batch(batch, generator=gen).items():
                sums[k] = sums.get(k, 0.0) + v * b
            n += b
    model.train()
    res = {k: v / max(n, 1) for k, v in sums.items()}
    res["val_mae"] = res["scene_mae"] if "scene_mae" in res else res["tactile_mae"]
    return res


def write_history(out: Path, history: dict[str, Any]) -> None:
    """OUT/history.json (epochs and steps) and OUT/history.csv (one row per epoch)."""
    write_json(out / "history.json", history)
    rows = history["epochs"]
    if rows:
        write_csv(out / "history.csv", rows, fieldnames=sorted({k for r in rows for k in r}))


def setup(cfg: RunConfig, train_ds: Dataset, val_ds: Dataset, normalizer: Any = None) -> Run:
    """Device, process group, model, optimiser, schedule and provenance of a fresh run."""
    rank, world, local_rank = ddp.dist_env()
    device = resolve_device(cfg.device, local_rank)
    ddp.init_process_group(device, world)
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
    uses_pose = cfg.pose_targets != "none" and model.config.pose_readout
    net = ddp.wrap(model, device, rank, world, cfg.sync_bn, uses_pose)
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
        "git_commit": git_commit(),
        "package_version": __version__,
        "n_train_windows": len(train_ds),
        "n_val_windows": len(val_ds),
        "parameters": count_parameters(model),
    }
    return Run(cfg=cfg, tcfg=tcfg, rank=rank, world=world, device=device, model=model,
               net=net, opt=opt, sched=sched, pose_fn=pose_target_fn(cfg.pose_targets),
               train_ds=train_ds, val_ds=val_ds, normalizer=normalizer,
               steps_per_epoch=steps_per_epoch, extra_base=extra_base, st=fresh_state(),
               history={"model": cfg.model, "epochs": [], "steps": []},
               t_start=time.time())  # fmt: skip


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
            batch = to_device(batch, run.device)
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
            run.save_best(val)
        run.save_last({"val": val})
        write_history(run.cfg.out, run.history)
        msg = " ".join(f"{k}={v:.5g}" for k, v in row.items() if isinstance(v, float))
        print(f"epoch {st['epoch']}: {msg}{' (best)' if improved else ''}", flush=True)
    return st["bad"] >= run.tcfg.patience


def print_summary(summary: dict[str, Any]) -> None:
    """How the run ended and its epochs as a Markdown table."""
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
        write_history(run.cfg.out, run.history)
        if stopped != "max_steps":
            plot_training_curves(run.history, run.cfg.out / "curves.png")
            print_summary(summary)
    return summary


def train(
    cfg: RunConfig, train_ds: Dataset, val_ds: Dataset, normalizer: Any = None
) -> dict[str, Any]:
    """Run (or resume) a training run on ready datasets; returns the summary dict.

    Refuses a non-empty ``cfg.out`` unless resuming or overwriting (:func:`prepare_out`)
    and a resume on other data or settings (:func:`check_resumable`)."""
    rank, _, _ = ddp.dist_env()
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
