"""QP safety filter: passes feasible plans, projects onto the hard rows with soft rows relaxed
by an exact penalty, falls back inside the rate box; the planner learns the executed action."""

import logging

import cvxpy as cp
import numpy as np
import pytest
import torch

from controller.planner_configs import CEMConfig, MPPIConfig
from controller.planners import make_planner
from controller.safety import (
    COUNT_KEYS,
    SafetyConfig,
    SafetyFilter,
    benchmark,
    linearise_taxels,
    push_contact_model,
)
from core.limits import DEFAULT_LIMITS, EnvLimits

# A tighter workspace than the env's (a deliberate margin) and a more conservative slip limit
# (a deliberate override of the env's taxel_mu_limit); the rest comes from the env's limits.
CFG = dict(rate_limit=0.3, workspace_low=(-0.15, -0.2), workspace_high=(0.2, 0.2), mu_limit=0.5)
CFG_FACETS = 8


def _contact(normal=1.0, shear_x=0.0):
    """Predicted taxels at the plan: 4 taxels pressed with this normal and shear x (N); normal
    grows with u_x (1 N per action unit), shear x grows with u_y."""
    f0 = np.zeros((16, 3))
    jac = np.zeros((16, 3, 2))
    f0[:4, 0] = normal
    f0[:4, 1] = shear_x
    jac[:4, 0, 0] = 1.0
    jac[:4, 1, 1] = 1.0
    return f0, jac


@pytest.fixture(scope="module", params=["osqp", "cvxpy"])
def filt(request):
    return SafetyFilter(SafetyConfig(**CFG, backend=request.param)).bind(DEFAULT_LIMITS)


def _feasible(c: SafetyConfig, u, u_plan, u_prev, ee, f0, jac, tol=1e-5, mu=None):
    """Every constraint, checked independently of the filter, for actions u (N, 2)."""
    u = np.atleast_2d(u)
    ok = np.all((u >= c.action_low - tol) & (u <= c.action_high + tol), axis=1)
    ok &= np.all(np.abs(u - u_prev) <= c.rate_limit + tol, axis=1)
    nxt = ee + c.dt * c.max_speed * u
    ok &= np.all((nxt >= np.array(c.workspace_low) - 1e-7), axis=1)
    ok &= np.all((nxt <= np.array(c.workspace_high) + 1e-7), axis=1)
    if f0 is not None:
        # The linearised taxel model at u: exact friction cone (not the polygon), cap, contact.
        pred = f0[None] + np.einsum("tij,nj->nti", jac, u - u_plan)
        on = f0[:, 0] > c.contact_threshold
        shear = np.linalg.norm(pred[:, on, 1:], axis=2)
        mu = c.mu_limit if mu is None else mu
        ok &= np.all(shear <= mu * pred[:, on, 0] + tol, axis=1)
        ok &= np.all(pred[:, :, 0] <= c.max_normal + tol, axis=1)
        if f0[:, 0].sum() >= c.min_normal:
            ok &= pred[:, :, 0].sum(1) >= c.min_normal - tol
    return ok


def test_feasible_plan_passes_unchanged(filt):
    u_plan = np.array([0.123456789, -0.2])
    f0, jac = _contact(normal=1.0, shear_x=0.1)
    r = filt.filter(u_plan, np.array([0.1, -0.1]), np.zeros(2), f0, jac)
    assert r.status == "passed" and not r.intervened
    assert r.action is not None and np.array_equal(r.action, u_plan)


