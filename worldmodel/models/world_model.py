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

The class is assembled from one module per idea:

==========================  =========================================================
:mod:`.networks`            encoders, decoders, LSTMs, ACTP per config; SVG's init
:mod:`.heads`               pose / delta / patch readout heads and their units
:mod:`.step`                the recurrent step and its inputs (:class:`StepCore`)
:mod:`.rollout`             window rollouts and planning rollouts (``rollout``, ``predict``)
:mod:`.belief`              the belief API (``observe``, ``imagine``, ``rollout_belief``)
:mod:`.losses`              the loss terms both objectives share
:mod:`.paper_objective`     ``objective="paper"``
:mod:`.control_objective`   ``objective="control"`` with branches, mirror and patch terms
==========================  =========================================================
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import heads, losses, networks
from .config import ModelConfig
from .control_objective import ControlObjective
from .heads import pose_features
from .paper_objective import PaperObjective

__all__ = ["WorldModel", "pose_features"]


class WorldModel(PaperObjective, ControlObjective):
    """Action-conditioned video and/or tactile predictor (SVG family, SPOTS family, ACTP).

    Attributes: ``config``, ``predicts_images``, ``predicts_taxels``, ``context``, ``horizon``.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        if not isinstance(config, ModelConfig):
            raise TypeError(f"config must be a ModelConfig, got {type(config).__name__}")
        self.config = c = config
        self.sa_dim = networks.state_action_dim(c)
        # Registration order = parameter-init order (torch's RNG) = state-dict order.
        networks.add_scene_pipeline(self, c)
        heads.add_pose_head(self, c)
        networks.add_tactile_pipeline(self, c)
        heads.add_delta_heads(self, c)
        # Set once the pose head has seen targets in training; saved with the weights, so a
        # checkpoint says whether its readout means anything.
        self.register_buffer("pose_readout_trained", torch.zeros((), dtype=torch.bool))
        self._init_weights()

    def _init_weights(self) -> None:
        networks.init_weights(self, self.config)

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
        if self.config.objective == "control":
            return self.loss_control(batch)
        return self._loss_paper(batch)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Same as :meth:`loss` (so DistributedDataParallel can wrap the model)."""
        return self.loss(batch)

    def pose_loss(self, pred: Tensor, target: Tensor) -> Tensor:
        """MSE of readouts ``pred (..., 4)`` (x, y in m, cos, sin) against object poses
        ``target (..., 3|4)``, with x, y in units of ``pose_scale``."""
        return losses.pose_loss(pred, target, self.config.pose_scale)

    def delta_loss(self, pred: Tensor, target: Tensor) -> Tensor:
        """MSE of pose changes ``pred (..., 3)`` (m, m, rad) against ``target (..., 3)``, x, y
        in units of ``pose_scale``, the yaw error wrapped to (-pi, pi]."""
        return losses.delta_loss(pred, target, self.config.pose_scale)

    def _kl_terms(
        self, mu_q: Tensor, lv_q: Tensor, mu_p: Tensor, lv_p: Tensor
    ) -> tuple[Tensor, Tensor]:
        """:func:`.losses.kl_terms` with this model's ``free_bits`` and ``kl_balance``."""
        c = self.config
        return losses.kl_terms(mu_q, lv_q, mu_p, lv_p, c.free_bits, c.kl_balance)
