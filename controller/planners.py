"""Sampling-based trajectory optimisers: CEM and MPPI, model-agnostic.

Both planners optimise an action sequence ``(H, A)`` inside a box ``[low, high]`` given

- ``rollout(candidates) -> predictions``: ``candidates`` is a float32 torch tensor ``(K, H, A)``
  (K candidate sequences); ``predictions`` is anything (usually a dict of tensors with leading
  dimension K) and is passed straight to ``cost``;
- ``cost(predictions, candidates) -> (K,)`` float tensor, lower is better.

Everything is torch (the models are torch); tensors live on the CPU in float32. Both planners
keep their mean plan between calls and warm-start the next call by shifting it one control step
(the last action is repeated, or replaced by ``shift_fill``). With ``action_repeat = r`` the
sampled perturbations are held for ``r`` consecutive steps (Visual Foresight holds each action a
few steps), which lowers the effective dimension of the search without coarsening the mean.
Randomness comes from a private ``torch.Generator`` seeded by ``config.seed`` (and re-seeded by
``reset(seed)``), so a planner is deterministic given its seed and its inputs.

``plan(rollout, cost, prior=...)`` accepts prior sequences ``(P, H, A)`` (for example a scripted
policy's plan): they replace P random samples of the first iteration (same budget), so the
planner never returns a sequence that scores worse than the best prior (prior-policy seeding).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

RolloutFn = Callable[[torch.Tensor], Any]
CostFn = Callable[[Any, torch.Tensor], torch.Tensor]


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


@dataclass
class CEMConfig(_CommonConfig):
    """Cross-entropy method.

    population: candidates K per iteration. elites: best candidates refitted per iteration.
    iterations: refits per plan call. momentum: weight of the previous mean/std in the update
    (0 = pure refit). init_std: std of the first call and after reset, in action units.
    min_std: floor on the std so the search never collapses completely.
    keep_mean: include the current mean as candidate 0 (the shifted previous plan survives).
    """

    population: int = 256
    elites: int = 25
    iterations: int = 3
    momentum: float = 0.1
    init_std: float = 0.5
    min_std: float = 0.05
    keep_mean: bool = True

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


@dataclass
class MPPIConfig(_CommonConfig):
    """Model-predictive path integral control.

    population: candidates K per iteration. iterations: weighted updates per plan call.
    temperature: lambda of the exponential weights exp(-(cost - min) / lambda); small = greedy.
    noise_std: per-dimension std of the Gaussian perturbation (length A, or one float for all),
    used when noise_cov is None. noise_cov: full (A, A) covariance, overrides noise_std.
    Samples are clipped to the action box. keep_mean: include the current mean as candidate 0.
    """

    population: int = 256
    iterations: int = 1
    temperature: float = 0.05
    noise_std: float | list[float] = 0.5
    noise_cov: list[list[float]] | None = None
    keep_mean: bool = True
    _chol: torch.Tensor = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self._validate_common()
        if self.population < 2:
            raise ValueError(f"population must be >= 2, got {self.population}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if not self.temperature > 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}")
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
    mean: (H, A) the planner's mean after the last update (the next call's warm start, shifted).
    cost: float, cost of `actions`. cost_history: per iteration, the mean cost of the elites
    (CEM) or the weighted mean cost (MPPI).
    predictions: the rollout output for `actions` alone (leading dimension 1) when the rollout
    returns a tensor or a dict of tensors / None with leading dimension K; otherwise None.
    n_evaluated: candidates scored in total.
    """

    actions: torch.Tensor
    mean: torch.Tensor
    cost: float
    cost_history: list[float]
    predictions: Any
    n_evaluated: int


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
        fill = (
            self.mean[-1:] if self.config.shift_fill == "last" else torch.zeros_like(self.mean[-1:])
        )
        self.mean = torch.cat([self.mean[1:], fill], dim=0)

    def _held(self, x: torch.Tensor) -> torch.Tensor:
        """(K, ceil(H / r), A) knots -> (K, H, A), each knot held r steps."""
        r, h = self.config.action_repeat, self.config.horizon
        return x.repeat_interleave(r, dim=1)[:, :h]

    def _knots(self) -> int:
        return math.ceil(self.config.horizon / self.config.action_repeat)

    def plan(
        self,
        rollout: RolloutFn,
        cost: CostFn,
        shift: bool = True,
        prior: torch.Tensor | None = None,
    ) -> PlanResult:
        """Optimise the plan; when shift is True the stored mean is shifted afterwards so the
        next call starts from the remainder of this plan.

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
        room = c.population - int(getattr(c, "keep_mean", False))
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
    samples are exactly inside the bounds and never piled up on them by clipping)."""

    config: CEMConfig

    def _reset_spread(self) -> None:
        c = self.config
        self.std = torch.full((c.horizon, c.action_dim), float(c.init_std))

    def _sample(self, mean: torch.Tensor, std: torch.Tensor, k: int) -> torch.Tensor:
        c = self.config
        # One uniform per knot, shared by the steps it is held for: the sample follows the mean
        # inside the knot and stays inside the box at every step.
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
        # The spread restarts each call: the warm start carries the mean, not a collapsed std.
        std = torch.full_like(mean, float(c.init_std))
        best_cost, best_seq, best_pred = float("inf"), mean.clone(), None
        history: list[float] = []
        n_eval = 0
        for it in range(c.iterations):
            cand = self._sample(mean, std, c.population)
            if c.keep_mean:
                cand[0] = mean
            cand = self._insert_prior(cand, it == 0)
            preds, costs = self._evaluate(rollout, cost, cand)
            n_eval += cand.shape[0]
            order = torch.argsort(costs)
            elite = cand[order[: c.elites]]
            history.append(float(costs[order[: c.elites]].mean()))
            if float(costs[order[0]]) < best_cost:
                best_cost = float(costs[order[0]])
                best_seq = cand[order[0]].clone()
                best_pred = take_candidate(preds, int(order[0]))
            new_mean = elite.mean(0)
            new_std = elite.std(0, unbiased=False) if c.elites > 1 else std
            mean = (c.momentum * mean + (1 - c.momentum) * new_mean).clamp(
                c.action_low, c.action_high
            )
            std = (c.momentum * std + (1 - c.momentum) * new_std).clamp_min(c.min_std)
        self.std = std
        return PlanResult(best_seq, mean, best_cost, history, best_pred, n_eval)


