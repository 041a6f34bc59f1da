"""The push protocols' action generators: straight pushes (:func:`plan_push`, the paper's), varied
pushes (:func:`varied_actions`: what an MPC produces) and exploratory pushes
(:func:`exploratory_actions`: a varied push plus per-step noise), with their bounds."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from envs.catalog import BOX_SIZE, HOUSEHOLD_CATALOG


@dataclass(frozen=True)
class PushProtocol:
    """Bounds of the random straight pushes (angles in degrees, lengths in m)."""

    frames: int = 40
    object_x: tuple[float, float] = (-0.04, 0.08)
    object_y: tuple[float, float] = (-0.10, 0.10)
    dir_angle: float = 15.0
    incidence: float = 15.0
    offset_frac: float = 0.8
    gap: tuple[float, float] = (0.01, 0.03)
    speed: tuple[float, float] = (0.6, 1.0)
    start_x_min: float = -0.16  # inside the env's fingertip workspace (x >= -0.17 m)
    max_attempts: int = 10

    def __post_init__(self) -> None:
        if not isinstance(self.frames, int) or self.frames < 2:
            raise ValueError(f"frames must be an integer >= 2, got {self.frames!r}")
        for name in ("object_x", "object_y", "gap", "speed"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ValueError(f"{name} must be (low, high) with low <= high, got {(lo, hi)}")
        if not 0 < self.gap[0]:
            raise ValueError(f"gap must be positive, got {self.gap}")
        if not (0 < self.speed[0] and self.speed[1] <= 1):
            raise ValueError(f"speed is a fraction of max_speed in (0, 1], got {self.speed}")
        for name in ("dir_angle", "incidence"):
            if not 0 <= getattr(self, name) <= 45:
                raise ValueError(f"{name} must be in [0, 45] degrees, got {getattr(self, name)}")
        if not 0 <= self.offset_frac <= 1:
            raise ValueError(f"offset_frac must be in [0, 1], got {self.offset_frac}")
        if not isinstance(self.max_attempts, int) or self.max_attempts < 1:
            raise ValueError(f"max_attempts must be a positive integer, got {self.max_attempts}")


@dataclass(frozen=True)
class VariedProtocol:
    """Bounds of the ``varied`` action sequences (action units = fractions of max_speed).

    A varied push starts like a straight one (``first_steps`` at the straight push's action), then
    runs forward segments of ``segment_steps`` at a new speed and lateral component, each
    preceded with probability ``break_prob`` by a retreat of ``retreat_steps`` (contact break,
    then re-approach). ``jitter``: Gaussian noise per step and component. ``explore_noise``:
    (low, high) of the per-trial std of the extra white noise of ``exploratory`` pushes."""

    first_steps: tuple[int, int] = (8, 14)
    segment_steps: tuple[int, int] = (4, 10)
    speed: tuple[float, float] = (0.2, 1.0)
    max_lateral: float = 0.5
    break_prob: float = 0.5
    retreat_steps: tuple[int, int] = (3, 6)
    retreat_speed: tuple[float, float] = (0.5, 1.0)
    jitter: float = 0.05
    explore_noise: tuple[float, float] = (0.2, 0.5)

    def __post_init__(self) -> None:
        for name in ("first_steps", "segment_steps", "retreat_steps"):
            lo, hi = getattr(self, name)
            if not (isinstance(lo, int) and isinstance(hi, int) and 1 <= lo <= hi):
                raise ValueError(f"{name} must be integers 1 <= low <= high, got {(lo, hi)}")
        for name in ("speed", "retreat_speed"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi <= 1:
                raise ValueError(f"{name} must satisfy 0 < low <= high <= 1, got {(lo, hi)}")
        if not 0 <= self.max_lateral <= 1:
            raise ValueError(f"max_lateral must be in [0, 1], got {self.max_lateral}")
        if not 0 <= self.break_prob <= 1:
            raise ValueError(f"break_prob must be in [0, 1], got {self.break_prob}")
        if not 0 <= self.jitter <= 0.5:
            raise ValueError(f"jitter must be in [0, 0.5], got {self.jitter}")
        lo, hi = self.explore_noise
        if not 0 <= lo <= hi <= 1:
            raise ValueError(f"explore_noise must satisfy 0 <= low <= high <= 1, got {(lo, hi)}")


def varied_actions(
    rng: np.random.Generator, push: dict, steps: int, cfg: VariedProtocol
) -> tuple[np.ndarray, list]:
    """(steps, 2) float32 actions of a varied push that starts as ``push`` (a ``plan_push``
    result), and its segments ``[kind, steps, speed, lateral]`` (kind: push | retreat)."""
    a0 = np.asarray(push["action"], dtype=np.float64)
    d = a0 / np.linalg.norm(a0)
    perp = np.array([-d[1], d[0]])
    n = int(rng.integers(cfg.first_steps[0], cfg.first_steps[1] + 1))
    rows = [a0] * n
    segments = [["push", n, float(np.linalg.norm(a0)), 0.0]]
    while len(rows) < steps:
        if rng.random() < cfg.break_prob:
            k = int(rng.integers(cfg.retreat_steps[0], cfg.retreat_steps[1] + 1))
            sp, lat = (
                rng.uniform(*cfg.retreat_speed),
                rng.uniform(-cfg.max_lateral, cfg.max_lateral),
            )
            v = -d + lat * perp
            rows += [sp * v / np.linalg.norm(v)] * k
            segments.append(["retreat", k, float(sp), float(lat)])
        k = int(rng.integers(cfg.segment_steps[0], cfg.segment_steps[1] + 1))
        sp, lat = rng.uniform(*cfg.speed), rng.uniform(-cfg.max_lateral, cfg.max_lateral)
        v = d + lat * perp
        rows += [sp * v / np.linalg.norm(v)] * k
        segments.append(["push", k, float(sp), float(lat)])
    acts = np.array(rows[:steps]) + cfg.jitter * rng.standard_normal((steps, 2))
    return np.clip(acts, -1.0, 1.0).astype(np.float32), segments


def exploratory_actions(
    rng: np.random.Generator, push: dict, steps: int, cfg: VariedProtocol
) -> tuple[np.ndarray, list, float]:
    """A varied push (:func:`varied_actions`) plus white noise of a per-trial std drawn from
    ``cfg.explore_noise`` on every step and component, clipped to [-1, 1]: (steps, 2)
    float32 actions, the segments and the std."""
    acts, segments = varied_actions(rng, push, steps, cfg)
    std = float(rng.uniform(*cfg.explore_noise))
    acts = np.clip(acts + std * rng.standard_normal(acts.shape), -1.0, 1.0)
    return acts.astype(np.float32), segments, std


# --- push geometry -------------------------------------------------------------------


def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def _footprint(target: str) -> tuple[str, tuple[float, ...]]:
    """('box', (half x, half y)) or ('round', (radius,)) of the target's footprint."""
    if target == "box":
        return "box", (BOX_SIZE[0] / 2, BOX_SIZE[1] / 2)
    spec = HOUSEHOLD_CATALOG[target]
    if spec.shape == "box":
        return "box", (spec.size[0] / 2, spec.size[1] / 2)
    if spec.shape in ("cylinder", "mug", "sphere"):
        return "round", (spec.size[0],)
    if spec.shape == "ellipsoid":
        return "box", (spec.size[0], spec.size[1])
    raise ValueError(f"no push geometry for target shape {spec.shape!r} ({target})")


def plan_push(
    rng: np.random.Generator,
    protocol: PushProtocol,
    target: str,
    side: int | None = None,
    offset: float | None = None,
    incidence: float | str | None = None,
) -> dict[str, Any]:
    """Object pose, fingertip start and the constant action of one straight push.

    Sides of a box in its frame: 0 = +x, 1 = +y, 2 = -x, 3 = -y (outward normals). The push
    direction is d = +x turned by a random angle; the box yaw makes the chosen side's inward
    normal point along +x turned by the incidence angle (``"direction"``: along the push
    direction); the push line passes through a point of that side at ``offset`` (fraction of
    its half length).
    """
    p = protocol
    theta = math.radians(rng.uniform(-p.dir_angle, p.dir_angle))
    if incidence == "direction":  # the pushed side faces the push: symmetric up to the patch
        incidence = math.degrees(theta)
    d = np.array([math.cos(theta), math.sin(theta)])
    xy = np.array([rng.uniform(*p.object_x), rng.uniform(*p.object_y)])
    gap = rng.uniform(*p.gap)
    speed = rng.uniform(*p.speed)
    kind, dims = _footprint(target)
    if kind == "box":
        side = int(rng.integers(4)) if side is None else side
        phi = (
            math.radians(rng.uniform(-p.incidence, p.incidence))
            if incidence is None
            else math.radians(incidence)
        )
        u = rng.uniform(-p.offset_frac, p.offset_frac) if offset is None else offset
        normal_yaw = side * math.pi / 2  # outward normal of the side, object frame
        # the side's outward normal points back at the finger: yaw + normal_yaw = pi + phi
        yaw = (phi - normal_yaw + 2 * math.pi) % (2 * math.pi) - math.pi
        h_n, h_t = (dims[0], dims[1]) if side % 2 == 0 else (dims[1], dims[0])
        n_obj = np.array([math.cos(normal_yaw), math.sin(normal_yaw)])
        t_obj = np.array([-n_obj[1], n_obj[0]])
        contact = xy + _rot(yaw) @ (h_n * n_obj + u * h_t * t_obj)
    else:
        radius = dims[0]
        side, phi = -1, 0.0
        yaw = rng.uniform(-math.pi, math.pi)
        u = rng.uniform(-p.offset_frac, p.offset_frac) if offset is None else offset
        perp = np.array([-d[1], d[0]])
        contact = xy - d * radius * math.sqrt(1 - u * u) + perp * u * radius
    start = contact - gap * d
    # a large target near the robot: move the whole scene forward so the start is reachable
    shift = max(0.0, p.start_x_min - start[0])
    offset_xy = np.array([shift, 0.0])
    xy, start = xy + offset_xy, start + offset_xy
    action = (speed * d).astype(np.float32)
    return {
        "object_pose": [float(xy[0]), float(xy[1]), float(yaw)],
        "ee_start": [float(start[0]), float(start[1])],
        "action": [float(action[0]), float(action[1])],
        "side": side,
        "offset": float(u),
        "incidence_deg": math.degrees(phi),
        "direction_deg": math.degrees(theta),
        "gap": float(gap),
        "speed": float(speed),
    }
