"""The hidden friction patch's vocabulary: names, grid cells, mirror, seen / unseen split.

Shared by the env (``envs.scenarios.visually_identical`` places the patch), the dataset
reader (``worldmodel.data.dataset.patch_cell``: the patch-cell target) and the controller's
mirror bracket, so it sits in the bottom package: none of them needs the other to know it.
"""

from __future__ import annotations

# The base of the box is carried by a 3 x 3 grid of small support spheres; each friction patch
# is one cell of that grid. f/b = +x/-x, l/r = +y/-y of the object frame.
FRICTION_PATCHES: tuple[str, ...] = (
    "center",
    "corner_fl",
    "corner_fr",
    "corner_bl",
    "corner_br",
    "edge_f",
    "edge_b",
    "edge_l",
    "edge_r",
    "none",
)
# Grid cell (ix, iy) of each patch, ix/iy in {-1, 0, 1} along object x / y.
PATCH_CELLS: dict[str, tuple[int, int] | None] = {
    "center": (0, 0),
    "corner_fl": (1, 1),
    "corner_fr": (1, -1),
    "corner_bl": (-1, 1),
    "corner_br": (-1, -1),
    "edge_f": (1, 0),
    "edge_b": (-1, 0),
    "edge_l": (0, 1),
    "edge_r": (0, -1),
    "none": None,
}


def mirror_patch(patch: str) -> str:
    """The patch mirrored left/right (object y -> -y): corner_fl <-> corner_fr,
    corner_bl <-> corner_br, edge_l <-> edge_r; centre, front/back edges and none map to
    themselves. A push planned under the mirror turns the box the other way."""
    if patch not in PATCH_CELLS:
        raise ValueError(f"unknown friction patch {patch!r}; allowed: {tuple(PATCH_CELLS)}")
    cell = PATCH_CELLS[patch]
    if cell is None:
        return patch
    mirrored = (cell[0], -cell[1])
    return next(name for name, c in PATCH_CELLS.items() if c == mirrored)


# The paper trains on some friction locations and tests mostly on unseen ones (550 of 600 test
# pushes); which ones were seen is not published. Following the project's dataset spec, the
# centre, the four edges and no patch are seen in training; the four corners are held out, so
# the benchmark's default (unseen corner patches) asks the model to generalise.
SEEN_PATCHES: tuple[str, ...] = ("center", "edge_f", "edge_b", "edge_l", "edge_r", "none")
UNSEEN_PATCHES: tuple[str, ...] = ("corner_fl", "corner_fr", "corner_bl", "corner_br")
