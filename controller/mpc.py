"""Controllers (sampling MPC, scripted heuristic, random) and the closed loop ``run_episode``.

Every controller has ``reset(env, obs, info)`` and ``act(obs, info) -> (action (2,), log dict)``
and ``observe(obs, info)`` after each step. ``MPCController`` = predictor + planner + cost +
QP safety filter:

1. the cost gets this step's state (goal, the object pose estimated from the observed image,
   the contact state, the previous action);
2. the planner optimises (K, H, 2) candidates through ``predictor.rollout`` and the cost;
3. the first action of the best plan passes the QP filter, the slip constraints linearised by
   the predictor's own ``tactile_jacobian`` of the best candidate when it returns one (world
   models: forward-mode AD inside the planning call), else by finite differences through its
   taxel prediction (5 extra candidates);
4. the planner's mean is shifted one step (warm start of the next call).

With ``MPCConfig.prior="heuristic"`` (off by default: no measured gain, see
docs/controller.md) the scripted push heuristic also runs on the observation each step: its
action, held over the horizon, is a candidate of the first planner iteration (next to the
shifted previous plan), and the cost's ``prior`` term penalises the first action's deviation
from it (prior-policy seeding of sampling MPC).
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from controller.costs import CostConfig, GoalCost
from controller.limits import env_limits
from controller.planners import make_planner
from controller.predictors import BasePredictor
from controller.safety import (
    FilterResult,
    SafetyConfig,
    SafetyFilter,
    linearise_taxels,
    observed_slip_ratio,
)
from worldmodel.pose import MarkerPoseEstimator, PoseConfig


@dataclass
class MPCConfig:
    """planner: "cem" | "mppi" | "random_shooting"; planner_kwargs: fields of its config
    (horizon, population, ...); cost, safety, pose: the configs of those parts.
    use_filter: pass the first action through the QP filter. fd_eps: finite-difference step
    (action units) of the taxel Jacobian. min_pose_confidence: below this, the image pose
    estimate of the current state is ignored and the last confident one kept.
    prior: "heuristic" (seed the planner with the scripted push heuristic's action and add the
    cost's prior term), "policy" (seed it with a trained RL policy's plan rolled out through
    the predictor, ``controller.rl.PolicyPrior``; prior_policy: the exported policy directory)
    or None (plan from the shifted previous plan only); prior_config: the heuristic's
    HeuristicConfig (None = defaults).
    slip_guard: a reactive slip guard on the *observed* taxels (touch as feedback, not as
    prediction): when the current reading's largest loaded-taxel shear / (mu_limit * normal)
    (``safety.observed_slip_ratio``) exceeds ``slip_guard_margin``, the filtered action is
    scaled by ``slip_guard_scale`` (slower pushes slip less). Off by default; the benchmark's
    ``svg-slip-guard`` arm turns it on."""

    planner: str = "cem"
    planner_kwargs: dict = field(
        default_factory=lambda: {"horizon": 5, "population": 64, "elites": 8, "iterations": 2}
    )
    cost: CostConfig = field(default_factory=CostConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    use_filter: bool = True
    fd_eps: float = 0.1
    min_pose_confidence: float = 0.3
    prior: str | None = None
    prior_config: HeuristicConfig | None = None
    prior_policy: str | None = None
    slip_guard: bool = False
    slip_guard_margin: float = 0.8
    slip_guard_scale: float = 0.5

    def __post_init__(self) -> None:
        if not 0 < self.slip_guard_margin:
            raise ValueError(f"slip_guard_margin must be > 0, got {self.slip_guard_margin}")
        if not 0 <= self.slip_guard_scale <= 1:
            raise ValueError(f"slip_guard_scale must be in [0, 1], got {self.slip_guard_scale}")
        if self.prior not in (None, "heuristic", "policy"):
            raise ValueError(f"prior must be 'heuristic', 'policy' or None, got {self.prior!r}")
        if (self.prior == "policy") != (self.prior_policy is not None):
            raise ValueError(
                f"prior={self.prior!r}, prior_policy={self.prior_policy!r}: a policy directory "
                "goes with prior='policy' and only with it"
            )
        if self.planner not in ("cem", "mppi", "random_shooting"):
            raise ValueError(
                f"planner must be 'cem', 'mppi' or 'random_shooting', got {self.planner!r}"
            )
        if not self.fd_eps > 0:
            raise ValueError(f"fd_eps must be > 0, got {self.fd_eps}")
        if not 0 <= self.min_pose_confidence <= 1:
            raise ValueError(
                f"min_pose_confidence must be in [0, 1], got {self.min_pose_confidence}"
            )


class _PoseTracker:
    """Current object pose from the observed image; keeps the last confident estimate."""

    def __init__(self, estimator: MarkerPoseEstimator, min_conf: float) -> None:
        self.estimator, self.min_conf = estimator, min_conf
        self.pose: np.ndarray | None = None
        self.confidence = 0.0

    def update(self, obs: dict) -> np.ndarray:
        est = self.estimator(torch.from_numpy(np.ascontiguousarray(obs["image"])))
        self.confidence = float(est["confidence"])
        if self.confidence >= self.min_conf or self.pose is None:
            self.pose = est["pose"].double().numpy()
        return self.pose


def _estimator_for(env, pose_cfg: PoseConfig) -> MarkerPoseEstimator:
    return MarkerPoseEstimator(env.unwrapped.camera_calibration(), pose_cfg)


class Controller:
    """Interface of all controllers."""

    name = "controller"

    def reset(self, env, obs: dict, info: dict) -> None:
        raise NotImplementedError

    def act(self, obs: dict, info: dict) -> tuple[np.ndarray, dict]:
        raise NotImplementedError

    def observe(self, obs: dict, info: dict) -> None:
        pass


class MPCController(Controller):
    def __init__(self, predictor: BasePredictor, config: MPCConfig | None = None, seed: int = 0):
        self.config = c = config or MPCConfig()
        self.predictor = predictor
        self.name = predictor.name
        kw = dict(c.planner_kwargs)
        kw.setdefault("seed", seed)
        self.planner = make_planner(c.planner, **kw)
        self.safety = SafetyFilter(c.safety) if c.use_filter else None
        self.cost: GoalCost | None = None
        self.prev_action = np.zeros(2)
        self.prior = _make_prior(c)

    def reset(self, env, obs: dict, info: dict) -> None:
        c = self.config
        self.planner.reset()
        if self.prior is not None:
            self.prior.reset(env, obs, info)
        self.predictor.reset(env, obs, info)
        # The env's constants (speed, dt, workspace, taxel limits) fill every config field left
        # None, so a hand-built config cannot disagree with the env it drives.
        self.limits = env_limits(env)
        if self.safety is not None:
            self.safety.bind(self.limits)
        est = _estimator_for(env, c.pose)
        self.cost = GoalCost(c.cost.with_env(self.limits), est)
        self.tracker = _PoseTracker(est, c.min_pose_confidence)
        self.prev_action = np.zeros(2)

    def observe(self, obs: dict, info: dict) -> None:
        self.predictor.observe(obs, info)

    def act(self, obs: dict, info: dict) -> tuple[np.ndarray, dict]:
        c = self.config
        t0 = time.perf_counter()
        obj = self.tracker.update(obs)
        normal = float(np.asarray(obs["tactile"])[..., 0].sum())
        in_contact = normal > self.limits.contact_threshold
        u_prior = prior_seq = None
        if self.prior is not None:
            u_prior, prior_seq = self._prior_plan(obs, info)
        self.cost.set_state(obs["desired_goal"], obj, self.prev_action, in_contact, u_prior)
        # Shifted after the filter, once the planner knows what was executed.
        plan = self.planner.plan(self.predictor.rollout, self.cost, shift=False, prior=prior_seq)
        t_plan = time.perf_counter()
        u_plan = plan.actions[0].double().numpy()
        taxels = jac = None
        if self.safety is not None:
            if self.predictor.predicts_taxels and c.safety.slip_constraints:

                def taxel_fn(cand):
                    return self.predictor.rollout(cand)["tactile"]

                best = plan.predictions
                if best is not None and best.get("tactile_jacobian") is not None:
                    # The predictor linearised its taxels inside the planning call (forward-
                    # mode AD at the best candidate): no extra model call.
                    taxels = best["tactile"][0, 0].reshape(16, 3).double().numpy()
                    jac = best["tactile_jacobian"][0].reshape(16, 3, 2).double().numpy()
                else:
                    # Only the first step's taxels are constrained: roll out one step (cheap).
                    taxels, jac = linearise_taxels(taxel_fn, plan.actions[:1], c.fd_eps)
            res = self.safety.filter(u_plan, self.prev_action, obs["ee_pose"][:2], taxels, jac)
        else:
            res = FilterResult(u_plan, "off", False)
        u = np.asarray(res.action, dtype=np.float64)
        slip_ratio = guarded = None
        if c.slip_guard:
            lim = self.limits
            slip_ratio = observed_slip_ratio(
                obs["tactile"], lim.taxel_mu_limit, lim.taxel_contact_threshold
            )
            guarded = slip_ratio > c.slip_guard_margin
            if guarded:  # slower, within the filter's rate limit of the last action
                rate = float(self.safety.config.rate_limit) if self.safety else np.inf
                du = np.clip(u * c.slip_guard_scale - self.prev_action, -rate, rate)
                u = self.prev_action + du
        t_end = time.perf_counter()
        self.prev_action = u
        if res.intervened or guarded:  # the warm start continues from the executed action
            self.planner.notify_executed(torch.as_tensor(u, dtype=torch.float32))
        self.planner.shift()
        terms = {}
        best = plan.predictions
        pred_first: dict[str, Any] = {}
        if best is not None:
            terms = {k: float(v[0]) for k, v in self.cost.terms(best, plan.actions[None]).items()}
            pose, conf = self.cost.object_poses(best)
            pred_first["object_pose"] = pose[0, 0].double().numpy().tolist()
            if conf is not None:
                pred_first["pose_confidence"] = float(torch.as_tensor(conf)[0, 0])
            if best.get("tactile") is not None:
                pred_first["tactile"] = best["tactile"][0, 0].double().numpy()
        log = {
            "u_plan": u_plan.tolist(),
            "u": u.tolist(),
            "filter_status": res.status,
            "filter_reason": res.reason,
            "filter_fallback": res.fallback,
            "filter_slack": dict(res.slack),
            "filter_soft_active": list(res.soft_active),
            "filter_relaxed": bool(res.soft_relaxed),
            "intervened": bool(res.intervened or guarded),
            "slip_guard": guarded,
            "observed_slip_ratio": slip_ratio,
            "qp_ms": res.solve_ms,
            "plan_ms": 1e3 * (t_end - t0),
            "optimise_ms": 1e3 * (t_plan - t0),
            "cost": plan.cost,
            "cost_history": plan.cost_history,
            "cost_terms": terms,
            "pose_estimate": obj.tolist(),
            "pose_confidence": self.tracker.confidence,
            "predicted": pred_first,
            "u_prior": None if u_prior is None else np.asarray(u_prior).tolist(),
        }
        return u, log

    def _prior_plan(self, obs: dict, info: dict) -> tuple[np.ndarray, torch.Tensor]:
        """The prior's first action (2,) and its (H, 2) sequence for the planner: the
        heuristic's action held over the horizon, or the policy's rollout via the predictor."""
        h = self.planner.config.horizon
        if isinstance(self.prior, HeuristicController):
            u_prior, _ = self.prior.act(obs, info)
            return u_prior, torch.as_tensor(u_prior, dtype=torch.float32).expand(h, 2)
        return self.prior.plan(obs, info, self.predictor.rollout, self.cost.object_poses, h)


def _make_prior(c: MPCConfig):
    if c.prior == "heuristic":
        return HeuristicController(c.prior_config, c.pose)
    if c.prior == "policy":
        from controller.rl import PolicyPrior  # imports this module: load it lazily

        return PolicyPrior(c.prior_policy)
    return None


@dataclass
class HeuristicConfig:
    """Scripted "push through the object toward the goal".

    half_extents: object half sizes (object-frame x, y; m; the box by default) used to place
    the contact point; clearance: gap kept when going around the object (m); yaw_gain: lateral
    contact offset per radian of yaw error (m/rad), max_offset: its limit (m); gain: velocity
    per metre of tracking error (1/m, in action units); reach_tol: position error at which it
    stops pushing (m)."""

    half_extents: tuple[float, float] = (0.0505, 0.0805)
    finger_radius: float = 0.012
    clearance: float = 0.03
    yaw_gain: float = 0.04
    max_offset: float = 0.035
    reach_tol: float = 0.008

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            vals = v if isinstance(v, tuple) else (v,)
            if any(not x > 0 for x in vals):
                raise ValueError(f"{k} must be > 0, got {v}")


def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def _ray_extent(half: tuple[float, float], yaw: float, direction: np.ndarray) -> float:
    """Distance from the centre of a yawed rectangle to its boundary along a unit direction."""
    d = _rot(yaw).T @ direction
    with np.errstate(divide="ignore"):
        return float(min(half[0] / max(abs(d[0]), 1e-9), half[1] / max(abs(d[1]), 1e-9)))


class HeuristicController(Controller):
    """Go behind the object (around it if needed), then push along the object-to-goal line
    with a lateral contact offset that turns the object toward the goal yaw. Uses the same
    image pose estimate as the MPC controllers, no model."""

    name = "heuristic"

    def __init__(self, config: HeuristicConfig | None = None, pose: PoseConfig | None = None):
        self.config = config or HeuristicConfig()
        self.pose_cfg = pose or PoseConfig()

    def reset(self, env, obs: dict, info: dict) -> None:
        self.tracker = _PoseTracker(_estimator_for(env, self.pose_cfg), 0.3)
        lim = env_limits(env)
        self.step_length = lim.dt * lim.max_speed  # m per step at |u| = 1
        self.phase = "approach"

    def act(self, obs: dict, info: dict) -> tuple[np.ndarray, dict]:
        c = self.config
        t0 = time.perf_counter()
        obj = self.tracker.update(obs)
        goal = np.asarray(obs["desired_goal"], dtype=np.float64)
        ee = np.asarray(obs["ee_pose"][:2], dtype=np.float64)
        d = goal[:2] - obj[:2]
        dist = float(np.linalg.norm(d))
        yaw_err = math.remainder(goal[2] - obj[2], 2 * math.pi)
        if dist < c.reach_tol:
            u = np.zeros(2)
            self.phase = "done"
        else:
            u_dir = d / dist
            perp = np.array([-u_dir[1], u_dir[0]])
            # Off-centre contact turns the object: an offset along +perp turns it clockwise.
            s = float(np.clip(-c.yaw_gain * yaw_err, -c.max_offset, c.max_offset))
            ext = _ray_extent(c.half_extents, obj[2], -u_dir)
            contact = obj[:2] - (ext + c.finger_radius) * u_dir + s * perp
            rel = ee - obj[:2]
            along, across = float(rel @ u_dir), float(rel @ perp)
            radius = max(c.half_extents) + c.finger_radius + c.clearance
            gap = float(np.linalg.norm(ee - contact))
            if self.phase == "push" and gap > 0.03:
                self.phase = "approach"  # lost the object: start over
            if self.phase != "push":
                if along > -ext and abs(across) < radius:
                    # Beside or in front of the object: go around it on the nearer side.
                    side = 1.0 if across >= 0 else -1.0
                    target = obj[:2] + side * radius * perp + min(along, 0.0) * u_dir
                    target = target - 0.02 * u_dir
                    self.phase = "around"
                elif gap > 0.012:
                    target = contact - 0.008 * u_dir  # line up just behind the contact point
                    self.phase = "behind"
                else:
                    self.phase = "push"
            if self.phase == "push":
                # Track the contact point moving forward: pushes the object toward the goal.
                target = contact + 0.02 * u_dir
            v = (target - ee) / self.step_length
            n = float(np.linalg.norm(v))
            speed = min(1.0, max(0.3, dist / 0.04)) if self.phase == "push" else 1.0
            u = v / n * min(n, speed) if n > 1e-9 else np.zeros(2)
        log = {
            "u_plan": u.tolist(),
            "u": u.tolist(),
            "phase": self.phase,
            "plan_ms": 1e3 * (time.perf_counter() - t0),
            "intervened": False,
            "filter_status": "off",
            "pose_estimate": obj.tolist(),
            "pose_confidence": self.tracker.confidence,
        }
        return u, log


class IdleController(Controller):
    """Does nothing (zero action every step): the floor any controller must beat; its success
    rate is the share of tasks already solved at the start."""

    name = "idle"

    def reset(self, env, obs: dict, info: dict) -> None:
        pass

    def act(self, obs: dict, info: dict) -> tuple[np.ndarray, dict]:
        log = {
            "u_plan": [0.0, 0.0],
            "u": [0.0, 0.0],
            "plan_ms": 0.0,
            "intervened": False,
            "filter_status": "off",
        }
        return np.zeros(2), log


class RandomController(Controller):
    """Uniform random actions held `repeat` steps (chance-level lower bound, no model)."""

    name = "random"

    def __init__(self, seed: int = 0, repeat: int = 3) -> None:
        if repeat < 1:
            raise ValueError(f"repeat must be >= 1, got {repeat}")
        self.seed, self.repeat = seed, repeat

    def reset(self, env, obs: dict, info: dict) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.t = 0
        self.u = np.zeros(2)

    def act(self, obs: dict, info: dict) -> tuple[np.ndarray, dict]:
        t0 = time.perf_counter()
        if self.t % self.repeat == 0:
            self.u = self.rng.uniform(-1, 1, 2)
        self.t += 1
        log = {
            "u_plan": self.u.tolist(),
            "u": self.u.tolist(),
            "plan_ms": 1e3 * (time.perf_counter() - t0),
            "intervened": False,
            "filter_status": "off",
        }
        return self.u.copy(), log


@dataclass
class EpisodeLog:
    """steps: one dict per control step (controller log + observation summary + what the
    env reported); summary: success, pos_err_m, yaw_err_deg, steps, slip_events,
    plan_ms_median/p95, filter_interventions, first_success_step; frames: rendered images
    (only when run_episode(record=True))."""

    steps: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    frames: list[np.ndarray] = field(default_factory=list)


def _obs_summary(obs: dict, limits) -> dict:
    tac = np.asarray(obs["tactile"], dtype=np.float64)
    return {
        "ee_xy": np.asarray(obs["ee_pose"][:2], dtype=np.float64).tolist(),
        "normal_sum": float(tac[..., 0].sum()),
        "shear_max": float(np.linalg.norm(tac[..., 1:], axis=-1).max()),
        "taxels_in_contact": int((tac[..., 0] > limits.taxel_contact_threshold).sum()),
    }


def run_episode(
    env,
    controller: Controller,
    seed: int | None = None,
    options: dict | None = None,
    max_steps: int | None = None,
    stop_on_success: bool = True,
    record: bool = False,
    progress=None,
) -> EpisodeLog:
    """Run one closed-loop episode and return its log.

    env: a ``TactilePush-v0`` env (wrapped or not); seed/options: passed to ``env.reset``.
    max_steps: cap on control steps (default: the env's time limit, 80). stop_on_success: end
    as soon as the env reports success (success = reached the goal within the episode).
    record: keep the observation images (64x64) as frames. progress: optional callable(step).
    Per step the log records the observation summary, the planned and executed (filtered)
    action, the predicted vs observed taxels and object pose of the next step, cost terms,
    planning time and the env's info.
    """
    limits = env_limits(env)
    obs, info = env.reset(seed=seed, options=options)
    controller.reset(env, obs, info)
    limit = max_steps or getattr(env.spec, "max_episode_steps", None) or 80
    log = EpisodeLog()
    if record:
        log.frames.append(np.asarray(obs["image"]).copy())
    first_success = 0 if info.get("is_success") else None
    for t in range(limit):
        if first_success is not None and stop_on_success:
            break
        u, step = controller.act(obs, info)
        step["t"] = t
        step["obs"] = _obs_summary(obs, limits)
        obs, reward, terminated, truncated, info = env.step(np.asarray(u, dtype=np.float32))
        controller.observe(obs, info)
        step["reward"] = float(reward)
        step["object_pose"] = np.asarray(info["object_pose"], dtype=np.float64).tolist()
        step["pos_err"] = float(info["pos_err"])
        step["yaw_err"] = float(info["yaw_err"])
        step["contact"] = bool(info["contact"])
        step["slip"] = bool(info["slip"])
        pred = step.get("predicted", {})
        if "tactile" in pred:
            obs_tac = np.asarray(obs["tactile"], dtype=np.float64)
            step["tactile_pred_mae"] = float(np.abs(pred.pop("tactile") - obs_tac).mean())
        if "object_pose" in pred:
            p = np.asarray(pred["object_pose"])
            step["pose_pred_err_m"] = float(
                np.linalg.norm(p[:2] - np.asarray(info["object_pose"])[:2])
            )
        if record:
            log.frames.append(np.asarray(obs["image"]).copy())
        log.steps.append(step)
        if progress is not None:
            progress(t)
        if info.get("is_success") and first_success is None:
            first_success = t + 1
        if terminated or truncated:
            if "sim_error" in info:
                step["sim_error"] = info["sim_error"]
            break
    plan_ms = np.array([s["plan_ms"] for s in log.steps]) if log.steps else np.zeros(1)
    log.summary = {
        "success": first_success is not None,
        "first_success_step": first_success,
        "steps": len(log.steps),
        "pos_err_m": float(info["pos_err"]),
        "yaw_err_deg": float(math.degrees(info["yaw_err"])),
        "slip_events": int(sum(s["slip"] for s in log.steps)),
        # pushes broken off: a step in contact followed by one without
        "contact_losses": int(
            sum(a["contact"] and not b["contact"] for a, b in itertools.pairwise(log.steps))
        ),
        "filter_relaxed": int(sum(bool(s.get("filter_relaxed")) for s in log.steps)),
        "plan_ms_median": float(np.median(plan_ms)),
        "plan_ms_p95": float(np.percentile(plan_ms, 95)),
        "filter_interventions": int(sum(s["intervened"] for s in log.steps)),
        "filter_fallbacks": int(sum(s.get("filter_status") == "fallback" for s in log.steps)),
        "sim_error": any("sim_error" in s for s in log.steps),
    }
    return log
