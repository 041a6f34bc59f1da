"""What a scenario decides, as one base class: ``Scenario``.

``TactilePushEnv`` owns the robot, the sensor, the gymnasium API, the rewards and the planner
interface; everything that depends on *which objects* are on the table is asked of its scenario
object: the MJCF of the objects (and so the compiled model), the objects of an episode and their
poses, the reset options it accepts, footprints for the boundary checks, the target's marker
height, and any extra simulator setting it keeps in ``get_sim_state`` (one number, e.g. the
friction patch).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, ClassVar

import mujoco
import numpy as np

from envs import catalog as cat
from envs import scene

OBJECT_SETS = ("seen", "unseen")


@dataclass(frozen=True)
class Footprint:
    """An object's outline on the table: a rectangle of ``half`` (hx, hy) extents in the object
    frame (boxes), or a circle of ``radius`` about the object's origin (round objects)."""

    radius: float
    half: tuple[float, float] | None = None

    def extent(self, yaw: float) -> tuple[float, float]:
        """Half extents (m) along table x and y of the outline rotated by ``yaw``."""
        if self.half is None:
            return self.radius, self.radius
        c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
        hx, hy = self.half
        return c * hx + s * hy, s * hx + c * hy

    def contains(self, pose, xy, margin: float) -> bool:
        """Whether the point ``xy`` lies within ``margin`` of this outline placed at ``pose``."""
        rel = np.asarray(xy, dtype=np.float64) - np.asarray(pose[:2])
        if self.half is None:
            return float(np.linalg.norm(rel)) < self.radius + margin
        c, s_ = math.cos(pose[2]), math.sin(pose[2])
        local = np.array([c * rel[0] + s_ * rel[1], -s_ * rel[0] + c * rel[1]])
        return bool(np.all(np.abs(local) < np.array(self.half) + margin))

    def outline(self, pose) -> np.ndarray:
        """(n, 2) table-frame outline at ``pose`` (x, y, yaw): the four corners of a box, 24
        points of a circle."""
        if self.half is None:
            ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
            local = self.radius * np.stack([np.cos(ang), np.sin(ang)], 1)
        else:
            hx, hy = self.half
            local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
        x, y, yaw = (float(v) for v in pose)
        rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        return local @ rot.T + np.array([x, y])


@dataclass
class ObjectHandle:
    """Where one object lives in the compiled model: its body id and free-joint addresses."""

    body: int
    qadr: int
    dadr: int

    def __getitem__(self, key: str) -> int:  # handle["qadr"], kept for older callers
        return getattr(self, key)


