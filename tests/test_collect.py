"""Collection from TactilePush-v0: protocol geometry, splits, determinism, resume, CLI."""

from __future__ import annotations

import hashlib
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import envs
from envs.collect import (
    CollectSpec,
    PushProtocol,
    collect_split,
    corner_patches,
    episode_plan,
    main,
    plan_push,
)
from envs.occlusion import DROPOUT_STREAM, OcclusionConfig
from worldmodel.data import EpisodeReader, PushDataset

ROOT = Path(__file__).resolve().parents[1]
FAST = PushProtocol(frames=12)


def digests(d: Path) -> dict[str, str]:
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(d.iterdir())
        if p.suffix in (".h5", ".json")
    }


def episodes(d: Path) -> dict[str, dict]:
    out = {}
    for p in sorted(d.glob("*.h5")):
        with EpisodeReader(p) as r:
            for name in r.names:
                assert name not in out, f"duplicate episode {name}"
                out[name] = {**r.read(name), "attrs": r.episode_attrs(name)}
    return out


def test_push_geometry_hits_the_chosen_side():
    """The push line passes through the side at the sampled offset, from gap behind it."""
    from envs.catalog import BOX_SIZE

    p = PushProtocol()
    rng = np.random.default_rng(0)
    for _ in range(200):
        push = plan_push(rng, p, "box")
        x, y, yaw = push["object_pose"]
        start = np.array(push["ee_start"])
        d = np.array(push["action"]) / np.linalg.norm(push["action"])
        assert math.degrees(abs(math.atan2(d[1], d[0]))) <= p.dir_angle + 1e-9
        assert p.speed[0] - 1e-6 <= np.linalg.norm(push["action"]) <= p.speed[1] + 1e-6
        c, s = math.cos(yaw), math.sin(yaw)
        to_obj = np.array([[c, s], [-s, c]])  # world -> object frame
        half = np.array(BOX_SIZE[:2]) / 2
        a, b = to_obj @ (start - [x, y]), to_obj @ d
        # first entry of the ray into the box (slab method), independent of plan_push
        t_in = max(min((-half[k] - a[k]) / b[k], (half[k] - a[k]) / b[k]) for k in range(2))
        assert t_in == pytest.approx(push["gap"], abs=1e-9)
        hit = a + t_in * b
        axis = push["side"] % 2
        sign = 1 if push["side"] < 2 else -1
        assert hit[axis] == pytest.approx(sign * half[axis], abs=1e-9)
        assert abs(hit[1 - axis]) <= p.offset_frac * half[1 - axis] + 1e-9
        assert start[0] >= p.start_x_min - 1e-12


def test_split_pools_and_seeds():
    def plans(scenario, split, n=60):
        spec = CollectSpec(scenario, split, 0, FAST)
        return [episode_plan(spec, i, 0) for i in range(n)]

    train = plans("visually_identical", "train")
    assert {o["friction_patch"] for o, _, _ in train} == set(envs.SEEN_PATCHES)
    unseen = plans("visually_identical", "test_unseen")
    assert {o["friction_patch"] for o, _, _ in unseen} == set(envs.UNSEEN_PATCHES)
    assert train[0][2] != unseen[0][2] and train[0][2] != train[1][2]
    assert train[5] == plans("visually_identical", "train", 6)[5]  # pure function of i
    edge = plans("visually_identical", "edge_case", 8)
    corners = corner_patches()
    assert [o["friction_patch"] for o, _, _ in edge] == list(corners) * 2
    for r in (0, 4):  # one repeat: identical start, actions and env seed for every corner
        group = edge[r : r + 4]
        assert all(g[0]["object_pose"] == group[0][0]["object_pose"] for g in group)
        assert all(g[1]["action"] == group[0][1]["action"] for g in group)
        assert len({g[2] for g in group}) == 1
    assert edge[0][1]["action"] != edge[4][1]["action"]
    for split, pool in (
        ("train", envs.SEEN_OBJECTS),
        ("test_seen", envs.SEEN_OBJECTS),
        ("test_unseen", envs.UNSEEN_OBJECTS),
    ):
        objs = [o["objects"] for o, _, _ in plans("household", split)]
        assert all(set(c) <= set(pool) and 3 <= len(c) <= 6 for c in objs)
        assert all(envs.HOUSEHOLD_CATALOG[c[0]].target_ok for c in objs)
    with pytest.raises(
        ValueError,
        match=r"unknown split 'edge_case' for scenario 'household'; "
        r"allowed: \('train', 'test_seen', 'test_unseen'\)",
    ):
        CollectSpec("household", "edge_case", 0, FAST)


