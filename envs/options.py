"""Validation of ``TactilePushEnv.reset`` options: numbers, regions and table footprints.

Every refusal is one ``ValueError`` line naming the option, the bad value and what is allowed.
"""

from __future__ import annotations

import numpy as np

from envs import scene
from envs.scenarios import SCENARIOS, Footprint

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
