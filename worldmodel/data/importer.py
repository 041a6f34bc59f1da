"""Import real-robot pushing recordings (the SPOTS authors' layout) into our HDF5 format.

Source layout, one folder per trial (10 Hz)::

    SRC_DIR/<trial>/robot_states.csv     (T, 28): 7 joint positions, 7 joint velocities,
                                         7 joint efforts, EE x y z, EE quaternion
    SRC_DIR/<trial>/tactile_states.npy   (T, 48) Xela uSkin 4x4 counts, x y z per taxel
    SRC_DIR/<trial>/color_images.npy     (T, 128, 128, 3) uint8 BGR
    SRC_DIR/<trial>/depth_images.npy     (T, 128, 128) uint16 (optional)

Conversion: images resized to 64x64 (area average) and BGR -> RGB; depth resized with
nearest neighbour (averaging depths across an edge invents surfaces); taxels reshaped to
(4, 4, 3) row-major with axes reordered from Xela (x, y, z) to ours (normal = z,
shear x = x, shear y = y); ee_pose = xyz + quaternion reordered to w x y z. The recorded
quaternion order is not stated in the notes; the recordings come from ROS
(geometry_msgs/Quaternion is x, y, z, w), so ``quat_order="xyzw"`` is the default and
``"wxyz"`` is accepted. Actions are derived from consecutive EE positions: the planar
displacement per step divided by ``max_speed * dt`` (the simulator's action units: a
fraction of the maximum fingertip speed), not clipped; the last action is zero. The
defaults ``REAL_MAX_SPEED`` (0.05 m/s for action 1.0) and ``REAL_DT`` (0.1 s, the 10 Hz
recording rate) are the values of the SPOTS authors' recordings, kept here (and as the
``--max-speed`` / ``--dt`` arguments) so the data layer needs nothing from ``envs``; pass the
recording's own values for other data. Tactile
values stay in sensor counts (file attribute tactile_units = "counts"): the normaliser's
baseline subtraction and per-axis scaling make them comparable.

Needs numpy, h5py and Pillow only (no MuJoCo). CLI::

    python -m worldmodel.data.importer SRC_DIR OUT.h5 [--split train] [--quat-order xyzw]
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from PIL import Image

from core.cli import cli_main, option
from worldmodel.data.schema import DataFormatError
from worldmodel.data.storage import EpisodeReader, EpisodeWriter

PROG = "python -m worldmodel.data.importer"

# The real recordings' action scale and frame period (see the module docstring).
REAL_MAX_SPEED = 0.05
REAL_DT = 0.1

QUAT_ORDERS = ("xyzw", "wxyz")
ROBOT_COLUMNS = 28
XELA_TO_OURS = (2, 0, 1)  # ours (normal, shear x, shear y) from Xela (x, y, z)


def _load_npy(path: Path, trial: str) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise DataFormatError(path, f"cannot read ({e})", trial) from None


def read_robot_states(path: Path, trial: str) -> np.ndarray:
    """robot_states.csv -> (T, 28) float64; a header row and a pandas index column are skipped."""
    try:
        lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    except OSError as e:
        raise DataFormatError(path, f"cannot read ({e})", trial) from None
    rows = []
    for n, line in enumerate(lines):
        cells = [c.strip() for c in line.split(",")]
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            if n == 0:  # header
                continue
            raise DataFormatError(
                path, f"line {n + 1} is not numeric: {line[:80]!r}", trial
            ) from None
    if not rows:
        raise DataFormatError(path, "no rows", trial)
    width = {len(r) for r in rows}
    if len(width) != 1:
        raise DataFormatError(path, f"rows have differing column counts {sorted(width)}", trial)
    arr = np.asarray(rows, dtype=np.float64)
    if arr.shape[1] == ROBOT_COLUMNS + 1:  # pandas to_csv index column
        arr = arr[:, 1:]
    if arr.shape[1] != ROBOT_COLUMNS:
        raise DataFormatError(
            path,
            f"has {arr.shape[1]} columns, expected {ROBOT_COLUMNS} "
            "(7 q, 7 dq, 7 effort, EE xyz, EE quaternion)",
            trial,
        )
    return arr


def _resize(frames: np.ndarray, size: int, resample: Image.Resampling) -> np.ndarray:
    """(T, H, W[, C]) -> (T, size, size[, C]); exact block means for BOX at integer factors."""
    T, H, W = frames.shape[:3]
    if resample == Image.Resampling.BOX and H % size == 0 and W % size == 0:
        fy, fx = H // size, W // size
        blocks = frames.reshape(T, size, fy, size, fx, *frames.shape[3:])
        return np.round(blocks.mean(axis=(2, 4))).astype(frames.dtype)
    return np.stack([np.asarray(Image.fromarray(f).resize((size, size), resample)) for f in frames])


def convert_trial(
    folder: Path,
    quat_order: str = "xyzw",
    max_speed: float = REAL_MAX_SPEED,
    dt: float = REAL_DT,
) -> dict[str, np.ndarray]:
    """One trial folder -> arrays in our schema (see the module docstring)."""
    if quat_order not in QUAT_ORDERS:
        raise ValueError(f"quat_order must be one of {QUAT_ORDERS}, got {quat_order!r}")
    trial = folder.name
    need = ["robot_states.csv", "tactile_states.npy", "color_images.npy"]
    missing = [n for n in need if not (folder / n).is_file()]
    if missing:
        raise DataFormatError(folder, f"missing files {missing}", trial)
    robot = read_robot_states(folder / "robot_states.csv", trial)
    tactile = _load_npy(folder / "tactile_states.npy", trial)
    color = _load_npy(folder / "color_images.npy", trial)
    T = robot.shape[0]
    if tactile.shape != (T, 48):
        raise DataFormatError(
            folder / "tactile_states.npy", f"shape {tactile.shape}, expected ({T}, 48)", trial
        )
    if color.ndim != 4 or color.shape[0] != T or color.shape[3] != 3 or color.dtype != np.uint8:
        raise DataFormatError(
            folder / "color_images.npy",
            f"shape {color.shape} dtype {color.dtype}, expected ({T}, H, W, 3) uint8",
            trial,
        )
    quat = robot[:, 24:28]
    if quat_order == "xyzw":
        quat = quat[:, [3, 0, 1, 2]]
    pos = robot[:, 21:24]
    action = np.zeros((T, 2), dtype=np.float32)
    action[:-1] = (np.diff(pos[:, :2], axis=0) / (max_speed * dt)).astype(np.float32)
    out = {
        "image": _resize(color[..., ::-1], 64, Image.Resampling.BOX),
        "tactile": tactile.astype(np.float32).reshape(T, 4, 4, 3)[..., list(XELA_TO_OURS)],
        "joint_pos": robot[:, 0:7].copy(),
        "ee_pose": np.concatenate([pos, quat], axis=1),
        "action": action,
    }
    depth_path = folder / "depth_images.npy"
    if depth_path.is_file():
        depth = _load_npy(depth_path, trial)
        if depth.ndim != 3 or depth.shape[0] != T:
            raise DataFormatError(depth_path, f"shape {depth.shape}, expected ({T}, H, W)", trial)
        out["depth"] = _resize(depth.astype(np.uint16), 64, Image.Resampling.NEAREST)
    return out


def trial_folders(src: Path) -> list[Path]:
    if not src.is_dir():
        raise DataFormatError(src, "not a directory")
    folders = sorted(p for p in src.iterdir() if (p / "robot_states.csv").is_file())
    if not folders:
        raise DataFormatError(src, "no trial folders (sub-folders with robot_states.csv)")
    return folders


def import_real(
    src: str | Path,
    out: str | Path,
    *,
    split: str = "train",
    scenario: str = "real",
    quat_order: str = "xyzw",
    max_speed: float = REAL_MAX_SPEED,
    dt: float = REAL_DT,
) -> Path:
    """Convert every trial folder under ``src`` into one HDF5 file ``out`` (atomic)."""
    src, out = Path(src), Path(out)
    if quat_order not in QUAT_ORDERS:
        raise ValueError(f"quat_order must be one of {QUAT_ORDERS}, got {quat_order!r}")
    if max_speed <= 0 or dt <= 0:
        raise ValueError(f"max_speed and dt must be positive, got {max_speed}, {dt}")
    folders = trial_folders(src)
    collection = {
        "source": str(src.resolve()),
        "importer": "spots-real",
        "quat_order": quat_order,
        "max_speed": max_speed,
        "dt": dt,
    }
    with EpisodeWriter(
        out, scenario=scenario, split=split, collection=collection, tactile_units="counts"
    ) as w:
        for i, folder in enumerate(folders):
            w.write(
                convert_trial(folder, quat_order, max_speed, dt),
                index=i,
                trial=folder.name,
                source=folder.name,
            )
    return out


@dataclass
class ImportConfig:
    """The source folder, the output file and the recording's conventions."""

    src: Path = option(help="folder of per-trial folders", positional=True)
    out: Path = option(help="output .h5 file", positional=True)
    split: str = option("train", help="split name stored in the file")
    scenario: str = option("real", help="scenario name stored in the file")
    quat_order: Literal["xyzw", "wxyz"] = option(
        "xyzw", help="order of the quaternion columns in robot_states.csv"
    )
    max_speed: float = option(
        REAL_MAX_SPEED,
        help="m/s that action 1.0 stands for in the recording; the default is the SPOTS "
        "recordings'",
    )
    dt: float = option(
        REAL_DT, help="seconds per recorded frame; the default is the SPOTS recordings' (10 Hz)"
    )

    def __post_init__(self) -> None:
        if not self.max_speed > 0:
            raise ValueError(f"--max-speed must be > 0 (m/s), got {self.max_speed}")
        if not self.dt > 0:
            raise ValueError(f"--dt must be > 0 (s), got {self.dt}")


def run_import(cfg: ImportConfig) -> None:
    """Convert ``cfg.src`` into ``cfg.out`` and print what was written."""
    out = import_real(
        cfg.src,
        cfg.out,
        split=cfg.split,
        scenario=cfg.scenario,
        quat_order=cfg.quat_order,
        max_speed=cfg.max_speed,
        dt=cfg.dt,
    )
    with EpisodeReader(out) as r:
        print(f"wrote {out}: {len(r)} trials, {sum(r.lengths)} frames")


def main(
    argv: list[str] | None = None,
    *,
    prog: str = PROG,
    description: str = "Import real-robot pushing trials (SPOTS layout).",
) -> int:
    """The CLI (also ``python -m envs.collect import-real``): 0 on success, 2 for bad input or
    a source that cannot be read (one line on stderr), 130 on Ctrl-C."""
    return cli_main(
        ImportConfig,
        run_import,
        argv,
        prog=prog,
        description=description,
        user_errors=(DataFormatError,),
        resumable=False,
    )


if __name__ == "__main__":
    sys.exit(main())
