"""QP safety filter: passes feasible plans, satisfies every constraint otherwise, falls back."""

import logging

import numpy as np
import pytest
import torch

from controller.safety import (
    SafetyConfig,
    SafetyFilter,
    benchmark,
    linearise_taxels,
    push_contact_model,
)
from envs.limits import DEFAULT_LIMITS, EnvLimits

# A tighter workspace than the env's (a deliberate margin) and a more conservative slip limit
# (a deliberate override of the env's taxel_mu_limit); the rest comes from the env's limits.
CFG = dict(rate_limit=0.3, workspace_low=(-0.15, -0.2), workspace_high=(0.2, 0.2), mu_limit=0.5)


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
    # Plan pushes with 0.8 N total on 4 taxels; cutting u_x (to fix a rate violation) would
    # lose contact; min_normal keeps the sum >= 0.2 N, so u_x >= 0.8 - 0.15 = ... bounded.
    f0, jac = _contact(normal=0.2)  # 0.8 N total at the plan
    u_prev = np.array([-0.5, 0.0])
    u_plan = np.array([0.0, 0.0])  # rate limit forces u_x <= -0.2: normal 0.2 - 0.2 per taxel
    r = filt.filter(u_plan, u_prev, np.zeros(2), f0, jac)
    assert r.status == "fallback"  # 4 * (0.2 + du) >= 0.2 needs du >= -0.15 > -0.2: infeasible
    u_prev = np.array([-0.4, 0.0])  # now u_x = -0.1 is allowed: du = -0.1, sum = 0.4 N
    r = filt.filter(u_plan, u_prev, np.zeros(2), f0, jac)
    assert r.status == "solved"
    np.testing.assert_allclose(r.action, [-0.1, 0.0], atol=1e-5)


def test_infeasible_falls_back_to_stop_and_logs(filt, caplog):
    n0 = filt.n_fallback
    # The plan pushes into a contact that would exceed the cap for every allowed u.
    f0, jac = _contact(normal=9.0)
    with caplog.at_level(logging.WARNING, logger="controller.safety"):
        r = filt.filter(np.array([0.5, 0.0]), np.array([0.5, 0.0]), np.zeros(2), f0, jac)
    assert r.status == "fallback" and np.array_equal(r.action, np.zeros(2))
    assert filt.n_fallback == n0 + 1
    assert "safety filter" in caplog.text
    # Non-finite input falls back too, never raises.
    r = filt.filter(np.array([np.nan, 0.0]), np.zeros(2), np.zeros(2))
    assert r.status == "fallback" and np.array_equal(r.action, np.zeros(2))


def test_backends_agree():
    a = SafetyFilter(SafetyConfig(**CFG, backend="osqp")).bind(DEFAULT_LIMITS)
    b = SafetyFilter(SafetyConfig(**CFG, backend="cvxpy")).bind(DEFAULT_LIMITS)
    rng = np.random.default_rng(1)
    n_solved = 0
    for _ in range(40):
        f0, jac = push_contact_model(rng)
        u_prev = rng.uniform(-0.6, 0.6, 2)
        args = (u_prev + rng.uniform(-0.8, 0.8, 2), u_prev, rng.uniform(-0.1, 0.1, 2), f0, jac)
        ra, rb = a.filter(*args), b.filter(*args)
        assert ra.status == rb.status
        np.testing.assert_allclose(ra.action, rb.action, atol=2e-4)
        n_solved += ra.status == "solved"
    assert n_solved >= 10


def test_median_solve_time_within_budget(capsys):
    stats = benchmark(DEFAULT_LIMITS, n=150, seed=0, backend="osqp", verbose=True)
    assert "median" in capsys.readouterr().out
    assert stats["n"] > 100
    assert stats["median_ms"] <= 2.0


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
        f.slip_rows(np.zeros(2), f0, jac)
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
