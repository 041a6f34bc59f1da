"""The on-disk schema of pushing datasets (HDF5) and its validation.

One HDF5 file holds one or more episodes (trials). Layout (schema version 1)::

    /                      attrs: format, schema_version, scenario, split, seed,
                                  env_config (JSON), collection (JSON), package_version,
                                  tactile_units, n_episodes
    /episodes/<name>/      attrs: trial, index, seed, length, friction_patch, objects (JSON),
                                  target, push (JSON)
        image          (T, 64, 64, 3) uint8    RGB camera frame
        tactile        (T, 4, 4, 3)   float32  taxel grid (normal, shear x, shear y)
        joint_pos      (T, 7)         float64  rad
        ee_pose        (T, 7)         float64  xyz m + quaternion wxyz
        action         (T, 2)         float32  action taken after frame t (last one zero)
        object_pose    (T, n, 3)      float64  ground truth (x m, y m, yaw rad), optional
        contact        (T,)           bool     ground truth, optional
        slip           (T,)           bool     ground truth, optional
        depth          (T, 64, 64)    uint16   optional (real-robot imports)
        occluded       (T,)           bool     the frame's camera view of the object was hidden
                                               (collections with ``--occlusion``), optional:
                                               absent reads as all-False (``ABSENT_FALSE``)

Optional counterfactual branches (simulated collections with ``--branches N``): from the
simulator state of frame ``branch_start[m]`` (before that frame's action), N other action
sequences of H steps rolled out; step h of a branch is the would-be frame
``branch_start[m] + 1 + h``. The episode's own frames are unchanged by them::

        branch_start       (M,)                 int64    frame each branch point starts from
        branch_action      (M, N, H, 2)         float32  the branch's actions
        branch_ee_pose     (M, N, H, 7)         float64  fingertip pose after each step
        branch_object_pose (M, N, H, 3)         float64  the target's x, y, yaw after each step
        branch_tactile     (M, N, H, 4, 4, 3)   float32  taxels after each step
        branch_contact     (M, N, H)            bool

Every dataset is chunked so that one episode (and, for images, one frame) reads without
touching the others, compressed with gzip and guarded by Fletcher-32 checksums, so a
corrupted chunk is an error, not garbage. This module never imports MuJoCo.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

SCHEMA_VERSION = 1
FORMAT_NAME = "spots-push-episodes"
EPISODES_GROUP = "episodes"


class DataFormatError(ValueError):
    """A dataset file that cannot be used: names the file, the episode and the problem."""

    def __init__(self, path: str | Path, problem: str, episode: str | None = None):
        self.path = str(path)
        self.episode = episode
        self.problem = problem
        where = f"{self.path}" + (f", episode {episode!r}" if episode is not None else "")
        super().__init__(f"{where}: {problem}")


@dataclass(frozen=True)
class Field:
    """One per-episode array: its trailing shape (after T; None = any size) and dtype."""

    name: str
    shape: tuple[int | None, ...]
    dtype: np.dtype
    required: bool
    chunk_per_frame: bool = False


FIELDS: dict[str, Field] = {
    f.name: f
    for f in (
        Field("image", (64, 64, 3), np.dtype(np.uint8), True, chunk_per_frame=True),
        Field("tactile", (4, 4, 3), np.dtype(np.float32), True),
        Field("joint_pos", (7,), np.dtype(np.float64), True),
        Field("ee_pose", (7,), np.dtype(np.float64), True),
        Field("action", (2,), np.dtype(np.float32), True),
        Field("object_pose", (None, 3), np.dtype(np.float64), False),
        Field("contact", (), np.dtype(np.bool_), False),
        Field("slip", (), np.dtype(np.bool_), False),
        Field("depth", (64, 64), np.dtype(np.uint16), False, chunk_per_frame=True),
        Field("occluded", (), np.dtype(np.bool_), False),
    )
}
# Optional masks whose absence means "no frame": asked for by name, a file without one (every
# file written before it existed) reads as all-False (storage.read_arrays).
ABSENT_FALSE = ("occluded",)
BRANCH_FIELDS: dict[str, tuple[tuple[int, ...], np.dtype]] = {
    "branch_start": ((), np.dtype(np.int64)),
    "branch_action": ((2,), np.dtype(np.float32)),
    "branch_ee_pose": ((7,), np.dtype(np.float64)),
    "branch_object_pose": ((3,), np.dtype(np.float64)),
    "branch_tactile": ((4, 4, 3), np.dtype(np.float32)),
    "branch_contact": ((), np.dtype(np.bool_)),
}
REQUIRED_FILE_ATTRS = ("format", "schema_version", "scenario", "split", "n_episodes")
REQUIRED_EPISODE_ATTRS = ("trial", "index", "length")


def _shape_ok(shape: tuple[int, ...], field: Field) -> bool:
    if len(shape) != 1 + len(field.shape):
        return False
    return all(w is None or w == s for w, s in zip(field.shape, shape[1:], strict=True))


def _shape_text(field: Field) -> str:
    dims = ["T", *("n" if d is None else str(d) for d in field.shape)]
    return "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"


def check_arrays(arrays: dict[str, Any], path: str | Path, episode: str | None) -> int:
    """Check a dict of per-episode arrays (or h5py datasets) against FIELDS.

    Returns T. Raises DataFormatError naming the missing key, wrong shape or dtype.
    """
    missing = [f.name for f in FIELDS.values() if f.required and f.name not in arrays]
    if missing:
        raise DataFormatError(
            path,
            f"missing keys {missing} (required: {[f.name for f in FIELDS.values() if f.required]})",
            episode,
        )
    unknown = sorted(set(arrays) - set(FIELDS) - set(BRANCH_FIELDS))
    if unknown:
        raise DataFormatError(
            path, f"unknown keys {unknown} (allowed: {[*FIELDS, *BRANCH_FIELDS]})", episode
        )
    length = None
    for name, arr in arrays.items():
        if name in BRANCH_FIELDS:
            continue
        field = FIELDS[name]
        shape = tuple(arr.shape)
        if not _shape_ok(shape, field):
            raise DataFormatError(
                path, f"{name!r} has shape {shape}, expected {_shape_text(field)}", episode
            )
        if np.dtype(arr.dtype) != field.dtype:
            raise DataFormatError(
                path, f"{name!r} has dtype {arr.dtype}, expected {field.dtype}", episode
            )
        if length is None:
            length = shape[0]
        elif shape[0] != length:
            raise DataFormatError(
                path, f"{name!r} has {shape[0]} frames but other arrays have {length}", episode
            )
    if not length:
        raise DataFormatError(path, "episode has no frames", episode)
    check_branches(arrays, int(length), path, episode)
    return int(length)


def check_branches(arrays: dict[str, Any], length: int, path: str | Path, episode: str | None):
    """The ``branch_*`` arrays of an episode: all or none, one (M, N, H) shape, starts that
    leave room for H steps inside the trial's ``length`` frames. Returns (M, N, H) or None."""
    present = [k for k in BRANCH_FIELDS if k in arrays]
    if not present:
        return None
    if len(present) != len(BRANCH_FIELDS):
        missing = [k for k in BRANCH_FIELDS if k not in arrays]
        raise DataFormatError(path, f"branch arrays incomplete: missing {missing}", episode)
    start = arrays["branch_start"]
    if len(start.shape) != 1 or start.shape[0] < 1:
        raise DataFormatError(
            path, f"'branch_start' has shape {tuple(start.shape)}, expected (M,), M >= 1", episode
        )
    m_n = start.shape[0]
    lead = tuple(arrays["branch_action"].shape[:3])
    if len(lead) != 3 or lead[0] != m_n or min(lead) < 1:
        raise DataFormatError(
            path,
            f"'branch_action' has shape {tuple(arrays['branch_action'].shape)}, "
            f"expected (M={m_n}, N, H, 2)",
            episode,
        )
    for name, (trail, dtype) in BRANCH_FIELDS.items():
        arr = arrays[name]
        want = (m_n,) if name == "branch_start" else (*lead, *trail)
        if tuple(arr.shape) != want:
            raise DataFormatError(
                path, f"{name!r} has shape {tuple(arr.shape)}, expected {want}", episode
            )
        if np.dtype(arr.dtype) != dtype:
            raise DataFormatError(
                path, f"{name!r} has dtype {arr.dtype}, expected {dtype}", episode
            )
    starts = np.asarray(start[()])
    horizon = lead[2]
    if starts.min() < 0 or starts.max() + horizon >= length:
        raise DataFormatError(
            path,
            f"branch_start {starts.tolist()} with H={horizon} steps must lie in "
            f"[0, {length - 1 - horizon}] for a {length}-frame trial",
            episode,
        )
    return lead


