"""Loss terms shared by the training objectives (pure functions of tensors) and
:class:`LossTerms`, the named terms of one loss with their weighted sum.

Shapes: taxel errors ``(B, S, 48)``; latent Gaussians ``mu, logvar (B, S, z)``; pose
readouts ``(..., 4)`` (x, y in m, cos, sin) against object poses ``(..., 3 | 4)``; pose
changes ``(..., 3)`` (dx, dy in m, dyaw in rad). Position errors are measured in units of
``pose_scale`` so that they weigh like the cos / sin (or yaw) errors.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from .blocks import kl_gaussian
from .heads import pose_features

# ``ModelConfig.tactile_loss``: the paper's L1 for SPOTS, MSE for the standalone ACTP.
TACTILE_ERRORS: dict[str, Callable[[Tensor], Tensor]] = {
    "l1": lambda d: d.abs().mean(),
    "mse": lambda d: (d**2).mean(),
}


def tactile_error(d: Tensor, kind: str) -> Tensor:
    """Mean taxel error of differences ``d`` (predicted - true) per ``tactile_loss``."""
    return TACTILE_ERRORS[kind](d)


def wrap_angle(x: Tensor) -> Tensor:
    """Angles -> (-pi, pi]."""
    return torch.atan2(torch.sin(x), torch.cos(x))


def kl_terms(
    mu_q: Tensor,
    lv_q: Tensor,
    mu_p: Tensor,
    lv_p: Tensor,
    free_bits: float = 0.0,
    kl_balance: float = 0.0,
) -> tuple[Tensor, Tensor]:
    """(B, S, z) Gaussians -> (the KL term of the loss, the plain mean KL for logging).

    With ``kl_balance`` alpha: alpha * KL(sg(q) || p) + (1 - alpha) * KL(q || sg(p));
    with ``free_bits`` f: each step's batch-mean KL counts as max(KL, f)."""
    mu_q, lv_q, mu_p, lv_p = (x.float() for x in (mu_q, lv_q, mu_p, lv_p))
    plain = kl_gaussian(mu_q, lv_q, mu_p, lv_p)  # (B, S)
    if kl_balance > 0:
        a = kl_balance
        kl = a * kl_gaussian(mu_q.detach(), lv_q.detach(), mu_p, lv_p) + (1 - a) * kl_gaussian(
            mu_q, lv_q, mu_p.detach(), lv_p.detach()
        )
    else:
        kl = plain
    per_step = kl.mean(0)
    if free_bits > 0:
        per_step = per_step.clamp_min(free_bits)
    return per_step.mean(), plain.mean()


def pose_loss(pred: Tensor, target: Tensor, scale: float) -> Tensor:
    """MSE of readouts ``pred (..., 4)`` (x, y in m, cos, sin) against object poses
    ``target (..., 3|4)``, with x, y in units of ``scale``."""
    d = pred.float() - pose_features(target.float())
    return torch.cat([d[..., :2] / scale, d[..., 2:]], -1).pow(2).mean()


def readout_loss(pred: Tensor, observed: Tensor, target: Tensor, scale: float) -> Tensor:
    """The absolute pose readout's term: the mean of :func:`pose_loss` of its readouts of
    the predicted latents (``pred (B, S, 4)``, what planning reads) and of the true frames'
    encodings (``observed (B, S, 4)``, so the head reads observed scenes too), both in
    units, against ``target (B, S, 3|4)``."""
    return 0.5 * (pose_loss(pred, target, scale) + pose_loss(observed, target, scale))


def delta_loss(pred: Tensor, target: Tensor, scale: float) -> Tensor:
    """MSE of pose changes ``pred (..., 3)`` (m, m, rad) against ``target (..., 3)``, x, y
    in units of ``scale``, the yaw error wrapped to (-pi, pi]."""
    d = pred.float() - target.float()
    return torch.cat([d[..., :2] / scale, wrap_angle(d[..., 2])[..., None]], -1).pow(2).mean()


def mirror_loss(pred: Tensor, target: Tensor, on: str, scale: float) -> Tensor:
    """The mirror term of pair differences ``(..., 3)``: :func:`delta_loss` (``on="pose"``)
    or the MSE of the wrapped yaw error only (``on="yaw"``)."""
    if on == "pose":
        return delta_loss(pred, target, scale)
    d = pred[..., 2].float() - target[..., 2].float()
    return wrap_angle(d).pow(2).mean()


def mirror_pairs(batch: dict[str, Tensor]) -> tuple[Tensor, Tensor] | None:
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


def delta_targets(batch: dict[str, Tensor]) -> Tensor:
    """The batch's object poses ``(B, T, 3)`` x, y, yaw as float32, the delta readout's
    targets (a (B, T, 4) cos / sin pose cannot give a yaw change)."""
    op = batch["object_pose"].float()
    if op.shape[-1] != 3:
        raise ValueError("the delta readout needs object_pose (B, T, 3) x, y, yaw targets")
    return op


class LossTerms:
    """The named terms of one loss (for logging) and their weighted sum ``total``.

    Terms are added in a fixed order per objective: the float sum depends on it.
    """

    def __init__(self, device: torch.device, terms: dict[str, Tensor] | None = None) -> None:
        self.terms: dict[str, Tensor] = {} if terms is None else terms
        self.total = torch.zeros((), device=device)

    def add(
        self, name: str, value: Tensor, weight: float | None = None, loss: Tensor | None = None
    ) -> None:
        """Log ``value`` as ``name`` and add ``weight * loss`` to the total (``loss``
        defaults to ``value``; no weight: added as it is)."""
        self.terms[name] = value
        x = value if loss is None else loss
        self.total = self.total + (x if weight is None else weight * x)

    def add_unlogged(self, x: Tensor) -> None:
        """Add ``x`` to the total (a sum whose own terms are logged already)."""
        self.total = self.total + x

    def floats(self) -> dict[str, float]:
        """Every term and ``loss`` (the total) as floats."""
        out = {k: float(v.detach()) for k, v in self.terms.items()}
        out["loss"] = float(self.total.detach())
        return out
