"""``TactilePushEnv.oracle_rollout``: simulated outcomes of candidate action sequences.

The IK commands of every candidate are computed first (open loop, they do not depend on the
physics); the physics of all candidates runs in ``mujoco.rollout`` from the env's full state,
solver warm start included; the read-out per control step is the one of ``step`` (same
functions in ``envs.physics``), so the results are bit-identical to stepping the env.

For planners that do not see the true state (the vision-only brackets): ``state=`` rolls out
from another ``get_sim_state`` vector, ``object_states`` / ``with_objects`` read and replace
the active objects' free-joint state in such a vector, and ``carry_step`` simulates one
executed action from it (the env is restored exactly after each).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from typing import TYPE_CHECKING

import mujoco
import numpy as np
from mujoco import rollout

from envs import physics, sim_state

if TYPE_CHECKING:
    from envs.tactile_push import TactilePushEnv


def check_actions(actions) -> np.ndarray:
    """(K, H, 2) float64 actions clipped to [-1, 1]; ValueError for anything else."""
    arr = np.asarray(actions)
    if arr.dtype.kind not in "fiu" or arr.ndim != 3 or arr.shape[2] != 2 or arr.size == 0:
        raise ValueError(
            f"actions must be a numeric (K, H, 2) array, got shape {arr.shape} dtype {arr.dtype}"
        )
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError("actions must be finite (found NaN or inf)")
    return np.clip(arr, -1.0, 1.0)


def oracle_rollout(
    env: TactilePushEnv,
    actions,
    nthread: int | None = None,
    belief: dict | None = None,
    state=None,
) -> dict:
    """See ``TactilePushEnv.oracle_rollout``."""
    arr = check_actions(actions)
    with contextlib.ExitStack() as stack:
        if state is not None:
            stack.enter_context(in_state(env, state))
        if belief:
            stack.enter_context(env.scene.planning_belief(env.model, belief))
        return _rollout(env, arr, nthread)


@contextlib.contextmanager
def in_state(env: TactilePushEnv, state) -> Iterator[None]:
    """Inside the block the env is in ``state`` (a ``get_sim_state`` vector of this episode);
    on exit its own state is restored bit-exactly (``set_sim_state``), episode end included."""
    saved, ended = sim_state.get_state(env), env._ended
    sim_state.set_state(env, state)
    try:
        yield
    finally:
        sim_state.set_state(env, saved)
        env._ended = ended


def _free_joints(env: TactilePushEnv) -> list[tuple[int, int]]:
    """(qpos, qvel) addresses of the active objects' free joints, target first."""
    return [(env._obj[o].qadr, env._obj[o].dadr) for o in env._active]


def object_states(env: TactilePushEnv) -> np.ndarray:
    """(n_objects, 13) the active objects' free-joint state now: qpos (7), qvel (6)."""
    d = env.data
    return np.array([np.r_[d.qpos[q : q + 7], d.qvel[v : v + 6]] for q, v in _free_joints(env)])


def with_objects(env: TactilePushEnv, state, objects: np.ndarray) -> np.ndarray:
    """``state`` (a ``get_sim_state`` vector) with the active objects' free-joint state
    replaced by ``objects`` (n_objects, 13); the env is unchanged."""
    with in_state(env, state):
        d = env.data
        for (q, v), o in zip(_free_joints(env), np.asarray(objects, np.float64), strict=True):
            d.qpos[q : q + 7], d.qvel[v : v + 6] = o[:7], o[7:]
        mujoco.mj_forward(env.model, d)
        return sim_state.get_state(env)


def carry_step(
    env: TactilePushEnv, state, action, belief: dict | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """One control step of ``action`` (2,) from ``state``, simulated like ``step`` with the
    hidden settings of ``belief``: the active objects' free-joint state after it (n_objects,
    13) (after a simulator instability: their state in ``state``) and the (4, 4, 3) float32
    taxels it read (``obs["tactile"]``: the mean over its physics steps; zeros after an
    instability, as ``step`` reports them). The env is unchanged."""
    act = check_actions(np.asarray(action).reshape(1, 1, 2))[0, 0]
    with contextlib.ExitStack() as stack:
        stack.enter_context(in_state(env, state))
        if belief:
            stack.enter_context(env.scene.planning_belief(env.model, belief))
        before = object_states(env)
        env._advance(act)  # in_state restores the taxels and the error flag on exit
        objects = before if env._sim_error is not None else object_states(env)
        return objects, env._tactile.copy()


def _rollout(env: TactilePushEnv, arr: np.ndarray, nthread: int | None) -> dict:
    k_n, h_n = arr.shape[:2]
    n_sub = env._n_sub
    m, d = env.model, env.data
    lim = env.limits
    # 1. Open-loop IK: servo targets of every physics step of every candidate.
    ctrl = np.empty((k_n, h_n * n_sub, m.nu))
    for k in range(k_n):
        q_cmd, tip = env._q_cmd, env._tip_target
        for h in range(h_n):
            q_cmd, tip, seq = env._command(q_cmd, tip, arr[k, h])
            ctrl[k, h * n_sub : (h + 1) * n_sub] = seq
    # 2. Physics of all candidates in C, from the full state and warm start.
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    init = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, init, spec)
    nthread = nthread or min(8, os.cpu_count() or 1)
    if len(env._rollout_data) != nthread:
        env._rollout_data = [mujoco.MjData(m) for _ in range(nthread)]
    states, sensors = rollout.rollout(
        m,
        env._rollout_data,
        init[None],
        ctrl,
        initial_warmstart=d.qacc_warmstart[None].copy(),
        persistent_pool=False,
    )
    # 3. Per control step: the same read-out as step().
    out = {
        "object_pose": np.full((k_n, h_n, 3), np.nan),
        "tactile": np.full((k_n, h_n, 4, 4, 3), np.nan, np.float32),
        "ee_pose": np.full((k_n, h_n, 7), np.nan),
        "contact": np.zeros((k_n, h_n), bool),
        "slip": np.zeros((k_n, h_n), bool),
    }
    adr = env._taxel_adr
    taxels = sensors[:, :, adr : adr + 48].reshape(k_n, h_n, n_sub, 48)
    scratch = env._scratch
    a = env._obj[env._active[0]].qadr
    tip = env._tip_site
    bodies = env._frame_bodies()
    frames0 = physics.body_frames(d, bodies)
    for k in range(k_n):
        frames = frames0
        for h in range(h_n):
            end = states[k, (h + 1) * n_sub - 1]
            if not np.all(np.isfinite(states[k, h * n_sub : (h + 1) * n_sub])):
                break  # instability: NaN from here on for this candidate
            mujoco.mj_setState(m, scratch, end, spec)
            mujoco.mj_forward(m, scratch)
            # summed in substep order, like step(), so the mean is bit-identical
            acc = np.zeros(48)
            for i in range(n_sub):
                acc += taxels[k, h, i]
            grid = physics.taxel_grid(acc / n_sub)
            out["tactile"][k, h] = grid
            out["object_pose"][k, h] = physics.pose_from_qpos(scratch.qpos[a : a + 7])
            out["ee_pose"][k, h, :3] = scratch.site_xpos[tip]
            mujoco.mju_mat2Quat(out["ee_pose"][k, h, 3:], scratch.site_xmat[tip])
            contact = bool(grid[..., 0].sum() > lim.contact_threshold)
            out["contact"][k, h] = contact
            slip = physics.slip_speed(m, scratch, frames, env._pad_body, env._pad_geoms, lim.dt)
            out["slip"][k, h] = contact and slip > lim.slip_threshold
            frames = physics.body_frames(scratch, bodies)
    return out
