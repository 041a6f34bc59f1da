"""One world-model class for all seven predictors; the config's switches pick the blocks.

Time indexing (as in SVG): a window holds frames ``0 .. T-1``; frames ``0 .. c-1`` are the
context. Step ``i`` (``1 <= i < T``) reads input frame ``i-1`` and predicts frame ``i``.
Inputs are the true frames while ``i-1 < c`` and the model's own predictions afterwards
(autoregressive, also in training), so nothing after the context ever reaches the predictor.

Action conditioning follows the notes on the authors' SVG code (and the paper's
"past trajectory + planned actions concatenated into the LSTM chain"):
``state_action_i = cat(pose_0, pose_i)`` - the window's first (current-context) robot pose
plus the pose planned for the frame being predicted. Both are known at planning time.

Stochastic latent: ``z_i`` from the posterior ``q(z | frame i)`` in training and from the
learned prior ``p(z | frame i-1)`` at test time; the loss has ``beta * KL(q || p)``.

Latent fast path (our addition for planning, not in the paper): ``decode=False`` feeds the
predicted embedding ``g_i`` back as the next step's scene embedding instead of
``encode(decode(g_i))``; an auxiliary L1 (``latent_weight``) pulls ``g_i`` towards the
encoding of the true frame ``i`` so the two rollouts agree, and an object-pose readout head
on ``g_i`` (``pose_readout``) gives the controller the target object's pose without pixels.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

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
    kl_gaussian,
    taxels_to_image,
)
from .config import ModelConfig


def _tile(x: Any, reps: int) -> Any:
    """Repeat every tensor in a nested state ``reps`` times along the batch (row r -> r % B)."""
    if reps == 1 or x is None:
        return x
    if isinstance(x, Tensor):
        return x.repeat(reps, *([1] * (x.dim() - 1)))
    if isinstance(x, (list, tuple)):
        return type(x)(_tile(v, reps) for v in x)
    if isinstance(x, dict):
        return {k: _tile(v, reps) for k, v in x.items()}
    return x


def pose_features(object_pose: Tensor) -> Tensor:
    """Object pose target ``(..., 3)`` x, y, yaw (or ``(..., 4)`` x, y, cos, sin) ->
    ``(..., 4)`` x, y, cos yaw, sin yaw."""
    if object_pose.shape[-1] == 4:
        return object_pose
    if object_pose.shape[-1] != 3:
        raise ValueError(
            f"object_pose must be (..., 3) x, y, yaw or (..., 4) x, y, cos, sin; "
            f"got {tuple(object_pose.shape)}"
        )
    yaw = object_pose[..., 2]
    return torch.stack([object_pose[..., 0], object_pose[..., 1], yaw.cos(), yaw.sin()], -1)


class WorldModel(nn.Module):
    """Action-conditioned video and/or tactile predictor (SVG family, SPOTS family, ACTP).

    Attributes: ``config``, ``predicts_images``, ``predicts_taxels``, ``context``, ``horizon``.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        if not isinstance(config, ModelConfig):
            raise TypeError(f"config must be a ModelConfig, got {type(config).__name__}")
        self.config = c = config
        # cat(pose_0, pose_i) [+ step_input * (xy_i - xy_{i-1})], see ModelConfig.step_input
        self.sa_dim = 2 * c.pose_dim + (2 if c.step_input else 0)
        td = c.tactile_dim
        if c.scene:
            ch = 6 if c.tactile_image else 3
            self.encoder = Encoder(
                ch, c.g_dim, c.nf, c.norm, keep_input=c.scene_output != "absolute"
            )
            self.decoder = Decoder(ch, c.g_dim, c.nf, c.norm, output=c.scene_output)
            fused = c.g_dim + td if c.mmfm else c.g_dim
            if c.mmfm:
                self.mmfm_scene = MMFM(fused, c.norm)
                self.mmfm_tactile = MMFM(fused, c.norm)
            te = c.te_out if c.tactile_encoder else 0
            if c.tactile_encoder:
                self.tactile_encoder = TactileEncoder(c.context * td, c.te_hidden, c.te_out)
            zin = c.z_dim if c.stochastic else 0
            self.predictor = LSTMStack(
                fused + zin + self.sa_dim + te, c.g_dim, c.rnn_size, c.predictor_layers
            )
            if c.stochastic:
                prior_in = c.g_dim + td if c.prior_sees_tactile else c.g_dim
                self.posterior = GaussianLSTM(prior_in, c.z_dim, c.rnn_size, c.posterior_layers)
                self.prior = GaussianLSTM(prior_in, c.z_dim, c.rnn_size, c.prior_layers)
            if c.pose_readout:
                self.pose_head = PoseReadout(c.g_dim)
        if c.tactile_pipeline:
            actp_in = c.g_dim + td if c.scene else td
            self.actp = ACTPCell(actp_in, self.sa_dim, td, c.actp_hidden)
        if c.delta_readout:
            d_in = (
                (c.rnn_size if self._delta_reads("scene") else 0)
                + (c.actp_hidden if self._delta_reads("tactile") else 0)
                + (2 if c.delta_reads_step else 0)
            )
            self.delta_head = DeltaReadout(d_in)
            if c.patch_weight > 0:
                self.patch_head = DeltaReadout(d_in - (2 if c.delta_reads_step else 0), out_dim=2)
            self.register_buffer("delta_readout_trained", torch.zeros((), dtype=torch.bool))
        # Set once the pose head has seen targets in training; saved with the weights, so a
        # checkpoint says whether its readout means anything.
        self.register_buffer("pose_readout_trained", torch.zeros((), dtype=torch.bool))
        self._init_weights()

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

    def _init_weights(self) -> None:
        # SVG's init: conv weights N(0, 0.02), norm weights N(1, 0.02), biases 0.
        std = self.config.init_std
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.normal_(m.weight, 0.0, std)
                nn.init.zeros_(m.bias)
            elif isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
                nn.init.normal_(m.weight, 1.0, std)
                nn.init.zeros_(m.bias)
        if self.config.scene:  # a residual / masked decoder starts as the copy of its base
            self.decoder.init_output()

    # ---------------------------------------------------------------- the rollout
    # Data-parallel training sets ``noise_shard = (rank, world)``: every rank then draws the
    # noise of the *global* batch from the same RNG stream and keeps its own rows, so the
    # latent samples (and hence the update) do not depend on how the batch is split.
    noise_shard: tuple[int, int] | None = None

    def _randn(
        self, B: int, generator: torch.Generator | None, device: torch.device, dtype: torch.dtype
    ) -> Tensor:
        z = self.config.z_dim
        if self.noise_shard is None or generator is not None or not self.training:
            return torch.randn(B, z, generator=generator, device=device, dtype=dtype)
        rank, world = self.noise_shard
        full = torch.randn(B * world, z, generator=generator, device=device, dtype=dtype)
        return full[rank * B : (rank + 1) * B]

    def _scene_input(self, image: Tensor, tactile: Tensor | None) -> Tensor:
        if self.config.tactile_image:
            return torch.cat([image, taxels_to_image(tactile)], 1)
        return image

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
                pin = torch.cat([tac_in, h_in], 1) if c.prior_sees_tactile else h_in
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
        if tangents is None:
            return self.actp.step(x, sa, tac_in, state)
        y, state, o["tactile_tangent"] = self.actp.step_jvp(x, sa, tac_in, state, tangents)
        return y, state

    def _action(self, pose0: Tensor, prev: Tensor, pose_i: Tensor) -> Tensor:
        """The state-action input (B, sa_dim) of the step that predicts the frame at pose_i
        (B, 7), from the reference pose0 and the previous frame's pose prev (B, 7)."""
        parts = [pose0, pose_i]
        if self.config.step_input:
            parts.append(self.config.step_input * (pose_i[:, :2] - prev[:, :2]))
        return torch.cat(parts, 1)

    def _delta_reads(self, pipeline: str) -> bool:
        """Whether the delta readout reads ``pipeline`` ("scene" or "tactile")."""
        c = self.config
        exists = c.scene if pipeline == "scene" else c.tactile_pipeline
        return exists and c.delta_source in ("all", pipeline)

    def _belief_features(self, st: dict[str, Any]) -> Tensor:
        """The recurrent features the delta readout (and the patch head) read, per
        ``delta_source``: the top frame-predictor LSTM output and / or ACTP's second LSTM
        output, (B, rnn_size [+ actp_hidden]). The delta head also reads the step's scaled
        fingertip step (the last 2 of ``sa``) with ``delta_reads_step``."""
        feats = []
        if self._delta_reads("scene"):
            feats.append(st["pred"][-1][0])
        if self._delta_reads("tactile"):
            feats.append(st["actp"][1][0])
        return torch.cat(feats, 1)

    def _delta_features(self, st: dict[str, Any], sa: Tensor) -> Tensor:
        """The delta readout's input: ``_belief_features`` plus, with ``delta_reads_step``,
        the step's scaled fingertip step (the last 2 of ``sa``)."""
        feats = self._belief_features(st)
        if self.config.delta_reads_step:
            feats = torch.cat([feats, sa[:, -2:]], 1)
        return feats

    def _unroll(
        self,
        ctx_image: Tensor | None,
        ctx_tactile: Tensor | None,
        ctx_pose: Tensor,
        fut_pose: Tensor,
        expand: int = 1,
        mode: str = "prior",
        targets: dict[str, Tensor] | None = None,
        decode: bool = True,
        generator: torch.Generator | None = None,
    ) -> dict[str, Any]:
        """Run context steps at batch B0, then ``h`` predicted steps at batch ``B0 * expand``.

        ctx_image: (B0, c, 3, 64, 64) | None; ctx_tactile: (B0, c, 48) | None;
        ctx_pose: (B0, c, 7); fut_pose: (B0 * expand, h, 7), row r uses context row r % B0.
        mode: "prior" (test time) or "posterior" (training; needs ``targets`` with the true
        scene embeddings ``h`` (B, T-1, g) and taxels ``tactile`` (B, T-1, 48) of frames 1..).
        Returns per predicted step lists: image, tactile, g, pose, and (posterior) mu/logvar.
        """
        c = self.config
        B0, nc = ctx_pose.shape[:2]
        h_steps = fut_pose.shape[1]
        ref = ctx_pose
        pose0 = ctx_pose[:, 0]
        keys = ("image", "tactile", "tactile_image", "g", "pose", "dpose")
        keys = (*keys, "mu_q", "lv_q", "mu_p", "lv_p")
        out: dict[str, list[Tensor]] = {k: [] for k in keys}
        st: dict[str, Any] = {}
        te_code = None
        if c.scene:
            st["pred"] = self.predictor.init_state(B0, ref)
            if c.stochastic:
                st["prior"] = self.prior.init_state(B0, ref)
                if mode == "posterior":
                    st["post"] = self.posterior.init_state(B0, ref)
            # Context frames are encoded apart from the targets, so batch statistics of
            # training-mode BatchNorm never mix future frames into the predictor's inputs.
            x = ctx_image.flatten(0, 1)
            xt = ctx_tactile.flatten(0, 1) if c.tactile_image else None
            h_ctx, sk_ctx = self.encoder(self._scene_input(x, xt))
            h_ctx = h_ctx.unflatten(0, (B0, nc))
            sk_ctx = [s.unflatten(0, (B0, nc)) for s in sk_ctx]
            if c.tactile_encoder:
                te_code = self.tactile_encoder(ctx_tactile)
        if c.tactile_pipeline:
            st["actp"] = self.actp.init_state(B0, ref)

        h_in = skips = tac_in = None
        prev_g = prev_full = prev_tac = None  # outputs of the previous step
        last_sk = None  # skips of the last context frame (skips="last_observed")
        total = nc - 1 + h_steps
        for i in range(1, total + 1):
            if i == nc and expand > 1:  # the candidates branch off after the shared context
                st = _tile(st, expand)
                te_code = _tile(te_code, expand)
                pose0 = _tile(pose0, expand)
            B = B0 if i < nc else B0 * expand
            pose_i = ctx_pose[:, i] if i < nc else fut_pose[:, i - nc]
            prev = ctx_pose[:, i - 1] if i - 1 < nc else fut_pose[:, i - 1 - nc]
            sa = self._action(pose0, _tile(prev, pose_i.shape[0] // prev.shape[0]), pose_i)
            if i - 1 < nc:  # input is a true context frame
                if c.scene:
                    h_in = _tile(h_ctx[:, i - 1], B // B0)
                    skips = [_tile(s[:, i - 1], B // B0) for s in sk_ctx] if decode else None
                    last_sk = skips
                if ctx_tactile is not None:
                    tac_in = _tile(ctx_tactile[:, i - 1], B // B0)
            else:  # input is the model's own prediction of frame i-1
                tac_in = prev_tac
                if c.scene and decode:
                    h_in, skips = self.encoder(prev_full)
                elif c.scene:  # latent mode: feed the predicted embedding back
                    h_in, skips = prev_g, None
            eps = post_in = None
            if c.scene and c.stochastic:
                eps = self._randn(B, generator, ref.device, h_in.dtype)
                if mode == "posterior":
                    post_in = targets["h"][:, i - 1]
                    if c.prior_sees_tactile:
                        post_in = torch.cat([targets["tactile"][:, i - 1], post_in], 1)
            dec_sk = skips if c.skips == "current" else last_sk
            o, st = self._core_step(st, h_in, tac_in, te_code, sa, eps, post_in, decode, dec_sk)
            if c.scene:
                prev_g, prev_full = o["g"], o.get("full")
                if i >= nc:
                    if "mu_q" in o:
                        for k in ("mu_q", "lv_q", "mu_p", "lv_p"):
                            out[k].append(o[k])
                    out["g"].append(o["g"])
                    if prev_full is not None:
                        out["image"].append(prev_full[:, :3])
                        if c.tactile_image:
                            out["tactile_image"].append(prev_full[:, 3:])
                    if c.pose_readout:
                        out["pose"].append(self.pose_head(o["g"]))
            prev_tac = o["tactile"]
            if i >= nc and prev_tac is not None:
                out["tactile"].append(prev_tac)
            if i >= nc and "dpose" in o:
                out["dpose"].append(o["dpose"])
        return out

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Same as :meth:`loss` (so DistributedDataParallel can wrap the model)."""
        return self.loss(batch)

    # ---------------------------------------------------------------- batch helpers
    def _check_batch(self, batch: dict[str, Tensor]) -> tuple[Tensor | None, Tensor | None, Tensor]:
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

    def _pose_units(self, head: Tensor) -> Tensor:
        """Readout head output (x/s, y/s, cos, sin) -> (x, y, cos, sin) with x, y in metres."""
        s = self.config.pose_scale
        return torch.cat([head[..., :2] * s, head[..., 2:]], -1) if s != 1.0 else head

    def pose_loss(self, pred: Tensor, target: Tensor) -> Tensor:
        """MSE of readouts ``pred (..., 4)`` (x, y in m, cos, sin) against object poses
        ``target (..., 3|4)``, with x, y in units of ``pose_scale``."""
        s = self.config.pose_scale
        d = pred.float() - pose_features(target.float())
        return torch.cat([d[..., :2] / s, d[..., 2:]], -1).pow(2).mean()

    def rollout(
        self,
        batch: dict[str, Tensor],
        mode: str = "prior",
        decode: bool = True,
        generator: torch.Generator | None = None,
        with_targets: bool = False,
    ) -> dict[str, Any]:
        """Predict frames ``c .. T-1`` of a batch of windows from its first ``c`` frames.

        batch: ``image (B, T, 3, 64, 64)``, ``tactile (B, T, 48)``, ``pose (B, T, 7)``; any
        ``T > c`` (evaluation may run beyond the training horizon). ``mode``: "prior" (test
        time) or "posterior" (training). Returns ``image (B, T-c, 3, 64, 64) | None``,
        ``tactile (B, T-c, 48) | None``, ``object_pose (B, T-c, 4) | None`` (x, y, cos, sin of
        the target object, from the latent), ``g (B, T-c, g_dim) | None`` and, for
        "posterior", ``kl (B, T-c)``. ``with_targets`` (implied by "posterior") also returns
        ``h_target (B, T-c, g_dim)``, the encodings of the true predicted frames.
        """
        if mode not in ("prior", "posterior"):
            raise ValueError(f"mode={mode!r}; allowed: 'prior', 'posterior'")
        c = self.config
        image, tactile, pose = self._check_batch(batch)
        nc = c.context
        targets = None
        if (mode == "posterior" or with_targets) and c.scene:
            x = image[:, 1:].flatten(0, 1)
            xt = tactile[:, 1:].flatten(0, 1) if c.tactile_image else None
            h_t, _ = self.encoder(self._scene_input(x, xt))
            targets = {"h": h_t.unflatten(0, image[:, 1:].shape[:2])}
            if c.prior_sees_tactile:
                targets["tactile"] = tactile[:, 1:]
        out = self._unroll(
            image[:, :nc] if image is not None else None,
            tactile[:, :nc] if tactile is not None else None,
            pose[:, :nc],
            pose[:, nc:],
            mode=mode,
            targets=targets,
            decode=decode,
            generator=generator,
        )
        res: dict[str, Any] = {
            k: torch.stack(out[k], 1) if out[k] else None
            for k in ("image", "tactile", "tactile_image", "g")
        }
        res["object_pose"] = self._pose_units(torch.stack(out["pose"], 1)) if out["pose"] else None
        # pose change since the last context frame (x, y, yaw in m, rad; delta readout)
        res["pose_change"] = (
            self._delta_units(torch.stack(out["dpose"], 1)).cumsum(1) if out["dpose"] else None
        )
        if out["mu_q"]:
            parts = tuple(torch.stack(out[k], 1) for k in ("mu_q", "lv_q", "mu_p", "lv_p"))
            res["kl"] = kl_gaussian(*(x.float() for x in parts))  # fp32 also under bf16
            res["kl_parts"] = parts
        if targets is not None:
            res["h_target"] = targets["h"][:, nc - 1 :]
        return res

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Training loss on a ``PushDataset`` batch (posterior latent, autoregressive).

        Paper terms: L1 scene + beta * KL + tactile_weight * L1 tactile (SPOTS; MSE for
        ACTP; SVTG's taxels are channels of its L1 image). Our auxiliary terms: latent L1
        (``latent_weight``) and, when the batch has ``object_pose (B, T, 3|4)``, the pose
        readout MSE (``pose_weight``) and, with ``delta_readout``, the pose change since the
        last context frame (``delta_weight``). Per-step terms are averaged over the horizon.
        Returns the scalar loss and a dict of float terms (for logging). A model with
        ``objective="control"`` trains with :meth:`loss_control` instead.
        """
        c = self.config
        if c.objective == "control":
            return self.loss_control(batch)
        nc = c.context
        r = self.rollout(batch, mode="posterior" if c.stochastic else "prior", with_targets=True)
        terms: dict[str, Tensor] = {}
        total = torch.zeros((), device=batch["pose"].device)
        if c.scene:
            target = batch["image"][:, nc:].float()
            pred = r["image"].float()
            terms["scene_l1"] = (pred - target).abs().mean()
            total = total + terms["scene_l1"]
            if c.tactile_image:  # SVTG: the taxel image channels are part of its L1
                tac_img = taxels_to_image(batch["tactile"][:, nc:].flatten(0, 1))
                pred_img = r["tactile_image"].flatten(0, 1).float()
                terms["tactile_img_l1"] = (pred_img - tac_img).abs().mean()
                total = total + terms["tactile_img_l1"]
            if c.stochastic:
                if c.free_bits > 0 or c.kl_balance > 0:
                    kl_loss, terms["kl"] = self._kl_terms(*r["kl_parts"])
                else:  # the paper's term
                    kl_loss = terms["kl"] = r["kl"].float().mean()
                total = total + c.beta * kl_loss
            if c.latent_weight > 0:
                terms["latent"] = (r["g"].float() - r["h_target"].detach().float()).abs().mean()
                total = total + c.latent_weight * terms["latent"]
            if c.pose_readout and "object_pose" in batch:
                tgt = batch["object_pose"]
                # Two readouts: of the predicted latents (what planning uses) and of the true
                # frames' encodings (so the head reads observed scenes too).
                lp = self.pose_loss(r["object_pose"], tgt[:, nc:])
                lo = self.pose_loss(self._pose_units(self.pose_head(r["h_target"])), tgt[:, nc:])
                terms["pose"] = 0.5 * (lp + lo)
                total = total + c.pose_weight * terms["pose"]
                if self.training:
                    self.pose_readout_trained.fill_(True)
        if c.delta_readout and "object_pose" in batch:
            op = batch["object_pose"].float()
            if op.shape[-1] != 3:
                raise ValueError("the delta readout needs object_pose (B, T, 3) x, y, yaw targets")
            ref = op[:, nc - 1 : nc]
            terms["pose_change"] = self.delta_loss(r["pose_change"], op[:, nc:] - ref)
            total = total + c.delta_weight * terms["pose_change"]
            if self.training:
                self.delta_readout_trained.fill_(True)
        if c.tactile_pipeline:
            tt = batch["tactile"][:, nc:].float()
            d = r["tactile"].float() - tt
            terms["tactile"] = d.abs().mean() if c.tactile_loss == "l1" else (d**2).mean()
            total = total + c.tactile_weight * terms["tactile"]
        terms = {k: float(v.detach()) for k, v in terms.items()}
        terms["loss"] = float(total.detach())
        return total, terms

    @torch.no_grad()
    def evaluate_batch(
        self, batch: dict[str, Tensor], generator: torch.Generator | None = None
    ) -> dict[str, float]:
        """Test-time (prior) MAEs on a batch: ``scene_mae`` and/or ``tactile_mae``."""
        c = self.config
        r = self.rollout(batch, mode="prior", generator=generator)
        res = {}
        if r["image"] is not None:
            res["scene_mae"] = float((r["image"] - batch["image"][:, c.context :]).abs().mean())
        if r["tactile"] is not None:
            d = r["tactile"] - batch["tactile"][:, c.context :]
            res["tactile_mae"] = float(d.abs().mean())
        return res

    def predict(
        self,
        context: dict[str, Tensor | None],
        future_poses: Tensor,
        n_samples: int = 1,
        generator: torch.Generator | None = None,
        decode: bool = True,
    ) -> dict[str, Tensor | None]:
        """Batched planning rollouts of K candidate pose sequences from one shared context.

        context: ``image (c, 3, 64, 64)`` float [0, 1] (None for ACTP), ``tactile (c, 48)``
        normalised (None allowed for SVG), ``pose (c, 7)`` normalised; future_poses
        ``(K, h, 7)`` normalised. The context is processed once per latent sample and then
        shared by all K candidates (no Python loop over candidates). Row ``k * n + s`` of the
        outputs is candidate k, latent sample s. ``generator`` seeds the prior's samples.
        ``decode=False`` is the latent fast path (no pixels decoded or re-encoded).

        Returns ``image (K*n, h, 3, 64, 64) | None`` (None in latent mode / ACTP),
        ``tactile (K*n, h, 48) | None``, ``object_pose (K*n, h, 3) | None`` (x, y, yaw of the
        target object from the latent readout; None unless the readout was trained).
        Runs in inference mode and in eval mode (restored afterwards).
        """
        c = self.config
        if not isinstance(n_samples, int) or n_samples < 1:
            raise ValueError(f"n_samples={n_samples!r}; must be an int >= 1")
        if "pose" not in context or context["pose"] is None:
            raise ValueError("context needs 'pose' (c, 7)")
        dev = next(self.parameters()).device
        pose = torch.as_tensor(context["pose"], dtype=torch.float32, device=dev)
        if pose.dim() != 2 or pose.shape[1] != c.pose_dim or pose.shape[0] != c.context:
            raise ValueError(
                f"context['pose'] must be ({c.context}, {c.pose_dim}); got {tuple(pose.shape)}"
            )
        fut = torch.as_tensor(future_poses, dtype=torch.float32, device=dev)
        if fut.dim() != 3 or fut.shape[2] != c.pose_dim or fut.shape[1] < 1:
            raise ValueError(f"future_poses must be (K, h, {c.pose_dim}); got {tuple(fut.shape)}")
        K = fut.shape[0]

        def ctx_tensor(key: str, shape: tuple[int, ...], needed: bool) -> Tensor | None:
            v = context.get(key)
            if v is None:
                if needed:
                    raise ValueError(f"model {c.name!r} needs context[{key!r}] {shape}")
                return None
            v = torch.as_tensor(v, dtype=torch.float32, device=dev)
            if tuple(v.shape) != shape:
                raise ValueError(f"context[{key!r}] must be {shape}; got {tuple(v.shape)}")
            return v.unsqueeze(0).expand(n_samples, *shape)

        image = ctx_tensor("image", (c.context, 3, 64, 64), c.scene)
        tactile = ctx_tensor("tactile", (c.context, c.tactile_dim), self.needs_tactile)
        was_training = self.training
        if was_training:  # skip the module walk (ms per call) when already in eval
            self.eval()
        try:
            with torch.inference_mode():
                out = self._unroll(
                    image if c.scene else None,
                    tactile,
                    pose.unsqueeze(0).expand(n_samples, -1, -1),
                    fut.repeat_interleave(n_samples, 0),
                    expand=K,
                    mode="prior",
                    decode=decode,
                    generator=generator,
                )
        finally:
            if was_training:
                self.train()
        res: dict[str, Tensor | None] = {
            "image": torch.stack(out["image"], 1).float() if out["image"] else None,
            "tactile": torch.stack(out["tactile"], 1).float() if out["tactile"] else None,
            "object_pose": None,
        }
        if out["pose"] and self.predicts_object_pose:
            p = self._pose_units(torch.stack(out["pose"], 1).float())
            yaw = torch.atan2(p[..., 3], p[..., 2])
            res["object_pose"] = torch.stack([p[..., 0], p[..., 1], yaw], -1)
        return res

    # ---------------------------------------------------------------- belief-state API
    # A belief state is a plain dict, carried by the caller over a whole episode:
    #   t         int, observations filtered so far (0: nothing seen yet)
    #   batch     int, rows B (one per independent episode)
    #   pose0     (B, pose_dim) the first observed pose: the reference of every action input
    #             sa = cat(pose0, pose_i) (as the window's first pose in training)
    #   pose      (B, pose_dim) the last observed pose
    #   h         (B, g_dim) embedding of the last observed frame (scene models)
    #   skips     4 encoder maps of the last observed frame (scene models; decoder skips),
    #             and the frame itself as a fifth (scene_output "residual" / "masked": the
    #             decoder's base)
    #   tactile   (B, 48) the last observed normalised taxels (models that read taxels)
    #   tac_hist  (B, c, 48) the last c taxels, oldest first (SVG-TE's encoder input)
    #   pred, prior, post   LSTM states [(h, c)] * layers of the frame predictor, the
    #             learned prior and the posterior (scene / stochastic models)
    #   actp      the tactile pipeline's two LSTM states (SPOTS family, ACTP)
    # All tensors are float32 on the model's device; nothing in a state is modified in place.

    def initial_state(self, batch: int = 1) -> dict[str, Any]:
        """An empty belief for ``batch`` episodes (``t == 0``); see the state contents above."""
        if not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch={batch!r}; must be an int >= 1")
        return {"t": 0, "batch": batch}

    def _encode(self, image: Tensor, tactile: Tensor | None) -> tuple[Tensor, list[Tensor]]:
        """image (N, 3, 64, 64), tactile (N, 48) | None -> h (N, g), skips."""
        xt = tactile if self.config.tactile_image else None
        return self.encoder(self._scene_input(image, xt))

    def _post_input(self, h: Tensor, tactile: Tensor | None) -> Tensor:
        return torch.cat([tactile, h], 1) if self.config.prior_sees_tactile else h

    def _observe_step(
        self,
        state: dict[str, Any],
        enc: tuple[Tensor, list[Tensor]] | None,
        tactile: Tensor | None,
        pose: Tensor,
        latent: str,
        generator: torch.Generator | None,
        decode: bool,
    ) -> tuple[dict[str, Any], dict[str, Tensor]]:
        """One filtering step on an encoded frame (h, skips) | None, taxels (B, 48) | None
        and pose (B, 7). Returns the new state and the step's one-step predictions of this
        frame (empty at t == 0)."""
        c = self.config
        B = pose.shape[0]
        if state["t"] == 0:
            new: dict[str, Any] = {"t": 1, "batch": B, "pose0": pose, "pose": pose}
            if c.scene:
                new["h"], new["skips"] = enc
                new["pred"] = self.predictor.init_state(B, pose)
                if c.stochastic:
                    new["prior"] = self.prior.init_state(B, pose)
                    new["post"] = self.posterior.init_state(B, pose)
            if self.needs_tactile:
                new["tactile"] = tactile
                new["tac_hist"] = tactile[:, None].expand(B, c.context, -1)
            if c.tactile_pipeline:
                new["actp"] = self.actp.init_state(B, pose)
            return new, {}
        sa = self._action(state["pose0"], state["pose"], pose)
        tac_hist = te_code = None
        if self.needs_tactile:
            tac_hist = torch.cat([state["tac_hist"][:, 1:], tactile[:, None]], 1)
            if c.tactile_encoder:
                te_code = self.tactile_encoder(tac_hist)
        eps = post_in = None
        if c.scene and c.stochastic:
            eps = self._randn(B, generator, pose.device, pose.dtype)
            if latent == "posterior":
                post_in = self._post_input(enc[0], tactile)
        rec = {k: state[k] for k in ("pred", "prior", "post", "actp") if k in state}
        o, rec = self._core_step(
            rec, state.get("h"), state.get("tactile"), te_code, sa, eps, post_in, decode,
            state.get("skips"),
        )  # fmt: skip
        if c.patch_weight > 0:  # filter steps only: imagine (the planner's hot path) skips it
            o["patch"] = self.patch_head(self._belief_features(rec))
        new = {**state, **rec, "t": state["t"] + 1, "pose": pose}
        if c.scene:
            new["h"], new["skips"] = enc
        if self.needs_tactile:
            new["tactile"], new["tac_hist"] = tactile, tac_hist
        return new, o

    def _check_state(self, state: Any, need_obs: bool) -> None:
        if not isinstance(state, dict) or "t" not in state or "batch" not in state:
            raise ValueError("state must be a belief dict from initial_state() / observe()")
        if need_obs and state["t"] < 1:
            raise ValueError("the belief has no observation yet: call observe(state, obs) first")

    def observe(
        self,
        state: dict[str, Any],
        obs: dict[str, Tensor | None],
        latent: str = "posterior",
        generator: torch.Generator | None = None,
    ) -> dict[str, Any]:
        """One filtering step per real control step; returns the new belief.

        obs: ``image (B, 3, 64, 64)`` float [0, 1] (scene models), ``tactile (B, 48)``
        normalised (models that read taxels), ``pose (B, 7)`` normalised; the batch dim may
        be left out for B = 1. ``latent``: "posterior" (z inferred from the observed frame,
        the teacher-forced filter of training) or "prior" (z sampled from the prior; with
        the same ``generator`` this reproduces :meth:`predict`'s context steps). Runs in
        eval mode without gradients (the mode is restored).
        """
        c = self.config
        self._check_state(state, need_obs=False)
        if latent not in ("posterior", "prior"):
            raise ValueError(f"latent={latent!r}; allowed: 'posterior', 'prior'")
        dev = next(self.parameters()).device
        B = state["batch"]

        def get(key: str, shape: tuple[int, ...], needed: bool) -> Tensor | None:
            v = obs.get(key)
            if v is None:
                if needed:
                    raise ValueError(f"model {c.name!r} needs obs[{key!r}] (B, {shape})")
                return None
            v = torch.as_tensor(v, dtype=torch.float32, device=dev)
            if tuple(v.shape) == shape:
                v = v.unsqueeze(0)
            if tuple(v.shape) != (B, *shape):
                raise ValueError(f"obs[{key!r}] must be {(B, *shape)}; got {tuple(v.shape)}")
            return v

        pose = get("pose", (c.pose_dim,), True)
        image = get("image", (3, 64, 64), c.scene)
        tactile = get("tactile", (c.tactile_dim,), self.needs_tactile)
        was_training = self.training
        if was_training:
            self.eval()
        try:
            with torch.no_grad():
                enc = self._encode(image, tactile) if c.scene else None
                new, _ = self._observe_step(
                    state, enc, tactile if self.needs_tactile else None, pose, latent,
                    generator, decode=False,
                )  # fmt: skip
        finally:
            if was_training:
                self.train()
        return new

    def _imagine(
        self,
        state: dict[str, Any],
        fut: Tensor,
        noise_rows: int,
        generator: torch.Generator | None,
        decode: bool,
        jac_rows: bool = False,
    ) -> dict[str, list[Tensor]]:
        """Prior rollout of N = fut.shape[0] rows from a belief of B rows (row r continues
        belief row r % B) with ``noise_rows`` latent draws per step shared as row r ->
        draw r % noise_rows. fut (N, H, 7). Returns per-step lists g, full, tactile, dpose
        and, with ``jac_rows``, ``tactile_jac`` (N, 48, 2): d taxels of step 1 / d the
        first planned pose's x, y (forward mode through the tactile pipeline, in the same
        step; the taxels of step 1 depend on the candidate only through that pose)."""
        c = self.config
        B, N, H = state["batch"], fut.shape[0], fut.shape[1]
        if N % B or N % noise_rows:
            raise ValueError(f"{N} rollout rows are not a multiple of {B} and {noise_rows}")
        reps = N // B
        rec = _tile({k: state[k] for k in ("pred", "prior", "post", "actp") if k in state}, reps)
        pose0 = _tile(state["pose0"], reps)
        last_pose = _tile(state["pose"], reps)
        te_code = None
        if c.tactile_encoder:
            te_code = _tile(self.tactile_encoder(state["tac_hist"]), reps)
        last_h = _tile(state.get("h"), reps)
        last_sk = _tile(state.get("skips"), reps) if decode or c.skips == "last_observed" else None
        tac_in = _tile(state.get("tactile"), reps)
        h_in, skips = last_h, last_sk
        out: dict[str, list[Tensor]] = {"g": [], "full": [], "tactile": [], "dpose": []}
        prev: dict[str, Tensor] = {}
        for j in range(H):
            if j > 0:
                tac_in = prev["tactile"]
                if c.scene and decode:
                    h_in, skips = self.encoder(prev["full"])
                elif c.scene:
                    h_in, skips = prev["g"], None
            sa = self._action(pose0, last_pose if j == 0 else fut[:, j - 1], fut[:, j])
            eps = None
            if c.scene and c.stochastic:
                draw = self._randn(noise_rows, generator, fut.device, fut.dtype)
                eps = draw.repeat(N // noise_rows, 1)
            dec_sk = skips if c.skips == "current" else last_sk
            tangents = None
            if j == 0 and jac_rows:
                if not c.tactile_pipeline:
                    raise ValueError(
                        f"taxel_jacobian needs a tactile pipeline; model {c.name!r} has none"
                    )
                # d sa / d (x, y) of the planned pose: sa = cat(pose0, pose_i [, gain * step])
                tangents = torch.zeros(2, sa.shape[1], dtype=sa.dtype, device=sa.device)
                tangents[0, c.pose_dim], tangents[1, c.pose_dim + 1] = 1.0, 1.0
                if c.step_input:
                    k = 2 * c.pose_dim
                    tangents[0, k], tangents[1, k + 1] = c.step_input, c.step_input
            prev, rec = self._core_step(
                rec, h_in, tac_in, te_code, sa, eps, None, decode, dec_sk, tangents
            )
            if tangents is not None:
                out["tactile_jac"] = prev["tactile_tangent"].permute(1, 2, 0)  # (N, 48, 2)
            for k in ("g", "full", "tactile", "dpose"):
                if prev.get(k) is not None:
                    out[k].append(prev[k])
        return out

    def imagine(
        self,
        state: dict[str, Any],
        future_poses: Tensor,
        n_samples: int = 1,
        decode: bool = False,
        generator: torch.Generator | None = None,
        taxel_jacobian: bool = False,
    ) -> dict[str, Tensor | None]:
        """Roll the prior out for K candidates from one belief (B = 1), no context re-encoded.

        future_poses (K, H, 7) normalised planned poses. Common random numbers: each step
        draws ``n_samples`` latent noises, shared by all K candidates (identical candidates
        get identical predictions). Row ``k * n + s`` is candidate k under draw s.
        ``decode``: pixel mode (decode every frame and re-encode it) or the latent fast path.
        ``taxel_jacobian``: also ``tactile_jacobian (K*n, 48, 2)``, d step-1 taxels /
        d (x, y) of the first planned pose (normalised units; tactile-pipeline models).

        Returns ``g (K*n, H, g_dim) | None``, ``image (K*n, H, 3, 64, 64) | None`` (decode),
        ``tactile (K*n, H, 48) | None``, ``object_pose (K*n, H, 3) | None`` (absolute
        readout x, y, yaw; trained readouts only), ``pose_change (K*n, H, 3) | None`` (x, y,
        yaw change of the target object relative to its last observed pose, m / rad; trained
        delta readouts only), all float32. Eval mode, no gradients.
        """
        c = self.config
        self._check_state(state, need_obs=True)
        if state["batch"] != 1:
            raise ValueError(f"imagine plans from one belief (batch 1); got {state['batch']}")
        if not isinstance(n_samples, int) or n_samples < 1:
            raise ValueError(f"n_samples={n_samples!r}; must be an int >= 1")
        dev = next(self.parameters()).device
        fut = torch.as_tensor(future_poses, dtype=torch.float32, device=dev)
        if fut.dim() != 3 or fut.shape[2] != c.pose_dim or fut.shape[1] < 1:
            raise ValueError(f"future_poses must be (K, H, {c.pose_dim}); got {tuple(fut.shape)}")
        was_training = self.training
        if was_training:
            self.eval()
        try:
            with torch.no_grad():
                o = self._imagine(
                    state, fut.repeat_interleave(n_samples, 0), n_samples, generator, decode,
                    jac_rows=taxel_jacobian,
                )  # fmt: skip
        finally:
            if was_training:
                self.train()

        def stack(k: str) -> Tensor | None:
            return torch.stack(o[k], 1).float() if o[k] else None

        full = stack("full")
        res: dict[str, Tensor | None] = {
            "g": stack("g"),
            "image": full[:, :, :3] if full is not None else None,
            "tactile": stack("tactile"),
            "object_pose": None,
            "pose_change": None,
        }
        if res["g"] is not None and self.predicts_object_pose:
            with torch.no_grad():
                p = self._pose_units(self.pose_head(res["g"]))
            res["object_pose"] = torch.stack(
                [p[..., 0], p[..., 1], torch.atan2(p[..., 3], p[..., 2])], -1
            )
        if o["dpose"] and self.predicts_pose_change:
            res["pose_change"] = self._delta_units(torch.stack(o["dpose"], 1).float()).cumsum(1)
        if taxel_jacobian:
            res["tactile_jacobian"] = o["tactile_jac"].float()
        return res

    def decode_latents(self, state: dict[str, Any], g: Tensor) -> Tensor:
        """Pixels of latent-mode predictions (the best few candidates): g (N, H, g_dim) ->
        (N, H, 3, 64, 64) float [0, 1], decoded with the skips of the last observed frame."""
        self._check_state(state, need_obs=True)
        if not self.config.scene:
            raise ValueError(f"model {self.config.name!r} has no scene decoder")
        if g.dim() != 3 or g.shape[-1] != self.config.g_dim:
            raise ValueError(f"g must be (N, H, {self.config.g_dim}); got {tuple(g.shape)}")
        N, H = g.shape[:2]
        was_training = self.training
        if was_training:
            self.eval()
        try:
            with torch.no_grad():
                sk = _tile(state["skips"], N * H // state["batch"])
                img = self.decoder(g.flatten(0, 1), sk)[:, :3]
        finally:
            if was_training:
                self.train()
        return img.unflatten(0, (N, H)).float()

    def _delta_units(self, d: Tensor) -> Tensor:
        """Delta head output (dx / s, dy / s, dyaw) -> (dx, dy, dyaw) in m, rad."""
        s = self.config.pose_scale
        return torch.cat([d[..., :2] * s, d[..., 2:]], -1)

    # ---------------------------------------------------------------- training for control
    def _kl_terms(
        self, mu_q: Tensor, lv_q: Tensor, mu_p: Tensor, lv_p: Tensor
    ) -> tuple[Tensor, Tensor]:
        """(B, S, z) Gaussians -> (the KL term of the loss, the plain mean KL for logging).

        With ``kl_balance`` alpha: alpha * KL(sg(q) || p) + (1 - alpha) * KL(q || sg(p));
        with ``free_bits`` f: each step's batch-mean KL counts as max(KL, f)."""
        c = self.config
        mu_q, lv_q, mu_p, lv_p = (x.float() for x in (mu_q, lv_q, mu_p, lv_p))
        plain = kl_gaussian(mu_q, lv_q, mu_p, lv_p)  # (B, S)
        if c.kl_balance > 0:
            a = c.kl_balance
            kl = a * kl_gaussian(mu_q.detach(), lv_q.detach(), mu_p, lv_p) + (1 - a) * kl_gaussian(
                mu_q, lv_q, mu_p.detach(), lv_p.detach()
            )
        else:
            kl = plain
        per_step = kl.mean(0)
        if c.free_bits > 0:
            per_step = per_step.clamp_min(c.free_bits)
        return per_step.mean(), plain.mean()

    def delta_loss(self, pred: Tensor, target: Tensor) -> Tensor:
        """MSE of pose changes ``pred (..., 3)`` (m, m, rad) against ``target (..., 3)``, x, y
        in units of ``pose_scale``, the yaw error wrapped to (-pi, pi]."""
        s = self.config.pose_scale
        d = pred.float() - target.float()
        yaw = torch.atan2(torch.sin(d[..., 2]), torch.cos(d[..., 2]))
        return torch.cat([d[..., :2] / s, yaw[..., None]], -1).pow(2).mean()

    def _mirror_loss(self, pred: Tensor, target: Tensor) -> Tensor:
        """The mirror term of pair differences ``(..., 3)``: ``delta_loss``, or with
        ``mirror_on="yaw"`` the MSE of the wrapped yaw error only."""
        if self.config.mirror_on == "pose":
            return self.delta_loss(pred, target)
        d = pred[..., 2].float() - target[..., 2].float()
        return torch.atan2(torch.sin(d), torch.cos(d)).pow(2).mean()

    def loss_control(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Training for control on whole trials (``objective="control"``).

        Filter (teacher-forced posterior, one step per frame) frames ``0 .. t0-1`` with t0
        drawn uniformly from ``[c, T - overshoot]`` (torch's global RNG), then roll the
        prior out open loop for ``overshoot`` steps (pixel mode). Losses, each averaged over
        every predicted frame (the filter's one-step predictions of frames 1 .. t0-1 and the
        open-loop ones of t0 .. t0+overshoot-1): scene L1, taxels (L1 / MSE), latent L1,
        beta * KL of the filter steps (free bits / KL balancing), and with ``object_pose
        (B, T, 3)`` in the batch the absolute readout MSE and the delta readout's MSE on the
        object's pose change: per step while filtering, relative to the last observed pose
        (frame t0-1) in the open loop. With ``mirror_weight`` and ``group (B,)`` in the batch:
        the delta loss on the difference between the two rows of each mirrored pair (same
        actions, mirrored patch), open loop and branches (``mirror``). With ``patch_weight``
        and ``patch_cell (B, 2)``: the patch head's MSE after every filtered frame (``patch``).
        """
        c = self.config
        image, tactile, pose = self._check_batch(batch)
        B, T = pose.shape[:2]
        L = c.overshoot
        if T < c.context + L:
            raise ValueError(
                f"objective 'control' needs trials of T >= context + overshoot = "
                f"{c.context + L} frames; got T={T}"
            )
        branch_m = None
        if c.uses_branches:
            if "branch_pose" not in batch:
                raise ValueError(
                    "branch_weight / branch_contrast > 0 need branch_pose, branch_tactile, "
                    "branch_object_pose and branch_start in the batch (data collected with "
                    "--branches, PushDataset(branches=True))"
                )
            starts = [int(b) for b in batch["branch_start"][0]]
            usable = [m for m, b in enumerate(starts) if c.context <= b + 1 <= T - L]
            if not usable:
                raise ValueError(
                    f"no branch start {starts} leaves the context ({c.context} frames) and "
                    f"the overshoot ({L}) inside T={T} frames"
                )
            branch_m = usable[int(torch.randint(len(usable), (1,)))]
            t0 = starts[branch_m] + 1  # the filter has seen frames 0 .. branch start
        else:
            t0 = int(torch.randint(c.context, T - L + 1, (1,)))
        n = t0 + L  # frames used
        pairs = self._mirror_pairs(batch) if c.mirror_weight > 0 else None
        mirror: list[Tensor] = []
        enc_all = None
        if c.scene:
            h_all, sk_all = self._encode(
                image[:, :n].flatten(0, 1),
                tactile[:, :n].flatten(0, 1) if c.tactile_image else None,
            )
            h_all = h_all.unflatten(0, (B, n))
            sk_all = [s.unflatten(0, (B, n)) for s in sk_all]
        tac = tactile if self.needs_tactile else None
        state = self.initial_state(B)
        steps: list[dict[str, Tensor]] = []
        latent = "posterior" if c.stochastic else "prior"
        for t in range(t0):
            if c.scene:
                enc_all = (h_all[:, t], [s[:, t] for s in sk_all])
            state, o = self._observe_step(
                state, enc_all, tac[:, t] if tac is not None else None, pose[:, t], latent,
                None, decode=c.scene,
            )  # fmt: skip
            if t > 0:
                steps.append(o)
        ol = self._imagine(state, pose[:, t0:n], B, None, decode=c.scene)

        def cat(key: str) -> Tensor | None:
            xs = [o[key] for o in steps if key in o and o[key] is not None] + ol.get(key, [])
            return torch.stack(xs, 1) if xs else None

        terms: dict[str, Tensor] = {}
        total = torch.zeros((), device=pose.device)
        if c.scene:
            full = cat("full").float()  # (B, n-1, ch, 64, 64): frames 1 .. n-1
            terms["scene_l1"] = (full[:, :, :3] - image[:, 1:n].float()).abs().mean()
            total = total + terms["scene_l1"]
            if c.tactile_image:
                tac_img = taxels_to_image(tactile[:, 1:n].flatten(0, 1)).unflatten(0, (B, n - 1))
                terms["tactile_img_l1"] = (full[:, :, 3:] - tac_img).abs().mean()
                total = total + terms["tactile_img_l1"]
            g = cat("g").float()
            if c.latent_weight > 0:
                terms["latent"] = (g - h_all[:, 1:n].detach().float()).abs().mean()
                total = total + c.latent_weight * terms["latent"]
            if c.stochastic and steps:
                kq = [
                    torch.stack([o[k] for o in steps], 1) for k in ("mu_q", "lv_q", "mu_p", "lv_p")
                ]
                kl_loss, terms["kl"] = self._kl_terms(*kq)
                total = total + c.beta * kl_loss
            if c.pose_readout and "object_pose" in batch:
                tgt = batch["object_pose"][:, 1:n]
                lp = self.pose_loss(self._pose_units(self.pose_head(g)), tgt)
                lo = self.pose_loss(self._pose_units(self.pose_head(h_all[:, 1:n])), tgt)
                terms["pose"] = 0.5 * (lp + lo)
                total = total + c.pose_weight * terms["pose"]
                if self.training:
                    self.pose_readout_trained.fill_(True)
        if c.tactile_pipeline:
            d = cat("tactile").float() - tactile[:, 1:n].float()
            terms["tactile"] = d.abs().mean() if c.tactile_loss == "l1" else (d**2).mean()
            total = total + c.tactile_weight * terms["tactile"]
        if c.delta_readout and "object_pose" in batch:
            op = batch["object_pose"].float()
            op = op[..., :3] if op.shape[-1] == 3 else None
            if op is None:
                raise ValueError("the delta readout needs object_pose (B, T, 3) x, y, yaw targets")
            inc = self._delta_units(cat("dpose").float())  # (B, n-1, 3)
            pred = torch.cat([inc[:, : t0 - 1], inc[:, t0 - 1 :].cumsum(1)], 1)
            ref = torch.cat([op[:, : t0 - 1], op[:, t0 - 1 : t0].expand(B, L, 3)], 1)
            change = op[:, 1:n] - ref
            terms["pose_change"] = self.delta_loss(pred, change)
            total = total + c.delta_weight * terms["pose_change"]
            if self.training:
                self.delta_readout_trained.fill_(True)
            if pairs is not None:  # the open loop's part (relative to frame t0-1)
                a, b = pairs
                ol_p, ol_t = pred[:, t0 - 1 :], change[:, t0 - 1 :]
                mirror.append(self._mirror_loss(ol_p[a] - ol_p[b], ol_t[a] - ol_t[b]))
        if c.patch_weight > 0:
            total = total + c.patch_weight * self._patch_term(batch, steps, terms)
        if branch_m is not None:
            total = total + self._branch_terms(batch, branch_m, state, t0, terms, pairs, mirror)
        if mirror:
            terms["mirror"] = torch.stack(mirror).mean()
            total = total + c.mirror_weight * terms["mirror"]
        out = {k: float(v.detach()) for k, v in terms.items()}
        out["loss"] = float(total.detach())
        out["t0"] = float(t0)
        return total, out

    def _patch_term(self, batch: dict[str, Tensor], steps: list[dict], terms: dict) -> Tensor:
        """MSE of the patch head after every filtered frame 1 .. t0-1 against the trial's
        ``patch_cell (B, 2)`` (NaN rows, trials without a known patch, are left out); adds
        ``patch`` to ``terms``."""
        if "patch_cell" not in batch:
            raise ValueError(
                "patch_weight > 0 needs each trial's patch_cell (B, 2) in the batch "
                "(PushDataset(ground_truth=True) items of simulated data carry it)"
            )
        known = ~torch.isnan(batch["patch_cell"]).any(-1)  # (B,)
        if not steps or not bool(known.any()):
            return torch.zeros((), device=batch["pose"].device)
        pred = torch.stack([o["patch"] for o in steps], 1).float()  # (B, t0-1, 2)
        tgt = batch["patch_cell"].float()[:, None]
        terms["patch"] = (pred[known] - tgt[known]).pow(2).mean()
        return terms["patch"]

    @staticmethod
    def _mirror_pairs(batch: dict[str, Tensor]) -> tuple[Tensor, Tensor] | None:
        """Rows (a, b) of the batch that are the two members of a mirrored-pair group
        (``group (B,)``, -1 none; a group with other than two rows is left out), or None."""
        if "group" not in batch:
            raise ValueError(
                "mirror_weight > 0 needs each trial's group (B,) in the batch "
                "(PushDataset items carry it)"
            )
        g = batch["group"].reshape(-1).tolist()
        rows: dict[int, list[int]] = {}
        for i, k in enumerate(g):
            if k >= 0:
                rows.setdefault(k, []).append(i)
        ab = [r for r in rows.values() if len(r) == 2]
        if not ab:
            return None
        idx = torch.tensor(ab, device=batch["group"].device)
        return idx[:, 0], idx[:, 1]

    def _branch_terms(
        self,
        batch: dict[str, Tensor],
        m: int,
        state: dict[str, Any],
        t0: int,
        terms: dict,
        pairs: tuple[Tensor, Tensor] | None = None,
        mirror: list[Tensor] | None = None,
    ) -> Tensor:
        """Losses of branch point m from the belief ``state`` that has filtered frames
        0 .. t0-1 (t0 - 1 = the branch start): the prior rolled out in latent mode (the
        planner's fast path) along every branch's poses, one latent draw per trial shared by
        its branches (common random numbers, as in planning). Adds ``branch_pose``,
        ``branch_contrast`` and ``branch_tactile`` to ``terms``; returns their weighted sum.
        With mirrored ``pairs`` (rows a, b sharing their branches' actions) appends the
        branches' mirror term to ``mirror``."""
        c = self.config
        fut = batch["branch_pose"][:, m].float()  # (B, N, H, 7)
        B, N = fut.shape[:2]
        # rows branch-major (row n * B + b continues belief row b, draw b)
        o = self._imagine(state, fut.transpose(0, 1).flatten(0, 1), B, None, decode=False)

        def per_branch(xs: list[Tensor]) -> Tensor:  # H x (N*B, d) -> (B, N, H, d)
            return torch.stack(xs, 1).float().unflatten(0, (N, B)).transpose(0, 1)

        pred = self._delta_units(per_branch(o["dpose"])).cumsum(2)
        last = batch["object_pose"][:, t0 - 1].float()  # (B, 3)
        target = batch["branch_object_pose"][:, m].float() - last[:, None, None]
        target = torch.cat(
            [target[..., :2], torch.atan2(torch.sin(target[..., 2:]), torch.cos(target[..., 2:]))],
            -1,
        )
        total = torch.zeros((), device=fut.device)
        terms["branch_pose"] = self.delta_loss(pred, target)
        terms["branch_contrast"] = self.delta_loss(
            pred - pred.mean(1, keepdim=True), target - target.mean(1, keepdim=True)
        )
        total = total + c.branch_weight * terms["branch_pose"]
        total = total + c.branch_contrast * terms["branch_contrast"]
        if pairs is not None and mirror is not None:
            a, b = pairs
            mirror.append(self._mirror_loss(pred[a] - pred[b], target[a] - target[b]))
        if c.tactile_pipeline and o["tactile"]:
            d = per_branch(o["tactile"]) - batch["branch_tactile"][:, m].float()
            terms["branch_tactile"] = d.abs().mean() if c.tactile_loss == "l1" else (d**2).mean()
            total = total + c.branch_weight * c.tactile_weight * terms["branch_tactile"]
        return total

    @torch.no_grad()
    def rollout_belief(
        self,
        batch: dict[str, Tensor],
        observed: int | None = None,
        decode: bool = False,
        generator: torch.Generator | None = None,
        latent: str = "posterior",
    ) -> dict[str, Tensor | None]:
        """Evaluation through the belief API on a batch of windows: filter the first
        ``observed`` frames (default: the context) of each row, then imagine the rest with
        the prior (one noise draw per row and step).

        batch: ``image (B, T, 3, 64, 64)``, ``tactile (B, T, 48)``, ``pose (B, T, 7)``.
        Returns ``tactile (B, T-o, 48) | None``, ``image (B, T-o, 3, 64, 64) | None``
        (decode), ``g``, ``object_pose (B, T-o, 4) | None`` (absolute readout, x, y, cos,
        sin) and ``pose_change (B, T-o, 3) | None`` (relative to frame o-1; trained delta
        readouts only). Eval mode (restored afterwards).
        """
        c = self.config
        image, tactile, pose = self._check_batch(batch)
        B, T = pose.shape[:2]
        o = c.context if observed is None else observed
        if not isinstance(o, int) or not 1 <= o < T:
            raise ValueError(f"observed={observed!r}; must be an int in [1, {T - 1}]")
        was_training = self.training
        if was_training:
            self.eval()
        try:
            enc = None
            if c.scene:
                h_all, sk_all = self._encode(
                    image[:, :o].flatten(0, 1),
                    tactile[:, :o].flatten(0, 1) if c.tactile_image else None,
                )
                h_all = h_all.unflatten(0, (B, o))
                sk_all = [s.unflatten(0, (B, o)) for s in sk_all]
            state = self.initial_state(B)
            tac = tactile if self.needs_tactile else None
            for t in range(o):
                if c.scene:
                    enc = (h_all[:, t], [s[:, t] for s in sk_all])
                state, _ = self._observe_step(
                    state, enc, tac[:, t] if tac is not None else None, pose[:, t],
                    latent if c.stochastic else "prior", generator, decode=False,
                )  # fmt: skip
            out = self._imagine(state, pose[:, o:], B, generator, decode)
        finally:
            if was_training:
                self.train()

        def stack(k: str) -> Tensor | None:
            return torch.stack(out[k], 1).float() if out[k] else None

        full = stack("full")
        g = stack("g")
        res: dict[str, Tensor | None] = {
            "g": g,
            "image": full[:, :, :3] if full is not None else None,
            "tactile": stack("tactile"),
            "object_pose": self._pose_units(self.pose_head(g))
            if g is not None and self.predicts_object_pose
            else None,
            "pose_change": None,
        }
        if out["dpose"] and self.predicts_pose_change:
            res["pose_change"] = self._delta_units(stack("dpose")).cumsum(1)
        return res
