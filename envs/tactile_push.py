"""The tactile pushing environment ``TactilePush-v0`` (gymnasium + MuJoCo)."""

from __future__ import annotations

import math
import os
from typing import ClassVar

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from mujoco import rollout

from envs import catalog as cat
from envs import panda, scene
from envs.limits import DEFAULT_LIMITS, EnvLimits

SCENARIOS = ("visually_identical", "household")
OBJECT_SETS = ("seen", "unseen")
RESET_OPTIONS = ("object_pose", "ee_start", "friction_patch", "goal", "objects")
IMAGE_SIZE = 64
POS_WEIGHT = 10.0  # reward per metre of position error
YAW_WEIGHT = 1.0  # reward per radian of yaw error
STATE_VERSION = 1
MAX_OBJECTS = cat.CLUSTER_SIZE[1]

# Regions of the table frame (x range, y range), m.
# Deprecated alias for code that still imports it; the env itself reads ``self.limits``.
EE_WORKSPACE = DEFAULT_LIMITS.ee_workspace
ON_TABLE = ((-0.35, 0.35), (-0.40, 0.40))  # allowed object / goal positions in reset options
SAMPLE_REGION = ((-0.06, 0.10), (-0.12, 0.12))  # sampled target positions
CLUSTER_REGION = ((-0.16, 0.24), (-0.28, 0.28))  # sampled positions of the other objects
FINGER_CLEARANCE = 0.02  # m, footprint radius of the fingertip for sampling free starts
START_MARGIN = 0.002  # m, a given ee_start must be this far outside every object footprint


# Process that created an EGL context. Mesa's EGL does not survive fork(): a forked child that
# renders would hang, so it gets a clear error instead (use a "spawn"/"forkserver" context).
_EGL_PID: int | None = None


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


