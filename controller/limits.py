"""The env's control and sensing constants, read from the env object.

The controller never imports ``envs``: it reads ``env.unwrapped.limits`` by attribute (an
``core.limits.EnvLimits`` for the simulated env; a real robot's driver can provide any object
with the same fields). Every constant the controller needs about the env (control period,
fingertip speed, workspace, taxel thresholds) comes from there, so a controller built by hand
cannot disagree with the env it drives.
"""

from __future__ import annotations

from typing import Any

__all__ = ["LIMIT_FIELDS", "check_limits", "env_limits"]

# The fields the controller reads (core.limits.EnvLimits has them all).
LIMIT_FIELDS = (
    "dt",
    "max_speed",
    "ee_workspace",
    "contact_threshold",
    "slip_threshold",
    "taxel_contact_threshold",
    "taxel_mu_limit",
    "taxel_min_normal",
    "taxel_max_normal",
)


def check_limits(limits: Any) -> Any:
    """Return ``limits`` if it has every field of ``LIMIT_FIELDS``; else raise ValueError."""
    missing = [f for f in LIMIT_FIELDS if not hasattr(limits, f)]
    if missing:
        raise ValueError(
            f"env limits {type(limits).__name__} lack {', '.join(missing)} "
            f"(need a core.limits.EnvLimits-like object with {', '.join(LIMIT_FIELDS)})"
        )
    return limits


def env_limits(env: Any) -> Any:
    """``env.unwrapped.limits`` (an ``EnvLimits``), checked; ValueError naming the env if absent."""
    inner = getattr(env, "unwrapped", env)
    limits = getattr(inner, "limits", None)
    if limits is None:
        raise ValueError(
            f"env {type(inner).__name__} has no .unwrapped.limits: the controller reads the "
            "env's dt, max_speed, workspace and taxel limits from it (core.limits.EnvLimits)"
        )
    return check_limits(limits)
