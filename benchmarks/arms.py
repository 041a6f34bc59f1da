"""The benchmarks' arms: what a ``--predictor`` value names, checked before any episode runs.

A spec is a built-in arm (``BUILTIN``: the oracle brackets, the baselines and the world-model
arms on the shipped checkpoints), a checkpoint directory, ``head:DIR`` (a dynamics head),
``rl:<name>`` (a shipped policy in ``checkpoints/rl/``) or a policy directory; the last four
optionally followed by ``+anaesthetised`` (the same arm with touch taken away). The controller
of each is built by ``benchmarks.common.make_controller``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

# Information brackets: the oracle plans on a simulator copy whose hidden patch is the true one
# ("oracle"), uniform friction ("oracle-blind") or the mirrored patch ("oracle-mirror");
# "oracle-rs" is the oracle with random shooting (the same budget, no optimiser, no prior).
# Vision-only brackets (for --occlusion): the oracle that knows only what the camera saw, the
# objects' state carried through occluded frames by the simulator with the blind belief
# ("oracle-vision": the best a controller without touch could do) or the true patch
# ("oracle-vision-patch"); without occlusion they plan like oracle-blind / oracle. The touch
# bracket ("oracle-vision-touch") carries one state per patch hypothesis and weighs them by
# how well each one's simulated taxels match the felt ones (OraclePredictor(belief="touch"),
# --touch-noise): what touch can add to vision with the physics known but the patch not.
VISION_ORACLES = {"oracle-vision": "blind", "oracle-vision-patch": "true",
                  "oracle-vision-touch": "touch"}  # fmt: skip
# The same simulator planning over push primitives that let go and re-approach
# (controller.primitives; true or uniform friction, and the vision-only bracket's carried
# state with uniform friction): no per-step MPC, no QP filter. arm -> (belief, vision_only).
PRIMITIVE_ORACLES = {
    "oracle-primitive": ("true", False),
    "oracle-primitive-blind": ("blind", False),
    "oracle-primitive-vision": ("blind", True),
    "oracle-primitive-touch": ("touch", True),
}
ORACLES = ("oracle", "oracle-blind", "oracle-mirror", "oracle-rs", *VISION_ORACLES)
# MPC arms on the shipped world models (issue 24): each world model's belief read by a
# pose-space dynamics head (checkpoints/heads/<name>/, benchmarks/train_dynamics.py), the
# recipe that controls. arm -> (head folder, anaesthetised, MPCConfig options). The control
# arms: SPOTS' head fed no-contact taxels (is it touch, or the belief's memory?), SVG's head
# with a reactive slip guard on the observed taxels (touch as feedback), and `vision`: the same
# head on the marker pose alone (no world model, no touch: the recipe's trivial baseline).
HEAD_ARMS: dict[str, tuple[str, bool, dict]] = {
    "svg": ("svg", False, {}),
    "spots": ("spots", False, {}),
    "spots-anaesthetised": ("spots", True, {}),
    "svg-slip-guard": ("svg", False, {"slip_guard": True}),
    "vision": ("vision", False, {}),
}
# The head arms planned over push primitives (controller.primitives) instead of per-step CEM:
# each 40-step candidate predicted in chained 10-step chunks (DynamicsPredictor(chain=True)),
# the first by the arm's head, the later ones by the belief-free `vision` head
# (PRIMITIVE_CONTINUATION: a belief held over the rollout contradicts the pose the later chunks
# start from; docs/heads.md); no QP filter, like the primitive oracles. arm -> HEAD_ARMS arm.
PRIMITIVE_HEADS = {
    "vision-primitive": "vision",
    "svg-primitive": "svg",
    "spots-primitive": "spots",
    "spots-primitive-anaesthetised": "spots-anaesthetised",
    "vision-touch-primitive": "vision",  # + the learned touch filter (TOUCH_FILTER_ARMS)
}
PRIMITIVE_CONTINUATION = "vision"  # checkpoints/heads/<name>/
# The learned counterpart of the touch bracket (controller.touch_filter): `vision-primitive`
# with the head's own carry under occlusion replaced by a learned touch filter over the patch
# hypotheses (the touch step model in checkpoints/<value>/, benchmarks/train_touch.py; the
# benchmarks' --touch-model replaces it). arm -> touch model.
TOUCH_FILTER_ARMS = {"vision-touch-primitive": "touch"}
# Each primitive arm's per-step CEM counterpart (what a default run outside the visually
# identical scenario, whose faces the primitives are laid out on, runs in its place).
CEM_COUNTERPART = {
    "oracle-primitive": "oracle",
    "oracle-primitive-blind": "oracle-blind",
    "oracle-primitive-vision": "oracle-vision",
    "oracle-primitive-touch": "oracle-vision-touch",
    **PRIMITIVE_HEADS,
}
# The world models' own latent rollouts as predictors (checkpoints/<name>/, `make
# checkpoints`; the MPC arms until issue 24, whose actions barely change the prediction):
# arm -> (checkpoint, WorldModelPredictor options, MPCConfig options).
MODEL_ARMS: dict[str, tuple[str, dict, dict]] = {
    "svg-latent": ("svg", {}, {}),
    "spots-latent": ("spots", {}, {}),
    "spots-latent-anaesthetised": ("spots", {"anaesthetised": True}, {}),
    # diagnostic: SPOTS' belief and pose readout with the taxel terms left out of the cost and
    # the filter (is touch helping through the dynamics, or through the slip costs?)
    "spots-no-touch-cost": ("spots", {}, {"taxel_terms": False}),
    # the household world models' own latent rollouts (checkpoints/household/<name>/, `make
    # household`): the model arms of a household-only run (no dynamics head is trained on
    # household clusters; the box heads' arms `svg`, `spots` read box-trained beliefs)
    "household-svg": ("household/svg", {}, {}),
    "household-spots": ("household/spots", {}, {}),
    "household-spots-anaesthetised": ("household/spots", {"anaesthetised": True}, {}),
}
# A household-only run's defaults: each box model arm -> its household one (None: dropped,
# no household counterpart).
HOUSEHOLD_ARMS: dict[str, str | None] = {
    "svg": "household-svg",
    "spots": "household-spots",
    "spots-anaesthetised": "household-spots-anaesthetised",
    "svg-slip-guard": None,
    "vision": None,
}
BASELINES = ("heuristic", "random", "idle")
BUILTIN = (*ORACLES, *PRIMITIVE_ORACLES, *BASELINES, *HEAD_ARMS, *PRIMITIVE_HEADS, *MODEL_ARMS)
# The one arm suffix, "taxels zeroed": a checkpoint directory or head with it is that model
# anaesthetised (fed the episode's first, no-contact reading: the control arm of any
# checkpoint, e.g. a tuning run's runs/x/best+anaesthetised), a policy with it is the policy
# fed zeros for its 48 taxel inputs (controller.rl.PolicyController(anaesthetised=True)). In
# TactilePush-v0 the no-contact reading is 0 N, so both ablations feed the same values.
ANAESTHETISED = "+anaesthetised"
SUFFIXES = (ANAESTHETISED,)
# RL policies (controller.rl): --predictor rl:<name> is checkpoints/rl/<name>/, or any folder
# with policy.json + policy.safetensors; rl:<name>+anaesthetised / DIR+anaesthetised is the
# policy with its taxels zeroed (does it use touch?).
RL_PREFIX = "rl:"
# Pose-space dynamics heads (controller.dynamics): --predictor head:DIR is MPC on the head in
# DIR (benchmarks/train_dynamics.py), optionally DIR+anaesthetised; HEAD_ARMS are the shipped.
HEAD_PREFIX = "head:"
CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
RL_DIR = CHECKPOINTS / "rl"


def split_suffix(spec: str) -> tuple[str, bool]:
    """(spec without its ``+anaesthetised`` suffix, whether it had one)."""
    if spec.endswith(ANAESTHETISED):
        return spec[: -len(ANAESTHETISED)], True
    return spec, False


def check_suffix(spec: str, names_arm: Callable[[str], bool]) -> None:
    """ValueError listing ``SUFFIXES`` when ``spec`` is an arm (``names_arm(base)``, base: the
    part before the last "+") followed by another suffix. A "+" inside the folder name of an
    existing arm (``names_arm(spec)``) is no suffix."""
    base, plus, suffix = spec.rpartition("+")
    if plus and plus + suffix not in SUFFIXES and not names_arm(spec) and names_arm(base):
        raise ValueError(
            f"arm {spec!r}: unknown suffix {plus + suffix!r} after {base!r}; allowed: "
            f"{', '.join(SUFFIXES)} (the arm with its taxels zeroed)"
        )


def _has_policy(d: Path) -> bool:
    return (d / "policy.json").is_file() and (d / "policy.safetensors").is_file()


def is_policy(spec: str) -> bool:
    """An RL policy spec (rl:<name> or a policy directory, with or without a suffix), not a
    world-model checkpoint."""
    return spec.startswith(RL_PREFIX) or any(
        (Path(s) / "policy.json").is_file() for s in (spec, spec.rpartition("+")[0]) if s
    )


def is_head(spec: str) -> bool:
    """A dynamics-head spec (head:DIR[+anaesthetised], a shipped head arm or one planned over
    push primitives)."""
    return spec.startswith(HEAD_PREFIX) or spec in HEAD_ARMS or spec in PRIMITIVE_HEADS


def is_primitive(spec: str) -> bool:
    """An arm that plans over push primitives (an oracle or a head), not with a sampling MPC."""
    return spec in PRIMITIVE_ORACLES or spec in PRIMITIVE_HEADS


def head_arm(spec: str) -> tuple[Path, bool, dict]:
    """(head directory, anaesthetised, MPCConfig options) of a head spec."""
    spec = PRIMITIVE_HEADS.get(spec, spec)
    if spec in HEAD_ARMS:
        name, anaesthetised, mpc_kw = HEAD_ARMS[spec]
        return CHECKPOINTS / "heads" / name, anaesthetised, dict(mpc_kw)
    body, anaesthetised = split_suffix(spec[len(HEAD_PREFIX) :])
    return Path(body), anaesthetised, {}


def plans(spec: str) -> bool:
    """Whether the arm is an MPC controller (an oracle or a world model), i.e. has a sampling
    planner (the primitive arms plan over their own candidates)."""
    return spec not in BASELINES and not is_primitive(spec) and not is_policy(spec)


def policy_arm(spec: str) -> tuple[Path, bool]:
    """(policy directory, anaesthetised) of a policy spec: ``rl:<name>`` (checkpoints/rl/) or
    a directory, optionally followed by ``+anaesthetised`` (the policy fed zeros for its
    taxels: ``PolicyController(dir, anaesthetised=True)``)."""
    body, anaesthetised = split_suffix(spec)
    d = RL_DIR / body[len(RL_PREFIX) :] if body.startswith(RL_PREFIX) else Path(body)
    return d, anaesthetised


def policy_dir(spec: str) -> Path:
    """The directory of a policy spec (its weights and config, suffix or not)."""
    return policy_arm(spec)[0]


def _head_dir_ok(spec: str) -> bool:
    d = head_arm(spec)[0]
    return (d / "config.json").is_file() and (d / "model.safetensors").is_file()


def check_predictor(spec: str, policy_only: bool = False) -> str:
    """A --predictor value: a built-in name, a checkpoint directory, rl:<name> (a policy in
    checkpoints/rl/) or a policy directory, the last two optionally ``+anaesthetised`` (else
    ValueError). policy_only: a --prior-policy value (a policy as trained, no suffix)."""
    if is_policy(spec) or policy_only:
        if not policy_only:
            check_suffix(spec, lambda s: _has_policy(policy_dir(s)))
        d, anaesthetised = policy_arm(spec)
        if anaesthetised and policy_only:
            raise ValueError(
                f"policy {spec!r}: {ANAESTHETISED} is a --predictor arm; a prior policy runs "
                f"as trained on the predictor's taxels (allowed: rl:<name> or a policy directory)"
            )
        if _has_policy(d):
            if spec.startswith(RL_PREFIX):
                return spec
            return str(d) + (ANAESTHETISED if anaesthetised else "")
        shipped = sorted(p.parent.name for p in RL_DIR.glob("*/policy.json"))
        raise ValueError(
            f"policy {spec!r}: no policy.json + policy.safetensors in {d} (shipped: "
            f"{', '.join(RL_PREFIX + n for n in shipped) or 'none'}; or a policy directory"
            f"{'' if policy_only else ', optionally followed by ' + ANAESTHETISED})"
        )
    if is_head(spec):
        check_suffix(spec, _head_dir_ok)
        d = head_arm(spec)[0]
        if not _head_dir_ok(spec):
            raise ValueError(
                f"--predictor {spec}: no config.json + model.safetensors in {d} (a head folder "
                "written by benchmarks/train_dynamics.py)"
            )
        return spec
    if spec in MODEL_ARMS:
        ckpt = arm_checkpoint(spec)
        if not (ckpt / "config.json").is_file():
            raise ValueError(
                f"--predictor {spec}: its shipped checkpoint {ckpt} is missing (rebuild it with "
                "`make checkpoints`, or pass a checkpoint directory)"
            )
        return spec
    if spec in BUILTIN:
        return spec
    check_suffix(spec, lambda s: (Path(split_suffix(s)[0]) / "config.json").is_file())
    base, anaesthetised = split_suffix(spec)
    p = Path(base)
    if p.is_dir() and (p / "config.json").exists():
        return str(p) + (ANAESTHETISED if anaesthetised else "")
    raise ValueError(
        f"--predictor {spec!r}: not one of {', '.join(BUILTIN)} and not a checkpoint directory "
        f"(a folder with config.json + model.safetensors, optionally followed by {ANAESTHETISED})"
    )


def world_model_dir(name: str) -> Path:
    """A world model named by a dynamics head's belief block: a shipped one
    (``checkpoints/<name>/``) or a checkpoint directory."""
    shipped = CHECKPOINTS / name
    return shipped if (shipped / "config.json").is_file() else Path(name)


def arm_checkpoint(spec: str) -> Path:
    """The checkpoint directory of a world-model spec: a shipped arm's (``MODEL_ARMS``) or the
    directory itself (without an ``+anaesthetised`` suffix)."""
    return model_arm(spec)[0]


def model_arm(spec: str) -> tuple[Path, dict, dict]:
    """A world-model spec -> (checkpoint directory, WorldModelPredictor options, MPCConfig
    options): a shipped arm (``MODEL_ARMS``), ``DIR+anaesthetised`` or a checkpoint DIR."""
    if spec in MODEL_ARMS:
        name, pred_kw, mpc_kw = MODEL_ARMS[spec]
        return CHECKPOINTS / name, dict(pred_kw), dict(mpc_kw)
    body, anaesthetised = split_suffix(spec)
    return Path(body), ({"anaesthetised": True} if anaesthetised else {}), {}


def label(spec: str) -> str:
    """Short display name: built-ins as they are, checkpoints as parent/name ("spots/best")."""
    if spec in BUILTIN or spec.startswith(RL_PREFIX) or spec in HEAD_ARMS:
        return spec
    if spec.startswith(HEAD_PREFIX):
        d, anaesthetised, _ = head_arm(spec)
        return f"{HEAD_PREFIX}{'/'.join(d.parts[-2:])}" + (ANAESTHETISED if anaesthetised else "")
    return "/".join(Path(spec).parts[-2:])
