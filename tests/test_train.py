"""Training loop: resume equality, data-parallel equivalence, CLI end to end."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import socket

import pytest
import torch
import torch.multiprocessing as mp

from worldmodel import checkpoint as ckpt
from worldmodel.models.synthetic import SyntheticPushDataset, write_synthetic_h5
from worldmodel.train import (
    GlobalBatchSampler,
    RunConfig,
    build_parser,
    fit_pose_readout,
    main,
    parse_args,
    pose_target_fn,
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
    stats = fit_pose_readout(m, tr, va, pose_target_fn("batch"), epochs=30)
    assert stats["val_pose_mse_after"] < 0.8 * stats["val_pose_mse_before"]
    assert m.predicts_object_pose
    assert all(torch.equal(v, m.state_dict()[k]) for k, v in frozen.items())


# --- nothing lost: run folder refusals, resume checks, history equality -------------------


def _figures(history):
    return [{k: v for k, v in r.items() if k != "time_s"} for r in history["epochs"]]


@pytest.mark.parametrize("stop_at", [4, 3])  # inside epoch 2; exactly at the end of epoch 1
def test_resumed_history_equals_the_uninterrupted_run(tmp_path, stop_at):
    tr, va = data()  # 3 steps per epoch
    full = train(run_cfg(tmp_path / "a"), tr, va)
    train(run_cfg(tmp_path / "b", max_steps=stop_at), tr, va)
    rest = train(run_cfg(tmp_path / "b", resume=True), tr, va)
    assert _figures(rest["history"]) == _figures(full["history"])  # train_loss and val, exact
    assert len(rest["history"]["epochs"]) == 2
    saved = json.loads((tmp_path / "b" / "history.json").read_text())
    assert _figures(saved) == _figures(full["history"])


def test_a_non_empty_out_is_refused_unless_resume_or_overwrite(tmp_path, capsys):
    tr, va = data()
    out = tmp_path / "run"
    train(run_cfg(out, epochs=1), tr, va)
    best = (out / "best" / "model.safetensors").read_bytes()
    with pytest.raises(ValueError, match=rf"--out {out} is not empty \(best, curves.png, "
                       r"history.csv, history.json, last\); pass --resume to continue the run "
                       r"there, --overwrite to replace it, or choose another --out"):  # fmt: skip
        train(run_cfg(out, epochs=1, seed=4), tr, va)
    assert (out / "best" / "model.safetensors").read_bytes() == best  # untouched
    (out / "notes.txt").write_text("mine")
    capsys.readouterr()
    s = train(run_cfg(out, epochs=1, seed=4, overwrite=True), tr, va)
    assert s["epochs_done"] == 1 and len(s["history"]["epochs"]) == 1
    assert "--overwrite: removed best, last, history.json, history.csv, curves.png" in (
        capsys.readouterr().out
    )
    assert (out / "best" / "model.safetensors").read_bytes() != best
    assert (out / "notes.txt").read_text() == "mine"  # not a run output: kept
    with pytest.raises(ValueError, match="--resume continues the run in OUT, --overwrite "
                       "replaces it: give one of them"):  # fmt: skip
        run_cfg(out, resume=True, overwrite=True)


def test_resume_needs_last_in_a_non_empty_out_and_starts_fresh_in_an_empty_one(tmp_path, capsys):
    tr, va = data()
    other = tmp_path / "other"
    other.mkdir()
    (other / "results.json").write_text("{}")
    with pytest.raises(ValueError, match=rf"--resume: {other} has no last/ checkpoint to "
                       r"resume from but is not empty \(results.json\)"):  # fmt: skip
        train(run_cfg(other, resume=True), tr, va)
    assert sorted(p.name for p in other.iterdir()) == ["results.json"]
    s = train(run_cfg(tmp_path / "new", resume=True, epochs=1), tr, va)
    assert s["epochs_done"] == 1
    assert f"--resume: {tmp_path / 'new'} is empty or missing, starting fresh" in (
        capsys.readouterr().out
    )


def test_resume_refuses_other_data_or_settings_naming_both_values(tmp_path):
    tr, va = data()
    out = tmp_path / "run"
    train(run_cfg(out, max_steps=2), tr, va)
    with pytest.raises(ValueError, match=r"trained on other data or settings \(lr: saved "
                       r"0\.0005, now 0\.002\)"):  # fmt: skip
        train(run_cfg(out, resume=True, lr=2e-3), tr, va)
    with pytest.raises(ValueError, match=r"bf16: saved False, now True; seed: saved 3, now 4"):
        train(run_cfg(out, resume=True, bf16=True, seed=4), tr, va)
    with pytest.raises(ValueError, match=r"overrides: saved \{.*'g_dim': 12.*\}, now \{.*"
                       r"'g_dim': 16"):  # fmt: skip
        train(run_cfg(out, resume=True, overrides={**TINY, "g_dim": 16}), tr, va)
    tr5 = SyntheticPushDataset(4, 7, 5, seed=5)
    with pytest.raises(ValueError, match=r"data_seed: saved 0, now 5; settings: saved "
                       r"\{.*'seed': 0.*\}, now \{.*'seed': 5"):  # fmt: skip
        train(run_cfg(out, resume=True), tr5, va)
    with pytest.raises(ValueError, match=r"val_windows: saved 1, now 2"):
        train(run_cfg(out, resume=True), tr, SyntheticPushDataset(2, 5, 5, seed=1))
    # what may change: more epochs and patience, threads, progress, saving, device
    s = train(run_cfg(out, resume=True, epochs=3, patience=9, threads=2, save_every=5,
                      device="cpu"), tr, va)  # fmt: skip
    assert s["epochs_done"] == 3 and s["global_step"] == 9


def test_cli_resume_checks_the_data_files(tmp_path, capsys):
    write_synthetic_h5(tmp_path / "data" / "syn.h5", n_trials=10, length=8)
    args = ["--model", "actp", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "run"),
            "--epochs", "1", "--batch-size", "4", "--no-progress", "--threads", "1",
            "--set", "actp_hidden=10", "--set", "horizon=3"]  # fmt: skip
    assert main(args) == 0
    assert main(args) == 2
    assert "spots-train: error: --out" in capsys.readouterr().err
    write_synthetic_h5(tmp_path / "data" / "syn.h5", n_trials=10, length=8, seed=1)
    assert main([*args, "--resume", "--epochs", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err
    assert re.search(r"files: saved \[syn\.h5 \(\d+ B, sha256 [0-9a-f]{12}\)\], now \[syn\.h5 "
                     r"\(\d+ B, sha256 [0-9a-f]{12}\)\]", err), err  # fmt: skip


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a CPU-only torch")
def test_cuda_device_on_a_cpu_only_torch_is_one_line(tmp_path, capsys):
    args = ["--model", "svg", "--out", str(tmp_path / "x"), "--device", "cuda:0",
            "--data", str(tmp_path)]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("spots-train: error: --device cuda:0: CUDA is not available (torch ")
    assert err.count("\n") == 1 and "Traceback" not in err
    with pytest.raises(ValueError, match="device='gpu'; allowed: auto, cpu, cuda, cuda:N"):
        run_cfg(tmp_path, device="gpu")


# --- the CLI is generated from RunConfig --------------------------------------------------


def test_every_flag_has_help_and_every_field_a_flag():
    p = build_parser()
    actions = [a for a in p._actions if a.dest != "help"]
    assert all(a.help and a.help.strip() for a in actions), [
        a.option_strings for a in actions if not a.help
    ]
    dests = {a.dest for a in actions}
    fields = {f.name for f in dataclasses.fields(RunConfig)}
    assert fields - dests == {"overrides"} and dests - fields == {"set"}


def test_parse_args_keeps_the_old_flags(tmp_path, capsys):
    cfg = parse_args(["--model", "svg", "--out", "r", "--data", "a.h5", "b", "--no-sync-bn",
                      "--no-progress", "--bf16", "--resume", "--lr-schedule", "cosine",
                      "--batch-size", "8", "--max-steps", "5", "--fit-readout",
                      "--set", "g_dim=12", "--set", "name=x"])  # fmt: skip
    assert cfg.data == ["a.h5", "b"] and str(cfg.out) == "r"
    assert not cfg.sync_bn and not cfg.progress and cfg.bf16 and cfg.resume and cfg.fit_readout
    assert cfg.lr_schedule == "cosine" and cfg.batch_size == 8 and cfg.max_steps == 5
    assert cfg.overrides == {"g_dim": 12, "name": "x"}
    assert type(cfg) is RunConfig  # --set lives on only as the overrides (saved run config)
    d = parse_args(["--model", "spots", "--out", "r"])
    assert d.sync_bn and d.progress and d.epochs is None and d.preset == "small"
    bad_args = [
        (["--set", "g_dim"], "--set 'g_dim': expected FIELD=VALUE"),
        (["--lr-schedule", "linear"], "invalid choice: 'linear'"),
        (["--val-fraction", "1.5"], "val_fraction=1.5; must be in (0, 1)"),
    ]
    for bad, msg in bad_args:
        with pytest.raises(SystemExit) as e:
            parse_args(["--model", "svg", "--out", "r", *bad])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("spots-train: error: ") and msg in err and err.count("\n") == 1


def test_help_lists_set_once_and_prints_the_run_folder_rules_as_written(capsys):
    with pytest.raises(SystemExit) as e:
        parse_args(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: spots-train ") and out.count("--set FIELD=VALUE") == 2
    assert "\nrun folder rules:\n  a non-empty --out is refused unless --resume (continue " in out
    assert "These may change on --resume: --out, --data, --device," in out


def test_cli_trains_the_control_objective_on_whole_trials(tmp_path, capsys):
    write_synthetic_h5(tmp_path / "data" / "syn.h5", n_trials=10, length=9)
    out = tmp_path / "run"
    args = ["--model", "spots", "--data", str(tmp_path / "data"), "--out", str(out),
            "--epochs", "2", "--batch-size", "4", "--no-progress", "--threads", "1",
            "--pose-targets", "ground-truth", "--objective", "control", "--window", "8",
            "--tactile-scaling", "signed_log", "--set", "overshoot=4",
            "--set", "delta_readout=true", "--set", "free_bits=0.5"]  # fmt: skip
    for kv in ("nf=4", "g_dim=12", "rnn_size=12", "z_dim=3", "predictor_layers=1",
               "posterior_layers=1", "prior_layers=1", "actp_hidden=10"):  # fmt: skip
        args += ["--set", kv]
    assert main(args) == 0
    m, norm, meta = ckpt.load(out / "best")
    assert m.config.objective == "control" and m.config.overshoot == 4
    assert m.predicts_pose_change and norm.tactile_scaling == "signed_log"
    assert meta["extra"]["n_train_windows"] == 9  # one window per trial (9 train, 1 val)
    hist = json.loads((out / "history.json").read_text())
    terms = hist["step_terms"]
    assert len(terms) == 2 * 2 and {"pose_change", "tactile", "scene_l1", "kl"} <= set(terms[0])
    assert all(2 <= t["t0"] <= 4 for t in terms)  # t0 in [context, window - overshoot]
    capsys.readouterr()
    bad = [*args[:8], "--out", str(tmp_path / "x"), "--window", "5"]
    assert main([*bad, "--objective", "control", "--set", "overshoot=4"]) == 2
    assert "--window 5 is shorter than context + overshoot = 6" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(bad)
    assert e.value.code == 2
    assert "window=5 is for --objective control only" in capsys.readouterr().err
