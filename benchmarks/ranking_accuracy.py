"""Do the world models rank the planner's candidates the way the simulator does?

    python benchmarks/ranking_accuracy.py --models svg spots spots-anaesthetised \\
        --episodes 20 --seed 1 --json results/ranking.json

The open-loop tables (``belief_accuracy.py``) score a model on the collected pushes; an MPC
only needs it to *order* the candidates it samples, in the states its own episodes reach. This
probe measures exactly that. A driver MPC (``--driver``, default the oracle: it plans on the
simulator, so the states are those of good pushes and no model is favoured) runs the paired
episodes of ``--suite``. At every ``--every``-th step the candidates of its planner's first
iteration (``--population`` sequences of ``--horizon`` actions, the distribution an MPC
searches) are scored twice with the driver's cost (goal, approach, taxel and smoothness
terms, set to the episode's current state):

- truth: the simulator's rollout of each candidate from the env's true state (the oracle);
- each model: its fast-mode prediction from the belief it has filtered over the episode so
  far (every model observes every step of the driver's episode, as it would in its own MPC).

Per decision point, per model: Spearman's rho between predicted and true costs (``cost``: the
whole cost the model's MPC would minimise; ``goal``: only the goal terms, the part the pose
prediction decides; a model that gives every candidate the same cost has rho 0), the regret of
the model's choice ``(true[argmin pred] - min true) / (median true - min true)`` (0: it
picks the best candidate, 1: a median one), the yaw-sign agreement of the predicted and true
object turn at the horizon (candidates that turn the box by >= ``--min-yaw-deg``) and the
object pose error at the horizon next to persistence's. Means per episode first, then over
episodes with a 95% t interval; model A vs model B as paired per-episode differences.

Use seeds apart from the reporting seeds (``--seed 1`` gives episodes 100000+; the benchmark
reports ``--seed 0``). Every episode is one job (``--workers`` processes).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr
from tqdm import tqdm

from benchmarks.common import BenchConfig, PlannerOptions, get_env, make_controller, make_tasks
from benchmarks.stats import mean_ci
from controller import run_episode
from controller.predictors import OraclePredictor
from core.cli import cli_main, option
from core.io import check_writable, write_json
from worldmodel.evaluation.belief import wrap

PROG = "ranking_accuracy"

GOAL_TERMS = ("goal_final", "goal_progress")
METRICS = ("rho_cost", "rho_goal", "regret_cost", "regret_goal", "yaw_sign", "pos_err_cm",
           "yaw_err_deg")  # fmt: skip
PAIRED_COLUMNS = METRICS[:5]  # the paired table's columns (the pose errors are in the rows)


def spearman(pred: np.ndarray, true: np.ndarray) -> float:
    """Rank correlation of two cost vectors (K,); 0 when either is constant (no order)."""
    if np.ptp(pred) == 0 or np.ptp(true) == 0:
        return 0.0
    return float(spearmanr(pred, true).statistic)


def regret(pred: np.ndarray, true: np.ndarray) -> float:
    """True cost of the predicted best candidate above the true best, in units of the gap
    between the true median and the true best (0 = the best, 1 = a median candidate);
    NaN when every candidate costs the same."""
    lo, med = float(true.min()), float(np.median(true))
    if med - lo <= 0:
        return float("nan")
    return (float(true[int(np.argmin(pred))]) - lo) / (med - lo)


def cost_terms(cost, preds: dict, cand) -> dict[str, np.ndarray]:
    """The cost's weighted terms of K candidates as float64 arrays (K,)."""
    return {k: v.double().numpy() for k, v in cost.terms(preds, cand).items()}


