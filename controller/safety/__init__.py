"""QP safety filter on the first planned action (OSQP, or cvxpy + OSQP): hard rows that always
hold, soft rows relaxed by slack under an exact L1 penalty, and a fallback chain that never
breaks the rate limit.

    minimise  ||u - u_plan||^2 + rho * sum(s)                   over u (2,), s (33,) >= 0
    hard      action_low <= u <= action_high                      (action box)
              |u - u_prev| <= rate_limit                          (rate limit, per component)
              ws_low <= p_xy + dt * max_speed * u <= ws_high      (fingertip in the workspace)
    soft      G u - E s <= h                                      (slip, force, contact)

The soft rows come from the predictor's taxel prediction for the first step, ``f(u) (16, 3)`` =
(normal, shear x, shear y) per taxel, linearised around the planned action,
``f(u) ~ f0 + J (u - u_plan)`` with ``J (16, 3, 2)`` from finite differences
(``linearise_taxels``) or autograd:

- slip (friction cone) ``||shear|| <= mu_limit * normal`` as an inscribed polygon of
  ``n_facets`` half-planes ``d_m . shear <= mu_limit cos(pi / n_facets) normal`` (OSQP solves
  QPs, not SOCPs; the inscribed polygon is conservative). ``slip_mode="loaded"`` (default):
  one cone per *loaded* taxel, normal above ``max(contact_threshold, slip_load_fraction *
  peak taxel normal)``; the lightly loaded fringe taxels (a few hundredths of a newton, their
  ratio dominated by noise in the prediction) get none. ``slip_mode="aggregate"``: one cone on
  the summed shear vector against the summed normal of the taxels above contact_threshold.
- force: ``normal <= max_normal`` on every taxel;
- contact: when the plan itself pushes (predicted total normal ``>= min_normal``), keep
  ``sum normal >= min_normal`` (a plan that deliberately breaks contact is not forced back).

Every soft row is scaled to a unit-norm gradient in u, so its slack is in action units (the
distance the action would have to move to satisfy it). One slack per taxel cone (its facets
share it), one per taxel force cap, one for contact: 16 + 16 + 1 = 33. The L1 penalty ``rho``
(``SafetyConfig.penalty``, 1e4) exceeds the slack multipliers of any feasible problem met here
(a multiplier of a unit-gradient row is at most 2 * distance / sin(angle between active rows),
the distance at most 2 sqrt 2), so the penalty is exact: when the soft rows can be met the
slack is zero and the solution is the hard-constrained projection (tested); when they cannot,
the smallest total violation is accepted instead of stopping.

Fallback chain (status "fallback", never raises into the control loop, always inside the rate
box): if the soft QP fails (solver status, or a residual violation of a hard row), the
hard-only projection of the plan (the intersection of the three boxes, a closed-form clip);
if that is empty (e.g. the fingertip already outside the workspace by more than one
rate-limited step), the brake: the action closest to zero inside the rate box (and the action
box).

Two interchangeable backends solve the same QP:

- ``backend="osqp"`` (default): one persistent OSQP workspace (P = diag(2, 2, 0, ...),
  A = [box; G | -E; 0 | I] with a fixed pattern); each step updates q, the u-columns of A and
  the bounds, and OSQP warm-starts from the previous solution.
- ``backend="cvxpy"``: the cvxpy DPP-parameterised problem (the readable formulation), solved
  by OSQP through cvxpy; cvxpy's per-call parameter stuffing costs a few ms, hence the direct
  backend; the tests check that both return the same action within 1e-5.

A planned action that already satisfies every row is returned unchanged (bit for bit, no
solve).
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import clarabel
import cvxpy as cp
import numpy as np
import osqp
import scipy.sparse as sp
import torch

from controller.limits import check_limits, env_limits

log = logging.getLogger(__name__)

N_TAXELS = 16
# Slack variables: one per taxel cone, one per taxel force cap, one for contact.
N_SLACK = 2 * N_TAXELS + 1
SOFT_GROUPS = ("slip", "force", "contact")
SLIP_MODES = ("loaded", "aggregate")
# A soft row whose gradient in u is below this (N per action unit) cannot be moved by the
# action; it is scaled as if its gradient were this large (its slack then says how far off it is).
_MIN_GRAD = 1e-3
# Counters of SafetyFilter.solve_stats().
COUNT_KEYS = (
    "calls", "passed", "solved", "relaxed", "fallback", "projection", "brake", "interventions",
)  # fmt: skip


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


@dataclass
class FilterResult:
    """action: (2,) float64 the action to execute. status: "passed" (plan feasible, unchanged),
    "solved" (projected by the soft QP; the soft rows may be relaxed, see slack), "fallback"
    (the QP failed: see ``fallback``). intervened: action differs from the plan. solve_ms: wall
    time of the QP solve (0 when passed). reason: which rows the plan violated, or why the
    fallback happened. violations: group -> amount the plan violated it by (hard groups in
    action units, soft groups in N). fallback: "" (none), "projection" (the plan clipped to the
    hard boxes) or "brake" (the action closest to zero in the rate box). slack: soft group
    ("slip", "force", "contact") -> summed slack of its rows at the action (action units, 0 =
    met; empty unless solved). soft_active: labels of the soft rows binding or relaxed at the
    action ("slip[i]" per taxel i, "slip[sum]" for the aggregate cone, "force[i]", "contact").
    soft_relaxed: the labels among them with nonzero slack (violated by the returned action)."""

    action: np.ndarray
    status: str
    intervened: bool
    solve_ms: float = 0.0
    reason: str = ""
    violations: dict[str, float] = field(default_factory=dict)
    fallback: str = ""
    slack: dict[str, float] = field(default_factory=dict)
    soft_active: list[str] = field(default_factory=list)
    soft_relaxed: list[str] = field(default_factory=list)


@dataclass
class SoftRows:
    """The linearised soft rows as G u <= h, each row scaled to a unit gradient in u.

    G: (R, 2), h: (R,), on: (R,) bool (rows in use; the rest are 0 <= 1), R = 16 n_facets +
    16 + 1: 16 blocks of n_facets cone facets (taxel i's block, or block 0 for the aggregate
    cone), 16 force caps, 1 contact row. ``SafetyFilter.slack_of_row`` maps rows to slacks."""

    G: np.ndarray
    h: np.ndarray
    on: np.ndarray


def observed_slip_ratio(
    taxels, mu_limit: float, contact_threshold: float, load_fraction: float = 0.25
) -> float:
    """The largest ``||shear|| / (mu_limit * normal)`` over the loaded taxels of one observed
    reading (the filter's "loaded" rule: normal above ``max(contact_threshold, load_fraction *
    peak normal)``); 0 without contact. 1 means a loaded taxel sits on the calibrated friction
    cone, where the object starts sliding along the pad.

    taxels: (4, 4, 3) or (16, 3) N, [normal, shear_x, shear_y] per taxel.
    """
    f = np.asarray(taxels, dtype=np.float64).reshape(N_TAXELS, 3)
    normal = f[:, 0]
    if not normal.max() > contact_threshold:
        return 0.0
    load = max(contact_threshold, load_fraction * float(normal.max()))
    on = normal > load
    shear = np.linalg.norm(f[on, 1:3], axis=1)
    return float((shear / (mu_limit * normal[on])).max())


def linearise_taxels(
    taxel_fn: Callable[[torch.Tensor], torch.Tensor], plan: torch.Tensor, eps: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """Central finite differences of the first predicted taxel frame w.r.t. the first action.

    taxel_fn: candidates (K, H, 2) -> tactile (K, H, 4, 4, 3) N (only step 0 is used).
    plan: (H, 2). Returns f0 (16, 3) and J (16, 3, 2) (N per action unit). One batch of 5
    candidates: the plan, then +-eps on each action component (the rest of the plan fixed).
    """
    plan = torch.as_tensor(plan, dtype=torch.float32)
    cand = plan.unsqueeze(0).repeat(5, 1, 1)
    for j in range(2):
        cand[1 + 2 * j, 0, j] += eps
        cand[2 + 2 * j, 0, j] -= eps
    tac = torch.as_tensor(taxel_fn(cand))[:, 0].reshape(5, N_TAXELS, 3).double().numpy()
    jac = np.stack([(tac[1 + 2 * j] - tac[2 + 2 * j]) / (2 * eps) for j in range(2)], axis=-1)
    return tac[0], jac


class SafetyFilter:
    """Build once, call `filter(...)` every control step.

    A config with env-derived fields left None (the default) must be bound to an env before
    the first ``filter`` call: ``bind(env.unwrapped.limits)`` (``MPCController.reset`` does it
    on every episode, which also starts the per-episode counters of :meth:`solve_stats`), or
    build the filter from ``SafetyConfig.from_env(env)``.
    """

    def __init__(self, config: SafetyConfig | None = None) -> None:
        self.requested = c = config or SafetyConfig()
        self.config = c
        m = c.n_facets
        angles = 2 * math.pi * np.arange(m) / m
        self._dirs = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # (M, 2)
        self._n_soft = n_soft = N_TAXELS * m + N_TAXELS + 1
        # Row -> slack: taxel i's facets -> i, cap i -> 16 + i, contact -> 32.
        self.slack_of_row = np.concatenate(
            [np.repeat(np.arange(N_TAXELS), m), N_TAXELS + np.arange(N_TAXELS), [N_SLACK - 1]]
        )
        self._row_labels = (
            [f"slip[{i}]" for i in range(N_TAXELS) for _ in range(m)]
            + [f"force[{i}]" for i in range(N_TAXELS)]
            + ["contact"]
        )
        self._slack_group = np.array(["slip"] * N_TAXELS + ["force"] * N_TAXELS + ["contact"])
        E = sp.csr_matrix(
            (np.ones(n_soft), (np.arange(n_soft), self.slack_of_row)), shape=(n_soft, N_SLACK)
        )
        self.solve_ms: list[float] = []
        self.n_fallback = 0
        self.counts: Counter[str] = Counter()
        self.episode_counts: Counter[str] = Counter()
        self._u_sol: np.ndarray | None = None
        self._rows_on = np.zeros(n_soft, dtype=bool)
        self._setup_osqp_hard()
        # The readable formulation (cvxpy backend).
        self.u = cp.Variable(2)
        self.s = cp.Variable(N_SLACK)
        self.p_plan = cp.Parameter(2)
        self.p_rate_lo = cp.Parameter(2)
        self.p_rate_hi = cp.Parameter(2)
        self.p_ws_lo = cp.Parameter(2)
        self.p_ws_hi = cp.Parameter(2)
        self.p_G = cp.Parameter((n_soft, 2))
        self.p_h = cp.Parameter(n_soft)
        cons = [
            self.u >= c.action_low,
            self.u <= c.action_high,
            self.u >= self.p_rate_lo,
            self.u <= self.p_rate_hi,
            self.u >= self.p_ws_lo,
            self.u <= self.p_ws_hi,
            self.p_G @ self.u - E @ self.s <= self.p_h,
            self.s >= 0,
        ]
        obj = cp.sum_squares(self.u - self.p_plan) + c.penalty * cp.sum(self.s)
        self.problem = cp.Problem(cp.Minimize(obj), cons)
        if not self.problem.is_dpp():
            raise RuntimeError("safety QP is not DPP; cvxpy would recompile it every step")
        if c.backend == "cvxpy":
            # Compile once (cvxpy caches the DPP canonicalisation) on a feasible dummy problem;
            # the env's limits only enter through parameter values, so it needs no binding.
            one = np.ones(2)
            self.p_plan.value = np.zeros(2)
            self.p_rate_lo.value, self.p_rate_hi.value = -one, one
            self.p_ws_lo.value, self.p_ws_hi.value = -one, one
            self.p_G.value = np.zeros((n_soft, 2))
            self.p_h.value = np.ones(n_soft)
            self._solve()
            self.solve_ms.clear()

    def _setup_osqp_hard(self) -> None:
        """Phase 1: the QP with every soft row hard (no slack), x = u (2,), rows [box; G],
        dense pattern."""
        n_rows = 2 + self._n_soft
        self._osqp_hard = osqp.OSQP()
        self._osqp_hard.setup(
            P=sp.csc_matrix(2.0 * np.eye(2)),
            q=np.zeros(2),
            A=sp.csc_matrix(
                (
                    np.ones(2 * n_rows),
                    np.tile(np.arange(n_rows), 2),
                    np.array([0, n_rows, 2 * n_rows]),
                ),
                shape=(n_rows, 2),
            ),
            l=np.full(n_rows, -np.inf),
            u=np.ones(n_rows),
            verbose=False,
            eps_abs=1e-9,
            eps_rel=1e-9,
            polishing=True,
            warm_starting=True,
            max_iter=4000,
        )

    def bind(self, limits: Any) -> SafetyFilter:
        """Take the env-derived limits from ``limits`` (``env.unwrapped.limits``); the requested
        config's explicit values are kept (and checked, see ``SafetyConfig.bind``). Rebinding
        to another env starts again from the requested config. Starts a new episode of the
        per-episode counters (``solve_stats()["episode"]``)."""
        self.config = self.requested.bind(limits)
        self.episode_counts = Counter()
        return self

    # ---- building blocks ---------------------------------------------------------------------
    def _check_bound(self) -> SafetyConfig:
        c = self.config
        if c.unbound:
            raise RuntimeError(
                f"SafetyFilter is not bound to an env: {', '.join(c.unbound)} are None (from "
                "the env); call filter.bind(env.unwrapped.limits) or build it from "
                "SafetyConfig.from_env(env) (MPCController.reset binds it)"
            )
        return c

    def _boxes(self, u_prev: np.ndarray, ee_xy: np.ndarray):
        c = self._check_bound()
        rate_lo, rate_hi = u_prev - c.rate_limit, u_prev + c.rate_limit
        step = c.dt * c.max_speed
        ws_lo = (np.asarray(c.workspace_low) - ee_xy) / step
        ws_hi = (np.asarray(c.workspace_high) - ee_xy) / step
        return rate_lo, rate_hi, ws_lo, ws_hi

    def hard_box(self, u_prev: np.ndarray, ee_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lo (2,), hi (2,)): the intersection of the action, rate and workspace boxes (every
        hard row is a box); empty where lo > hi."""
        c = self.config
        rate_lo, rate_hi, ws_lo, ws_hi = self._boxes(u_prev, ee_xy)
        lo = np.maximum.reduce([np.full(2, c.action_low), rate_lo, ws_lo])
        hi = np.minimum.reduce([np.full(2, c.action_high), rate_hi, ws_hi])
        return lo, hi

    def brake(self, u_prev: np.ndarray) -> np.ndarray:
        """(2,) the action closest to zero inside the rate box around u_prev (and the action
        box, where the two meet): the last resort, it never breaks the rate limit."""
        c = self.config
        if not np.all(np.isfinite(u_prev)):
            return np.zeros(2)  # no previous action known: nothing to be rate-limited against
        lo, hi = u_prev - c.rate_limit, u_prev + c.rate_limit
        lo_a, hi_a = np.maximum(lo, c.action_low), np.minimum(hi, c.action_high)
        if np.all(lo_a <= hi_a):
            lo, hi = lo_a, hi_a
        return np.clip(np.zeros(2), lo, hi)

    def soft_rows(
        self, u_plan: np.ndarray, f0: np.ndarray | None, jac: np.ndarray | None
    ) -> SoftRows:
        """The linearised soft rows (slip, force, contact) around u_plan, see :class:`SoftRows`.

        f0: (16, 3) or (4, 4, 3) predicted taxels at the plan; jac: (16, 3, 2) or (4, 4, 3, 2)
        (either None: no soft rows)."""
        c = self._check_bound()
        n_soft, m = self._n_soft, c.n_facets
        G, h, on = np.zeros((n_soft, 2)), np.ones(n_soft), np.zeros(n_soft, dtype=bool)
        if f0 is None or jac is None or not c.slip_constraints:
            return SoftRows(G, h, on)
        f0 = np.asarray(f0, dtype=np.float64).reshape(N_TAXELS, 3)
        jac = np.asarray(jac, dtype=np.float64).reshape(N_TAXELS, 3, 2)
        # Rows are written as a du <= b with du = u - u_plan, then scaled and shifted to u.
        a, b = np.zeros((n_soft, 2)), np.ones(n_soft)
        mu = c.mu_limit * math.cos(math.pi / c.n_facets)
        normal = f0[:, 0]
        contact = normal > c.contact_threshold
        if c.slip_mode == "loaded":
            load = max(c.contact_threshold, c.slip_load_fraction * float(normal.max()))
            for i in np.flatnonzero(normal > load):
                rows = slice(i * m, (i + 1) * m)
                # d . (s0 + Js du) <= mu (n0 + Jn du)
                a[rows] = self._dirs @ jac[i, 1:3] - mu * jac[i, 0][None]
                b[rows] = mu * f0[i, 0] - self._dirs @ f0[i, 1:3]
                on[rows] = True
        elif contact.any():  # one cone on the sums over the contacting taxels
            fs, js = f0[contact].sum(0), jac[contact].sum(0)
            a[:m] = self._dirs @ js[1:3] - mu * js[0][None]
            b[:m] = mu * fs[0] - self._dirs @ fs[1:3]
            on[:m] = True
        cap = slice(N_TAXELS * m, N_TAXELS * m + N_TAXELS)
        a[cap] = jac[:, 0]
        b[cap] = c.max_normal - normal
        on[cap] = True
        if c.min_normal > 0 and normal.sum() >= c.min_normal:
            # -(sum n0 + sum Jn du) <= -min_normal
            a[-1] = -jac[:, 0].sum(0)
            b[-1] = normal.sum() - c.min_normal
            on[-1] = True
        scale = 1.0 / np.maximum(np.linalg.norm(a[on], axis=1), _MIN_GRAD)
        G[on] = a[on] * scale[:, None]
        h[on] = (b[on] + a[on] @ u_plan) * scale
        return SoftRows(G, h, on)

    def row_labels(self, rows: SoftRows, mask: np.ndarray) -> list[str]:
        """Labels of the soft rows in ``mask`` (R,), one per taxel cone / cap, in row order."""
        agg = self.config.slip_mode == "aggregate"
        out: list[str] = []
        for r in np.flatnonzero(mask & rows.on):
            lab = "slip[sum]" if agg and r < N_TAXELS * self.config.n_facets else None
            lab = lab or self._row_labels[r]
            if lab not in out:
                out.append(lab)
        return out

    def slack_at(self, u: np.ndarray, rows: SoftRows) -> np.ndarray:
        """(33,) the smallest slack that makes u meet the soft rows: per slack, the largest
        violation of its rows (action units, values below feas_tol reported as 0)."""
        r = np.where(rows.on, rows.G @ u - rows.h, -np.inf)
        s = np.full(N_SLACK, -np.inf)
        np.maximum.at(s, self.slack_of_row, r)
        s = np.maximum(s, 0.0)
        s[s <= self.config.feas_tol] = 0.0
        return s

    def _solve(self) -> tuple[str, float]:
        """Solve with the configured backend; sets self._u_sol. Returns (status, ms)."""
        if self.config.backend == "osqp":
            return self._solve_osqp()
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                self.problem.solve(
                    solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10
                )
            status = self.problem.status
        except cp.error.SolverError as e:
            status = f"solver_error: {e}"
        ms = 1e3 * (time.perf_counter() - t0)
        self.solve_ms.append(ms)
        ok = status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and self.u.value is not None
        self._u_sol = np.asarray(self.u.value, dtype=np.float64) if ok else None
        return ("optimal" if ok else status), ms

    def _solve_osqp(self) -> tuple[str, float]:
        """Two phases on persistent OSQP workspaces. Phase 1: every soft row hard (the small
        QP, converges fast); its solution is the penalised problem's optimum (slack 0) when it
        exists and each slack's multipliers (the duals of the rows it relaxes) sum to less than
        the penalty: then u, s = 0 and those duals satisfy the penalised problem's KKT
        conditions. Otherwise phase 2 solves the penalised (slack) QP."""
        c = self.config
        t0 = time.perf_counter()
        lo = np.maximum.reduce([np.full(2, c.action_low), self.p_rate_lo.value, self.p_ws_lo.value])
        hi = np.minimum.reduce(
            [np.full(2, c.action_high), self.p_rate_hi.value, self.p_ws_hi.value]
        )
        if np.any(lo > hi):  # the boxes alone do not intersect
            self._u_sol = None
            ms = 1e3 * (time.perf_counter() - t0)
            self.solve_ms.append(ms)
            return "infeasible (action, rate and workspace boxes do not intersect)", ms
        G, h, n_soft = self.p_G.value, self.p_h.value, self._n_soft
        q = -2.0 * self.p_plan.value
        self._osqp_hard.update(
            q=q,
            Ax=np.vstack([np.eye(2), G]).flatten(order="F"),  # CSC data: column by column
            l=np.concatenate([lo, np.full(n_soft, -np.inf)]),
            u=np.concatenate([hi, h]),
        )
        res = self._osqp_hard.solve(raise_error=False)
        status = str(res.info.status).lower()
        if status == "solved" and np.all(np.isfinite(res.x)):
            mult = np.bincount(self.slack_of_row, np.maximum(res.y[2:], 0.0), N_SLACK)
            if mult.max() < c.penalty:
                self._u_sol = np.asarray(res.x, dtype=np.float64).copy()
                ms = 1e3 * (time.perf_counter() - t0)
                self.solve_ms.append(ms)
                return "optimal", ms
        # Phase 2 (the soft rows cannot all hold, or only at a cost above the penalty): the
        # penalised QP over u and the slacks of the rows in use, by Clarabel (interior point:
        # ADMM needs thousands of iterations on this LP-like problem and may not converge).
        self._u_sol, status = self._solve_penalised(lo, hi, G, h)
        ms = 1e3 * (time.perf_counter() - t0)
        self.solve_ms.append(ms)
        return status, ms

    def _solve_penalised(self, lo, hi, G, h) -> tuple[np.ndarray | None, str]:
        """min ||u - u_plan||^2 + rho sum s  s.t.  lo <= u <= hi, G u - E s <= h, s >= 0, over
        the soft rows in use (R' of them) and their slacks (S'); x = [u (2), s (S')]."""
        on = self._rows_on
        rows = np.flatnonzero(on)
        slacks, col = np.unique(self.slack_of_row[rows], return_inverse=True)
        k, r = slacks.size, rows.size
        # Inequalities A x <= b: -u <= -lo, u <= hi, G u - E s <= h, -s <= 0.
        top = sp.csc_matrix(np.vstack([-np.eye(2), np.eye(2)]))
        if k:
            soft_u = sp.csc_matrix(G[rows])
            soft_s = sp.csc_matrix((-np.ones(r), (np.arange(r), col)), shape=(r, k))
            A = sp.bmat(
                [[top, None], [soft_u, soft_s], [None, -sp.eye(k, format="csc")]], format="csc"
            )
        else:
            A = top
        b = np.concatenate([-lo, hi, h[rows], np.zeros(k)])
        P = sp.csc_matrix(sp.diags(np.r_[2.0, 2.0, np.zeros(k)]))
        q = np.concatenate([-2.0 * self.p_plan.value, np.full(k, self.config.penalty)])
        st = clarabel.DefaultSettings()
        st.verbose = False
        st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-10
        try:
            sol = clarabel.DefaultSolver(
                sp.triu(P, format="csc"), q, A, b, [clarabel.NonnegativeConeT(b.size)], st
            ).solve()
        except (ValueError, RuntimeError) as e:  # clarabel's errors on bad data
            return None, f"clarabel error: {e}"
        status = str(sol.status)
        x = np.asarray(sol.x, dtype=np.float64)
        if status in ("Solved", "AlmostSolved") and x.size >= 2 and np.all(np.isfinite(x[:2])):
            return x[:2].copy(), "optimal"
        return None, status.lower()

    def violations(self, u, u_prev, ee_xy, rows: SoftRows) -> dict[str, float]:
        """Amount by which action u violates each row group (only the violated ones): hard
        groups in action units, soft groups ("slip", "force", "contact") in the scaled rows'
        action units."""
        c = self.config
        rate_lo, rate_hi, ws_lo, ws_hi = self._boxes(u_prev, ee_xy)
        groups = {
            "action_bounds": max(np.max(c.action_low - u), np.max(u - c.action_high)),
            "rate_limit": max(np.max(rate_lo - u), np.max(u - rate_hi)),
            "workspace": max(np.max(ws_lo - u), np.max(u - ws_hi)),
        }
        s = self.slack_at(u, rows)
        for g in SOFT_GROUPS:
            groups[g] = float(s[self._slack_group == g].max())
        return {k: float(v) for k, v in groups.items() if v > self.config.feas_tol}

    # ---- the call ----------------------------------------------------------------------------
    def filter(
        self,
        u_plan,
        u_prev,
        ee_xy,
        taxels: np.ndarray | None = None,
        jacobian: np.ndarray | None = None,
    ) -> FilterResult:
        """u_plan (2,) planned first action; u_prev (2,) executed previous action; ee_xy (2,)
        current fingertip position (m, table frame); taxels (16, 3)/(4, 4, 3) predicted first-step
        taxels at the plan and jacobian (16, 3, 2) their derivative w.r.t. the first action
        (both None: no soft rows)."""
        u_plan = np.asarray(u_plan, dtype=np.float64).reshape(2)
        u_prev = np.asarray(u_prev, dtype=np.float64).reshape(2)
        ee_xy = np.asarray(ee_xy, dtype=np.float64).reshape(-1)[:2]
        self._check_bound()
        if not (np.all(np.isfinite(u_plan)) and np.all(np.isfinite(ee_xy))):
            return self._fallback(
                u_plan, u_prev, ee_xy, None, f"non-finite input (plan {u_plan}, ee {ee_xy})", 0.0
            )
        rows = self.soft_rows(u_plan, taxels, jacobian)
        if not (np.all(np.isfinite(rows.G)) and np.all(np.isfinite(rows.h))):
            rows = self.soft_rows(u_plan, None, None)  # a broken prediction: keep the boxes
        viol = self.violations(u_plan, u_prev, ee_xy, rows)
        if not viol:
            return self._count(FilterResult(u_plan, "passed", False))
        self._set(u_plan, u_prev, ee_xy, rows)
        status, ms = self._solve()
        if self._u_sol is not None:
            lo, hi = self.hard_box(u_prev, ee_xy)
            off = float(np.max(np.maximum(lo - self._u_sol, self._u_sol - hi)))
            if off <= 1e-4:
                # Solver round-off: the hard rows hold exactly after the clip.
                u = np.clip(self._u_sol, lo, hi)
                s = self.slack_at(u, rows)
                near = np.where(rows.on, rows.G @ u - rows.h, -np.inf) >= -1e-6
                slack = {g: float(s[self._slack_group == g].sum()) for g in SOFT_GROUPS}
                relaxed = np.zeros(self._n_soft, dtype=bool)
                relaxed[rows.on] = (s[self.slack_of_row] > 0)[rows.on]
                res = FilterResult(
                    u, "solved", True, ms, ", ".join(viol), viol,
                    slack=slack, soft_active=self.row_labels(rows, near),
                    soft_relaxed=self.row_labels(rows, relaxed),
                )  # fmt: skip
                return self._count(res)
            status = f"{status} but the solution is {off:.2g} outside the hard boxes"
        return self._fallback(u_plan, u_prev, ee_xy, viol, f"soft QP {status}", ms)

    def _set(self, u_plan, u_prev, ee_xy, rows: SoftRows) -> None:
        rate_lo, rate_hi, ws_lo, ws_hi = self._boxes(u_prev, ee_xy)
        self.p_plan.value = u_plan
        self.p_rate_lo.value, self.p_rate_hi.value = rate_lo, rate_hi
        self.p_ws_lo.value, self.p_ws_hi.value = ws_lo, ws_hi
        self.p_G.value, self.p_h.value = rows.G, rows.h
        self._rows_on = rows.on

    def _fallback(self, u_plan, u_prev, ee_xy, viol, why: str, ms: float) -> FilterResult:
        """The hard-only projection of the plan, else the brake (both inside the rate box)."""
        kind = "brake"
        if np.all(np.isfinite(u_plan)) and np.all(np.isfinite(ee_xy)):
            lo, hi = self.hard_box(u_prev, ee_xy)
            if np.all(lo <= hi):
                kind, u = "projection", np.clip(u_plan, lo, hi)
        if kind == "brake":
            u = self.brake(u_prev)
        reason = f"{why}; plan violated {viol}" if viol else why
        log.warning("safety filter: %s: %s (plan %s -> %s)", reason, kind, u_plan, u)
        intervened = not np.array_equal(u, u_plan)
        res = FilterResult(u, "fallback", intervened, ms, reason, viol or {}, fallback=kind)
        return self._count(res)

    def _count(self, res: FilterResult) -> FilterResult:
        keys = ["calls", res.status]
        if res.fallback:
            keys.append(res.fallback)
        if res.intervened:
            keys.append("interventions")
        if res.soft_relaxed:
            keys.append("relaxed")
        for counts in (self.counts, self.episode_counts):
            counts.update(keys)
        if res.status == "fallback":
            self.n_fallback += 1
        return res

    def solve_stats(self) -> dict[str, Any]:
        """Median / p95 / count ``n`` of the QP solve times so far (ms), the cumulative counts
        of ``COUNT_KEYS`` (calls, passed, solved, relaxed = solved with nonzero slack,
        fallback, projection, brake, interventions) and ``episode``: the same counts since the
        last :meth:`bind` (one episode under ``MPCController``)."""
        counts = {k: int(self.counts[k]) for k in COUNT_KEYS}
        counts["episode"] = {k: int(self.episode_counts[k]) for k in COUNT_KEYS}
        if not self.solve_ms:
            return {"median_ms": float("nan"), "p95_ms": float("nan"), "n": 0} | counts
        a = np.asarray(self.solve_ms)
        return {
            "median_ms": float(np.median(a)),
            "p95_ms": float(np.percentile(a, 95)),
            "n": len(a),
        } | counts


