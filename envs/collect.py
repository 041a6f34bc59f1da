"""Collect pushing datasets from ``TactilePush-v0`` the way the SPOTS paper did.

Protocol: straight-line pushes at 10 Hz, ``frames`` (40 = 4 s) per trial. The pad faces
table +x (fixed orientation), so every push travels roughly along +x: the push direction is
+x turned by a random angle (``--dir-angle``), the target is turned so that one of its sides
(chosen at random) faces the pad with a random incidence (``--incidence``), and the line of
the push passes through a random point of that side (``--offset-frac`` of its half length).
The fingertip starts ``--gap`` (a few cm) behind that side and moves at a constant random
speed, so contact starts within a second and lasts most of the trial.

Push protocols for control data (``--protocol``, issue 10): ``straight`` (the paper's, the
default), ``varied`` (what an MPC produces: lateral components, speed changes within a push,
contact breaks and re-approaches), ``exploratory`` (a varied push plus white noise on every
step's action, std drawn per trial: the step-to-step variety of a sampling planner's
candidates, so a world model sees actions change while the object's history does not),
``mirrored`` (groups of two identical pushes, same start and
action sequence, under mirrored hidden patches: only touch tells them apart; trial attribute
``group``), ``mixed`` (blocks of two trials, each block straight, varied or mirrored) and
``mixed_exploratory`` (exploratory blocks too; weights in ``MIXES``). Every
trial records ``protocol`` and ``group`` (-1: none; edge_case: its repeat) attributes.

Everything about episode i (scene, friction patch or cluster, push, env seed) is drawn from a
seed derived from (seed, scenario, split, i), so data do not depend on ``--workers``, and a
rerun after Ctrl-C or kill -9 resumes with the same result (see worldmodel.data.shards).

Commands::

    python -m envs.collect --scenario visually_identical --split all --preset small --workers 2
    python -m envs.collect inspect data/visually_identical/train
    python -m envs.collect import-real SRC_DIR OUT.h5

The code lives in ``envs.collection``: ``config`` (scenarios, splits, presets, push kinds, the
per-split spec and seeds), ``protocols`` (the straight / varied / exploratory action
generators), ``branches`` (counterfactual branches), ``planning`` (each trial's protocol,
options and push), ``episodes`` (running them in the simulator), ``runner`` (a split into
resumable shards) and ``cli`` (this command). This module is the entry point and re-exports
their public names.
"""

from __future__ import annotations

import sys

from envs import ENV_ID
from envs.collection.branches import BranchProtocol, branch_actions
from envs.collection.cli import PROG, CollectConfig, collect, format_summary, main
from envs.collection.config import (
    MIRROR_PAIRS,
    MIXES,
    PRESET_KINDS,
    PRESETS,
    PUSH_KINDS,
    SCENARIO_SPLITS,
    CollectSpec,
    check_scenario_split,
    corner_patches,
    patch_pool,
    seed_sequence,
    uses_exploratory,
)
from envs.collection.episodes import (
    EpisodeMaker,
    EpisodeRejected,
    branch_rollouts,
    get_env,
    make_episode,
    run_push,
)
from envs.collection.planning import episode_plan, sample_cluster, trial_kind
from envs.collection.protocols import (
    PushProtocol,
    VariedProtocol,
    exploratory_actions,
    plan_push,
    varied_actions,
)
from envs.collection.runner import collect_split, env_config

__all__ = [
    "ENV_ID",
    "MIRROR_PAIRS",
    "MIXES",
    "PRESETS",
    "PRESET_KINDS",
    "PROG",
    "PUSH_KINDS",
    "SCENARIO_SPLITS",
    "BranchProtocol",
    "CollectConfig",
    "CollectSpec",
    "EpisodeMaker",
    "EpisodeRejected",
    "PushProtocol",
    "VariedProtocol",
    "branch_actions",
    "branch_rollouts",
    "check_scenario_split",
    "collect",
    "collect_split",
    "corner_patches",
    "env_config",
    "episode_plan",
    "exploratory_actions",
    "format_summary",
    "get_env",
    "main",
    "make_episode",
    "patch_pool",
    "plan_push",
    "run_push",
    "sample_cluster",
    "seed_sequence",
    "trial_kind",
    "uses_exploratory",
    "varied_actions",
]

if __name__ == "__main__":
    sys.exit(main())
