"""The SB3 side of the RL baselines (``benchmarks/train_rl.py``): the goal env, the model
(SAC / TQC with a HER replay buffer, or PPO on spawned subprocess envs), the held-out
evaluation, and the run's resumable state in ``--out``/resume/.

The resume state holds the network and optimiser weights and the RNG states (a torch file
loaded with ``weights_only=True``), the replay buffer (an ``.npz`` loaded without pickle) and
``state.json`` with the curve so far and the files' sha256; a state of another run (a changed
setting other than ``RESUME_MAY_CHANGE``) or a damaged one is refused (``ResumeError``).

stable-baselines3 and sb3-contrib (the ``rl`` extra) are imported where a model is built, so
this module (and ``benchmarks.train_rl``) imports without them.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import envs  # noqa: F401 - registers TactilePushGoal-v0
from benchmarks.rl_config import EVAL_TASK_OFFSET, TRAIN_TASK_OFFSET, TrainRLConfig, config_json
from benchmarks.stats import wilson_interval
from core.io import atomic_path, atomic_write, sha256_file


def make_env(cfg: TrainRLConfig, **extra):
    """The goal env of ``cfg`` (``extra``: e.g. the training task pool)."""
    return gym.make("TactilePushGoal-v0", **cfg.env_kwargs(), **extra)


def build_model(cfg: TrainRLConfig):
    """The SB3 model and its training env."""
    if cfg.algo == "ppo":
        from stable_baselines3 import PPO  # optional: the rl extra
        from stable_baselines3.common.env_util import make_vec_env  # optional: the rl extra
        from stable_baselines3.common.vec_env import SubprocVecEnv  # optional: the rl extra

        kw = cfg.env_kwargs() | {"task_pool": cfg.task_pool, "task_offset": TRAIN_TASK_OFFSET}
        # "module:id" makes each spawned worker import envs (the registration) first.
        venv = make_vec_env(
            "envs:TactilePushGoal-v0",
            n_envs=cfg.n_envs,
            seed=cfg.seed,
            env_kwargs=kw,
            vec_env_cls=SubprocVecEnv if cfg.n_envs > 1 else None,
            vec_env_kwargs={"start_method": "spawn"} if cfg.n_envs > 1 else None,
        )
        model = PPO(
            "MultiInputPolicy",
            venv,
            learning_rate=cfg.learning_rate,
            n_steps=cfg.n_steps,
            batch_size=cfg.batch_size,
            gamma=cfg.gamma,
            policy_kwargs={"net_arch": list(cfg.net)},
            seed=cfg.seed,
            device="cpu",
            verbose=0,
        )
        return model, venv
    from stable_baselines3 import SAC, HerReplayBuffer  # optional: the rl extra

    cls = SAC
    policy_kwargs: dict = {"net_arch": list(cfg.net)}
    if cfg.algo == "tqc":
        from sb3_contrib import TQC  # optional: the rl extra (sb3-contrib)

        cls = TQC
        policy_kwargs["n_critics"] = 2
    env = make_env(cfg, task_pool=cfg.task_pool, task_offset=TRAIN_TASK_OFFSET)
    model = cls(
        "MultiInputPolicy",
        env,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={
            "n_sampled_goal": cfg.n_sampled_goal, "goal_selection_strategy": "future",
        },
        learning_rate=cfg.learning_rate,
        buffer_size=min(cfg.buffer_size, max(cfg.steps, 1)),
        batch_size=cfg.batch_size,
        gamma=cfg.gamma,
        tau=cfg.tau,
        learning_starts=cfg.learning_starts,
        policy_kwargs=policy_kwargs,
        seed=cfg.seed,
        device="cpu",
        verbose=0,
    )  # fmt: skip
    return model, model.get_env()


def evaluate(model, env, episodes: int) -> dict:
    """Deterministic episodes on held-out tasks (task seeds EVAL_TASK_OFFSET + i); an episode
    succeeds when the env reports success within the task's budget (then it ends, as in the
    benchmark)."""
    ok, pos, yaw = [], [], []
    for i in range(episodes):
        obs, info = env.reset(seed=i, options={"task_seed": EVAL_TASK_OFFSET + i})
        success = bool(info["is_success"])
        while not success:
            a, _ = model.predict(obs, deterministic=True)
            obs, _, term, trunc, info = env.step(a)
            success = bool(info["is_success"])
            if term or trunc:
                break
        ok.append(success)
        pos.append(100 * info["pos_err"])
        yaw.append(float(np.degrees(info["yaw_err"])))
    k = int(sum(ok))
    lo, hi = wilson_interval(k, episodes)
    return {
        "episodes": episodes,
        "success_rate": k / episodes,
        "success_lo": lo,
        "success_hi": hi,
        "pos_err_cm": float(np.mean(pos)),
        "yaw_err_deg": float(np.mean(yaw)),
    }


RESUME_DIR = "resume"
RESUME_FORMAT = 1
# Settings a resumed or extended run may change: they do not alter the steps already taken.
RESUME_MAY_CHANGE = ("steps", "smoke", "save_zip", "ship")


class ResumeError(ValueError):
    """A resume state that does not belong to this run, or is damaged."""


def check_same_run(saved: dict, cfg: TrainRLConfig, where: Path) -> None:
    now = config_json(cfg)
    diff = [
        f"--{k.replace('_', '-')} {saved.get(k)!r} there, {now[k]!r} now"
        for k in now
        if k not in RESUME_MAY_CHANGE and saved.get(k) != now[k]
    ]
    if diff:
        raise ResumeError(
            f"{where} belongs to another run ({'; '.join(diff)}); use the same settings "
            "(only --steps may change) or another --out"
        )


def _torch_parts(model, algo: str) -> tuple[dict, dict]:
    """The modules/tensors and optimisers whose state a resume must restore."""
    if algo == "ppo":
        return {"policy": model.policy}, {"policy": model.policy.optimizer}
    nets = {"policy": model.policy}
    optims = {"actor": model.actor.optimizer, "critic": model.critic.optimizer}
    if getattr(model, "ent_coef_optimizer", None) is not None:
        optims["ent_coef"] = model.ent_coef_optimizer
    return nets, optims


def _buffer_arrays(buffer) -> dict[str, np.ndarray]:
    """Every numeric array of an SB3 replay buffer (dict observations flattened to
    ``name/key``); the per-step info dicts are not kept (HER does not copy them here)."""
    out = {}
    for name, v in vars(buffer).items():
        if isinstance(v, np.ndarray) and v.dtype != object:
            out[name] = v
        elif isinstance(v, dict) and v and all(isinstance(a, np.ndarray) for a in v.values()):
            out.update({f"{name}/{k}": a for k, a in v.items()})
    return out


def save_resume(model, cfg: TrainRLConfig, rows: list[dict], best: dict, done: list[bool]) -> Path:
    """Write the run's state to ``cfg.out/resume`` (each file atomically, state.json last)."""
    d = cfg.out / RESUME_DIR
    d.mkdir(parents=True, exist_ok=True)
    nets, optims = _torch_parts(model, cfg.algo)
    blob = {
        "nets": {k: m.state_dict() for k, m in nets.items()},
        "optims": {k: o.state_dict() for k, o in optims.items()},
        "torch_rng": torch.get_rng_state(),
    }
    if getattr(model, "log_ent_coef", None) is not None:
        blob["log_ent_coef"] = model.log_ent_coef.detach().clone()
    files = {"torch": "torch_state.pt"}
    with atomic_path(d / files["torch"]) as tmp:
        torch.save(blob, tmp)
    rng = np.random.get_state()  # noqa: NPY002 - SB3 samples its replay batches from it
    arrays = {"numpy_rng/keys": rng[1]}
    if cfg.algo != "ppo":  # PPO's rollout buffer is refilled after a resume
        arrays |= {f"buffer/{k}": a for k, a in _buffer_arrays(model.replay_buffer).items()}
        files["buffer"] = "buffer.npz"
    else:
        files["buffer"] = "rng.npz"
    with atomic_path(d / files["buffer"]) as tmp:
        np.savez(tmp, **arrays)
    buf = getattr(model, "replay_buffer", None)
    state = {
        "format": RESUME_FORMAT,
        "config": config_json(cfg),
        "num_timesteps": int(model.num_timesteps),
        "n_updates": int(model._n_updates),
        "episode_num": int(getattr(model, "_episode_num", 0)),
        "buffer_pos": None if buf is None else int(buf.pos),
        "buffer_full": None if buf is None else bool(buf.full),
        "numpy_rng": [rng[0], int(rng[2]), int(rng[3]), float(rng[4])],
        "rows": rows,
        "best": best,
        "done": done[-50:],
        "files": {k: {"name": n, "sha256": sha256_file(d / n)} for k, n in files.items()},
    }
    with atomic_write(d / "state.json") as f:
        json.dump(state, f, indent=1)
    return d


