"""Sampling MPC: ``MPCConfig`` and ``MPCController`` (the protocol is ``controller.base``).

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

import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from controller.base import Controller, PoseTracker, estimator_for
from controller.baselines import HeuristicConfig, HeuristicController
from controller.costs import CostConfig, GoalCost
from controller.limits import env_limits
from controller.planner_configs import PLANNER_CONFIGS, CEMConfig, PlannerConfig
from controller.planners import make_planner
from controller.predictors import BasePredictor
from controller.rl import PolicyPrior
from controller.safety import (
    FilterResult,
    SafetyConfig,
    SafetyFilter,
    linearise_taxels,
    observed_slip_ratio,
)
from core.pose import PoseConfig

OCCLUDED_POSE = ("predictor", "camera")


@dataclass
class MPCConfig:
    """planner: the planner's typed config (``CEMConfig``, ``MPPIConfig`` or
    ``RandomShootingConfig``, ``controller.planner_configs``; its ``seed`` is replaced by the
    controller's); default CEM with horizon 5, 64 candidates, 8 elites and 2 iterations.
    cost, safety, pose: the configs of those parts.
    use_filter: pass the first action through the QP filter. fd_eps: finite-difference step
    (action units) of the taxel Jacobian. min_pose_confidence: below this, the image pose
    estimate of the current state is ignored. occluded_pose: what the cost reads then,
    "predictor" (its own estimate, ``current_pose()``, where it has one, else the last
    confident camera pose) or "camera" (always the last confident camera pose; the behaviour
    before 2026-12-24, kept to measure the difference).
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

    planner: PlannerConfig = field(
        default_factory=lambda: CEMConfig(horizon=5, population=64, elites=8, iterations=2)
    )
    cost: CostConfig = field(default_factory=CostConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    use_filter: bool = True
    fd_eps: float = 0.1
    min_pose_confidence: float = 0.3
    occluded_pose: str = "predictor"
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
        configs = tuple(PLANNER_CONFIGS.values())
        if not isinstance(self.planner, configs):
            raise ValueError(
                f"planner must be a planner config ({', '.join(c.__name__ for c in configs)}), "
                f"got {self.planner!r}"
            )
        if not self.fd_eps > 0:
            raise ValueError(f"fd_eps must be > 0, got {self.fd_eps}")
        if not 0 <= self.min_pose_confidence <= 1:
            raise ValueError(
                f"min_pose_confidence must be in [0, 1], got {self.min_pose_confidence}"
            )
        if self.occluded_pose not in OCCLUDED_POSE:
            raise ValueError(
                f"occluded_pose must be one of {OCCLUDED_POSE}, got {self.occluded_pose!r}"
            )


class MPCController(Controller):
    def __init__(self, predictor: BasePredictor, config: MPCConfig | None = None, seed: int = 0):
        self.config = c = config or MPCConfig()
        self.predictor = predictor
        self.name = predictor.name
        self.planner = make_planner(replace(c.planner, seed=seed))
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
        est = estimator_for(env, c.pose)
        self.cost = GoalCost(c.cost.with_env(self.limits), est)
        self.tracker = PoseTracker(est, c.min_pose_confidence)
        self.prev_action = np.zeros(2)

    def observe(self, obs: dict, info: dict) -> None:
        self.predictor.observe(obs, info)

    def act(self, obs: dict, info: dict) -> tuple[np.ndarray, dict]:
        c = self.config
        t0 = time.perf_counter()
        obj = self.tracker.update(obs)
        # The camera cannot see the object (occluded, or its markers lost): the cost's current
        # pose is the predictor's own estimate where it has one (the oracle's true or carried
        # state, a dynamics head's belief), not the last confident marker pose, which goes stale.
        pose_source = "camera"
        if self.tracker.confidence < c.min_pose_confidence and c.occluded_pose == "predictor":
            own_fn = getattr(self.predictor, "current_pose", None)  # predictors not derived
            own = own_fn() if own_fn is not None else None  # from BasePredictor have none
            if own is not None:
                obj, pose_source = np.asarray(own, dtype=np.float64), "predictor"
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
            "pose_source": pose_source,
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
        return PolicyPrior(c.prior_policy)
    return None
