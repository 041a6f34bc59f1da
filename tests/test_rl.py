"""RL baselines: SAC+HER, TQC+HER and PPO train briefly through train_rl; the exported actor
(safetensors + JSON, no SB3 at load) reproduces SB3's deterministic predict; the shipped smoke
policy loads and acts deterministically; refusals; MPCPolicy through SB3's evaluate_policy;
policies in the push-to-goal benchmark on the paired episodes; the policy-seeded MPC prior.
Tests that train or use SB3 skip without the rl extra; loading and running policies do not."""

import json
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import benchmarks.push_to_goal as ptg
import envs
from benchmarks import train_rl
from controller import (
    CEMConfig,
    HeuristicController,
    MPCConfig,
    MPCController,
    run_episode,
)
from controller.predictors import OraclePredictor
from controller.rl import (
    MPCPolicy,
    PolicyController,
    PolicyError,
    load_policy,
)
from envs.tasks import SUITES, SuiteConfig, register_suite

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "checkpoints" / "rl" / "smoke"
SHORT = "_test_rl_short"
if SHORT not in SUITES:
    register_suite(SuiteConfig(name=SHORT, budget=6, description="test: 6-step budget"))


def _quick(algo: str, out: Path, **kw) -> train_rl.TrainRLConfig:
    base = dict(
        out=out, algo=algo, suite=SHORT, steps=200, eval_every=100, eval_episodes=2,
        learning_starts=50, net=[32, 32], batch_size=32, task_pool=8, n_steps=32,
    )  # fmt: skip
    return train_rl.TrainRLConfig(**(base | kw))


def _sample_obs(env, n=5, seed=0):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    rng = np.random.default_rng(seed)
    for _ in range(n - 1):
        obs, *_ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        out.append(obs)
    return out


@pytest.fixture(scope="module")
def goal_env():
    env = gym.make(envs.GOAL_ENV_ID, suite=SHORT, task_pool=4)
    yield env
    env.close()


@pytest.mark.parametrize("algo", ["sac", "tqc"])
def test_her_training_exports_an_actor_equal_to_sb3(algo, tmp_path, goal_env):
    pytest.importorskip("stable_baselines3")  # the rl extra; loading needs no SB3
    if algo == "tqc":
        pytest.importorskip("sb3_contrib")
    cfg = _quick(algo, tmp_path / algo)
    model, _ = train_rl.build_model(cfg)
    assert type(model.replay_buffer).__name__ == "HerReplayBuffer"
    assert model.replay_buffer.n_sampled_goal == 4 and model.gamma == 0.95
    model.learn(total_timesteps=cfg.steps)
    assert model.num_timesteps == 200
    from controller.rl import export_policy

    export_policy(model, cfg.out, algo, cfg.env_kwargs(), {"smoke": True})
    pol = load_policy(cfg.out)
    assert pol.config["squash"] and pol.config["hidden"] == [32, 32]
    for obs in _sample_obs(goal_env):
        ref, _ = model.predict(obs, deterministic=True)
        mine, _ = pol.predict(obs)
        np.testing.assert_allclose(mine, ref, atol=1e-5)
    batch = {k: np.stack([o[k] for o in _sample_obs(goal_env, 3)]) for k in obs}
    a, state = pol.predict(batch, state="s")
    assert a.shape == (3, 2) and state == "s"


