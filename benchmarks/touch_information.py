"""How much one taxel reading says about where the box is: touch's pose information.

    python benchmarks/touch_information.py data/dynamics/occ2 data/dynamics/occ3 \\
        --json results/touch_information.json

Under occlusion (issue 25) touch is the only live sense of the box. This diagnostic bounds what
a single reading can tell: on the in-contact states of branch data (``dynamics_data.py``
folders; summed normal force of the pad >= ``--min-normal``), regressors from the 48 taxel
values (minus the episode's first reading, as the heads read them) predict the box's pose
relative to the fingertip, and are scored on held-out episodes (``--folds``-fold, whole
episodes per fold) against the prior (the training folds' mean):

- ``contact_x_cm`` / ``contact_y_cm``: the fingertip in the box's frame (where on the box it
  touches; the box's yaw is taken modulo 180 deg, since its footprint, and so any touch, is
  symmetric under a half turn);
- ``yaw_deg``: the box's yaw modulo 180 deg in the world (the pad's orientation is fixed:
  it faces table +x), predicted as (cos 2 yaw, sin 2 yaw) and scored as the angle between.

Regressors: ``prior`` (the mean; the circular mean for yaw), ``ridge`` on the taxels
(standardised, ``--ridge``), ``mlp`` (48 -> 2 x 256 SiLU, Adam, ``--epochs``) on the same; and
``ridge-normal`` on the 16 normal forces alone. Per target: mean absolute error with a 95%
bootstrap interval over held-out states, and its ratio to the prior's (1 = no information).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from benchmarks.train_dynamics import load_branch_data
from core.cli import UsageError, cli_main, option
from core.io import check_writable, write_json

PROG = "touch_information"
TARGETS = ("contact_x_cm", "contact_y_cm", "yaw_deg")
REGRESSORS = ("prior", "ridge-normal", "ridge", "mlp")


@dataclass
class TouchInfoConfig:
    """The branch data, the in-contact threshold and the regressors' settings."""

    data: list[Path] = option(help="dynamics_data.py folders", positional=True)
    min_normal: float = option(0.2, help="in contact: summed normal force >= this (N)")
    folds: int = option(5, help="folds over episodes (held-out whole episodes)")
    ridge: float = option(1.0, help="ridge penalty (standardised inputs)")
    epochs: int = option(300, help="MLP epochs")
    seed: int = option(0, help="seed of the MLP and the bootstrap")
    json: Path | None = option(None, help="also write the table here (JSON)")

    def __post_init__(self) -> None:
        if self.min_normal <= 0:
            raise ValueError(f"--min-normal must be > 0 N, got {self.min_normal}")
        if self.folds < 2:
            raise ValueError(f"--folds must be >= 2, got {self.folds}")
        if self.ridge < 0:
            raise ValueError(f"--ridge must be >= 0, got {self.ridge}")
        if self.epochs < 1:
            raise ValueError(f"--epochs must be >= 1, got {self.epochs}")


def contact_targets(ee_xy: np.ndarray, obj: np.ndarray) -> np.ndarray:
    """(S, 4): the fingertip in the box's frame (x, y, m) and (cos 2 yaw, sin 2 yaw), with the
    box's yaw taken modulo 180 deg (its half-turn symmetric footprint)."""
    yaw = np.remainder(obj[:, 2] + math.pi / 2, math.pi) - math.pi / 2
    d = ee_xy - obj[:, :2]
    c, s = np.cos(yaw), np.sin(yaw)
    x = c * d[:, 0] + s * d[:, 1]
    y = -s * d[:, 0] + c * d[:, 1]
    return np.stack([x, y, np.cos(2 * yaw), np.sin(2 * yaw)], axis=1)


