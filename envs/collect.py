"""Collect pushing datasets from ``TactilePush-v0`` the way the SPOTS paper did.

Protocol: straight-line pushes at 10 Hz, ``frames`` (40 = 4 s) per trial. The pad faces
table +x (fixed orientation), so every push travels roughly along +x: the push direction is
+x turned by a random angle (``--dir-angle``), the target is turned so that one of its sides
(chosen at random) faces the pad with a random incidence (``--incidence``), and the line of
the push passes through a random point of that side (``--offset-frac`` of its half length).
The fingertip starts ``--gap`` (a few cm) behind that side and moves at a constant random
speed, so contact starts within a second and lasts most of the trial.

Push protocols for control data (``--protocol``, issue 10): ``straight`` (the paper's, the
default), ``varied`` (what an MPC produces: lateral components, speed changes within a push,
contact breaks and re-approaches), ``exploratory`` (a varied push plus white noise on every
step's action, std drawn per trial: the step-to-step variety of a sampling planner's
candidates, so a world model sees actions change while the object's history does not),
``mirrored`` (groups of two identical pushes, same start and
action sequence, under mirrored hidden patches: only touch tells them apart; trial attribute
``group``), ``mixed`` (blocks of two trials, each block straight, varied or mirrored) and
``mixed_exploratory`` (exploratory blocks too; weights in ``MIXES``). Every
trial records ``protocol`` and ``group`` (-1: none; edge_case: its repeat) attributes.

Everything about episode i (scene, friction patch or cluster, push, env seed) is drawn from a
seed derived from (seed, scenario, split, i), so data do not depend on ``--workers``, and a
rerun after Ctrl-C or kill -9 resumes with the same result (see worldmodel.data.shards).

Commands::

    python -m envs.collect --scenario visually_identical --split all --preset small --workers 2
    python -m envs.collect inspect data/visually_identical/train
    python -m envs.collect import-real SRC_DIR OUT.h5
"""

from __future__ import annotations

import json
import math
import os
import sys
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from core.cli import ArgumentParser, option, parse_config, run_cli
from core.io import check_writable, check_writable_dir, write_json
from worldmodel.data.shards import ShardJob, ShardSummary, run_sharded

ENV_ID = "TactilePush-v0"
SCENARIO_SPLITS: dict[str, tuple[str, ...]] = {
    "visually_identical": ("train", "test_seen", "test_unseen", "edge_case"),
    "household": ("train", "test_seen", "test_unseen"),
}
# Episodes per split; for edge_case the number of repeats (each = one push per corner patch).
PRESETS: dict[str, dict[str, dict[str, int]]] = {
    "paper": {
        "visually_identical": {"train": 1000, "test_seen": 50, "test_unseen": 550, "edge_case": 10},
        "household": {"train": 5000, "test_seen": 250, "test_unseen": 250},
    },
    "small": {
        "visually_identical": {"train": 200, "test_seen": 20, "test_unseen": 40, "edge_case": 2},
        "household": {"train": 200, "test_seen": 20, "test_unseen": 20},
    },
    # data for control (issue 10): >= 1,000 visually identical trials, protocol "mixed"
    "control": {
        "visually_identical": {
            "train": 1000,
            "test_seen": 100,
            "test_unseen": 200,
            "edge_case": 10,
        },
    },
}
PRESET_KINDS = {"control": "mixed"}  # a preset's default --protocol (others: straight)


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


PUSH_KINDS = ("straight", "varied", "exploratory", "mirrored", "mixed", "mixed_exploratory")
# Mirrored pairs (l/r = +y/-y of the object frame, i.e. mirror images about the push axis), per
# patch pool: seen splits pair seen patches, test_unseen the unseen corners (no leak into train).
MIRROR_PAIRS: dict[str, tuple[tuple[str, str], ...]] = {
    "seen": (("edge_l", "edge_r"), ("center", "none")),
    "unseen": (("corner_fl", "corner_fr"), ("corner_bl", "corner_br")),
}
# The kinds of the blocks of two trials of each mixed protocol and their weights. "mixed" is the
# control preset's (the data of the shipped checkpoints); "mixed_exploratory" adds exploratory
# blocks (issue 10's action-sensitivity experiment). Both draw a block's kind from one seed
# stream (split + ":mixed"), so the two differ only in the kinds drawn.
MIXES: dict[str, dict[str, float]] = {
    "mixed": {"straight": 0.3, "varied": 0.3, "mirrored": 0.4},
    "mixed_exploratory": {"straight": 0.2, "varied": 0.2, "exploratory": 0.2, "mirrored": 0.4},
}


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