@pytest.mark.parametrize(
    "case",
    ["rate", "workspace", "slip", "cap", "mixed"],
)
def test_violations_are_projected(filt, case):
    ee = np.zeros(2)
    u_prev = np.zeros(2)
    f0 = jac = None
    u_plan = np.array([0.2, 0.1])
    if case == "rate":
        u_plan = np.array([0.9, -0.8])
    elif case == "workspace":
        ee = np.array([0.199, 0.0])  # 1 mm from the +x wall: at most u_x = 0.2
        u_plan = np.array([0.25, 0.1])
    elif case == "slip":
        f0, jac = _contact(normal=1.0, shear_x=0.6)  # ratio 0.6 > 0.5 cos(pi/8) = 0.46
        u_plan = np.array([0.0, 0.25])
    elif case == "cap":
        f0, jac = _contact(normal=8.15)  # over the 8 N cap
        u_plan = np.array([0.25, 0.0])
    else:
        ee = np.array([-0.1495, 0.1])
        u_prev = np.array([-0.2, 0.3])
        f0, jac = _contact(normal=0.5, shear_x=0.3)  # ratio 0.6
        u_plan = np.array([-0.5, 0.5])
    c = filt.config
    assert not _feasible(c, u_plan, u_plan, u_prev, ee, f0, jac)[0]
    r = filt.filter(u_plan, u_prev, ee, f0, jac)
    assert r.status == "solved", r.reason
    assert r.intervened and not np.allclose(r.action, u_plan)
    assert _feasible(c, r.action, u_plan, u_prev, ee, f0, jac)[0]
    # The closest feasible action: brute force on a 0.005 grid of the action box. The filter's
    # friction polygon lies between the cones of mu cos(pi / M) and mu, so its distance lies
    # between the brute-force distances under those two cones.
    g = np.linspace(-1, 1, 401)
    grid = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)

    def best(mu):
        ok = _feasible(c, grid, u_plan, u_prev, ee, f0, jac, mu=mu)
        return np.linalg.norm(grid[ok] - u_plan, axis=1).min()

    d = np.linalg.norm(r.action - u_plan)
    inner = c.mu_limit * np.cos(np.pi / c.n_facets)
    assert best(c.mu_limit) - 0.004 <= d <= best(inner) + 0.004


def test_rate_projection_is_the_box_projection(filt):
    r = filt.filter(np.array([0.9, -0.8]), np.zeros(2), np.zeros(2))
    np.testing.assert_allclose(r.action, [0.3, -0.3], atol=1e-6)


def test_keep_contact_while_pushing(filt):
    # The plan pushes with 0.8 N total on 4 taxels; the rate limit forces u_x <= -0.2.
    f0, jac = _contact(normal=0.2)  # 0.8 N total at the plan
    u_prev = np.array([-0.5, 0.0])
    u_plan = np.array([0.0, 0.0])
    # 4 * (0.2 + du) >= 0.2 needs du >= -0.15 > -0.2: the contact row cannot hold, so it is
    # relaxed (not a stop): the action keeps as much contact as the rate limit allows.
    r = filt.filter(u_plan, u_prev, np.zeros(2), f0, jac)
    assert r.status == "solved" and r.fallback == ""
    np.testing.assert_allclose(r.action, [-0.2, 0.0], atol=1e-6)
    assert r.soft_relaxed == ["contact"] and "contact" in r.soft_active
    # Unit-gradient row: slack = how far u_x is from the row, (0.15 - 0.2) / |(-4, 0)| * 4.
    assert r.slack["contact"] == pytest.approx(0.05, abs=1e-6)
    assert r.slack["slip"] == 0 and r.slack["force"] == 0
    u_prev = np.array([-0.4, 0.0])  # now u_x = -0.1 is allowed: du = -0.1, sum = 0.4 N
    r = filt.filter(u_plan, u_prev, np.zeros(2), f0, jac)
    assert r.status == "solved" and r.soft_relaxed == []
    assert r.slack == {"slip": 0.0, "force": 0.0, "contact": 0.0}
    np.testing.assert_allclose(r.action, [-0.1, 0.0], atol=1e-5)


def test_infeasible_soft_rows_are_relaxed_not_stopped(filt):
    # Every allowed u over-presses: the cap row is relaxed by the least amount (u_x at the
    # bottom of the rate box), the rest of the action kept.
    f0, jac = _contact(normal=9.0)
    r = filt.filter(np.array([0.5, 0.1]), np.array([0.5, 0.0]), np.zeros(2), f0, jac)
    assert r.status == "solved" and not r.fallback
    np.testing.assert_allclose(r.action, [0.2, 0.1], atol=1e-6)
    assert r.soft_relaxed == ["force[0]", "force[1]", "force[2]", "force[3]"]
    # 9 + (0.2 - 0.5) - 8 = 0.7 N over the cap on each, gradient 1 N per unit.
    assert r.slack["force"] == pytest.approx(4 * 0.7, abs=1e-6)


def _rate_ok(c, u, u_prev):
    return bool(np.all(np.abs(u - u_prev) <= c.rate_limit + 1e-12))


