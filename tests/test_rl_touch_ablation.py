"""The RL policies' touch ablation (issue 25): `rl:<name>+anaesthetised` / `DIR+anaesthetised`
runs the shipped policy with its 48 taxel inputs zeroed. The policy is handed zeros in exactly
the taxel slots and the intact policy's values everywhere else; on contact the shipped SAC and
TQC policies act differently without touch (they use it); the spec parses, pairs with the other
arms in push_to_goal, and bad suffixes are refused with the allowed one."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import benchmarks.common as bc
import benchmarks.push_to_goal as ptg
from benchmarks import arms
from controller.rl import PolicyController
from envs.tasks import sample_task

ROOT = Path(__file__).resolve().parents[1]
RL = ROOT / "checkpoints" / "rl"
# GoalObservation's `observation` (67,): fingertip pose (7), joint angles (7), taxels (48),
# object x, y, cos yaw, sin yaw, confidence (envs/goal_env.py).
TAXELS = slice(14, 62)


def _spy(ctrl: PolicyController) -> list[dict]:
    """Record every observation dict the controller's policy is asked to act on."""
    seen, act = [], ctrl.policy.act

    def spy(o: dict) -> np.ndarray:
        seen.append({k: np.array(v) for k, v in o.items()})
        return act(o)

    ctrl.policy.act = spy
    return seen


@pytest.mark.parametrize("name", ["sac", "tqc"])
def test_the_policy_gets_zeros_in_exactly_the_taxel_slots_and_acts_otherwise(name, vi_env):
    # Task "reach" #1: the shipped SAC and TQC policies touch the box at step 8 and push on.
    task = sample_task(vi_env, "reach", 1)
    obs, info = vi_env.reset(seed=task.seed, options=dict(task.options))
    intact = PolicyController(RL / name)
    numb = PolicyController(RL / name, anaesthetised=True)
    assert (intact.name, numb.name) == (f"rl:{name}", f"rl:{name}+anaesthetised")
    assert numb.anaesthetised and not intact.anaesthetised
    seen_intact, seen_numb = _spy(intact), _spy(numb)
    intact.reset(vi_env, obs, info)
    numb.reset(vi_env, obs, info)
    diffs, touched = [], []
    for _ in range(11):
        u_numb, _ = numb.act(obs, info)  # first: it must not zero the env's own reading
        u, _ = intact.act(obs, info)
        a, b = seen_intact[-1], seen_numb[-1]
        np.testing.assert_array_equal(b["observation"][TAXELS], 0.0)
        keep = np.ones(67, dtype=bool)
        keep[TAXELS] = False
        np.testing.assert_array_equal(b["observation"][keep], a["observation"][keep])
        for key in ("achieved_goal", "desired_goal"):
            np.testing.assert_array_equal(b[key], a[key])
        np.testing.assert_array_equal(a["observation"][TAXELS], obs["tactile"].reshape(48))
        touched.append(float(np.abs(obs["tactile"]).sum()))
        diffs.append(float(np.abs(u - u_numb).max()))
        obs, _, _, _, info = vi_env.step(u)
    touched, diffs = np.array(touched), np.array(diffs)
    assert touched[:7].max() == 0.0 and touched[7:].min() > 0.3  # contact from step 8
    np.testing.assert_array_equal(diffs[:7], 0.0)  # no contact: the very same actions
    # In contact the actions differ by 0.42-0.65 (sac) and 0.85-1.79 (tqc) of the [-1, 1] box.
    assert diffs[7:].min() > 0.3, diffs


