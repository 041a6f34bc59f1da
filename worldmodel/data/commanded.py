"""Commanded fingertip poses: the path the controller asked for, not the one the arm took.

The env integrates its fingertip target open loop (``envs.tactile_push``: target += action *
max_speed * dt, clipped to ``ee_workspace``; fixed height and orientation) and the arm's
servos follow it. The measured ``ee_pose`` lags that target by the servo lag (~0.5 mm at full
speed) and, in contact, yields to the object: the two members of a mirrored-patch pair have
identical measured poses up to contact and differ by ~0.2 mm after it. A model that reads
measured poses can therefore tell the hidden patches apart without any taxel. Feeding the
commanded path instead (``ModelConfig.pose_input = "commanded"``) removes that channel: what
a push did to the object can then only be seen (image) or felt (taxels).

The commanded path of a trial is rebuilt from its first measured pose and its actions, the
same way at training (``PushDataset``) and at control time (``controller.predictors``), so
the two agree exactly. This module never imports MuJoCo.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

import numpy as np

from core.limits import EnvLimits  # simulated data: the env's own constants

POSE_INPUTS = ("measured", "commanded")

__all__ = [
    "POSE_INPUTS",
    "CommandLimits",
    "commanded_branch_poses",
    "commanded_poses",
    "limits_from_env_config",
    "pose_input_of",
]


class CommandLimits:
    """How one action becomes a commanded fingertip step: ``step`` m per action unit
    (``dt * max_speed``) and the workspace box ((x0, x1), (y0, y1)) m the target is clipped
    to. Values from ``core.limits.EnvLimits``."""

    def __init__(self, step: float, workspace) -> None:
        step = float(step)
        if not step > 0:
            raise ValueError(f"step={step!r} m per action unit; must be > 0")
        (x0, x1), (y0, y1) = workspace
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"workspace={workspace!r}; need x0 < x1 and y0 < y1")
        self.step = step
        self.lo = np.array([x0, y0], dtype=np.float64)
        self.hi = np.array([x1, y1], dtype=np.float64)

    @classmethod
    def of(cls, limits: Any) -> CommandLimits:
        """From an env's ``EnvLimits`` (or any object with dt, max_speed, ee_workspace)."""
        return cls(float(limits.dt) * float(limits.max_speed), limits.ee_workspace)

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, CommandLimits)
            and self.step == other.step
            and bool(np.all(self.lo == other.lo) and np.all(self.hi == other.hi))
        )

    def __repr__(self) -> str:
        ws = ((self.lo[0], self.hi[0]), (self.lo[1], self.hi[1]))
        return f"CommandLimits(step={self.step}, workspace={ws})"


def pose_input_of(model: Any) -> str:
    """The fingertip poses ``model`` reads: its ``config.pose_input``, "measured" for models
    without one (persistence, older checkpoints)."""
    return str(getattr(getattr(model, "config", None), "pose_input", "measured"))


def limits_from_env_config(env_config: str | Mapping | None, where: str = "") -> CommandLimits:
    """The command limits of a collection from its ``env_config`` file attribute (JSON): the
    simulated env's ``EnvLimits`` with the collection's ``max_speed`` keyword if it set one.
    A file from another source (real-robot imports) is refused: its actions need not be
    fingertip velocities of this env."""
    conf = json.loads(env_config) if isinstance(env_config, str) else dict(env_config or {})
    entry = str(conf.get("entry_point", ""))
    if not entry.startswith("envs."):
        raise ValueError(
            f"{where or 'the data'}: pose_input='commanded' rebuilds the fingertip target from "
            f"the actions of the simulated env (envs.*); this collection's env_config has "
            f"entry_point={entry or None!r}. Use pose_input='measured' for it"
        )
    kw = conf.get("kwargs") or {}
    limits = EnvLimits(**({"max_speed": float(kw["max_speed"])} if "max_speed" in kw else {}))
    dt = conf.get("control_dt")
    if dt is not None and float(dt) != limits.dt:
        raise ValueError(f"{where}: env_config control_dt={dt!r}, the env's dt is {limits.dt}")
    return CommandLimits.of(limits)


def _integrate(start_xy: np.ndarray, actions: np.ndarray, limits: CommandLimits) -> np.ndarray:
    """(..., n, 2) targets after each of ``actions`` (..., n, 2) from ``start_xy`` (..., 2)."""
    out = np.empty(actions.shape, dtype=np.float64)
    p = np.asarray(start_xy, dtype=np.float64)
    acts = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)  # as the env clips
    for t in range(acts.shape[-2]):
        p = np.clip(p + acts[..., t, :] * limits.step, limits.lo, limits.hi)
        out[..., t, :] = p
    return out


def commanded_poses(ee_pose: np.ndarray, action: np.ndarray, limits: CommandLimits) -> np.ndarray:
    """Commanded fingertip poses (T, 7) of a trial.

    ee_pose (T, 7) measured (xyz m + quaternion wxyz); action (T, 2) the action taken after
    each frame (the last one unused). Frame 0 is the measured first pose (the trial starts at
    rest); frame t's x, y are the target after actions 0 .. t-1, its height and orientation
    frame 0's (the env commands both fixed).
    """
    ee_pose, action = np.asarray(ee_pose), np.asarray(action)
    if ee_pose.ndim != 2 or ee_pose.shape[1] != 7 or action.shape != (ee_pose.shape[0], 2):
        raise ValueError(
            f"need ee_pose (T, 7) and action (T, 2); got {ee_pose.shape} and {action.shape}"
        )
    out = np.broadcast_to(ee_pose[:1].astype(np.float64), ee_pose.shape).copy()
    out[1:, :2] = _integrate(ee_pose[0, :2], action[:-1], limits)
    return out


def commanded_branch_poses(
    commanded: np.ndarray,
    branch_start: np.ndarray,
    branch_action: np.ndarray,
    limits: CommandLimits,
) -> np.ndarray:
    """Commanded poses (M, N, H, 7) of counterfactual branches.

    commanded (T, 7): the trial's ``commanded_poses``; branch_start (M,) the frame each branch
    point starts from (before that frame's action); branch_action (M, N, H, 2). Step h of a
    branch is the target after its actions 0 .. h, from frame ``branch_start``'s target.
    """
    m, n, h, _ = branch_action.shape
    start = commanded[np.asarray(branch_start, dtype=np.int64)]  # (M, 7)
    out = np.broadcast_to(start[:, None, None], (m, n, h, 7)).copy()
    start_xy = np.broadcast_to(start[:, None, :2], (m, n, 2))
    out[..., :2] = _integrate(start_xy, branch_action, limits)
    return out
