"""The recurrent core of every world model: one step of all its recurrent parts, shared by
the window rollout (:mod:`.rollout`) and the belief API (:mod:`.belief`), and the inputs of
a step (state-action vector, scene encodings, latent noise, fed-back predictions).

Shapes (B rows): frames ``(B, 3, 64, 64)`` (``(B, 6, 64, 64)`` with SVTG's taxel channels),
embeddings ``h`` / ``g (B, g_dim)``, taxels ``(B, 48)``, poses ``(B, 7)``, state-action
``sa (B, sa_dim)`` with ``sa_dim = 2 * pose_dim [+ 2]``, latent noise ``eps (B, z_dim)``. The
recurrent state ``st`` is a dict of LSTM states ``[(h, c)] * layers``: ``pred`` (frame
predictor), ``prior``, ``post`` (learned prior / posterior), ``actp`` (tactile pipeline); a
step returns a new dict and never modifies the old one.

:class:`StepCore` is the base of :class:`~.world_model.WorldModel`: it holds what every part
of the model reads (the config's derived properties, batch checks, the step itself).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
from torch import Tensor, nn

from . import heads
from .blocks import (
    MMFM,
    ACTPCell,
    Decoder,
    DeltaReadout,
    Encoder,
    GaussianLSTM,
    LSTMStack,
    PoseReadout,
    TactileEncoder,
    image_to_taxels,
    taxels_to_image,
)
from .config import ModelConfig

# The Gaussians a step with a posterior returns: posterior and prior mean and log-variance.
KL_KEYS = ("mu_q", "lv_q", "mu_p", "lv_p")


def tile(x: Any, reps: int) -> Any:
    """Repeat every tensor in a nested state ``reps`` times along the batch (row r -> r % B)."""
    if reps == 1 or x is None:
        return x
    if isinstance(x, Tensor):
        return x.repeat(reps, *([1] * (x.dim() - 1)))
    if isinstance(x, (list, tuple)):
        return type(x)(tile(v, reps) for v in x)
    if isinstance(x, dict):
        return {k: tile(v, reps) for k, v in x.items()}
    return x


def stack_steps(xs: list[Tensor], as_float: bool = False) -> Tensor | None:
    """Per-step outputs ``S x (N, ...)`` -> ``(N, S, ...)`` (float32 with ``as_float``), or
    None when the model made none."""
    if not xs:
        return None
    y = torch.stack(xs, 1)
    return y.float() if as_float else y


@contextmanager
def eval_mode(model: nn.Module) -> Iterator[None]:
    """Run the block in eval mode and restore training mode afterwards (no module walk when
    the model is already in eval: it costs milliseconds per planning call)."""
    was_training = model.training
    if was_training:
        model.eval()
    try:
        yield
    finally:
        if was_training:
            model.train()


class StepCore(nn.Module):
    """The networks' step and its inputs; properties every part of the model reads.

    The networks (registered by :mod:`.networks` and :mod:`.heads` per config) are
    annotated below; each exists only when its switch is on.
    """

    config: ModelConfig
    sa_dim: int
    encoder: Encoder
    decoder: Decoder
    mmfm_scene: MMFM
    mmfm_tactile: MMFM
    tactile_encoder: TactileEncoder
    predictor: LSTMStack
    posterior: GaussianLSTM
    prior: GaussianLSTM
    pose_head: PoseReadout
    actp: ACTPCell
    delta_head: DeltaReadout
    patch_head: DeltaReadout
    pose_readout_trained: Tensor
    delta_readout_trained: Tensor

    # Data-parallel training sets ``noise_shard = (rank, world)``: every rank then draws the
    # noise of the *global* batch from the same RNG stream and keeps its own rows, so the
    # latent samples (and hence the update) do not depend on how the batch is split.
    noise_shard: tuple[int, int] | None = None

    # ---------------------------------------------------------------- properties
    @property
    def predicts_images(self) -> bool:
        return self.config.predicts_images

    @property
    def predicts_taxels(self) -> bool:
        return self.config.predicts_taxels

    @property
    def predicts_object_pose(self) -> bool:
        return self.config.scene and self.config.pose_readout and bool(self.pose_readout_trained)

    @property
    def predicts_pose_change(self) -> bool:
        """True when the delta readout exists and has seen targets in training."""
        return self.config.delta_readout and bool(self.delta_readout_trained)

    @property
    def context(self) -> int:
        return self.config.context

    @property
    def horizon(self) -> int:
        return self.config.horizon

    @property
    def needs_tactile(self) -> bool:
        c = self.config
        return c.tactile_encoder or c.tactile_image or c.tactile_pipeline

    @property
    def draws_latents(self) -> bool:
        """Whether a step draws latent noise (stochastic scene models; not ACTP)."""
        return self.config.scene and self.config.stochastic

    # ---------------------------------------------------------------- batches
    def _check_batch(self, batch: dict[str, Tensor]) -> tuple[Tensor | None, Tensor | None, Tensor]:
        """A batch of windows / trials -> ``image (B, T, 3, 64, 64) | None`` (scene models),
        ``tactile (B, T, 48) | None`` (models that read taxels), ``pose (B, T, 7)``."""
        c = self.config
        if "pose" not in batch:
            raise ValueError(f"batch needs 'pose' (B, T, {c.pose_dim}); got keys {sorted(batch)}")
        pose = batch["pose"]
        if pose.dim() != 3 or pose.shape[-1] != c.pose_dim:
            raise ValueError(f"pose must be (B, T, {c.pose_dim}); got {tuple(pose.shape)}")
        if pose.shape[1] < c.context + 1:
            raise ValueError(
                f"windows of T={pose.shape[1]} steps are too short for context {c.context}; "
                f"need T >= {c.context + 1}"
            )
        image = batch.get("image") if c.scene else None
        tactile = batch.get("tactile") if self.needs_tactile else None
        if c.scene and image is None:
            raise ValueError(f"model {c.name!r} needs batch['image'] (B, T, 3, 64, 64)")
        if self.needs_tactile and tactile is None:
            raise ValueError(f"model {c.name!r} needs batch['tactile'] (B, T, {c.tactile_dim})")
        if image is not None and (image.dim() != 5 or image.shape[2:] != (3, 64, 64)):
            raise ValueError(f"image must be (B, T, 3, 64, 64); got {tuple(image.shape)}")
        if tactile is not None and (tactile.dim() != 3 or tactile.shape[-1] != c.tactile_dim):
            raise ValueError(f"tactile must be (B, T, {c.tactile_dim}); got {tuple(tactile.shape)}")
        return image, tactile, pose

    # ---------------------------------------------------------------- step inputs
    def _randn(
        self, B: int, generator: torch.Generator | None, device: torch.device, dtype: torch.dtype
    ) -> Tensor:
        """Latent noise ``(B, z_dim)`` (per ``noise_shard`` in data-parallel training)."""
        z = self.config.z_dim
        if self.noise_shard is None or generator is not None or not self.training:
            return torch.randn(B, z, generator=generator, device=device, dtype=dtype)
        rank, world = self.noise_shard
        full = torch.randn(B * world, z, generator=generator, device=device, dtype=dtype)
        return full[rank * B : (rank + 1) * B]

    def _scene_input(self, image: Tensor, tactile: Tensor | None) -> Tensor:
        """The encoder's input: the frame, with SVTG's taxel image channels beside it."""
        if self.config.tactile_image:
            return torch.cat([image, taxels_to_image(tactile)], 1)
        return image

    def _encode(self, image: Tensor, tactile: Tensor | None) -> tuple[Tensor, list[Tensor]]:
        """image (N, 3, 64, 64), tactile (N, 48) | None -> h (N, g), skips."""
        xt = tactile if self.config.tactile_image else None
        return self.encoder(self._scene_input(image, xt))

    def _encode_frames(
        self, image: Tensor, tactile: Tensor | None, frames: slice = slice(None)
    ) -> tuple[Tensor, list[Tensor]]:
        """Encode ``frames`` of windows in one batch: image (B, T, 3, 64, 64), tactile
        (B, T, 48) | None (read by SVTG only) -> h (B, n, g), skips [(B, n, ...)]."""
        x = image[:, frames]
        B, n = x.shape[:2]
        xt = tactile[:, frames].flatten(0, 1) if self.config.tactile_image else None
        h, skips = self._encode(x.flatten(0, 1), xt)
        return h.unflatten(0, (B, n)), [s.unflatten(0, (B, n)) for s in skips]

    def _latent_input(self, h: Tensor, tactile: Tensor | None) -> Tensor:
        """The prior's / posterior's input: the embedding h (B, g), with
        ``prior_sees_tactile`` after the taxels (B, 48)."""
        return torch.cat([tactile, h], 1) if self.config.prior_sees_tactile else h

    def _action(self, pose0: Tensor, prev: Tensor, pose_i: Tensor) -> Tensor:
        """The state-action input (B, sa_dim) of the step that predicts the frame at pose_i
        (B, 7), from the reference pose0 and the previous frame's pose prev (B, 7)."""
        parts = [pose0, pose_i]
        if self.config.step_input:
            parts.append(self.config.step_input * (pose_i[:, :2] - prev[:, :2]))
        return torch.cat(parts, 1)

    def _feedback(
        self, g: Tensor, full: Tensor | None, decode: bool
    ) -> tuple[Tensor, list[Tensor] | None]:
        """The next step's scene input from this step's prediction: the re-encoded decoded
        frame ``full`` (pixel mode) or the predicted embedding ``g`` itself, without skips
        (the latent fast path)."""
        if decode:
            return self.encoder(full)
        return g, None

    # ---------------------------------------------------------------- the step
    def _core_step(
        self,
        st: dict[str, Any],
        h_in: Tensor | None,
        tac_in: Tensor | None,
        te_code: Tensor | None,
        sa: Tensor,
        eps: Tensor | None,
        post_in: Tensor | None,
        decode: bool,
        dec_skips: list[Tensor] | None,
        sa_tangents: Tensor | None = None,
    ) -> tuple[dict[str, Tensor], dict[str, Any]]:
        """One step of every recurrent part, shared by the window rollout and the belief API.

        h_in (B, g) | None: scene embedding of the input frame; tac_in (B, 48) | None: its
        taxels; te_code (B, te_out) | None (SVG-TE); sa (B, 2 * pose_dim) = cat(pose_0,
        pose of the frame being predicted); eps (B, z) | None: the latent noise; post_in:
        the posterior's input (the true target frame's embedding [+ taxels]) or None (z from
        the prior). st: the recurrent states ``pred``, ``prior``, ``post``, ``actp``; a new
        dict is returned (the old one is not modified). Returns ``g``, ``full`` (decoded
        frame, all channels, when ``decode``), ``tactile``, ``dpose`` (delta readout),
        ``mu_q``, ``lv_q``, ``mu_p``, ``lv_p`` (with a posterior) and, given ``sa_tangents
        (T, 2 * pose_dim)`` (tactile-pipeline models), ``tactile_tangent (T, B, 48)``: the
        derivative of the predicted taxels along those directions of ``sa``.
        """
        c = self.config
        st = dict(st)
        o: dict[str, Tensor] = {}
        step_tac = None
        if c.scene:
            if c.mmfm:
                hst = torch.cat([tac_in, h_in], 1)
                ms, mt = self.mmfm_scene(hst), self.mmfm_tactile(hst)
            else:
                ms, mt = h_in, None
            parts = [ms]
            if c.stochastic:
                pin = self._latent_input(h_in, tac_in)
                z, mu_p, lv_p, st["prior"] = self.prior.step_gauss(pin, st["prior"], eps)
                if post_in is not None:
                    z, mu_q, lv_q, st["post"] = self.posterior.step_gauss(post_in, st["post"], eps)
                    o.update(mu_q=mu_q, lv_q=lv_q, mu_p=mu_p, lv_p=lv_p)
                parts.append(z)
            parts.append(sa)
            if te_code is not None:
                parts.append(te_code)
            g, st["pred"] = self.predictor.step(torch.cat(parts, 1), st["pred"])
            o["g"] = g
            full = self.decoder(g, dec_skips) if decode else None
            if full is not None:
                o["full"] = full
            if c.tactile_pipeline:
                step_tac, st["actp"] = self._actp_step(mt, sa, tac_in, st["actp"], sa_tangents, o)
            elif c.tactile_image and full is not None:
                step_tac = image_to_taxels(full[:, 3:])
        else:  # tactile-only ACTP
            step_tac, st["actp"] = self._actp_step(tac_in, sa, tac_in, st["actp"], sa_tangents, o)
        o["tactile"] = step_tac
        if c.delta_readout:
            o["dpose"] = self.delta_head(self._delta_features(st, sa))
        return o, st

    def _actp_step(
        self,
        x: Tensor,
        sa: Tensor,
        tac_in: Tensor,
        state: Any,
        tangents: Tensor | None,
        o: dict[str, Tensor],
    ) -> tuple[Tensor, Any]:
        """The tactile pipeline's step; with ``tangents`` also its forward-mode derivative
        (into ``o["tactile_tangent"]``)."""
        if tangents is None:
            return self.actp.step(x, sa, tac_in, state)
        y, state, o["tactile_tangent"] = self.actp.step_jvp(x, sa, tac_in, state, tangents)
        return y, state

    # ---------------------------------------------------------------- readouts
    def _belief_features(self, st: dict[str, Any]) -> Tensor:
        """:func:`.heads.belief_features` of this model's recurrent states ``st``."""
        return heads.belief_features(self.config, st)

    def _delta_features(self, st: dict[str, Any], sa: Tensor) -> Tensor:
        """:func:`.heads.delta_features`: the delta readout's input (B, d)."""
        return heads.delta_features(self.config, st, sa)

    def _pose_units(self, head: Tensor) -> Tensor:
        """Readout head output (x/s, y/s, cos, sin) -> (x, y, cos, sin) with x, y in metres."""
        return heads.pose_units(head, self.config.pose_scale)

    def _delta_units(self, d: Tensor) -> Tensor:
        """Delta head output (dx / s, dy / s, dyaw) -> (dx, dy, dyaw) in m, rad."""
        return heads.delta_units(d, self.config.pose_scale)
