"""Prediction metrics of the SPOTS paper, implemented once.

Scene metrics take images as ``(..., 3, H, W)`` float tensors in ``[0, 1]`` and reduce over the
last three dimensions (C, H, W), keeping every leading dimension, so a batch of rollouts
``(B, h, 3, 64, 64)`` gives ``(B, h)`` per-frame scores:

- :func:`mae`  mean absolute error, ``mean |x - y|``.
- :func:`mse`  mean squared error, ``mean (x - y)^2``.
- :func:`psnr` peak signal-to-noise ratio in dB for a data range of 1 (images in [0, 1]):
  ``10 log10(1 / mse)``. Identical images have ``mse = 0`` and PSNR ``+inf`` (as in
  scikit-image); no epsilon is added, so a perfect prediction is visible as ``inf`` rather
  than as an arbitrary large number.
- :func:`ssim` structural similarity of Wang et al. 2004 with an 11x11 Gaussian window
  (sigma 1.5), K1 = 0.01, K2 = 0.03, data range 1, population (not sample) covariances. The
  SSIM map is evaluated on the *valid* region only (the 5-pixel border where the window
  would leave the image is excluded, no padding enters the mean), per channel, and averaged
  over channels and pixels. This equals scikit-image's
  ``structural_similarity(x, y, gaussian_weights=True, sigma=1.5,
  use_sample_covariance=False, data_range=1, channel_axis=...)``, which filters with
  reflection padding and then crops the same border before averaging.

Tactile metric: :func:`tactile_mae` reduces over the trailing taxel dimensions, either the
flat ``(..., 48)`` vector or the ``(..., 4, 4, 3)`` grid.

Confidence intervals: :func:`confidence_interval` gives the mean and the half-width of a
two-sided Student-t interval over independent trials (n - 1 degrees of freedom, sample
standard deviation); the t quantile is ``scipy.stats.t.ppf``.

Note on the paper's PSNR values (~79-81 dB for an MAE of ~0.01): those are consistent with a
peak of 255 applied to [0, 1] images (``20 log10 255 = 48.13`` dB more than the value for a
peak of 1). This module uses the peak of the data range, 1, as the issue asks; add 48.13 dB to
compare with the paper's numbers.
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch

__all__ = [
    "PSNR_PAPER_OFFSET_DB",
    "SSIM_K1",
    "SSIM_K2",
    "SSIM_SIGMA",
    "SSIM_WIN",
    "confidence_interval",
    "gaussian_window",
    "mae",
    "mse",
    "psnr",
    "ssim",
    "student_t_ppf",
    "tactile_mae",
]

SSIM_WIN = 11
SSIM_SIGMA = 1.5
SSIM_K1 = 0.01
SSIM_K2 = 0.03
# 20 log10(255): the paper's PSNR appears to use a peak of 255 on [0, 1] images.
PSNR_PAPER_OFFSET_DB = 20.0 * math.log10(255.0)


def _check_pair(pred: torch.Tensor, target: torch.Tensor, min_dims: int, what: str) -> None:
    if not isinstance(pred, torch.Tensor) or not isinstance(target, torch.Tensor):
        raise TypeError(
            f"{what}: expected torch tensors, got {type(pred).__name__} and {type(target).__name__}"
        )
    if pred.shape != target.shape:
        raise ValueError(
            f"{what}: prediction shape {tuple(pred.shape)} != target shape {tuple(target.shape)}"
        )
    if pred.dim() < min_dims:
        raise ValueError(
            f"{what}: expected at least {min_dims} dims, got shape {tuple(pred.shape)}"
        )


def _check_images(pred: torch.Tensor, target: torch.Tensor, what: str) -> None:
    _check_pair(pred, target, 3, what)
    if pred.shape[-3] != 3:
        raise ValueError(
            f"{what}: expected images (..., 3, H, W), got shape {tuple(pred.shape)} "
            f"(channel dim {pred.shape[-3]} != 3)"
        )


def _float(x: torch.Tensor) -> torch.Tensor:
    # Half / bf16 lose too much in the variance terms of SSIM; integers are not images in [0,1].
    if x.dtype in (torch.float32, torch.float64):
        return x
    return x.float()


def mae(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean absolute error per image.

    pred, target: (..., 3, H, W) float in [0, 1]. Returns (...) in the input float dtype.
    """
    _check_images(pred, target, "mae")
    return (_float(pred) - _float(target)).abs().mean(dim=(-3, -2, -1))


def mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error per image.

    pred, target: (..., 3, H, W) float in [0, 1]. Returns (...).
    """
    _check_images(pred, target, "mse")
    return (_float(pred) - _float(target)).square().mean(dim=(-3, -2, -1))


def psnr(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Peak signal-to-noise ratio in dB per image, peak (data range) 1.

    pred, target: (..., 3, H, W) float in [0, 1]. Returns (...); ``+inf`` where the two
    images are identical (mse = 0).
    """
    _check_images(pred, target, "psnr")
    err = mse(pred, target)
    # log10(0) = -inf, so identical images give +inf without a special case.
    return -10.0 * torch.log10(err)


@lru_cache(maxsize=8)
def _window_1d(size: int, sigma: float, dtype: torch.dtype) -> torch.Tensor:
    radius = (size - 1) // 2
    x = torch.arange(-radius, radius + 1, dtype=torch.float64)
    w = torch.exp(-0.5 * (x / sigma) ** 2)
    return (w / w.sum()).to(dtype)


