"""The environment's physical and control constants, defined once.

Every consumer (the env itself, the planners, the QP safety filter, the costs, the collector,
the benchmarks) reads these numbers from the env object, ``env.unwrapped.limits``, so a
controller built by hand cannot disagree with the env it drives. The controller never imports
``envs``; it reads the attribute by name (duck typing), so a real robot's driver can provide
an object with the same fields.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["DEFAULT_LIMITS", "EnvLimits"]


@dataclass(frozen=True)
class EnvLimits:
    """Control and sensing constants of a pushing env (table frame, SI units).

    | field | unit | meaning |
    |---|---|---|
    | ``dt`` | s | control period (one ``step``) |
    | ``max_speed`` | m/s | fingertip speed at ``|action| = 1`` |
    | ``ee_workspace`` | m | ((x0, x1), (y0, y1)): box the fingertip target is clipped to |
    | ``contact_threshold`` | N | summed mean pad normal force that counts as contact |
    | ``slip_threshold`` | m/s | tangential object-pad speed that counts as slip |
    | ``taxel_contact_threshold`` | N | a single taxel is loaded above this normal force |
    | ``taxel_mu_limit`` | 1 | shear/normal ratio of the taxel readings at which the object
      starts sliding along the pad (calibrated on scripted pushes against the dome taxels) |
    | ``taxel_min_normal`` | N | total normal force that keeps a push in contact |
    | ``taxel_max_normal`` | N | per-taxel normal force cap |
    """

    dt: float = 0.1
    max_speed: float = 0.05
    ee_workspace: tuple[tuple[float, float], tuple[float, float]] = ((-0.17, 0.22), (-0.25, 0.25))
    contact_threshold: float = 0.05
    slip_threshold: float = 0.005
    taxel_contact_threshold: float = 0.05
    taxel_mu_limit: float = 1.5
    taxel_min_normal: float = 0.2
    taxel_max_normal: float = 8.0

    def __post_init__(self) -> None:
        for name in ("dt", "max_speed", "taxel_mu_limit", "taxel_max_normal"):
            v = getattr(self, name)
            if not v > 0:
                raise ValueError(f"{name}={v!r}; must be > 0")
        for name in ("contact_threshold", "slip_threshold", "taxel_contact_threshold"):
            v = getattr(self, name)
            if v < 0:
                raise ValueError(f"{name}={v!r}; must be >= 0")
        (x0, x1), (y0, y1) = self.ee_workspace
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"ee_workspace={self.ee_workspace!r}; need x0 < x1 and y0 < y1")

    @property
    def step_length(self) -> float:
        """m: the fingertip's travel per step at full speed (``dt * max_speed``)."""
        return self.dt * self.max_speed


DEFAULT_LIMITS = EnvLimits()
