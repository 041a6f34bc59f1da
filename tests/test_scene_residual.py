"""``scene_output`` "residual" / "masked": the decoder starts from a copy of its base frame."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import worldmodel as wm
from worldmodel import checkpoint as ckpt
from worldmodel.models import ModelConfig, WorldModel
from worldmodel.models.blocks import MASK_INIT_LOGIT, Decoder, Encoder

TINY = dict(nf=4, g_dim=12, rnn_size=12, z_dim=3, predictor_layers=1, posterior_layers=1,
            prior_layers=1, actp_hidden=10, te_hidden=8, te_out=5, horizon=3)  # fmt: skip


def tiny(name: str, **kw) -> WorldModel:
    torch.manual_seed(0)
    return wm.make_model(name, "small", **{**TINY, "scene_output": "residual", **kw}).eval()


# an untrained masked decoder copies sigmoid(5) of the base: within 1 - 0.993 of it
COPY_TOL = {"residual": 0.0, "masked": 1 - torch.sigmoid(torch.tensor(MASK_INIT_LOGIT)).item()}


def context(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "image": torch.rand(2, 3, 64, 64, generator=g),
        "tactile": torch.rand(2, 48, generator=g) * 2 - 1,
        "pose": torch.rand(2, 7, generator=g),
    }


def observe(m: WorldModel, ctx):
    st = m.initial_state(1)
    for t in range(2):
        st = m.observe(st, {k: v[t] for k, v in ctx.items()})
    return st


@pytest.mark.parametrize("name", ["svg", "spots", "svtg"])
@pytest.mark.parametrize("skips", ["current", "last_observed"])
@pytest.mark.parametrize("output", ["residual", "masked"])
def test_an_untrained_model_is_last_frame_persistence(name, skips, output):
    m = tiny(name, skips=skips, scene_output=output)
    tol = COPY_TOL[output]
    ctx = context()
    last = ctx["image"][1]
    fut = torch.rand(1, 4, 7, generator=torch.Generator().manual_seed(1))
    img = m.predict(ctx, fut, generator=torch.Generator().manual_seed(0))["image"]
    assert img.shape == (1, 4, 3, 64, 64)
    torch.testing.assert_close(img[:, 0], last.expand_as(img[:, 0]), atol=tol, rtol=0)
    # a masked copy leaks tol a step; with skips="current" the base is the previous output
    torch.testing.assert_close(img, last.expand_as(img), atol=4 * tol, rtol=0)
    st = observe(m, ctx)
    assert len(st["skips"]) == 5 and torch.equal(st["skips"][4][0, :3], last)
    out = m.imagine(st, fut.expand(3, -1, -1), decode=True)
    torch.testing.assert_close(out["image"], last.expand_as(out["image"]), atol=4 * tol, rtol=0)
    lat = m.imagine(st, fut.expand(3, -1, -1))
    dec = m.decode_latents(st, lat["g"][:2])
    torch.testing.assert_close(dec, last.expand_as(dec), atol=tol, rtol=0)
    # an absolute decoder with the same init draws is nothing like the last frame
    ab = wm.make_model(name, "small", **{**TINY, "skips": skips})
    assert (ab.predict(ctx, fut)["image"] - last).abs().mean() > 0.1


def test_the_residual_is_added_to_the_base_frame_and_clamped():
    torch.manual_seed(0)
    enc, dec = Encoder(3, 8, 4, "none", keep_input=True), Decoder(3, 8, 4, "none", "residual")
    base = torch.rand(2, 3, 64, 64)
    h, skips = enc(base)
    assert len(skips) == 5 and skips[4] is base
    with torch.no_grad():
        dec.out[0].weight.normal_(0, 1.0)  # large changes, so the clamp is reached
        dec.out[0].bias.fill_(0.3)
    y = dec(h, skips)
    change = dec.out(torch.cat([_up_to_last(dec, h, skips), skips[0]], 1))
    torch.testing.assert_close(y, (base + change).clamp(0, 1), atol=0, rtol=0)
    y, change = y.detach(), change.detach()
    assert float(y.min()) >= 0 and float(y.max()) == 1.0  # clamped where base + change > 1
    assert float(change.abs().max()) <= 1 and float(change.min()) < -0.2  # Tanh, both signs
    with pytest.raises(
        ValueError, match=r"a residual decoder needs the base frame as a fifth skip .* got 4 skips"
    ):
        dec(h, skips[:4])


def test_the_masked_decoder_composites_colour_and_base_by_its_mask():
    torch.manual_seed(0)
    enc, dec = Encoder(3, 8, 4, "none", keep_input=True), Decoder(3, 8, 4, "none", "masked")
    assert dec.out[0].out_channels == 4  # three colours and the mask
    base = torch.rand(2, 3, 64, 64)
    h, skips = enc(base)
    with torch.no_grad():
        dec.out[0].weight.normal_(0, 1.0)
        y = dec(h, skips)
        raw = dec.out(torch.cat([_up_to_last(dec, h, skips), skips[0]], 1))
    m, colour = raw[:, 3:].sigmoid(), raw[:, :3].sigmoid()
    torch.testing.assert_close(y, m * base + (1 - m) * colour, atol=1e-6, rtol=0)
    assert float(m.min()) < 0.5 < float(m.max())  # the mask both copies and paints
    assert 0 <= float(y.min()) and float(y.max()) <= 1
    with pytest.raises(
        ValueError, match=r"output='add'; allowed: .'absolute', 'residual', 'masked'."
    ):
        Decoder(3, 8, 4, "none", "add")


def _up_to_last(dec: Decoder, h: torch.Tensor, skips) -> torch.Tensor:
    x = dec.inp(h[:, :, None, None])
    for block, skip in zip(dec.blocks, (skips[3], skips[2], skips[1]), strict=True):
        x = block(torch.cat([x, skip], 1))
    return x


@pytest.mark.parametrize("name", ["svg", "spots"])
def test_the_control_loss_trains_the_residual_decoder_below_persistence(name):
    m = tiny(name, objective="control", overshoot=3, delta_readout=True).train()
    g = torch.Generator().manual_seed(0)
    base = torch.rand(1, 1, 3, 64, 64, generator=g) * 0.5
    frames = (base + 0.02 * torch.arange(8.0)[None, :, None, None, None]).expand(2, -1, -1, -1, -1)
    batch = {"image": frames, "tactile": torch.rand(2, 8, 48, generator=g) * 2 - 1,
             "pose": torch.rand(2, 8, 7, generator=g),
             "object_pose": torch.rand(2, 8, 3, generator=g) * 0.1}  # fmt: skip
    # the scene brightens by 0.02 a frame: persistence errs by 0.02 a step; the output
    # layer's bias alone can learn the change
    opt = torch.optim.Adam([m.decoder.out[0].bias], lr=2e-3)
    curve = []
    for step in range(25):
        torch.manual_seed(step)
        loss, terms = m.loss(batch)
        opt.zero_grad()
        loss.backward()
        if step == 0:
            assert m.decoder.out[0].weight.grad.abs().sum() > 0
        opt.step()
        curve.append(float(terms["scene_l1"]))
        if step == 0:  # untrained, it is persistence from the last observed frame: 0.02 on
            t0 = int(terms["t0"])  # each filtered frame, 0.02, 0.04, 0.06 open loop
            assert curve[0] == pytest.approx((0.02 * (t0 - 1) + 0.12) / (t0 + 2), abs=1e-6)
    assert curve[-1] < 0.005


def test_the_control_loss_trains_the_masked_decoders_mask_and_colours():
    m = tiny("svg", objective="control", overshoot=3, delta_readout=True, scene_output="masked")
    m.train()
    g = torch.Generator().manual_seed(0)
    frames = torch.rand(1, 1, 3, 64, 64, generator=g).expand(2, 8, -1, -1, -1).clone()
    frames[:, 4:, :, 16:32, 16:32] = 0.0  # a dark square appears at frame 4
    batch = {"image": frames, "tactile": torch.rand(2, 8, 48, generator=g) * 2 - 1,
             "pose": torch.rand(2, 8, 7, generator=g),
             "object_pose": torch.rand(2, 8, 3, generator=g) * 0.1}  # fmt: skip
    opt = torch.optim.Adam(m.decoder.parameters(), lr=3e-3)
    curve = []
    for step in range(30):
        torch.manual_seed(0)  # the same t0 and noise at every step
        loss, terms = m.loss(batch)
        opt.zero_grad()
        loss.backward()
        if step == 0:
            w = m.decoder.out[0].weight.grad  # (in, 3 colours + mask, 4, 4)
            assert w[:, :3].abs().sum() > 0 and w[:, 3].abs().sum() > 0
        opt.step()
        curve.append(float(terms["scene_l1"]))
    assert curve[-1] < 0.9 * curve[0]


def test_scene_output_is_validated_and_old_configs_are_absolute():
    with pytest.raises(
        ValueError, match=r"scene_output='delta'; allowed: \('absolute', 'residual', 'masked'\)"
    ):
        wm.model_config("svg", scene_output="delta")
    with pytest.raises(ValueError, match="scene_output='residual' needs a scene pipeline; "
                                         "model 'actp' has none"):  # fmt: skip
        wm.model_config("actp", scene_output="residual")
    old = wm.model_config("spots", "small").to_dict()
    old.pop("scene_output")
    cfg = ModelConfig.from_dict(old)
    assert cfg.scene_output == "absolute"
    m = WorldModel(cfg)
    assert not m.encoder.keep_input and m.decoder.output == "absolute"
    assert isinstance(m.decoder.out[1], torch.nn.Sigmoid)


def test_a_residual_checkpoint_round_trips_exactly(tmp_path):
    m = tiny("spots")
    with torch.no_grad():  # move it off persistence, so the round trip is not trivial
        m.decoder.out[0].weight.normal_(0, 0.05)
    ckpt.save(tmp_path / "ck", m)
    back, _, meta = ckpt.load(tmp_path / "ck")
    assert meta["model_config"]["scene_output"] == "residual"
    assert back.config == m.config and back.decoder.output == "residual"
    ctx = context()
    fut = torch.rand(1, 4, 7, generator=torch.Generator().manual_seed(1))
    a = m.predict(ctx, fut, generator=torch.Generator().manual_seed(0))["image"]
    b = back.predict(ctx, fut, generator=torch.Generator().manual_seed(0))["image"]
    assert (a - ctx["image"][1]).abs().max() > 1e-3
    torch.testing.assert_close(a, b, atol=0, rtol=0)
    assert dataclasses.replace(m.config, scene_output="absolute") != back.config
