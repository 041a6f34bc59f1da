"""World models: shapes, learning, causality, recurrent state, KL, prior/posterior, predict."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from torch.utils.data import DataLoader

import worldmodel as wm
from worldmodel import checkpoint
from worldmodel.models.blocks import image_to_taxels, kl_gaussian, taxels_to_image
from worldmodel.models.config import PAPER_PARAM_COUNTS
from worldmodel.models.synthetic import SyntheticPushDataset

TINY = dict(
    nf=4,
    g_dim=16,
    rnn_size=16,
    z_dim=3,
    predictor_layers=2,
    posterior_layers=1,
    prior_layers=1,
    te_hidden=8,
    te_out=6,
    actp_hidden=12,
)
C, H = 2, 4


def tiny(name: str, **kw) -> wm.WorldModel:
    over = dict(TINY)
    if name == "actp":
        over.update(z_dim=0, posterior_layers=0, prior_layers=0, predictor_layers=1)
    over.update(kw)
    torch.manual_seed(0)
    return wm.make_model(name, "small", horizon=H, **over)


def batch(n: int = 3, seed: int = 0, T: int = C + H) -> dict[str, torch.Tensor]:
    ds = SyntheticPushDataset(n, T, T, seed=seed)
    return next(iter(DataLoader(ds, batch_size=n)))


@pytest.mark.parametrize("name", wm.MODEL_NAMES)
def test_shapes_dtypes_and_loss_terms(name):
    m = tiny(name)
    b = batch()
    loss, terms = m.loss(b)
    assert loss.dim() == 0 and torch.isfinite(loss)
    assert terms["loss"] == pytest.approx(float(loss.detach()))
    r = m.rollout(b)
    if m.predicts_images:
        assert r["image"].shape == (3, H, 3, 64, 64) and r["image"].dtype == torch.float32
        assert 0 <= r["image"].min() and r["image"].max() <= 1
        assert "scene_l1" in terms and "kl" in terms
    else:
        assert r["image"] is None and "scene_l1" not in terms
    if m.predicts_taxels:
        assert r["tactile"].shape == (3, H, 48) and r["tactile"].dtype == torch.float32
    else:
        assert r["tactile"] is None
    assert m.predicts_images == (name != "actp")
    assert m.predicts_taxels == (name in ("svtg", "spots", "spots_small", "spots_sop", "actp"))
    # a window longer than the training horizon (evaluation to 15 steps)
    r = m.rollout(batch(2, T=C + 7))
    assert (r["image"] if m.predicts_images else r["tactile"]).shape[1] == 7


@pytest.mark.parametrize("name", wm.MODEL_NAMES)
def test_overfits_one_small_batch(name):
    m = tiny(name)
    b = batch(2, T=C + 1)
    opt = torch.optim.Adam(m.parameters(), lr=5e-3)
    first = None
    for _ in range(15):
        loss, _ = m.loss(b)
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(m.loss(b)[0].detach()) < 0.75 * first


@pytest.mark.parametrize("name", ["svg", "svg_te", "svtg", "spots", "spots_sop", "actp"])
def test_no_future_leak(name):
    m = tiny(name).eval()
    b = batch(2)
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    base = m.rollout(b, generator=g())
    key = "image" if m.predicts_images else "tactile"
    # frames after the context never reach the prediction (only their poses do)
    b2 = {k: v.clone() for k, v in b.items()}
    b2["image"][:, C:] = torch.rand_like(b2["image"][:, C:])
    b2["tactile"][:, C:] = torch.rand_like(b2["tactile"][:, C:])
    assert torch.equal(m.rollout(b2, generator=g())[key], base[key])
    # the pose planned for frame C+2 changes frames C+2.. but not C, C+1
    b3 = {k: v.clone() for k, v in b.items()}
    b3["pose"][:, C + 2 :] += 0.5
    r3 = m.rollout(b3, generator=g())[key]
    assert torch.equal(r3[:, :2], base[key][:, :2])
    assert not torch.equal(r3[:, 2:], base[key][:, 2:])


@pytest.mark.parametrize("name", ["svg", "spots", "actp"])
def test_recurrent_state_persists_within_and_resets_between_sequences(name):
    m = tiny(name).eval()
    b = batch(2)
    g = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    key = "image" if m.predicts_images else "tactile"
    base = m.rollout(b, generator=g())[key]
    # frame 0 reaches the prediction of frame C (input frame C-1) only through the state
    b2 = {k: v.clone() for k, v in b.items()}
    b2["image"][:, 0] = 1.0 - b2["image"][:, 0]
    b2["tactile"][:, 0] = -b2["tactile"][:, 0] + 0.3
    b2["pose"][:, 0] += 0.3
    assert not torch.equal(m.rollout(b2, generator=g())[key][:, 0], base[:, 0])
    # a new sequence starts from a fresh state: running another batch first changes nothing
    m.rollout(batch(2, seed=9), generator=g())
    assert torch.equal(m.rollout(b, generator=g())[key], base)
    # nor does the batch it sits in (eval mode: no batch statistics)
    one = {k: v[:1] for k, v in b.items()}
    if name == "actp":
        assert torch.allclose(m.rollout(one)[key], base[:1], atol=1e-6)


def test_kl_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    mq, lq, mp, lp = (torch.randn(5, 7, generator=g) for _ in range(4))
    ref = torch.distributions.kl_divergence(
        torch.distributions.Normal(mq, (0.5 * lq).exp()),
        torch.distributions.Normal(mp, (0.5 * lp).exp()),
    ).sum(-1)
    assert torch.allclose(kl_gaussian(mq, lq, mp, lp), ref, atol=1e-5)
    assert torch.allclose(kl_gaussian(mq, lq, mq, lq), torch.zeros(5), atol=1e-6)


def test_posterior_in_training_prior_at_test_time():
    m = tiny("spots")
    calls = {"posterior": 0, "prior": 0}
    for part in ("posterior", "prior"):
        mod = getattr(m, part)
        orig = mod.step_gauss

        def wrapped(*a, _orig=orig, _part=part, **k):
            calls[_part] += 1
            return _orig(*a, **k)

        mod.step_gauss = wrapped
    b = batch(2)
    m.loss(b)
    assert calls["posterior"] == C + H - 1 and calls["prior"] == C + H - 1
    calls.update(posterior=0, prior=0)
    ctx = {"image": b["image"][0, :C], "tactile": b["tactile"][0, :C], "pose": b["pose"][0, :C]}
    m.predict(ctx, b["pose"][:, C:])
    assert calls["posterior"] == 0 and calls["prior"] == C + H - 1
    # the posterior sees the target frames: in training mode future frames matter. Asserted on
    # the gradient (exactly 0 where they are not used): this untrained model's images move by
    # one ulp at most when the target frames change, and by 0 under some CPU kernels.
    m.eval()
    for mode in ("posterior", "prior"):
        img = b["image"].clone().requires_grad_()
        g = torch.Generator().manual_seed(1)
        m.rollout({**b, "image": img}, mode=mode, generator=g)["image"].sum().backward()
        assert (img.grad[:, C:].abs().max() > 0) == (mode == "posterior"), mode


def _ctx(b, i=0):
    return {"image": b["image"][i, :C], "tactile": b["tactile"][i, :C], "pose": b["pose"][i, :C]}


@pytest.mark.parametrize("name", wm.MODEL_NAMES)
@pytest.mark.parametrize("decode", [True, False])
def test_predict_shapes_modes_and_seeding(name, decode):
    m = tiny(name)
    b = batch(1)
    ctx = _ctx(b)
    if name == "actp":
        ctx["image"] = None
    if name == "svg":
        ctx["tactile"] = None  # vision-only models need no taxels
    fut = torch.rand(5, H, 7, generator=torch.Generator().manual_seed(0))
    out = m.predict(
        ctx, fut, n_samples=2, generator=torch.Generator().manual_seed(0), decode=decode
    )
    assert m.training  # mode restored
    if m.predicts_images and decode:
        assert out["image"].shape == (10, H, 3, 64, 64)
    else:
        assert out["image"] is None
    if m.predicts_taxels and (decode or name != "svtg"):
        assert out["tactile"].shape == (10, H, 48)
    else:
        assert out["tactile"] is None
    assert out["object_pose"] is None  # readout never trained
    again = m.predict(
        ctx, fut, n_samples=2, generator=torch.Generator().manual_seed(0), decode=decode
    )
    for k, v in out.items():
        assert (v is None and again[k] is None) or torch.equal(v, again[k])


@pytest.mark.parametrize("name", ["svg_te", "spots", "svtg", "actp"])
def test_predict_equals_rollout_of_explicit_batch(name, monkeypatch):
    # with zero latent noise (prior mean), batched candidates sharing one context must give
    # exactly what a rollout over K explicit windows gives
    m = tiny(name).eval()
    monkeypatch.setattr(
        m, "_randn", lambda B, g, dev, dt: torch.zeros(B, m.config.z_dim, device=dev, dtype=dt)
    )
    b = batch(1)
    K = 4
    fut = torch.rand(K, H, 7, generator=torch.Generator().manual_seed(2))
    out = m.predict(_ctx(b), fut)
    explicit = {k: v[:1].repeat(K, *([1] * (v.dim() - 1))) for k, v in b.items()}
    explicit["pose"] = torch.cat([explicit["pose"][:, :C], fut], 1)
    r = m.rollout(explicit)
    key = "image" if m.predicts_images else "tactile"
    assert torch.allclose(out[key], r[key], atol=1e-5)


def test_latent_mode_and_pose_readout_after_training():
    m = tiny("spots")
    b = batch(4)
    no_pose = {k: v for k, v in b.items() if k != "object_pose"}
    assert "pose" not in m.loss(no_pose)[1] and not m.predicts_object_pose
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    for _ in range(3):
        loss, terms = m.loss(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert "pose" in terms and "latent" in terms and m.predicts_object_pose
    out = m.predict(_ctx(b), b["pose"][:, C:], decode=False)
    assert out["object_pose"].shape == (4, H, 3) and out["image"] is None
    assert out["tactile"].shape == (4, H, 48)
    # the latent rollout's first step equals the pixel rollout's (both read the true frame)
    px = m.predict(_ctx(b), b["pose"][:, C:], generator=torch.Generator().manual_seed(0))
    lt = m.predict(
        _ctx(b), b["pose"][:, C:], generator=torch.Generator().manual_seed(0), decode=False
    )
    assert torch.allclose(px["tactile"][:, 0], lt["tactile"][:, 0], atol=1e-6)
    assert torch.allclose(px["object_pose"][:, 0], lt["object_pose"][:, 0], atol=1e-6)


def test_predict_rejects_bad_inputs():
    m = tiny("spots")
    b = batch(1)
    with pytest.raises(ValueError, match="future_poses"):
        m.predict(_ctx(b), torch.rand(3, 7))
    with pytest.raises(ValueError, match="needs context\\['tactile'\\]"):
        m.predict({**_ctx(b), "tactile": None}, torch.rand(3, H, 7))
    with pytest.raises(ValueError, match="n_samples"):
        m.predict(_ctx(b), torch.rand(3, H, 7), n_samples=0)
    with pytest.raises(ValueError, match=r"context\['pose'\]"):
        m.predict({**_ctx(b), "pose": torch.rand(3, 7)}, torch.rand(3, H, 7))


def test_config_validation_messages():
    with pytest.raises(ValueError, match="unknown model 'vae'"):
        wm.make_model("vae")
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        wm.make_model("svg", preset="huge")
    with pytest.raises(ValueError, match="g_dim=0"):
        wm.make_model("svg", g_dim=0)
    with pytest.raises(ValueError, match="norm='layer'"):
        wm.model_config("svg", norm="layer")
    with pytest.raises(ValueError, match="unknown ModelConfig overrides"):
        wm.make_model("svg", gdim=3)
    with pytest.raises(ValueError, match="deterministic"):
        wm.ModelConfig(name="actp", scene=False, tactile_pipeline=True, stochastic=True)
    cfg = wm.model_config("spots", "small")
    assert wm.ModelConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize("name", list(PAPER_PARAM_COUNTS))
def test_paper_parameter_counts(name):
    with torch.device("meta"):
        m = wm.make_model(name, "paper")
    n = wm.count_parameters(m)
    assert abs(n - PAPER_PARAM_COUNTS[name]) / PAPER_PARAM_COUNTS[name] < 2e-4, n


def test_svtg_taxel_image_round_trip():
    t = torch.rand(6, 48) * 2 - 1
    img = taxels_to_image(t)
    assert img.shape == (6, 3, 64, 64)
    assert torch.allclose(image_to_taxels(img), t, atol=1e-5)


@pytest.mark.parametrize("name", ["svg", "spots", "actp"])
def test_shipped_checkpoint_weights_are_exactly_the_models_state(name):
    """The shipped checkpoints' tensors are the state dict of the model their config builds:
    the same keys and shapes (a renamed or re-ordered submodule would break them), loaded
    strictly and bit for bit."""
    d = Path(__file__).resolve().parents[1] / "checkpoints" / name
    tensors = load_file(str(d / "model.safetensors"))
    meta = checkpoint.read_meta(d)
    fresh = wm.WorldModel(wm.ModelConfig.from_dict(meta["model_config"]))
    own = fresh.state_dict()
    assert sorted(own) == sorted(tensors)
    assert {k: tuple(v.shape) for k, v in own.items()} == {
        k: tuple(v.shape) for k, v in tensors.items()
    }
    result = fresh.load_state_dict(tensors, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    model, _, _ = checkpoint.load(d)
    for k, v in model.state_dict().items():
        assert v.dtype == tensors[k].dtype and torch.equal(v, tensors[k]), k
    assert model.predicts_pose_change  # the trained-flag buffers came from the file too
