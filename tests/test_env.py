"""TactilePush-v0: API, determinism, bad input, vector env, rendering, planner interface."""

import math

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs import catalog as cat
from envs import scene
from envs.tactile_push import TactilePushEnv
from envs.video import write_video

PUSH = dict(object_pose=(0.0, 0.0, 0.0), ee_start=(-0.075, 0.0), goal=(0.1, 0.0, 0.0))


def _same(a: dict, b: dict) -> bool:
    return all(np.array_equal(a[k], b[k]) for k in a)


def test_exports_and_registration():
    assert envs.CONTROL_DT == 0.1 and envs.PHYSICS_DT == 0.002
    assert set(envs.SEEN_PATCHES) | set(envs.UNSEEN_PATCHES) <= set(envs.FRICTION_PATCHES)
    assert not set(envs.SEEN_PATCHES) & set(envs.UNSEEN_PATCHES)
    # the dataset split: training sees the centre, the edges and no patch; the corners are held out
    assert set(envs.SEEN_PATCHES) == {"center", "edge_f", "edge_b", "edge_l", "edge_r", "none"}
    assert set(envs.UNSEEN_PATCHES) == {"corner_fl", "corner_fr", "corner_bl", "corner_br"}
    assert len(envs.HOUSEHOLD_CATALOG) >= 20
    assert not set(envs.SEEN_OBJECTS) & set(envs.UNSEEN_OBJECTS)
    assert set(envs.SEEN_OBJECTS) | set(envs.UNSEEN_OBJECTS) == set(envs.HOUSEHOLD_CATALOG)
    rgbs = [spec.rgb for spec in envs.HOUSEHOLD_CATALOG.values()]
    assert len(set(rgbs)) == len(rgbs)  # distinct colours
    env = gym.make("TactilePush-v0", scenario="household")
    assert env.spec.max_episode_steps == 80
    assert env.action_space == gym.spaces.Box(-1, 1, (2,), np.float32)
    env.close()


@pytest.mark.parametrize("scenario", ["visually_identical", "household"])
def test_check_env(scenario):
    env = TactilePushEnv(scenario)
    check_env(env, skip_render_check=True)
    env.close()


def test_same_seed_bit_identical_and_reset_restores(hh_env):
    other = TactilePushEnv("household")
    acts = np.random.default_rng(0).uniform(-1, 1, (4, 2)).astype(np.float32)
    runs = []
    for env in (hh_env, other, hh_env):  # the third run: reset after an episode restores it
        obs, info = env.reset(seed=7)
        seq = [obs]
        for a in acts:
            seq.append(env.step(a)[0])
        runs.append((seq, info["objects"]))
    assert runs[0][1] == runs[1][1] == runs[2][1]
    for r in runs[1:]:
        assert all(_same(a, b) for a, b in zip(runs[0][0], r[0], strict=False))
    assert not _same(runs[0][0][0], hh_env.reset(seed=8)[0])  # the seed matters
    other.close()


def test_observation_contents(vi_env):
    obs, info = vi_env.reset(seed=0, options=PUSH)
    assert obs["image"].dtype == np.uint8 and obs["image"].shape == (64, 64, 3)
    assert obs["tactile"].dtype == np.float32 and obs["tactile"].shape == (4, 4, 3)
    np.testing.assert_allclose(obs["ee_pose"][:3], [-0.075, 0.0, scene.PAD_HEIGHT], atol=1e-3)
    np.testing.assert_allclose(np.abs(obs["ee_pose"][3]), 1.0, atol=1e-3)  # pad faces +x
    np.testing.assert_allclose(obs["desired_goal"], [0.1, 0.0, 0.0])
    np.testing.assert_allclose(info["object_pose"], [0.0, 0.0, 0.0], atol=1e-9)
    assert "object_pose" not in obs
    assert info["reward_pos"] == pytest.approx(-10 * 0.1) and info["reward_yaw"] == 0
    _, reward, _, _, info = vi_env.step(np.zeros(2, np.float32))
    assert reward == pytest.approx(info["reward_pos"] + info["reward_yaw"])
    # at the goal: success (no termination)
    _, info = vi_env.reset(seed=0, options={**PUSH, "goal": (0.01, 0.0, math.radians(8))})
    assert info["is_success"] and info["pos_err"] == pytest.approx(0.01, abs=1e-9)
    _, info = vi_env.reset(seed=0, options={**PUSH, "goal": (0.0, 0.0, math.radians(12))})
    assert not info["is_success"]


