"""A pose-space dynamics head: (state features, an action sequence) -> the object's pose change.

The world models' latent rollouts barely depend on the action (issue 24: predicted outcome
spreads about 1/15 of the simulator's). This head is the missing link, trained on
counterfactual branches (many action sequences from one state, outcomes from the simulator)
so that what varies in its targets is the action's effect. It reads a feature vector of the
current state (``controller.dynamics`` builds it: the object pose relative to the fingertip,
taxels, a world model's belief, ...; the ladder of issue 24 varies it) and the whole planned
action sequence, and predicts the cumulative pose change after every step. It never sees a
future observation: the outcome cannot leak through a posterior.

Architecture (per ensemble member, PETS-style disagreement between members)::

    features (B, F) -> standardise -> MLP (layers x hidden, SiLU) -> GRU initial state (hidden)
    actions (B, T, A) -> GRU (hidden) -> Linear -> per-step increments (B, T, 3) -> cumsum

The GRU makes the prediction at step t depend only on actions 0..t, so one head serves any
lookahead up to the trained ``horizon`` (and longer, extrapolating). Targets are standardised
per channel (x, y in m, yaw in rad) with the training set's per-step-increment scale.

``save_dynamics`` / ``load_dynamics``: a directory with config.json (config, feature names,
provenance, sha256 of the weights) + model.safetensors (weights and the normalisation buffers);
written atomically, checked on load.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from core.io import sha256_file, write_text

FORMAT = "spots-mpc-dynamics-head"
SCHEMA = 1
CONFIG_FILE, WEIGHTS_FILE = "config.json", "model.safetensors"


@dataclass(frozen=True)
class DynamicsConfig:
    """feature_names: one name per input feature (what ``controller.dynamics`` builds; checked
    when a head is used). horizon: the lookahead it is trained on (steps). members: ensemble
    size. frame: "object" (inputs and outputs rotated into the object's estimated frame) or
    "world"; recorded here so a user of the head rotates as its training data did."""

    feature_names: tuple[str, ...]
    horizon: int = 10
    hidden: int = 256
    layers: int = 2
    members: int = 5
    action_dim: int = 2
    frame: str = "object"
    blocks: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        object.__setattr__(self, "feature_names", tuple(self.feature_names))
        object.__setattr__(self, "blocks", tuple(self.blocks))
        for name in ("horizon", "hidden", "layers", "members", "action_dim"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"DynamicsConfig.{name}={v!r}; must be an integer >= 1")
        if not self.feature_names:
            raise ValueError("DynamicsConfig.feature_names is empty; a head needs input features")
        if self.frame not in ("object", "world"):
            raise ValueError(f"DynamicsConfig.frame={self.frame!r}; allowed: 'object', 'world'")

    @property
    def feature_dim(self) -> int:
        return len(self.feature_names)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["feature_names"], d["blocks"] = list(self.feature_names), list(self.blocks)
        return d


class _Member(nn.Module):
    def __init__(self, c: DynamicsConfig) -> None:
        super().__init__()
        dims = [c.feature_dim] + [c.hidden] * c.layers
        mlp: list[nn.Module] = []
        for a, b in itertools.pairwise(dims):
            mlp += [nn.Linear(a, b), nn.SiLU()]
        self.encoder = nn.Sequential(*mlp)
        self.gru = nn.GRU(c.action_dim, c.hidden, batch_first=True)
        self.out = nn.Linear(c.hidden, 3)

    def forward(self, f: Tensor, a: Tensor) -> Tensor:
        h0 = torch.tanh(self.encoder(f))[None]  # (1, B, hidden)
        y, _ = self.gru(a, h0)
        return self.out(y)  # (B, T, 3) standardised increments


class PoseDynamics(nn.Module):
    """An ensemble of ``members`` heads; ``forward(features (B, F), actions (B, T, A))`` ->
    cumulative pose change ``(members, B, T, 3)`` (x m, y m, yaw rad, in the frame the
    features were built in). ``predict`` returns the members' mean (B, T, 3) and std."""

    def __init__(self, config: DynamicsConfig) -> None:
        super().__init__()
        self.config = config
        self.members = nn.ModuleList(_Member(config) for _ in range(config.members))
        self.register_buffer("feature_mean", torch.zeros(config.feature_dim))
        self.register_buffer("feature_std", torch.ones(config.feature_dim))
        self.register_buffer("target_scale", torch.ones(3))

    def set_normalisation(self, features: Tensor, increments: Tensor) -> None:
        """Standardise inputs with the training features (N, F); scale outputs by the RMS of
        the per-step increments (N, T, 3) (floored, so a constant channel stays finite)."""
        self.feature_mean.copy_(features.mean(0))
        self.feature_std.copy_(features.std(0).clamp_min(1e-6))
        rms = increments.reshape(-1, 3).pow(2).mean(0).sqrt()
        self.target_scale.copy_(rms.clamp_min(1e-6))

    def _check(self, features: Tensor, actions: Tensor) -> None:
        c = self.config
        if features.ndim != 2 or features.shape[1] != c.feature_dim:
            raise ValueError(f"features must be (B, {c.feature_dim}); got {tuple(features.shape)}")
        ok = actions.ndim == 3 and actions.shape[2] == c.action_dim
        if not ok or features.shape[0] not in (1, actions.shape[0]):
            raise ValueError(
                f"actions must be (B, T, {c.action_dim}) with B = {features.shape[0]} (or "
                f"features of batch 1 shared by every row); got {tuple(actions.shape)}"
            )

    def forward(self, features: Tensor, actions: Tensor) -> Tensor:
        self._check(features, actions)
        if features.shape[0] == 1 and actions.shape[0] > 1:
            features = features.expand(actions.shape[0], -1)
        f = (features - self.feature_mean) / self.feature_std
        out = torch.stack([m(f, actions) for m in self.members])  # (M, B, T, 3)
        return torch.cumsum(out * self.target_scale, dim=2)

    @torch.no_grad()
    def predict(self, features: Tensor, actions: Tensor) -> tuple[Tensor, Tensor]:
        """Members' mean and std of the cumulative pose change, each (B, T, 3)."""
        was = self.training
        self.eval()
        try:
            y = self(features, actions)
        finally:
            self.train(was)
        return y.mean(0), y.std(0, unbiased=False)


@dataclass(frozen=True)
class FitConfig:
    """Training of a head: Adam at ``lr`` for ``epochs`` over minibatches of ``batch`` rows;
    each member sees its own bootstrap resample of the training states (all branches of a
    state go together, so validation states are unseen states); ``val_fraction`` of the
    states are held out and reported."""

    epochs: int = 30
    batch: int = 512
    lr: float = 1e-3
    weight_decay: float = 1e-5
    val_fraction: float = 0.15
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.epochs, int) or self.epochs < 1:
            raise ValueError(f"FitConfig.epochs={self.epochs!r}; must be an integer >= 1")
        if not isinstance(self.batch, int) or self.batch < 1:
            raise ValueError(f"FitConfig.batch={self.batch!r}; must be an integer >= 1")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"FitConfig.val_fraction={self.val_fraction!r}; allowed: [0, 1)")
        if not self.lr > 0:
            raise ValueError(f"FitConfig.lr={self.lr!r}; must be > 0")


