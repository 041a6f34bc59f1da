"""Object pose (x, y, yaw) from a 64x64 image through the two coloured markers on the object.

Torch only (no MuJoCo): the controller's costs, the goal-conditioned env's achieved goal and
the world model's pose targets all read poses through this one estimator.

Each marker's pixel centroid comes from a soft colour mask. Markers cover only a few pixels at
64x64, so most of their pixels are mixtures of marker and background colour; the mask therefore
works on chroma (RGB minus its grey level): a pixel's coverage ``alpha`` is its chroma projected
on the marker's chroma (exact for a mixture with a grey background), and a Gaussian on the
chroma left over after that projection rejects other colours. Weight = relu(alpha - floor)
(clipped at 1) times that Gaussian;
the centroids map to the table frame through the inverse of the camera homography
(``env.unwrapped.camera_calibration()``). Position = midpoint of the two markers, yaw = direction
of the marker-b-to-marker-a vector minus pi/2 (marker a sits at object-frame (0, +d), b at
(0, -d)). Confidence in [0, 1] from the mask mass of the fainter marker: low when the markers are
faint, blurred away (typical of long predicted horizons) or occluded.

All torch, batched over any leading dimensions, differentiable almost everywhere (the floor is
a ReLU). Accepted image layouts: ``(..., 64, 64, 3)`` channels-last or ``(..., 3, 64, 64)``
channels-first; uint8 images are divided by 255; float images are taken as [0, 1] when
channels-first (model outputs) and as 0-255 when channels-last (observations and
``worldmodel.inference.Predictor`` outputs), unless ``value_range`` says otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class CameraCalibration:
    """width, height: image size; homography: (3, 3) table (x, y, 1) at marker-top height ->
    pixel (u, v, 1), u = column, v = row, pixel centres at integers; marker_rgb: {"a", "b"} ->
    (3,) 0-255; marker_offset: d (m)."""

    width: int
    height: int
    homography: np.ndarray
    marker_rgb: dict[str, np.ndarray]
    marker_offset: float

    def __post_init__(self) -> None:
        self.homography = np.asarray(self.homography, dtype=np.float64)
        if self.homography.shape != (3, 3):
            raise ValueError(f"homography must be 3x3, got shape {self.homography.shape}")
        if abs(np.linalg.det(self.homography)) < 1e-12:
            raise ValueError("homography is singular")
        if set(self.marker_rgb) != {"a", "b"}:
            raise ValueError(
                f"marker_rgb must have keys 'a' and 'b', got {sorted(self.marker_rgb)}"
            )
        self.marker_rgb = {
            k: np.asarray(v, dtype=np.float64).reshape(3) for k, v in self.marker_rgb.items()
        }
        if not self.marker_offset > 0:
            raise ValueError(f"marker_offset must be > 0, got {self.marker_offset}")

    @classmethod
    def from_dict(cls, d: dict) -> CameraCalibration:
        """From ``env.unwrapped.camera_calibration()``."""
        missing = {"width", "height", "homography", "marker_rgb", "marker_offset"} - set(d)
        if missing:
            raise ValueError(f"camera calibration lacks {sorted(missing)}")
        return cls(
            int(d["width"]),
            int(d["height"]),
            d["homography"],
            d["marker_rgb"],
            float(d["marker_offset"]),
        )

    def to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) table xy (m) -> (..., 2) pixel (u, v)."""
        xy = np.asarray(xy, dtype=np.float64)
        p = np.concatenate([xy, np.ones((*xy.shape[:-1], 1))], -1) @ self.homography.T
        return p[..., :2] / p[..., 2:]

    def to_table(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) pixel (u, v) -> (..., 2) table xy (m)."""
        uv = np.asarray(uv, dtype=np.float64)
        p = (
            np.concatenate([uv, np.ones((*uv.shape[:-1], 1))], -1)
            @ np.linalg.inv(self.homography).T
        )
        return p[..., :2] / p[..., 2:]


@dataclass
class PoseConfig:
    """colour_sigma: width (RGB [0, 1] units) of the Gaussian on the chroma residual, i.e. how far
    a pixel's colour may be off the marker/background mixing line. floor: coverage below this
    weighs zero (kills the leakage of thousands of slightly tinted background pixels).
    full_mass: mask mass (in pixels of full coverage) of one marker that counts as confidence 1;
    about half the marker's pixel area. value_range: None (auto, see module doc), 1.0 or 255.0."""

    colour_sigma: float = 0.08
    floor: float = 0.15
    full_mass: float = 2.0
    value_range: float | None = None

    def __post_init__(self) -> None:
        if not self.colour_sigma > 0:
            raise ValueError(f"colour_sigma must be > 0, got {self.colour_sigma}")
        if not 0 <= self.floor < 1:
            raise ValueError(f"floor must be in [0, 1), got {self.floor}")
        if not self.full_mass > 0:
            raise ValueError(f"full_mass must be > 0, got {self.full_mass}")
        if self.value_range not in (None, 1.0, 255.0):
            raise ValueError(f"value_range must be None, 1.0 or 255.0, got {self.value_range}")