class MPPIPlanner(_SamplingPlanner):
    """MPPI: Gaussian perturbations (full covariance) of the mean, clipped to the box, averaged
    with weights exp(-(cost - min cost) / temperature)."""

    config: MPPIConfig

    def _plan(self, rollout: RolloutFn, cost: CostFn) -> PlanResult:
        c = self.config
        mean = self.mean.clamp(c.action_low, c.action_high)
        best_cost, best_seq, best_pred = float("inf"), mean.clone(), None
        history: list[float] = []
        n_eval = 0
        for it in range(c.iterations):
            eps = torch.randn(c.population, self._knots(), c.action_dim, generator=self._gen)
            eps = self._held(eps @ c._chol.T)
            cand = (mean + eps).clamp(c.action_low, c.action_high)
            if c.keep_mean:
                cand[0] = mean
            cand = self._insert_prior(cand, it == 0)
            preds, costs = self._evaluate(rollout, cost, cand)
            n_eval += cand.shape[0]
            finite = torch.isfinite(costs)
            if not bool(finite.any()):
                history.append(float("inf"))
                continue
            cmin = costs[finite].min()
            w = torch.where(finite, torch.exp(-(costs - cmin) / c.temperature), 0.0)
            w = w / w.sum()
            history.append(float((w * torch.where(finite, costs, 0.0)).sum()))
            i = int(torch.argmin(costs))
            if float(costs[i]) < best_cost:
                best_cost, best_seq = float(costs[i]), cand[i].clone()
                best_pred = take_candidate(preds, i)
            # Round-off of the weighted mean can leave the box by an ulp: clamp.
            mean = (w[:, None, None] * cand).sum(0).clamp(c.action_low, c.action_high)
        return PlanResult(best_seq, mean, best_cost, history, best_pred, n_eval)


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
