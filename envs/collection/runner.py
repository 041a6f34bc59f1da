"""Collecting one split into resumable shards (:func:`collect_split`): the collection's identity
(env configuration, protocol, patches) and the sharded run of its episodes."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import gymnasium as gym

from envs import CONTROL_DT, ENV_ID, PHYSICS_DT
from envs.collection.branches import BranchProtocol
from envs.collection.config import (
    MIRROR_PAIRS,
    MIXES,
    CollectSpec,
    corner_patches,
    patch_pool,
    uses_exploratory,
)
from envs.collection.episodes import EpisodeMaker
from envs.collection.protocols import PushProtocol, VariedProtocol
from envs.occlusion import OcclusionConfig
from worldmodel.data.shards import ShardJob, ShardSummary, run_sharded


def env_config(spec: CollectSpec) -> dict[str, Any]:
    reg = gym.spec(ENV_ID)
    return {
        "env_id": ENV_ID,
        "entry_point": str(reg.entry_point),
        "kwargs": spec.env_kwargs,
        "control_dt": CONTROL_DT,
        "physics_dt": PHYSICS_DT,
    }


def collect_split(
    scenario: str,
    split: str,
    episodes: int,
    out_root: str | Path,
    seed: int = 0,
    workers: int = 1,
    protocol: PushProtocol | None = None,
    shard_size: int = 25,
    progress: bool = True,
    kind: str = "straight",
    varied: VariedProtocol | None = None,
    branches: BranchProtocol | None = None,
    occlusion: OcclusionConfig | None = None,
) -> ShardSummary:
    """Collect (or resume) one split into ``out_root/<scenario>/<split>/`` with push protocol
    ``kind`` (one of ``PUSH_KINDS``; edge_case always collects its corner repeats) from an
    env with camera ``occlusion`` (its settings go into env_config, so a resume with other
    settings is refused; the files then hold the per-frame ``occluded`` mask)."""
    spec = CollectSpec(
        scenario,
        split,
        int(seed),
        protocol or PushProtocol(),
        kind,
        varied or VariedProtocol(),
        branches or BranchProtocol(),
        occlusion or OcclusionConfig(),
    )
    if split == "edge_case" and episodes % len(corner_patches()):
        raise ValueError(
            f"edge_case episodes must be a multiple of {len(corner_patches())} "
            f"(one per corner patch {corner_patches()}), got {episodes}"
        )
    collection = {
        "protocol": asdict(spec.protocol),
        "object_set": spec.object_set,
        "patches": list(corner_patches() if split == "edge_case" else patch_pool(split))
        if scenario == "visually_identical"
        else [],
    }
    if kind != "straight" and split != "edge_case":  # straight collections keep their old attrs
        collection["push_kind"] = kind
        collection["varied"] = asdict(spec.varied)
        if not uses_exploratory(kind):  # collections made before the field keep their attrs
            collection["varied"].pop("explore_noise")
        if kind == "mirrored" or kind in MIXES:
            collection["mirror_pairs"] = [list(p) for p in MIRROR_PAIRS[spec.object_set]]
        if kind in MIXES:
            collection["mixed_weights"] = MIXES[kind]
    if spec.branches.n:  # collections without branches keep their old attrs
        collection["branches"] = asdict(spec.branches)
    job = ShardJob(
        Path(out_root) / scenario / split,
        episodes,
        scenario=scenario,
        split=split,
        seed=int(seed),
        shard_size=shard_size,
        env_config=env_config(spec),
        collection=json.loads(json.dumps(collection)),
    )
    return run_sharded(job, EpisodeMaker(spec), workers=workers, progress=progress)
