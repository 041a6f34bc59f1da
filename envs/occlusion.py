"""Camera occlusion of ``TactilePushEnv`` (the constructor's ``occlusion=`` options): visual only.

An occluded frame shows a camera-side occluder: a matte grey plate, 0.25 m in front of the lens
and facing it, that hides the target's region. It is no part of the MuJoCo model (it is added to
the rendered scene, :meth:`envs.rendering.CameraRenderer.render`), so physics, taxels,
proprioception and ``get_sim_state`` are the same whatever the option, bit for bit; ``info``
keeps the ground truth and says ``occluded``.

The plate is placed when an occlusion starts and stays for its frames: it covers, in the
camera's view, the cylinder from the table up to the marker tops around the target's position
then, of radius the target's footprint radius plus the farthest it can travel during the
occlusion (``cover_radius``). "To the end of the episode" covers the whole view (the object may
go anywhere). Neutral grey has no chroma, so the marker pose estimator sees no marker there.

Modes (``OCCLUSION_MODES``):

- ``"none"``: no occluder (the default; the env is the one without this module).
- ``"after_contact"``: from the first step at which the pad touches the target (taxel contact
  and a MuJoCo contact between the pad and the target at the end of the step), that step's frame
  and the next ``occlusion_steps - 1`` are occluded (``occlusion_steps=None``: to the end).
- ``"dropout"``: frames hidden in bursts. Each frame (reset's included) that no burst covers
  starts one with probability ``occlusion_p`` (default 0.1); a burst hides ``occlusion_burst``
  frames (default 5 = 0.5 s, the length of a brief occlusion by a passing arm or person), so
  in the long run a fraction ``p b / (1 - p + p b)`` of the frames is hidden (0.36 by default).
  The draws come from a generator seeded from the reset seed, separate from the env's own
  ``np_random``, so a seed gives the same tasks and starts as with ``"none"``; a reset without a
  seed continues the generator (the first one, unseeded, takes fresh entropy like gymnasium's).

The occlusion's own state (running occlusion, dropout generator) is not in ``get_sim_state``:
it follows the env's episode, and ``set_sim_state`` leaves it as it is.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from envs import physics, scene

if TYPE_CHECKING:
    from envs.tactile_push import TactilePushEnv

OCCLUSION_MODES = ("none", "after_contact", "dropout")
DEFAULT_P = 0.1  # per-frame probability that a dropout burst starts
DEFAULT_BURST = 5  # frames per dropout burst (0.5 s)
OCCLUDER_RGBA = (0.3, 0.3, 0.3, 1.0)  # neutral grey: no chroma, no marker mass
OCCLUDER_DEPTH = 0.25  # m, plate centre in front of the camera along its axis
OCCLUDER_THICKNESS = 0.004  # m
MARGIN_PX = 1.5  # pixels of a 64 x 64 frame added around the covered region
# Travel bound for cover_radius: the fingertip target moves at most sqrt(2) max_speed dt per step
# (both action components at 1); the object follows it. Measured on 16 seeded random pushes per
# scenario: the target's largest displacement over n steps is below (n + 1) such steps (1.36 steps
# for n = 1, 2.3 for n = 2, 4.9 for n = 5, 9.3 for n = 10).
DROPOUT_STREAM = 0x0CC1  # second entropy word of the dropout generator's seed


@dataclass(frozen=True)
class OcclusionConfig:
    """The checked ``occlusion*`` constructor arguments of ``TactilePushEnv``."""

    mode: str = "none"
    steps: int | None = None  # after_contact: frames hidden (None: to the end)
    p: float = DEFAULT_P  # dropout: per-frame burst start probability
    burst: int = DEFAULT_BURST  # dropout: frames per burst

    @classmethod
    def from_args(
        cls,
        occlusion: str = "none",
        occlusion_steps: int | None = None,
        occlusion_p: float | None = None,
        occlusion_burst: int | None = None,
    ) -> OcclusionConfig:
        """Check the constructor arguments (one ``ValueError`` line naming the bad value)."""
        if not isinstance(occlusion, str) or occlusion not in OCCLUSION_MODES:
            raise ValueError(f"occlusion must be one of {OCCLUSION_MODES}, got {occlusion!r}")
        given = {
            "occlusion_steps": (occlusion_steps, "after_contact"),
            "occlusion_p": (occlusion_p, "dropout"),
            "occlusion_burst": (occlusion_burst, "dropout"),
        }
        for name, (value, mode) in given.items():
            if value is not None and mode != occlusion:
                raise ValueError(
                    f"{name} applies to occlusion={mode!r} only, got {name}={value!r} "
                    f"with occlusion={occlusion!r}"
                )
        for name, value in (
            ("occlusion_steps", occlusion_steps),
            ("occlusion_burst", occlusion_burst),
        ):
            if value is not None and not (_is_int(value) and value >= 1):
                end = " or None (to the end of the episode)" if name == "occlusion_steps" else ""
                raise ValueError(f"{name} must be an integer >= 1{end}, got {value!r}")
        if occlusion_p is not None and not (
            isinstance(occlusion_p, (int, float))
            and not isinstance(occlusion_p, bool)
            and 0 < occlusion_p <= 1
        ):
            raise ValueError(f"occlusion_p must be a number in (0, 1], got {occlusion_p!r}")
        return cls(
            occlusion,
            None if occlusion_steps is None else int(occlusion_steps),
            DEFAULT_P if occlusion_p is None else float(occlusion_p),
            DEFAULT_BURST if occlusion_burst is None else int(occlusion_burst),
        )

    def env_kwargs(self) -> dict:
        """The constructor arguments that rebuild this configuration ({} for "none", so that
        records of an unoccluded env stay as they were)."""
        if self.mode == "after_contact":
            return {"occlusion": self.mode, "occlusion_steps": self.steps}
        if self.mode == "dropout":
            return {"occlusion": self.mode, "occlusion_p": self.p, "occlusion_burst": self.burst}
        return {}


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


@dataclass(frozen=True)
class Plate:
    """A box geom in the table frame: half extents ``size`` (3,), centre ``pos`` (3,) and
    rotation ``mat`` (9,) row-major (columns: the box axes)."""

    size: np.ndarray
    pos: np.ndarray
    mat: np.ndarray
    rgba: tuple[float, float, float, float] = OCCLUDER_RGBA


def cover_radius(footprint_radius: float, frames: int | None, max_step: float) -> float:
    """Radius (m) of the region around the target's position at the first occluded frame that
    holds its footprint during ``frames`` frames (None: the episode's end, inf); ``max_step``
    (m): the fingertip's largest move in one step (``sqrt(2) max_speed dt``)."""
    if frames is None:
        return math.inf
    return footprint_radius + frames * max_step  # (frames - 1) steps + one of overshoot


def plate_over(xy, radius: float, top: float) -> Plate:
    """The camera-side plate that hides the upright cylinder of ``radius`` (m, inf: the whole
    view) around table point ``xy`` from the table (z = 0) up to ``top`` (m)."""
    right, up = scene.camera_axes()
    fwd = scene.CAMERA_TARGET - scene.CAMERA_POS
    fwd = fwd / np.linalg.norm(fwd)
    half_view = math.tan(math.radians(scene.CAMERA_FOVY) / 2)  # image edge, normalised
    margin = MARGIN_PX * 2 * half_view / 64
    lim = half_view + margin
    if math.isinf(radius):
        lo, hi = np.array([-lim, -lim]), np.array([lim, lim])
    else:
        ang = np.linspace(0.0, 2 * math.pi, 48, endpoint=False)
        # the polygon circumscribing the circle, so that its outline holds the whole disc
        r = radius / math.cos(math.pi / 48)
        ring = np.stack([xy[0] + r * np.cos(ang), xy[1] + r * np.sin(ang)], -1)
        pts = np.concatenate([np.c_[ring, np.zeros(48)], np.c_[ring, np.full(48, top)]])
        d = pts - scene.CAMERA_POS
        depth = d @ fwd
        uv = np.stack([d @ right, d @ up], -1) / depth[:, None]  # normalised image coordinates
        lo = np.clip(uv.min(0) - margin, -lim, lim)
        hi = np.clip(uv.max(0) + margin, -lim, lim)
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    pos = scene.CAMERA_POS + OCCLUDER_DEPTH * (fwd + centre[0] * right + centre[1] * up)
    size = np.array([OCCLUDER_DEPTH * half[0], OCCLUDER_DEPTH * half[1], OCCLUDER_THICKNESS / 2])
    # The plate's near face sits at OCCLUDER_DEPTH - thickness / 2: its outline there covers
    # slightly more of the view than at the centre plane, never less.
    mat = np.stack([right, up, -fwd], axis=1).reshape(-1)  # right-handed: z towards the lens
    return Plate(size, pos, mat)


def add_plates(scn: mujoco.MjvScene, plates: tuple[Plate, ...]) -> None:
    """Append ``plates`` to a scene updated by ``mjv_updateScene`` (before rendering it)."""
    for plate in plates:
        if scn.ngeom >= scn.maxgeom:
            raise RuntimeError(f"the render scene is full ({scn.maxgeom} geoms); no occluder")
        mujoco.mjv_initGeom(
            scn.geoms[scn.ngeom],
            int(mujoco.mjtGeom.mjGEOM_BOX),
            plate.size,
            plate.pos,
            plate.mat,
            np.asarray(plate.rgba, np.float32),
        )
        scn.ngeom += 1


class Occlusion:
    """The occlusion of one env's episodes: ``occluded`` and the ``plates`` of the current
    frame, decided at ``reset`` and after every ``step`` (see the module doc)."""

    def __init__(self, config: OcclusionConfig):
        self.config = config
        self._rng: np.random.Generator | None = None
        self._left: float = 0  # frames of the running occlusion, the current one included
        self._started = False  # after_contact: the occlusion of this episode began
        self._plate: Plate | None = None

    @property
    def occluded(self) -> bool:
        return self._left > 0

    @property
    def plates(self) -> tuple[Plate, ...]:
        return (self._plate,) if self._left > 0 else ()

    def reset(self, env: TactilePushEnv, seed: int | None) -> None:
        """A new episode of ``env`` (reset with ``seed``); decides its first frame."""
        if self.config.mode == "dropout" and (seed is not None or self._rng is None):
            self._rng = np.random.default_rng(None if seed is None else [seed, DROPOUT_STREAM])
        self._left, self._started, self._plate = 0, False, None
        self._frame(env, lambda: False)

    def step(self, env: TactilePushEnv) -> None:
        """``env`` has just stepped: decide the frame it shows now."""
        self._frame(env, lambda: touching_target(env))

    def _frame(self, env: TactilePushEnv, touching: Callable[[], bool]) -> None:
        c = self.config
        if c.mode == "none":
            return
        if self._left > 0:
            self._left -= 1  # the previous frame was one of the running occlusion's
        if c.mode == "after_contact" and not self._started and touching():
            self._started = True
            self._start(env, c.steps)
        elif c.mode == "dropout":
            u = self._rng.random()  # one draw per frame: the schedule depends on the frame only
            if self._left == 0 and u < c.p:
                self._start(env, c.burst)

    def _start(self, env: TactilePushEnv, frames: int | None) -> None:
        self._left = math.inf if frames is None else frames
        target = env._active[0]
        lim = env.limits
        radius = cover_radius(
            env.scene.radius(target), frames, math.sqrt(2) * lim.max_speed * lim.dt
        )
        self._plate = plate_over(env._object_pose(target)[:2], radius, env._marker_height())


def touching_target(env: TactilePushEnv) -> bool:
    """Whether the pad touches ``env``'s target now: taxel contact over the step and a MuJoCo
    contact between a pad geom and a target geom at its end (another object's contact in a
    household cluster does not count)."""
    if not env._tactile[..., 0].sum() > env.limits.contact_threshold:
        return False
    body = env._obj[env._active[0]].body
    return physics.touches(env.model, env.data, env._pad_geoms, body)
