"""The benchmark's control arms: the reactive slip guard on observed taxels, the anaesthetised
world-model predictor, and the shipped-checkpoint arms of push_to_goal."""

from pathlib import Path

import numpy as np
import pytest
import torch
from toys import CamEnv

from controller import CEMConfig, MPCConfig, MPCController
from controller.predictors import BasePredictor, WorldModelPredictor
from controller.safety import observed_slip_ratio
from core.limits import DEFAULT_LIMITS

_Env = CamEnv


def _taxels(normal=0.0, shear=0.0, fringe_shear=0.0):
    t = np.zeros((4, 4, 3), np.float32)
    t[1, 1] = [normal, shear, 0.0]
    t[0, 0] = [0.1 * normal, fringe_shear, 0.0]  # lightly loaded fringe: no cone
    return t


def test_observed_slip_ratio_on_loaded_taxels_only():
    mu, thr = 1.5, 0.05
    assert observed_slip_ratio(_taxels(), mu, thr) == 0.0  # no contact
    assert observed_slip_ratio(_taxels(2.0, 1.5), mu, thr) == pytest.approx(0.5)
    assert observed_slip_ratio(_taxels(2.0, 3.0), mu, thr) == pytest.approx(1.0)
    # a fringe taxel at 0.2 N (< 0.25 x peak) with a large shear does not count
    assert observed_slip_ratio(_taxels(2.0, 1.5, fringe_shear=5.0), mu, thr) == pytest.approx(0.5)
    # two shear axes: the norm
    t = _taxels(2.0, 0.0)
    t[1, 1, 1:] = [0.9, 1.2]
    assert observed_slip_ratio(t, mu, thr) == pytest.approx(1.5 / 3.0)


class _Pushing(BasePredictor):
    """The object moves with the fingertip: planning pushes toward +x."""

    name = "toy"

    def rollout(self, candidates):
        ee = self.ee_xy(candidates)
        pose = torch.zeros(*ee.shape[:2], 3)
        pose[..., 0] = ee[..., 0] + 0.05
        return {"ee_xy": ee, "object_pose": pose}


def _obs(taxels):
    rng = np.random.default_rng(0)
    return {
        "image": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
        "tactile": taxels,
        "ee_pose": np.array([0.0, 0.0, 0.022, 0.0, 0.7071, 0.7071, 0.0]),
        "desired_goal": np.array([0.15, 0.0, 0.0]),
    }


@pytest.mark.parametrize("slipping", [False, True])
def test_slip_guard_slows_the_filtered_action_only_when_the_taxels_slip(slipping):
    taxels = _taxels(2.0, 3.5 if slipping else 0.5)
    actions = {}
    for guard in (False, True):
        cfg = MPCConfig(slip_guard=guard, planner=CEMConfig(horizon=3, population=16, elites=4))
        ctrl = MPCController(_Pushing(), cfg, seed=0)
        obs = _obs(taxels)
        ctrl.reset(_Env(), obs, {})
        u, log = ctrl.act(obs, {})
        actions[guard] = (u, log)
    u0, log0 = actions[False]
    u1, log1 = actions[True]
    assert log0["slip_guard"] is None and log0["observed_slip_ratio"] is None
    assert log1["slip_guard"] is slipping
    assert log1["observed_slip_ratio"] == pytest.approx(
        observed_slip_ratio(taxels, 1.5, DEFAULT_LIMITS.taxel_contact_threshold)
    )
    assert np.abs(u0).max() > 0.1  # the plan pushes
    expected = 0.5 * u0 if slipping else u0  # from rest: the rate limit (1.0) does not bind
    np.testing.assert_allclose(u1, expected, atol=1e-12)


def test_slip_guard_config_is_validated():
    with pytest.raises(ValueError, match="slip_guard_scale must be in"):
        MPCConfig(slip_guard=True, slip_guard_scale=1.5)
    with pytest.raises(ValueError, match="slip_guard_margin must be > 0"):
        MPCConfig(slip_guard_margin=0.0)


