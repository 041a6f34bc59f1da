"""``TactilePushGoal-v0``: the pushing task in the Gymnasium-Robotics goal convention (for HER).

    import gymnasium, envs
    env = gymnasium.make("TactilePushGoal-v0", suite="reach", reward_type="sparse")
    obs, info = env.reset(seed=0)          # obs: observation, achieved_goal, desired_goal

``observation`` = fingertip pose (7: xyz m + quaternion w, x, y, z), joint positions (7, rad),
the 48 taxel values (N; the 4x4x3 grid row-major: normal, shear x, shear y), object x, y (m),
cos yaw, sin yaw and pose confidence (0-1).

Observation ``Dict`` (SB3 rejects nested spaces, so everything is top level):

| key | shape | dtype | meaning |
|---|---|---|---|
| ``observation`` | (67,) | float32 | see below |
| ``achieved_goal`` | (3,) | float32 | object pose (x m, y m, yaw rad) |
| ``desired_goal`` | (3,) | float32 | goal pose (x m, y m, yaw rad) |
| ``image`` | (64, 64, 3) | uint8 | camera image (only with ``image_obs=True``) |
| ``tactile`` | (4, 4, 3) | float32 | taxels (only with ``image_obs=True``) |

The object pose in ``observation`` and ``achieved_goal`` is what the MPC controller sees: the
marker estimate (``core.pose.MarkerPoseEstimator``) on the camera image, the last
confident estimate kept while the arm hides the markers (confidence < ``min_pose_confidence``).
``achieved_goal="true"`` puts the simulator's pose there instead (confidence 1): a privileged
upper bound, not a deployable policy.

Rewards: ``compute_reward(achieved_goal, desired_goal, info)`` over any batch shape (yaw wrapped):
``reward_type="sparse"`` gives 0 within the env's success tolerances (``success_pos_tol`` m,
``success_yaw_tol`` deg) and -1 outside; ``"dense"`` gives ``-10 pos_err - yaw_err`` (the base
env's reward). ``compute_terminated`` is True where the achieved goal is off the table,
``compute_truncated`` is False (the step budget truncates; it does not depend on goals). The
step's own ``terminated`` is the simulator's (the target left the table), its reward is
``compute_reward`` of the observed achieved goal, ``info["is_success"]`` the simulator's.

Resets draw a task from a benchmark suite (``envs.tasks``, ``suite=``): its start, hidden patch or
cluster and goal; the episode is truncated at the task's step budget. The task seed comes from
the reset seed (``np_random``), or ``options={"task_seed": s}``; ``options={"friction_patch":
p}`` fixes the patch. Options naming the start directly (``object_pose``, ``goal``, ...: a
``Task.options``) reset to exactly that start (the benchmark's paired episodes).
``task_pool=N`` draws task seeds from ``task_offset + [0, N)`` and keeps each sampled task, so a
training run pays for sampling (a scripted push per task) once per task; evaluation uses
another ``task_offset`` (held-out tasks).
"""

from __future__ import annotations

import inspect
import math
from typing import ClassVar

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from core.pose import MarkerPoseEstimator
from envs import scene
from envs.tactile_push import IMAGE_SIZE, POS_WEIGHT, YAW_WEIGHT, TactilePushEnv
from envs.tasks import Task, get_suite, sample_task

__all__ = ["OBS_SIZE", "GoalObservation", "TactilePushGoalEnv", "goal_reward"]

OBS_SIZE = 7 + 7 + 48 + 5
REWARD_TYPES = ("sparse", "dense")
ACHIEVED_GOALS = ("marker", "true")
TASK_OPTIONS = ("task_seed", "friction_patch")
SEED_RETRIES = 5
MIN_POSE_CONFIDENCE = 0.3  # below this, the last confident marker estimate is kept


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def goal_errors(achieved_goal, desired_goal) -> tuple[np.ndarray, np.ndarray]:
    """(pos_err m, |yaw_err| rad), each of the batch shape of (..., 3) goals."""
    ag = np.asarray(achieved_goal, dtype=np.float64)
    dg = np.asarray(desired_goal, dtype=np.float64)
    if ag.shape[-1:] != (3,) or dg.shape[-1:] != (3,):
        raise ValueError(f"goals must be (..., 3) (x, y, yaw), got {ag.shape} and {dg.shape}")
    pos = np.linalg.norm(ag[..., :2] - dg[..., :2], axis=-1)
    yaw = np.abs(_wrap(ag[..., 2] - dg[..., 2]))
    return pos, yaw


