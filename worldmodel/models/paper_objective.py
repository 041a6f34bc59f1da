"""The paper's training objective (``objective="paper"``) on windows of ``c + horizon``
frames: the posterior latent at every step, autoregressive frames (:meth:`.rollout`).

Paper terms: L1 scene + beta * KL + tactile_weight * L1 tactile (SPOTS; MSE for ACTP;
SVTG's taxels are channels of its L1 image). Our auxiliary terms: latent L1
(``latent_weight``) and, when the batch has ``object_pose (B, T, 3|4)``, the pose readout
MSE (``pose_weight``) and, with ``delta_readout``, the pose change since the last context
frame (``delta_weight``). Per-step terms are averaged over the horizon.
"""

from __future__ import annotations

from torch import Tensor

from .blocks import taxels_to_image
from .losses import LossTerms, delta_loss, delta_targets, kl_terms, readout_loss, tactile_error
from .rollout import WindowRollout


class PaperObjective(WindowRollout):
    """:meth:`_loss_paper`, the loss of ``objective="paper"``."""

    def _loss_paper(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """The paper objective's loss on a ``PushDataset`` batch (see the module docstring)
        and its terms as floats."""
        c = self.config
        nc = c.context
        r = self.rollout(batch, mode="posterior" if c.stochastic else "prior", with_targets=True)
        acc = LossTerms(batch["pose"].device)
        if c.scene:
            target = batch["image"][:, nc:].float()
            acc.add("scene_l1", (r["image"].float() - target).abs().mean())
            if c.tactile_image:  # SVTG: the taxel image channels are part of its L1
                tac_img = taxels_to_image(batch["tactile"][:, nc:].flatten(0, 1))
                pred_img = r["tactile_image"].flatten(0, 1).float()
                acc.add("tactile_img_l1", (pred_img - tac_img).abs().mean())
            if c.stochastic:
                if c.free_bits > 0 or c.kl_balance > 0:
                    kl_loss, kl = kl_terms(*r["kl_parts"], c.free_bits, c.kl_balance)
                else:  # the paper's term
                    kl_loss = kl = r["kl"].float().mean()
                acc.add("kl", kl, c.beta, loss=kl_loss)
            if c.latent_weight > 0:
                d = r["g"].float() - r["h_target"].detach().float()
                acc.add("latent", d.abs().mean(), c.latent_weight)
            if c.pose_readout and "object_pose" in batch:
                tgt = batch["object_pose"][:, nc:]
                observed = self._pose_units(self.pose_head(r["h_target"]))
                pose = readout_loss(r["object_pose"], observed, tgt, c.pose_scale)
                acc.add("pose", pose, c.pose_weight)
                if self.training:
                    self.pose_readout_trained.fill_(True)
        if c.delta_readout and "object_pose" in batch:
            op = delta_targets(batch)
            change = op[:, nc:] - op[:, nc - 1 : nc]
            pose_change = delta_loss(r["pose_change"], change, c.pose_scale)
            acc.add("pose_change", pose_change, c.delta_weight)
            if self.training:
                self.delta_readout_trained.fill_(True)
        if c.tactile_pipeline:
            d = r["tactile"].float() - batch["tactile"][:, nc:].float()
            acc.add("tactile", tactile_error(d, c.tactile_loss), c.tactile_weight)
        return acc.total, acc.floats()
