"""Camera occlusion of TactilePush-v0 (``occlusion=``, envs.occlusion): visual only.

One seeded push per option (the regression push of seed 0: the fingertip driven straight at the
box, first contact in frame 17, i.e. tests/test_env_regression.py's step 16 counted from 0), run
twice for bit-exact determinism; the physics, taxels, proprioception and simulator state must
equal those of ``"none"`` step for step, and only the occluded frames' images differ.
"""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import envs  # noqa: F401 - registers the env ids
from core.pose import MarkerPoseEstimator
from envs import physics
from envs.occlusion import DROPOUT_STREAM, OCCLUDER_RGBA, OcclusionConfig
from envs.tactile_push import TactilePushEnv

SEED, STEPS, ACTION = 0, 24, np.array([0.80, 0.59], np.float32)
FIRST_CONTACT = 17  # frame (0: reset) of the first contact
OPTIONS = {
    "default": {},
    "none": {"occlusion": "none"},
    "after_contact_5": {"occlusion": "after_contact", "occlusion_steps": 5},
    "after_contact_end": {"occlusion": "after_contact"},
    "dropout": {"occlusion": "dropout", "occlusion_p": 0.25, "occlusion_burst": 3},
}
NON_IMAGE = ("tactile", "joint_pos", "ee_pose", "desired_goal")


def run(kwargs: dict, seed: int = SEED, steps: int = STEPS) -> dict:
    """Frames of the push (reset first): obs arrays, infos and simulator states."""
    env = TactilePushEnv("visually_identical", **kwargs)
    obs, info = env.reset(seed=seed)
    rec = {"obs": [obs], "info": [info], "state": [env.get_sim_state()]}
    for _ in range(steps):
        obs, _, term, trunc, info = env.step(ACTION)
        assert not (term or trunc)
        rec["obs"].append(obs)
        rec["info"].append(info)
        rec["state"].append(env.get_sim_state())
    rec["occluded"] = np.array([i["occluded"] for i in rec["info"]])
    rec["image"] = np.stack([o["image"] for o in rec["obs"]])
    rec["calibration"] = env.camera_calibration()
    env.close()
    return rec


@pytest.fixture(scope="module")
def runs() -> dict[str, dict]:
    return {name: run(kw) for name, kw in OPTIONS.items()}


def same(a: dict, b: dict, image: bool = True) -> None:
    """Bit-identical frames: observations (with or without images), infos, states."""
    for oa, ob in zip(a["obs"], b["obs"], strict=True):
        for k in (*NON_IMAGE, *(("image",) if image else ())):
            np.testing.assert_array_equal(oa[k], ob[k], err_msg=k)
    for ia, ib in zip(a["info"], b["info"], strict=True):
        assert ia.keys() == ib.keys()
        for k in ia:
            if k != "occluded":
                np.testing.assert_array_equal(ia[k], ib[k], err_msg=k)
    for sa, sb in zip(a["state"], b["state"], strict=True):
        np.testing.assert_array_equal(sa, sb)


