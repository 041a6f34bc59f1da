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

    features (S, F) -> standardise -> encoder MLP (layers x hidden, SiLU) -> e (S, hidden)
    cat(e, actions (S, K, T*A)) -> decoder MLP (layers x hidden) -> increments (S, K, T, 3)
    -> cumulative sum over T

The state is encoded once and shared by its K candidates (the planner's case, and training's:
K branches per state), so a head costs about one small MLP per candidate. It reads the whole
sequence of exactly ``horizon`` actions (a planner plans that many steps; ``rollout`` refuses
another length). Targets are standardised per channel (x, y in m, yaw in rad) by the RMS of
the training set's per-step increments.

``save_dynamics`` / ``load_dynamics``: a directory with config.json (config, feature names,
provenance, sha256 of the weights) + model.safetensors (weights and the normalisation buffers);
written atomically, checked on load.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from worldmodel.models.blocks import mlp
from worldmodel.models.module_dir import (
    load_module_weights,
    read_module_meta,
    save_module_dir,
)

FORMAT = "spots-mpc-dynamics-head"
SCHEMA = 1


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
        self.horizon = c.horizon
        self.encoder = mlp([c.feature_dim] + [c.hidden] * c.layers)
        self.decoder = mlp([c.hidden + c.horizon * c.action_dim] + [c.hidden] * c.layers
                            + [c.horizon * 3])  # fmt: skip

    def forward(self, f: Tensor, a: Tensor) -> Tensor:
        """f (S, F) standardised, a (S, K, T, A) -> standardised increments (S, K, T, 3)."""
        s, k, t = a.shape[:3]
        e = torch.nn.functional.silu(self.encoder(f))[:, None].expand(s, k, -1)
        y = self.decoder(torch.cat([e, a.reshape(s, k, -1)], -1))
        return y.reshape(s, k, t, 3)


class PoseDynamics(nn.Module):
    """An ensemble of ``members`` heads; ``forward(features (S, F), actions (S, K, T, A))`` ->
    cumulative pose change ``(members, S, K, T, 3)`` (x m, y m, yaw rad, in the frame the
    features were built in; T = ``config.horizon``). ``predict(features (F,), actions (K, T,
    A))`` returns the members' mean (K, T, 3) and std for one state's candidates."""

    def __init__(self, config: DynamicsConfig) -> None:
        super().__init__()
        self.config = config
        self.members = nn.ModuleList(_Member(config) for _ in range(config.members))
        self.register_buffer("feature_mean", torch.zeros(config.feature_dim))
        self.register_buffer("feature_std", torch.ones(config.feature_dim))
        self.register_buffer("target_scale", torch.ones(3))

    def set_normalisation(self, features: Tensor, increments: Tensor) -> None:
        """Standardise inputs with the training features (S, F); scale outputs by the RMS of
        the per-step increments (..., 3) (floored, so a constant channel stays finite)."""
        self.feature_mean.copy_(features.mean(0))
        self.feature_std.copy_(features.std(0).clamp_min(1e-6))
        rms = increments.reshape(-1, 3).pow(2).mean(0).sqrt()
        self.target_scale.copy_(rms.clamp_min(1e-6))

    def _check(self, features: Tensor, actions: Tensor) -> None:
        c = self.config
        if features.ndim != 2 or features.shape[1] != c.feature_dim:
            raise ValueError(f"features must be (S, {c.feature_dim}); got {tuple(features.shape)}")
        want = (features.shape[0], actions.shape[1] if actions.ndim == 4 else -1, c.horizon,
                c.action_dim)  # fmt: skip
        if actions.ndim != 4 or tuple(actions.shape) != want:
            raise ValueError(
                f"actions must be (S={want[0]}, K, T={c.horizon}, A={c.action_dim}) (the head "
                f"reads exactly its trained horizon); got {tuple(actions.shape)}"
            )

    def standardise(self, features: Tensor) -> Tensor:
        return (features - self.feature_mean) / self.feature_std

    def forward(self, features: Tensor, actions: Tensor) -> Tensor:
        self._check(features, actions)
        f = self.standardise(features)
        out = torch.stack([m(f, actions) for m in self.members])  # (M, S, K, T, 3)
        return torch.cumsum(out * self.target_scale, dim=3)

    @torch.no_grad()
    def predict(self, features: Tensor, actions: Tensor) -> tuple[Tensor, Tensor]:
        """One state's features (F,) and candidates (K, T, A) -> the members' mean and std
        of the cumulative pose change, each (K, T, 3)."""
        was = self.training
        self.eval()
        try:
            y = self(features.reshape(1, -1), actions[None])[:, 0]
        finally:
            self.train(was)
        return y.mean(0), y.std(0, unbiased=False)


