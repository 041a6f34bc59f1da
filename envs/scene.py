"""MJCF of the pushing scene: table, Panda arm with a compliant tactile fingertip, camera, and the
objects of one scenario. Frames: the world frame is the table frame (origin at the centre of the
table top, x away from the robot base, y to its left, z up)."""

from __future__ import annotations

import math

import numpy as np

from core.limits import DEFAULT_LIMITS
from envs import catalog as cat
from envs import panda

PHYSICS_DT = 0.002  # s
CONTROL_DT = DEFAULT_LIMITS.dt  # s, an alias: EnvLimits.dt is the one definition
N_SUBSTEPS = round(CONTROL_DT / PHYSICS_DT)

TABLE_HALF = (0.40, 0.45)  # m, half extents of the table top along x, y
TABLE_HEIGHT = 0.75  # m above the floor
ROBOT_BASE = (-0.47, 0.0, 0.0)  # on a pedestal at the table's -x edge

# Fingertip: a rod hanging from the flange, ending in a spring-loaded pad (slide along the pad
# normal + hinge about the vertical) that carries 16 dome geoms at 6 mm pitch.
FINGER_LENGTH = 0.13  # m, flange to pad centre
PAD_HEIGHT = 0.022  # m, pad centre above the table (objects are >= 2 cm tall)
FINGER_CLEARANCE = 0.02  # m, footprint radius of the fingertip for sampling free starts and spots
TAXEL_PITCH = 0.006  # m
DOME_RADIUS = 0.0025  # m
SENSOR_DEPTH = 0.0175  # m, touch_grid site behind the dome centres
PAD_SLIDE_STIFFNESS = 800.0  # N/m
PAD_HINGE_STIFFNESS = 0.3  # N m / rad
PAD_FRICTION = 0.6
# Soft dome contacts, like the elastomer skin of the real sensor: a few mm of give let a tilted
# object face load several taxel columns with graded force.
DOME_SOLREF = "0.02 1"
DOME_SOLIMP = "0.8 0.95 0.004"

# Collision bits: 1 = table surface, 2 = objects and fingertip.
CAMERA_NAME = "scene_cam"
# The camera frames the pushing workspace, not the whole table: from +x at 67 deg elevation (as
# the whole-table framing was) but zoomed about 1.9x, the most that keeps in view the whole box
# at every start and the marker centres at every goal of 50 reach tasks, and the pad and flange
# during their contact (a search over those; the figures are in
# docs/experiments/2026-12-15-camera-framing.md).
CAMERA_POS = np.array([0.45, -0.008, 1.065])
CAMERA_TARGET = np.array([0.003, 0.007, 0.0])
CAMERA_FOVY = 21.4  # deg, vertical (= horizontal: square images)

SUPPORT_RADIUS = 0.004  # m, the 3 x 3 support spheres under the box
SUPPORT_INSET = 0.012  # m, support centres inside the box outline


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def camera_axes() -> tuple[np.ndarray, np.ndarray]:
    """Camera x (image right) and y (image up) axes in the table frame."""
    fwd = CAMERA_TARGET - CAMERA_POS
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return right, up


def project(points, size: int = 64) -> np.ndarray:
    """Pixel coordinates of table-frame points in a ``size`` x ``size`` frame of the fixed camera.

    points: (..., 3) m. Returns (..., 2) (u, v): u = column, v = row (growing downwards), pixel
    centres at integers, the convention of ``TactilePushEnv.camera_calibration``. Points behind
    the camera get NaN."""
    pts = np.asarray(points, dtype=np.float64)
    right, up = camera_axes()
    fwd = CAMERA_TARGET - CAMERA_POS
    fwd = fwd / np.linalg.norm(fwd)
    d = pts - CAMERA_POS
    depth = d @ fwd
    depth = np.where(depth > 0, depth, np.nan)
    f = 0.5 * size / math.tan(math.radians(CAMERA_FOVY) / 2)
    c = 0.5 * size - 0.5
    return np.stack([c + f * (d @ right) / depth, c - f * (d @ up) / depth], -1)


