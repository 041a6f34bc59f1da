"""Marker pose estimation: synthetic renders with a known homography (env frames: see below)."""

import math

import numpy as np
import pytest
import torch

from core.pose import CameraCalibration, MarkerPoseEstimator, PoseConfig

# Synthetic markers are ~1.9 px in area (radius 1.1 cm at ~70 px/m): confidence 1 at 0.8 px.
# A perspective homography of roughly the env's camera (table 0.8 m x 0.9 m into 64 x 64).
H = np.array([[0.0, -70.0, 31.5], [-60.0, 0.0, 31.5], [0.0, 0.0, 1.0]]) @ np.array(
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.25, 0.0, 1.0]]
)
CALIB = CameraCalibration(64, 64, H, {"a": [220, 30, 30], "b": [30, 60, 220]}, 0.04)


def render(pose, faint=1.0, size=64, sub=8):
    """Anti-aliased discs of radius 1.1 cm at the markers on a textured grey table."""
    x, y, yaw = pose
    d = CALIB.marker_offset
    centres = {
        "a": (x - d * math.sin(yaw), y + d * math.cos(yaw)),
        "b": (x + d * math.sin(yaw), y - d * math.cos(yaw)),
    }
    g = (np.arange(size * sub) + 0.5) / sub - 0.5
    vv, uu = np.meshgrid(g, g, indexing="ij")
    xy = CALIB.to_table(np.stack([uu, vv], -1))
    img = np.full((size * sub, size * sub, 3), 120.0)
    img += 10 * np.sin(40 * xy[..., :1])  # table texture
    box = (np.abs(xy[..., 0] - x) < 0.05) & (np.abs(xy[..., 1] - y) < 0.08)
    img[box] = (140, 140, 135)
    for k, (cx, cy) in centres.items():
        m = np.hypot(xy[..., 0] - cx, xy[..., 1] - cy) < 0.011
        img[m] = (1 - faint) * img[m] + faint * CALIB.marker_rgb[k]
    img = img.reshape(size, sub, size, sub, 3).mean((1, 3))
    return np.clip(img.round(), 0, 255).astype(np.uint8)


def test_calibration_round_trip_and_validation():
    xy = np.random.default_rng(0).uniform(-0.3, 0.3, (10, 2))
    np.testing.assert_allclose(CALIB.to_table(CALIB.to_pixel(xy)), xy, atol=1e-12)
    with pytest.raises(ValueError, match="homography must be 3x3"):
        CameraCalibration(64, 64, np.eye(2), CALIB.marker_rgb, 0.04)
    with pytest.raises(ValueError, match="lacks \\['marker_offset'\\]"):
        CameraCalibration.from_dict({"width": 64, "height": 64, "homography": H, "marker_rgb": {}})


def test_pose_accuracy_on_synthetic_frames_all_layouts():
    rng = np.random.default_rng(0)
    poses = np.stack(
        [rng.uniform(-0.15, 0.15, 20), rng.uniform(-0.15, 0.15, 20), rng.uniform(-3, 3, 20)], 1
    )
    imgs = np.stack([render(p) for p in poses])
    est = MarkerPoseEstimator(CALIB, PoseConfig(full_mass=0.8))
    for x in (
        torch.from_numpy(imgs),  # uint8 channels-last
        torch.from_numpy(imgs).float(),  # 0-255 float channels-last
        torch.from_numpy(imgs).permute(0, 3, 1, 2).float() / 255,  # [0, 1] channels-first
    ):
        out = est(x.reshape(4, 5, *x.shape[1:]))  # arbitrary leading dims
        got = out["pose"].reshape(20, 3).double().numpy()
        pos_err = np.linalg.norm(got[:, :2] - poses[:, :2], axis=1)
        yaw_err = np.abs((got[:, 2] - poses[:, 2] + np.pi) % (2 * np.pi) - np.pi)
        assert pos_err.max() < 0.01 and np.degrees(yaw_err).max() < 5
        assert out["confidence"].shape == (4, 5) and float(out["confidence"].min()) > 0.9


def test_confidence_drops_when_markers_faint_or_absent():
    est = MarkerPoseEstimator(CALIB, PoseConfig(full_mass=0.8))
    p = (0.02, -0.03, 0.4)
    c = [float(est(torch.from_numpy(render(p, faint=f)))["confidence"]) for f in (1.0, 0.5, 0.0)]
    assert c[0] > 0.9 and c[2] == 0.0 and c[1] < c[0]


def test_differentiable_through_soft_masks():
    img = torch.from_numpy(render((0.0, 0.0, 0.3))).float().permute(2, 0, 1) / 255
    img.requires_grad_(True)
    out = MarkerPoseEstimator(CALIB, PoseConfig(full_mass=0.8))(img)
    out["pose"][0].backward()
    assert img.grad is not None and float(img.grad.abs().sum()) > 0


def test_bad_layout_is_refused():
    with pytest.raises(ValueError, match=r"images must be \(\.\.\., 64, 64, 3\)"):
        MarkerPoseEstimator(CALIB)(torch.zeros(2, 32, 32, 3))
    with pytest.raises(ValueError, match="colour_sigma must be > 0"):
        PoseConfig(colour_sigma=0)
