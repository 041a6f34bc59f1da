"""Sampling-based trajectory optimisers: CEM (with iCEM options) and MPPI, model-agnostic.

Both planners optimise an action sequence ``(H, A)`` inside a box ``[low, high]`` given

- ``rollout(candidates) -> predictions``: ``candidates`` is a float32 torch tensor ``(K, H, A)``
  (K candidate sequences); ``predictions`` is anything (usually a dict of tensors with leading
  dimension K) and is passed straight to ``cost``;
- ``cost(predictions, candidates) -> (K,)`` float tensor, lower is better.

Everything is torch (the models are torch); tensors live on the CPU in float32. Both planners
keep a warm start between calls and shift it one control step after each call (the last action
is repeated, or replaced by zeros with ``shift_fill="zero"``): MPPI keeps its weighted mean, CEM
the best sequence it found (``warm_start="best"``) together with its per-step std
(``carry_std=True``) and, optionally, a fraction of its elites (``elite_carry``, iCEM). With
``action_repeat = r`` the sampled perturbations are held for ``r`` consecutive steps (Visual
Foresight holds each action a few steps), which lowers the effective dimension of the search
without coarsening the mean. ``noise_beta > 0`` samples coloured (power-law, PSD ~ 1/f^beta)
noise along time instead of white noise (iCEM, Pinneri et al. 2020). Randomness comes from a
private ``torch.Generator`` seeded by ``config.seed`` (and re-seeded by ``reset(seed)``), so a
planner is deterministic given its seed and its inputs.

MPPI's weights are exp(-(cost - min) / lambda). An absolute lambda is only meaningful for one cost
scale (lambda = 0.05 on costs of O(1-10) puts all the weight on one sample), so by default lambda
is found per iteration by bisection such that the effective sample size ESS = 1 / sum w^2 is
``target_ess`` times the number of candidates (``temperature_mode="ess"``); ``"normalized"``
measures lambda in units of the median cost gap, ``"absolute"`` is the plain lambda. Each call
reports its ESS and lambda in ``PlanResult.stats``.

``plan(rollout, cost, prior=...)`` accepts prior sequences ``(P, H, A)`` (for example a scripted
policy's plan): they replace P random samples of the first iteration (same budget), so the
planner never returns a sequence that scores worse than the best prior (prior-policy seeding).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

RolloutFn = Callable[[torch.Tensor], Any]
CostFn = Callable[[Any, torch.Tensor], torch.Tensor]

TEMPERATURE_MODES = ("ess", "normalized", "absolute")
# lambda when temperature is None: the old absolute value, and a moderate relative one.
DEFAULT_TEMPERATURE = {"absolute": 0.05, "normalized": 0.25}


@dataclass
class _CommonConfig:
    """Fields shared by every planner.

    horizon: planned steps H. action_dim: A (2 for planar fingertip velocity).
    action_low/high: the box the actions live in (scalar, same for every dimension).
    action_repeat: sampled perturbations are held for this many consecutive steps.
    shift_fill: "last" repeats the last action when shifting the warm start, "zero" appends zeros.
    seed: seed of the planner's private generator.
    """

    horizon: int = 5
    action_dim: int = 2
    action_low: float = -1.0
    action_high: float = 1.0
    action_repeat: int = 1
    shift_fill: str = "last"
    seed: int = 0

    def _validate_common(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {self.action_dim}")
        if not self.action_low < self.action_high:
            raise ValueError(
                f"action_low must be < action_high, got {self.action_low} >= {self.action_high}"
            )
        if self.action_repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {self.action_repeat}")
        if self.shift_fill not in ("last", "zero"):
            raise ValueError(f"shift_fill must be 'last' or 'zero', got {self.shift_fill!r}")

    def _validate_beta(self, beta: float) -> None:
        if not (math.isfinite(beta) and beta >= 0):
            raise ValueError(f"noise_beta must be a finite float >= 0 (0 = white), got {beta}")


@dataclass
class CEMConfig(_CommonConfig):
    """Cross-entropy method, with the iCEM options (Pinneri et al. 2020).

    population: candidates K per iteration. elites: best candidates refitted per iteration.
    iterations: refits per plan call. momentum: weight of the previous mean/std in the update
    (0 = pure refit). init_std: std of the first call and after reset, in action units.
    min_std: floor on the std so the search never collapses completely.
    keep_mean: include the current mean as candidate 0 (the shifted previous plan survives).
    warm_start: "best" (the next call is centred on the best sequence found, shifted) or "mean"
    (on the last refit elite mean, shifted; averaging two distinct good plans can give a bad one).
    carry_std: the next call starts from this call's final std, shifted one step (the new last
    step gets init_std) and floored at min_std; False restarts every call at init_std.
    noise_beta: exponent of the power-law noise along time (0 = white, iCEM uses 2-2.5).
    elite_carry: fraction of the elites carried over (iCEM): the best ceil(elite_carry * elites)
    of each iteration replace the last random samples of the next iteration, and those of a
    call's last iteration, shifted one step, those of the next call's first iteration.
    """

    population: int = 256
    elites: int = 25
    iterations: int = 3
    momentum: float = 0.1
    init_std: float = 0.5
    min_std: float = 0.05
    keep_mean: bool = True
    warm_start: str = "best"
    carry_std: bool = True
    noise_beta: float = 0.0
    elite_carry: float = 0.0

    def __post_init__(self) -> None:
        self._validate_common()
        if self.population < 2:
            raise ValueError(f"population must be >= 2, got {self.population}")
        if not 1 <= self.elites <= self.population:
            raise ValueError(
                f"elites must be in [1, population={self.population}], got {self.elites}"
            )
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if not 0.0 <= self.momentum < 1.0:
            raise ValueError(f"momentum must be in [0, 1), got {self.momentum}")
        if self.init_std <= 0:
            raise ValueError(f"init_std must be > 0, got {self.init_std}")
        if not 0 < self.min_std <= self.init_std:
            raise ValueError(
                f"min_std must be in (0, init_std={self.init_std}], got {self.min_std}"
            )
        if self.warm_start not in ("best", "mean"):
            raise ValueError(f"warm_start must be 'best' or 'mean', got {self.warm_start!r}")
        self._validate_beta(self.noise_beta)
        if not 0.0 <= self.elite_carry <= 1.0:
            raise ValueError(f"elite_carry must be in [0, 1], got {self.elite_carry}")
        room = self.population - int(self.keep_mean) - 1
        if self.n_carry > room:
            raise ValueError(
                f"elite_carry={self.elite_carry} carries {self.n_carry} elites but population="
                f"{self.population} leaves room for at most {room}"
            )

    @property
    def n_carry(self) -> int:
        """Elites carried to the next iteration / call: ceil(elite_carry * elites)."""
        return math.ceil(self.elite_carry * self.elites)


@dataclass
class MPPIConfig(_CommonConfig):
    """Model-predictive path integral control.

    population: candidates K per iteration. iterations: weighted updates per plan call.
    temperature_mode: how lambda of the weights exp(-(cost - min) / lambda) is chosen:
    "ess" (default): bisection on lambda so that ESS = 1 / sum w^2 = target_ess * (finite
    candidates); "normalized": lambda = temperature * median(cost - min); "absolute":
    lambda = temperature.
    temperature: lambda ("absolute", default 0.05) or lambda per median cost gap ("normalized",
    default 0.25); None = that default; must stay None with "ess".
    target_ess: the ESS fraction aimed at by "ess", in (0, 1].
    noise_std: per-dimension std of the Gaussian perturbation (length A, or one float for all),
    used when noise_cov is None. noise_cov: full (A, A) covariance, overrides noise_std.
    noise_beta: exponent of the power-law noise along time (0 = white).
    Samples are clipped to the box. keep_mean: include the current mean as candidate 0.
    """

    population: int = 256
    iterations: int = 1
    temperature_mode: str = "ess"
    temperature: float | None = None
    target_ess: float = 0.1
    noise_std: float | list[float] = 0.5
    noise_cov: list[list[float]] | None = None
    noise_beta: float = 0.0
    keep_mean: bool = True
    _chol: torch.Tensor = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self._validate_common()
        if self.population < 2:
            raise ValueError(f"population must be >= 2, got {self.population}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if self.temperature is not None and not self.temperature > 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}")
        if self.temperature_mode not in TEMPERATURE_MODES:
            raise ValueError(
                f"temperature_mode must be one of {TEMPERATURE_MODES}, "
                f"got {self.temperature_mode!r}"
            )
        if self.temperature_mode == "ess" and self.temperature is not None:
            raise ValueError(
                f"temperature={self.temperature} is not used with temperature_mode='ess' "
                "(set target_ess, or temperature_mode='absolute' / 'normalized')"
            )
        if not 0.0 < self.target_ess <= 1.0:
            raise ValueError(f"target_ess must be in (0, 1], got {self.target_ess}")
        self._validate_beta(self.noise_beta)
        a = self.action_dim
        if self.noise_cov is not None:
            cov = torch.as_tensor(self.noise_cov, dtype=torch.float64)
            if cov.shape != (a, a):
                raise ValueError(f"noise_cov must be ({a}, {a}), got shape {tuple(cov.shape)}")
            if not torch.allclose(cov, cov.T):
                raise ValueError(f"noise_cov must be symmetric, got {self.noise_cov}")
            chol, info = torch.linalg.cholesky_ex(cov)
            if int(info) != 0:
                raise ValueError(f"noise_cov must be positive definite, got {self.noise_cov}")
        else:
            std = torch.as_tensor(self.noise_std, dtype=torch.float64).reshape(-1)
            if std.numel() == 1:
                std = std.expand(a)
            if std.numel() != a or bool((std <= 0).any()):
                raise ValueError(
                    f"noise_std must be one positive float or {a} positive floats, "
                    f"got {self.noise_std}"
                )
            chol = torch.diag(std)
        self._chol = chol.to(torch.float32)


@dataclass
class RandomShootingConfig(_CommonConfig):
    """Random shooting: `population` uniform random sequences in the box, scored once, the
    best kept. No refinement and no warm start: the baseline for "planning with the same
    budget but without the optimiser"."""

    population: int = 256

    def __post_init__(self) -> None:
        self._validate_common()
        if self.population < 1:
            raise ValueError(f"population must be >= 1, got {self.population}")