def test_fallbacks_stay_inside_the_rate_box(filt, caplog, monkeypatch):
    c = filt.config
    n0 = filt.n_fallback
    u_prev = np.array([0.9, -0.7])
    # Non-finite plan: the brake, the action closest to zero inside the rate box.
    with caplog.at_level(logging.WARNING, logger="controller.safety"):
        r = filt.filter(np.array([np.nan, 0.0]), u_prev, np.zeros(2))
    assert (r.status, r.fallback) == ("fallback", "brake") and "non-finite" in r.reason
    np.testing.assert_allclose(r.action, [0.6, -0.4])
    assert _rate_ok(c, r.action, u_prev) and "safety filter" in caplog.text
    # The fingertip 2 cm outside the +x wall: the workspace needs u_x <= -4, the rate box
    # u_x >= 0.6: no hard-feasible action, so the brake (the env clips the target anyway).
    r = filt.filter(np.array([1.0, 0.0]), u_prev, np.array([0.22, 0.0]))
    assert (r.status, r.fallback) == ("fallback", "brake")
    np.testing.assert_allclose(r.action, [0.6, -0.4])
    # A failing solver: the hard-only projection of the plan (rate box clip here).
    monkeypatch.setattr(filt, "_solve", lambda: (setattr(filt, "_u_sol", None), ("boom", 0.0))[1])
    f0, jac = _contact(normal=1.0, shear_x=0.6)
    r = filt.filter(np.array([0.0, 0.25]), u_prev, np.zeros(2), f0, jac)
    assert (r.status, r.fallback) == ("fallback", "projection") and "soft QP boom" in r.reason
    np.testing.assert_allclose(r.action, [0.6, -0.4])
    assert filt.n_fallback == n0 + 3
    # Random fallbacks of both kinds: always inside the rate box.
    rng = np.random.default_rng(5)
    for _ in range(50):
        up = rng.uniform(-1, 1, 2)
        plan = rng.uniform(-1.5, 1.5, 2)
        ee = rng.uniform(-0.3, 0.3, 2)
        r = filt.filter(plan, up, ee, f0, jac)
        assert r.status == "fallback" and _rate_ok(c, r.action, up), (plan, up, ee, r)


def _hard_qp(c, u_plan, u_prev, ee, G, h):
    """The reference: every soft row hard (Clarabel through cvxpy), None if infeasible."""
    u = cp.Variable(2)
    step = c.dt * c.max_speed
    lo = np.maximum.reduce(
        [np.full(2, c.action_low), u_prev - c.rate_limit, (np.array(c.workspace_low) - ee) / step]
    )
    hi = np.minimum.reduce([np.full(2, c.action_high), u_prev + c.rate_limit,
                            (np.array(c.workspace_high) - ee) / step])  # fmt: skip
    p = cp.Problem(cp.Minimize(cp.sum_squares(u - u_plan)), [u >= lo, u <= hi, G @ u <= h])
    p.solve(solver=cp.CLARABEL)
    return None if p.status != cp.OPTIMAL else u.value


@pytest.mark.parametrize("mode", ["loaded", "aggregate"])
def test_penalty_is_exact_when_the_soft_rows_are_feasible(mode):
    f = SafetyFilter(SafetyConfig(**CFG, slip_mode=mode)).bind(DEFAULT_LIMITS)
    rng = np.random.default_rng(2)
    n_feasible = n_relaxed = 0
    for _ in range(60):
        f0, jac = push_contact_model(rng)
        u_prev = rng.uniform(-0.6, 0.6, 2)
        u_plan, ee = u_prev + rng.uniform(-0.8, 0.8, 2), rng.uniform(-0.1, 0.1, 2)
        r = f.filter(u_plan, u_prev, ee, f0, jac)
        if r.status == "passed":
            continue
        assert r.status == "solved", r.reason
        rows = f.soft_rows(u_plan, f0, jac)
        ref = _hard_qp(f.config, u_plan, u_prev, ee, rows.G[rows.on], rows.h[rows.on])
        if ref is None:
            n_relaxed += 1
            assert r.soft_relaxed and sum(r.slack.values()) > 0
        else:
            n_feasible += 1
            assert r.slack == {"slip": 0.0, "force": 0.0, "contact": 0.0}, r.slack
            assert r.soft_relaxed == []
            np.testing.assert_allclose(r.action, ref, atol=1e-5)
    assert n_feasible >= 15 and n_relaxed >= 1


