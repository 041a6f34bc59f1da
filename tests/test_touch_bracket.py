"""The touch bracket: the vision-only oracle that also feels. One carried object state per
friction-patch hypothesis, weighed by how well each one's simulated taxels match the felt ones
(``OraclePredictor(belief="touch", vision_only=True)``, arms ``oracle-vision-touch`` and
``oracle-primitive-touch``)."""

from __future__ import annotations

import numpy as np
import pytest

import benchmarks.common as common
import benchmarks.push_to_goal as ptg
from controller.predictors import TOUCH_HYPOTHESES, TOUCH_NOISE, OraclePredictor
from core.patches import FRICTION_PATCHES
from envs import physics
from envs.oracle import carry_step, object_states

START = dict(object_pose=(0.0, 0.0, 0.0), ee_start=(-0.075, 0.02))
PUSH = np.array([0.8, 0.0], np.float32)


def test_carry_step_reads_what_the_real_step_reads(vi_env):
    vi_env.reset(seed=0, options={**START, "friction_patch": "corner_fl"})
    for _ in range(8):  # into contact
        vi_env.step(PUSH)
    state = vi_env.get_sim_state()
    objects, taxels = carry_step(vi_env, state, PUSH, {"friction_patch": "corner_fl"})
    other, other_taxels = carry_step(vi_env, state, PUSH, {"friction_patch": "corner_br"})
    assert np.array_equal(vi_env.get_sim_state(), state)  # the env is unchanged
    obs, *_ = vi_env.step(PUSH)
    assert taxels.dtype == np.float32 and taxels.shape == (4, 4, 3)
    assert obs["tactile"][..., 0].sum() > 0.5  # in contact
    assert np.array_equal(taxels, obs["tactile"])  # the true patch: bit for bit
    assert np.array_equal(objects, object_states(vi_env))
    assert np.abs(other_taxels - taxels).max() > 1e-4  # another patch feels otherwise
    assert not np.array_equal(other, objects)


def _track(env, patch: str, noise: float, seed: int = 0, steps: int = 16, channels: str = "all"):
    """A straight push under after_contact occlusion with the touch bracket observing:
    per step (occluded, in contact, log-weights, carried pose error (m, rad) or None)."""
    obs, info = env.reset(seed=0, options={**START, "friction_patch": patch})
    pred = OraclePredictor("touch", vision_only=True, touch_noise=noise, seed=seed,
                           touch_channels=channels)  # fmt: skip
    pred.reset(env, obs, info)
    rows = []
    for _ in range(steps):
        obs, _, _, _, info = env.step(PUSH)
        pred.observe(obs, info)
        err = None
        if pred.objects is not None:
            b, true = physics.pose_from_qpos(pred.objects[0, :7]), info["object_pose"]
            err = (np.linalg.norm(b[:2] - true[:2]), abs(physics.wrap(b[2] - true[2])))
        contact = obs["tactile"][..., 0].sum() > 0.2
        rows.append((info["occluded"], contact, pred.log_weights.copy(), err, pred.posterior()))
    return pred, rows


def test_touch_names_the_patch_and_carries_its_state_exactly(occluded_env):
    pred, rows = _track(occluded_env, "corner_fl", TOUCH_NOISE)
    assert TOUCH_HYPOTHESES[0] == "none" and sorted(TOUCH_HYPOTHESES) == sorted(FRICTION_PATCHES)
    first = next(t for t, r in enumerate(rows) if r[1])
    assert 3 <= first < 12
    for _, contact, logw, _, post in rows[:first]:
        assert not contact and np.all(logw == logw[0])  # no touch, nothing told
        assert abs(post["none"] - 0.1) < 1e-12
    occluded = [r[0] for r in rows]
    assert occluded[first] and all(occluded[first:])  # hidden from the first contact on
    post = rows[-1][4]
    assert post["corner_fl"] > 0.99  # measured 1.0 from the first contact step on
    assert pred._belief == {"friction_patch": "corner_fl"}
    # The most probable hypothesis is the true patch, whose carry from the last seen state
    # reproduces the truth to the bit (deterministic simulator, the robot from proprioception).
    assert rows[-1][3] == (0.0, 0.0)


def test_with_noise_far_above_the_signal_touch_tells_little(occluded_env):
    _, rows = _track(occluded_env, "corner_fl", noise=50.0)
    assert max(rows[-1][4].values()) < 0.2  # the uniform prior is 0.1


def test_the_noise_is_seeded(occluded_env):
    a = _track(occluded_env, "corner_br", 0.5, seed=3, steps=12)[1]
    b = _track(occluded_env, "corner_br", 0.5, seed=3, steps=12)[1]
    c = _track(occluded_env, "corner_br", 0.5, seed=4, steps=12)[1]
    assert all(np.array_equal(x[2], y[2]) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[-1][2], c[-1][2])