def test_workers_give_identical_bytes_and_loadable_data(tmp_path):
    s1 = collect_split(
        "visually_identical",
        "train",
        4,
        tmp_path / "w1",
        workers=1,
        protocol=FAST,
        shard_size=1,
        progress=False,
    )
    collect_split(
        "visually_identical",
        "train",
        4,
        tmp_path / "w2",
        workers=2,
        protocol=FAST,
        shard_size=1,
        progress=False,
    )
    d1 = tmp_path / "w1" / "visually_identical" / "train"
    d2 = tmp_path / "w2" / "visually_identical" / "train"
    assert s1.collected == 4 and digests(d1) == digests(d2)
    eps = episodes(d1)
    assert sorted(eps) == [f"{i:06d}" for i in range(4)]
    e = eps["000002"]
    assert e["image"].shape == (12, 64, 64, 3) and e["tactile"].shape == (12, 4, 4, 3)
    assert e["object_pose"].shape == (12, 1, 3) and e["contact"].dtype == np.bool_
    assert np.all(e["action"][-1] == 0) and np.all(e["action"][:-1] == e["action"][0])
    assert e["attrs"]["friction_patch"] in envs.SEEN_PATCHES
    np.testing.assert_allclose(e["ee_pose"][0, :2], e["attrs"]["push"]["ee_start"], atol=2e-3)
    np.testing.assert_allclose(e["object_pose"][0, 0], e["attrs"]["push"]["object_pose"], atol=1e-6)
    # the fingertip moves along the commanded direction at the commanded speed
    v = (e["ee_pose"][-1, :2] - e["ee_pose"][2, :2]) / (9 * envs.CONTROL_DT)
    np.testing.assert_allclose(v, 0.05 * e["action"][0], atol=0.01)
    with EpisodeReader(d1 / "train-00000.h5") as r:
        assert r.attrs["env_config"]["kwargs"] == {
            "scenario": "visually_identical",
            "object_set": "seen",
        }
        assert r.attrs["collection"]["protocol"]["frames"] == 12
    ds = PushDataset(d1, context=2, horizon=5, val_fraction=0.25)
    assert len(ds) == 3 * (12 - 7 + 1) and ds[0]["image"].shape == (7, 3, 64, 64)


def test_edge_case_same_start_different_outcomes(tmp_path):
    collect_split(
        "visually_identical", "edge_case", 4, tmp_path, protocol=PushProtocol(), progress=False
    )
    eps = episodes(tmp_path / "visually_identical" / "edge_case")
    first = eps["000000"]
    assert len(first["image"]) == 40  # full 4 s
    for e in eps.values():
        np.testing.assert_array_equal(e["image"][0], first["image"][0])
        np.testing.assert_array_equal(e["action"], first["action"])
        np.testing.assert_array_equal(e["ee_pose"][0], first["ee_pose"][0])
    assert sorted(e["attrs"]["friction_patch"] for e in eps.values()) == sorted(corner_patches())
    final_yaws = [e["object_pose"][-1, 0, 2] for e in eps.values()]
    assert np.ptp(final_yaws) > math.radians(5)  # the hidden patch changes the outcome