def goal_reward(
    achieved_goal, desired_goal, reward_type: str, pos_tol: float, yaw_tol_deg: float
) -> np.ndarray:
    """Reward of (..., 3) goal pairs -> (...) float32 (see the module docstring)."""
    pos, yaw = goal_errors(achieved_goal, desired_goal)
    if reward_type == "sparse":
        ok = (pos <= pos_tol) & (yaw <= math.radians(yaw_tol_deg))
        return np.where(ok, 0.0, -1.0).astype(np.float32)
    if reward_type == "dense":
        return (-POS_WEIGHT * pos - YAW_WEIGHT * yaw).astype(np.float32)
    raise ValueError(f"reward_type={reward_type!r}; allowed: {', '.join(REWARD_TYPES)}")


class GoalObservation:
    """The goal env's observation from a ``TactilePush-v0`` observation and info.

    One instance per episode of one env (``env`` wrapped or not: its camera calibration and
    scene); keeps the last confident marker estimate. A policy trained on
    ``TactilePushGoal-v0`` runs on the plain env through this (``controller.rl``), and
    ``compose`` builds the same observation from predicted parts (policy-seeded MPC).
    """

    def __init__(
        self,
        env,
        achieved_goal: str = "marker",
        image_obs: bool = False,
        min_pose_confidence: float = MIN_POSE_CONFIDENCE,
    ) -> None:
        if achieved_goal not in ACHIEVED_GOALS:
            raise ValueError(
                f"achieved_goal={achieved_goal!r}; allowed: {', '.join(ACHIEVED_GOALS)}"
            )
        if not 0 <= min_pose_confidence <= 1:
            raise ValueError(f"min_pose_confidence={min_pose_confidence!r}; allowed: [0, 1]")
        self.achieved_goal, self.image_obs = achieved_goal, bool(image_obs)
        self.min_conf = float(min_pose_confidence)
        self.estimator = (
            MarkerPoseEstimator(env.unwrapped.camera_calibration())
            if achieved_goal == "marker"
            else None
        )
        self.pose: np.ndarray | None = None
        self.confidence = 0.0

    def object_pose(self, obs: dict, info: dict) -> tuple[np.ndarray, float]:
        """(3,) pose and its confidence; updates the tracked estimate."""
        if self.estimator is None:
            self.pose, self.confidence = np.asarray(info["object_pose"], np.float64), 1.0
            return self.pose, 1.0
        est = self.estimator(torch.from_numpy(np.ascontiguousarray(obs["image"])))
        conf = float(est["confidence"])
        if conf >= self.min_conf or self.pose is None:
            self.pose = est["pose"].double().numpy()
            self.confidence = conf
        return self.pose, conf

    def __call__(self, obs: dict, info: dict) -> dict[str, np.ndarray]:
        pose, conf = self.object_pose(obs, info)
        return self.compose(
            obs["ee_pose"], obs["joint_pos"], obs["tactile"], pose, conf, obs["desired_goal"],
            image=obs.get("image"),
        )  # fmt: skip

    def compose(
        self, ee_pose, joint_pos, tactile, object_pose, confidence, desired_goal, image=None
    ) -> dict[str, np.ndarray]:
        """ee_pose (7,), joint_pos (7,), tactile (4, 4, 3), object_pose (3,), confidence,
        desired_goal (3,) [, image (64, 64, 3) uint8] -> the observation dict."""
        pose = np.asarray(object_pose, dtype=np.float64)
        tac = np.asarray(tactile, dtype=np.float32)
        vec = np.concatenate(
            [
                np.asarray(ee_pose, dtype=np.float64).reshape(7),
                np.asarray(joint_pos, dtype=np.float64).reshape(7),
                tac.reshape(48),
                [pose[0], pose[1], math.cos(pose[2]), math.sin(pose[2]), float(confidence)],
            ]
        ).astype(np.float32)
        out = {
            "observation": vec,
            "achieved_goal": pose.astype(np.float32),
            "desired_goal": np.asarray(desired_goal, dtype=np.float32).reshape(3),
        }
        if self.image_obs:
            if image is None:
                raise ValueError("image_obs=True needs the image of the observation")
            out["image"] = np.asarray(image, dtype=np.uint8)
            out["tactile"] = tac.reshape(4, 4, 3)
        return out