def test_sampled_resets_are_valid(hh_env, vi_env):
    for seed in range(6):
        obs, info = hh_env.reset(seed=seed)
        assert 3 <= len(info["objects"]) <= 6 and info["target"] == info["objects"][0]
        assert set(info["objects"]) <= set(envs.SEEN_OBJECTS)
        assert cat.HOUSEHOLD_CATALOG[info["target"]].target_ok
        assert np.all(obs["tactile"] == 0)
        assert hh_env.observation_space.contains(obs)
        _, info = vi_env.reset(seed=seed)
        assert info["friction_patch"] in envs.SEEN_PATCHES
    unseen = TactilePushEnv("household", object_set="unseen")
    _, info = unseen.reset(seed=0)
    assert set(info["objects"]) <= set(envs.UNSEEN_OBJECTS)
    unseen.close()


def test_action_errors_and_clipping(vi_env):
    vi_env.reset(seed=0, options=PUSH)
    for bad in ([np.nan, 0.0], [0.0, np.inf]):
        with pytest.raises(ValueError, match=r"finite.*Box"):
            vi_env.step(np.array(bad, np.float32))
    with pytest.raises(ValueError, match=r"shape \(2,\).*got shape \(3,\)"):
        vi_env.step(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match=r"numeric.*dtype"):
        vi_env.step(np.array(["a", "b"]))
    _, _, _, _, info = vi_env.step(np.array([3.0, -0.5]))
    assert info["action_clipped"]
    _, _, _, _, info = vi_env.step(np.array([1.0, -0.5]))
    assert not info["action_clipped"]


def test_option_and_constructor_errors(vi_env, hh_env):
    with pytest.raises(ValueError, match="scenario must be one of"):
        TactilePushEnv("kitchen")
    with pytest.raises(ValueError, match="object_set"):
        TactilePushEnv("household", object_set="train")
    with pytest.raises(ValueError, match="friction_patch must be None or one of"):
        TactilePushEnv(friction_patch="corner")
    with pytest.raises(ValueError, match="render_mode"):
        TactilePushEnv(render_mode="human")
    with pytest.raises(ValueError, match="max_speed"):
        TactilePushEnv(max_speed=-1)
    cases = [
        (vi_env, {"friction_patch": "corner"}, "allowed:.*corner_fl"),
        (vi_env, {"object_pose": (0.9, 0.0, 0.0)}, "off the allowed region"),
        (vi_env, {"goal": (0.0, -2.0, 0.0)}, "off the allowed region"),
        (vi_env, {"ee_start": (0.3, 0.0)}, "off the allowed region"),
        (vi_env, {"object_pose": (0.0, 0.0, 0.0), "ee_start": (0.0, 0.07)}, "on object 'box'"),
        (vi_env, {"object_pose": "abc"}, "3 numbers"),
        (vi_env, {"object_pose": (0.0, 0.0)}, "3 finite numbers"),
        (vi_env, {"goal": (0.0, np.nan, 0.0)}, "3 finite numbers"),
        (vi_env, {"speed": 1}, "unknown reset option.*allowed"),
        (vi_env, {"objects": ["mug"]}, "household"),
        (hh_env, {"objects": ["mug", "teapot"]}, "unknown object id.*teapot.*allowed"),
        (hh_env, {"objects": "mug"}, "list of ids"),
        (hh_env, {"objects": ["apple", "mug"]}, "target.*Allowed targets"),
        (hh_env, {"friction_patch": "center"}, "visually_identical"),
    ]
    for env, opts, msg in cases:
        with pytest.raises(ValueError, match=msg):
            env.reset(seed=0, options=opts)
    with pytest.raises(ValueError, match="dict"):
        vi_env.reset(options=[1, 2])


