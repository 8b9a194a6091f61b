"""Public pure core of the reference service (numpy in and out, no I/O):

- :mod:`.limits`     per-cycle velocity limits (position, velocity, acceleration, braking)
- :mod:`.params`     :class:`ReferenceParams`, validated and precomputed from an ArmConfig
- :mod:`.generator`  :class:`ReferenceGenerator` (schemes A/B, mirror blend, hold) and :class:`TrackingTarget`
- :mod:`.holds`      the hold reasons of a cycle (one pure function) and arm refusals
- :mod:`.arm`        :class:`~.arm.ArmReference`: join by seq, watchdog and hold latch around the generator
  (imported as ``services.reference.core.arm``: it uses the mirror's public core, which uses
  :mod:`.generator`)
"""

from services.reference.core.generator import GAMMA_ABS_MAX, STATES, ReferenceGenerator, TrackingTarget
from services.reference.core.limits import VelocityLimiter, braking_speed, limit_velocity, soft_limit
from services.reference.core.params import OUTPUTS, ReferenceParams

__all__ = [
    "GAMMA_ABS_MAX", "OUTPUTS", "STATES", "ReferenceGenerator", "ReferenceParams", "TrackingTarget",
    "VelocityLimiter", "braking_speed", "limit_velocity", "soft_limit",
]
