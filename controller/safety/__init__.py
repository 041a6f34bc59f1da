"""QP safety filter on the first planned action (OSQP + Clarabel, or cvxpy): hard rows that always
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

- ``backend="osqp"`` (default): a persistent, warm-started OSQP workspace with every soft row
  hard (each step updates q, the u-columns of A and the bounds); only when those rows cannot
  all hold, or only at a cost above the penalty, the penalised QP by Clarabel.
- ``backend="cvxpy"``: the cvxpy DPP-parameterised problem (the readable formulation), solved
  by Clarabel through cvxpy; cvxpy's per-call parameter stuffing costs a few ms, hence the
  direct backend; the tests check that both return the same action within 1e-5.

A planned action that already satisfies every row is returned unchanged (bit for bit, no
solve).

The package by idea: ``config`` (``SafetyConfig``, bound to the env's limits), ``rows`` (the
taxel linearisation and the soft rows built from it), ``qp`` (the QP and its two backends),
``filter`` (``SafetyFilter``: the call, the fallback chain, the counters).
"""

from controller.safety.config import ENV_FIELDS, SLIP_MODES, SafetyConfig
from controller.safety.filter import COUNT_KEYS, FilterResult, SafetyFilter, benchmark
from controller.safety.qp import SafetyQP
from controller.safety.rows import (
    N_SLACK,
    N_TAXELS,
    SOFT_GROUPS,
    SoftRowLayout,
    SoftRows,
    linearise_taxels,
    observed_slip_ratio,
    push_contact_model,
)

__all__ = [
    "COUNT_KEYS",
    "ENV_FIELDS",
    "N_SLACK",
    "N_TAXELS",
    "SLIP_MODES",
    "SOFT_GROUPS",
    "FilterResult",
    "SafetyConfig",
    "SafetyFilter",
    "SafetyQP",
    "SoftRowLayout",
    "SoftRows",
    "benchmark",
    "linearise_taxels",
    "observed_slip_ratio",
    "push_contact_model",
]
