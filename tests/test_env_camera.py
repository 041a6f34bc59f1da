"""Camera framing (issue 10): the fixed camera frames the pushing workspace.

Measured on rendered frames (geom segmentation of the same camera) and on projections that
``test_projection_matches_calibration`` ties to the env's homography: the box's pixel extent at
the sampled starts, the marker centres of the starts and goals of 25 ``reach`` tasks, the
fingertip and the arm's last links while they push, and the household cluster.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from envs import catalog as cat
from envs import scene
from envs.tactile_push import TactilePushEnv
from envs.tasks import sample_task

# 25 (was 50: sampling a reach task runs its scripted push, 0.24 s each; the 25 give the same
# minimum box extent, 25 x 17 px, and 389 contact frames instead of 742)
N_TASKS = 25
# Extents (sorted: long, short side of the pixel bounding box) of the box under the framing
# that showed the whole table (pos (0.5, 0, 1), target (0.03, 0, 0), fovy 40) at the same starts.
OLD_MIN_EXTENT = (13, 9)


def _marker_centres(pose, height: float) -> np.ndarray:
    """(2, 3) table-frame centres of markers a, b on the top of an object at ``pose``."""
    x, y, yaw = pose
    d = cat.MARKER_OFFSET
    return np.array(
        [[x - s * d * math.sin(yaw), y + s * d * math.cos(yaw), height] for s in (1.0, -1.0)]
    )


def _extent(mask: np.ndarray) -> tuple[int, int]:
    v, u = np.nonzero(mask)
    return tuple(sorted((int(np.ptp(u)) + 1, int(np.ptp(v)) + 1), reverse=True))


def _on_border(mask: np.ndarray) -> bool:
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


@pytest.fixture(scope="module")
def reach():
    """N_TASKS reach tasks, each replayed: start extent/border of the box, and the fingertip and the
    flange in every contact frame (segmentation pixels of the finger, projected flange)."""
    env = TactilePushEnv("visually_identical")
    m = env.model
    box = m.geom("obj_box_geom").id
    finger = {g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name in ("finger", "pad")}
    flange = m.body("panda_flange").id
    out = {"extent": [], "border": [], "tasks": [], "finger_px": [], "flange_uv": []}
    for s in range(N_TASKS):
        task = sample_task(env, "reach", seed=s)
        out["tasks"].append(task)
        obs, info = env.reset(options=dict(task.options))
        seg = env._camera.segment(m, env.data, 64)
        np.testing.assert_array_equal(env._camera.render(m, env.data, 64), obs["image"])
        out["extent"].append(_extent(seg == box))
        out["border"].append(_on_border(seg == box))
        action = np.asarray(task.meta["action"], np.float32)
        for _ in range(task.push_steps):
            obs, _, _, _, info = env.step(action)
            if info["contact"]:
                seg = env._camera.segment(m, env.data, 64)
                out["finger_px"].append(int(np.isin(seg, list(finger)).sum()))
                out["flange_uv"].append(scene.project(env.data.xpos[flange]))
    out["marker_height"] = env.camera_calibration()["marker_height"]
    env.close()
    return out


def test_projection_matches_calibration(vi_env):
    vi_env.reset(seed=3)
    calib = vi_env.camera_calibration()
    hom, h = np.array(calib["homography"]), calib["marker_height"]
    xy = np.array([[0.0, 0.0], [0.15, -0.12], [-0.1, 0.18]])
    p = np.c_[xy, np.ones(3)] @ hom.T
    np.testing.assert_allclose(
        scene.project(np.c_[xy, np.full(3, h)]), p[:, :2] / p[:, 2:], atol=1e-4
    )
    # (the MJCF stores the camera axes to 6 digits)
    # a point behind the camera has no pixel
    assert np.isnan(scene.project(scene.CAMERA_POS + np.array([0.0, 0.0, 1.0]))).all()


def test_box_spans_about_twice_its_old_extent_and_stays_whole(reach):
    ext = np.array(reach["extent"])  # (N, 2) long, short
    assert ext[:, 0].min() >= 25 and ext[:, 1].min() >= 17, ext.min(0)
    assert (
        ext[:, 0].min() >= 1.9 * OLD_MIN_EXTENT[0] and ext[:, 1].min() >= 1.85 * OLD_MIN_EXTENT[1]
    )
    # the whole box is in view at every start (no box pixel on the image border)
    assert not any(reach["border"])


def test_default_start_extent(vi_env):
    _obs, _info = vi_env.reset(seed=0)
    seg = vi_env._camera.segment(vi_env.model, vi_env.data, 64)
    mask = seg == vi_env.model.geom("obj_box_geom").id
    assert _extent(mask) == (26, 19) and not _on_border(mask)


def test_start_and_goal_markers_in_view(reach):
    uv = []
    for task in reach["tasks"]:
        for pose in (task.options["object_pose"], task.options["goal"]):
            uv.append(scene.project(_marker_centres(pose, reach["marker_height"])))
    uv = np.concatenate(uv)
    assert uv.shape == (4 * N_TASKS, 2)
    assert uv.min() >= 0.0 and uv.max() <= 63.0, (uv.min(0), uv.max(0))


def test_fingertip_and_flange_in_view_during_contact(reach):
    assert len(reach["finger_px"]) > 150  # contact frames of the 25 pushes (389)
    # the finger is seen, not only inside the frame; from +x the box hides it in a few frames
    px = np.array(reach["finger_px"])
    print(f"finger pixels in contact frames: median {np.median(px)}, hidden {np.mean(px == 0):.3f}")
    assert np.median(px) >= 6 and np.mean(px == 0) <= 0.02
    uv = np.array(reach["flange_uv"])
    assert uv.min() >= 0.0 and uv.max() <= 63.0


def test_segmentation_leaves_frames_unchanged(vi_env):
    obs, _ = vi_env.reset(seed=1)
    seg = vi_env._camera.segment(vi_env.model, vi_env.data, 64)
    assert seg.shape == (64, 64) and seg.dtype == np.int32
    assert (seg == -1).sum() == 0  # the table and floor fill the background
    np.testing.assert_array_equal(
        vi_env._camera.render(vi_env.model, vi_env.data, 64), obs["image"]
    )


def test_household_target_in_view_others_counted(hh_env):
    """Target fully in view at every sampled reset; the others lie around it in a wider region
    (CLUSTER_REGION), so only some of them are: the counts are pinned here and in
    docs/experiments/2026-12-15-camera-framing.md."""
    m = hh_env.model
    full = part = total = 0
    for s in range(30):
        _obs, info = hh_env.reset(seed=s)
        seg = hh_env._camera.segment(m, hh_env.data, 64)
        for k, oid in enumerate(info["objects"]):
            body = hh_env._obj[oid].body
            geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body]
            mask = np.isin(seg, geoms)
            fp = hh_env.scene.footprint(oid)
            x, y, yaw = info["object_poses"][k]
            ex, ey = fp.extent(yaw)
            top = 2 * hh_env.scene.rest_height(oid)
            corners = np.array(
                [
                    [x + sx * ex, y + sy * ey, z]
                    for sx in (-1, 1)
                    for sy in (-1, 1)
                    for z in (0, top)
                ]
            )
            uv = scene.project(corners)
            inside = bool(uv.min() >= -0.5 and uv.max() <= 63.5)
            if k == 0:
                assert inside and mask.any() and not _on_border(mask), (s, oid)
                continue
            total += 1
            full += inside
            part += bool(mask.any())
    assert total > 60
    print(f"household others: {full}/{total} fully in view, {part}/{total} at least partly")
    assert full / total >= 0.15 and part / total >= 0.9
