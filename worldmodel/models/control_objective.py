"""Training for control on whole trials (``objective="control"``, issue 10), through the
belief API: filter a trial up to a random step, then roll the prior out open loop, as the
controller does; with the counterfactual terms that ask the belief for what only the trial
reveals (branches, mirrored pairs, the hidden patch).

Shapes: a batch of trials ``image (B, T, 3, 64, 64)``, ``tactile (B, T, 48)``, ``pose (B, T,
7)``, ``object_pose (B, T, 3)``; branches ``branch_pose (B, M, N, H, 7)``, ``branch_tactile
(B, M, N, H, 48)``, ``branch_object_pose (B, M, N, H, 3)``, ``branch_start (B, M)``;
mirrored pairs ``group (B,)``; the hidden patch ``patch_cell (B, 2)``.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from .belief import BeliefAPI
from .blocks import taxels_to_image
from .losses import (
    LossTerms,
    delta_loss,
    delta_targets,
    kl_terms,
    mirror_loss,
    mirror_pairs,
    readout_loss,
    tactile_error,
    wrap_angle,
)
from .step import KL_KEYS


def _joined(
    steps: list[dict[str, Tensor]], open_loop: dict[str, list[Tensor]], key: str
) -> Tensor | None:
    """The filter's one-step predictions then the open loop's, ``(B, S, ...)`` | None."""
    xs = [o[key] for o in steps if key in o and o[key] is not None] + open_loop.get(key, [])
    return torch.stack(xs, 1) if xs else None


class ControlObjective(BeliefAPI):
    """:meth:`loss_control` and its counterfactual terms (branches, mirror, patch)."""

    def _control_start(self, batch: dict[str, Tensor], T: int) -> tuple[int, int | None]:
        """The first open-loop frame t0 (drawn with torch's global RNG) and, with branches,
        the branch point m whose start is frame t0 - 1 (else None)."""
        c = self.config
        L = c.overshoot
        if not c.uses_branches:
            return int(torch.randint(c.context, T - L + 1, (1,))), None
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
        m = usable[int(torch.randint(len(usable), (1,)))]
        return starts[m] + 1, m  # the filter has seen frames 0 .. branch start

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
        t0, branch_m = self._control_start(batch, T)
        n = t0 + L  # frames used
        pairs = mirror_pairs(batch) if c.mirror_weight > 0 else None
        mirror: list[Tensor] = []
        enc = self._encode_frames(image, tactile, slice(None, n)) if c.scene else None
        state, steps = self._filter(enc, tactile, pose, t0, "posterior", None, decode=c.scene)
        ol = self._imagine(state, pose[:, t0:n], B, None, decode=c.scene)

        acc = LossTerms(pose.device)
        if c.scene:
            h_all = enc[0]
            full = _joined(steps, ol, "full").float()  # (B, n-1, ch, 64, 64): frames 1 .. n-1
            acc.add("scene_l1", (full[:, :, :3] - image[:, 1:n].float()).abs().mean())
            if c.tactile_image:
                tac_img = taxels_to_image(tactile[:, 1:n].flatten(0, 1)).unflatten(0, (B, n - 1))
                acc.add("tactile_img_l1", (full[:, :, 3:] - tac_img).abs().mean())
            g = _joined(steps, ol, "g").float()
            if c.latent_weight > 0:
                d = g - h_all[:, 1:n].detach().float()
                acc.add("latent", d.abs().mean(), c.latent_weight)
            if c.stochastic and steps:
                kq = [torch.stack([o[k] for o in steps], 1) for k in KL_KEYS]
                kl_loss, kl = kl_terms(*kq, c.free_bits, c.kl_balance)
                acc.add("kl", kl, c.beta, loss=kl_loss)
            if c.pose_readout and "object_pose" in batch:
                pred = self._pose_units(self.pose_head(g))
                observed = self._pose_units(self.pose_head(h_all[:, 1:n]))
                pose = readout_loss(pred, observed, batch["object_pose"][:, 1:n], c.pose_scale)
                acc.add("pose", pose, c.pose_weight)
                if self.training:
                    self.pose_readout_trained.fill_(True)
        if c.tactile_pipeline:
            d = _joined(steps, ol, "tactile").float() - tactile[:, 1:n].float()
            acc.add("tactile", tactile_error(d, c.tactile_loss), c.tactile_weight)
        if c.delta_readout and "object_pose" in batch:
            op = delta_targets(batch)
            inc = self._delta_units(_joined(steps, ol, "dpose").float())  # (B, n-1, 3)
            pred = torch.cat([inc[:, : t0 - 1], inc[:, t0 - 1 :].cumsum(1)], 1)
            ref = torch.cat([op[:, : t0 - 1], op[:, t0 - 1 : t0].expand(B, L, 3)], 1)
            change = op[:, 1:n] - ref
            acc.add("pose_change", delta_loss(pred, change, c.pose_scale), c.delta_weight)
            if self.training:
                self.delta_readout_trained.fill_(True)
            if pairs is not None:  # the open loop's part (relative to frame t0-1)
                a, b = pairs
                ol_p, ol_t = pred[:, t0 - 1 :], change[:, t0 - 1 :]
                pred_ab, true_ab = ol_p[a] - ol_p[b], ol_t[a] - ol_t[b]
                mirror.append(mirror_loss(pred_ab, true_ab, c.mirror_on, c.pose_scale))
        if c.patch_weight > 0:
            patch = self._patch_term(batch, steps)
            if patch is not None:
                acc.add("patch", patch, c.patch_weight)
        if branch_m is not None:
            sub, mirrored = self._branch_terms(batch, branch_m, state, t0, acc.terms, pairs)
            acc.add_unlogged(sub)
            if mirrored is not None:
                mirror.append(mirrored)
        if mirror:
            acc.add("mirror", torch.stack(mirror).mean(), c.mirror_weight)
        out = acc.floats()
        out["t0"] = float(t0)
        return acc.total, out

    def _patch_term(self, batch: dict[str, Tensor], steps: list[dict]) -> Tensor | None:
        """MSE of the patch head after every filtered frame 1 .. t0-1 against the trial's
        ``patch_cell (B, 2)``; NaN rows (trials without a known patch) are left out, None
        when no row (or no filtered step) is left."""
        if "patch_cell" not in batch:
            raise ValueError(
                "patch_weight > 0 needs each trial's patch_cell (B, 2) in the batch "
                "(PushDataset(ground_truth=True) items of simulated data carry it)"
            )
        known = ~torch.isnan(batch["patch_cell"]).any(-1)  # (B,)
        if not steps or not bool(known.any()):
            return None
        pred = torch.stack([o["patch"] for o in steps], 1).float()  # (B, t0-1, 2)
        tgt = batch["patch_cell"].float()[:, None]
        return (pred[known] - tgt[known]).pow(2).mean()

    def _branch_terms(
        self,
        batch: dict[str, Tensor],
        m: int,
        state: dict[str, Any],
        t0: int,
        terms: dict[str, Tensor],
        pairs: tuple[Tensor, Tensor] | None = None,
    ) -> tuple[Tensor, Tensor | None]:
        """Losses of branch point m from the belief ``state`` that has filtered frames
        0 .. t0-1 (t0 - 1 = the branch start): the prior rolled out in latent mode (the
        planner's fast path) along every branch's poses, one latent draw per trial shared by
        its branches (common random numbers, as in planning). Adds ``branch_pose``,
        ``branch_contrast`` and ``branch_tactile`` to ``terms``; returns their weighted sum
        and, with mirrored ``pairs`` (rows a, b sharing their branches' actions), the
        branches' mirror term (else None)."""
        c = self.config
        s = c.pose_scale
        fut = batch["branch_pose"][:, m].float()  # (B, N, H, 7)
        B, N = fut.shape[:2]
        # rows branch-major (row n * B + b continues belief row b, draw b)
        o = self._imagine(state, fut.transpose(0, 1).flatten(0, 1), B, None, decode=False)

        def per_branch(xs: list[Tensor]) -> Tensor:  # H x (N*B, d) -> (B, N, H, d)
            return torch.stack(xs, 1).float().unflatten(0, (N, B)).transpose(0, 1)

        pred = self._delta_units(per_branch(o["dpose"])).cumsum(2)
        last = batch["object_pose"][:, t0 - 1].float()  # (B, 3)
        target = batch["branch_object_pose"][:, m].float() - last[:, None, None]
        target = torch.cat([target[..., :2], wrap_angle(target[..., 2:])], -1)
        acc = LossTerms(fut.device, terms)
        acc.add("branch_pose", delta_loss(pred, target, s), c.branch_weight)
        contrast = delta_loss(
            pred - pred.mean(1, keepdim=True), target - target.mean(1, keepdim=True), s
        )
        acc.add("branch_contrast", contrast, c.branch_contrast)
        mirrored = None
        if pairs is not None:
            a, b = pairs
            mirrored = mirror_loss(pred[a] - pred[b], target[a] - target[b], c.mirror_on, s)
        if c.tactile_pipeline and o["tactile"]:
            d = per_branch(o["tactile"]) - batch["branch_tactile"][:, m].float()
            weight = c.branch_weight * c.tactile_weight
            acc.add("branch_tactile", tactile_error(d, c.tactile_loss), weight)
        return acc.total, mirrored
