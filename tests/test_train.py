"""Training loop: resume equality, data-parallel equivalence, CLI end to end."""

from __future__ import annotations

import json
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from worldmodel import checkpoint as ckpt
from worldmodel.models.synthetic import SyntheticPushDataset, write_synthetic_h5
from worldmodel.train import (
    GlobalBatchSampler,
    RunConfig,
    _pose_target_fn,
    fit_pose_readout,
    main,
    train,
)

TINY = dict(nf=4, g_dim=12, rnn_size=12, z_dim=3, predictor_layers=1, posterior_layers=1,
            prior_layers=1, actp_hidden=10, horizon=3)  # fmt: skip


def data():
    return SyntheticPushDataset(4, 7, 5, seed=0), SyntheticPushDataset(1, 5, 5, seed=1)


def run_cfg(out, model="spots", **kw):
    base = dict(model=model, out=out, epochs=2, batch_size=4, seed=3, pose_targets="batch",
                progress=False, overrides=dict(TINY), threads=1)  # fmt: skip
    base.update(kw)
    return RunConfig(**base)


def weights(path):
    return ckpt.load(path)[0].state_dict()


def test_resume_reproduces_the_uninterrupted_run(tmp_path):
    tr, va = data()  # 12 windows / batch 4 = 3 steps per epoch
    full = train(run_cfg(tmp_path / "a"), tr, va)
    part = train(run_cfg(tmp_path / "b", max_steps=4), tr, va)  # interrupted inside epoch 2
    assert part["stopped"] == "max_steps" and part["global_step"] == 4
    rest = train(run_cfg(tmp_path / "b", resume=True), tr, va)
    assert rest["global_step"] == full["global_step"] == 6
    assert rest["history"]["steps"] == full["history"]["steps"]  # losses equal to the bit
    assert rest["history"]["epochs"][-1]["val_mae"] == full["history"]["epochs"][-1]["val_mae"]
    wa, wb = weights(tmp_path / "a" / "last"), weights(tmp_path / "b" / "last")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    for f in ("best/model.safetensors", "last/training_state.pt", "history.json", "curves.png"):
        assert (tmp_path / "a" / f).is_file(), f
    meta = ckpt.read_meta(tmp_path / "a" / "best")
    assert meta["extra"]["run"]["model"] == "spots" and "val" in meta["extra"]


def test_early_stopping_and_bad_arguments(tmp_path):
    tr, va = data()
    s = train(run_cfg(tmp_path / "e", model="actp", epochs=30, patience=1, lr=1e-9,
                      overrides={"actp_hidden": 10, "horizon": 3}), tr, va)  # fmt: skip
    assert s["stopped"] == "early_stopping" and s["epochs_done"] < 30
    with pytest.raises(ValueError, match="model='vae'"):
        run_cfg(tmp_path, model="vae")
    with pytest.raises(ValueError, match="pose_targets='gps'"):
        run_cfg(tmp_path, pose_targets="gps")
    with pytest.raises(ValueError, match="not divisible by 3"):
        GlobalBatchSampler(10, 4, 0, 3, 0, 0, 0)
    with pytest.raises(ValueError, match="fewer than one batch"):
        GlobalBatchSampler(3, 4, 0, 1, 0, 0, 0)


def test_sampler_shards_partition_global_batches():
    one = list(GlobalBatchSampler(20, 4, 0, 1, 5, 2, 0))
    r0 = list(GlobalBatchSampler(20, 4, 0, 2, 5, 2, 0))
    r1 = list(GlobalBatchSampler(20, 4, 1, 2, 5, 2, 0))
    assert [a + b for a, b in zip(r0, r1, strict=True)] == one
    assert list(GlobalBatchSampler(20, 4, 0, 1, 5, 2, 3)) == one[3:]  # resume inside an epoch
    assert list(GlobalBatchSampler(20, 4, 0, 1, 5, 3, 0)) != one  # new order each epoch


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, out: str, model: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank))  # fmt: skip
    tr, va = data()
    try:
        train(run_cfg(out, model=model, epochs=1, overrides={**TINY, "norm": "none"}), tr, va)
    finally:
        torch.distributed.destroy_process_group()


@pytest.mark.parametrize("model", ["spots"])
def test_two_process_gloo_equals_one_process_on_the_global_batch(tmp_path, model):
    tr, va = data()
    # norm="none": no batch-statistics layers, so the split of a batch cannot matter
    train(run_cfg(tmp_path / "one", model=model, epochs=1, overrides={**TINY, "norm": "none"}),
          tr, va)  # fmt: skip
    mp.start_processes(_ddp_worker, args=(2, _free_port(), str(tmp_path / "two"), model),
                       nprocs=2, start_method="spawn")  # fmt: skip
    w1, w2 = weights(tmp_path / "one" / "last"), weights(tmp_path / "two" / "last")
    init = train(run_cfg(tmp_path / "z", model=model, max_steps=1, epochs=1,
                         overrides={**TINY, "norm": "none"}), tr, va)  # fmt: skip
    assert init["global_step"] == 1
    moved = 0
    for k in w1:
        assert torch.allclose(w1[k], w2[k], atol=1e-6, rtol=1e-5), k
        moved += int(not torch.equal(w1[k], weights(tmp_path / "z" / "last")[k]))
    assert moved > 0  # 3 steps changed the weights beyond the first one
    h1 = json.loads((tmp_path / "one" / "history.json").read_text())["steps"]
    h2 = json.loads((tmp_path / "two" / "history.json").read_text())["steps"]
    assert len(h1) == len(h2) == 3


def test_cli_trains_on_a_real_dataset_file(tmp_path, capsys):
    write_synthetic_h5(tmp_path / "data" / "syn.h5", n_trials=10, length=8)
    args = ["--model", "svg", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "run"),
            "--epochs", "1", "--batch-size", "4", "--no-progress", "--threads", "1",
            "--pose-targets", "ground-truth"]  # fmt: skip
    for kv in ("nf=4", "g_dim=12", "rnn_size=12", "z_dim=3", "predictor_layers=1",
               "posterior_layers=1", "prior_layers=1", "horizon=3"):  # fmt: skip
        args += ["--set", kv]
    assert main(args) == 0
    m, norm, meta = ckpt.load(tmp_path / "run" / "best")
    assert norm is not None and meta["extra"]["run"]["pose_targets"] == "ground-truth"
    assert m.predicts_object_pose
    assert "best val MAE" in capsys.readouterr().out
    bad = ["--model", "svg", "--out", str(tmp_path / "x"), "--data", str(tmp_path / "nope")]
    assert main(bad) == 2
    assert "no such file or directory" in capsys.readouterr().err


def test_fit_readout_on_a_frozen_model(tmp_path):
    tr, va = data()
    train(run_cfg(tmp_path / "r", model="svg", epochs=1, pose_targets="none"), tr, va)
    m = ckpt.load(tmp_path / "r" / "best")[0]
    assert not m.predicts_object_pose
    frozen = {k: v.clone() for k, v in m.state_dict().items() if not k.startswith("pose_")}
    stats = fit_pose_readout(m, tr, va, _pose_target_fn("batch"), epochs=30)
    assert stats["val_pose_mse_after"] < 0.8 * stats["val_pose_mse_before"]
    assert m.predicts_object_pose
    assert all(torch.equal(v, m.state_dict()[k]) for k, v in frozen.items())
