"""End-to-end tests of ``python -m worldmodel.evaluate`` on tiny synthetic data.

The fake models implement the model contract (``context``, ``horizon``, ``predicts_*``,
``predict``, ``rollout``) with simple, known predictions so every number in the outputs can
be recomputed here from :mod:`worldmodel.metrics`.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from types import SimpleNamespace

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from worldmodel import evaluate as E
from worldmodel import metrics as M
from worldmodel import plots
from worldmodel.data import EpisodeWriter, Normalizer, PushDataset

T_EP = 12  # frames per synthetic trial
N_EP = 4
CTX = 2


def _episode(rng: np.random.Generator, k: int) -> dict[str, np.ndarray]:
    image = np.full((T_EP, 64, 64, 3), 90, dtype=np.uint8)
    tactile = np.zeros((T_EP, 4, 4, 3), dtype=np.float32) + rng.normal(0, 0.01, (4, 4, 3))
    ee = np.zeros((T_EP, 7))
    ee[:, 3] = 1.0
    for t in range(T_EP):
        x = 10 + (1 + k) * t  # an object square moving right, faster in later trials
        image[t, 20 + k : 32 + k, x : x + 10] = (200, 40 + 30 * k, 40)
        force = max(0.0, t - 3) * (0.5 + 0.2 * k)  # contact builds up after frame 3
        tactile[t, 1:3, 1:3, 0] += force
        tactile[t, 1:3, 1:3, 1] += 0.1 * force
        ee[t, 0] = 0.3 + 0.01 * t
        ee[t, 1] = 0.02 * k
    return {
        "image": image,
        "tactile": tactile.astype(np.float32),
        "joint_pos": np.zeros((T_EP, 7)),
        "ee_pose": ee,
        "action": np.zeros((T_EP, 2), dtype=np.float32),
    }


@pytest.fixture(scope="module")
def data_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "test.h5"
    rng = np.random.default_rng(0)
    with EpisodeWriter(path, scenario="visually_identical", split="test", seed=0) as w:
        for k in range(N_EP):
            w.write(_episode(rng, k), index=k)
    return path


@pytest.fixture(scope="module")
def normalizer(data_file) -> Normalizer:
    rng = np.random.default_rng(1)
    return Normalizer.fit([_episode(rng, k) for k in range(N_EP)])


class FakeModel:
    """Copies the last context frame and taxels forward; taxels drift with the future pose.

    ``noise`` > 0 adds seeded Gaussian noise (a stand-in for the latent sample).
    ``seen`` records the inputs of every call so tests can check what reached the model.
    """

    def __init__(self, name="fake", images=True, taxels=True, noise=0.0, context=CTX):
        self.config = SimpleNamespace(name=name)
        self.predicts_images, self.predicts_taxels = images, taxels
        self.context, self.horizon, self.noise = context, 5, noise
        self.seen: list[dict[str, torch.Tensor]] = []

    def eval(self):
        return self

    def _forward(self, image, tactile, fut_pose, generator):
        # image (B, c, 3, 64, 64), tactile (B, c, 48), fut_pose (B, h, 7)
        b, h = fut_pose.shape[:2]
        out = {"image": None, "tactile": None}
        if self.predicts_images:
            img = image[:, -1:].expand(b, h, 3, 64, 64).clone()
            if self.noise:
                img += self.noise * torch.randn(img.shape, generator=generator)
            out["image"] = img
        if self.predicts_taxels:
            tac = tactile[:, -1:].expand(b, h, 48) + 0.5 * fut_pose[..., :1]
            if self.noise:
                tac = tac + self.noise * torch.randn(tac.shape, generator=generator)
            out["tactile"] = tac
        return out

    def rollout(self, batch, mode="prior", generator=None):
        assert mode == "prior"
        self.seen.append({k: v.clone() for k, v in batch.items()})
        c = self.context
        return self._forward(
            batch["image"][:, :c], batch["tactile"][:, :c], batch["pose"][:, c:], generator
        )

    def predict(self, context, future_poses, n_samples=1, generator=None):
        k = future_poses.shape[0]
        img = context["image"][None].expand(k * n_samples, *context["image"].shape)
        tac = context["tactile"][None].expand(k * n_samples, *context["tactile"].shape)
        return self._forward(img, tac, future_poses.repeat_interleave(n_samples, 0), generator)


class PredictOnlyModel(FakeModel):
    """The same model through the contract's per-context ``predict`` only."""

    rollout = property(lambda self: (_ for _ in ()).throw(AttributeError("rollout")))