@pytest.fixture(scope="module")
def spots_ckpt(tmp_path_factory):
    import worldmodel as wm
    from worldmodel.checkpoint import save
    from worldmodel.data import Normalizer

    torch.manual_seed(0)
    model = wm.make_model("spots", preset="small", delta_readout=True)
    model.delta_readout_trained.fill_(True)
    norm = Normalizer([1.0, 0.5, 0.5], [-0.2, -0.3, 0.0, 0, 0, 0, 0], [0.25, 0.3, 0.05, 1, 1, 1, 1])
    d = tmp_path_factory.mktemp("ck") / "spots"
    save(d, model, norm)
    return d


def test_anaesthetised_predictor_sees_the_first_reading_at_every_step(spots_ckpt):
    touch = _obs(_taxels(2.0, 1.0))
    rest = _obs(_taxels())
    cand = torch.rand(4, 3, 2) * 2 - 1

    def imagined(anaesthetised, seen):
        torch.manual_seed(0)  # the belief's posterior samples use the global generator
        p = WorldModelPredictor(spots_ckpt, mode="fast", anaesthetised=anaesthetised)
        p.reset(_Env(), rest, {})
        for o in seen:
            p.observe(o, {})
        return p, p.rollout(cand)["object_pose"]

    numb, a = imagined(True, [touch, touch])
    _, b = imagined(False, [rest, rest])  # what the anaesthetised one was fed
    _, c = imagined(False, [touch, touch])
    assert numb.name.endswith("-anaesthetised")
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)  # touch changes the plain model's prediction


def _head(directory, blocks, world_models=None, belief_dims=None):
    """A tiny untrained head over ``blocks`` (belief blocks of ``belief_dims`` features)."""
    from controller.dynamics import BLOCK_DIMS
    from worldmodel.models.dynamics import DynamicsConfig, PoseDynamics, save_dynamics

    dims = {**BLOCK_DIMS, **(belief_dims or {})}
    names = tuple(f"{b}[{i}]" for b in blocks for i in range(dims[b]))
    model = PoseDynamics(DynamicsConfig(names, horizon=4, hidden=8, members=2, blocks=blocks))
    return save_dynamics(directory, model, {"world_models": world_models or {}})


