"""Pose-space dynamics heads as predictors: the state features they read, the ladder's rungs,
and :class:`DynamicsPredictor`.

A head (``worldmodel.models.dynamics.PoseDynamics``) maps a feature vector of the current
state and a candidate action sequence to the object's pose change. What the features hold is
the question of issue 24's ladder: each **rung** (``RUNGS``) is a set of feature **blocks**
over the same data, from privileged simulator state to what a deployed robot has.

Blocks (all built from the raw state :class:`StateTracker` keeps, world frame):

- ``rel_true`` (4): true object position minus fingertip, rotated into the frame; cos, sin of
  the true yaw in the frame (privileged);
- ``rel_vision`` (5): the same from the marker estimate of the last confident frame, and the
  frames since it (/10);
- ``taxels`` (48): observed taxels minus the episode's first (no-contact) reading, N;
- ``prev_action`` (2): the last executed action, rotated into the frame (action units);
- ``frame`` (2): cos, sin of the frame's angle (the taxels are in the fingertip's fixed frame);
- ``patch`` (10): one-hot of the true hidden friction patch (privileged: the oracle's knowledge);
- ``belief:<arm>`` (D): a world model's belief after filtering the episode so far: its last
  frame embedding, its frame predictor's and tactile pipeline's LSTM outputs, its last taxels.

Frame: with ``frame="object"`` (default) inputs, actions and outputs are rotated by minus the
anchor's yaw (pushing is equivariant to rotations about the vertical), so the head never has to
learn the same push at every box orientation. The **anchor** (the pose the predicted change is
added to) is the true pose for rungs with ``rel_true``, else the marker estimate, the pose the
MPC's cost starts from.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from controller.limits import env_limits
from controller.predictors import BasePredictor, WorldModelPredictor, integrate_ee
from core.patches import FRICTION_PATCHES
from core.pose import MarkerPoseEstimator, PoseConfig
from worldmodel.models.dynamics import PoseDynamics, load_dynamics

BLOCK_DIMS = {"rel_true": 4, "rel_vision": 5, "taxels": 48, "prev_action": 2, "frame": 2,
              "patch": len(FRICTION_PATCHES)}  # fmt: skip
BELIEF = "belief:"
# The ladder (issue 24, item 2): rung -> feature blocks. "true-patch" and "true" are what a
# learned model can reach with privileged state; "<model>-belief" reads only a world model's
# belief (does the belief hold the relative pose?); "<model>" adds the marker pose estimate (the
# deployable recipe); "vision" has no world model at all (the trivial baseline of the recipe);
# "actp" reads the touch-only world model's belief (ACTP sees no image: the paper's tactile
# reference, which an occluded camera cannot mislead).
RUNGS: dict[str, tuple[str, ...]] = {
    "true-patch": ("rel_true", "taxels", "prev_action", "frame", "patch"),
    "true": ("rel_true", "taxels", "prev_action", "frame"),
    "vision": ("rel_vision", "prev_action", "frame"),
    "vision-taxels": ("rel_vision", "taxels", "prev_action", "frame"),
    "spots-belief": ("belief:spots", "prev_action"),
    "svg-belief": ("belief:svg", "prev_action"),
    "spots": ("belief:spots", "rel_vision", "taxels", "prev_action", "frame"),
    "svg": ("belief:svg", "rel_vision", "prev_action", "frame"),
    "actp": ("belief:actp", "rel_vision", "taxels", "prev_action", "frame"),
}
RUNG_FRAME = {"spots-belief": "world", "svg-belief": "world"}  # no pose input: no frame
# What the world models behind a head do with an occluded frame (StateTracker's ``unseen``).
UNSEEN_FRAMES = ("filter", "hold", "predict")
# What a chained rollout's later chunks read for the blocks no head predicts (taxels, world
# models' beliefs; DynamicsPredictor.rollout_chained): the current state's, held, or the
# head's training mean (the standardised input 0: no information).
CHAIN_UNPREDICTED = ("hold", "mean")
UNPREDICTED_BLOCKS = ("taxels", BELIEF)


def belief_vector(state: dict) -> np.ndarray:
    """(D,) float32 summary of a world model's belief (``BeliefAPI`` state, batch 1): the
    last frame embedding ``h``, the outputs of every frame-predictor and tactile-pipeline LSTM
    layer, the last normalised taxels; whichever the model has."""
    parts = []
    if "h" in state:
        parts.append(state["h"].reshape(-1))
    for key in ("pred", "actp"):
        for h, _c in state.get(key, []):
            parts.append(h.reshape(-1))
    if "tactile" in state:
        parts.append(state["tactile"].reshape(-1))
    if not parts:
        raise ValueError(f"belief state has none of h / pred / actp / tactile: {sorted(state)}")
    return torch.cat([p.float().cpu() for p in parts]).numpy()


def rotate(xy: np.ndarray, angle: float) -> np.ndarray:
    """Rotate (..., 2) vectors by ``angle`` rad (counter-clockwise)."""
    c, s = np.cos(angle), np.sin(angle)
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], -1)


def anchor_key(blocks: tuple[str, ...]) -> str:
    """Which pose a rung's predictions start from: "obj_true" with ``rel_true``, else the
    vision estimate "obj_vision"."""
    return "obj_true" if "rel_true" in blocks else "obj_vision"


def frame_angle(raw: dict, blocks: tuple[str, ...], frame: str) -> float:
    """The rotation of a rung's frame: the anchor's yaw ("object"), 0 ("world")."""
    return float(raw[anchor_key(blocks)][2]) if frame == "object" else 0.0


def build_features(raw: dict, blocks: tuple[str, ...], frame: str) -> np.ndarray:
    """(F,) float32 features of one raw state (``StateTracker.raw()`` or a data file's row)
    for ``blocks`` in ``frame``."""
    th = frame_angle(raw, blocks, frame)
    out = []
    for b in blocks:
        if b in ("rel_true", "rel_vision"):
            pose = np.asarray(raw["obj_true" if b == "rel_true" else "obj_vision"], np.float64)
            rel = rotate(pose[:2] - np.asarray(raw["ee_xy"], np.float64), -th)
            v = [*rel, np.cos(pose[2] - th), np.sin(pose[2] - th)]
            if b == "rel_vision":
                v.append(float(raw["vision_stale"]) / 10.0)
            out.append(np.asarray(v))
        elif b == "taxels":
            out.append(np.asarray(raw["taxels"], np.float64).reshape(-1))
        elif b == "prev_action":
            out.append(rotate(np.asarray(raw["prev_action"], np.float64), -th))
        elif b == "frame":
            out.append(np.array([np.cos(th), np.sin(th)]))
        elif b == "patch":
            out.append(np.asarray(raw["patch"], np.float64))
        elif b.startswith(BELIEF):
            key = f"belief_{b[len(BELIEF) :]}"
            if key not in raw:
                raise ValueError(f"block {b!r} needs raw[{key!r}]; this state has {sorted(raw)}")
            out.append(np.asarray(raw[key], np.float64))
        else:
            raise ValueError(f"unknown feature block {b!r}; allowed: {sorted(BLOCK_DIMS)} or "
                             f"{BELIEF}<world-model arm>")  # fmt: skip
    return np.concatenate(out).astype(np.float32)


def feature_names(blocks: tuple[str, ...], raw: dict) -> tuple[str, ...]:
    """One name per feature of ``build_features`` (``block[i]``)."""
    names = []
    for b in blocks:
        n = BLOCK_DIMS.get(b)
        if n is None:
            n = len(raw[f"belief_{b[len(BELIEF) :]}"])
        names += [f"{b}[{i}]" for i in range(n)]
    return tuple(names)


class StateTracker:
    """The raw state a head's features are built from, kept over an episode.

    world_models: {arm name: WorldModelPredictor} whose beliefs are recorded (each filters
    every observation). Call ``reset(env, obs, info)`` then ``observe(obs, info)`` after every
    step, like a predictor; ``raw()`` is the current state as a dict of arrays (world frame):
    ``ee_xy`` (2,), ``obj_true`` (3,) (from ``info``), ``obj_vision`` (3,) and
    ``vision_stale`` (frames since a confident marker estimate), ``taxels`` (4, 4, 3) minus the
    first reading, ``prev_action`` (2,) (from the change of ``info["ee_target"]``), ``patch``
    (10,) one-hot (zeros without a hidden patch), ``belief_<arm>`` (D,). unseen: what the
    world models do with a frame without a confident marker estimate (occluded), one of
    ``UNSEEN_FRAMES``: "filter" it like any other; "hold" (not fed: their beliefs stay those
    of the last seen frame; the occluder was never in their training data); "predict"
    (filtered with their own predicted frame in place of the image and the live taxels:
    ``BeliefAPI.observe(frame="predicted")``, so a tactile pipeline keeps reading touch)."""

    def __init__(self, world_models: dict[str, WorldModelPredictor] | None = None,
                 min_confidence: float = 0.3, unseen: str = "filter") -> None:  # fmt: skip
        if unseen not in UNSEEN_FRAMES:
            raise ValueError(f"unseen={unseen!r}; allowed: {UNSEEN_FRAMES}")
        self.world_models = dict(world_models or {})
        self.min_confidence = min_confidence
        self.unseen = unseen
        self._raw: dict[str, Any] = {}

    def reset(self, env, obs: dict, info: dict) -> None:
        self.env, self.limits = env, env_limits(env)
        self.estimator = MarkerPoseEstimator(env.unwrapped.camera_calibration(), PoseConfig())
        for wm in self.world_models.values():
            wm.reset(env, obs, info)
        self._first_taxels = np.array(obs["tactile"], dtype=np.float64, copy=True)
        self._target = np.array(info["ee_target"], dtype=np.float64, copy=True)[:2]
        self._vision = None
        self._stale = 0
        self._update(obs, info, np.zeros(2))

    def observe(self, obs: dict, info: dict) -> None:
        est = self.estimator(torch.from_numpy(np.ascontiguousarray(obs["image"])))
        seen = float(est["confidence"]) >= self.min_confidence
        if seen or self.unseen != "hold":
            frame = "observed" if seen or self.unseen == "filter" else "predicted"
            for wm in self.world_models.values():
                wm.observe(obs, info, frame=frame)
        target = np.asarray(info["ee_target"], dtype=np.float64)[:2]
        step = float(self.limits.dt) * float(self.limits.max_speed)
        action = (target - self._target) / step
        self._target = target.copy()
        self._update(obs, info, action, est)

    def _update(self, obs: dict, info: dict, action: np.ndarray, est: dict | None = None) -> None:
        if est is None:
            est = self.estimator(torch.from_numpy(np.ascontiguousarray(obs["image"])))
        if float(est["confidence"]) >= self.min_confidence or self._vision is None:
            self._vision = est["pose"].double().numpy()
            self._stale = 0
        else:
            self._stale += 1
        patch = np.zeros(len(FRICTION_PATCHES))
        if info.get("friction_patch") in FRICTION_PATCHES:
            patch[list(FRICTION_PATCHES).index(info["friction_patch"])] = 1.0
        raw = {
            "ee_xy": np.asarray(obs["ee_pose"], np.float64)[:2].copy(),
            "obj_true": np.asarray(info["object_pose"], np.float64).copy(),
            "obj_vision": self._vision.copy(),
            "vision_stale": float(self._stale),
            "taxels": np.asarray(obs["tactile"], np.float64) - self._first_taxels,
            "prev_action": np.asarray(action, np.float64),
            "patch": patch,
        }
        for name, wm in self.world_models.items():
            raw[f"belief_{name}"] = belief_vector(wm.model.state)
        self._raw = raw

    def raw(self) -> dict[str, Any]:
        return dict(self._raw)

    def set_vision(self, pose: np.ndarray) -> None:
        """Take ``pose`` (3,) as the current vision estimate, as if seen now (a predictor that
        carries its own estimate through occluded frames); the next unconfident frame keeps
        it."""
        self._vision = np.asarray(pose, np.float64).copy()
        self._stale = 0
        self._raw["obj_vision"] = self._vision.copy()
        self._raw["vision_stale"] = 0.0


class DynamicsPredictor(BasePredictor):
    """A trained head as a predictor: ``rollout(candidates (K, H, 2))`` -> ``object_pose``
    (K, H, 3) (the anchor plus the predicted change, members' mean), ``pose_std`` (K, H, 3)
    (the members' disagreement), ``ee_xy`` (K, H, 2). No taxels (the cost's slip terms and the
    filter's slip rows are off, as for SVG).

    head: a directory written by ``benchmarks/train_dynamics.py`` (its config.json names the
    blocks, the frame and, for belief blocks, the world models it read: a name and the
    ``checkpoint_id`` of the checkpoint the head was trained on). world_models: {name:
    checkpoint directory} for those names (default: the recorded name as a directory); a
    checkpoint of another id is refused. anaesthetised: the world models and the taxel block
    see the first (no-contact) taxels at every step. carry: while the camera cannot see the
    object, the vision pose the features read is the head's own one-step prediction from the
    previous state with the executed action (a learned analogue of the vision-only bracket's
    simulator carry), so the features stay those of a seen state, and the world models' beliefs
    are held at the last seen frame; False: the last confident marker pose, as stale as the
    occlusion is long (the head's training targets cover that too, for occlusions as long as
    its data's), and beliefs filtered on the occluder's frames. unseen: what the world models
    do with an occluded frame (``UNSEEN_FRAMES``: "filter", "hold", "predict", see
    :class:`StateTracker`); None: "hold" with ``carry``, else "filter". chain: candidates
    longer than the head's horizon T are predicted chunk by chunk (``rollout_chained``), so a
    planner over 40-step push primitives can run on a 10-step head; False: ``rollout`` refuses
    any length but T. chain_unpredicted: what the later chunks read for the taxels and beliefs
    (``CHAIN_UNPREDICTED``). continuation: a head directory without belief blocks (e.g.
    ``checkpoints/heads/vision``) that predicts the chunks after the first: a belief describes
    the state it was filtered in, and held over a rollout it contradicts the relative pose the
    later chunks start from (issue 24's primitive probe: docs/heads.md)."""

    def __init__(self, head: str | Path, world_models: dict[str, str | Path] | None = None,
                 anaesthetised: bool = False, device: str = "cpu",
                 carry: bool = True, unseen: str | None = None, chain: bool = False,
                 chain_unpredicted: str = "hold",
                 continuation: str | Path | None = None) -> None:  # fmt: skip
        super().__init__()
        self.carry = bool(carry)
        self.chain = bool(chain)
        if chain_unpredicted not in CHAIN_UNPREDICTED:
            raise ValueError(f"chain_unpredicted={chain_unpredicted!r}; allowed: "
                             f"{CHAIN_UNPREDICTED}")  # fmt: skip
        self.chain_unpredicted = chain_unpredicted
        self.continuation = None
        if unseen is None:
            unseen = "hold" if self.carry else "filter"  # StateTracker validates it
        self.head, meta = load_dynamics(head)
        cfg = self.head.config
        self.blocks, self.frame = tuple(cfg.blocks), cfg.frame
        if not self.blocks:
            raise ValueError(f"{head}: its config names no feature blocks")
        recorded = dict(meta.get("extra", {}).get("world_models", {}))
        given = dict(world_models or {})
        wms = {}
        for b in self.blocks:
            if b.startswith(BELIEF):
                arm = b[len(BELIEF) :]
                if arm not in recorded:
                    raise ValueError(f"{head}: block {b!r} but no world model recorded for {arm!r}")
                if not isinstance(recorded[arm], dict) or "checkpoint_id" not in recorded[arm]:
                    raise ValueError(
                        f"{head}: its record of world model {arm!r} has no checkpoint_id "
                        "(written by an older train_dynamics); retrain the head"
                    )
                ckpt = Path(given.get(arm, recorded[arm]["checkpoint"]))
                wm = WorldModelPredictor(ckpt, mode="fast", anaesthetised=anaesthetised,
                                         device=device, taxel_jacobian=False)  # fmt: skip
                ident = wm.model.meta.get("checkpoint_id")
                if ident != recorded[arm]["checkpoint_id"]:
                    raise ValueError(
                        f"{head} was trained on the belief of world model {arm!r} with "
                        f"checkpoint_id {recorded[arm]['checkpoint_id']}; {ckpt} is {ident}"
                    )
                wms[arm] = wm
        if continuation is not None:
            self.continuation = self._load_continuation(continuation)
        self.anaesthetised = bool(anaesthetised)
        self.tracker = StateTracker(wms, unseen=unseen)
        self.name = f"head:{Path(head).name}" + ("-anaesthetised" if anaesthetised else "")

    def _load_continuation(self, directory: str | Path) -> PoseDynamics:
        """The head that predicts a chained rollout's later chunks: no belief blocks (a held
        belief would describe the state of the rollout's start), the same horizon and members."""
        head, _ = load_dynamics(directory)
        c, own = head.config, self.head.config
        beliefs = [b for b in c.blocks if b.startswith(BELIEF)]
        if beliefs:
            raise ValueError(f"continuation head {directory} reads {beliefs}; a continuation "
                             "reads no world model's belief (e.g. the `vision` rung)")  # fmt: skip
        if (c.horizon, c.members) != (own.horizon, own.members):
            raise ValueError(
                f"continuation head {directory}: horizon {c.horizon}, {c.members} members; "
                f"it must match the head's ({own.horizon}, {own.members})"
            )
        return head

    def reset(self, env, obs: dict, info: dict) -> None:
        super().reset(env, obs, info)
        self.tracker.reset(env, obs, info)
        self._no_touch = obs["tactile"] if self.anaesthetised else None

    def observe(self, obs: dict, info: dict) -> None:
        super().observe(obs, info)
        if self._no_touch is not None:
            obs = {**obs, "tactile": self._no_touch}
        before = self.tracker.raw()
        self.tracker.observe(obs, info)
        now = self.tracker.raw()
        if self.carry and now["vision_stale"] > 0 and "obj_vision" in before:
            held = np.broadcast_to(now["prev_action"], (1, self.head.config.horizon, 2))
            step = self._predict(before, torch.as_tensor(np.array(held), dtype=torch.float32))
            self.tracker.set_vision(step[0][0, 0])

    def features(
        self, raw: dict | None = None, head: PoseDynamics | None = None
    ) -> tuple[np.ndarray, float, np.ndarray]:
        """(F,) features, frame angle and (3,) anchor pose of the current state (or of
        ``raw``, a ``StateTracker.raw()``) for ``head`` (default: the predictor's own)."""
        raw = self.tracker.raw() if raw is None else raw
        head = self.head if head is None else head
        blocks, frame = tuple(head.config.blocks), head.config.frame
        f = build_features(raw, blocks, frame)
        if f.shape[0] != head.config.feature_dim:
            raise ValueError(f"features have {f.shape[0]} dims; the head reads "
                             f"{head.config.feature_dim}")  # fmt: skip
        return f, frame_angle(raw, blocks, frame), raw[anchor_key(blocks)]

    def _predict(self, raw: dict, candidates: torch.Tensor) -> tuple[np.ndarray, torch.Tensor]:
        """(K, H, 3) world-frame poses (members' mean) and (K, H, 3) member std of
        ``candidates`` (K, H, 2) from the state ``raw``."""
        f, th, anchor = self.features(raw)
        cand = torch.as_tensor(candidates, dtype=torch.float32).clamp(-1, 1)
        acts = torch.as_tensor(rotate(cand.double().numpy(), -th), dtype=torch.float32)
        h = self.head.config.horizon
        if acts.shape[1] != h:
            raise ValueError(
                f"{self.name} predicts exactly {h} steps (its trained horizon); the "
                f"planner gave {acts.shape[1]} (set the planner's horizon to {h})"
            )
        mean, std = self.head.predict(torch.from_numpy(f), acts)
        d = mean.double().numpy()
        xy = rotate(d[..., :2], th) + anchor[:2]
        yaw = np.arctan2(np.sin(anchor[2] + d[..., 2]), np.cos(anchor[2] + d[..., 2]))
        return np.concatenate([xy, yaw[..., None]], -1), std

    def current_pose(self) -> np.ndarray | None:
        """The head's pose one step ahead with the fingertip held still (a quasi-static box
        does not move unpushed), members' mean: under occlusion its estimate of where the box
        is now (from its own carried pose with ``carry``, else from the last seen one)."""
        still = torch.zeros(1, self.head.config.horizon, 2)
        return self.rollout(still)["object_pose"][0, 0].double().numpy()

    def _unpredicted_mask(self, raw: dict) -> np.ndarray:
        """(F,) bool: the features of the blocks no head predicts (taxels, beliefs)."""
        names = feature_names(self.blocks, raw)
        return np.array([n.startswith(UNPREDICTED_BLOCKS) for n in names])

    def _members_world(self, raws: list[dict], acts: np.ndarray,
                       mean_mask: np.ndarray | None = None,
                       head: PoseDynamics | None = None) -> np.ndarray:  # fmt: skip
        """Each member's world-frame poses (M, S, K, T, 3) (yaw unwrapped: anchor yaw plus the
        change) from S raw states and their candidates ``acts`` (S, K, T, 2) (world frame), by
        ``head`` (default: the predictor's own); the features under ``mean_mask`` (F,) read
        the head's training mean."""
        head = self.head if head is None else head
        feats, ths, anchors = zip(*(self.features(r, head) for r in raws), strict=True)
        feats = np.stack(feats)
        if mean_mask is not None:
            feats[:, mean_mask] = head.feature_mean.numpy()[mean_mask]
        th = np.asarray(ths, np.float64)[:, None, None]  # (S, 1, 1)
        a = torch.as_tensor(rotate(np.clip(acts, -1.0, 1.0), -th), dtype=torch.float32)
        with torch.no_grad():
            d = head(torch.from_numpy(feats), a).double().numpy()  # loaded in eval mode
        anchor = np.asarray(anchors, np.float64)[None, :, None, None]  # (1, S, 1, 1, 3)
        xy = rotate(d[..., :2], th) + anchor[..., :2]
        return np.concatenate([xy, (anchor[..., 2] + d[..., 2])[..., None]], -1)

    def rollout_chained(self, candidates: torch.Tensor | np.ndarray,
                        raw: dict | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """World-frame poses (K, H, 3) (members' mean) and their std (K, H, 3) for
        candidates (K, H, 2) of any length H, predicted in chunks of the head's horizon T.

        Chunk 0 is ``rollout``'s prediction from the current state (or ``raw``). Each later
        chunk starts, per member and candidate, from a state whose object pose is that member's
        prediction at the chunk's start (seen now: ``vision_stale`` 0; it is the anchor), whose
        fingertip is the commanded one (``integrate_ee``) and whose last action is the
        candidate's; what no head predicts (the taxels, the world models' beliefs) is held at
        the current state's (``chain_unpredicted="hold"``) or set to the head's training mean
        (``"mean"``). With a ``continuation`` head, the chunks after the first are that head's
        (it reads no belief), from the same states. Each member chains its own predictions (an
        ensemble of whole trajectories), so the std is the members' disagreement over the whole
        rollout (in the current state's frame, as ``rollout``'s). A last
        partial chunk is padded with still actions and cut off."""
        raw = self.tracker.raw() if raw is None else raw
        cand = np.clip(np.asarray(candidates, dtype=np.float64), -1.0, 1.0)
        if cand.ndim != 3 or cand.shape[2] != 2:
            raise ValueError(f"candidates must be (K, H, 2); got {cand.shape}")
        k, length = cand.shape[:2]
        t = self.head.config.horizon
        n = -(-length // t)
        acts = np.zeros((k, n * t, 2))
        acts[:, :length] = cand
        ee = integrate_ee(self.obs["ee_pose"], acts, self.limits).double().numpy()
        chunks = [self._members_world([raw], acts[None, :, :t])[:, 0]]  # (M, K, T, 3)
        m = chunks[0].shape[0]
        mask = None
        if self.chain_unpredicted == "mean" and self.continuation is None:
            mask = self._unpredicted_mask(raw)
        for c in range(1, n):
            start, raws = chunks[-1][:, :, -1], []
            for i in range(m):
                for j in range(k):
                    pose = start[i, j]
                    r = {**raw, "obj_vision": pose, "obj_true": pose, "vision_stale": 0.0,
                         "ee_xy": ee[j, c * t - 1], "prev_action": acts[j, c * t - 1]}  # fmt: skip
                    raws.append(r)
            a = np.tile(acts[:, c * t : (c + 1) * t], (m, 1, 1))[:, None]  # (M K, 1, T, 2)
            out = self._members_world(raws, a, mask, self.continuation).reshape(m, m, k, t, 3)
            chunks.append(out[np.arange(m), np.arange(m)])  # member i on its own states
        traj = np.concatenate(chunks, 2)[:, :, :length]
        mean = traj.mean(0)
        mean[..., 2] = np.arctan2(np.sin(mean[..., 2]), np.cos(mean[..., 2]))
        # The std in the current state's frame, as rollout's (position std is per axis).
        th = frame_angle(raw, self.blocks, self.frame)
        std = traj.copy()
        std[..., :2] = rotate(traj[..., :2], -th)
        return mean, std.std(0)

    def rollout(self, candidates: torch.Tensor) -> dict[str, Any]:
        if self.chain and candidates.shape[1] != self.head.config.horizon:
            pose, std = self.rollout_chained(candidates)
            std = torch.as_tensor(std, dtype=torch.float32)
        else:
            pose, std = self._predict(self.tracker.raw(), candidates)
        return {
            "object_pose": torch.as_tensor(pose, dtype=torch.float32),
            "pose_std": std,
            "ee_xy": self.ee_xy(candidates),
        }
