"""Object catalog, friction patches and marker colours of the TactilePush scenarios.

Sizes and masses of the household objects follow the published YCB object set (Calli et al.
2015) where an item exists there; a few extra items stand in for the paper's "additional items
included to ensure robust generalisation testing". Colours are distinct, and none of them can
pass the marker colour thresholds (:data:`MARKER_RGB`, checked by the tests).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# --- visually_identical: the paper's box -----------------------------------------------------
# 16.1 x 10.1 x 4.9 cm, 1.1 kg; the long side lies along the object frame's y axis.
BOX_SIZE = (0.101, 0.161, 0.049)  # full extents along object x, y, z (m)
BOX_MASS = 1.1  # kg

# The hidden friction patch's vocabulary (names, grid cells, mirror, seen / unseen) lives in
# core.patches: the dataset reader uses it without the env.

PATCH_FRICTION = 0.9  # sandpaper (60 grit) on the box base
BASE_FRICTION = 0.15  # bare box base
TABLE_FRICTION = 0.05  # MuJoCo takes the element-wise max: the object's geoms set the friction

# --- markers -----------------------------------------------------------------------------------
# Saturated magenta and cyan with full emission: they render as exactly these values whatever the
# lighting, so a fixed colour threshold finds them in the 64 x 64 images. Marker "a" sits at
# object-frame (0, +MARKER_OFFSET), marker "b" at (0, -MARKER_OFFSET), on top of the target.
MARKER_RGB: dict[str, tuple[int, int, int]] = {"a": (255, 0, 255), "b": (0, 255, 255)}
MARKER_OFFSET = 0.04  # m
MARKER_RADIUS = 0.014  # m
MARKER_THICKNESS = 0.002  # m


def marker_mask(image, which: str, tol: int = 60):
    """Boolean mask of the pixels of marker ``which`` ("a" | "b") in ``image (H, W, 3) uint8``.

    A simple per-channel threshold around :data:`MARKER_RGB`: every channel within ``tol``.
    """
    if which not in MARKER_RGB:
        raise ValueError(f"marker must be one of {sorted(MARKER_RGB)}, got {which!r}")
    ref = np.asarray(MARKER_RGB[which], dtype=np.int16)
    diff = np.abs(np.asarray(image, dtype=np.int16) - ref)
    return np.all(diff <= tol, axis=-1)


# --- household objects -------------------------------------------------------------------------
@dataclass(frozen=True)
class ObjectSpec:
    """One household object.

    shape: "box" (size = full x, y, z extents), "cylinder" (size = radius, height; upright),
    "sphere" (size = radius), "ellipsoid" (size = semi-axes x, y, z), "capsule" (size = radius,
    length of the straight part; lying along object x), "mug" (cylinder radius, height + handle).
    mass in kg, rgb in [0, 1], friction: sliding friction against the table and other objects.
    ``target_ok``: flat top large enough for the two markers, and does not roll.
    """

    shape: str
    size: tuple[float, ...]
    mass: float
    rgb: tuple[float, float, float]
    friction: float = 0.4

    @property
    def target_ok(self) -> bool:
        """Flat top wide enough (along object y) to carry both markers; does not roll."""
        if self.shape == "box":
            half_y = self.size[1] / 2
        elif self.shape == "cylinder":
            half_y = self.size[0]
        else:
            return False
        return half_y >= MARKER_OFFSET + MARKER_RADIUS - 0.004

    @property
    def height(self) -> float:
        """Height of the object's top above the table when resting upright (m)."""
        s = self.size
        if self.shape == "box":
            return s[2]
        if self.shape in ("cylinder", "mug"):
            return s[1]
        if self.shape == "sphere":
            return 2 * s[0]
        if self.shape == "ellipsoid":
            return 2 * s[2]
        if self.shape == "capsule":
            return 2 * s[0]
        raise ValueError(f"unknown shape {self.shape!r}")

    @property
    def radius(self) -> float:
        """Radius of a circle around the footprint (m), used to place objects without overlap."""
        s = self.size
        if self.shape == "box":
            return 0.5 * (s[0] ** 2 + s[1] ** 2) ** 0.5
        if self.shape == "cylinder":
            return s[0]
        if self.shape == "mug":
            return s[0] + 0.025
        if self.shape == "sphere":
            return s[0]
        if self.shape == "ellipsoid":
            return max(s[0], s[1])
        if self.shape == "capsule":
            return s[0] + 0.5 * s[1]
        raise ValueError(f"unknown shape {self.shape!r}")


