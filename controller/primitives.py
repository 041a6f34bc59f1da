"""Planning over push primitives: let go, re-approach another contact point, push again.

A per-step sampling MPC keeps a 5-15 step lookahead of continuous motion, so it cannot plan
"let go of the box, go around to another face and push from there": that costs steps before
it pays. On the long, sharp turns of `turn` the oracle MPC fails a few tasks whatever its
budget (docs/experiments/2026-12-25-oracle-planning-scan.md). This planner's candidates are
whole primitives, each an open-loop action sequence of ``lookahead`` steps:

- **push from a contact point**: a face of the box (4), an offset along it (``offsets``, in
  units of the face's half length) and a push direction (``angles``, rad from the face's
  inward normal). The fingertip goes around the box to a point ``standoff`` outside the face
  (the shortest of the direct, one-corner and two-corner routes that keep ``clearance`` from
  the box), then pushes at ``push_speed`` to the end of the lookahead;
- **straight pushes from where the fingertip is**: ``directions`` headings at ``push_speed``;
- **stay** (no motion), and the rest of the plan being executed (so a primitive is kept
  unless a better one appears).

Every candidate is rolled out by ``dynamics`` and scored by its best step:
``min_t max(pos_err_t / pos_tol, yaw_err_t / yaw_tol) + time_weight * t`` (below 1: the goal
is reached within the tolerances at step t; earlier is better). The best candidate's actions
are executed, and the planner plans again every ``replan`` steps. A plan predicted to reach
the goal stays still from that step on.

    dynamics(candidates (K, L, 2) float64 in [-1, 1]) -> object_pose (K, L, 3)  (x, y, yaw)

The benchmark's ``oracle-primitive`` arms roll out on the simulator (``OraclePredictor``,
true or blind patch). A learned model could be the dynamics too if it predicts L = 40 steps;
today's heads predict 10. The actions go unfiltered (no QP safety filter).
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from controller.base import Controller
from controller.baselines import BOX_HALF_EXTENTS, FINGER_RADIUS
from controller.limits import env_limits

__all__ = ["PrimitiveConfig", "PrimitiveController", "push_primitives", "route", "score"]

# The four faces of the box in its frame: (outward normal, tangent, normal half extent index).
FACES = (((1.0, 0.0), (0.0, 1.0), 0), ((-1.0, 0.0), (0.0, 1.0), 0),
         ((0.0, 1.0), (1.0, 0.0), 1), ((0.0, -1.0), (1.0, 0.0), 1))  # fmt: skip


@dataclass(frozen=True)
class PrimitiveConfig:
    """The primitive planner's candidates and schedule (lengths in m, angles in rad).

    half_extents: the box's half sizes (its x, y; the visually identical box by default, as
    ``HeuristicConfig``); finger_radius: the fingertip's contact radius; standoff: gap between
    the pre-contact point and the face; clearance: gap kept from the box on the way round;
    offsets: contact points along a face in units of its half length, each in (-1, 1);
    angles: push directions from the face's inward normal; push_speed / approach_speed:
    |action| while pushing / going round; directions: straight pushes from the fingertip;
    lookahead: steps per candidate; replan: steps executed between plans; time_weight: cost
    per step of reaching the goal later."""

    half_extents: tuple[float, float] = BOX_HALF_EXTENTS
    finger_radius: float = FINGER_RADIUS
    standoff: float = 0.012
    clearance: float = 0.012
    offsets: tuple[float, ...] = (-0.7, -0.3, 0.3, 0.7)
    angles: tuple[float, ...] = (-0.5, 0.0, 0.5)
    push_speed: float = 0.8
    approach_speed: float = 1.0
    directions: int = 12
    lookahead: int = 40
    replan: int = 6
    time_weight: float = 0.003

    def __post_init__(self) -> None:
        for k in ("finger_radius", "standoff", "clearance", "push_speed", "approach_speed"):
            if not getattr(self, k) > 0:
                raise ValueError(f"{k} must be > 0, got {getattr(self, k)}")
        if len(self.half_extents) != 2 or min(self.half_extents) <= 0:
            raise ValueError(f"half_extents must be two sizes > 0, got {self.half_extents}")
        if max(self.push_speed, self.approach_speed) > 1:
            raise ValueError("push_speed and approach_speed are |action|s: at most 1")
        if not self.offsets or any(not -1 < s < 1 for s in self.offsets):
            raise ValueError(f"offsets must lie in (-1, 1), at least one; got {self.offsets}")
        if any(abs(a) >= math.pi / 2 for a in self.angles):
            raise ValueError(f"angles must lie in (-pi/2, pi/2) (into the face); got {self.angles}")
        if self.directions < 0:
            raise ValueError(f"directions must be >= 0, got {self.directions}")
        if self.replan < 1:
            raise ValueError(f"replan must be >= 1, got {self.replan}")
        if self.lookahead < 2 or self.replan > self.lookahead:
            raise ValueError(
                f"lookahead must be >= 2 and >= replan; got lookahead {self.lookahead}, "
                f"replan {self.replan}"
            )
        if self.time_weight < 0:
            raise ValueError(f"time_weight must be >= 0, got {self.time_weight}")


def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def segment_hits_box(p: np.ndarray, q: np.ndarray, half: np.ndarray) -> bool:
    """Whether the segment p -> q (box frame) passes through the open rectangle |x| < half[0],
    |y| < half[1] (Liang-Barsky clipping)."""
    d = q - p
    t0, t1 = 0.0, 1.0
    for k in range(2):
        for sign in (-1.0, 1.0):
            num, den = half[k] - sign * p[k], sign * d[k]
            if abs(den) < 1e-12:
                if num <= 0:
                    return False
            elif den > 0:
                t1 = min(t1, num / den)
            else:
                t0 = max(t0, num / den)
            if t0 >= t1:
                return False
    return True


def route(start: np.ndarray, goal: np.ndarray, box: np.ndarray, cfg: PrimitiveConfig):
    """The shortest of the direct, one-corner and two-adjacent-corner paths (world, a list of
    (2,) points from start to goal) whose segments keep out of the box grown by the finger
    radius and most of the clearance; None when none does."""
    c, rot = box[:2], _rot(float(box[2]))
    half = np.asarray(cfg.half_extents) + cfg.finger_radius
    keep_out = half + 0.6 * cfg.clearance  # the corners lie at the full clearance
    corners = [rot @ (np.array(s) * (half + cfg.clearance)) + c
               for s in ((1, 1), (-1, 1), (-1, -1), (1, -1))]  # fmt: skip
    paths = [[start, goal]] + [[start, k, goal] for k in corners]
    paths += [[start, corners[i], corners[(i + j) % 4], goal] for i in range(4) for j in (1, 3)]
    best, length = None, math.inf
    for path in paths:
        local = [rot.T @ (p - c) for p in path]
        if any(segment_hits_box(a, b, keep_out) for a, b in itertools.pairwise(local)):
            continue
        n = sum(float(np.linalg.norm(b - a)) for a, b in itertools.pairwise(path))
        if n < length:
            best, length = path, n
    return best


def _moves(start: np.ndarray, points: list[np.ndarray], step: float, speed: float) -> list:
    """Actions that take a fingertip target from start through points at |action| <= speed
    (step: metres per step at |action| = 1)."""
    acts, t = [], np.asarray(start, dtype=np.float64).copy()
    for p in points:
        while (n := float(np.linalg.norm(p - t))) > 1e-9:
            u = (p - t) / step
            if n / step > speed:
                u = u / float(np.linalg.norm(u)) * speed
            acts.append(u)
            t = t + u * step
    return acts


def push_primitives(box: np.ndarray, ee_target: np.ndarray, step: float,
                    cfg: PrimitiveConfig) -> np.ndarray:  # fmt: skip
    """(K, lookahead, 2) candidate action sequences from the box pose (3,) and the fingertip
    target (2,) (world frame; step: metres per step at |action| = 1): the face pushes whose
    route fits the lookahead with at least 4 pushing steps, the straight pushes, and stay (the
    last row, zeros)."""
    c, rot = box[:2], _rot(float(box[2]))
    half = np.asarray(cfg.half_extents)
    out = []
    for normal, tangent, k in FACES:
        n, t = np.asarray(normal), np.asarray(tangent)
        for s in cfg.offsets:
            contact = n * (half[k] + cfg.finger_radius) + t * s * half[1 - k]
            pre = rot @ (contact + n * cfg.standoff) + c
            path = route(np.asarray(ee_target, dtype=np.float64), pre, box, cfg)
            if path is None:
                continue
            acts = _moves(path[0], path[1:], step, cfg.approach_speed)
            if len(acts) > cfg.lookahead - 4:
                continue
            for a in cfg.angles:
                d = rot @ (_rot(a) @ -n) * cfg.push_speed
                out.append(np.array(acts + [d] * (cfg.lookahead - len(acts))))
    for h in np.linspace(0.0, 2 * math.pi, cfg.directions, endpoint=False):
        d = np.array([math.cos(h), math.sin(h)]) * cfg.push_speed
        out.append(np.repeat(d[None], cfg.lookahead, 0))
    out.append(np.zeros((cfg.lookahead, 2)))
    return np.clip(np.stack(out), -1.0, 1.0)


def score(pose: np.ndarray, goal: np.ndarray, pos_tol: float, yaw_tol: float,
          time_weight: float) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(cost (K,), step (K,)) of rollouts pose (K, L, 3) against goal (3,): the best step's
    max(pos_err / pos_tol, yaw_err / yaw_tol) plus time_weight x its index, and that index
    (yaw_tol in rad); a rollout with no finite pose costs inf."""
    pos = np.linalg.norm(pose[..., :2] - goal[:2], axis=-1) / pos_tol
    yaw = np.abs(np.remainder(pose[..., 2] - goal[2] + math.pi, 2 * math.pi) - math.pi) / yaw_tol
    g = np.maximum(pos, yaw)
    g = np.where(np.isfinite(g), g, np.inf)
    t = np.argmin(g, axis=1)
    return g[np.arange(len(g)), t] + time_weight * t, t


