"""Design study of push-to-goal task suites for the information brackets (docs/bracket-study.md).

    python -m benchmarks.bracket_study --min-yaw-deg 25 --max-dist-cm 10 --tasks 12
    python -m benchmarks.bracket_study --report            # tables of every design point run

Question: on the visually identical box (a hidden sandpaper corner under the box), which task
suite lets an oracle MPC that knows the patch succeed (>= 0.95) while the same MPC planning
with uniform friction fails often (a large ``oracle`` - ``oracle-blind`` gap)?

- Tasks: rejection sampling of scripted straight pushes (as ``sample_reachable_task``): from
  the env's seeded start a constant push (``--speed``, a sideways component up to
  ``--max-lateral``, ``--push-steps`` control steps) is simulated with the task's true patch;
  the final pose is the goal. A push is kept when the box travelled ``--min-dist-cm`` to
  ``--max-dist-cm`` and turned at least ``--min-yaw-deg``. Task i has seed ``--seed + i``
  (study seeds are >= 1000: 0-999 are the reporting seeds) and patch ``--patches[i % n]``.
- Brackets (paired: every bracket runs every task): an oracle MPC whose rollouts run on a
  planning copy of the simulator with the friction of the nine support cells set to a belief
  patch, restored after each rollout (bit-identical to an env truly set to that patch):
  ``true`` (the episode's patch; = ``oracle``), ``blind`` (``none``; = ``oracle-blind``),
  ``mirror`` (left/right mirrored cell, fl<->fr, bl<->br; = ``oracle-mirror``). The real
  episode always keeps the true patch.
- Planner: the benchmark's oracle MPC (``benchmarks.common.make_controller``): CEM
  (``--population`` x ``--iterations``, elites max(2, population // 6)), horizon ``--horizon``
  macro actions each held ``--repeat`` control steps in the rollout (the MPC still replans
  every step and executes the first action once); the QP safety filter linearises the next
  step's taxels (no repeat for one-step rollouts).
- Budget: ``ceil(--budget-factor x scripted push steps)`` control steps; success = the env's
  (within 2 cm and 10 deg at any step; the episode then ends).
- ``--patch-friction`` / ``--base-friction`` override ``envs.catalog.PATCH_FRICTION`` /
  ``BASE_FRICTION`` in this process only (a friction-contrast variant).

Every episode is appended to ``--out`` (JSONL) as it ends, keyed by the design point, task and
bracket; rerunning a command skips what is there. ``--report`` prints one markdown table row
per design point (success counts, gaps, exact McNemar p-values on the discordant pairs).
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import gymnasium as gym
import numpy as np
import torch

from benchmarks import stats
from benchmarks.common import BenchConfig, PlannerOptions, make_controller
from controller import run_episode
from core.cli import UsageError, cli_main, option
from core.io import check_writable, sha256_bytes
from core.patches import FRICTION_PATCHES, mirror_patch
from envs import catalog  # importing envs registers TactilePush-v0
from envs.physics import wrap

PROG = "bracket_study"
BRACKETS = ("true", "blind", "mirror")
BRACKET_NAMES = {"true": "oracle", "blind": "oracle-blind", "mirror": "oracle-mirror"}
CORNERS = ["corner_fl", "corner_fr", "corner_bl", "corner_br"]
# Fields that decide the episodes of a design point (the rest: how many, where to log).
TASK_FIELDS = ("push_steps", "min_yaw_deg", "max_dist_cm", "min_dist_cm", "speed", "max_lateral")
PLAN_FIELDS = ("horizon", "repeat", "population", "iterations", "budget_factor")
PHYS_FIELDS = ("patch_friction", "base_friction", "patches")
POST_HOC_BUDGETS = (1.0, 1.3, 1.5)


@dataclass
class StudyConfig:
    """One design point of the study (task generator, planner, budget, friction)."""

    tasks: int = option(12, help="tasks (paired episodes per bracket)")
    seed: int = option(1000, help="seed of task 0 (task i: seed + i); must be >= 1000")
    push_steps: tuple[int, ...] = option(
        default_factory=lambda: (40, 55), help="scripted push length range (steps)", nargs=2
    )
    min_yaw_deg: float = option(25.0, help="keep pushes that turn the box at least this much")
    max_dist_cm: float = option(10.0, help="keep pushes that move the box at most this far")
    min_dist_cm: float = option(3.0, help="keep pushes that move the box at least this far")
    speed: float = option(0.8, help="scripted push speed (action units)")
    max_lateral: float = option(0.3, help="largest sideways component of the scripted push")
    brackets: list[Literal["true", "blind", "mirror"]] = option(
        default_factory=lambda: list(BRACKETS), help="planning-copy beliefs to run", nargs="+"
    )
    planner: PlannerOptions = option(
        default_factory=lambda: PlannerOptions(population=24),
        help="the oracle MPC's CEM budget (horizon in macro actions)",
        exclude=("name",),
    )
    repeat: int = option(1, help="control steps each macro action is held in rollouts")
    budget_factor: float = option(1.3, help="step budget = factor x scripted push steps")
    patch_friction: float = option(0.9, help="sandpaper cell friction (catalog: 0.9)")
    base_friction: float = option(0.15, help="other support cells' friction (catalog: 0.15)")
    patches: list[str] = option(
        default_factory=lambda: list(CORNERS), help="true patches cycled over tasks", nargs="+"
    )
    max_tries: int = option(300, help="rejection-sampling attempts per task")
    out: Path = option(Path("results/bracket_study.jsonl"), help="episode log (JSONL)")
    report: bool = option(False, help="print the tables of every design point in --out")
    subsets: bool = option(False, help="print tighter-filter subsets of the logged tasks")

    def __post_init__(self) -> None:
        self.push_steps = tuple(int(v) for v in self.push_steps)
        if len(self.push_steps) != 2 or not 1 <= self.push_steps[0] <= self.push_steps[1]:
            raise ValueError(
                f"--push-steps must be LO HI with 1 <= LO <= HI, got {self.push_steps}"
            )
        if self.seed < 1000:
            raise ValueError(f"--seed {self.seed}: study seeds must be >= 1000 (0-999: reporting)")
        for name in ("tasks", "repeat", "max_tries"):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}"
                )
        if self.planner.name != "cem" or self.planner.population is None:
            raise ValueError(
                f"the study plans with CEM at an explicit population (its design records it), "
                f"got planner {self.planner.name!r}, population {self.planner.population}"
            )
        for name in ("budget_factor", "patch_friction", "base_friction", "speed"):
            if not getattr(self, name) > 0:
                raise ValueError(
                    f"--{name.replace('_', '-')} must be > 0, got {getattr(self, name)}"
                )
        if not 0 <= self.min_dist_cm < self.max_dist_cm:
            raise ValueError(
                f"need 0 <= --min-dist-cm < --max-dist-cm, got {self.min_dist_cm}, "
                f"{self.max_dist_cm}"
            )
        bad = [p for p in self.patches if p not in FRICTION_PATCHES]
        if bad:
            raise ValueError(f"--patches {bad}: allowed are {FRICTION_PATCHES}")
        self.bench()  # the brackets' controllers' config checks itself (the population, ...)

    def bench(self) -> BenchConfig:
        """The benchmark config the brackets' oracle MPCs are built from (``make_controller``)."""
        brackets = [BRACKET_NAMES[b] for b in self.brackets]
        return BenchConfig(predictor=brackets, planner=self.planner, oracle_repeat=self.repeat)

    def design(self) -> dict:
        """The fields that decide the episodes (JSON-ready; the planner's flat, as the log's
        design keys have always had them)."""
        d = asdict(self)
        d |= {k: d["planner"][k] for k in ("horizon", "population", "iterations")}
        return {k: (list(d[k]) if isinstance(d[k], tuple) else d[k]) for k in
                TASK_FIELDS + PLAN_FIELDS + PHYS_FIELDS}  # fmt: skip


