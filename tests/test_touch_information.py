"""touch_information.py: targets in the box's frame, the half-turn fold, held-out scoring
against the prior on data whose answer is known, the CLI end to end and its refusals."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from benchmarks import touch_information as ti
from benchmarks.stats import cluster_means


def test_contact_targets_are_the_fingertip_in_the_box_frame_folded_by_half_turns():
    obj = np.array([[0.10, 0.20, math.pi / 2], [0.10, 0.20, -math.pi / 2]])
    ee = np.array([[0.10, 0.26], [0.10, 0.26]])  # 6 cm along world +y
    t = ti.contact_targets(ee, obj)
    # Both fold to yaw -90 deg ([-90, 90)), whose box +x is world -y (half-turn symmetric).
    np.testing.assert_allclose(t[0, :2], [-0.06, 0.0], atol=1e-12)
    np.testing.assert_allclose(t[0], t[1], atol=1e-12)
    np.testing.assert_allclose(t[0, 2:4], [math.cos(math.pi), math.sin(math.pi)], atol=1e-12)
    np.testing.assert_allclose(t[0, 4:], [1.0, 0.0], atol=1e-12)  # 4 x -90 deg: a face square on


def test_errors_in_cm_and_deg_with_the_yaw_modulo_180_and_the_face_modulo_90():
    def pose(x, y, yaw_deg, patch=(0.0, 1.0, 0.0)):
        a, b = math.radians(2 * yaw_deg), math.radians(4 * yaw_deg)
        return np.array([[x, y, math.cos(a), math.sin(a), math.cos(b), math.sin(b), *patch]])

    e = ti.errors(pose(0.01, -0.02, 10.0, (0.2, 0.5, 0.3)), pose(0.0, 0.0, 0.0))
    np.testing.assert_allclose(e, [[1.0, 2.0, 10.0, 10.0, 0.0]], atol=1e-9)
    e = ti.errors(pose(0, 0, 89.0), pose(0, 0, -89.0))
    np.testing.assert_allclose(e[0, 2:4], [2.0, 2.0], atol=1e-9)
    # A quarter turn is a different yaw but the same face angle (another face, square on).
    e = ti.errors(pose(0, 0, 95.0), pose(0, 0, 0.0))
    np.testing.assert_allclose(e[0, 2:4], [85.0, 5.0], atol=1e-9)
    assert ti.errors(pose(0, 0, 0, (0.6, 0.3, 0.1)), pose(0, 0, 0))[0, 4] == 1.0


def test_the_patch_target_is_a_one_hot_with_a_column_for_none():
    obj, ee = np.zeros((2, 3)), np.array([[-0.062, 0.0], [-0.062, 0.0]])
    patch = np.array([[0.0, 1.0], [0.0, 0.0]])  # the second state: no patch
    t = ti.contact_targets(ee, obj, patch)
    np.testing.assert_array_equal(t[:, 6:], [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def synthetic(informative: bool, episodes: int = 20, per: int = 30, seed: int = 0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(episodes * per, 48))
    w = rng.normal(size=(48, 4)) * 0.01  # targets (pose 6, patch 3): 9 combinations of 4 directions
    y = (
        x @ (w @ rng.normal(size=(4, 9)))
        if informative
        else rng.normal(size=(episodes * per, 9)) * 0.01
    )
    return {"taxels": x}, y, np.repeat(np.arange(episodes), per)


def test_ridge_recovers_an_informative_reading_and_matches_the_prior_on_noise():
    cfg = ti.TouchInfoConfig(data=[], epochs=20)
    good = ti.score(*synthetic(True), cfg)
    assert good["rows"]["ridge"]["contact_x_cm"]["vs_prior"] < 0.1
    assert good["rows"]["prior"]["contact_x_cm"]["vs_prior"] == 1.0
    d = good["paired"]["ridge - prior"]["contact_x_cm"]
    assert d["ci"][1] < 0 and d["p"] < 0.01
    noise = ti.score(*synthetic(False), cfg)
    for t in ("contact_x_cm", "contact_y_cm"):
        assert 0.95 < noise["rows"]["ridge"][t]["vs_prior"] < 1.2
        lo, hi = noise["rows"]["ridge"][t]["ci"]
        assert lo <= noise["rows"]["ridge"][t]["mae"] <= hi
        assert noise["paired"]["ridge - prior"][t]["ci"][1] > 0  # never "better than the prior"


def test_the_paired_episode_bootstrap_against_a_known_difference():
    rng = np.random.default_rng(0)
    episode = np.repeat(np.arange(40), 10)
    a = rng.normal(size=400)
    r = ti.paired(a + 1.0, a, episode, rng)
    assert r["diff"] == pytest.approx(1.0) and r["ci"] == pytest.approx([1.0, 1.0])
    assert r["p"] == 0.0
    # Episode-level noise shared by the states of an episode widens the interval.
    shift = np.repeat(rng.normal(size=40), 10)
    wide = ti.interval(cluster_means(a + shift, episode, 2000, rng))
    narrow = ti.interval(cluster_means(a, episode, 2000, rng))
    assert wide[1] - wide[0] > narrow[1] - narrow[0]


def write_episode(path, rng, n=12, contact=True):
    obj = np.c_[rng.uniform(-0.05, 0.05, (n, 2)), rng.uniform(-1, 1, n)]
    ee = obj[:, :2] + np.array([-0.062, 0.0])
    tax = np.zeros((n, 4, 4, 3))
    if contact:
        tax[..., 0] = 0.1 + 0.05 * rng.random((n, 4, 4))
    np.savez(path, ee_xy=ee, obj_true=obj, taxels=tax, goal=rng.normal(size=3),
             belief_actp=np.c_[obj, rng.normal(size=(n, 5))].astype(np.float32),
             patch=np.repeat(np.eye(3)[[rng.integers(3)]], n, 0),
             success=np.array(False), seed=np.array(0))  # fmt: skip


def test_cli_end_to_end_and_its_refusals(tmp_path, capsys):
    rng = np.random.default_rng(1)
    for i in range(6):
        write_episode(tmp_path / f"episode-{i:05d}.npz", rng)
    out = tmp_path / "touch.json"
    argv = [str(tmp_path), "--folds", "3", "--epochs", "5", "--beliefs", "actp"]
    assert ti.main([*argv, "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert (r["contact_states"], r["episodes"], r["states"]) == (72, 6, 72)
    assert set(r["rows"]) == {*ti.REGRESSORS, "ridge:actp"}
    # This "belief" holds the box's pose, the taxels are noise: the belief's row must know it.
    assert (
        r["rows"]["ridge:actp"]["yaw_deg"]["vs_prior"]
        < 0.5
        < r["rows"]["ridge"]["yaw_deg"]["vs_prior"]
    )
    assert "| ridge:actp |" in capsys.readouterr().out
    assert ti.main([str(tmp_path), "--beliefs", "spots"]) == 2
    assert (
        "--beliefs spots: the data records no belief_spots (it has ['actp'])"
        in capsys.readouterr().err
    )
    assert ti.main([str(tmp_path), "--folds", "7"]) == 2
    assert "6 episodes with contact states; --folds 7" in capsys.readouterr().err
    assert ti.main([str(tmp_path), "--min-normal", "0"]) == 2
    assert "--min-normal must be > 0 N, got 0.0" in capsys.readouterr().err
    empty = tmp_path / "none"
    empty.mkdir()
    write_episode(empty / "episode-00000.npz", rng, contact=False)
    assert ti.main([str(empty)]) == 2
    assert "no state with a summed normal force >= 0.2 N" in capsys.readouterr().err


@pytest.mark.parametrize("flag", ["--folds", "--epochs"])
def test_counts_below_their_minimum_are_refused(tmp_path, capsys, flag):
    assert ti.main([str(tmp_path), flag, "0"]) == 2
    assert f"{flag} must be >=" in capsys.readouterr().err
