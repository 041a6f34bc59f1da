"""The scenario registry: a new scenario is one class plus its registration."""

import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs import catalog as cat
from envs import scene
from envs.scenarios import (
    SCENARIOS,
    Footprint,
    Household,
    Scenario,
    VisuallyIdentical,
    register_scenario,
    unregister_scenario,
)
from envs.tactile_push import TactilePushEnv


class OneCylinder(Scenario):
    """A toy scenario: a single 6 cm radius can carrying the markers."""

    reset_options = ("can_mass",)
    RADIUS, HEIGHT = 0.06, 0.06

    def __init__(self, object_set="seen"):
        super().__init__(object_set)
        self.mass = 0.3

    @property
    def object_ids(self):
        return ("can",)

    def objects_xml(self, active):
        h = self.HEIGHT / 2
        return (
            f'<body name="obj_can" pos="0 0 {h}"><freejoint name="obj_can_joint"/>'
            f'<geom type="cylinder" size="{self.RADIUS} {h}" mass="0.3" rgba="0.2 0.6 0.3 1" '
            'contype="2" conaffinity="3" group="2" friction="0.4 0.005 0.0001"/>'
            f"{scene.marker_xml('obj_can', h, True)}</body>"
        )

    def parse_options(self, options):
        if "can_mass" not in options:
            return {}
        mass = float(options["can_mass"])
        if not mass > 0:
            raise ValueError(f"reset option 'can_mass' must be > 0 kg, got {mass!r}")
        return {"can_mass": mass}

    def begin_episode(self, rng, opts):
        self.mass = opts.get("can_mass", 0.3)
        return ["can"]

    def configure(self, model):
        model.body_mass[model.body("obj_can").id] = self.mass

    def footprint(self, oid):
        return Footprint(self.RADIUS)

    def rest_height(self, oid):
        return self.HEIGHT / 2


@pytest.fixture
def toy():
    register_scenario("one_cylinder", OneCylinder)
    yield "one_cylinder"
    unregister_scenario("one_cylinder")


def test_builtin_registry_is_a_read_only_view():
    assert SCENARIOS["visually_identical"] is VisuallyIdentical
    assert SCENARIOS["household"] is Household
    with pytest.raises(TypeError):
        SCENARIOS["x"] = OneCylinder  # type: ignore[index]


def test_a_toy_scenario_runs_reset_step_and_check_env(toy):
    assert SCENARIOS[toy] is OneCylinder
    env = TactilePushEnv(toy)
    obs, info = env.reset(seed=0, options={"object_pose": (0.0, 0.0, 0.0), "can_mass": 0.5})
    assert info["objects"] == ["can"] and info["target"] == "can"
    assert env.model.body_mass[env.model.body("obj_can").id] == 0.5
    np.testing.assert_allclose(info["object_pose"], [0.0, 0.0, 0.0], atol=1e-9)
    # the markers on top of the can are seen by the camera
    assert cat.marker_mask(obs["image"], "a").sum() > 0
    assert env.camera_calibration()["marker_height"] == pytest.approx(0.06 + cat.MARKER_THICKNESS)
    # the fingertip starts behind the can and a push moves it
    for _ in range(15):
        _, _, term, trunc, info = env.step(np.array([1.0, 0.0], np.float32))
    assert not term and not trunc and info["object_pose"][0] > 0.01
    # round footprint check and option checks name the toy scenario
    with pytest.raises(ValueError, match=r"'object_pose'.*'can' over the table edge.*radius"):
        env.reset(seed=0, options={"object_pose": (0.35, 0.0, 0.0)})
    with pytest.raises(ValueError, match=r"'friction_patch' does not apply to scenario "):
        env.reset(seed=0, options={"friction_patch": "center"})
    with pytest.raises(ValueError, match=r"'can_mass' must be > 0 kg, got -1.0"):
        env.reset(seed=0, options={"can_mass": -1})
    # state round trip and determinism
    env.reset(seed=3)
    state = env.get_sim_state()
    a = env.step(np.array([0.5, 0.5], np.float32))
    env.set_sim_state(state)
    b = env.step(np.array([0.5, 0.5], np.float32))
    assert np.array_equal(a[0]["image"], b[0]["image"]) and a[1] == b[1]
    check_env(env, skip_render_check=True)
    env.close()


def test_registration_errors(toy):
    register_scenario(toy, OneCylinder)  # the same class again: a no-op
    with pytest.raises(ValueError, match=r"scenario 'household' is already registered as "):
        register_scenario("household", OneCylinder)
    with pytest.raises(ValueError, match=r"must be a Scenario subclass, got <class 'dict'>"):
        register_scenario("other", dict)
    with pytest.raises(ValueError, match=r"identifier string, got 'a b'"):
        register_scenario("a b", OneCylinder)
    with pytest.raises(ValueError, match=r"scenario must be one of \('visually_identical', "):
        TactilePushEnv("kitchen")
    with pytest.raises(ValueError, match=r"no scenario 'kitchen'; registered"):
        unregister_scenario("kitchen")


def test_env_module_has_no_scenario_branches():
    import inspect

    import envs.tactile_push as tp

    src = inspect.getsource(tp)
    for name in SCENARIOS:
        assert f'== "{name}"' not in src and f"== '{name}'" not in src
    assert "self.scenario ==" not in src
    assert isinstance(TactilePushEnv("household").model, mujoco.MjModel)
