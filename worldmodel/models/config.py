"""Typed configurations of the seven world models of the SPOTS paper (Table 1).

Every model is one :class:`ModelConfig`: the paper's architectural differences (TE, TP, SOP,
MMFM, sizes) are switches of the shared building blocks in :mod:`worldmodel.models.blocks`,
not separate classes.

=============  ======  ===========  ============  ===========  ====  =================
name           scene   tactile      TE (context   prior sees   MMFM  notes
                       prediction   taxels in)    taxels
=============  ======  ===========  ============  ===========  ====  =================
svg            yes     no           no            no           no    vision only
svg_te         yes     no           yes           no           no    MLP over context taxels
svtg           yes     image chans  no            via image    no    6-channel SVG, 512 dims
spots          yes     ACTP         no            yes          yes   two pipelines
spots_small    yes     ACTP         no            yes          yes   g = rnn = 209
spots_sop      yes     ACTP         no            no           yes   scene-only prior
actp           no      ACTP         no            -            no    tactile only, MSE
=============  ======  ===========  ============  ===========  ====  =================
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from worldmodel.data.commanded import POSE_INPUTS
from worldmodel.models.blocks import SCENE_OUTPUTS

MODEL_NAMES = ("svg", "svg_te", "svtg", "spots", "spots_small", "spots_sop", "actp")
PRESETS = ("paper", "small")
# Table 1 of the paper: parameter counts at the paper preset (ACTP is not in it). Ours differ by
# < 0.02% (benchmarks/param_counts.py prints both and says why).
PAPER_PARAM_COUNTS: dict[str, int] = {
    "svg": 18_010_027,
    "svg_te": 18_115_327,
    "svtg": 38_766_766,
    "spots": 21_051_051,
    "spots_small": 18_250_180,
    "spots_sop": 21_026_475,
}


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


@dataclass
class ModelConfig:
    """Architecture and loss settings of one world model.

    Defaults are the paper's (context 2, horizon 5, g_dim 256, rnn 256, z 10, layers 4/3/3,
    L1 + 1e-4 KL) for an SVG; :func:`model_config` fills in the per-model switches.
    """

    name: str = "svg"
    # --- which pipelines exist -------------------------------------------------------------
    scene: bool = True  # predicts images (SVG-style scene pipeline)
    tactile_image: bool = False  # SVTG: taxels upscaled to a 3-channel image beside the RGB
    tactile_encoder: bool = False  # SVG-TE: MLP over the flattened context taxels
    tactile_pipeline: bool = False  # SPOTS / ACTP: ACTP-style tactile predictor
    mmfm: bool = False  # SPOTS: multi-modal fusion model per pipeline
    prior_sees_tactile: bool = False  # SPOTS (not SOP): prior/posterior see cat[taxels, scene]
    stochastic: bool = True  # learned prior + posterior (all but ACTP)
    # --- window ----------------------------------------------------------------------------
    context: int = 2
    horizon: int = 5
    pose_dim: int = 7
    tactile_dim: int = 48
    # --- sizes -----------------------------------------------------------------------------
    nf: int = 64  # DCGAN-64 base width (64, 128, 256, 512)
    g_dim: int = 256
    rnn_size: int = 256
    z_dim: int = 10
    predictor_layers: int = 4
    posterior_layers: int = 3
    prior_layers: int = 3
    te_hidden: int = 200
    te_out: int = 100
    actp_hidden: int = 400
    norm: str = "batch"  # "batch" (paper) or "none" (no batch-dependent layers)
    # --- losses ----------------------------------------------------------------------------
    beta: float = 1e-4  # KL weight
    tactile_weight: float = 1.0  # paper: alpha = beta = 1
    tactile_loss: str = "l1"  # "l1" (SPOTS) or "mse" (standalone ACTP)
    # Our additions for the controller's latent fast path (0 disables; not in the paper):
    latent_weight: float = 1.0  # L1 between predicted embedding and the true frame's one
    pose_readout: bool = True  # object-pose head on the latent (trained if batches have it)
    pose_weight: float = 1.0
    # Length unit (m) of the readout's x, y: the head regresses x / pose_scale, y / pose_scale
    # so position and cos/sin yaw weigh alike in its MSE (1.0 = metres; the presets use 0.1).
    pose_scale: float = 1.0
    init_std: float = 0.02  # normal(0, 0.02) initialisation as in SVG
    # --- training for control (issue 10; the defaults are the paper's / today's behaviour,
    # so a checkpoint saved before these fields existed loads unchanged) -------------------
    # "paper": windows of c + horizon, posterior z at every step, autoregressive frames.
    # "control": filter (posterior) a whole trial up to a random step, then an open-loop
    # prior rollout of ``overshoot`` steps from there (see WorldModel.loss_control).
    objective: str = "paper"
    overshoot: int = 10
    # Decoder skips: "current" (from the encoding of the step's input frame, as the paper's
    # code) or "last_observed" (SVG: from the last observed frame, so the decoder cannot
    # re-render its own input).
    skips: str = "current"
    # What the decoder outputs (blocks.Decoder): "absolute" (the frame, Sigmoid; the paper's),
    # "residual" (the change from the frame its skips come from, Tanh, clamped into [0, 1])
    # or "masked" (a copy mask and a colour image: mask * base + (1 - mask) * colour). The
    # base frame is the last observed one with skips="last_observed", the step's input
    # otherwise. Both start at (about) last-frame persistence, so L1 on a mostly still scene
    # starts from the trivial baseline instead of having to learn to re-render it.
    scene_output: str = "absolute"
    # Guards against the posterior shortcut: KL below ``free_bits`` nats per step (batch
    # mean) is not penalised; ``kl_balance`` = alpha in (0, 1) trains the prior towards the
    # posterior with weight alpha and the posterior towards the prior with 1 - alpha
    # (DreamerV2); 0 = plain KL.
    free_bits: float = 0.0
    kl_balance: float = 0.0
    # Object-centric readout: per-step pose increments (dx, dy, dyaw of the target object)
    # from the frame predictor's and the tactile pipeline's recurrent states; their running
    # sum is the pose change relative to the last observed pose.
    delta_readout: bool = False
    delta_weight: float = 1.0
    # Which recurrent states the delta readout reads: "all" (frame predictor + tactile
    # pipeline, whichever exist), "scene" (frame predictor only) or "tactile" (the tactile
    # pipeline only, so the object's motion must be read from touch and the fingertip path).
    delta_source: str = "all"
    # Action input: every step's state-action is cat(pose_0, pose_i) (the paper's). With
    # ``step_input`` = gain > 0 it also carries gain * (x, y of pose_i - pose_{i-1}), the
    # fingertip's step in normalised pose units: a full-speed step (5 mm) is about 0.015 of
    # the min-max span, too small beside the absolute poses for the LSTMs to read, so the
    # predictions ignored the planned actions (ranking_accuracy's spread). 0 = off.
    step_input: float = 0.0
    # The delta readout also reads that step (needs step_input > 0): in quasi-static pushing
    # the object moves with the fingertip while in contact, so the head can map the planned
    # step to the object's step directly instead of through the LSTMs' memory.
    delta_reads_step: bool = False
    # Counterfactual branches (data collected with ``--branches``; objective "control"): from
    # the belief at a branch point, the prior is rolled out in the planner's latent mode along
    # each branch's fingertip poses. ``branch_weight`` weights the MSE of each branch's pose
    # change (plus ``tactile_weight`` times its taxel loss); ``branch_contrast`` the MSE of each
    # branch's pose change minus the mean over the point's branches: the part that depends on
    # the action, which is all a planner's ranking of candidates reads. 0 = off.
    branch_weight: float = 0.0
    branch_contrast: float = 0.0
    # Mirrored pairs (collections with groups: the same push, a mirrored hidden patch): the
    # MSE of the difference between the two members' pose changes, predicted against true,
    # in the open-loop overshoot and (with branches, whose actions the members share) along
    # every branch. The actions and the object's look are the same in both, so only what
    # the filter has read of this trial (the taxels, the object's motion so far, the measured
    # fingertip path, which yields to the contact forces) can explain the difference. Needs
    # both members in one batch (the trainer pairs them). 0 = off.
    mirror_weight: float = 0.0
    # What the mirror term compares: "pose" (x, y and yaw, as the delta loss) or "yaw" (the
    # turn only, so the pairs' position differences do not pull the position readout).
    mirror_on: str = "pose"
    # Patch head (simulated data with a hidden friction patch): an MLP on the delta readout's
    # recurrent features (without the step) regresses the patch's grid cell (object x, y in
    # {-1, 0, 1}; no patch = (0, 0)) after every filtered frame, MSE with this weight. A
    # privileged training signal, like the simulator's poses: it asks the belief to carry
    # what the trial has revealed about the patch, where the delta head can read it. 0 = off.
    patch_weight: float = 0.0
    # Which fingertip poses the model reads (a data contract the trainer, the evaluations and
    # the controller honour; ``worldmodel.data.commanded``): "measured" (the arm's ee_pose,
    # which yields to the contact forces, so it carries a trace of what touch would tell) or
    # "commanded" (the target the actions asked for: what happened at the contact can then
    # only be seen or felt).
    pose_input: str = "measured"

    @property
    def uses_branches(self) -> bool:
        return self.branch_weight > 0 or self.branch_contrast > 0

    def __post_init__(self) -> None:
        _check(self.name in MODEL_NAMES, f"name={self.name!r}; allowed: {MODEL_NAMES}")
        for f in (
            "context",
            "horizon",
            "pose_dim",
            "tactile_dim",
            "nf",
            "g_dim",
            "rnn_size",
            "predictor_layers",
            "te_hidden",
            "te_out",
            "actp_hidden",
        ):
            v = getattr(self, f)
            _check(isinstance(v, int) and v >= 1, f"{f}={v!r}; must be an int >= 1")
        for f in ("z_dim", "posterior_layers", "prior_layers"):
            v = getattr(self, f)
            min_v = 1 if self.stochastic else 0
            _check(isinstance(v, int) and v >= min_v, f"{f}={v!r}; must be an int >= {min_v}")
        for f in (
            "beta",
            "tactile_weight",
            "latent_weight",
            "pose_weight",
            "init_std",
            "free_bits",
            "delta_weight",
            "step_input",
            "branch_weight",
            "branch_contrast",
            "mirror_weight",
            "patch_weight",
        ):
            v = getattr(self, f)
            _check(isinstance(v, (int, float)) and v >= 0, f"{f}={v!r}; must be >= 0")
        _check(self.pose_scale > 0, f"pose_scale={self.pose_scale!r}; must be > 0")
        _check(
            self.objective in ("paper", "control"),
            f"objective={self.objective!r}; allowed: 'paper', 'control'",
        )
        _check(
            isinstance(self.overshoot, int) and self.overshoot >= 1,
            f"overshoot={self.overshoot!r}; must be an int >= 1",
        )
        _check(
            self.skips in ("current", "last_observed"),
            f"skips={self.skips!r}; allowed: 'current', 'last_observed'",
        )
        _check(
            self.scene_output in SCENE_OUTPUTS,
            f"scene_output={self.scene_output!r}; allowed: {SCENE_OUTPUTS}",
        )
        _check(
            self.scene or self.scene_output == "absolute",
            f"scene_output={self.scene_output!r} needs a scene pipeline; model {self.name!r} "
            "has none",
        )
        _check(
            isinstance(self.kl_balance, (int, float)) and 0 <= self.kl_balance < 1,
            f"kl_balance={self.kl_balance!r}; must be 0 (off) or in (0, 1)",
        )
        _check(
            self.delta_source in ("all", "scene", "tactile"),
            f"delta_source={self.delta_source!r}; allowed: 'all', 'scene', 'tactile'",
        )
        _check(
            self.delta_source != "scene" or self.scene,
            "delta_source='scene' needs scene=True",
        )
        _check(
            self.delta_source != "tactile" or self.tactile_pipeline,
            "delta_source='tactile' needs tactile_pipeline=True (SPOTS, ACTP)",
        )
        _check(
            not self.delta_reads_step or (self.delta_readout and self.step_input > 0),
            f"delta_reads_step=True needs delta_readout=True and step_input > 0; got "
            f"delta_readout={self.delta_readout!r}, step_input={self.step_input!r}",
        )
        _check(
            not self.uses_branches or (self.delta_readout and self.objective == "control"),
            f"branch_weight / branch_contrast > 0 need delta_readout=True and objective="
            f"'control'; got delta_readout={self.delta_readout!r}, objective={self.objective!r}",
        )
        _check(
            self.pose_input in POSE_INPUTS,
            f"pose_input={self.pose_input!r}; allowed: {', '.join(map(repr, POSE_INPUTS))}",
        )
        _check(
            self.mirror_on in ("pose", "yaw"),
            f"mirror_on={self.mirror_on!r}; allowed: 'pose', 'yaw'",
        )
        for f in ("mirror_weight", "patch_weight"):
            _check(
                getattr(self, f) == 0 or (self.delta_readout and self.objective == "control"),
                f"{f} > 0 needs delta_readout=True and objective='control'; got "
                f"delta_readout={self.delta_readout!r}, objective={self.objective!r}",
            )
        _check(self.norm in ("batch", "none"), f"norm={self.norm!r}; allowed: 'batch', 'none'")
        _check(
            self.tactile_loss in ("l1", "mse"),
            f"tactile_loss={self.tactile_loss!r}; allowed: 'l1', 'mse'",
        )
        _check(self.tactile_dim == 48 or not self.tactile_image, "tactile_image needs 48 taxels")
        _check(
            self.scene or self.tactile_pipeline,
            "a model needs scene=True or tactile_pipeline=True",
        )
        _check(
            not (self.tactile_image and self.tactile_pipeline),
            "tactile_image (SVTG) and tactile_pipeline (SPOTS) are alternatives; pick one",
        )
        if not self.scene:
            bad = [f for f in ("tactile_image", "tactile_encoder", "mmfm") if getattr(self, f)]
            _check(not bad, f"{bad} need scene=True")
            _check(not self.stochastic, "a tactile-only model (ACTP) is deterministic")
        _check(not self.mmfm or self.tactile_pipeline, "mmfm=True needs tactile_pipeline=True")
        _check(
            not self.prior_sees_tactile or (self.tactile_pipeline and self.scene),
            "prior_sees_tactile=True needs scene=True and tactile_pipeline=True (SPOTS)",
        )

    @property
    def predicts_images(self) -> bool:
        return self.scene

    @property
    def predicts_taxels(self) -> bool:
        return self.tactile_pipeline or self.tactile_image

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        _check(not unknown, f"unknown ModelConfig fields {unknown}; allowed: {sorted(names)}")
        return cls(**d)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


# Per-model switches (paper preset). Sizes from the authors' code (notes): SVTG g = rnn = 512,
# SPOTS-small g = rnn = 209, standalone ACTP hidden 200 with MSE.
_SWITCHES: dict[str, dict[str, Any]] = {
    "svg": {},
    "svg_te": {"tactile_encoder": True},
    # SVTG's prior sees the 6-channel embedding, which already holds the taxels (Table 1: SOP).
    "svtg": {"tactile_image": True, "g_dim": 512, "rnn_size": 512},
    "spots": {"tactile_pipeline": True, "mmfm": True, "prior_sees_tactile": True},
    "spots_small": {
        "tactile_pipeline": True,
        "mmfm": True,
        "prior_sees_tactile": True,
        "g_dim": 209,
        "rnn_size": 209,
    },
    "spots_sop": {"tactile_pipeline": True, "mmfm": True, "prior_sees_tactile": False},
    "actp": {
        "scene": False,
        "tactile_pipeline": True,
        "stochastic": False,
        "actp_hidden": 200,
        "tactile_loss": "mse",
        "z_dim": 0,
        "posterior_layers": 0,
        "prior_layers": 0,
        "predictor_layers": 1,
    },
}

# The small preset: trains on a 2-core CPU in well under an hour on a few hundred pushes.
# Widths shrink by 4; SVTG / SPOTS-small keep their relative sizes (SPOTS-small's g = rnn was
# searched so its parameter count matches the small SVG's, as the paper did at full size).
_SMALL: dict[str, Any] = {
    "nf": 16,
    "g_dim": 64,
    "rnn_size": 64,
    "z_dim": 8,
    "predictor_layers": 2,
    "posterior_layers": 1,
    "prior_layers": 1,
    "te_hidden": 64,
    "te_out": 32,
    "actp_hidden": 100,
}
_SMALL_PER_MODEL: dict[str, dict[str, Any]] = {
    "svtg": {"g_dim": 128, "rnn_size": 128},
    "spots_small": {"g_dim": 36, "rnn_size": 36},
    "actp": {
        "z_dim": 0,
        "posterior_layers": 0,
        "prior_layers": 0,
        "predictor_layers": 1,
        "actp_hidden": 100,
    },
}


@dataclass
class TrainConfig:
    """Optimisation settings (paper: Adam 1e-4, betas 0.9/0.999, early stopping on val MAE)."""

    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    batch_size: int = 32
    epochs: int = 100
    patience: int = 10  # early stopping: epochs without a better validation MAE
    lr_schedule: str = "constant"  # "constant" (paper) or "cosine"
    grad_clip: float = 0.0  # 0 = off (paper)
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _check(self.lr > 0, f"lr={self.lr!r}; must be > 0")
        _check(self.batch_size >= 1, f"batch_size={self.batch_size!r}; must be >= 1")
        _check(self.epochs >= 1, f"epochs={self.epochs!r}; must be >= 1")
        _check(self.patience >= 1, f"patience={self.patience!r}; must be >= 1")
        _check(self.grad_clip >= 0, f"grad_clip={self.grad_clip!r}; must be >= 0")
        _check(
            self.lr_schedule in ("constant", "cosine"),
            f"lr_schedule={self.lr_schedule!r}; allowed: 'constant', 'cosine'",
        )


def model_config(name: str, preset: str = "paper", **overrides: Any) -> ModelConfig:
    """The :class:`ModelConfig` of a named model at a preset, with field overrides."""
    if name not in MODEL_NAMES:
        raise ValueError(f"unknown model {name!r}; allowed: {MODEL_NAMES}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; allowed: {PRESETS}")
    kw: dict[str, Any] = {"name": name, "pose_scale": 0.1, **_SWITCHES[name]}
    if preset == "small":
        kw.update(_SMALL)
        kw.update(_SMALL_PER_MODEL.get(name, {}))
    names = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown ModelConfig overrides {unknown}; allowed: {sorted(names)}")
    kw.update(overrides)
    return ModelConfig(**kw)


def train_config(name: str, preset: str = "paper", **overrides: Any) -> TrainConfig:
    """Training settings: paper Adam 1e-4 batch 248 (ACTP 1e-3); small preset batch 16."""
    kw: dict[str, Any] = {"lr": 1e-3 if name == "actp" else 1e-4}
    if preset == "paper":
        kw.update(batch_size=248, epochs=100, patience=10)
    else:
        kw.update(batch_size=16, epochs=20, patience=5, lr=1e-3 if name == "actp" else 5e-4)
    kw.update(overrides)
    return TrainConfig(**kw)
