"""Franka Emika Panda arm from MuJoCo primitives, and the fingertip's differential IK.

Kinematics: the manufacturer's modified Denavit-Hartenberg parameters (Craig convention),
joint limits and speed limits. Frame i follows frame i-1 by
``RotX(alpha) TransX(a) RotZ(q_i) TransZ(d)``; in MJCF that is a body at
``pos = (a, 0, 0) + RotX(alpha) (0, 0, d)``, ``quat = RotX(alpha)`` with a hinge about its z axis.
Link masses are the identified values of Gaz et al. (RA-L 2019); the shapes are capsules and
cylinders around the link segments (meshes cannot be downloaded here).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

# (a m, d m, alpha rad) per joint, then the flange.
DH: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
FLANGE_D = 0.107
JOINT_LIMITS = np.array(
    [
        [-2.8973, 2.8973],
        [-1.7628, 1.7628],
        [-2.8973, 2.8973],
        [-3.0718, -0.0698],
        [-2.8973, 2.8973],
        [-0.0175, 3.7525],
        [-2.8973, 2.8973],
    ]
)
JOINT_MAX_SPEED = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
LINK_RADIUS = (0.06, 0.06, 0.055, 0.055, 0.05, 0.042, 0.035)  # m, visual only
LINK_MASS = (4.97, 0.646, 3.228, 3.587, 1.225, 1.666, 0.735)
NEUTRAL_Q = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
JOINT_NAMES = tuple(f"panda_joint{i + 1}" for i in range(7))
LIMIT_MARGIN = 0.02  # rad kept away from each joint limit by the IK


def _fmt(v) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def _rotx_quat(alpha: float) -> tuple[float, float, float, float]:
    return (math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0)


def arm_xml(base_pos: tuple[float, float, float], flange_children: str) -> str:
    """MJCF of the arm's kinematic chain, rooted at ``base_pos``; ``flange_children`` is inserted
    into the flange body (the fingertip)."""
    white = 'rgba="0.92 0.92 0.92 1"'
    dark = 'rgba="0.25 0.25 0.27 1"'
    # Link body i carries the geometry from its own origin to the origin of body i+1.
    next_pos = []
    for i in range(7):
        if i + 1 < 7:
            a, d, alpha = DH[i + 1]
            p = np.array([a, 0.0, 0.0]) + np.array([0.0, -math.sin(alpha) * d, math.cos(alpha) * d])
        else:
            p = np.array([0.0, 0.0, FLANGE_D])
        next_pos.append(p)
    xml = [
        f'<body name="panda_link0" pos="{_fmt(base_pos)}">',
        f'<geom name="panda_base" type="cylinder" size="0.09 0.05" pos="0 0 0.05" {white} '
        'contype="0" conaffinity="0" group="1"/>',
    ]
    closers = ["</body>"]
    for i, (a, d, alpha) in enumerate(DH):
        pos = np.array([a, 0.0, 0.0]) + np.array([0.0, -math.sin(alpha) * d, math.cos(alpha) * d])
        lo, hi = JOINT_LIMITS[i]
        xml.append(
            f'<body name="panda_link{i + 1}" pos="{_fmt(pos)}" quat="{_fmt(_rotx_quat(alpha))}" '
            'gravcomp="1">'
        )
        xml.append(
            f'<joint name="{JOINT_NAMES[i]}" type="hinge" axis="0 0 1" range="{lo} {hi}" '
            'armature="0.1" damping="1" limited="true"/>'
        )
        # Joint housing (dark cylinder along the joint axis) and the link segment (white capsule).
        xml.append(
            f'<geom type="cylinder" size="{LINK_RADIUS[i] + 0.005} {LINK_RADIUS[i] + 0.01}" '
            f'{dark} contype="0" conaffinity="0" group="1" mass="0.001"/>'
        )
        seg = next_pos[i]
        if np.linalg.norm(seg) > 1e-6:
            xml.append(
                f'<geom type="capsule" fromto="0 0 0 {_fmt(seg)}" size="{LINK_RADIUS[i]}" {white} '
                f'contype="0" conaffinity="0" group="1" mass="{LINK_MASS[i]}"/>'
            )
        else:
            xml.append(
                f'<geom type="sphere" size="{LINK_RADIUS[i]}" {white} contype="0" conaffinity="0" '
                f'group="1" mass="{LINK_MASS[i]}"/>'
            )
        closers.append("</body>")
    xml.append(f'<body name="panda_flange" pos="0 0 {FLANGE_D}" gravcomp="1">')
    xml.append(flange_children)
    closers.append("</body>")
    return "\n".join(xml + closers[::-1])


def actuator_xml(kp: float = 4000.0) -> str:
    """Stiff joint position servos (critically damped) that track the IK joint targets."""
    rows = []
    for i, name in enumerate(JOINT_NAMES):
        lo, hi = JOINT_LIMITS[i]
        rows.append(
            f'<position name="act_{name}" joint="{name}" kp="{kp}" dampratio="1" '
            f'ctrlrange="{lo} {hi}" ctrllimited="true"/>'
        )
    return "\n".join(rows)


class DifferentialIK:
    """Damped-least-squares differential IK of one site on its own scratch ``MjData``.

    Solves for joint positions that put the site at a target position with a fixed target
    orientation, starting from given joint positions (the previous command, so the solution
    is a smooth, deterministic function of the command history). A null-space term pulls the
    arm towards a rest posture; joints are kept ``LIMIT_MARGIN`` inside their limits.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        site: str,
        qpos_adr: np.ndarray,
        dof_adr: np.ndarray,
        rest_q: np.ndarray,
        damping: float = 0.01,
        null_gain: float = 0.05,
        max_step: float = 0.03,
    ):
        self.model = model
        self.data = mujoco.MjData(model)
        self.site = model.site(site).id
        self.qpos_adr = np.asarray(qpos_adr)
        self.dof_adr = np.asarray(dof_adr)
        self.rest_q = np.asarray(rest_q, dtype=np.float64)
        self.damping = damping
        self.null_gain = null_gain
        self.max_step = max_step
        self.lo = JOINT_LIMITS[:, 0] + LIMIT_MARGIN
        self.hi = JOINT_LIMITS[:, 1] - LIMIT_MARGIN
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self._quat = np.zeros(4)
        self._err_rot = np.zeros(3)
        self._eye7 = np.eye(7)

    def site_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Site position (3,) and rotation matrix (3, 3) at joint positions ``q (7,)``."""
        self.data.qpos[self.qpos_adr] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site].copy(), self.data.site_xmat[self.site].reshape(3, 3)

    def solve(
        self,
        q0: np.ndarray,
        target_pos: np.ndarray,
        target_quat: np.ndarray,
        iters: int = 3,
        tol: float = 0.0,
    ) -> tuple[np.ndarray, float]:
        """Joint positions (7,) near ``q0`` reaching the target; returns (q, position error m).

        Runs ``iters`` DLS iterations, or fewer once both the position error (m) and the
        rotation error (rad) are below ``tol`` (0: always all iterations).
        """
        m, d = self.model, self.data
        q = np.array(q0, dtype=np.float64)
        err_norm = np.inf
        for _ in range(iters):
            d.qpos[self.qpos_adr] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            err_pos = target_pos - d.site_xpos[self.site]
            mujoco.mju_mat2Quat(self._quat, d.site_xmat[self.site])
            # Rotation error as a world-frame rotation vector taking the current to the target.
            mujoco.mju_subQuat(self._err_rot, target_quat, self._quat)
            rot_world = d.site_xmat[self.site].reshape(3, 3) @ self._err_rot
            err = np.concatenate([err_pos, rot_world])
            # Bounded steps keep large corrections (e.g. at reset) on the linearised path.
            scale = max(
                1.0, np.linalg.norm(err_pos) / self.max_step, np.linalg.norm(rot_world) / 0.3
            )
            err = err / scale
            err_norm = float(np.linalg.norm(err_pos))
            if tol > 0 and err_norm < tol and np.linalg.norm(rot_world) < tol:
                break
            mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self.site)
            jac = np.vstack([self._jacp[:, self.dof_adr], self._jacr[:, self.dof_adr]])
            jjt = jac @ jac.T + (self.damping**2) * np.eye(6)
            # One solve gives both the DLS step and the damped pseudo-inverse for the null space.
            sol = np.linalg.solve(jjt, np.column_stack([err, jac]))
            dq = jac.T @ sol[:, 0]
            null = self._eye7 - jac.T @ sol[:, 1:]
            dq += null @ (self.null_gain * (self.rest_q - q))
            q = np.clip(q + dq, self.lo, self.hi)
        d.qpos[self.qpos_adr] = q
        mujoco.mj_kinematics(m, d)
        err_norm = float(np.linalg.norm(target_pos - d.site_xpos[self.site]))
        return q, err_norm
