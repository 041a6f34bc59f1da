"""Do the world models rank candidate action sequences the way the simulator does?

    python benchmarks/ranking_accuracy.py --models oracle-blind svg spots \\
        --sets planner diverse --episodes 20 --seed 1 --json results/ranking.json

The acceptance test of a world model for control: an MPC only needs its model to *order* the
candidates it compares, in the states its own episodes reach. A driver MPC (``--driver``,
default the oracle: it plans on the simulator, so the states are those of good pushes and no
model is favoured) runs the paired episodes of ``--suite``, with the suite's camera occlusion
and success rule (``turn-occluded``: the camera hidden from the first contact, the whole budget
run; every model then filters occluded frames). At every ``--every``-th step
(from ``--start-step`` on) two candidate sets (``--sets``) are scored twice with the driver's
cost (set to the episode's current state):

- ``planner``: the candidates of the driver planner's first iteration (``--population``
  sequences of ``--horizon`` actions, the distribution an MPC searches);
- ``diverse``: a fixed set that spans what the fingertip can do: straight pushes in
  ``--directions`` world-frame directions at each of ``--speeds`` (|u|, the action's norm in
  units of the env's max speed), each held for the whole horizon, plus ``--macros`` macro
  actions from a generator seeded once (``MACRO_SEED``): an action held 2 or 3 steps, then
  turned by 30-90 deg to a random side at a random one of the speeds, and so on to the
  horizon (push-then-turn); the first push points within 45 deg of the fingertip-to-object
  direction at the decision, so the macros reach the box.

Each candidate is scored on the simulator's rollout from the env's true state (the truth) and
on each model's fast-mode prediction from the belief it has filtered over the episode so far
(every model observes every step of the driver's episode, as it would in its own MPC). Per
decision point, per set and model:

- ``rho_goal`` / ``rho_cost``: Spearman's rho of predicted vs true goal cost (the cost's goal
  terms, the part the pose prediction decides) / whole cost; 0 when only the prediction is
  constant, left out (NaN) when the truth is (before contact no candidate moves the box);
- ``regret_goal_abs``: true goal cost of the model's pick minus the set's best true goal cost
  (the cost's units); ``regret_goal_range``: the same over the set's true goal-cost range
  (max - min: 0 = the best candidate, 1 = the worst); ``regret_goal`` / ``regret_cost``: over
  (true median - true best) instead (1 = a median candidate);
- ``spread_ratio_cm`` / ``spread_ratio_deg``: the spread of the predicted outcomes over that of
  the true ones (position: RMS distance of the candidates' final positions from their mean,
  cm; yaw: std of the final yaw change, deg); 1 = the model moves the box as far apart as the
  simulator does, 0 = its predictions ignore the actions;
- ``yaw_sign``: share of the candidates turning the box by >= ``--min-yaw-deg`` (true final
  yaw change) whose predicted turn has the true sign;
- the pose error at the horizon next to persistence's, and both spreads;
- ``goal_share``: the goal terms' share of the whole cost's rank variance on the truth
  (Spearman's rho of true goal terms vs true whole cost, squared, 0 for a negative rho; 1 =
  the model-independent
  terms of the cost never reorder what the goal terms decide), the same for every model.

Means over decision points with a 95% t interval (``benchmarks.stats.mean_ci``), over all
decision points and over those with the fingertip in contact; model A vs model B as paired
per-decision differences. Decision points of one episode are correlated, so the intervals are
narrower than per-episode ones would be. The simulator as the model (``--models oracle``)
scores rho 1, regret 0 and spread ratio 1 on every set: the check of the probe's plumbing.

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
from typing import Literal

import numpy as np
import torch
from scipy.stats import spearmanr
from tqdm import tqdm

from benchmarks.arms import is_head, is_primitive
from benchmarks.common import BenchConfig, PlannerOptions, get_env, make_controller, make_tasks
from benchmarks.stats import mean_ci
from controller import run_episode
from controller.limits import env_limits
from controller.predictors import OraclePredictor
from controller.primitives import PrimitiveController, score
from core.cli import cli_main, option
from core.io import check_writable, write_json
from worldmodel.evaluation.belief import wrap

PROG = "ranking_accuracy"

GOAL_TERMS = ("goal_final", "goal_progress")
SETS = ("planner", "diverse")
METRICS = ("rho_goal", "regret_goal_abs", "regret_goal_range", "spread_ratio_cm",
           "spread_ratio_deg", "yaw_sign", "rho_cost", "regret_goal", "regret_cost",
           "pos_err_cm", "yaw_err_deg")  # fmt: skip
PAIRED_COLUMNS = METRICS[:7]  # the paired table's columns
MACRO_SEED = 0  # the macro actions' generator: one fixed set for every run
MACRO_HOLDS = (2, 3)  # steps each macro action is held before it turns
MACRO_TURN_DEG = (30.0, 90.0)  # how far a macro turns at each change (either side)
MACRO_AIM_DEG = 45.0  # the first push within this of the fingertip-to-object direction


def spearman(pred: np.ndarray, true: np.ndarray) -> float:
    """Rank correlation of two cost vectors (K,): NaN when the true costs are all equal (no
    order to find: the decision point is left out), 0 when only the predicted ones are."""
    if np.ptp(true) == 0:
        return float("nan")
    if np.ptp(pred) == 0:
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


def regret_abs(pred: np.ndarray, true: np.ndarray) -> float:
    """True cost of the predicted best candidate minus the true best (the cost's units)."""
    return float(true[int(np.argmin(pred))]) - float(true.min())


def ratio(num: float, den: float) -> float:
    """num / den; NaN when den is 0 (no true spread to compare with)."""
    return num / den if den > 0 else float("nan")


def straight_pushes(horizon: int, directions: int, speeds: list[float]) -> torch.Tensor:
    """(directions * len(speeds), horizon, 2): u = s (cos a, sin a), a = 2 pi i / directions,
    held constant; speed-major (all directions at speeds[0] first)."""
    a = 2 * np.pi * np.arange(directions) / directions
    u = np.concatenate([s * np.stack([np.cos(a), np.sin(a)], 1) for s in speeds])
    return torch.as_tensor(np.repeat(u[:, None], horizon, 1), dtype=torch.float32)


def macro_plan(horizon: int, n: int, speeds: list[float], seed: int = MACRO_SEED):
    """The macro actions relative to an aim direction: angles (n, horizon) rad and speeds
    (n, horizon), each action held 2 or 3 steps (one draw per macro), then turned by
    30-90 deg to a random side at a random speed; the first angle within +-45 deg."""
    rng = np.random.default_rng(seed)
    angle, speed = np.zeros((n, horizon)), np.zeros((n, horizon))
    lo, hi = np.radians(MACRO_TURN_DEG)
    for i in range(n):
        hold = int(rng.choice(MACRO_HOLDS))
        a = rng.uniform(-1, 1) * np.radians(MACRO_AIM_DEG)
        for t0 in range(0, horizon, hold):
            if t0 > 0:
                a += rng.choice([-1.0, 1.0]) * rng.uniform(lo, hi)
            angle[i, t0 : t0 + hold] = a
            speed[i, t0 : t0 + hold] = rng.choice(speeds)
    return angle, speed


def macros(angle: np.ndarray, speed: np.ndarray, aim: float) -> torch.Tensor:
    """(n, H, 2) actions of a ``macro_plan`` turned to the world-frame aim direction (rad)."""
    a = angle + aim
    return torch.as_tensor(
        np.stack([speed * np.cos(a), speed * np.sin(a)], -1), dtype=torch.float32
    )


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
    """One decision point, one candidate set, one model: the module docstring's metrics.

    cost: the driver's ``GoalCost`` (its state set for this step); cand (K, H, 2); truth,
    pred: rollout dicts with ``object_pose (K, H, 3)``; start_pose (3,) the true object pose
    now (persistence's prediction); truth_terms: ``cost_terms(cost, truth, cand)`` when the
    caller scores several models against one truth (computed here otherwise)."""
    t_terms = cost_terms(cost, truth, cand) if truth_terms is None else truth_terms
    p_terms = cost_terms(cost, pred, cand)
    t_cost, p_cost = sum(t_terms.values()), sum(p_terms.values())
    t_goal = sum(t_terms[k] for k in GOAL_TERMS)
    p_goal = sum(p_terms[k] for k in GOAL_TERMS)
    share = spearman(t_goal, t_cost)
    return {
        **ranking_stats(p_goal, t_goal, truth, pred, start_pose, min_yaw),
        # the goal terms' share of the true cost's rank variance (rho^2 of goal vs whole cost
        # on the truth, 0 when the whole cost orders against the goal): 1 = the shaping terms
        # never reorder what the goal terms decide
        "goal_share": max(share, 0.0) ** 2 if np.isfinite(share) else float("nan"),
        "rho_cost": spearman(p_cost, t_cost),
        "regret_cost": regret(p_cost, t_cost),
    }


def ranking_stats(p_goal: np.ndarray, t_goal: np.ndarray, truth: dict, pred: dict, start_pose,
                  min_yaw: float) -> dict:  # fmt: skip
    """The metrics of one decision point that need only the candidates' predicted and true
    goal scores (K,) and rollouts (``object_pose (K, H, 3)``): rho and regrets of the goal
    score, spreads and their ratios, turn sign, pose errors at the horizon next to
    persistence's (start_pose (3,), the true pose now)."""
    tp = np.asarray(truth["object_pose"], dtype=np.float64)[:, -1]
    pp = np.asarray(pred["object_pose"], dtype=np.float64)[:, -1]
    s = np.asarray(start_pose, dtype=np.float64)
    t_turn, p_turn = wrap(tp[:, 2] - s[2]), wrap(pp[:, 2] - s[2])
    turned = np.abs(np.degrees(t_turn)) >= min_yaw
    spread = {
        # how far apart the candidates' outcomes are: the simulator's and the model's
        "spread_true_cm": 100 * _spread(tp[:, :2]),
        "spread_pred_cm": 100 * _spread(pp[:, :2]),
        "spread_true_deg": float(np.degrees(np.std(t_turn))),
        "spread_pred_deg": float(np.degrees(np.std(p_turn))),
    }
    goal_abs = regret_abs(p_goal, t_goal)
    return {
        "rho_goal": spearman(p_goal, t_goal),
        "regret_goal_abs": goal_abs,
        "regret_goal_range": ratio(goal_abs, float(np.ptp(t_goal))),
        "spread_ratio_cm": ratio(spread["spread_pred_cm"], spread["spread_true_cm"]),
        "spread_ratio_deg": ratio(spread["spread_pred_deg"], spread["spread_true_deg"]),
        "yaw_sign": float(np.mean(np.sign(p_turn[turned]) == np.sign(t_turn[turned])))
        if turned.any()
        else float("nan"),
        "regret_goal": regret(p_goal, t_goal),
        "pos_err_cm": 100 * float(np.linalg.norm(pp[:, :2] - tp[:, :2], axis=1).mean()),
        "yaw_err_deg": float(np.degrees(np.abs(wrap(pp[:, 2] - tp[:, 2]))).mean()),
        "pos_still_cm": 100 * float(np.linalg.norm(tp[:, :2] - s[:2], axis=1).mean()),
        "yaw_still_deg": float(np.degrees(np.abs(t_turn)).mean()),
        **spread,
    }


def primitive_stats(cand, truth: dict, pred: dict, start_pose, goal, tols: tuple[float, float],
                    time_weight: float, min_yaw: float) -> dict:  # fmt: skip
    """One decision point of a primitive driver: ``ranking_stats`` with the primitive
    planner's score (``controller.primitives.score``: the best step's max-norm goal error in
    tolerance units plus time) as the goal score; the whole-cost metrics (``rho_cost``,
    ``regret_cost``, ``goal_share``) are NaN (the score is all there is). tols: the env's
    (position m, yaw rad) success tolerances."""
    g = np.asarray(goal, dtype=np.float64)
    t_goal = score(np.asarray(truth["object_pose"], dtype=np.float64), g, *tols, time_weight)[0]
    p_goal = score(np.asarray(pred["object_pose"], dtype=np.float64), g, *tols, time_weight)[0]
    nan = float("nan")
    return {**ranking_stats(p_goal, t_goal, truth, pred, start_pose, min_yaw),
            "goal_share": nan, "rho_cost": nan, "regret_cost": nan}  # fmt: skip


def _spread(xy: np.ndarray) -> float:
    """RMS distance of the candidates' final positions (K, 2) from their mean (m)."""
    return float(np.sqrt(((xy - xy.mean(0)) ** 2).sum(1).mean()))


class RankingProbe:
    """A controller that drives with ``driver`` and, at every ``every``-th step from step
    ``start`` on, scores each candidate set with each model and with the simulator.

    models: {name: predictor} (``controller.predictors`` objects; each observes every step).
    sets: the names of ``SETS`` to score; diverse: {"pushes": (P, H, 2) straight pushes,
    "angle", "speed": the ``macro_plan`` (M, H)}. The records of one episode are in
    ``self.records`` ({set: {name: [decision stats]}}).

    A primitive driver (``controller.primitives.PrimitiveController``, e.g. ``oracle-primitive``)
    has one set, ``planner``: its whole-primitive candidates at every step it plans (from step
    ``start`` on; ``every`` is its replanning), scored by ``primitive_stats``."""

    def __init__(
        self,
        driver,
        models: dict,
        every: int,
        min_yaw: float,
        sets=SETS,
        diverse: dict | None = None,
        start: int = 0,
    ) -> None:
        self.driver, self.models, self.every, self.min_yaw = driver, models, every, min_yaw
        self.start = start
        self.sets, self.diverse = tuple(sets), diverse
        if "diverse" in self.sets and diverse is None:
            raise ValueError("sets include 'diverse' but no diverse set was given")
        self.truth = OraclePredictor("true")
        self.primitive = isinstance(driver, PrimitiveController)
        if self.primitive and self.sets != ("planner",):
            raise ValueError(
                f"sets {list(self.sets)}: a primitive driver ({driver.name}) is probed on its "
                "own candidates only (sets: planner)"
            )
        self.name = f"probe({driver.name})"
        self._inner = driver.predictor.rollout
        self._cand = None
        driver.predictor.rollout = self._recording
        self.records = self._empty()
        self.t = 0

    def _empty(self) -> dict[str, dict[str, list[dict]]]:
        return {s: {m: [] for m in self.models} for s in self.sets}

    def _recording(self, cand):
        if self._cand is None and cand.shape[0] > 1:
            self._cand = torch.as_tensor(cand).clone()  # a primitive driver's are numpy
        return self._inner(cand)

    def reset(self, env, obs: dict, info: dict) -> None:
        self.env = env
        self.limits = env_limits(env)
        base = env.unwrapped
        self.tols = (float(base.success_pos_tol), float(np.radians(base.success_yaw_tol)))
        self.driver.reset(env, obs, info)
        self.truth.reset(env, obs, info)
        for m in self.models.values():
            m.reset(env, obs, info)
        self.records = self._empty()
        self.t = 0

    def observe(self, obs: dict, info: dict) -> None:
        self.driver.observe(obs, info)
        self.truth.observe(obs, info)
        for m in self.models.values():
            m.observe(obs, info)
        self.t += 1

    def candidate_sets(self, obs: dict, info: dict) -> dict[str, torch.Tensor]:
        """{set: (K, H, 2)} at this decision; the planner set only when the driver sampled."""
        out = {}
        if "planner" in self.sets and self._cand is not None:
            out["planner"] = self._cand
        if "diverse" in self.sets:
            d = self.diverse
            to_box = np.asarray(info["object_pose"][:2], np.float64) - obs["ee_pose"][:2]
            aim = float(np.arctan2(to_box[1], to_box[0]))
            out["diverse"] = torch.cat([d["pushes"], macros(d["angle"], d["speed"], aim)])
        return out

    def act(self, obs: dict, info: dict):
        self._cand = None
        u, log = self.driver.act(obs, info)
        if self.primitive:
            if log["planned"] and self.t >= self.start and self._cand is not None:
                self._score_primitives(obs, info)
        elif self.t >= self.start and (self.t - self.start) % self.every == 0:
            now = np.asarray(info["object_pose"], dtype=np.float64)
            cost = self.driver.cost
            for set_name, cand in self.candidate_sets(obs, info).items():
                truth = self.truth.rollout(cand)  # the env is still at the state planned for
                t_terms = cost_terms(cost, truth, cand)  # one truth for every model
                for name, m in self.models.items():
                    pred = m.rollout(cand)
                    rec = decision_stats(cost, cand, truth, pred, now, self.min_yaw, t_terms)
                    rec["contact"] = bool(cost.in_contact)
                    rec["step"] = self.t
                    self.records[set_name][name].append(rec)
        return u, log

    def _score_primitives(self, obs: dict, info: dict) -> None:
        cand = self._cand
        now = np.asarray(info["object_pose"], dtype=np.float64)
        truth = self.truth.rollout(cand)
        contact = float(np.asarray(obs["tactile"])[..., 0].sum()) > self.limits.contact_threshold
        tw = self.driver.config.time_weight
        for name, m in self.models.items():
            pred = m.rollout(cand)
            rec = primitive_stats(cand, truth, pred, now, obs["desired_goal"], self.tols, tw,
                                  self.min_yaw)  # fmt: skip
            rec["contact"] = bool(contact)
            rec["step"] = self.t
            self.records["planner"][name].append(rec)


SPREADS = ("spread_true_cm", "spread_pred_cm", "spread_true_deg", "spread_pred_deg")
STAT_KEYS = (*METRICS, "pos_still_cm", "yaw_still_deg", *SPREADS, "goal_share")
SUBSETS = ("all", "contact")  # every decision point / those with the fingertip in contact


def diverse_plan(horizon: int, directions: int, speeds: list[float], n_macros: int) -> dict:
    """The diverse set's fixed parts (see ``RankingProbe``): straight pushes and macro plan."""
    angle, speed = macro_plan(horizon, n_macros, speeds)
    return {"pushes": straight_pushes(horizon, directions, speeds), "angle": angle, "speed": speed}


def run_job(job: dict) -> dict:
    """One episode (a worker process): per set and model the decision points' records."""
    cfg = BenchConfig(**job["cfg"])
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // cfg.workers))
    env = get_env("visually_identical", cfg.object_set, job["env_kwargs"])  # the suite's
    seed = job["seed"]
    driver = make_controller(job["driver"], cfg, seed=seed)
    models = {m: make_controller(m, cfg, seed=seed).predictor for m in job["models"]}
    d = job["diverse"]
    diverse = diverse_plan(cfg.planner.horizon, d["directions"], d["speeds"], d["macros"])
    probe = RankingProbe(
        driver, models, job["every"], job["min_yaw"], job["sets"], diverse, job["start"]
    )
    t0 = time.perf_counter()
    log = run_episode(env, probe, seed=seed, options=job["task"], max_steps=job["budget"],
                      success_rule=job["success_rule"])  # fmt: skip
    return {
        "episode": job["episode"],
        "seed": seed,
        "decisions": {s: len(next(iter(r.values()), [])) for s, r in probe.records.items()},
        "driver_success": bool(log.summary["success"]),
        "records": probe.records,
        "wall_s": time.perf_counter() - t0,
    }


def _stat(values) -> dict:
    """Mean, 95% t interval and count of the finite values (None / NaN left out)."""
    v = np.array([np.nan if x is None else x for x in values], dtype=np.float64)
    v = v[np.isfinite(v)]
    mean, lo, hi = mean_ci(v)
    return {"mean": mean, "ci": [lo, hi], "n": len(v)}


def summarise(episodes: list[dict], models: list[str], set_name: str, subset: str = "all"):
    """Per model and metric the mean over the set's decision points (of ``subset``) with its
    95% interval; paired per-decision differences of every model against the first."""
    recs = {m: [r for e in episodes for r in e["records"][set_name][m]] for m in models}
    keep = [subset == "all" or r["contact"] for r in recs[models[0]]]
    recs = {m: [r for r, k in zip(rs, keep, strict=True) if k] for m, rs in recs.items()}
    rows = {m: {k: _stat([r[k] for r in recs[m]]) for k in STAT_KEYS} for m in models}
    for m in models:
        rows[m]["decisions"] = len(recs[m])
    base = models[0]
    paired = {
        f"{m} - {base}": {
            k: _stat([a[k] - b[k] for a, b in zip(recs[m], recs[base], strict=True)])
            for k in METRICS
        }
        for m in models[1:]
    }
    return {"rows": rows, "paired": paired}


def print_report(summary: dict, set_name: str, subset: str) -> None:
    def cell(x: dict, digits: int = 2) -> str:
        return f"{x['mean']:.{digits}f} [{x['ci'][0]:.{digits}f}, {x['ci'][1]:.{digits}f}]"

    print(f"\n## {set_name} candidates vs the simulator, {subset} decision points "
          "(mean [95% CI] over decision points)")  # fmt: skip
    print("| model | decisions | rho goal | regret goal | regret / range | spread ratio pos "
          "| spread ratio yaw | turn sign | rho cost | true spread cm / deg |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for m, r in summary["rows"].items():
        cells = " | ".join(cell(r[k]) for k in PAIRED_COLUMNS)
        spread = f"{r['spread_true_cm']['mean']:.2f} / {r['spread_true_deg']['mean']:.2f}"
        print(f"| {m} | {r['decisions']} | {cells} | {spread} |")
    share = next(iter(summary["rows"].values()))["goal_share"]
    print(f"\nThe goal terms' share of the true cost's rank variance (rho^2, goal vs whole "
          f"cost on the simulator's outcomes): {cell(share)}")  # fmt: skip
    if summary["paired"]:
        print(f"\nPaired per-decision differences ({set_name}, {subset}, 95% CI):")
        print("| pair | rho goal | regret goal | regret / range | spread ratio pos "
              "| spread ratio yaw | turn sign | rho cost |")  # fmt: skip
        print("|---|---|---|---|---|---|---|---|")
        for pair, d in summary["paired"].items():
            cells = " | ".join(cell(d[k]) for k in PAIRED_COLUMNS)
            print(f"| {pair} | {cells} |")


@dataclass
class RankingConfig:
    """The probe's models, driver, episodes and candidate sets."""

    models: list[str] = option(
        default_factory=lambda: ["svg", "spots", "spots-anaesthetised"],
        help="push_to_goal --predictor specs of world models (arms or checkpoint directories; "
        "oracle, oracle-blind: the simulator with the true / a uniform friction belief); "
        "the first is the paired baseline",
        nargs="+",
    )
    driver: str = option("oracle", help="the MPC whose episodes are probed")
    sets: list[Literal["planner", "diverse"]] = option(
        default_factory=lambda: list(SETS),
        help="candidate sets scored at each decision: the driver planner's first iteration, "
        "and the fixed diverse set (straight pushes + macro actions)",
        nargs="+",
    )
    directions: int = option(32, help="diverse set: straight-push directions")
    speeds: list[float] = option(
        default_factory=lambda: [0.5, 1.0],
        help="diverse set: push speeds |u| (units of the env's max speed), in (0, 1]",
        nargs="+",
    )
    macros: int = option(12, help="diverse set: macro actions (push, then turn; 0 = none)")
    suite: str = option(
        "turn", help="task suite (envs.tasks.SUITES), run with its occlusion and success rule"
    )
    episodes: int = option(20, help="paired episodes")
    seed: int = option(1, help="episode seed (0 = the reporting seed)")
    every: int = option(2, help="steps between decision points")
    start_step: int = option(0, help="first decision point (the approach moves no box)")
    planner: PlannerOptions = option(
        default_factory=lambda: PlannerOptions(horizon=10, population=64, action_repeat=2),
        help="the driver's planner: the planner set is its first iteration's candidates "
        "(--population sequences of --horizon actions); the diverse set has its horizon",
    )
    max_steps: int | None = option(None, help="control steps per episode (default: the suite's)")
    min_yaw_deg: float = option(2.0, help="smallest true turn counted for the turn sign")
    workers: int = option(min(2, os.cpu_count() or 1), help="episode worker processes")
    json: Path | None = option(None, help="write config, summary and episodes as JSON")

    def __post_init__(self) -> None:
        for name in ("episodes", "every", "workers", "directions"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")
        for name in ("macros", "start_step"):
            if getattr(self, name) < 0:
                flag = name.replace("_", "-")
                raise ValueError(f"--{flag} must be >= 0, got {getattr(self, name)}")
        bad = [s for s in self.speeds if not 0 < s <= 1]
        if bad:
            raise ValueError(f"--speeds must lie in (0, 1], got {bad}")
        if len(set(self.sets)) != len(self.sets):
            raise ValueError(f"--sets names a set twice: {self.sets}")
        k = self.planner.population
        if k is not None and k < 2:
            raise ValueError(f"--population must be >= 2 (a ranking needs two candidates), got {k}")
        bench = self.bench()  # the specs, the suite and the planner check themselves
        if is_primitive(self.driver) and self.sets != ["planner"]:
            raise ValueError(f"--driver {self.driver} plans over push primitives: it is probed "
                             "on its own candidates, --sets planner")  # fmt: skip
        if is_primitive(self.driver):  # 40-step candidates: models that predict any length
            other = [m for m in self.models if not is_primitive(m)]
            if other:
                raise ValueError(
                    f"--models {' '.join(other)}: a primitive driver's candidates are whole "
                    "primitives; give arms that plan them (oracle-primitive, "
                    "oracle-primitive-blind, vision-primitive, svg-primitive, spots-primitive, ...)"
                )
        for m in self.models:  # a head scores candidates of exactly its trained lookahead
            if is_primitive(m):
                continue  # chained heads and the simulator take any length
            if is_head(m):
                h = bench.planner_config(m).horizon
                if h != self.planner.horizon:
                    raise ValueError(f"--horizon {self.planner.horizon}: head arm {m} predicts "
                                     f"exactly {h} steps; give --horizon {h}")  # fmt: skip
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
    "wall_s"} (also written to --json); summary[set][subset] = {"rows", "paired"}."""
    bench = cfg.bench()
    cfg_dict = {k: v for k, v in vars(bench).items() if not k.startswith("_")}
    diverse = {"directions": cfg.directions, "speeds": cfg.speeds, "macros": cfg.macros}
    extra = {"cfg": cfg_dict, "driver": cfg.driver, "models": cfg.models, "every": cfg.every,
             "min_yaw": cfg.min_yaw_deg, "sets": cfg.sets, "diverse": diverse,
             "start": cfg.start_step}  # fmt: skip
    jobs = [{**t, **extra} for t in make_tasks("visually_identical", cfg.suite, bench)]
    t0 = time.perf_counter()
    if cfg.workers == 1:
        episodes = [run_job(j) for j in tqdm(jobs, desc="episodes", unit="ep")]
    else:
        with mp.get_context("spawn").Pool(cfg.workers) as pool:
            episodes = list(
                tqdm(pool.imap(run_job, jobs), total=len(jobs), desc="episodes", unit="ep")
            )
    summary = {
        s: {sub: summarise(episodes, cfg.models, s, sub) for sub in SUBSETS} for s in cfg.sets
    }
    for s in cfg.sets:
        for sub in SUBSETS:
            print_report(summary[s][sub], s, sub)
    decisions = {s: sum(e["decisions"][s] for e in episodes) for s in cfg.sets}
    wall = time.perf_counter() - t0
    print(f"\n{len(episodes)} episodes, decision points per set {decisions}, {wall:.0f} s")
    config = asdict(cfg) | {"json": None if cfg.json is None else str(cfg.json)}
    s = bench.suite_settings(cfg.suite)
    config["suite_settings"] = {"env_kwargs": s.env_kwargs, "success_rule": s.success_rule}
    report = {"config": config, "summary": summary, "episodes": episodes, "wall_s": wall}
    if cfg.json is not None:
        write_json(cfg.json, report)
    return report


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    return cli_main(RankingConfig, run, argv, prog=PROG, description=__doc__, resumable=False)


if __name__ == "__main__":
    sys.exit(main())
