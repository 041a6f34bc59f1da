"""Code shared by the closed-loop benchmarks (``push_to_goal``, ``fast_vs_exact``).

The benchmark's run config (one dataclass, the push-to-goal CLI is generated from it), the
controllers for each ``--predictor`` value, the paired episodes of a scenario, the
statistics (scipy quantiles) and the code version that keys the episode cache.
"""

from __future__ import annotations

import math
import os
import subprocess
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from scipy import stats

from controller.planner_configs import PLANNER_CONFIGS, PlannerConfig, RandomShootingConfig
from core.cli import option
from core.io import sha256_bytes

os.environ.setdefault("MUJOCO_GL", "egl")

# Information brackets: the oracle plans on a simulator copy whose hidden patch is the true one
# ("oracle"), uniform friction ("oracle-blind") or the mirrored patch ("oracle-mirror").
ORACLES = ("oracle", "oracle-blind", "oracle-mirror", "oracle-rs")
# World-model MPC arms on the shipped checkpoints (checkpoints/<name>/, `make checkpoints`):
# arm -> (checkpoint, WorldModelPredictor options, MPCConfig options). The two control arms of
# the full run: SPOTS fed no-contact taxels (is it touch, or the belief's memory?) and SVG with
# a reactive slip guard on the observed taxels (touch as feedback rather than prediction).
MODEL_ARMS: dict[str, tuple[str, dict, dict]] = {
    "svg": ("svg", {}, {}),
    "spots": ("spots", {}, {}),
    "spots-anaesthetised": ("spots", {"anaesthetised": True}, {}),
    "svg-slip-guard": ("svg", {}, {"slip_guard": True}),
    # diagnostic: SPOTS' belief and pose readout with the taxel terms left out of the cost and
    # the filter (is touch helping through the dynamics, or through the slip costs?)
    "spots-no-touch-cost": ("spots", {}, {"taxel_terms": False}),
}
BUILTIN = (*ORACLES, "heuristic", "random", "idle", *MODEL_ARMS)
# A checkpoint directory with this suffix is that model anaesthetised (the control arm of any
# checkpoint, e.g. a tuning run's: runs/x/best+anaesthetised).
ANAESTHETISED = "+anaesthetised"
SCENARIOS = ("visually_identical", "household")
PLANNERS = ("cem", "mppi", "random_shooting")
# The smallest --population each planner runs with: CEM and MPPI keep the shifted plan as
# candidate 0 and need at least one sampled candidate besides it (their configs refuse
# population < 2, and CEM's elites = max(2, population // 6) must fit); random shooting
# scores population x iterations sequences, any number >= 1.
# The default suite of each scenario: where the information brackets leave room (see
# docs/bracket-study.md) for the box; short reachable pushes for household clusters.
DEFAULT_SUITE = {"visually_identical": "turn", "household": "reach"}
DEFAULT_PREDICTORS = ["oracle", "oracle-blind", "heuristic", "random", "idle", "svg", "spots"]
# The full run adds the shipped RL baselines (issue 11) on the same paired episodes.
RL_BASELINES = ["rl:tqc", "rl:sac", "rl:ppo"]
FULL_PREDICTORS = [
    "oracle", "oracle-blind", "oracle-mirror", "heuristic", "random", "idle",
    "svg", "spots", "spots-anaesthetised", "svg-slip-guard", *RL_BASELINES,
]  # fmt: skip
# RL policies (controller.rl): --predictor rl:<name> is checkpoints/rl/<name>/, or any folder
# with policy.json + policy.safetensors.
RL_PREFIX = "rl:"
REPO = Path(__file__).resolve().parents[1]
CHECKPOINTS = REPO / "checkpoints"
RL_DIR = CHECKPOINTS / "rl"


def _unseen_corners() -> list[str]:
    import envs

    return [p for p in envs.UNSEEN_PATCHES if p.startswith("corner")]


