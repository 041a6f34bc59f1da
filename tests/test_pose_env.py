"""Marker pose estimator on real env frames (64x64) against the simulator's ground truth."""

import numpy as np
import pytest
import torch

gym = pytest.importorskip("gymnasium")
envs = pytest.importorskip("envs")

from core.pose import MarkerPoseEstimator  # noqa: E402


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
    # Markers are ~5 px across under the workspace framing (issue 10); errors come from pixel
    # quantisation. Measured on 60 such frames: position median 0.8 mm, p90 1.4, max 1.9; yaw
    # median 0.6 deg, p90 1.2, max 1.7 (the whole-table framing: 2.1 / 3.3 / 4.3 mm and
    # 1.5 / 3.7 / 5.1 deg, when this test allowed 4 mm median, 10 mm max, 5 deg p90, 7 deg max).
    assert pos.max() < 0.003 and np.median(pos) < 0.0012
    assert np.percentile(yaw, 90) < 2.0 and yaw.max() < 2.5
    assert min(conf) > 0.9