def test_the_spec_parses_and_bad_suffixes_are_refused(tmp_path):
    spec = "rl:sac+anaesthetised"
    assert arms.check_predictor(spec) == spec and arms.label(spec) == spec
    assert arms.is_policy(spec) and not arms.plans(spec)
    assert arms.policy_arm(spec) == (RL / "sac", True)
    assert arms.policy_arm("rl:sac") == (RL / "sac", False)
    assert arms.policy_dir(spec) == RL / "sac"  # the files (and their hashes) are the policy's
    # A policy directory, also one with a "+" in its name.
    d = tmp_path / "a+b"
    shutil.copytree(RL / "smoke", d)
    assert arms.check_predictor(f"{d}+anaesthetised") == f"{d}+anaesthetised"
    assert arms.policy_arm(f"{d}+anaesthetised") == (d, True)
    assert arms.policy_arm(str(d)) == (d, False) and arms.check_predictor(str(d)) == str(d)
    assert arms.label(f"{d}+anaesthetised") == f"{tmp_path.name}/a+b+anaesthetised"
    allowed = r"; allowed: \+anaesthetised \(the arm with its taxels zeroed\)"
    for bad in ("rl:sac+notouch", f"{d}+notouch", "rl:sac+anaesthetised+x"):
        with pytest.raises(ValueError, match=rf"unknown suffix '\+(notouch|x)' after .*{allowed}"):
            arms.check_predictor(bad)
    with pytest.raises(ValueError, match=r"no policy.json .* in .*rl/nope .*rl:sac.*followed by"):
        arms.check_predictor("rl:nope+anaesthetised")
    # A prior policy runs as trained: the suffix is refused there, by name.
    with pytest.raises(ValueError, match=r"'rl:sac\+anaesthetised': \+anaesthetised is a "):
        arms.check_predictor(spec, policy_only=True)
    with pytest.raises(ValueError, match=r"\+anaesthetised is a --predictor arm"):
        bc.BenchConfig(prior="policy", prior_policy=spec)
    # The one suffix parser serves the world models and heads too.
    ckpt = tmp_path / "wm"
    ckpt.mkdir()
    (ckpt / "config.json").write_text("{}")
    assert arms.check_predictor(f"{ckpt}+anaesthetised") == f"{ckpt}+anaesthetised"
    with pytest.raises(ValueError, match=rf"unknown suffix '\+numb' after .*{allowed}"):
        arms.check_predictor(f"{ckpt}+numb")
    (ckpt / "model.safetensors").write_bytes(b"")
    assert arms.head_arm(f"head:{ckpt}+anaesthetised") == (ckpt, True, {})
    with pytest.raises(ValueError, match=rf"unknown suffix '\+numb' after .*{allowed}"):
        arms.check_predictor(f"head:{ckpt}+numb")


def test_the_benchmark_builds_the_arm_and_pairs_it_with_the_others(tmp_path, capsys):
    cfg = bc.BenchConfig(predictor=["rl:sac", "rl:sac+anaesthetised"])
    numb = bc.make_controller("rl:sac+anaesthetised", cfg, seed=0)
    intact = bc.make_controller("rl:sac", cfg, seed=0)
    assert isinstance(numb, PolicyController) and numb.anaesthetised
    assert numb.name == "rl:sac+anaesthetised" and not intact.anaesthetised
    out = tmp_path / "b.json"
    argv = ["--predictor", "rl:sac", "rl:sac+anaesthetised", "heuristic", "--suite", "turn",
            "--episodes", "1", "--seed", "1", "--max-steps", "25", "--workers", "1",
            "--json", str(out), "--cache-dir", str(tmp_path / "cache")]  # fmt: skip
    assert ptg.main(argv) == 0
    table = capsys.readouterr().out
    assert "\nrl:sac+anaesthetised " in table and "rl:sac vs rl:sac+anaesthetised" in table
    res = json.loads(out.read_text())
    by = {e["predictor"]: e for e in res["episodes"]}
    assert set(by) == {"rl:sac", "rl:sac+anaesthetised", "heuristic"}
    task = [(by[p]["episode"], by[p]["seed"], by[p]["goal"], by[p]["start"]) for p in by]
    assert task[0] == task[1] == task[2]  # the same paired episode
    assert set(next(iter(res["summary"].values()))) == set(by)
    # The same policy, touch taken away: the push goes otherwise (contact from step ~16).
    assert by["rl:sac"]["pos_err_m"] != by["rl:sac+anaesthetised"]["pos_err_m"]
