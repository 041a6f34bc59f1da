"""Real-robot importer: a tiny folder in the SPOTS authors' layout, converted and read back."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from worldmodel.data import DataFormatError, EpisodeReader, PushDataset, import_real
from worldmodel.data.importer import main as importer_main

T = 5


def write_trial(folder: Path, seed: int, header: bool = True, depth: bool = True) -> dict:
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    q = rng.normal(size=(T, 7))
    pos = np.cumsum(np.full((T, 3), [0.004, -0.002, 0.0]), 0) + np.array([0.5, 0.1, 0.2])
    quat_xyzw = np.tile([0.0, 1.0, 0.0, 0.0], (T, 1)) + rng.normal(0, 0.01, (T, 4))
    robot = np.concatenate([q, rng.normal(size=(T, 14)), pos, quat_xyzw], 1)
    lines = [",".join(f"{v:.17g}" for v in row) for row in robot]
    if header:
        lines.insert(0, ",".join(f"c{i}" for i in range(28)))
    (folder / "robot_states.csv").write_text("\n".join(lines) + "\n")
    tactile = rng.integers(-500, 30000, (T, 48)).astype(np.int64)
    np.save(folder / "tactile_states.npy", tactile)
    bgr = rng.integers(0, 256, (T, 128, 128, 3), dtype=np.uint8)
    np.save(folder / "color_images.npy", bgr)
    dep = rng.integers(0, 4000, (T, 128, 128), dtype=np.uint16)
    if depth:
        np.save(folder / "depth_images.npy", dep)
    return {"q": q, "pos": pos, "quat": quat_xyzw, "tactile": tactile, "bgr": bgr, "depth": dep}


def test_import_round_trip(tmp_path):
    src = tmp_path / "src"
    raw = {
        name: write_trial(src / name, i, header=i == 0, depth=i == 0)
        for i, name in enumerate(["trial_a", "trial_b"])
    }
    out = import_real(src, tmp_path / "real.h5", split="train")
    with EpisodeReader(out) as r:
        assert r.names == ["trial_a", "trial_b"] and r.attrs["tactile_units"] == "counts"
        assert r.attrs["scenario"] == "real" and r.attrs["collection"]["quat_order"] == "xyzw"
        a = r.read("trial_a")
        assert "depth" not in r.read("trial_b")
    w = raw["trial_a"]
    # 2x2 area average of the RGB (BGR reversed) image, independently computed
    rgb = w["bgr"][..., ::-1].astype(np.float64)
    ref = rgb.reshape(T, 64, 2, 64, 2, 3).mean((2, 4))
    assert a["image"].shape == (T, 64, 64, 3) and a["image"].dtype == np.uint8
    assert np.abs(a["image"] - ref).max() <= 0.5 + 1e-9
    # taxel k, Xela axes (x, y, z) -> ours (normal=z, shear x=x, shear y=y), row-major grid
    k = 6
    row, col = divmod(k, 4)
    np.testing.assert_array_equal(a["tactile"][:, row, col, 0], w["tactile"][:, 3 * k + 2])
    np.testing.assert_array_equal(a["tactile"][:, row, col, 1], w["tactile"][:, 3 * k + 0])
    np.testing.assert_array_equal(a["tactile"][:, row, col, 2], w["tactile"][:, 3 * k + 1])
    np.testing.assert_array_equal(a["joint_pos"], w["q"])
    np.testing.assert_array_equal(a["ee_pose"][:, :3], w["pos"])
    np.testing.assert_array_equal(a["ee_pose"][:, 3], w["quat"][:, 3])  # w first
    np.testing.assert_array_equal(a["ee_pose"][:, 4:], w["quat"][:, :3])
    # 4 mm/step in x at 10 Hz = 0.04 m/s = 0.8 of the 0.05 m/s maximum; y: -0.4
    np.testing.assert_allclose(a["action"][:-1], np.tile([0.8, -0.4], (T - 1, 1)), atol=1e-5)
    assert np.all(a["action"][-1] == 0)
    assert a["depth"].shape == (T, 64, 64)
    assert set(np.unique(a["depth"][0])) <= set(np.unique(w["depth"][0]))  # nearest, no blend
    # the training loader reads it
    ds = PushDataset(out, context=2, horizon=2, val_fraction=0.0)
    assert len(ds) == 2 * (T - 4 + 1) and ds[0]["tactile"].shape == (4, 48)
    with pytest.raises(
        DataFormatError,
        match=r"ground_truth=True but \['object_pose', "
        r"'contact', 'slip'\] are absent",
    ):
        PushDataset(out, val_fraction=0.0, ground_truth=True)


def test_import_errors_and_cli(tmp_path, capsys):
    src = tmp_path / "src"
    write_trial(src / "t0", 0)
    (src / "t0" / "tactile_states.npy").unlink()
    with pytest.raises(
        DataFormatError,
        match=r"episode 't0': missing files "
        r"\['tactile_states.npy'\]",
    ):
        import_real(src, tmp_path / "x.h5")
    assert not (tmp_path / "x.h5").exists()
    np.save(src / "t0" / "tactile_states.npy", np.zeros((T, 47)))
    with pytest.raises(DataFormatError, match=r"shape \(5, 47\), expected \(5, 48\)"):
        import_real(src, tmp_path / "x.h5")
    np.save(src / "t0" / "tactile_states.npy", np.zeros((T, 48)))
    lines = (src / "t0" / "robot_states.csv").read_text().splitlines()
    (src / "t0" / "robot_states.csv").write_text(
        "\n".join(ln.rsplit(",", 1)[0] for ln in lines[1:])
    )
    with pytest.raises(DataFormatError, match="has 27 columns, expected 28"):
        import_real(src, tmp_path / "x.h5")
    with pytest.raises(ValueError, match=r"quat_order must be one of \('xyzw', 'wxyz'\)"):
        import_real(src, tmp_path / "x.h5", quat_order="zyxw")
    with pytest.raises(DataFormatError, match="no trial folders"):
        import_real(tmp_path / "src" / "t0", tmp_path / "x.h5")
    good = tmp_path / "good"
    write_trial(good / "t1", 1)
    assert importer_main([str(good), str(tmp_path / "g.h5"), "--quat-order", "wxyz"]) == 0
    assert "1 trials, 5 frames" in capsys.readouterr().out
    with EpisodeReader(tmp_path / "g.h5") as r:
        assert r.attrs["collection"]["quat_order"] == "wxyz"
    assert importer_main([str(tmp_path / "nowhere"), str(tmp_path / "n.h5")]) == 2
    assert "nowhere: not a directory" in capsys.readouterr().err