def _loss(model: PoseDynamics, member: int, f: Tensor, a: Tensor, y: Tensor) -> Tensor:
    """MSE of the standardised per-step increments and of the standardised cumulative
    change (the second weights the end of the lookahead, where the cost reads)."""
    fn = (f - model.feature_mean) / model.feature_std
    inc = model.members[member](fn, a)
    d = torch.diff(y, dim=1, prepend=torch.zeros_like(y[:, :1])) / model.target_scale
    cum = torch.cumsum(inc, 1)
    return (inc - d).pow(2).mean() + (cum - torch.cumsum(d, 1)).pow(2).mean() / y.shape[1]


def fit_dynamics(
    config: DynamicsConfig,
    features: np.ndarray,
    actions: np.ndarray,
    targets: np.ndarray,
    fit: FitConfig = FitConfig(),
    progress: Any = None,
) -> tuple[PoseDynamics, list[dict[str, float]]]:
    """Train a head on S states with K branches each.

    features (S, F); actions (S, K, T, A); targets (S, K, T, 3) cumulative pose change after
    each step. Returns the model (eval mode) and the per-epoch history (train / val MSE of the
    cumulative change at the last step, in the targets' units). progress: an optional callable
    ``progress(epoch, row)`` (a tqdm hook)."""
    f = torch.as_tensor(np.asarray(features), dtype=torch.float32)
    a = torch.as_tensor(np.asarray(actions), dtype=torch.float32)
    y = torch.as_tensor(np.asarray(targets), dtype=torch.float32)
    s = f.shape[0]
    if f.shape != (s, config.feature_dim) or a.ndim != 4 or a.shape[0] != s:
        raise ValueError(
            f"features (S, {config.feature_dim}) and actions (S, K, T, A) must share S; got "
            f"{tuple(f.shape)} and {tuple(a.shape)}"
        )
    if y.shape != (*a.shape[:3], 3):
        raise ValueError(f"targets must be {(*a.shape[:3], 3)}; got {tuple(y.shape)}")
    if s < 2:
        raise ValueError(f"need at least 2 states to fit a head, got {s}")
    g = torch.Generator().manual_seed(fit.seed)
    torch.manual_seed(fit.seed)
    perm = torch.randperm(s, generator=g)
    n_val = round(fit.val_fraction * s)
    val, train = perm[:n_val], perm[n_val:]
    k = a.shape[1]
    model = PoseDynamics(config)
    inc = torch.diff(y[train], dim=2, prepend=torch.zeros_like(y[train][:, :, :1]))
    model.set_normalisation(f[train], inc.reshape(-1, *inc.shape[2:]))
    opt = torch.optim.Adam(model.parameters(), lr=fit.lr, weight_decay=fit.weight_decay)
    boots = [train[torch.randint(len(train), (len(train),), generator=g)] for _ in model.members]

    def rows(states: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        ff = f[states][:, None].expand(-1, k, -1).reshape(-1, f.shape[1])
        return ff, a[states].reshape(-1, *a.shape[2:]), y[states].reshape(-1, *y.shape[2:])

    def final_mse(states: Tensor) -> float:
        if len(states) == 0:
            return float("nan")
        ff, aa, yy = rows(states)
        mean, _ = model.predict(ff, aa)
        return float((mean[:, -1] - yy[:, -1]).pow(2).sum(-1).mean())

    history = []
    model.train()
    for epoch in range(fit.epochs):
        for m, boot in enumerate(boots):
            order = boot[torch.randperm(len(boot), generator=g)]
            states_per_batch = max(1, fit.batch // k)
            for i in range(0, len(order), states_per_batch):
                ff, aa, yy = rows(order[i : i + states_per_batch])
                loss = _loss(model, m, ff, aa, yy)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        row = {"epoch": epoch + 1, "train_mse": final_mse(train), "val_mse": final_mse(val)}
        history.append(row)
        if progress is not None:
            progress(epoch, row)
    model.eval()
    return model, history


def save_dynamics(directory: str | Path, model: PoseDynamics, extra: dict | None = None) -> Path:
    """Write the head to ``directory`` atomically (a temporary sibling swapped in)."""
    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.tmp-", dir=directory.parent))
    try:
        tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
        save_file(tensors, str(tmp / WEIGHTS_FILE), metadata={"format": FORMAT})
        meta = {
            "format": FORMAT,
            "schema": SCHEMA,
            "config": model.config.to_dict(),
            "extra": extra or {},
            "files": {WEIGHTS_FILE: sha256_file(tmp / WEIGHTS_FILE)},
        }
        write_text(tmp / CONFIG_FILE, json.dumps(meta, indent=1, sort_keys=True) + "\n")
        if directory.exists():
            old = directory.with_name(f".{directory.name}.old-{os.getpid()}")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(directory, old)
            os.replace(tmp, directory)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory


def read_dynamics_meta(directory: str | Path) -> dict[str, Any]:
    """config.json of a head directory, checked for format and schema."""
    p = Path(directory) / CONFIG_FILE
    if not p.is_file():
        raise ValueError(f"{directory}: no {CONFIG_FILE}; not a dynamics-head directory")
    try:
        meta = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: not valid JSON ({e})") from None
    if meta.get("format") != FORMAT or meta.get("schema") != SCHEMA:
        raise ValueError(
            f"{p}: format {meta.get('format')!r} schema {meta.get('schema')!r}; expected "
            f"{FORMAT!r} schema {SCHEMA}"
        )
    return meta


def load_dynamics(directory: str | Path) -> tuple[PoseDynamics, dict[str, Any]]:
    """(model in eval mode, config.json) of a head saved by :func:`save_dynamics`; a changed,
    truncated or mismatched weights file is refused with a ValueError naming it."""
    directory = Path(directory)
    meta = read_dynamics_meta(directory)
    w = directory / WEIGHTS_FILE
    if not w.is_file():
        raise ValueError(f"{directory}: {WEIGHTS_FILE} is missing")
    if sha256_file(w) != meta["files"].get(WEIGHTS_FILE):
        raise ValueError(f"{w}: sha256 differs from config.json's (corrupted or swapped)")
    cfg = DynamicsConfig(**meta["config"])
    model = PoseDynamics(cfg)
    try:
        state = load_file(str(w))
        model.load_state_dict(state, strict=True)
    except (SafetensorError, RuntimeError) as e:
        raise ValueError(f"{w}: does not fit the head config.json describes ({e})") from None
    model.eval()
    return model, meta
