"""``SafetyConfig``: the QP safety filter's limits, the env-derived ones bound from the env.

``ENV_FIELDS`` names the ``EnvLimits`` field each env-derived setting comes from; ``bind`` takes
them from an env's limits and checks explicit values against it (see the class doc).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from controller.limits import check_limits, env_limits

SLIP_MODES = ("loaded", "aggregate")


# SafetyConfig fields that describe the env, with the EnvLimits field each comes from.
ENV_FIELDS = {
    "dt": "dt",
    "max_speed": "max_speed",
    "workspace_low": "ee_workspace",
    "workspace_high": "ee_workspace",
    "mu_limit": "taxel_mu_limit",
    "contact_threshold": "taxel_contact_threshold",
    "min_normal": "taxel_min_normal",
    "max_normal": "taxel_max_normal",
}


@dataclass
class SafetyConfig:
    """Limits of the filter.

    action_low/high: action box (normalised velocity). rate_limit: max change of each action
    component between consecutive control steps. n_facets: polygon facets of the friction-cone
    approximation. slip_constraints: False disables the taxel rows (e.g. for predictors
    without taxels). slip_mode: "loaded" (a cone per loaded taxel) or "aggregate" (one cone on
    the summed shear / summed normal), see the module doc. slip_load_fraction: in "loaded"
    mode a taxel gets a cone when its normal exceeds max(contact_threshold, slip_load_fraction
    * the peak taxel normal), in [0, 1). penalty: L1 weight rho of the slack (per action unit
    of violation; large enough to be exact, see the module doc). feas_tol: tolerance for "the
    planned action is feasible", for checking a solution and for "a slack is nonzero".
    backend: "osqp" (persistent OSQP workspace, fast) or "cvxpy" (DPP problem through cvxpy).

    From the env (``None`` = take the env's value when bound, see :meth:`bind`; ``ENV_FIELDS``
    names the ``EnvLimits`` field of each): workspace_low/high: (x, y) box in metres (table
    frame) the fingertip must stay in (``ee_workspace``); dt, max_speed: action u moves the
    fingertip by dt * max_speed * u (m) per step; mu_limit: allowed shear/normal ratio on
    loaded taxels (``taxel_mu_limit``, calibrated to the taxels); contact_threshold: a taxel
    is in contact when its predicted normal force exceeds this (N); min_normal: total normal
    force (N) kept while the plan pushes; max_normal: per-taxel normal force cap (N).

    Explicit values: ``dt`` and ``max_speed`` are facts about the env and must equal its values
    (else :meth:`bind` refuses); a workspace must lie inside the env's (a tighter box is a
    deliberate safety margin; a wider one is refused, the env clips there anyway); the taxel
    limits (mu_limit, contact_threshold, min_normal, max_normal) are tuning: an explicit value
    is a deliberate override of the env's calibration (e.g. a more conservative mu_limit).
    """

    action_low: float = -1.0
    action_high: float = 1.0
    rate_limit: float = 1.0
    workspace_low: tuple[float, float] | None = None
    workspace_high: tuple[float, float] | None = None
    dt: float | None = None
    max_speed: float | None = None
    mu_limit: float | None = None
    contact_threshold: float | None = None
    min_normal: float | None = None
    max_normal: float | None = None
    n_facets: int = 8
    slip_constraints: bool = True
    slip_mode: str = "loaded"
    slip_load_fraction: float = 0.25
    penalty: float = 1e4
    feas_tol: float = 1e-6
    backend: str = "osqp"

    def __post_init__(self) -> None:
        if self.backend not in ("osqp", "cvxpy"):
            raise ValueError(f"backend must be 'osqp' or 'cvxpy', got {self.backend!r}")
        if self.slip_mode not in SLIP_MODES:
            raise ValueError(f"slip_mode must be 'loaded' or 'aggregate', got {self.slip_mode!r}")
        if not 0 <= self.slip_load_fraction < 1:
            raise ValueError(f"slip_load_fraction must be in [0, 1), got {self.slip_load_fraction}")
        if not (math.isfinite(self.penalty) and self.penalty > 0):
            raise ValueError(f"penalty must be a finite float > 0, got {self.penalty}")
        if not self.action_low < self.action_high:
            raise ValueError(
                f"action_low must be < action_high, got {self.action_low}, {self.action_high}"
            )
        if not self.rate_limit > 0:
            raise ValueError(f"rate_limit must be > 0, got {self.rate_limit}")
        for name in ("workspace_low", "workspace_high"):
            v = getattr(self, name)
            if v is not None:
                v = tuple(float(x) for x in v)
                if len(v) != 2:
                    raise ValueError(f"{name} must be (x, y), got {v}")
                setattr(self, name, v)
        lo, hi = self.workspace_low, self.workspace_high
        if (lo is None) != (hi is None):
            raise ValueError(
                f"workspace_low and workspace_high must both be given or both None (from the "
                f"env), got {lo}, {hi}"
            )
        if lo is not None and not all(a < b for a, b in zip(lo, hi, strict=True)):
            raise ValueError(f"workspace_low must be < workspace_high, got {lo}, {hi}")
        for name in ("dt", "max_speed", "mu_limit", "max_normal", "feas_tol"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"{name} must be > 0, got {v}")
        for name in ("contact_threshold", "min_normal"):
            v = getattr(self, name)
            if v is not None and v < 0:
                raise ValueError(f"{name} must be >= 0, got {v}")
        if self.n_facets < 3:
            raise ValueError(f"n_facets must be >= 3, got {self.n_facets}")

    @property
    def unbound(self) -> list[str]:
        """The env-derived fields still None (empty once bound or fully explicit)."""
        return [f for f in ENV_FIELDS if getattr(self, f) is None]

    def bind(self, limits: Any) -> SafetyConfig:
        """A copy with every None field taken from ``limits`` (an ``EnvLimits``-like object,
        ``env.unwrapped.limits``); explicit values are checked against it (see the class doc)."""
        check_limits(limits)
        (x0, x1), (y0, y1) = limits.ee_workspace
        env = {
            "dt": float(limits.dt),
            "max_speed": float(limits.max_speed),
            "workspace_low": (float(x0), float(y0)),
            "workspace_high": (float(x1), float(y1)),
            "mu_limit": float(limits.taxel_mu_limit),
            "contact_threshold": float(limits.taxel_contact_threshold),
            "min_normal": float(limits.taxel_min_normal),
            "max_normal": float(limits.taxel_max_normal),
        }
        for name in ("dt", "max_speed"):
            v = getattr(self, name)
            if v is not None and not math.isclose(v, env[name], rel_tol=1e-9):
                raise ValueError(
                    f"SafetyConfig.{name}={v} contradicts the env's {name}={env[name]}; leave it "
                    "None to take the env's value"
                )
        if self.workspace_low is not None:
            lo, hi = np.asarray(self.workspace_low), np.asarray(self.workspace_high)
            if np.any(lo < np.asarray(env["workspace_low"]) - 1e-12) or np.any(
                hi > np.asarray(env["workspace_high"]) + 1e-12
            ):
                raise ValueError(
                    f"SafetyConfig workspace {self.workspace_low}..{self.workspace_high} is not "
                    f"inside the env's ee_workspace {env['workspace_low']}.."
                    f"{env['workspace_high']}; a tighter box is allowed, None takes the env's"
                )
        return replace(self, **{k: v for k, v in env.items() if getattr(self, k) is None})

    @classmethod
    def from_env(cls, env: Any, **overrides: Any) -> SafetyConfig:
        """``SafetyConfig(**overrides)`` bound to ``env.unwrapped.limits``."""
        return cls(**overrides).bind(env_limits(env))
