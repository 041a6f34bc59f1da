"""The shipped dynamics heads (checkpoints/heads/<name>/, the `vision`, `svg` and `spots` MPC
arms): each loads with its integrity checks, carries its provenance, names the shipped world
model it read by checkpoint_id, and reproduces its recorded outputs on its held-out states."""

from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks.arms import HEAD_ARMS, head_arm
from controller.dynamics import RUNGS
from worldmodel.checkpoint import read_meta
from worldmodel.models.dynamics import load_dynamics

ROOT = Path(__file__).resolve().parents[1] / "checkpoints"
NAMES = sorted({v[0] for v in HEAD_ARMS.values()})


def test_every_head_arm_has_its_shipped_head_and_the_heads_are_small():
    assert NAMES == ["spots", "svg", "vision"]
    for arm in HEAD_ARMS:
        assert (head_arm(arm)[0] / "model.safetensors").is_file(), arm
    total = sum(p.stat().st_size for p in (ROOT / "heads").rglob("*") if p.is_file())
    assert total <= 12 * 2**20


@pytest.mark.parametrize("name", NAMES)
def test_shipped_head_provenance_and_world_models(name):
    model, meta = load_dynamics(ROOT / "heads" / name)  # checks the weights' sha256
    extra = meta["extra"]
    assert extra["rung"] == name and model.config.blocks == RUNGS[name]
    for key in ("command", "code_version", "time", "data", "fit", "history", "val_scores"):
        assert extra[key], key
    assert all(len(f["sha256"]) == 64 for f in extra["data"])
    assert extra["train_wall_s"] > 0
    for wm, rec in extra["world_models"].items():  # the belief it was trained on is shipped
        assert read_meta(ROOT / rec["checkpoint"])["checkpoint_id"] == rec["checkpoint_id"], wm
    assert set(extra["world_models"]) == {b.split(":")[1] for b in model.config.blocks
                                          if b.startswith("belief:")}  # fmt: skip


# The head is a few MLP layers in float32: its outputs on the stored inputs differ across CPU
# kernels only in the last bits (measured 0 on this Xeon between ATen default and AVX-512);
# the tolerance, 1e-5 m / rad absolute (0.1% of a typical 1 cm change), leaves a margin of 100.
@pytest.mark.numerics
@pytest.mark.parametrize("name", NAMES)
def test_shipped_head_reproduces_its_recorded_outputs(name):
    model, _ = load_dynamics(ROOT / "heads" / name)
    with np.load(ROOT / "heads" / name / "reproduce.npz") as r:
        for i in range(len(r["states"])):
            mean, _ = model.predict(torch.from_numpy(r["features"][i]),
                                    torch.from_numpy(r["actions"][i]))  # fmt: skip
            np.testing.assert_allclose(mean.numpy(), r["predicted"][i], rtol=0, atol=1e-5)
        # and the recorded error of those predictions against the simulator's outcomes
        err = np.linalg.norm(r["predicted"][:, :, -1, :2] - r["targets"][:, :, -1, :2], axis=-1)
        still = np.linalg.norm(r["targets"][:, :, -1, :2], axis=-1)
        assert err.mean() < 0.6 * still.mean()  # far better than "the box stands still"
