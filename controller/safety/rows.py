"""The filter's soft rows: the predicted taxels linearised in the first action.

``linearise_taxels`` gives the first step's taxels ``f0 (16, 3)`` and their Jacobian
``J (16, 3, 2)`` by central finite differences (world models give ``J`` by forward-mode AD
instead); ``SoftRowLayout.build`` turns them into the scaled rows ``G u <= h`` of the slip
cones, force caps and contact row (``SoftRows``; the formulation is in ``controller.safety``'s
module doc) and maps rows to their slacks and labels. ``observed_slip_ratio`` applies the
"loaded" cone rule to an observed reading (the slip guard's), ``push_contact_model`` makes
push-like linearised models for tests and timing.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from controller.safety.config import SafetyConfig

N_TAXELS = 16
# Slack variables: one per taxel cone, one per taxel force cap, one for contact.
N_SLACK = 2 * N_TAXELS + 1
SOFT_GROUPS = ("slip", "force", "contact")
# A soft row whose gradient in u is below this (N per action unit) cannot be moved by the
# action; it is scaled as if its gradient were this large (its slack then says how far off it is).
_MIN_GRAD = 1e-3


@dataclass
class SoftRows:
    """The linearised soft rows as G u <= h, each row scaled to a unit gradient in u.

    G: (R, 2), h: (R,), on: (R,) bool (rows in use; the rest are 0 <= 1), R = 16 n_facets +
    16 + 1: 16 blocks of n_facets cone facets (taxel i's block, or block 0 for the aggregate
    cone), 16 force caps, 1 contact row. ``SoftRowLayout.slack_of_row`` maps rows to slacks."""

    G: np.ndarray
    h: np.ndarray
    on: np.ndarray


class SoftRowLayout:
    """Where each soft row sits for ``n_facets`` cone facets: R = 16 n_facets + 16 + 1 rows
    (taxel i's facets, then the 16 force caps, then contact), ``slack_of_row`` (R,) their
    slacks (taxel i's facets -> i, cap i -> 16 + i, contact -> 32), their labels and groups."""

    def __init__(self, n_facets: int) -> None:
        m = self.n_facets = n_facets
        angles = 2 * math.pi * np.arange(m) / m
        self.dirs = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # (M, 2)
        self.n_soft = N_TAXELS * m + N_TAXELS + 1
        self.slack_of_row = np.concatenate(
            [np.repeat(np.arange(N_TAXELS), m), N_TAXELS + np.arange(N_TAXELS), [N_SLACK - 1]]
        )
        self.row_labels = (
            [f"slip[{i}]" for i in range(N_TAXELS) for _ in range(m)]
            + [f"force[{i}]" for i in range(N_TAXELS)]
            + ["contact"]
        )
        self.slack_group = np.array(["slip"] * N_TAXELS + ["force"] * N_TAXELS + ["contact"])

    def build(
        self, c: SafetyConfig, u_plan: np.ndarray, f0: np.ndarray | None, jac: np.ndarray | None
    ) -> SoftRows:
        """The linearised soft rows (slip, force, contact) around u_plan under the bound
        config ``c`` (its n_facets this layout's), see :class:`SoftRows`.

        f0: (16, 3) or (4, 4, 3) predicted taxels at the plan; jac: (16, 3, 2) or (4, 4, 3, 2)
        (either None: no soft rows)."""
        n_soft, m = self.n_soft, self.n_facets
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
                a[rows] = self.dirs @ jac[i, 1:3] - mu * jac[i, 0][None]
                b[rows] = mu * f0[i, 0] - self.dirs @ f0[i, 1:3]
                on[rows] = True
        elif contact.any():  # one cone on the sums over the contacting taxels
            fs, js = f0[contact].sum(0), jac[contact].sum(0)
            a[:m] = self.dirs @ js[1:3] - mu * js[0][None]
            b[:m] = mu * fs[0] - self.dirs @ fs[1:3]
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

    def labels(self, rows: SoftRows, mask: np.ndarray, aggregate: bool) -> list[str]:
        """Labels of the soft rows in ``mask`` (R,), one per taxel cone / cap, in row order;
        ``aggregate``: the one cone on the sums is "slip[sum]"."""
        out: list[str] = []
        for r in np.flatnonzero(mask & rows.on):
            lab = "slip[sum]" if aggregate and r < N_TAXELS * self.n_facets else None
            lab = lab or self.row_labels[r]
            if lab not in out:
                out.append(lab)
        return out

    def slack_at(self, u: np.ndarray, rows: SoftRows, feas_tol: float) -> np.ndarray:
        """(33,) the smallest slack that makes u meet the soft rows: per slack, the largest
        violation of its rows (action units, values below feas_tol reported as 0)."""
        r = np.where(rows.on, rows.G @ u - rows.h, -np.inf)
        s = np.full(N_SLACK, -np.inf)
        np.maximum.at(s, self.slack_of_row, r)
        s = np.maximum(s, 0.0)
        s[s <= feas_tol] = 0.0
        return s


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