def taxel_fov_deg() -> float:
    """touch_grid half field of view that puts each bin edge halfway between two dome columns."""
    lever = SENSOR_DEPTH + DOME_RADIUS  # site to the dome's front point
    return math.degrees(2 * math.atan(TAXEL_PITCH / lever))


def dome_offsets() -> list[tuple[int, int, float, float]]:
    """(row, col, y, z) of each dome in the pad body frame; row 0 is the top row, col 0 is at
    pad-frame -x, i.e. table -y at the rest pose... see ``TactilePushEnv`` for the convention."""
    out = []
    for row in range(4):
        z = (1.5 - row) * TAXEL_PITCH
        for col in range(4):
            # Pad frame x = body -y: column 0 (left in the taxel image) sits at body +y.
            y = (1.5 - col) * TAXEL_PITCH
            out.append((row, col, y, z))
    return out


def _finger_xml() -> str:
    domes = "\n".join(
        f'<geom name="dome_{r}_{c}" type="sphere" size="{DOME_RADIUS}" pos="0 {y:.6g} {z:.6g}" '
        f'rgba="0.15 0.15 0.15 1" contype="2" conaffinity="2" '
        f'friction="{PAD_FRICTION} 0.005 0.0001" solref="{DOME_SOLREF}" solimp="{DOME_SOLIMP}" '
        'group="1" mass="0.001"/>'
        for r, c, y, z in dome_offsets()
    )
    pz = -FINGER_LENGTH
    return f"""
<body name="finger" quat="0 1 0 0">
  <geom name="finger_rod" type="capsule" fromto="-0.014 0 -0.01 -0.014 0 {pz + 0.03:.6g}"
        size="0.009" rgba="0.3 0.3 0.32 1" contype="2" conaffinity="2" group="1" mass="0.05"/>
  <geom name="finger_holder" type="box" pos="-0.014 0 {pz + 0.012:.6g}" size="0.008 0.010 0.018"
        rgba="0.3 0.3 0.32 1" contype="2" conaffinity="2" group="1" mass="0.02"/>
  <site name="fingertip" pos="{DOME_RADIUS} 0 {pz:.6g}" size="0.003" rgba="1 0 0 0" group="5"/>
  <body name="pad" pos="0 0 {pz:.6g}">
    <joint name="pad_slide" type="slide" axis="1 0 0" range="-0.012 0.002" limited="true"
           stiffness="{PAD_SLIDE_STIFFNESS}" damping="6" armature="0.01"/>
    <joint name="pad_hinge" type="hinge" axis="0 0 1" range="-0.5 0.5" limited="true"
           stiffness="{PAD_HINGE_STIFFNESS}" damping="0.002" armature="0.0002"/>
    <geom name="pad_core" type="box" pos="-0.006 0 0" size="0.006 0.009 0.009"
          rgba="0.85 0.85 0.8 1" contype="2" conaffinity="2" group="1" mass="0.03"
          friction="{PAD_FRICTION} 0.005 0.0001"/>
    {domes}
    <site name="taxel_site" pos="{-SENSOR_DEPTH} 0 0" xyaxes="0 -1 0 0 0 1" size="0.002"
          rgba="0 0 1 0" group="5"/>
  </body>
</body>"""


def marker_xml(prefix: str, top: float, visible: bool) -> str:
    group = 2 if visible else 4
    z = top + cat.MARKER_THICKNESS / 2
    rows = []
    for name, sign in (("a", 1), ("b", -1)):
        rows.append(
            f'<geom name="{prefix}_marker_{name}" type="cylinder" '
            f'size="{cat.MARKER_RADIUS} {cat.MARKER_THICKNESS / 2}" '
            f'pos="0 {sign * cat.MARKER_OFFSET:.6g} {z:.6g}" material="marker_{name}" '
            f'contype="0" conaffinity="0" group="{group}" mass="0"/>'
        )
    return "\n".join(rows)


