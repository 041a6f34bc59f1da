"""The planners' sampling maths: coloured (power-law) noise along time and MPPI's weights.

``coloured_noise`` draws Gaussian noise with PSD ~ 1/f^beta along the horizon (iCEM, Pinneri
et al. 2020; beta = 0 is white); ``mppi_weights`` turns candidates' costs into normalised
weights exp(-(cost - min) / lambda), with lambda absolute, relative to the median cost gap, or
found by bisection for a target effective sample size (the planners' module doc).
"""

from __future__ import annotations

import functools
import math

import torch

from controller.planner_configs import DEFAULT_TEMPERATURE, TEMPERATURE_MODES


@functools.lru_cache(maxsize=32)
def _colour_map(n: int, beta: float) -> torch.Tensor:
    """(n, c) float32 map from c white standard normals to n steps of power-law noise.

    As the `colorednoise` package: Fourier coefficients with independent N(0, s_f^2) real and
    imaginary parts, s_f = f^(-beta/2), the zero frequency given the lowest one's scale 1/n;
    the zero (and, for even n, the Nyquist) coefficient of a real signal is real and gets the
    variance of both parts. The inverse FFT is linear, so it is applied once to the basis."""
    m = n // 2 + 1
    f = torch.fft.rfftfreq(n, dtype=torch.float64)
    f[0] = 1.0 / n
    s = f ** (-beta / 2.0)
    nyq = n % 2 == 0 and n > 1
    real_only = {0, m - 1} if nyq else {0}
    cols = []
    for k in range(m):
        one = torch.zeros(m, dtype=torch.complex128)
        one[k] = s[k] * (math.sqrt(2.0) if k in real_only else 1.0)
        cols.append(torch.fft.irfft(one, n=n))
        if k not in real_only:
            one[k] = 1j * s[k]
            cols.append(torch.fft.irfft(one, n=n))
    g = torch.stack(cols, dim=1)  # (n, c)
    # Unit marginal variance; the process is stationary, so every row has the same norm.
    g = g / g.norm(dim=1, keepdim=True)
    return g.to(torch.float32)


def coloured_noise(
    k: int, n: int, a: int, beta: float, generator: torch.Generator | None = None
) -> torch.Tensor:
    """(k, n, a) float32 Gaussian noise, stationary along n with unit variance at every step and
    power spectral density ~ 1 / f^beta (0 = white, 1 = pink, 2 = brown), independent across k
    and a (Pinneri et al. 2020; see `_colour_map`)."""
    g = _colour_map(int(n), float(beta))
    z = torch.randn(k, a, g.shape[1], generator=generator)
    return (z @ g.T).transpose(1, 2).contiguous()


def mppi_weights(
    costs: torch.Tensor, mode: str, temperature: float | None = None, target_ess: float = 0.1
) -> tuple[torch.Tensor, float, float]:
    """Normalised MPPI weights of (K,) costs (inf = excluded, weight 0; at least one finite).

    mode "absolute": w ~ exp(-(c - min) / temperature); "normalized": lambda = temperature *
    median(c - min) (the max gap, then 1, when the median gap is 0); "ess": lambda by bisection
    in log space so that ESS = 1 / sum w^2 = target_ess * (finite count), clamped to
    [1, finite count]. Returns (w (K,), lambda, ESS)."""
    finite = torch.isfinite(costs)
    d = (costs - costs[finite].min()).double()
    d = torch.where(finite, d, torch.inf)

    def weights(lam: float) -> torch.Tensor:
        w = torch.exp(-d / lam)
        return w / w.sum()

    def ess(w: torch.Tensor) -> float:
        return float(1.0 / (w**2).sum())

    df = d[finite]
    if mode == "absolute":
        lam = float(temperature if temperature is not None else DEFAULT_TEMPERATURE[mode])
    elif mode == "normalized":
        t = float(temperature if temperature is not None else DEFAULT_TEMPERATURE[mode])
        scale = float(df.median())
        if scale <= 0:
            scale = float(df.max())
        lam = t * (scale if scale > 0 else 1.0)
    elif mode == "ess":
        gap = float(df.max())
        if gap <= 0:  # all finite costs equal: uniform weights whatever lambda
            lam = 1.0
        else:
            n = int(finite.sum())
            target = min(max(target_ess * n, 1.0), float(n))
            # ESS rises monotonically with lambda: from the count of minima to n.
            lo, hi = math.log(gap * 1e-8), math.log(gap * 1e4)
            for _ in range(50):
                mid = 0.5 * (lo + hi)
                if ess(weights(math.exp(mid))) < target:
                    lo = mid
                else:
                    hi = mid
            lam = math.exp(0.5 * (lo + hi))
    else:
        raise ValueError(f"temperature mode must be one of {TEMPERATURE_MODES}, got {mode!r}")
    w = weights(lam)
    return w.to(torch.float32), lam, ess(w)
