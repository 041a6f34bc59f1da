"""Code shared by the closed-loop benchmarks (``push_to_goal``, ``ranking_accuracy``,
``fast_vs_exact``, ``bracket_study``).

The run config (``BenchConfig``; the push-to-goal CLI is generated from it) with its planning
budget (``PlannerOptions``: the option group every closed-loop script shares, and the one place
the benchmark's planner defaults live), the controller of each ``--predictor`` value
(``make_controller``) and the paired episodes of a scenario (``make_tasks``). What a
``--predictor`` value names is ``benchmarks.arms``; the statistics are ``benchmarks.stats``; the
code version and machine of a run are ``benchmarks.provenance``.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import gymnasium as gym

import envs  # registers TactilePush-v0 (and sets MUJOCO_GL before MuJoCo loads)
from benchmarks.arms import (
    BUILTIN,
    MODEL_ARMS,
    ORACLES,
    VISION_ORACLES,
    check_predictor,
    head_arm,
    is_head,
    is_policy,
    label,
    model_arm,
    plans,
    policy_arm,
    policy_dir,
    world_model_dir,
)
from controller import (
    HeuristicController,
    IdleController,
    MPCConfig,
    MPCController,
    RandomController,
)
from controller.costs import CostConfig
from controller.dynamics import DynamicsPredictor
from controller.planner_configs import (
    PLANNER_CONFIGS,
    PLANNERS,
    CEMConfig,
    MPPIConfig,
    PlannerConfig,
    RandomShootingConfig,
)
from controller.predictors import OraclePredictor, WorldModelPredictor
from controller.rl import PolicyController
from controller.safety import SafetyConfig
from core.cli import option
from core.devices import resolve_device
from envs.occlusion import OcclusionConfig
from envs.tasks import get_suite, sample_task
from worldmodel.models.dynamics import read_dynamics_meta

SCENARIOS = ("visually_identical", "household")
# Dynamics heads plan their 10-step lookahead with perturbations held 2 steps (the oracle's
# macro actions measured 0.85 vs 0.80 at r = 2 on tuning seeds; the heads were tuned so).
HEAD_ACTION_REPEAT = 2
# The default suite of each scenario: where the information brackets leave room (see
# docs/bracket-study.md) for the box; short reachable pushes for household clusters.
DEFAULT_SUITE = {"visually_identical": "turn", "household": "reach"}
DEFAULT_PREDICTORS = ["oracle", "oracle-blind", "heuristic", "random", "idle", "svg", "spots"]
# The full run adds the shipped RL baselines (issue 11) on the same paired episodes.
RL_BASELINES = ["rl:tqc", "rl:sac", "rl:ppo"]
FULL_PREDICTORS = [
    "oracle", "oracle-blind", "oracle-mirror", "heuristic", "random", "idle",
    "vision", "svg", "spots", "spots-anaesthetised", "svg-slip-guard", *RL_BASELINES,
]  # fmt: skip
# Episodes per scenario and suite: the default run, the reporting run (--full) and the smoke
# run (--quick, which also stops every episode after QUICK_MAX_STEPS control steps).
EPISODES = {"default": 10, "full": 100, "quick": 2}
QUICK_MAX_STEPS = 40
# The benchmark's candidates per planner iteration when --population is not given: the
# world-model arms plan with 64, the oracle brackets with the cheaper 24 (the default run),
# and the reporting run (--full) gives the oracles the models' 64; --quick runs every arm at 16.
# CEM refits on max(2, population // 6) elites (at least 2, so the elites' spread is defined);
# random shooting (oracle-rs, or --planner random_shooting) scores population x iterations
# sequences in its one round: the optimisers' budget without the optimiser.
DEFAULT_POPULATION = {"oracle": 24, "model": 64, "quick": 16}


def cem_elites(population: int) -> int:
    """The benchmark's CEM elites for a population: max(2, population // 6)."""
    return max(2, population // 6)


@dataclass
class PlannerOptions:
    """The closed-loop scripts' planning budget (their shared ``--planner``, ``--horizon``,
    ``--population`` and ``--iterations`` options); :meth:`config` is an arm's typed planner
    config. population None: the benchmark's default of the arm (``DEFAULT_POPULATION``)."""

    name: str = option("cem", flag="--planner", help="MPC planner", choices=PLANNERS)
    horizon: int = option(5, help="planning horizon (steps)")
    population: int | None = option(
        None,
        help="candidates per iteration",
        unset=f"default {DEFAULT_POPULATION['oracle']} oracle, {DEFAULT_POPULATION['model']} "
        f"models and full, quick {DEFAULT_POPULATION['quick']}",
    )
    iterations: int = option(2, help="planner iterations per step")
    action_repeat: int | None = option(
        None,
        help="the planner's sampled perturbations held this many steps (macro actions)",
        unset=f"default {HEAD_ACTION_REPEAT} for dynamics heads, 1 for the others",
    )

    def __post_init__(self) -> None:
        if self.name not in PLANNER_CONFIGS:
            raise ValueError(f"--planner {self.name!r}: allowed are {', '.join(PLANNERS)}")
        for name in ("horizon", "iterations", "action_repeat"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"--{name} must be >= 1, got {v}")

    def population_for(self, model: bool, full: bool = False, quick: bool = False) -> int:
        """Candidates per iteration of an arm: --population, else the default of a world-model
        arm (``model``) or an oracle, in the reporting (``full``) or smoke (``quick``) run."""
        if self.population is not None:
            return self.population
        if quick:
            return DEFAULT_POPULATION["quick"]
        return DEFAULT_POPULATION["model" if model or full else "oracle"]

    def config(
        self,
        model: bool,
        *,
        planner: str | None = None,
        full: bool = False,
        quick: bool = False,
        horizon: int | None = None,
        action_repeat: int = 1,
    ) -> PlannerConfig:
        """The typed planner config of an arm (``population_for``); planner: another planner
        than ``name`` (the oracle-rs arm's random shooting); horizon: the arm's own (a
        dynamics head plans its trained horizon) instead of ``--horizon``; action_repeat: the
        arm's default when ``--action-repeat`` is not given. Raises ValueError (the config's
        own checks) for a population that planner cannot run."""
        name = planner or self.name
        k = self.population_for(model, full, quick)
        h = horizon or self.horizon
        common = {"horizon": h, "action_repeat": self.action_repeat or action_repeat}
        if name == "random_shooting":
            return RandomShootingConfig(**common, population=k * self.iterations)
        if name == "cem":
            return CEMConfig(**common, population=k, elites=cem_elites(k),
                             iterations=self.iterations)  # fmt: skip
        return MPPIConfig(**common, population=k, iterations=self.iterations)


# ---------------------------------------------------------------------------------- config
@dataclass
class BenchConfig:
    """The push-to-goal run config: everything that decides which episodes run and how.

    The fields from ``predictor`` to ``device`` decide the episodes (they key the cache); the
    output paths and ``workers`` do not.
    """

    predictor: list[str] | None = option(
        None,
        help=f"any of {BUILTIN}, checkpoint directories, rl:<algo> or policy directories "
        "(default: oracle oracle-blind heuristic random idle; without the oracle-blind bracket "
        "when household is among the scenarios)",
        nargs="+",
    )
    scenario: list[Literal["visually_identical", "household"]] = option(
        default_factory=lambda: ["visually_identical"], help="scenarios", nargs="+"
    )
    patches: list[str] | None = option(
        None,
        help="visually_identical friction patches cycled over the episodes "
        "(default: the unseen corners)",
        nargs="+",
        choices=tuple(envs.FRICTION_PATCHES),
    )
    suite: list[str] | None = option(
        None,
        help="task suites (envs.tasks.SUITES; each gives goals and a step budget); default: "
        "turn for visually_identical, reach for household",
        nargs="+",
    )
    object_set: Literal["seen", "unseen"] = option("unseen", help="object set")
    episodes: int | None = option(
        None,
        help=f"per scenario and suite (default {EPISODES['default']}, full {EPISODES['full']}, "
        f"quick {EPISODES['quick']})",
    )
    seed: int = option(0, help="seed of the paired episodes")
    quick: bool = option(
        False,
        help=f"{EPISODES['quick']} episodes, {QUICK_MAX_STEPS} steps, population "
        f"{DEFAULT_POPULATION['quick']}",
    )
    full: bool = option(
        False,
        help=f"the reporting run: {EPISODES['full']} paired episodes, every bracket "
        "(oracle-mirror too), the oracle at the world-model MPC's sample budget (population "
        f"{DEFAULT_POPULATION['model']})",
    )
    max_steps: int | None = option(
        None,
        help=f"control steps per episode (default: the suite's budget; quick {QUICK_MAX_STEPS})",
    )
    occlusion: Literal["none", "after_contact", "dropout"] = option(
        "none",
        help="camera occlusion of the env (envs.occlusion): none, after_contact or dropout",
    )
    occlusion_steps: int | None = option(
        None, help="after_contact: occluded frames from the first contact (default: to the end)"
    )
    occlusion_p: float | None = option(
        None, help="dropout: probability per frame that a burst starts (env default 0.1)"
    )
    occlusion_burst: int | None = option(
        None, help="dropout: occluded frames per burst (env default 5)"
    )
    planner: PlannerOptions = option(
        default_factory=PlannerOptions,
        help="the MPC arms' planning budget (oracle-rs: random shooting at population x "
        "iterations).",
    )
    oracle_repeat: int = option(
        1,
        help="oracle brackets: each planned action held this many steps in the rollouts (a "
        "longer effective horizon, H x repeat)",
    )
    prior: Literal["heuristic", "policy", "none"] = option(
        "none",
        help="MPC prior policy: seed the planner with the heuristic's action, with an RL "
        "policy's rollout through the predictor (--prior-policy), or none",
    )
    prior_policy: str | None = option(
        None, help="the policy of --prior policy: rl:<algo> or a policy directory"
    )
    mode: Literal["exact", "fast"] = option(
        "fast",
        help="planning mode of checkpoints: fast (latent rollout, the pose-change readout on the "
        "observed pose; real time) or exact (a diagnostic: decoded images, pose from the "
        "markers, which the blurred predictions do not show)",
    )
    approach_weight: float = option(
        1.0,
        help="weight of the cost's model-independent approach shaping (controller.costs; 0 = "
        "the goal and taxel terms alone decide)",
    )
    pessimism: float = option(
        0.0,
        metavar="KAPPA",
        help="weight of the cost's ensemble-disagreement penalty (controller.costs, "
        "CostConfig.pessimism): KAPPA x the goal terms' weighting of the dynamics head's "
        "member std, |std xy| / pos_scale + std yaw / yaw_scale (0 = off; predictors without "
        "an ensemble are unaffected)",
    )
    occluded_pose: Literal["predictor", "camera"] = option(
        "predictor",
        help="the MPC cost's current object pose while the camera cannot see it "
        "(MPCConfig.occluded_pose): the predictor's own estimate, or the last confident camera "
        "pose (the behaviour before 2026-12-24)",
    )
    success_rule: Literal["reached", "final"] = option(
        "reached",
        help="episode success (controller.loop.SUCCESS_RULES): reached = within the goal "
        "tolerances at any step (the episode ends there); final = after the whole budget, so "
        "the controller must stop the object at the goal itself",
    )
    samples: int = option(1, help="latent samples per candidate (checkpoints)")
    device: str = option("cpu", help="torch device of checkpoint predictors (cpu, cuda:0, ...)")
    workers: int = option(min(2, os.cpu_count() or 1), help="episode worker processes")
    json: Path | None = option(None, help="write config, summary and episodes as JSON")
    csv: Path | None = option(None, help="write one row per episode as CSV")
    plots: Path | None = option(None, help="folder for push_to_goal.png")
    gif: Path | None = option(None, help="folder for one GIF per predictor (episode 0)")
    cache_dir: Path = option(
        Path("results/.cache/push_to_goal"),
        help="episode cache folder (one <key>.jsonl per run config and code version)",
    )

    def __post_init__(self) -> None:
        if self.quick and self.full:
            raise ValueError("--quick and --full exclude each other")
        if self.predictor is None:  # resolved once; a rebuilt config keeps the same list
            hidden = self.scenario == ["visually_identical"]
            default = FULL_PREDICTORS if self.full else DEFAULT_PREDICTORS
            brackets = ("oracle-blind", "oracle-mirror")
            self.predictor = default if hidden else [p for p in default if p not in brackets]
        self.predictor = [check_predictor(p) for p in self.predictor]
        if (self.prior == "policy") != (self.prior_policy is not None):
            raise ValueError(
                f"--prior {self.prior} --prior-policy {self.prior_policy}: a policy goes with "
                "--prior policy and only with it"
            )
        if self.prior_policy is not None:
            self.prior_policy = check_predictor(self.prior_policy, policy_only=True)
        if self.episodes is None:
            self.episodes = EPISODES["quick" if self.quick else "full" if self.full else "default"]
        if self.max_steps is None and self.quick:
            self.max_steps = QUICK_MAX_STEPS
        if not self.approach_weight >= 0:
            raise ValueError(f"--approach-weight must be >= 0, got {self.approach_weight}")
        if not (math.isfinite(self.pessimism) and self.pessimism >= 0):
            raise ValueError(f"--pessimism must be a finite number >= 0, got {self.pessimism}")
        for name in ("episodes", "workers", "max_steps", "samples", "oracle_repeat"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {v}")
        population = self.planner.population
        if population is not None:
            used = sorted(self.planners_used())
            need = max(PLANNER_CONFIGS[p].MIN_POPULATION for p in used)
            if population < need:
                verb = "needs" if len(used) == 1 else "need"
                raise ValueError(
                    f"--population {population}: allowed is an integer >= {need} "
                    f"({' and '.join(used)} {verb} >= {need}; omit it for the default)"
                )
        for spec in self.predictor:  # every planner config of the run checks itself now
            if plans(spec):
                self.planner_config(spec)
        for sc in self.scenario:
            for name in self.suites_for(sc):
                suite = get_suite(name)  # unknown names: ValueError listing the known ones
                if suite.scenario not in (None, sc):
                    raise ValueError(
                        f"--suite {name}: a {suite.scenario} suite; --scenario {sc} cannot run it"
                    )
        self.env_kwargs()  # a bad occlusion setting is refused before any episode runs
        brackets = [
            p for p in self.predictor if p in ("oracle-blind", "oracle-mirror", "oracle-vision")
        ]
        if brackets and self.scenario != ["visually_identical"]:
            raise ValueError(
                f"--predictor {' '.join(brackets)}: information brackets plan on a copy with "
                f"another hidden friction patch, a visually_identical option; --scenario is "
                f"{' '.join(self.scenario)}"
            )
        if self.patches is not None and "visually_identical" not in self.scenario:
            raise ValueError(
                f"--patches {' '.join(self.patches)}: friction patches are an option of the "
                f"visually_identical scenario; --scenario is {' '.join(self.scenario)}"
            )
        resolve_device(self.device)  # one message for every CLI of the project

    def suites_for(self, scenario: str) -> list[str]:
        """The suites run on ``scenario`` (``--suite``, or the scenario's default suite)."""
        return list(self.suite) if self.suite is not None else [DEFAULT_SUITE[scenario]]

    @property
    def patch_cycle(self) -> list[str]:
        """The patches cycled over visually_identical episodes (``--patches`` or the unseen
        corners); the config itself keeps what the user gave, so it can be rebuilt."""
        if self.patches is not None:
            return list(self.patches)
        return [p for p in envs.UNSEEN_PATCHES if p.startswith("corner")]

    def planners_used(self) -> set[str]:
        """The planners this run's predictors plan with."""
        used = set()
        for p in self.predictor:
            if p == "oracle-rs":
                used.add("random_shooting")
            elif plans(p):
                used.add(self.planner.name)
        return used or {self.planner.name}

    def planner_config(self, spec: str) -> PlannerConfig:
        """The typed planner config of an MPC arm: the oracle brackets at the oracles' budget
        (random shooting for oracle-rs), world models at the models' (``PlannerOptions``)."""
        rs = "random_shooting" if spec == "oracle-rs" else None
        head = is_head(spec)
        horizon = read_dynamics_meta(head_arm(spec)[0])["config"]["horizon"] if head else None
        return self.planner.config(
            spec not in ORACLES, planner=rs, full=self.full, quick=self.quick, horizon=horizon,
            action_repeat=HEAD_ACTION_REPEAT if head else 1,
        )  # fmt: skip

    def env_kwargs(self) -> dict:
        """The env options of the run (``TactilePush-v0`` keyword arguments): the occlusion
        settings with the env's defaults filled in, {} without occlusion (a bad combination:
        the env's ValueError naming it)."""
        names = ("occlusion", "occlusion_steps", "occlusion_p", "occlusion_burst")
        return OcclusionConfig.from_args(*(getattr(self, n) for n in names)).env_kwargs()

    def run_config(self) -> dict:
        """The fields that decide the episodes (JSON-ready), i.e. all but outputs/workers (the
        occlusion fields only when set, so the cache keys of unoccluded runs stay as they were).
        """
        skip = {"workers", "json", "csv", "plots", "gif", "cache_dir"}
        if not self.env_kwargs():
            skip |= {"occlusion", "occlusion_steps", "occlusion_p", "occlusion_burst"}
        if self.approach_weight == 1.0:  # the default: cache keys as before the option
            skip.add("approach_weight")
        if self.pessimism == 0.0:  # the default: cache keys as before the option
            skip.add("pessimism")
        if self.success_rule == "reached":  # the default: cache keys as before the option
            skip.add("success_rule")
        if self.occluded_pose == "predictor":  # the default (code changes key the cache anyway)
            skip.add("occluded_pose")
        return {k: v for k, v in asdict(self).items() if k not in skip}


# ------------------------------------------------------------------------------ controllers
def head_world_models(head: Path) -> dict[str, Path]:
    """The checkpoints of the world models a head's belief blocks name (``world_model_dir``)."""
    recorded = read_dynamics_meta(head).get("extra", {}).get("world_models", {})
    return {name: world_model_dir(name) for name in recorded}


def make_controller(spec: str, cfg: BenchConfig, seed: int, predictor=None):
    """A controller for a --predictor value. The safety filter and the cost take the env's
    limits (speed, dt, workspace, calibrated taxel limits) when the controller is reset.
    predictor: an already loaded ``worldmodel.inference.Predictor`` for a checkpoint spec."""
    prior = None if cfg.prior == "none" else cfg.prior
    shared_kw: dict = {"prior": prior, "occluded_pose": cfg.occluded_pose}  # every MPC arm's
    cost_kw = {} if cfg.approach_weight == 1.0 else {"approach_weight": cfg.approach_weight}
    if cfg.pessimism != 0.0:
        cost_kw["pessimism"] = cfg.pessimism
    if cost_kw:
        shared_kw["cost"] = CostConfig(**cost_kw)
    if prior == "policy":
        shared_kw["prior_policy"] = str(policy_dir(cfg.prior_policy))
    if is_policy(spec):
        d, anaesthetised = policy_arm(spec)
        return PolicyController(d, name=label(spec), anaesthetised=anaesthetised)
    if spec == "heuristic":
        return HeuristicController()
    if spec == "random":
        return RandomController(seed=seed)
    if spec == "idle":
        return IdleController()
    if spec in ORACLES:
        mpc = MPCConfig(
            planner=cfg.planner_config(spec),
            # Random shooting stays the pure "same budget, no optimiser, no prior" baseline.
            **(
                {"prior": None, "occluded_pose": cfg.occluded_pose}
                if spec == "oracle-rs"
                else shared_kw
            ),
        )
        beliefs = {"oracle-blind": "blind", "oracle-mirror": "mirror", **VISION_ORACLES}
        pred = OraclePredictor(
            belief=beliefs.get(spec, "true"),
            repeat=cfg.oracle_repeat,
            vision_only=spec in VISION_ORACLES,
        )
        ctrl = MPCController(pred, mpc, seed=seed)
        ctrl.name = spec
        return ctrl
    if is_head(spec):
        head, anaesthetised, head_kw = head_arm(spec)
        pred = DynamicsPredictor(head, head_world_models(head), anaesthetised, cfg.device)
        pred.name = label(spec)
        mpc = MPCConfig(planner=cfg.planner_config(spec), **shared_kw, **head_kw)
        ctrl = MPCController(pred, mpc, seed=seed)
        ctrl.name = pred.name
        return ctrl
    ckpt, pred_kw, mpc_kw = model_arm(spec)
    pred = WorldModelPredictor(
        predictor if predictor is not None else ckpt,
        mode=cfg.mode,
        n_samples=cfg.samples,
        seed=seed,
        device=cfg.device,
        **pred_kw,
    )
    if predictor is not None or spec in MODEL_ARMS:
        pred.name = spec if spec in MODEL_ARMS else f"{label(spec)}-{cfg.mode}"
    mpc_kw = dict(mpc_kw)
    if not mpc_kw.pop("taxel_terms", True):
        mpc_kw["cost"] = CostConfig(slip_weight=0.0, contact_weight=0.0, force_weight=0.0,
                                    **cost_kw)  # fmt: skip
        shared_kw.pop("cost", None)
        mpc_kw["safety"] = SafetyConfig(slip_constraints=False)
    mpc = MPCConfig(planner=cfg.planner_config(spec), **shared_kw, **mpc_kw)
    ctrl = MPCController(pred, mpc, seed=seed)
    ctrl.name = pred.name
    return ctrl


# ------------------------------------------------------------------------------- episodes
_ENVS: dict = {}


def get_env(scenario: str, object_set: str, env_kwargs: dict | None = None):
    """One env per (scenario, object set, env options) per process, reused across episodes.
    env_kwargs: further ``TactilePush-v0`` options (``BenchConfig.env_kwargs()``: occlusion)."""
    kw = dict(env_kwargs or {})
    key = (scenario, object_set, tuple(sorted(kw.items())))
    if key not in _ENVS:
        _ENVS[key] = gym.make("TactilePush-v0", scenario=scenario, object_set=object_set, **kw)
    return _ENVS[key]


def make_tasks(scenario: str, suite: str, cfg: BenchConfig) -> list[dict]:
    """The paired episodes of a scenario and suite: seed, patch, reachable goal and step
    budget of each (``--max-steps`` overrides the suite's budget)."""
    env = get_env(scenario, cfg.object_set, cfg.env_kwargs())
    cycle = cfg.patch_cycle
    tasks = []
    for i in range(cfg.episodes):
        seed = cfg.seed * 100_000 + i
        patch = cycle[i % len(cycle)] if scenario == "visually_identical" else None
        task = sample_task(env, suite, seed, friction_patch=patch)
        tasks.append(
            {
                "episode": i,
                "seed": seed,
                "patch": patch,
                "suite": suite,
                "task": dict(task.options),
                "budget": cfg.max_steps or task.budget,
                "yaw_change": task.yaw_change,
                "distance": task.distance,
            }
        )
    return tasks


def group_name(scenario: str, suite: str) -> str:
    """Key of a (scenario, suite) block of paired episodes in tables and JSON."""
    return f"{scenario}/{suite}"