def test_backends_agree():
    a = SafetyFilter(SafetyConfig(**CFG, backend="osqp")).bind(DEFAULT_LIMITS)
    b = SafetyFilter(SafetyConfig(**CFG, backend="cvxpy")).bind(DEFAULT_LIMITS)
    rng = np.random.default_rng(1)
    n_solved = n_relaxed = 0
    for _ in range(60):
        f0, jac = push_contact_model(rng)
        u_prev = rng.uniform(-0.6, 0.6, 2)
        args = (u_prev + rng.uniform(-0.8, 0.8, 2), u_prev, rng.uniform(-0.1, 0.1, 2), f0, jac)
        ra, rb = a.filter(*args), b.filter(*args)
        assert ra.status == rb.status and ra.soft_relaxed == rb.soft_relaxed
        np.testing.assert_allclose(ra.action, rb.action, atol=1e-5, rtol=0)
        n_solved += ra.status == "solved"
        n_relaxed += bool(ra.soft_relaxed)
    assert n_solved >= 15 and n_relaxed >= 3
    assert a.solve_stats()["fallback"] == 0


def test_slip_rows_only_on_loaded_taxels():
    f0, jac = _contact(normal=1.0)
    # A fringe taxel with 0.08 N (above the 0.05 N contact threshold) and a shear it cannot
    # hold (ratio 1.0 > 0.5): no cone on it at slip_load_fraction 0.25 (0.08 < 0.25 N).
    f0[9] = [0.08, 0.08, 0.0]
    jac[9, 0, 0] = 0.01
    f = SafetyFilter(SafetyConfig(**CFG)).bind(DEFAULT_LIMITS)
    rows = f.soft_rows(np.zeros(2), f0, jac)
    assert f.row_labels(rows, rows.on) == [f"slip[{i}]" for i in range(4)] + [
        f"force[{i}]" for i in range(16)
    ] + ["contact"]
    r = f.filter(np.array([0.1, 0.0]), np.zeros(2), np.zeros(2), f0, jac)
    assert r.status == "passed"
    # Every taxel above the contact threshold (the old behaviour): the fringe cone cannot be met
    # anywhere in reach and gets relaxed (it used to be infeasible: a stop).
    g = SafetyFilter(SafetyConfig(**CFG, slip_load_fraction=0.0)).bind(DEFAULT_LIMITS)
    rows = g.soft_rows(np.zeros(2), f0, jac)
    assert "slip[9]" in g.row_labels(rows, rows.on)
    r = g.filter(np.array([0.1, 0.0]), np.zeros(2), np.zeros(2), f0, jac)
    assert r.status == "solved" and r.soft_relaxed == ["slip[9]"] and r.slack["slip"] > 0
    # Aggregate: one cone on the sums (4.08 N normal, 0.08 N shear: met).
    h = SafetyFilter(SafetyConfig(**CFG, slip_mode="aggregate")).bind(DEFAULT_LIMITS)
    rows = h.soft_rows(np.zeros(2), f0, jac)
    assert h.row_labels(rows, rows.on)[0] == "slip[sum]" and rows.on[:CFG_FACETS].all()
    assert not rows.on[CFG_FACETS : 16 * CFG_FACETS].any()
    assert h.filter(np.array([0.1, 0.0]), np.zeros(2), np.zeros(2), f0, jac).status == "passed"


def test_counts_per_call_and_per_episode(filt):
    f = SafetyFilter(SafetyConfig(**CFG)).bind(DEFAULT_LIMITS)
    f.filter(np.array([0.1, 0.0]), np.zeros(2), np.zeros(2))  # passed
    f.filter(np.array([0.9, 0.0]), np.zeros(2), np.zeros(2))  # solved (rate)
    f0, jac = _contact(normal=9.0)
    f.filter(np.array([0.2, 0.0]), np.array([0.2, 0.0]), np.zeros(2), f0, jac)  # relaxed
    f.filter(np.array([np.nan, 0.0]), np.zeros(2), np.zeros(2))  # brake (u = 0 = plan? no)
    st = f.solve_stats()
    want = dict(calls=4, passed=1, solved=2, relaxed=1, fallback=1, projection=0, brake=1,
                interventions=3)  # fmt: skip
    assert {k: st[k] for k in COUNT_KEYS} == want and st["episode"] == want
    assert st["n"] == 2 and st["median_ms"] > 0
    f.bind(DEFAULT_LIMITS)  # a new episode
    assert st["calls"] == f.solve_stats()["calls"] == 4
    assert f.solve_stats()["episode"] == dict.fromkeys(COUNT_KEYS, 0)