@dataclass
class PlanResult:
    """Outcome of one plan call.

    actions: (H, A) the best candidate sequence evaluated in this call (execute actions[0]).
    mean: (H, A) the warm start the planner keeps, before the shift: MPPI's weighted mean,
    CEM's best sequence (warm_start="best") or last refit mean ("mean"), random shooting's best.
    cost: float, cost of `actions`. cost_history: per iteration, the mean cost of the elites
    (CEM) or the weighted mean cost (MPPI).
    predictions: the rollout output for `actions` alone (leading dimension 1) when the rollout
    returns a tensor or a dict of tensors / None with leading dimension K; otherwise None.
    n_evaluated: candidates scored in total.
    stats: per-iteration diagnostics, lists of floats: MPPI "ess" (1 / sum w^2) and
    "temperature" (the lambda used); CEM "std" (mean sampling std) and "n_carried" (carried
    elites in the population). Empty for random shooting.
    """

    actions: torch.Tensor
    mean: torch.Tensor
    cost: float
    cost_history: list[float]
    predictions: Any
    n_evaluated: int
    stats: dict[str, list[float]] = field(default_factory=dict)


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


def _shifted(x: torch.Tensor, fill: str | float) -> torch.Tensor:
    """(..., H, A) -> one step later along H: the last step repeated ("last"), zeros ("zero")
    or the given constant."""
    last = x[..., -1:, :]
    if fill == "last":
        tail = last
    elif fill == "zero":
        tail = torch.zeros_like(last)
    else:
        tail = torch.full_like(last, float(fill))
    return torch.cat([x[..., 1:, :], tail], dim=-2)


