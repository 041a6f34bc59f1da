"""Resumable sharded writing with a synthetic episode source (no simulator needed)."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from worldmodel.data import EpisodeReader
from worldmodel.data.shards import ShardJob, run_sharded

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent


def synthetic(i: int, delay: float = 0.0) -> tuple[dict, dict]:
    """Episode i, a pure function of i (like a seeded simulator episode)."""
    time.sleep(delay)
    rng = np.random.default_rng(1000 + i)
    T = 6
    arrays = {
        "image": rng.integers(0, 256, (T, 64, 64, 3), dtype=np.uint8),
        "tactile": rng.normal(size=(T, 4, 4, 3)).astype(np.float32),
        "joint_pos": rng.normal(size=(T, 7)),
        "ee_pose": rng.normal(size=(T, 7)),
        "action": rng.normal(size=(T, 2)).astype(np.float32),
    }
    return arrays, {"seed": 1000 + i}


def job(out: Path, n: int = 7, shard_size: int = 2) -> ShardJob:
    return ShardJob(
        out,
        n,
        scenario="synthetic",
        split="train",
        seed=3,
        shard_size=shard_size,
        collection={"generator": "synthetic"},
    )


def digests(d: Path) -> dict[str, str]:
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(d.iterdir())
        if p.suffix in (".h5", ".json")
    }


def test_workers_do_not_change_bytes_and_rerun_is_a_no_op(tmp_path):
    s1 = run_sharded(job(tmp_path / "w1"), synthetic, workers=1, progress=False)
    run_sharded(job(tmp_path / "w2"), synthetic, workers=2, progress=False)
    assert (s1.collected, s1.kept, s1.shards) == (7, 0, 4)
    d1, d2 = digests(tmp_path / "w1"), digests(tmp_path / "w2")
    assert d1 == d2 and len(d1) == 5  # 4 shards + manifest, byte for byte
    again = run_sharded(job(tmp_path / "w1"), synthetic, workers=2, progress=False)
    assert (again.collected, again.kept) == (0, 7) and digests(tmp_path / "w1") == d1
    names = []
    for p in sorted((tmp_path / "w1").glob("*.h5")):
        with EpisodeReader(p) as r:
            names += r.names
    assert names == [f"{i:06d}" for i in range(7)]


def test_resume_repairs_partial_state(tmp_path):
    ref = tmp_path / "ref"
    run_sharded(job(ref), synthetic, progress=False)
    out = tmp_path / "out"
    run_sharded(job(out), synthetic, progress=False)
    # a kill can leave: a tmp file, a shard finished but not yet in the manifest, a lost shard
    manifest = json.loads((out / "manifest.json").read_text())
    del manifest["shards"]["train-00001.h5"]
    (out / "manifest.json").write_text(json.dumps(manifest))
    (out / "train-00002.h5").unlink()
    (out / "train-00003.h5.tmp999").write_bytes(b"half written")
    # core.io temporaries of the manifest and of a shard, killed mid-write
    (out / ".manifest.json.k1x2.tmp").write_text("{")
    (out / ".train-00004.h5.q9z8.tmp").write_bytes(b"half written")
    with pytest.warns(UserWarning, match="train-00002.h5: missing or changed"):
        s = run_sharded(job(out), synthetic, progress=False)
    assert (s.collected, s.kept) == (2, 5)
    assert digests(out) == digests(ref)
    assert not list(out.glob("*.tmp*")) and [p.name for p in out.glob(".*")] == [".lock"]
    # a shard changed on disk is collected again, with a warning
    (out / "train-00000.h5").write_bytes(b"garbage")
    with pytest.warns(UserWarning, match="missing or changed"):
        run_sharded(job(out), synthetic, progress=False)
    assert digests(out) == digests(ref)


def test_different_arguments_refuse_to_mix(tmp_path):
    run_sharded(job(tmp_path), synthetic, progress=False)
    with pytest.raises(
        ValueError,
        match=r"holds a different collection \(episodes: on disk 7, "
        r"now 8\)",
    ):
        run_sharded(job(tmp_path, n=8), synthetic, progress=False)
    with pytest.raises(ValueError, match="workers must be a positive integer, got 0"):
        run_sharded(job(tmp_path), synthetic, workers=0)
    with pytest.raises(ValueError, match="episodes must be a positive integer, got 0"):
        job(tmp_path, n=0)


SCRIPT = """
import functools, sys
sys.path.insert(0, {tests!r})
from test_data_shards import job, synthetic
from worldmodel.data.shards import run_sharded
from pathlib import Path
run_sharded(job(Path({out!r}), n=10, shard_size=2), functools.partial(synthetic, delay={delay}),
            workers=2, progress=False)
"""


def test_sigkill_midway_then_rerun_equals_uninterrupted(tmp_path):
    ref = tmp_path / "ref"
    run_sharded(job(ref, n=10), synthetic, workers=1, progress=False)
    out = tmp_path / "out"
    code = SCRIPT.format(tests=str(TESTS), out=str(out), delay=0.1)
    proc = subprocess.Popen(
        [sys.executable, "-c", code], cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}
    )
    deadline = time.time() + 30
    while time.time() < deadline and len(list(out.glob("train-*.h5"))) < 2:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = list(out.glob("train-*.h5"))
    assert 2 <= len(done) < 5, "the kill must land midway"
    time.sleep(0.3)  # workers die with their parent (PR_SET_PDEATHSIG)
    s = run_sharded(job(out, n=10), synthetic, workers=2, progress=False)
    assert s.kept >= 4 and s.collected == 10 - s.kept
    assert digests(out) == digests(ref)


def test_a_folder_being_written_is_locked(tmp_path):
    import fcntl

    tmp_path.mkdir(exist_ok=True)
    with open(tmp_path / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(RuntimeError, match="is being written by another collection"):
            run_sharded(job(tmp_path), synthetic, progress=False)
    assert run_sharded(job(tmp_path), synthetic, progress=False).collected == 7