def errors(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """(S, 3) absolute errors: contact x, y (cm) and yaw (deg) from (S, 4) targets."""
    pos = 100 * np.abs(pred[:, :2] - true[:, :2])
    a = np.arctan2(pred[:, 3], pred[:, 2]) - np.arctan2(true[:, 3], true[:, 2])
    yaw = np.degrees(np.abs(np.remainder(a + math.pi, 2 * math.pi) - math.pi)) / 2
    return np.concatenate([pos, yaw[:, None]], axis=1)


def ridge_fit(x: np.ndarray, y: np.ndarray, lam: float):
    """Ridge regression on standardised inputs; returns predict(x) -> y."""
    mu, sd = x.mean(0), x.std(0) + 1e-9
    z = np.c_[(x - mu) / sd, np.ones(len(x))]
    reg = lam * np.eye(z.shape[1])
    reg[-1, -1] = 0.0  # the intercept is not penalised
    w = np.linalg.solve(z.T @ z + reg, z.T @ y)
    return lambda q: np.c_[(q - mu) / sd, np.ones(len(q))] @ w


def mlp_fit(x: np.ndarray, y: np.ndarray, epochs: int, seed: int):
    """A 2 x 256 SiLU MLP on standardised inputs and targets (MSE, Adam, batches of 128)."""
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    xt, yt = torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(y, dtype=torch.float32)
    mu, sd = xt.mean(0), xt.std(0) + 1e-6
    ym, ys = yt.mean(0), yt.std(0) + 1e-6
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], 256), torch.nn.SiLU(),
        torch.nn.Linear(256, 256), torch.nn.SiLU(), torch.nn.Linear(256, y.shape[1]),
    )  # fmt: skip
    opt = torch.optim.Adam(net.parameters(), 1e-3, weight_decay=1e-5)
    xs, ysd = (xt - mu) / sd, (yt - ym) / ys
    for _ in range(epochs):
        perm = torch.randperm(len(xs), generator=g)
        for b in range(0, len(xs), 128):
            i = perm[b : b + 128]
            loss = (net(xs[i]) - ysd[i]).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()

    def predict(q: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out = net((torch.as_tensor(q, dtype=torch.float32) - mu) / sd) * ys + ym
        return out.double().numpy()

    return predict


def prior_fit(x: np.ndarray, y: np.ndarray):
    """The training mean (for (cos, sin) the circular mean's direction)."""
    m = y.mean(0)
    return lambda q: np.repeat(m[None], len(q), 0)


def fit(name: str, x: np.ndarray, y: np.ndarray, cfg: TouchInfoConfig):
    if name == "prior":
        return prior_fit(x, y)
    if name == "ridge-normal":
        f = ridge_fit(x[:, 0::3], y, cfg.ridge)  # channel 0 of each taxel: the normal force
        return lambda q: f(q[:, 0::3])
    if name == "ridge":
        return ridge_fit(x, y, cfg.ridge)
    return mlp_fit(x, y, cfg.epochs, cfg.seed)


def in_contact(
    data: dict, episode: np.ndarray, min_normal: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(inputs (S', 48), targets (S', 4), episode ids (S',)) of the in-contact states of
    branch data (``load_branch_data``'s arrays over S states; episode (S,): each state's
    episode)."""
    tax = np.asarray(data["taxels"], dtype=np.float64)
    keep = tax[..., 0].sum((1, 2)) >= min_normal
    x = tax.reshape(len(tax), -1)[keep]
    y = contact_targets(np.asarray(data["ee_xy"])[keep], np.asarray(data["obj_true"])[keep])
    return x, y, episode[keep]


def bootstrap_ci(v: np.ndarray, rng: np.random.Generator, n: int = 2000) -> list[float]:
    idx = rng.integers(0, len(v), (n, len(v)))
    means = v[idx].mean(1)
    return [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]


def score(x: np.ndarray, y: np.ndarray, episode: np.ndarray, cfg: TouchInfoConfig) -> dict:
    """Held-out absolute errors of every regressor, fold by fold over episodes."""
    eps = np.unique(episode)
    if len(eps) < cfg.folds:
        raise UsageError(
            f"{len(eps)} episodes with contact states; --folds {cfg.folds} needs as many"
        )
    rng = np.random.default_rng(cfg.seed)
    fold_of = dict(zip(rng.permutation(eps).tolist(), np.arange(len(eps)) % cfg.folds, strict=True))
    fold = np.array([fold_of[e] for e in episode.tolist()])
    err = {r: np.zeros((len(x), 3)) for r in REGRESSORS}
    for k in tqdm(range(cfg.folds), desc="folds", unit="fold"):
        tr, te = fold != k, fold == k
        for r in REGRESSORS:
            err[r][te] = errors(fit(r, x[tr], y[tr], cfg)(x[te]), y[te])
    out = {}
    for r in REGRESSORS:
        out[r] = {}
        for j, t in enumerate(TARGETS):
            mae = float(err[r][:, j].mean())
            out[r][t] = {
                "mae": mae,
                "ci": bootstrap_ci(err[r][:, j], rng),
                "vs_prior": mae / float(err["prior"][:, j].mean()),
            }
    return out


def run(cfg: TouchInfoConfig) -> dict:
    if cfg.json is not None:
        try:
            check_writable(cfg.json, "--json")
        except ValueError as e:
            raise UsageError(str(e)) from None
    torch.set_num_threads(1)
    data, files = load_branch_data(cfg.data)
    # load_branch_data repeats each episode's goal over its states, in file order.
    new = np.r_[True, np.any(data["goal"][1:] != data["goal"][:-1], axis=1)]
    x, y, episode = in_contact(data, np.cumsum(new) - 1, cfg.min_normal)
    if len(x) == 0:
        raise UsageError(f"no state with a summed normal force >= {cfg.min_normal} N")
    rows = score(x, y, episode, cfg)
    n_eps = len(np.unique(episode))
    print(
        f"{len(x)} in-contact states of {n_eps} episodes ({len(data['obj_true'])} states); "
        "held-out MAE [95% CI] (ratio to the prior)"
    )
    print("| regressor | " + " | ".join(TARGETS) + " |")
    print("|---" * (len(TARGETS) + 1) + "|")
    for r in REGRESSORS:
        cells = [
            f"{v['mae']:.2f} [{v['ci'][0]:.2f}, {v['ci'][1]:.2f}] ({v['vs_prior']:.2f})"
            for v in (rows[r][t] for t in TARGETS)
        ]
        print(f"| {r} | " + " | ".join(cells) + " |")
    out = {
        "data": [str(p) for p in cfg.data],
        "files": len(files),
        "states": len(data["obj_true"]),
        "contact_states": len(x),
        "episodes": n_eps,
        "config": {
            k: (str(v) if isinstance(v, Path) else v) for k, v in vars(cfg).items() if k != "data"
        },
        "rows": rows,
    }
    if cfg.json:
        write_json(cfg.json, out)
    return out


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    return cli_main(TouchInfoConfig, run, argv, prog=PROG, description=__doc__, resumable=False)


if __name__ == "__main__":
    sys.exit(main())
