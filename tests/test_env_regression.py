"""Bit-exact regression of short seeded trajectories: refactors of envs/ must not change them.

The reference hashes were recorded before the scenario-registry refactor (``envs/scenarios``),
which kept both. The household one was re-recorded once, when the household scenario moved to
one pooled model with object slots (commit "household: one compiled model..."): the state vector
then holds six free bodies, and contact arithmetic differs in the last bits (see
tests/test_env_household.py for the physical equivalence checks).
Two hashes per scenario since the camera re-framing of issue 10: ``state`` (taxels, joints,
fingertip, goal, info poses, reward and the full simulator state after every step of a fixed
action sequence from ``reset(seed=0)``) and ``image`` (the camera frames). The state hashes were
split out of the old combined ones on the old camera (whose combined hash still matched) and did
not change with the new camera; only the image hashes were re-recorded.
"""

import hashlib

import numpy as np
import pytest

from envs.tactile_push import TactilePushEnv

ACTIONS = np.array([[1.0, 0.0], [0.8, 0.3], [1.0, -0.4], [0.2, 1.0], [-0.5, 0.5], [1.0, 1.0]])
REFERENCE = {
    "visually_identical": {
        "state": "b96a2a1d0820352bd4bd0b0f064f9180e4c423f9db63a707c14f1b9dbbea7645",
        "image": "25344f83c63364d32c748fef8d94513c9a72200035c14b77a8fd2e2b92aef766",
    },
    "household": {
        "state": "91cbeb46e51ee959523b059f4c371343da583062ec26ea9b5ddc5127c11218d1",
        "image": "104e705ecd9a7a970ae76ff822fe4fdf401a7aa302008d0c4091eb862cf57ca4",
    },
}


def trajectory_hashes(scenario: str, seed: int = 0) -> dict[str, str]:
    env = TactilePushEnv(scenario)
    state, image = hashlib.sha256(), hashlib.sha256()
    obs, info = env.reset(seed=seed)
    records = [(obs, info, 0.0)]
    for a in ACTIONS:
        obs, reward, _, _, info = env.step(a.astype(np.float32))
        records.append((obs, info, reward))
        state.update(np.ascontiguousarray(env.get_sim_state()).tobytes())
    for obs, info, reward in records:
        image.update(np.ascontiguousarray(obs["image"]).tobytes())
        for key in ("tactile", "joint_pos", "ee_pose", "desired_goal"):
            state.update(np.ascontiguousarray(obs[key]).tobytes())
        state.update(np.ascontiguousarray(info["object_poses"], dtype=np.float64).tobytes())
        state.update(repr((info["objects"], info["contact"], info["slip"], reward)).encode())
    env.close()
    return {"state": state.hexdigest(), "image": image.hexdigest()}


@pytest.mark.parametrize("scenario", sorted(REFERENCE))
def test_seed0_trajectory_is_bit_identical(scenario):
    assert trajectory_hashes(scenario) == REFERENCE[scenario]