def test_the_likelihood_reads_the_channels_it_is_given(occluded_env):
    every = _track(occluded_env, "corner_fl", 0.5, steps=14)[1]
    normal = _track(occluded_env, "corner_fl", 0.5, steps=14, channels="normal")[1]
    shear = _track(occluded_env, "corner_fl", 0.5, steps=14, channels="shear")[1]
    # the same noise draws: before contact every variant's weights are equal
    first = next(t for t, r in enumerate(every) if r[1])
    for rows in (normal, shear):
        assert all(np.all(r[2] == r[2][0]) for r in rows[:first])
    # the log-weights add up over the channels: all = normal + shear, value by value
    for a, n, s in zip(every, normal, shear, strict=True):
        assert np.allclose(a[2], n[2] + s[2], rtol=1e-12, atol=1e-9)
    assert not np.allclose(normal[-1][2], shear[-1][2])


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="needs vision_only=True"):
        OraclePredictor("touch")
    with pytest.raises(ValueError, match=r"touch_channels='pressure'; allowed: \('all', "):
        OraclePredictor("touch", vision_only=True, touch_channels="pressure")
    for bad in (0.0, -1.0, float("nan"), float("inf"), "0.1"):
        with pytest.raises(ValueError, match=r"touch_noise=.*allowed: a finite number > 0"):
            OraclePredictor("touch", vision_only=True, touch_noise=bad)
    assert OraclePredictor("touch", vision_only=True).name == "oracle-vision-touch"
    assert OraclePredictor("blind", vision_only=True).posterior() is None


def test_benchmark_arms_and_the_noise_option(capsys):
    cfg = ptg.parse_args(["--predictor", "oracle-primitive-touch", "oracle-vision-touch",
                          "--touch-noise", "0.5"])  # fmt: skip
    ctrls = [common.make_controller(p, cfg, seed=7) for p in cfg.predictor]
    preds = [c.predictor for c in ctrls]
    assert [(p.name, p.belief, p.vision_only, p.touch_noise, p.seed) for p in preds] == [
        ("oracle-vision-touch", "touch", True, 0.5, 7),
    ] * 2
    assert ctrls[0].name == "oracle-primitive-touch"
    assert cfg.run_config()["touch_noise"] == 0.5
    normal = ptg.parse_args(["--predictor", "oracle-vision-touch", "--touch-channels", "normal"])
    assert common.make_controller("oracle-vision-touch", normal, 0).predictor.touch_channels == (
        "normal"
    )
    assert normal.run_config()["touch_channels"] == "normal"
    assert "touch_channels" not in cfg.run_config()
    # the default leaves the episode cache keys as they were before the option
    assert "touch_noise" not in ptg.parse_args(["--predictor", "oracle"]).run_config()
    assert "oracle-primitive-touch" in common.FULL_PREDICTORS
    for argv, message in [
        (["--predictor", "oracle-vision-touch", "--touch-noise", "0"], "--touch-noise must be"),
        (["--scenario", "household", "--predictor", "oracle-vision-touch"], "information brackets"),
        (["--scenario", "household", "--predictor", "oracle-primitive-touch"], "push primitives"),
    ]:
        with pytest.raises(SystemExit):
            ptg.parse_args(argv)
        assert message in capsys.readouterr().err


def test_an_episode_record_says_what_touch_told():
    # 30 steps of the first tuning task of turn-long-occluded (corner_fl): contact after 13
    # steps, the patch named at once (the noise-free taxels tell it; measured p = 1.0).
    arms = ["oracle-primitive-touch", "oracle-primitive-vision"]
    cfg = common.BenchConfig(predictor=arms, suite=["turn-long-occluded"], seed=1, episodes=1,
                             max_steps=30)  # fmt: skip
    (job,) = common.make_tasks("visually_identical", "turn-long-occluded", cfg)
    recs = []
    for arm in cfg.predictor:
        job = {**job, "scenario": "visually_identical", "predictor": arm, "record": False}
        recs.append(ptg.run_job(job, dict(cfg.__dict__)))
    touch, vision = recs
    assert job["patch"] == "corner_fl" and touch["steps"] == 30
    first = touch["first_contact_step"]
    assert 5 <= first <= 25
    assert touch["touch_confident_step"] - first in (0, 1, 2)
    assert touch["touch_confident_patch"] == touch["touch_patch"] == "corner_fl"
    assert touch["touch_hypothesis"] == "corner_fl"  # one hypothesis per patch
    assert touch["touch_p_true"] > 0.99
    assert "touch_patch" not in vision  # the other brackets have no posterior