class PrimitiveController(Controller):
    """Receding-horizon planning over push primitives (see the module doc).

    dynamics: the rollout callable, or a predictor (``reset`` / ``observe`` / ``rollout``, as
    ``OraclePredictor``) whose ``rollout(candidates)["object_pose"]`` is used. The box pose
    is the predictor's ``current_pose()`` where it has one (a vision-only oracle's carried
    belief under occlusion), else ``info["object_pose"]``; the fingertip target is
    ``info["ee_target"]`` (proprioception). The tolerances are the env's success tolerances."""

    name = "primitive"

    def __init__(self, dynamics, config: PrimitiveConfig | None = None, name: str | None = None):
        self.config = config or PrimitiveConfig()
        self.predictor = dynamics if hasattr(dynamics, "rollout") else None
        self.dynamics: Callable = (
            (lambda c: np.asarray(self.predictor.rollout(c)["object_pose"], dtype=np.float64))
            if self.predictor is not None
            else dynamics
        )
        if name is not None:
            self.name = name

    def reset(self, env, obs: dict, info: dict) -> None:
        base = env.unwrapped
        lim = env_limits(env)
        self.step = float(lim.dt) * float(lim.max_speed)
        self.pos_tol = float(base.success_pos_tol)
        self.yaw_tol = math.radians(float(base.success_yaw_tol))
        if self.predictor is not None:
            self.predictor.reset(env, obs, info)
        self.plan = np.zeros((0, 2))
        self.t = 0

    def observe(self, obs: dict, info: dict) -> None:
        if self.predictor is not None:
            self.predictor.observe(obs, info)

    def act(self, obs: dict, info: dict) -> tuple[np.ndarray, dict]:
        cfg = self.config
        t0 = time.perf_counter()
        planned = False
        if self.t % cfg.replan == 0 or len(self.plan) == 0:
            believed = self.predictor.current_pose() if self.predictor is not None else None
            box = np.asarray(info["object_pose"] if believed is None else believed, np.float64)
            target = np.asarray(info["ee_target"], dtype=np.float64)[:2]
            cand = push_primitives(box, target, self.step, cfg)
            if len(self.plan):
                rest = np.concatenate([self.plan, np.zeros((cfg.lookahead - len(self.plan), 2))])
                cand = np.concatenate([cand, rest[None]])
            pose = np.asarray(self.dynamics(cand), dtype=np.float64)
            goal = np.asarray(obs["desired_goal"], dtype=np.float64)
            cost, at = score(pose, goal, self.pos_tol, self.yaw_tol, cfg.time_weight)
            best = int(np.argmin(cost))
            self.plan, self.cost, planned = cand[best].copy(), float(cost[best]), True
            if self.cost - cfg.time_weight * at[best] < 1.0:
                # It reaches the goal at that step: stay there from then on (what the last
                # step is judged by under the "final" success rule).
                self.plan[at[best] + 1 :] = 0.0
        u, self.plan = self.plan[0].copy(), self.plan[1:]
        self.t += 1
        log = {
            "u_plan": u.tolist(),
            "u": u.tolist(),
            "plan_ms": 1e3 * (time.perf_counter() - t0),
            "planned": planned,
            "plan_cost": self.cost,
            "intervened": False,
            "filter_status": "off",
        }
        return u, log
