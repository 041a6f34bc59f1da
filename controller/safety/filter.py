"""``SafetyFilter``: the QP safety filter on the first planned action (see ``controller.safety``
for the formulation), its results (``FilterResult``), fallbacks, counters and timing benchmark.

The soft rows come from ``controller.safety.rows``, the QP and its backends from
``controller.safety.qp``, the limits from ``controller.safety.config``.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controller.safety.config import SafetyConfig
from controller.safety.qp import SafetyQP
from controller.safety.rows import (
    SOFT_GROUPS,
    SoftRowLayout,
    SoftRows,
    push_contact_model,
)

log = logging.getLogger(__name__)

# Counters of SafetyFilter.solve_stats().
COUNT_KEYS = (
    "calls", "passed", "solved", "relaxed", "fallback", "projection", "brake", "interventions",
)  # fmt: skip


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
        self.layout = SoftRowLayout(c.n_facets)
        # Row -> slack: taxel i's facets -> i, cap i -> 16 + i, contact -> 32.
        self.slack_of_row = self.layout.slack_of_row
        self._n_soft = self.layout.n_soft
        self.solve_ms: list[float] = []
        self.n_fallback = 0
        self.counts: Counter[str] = Counter()
        self.episode_counts: Counter[str] = Counter()
        self._u_sol: np.ndarray | None = None
        self.qp = SafetyQP(c, self.layout)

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
        return self.layout.build(self._check_bound(), u_plan, f0, jac)

    def row_labels(self, rows: SoftRows, mask: np.ndarray) -> list[str]:
        """Labels of the soft rows in ``mask`` (R,), one per taxel cone / cap, in row order."""
        return self.layout.labels(rows, mask, self.config.slip_mode == "aggregate")

    def slack_at(self, u: np.ndarray, rows: SoftRows) -> np.ndarray:
        """(33,) the smallest slack that makes u meet the soft rows: per slack, the largest
        violation of its rows (action units, values below feas_tol reported as 0)."""
        return self.layout.slack_at(u, rows, self.config.feas_tol)

    def _solve(self) -> tuple[str, float]:
        """Solve the QP last ``_set``; sets self._u_sol. Returns (status, ms)."""
        t0 = time.perf_counter()
        self._u_sol, status = self.qp.solve()
        ms = 1e3 * (time.perf_counter() - t0)
        self.solve_ms.append(ms)
        return status, ms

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
            groups[g] = float(s[self.layout.slack_group == g].max())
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
                slack = {g: float(s[self.layout.slack_group == g].sum()) for g in SOFT_GROUPS}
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
        self.qp.set(u_plan, rate_lo, rate_hi, ws_lo, ws_hi, rows)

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
