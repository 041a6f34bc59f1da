"""Scenario registry of ``TactilePush-v0``: ``TactilePushEnv(scenario=name)`` looks names up here.

A new scenario is one module with a :class:`Scenario` subclass plus one
``register_scenario(name, cls)`` call (see docs/envs.md, "Adding a scenario"). Vector envs start
their workers with "spawn": register in a module the worker imports (e.g. the one that defines
the scenario, imported by the env factory), not in ``__main__`` only.
"""

from __future__ import annotations

from types import MappingProxyType

from envs.scenarios.base import OBJECT_SETS, Footprint, ObjectHandle, Scenario
from envs.scenarios.household import Household
from envs.scenarios.visually_identical import VisuallyIdentical

_REGISTRY: dict[str, type[Scenario]] = {}
SCENARIOS: MappingProxyType[str, type[Scenario]] = MappingProxyType(_REGISTRY)
"""Read-only view name -> scenario class (in registration order)."""


def register_scenario(name: str, cls: type[Scenario]) -> type[Scenario]:
    """Make ``TactilePushEnv(scenario=name)`` build a ``cls``. Returns ``cls``.

    Registering the same class again is a no-op; another class under a taken name is refused.
    """
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"scenario name must be an identifier string, got {name!r}")
    if not (isinstance(cls, type) and issubclass(cls, Scenario)):
        raise ValueError(f"scenario {name!r}: cls must be a Scenario subclass, got {cls!r}")
    old = _REGISTRY.get(name)
    if old is not None and old is not cls:
        raise ValueError(
            f"scenario {name!r} is already registered as {old.__module__}.{old.__qualname__}"
        )
    own = cls.__dict__.get("name")  # a subclass of a registered scenario inherits its name
    if own and own != name:
        raise ValueError(f"scenario {name!r}: {cls.__qualname__}.name is {own!r}")
    cls.name = name  # messages and state checks print it
    _REGISTRY[name] = cls
    return cls


def unregister_scenario(name: str) -> None:
    """Remove a registered scenario (tests register toy ones)."""
    if name not in _REGISTRY:
        raise ValueError(f"no scenario {name!r}; registered: {tuple(_REGISTRY)}")
    del _REGISTRY[name]


register_scenario("visually_identical", VisuallyIdentical)
register_scenario("household", Household)

__all__ = [
    "OBJECT_SETS",
    "SCENARIOS",
    "Footprint",
    "Household",
    "ObjectHandle",
    "Scenario",
    "VisuallyIdentical",
    "register_scenario",
    "unregister_scenario",
]