def design_key(design: dict) -> str:
    return sha256_bytes(json.dumps(design, sort_keys=True).encode())[:12]


def belief_patch(bracket: str, true_patch: str) -> str:
    return {"true": true_patch, "blind": "none", "mirror": mirror_patch(true_patch)}[bracket]


def set_friction(patch_friction: float, base_friction: float) -> None:
    """Override the catalog frictions in this process (the scenario reads them at reset)."""
    catalog.PATCH_FRICTION = float(patch_friction)
    catalog.BASE_FRICTION = float(base_friction)


def make_env():
    # The study's budgets exceed the registered 80-step limit; run_episode caps the steps.
    return gym.make(
        "TactilePush-v0", scenario="visually_identical", object_set="unseen",
        max_episode_steps=10_000,
    )  # fmt: skip


# ---------------------------------------------------------------------------------- tasks
class TaskSamplingError(RuntimeError):
    """No scripted push passed the task filters within ``--max-tries`` attempts."""


def sample_task(env, cfg: StudyConfig, index: int) -> dict:
    """Rejection-sampled reachable task ``index``: reset options plus what was kept.

    Returns {"options" (for env.reset), "seed", "patch", "push_steps" (n), "dist_cm",
    "yaw_change_deg", "tries"}. Raises TaskSamplingError when no attempt passes the filters.
    """
    seed = cfg.seed + index
    patch = cfg.patches[index % len(cfg.patches)]
    for attempt in range(cfg.max_tries):
        rng = np.random.default_rng([seed, attempt])
        obs, info = env.reset(seed=seed + 100_003 * attempt, options={"friction_patch": patch})
        start = np.asarray(info["object_pose"], dtype=np.float64).copy()
        ee = np.asarray(obs["ee_pose"][:2], dtype=np.float64).copy()
        d = start[:2] - ee
        u_dir = d / max(float(np.linalg.norm(d)), 1e-9)
        perp = np.array([-u_dir[1], u_dir[0]])
        u = u_dir + rng.uniform(-cfg.max_lateral, cfg.max_lateral) * perp
        u = (cfg.speed * u / np.linalg.norm(u)).astype(np.float32)
        n = int(rng.integers(cfg.push_steps[0], cfg.push_steps[1] + 1))
        ok = True
        for _ in range(n):
            obs, _, term, trunc, info = env.step(u)
            if term or trunc:
                ok = False
                break
        if not ok:
            continue
        goal = np.asarray(info["object_pose"], dtype=np.float64)
        dist = 100 * float(np.linalg.norm(goal[:2] - start[:2]))
        dyaw = math.degrees(wrap(goal[2] - start[2]))
        if not (cfg.min_dist_cm <= dist <= cfg.max_dist_cm and abs(dyaw) >= cfg.min_yaw_deg):
            continue
        opts = {
            "object_pose": start.tolist(),
            "ee_start": ee.tolist(),
            "goal": goal.tolist(),
            "friction_patch": patch,
        }
        try:
            env.reset(seed=seed, options=opts)  # a goal over the table edge is refused
        except ValueError:
            continue
        return {
            "options": opts, "seed": seed, "patch": patch, "push_steps": n,
            "dist_cm": dist, "yaw_change_deg": dyaw, "tries": attempt + 1,
        }  # fmt: skip
    raise TaskSamplingError(
        f"task {index} (seed {seed}): no scripted push of {cfg.max_tries} passed the filters "
        f"(dist {cfg.min_dist_cm}-{cfg.max_dist_cm} cm, |yaw change| >= {cfg.min_yaw_deg} deg)"
    )


