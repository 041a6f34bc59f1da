"""The closed loop: ``run_episode(env, controller)`` runs one episode and logs every step."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from controller.base import Controller
from controller.limits import env_limits
from envs.tasks import SUCCESS_RULES  # "reached" / "final": a task suite carries its rule

__all__ = ["SUCCESS_RULES", "EpisodeLog", "run_episode"]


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
    success_rule: str = "reached",
) -> EpisodeLog:
    """Run one closed-loop episode and return its log.

    env: a ``TactilePush-v0`` env (wrapped or not); seed/options: passed to ``env.reset``.
    max_steps: cap on control steps (default: the env's time limit, 80). stop_on_success: end
    as soon as the env reports success (success = reached the goal within the episode).
    record: keep the observation images (64x64) as frames. progress: optional callable(step).
    success_rule: ``"reached"`` (success = within the tolerances at any step; ends the episode
    when ``stop_on_success``) or ``"final"`` (the whole budget runs, success = within the
    tolerances after the last step; ``reached`` in the summary still says whether it ever was).
    Per step the log records the observation summary, the planned and executed (filtered)
    action, the predicted vs observed taxels and object pose of the next step, cost terms,
    planning time and the env's info.
    """
    if success_rule not in SUCCESS_RULES:
        raise ValueError(f"success_rule={success_rule!r}; allowed: {SUCCESS_RULES}")
    if success_rule == "final":
        stop_on_success = False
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
    reached = first_success is not None
    log.summary = {
        "success": bool(info.get("is_success")) if success_rule == "final" else reached,
        "reached": reached,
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
