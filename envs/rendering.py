"""Offscreen rendering of the fixed scene camera, with a guard against EGL after fork(), and its
pinhole calibration."""

from __future__ import annotations

import math
import os

import mujoco
import numpy as np

from envs import catalog as cat
from envs import scene
from envs.occlusion import add_plates

# Process that created an EGL context. Mesa's EGL does not survive fork(): a forked child that
# renders would hang, so it gets a clear error instead (use a "spawn"/"forkserver" context).
_EGL_PID: int | None = None


class CameraRenderer:
    """RGB frames of camera ``scene.CAMERA_NAME``, one lazily created renderer per size.

    Renderers are created on first use (EGL contexts must not cross a fork) and survive a new
    model with the same camera: the scenes are primitives only, nothing model-specific is
    uploaded to the GL context.
    """

    def __init__(self, model: mujoco.MjModel):
        self.vopt = mujoco.MjvOption()
        self.vopt.geomgroup[:] = [1, 1, 1, 0, 0, 0]  # 3: friction supports / parked, 5: sites
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.cam.fixedcamid = model.camera(scene.CAMERA_NAME).id
        self._renderers: dict[int, mujoco.Renderer] = {}

    def render(
        self, model: mujoco.MjModel, data: mujoco.MjData, size: int, plates: tuple = ()
    ) -> np.ndarray:
        """(size, size, 3) uint8 frame of ``data``; ``plates``: occluders drawn in front of the
        model's geoms (``envs.occlusion.Plate``; none: the frame of the model alone)."""
        r = self._update(model, data, size)
        add_plates(r.scene, plates)
        return r.render().copy()

    def segment(self, model: mujoco.MjModel, data: mujoco.MjData, size: int) -> np.ndarray:
        """(size, size) int32 id of the geom seen at each pixel of the same frame (-1: none).

        For measurements (what the camera frames, how many pixels an object covers); the RGB
        frames of :meth:`render` are unaffected (checked in tests/test_env.py)."""
        r = self._update(model, data, size)
        r.enable_segmentation_rendering()
        try:
            seg = r.render()
        finally:
            r.disable_segmentation_rendering()
        ids = seg[..., 0].astype(np.int32)
        ids[seg[..., 1] != int(mujoco.mjtObj.mjOBJ_GEOM)] = -1
        return ids

    def _update(self, model: mujoco.MjModel, data: mujoco.MjData, size: int) -> mujoco.Renderer:
        """The renderer of ``size`` with its scene updated to ``data``."""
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
                r = mujoco.Renderer(model, size, size)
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
            model,
            data,
            self.vopt,
            None,
            self.cam,
            int(mujoco.mjtCatBit.mjCAT_STATIC | mujoco.mjtCatBit.mjCAT_DYNAMIC),
            r.scene,
        )
        return r

    def calibration(
        self, model: mujoco.MjModel, scratch: mujoco.MjData, size: int, marker_height: float
    ) -> dict:
        """Pinhole model of the ``size`` x ``size`` camera on the plane ``marker_height`` m above
        the table (``TactilePushEnv.camera_calibration`` documents the keys); ``scratch``: a
        data of ``model`` to compute the camera pose in."""
        m = model
        cam = self.cam.fixedcamid
        # The camera is fixed in the world; mj_camlight computes its pose.
        mujoco.mj_kinematics(m, scratch)
        mujoco.mj_camlight(m, scratch)
        pos = scratch.cam_xpos[cam]
        rot = scratch.cam_xmat[cam].reshape(3, 3)  # columns: camera x, y, z in world
        h = marker_height
        f = 0.5 * size / math.tan(math.radians(m.cam_fovy[cam]) / 2)
        c = 0.5 * size - 0.5
        # camera coordinates of (x, y, h): rot.T @ ([x, y, h] - pos) = M @ (x, y, 1)
        plane = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, h]])
        plane[:, 2] -= pos
        cam_m = rot.T @ plane
        # u = f x / (-z) + c ; v = -f y / (-z) + c  (image rows grow downwards)
        proj = np.array([[f, 0.0, -c], [0.0, -f, -c], [0.0, 0.0, -1.0]])
        hom = proj @ cam_m
        hom = hom / hom[2, 2]
        return {
            "width": size,
            "height": size,
            "homography": hom.tolist(),
            "marker_rgb": {k: list(v) for k, v in cat.MARKER_RGB.items()},
            "marker_offset": cat.MARKER_OFFSET,
            "marker_height": h,
        }

    @property
    def sizes(self) -> tuple[int, ...]:
        return tuple(self._renderers)

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
