"""QP safety filter on the first planned action (cvxpy + OSQP).

    minimise    ||u - u_plan||^2
    subject to  action_low <= u <= action_high                      (action bounds)
                |u - u_prev| <= rate_limit                          (rate limit, per component)
                ws_low <= p_xy + dt * max_speed * u <= ws_high      (fingertip stays in workspace)
                G u <= h                                            (slip constraints, linearised)

The slip constraints come from the predictor's taxel prediction for the first step,
``f(u) (16, 3)`` = (normal, shear x, shear y) per taxel, linearised around the planned action:
``f(u) ~ f0 + J (u - u_plan)`` with ``J (16, 3, 2)`` from finite differences
(``linearise_taxels``) or autograd. On every taxel predicted in contact
(``f0 normal > contact_threshold``):

- shear-to-normal ratio: ``||shear|| <= mu_limit * normal``, as an inscribed polygon of
  ``n_facets`` half-planes ``d_m . shear <= mu_limit cos(pi / n_facets) normal`` (OSQP solves
  QPs, not SOCPs; the inscribed polygon is conservative);
- normal-force cap on every taxel: ``normal <= max_normal``;
- keep contact while pushing: when the plan itself pushes (predicted total normal
  ``>= min_normal``), the filtered action keeps ``sum normal >= min_normal``. A plan that
  deliberately breaks contact (repositioning the finger) is not forced back into contact.

The problem is built once. Two interchangeable backends solve it:

- ``backend="osqp"`` (default): the same QP as one persistent OSQP workspace (P = 2 I, A = [I; G]
  with a fixed dense pattern); each step only updates q, the values of A and the bounds, and
  OSQP warm-starts from the previous solution. About 1 ms per solve here.
- ``backend="cvxpy"``: the cvxpy DPP-parameterised problem (the readable formulation), solved
  by OSQP through cvxpy with warm start. cvxpy's per-call parameter stuffing alone costs
  ~2.5 ms on this 2-core machine, which is over the 2 ms budget, hence the direct backend; the
  tests check that both return the same action.
A planned action that already satisfies every constraint is returned unchanged (bit for bit, no
solve). An infeasible or failed solve returns the safe action (zeros = stop) and logs a warning;
it never raises into the control loop.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import cvxpy as cp
import numpy as np
import osqp
import scipy.sparse as sp
import torch

from controller.limits import check_limits, env_limits

log = logging.getLogger(__name__)

N_TAXELS = 16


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
    approximation. slip_constraints: False disables the taxel constraints (e.g. for predictors
    without taxels). feas_tol: tolerance for "the planned action is feasible" and for checking a
    solution. backend: "osqp" (persistent OSQP workspace, fast) or "cvxpy" (DPP problem through
    cvxpy).

    From the env (``None`` = take the env's value when bound, see :meth:`bind`; ``ENV_FIELDS``
    names the ``EnvLimits`` field of each): workspace_low/high: (x, y) box in metres (table
    frame) the fingertip must stay in (``ee_workspace``); dt, max_speed: action u moves the
    fingertip by dt * max_speed * u (m) per step; mu_limit: allowed shear/normal ratio on
    contacting taxels (``taxel_mu_limit``, calibrated to the taxels); contact_threshold: a taxel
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
    feas_tol: float = 1e-6
    backend: str = "osqp"

    def __post_init__(self) -> None:
        if self.backend not in ("osqp", "cvxpy"):
            raise ValueError(f"backend must be 'osqp' or 'cvxpy', got {self.backend!r}")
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
    "solved" (projected by the QP), "fallback" (infeasible or failed: stop). intervened: action
    differs from the plan. solve_ms: wall time of the QP solve (0 when passed). reason: which
    constraints the plan violated, or why the fallback happened."""

    action: np.ndarray
    status: str
    intervened: bool
    solve_ms: float = 0.0
    reason: str = ""
    violations: dict[str, float] = field(default_factory=dict)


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
    on every episode), or build the filter from ``SafetyConfig.from_env(env)``.
    """

    def __init__(self, config: SafetyConfig | None = None) -> None:
        self.requested = c = config or SafetyConfig()
        self.config = c
        m = c.n_facets
        angles = 2 * math.pi * np.arange(m) / m
        self._dirs = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # (M, 2)
        self._n_slip_rows = N_TAXELS * m + N_TAXELS + 1
        self.u = cp.Variable(2)
        self.p_plan = cp.Parameter(2)
        self.p_rate_lo = cp.Parameter(2)
        self.p_rate_hi = cp.Parameter(2)
        self.p_ws_lo = cp.Parameter(2)
        self.p_ws_hi = cp.Parameter(2)
        self.p_G = cp.Parameter((self._n_slip_rows, 2))
        self.p_h = cp.Parameter(self._n_slip_rows)
        cons = [
            self.u >= c.action_low,
            self.u <= c.action_high,
            self.u >= self.p_rate_lo,
            self.u <= self.p_rate_hi,
            self.u >= self.p_ws_lo,
            self.u <= self.p_ws_hi,
            self.p_G @ self.u <= self.p_h,
        ]
        self.problem = cp.Problem(cp.Minimize(cp.sum_squares(self.u - self.p_plan)), cons)
        if not self.problem.is_dpp():
            raise RuntimeError("safety QP is not DPP; cvxpy would recompile it every step")
        # The same QP as a persistent OSQP workspace: rows [box (2); G (m)], dense pattern.
        n_rows = 2 + self._n_slip_rows
        self._osqp = osqp.OSQP()
        self._osqp.setup(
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
        self.solve_ms: list[float] = []
        self.n_fallback = 0
        self._u_sol: np.ndarray | None = None
        if c.backend == "cvxpy":
            # Compile once (cvxpy caches the DPP canonicalisation) on a feasible dummy problem;
            # the env's limits only enter through parameter values, so it needs no binding.
            one = np.ones(2)
            self.p_plan.value = np.zeros(2)
            self.p_rate_lo.value, self.p_rate_hi.value = -one, one
            self.p_ws_lo.value, self.p_ws_hi.value = -one, one
            self.p_G.value = np.zeros((self._n_slip_rows, 2))
            self.p_h.value = np.ones(self._n_slip_rows)
            self._solve()
            self.solve_ms.clear()

    def bind(self, limits: Any) -> SafetyFilter:
        """Take the env-derived limits from ``limits`` (``env.unwrapped.limits``); the requested
        config's explicit values are kept (and checked, see ``SafetyConfig.bind``). Rebinding
        to another env starts again from the requested config."""
        self.config = self.requested.bind(limits)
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

    def slip_rows(
        self, u_plan: np.ndarray, f0: np.ndarray | None, jac: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The linearised slip constraints as G u <= h with fixed row count (unused rows 0 <= 1).

        f0: (16, 3) or (4, 4, 3) predicted taxels at the plan; jac: (16, 3, 2) or (4, 4, 3, 2).
        """
        c = self._check_bound()
        G = np.zeros((self._n_slip_rows, 2))
        h = np.ones(self._n_slip_rows)
        if f0 is None or jac is None or not c.slip_constraints:
            return G, h
        f0 = np.asarray(f0, dtype=np.float64).reshape(N_TAXELS, 3)
        jac = np.asarray(jac, dtype=np.float64).reshape(N_TAXELS, 3, 2)
        # Rows are written as a du <= b with du = u - u_plan, then shifted to u.
        a_rows, b_rows = np.zeros((self._n_slip_rows, 2)), np.ones(self._n_slip_rows)
        active = np.zeros(self._n_slip_rows, dtype=bool)
        mu = c.mu_limit * math.cos(math.pi / c.n_facets)
        contact = f0[:, 0] > c.contact_threshold
        m = c.n_facets
        for i in np.flatnonzero(contact):
            rows = slice(i * m, (i + 1) * m)
            # d . (s0 + Js du) <= mu (n0 + Jn du)
            a_rows[rows] = self._dirs @ jac[i, 1:3] - mu * jac[i, 0][None]
            b_rows[rows] = mu * f0[i, 0] - self._dirs @ f0[i, 1:3]
            active[rows] = True
        cap = slice(N_TAXELS * m, N_TAXELS * m + N_TAXELS)
        a_rows[cap] = jac[:, 0]
        b_rows[cap] = c.max_normal - f0[:, 0]
        active[cap] = True
        if f0[:, 0].sum() >= c.min_normal and c.min_normal > 0:
            # -(sum n0 + sum Jn du) <= -min_normal
            a_rows[-1] = -jac[:, 0].sum(0)
            b_rows[-1] = f0[:, 0].sum() - c.min_normal
            active[-1] = True
        G[active] = a_rows[active]
        h[active] = b_rows[active] + a_rows[active] @ u_plan
        return G, h

    def _set(self, u_plan, u_prev, ee_xy, slip):
        rate_lo, rate_hi, ws_lo, ws_hi = self._boxes(u_prev, ee_xy)
        G, h = slip if slip is not None else self.slip_rows(u_plan, None, None)
        self.p_plan.value = u_plan
        self.p_rate_lo.value, self.p_rate_hi.value = rate_lo, rate_hi
        self.p_ws_lo.value, self.p_ws_hi.value = ws_lo, ws_hi
        self.p_G.value, self.p_h.value = G, h

    def _solve(self) -> tuple[str, float]:
        """Solve with the configured backend; sets self._u_sol. Returns (status, ms)."""
        if self.config.backend == "osqp":
            return self._solve_osqp()
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                # cvxpy passes OSQP's old "polish" name; the deprecation notice is not ours.
                warnings.simplefilter("ignore", DeprecationWarning)
                self.problem.solve(
                    solver=cp.OSQP,
                    warm_start=True,
                    eps_abs=1e-9,
                    eps_rel=1e-9,
                    polish=True,
                    max_iter=4000,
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
        a = np.vstack([np.eye(2), self.p_G.value])
        n = self._n_slip_rows
        self._osqp.update(
            q=-2.0 * self.p_plan.value,
            Ax=a.flatten(order="F"),  # CSC data: column by column
            l=np.concatenate([lo, np.full(n, -np.inf)]),
            u=np.concatenate([hi, self.p_h.value]),
        )
        res = self._osqp.solve(raise_error=False)
        ms = 1e3 * (time.perf_counter() - t0)
        self.solve_ms.append(ms)
        status = str(res.info.status).lower()
        ok = status in ("solved", "solved inaccurate") and np.all(np.isfinite(res.x))
        self._u_sol = np.asarray(res.x, dtype=np.float64).copy() if ok else None
        return ("optimal" if ok else status), ms

    def violations(self, u, u_prev, ee_xy, slip) -> dict[str, float]:
        """Amount by which action u violates each constraint group (only the violated ones)."""
        c = self.config
        rate_lo, rate_hi, ws_lo, ws_hi = self._boxes(u_prev, ee_xy)
        G, h = slip
        groups = {
            "action_bounds": max(np.max(c.action_low - u), np.max(u - c.action_high)),
            "rate_limit": max(np.max(rate_lo - u), np.max(u - rate_hi)),
            "workspace": max(np.max(ws_lo - u), np.max(u - ws_hi)),
            "slip": float(np.max(G @ u - h)),
        }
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
        (both None: no slip constraints)."""
        u_plan = np.asarray(u_plan, dtype=np.float64).reshape(2)
        u_prev = np.asarray(u_prev, dtype=np.float64).reshape(2)
        ee_xy = np.asarray(ee_xy, dtype=np.float64).reshape(-1)[:2]
        safe = np.zeros(2)
        if not (np.all(np.isfinite(u_plan)) and np.all(np.isfinite(ee_xy))):
            self.n_fallback += 1
            log.warning("safety filter: non-finite input (plan %s, ee %s): stop", u_plan, ee_xy)
            return FilterResult(safe, "fallback", True, reason="non-finite input")
        slip = self.slip_rows(u_plan, taxels, jacobian)
        if not (np.all(np.isfinite(slip[0])) and np.all(np.isfinite(slip[1]))):
            slip = self.slip_rows(u_plan, None, None)  # a broken prediction: keep the boxes
        viol = self.violations(u_plan, u_prev, ee_xy, slip)
        if not viol:
            return FilterResult(u_plan, "passed", False)
        self._set(u_plan, u_prev, ee_xy, slip)
        status, ms = self._solve()
        if self._u_sol is not None:
            u = np.clip(self._u_sol, self.config.action_low, self.config.action_high)
            left = self.violations(u, u_prev, ee_xy, slip)
            if all(v < 1e-4 for v in left.values()):
                return FilterResult(u, "solved", True, ms, ", ".join(viol), viol)
            status = f"{status} but residual violation {left}"
        self.n_fallback += 1
        log.warning("safety filter: %s (plan %s violated %s): stop", status, u_plan, viol)
        return FilterResult(safe, "fallback", True, ms, f"{status}; plan violated {viol}", viol)

    def solve_stats(self) -> dict[str, float]:
        """Median / p95 / count of the QP solve times so far (ms)."""
        if not self.solve_ms:
            return {"median_ms": float("nan"), "p95_ms": float("nan"), "n": 0}
        a = np.asarray(self.solve_ms)
        return {
            "median_ms": float(np.median(a)),
            "p95_ms": float(np.percentile(a, 95)),
            "n": len(a),
        }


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
    stats = f.solve_stats() | {"fallbacks": f.n_fallback}
    if verbose:
        print(
            f"QP safety filter ({backend}): {stats['n']} solves, median {stats['median_ms']:.2f} "
            f"ms, p95 {stats['p95_ms']:.2f} ms, fallbacks (infeasible) {stats['fallbacks']}"
        )
    return stats