# ----------------------------------------------------------------------------------- run
def read_log(path: Path) -> list[dict]:
    recs = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                recs.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a line cut by an interruption
    return recs


def run(cfg: StudyConfig) -> list[dict]:
    """Run (or resume) one design point; returns its episode records."""
    torch.set_num_threads(1)
    set_friction(cfg.patch_friction, cfg.base_friction)
    design = cfg.design()
    key = design_key(design)
    done = {
        (r["task"], r["bracket"]): r
        for r in read_log(cfg.out)
        if r["design_key"] == key and r["task"] < cfg.tasks
    }
    env = make_env()
    bench = cfg.bench()
    for i in range(cfg.tasks):
        if all((i, b) in done for b in cfg.brackets):
            continue
        t0 = time.perf_counter()
        task = sample_task(env, cfg, i)
        gen_s = time.perf_counter() - t0
        budget = math.ceil(cfg.budget_factor * task["push_steps"])
        for b in cfg.brackets:
            if (i, b) in done:
                continue
            belief = belief_patch(b, task["patch"])  # logged; the predictor derives it too
            ctrl = make_controller(BRACKET_NAMES[b], bench, task["seed"])
            t0 = time.perf_counter()
            log = run_episode(
                env, ctrl, seed=task["seed"], options=task["options"], max_steps=budget
            )
            s = log.summary
            rec = {
                "design_key": key, "design": design, "task": i, "seed": task["seed"],
                "patch": task["patch"], "bracket": b, "belief": belief,
                "push_steps": task["push_steps"], "dist_cm": task["dist_cm"],
                "yaw_change_deg": task["yaw_change_deg"], "tries": task["tries"],
                "gen_s": gen_s, "budget": budget, "success": bool(s["success"]),
                "first_success_step": s["first_success_step"], "steps": s["steps"],
                "pos_err_cm": 100 * s["pos_err_m"], "yaw_err_deg": s["yaw_err_deg"],
                "plan_ms_median": s["plan_ms_median"], "sim_error": s["sim_error"],
                "wall_s": time.perf_counter() - t0,
            }  # fmt: skip
            cfg.out.parent.mkdir(parents=True, exist_ok=True)
            with cfg.out.open("a") as f:  # one line per episode, appended as it ends
                f.write(json.dumps(rec) + "\n")
            done[(i, b)] = rec
            print(
                f"task {i:2d} {task['patch']:<9} d={task['dist_cm']:4.1f}cm "
                f"dyaw={task['yaw_change_deg']:+5.1f} n={task['push_steps']} {b:<6} "
                f"ok={int(rec['success'])} steps={rec['steps']}/{budget} "
                f"err={rec['pos_err_cm']:.1f}cm/{rec['yaw_err_deg']:.1f}deg "
                f"{rec['wall_s']:.0f}s",
                flush=True,
            )
    return [done[k] for k in sorted(done)]


