"""CEM and MPPI on a small linear system with a quadratic cost."""

import itertools

import pytest
import torch

from controller.planners import CEMConfig, CEMPlanner, MPPIConfig, MPPIPlanner, make_planner

X0 = torch.tensor([0.0, 0.0])
GOAL = torch.tensor([0.8, -0.5])
B = torch.tensor([[0.3, 0.0], [0.1, 0.25]])


def rollout(cand: torch.Tensor) -> dict:
    """x_{t+1} = x_t + B u_t from X0: states (K, H, 2)."""
    return {"x": X0 + torch.cumsum(cand @ B.T, dim=1)}


def cost(pred: dict, cand: torch.Tensor) -> torch.Tensor:
    return ((pred["x"] - GOAL) ** 2).sum((1, 2)) + 0.01 * (cand**2).sum((1, 2))


def _optimum(h: int) -> float:
    """Reference optimum of the same unconstrained-in-practice QP by gradient descent."""
    u = torch.zeros(1, h, 2, requires_grad=True)
    opt = torch.optim.LBFGS([u], max_iter=200)

    def closure():
        opt.zero_grad()
        c = cost(rollout(u.clamp(-1, 1)), u.clamp(-1, 1)).sum()
        c.backward()
        return c

    opt.step(closure)
    return float(cost(rollout(u.detach().clamp(-1, 1)), u.detach().clamp(-1, 1)))


PLANNERS = {
    "cem": lambda **kw: CEMPlanner(
        CEMConfig(horizon=6, population=200, elites=20, iterations=6, **kw)
    ),
    "mppi": lambda **kw: MPPIPlanner(
        MPPIConfig(horizon=6, population=200, iterations=6, temperature=0.05, noise_std=0.4, **kw)
    ),
}


@pytest.mark.parametrize("name", PLANNERS)
def test_cost_falls_and_approaches_optimum(name):
    p = PLANNERS[name]()
    res = p.plan(rollout, cost)
    h = res.cost_history
    assert len(h) == 6
    assert h[-1] < 0.5 * h[0]
    assert all(b <= a * 1.05 for a, b in itertools.pairwise(h))
    zero_cost = float(cost(rollout(torch.zeros(1, 6, 2)), torch.zeros(1, 6, 2)))
    opt = _optimum(6)
    # Best found within 15 % of the way from the optimum to doing nothing.
    assert res.cost < opt + 0.15 * (zero_cost - opt)
    assert res.actions.shape == (6, 2)
    assert res.n_evaluated == 6 * 200


@pytest.mark.parametrize("name", PLANNERS)
def test_bounds_hold(name):
    seen = []

    def spy(cand):
        seen.append(cand.clone())
        return rollout(cand)

    # A far goal pushes the optimum onto the bounds.
    far = lambda pred, cand: ((pred["x"] - 10 * GOAL) ** 2).sum((1, 2))  # noqa: E731
    p = PLANNERS[name](action_low=-0.7, action_high=0.6)
    res = p.plan(spy, far)
    lo, hi = torch.tensor(-0.7), torch.tensor(0.6)  # the bounds as float32, like the samples
    allc = torch.cat(seen)
    assert bool((allc >= lo).all()) and bool((allc <= hi).all())
    assert bool((res.actions >= lo).all()) and bool((res.actions <= hi).all())
    # The solution sits near the bounds it is pushed against.
    assert float(res.actions[:, 0].mean()) > 0.35 and float(res.actions[:, 1].mean()) < -0.35


@pytest.mark.parametrize("name", PLANNERS)
def test_seed_repeats(name):
    a = PLANNERS[name](seed=3).plan(rollout, cost)
    b = PLANNERS[name](seed=3).plan(rollout, cost)
    c = PLANNERS[name](seed=4).plan(rollout, cost)
    assert torch.equal(a.actions, b.actions) and a.cost == b.cost
    assert not torch.equal(a.actions, c.actions)
    p = PLANNERS[name](seed=3)
    p.plan(rollout, cost)
    p.reset()
    assert torch.equal(p.plan(rollout, cost).actions, a.actions)


@pytest.mark.parametrize("name", PLANNERS)
def test_warm_start_shifts_plan(name):
    p = PLANNERS[name]()
    res = p.plan(rollout, cost, shift=True)
    assert torch.equal(p.mean[:-1], res.mean[1:])
    assert torch.equal(p.mean[-1], res.mean[-1])  # shift_fill="last"
    q = PLANNERS[name](shift_fill="zero")
    res = q.plan(rollout, cost)
    assert torch.equal(q.mean[:-1], res.mean[1:]) and torch.equal(q.mean[-1], torch.zeros(2))
    # keep_mean: the shifted plan is candidate 0 of the next call.
    seen = []
    q.plan(lambda c: (seen.append(c.clone()), rollout(c))[1], cost)
    assert torch.allclose(seen[0][0], torch.cat([res.mean[1:], torch.zeros(1, 2)]))