def test_train_rl_cli_writes_curve_and_policy(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "sac"
    argv = ["--algo", "sac", "--suite", SHORT, "--steps", "200", "--eval-every", "100",
            "--eval-episodes", "2", "--learning-starts", "50", "--net", "32", "32",
            "--batch-size", "32", "--task-pool", "8", "--smoke", "--out", str(out)]  # fmt: skip
    assert train_rl.main(argv) == 0
    rows = (out / "curve.csv").read_text().splitlines()
    assert rows[0].startswith("steps,wall_s,episodes,success_rate,success_lo,success_hi")
    assert [int(r.split(",")[0]) for r in rows[1:]] == [100, 200]
    assert (out / "curve.png").stat().st_size > 1000
    cfg = json.loads((out / "policy.json").read_text())
    prov = cfg["provenance"]
    assert prov["smoke"] is True and prov["eval_episodes"] == 2 and prov["steps"] in (100, 200)
    assert prov["config"]["algo"] == "sac" and "--smoke" in prov["command"]
    assert cfg["env"]["reward_type"] == "sparse" and cfg["env"]["achieved_goal"] == "marker"
    assert "best held-out success" in capsys.readouterr().out


def test_train_rl_resumes_after_an_interruption(tmp_path, capsys, monkeypatch):
    pytest.importorskip("stable_baselines3")
    import torch

    out = tmp_path / "sac"
    argv = ["--algo", "sac", "--suite", SHORT, "--steps", "150", "--eval-every", "50",
            "--eval-episodes", "1", "--learning-starts", "20", "--net", "16", "16",
            "--batch-size", "16", "--task-pool", "4", "--out", str(out)]  # fmt: skip
    real_evaluate = train_rl.evaluate
    calls = []

    def interrupt_second(model, env, episodes):
        calls.append(model.num_timesteps)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_evaluate(model, env, episodes)

    monkeypatch.setattr(train_rl, "evaluate", interrupt_second)
    assert train_rl.main(argv) == 130
    assert "rerun the same command to resume" in capsys.readouterr().err
    state = json.loads((out / "resume" / "state.json").read_text())
    assert state["num_timesteps"] == 50 and [r["steps"] for r in state["rows"]] == [50]
    assert not (out / "run.json").exists()

    # The saved state restores weights, optimiser, buffer and counters exactly.
    cfg = train_rl.parse_config(train_rl.TrainRLConfig, argv, prog="t")
    model, _ = train_rl.build_model(cfg)
    train_rl.load_resume(model, cfg)
    blob = torch.load(out / "resume" / "torch_state.pt", weights_only=True)
    for k, v in model.policy.state_dict().items():
        assert torch.equal(v, blob["nets"]["policy"][k]), k
    # SB3 calls the callback (the evaluation) before it stores the step's transition.
    assert model.num_timesteps == 50 and model.replay_buffer.pos == state["buffer_pos"] == 49
    with np.load(out / "resume" / "buffer.npz") as z:
        np.testing.assert_array_equal(model.replay_buffer.actions, z["buffer/actions"])
    model.get_env().close()

    # A changed setting is refused by name; damage is refused; the same command resumes.
    assert train_rl.main([*argv, "--learning-rate", "0.01"]) == 2
    assert "--learning-rate 0.001 there, 0.01 now" in capsys.readouterr().err
    # Resuming with more --steps (a larger replay buffer: its capacity follows --steps).
    monkeypatch.setattr(train_rl, "evaluate", real_evaluate)
    longer = [a if a != "150" else "200" for a in argv]
    assert train_rl.main(longer) == 0
    text = capsys.readouterr().out
    assert "resuming" in text and "at 50 steps" in text and "best held-out success" in text
    rows = (out / "curve.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[0]) for r in rows] == [50, 100, 150, 200]
    assert not (out / "resume").exists()
    summary = json.loads((out / "run.json").read_text())
    assert summary["num_timesteps"] == 200 and len(summary["rows"]) == 4
    assert train_rl.main(longer) == 0  # finished: prints the summary, trains nothing
    assert "already trained (200 steps)" in capsys.readouterr().out
    shipped = tmp_path / "shipped" / "sac"
    assert train_rl.main([*longer, "--ship", str(shipped)]) == 0
    assert sorted(f.name for f in shipped.iterdir()) == sorted(
        [*train_rl.SHIPPED_FILES, "README.md"]
    )
    assert load_policy(shipped).algo == "sac"
    assert "tasks (task seeds 1000000..1000000)" in (shipped / "README.md").read_text()
    (out / "curve.csv").unlink()
    assert train_rl.main([*longer, "--ship", str(tmp_path / "x")]) == 2
    assert "is not a finished run (missing curve.csv)" in capsys.readouterr().err


def test_train_rl_refuses_a_damaged_resume_state(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    cfg = _quick("sac", tmp_path / "sac", steps=100, net=[8], batch_size=8, eval_episodes=1)
    model, _ = train_rl.build_model(cfg)
    train_rl.save_resume(model, cfg, [], {}, [])
    (cfg.out / "resume" / "buffer.npz").write_bytes(b"not an npz")
    with pytest.raises(train_rl.ResumeError, match=r"buffer.npz: missing or damaged"):
        train_rl.load_resume(model, cfg)
    model.get_env().close()


def test_ppo_learns_on_spawned_subprocess_envs(tmp_path, goal_env):
    pytest.importorskip("stable_baselines3")
    # Spawned workers know only the registered suites (not this module's test suite).
    cfg = _quick(
        "ppo", tmp_path / "ppo", suite="reach", n_envs=2, steps=128, eval_every=128,
        eval_episodes=1, batch_size=32,
    )  # fmt: skip
    assert cfg.reward_type == "dense"  # no relabelling: PPO gets the shaped reward
    res = train_rl.train(cfg, argv=[])
    assert [r["steps"] for r in res["curve"]] == [128]
    pol = load_policy(cfg.out)
    assert pol.algo == "ppo" and not pol.config["squash"] and pol.config["activation"] == "tanh"
    for obs in _sample_obs(goal_env, 2):
        a, _ = pol.predict(obs)
        assert a.shape == (2,) and np.all(np.abs(a) <= 1.0)


def test_train_rl_refusals(capsys):
    for argv, msg in (
        (["--out", "x", "--steps", "0"], "--steps 0: allowed is an integer >= 1"),
        (["--out", "x", "--suite", "nope"], "suite='nope'; allowed:"),
        (["--out", "x", "--gamma", "1.5"], "--gamma 1.5: allowed (0, 1]"),
    ):
        assert train_rl.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("train_rl: error: ") and msg in err and err.count("\n") == 1


def test_shipped_smoke_policy_loads_and_acts_deterministically(goal_env):
    pol = load_policy(SMOKE)
    prov = pol.config["provenance"]
    assert prov["smoke"] is True  # labelled: not a trained result
    assert (SMOKE / "curve.csv").exists() and (SMOKE / "curve.png").exists()
    obs = _sample_obs(goal_env, 3)
    a1 = [pol.predict(o)[0] for o in obs]
    a2 = [load_policy(SMOKE).predict(o)[0] for o in obs]
    np.testing.assert_array_equal(np.stack(a1), np.stack(a2))
    assert all(np.all(np.abs(a) <= 1) for a in a1)
    with pytest.raises(ValueError, match="deterministic=False: an exported policy"):
        pol.predict(obs[0], deterministic=False)
    with pytest.raises(ValueError, match="observation lacks 'desired_goal'"):
        pol.predict({"achieved_goal": obs[0]["achieved_goal"]})


def test_load_refuses_tampered_or_missing_policies(tmp_path):
    with pytest.raises(PolicyError, match="not a policy directory"):
        load_policy(tmp_path)
    bad = tmp_path / "bad"
    shutil.copytree(SMOKE, bad)
    data = bytearray((bad / "policy.safetensors").read_bytes())
    data[-1] ^= 1
    (bad / "policy.safetensors").write_bytes(bytes(data))
    with pytest.raises(PolicyError, match=r"sha256 .* differs from the config"):
        load_policy(bad)
    cfg = json.loads((SMOKE / "policy.json").read_text())
    cfg["format"] = "other/9"
    shutil.copy(SMOKE / "policy.safetensors", bad / "policy.safetensors")
    (bad / "policy.json").write_text(json.dumps(cfg))
    with pytest.raises(PolicyError, match="format 'other/9'"):
        load_policy(bad)


def test_mpc_policy_runs_through_sb3_evaluate_policy():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: gym.make(envs.GOAL_ENV_ID, suite=SHORT, task_pool=4)])
    venv.seed(5)
    mpc = MPCController(
        OraclePredictor(),
        MPCConfig(planner=CEMConfig(horizon=3, population=8, elites=2, iterations=1)),
    )
    rewards, lengths = evaluate_policy(
        MPCPolicy(mpc, venv), venv, n_eval_episodes=2, return_episode_rewards=True, warn=False
    )
    assert lengths == [6, 6] and all(-6 <= r <= 0 for r in rewards)
    # The same through the controller's own loop: the heuristic, episode for episode.
    venv.seed(5)
    rewards_h, _ = evaluate_policy(
        MPCPolicy(HeuristicController(), venv), venv, 2, return_episode_rewards=True, warn=False
    )
    env = gym.make(envs.GOAL_ENV_ID, suite=SHORT, task_pool=4)
    ctrl, ref = HeuristicController(), []
    for i in range(2):
        env.reset(seed=5 if i == 0 else None)
        base = env.unwrapped
        ctrl.reset(base.inner, base.raw_obs, base.raw_info)
        total, done = 0.0, False
        while not done:
            u, _ = ctrl.act(base.raw_obs, base.raw_info)
            _, r, term, trunc, _ = env.step(np.asarray(u, np.float32))
            ctrl.observe(base.raw_obs, base.raw_info)
            total, done = total + r, term or trunc
        ref.append(total)
    assert rewards_h == pytest.approx(ref)
    with pytest.raises(ValueError, match="MPCPolicy needs the envs in this process"):
        MPCPolicy(HeuristicController(), type("V", (), {"num_envs": 1})())


def test_policy_controller_on_the_plain_env_matches_the_goal_env(goal_env):
    pol = load_policy(SMOKE)
    obs, _ = goal_env.reset(seed=2)
    task = dict(goal_env.unwrapped.task.options)
    seed = goal_env.unwrapped.task.seed
    goal_actions = []
    for _ in range(4):
        a, _ = pol.predict(obs)
        goal_actions.append(a)
        obs, *_ = goal_env.step(a)
    plain = envs.tactile_push.TactilePushEnv()
    log = run_episode(plain, PolicyController(pol), seed=seed, options=task, max_steps=4)
    np.testing.assert_allclose([s["u"] for s in log.steps], goal_actions, atol=1e-6)
    plain.close()


def test_benchmark_runs_policies_on_the_paired_episodes(tmp_path, capsys):
    out = tmp_path / "b.json"
    argv = ["--predictor", "rl:smoke", str(SMOKE), "heuristic", "--episodes", "2",
            "--max-steps", "3", "--workers", "1", "--json", str(out),
            "--cache-dir", str(tmp_path / "cache"), "--suite", "reach"]  # fmt: skip
    assert ptg.main(argv) == 0
    res = json.loads(out.read_text())
    eps = res["episodes"]
    by = {}
    for e in eps:
        by.setdefault(e["predictor"], []).append((e["episode"], e["seed"], e["goal"]))
    assert set(by) == {"rl:smoke", str(SMOKE), "heuristic"}
    assert by["rl:smoke"] == by["heuristic"] == by[str(SMOKE)]  # same paired episodes
    group = next(iter(res["summary"]))
    assert set(res["summary"][group]) == set(by)
    # Same policy under two names: identical episodes.
    a = [e for e in eps if e["predictor"] == "rl:smoke"]
    b = [e for e in eps if e["predictor"] == str(SMOKE)]
    assert [e["pos_err_m"] for e in a] == [e["pos_err_m"] for e in b]
    rc = ptg.main(["--predictor", "rl:nope"])
    err = capsys.readouterr().err
    assert rc == 2 and "policy 'rl:nope': no policy.json + policy.safetensors" in err
    assert "rl:smoke" in err


def test_policy_seeded_mpc_uses_the_policy_rollout(vi_env):
    from envs.tasks import sample_task

    task = sample_task(vi_env, SHORT, 0)
    cfg = MPCConfig(
        planner=CEMConfig(horizon=3, population=8, elites=2, iterations=1),
        prior="policy",
        prior_policy=str(SMOKE),
    )
    ctrl = MPCController(OraclePredictor(), cfg)
    log = run_episode(vi_env, ctrl, seed=task.seed, options=dict(task.options), max_steps=2)
    pol = load_policy(SMOKE)
    # The prior's first action is the policy's action on the real first observation.
    obs, info = vi_env.reset(seed=task.seed, options=dict(task.options))
    obs_builder = pol.observer(vi_env)
    np.testing.assert_allclose(log.steps[0]["u_prior"], pol.act(obs_builder(obs, info)), atol=1e-6)
    # The plan: H actions, the first from the real observation.
    ctrl.reset(vi_env, obs, info)
    u0, seq = ctrl.prior.plan(obs, info, ctrl.predictor.rollout, ctrl.cost.object_poses, 3)
    assert tuple(seq.shape) == (3, 2)
    np.testing.assert_allclose(seq[0].numpy(), u0, atol=1e-6)
    with pytest.raises(ValueError, match="a policy directory goes with prior='policy'"):
        MPCConfig(prior="heuristic", prior_policy=str(SMOKE))


SHIPPED = sorted(p.parent.name for p in (ROOT / "checkpoints" / "rl").glob("*/policy.json"))


def test_the_baselines_are_shipped():
    assert {"smoke", "tqc", "sac", "ppo"} <= set(SHIPPED)
    for name in SHIPPED:
        files = sum(f.stat().st_size for f in (ROOT / "checkpoints" / "rl" / name).iterdir())
        assert files < 3_000_000, f"checkpoints/rl/{name} is {files} bytes"


# The recorded figures come from the Intel Xeon (AVX-512) that trained the policies. Measured
# across CPU kernels (docs/experiments/2026-12-18-cross-cpu-tolerances.md): MKL's SSE4.2 GEMM
# (what torch's MKL runs on an AMD EPYC) changes the policy's actions in their last bits and the
# closed loop carries that on: ppo 14 -> 13 of 20 successes, sac's mean position error 1.860 ->
# 1.804 cm (-3.0 %), mean yaw errors within 1.7 %; MKL's AVX2 GEMM moved ppo's errors by
# 0.2 %; ATen, numpy, OpenBLAS and oneDNN kernels alone changed nothing. Tolerances: 2 episodes
# of the success count, 8 % of the mean errors.
SUCCESS_TOL_EPISODES = 2
ERROR_REL_TOL = 0.08


@pytest.mark.numerics
@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_policy_reproduces_its_recorded_figures(name):
    from benchmarks.train_rl import evaluate

    d = ROOT / "checkpoints" / "rl" / name
    meta = json.loads((d / "policy.json").read_text())
    prov = meta["provenance"]
    assert prov["created"] and prov["code_version"] and prov["command"].startswith("python ")
    assert prov["smoke"] is (name == "smoke") and prov["algo"] == meta["algo"]
    assert (d / "curve.csv").is_file() and (d / "curve.png").stat().st_size > 1000
    env = gym.make("TactilePushGoal-v0", **meta["env"])
    try:
        res = evaluate(load_policy(d), env, prov["eval_episodes"])
    finally:
        env.close()
    n = prov["eval_episodes"]
    got, want = round(res["success_rate"] * n), round(prov["eval_success"] * n)
    assert abs(got - want) <= SUCCESS_TOL_EPISODES, f"{name}: {got} of {n} vs {want} recorded"
    assert res["pos_err_cm"] == pytest.approx(prov["eval_pos_err_cm"], rel=ERROR_REL_TOL)
    assert res["yaw_err_deg"] == pytest.approx(prov["eval_yaw_err_deg"], rel=ERROR_REL_TOL)
