"""Robust taxel scaling of the normaliser (signed log, for training for control)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from worldmodel.data import Normalizer


def trials(n=5, T=12, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        tac = np.zeros((T, 4, 4, 3))
        tac[1:] = rng.standard_exponential((T - 1, 4, 4, 3)) * np.array([0.5, 0.1, 0.1])
        tac[-1, 0, 0, 0] = 40.0  # one hard contact
        tac += rng.normal(size=(1, 4, 4, 3))  # a per-trial baseline
        out.append({"tactile": tac, "ee_pose": rng.random((T, 7))})
    return out


def test_signed_log_keeps_zero_sign_range_and_round_trips():
    eps = trials()
    n = Normalizer.fit(eps, tactile_scaling="signed_log")
    peak = Normalizer.fit(eps)
    assert n.tactile_scaling == "signed_log" and peak.tactile_scaling == "peak"
    assert np.all(n.tactile_knee > 0) and np.all(n.tactile_knee < n.tactile_scale)
    for ep in eps:
        base = ep["tactile"][0]
        x = n.tactile(ep["tactile"], base)
        assert np.abs(x[0]).max() == 0.0  # no contact -> exactly 0
        assert np.abs(x).max() <= 1.0 + 1e-12
        np.testing.assert_allclose(n.tactile_inverse(x, base), ep["tactile"], atol=1e-9)
        xt = n.tactile(torch.as_tensor(ep["tactile"]), torch.as_tensor(base))
        np.testing.assert_allclose(xt.numpy(), x, atol=1e-12)
    # typical contacts are not squeezed near zero by the one hard contact
    ep = eps[0]
    typical = np.median(np.abs(n.tactile(ep["tactile"], ep["tactile"][0])[1:, 0::3]))
    typical_peak = np.median(np.abs(peak.tactile(ep["tactile"], ep["tactile"][0])[1:, 0::3]))
    assert typical > 5 * typical_peak


def test_signed_log_is_stored_and_old_dicts_are_peak():
    n = Normalizer.fit(trials(), tactile_scaling="signed_log")
    back = Normalizer.from_dict(n.to_dict())
    assert back == n and back.tactile_scaling == "signed_log"
    old = Normalizer.fit(trials()).to_dict()
    old.pop("tactile_scaling")
    assert Normalizer.from_dict(old).tactile_scaling == "peak"
    with pytest.raises(ValueError, match="tactile_scaling='log'; allowed: peak, signed_log"):
        Normalizer.fit(trials(), tactile_scaling="log")
    with pytest.raises(ValueError, match="needs tactile_knee"):
        Normalizer([1, 1, 1], np.zeros(7), np.ones(7), tactile_scaling="signed_log")


@pytest.mark.parametrize("scaling", ["peak", "signed_log"])
def test_inverse_grad_is_the_derivative_of_the_inverse(scaling):
    n = Normalizer.fit(trials(), tactile_scaling=scaling)
    x = torch.linspace(-0.9, 0.9, 48, dtype=torch.float64)[None]
    base = torch.zeros(4, 4, 3, dtype=torch.float64)
    h = 1e-6
    fd = (n.tactile_inverse(x + h, base) - n.tactile_inverse(x - h, base)).reshape(1, 48) / (2 * h)
    torch.testing.assert_close(n.tactile_inverse_grad(x), fd, atol=1e-5, rtol=1e-5)
