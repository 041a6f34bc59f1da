"""Writing and reading episode files (HDF5, schema in worldmodel.data.schema)."""

from __future__ import annotations

import contextlib
import json
import warnings
from collections.abc import Iterable, Iterator, Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from core.io import atomic_path
from worldmodel.data.schema import (
    ABSENT_FALSE,
    BRANCH_FIELDS,
    EPISODES_GROUP,
    FIELDS,
    FORMAT_NAME,
    SCHEMA_VERSION,
    DataFormatError,
    check_arrays,
    check_episode_group,
    decode_attr,
    open_h5,
)

GZIP_LEVEL = 4
MANIFEST_NAME = "manifest.json"


def package_version() -> str:
    """Installed version of the project, else the one in the source tree's pyproject.toml."""
    try:
        return metadata.version("spots-mpc")
    except metadata.PackageNotFoundError:
        pass
    pyproject = Path(__file__).resolve().parents[2] / "pyproject.toml"
    try:
        import tomllib

        return str(tomllib.loads(pyproject.read_text())["project"]["version"])
    except (ImportError, OSError, KeyError, ValueError):
        return "unknown"


def _attr_value(value: Any) -> Any:
    """Python value -> something h5py stores deterministically (dicts/lists become JSON)."""
    if isinstance(value, Mapping | list | tuple):
        return json.dumps(value, sort_keys=True)
    if value is None:
        return ""
    return value