def gaussian_window(size: int = SSIM_WIN, sigma: float = SSIM_SIGMA) -> torch.Tensor:
    """Normalised 2-D Gaussian window (size, size) float64, the outer product of 1-D ones."""
    if size < 1 or size % 2 == 0:
        raise ValueError(f"window size must be a positive odd integer, got {size}")
    if not sigma > 0:
        raise ValueError(f"sigma must be positive, got {sigma}")
    w = _window_1d(size, float(sigma), torch.float64)
    return torch.outer(w, w)


@lru_cache(maxsize=16)
def _band(n: int, size: int, sigma: float, dtype: torch.dtype) -> torch.Tensor:
    """(n, n - size + 1) matrix whose column j holds the 1-D window at rows j .. j+size-1."""
    w = _window_1d(size, sigma, dtype)
    m = torch.zeros(n, n - size + 1, dtype=dtype)
    for j in range(n - size + 1):
        m[j : j + size, j] = w
    return m


def _filter_valid(x: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian filtering without padding: (N, H, W) -> (N, H-10, W-10).

    Two matrix products with banded window matrices; on CPU this is ~10x faster than
    conv2d with a single-channel 1-D kernel and gives the same sums.
    """
    h, w = x.shape[-2:]
    bh = _band(h, SSIM_WIN, SSIM_SIGMA, x.dtype).to(x.device)
    bw = _band(w, SSIM_WIN, SSIM_SIGMA, x.dtype).to(x.device)
    return bh.T @ (x @ bw)


def ssim(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean structural similarity per image (Wang et al. 2004), data range 1.

    11x11 Gaussian window with sigma 1.5, K1 = 0.01, K2 = 0.03, population covariances,
    mean of the SSIM map over the valid region (H-10, W-10) and the 3 channels.

    pred, target: (..., 3, H, W) float in [0, 1] with H, W >= 11. Returns (...).
    """
    _check_images(pred, target, "ssim")
    h, w = pred.shape[-2:]
    if h < SSIM_WIN or w < SSIM_WIN:
        raise ValueError(
            f"ssim: images must be at least {SSIM_WIN}x{SSIM_WIN} for the Gaussian window, "
            f"got {h}x{w}"
        )
    lead = pred.shape[:-3]
    x = _float(pred).reshape(-1, h, w)
    y = _float(target).reshape(-1, h, w)
    c1 = SSIM_K1**2
    c2 = SSIM_K2**2
    # One filtering pass over the five stacked maps instead of five separate calls.
    filt = _filter_valid(torch.stack([x, y, x * x, y * y, x * y], dim=0))
    ux, uy, uxx, uyy, uxy = filt.unbind(dim=0)
    vx = uxx - ux * ux
    vy = uyy - uy * uy
    vxy = uxy - ux * uy
    num = (2 * ux * uy + c1) * (2 * vxy + c2)
    den = (ux * ux + uy * uy + c1) * (vx + vy + c2)
    per_channel = (num / den).mean(dim=(-2, -1))
    return per_channel.reshape(*lead, 3).mean(dim=-1)


def tactile_mae(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean absolute error per tactile frame.

    pred, target: (..., 48) flattened taxels or (..., 4, 4, 3) taxel grid, in any unit
    (normalised or newtons; the result has the same unit). Returns (...).
    """
    _check_pair(pred, target, 1, "tactile_mae")
    diff = (_float(pred) - _float(target)).abs()
    if pred.shape[-3:] == (4, 4, 3):
        return diff.mean(dim=(-3, -2, -1))
    if pred.shape[-1] == 48:
        return diff.mean(dim=-1)
    raise ValueError(
        f"tactile_mae: expected (..., 48) or (..., 4, 4, 3), got shape {tuple(pred.shape)}"
    )


# --- Student-t quantile and confidence intervals ---------------------------------------------


def student_t_ppf(q: float, df: float) -> float:
    """Quantile of Student's t distribution with ``df`` degrees of freedom, ``q`` in (0, 1)
    (``scipy.stats.t.ppf`` with the arguments checked)."""
    if not 0.0 < q < 1.0:
        raise ValueError(f"quantile level must be in (0, 1), got {q}")
    if not df > 0:
        raise ValueError(f"degrees of freedom must be positive, got {df}")
    from scipy.stats import t as student_t  # scipy is heavy: imported on first use

    return float(student_t.ppf(q, df))


def confidence_interval(
    values: torch.Tensor, confidence: float = 0.95, dim: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and half-width of a two-sided Student-t confidence interval over trials.

    values: (..., n, ...) per-trial scores with the n independent trials along ``dim``.
    Returns ``(mean, half_width)``, both with ``dim`` removed, float64; the interval is
    ``mean +- half_width`` with ``half_width = t_{(1+confidence)/2, n-1} * s / sqrt(n)`` and
    ``s`` the sample standard deviation (ddof 1). With a single trial the half-width is NaN
    (no spread can be estimated). Non-finite scores (e.g. PSNR ``inf``) propagate.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    v = torch.as_tensor(values, dtype=torch.float64)
    if v.dim() == 0:
        raise ValueError("confidence_interval: need at least one dimension of trials")
    n = v.shape[dim]
    if n == 0:
        raise ValueError(f"confidence_interval: no trials along dim {dim} (shape {tuple(v.shape)})")
    mean = v.mean(dim=dim)
    if n == 1:
        return mean, torch.full_like(mean, float("nan"))
    std = v.std(dim=dim, correction=1)
    t = student_t_ppf(0.5 * (1.0 + confidence), n - 1)
    return mean, t * std / math.sqrt(n)
