"""Counterfactual branches of a trial: their bounds (:class:`BranchProtocol`) and action
sequences (:func:`branch_actions`); ``envs.collection.episodes`` rolls them out."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BranchProtocol:
    """Counterfactual branches (issue 10): at each frame of ``starts`` of a trial, ``n`` other
    action sequences of ``horizon`` steps are rolled out from the simulator's state there
    (``TactilePushEnv.oracle_rollout``, bit-identical to stepping; the trial itself is
    unchanged). A branch is the trial's own next actions plus noise like a sampling planner's
    candidates: a std per branch drawn from ``noise`` (action units), each draw held for
    ``hold`` steps (drawn per branch), clipped to [-1, 1]. ``n = 0``: no branches."""

    n: int = 0
    horizon: int = 10
    starts: tuple[int, ...] = (1, 3, 5, 7, 9)
    noise: tuple[float, float] = (0.1, 0.8)
    hold: tuple[int, int] = (1, 3)

    def __post_init__(self) -> None:
        if not isinstance(self.n, int) or self.n < 0:
            raise ValueError(f"branches must be an integer >= 0, got {self.n!r}")
        if not isinstance(self.horizon, int) or self.horizon < 1:
            raise ValueError(f"branch horizon must be an integer >= 1, got {self.horizon!r}")
        st = self.starts
        if (
            not st
            or any(not isinstance(b, int) or b < 0 for b in st)
            or list(st) != sorted(set(st))
        ):
            raise ValueError(
                f"branch starts must be distinct increasing integers >= 0, got {list(st)}"
            )
        lo, hi = self.noise
        if not 0 <= lo <= hi <= 2:
            raise ValueError(f"branch noise must satisfy 0 <= low <= high <= 2, got {(lo, hi)}")
        lo, hi = self.hold
        if not (isinstance(lo, int) and isinstance(hi, int) and 1 <= lo <= hi):
            raise ValueError(f"branch hold must be integers 1 <= low <= high, got {(lo, hi)}")

    def check_frames(self, frames: int) -> None:
        if self.n and self.starts[-1] + self.horizon >= frames:
            raise ValueError(
                f"branch starts {list(self.starts)} with horizon {self.horizon} need trials of "
                f"more than {self.starts[-1] + self.horizon} frames, got {frames}"
            )


def branch_actions(rng: np.random.Generator, base: np.ndarray, cfg: BranchProtocol) -> np.ndarray:
    """(n, H, 2) float32 branch actions around ``base (H, 2)``, the trial's own next actions."""
    h = base.shape[0]
    out = np.empty((cfg.n, h, 2))
    for k in range(cfg.n):
        std = rng.uniform(*cfg.noise)
        hold = int(rng.integers(cfg.hold[0], cfg.hold[1] + 1))
        knots = rng.standard_normal((-(-h // hold), 2)).repeat(hold, axis=0)[:h]
        out[k] = base + std * knots
    return np.clip(out, -1.0, 1.0).astype(np.float32)
