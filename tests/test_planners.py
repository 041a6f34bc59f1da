"""CEM and MPPI on a small linear system with a quadratic cost."""

import itertools
import math

import pytest
import torch

from controller.planner_configs import (
    PLANNER_CONFIGS,
    CEMConfig,
    MPPIConfig,
    RandomShootingConfig,
)
from controller.planners import CEMPlanner, MPPIPlanner, RandomShootingPlanner, make_planner
from controller.sampling import coloured_noise, mppi_weights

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
    # iCEM (Pinneri et al. 2020): coloured noise and elite carry-over.
    "icem": lambda **kw: CEMPlanner(
        CEMConfig(
            horizon=6,
            population=200,
            elites=20,
            iterations=6,
            noise_beta=2.0,
            elite_carry=0.3,
            **kw,
        )
    ),
    "mppi": lambda **kw: MPPIPlanner(
        MPPIConfig(horizon=6, population=200, iterations=6, noise_std=0.4, **kw)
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
    if name == "cem":  # warm_start="best": the kept warm start is the best sequence
        assert torch.equal(res.mean, res.actions)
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
    with pytest.raises(ValueError, match=r"make_planner takes a CEMConfig, .* got 'pso'"):
        make_planner("pso")
    cov = MPPIConfig(noise_cov=[[0.2, 0.05], [0.05, 0.1]])
    assert isinstance(make_planner(cov), MPPIPlanner) and make_planner(cov).config is cov
    assert isinstance(make_planner(RandomShootingConfig()), RandomShootingPlanner)


@pytest.mark.parametrize(
    ("cls", "allowed"), [(CEMConfig, 2), (MPPIConfig, 2), (RandomShootingConfig, 1)]
)
def test_each_planner_config_refuses_a_population_below_its_minimum(cls, allowed):
    # CEM and MPPI keep the shifted plan as candidate 0 next to at least one sample; random
    # shooting scores any number of sequences. The message names the value and the minimum.
    assert cls.MIN_POPULATION == allowed
    assert cls(population=allowed, **({"elites": 1} if cls is CEMConfig else {})).population
    for bad in (allowed - 1, -3):
        with pytest.raises(ValueError, match=rf"population={bad}: allowed is an integer >= "
                           rf"{allowed} \({cls.POPULATION_RULE}\)"):  # fmt: skip
            cls(population=bad)
    assert PLANNER_CONFIGS[cls.name] is cls
    with pytest.raises(ValueError, match=r"elites must be in \[1, population=4\], got 5"):
        CEMConfig(population=4, elites=5)  # the elites must fit the population


def test_random_shooting_is_worse_than_cem_at_equal_budget():
    cem = CEMPlanner(CEMConfig(horizon=6, population=100, elites=10, iterations=4))
    rs = make_planner(RandomShootingConfig(horizon=6, population=400))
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
        p = make_planner(RandomShootingConfig(horizon=6, population=20))
    else:
        p = PLANNERS[name](seed=1)
    res = p.plan(spy, cost, prior=ref.actions)
    i = int(getattr(p.config, "keep_mean", False))
    assert torch.equal(seen[0][i], ref.actions.clamp(-1, 1))
    assert all(c.shape[0] == p.config.population for c in seen)  # same budget
    assert res.cost <= float(cost(rollout(ref.actions[None]), ref.actions[None])) + 1e-6
    # Without the prior, random shooting with 20 candidates does far worse than the prior.
    if name == "random_shooting":
        plain = make_planner(RandomShootingConfig(horizon=6, population=20)).plan(rollout, cost)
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


# ---- closed loop ----------------------------------------------------------------------------
def _closed_loop(planner, steps: int = 8) -> tuple[list[float], list[float]]:
    """Receding horizon on x_{t+1} = x_t + B u_t: plan from x, execute actions[0]. Returns the
    best plan cost of each call and the distance to the goal after each step."""
    x = X0.clone()
    costs, dists = [], []
    for _ in range(steps):
        x0 = x.clone()
        res = planner.plan(lambda c, x0=x0: {"x": x0 + torch.cumsum(c @ B.T, dim=1)}, cost)
        assert bool((res.actions >= -1).all()) and bool((res.actions <= 1).all())
        x = x + B @ res.actions[0]
        costs.append(res.cost)
        dists.append(float((x - GOAL).norm()))
    return costs, dists


@pytest.mark.parametrize("name", PLANNERS)
def test_cost_falls_over_closed_loop_calls(name):
    costs, dists = _closed_loop(PLANNERS[name]())
    # Falls fast while far, then stays near zero (MPPI's fixed noise leaves a small floor).
    assert all(b < 0.5 * a for a, b in itertools.pairwise(costs[:4]))
    assert max(costs[3:]) < 0.02 * costs[0]
    assert dists[-1] < 0.15 * float((X0 - GOAL).norm())


# ---- MPPI temperature ---------------------------------------------------------------------
def test_mppi_adaptive_temperature_hits_target_ess_and_absolute_one_collapses():
    big = lambda pred, cand: 3.0 * cost(pred, cand)  # noqa: E731  costs of O(10)
    zero = torch.zeros(1, 6, 2)
    assert 10 < float(big(rollout(zero), zero)) < 30
    for target in (0.05, 0.1, 0.3):
        p = PLANNERS["mppi"](target_ess=target)
        res = p.plan(rollout, big)
        assert len(res.stats["ess"]) == len(res.stats["temperature"]) == 6
        for ess in res.stats["ess"]:
            assert ess == pytest.approx(target * 200, rel=0.01)
    # The old absolute lambda = 0.05 puts all the weight on one sample.
    old = PLANNERS["mppi"](temperature_mode="absolute", temperature=0.05).plan(rollout, big)
    assert old.stats["temperature"] == [0.05] * 6
    assert old.stats["ess"][0] < 1.5  # first iteration: costs spread over O(10)
    # The normalised lambda follows the cost scale: same ESS at every iteration of either scale.
    a = PLANNERS["mppi"](temperature_mode="normalized").plan(rollout, cost)
    b = PLANNERS["mppi"](temperature_mode="normalized").plan(rollout, big)
    assert a.stats["ess"] == pytest.approx(b.stats["ess"], rel=1e-3)
    assert min(a.stats["ess"]) > 2.0


def test_mppi_weights_scale_invariance_and_edge_cases():
    c = torch.linspace(0.0, 5.0, 100)
    for mode in ("ess", "normalized"):
        w1, lam1, e1 = mppi_weights(c, mode)
        w2, lam2, e2 = mppi_weights(100.0 * c + 7.0, mode)
        assert torch.allclose(w1, w2, atol=1e-6) and lam2 == pytest.approx(100 * lam1, rel=1e-6)
        assert e1 == pytest.approx(e2, rel=1e-5)
        assert float(w1.sum()) == pytest.approx(1.0, abs=1e-6)
    w, lam, e = mppi_weights(c, "absolute", 0.05)
    assert lam == 0.05
    assert torch.allclose(w, torch.exp(-c / 0.05) / torch.exp(-c / 0.05).sum())
    assert e == pytest.approx(float(1 / (w.double() ** 2).sum()), rel=1e-5)
    # Infinite costs get no weight; equal costs share it evenly.
    ci = torch.tensor([1.0, float("inf"), 2.0, float("inf")])
    w, _, e = mppi_weights(ci, "ess", target_ess=1.0)
    assert float(w[1]) == float(w[3]) == 0.0 and 1.9 < e <= 2.0
    w, _, e = mppi_weights(torch.full((8,), 3.0), "ess")
    assert torch.allclose(w, torch.full((8,), 0.125)) and e == pytest.approx(8.0)
    with pytest.raises(ValueError, match=r"temperature mode must be one of .* got 'hot'"):
        mppi_weights(c, "hot")


# ---- CEM warm start and carried std ----------------------------------------------------------
def test_cem_warm_start_is_the_shifted_best_sequence():
    seen = []
    p = PLANNERS["cem"]()
    res = p.plan(rollout, cost)
    shifted = torch.cat([res.actions[1:], res.actions[-1:]])
    assert torch.equal(p.mean, shifted)
    p.plan(lambda c: (seen.append(c.clone()), rollout(c))[1], cost)
    assert torch.equal(seen[0][0], shifted)  # keep_mean: the shifted best is candidate 0
    z = PLANNERS["cem"](shift_fill="zero")
    res = z.plan(rollout, cost)
    assert torch.equal(z.mean, torch.cat([res.actions[1:], torch.zeros(1, 2)]))


def test_cem_best_warm_start_survives_two_modes_that_the_mean_averages_away():
    # Two goals left and right of the start: the elites split between them and their mean
    # goes down the middle, reaching neither.
    g = torch.tensor([[0.9, 0.0], [-0.9, 0.0]])
    b_x = torch.tensor([[0.3, 0.0], [0.0, 0.3]])

    def roll(c):
        return {"x": torch.cumsum(c @ b_x.T, dim=1)}

    def two_goals(pred, cand):
        end = pred["x"][:, -1]
        return ((end[:, None] - g) ** 2).sum(-1).min(1).values

    def value(seq):
        return float(two_goals(roll(seq[None]), seq[None]))

    kw = dict(horizon=6, population=200, elites=40, iterations=1, momentum=0.0, seed=0)
    best = CEMPlanner(CEMConfig(warm_start="best", **kw)).plan(roll, two_goals)
    mean = CEMPlanner(CEMConfig(warm_start="mean", **kw)).plan(roll, two_goals)
    assert torch.equal(best.mean, best.actions) and value(best.mean) == pytest.approx(best.cost)
    assert torch.equal(mean.actions, best.actions)  # same seed, same samples
    assert value(mean.mean) > value(best.mean) + 0.3


def test_cem_carries_the_shifted_std_into_the_next_call():
    # A wide box so the truncation does not narrow the samples.
    kw = dict(horizon=4, population=4000, elites=100, iterations=3, momentum=0.0)
    kw |= dict(action_low=-50.0, action_high=50.0, keep_mean=False, min_std=0.2)
    p = CEMPlanner(CEMConfig(**kw))
    res = p.plan(rollout, cost, shift=False)
    std_end = p.std.clone()
    assert res.stats["std"][0] == pytest.approx(0.5)
    # Refitted (well below init_std) and floored at min_std (the first step would be ~0.17).
    assert float(std_end.min()) == pytest.approx(0.2) and float(std_end.max()) < 0.35
    p.shift()
    assert torch.equal(p.std[:-1], std_end[1:]) and torch.equal(p.std[-1], torch.full((2,), 0.5))
    seen = []
    res2 = p.plan(lambda c: (seen.append(c.clone()), rollout(c))[1], cost)
    expect = torch.cat([std_end[1:], torch.full((1, 2), 0.5)])
    assert res2.stats["std"][0] == pytest.approx(float(expect.mean()))
    sample_std = seen[0].std(0)
    assert torch.allclose(sample_std, expect, rtol=0.06), (sample_std, expect)
    # carry_std=False restarts every call at init_std.
    q = CEMPlanner(CEMConfig(carry_std=False, **kw))
    q.plan(rollout, cost)
    seen.clear()
    q.plan(lambda c: (seen.append(c.clone()), rollout(c))[1], cost)
    assert torch.allclose(seen[0].std(0), torch.full((4, 2), 0.5), rtol=0.06)
    # reset forgets the carried std.
    p.reset()
    assert torch.equal(p.std, torch.full((4, 2), 0.5)) and p.elites is None


# ---- iCEM: coloured noise and elite carry-over -----------------------------------------------
def _spectral_slope(y: torch.Tensor) -> float:
    """Least-squares slope of the log-log mean periodogram of (K, T) signals (no DC/Nyquist)."""
    t = y.shape[1]
    power = (torch.fft.rfft(y.double(), dim=1).abs() ** 2).mean(0)[1:-1]
    f = torch.fft.rfftfreq(t, dtype=torch.float64)[1:-1]
    x = torch.stack([f.log(), torch.ones_like(f)], 1)
    return float(torch.linalg.lstsq(x, power.log()[:, None]).solution[0, 0])


@pytest.mark.parametrize("beta", [0.0, 1.0, 2.0, 2.5])
def test_coloured_noise_has_the_power_law_slope_and_unit_variance(beta):
    y = coloured_noise(128, 1024, 2, beta, torch.Generator().manual_seed(1))
    assert y.shape == (128, 1024, 2) and y.dtype == torch.float32
    for a in range(2):
        assert _spectral_slope(y[..., a]) == pytest.approx(-beta, abs=0.1)
    # Unit variance at every step, also for the short horizons the planners use.
    short = coloured_noise(20000, 5, 2, beta, torch.Generator().manual_seed(2))
    assert torch.allclose(short.var(0), torch.ones(5, 2), atol=0.05)
    again = coloured_noise(128, 1024, 2, beta, torch.Generator().manual_seed(1))
    assert torch.equal(y, again)


@pytest.mark.parametrize("cls", ["cem", "mppi"])
def test_coloured_noise_correlates_samples_in_time(cls):
    def lag1(beta):
        seen = []
        kw = dict(horizon=32, population=400, noise_beta=beta, keep_mean=False)
        if cls == "cem":
            p = CEMPlanner(CEMConfig(elites=10, iterations=1, action_low=-9, action_high=9, **kw))
        else:
            p = MPPIPlanner(MPPIConfig(action_low=-9, action_high=9, **kw))
        p.plan(lambda c: (seen.append(c.clone()), rollout(c))[1], lambda pr, c: c.sum((1, 2)))
        x = seen[0] - seen[0].mean(0)
        return float((x[:, 1:] * x[:, :-1]).mean() / (x**2).mean())

    assert abs(lag1(0.0)) < 0.05
    assert lag1(2.0) > 0.8


def test_elite_carry_over_puts_the_previous_elites_into_the_population():
    seen = []

    def spy(c):
        seen.append(c.clone())
        return rollout(c)

    p = CEMPlanner(CEMConfig(horizon=6, population=100, elites=20, iterations=3, elite_carry=0.3))
    assert p.config.n_carry == 6

    def top(c, n=6):
        return c[torch.argsort(cost(rollout(c), c))[:n]]

    res = p.plan(spy, cost)
    assert res.stats["n_carried"] == [0.0, 6.0, 6.0]
    # Within a call: the best 6 of iteration i are the last 6 candidates of iteration i + 1.
    for a, b in itertools.pairwise(seen):
        assert torch.equal(b[-6:], top(a))
    # Across calls: the best 6 of the last iteration, shifted one step (last action repeated).
    prev = top(seen[-1])
    assert torch.equal(p.elites, torch.cat([prev[:, 1:], prev[:, -1:]], 1))
    seen.clear()
    res = p.plan(spy, cost)
    assert res.stats["n_carried"] == [6.0, 6.0, 6.0]
    assert torch.equal(seen[0][-6:], torch.cat([prev[:, 1:], prev[:, -1:]], 1))
    assert all(c.shape[0] == 100 for c in seen) and res.n_evaluated == 300  # same budget
    # Off by default: nothing is carried.
    q = PLANNERS["cem"]()
    q.plan(rollout, cost)
    assert q.elites is None and q.plan(rollout, cost).stats["n_carried"] == [0.0] * 6


def test_new_option_validation_messages():
    with pytest.raises(
        ValueError, match=r"temperature=0\.1 is not used with temperature_mode='ess'"
    ):
        MPPIConfig(temperature=0.1)
    with pytest.raises(ValueError, match=r"temperature_mode must be one of .* got 'hot'"):
        MPPIConfig(temperature_mode="hot")
    with pytest.raises(ValueError, match=r"target_ess must be in \(0, 1\], got 0.0"):
        MPPIConfig(target_ess=0.0)
    with pytest.raises(ValueError, match=r"noise_beta must be a finite float >= 0 .* got -1\.0"):
        CEMConfig(noise_beta=-1.0)
    with pytest.raises(ValueError, match=r"noise_beta must be a finite float >= 0 .* got nan"):
        MPPIConfig(noise_beta=math.nan)
    with pytest.raises(ValueError, match="warm_start must be 'best' or 'mean', got 'median'"):
        CEMConfig(warm_start="median")
    with pytest.raises(ValueError, match=r"elite_carry must be in \[0, 1\], got 1.5"):
        CEMConfig(elite_carry=1.5)
    with pytest.raises(ValueError, match="carries 10 elites but population=10 leaves room for"):
        CEMConfig(population=10, elites=10, elite_carry=1.0)
    p = CEMPlanner(CEMConfig(horizon=6, population=20, elites=10, elite_carry=0.5))
    with pytest.raises(ValueError, match="prior must hold 1 to 14 sequences, got 15"):
        p.plan(rollout, cost, prior=torch.zeros(15, 6, 2))
    # The options reach the planner through its typed config (MPCConfig.planner).
    m = make_planner(MPPIConfig(temperature_mode="absolute", temperature=0.2, noise_beta=1.0))
    assert m.config.temperature == 0.2 and m.config.noise_beta == 1.0
