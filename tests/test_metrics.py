"""Metrics against scikit-image / SciPy (independent references) and hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats
from skimage.metrics import mean_squared_error, peak_signal_noise_ratio, structural_similarity

from worldmodel import metrics as M


def _pair(shape, noise=0.1, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(shape, generator=g, dtype=torch.float64)
    # Smooth structure plus noise so SSIM is far from both 0 and 1.
    y = (
        0.7 * x
        + 0.3 * x.roll(3, dims=-1)
        + noise * torch.randn(shape, generator=g, dtype=torch.float64)
    ).clamp(0, 1)
    return x.to(dtype), y.to(dtype)


def _sk_ssim(a: np.ndarray, b: np.ndarray) -> float:
    return structural_similarity(
        a,
        b,
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
        data_range=1,
        channel_axis=0,
    )


@pytest.mark.parametrize("noise", [0.02, 0.1, 0.4])
def test_ssim_matches_scikit_image(noise):
    x, y = _pair((2, 3, 3, 64, 64), noise=noise, seed=int(noise * 100))
    got = M.ssim(x, y)
    assert got.shape == (2, 3)
    ref = np.array(
        [
            [_sk_ssim(x[i, j].double().numpy(), y[i, j].double().numpy()) for j in range(3)]
            for i in range(2)
        ]
    )
    np.testing.assert_allclose(got.numpy(), ref, atol=1e-4, rtol=0)
    # float64 input agrees to round-off, so the float32 path's error is only precision.
    np.testing.assert_allclose(M.ssim(x.double(), y.double()).numpy(), ref, atol=1e-10, rtol=0)


def test_ssim_non_square_and_small_images_match_scikit_image():
    x, y = _pair((3, 17, 29), seed=5)
    ref = _sk_ssim(x.double().numpy(), y.double().numpy())
    assert float(M.ssim(x.double(), y.double())) == pytest.approx(ref, abs=1e-10)


def test_ssim_hand_values():
    # Constant images: variances vanish, SSIM = (2ab + C1) / (a^2 + b^2 + C1) * C2 / C2.
    a, b = 0.2, 0.7
    x = torch.full((3, 32, 32), a, dtype=torch.float64)
    y = torch.full((3, 32, 32), b, dtype=torch.float64)
    c1 = 0.01**2
    expected = (2 * a * b + c1) / (a * a + b * b + c1)
    assert float(M.ssim(x, y)) == pytest.approx(expected, abs=1e-12)
    assert float(M.ssim(x, x)) == pytest.approx(1.0, abs=1e-12)
    # Negated contrast around the same mean gives a negative structure term.
    z = torch.rand(3, 32, 32, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    assert float(M.ssim(z, 1 - z)) < 0


def test_ssim_window_is_the_11_tap_gaussian():
    w = M.gaussian_window()
    assert w.shape == (11, 11)
    assert float(w.sum()) == pytest.approx(1.0, abs=1e-12)
    r = torch.arange(-5, 6, dtype=torch.float64)
    g = torch.exp(-(r**2) / (2 * 1.5**2))
    np.testing.assert_allclose(
        w.numpy(), torch.outer(g, g).numpy() / float(g.sum()) ** 2, rtol=1e-12
    )


def test_mae_mse_psnr_match_scikit_image_and_keep_leading_dims():
    x, y = _pair((2, 5, 3, 64, 64), seed=3)
    assert M.mae(x, y).shape == (2, 5)
    for i in range(2):
        for j in range(5):
            a, b = x[i, j].double().numpy(), y[i, j].double().numpy()
            assert float(M.mse(x, y)[i, j]) == pytest.approx(mean_squared_error(a, b), abs=1e-6)
            assert float(M.mae(x, y)[i, j]) == pytest.approx(np.abs(a - b).mean(), abs=1e-6)
            assert float(M.psnr(x, y)[i, j]) == pytest.approx(
                peak_signal_noise_ratio(a, b, data_range=1), abs=1e-4
            )


def test_hand_values_mae_mse_psnr():
    x = torch.zeros(3, 8, 8)
    y = torch.full((3, 8, 8), 0.1)
    assert float(M.mae(x, y)) == pytest.approx(0.1, abs=1e-7)
    assert float(M.mse(x, y)) == pytest.approx(0.01, abs=1e-8)
    assert float(M.psnr(x, y)) == pytest.approx(20.0, abs=1e-4)
    # Half the pixels off by 1: mse 0.5 -> 10 log10(2) dB.
    z = torch.zeros(3, 8, 8)
    z[..., :4] = 1.0
    assert float(M.psnr(x, z)) == pytest.approx(10 * math.log10(2), abs=1e-5)
    # Identical images: mse 0 and PSNR +inf (documented, no epsilon).
    assert math.isinf(float(M.psnr(x, x))) and float(M.psnr(x, x)) > 0


def test_tactile_mae_flat_and_grid():
    p = torch.zeros(2, 7, 48)
    t = torch.arange(48, dtype=torch.float32).expand(2, 7, 48)
    assert M.tactile_mae(p, t).shape == (2, 7)
    assert float(M.tactile_mae(p, t)[0, 0]) == pytest.approx(23.5)
    assert torch.allclose(
        M.tactile_mae(p.view(2, 7, 4, 4, 3), t.reshape(2, 7, 4, 4, 3)), M.tactile_mae(p, t)
    )


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="shape"):
        M.mae(torch.zeros(3, 8, 8), torch.zeros(3, 8, 9))
    with pytest.raises(ValueError, match="channel dim 1"):
        M.mse(torch.zeros(1, 8, 8), torch.zeros(1, 8, 8))
    with pytest.raises(ValueError, match="at least 11x11"):
        M.ssim(torch.zeros(3, 8, 8), torch.zeros(3, 8, 8))
    with pytest.raises(ValueError, match=r"\(\.\.\., 48\)"):
        M.tactile_mae(torch.zeros(5, 47), torch.zeros(5, 47))
    with pytest.raises(ValueError, match="confidence"):
        M.confidence_interval(torch.ones(4), confidence=1.5)


@pytest.mark.parametrize("df", [1, 2, 4, 9, 29, 200])
@pytest.mark.parametrize("q", [0.6, 0.9, 0.975, 0.995, 0.025])
def test_student_t_quantile_matches_scipy(df, q):
    assert M.student_t_ppf(q, df) == pytest.approx(stats.t.ppf(q, df), rel=1e-9, abs=1e-10)


def test_confidence_interval_matches_scipy():
    g = torch.Generator().manual_seed(7)
    v = torch.randn(12, 3, generator=g, dtype=torch.float64) * 0.3 + 1.0
    mean, half = M.confidence_interval(v, 0.95, dim=0)
    for k in range(3):
        col = v[:, k].numpy()
        lo, hi = stats.t.interval(0.95, len(col) - 1, loc=col.mean(), scale=stats.sem(col))
        assert float(mean[k]) == pytest.approx(col.mean(), abs=1e-12)
        assert float(half[k]) == pytest.approx((hi - lo) / 2, rel=1e-9)
    # Hand value: [1, 2, 3] -> mean 2, s = 1, half = t_{0.975,2} / sqrt(3).
    m, h = M.confidence_interval(torch.tensor([1.0, 2.0, 3.0]))
    assert float(m) == 2.0
    assert float(h) == pytest.approx(4.302652729749464 / math.sqrt(3), rel=1e-9)
    # One trial: no spread estimate.
    assert math.isnan(float(M.confidence_interval(torch.tensor([1.0]))[1]))


def test_student_t_quantile_refuses_bad_arguments():
    with pytest.raises(ValueError, match=r"quantile level must be in \(0, 1\), got 1.0"):
        M.student_t_ppf(1.0, 3)
    with pytest.raises(ValueError, match="degrees of freedom must be positive, got 0"):
        M.student_t_ppf(0.9, 0)
    assert M.student_t_ppf(0.5, 7) == 0.0
