"""Predictors: what candidate action sequences would do, behind one interface.

``predictor.rollout(candidates (K, H, 2) float32 in [-1, 1]) -> dict`` with leading (K, H):

- ``ee_xy`` (K, H, 2): fingertip positions (m, table frame) after each step (always);
- ``object_pose`` (K, H, 3): target x, y, yaw (oracle; world models in fast latent mode with a
  trained pose readout);
- ``image`` (K, H, 64, 64, 3) 0-255 float (world models in exact pixel mode);
- ``tactile`` (K, H, 4, 4, 3) N (oracle; SPOTS-family world models);
- ``contact`` / ``slip`` (K, H) bool (oracle only);
- ``tactile_jacobian`` (K, 4, 4, 3, 2) N per action unit: d first-step taxels / d first action
  (tactile-pipeline world models with episode memory; the safety filter's linearisation,
  computed inside the same call).

Lifecycle: ``reset(env, obs, info)`` at the start of an episode, ``observe(obs, info)`` after
every env step (world models filter a belief once per step over the whole episode, or with
``memory="context"`` keep the last c observations as context).

- ``OraclePredictor``: the simulator itself, ``env.unwrapped.oracle_rollout`` from the true
  current state (the upper bound); with ``vision_only=True`` from the state it believes after
  what the camera saw (the vision-only brackets of an occluded suite).
- ``WorldModelPredictor``: any checkpoint through ``worldmodel.inference.Predictor``. Velocity
  candidates become future fingertip poses by integrating the commanded position
  (``dt * max_speed * u`` per step, clipped to the env's fingertip workspace, all three read
  from ``env.unwrapped.limits``; height and orientation fixed); ``mode="exact"`` decodes
  images (pose read from the markers), ``mode="fast"`` stays in latent space and uses the
  model's pose readout.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch

from controller.limits import env_limits
from core.patches import FRICTION_PATCHES, mirror_patch
from core.pose import MarkerPoseEstimator, PoseConfig
from envs.oracle import carry_step, with_objects
from envs.physics import pose_from_qpos
from worldmodel.data.commanded import pose_input_of
from worldmodel.inference import Predictor


def integrate_ee(ee_xy, candidates: torch.Tensor, limits: Any) -> torch.Tensor:
    """Commanded fingertip positions (K, H, 2) from the current (2,) and velocities (K, H, 2)
    in units of the env's max_speed, clipped per step to its workspace like the env.

    limits: the env's ``EnvLimits`` (``env.unwrapped.limits``): ``dt * max_speed`` m per step
    at ``|u| = 1``, clipped to ``ee_workspace`` ((x0, x1), (y0, y1)).
    """
    step = float(limits.dt) * float(limits.max_speed)
    (x0, x1), (y0, y1) = limits.ee_workspace
    cur = torch.as_tensor(np.asarray(ee_xy, dtype=np.float32)[:2])
    cand = torch.as_tensor(candidates, dtype=torch.float32).clamp(-1, 1)
    lo = torch.tensor([x0, y0], dtype=torch.float32)
    hi = torch.tensor([x1, y1], dtype=torch.float32)
    out = []
    p = cur.expand(cand.shape[0], 2)
    for t in range(cand.shape[1]):
        p = torch.minimum(torch.maximum(p + cand[:, t] * step, lo), hi)
        out.append(p)
    return torch.stack(out, 1)


class BasePredictor:
    """Interface; see the module docstring."""

    name = "base"
    predicts_taxels = False

    def __init__(self) -> None:
        self.env = None
        self.obs: dict | None = None
        self.limits = None  # the env's EnvLimits, set by reset

    def reset(self, env, obs: dict, info: dict) -> None:
        self.env = env
        self.obs = obs
        self.limits = env_limits(env)

    def observe(self, obs: dict, info: dict) -> None:
        self.obs = obs

    def ee_xy(self, candidates: torch.Tensor) -> torch.Tensor:
        if self.limits is None:
            raise RuntimeError(f"{type(self).__name__}.reset(env, obs, info) was not called")
        return integrate_ee(self.obs["ee_pose"], candidates, self.limits)

    def rollout(self, candidates: torch.Tensor) -> dict[str, Any]:
        raise NotImplementedError

    def current_pose(self) -> np.ndarray | None:
        """The predictor's own estimate of the target object's pose now, (3,) x, y, yaw, for
        the steps the camera cannot see it (the MPC asks only when the marker confidence is
        below ``min_pose_confidence``); None: no estimate of its own (the controller keeps the
        last confident camera pose)."""
        return None


ORACLE_BELIEFS = ("true", "blind", "mirror", "touch")
# The touch bracket's hypotheses about the hidden patch: every patch the scenario knows, "none"
# (uniform friction) first, so that while touch has told nothing (equal weights) it plans as
# the blind bracket does.
TOUCH_HYPOTHESES = ("none", *(p for p in FRICTION_PATCHES if p != "none"))
TOUCH_NOISE = 0.1  # N, the touch bracket's default taxel noise (per value)
TOUCH_CONFIDENT = 0.9  # the posterior at which the touch bracket counts a patch as named
# Which of a taxel's three values the touch bracket's likelihood reads: all, the normal force
# alone (a pressure-only pad) or the two shear forces alone.
TOUCH_CHANNELS: dict[str, tuple[int, ...]] = {"all": (0, 1, 2), "normal": (0,), "shear": (1, 2)}


class PatchPosterior:
    """A posterior over the hidden patch's hypotheses, kept by the touch filters (the touch
    bracket and ``controller.touch_filter``): log-weights from a uniform prior, the most probable
    hypothesis (ties go to the first: "none" in ``TOUCH_HYPOTHESES``) and when one first
    reached ``TOUCH_CONFIDENT``.

    patches: the named patch each hypothesis stands for (default: the hypotheses are patch
    names). Several hypotheses may stand for one patch (the learned filter's grid of cells and
    strengths, ``controller.touch_filter.patch_grid``): what is reported (:meth:`as_dict`,
    ``confident``) is then the patches' summed probability."""

    def __init__(self, hypotheses: tuple[str, ...] = TOUCH_HYPOTHESES,
                 patches: tuple[str, ...] | None = None) -> None:  # fmt: skip
        self.hypotheses = tuple(hypotheses)
        self.patches = self.hypotheses if patches is None else tuple(patches)
        if len(self.patches) != len(self.hypotheses):
            raise ValueError(f"{len(self.patches)} patches for {len(self.hypotheses)} "
                             "hypotheses; one per hypothesis expected")  # fmt: skip
        self.log_weights = np.zeros(len(self.hypotheses))
        self.steps = 0
        # (observed steps, patch) when a patch first reached TOUCH_CONFIDENT
        self.confident: tuple[int, str] | None = None

    def update(self, log_likelihood: np.ndarray) -> int:
        """Add one step's log-likelihoods (H,); returns the index of the most probable."""
        self.log_weights += np.asarray(log_likelihood, np.float64)
        best = self.best
        self.steps += 1
        patch = self.patches[best]
        if self.confident is None and self.as_dict()[patch] >= TOUCH_CONFIDENT:
            self.confident = (self.steps, patch)
        return best

    def skip(self) -> int:
        """A step that tells nothing (counted, the weights unchanged); returns the best."""
        self.steps += 1
        return self.best

    @property
    def best(self) -> int:
        """The index of the most probable hypothesis (the first of equals)."""
        return int(np.argmax(self.log_weights))

    def probabilities(self) -> np.ndarray:
        """(H,) the normalised posterior over the hypotheses."""
        w = np.exp(self.log_weights - self.log_weights.max())
        return w / w.sum()

    def as_dict(self) -> dict[str, float]:
        """Each patch's probability (summed over the hypotheses that stand for it)."""
        out: dict[str, float] = {}
        for patch, p in zip(self.patches, self.probabilities().tolist(), strict=True):
            out[patch] = out.get(patch, 0.0) + p
        return out


