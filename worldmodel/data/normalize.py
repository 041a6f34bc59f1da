"""Normalisation of taxels and robot poses, fitted on the training split only.

Taxels: each trial's first reading (the no-contact baseline) is subtracted per taxel, then
each axis (normal, shear x, shear y) is divided by the largest absolute baseline-free value
seen on that axis in the training trials. The result lies in [-1, 1] on the training data,
matches the Tanh output of the tactile predictors, and maps "no contact" to exactly 0.
(The authors standardise and then min-max to [0, 1]; a per-axis scale without an offset is
the same family of affine maps but keeps zero at "no contact", which the anaesthetised
ablation relies on.) ``tactile_scaling="signed_log"`` (robust, for control training) keeps
zero and the sign but compresses large forces: ``y = sign(d) log1p(|d| / k) / log1p(P / k)``
per axis, with the knee k the median of the non-zero baseline-free magnitudes and P the peak,
so typical contacts are not squeezed near 0 by a few hard ones; still in [-1, 1] on the
training data. The scaling and its knee are stored with the normaliser (a dict without
them is the "peak" scaling). Poses (ee_pose, xyz + quaternion) are min-max scaled to [0, 1] per
dimension, as in SVG/SPOTS; a dimension that is constant on the training data maps to 0.

Flattening: (4, 4, 3) -> 48 in row-major order, i.e. index (row * 4 + col) * 3 + axis,
the taxel-major, axes-interleaved layout of the Xela uSkin stream.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch

from core.io import write_json

Array = TypeVar("Array", np.ndarray, torch.Tensor)
NORMALIZER_VERSION = 1
TACTILE_SCALINGS = ("peak", "signed_log")


def _like(stat: np.ndarray, x: Array) -> Array:
    if isinstance(x, torch.Tensor):
        dtype = x.dtype if x.is_floating_point() else torch.float32
        return torch.as_tensor(stat, dtype=dtype, device=x.device)
    return stat.astype(x.dtype if np.issubdtype(x.dtype, np.floating) else np.float32)


def _float(x: Array) -> Array:
    if isinstance(x, torch.Tensor):
        return x if x.is_floating_point() else x.float()
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float32)


class Normalizer:
    """Affine maps raw <-> network units. Build with ``fit`` or ``from_dict``.

    All transforms accept numpy arrays or torch tensors and return the same kind.
    """

    def __init__(
        self,
        tactile_scale: Iterable[float],
        pose_min: Iterable[float],
        pose_max: Iterable[float],
        n_trials: int = 0,
        tactile_scaling: str = "peak",
        tactile_knee: Iterable[float] | None = None,
    ):
        if tactile_scaling not in TACTILE_SCALINGS:
            raise ValueError(
                f"tactile_scaling={tactile_scaling!r}; allowed: {', '.join(TACTILE_SCALINGS)}"
            )
        self.tactile_scaling = tactile_scaling
        self.tactile_knee = None
        if tactile_scaling == "signed_log":
            if tactile_knee is None:
                raise ValueError("tactile_scaling='signed_log' needs tactile_knee (3 numbers > 0)")
            self.tactile_knee = np.asarray(list(tactile_knee), dtype=np.float64)
            if self.tactile_knee.shape != (3,) or not np.all(self.tactile_knee > 0):
                raise ValueError(
                    f"tactile_knee must be 3 positive numbers, got {self.tactile_knee}"
                )
        self.tactile_scale = np.asarray(list(tactile_scale), dtype=np.float64)
        self.pose_min = np.asarray(list(pose_min), dtype=np.float64)
        self.pose_max = np.asarray(list(pose_max), dtype=np.float64)
        self.n_trials = int(n_trials)
        if self.tactile_scale.shape != (3,) or not np.all(self.tactile_scale > 0):
            raise ValueError(f"tactile_scale must be 3 positive numbers, got {self.tactile_scale}")
        if self.pose_min.shape != (7,) or self.pose_max.shape != (7,):
            raise ValueError(
                f"pose_min/pose_max must have 7 entries, got "
                f"{self.pose_min.shape} and {self.pose_max.shape}"
            )
        if not (
            np.all(np.isfinite(self.pose_min))
            and np.all(np.isfinite(self.pose_max))
            and np.all(self.pose_max >= self.pose_min)
        ):
            raise ValueError(
                f"need finite pose_min <= pose_max, got {self.pose_min} and {self.pose_max}"
            )
        span = self.pose_max - self.pose_min
        self.pose_span = np.where(span > 0, span, 1.0)
        self._tac_scale48 = np.tile(self.tactile_scale, 16)
        if self.tactile_knee is not None:
            self._knee48 = np.tile(self.tactile_knee, 16)
            self._logpeak48 = np.log1p(self._tac_scale48 / self._knee48)

    # --- fitting --------------------------------------------------------------------
    @classmethod
    def fit(
        cls, episodes: Iterable[Mapping[str, np.ndarray]], tactile_scaling: str = "peak"
    ) -> Normalizer:
        """Fit on training trials: each item has ``tactile (T,4,4,3)`` and ``ee_pose (T,7)``.

        Streams (one trial in memory at a time; "signed_log" keeps each trial's non-zero
        magnitudes, 4 bytes per value, for the median). The caller passes training trials only.
        """
        if tactile_scaling not in TACTILE_SCALINGS:
            raise ValueError(
                f"tactile_scaling={tactile_scaling!r}; allowed: {', '.join(TACTILE_SCALINGS)}"
            )
        mags: list[list[np.ndarray]] = [[], [], []]
        peak = np.zeros(3)
        lo = np.full(7, np.inf)
        hi = np.full(7, -np.inf)
        n = 0
        for ep in episodes:
            tac = np.asarray(ep["tactile"], dtype=np.float64)
            if tac.ndim != 4 or tac.shape[1:] != (4, 4, 3):
                raise ValueError(f"tactile must be (T,4,4,3), got {tac.shape}")
            pose = np.asarray(ep["ee_pose"], dtype=np.float64)
            if pose.ndim != 2 or pose.shape[1] != 7:
                raise ValueError(f"ee_pose must be (T,7), got {pose.shape}")
            a = np.abs(tac - tac[0]).reshape(-1, 3)
            peak = np.maximum(peak, a.max(axis=0))
            if tactile_scaling == "signed_log":
                for ax in range(3):
                    mags[ax].append(a[a[:, ax] > 0, ax].astype(np.float32))
            lo = np.minimum(lo, pose.min(axis=0))
            hi = np.maximum(hi, pose.max(axis=0))
            n += 1
        if n == 0:
            raise ValueError("Normalizer.fit needs at least one training trial")
        # an axis never excited in training keeps unit scale instead of dividing by zero
        scale = np.where(peak > 0, peak, 1.0)
        knee = None
        if tactile_scaling == "signed_log":
            med = [float(np.median(np.concatenate(m))) if sum(x.size for x in m) else 0.0
                   for m in mags]  # fmt: skip
            knee = np.where(np.asarray(med) > 0, med, scale)
        return cls(scale, lo, hi, n_trials=n, tactile_scaling=tactile_scaling, tactile_knee=knee)

    # --- serialisation --------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "version": NORMALIZER_VERSION,
            "tactile_layout": "(row*4+col)*3+axis; axes normal, shear_x, shear_y",
            "tactile_baseline": "first frame of each trial",
            "tactile_scale": self.tactile_scale.tolist(),
            "pose_min": self.pose_min.tolist(),
            "pose_max": self.pose_max.tolist(),
            "n_trials": self.n_trials,
            "tactile_scaling": self.tactile_scaling,
            **(
                {"tactile_knee": self.tactile_knee.tolist()}
                if self.tactile_knee is not None
                else {}
            ),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Normalizer:
        if d.get("version") != NORMALIZER_VERSION:
            raise ValueError(
                f"normalizer version {d.get('version')!r} not supported "
                f"(expected {NORMALIZER_VERSION})"
            )
        missing = [k for k in ("tactile_scale", "pose_min", "pose_max") if k not in d]
        if missing:
            raise ValueError(f"normalizer dict lacks {missing}")
        return cls(
            d["tactile_scale"],
            d["pose_min"],
            d["pose_max"],
            d.get("n_trials", 0),
            tactile_scaling=d.get("tactile_scaling", "peak"),
            tactile_knee=d.get("tactile_knee"),
        )

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> Normalizer:
        return cls.from_dict(json.loads(Path(path).read_text()))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Normalizer) and self.to_dict() == other.to_dict()

    def __repr__(self) -> str:
        return (
            f"Normalizer(tactile_scale={self.tactile_scale.tolist()}, "
            f"pose_min={self.pose_min.tolist()}, pose_max={self.pose_max.tolist()})"
        )

    # --- transforms -----------------------------------------------------------------
    def tactile(self, raw: Array, baseline: Array) -> Array:
        """raw (..., T, 4, 4, 3), baseline (..., 4, 4, 3) -> (..., T, 48)."""
        raw, baseline = _float(raw), _float(baseline)
        if raw.shape[-3:] != (4, 4, 3) or baseline.shape[-3:] != (4, 4, 3):
            raise ValueError(
                f"tactile needs (...,4,4,3) arrays, got {tuple(raw.shape)} and "
                f"{tuple(baseline.shape)}"
            )
        d = raw - baseline[..., None, :, :, :]
        d = d.reshape(*d.shape[:-3], 48)
        if self.tactile_knee is None:
            return d / _like(self._tac_scale48, d)
        k, lp = _like(self._knee48, d), _like(self._logpeak48, d)
        if isinstance(d, torch.Tensor):
            return torch.sign(d) * torch.log1p(d.abs() / k) / lp
        return np.sign(d) * np.log1p(np.abs(d) / k) / lp

    def tactile_inverse(self, x: Array, baseline: Array) -> Array:
        """x (..., T, 48), baseline (..., 4, 4, 3) -> raw (..., T, 4, 4, 3)."""
        x, baseline = _float(x), _float(baseline)
        if x.shape[-1] != 48:
            raise ValueError(f"tactile_inverse needs (...,48), got {tuple(x.shape)}")
        if self.tactile_knee is None:
            d = x * _like(self._tac_scale48, x)
        else:
            k, lp = _like(self._knee48, x), _like(self._logpeak48, x)
            if isinstance(x, torch.Tensor):
                d = torch.sign(x) * k * torch.expm1(x.abs() * lp)
            else:
                d = np.sign(x) * k * np.expm1(np.abs(x) * lp)
        return d.reshape(*d.shape[:-1], 4, 4, 3) + baseline[..., None, :, :, :]

    def tactile_inverse_grad(self, x: Array) -> Array:
        """d raw / d x of :meth:`tactile_inverse` per element: x (..., 48) -> (..., 48) (the
        chain rule of a normalised-taxel Jacobian back to sensor units)."""
        x = _float(x)
        if self.tactile_knee is None:
            return x * 0 + _like(self._tac_scale48, x)
        k, lp = _like(self._knee48, x), _like(self._logpeak48, x)
        if isinstance(x, torch.Tensor):
            return k * lp * torch.exp(x.abs() * lp)
        return k * lp * np.exp(np.abs(x) * lp)

    def pose(self, ee_pose: Array) -> Array:
        """ee_pose (..., 7) -> (..., 7), in [0, 1] on the training data."""
        ee_pose = _float(ee_pose)
        return (ee_pose - _like(self.pose_min, ee_pose)) / _like(self.pose_span, ee_pose)

    def pose_inverse(self, x: Array) -> Array:
        x = _float(x)
        return x * _like(self.pose_span, x) + _like(self.pose_min, x)
