"""Bit-exact regression of short seeded trajectories: refactors of envs/ must not change them.

The reference hashes were recorded before the scenario-registry refactor (``envs/scenarios``),
which kept both. The household one was re-recorded once, when the household scenario moved to
one pooled model with object slots (commit "household: one compiled model..."): the state vector
then holds six free bodies, and contact arithmetic differs in the last bits (see
tests/test_env_household.py for the physical equivalence checks).
They cover the observation (image, taxels, joints, fingertip, goal), the info poses, the reward
and the full simulator state after every step of a fixed action sequence from ``reset(seed=0)``.
"""

import hashlib

import numpy as np
import pytest

from envs.tactile_push import TactilePushEnv

ACTIONS = np.array([[1.0, 0.0], [0.8, 0.3], [1.0, -0.4], [0.2, 1.0], [-0.5, 0.5], [1.0, 1.0]])
REFERENCE = {
    "visually_identical": "92346a3ab6a1dad3fed254764f55658be346db2daff72562ea5cd64e4ebb1876",
    "household": "5c25216e3d5c4456c9ff266b54cc04a5b23e11431aa1d1cad8fd9f1527942e6e",
}


def trajectory_hash(scenario: str, seed: int = 0) -> str:
    env = TactilePushEnv(scenario)
    h = hashlib.sha256()
    obs, info = env.reset(seed=seed)
    records = [(obs, info, 0.0)]
    for a in ACTIONS:
        obs, reward, _, _, info = env.step(a.astype(np.float32))
        records.append((obs, info, reward))
        h.update(np.ascontiguousarray(env.get_sim_state()).tobytes())
    for obs, info, reward in records:
        for key in ("image", "tactile", "joint_pos", "ee_pose", "desired_goal"):
            h.update(np.ascontiguousarray(obs[key]).tobytes())
        h.update(np.ascontiguousarray(info["object_poses"], dtype=np.float64).tobytes())
        h.update(repr((info["objects"], info["contact"], info["slip"], reward)).encode())
    env.close()
    return h.hexdigest()


@pytest.mark.parametrize("scenario", sorted(REFERENCE))
def test_seed0_trajectory_is_bit_identical(scenario):
    assert trajectory_hash(scenario) == REFERENCE[scenario]
