"""Running episodes in the simulator: one env per worker process, a push with its branch
rollouts (:func:`run_push`), retries of rejected draws (:func:`make_episode`) and the picklable
episode source of the shard writer (:class:`EpisodeMaker`)."""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np

from envs import ENV_ID
from envs.collection.branches import BranchProtocol, branch_actions
from envs.collection.config import CollectSpec, seed_sequence
from envs.collection.planning import episode_plan, trial_kind

_ENVS: dict[tuple, Any] = {}


def get_env(spec: CollectSpec) -> Any:
    """One env per (process, configuration): workers build theirs after the fork."""
    key = (os.getpid(), *sorted(spec.env_kwargs.items()))
    env = _ENVS.get(key)
    if env is None:
        env = gym.make(ENV_ID, **spec.env_kwargs).unwrapped
        _ENVS[key] = env
    return env


class EpisodeRejected(Exception):
    """The simulation ended the trial early; the episode is drawn again (next attempt)."""


def branch_rollouts(env: Any, base: np.ndarray, rng: np.random.Generator, cfg: BranchProtocol):
    """Branch arrays of one branch point from the env's current state (left unchanged)."""
    acts = branch_actions(rng, base, cfg)
    r = env.oracle_rollout(acts, nthread=1)
    if not np.all(np.isfinite(r["object_pose"])):
        raise EpisodeRejected("simulator instability in a branch rollout")
    return {
        "branch_action": acts,
        "branch_ee_pose": r["ee_pose"],
        "branch_object_pose": r["object_pose"],
        "branch_tactile": r["tactile"],
        "branch_contact": r["contact"],
    }


def run_push(
    env: Any,
    options: dict,
    push: dict,
    env_seed: int,
    frames: int,
    branches: BranchProtocol | None = None,
    branch_rng: np.random.Generator | None = None,
    occluded: bool = False,
) -> dict[str, np.ndarray]:
    """Reset with ``options`` and apply the push for frames - 1 steps: its action sequence
    ``push["_actions"]`` (T - 1, 2) when it has one, else the constant ``push["action"]``.
    With ``branches.n > 0`` also the ``branch_*`` arrays (see :class:`BranchProtocol`),
    their noise drawn from ``branch_rng``. ``occluded``: also the per-frame ``occluded`` mask
    (``info["occluded"]``; an env without occlusion records none, as before the option)."""
    try:
        obs, info = env.reset(seed=env_seed, options=options)
    except (RuntimeError, ValueError) as e:  # e.g. a cluster that does not fit around the push
        raise EpisodeRejected(f"reset refused: {e}") from None
    if "_actions" in push:
        actions = np.asarray(push["_actions"], dtype=np.float32)
    else:
        actions = np.tile(np.asarray(push["action"], dtype=np.float32), (frames - 1, 1))
    rec: dict[str, list] = {
        k: []
        for k in ("image", "tactile", "joint_pos", "ee_pose", "object_pose", "contact", "slip")
    }
    if occluded:
        rec["occluded"] = []

    def record(obs: dict, info: dict) -> None:
        for k in ("image", "tactile", "joint_pos", "ee_pose"):
            rec[k].append(obs[k])
        rec["object_pose"].append(info["object_poses"])
        rec["contact"].append(bool(info["contact"]))
        rec["slip"].append(bool(info["slip"]))
        if occluded:
            rec["occluded"].append(bool(info["occluded"]))

    record(obs, info)
    starts = branches.starts if branches is not None and branches.n else ()
    branch: list[dict] = []
    for t in range(frames - 1):
        if t in starts:
            branch.append(
                branch_rollouts(env, actions[t : t + branches.horizon], branch_rng, branches)
            )
        obs, _, terminated, truncated, info = env.step(actions[t])
        if "sim_error" in info or truncated:
            raise EpisodeRejected(f"simulator error at step {t}: {info.get('sim_error')}")
        if terminated:
            raise EpisodeRejected(f"target left the table at step {t}")
        record(obs, info)
    arrays = {k: np.stack(v) for k, v in rec.items()}
    arrays["action"] = np.zeros((frames, 2), np.float32)
    arrays["action"][:-1] = actions
    if branch:
        arrays["branch_start"] = np.asarray(starts, np.int64)
        for k in branch[0]:
            arrays[k] = np.stack([b[k] for b in branch])
    arrays["_info"] = info  # the last info: objects / patch / target names
    return arrays


def make_episode(spec: CollectSpec, i: int) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Episode i of the split: arrays in the dataset schema and its attributes."""
    env = get_env(spec)
    reasons = []
    for attempt in range(spec.protocol.max_attempts):
        options, push, env_seed = episode_plan(spec, i, attempt)
        kind, group = trial_kind(spec, i)
        # Its own stream, so the trial's draws are the same with or without branches; the
        # members of a group (same push, mirrored patches) share their branches' actions.
        key = (
            (spec.split + ":branch-groups", group) if group >= 0 else (spec.split + ":branches", i)
        )
        branch_rng = np.random.default_rng(seed_sequence(spec.seed, spec.scenario, *key, attempt))
        try:
            arrays = run_push(
                env,
                options,
                push,
                env_seed,
                spec.protocol.frames,
                spec.branches,
                branch_rng,
                occluded=spec.occlusion.mode != "none",
            )
        except EpisodeRejected as e:
            if group >= 0:  # all members of a group must share one push: never re-draw
                what = "edge_case" if spec.split == "edge_case" else "mirrored"
                raise RuntimeError(
                    f"{what} episode {i} (group {group}): {e}; change --seed"
                ) from None
            reasons.append(str(e))
            continue
        info = arrays.pop("_info")
        attrs = {
            "seed": env_seed,
            "attempt": attempt,
            "friction_patch": info.get("friction_patch", ""),
            "objects": list(info.get("objects", [])),
            "target": info.get("target", ""),
            "push": {k: v for k, v in push.items() if k != "_actions"},
            "contact_frames": int(arrays["contact"].sum()),
            "protocol": kind,
            "group": group,
        }
        return arrays, attrs
    raise RuntimeError(
        f"episode {i} of {spec.scenario}/{spec.split}: no valid push in "
        f"{spec.protocol.max_attempts} attempts ({'; '.join(reasons)})"
    )


class EpisodeMaker:
    """Picklable episode source for the shard writer: episode i -> (arrays, attrs)."""

    def __init__(self, spec: CollectSpec):
        self.spec = spec

    def __call__(self, i: int) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        return make_episode(self.spec, i)