def _loaded(model, label, normalizer):
    return E.Loaded(label, f"/ckpt/{label}", model, normalizer, {"files": {"w": label}})


def _cfg(data_file, out, **kw):
    base = dict(
        checkpoints=["a"],
        data=[str(data_file)],
        out=str(out),
        horizon=6,
        batch_size=4,
        progress=False,
        plots=False,
        n_examples=0,
    )
    base.update(kw)
    return E.EvalConfig(**base)


def _expected(dataset, context, horizon):
    """Per-window MAE of the copy-last-frame scene prediction and tactile MAE, by hand."""
    scene, tac, tac_n, ep = [], [], [], []
    for i in range(len(dataset)):
        it = dataset[i]
        pred = it["image"][context - 1 : context].expand(horizon, 3, 64, 64)
        scene.append(M.mae(pred, it["image"][context:]).double())
        p_t = it["tactile"][context - 1] + 0.5 * it["pose"][context:, :1]
        tac.append(M.tactile_mae(p_t, it["tactile"][context:]).double())
        p_n = dataset.normalizer.tactile_inverse(p_t, it["tactile_baseline"])
        tac_n.append(M.tactile_mae(p_n, it["raw_tactile"][context:]).double())
        ep.append(int(it["episode"]))
    return torch.stack(scene), torch.stack(tac), torch.stack(tac_n), np.array(ep)