class PatchBelief:
    """What a touch filter told about the hidden patch, for a predictor that keeps a
    :class:`PatchPosterior` in ``_posterior`` (the touch bracket, ``controller.touch_filter``;
    None: it infers no patch). The benchmark's episode records read it."""

    _posterior: PatchPosterior | None = None

    def posterior(self) -> dict[str, float] | None:
        """The probability of each patch hypothesis now (None: no patch inferred)."""
        return None if self._posterior is None else self._posterior.as_dict()

    @property
    def confident(self) -> tuple[int, str] | None:
        """(observed steps, patch) when a patch (its hypotheses summed) first reached
        ``TOUCH_CONFIDENT``."""
        return None if self._posterior is None else self._posterior.confident

    def best_hypothesis(self) -> str | None:
        """The most probable hypothesis' label now (the touch bracket's: a patch name; the
        learned filter's grid: a cell and strength, e.g. ``cell(+0.50,+1.00)x0.5``)."""
        return None if self._posterior is None else self._posterior.hypotheses[self._posterior.best]


class OraclePredictor(PatchBelief, BasePredictor):
    """Batched simulator rollouts from the env's true current state (``vision_only``: from
    the state it believes after what the camera saw).

    belief: what the planning copy assumes about the hidden friction patch (the information
    brackets of the benchmark): ``"true"`` the episode's patch (the oracle), ``"blind"``
    uniform friction (patch ``none``: no information), ``"mirror"`` the left/right mirrored
    patch (a confidently wrong belief). Only the rollouts see the belief; the real episode
    keeps the true patch. Scenarios without a hidden patch (household) accept only ``"true"``.

    repeat: each planned action is held this many control steps in the rollouts (macro
    actions), so a horizon of H looks H x repeat steps ahead; predictions are returned at the
    macro steps, (K, H, ...). One-step rollouts (the safety filter's) are never repeated.

    vision_only: the oracle that knows only what vision gave (the brackets of an occluded
    suite, names ``oracle-vision`` with the blind belief, ``oracle-vision-patch`` with the
    true one). The robot's state is proprioception (always true); the objects' state is a
    belief: on a frame the camera saw (``info["occluded"]`` False: perfect vision) the true
    one, and while occluded the last seen one carried forward by simulating each executed
    action under ``belief`` from (true robot, believed objects) (``envs.oracle.
    carry_step``). The executed action is read from the change of ``info["ee_target"]``
    (in float32, the precision the control loop sends), so it is exact off the workspace
    border. Rollouts start from the true state while the belief is the truth, so with no
    occlusion this plans bit-identically to the non-vision arm of the same belief.

    belief ``"touch"`` (vision_only only; ``oracle-vision-touch``): the bracket that knows what
    vision and touch gave, and the physics up to the hidden patch. It keeps one carried object
    state per hypothesis (``TOUCH_HYPOTHESES``, a uniform prior) and, after every executed
    action, compares the taxels each hypothesis' simulated step would have read with the
    observed ones plus Gaussian sensor noise of ``touch_noise`` N per value (drawn from
    ``seed`` and the episode's seed at each reset, so an episode is reproducible): log-weight
    ``-|taxels_obs + noise - taxels_h|^2 / (2 touch_noise^2)`` over the values
    ``touch_channels`` names (``TOUCH_CHANNELS``: all, the normal forces, the shear). It plans
    with the most probable hypothesis' patch and carried state (ties go to "none": before
    touch has told anything it is the blind bracket). On seen frames every hypothesis restarts
    from the true state; the weights keep what touch told. The true patch reproduces the
    noise-free taxels exactly, so this is the best a controller could do with a perfect model
    of the physics and touch read to ``touch_noise``: what touch can add, as the vision-only
    bracket bounds what vision alone can.
    """

    predicts_taxels = True

    def __init__(self, belief: str = "true", repeat: int = 1, vision_only: bool = False,
                 touch_noise: float = TOUCH_NOISE, seed: int = 0,
                 touch_channels: str = "all") -> None:  # fmt: skip
        super().__init__()
        if belief not in ORACLE_BELIEFS:
            raise ValueError(f"belief={belief!r}; allowed: {ORACLE_BELIEFS}")
        if not (isinstance(repeat, int) and repeat >= 1):
            raise ValueError(f"repeat={repeat!r}; must be an integer >= 1")
        if belief == "touch" and not vision_only:
            raise ValueError(
                "belief='touch' infers the patch while the camera is blind; it needs "
                "vision_only=True (the oracle with the true state knows it)"
            )
        if not (isinstance(touch_noise, int | float) and np.isfinite(touch_noise)
                and touch_noise > 0):  # fmt: skip
            raise ValueError(f"touch_noise={touch_noise!r}; allowed: a finite number > 0 (N)")
        if touch_channels not in TOUCH_CHANNELS:
            raise ValueError(f"touch_channels={touch_channels!r}; allowed: {tuple(TOUCH_CHANNELS)}")
        self.belief = belief
        self.repeat = repeat
        self.vision_only = bool(vision_only)
        self.touch_noise = float(touch_noise)
        self.touch_channels = touch_channels
        self.seed = int(seed)
        self._posterior: PatchPosterior | None = None  # with "touch"
        self._hyp_objects: list[np.ndarray | None] = []  # per hypothesis; None: the truth
        if self.vision_only:
            tail = {"true": "-patch", "blind": ""}.get(belief, f"-{belief}")
            self.name = f"oracle-vision{tail}"
        else:
            self.name = "oracle" if belief == "true" else f"oracle-{belief}"
        self._belief: dict | None = None
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # true state, ee_target
        self.objects: np.ndarray | None = None  # (n, 13) believed objects; None: the truth
        self._plan_state: np.ndarray | None = None  # the believed state rollouts start from

    def reset(self, env, obs: dict, info: dict) -> None:
        super().reset(env, obs, info)
        self._belief = None
        self.objects = self._plan_state = self._last = None
        self._true_pose = np.asarray(info["object_pose"], dtype=np.float64)
        if self.vision_only:
            if "occluded" not in info or "ee_target" not in info:
                raise ValueError(
                    "vision_only=True needs an env whose info has 'occluded' and 'ee_target' "
                    f"(TactilePush-v0); this one has {sorted(info)}"
                )
            self._remember(info)
        if self.belief == "true":
            return
        if "friction_patch" not in info:
            raise ValueError(
                f"belief={self.belief!r} needs a scenario with a hidden friction patch "
                f"(visually_identical); this env's info has none"
            )
        if self.belief == "touch":
            self._posterior = PatchPosterior(TOUCH_HYPOTHESES)
            self._hyp_objects = [None] * len(TOUCH_HYPOTHESES)
            episode = env.unwrapped.np_random_seed
            self._noise = np.random.default_rng([self.seed, max(int(episode), 0)])
            self._belief = {"friction_patch": TOUCH_HYPOTHESES[0]}
            return
        patch = "none" if self.belief == "blind" else mirror_patch(info["friction_patch"])
        self._belief = {"friction_patch": patch}

    @property
    def log_weights(self) -> np.ndarray | None:
        """(len(TOUCH_HYPOTHESES),) the touch bracket's log-weights (None: another belief)."""
        return None if self._posterior is None else self._posterior.log_weights

    def current_pose(self) -> np.ndarray | None:
        """The true pose (the oracle knows the state); ``vision_only``: the last seen one
        carried through the executed actions while the camera is hidden (None when it sees)."""
        if not self.vision_only:
            return self._true_pose.copy()
        if self.objects is None:
            return None
        return pose_from_qpos(np.asarray(self.objects[0][:7], dtype=np.float64))

    def _remember(self, info: dict) -> None:
        target = np.array(info["ee_target"], dtype=np.float64, copy=True)
        self._last = (self.env.unwrapped.get_sim_state(), target)

    def observe(self, obs: dict, info: dict) -> None:
        super().observe(obs, info)
        self._true_pose = np.asarray(info["object_pose"], dtype=np.float64)
        if not self.vision_only:
            return
        if self.belief == "touch":
            self._observe_touch(obs, info)
        elif not info["occluded"]:
            self._believe(None)  # the camera sees the truth
        else:
            self._believe(self._carry(self.objects, self._executed(info), self._belief)[0])
        self._remember(info)

    def _carry(self, objects: np.ndarray | None, action: np.ndarray,
               belief: dict | None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """(objects, taxels) after the executed ``action`` from the last remembered state with
        the believed ``objects`` in it (None: its own, the truth), under ``belief``."""
        env, state = self.env.unwrapped, self._last[0]
        start = state if objects is None else with_objects(env, state, objects)
        return carry_step(env, start, action, belief)

    def _believe(self, objects: np.ndarray | None) -> None:
        """Plan from the true robot with ``objects`` (None: the true state, which the camera
        sees)."""
        self.objects = objects
        env = self.env.unwrapped
        self._plan_state = (
            None if objects is None else with_objects(env, env.get_sim_state(), objects)
        )

    def _executed(self, info: dict) -> np.ndarray:
        """(2,) the action just executed, from the change of the commanded fingertip."""
        lim = self.limits
        step = float(lim.dt) * float(lim.max_speed)
        delta = np.asarray(info["ee_target"], dtype=np.float64)[:2] - self._last[1][:2]
        return (delta / step).astype(np.float32).astype(np.float64)

    def _observe_touch(self, obs: dict, info: dict) -> None:
        """Every hypothesis carries its objects through the executed action; its weight takes
        the likelihood of the (noisy) observed taxels under its simulated ones."""
        action = self._executed(info)
        felt = np.asarray(obs["tactile"], np.float64)
        felt = felt + self._noise.normal(0.0, self.touch_noise, felt.shape)  # every value's
        ch = list(TOUCH_CHANNELS[self.touch_channels])  # (so "all" draws as it always did)
        felt = felt[..., ch]
        carried, loglik = [], np.zeros(len(TOUCH_HYPOTHESES))
        for i, patch in enumerate(TOUCH_HYPOTHESES):
            objects, taxels = self._carry(self._hyp_objects[i], action, {"friction_patch": patch})
            carried.append(objects)
            err = float(np.sum((felt - taxels[..., ch].astype(np.float64)) ** 2))
            loglik[i] = -err / (2.0 * self.touch_noise**2)
        best = self._posterior.update(loglik)  # the first of equals: "none"
        self._belief = {"friction_patch": TOUCH_HYPOTHESES[best]}
        if not info["occluded"]:
            self._hyp_objects = [None] * len(TOUCH_HYPOTHESES)  # the camera sees the truth
            self._believe(None)
        else:
            self._hyp_objects = carried
            self._believe(carried[best])

    def rollout(self, candidates: torch.Tensor) -> dict[str, Any]:
        cand = np.asarray(
            torch.as_tensor(candidates, dtype=torch.float32).numpy(), dtype=np.float64
        )
        r = self.repeat if cand.shape[1] > 1 else 1
        if r > 1:
            cand = np.repeat(cand, r, axis=1)
        out = self.env.unwrapped.oracle_rollout(cand, belief=self._belief, state=self._plan_state)
        if r > 1:
            out = {k: np.asarray(v)[:, r - 1 :: r] for k, v in out.items()}
        res = {k: torch.as_tensor(np.asarray(v)) for k, v in out.items()}
        res["object_pose"] = res["object_pose"].float()
        res["tactile"] = res["tactile"].float()
        res["ee_xy"] = res["ee_pose"][..., :2].float()
        return res


class WorldModelPredictor(BasePredictor):
    """A world-model checkpoint as a predictor.

    checkpoint: a directory (config.json + model.safetensors + normaliser) or an already built
    ``worldmodel.inference.Predictor``. mode: "fast" (latent rollout, pose from the model's
    readout; needs a trained readout; the planning mode) or "exact" (decode images; the cost
    reads the pose from the markers). Exact mode is a diagnostic of the decoded scenes, not a
    way to plan: the marker estimator finds no markers in the blurred predicted frames
    (confidence 0.02), so its pose is the fallback and MPC on it scored 0 of 10 on ``turn``.
    n_samples: latent samples (common to all candidates; their predictions are
    averaged). seed: seeds the prior's samples at every call (deterministic planning).
    device: torch device the checkpoint is loaded on (ignored for an already built Predictor).
    memory: "episode" (a belief filtered once per env step over the whole episode, the
    candidates imagined from it: ``WorldModel.observe`` / ``imagine``) or "context" (the old
    way: a fresh rollout from the last c observations at every call). taxel_jacobian: with
    "episode" memory and a tactile-pipeline model, every rollout also returns
    ``tactile_jacobian`` (K, 4, 4, 3, 2), d step-1 taxels (N) / d first action (action
    units), by forward-mode AD inside the same call (the safety filter needs no extra call).
    anaesthetised: the model is fed the episode's first (no-contact) taxel reading at every step
    instead of the observed one (the evaluation's "anaesthetised" ablation, in closed loop): a
    tactile model keeps its memory and its vision but loses touch.

    Fingertip poses: a checkpoint trained on commanded poses (``ModelConfig.pose_input =
    "commanded"``, ``worldmodel.data.commanded``) is fed the commanded path, rebuilt from the
    episode's first measured pose and the env's ``info["ee_target"]`` exactly as the training
    data rebuilds it from the actions, and imagines the candidates from the current commanded
    target; a measured-pose checkpoint reads ``obs["ee_pose"]``.

    Fast mode's ``object_pose``: with a trained pose-change readout, the last observed pose
    (marker estimate of the observed image, the last confident one kept) plus the predicted
    change; otherwise the absolute readout of the latent.
    """

    def __init__(
        self,
        checkpoint,
        mode: str = "fast",
        n_samples: int = 1,
        seed: int = 0,
        device: str = "cpu",
        memory: str = "episode",
        taxel_jacobian: bool = True,
        anaesthetised: bool = False,
    ):
        super().__init__()
        if mode not in ("exact", "fast"):
            raise ValueError(f"mode must be 'exact' or 'fast', got {mode!r}")
        if memory not in ("episode", "context"):
            raise ValueError(f"memory must be 'episode' or 'context', got {memory!r}")
        if n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {n_samples}")
        self.model = (
            checkpoint
            if isinstance(checkpoint, Predictor)
            else Predictor(Path(checkpoint), device=device)
        )
        self.mode = mode
        self.memory = memory
        self.n_samples = n_samples
        self.seed = seed
        base = (
            "model"
            if isinstance(checkpoint, Predictor)
            else "/".join(Path(str(checkpoint)).parts[-2:])
        )
        self.name = f"{base}-{mode}" + ("-anaesthetised" if anaesthetised else "")
        self.anaesthetised = bool(anaesthetised)
        self._no_touch: np.ndarray | None = None
        self._belief_gen: torch.Generator | None = None
        self.predicts_taxels = bool(self.model.predicts_taxels)
        self.use_pose_change = (
            mode == "fast"
            and memory == "episode"
            and bool(getattr(self.model, "predicts_pose_change", False))
        )
        if mode == "fast" and not (self.model.predicts_object_pose or self.use_pose_change):
            raise ValueError(
                "mode='fast' needs a checkpoint with a trained object-pose readout "
                "(predicts_object_pose is False); use mode='exact'"
            )
        if mode == "exact" and not self.model.predicts_images:
            raise ValueError("mode='exact' needs a model that predicts images; this one does not")
        self.taxel_jacobian = bool(
            taxel_jacobian and memory == "episode" and self.model.model.config.tactile_pipeline
        )
        self.pose_input = pose_input_of(self.model.model)
        self._start: tuple[np.ndarray, np.ndarray] | None = None  # first ee_pose, ee_target
        self._pose = None  # (7,) raw fingertip pose the model was last fed
        self.context: deque = deque(maxlen=self.model.context)
        self._estimator = None
        self.anchor: np.ndarray | None = None  # last observed object pose (x, y, yaw)

    def _fed(self, obs: dict, info: dict) -> dict:
        """The observation the model sees: the no-contact taxels when anaesthetised, the
        commanded fingertip pose for a commanded-pose checkpoint."""
        fed = obs if self._no_touch is None else {**obs, "tactile": self._no_touch}
        if self.pose_input == "commanded":
            ee0, target0 = self._start
            pose = ee0.copy()
            pose[:2] = ee0[:2] + (np.asarray(info["ee_target"], dtype=np.float64)[:2] - target0)
            fed = {**fed, "ee_pose": pose}
        self._pose = np.asarray(fed["ee_pose"], dtype=np.float64)
        return fed

    def reset(self, env, obs: dict, info: dict) -> None:
        super().reset(env, obs, info)
        self._no_touch = (
            np.array(obs["tactile"], dtype=np.float64, copy=True) if self.anaesthetised else None
        )
        if self.pose_input == "commanded":
            if "ee_target" not in info:
                raise ValueError(
                    "this checkpoint reads commanded fingertip poses (pose_input='commanded') "
                    "but the env's info has no 'ee_target'; give the commanded target there"
                )
            self._start = (
                np.array(obs["ee_pose"], dtype=np.float64, copy=True),
                np.array(info["ee_target"], dtype=np.float64, copy=True)[:2],
            )
        obs = self._fed(obs, info)
        self.model.reset(obs)
        # The belief's posterior samples come from this episode's own generator, so an episode
        # does not depend on what ran before it in the process (benchmark workers).
        self._belief_gen = torch.Generator(device=self.model.device).manual_seed(self.seed)
        self.context.clear()
        # Before c observations exist, the first one stands in for the missing history
        # (the robot was at rest before the episode).
        for _ in range(self.model.context):
            self.context.append(obs)
        if self.memory == "episode":
            self.model.observe(obs, generator=self._belief_gen)
        if self.use_pose_change:
            calib = getattr(getattr(env, "unwrapped", env), "camera_calibration", None)
            if calib is None:
                raise ValueError(
                    f"env {type(env).__name__} has no .unwrapped.camera_calibration(): fast mode "
                    "with a pose-change readout anchors it at the observed object pose"
                )
            self._estimator = MarkerPoseEstimator(calib(), PoseConfig())
            self.anchor = None
            self._update_anchor(obs)

    def _update_anchor(self, obs: dict) -> None:
        est = self._estimator(torch.from_numpy(np.ascontiguousarray(obs["image"])))
        if float(est["confidence"]) >= 0.3 or self.anchor is None:
            self.anchor = est["pose"].double().numpy()

    def observe(self, obs: dict, info: dict, frame: str = "observed") -> None:
        """One step of the belief. frame "predicted": the camera did not see the scene
        (occluded), so the image is not read and the model's own predicted frame stands in
        (``BeliefAPI.observe``); the anchor stays the last confident marker pose."""
        super().observe(obs, info)
        fed = self._fed(obs, info)
        self.context.append(fed)
        if self.memory == "episode":
            self.model.observe(fed, generator=self._belief_gen, frame=frame)
        if self.use_pose_change:
            self._update_anchor(obs)

    def future_poses(self, candidates: torch.Tensor) -> np.ndarray:
        """(K, H, 7) raw fingertip poses the model reads: xy integrated from the pose it was
        last fed (measured or commanded), that pose's height and orientation."""
        cur = self._pose
        xy = integrate_ee(cur, candidates, self.limits).double().numpy()
        fut = np.broadcast_to(cur, (*xy.shape[:2], 7)).copy()
        fut[..., :2] = xy
        return fut

    def _action_gain(self, candidates: torch.Tensor) -> torch.Tensor:
        """d first commanded x, y (m) / d first action (action units), (K, 2): the env's step
        length, 0 where the workspace clip holds the fingertip."""
        lim = self.limits
        step = float(lim.dt) * float(lim.max_speed)
        (x0, x1), (y0, y1) = lim.ee_workspace
        cur = torch.as_tensor(np.asarray(self.obs["ee_pose"], dtype=np.float32)[:2])
        u = torch.as_tensor(candidates, dtype=torch.float32)[:, 0]
        free = u.abs() < 1  # integrate_ee clamps the action to [-1, 1]
        p = cur + u.clamp(-1, 1) * step
        lo, hi = torch.tensor([x0, y0]), torch.tensor([x1, y1])
        free &= (p > lo) & (p < hi)
        return step * free.float()

    def rollout(self, candidates: torch.Tensor) -> dict[str, Any]:
        k = candidates.shape[0]
        n = self.n_samples
        fut = self.future_poses(candidates)
        decode = self.mode == "exact"
        if self.memory == "episode":
            out = self.model.imagine(
                fut, n_samples=n, seed=self.seed, decode=decode, taxel_jacobian=self.taxel_jacobian
            )
        else:
            out = self.model.predict(
                list(self.context), fut, n_samples=n, seed=self.seed, decode=decode
            )
        res: dict[str, Any] = {"ee_xy": self.ee_xy(candidates)}

        def mean_over_samples(x):
            return None if x is None else x.reshape(k, n, *x.shape[1:]).mean(1)

        def circular_mean(pose):
            pose = pose.reshape(k, n, *pose.shape[1:])
            # Average yaw on the circle, not linearly.
            yaw = torch.atan2(torch.sin(pose[..., 2]).mean(1), torch.cos(pose[..., 2]).mean(1))
            return torch.cat([pose[..., :2].mean(1), yaw[..., None]], -1)

        if self.mode == "exact":
            res["image"] = mean_over_samples(out["image"])
        elif self.use_pose_change:
            d = mean_over_samples(out["pose_change"])  # (K, H, 3): small angles average
            a = torch.as_tensor(self.anchor, dtype=d.dtype)
            pose = d + a
            res["object_pose"] = torch.cat(
                [pose[..., :2], torch.atan2(torch.sin(pose[..., 2:]), torch.cos(pose[..., 2:]))],
                -1,
            )
        else:
            res["object_pose"] = circular_mean(out["object_pose"])
        res["tactile"] = mean_over_samples(out.get("tactile"))
        if out.get("tactile_jacobian") is not None:
            jac = mean_over_samples(out["tactile_jacobian"])  # (K, 4, 4, 3, 2) N per m
            res["tactile_jacobian"] = jac * self._action_gain(candidates)[:, None, None, None, :]
        return res
