"""The learned touch filter: the touch bracket with the simulator replaced by a learned model.

The touch bracket (``OraclePredictor(belief="touch")``) carries one box state per patch
hypothesis through an occlusion and weighs the hypotheses by how well each one's simulated
taxels match the felt ones; knowing the physics, it earns 32 of the 45 points that touch can
add on ``turn-long-occluded``. :class:`TouchFilterPredictor` does the same with learned parts
only:

- the **touch step model** (``worldmodel.models.touch_step``, ``checkpoints/touch``): for a
  state, an action and a patch hypothesis, the box's pose change over the step and the 48
  taxel values it reads;
- hypotheses about the hidden friction (:class:`Hypotheses`: patch codes the model reads; by
  default :func:`patch_grid`'s 5 x 5 cells over the footprint at strengths 0.5 and 1, so a
  corner the model was not fitted on can be explained by a cell between the named ones);
- per hypothesis (a uniform prior) a carried box pose (and its last
  predicted change, the model's input of the box's motion): on a frame the
  camera sees (a confident marker estimate) every hypothesis restarts from the marker pose;
  while it is hidden each takes the model's pose change under its patch with the executed
  action;
- after every executed step in which the pad touches something (before or after it) each
  hypothesis' log-weight takes ``-|felt - predicted|^2 / (2 sigma^2)`` over the
  ``touch_channels`` values, where ``sigma`` is the model's held-out RMS taxel error in
  contact (``taxel_sigma``) unless given. Out of contact no patch acts: the bracket's weights
  stay equal there, and the model's near-zero predictions would add only their noise (which,
  summed over the 48 values and a dozen approach steps, named a patch before the first
  touch in 3 of 6 tuning episodes);
- the planning predictions are a pose-space dynamics head's (``DynamicsPredictor``; the
  benchmark's ``vision-touch-primitive`` uses the ``vision`` head, chained, the
  ``vision-primitive`` arm's), started from the most probable hypothesis' pose: the filter
  replaces the head's own carry under occlusion, nothing else.

So ``vision-touch-primitive`` against ``vision-primitive`` is touch's worth with every part
learned, as the touch bracket against the vision-only bracket is with the physics known. The
model is fitted on the seen patches only; the benchmark's patches are the unseen corners, whose
cells (ix, iy) = (+-1, +-1) the model has to generalise to. It plans with the most probable
hypothesis, which ``sigma`` does not change (it scales every log-likelihood alike): sigma sets
only the reported posterior. On 100 reporting tasks with the corners, with the grid: 0.79
against ``vision-primitive``'s 0.65 on ``turn-occluded`` (20 / 6, p = 0.009; the ten named
patches as hypotheses 0.65), 0.36 against 0.33 on ``turn-long-occluded`` (18 / 15); with seen
patches 0.47 against 0.35 (17 / 5, p = 0.017): docs/heads.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller.dynamics import DynamicsPredictor
from controller.predictors import (
    TOUCH_CHANNELS,
    BasePredictor,
    PatchBelief,
    PatchPosterior,
)
from core.patches import PATCH_CELLS
from worldmodel.models.touch_step import (
    POSE_DIM,
    apply_change,
    in_contact,
    load_touch_step,
    patch_code,
    touch_features,
)

ESTIMATES = ("map", "mean")  # the box pose a touch filter hands to the planner while occluded
GRID_STRENGTHS = (0.5, 1.0)  # patch_grid's default strengths (chosen on tuning seed 1)


@dataclass(frozen=True)
class Hypotheses:
    """A touch filter's hypotheses about the hidden friction: per hypothesis a label, the
    patch code the touch step model reads (``patch_code``'s ix, iy, on; (H, 3)) and the named
    patch it is reported as (``core.patches.PATCH_CELLS``)."""

    labels: tuple[str, ...]
    codes: np.ndarray
    patches: tuple[str, ...]

    def __post_init__(self) -> None:
        codes = np.asarray(self.codes, np.float64)
        n = len(self.labels)
        if codes.shape != (n, 3) or len(self.patches) != n or n < 1:
            raise ValueError(f"Hypotheses: {n} labels, codes {codes.shape}, {len(self.patches)} "
                             "patches; one (3,) code and one patch per label expected")  # fmt: skip
        for p in self.patches:
            patch_code(p)  # refuses an unknown name
        object.__setattr__(self, "codes", codes)

    @classmethod
    def named(cls, patches: tuple[str, ...]) -> Hypotheses:
        """One hypothesis per named patch, at its cell."""
        patches = tuple(patches)
        return cls(patches, np.stack([patch_code(p) for p in patches]), patches)


def patch_grid(levels: int = 5, strengths: tuple[float, ...] = GRID_STRENGTHS) -> Hypotheses:
    """The hypotheses "none" and a patch at every cell of a ``levels`` x ``levels`` grid over
    the footprint (ix, iy in linspace(-1, 1)) with every strength s: code (s ix, s iy, s), so
    that the additive touch model's patch effect is the cell's, scaled by s (for s = 1 on the
    named cells, exactly the named patch's). A friction distribution the named patches do not
    list (between two cells, weaker than the data's) then has a hypothesis near it. Each is
    reported as the named patch of its nearest cell (a component of magnitude above 0.5 rounds
    to +-1)."""
    if not isinstance(levels, int) or levels < 2:
        raise ValueError(f"patch_grid levels={levels!r}; must be an integer >= 2")
    if not strengths or not all(np.isfinite(s) and s > 0 for s in strengths):
        raise ValueError(f"patch_grid strengths={strengths!r}; must be finite numbers > 0")
    cell_patch = {cell: name for name, cell in PATCH_CELLS.items() if cell is not None}
    labels, codes, patches = ["none"], [np.zeros(3)], ["none"]
    axis = np.linspace(-1.0, 1.0, levels)
    for s in strengths:
        for ix in axis:
            for iy in axis:
                labels.append(f"cell({ix:+.2f},{iy:+.2f})x{s:g}")
                codes.append(np.array([s * ix, s * iy, s]))
                near = tuple(int(np.sign(v)) if abs(v) > 0.5 else 0 for v in (ix, iy))
                patches.append(cell_patch[near])
    return Hypotheses(tuple(labels), np.stack(codes), tuple(patches))


class TouchFilterPredictor(PatchBelief, DynamicsPredictor):
    """A dynamics head whose box pose under occlusion comes from a learned touch filter.

    head: the planning head's directory (see :class:`DynamicsPredictor`; ``**head_kw`` its
    options, e.g. ``chain=True``, ``continuation``; its own carry is replaced). touch: a touch
    step model directory (``benchmarks/train_touch.py``). sigma: the likelihood's taxel noise
    (N per value; None: the model's held-out ``taxel_sigma``). touch_channels: which of a
    taxel's values the likelihood reads (``TOUCH_CHANNELS``). hypotheses: patch names (e.g.
    ``TOUCH_HYPOTHESES``: every named patch, "none" first) or a :class:`Hypotheses` set
    (default :func:`patch_grid`'s); the first is the one planned with while touch has told
    nothing. estimate: the box pose handed to the planning head while the camera cannot see
    it (``ESTIMATES``): ``"map"`` the most probable hypothesis' carried pose, ``"mean"`` the
    posterior mean of the carried poses (yaw as the mean of its unit vectors), which hedges
    between hypotheses that touch cannot tell apart (and, unlike the MAP, depends on
    ``sigma``)."""

    def __init__(self, head: str | Path, touch: str | Path, sigma: float | None = None,
                 touch_channels: str = "all",
                 hypotheses: tuple[str, ...] | Hypotheses | None = None,
                 estimate: str = "map", **head_kw) -> None:  # fmt: skip
        if head_kw.get("anaesthetised"):
            raise ValueError("a touch filter reads the taxels; anaesthetised=True is refused")
        if touch_channels not in TOUCH_CHANNELS:
            raise ValueError(f"touch_channels={touch_channels!r}; allowed: {tuple(TOUCH_CHANNELS)}")
        if estimate not in ESTIMATES:
            raise ValueError(f"estimate={estimate!r}; allowed: {ESTIMATES}")
        self.estimate = estimate
        super().__init__(head, **{**head_kw, "carry": False})
        self.touch = load_touch_step(touch)[0]
        self.touch_dir = Path(touch)
        s = self.touch.config.taxel_sigma if sigma is None else sigma
        if not (isinstance(s, int | float) and np.isfinite(s) and s > 0):
            raise ValueError(f"sigma={s!r}; allowed: a finite number > 0 (N)"
                             + (" (the model records none)" if sigma is None else ""))  # fmt: skip
        self.sigma = float(s)
        self.touch_channels = touch_channels
        ch = TOUCH_CHANNELS[touch_channels]
        self._values = np.array([i for i in range(48) if i % 3 in ch])  # (4, 4, 3) flattened
        if hypotheses is None:
            hypotheses = patch_grid()
        elif not isinstance(hypotheses, Hypotheses):
            hypotheses = Hypotheses.named(tuple(hypotheses))
        self.hypotheses = hypotheses
        self._codes = hypotheses.codes  # (H, 3)
        self._posterior: PatchPosterior | None = None
        self._poses: np.ndarray | None = None  # (H, 3) carried box pose per hypothesis
        self.name = f"{self.name}+touch:{self.touch_dir.name}"

    def reset(self, env, obs: dict, info: dict) -> None:
        super().reset(env, obs, info)
        self._posterior = PatchPosterior(self.hypotheses.labels, self.hypotheses.patches)
        self._poses = np.tile(self.tracker.raw()["obj_vision"], (len(self._codes), 1))
        self._changes = np.zeros_like(self._poses)  # each hypothesis' last predicted change
        self._felt = np.asarray(obs["tactile"], np.float64).reshape(-1).copy()

    def carried_poses(self) -> np.ndarray:
        """(H, 3) each hypothesis' box pose now (x, y, yaw)."""
        return self._poses.copy()

    def step_predictions(self, before: dict, action: np.ndarray) -> np.ndarray:
        """(H, 51) the members' mean pose change (box frame) and taxels of ``action`` (2,)
        from the raw state ``before`` with each hypothesis' carried pose, patch and last
        predicted change, and the taxels the last step read."""
        f = touch_features(before["ee_xy"], self._poses, before["prev_action"], action,
                           self._codes, self._changes, self._felt)  # fmt: skip
        return self.touch.predict(f)[0]

    def observe(self, obs: dict, info: dict) -> None:
        BasePredictor.observe(self, obs, info)
        before = self.tracker.raw()
        self.tracker.observe(obs, info)
        now = self.tracker.raw()
        pred = self.step_predictions(before, now["prev_action"])
        now_felt = np.asarray(obs["tactile"], np.float64).reshape(-1)
        if in_contact(now_felt) or in_contact(self._felt):
            felt = now_felt[self._values]
            err = np.sum((pred[:, POSE_DIM:][:, self._values] - felt) ** 2, -1)
            best = self._posterior.update(-err / (2.0 * self.sigma**2))
        else:  # no touch, before or after the step: no patch acts (the model's near-zero
            best = self._posterior.skip()  # predictions would only add their noise)
        self._felt = now_felt.copy()
        self._changes = pred[:, :POSE_DIM]
        if now["vision_stale"] == 0:  # the camera sees the box: every hypothesis restarts there
            self._poses = np.tile(now["obj_vision"], (len(self._codes), 1))
        else:
            self._poses = apply_change(self._poses, pred[:, :POSE_DIM])
            self.tracker.set_vision(self._poses[best] if self.estimate == "map"
                                    else self.mean_pose())  # fmt: skip

    def mean_pose(self) -> np.ndarray:
        """(3,) the posterior mean of the carried poses (x, y; yaw through its unit vector)."""
        w = self._posterior.probabilities()
        yaw = self._poses[:, 2]
        return np.array([*(w @ self._poses[:, :2]), np.arctan2(w @ np.sin(yaw), w @ np.cos(yaw))])