def decision_stats(
    cost,
    cand,
    truth: dict,
    pred: dict,
    start_pose,
    min_yaw: float,
    truth_terms: dict | None = None,
) -> dict:
    """One decision point, one model: the module docstring's metrics.

    cost: the driver's ``GoalCost`` (its state set for this step); cand (K, H, 2); truth,
    pred: rollout dicts with ``object_pose (K, H, 3)``; start_pose (3,) the true object pose
    now (persistence's prediction); truth_terms: ``cost_terms(cost, truth, cand)`` when the
    caller scores several models against one truth (computed here otherwise)."""
    t_terms = cost_terms(cost, truth, cand) if truth_terms is None else truth_terms
    p_terms = cost_terms(cost, pred, cand)
    t_cost, p_cost = sum(t_terms.values()), sum(p_terms.values())
    t_goal = sum(t_terms[k] for k in GOAL_TERMS)
    p_goal = sum(p_terms[k] for k in GOAL_TERMS)
    tp = np.asarray(truth["object_pose"], dtype=np.float64)[:, -1]
    pp = np.asarray(pred["object_pose"], dtype=np.float64)[:, -1]
    s = np.asarray(start_pose, dtype=np.float64)
    t_turn, p_turn = wrap(tp[:, 2] - s[2]), wrap(pp[:, 2] - s[2])
    turned = np.abs(np.degrees(t_turn)) >= min_yaw
    return {
        "rho_cost": spearman(p_cost, t_cost),
        "rho_goal": spearman(p_goal, t_goal),
        "regret_cost": regret(p_cost, t_cost),
        "regret_goal": regret(p_goal, t_goal),
        "yaw_sign": float(np.mean(np.sign(p_turn[turned]) == np.sign(t_turn[turned])))
        if turned.any()
        else float("nan"),
        "pos_err_cm": 100 * float(np.linalg.norm(pp[:, :2] - tp[:, :2], axis=1).mean()),
        "yaw_err_deg": float(np.degrees(np.abs(wrap(pp[:, 2] - tp[:, 2]))).mean()),
        "pos_still_cm": 100 * float(np.linalg.norm(tp[:, :2] - s[:2], axis=1).mean()),
        "yaw_still_deg": float(np.degrees(np.abs(t_turn)).mean()),
        # how far apart the candidates' outcomes are: the simulator's and the model's
        "spread_true_cm": 100 * _spread(tp[:, :2]),
        "spread_pred_cm": 100 * _spread(pp[:, :2]),
        "spread_true_deg": float(np.degrees(np.std(t_turn))),
        "spread_pred_deg": float(np.degrees(np.std(p_turn))),
    }


def _spread(xy: np.ndarray) -> float:
    """RMS distance of the candidates' final positions (K, 2) from their mean (m)."""
    return float(np.sqrt(((xy - xy.mean(0)) ** 2).sum(1).mean()))


class RankingProbe:
    """A controller that drives with ``driver`` and, at every ``every``-th step, scores the
    driver planner's first-iteration candidates with each model and with the simulator.

    models: {name: predictor} (``controller.predictors`` objects; each observes every step).
    The records of one episode are in ``self.records`` ({name: [decision stats]})."""

    def __init__(self, driver, models: dict, every: int, min_yaw: float) -> None:
        self.driver, self.models, self.every, self.min_yaw = driver, models, every, min_yaw
        self.truth = OraclePredictor("true")
        self.name = f"probe({driver.name})"
        self._inner = driver.predictor.rollout
        self._cand = None
        driver.predictor.rollout = self._recording
        self.records: dict[str, list[dict]] = {m: [] for m in models}
        self.t = 0

    def _recording(self, cand):
        if self._cand is None and cand.shape[0] > 1:
            self._cand = cand.clone()
        return self._inner(cand)

    def reset(self, env, obs: dict, info: dict) -> None:
        self.env = env
        self.driver.reset(env, obs, info)
        self.truth.reset(env, obs, info)
        for m in self.models.values():
            m.reset(env, obs, info)
        self.records = {m: [] for m in self.models}
        self.t = 0

    def observe(self, obs: dict, info: dict) -> None:
        self.driver.observe(obs, info)
        self.truth.observe(obs, info)
        for m in self.models.values():
            m.observe(obs, info)
        self.t += 1

    def act(self, obs: dict, info: dict):
        self._cand = None
        u, log = self.driver.act(obs, info)
        if self.t % self.every == 0 and self._cand is not None:
            cand = self._cand
            truth = self.truth.rollout(cand)  # the env is still at the state the plan was for
            now = np.asarray(info["object_pose"], dtype=np.float64)
            cost = self.driver.cost
            t_terms = cost_terms(cost, truth, cand)  # one truth for every model
            for name, m in self.models.items():
                pred = m.rollout(cand)
                rec = decision_stats(cost, cand, truth, pred, now, self.min_yaw, t_terms)
                rec["contact"] = bool(self.driver.cost.in_contact)
                self.records[name].append(rec)
        return u, log


