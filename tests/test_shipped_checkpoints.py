"""The shipped world-model checkpoints (checkpoints/svg, spots, actp): each loads with its
integrity checks, carries its provenance, and reproduces its recorded figures on the reproduce
set collected afresh (``benchmarks.ship_checkpoints.REPRODUCE``) within
``benchmarks.ship_checkpoints.TOLERANCE``."""

import json
from pathlib import Path

import pytest

from benchmarks.ship_checkpoints import (
    NAMES,
    TOLERANCE,
    collect_reproduce_set,
    figures,
    within_tolerance,
)
from core.io import sha256_file
from worldmodel import checkpoint

ROOT = Path(__file__).resolve().parents[1] / "checkpoints"


@pytest.fixture(scope="module")
def reproduce_set(tmp_path_factory):
    return collect_reproduce_set(tmp_path_factory.mktemp("reproduce"))


def test_checkpoints_are_small_and_complete():
    total = 0
    for name in NAMES:
        d = ROOT / name
        files = sorted(p.name for p in d.iterdir())
        assert files == ["config.json", "history.csv", "model.safetensors", "provenance.json"]
        total += sum(p.stat().st_size for p in d.iterdir())
    assert total <= 20 * 2**20  # the budget: <= 20 MB in all


# TOLERANCE (2 % + 1e-4 per figure) is the shipped provenance's own. Measured across CPU
# kernels (docs/experiments/2026-12-18-cross-cpu-tolerances.md: ATen default / avx2, numpy
# without AVX-512 / AVX2, OpenBLAS Haswell / Nehalem, MKL AVX2 / SSE4.2, oneDNN AVX2 / SSE4.1):
# the reproduce set collects to the same figures within 1.6e-7 relative (the box pushes of
# visually_identical do not amplify last bits), so the tolerance covers the CPU with a margin
# of 1e5.
@pytest.mark.numerics
@pytest.mark.parametrize("name", NAMES)
def test_shipped_checkpoint_reproduces_its_recorded_figures(name, reproduce_set):
    d = ROOT / name
    prov = json.loads((d / "provenance.json").read_text())
    model, _, meta = checkpoint.load(d)  # verifies the config checksum and weights' sha256
    assert meta["model"] == prov["model"] == name
    for f, digest in prov["files"].items():
        assert sha256_file(d / f) == digest
    for key in ("command", "training_command", "git_commit", "trained_until", "data"):
        assert prov[key], key
    assert prov["data"]["data_seed"] == 0 and prov["training"]["seconds"] > 0
    assert prov["reproduce"]["tolerance"] == TOLERANCE
    if name != "actp":
        assert model.predicts_images
    assert model.predicts_pose_change
    got = figures(d, reproduce_set, threads=1)
    want = prov["reproduce"]["figures"]
    assert set(got) == set(want)
    bad = {k: (got[k], v) for k, v in want.items() if not within_tolerance(got[k], v)}
    assert not bad, f"{name}: figures off their recorded values (got, recorded): {bad}"
