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
- ``yaw_deg``: the box's yaw modulo 180 deg in the world, predicted as (cos 2 yaw, sin 2 yaw)
  and scored as the angle between;
- ``face_deg``: the same modulo 90 deg (cos 4 yaw, sin 4 yaw): the angle between the pad,
  whose orientation is fixed (it faces table +x), and whichever face of the box it meets. It
  is what a flat pad can feel: the yaw less the 90 deg ambiguity of which face it touches;
- ``patch_error``: the hidden friction patch misclassified (the share of states; regressed as
  a one-hot, "no patch" a class of its own, the largest entry taken): what decides how the
  box turns, which the camera would have watched.

Regressors: ``prior`` (the mean; the circular mean for yaw), ``ridge`` on the taxels
(standardised; the penalty picked from ``--ridge`` on the training folds' own held-out
episodes), ``mlp`` (48 -> 2 x 256 SiLU, Adam, ``--epochs``) on the same; and
``ridge-normal`` on the 16 normal forces alone; ``--beliefs NAME ...`` adds ``ridge:NAME``, the
same ridge on a recorded world-model belief (``belief_NAME``, filtered over the whole episode:
ACTP's reads touch and the fingertip only, so its row is what touch's history adds). Per
target: mean absolute error with a 95% interval (bootstrap over whole held-out episodes), its
ratio to the prior's (1 = no information), and paired differences (every row against the
prior, each belief against the single reading and against the other beliefs) with their
intervals and two-sided p from the same episode bootstrap.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from benchmarks.stats import cluster_means
from benchmarks.train_dynamics import load_branch_data
from core.cli import UsageError, cli_main, option
from core.io import check_writable, write_json

PROG = "touch_information"
TARGETS = ("contact_x_cm", "contact_y_cm", "yaw_deg", "face_deg", "patch_error")
REGRESSORS = ("prior", "ridge-normal", "ridge", "mlp")
BOOTSTRAP = 2000  # resamples of the episodes


@dataclass
class TouchInfoConfig:
    """The branch data, the in-contact threshold and the regressors' settings."""

    data: list[Path] = option(help="dynamics_data.py folders", positional=True)
    min_normal: float = option(0.2, help="in contact: summed normal force >= this (N)")
    folds: int = option(5, help="folds over episodes (held-out whole episodes)")
    ridge: list[float] = option(
        default_factory=lambda: [1.0, 10.0, 100.0, 1000.0],
        help="ridge penalties to pick from (standardised inputs; by the training folds' "
        "own held-out episodes)",
    )
    epochs: int = option(300, help="MLP epochs")
    beliefs: list[str] = option(
        default_factory=list, help="also ridge on these recorded beliefs (belief_NAME), e.g. actp"
    )
    seed: int = option(0, help="seed of the MLP and the bootstrap")
    json: Path | None = option(None, help="also write the table here (JSON)")

    def __post_init__(self) -> None:
        if self.min_normal <= 0:
            raise ValueError(f"--min-normal must be > 0 N, got {self.min_normal}")
        if self.folds < 2:
            raise ValueError(f"--folds must be >= 2, got {self.folds}")
        if not self.ridge or min(self.ridge) < 0:
            raise ValueError(f"--ridge: penalties >= 0, at least one; got {self.ridge}")
        if self.epochs < 1:
            raise ValueError(f"--epochs must be >= 1, got {self.epochs}")


def contact_targets(
    ee_xy: np.ndarray, obj: np.ndarray, patch: np.ndarray | None = None
) -> np.ndarray:
    """(S, 6 + P + 1): the fingertip in the box's frame (x, y, m), (cos 2 yaw, sin 2 yaw) and
    (cos 4 yaw, sin 4 yaw), with the box's yaw taken modulo 180 deg (its half-turn symmetric
    footprint) for the frame; then the hidden patch as a one-hot (S, P) (the branch data's
    ``patch``; zeros for none) with a last column for "no patch". patch None: (S, 6)."""
    yaw = np.remainder(obj[:, 2] + math.pi / 2, math.pi) - math.pi / 2
    d = ee_xy - obj[:, :2]
    c, s = np.cos(yaw), np.sin(yaw)
    x = c * d[:, 0] + s * d[:, 1]
    y = -s * d[:, 0] + c * d[:, 1]
    pose = np.stack(
        [x, y, np.cos(2 * yaw), np.sin(2 * yaw), np.cos(4 * yaw), np.sin(4 * yaw)], axis=1
    )
    if patch is None:
        return pose
    patch = np.asarray(patch, dtype=np.float64)
    return np.concatenate([pose, patch, 1.0 - patch.sum(1, keepdims=True)], axis=1)