def load_resume(model, cfg: TrainRLConfig) -> dict | None:
    """Restore ``model`` from ``cfg.out/resume`` if there is a state; returns the saved
    state.json (rows, best, done, ...) or None. Refuses (``ResumeError``) a state of another
    run or a damaged one."""
    d = cfg.out / RESUME_DIR
    if not (d / "state.json").is_file():
        return None
    try:
        state = json.loads((d / "state.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ResumeError(
            f"{d / 'state.json'}: unreadable ({e}); delete {d} to start over"
        ) from None
    if state.get("format") != RESUME_FORMAT:
        raise ResumeError(f"{d}: resume format {state.get('format')!r}, expected {RESUME_FORMAT}")
    check_same_run(state["config"], cfg, d)
    for f in state["files"].values():
        path = d / f["name"]
        if not path.is_file() or sha256_file(path) != f["sha256"]:
            raise ResumeError(
                f"{path}: missing or damaged (sha256 mismatch); delete {d} to start over"
            )
    blob = torch.load(d / state["files"]["torch"]["name"], weights_only=True)
    nets, optims = _torch_parts(model, cfg.algo)
    for k, m in nets.items():
        m.load_state_dict(blob["nets"][k])
    for k, o in optims.items():
        o.load_state_dict(blob["optims"][k])
    if "log_ent_coef" in blob:
        with torch.no_grad():
            model.log_ent_coef.copy_(blob["log_ent_coef"])
    torch.set_rng_state(blob["torch_rng"])
    with np.load(d / state["files"]["buffer"]["name"], allow_pickle=False) as z:
        kind, pos, has_gauss, cached = state["numpy_rng"]
        np.random.set_state((kind, z["numpy_rng/keys"], pos, has_gauss, cached))  # noqa: NPY002
        if cfg.algo != "ppo":
            buf = model.replay_buffer
            for key in (k for k in z.files if k.startswith("buffer/")):
                name, _, sub = key[len("buffer/") :].partition("/")
                target = getattr(buf, name)
                dst = target[sub] if sub else target
                src = z[key]
                # The capacity follows --steps (buffer_size = min(--buffer-size, --steps)): a
                # changed --steps keeps the rows filled so far if they fit.
                n = int(state["buffer_pos"])
                fits = not state["buffer_full"] and n <= dst.shape[0] and n <= src.shape[0]
                if (
                    src.dtype != dst.dtype
                    or src.shape[1:] != dst.shape[1:]
                    or (src.shape[0] != dst.shape[0] and not fits)
                ):
                    raise ResumeError(
                        f"{d}: replay buffer {key[7:]} is {src.dtype}{list(src.shape)}, "
                        f"this run's is {dst.dtype}{list(dst.shape)}"
                    )
                if src.shape == dst.shape:  # per-env arrays (n_envs,) always match
                    dst[...] = src
                else:
                    dst[:n] = src[:n]
            buf.pos, buf.full = state["buffer_pos"], state["buffer_full"]
            if hasattr(buf, "truncate_last_trajectory"):
                # The saved episode was cut at the evaluation; HER must treat it as finished.
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    buf.truncate_last_trajectory()
    model.num_timesteps = state["num_timesteps"]
    model._n_updates = state["n_updates"]
    if hasattr(model, "_episode_num"):
        model._episode_num = state["episode_num"]
    # A fresh training env would replay the run's first tasks: seed it by the step reached.
    model.get_env().seed(cfg.seed + state["num_timesteps"])
    return state
