"""Scenario ``household``: a cluster of 3-6 catalog objects, the first one the target."""

from __future__ import annotations

import numpy as np

from envs import catalog as cat
from envs import scene
from envs.scenarios.base import Footprint, Scenario

MAX_OBJECTS = cat.CLUSTER_SIZE[1]
CLUSTER_REGION = ((-0.16, 0.24), (-0.28, 0.28))  # sampled positions of the other objects
CLUSTER_RADIUS = 0.32  # m, the others lie this close to the target at most
FINGER_CLEARANCE = 0.02  # m, footprint radius of the fingertip for sampling free spots


class Household(Scenario):
    """A cluster from ``envs.HOUSEHOLD_CATALOG`` drawn from ``object_set`` ("seen": 15 training
    objects, "unseen": 8 held-out ones). Reset option ``objects``: the list of catalog ids (the
    first is the target and must carry the markers, ``ObjectSpec.target_ok``)."""

    name = "household"
    reset_options = ("objects",)

    def __init__(self, object_set: str = "seen"):
        super().__init__(object_set)
        pool = cat.SEEN_OBJECTS if object_set == "seen" else cat.UNSEEN_OBJECTS
        self.object_pool = pool
        self.target_pool = tuple(o for o in pool if cat.HOUSEHOLD_CATALOG[o].target_ok)

    @property
    def object_ids(self) -> tuple[str, ...]:
        return tuple(cat.HOUSEHOLD_CATALOG)

    def initial_objects(self) -> list[str]:
        return [self.target_pool[0]]

    def objects_xml(self, active: list[str]) -> str:
        # Only the cluster's objects: an unused free body still costs physics time.
        return "\n".join(
            scene.household_object_xml(oid, cat.HOUSEHOLD_CATALOG[oid], i == 0)
            for i, oid in enumerate(active)
        )

    # ------------------------------------------------------------------ options
    def parse_options(self, options: dict) -> dict:
        objs = options.get("objects")
        if objs is None:
            return {}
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
        self._check_target(objs[0], "the first object is the target and must carry the markers")
        return {"objects": list(objs)}

    @staticmethod
    def _check_target(oid: str, why: str) -> None:
        if not cat.HOUSEHOLD_CATALOG[oid].target_ok:
            targets = tuple(o for o, s in cat.HOUSEHOLD_CATALOG.items() if s.target_ok)
            raise ValueError(f"{why}; {oid!r} cannot. Allowed targets: {targets}")

    def check_active(self, active: list[str]) -> None:
        self._check_target(active[0], f"state has target {active[0]!r}, which must carry markers")

    # ------------------------------------------------------------------ episodes
    def begin_episode(self, rng: np.random.Generator, opts: dict) -> list[str]:
        if opts.get("objects") is not None:
            return list(opts["objects"])
        n = int(rng.integers(cat.CLUSTER_SIZE[0], cat.CLUSTER_SIZE[1] + 1))
        target = str(self.target_pool[rng.integers(len(self.target_pool))])
        others = [o for o in self.object_pool if o != target]
        picks = rng.choice(len(others), size=n - 1, replace=False)
        return [target] + [others[i] for i in picks]

    def place_others(self, rng, active, target_pose, ee, opts):
        """The others go around the target, clear of the fingertip. Sampled clusters skip an
        object that finds no free spot and try the next candidate; named ones refuse."""
        target = active[0]
        placed = [(target_pose[:2], self.radius(target))]
        named = opts.get("objects") is not None
        if named:
            candidates = active[1:]
        else:
            rest = [o for o in self.object_pool if o != target and o not in active]
            order = rng.permutation(len(rest))
            candidates = active[1:] + [rest[i] for i in order]
        n_want = len(active) - 1
        kept, poses = [target], {}
        for oid in candidates:
            if len(kept) - 1 >= n_want:
                break
            xy = self._free_spot(rng, oid, target_pose[:2], ee, placed)
            if xy is None:
                if named:
                    raise ValueError(
                        f"could not place object {oid!r} next to the target without overlap; "
                        "name fewer or smaller objects"
                    )
                continue
            placed.append((xy, self.radius(oid)))
            poses[oid] = np.array([xy[0], xy[1], rng.uniform(-np.pi, np.pi)])
            kept.append(oid)
        return kept, poses

    def _free_spot(self, rng, oid: str, centre, ee, placed) -> np.ndarray | None:
        """A random position for ``oid`` near ``centre`` clear of the fingertip and ``placed``."""
        r = self.radius(oid)
        (x0, x1), (y0, y1) = CLUSTER_REGION
        for _ in range(300):
            xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            if np.linalg.norm(xy - centre) > CLUSTER_RADIUS:
                continue
            if np.linalg.norm(xy - ee) < r + FINGER_CLEARANCE + 0.005:
                continue
            if all(np.linalg.norm(xy - p) >= r + rp + 0.005 for p, rp in placed):
                return xy
        return None

    # ------------------------------------------------------------------ geometry
    def footprint(self, oid: str) -> Footprint:
        spec = cat.HOUSEHOLD_CATALOG[oid]
        if spec.shape == "box":
            return Footprint(spec.radius, (spec.size[0] / 2, spec.size[1] / 2))
        return Footprint(spec.radius)

    def rest_height(self, oid: str) -> float:
        return cat.HOUSEHOLD_CATALOG[oid].height / 2
