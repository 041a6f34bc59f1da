"""Push-to-goal task suites: named distributions of reachable goals, each with its step budget.

A task is a set of reset options (start pose, fingertip start, hidden patch or object cluster,
goal) plus a step budget. Goals are reachable by construction: from the sampled start a
scripted straight push (constant direction toward the object with a sideways component,
constant speed) is simulated and the object's final pose becomes the goal; rejection sampling
keeps pushes whose outcome matches the suite (travel, rotation, distance). The benchmark, the
goal-conditioned env (``TactilePushGoal-v0``) and RL training draw from the same suites, so
training and evaluation tasks come from one distribution.

    from envs.tasks import sample_task
    task = sample_task(env, "reach", seed=0, friction_patch="corner_fl")
    obs, info = env.reset(options=task.options)      # then at most task.budget steps

A suite may also fix how its episodes are watched and judged: its camera occlusion
(``occlusion``, ``occlusion_steps``: the env's options, ``envs.occlusion``) and its success rule
(``success_rule``, one of ``SUCCESS_RULES``). Sampling ignores both (occlusion is visual only),
so ``turn-occluded`` has exactly ``turn``'s tasks; the benchmarks build the env and run the
episodes with them (``benchmarks.common.suite_run_settings``).

Suites are registered by name (``SUITES``, ``register_suite``); ``docs/envs.md`` tabulates them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from types import MappingProxyType
from typing import Any

import numpy as np

from envs.occlusion import OcclusionConfig

__all__ = [
    "SUCCESS_RULES",
    "SUITES",
    "SuiteConfig",
    "Task",
    "get_suite",
    "register_suite",
    "sample_task",
]

# How an episode is judged (``controller.loop.run_episode(success_rule=)``; defined here, the
# lowest layer that names it, because a suite carries its rule). "reached": success once the
# object is within the goal tolerances at any step (the episode then ends: the env's report
# tells the controller it is done). "final": the episode runs its whole budget and success is
# judged on the last step only, so a controller must know where the object is to stop it there
# (as Fetch/robosuite report success at the last step). Under occlusion only "final" asks a
# controller for what the camera no longer gives.
SUCCESS_RULES = ("reached", "final")


@dataclass(frozen=True)
class SuiteConfig:
    """One task distribution.

    | field | unit | meaning |
    |---|---|---|
    | ``name`` | | the suite's name (``--suite``) |
    | ``scenario`` | | the env scenario the suite is for (None: any) |
    | ``push_steps`` | steps | (lo, hi) length of the scripted push, uniform |
    | ``speed`` | action units | push speed (fraction of ``max_speed``) |
    | ``max_lateral`` | action units | sideways component, uniform in +-max_lateral |
    | ``min_travel`` | m | the object must move at least this far |
    | ``max_distance`` | m | ... and end at most this far from its start |
    | ``min_yaw_change`` | deg | ... and turn at least this much |
    | ``budget`` | steps | step budget of a task (None: from ``budget_factor``) |
    | ``budget_factor`` | 1 | budget = ceil(factor x push steps) when ``budget`` is None |
    | ``max_tries`` | | rejection-sampling attempts before giving up |
    | ``occlusion`` | | camera occlusion of its episodes (``envs.occlusion.OCCLUSION_MODES``) |
    | ``occlusion_steps`` | frames | after_contact: frames hidden (None: to the episode's end) |
    | ``success_rule`` | | how its episodes are judged (``SUCCESS_RULES``) |
    | ``description`` | | one line for the docs and ``--help`` |

    The last three do not change the tasks (``sample_task`` ignores them): they are how the
    benchmarks run the episodes (``env_kwargs()``, ``success_rule``).
    """

    name: str
    scenario: str | None = None
    push_steps: tuple[int, int] = (15, 30)
    speed: float = 0.8
    max_lateral: float = 0.3
    min_travel: float = 0.03
    max_distance: float = math.inf
    min_yaw_change: float = 0.0
    budget: int | None = 80
    budget_factor: float = 2.0
    max_tries: int = 20
    occlusion: str = "none"
    occlusion_steps: int | None = None
    success_rule: str = "reached"
    description: str = ""

    def __post_init__(self) -> None:
        lo, hi = self.push_steps
        if not (isinstance(lo, int) and isinstance(hi, int) and 1 <= lo <= hi):
            raise ValueError(f"push_steps={self.push_steps!r}; need integers 1 <= lo <= hi")
        if not 0 < self.speed <= 1:
            raise ValueError(f"speed={self.speed!r}; allowed: (0, 1] (fraction of max_speed)")
        if not 0 <= self.max_lateral <= 1:
            raise ValueError(f"max_lateral={self.max_lateral!r}; allowed: [0, 1]")
        if not 0 <= self.min_travel < self.max_distance:
            raise ValueError(
                f"min_travel={self.min_travel!r}, max_distance={self.max_distance!r}; "
                "need 0 <= min_travel < max_distance"
            )
        if not 0 <= self.min_yaw_change < 180:
            raise ValueError(f"min_yaw_change={self.min_yaw_change!r}; allowed: [0, 180) deg")
        if self.budget is not None and self.budget < 1:
            raise ValueError(f"budget={self.budget!r}; must be >= 1 (or None)")
        if not self.budget_factor >= 1:
            raise ValueError(f"budget_factor={self.budget_factor!r}; must be >= 1")
        if self.max_tries < 1:
            raise ValueError(f"max_tries={self.max_tries!r}; must be >= 1")
        self.env_kwargs()  # a bad occlusion: envs.occlusion's ValueError naming the value
        if self.success_rule not in SUCCESS_RULES:
            raise ValueError(f"success_rule={self.success_rule!r}; allowed: {SUCCESS_RULES}")

    def env_kwargs(self) -> dict:
        """The ``TactilePush-v0`` options of the suite's episodes: its occlusion ({} for none)."""
        return OcclusionConfig.from_args(self.occlusion, self.occlusion_steps).env_kwargs()


@dataclass(frozen=True)
class Task:
    """One sampled task: ``options`` for ``env.reset(options=...)`` and its step ``budget``.

    ``push_steps``, ``distance`` (m) and ``yaw_change`` (deg, signed) describe the scripted
    push that made the goal (``meta["action"]``: its constant action); ``seed`` is the seed it
    was sampled from."""

    suite: str
    seed: int
    options: Mapping[str, Any]
    budget: int
    push_steps: int
    distance: float
    yaw_change: float
    meta: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        return {**d, "options": dict(self.options), "meta": dict(self.meta)}


_SUITES: dict[str, SuiteConfig] = {}
SUITES: Mapping[str, SuiteConfig] = MappingProxyType(_SUITES)


def register_suite(cfg: SuiteConfig, replace: bool = False) -> SuiteConfig:
    """Add a suite to the registry (``replace=True`` to redefine one)."""
    if cfg.name in _SUITES and not replace:
        raise ValueError(f"suite {cfg.name!r} is already registered (pass replace=True)")
    _SUITES[cfg.name] = cfg
    return cfg


def get_suite(suite: str | SuiteConfig) -> SuiteConfig:
    """A suite by name (or the config itself); unknown names list the known ones."""
    if isinstance(suite, SuiteConfig):
        return suite
    if suite not in _SUITES:
        raise ValueError(f"suite={suite!r}; allowed: {', '.join(sorted(_SUITES))}")
    return _SUITES[suite]


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _ray_extent(half: tuple[float, float], yaw: float, direction: np.ndarray) -> float:
    """Distance from the centre of a yawed rectangle to its boundary along a unit direction."""
    c, s = math.cos(yaw), math.sin(yaw)
    d = np.array([c * direction[0] + s * direction[1], -s * direction[0] + c * direction[1]])
    return float(min(half[0] / max(abs(d[0]), 1e-9), half[1] / max(abs(d[1]), 1e-9)))


FINGER_RADIUS = 0.012  # m, the pad's half width seen from the object (start_gap placement)


def sample_task(
    env,
    suite: str | SuiteConfig,
    seed: int,
    friction_patch: str | None = None,
    start_gap: float | None = None,
) -> Task:
    """Sample a reachable task of ``suite`` from ``seed`` (deterministic).

    The env (wrapped or not) samples a start from a derived seed (object pose, fingertip just
    behind it, patch or cluster); the env is reset to exactly that start through reset options,
    the scripted push runs from there and the final object pose becomes the goal, so replaying
    the push after ``env.reset(options=task.options)`` reaches the goal. Attempts whose
    outcome misses the suite's travel / distance / rotation bounds, or whose episode ends
    early, are retried with derived seeds (``max_tries``).
    ``friction_patch`` fixes the hidden patch (visually identical box). ``start_gap`` puts the
    fingertip this far (m) behind the object's face on the push line instead of the env's own
    start (short episodes for tests). The env is left in the state after the scripted push:
    reset it with ``task.options`` before running a controller.
    """
    cfg = get_suite(suite)
    base = env.unwrapped
    scenario = getattr(base, "scenario", None)
    if cfg.scenario is not None and scenario != cfg.scenario:
        raise ValueError(
            f"suite {cfg.name!r} is for scenario {cfg.scenario!r}, the env is {scenario!r}"
        )
    # the cluster is part of the task where the scenario samples one (household)
    takes_objects = "objects" in getattr(base.scene, "reset_options", ())
    rng = np.random.default_rng(seed)
    reasons: dict[str, int] = {}
    for attempt in range(cfg.max_tries):
        opts = {"friction_patch": friction_patch} if friction_patch else None
        obs, info = env.reset(seed=seed + 100_003 * attempt, options=opts)
        start = np.asarray(info["object_pose"], dtype=np.float64).copy()
        ee = np.asarray(obs["ee_pose"][:2], dtype=np.float64).copy()
        d = start[:2] - ee
        u_dir = d / max(float(np.linalg.norm(d)), 1e-9)
        if start_gap is not None:
            fp = base.scene.footprint(info.get("objects", base.scene.object_ids)[0])
            ext = fp.radius if fp.half is None else _ray_extent(fp.half, float(start[2]), -u_dir)
            ee = start[:2] - (ext + FINGER_RADIUS + start_gap) * u_dir
        # The measured fingertip can sit a rounding error outside the workspace box that reset
        # options are checked against: clip it onto the box.
        (x0, x1), (y0, y1) = base.limits.ee_workspace
        ee = np.clip(ee, [x0, y0], [x1, y1])
        # Push from the state that reset(options=task.options) gives, not from the sampled
        # reset (its arm posture differs in the last digits, and a push with a hidden patch
        # amplifies that to degrees): the goal is then exactly reachable by this push.
        start_opts: dict[str, Any] = {"object_pose": start.tolist(), "ee_start": ee.tolist()}
        if "friction_patch" in info:
            start_opts["friction_patch"] = info["friction_patch"]
        if takes_objects:
            start_opts["objects"] = list(info["objects"])
        try:
            obs, info = env.reset(seed=seed, options=start_opts)
        except ValueError:  # e.g. a household cluster that does not fit around this start
            reasons["start refused"] = reasons.get("start refused", 0) + 1
            continue
        perp = np.array([-u_dir[1], u_dir[0]])
        lat = rng.uniform(-cfg.max_lateral, cfg.max_lateral)
        u = u_dir + lat * perp
        u = cfg.speed * u / np.linalg.norm(u)
        n = int(rng.integers(cfg.push_steps[0], cfg.push_steps[1] + 1))
        ended = False
        for _ in range(n):
            obs, _, term, trunc, info = env.step(u.astype(np.float32))
            if term or trunc:
                ended = True
                break
        goal = np.asarray(info["object_pose"], dtype=np.float64)
        dist = float(np.linalg.norm(goal[:2] - start[:2]))
        dyaw = _wrap_deg(math.degrees(goal[2] - start[2]))
        why = (
            "episode ended"
            if ended
            else "too short"
            if dist < cfg.min_travel
            else "too far"
            if dist > cfg.max_distance
            else "too little rotation"
            if abs(dyaw) < cfg.min_yaw_change
            else None
        )
        if why is not None:
            reasons[why] = reasons.get(why, 0) + 1
            continue
        options = {**start_opts, "goal": goal.tolist()}
        budget = cfg.budget if cfg.budget is not None else math.ceil(cfg.budget_factor * n)
        return Task(
            suite=cfg.name,
            seed=int(seed),
            options=MappingProxyType(options),
            budget=int(budget),
            push_steps=n,
            distance=dist,
            yaw_change=dyaw,
            meta={"attempt": attempt, "action": u.astype(np.float32).tolist()},
        )
    raise RuntimeError(
        f"suite {cfg.name!r}: no scripted push from seed {seed} met its bounds in "
        f"{cfg.max_tries} tries ({', '.join(f'{k}: {v}' for k, v in sorted(reasons.items()))})"
    )


register_suite(
    SuiteConfig(
        name="reach",
        # as many tries as the turn suites: with a sticky corner patch a start's short pushes
        # may all stay under 3 cm (seed 86 with corner_bl failed 20 in a row); more tries only
        # change the tasks that used to fail
        max_tries=300,
        description="short pushes (3-7 cm, little rotation) within the env's 80-step limit",
    )
)
# The design study (docs/experiments/2026-12-15-bracket-study.md, tuning seeds 1000+) measured
# this suite's information brackets: oracle 19/24, blind 13/24 (A-C +25 points, McNemar p = 0.031),
# mirror 11/24; shorter pushes or smaller rotations left no gap.
register_suite(
    SuiteConfig(
        name="turn",
        scenario="visually_identical",
        push_steps=(40, 55),
        max_distance=0.10,
        min_yaw_change=35.0,
        budget=None,
        budget_factor=1.3,
        max_tries=300,
        description="long pushes that turn the box >= 35 deg within 10 cm; budget 1.3x the push",
    )
)
# Turning at full speed with no slack in the budget: the controller must push as fast as the
# scripted push did while the box turns, where the pad's shear/normal limit and contact binds.
register_suite(
    SuiteConfig(
        name="slip",
        scenario="visually_identical",
        push_steps=(32, 44),
        speed=1.0,
        max_lateral=0.5,
        max_distance=0.10,
        min_yaw_change=35.0,
        budget=None,
        budget_factor=1.0,
        max_tries=300,
        description="turning pushes at full speed, budget 1.0x the push: slip limits bind",
    )
)
# Longer turning pushes for the occluded suites (issue 25): the camera hidden from the first
# contact leaves 60-80 steps of the push unseen, so a controller without touch must carry the
# box's pose through a larger turn than on `turn` (the occlusion design study,
# docs/experiments/2026-12-24-occluded-suite-design.md).
register_suite(
    SuiteConfig(
        name="turn-long",
        scenario="visually_identical",
        push_steps=(60, 80),
        max_distance=0.15,
        min_yaw_change=60.0,
        budget=None,
        budget_factor=1.3,
        max_tries=300,
        description="longer pushes that turn the box >= 60 deg within 15 cm; budget 1.3x the push",
    )
)
# The occluded suite of issue 25 with longer unseen pushes: `turn-long`'s tasks hidden from the
# first contact to the end and judged at the last step, with the env's 80-step episode limit as
# the budget (turn-long's 1.3x budgets, 78-104 steps, are cut at 80 by the env's time limit in
# any case). Planned over push primitives the oracle reaches 0.95 on 20 tuning episodes and
# the vision-only bracket 0.25 (docs/experiments/2026-12-25-long-occluded-suite.md).
register_suite(
    replace(
        SUITES["turn-long"],
        name="turn-long-occluded",
        budget=80,
        occlusion="after_contact",
        occlusion_steps=None,
        success_rule="final",
        description="turn-long, with the camera hidden from the first contact to the end; "
        "success judged at the last of 80 steps",
    )
)
# The occluded suite of issue 25: `turn`'s tasks (the same distribution, so the same tasks for
# the same seeds and patches) with the camera hidden from the first contact to the end, judged
# at the last step: a controller must carry the box's pose through the unseen push and stop it
# at the goal itself (the design study, docs/experiments/2026-12-24-occluded-suite-design.md:
# oracle 0.80, vision-only bracket 0.70, the shipped heads 0.05-0.15 on 20 tuning episodes).
register_suite(
    replace(
        SUITES["turn"],
        name="turn-occluded",
        occlusion="after_contact",
        occlusion_steps=None,
        success_rule="final",
        description="turn, with the camera hidden from the first contact to the end; "
        "success judged at the last step",
    )
)
