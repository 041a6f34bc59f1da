"""Closed loop on the real env: oracle MPC vs random shooting, heuristic, logs, benchmark stats."""

import numpy as np
import pytest
import torch

gym = pytest.importorskip("gymnasium")
envs = pytest.importorskip("envs")

from controller import (  # noqa: E402
    CEMConfig,
    HeuristicController,
    MPCConfig,
    MPCController,
    RandomController,
    RandomShootingConfig,
    run_episode,
)
from controller.predictors import OraclePredictor, integrate_ee  # noqa: E402
from envs.tasks import SuiteConfig, sample_task  # noqa: E402

# A 5 cm straight push, the fingertip 1 cm behind the box (short episodes).
SHORT_PUSH = SuiteConfig("short-test", push_steps=(18, 18), max_lateral=0.0, min_travel=0.02)


@pytest.fixture(scope="module")
def env():
    torch.set_num_threads(1)
    e = gym.make("TactilePush-v0", scenario="visually_identical", object_set="unseen")
    yield e
    e.close()


@pytest.fixture(scope="module")
def task(env):
    # A 5 cm push whose goal is reachable by construction (seed picked once, fixed here).
    return dict(sample_task(env, SHORT_PUSH, 3, friction_patch="none", start_gap=0.01).options)


def test_reachable_task_is_reproducible_and_moves_object(env, task):
    again = dict(sample_task(env, SHORT_PUSH, 3, friction_patch="none", start_gap=0.01).options)
    assert again == task
    travel = np.linalg.norm(np.subtract(task["goal"][:2], task["object_pose"][:2]))
    assert 0.03 < travel < 0.09


def test_oracle_mpc_reaches_goal_and_random_shooting_does_worse(env, task):
    budget = 32  # candidates per control step for both (CEM: 16 x 2 iterations)
    cem = MPCController(
        OraclePredictor(),
        MPCConfig(
            planner=CEMConfig(horizon=5, population=16, iterations=2, elites=3),
            prior="heuristic",
        ),
    )
    rs = MPCController(
        OraclePredictor(),
        MPCConfig(
            planner=RandomShootingConfig(horizon=5, population=budget),
            prior=None,  # the pure "no optimiser, no prior" baseline
        ),
    )
    a = run_episode(env, cem, seed=3, options=task, max_steps=20)
    b = run_episode(env, rs, seed=3, options=task, max_steps=20)
    assert a.summary["success"], a.summary
    assert a.summary["pos_err_m"] <= 0.02 and a.summary["yaw_err_deg"] <= 10
    # Random shooting with the same evaluation budget does worse: it fails, or reaches the
    # tolerance later and less precisely (measured: CEM step 15, 1.72 cm; RS step 19, 2.00 cm).
    if b.summary["success"]:
        assert b.summary["first_success_step"] > a.summary["first_success_step"]
    assert b.summary["pos_err_m"] > a.summary["pos_err_m"]
    # The log holds what the issue asks for, per step.
    st = a.steps[0]
    for key in ("u_plan", "u", "filter_status", "plan_ms", "cost_terms", "obs", "object_pose"):
        assert key in st
    assert {"goal_final", "approach", "slip", "smooth", "prior"} <= set(st["cost_terms"])
    assert len(st["u_prior"]) == 2 and b.steps[0]["u_prior"] is None
    assert any("tactile_pred_mae" in s for s in a.steps)
    # Oracle predictions of the next step match what the env then did (same simulator).
    errs = [s["pose_pred_err_m"] for s in a.steps if "pose_pred_err_m" in s]
    assert errs and max(errs) < 0.01
    assert a.summary["plan_ms_median"] > 0 and a.summary["steps"] == a.summary["first_success_step"]


def test_heuristic_and_random_run_and_record(env, task):
    h = run_episode(env, HeuristicController(), seed=3, options=task, max_steps=40, record=True)
    assert len(h.frames) == h.summary["steps"] + 1 and h.frames[0].shape == (64, 64, 3)
    r1 = run_episode(env, RandomController(seed=1), seed=3, options=task, max_steps=10)
    r2 = run_episode(env, RandomController(seed=1), seed=3, options=task, max_steps=10)
    assert [s["u"] for s in r1.steps] == [s["u"] for s in r2.steps]
    assert r1.summary["steps"] == 10 and not r1.summary["success"]


def test_integrate_ee_matches_env_commands(env):
    cand = torch.tensor([[[1.0, 0.0], [1.0, 0.0], [0.0, -1.0]]])
    xy = integrate_ee([0.21, 0.0], cand, env.unwrapped.limits)  # 5 mm per step, x <= 0.22
    np.testing.assert_allclose(
        xy[0].numpy(), [[0.215, 0.0], [0.22, 0.0], [0.22, -0.005]], atol=1e-6
    )


def test_mpc_prior_validation():
    with pytest.raises(ValueError, match="must be 'heuristic', 'policy' or None, got 'expert'"):
        MPCConfig(prior="expert")
    assert MPCController(OraclePredictor()).prior is None  # off by default
    ctrl = MPCController(OraclePredictor(), MPCConfig(prior="heuristic"))
    assert isinstance(ctrl.prior, HeuristicController)


