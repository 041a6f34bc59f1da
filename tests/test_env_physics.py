"""TactilePush-v0 physics: taxels against an independent reference, friction patches, IK."""

import math

import mujoco
import numpy as np
import pytest

from envs import FRICTION_PATCHES, panda, scene
from envs import tactile_push as tp

PUSH = dict(object_pose=(0.0, 0.0, 0.0), ee_start=(-0.075, 0.0), goal=(0.1, 0.0, 0.0))


@pytest.fixture(scope="module")
def env():
    e = tp.TactilePushEnv("visually_identical")
    yield e
    e.close()


def reference_taxels(model, data) -> np.ndarray:
    """Independent taxel reading: mj_contactForce of every contact on a dome geom, rotated into
    the pad frame, added to that dome's cell. Returns (4, 4, 3): normal, shear x, shear y of
    the force the objects exert on the pad (normal > 0 when pressed)."""
    site = model.site("taxel_site").id
    rot = data.site_xmat[site].reshape(3, 3)
    cells = {}
    for row, col, _, _ in scene.dome_offsets():
        cells[model.geom(f"dome_{row}_{col}").id] = (row, col)
    out = np.zeros((4, 4, 3))
    f6 = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        for g, sign in ((c.geom2, 1.0), (c.geom1, -1.0)):  # force on geom2 is along +normal
            if g in cells:
                mujoco.mj_contactForce(model, data, i, f6)
                world = c.frame.reshape(3, 3).T @ f6[:3] * sign
                pad = rot.T @ world  # pad frame: x, y in the face, z into the finger
                r, k = cells[g]
                out[r, k] += [pad[2], pad[0], pad[1]]
    return out


def _push(env, patch, steps, action=(1.0, 0.0), pose=(0.0, 0.0, 0.0)):
    obs, info = env.reset(seed=0, options={**PUSH, "object_pose": pose, "friction_patch": patch})
    first = obs["image"]
    env.infos = []
    for _ in range(steps):
        obs, _, _, _, info = env.step(np.array(action, np.float32))
        env.infos.append(info)
    return first, obs, info


@pytest.mark.parametrize("yaw", [0.0, 0.35])
def test_taxels_equal_independent_contact_force_binning(env, yaw, monkeypatch):
    """Per physics step the plugin equals the reference; the observation is their mean."""
    _push(env, "none", 8, pose=(0.0, 0.0, yaw))
    refs = []
    real_step = mujoco.mj_step

    def recording_step(m, d):
        real_step(m, d)
        adr = m.sensor("taxels").adr[0]
        plugin = d.sensordata[adr : adr + 48].reshape(3, 4, 4).transpose(1, 2, 0)[::-1]
        ref = reference_taxels(m, d)
        np.testing.assert_allclose(plugin, ref, atol=1e-9)
        refs.append(ref)

    monkeypatch.setattr(tp.mujoco, "mj_step", recording_step)
    obs, _, _, _, info = env.step(np.array([1.0, 0.0], np.float32))
    monkeypatch.undo()
    assert len(refs) == scene.N_SUBSTEPS
    np.testing.assert_allclose(obs["tactile"], np.mean(refs, axis=0), rtol=1e-6, atol=1e-7)
    assert info["contact"] and obs["tactile"][..., 0].sum() > 0.5
    # several taxels respond (compliant pad, soft dome contacts), none pulls
    assert (obs["tactile"][..., 0] > 0.01).sum() >= 4
    assert obs["tactile"][..., 0].min() >= 0.0


def test_zero_taxels_without_contact(env):
    env.reset(seed=0, options={**PUSH, "ee_start": (-0.12, 0.0)})
    for _ in range(5):
        obs, _, _, _, info = env.step(np.array([-1.0, 0.3], np.float32))  # away from the box
        assert np.all(obs["tactile"] == 0.0) and not info["contact"] and not info["slip"]