class Scenario:
    """Base class of a scenario; subclass it, then ``envs.scenarios.register_scenario``.

    Lifecycle in one env: ``__init__`` (constructor arguments) -> ``model_for(initial_objects())``
    once. At every ``reset``: ``parse_options`` -> ``begin_episode`` (objects to try, in order,
    target first; sample any hidden setting here) -> the env samples the target pose, goal and
    fingertip start -> ``place_others`` -> ``model_for(active)`` (a new model, or the current one
    configured) -> ``configure`` (apply the episode's settings to the model). Every random draw
    must come from the ``rng`` passed in, in a fixed order, so a seed replays bit-exactly.

    Subclasses set ``name`` and override at least ``object_ids``, ``objects_xml``, ``footprint``
    and ``rest_height``; object bodies must be named ``obj_<id>`` with a free joint
    ``obj_<id>_joint``, and the target must carry the markers (``scene.marker_xml``).
    """

    name: ClassVar[str] = ""
    reset_options: ClassVar[tuple[str, ...]] = ()
    """Reset options of this scenario besides the common object_pose, ee_start and goal."""
    constructor_options: ClassVar[tuple[str, ...]] = ()
    """``TactilePushEnv`` keyword arguments it uses besides object_set (e.g. friction_patch)."""
    belief_options: ClassVar[tuple[str, ...]] = ()
    """Hidden settings a planner may assume differently from the truth (``planning_belief``)."""

    def __init__(self, object_set: str = "seen", **kwargs: Any):
        if object_set not in OBJECT_SETS:
            raise ValueError(f"object_set must be one of {OBJECT_SETS}, got {object_set!r}")
        if kwargs:
            raise ValueError(
                f"scenario {self.name!r} takes no argument(s) {sorted(kwargs)}; its constructor "
                f"options: {self.constructor_options}"
            )
        self.object_set = object_set
        self.render_size = 480
        self._model: mujoco.MjModel | None = None
        self._built: tuple[str, ...] = ()

    # ------------------------------------------------------------------ objects and model
    @property
    def object_ids(self) -> tuple[str, ...]:
        """Every object id this scenario may put on the table (state vectors index into it)."""
        raise NotImplementedError

    def initial_objects(self) -> list[str]:
        """Objects of the model compiled in the env's constructor (target first)."""
        return [self.object_ids[0]]

    def objects_xml(self, active: list[str]) -> str:
        """MJCF ``<body>`` elements of the objects ``active`` (target first, with markers)."""
        raise NotImplementedError

    def model_for(self, active: list[str]) -> mujoco.MjModel:
        """The model that simulates ``active``: by default one compiled model per object list,
        recompiled when the list changes."""
        if self._model is None or tuple(active) != self._built:
            xml = scene.build_xml(self.objects_xml(active), self.render_size, self.name)
            self._model = mujoco.MjModel.from_xml_string(xml)
            self._built = tuple(active)
        return self._model

    def handles(self, model: mujoco.MjModel, active: list[str]) -> dict[str, ObjectHandle]:
        """Body and joint addresses of the objects ``active`` in ``model``."""
        out = {}
        for oid in active:
            jnt = model.joint(f"obj_{oid}_joint")
            out[oid] = ObjectHandle(
                model.body(f"obj_{oid}").id, int(jnt.qposadr[0]), int(jnt.dofadr[0])
            )
        return out

    def configure(self, model: mujoco.MjModel) -> None:
        """Apply the episode's model-level settings (e.g. friction) to ``model``."""

    # ------------------------------------------------------------------ episodes
    def parse_options(self, options: dict) -> dict:
        """Validate this scenario's own reset options (keys in ``reset_options``)."""
        return {}

    def begin_episode(self, rng: np.random.Generator, opts: dict) -> list[str]:
        """Objects of the new episode, target first (``place_others`` may drop some)."""
        return [self.object_ids[0]]

    def place_others(
        self, rng: np.random.Generator, active: list[str], target_pose, ee, opts: dict
    ) -> tuple[list[str], dict[str, np.ndarray]]:
        """Poses (x, y, yaw) of the objects after the target, clear of it and of the fingertip
        at ``ee``. Returns the objects kept (target first) and their poses (target excluded)."""
        return [active[0]], {}

    def footprint(self, oid: str) -> Footprint:
        """Outline of object ``oid`` on the table."""
        raise NotImplementedError

    def radius(self, oid: str) -> float:
        """Radius of a circle around the footprint (m), for placing objects apart."""
        return self.footprint(oid).radius

    def rest_height(self, oid: str) -> float:
        """Height (m) of the object's origin above the table when it rests upright."""
        raise NotImplementedError

    def marker_height(self, target: str) -> float:
        """Height (m) of the target's marker tops above the table."""
        return 2 * self.rest_height(target) + cat.MARKER_THICKNESS

    def check_active(self, active: list[str]) -> None:
        """Refuse an object list restored from a state vector that this scenario cannot hold."""

    @contextlib.contextmanager
    def planning_belief(self, model, belief: dict) -> Iterator[None]:
        """Inside the block, ``model`` simulates the hidden settings of ``belief`` (keys in
        ``belief_options``) instead of the episode's; on exit the model is restored exactly.
        The env's oracle rollouts plan on such a copy (information brackets of the benchmark).
        """
        unknown = sorted(set(belief) - set(self.belief_options))
        if unknown:
            raise ValueError(
                f"planning belief {unknown} is not a hidden setting of scenario {self.name!r}; "
                f"allowed: {self.belief_options}"
            )
        yield

    # ------------------------------------------------------------------ state and info
    def state_code(self) -> float:
        """One number of hidden state kept in ``get_sim_state`` (-1: none)."""
        return -1.0

    def restore_state_code(self, code: float) -> None:
        """Inverse of ``state_code``; raise ValueError for a value this scenario never wrote."""

    def info(self) -> dict:
        """Extra entries of the env's ``info`` dict."""
        return {}
