"""Episode plans: the protocol and group of each trial (:func:`trial_kind`) and its reset
options, push and env seed (:func:`episode_plan`), pure functions of the spec's seeds."""

from __future__ import annotations

import numpy as np

from envs.catalog import CLUSTER_SIZE, HOUSEHOLD_CATALOG, SEEN_OBJECTS, UNSEEN_OBJECTS
from envs.collection.config import (
    MIRROR_PAIRS,
    MIXES,
    CollectSpec,
    corner_patches,
    patch_pool,
    seed_sequence,
)
from envs.collection.protocols import exploratory_actions, plan_push, varied_actions


def trial_kind(spec: CollectSpec, i: int) -> tuple[str, int]:
    """(protocol, group) of episode i: group -1 for ungrouped trials; edge_case is always the
    paper's corner repeats (group = repeat), whatever ``spec.kind``."""
    if spec.split == "edge_case":
        return "straight", i // len(corner_patches())
    if spec.kind in MIXES:
        weights = MIXES[spec.kind]
        ss = seed_sequence(spec.seed, spec.scenario, spec.split + ":mixed", i // 2)
        kinds = tuple(weights)
        k = kinds[int(np.random.default_rng(ss).choice(len(kinds), p=list(weights.values())))]
        return k, (i // 2 if k == "mirrored" else -1)
    return spec.kind, (i // 2 if spec.kind == "mirrored" else -1)


def episode_plan(spec: CollectSpec, i: int, attempt: int) -> tuple[dict, dict, int]:
    """(reset options, push parameters, env seed) of episode i, attempt ``attempt``.

    Non-straight pushes carry their (T - 1, 2) action sequence under ``push["_actions"]``."""
    kind, group = trial_kind(spec, i)
    if kind == "mirrored":
        # One plan per group (never re-drawn: both members must share it), patch by member.
        ss = seed_sequence(spec.seed, spec.scenario, spec.split + ":mirrored", group)
        rng = np.random.default_rng(ss)
        pairs = MIRROR_PAIRS[spec.object_set]
        pair = pairs[int(rng.integers(len(pairs)))]
        push = plan_push(
            rng,
            spec.protocol,
            "box",
            side=int(rng.choice([0, 2])),
            offset=0.0,
            incidence="direction",
        )
        if rng.random() < 0.5:
            acts, push["segments"] = varied_actions(
                rng, push, spec.protocol.frames - 1, spec.varied
            )
        else:
            acts = np.tile(np.asarray(push["action"], np.float32), (spec.protocol.frames - 1, 1))
        push["_actions"] = acts
        push["pair"] = list(pair)
        options = {"friction_patch": pair[i % 2]}
    elif spec.split == "edge_case":
        # One push per repeat, shared by every corner patch: same start, same actions.
        corners = corner_patches()
        repeat, corner = divmod(i, len(corners))
        patch = corners[corner]
        ss = seed_sequence(spec.seed, spec.scenario, spec.split, repeat, attempt)
        rng = np.random.default_rng(ss)
        push = plan_push(
            rng, spec.protocol, "box", side=int(rng.choice([0, 2])), offset=0.0, incidence=0.0
        )
        options = {"friction_patch": patch}
    else:
        ss = seed_sequence(spec.seed, spec.scenario, spec.split, i, attempt)
        rng = np.random.default_rng(ss)
        if spec.scenario == "visually_identical":
            pool = patch_pool(spec.split)
            options = {"friction_patch": str(pool[rng.integers(len(pool))])}
            target = "box"
        else:
            objects = sample_cluster(rng, spec.object_set)
            options = {"objects": objects}
            target = objects[0]
        push = plan_push(rng, spec.protocol, target)
        if kind == "varied":
            acts, push["segments"] = varied_actions(
                rng, push, spec.protocol.frames - 1, spec.varied
            )
            push["_actions"] = acts
        elif kind == "exploratory":
            acts, push["segments"], push["noise"] = exploratory_actions(
                rng, push, spec.protocol.frames - 1, spec.varied
            )
            push["_actions"] = acts
    options["object_pose"] = push["object_pose"]
    options["ee_start"] = push["ee_start"]
    # a goal is required by the env's reward only; put it where the push heads
    ox, oy, oyaw = push["object_pose"]
    options["goal"] = [ox + 0.1 * push["action"][0], oy + 0.1 * push["action"][1], oyaw]
    env_seed = int(ss.generate_state(1)[0])
    push["kind"] = kind
    return options, push, env_seed


def sample_cluster(rng: np.random.Generator, object_set: str) -> list[str]:
    """A household cluster: target (must carry the markers) first, then the others."""
    pool = list(UNSEEN_OBJECTS if object_set == "unseen" else SEEN_OBJECTS)
    targets = [o for o in pool if HOUSEHOLD_CATALOG[o].target_ok]
    n = int(rng.integers(CLUSTER_SIZE[0], min(CLUSTER_SIZE[1], len(pool)) + 1))
    target = targets[int(rng.integers(len(targets)))]
    others = [o for o in pool if o != target]
    picks = rng.choice(len(others), size=n - 1, replace=False)
    return [target, *(others[int(k)] for k in picks)]