def test_positive_normal_force_during_push(env):
    _, obs, info = _push(env, "center", 12)
    normal = obs["tactile"][..., 0]
    # The sliding box (1.1 kg) resists with about its base friction: N ~ mu m g.
    assert 0.5 < normal.sum() < 20.0
    assert info["contact"]
    assert np.abs(obs["tactile"][..., 1:]).sum() < normal.sum()  # a square push: little shear
    assert info["object_pose"][0] > 0.02  # the box moved forward


def test_images_identical_whatever_the_patch(env):
    images = []
    for patch in FRICTION_PATCHES:
        obs, _ = env.reset(seed=3, options={**PUSH, "friction_patch": patch})
        obs2 = env.step(np.array([-0.5, 0.0], np.float32))[0]  # no contact: nothing moves
        images.append((obs["image"], obs2["image"]))
    for a, b in images[1:]:
        assert np.array_equal(a, images[0][0]) and np.array_equal(b, images[0][1])


def test_mirrored_corner_patches_turn_the_box_opposite_ways(env):
    first_l, _, info_l = _push(env, "corner_fl", 30)
    slips_l = [i["slip"] for i in env.infos]
    first_r, _, info_r = _push(env, "corner_fr", 30)
    _, _, info_n = _push(env, "none", 30)
    slips_n = [i["slip"] for i in env.infos]
    # slip: the turning box slides along the pad; the straight push does not
    assert sum(slips_l) >= 3 and sum(slips_n) == 0
    assert all(i["contact"] for i in env.infos[6:])
    assert np.array_equal(first_l, first_r)
    yaw_l, yaw_r = (math.degrees(i["object_pose"][2]) for i in (info_l, info_r))
    assert yaw_l > 15.0 and yaw_r < -15.0, (yaw_l, yaw_r)
    assert yaw_l - yaw_r > 40.0
    assert abs(yaw_l + yaw_r) < 5.0  # mirror images of each other
    assert abs(math.degrees(info_n["object_pose"][2])) < 5.0  # no patch: nearly straight
    assert info_l["object_pose"][1] > 0.01 > -0.01 > info_r["object_pose"][1]


def test_ik_tracks_a_straight_line_at_constant_height(env):
    start = np.array([-0.12, -0.15])
    env.reset(seed=0, options={"object_pose": (0.2, 0.25, 0.0), "ee_start": tuple(start)})
    direction = np.array([0.8, 0.6])
    tips, quats = [], []
    for _ in range(25):
        obs, _, _, _, _ = env.step(direction.astype(np.float32))
        tips.append(obs["ee_pose"][:3])
        quats.append(obs["ee_pose"][3:])
    tips = np.array(tips)
    rel = tips[:, :2] - start
    perp = rel @ np.array([-direction[1], direction[0]])
    assert np.abs(perp).max() < 0.002
    assert np.abs(tips[:, 2] - scene.PAD_HEIGHT).max() < 0.002
    travelled = rel[-1] @ direction  # |direction| = 1: 25 steps at 0.05 m/s = 0.125 m
    assert travelled == pytest.approx(25 * 0.1 * 0.05, rel=0.05)
    tilt = [2 * math.degrees(math.acos(min(1.0, abs(q[0])))) for q in quats]
    assert max(tilt) < 1.0


def test_joint_limits_respected_at_the_workspace_edge(env):
    env.reset(seed=0, options={"object_pose": (-0.25, 0.3, 0.0), "ee_start": (0.1, 0.0)})
    (x0, x1), (y0, y1) = env.limits.ee_workspace
    corners = []
    for action in ([1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]):
        for _ in range(60):
            obs, _, _, _, _ = env.step(np.array(action, np.float32))
            q = obs["joint_pos"]
            assert np.all(q >= panda.JOINT_LIMITS[:, 0]) and np.all(q <= panda.JOINT_LIMITS[:, 1])
            x, y = obs["ee_pose"][:2]
            assert x0 - 0.005 <= x <= x1 + 0.005 and y0 - 0.005 <= y <= y1 + 0.005
        corners.append(obs["ee_pose"][:2])
    # the far corners of the workspace are reached (clipped target, not a stalled arm)
    np.testing.assert_allclose(corners[0], [x1, y1], atol=0.004)
    np.testing.assert_allclose(corners[2], [x1, y0], atol=0.004)
