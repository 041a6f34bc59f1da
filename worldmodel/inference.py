"""Planning-time predictions in raw units from a checkpoint.

``Predictor(checkpoint_dir)`` wraps a trained model and its dataset normaliser so the
controller passes raw observations (as the environment returns them) and raw end-effector
poses, and gets back raw-unit predictions::

    pred = Predictor("runs/spots/best")
    pred.reset(first_obs)                     # the trial's no-contact tactile baseline
    out = pred.predict(last_c_obs, future_ee_pose)        # future_ee_pose (K, h, 7)
    out["image"]    # (K*n, h, 64, 64, 3) float in 0..255, or None (ACTP / latent mode)
    out["tactile"]  # (K*n, h, 4, 4, 3) N, or None (vision-only models)
    out["object_pose"]  # (K*n, h, 3) x, y, yaw of the target object, or None

``decode=False`` selects the latent fast path (no pixels). Rows are candidate-major:
row ``k * n_samples + s``.

Belief state (carried over the whole episode, one filtering step per control step)::

    pred.reset(first_obs)                     # baseline + an empty belief
    pred.observe(obs)                         # every real step, first_obs included
    out = pred.imagine(future_ee_pose, n_samples=1, seed=0, decode=False,
                       taxel_jacobian=True)   # K candidates from the one belief, shared noise
    out["pose_change"]       # (K*n, h, 3) x, y, yaw change since the last observation, or None
    out["tactile_jacobian"]  # (K*n, 4, 4, 3, 2) N per m of the first planned x, y
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .checkpoint import CheckpointError, load


class Predictor:
    """A checkpoint + normaliser taking raw observations. ``device``: "cpu", "cuda", ..."""

    def __init__(self, checkpoint_dir: str | Path, device: str | torch.device = "cpu") -> None:
        self.model, self.normalizer, self.meta = load(checkpoint_dir, map_location=device)
        if self.normalizer is None:
            raise CheckpointError(
                checkpoint_dir, "has no normaliser; Predictor needs one to take raw observations"
            )
        self.device = torch.device(device)
        self.baseline: torch.Tensor | None = None
        self.state: dict[str, Any] | None = None  # the belief (see WorldModel.initial_state)

    @property
    def context(self) -> int:
        return self.model.context

    @property
    def predicts_images(self) -> bool:
        return self.model.predicts_images

    @property
    def predicts_taxels(self) -> bool:
        return self.model.predicts_taxels

    @property
    def predicts_object_pose(self) -> bool:
        return self.model.predicts_object_pose

    @property
    def predicts_pose_change(self) -> bool:
        return self.model.predicts_pose_change

    def reset(self, first_obs: Mapping[str, Any]) -> None:
        """Start a trial: its first (no-contact) tactile reading becomes the baseline and
        the belief is emptied (``observe(first_obs)`` is the first filtering step)."""
        self.set_baseline(first_obs["tactile"])
        self.state = self.model.initial_state(1)

    def observe(
        self,
        obs: Mapping[str, Any],
        generator: torch.Generator | None = None,
        frame: str = "observed",
    ) -> None:
        """One filtering step of the belief on a raw observation (image, tactile, ee_pose).
        frame: "observed", or "predicted" when the camera did not see the scene (its image is
        not read: the model's own prediction of the frame stands in, ``WorldModel.observe``)."""
        if self.state is None:
            raise ValueError("no belief: call reset(first_obs) at the start of the trial")
        if frame == "predicted" and "image" not in obs:
            obs = {**obs, "image": np.zeros((64, 64, 3), np.uint8)}  # never read
        ctx = self.normalise_context([obs], length=1)
        one = {k: (v[0].to(self.device) if v is not None else None) for k, v in ctx.items()}
        if frame == "predicted":
            one["image"] = None
        self.state = self.model.observe(self.state, one, generator=generator, frame=frame)

    def imagine(
        self,
        future_ee_pose: Any,
        n_samples: int = 1,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        decode: bool = False,
        taxel_jacobian: bool = False,
    ) -> dict[str, torch.Tensor | None]:
        """K candidates from the current belief (``WorldModel.imagine``) in raw units:
        future_ee_pose (K, h, 7) raw planned poses. Returns ``image``, ``tactile``,
        ``object_pose`` as :meth:`predict`, ``pose_change`` (K*n, h, 3) (m, m, rad) and, with
        ``taxel_jacobian``, ``tactile_jacobian`` (K*n, 4, 4, 3, 2): d step-1 taxels (N) /
        d the first planned fingertip x, y (m)."""
        if self.state is None or self.state["t"] < 1:
            raise ValueError("the belief has no observation: call reset(obs) and observe(obs)")
        if generator is None and seed is not None:
            generator = torch.Generator(device=self.device).manual_seed(int(seed))
        fut = np.asarray(future_ee_pose, dtype=np.float64)
        if fut.ndim != 3 or fut.shape[2] != 7:
            raise ValueError(f"future_ee_pose must be (K, h, 7), got {fut.shape}")
        fut_n = torch.as_tensor(self.normalizer.pose(fut), dtype=torch.float32, device=self.device)
        out = self.model.imagine(
            self.state, fut_n, n_samples=n_samples, decode=decode, generator=generator,
            taxel_jacobian=taxel_jacobian,
        )  # fmt: skip
        res = self._raw(out)
        res["pose_change"] = out["pose_change"].cpu() if out["pose_change"] is not None else None
        if taxel_jacobian:
            jn = out["tactile_jacobian"]  # (N, 48, 2) per normalised pose unit
            grad = self.normalizer.tactile_inverse_grad(out["tactile"][:, 0])  # (N, 48)
            span = torch.as_tensor(self.normalizer.pose_span[:2], dtype=jn.dtype, device=jn.device)
            j = grad[..., None] * jn / span
            res["tactile_jacobian"] = j.reshape(j.shape[0], 4, 4, 3, 2).float().cpu()
        return res

    def _raw(self, out: Mapping[str, Any]) -> dict[str, torch.Tensor | None]:
        res: dict[str, torch.Tensor | None] = {"image": None, "tactile": None}
        if out["image"] is not None:
            res["image"] = (out["image"].permute(0, 1, 3, 4, 2) * 255.0).cpu()
        if out["tactile"] is not None:
            base = self.baseline.to(out["tactile"].device)
            res["tactile"] = self.normalizer.tactile_inverse(out["tactile"], base).float().cpu()
        res["object_pose"] = out["object_pose"].cpu() if out["object_pose"] is not None else None
        return res

    def set_baseline(self, tactile: Any) -> None:
        t = torch.as_tensor(np.asarray(tactile), dtype=torch.float32)
        if t.shape != (4, 4, 3):
            raise ValueError(f"tactile baseline must be (4, 4, 3), got {tuple(t.shape)}")
        self.baseline = t

    def normalise_context(
        self, obs_context: Sequence[Mapping[str, Any]], length: int | None = None
    ) -> dict[str, Any]:
        """Raw observations (the last c, or ``length``, oldest first) -> the model's
        normalised context."""
        c = self.context if length is None else length
        if len(obs_context) != c:
            raise ValueError(f"need the last {c} observations, got {len(obs_context)}")
        pose = np.stack([np.asarray(o["ee_pose"], dtype=np.float64) for o in obs_context])
        ctx: dict[str, Any] = {
            "pose": torch.as_tensor(self.normalizer.pose(pose), dtype=torch.float32),
            "image": None,
            "tactile": None,
        }
        if self.model.predicts_images:
            img = np.stack([np.asarray(o["image"]) for o in obs_context])
            if img.shape[1:] != (64, 64, 3):
                raise ValueError(f"images must be (64, 64, 3) uint8, got {img.shape[1:]}")
            ctx["image"] = torch.from_numpy(img.astype(np.float32) / 255.0).permute(0, 3, 1, 2)
        if self.model.needs_tactile:
            if self.baseline is None:
                raise ValueError(
                    "no tactile baseline: call reset(first_obs) at the start of the trial"
                )
            raw = torch.as_tensor(
                np.stack([np.asarray(o["tactile"]) for o in obs_context]), dtype=torch.float32
            )
            ctx["tactile"] = self.normalizer.tactile(raw, self.baseline).float()
        return ctx

    def predict(
        self,
        obs_context: Sequence[Mapping[str, Any]],
        future_ee_pose: Any,
        n_samples: int = 1,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        decode: bool = True,
    ) -> dict[str, torch.Tensor | None]:
        """obs_context: the last c raw observations (dicts with image (64,64,3) uint8,
        tactile (4,4,3) N, ee_pose (7,)); future_ee_pose: (K, h, 7) raw planned poses.
        ``seed`` (or ``generator``) makes the prior's samples reproducible."""
        if generator is None and seed is not None:
            generator = torch.Generator(device=self.device).manual_seed(int(seed))
        fut = np.asarray(future_ee_pose, dtype=np.float64)
        if fut.ndim != 3 or fut.shape[2] != 7:
            raise ValueError(f"future_ee_pose must be (K, h, 7), got {fut.shape}")
        ctx = self.normalise_context(obs_context)
        ctx = {k: (v.to(self.device) if v is not None else None) for k, v in ctx.items()}
        fut_n = torch.as_tensor(self.normalizer.pose(fut), dtype=torch.float32, device=self.device)
        out = self.model.predict(
            ctx, fut_n, n_samples=n_samples, generator=generator, decode=decode
        )
        return self._raw(out)
