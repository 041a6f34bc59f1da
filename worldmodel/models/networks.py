"""Assembly of a world model's networks from its config, and SVG's initialisation.

The scene pipeline (SVG family, SPOTS): the DCGAN-64 ``encoder`` / ``decoder`` of frames
``(B, 3 | 6, 64, 64)`` <-> ``(B, g_dim)`` (6 channels: SVTG's taxel image beside the RGB), the
MMFM fusions ``mmfm_scene`` / ``mmfm_tactile`` of ``cat(taxels, h) (B, 48 + g_dim)`` (SPOTS),
SVG-TE's ``tactile_encoder`` of the context taxels ``(B, c, 48)`` -> ``(B, te_out)``, the frame
``predictor`` LSTM stack and the learned ``prior`` / ``posterior`` Gaussian LSTMs of ``z (B,
z_dim)``. The tactile pipeline (SPOTS, ACTP): ``actp``, taxels ``(B, 48)`` -> ``(B, 48)``.

The modules are registered in one fixed order (parameter initialisation draws from torch's
RNG in that order, and it is the state dict's order); :class:`~.world_model.WorldModel`
interleaves these builders with those of :mod:`.heads`.
"""

from __future__ import annotations

from torch import nn

from .blocks import MMFM, ACTPCell, Decoder, Encoder, GaussianLSTM, LSTMStack, TactileEncoder
from .config import ModelConfig


def state_action_dim(c: ModelConfig) -> int:
    """Width of a step's action input: cat(pose_0, pose_i) [+ step_input * (xy_i - xy_{i-1})],
    see ``ModelConfig.step_input``."""
    return 2 * c.pose_dim + (2 if c.step_input else 0)


def add_scene_pipeline(model: nn.Module, c: ModelConfig) -> None:
    """Register the scene pipeline's networks on ``model`` (nothing for ACTP)."""
    if not c.scene:
        return
    td = c.tactile_dim
    ch = 6 if c.tactile_image else 3
    model.encoder = Encoder(ch, c.g_dim, c.nf, c.norm, keep_input=c.scene_output != "absolute")
    model.decoder = Decoder(ch, c.g_dim, c.nf, c.norm, output=c.scene_output)
    fused = c.g_dim + td if c.mmfm else c.g_dim
    if c.mmfm:
        model.mmfm_scene = MMFM(fused, c.norm)
        model.mmfm_tactile = MMFM(fused, c.norm)
    te = c.te_out if c.tactile_encoder else 0
    if c.tactile_encoder:
        model.tactile_encoder = TactileEncoder(c.context * td, c.te_hidden, c.te_out)
    zin = c.z_dim if c.stochastic else 0
    model.predictor = LSTMStack(
        fused + zin + state_action_dim(c) + te, c.g_dim, c.rnn_size, c.predictor_layers
    )
    if c.stochastic:
        prior_in = c.g_dim + td if c.prior_sees_tactile else c.g_dim
        model.posterior = GaussianLSTM(prior_in, c.z_dim, c.rnn_size, c.posterior_layers)
        model.prior = GaussianLSTM(prior_in, c.z_dim, c.rnn_size, c.prior_layers)


def add_tactile_pipeline(model: nn.Module, c: ModelConfig) -> None:
    """Register the tactile pipeline ``actp`` on ``model`` (SPOTS family, ACTP); with a scene
    pipeline it reads the MMFM's tactile fusion ``(B, g_dim + 48)``, else the taxels."""
    if c.tactile_pipeline:
        actp_in = c.g_dim + c.tactile_dim if c.scene else c.tactile_dim
        model.actp = ACTPCell(actp_in, state_action_dim(c), c.tactile_dim, c.actp_hidden)


def init_weights(model: nn.Module, c: ModelConfig) -> None:
    """SVG's init: conv weights N(0, init_std), norm weights N(1, init_std), biases 0; a
    residual / masked decoder then starts as the copy of its base frame."""
    std = c.init_std
    for m in model.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
            nn.init.normal_(m.weight, 0.0, std)
            nn.init.zeros_(m.bias)
        elif isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
            nn.init.normal_(m.weight, 1.0, std)
            nn.init.zeros_(m.bias)
    if c.scene:
        model.decoder.init_output()
