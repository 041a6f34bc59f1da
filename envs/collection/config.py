"""What a collection is: scenarios and their splits, preset sizes, the push kinds and mixes, the
picklable per-split spec (:class:`CollectSpec`) and the per-episode seeds."""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.patches import FRICTION_PATCHES, SEEN_PATCHES, UNSEEN_PATCHES
from envs.collection.branches import BranchProtocol
from envs.collection.protocols import PushProtocol, VariedProtocol
from envs.occlusion import OcclusionConfig

SCENARIO_SPLITS: dict[str, tuple[str, ...]] = {
    "visually_identical": ("train", "test_seen", "test_unseen", "edge_case"),
    "household": ("train", "test_seen", "test_unseen"),
}
# Episodes per split; for edge_case the number of repeats (each = one push per corner patch).
PRESETS: dict[str, dict[str, dict[str, int]]] = {
    "paper": {
        "visually_identical": {"train": 1000, "test_seen": 50, "test_unseen": 550, "edge_case": 10},
        "household": {"train": 5000, "test_seen": 250, "test_unseen": 250},
    },
    "small": {
        "visually_identical": {"train": 200, "test_seen": 20, "test_unseen": 40, "edge_case": 2},
        "household": {"train": 200, "test_seen": 20, "test_unseen": 20},
    },
    # data for control (issue 10): >= 1,000 visually identical trials, protocol "mixed"
    "control": {
        "visually_identical": {
            "train": 1000,
            "test_seen": 100,
            "test_unseen": 200,
            "edge_case": 10,
        },
    },
}
PRESET_KINDS = {"control": "mixed"}  # a preset's default --protocol (others: straight)

PUSH_KINDS = ("straight", "varied", "exploratory", "mirrored", "mixed", "mixed_exploratory")
# Mirrored pairs (l/r = +y/-y of the object frame, i.e. mirror images about the push axis), per
# patch pool: seen splits pair seen patches, test_unseen the unseen corners (no leak into train).
MIRROR_PAIRS: dict[str, tuple[tuple[str, str], ...]] = {
    "seen": (("edge_l", "edge_r"), ("center", "none")),
    "unseen": (("corner_fl", "corner_fr"), ("corner_bl", "corner_br")),
}
# The kinds of the blocks of two trials of each mixed protocol and their weights. "mixed" is the
# control preset's (the data of the shipped checkpoints); "mixed_exploratory" adds exploratory
# blocks (issue 10's action-sensitivity experiment). Both draw a block's kind from one seed
# stream (split + ":mixed"), so the two differ only in the kinds drawn.
MIXES: dict[str, dict[str, float]] = {
    "mixed": {"straight": 0.3, "varied": 0.3, "mirrored": 0.4},
    "mixed_exploratory": {"straight": 0.2, "varied": 0.2, "exploratory": 0.2, "mirrored": 0.4},
}


def uses_exploratory(kind: str) -> bool:
    """Whether protocol ``kind`` collects exploratory pushes."""
    return kind == "exploratory" or MIXES.get(kind, {}).get("exploratory", 0) > 0


@dataclass(frozen=True)
class CollectSpec:
    """Everything a worker needs to produce episode i of one split (picklable)."""

    scenario: str
    split: str
    seed: int
    protocol: PushProtocol
    kind: str = "straight"
    varied: VariedProtocol = field(default_factory=VariedProtocol)
    branches: BranchProtocol = field(default_factory=BranchProtocol)
    occlusion: OcclusionConfig = field(default_factory=OcclusionConfig)

    def __post_init__(self) -> None:
        check_scenario_split(self.scenario, self.split)
        self.branches.check_frames(self.protocol.frames)
        if self.kind not in PUSH_KINDS:
            raise ValueError(f"protocol {self.kind!r} is unknown; allowed: {PUSH_KINDS}")
        if (
            self.kind == "mirrored" or self.kind in MIXES
        ) and self.scenario != "visually_identical":
            raise ValueError(
                f"protocol {self.kind!r} pairs hidden patches: scenario 'visually_identical' "
                f"only, got {self.scenario!r}"
            )

    @property
    def object_set(self) -> str:
        return "unseen" if self.split == "test_unseen" else "seen"

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """The env's constructor arguments (the occlusion's only when there is one, so the
        env_config of an unoccluded collection is what it was before the option)."""
        kwargs = {"scenario": self.scenario, "object_set": self.object_set}
        return {**kwargs, **self.occlusion.env_kwargs()}


def check_scenario_split(scenario: str, split: str) -> None:
    if scenario not in SCENARIO_SPLITS:
        raise ValueError(f"unknown scenario {scenario!r}; allowed: {tuple(SCENARIO_SPLITS)}")
    if split not in SCENARIO_SPLITS[scenario]:
        raise ValueError(
            f"unknown split {split!r} for scenario {scenario!r}; allowed: "
            f"{SCENARIO_SPLITS[scenario]}"
        )


def seed_sequence(
    seed: int, scenario: str, split: str, i: int, attempt: int = 0
) -> np.random.SeedSequence:
    """The per-episode seed: a pure function of (seed, scenario, split, episode, attempt)."""
    key = (zlib.crc32(scenario.encode()), zlib.crc32(split.encode()), int(i), int(attempt))
    return np.random.SeedSequence(entropy=int(seed), spawn_key=key)


def corner_patches() -> tuple[str, ...]:
    return tuple(p for p in FRICTION_PATCHES if p.startswith("corner_"))


def patch_pool(split: str) -> tuple[str, ...]:
    return UNSEEN_PATCHES if split == "test_unseen" else SEEN_PATCHES