class TactilePushEnv(gym.Env):
    """Planar pushing with a Franka Emika Panda whose fingertip carries a 4 x 4 tactile pad.

    ## Description
    A simulation of the robot setup of the SPOTS paper (Mandil et al.): a 7-joint Panda arm,
    built from MuJoCo primitives with the manufacturer's Denavit-Hartenberg kinematics and joint
    limits, stands at the -x edge of a 0.8 x 0.9 m table and pushes objects with a fingertip at
    a fixed height (pad centre 2.2 cm above the table) and fixed orientation (pad facing +x).
    The fingertip follows the commanded planar velocity through damped-least-squares
    differential IK on ``mj_jacSite`` (joint limits respected; stiff joint position servos track
    the IK solution). The pad is spring-loaded (a slide along its normal, 800 N/m, and a hinge
    about the vertical, 0.3 N m/rad) so that contact spreads over several taxels as the object
    turns. A fixed camera renders 64 x 64 RGB images of the scene, robot included.

    Table frame (all poses): origin at the centre of the table top, x away from the robot base,
    y to its left, z up; yaw in radians about z.

    ## Scenarios (``scenario=``)
    - ``"visually_identical"``: the paper's box (16.1 x 10.1 x 4.9 cm, 1.1 kg; the long side
      along the object's y axis) with two markers on top. Its base rests on a hidden 3 x 3 grid
      of support spheres on a low-friction table (0.05); MuJoCo combines friction by element-wise
      maximum, so each support sets its own friction: 0.15, except one "sandpaper" cell with 0.9
      chosen by ``friction_patch`` (``envs.FRICTION_PATCHES``: ``center``, ``corner_fl``,
      ``corner_fr``, ``corner_bl``, ``corner_br``, ``edge_f``, ``edge_b``, ``edge_l``,
      ``edge_r``, ``none``; f/b = +x/-x, l/r = +y/-y of the object frame). The patch is
      invisible: images are pixel-identical whatever the patch.
    - ``"household"``: a cluster of 3-6 objects from ``envs.HOUSEHOLD_CATALOG`` (23 YCB-like
      boxes, cylinders, a mug, fruit), sampled from ``object_set`` ("seen": 15 training objects,
      "unseen": 8 held-out objects). The first object is the target and carries the markers;
      targets are drawn from objects whose flat top fits them.

    ## Action Space
    ``Box(-1, 1, (2,), float32)``: the fingertip's planar velocity in the table frame as a
    fraction of ``max_speed``. Out-of-range values are clipped (``info["action_clipped"]``);
    NaN/inf, a wrong shape or a non-numeric dtype raise ``ValueError``. The fingertip target is
    kept inside the reachable workspace x in [-0.17, 0.22] m, y in [-0.25, 0.25] m.

    | Num | Action                      | Min | Max | Unit              |
    |-----|-----------------------------|-----|-----|-------------------|
    | 0   | fingertip velocity along x  | -1  | 1   | x max_speed (m/s) |
    | 1   | fingertip velocity along y  | -1  | 1   | x max_speed (m/s) |

    One step is one control period of 0.1 s (10 Hz) = 50 physics steps of 2 ms.

    ## Observation Space
    ``Dict`` (ground truth of the objects is never in the observation, only in ``info``):

    | Key            | Shape     | Dtype   | Meaning                                            |
    |----------------|-----------|---------|----------------------------------------------------|
    | image          | (64,64,3) | uint8   | RGB from the fixed camera ``scene_cam``            |
    | tactile        | (4,4,3)   | float32 | per taxel: normal, shear x, shear y force (N)      |
    | joint_pos      | (7,)      | float64 | arm joint angles (rad)                             |
    | ee_pose        | (7,)      | float64 | fingertip position (m) + quaternion (w, x, y, z)   |
    | desired_goal   | (3,)      | float64 | goal pose of the target object (x m, y m, yaw rad) |

    Tactile: 16 dome geoms (2.5 mm radius, 6 mm pitch) on the pad, read by MuJoCo's
    ``touch_grid`` plugin and averaged over the 50 physics steps of the control step. The
    values are the force the objects exert on the pad, in the pad frame: z (normal) points
    into the finger, so pressing gives a positive normal force; x is horizontal, pointing to
    table -y at the rest orientation; y points up. ``tactile[row, col]``: row 0 is the top row,
    column 0 the taxel at pad-frame -x (table +y side).

    ## Rewards
    Dense: ``reward = reward_pos + reward_yaw`` with ``reward_pos = -10 * pos_err`` (pos_err:
    distance of the target's xy to the goal, m) and ``reward_yaw = -1 * yaw_err`` (absolute
    wrapped yaw difference, rad). ``info["is_success"]`` when ``pos_err <= success_pos_tol`` and
    ``yaw_err <= success_yaw_tol`` (degrees); success does not end the episode (FetchPush
    convention).

    ## Starting State
    ``reset(seed=..., options=...)``. Options (anything not given is sampled from the seed):
    ``object_pose`` (x, y, yaw) of the target; ``ee_start`` (x, y) of the fingertip;
    ``goal`` (x, y, yaw); ``friction_patch`` (visually_identical); ``objects`` (household: list
    of catalog ids, the first is the target). Sampled scenes put the target in
    x in [-0.06, 0.10], y in [-0.12, 0.12] with a random yaw, a goal 6-15 cm away (mostly
    away from the robot) with a yaw change up to 45 deg, and the fingertip just behind the
    target on the line to the goal.

    ## Episode End
    ``terminated`` when the target leaves the table. Truncation after ``max_episode_steps``
    (80 = 8 s, by the registered ``TimeLimit``). A simulator instability (MuJoCo warning, NaN
    state) truncates the episode with ``info["sim_error"]``; the next ``reset`` recovers.

    ## Info
    ``object_pose`` (3,) of the target, ``object_poses`` (n, 3) of all objects (target first),
    ``is_success``, ``contact`` (mean pad normal force > 0.05 N during the step), ``slip``
    (contact and the object slid along the pad faster than 5 mm/s on average over the step),
    ``slip_speed`` (m/s, the tangential object-pad displacement at the contact / 0.1 s),
    ``reward_pos``, ``reward_yaw``, ``pos_err`` (m), ``yaw_err`` (rad),
    ``action_clipped``, ``sim_error`` (only after an instability), ``friction_patch``
    (visually_identical), ``objects`` (ids), ``target`` (id).

    ## Arguments
    ``gymnasium.make("TactilePush-v0", scenario="visually_identical", object_set="seen",
    friction_patch=None, max_speed=0.05, success_pos_tol=0.02, success_yaw_tol=10.0,
    render_mode=None, render_size=480)``. ``friction_patch`` is the patch used when reset does
    not name one (``None``: sample from ``SEEN_PATCHES`` or ``UNSEEN_PATCHES`` by
    ``object_set``). ``render_mode="rgb_array"`` makes ``render()`` return a
    ``(render_size, render_size, 3)`` frame of the same camera (``envs.video.write_video``
    saves a list of them as GIF/MP4).

    Methods for planners: ``get_sim_state`` / ``set_sim_state`` (bit-exact), ``oracle_rollout``
    (simulated outcomes of candidate action sequences) and ``camera_calibration``.

    ## Limits (``env.unwrapped.limits``)
    An ``envs.EnvLimits`` (frozen) holds every control and sensing constant the env uses; a
    controller reads them from the env object instead of copying numbers. ``max_speed`` comes
    from the constructor argument, the rest are the defaults:

    | field | value | unit | meaning |
    |---|---|---|---|
    | ``dt`` | 0.1 | s | control period (one ``step``; 50 physics steps of 2 ms) |
    | ``max_speed`` | 0.05 | m/s | fingertip speed at ``|action| = 1`` |
    | ``ee_workspace`` | ((-0.17, 0.22), (-0.25, 0.25)) | m | box the fingertip target is
      clipped to (and that ``ee_start`` must lie in) |
    | ``contact_threshold`` | 0.05 | N | summed mean pad normal force -> ``info["contact"]`` |
    | ``slip_threshold`` | 0.005 | m/s | object-pad tangential speed -> ``info["slip"]`` |
    | ``taxel_contact_threshold`` | 0.05 | N | a single taxel counts as loaded |
    | ``taxel_mu_limit`` | 1.5 | 1 | shear/normal ratio at which the object slides on the pad |
    | ``taxel_min_normal`` / ``taxel_max_normal`` | 0.2 / 8.0 | N | normal force band of a push |

    ``env.unwrapped.max_speed`` is a read-only alias of ``limits.max_speed``.

    ## Version History
    - v0: initial version.
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scenario: str = "visually_identical",
        object_set: str = "seen",
        friction_patch: str | None = None,
        max_speed: float = 0.05,
        success_pos_tol: float = 0.02,
        success_yaw_tol: float = 10.0,
        render_mode: str | None = None,
        render_size: int = 480,
    ):
        if scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {SCENARIOS}, got {scenario!r}")
        if object_set not in OBJECT_SETS:
            raise ValueError(f"object_set must be one of {OBJECT_SETS}, got {object_set!r}")
        if friction_patch is not None and friction_patch not in cat.FRICTION_PATCHES:
            raise ValueError(
                f"friction_patch must be None or one of {cat.FRICTION_PATCHES}, "
                f"got {friction_patch!r}"
            )
        if friction_patch is not None and scenario != "visually_identical":
            raise ValueError(
                f"friction_patch applies to scenario 'visually_identical' only, got "
                f"friction_patch={friction_patch!r} with scenario={scenario!r}"
            )
        for name, value in (
            ("max_speed", max_speed),
            ("success_pos_tol", success_pos_tol),
            ("success_yaw_tol", success_yaw_tol),
        ):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if not (isinstance(render_size, int) and 16 <= render_size <= 2048):
            raise ValueError(f"render_size must be an int in [16, 2048], got {render_size!r}")
        self.scenario = scenario
        self.object_set = object_set
        self.default_patch = friction_patch
        self._limits = EnvLimits(max_speed=float(max_speed))
        self._n_sub = round(self._limits.dt / scene.PHYSICS_DT)
        self.success_pos_tol = float(success_pos_tol)
        self.success_yaw_tol = float(success_yaw_tol)
        self.render_mode = render_mode
        self.render_size = render_size

        if scenario == "visually_identical":
            self.object_ids: tuple[str, ...] = ("box",)
            self.patch_pool = cat.SEEN_PATCHES if object_set == "seen" else cat.UNSEEN_PATCHES
            first = ["box"]
        else:
            self.object_ids = tuple(cat.HOUSEHOLD_CATALOG)
            pool = cat.SEEN_OBJECTS if object_set == "seen" else cat.UNSEEN_OBJECTS
            self.object_pool = pool
            self.target_pool = tuple(o for o in pool if cat.HOUSEHOLD_CATALOG[o].target_ok)
            first = [self.target_pool[0]]
        self._built: tuple[str, ...] = ()
        self._build(first)
        m = self.model
        self._arm_qadr = np.array([m.joint(n).qposadr[0] for n in panda.JOINT_NAMES])
        self._arm_dadr = np.array([m.joint(n).dofadr[0] for n in panda.JOINT_NAMES])
        self._tip_site = m.site("fingertip").id
        self._taxel_adr = m.sensor("taxels").adr[0]
        self._pad_body = m.body("pad").id
        self._pad_geoms = {g for g in range(m.ngeom) if m.geom_bodyid[g] == self._pad_body}
        self._ik = panda.DifferentialIK(
            m, "fingertip", self._arm_qadr, self._arm_dadr, panda.NEUTRAL_Q
        )
        self._tip_quat = np.array([1.0, 0.0, 0.0, 0.0])
        # Rest posture: the fingertip at (-0.05, 0) on the pad height, found from the common
        # neutral pose with extra damping (large first correction).
        self._ik.damping = 0.05
        self.rest_q, err = self._solve_start(np.array([-0.05, 0.0]), panda.NEUTRAL_Q, iters=150)
        self._ik.damping = 0.01
        if err > 1e-3:
            raise RuntimeError(f"IK failed to find the rest posture (error {err:.4f} m)")
        self._ik.rest_q = self.rest_q

        # Spaces.
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        (tx, ty) = scene.TABLE_HALF
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, (IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8),
                "tactile": spaces.Box(-np.inf, np.inf, (4, 4, 3), np.float32),
                "joint_pos": spaces.Box(
                    panda.JOINT_LIMITS[:, 0], panda.JOINT_LIMITS[:, 1], (7,), np.float64
                ),
                "ee_pose": spaces.Box(-np.inf, np.inf, (7,), np.float64),
                "desired_goal": spaces.Box(
                    np.array([-tx, -ty, -math.pi]), np.array([tx, ty, math.pi]), (3,), np.float64
                ),
            }
        )

        # Rendering (renderers are created lazily: EGL contexts must not cross a fork).
        self._vopt = mujoco.MjvOption()
        self._vopt.geomgroup[:] = [1, 1, 1, 0, 0, 0]  # 3: friction supports, 5: sites
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = m.camera(scene.CAMERA_NAME).id
        self._renderers: dict[int, mujoco.Renderer] = {}

        self._alphas = (np.arange(1, self._n_sub + 1) / self._n_sub)[:, None]
        # Episode state (reset() fills it in).
        self._patch = "none"
        self._q_cmd = self.rest_q.copy()
        self._tip_target = np.zeros(3)
        self._goal = np.zeros(3)
        self._tactile = np.zeros((4, 4, 3), np.float32)
        self._slip_speed = 0.0
        self._sim_error: str | None = None
        self._has_reset = False

    @property
    def limits(self) -> EnvLimits:
        """The env's control and sensing constants (see the table in the class docstring)."""
        return self._limits

    @limits.setter
    def limits(self, value: EnvLimits) -> None:
        if not isinstance(value, EnvLimits):
            raise ValueError(f"limits must be an envs.EnvLimits, got {type(value).__name__}")
        if value.dt != self._limits.dt:
            raise ValueError(
                f"limits.dt={value.dt!r}; the compiled scene fixes dt at {self._limits.dt} s"
            )
        self._limits = value

    @property
    def max_speed(self) -> float:
        """m/s, the fingertip speed at ``|action| = 1`` (read-only: ``self.limits.max_speed``)."""
        return self.limits.max_speed

    # ------------------------------------------------------------------ configuration
    def _apply_patch(self, patch: str) -> None:
        cell = cat.PATCH_CELLS[patch]
        for key, g in self._supports.items():
            mu = cat.PATCH_FRICTION if key == cell else cat.BASE_FRICTION
            self.model.geom_friction[g, 0] = mu
        self._patch = patch

    def _build(self, active: list[str]) -> None:
        """Compile the scene with the objects ``active`` (target first) and fresh data.

        The household model holds only the cluster's objects (an unused free body still costs
        physics time); the arm, pad, sensor and camera come first, so their ids never change.
        Renderers are kept: the scenes are primitives only, nothing model-specific is uploaded.
        """
        objects = list(active) if self.scenario == "household" else None
        self.model = mujoco.MjModel.from_xml_string(
            scene.build_xml(self.scenario, self.render_size, objects)
        )
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._obj = {}
        for oid in active:
            body = m.body(f"obj_{oid}").id
            jnt = m.joint(f"obj_{oid}_joint")
            self._obj[oid] = {"body": body, "qadr": jnt.qposadr[0], "dadr": jnt.dofadr[0]}
        if self.scenario == "visually_identical":
            self._supports = {
                (ix, iy): m.geom(f"support_{ix + 1}{iy + 1}").id
                for ix in (-1, 0, 1)
                for iy in (-1, 0, 1)
            }
        self._scratch = mujoco.MjData(m)
        self._rollout_data: list[mujoco.MjData] = []
        self._state_spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self._nphys = mujoco.mj_stateSize(m, self._state_spec)
        self._active = list(active)
        self._built = tuple(active)

    # ------------------------------------------------------------------ helpers
    def _solve_start(self, xy: np.ndarray, q0: np.ndarray, iters: int = 60):
        target = np.array([xy[0], xy[1], scene.PAD_HEIGHT])
        q, err = self._ik.solve(q0, target, self._tip_quat, iters=iters, tol=1e-4)
        return q, err

    def _set_object_pose(self, oid: str, pose) -> None:
        info = self._obj[oid]
        if self.scenario == "visually_identical":
            z = cat.BOX_SIZE[2] / 2
        else:
            z = cat.HOUSEHOLD_CATALOG[oid].height / 2
        a = info["qadr"]
        self.data.qpos[a : a + 3] = [pose[0], pose[1], z]
        self.data.qpos[a + 3 : a + 7] = _yaw_quat(pose[2])
        self.data.qvel[info["dadr"] : info["dadr"] + 6] = 0.0

    def _object_pose(self, oid: str) -> np.ndarray:
        a = self._obj[oid]["qadr"]
        return self._pose_from_qpos(self.data.qpos[a : a + 7])

    @staticmethod
    def _pose_from_qpos(q: np.ndarray) -> np.ndarray:
        """(x, y, yaw) of a free joint's qpos (x, y, z, qw, qx, qy, qz)."""
        w, x, y, z = q[3:7]
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        return np.array([q[0], q[1], yaw])

    def _free_spot(self, rng, oid: str, centre, ee, placed) -> np.ndarray | None:
        """A random position for ``oid`` near ``centre`` clear of the fingertip and ``placed``."""
        r = self._object_radius(oid)
        (x0, x1), (y0, y1) = CLUSTER_REGION
        for _ in range(300):
            xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            if np.linalg.norm(xy - centre) > 0.32:
                continue
            if np.linalg.norm(xy - ee) < r + FINGER_CLEARANCE + 0.005:
                continue
            if all(np.linalg.norm(xy - p) >= r + rp + 0.005 for p, rp in placed):
                return xy
        return None

    def _touches(self, oid: str, pose, xy, margin: float) -> bool:
        """Whether a fingertip at ``xy`` (table frame) is within ``margin`` of the footprint of
        object ``oid`` at ``pose`` (rectangles for boxes, circles otherwise)."""
        rel = np.asarray(xy, dtype=np.float64) - np.asarray(pose[:2])
        c, s_ = math.cos(pose[2]), math.sin(pose[2])
        local = np.array([c * rel[0] + s_ * rel[1], -s_ * rel[0] + c * rel[1]])
        if self.scenario == "visually_identical":
            half = np.array(cat.BOX_SIZE[:2]) / 2
        elif cat.HOUSEHOLD_CATALOG[oid].shape == "box":
            half = np.array(cat.HOUSEHOLD_CATALOG[oid].size[:2]) / 2
        else:
            return float(np.linalg.norm(rel)) < self._object_radius(oid) + margin
        return bool(np.all(np.abs(local) < half + margin))

    def _object_radius(self, oid: str) -> float:
        if self.scenario == "visually_identical":
            return 0.5 * math.hypot(cat.BOX_SIZE[0], cat.BOX_SIZE[1])
        return cat.HOUSEHOLD_CATALOG[oid].radius

    def _marker_height(self) -> float:
        """Height of the target's marker tops above the table (m)."""
        target = self._active[0]
        h = cat.BOX_SIZE[2] if self.scenario == "visually_identical" else None
        if h is None:
            h = cat.HOUSEHOLD_CATALOG[target].height
        return h + cat.MARKER_THICKNESS

    # ------------------------------------------------------------------ validation
    @staticmethod
    def _vector(options: dict, key: str, n: int) -> np.ndarray | None:
        if key not in options or options[key] is None:
            return None
        value = options[key]
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"reset option {key!r} must be {n} numbers, got {value!r}") from exc
        if arr.shape != (n,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"reset option {key!r} must be {n} finite numbers, got {value!r}")
        return arr

    @staticmethod
    def _check_region(key: str, xy: np.ndarray, region) -> None:
        (x0, x1), (y0, y1) = region
        if not (x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1):
            raise ValueError(
                f"reset option {key!r} = ({xy[0]:.4g}, {xy[1]:.4g}) is off the allowed region: "
                f"x in [{x0}, {x1}] m, y in [{y0}, {y1}] m (table frame)"
            )

    def _parse_options(self, options) -> dict:
        if options is None:
            return {}
        if not isinstance(options, dict):
            raise ValueError(f"options must be a dict or None, got {type(options).__name__}")
        unknown = sorted(set(options) - set(RESET_OPTIONS))
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; allowed: {RESET_OPTIONS}")
        out: dict = {}
        pose = self._vector(options, "object_pose", 3)
        if pose is not None:
            self._check_region("object_pose", pose, ON_TABLE)
            out["object_pose"] = pose
        goal = self._vector(options, "goal", 3)
        if goal is not None:
            self._check_region("goal", goal, ON_TABLE)
            out["goal"] = goal
        ee = self._vector(options, "ee_start", 2)
        if ee is not None:
            self._check_region("ee_start", ee, self.limits.ee_workspace)
            out["ee_start"] = ee
        patch = options.get("friction_patch")
        if patch is not None:
            if self.scenario != "visually_identical":
                raise ValueError(
                    "reset option 'friction_patch' applies to scenario 'visually_identical' only"
                )
            if not isinstance(patch, str) or patch not in cat.FRICTION_PATCHES:
                raise ValueError(
                    f"unknown friction_patch {patch!r}; allowed: {cat.FRICTION_PATCHES}"
                )
            out["friction_patch"] = patch
        objs = options.get("objects")
        if objs is not None:
            if self.scenario != "household":
                raise ValueError("reset option 'objects' applies to scenario 'household' only")
            if isinstance(objs, str) or not isinstance(objs, (list, tuple)):
                raise ValueError(f"reset option 'objects' must be a list of ids, got {objs!r}")
            allowed = tuple(cat.HOUSEHOLD_CATALOG)
            bad = [o for o in objs if o not in cat.HOUSEHOLD_CATALOG]
            if bad:
                raise ValueError(f"unknown object id(s) {bad}; allowed: {allowed}")
            if not 1 <= len(objs) <= MAX_OBJECTS or len(set(objs)) != len(objs):
                raise ValueError(
                    f"reset option 'objects' must list 1 to {MAX_OBJECTS} distinct ids, "
                    f"got {list(objs)}"
                )
            if not cat.HOUSEHOLD_CATALOG[objs[0]].target_ok:
                targets = tuple(o for o in allowed if cat.HOUSEHOLD_CATALOG[o].target_ok)
                raise ValueError(
                    f"the first object is the target and must carry the markers; "
                    f"{objs[0]!r} cannot. Allowed targets: {targets}"
                )
            out["objects"] = list(objs)
        return out

    def _check_action(self, action) -> tuple[np.ndarray, bool]:
        arr = np.asarray(action)
        if arr.dtype.kind not in "fiu":
            raise ValueError(
                f"action must be numeric for {self.action_space}, got dtype {arr.dtype} "
                f"({action!r})"
            )
        if arr.shape != (2,):
            raise ValueError(
                f"action must have shape (2,) for {self.action_space}, got shape {arr.shape} "
                f"({action!r})"
            )
        arr = arr.astype(np.float64)
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"action must be finite for {self.action_space}, got {action!r}")
        clipped = np.clip(arr, -1.0, 1.0)
        return clipped, bool(np.any(clipped != arr))

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        opts = self._parse_options(options)
        rng = self.np_random
        self._sim_error = None

        if self.scenario == "visually_identical":
            patch = opts.get("friction_patch") or self.default_patch
            if patch is None:
                patch = str(self.patch_pool[rng.integers(len(self.patch_pool))])
            self._apply_patch(patch)
            active = ["box"]
        else:
            active = opts.get("objects")
            if active is None:
                n = int(rng.integers(cat.CLUSTER_SIZE[0], cat.CLUSTER_SIZE[1] + 1))
                target = str(self.target_pool[rng.integers(len(self.target_pool))])
                others = [o for o in self.object_pool if o != target]
                picks = rng.choice(len(others), size=n - 1, replace=False)
                active = [target] + [others[i] for i in picks]
        target = active[0]

        pose = opts.get("object_pose")
        if pose is None:
            (x0, x1), (y0, y1) = SAMPLE_REGION
            pose = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(-np.pi, np.pi)])
        goal = opts.get("goal")
        push_dir = rng.uniform(-np.pi / 3, np.pi / 3)
        if goal is None:
            dist = rng.uniform(0.06, 0.15)
            gxy = pose[:2] + dist * np.array([math.cos(push_dir), math.sin(push_dir)])
            (x0, x1), (y0, y1) = ON_TABLE
            gxy = np.clip(gxy, [x0, y0], [x1, y1])
            goal = np.array([gxy[0], gxy[1], _wrap(pose[2] + rng.uniform(-np.pi / 4, np.pi / 4))])
        else:
            if np.linalg.norm(goal[:2] - pose[:2]) > 1e-6:
                push_dir = math.atan2(goal[1] - pose[1], goal[0] - pose[0])
        goal = goal.copy()
        goal[2] = _wrap(goal[2])
        r_target = self._object_radius(target)

        ee = opts.get("ee_start")
        if ee is None:
            u = np.array([math.cos(push_dir), math.sin(push_dir)])
            perp = np.array([-u[1], u[0]])
            for _ in range(50):
                back = r_target + FINGER_CLEARANCE + rng.uniform(0.005, 0.03)
                cand = pose[:2] - back * u + rng.uniform(-0.03, 0.03) * perp
                (x0, x1), (y0, y1) = self.limits.ee_workspace
                cand = np.clip(cand, [x0, y0], [x1, y1])
                if np.linalg.norm(cand - pose[:2]) >= r_target + FINGER_CLEARANCE:
                    break
            ee = cand
        # The others of a household cluster go around the target, clear of the fingertip.
        # Sampled clusters skip an object that finds no free spot and try the next candidate.
        placed = [(pose[:2], r_target)]
        poses = {target: pose}
        named = opts.get("objects") is not None
        if self.scenario == "visually_identical":
            candidates, n_want = [], 0
        elif named:
            candidates, n_want = active[1:], len(active) - 1
        else:
            rest = [o for o in self.object_pool if o != target and o not in active]
            order = rng.permutation(len(rest))
            candidates = active[1:] + [rest[i] for i in order]
            n_want = len(active) - 1
        kept = [target]
        for oid in candidates:
            if len(kept) - 1 >= n_want:
                break
            xy = self._free_spot(rng, oid, pose[:2], ee, placed)
            if xy is None:
                if named:
                    raise ValueError(
                        f"could not place object {oid!r} next to the target without overlap; "
                        "name fewer or smaller objects"
                    )
                continue
            placed.append((xy, self._object_radius(oid)))
            poses[oid] = np.array([xy[0], xy[1], rng.uniform(-np.pi, np.pi)])
            kept.append(oid)
        active = kept
        if tuple(active) != self._built:
            self._build(active)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        if opts.get("ee_start") is not None:
            for oid in active:
                if self._touches(oid, poses[oid], ee, START_MARGIN):
                    raise ValueError(
                        f"ee_start {tuple(float(v) for v in ee)} is on object {oid!r} at "
                        f"{tuple(round(float(v), 4) for v in poses[oid])}; start the fingertip "
                        f"at least {START_MARGIN} m outside the objects"
                    )
        for oid in active:
            self._set_object_pose(oid, poses[oid])
        q, err = self._solve_start(ee, self.rest_q, iters=80)
        if err > 1e-3:
            raise ValueError(f"ee_start {tuple(ee)} is not reachable (IK error {err:.4f} m)")
        d.qpos[self._arm_qadr] = q
        d.ctrl[:] = q
        self._q_cmd = q.copy()
        self._tip_target = np.array([ee[0], ee[1], scene.PAD_HEIGHT])
        self._goal = goal
        self._tactile = np.zeros((4, 4, 3), np.float32)
        self._slip_speed = 0.0
        self._has_reset = True
        mujoco.mj_forward(m, d)
        return self._observation(), self._info(False)

    def step(self, action):
        if not self._has_reset:
            raise RuntimeError("call reset() before step()")
        act, clipped = self._check_action(action)
        if self._sim_error is None:
            self._advance(act)
        obs = self._observation()
        info = self._info(clipped)
        reward = info["reward_pos"] + info["reward_yaw"]
        x, y, _ = info["object_pose"]
        tz = self.data.qpos[self._obj[self._active[0]]["qadr"] + 2]
        (tx, ty) = scene.TABLE_HALF
        terminated = bool(abs(x) > tx or abs(y) > ty or tz < -0.02)
        truncated = self._sim_error is not None
        if truncated:
            info["sim_error"] = self._sim_error
            terminated = False
        return obs, float(reward), terminated, truncated, info

    def _command(
        self, q_cmd: np.ndarray, tip_target: np.ndarray, act: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """IK of one control step: (new joint command (7,), new fingertip target (3,),
        servo targets of the 50 physics steps (50, 7)). Open loop in the commands, so it does
        not depend on the physics state (the oracle plans all candidates' controls up front)."""
        lim = self.limits
        (x0, x1), (y0, y1) = lim.ee_workspace
        target = tip_target.copy()
        step = act * lim.max_speed * lim.dt
        target[:2] = np.clip(target[:2] + step, [x0, y0], [x1, y1])
        q_new, _ = self._ik.solve(q_cmd, target, self._tip_quat, iters=2)
        # Respect the joint speed limits over the control period.
        dq = q_new - q_cmd
        ratio = np.max(np.abs(dq) / (panda.JOINT_MAX_SPEED * lim.dt))
        if ratio > 1.0:
            dq /= ratio
        return q_cmd + dq, target, q_cmd + self._alphas * dq

    @staticmethod
    def _taxel_grid(mean_sensor: np.ndarray) -> np.ndarray:
        """Plugin layout [channel][row from the bottom][col] -> [row from the top][col][ch]."""
        grid = mean_sensor.reshape(3, 4, 4).transpose(1, 2, 0)[::-1]
        return np.ascontiguousarray(grid, dtype=np.float32)

    def _advance(self, act: np.ndarray) -> None:
        """One control step: IK for the new fingertip target, 50 physics steps, taxel mean."""
        m, d = self.model, self.data
        q_next, target, ctrl = self._command(self._q_cmd, self._tip_target, act)
        frames = self._body_frames(d)
        adr = self._taxel_adr
        acc = np.zeros(48)
        warn_before = int(d.warning.number.sum())
        for i in range(self._n_sub):
            d.ctrl[:] = ctrl[i]
            mujoco.mj_step(m, d)
            acc += d.sensordata[adr : adr + 48]
        self._q_cmd = q_next
        self._tip_target = target
        self._tactile = self._taxel_grid(acc / self._n_sub)
        warn_after = int(d.warning.number.sum())
        if warn_after > warn_before or not (
            np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))
        ):
            names = [mujoco.mjtWarning(i).name for i in np.flatnonzero(d.warning.number)]
            what = ", ".join(names) or "NaN state"
            self._sim_error = f"MuJoCo instability at t={d.time:.3f} s: {what}"
            mujoco.mj_resetData(m, d)  # keep a valid state for the observation
            d.qpos[self._arm_qadr] = self.rest_q
            self._tactile = np.zeros((4, 4, 3), np.float32)
        mujoco.mj_forward(m, d)
        self._slip_speed = self._compute_slip(d, frames)

    def _body_frames(self, d: mujoco.MjData) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """World pose (position, rotation matrix) of the pad and of every active object."""
        bodies = [self._pad_body] + [self._obj[o]["body"] for o in self._active]
        return {b: (d.xpos[b].copy(), d.xmat[b].reshape(3, 3).copy()) for b in bodies}

    def _compute_slip(self, d: mujoco.MjData, start: dict) -> float:
        """Mean tangential speed (m/s) of an object sliding along the pad over the last step.

        For each pad-object contact at the end of the step, the material points of the object
        and of the pad now at the contact point are traced back to the start of the step with
        each body's rigid motion; their relative displacement in the contact's tangent plane,
        over the 0.1 s, is the slip speed (insensitive to contact chatter within the step).
        """
        m = self.model
        best = 0.0
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = c.geom1, c.geom2
            if (g1 in self._pad_geoms) == (g2 in self._pad_geoms):
                continue
            other = m.geom_bodyid[g2 if g1 in self._pad_geoms else g1]
            if other not in start:
                continue
            back = []
            for b in (other, self._pad_body):
                local = d.xmat[b].reshape(3, 3).T @ (c.pos - d.xpos[b])
                p0, r0 = start[b]
                back.append(r0 @ local + p0)
            rel = back[1] - back[0]
            n = c.frame[:3]
            tang = rel - np.dot(rel, n) * n
            best = max(best, float(np.linalg.norm(tang)) / self.limits.dt)
        return best

    def _observation(self) -> dict:
        d = self.data
        ee = np.empty(7)
        ee[:3] = d.site_xpos[self._tip_site]
        mujoco.mju_mat2Quat(ee[3:], d.site_xmat[self._tip_site])
        return {
            "image": self._render(IMAGE_SIZE),
            "tactile": self._tactile.copy(),
            "joint_pos": d.qpos[self._arm_qadr].copy(),
            "ee_pose": ee,
            "desired_goal": self._goal.copy(),
        }

    def _info(self, clipped: bool) -> dict:
        poses = np.array([self._object_pose(o) for o in self._active])
        pose = poses[0]
        pos_err = float(np.linalg.norm(pose[:2] - self._goal[:2]))
        yaw_err = float(abs(_wrap(pose[2] - self._goal[2])))
        contact = bool(self._tactile[..., 0].sum() > self.limits.contact_threshold)
        info = {
            "object_pose": pose,
            "object_poses": poses,
            "is_success": bool(
                pos_err <= self.success_pos_tol and yaw_err <= math.radians(self.success_yaw_tol)
            ),
            "contact": contact,
            "slip": bool(contact and self._slip_speed > self.limits.slip_threshold),
            "slip_speed": float(self._slip_speed),
            "reward_pos": -POS_WEIGHT * pos_err,
            "reward_yaw": -YAW_WEIGHT * yaw_err,
            "pos_err": pos_err,
            "yaw_err": yaw_err,
            "action_clipped": bool(clipped),
            "objects": list(self._active),
            "target": self._active[0],
        }
        if self.scenario == "visually_identical":
            info["friction_patch"] = self._patch
        return info

    # ------------------------------------------------------------------ planner interface
    def _header_size(self) -> int:
        return 3 + MAX_OBJECTS + 7 + 3 + 3 + 1 + 48

    def get_sim_state(self) -> np.ndarray:
        """Everything a step depends on, as one float64 vector.

        Layout: [version, patch index, number of active objects, active object indices (6,
        -1 padded), commanded joint positions (7), fingertip target (3), goal (3), slip speed,
        last tactile reading (48)] + MuJoCo's ``mjSTATE_INTEGRATION`` state (time, qpos, qvel,
        act, plugin state, controls, applied forces, mocap, solver warm start).
        """
        head = np.full(self._header_size(), -1.0)
        head[0] = STATE_VERSION
        if self.scenario == "visually_identical":
            head[1] = cat.FRICTION_PATCHES.index(self._patch)
        head[2] = len(self._active)
        for i, oid in enumerate(self._active):
            head[3 + i] = self.object_ids.index(oid)
        k = 3 + MAX_OBJECTS
        head[k : k + 7] = self._q_cmd
        head[k + 7 : k + 10] = self._tip_target
        head[k + 10 : k + 13] = self._goal
        head[k + 13] = self._slip_speed
        head[k + 14 :] = self._tactile.reshape(-1)
        phys = np.empty(self._nphys)
        mujoco.mj_getState(self.model, self.data, phys, self._state_spec)
        return np.concatenate([head, phys])

    def set_sim_state(self, state) -> None:
        """Restore a vector from :meth:`get_sim_state` of an env with the same scenario."""
        state = np.asarray(state, dtype=np.float64)
        if state.ndim != 1 or state.size <= self._header_size() or state[0] != STATE_VERSION:
            raise ValueError(
                f"state must be a 1-D vector of version {STATE_VERSION} from get_sim_state() "
                f"of a {self.scenario!r} env, got shape {state.shape}"
            )
        head, phys = state[: self._header_size()], state[self._header_size() :]
        n_act = int(head[2])
        idx = [int(i) for i in head[3 : 3 + n_act]]
        if not 1 <= n_act <= MAX_OBJECTS or any(not 0 <= i < len(self.object_ids) for i in idx):
            raise ValueError(
                f"state names objects {idx}, invalid for scenario {self.scenario!r}: pass a "
                f"vector from get_sim_state() of a {self.scenario!r} env"
            )
        active = [self.object_ids[i] for i in idx]
        if self.scenario == "household" and not cat.HOUSEHOLD_CATALOG[active[0]].target_ok:
            raise ValueError(f"state has target {active[0]!r}, which cannot carry markers")
        if tuple(active) != self._built:
            self._build(active)
        if phys.shape != (self._nphys,):
            raise ValueError(
                f"state must come from get_sim_state() of a {self.scenario!r} env: the physics "
                f"part has {phys.size} values, objects {active} need {self._nphys}"
            )
        if self.scenario == "visually_identical":
            p = int(head[1])
            if not 0 <= p < len(cat.FRICTION_PATCHES):
                raise ValueError(f"state has an invalid friction patch index {p}")
            self._apply_patch(cat.FRICTION_PATCHES[p])
        k = 3 + MAX_OBJECTS
        self._q_cmd = head[k : k + 7].copy()
        self._tip_target = head[k + 7 : k + 10].copy()
        self._goal = head[k + 10 : k + 13].copy()
        self._slip_speed = float(head[k + 13])
        self._tactile = head[k + 14 :].reshape(4, 4, 3).astype(np.float32)
        mujoco.mj_setState(self.model, self.data, phys, self._state_spec)
        mujoco.mj_forward(self.model, self.data)
        self._sim_error = None
        self._has_reset = True

    def camera_calibration(self) -> dict:
        """Pinhole model of the 64 x 64 observation camera on the plane of the marker tops.

        Returns ``{"width", "height", "homography" (3x3 list: table (x, y, 1) at the marker
        top height -> pixel (u, v, 1), u = column, v = row, pixel centres at integers),
        "marker_rgb" {"a", "b"} (0-255, as rendered), "marker_offset" (m), "marker_height" (m,
        the plane of the homography: the current target's marker tops)}``.
        """
        m = self.model
        cam = self._cam.fixedcamid
        # The camera is fixed in the world; mj_camlight computes its pose.
        mujoco.mj_kinematics(m, self._scratch)
        mujoco.mj_camlight(m, self._scratch)
        pos = self._scratch.cam_xpos[cam]
        rot = self._scratch.cam_xmat[cam].reshape(3, 3)  # columns: camera x, y, z in world
        h = self._marker_height()
        f = 0.5 * IMAGE_SIZE / math.tan(math.radians(m.cam_fovy[cam]) / 2)
        c = 0.5 * IMAGE_SIZE - 0.5
        # camera coordinates of (x, y, h): rot.T @ ([x, y, h] - pos) = M @ (x, y, 1)
        plane = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, h]])
        plane[:, 2] -= pos
        cam_m = rot.T @ plane
        # u = f x / (-z) + c ; v = -f y / (-z) + c  (image rows grow downwards)
        proj = np.array([[f, 0.0, -c], [0.0, -f, -c], [0.0, 0.0, -1.0]])
        hom = proj @ cam_m
        hom = hom / hom[2, 2]
        return {
            "width": IMAGE_SIZE,
            "height": IMAGE_SIZE,
            "homography": hom.tolist(),
            "marker_rgb": {k: list(v) for k, v in cat.MARKER_RGB.items()},
            "marker_offset": cat.MARKER_OFFSET,
            "marker_height": h,
        }

    def oracle_rollout(self, actions, nthread: int | None = None) -> dict:
        """Simulate candidate action sequences from the current true state; the env is unchanged.

        actions: (K, H, 2) in [-1, 1] (clipped like ``step``). Returns ``object_pose (K, H, 3)``
        of the target, ``tactile (K, H, 4, 4, 3)``, ``ee_pose (K, H, 7)``, ``contact (K, H)``,
        ``slip (K, H)``, each after every control step, bit-identical to stepping the env with
        the same actions. The IK commands of every candidate are computed first (they do not
        depend on the physics); the physics runs in ``mujoco.rollout`` on ``nthread`` threads
        (default: the CPU count, at most 8) from the full state including the solver warm start.
        A candidate that hits a simulator instability gets NaN poses and taxels from then on.
        """
        if not self._has_reset:
            raise RuntimeError("call reset() before oracle_rollout()")
        arr = np.asarray(actions)
        if arr.dtype.kind not in "fiu" or arr.ndim != 3 or arr.shape[2] != 2 or arr.size == 0:
            raise ValueError(
                f"actions must be a numeric (K, H, 2) array, got shape {arr.shape} "
                f"dtype {arr.dtype}"
            )
        arr = arr.astype(np.float64)
        if not np.all(np.isfinite(arr)):
            raise ValueError("actions must be finite (found NaN or inf)")
        arr = np.clip(arr, -1.0, 1.0)
        k_n, h_n = arr.shape[:2]
        n_sub = self._n_sub
        m, d = self.model, self.data
        if self._sim_error is not None:
            raise RuntimeError(f"the env is in a failed state ({self._sim_error}); reset() first")
        # 1. Open-loop IK: servo targets of every physics step of every candidate.
        ctrl = np.empty((k_n, h_n * n_sub, m.nu))
        for k in range(k_n):
            q_cmd, tip = self._q_cmd, self._tip_target
            for h in range(h_n):
                q_cmd, tip, seq = self._command(q_cmd, tip, arr[k, h])
                ctrl[k, h * n_sub : (h + 1) * n_sub] = seq
        # 2. Physics of all candidates in C, from the full state and warm start.
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        init = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, init, spec)
        nthread = nthread or min(8, os.cpu_count() or 1)
        if len(self._rollout_data) != nthread:
            self._rollout_data = [mujoco.MjData(m) for _ in range(nthread)]
        states, sensors = rollout.rollout(
            m,
            self._rollout_data,
            init[None],
            ctrl,
            initial_warmstart=d.qacc_warmstart[None].copy(),
            persistent_pool=False,
        )
        # 3. Per control step: the same read-out as step().
        out = {
            "object_pose": np.full((k_n, h_n, 3), np.nan),
            "tactile": np.full((k_n, h_n, 4, 4, 3), np.nan, np.float32),
            "ee_pose": np.full((k_n, h_n, 7), np.nan),
            "contact": np.zeros((k_n, h_n), bool),
            "slip": np.zeros((k_n, h_n), bool),
        }
        adr = self._taxel_adr
        taxels = sensors[:, :, adr : adr + 48].reshape(k_n, h_n, n_sub, 48)
        scratch = self._scratch
        info = self._obj[self._active[0]]
        tip = self._tip_site
        frames0 = self._body_frames(d)
        for k in range(k_n):
            frames = frames0
            for h in range(h_n):
                end = states[k, (h + 1) * n_sub - 1]
                if not np.all(np.isfinite(states[k, h * n_sub : (h + 1) * n_sub])):
                    break  # instability: NaN from here on for this candidate
                mujoco.mj_setState(m, scratch, end, spec)
                mujoco.mj_forward(m, scratch)
                # summed in substep order, like step(), so the mean is bit-identical
                acc = np.zeros(48)
                for i in range(n_sub):
                    acc += taxels[k, h, i]
                grid = self._taxel_grid(acc / n_sub)
                out["tactile"][k, h] = grid
                a = info["qadr"]
                out["object_pose"][k, h] = self._pose_from_qpos(scratch.qpos[a : a + 7])
                out["ee_pose"][k, h, :3] = scratch.site_xpos[tip]
                mujoco.mju_mat2Quat(out["ee_pose"][k, h, 3:], scratch.site_xmat[tip])
                contact = bool(grid[..., 0].sum() > self.limits.contact_threshold)
                out["contact"][k, h] = contact
                slip = self._compute_slip(scratch, frames)
                out["slip"][k, h] = contact and slip > self.limits.slip_threshold
                frames = self._body_frames(scratch)
        return out

    # ------------------------------------------------------------------ rendering
    def _render(self, size: int) -> np.ndarray:
        global _EGL_PID
        r = self._renderers.get(size)
        if r is None:
            if _EGL_PID is not None and _EGL_PID != os.getpid():
                raise RuntimeError(
                    "this process was forked from one that had already rendered with EGL, which "
                    "hangs; create vector envs with a 'spawn' or 'forkserver' context, e.g. "
                    "envs.make_vector_env(n) or AsyncVectorEnv(fns, context='spawn')"
                )
            try:
                r = mujoco.Renderer(self.model, size, size)
            except Exception as exc:  # MuJoCo raises FatalError/RuntimeError without a GL
                raise RuntimeError(
                    f"offscreen rendering failed ({exc}). MuJoCo picks its GL backend when it is "
                    f"first imported (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} now): set "
                    "MUJOCO_GL=egl in the environment, or import envs before mujoco"
                ) from exc
            _EGL_PID = os.getpid()
            r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            self._renderers[size] = r
        # Static + dynamic geoms only: no decorations (contact points, taxel boxes).
        mujoco.mjv_updateScene(
            self.model,
            self.data,
            self._vopt,
            None,
            self._cam,
            int(mujoco.mjtCatBit.mjCAT_STATIC | mujoco.mjtCatBit.mjCAT_DYNAMIC),
            r.scene,
        )
        return r.render().copy()

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        return self._render(self.render_size)

    def close(self):
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
