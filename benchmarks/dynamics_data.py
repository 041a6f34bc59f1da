"""Counterfactual branch data for pose-space dynamics heads (issue 24's ladder and recipe).

    python benchmarks/dynamics_data.py --out data/dynamics/r0 --episodes 60 --seed 5

A driver runs push episodes on training tasks (``--suite turn``, the seen patches, data seeds
apart from the benchmark's 0 and the tuning 1). At every ``--every``-th step the state is
recorded (``controller.dynamics.StateTracker.raw()``: fingertip, true and marker-estimated
object pose, taxels, last action, patch, the beliefs of ``--beliefs`` world models) and
``--branches`` action sequences of ``--horizon`` steps are rolled out on the simulator from
the true state (the episode itself continues unchanged):

- straight pushes in ``--directions`` world directions at speeds 0.5 and 1.0, held;
- 8 pushes aimed at the object (within +-45 deg of the fingertip-to-object direction);
- the rest: the driver's current action plus held Gaussian noise (std 0.1-0.8, held 1-3 steps,
  as ``envs.collection.branches``), the neighbourhood a sampling planner searches.

One-step touch samples (``--touch-steps N``, for the learned touch filter, ``benchmarks/
train_touch.py``): at every control step, the executed action and N - 1 others (half aimed at
the object, half anywhere) are each simulated one step from the true state under every
``--touch-patches`` hypothesis (``envs.oracle.carry_step``): the object's pose after it and the
taxels it read. Rows ``touch_*`` (one per control step): ``touch_ee_xy``, ``touch_obj``,
``touch_prev_action``, ``touch_actions`` (N, 2), ``touch_next`` (P, N, 3), ``touch_taxels``
(P, N, 4, 4, 3); ``touch_patches`` names the P hypotheses. The default hypotheses are the seen
patches; a folder recorded with the unseen corners among them is an evaluation set (the
trainer never fits on them).

Drivers (``--driver``): ``heuristic`` (the scripted pusher with exploration noise: per episode a
std in [0, ``--noise``], each draw held 3 steps) or any MPC arm of ``push_to_goal.py`` (e.g. a
head's ``head:DIR``: on-policy aggregation, the states the model's own MPC visits), also with
the exploration noise. One ``episode-NNNNN.npz`` per episode (written atomically; a rerun skips
the episodes already there, so an interrupted collection resumes; ``manifest.json`` refuses a
rerun with other settings). The episodes run with the suite's camera occlusion and success rule
(``--suite turn-occluded``: hidden from the first contact, the whole budget) unless
``--occlusion`` / ``--occlusion-steps`` / ``--success-rule`` replace them.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tqdm import tqdm

from benchmarks.arms import world_model_dir
from benchmarks.common import (
    BenchConfig,
    PlannerOptions,
    SuiteRunSettings,
    get_env,
    make_controller,
    suite_run_settings,
)
from benchmarks.provenance import code_version
from controller import run_episode
from controller.base import Controller
from controller.baselines import HeuristicController
from controller.dynamics import StateTracker
from controller.predictors import WorldModelPredictor
from core.cli import UsageError, cli_main, option
from core.io import atomic_path, write_json
from core.patches import FRICTION_PATCHES, SEEN_PATCHES
from envs.oracle import carry_step
from envs.physics import pose_from_qpos
from envs.tasks import sample_task
from worldmodel.checkpoint import read_meta

PROG = "dynamics_data"
AIMED = 8  # branches aimed at the object
SPEEDS = (0.5, 1.0)


@dataclass
class DynamicsDataConfig:
    """Where to write, which episodes, which driver, which branches."""

    out: Path = option(help="output folder (episode-NNNNN.npz + manifest.json)")
    episodes: int = option(60, help="episodes to collect")
    seed: int = option(5, help="data seed: episode seeds seed*100000 + i (0, 1 are reserved)")
    suite: str = option(
        "turn", help="task suite (envs.tasks.SUITES), run with its occlusion and success rule"
    )
    patches: list[str] = option(
        default_factory=lambda: list(SEEN_PATCHES),
        nargs="+",
        help="friction patches cycled over the episodes (never the unseen corners)",
    )
    object_set: Literal["seen", "unseen"] = option("seen", help="object set")
    max_steps: int | None = option(None, help="control steps per episode (default: the suite's)")
    occlusion: Literal["none", "after_contact", "dropout"] | None = option(
        None,
        help="camera occlusion of the env (envs.occlusion), as push_to_goal.py's: replaces the "
        "suite's",
        unset="default: the suite's",
    )
    occlusion_steps: int | None = option(
        None, help="after_contact: occluded frames from the first contact (default: to the end)"
    )
    success_rule: Literal["reached", "final"] | None = option(
        None,
        help="episode end (envs.tasks.SUCCESS_RULES): reached = at the first success; "
        "final = the whole budget, so states past the goal (and long occlusions) are recorded; "
        "replaces the suite's",
        unset="default: the suite's",
    )
    driver: str = option("heuristic", help="heuristic, or an MPC arm of push_to_goal.py")
    noise: float = option(0.4, help="exploration noise: per episode std drawn in [0, noise]")
    driver_repeat: int = option(
        2, help="an MPC driver's planner: perturbations held this many steps (--action-repeat)"
    )
    driver_unseen_frames: Literal["hold", "filter", "predict"] = option(
        "hold",
        help="a head driver's world models on occluded frames (push_to_goal.py --unseen-frames; "
        "filter for heads over world models trained with occluded frames)",
    )
    every: int = option(2, help="record and branch every N steps")
    branches: int = option(64, help="action sequences per recorded state")
    directions: int = option(12, help="straight-push directions (x 2 speeds)")
    horizon: int = option(10, help="steps per branch")
    beliefs: list[str] = option(
        default_factory=lambda: ["svg", "spots"],
        nargs="*",
        help="world models whose belief is recorded: shipped names (checkpoints/<name>) or "
        "checkpoint directories",
    )
    touch_steps: int = option(
        0,
        help="one-step touch samples per control step (the executed action + N-1 others) "
        "under every --touch-patches hypothesis; 0: none",
    )
    touch_patches: list[str] = option(
        default_factory=lambda: list(SEEN_PATCHES),
        nargs="+",
        help="the patch hypotheses of the touch samples (an evaluation set may name the unseen "
        "corners: train_touch.py fits on the seen ones only)",
    )
    workers: int = option(min(2, os.cpu_count() or 1), help="episode worker processes")

    def __post_init__(self) -> None:
        if self.seed in (0, 1):
            raise ValueError(f"--seed {self.seed}: 0 reports and 1 tunes; use another data seed")
        for name in ("episodes", "every", "branches", "directions", "horizon", "workers",
                     "max_steps"):  # fmt: skip
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")
        if self.branches < 2 * self.directions + AIMED:
            raise ValueError(
                f"--branches {self.branches}: needs >= 2 x --directions + {AIMED} = "
                f"{2 * self.directions + AIMED}"
            )
        if self.touch_steps < 0:
            raise ValueError(f"--touch-steps must be >= 0, got {self.touch_steps}")
        bad = [p for p in self.touch_patches if p not in FRICTION_PATCHES]
        if bad or len(set(self.touch_patches)) != len(self.touch_patches):
            raise ValueError(f"--touch-patches {self.touch_patches}: distinct names of "
                             f"{list(FRICTION_PATCHES)}")  # fmt: skip
        bad = [p for p in self.patches if p not in SEEN_PATCHES]
        if bad:
            raise ValueError(f"--patches {bad}: training data uses only {list(SEEN_PATCHES)}")
        if not 0 <= self.noise <= 2:
            raise ValueError(f"--noise {self.noise}: allowed [0, 2]")
        self.settings()  # an unknown suite or a bad occlusion setting is refused here

    def settings(self) -> SuiteRunSettings:
        """The env options and success rule of the episodes: the suite's, or the options'."""
        return suite_run_settings(self.suite, self.occlusion, self.occlusion_steps,
                                  success_rule=self.success_rule)  # fmt: skip

    def manifest(self) -> dict:
        """The settings a resumed collection must share: the occlusion and rule the episodes
        run with (the suite's or the options'); settings at None / "none" / "reached" are left
        out, so folders collected before an option existed still resume."""
        d = asdict(self)
        for k in ("out", "workers", "episodes"):
            d.pop(k)
        if self.driver == "heuristic":
            d.pop("driver_repeat")  # no planner
        if self.driver == "heuristic" or self.driver_unseen_frames == "hold":
            d.pop("driver_unseen_frames")  # the default: folders collected before it resume
        run = self.settings()
        d["occlusion"] = run.env_kwargs.get("occlusion", "none")
        d["occlusion_steps"] = run.env_kwargs.get("occlusion_steps")
        d["success_rule"] = run.success_rule
        if d["success_rule"] == "reached":
            d.pop("success_rule")  # the default: folders collected before the option resume
        if not self.touch_steps:  # off: folders collected before the option resume
            d.pop("touch_steps")
            d.pop("touch_patches")
        return {k: v for k, v in d.items() if v is not None and v != "none"}


def branch_set(rng, cfg: DynamicsDataConfig, u: np.ndarray, aim: float) -> np.ndarray:
    """(branches, horizon, 2) float32 candidate sequences (see the module docstring)."""
    h = cfg.horizon
    ang = 2 * np.pi * np.arange(cfg.directions) / cfg.directions
    dirs = np.stack([np.cos(ang), np.sin(ang)], -1)
    straight = [s * d for s in SPEEDS for d in dirs]
    aimed_ang = aim + rng.uniform(-np.pi / 4, np.pi / 4, AIMED)
    aimed = list(np.stack([np.cos(aimed_ang), np.sin(aimed_ang)], -1))
    seqs = [np.repeat(v[None], h, 0) for v in (*straight, *aimed)]
    for _ in range(cfg.branches - len(seqs)):
        std, hold = rng.uniform(0.1, 0.8), int(rng.integers(1, 4))
        knots = rng.standard_normal((-(-h // hold), 2)).repeat(hold, 0)[:h]
        seqs.append(u[None] + std * knots)
    return np.clip(np.stack(seqs), -1, 1).astype(np.float32)


def touch_actions(rng, n: int, u: np.ndarray, aim: float) -> np.ndarray:
    """(n, 2) one-step actions: the executed ``u`` first, then (n - 1) // 2 aimed at the object
    (within +-45 deg of ``aim``, speed 0.3-1) and the rest uniform over the unit disc."""
    m = n - 1
    aimed = m // 2
    ang = np.concatenate([aim + rng.uniform(-np.pi / 4, np.pi / 4, aimed),
                          rng.uniform(-np.pi, np.pi, m - aimed)])  # fmt: skip
    speed = np.concatenate([rng.uniform(0.3, 1.0, aimed), np.sqrt(rng.uniform(0, 1, m - aimed))])
    rest = speed[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    return np.clip(np.concatenate([u[None], rest]), -1, 1).astype(np.float32)


def touch_sample(env, actions: np.ndarray, patches: list[str]) -> dict[str, np.ndarray]:
    """Each of ``actions`` (N, 2) simulated one step from the env's current state under each
    patch hypothesis: ``touch_next`` (P, N, 3) target pose after, ``touch_taxels`` (P, N, 4, 4,
    3) the taxels it read. The env is unchanged."""
    u = env.unwrapped
    state = u.get_sim_state()
    nxt = np.zeros((len(patches), len(actions), 3), np.float64)
    tax = np.zeros((len(patches), len(actions), 4, 4, 3), np.float32)
    for i, patch in enumerate(patches):
        for j, a in enumerate(actions):
            objects, taxels = carry_step(u, state, a.astype(np.float64), {"friction_patch": patch})
            nxt[i, j] = pose_from_qpos(np.asarray(objects[0][:7], np.float64))
            tax[i, j] = taxels
    return {"touch_next": nxt, "touch_taxels": tax}


class BranchRecorder(Controller):
    """Drives with ``driver`` plus held exploration noise; records states and branches."""

    def __init__(self, driver, tracker: StateTracker, cfg: DynamicsDataConfig, seed: int):
        self.driver, self.tracker, self.cfg = driver, tracker, cfg
        self.rng = np.random.default_rng(seed)
        self.name = f"branches({driver.name})"

    def reset(self, env, obs, info):
        self.env = env
        self.driver.reset(env, obs, info)
        self.tracker.reset(env, obs, info)
        self.std = self.rng.uniform(0, self.cfg.noise)
        self.t, self.eps = 0, np.zeros(2)
        self.rows: list[dict] = []
        self.touch_rows: list[dict] = []

    def observe(self, obs, info):
        self.driver.observe(obs, info)
        self.tracker.observe(obs, info)
        self.t += 1

    def act(self, obs, info):
        u, log = self.driver.act(obs, info)
        if self.t % 3 == 0:
            self.eps = self.rng.standard_normal(2) * self.std
        u = np.clip(np.asarray(u, np.float64) + self.eps, -1, 1)
        to_box = np.asarray(info["object_pose"][:2]) - np.asarray(obs["ee_pose"][:2])
        if self.cfg.touch_steps:
            raw = self.tracker.raw()
            acts = touch_actions(self.rng, self.cfg.touch_steps, u,
                                 float(np.arctan2(to_box[1], to_box[0])))  # fmt: skip
            self.touch_rows.append({
                "touch_ee_xy": raw["ee_xy"], "touch_obj": raw["obj_true"],
                "touch_prev_action": raw["prev_action"], "touch_step": self.t,
                "touch_actions": acts, **touch_sample(self.env, acts, self.cfg.touch_patches),
            })  # fmt: skip
            u = acts[0].astype(np.float64)  # the float32 action the samples simulated
        if self.t % self.cfg.every == 0:
            cand = branch_set(self.rng, self.cfg, u, float(np.arctan2(to_box[1], to_box[0])))
            out = self.env.unwrapped.oracle_rollout(cand.astype(np.float64))
            self.rows.append({
                **self.tracker.raw(),
                "step": self.t,
                "actions": cand,
                "outcome": np.asarray(out["object_pose"], np.float32),
                "contact": np.asarray(out["contact"], bool),
            })  # fmt: skip
        return u, log


def _bench(cfg: DynamicsDataConfig) -> BenchConfig:
    return BenchConfig(predictor=[cfg.driver], object_set=cfg.object_set, workers=1,
                       suite=[cfg.suite], occlusion=cfg.occlusion,
                       occlusion_steps=cfg.occlusion_steps, success_rule=cfg.success_rule,
                       planner=PlannerOptions(action_repeat=cfg.driver_repeat),
                       unseen_frames=cfg.driver_unseen_frames)  # fmt: skip


def run_job(job: dict) -> dict:
    cfg = DynamicsDataConfig(**job["cfg"])
    torch.set_num_threads(1)
    run = cfg.settings()
    env = get_env("visually_identical", cfg.object_set, run.env_kwargs)
    seed = job["seed"]
    if cfg.driver == "heuristic":
        driver = HeuristicController()
    else:
        driver = make_controller(cfg.driver, _bench(cfg), seed=seed)
    wms = {}
    for b in cfg.beliefs:
        wms[Path(b).name] = WorldModelPredictor(world_model_dir(b), mode="fast",
                                                taxel_jacobian=False)  # fmt: skip
    rec = BranchRecorder(driver, StateTracker(wms), cfg, seed)
    t0 = time.perf_counter()
    task = sample_task(env, cfg.suite, seed, friction_patch=job["patch"])
    steps = cfg.max_steps or task.budget
    log = run_episode(
        env, rec, seed=seed, options=dict(task.options), max_steps=steps,
        success_rule=run.success_rule,
    )  # fmt: skip
    rows = rec.rows
    arrays = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
    if rec.touch_rows:
        arrays |= {k: np.stack([r[k] for r in rec.touch_rows]) for k in rec.touch_rows[0]}
        arrays["touch_patches"] = np.asarray(cfg.touch_patches)
    arrays["goal"] = np.asarray(task.options["goal"], np.float64)
    arrays["success"] = np.array(bool(log.summary["success"]))
    arrays["seed"] = np.array(seed)
    with atomic_path(job["path"]) as tmp:
        np.savez_compressed(tmp, **arrays)
    return {"episode": job["episode"], "states": len(rows), "wall_s": time.perf_counter() - t0,
            "success": bool(log.summary["success"])}  # fmt: skip


def belief_models(beliefs: list[str]) -> dict[str, dict[str, str]]:
    """The world models whose beliefs the episodes record, by belief block name (the
    directory's name): {name: {"checkpoint": as given, "checkpoint_id": its id}}, for the
    manifest, so a head trained on the data names the checkpoints its beliefs came from."""
    out = {}
    for b in beliefs:
        name = Path(b).name
        if name in out:
            raise UsageError(f"--beliefs {beliefs}: two world models named {name!r}")
        ident = read_meta(world_model_dir(b))["checkpoint_id"]
        out[name] = {"checkpoint": b, "checkpoint_id": ident}
    return out


def run(cfg: DynamicsDataConfig) -> dict:
    override = cfg.settings().override
    if override:
        print(override)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    manifest = {"config": cfg.manifest(), "world_models": belief_models(cfg.beliefs),
                "code_version": code_version()}  # fmt: skip
    mpath = out / "manifest.json"
    if mpath.exists():
        old = json.loads(mpath.read_text())
        if old["config"] != manifest["config"]:
            raise UsageError(f"{out}: collected with other settings ({mpath}); use another --out")
        # folders collected before the record have none: their beliefs are the shipped models'
        if old.get("world_models", manifest["world_models"]) != manifest["world_models"]:
            raise UsageError(
                f"{out}: its beliefs came from other world-model checkpoints ({mpath}: "
                f"{old['world_models']}); use another --out"
            )
    else:
        write_json(mpath, manifest)
    jobs = []
    for i in range(cfg.episodes):
        path = out / f"episode-{i:05d}.npz"
        if path.exists():
            continue
        jobs.append({"cfg": asdict(cfg) | {"out": str(cfg.out)}, "episode": i,
                     "seed": cfg.seed * 100_000 + i, "patch": cfg.patches[i % len(cfg.patches)],
                     "path": str(path)})  # fmt: skip
    print(f"{len(jobs)} of {cfg.episodes} episodes to collect into {out}")
    results = []
    if cfg.workers > 1 and len(jobs) > 1:
        with mp.get_context("spawn").Pool(cfg.workers) as pool:
            for r in tqdm(pool.imap_unordered(run_job, jobs), total=len(jobs), desc=PROG):
                results.append(r)
    else:
        for job in tqdm(jobs, desc=PROG):
            results.append(run_job(job))
    states = sum(r["states"] for r in results)
    succ = sum(r["success"] for r in results)
    print(f"collected {len(results)} episodes, {states} states "
          f"({succ} driver successes) into {out}")  # fmt: skip
    return {"episodes": results, "states": states}


def main(argv: list[str] | None = None) -> int:
    return cli_main(DynamicsDataConfig, run, argv, prog=PROG, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