SPREADS = ("spread_true_cm", "spread_pred_cm", "spread_true_deg", "spread_pred_deg")
STAT_KEYS = (*METRICS, "pos_still_cm", "yaw_still_deg", *SPREADS)
SUBSETS = ("all", "contact")  # every decision point / those with the fingertip in contact


def episode_means(recs: list[dict], subset: str) -> dict:
    """Per-metric means of one episode's decision records (NaN-ignoring; None if empty)."""
    recs = [r for r in recs if subset == "all" or r["contact"]]
    out = {}
    for k in STAT_KEYS:
        v = np.array([r[k] for r in recs], dtype=np.float64)
        out[k] = float(np.nanmean(v)) if np.isfinite(v).any() else None
    out["decisions"] = len(recs)
    return out


def run_job(job: dict) -> dict:
    """One episode (a worker process): per subset and model the metrics' episode means."""
    cfg = BenchConfig(**job["cfg"])
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // cfg.workers))
    env = get_env("visually_identical", cfg.object_set)
    seed = job["seed"]
    driver = make_controller(job["driver"], cfg, seed=seed)
    models = {m: make_controller(m, cfg, seed=seed).predictor for m in job["models"]}
    probe = RankingProbe(driver, models, job["every"], job["min_yaw"])
    t0 = time.perf_counter()
    log = run_episode(env, probe, seed=seed, options=job["task"], max_steps=job["budget"])
    return {
        "episode": job["episode"],
        "seed": seed,
        "decisions": len(next(iter(probe.records.values()), [])),
        "driver_success": bool(log.summary["success"]),
        "subsets": {
            sub: {m: episode_means(recs, sub) for m, recs in probe.records.items()}
            for sub in SUBSETS
        },
        "wall_s": time.perf_counter() - t0,
    }


def _stat(values) -> dict:
    v = np.array([np.nan if x is None else x for x in values], dtype=np.float64)
    v = v[np.isfinite(v)]
    mean, lo, hi = mean_ci(v) if len(v) > 1 else (float("nan"),) * 3
    return {"mean": mean, "ci": [lo, hi], "n": len(v)}


def summarise(episodes: list[dict], models: list[str], subset: str = "all") -> dict:
    """Per model and metric the mean over episodes with its 95% interval; paired
    per-episode differences of every model against the first (episodes where both have a
    value)."""
    per = [e["subsets"][subset] for e in episodes]
    rows = {m: {k: _stat([p[m][k] for p in per]) for k in STAT_KEYS} for m in models}
    for m in models:
        rows[m]["decisions"] = int(sum(p[m]["decisions"] for p in per))

    def diff(a, b):
        return None if a is None or b is None else a - b

    base = models[0]
    paired = {
        f"{m} - {base}": {k: _stat([diff(p[m][k], p[base][k]) for p in per]) for k in METRICS}
        for m in models[1:]
    }
    return {"rows": rows, "paired": paired}


