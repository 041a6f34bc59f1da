"""Small physics read-outs shared by ``TactilePushEnv.step`` and ``oracle_rollout``.

Both paths must compute bit-identical values from the same MuJoCo state, so each formula lives
here once.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

Frames = dict[int, tuple[np.ndarray, np.ndarray]]


def wrap(angle: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def yaw_quat(yaw: float) -> np.ndarray:
    """(4,) quaternion (w, x, y, z) of a rotation by ``yaw`` about z."""
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def pose_from_qpos(q: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of a free joint's qpos (x, y, z, qw, qx, qy, qz)."""
    w, x, y, z = q[3:7]
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([q[0], q[1], yaw])


def taxel_grid(mean_sensor: np.ndarray) -> np.ndarray:
    """Plugin layout (48,) [channel][row from the bottom][col] -> (4, 4, 3) [row from the
    top][col][channel], float32."""
    grid = mean_sensor.reshape(3, 4, 4).transpose(1, 2, 0)[::-1]
    return np.ascontiguousarray(grid, dtype=np.float32)


def body_frames(d: mujoco.MjData, bodies: list[int]) -> Frames:
    """World pose (position (3,), rotation matrix (3, 3)) of each body id in ``bodies``."""
    return {b: (d.xpos[b].copy(), d.xmat[b].reshape(3, 3).copy()) for b in bodies}


def slip_speed(
    m: mujoco.MjModel,
    d: mujoco.MjData,
    start: Frames,
    pad_body: int,
    pad_geoms: set[int],
    dt: float,
) -> float:
    """Mean tangential speed (m/s) of an object sliding along the pad over the last step.

    For each pad-object contact at the end of the step, the material points of the object and
    of the pad now at the contact point are traced back to the start of the step (``start``:
    body frames then) with each body's rigid motion; their relative displacement in the
    contact's tangent plane, over ``dt``, is the slip speed (insensitive to contact chatter
    within the step).
    """
    best = 0.0
    for i in range(d.ncon):
        c = d.contact[i]
        g1, g2 = c.geom1, c.geom2
        if (g1 in pad_geoms) == (g2 in pad_geoms):
            continue
        other = m.geom_bodyid[g2 if g1 in pad_geoms else g1]
        if other not in start:
            continue
        back = []
        for b in (other, pad_body):
            local = d.xmat[b].reshape(3, 3).T @ (c.pos - d.xpos[b])
            p0, r0 = start[b]
            back.append(r0 @ local + p0)
        rel = back[1] - back[0]
        n = c.frame[:3]
        tang = rel - np.dot(rel, n) * n
        best = max(best, float(np.linalg.norm(tang)) / dt)
    return best


def touches(m: mujoco.MjModel, d: mujoco.MjData, geoms: set[int], body: int) -> bool:
    """Whether a contact of the current state joins one of ``geoms`` and a geom of ``body``."""
    for i in range(d.ncon):
        g1, g2 = d.contact[i].geom1, d.contact[i].geom2
        if (g1 in geoms and m.geom_bodyid[g2] == body) or (
            g2 in geoms and m.geom_bodyid[g1] == body
        ):
            return True
    return False
