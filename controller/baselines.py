"""Model-free baseline controllers: the scripted push heuristic, idle and random actions.

They use the same image pose estimate as the MPC controllers and no model; the benchmark runs
them beside every MPC arm as its floor (``idle``: tasks already solved at the start; ``random``:
chance) and as a scripted reference (``heuristic``).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np

from controller.base import Controller, PoseTracker, estimator_for
from controller.limits import env_limits
from core.pose import PoseConfig

__all__ = [
    "BOX_HALF_EXTENTS",
    "FINGER_RADIUS",
    "HeuristicConfig",
    "HeuristicController",
    "IdleController",
    "RandomController",
]

# The visually identical box's half sizes (its x, y; m) and the fingertip's contact radius (m):
# the geometry the scripted controllers lay their contact points out on.
BOX_HALF_EXTENTS = (0.0505, 0.0805)
FINGER_RADIUS = 0.012


@dataclass
class HeuristicConfig:
    """Scripted "push through the object toward the goal".

    half_extents: object half sizes (object-frame x, y; m; the box by default) used to place
    the contact point; clearance: gap kept when going around the object (m); yaw_gain: lateral
    contact offset per radian of yaw error (m/rad), max_offset: its limit (m); gain: velocity
    per metre of tracking error (1/m, in action units); reach_tol: position error at which it
    stops pushing (m)."""

    half_extents: tuple[float, float] = BOX_HALF_EXTENTS
    finger_radius: float = FINGER_RADIUS
    clearance: float = 0.03
    yaw_gain: float = 0.04
    max_offset: float = 0.035
    reach_tol: float = 0.008

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            vals = v if isinstance(v, tuple) else (v,)
            if any(not x > 0 for x in vals):
                raise ValueError(f"{k} must be > 0, got {v}")


def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def _ray_extent(half: tuple[float, float], yaw: float, direction: np.ndarray) -> float:
    """Distance from the centre of a yawed rectangle to its boundary along a unit direction."""
    d = _rot(yaw).T @ direction
    with np.errstate(divide="ignore"):
        return float(min(half[0] / max(abs(d[0]), 1e-9), half[1] / max(abs(d[1]), 1e-9)))


class HeuristicController(Controller):
    """Go behind the object (around it if needed), then push along the object-to-goal line
    with a lateral contact offset that turns the object toward the goal yaw. Uses the same
    image pose estimate as the MPC controllers, no model."""

    name = "heuristic"

    def __init__(self, config: HeuristicConfig | None = None, pose: PoseConfig | None = None):
        self.config = config or HeuristicConfig()
        self.pose_cfg = pose or PoseConfig()

    def reset(self, env, obs: dict, info: dict) -> None:
        self.tracker = PoseTracker(estimator_for(env, self.pose_cfg), 0.3)
        lim = env_limits(env)
        self.step_length = lim.dt * lim.max_speed  # m per step at |u| = 1
        self.phase = "approach"

    def act(self, obs: dict, info: dict) -> tuple[np.ndarray, dict]:
        c = self.config
        t0 = time.perf_counter()
        obj = self.tracker.update(obs)
        goal = np.asarray(obs["desired_goal"], dtype=np.float64)
        ee = np.asarray(obs["ee_pose"][:2], dtype=np.float64)
        d = goal[:2] - obj[:2]
        dist = float(np.linalg.norm(d))
        yaw_err = math.remainder(goal[2] - obj[2], 2 * math.pi)
        if dist < c.reach_tol:
            u = np.zeros(2)
            self.phase = "done"
        else:
            u_dir = d / dist
            perp = np.array([-u_dir[1], u_dir[0]])
            # Off-centre contact turns the object: an offset along +perp turns it clockwise.
            s = float(np.clip(-c.yaw_gain * yaw_err, -c.max_offset, c.max_offset))
            ext = _ray_extent(c.half_extents, obj[2], -u_dir)
            contact = obj[:2] - (ext + c.finger_radius) * u_dir + s * perp
            rel = ee - obj[:2]
            along, across = float(rel @ u_dir), float(rel @ perp)
            radius = max(c.half_extents) + c.finger_radius + c.clearance
            gap = float(np.linalg.norm(ee - contact))
            if self.phase == "push" and gap > 0.03:
                self.phase = "approach"  # lost the object: start over
            if self.phase != "push":
                if along > -ext and abs(across) < radius:
                    # Beside or in front of the object: go around it on the nearer side.
                    side = 1.0 if across >= 0 else -1.0
                    target = obj[:2] + side * radius * perp + min(along, 0.0) * u_dir
                    target = target - 0.02 * u_dir
                    self.phase = "around"
                elif gap > 0.012:
                    target = contact - 0.008 * u_dir  # line up just behind the contact point
                    self.phase = "behind"
                else:
                    self.phase = "push"
            if self.phase == "push":
                # Track the contact point moving forward: pushes the object toward the goal.
                target = contact + 0.02 * u_dir
            v = (target - ee) / self.step_length
            n = float(np.linalg.norm(v))
            speed = min(1.0, max(0.3, dist / 0.04)) if self.phase == "push" else 1.0
            u = v / n * min(n, speed) if n > 1e-9 else np.zeros(2)
        log = {
            "u_plan": u.tolist(),
            "u": u.tolist(),
            "phase": self.phase,
            "plan_ms": 1e3 * (time.perf_counter() - t0),
            "intervened": False,
            "filter_status": "off",
            "pose_estimate": obj.tolist(),
            "pose_confidence": self.tracker.confidence,
        }
        return u, log


class IdleController(Controller):
    """Does nothing (zero action every step): the floor any controller must beat; its success
    rate is the share of tasks already solved at the start."""

    name = "idle"

    def reset(self, env, obs: dict, info: dict) -> None:
        pass

    def act(self, obs: dict, info: dict) -> tuple[np.ndarray, dict]:
        log = {
            "u_plan": [0.0, 0.0],
            "u": [0.0, 0.0],
            "plan_ms": 0.0,
            "intervened": False,
            "filter_status": "off",
        }
        return np.zeros(2), log


class RandomController(Controller):
    """Uniform random actions held `repeat` steps (chance-level lower bound, no model)."""

    name = "random"

    def __init__(self, seed: int = 0, repeat: int = 3) -> None:
        if repeat < 1:
            raise ValueError(f"repeat must be >= 1, got {repeat}")
        self.seed, self.repeat = seed, repeat

    def reset(self, env, obs: dict, info: dict) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.t = 0
        self.u = np.zeros(2)

    def act(self, obs: dict, info: dict) -> tuple[np.ndarray, dict]:
        t0 = time.perf_counter()
        if self.t % self.repeat == 0:
            self.u = self.rng.uniform(-1, 1, 2)
        self.t += 1
        log = {
            "u_plan": self.u.tolist(),
            "u": self.u.tolist(),
            "plan_ms": 1e3 * (time.perf_counter() - t0),
            "intervened": False,
            "filter_status": "off",
        }
        return self.u.copy(), log