# -------------------------------------------------------------------------------- report
def mcnemar(a: list[bool], b: list[bool]) -> tuple[int, int, float]:
    """Discordant pairs (a only, b only) and the exact two-sided McNemar p-value."""
    t = stats.mcnemar(a, b)
    return t["a_only"], t["b_only"], t["p_value"]


def command_for(design: dict, tasks: int, brackets: list[str] | None = None) -> str:
    """The command line that reproduces a design point (flags that differ from defaults)."""
    default = StudyConfig(tasks=tasks).design()
    parts = ["python -m benchmarks.bracket_study", f"--tasks {tasks}"]
    if brackets is not None and list(brackets) != list(BRACKETS):
        parts.append("--brackets " + " ".join(brackets))
    for k, v in design.items():
        if v != default[k]:
            val = " ".join(str(x) for x in v) if isinstance(v, list) else str(v)
            parts.append(f"--{k.replace('_', '-')} {val}")
    return " ".join(parts)


def success_within(rec: dict, budget_factor: float) -> bool:
    """Whether an episode succeeded within ``ceil(budget_factor x push steps)`` steps.

    The planner does not know the budget, so an episode run with a larger budget is, up to a
    smaller one, the same episode: smaller budgets are read off exactly (post hoc)."""
    first = rec["first_success_step"]
    return first is not None and first <= math.ceil(budget_factor * rec["push_steps"])