class MarkerPoseEstimator:
    """``estimator(images) -> {"pose": (..., 3) x m, y m, yaw rad, "confidence": (...,),
    "uv": (..., 2, 2) pixel centroids of markers a, b, "mass": (..., 2)}``."""

    def __init__(self, calibration: CameraCalibration | dict, config: PoseConfig | None = None):
        if isinstance(calibration, dict):
            calibration = CameraCalibration.from_dict(calibration)
        self.calib = calibration
        self.config = config or PoseConfig()
        w, h = calibration.width, calibration.height
        v, u = torch.meshgrid(
            torch.arange(h, dtype=torch.float32),
            torch.arange(w, dtype=torch.float32),
            indexing="ij",
        )
        self._uv = torch.stack([u, v], -1).reshape(-1, 2)  # (HW, 2)
        self._colours = torch.tensor(
            np.stack([calibration.marker_rgb["a"], calibration.marker_rgb["b"]]) / 255.0,
            dtype=torch.float32,
        )  # (2, 3)
        self._chroma = self._colours - self._colours.mean(-1, keepdim=True)
        if bool((self._chroma.norm(dim=-1) < 0.1).any()):
            raise ValueError(f"marker colours must be saturated, got {calibration.marker_rgb}")
        self._hinv = torch.tensor(np.linalg.inv(calibration.homography), dtype=torch.float32)

    def _to_channels_last01(self, images: torch.Tensor) -> torch.Tensor:
        images = torch.as_tensor(images)
        h, w = self.calib.height, self.calib.width
        if images.shape[-3:] == (h, w, 3):
            x, default_range = images, 255.0
        elif images.shape[-3:] == (3, h, w):
            x, default_range = images.movedim(-3, -1), 1.0
        else:
            raise ValueError(
                f"images must be (..., {h}, {w}, 3) or (..., 3, {h}, {w}), "
                f"got {tuple(images.shape)}"
            )
        if x.dtype == torch.uint8:
            return x.float() / 255.0
        rng = self.config.value_range or default_range
        return x.float() / rng

    def __call__(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        c = self.config
        x = self._to_channels_last01(images)
        lead = x.shape[:-3]
        x = x.reshape(-1, x.shape[-3] * x.shape[-2], 3)  # (N, HW, 3)
        chroma = x - x.mean(-1, keepdim=True)  # (N, HW, 3)
        cm = self._chroma  # (2, 3)
        alpha = chroma @ cm.T / (cm**2).sum(-1)  # (N, HW, 2)
        resid2 = ((chroma[:, :, None, :] - alpha[..., None] * cm) ** 2).sum(-1)
        cover = torch.relu(alpha - c.floor).clamp(max=1.0 - c.floor) / (1 - c.floor)
        wts = cover * torch.exp(-resid2 / (2 * c.colour_sigma**2))
        mass = wts.sum(1)  # (N, 2)
        uv = (
            torch.einsum("npm,pc->nmc", wts, self._uv) / mass.clamp_min(1e-6)[..., None]
        )  # (N, 2, 2)
        p = torch.cat([uv, torch.ones_like(uv[..., :1])], -1) @ self._hinv.T
        xy = p[..., :2] / p[..., 2:]
        a, b = xy[:, 0], xy[:, 1]
        centre = 0.5 * (a + b)
        d = a - b
        yaw = wrap_angle(torch.atan2(d[:, 1], d[:, 0]) - math.pi / 2)
        conf = (mass.min(1).values / c.full_mass).clamp(0.0, 1.0)
        pose = torch.cat([centre, yaw[:, None]], -1)
        return {
            "pose": pose.reshape(*lead, 3),
            "confidence": conf.reshape(lead),
            "uv": uv.reshape(*lead, 2, 2),
            "mass": mass.reshape(*lead, 2),
        }


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Wrap to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi
