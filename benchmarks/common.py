"""Code shared by the closed-loop benchmarks (``push_to_goal``, ``ranking_accuracy``,
``fast_vs_exact``, ``bracket_study``).

The run config (``BenchConfig``; the push-to-goal CLI is generated from it) with its planning
budget (``PlannerOptions``: the option group every closed-loop script shares, and the one place
the benchmark's planner defaults live), the controller of each ``--predictor`` value
(``make_controller``), the env options and success rule of a suite's episodes
(``suite_run_settings``: the suite's own unless the command line sets them) and the paired
episodes of a scenario and suite (``make_tasks``). What a
``--predictor`` value names is ``benchmarks.arms``; the statistics are ``benchmarks.stats``; the
code version and machine of a run are ``benchmarks.provenance``.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal, NamedTuple

import gymnasium as gym

import envs  # registers TactilePush-v0 (and sets MUJOCO_GL before MuJoCo loads)
from benchmarks.arms import (
    BUILTIN,
    CEM_COUNTERPART,
    CHECKPOINTS,
    HOUSEHOLD_ARMS,
    MODEL_ARMS,
    ORACLES,
    PRIMITIVE_CONTINUATION,
    PRIMITIVE_HEADS,
    PRIMITIVE_ORACLES,
    TOUCH_FILTER_ARMS,
    VISION_ORACLES,
    check_predictor,
    head_arm,
    is_head,
    is_policy,
    is_primitive,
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
from controller.predictors import (
    TOUCH_HYPOTHESES,
    TOUCH_NOISE,
    OraclePredictor,
    WorldModelPredictor,
)
from controller.primitives import PrimitiveController
from controller.rl import PolicyController
from controller.safety import SafetyConfig
from controller.touch_filter import (
    GRID_STRENGTHS,
    Hypotheses,
    TouchFilterPredictor,
    patch_grid,
)
from core.cli import option
from core.devices import resolve_device
from core.patches import SEEN_PATCHES
from envs.occlusion import OcclusionConfig
from envs.tasks import SUCCESS_RULES, SuiteConfig, get_suite, sample_task
from worldmodel.models.dynamics import read_dynamics_meta

SCENARIOS = ("visually_identical", "household")
# Dynamics heads plan their 10-step lookahead with perturbations held 2 steps (the oracle's
# macro actions measured 0.85 vs 0.80 at r = 2 on tuning seeds; the heads were tuned so).
HEAD_ACTION_REPEAT = 2
# The default suites of each scenario: for the box, `turn`, where the information brackets
# leave room (docs/experiments/2026-12-15-bracket-study.md), and the occluded suite of issue 25,
# `turn-long-occluded` (turn-long's longer pushes, the camera hidden from the first contact,
# judged at the last step: the one whose primitive brackets leave touch >= 30 points,
# docs/experiments/2026-12-25-long-occluded-suite.md); short reachable pushes for household
# clusters. The reporting run (--full) also keeps `turn-occluded` (`turn`'s tasks hidden the
# same way, the occluded suite until 2026-12-25).
DEFAULT_SUITE = {"visually_identical": ("turn", "turn-long-occluded"), "household": ("reach",)}
FULL_SUITE = {"visually_identical": ("turn", "turn-occluded", "turn-long-occluded"),
              "household": ("reach",)}  # fmt: skip
# BenchConfig's occlusion options, in OcclusionConfig.from_args' order.
OCCLUSION_FIELDS = ("occlusion", "occlusion_steps", "occlusion_p", "occlusion_burst")
# Since issue 24 the default run plans over push primitives (controller.primitives): the oracle
# brackets on the simulator, SVG and SPOTS on their beliefs through the shipped dynamics heads
# (docs/experiments/2026-12-25-primitive-heads.md); the per-step CEM arms stay in --full.
DEFAULT_PREDICTORS = ["oracle-primitive", "oracle-primitive-blind", "heuristic", "random", "idle",
                      "svg-primitive", "spots-primitive"]  # fmt: skip
# The full run adds every bracket (the vision-only one for turn-occluded, and the brackets
# planned over push primitives), the ablations, the head arms planned over push primitives (and
# the learned touch filter's, vision-touch-primitive) and the shipped RL baselines (issue 11),
# each also with its taxels zeroed (does a policy use touch?).
RL_BASELINES = ["rl:tqc", "rl:sac", "rl:ppo"]
FULL_PREDICTORS = [
    "oracle", "oracle-blind", "oracle-mirror", "oracle-vision", "oracle-primitive",
    "oracle-primitive-blind", "oracle-primitive-vision", "oracle-primitive-touch", "heuristic",
    "random", "idle", "vision", "svg", "spots", "spots-anaesthetised", "svg-slip-guard",
    "vision-primitive", "svg-primitive", "spots-primitive", "spots-primitive-anaesthetised",
    "vision-touch-primitive", *RL_BASELINES,
    *(f"{p}+anaesthetised" for p in RL_BASELINES),
]  # fmt: skip
# The brackets that plan on a copy with another hidden friction patch (visually_identical only).
PATCH_BRACKETS = ("oracle-blind", "oracle-mirror", "oracle-vision", "oracle-vision-touch")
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
        help="task suites (envs.tasks.SUITES; each gives goals, a step budget, and its "
        "occlusion and success rule); default: turn and turn-long-occluded for "
        "visually_identical (--full: turn, turn-occluded, turn-long-occluded), "
        "reach for household",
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
    occlusion: Literal["none", "after_contact", "dropout"] | None = option(
        None,
        help="camera occlusion of the env (envs.occlusion): none, after_contact or dropout; "
        "replaces each suite's own",
        unset="default: the suite's, none but for turn-occluded's after_contact",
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
    touch_noise: float = option(
        TOUCH_NOISE,
        metavar="N",
        help="the touch bracket's taxel noise (oracle-vision-touch, oracle-primitive-touch: "
        "Gaussian, newtons per value, added to the felt taxels and assumed by its likelihood)",
    )
    touch_channels: Literal["all", "normal", "shear"] = option(
        "all",
        help="the taxel values the touch filters' likelihood reads (the touch bracket's and "
        "vision-touch-primitive's): all three per taxel, the normal force alone (a "
        "pressure-only pad) or the two shear forces",
    )
    touch_model: Path | None = option(
        None,
        help="the touch step model of the learned touch filter (vision-touch-primitive; "
        "benchmarks/train_touch.py --out)",
        unset="default: checkpoints/touch",
    )
    touch_hypotheses: Literal["grid", "all", "seen", "none"] = option(
        "grid",
        help="the learned touch filter's patch hypotheses: a grid of patch cells and "
        "strengths over the footprint (controller.touch_filter.patch_grid: 5 x 5 cells at "
        "strengths 0.5 and 1, and none), the ten named patches, the six its model was fitted "
        "on (the benchmark's corners are then read as their nearest seen patch), or none "
        "alone (the model's carry without patch inference: the control of the inference)",
    )
    touch_estimate: Literal["map", "mean"] = option(
        "map",
        help="the box pose the learned touch filter hands to the planner while the camera "
        "cannot see it: the most probable hypothesis' or the posterior mean",
    )
    touch_strengths: list[float] | None = option(
        None,
        metavar="S",
        help="with --touch-hypotheses grid: the patch strengths of the grid (each cell's "
        "patch effect scaled by S)",
        unset="default: 0.5 1",
    )
    touch_sigma: float | None = option(
        None,
        metavar="N",
        help="the learned touch filter's likelihood noise, newtons per taxel value",
        unset="default: the touch model's held-out RMS taxel error in contact",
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
    unseen_frames: Literal["hold", "filter", "predict"] = option(
        "hold",
        help="what the world models behind a dynamics head do with an occluded frame "
        "(controller.dynamics.UNSEEN_FRAMES): hold the last seen belief, filter the occluder's "
        "frame, or filter the model's own predicted frame with the live taxels",
    )
    head_carry: bool = option(
        True,
        help="dynamics heads under occlusion (DynamicsPredictor(carry=)): carry the head's own "
        "estimate of the object through the hidden frames as its vision pose; off: the last "
        "confident marker pose and its age, as the branch data records them (for heads whose "
        "world models were trained on occluded frames, with --unseen-frames filter)",
    )
    success_rule: Literal["reached", "final"] | None = option(
        None,
        help="episode success (envs.tasks.SUCCESS_RULES): reached = within the goal "
        "tolerances at any step (the episode ends there); final = after the whole budget, so "
        "the controller must stop the object at the goal itself; replaces each suite's own",
        unset="default: the suite's, reached but for turn-occluded's final",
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
            if not hidden:  # per-step CEM in place of primitives, no patch brackets
                swap = dict.fromkeys(CEM_COUNTERPART.get(p, p) for p in default)  # ordered set
                default = [p for p in swap if p not in PATCH_BRACKETS]
            self.predictor = default
            if self.scenario == ["household"]:  # the model arms on the household checkpoints
                swap = [HOUSEHOLD_ARMS.get(p, p) for p in self.predictor]
                self.predictor = [p for p in swap if p is not None]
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
        if self.touch_sigma is not None and not (math.isfinite(self.touch_sigma)
                                                 and self.touch_sigma > 0):  # fmt: skip
            raise ValueError(f"--touch-sigma must be a finite number > 0 (N), got "
                             f"{self.touch_sigma}")  # fmt: skip
        if self.touch_strengths is not None:
            if self.touch_hypotheses != "grid":
                raise ValueError("--touch-strengths sets the grid's strengths; it needs --touch-"
                                 f"hypotheses grid, not {self.touch_hypotheses!r}")  # fmt: skip
            if not self.touch_strengths or not all(
                math.isfinite(v) and v > 0 for v in self.touch_strengths
            ):
                raise ValueError(f"--touch-strengths must be finite numbers > 0, got "
                                 f"{self.touch_strengths}")  # fmt: skip
        if not (math.isfinite(self.touch_noise) and self.touch_noise > 0):
            raise ValueError(f"--touch-noise must be a finite number > 0 (N), got "
                             f"{self.touch_noise}")  # fmt: skip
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
                self.suite_settings(name)  # a bad occlusion setting: refused before any episode
        primitive = [p for p in self.predictor if is_primitive(p)]
        if primitive and self.scenario != ["visually_identical"]:
            raise ValueError(
                f"--predictor {' '.join(primitive)}: push primitives are laid out on the "
                f"visually identical box's faces; --scenario is {' '.join(self.scenario)}"
            )
        brackets = [p for p in self.predictor if p in PATCH_BRACKETS]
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
        """The suites run on ``scenario`` (``--suite``, or the scenario's default suites:
        ``FULL_SUITE``'s with ``--full``, else ``DEFAULT_SUITE``'s)."""
        if self.suite is not None:
            return list(self.suite)
        return list((FULL_SUITE if self.full else DEFAULT_SUITE)[scenario])

    def suites(self) -> list[str]:
        """Every suite of the run, once each, in the order of the (scenario, suite) groups."""
        return list(dict.fromkeys(su for sc in self.scenario for su in self.suites_for(sc)))

    def suite_settings(self, suite: str) -> SuiteRunSettings:
        """The env options and success rule of ``suite``'s episodes in this run
        (``suite_run_settings`` with this config's occlusion options and rule)."""
        given = {n: getattr(self, n) for n in OCCLUSION_FIELDS}
        return suite_run_settings(suite, **given, success_rule=self.success_rule)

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

    def env_kwargs(self, suite: str | None = None) -> dict:
        """The env options (``TactilePush-v0`` keyword arguments: the occlusion, with the
        env's defaults filled in; {} without) of ``suite``'s episodes; None: of every suite of
        the run, which must agree (ValueError naming them otherwise)."""
        if suite is not None:
            return self.suite_settings(suite).env_kwargs
        kw = {su: self.suite_settings(su).env_kwargs for su in self.suites()}
        first = next(iter(kw.values()))
        if any(k != first for k in kw.values()):
            raise ValueError(
                f"the suites {', '.join(kw)} run with different env options ({kw}); "
                "ask for one suite's: env_kwargs(suite)"
            )
        return first

    def run_config(self) -> dict:
        """The fields that decide the episodes (JSON-ready), i.e. all but outputs/workers.

        The occlusion fields and the success rule only when they change what some suite of
        the run would do by itself (the suite, in the config, decides the rest), so the cache
        keys of runs from before the options, and of runs that leave them to the suites, stay
        as they were."""
        skip = {"workers", "json", "csv", "plots", "gif", "cache_dir"}
        suites = {su: get_suite(su) for su in self.suites()}
        runs = {su: self.suite_settings(su) for su in suites}
        if all(runs[su].env_kwargs == s.env_kwargs() for su, s in suites.items()):
            skip.update(OCCLUSION_FIELDS)
        if all(runs[su].success_rule == s.success_rule for su, s in suites.items()):
            skip.add("success_rule")
        if self.approach_weight == 1.0:  # the default: cache keys as before the option
            skip.add("approach_weight")
        if self.pessimism == 0.0:  # the default: cache keys as before the option
            skip.add("pessimism")
        if self.touch_noise == TOUCH_NOISE:  # the default: cache keys as before the option
            skip.add("touch_noise")
        if self.touch_channels == "all":  # the default
            skip.add("touch_channels")
        if self.touch_model is None:  # the default (the model's files key the arm's episodes)
            skip.add("touch_model")
        if self.touch_sigma is None:  # the default
            skip.add("touch_sigma")
        if self.touch_strengths is None:  # the default
            skip.add("touch_strengths")
        if self.touch_estimate == "map":  # the default
            skip.add("touch_estimate")
        if self.touch_hypotheses == "grid":  # the default (code changes key the cache anyway)
            skip.add("touch_hypotheses")
        if self.occluded_pose == "predictor":  # the default (code changes key the cache anyway)
            skip.add("occluded_pose")
        if self.unseen_frames == "hold":  # the default
            skip.add("unseen_frames")
        if self.head_carry:  # the default
            skip.add("head_carry")
        # JSON-ready: a path as its string (the cache key read it so already)
        return {k: str(v) if isinstance(v, Path) else v
                for k, v in asdict(self).items() if k not in skip}  # fmt: skip


class SuiteRunSettings(NamedTuple):
    """How a suite's episodes run: ``env_kwargs`` (the ``TactilePush-v0`` options: its
    occlusion, {} for none), ``success_rule`` (``envs.tasks.SUCCESS_RULES``) and
    ``override``: one line saying which of the suite's own settings the command line replaced
    (None when it replaced none)."""

    env_kwargs: dict
    success_rule: str
    override: str | None


def suite_run_settings(
    suite: str | SuiteConfig,
    occlusion: str | None = None,
    occlusion_steps: int | None = None,
    occlusion_p: float | None = None,
    occlusion_burst: int | None = None,
    success_rule: str | None = None,
) -> SuiteRunSettings:
    """The env options and success rule of ``suite``'s episodes: the suite's own
    (``SuiteConfig.occlusion``, ``occlusion_steps``, ``success_rule``) unless the command line
    sets them (None = not set).

    Any occlusion option given replaces the suite's occlusion as a whole, the mode falling back
    to the suite's when only ``occlusion_steps`` / ``_p`` / ``_burst`` are given (``--suite
    turn-occluded --occlusion-steps 10``: after_contact for 10 frames). A bad combination: the
    env's ValueError naming it. ``override`` names what replaced a suite's non-default setting
    (an occlusion other than none, a rule other than reached), for the caller to print."""
    s = get_suite(suite)
    given = (occlusion, occlusion_steps, occlusion_p, occlusion_burst)
    own = s.env_kwargs()
    if all(v is None for v in given):
        kwargs = own
    else:
        mode = s.occlusion if occlusion is None else occlusion
        try:
            kwargs = OcclusionConfig.from_args(mode, *given[1:]).env_kwargs()
        except ValueError as e:
            if occlusion is not None:
                raise
            raise ValueError(f"{e} (occlusion {mode!r} is suite {s.name}'s)") from None
    rule = s.success_rule if success_rule is None else success_rule
    if rule not in SUCCESS_RULES:
        raise ValueError(f"success_rule={rule!r}; allowed: {SUCCESS_RULES}")
    notes = []
    if s.occlusion != "none" and kwargs != own:
        notes.append(f"occlusion {_occlusion_text(kwargs)} replaces the suite's "
                     f"{_occlusion_text(own)}")  # fmt: skip
    if s.success_rule != "reached" and rule != s.success_rule:
        notes.append(f"success rule {rule} replaces the suite's {s.success_rule}")
    override = f"suite {s.name}: the command line's {'; its '.join(notes)}" if notes else None
    return SuiteRunSettings(kwargs, rule, override)


def _occlusion_text(env_kwargs: dict) -> str:
    """'none', 'after_contact (occlusion_steps=None)', ...: env options in one phrase."""
    params = ", ".join(f"{k}={v}" for k, v in env_kwargs.items() if k != "occlusion")
    mode = env_kwargs.get("occlusion", "none")
    return f"{mode} ({params})" if params else mode


# ------------------------------------------------------------------------------ controllers
def head_world_models(head: Path) -> dict[str, Path]:
    """The checkpoints of the world models a head's belief blocks name (``world_model_dir`` of
    the recorded checkpoint: a shipped name such as "spots" or "occluded/spots", or a
    directory; heads recorded before the checkpoint was: the block's name)."""
    recorded = read_dynamics_meta(head).get("extra", {}).get("world_models", {})
    return {
        name: world_model_dir(rec["checkpoint"] if isinstance(rec, dict) else name)
        for name, rec in recorded.items()
    }


def primitive_continuation(spec: str) -> Path | None:
    """The head that continues a primitive head arm's chained rollouts after the first chunk
    (``PRIMITIVE_CONTINUATION``), None for other arms and for the continuation's own arm."""
    if spec not in PRIMITIVE_HEADS:
        return None
    cont = head_arm(PRIMITIVE_CONTINUATION)[0]
    return None if head_arm(spec)[0] == cont else cont


# --touch-hypotheses' named sets ("none" first either way; "grid" is touch_filter_hypotheses').
TOUCH_FILTER_HYPOTHESES = {
    "all": TOUCH_HYPOTHESES,
    "seen": tuple(p for p in TOUCH_HYPOTHESES if p in SEEN_PATCHES),
    "none": ("none",),
}


def touch_filter_hypotheses(cfg: BenchConfig) -> tuple[str, ...] | Hypotheses:
    """The learned touch filter's hypotheses for ``--touch-hypotheses``: the named sets, or the
    grid at ``--touch-strengths`` (default ``GRID_STRENGTHS``)."""
    if cfg.touch_hypotheses == "grid":
        return patch_grid(strengths=tuple(cfg.touch_strengths or GRID_STRENGTHS))
    return TOUCH_FILTER_HYPOTHESES[cfg.touch_hypotheses]


def touch_model_dir(spec: str, cfg: BenchConfig) -> Path:
    """The touch step model of a learned touch filter arm (``TOUCH_FILTER_ARMS``):
    ``--touch-model`` or the shipped one."""
    return cfg.touch_model if cfg.touch_model is not None else CHECKPOINTS / TOUCH_FILTER_ARMS[spec]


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
    if spec in PRIMITIVE_ORACLES:
        belief, vision_only = PRIMITIVE_ORACLES[spec]
        pred = OraclePredictor(belief=belief, vision_only=vision_only,
                               touch_noise=cfg.touch_noise, seed=seed,
                               touch_channels=cfg.touch_channels)  # fmt: skip
        return PrimitiveController(pred, name=spec)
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
            touch_noise=cfg.touch_noise,
            seed=seed,
            touch_channels=cfg.touch_channels,
        )
        ctrl = MPCController(pred, mpc, seed=seed)
        ctrl.name = spec
        return ctrl
    if spec in TOUCH_FILTER_ARMS:
        pred = TouchFilterPredictor(head_arm(spec)[0], touch_model_dir(spec, cfg),
                                    sigma=cfg.touch_sigma, touch_channels=cfg.touch_channels,
                                    hypotheses=touch_filter_hypotheses(cfg),
                                    estimate=cfg.touch_estimate,
                                    device=cfg.device, chain=True,
                                    continuation=primitive_continuation(spec))  # fmt: skip
        pred.name = spec
        return PrimitiveController(pred, name=spec)
    if is_head(spec):
        head, anaesthetised, head_kw = head_arm(spec)
        pred = DynamicsPredictor(head, head_world_models(head), anaesthetised, cfg.device,
                                 carry=cfg.head_carry, unseen=cfg.unseen_frames,
                                 chain=spec in PRIMITIVE_HEADS,
                                 continuation=primitive_continuation(spec))  # fmt: skip
        pred.name = label(spec)
        if spec in PRIMITIVE_HEADS:
            return PrimitiveController(pred, name=spec)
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
    env_kwargs: further ``TactilePush-v0`` options (a suite's occlusion: ``suite_run_settings``).
    """
    kw = dict(env_kwargs or {})
    key = (scenario, object_set, tuple(sorted(kw.items())))
    if key not in _ENVS:
        _ENVS[key] = gym.make("TactilePush-v0", scenario=scenario, object_set=object_set, **kw)
    return _ENVS[key]


def make_tasks(scenario: str, suite: str, cfg: BenchConfig) -> list[dict]:
    """The paired episodes of a scenario and suite: seed, patch, reachable goal and step
    budget of each (``--max-steps`` overrides the suite's budget), and the env options and
    success rule they run with (``cfg.suite_settings``: the workers read them from the job).
    """
    settings = cfg.suite_settings(suite)
    # the episodes' own env: sampling ignores the occlusion (visual only), one env per group
    env = get_env(scenario, cfg.object_set, settings.env_kwargs)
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
                "env_kwargs": dict(settings.env_kwargs),
                "success_rule": settings.success_rule,
            }
        )
    return tasks


def group_name(scenario: str, suite: str) -> str:
    """Key of a (scenario, suite) block of paired episodes in tables and JSON."""
    return f"{scenario}/{suite}"