def test_cli_end_to_end_writes_tables_files_plots(
    data_file, normalizer, tmp_path, monkeypatch, capsys
):
    models = {
        "ckA": FakeModel("spots"),
        "ckB": FakeModel("svg", taxels=False),
    }
    monkeypatch.setattr(
        E, "load_checkpoint", lambda p, d: (models[Path(p).name], normalizer, {"model": "x"})
    )
    out = tmp_path / "eval"
    rc = E.main(
        [
            "--checkpoints",
            str(tmp_path / "ckA"),
            str(tmp_path / "ckB"),
            "--data",
            str(data_file),
            "--horizon",
            "6",
            "--batch-size",
            "3",
            "--out",
            str(out),
            "--ablation",
            "all",
            "--gif",
            "--n-examples",
            "1",
            "--no-progress",
        ]
    )
    assert rc == 0
    stdout = capsys.readouterr().out
    assert "| ckA | none |" in stdout and "| ckB | occluded |" in stdout and "±" in stdout
    assert "PSNR (dB) i+5" in stdout and "MAE i+15" not in stdout  # horizon 6 < 15
    for name in (
        "results.json",
        "results.csv",
        "per_step.csv",
        "results.md",
        "metrics_vs_horizon.png",
        "taxel_traces.png",
        "frame_strips.png",
        "predictions.gif",
        "frame_strips_occluded.png",
        "taxel_traces_anaesthetised.png",
    ):
        assert (out / name).is_file(), name
    assert iio.imread(out / "metrics_vs_horizon.png").ndim == 3
    gif = iio.imread(out / "predictions.gif", index=None)
    assert gif.shape[0] == CTX + 6  # one GIF frame per window step

    doc = json.loads((out / "results.json").read_text())
    rows = {(r["label"], r["ablation"]): r for r in doc["results"]}
    assert len(rows) == 6 and doc["horizon"] == 6 and doc["context"] == CTX
    a = rows[("ckA", "none")]
    assert {
        "scene_mae",
        "scene_mae@5",
        "scene_ssim@5",
        "tactile_mae",
        "tactile_mae@5",
        "tactile_mae_n",
    } <= set(a["summary"])
    assert "tactile_mae@15" not in a["summary"]
    assert not any(k.startswith("tactile") for k in rows[("ckB", "none")]["summary"])
    assert len(a["per_step"]["scene_psnr"]["mean"]) == 6

    # Numbers equal the direct metric calls, averaged per trial then over trials.
    ds = PushDataset(data_file, context=CTX, horizon=6, split="all", normalizer=normalizer)
    scene, tac, tac_n, ep = _expected(ds, CTX, 6)
    assert a["n_windows"] == len(ds) == N_EP * (T_EP - CTX - 6 + 1) and a["n_trials"] == N_EP
    for key, per_window in (("scene_mae", scene), ("tactile_mae", tac), ("tactile_mae_n", tac_n)):
        trial = torch.stack([per_window[torch.from_numpy(ep == e)].mean(0) for e in range(N_EP)])
        mean, half = M.confidence_interval(trial.mean(1))
        assert a["summary"][key]["mean"] == pytest.approx(float(mean), rel=1e-6)
        assert a["summary"][key]["ci95"] == pytest.approx(float(half), rel=1e-6)
        m5, h5 = M.confidence_interval(trial[:, 4])
        assert a["summary"][f"{key}@5"]["mean"] == pytest.approx(float(m5), rel=1e-6)
        assert a["summary"][f"{key}@5"]["ci95"] == pytest.approx(float(h5), rel=1e-6)
        np.testing.assert_allclose(a["per_step"][key]["mean"], trial.mean(0).numpy(), rtol=1e-6)

    with open(out / "results.csv") as fh:
        csv_rows = list(csv.DictReader(fh))
    assert len(csv_rows) == 6
    row = next(r for r in csv_rows if r["label"] == "ckA" and r["ablation"] == "none")
    assert float(row["scene_mae_mean"]) == pytest.approx(a["summary"]["scene_mae"]["mean"])
    assert row["tactile_mae_ci95"] != ""
    with open(out / "per_step.csv") as fh:
        steps = [
            r
            for r in csv.DictReader(fh)
            if r["label"] == "ckA" and r["ablation"] == "none" and r["metric"] == "scene_ssim"
        ]
    assert [int(r["step"]) for r in steps] == list(range(1, 7))

    # Ablations: anaesthetised taxels raise the copy-model's tactile error; occluded images
    # make the scene prediction grey, and targets stay the true frames.
    an = rows[("ckA", "anaesthetised")]["summary"]
    assert an["tactile_mae"]["mean"] > a["summary"]["tactile_mae"]["mean"]
    assert an["scene_mae"]["mean"] == pytest.approx(a["summary"]["scene_mae"]["mean"])
    occ = rows[("ckA", "occluded")]["summary"]
    grey = torch.stack(
        [
            M.mae(torch.full((6, 3, 64, 64), 0.5), ds[i]["image"][CTX:]).double()
            for i in range(len(ds))
        ]
    )
    trial = torch.stack([grey[torch.from_numpy(ep == e)].mean(0) for e in range(N_EP)])
    assert occ["scene_mae"]["mean"] == pytest.approx(float(trial.mean()), rel=1e-6)


