"""The bit-exact state vector of ``TactilePushEnv`` (``get_sim_state`` / ``set_sim_state``).

Layout: [version, the scenario's state code (e.g. the friction patch index; -1: none), number
of active objects, active object indices (6, -1 padded), commanded joint positions (7),
fingertip target (3), goal (3), slip speed, last tactile reading (48)] + MuJoCo's
``mjSTATE_INTEGRATION`` state (time, qpos, qvel, act, plugin state, controls, applied forces,
mocap, solver warm start).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import mujoco
import numpy as np

from envs import catalog as cat

if TYPE_CHECKING:
    from envs.tactile_push import TactilePushEnv

STATE_VERSION = 1
MAX_OBJECTS = cat.CLUSTER_SIZE[1]
HEADER_SIZE = 3 + MAX_OBJECTS + 7 + 3 + 3 + 1 + 48


def get_state(env: TactilePushEnv) -> np.ndarray:
    """Everything a step of ``env`` depends on, as one float64 vector (layout above)."""
    head = np.full(HEADER_SIZE, -1.0)
    head[0] = STATE_VERSION
    head[1] = env.scene.state_code()
    head[2] = len(env._active)
    for i, oid in enumerate(env._active):
        head[3 + i] = env.object_ids.index(oid)
    k = 3 + MAX_OBJECTS
    head[k : k + 7] = env._q_cmd
    head[k + 7 : k + 10] = env._tip_target
    head[k + 10 : k + 13] = env._goal
    head[k + 13] = env._slip_speed
    head[k + 14 :] = env._tactile.reshape(-1)
    phys = np.empty(env._nphys)
    mujoco.mj_getState(env.model, env.data, phys, env._state_spec)
    return np.concatenate([head, phys])


def set_state(env: TactilePushEnv, state) -> None:
    """Restore ``env`` to a vector from :func:`get_state` of an env with the same scenario."""
    state = np.asarray(state, dtype=np.float64)
    if state.ndim != 1 or state.size <= HEADER_SIZE or state[0] != STATE_VERSION:
        raise ValueError(
            f"state must be a 1-D vector of version {STATE_VERSION} from get_sim_state() "
            f"of a {env.scenario!r} env, got shape {state.shape}"
        )
    head, phys = state[:HEADER_SIZE], state[HEADER_SIZE:]
    n_act = int(head[2])
    idx = [int(i) for i in head[3 : 3 + n_act]]
    if not 1 <= n_act <= MAX_OBJECTS or any(not 0 <= i < len(env.object_ids) for i in idx):
        raise ValueError(
            f"state names objects {idx}, invalid for scenario {env.scenario!r}: pass a "
            f"vector from get_sim_state() of a {env.scenario!r} env"
        )
    active = [env.object_ids[i] for i in idx]
    env.scene.check_active(active)
    env._use(active)
    if phys.shape != (env._nphys,):
        raise ValueError(
            f"state must come from get_sim_state() of a {env.scenario!r} env: the physics "
            f"part has {phys.size} values, objects {active} need {env._nphys}"
        )
    env.scene.restore_state_code(head[1])
    env.scene.configure(env.model)
    k = 3 + MAX_OBJECTS
    env._q_cmd = head[k : k + 7].copy()
    env._tip_target = head[k + 7 : k + 10].copy()
    env._goal = head[k + 10 : k + 13].copy()
    env._slip_speed = float(head[k + 13])
    env._tactile = head[k + 14 :].reshape(4, 4, 3).astype(np.float32)
    mujoco.mj_setState(env.model, env.data, phys, env._state_spec)
    mujoco.mj_forward(env.model, env.data)
    env._sim_error = None
    env._has_reset = True
    env._ended = None