def test_solve_benchmark_counts_repeat_under_a_seed(capsys):
    # Counts, not wall time: the 2 ms target is a figure benchmarks/qp_speed.py prints, since a
    # timed assertion fails on a slower CPU (1.5-1.9 ms median on a 2.0 GHz Xeon, 0.4 on an EPYC).
    stats = benchmark(DEFAULT_LIMITS, n=150, seed=0, backend="osqp", verbose=True)
    out = capsys.readouterr().out
    assert "127 solves" in out and "relaxed (soft rows infeasible) 22" in out
    assert (stats["n"], stats["relaxed"], stats["fallbacks"]) == (127, 22, 0)
    assert 0 < stats["median_ms"] <= stats["p95_ms"]
    again = benchmark(DEFAULT_LIMITS, n=150, seed=0, backend="osqp", verbose=False)
    assert (again["n"], again["relaxed"]) == (127, 22)
    other = benchmark(DEFAULT_LIMITS, n=150, seed=1, backend="osqp", verbose=False)
    assert (other["n"], other["relaxed"]) == (129, 16)  # the seed picks the problems


def test_linearise_taxels_matches_linear_model():
    A = torch.randn(48, 2, generator=torch.Generator().manual_seed(0))

    def taxel_fn(c):  # tactile of step 0 linear in the first action, plus a constant
        return (c[:, 0] @ A.T + 1.0).reshape(-1, 1, 4, 4, 3).repeat(1, c.shape[1], 1, 1, 1)

    plan = torch.tensor([[0.2, -0.1], [0.5, 0.5]])
    f0, jac = linearise_taxels(taxel_fn, plan)
    np.testing.assert_allclose(f0.reshape(-1), (plan[0] @ A.T + 1).numpy(), atol=1e-5)
    np.testing.assert_allclose(jac.reshape(48, 2), A.numpy(), atol=1e-3)


def test_config_validation():
    with pytest.raises(ValueError, match="backend must be 'osqp' or 'cvxpy', got 'ecos'"):
        SafetyConfig(backend="ecos")
    with pytest.raises(ValueError, match="workspace_low must be < workspace_high"):
        SafetyConfig(workspace_low=(0.1, 0.0), workspace_high=(0.0, 0.1))
    with pytest.raises(ValueError, match="rate_limit must be > 0, got -1"):
        SafetyConfig(rate_limit=-1)
    with pytest.raises(ValueError, match=r"workspace_low and workspace_high must both be given"):
        SafetyConfig(workspace_low=(0.0, 0.0))
    with pytest.raises(ValueError, match="slip_mode must be 'loaded' or 'aggregate', got 'all'"):
        SafetyConfig(slip_mode="all")
    with pytest.raises(ValueError, match=r"slip_load_fraction must be in \[0, 1\), got 1.5"):
        SafetyConfig(slip_load_fraction=1.5)
    with pytest.raises(ValueError, match="penalty must be a finite float > 0, got -1"):
        SafetyConfig(penalty=-1)


class _Env:
    """The attribute the controller reads, nothing else (a stand-in for any env or robot)."""

    def __init__(self, limits):
        self.unwrapped = self
        self.limits = limits


def test_env_fields_come_from_the_env_limits():
    lim = EnvLimits(max_speed=0.08, ee_workspace=((-0.1, 0.3), (-0.2, 0.2)), taxel_mu_limit=1.2)
    c = SafetyConfig.from_env(_Env(lim), rate_limit=0.5)
    assert (c.dt, c.max_speed, c.mu_limit) == (lim.dt, 0.08, 1.2)
    assert c.workspace_low == (-0.1, -0.2) and c.workspace_high == (0.3, 0.2)
    assert (c.contact_threshold, c.min_normal, c.max_normal) == (
        lim.taxel_contact_threshold,
        lim.taxel_min_normal,
        lim.taxel_max_normal,
    )
    assert c.rate_limit == 0.5 and c.unbound == []
    # The filter's workspace rows use the env's speed: 1 cm from the +x wall at 0.08 m/s * 0.1 s
    # allows u_x <= 0.01 / 0.008 = 1.25, so u_x = 1 passes; 2 mm allows 0.25.
    f = SafetyFilter(SafetyConfig()).bind(lim)
    assert f.filter(np.array([1.0, 0.0]), np.array([1.0, 0.0]), np.array([0.29, 0.0])).status == (
        "passed"
    )
    r = f.filter(np.array([1.0, 0.0]), np.array([1.0, 0.0]), np.array([0.298, 0.0]))
    np.testing.assert_allclose(r.action, [0.25, 0.0], atol=1e-5)


