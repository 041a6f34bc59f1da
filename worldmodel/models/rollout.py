"""Window rollouts: predict frames ``c .. T-1`` of windows from their first ``c`` frames
(training with the paper's objective, evaluation) and batched planning rollouts of K
candidate pose sequences from one shared context (:meth:`WindowRollout.predict`).

Time indexing (as in SVG): step ``i`` (``1 <= i < T``) reads input frame ``i-1`` and
predicts frame ``i``; inputs are the true frames while ``i-1 < c`` and the model's own
predictions afterwards (autoregressive, also in training).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from .blocks import kl_gaussian
from .heads import pose_xy_yaw
from .step import KL_KEYS, StepCore, eval_mode, stack_steps, tile

_STEP_KEYS = ("image", "tactile", "tactile_image", "g", "pose", "dpose")


class WindowRollout(StepCore):
    """Rollouts of whole windows: :meth:`rollout`, :meth:`evaluate_batch`, :meth:`predict`."""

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
        out: dict[str, list[Tensor]] = {k: [] for k in (*_STEP_KEYS, *KL_KEYS)}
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
            h_ctx, sk_ctx = self._encode_frames(ctx_image, ctx_tactile)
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
                st = tile(st, expand)
                te_code = tile(te_code, expand)
                pose0 = tile(pose0, expand)
            B = B0 if i < nc else B0 * expand
            pose_i = ctx_pose[:, i] if i < nc else fut_pose[:, i - nc]
            prev = ctx_pose[:, i - 1] if i - 1 < nc else fut_pose[:, i - 1 - nc]
            sa = self._action(pose0, tile(prev, pose_i.shape[0] // prev.shape[0]), pose_i)
            if i - 1 < nc:  # input is a true context frame
                if c.scene:
                    h_in = tile(h_ctx[:, i - 1], B // B0)
                    skips = [tile(s[:, i - 1], B // B0) for s in sk_ctx] if decode else None
                    last_sk = skips
                if ctx_tactile is not None:
                    tac_in = tile(ctx_tactile[:, i - 1], B // B0)
            else:  # input is the model's own prediction of frame i-1
                tac_in = prev_tac
                if c.scene:
                    h_in, skips = self._feedback(prev_g, prev_full, decode)
            eps = post_in = None
            if self.draws_latents:
                eps = self._randn(B, generator, ref.device, h_in.dtype)
                if mode == "posterior":
                    tac_t = targets["tactile"][:, i - 1] if c.prior_sees_tactile else None
                    post_in = self._latent_input(targets["h"][:, i - 1], tac_t)
            dec_sk = skips if c.skips == "current" else last_sk
            o, st = self._core_step(st, h_in, tac_in, te_code, sa, eps, post_in, decode, dec_sk)
            if c.scene:
                prev_g, prev_full = o["g"], o.get("full")
                if i >= nc:
                    if "mu_q" in o:
                        for k in KL_KEYS:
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
            targets = {"h": self._encode_frames(image, tactile, slice(1, None))[0]}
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
            k: stack_steps(out[k]) for k in ("image", "tactile", "tactile_image", "g")
        }
        res["object_pose"] = self._pose_units(torch.stack(out["pose"], 1)) if out["pose"] else None
        # pose change since the last context frame (x, y, yaw in m, rad; delta readout)
        res["pose_change"] = (
            self._delta_units(torch.stack(out["dpose"], 1)).cumsum(1) if out["dpose"] else None
        )
        if out["mu_q"]:
            parts = tuple(torch.stack(out[k], 1) for k in KL_KEYS)
            res["kl"] = kl_gaussian(*(x.float() for x in parts))  # fp32 also under bf16
            res["kl_parts"] = parts
        if targets is not None:
            res["h_target"] = targets["h"][:, nc - 1 :]
        return res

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
        with eval_mode(self), torch.inference_mode():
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
        res: dict[str, Tensor | None] = {
            "image": stack_steps(out["image"], as_float=True),
            "tactile": stack_steps(out["tactile"], as_float=True),
            "object_pose": None,
        }
        if out["pose"] and self.predicts_object_pose:
            p = self._pose_units(torch.stack(out["pose"], 1).float())
            res["object_pose"] = pose_xy_yaw(p)
        return res