def uses_exploratory(kind: str) -> bool:
    """Whether protocol ``kind`` collects exploratory pushes."""
    return kind == "exploratory" or MIXES.get(kind, {}).get("exploratory", 0) > 0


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


@dataclass(frozen=True)
class BranchProtocol:
    """Counterfactual branches (issue 10): at each frame of ``starts`` of a trial, ``n`` other
    action sequences of ``horizon`` steps are rolled out from the simulator's state there
    (``TactilePushEnv.oracle_rollout``, bit-identical to stepping; the trial itself is
    unchanged). A branch is the trial's own next actions plus noise like a sampling planner's
    candidates: a std per branch drawn from ``noise`` (action units), each draw held for
    ``hold`` steps (drawn per branch), clipped to [-1, 1]. ``n = 0``: no branches."""

    n: int = 0
    horizon: int = 10
    starts: tuple[int, ...] = (1, 3, 5, 7, 9)
    noise: tuple[float, float] = (0.1, 0.8)
    hold: tuple[int, int] = (1, 3)

    def __post_init__(self) -> None:
        if not isinstance(self.n, int) or self.n < 0:
            raise ValueError(f"branches must be an integer >= 0, got {self.n!r}")
        if not isinstance(self.horizon, int) or self.horizon < 1:
            raise ValueError(f"branch horizon must be an integer >= 1, got {self.horizon!r}")
        st = self.starts
        if (
            not st
            or any(not isinstance(b, int) or b < 0 for b in st)
            or list(st) != sorted(set(st))
        ):
            raise ValueError(
                f"branch starts must be distinct increasing integers >= 0, got {list(st)}"
            )
        lo, hi = self.noise
        if not 0 <= lo <= hi <= 2:
            raise ValueError(f"branch noise must satisfy 0 <= low <= high <= 2, got {(lo, hi)}")
        lo, hi = self.hold
        if not (isinstance(lo, int) and isinstance(hi, int) and 1 <= lo <= hi):
            raise ValueError(f"branch hold must be integers 1 <= low <= high, got {(lo, hi)}")

    def check_frames(self, frames: int) -> None:
        if self.n and self.starts[-1] + self.horizon >= frames:
            raise ValueError(
                f"branch starts {list(self.starts)} with horizon {self.horizon} need trials of "
                f"more than {self.starts[-1] + self.horizon} frames, got {frames}"
            )