def test_push_to_goal_default_runs_svg_and_spots_arms(tmp_path, monkeypatch, spots_ckpt):
    import shutil

    import benchmarks.arms as arms
    import benchmarks.common as bc
    from controller.dynamics import DynamicsPredictor, belief_vector
    from worldmodel.checkpoint import read_meta

    monkeypatch.setattr(arms, "CHECKPOINTS", tmp_path)
    with pytest.raises(ValueError, match=r"spots: no config\.json \+ model\.safetensors in"):
        arms.check_predictor("spots")
    with pytest.raises(ValueError, match=r"spots-latent: its shipped checkpoint .* is missing"):
        arms.check_predictor("spots-latent")
    shutil.copytree(spots_ckpt, tmp_path / "spots")
    shutil.copytree(spots_ckpt, tmp_path / "svg")  # stands in for SVG: only the wiring counts
    wm = WorldModelPredictor(tmp_path / "spots", mode="fast")
    wm.reset(_Env(), _obs(_taxels()), {})
    dim = len(belief_vector(wm.model.state))
    ident = read_meta(tmp_path / "spots")["checkpoint_id"]
    for name in ("svg", "spots"):
        blocks = (f"belief:{name}", "rel_vision", "prev_action", "frame")
        rec = {name: {"checkpoint": name, "checkpoint_id": ident}}
        _head(tmp_path / "heads" / name, blocks, rec, {f"belief:{name}": dim})
    _head(tmp_path / "heads" / "vision", ("rel_vision", "prev_action", "frame"))
    assert bc.BenchConfig().predictor == [
        "oracle-primitive", "oracle-primitive-blind", "heuristic", "random", "idle",
        "svg-primitive", "spots-primitive",
    ]  # fmt: skip
    assert bc.BenchConfig().mode == "fast"
    full = bc.BenchConfig(full=True).predictor
    assert {"vision", "spots-anaesthetised", "svg-slip-guard"} <= set(full)
    cfg = bc.BenchConfig(predictor=["spots-anaesthetised", "svg-slip-guard"])
    numb = bc.make_controller("spots-anaesthetised", cfg, seed=0)
    guard = bc.make_controller("svg-slip-guard", cfg, seed=0)
    plain = bc.make_controller("spots", cfg, seed=0)
    for ctrl in (numb, guard, plain):  # the shipped MPC arms are the heads on the beliefs
        assert isinstance(ctrl.predictor, DynamicsPredictor)
        assert ctrl.planner.config.horizon == 4 and ctrl.planner.config.action_repeat == 2
    assert numb.name == "spots-anaesthetised" and numb.predictor.anaesthetised
    assert not numb.config.slip_guard
    assert guard.name == "svg-slip-guard" and guard.config.slip_guard
    assert not guard.predictor.anaesthetised
    assert set(plain.predictor.tracker.world_models) == {"spots"}
    assert not bc.make_controller("vision", cfg, seed=0).predictor.tracker.world_models
    latent = bc.make_controller("spots-latent", cfg, seed=0)
    assert isinstance(latent.predictor, WorldModelPredictor) and latent.predictor.mode == "fast"
    no_touch = bc.make_controller("spots-no-touch-cost", cfg, seed=0)
    assert latent.config.cost.slip_weight > 0 and latent.config.safety.slip_constraints
    c = no_touch.config
    assert (c.cost.slip_weight, c.cost.contact_weight, c.cost.force_weight) == (0, 0, 0)
    assert not c.safety.slip_constraints and not no_touch.predictor.anaesthetised
    # a head trained on another checkpoint of the world model is refused
    rec = {"spots": {"checkpoint": "spots", "checkpoint_id": "0" * 32}}
    _head(tmp_path / "heads" / "spots", ("belief:spots",), rec, {"belief:spots": dim})
    with pytest.raises(ValueError, match="was trained on the belief of world model 'spots'"):
        bc.make_controller("spots", cfg, seed=0)


def test_any_checkpoint_directory_gets_an_anaesthetised_arm(spots_ckpt, tmp_path):
    import benchmarks.arms as arms
    import benchmarks.common as bc

    spec = f"{spots_ckpt}+anaesthetised"
    assert arms.check_predictor(spec) == spec
    assert arms.arm_checkpoint(spec) == Path(spots_ckpt)
    cfg = bc.BenchConfig(predictor=[spec, str(spots_ckpt)])
    numb = bc.make_controller(spec, cfg, seed=0)
    plain = bc.make_controller(str(spots_ckpt), cfg, seed=0)
    assert numb.predictor.anaesthetised and not plain.predictor.anaesthetised
    assert arms.label(spec) == "/".join(Path(spec).parts[-2:])
    with pytest.raises(ValueError, match=r"not a checkpoint directory .* optionally followed by "
                       r"\+anaesthetised"):  # fmt: skip
        arms.check_predictor(f"{tmp_path}/nothing+anaesthetised")


def test_an_episode_does_not_depend_on_the_global_torch_generator(spots_ckpt):
    # The belief samples its posterior from the predictor's own seeded generator: a benchmark
    # worker's episodes are the same whatever ran before them in the process.
    touch = _obs(_taxels(2.0, 1.0))
    cand = torch.rand(4, 3, 2) * 2 - 1
    out = []
    for global_seed in (0, 123):
        torch.manual_seed(global_seed)
        p = WorldModelPredictor(spots_ckpt, mode="fast", seed=7)
        p.reset(_Env(), _obs(_taxels()), {})
        for _ in range(3):
            p.observe(touch, {})
        out.append(p.rollout(cand)["object_pose"])
    torch.testing.assert_close(out[0], out[1], rtol=0, atol=0)
    p = WorldModelPredictor(spots_ckpt, mode="fast", seed=8)  # another seed: other samples
    p.reset(_Env(), _obs(_taxels()), {})
    for _ in range(3):
        p.observe(touch, {})
    assert not torch.equal(p.rollout(cand)["object_pose"], out[0])