def test_model_sees_only_context_and_ablated_inputs(data_file, normalizer, tmp_path):
    ds = PushDataset(data_file, context=CTX, horizon=4, split="all", normalizer=normalizer)
    # windows whose context frames are in contact (the force builds up after frame 3)
    batch = torch.utils.data.default_collate(
        [ds[i] for i in range(len(ds)) if ds.locate(i)[1] >= 3][:3]
    )
    plain = E.model_inputs(batch, CTX, "none", normalizer)
    assert torch.equal(plain["image"][:, :CTX], batch["image"][:, :CTX])
    assert torch.equal(plain["tactile"][:, :CTX], batch["tactile"][:, :CTX])
    assert torch.equal(plain["pose"], batch["pose"])  # future robot poses are the condition
    assert not plain["image"][:, CTX:].any() and not plain["tactile"][:, CTX:].any()
    an = E.model_inputs(batch, CTX, "anaesthetised", normalizer)
    assert torch.equal(an["image"], plain["image"])
    assert batch["tactile"][:, :CTX].abs().sum() > 0 and not an["tactile"].any()  # no contact = 0
    occ = E.model_inputs(batch, CTX, "occluded", normalizer)
    assert torch.all(occ["image"][:, :CTX] == 0.5) and torch.equal(occ["tactile"], plain["tactile"])
    assert batch["image"][:, :CTX].ne(0.5).any()  # the batch itself is untouched
    with pytest.raises(ValueError, match="ablation must be one of"):
        E.model_inputs(batch, CTX, "blind", normalizer)

    # What reached the model during a full pass is exactly that.
    model = FakeModel()
    E.run(
        _cfg(data_file, tmp_path, ablation="occluded", horizon=4),
        [_loaded(model, "m", normalizer)],
        echo=lambda s: None,
    )
    assert model.seen and all(torch.all(s["image"][:, :CTX] == 0.5) for s in model.seen)
    assert all(not s["image"][:, CTX:].any() for s in model.seen)


def test_batched_rollout_equals_contract_predict_per_window(data_file, normalizer, tmp_path):
    docs = []
    for i, model in enumerate((FakeModel(), PredictOnlyModel())):
        assert hasattr(model, "rollout") == (i == 0)
        docs.append(
            E.run(
                _cfg(data_file, tmp_path / str(i)),
                [_loaded(model, "m", normalizer)],
                echo=lambda s: None,
            )
        )
    s0, s1 = (d["results"][0]["summary"] for d in docs)
    assert s0.keys() == s1.keys()
    for k in s0:
        assert s0[k]["mean"] == pytest.approx(s1[k]["mean"], rel=1e-6), k


def test_seeded_sampling_and_resume(data_file, normalizer, tmp_path):
    def go(seed, out, n_samples=1, resume=True):
        msgs = []
        doc = E.run(
            _cfg(data_file, out, seed=seed, n_samples=n_samples, resume=resume),
            [_loaded(FakeModel(noise=0.05), "noisy", normalizer)],
            echo=msgs.append,
        )
        return doc["results"][0]["summary"]["scene_mae"]["mean"], msgs

    a, _ = go(0, tmp_path / "a")
    b, _ = go(0, tmp_path / "b")
    c, _ = go(1, tmp_path / "c")
    assert a == b and a != c
    # A second run in the same directory reuses the stored pass; a changed setting does not.
    again, msgs = go(0, tmp_path / "a")
    assert again == a and any("reusing" in m for m in msgs)
    more, msgs = go(0, tmp_path / "a", n_samples=3)
    assert not any("reusing" in m for m in msgs) and more != a
    (tmp_path / "a" / "partial" / "00-noisy__none.npz").write_bytes(b"garbage")
    fresh, msgs = go(0, tmp_path / "a", n_samples=3)
    assert fresh == more and not any("reusing" in m for m in msgs)


