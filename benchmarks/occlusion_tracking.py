"""Open-loop tracking under occlusion: how far off is each belief 10 steps into the dark?

    python benchmarks/occlusion_tracking.py --driver spots --episodes 10 --seed 1 \\
        --json results/occlusion_tracking.json --csv results/occlusion_tracking.csv

Issue 25, item 5. A driver (``--driver``: any ``push_to_goal.py`` arm, default the SPOTS head
MPC) runs the paired episodes of ``--suite`` with the camera occluded: the suite's occlusion
(``turn-occluded``: from the first contact to the end) or, for a suite without one,
``after_contact`` (from the first contact to the end, or ``--occlusion-steps`` frames);
``--occlusion`` replaces either. The episodes end by the suite's success rule unless
``--success-rule`` replaces it. Beside it,
passively (fed the same observations, never acting), run the vision-only brackets
(``OraclePredictor(vision_only=True)``) and every head of ``--heads`` (``DynamicsPredictor``,
its ``StateTracker`` and world-model beliefs filtered over the whole episode). At every
occluded step t that has ``--horizon`` (10) further steps, each row predicts the object's pose
at t + 10 after the actions the driver then executed (t .. t + 9), and is scored against the
true pose there:

- ``still``: the object stands where the camera last saw it (the last confident marker
  estimate: the heads' anchor, what a controller without a model plans from);
- ``still-true``: the same from the true pose at the last seen frame (perfect vision);
- ``oracle-vision``: the vision-only bracket: its belief at t (the last seen state carried
  through the executed actions by the simulator with uniform friction), simulated through the
  executed actions t .. t + 9 with the same blind belief (the best estimate without touch);
- ``oracle-vision-patch``: the same with the true patch: the simulator is deterministic and
  the robot state exact, so this row is 0 (the check of the bookkeeping);
- ``oracle-vision-touch``: the touch bracket (``OraclePredictor(belief="touch")``, its
  default noise): the most probable patch hypothesis' carried state at t, simulated with that
  patch (the best estimate with vision, touch and the physics up to the patch);
- one row per head: the head's prediction at step 10 of the executed sequence from its
  features at t (the anchor plus the predicted change, the members' mean). The learned touch
  filter (``vision-touch-primitive``, ``controller.touch_filter``) is such a head: the
  ``vision`` head from the filter's most probable hypothesis' carried pose, the learned
  counterpart of the ``oracle-vision-touch`` row.

Per row: mean position error (cm) and yaw error (deg) at step 10, with 95% percentile
bootstrap intervals over the decision points resampled by episode (``--bootstrap`` resamples;
the points of one episode are correlated, so whole episodes are drawn); the paired per-point
differences of every row against ``still`` and against ``oracle-vision`` with the same
resampling. No intervals below 2 episodes.

Use tuning seeds (``--seed 1``, the default, gives episodes 100000+); ``--seed 0`` is the
reporting seed: allowed, to measure the closing figures, with a note on stderr.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tqdm import tqdm

from benchmarks.arms import HEAD_ARMS, head_arm, is_head
from benchmarks.common import BenchConfig, get_env, make_controller, make_tasks
from benchmarks.stats import cluster_means
from controller import run_episode
from controller.base import Controller
from controller.dynamics import DynamicsPredictor, StateTracker
from controller.predictors import OraclePredictor
from core.cli import cli_main, option
from core.io import check_writable, write_csv, write_json
from envs import physics
from envs.tasks import get_suite
from worldmodel.models.dynamics import read_dynamics_meta

PROG = "occlusion_tracking"
STILL, STILL_TRUE = "still", "still-true"
VISION, VISION_PATCH, VISION_TOUCH = "oracle-vision", "oracle-vision-patch", "oracle-vision-touch"
# row -> OraclePredictor belief
BRACKETS = {VISION: "blind", VISION_PATCH: "true", VISION_TOUCH: "touch"}
BASELINES = (STILL, VISION)  # the paired differences are taken against these rows
DEFAULT_HEADS = ("vision", "svg", "spots", "spots-anaesthetised")
BOOTSTRAP_SEED = 0  # one fixed resampling: the same data give the same intervals


def cluster_bootstrap(values, clusters, n_boot: int, level: float = 0.95):
    """(mean, low, high) of the mean of ``values`` (N,) with a percentile bootstrap interval
    that resamples whole clusters (``clusters`` (N,): the episode of each value) with
    replacement: correlated points of one episode count as one draw. Non-finite values are
    left out; nan bounds with fewer than 2 clusters, nan everything without values."""
    v = np.asarray(values, dtype=np.float64)
    c = np.asarray(clusters)
    keep = np.isfinite(v)
    v, c = v[keep], c[keep]
    if v.size == 0:
        return (float("nan"),) * 3
    mean = float(v.mean())
    if len(np.unique(c)) < 2:
        return (mean, float("nan"), float("nan"))
    boot = cluster_means(v, c, n_boot, np.random.default_rng(BOOTSTRAP_SEED))
    lo, hi = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2])
    return (mean, float(lo), float(hi))


def pose_error(pred, true) -> tuple[float, float]:
    """(position error cm, |yaw error| deg) of a predicted pose (3,) against the true one."""
    p, t = np.asarray(pred, np.float64), np.asarray(true, np.float64)
    pos = 100 * float(np.linalg.norm(p[:2] - t[:2]))
    return pos, float(np.degrees(abs(physics.wrap(p[2] - t[2]))))


class _RecordedState:
    """Stands in for a ``StateTracker``: ``raw()`` returns a state recorded earlier."""

    def __init__(self, raw: dict) -> None:
        self._raw = raw

    def raw(self) -> dict:
        return dict(self._raw)


@contextlib.contextmanager
def recorded_features(pred: DynamicsPredictor, raw: dict) -> Iterator[None]:
    """Inside the block ``pred.rollout`` predicts from the raw state ``raw`` (its tracker's
    ``raw()`` at an earlier step) instead of the current one: the head's own feature and
    anchor code, on the features it had when the executed sequence began."""
    tracker = pred.tracker
    pred.tracker = _RecordedState(raw)
    try:
        yield
    finally:
        pred.tracker = tracker


class TrackingProbe(Controller):
    """Drives with ``driver``; passively runs the vision-only brackets and ``heads`` ({row:
    DynamicsPredictor}) on the same observations, and scores every row's pose at step
    ``horizon`` of the executed actions from each occluded step (module docstring).

    ``points`` (after an episode): one record per decision point, {"t", "since_seen",
    "marker_stale", "errors": {row: {"pos_cm", "yaw_deg"}}}; ``occluded_steps``: the occluded
    frames after reset."""

    def __init__(self, driver, heads: dict[str, DynamicsPredictor], horizon: int) -> None:
        self.driver, self.heads, self.horizon = driver, dict(heads), horizon
        self.brackets = {row: OraclePredictor(b, vision_only=True) for row, b in BRACKETS.items()}
        self.marker = StateTracker()  # the last confident marker estimate (the heads' anchor)
        self.name = f"tracking({driver.name})"

    def reset(self, env, obs: dict, info: dict) -> None:
        self.env = env.unwrapped
        self.driver.reset(env, obs, info)
        for p in (*self.brackets.values(), *self.heads.values()):
            p.reset(env, obs, info)
        self.marker.reset(env, obs, info)
        self.t = 0
        self.executed: list[np.ndarray] = []  # (2,) float64: what env.step received
        self.pending: dict[int, dict] = {}  # occluded step -> what the rows need at t + H
        self.points: list[dict] = []
        self.occluded_steps = 0
        self._seen = (0, np.asarray(info["object_pose"], np.float64).copy())  # reset: truth
        self._record(info)

    def act(self, obs: dict, info: dict):
        u, log = self.driver.act(obs, info)
        # run_episode sends float32 and the env clips in float64: the same values here
        self.executed.append(np.asarray(u, dtype=np.float32).astype(np.float64))
        return u, log

    def observe(self, obs: dict, info: dict) -> None:
        self.driver.observe(obs, info)
        for p in (*self.brackets.values(), *self.heads.values()):
            p.observe(obs, info)
        self.marker.observe(obs, info)
        self.t += 1
        self.occluded_steps += bool(info["occluded"])
        if "sim_error" in info:  # a failed simulation: no truth to score against
            self.pending.clear()
            return
        start = self.t - self.horizon
        if start in self.pending:
            self._score(start, self.pending.pop(start), info)
        self._record(info)

    def _record(self, info: dict) -> None:
        """Keep what each row needs to predict from step ``self.t``, if it is occluded."""
        if not info["occluded"]:
            self._seen = (self.t, np.asarray(info["object_pose"], np.float64).copy())
            return
        raw = self.marker.raw()
        brackets = {}
        for row, p in self.brackets.items():
            # the bracket's believed state now (true robot, carried objects; the truth before
            # any carry) and its belief about the patch: what its own rollouts start from,
            # read from the predictor (it has no public accessor) rather than rebuilt here
            state = p._plan_state if p._plan_state is not None else self.env.get_sim_state()
            brackets[row] = (state.copy(), p._belief)
        self.pending[self.t] = {
            "still": raw["obj_vision"].copy(),
            "marker_stale": int(raw["vision_stale"]),
            "seen": self._seen,
            "brackets": brackets,
            "heads": {row: p.tracker.raw() for row, p in self.heads.items()},
        }

    def _score(self, t: int, rec: dict, info: dict) -> None:
        """The rows' poses at step t + H of the executed actions, against the truth now."""
        true = np.asarray(info["object_pose"], np.float64)
        acts = np.stack(self.executed[t : t + self.horizon])[None]  # (1, H, 2)
        seen_t, seen_pose = rec["seen"]
        pred = {STILL: rec["still"], STILL_TRUE: seen_pose}
        for row, (state, belief) in rec["brackets"].items():
            out = self.env.oracle_rollout(acts, belief=belief, state=state)
            pred[row] = out["object_pose"][0, -1]
        cand = torch.as_tensor(acts, dtype=torch.float32)
        for row, p in self.heads.items():
            with recorded_features(p, rec["heads"][row]):
                pred[row] = p.rollout(cand)["object_pose"][0, -1].double().numpy()
        errors = {}
        for row, pose in pred.items():
            pos, yaw = pose_error(pose, true)
            errors[row] = {"pos_cm": pos, "yaw_deg": yaw}
        self.points.append({"t": t, "since_seen": t - seen_t, "marker_stale": rec["marker_stale"],
                            "errors": errors})  # fmt: skip


