"""The RL baselines' run config (``benchmarks/train_rl.py``; the CLI is generated from it) and
the task seeds it trains and evaluates on.

Held-out evaluation tasks have task seeds ``EVAL_TASK_OFFSET + i``; training tasks
``TRAIN_TASK_OFFSET + [0, --task-pool)``, apart from them and from the push-to-goal
benchmark's reporting episodes (seeds ``100000 * seed + i``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

from core.cli import option
from envs.tasks import get_suite

EVAL_TASK_OFFSET = 1_000_000
TRAIN_TASK_OFFSET = 2_000_000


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


def config_json(cfg: TrainRLConfig) -> dict:
    """``cfg`` as JSON values (paths as strings): what run.json, policy.json and the resume
    state record, and what a resume compares."""
    return json.loads(json.dumps(asdict(cfg), default=str))