def branch_actions(rng: np.random.Generator, base: np.ndarray, cfg: BranchProtocol) -> np.ndarray:
    """(n, H, 2) float32 branch actions around ``base (H, 2)``, the trial's own next actions."""
    h = base.shape[0]
    out = np.empty((cfg.n, h, 2))
    for k in range(cfg.n):
        std = rng.uniform(*cfg.noise)
        hold = int(rng.integers(cfg.hold[0], cfg.hold[1] + 1))
        knots = rng.standard_normal((-(-h // hold), 2)).repeat(hold, axis=0)[:h]
        out[k] = base + std * knots
    return np.clip(out, -1.0, 1.0).astype(np.float32)


def branch_rollouts(env: Any, base: np.ndarray, rng: np.random.Generator, cfg: BranchProtocol):
    """Branch arrays of one branch point from the env's current state (left unchanged)."""
    acts = branch_actions(rng, base, cfg)
    r = env.oracle_rollout(acts, nthread=1)
    if not np.all(np.isfinite(r["object_pose"])):
        raise EpisodeRejected("simulator instability in a branch rollout")
    return {
        "branch_action": acts,
        "branch_ee_pose": r["ee_pose"],
        "branch_object_pose": r["object_pose"],
        "branch_tactile": r["tactile"],
        "branch_contact": r["contact"],
    }


@dataclass(frozen=True)
class CollectSpec:
    """Everything a worker needs to produce episode i of one split (picklable)."""

    scenario: str
    split: str
    seed: int
    protocol: PushProtocol
    kind: str = "straight"
    varied: VariedProtocol = VariedProtocol()
    branches: BranchProtocol = BranchProtocol()

    def __post_init__(self) -> None:
        check_scenario_split(self.scenario, self.split)
        self.branches.check_frames(self.protocol.frames)
        if self.kind not in PUSH_KINDS:
            raise ValueError(f"protocol {self.kind!r} is unknown; allowed: {PUSH_KINDS}")
        if (
            self.kind == "mirrored" or self.kind in MIXES
        ) and self.scenario != "visually_identical":
            raise ValueError(
                f"protocol {self.kind!r} pairs hidden patches: scenario 'visually_identical' "
                f"only, got {self.scenario!r}"
            )

    @property
    def object_set(self) -> str:
        return "unseen" if self.split == "test_unseen" else "seen"

    @property
    def env_kwargs(self) -> dict[str, Any]:
        return {"scenario": self.scenario, "object_set": self.object_set}


def check_scenario_split(scenario: str, split: str) -> None:
    if scenario not in SCENARIO_SPLITS:
        raise ValueError(f"unknown scenario {scenario!r}; allowed: {tuple(SCENARIO_SPLITS)}")
    if split not in SCENARIO_SPLITS[scenario]:
        raise ValueError(
            f"unknown split {split!r} for scenario {scenario!r}; allowed: "
            f"{SCENARIO_SPLITS[scenario]}"
        )


def seed_sequence(
    seed: int, scenario: str, split: str, i: int, attempt: int = 0
) -> np.random.SeedSequence:
    """The per-episode seed: a pure function of (seed, scenario, split, episode, attempt)."""
    key = (zlib.crc32(scenario.encode()), zlib.crc32(split.encode()), int(i), int(attempt))
    return np.random.SeedSequence(entropy=int(seed), spawn_key=key)


def corner_patches() -> tuple[str, ...]:
    from envs import FRICTION_PATCHES

    return tuple(p for p in FRICTION_PATCHES if p.startswith("corner_"))


def patch_pool(split: str) -> tuple[str, ...]:
    from envs import SEEN_PATCHES, UNSEEN_PATCHES

    return UNSEEN_PATCHES if split == "test_unseen" else SEEN_PATCHES


# --- push geometry -------------------------------------------------------------------


def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def _footprint(target: str) -> tuple[str, tuple[float, ...]]:
    """('box', (half x, half y)) or ('round', (radius,)) of the target's footprint."""
    from envs import HOUSEHOLD_CATALOG
    from envs.catalog import BOX_SIZE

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


def trial_kind(spec: CollectSpec, i: int) -> tuple[str, int]:
    """(protocol, group) of episode i: group -1 for ungrouped trials; edge_case is always the
    paper's corner repeats (group = repeat), whatever ``spec.kind``."""
    if spec.split == "edge_case":
        return "straight", i // len(corner_patches())
    if spec.kind in MIXES:
        weights = MIXES[spec.kind]
        ss = seed_sequence(spec.seed, spec.scenario, spec.split + ":mixed", i // 2)
        kinds = tuple(weights)
        k = kinds[int(np.random.default_rng(ss).choice(len(kinds), p=list(weights.values())))]
        return k, (i // 2 if k == "mirrored" else -1)
    return spec.kind, (i // 2 if spec.kind == "mirrored" else -1)


def episode_plan(spec: CollectSpec, i: int, attempt: int) -> tuple[dict, dict, int]:
    """(reset options, push parameters, env seed) of episode i, attempt ``attempt``.

    Non-straight pushes carry their (T - 1, 2) action sequence under ``push["_actions"]``."""
    kind, group = trial_kind(spec, i)
    if kind == "mirrored":
        # One plan per group (never re-drawn: both members must share it), patch by member.
        ss = seed_sequence(spec.seed, spec.scenario, spec.split + ":mirrored", group)
        rng = np.random.default_rng(ss)
        pairs = MIRROR_PAIRS[spec.object_set]
        pair = pairs[int(rng.integers(len(pairs)))]
        push = plan_push(
            rng,
            spec.protocol,
            "box",
            side=int(rng.choice([0, 2])),
            offset=0.0,
            incidence="direction",
        )
        if rng.random() < 0.5:
            acts, push["segments"] = varied_actions(
                rng, push, spec.protocol.frames - 1, spec.varied
            )
        else:
            acts = np.tile(np.asarray(push["action"], np.float32), (spec.protocol.frames - 1, 1))
        push["_actions"] = acts
        push["pair"] = list(pair)
        options = {"friction_patch": pair[i % 2]}
    elif spec.split == "edge_case":
        # One push per repeat, shared by every corner patch: same start, same actions.
        corners = corner_patches()
        repeat, corner = divmod(i, len(corners))
        patch = corners[corner]
        ss = seed_sequence(spec.seed, spec.scenario, spec.split, repeat, attempt)
        rng = np.random.default_rng(ss)
        push = plan_push(
            rng, spec.protocol, "box", side=int(rng.choice([0, 2])), offset=0.0, incidence=0.0
        )
        options = {"friction_patch": patch}
    else:
        ss = seed_sequence(spec.seed, spec.scenario, spec.split, i, attempt)
        rng = np.random.default_rng(ss)
        if spec.scenario == "visually_identical":
            pool = patch_pool(spec.split)
            options = {"friction_patch": str(pool[rng.integers(len(pool))])}
            target = "box"
        else:
            objects = sample_cluster(rng, spec.object_set)
            options = {"objects": objects}
            target = objects[0]
        push = plan_push(rng, spec.protocol, target)
        if kind == "varied":
            acts, push["segments"] = varied_actions(
                rng, push, spec.protocol.frames - 1, spec.varied
            )
            push["_actions"] = acts
        elif kind == "exploratory":
            acts, push["segments"], push["noise"] = exploratory_actions(
                rng, push, spec.protocol.frames - 1, spec.varied
            )
            push["_actions"] = acts
    options["object_pose"] = push["object_pose"]
    options["ee_start"] = push["ee_start"]
    # a goal is required by the env's reward only; put it where the push heads
    ox, oy, oyaw = push["object_pose"]
    options["goal"] = [ox + 0.1 * push["action"][0], oy + 0.1 * push["action"][1], oyaw]
    env_seed = int(ss.generate_state(1)[0])
    push["kind"] = kind
    return options, push, env_seed


def sample_cluster(rng: np.random.Generator, object_set: str) -> list[str]:
    """A household cluster: target (must carry the markers) first, then the others."""
    from envs import HOUSEHOLD_CATALOG, SEEN_OBJECTS, UNSEEN_OBJECTS
    from envs.catalog import CLUSTER_SIZE

    pool = list(UNSEEN_OBJECTS if object_set == "unseen" else SEEN_OBJECTS)
    targets = [o for o in pool if HOUSEHOLD_CATALOG[o].target_ok]
    n = int(rng.integers(CLUSTER_SIZE[0], min(CLUSTER_SIZE[1], len(pool)) + 1))
    target = targets[int(rng.integers(len(targets)))]
    others = [o for o in pool if o != target]
    picks = rng.choice(len(others), size=n - 1, replace=False)
    return [target, *(others[int(k)] for k in picks)]


# --- running episodes ----------------------------------------------------------------

_ENVS: dict[tuple, Any] = {}


def get_env(spec: CollectSpec) -> Any:
    """One env per (process, configuration): workers build theirs after the fork."""
    key = (os.getpid(), spec.scenario, spec.object_set)
    env = _ENVS.get(key)
    if env is None:
        import gymnasium as gym

        import envs  # noqa: F401 - registers TactilePush-v0

        env = gym.make(ENV_ID, **spec.env_kwargs).unwrapped
        _ENVS[key] = env
    return env


class EpisodeRejected(Exception):
    """The simulation ended the trial early; the episode is drawn again (next attempt)."""


def run_push(
    env: Any,
    options: dict,
    push: dict,
    env_seed: int,
    frames: int,
    branches: BranchProtocol | None = None,
    branch_rng: np.random.Generator | None = None,
) -> dict[str, np.ndarray]:
    """Reset with ``options`` and apply the push for frames - 1 steps: its action sequence
    ``push["_actions"]`` (T - 1, 2) when it has one, else the constant ``push["action"]``.
    With ``branches.n > 0`` also the ``branch_*`` arrays (see :class:`BranchProtocol`),
    their noise drawn from ``branch_rng``."""
    try:
        obs, info = env.reset(seed=env_seed, options=options)
    except (RuntimeError, ValueError) as e:  # e.g. a cluster that does not fit around the push
        raise EpisodeRejected(f"reset refused: {e}") from None
    if "_actions" in push:
        actions = np.asarray(push["_actions"], dtype=np.float32)
    else:
        actions = np.tile(np.asarray(push["action"], dtype=np.float32), (frames - 1, 1))
    rec: dict[str, list] = {
        k: []
        for k in ("image", "tactile", "joint_pos", "ee_pose", "object_pose", "contact", "slip")
    }

    def record(obs: dict, info: dict) -> None:
        for k in ("image", "tactile", "joint_pos", "ee_pose"):
            rec[k].append(obs[k])
        rec["object_pose"].append(info["object_poses"])
        rec["contact"].append(bool(info["contact"]))
        rec["slip"].append(bool(info["slip"]))

    record(obs, info)
    starts = branches.starts if branches is not None and branches.n else ()
    branch: list[dict] = []
    for t in range(frames - 1):
        if t in starts:
            branch.append(
                branch_rollouts(env, actions[t : t + branches.horizon], branch_rng, branches)
            )
        obs, _, terminated, truncated, info = env.step(actions[t])
        if "sim_error" in info or truncated:
            raise EpisodeRejected(f"simulator error at step {t}: {info.get('sim_error')}")
        if terminated:
            raise EpisodeRejected(f"target left the table at step {t}")
        record(obs, info)
    arrays = {k: np.stack(v) for k, v in rec.items()}
    arrays["action"] = np.zeros((frames, 2), np.float32)
    arrays["action"][:-1] = actions
    if branch:
        arrays["branch_start"] = np.asarray(starts, np.int64)
        for k in branch[0]:
            arrays[k] = np.stack([b[k] for b in branch])
    arrays["_info"] = info  # the last info: objects / patch / target names
    return arrays


def make_episode(spec: CollectSpec, i: int) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Episode i of the split: arrays in the dataset schema and its attributes."""
    env = get_env(spec)
    reasons = []
    for attempt in range(spec.protocol.max_attempts):
        options, push, env_seed = episode_plan(spec, i, attempt)
        kind, group = trial_kind(spec, i)
        # Its own stream, so the trial's draws are the same with or without branches; the
        # members of a group (same push, mirrored patches) share their branches' actions.
        key = (
            (spec.split + ":branch-groups", group) if group >= 0 else (spec.split + ":branches", i)
        )
        branch_rng = np.random.default_rng(seed_sequence(spec.seed, spec.scenario, *key, attempt))
        try:
            arrays = run_push(
                env, options, push, env_seed, spec.protocol.frames, spec.branches, branch_rng
            )
        except EpisodeRejected as e:
            if group >= 0:  # all members of a group must share one push: never re-draw
                what = "edge_case" if spec.split == "edge_case" else "mirrored"
                raise RuntimeError(
                    f"{what} episode {i} (group {group}): {e}; change --seed"
                ) from None
            reasons.append(str(e))
            continue
        info = arrays.pop("_info")
        attrs = {
            "seed": env_seed,
            "attempt": attempt,
            "friction_patch": info.get("friction_patch", ""),
            "objects": list(info.get("objects", [])),
            "target": info.get("target", ""),
            "push": {k: v for k, v in push.items() if k != "_actions"},
            "contact_frames": int(arrays["contact"].sum()),
            "protocol": kind,
            "group": group,
        }
        return arrays, attrs
    raise RuntimeError(
        f"episode {i} of {spec.scenario}/{spec.split}: no valid push in "
        f"{spec.protocol.max_attempts} attempts ({'; '.join(reasons)})"
    )


class EpisodeMaker:
    """Picklable episode source for the shard writer: episode i -> (arrays, attrs)."""

    def __init__(self, spec: CollectSpec):
        self.spec = spec

    def __call__(self, i: int) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        return make_episode(self.spec, i)


def env_config(spec: CollectSpec) -> dict[str, Any]:
    import gymnasium as gym

    import envs

    reg = gym.spec(ENV_ID)
    return {
        "env_id": ENV_ID,
        "entry_point": str(reg.entry_point),
        "kwargs": spec.env_kwargs,
        "control_dt": envs.CONTROL_DT,
        "physics_dt": envs.PHYSICS_DT,
    }


def collect_split(
    scenario: str,
    split: str,
    episodes: int,
    out_root: str | Path,
    seed: int = 0,
    workers: int = 1,
    protocol: PushProtocol | None = None,
    shard_size: int = 25,
    progress: bool = True,
    kind: str = "straight",
    varied: VariedProtocol | None = None,
    branches: BranchProtocol | None = None,
) -> ShardSummary:
    """Collect (or resume) one split into ``out_root/<scenario>/<split>/`` with push protocol
    ``kind`` (one of ``PUSH_KINDS``; edge_case always collects its corner repeats)."""
    spec = CollectSpec(
        scenario,
        split,
        int(seed),
        protocol or PushProtocol(),
        kind,
        varied or VariedProtocol(),
        branches or BranchProtocol(),
    )
    if split == "edge_case" and episodes % len(corner_patches()):
        raise ValueError(
            f"edge_case episodes must be a multiple of {len(corner_patches())} "
            f"(one per corner patch {corner_patches()}), got {episodes}"
        )
    collection = {
        "protocol": asdict(spec.protocol),
        "object_set": spec.object_set,
        "patches": list(corner_patches() if split == "edge_case" else patch_pool(split))
        if scenario == "visually_identical"
        else [],
    }
    if kind != "straight" and split != "edge_case":  # straight collections keep their old attrs
        collection["push_kind"] = kind
        collection["varied"] = asdict(spec.varied)
        if not uses_exploratory(kind):  # collections made before the field keep their attrs
            collection["varied"].pop("explore_noise")
        if kind == "mirrored" or kind in MIXES:
            collection["mirror_pairs"] = [list(p) for p in MIRROR_PAIRS[spec.object_set]]
        if kind in MIXES:
            collection["mixed_weights"] = MIXES[kind]
    if spec.branches.n:  # collections without branches keep their old attrs
        collection["branches"] = asdict(spec.branches)
    job = ShardJob(
        Path(out_root) / scenario / split,
        episodes,
        scenario=scenario,
        split=split,
        seed=int(seed),
        shard_size=shard_size,
        env_config=env_config(spec),
        collection=json.loads(json.dumps(collection)),
    )
    return run_sharded(job, EpisodeMaker(spec), workers=workers, progress=progress)


# --- command line --------------------------------------------------------------------

_D = PushProtocol()
_B = BranchProtocol()


@dataclass
class CollectConfig:
    """Options of ``python -m envs.collect`` (one declaration each: flag, default, help)."""

    scenario: str = option(
        "visually_identical", help="scenario to collect", choices=tuple(SCENARIO_SPLITS)
    )
    split: str = option(
        "all", help="train | test_seen | test_unseen | edge_case (visually_identical) | all"
    )
    preset: str = option(
        "small",
        help="episode counts per split (paper = the paper's sizes; control = >= 1,000 visually "
        "identical trials for control, protocol mixed)",
        choices=tuple(PRESETS),
    )
    push_protocol: str | None = option(
        None,
        flag="--protocol",
        help="straight (the paper's) | varied (lateral, speed changes, contact breaks) | "
        "exploratory (varied plus per-step action noise) | mirrored (pairs under mirrored "
        "patches) | mixed (blocks of two: straight, varied or mirrored) | mixed_exploratory "
        "(blocks of two: straight, varied, exploratory or mirrored); default: "
        "mixed for --preset control, else straight",
        choices=PUSH_KINDS,
    )
    episodes: int | None = option(
        None, help="episodes of the split (overrides the preset; one split only)"
    )
    repeats: int | None = option(
        None, help="edge_case: pushes, each repeated with the patch at every corner"
    )
    workers: int = option(1, help="worker processes")
    seed: int = option(0, help="collection seed (every episode's draw derives from it)")
    out: Path = option(Path("data"), help="root folder; a split goes to OUT/<scenario>/<split>/")
    shard_size: int = option(25, help="episodes per HDF5 file (the unit of resumption)")
    frames: int = option(_D.frames, help="frames per trial (10 per second)")
    dir_angle: float = option(_D.dir_angle, help="max push direction angle from +x (deg)")
    incidence: float = option(
        _D.incidence, help="max angle between the pushed side's normal and +x (deg)"
    )
    offset_frac: float = option(
        _D.offset_frac, help="contact point within this fraction of the side's half length"
    )
    gap: tuple[float, ...] = option(
        _D.gap, nargs=2, metavar="M", help="fingertip start distance from the side: LOW HIGH (m)"
    )
    speed: tuple[float, ...] = option(
        _D.speed, nargs=2, metavar="FRAC", help="push speed as a fraction of max_speed: LOW HIGH"
    )
    branches: int = option(
        _B.n,
        help="counterfactual branches per branch point: other action sequences rolled out "
        "from the simulator's state there (0 = none; see BranchProtocol)",
    )
    branch_horizon: int = option(_B.horizon, help="steps of each branch")
    branch_starts: tuple[int, ...] = option(
        _B.starts, nargs="+", metavar="FRAME", help="frames the branches start from"
    )
    branch_noise: tuple[float, ...] = option(
        _B.noise,
        nargs=2,
        metavar="STD",
        help="branch noise std around the trial's actions: LOW HIGH",
    )
    progress: bool = option(True, help="progress bar")
    summary_json: Path | None = option(None, help="also write the summary table here (JSON)")

    def __post_init__(self) -> None:
        if self.branches < 0:
            raise ValueError(f"--branches: must be an integer >= 0, got {self.branches}")
        self.branch_protocol.check_frames(self.frames)
        for name in ("episodes", "repeats", "workers", "shard_size", "frames"):
            v = getattr(self, name)
            if v is not None and v < 1:
                flag = "--" + name.replace("_", "-")
                raise ValueError(f"{flag}: must be a positive integer, got {v}")
        allowed = SCENARIO_SPLITS[self.scenario]
        if self.scenario not in PRESETS[self.preset] and self.episodes is None:
            raise ValueError(
                f"--preset {self.preset} has no sizes for scenario {self.scenario!r}; allowed: "
                f"{', '.join(PRESETS[self.preset])} (or give --episodes)"
            )
        if (
            self.kind == "mirrored" or self.kind in MIXES
        ) and self.scenario != "visually_identical":
            raise ValueError(
                f"--protocol {self.kind} pairs hidden patches: scenario visually_identical "
                f"only, got {self.scenario}"
            )
        if self.split != "all" and self.split not in allowed:
            raise ValueError(
                f"--split {self.split!r} is not a split of scenario {self.scenario!r}; "
                f"allowed: {', '.join((*allowed, 'all'))}"
            )
        if self.episodes is not None and len(self.splits) > 1:
            raise ValueError(
                "--episodes needs a single --split (the preset sizes every split of 'all')"
            )
        if self.repeats is not None and "edge_case" not in self.splits:
            raise ValueError("--repeats applies to --split edge_case only")
        self.protocol  # noqa: B018 - validates the push bounds now, before any work
        check_writable_dir(self.out, "--out")
        if self.summary_json is not None:
            check_writable(self.summary_json, "--summary-json")

    @property
    def kind(self) -> str:
        """The push protocol: --protocol, else the preset's default."""
        return self.push_protocol or PRESET_KINDS.get(self.preset, "straight")

    @property
    def splits(self) -> tuple[str, ...]:
        allowed = SCENARIO_SPLITS[self.scenario]
        return allowed if self.split == "all" else (self.split,)

    @property
    def protocol(self) -> PushProtocol:
        return PushProtocol(
            frames=self.frames,
            dir_angle=self.dir_angle,
            incidence=self.incidence,
            offset_frac=self.offset_frac,
            gap=(float(self.gap[0]), float(self.gap[1])),
            speed=(float(self.speed[0]), float(self.speed[1])),
        )

    @property
    def branch_protocol(self) -> BranchProtocol:
        return BranchProtocol(
            n=self.branches,
            horizon=self.branch_horizon,
            starts=tuple(int(b) for b in self.branch_starts),
            noise=(float(self.branch_noise[0]), float(self.branch_noise[1])),
        )

    def episodes_of(self, split: str) -> int:
        if self.episodes is not None:
            return self.episodes
        n = PRESETS[self.preset][self.scenario][split]
        if split == "edge_case":
            n = (self.repeats or n) * len(corner_patches())
        return n


PROG = "python -m envs.collect"


def collect(cfg: CollectConfig) -> int:
    """Collect every split of ``cfg`` (resuming finished shards), print the summary table."""
    summaries = []
    try:
        for split in cfg.splits:
            summary = collect_split(
                cfg.scenario,
                split,
                cfg.episodes_of(split),
                cfg.out,
                seed=cfg.seed,
                workers=cfg.workers,
                protocol=cfg.protocol,
                shard_size=cfg.shard_size,
                progress=cfg.progress,
                kind=cfg.kind,
                branches=cfg.branch_protocol,
            )
            summaries.append((split, summary))
    except RuntimeError as e:  # folder locked by another run, no valid push in max attempts
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1
    print(format_summary(summaries))
    if cfg.summary_json:
        write_json(
            cfg.summary_json,
            [
                {
                    "split": s,
                    "dir": str(m.out_dir),
                    "episodes": m.episodes,
                    "kept": m.kept,
                    "collected": m.collected,
                    "seconds": m.seconds,
                    "episodes_per_s": m.episodes_per_s if m.collected else None,
                    "bytes": m.bytes_on_disk,
                }
                for s, m in summaries
            ],
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    """CLI entry: collection (bad values: one line, exit 2; Ctrl-C: one line, exit 130) or
    the ``inspect`` / ``import-real`` subcommands."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "inspect":
        from worldmodel.data.inspection import add_inspect_arguments, run_inspect

        p = ArgumentParser(
            prog=f"{PROG} inspect", description="Check and summarise pushing datasets."
        )
        add_inspect_arguments(p)
        return run_inspect(p.parse_args(argv[1:]))
    if argv and argv[0] == "import-real":
        from worldmodel.data.importer import add_import_arguments, run_import

        p = ArgumentParser(
            prog=f"{PROG} import-real", description="Import real-robot trials (SPOTS layout)."
        )
        add_import_arguments(p)
        return run_import(p.parse_args(argv[1:]))
    cfg = parse_config(
        CollectConfig,
        argv,
        prog=PROG,
        description="Collect TactilePush-v0 pushing datasets (subcommands: inspect DIR, "
        "import-real SRC OUT; each has its own --help).",
    )
    # ValueError: bad arguments found late, or a folder holding another collection
    return run_cli(lambda: collect(cfg), PROG, user_errors=(ValueError,))


def format_summary(rows: list[tuple[str, ShardSummary]]) -> str:
    lines = [
        f"{'split':<12} {'episodes':>8} {'kept':>6} {'new':>6} {'s':>8} {'ep/s':>6} "
        f"{'MB':>8}  folder"
    ]
    for split, m in rows:
        rate = f"{m.episodes_per_s:6.2f}" if m.collected else "     -"
        lines.append(
            f"{split:<12} {m.episodes:>8} {m.kept:>6} {m.collected:>6} "
            f"{m.seconds:>8.1f} {rate} {m.bytes_on_disk / 1e6:>8.1f}  {m.out_dir}"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    # run the importable module, so workers unpickle envs.collect.EpisodeMaker, not __main__
    from envs.collect import main as _main

    sys.exit(_main())
