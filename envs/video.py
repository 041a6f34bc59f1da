"""Write episode frames to a GIF or MP4 file."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import imageio.v2 as imageio
import numpy as np

from core.io import atomic_path

SUFFIXES = (".gif", ".mp4")


def write_video(frames: Sequence[np.ndarray] | np.ndarray, path: str | os.PathLike, fps: int = 10):
    """Save ``frames`` (T of (H, W, 3) uint8) to ``path``; the suffix picks the format.

    ``.gif`` is written with Pillow; ``.mp4`` needs the ``imageio-ffmpeg`` package. The file is
    written to a temporary name beside it and moved into place (``core.io.atomic_path``),
    so a crash never leaves half a file. Returns the path.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise ValueError(f"video path must end in one of {SUFFIXES}, got {str(path)!r}")
    if not (isinstance(fps, (int, float)) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    arr = [np.asarray(f) for f in frames]
    if not arr:
        raise ValueError("frames is empty: nothing to write")
    shape = arr[0].shape
    for i, f in enumerate(arr):
        if f.dtype != np.uint8 or f.ndim != 3 or f.shape[2] != 3 or f.shape != shape:
            raise ValueError(
                f"frame {i} must be a (H, W, 3) uint8 array like frame 0 {shape}, "
                f"got {f.shape} {f.dtype}"
            )
    if suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401 - optional: only .mp4 needs it
        except ImportError as exc:
            raise RuntimeError(
                "writing .mp4 needs the imageio-ffmpeg package (pip install imageio-ffmpeg); "
                "use a .gif path otherwise"
            ) from exc
    with atomic_path(path) as tmp:
        if suffix == ".gif":
            # Pillow's GIF writer takes the frame duration in milliseconds.
            imageio.mimsave(tmp, arr, format="GIF", duration=1000.0 / fps, loop=0)
        else:
            imageio.mimsave(tmp, arr, format="FFMPEG", fps=fps, macro_block_size=1)
    return path