def test_rebinding_starts_from_the_requested_config():
    f = SafetyFilter(SafetyConfig(mu_limit=0.7))
    f.bind(EnvLimits(max_speed=0.08))
    assert f.config.max_speed == 0.08 and f.config.mu_limit == 0.7
    f.bind(DEFAULT_LIMITS)
    assert f.config.max_speed == DEFAULT_LIMITS.max_speed and f.config.mu_limit == 0.7


def test_real_env_limits_bind(tmp_path):
    gym = pytest.importorskip("gymnasium")
    import envs  # noqa: F401 - registers TactilePush-v0

    env = gym.make("TactilePush-v0", max_speed=0.04)
    try:
        c = SafetyConfig.from_env(env)
        assert c.max_speed == 0.04 and c.dt == env.unwrapped.limits.dt
        (x0, x1), (y0, y1) = env.unwrapped.limits.ee_workspace
        assert c.workspace_low == (x0, y0) and c.workspace_high == (x1, y1)
    finally:
        env.close()


@pytest.mark.parametrize("backend", ["osqp", "cvxpy"])
def test_unbound_filter_is_refused(backend):
    f = SafetyFilter(SafetyConfig(backend=backend))
    msg = (
        "SafetyFilter is not bound to an env: dt, max_speed, workspace_low, workspace_high, "
        "mu_limit, contact_threshold, min_normal, max_normal are None"
    )
    with pytest.raises(RuntimeError, match=msg):
        f.filter(np.zeros(2), np.zeros(2), np.zeros(2))
    f0, jac = _contact()
    with pytest.raises(RuntimeError, match="SafetyFilter is not bound to an env"):
        f.soft_rows(np.zeros(2), f0, jac)
    # Fully explicit configs need no env.
    explicit = dict(
        workspace_low=(-0.1, -0.1), workspace_high=(0.1, 0.1), dt=0.1, max_speed=0.05,
        mu_limit=1.0, contact_threshold=0.05, min_normal=0.2, max_normal=8.0,
    )  # fmt: skip
    r = SafetyFilter(SafetyConfig(**explicit, backend=backend)).filter(
        np.array([0.5, 0.0]), np.zeros(2), np.zeros(2)
    )
    assert r.status == "passed"


def test_explicit_values_that_contradict_the_env_are_refused():
    with pytest.raises(
        ValueError, match=r"SafetyConfig.max_speed=0.1 contradicts the env's max_speed=0.05"
    ):
        SafetyConfig(max_speed=0.1).bind(DEFAULT_LIMITS)
    with pytest.raises(ValueError, match=r"SafetyConfig.dt=0.05 contradicts the env's dt=0.1"):
        SafetyConfig(dt=0.05).bind(DEFAULT_LIMITS)
    with pytest.raises(ValueError, match=r"is not inside the env's ee_workspace"):
        SafetyConfig(workspace_low=(-0.3, -0.3), workspace_high=(0.3, 0.3)).bind(DEFAULT_LIMITS)
    # Equal values and a tighter box are accepted; taxel limits are deliberate overrides.
    c = SafetyConfig(max_speed=0.05, dt=0.1, mu_limit=0.6, max_normal=5.0).bind(DEFAULT_LIMITS)
    assert (c.mu_limit, c.max_normal) == (0.6, 5.0)
    with pytest.raises(ValueError, match=r"env Foo has no .unwrapped.limits"):
        SafetyConfig.from_env(type("Foo", (), {})())
    with pytest.raises(ValueError, match=r"env limits object lack .*taxel_mu_limit"):
        SafetyConfig().bind(object())