def box_object_xml() -> str:
    sx, sy, sz = (0.5 * s for s in cat.BOX_SIZE)
    supports = []
    for ix in (-1, 0, 1):
        for iy in (-1, 0, 1):
            x = ix * (sx - SUPPORT_INSET)
            y = iy * (sy - SUPPORT_INSET)
            supports.append(
                f'<geom name="support_{ix + 1}{iy + 1}" type="sphere" size="{SUPPORT_RADIUS}" '
                f'pos="{x:.6g} {y:.6g} {-sz + SUPPORT_RADIUS:.6g}" contype="0" conaffinity="1" '
                f'friction="{cat.BASE_FRICTION} 0.005 0.0001" group="3" mass="0" '
                'rgba="0.5 0.5 0.5 1"/>'
            )
    return f"""
<body name="obj_box" pos="0 0 {sz:.6g}">
  <freejoint name="obj_box_joint"/>
  <geom name="obj_box_geom" type="box" size="{sx:.6g} {sy:.6g} {sz:.6g}" mass="{cat.BOX_MASS}"
        rgba="0.62 0.45 0.28 1" contype="2" conaffinity="2" group="2"
        friction="{cat.BASE_FRICTION} 0.005 0.0001"/>
  {"".join(supports)}
  {marker_xml("obj_box", sz, True)}
</body>"""


def household_geoms(oid: str, spec: cat.ObjectSpec) -> list[str]:
    """MJCF attributes of the collision geoms of a household object, one string per geom:
    the shape's own (type, size, pos, mass) + the common ones (rgba, collision bits, friction)."""
    s = spec.size
    rgba = f"{_fmt(spec.rgb)} 1"
    common = (
        f'rgba="{rgba}" contype="2" conaffinity="3" group="2" '
        f'friction="{spec.friction} 0.005 0.0001"'
    )
    geoms = []
    if spec.shape == "box":
        geoms.append(f'type="box" size="{_fmt(np.array(s) / 2)}" mass="{spec.mass}"')
    elif spec.shape == "cylinder":
        geoms.append(f'type="cylinder" size="{s[0]} {s[1] / 2}" mass="{spec.mass}"')
    elif spec.shape == "mug":
        geoms.append(f'type="cylinder" size="{s[0]} {s[1] / 2}" mass="{0.85 * spec.mass:.6g}"')
        geoms.append(
            f'type="box" size="0.012 0.006 {0.3 * s[1]:.6g}" pos="{s[0] + 0.01:.6g} 0 0" '
            f'mass="{0.15 * spec.mass:.6g}"'
        )
    elif spec.shape == "sphere":
        geoms.append(f'type="sphere" size="{s[0]}" mass="{spec.mass}"')
    elif spec.shape == "ellipsoid":
        geoms.append(f'type="ellipsoid" size="{_fmt(s)}" mass="{spec.mass}"')
    elif spec.shape == "capsule":
        geoms.append(
            f'type="capsule" size="{s[0]}" fromto="{-s[1] / 2} 0 0 {s[1] / 2} 0 0" '
            f'mass="{spec.mass}"'
        )
    else:
        raise ValueError(f"unknown shape {spec.shape!r} of {oid!r}")
    return [f"{g} {common}" for g in geoms]


def household_object_xml(oid: str, spec: cat.ObjectSpec, target: bool) -> str:
    """One body ``obj_<oid>`` (free joint, geoms, markers on top when ``target``)."""
    half_h = spec.height / 2
    body = [f'<body name="obj_{oid}" pos="0 0 {half_h:.6g}">']
    body.append(f'<freejoint name="obj_{oid}_joint"/>')
    for i, g in enumerate(household_geoms(oid, spec)):
        body.append(f'<geom name="obj_{oid}_geom{i}" {g}/>')
    if target:
        body.append(marker_xml(f"obj_{oid}", half_h, True))
    body.append("</body>")
    return "\n".join(body)