def errors(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """(S, 5) errors from (S, 6 + P + 1) targets: absolute contact x, y (cm), yaw modulo 180
    deg and face angle modulo 90 deg (deg), and the patch misclassified (1) or not (0) (the
    largest of the predicted one-hot's entries)."""
    pos = 100 * np.abs(pred[:, :2] - true[:, :2])

    def angle(k: int, period: float) -> np.ndarray:
        a = np.arctan2(pred[:, k + 1], pred[:, k]) - np.arctan2(true[:, k + 1], true[:, k])
        return np.degrees(np.abs(np.remainder(a + math.pi, 2 * math.pi) - math.pi)) / period

    wrong = np.argmax(pred[:, 6:], 1) != np.argmax(true[:, 6:], 1)
    return np.concatenate(
        [pos, angle(2, 2)[:, None], angle(4, 4)[:, None], wrong[:, None].astype(np.float64)], 1
    )


def ridge_cv_fit(x: np.ndarray, y: np.ndarray, groups: np.ndarray, lams: list[float]):
    """Ridge with the penalty of ``lams`` that scores best (squared error) on a fifth of the
    groups held out from the others, refitted on all; returns predict(x) -> y."""
    g = np.unique(groups)
    inner = np.isin(groups, g[:: max(2, min(5, len(g)))])
    if len(lams) == 1 or inner.all() or not inner.any():
        return ridge_fit(x, y, lams[0] if len(lams) == 1 else float(np.median(lams)))
    scale = y[~inner].std(0) + 1e-9  # every target counts alike in the choice
    sse = [
        (((ridge_fit(x[~inner], y[~inner], lam)(x[inner]) - y[inner]) / scale) ** 2).sum()
        for lam in lams
    ]
    return ridge_fit(x, y, lams[int(np.argmin(sse))])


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


def fit(name: str, x: np.ndarray, y: np.ndarray, groups: np.ndarray, cfg: TouchInfoConfig):
    """A regressor by name, fitted on taxel inputs x (S, 48) (``ridge:NAME``: a belief's) of
    the episodes ``groups`` (S,)."""
    if name == "prior":
        return prior_fit(x, y)
    if name == "ridge-normal":
        # channel 0 of each taxel: the normal force
        f = ridge_cv_fit(x[:, 0::3], y, groups, cfg.ridge)
        return lambda q: f(q[:, 0::3])
    if name == "ridge" or name.startswith("ridge:"):
        return ridge_cv_fit(x, y, groups, cfg.ridge)
    return mlp_fit(x, y, cfg.epochs, cfg.seed)


def in_contact(
    data: dict, min_normal: float, beliefs: tuple[str, ...] = ()
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """({"taxels": (S', 48), belief name: (S', D)}, targets (S', 6 + P + 1)
    (``contact_targets``), episode ids (S',)) of the in-contact states of branch data
    (``load_branch_data``'s arrays over S states)."""
    tax = np.asarray(data["taxels"], dtype=np.float64)
    keep = tax[..., 0].sum((1, 2)) >= min_normal
    x = {"taxels": tax.reshape(len(tax), -1)[keep]}
    for b in beliefs:
        if f"belief_{b}" not in data:
            have = sorted(k.removeprefix("belief_") for k in data if k.startswith("belief_"))
            raise UsageError(f"--beliefs {b}: the data records no belief_{b} (it has {have})")
        x[b] = np.asarray(data[f"belief_{b}"], dtype=np.float64)[keep]
    y = contact_targets(np.asarray(data["ee_xy"])[keep], np.asarray(data["obj_true"])[keep],
                        np.asarray(data["patch"])[keep])  # fmt: skip
    return x, y, np.asarray(data["episode"])[keep]


def interval(means: np.ndarray) -> list[float]:
    return [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]


def paired(a: np.ndarray, b: np.ndarray, episode: np.ndarray, rng) -> dict:
    """Mean of a - b (S,) with its episode-bootstrap 95% interval and two-sided p (the share
    of the 2,000 resamples on the other side of 0, doubled; 0 means p < 1 / 2,000)."""
    means = cluster_means(a - b, episode, BOOTSTRAP, rng)
    p = 2 * min(float((means <= 0).mean()), float((means >= 0).mean()))
    return {"diff": float((a - b).mean()), "ci": interval(means), "p": min(1.0, p)}


def score(
    x: dict[str, np.ndarray], y: np.ndarray, episode: np.ndarray, cfg: TouchInfoConfig
) -> dict:
    """Held-out absolute errors of every regressor (``REGRESSORS`` on ``x["taxels"]``, then
    ``ridge:NAME`` on ``x[NAME]`` for every other input), fold by fold over episodes."""
    names = {r: "taxels" for r in REGRESSORS} | {f"ridge:{b}": b for b in x if b != "taxels"}
    eps = np.unique(episode)
    if len(eps) < cfg.folds:
        raise UsageError(
            f"{len(eps)} episodes with contact states; --folds {cfg.folds} needs as many"
        )
    rng = np.random.default_rng(cfg.seed)
    fold_of = dict(zip(rng.permutation(eps).tolist(), np.arange(len(eps)) % cfg.folds, strict=True))
    fold = np.array([fold_of[e] for e in episode.tolist()])
    err = {r: np.zeros((len(y), len(TARGETS))) for r in names}
    for k in tqdm(range(cfg.folds), desc="folds", unit="fold"):
        tr, te = fold != k, fold == k
        for r, inp in names.items():
            f = fit(r, x[inp][tr], y[tr], episode[tr], cfg)
            err[r][te] = errors(f(x[inp][te]), y[te])
    out: dict = {"rows": {}, "paired": {}}
    for r in names:
        out["rows"][r] = {}
        for j, t in enumerate(TARGETS):
            mae = float(err[r][:, j].mean())
            out["rows"][r][t] = {
                "mae": mae,
                "ci": interval(cluster_means(err[r][:, j], episode, BOOTSTRAP, rng)),
                "vs_prior": mae / float(err["prior"][:, j].mean()),
            }
    # Each row against the prior; each belief against the single reading and the others.
    beliefs = [r for r in names if r.startswith("ridge:")]
    pairs = [(r, "prior") for r in names if r != "prior"] + [(b, "ridge") for b in beliefs]
    pairs += [(a, b) for i, a in enumerate(beliefs) for b in beliefs[i + 1 :]]
    for a, b in pairs:
        out["paired"][f"{a} - {b}"] = {
            t: paired(err[a][:, j], err[b][:, j], episode, rng) for j, t in enumerate(TARGETS)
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
    x, y, episode = in_contact(data, cfg.min_normal, tuple(cfg.beliefs))
    if len(y) == 0:
        raise UsageError(f"no state with a summed normal force >= {cfg.min_normal} N")
    scored = score(x, y, episode, cfg)
    rows = scored["rows"]
    n_eps = len(np.unique(episode))
    print(
        f"{len(y)} in-contact states of {n_eps} episodes ({len(data['obj_true'])} states); "
        "held-out MAE [95% CI] (ratio to the prior)"
    )
    print("| regressor | " + " | ".join(TARGETS) + " |")
    print("|---" * (len(TARGETS) + 1) + "|")
    for r in rows:
        cells = [
            f"{v['mae']:.2f} [{v['ci'][0]:.2f}, {v['ci'][1]:.2f}] ({v['vs_prior']:.2f})"
            for v in (rows[r][t] for t in TARGETS)
        ]
        print(f"| {r} | " + " | ".join(cells) + " |")
    print("\npaired (episode bootstrap): mean difference of absolute errors [95% CI], p")
    print("| pair | " + " | ".join(TARGETS) + " |")
    print("|---" * (len(TARGETS) + 1) + "|")
    for pair, v in scored["paired"].items():
        cells = [
            f"{d['diff']:+.2f} [{d['ci'][0]:+.2f}, {d['ci'][1]:+.2f}], "
            + (f"p {d['p']:.3g}" if d["p"] > 0 else "p < 5e-4")
            for d in (v[t] for t in TARGETS)
        ]
        print(f"| {pair} | " + " | ".join(cells) + " |")
    out = {
        "data": [str(p) for p in cfg.data],
        "files": len(files),
        "states": len(data["obj_true"]),
        "contact_states": len(y),
        "episodes": n_eps,
        "config": {
            k: (str(v) if isinstance(v, Path) else v) for k, v in vars(cfg).items() if k != "data"
        },
        "rows": rows,
        "paired": scored["paired"],
    }
    if cfg.json:
        write_json(cfg.json, out)
    return out


def main(argv: list[str] | None = None) -> int:
    """The CLI: 0 on success, 2 for bad input (one line on stderr), 130 on Ctrl-C."""
    return cli_main(TouchInfoConfig, run, argv, prog=PROG, description=__doc__, resumable=False)


if __name__ == "__main__":
    sys.exit(main())
