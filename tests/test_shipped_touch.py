"""The shipped touch step model (checkpoints/touch/, the learned touch filter's model of the
`vision-touch-primitive` arm): provenance, the seen-patch fit, and its recorded outputs and
figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.patches import SEEN_PATCHES, UNSEEN_PATCHES
from worldmodel.models.touch_step import POSE_DIM, in_contact, load_touch_step

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "touch"


def test_shipped_touch_model_records_its_provenance_and_never_saw_a_corner():
    model, meta = load_touch_step(SHIPPED)  # checks the weights' sha256
    ex = meta["extra"]
    assert set(model.config.patches) == set(SEEN_PATCHES)
    assert not set(model.config.patches) & set(UNSEEN_PATCHES)
    assert model.config.taxel_sigma > 0
    assert len(ex["data"]) >= 50 and all(len(f["sha256"]) == 64 for f in ex["data"])
    for key in ("command", "code_version", "time", "machine", "fit", "history"):
        assert ex[key], key
    assert ex["scores"]["held_out"]["taxel_rmse_contact"] == pytest.approx(model.config.taxel_sigma)


# A few float32 MLP layers: its outputs on the stored inputs differ across CPU kernels only in
# the last bits. The tolerance, 1e-6 m / rad and 1e-5 N absolute, is 0.1% of a typical
# one-step change (1 mm) and of a typical contact reading (0.2 N) over 100.
@pytest.mark.numerics
def test_shipped_touch_model_reproduces_its_recorded_outputs_and_figures():
    model, meta = load_touch_step(SHIPPED)
    with np.load(SHIPPED / "reproduce.npz") as r:
        pred = model.predict(r["features"])[0]
        np.testing.assert_allclose(pred[:, :POSE_DIM], r["predicted"][:, :POSE_DIM], rtol=0,
                                   atol=1e-6)  # fmt: skip
        np.testing.assert_allclose(pred[:, POSE_DIM:], r["predicted"][:, POSE_DIM:], rtol=0,
                                   atol=1e-5)  # fmt: skip
        y = r["targets"].astype(np.float64)
    # far better than "the box stands still", and the taxels in contact near the recorded sigma
    err = np.linalg.norm(pred[:, :2] - y[:, :2], axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.5 * np.sqrt(np.mean(np.sum(y[:, :2] ** 2, 1)))
    c = in_contact(y[:, POSE_DIM:])
    rmse = np.sqrt(np.mean((pred[c, POSE_DIM:] - y[c, POSE_DIM:]) ** 2))
    assert rmse == pytest.approx(meta["config"]["taxel_sigma"], rel=0.35)
