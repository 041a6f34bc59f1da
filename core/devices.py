"""Torch device names from the command line, checked before any work is done."""

from __future__ import annotations

import re

import torch

from core.cli import UsageError

DEVICE_PATTERN = r"auto|cpu|cuda(:\d+)?"


def resolve_device(spec: str, local_rank: int = 0) -> torch.device:
    """``auto`` -> this process's GPU (``cuda:local_rank``) if CUDA is available, else the
    CPU. A named CUDA device is checked here, so a CPU-only torch fails with one line
    (``UsageError``) instead of an AssertionError deep inside ``.to()``."""
    if not re.fullmatch(DEVICE_PATTERN, spec):
        raise UsageError(f"--device {spec!r}; allowed: auto, cpu, cuda, cuda:N")
    if spec == "auto":
        return torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    device = torch.device(spec)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            why = "built without CUDA" if torch.version.cuda is None else "finds no GPU"
            raise UsageError(
                f"--device {spec}: CUDA is not available (torch {torch.__version__} {why}); "
                "use --device cpu or auto"
            )
        n = torch.cuda.device_count()
        if device.index is not None and device.index >= n:
            raise UsageError(f"--device {spec}: this machine has {n} CUDA device(s), 0..{n - 1}")
    return device
