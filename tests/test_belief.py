"""Belief-state API of the world models: observe (one filtering step per control step) and
imagine (K candidates from one belief, common random numbers), and the control objective."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import worldmodel as wm
from worldmodel.models import ModelConfig, WorldModel

TINY = dict(nf=4, g_dim=12, rnn_size=12, z_dim=3, predictor_layers=1, posterior_layers=1,
            prior_layers=1, actp_hidden=10, te_hidden=8, te_out=5, horizon=3)  # fmt: skip


def tiny(name: str, **kw) -> WorldModel:
    torch.manual_seed(0)
    return wm.make_model(name, "small", **{**TINY, **kw}).eval()


def episode(T: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "image": torch.rand(T, 3, 64, 64, generator=g),
        "tactile": torch.rand(T, 48, generator=g) * 2 - 1,
        "pose": torch.rand(T, 7, generator=g),
    }


def observe_all(m: WorldModel, ep, frames, latent="posterior", generator=None):
    st = m.initial_state(1)
    for t in frames:
        obs = {k: v[t] for k, v in ep.items()}
        st = m.observe(st, obs, latent=latent, generator=generator)
    return st


@pytest.mark.parametrize("name", ["svg", "svg_te", "svtg", "spots", "actp"])
@pytest.mark.parametrize("decode", [True, False])
@pytest.mark.parametrize("step_input", [0.0, 50.0])
def test_observe_then_imagine_equals_predict_from_the_same_context(name, decode, step_input):
    m = tiny(name, step_input=step_input)
    if decode is False and not m.config.scene:
        pytest.skip("ACTP has no latent mode")
    c = m.context
    ep = episode(c)
    fut = torch.rand(1, 4, 7, generator=torch.Generator().manual_seed(5))
    ctx = {"image": ep["image"] if m.config.scene else None, "tactile": ep["tactile"],
           "pose": ep["pose"]}  # fmt: skip
    ref = m.predict(ctx, fut, generator=torch.Generator().manual_seed(3), decode=decode)
    gen = torch.Generator().manual_seed(3)
    st = observe_all(m, ep, range(c), latent="prior", generator=gen)
    out = m.imagine(st, fut.expand(3, -1, -1), decode=decode, generator=gen)
    for k in ("image", "tactile"):
        if ref[k] is None:
            assert out[k] is None
            continue
        assert out[k].shape == (3, *ref[k].shape[1:]) and out[k].dtype == torch.float32
        torch.testing.assert_close(out[k], ref[k].expand_as(out[k]), atol=1e-6, rtol=0)


def test_identical_candidates_get_identical_predictions_and_samples_differ():
    m = tiny("spots", pose_readout=True)
    m.pose_readout_trained.fill_(True)
    st = observe_all(m, episode(3), range(3))
    one = torch.rand(1, 5, 7, generator=torch.Generator().manual_seed(1))
    other = torch.rand(1, 5, 7, generator=torch.Generator().manual_seed(2))
    fut = torch.cat([one, other, one, one])
    out = m.imagine(st, fut, n_samples=2, generator=torch.Generator().manual_seed(0))
    # rows k * n + s: candidates 0, 2, 3 are the same sequence
    for k in ("tactile", "object_pose", "g"):
        x = out[k].reshape(4, 2, *out[k].shape[1:])
        assert torch.equal(x[0], x[2]) and torch.equal(x[0], x[3]), k
        assert not torch.equal(x[0, 0], x[0, 1]), k  # the two draws differ
        assert not torch.equal(x[0], x[1]), k  # another candidate differs
    assert out["object_pose"].shape == (8, 5, 3) and out["g"].shape == (8, 5, 12)
    assert out["image"] is None and out["pose_change"] is None


def test_the_belief_is_carried_beyond_the_context():
    m = tiny("spots")
    ep = episode(8)
    fut = torch.rand(2, 3, 7, generator=torch.Generator().manual_seed(1))
    long = observe_all(m, ep, range(8))
    fresh = observe_all(m, ep, range(6, 8))
    assert long["t"] == 8 and fresh["t"] == 2
    a = m.imagine(long, fut, generator=torch.Generator().manual_seed(0))
    b = m.imagine(fresh, fut, generator=torch.Generator().manual_seed(0))
    assert (a["tactile"] - b["tactile"]).abs().max() > 1e-4
    # same history -> same belief -> same prediction (the state is not mutated by imagine)
    c = m.imagine(long, fut, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a["tactile"], c["tactile"])


@pytest.mark.parametrize("step_input", [0.0, 50.0])
def test_filtering_agrees_with_the_teacher_forced_rollout_on_the_first_predicted_frame(step_input):
    m = tiny("spots", step_input=step_input)
    c = m.context
    ep = episode(c + 1)
    batch = {k: v[None] for k, v in ep.items()}
    r = m.rollout(batch, mode="posterior", generator=torch.Generator().manual_seed(4))
    gen = torch.Generator().manual_seed(4)
    st = m.initial_state(1)
    with torch.no_grad():
        for t in range(c + 1):
            enc = m._encode(ep["image"][t : t + 1], None)
            st, o = m._observe_step(st, enc, ep["tactile"][t : t + 1], ep["pose"][t : t + 1],
                                    "posterior", gen, decode=True)  # fmt: skip
    torch.testing.assert_close(o["full"][:, :3], r["image"][:, 0], atol=1e-6, rtol=0)
    torch.testing.assert_close(o["tactile"], r["tactile"][:, 0], atol=1e-6, rtol=0)
    kl = wm.models.blocks.kl_gaussian(o["mu_q"], o["lv_q"], o["mu_p"], o["lv_p"])
    torch.testing.assert_close(kl, r["kl"][:, 0], atol=1e-6, rtol=0)


@pytest.mark.parametrize("step_input", [0.0, 50.0])
def test_taxel_jacobian_matches_finite_differences(step_input):
    m = tiny("spots", step_input=step_input)
    st = observe_all(m, episode(3), range(3))
    fut = torch.rand(4, 2, 7, generator=torch.Generator().manual_seed(1))
    out = m.imagine(st, fut, generator=torch.Generator().manual_seed(0), taxel_jacobian=True)
    assert out["tactile_jacobian"].shape == (4, 48, 2)
    eps = 1e-3
    for a in range(2):
        hi, lo = fut.clone(), fut.clone()
        hi[:, 0, a] += eps
        lo[:, 0, a] -= eps
        th = m.imagine(st, hi, generator=torch.Generator().manual_seed(0))["tactile"][:, 0]
        tl = m.imagine(st, lo, generator=torch.Generator().manual_seed(0))["tactile"][:, 0]
        fd = (th - tl) / (2 * eps)
        torch.testing.assert_close(out["tactile_jacobian"][..., a], fd, atol=2e-3, rtol=2e-2)
    assert float(out["tactile_jacobian"].abs().max()) > 1e-3  # not trivially zero
    with pytest.raises(ValueError, match="taxel_jacobian needs a tactile pipeline; model 'svg'"):
        s = tiny("svg")
        s.imagine(observe_all(s, episode(2), range(2)), fut, taxel_jacobian=True)


def test_decode_latents_uses_the_last_observed_frame():
    m = tiny("svg")
    st = observe_all(m, episode(3), range(3))
    out = m.imagine(st, torch.rand(2, 3, 7), generator=torch.Generator().manual_seed(0))
    img = m.decode_latents(st, out["g"][:1])
    assert img.shape == (1, 3, 3, 64, 64) and 0 <= float(img.min()) <= float(img.max()) <= 1
    ref = m.decoder(out["g"][0, :1], st["skips"])[:, :3]
    torch.testing.assert_close(img[0, :1], ref.detach(), atol=1e-6, rtol=0)


def test_belief_errors_are_one_line_and_name_the_value():
    m = tiny("spots")
    with pytest.raises(ValueError, match="no observation yet"):
        m.imagine(m.initial_state(1), torch.rand(2, 3, 7))
    with pytest.raises(ValueError, match=r"batch=0; must be an int >= 1"):
        m.initial_state(0)
    st = m.initial_state(1)
    with pytest.raises(ValueError, match=r"latent='mean'; allowed: 'posterior', 'prior'"):
        m.observe(st, {k: v[0] for k, v in episode(1).items()}, latent="mean")
    with pytest.raises(ValueError, match=r"obs\['tactile'\] must be \(1, 48\); got \(1, 47\)"):
        m.observe(st, {"image": torch.rand(3, 64, 64), "tactile": torch.rand(1, 47),
                       "pose": torch.rand(7)})  # fmt: skip
    with pytest.raises(ValueError, match=r"needs obs\['image'\]"):
        m.observe(st, {"tactile": torch.rand(48), "pose": torch.rand(7)})
    st = observe_all(m, episode(2), range(2))
    with pytest.raises(ValueError, match=r"future_poses must be \(K, H, 7\); got \(2, 7\)"):
        m.imagine(st, torch.rand(2, 7))
    with pytest.raises(ValueError, match="n_samples=0"):
        m.imagine(st, torch.rand(2, 3, 7), n_samples=0)


def test_skips_from_the_last_observed_frame():
    cur = tiny("svg")
    last = WorldModel(dataclasses.replace(cur.config, skips="last_observed")).eval()
    last.load_state_dict(cur.state_dict())
    ctx = {k: v for k, v in episode(2).items()}
    fut = torch.rand(1, 3, 7, generator=torch.Generator().manual_seed(2))
    a = cur.predict(ctx, fut, generator=torch.Generator().manual_seed(0))["image"]
    b = last.predict(ctx, fut, generator=torch.Generator().manual_seed(0))["image"]
    # the first predicted frame's input is the last observed frame: the same skips
    torch.testing.assert_close(a[:, 0], b[:, 0], atol=0, rtol=0)
    assert (a[:, 1:] - b[:, 1:]).abs().max() > 1e-5
    with pytest.raises(ValueError, match="skips='input'; allowed: 'current', 'last_observed'"):
        dataclasses.replace(cur.config, skips="input")


def test_old_configs_load_with_todays_behaviour():
    old = wm.model_config("spots", "small").to_dict()
    for k in ("objective", "overshoot", "skips", "free_bits", "kl_balance", "delta_readout",
              "delta_weight"):  # fmt: skip
        old.pop(k)
    cfg = ModelConfig.from_dict(old)
    assert (cfg.objective, cfg.skips, cfg.free_bits, cfg.kl_balance, cfg.delta_readout) == (
        "paper", "current", 0.0, 0.0, False)  # fmt: skip
    keys = set(WorldModel(cfg).state_dict())
    assert not any(k.startswith("delta") for k in keys)
    with pytest.raises(ValueError, match="objective='rl'; allowed: 'paper', 'control'"):
        wm.model_config("svg", objective="rl")
    with pytest.raises(ValueError, match=r"kl_balance=1.0; must be 0 \(off\) or in \(0, 1\)"):
        wm.model_config("svg", kl_balance=1.0)


def control_batch(B=3, T=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "image": torch.rand(B, T, 3, 64, 64, generator=g),
        "tactile": torch.rand(B, T, 48, generator=g) * 2 - 1,
        "pose": torch.rand(B, T, 7, generator=g),
        "object_pose": torch.rand(B, T, 3, generator=g) * 0.1,
    }


@pytest.mark.parametrize("name", ["spots", "svg", "actp", "svtg"])
def test_control_loss_trains_every_head(name):
    m = tiny(name, objective="control", overshoot=3, delta_readout=True).train()
    torch.manual_seed(1)
    loss, terms = m.loss(control_batch())
    assert torch.isfinite(loss) and 2 <= terms["t0"] <= 5
    loss.backward()
    assert "pose_change" in terms and m.predicts_pose_change
    assert m.delta_head.net[0].weight.grad.abs().sum() > 0
    if m.config.scene:
        assert {"scene_l1", "latent", "kl"} <= set(terms)
    if m.config.tactile_pipeline:
        assert "tactile" in terms
    with pytest.raises(ValueError, match=r"needs trials of T >= context \+ overshoot = 5"):
        m.loss(control_batch(T=4))


def test_free_bits_and_kl_balancing():
    m = tiny("svg", free_bits=2.0)
    mu_q, lv_q = torch.zeros(2, 3, 3), torch.zeros(2, 3, 3)
    mu_p, lv_p = torch.full((2, 3, 3), 0.5), torch.zeros(2, 3, 3)
    loss, plain = m._kl_terms(mu_q, lv_q, mu_p, lv_p)
    assert float(plain) == pytest.approx(3 * 0.125) and float(loss) == 2.0  # below the floor
    b = tiny("svg", kl_balance=0.8)
    mq, mp = mu_q.clone().requires_grad_(), mu_p.clone().requires_grad_()
    loss, plain = b._kl_terms(mq, lv_q, mp, lv_p)
    # the same value as the plain KL, with its gradient split 0.8 / 0.2
    assert float(loss.detach()) == pytest.approx(float(plain.detach()))
    loss.backward()
    gq, gp = mq.grad.abs().sum(), mp.grad.abs().sum()
    assert float(gp / gq) == pytest.approx(0.8 / 0.2)


def test_rollout_belief_is_observe_then_imagine_per_row():
    m = tiny("spots")
    eps = [episode(6, seed=s) for s in range(2)]
    batch = {k: torch.stack([e[k] for e in eps]) for k in eps[0]}
    r = m.rollout_belief(batch, observed=3, generator=torch.Generator().manual_seed(7))
    assert r["tactile"].shape == (2, 3, 48) and r["image"] is None
    one = {k: v[:1] for k, v in batch.items()}
    r1 = m.rollout_belief(one, observed=3, generator=torch.Generator().manual_seed(7))
    gen = torch.Generator().manual_seed(7)
    st = observe_all(m, eps[0], range(3), generator=gen)
    ref = m.imagine(st, eps[0]["pose"][None, 3:], generator=gen)
    torch.testing.assert_close(r1["tactile"], ref["tactile"], atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match=r"observed=6; must be an int in \[1, 5\]"):
        m.rollout_belief(batch, observed=6)


def test_paper_objective_trains_the_delta_readout_on_the_horizon():
    m = tiny("spots", delta_readout=True).train()
    b = control_batch(T=m.context + m.horizon)
    loss, terms = m.loss(b)
    loss.backward()
    assert "pose_change" in terms and m.predicts_pose_change
    assert m.delta_head.net[0].weight.grad.abs().sum() > 0
    r = m.rollout(b, mode="prior")
    assert r["pose_change"].shape == (3, m.horizon, 3)
    # zero head -> zero change -> the loss is the squared true change since frame c - 1
    with torch.no_grad():
        m.delta_head.net[-1].weight.zero_()
        m.delta_head.net[-1].bias.zero_()
    d = b["object_pose"][:, m.context :] - b["object_pose"][:, m.context - 1 : m.context]
    want = torch.cat([d[..., :2] / m.config.pose_scale, d[..., 2:]], -1).pow(2).mean()
    _, terms = m.loss(b)
    assert terms["pose_change"] == pytest.approx(float(want), rel=1e-5)


@pytest.mark.parametrize(
    ("source", "reads_scene", "reads_touch"),
    [("all", True, True), ("scene", True, False), ("tactile", False, True)],
)
def test_delta_source_picks_the_states_the_readout_reads(source, reads_scene, reads_touch):
    m = tiny("spots", delta_readout=True, delta_source=source)
    c = m.config
    assert m.delta_head.net[0].in_features == c.rnn_size * reads_scene + c.actp_hidden * reads_touch
    st = observe_all(m, episode(4), range(3))

    def readout(s):
        with torch.no_grad():
            return m.delta_head(m._delta_features(s, torch.zeros(1, m.sa_dim)))

    def shifted(key, layer):  # the state with one LSTM layer's output moved
        layers = list(st[key])
        h, cell = layers[layer]
        layers[layer] = (h + 0.5, cell)
        return {**st, key: layers}

    base = readout(st)
    assert (not torch.equal(readout(shifted("pred", -1)), base)) == reads_scene
    assert (not torch.equal(readout(shifted("actp", 1)), base)) == reads_touch


def test_delta_source_is_validated():
    with pytest.raises(ValueError, match=r"delta_source='pixels'; allowed: 'all', 'scene'"):
        ModelConfig(delta_source="pixels")
    with pytest.raises(ValueError, match=r"delta_source='tactile' needs tactile_pipeline=True"):
        wm.make_model("svg", "small", delta_readout=True, delta_source="tactile")
    with pytest.raises(ValueError, match=r"delta_source='scene' needs scene=True"):
        wm.make_model("actp", "small", delta_readout=True, delta_source="scene")


def test_step_input_feeds_the_fingertip_step_from_the_last_observed_pose():
    off, on = tiny("spots"), tiny("spots", step_input=50.0)
    assert on.sa_dim == off.sa_dim + 2 == 2 * 7 + 2
    assert on.predictor.embed.in_features == off.predictor.embed.in_features + 2
    p0, prev, cur = (
        torch.rand(2, 7, generator=torch.Generator().manual_seed(s)) for s in (1, 2, 3)
    )
    sa = on._action(p0, prev, cur)
    torch.testing.assert_close(sa, torch.cat([p0, cur, 50.0 * (cur[:, :2] - prev[:, :2])], 1))
    torch.testing.assert_close(off._action(p0, prev, cur), torch.cat([p0, cur], 1))
    fut = torch.rand(2, 3, 7, generator=torch.Generator().manual_seed(4))
    for m, reads_step in ((on, True), (off, False)):
        st = observe_all(m, episode(3), range(3))
        moved = {**st, "pose": st["pose"] + torch.tensor([0.01, -0.01, 0, 0, 0, 0, 0])}
        a = m.imagine(st, fut, generator=torch.Generator().manual_seed(0))["tactile"]
        b = m.imagine(moved, fut, generator=torch.Generator().manual_seed(0))["tactile"]
        assert (not torch.equal(a[:, 0], b[:, 0])) == reads_step
    with pytest.raises(ValueError, match=r"step_input=-1.0; must be >= 0"):
        ModelConfig(step_input=-1.0)


def test_delta_reads_step_feeds_the_fingertip_step_to_the_pose_change_head():
    m = tiny("spots", delta_readout=True, step_input=50.0, delta_reads_step=True)
    c = m.config
    assert m.delta_head.net[0].in_features == c.rnn_size + c.actp_hidden + 2
    st = observe_all(m, episode(3), range(3))
    sa = torch.rand(1, m.sa_dim, generator=torch.Generator().manual_seed(0))
    feats = m._delta_features(st, sa)
    torch.testing.assert_close(feats[:, -2:], sa[:, -2:])
    # candidates that differ only in the step taken get different increments at step 1
    m.delta_readout_trained.fill_(True)
    fut = torch.rand(1, 2, 7, generator=torch.Generator().manual_seed(1)).repeat(2, 1, 1)
    moved = {**st, "pose": torch.cat([st["pose"][:, :2] + 0.01, st["pose"][:, 2:]], 1)}
    a = m.imagine(st, fut, generator=torch.Generator().manual_seed(0))["pose_change"]
    b = m.imagine(moved, fut, generator=torch.Generator().manual_seed(0))["pose_change"]
    assert not torch.equal(a[:, 0], b[:, 0])
    with pytest.raises(ValueError, match=r"delta_reads_step=True needs delta_readout=True and "
                       r"step_input > 0; got delta_readout=True, step_input=0.0"):  # fmt: skip
        ModelConfig(delta_readout=True, delta_reads_step=True)


@pytest.mark.parametrize("name", ["svg", "svtg", "spots", "actp"])
def test_a_predicted_frame_step_continues_the_models_own_rollout(name):
    """observe(frame="predicted") takes the model's prediction of the frame as its encoding:
    fed the taxels it predicted, the belief then imagines exactly the rest of imagine's
    rollout from the belief before (the same prior draws), and no image is read."""
    m = tiny(name, step_input=50.0)
    ep = episode(m.context + 1)
    st = observe_all(m, ep, range(m.context))
    fut = torch.rand(1, 2, 7, generator=torch.Generator().manual_seed(5))
    whole = m.imagine(st, fut, generator=torch.Generator().manual_seed(7))
    gen = torch.Generator().manual_seed(7)
    obs = {
        "image": None,
        "pose": fut[0, 0],
        "tactile": whole["tactile"][0, 0] if whole["tactile"] is not None else ep["tactile"][0],
    }
    unseen = m.observe(st, obs, generator=gen, frame="predicted")
    assert unseen["t"] == st["t"] + 1 and torch.equal(unseen["pose"], fut[:, 0])
    rest = m.imagine(unseen, fut[:, 1:], generator=gen)
    for k in ("g", "tactile"):
        if whole[k] is None:
            assert rest[k] is None
            continue
        torch.testing.assert_close(rest[k][:, 0], whole[k][:, 1], rtol=1e-5, atol=1e-6)
    if m.config.scene:
        torch.testing.assert_close(unseen["h"], whole["g"][:, 0], rtol=1e-5, atol=1e-6)
        assert unseen["skips"] is st["skips"]  # the decoder's skips: the last seen frame's
    with pytest.raises(ValueError, match="frame='seen'; allowed: 'observed', 'predicted'"):
        m.observe(st, obs, frame="seen")
    with pytest.raises(ValueError, match="no observation yet"):
        m.observe(m.initial_state(1), obs, frame="predicted")