def test_action_repeat_holds_perturbations():
    seen = []
    p = CEMPlanner(CEMConfig(horizon=6, population=50, elites=5, iterations=1, action_repeat=3))
    p.plan(lambda c: (seen.append(c.clone()), rollout(c))[1], cost)
    c = seen[0][1:]  # mean is zero in the first call: candidates are piecewise constant
    assert torch.equal(c[:, 0], c[:, 1]) and torch.equal(c[:, 1], c[:, 2])
    assert torch.equal(c[:, 3], c[:, 5]) and not torch.equal(c[:, 2], c[:, 3])


def test_nan_cost_never_wins():
    def nan_cost(pred, cand):
        c = cost(pred, cand)
        c[1:] = torch.nan
        return c

    res = CEMPlanner(CEMConfig(horizon=6, population=20, elites=2, iterations=1)).plan(
        rollout, nan_cost
    )
    assert torch.equal(res.actions, torch.zeros(6, 2))


def test_config_validation_messages():
    with pytest.raises(ValueError, match="elites must be in"):
        CEMConfig(population=10, elites=11)
    with pytest.raises(ValueError, match="momentum"):
        CEMConfig(momentum=1.0)
    with pytest.raises(ValueError, match="temperature must be > 0, got 0"):
        MPPIConfig(temperature=0)
    with pytest.raises(ValueError, match="positive definite"):
        MPPIConfig(noise_cov=[[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match="action_low must be < action_high"):
        CEMConfig(action_low=1.0, action_high=1.0)
    with pytest.raises(ValueError, match=r"planner must be one of .* got 'pso'"):
        make_planner("pso")
    assert isinstance(make_planner("mppi", noise_cov=[[0.2, 0.05], [0.05, 0.1]]), MPPIPlanner)


def test_random_shooting_is_worse_than_cem_at_equal_budget():
    cem = CEMPlanner(CEMConfig(horizon=6, population=100, elites=10, iterations=4))
    rs = make_planner("random_shooting", horizon=6, population=400)
    a, b = cem.plan(rollout, cost), rs.plan(rollout, cost)
    assert a.n_evaluated == b.n_evaluated == 400
    assert a.cost < b.cost


@pytest.mark.parametrize("name", [*PLANNERS, "random_shooting"])
def test_prior_is_a_first_iteration_candidate_and_never_beaten(name):
    ref = PLANNERS["cem"](seed=0).plan(rollout, cost)  # a good sequence to act as the prior
    seen = []

    def spy(cand):
        seen.append(cand.clone())
        return rollout(cand)

    if name == "random_shooting":
        p = make_planner("random_shooting", horizon=6, population=20)
    else:
        p = PLANNERS[name](seed=1)
    res = p.plan(spy, cost, prior=ref.actions)
    i = int(getattr(p.config, "keep_mean", False))
    assert torch.equal(seen[0][i], ref.actions.clamp(-1, 1))
    assert all(c.shape[0] == p.config.population for c in seen)  # same budget
    assert res.cost <= float(cost(rollout(ref.actions[None]), ref.actions[None])) + 1e-6
    # Without the prior, random shooting with 20 candidates does far worse than the prior.
    if name == "random_shooting":
        plain = make_planner("random_shooting", horizon=6, population=20).plan(rollout, cost)
        assert plain.cost > res.cost
    # Later iterations and later calls get no prior.
    if len(seen) > 1:
        assert not any(torch.equal(c[i], ref.actions) for c in seen[1:])
    seen.clear()
    p.plan(spy, cost)
    assert not torch.equal(seen[0][i], ref.actions)


def test_prior_validation():
    p = PLANNERS["cem"]()
    with pytest.raises(ValueError, match=r"prior must be \(P, 6, 2\) or \(6, 2\), got shape"):
        p.plan(rollout, cost, prior=torch.zeros(5, 2))
    with pytest.raises(ValueError, match="prior must hold 1 to 199 sequences, got 200"):
        p.plan(rollout, cost, prior=torch.zeros(200, 6, 2))
    with pytest.raises(ValueError, match="prior must be finite"):
        p.plan(rollout, cost, prior=torch.full((6, 2), float("nan")))
    # A refused prior leaves the planner usable without one.
    assert p.plan(rollout, cost).actions.shape == (6, 2)
