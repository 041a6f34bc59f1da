"""Data-parallel training (``torchrun``): the rank helpers, the process group's setup and
teardown, and the model's wrapping.

Each rank takes a contiguous slice of every global batch (:mod:`worldmodel.training.sampler`)
and draws the whole global batch's latent noise (``WorldModel.noise_shard``), so with
batch-independent layers an N-process update equals the 1-process update on the global batch.
BatchNorm is per rank on CPU/gloo (as plain DDP); on CUDA it is converted to SyncBatchNorm.
"""

from __future__ import annotations

import os

import torch
import torch.distributed as dist

from worldmodel.models import WorldModel


def dist_env() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment; (0, 1, 0) without it."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


def init_process_group(device: torch.device, world: int) -> None:
    """Join the process group of a ``world`` > 1 run (NCCL on CUDA, gloo on CPU), once."""
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")


def teardown() -> None:
    """Leave the process group, if this process joined one."""
    if dist.is_initialized():
        dist.destroy_process_group()


def wrap(
    model: WorldModel,
    device: torch.device,
    rank: int,
    world: int,
    sync_bn: bool,
    uses_pose: bool,
) -> torch.nn.Module:
    """What the training step calls: ``model`` itself in one process; else DDP around it
    (SyncBatchNorm on CUDA with ``sync_bn``), with ``model.noise_shard`` set to this rank's
    share. ``uses_pose``: the batches carry pose targets, so the readout head gets gradients
    (otherwise DDP must be told that its parameters may go unused)."""
    if world <= 1:
        return model
    model.noise_shard = (rank, world)
    net: torch.nn.Module = model
    if device.type == "cuda" and sync_bn:
        net = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    c = model.config
    return torch.nn.parallel.DistributedDataParallel(
        net,
        device_ids=[device.index] if device.type == "cuda" else None,
        find_unused_parameters=((c.scene and c.pose_readout) or c.delta_readout) and not uses_pose,
    )