def test_max_windows_and_context_checks(data_file, normalizer, tmp_path):
    doc = E.run(
        _cfg(data_file, tmp_path, max_windows=5),
        [_loaded(FakeModel(), "m", normalizer)],
        echo=lambda s: None,
    )
    r = doc["results"][0]
    assert r["n_windows"] == 5 and r["n_trials"] == N_EP  # evenly spaced over all trials
    # The persistence reference repeats the last context frame: the fake model's scene output.
    doc = E.run(
        _cfg(data_file, tmp_path / "p", persistence=True),
        [_loaded(FakeModel(), "m", normalizer)],
        echo=lambda s: None,
    )
    m, p = doc["results"]
    assert p["label"] == "persistence" and p["model"] == "persistence"
    assert p["summary"]["scene_mae"]["mean"] == m["summary"]["scene_mae"]["mean"]
    assert p["summary"]["tactile_mae"]["mean"] != m["summary"]["tactile_mae"]["mean"]
    # ... so the paired scene difference is exactly zero, the taxel one is not
    (pair,) = doc["paired_against_persistence"]
    assert (pair["label"], pair["ablation"], pair["against"]) == ("m", "none", "persistence")
    assert pair["scene_mae"]["mean"] == 0 and pair["scene_mae@5"]["mean"] == 0
    assert pair["tactile_mae"]["mean"] == pytest.approx(
        m["summary"]["tactile_mae"]["mean"] - p["summary"]["tactile_mae"]["mean"], abs=1e-12
    )
    assert "Paired per trial against persistence" in (tmp_path / "p" / "results.md").read_text()
    with pytest.raises(ValueError, match="context lengths"):
        E.run(
            _cfg(data_file, tmp_path),
            [_loaded(FakeModel(), "a", normalizer), _loaded(FakeModel(context=3), "b", normalizer)],
        )
    with pytest.raises(ValueError, match="no window"):
        E.run(_cfg(data_file, tmp_path, horizon=40), [_loaded(FakeModel(), "m", normalizer)])


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"ablation": "blind"}, "ablation must be one of"),
        ({"horizon": 0}, "horizon must be an integer >= 1"),
        ({"labels": ["x", "y"]}, "2 labels for 1 checkpoints"),
        ({"split": "test"}, "split must be"),
        ({"steps": (0,)}, "1-based"),
    ],
)
def test_config_errors(data_file, tmp_path, kw, match):
    with pytest.raises(ValueError, match=match):
        _cfg(data_file, tmp_path, **kw)


def test_cli_rejects_bad_arguments(capsys, tmp_path, data_file):
    assert E.main(["--checkpoints", "a", "--data", "b", "--horizon", "0"]) == 2
    assert "horizon must be an integer >= 1" in capsys.readouterr().err
    out = tmp_path / "never"
    rc = E.main(
        ["--checkpoints", str(tmp_path / "missing"), "--data", str(data_file), "--out", str(out)]
    )
    assert rc == 2 and "missing" in capsys.readouterr().err and not out.exists()


def test_markdown_table_marks_best_and_handles_missing():
    def row(label, mae, psnr):
        s = {
            "scene_mae": {"mean": mae, "ci95": 1e-3, "n_trials": 3},
            "scene_psnr": {"mean": psnr, "ci95": float("nan"), "n_trials": 1},
        }
        return {"label": label, "ablation": "none", "n_trials": 3, "summary": s}

    md = E.markdown_tables([row("a", 0.02, 30.0), row("b", 0.01, math.inf)], (5,), 15)
    line_a = next(ln for ln in md.splitlines() if ln.startswith("| a |"))
    line_b = next(ln for ln in md.splitlines() if ln.startswith("| b |"))
    assert "**0.0100 ± 1.0e-03**" in line_b and "**" not in line_a.split("|")[4]
    assert "30.00 ± n/a" in line_a and "inf" in line_b
    assert "Tactile prediction" not in md  # no row has tactile scores


def test_default_labels_are_unique():
    assert E.default_labels(["/x/run1/best", "/x/run2/best"]) == ["run1/best", "run2/best"]
    assert E.default_labels(["/x/svg", "/x/spots"]) == ["svg", "spots"]


def test_object_mask_and_overlay():
    last = torch.zeros(3, 8, 8)
    fut = torch.zeros(2, 3, 8, 8)
    fut[0, 1, 2, 3] = 0.5  # one changed pixel in one channel
    fut[1, :, 4, 4] = 0.05  # below the threshold
    m = plots.object_mask(fut, last)
    assert m.shape == (2, 8, 8) and m.sum() == 1 and m[0, 2, 3]
    img = np.zeros((8, 8, 3))
    over = plots.overlay_mask(img, m[0])
    np.testing.assert_allclose(over[2, 3], 0.5 * np.array(plots.MASK_RGB))
    assert not over[0, 0].any()
    with pytest.raises(ValueError, match="object_mask"):
        plots.object_mask(fut[0], last)