@dataclass
class TrackingConfig:
    """The driver, the heads scored, the episodes and the occlusion."""

    driver: str = option("spots", help="the arm that drives the episodes (push_to_goal.py specs)")
    heads: list[str] = option(
        default_factory=lambda: list(DEFAULT_HEADS),
        nargs="*",
        help=f"dynamics heads scored: {', '.join(HEAD_ARMS)}, vision-touch-primitive (the learned "
        "touch filter) or head:DIR[+anaesthetised]",
    )
    suite: str = option(
        "turn", help="task suite (envs.tasks.SUITES), run with its occlusion and success rule"
    )
    episodes: int = option(10, help="paired episodes")
    seed: int = option(1, help="episode seed (0: the reporting seed)")
    max_steps: int | None = option(None, help="control steps per episode (default: the suite's)")
    occlusion: Literal["after_contact", "dropout"] | None = option(
        None,
        help="camera occlusion of the env (envs.occlusion): replaces the suite's",
        unset="default: the suite's; after_contact for a suite without one",
    )
    occlusion_steps: int | None = option(
        None, help="after_contact: occluded frames from the first contact (default: to the end)"
    )
    success_rule: Literal["reached", "final"] | None = option(
        None,
        help="the driver's episodes end at the first success (reached) or run the whole "
        "budget (final), as push_to_goal.py's: replaces the suite's",
        unset="default: the suite's",
    )
    head_carry: bool = option(
        True,
        help="the heads (and a head driver) carry their own estimate through hidden frames "
        "(push_to_goal.py --head-carry); off: the recorded state, for heads over world models "
        "trained with occluded frames",
    )
    unseen_frames: Literal["hold", "filter", "predict"] = option(
        "hold", help="what the heads' world models do with an occluded frame (push_to_goal.py's)"
    )
    touch_model: Path | None = option(
        None,
        help="the touch step model of a learned touch filter head (vision-touch-primitive: the "
        "vision head from the filter's most probable carried pose)",
        unset="default: checkpoints/touch",
    )
    horizon: int = option(10, help="steps ahead scored (every head's trained lookahead)")
    bootstrap: int = option(2000, help="bootstrap resamples of the episodes (>= 100)")
    workers: int = option(min(2, os.cpu_count() or 1), help="episode worker processes")
    json: Path | None = option(None, help="write config, summary, episodes and points as JSON")
    csv: Path | None = option(None, help="write one row per decision point as CSV")

    def __post_init__(self) -> None:
        for name in ("episodes", "horizon", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")
        if self.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {self.seed}")
        if self.bootstrap < 100:
            raise ValueError(f"--bootstrap must be >= 100, got {self.bootstrap}")
        not_heads = [h for h in self.heads if not is_head(h)]
        if not_heads:
            raise ValueError(f"--heads {' '.join(not_heads)}: not a dynamics head; allowed: "
                             f"{', '.join(HEAD_ARMS)} or head:DIR[+anaesthetised]")  # fmt: skip
        if len(set(self.heads)) != len(self.heads):
            raise ValueError(f"--heads names a head twice: {' '.join(self.heads)}")
        clash = [h for h in self.heads if h in (STILL, STILL_TRUE, *BRACKETS)]
        if clash:
            raise ValueError(f"--heads {' '.join(clash)}: the name of a built-in row")
        self.bench()  # the driver, the heads, the suite and the occlusion check themselves
        for h in self.heads:
            trained = read_dynamics_meta(head_arm(h)[0])["config"]["horizon"]
            if trained != self.horizon:
                raise ValueError(f"--horizon {self.horizon}: head {h} predicts exactly "
                                 f"{trained} steps; give --horizon {trained}")  # fmt: skip
        for path, what in ((self.json, "--json"), (self.csv, "--csv")):
            if path is not None:
                check_writable(path, what)

    def bench(self) -> BenchConfig:
        """The benchmark config the driver and the heads are built from (its suite settings
        are the episodes': ``bench().suite_settings(suite)``)."""
        occlusion = self.occlusion
        if occlusion is None and get_suite(self.suite).occlusion == "none":
            occlusion = "after_contact"  # the probe measures under occlusion, so one is needed
        return BenchConfig(
            predictor=[self.driver, *self.heads],
            suite=[self.suite],
            episodes=self.episodes,
            seed=self.seed,
            max_steps=self.max_steps,
            occlusion=occlusion,
            occlusion_steps=self.occlusion_steps,
            success_rule=self.success_rule,
            head_carry=self.head_carry,
            unseen_frames=self.unseen_frames,
            touch_model=self.touch_model,
            workers=self.workers,
        )

    def rows(self) -> list[str]:
        """The scored rows in table order."""
        return [STILL, STILL_TRUE, *BRACKETS, *self.heads]


def run_job(job: dict) -> dict:
    """One episode (a worker process): its decision points and counts."""
    cfg = BenchConfig(**job["cfg"])
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // cfg.workers))
    env = get_env("visually_identical", cfg.object_set, job["env_kwargs"])  # make_tasks'
    seed = job["seed"]
    driver = make_controller(job["driver"], cfg, seed=seed)
    heads = {row: make_controller(spec, cfg, seed=seed).predictor for row, spec in job["heads"]}
    probe = TrackingProbe(driver, heads, job["horizon"])
    t0 = time.perf_counter()
    log = run_episode(env, probe, seed=seed, options=job["task"], max_steps=job["budget"],
                      success_rule=job["success_rule"])  # fmt: skip
    return {
        "episode": job["episode"],
        "seed": seed,
        "patch": job["patch"],
        "steps": log.summary["steps"],
        "occluded_steps": probe.occluded_steps,
        "decision_points": len(probe.points),
        "driver_success": bool(log.summary["success"]),
        "points": probe.points,
        "wall_s": time.perf_counter() - t0,
    }


def _stat(values, clusters, n_boot: int) -> dict:
    mean, lo, hi = cluster_bootstrap(values, clusters, n_boot)
    return {"mean": mean, "ci": [lo, hi]}


def summarise(episodes: list[dict], rows: list[str], n_boot: int) -> dict:
    """{"rows": {row: {"points", "pos_err_cm", "yaw_err_deg"}}, "paired": {"row - base":
    {"pos_err_cm", "yaw_err_deg"}}}, each figure {"mean", "ci"} (``cluster_bootstrap``)."""
    pts = [(e["episode"], p["errors"]) for e in episodes for p in e["points"]]
    ep = [e for e, _ in pts]
    keys = {"pos_err_cm": "pos_cm", "yaw_err_deg": "yaw_deg"}

    def col(row: str, key: str) -> np.ndarray:
        return np.array([err[row][key] for _, err in pts], dtype=np.float64)

    out = {"rows": {}, "paired": {}}
    for r in rows:
        out["rows"][r] = {"points": len(pts)}
        out["rows"][r] |= {k: _stat(col(r, v), ep, n_boot) for k, v in keys.items()}
    for base in BASELINES:
        for r in rows:
            if r != base:
                out["paired"][f"{r} - {base}"] = {
                    k: _stat(col(r, v) - col(base, v), ep, n_boot) for k, v in keys.items()
                }
    return out


def print_report(summary: dict, rows: list[str], episodes: list[dict], horizon: int) -> None:
    def cell(x: dict) -> str:
        return f"{x['mean']:.2f} [{x['ci'][0]:.2f}, {x['ci'][1]:.2f}]"

    occ = sum(e["occluded_steps"] for e in episodes)
    n = sum(e["decision_points"] for e in episodes)
    print(f"\n## Pose error {horizon} steps into the occlusion ({len(episodes)} episodes, {occ} "
          f"occluded steps, {n} decision points; mean [95% CI, episodes resampled])")  # fmt: skip
    print(f"| row | pos err cm | yaw err deg | pos - {STILL} | yaw - {STILL} | pos - {VISION} "
          f"| yaw - {VISION} |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        s = summary["rows"][r]
        cells = [cell(s["pos_err_cm"]), cell(s["yaw_err_deg"])]
        for base in BASELINES:
            d = summary["paired"].get(f"{r} - {base}")
            cells += ["-", "-"] if d is None else [cell(d["pos_err_cm"]), cell(d["yaw_err_deg"])]
        print(f"| {r} | {' | '.join(cells)} |")


def csv_rows(episodes: list[dict], rows: list[str]) -> list[dict]:
    """One dict per decision point: episode, seed, t, since_seen, marker_stale and per row
    ``<row>_pos_cm``, ``<row>_yaw_deg``."""
    out = []
    for e in episodes:
        for p in e["points"]:
            rec = {"episode": e["episode"], "seed": e["seed"], "t": p["t"],
                   "since_seen": p["since_seen"], "marker_stale": p["marker_stale"]}  # fmt: skip
            for r in rows:
                rec[f"{r}_pos_cm"] = p["errors"][r]["pos_cm"]
                rec[f"{r}_yaw_deg"] = p["errors"][r]["yaw_deg"]
            out.append(rec)
    return out


def run(cfg: TrackingConfig) -> dict:
    """Run the episodes; prints the table and returns {"config", "rows", "summary",
    "occluded_steps", "decision_points", "episodes", "wall_s"} (also written to --json)."""
    if cfg.seed == 0:
        print(f"{PROG}: note: --seed 0 is the reporting seed: measure with it, choose nothing "
              "on it (tuning: --seed 1)", file=sys.stderr)  # fmt: skip
    bench = cfg.bench()
    settings = bench.suite_settings(cfg.suite)
    if settings.override:
        print(settings.override)
    cfg_dict = {k: v for k, v in vars(bench).items() if not k.startswith("_")}
    # the specs as the benchmark resolved them (checkpoint paths normalised), driver first
    driver, *specs = bench.predictor
    heads = list(zip(cfg.heads, specs, strict=True))  # (row, spec)
    extra = {"cfg": cfg_dict, "driver": driver, "heads": heads, "horizon": cfg.horizon}
    jobs = [{**t, **extra} for t in make_tasks("visually_identical", cfg.suite, bench)]
    t0 = time.perf_counter()
    bar = {"total": len(jobs), "desc": PROG, "unit": "ep"}
    if cfg.workers == 1 or len(jobs) == 1:
        episodes = [run_job(j) for j in tqdm(jobs, **bar)]
    else:
        with mp.get_context("spawn").Pool(min(cfg.workers, len(jobs))) as pool:
            episodes = list(tqdm(pool.imap(run_job, jobs), **bar))
    rows = cfg.rows()
    summary = summarise(episodes, rows, cfg.bootstrap)
    print_report(summary, rows, episodes, cfg.horizon)
    wall = time.perf_counter() - t0
    report = {
        "config": asdict(cfg) | {k: None if v is None else str(v)
                                 for k, v in (("json", cfg.json), ("csv", cfg.csv))}
        | {"suite_settings": {"env_kwargs": settings.env_kwargs,
                              "success_rule": settings.success_rule}},
        "rows": rows,
        "summary": summary,
        "occluded_steps": sum(e["occluded_steps"] for e in episodes),
        "decision_points": sum(e["decision_points"] for e in episodes),
        "episodes": episodes,
        "wall_s": wall,
    }  # fmt: skip
    print(f"\n{len(episodes)} episodes, {report['occluded_steps']} occluded steps, "
          f"{report['decision_points']} decision points, {wall:.0f} s")  # fmt: skip
    if cfg.json is not None:
        write_json(cfg.json, report)
        print(f"wrote {cfg.json}")
    if cfg.csv is not None:
        write_csv(cfg.csv, csv_rows(episodes, rows))
        print(f"wrote {cfg.csv}")
    return report


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    return cli_main(TrackingConfig, run, argv, prog=PROG, description=__doc__, resumable=False)


if __name__ == "__main__":
    sys.exit(main())
