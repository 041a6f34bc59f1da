"""The data layer and the shared helpers import without torch (collection and real-robot
imports run on machines without it)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

CODE = """
import sys
import numpy as np
import worldmodel.data, core.io, core.cli
from worldmodel.data import EpisodeReader, EpisodeWriter

path = sys.argv[1]
T = 4
ep = {
    "image": np.full((T, 64, 64, 3), 7, np.uint8),
    "tactile": np.zeros((T, 4, 4, 3), np.float32),
    "joint_pos": np.zeros((T, 7)),
    "ee_pose": np.arange(T * 7, dtype=np.float64).reshape(T, 7),
    "action": np.zeros((T, 2), np.float32),
    "object_pose": np.zeros((T, 1, 3)),
    "contact": np.zeros(T, bool),
    "slip": np.zeros(T, bool),
}
with EpisodeWriter(path, scenario="s", split="train", seed=0) as w:
    w.write(ep, index=0, friction_patch="none", objects=["box"])
with EpisodeReader(path) as r:
    a = r.read(r.names[0])
assert list(r.lengths) == [T], r.lengths
assert float(a["ee_pose"][3, 6]) == 27.0 and int(a["image"][0, 0, 0, 0]) == 7
core.io.sha256_file(path)
heavy = sorted(m for m in ("torch", "mujoco", "gymnasium", "envs") if m in sys.modules)
print("loaded:", heavy)
"""


def test_data_io_cli_import_and_read_hdf5_without_torch(tmp_path):
    res = subprocess.run(
        [sys.executable, "-c", CODE, str(tmp_path / "small.h5")],
        cwd=Path(__file__).resolve().parents[1],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "loaded: []"
