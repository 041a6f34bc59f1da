"""The shipped world-model checkpoints (checkpoints/svg, spots, actp): each loads with its
integrity checks, carries its provenance, and reproduces its recorded figures on the reproduce
set collected afresh (``benchmarks.ship_checkpoints.REPRODUCE``) within
``benchmarks.ship_checkpoints.TOLERANCE``. The checks are ``folder_problems`` and
``shipped_problems``, which tests/test_household_pipeline.py applies to checkpoints/household."""

from pathlib import Path

import pytest

from benchmarks.ship_checkpoints import (
    BOX,
    NAMES,
    collect_reproduce_set,
    folder_problems,
    shipped_problems,
)

ROOT = Path(__file__).resolve().parents[1] / "checkpoints"


@pytest.fixture(scope="module")
def reproduce_set(tmp_path_factory):
    return collect_reproduce_set(tmp_path_factory.mktemp("reproduce"), BOX)


def test_checkpoints_are_small_and_complete():
    assert BOX.budget_bytes == 20 * 2**20  # the budget: <= 20 MB in all
    assert folder_problems(ROOT, NAMES, BOX) == []


# TOLERANCE (2 % + 1e-4 per figure) is the shipped provenance's own. Measured across CPU
# kernels (docs/experiments/2026-12-18-cross-cpu-tolerances.md: ATen default / avx2, numpy
# without AVX-512 / AVX2, OpenBLAS Haswell / Nehalem, MKL AVX2 / SSE4.2, oneDNN AVX2 / SSE4.1):
# the reproduce set collects to the same figures within 1.6e-7 relative (the box pushes of
# visually_identical do not amplify last bits), so the tolerance covers the CPU with a margin
# of 1e5.
@pytest.mark.numerics
@pytest.mark.parametrize("name", NAMES)
def test_shipped_checkpoint_reproduces_its_recorded_figures(name, reproduce_set):
    assert shipped_problems(ROOT / name, name, reproduce_set, BOX) == []
