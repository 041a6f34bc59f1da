"""Resumable, multi-process writing of a split as fixed shards plus a manifest.

Episodes 0..N-1 of a split are grouped into shards of ``shard_size`` consecutive episodes;
shard s holds episodes [s*shard_size, (s+1)*shard_size) and is written by one worker to a
temporary file that is moved into place (``<split>-<s:05d>.h5``) only when complete. The
main process records finished shards (with their SHA-256) in ``manifest.json``, also
replaced atomically. A rerun after Ctrl-C or kill -9 keeps every complete shard, deletes
temporary leftovers and writes only the missing shards. Because episode i depends only on
i (its seed is derived from the collection seed, the split and i) and shard files hold no
timestamps, the finished directory is byte-identical to an uninterrupted run, whatever the
number of workers.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import ctypes
import fcntl
import json
import multiprocessing as mp
import os
import queue as queue_mod
import signal
import sys
import threading
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from core.io import atomic_path, sha256_file
from worldmodel.data.schema import SCHEMA_VERSION, DataFormatError
from worldmodel.data.storage import MANIFEST_NAME, EpisodeReader, EpisodeWriter

# make_episode(i) -> (arrays, episode attributes); must be picklable for workers > 1.
EpisodeFn = Callable[[int], tuple[Mapping[str, Any], Mapping[str, Any]]]


@dataclass
class ShardJob:
    """What to write: where, how many episodes, and the file attributes of every shard."""

    out_dir: Path
    n_episodes: int
    scenario: str
    split: str
    seed: int
    shard_size: int = 25
    env_config: dict[str, Any] = field(default_factory=dict)
    collection: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.out_dir = Path(self.out_dir)
        if int(self.n_episodes) < 1:
            raise ValueError(f"episodes must be a positive integer, got {self.n_episodes}")
        if int(self.shard_size) < 1:
            raise ValueError(f"shard_size must be a positive integer, got {self.shard_size}")

    @property
    def n_shards(self) -> int:
        return -(-self.n_episodes // self.shard_size)

    def shard_range(self, s: int) -> tuple[int, int]:
        return s * self.shard_size, min((s + 1) * self.shard_size, self.n_episodes)

    def shard_path(self, s: int) -> Path:
        return self.out_dir / f"{self.split}-{s:05d}.h5"

    def identity(self) -> dict[str, Any]:
        """What must match for a rerun to resume this directory (JSON-normalised)."""
        ident = {
            "schema_version": SCHEMA_VERSION,
            "scenario": self.scenario,
            "split": self.split,
            "seed": int(self.seed),
            "episodes": int(self.n_episodes),
            "shard_size": int(self.shard_size),
            "env_config": self.env_config,
            "collection": self.collection,
        }
        return json.loads(json.dumps(ident, sort_keys=True))


@dataclass
class ShardSummary:
    out_dir: Path
    episodes: int
    kept: int
    collected: int
    shards: int
    seconds: float
    bytes_on_disk: int

    @property
    def episodes_per_s(self) -> float:
        return self.collected / self.seconds if self.seconds > 0 else float("nan")


def _write_json_atomic(path: Path, obj: Any) -> None:
    # suffix ".tmp": a leftover of a kill mid-write matches the restart's "*.tmp*" cleanup
    with atomic_path(path, suffix=".tmp") as tmp:
        tmp.write_text(json.dumps(obj, indent=1, sort_keys=True) + "\n")


# --- worker side ---------------------------------------------------------------------

_TICKS: Any = None


def _die_with_parent(parent_pid: int | None) -> None:
    """Make this worker exit when the collecting process dies (kill -9 included).

    Workers started by forkserver are children of the server, not of the collecting
    process, so besides PR_SET_PDEATHSIG (Linux) a daemon thread checks that the collecting
    process is alive every half second.
    """
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if parent_pid is None:
        return

    def watch() -> None:
        while True:
            time.sleep(0.5)
            try:
                os.kill(parent_pid, 0)
            except ProcessLookupError:
                os._exit(1)
            except PermissionError:
                pass

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _worker_init(ticks: Any, parent_pid: int | None = None) -> None:
    global _TICKS
    _TICKS = ticks
    _die_with_parent(parent_pid)


def write_shard(job: ShardJob, s: int, make_episode: EpisodeFn) -> tuple[int, str]:
    """Write shard s completely (tmp file + rename). Returns (s, sha256)."""
    start, stop = job.shard_range(s)
    path = job.shard_path(s)
    with EpisodeWriter(
        path,
        scenario=job.scenario,
        split=job.split,
        seed=job.seed,
        env_config=job.env_config,
        collection=job.collection,
        extra_attrs={"first_episode": start, "last_episode": stop - 1},
    ) as w:
        for i in range(start, stop):
            arrays, attrs = make_episode(i)
            w.write(arrays, index=i, **attrs)
            if _TICKS is not None:
                _TICKS.put(1)
    return s, sha256_file(path)


# --- main side -----------------------------------------------------------------------


def _shard_ok(job: ShardJob, s: int) -> bool:
    """A shard file on disk holds exactly its episode range, readable and schema-valid."""
    start, stop = job.shard_range(s)
    try:
        with EpisodeReader(job.shard_path(s)) as r:
            want = [f"{i:06d}" for i in range(start, stop)]
            return (
                r.names == want
                and r.attrs["split"] == job.split
                and r.attrs["scenario"] == job.scenario
                and int(r.attrs["seed"]) == job.seed
            )
    except DataFormatError:
        return False


def _load_state(job: ShardJob) -> dict[str, Any]:
    """Manifest of a previous run (checked against this job) or a fresh one."""
    path = job.out_dir / MANIFEST_NAME
    ident = job.identity()
    if path.exists():
        try:
            manifest = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DataFormatError(
                path, f"unreadable manifest ({e}); delete the directory or choose another --out"
            ) from None
        old = manifest.get("identity", {})
        if old != ident:
            diff = sorted(k for k in set(old) | set(ident) if old.get(k) != ident.get(k))
            detail = "; ".join(f"{k}: on disk {old.get(k)!r}, now {ident.get(k)!r}" for k in diff)
            raise ValueError(
                f"{job.out_dir} holds a different collection ({detail}); use "
                "another --out or the same arguments to resume"
            )
        return manifest
    stray = sorted(job.out_dir.glob(f"{job.split}-*.h5"))
    if stray:
        raise ValueError(
            f"{job.out_dir} holds shard files but no {MANIFEST_NAME}; refusing "
            "to mix collections (delete them or choose another --out)"
        )
    return {"identity": ident, "shards": {}}


def _reconcile(job: ShardJob, manifest: dict[str, Any]) -> list[int]:
    """Bring the manifest in line with the files; returns the shards still to write."""
    for tmp in job.out_dir.glob("*.tmp*"):  # leftovers of a killed run (we hold the lock)
        tmp.unlink(missing_ok=True)
    shards: dict[str, Any] = manifest["shards"]
    todo = []
    for s in range(job.n_shards):
        path = job.shard_path(s)
        entry = shards.get(path.name)
        if entry is not None and path.exists() and sha256_file(path) == entry["sha256"]:
            continue
        if entry is not None:
            warnings.warn(
                f"{path}: missing or changed since it was written; re-collecting it", stacklevel=3
            )
            shards.pop(path.name)
        if entry is None and path.exists() and _shard_ok(job, s):
            # finished just before a kill, before the manifest was updated
            start, stop = job.shard_range(s)
            shards[path.name] = {"start": start, "stop": stop, "sha256": sha256_file(path)}
            continue
        path.unlink(missing_ok=True)
        todo.append(s)
    return todo


def run_sharded(
    job: ShardJob,
    make_episode: EpisodeFn,
    *,
    workers: int = 1,
    progress: bool = True,
    desc: str | None = None,
) -> ShardSummary:
    """Write (or finish writing) all shards of ``job``; see the module docstring."""
    if int(workers) < 1:
        raise ValueError(f"workers must be a positive integer, got {workers}")
    job.out_dir.mkdir(parents=True, exist_ok=True)
    lock = open(job.out_dir / ".lock", "w")  # held (flock) for the whole run
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.close()
        raise RuntimeError(f"{job.out_dir} is being written by another collection") from None
    t0 = time.perf_counter()
    try:
        manifest = _load_state(job)
        todo = _reconcile(job, manifest)
        manifest_path = job.out_dir / MANIFEST_NAME
        _write_json_atomic(manifest_path, manifest)
        kept = job.n_episodes - sum(job.shard_range(s)[1] - job.shard_range(s)[0] for s in todo)

        def record(s: int, digest: str) -> None:
            start, stop = job.shard_range(s)
            manifest["shards"][job.shard_path(s).name] = {
                "start": start,
                "stop": stop,
                "sha256": digest,
            }
            manifest["shards"] = dict(sorted(manifest["shards"].items()))
            _write_json_atomic(manifest_path, manifest)

        bar = tqdm(
            total=job.n_episodes,
            initial=kept,
            unit="ep",
            disable=not progress,
            desc=desc or f"{job.scenario}/{job.split}",
            dynamic_ncols=True,
            smoothing=0.1,
        )
        try:
            if workers == 1 or len(todo) <= 1:
                global _TICKS
                _TICKS = _LocalTicks(bar)
                try:
                    for s in todo:
                        record(*write_shard(job, s, make_episode))
                finally:
                    _TICKS = None
            else:
                _run_pool(job, make_episode, todo, workers, bar, record)
        finally:
            bar.close()
    finally:
        lock.close()
    size = sum(job.shard_path(s).stat().st_size for s in range(job.n_shards))
    return ShardSummary(
        job.out_dir,
        job.n_episodes,
        kept,
        job.n_episodes - kept,
        job.n_shards,
        time.perf_counter() - t0,
        size,
    )


class _LocalTicks:
    def __init__(self, bar: tqdm):
        self.bar = bar

    def put(self, n: int) -> None:
        self.bar.update(n)


def _run_pool(
    job: ShardJob,
    make_episode: EpisodeFn,
    todo: list[int],
    workers: int,
    bar: tqdm,
    record: Callable[[int, str], None],
) -> None:
    # Not "fork": the parent may hold a GL context or threads (an env made for workers=1,
    # torch), which forked children inherit broken. forkserver forks workers from a clean
    # server process that preloads the episode source's module once.
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        source = getattr(make_episode, "func", make_episode)  # unwrap functools.partial
        module = getattr(source, "__module__", None) or __name__
        main_spec = getattr(sys.modules.get("__main__"), "__spec__", None)
        if main_spec is not None and module == main_spec.name:
            # each child re-runs the `python -m` module as __mp_main__; preloading that module
            # itself would make runpy warn that it is already imported, so preload its package
            module = module.rpartition(".")[0] or __name__
        ctx.set_forkserver_preload([module, __name__])
    else:
        ctx = mp.get_context("spawn")
    ticks = ctx.Queue()
    with cf.ProcessPoolExecutor(
        max_workers=min(workers, len(todo)),
        mp_context=ctx,
        initializer=_worker_init,
        initargs=(ticks, os.getpid()),
    ) as pool:
        pending = {pool.submit(write_shard, job, s, make_episode) for s in todo}
        try:
            while pending:
                done, pending = cf.wait(pending, timeout=0.2, return_when=cf.FIRST_COMPLETED)
                _drain(ticks, bar)
                for fut in done:
                    record(*fut.result())
            _drain(ticks, bar)
        except BaseException:
            for fut in pending:
                fut.cancel()
            raise


def _drain(ticks: Any, bar: tqdm) -> None:
    n = 0
    with contextlib.suppress(queue_mod.Empty):
        while True:
            n += ticks.get_nowait()
    if n:
        bar.update(n)
