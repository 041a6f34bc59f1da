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
        self.sa_dim = 2 * c.pose_dim
        td = c.tactile_dim
        if c.scene:
            ch = 6 if c.tactile_image else 3
            self.encoder = Encoder(ch, c.g_dim, c.nf, c.norm)
            self.decoder = Decoder(ch, c.g_dim, c.nf, c.norm)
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
        keys = ("image", "tactile", "tactile_image", "g", "pose", "mu_q", "lv_q", "mu_p", "lv_p")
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
        total = nc - 1 + h_steps
        for i in range(1, total + 1):
            if i == nc and expand > 1:  # the candidates branch off after the shared context
                st = _tile(st, expand)
                te_code = _tile(te_code, expand)
                pose0 = _tile(pose0, expand)
            B = B0 if i < nc else B0 * expand
            pose_i = ctx_pose[:, i] if i < nc else fut_pose[:, i - nc]
            sa = torch.cat([pose0, pose_i], 1)
            if i - 1 < nc:  # input is a true context frame
                if c.scene:
                    h_in = _tile(h_ctx[:, i - 1], B // B0)
                    skips = [_tile(s[:, i - 1], B // B0) for s in sk_ctx] if decode else None
                if ctx_tactile is not None:
                    tac_in = _tile(ctx_tactile[:, i - 1], B // B0)
            else:  # input is the model's own prediction of frame i-1
                tac_in = prev_tac
                if c.scene and decode:
                    h_in, skips = self.encoder(prev_full)
                elif c.scene:  # latent mode: feed the predicted embedding back
                    h_in, skips = prev_g, None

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
                    eps = self._randn(B, generator, ref.device, h_in.dtype)
                    z, mu_p, lv_p, st["prior"] = self.prior.step_gauss(pin, st["prior"], eps)
                    if mode == "posterior":
                        ht = targets["h"][:, i - 1]
                        if c.prior_sees_tactile:
                            ht = torch.cat([targets["tactile"][:, i - 1], ht], 1)
                        z, mu_q, lv_q, st["post"] = self.posterior.step_gauss(ht, st["post"], eps)
                        if i >= nc:
                            out["mu_q"].append(mu_q)
                            out["lv_q"].append(lv_q)
                            out["mu_p"].append(mu_p)
                            out["lv_p"].append(lv_p)
                    parts.append(z)
                parts.append(sa)
                if te_code is not None:
                    parts.append(te_code)
                g, st["pred"] = self.predictor.step(torch.cat(parts, 1), st["pred"])
                full = self.decoder(g, skips) if decode else None
                if c.tactile_pipeline:
                    step_tac, st["actp"] = self.actp.step(mt, sa, tac_in, st["actp"])
                elif c.tactile_image and full is not None:
                    step_tac = image_to_taxels(full[:, 3:])
                prev_g, prev_full = g, full
                if i >= nc:
                    out["g"].append(g)
                    if full is not None:
                        out["image"].append(full[:, :3])
                        if c.tactile_image:
                            out["tactile_image"].append(full[:, 3:])
                    if c.pose_readout:
                        out["pose"].append(self.pose_head(g))
            else:  # tactile-only ACTP
                step_tac, st["actp"] = self.actp.step(tac_in, sa, tac_in, st["actp"])
            prev_tac = step_tac
            if i >= nc and step_tac is not None:
                out["tactile"].append(step_tac)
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
        if out["mu_q"]:
            res["kl"] = kl_gaussian(  # in fp32 also under bf16 autocast
                *(torch.stack(out[k], 1).float() for k in ("mu_q", "lv_q", "mu_p", "lv_p"))
            )
        if targets is not None:
            res["h_target"] = targets["h"][:, nc - 1 :]
        return res

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Training loss on a ``PushDataset`` batch (posterior latent, autoregressive).

        Paper terms: L1 scene + beta * KL + tactile_weight * L1 tactile (SPOTS; MSE for
        ACTP; SVTG's taxels are channels of its L1 image). Our auxiliary terms: latent L1
        (``latent_weight``) and, when the batch has ``object_pose (B, T, 3|4)``, the pose
        readout MSE (``pose_weight``). Per-step terms are averaged over the horizon.
        Returns the scalar loss and a dict of float terms (for logging).
        """
        c = self.config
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
                terms["kl"] = r["kl"].float().mean()
                total = total + c.beta * terms["kl"]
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
            self.train(was_training)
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