def push_contact_model(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A plausible linearised taxel model of a push along +x: 2 columns of 4 taxels in contact,
    normal force grows with u_x, shear grows with u_y. Returns f0 (16, 3), J (16, 3, 2)."""
    f0 = np.zeros((N_TAXELS, 3))
    jac = np.zeros((N_TAXELS, 3, 2))
    on = rng.choice(N_TAXELS, 8, replace=False)
    f0[on, 0] = rng.uniform(0.3, 1.5, 8)
    f0[on, 1:] = rng.normal(0.0, 0.25, (8, 2)) * f0[on, :1]
    jac[on, 0, 0] = rng.uniform(0.5, 1.5, 8)
    jac[on, 1, 1] = rng.uniform(0.2, 0.8, 8)
    jac[on, 2, 0] = rng.normal(0.0, 0.2, 8)
    return f0, jac


def benchmark(
    limits: Any, n: int = 300, seed: int = 0, backend: str = "osqp", verbose: bool = True
) -> dict[str, float]:
    """Time real QP solves: random plans that break the rate limit, with a push-like linearised
    taxel model (8 contacting taxels, some over the ratio limit), under the env limits
    ``limits`` (an ``EnvLimits``). Prints the median."""
    rng = np.random.default_rng(seed)
    f = SafetyFilter(SafetyConfig(rate_limit=0.3, backend=backend)).bind(limits)
    for _ in range(n):
        f0, jac = push_contact_model(rng)
        u_prev = rng.uniform(-0.6, 0.6, 2)
        f.filter(u_prev + rng.uniform(-0.8, 0.8, 2), u_prev, rng.uniform(-0.1, 0.1, 2), f0, jac)
    st = f.solve_stats()
    stats = {k: st[k] for k in ("median_ms", "p95_ms", "n", "relaxed")}
    stats["fallbacks"] = st["fallback"]
    if verbose:
        print(
            f"QP safety filter ({backend}): {stats['n']} solves, median {stats['median_ms']:.2f} "
            f"ms, p95 {stats['p95_ms']:.2f} ms, relaxed (soft rows infeasible) "
            f"{stats['relaxed']}, fallbacks {stats['fallbacks']}"
        )
    return stats
