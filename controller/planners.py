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

The planners' typed configs live in ``controller.planner_configs``, the noise and MPPI's
weights in ``controller.sampling``; ``make_planner(config)`` builds the planner a config
describes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

from controller.planner_configs import (
    PLANNERS,
    CEMConfig,
    MPPIConfig,
    PlannerConfig,
    RandomShootingConfig,
)
from controller.sampling import coloured_noise, mppi_weights

RolloutFn = Callable[[torch.Tensor], Any]
CostFn = Callable[[Any, torch.Tensor], torch.Tensor]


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


Planner = CEMPlanner | MPPIPlanner | RandomShootingPlanner
_PLANNER_OF = {
    CEMConfig: CEMPlanner,
    MPPIConfig: MPPIPlanner,
    RandomShootingConfig: RandomShootingPlanner,
}


def make_planner(config: PlannerConfig) -> Planner:
    """The planner a typed config describes (``CEMConfig`` -> ``CEMPlanner``, ...)."""
    cls = _PLANNER_OF.get(type(config))
    if cls is None:
        raise ValueError(
            f"make_planner takes a {', '.join(c.__name__ for c in _PLANNER_OF)} (the configs of "
            f"the planners {', '.join(PLANNERS)}), got {config!r}"
        )
    return cls(config)