class _SamplingPlanner:
    config: CEMConfig | MPPIConfig

    def __init__(self, config: CEMConfig | MPPIConfig) -> None:
        self.config = config
        self._gen = torch.Generator()
        self._prior: torch.Tensor | None = None
        self.reset()

    # ---- state ---------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """Forget the warm start and re-seed (config.seed when seed is None)."""
        c = self.config
        self._gen.manual_seed(int(c.seed if seed is None else seed))
        self.mean = torch.zeros(c.horizon, c.action_dim)
        self._reset_spread()

    def _reset_spread(self) -> None:  # overridden by CEM
        pass

    def shift(self) -> None:
        """Advance the warm start by one control step (call after executing actions[0])."""
        self.mean = _shifted(self.mean, self.config.shift_fill)

    def notify_executed(self, u: torch.Tensor | Any) -> None:
        """Tell the planner which action (A,) was executed at the current step (the safety
        filter may have changed the plan's first action): it replaces the first step of the
        stored warm start (and of CEM's carried elites), so a shift made afterwards continues
        from what was executed (with horizon 1 and shift_fill="last", the next call starts
        from it). Call after ``plan(..., shift=False)`` and before ``shift()``."""
        c = self.config
        u = torch.as_tensor(u, dtype=torch.float32).reshape(-1)
        if u.shape[0] != c.action_dim or not bool(torch.isfinite(u).all()):
            raise ValueError(f"executed action must be {c.action_dim} finite floats, got {u}")
        u = u.clamp(c.action_low, c.action_high)
        self.mean = self.mean.clone()
        self.mean[0] = u
        elites = getattr(self, "elites", None)
        if elites is not None:
            self.elites = elites.clone()
            self.elites[:, 0] = u

    def _held(self, x: torch.Tensor) -> torch.Tensor:
        """(K, ceil(H / r), A) knots -> (K, H, A), each knot held r steps."""
        r, h = self.config.action_repeat, self.config.horizon
        return x.repeat_interleave(r, dim=1)[:, :h]

    def _knots(self) -> int:
        return math.ceil(self.config.horizon / self.config.action_repeat)

    def _gaussian_knots(self, k: int) -> torch.Tensor:
        """(k, knots, A) standard normal noise, white or coloured along time (noise_beta)."""
        c = self.config
        if c.noise_beta > 0:
            return coloured_noise(k, self._knots(), c.action_dim, c.noise_beta, self._gen)
        return torch.randn(k, self._knots(), c.action_dim, generator=self._gen)

    def plan(
        self,
        rollout: RolloutFn,
        cost: CostFn,
        shift: bool = True,
        prior: torch.Tensor | None = None,
    ) -> PlanResult:
        """Optimise the plan; when shift is True the stored warm start is shifted afterwards so
        the next call starts from the remainder of this plan.

        prior: optional (P, H, A) or (H, A) sequences (clipped to the box) evaluated in the
        first iteration in place of P random samples; the result is at least as good as the
        best of them (by the cost) and, being scored with the rest, they pull the CEM elites
        / MPPI weights toward themselves when they are good."""
        self._prior = self._check_prior(prior)
        try:
            result = self._plan(rollout, cost)
        finally:
            self._prior = None
        self.mean = result.mean.clone()
        if shift:
            self.shift()
        return result

    def _room(self) -> int:
        """How many prior sequences fit in the first iteration's population."""
        c = self.config
        return c.population - int(getattr(c, "keep_mean", False)) - getattr(c, "n_carry", 0)

    def _check_prior(self, prior) -> torch.Tensor | None:
        if prior is None:
            return None
        c = self.config
        p = torch.as_tensor(prior, dtype=torch.float32)
        if p.dim() == 2:
            p = p[None]
        if p.dim() != 3 or tuple(p.shape[1:]) != (c.horizon, c.action_dim):
            raise ValueError(
                f"prior must be (P, {c.horizon}, {c.action_dim}) or ({c.horizon}, "
                f"{c.action_dim}), got shape {tuple(p.shape)}"
            )
        room = self._room()
        if not 1 <= p.shape[0] <= room:
            raise ValueError(f"prior must hold 1 to {room} sequences, got {p.shape[0]}")
        if not bool(torch.isfinite(p).all()):
            raise ValueError("prior must be finite")
        return p.clamp(c.action_low, c.action_high)

    def _insert_prior(self, cand: torch.Tensor, first: bool) -> torch.Tensor:
        """Put the prior sequences after the kept mean (first iteration only)."""
        if first and self._prior is not None:
            i = int(getattr(self.config, "keep_mean", False))
            cand[i : i + self._prior.shape[0]] = self._prior
        return cand

    def _evaluate(self, rollout: RolloutFn, cost: CostFn, cand: torch.Tensor):
        preds = rollout(cand)
        costs = torch.as_tensor(cost(preds, cand), dtype=torch.float32).reshape(-1)
        if costs.shape[0] != cand.shape[0]:
            raise ValueError(
                f"cost returned {costs.shape[0]} values for {cand.shape[0]} candidates"
            )
        # A NaN cost (a diverged prediction) must never win.
        costs = torch.nan_to_num(costs, nan=float("inf"), posinf=float("inf"))
        return preds, costs

    def _plan(self, rollout: RolloutFn, cost: CostFn) -> PlanResult:
        raise NotImplementedError


