"""A tiny synthetic pushing dataset in ``PushDataset``'s item format (no simulator, no files).

For tests, smoke runs and benchmarks: a point pusher moves in a straight line across a
64x64 table image; a square object is pushed along once touched (with a per-trial "friction"
that sets how much of the pusher's motion it takes up and how hard the pad is pressed, which
the image does not show - the visually-identical setting in miniature). Taxels respond to
the contact force. Items::

    image (T, 3, 64, 64) float [0, 1], tactile (T, 48) in [-1, 1], pose (T, 7) in [0, 1],
    object_pose (T, 3) x, y, yaw in table units, episode, start (int64)

Deterministic: item ``i`` depends only on ``(seed, i)``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from worldmodel.data import EpisodeWriter


class SyntheticPushDataset(Dataset):
    def __init__(self, n_trials: int = 16, length: int = 7, window: int = 7, seed: int = 0):
        if n_trials < 1 or length < window or window < 2:
            raise ValueError(
                f"need n_trials >= 1 and length >= window >= 2; got {n_trials}, {length}, {window}"
            )
        self.n_trials, self.length, self.window, self.seed = n_trials, length, window, seed
        self.per_trial = length - window + 1
        self._cache: dict[int, dict[str, np.ndarray]] = {}

    def __len__(self) -> int:
        return self.n_trials * self.per_trial

    def trial(self, e: int) -> dict[str, np.ndarray]:
        if e in self._cache:
            return self._cache[e]
        rng = np.random.default_rng([self.seed, e])
        T = self.length
        ee = np.array([rng.uniform(0.2, 0.4), rng.uniform(0.3, 0.7)])
        vel = np.array([rng.uniform(0.04, 0.07), rng.uniform(-0.02, 0.02)])
        obj = ee + np.array([rng.uniform(0.08, 0.2), rng.uniform(-0.03, 0.03)])
        yaw = rng.uniform(-0.5, 0.5)
        friction = rng.uniform(0.0, 0.6)
        half = 0.06
        ees, objs, force = [], [], []
        for _ in range(T):
            ees.append(ee.copy())
            objs.append([obj[0], obj[1], yaw])
            gap = obj[0] - half - ee[0]
            f = 0.0
            if gap < 0.02:  # in contact: the object takes up the motion (minus slip)
                obj = obj + vel * (1.0 - 0.5 * friction)
                yaw += 0.3 * friction * np.sign(obj[1] - ee[1] + 1e-9) * vel[0]
                f = 0.5 + friction
            ee = ee + vel
            force.append(f)
        ees, objs, force = np.array(ees), np.array(objs), np.array(force)
        # images: grey table, red object square, blue pusher dot
        yy, xx = np.mgrid[0:64, 0:64] / 63.0
        img = np.full((T, 3, 64, 64), 0.5, np.float32)
        for t in range(T):
            c, s = np.cos(objs[t, 2]), np.sin(objs[t, 2])
            dx, dy = xx - objs[t, 0], yy - objs[t, 1]
            u, v = c * dx + s * dy, -s * dx + c * dy
            m = (np.abs(u) < half) & (np.abs(v) < half)
            img[t, 0][m], img[t, 1][m], img[t, 2][m] = 0.8, 0.2, 0.2
            p = (xx - ees[t, 0]) ** 2 + (yy - ees[t, 1]) ** 2 < 0.03**2
            img[t, 0][p], img[t, 1][p], img[t, 2][p] = 0.1, 0.2, 0.9
        pattern = np.tile(np.array([1.0, 0.3 * np.sign(vel[1]), 0.2]), 16)
        pattern = pattern * np.repeat(np.linspace(0.6, 1.0, 16), 3)
        tactile = np.clip(force[:, None] * pattern[None] / 1.1, -1.0, 1.0)
        pose = np.zeros((T, 7))
        pose[:, 0:2] = ees
        pose[:, 2] = 0.5
        pose[:, 3] = 1.0
        out = {
            "image": img,
            "tactile": tactile.astype(np.float32),
            "pose": np.clip(pose, 0, 1).astype(np.float32),
            "object_pose": objs.astype(np.float32),
        }
        self._cache[e] = out
        return out

    def __getitem__(self, idx: int) -> dict[str, torch.Tensor]:
        if not 0 <= idx < len(self):
            raise IndexError(f"window {idx} out of range for {len(self)} windows")
        e, start = divmod(int(idx), self.per_trial)
        tr = self.trial(e)
        sl = slice(start, start + self.window)
        item = {k: torch.from_numpy(v[sl].copy()) for k, v in tr.items()}
        item["episode"] = torch.tensor(e, dtype=torch.int64)
        item["start"] = torch.tensor(start, dtype=torch.int64)
        return item


def write_synthetic_h5(path, n_trials: int = 8, length: int = 20, seed: int = 0):
    """Write synthetic trials as a real dataset file (``worldmodel.data`` HDF5 schema), so
    ``python -m worldmodel.train --data PATH`` can be smoke-tested without a simulator."""
    ds = SyntheticPushDataset(n_trials, length, length, seed)
    with EpisodeWriter(path, scenario="synthetic", split="train", seed=seed) as w:
        for e in range(n_trials):
            tr = ds.trial(e)
            T = length
            pose = np.zeros((T, 7))
            pose[:, :3] = tr["pose"][:, :3]
            pose[:, 3] = 1.0
            w.write(
                {
                    "image": (tr["image"].transpose(0, 2, 3, 1) * 255).round().astype(np.uint8),
                    "tactile": (tr["tactile"].reshape(T, 4, 4, 3) * 2.0).astype(np.float32),
                    "joint_pos": np.zeros((T, 7)),
                    "ee_pose": pose,
                    "action": np.zeros((T, 2), np.float32),
                    "object_pose": tr["object_pose"][:, None, :].astype(np.float64),
                    "contact": tr["tactile"][:, 0] > 0,
                    "slip": np.zeros(T, bool),
                },
                index=e,
            )
    return path
