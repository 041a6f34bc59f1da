"""Checkpoints: exact round trip, refusal of wrong models / versions / corrupted files,
the raw-unit Predictor."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import worldmodel as wm
from worldmodel import checkpoint as ckpt
from worldmodel.data import Normalizer
from worldmodel.inference import Predictor

TINY = dict(nf=4, g_dim=16, rnn_size=16, z_dim=3, predictor_layers=1, posterior_layers=1,
            prior_layers=1, actp_hidden=12)  # fmt: skip


def model(name="spots", **kw):
    torch.manual_seed(0)
    return wm.make_model(name, "small", **{**TINY, **kw})


def normalizer():
    return Normalizer(
        [2.0, 1.0, 0.5], [-0.5, -0.5, 0.0, -1, -1, -1, -1], [0.5, 0.5, 0.3, 1, 1, 1, 1]
    )


def ctx_fut():
    g = torch.Generator().manual_seed(0)
    ctx = {
        "image": torch.rand(2, 3, 64, 64, generator=g),
        "tactile": torch.rand(2, 48, generator=g),
        "pose": torch.rand(2, 7, generator=g),
    }
    return ctx, torch.rand(6, 5, 7, generator=g)


def test_round_trip_is_bit_identical(tmp_path):
    m = model()
    # non-trivial BatchNorm running statistics and a trained pose readout flag
    m.train()
    m.encoder(torch.rand(4, 3, 64, 64))
    m.pose_readout_trained.fill_(True)
    m.eval()
    ckpt.save(tmp_path / "c", m, normalizer(), extra={"note": "x"})
    m2, norm, meta = ckpt.load(tmp_path / "c")
    assert norm == normalizer() and meta["extra"] == {"note": "x"} and meta["model"] == "spots"
    assert json.loads((tmp_path / "c" / "config.json").read_text())["checkpoint_schema"] == 1
    for k, v in m.state_dict().items():
        assert torch.equal(v, m2.state_dict()[k]), k
    ctx, fut = ctx_fut()
    for decode in (True, False):
        a = m.predict(
            ctx, fut, n_samples=2, generator=torch.Generator().manual_seed(7), decode=decode
        )
        b = m2.predict(
            ctx, fut, n_samples=2, generator=torch.Generator().manual_seed(7), decode=decode
        )
        for k in a:
            assert (a[k] is None and b[k] is None) or torch.equal(a[k], b[k])
    # overwriting is atomic and leaves no temporary directories
    ckpt.save(tmp_path / "c", m, None)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]
    assert ckpt.load(tmp_path / "c")[1] is None


def test_wrong_model_and_config_are_refused(tmp_path):
    ckpt.save(tmp_path / "c", model("spots"), normalizer())
    with pytest.raises(ckpt.CheckpointError, match="holds model 'spots', cannot load into 'svg'"):
        ckpt.load_state_dict_into(model("svg"), tmp_path / "c")
    with pytest.raises(ckpt.CheckpointError, match="g_dim: checkpoint 16 vs model 20"):
        ckpt.load_state_dict_into(model("spots", g_dim=20), tmp_path / "c")
    with pytest.raises(ckpt.CheckpointError, match="expected 'actp'"):
        ckpt.load(tmp_path / "c", expected="actp")


@pytest.mark.parametrize("how", ["flip", "truncate", "json", "schema", "format", "missing"])
def test_corrupted_or_foreign_checkpoints_are_refused(tmp_path, how):
    d = tmp_path / "c"
    ckpt.save(d, model("svg"), normalizer(), training_state={"x": torch.ones(3)})
    w = d / "model.safetensors"
    cfg = d / "config.json"
    meta = json.loads(cfg.read_text())
    if how == "flip":
        raw = bytearray(w.read_bytes())
        raw[len(raw) // 2] ^= 0xFF
        w.write_bytes(bytes(raw))
        msg = "model.safetensors is corrupted"
    elif how == "truncate":
        w.write_bytes(w.read_bytes()[:100])
        msg = "corrupted"
    elif how == "json":
        cfg.write_text(cfg.read_text()[:50])
        msg = "config.json is not valid JSON"
    elif how == "schema":
        meta["checkpoint_schema"] = 99
        cfg.write_text(json.dumps(meta))
        msg = "checkpoint schema 99"
    elif how == "format":
        meta["format"] = "something-else"
        cfg.write_text(json.dumps(meta))
        msg = "format is 'something-else'"
    else:
        w.unlink()
        msg = "model.safetensors is missing"
    with pytest.raises(ckpt.CheckpointError, match=msg):
        ckpt.load(d)
    with pytest.raises(ckpt.CheckpointError, match="no such checkpoint"):
        ckpt.load(tmp_path / "nope")


def test_training_state_loads_with_weights_only(tmp_path):
    m = model("actp", z_dim=0, posterior_layers=0, prior_layers=0)
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    m.loss({"tactile": torch.rand(2, 7, 48), "pose": torch.rand(2, 7, 7)})[0].backward()
    opt.step()
    state = {"optimizer": opt.state_dict(), "rng_cpu": torch.get_rng_state(), "loop": {"epoch": 3}}
    ckpt.save(tmp_path / "c", m, None, training_state=state)
    back = ckpt.load_training_state(tmp_path / "c")
    assert back["loop"] == {"epoch": 3} and torch.equal(back["rng_cpu"], state["rng_cpu"])
    opt2 = torch.optim.Adam(m.parameters(), lr=1e-3)
    opt2.load_state_dict(back["optimizer"])
    (tmp_path / "c" / "training_state.pt").write_bytes(b"garbage")
    with pytest.raises(ckpt.CheckpointError, match=r"training_state\.pt is corrupted"):
        ckpt.load_training_state(tmp_path / "c")


def test_predictor_takes_raw_observations(tmp_path):
    m = model("spots")
    nz = normalizer()
    ckpt.save(tmp_path / "c", m, nz)
    p = Predictor(tmp_path / "c")
    rng = np.random.default_rng(0)
    obs = [
        {
            "image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "tactile": rng.normal(size=(4, 4, 3)).astype(np.float32),
            "ee_pose": rng.uniform(-0.4, 0.4, 7),
        }
        for _ in range(2)
    ]
    fut = rng.uniform(-0.4, 0.4, (5, 3, 7))
    with pytest.raises(ValueError, match="reset"):
        p.predict(obs, fut)
    p.reset(obs[0])
    out = p.predict(obs, fut, n_samples=2, seed=0)
    assert out["image"].shape == (10, 3, 64, 64, 3) and out["tactile"].shape == (10, 3, 4, 4, 3)
    assert 0 <= out["image"].min() and out["image"].max() <= 255
    # same numbers as the model on hand-normalised inputs
    ctx = {
        "image": torch.from_numpy(np.stack([o["image"] for o in obs])).permute(0, 3, 1, 2) / 255,
        "tactile": torch.as_tensor(
            nz.tactile(np.stack([o["tactile"] for o in obs]), obs[0]["tactile"]),
            dtype=torch.float32,
        ),
        "pose": torch.as_tensor(
            nz.pose(np.stack([o["ee_pose"] for o in obs])), dtype=torch.float32
        ),
    }
    ref = m.eval().predict(
        ctx,
        torch.as_tensor(nz.pose(fut), dtype=torch.float32),
        n_samples=2,
        generator=torch.Generator().manual_seed(0),
    )
    assert torch.allclose(out["image"], ref["image"].permute(0, 1, 3, 4, 2) * 255, atol=1e-4)
    raw = nz.tactile_inverse(ref["tactile"], torch.as_tensor(obs[0]["tactile"]))
    assert torch.allclose(out["tactile"], raw.float(), atol=1e-5)
    lat = p.predict(obs, fut, seed=0, decode=False)
    assert lat["image"] is None and lat["tactile"].shape == (5, 3, 4, 4, 3)
    with pytest.raises(ValueError, match="last 2 observations"):
        p.predict(obs[:1], fut)
    ckpt.save(tmp_path / "n", m, None)
    with pytest.raises(ckpt.CheckpointError, match="no normaliser"):
        Predictor(tmp_path / "n")


def test_config_json_is_covered_by_its_checksum(tmp_path):
    d = tmp_path / "c"
    ckpt.save(d, model("spots"), normalizer())
    cfg = d / "config.json"
    meta = json.loads(cfg.read_text())
    assert meta["config_sha256"] == ckpt.config_checksum(meta)
    # an edited model name no longer loads as that model
    meta["model"] = "svg"
    cfg.write_text(json.dumps(meta))
    with pytest.raises(ckpt.CheckpointError, match=r"config\.json was modified after saving"):
        ckpt.load(d)
    # an edited normaliser neither
    meta = json.loads(cfg.read_text())
    meta["model"] = "spots"
    meta["normalizer"]["max_speed"] = [9.0, 9.0, 9.0]
    cfg.write_text(json.dumps(meta))
    with pytest.raises(ckpt.CheckpointError, match=r"config\.json was modified"):
        ckpt.read_meta(d)


def test_a_config_from_another_checkpoint_is_a_mismatch_not_corruption(tmp_path):
    ckpt.save(tmp_path / "a", model("spots"), normalizer())
    ckpt.save(tmp_path / "b", model("svg"), normalizer())
    (tmp_path / "a" / "config.json").write_bytes((tmp_path / "b" / "config.json").read_bytes())
    with pytest.raises(
        ckpt.CheckpointError,
        match=r"config\.json and model\.safetensors come from different checkpoints "
        r"\(config\.json: model 'svg', id [0-9a-f]{32}; model\.safetensors: model 'spots'",
    ):
        ckpt.load(tmp_path / "a")
    # same model, another run: still a mismatch
    ckpt.save(tmp_path / "c", model("spots", g_dim=20), normalizer())
    ckpt.save(tmp_path / "a", model("spots"), normalizer())
    (tmp_path / "a" / "config.json").write_bytes((tmp_path / "c" / "config.json").read_bytes())
    with pytest.raises(ckpt.CheckpointError, match="come from different checkpoints"):
        ckpt.load(tmp_path / "a")


def test_old_checkpoints_without_config_checksum_load_with_a_warning(tmp_path):
    d = tmp_path / "c"
    m = model("svg")
    ckpt.save(d, m, normalizer())
    meta = json.loads((d / "config.json").read_text())
    for key in ("config_sha256", "checkpoint_id"):
        del meta[key]
    meta["package_version"] = "0.0.1"
    (d / "config.json").write_text(json.dumps(meta))
    with pytest.warns(ckpt.CheckpointWarning, match=r"config\.json has no config_sha256 "
                      r"\(written by package '0\.0\.1'\)"):  # fmt: skip
        m2 = ckpt.load(d)[0]
    assert all(torch.equal(v, m2.state_dict()[k]) for k, v in m.state_dict().items())
    # the tensor files are still checked
    raw = bytearray((d / "model.safetensors").read_bytes())
    raw[-3] ^= 0xFF
    (d / "model.safetensors").write_bytes(bytes(raw))
    with pytest.warns(ckpt.CheckpointWarning), pytest.raises(ckpt.CheckpointError,
                                                             match="is corrupted"):  # fmt: skip
        ckpt.load(d)
