"""The touch step model: what one push step does to the box and what the fingertip feels, under a
hypothesis about the hidden friction patch.

The touch bracket (``controller.predictors.OraclePredictor(belief="touch")``) names the hidden
patch within a few steps of contact by comparing the felt taxels with what the simulator says
each patch would make them read. This model is its learned counterpart: trained on one-step
counterfactuals (``benchmarks/dynamics_data.py --touch-steps``: every sample's action simulated
under every seen patch from the same state), it predicts, for one state, action and patch,

- the box's pose change over the step (object frame: x, y in m, yaw in rad) and
- the 48 taxel values the step reads (N, the fingertip's fixed frame, as ``obs["tactile"]``),

so a filter (``controller.touch_filter``) can carry one box pose per hypothesis through an
occlusion and weigh the hypotheses by how well each predicts what is felt.

The patch enters as its grid cell (``PATCH_CELLS``: ix, iy in the object frame) and a flag
(no patch: 0, 0, 0), not as a one-hot, so a model trained on the centre, the edges and no patch
can be asked about a corner (1, 1): the unseen patches of the benchmark are a question of
generalisation, as in the paper.

Inputs (``TOUCH_FEATURES``, built by :func:`touch_features`; the frame is the box's yaw, so
pushing is learned once for every box orientation):

====================  ==============================================================
rel_x, rel_y          box position minus fingertip, in the box frame (m)
frame_cos, frame_sin  the box's yaw (the taxels are in the fingertip's fixed frame)
prev_ax, prev_ay      the last executed action, in the box frame (action units)
ax, ay                the action of the step, in the box frame (action units)
patch_ix, patch_iy    the hypothesis' grid cell in the box frame (-1, 0, 1)
patch_on              1 with a patch, 0 for "none"
prev_dx, prev_dy,     the box's pose change over the last step, in its frame (mm, mm,
prev_dyaw             deg: the box's motion, which a quasi-static push carries on)
felt[0..47]           the taxels read by the last step (N; the contact the step starts in)
====================  ==============================================================

With the taxels just read as an input the model predicts the next reading from a known contact,
not the contact itself (on 26 training episodes the held-out taxel error in contact fell from
0.134 to 0.069 N with them).

Architecture: an ensemble of ``members`` MLPs (``layers`` x ``hidden``, SiLU), inputs and
outputs standardised by the training set's statistics; loss: the mean squared standardised
error of the pose block plus that of the taxel block (each averaged over its channels, so the
48 taxels do not drown the 3 pose values). ``taxel_sigma`` (N) is the held-out RMS error of
the predicted taxels over in-contact samples: the noise a filter's likelihood should assume.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from core.patches import PATCH_CELLS
from worldmodel.models.blocks import mlp
from worldmodel.models.module_dir import load_module_weights, read_module_meta, save_module_dir

FORMAT = "spots-mpc-touch-step"
SCHEMA = 1
TOUCH_FEATURES = ("rel_x", "rel_y", "frame_cos", "frame_sin", "prev_ax", "prev_ay", "ax", "ay",
                  "patch_ix", "patch_iy", "patch_on", "prev_dx", "prev_dy", "prev_dyaw",
                  *(f"felt[{i}]" for i in range(48)))  # fmt: skip
POSE_DIM, TAXEL_DIM = 3, 48
PATCH_COLUMNS = slice(8, 11)  # patch_ix, patch_iy, patch_on in TOUCH_FEATURES
PATCH_FORMS = ("additive", "input")
N_HEADS = 6  # the additive form's heads: base, on, front, back, left, right
OUT_DIM = POSE_DIM + TAXEL_DIM


def _rotate(xy: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate (..., 2) vectors by ``angle`` (...,) rad (counter-clockwise)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def patch_code(patch: str) -> np.ndarray:
    """(3,) ix, iy, on of a patch name (``core.patches.PATCH_CELLS``; "none": zeros)."""
    if patch not in PATCH_CELLS:
        raise ValueError(f"unknown friction patch {patch!r}; allowed: {tuple(PATCH_CELLS)}")
    cell = PATCH_CELLS[patch]
    return np.zeros(3) if cell is None else np.array([cell[0], cell[1], 1.0])


def touch_features(ee_xy: np.ndarray, obj: np.ndarray, prev_action: np.ndarray,
                   action: np.ndarray, patch: np.ndarray, prev_change: np.ndarray,
                   felt: np.ndarray) -> np.ndarray:  # fmt: skip
    """(..., 62) float32 inputs (``TOUCH_FEATURES``) from broadcastable arrays: fingertip
    ``ee_xy`` (..., 2) m, box pose ``obj`` (..., 3) x, y, yaw, ``prev_action`` / ``action``
    (..., 2) world frame, ``patch`` (..., 3) codes (:func:`patch_code`), ``prev_change``
    (..., 3) the box's last pose change in its frame (:func:`pose_targets`: m, m, rad),
    ``felt`` (..., 48) the taxels the last step read (N)."""
    yaw = np.asarray(obj, np.float64)[..., 2]
    rel = _rotate(np.asarray(obj, np.float64)[..., :2] - np.asarray(ee_xy, np.float64), -yaw)
    prev = _rotate(np.asarray(prev_action, np.float64), -yaw)
    act = _rotate(np.asarray(action, np.float64), -yaw)
    change = np.asarray(prev_change, np.float64) * np.array([1e3, 1e3, 180 / np.pi])
    parts = [rel, np.stack([np.cos(yaw), np.sin(yaw)], -1), prev, act,
             np.asarray(patch, np.float64), change, np.asarray(felt, np.float64)]  # fmt: skip
    lead = np.broadcast_shapes(*(a.shape[:-1] for a in parts))
    return np.concatenate([np.broadcast_to(a, (*lead, a.shape[-1])) for a in parts],
                          -1).astype(np.float32)  # fmt: skip


def pose_targets(obj: np.ndarray, nxt: np.ndarray) -> np.ndarray:
    """(..., 3) the pose change from ``obj`` to ``nxt`` (..., 3) in the frame of ``obj``."""
    obj, nxt = np.asarray(obj, np.float64), np.asarray(nxt, np.float64)
    d = _rotate(nxt[..., :2] - obj[..., :2], -obj[..., 2])
    dyaw = np.arctan2(np.sin(nxt[..., 2] - obj[..., 2]), np.cos(nxt[..., 2] - obj[..., 2]))
    return np.concatenate([d, dyaw[..., None]], -1)


def apply_change(obj: np.ndarray, change: np.ndarray) -> np.ndarray:
    """(..., 3) world pose after ``change`` (..., 3) (box frame) from ``obj`` (..., 3)."""
    obj, change = np.asarray(obj, np.float64), np.asarray(change, np.float64)
    xy = obj[..., :2] + _rotate(change[..., :2], obj[..., 2])
    yaw = obj[..., 2] + change[..., 2]
    return np.concatenate([xy, np.arctan2(np.sin(yaw), np.cos(yaw))[..., None]], -1)


@dataclass(frozen=True)
class TouchStepConfig:
    """hidden / layers: each member's MLP; members: ensemble size; patches: the hypotheses
    it was fitted on (recorded: the unseen corners must not be among them); taxel_sigma: the
    held-out RMS taxel error in contact (N; set by :func:`fit_touch_step`).

    patch_form: how the hypothesis enters (``PATCH_FORMS``). ``"additive"``: the MLP reads
    every feature but the patch code and outputs six heads, combined as ``base + on * f_on +
    ix+ * f_front + ix- * f_back + iy+ * f_left + iy- * f_right`` (ix+ = max(ix, 0), ...):
    the six seen patches (none, the centre, the four edges) each have a free combination, so
    they are fitted as freely as with the code as an input, and a corner is the sum of its two
    edges' effects on the centre's (corner_fl = edge_f + edge_l - centre): to first order a
    patch shifts the friction centre, and the torque the shift adds is a sum over its x and y
    parts. ``"input"``: the code is three more MLP inputs, and a corner (1, 1) is an
    extrapolation the data do not constrain."""

    hidden: int = 256
    layers: int = 2
    members: int = 3
    patches: tuple[str, ...] = ()
    taxel_sigma: float = 0.0
    patch_form: str = "additive"

    def __post_init__(self) -> None:
        object.__setattr__(self, "patches", tuple(self.patches))
        for name in ("hidden", "layers", "members"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"TouchStepConfig.{name}={v!r}; must be an integer >= 1")
        for p in self.patches:
            patch_code(p)
        if self.patch_form not in PATCH_FORMS:
            raise ValueError(f"TouchStepConfig.patch_form={self.patch_form!r}; allowed: "
                             f"{PATCH_FORMS}")  # fmt: skip
        if not (np.isfinite(self.taxel_sigma) and self.taxel_sigma >= 0):
            raise ValueError(f"TouchStepConfig.taxel_sigma={self.taxel_sigma!r}; must be >= 0")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["patches"] = list(self.patches)
        return d


class TouchStepModel(nn.Module):
    """``forward(features (N, 62))`` -> (members, N, 51): pose change (3, box frame) then the
    taxels (48, N), in physical units. ``predict`` returns the members' mean and std."""

    def __init__(self, config: TouchStepConfig) -> None:
        super().__init__()
        self.config = config
        self.additive = config.patch_form == "additive"
        n_in = len(TOUCH_FEATURES) - (3 if self.additive else 0)
        n_out = OUT_DIM * (N_HEADS if self.additive else 1)
        dims = [n_in] + [config.hidden] * config.layers + [n_out]
        self.members = nn.ModuleList(mlp(dims) for _ in range(config.members))
        keep = torch.ones(len(TOUCH_FEATURES), dtype=torch.bool)
        if self.additive:
            keep[PATCH_COLUMNS] = False
        self.register_buffer("inputs", keep, persistent=False)
        self.register_buffer("x_mean", torch.zeros(len(TOUCH_FEATURES)))
        self.register_buffer("x_std", torch.ones(len(TOUCH_FEATURES)))
        self.register_buffer("y_mean", torch.zeros(OUT_DIM))
        self.register_buffer("y_std", torch.ones(OUT_DIM))

    def set_normalisation(self, x: Tensor, y: Tensor) -> None:
        self.x_mean.copy_(x.mean(0))
        self.x_std.copy_(x.std(0).clamp_min(1e-6))
        self.y_mean.copy_(y.mean(0))
        self.y_std.copy_(y.std(0).clamp_min(1e-6))

    def standardised(self, x: Tensor, member: int | None = None) -> Tensor:
        """Standardised outputs of one member (N, 51) or of all (M, N, 51)."""
        z = ((x - self.x_mean) / self.x_std)[:, self.inputs]
        members = self.members if member is None else [self.members[member]]
        out = torch.stack([m(z) for m in members])  # (M, N, 51 or 6 x 51)
        if self.additive:
            ix, iy, on = x[:, PATCH_COLUMNS].unbind(-1)
            c = torch.stack([torch.ones_like(on), on, ix.clamp_min(0), (-ix).clamp_min(0),
                             iy.clamp_min(0), (-iy).clamp_min(0)], -1)  # (N, 6)  # fmt: skip
            out = out.reshape(*out.shape[:2], N_HEADS, OUT_DIM)
            out = torch.einsum("mnkd,nk->mnd", out, c)
        return out if member is None else out[0]

    def forward(self, x: Tensor) -> Tensor:
        if x.ndim != 2 or x.shape[1] != len(TOUCH_FEATURES):
            raise ValueError(f"features must be (N, {len(TOUCH_FEATURES)}); got {tuple(x.shape)}")
        return self.standardised(x) * self.y_std + self.y_mean

    @torch.no_grad()
    def predict(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """features (..., 62) -> members' mean and std, each (..., 51) float64."""
        f = np.asarray(features, np.float32)
        x = torch.from_numpy(f.reshape(-1, f.shape[-1]))
        was = self.training
        self.eval()
        try:
            y = self(x).double()
        finally:
            self.train(was)
        shape = (*f.shape[:-1], OUT_DIM)
        return y.mean(0).numpy().reshape(shape), y.std(0, unbiased=False).numpy().reshape(shape)


@dataclass(frozen=True)
class TouchFitConfig:
    """Adam at ``lr`` for ``epochs`` over minibatches of ``batch`` samples; each member sees
    its own bootstrap resample of the training samples."""

    epochs: int = 20
    batch: int = 2048
    lr: float = 1e-3
    weight_decay: float = 1e-5
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("epochs", "batch"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"TouchFitConfig.{name}={v!r}; must be an integer >= 1")
        if not self.lr > 0:
            raise ValueError(f"TouchFitConfig.lr={self.lr!r}; must be > 0")


def _loss(model: TouchStepModel, member: int, x: Tensor, y: Tensor) -> Tensor:
    err = (model.standardised(x, member) - (y - model.y_mean) / model.y_std).pow(2)
    return err[:, :POSE_DIM].mean() + err[:, POSE_DIM:].mean()


def in_contact(taxels: np.ndarray) -> np.ndarray:
    """(...,) bool: any of the 48 values (..., 48) is nonzero (the pad touches something)."""
    return np.abs(np.asarray(taxels)).max(-1) > 0


def fit_touch_step(
    config: TouchStepConfig,
    x_train: np.ndarray,
    y_train: np.ndarray,
    x_val: np.ndarray,
    y_val: np.ndarray,
    fit: TouchFitConfig = TouchFitConfig(),
    progress: Any = None,
) -> tuple[TouchStepModel, list[dict[str, float]]]:
    """Train on samples ``x`` (N, 62), ``y`` (N, 51) (pose change, taxels); held-out ``x_val``,
    ``y_val`` are scored each epoch (pose RMSE in mm / deg, taxel RMSE in contact, N). Returns
    the model (eval mode, ``config.taxel_sigma`` set from the held-out set) and the history."""
    x = torch.as_tensor(np.asarray(x_train), dtype=torch.float32)
    y = torch.as_tensor(np.asarray(y_train), dtype=torch.float32)
    if x.ndim != 2 or x.shape[1] != len(TOUCH_FEATURES) or y.shape != (x.shape[0], OUT_DIM):
        raise ValueError(f"x (N, {len(TOUCH_FEATURES)}) and y (N, {OUT_DIM}) expected; got "
                         f"{tuple(x.shape)} and {tuple(y.shape)}")  # fmt: skip
    if x.shape[0] < 2 or len(x_val) < 1:
        raise ValueError(f"need >= 2 training and >= 1 held-out samples; got {x.shape[0]}, "
                         f"{len(x_val)}")  # fmt: skip
    torch.manual_seed(fit.seed)
    g = torch.Generator().manual_seed(fit.seed)
    model = TouchStepModel(config)
    model.set_normalisation(x, y)
    opt = torch.optim.Adam(model.parameters(), lr=fit.lr, weight_decay=fit.weight_decay)
    n = x.shape[0]
    boots = [torch.randint(n, (n,), generator=g) for _ in model.members]
    history = []
    for epoch in range(fit.epochs):
        model.train()
        for m, boot in enumerate(boots):
            order = boot[torch.randperm(n, generator=g)]
            for i in range(0, n, fit.batch):
                idx = order[i : i + fit.batch]
                loss = _loss(model, m, x[idx], y[idx])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        model.eval()
        row = {"epoch": epoch + 1, **score(model, x_val, y_val)}
        history.append(row)
        if progress is not None:
            progress(epoch, row)
    sigma = history[-1]["taxel_rmse_contact"]
    model.config = TouchStepConfig(**{**config.to_dict(), "taxel_sigma": float(sigma)})
    return model, history


def score(model: TouchStepModel, x: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """Held-out errors of the members' mean: pose change RMSE (mm, deg), next to "the box
    stands still" (the change's RMS), and the taxel RMSE per value over in-contact samples."""
    mean, _ = model.predict(np.asarray(x))
    y = np.asarray(y, np.float64)
    pos = np.sqrt(np.mean(np.sum((mean[:, :2] - y[:, :2]) ** 2, -1))) * 1000
    still = np.sqrt(np.mean(np.sum(y[:, :2] ** 2, -1))) * 1000
    yaw = np.degrees(np.sqrt(np.mean((mean[:, 2] - y[:, 2]) ** 2)))
    yaw_still = np.degrees(np.sqrt(np.mean(y[:, 2] ** 2)))
    c = in_contact(y[:, POSE_DIM:])
    tax = float(np.sqrt(np.mean((mean[c, POSE_DIM:] - y[c, POSE_DIM:]) ** 2))) if c.any() else 0.0
    return {"pose_rmse_mm": float(pos), "still_mm": float(still), "yaw_rmse_deg": float(yaw),
            "still_deg": float(yaw_still), "taxel_rmse_contact": tax,
            "contact_share": float(c.mean())}  # fmt: skip


def save_touch_step(directory, model: TouchStepModel, extra: dict | None = None):
    """Write the model to ``directory`` (config.json + model.safetensors) atomically."""
    return save_module_dir(directory, model, FORMAT, SCHEMA, model.config.to_dict(), extra)


def load_touch_step(directory) -> tuple[TouchStepModel, dict[str, Any]]:
    """(model in eval mode, config.json) of a directory written by :func:`save_touch_step`;
    another kind of directory, or changed or mismatched weights, are refused (ValueError)."""
    meta = read_module_meta(directory, FORMAT, SCHEMA, "touch-step-model")
    model = TouchStepModel(TouchStepConfig(**meta["config"]))
    load_module_weights(directory, meta, model, "touch step model")
    return model, meta