@pytest.mark.parametrize("name", ["cem", "mppi"])
def test_planner_warm_start_learns_the_executed_action(name):
    cls = {"cem": CEMConfig, "mppi": MPPIConfig}[name]
    kw = dict(horizon=1, population=8, seed=0) | ({"elites": 2} if name == "cem" else {})
    if name == "cem":
        kw["elite_carry"] = 0.5
    p = make_planner(cls(**kw))

    def rollout(c):
        return c

    def cost(pred, c):
        return ((c - 0.8) ** 2).sum((1, 2))

    p.plan(rollout, cost, shift=False)
    assert not torch.allclose(p.mean[0], torch.tensor([0.1, -0.2]))  # the planner's own step
    p.notify_executed(torch.tensor([0.1, -0.2]))
    p.shift()  # horizon 1, shift_fill "last": the next call starts from the executed action
    np.testing.assert_allclose(p.mean.numpy(), [[0.1, -0.2]], atol=1e-7)
    if name == "cem":
        np.testing.assert_allclose(p.elites[:, 0].numpy(), [[0.1, -0.2]], atol=1e-7)
    # A longer horizon: step 0 replaced before the shift, the rest of the plan kept.
    q = make_planner(cls(**(kw | {"horizon": 3})))
    q.plan(rollout, cost, shift=False)
    before = q.mean.clone()
    q.notify_executed(np.array([0.1, -0.2]))
    np.testing.assert_allclose(q.mean[0].numpy(), [0.1, -0.2], atol=1e-7)
    assert torch.equal(q.mean[1:], before[1:])
    with pytest.raises(ValueError, match=r"executed action must be 2 finite floats, got"):
        q.notify_executed(np.array([np.nan, 0.0]))


def test_mpc_controller_tells_the_planner_what_was_executed(monkeypatch):
    gym = pytest.importorskip("gymnasium")
    import envs  # noqa: F401 - registers TactilePush-v0
    from controller import MPCConfig, MPCController
    from controller.predictors import OraclePredictor

    torch.set_num_threads(1)
    env = gym.make("TactilePush-v0", scenario="visually_identical", object_set="unseen")
    try:
        cfg = MPCConfig(
            planner=CEMConfig(horizon=2, population=8, elites=2, iterations=1),
            safety=SafetyConfig(rate_limit=0.05),  # the filter intervenes on most steps
        )
        ctrl = MPCController(OraclePredictor(), cfg, seed=0)
        seen = []
        orig = ctrl.planner.notify_executed

        def spy(u):
            seen.append((ctrl.planner.mean.clone(), torch.as_tensor(u).clone()))
            orig(u)

        monkeypatch.setattr(ctrl.planner, "notify_executed", spy)
        obs, info = env.reset(seed=3)
        ctrl.reset(env, obs, info)
        for _ in range(3):
            u, log = ctrl.act(obs, info)
            if log["intervened"]:
                mean_before, told = seen[-1]
                np.testing.assert_allclose(told.numpy(), u, atol=1e-6)
                # After the shift the warm start is the plan's remainder (step 1 on).
                assert torch.equal(ctrl.planner.mean[0], mean_before[1])
                assert np.all(np.abs(np.subtract(log["u"], log["u_plan"])) >= 0)
                assert set(log) >= {"filter_fallback", "filter_slack", "filter_relaxed"}
            obs, _, _, _, info = env.step(np.asarray(u, dtype=np.float32))
            ctrl.observe(obs, info)
        assert seen, "the rate limit 0.05 should make the filter intervene"
        assert ctrl.safety.solve_stats()["episode"]["calls"] == 3
    finally:
        env.close()


def test_qp_speed_cli_prints_the_cpu_and_the_budget_verdict(capsys):
    from benchmarks import qp_speed

    assert qp_speed.main(["--n", "20", "--backend", "osqp", "--target-ms", "1e9"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("CPU: ") and "meets the 1e+09 ms budget" in text
    out = qp_speed.run(qp_speed.QPSpeedConfig(n=20, backend="osqp", target_ms=1e9))
    assert set(out) == {"osqp"} and out["osqp"]["within_target"] is True
    out = qp_speed.run(qp_speed.QPSpeedConfig(n=20, backend="osqp", target_ms=1e-9))
    assert out["osqp"]["within_target"] is False and "misses" in capsys.readouterr().out
    assert qp_speed.main(["--target-ms", "0"]) == 2
    assert "--target-ms must be > 0, got 0.0" in capsys.readouterr().err
