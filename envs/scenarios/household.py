"""Scenario ``household``: a cluster of 3-6 catalog objects, the first one the target.

One model for every cluster: it is compiled once with ``MAX_OBJECTS`` object *slots* (a free
body with two geoms each: the shape and a mug's handle; slot 0 carries the markers). At reset
each used slot takes the sampled object's geom types, sizes, offsets, colours and friction and
its body mass, inertia and frames, copied from a small template model of that object compiled
once per process (so the numbers are exactly what the MJCF compiler makes of the object). The
unused slots are parked: out of collision (contype = conaffinity = 0), hidden (geom group 3)
and weightless (gravcomp 1) at a fixed spot away from the table. ``mj_setConst`` then
recomputes the constants that depend on the masses (inverse weights used by the solver).
``slot_xml`` writes the same configuration into MJCF, which the tests compile to check every
model field against the runtime configuration.
"""

from __future__ import annotations

import mujoco
import numpy as np

from envs import catalog as cat
from envs import scene
from envs.scenarios.base import Footprint, ObjectHandle, Scenario

MAX_OBJECTS = cat.CLUSTER_SIZE[1]
CLUSTER_REGION = ((-0.16, 0.24), (-0.28, 0.28))  # sampled positions of the other objects
CLUSTER_RADIUS = 0.32  # m, the others lie this close to the target at most
SLOT_GEOMS = 2  # geoms per slot: the shape, and the mug's handle (a hidden stub otherwise)
PARK = (1.5, 1.5, 0.3)  # m, parked slot i sits at PARK + (0.3 i, 0, 0), far off the table
# Stand-ins for a parked slot and for an unused second geom: massless where possible, never in
# collision (contype = conaffinity = 0) and hidden (group 3 is not rendered).
_HIDDEN = 'contype="0" conaffinity="0" group="3" rgba="0.5 0.5 0.5 1"'
# (off-centre, so the compiled slot is never a "simple" body: the mass matrix's sparsity
# pattern is fixed at compile time and must suit every object)
_PARKED_GEOM = f'type="sphere" size="0.02" pos="0.005 0 0" mass="0.1" {_HIDDEN}'
_STUB_GEOM = f'type="sphere" size="0.001" mass="0" {_HIDDEN}'

# Model fields copied from an object's template into a slot, per body and per geom.
_BODY_FIELDS = (
    "body_mass",
    "body_inertia",
    "body_ipos",
    "body_iquat",
    "body_sameframe",
    "body_gravcomp",
    "body_contype",
    "body_conaffinity",
    "body_margin",
    "body_subtreemass",
)
_GEOM_FIELDS = (
    "geom_type",
    "geom_size",
    "geom_pos",
    "geom_quat",
    "geom_sameframe",
    "geom_rbound",
    "geom_aabb",
    "geom_rgba",
    "geom_friction",
    "geom_contype",
    "geom_conaffinity",
    "geom_group",
)


def slot_xml(i: int, oid: str | None) -> str:
    """MJCF of slot ``i`` holding catalog object ``oid`` (None: parked). Slot 0 carries the
    markers (on top of its object; parked: at the stand-in's top)."""
    if oid is None:
        geoms, half_h, grav = [_PARKED_GEOM], 0.02, 1
    else:
        spec = cat.HOUSEHOLD_CATALOG[oid]
        geoms, half_h, grav = scene.household_geoms(oid, spec), spec.height / 2, 0
    geoms = geoms + [_STUB_GEOM] * (SLOT_GEOMS - len(geoms))
    body = [
        f'<body name="obj_slot{i}" pos="{PARK[0] + 0.3 * i:.6g} {PARK[1]} {PARK[2]}" '
        f'gravcomp="{grav}">'
    ]
    body.append(f'<freejoint name="obj_slot{i}_joint"/>')
    for j, g in enumerate(geoms):
        body.append(f'<geom name="obj_slot{i}_geom{j}" {g}/>')
    if i == 0:
        body.append(scene.marker_xml("obj_slot0", half_h, True))
    body.append("</body>")
    return "\n".join(body)


# The compiler derives these (visual scales, camera clip planes) from the masses and sizes;
# the pooled model fixes them (typical values of a cluster) so that they do not depend on
# which objects the slots hold. (meaninertia does not affect the simulation in MuJoCo >= 4.)
STATISTIC = 'meanmass="1.15" meansize="0.1" extent="3.9" center="0.1 0 0.1"'

_TEMPLATES: dict[str | None, dict[str, np.ndarray]] = {}


def _template(oid: str | None) -> dict[str, np.ndarray]:
    """Body and geom fields of ``oid`` in a slot, from a one-body model compiled once."""
    t = _TEMPLATES.get(oid)
    if t is None:
        xml = (
            '<mujoco><compiler angle="radian" autolimits="true"/><worldbody>'
            f"{slot_xml(1, oid)}</worldbody></mujoco>"
        )
        m = mujoco.MjModel.from_xml_string(xml)
        t = {f: np.array(getattr(m, f)[1]) for f in _BODY_FIELDS}
        t.update({f: np.array(getattr(m, f)[:SLOT_GEOMS]) for f in _GEOM_FIELDS})
        _TEMPLATES[oid] = t
    return t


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
        """The slots holding ``active`` (target in slot 0), the others parked."""
        return "\n".join(
            slot_xml(i, active[i] if i < len(active) else None) for i in range(MAX_OBJECTS)
        )

    def model_for(self, active: list[str]) -> mujoco.MjModel:
        """The one pooled model (compiled on first use), its slots set to ``active``."""
        if self._model is None:
            xml = scene.build_xml(
                self.objects_xml([]), self.render_size, self.name, statistic=STATISTIC
            )
            self._model = mujoco.MjModel.from_xml_string(xml)
            self._const_data = mujoco.MjData(self._model)
            m = self._model
            self._slot_body = [m.body(f"obj_slot{i}").id for i in range(MAX_OBJECTS)]
            self._slot_geom = [int(m.body_geomadr[b]) for b in self._slot_body]
            self._markers = [m.geom(f"obj_slot0_marker_{k}").id for k in ("a", "b")]
            self._built = ()
        if tuple(active) != self._built:
            self._fill_slots(list(active))
            self._built = tuple(active)
        return self._model

    def _fill_slots(self, active: list[str]) -> None:
        m = self._model
        for i in range(MAX_OBJECTS):
            t = _template(active[i] if i < len(active) else None)
            b, g = self._slot_body[i], self._slot_geom[i]
            for f in _BODY_FIELDS:
                getattr(m, f)[b] = t[f]
            for f in _GEOM_FIELDS:
                getattr(m, f)[g : g + SLOT_GEOMS] = t[f]
        # the markers sit on the target's top (as scene.marker_xml places them)
        top = cat.HOUSEHOLD_CATALOG[active[0]].height / 2 if active else 0.02
        m.geom_pos[self._markers, 2] = float(f"{top + cat.MARKER_THICKNESS / 2:.6g}")
        mujoco.mj_setConst(m, self._const_data)

    def handles(self, model: mujoco.MjModel, active: list[str]) -> dict[str, ObjectHandle]:
        out = {}
        for i, oid in enumerate(active):
            jnt = model.joint(f"obj_slot{i}_joint")
            out[oid] = ObjectHandle(self._slot_body[i], int(jnt.qposadr[0]), int(jnt.dofadr[0]))
        return out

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
            if np.linalg.norm(xy - ee) < r + scene.FINGER_CLEARANCE + 0.005:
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
