"""Train an RL baseline on ``TactilePushGoal-v0``: SAC or TQC with HER, or PPO.

    python benchmarks/train_rl.py --algo tqc --suite reach --steps 100000 --seed 0 --out runs/rl/tqc
    spots-train-rl --algo ppo --steps 200000 --out runs/rl/ppo        # the console script

Needs the ``rl`` extra (stable-baselines3, sb3-contrib). SAC/TQC learn off-policy from a HER
replay buffer (``future`` goals, ``--n-sampled-goal`` of them per transition) on one env; PPO
learns on-policy from ``--n-envs`` envs in spawned subprocesses (``SubprocVecEnv``). Training
tasks come from ``--suite`` (task seeds 0..``--task-pool``-1); every ``--eval-every`` steps
the deterministic policy runs ``--eval-episodes`` held-out tasks (task seeds from 1,000,000)
and the success rate (Wilson 95% CI), final position and yaw error go to ``curve.csv`` and
``curve.png``. The best evaluation's policy is exported to ``--out`` as ``policy.safetensors``
+ ``policy.json`` (no pickle; ``controller.rl.load_policy``) with its provenance;
``--save-zip`` adds SB3's own ``sb3_model.zip`` of the final model.

Resume: after every evaluation the run's state goes to ``--out``/resume/ (network and optimiser
weights and RNG states as a torch file loaded with ``weights_only=True``, the replay buffer as
an ``.npz`` loaded without pickle, and ``state.json`` with the curve so far and the files'
sha256). Rerunning the same command after an interruption continues from the last evaluation
(the steps since are redone; the training env is reseeded by the step reached, so the
continuation is deterministic but not the uninterrupted run's); ``--steps`` may be raised when
resuming an interrupted run, any other changed setting is refused by name. The finished run
writes ``run.json`` (its summary) and removes resume/; rerunning it then only prints the
summary.

Defaults: rl-baselines3-zoo's FetchPush TQC entry (HER future, 4 sampled goals, gamma 0.95,
lr 1e-3, tau 0.05) scaled to 2 CPU cores: net 256x3 instead of 512x3, batch 256 instead of
2048, buffer 2e5 instead of 1e6; docs/rl.md gives the step counts per algorithm that fit 2 hours
(50k-60k for SAC/TQC, 200k for PPO, instead of the zoo's 1e6).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Literal

import numpy as np

from core.cli import UsageError, option, parse_config, run_cli
from core.io import atomic_path, check_writable_dir, write_csv

os.environ.setdefault("MUJOCO_GL", "egl")

PROG = "train_rl"
EVAL_TASK_OFFSET = 1_000_000
# Training tasks: seeds TRAIN_TASK_OFFSET + [0, task_pool), apart from the held-out evaluation
# seeds above and from the benchmark's reporting episodes (seeds 100000 * seed + i).
TRAIN_TASK_OFFSET = 2_000_000
CURVE_FIELDS = [
    "steps", "wall_s", "episodes", "success_rate", "success_lo", "success_hi",
    "pos_err_cm", "yaw_err_deg", "train_success_rate",
]  # fmt: skip


@dataclass
class TrainRLConfig:
    """One training run (the CLI is generated from these fields)."""

    out: Path = option(help="output folder (policy, curve.csv, curve.png)")
    algo: Literal["sac", "tqc", "ppo"] = option("tqc", help="algorithm")
    suite: str = option("reach", help="task suite (envs.tasks.SUITES)")
    scenario: Literal["visually_identical", "household"] = option(
        "visually_identical", help="env scenario"
    )
    object_set: Literal["seen", "unseen"] = option("seen", help="training object set")
    steps: int = option(100_000, help="environment steps")
    seed: int = option(0, help="seed of the model and the envs")
    reward_type: Literal["sparse", "dense"] | None = option(
        None, help="reward (default: sparse for SAC/TQC + HER, dense for PPO)"
    )
    achieved_goal: Literal["marker", "true"] = option(
        "marker", help="object pose source: marker estimate, or simulator (privileged)"
    )
    net: list[int] = option(
        default_factory=lambda: [256, 256, 256], help="hidden layers of actor and critic", nargs="+"
    )
    learning_rate: float = option(1e-3, help="learning rate")
    gamma: float = option(0.95, help="discount")
    batch_size: int = option(256, help="minibatch size")
    buffer_size: int = option(200_000, help="replay buffer size (SAC/TQC)")
    tau: float = option(0.05, help="target network update rate (SAC/TQC)")
    learning_starts: int = option(1000, help="random steps before learning (SAC/TQC)")
    n_sampled_goal: int = option(4, help="HER relabelled goals per transition (SAC/TQC)")
    n_envs: int = option(2, help="PPO envs (subprocesses)")
    n_steps: int = option(512, help="PPO rollout steps per env per update")
    eval_every: int = option(5000, help="steps between evaluations")
    eval_episodes: int = option(20, help="held-out tasks per evaluation")
    task_pool: int = option(
        2000, help="training tasks: seeds 2,000,000 + [0, N) (sampled tasks are cached)"
    )
    threads: int = option(1, help="torch threads")
    save_zip: bool = option(False, help="also save SB3's zip of the final model (pickle)")
    smoke: bool = option(False, help="label the policy a smoke test in its provenance")
    ship: Path | None = option(
        None, help="when the run is finished, copy its policy, curve and summary here"
    )

    def __post_init__(self) -> None:
        if self.reward_type is None:
            self.reward_type = "dense" if self.algo == "ppo" else "sparse"
        for name in (
            "steps", "batch_size", "buffer_size", "n_sampled_goal", "n_envs", "n_steps",
            "eval_every", "eval_episodes", "task_pool", "threads",
        ):  # fmt: skip
            v = getattr(self, name)
            if v < 1:
                raise ValueError(f"--{name.replace('_', '-')} {v}: allowed is an integer >= 1")
        if self.learning_starts < 0:
            raise ValueError(f"--learning-starts {self.learning_starts}: must be >= 0")
        if not self.net or any(h < 1 for h in self.net):
            raise ValueError(f"--net {self.net}: allowed are layer widths >= 1")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"--gamma {self.gamma}: allowed (0, 1]")
        if not 0 < self.tau <= 1:
            raise ValueError(f"--tau {self.tau}: allowed (0, 1]")
        if not self.learning_rate > 0:
            raise ValueError(f"--learning-rate {self.learning_rate}: must be > 0")
        from envs.tasks import get_suite

        suite = get_suite(self.suite)  # unknown: lists the known suites
        if suite.scenario not in (None, self.scenario):
            raise ValueError(
                f"--suite {self.suite}: a {suite.scenario} suite; --scenario is {self.scenario}"
            )

    def env_kwargs(self) -> dict:
        return {
            "scenario": self.scenario,
            "object_set": self.object_set,
            "suite": self.suite,
            "reward_type": self.reward_type,
            "achieved_goal": self.achieved_goal,
            "image_obs": False,
        }


def make_env(cfg: TrainRLConfig, **extra):
    import gymnasium as gym

    import envs  # noqa: F401 - registers TactilePushGoal-v0

    return gym.make("TactilePushGoal-v0", **cfg.env_kwargs(), **extra)


def build_model(cfg: TrainRLConfig):
    """The SB3 model and its training env."""
    if cfg.algo == "ppo":
        from stable_baselines3 import PPO
        from stable_baselines3.common.env_util import make_vec_env
        from stable_baselines3.common.vec_env import SubprocVecEnv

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
    from stable_baselines3 import SAC, HerReplayBuffer

    cls = SAC
    policy_kwargs: dict = {"net_arch": list(cfg.net)}
    if cfg.algo == "tqc":
        from sb3_contrib import TQC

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
    from benchmarks.common import wilson_interval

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


def plot_curve(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["steps"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.plot(x, [r["success_rate"] for r in rows], "o-", label="held-out success")
    ax.fill_between(
        x, [r["success_lo"] for r in rows], [r["success_hi"] for r in rows], alpha=0.25,
        label="95% Wilson CI",
    )  # fmt: skip
    ax.set_ylim(0, 1)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate")
    ax.set_title(title)
    ax.legend(loc="upper left")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("stable-baselines3", "sb3-contrib", "torch", "gymnasium", "mujoco"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


RESUME_DIR = "resume"
RESUME_FORMAT = 1
# Settings a resumed or extended run may change: they do not alter the steps already taken.
RESUME_MAY_CHANGE = ("steps", "smoke", "save_zip", "ship")
# What --ship copies from a finished run (plus a generated README.md).
SHIPPED_FILES = ("policy.json", "policy.safetensors", "curve.csv", "curve.png", "run.json")


class ResumeError(ValueError):
    """A resume state that does not belong to this run, or is damaged."""


def _config_json(cfg: TrainRLConfig) -> dict:
    return json.loads(json.dumps(asdict(cfg), default=str))


def _check_same_run(saved: dict, cfg: TrainRLConfig, where: Path) -> None:
    now = _config_json(cfg)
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
    import torch

    from core.io import atomic_write, sha256_file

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
        "config": _config_json(cfg),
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
    import torch

    from core.io import sha256_file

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
    _check_same_run(state["config"], cfg, d)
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
                import warnings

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


def train(cfg: TrainRLConfig, argv: list[str] | None = None) -> dict:
    """Train, evaluate and export; returns {"curve": rows, "best": row, "out": path}."""
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    from benchmarks.common import code_version
    from controller.rl import export_policy

    try:
        check_writable_dir(cfg.out, "--out")
    except ValueError as e:
        raise UsageError(str(e)) from None
    summary_path = cfg.out / "run.json"
    if summary_path.is_file() and not (cfg.out / RESUME_DIR).exists():
        done_run = json.loads(summary_path.read_text())
        _check_same_run(done_run["config"], cfg, summary_path)
        if done_run["num_timesteps"] >= cfg.steps:
            n = done_run["num_timesteps"]
            print(f"{cfg.out}: already trained ({n} steps); {done_run['line']}")
            if cfg.ship is not None:
                ship_policy(cfg.out, cfg.ship)
            return {"curve": done_run["rows"], "best": done_run["best"], "out": cfg.out}
    torch.set_num_threads(cfg.threads)
    model, _ = build_model(cfg)
    eval_env = make_env(cfg)
    rows: list[dict] = []
    best: dict = {}
    done: list[bool] = []
    wall_before = 0.0
    state = load_resume(model, cfg)
    if state is None and summary_path.is_file():  # extending a finished run
        raise UsageError(
            f"{cfg.out} holds a finished run without its resume state; to train longer, "
            "start a new --out"
        )
    if state is not None:
        rows, best, done = state["rows"], state["best"], state["done"]
        wall_before = rows[-1]["wall_s"] if rows else 0.0
        print(f"resuming {cfg.out} at {model.num_timesteps} steps")
    t0 = time.perf_counter() - wall_before
    command = "python benchmarks/train_rl.py " + " ".join(
        argv if argv is not None else sys.argv[1:]
    )
    bar = tqdm(total=cfg.steps, initial=model.num_timesteps, desc=f"train {cfg.algo}", unit="step")

    def run_eval(steps: int, train_success: float | None) -> None:
        res = evaluate(model, eval_env, cfg.eval_episodes)
        row = {"steps": steps, "wall_s": time.perf_counter() - t0, **res}
        row["train_success_rate"] = train_success
        rows.append(row)
        write_csv(cfg.out / "curve.csv", rows, fieldnames=CURVE_FIELDS)
        plot_curve(rows, cfg.out / "curve.png", f"{cfg.algo} on {cfg.suite} (seed {cfg.seed})")
        if not best or row["success_rate"] > best["success_rate"]:
            best.clear()
            best.update(row)
            provenance = {
                "smoke": cfg.smoke,
                "algo": cfg.algo,
                "steps": steps,
                "total_steps": cfg.steps,
                "eval_success": row["success_rate"],
                "eval_success_ci": [row["success_lo"], row["success_hi"]],
                "eval_episodes": cfg.eval_episodes,
                "eval_task_seeds": [EVAL_TASK_OFFSET, EVAL_TASK_OFFSET + cfg.eval_episodes - 1],
                "eval_pos_err_cm": row["pos_err_cm"],
                "eval_yaw_err_deg": row["yaw_err_deg"],
                "wall_s": row["wall_s"],
                "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "train_task_seeds": [TRAIN_TASK_OFFSET, TRAIN_TASK_OFFSET + cfg.task_pool - 1],
                "config": json.loads(json.dumps(asdict(cfg), default=str)),
                "command": command,
                "code_version": code_version(),
                "versions": versions(),
                "learning_curve": "curve.csv",
            }
            export_policy(model, cfg.out, cfg.algo, cfg.env_kwargs(), provenance)
        save_resume(model, cfg, rows, best, cb.done)
        bar.set_postfix_str(f"eval success {row['success_rate']:.2f}")

    class Progress(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            last = rows[-1]["steps"] if rows else 0
            self.next_eval = last + cfg.eval_every
            self.done: list[bool] = list(done)

        def _on_step(self) -> bool:
            bar.update(self.model.n_envs)
            for info, d in zip(self.locals["infos"], self.locals["dones"], strict=True):
                if d:
                    self.done.append(bool(info.get("is_success")))
            if self.num_timesteps >= self.next_eval:
                self.next_eval += cfg.eval_every
                recent = self.done[-50:]
                run_eval(self.num_timesteps, float(np.mean(recent)) if recent else None)
            return True

    cb = Progress()
    try:
        remaining = cfg.steps - model.num_timesteps
        if remaining > 0:
            model.learn(total_timesteps=remaining, callback=cb, reset_num_timesteps=state is None)
    finally:
        bar.close()
    if not rows or rows[-1]["steps"] < model.num_timesteps:
        recent = cb.done[-50:]
        run_eval(model.num_timesteps, float(np.mean(recent)) if recent else None)
    if cfg.save_zip:
        with atomic_path(cfg.out / "sb3_model.zip") as tmp:
            model.save(str(tmp))
    model.get_env().close()
    eval_env.close()
    line = (
        f"best held-out success {best['success_rate']:.2f} "
        f"[{best['success_lo']:.2f}, {best['success_hi']:.2f}] at {best['steps']} steps; "
        f"{model.num_timesteps} steps in {time.perf_counter() - t0:.0f} s"
    )
    from core.io import atomic_write

    with atomic_write(summary_path) as f:
        json.dump(
            {"config": _config_json(cfg), "num_timesteps": int(model.num_timesteps),
             "wall_s": time.perf_counter() - t0, "best": dict(best), "rows": rows,
             "line": line, "command": command},
            f, indent=1,
        )  # fmt: skip
    import shutil

    shutil.rmtree(cfg.out / RESUME_DIR, ignore_errors=True)
    _print_table(rows)
    print(f"{line}; wrote {cfg.out}")
    if cfg.ship is not None:
        ship_policy(cfg.out, cfg.ship)
    return {"curve": rows, "best": dict(best), "out": cfg.out}


def ship_policy(run_dir: Path, dest: Path) -> Path:
    """Copy a finished run's best policy, learning curve and summary to ``dest`` (each file
    atomically) with a README generated from the provenance; the policy is loaded first, so
    a damaged export is refused rather than shipped."""
    import shutil

    from controller.rl import load_policy

    run_dir, dest = Path(run_dir), Path(dest)
    missing = [f for f in SHIPPED_FILES if not (run_dir / f).is_file()]
    if missing:
        raise UsageError(f"--ship: {run_dir} is not a finished run (missing {', '.join(missing)})")
    load_policy(run_dir)  # checks format and the weights' sha256
    dest.mkdir(parents=True, exist_ok=True)
    for f in SHIPPED_FILES:
        with atomic_path(dest / f) as tmp:
            shutil.copyfile(run_dir / f, tmp)
    meta = json.loads((run_dir / "policy.json").read_text())
    prov, run = meta["provenance"], json.loads((run_dir / "run.json").read_text())
    lo, hi = prov["eval_success_ci"]
    lines = [
        f"# rl:{dest.name} - {prov['algo'].upper()} on TactilePushGoal-v0 "
        f"({meta['env']['suite']} tasks)",
        "",
        "| | |",
        "|---|---|",
        f"| held-out success (best evaluation) | {prov['eval_success']:.2f} [{lo:.2f}, {hi:.2f}] "
        f"on {prov['eval_episodes']} tasks (task seeds "
        f"{prov['eval_task_seeds'][0]}..{prov['eval_task_seeds'][1]}) |",
        f"| reached at | {prov['steps']} of {run['num_timesteps']} steps |",
        f"| final error | {prov['eval_pos_err_cm']:.2f} cm / {prov['eval_yaw_err_deg']:.1f} deg |",
        f"| training wall time | {run['wall_s'] / 60:.0f} min |",
        f"| exported by | `{prov['command']}` |",
    ]
    if run["command"] != prov["command"]:
        lines.append(f"| run ended by | `{run['command']}` |")
    lines += [
        f"| shipped by | the same command with `--ship {dest}` |",
        "",
        "The best of the run's evaluations on the same held-out tasks is an optimistic estimate;",
        "the benchmark's rows (docs/rl.md) are measured on other tasks.",
        "",
        "- `policy.safetensors` + `policy.json`: the deterministic actor, loaded without pickle by",
        "  `controller.rl.load_policy` (sha256 checked); `policy.json` holds the env settings and",
        "  the provenance (command, code version, time, task seeds, package versions).",
        f"- `curve.csv` / `curve.png`: the learning curve (held-out success every "
        f"{prov['config']['eval_every']} steps,",
        "  Wilson 95% CIs); `run.json`: the run's summary.",
        "",
        "`tests/test_rl.py::test_shipped_policy_reproduces_its_recorded_figures` re-evaluates it",
        "on the same held-out tasks and matches the recorded figures.",
    ]
    text = "\n".join(lines) + "\n"
    from core.io import atomic_write

    with atomic_write(dest / "README.md") as f:
        f.write(text)
    print(f"shipped {run_dir} -> {dest}")
    return dest


def _print_table(rows: list[dict]) -> None:
    print(f"{'steps':>8} {'wall s':>8} {'success':>8} {'95% CI':>14} {'pos cm':>7} {'yaw deg':>8}")
    for r in rows:
        ci = f"[{r['success_lo']:.2f}, {r['success_hi']:.2f}]"
        print(
            f"{r['steps']:>8} {r['wall_s']:>8.0f} {r['success_rate']:>8.2f} {ci:>14} "
            f"{r['pos_err_cm']:>7.2f} {r['yaw_err_deg']:>8.1f}"
        )


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    try:
        cfg = parse_config(TrainRLConfig, argv, prog=PROG, description=__doc__)
    except SystemExit as e:
        return int(e.code or 0)
    try:
        import stable_baselines3  # noqa: F401

        if cfg.algo == "tqc":
            import sb3_contrib  # noqa: F401
    except ImportError as e:
        print(
            f"{PROG}: error: --algo {cfg.algo} needs the rl extra ({e.name} is missing): "
            "pip install -c constraints.txt -e '.[rl]'",
            file=sys.stderr,
        )
        return 2

    def body() -> None:
        train(cfg, argv)

    return run_cli(body, PROG, user_errors=(ResumeError,), resumable=True)


if __name__ == "__main__":
    sys.exit(main())
