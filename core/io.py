"""File helpers shared by every package: atomic writes and checksums.

Torch-free and MuJoCo-free, so the data layer, the environment's collector, training and the
benchmarks all write through the same code. An atomic write goes to a temporary sibling in the
same directory, is flushed and fsynced, then ``os.replace``-d over the target: a crash leaves
either the old file or the new one, never half of one.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import os
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any

__all__ = [
    "atomic_path",
    "atomic_write",
    "check_writable",
    "check_writable_dir",
    "sha256_bytes",
    "sha256_file",
    "write_csv",
    "write_json",
    "write_text",
]


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``.

    For writers that want a file name (matplotlib's ``savefig``, h5py, imageio). The suffix
    defaults to the target's, so writers that pick a format from the extension still do. On
    an exception the temporary file is removed and ``path`` is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=path.suffix if suffix is None else suffix, dir=path.parent
    )
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_write(
    path: str | Path, mode: str = "w", newline: str | None = None, encoding: str | None = None
) -> Iterator[IO[Any]]:
    """``with atomic_write(p) as f: f.write(...)``: an open file that replaces ``p`` on close."""
    if mode not in ("w", "wb"):
        raise ValueError(f"mode={mode!r}; allowed: 'w', 'wb'")
    if mode == "w" and encoding is None:
        encoding = "utf-8"
    with atomic_path(path) as tmp, open(tmp, mode, newline=newline, encoding=encoding) as f:
        yield f
        f.flush()


def write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_write(path) as f:
        f.write(text)


def write_json(path: str | Path, obj: Any, indent: int | None = 1) -> None:
    """Write ``obj`` as JSON (newline-terminated) atomically."""
    write_text(path, json.dumps(obj, indent=indent) + "\n")


def write_csv(
    path: str | Path, rows: Iterable[Mapping[str, Any]], fieldnames: list[str] | None = None
) -> None:
    """Write dict rows as CSV atomically; the columns default to the union of the keys in
    first-seen order."""
    rows = list(rows)
    if fieldnames is None:
        fieldnames = list(dict.fromkeys(k for r in rows for k in r))
    with atomic_write(path, newline="") as f:
        w = csv.DictWriter(f, fieldnames=fieldnames)
        w.writeheader()
        w.writerows(rows)


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of a byte string."""
    return hashlib.sha256(data).hexdigest()


def check_writable(path: str | Path, what: str = "output") -> Path:
    """Check, before any work is done, that a file can be created at ``path``.

    Creates the parent directories and a probe file beside the target, then removes the
    probe; an existing target is not touched. Raises ``ValueError`` naming the path and the
    reason (so a CLI can turn it into one line and exit 2).
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} {path}: is a directory, expected a file path")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.probe.", dir=path.parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ValueError(f"{what} {path}: cannot write there ({e.strerror or e})") from None
    return path


def check_writable_dir(path: str | Path, what: str = "output directory") -> Path:
    """Like :func:`check_writable` for a directory that will receive files."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{what} {path}: exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".probe.", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ValueError(f"{what} {path}: cannot write there ({e.strerror or e})") from None
    return path