def report(path: Path, budgets: tuple[float, ...] = POST_HOC_BUDGETS) -> str:
    """Markdown table: one row per design point in the log (tasks on which both ``true`` and
    ``blind`` ran; ``mirror`` counted where it ran on all of them), plus post-hoc rows (``*``)
    for the ``budgets`` below the one it ran with."""
    recs = read_log(path)
    if not recs:
        raise UsageError(f"--out {path}: no episodes logged there")
    groups: dict[str, list[dict]] = {}
    for r in recs:
        groups.setdefault(r["design_key"], []).append(r)
    head = (
        "| key | push steps | min yaw | max dist | H x rep | budget | friction | n | A | C | B "
        "| A-C (p) | A-B (p) | A / C steps/push | s/episode |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    )
    rows, cmds = [head], []
    for key, rs in groups.items():
        d = rs[0]["design"]
        by = {(r["task"], r["bracket"]): r for r in rs}
        tasks = sorted({t for t, b in by if b == "true" and (t, "blind") in by})
        if not tasks:
            continue
        has_b = all((t, "mirror") in by for t in tasks)
        n = len(tasks)
        wall = np.mean([r["wall_s"] for r in rs if r["task"] in tasks])
        facs = sorted({d["budget_factor"], *(f for f in budgets if f < d["budget_factor"])})
        for f in facs:
            ok = {
                b: [success_within(by[(t, b)], f) for t in tasks]
                for b in BRACKETS
                if b != "mirror" or has_b
            }
            n10c, n01c, pc = mcnemar(ok["true"], ok["blind"])
            gap_c = f"{100 * (n10c - n01c) / n:+.0f} ({pc:.2g})"
            if has_b:
                n10b, n01b, pb = mcnemar(ok["true"], ok["mirror"])
                b_ok, gap_b = str(sum(ok["mirror"])), f"{100 * (n10b - n01b) / n:+.0f} ({pb:.2g})"
            else:
                b_ok, gap_b = "-", "-"
            ratio = []
            for b in ("true", "blind"):
                x = [
                    by[(t, b)]["first_success_step"] / by[(t, b)]["push_steps"]
                    for t, good in zip(tasks, ok[b], strict=True)
                    if good
                ]
                ratio.append(f"{np.median(x):.2f}" if x else "-")
            star = "" if f == d["budget_factor"] else "*"
            rows.append(
                f"| {key[:6]} | {d['push_steps'][0]}-{d['push_steps'][1]} | "
                f"{d['min_yaw_deg']:g} | {d['max_dist_cm']:g} | {d['horizon']}x{d['repeat']} | "
                f"{f:g}{star} | {d['patch_friction']:g}/{d['base_friction']:g} | {n} | "
                f"{sum(ok['true'])} | {sum(ok['blind'])} | {b_ok} | {gap_c} | {gap_b} | "
                f"{ratio[0]} / {ratio[1]} | {wall:.0f} |"
            )
        ran = ["true", "blind", "mirror"] if has_b else ["true", "blind"]
        cmds.append(f"- `{key[:6]}`: `{command_for(d, n, ran)}`")
    return "\n".join([*rows, "", *cmds])


def subset_report(path: Path, max_dists=(8.0, 9.0, 10.0, 12.0), min_yaws=(25.0, 35.0, 45.0)) -> str:
    """Tighter task filters read off the logged tasks (post hoc, exact per seed).

    A task kept by looser filters whose push also passes tighter ones (``max_dist_cm`` <=,
    ``min_yaw_deg`` >= the design's) is exactly the task the tighter filters would draw for that
    seed (every attempt before it failed the looser filters, so the tighter ones too); the
    subset is the tighter suite on those seeds. Budget: the design's."""
    groups: dict[str, list[dict]] = {}
    for r in read_log(path):
        groups.setdefault(r["design_key"], []).append(r)
    rows = [
        "| key | max dist | min yaw | n | A | C | B | A-C (p) | A-B (p) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for key, rs in groups.items():
        d = rs[0]["design"]
        by = {(r["task"], r["bracket"]): r for r in rs}
        tasks = sorted({t for t, b in by if b == "true" and (t, "blind") in by})
        has_b = bool(tasks) and all((t, "mirror") in by for t in tasks)
        for md in (m for m in max_dists if m <= d["max_dist_cm"]):
            for my in (y for y in min_yaws if y >= d["min_yaw_deg"]):
                sub = [
                    t
                    for t in tasks
                    if by[(t, "true")]["dist_cm"] <= md
                    and abs(by[(t, "true")]["yaw_change_deg"]) >= my
                ]
                if len(sub) < 4:
                    continue
                ok = {
                    b: [by[(t, b)]["success"] for t in sub]
                    for b in BRACKETS
                    if b != "mirror" or has_b
                }
                n10, n01, pc = mcnemar(ok["true"], ok["blind"])
                cells = [f"{100 * (n10 - n01) / len(sub):+.0f} ({pc:.2g})", "-"]
                b_ok = "-"
                if has_b:
                    n10b, n01b, pb = mcnemar(ok["true"], ok["mirror"])
                    cells[1] = f"{100 * (n10b - n01b) / len(sub):+.0f} ({pb:.2g})"
                    b_ok = str(sum(ok["mirror"]))
                rows.append(
                    f"| {key[:6]} | {md:g} | {my:g} | {len(sub)} | {sum(ok['true'])} | "
                    f"{sum(ok['blind'])} | {b_ok} | {cells[0]} | {cells[1]} |"
                )
    return "\n".join(rows)


def study(cfg: StudyConfig) -> None:
    """The CLI's body: the report (``--report`` / ``--subsets``) or a run of the design point."""
    if cfg.report or cfg.subsets:
        print(report(cfg.out) if cfg.report else subset_report(cfg.out))
        return
    try:
        check_writable(cfg.out, "--out")
    except ValueError as e:
        raise UsageError(str(e)) from None
    recs = run(cfg)
    print(report(cfg.out).split("\n\n")[0])
    print(f"{len(recs)} episodes of design {design_key(cfg.design())} in {cfg.out}")


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    return cli_main(
        StudyConfig, study, argv, prog=PROG, description=__doc__, user_errors=(TaskSamplingError,)
    )


if __name__ == "__main__":
    sys.exit(main())