def check_file_attrs(attrs: dict[str, Any], path: str | Path) -> None:
    """Format name, schema version and required attributes of a file's root."""
    missing = [k for k in REQUIRED_FILE_ATTRS if k not in attrs]
    if "format" in attrs and attrs["format"] != FORMAT_NAME:
        raise DataFormatError(
            path, f"not a pushing dataset (format {attrs['format']!r}, expected {FORMAT_NAME!r})"
        )
    if missing:
        raise DataFormatError(
            path,
            f"missing file attributes {missing}; the file was not "
            "written by EpisodeWriter or it is truncated",
        )
    version = int(attrs["schema_version"])
    if version != SCHEMA_VERSION:
        raise DataFormatError(
            path,
            f"schema version {version} does not match this code's "
            f"schema version {SCHEMA_VERSION}; re-collect or convert it",
        )


def open_h5(path: str | Path) -> h5py.File:
    """Open a dataset file read-only and check its root; never returns a half-usable file."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(path, "no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DataFormatError(path, f"corrupted or truncated HDF5 file ({e})") from None
    try:
        check_file_attrs(dict(f.attrs), path)
        if EPISODES_GROUP not in f:
            raise DataFormatError(path, f"missing group /{EPISODES_GROUP}")
        n = len(f[EPISODES_GROUP])
        if n != int(f.attrs["n_episodes"]):
            raise DataFormatError(
                path,
                f"holds {n} episodes but its header says "
                f"{int(f.attrs['n_episodes'])}; the file is incomplete",
            )
    except DataFormatError:
        f.close()
        raise
    except (OSError, KeyError, RuntimeError) as e:
        f.close()
        raise DataFormatError(path, f"corrupted file structure ({e})") from None
    return f


def check_episode_group(group: h5py.Group, path: str | Path) -> int:
    """Validate one /episodes/<name> group (metadata only, no array reads); returns T."""
    name = group.name.rsplit("/", 1)[-1]
    missing = [k for k in REQUIRED_EPISODE_ATTRS if k not in group.attrs]
    if missing:
        raise DataFormatError(path, f"missing episode attributes {missing}", name)
    try:
        arrays = {k: group[k] for k in group}
    except (OSError, KeyError, RuntimeError) as e:
        raise DataFormatError(path, f"corrupted episode structure ({e})", name) from None
    length = check_arrays(arrays, path, name)
    if int(group.attrs["length"]) != length:
        raise DataFormatError(
            path,
            f"attribute length={int(group.attrs['length'])} but arrays have {length} frames",
            name,
        )
    return length


def decode_attr(value: Any) -> Any:
    """h5py attribute -> plain Python (JSON strings stay strings; numpy scalars unwrap)."""
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def json_attr(value: Any) -> Any:
    """Parse an attribute that holds JSON text (env_config, objects, push...)."""
    value = decode_attr(value)
    return json.loads(value) if isinstance(value, str) else value