def test_mpc_takes_a_typed_planner_config_seeded_by_the_controller():
    names = "CEMConfig, MPPIConfig, RandomShootingConfig"
    with pytest.raises(
        ValueError, match=rf"planner must be a planner config \({names}\), got 'cem'"
    ):
        MPCConfig(planner="cem")  # the old name + dict form is refused, naming what is allowed
    plan = RandomShootingConfig(horizon=3, population=7, seed=99)
    ctrl = MPCController(OraclePredictor(), MPCConfig(planner=plan), seed=5)
    assert ctrl.planner.config == RandomShootingConfig(horizon=3, population=7, seed=5)
    assert plan.seed == 99  # the caller's config is not changed
    default = MPCController(OraclePredictor(), seed=2).planner.config
    assert default == CEMConfig(horizon=5, population=64, elites=8, iterations=2, seed=2)


def test_controllers_take_the_env_limits(env, task):
    from dataclasses import replace

    from controller.safety import SafetyConfig

    plan = CEMConfig(horizon=2, population=4, elites=2, iterations=1)
    ctrl = MPCController(OraclePredictor(), MPCConfig(planner=plan))
    heur = HeuristicController()
    lim = env.unwrapped.limits
    obs, info = env.reset(seed=3, options=task)
    ctrl.reset(env, obs, info)
    heur.reset(env, obs, info)
    s, c = ctrl.safety.config, ctrl.cost.config
    assert (s.dt, s.max_speed, s.mu_limit, s.max_normal) == (
        lim.dt, lim.max_speed, lim.taxel_mu_limit, lim.taxel_max_normal,
    )  # fmt: skip
    assert (c.mu_limit, c.min_normal) == (lim.taxel_mu_limit, lim.taxel_min_normal)
    assert ctrl.predictor.limits is lim and heur.step_length == pytest.approx(lim.step_length)
    # The same controllers on an env with other limits follow them at the next reset.
    env.unwrapped.limits = replace(lim, max_speed=0.04, taxel_mu_limit=1.2)
    try:
        ctrl.reset(env, obs, info)
        heur.reset(env, obs, info)
        assert ctrl.safety.config.max_speed == 0.04 and ctrl.safety.config.mu_limit == 1.2
        assert ctrl.cost.config.mu_limit == 1.2
        assert heur.step_length == pytest.approx(0.1 * 0.04)
        bad = MPCController(OraclePredictor(), MPCConfig(safety=SafetyConfig(max_speed=0.05)))
        with pytest.raises(
            ValueError, match=r"max_speed=0.05 contradicts the env's max_speed=0.04"
        ):
            bad.reset(env, obs, info)
    finally:
        env.unwrapped.limits = lim


def test_contact_losses_count_pushes_broken_off(env, task):
    from controller import Controller

    class PushThenBack(Controller):
        """Pushes for 6 steps, pulls back for 3, pushes again: one broken-off push."""

        def reset(self, env, obs, info):
            self.t = 0

        def act(self, obs, info):
            self.t += 1
            u = np.array([0.8, 0.0]) if self.t <= 6 or self.t > 9 else np.array([-1.0, 0.0])
            return u, {"u_plan": u.tolist(), "u": u.tolist(), "plan_ms": 0.0, "intervened": False}

    log = run_episode(
        env, PushThenBack(), seed=3, options=task, max_steps=16, stop_on_success=False
    )
    contact = [s["contact"] for s in log.steps]
    # measured pattern: touching from step 5, released by the pull-back, touching again at 12
    assert any(contact[:7]) and not any(contact[7:11]) and all(contact[12:])
    assert log.summary["contact_losses"] == 1


def test_success_rule_final_runs_the_budget_and_judges_the_last_step(env, task):
    # Under "reached" the episode ends at the first step within the tolerances; under "final"
    # it runs all 40 steps and is judged on the last one (the same first-success step is still
    # reported). The heuristic stops pushing once the box is within its own tolerance.
    reached = run_episode(env, HeuristicController(), seed=0, options=task, max_steps=40)
    final = run_episode(
        env, HeuristicController(), seed=0, options=task, max_steps=40, success_rule="final"
    )
    assert reached.summary["success"] and reached.summary["reached"]
    first = reached.summary["first_success_step"]
    assert reached.summary["steps"] == first < 40
    assert final.summary["steps"] == 40
    assert final.summary["reached"] and final.summary["first_success_step"] == first
    last = final.steps[-1]
    within = (
        last["pos_err"] <= env.unwrapped.success_pos_tol
        and np.degrees(last["yaw_err"]) <= env.unwrapped.success_yaw_tol
    )
    assert final.summary["success"] == within
    assert final.summary["pos_err_m"] == pytest.approx(last["pos_err"])
    with pytest.raises(ValueError, match=r"success_rule='end'; allowed: \('reached', 'final'\)"):
        run_episode(env, HeuristicController(), seed=0, options=task, success_rule="end")
