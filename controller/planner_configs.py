"""The planners' typed configs: ``CEMConfig``, ``MPPIConfig``, ``RandomShootingConfig``.

One config per planner (``controller.planners`` holds the implementations; ``make_planner``
builds the planner a config describes). Each config checks itself in ``__post_init__``: a bad
field is a ``ValueError`` naming the value and what is allowed. ``PlannerConfig`` is the union
``MPCConfig.planner`` takes; ``PLANNER_CONFIGS`` maps the planners' names ("cem", "mppi",
"random_shooting", the benchmarks' ``--planner`` values) to their config classes.

The smallest population of each planner (``MIN_POPULATION``): CEM and MPPI keep the shifted
previous plan as candidate 0 and need at least one sampled candidate besides it (2); random
shooting scores any number >= 1 of uniform sequences.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import torch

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

    # The planner's name (``PLANNER_CONFIGS``), its smallest population and why.
    name: ClassVar[str]
    MIN_POPULATION: ClassVar[int]
    POPULATION_RULE: ClassVar[str]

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

    def _validate_population(self, population: int) -> None:
        if population < self.MIN_POPULATION:
            raise ValueError(
                f"population={population}: allowed is an integer >= {self.MIN_POPULATION} "
                f"({self.POPULATION_RULE})"
            )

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

    name: ClassVar[str] = "cem"
    MIN_POPULATION: ClassVar[int] = 2
    POPULATION_RULE: ClassVar[str] = (
        "CEM keeps the shifted previous plan as candidate 0 and samples at least one more"
    )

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
        self._validate_population(self.population)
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

    name: ClassVar[str] = "mppi"
    MIN_POPULATION: ClassVar[int] = 2
    POPULATION_RULE: ClassVar[str] = (
        "MPPI keeps the shifted previous plan as candidate 0 and samples at least one more"
    )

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
        self._validate_population(self.population)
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

    name: ClassVar[str] = "random_shooting"
    MIN_POPULATION: ClassVar[int] = 1
    POPULATION_RULE: ClassVar[str] = "random shooting scores any number of uniform sequences"

    population: int = 256

    def __post_init__(self) -> None:
        self._validate_common()
        self._validate_population(self.population)


PlannerConfig = CEMConfig | MPPIConfig | RandomShootingConfig
# The planners by name (the benchmarks' --planner values), each name's config class.
PLANNER_CONFIGS: dict[str, type[PlannerConfig]] = {
    c.name: c for c in (CEMConfig, MPPIConfig, RandomShootingConfig)
}
PLANNERS = tuple(PLANNER_CONFIGS)