class CEMPlanner(_SamplingPlanner):
    """CEM with truncated-Gaussian sampling inside the action box (inverse-CDF sampling, so
    samples are exactly inside the bounds and never piled up on them by clipping).

    Between calls it keeps `mean` (the warm start), `std` (H, A) (the carried spread) and
    `elites` (n_carry, H, A) or None (the carried elites), all shifted by `shift()`."""

    config: CEMConfig

    def _reset_spread(self) -> None:
        c = self.config
        self.std = torch.full((c.horizon, c.action_dim), float(c.init_std))
        self.elites: torch.Tensor | None = None

    def shift(self) -> None:
        super().shift()
        # The new last step has not been optimised yet: it gets the initial spread.
        self.std = _shifted(self.std, self.config.init_std)
        if self.elites is not None:
            self.elites = _shifted(self.elites, self.config.shift_fill)

    def _sample(self, mean: torch.Tensor, std: torch.Tensor, k: int) -> torch.Tensor:
        c = self.config
        # One uniform per knot, shared by the steps it is held for: the sample follows the mean
        # inside the knot and stays inside the box at every step. Coloured noise enters through
        # its Gaussian CDF (uniform marginals, the time correlation kept).
        if c.noise_beta > 0:
            u = torch.special.ndtr(self._gaussian_knots(k))
        else:
            u = torch.rand(k, self._knots(), c.action_dim, generator=self._gen)
        u = self._held(u)
        lo = torch.special.ndtr((c.action_low - mean) / std)
        hi = torch.special.ndtr((c.action_high - mean) / std)
        p = (lo + u * (hi - lo)).clamp(1e-6, 1 - 1e-6)
        x = mean + std * torch.special.ndtri(p)
        return x.clamp(c.action_low, c.action_high)

    def _plan(self, rollout: RolloutFn, cost: CostFn) -> PlanResult:
        c = self.config
        mean = self.mean.clamp(c.action_low, c.action_high)
        if c.carry_std:
            std = self.std.clamp_min(c.min_std)
        else:
            std = torch.full_like(mean, float(c.init_std))
        carried = self.elites
        best_cost, best_seq, best_pred = float("inf"), mean.clone(), None
        history: list[float] = []
        stats: dict[str, list[float]] = {"std": [], "n_carried": []}
        n_eval = 0
        for it in range(c.iterations):
            cand = self._sample(mean, std, c.population)
            if c.keep_mean:
                cand[0] = mean
            cand = self._insert_prior(cand, it == 0)
            n_car = 0 if carried is None else carried.shape[0]
            if n_car:  # iCEM: the carried elites replace the last random samples
                cand[c.population - n_car :] = carried.clamp(c.action_low, c.action_high)
            stats["std"].append(float(std.mean()))
            stats["n_carried"].append(float(n_car))
            preds, costs = self._evaluate(rollout, cost, cand)
            n_eval += cand.shape[0]
            order = torch.argsort(costs)
            elite = cand[order[: c.elites]]
            history.append(float(costs[order[: c.elites]].mean()))
            if float(costs[order[0]]) < best_cost:
                best_cost = float(costs[order[0]])
                best_seq = cand[order[0]].clone()
                best_pred = take_candidate(preds, int(order[0]))
            carried = elite[: c.n_carry].clone() if c.n_carry else None
            new_mean = elite.mean(0)
            new_std = elite.std(0, unbiased=False) if c.elites > 1 else std
            mean = (c.momentum * mean + (1 - c.momentum) * new_mean).clamp(
                c.action_low, c.action_high
            )
            std = (c.momentum * std + (1 - c.momentum) * new_std).clamp_min(c.min_std)
        self.std = std
        self.elites = carried
        warm = best_seq.clone() if c.warm_start == "best" else mean
        return PlanResult(best_seq, warm, best_cost, history, best_pred, n_eval, stats)


