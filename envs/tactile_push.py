"""The tactile pushing environment ``TactilePush-v0`` (gymnasium + MuJoCo).

The robot, the sensor, the gymnasium API, rewards and the planner interface live here; what
depends on the objects is the scenario's (``envs.scenarios``); option and action checks are in
``envs.options``, sampled starts in ``envs.starts``, physics read-outs in ``envs.physics``,
rendering and the camera calibration in ``envs.rendering``, the state vector in
``envs.sim_state``, the batched oracle in ``envs.oracle`` and camera occlusion in
``envs.occlusion``.
"""

from __future__ import annotations

import math
import os
from typing import ClassVar

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from core.limits import DEFAULT_LIMITS, EnvLimits
from envs import options as opt
from envs import panda, physics, scene, sim_state, starts
from envs.occlusion import Occlusion, OcclusionConfig
from envs.oracle import oracle_rollout
from envs.rendering import CameraRenderer
from envs.scenarios import OBJECT_SETS, SCENARIOS, ObjectHandle, Scenario

IMAGE_SIZE = 64
POS_WEIGHT = 10.0  # reward per metre of position error
YAW_WEIGHT = 1.0  # reward per radian of yaw error
START_MARGIN = 0.002  # m, a given ee_start must be this far outside every object footprint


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
    - more: ``envs.scenarios.register_scenario(name, cls)`` (``envs.scenarios.SCENARIOS`` lists
      them); a scenario decides its objects, their poses, its reset options and footprints.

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

    Refused with a one-line ``ValueError``: an ``object_pose`` or ``goal`` at which the target's
    footprint (a box's half extents rotated by the yaw, a round object's radius) overhangs the
    table top (0.8 x 0.9 m), an ``ee_start`` on an object or off the workspace, and any option
    the scenario does not use (``friction_patch`` on household, ``objects`` or ``object_set`` on
    visually_identical), named with the scenario. The same holds for constructor arguments.

    ## Episode End
    ``terminated`` when the target leaves the table. Truncation after ``max_episode_steps``
    (80 = 8 s, by the registered ``TimeLimit``). A simulator instability (MuJoCo warning, NaN
    state) truncates the episode with ``info["sim_error"]``; the next ``reset`` recovers.
    Gymnasium leaves stepping a finished episode undefined; this env raises ``RuntimeError``
    ("the episode ended at step N ...; call reset()") for a ``step`` after ``terminated=True``
    or after a ``truncated=True`` from a simulator error, and for a ``step`` before any
    ``reset``. (A ``TimeLimit`` truncation is the wrapper's: the env itself could go on.)

    ## Info
    ``object_pose`` (3,) of the target, ``object_poses`` (n, 3) of all objects (target first),
    ``is_success``, ``contact`` (mean pad normal force > 0.05 N during the step), ``slip``
    (contact and the object slid along the pad faster than 5 mm/s on average over the step),
    ``slip_speed`` (m/s, the tangential object-pad displacement at the contact / 0.1 s),
    ``reward_pos``, ``reward_yaw``, ``pos_err`` (m), ``yaw_err`` (rad),
    ``action_clipped``, ``ee_target`` (3,) (the commanded fingertip target, m: the start plus
    the integrated clipped actions, fixed height; the arm lags it and yields to contact forces,
    ``ee_pose`` is where it is), ``sim_error`` (only after an instability), ``friction_patch``
    (visually_identical), ``objects`` (ids), ``target`` (id), ``occluded`` (the frame's occluder).

    ## Arguments
    ``gymnasium.make("TactilePush-v0", scenario="visually_identical", object_set="seen",
    friction_patch=None, max_speed=0.05, success_pos_tol=0.02, success_yaw_tol=10.0,
    render_mode=None, render_size=480, occlusion="none", occlusion_steps=None, occlusion_p=None,
    occlusion_burst=None)``. ``friction_patch`` is the patch used when reset does
    not name one (``None``: sample from ``SEEN_PATCHES`` or ``UNSEEN_PATCHES`` by
    ``object_set``). ``render_mode="rgb_array"`` makes ``render()`` return a
    ``(render_size, render_size, 3)`` frame of the same camera (``envs.video.write_video``
    saves a list of them as GIF/MP4). ``occlusion``: ``"none"``, ``"after_contact"`` (a grey
    camera-side plate hides the target's region from the first contact with it, for
    ``occlusion_steps`` frames or to the end) or ``"dropout"`` (bursts of ``occlusion_burst``
    frames, default 5, each starting with probability ``occlusion_p`` per frame, default 0.1);
    visual only, ``info["occluded"]`` says which frames (``envs.occlusion``).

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
        max_speed: float = DEFAULT_LIMITS.max_speed,
        success_pos_tol: float = 0.02,
        success_yaw_tol: float = 10.0,
        render_mode: str | None = None,
        render_size: int = 480,
        occlusion: str = "none",
        occlusion_steps: int | None = None,
        occlusion_p: float | None = None,
        occlusion_burst: int | None = None,
    ):
        if scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {tuple(SCENARIOS)}, got {scenario!r}")
        if object_set not in OBJECT_SETS:
            raise ValueError(f"object_set must be one of {OBJECT_SETS}, got {object_set!r}")
        cls = SCENARIOS[scenario]
        extra = {"friction_patch": friction_patch}
        for name, value in extra.items():
            if value is not None and name not in cls.constructor_options:
                users = [n for n, c in SCENARIOS.items() if name in c.constructor_options]
                raise ValueError(
                    f"{name} applies to scenario(s) {users} only, got {name}={value!r} with "
                    f"scenario={scenario!r}"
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
        occ = OcclusionConfig.from_args(occlusion, occlusion_steps, occlusion_p, occlusion_burst)
        self.occlusion, self._occlusion = occ, Occlusion(occ)
        kwargs = {k: v for k, v in extra.items() if k in cls.constructor_options}
        self.scene: Scenario = cls(object_set, **kwargs)
        self.scene.render_size = render_size
        self.scenario = scenario
        self.object_set = object_set
        self._limits = EnvLimits(max_speed=float(max_speed))
        self._n_sub = round(self._limits.dt / scene.PHYSICS_DT)
        self.success_pos_tol = float(success_pos_tol)
        self.success_yaw_tol = float(success_yaw_tol)
        self.render_mode = render_mode
        self.render_size = render_size
        self._reset_options = opt.COMMON_OPTIONS + tuple(cls.reset_options)

        self.model: mujoco.MjModel | None = None
        self._use(self.scene.initial_objects())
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
        self._camera = CameraRenderer(m)
        self._alphas = (np.arange(1, self._n_sub + 1) / self._n_sub)[:, None]
        # Episode state (reset() fills it in).
        self._q_cmd = self.rest_q.copy()
        self._tip_target = np.zeros(3)
        self._goal = np.zeros(3)
        self._tactile = np.zeros((4, 4, 3), np.float32)
        self._slip_speed = 0.0
        self._sim_error: str | None = None
        self._has_reset = False
        self._steps = 0  # control steps since the last reset
        self._ended: str | None = None  # why the episode ended, once it has

    # ------------------------------------------------------------------ configuration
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
        return self._limits.max_speed

    @property
    def object_ids(self) -> tuple[str, ...]:
        """Every object id of the scenario (indices of the state vector)."""
        return self.scene.object_ids

    @property
    def target(self) -> str:
        """Id of the episode's target object (the one with the markers and the goal)."""
        if not self._has_reset:
            raise RuntimeError("call reset() before reading the target")
        return self._active[0]

    def target_outline(self, pose) -> np.ndarray:
        """(n, 2) table-frame outline of the target at ``pose`` (x, y, yaw): the four corners of
        a box footprint, 24 points of a round one."""
        return self.scene.footprint(self.target).outline(pose)

    def _use(self, active: list[str]) -> None:
        """Make the model simulate ``active`` (target first): the scenario's model for them,
        with fresh data when it is a new model object."""
        model = self.scene.model_for(active)
        if model is not self.model:
            self.model = model
            self.data = mujoco.MjData(model)
            self._scratch = mujoco.MjData(model)
            self._rollout_data: list[mujoco.MjData] = []
            self._state_spec = mujoco.mjtState.mjSTATE_INTEGRATION
            self._nphys = mujoco.mj_stateSize(model, self._state_spec)
        self._obj: dict[str, ObjectHandle] = self.scene.handles(self.model, active)
        self._active = list(active)

    # ------------------------------------------------------------------ helpers
    def _solve_start(self, xy: np.ndarray, q0: np.ndarray, iters: int = 60):
        target = np.array([xy[0], xy[1], scene.PAD_HEIGHT])
        q, err = self._ik.solve(q0, target, self._tip_quat, iters=iters, tol=1e-4)
        return q, err

    def _set_object_pose(self, oid: str, pose) -> None:
        h = self._obj[oid]
        self.data.qpos[h.qadr : h.qadr + 3] = [pose[0], pose[1], self.scene.rest_height(oid)]
        self.data.qpos[h.qadr + 3 : h.qadr + 7] = physics.yaw_quat(pose[2])
        self.data.qvel[h.dadr : h.dadr + 6] = 0.0

    def _object_pose(self, oid: str) -> np.ndarray:
        a = self._obj[oid].qadr
        return physics.pose_from_qpos(self.data.qpos[a : a + 7])

    def _frame_bodies(self) -> list[int]:
        """Bodies whose motion the slip estimate traces: the pad and every active object."""
        return [self._pad_body] + [self._obj[o].body for o in self._active]

    def _marker_height(self) -> float:
        """Height of the target's marker tops above the table (m)."""
        return self.scene.marker_height(self._active[0])

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        opts = opt.parse_reset(
            options, self.scenario, self._reset_options, self.limits.ee_workspace, self.scene
        )
        rng = self.np_random
        scen = self.scene
        active = scen.begin_episode(rng, opts)
        target = active[0]
        if "object_pose" in opts:
            opt.check_on_table("object_pose", target, opts["object_pose"], scen.footprint(target))
        if "goal" in opts:
            opt.check_on_table("goal", target, opts["goal"], scen.footprint(target))
        self._sim_error = None

        pose, goal, ee = starts.sample_start(
            rng,
            opts.get("object_pose"),
            opts.get("goal"),
            opts.get("ee_start"),
            scen.radius(target),
            self.limits.ee_workspace,
        )
        active, poses = scen.place_others(rng, active, pose, ee, opts)
        poses = {target: pose, **poses}
        self._use(active)
        scen.configure(self.model)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        if opts.get("ee_start") is not None:
            for oid in active:
                if scen.footprint(oid).contains(poses[oid], ee, START_MARGIN):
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
        self._steps = 0
        self._ended = None
        mujoco.mj_forward(m, d)
        self._occlusion.reset(self, seed)
        return self._observation(), self._info(False)

    def step(self, action):
        if not self._has_reset:
            raise RuntimeError("call reset() before step()")
        if self._ended is not None:
            raise RuntimeError(
                f"the episode ended at step {self._steps} ({self._ended}); call reset() to "
                "start a new one"
            )
        act, clipped = opt.check_action(action, self.action_space)
        self._advance(act)
        self._steps += 1
        self._occlusion.step(self)
        obs = self._observation()
        info = self._info(clipped)
        reward = info["reward_pos"] + info["reward_yaw"]
        x, y, _ = info["object_pose"]
        tz = self.data.qpos[self._obj[self._active[0]].qadr + 2]
        (tx, ty) = scene.TABLE_HALF
        terminated = bool(abs(x) > tx or abs(y) > ty or tz < -0.02)
        truncated = self._sim_error is not None
        if truncated:
            info["sim_error"] = self._sim_error
            terminated = False
            self._ended = f"truncated: {self._sim_error}"
        elif terminated:
            self._ended = "terminated: the target left the table"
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

    def _advance(self, act: np.ndarray) -> None:
        """One control step: IK for the new fingertip target, 50 physics steps, taxel mean."""
        m, d = self.model, self.data
        q_next, target, ctrl = self._command(self._q_cmd, self._tip_target, act)
        bodies = self._frame_bodies()
        frames = physics.body_frames(d, bodies)
        adr = self._taxel_adr
        acc = np.zeros(48)
        warn_before = int(d.warning.number.sum())
        for i in range(self._n_sub):
            d.ctrl[:] = ctrl[i]
            mujoco.mj_step(m, d)
            acc += d.sensordata[adr : adr + 48]
        self._q_cmd = q_next
        self._tip_target = target
        self._tactile = physics.taxel_grid(acc / self._n_sub)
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
        self._slip_speed = physics.slip_speed(
            m, d, frames, self._pad_body, self._pad_geoms, self.limits.dt
        )

    def _observation(self) -> dict:
        d = self.data
        ee = np.empty(7)
        ee[:3] = d.site_xpos[self._tip_site]
        mujoco.mju_mat2Quat(ee[3:], d.site_xmat[self._tip_site])
        return {
            "image": self._camera.render(self.model, self.data, IMAGE_SIZE, self._occlusion.plates),
            "tactile": self._tactile.copy(),
            "joint_pos": d.qpos[self._arm_qadr].copy(),
            "ee_pose": ee,
            "desired_goal": self._goal.copy(),
        }

    def _info(self, clipped: bool) -> dict:
        poses = np.array([self._object_pose(o) for o in self._active])
        pose = poses[0]
        pos_err = float(np.linalg.norm(pose[:2] - self._goal[:2]))
        yaw_err = float(abs(physics.wrap(pose[2] - self._goal[2])))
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
            "ee_target": self._tip_target.copy(),
            "objects": list(self._active),
            "target": self._active[0],
            "occluded": self._occlusion.occluded,
        }
        info.update(self.scene.info())
        return info

    # ------------------------------------------------------------------ planner interface
    def get_sim_state(self) -> np.ndarray:
        """Everything a step depends on, as one float64 vector (bit-exact; the layout is in
        ``envs.sim_state``: a header of the episode's fields, then MuJoCo's
        ``mjSTATE_INTEGRATION`` state, solver warm start included)."""
        return sim_state.get_state(self)

    def set_sim_state(self, state) -> None:
        """Restore a vector from :meth:`get_sim_state` of an env with the same scenario (the
        episode goes on from there: ``step`` is allowed again)."""
        sim_state.set_state(self, state)

    def camera_calibration(self) -> dict:
        """Pinhole model of the 64 x 64 observation camera on the plane of the marker tops.

        Returns ``{"width", "height", "homography" (3x3 list: table (x, y, 1) at the marker
        top height -> pixel (u, v, 1), u = column, v = row, pixel centres at integers),
        "marker_rgb" {"a", "b"} (0-255, as rendered), "marker_offset" (m), "marker_height" (m,
        the plane of the homography: the current target's marker tops)}``.
        """
        return self._camera.calibration(
            self.model, self._scratch, IMAGE_SIZE, self._marker_height()
        )

    def oracle_rollout(
        self, actions, nthread: int | None = None, belief: dict | None = None, state=None
    ) -> dict:
        """Simulate candidate action sequences from the current true state (or from ``state``,
        a ``get_sim_state`` vector of this episode); the env is unchanged.

        actions: (K, H, 2) in [-1, 1] (clipped like ``step``). Returns ``object_pose (K, H, 3)``
        of the target, ``tactile (K, H, 4, 4, 3)``, ``ee_pose (K, H, 7)``, ``contact (K, H)``,
        ``slip (K, H)``, each after every control step, bit-identical to stepping the env with
        the same actions. The IK commands of every candidate are computed first (they do not
        depend on the physics); the physics runs in ``mujoco.rollout`` on ``nthread`` threads
        (default: the CPU count, at most 8) from the full state including the solver warm start.
        A candidate that hits a simulator instability gets NaN poses and taxels from then on.
        belief: hidden settings the rollouts assume instead of the episode's (the scenario's
        ``belief_options``, e.g. ``{"friction_patch": "none"}``): a planning copy for the
        benchmark's information brackets; the model is restored exactly afterwards.
        """
        if not self._has_reset:
            raise RuntimeError("call reset() before oracle_rollout()")
        if self._sim_error is not None:
            raise RuntimeError(f"the env is in a failed state ({self._sim_error}); reset() first")
        return oracle_rollout(self, actions, nthread, belief, state)

    # ------------------------------------------------------------------ rendering
    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        return self._camera.render(self.model, self.data, self.render_size, self._occlusion.plates)

    def close(self):
        self._camera.close()
