"""PushDataset: training windows over episode files, split by trial, read lazily."""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from core.patches import PATCH_CELLS
from worldmodel.data.commanded import (
    POSE_INPUTS,
    CommandLimits,
    commanded_branch_poses,
    commanded_poses,
    limits_from_env_config,
)
from worldmodel.data.normalize import Normalizer
from worldmodel.data.schema import EPISODES_GROUP, DataFormatError, json_attr
from worldmodel.data.storage import EpisodeReader, find_files, read_arrays

SPLITS = ("train", "val", "all")
SMALL_CACHE_TRIALS = 2048
GROUND_TRUTH = ("object_pose", "contact", "slip")
BRANCH_KEYS = ("branch_start", "branch_ee_pose", "branch_object_pose", "branch_tactile")


@dataclass(frozen=True)
class Trial:
    """One episode of one file: ``key`` is unique across files (scenario/split/name, plus
    ``@`` and the camera occlusion of a collection made with one, :func:`occlusion_tag`);
    ``base`` is the key without that tag: the clean and occluded copies of one push share it
    and are split together. ``group`` names its mirrored-pair group across files
    (scenario/split/number, tagged like the key), "" for none (trials of one group are the
    same push under mirrored patches); ``patch`` is the trial's hidden friction patch, ""
    when the file does not record one."""

    file: int
    name: str
    length: int
    key: str
    group: str = ""
    patch: str = ""  # the hidden friction patch (simulated data), "" when not recorded
    base: str = ""  # key without the occlusion tag ("": the key itself)

    @property
    def unit(self) -> str:
        """What the train / validation split assigns: the push, whatever the camera saw."""
        return self.base or self.key


def occlusion_tag(env_config: dict[str, Any]) -> str:
    """The camera occlusion a collection was made with, from its ``env_config`` (the env's
    ``occlusion*`` constructor arguments, e.g. ``occlusion=after_contact,occlusion_steps=10``);
    "" without one, so the keys of unoccluded collections stay what they were."""
    kwargs = env_config.get("kwargs") if isinstance(env_config, dict) else None
    if not isinstance(kwargs, dict) or kwargs.get("occlusion", "none") == "none":
        return ""
    return ",".join(f"{k}={kwargs[k]}" for k in sorted(kwargs) if k.startswith("occlusion"))


def index_trials(paths: str | Path | Iterable[str | Path]) -> tuple[list[Path], list[Trial]]:
    """Open and validate every file (metadata only) and list its trials."""
    files = find_files(paths)
    trials: list[Trial] = []
    seen: dict[str, Path] = {}
    for fi, path in enumerate(files):
        with EpisodeReader(path) as r:
            where = f"{r.attrs['scenario']}/{r.attrs['split']}"
            tag = occlusion_tag(r.attrs.get("env_config", {}))
            suffix = f"@{tag}" if tag else ""
            for name, length in zip(r.names, r.lengths, strict=True):
                key = f"{where}/{name}{suffix}"
                if key in seen:
                    raise DataFormatError(
                        path, f"trial {key!r} also in {seen[key]}; a trial must appear once", name
                    )
                seen[key] = path
                g = int(r.episode_attr(name, "group", -1))
                group = f"{where}/{g}{suffix}" if g >= 0 else ""
                patch = str(r.episode_attr(name, "friction_patch", ""))
                base = f"{where}/{name}" if tag else ""
                trials.append(Trial(fi, name, length, key, group, patch, base))
    return files, trials