def test_real_checkpoints_end_to_end_and_seeded(data_file, normalizer, tmp_path, capsys):
    """Small-preset world models saved as checkpoints, through the CLI without fakes."""
    from worldmodel import make_model
    from worldmodel.checkpoint import save

    torch.manual_seed(0)
    dirs = []
    for name in ("svg", "spots", "actp"):
        dirs.append(str(save(tmp_path / name, make_model(name, preset="small"), normalizer)))
    args = [
        "--checkpoints",
        *dirs,
        "--data",
        str(data_file),
        "--horizon",
        "6",
        "--batch-size",
        "4",
        "--max-windows",
        "4",
        "--n-samples",
        "2",
        "--n-examples",
        "1",
        "--no-progress",
    ]
    assert E.main([*args, "--out", str(tmp_path / "o1")]) == 0
    assert E.main([*args, "--out", str(tmp_path / "o2"), "--no-plots"]) == 0
    out = capsys.readouterr().out
    assert "| spots | none |" in out and "| actp | none |" in out
    d1, d2 = (json.loads((tmp_path / o / "results.json").read_text()) for o in ("o1", "o2"))
    rows = {r["label"]: r for r in d1["results"]}
    assert rows["svg"]["model"] == "svg" and "tactile_mae" not in rows["svg"]["summary"]
    assert "scene_mae" not in rows["actp"]["summary"] and "tactile_mae@5" in rows["actp"]["summary"]
    assert all(math.isfinite(s["mean"]) for r in rows.values() for s in r["summary"].values())
    assert 0 < rows["spots"]["summary"]["scene_ssim"]["mean"] < 1
    # Same seed, fresh run: identical numbers.
    assert [r["summary"] for r in d1["results"]] == [r["summary"] for r in d2["results"]]
    assert (tmp_path / "o1" / "taxel_traces.png").is_file()
    assert (tmp_path / "o1" / "frame_strips.png").is_file()


def test_group_runs_gives_ci_over_training_runs(data_file, normalizer, tmp_path):
    runs = [FakeModel(noise=0.02), FakeModel(noise=0.1), FakeModel(noise=0.2)]
    loaded = [_loaded(m, f"run{i}", normalizer) for i, m in enumerate(runs)]
    doc = E.run(_cfg(data_file, tmp_path, group_runs=True), loaded, echo=lambda s: None)
    assert len(doc["results"]) == 1 and len(doc["runs"]) == 3
    row = doc["results"][0]
    assert row["label"] == "fake" and row["n_runs"] == 3  # grouped by model name
    vals = torch.tensor(
        [r["summary"]["scene_mae"]["mean"] for r in doc["runs"]], dtype=torch.float64
    )
    mean, half = M.confidence_interval(vals)
    assert row["summary"]["scene_mae"]["mean"] == pytest.approx(float(mean), rel=1e-9)
    assert row["summary"]["scene_mae"]["ci95"] == pytest.approx(float(half), rel=1e-9)
    assert "over training runs" in (tmp_path / "results.md").read_text()
    with pytest.raises(ValueError, match="duplicate labels"):
        _cfg(data_file, tmp_path, checkpoints=["a", "b"], labels=["x", "x"])


# --- the module layout and the generated CLI ----------------------------------------------


def test_evaluate_re_exports_the_split_modules():
    from worldmodel.evaluation import cache, config, report, windows

    assert E.EvalConfig is config.EvalConfig and E.Loaded is config.Loaded
    assert E.markdown_tables is report.markdown_tables and E.summarise is report.summarise
    assert E.model_inputs is windows.model_inputs and E.window_indices is windows.window_indices
    assert E.make_figures is plots.make_figures
    assert callable(cache.fingerprint) and callable(cache.load_partial)
    assert all(hasattr(E, name) for name in E.__all__)