@dataclass(frozen=True)
class FitConfig:
    """Training of a head: Adam at ``lr`` for ``epochs`` over minibatches of about ``batch``
    rows (whole states: rows = states x branches); each member sees its own bootstrap resample
    of the training states (all branches of a state go together, so validation states are
    unseen states); ``val_fraction`` of the states are held out and reported."""

    epochs: int = 20
    batch: int = 4096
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
    """MSE of the standardised per-step increments and of the standardised cumulative change
    (the second weights the end of the lookahead, where the cost reads). f (S, F), a (S, K, T,
    A), y (S, K, T, 3) cumulative targets."""
    inc = model.members[member](model.standardise(f), a)
    d = torch.diff(y, dim=2, prepend=torch.zeros_like(y[:, :, :1])) / model.target_scale
    err_cum = torch.cumsum(inc - d, 2)
    return (inc - d).pow(2).mean() + err_cum.pow(2).mean() / y.shape[2]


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
    each step. The held-out states are the first ``round(val_fraction * S)`` of
    ``torch.randperm(S)`` under ``fit.seed``. Returns the model (eval mode) and the per-epoch
    history (train / val mean squared error of the final change, x, y and yaw summed, in the
    targets' units). progress: an optional callable ``progress(epoch, row)`` (a tqdm hook)."""
    f = torch.as_tensor(np.asarray(features), dtype=torch.float32)
    a = torch.as_tensor(np.asarray(actions), dtype=torch.float32)
    y = torch.as_tensor(np.asarray(targets), dtype=torch.float32)
    s = f.shape[0]
    if f.shape != (s, config.feature_dim) or a.ndim != 4 or a.shape[0] != s:
        raise ValueError(
            f"features (S, {config.feature_dim}) and actions (S, K, T, A) must share S; got "
            f"{tuple(f.shape)} and {tuple(a.shape)}"
        )
    if a.shape[2] != config.horizon or y.shape != (*a.shape[:3], 3):
        raise ValueError(
            f"actions (S, K, T={config.horizon}, A) and targets (S, K, T, 3) expected; got "
            f"{tuple(a.shape)} and {tuple(y.shape)}"
        )
    if s < 2:
        raise ValueError(f"need at least 2 states to fit a head, got {s}")
    torch.manual_seed(fit.seed)
    g = torch.Generator().manual_seed(fit.seed)
    perm = torch.randperm(s, generator=g)
    n_val = round(fit.val_fraction * s)
    val, train = perm[:n_val], perm[n_val:]
    model = PoseDynamics(config)
    inc = torch.diff(y[train], dim=2, prepend=torch.zeros_like(y[train][:, :, :1]))
    model.set_normalisation(f[train], inc)
    opt = torch.optim.Adam(model.parameters(), lr=fit.lr, weight_decay=fit.weight_decay)
    boots = [train[torch.randint(len(train), (len(train),), generator=g)] for _ in model.members]
    per_batch = max(1, fit.batch // a.shape[1])  # states per minibatch

    def final_mse(states: Tensor) -> float:
        if len(states) == 0:
            return float("nan")
        with torch.no_grad():
            mean = model(f[states], a[states]).mean(0)
        return float((mean[:, :, -1] - y[states][:, :, -1]).pow(2).sum(-1).mean())

    history = []
    for epoch in range(fit.epochs):
        model.train()
        for m, boot in enumerate(boots):
            order = boot[torch.randperm(len(boot), generator=g)]
            for i in range(0, len(order), per_batch):
                idx = order[i : i + per_batch]
                loss = _loss(model, m, f[idx], a[idx], y[idx])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        model.eval()
        row = {"epoch": epoch + 1, "train_mse": final_mse(train), "val_mse": final_mse(val)}
        history.append(row)
        if progress is not None:
            progress(epoch, row)
    return model, history


def save_dynamics(directory: str | Path, model: PoseDynamics, extra: dict | None = None) -> Path:
    """Write the head to ``directory`` atomically (a temporary sibling swapped in)."""
    return save_module_dir(directory, model, FORMAT, SCHEMA, model.config.to_dict(), extra)


def read_dynamics_meta(directory: str | Path) -> dict[str, Any]:
    """config.json of a head directory, checked for format and schema."""
    return read_module_meta(directory, FORMAT, SCHEMA, "dynamics-head")


def load_dynamics(directory: str | Path) -> tuple[PoseDynamics, dict[str, Any]]:
    """(model in eval mode, config.json) of a head saved by :func:`save_dynamics`; a changed,
    truncated or mismatched weights file is refused with a ValueError naming it."""
    meta = read_dynamics_meta(directory)
    model = PoseDynamics(DynamicsConfig(**meta["config"]))
    load_module_weights(directory, meta, model, "head")
    return model, meta