def test_named_objects_and_termination(hh_env):
    objs = ["cracker_box", "mug", "apple"]
    _obs, info = hh_env.reset(seed=1, options={"objects": objs, "object_pose": (0.05, 0.0, 0.3)})
    assert info["objects"] == objs and info["target"] == "cracker_box"
    assert info["object_poses"].shape == (3, 3)
    np.testing.assert_allclose(info["object_poses"][0], [0.05, 0.0, 0.3], atol=1e-9)
    # Every other object sits clear of the target (no initial overlap -> nothing jumps).
    _, _, term, _, info2 = hh_env.step(np.zeros(2, np.float32))
    np.testing.assert_allclose(info2["object_poses"][:, :2], info["object_poses"][:, :2], atol=2e-3)
    assert not term
    # Carry the target past the table edge: the episode terminates.
    adr = hh_env._obj["cracker_box"]["qadr"]
    hh_env.data.qpos[adr] = 0.5
    mujoco.mj_forward(hh_env.model, hh_env.data)
    _, _, term, trunc, _ = hh_env.step(np.zeros(2, np.float32))
    assert term and not trunc


def test_sim_instability_truncates_and_reset_recovers(vi_env):
    vi_env.reset(seed=0, options=PUSH)
    vi_env.data.qvel[vi_env._obj["box"]["dadr"]] = 1e12  # beyond MuJoCo's velocity bound
    obs, _, term, trunc, info = vi_env.step(np.zeros(2, np.float32))
    assert trunc and not term and "instability" in info["sim_error"]
    assert vi_env.observation_space.contains(obs)
    with pytest.raises(RuntimeError, match=r"episode ended at step 1 \(truncated: MuJoCo instab"):
        vi_env.step(np.zeros(2, np.float32))
    obs, info = vi_env.reset(seed=0, options=PUSH)
    _, _, term, trunc, info = vi_env.step(np.array([1.0, 0.0], np.float32))
    assert not trunc and "sim_error" not in info
    np.testing.assert_allclose(info["object_pose"], [0.0, 0.0, 0.0], atol=1e-4)


def test_async_vector_env_two_workers():
    venv = envs.make_vector_env(2, scenario="visually_identical")
    obs, _ = venv.reset(seed=[3, 4])
    assert obs["image"].shape == (2, 64, 64, 3) and obs["tactile"].shape == (2, 4, 4, 3)
    for _ in range(3):
        obs, rew, _term, _trunc, _infos = venv.step(np.ones((2, 2), np.float32) * 0.5)
    assert rew.shape == (2,) and obs["joint_pos"].shape == (2, 7)
    assert not np.array_equal(obs["image"][0], obs["image"][1])  # different seeds
    venv.close()
    # household clusters differ in size: the vector info pads object_poses to (6, 3)
    venv = envs.make_vector_env(2, scenario="household")
    _, infos = venv.reset(seed=[0, 1])
    _, _, _, _, infos = venv.step(np.zeros((2, 2), np.float32))
    assert infos["object_poses"].shape == (2, 6, 3)
    for i in range(2):
        n = len(infos["objects"][i])
        assert np.isfinite(infos["object_poses"][i, :n]).all()
        assert np.isnan(infos["object_poses"][i, n:]).all()
    venv.close()


def test_render_headless_and_video(tmp_path):
    env = gym.make("TactilePush-v0", scenario="household", render_mode="rgb_array", render_size=96)
    env.reset(seed=0)
    frames = [env.render()]
    for _ in range(2):
        env.step(env.action_space.sample())
        frames.append(env.render())
    assert frames[0].shape == (96, 96, 3) and frames[0].dtype == np.uint8
    assert frames[0].std() > 10  # a scene, not a blank frame
    path = write_video(frames, tmp_path / "ep.gif", fps=10)
    import imageio.v2 as imageio

    back = imageio.mimread(path)
    assert len(back) == 3 and back[0].shape[:2] == (96, 96)
    with pytest.raises(ValueError, match="end in one of"):
        write_video(frames, tmp_path / "ep.avi")
    with pytest.raises(ValueError, match="uint8"):
        write_video([np.zeros((4, 4, 3))], tmp_path / "x.gif")
    assert not list(tmp_path.glob(".*tmp*"))
    env.close()