@pytest.mark.parametrize("name", list(OPTIONS))
def test_check_env(name):
    env = TactilePushEnv("visually_identical", **OPTIONS[name])
    check_env(env, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("name", list(OPTIONS))
def test_same_seed_is_bit_identical(runs, name):
    again = run(OPTIONS[name])
    same(runs[name], again)
    np.testing.assert_array_equal(runs[name]["occluded"], again["occluded"])


def test_none_is_the_default_env(runs):
    same(runs["default"], runs["none"])
    assert not runs["none"]["occluded"].any()


@pytest.mark.parametrize("name", ["after_contact_5", "after_contact_end", "dropout"])
def test_only_the_occluded_images_differ_from_none(runs, name):
    got, ref = runs[name], runs["none"]
    same(got, ref, image=False)  # physics, taxels, proprioception, infos and states
    occ = got["occluded"]
    assert occ.any() and not occ.all()
    np.testing.assert_array_equal(got["image"][~occ], ref["image"][~occ])
    for t in np.flatnonzero(occ):
        diff = np.any(got["image"][t] != ref["image"][t], axis=-1)
        # The occluder: one flat neutral grey plate over a large part of the frame, the
        # markers' pixels included; the rest of the frame as without it.
        plate = got["image"][t][diff]
        assert diff.sum() >= 400, (t, diff.sum())
        assert len(np.unique(plate, axis=0)) == 1, np.unique(plate, axis=0)
        r, g, b = (int(v) for v in plate[0])
        assert r == g == b and 40 <= r <= 200, plate[0]  # grey, lit: not a black frame
        assert OCCLUDER_RGBA[0] == OCCLUDER_RGBA[1] == OCCLUDER_RGBA[2]


@pytest.mark.parametrize("name", ["after_contact_5", "after_contact_end", "dropout"])
def test_marker_confidence_is_low_on_occluded_frames(runs, name):
    got = runs[name]
    est = MarkerPoseEstimator(got["calibration"])
    conf = est(torch.as_tensor(got["image"]))["confidence"].numpy()
    occ = got["occluded"]
    assert conf[occ].max() < 0.05, conf[occ]
    assert conf[~occ].min() > 0.5, conf[~occ]  # the markers are in view of every other frame


def test_after_contact_starts_at_the_first_contact_and_lasts_occlusion_steps(runs):
    contact = np.array([i["contact"] for i in runs["none"]["info"]])
    assert int(np.argmax(contact)) == FIRST_CONTACT
    want = np.zeros(STEPS + 1, bool)
    want[FIRST_CONTACT : FIRST_CONTACT + 5] = True
    np.testing.assert_array_equal(runs["after_contact_5"]["occluded"], want)
    want[FIRST_CONTACT:] = True  # occlusion_steps=None: to the end of the episode
    np.testing.assert_array_equal(runs["after_contact_end"]["occluded"], want)


def dropout_schedule(seed: int, p: float, burst: int, frames: int):
    """The documented schedule, written out independently: one uniform draw per frame from
    default_rng([seed, DROPOUT_STREAM]); a frame that no earlier burst covers (eligible) starts
    one when its draw < p. Returns (occluded, started, eligible), each (frames,) bool."""
    u = np.random.default_rng([seed, DROPOUT_STREAM]).random(frames)
    occ, started, eligible = (np.zeros(frames, bool) for _ in range(3))
    left = 0
    for t in range(frames):
        left = max(left - 1, 0)
        eligible[t] = left == 0
        if eligible[t] and u[t] < p:
            left, started[t] = burst, True
        occ[t] = left > 0
    return occ, started, eligible


def test_dropout_follows_its_seeded_schedule_at_the_rate_occlusion_p(runs):
    kw = OPTIONS["dropout"]
    p, burst = kw["occlusion_p"], kw["occlusion_burst"]
    want, _, _ = dropout_schedule(SEED, p, burst, STEPS + 1)
    np.testing.assert_array_equal(runs["dropout"]["occluded"], want)
    # A longer seeded run over several episodes (idle fingertip: cheap steps).
    env = TactilePushEnv("visually_identical", **kw)
    starts = eligible = 0
    for seed in range(1, 6):
        _, info = env.reset(seed=seed)
        occ = [info["occluded"]]
        for _ in range(99):
            occ.append(env.step(np.zeros(2, np.float32))[4]["occluded"])
        want, started, free = dropout_schedule(seed, p, burst, 100)
        np.testing.assert_array_equal(occ, want)
        for t in np.flatnonzero(started):  # a burst hides occlusion_burst frames (or to the end)
            assert all(occ[t : t + burst]) and (t + burst >= 100 or not started[t + burst - 1])
        starts += int(started.sum())
        eligible += int(free.sum())
    env.close()
    # Each eligible frame starts a burst with probability p, independently (its own draw):
    # starts ~ Binomial(eligible, p), so |rate - p| <= 4 sigma, sigma = sqrt(p (1 - p) / n),
    # fails with probability < 1e-4 for a correct rate (about 270 eligible frames here: sigma
    # = 0.026, tolerance 0.11; p / 2 or a draw on every frame would fail). Seeded: deterministic.
    rate, sigma = starts / eligible, math.sqrt(p * (1 - p) / eligible)
    assert eligible >= 250, eligible
    assert abs(rate - p) <= 4 * sigma, (rate, p, sigma, eligible)


def test_dropout_draws_leave_the_env_stream_alone(runs):
    # same tasks and starts as "none" (checked frame by frame above), and the env's own
    # generator is where "none" leaves it after the same resets
    a = TactilePushEnv("visually_identical", **OPTIONS["dropout"])
    b = TactilePushEnv("visually_identical")
    for env in (a, b):
        env.reset(seed=3)
        env.reset()  # unseeded: continues both streams
    assert a.np_random.bit_generator.state == b.np_random.bit_generator.state


def test_goal_env_passes_the_occlusion_through():
    env = gym.make(
        "TactilePushGoal-v0", image_obs=True, occlusion="after_contact", occlusion_steps=3
    )
    inner = env.unwrapped.inner
    assert inner.occlusion == OcclusionConfig("after_contact", 3)
    env.reset(seed=0)
    assert env.unwrapped.raw_info["occluded"] is False
    env.close()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"occlusion": "behind"}, "occlusion must be one of ('none', 'after_contact', 'dropout')"),
        ({"occlusion": None}, "got None"),
        ({"occlusion_steps": 5}, "occlusion_steps applies to occlusion='after_contact' only"),
        (
            {"occlusion": "dropout", "occlusion_steps": 5},
            "occlusion_steps applies to occlusion='after_contact' only, got occlusion_steps=5 "
            "with occlusion='dropout'",
        ),
        ({"occlusion": "after_contact", "occlusion_p": 0.1}, "occlusion_p applies to "),
        ({"occlusion": "none", "occlusion_burst": 2}, "occlusion_burst applies to "),
        ({"occlusion": "after_contact", "occlusion_steps": 0}, "integer >= 1 or None"),
        ({"occlusion": "after_contact", "occlusion_steps": 2.5}, "got 2.5"),
        ({"occlusion": "after_contact", "occlusion_steps": True}, "got True"),
        ({"occlusion": "dropout", "occlusion_p": 0.0}, "occlusion_p must be a number in (0, 1]"),
        ({"occlusion": "dropout", "occlusion_p": 1.5}, "got 1.5"),
        ({"occlusion": "dropout", "occlusion_p": "often"}, "got 'often'"),
        ({"occlusion": "dropout", "occlusion_burst": 0}, "occlusion_burst must be an integer >= 1"),
    ],
)
def test_bad_options_are_refused_naming_the_value(kwargs, message):
    with pytest.raises(ValueError) as exc:
        OcclusionConfig.from_args(**kwargs)
    assert message in str(exc.value)
    assert "\n" not in str(exc.value)


def test_bad_options_fail_the_constructor():
    with pytest.raises(ValueError, match="occlusion must be one of"):
        TactilePushEnv(occlusion="sometimes")


def test_after_contact_waits_for_the_target_not_another_object():
    # household seed 5: the fingertip driven at the second object pushes it, never the target
    env = TactilePushEnv("household", occlusion="after_contact", occlusion_steps=3)
    obs, info = env.reset(seed=5)
    d = info["object_poses"][1][:2] - obs["ee_pose"][:2]
    action = (d / np.linalg.norm(d)).astype(np.float32)
    contact = []
    for _ in range(22):
        info = env.step(action)[4]
        contact.append(info["contact"])
        assert not info["occluded"]
        assert not physics.touches(env.model, env.data, env._pad_geoms, env._obj[env.target].body)
    assert sum(contact) >= 3  # the pad did push the other object
    env.close()
