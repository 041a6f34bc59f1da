"""The controller protocol every controller implements, and the image pose tracker they share.

A controller is driven by the closed loop (``controller.loop.run_episode``)::

    controller.reset(env, obs, info)        # once per episode, before the first act
    u, log = controller.act(obs, info)      # u: (2,) action in [-1, 1]; log: a JSON-able dict
    controller.observe(obs, info)           # after each env.step, with its result

``log`` has at least ``u_plan``, ``u`` (both (2,) lists), ``plan_ms``, ``intervened`` and
``filter_status``. Implementations: ``controller.mpc.MPCController``, the baselines in
``controller.baselines``, ``controller.rl.PolicyController``.
"""

from __future__ import annotations

import numpy as np
import torch

from core.pose import MarkerPoseEstimator, PoseConfig

__all__ = ["Controller", "PoseTracker", "estimator_for"]


class Controller:
    """Interface of all controllers (see the module doc): ``reset`` and ``act`` must be
    implemented; ``observe`` does nothing unless a controller keeps state across steps."""

    name = "controller"

    def reset(self, env, obs: dict, info: dict) -> None:
        raise NotImplementedError

    def act(self, obs: dict, info: dict) -> tuple[np.ndarray, dict]:
        raise NotImplementedError

    def observe(self, obs: dict, info: dict) -> None:
        pass


class PoseTracker:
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


def estimator_for(env, pose_cfg: PoseConfig) -> MarkerPoseEstimator:
    return MarkerPoseEstimator(env.unwrapped.camera_calibration(), pose_cfg)
