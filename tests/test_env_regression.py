"""Seeded push trajectories of both scenarios: bit-exact determinism on this machine, and a
stored reference of their numbers that must hold on any x86 CPU within measured tolerances.

A trajectory: ``reset(seed)``, then ``STEPS`` steps of one fixed action (``RUNS``: the fingertip
driven straight at the target object, so the first steps are free motion and the rest push it,
with contact and slip). Recorded after every step: object poses, fingertip pose, joint
positions, taxel sums (N per axis), reward, the mean image intensity, contact and slip flags.

Bit-exactness is only promised between two runs on the same machine: numpy, OpenBLAS, MKL and
torch pick SIMD kernels for the CPU at run time, and MuJoCo carries their last-bit differences
through the trajectory (the old test compared sha256 hashes recorded on an Intel Xeon and failed
on an AMD EPYC). So ``test_same_seed_is_bit_identical`` compares two runs in this process, bit
for bit (images and the full simulator state included), and
``test_trajectory_matches_the_reference`` compares with ``tests/data/push_trajectories.json``
within ``TOLERANCE`` (measured across kernels, see its comment).

The household reference pushes the cracker box (seed 3), not seed 0's bowl: a pushed round
object (the bowl, the master chef can) turns last-bit differences into millimetres within one
control step of the first contact (measured: 1e-16 m before contact, 0.9 mm one step after,
2 cm at step 16 with OpenBLAS' Nehalem kernels), so its trajectory is no cross-CPU reference;
its determinism on one machine is still tested bit for bit (seed 0).

After a deliberate change of the physics, rewrite the reference (and say why in the commit):
``python tests/test_env_regression.py``.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from envs.tactile_push import TactilePushEnv

pytestmark = pytest.mark.numerics

REFERENCE = Path(__file__).parent / "data" / "push_trajectories.json"
STEPS = 24
# (scenario, seed) -> the action: the unit vector from the fingertip to the target at reset,
# rounded. First contact at step 16 (box), 8 (bowl, five objects beside it), 10 (cracker box).
RUNS = {
    ("visually_identical", 0): (0.80, 0.59),
    ("household", 0): (0.43, 0.90),
    ("household", 3): (0.67, -0.74),
}
DETERMINISM = [("visually_identical", 0), ("household", 0)]
REFERENCED = [("visually_identical", 0), ("household", 3)]
FLAGS = ("contact", "slip")
# |got - reference| <= TOLERANCE[field], over all records. Measured (docs/experiments/
# 2026-12-18-cross-cpu-tolerances.md): across ATen default / avx2 / avx512, numpy with its
# AVX-512 (and AVX2) dispatch off, OpenBLAS Haswell (what an AMD EPYC gets) / Nehalem, MKL
# AVX2 / SSE4.2 and oneDNN AVX2 / SSE4.1 kernels, and combinations, the largest differences
# from the Intel Xeon's (AVX-512) values were 8.9e-15 (object poses, m / rad), 8.9e-16
# (fingertip pose), 2.2e-15 (joints, rad), 1.7e-14 (reward), 0 (taxel sums: float32 taxels;
# mean image intensity: llvmpipe 256 / 128 bit and softpipe render the same bytes). The
# tolerances leave 1e5 or more of margin for other CPUs and libm builds and still fail on any
# change of the physics (a 1 um shift of the box is 1e-6).
TOLERANCE = {
    "object_poses": 1e-9,
    "ee_pose": 1e-9,
    "joint_pos": 1e-9,
    "reward": 1e-9,
    "taxel_sum": 1e-5,
    "image_mean": 0.05,
}


def trajectory(scenario: str, seed: int, env: TactilePushEnv | None = None) -> dict:
    """The push trajectory ``RUNS[(scenario, seed)]`` (in ``env`` if given): per field an array
    over the ``STEPS + 1`` records (reset first), plus ``image`` (STEPS + 1, 64, 64, 3) uint8
    and ``sim_state`` (STEPS, D) float64 for the bit-exact comparison."""
    own = env is None
    env = TactilePushEnv(scenario) if own else env
    try:
        obs, info = env.reset(seed=seed)
        rows = [(obs, info, 0.0)]
        states = []
        action = np.array(RUNS[(scenario, seed)], dtype=np.float32)
        for _ in range(STEPS):
            obs, reward, term, trunc, info = env.step(action)
            assert not (term or trunc), f"{scenario}: the episode ended early ({info})"
            rows.append((obs, info, reward))
            states.append(np.array(env.get_sim_state(), copy=True))
    finally:
        if own:
            env.close()
    images = np.array([o["image"] for o, _, _ in rows])
    return {
        "objects": np.array([list(i["objects"]) for _, i, _ in rows]),
        "object_poses": np.array([i["object_poses"] for _, i, _ in rows], dtype=np.float64),
        "ee_pose": np.array([o["ee_pose"] for o, _, _ in rows]),
        "joint_pos": np.array([o["joint_pos"] for o, _, _ in rows]),
        "taxel_sum": np.array([o["tactile"].reshape(-1, 3).sum(0) for o, _, _ in rows], float),
        "reward": np.array([r for _, _, r in rows]),
        "image_mean": images.reshape(len(rows), -1).mean(1),
        "contact": np.array([i["contact"] for _, i, _ in rows]),
        "slip": np.array([i["slip"] for _, i, _ in rows]),
        "image": images,
        "sim_state": np.array(states),
    }


def _env(request, scenario: str) -> TactilePushEnv:
    return request.getfixturevalue("vi_env" if scenario == "visually_identical" else "hh_env")


@pytest.mark.parametrize("scenario,seed", DETERMINISM)
def test_same_seed_is_bit_identical(scenario, seed, request):
    """A fresh env and a reused one that ran another episode first give the same trajectory,
    bit for bit: every observation (images included), info field, reward and sim state."""
    first = trajectory(scenario, seed)
    env = _env(request, scenario)
    env.reset(seed=seed + 5)
    env.step(np.array([-0.3, 0.7], dtype=np.float32))
    second = trajectory(scenario, seed, env)
    assert first["contact"].sum() >= 6, "the push must make contact"
    assert first.keys() == second.keys()
    for key in first:
        assert first[key].dtype == second[key].dtype, key
        assert np.array_equal(first[key], second[key]), f"{scenario}: {key} differs between runs"


@pytest.mark.parametrize("scenario,seed", REFERENCED)
def test_trajectory_matches_the_reference(scenario, seed, request):
    got = trajectory(scenario, seed, _env(request, scenario))
    want = json.loads(REFERENCE.read_text())[f"{scenario}/{seed}"]
    assert want["action"] == list(RUNS[(scenario, seed)]) and want["steps"] == STEPS
    assert all(row == want["objects"] for row in got["objects"].tolist())
    assert got["contact"].sum() >= 6, "the push must make contact"
    for key, tol in TOLERANCE.items():
        err = float(np.abs(got[key] - np.array(want[key])).max())
        assert err <= tol, f"{scenario}/{seed}: {key} off the reference by {err:.3g} (> {tol})"
    for key in FLAGS:
        # A flag flips where its quantity crosses its threshold: allow one record (measured:
        # no flip; a small slip speed near slip_threshold could flip on another CPU).
        flips = int((got[key] != np.array(want[key])).sum())
        assert flips <= 1, f"{scenario}/{seed}: {key} differs from the reference at {flips} records"


def write_reference(path: Path = REFERENCE) -> None:
    """Record the referenced trajectories' numbers into ``path``."""
    data = {}
    for scenario, seed in REFERENCED:
        t = trajectory(scenario, seed)
        rec = {"action": list(RUNS[(scenario, seed)]), "steps": STEPS}
        rec["objects"] = t["objects"][0].tolist()  # the same in every record
        for key in (*TOLERANCE, *FLAGS):
            rec[key] = t[key].tolist()
        data[f"{scenario}/{seed}"] = rec
    runs = [
        f'  "{run}": {{\n' + ",\n".join(f'    "{k}": {json.dumps(v)}' for k, v in rec.items())
        for run, rec in data.items()
    ]  # one line per field: reviewable diffs
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("{\n" + "\n  },\n".join(runs) + "\n  }\n}\n")


if __name__ == "__main__":
    write_reference()