def build_xml(
    objects_xml: str, render_size: int = 480, name: str = "scene", statistic: str = ""
) -> str:
    """The scene's MJCF: table, robot, camera and sensor, then ``objects_xml`` (the scenario's
    object bodies, last, so the robot's ids never depend on the objects). ``statistic``:
    attributes of ``<statistic>`` (fixed visual scales for a model whose objects change at run
    time)."""
    table_friction = cat.TABLE_FRICTION
    right, up = camera_axes()
    tx, ty = TABLE_HALF
    legs = "\n".join(
        f'<geom type="box" size="0.025 0.025 {TABLE_HEIGHT / 2 - 0.02:.6g}" '
        f'pos="{sx * (tx - 0.05):.6g} {sy * (ty - 0.05):.6g} {-TABLE_HEIGHT / 2 - 0.02:.6g}" '
        'rgba="0.35 0.3 0.25 1" contype="0" conaffinity="0" group="0"/>'
        for sx in (-1, 1)
        for sy in (-1, 1)
    )
    fov = taxel_fov_deg()
    size = max(int(render_size), 64)
    return f"""
<mujoco model="tactile_push_{name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{PHYSICS_DT}" integrator="implicitfast" gravity="0 0 -9.81"/>
  <size memory="20M"/>
  <statistic {statistic}/>
  <extension>
    <plugin plugin="mujoco.sensor.touch_grid"/>
  </extension>
  <visual>
    <global offwidth="{size}" offheight="{size}"/>
    <quality shadowsize="0" offsamples="0" numslices="16" numstacks="8"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0 0 0"/>
    <rgba haze="0.15 0.15 0.18 1"/>
  </visual>
  <asset>
    <material name="marker_a" rgba="{_fmt(np.array(cat.MARKER_RGB["a"]) / 255)} 1" emission="1"
              specular="0" shininess="0"/>
    <material name="marker_b" rgba="{_fmt(np.array(cat.MARKER_RGB["b"]) / 255)} 1" emission="1"
              specular="0" shininess="0"/>
  </asset>
  <worldbody>
    <light name="top" directional="true" pos="0 0 2" dir="0 0 -1" castshadow="false"
           diffuse="0.45 0.45 0.45" specular="0 0 0"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 {-TABLE_HEIGHT}" rgba="0.45 0.45 0.48 1"
          contype="1" conaffinity="0" group="0"/>
    <geom name="table" type="box" size="{tx} {ty} 0.02" pos="0 0 -0.02" rgba="0.78 0.78 0.74 1"
          contype="1" conaffinity="0" friction="{table_friction} 0.005 0.0001" group="0"/>
    {legs}
    <geom name="pedestal" type="box" size="0.11 0.11 {TABLE_HEIGHT / 2:.6g}"
          pos="{ROBOT_BASE[0]:.6g} 0 {-TABLE_HEIGHT / 2:.6g}" rgba="0.3 0.3 0.33 1"
          contype="0" conaffinity="0" group="0"/>
    <camera name="{CAMERA_NAME}" pos="{_fmt(CAMERA_POS)}" xyaxes="{_fmt(right)} {_fmt(up)}"
            fovy="{CAMERA_FOVY}"/>
    {panda.arm_xml(ROBOT_BASE, _finger_xml())}
    {objects_xml}
  </worldbody>
  <sensor>
    <plugin name="taxels" plugin="mujoco.sensor.touch_grid" objtype="site" objname="taxel_site">
      <config key="nchannel" value="3"/>
      <config key="size" value="4 4"/>
      <config key="fov" value="{fov:.6f} {fov:.6f}"/>
      <config key="gamma" value="0"/>
    </plugin>
  </sensor>
  <actuator>
    {panda.actuator_xml()}
  </actuator>
</mujoco>
"""