class MPPIPlanner(_SamplingPlanner):
    """MPPI: Gaussian perturbations (full covariance, white or coloured in time) of the mean,
    clipped to the box, averaged with weights exp(-(cost - min cost) / lambda), lambda chosen
    by `temperature_mode` (see `mppi_weights`)."""

    config: MPPIConfig

    def _plan(self, rollout: RolloutFn, cost: CostFn) -> PlanResult:
        c = self.config
        mean = self.mean.clamp(c.action_low, c.action_high)
        best_cost, best_seq, best_pred = float("inf"), mean.clone(), None
        history: list[float] = []
        stats: dict[str, list[float]] = {"ess": [], "temperature": []}
        n_eval = 0
        for it in range(c.iterations):
            eps = self._held(self._gaussian_knots(c.population) @ c._chol.T)
            cand = (mean + eps).clamp(c.action_low, c.action_high)
            if c.keep_mean:
                cand[0] = mean
            cand = self._insert_prior(cand, it == 0)
            preds, costs = self._evaluate(rollout, cost, cand)
            n_eval += cand.shape[0]
            finite = torch.isfinite(costs)
            if not bool(finite.any()):
                history.append(float("inf"))
                stats["ess"].append(0.0)
                stats["temperature"].append(float("nan"))
                continue
            w, lam, ess = mppi_weights(costs, c.temperature_mode, c.temperature, c.target_ess)
            stats["ess"].append(ess)
            stats["temperature"].append(lam)
            history.append(float((w * torch.where(finite, costs, 0.0)).sum()))
            i = int(torch.argmin(costs))
            if float(costs[i]) < best_cost:
                best_cost, best_seq = float(costs[i]), cand[i].clone()
                best_pred = take_candidate(preds, i)
            # Round-off of the weighted mean can leave the box by an ulp: clamp.
            mean = (w[:, None, None] * cand).sum(0).clamp(c.action_low, c.action_high)
        return PlanResult(best_seq, mean, best_cost, history, best_pred, n_eval, stats)