HOUSEHOLD_CATALOG: dict[str, ObjectSpec] = {
    # seen (training) objects
    "cracker_box": ObjectSpec("box", (0.158, 0.210, 0.060), 0.411, (0.80, 0.15, 0.12), 0.40),
    "sugar_box": ObjectSpec("box", (0.089, 0.175, 0.038), 0.514, (0.95, 0.85, 0.25), 0.40),
    "tomato_soup_can": ObjectSpec("cylinder", (0.033, 0.101), 0.349, (0.70, 0.05, 0.10), 0.35),
    "mustard_bottle": ObjectSpec("box", (0.058, 0.095, 0.190), 0.603, (0.95, 0.75, 0.05), 0.40),
    "tuna_fish_can": ObjectSpec("cylinder", (0.0425, 0.033), 0.171, (0.55, 0.60, 0.65), 0.35),
    "pudding_box": ObjectSpec("box", (0.089, 0.110, 0.035), 0.187, (0.45, 0.25, 0.10), 0.40),
    "gelatin_box": ObjectSpec("box", (0.073, 0.089, 0.028), 0.097, (0.90, 0.45, 0.50), 0.40),
    "potted_meat_can": ObjectSpec("box", (0.051, 0.102, 0.083), 0.370, (0.15, 0.25, 0.60), 0.35),
    "master_chef_can": ObjectSpec("cylinder", (0.051, 0.139), 0.414, (0.10, 0.35, 0.75), 0.35),
    "bowl": ObjectSpec("cylinder", (0.080, 0.055), 0.147, (0.85, 0.20, 0.05), 0.45),
    "mug": ObjectSpec("mug", (0.040, 0.080), 0.118, (0.65, 0.10, 0.20), 0.45),
    "sponge": ObjectSpec("box", (0.072, 0.114, 0.020), 0.062, (0.35, 0.75, 0.25), 0.60),
    "wood_block": ObjectSpec("box", (0.085, 0.200, 0.085), 0.729, (0.75, 0.55, 0.30), 0.45),
    "foam_brick": ObjectSpec("box", (0.050, 0.075, 0.050), 0.059, (0.90, 0.30, 0.30), 0.60),
    "apple": ObjectSpec("sphere", (0.0375,), 0.068, (0.55, 0.85, 0.15), 0.50),
    # unseen (test) objects
    "bleach_cleanser": ObjectSpec("box", (0.098, 0.250, 0.065), 1.131, (0.95, 0.95, 0.85), 0.40),
    "chips_can": ObjectSpec("cylinder", (0.0375, 0.250), 0.205, (0.20, 0.55, 0.20), 0.35),
    "cereal_box": ObjectSpec("box", (0.190, 0.270, 0.070), 0.350, (0.95, 0.55, 0.10), 0.40),
    "tea_box": ObjectSpec("box", (0.070, 0.150, 0.060), 0.120, (0.30, 0.45, 0.20), 0.40),
    "coffee_tin": ObjectSpec("cylinder", (0.055, 0.110), 0.450, (0.30, 0.18, 0.12), 0.35),
    "plant_pot": ObjectSpec("cylinder", (0.060, 0.090), 0.300, (0.70, 0.40, 0.25), 0.50),
    "banana": ObjectSpec("capsule", (0.018, 0.150), 0.066, (0.98, 0.90, 0.45), 0.50),
    "orange": ObjectSpec("sphere", (0.036,), 0.047, (1.00, 0.50, 0.00), 0.50),
}
SEEN_OBJECTS: tuple[str, ...] = tuple(list(HOUSEHOLD_CATALOG)[:15])
UNSEEN_OBJECTS: tuple[str, ...] = tuple(list(HOUSEHOLD_CATALOG)[15:])
CLUSTER_SIZE = (3, 6)  # objects per household scene, inclusive
