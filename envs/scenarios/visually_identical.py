"""Scenario ``visually_identical``: the paper's box with an invisible friction patch.

The box (16.1 x 10.1 x 4.9 cm, 1.1 kg) rests on a hidden 3 x 3 grid of support spheres on a
low-friction table; one cell can be "sandpaper" (``friction_patch``). Images are pixel-identical
whatever the patch: only the push reveals it.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import numpy as np

from core import patches
from envs import catalog as cat
from envs import scene
from envs.scenarios.base import Footprint, Scenario


class VisuallyIdentical(Scenario):
    """One box; the episode's hidden setting is the friction patch (kept in the sim state).

    ``friction_patch`` (constructor): the patch used when reset does not name one; ``None``
    samples from ``SEEN_PATCHES`` or ``UNSEEN_PATCHES`` by ``object_set``. Reset option
    ``friction_patch`` names the patch of one episode.
    """

    name = "visually_identical"
    reset_options = ("friction_patch",)
    constructor_options = ("friction_patch",)
    belief_options = ("friction_patch",)

    def __init__(self, object_set: str = "seen", friction_patch: str | None = None):
        super().__init__(object_set)
        if friction_patch is not None and friction_patch not in patches.FRICTION_PATCHES:
            raise ValueError(
                f"friction_patch must be None or one of {patches.FRICTION_PATCHES}, "
                f"got {friction_patch!r}"
            )
        self.default_patch = friction_patch
        self.patch_pool = patches.SEEN_PATCHES if object_set == "seen" else patches.UNSEEN_PATCHES
        self.patch = "none"
        self._supports: dict[tuple[int, int], int] = {}

    @property
    def object_ids(self) -> tuple[str, ...]:
        return ("box",)

    def objects_xml(self, active: list[str]) -> str:
        return scene.box_object_xml()

    def model_for(self, active: list[str]):
        model = super().model_for(active)
        if not self._supports:
            self._supports = {
                (ix, iy): model.geom(f"support_{ix + 1}{iy + 1}").id
                for ix in (-1, 0, 1)
                for iy in (-1, 0, 1)
            }
        return model

    def configure(self, model) -> None:
        # MuJoCo combines friction by element-wise maximum: each support sets its own.
        cell = patches.PATCH_CELLS[self.patch]
        for key, g in self._supports.items():
            model.geom_friction[g, 0] = cat.PATCH_FRICTION if key == cell else cat.BASE_FRICTION

    @contextlib.contextmanager
    def planning_belief(self, model, belief: dict) -> Iterator[None]:
        """``{"friction_patch": P}``: the supports' friction as if the patch were P (only
        ``geom_friction`` of the nine supports changes; restored on exit)."""
        with super().planning_belief(model, belief):
            patch = belief.get("friction_patch", self.patch)
            if patch not in patches.FRICTION_PATCHES:
                raise ValueError(
                    f"unknown friction_patch {patch!r} in the planning belief; "
                    f"allowed: {patches.FRICTION_PATCHES}"
                )
            ids = list(self._supports.values())
            saved = model.geom_friction[ids].copy()
            truth = self.patch
            try:
                self.patch = patch
                self.configure(model)
                self.patch = truth
                yield
            finally:
                self.patch = truth
                model.geom_friction[ids] = saved

    def parse_options(self, options: dict) -> dict:
        patch = options.get("friction_patch")
        if patch is None:
            return {}
        if not isinstance(patch, str) or patch not in patches.FRICTION_PATCHES:
            raise ValueError(
                f"unknown friction_patch {patch!r}; allowed: {patches.FRICTION_PATCHES}"
            )
        return {"friction_patch": patch}

    def begin_episode(self, rng: np.random.Generator, opts: dict) -> list[str]:
        patch = opts.get("friction_patch") or self.default_patch
        if patch is None:
            patch = str(self.patch_pool[rng.integers(len(self.patch_pool))])
        self.patch = patch
        return ["box"]

    def footprint(self, oid: str) -> Footprint:
        hx, hy = cat.BOX_SIZE[0] / 2, cat.BOX_SIZE[1] / 2
        return Footprint(0.5 * math.hypot(cat.BOX_SIZE[0], cat.BOX_SIZE[1]), (hx, hy))

    def rest_height(self, oid: str) -> float:
        return cat.BOX_SIZE[2] / 2

    def state_code(self) -> float:
        return float(patches.FRICTION_PATCHES.index(self.patch))

    def restore_state_code(self, code: float) -> None:
        p = int(code)
        if not 0 <= p < len(patches.FRICTION_PATCHES):
            raise ValueError(f"state has an invalid friction patch index {p}")
        self.patch = patches.FRICTION_PATCHES[p]

    def info(self) -> dict:
        return {"friction_patch": self.patch}