class RandomShootingPlanner(_SamplingPlanner):
    """Uniform random candidates (held `action_repeat` steps), one evaluation, best wins."""

    config: RandomShootingConfig

    def shift(self) -> None:  # nothing carried over between calls
        self.mean = torch.zeros_like(self.mean)

    def _plan(self, rollout: RolloutFn, cost: CostFn) -> PlanResult:
        c = self.config
        u = torch.rand(c.population, self._knots(), c.action_dim, generator=self._gen)
        cand = self._held(c.action_low + (c.action_high - c.action_low) * u)
        cand = self._insert_prior(cand, True)
        preds, costs = self._evaluate(rollout, cost, cand)
        i = int(torch.argmin(costs))
        best = take_candidate(preds, i)
        return PlanResult(
            cand[i].clone(), cand[i].clone(), float(costs[i]), [float(costs[i])], best, c.population
        )


def take_candidate(preds: Any, i: int) -> Any:
    """Row i of a rollout output (tensor, or dict of tensors / None / other), kept 1-long."""
    if isinstance(preds, torch.Tensor):
        return preds[i : i + 1]
    if isinstance(preds, dict):
        return {
            k: take_candidate(v, i) if isinstance(v, torch.Tensor) else v for k, v in preds.items()
        }
    return None


PLANNERS = ("cem", "mppi", "random_shooting")


def make_planner(name: str, **kwargs) -> CEMPlanner | MPPIPlanner | RandomShootingPlanner:
    """`make_planner("cem" | "mppi" | "random_shooting", **config_fields)`."""
    if name == "cem":
        return CEMPlanner(CEMConfig(**kwargs))
    if name == "mppi":
        return MPPIPlanner(MPPIConfig(**kwargs))
    if name == "random_shooting":
        return RandomShootingPlanner(RandomShootingConfig(**kwargs))
    raise ValueError(f"planner must be one of {PLANNERS}, got {name!r}")