def test_every_evaluate_flag_has_help_and_the_old_flags_parse():
    import dataclasses

    p = E.build_parser()
    actions = [a for a in p._actions if a.dest != "help"]
    assert all(a.help and a.help.strip() for a in actions)
    assert {a.dest for a in actions} == {f.name for f in dataclasses.fields(E.EvalConfig)}
    argv = ["--checkpoints", "a", "b", "--labels", "A", "B", "--data", "d.h5", "--no-plots",
            "--no-resume", "--no-progress", "--gif", "--split", "val", "--steps", "2", "4",
            "--max-windows", "7", "--ablation", "all"]  # fmt: skip
    cfg = E.parse_args(argv)
    assert cfg.checkpoints == ["a", "b"] and cfg.labels == ["A", "B"] and cfg.data == ["d.h5"]
    assert not cfg.plots and not cfg.resume and not cfg.progress and cfg.gif
    assert cfg.split == "val" and cfg.steps == (2, 4) and cfg.max_windows == 7
    assert cfg.conditions == E.ABLATIONS
    d = E.parse_args(["--checkpoints", "a", "--data", "d"])
    assert d == E.EvalConfig(checkpoints=["a"], data=["d"])


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a CPU-only torch")
def test_cuda_on_a_cpu_only_torch_is_one_line(data_file, tmp_path, capsys):
    rc = E.main(["--checkpoints", str(tmp_path), "--data", str(data_file), "--device", "cuda:0",
                 "--out", str(tmp_path / "o")])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert err.startswith("spots-evaluate: error: --device cuda:0: CUDA is not available")


def test_paired_against_the_reference_is_a_paired_t_over_trials():
    from scipy import stats

    from worldmodel.evaluation.config import PassResult
    from worldmodel.evaluation.report import paired_against, paired_table

    rng = np.random.default_rng(0)
    episode = np.repeat(np.arange(8), 3)  # 8 trials of 3 windows
    ref = rng.uniform(0.02, 0.05, (24, 4))
    model = ref + rng.normal(-0.003, 0.002, (24, 4))

    def res(label, scores):
        z = np.zeros(24, dtype=np.int64)
        return PassResult(label, "none", {"scene_mae": scores}, episode, z, z.astype(float))

    (e,) = paired_against([res("m", model), res("persistence", ref)], "persistence", (2,), 0.95)
    trial = lambda x: np.stack([x[episode == t].mean(0) for t in range(8)])  # noqa: E731
    d = trial(model)[:, 1] - trial(ref)[:, 1]
    t = stats.ttest_1samp(d, 0.0)
    half = stats.t.ppf(0.975, 7) * d.std(ddof=1) / np.sqrt(8)
    got = e["scene_mae@2"]
    assert got["mean"] == pytest.approx(d.mean(), abs=1e-12) and got["n_trials"] == 8
    assert got["ci95"] == pytest.approx(half, rel=1e-9) and got["p"] == pytest.approx(t.pvalue)
    assert got["relative"] == pytest.approx(d.mean() / trial(ref)[:, 1].mean())
    d_all = trial(model).mean(1) - trial(ref).mean(1)
    assert e["scene_mae"]["mean"] == pytest.approx(d_all.mean(), abs=1e-12)
    assert "tactile_mae" not in e and "scene_mae@5" not in e
    table = paired_table([e], (2,), 4)
    assert "| m | none | " in table and "scene MAE i+2" in table and "tactile" not in table
    other = res("persistence", ref)
    other.episode = episode + 1  # trials 1..8 against 0..7
    with pytest.raises(ValueError, match=r"m \[none\]: its trials differ from persistence's"):
        paired_against([res("m", model), other], "persistence", (2,), 0.95)