def print_report(summary: dict, subset: str) -> None:
    def cell(x: dict, digits: int = 2) -> str:
        return f"{x['mean']:.{digits}f} [{x['ci'][0]:.{digits}f}, {x['ci'][1]:.{digits}f}]"

    print(f"\n## Candidate ranking against the simulator, {subset} decision points "
          "(per episode, 95% CI)")  # fmt: skip
    print("| model | decisions | rho cost | rho goal | regret cost | regret goal | yaw sign | "
          "pose err cm / deg (still) | candidates' spread cm / deg, true vs model |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for m, r in summary["rows"].items():
        pose = (
            f"{r['pos_err_cm']['mean']:.2f} / {r['yaw_err_deg']['mean']:.1f} "
            f"({r['pos_still_cm']['mean']:.2f} / {r['yaw_still_deg']['mean']:.1f})"
        )
        spread = (
            f"{r['spread_true_cm']['mean']:.2f} / {r['spread_true_deg']['mean']:.2f} vs "
            f"{r['spread_pred_cm']['mean']:.2f} / {r['spread_pred_deg']['mean']:.2f}"
        )
        print(
            f"| {m} | {r['decisions']} | {cell(r['rho_cost'])} | {cell(r['rho_goal'])} "
            f"| {cell(r['regret_cost'])} "
            f"| {cell(r['regret_goal'])} | {cell(r['yaw_sign'])} | {pose} | {spread} |"
        )
    if summary["paired"]:
        print(f"\n## Paired per-episode differences, {subset} decision points (95% CI)")
        print("| pair | rho cost | rho goal | regret cost | regret goal | yaw sign |")
        print("|---|---|---|---|---|---|")
        for pair, d in summary["paired"].items():
            cells = " | ".join(cell(d[k]) for k in PAIRED_COLUMNS)
            print(f"| {pair} | {cells} |")


@dataclass
class RankingConfig:
    """The probe's models, driver, episodes and candidates."""

    models: list[str] = option(
        default_factory=lambda: ["svg", "spots", "spots-anaesthetised"],
        help="push_to_goal --predictor specs of world models (arms or checkpoint directories); "
        "the first is the paired baseline",
        nargs="+",
    )
    driver: str = option("oracle", help="the MPC whose episodes are probed")
    suite: str = option("turn", help="task suite (envs.tasks.SUITES)")
    episodes: int = option(20, help="paired episodes")
    seed: int = option(1, help="episode seed (0 = the reporting seed)")
    every: int = option(2, help="steps between decision points")
    planner: PlannerOptions = option(
        default_factory=lambda: PlannerOptions(population=64),
        help="the driver's planner: the candidates scored at a decision are its first "
        "iteration's (--population sequences of --horizon actions)",
    )
    max_steps: int | None = option(None, help="control steps per episode (default: the suite's)")
    min_yaw_deg: float = option(2.0, help="smallest turn counted")
    workers: int = option(min(2, os.cpu_count() or 1), help="episode worker processes")
    json: Path | None = option(None, help="write config, summary and episodes as JSON")

    def __post_init__(self) -> None:
        for name in ("episodes", "every", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")
        k = self.planner.population
        if k is not None and k < 2:
            raise ValueError(f"--population must be >= 2 (a ranking needs two candidates), got {k}")
        self.bench()  # the specs, the suite and the planner check themselves
        if self.json is not None:
            check_writable(self.json, "--json")

    def bench(self) -> BenchConfig:
        """The benchmark config the driver and the models are built from."""
        return BenchConfig(
            predictor=[self.driver, *self.models],
            suite=[self.suite],
            episodes=self.episodes,
            seed=self.seed,
            planner=self.planner,
            workers=self.workers,
            max_steps=self.max_steps,
        )


def run(cfg: RankingConfig) -> dict:
    """Probe the episodes; prints the tables and returns {"config", "summary", "episodes",
    "wall_s"} (also written to --json)."""
    bench = cfg.bench()
    cfg_dict = {k: v for k, v in vars(bench).items() if not k.startswith("_")}
    extra = {"cfg": cfg_dict, "driver": cfg.driver, "models": cfg.models, "every": cfg.every,
             "min_yaw": cfg.min_yaw_deg}  # fmt: skip
    jobs = [{**t, **extra} for t in make_tasks("visually_identical", cfg.suite, bench)]
    t0 = time.perf_counter()
    if cfg.workers == 1:
        episodes = [run_job(j) for j in tqdm(jobs, desc="episodes", unit="ep")]
    else:
        with mp.get_context("spawn").Pool(cfg.workers) as pool:
            episodes = list(
                tqdm(pool.imap(run_job, jobs), total=len(jobs), desc="episodes", unit="ep")
            )
    summary = {sub: summarise(episodes, cfg.models, sub) for sub in SUBSETS}
    for sub in SUBSETS:
        print_report(summary[sub], sub)
    decisions = sum(e["decisions"] for e in episodes)
    wall = time.perf_counter() - t0
    print(f"\n{len(episodes)} episodes, {decisions} decision points, {wall:.0f} s")
    config = asdict(cfg) | {"json": None if cfg.json is None else str(cfg.json)}
    report = {"config": config, "summary": summary, "episodes": episodes, "wall_s": wall}
    if cfg.json is not None:
        write_json(cfg.json, report)
    return report


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    return cli_main(RankingConfig, run, argv, prog=PROG, description=__doc__, resumable=False)


if __name__ == "__main__":
    sys.exit(main())
