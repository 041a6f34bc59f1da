"""Validation of ``TactilePushEnv`` input: reset options (numbers, regions and table footprints)
and actions.

Every refusal is one ``ValueError`` line naming the option, the bad value and what is allowed.
"""

from __future__ import annotations

import numpy as np

from envs import scene
from envs.scenarios import SCENARIOS, Footprint, Scenario

COMMON_OPTIONS = ("object_pose", "ee_start", "goal")
ON_TABLE = ((-0.35, 0.35), (-0.40, 0.40))  # allowed object / goal centres in reset options


def vector(options: dict, key: str, n: int) -> np.ndarray | None:
    """Option ``key`` as ``n`` finite floats (n,), or None when absent."""
    if key not in options or options[key] is None:
        return None
    value = options[key]
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"reset option {key!r} must be {n} numbers, got {value!r}") from exc
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"reset option {key!r} must be {n} finite numbers, got {value!r}")
    return arr


def check_region(key: str, xy: np.ndarray, region) -> None:
    (x0, x1), (y0, y1) = region
    if not (x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1):
        raise ValueError(
            f"reset option {key!r} = ({xy[0]:.4g}, {xy[1]:.4g}) is off the allowed region: "
            f"x in [{x0}, {x1}] m, y in [{y0}, {y1}] m (table frame)"
        )


def check_on_table(key: str, oid: str, pose: np.ndarray, footprint: Footprint) -> None:
    """Refuse a pose at which the footprint of ``oid`` overhangs the table top."""
    ex, ey = footprint.extent(float(pose[2]))
    tx, ty = scene.TABLE_HALF
    lo, hi = (pose[0] - ex, pose[1] - ey), (pose[0] + ex, pose[1] + ey)
    if lo[0] < -tx or hi[0] > tx or lo[1] < -ty or hi[1] > ty:
        what = "half extents rotated by the yaw" if footprint.half else "radius"
        raise ValueError(
            f"reset option {key!r} = ({pose[0]:.4g}, {pose[1]:.4g}, {pose[2]:.4g}) puts object "
            f"{oid!r} over the table edge: its footprint ({what}) spans x in [{lo[0]:.4g}, "
            f"{hi[0]:.4g}], y in [{lo[1]:.4g}, {hi[1]:.4g}] m; the table top is x in [{-tx}, "
            f"{tx}], y in [{-ty}, {ty}] m"
        )


def check_keys(options: dict, scenario: str, accepted: tuple[str, ...]) -> None:
    """Refuse keys this scenario does not use, naming the scenario (and any that use them)."""
    for key in options:
        if key in accepted:
            continue
        users = [n for n, cls in SCENARIOS.items() if key in cls.reset_options]
        if users or key == "object_set":
            where = f"used by scenario(s) {users}" if users else "a constructor argument"
            raise ValueError(
                f"reset option {key!r} does not apply to scenario {scenario!r} ({where}); "
                f"options of {scenario!r}: {accepted}"
            )
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ValueError(
            f"unknown reset option(s) {unknown} for scenario {scenario!r}; allowed: {accepted}"
        )


def parse_reset(options, scenario: str, accepted: tuple[str, ...], ee_workspace, scene: Scenario):
    """The checked reset ``options`` (None: none) as a dict: the common ones as arrays
    (``object_pose``, ``goal`` on the table region, ``ee_start`` in ``ee_workspace``), then
    those of ``scene`` (``Scenario.parse_options``)."""
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise ValueError(f"options must be a dict or None, got {type(options).__name__}")
    check_keys(options, scenario, accepted)
    out: dict = {}
    pose = vector(options, "object_pose", 3)
    if pose is not None:
        check_region("object_pose", pose, ON_TABLE)
        out["object_pose"] = pose
    goal = vector(options, "goal", 3)
    if goal is not None:
        check_region("goal", goal, ON_TABLE)
        out["goal"] = goal
    ee = vector(options, "ee_start", 2)
    if ee is not None:
        check_region("ee_start", ee, ee_workspace)
        out["ee_start"] = ee
    out.update(scene.parse_options(options))
    return out


def check_action(action, space) -> tuple[np.ndarray, bool]:
    """(the action as float64 (2,) clipped to [-1, 1], whether clipping changed it); a
    non-numeric, wrongly shaped or non-finite action is refused naming ``space``."""
    arr = np.asarray(action)
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"action must be numeric for {space}, got dtype {arr.dtype} ({action!r})")
    if arr.shape != (2,):
        raise ValueError(
            f"action must have shape (2,) for {space}, got shape {arr.shape} ({action!r})"
        )
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"action must be finite for {space}, got {action!r}")
    clipped = np.clip(arr, -1.0, 1.0)
    return clipped, bool(np.any(clipped != arr))
