"""Cost of predicted futures against a goal pose and slip limits.

Predictions are a dict with leading dimensions (K, H) (K candidates, H steps), any of:

- ``object_pose`` (K, H, 3) x m, y m, yaw rad of the target (the oracle gives it; otherwise it
  is read from ``image`` by the marker pose estimator, which also gives ``pose_confidence``);
- ``image`` (K, H, 64, 64, 3) 0-255 or (K, H, 3, 64, 64) [0, 1];
- ``tactile`` (K, H, 4, 4, 3) N (normal, shear x, shear y);
- ``ee_xy`` (K, H, 2) fingertip positions (m) after each step (``ee_pose`` (K, H, 7) works too);
- ``pose_std`` (K, H, 3) an ensemble's disagreement about ``object_pose`` (the members' std of
  x m, y m, yaw rad; ``controller.dynamics.DynamicsPredictor`` gives it), for the pessimism term.

``GoalCost(config, estimator)`` holds the state of one control step (goal, current object pose,
current contact, previous action) set by ``set_state``; calling it returns (K,) costs, and
``terms`` returns every weighted term separately (for logs). All terms are >= 0 and sum to the
cost. Errors are measured in "tolerance units": position error / pos_scale (m) and yaw error /
yaw_scale (rad), so 1 means "at the success tolerance".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import torch

from controller.limits import check_limits
from core.pose import MarkerPoseEstimator, wrap_angle

# CostConfig fields taken from the env, with the EnvLimits field each comes from.
ENV_FIELDS = {
    "mu_limit": "taxel_mu_limit",
    "contact_threshold": "taxel_contact_threshold",
    "min_normal": "taxel_min_normal",
    "max_normal": "taxel_max_normal",
}
GOAL_FORMS = ("success", "sum")


@dataclass
class CostConfig:
    """Weights and limits of every cost term (all weights >= 0; 0 switches a term off).

    Goal, in tolerance units p_t = |p_t - p_goal| / pos_scale, q_t = |yaw_t - yaw_goal| /
      yaw_scale (pos_scale, yaw_scale = the env's success_pos_tol, success_yaw_tol: success is
      exactly max(p, q) <= 1). Per step g_t = goal_error(p_t, q_t) (:func:`goal_error`):
      goal_form="success" (default): inside the success region (max(p, q) <= 1)
        g = p + q - p q = 1 - (1 - p)(1 - q), in [0, 1], 1 on the boundary; outside
        g = max(p, q) + margin + shape * min(p, q), > 1 + margin. So every passing state costs
        less than every failing one (the old sum p + yaw_weight q scored a failing 0.5 cm /
        13 deg at 0.90 and a passing 1.9 cm / 9 deg at 1.40), both sides still reward progress
        in each component, and the boundary jump (margin + shape min(p, q)) is a success bonus.
      goal_form="sum": the earlier g = p + yaw_weight * q (paper-style; kept for comparison).
      final_weight * g'_{H-1} (the final step, weighted as in Visual Foresight)
      + progress_weight * mean_t g'_t (prefer getting there early along the horizon), where g'
      is g made pessimistic where the predicted pose is not trusted (:func:`pessimistic`): with
      w_t = clip((confidence_t - conf_low) / (conf_high - conf_low), 0, 1),
      g'_t = g_t + (1 - w_t) relu(g'_{t-1} - g_t), g'_{-1} = g of the current pose. A step
      whose markers vanish (confidence <= conf_low) keeps the last trusted error: it cannot buy
      goal progress. Poses given without confidence (the oracle) are trusted.
    pessimism * (final_weight * s_{H-1} + progress_weight * mean_t s_t), the ensemble's
      disagreement as an uncertainty penalty (as in PETS / MBPO), with s_t = |(std x_t,
      std y_t)| / pos_scale + std yaw_t / yaw_scale from ``pose_std`` (:func:`disagreement`):
      the goal terms' weighting of g_t applied to s_t, i.e. the goal terms of g_t + pessimism
      s_t, so pessimism = 1 counts one std like one tolerance unit of goal error. 0 (default),
      or predictions without ``pose_std`` (the oracle, the latent world models): no term (not
      in ``terms``; the cost is bit for bit the one without the option).
    approach_weight * (distance from the final fingertip position to the push segment, from a
      contact target to the point standoff metres behind it along the push direction d (goal
      minus object, bent towards the fingertip's side near the goal), less a tolerance cone of
      half-angle cone_deg around that line, + pull * distance to the contact target), in
      pos_scale units. The contact target is the object's centre shifted across d, to the left
      of d by turn_offset * sign(yaw error) * clip((|yaw error| - turn_start_deg) /
      (turn_full_deg - turn_start_deg), 0, 1) (yaw error = object yaw - goal yaw, of the final
      predicted pose): a push left of centre turns the object clockwise (measured in the env:
      pushing a box along +x 3 cm to +y of its centre turned it by -34 deg in 25 steps, 3 cm
      to -y by +32 deg), so a positive error is pushed on the left, a negative one on the
      right, and a small one (< turn_start_deg) at the centre. Shapes the search while the
      fingertip is away from the object (no short-horizon candidate moves the object there).
      Off while the fingertip touches the object (the goal term then steers) and once the
      current pose passes (max(p, q) <= 1; a good position with a yaw error still draws the
      fingertip to the turning contact).
    Slip, from predicted taxels, on taxels in contact (normal > contact_threshold), summed over
      the horizon: slip_weight * sum_taxels relu(|shear| - mu_limit * normal) / max(sum_taxels
      normal, min_normal) (the normal-weighted mean excess of |shear| / normal over mu_limit,
      so lightly loaded fringe taxels barely count); contact_weight *
      relu(min_normal - sum normal) / min_normal while pushing (the fingertip is in contact now);
      force_weight * relu(normal - max_normal) (per taxel, N).
    mu_limit is calibrated to the env's dome-pad taxels, not a friction coefficient: in scripted
      pushes (4 benchmark tasks, 30 steps) the contact's |shear| / normal had median 1.1 and 90th
      percentile 1.3 in steps without env-reported slip, median 1.85 in steps with slip.
    smooth_weight * sum_t |u_t - u_{t-1}|^2 (u_{-1} = the previous executed action).
    prior_weight * |u_0 - u_prior|^2: deviation of the first action from a prior policy's action
      at the current state (``set_state(prior_action=...)``; off when none is set). The prior
      (the scripted push heuristic in MPCController) knows what a short horizon cannot see
      (go around the object, keep pushing through the tolerance), so it acts as a cheap
      cost-to-go surrogate; the model overrides it where it predicts a clear gain. Only the
      first action: the prior's action is known at the current state only.
    confidence_weight * mean_t (1 - pose confidence): futures whose markers fade out (object
      leaves the view, blurred predictions) are distrusted (on top of the pessimistic goal).

    From the env (``None`` = the env's value, filled by :meth:`with_env` /
    ``MPCController.reset``; ``ENV_FIELDS`` names the ``EnvLimits`` field of each): mu_limit
    (``taxel_mu_limit``), contact_threshold (``taxel_contact_threshold``), min_normal
    (``taxel_min_normal``), max_normal (``taxel_max_normal``). An explicit value is a deliberate
    override of the env's taxel calibration (kept by ``with_env``). pos_scale / yaw_scale are
    not in ``EnvLimits``; their defaults are the env's default success tolerances.
    """

    goal_form: str = "success"
    pos_scale: float = 0.02
    yaw_scale: float = math.radians(10.0)
    yaw_weight: float = 0.5
    margin: float = 0.5
    shape: float = 0.25
    final_weight: float = 1.0
    progress_weight: float = 0.5
    pessimism: float = 0.0
    conf_low: float = 0.3
    conf_high: float = 0.7
    approach_weight: float = 1.0
    standoff: float = 0.15
    pull: float = 0.3
    cone_deg: float = 30.0
    turn_offset: float = 0.03
    turn_start_deg: float = 5.0
    turn_full_deg: float = 30.0
    slip_weight: float = 0.5
    contact_weight: float = 0.5
    force_weight: float = 1.0
    smooth_weight: float = 0.02
    prior_weight: float = 0.25
    confidence_weight: float = 1.0
    mu_limit: float | None = None
    contact_threshold: float | None = None
    min_normal: float | None = None
    max_normal: float | None = None

    def __post_init__(self) -> None:
        if self.goal_form not in GOAL_FORMS:
            raise ValueError(f"goal_form must be one of {GOAL_FORMS}, got {self.goal_form!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "goal_form" or (v is None and f.name in ENV_FIELDS):
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"{f.name} must be a finite number >= 0, got {v!r}")
            if v < 0:
                raise ValueError(f"{f.name} must be a finite number >= 0, got {v!r}")
        for name in ("pos_scale", "yaw_scale", "mu_limit", "max_normal"):
            v = getattr(self, name)
            if v is not None and v <= 0:
                raise ValueError(f"{name} must be > 0, got {v}")
        if not self.conf_low < self.conf_high <= 1:
            raise ValueError(
                f"need 0 <= conf_low < conf_high <= 1, got conf_low={self.conf_low}, "
                f"conf_high={self.conf_high}"
            )
        if not self.turn_start_deg < self.turn_full_deg:
            raise ValueError(
                f"need turn_start_deg < turn_full_deg, got {self.turn_start_deg} and "
                f"{self.turn_full_deg}"
            )

    @property
    def unbound(self) -> list[str]:
        """The env-derived fields still None."""
        return [f for f in ENV_FIELDS if getattr(self, f) is None]

    def with_env(self, limits: Any) -> CostConfig:
        """A copy with every None env field taken from ``limits`` (``env.unwrapped.limits``)."""
        check_limits(limits)
        return replace(
            self,
            **{
                k: float(getattr(limits, v))
                for k, v in ENV_FIELDS.items()
                if getattr(self, k) is None
            },
        )


def goal_error(p: torch.Tensor, q: torch.Tensor, cfg: CostConfig) -> torch.Tensor:
    """Per-step goal cost g (same shape as p) of position error p and |yaw error| q, both in
    tolerance units (>= 0; success is p <= 1 and q <= 1). See :class:`CostConfig`."""
    if cfg.goal_form == "sum":
        return p + cfg.yaw_weight * q
    e = torch.maximum(p, q)
    inside = p + q - p * q  # 1 - (1 - p)(1 - q): 0 at the goal, 1 on the whole boundary
    outside = e + cfg.margin + cfg.shape * torch.minimum(p, q)
    return torch.where(e <= 1, inside, outside)


def pessimistic(
    g: torch.Tensor, conf: torch.Tensor | None, g_now: torch.Tensor | float, cfg: CostConfig
) -> torch.Tensor:
    """g (K, H) per-step goal costs, conf (K, H) pose confidence or None (trusted), g_now the
    cost of the current pose (scalar or (K,)) -> (K, H) g where an untrusted step cannot be
    cheaper than the last trusted one: g'_t = g_t + (1 - w_t) relu(g'_{t-1} - g_t)."""
    if conf is None:
        return g
    c = torch.as_tensor(conf, dtype=g.dtype)
    w = ((c - cfg.conf_low) / (cfg.conf_high - cfg.conf_low)).clamp(0, 1)
    ref = torch.as_tensor(g_now, dtype=g.dtype).expand(g.shape[0])
    out = []
    for t in range(g.shape[1]):
        ref = g[:, t] + (1 - w[:, t]) * torch.relu(ref - g[:, t])
        out.append(ref)
    return torch.stack(out, 1)


def disagreement(pose_std: torch.Tensor, cfg: CostConfig) -> torch.Tensor:
    """pose_std (K, H, 3) members' std of x m, y m, yaw rad -> (K, H) s_t in tolerance units:
    |(std x, std y)| / pos_scale + std yaw / yaw_scale (the goal errors' scales, so a std
    weighs like the same error; the norm of the xy std is the RMS of the members' spread about
    their mean position, the same in the world and the head's rotated frame)."""
    s = torch.as_tensor(pose_std, dtype=torch.float32)
    if s.ndim != 3 or s.shape[-1] != 3:
        raise ValueError(f"pose_std must be (K, H, 3) (x, y, yaw), got {tuple(s.shape)}")
    if bool((s < 0).any()):
        raise ValueError(f"pose_std must be >= 0 (a std), got a minimum of {float(s.min())}")
    return s[..., :2].norm(dim=-1) / cfg.pos_scale + s[..., 2] / cfg.yaw_scale


def turn_offset(yaw_err: torch.Tensor, cfg: CostConfig) -> torch.Tensor:
    """(...,) signed contact offset (m, + = left of the push direction) for a signed yaw error
    yaw_err (..., rad, object minus goal): a push left of centre turns the object clockwise."""
    start, full = math.radians(cfg.turn_start_deg), math.radians(cfg.turn_full_deg)
    ramp = ((yaw_err.abs() - start) / (full - start)).clamp(0, 1)
    return cfg.turn_offset * torch.sign(yaw_err) * ramp


def contact_target(
    obj: torch.Tensor,
    goal_xy: torch.Tensor,
    ee: torch.Tensor,
    yaw_err: torch.Tensor,
    cfg: CostConfig,
) -> tuple[torch.Tensor, torch.Tensor]:
    """obj (K, 2) object centres, goal_xy (2,), ee (K, 2) fingertips, yaw_err (K,) -> the
    contact target (K, 2) and the unit push direction d (K, 2).

    d is goal minus object plus pos_scale / 2 towards the object from the fingertip: far from
    the goal the goal line dominates; near it (in-place turning) the fingertip's side does,
    so d stays defined when the object sits on the goal."""
    to_obj = obj - ee
    v = (goal_xy - obj) + 0.5 * cfg.pos_scale * to_obj / to_obj.norm(
        dim=-1, keepdim=True
    ).clamp_min(1e-6)
    d = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    left = torch.stack([-d[:, 1], d[:, 0]], -1)
    return obj + turn_offset(yaw_err, cfg)[:, None] * left, d


def push_point(obj_xy: torch.Tensor, goal_xy: torch.Tensor, standoff: float) -> torch.Tensor:
    """(..., 2): the point `standoff` behind the object on the line from the goal through it."""
    d = goal_xy - obj_xy
    n = d.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    return obj_xy - standoff * d / n


def segment_distance(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(...,) distance of points p (..., 2) to the segments from a (..., 2) to b (..., 2)."""
    ab = b - a
    t = (((p - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)).clamp(0, 1)
    return (p - (a + t[..., None] * ab)).norm(dim=-1)


def slip_terms(tactile: torch.Tensor, cfg: CostConfig, pushing: bool) -> dict[str, torch.Tensor]:
    """tactile (K, H, 4, 4, 3) N -> per-candidate unweighted slip, contact-loss and force terms
    (K,), each summed over the horizon. ``cfg`` must be bound (``CostConfig.with_env``)."""
    if cfg.unbound:
        raise RuntimeError(
            f"CostConfig is not bound to an env: {', '.join(cfg.unbound)} are None (from the "
            "env); use config.with_env(env.unwrapped.limits) (MPCController.reset does)"
        )
    t = tactile.reshape(*tactile.shape[:2], 16, 3)
    normal = t[..., 0]
    shear = t[..., 1:].norm(dim=-1)
    on = normal > cfg.contact_threshold
    # Tangential force outside the friction cone, as a fraction of the contact's normal force
    # (= the normal-weighted mean of relu(ratio - mu_limit) over contacting taxels). Summing
    # the per-taxel ratio instead lets fringe taxels (normal just above the threshold, any
    # shear) dominate: every push then looked like slip (tens of cost units, the MPC stalled).
    excess = torch.where(on, torch.relu(shear - cfg.mu_limit * normal), torch.zeros_like(shear))
    load = torch.where(on, normal, torch.zeros_like(normal)).sum(-1)
    slip = (excess.sum(-1) / load.clamp_min(max(cfg.min_normal, 1e-6))).sum(1)
    total = normal.clamp_min(0).sum(-1)  # (K, H)
    if pushing and cfg.min_normal > 0:
        loss = (torch.relu(cfg.min_normal - total) / cfg.min_normal).sum(1)
    else:
        loss = torch.zeros(t.shape[0])
    force = torch.relu(normal - cfg.max_normal).sum((1, 2))
    return {"slip": slip, "contact_loss": loss, "force": force}


class GoalCost:
    """cost(predictions, candidates (K, H, 2)) -> (K,)."""

    def __init__(
        self, config: CostConfig | None = None, estimator: MarkerPoseEstimator | None = None
    ):
        self.config = config or CostConfig()
        self.estimator = estimator
        self.goal = torch.zeros(3)
        self.object_pose = torch.zeros(3)
        self.prev_action = torch.zeros(2)
        self.in_contact = False
        self.prior_action: torch.Tensor | None = None

    def set_state(
        self,
        goal,
        object_pose=None,
        prev_action=None,
        in_contact: bool = False,
        prior_action=None,
    ) -> None:
        """goal (3,) x, y, yaw; object_pose (3,) current (for the approach term's "near goal"
        test; None = use the predictions); prev_action (2,); in_contact: fingertip touching now;
        prior_action (2,): a prior policy's action now (None = no prior term)."""
        self.goal = torch.as_tensor(goal, dtype=torch.float32).reshape(3)
        self.object_pose = (
            None
            if object_pose is None
            else torch.as_tensor(object_pose, dtype=torch.float32).reshape(3)
        )
        self.prev_action = (
            torch.zeros(2)
            if prev_action is None
            else torch.as_tensor(prev_action, dtype=torch.float32).reshape(2)
        )
        self.in_contact = bool(in_contact)
        self.prior_action = (
            None
            if prior_action is None
            else torch.as_tensor(prior_action, dtype=torch.float32).reshape(2)
        )

    def object_poses(self, preds: dict) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(K, H, 3) predicted object poses and (K, H) confidence (None when given directly)."""
        if preds.get("object_pose") is not None:
            return torch.as_tensor(preds["object_pose"], dtype=torch.float32), preds.get(
                "pose_confidence"
            )
        if preds.get("image") is None:
            raise ValueError("predictions need 'object_pose' or 'image' to score the goal")
        if self.estimator is None:
            raise ValueError(
                "image predictions need a MarkerPoseEstimator (GoalCost(estimator=...))"
            )
        est = self.estimator(preds["image"])
        return est["pose"], est["confidence"]

    def terms(self, preds: dict, candidates: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every weighted term, each (K,)."""
        c = self.config
        cand = torch.as_tensor(candidates, dtype=torch.float32)
        k = cand.shape[0]
        pose, conf = self.object_poses(preds)
        gxy, gyaw = self.goal[:2], self.goal[2]
        g = goal_error(
            (pose[..., :2] - gxy).norm(dim=-1) / c.pos_scale,
            wrap_angle(pose[..., 2] - gyaw).abs() / c.yaw_scale,
            c,
        )  # (K, H)
        now = self.object_pose if self.object_pose is not None else pose[0, 0]
        p_now = (now[:2] - gxy).norm() / c.pos_scale
        q_now = wrap_angle(now[2] - gyaw).abs() / c.yaw_scale
        g_now = goal_error(p_now, q_now, c) if self.object_pose is not None else g[:, 0]
        g = pessimistic(g, conf, g_now, c)
        out = {
            "goal_final": c.final_weight * g[:, -1],
            "goal_progress": c.progress_weight * g.mean(1),
        }
        ee = preds.get("ee_xy")
        if ee is None and preds.get("ee_pose") is not None:
            ee = torch.as_tensor(preds["ee_pose"])[..., :2]
        active = not self.in_contact and float(torch.maximum(p_now, q_now)) > 1
        if ee is not None and c.approach_weight > 0 and active:
            ee = torch.as_tensor(ee, dtype=torch.float32)[:, -1]
            obj = pose[:, -1, :2]
            target, d = contact_target(obj, gxy, ee, wrap_angle(pose[:, -1, 2] - gyaw), c)
            back = target - c.standoff * d
            r = ee - target
            behind = torch.relu(-(r * d).sum(-1))
            off = segment_distance(ee, target, back) - math.tan(math.radians(c.cone_deg)) * behind
            dist = torch.relu(off) + c.pull * r.norm(dim=-1)
            out["approach"] = c.approach_weight * dist / c.pos_scale
        else:
            out["approach"] = torch.zeros(k)
        tac = preds.get("tactile")
        if tac is not None:
            s = slip_terms(torch.as_tensor(tac, dtype=torch.float32), c, self.in_contact)
            out["slip"] = c.slip_weight * s["slip"]
            out["contact_loss"] = c.contact_weight * s["contact_loss"]
            out["force"] = c.force_weight * s["force"]
        else:
            out["slip"] = out["contact_loss"] = out["force"] = torch.zeros(k)
        du = torch.diff(torch.cat([self.prev_action.expand(k, 1, 2), cand], 1), dim=1)
        out["smooth"] = c.smooth_weight * (du**2).sum((1, 2))
        if self.prior_action is not None:
            out["prior"] = c.prior_weight * ((cand[:, 0] - self.prior_action) ** 2).sum(-1)
        else:
            out["prior"] = torch.zeros(k)
        if conf is not None:
            out["confidence"] = c.confidence_weight * (
                1 - torch.as_tensor(conf, dtype=torch.float32)
            ).mean(1)
        else:
            out["confidence"] = torch.zeros(k)
        std = preds.get("pose_std")
        # Only while on and given: a row of zeros would change torch's summation order in
        # __call__, and the cost would no longer be bit-identical to the cost without the term.
        if std is not None and c.pessimism > 0:
            s = disagreement(std, c)
            if s.shape != g.shape:
                raise ValueError(
                    f"pose_std gives (K, H) = {tuple(s.shape)}; object_pose gives {tuple(g.shape)}"
                )
            out["pessimism"] = c.pessimism * (
                c.final_weight * s[:, -1] + c.progress_weight * s.mean(1)
            )
        return out

    def __call__(self, preds: dict, candidates: torch.Tensor) -> torch.Tensor:
        return torch.stack(list(self.terms(preds, candidates).values())).sum(0)