class TactilePushGoalEnv(gym.Env):
    """Goal-conditioned tactile pushing (see the module docstring).

    ``gymnasium.make("TactilePushGoal-v0", suite="reach", reward_type="sparse",
    achieved_goal="marker", image_obs=False, task_pool=None, task_offset=0,
    min_pose_confidence=0.3, **env_kwargs)``: ``env_kwargs`` are ``TactilePush-v0``'s
    (``scenario``, ``object_set``, ``friction_patch``, ``max_speed``, ``success_pos_tol``,
    ``success_yaw_tol``, ``render_mode``, ``render_size``, ``occlusion``, ``occlusion_steps``,
    ``occlusion_p``, ``occlusion_burst``), passed to the inner
    :class:`TactilePushEnv` with its defaults and checks; the rewards use its tolerances.
    """

    metadata: ClassVar[dict] = dict(TactilePushEnv.metadata)

    def __init__(
        self,
        suite: str = "reach",
        reward_type: str = "sparse",
        achieved_goal: str = "marker",
        image_obs: bool = False,
        task_pool: int | None = None,
        task_offset: int = 0,
        min_pose_confidence: float = MIN_POSE_CONFIDENCE,
        **env_kwargs,
    ):
        if reward_type not in REWARD_TYPES:
            raise ValueError(f"reward_type={reward_type!r}; allowed: {', '.join(REWARD_TYPES)}")
        if achieved_goal not in ACHIEVED_GOALS:
            raise ValueError(
                f"achieved_goal={achieved_goal!r}; allowed: {', '.join(ACHIEVED_GOALS)}"
            )
        if task_pool is not None and not (isinstance(task_pool, int) and task_pool >= 1):
            raise ValueError(f"task_pool={task_pool!r}; allowed: None or an integer >= 1")
        if not (isinstance(task_offset, int) and task_offset >= 0):
            raise ValueError(f"task_offset={task_offset!r}; allowed: an integer >= 0")
        base_args = list(inspect.signature(TactilePushEnv).parameters)
        unknown = sorted(set(env_kwargs) - set(base_args))
        if unknown:
            own = [a for a in inspect.signature(type(self)).parameters if a != "env_kwargs"]
            raise TypeError(
                f"TactilePushGoalEnv got unexpected keyword argument(s) {unknown}; allowed: "
                f"{', '.join(own)} and TactilePushEnv's {', '.join(base_args)}"
            )
        self.suite = get_suite(suite)
        self.inner = TactilePushEnv(**env_kwargs)
        scenario = self.inner.scenario
        if self.suite.scenario is not None and self.suite.scenario != scenario:
            raise ValueError(
                f"suite {self.suite.name!r} is for scenario {self.suite.scenario!r}, "
                f"got scenario={scenario!r}"
            )
        self.reward_type, self.achieved_goal_source = reward_type, achieved_goal
        self.image_obs, self.min_pose_confidence = bool(image_obs), float(min_pose_confidence)
        self.task_pool, self.task_offset = task_pool, task_offset
        self.render_mode = self.inner.render_mode
        (tx, ty) = scene.TABLE_HALF
        goal_box = spaces.Box(
            np.array([-tx, -ty, -math.pi], np.float32),
            np.array([tx, ty, math.pi], np.float32),
            (3,),
            np.float32,
        )
        obs_spaces: dict[str, spaces.Space] = {
            "observation": spaces.Box(-np.inf, np.inf, (OBS_SIZE,), np.float32),
            # The marker estimate can land a little off the table while the object is on it.
            "achieved_goal": spaces.Box(-np.inf, np.inf, (3,), np.float32),
            "desired_goal": goal_box,
        }
        if self.image_obs:
            obs_spaces["image"] = spaces.Box(0, 255, (IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
            obs_spaces["tactile"] = spaces.Box(-np.inf, np.inf, (4, 4, 3), np.float32)
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = self.inner.action_space
        self._tasks: dict[tuple[int, str | None], Task] = {}
        self.task: Task | None = None
        self.budget = 0
        self._steps = 0
        self._observer: GoalObservation | None = None
        self.raw_obs: dict | None = None  # the base env's last observation and info
        self.raw_info: dict | None = None

    @property
    def limits(self):
        return self.inner.limits

    @property
    def success_pos_tol(self) -> float:
        """m, the inner env's position tolerance of success (and of the sparse reward)."""
        return self.inner.success_pos_tol

    @property
    def success_yaw_tol(self) -> float:
        """deg, the inner env's yaw tolerance of success (and of the sparse reward)."""
        return self.inner.success_yaw_tol

    # ------------------------------------------------------------------ goal API
    def compute_reward(self, achieved_goal, desired_goal, info) -> np.ndarray:
        """(..., 3) goals -> (...) float32 rewards (``info`` is not used)."""
        return goal_reward(
            achieved_goal,
            desired_goal,
            self.reward_type,
            self.success_pos_tol,
            self.success_yaw_tol,
        )

    def compute_terminated(self, achieved_goal, desired_goal, info) -> np.ndarray:
        """(...) bool: the achieved goal is off the table."""
        ag = np.asarray(achieved_goal, dtype=np.float64)
        goal_errors(ag, desired_goal)  # shape check
        (tx, ty) = scene.TABLE_HALF
        return (np.abs(ag[..., 0]) > tx) | (np.abs(ag[..., 1]) > ty)

    def compute_truncated(self, achieved_goal, desired_goal, info) -> np.ndarray:
        """(...) bool, all False: truncation is the step budget's, not the goals'."""
        pos, _ = goal_errors(achieved_goal, desired_goal)
        return np.zeros(pos.shape, dtype=bool)

    # ------------------------------------------------------------------ gymnasium API
    def _sample(self, task_seed: int, patch: str | None) -> Task:
        key = (task_seed, patch)
        task = self._tasks.get(key)
        if task is None:
            task = self._sample_skipping(task_seed, patch)
            if self.task_pool is not None:
                self._tasks[key] = task
        return task

    def _sample_skipping(self, task_seed: int, patch: str | None) -> Task:
        """The suite's task of ``task_seed``; a seed whose sampling fails (no scripted push met
        the suite's bounds, or the sampled start is refused by the env, e.g. a fingertip start
        a rounding error outside the workspace) is replaced by derived seeds, deterministically."""
        errors = []
        for k in range(SEED_RETRIES):
            s = task_seed + k * 1_000_003
            try:
                return sample_task(self.inner, self.suite, s, friction_patch=patch)
            except (ValueError, RuntimeError) as e:
                errors.append(f"{s}: {e}")
        raise RuntimeError(
            f"suite {self.suite.name!r}: no task from seed {task_seed} or {SEED_RETRIES - 1} "
            f"derived seeds ({'; '.join(errors[-2:])})"
        )

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        direct = {k: v for k, v in options.items() if k not in TASK_OPTIONS}
        if direct:
            if "task_seed" in options:
                raise ValueError(
                    f"options {sorted(options)}: task_seed samples a task, the other keys give "
                    "one; pass either"
                )
            # A given start (e.g. Task.options of the benchmark): reset to exactly it.
            self.task = None
            self.budget = self.suite.budget or self.spec_max_steps()
            reset_seed = seed
            inner_opts = options
        else:
            if "task_seed" in options:
                task_seed = options["task_seed"]
                if not isinstance(task_seed, (int, np.integer)) or task_seed < 0:
                    raise ValueError(f"task_seed={task_seed!r}; allowed: an integer >= 0")
                task_seed = int(task_seed)
            elif self.task_pool is not None:
                task_seed = self.task_offset + int(self.np_random.integers(self.task_pool))
            else:
                task_seed = self.task_offset + int(self.np_random.integers(2**31 - 1))
            self.task = self._sample(task_seed, options.get("friction_patch"))
            self.budget = self.task.budget
            reset_seed = self.task.seed
            inner_opts = dict(self.task.options)
        obs, info = self.inner.reset(seed=reset_seed, options=inner_opts)
        self._observer = GoalObservation(
            self.inner, self.achieved_goal_source, self.image_obs, self.min_pose_confidence
        )
        self._steps = 0
        return self._finish(obs, info)

    def spec_max_steps(self) -> int:
        spec = getattr(self, "spec", None)
        return int(getattr(spec, "max_episode_steps", None) or 80)

    def _finish(self, obs: dict, info: dict) -> tuple[dict, dict]:
        self.raw_obs, self.raw_info = obs, info
        out = self._observer(obs, info)
        info = dict(info)
        info["pose_confidence"] = self._observer.confidence
        info["budget"] = self.budget
        info["task_seed"] = None if self.task is None else self.task.seed
        return out, info

    def step(self, action):
        obs, _, terminated, truncated, info = self.inner.step(action)
        self._steps += 1
        out, info = self._finish(obs, info)
        reward = float(self.compute_reward(out["achieved_goal"], out["desired_goal"], info))
        truncated = bool(truncated or self._steps >= self.budget)
        return out, reward, bool(terminated), truncated, info

    def render(self):
        return self.inner.render()

    def close(self):
        self.inner.close()
