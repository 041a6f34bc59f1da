"""Sampled episode starts of ``TactilePushEnv.reset``: the target's pose, its goal and the
fingertip start, each drawn where the reset options do not give it (the class docstring's
"Starting State")."""

from __future__ import annotations

import math

import numpy as np

from envs import physics
from envs.options import ON_TABLE
from envs.scene import FINGER_CLEARANCE

SAMPLE_REGION = ((-0.06, 0.10), (-0.12, 0.12))  # sampled target positions


def sample_start(
    rng: np.random.Generator,
    pose: np.ndarray | None,
    goal: np.ndarray | None,
    ee: np.ndarray | None,
    r_target: float,
    ee_workspace,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(target pose (3,), goal (3,) with a wrapped yaw, fingertip start (2,)): the given ones
    (None: draw it from ``rng``). A drawn goal lies 6-15 cm from the target along a push
    direction within 60 deg of +x, with a yaw change up to 45 deg; a drawn fingertip start sits
    just behind the target (bounding radius ``r_target``) on the line of that push, or of the
    given goal, inside ``ee_workspace``. The draws come in a fixed order (pose, direction,
    goal, start), so a given option does not shift the others'."""
    if pose is None:
        (x0, x1), (y0, y1) = SAMPLE_REGION
        pose = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(-np.pi, np.pi)])
    push_dir = rng.uniform(-np.pi / 3, np.pi / 3)
    if goal is None:
        dist = rng.uniform(0.06, 0.15)
        gxy = pose[:2] + dist * np.array([math.cos(push_dir), math.sin(push_dir)])
        (x0, x1), (y0, y1) = ON_TABLE
        gxy = np.clip(gxy, [x0, y0], [x1, y1])
        goal = np.array(
            [gxy[0], gxy[1], physics.wrap(pose[2] + rng.uniform(-np.pi / 4, np.pi / 4))]
        )
    else:
        if np.linalg.norm(goal[:2] - pose[:2]) > 1e-6:
            push_dir = math.atan2(goal[1] - pose[1], goal[0] - pose[0])
    goal = goal.copy()
    goal[2] = physics.wrap(goal[2])
    if ee is None:
        u = np.array([math.cos(push_dir), math.sin(push_dir)])
        perp = np.array([-u[1], u[0]])
        for _ in range(50):
            back = r_target + FINGER_CLEARANCE + rng.uniform(0.005, 0.03)
            cand = pose[:2] - back * u + rng.uniform(-0.03, 0.03) * perp
            (x0, x1), (y0, y1) = ee_workspace
            cand = np.clip(cand, [x0, y0], [x1, y1])
            if np.linalg.norm(cand - pose[:2]) >= r_target + FINGER_CLEARANCE:
                break
        ee = cand
    return pose, goal, ee