def test_state_replay_bit_exact(hh_env):
    hh_env.reset(seed=5)
    rng = np.random.default_rng(1)
    for _ in range(3):
        hh_env.step(rng.uniform(-1, 1, 2))
    state = hh_env.get_sim_state()
    acts = rng.uniform(-1, 1, (4, 2))
    ref = [hh_env.step(a) for a in acts]
    other = TactilePushEnv("household")
    other.reset(seed=123)  # a different scene first: the state carries the object set
    for env in (hh_env, other):
        env.set_sim_state(state)
        for a, (obs_r, rew_r, _, _, info_r) in zip(acts, ref, strict=False):
            obs, rew, _, _, info = env.step(a)
            assert _same(obs, obs_r) and rew == rew_r
            np.testing.assert_array_equal(info["object_poses"], info_r["object_poses"])
    with pytest.raises(ValueError, match="get_sim_state"):
        other.set_sim_state(state[:-1])
    vi = TactilePushEnv("visually_identical")
    with pytest.raises(ValueError, match="get_sim_state"):
        vi.set_sim_state(state)
    other.close()
    vi.close()


def test_oracle_rollout_matches_stepping(vi_env):
    vi_env.reset(seed=0, options={**PUSH, "friction_patch": "corner_fl", "ee_start": (-0.06, 0)})
    for _ in range(2):
        vi_env.step(np.array([1.0, 0.0]))
    before = vi_env.get_sim_state()
    rng = np.random.default_rng(0)
    actions = np.concatenate([np.ones((1, 4, 2)) * [1.0, 0.0], rng.uniform(-1, 1, (2, 4, 2))])
    out = vi_env.oracle_rollout(actions)
    assert out["object_pose"].shape == (3, 4, 3) and out["tactile"].shape == (3, 4, 4, 4, 3)
    assert out["ee_pose"].shape == (3, 4, 7) and out["contact"].shape == (3, 4)
    np.testing.assert_array_equal(vi_env.get_sim_state(), before)  # env untouched
    assert out["contact"][0].all()  # the straight push keeps touching the box
    for k in (0, 2):
        vi_env.set_sim_state(before)
        for h in range(4):
            obs, _, _, _, info = vi_env.step(actions[k, h])
            np.testing.assert_array_equal(out["object_pose"][k, h], info["object_pose"])
            np.testing.assert_array_equal(out["tactile"][k, h], obs["tactile"])
            np.testing.assert_array_equal(out["ee_pose"][k, h], obs["ee_pose"])
            assert out["contact"][k, h] == info["contact"] and out["slip"][k, h] == info["slip"]
    with pytest.raises(ValueError, match=r"\(K, H, 2\)"):
        vi_env.oracle_rollout(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="finite"):
        vi_env.oracle_rollout(np.full((1, 1, 2), np.nan))


def _marker_centroids(image):
    out = {}
    for name in ("a", "b"):
        mask = cat.marker_mask(image, name)
        if mask.sum() == 0:
            out[name] = None
            continue
        rows, cols = np.nonzero(mask)
        out[name] = np.array([cols.mean(), rows.mean()])
    return out


def _project(hom, xy):
    p = np.asarray(hom) @ np.array([xy[0], xy[1], 1.0])
    return p[:2] / p[2]