def _patch_names() -> tuple[str, ...]:
    import envs

    return tuple(envs.FRICTION_PATCHES)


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
        choices=_patch_names(),
    )
    suite: list[str] | None = option(
        None,
        help="task suites (envs.tasks.SUITES; each gives goals and a step budget); default: "
        "turn for visually_identical, reach for household",
        nargs="+",
    )
    object_set: Literal["seen", "unseen"] = option("unseen", help="object set")
    episodes: int | None = option(
        None, help="per scenario and suite (default 10, full 100, quick 2)"
    )
    seed: int = option(0, help="seed of the paired episodes")
    quick: bool = option(False, help="2 episodes, 40 steps, population 16")
    full: bool = option(
        False,
        help="the reporting run: 100 paired episodes, every bracket (oracle-mirror too), the "
        "oracle at the world-model MPC's sample budget (population 64)",
    )
    max_steps: int | None = option(
        None, help="control steps per episode (default: the suite's budget; quick 40)"
    )
    planner: Literal["cem", "mppi", "random_shooting"] = option("cem", help="MPC planner")
    horizon: int = option(5, help="planning horizon (steps)")
    population: int | None = option(
        None, help="candidates per iteration (default 24 oracle, 64 models and full, quick 16)"
    )
    iterations: int = option(2, help="planner iterations per step")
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
        "observed pose; real time) or exact (decoded images, pose from the markers)",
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
            self.episodes = 2 if self.quick else 100 if self.full else 10
        if self.max_steps is None and self.quick:
            self.max_steps = 40
        if self.quick and self.population is None:
            self.population = 16
        names = ("episodes", "workers", "max_steps", "horizon", "iterations", "samples")
        for name in (*names, "oracle_repeat"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {v}")
        if self.population is not None:
            need = max(PLANNER_CONFIGS[p].MIN_POPULATION for p in self.planners_used())
            if self.population < need:
                used = sorted(self.planners_used())
                verb = "needs" if len(used) == 1 else "need"
                raise ValueError(
                    f"--population {self.population}: allowed is an integer >= {need} "
                    f"({' and '.join(used)} {verb} >= {need}; omit it for the default)"
                )
        from envs.tasks import get_suite

        for sc in self.scenario:
            for name in self.suites_for(sc):
                suite = get_suite(name)  # unknown names: ValueError listing the known ones
                if suite.scenario not in (None, sc):
                    raise ValueError(
                        f"--suite {name}: a {suite.scenario} suite; --scenario {sc} cannot run it"
                    )
        brackets = [p for p in self.predictor if p in ("oracle-blind", "oracle-mirror")]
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
        check_device(self.device)

    def suites_for(self, scenario: str) -> list[str]:
        """The suites run on ``scenario`` (``--suite``, or the scenario's default suite)."""
        return list(self.suite) if self.suite is not None else [DEFAULT_SUITE[scenario]]

    @property
    def patch_cycle(self) -> list[str]:
        """The patches cycled over visually_identical episodes (``--patches`` or the unseen
        corners); the config itself keeps what the user gave, so it can be rebuilt."""
        return list(self.patches) if self.patches is not None else _unseen_corners()

    def planners_used(self) -> set[str]:
        """The planners this run's predictors plan with."""
        used = set()
        for p in self.predictor:
            if p == "oracle-rs":
                used.add("random_shooting")
            elif p not in ("heuristic", "random", "idle") and not is_policy(p):
                used.add(self.planner)
        return used or {self.planner}

    def run_config(self) -> dict:
        """The fields that decide the episodes (JSON-ready), i.e. all but outputs/workers."""
        skip = {"workers", "json", "csv", "plots", "gif", "cache_dir"}
        return {k: v for k, v in asdict(self).items() if k not in skip}


def is_policy(spec: str) -> bool:
    """An RL policy spec (rl:<name> or a policy directory), not a world-model checkpoint."""
    return spec.startswith(RL_PREFIX) or (Path(spec) / "policy.json").is_file()


def policy_dir(spec: str) -> Path:
    """The directory of a policy spec."""
    return RL_DIR / spec[len(RL_PREFIX) :] if spec.startswith(RL_PREFIX) else Path(spec)


def check_predictor(spec: str, policy_only: bool = False) -> str:
    """A --predictor value: a built-in name, a checkpoint directory, rl:<name> (a policy in
    checkpoints/rl/) or a policy directory (else ValueError)."""
    if is_policy(spec) or policy_only:
        d = policy_dir(spec)
        if (d / "policy.json").is_file() and (d / "policy.safetensors").is_file():
            return spec if spec.startswith(RL_PREFIX) else str(d)
        shipped = sorted(p.parent.name for p in RL_DIR.glob("*/policy.json"))
        raise ValueError(
            f"policy {spec!r}: no policy.json + policy.safetensors in {d} (shipped: "
            f"{', '.join(RL_PREFIX + n for n in shipped) or 'none'}; or a policy directory)"
        )
    if spec in MODEL_ARMS:
        ckpt = arm_checkpoint(spec)
        if not (ckpt / "config.json").is_file():
            raise ValueError(
                f"--predictor {spec}: its shipped checkpoint {ckpt} is missing (rebuild it with "
                "`make checkpoints`, or pass a checkpoint directory)"
            )
        return spec
    if spec in BUILTIN:
        return spec
    base, suffix = (
        (spec[: -len(ANAESTHETISED)], ANAESTHETISED) if spec.endswith(ANAESTHETISED) else (spec, "")
    )
    p = Path(base)
    if p.is_dir() and (p / "config.json").exists():
        return str(p) + suffix
    raise ValueError(
        f"--predictor {spec!r}: not one of {', '.join(BUILTIN)} and not a checkpoint directory "
        f"(a folder with config.json + model.safetensors, optionally followed by {ANAESTHETISED})"
    )


def arm_checkpoint(spec: str) -> Path:
    """The checkpoint directory of a world-model spec: a shipped arm's (``MODEL_ARMS``) or the
    directory itself (without an ``+anaesthetised`` suffix)."""
    return model_arm(spec)[0]


def model_arm(spec: str) -> tuple[Path, dict, dict]:
    """A world-model spec -> (checkpoint directory, WorldModelPredictor options, MPCConfig
    options): a shipped arm (``MODEL_ARMS``), ``DIR+anaesthetised`` or a checkpoint DIR."""
    if spec in MODEL_ARMS:
        name, pred_kw, mpc_kw = MODEL_ARMS[spec]
        return CHECKPOINTS / name, dict(pred_kw), dict(mpc_kw)
    if spec.endswith(ANAESTHETISED):
        return Path(spec[: -len(ANAESTHETISED)]), {"anaesthetised": True}, {}
    return Path(spec), {}, {}


def check_device(device: str) -> None:
    """Refuse a torch device this torch cannot use (``core.devices``: one message for
    every CLI of the project)."""
    from core.devices import resolve_device

    resolve_device(device)


def label(spec: str) -> str:
    """Short display name: built-ins as they are, checkpoints as parent/name ("spots/best")."""
    if spec in BUILTIN or spec.startswith(RL_PREFIX):
        return spec
    return "/".join(Path(spec).parts[-2:])


# ------------------------------------------------------------------------------ statistics
def wilson_interval(successes: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (z from scipy's normal quantile)."""
    if n == 0:
        return (0.0, 1.0)
    z = float(stats.norm.ppf(0.5 + level / 2))
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    # The bounds are exactly 0 at k = 0 and 1 at k = n; round-off must not put p outside.
    lo = 0.0 if successes == 0 else min(p, max(0.0, centre - half))
    hi = 1.0 if successes == n else max(p, min(1.0, centre + half))
    return (lo, hi)


def mean_ci(values, level: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high): Student-t interval of the mean (scipy's t quantile); nan bounds for
    fewer than 2 values."""
    x = np.asarray([v for v in values if v is not None], dtype=np.float64)
    if x.size == 0:
        return (float("nan"),) * 3
    m = float(x.mean())
    if x.size < 2:
        return (m, float("nan"), float("nan"))
    half = (
        float(stats.t.ppf(0.5 + level / 2, x.size - 1)) * float(x.std(ddof=1)) / math.sqrt(x.size)
    )
    return (m, m - half, m + half)


def summarise(episodes: list[dict]) -> dict:
    """Per-predictor summary of episode records (the JSON "summary" entry)."""
    n = len(episodes)
    k = sum(bool(e["success"]) for e in episodes)
    plan = np.concatenate([np.asarray(e["plan_ms"], dtype=np.float64) for e in episodes])
    pos = mean_ci([100 * e["pos_err_m"] for e in episodes])
    yaw = mean_ci([e["yaw_err_deg"] for e in episodes])
    return {
        "episodes": n,
        "success_rate": k / n if n else float("nan"),
        "success_ci": list(wilson_interval(k, n)),
        "pos_err_cm": pos[0],
        "pos_err_cm_ci": [pos[1], pos[2]],
        "yaw_err_deg": yaw[0],
        "yaw_err_deg_ci": [yaw[1], yaw[2]],
        "slip_per_episode": float(np.mean([e["slip_events"] for e in episodes])),
        "contact_losses_per_episode": float(
            np.mean([e.get("contact_losses", 0) for e in episodes])
        ),
        "filter_fallbacks": float(np.mean([e["filter_fallbacks"] for e in episodes])),
        "plan_ms_median": float(np.median(plan)) if plan.size else float("nan"),
        "plan_ms_p95": float(np.percentile(plan, 95)) if plan.size else float("nan"),
        "filter_interventions": float(np.mean([e["filter_interventions"] for e in episodes])),
        "steps": float(np.mean([e["steps"] for e in episodes])),
    }


# --------------------------------------------------------------------------- code version
# What decides the episodes besides the config and the checkpoints (hashed separately).
CODE_PATHS = ["envs", "controller", "worldmodel", "benchmarks", "pyproject.toml", "constraints.txt"]


def machine_info() -> dict:
    """Where timings were taken: the CPU's model name (/proc/cpuinfo on Linux, else what
    ``platform`` knows), its logical cores and torch's version. Plan and decision times from
    different CPUs are not comparable (the project's 2-core machines have differed by about
    2.5 times in decision time between days)."""
    import platform

    import torch

    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu or platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "torch": torch.__version__,
    }


def _git(repo: Path, *args: str) -> bytes:
    return subprocess.run(
        ["git", *args], cwd=repo, capture_output=True, check=True, timeout=30
    ).stdout


def _uncommitted(repo: Path) -> bytes:
    """The diff of the code paths against HEAD plus their untracked files (names + bytes)."""
    blob = bytearray(_git(repo, "diff", "HEAD", "--", *CODE_PATHS))
    untracked = _git(repo, "ls-files", "--others", "--exclude-standard", "-z", "--", *CODE_PATHS)
    for name in sorted(n for n in untracked.split(b"\0") if n):
        blob += name + b"\0"
        try:
            blob += (repo / name.decode()).read_bytes()
        except OSError:
            continue  # removed meanwhile
    return bytes(blob)


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"package:{version('spots-mpc')}"
    except PackageNotFoundError:
        return "package:unknown"


def code_version(repo: Path = REPO) -> str:
    """The code the episodes ran with (provenance): ``git:<commit>`` plus ``+dirty:<sha of the
    changes>`` when tracked or untracked files of the code paths differ from it;
    ``package:<version>`` when git (or the repository) is unavailable."""
    try:
        commit = _git(repo, "rev-parse", "HEAD").decode().strip()
        dirty = _uncommitted(repo)
    except (OSError, subprocess.SubprocessError):
        return _package_version()
    return f"git:{commit}" + (f"+dirty:{sha256_bytes(dirty)[:16]}" if dirty else "")


def code_key(repo: Path = REPO) -> str:
    """What the episode cache keys on: the git object ids of the code paths at HEAD plus the
    uncommitted changes to them. A commit that changes only docs, tests or the README keeps a
    long run's cached episodes (``code_version`` would not); checkpoints and policies are keyed
    by their own hashes. Falls back to the package version without git."""
    try:
        tree = _git(repo, "ls-tree", "HEAD", "--", *CODE_PATHS)
        dirty = _uncommitted(repo)
    except (OSError, subprocess.SubprocessError):
        return _package_version()
    digest = sha256_bytes(tree + b"\0" + dirty)[:16]
    return f"code:{digest}"


# ------------------------------------------------------------------------------ controllers
def planner_config(cfg: BenchConfig, planner: str, model: bool) -> PlannerConfig:
    # The default run's oracle is the cheaper K=24; --full gives it the models' budget.
    population = cfg.population or (64 if model or cfg.full else 24)
    if planner == "random_shooting":
        return RandomShootingConfig(horizon=cfg.horizon, population=population * cfg.iterations)
    kw = {"horizon": cfg.horizon, "population": population, "iterations": cfg.iterations}
    if planner == "cem":
        kw["elites"] = max(2, population // 6)
    return PLANNER_CONFIGS[planner](**kw)


def make_controller(spec: str, cfg: BenchConfig, seed: int, predictor=None):
    """A controller for a --predictor value. The safety filter and the cost take the env's
    limits (speed, dt, workspace, calibrated taxel limits) when the controller is reset.
    predictor: an already loaded ``worldmodel.inference.Predictor`` for a checkpoint spec."""
    from controller import (
        HeuristicController,
        IdleController,
        MPCConfig,
        MPCController,
        RandomController,
    )
    from controller.predictors import OraclePredictor, WorldModelPredictor

    prior = None if cfg.prior == "none" else cfg.prior
    prior_kw = {"prior": prior}
    if prior == "policy":
        prior_kw["prior_policy"] = str(policy_dir(cfg.prior_policy))
    if is_policy(spec):
        from controller.rl import PolicyController

        return PolicyController(policy_dir(spec), name=label(spec))
    if spec == "heuristic":
        return HeuristicController()
    if spec == "random":
        return RandomController(seed=seed)
    if spec == "idle":
        return IdleController()
    if spec in ORACLES:
        planner = "random_shooting" if spec == "oracle-rs" else cfg.planner
        mpc = MPCConfig(
            planner=planner_config(cfg, planner, False),
            # Random shooting stays the pure "same budget, no optimiser, no prior" baseline.
            **({"prior": None} if spec == "oracle-rs" else prior_kw),
        )
        belief = {"oracle-blind": "blind", "oracle-mirror": "mirror"}.get(spec, "true")
        ctrl = MPCController(
            OraclePredictor(belief=belief, repeat=cfg.oracle_repeat), mpc, seed=seed
        )
        ctrl.name = spec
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
        from controller.costs import CostConfig
        from controller.safety import SafetyConfig

        mpc_kw["cost"] = CostConfig(slip_weight=0.0, contact_weight=0.0, force_weight=0.0)
        mpc_kw["safety"] = SafetyConfig(slip_constraints=False)
    mpc = MPCConfig(
        planner=planner_config(cfg, cfg.planner, True),
        **prior_kw,
        **mpc_kw,
    )
    ctrl = MPCController(pred, mpc, seed=seed)
    ctrl.name = pred.name
    return ctrl


# ------------------------------------------------------------------------------- episodes
_ENVS: dict = {}


def get_env(scenario: str, object_set: str):
    """One env per (scenario, object set) per process, reused across episodes."""
    import gymnasium as gym

    import envs  # noqa: F401 - registers TactilePush-v0

    key = (scenario, object_set)
    if key not in _ENVS:
        _ENVS[key] = gym.make("TactilePush-v0", scenario=scenario, object_set=object_set)
    return _ENVS[key]


def make_tasks(scenario: str, suite: str, cfg: BenchConfig) -> list[dict]:
    """The paired episodes of a scenario and suite: seed, patch, reachable goal and step
    budget of each (``--max-steps`` overrides the suite's budget)."""
    from envs.tasks import sample_task

    env = get_env(scenario, cfg.object_set)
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


def mcnemar(a: list[bool], b: list[bool]) -> dict:
    """Exact McNemar test of two predictors' successes on the same paired episodes: the
    discordant pairs (a only, b only) against a fair coin, two-sided (scipy's binomtest).
    Returns {"n", "a_only", "b_only", "p_value"}; p = 1 without discordant pairs."""
    from scipy.stats import binomtest

    if len(a) != len(b):
        raise ValueError(f"paired test needs equal lengths, got {len(a)} and {len(b)}")
    a_only = sum(bool(x) and not bool(y) for x, y in zip(a, b, strict=True))
    b_only = sum(bool(y) and not bool(x) for x, y in zip(a, b, strict=True))
    d = a_only + b_only
    p = 1.0 if d == 0 else float(binomtest(a_only, d, 0.5).pvalue)
    return {"n": len(a), "a_only": a_only, "b_only": b_only, "p_value": p}


def paired_tests(records: list[dict], predictors: list[str]) -> dict:
    """McNemar for every pair of predictors over the episodes both ran (one group)."""
    by = {
        p: {r["episode"]: r["success"] for r in records if r["predictor"] == p} for p in predictors
    }
    out = {}
    for i, pa in enumerate(predictors):
        for pb in predictors[i + 1 :]:
            common_eps = sorted(set(by[pa]) & set(by[pb]))
            out[f"{label(pa)} vs {label(pb)}"] = mcnemar(
                [by[pa][e] for e in common_eps], [by[pb][e] for e in common_eps]
            )
    return out
