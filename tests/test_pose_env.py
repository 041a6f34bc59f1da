"""Marker pose estimator on real env frames (64x64) against the simulator's ground truth."""

import numpy as np
import pytest
import torch

gym = pytest.importorskip("gymnasium")
envs = pytest.importorskip("envs")

from worldmodel.pose import MarkerPoseEstimator  # noqa: E402


def test_pose_accuracy_on_env_frames():
    env = gym.make("TactilePush-v0", scenario="visually_identical")
    rng = np.random.default_rng(0)
    pos, yaw, conf = [], [], []
    for s in range(24):
        obs, info = env.reset(seed=s)
        for _ in range(s % 8):  # some frames with the fingertip moving / touching
            obs, _, _, _, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        est = MarkerPoseEstimator(env.unwrapped.camera_calibration())
        out = est(torch.from_numpy(obs["image"]))
        p, g = out["pose"].double().numpy(), info["object_pose"]
        pos.append(np.linalg.norm(p[:2] - g[:2]))
        yaw.append(abs(np.degrees(np.remainder(p[2] - g[2] + np.pi, 2 * np.pi) - np.pi)))
        conf.append(float(out["confidence"]))
    env.close()
    pos, yaw = np.array(pos), np.array(yaw)
    # Markers are ~2 x 2 px at 64 x 64: errors come from pixel quantisation.
    assert pos.max() < 0.01 and np.median(pos) < 0.004
    assert np.percentile(yaw, 90) < 5.0 and yaw.max() < 7.0
    assert min(conf) > 0.9