@pytest.mark.parametrize("scenario", ["visually_identical", "household"])
def test_camera_calibration_against_rendered_markers(scenario, vi_env, hh_env):
    env = vi_env if scenario == "visually_identical" else hh_env
    rng = np.random.default_rng(2)
    errors = []
    for i in range(6):
        pose = (rng.uniform(-0.05, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(-np.pi, np.pi))
        obs, info = env.reset(seed=i, options={"object_pose": pose, "ee_start": (-0.17, 0.25)})
        calib = env.camera_calibration()
        assert calib["width"] == calib["height"] == 64
        assert calib["marker_rgb"] == {"a": [255, 0, 255], "b": [0, 255, 255]}
        d = calib["marker_offset"]
        x, y, yaw = info["object_pose"]
        centroids = _marker_centroids(obs["image"])
        for name, sign in (("a", 1.0), ("b", -1.0)):
            true_xy = (x - sign * d * math.sin(yaw), y + sign * d * math.cos(yaw))
            assert centroids[name] is not None, f"marker {name} not found"
            errors.append(np.linalg.norm(_project(calib["homography"], true_xy) - centroids[name]))
        # no pixel outside the two markers passes the thresholds (no colour clash)
        mask = cat.marker_mask(obs["image"], "a") | cat.marker_mask(obs["image"], "b")
        assert mask.sum() <= 2 * 36
    assert max(errors) < 0.8, errors


def test_marker_colours_never_clash_with_objects(hh_env):
    """Every object fills the view once; no pixel of it may pass a marker threshold."""
    for oid in envs.HOUSEHOLD_CATALOG:
        objs = [oid] if cat.HOUSEHOLD_CATALOG[oid].target_ok else ["sponge", oid]
        obs, _ = hh_env.reset(seed=0, options={"objects": objs, "object_pose": (0.1, 0.1, 0.0)})
        mask_total = cat.marker_mask(obs["image"], "a") | cat.marker_mask(obs["image"], "b")
        # Only the target's two markers (at most ~36 pixels each under the workspace framing).
        assert mask_total.sum() <= 72, oid


def _render_in_child(queue):
    try:
        TactilePushEnv().reset(seed=0)
        queue.put("rendered")
    except RuntimeError as exc:
        queue.put(str(exc))


def test_forked_worker_gets_an_error_instead_of_a_hang(vi_env):
    import multiprocessing as mp

    vi_env.reset(seed=0)  # this process has rendered with EGL
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=_render_in_child, args=(queue,))
    proc.start()
    try:
        msg = queue.get(timeout=60)
    finally:
        proc.join(timeout=10)
        if proc.is_alive():
            proc.kill()
    assert "spawn" in msg and "forked" in msg
    with pytest.raises(ValueError, match="context"):
        envs.make_vector_env(2, context="fork")
    with pytest.raises(ValueError, match="num_envs"):
        envs.make_vector_env(0)


def test_household_model_and_data_persist_across_resets(hh_env):
    """One pooled model for every cluster: the same model/data objects, and a fresh env draws
    the same cluster identically."""
    hh_env.reset(seed=11)
    model, data = hh_env.model, hh_env.data
    obs, info = hh_env.reset(seed=12)
    assert hh_env.model is model and hh_env.data is data
    fresh = TactilePushEnv("household")
    obs2, info2 = fresh.reset(seed=12)
    assert info["objects"] == info2["objects"]
    assert fresh.model.nbody == 12 + 6  # world, 11 robot bodies, 6 object slots
    np.testing.assert_array_equal(obs["image"], obs2["image"])
    fresh.close()


def test_mp4_video_round_trip(tmp_path):
    pytest.importorskip("imageio_ffmpeg")  # the `video` extra (installed by `make test`)
    import imageio.v3 as iio

    frames = [np.full((64, 64, 3), 20 * i, np.uint8) for i in range(8)]
    path = write_video(frames, tmp_path / "ep.mp4", fps=10)
    back = iio.imread(path)
    assert back.shape == (8, 64, 64, 3)
    # lossy codec: flat grey frames come back within a few levels
    np.testing.assert_allclose(back.reshape(8, -1).mean(1), [20 * i for i in range(8)], atol=3)
    assert not list(tmp_path.glob(".*tmp*"))
