"""The safety filter's QP, built once and re-solved every step by one of two backends.

    minimise  ||u - u_plan||^2 + rho * sum(s)  s.t.  lo <= u <= hi (the hard boxes' meet),
              G u - E s <= h (the soft rows), s >= 0

``backend="osqp"``: two phases on persistent workspaces (phase 1 every soft row hard on one
OSQP workspace, warm-started; phase 2, only when the rows cannot all hold or only at a cost
above the penalty, the penalised QP by Clarabel). ``backend="cvxpy"``: the same problem as a
DPP-parameterised cvxpy problem solved by Clarabel through cvxpy (the readable formulation;
cvxpy's per-call parameter stuffing costs a few ms). The tests check both return the same action.
"""

from __future__ import annotations

import warnings

import clarabel
import cvxpy as cp
import numpy as np
import osqp
import scipy.sparse as sp

from controller.safety.config import SafetyConfig
from controller.safety.rows import N_SLACK, SoftRowLayout, SoftRows


class SafetyQP:
    """The QP of one filter: ``set(...)`` the step's data, then ``solve()``.

    config: the filter's requested config (action box, penalty and backend: none of them
    comes from the env); layout: its soft rows' ``SoftRowLayout``."""

    def __init__(self, config: SafetyConfig, layout: SoftRowLayout) -> None:
        c = self.config = config
        self.layout = layout
        n_soft = layout.n_soft
        self._rows_on = np.zeros(n_soft, dtype=bool)
        self._setup_osqp_hard()
        E = sp.csr_matrix(
            (np.ones(n_soft), (np.arange(n_soft), layout.slack_of_row)), shape=(n_soft, N_SLACK)
        )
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
            self.solve()

    def _setup_osqp_hard(self) -> None:
        """Phase 1: the QP with every soft row hard (no slack), x = u (2,), rows [box; G],
        dense pattern."""
        n_rows = 2 + self.layout.n_soft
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

    def set(self, u_plan, rate_lo, rate_hi, ws_lo, ws_hi, rows: SoftRows) -> None:
        """This step's problem: the plan (2,), the rate and workspace boxes (2,) each (in
        action units) and the soft rows."""
        self.p_plan.value = u_plan
        self.p_rate_lo.value, self.p_rate_hi.value = rate_lo, rate_hi
        self.p_ws_lo.value, self.p_ws_hi.value = ws_lo, ws_hi
        self.p_G.value, self.p_h.value = rows.G, rows.h
        self._rows_on = rows.on

    def solve(self) -> tuple[np.ndarray | None, str]:
        """(u (2,) or None, status): "optimal" with the solution, else why there is none."""
        if self.config.backend == "osqp":
            return self._solve_osqp()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                self.problem.solve(
                    solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10
                )
            status = self.problem.status
        except cp.error.SolverError as e:
            status = f"solver_error: {e}"
        ok = status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and self.u.value is not None
        u = np.asarray(self.u.value, dtype=np.float64) if ok else None
        return u, ("optimal" if ok else status)

    def _solve_osqp(self) -> tuple[np.ndarray | None, str]:
        """Two phases on persistent OSQP workspaces. Phase 1: every soft row hard (the small
        QP, converges fast); its solution is the penalised problem's optimum (slack 0) when it
        exists and each slack's multipliers (the duals of the rows it relaxes) sum to less than
        the penalty: then u, s = 0 and those duals satisfy the penalised problem's KKT
        conditions. Otherwise phase 2 solves the penalised (slack) QP."""
        c = self.config
        lo = np.maximum.reduce([np.full(2, c.action_low), self.p_rate_lo.value, self.p_ws_lo.value])
        hi = np.minimum.reduce(
            [np.full(2, c.action_high), self.p_rate_hi.value, self.p_ws_hi.value]
        )
        if np.any(lo > hi):  # the boxes alone do not intersect
            return None, "infeasible (action, rate and workspace boxes do not intersect)"
        G, h, n_soft = self.p_G.value, self.p_h.value, self.layout.n_soft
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
            mult = np.bincount(self.layout.slack_of_row, np.maximum(res.y[2:], 0.0), N_SLACK)
            if mult.max() < c.penalty:
                return np.asarray(res.x, dtype=np.float64).copy(), "optimal"
        # Phase 2 (the soft rows cannot all hold, or only at a cost above the penalty): the
        # penalised QP over u and the slacks of the rows in use, by Clarabel (interior point:
        # ADMM needs thousands of iterations on this LP-like problem and may not converge).
        return self._solve_penalised(lo, hi, G, h)

    def _solve_penalised(self, lo, hi, G, h) -> tuple[np.ndarray | None, str]:
        """min ||u - u_plan||^2 + rho sum s  s.t.  lo <= u <= hi, G u - E s <= h, s >= 0, over
        the soft rows in use (R' of them) and their slacks (S'); x = [u (2), s (S')]."""
        rows = np.flatnonzero(self._rows_on)
        slacks, col = np.unique(self.layout.slack_of_row[rows], return_inverse=True)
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