def test_sigkill_midway_then_resume_equals_uninterrupted(tmp_path):
    args = [
        "--scenario",
        "visually_identical",
        "--split",
        "train",
        "--episodes",
        "6",
        "--shard-size",
        "1",
        "--frames",
        "12",
        "--no-progress",
    ]
    ref = tmp_path / "ref"
    assert main([*args, "--out", str(ref), "--workers", "1"]) == 0
    out = tmp_path / "out"
    split_dir = out / "visually_identical" / "train"
    proc = subprocess.Popen(
        [sys.executable, "-m", "envs.collect", *args, "--out", str(out), "--workers", "2"],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    deadline = time.time() + 60
    while time.time() < deadline and len(list(split_dir.glob("train-*.h5"))) < 2:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    n_done = len(list(split_dir.glob("train-*.h5")))
    assert 2 <= n_done < 6, "the kill must land midway"
    time.sleep(0.3)
    assert main([*args, "--out", str(out), "--workers", "2"]) == 0
    ref_dir = ref / "visually_identical" / "train"
    assert digests(split_dir) == digests(ref_dir)
    assert sorted(episodes(split_dir)) == [f"{i:06d}" for i in range(6)]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["--scenario", "kitchen"],
            "invalid choice: 'kitchen' (choose from 'visually_identical', 'household')",
        ),
        (
            ["--scenario", "household", "--split", "edge_case"],
            "not a split of scenario 'household'; allowed: train, test_seen, test_unseen, all",
        ),
        (["--preset", "huge"], "invalid choice: 'huge' (choose from 'paper', 'small', 'control')"),
        (["--episodes", "0", "--split", "train"], "--episodes: must be a positive integer, got 0"),
        (["--workers", "-2"], "--workers: must be a positive integer, got -2"),
        (["--episodes", "5"], "--episodes needs a single --split"),
        (["--speed", "0.5", "2"], "speed is a fraction of max_speed in (0, 1]"),
        (["--gap", "0.01"], "--gap: expected 2 arguments"),
        (["--repeats", "2", "--split", "train"], "--repeats applies to --split edge_case only"),
        (["--frames", "x"], "--frames: invalid int value: 'x'"),
        (
            ["--protocol", "zigzag"],
            "invalid choice: 'zigzag' (choose from 'straight', 'varied', 'exploratory', "
            "'mirrored', 'mixed', 'mixed_exploratory')",
        ),
        (
            ["--scenario", "household", "--protocol", "mirrored"],
            "--protocol mirrored pairs hidden patches: scenario visually_identical only",
        ),
        (
            ["--scenario", "household", "--preset", "control"],
            "--preset control has no sizes for scenario 'household'",
        ),
        (
            ["--occlusion-steps", "10"],
            "occlusion_steps applies to occlusion='after_contact' only, got occlusion_steps=10 "
            "with occlusion='none' (--occlusion, --occlusion-steps",
        ),
        (
            ["--occlusion", "dropout", "--occlusion-p", "2"],
            "occlusion_p must be a number in (0, 1]",
        ),
        (
            ["--occlusion", "behind"],
            "invalid choice: 'behind' (choose from 'none', 'after_contact'",
        ),
    ],
)
def test_argument_errors_list_allowed_values(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert message in err and err.startswith("python -m envs.collect: error: ")
    assert err.count("\n") == 1  # one line, no usage dump, no traceback


def test_every_flag_has_help_and_default(capsys):
    from envs.collect import CollectConfig

    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    import dataclasses

    for f in dataclasses.fields(CollectConfig):
        assert f.metadata["help"], f.name
        assert (f.metadata["flag"] or "--" + f.name.replace("_", "-")) in text
    assert "(default: 0.01 0.03)" in text and "--no-progress" in text


def test_out_that_is_a_file_is_refused_before_any_work(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(SystemExit) as e:
        main(["--split", "train", "--episodes", "1", "--out", str(blocker)])
    assert e.value.code == 2
    assert f"--out {blocker}: exists and is not a directory" in capsys.readouterr().err


def test_ctrl_c_prints_one_line_and_exits_130(tmp_path, capsys, monkeypatch):
    import envs.collection.cli as collect_mod  # where collect() looks up collect_split

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(collect_mod, "collect_split", interrupted)
    rc = main(["--split", "train", "--episodes", "1", "--out", str(tmp_path)])
    assert rc == 130
    err = capsys.readouterr().err.strip()
    assert err == "python -m envs.collect: interrupted, rerun the same command to resume"


def test_edge_case_count_and_resume_mismatch(tmp_path, capsys):
    assert main(["--split", "edge_case", "--episodes", "6", "--out", str(tmp_path)]) == 2
    assert "multiple of 4" in capsys.readouterr().err
    base = ["--split", "train", "--frames", "12", "--out", str(tmp_path), "--no-progress"]
    assert main([*base, "--episodes", "1"]) == 0
    assert main([*base, "--episodes", "2"]) == 2
    assert "holds a different collection (episodes: on disk 1, now 2)" in capsys.readouterr().err


def test_household_cluster_trials(tmp_path, capsys):
    collect_split("household", "test_unseen", 2, tmp_path, protocol=FAST, progress=False)
    split_dir = tmp_path / "household" / "test_unseen"
    for e in episodes(split_dir).values():
        objs = e["attrs"]["objects"]
        assert set(objs) <= set(envs.UNSEEN_OBJECTS) and e["attrs"]["target"] == objs[0]
        assert e["object_pose"].shape == (12, len(objs), 3)
        assert e["attrs"]["friction_patch"] == ""
        np.testing.assert_allclose(
            e["object_pose"][0, 0], e["attrs"]["push"]["object_pose"], atol=1e-6
        )
    with EpisodeReader(split_dir / "test_unseen-00000.h5") as r:
        assert r.attrs["env_config"]["kwargs"]["object_set"] == "unseen"
    assert main(["inspect", str(split_dir), "--png", str(tmp_path / "s.png")]) == 0
    assert "household/test_unseen 2" in capsys.readouterr().out


# --- push protocols for control (issue 10) -------------------------------------------


def test_default_protocol_is_straight_and_mixed_blocks_pair_up():
    from envs.collect import MIRROR_PAIRS, CollectConfig, trial_kind

    straight = CollectSpec("visually_identical", "train", 0, FAST)
    assert [trial_kind(straight, i) for i in range(4)] == [("straight", -1)] * 4
    assert CollectConfig().kind == "straight" and CollectConfig(preset="control").kind == "mixed"
    mixed = CollectSpec("visually_identical", "train", 0, FAST, "mixed")
    kinds = [trial_kind(mixed, i) for i in range(200)]
    assert kinds[0::2] == [(k, g) for k, g in kinds[1::2]]  # blocks of two share a protocol
    from envs.collect import MIXES

    # the control preset's mix is the one of the shipped checkpoints' data
    assert MIXES["mixed"] == {"straight": 0.3, "varied": 0.3, "mirrored": 0.4}
    for name, weights in MIXES.items():
        spec = CollectSpec("visually_identical", "train", 0, FAST, name)
        drawn = [trial_kind(spec, i) for i in range(200)]
        counts = {k: sum(1 for kk, _ in drawn if kk == k) for k in weights}
        assert sum(counts.values()) == 200
        assert all(abs(counts[k] - 200 * w) <= 30 for k, w in weights.items()), (name, counts)
    for i, (k, g) in enumerate(kinds):
        assert g == (i // 2 if k == "mirrored" else -1)
    # mirrored members: same start, same actions, same env seed, the two patches of one pair
    for spec_split, pool in (("train", "seen"), ("test_unseen", "unseen")):
        spec = CollectSpec("visually_identical", spec_split, 0, FAST, "mirrored")
        for g in range(6):
            (o0, p0, s0), (o1, p1, s1) = (episode_plan(spec, 2 * g + m, 0) for m in (0, 1))
            assert o0["object_pose"] == o1["object_pose"] and o0["ee_start"] == o1["ee_start"]
            np.testing.assert_array_equal(p0["_actions"], p1["_actions"])
            assert s0 == s1
            assert (o0["friction_patch"], o1["friction_patch"]) in MIRROR_PAIRS[pool]
    with pytest.raises(ValueError, match=r"protocol 'mixed' pairs hidden patches.*'household'"):
        CollectSpec("household", "train", 0, FAST, "mixed")
    with pytest.raises(ValueError, match=r"protocol 'wiggle' is unknown; allowed: \('straight'"):
        CollectSpec("visually_identical", "train", 0, FAST, "wiggle")


def test_varied_actions_have_lateral_speed_changes_and_breaks():
    from envs.collect import VariedProtocol, varied_actions

    cfg = VariedProtocol()
    rng = np.random.default_rng(0)
    breaks = lateral = speed_changes = 0
    for _ in range(100):
        push = plan_push(rng, PushProtocol(), "box")
        acts, segs = varied_actions(rng, push, 39, cfg)
        assert acts.shape == (39, 2) and acts.dtype == np.float32 and np.abs(acts).max() <= 1
        assert sum(k for _, k, _, _ in segs) >= 39
        np.testing.assert_allclose(acts[0], push["action"], atol=4 * cfg.jitter)
        d = np.asarray(push["action"]) / np.linalg.norm(push["action"])
        along = acts @ d
        breaks += bool((along < -0.2).any())  # moving back: the contact breaks
        lateral += bool((np.abs(acts @ [-d[1], d[0]]) > 0.15).any())
        speeds = [sp for kind, _, sp, _ in segs if kind == "push"]
        speed_changes += bool(np.ptp(speeds) > 0.2)
    assert breaks >= 60 and lateral >= 80 and speed_changes >= 80, (breaks, lateral, speed_changes)
    with pytest.raises(ValueError, match=r"break_prob must be in \[0, 1\], got 2"):
        VariedProtocol(break_prob=2)


def test_exploratory_actions_change_every_step_around_a_varied_push():
    from envs.collect import VariedProtocol, exploratory_actions, varied_actions

    cfg = VariedProtocol()
    stds, jumps, varied_jumps = [], [], []
    for seed in range(50):
        push = plan_push(np.random.default_rng(seed), PushProtocol(), "box")
        acts, segs, std = exploratory_actions(np.random.default_rng(seed), push, 39, cfg)
        assert acts.shape == (39, 2) and acts.dtype == np.float32 and np.abs(acts).max() <= 1
        assert cfg.explore_noise[0] <= std <= cfg.explore_noise[1]
        # the same draws as the varied push, then the noise: same segments
        base, base_segs = varied_actions(np.random.default_rng(seed), push, 39, cfg)
        assert segs == base_segs
        stds.append(std)
        jumps.append(np.linalg.norm(np.diff(acts, axis=0), axis=1).mean())
        varied_jumps.append(np.linalg.norm(np.diff(base, axis=0), axis=1).mean())
    # white noise of std s: E|a_t+1 - a_t| ~ s * sqrt(2) * sqrt(pi / 2) per 2-d step (less clipped)
    assert np.mean(jumps) > 3 * np.mean(varied_jumps)
    assert np.mean(jumps) == pytest.approx(np.mean(stds) * np.sqrt(np.pi), rel=0.3)
    with pytest.raises(ValueError, match=r"explore_noise must satisfy 0 <= low <= high <= 1"):
        VariedProtocol(explore_noise=(0.5, 0.2))


def test_mirrored_and_varied_trials_on_disk(tmp_path):
    """Mirrored pairs: identical first frame and actions, different patch; only the taxels and
    the outcome differ. Varied trials record their action sequence and break contact."""
    proto = PushProtocol(frames=30)
    collect_split(
        "visually_identical",
        "test_unseen",
        4,
        tmp_path,
        protocol=proto,
        progress=False,
        kind="mirrored",
        shard_size=2,
    )
    eps = episodes(tmp_path / "visually_identical" / "test_unseen")
    for g in range(2):
        a, b = eps[f"{2 * g:06d}"], eps[f"{2 * g + 1:06d}"]
        assert a["attrs"]["group"] == b["attrs"]["group"] == g
        assert a["attrs"]["protocol"] == "mirrored"
        assert a["attrs"]["friction_patch"] != b["attrs"]["friction_patch"]
        np.testing.assert_array_equal(a["image"][0], b["image"][0])
        np.testing.assert_array_equal(a["action"], b["action"])
    with EpisodeReader(
        tmp_path / "visually_identical" / "test_unseen" / "test_unseen-00000.h5"
    ) as r:
        assert r.attrs["collection"]["push_kind"] == "mirrored"
    collect_split(
        "visually_identical", "train", 3, tmp_path, protocol=proto, progress=False, kind="varied"
    )
    eps = episodes(tmp_path / "visually_identical" / "train")
    assert all(
        e["attrs"]["protocol"] == "varied" and e["attrs"]["group"] == -1 for e in eps.values()
    )
    assert all(np.ptp(e["action"][:-1], axis=0).max() > 0.2 for e in eps.values())
    assert all(e["attrs"]["push"]["segments"][0][0] == "push" for e in eps.values())
    with EpisodeReader(tmp_path / "visually_identical" / "train" / "train-00000.h5") as r:
        assert "explore_noise" not in r.attrs["collection"]["varied"]  # varied keeps old attrs
    collect_split(
        "visually_identical", "test_seen", 2, tmp_path, protocol=proto, progress=False,
        kind="exploratory",
    )  # fmt: skip
    eps = episodes(tmp_path / "visually_identical" / "test_seen")
    assert all(e["attrs"]["protocol"] == "exploratory" for e in eps.values())
    assert all(0.2 <= e["attrs"]["push"]["noise"] <= 0.5 for e in eps.values())
    # noisy actions, executed as recorded
    assert all(np.abs(np.diff(e["action"][:-1], axis=0)).mean() > 0.1 for e in eps.values())


def test_mixed_workers_identical_bytes(tmp_path):
    kw = dict(protocol=FAST, progress=False, kind="mixed", shard_size=2)
    collect_split("visually_identical", "train", 6, tmp_path / "w1", workers=1, **kw)
    collect_split("visually_identical", "train", 6, tmp_path / "w2", workers=2, **kw)
    d1 = tmp_path / "w1" / "visually_identical" / "train"
    assert digests(d1) == digests(tmp_path / "w2" / "visually_identical" / "train")
    # a rerun with another protocol is refused (the collection attributes differ)
    with pytest.raises(ValueError, match="holds a different collection"):
        collect_split("visually_identical", "train", 6, tmp_path / "w1", **{**kw, "kind": "varied"})


# --- camera occlusion (issue 25) ------------------------------------------------------


def test_after_contact_collection_masks_the_frames_info_said(tmp_path):
    """Two trials with --occlusion after_contact --occlusion-steps 10: the stored mask is the
    one a fresh env reports replaying the trial (same seed, options and actions), it starts at
    the first contact and lasts 10 frames, and the stored images are the replay's."""
    occ = ["--occlusion", "after_contact", "--occlusion-steps", "10"]
    base = ["--split", "train", "--episodes", "2", "--frames", "24", "--no-progress"]
    assert main([*base, *occ, "--out", str(tmp_path)]) == 0
    d = tmp_path / "visually_identical" / "train"
    spec = CollectSpec(
        "visually_identical",
        "train",
        0,
        PushProtocol(frames=24),
        occlusion=OcclusionConfig.from_args("after_contact", 10),
    )
    with EpisodeReader(d / "train-00000.h5") as r:
        kwargs = r.attrs["env_config"]["kwargs"]
    assert kwargs == {
        "scenario": "visually_identical",
        "object_set": "seen",
        "occlusion": "after_contact",
        "occlusion_steps": 10,
    }
    env = gym.make(envs.ENV_ID, **kwargs).unwrapped
    for name, e in episodes(d).items():
        assert e["occluded"].dtype == np.bool_ and e["occluded"].shape == (24,)
        first = int(np.argmax(e["contact"]))
        assert e["contact"].any() and first + 10 <= 24
        want = np.zeros(24, bool)
        want[first : first + 10] = True
        np.testing.assert_array_equal(e["occluded"], want)
        options, _, seed = episode_plan(spec, int(name), e["attrs"]["attempt"])
        obs, info = env.reset(seed=seed, options=options)
        said, images = [info["occluded"]], [obs["image"]]
        for a in e["action"][:-1]:
            obs, _, _, _, info = env.step(a)
            said.append(info["occluded"])
            images.append(obs["image"])
        np.testing.assert_array_equal(e["occluded"], said)
        np.testing.assert_array_equal(e["image"], np.stack(images))
    env.close()
    ds = PushDataset(
        d, context=2, horizon=22, split="all", normalizer=PushDataset(d, 2, 22).normalizer
    )
    for i in range(len(ds)):
        t = ds.trials[ds.locate(i)[0]].name
        np.testing.assert_array_equal(ds[i]["occluded"].numpy(), episodes(d)[t]["occluded"])


def dropout_schedule(seed: int, frames: int, p: float, burst: int) -> np.ndarray:
    """The dropout mask of an env reset with ``seed``, rebuilt from the rule of
    ``envs.occlusion`` (one draw per frame from the seed's own stream; a frame no burst covers
    starts one of ``burst`` frames when its draw is below p) without the env."""
    rng = np.random.default_rng([seed, DROPOUT_STREAM])
    left, mask = 0, np.zeros(frames, bool)
    for t in range(frames):
        left = max(left - 1, 0)
        u = rng.random()
        if left == 0 and u < p:
            left = burst
        mask[t] = left > 0
    return mask


def test_dropout_collection_masks_the_seeded_bursts(tmp_path):
    """Two trials with --occlusion dropout --occlusion-p 0.2 --occlusion-burst 3: each stored
    mask is the burst schedule of its env seed, frame for frame (so the counts match too)."""
    occ = ["--occlusion", "dropout", "--occlusion-p", "0.2", "--occlusion-burst", "3"]
    base = ["--split", "train", "--episodes", "2", "--frames", "24", "--no-progress"]
    assert main([*base, *occ, "--out", str(tmp_path)]) == 0
    d = tmp_path / "visually_identical" / "train"
    with EpisodeReader(d / "train-00000.h5") as r:
        kwargs = r.attrs["env_config"]["kwargs"]
    assert kwargs == {
        "scenario": "visually_identical",
        "object_set": "seen",
        "occlusion": "dropout",
        "occlusion_p": 0.2,
        "occlusion_burst": 3,
    }
    eps = episodes(d)
    assert len(eps) == 2
    for e in eps.values():
        want = dropout_schedule(int(e["attrs"]["seed"]), 24, 0.2, 3)
        assert e["occluded"].dtype == np.bool_ and e["occluded"].shape == (24,)
        assert 0 < int(want.sum()) < 24  # some frames hidden, some seen
        assert int(e["occluded"].sum()) == int(want.sum())
        np.testing.assert_array_equal(e["occluded"], want)


def test_occluded_copy_is_the_clean_collection_but_for_images_and_loads_beside_it(tmp_path):
    """The same command with and without --occlusion after_contact: every array but the images
    is identical, the images differ on the occluded frames only, and both collections load
    into one PushDataset with the copies of a push on one side of the split."""
    base = ["--split", "train", "--episodes", "2", "--frames", "16", "--no-progress"]
    occ = ["--occlusion", "after_contact", "--occlusion-steps", "4"]
    assert main([*base, "--out", str(tmp_path / "clean")]) == 0
    assert main([*base, *occ, "--out", str(tmp_path / "occ")]) == 0
    dirs = [tmp_path / root / "visually_identical" / "train" for root in ("clean", "occ")]
    clean, hidden = episodes(dirs[0]), episodes(dirs[1])
    assert sorted(clean) == sorted(hidden) == ["000000", "000001"]
    for name, e in clean.items():
        h = hidden[name]
        assert "occluded" not in e and int(h["occluded"].sum()) == 4
        assert sorted(set(h) - {"occluded"}) == sorted(e)
        assert h["attrs"] == e["attrs"]  # the same push, seed, patch and contact frames
        for k in e:
            if k not in ("image", "attrs"):
                np.testing.assert_array_equal(h[k], e[k], err_msg=k)
        differs = (h["image"] != e["image"]).reshape(16, -1).any(-1)
        np.testing.assert_array_equal(differs, h["occluded"])
    kw = dict(context=2, horizon=3, val_fraction=0.5)
    val = PushDataset(dirs, split="val", **kw).trial_keys
    suffix = "@occlusion=after_contact,occlusion_steps=4"
    assert len(val) == 2 and {k.removesuffix(suffix) for k in val} == set(
        PushDataset(dirs[0], split="val", **kw).trial_keys
    )


def test_resume_refuses_other_occlusion_settings(tmp_path, capsys):
    base = ["--split", "train", "--episodes", "1", "--frames", "12", "--no-progress"]
    base += ["--out", str(tmp_path)]
    occ = ["--occlusion", "after_contact", "--occlusion-steps", "10"]
    assert main([*base, *occ]) == 0
    capsys.readouterr()
    others = (
        ["--occlusion", "after_contact", "--occlusion-steps", "5"],
        ["--occlusion", "dropout"],
    )
    for other in (*others, []):
        assert main([*base, *other]) == 2
        err = capsys.readouterr().err
        assert "holds a different collection (env_config: on disk" in err
        assert "'occlusion_steps': 10" in err
    assert main([*base, *occ]) == 0  # the same settings resume (nothing left to collect)
    assert "       1      1      0" in capsys.readouterr().out