def split_trials(trials: list[Trial], split: str, val_fraction: float, seed: int) -> list[Trial]:
    """Seeded split by trial: a trial's windows are all in train or all in val.

    The permutation is over the trials' units (``Trial.unit``: the key, without the
    occlusion tag, so a push's clean and occluded copies go to the same side) sorted by
    name, so it does not depend on the order the paths were given in; round(val_fraction *
    n) of the n units (at least one when n >= 2 and val_fraction > 0) go to val. Without
    occluded collections the units are the keys, one per trial.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    if split == "all":
        return list(trials)
    units = sorted({t.unit for t in trials})
    n_val = round(val_fraction * len(units))
    if val_fraction > 0 and len(units) >= 2:
        n_val = max(n_val, 1)
    perm = np.random.default_rng(seed).permutation(len(units))
    val_units = {units[i] for i in perm[:n_val].tolist()}
    chosen = [t for t in trials if (t.unit in val_units) == (split == "val")]
    return sorted(chosen, key=lambda t: (t.file, t.name))


def patch_cell(patch: str) -> np.ndarray:
    """(2,) float32: the friction patch's grid cell (object x, y in {-1, 0, 1},
    ``core.patches.PATCH_CELLS``), (0, 0) for "none"; NaN for a patch not recorded ("") or
    not in the catalog (imported data), which the patch loss leaves out."""
    if patch:
        if patch in PATCH_CELLS:
            return np.asarray(PATCH_CELLS[patch] or (0, 0), np.float32)
    return np.full(2, np.nan, np.float32)


class PushDataset(Dataset):
    """Windows of ``context + horizon`` consecutive frames from pushing trials.

    Items (T = context + horizon)::

        image          (T, 3, 64, 64) float32 in [0, 1]
        tactile        (T, 48) float32, normalised (first-frame baseline removed, scaled)
        pose           (T, 7) float32, normalised ee_pose (``pose_input="measured"``) or the
                       commanded fingertip path (``"commanded"``, ``worldmodel.data.commanded``)
        action         (T, 2) float32, raw action taken after each frame
        raw_tactile    (T, 4, 4, 3) float32, sensor units
        tactile_baseline (4, 4, 3) float32, the trial's first (no-contact) reading
        raw_pose       (T, 7) float32
        occluded       (T,) bool, the frame's view of the object was hidden (camera occlusion;
                       all False for files without the mask)
        episode, start int64 (trial number in this dataset, first frame of the window)
        group          int64, the trial's mirrored-pair group (``trial_groups``), -1: none
        + target_pose (T, 3) (x, y, yaw of the target, object 0), contact (T,) bool,
          slip (T,) bool, patch_cell (2,) float32 (the hidden patch's grid cell,
          ``patch_cell``) when ground_truth=True (simulated data)

    Files are opened lazily in each process (keyed by pid), so the dataset works in
    DataLoader workers and never holds more than the requested frames in memory.
    ``whole_trials=True`` (training for control): one window per trial, its first
    ``context + horizon`` frames (the filter starts where the trial starts; ``stride`` is
    unused; trials shorter than the window are left out).
    ``branches=True`` (whole trials of collections made with ``--branches``): items also hold
    the counterfactual branches (M points, N branches, H steps; ``envs.collect.BranchProtocol``)::

        branch_start       (M,) int64, the frame each branch point starts from
        branch_pose        (M, N, H, 7) float32, normalised fingertip poses (measured or
                           commanded, as ``pose``)
        branch_tactile     (M, N, H, 48) float32, normalised taxels (the trial's baseline)
        branch_object_pose (M, N, H, 3) float32, the target's x, y, yaw
    ``tactile_scaling``: the taxel scaling of a normaliser fitted here ("peak" or
    "signed_log", see :mod:`worldmodel.data.normalize`); a given normaliser keeps its own.
    With ``normalizer=None`` a normaliser is fitted on the *training* trials of the same
    files (same seed and val_fraction), whatever ``split`` is; ``split="all"`` (evaluation
    on a held-out set) requires an explicit normaliser so no test statistics leak in.
    ``pose_input="commanded"``: ``pose`` and ``branch_pose`` are the commanded fingertip path
    rebuilt from the first measured pose and the actions (simulated collections only; the
    normaliser's pose statistics stay those of the measured poses); ``raw_pose`` stays
    measured.
    """

    def __init__(
        self,
        paths: str | Path | Iterable[str | Path],
        context: int = 2,
        horizon: int = 5,
        stride: int = 1,
        split: str = "train",
        val_fraction: float = 0.1,
        normalizer: Normalizer | None = None,
        seed: int = 0,
        ground_truth: bool = False,
        whole_trials: bool = False,
        tactile_scaling: str = "peak",
        branches: bool = False,
        pose_input: str = "measured",
    ):
        for name, v, lo in (
            ("context", context, 1),
            ("horizon", horizon, 0),
            ("stride", stride, 1),
        ):
            if not isinstance(v, int | np.integer) or v < lo:
                raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
        self.context, self.horizon, self.stride = int(context), int(horizon), int(stride)
        self.window = self.context + self.horizon
        self.split, self.val_fraction, self.seed = split, float(val_fraction), int(seed)
        self.ground_truth = bool(ground_truth)
        self.whole_trials = bool(whole_trials)
        self.branches = bool(branches)
        if pose_input not in POSE_INPUTS:
            raise ValueError(f"pose_input={pose_input!r}; allowed are {', '.join(POSE_INPUTS)}")
        self.pose_input = pose_input
        if self.branches and not (self.whole_trials and self.ground_truth):
            raise ValueError(
                "branches=True needs whole_trials=True and ground_truth=True (branch targets "
                f"are simulator poses of whole trials); got whole_trials={whole_trials}, "
                f"ground_truth={ground_truth}"
            )
        self._handles: dict[int, dict[int, h5py.File]] = {}
        self._small_cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self.files, all_trials = index_trials(paths)
        self.trials = split_trials(all_trials, split, self.val_fraction, self.seed)
        if self.ground_truth:
            self._check_ground_truth()
        self._check_windows(all_trials)
        self.branch_config = self._check_branches() if self.branches else None
        self._command_limits = self._read_command_limits() if pose_input == "commanded" else []
        if normalizer is None:
            if split == "all":
                raise ValueError(
                    "split='all' needs the normalizer fitted on the training "
                    "data (pass normalizer=...); fitting here would leak test "
                    "statistics"
                )
            train = split_trials(all_trials, "train", self.val_fraction, self.seed)
            normalizer = Normalizer.fit(
                self._iter_arrays(train, ("tactile", "ee_pose")), tactile_scaling=tactile_scaling
            )
            self.close()  # workers open their own handles
        self.normalizer = normalizer
        if self.whole_trials:
            counts = [int(t.length >= self.window) for t in self.trials]
        else:
            counts = [max(0, (t.length - self.window) // self.stride + 1) for t in self.trials]
        self._cum = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._groups = self.trial_groups()
        self._patch_cells = [patch_cell(t.patch) for t in self.trials] if ground_truth else []

    def _check_windows(self, all_trials: list[Trial]) -> None:
        """Refuse a split that would give no window at all (instead of an empty dataset)."""
        where = f"{len(self.files)} file(s)"
        if not self.trials:
            raise ValueError(
                f"split {self.split!r} is empty: {len(all_trials)} trial(s) in {where}, "
                f"val_fraction={self.val_fraction} (seed {self.seed}); give more trials or "
                "another val_fraction"
            )
        longest = max(t.length for t in self.trials)
        if longest < self.window:
            raise ValueError(
                f"split {self.split!r} has no window: context+horizon = {self.context}+"
                f"{self.horizon} = {self.window} frames, but the longest of its "
                f"{len(self.trials)} trial(s) ({where}) has {longest} frames"
            )

    def _check_ground_truth(self) -> None:
        by_file: dict[int, list[Trial]] = {}
        for t in self.trials:
            by_file.setdefault(t.file, []).append(t)
        for fi, trials in by_file.items():
            with h5py.File(self.files[fi], "r") as f:
                for t in trials:
                    absent = [k for k in GROUND_TRUTH if k not in f[EPISODES_GROUP][t.name]]
                    if absent:
                        raise DataFormatError(
                            self.files[fi],
                            f"ground_truth=True but {absent} "
                            "are absent (real-robot data has no ground "
                            "truth)",
                            t.name,
                        )

    def _check_branches(self) -> dict:
        """Every file must hold branches of one configuration (one batch shape)."""
        configs = {}
        for path in self.files:
            with h5py.File(path, "r") as f:
                conf = (json_attr(f.attrs.get("collection", "{}")) or {}).get("branches")
            if not conf or not conf.get("n"):
                raise DataFormatError(
                    path,
                    "branches=True but the file holds no branches (collect with --branches N)",
                )
            configs[str(path)] = conf
        first = next(iter(configs.values()))
        for path, conf in configs.items():
            if conf != first:
                raise DataFormatError(
                    path,
                    f"branch configuration {conf} differs from {first} of {self.files[0]}; "
                    "train on collections with one branch configuration",
                )
        return first

    def _read_command_limits(self) -> list[CommandLimits]:
        """Per file: how its actions move the commanded fingertip target."""
        out = []
        for path in self.files:
            with h5py.File(path, "r") as f:
                conf = f.attrs.get("env_config")
            try:
                out.append(limits_from_env_config(conf, str(path)))
            except ValueError as e:
                raise DataFormatError(path, str(e)) from None
        return out

    # --- bookkeeping ----------------------------------------------------------------
    def __len__(self) -> int:
        return int(self._cum[-1])

    def locate(self, idx: int) -> tuple[int, int]:
        """Window index -> (trial number, first frame)."""
        if not -len(self) <= idx < len(self):
            raise IndexError(f"window {idx} out of range for {len(self)} windows")
        idx %= len(self)
        trial = int(np.searchsorted(self._cum, idx, side="right") - 1)
        return trial, int(idx - self._cum[trial]) * self.stride

    @property
    def trial_keys(self) -> list[str]:
        return [t.key for t in self.trials]

    def trial_groups(self) -> np.ndarray:
        """(n_trials,) int64: each trial's mirrored-pair group as a number of this dataset
        (numbered in order of first appearance), -1 for a trial in no group. A group whose
        other members fell into the other split is still a group (of one)."""
        ids: dict[str, int] = {}
        return np.asarray(
            [ids.setdefault(t.group, len(ids)) if t.group else -1 for t in self.trials],
            dtype=np.int64,
        )

    def item_groups(self) -> np.ndarray:
        """(len(self),) int64: the ``trial_groups`` entry of each item's trial."""
        return np.repeat(self._groups, np.diff(self._cum))

    def _file(self, fi: int) -> h5py.File:
        # one handle set per process: h5py handles must not cross a fork
        pid = os.getpid()
        handles = self._handles.get(pid)
        if handles is None:
            self._handles = {pid: {}}
            handles = self._handles[pid]
        f = handles.get(fi)
        if f is None:
            try:
                f = h5py.File(self.files[fi], "r")
            except OSError as e:
                raise DataFormatError(self.files[fi], f"cannot open ({e})") from None
            handles[fi] = f
        return f

    def _read(self, t: Trial, keys: Iterable[str], frames: slice | None = None):
        g = self._file(t.file)[EPISODES_GROUP][t.name]
        return read_arrays(g, self.files[t.file], keys, frames)

    def _iter_arrays(self, trials: list[Trial], keys: tuple[str, ...]) -> Iterator[dict]:
        for t in trials:
            yield self._read(t, keys)

    def close(self) -> None:
        for f in self._handles.get(os.getpid(), {}).values():
            f.close()
        self._handles = {}

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_handles"] = {}
        state["_small_cache"] = OrderedDict()
        return state

    # --- items ----------------------------------------------------------------------
    def _small_arrays(self, ti: int) -> dict[str, np.ndarray]:
        """A trial's small arrays (everything but images), kept in a per-process LRU cache.

        ~10 kB per 40-frame trial, at most ``SMALL_CACHE_TRIALS`` trials: bounded memory,
        and one HDF5 read per item (the image frames) instead of five.
        """
        cache = self._small_cache
        hit = cache.get(ti)
        if hit is not None:
            cache.move_to_end(ti)
            return hit
        keys = ["tactile", "ee_pose", "action", "occluded"]
        if self.ground_truth:
            keys += list(GROUND_TRUTH)
        if self.branches:
            keys += list(BRANCH_KEYS)
            if self.pose_input == "commanded":
                keys.append("branch_action")
        arrays = self._read(self.trials[ti], keys)
        if self.pose_input == "commanded":
            lim = self._command_limits[self.trials[ti].file]
            arrays["commanded_pose"] = commanded_poses(arrays["ee_pose"], arrays["action"], lim)
            if self.branches:
                arrays["branch_commanded_pose"] = commanded_branch_poses(
                    arrays["commanded_pose"], arrays["branch_start"], arrays["branch_action"], lim
                )
        cache[ti] = arrays
        if len(cache) > SMALL_CACHE_TRIALS:
            cache.popitem(last=False)
        return arrays

    def __getitem__(self, idx: int) -> dict[str, torch.Tensor]:
        ti, start = self.locate(int(idx))
        t = self.trials[ti]
        frames = slice(start, start + self.window)
        small = self._small_arrays(ti)
        a = {k: v[frames] for k, v in small.items() if not k.startswith("branch_")}
        a["image"] = self._read(t, ["image"], frames)["image"]
        baseline = small["tactile"][0]
        nz = self.normalizer
        # numpy, single-threaded: torch's threaded casts of a permuted view cost ~10x more
        image = a["image"].transpose(0, 3, 1, 2).astype(np.float32)
        np.divide(image, np.float32(255.0), out=image)
        item = {
            "image": torch.from_numpy(image),
            "tactile": torch.from_numpy(nz.tactile(a["tactile"], baseline).astype(np.float32)),
            "pose": torch.from_numpy(nz.pose(a[self._pose_key]).astype(np.float32)),
            "action": torch.from_numpy(a["action"].astype(np.float32)),
            "raw_tactile": torch.from_numpy(a["tactile"]),
            "tactile_baseline": torch.from_numpy(baseline),
            "raw_pose": torch.from_numpy(a["ee_pose"].astype(np.float32)),
            "occluded": torch.from_numpy(a["occluded"]),
            "episode": torch.tensor(ti, dtype=torch.int64),
            "start": torch.tensor(start, dtype=torch.int64),
            "group": torch.tensor(self._groups[ti], dtype=torch.int64),
        }
        if self.ground_truth:
            item["target_pose"] = torch.from_numpy(a["object_pose"][:, 0].astype(np.float32))
            item["contact"] = torch.from_numpy(a["contact"])
            item["slip"] = torch.from_numpy(a["slip"])
            item["patch_cell"] = torch.from_numpy(self._patch_cells[ti])
        if self.branches:
            ee, tac = small["branch_" + self._pose_key], small["branch_tactile"]
            lead = ee.shape[:3]
            pose = nz.pose(ee.reshape(-1, 7)).reshape(*lead, 7)
            taxels = nz.tactile(tac.reshape(-1, 4, 4, 3), baseline).reshape(*lead, 48)
            item["branch_start"] = torch.from_numpy(small["branch_start"].astype(np.int64))
            item["branch_pose"] = torch.from_numpy(pose.astype(np.float32))
            item["branch_tactile"] = torch.from_numpy(taxels.astype(np.float32))
            item["branch_object_pose"] = torch.from_numpy(
                small["branch_object_pose"].astype(np.float32)
            )
        return item

    @property
    def _pose_key(self) -> str:
        return "commanded_pose" if self.pose_input == "commanded" else "ee_pose"

    def episode(self, trial: int) -> dict[str, np.ndarray]:
        """All arrays of one trial of this split (raw, numpy) for evaluation and plots."""
        return self._read(self.trials[trial], None)
