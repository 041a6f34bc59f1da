"""Provenance of a benchmark run: the code it ran (``code_version``; ``code_key`` keys the
episode cache) and the machine that timed it (``machine_info``)."""

from __future__ import annotations

import os
import platform
import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import torch

from core.io import sha256_bytes

REPO = Path(__file__).resolve().parents[1]
# What decides the episodes besides the config and the checkpoints (hashed separately).
CODE_PATHS = [
    "core", "envs", "controller", "worldmodel", "benchmarks", "pyproject.toml", "constraints.txt",
]  # fmt: skip


def machine_info() -> dict:
    """Where timings were taken: the CPU's model name (/proc/cpuinfo on Linux, else what
    ``platform`` knows), its logical cores and torch's version. Plan and decision times from
    different CPUs are not comparable (the project's 2-core machines have differed by about
    2.5 times in decision time between days)."""
    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu or platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "torch": torch.__version__,
    }


def _git(repo: Path, *args: str) -> bytes:
    return subprocess.run(
        ["git", *args], cwd=repo, capture_output=True, check=True, timeout=30
    ).stdout


def _uncommitted(repo: Path) -> bytes:
    """The diff of the code paths against HEAD plus their untracked files (names + bytes)."""
    blob = bytearray(_git(repo, "diff", "HEAD", "--", *CODE_PATHS))
    untracked = _git(repo, "ls-files", "--others", "--exclude-standard", "-z", "--", *CODE_PATHS)
    for name in sorted(n for n in untracked.split(b"\0") if n):
        blob += name + b"\0"
        try:
            blob += (repo / name.decode()).read_bytes()
        except OSError:
            continue  # removed meanwhile
    return bytes(blob)


def _package_version() -> str:
    try:
        return f"package:{version('spots-mpc')}"
    except PackageNotFoundError:
        return "package:unknown"


def code_version(repo: Path = REPO) -> str:
    """The code the episodes ran with (provenance): ``git:<commit>`` plus ``+dirty:<sha of the
    changes>`` when tracked or untracked files of the code paths differ from it;
    ``package:<version>`` when git (or the repository) is unavailable."""
    try:
        commit = _git(repo, "rev-parse", "HEAD").decode().strip()
        dirty = _uncommitted(repo)
    except (OSError, subprocess.SubprocessError):
        return _package_version()
    return f"git:{commit}" + (f"+dirty:{sha256_bytes(dirty)[:16]}" if dirty else "")


def code_key(repo: Path = REPO) -> str:
    """What the episode cache keys on: the git object ids of the code paths at HEAD plus the
    uncommitted changes to them. A commit that changes only docs, tests or the README keeps a
    long run's cached episodes (``code_version`` would not); checkpoints and policies are keyed
    by their own hashes. Falls back to the package version without git."""
    try:
        tree = _git(repo, "ls-tree", "HEAD", "--", *CODE_PATHS)
        dirty = _uncommitted(repo)
    except (OSError, subprocess.SubprocessError):
        return _package_version()
    digest = sha256_bytes(tree + b"\0" + dirty)[:16]
    return f"code:{digest}"
