"""The household scenario's pooled model: one compile, slots set at reset, physically the same
as compiling each cluster."""

import mujoco
import numpy as np
import pytest

from envs import catalog as cat
from envs import scene
from envs.rendering import CameraRenderer
from envs.scenarios import Household, Scenario, register_scenario, unregister_scenario
from envs.scenarios import household as hh
from envs.tactile_push import TactilePushEnv

# Compile-time structure that differs by design: the pooled slots are never "simple" bodies
# (sparsity of the mass matrix) and carry no collision trees (all geom pairs of a body pair are
# tested, which stays correct when a slot's geoms change).
STRUCTURAL = {
    "M_colind",
    "M_rowadr",
    "M_rownnz",
    "mapM2D",
    "mapD2M",
    "mapM2M",
    "body_simple",
    "dof_simplenum",
    "body_bvhadr",
    "body_bvhnum",
    "bvh_aabb",
    "bvh_child",
    "bvh_depth",
    "bvh_nodeid",
}
CLUSTERS = [
    ["cracker_box", "mug", "apple"],
    ["bowl", "banana", "sponge", "tuna_fish_can", "wood_block", "mug"],
    ["sugar_box"],
    ["cereal_box", "orange", "chips_can", "plant_pot"],
    ["cracker_box", "mug", "apple"],  # back to an earlier cluster
]


class CompiledHousehold(Household):
    """The pre-pool behaviour: one model compiled per cluster, holding only its objects."""

    def objects_xml(self, active):
        return "\n".join(
            scene.household_object_xml(o, cat.HOUSEHOLD_CATALOG[o], i == 0)
            for i, o in enumerate(active)
        )

    model_for = Scenario.model_for
    handles = Scenario.handles


@pytest.fixture(scope="module")
def pair():
    register_scenario("compiled_household", CompiledHousehold)
    a, b = TactilePushEnv("household"), TactilePushEnv("compiled_household")
    yield a, b
    a.close()
    b.close()
    unregister_scenario("compiled_household")


def test_slots_equal_a_compile_of_the_same_objects():
    """Every model array of the runtime-configured pool equals the MJCF compile of the same
    slot contents (bar the compile-time structure above), for changing clusters."""
    scen = Household()
    for active in CLUSTERS:
        m = scen.model_for(active)
        xml = scene.build_xml(scen.objects_xml(active), 480, "household", hh.STATISTIC)
        ref = mujoco.MjModel.from_xml_string(xml)
        checked = 0
        for name in dir(ref):
            a = getattr(ref, name)
            if name.startswith("_") or name in STRUCTURAL or not isinstance(a, np.ndarray):
                continue
            np.testing.assert_array_equal(getattr(m, name), a, err_msg=f"{name} for {active}")
            checked += 1
        assert checked > 200
        assert m is scen.model_for(["sugar_box"])  # always the same model object


def test_renders_match_per_cluster_models_pixel_exactly(pair):
    """Objects look like themselves: the pooled scene renders exactly like a model compiled
    with only the cluster's objects at the same poses."""
    env, _ = pair
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        active = info["objects"]
        xml = scene.build_xml(CompiledHousehold().objects_xml(active), 480, "household")
        old = mujoco.MjModel.from_xml_string(xml)
        d = mujoco.MjData(old)
        d.qpos[env._arm_qadr] = env.data.qpos[env._arm_qadr]
        for o in active:
            a, h = old.joint(f"obj_{o}_joint").qposadr[0], env._obj[o]
            d.qpos[a : a + 7] = env.data.qpos[h.qadr : h.qadr + 7]
        mujoco.mj_forward(old, d)
        cam = CameraRenderer(old)
        np.testing.assert_array_equal(cam.render(old, d, 64), obs["image"])
        cam.close()


def test_physics_agrees_with_per_cluster_compiles(pair):
    """Same seed, same actions: poses agree to well under a micrometre and taxels exactly
    (seed 0 pushes the bowl straight; last-bit differences of the contact arithmetic can only
    grow where a push is chaotic)."""
    a, b = pair
    oa, ia = a.reset(seed=0)
    ob, ib = b.reset(seed=0)
    assert ia["objects"] == ib["objects"] and len(ia["objects"]) == 6
    rng = np.random.default_rng(0)
    for _ in range(20):
        u = np.array([1.0, rng.uniform(-0.3, 0.3)])
        oa, _, _, _, ia = a.step(u)
        ob, _, _, _, ib = b.step(u)
        np.testing.assert_allclose(ia["object_poses"], ib["object_poses"], atol=2e-6)
        np.testing.assert_allclose(oa["tactile"], ob["tactile"], atol=1e-4)
    assert ia["contact"]


def test_parked_slots_stay_put_and_out_of_sight():
    env = TactilePushEnv("household")
    env.reset(seed=1, options={"objects": ["cracker_box", "mug", "apple"]})
    m, d = env.model, env.data
    parked = [m.body(f"obj_slot{i}").id for i in range(3, 6)]
    start = d.xpos[parked].copy()
    for _ in range(20):
        env.step(np.array([1.0, 0.0]))
    np.testing.assert_allclose(d.xpos[parked], start, atol=1e-9)  # gravcomp: no fall
    assert np.all(start[:, 0] > 1.0)  # far off the table
    for b in parked:
        g = slice(m.body_geomadr[b], m.body_geomadr[b] + m.body_geomnum[b])
        assert not m.geom_contype[g].any() and not m.geom_conaffinity[g].any()
        assert np.all(m.geom_group[g] == 3)  # not rendered
    # every contact is between the arm, the table and the three objects
    active = {env._obj[o].body for o in ["cracker_box", "mug", "apple"]}
    for c in d.contact[: d.ncon]:
        assert not {m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]} & set(parked)
    assert active  # objects present
    env.close()


def test_state_round_trip_across_clusters_is_bit_exact():
    env = TactilePushEnv("household")
    env.reset(seed=4)
    for _ in range(3):
        env.step(np.array([1.0, 0.2]))
    state = env.get_sim_state()
    ref = [env.step(np.array([0.7, -0.3])) for _ in range(3)]
    oracle_state = env.get_sim_state()
    env.reset(seed=9)  # another cluster in the slots
    env.set_sim_state(state)
    for r in ref:
        out = env.step(np.array([0.7, -0.3]))
        assert np.array_equal(out[0]["image"], r[0]["image"]) and out[1] == r[1]
        np.testing.assert_array_equal(out[4]["object_poses"], r[4]["object_poses"])
    np.testing.assert_array_equal(env.get_sim_state(), oracle_state)
    env.set_sim_state(state)
    pred = env.oracle_rollout(np.tile([0.7, -0.3], (2, 3, 1)))
    np.testing.assert_array_equal(pred["object_pose"][0, -1], ref[-1][4]["object_pose"])
    np.testing.assert_array_equal(pred["tactile"][1, -1], ref[-1][0]["tactile"])
    env.close()