class EpisodeWriter:
    """Write episodes into one HDF5 file atomically (tmp file + os.replace on close).

    Usage::

        with EpisodeWriter(path, scenario="visually_identical", split="train", seed=0,
                           env_config={...}) as w:
            w.write({"image": ..., "tactile": ..., ...}, index=0, trial="000000", seed=..)

    The file appears under its final name only when closed without an exception, so a
    crash or kill never leaves a half-written file there. The output bytes depend only on
    the data written (no timestamps), so a re-run reproduces the file exactly.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        scenario: str,
        split: str,
        seed: int | None = None,
        env_config: Mapping[str, Any] | None = None,
        collection: Mapping[str, Any] | None = None,
        tactile_units: str = "N",
        extra_attrs: Mapping[str, Any] | None = None,
    ):
        self.path = Path(path)
        # core.io.atomic_path owns the temporary sibling (".NAME.XXXX.tmp": never
        # matched as a dataset file, removed by a sharded collection's restart)
        self._atomic = contextlib.ExitStack()
        self.tmp_path = self._atomic.enter_context(atomic_path(self.path, suffix=".tmp"))
        # libver earliest keeps the file readable by old HDF5 and the layout reproducible.
        try:
            self._f: h5py.File | None = h5py.File(self.tmp_path, "w", libver="earliest")
        except BaseException as e:
            self._atomic.__exit__(type(e), e, e.__traceback__)
            raise
        attrs = {
            "format": FORMAT_NAME,
            "schema_version": SCHEMA_VERSION,
            "scenario": scenario,
            "split": split,
            "seed": -1 if seed is None else int(seed),
            "env_config": env_config or {},
            "collection": collection or {},
            "package_version": package_version(),
            "tactile_units": tactile_units,
            **(extra_attrs or {}),
        }
        for k, v in attrs.items():
            self._f.attrs[k] = _attr_value(v)
        self._episodes = self._f.create_group(EPISODES_GROUP)
        self.n_written = 0

    def write(
        self,
        arrays: Mapping[str, np.ndarray],
        *,
        index: int,
        trial: str | None = None,
        **attrs: Any,
    ) -> str:
        """Append one episode; arrays are checked against the schema first.

        arrays: image (T,64,64,3) uint8, tactile (T,4,4,3) float32, joint_pos (T,7),
        ee_pose (T,7), action (T,2) and optional ground truth (object_pose (T,n,3),
        contact (T,), slip (T,), depth (T,64,64)). Floating arrays are cast to the schema
        dtype. Returns the episode's group name.
        """
        if self._f is None:
            raise RuntimeError(f"{self.path}: writer is closed")
        arrays = {k: np.asarray(v) for k, v in arrays.items()}
        for k, v in arrays.items():
            field = FIELDS.get(k)
            if k in BRANCH_FIELDS and v.dtype != BRANCH_FIELDS[k][1]:
                want = BRANCH_FIELDS[k][1]
                if np.issubdtype(v.dtype, np.floating) == np.issubdtype(want, np.floating):
                    arrays[k] = v.astype(want)
            if field is not None and v.dtype != field.dtype:
                same_kind = np.issubdtype(v.dtype, np.floating) == np.issubdtype(
                    field.dtype, np.floating
                )
                if same_kind or field.dtype == np.bool_:
                    arrays[k] = v.astype(field.dtype)
        name = f"{int(index):06d}" if trial is None else str(trial)
        length = check_arrays(arrays, self.path, name)
        if name in self._episodes:
            raise ValueError(f"{self.path}: episode {name!r} written twice")
        g = self._episodes.create_group(name)
        for k in (*FIELDS, *BRANCH_FIELDS):  # fixed order -> reproducible file layout
            if k not in arrays:
                continue
            v = arrays[k]
            per_frame = k in FIELDS and FIELDS[k].chunk_per_frame
            chunks = (1, *v.shape[1:]) if per_frame else v.shape
            g.create_dataset(
                k,
                data=v,
                chunks=chunks,
                compression="gzip",
                compression_opts=GZIP_LEVEL,
                shuffle=v.dtype.itemsize > 1,
                fletcher32=True,
            )
        meta = {"trial": name, "index": int(index), "length": length, **attrs}
        for k in sorted(meta):
            g.attrs[k] = _attr_value(meta[k])
        self.n_written += 1
        return name

    def close(self) -> Path:
        """Finish the file and move it to its final name."""
        if self._f is None:
            return self.path
        self._f.attrs["n_episodes"] = self.n_written
        self._f.flush()
        self._f.close()
        self._f = None
        self._atomic.close()  # fsync + os.replace onto self.path
        return self.path

    def abort(self) -> None:
        """Drop the partial file (used on exceptions)."""
        if self._f is not None:
            self._f.close()
            self._f = None
            # tell atomic_path the write failed: it removes the temporary file
            self._atomic.__exit__(RuntimeError, RuntimeError("aborted"), None)

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class EpisodeReader:
    """Read episodes of one file; validates the root and every episode's layout on open.

    ``reader.attrs`` holds the file attributes (JSON ones decoded), ``reader.names`` the
    episode group names in file order and ``reader.lengths`` their T. ``read(name)``
    returns a dict of numpy arrays; a corrupted chunk raises DataFormatError.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._f = open_h5(self.path)
        try:
            self.attrs = {k: decode_attr(v) for k, v in self._f.attrs.items()}
            for k in ("env_config", "collection"):
                if isinstance(self.attrs.get(k), str) and self.attrs[k]:
                    self.attrs[k] = json.loads(self.attrs[k])
            group = self._f[EPISODES_GROUP]
            self.names = list(group.keys())
            self.lengths = [check_episode_group(group[n], self.path) for n in self.names]
        except DataFormatError:
            self._f.close()
            raise
        except (OSError, KeyError, RuntimeError, json.JSONDecodeError) as e:
            self._f.close()
            raise DataFormatError(self.path, f"corrupted file structure ({e})") from None

    def __len__(self) -> int:
        return len(self.names)

    def episode_attrs(self, name: str) -> dict[str, Any]:
        attrs = {k: decode_attr(v) for k, v in self._group(name).attrs.items()}
        for k in ("objects", "push"):
            if isinstance(attrs.get(k), str) and attrs[k]:
                attrs[k] = json.loads(attrs[k])
        return attrs

    def episode_attr(self, name: str, key: str, default: Any = None) -> Any:
        """One raw attribute of an episode (no JSON decoding), ``default`` when absent."""
        attrs = self._group(name).attrs
        return decode_attr(attrs[key]) if key in attrs else default

    def keys(self, name: str) -> list[str]:
        return list(self._group(name).keys())

    def _group(self, name: str) -> h5py.Group:
        if name not in self.names:
            raise KeyError(f"{self.path}: no episode {name!r} (has {len(self.names)} episodes)")
        return self._f[EPISODES_GROUP][name]

    def read(
        self, name: str, keys: Iterable[str] | None = None, frames: slice | None = None
    ) -> dict[str, np.ndarray]:
        """Arrays of one episode (all keys by default), optionally a slice of frames."""
        return read_arrays(self._group(name), self.path, keys, frames)

    def __iter__(self) -> Iterator[tuple[str, dict[str, np.ndarray]]]:
        for n in self.names:
            yield n, self.read(n)

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> EpisodeReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_arrays(
    group: h5py.Group,
    path: str | Path,
    keys: Iterable[str] | None = None,
    frames: slice | None = None,
) -> dict[str, np.ndarray]:
    """Read datasets of an episode group; checksum/decompression failures -> DataFormatError.

    A mask of ``ABSENT_FALSE`` (``occluded``) asked for by name and absent from the file reads
    as all-False (T,) (or its ``frames``); ``keys=None`` reads what the file holds."""
    name = group.name.rsplit("/", 1)[-1]
    out = {}
    for k in keys if keys is not None else list(group.keys()):
        if k in ABSENT_FALSE and k not in group:
            mask = np.zeros(int(group.attrs["length"]), bool)
            out[k] = mask[frames] if frames is not None else mask
            continue
        if k not in group:
            raise DataFormatError(path, f"missing key {k!r} (has {sorted(group.keys())})", name)
        try:
            out[k] = group[k][frames] if frames is not None else group[k][()]
        except (OSError, RuntimeError, ValueError) as e:
            raise DataFormatError(path, f"cannot read {k!r}: corrupted data ({e})", name) from None
    return out


def find_files(paths: str | Path | Iterable[str | Path]) -> list[Path]:
    """Expand files and directories (searched recursively for *.h5) into a sorted file list.

    A directory whose manifest.json says the collection is unfinished gets a warning (the
    files present are complete, but there are fewer episodes than planned).
    """
    if isinstance(paths, str | Path):
        paths = [paths]
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.rglob("*.h5"))
            if not found:
                raise DataFormatError(p, "directory holds no *.h5 episode files")
            for manifest in sorted(p.rglob(MANIFEST_NAME)):
                _warn_if_incomplete(manifest)
            files.extend(found)
        elif p.is_file():
            files.append(p)
        else:
            raise DataFormatError(p, "no such file or directory")
    if not files:
        raise ValueError("no dataset paths given")
    return files


def _warn_if_incomplete(manifest: Path) -> None:
    try:
        m = json.loads(manifest.read_text())
        done = sum(s["stop"] - s["start"] for s in m.get("shards", {}).values())
        planned = int(m["identity"]["episodes"])
    except (OSError, KeyError, TypeError, ValueError):
        warnings.warn(f"{manifest}: unreadable manifest", stacklevel=3)
        return
    if done < planned:
        warnings.warn(
            f"{manifest.parent}: collection unfinished ({done}/{planned} episodes); "
            "rerun the same collect command to resume",
            stacklevel=3,
        )
