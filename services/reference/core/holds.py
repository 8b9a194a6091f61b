"""Why the reference holds: the hold reasons of one control cycle as one pure function of the cycle's
facts (:func:`hold_reasons`), and why an arm request is refused (:func:`arm_refusal`).

Every reason latches hold until an explicit re-arm. In priority order (the first one is what the
operator sees; an e-stop always shows):

========================  ===========================================================  ==============
code                      when                                                         needs armed
========================  ===========================================================  ==============
``estop``                 an operator e-stop is latched                                no
stream codes              a stream event (docs/safety.md): ``sensor_io_restart``,      no
                          ``estimator_restart``, ``mirror_restart``, ``second_writer``,
                          ``sensors_sequence``, ``torque_sequence``, ``mirror_sequence``
``wrench``                a sensor's wrench above ``safety.max_wrench_*``              no
``sensor_flags``          a sensor sample is saturated, stale or faulted (any flag)    no
``stale_torque``          no torque estimate for ``watchdog.stale_cycles`` cycles      no
``mode_change``           ``reference.mode`` changed while armed                       yes
``tracking``              ``max |q_ref - q|`` above ``safety.max_tracking_error``      yes
``stale_mirror`` ...      the mirror follower's own hold (:class:`services.mirror.core.MirrorFollower`)  yes
========================  ===========================================================  ==============

A reason that needs an armed generator counts only when no reason before it holds.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from exo_ul8 import SENSORS
from exo_ul8.messages import flag_names


@dataclass(slots=True)
class CycleFacts:
    """What a cycle's hold decision looks at (defaults: nothing wrong). Built and read once per cycle and
    never changed (not ``frozen``: its per-field ``object.__setattr__`` tripled the construction cost,
    ~2 µs of every control cycle)."""

    armed: bool = False  #: the generator is armed at this point of the cycle
    estop: bool = False  #: an e-stop is latched
    estop_detail: str = ""
    stream_holds: tuple[tuple[str, str], ...] = ()  #: (code, detail) of stream events since the last cycle
    wrench: str = ""  #: why a sensor's wrench is above the bound ("" if none)
    sensor_flags: Mapping[str, int] = field(default_factory=dict)  #: flag bits per sensor
    stale_torque_cycles: int | None = None  #: cycles without a torque estimate; None: this cycle has one
    mode_changed_to: str | None = None  #: the new ``reference.mode`` if it changed since the last cycle
    tracking_error_rad: float | None = None  #: max |q_ref - q| (rad), None when not checked
    max_tracking_error_rad: float = float("inf")  #: ``safety.max_tracking_error`` (rad)
    follower_hold: tuple[str, str] | None = None  #: (code, detail) of the mirror follower's check


def hold_reasons(f: CycleFacts) -> list[tuple[str, str]]:
    """(code, detail) of every reason to hold, in priority order (empty: none)."""
    out: list[tuple[str, str]] = []
    if f.estop:
        out.append(("estop", f.estop_detail))
    out.extend(f.stream_holds)
    if f.wrench:
        out.append(("wrench", f.wrench))
    bad = [f"{n}: {'+'.join(flag_names(f.sensor_flags[n]))}" for n in SENSORS if f.sensor_flags.get(n, 0)]
    if bad:
        out.append(("sensor_flags", "; ".join(bad)))
    if f.stale_torque_cycles is not None:
        out.append(("stale_torque", f"no torque estimate for {f.stale_torque_cycles} cycles"))
    if out or not f.armed:
        return out
    if f.mode_changed_to is not None:
        return [("mode_change", f"reference.mode changed to {f.mode_changed_to!r}: re-arm")]
    err = f.tracking_error_rad
    if err is not None and err > f.max_tracking_error_rad:
        return [("tracking", f"tracking error {err:.3f} rad above safety.max_tracking_error")]
    if f.follower_hold is not None:
        return [f.follower_hold]
    return []


def arm_refusal(*, torque_missing: bool, sensor_flags: bool, needs_mirror_target: bool,
                mirror_why: str = "", wrench: str = "", stream: str = "") -> str | None:
    """Why an explicit arm request is refused this cycle (None: it arms). ``needs_mirror_target``: a held
    follower in mirror mode without a fresh target (``mirror_why`` says why it is not fresh); ``wrench``
    and ``stream``: the detail of a wrench above the bound / a stream event this cycle."""
    if torque_missing:
        return "no fresh torque estimate"
    if sensor_flags:
        return "sensor flags set"
    if wrench:
        return wrench
    if stream:
        return stream
    if needs_mirror_target:
        return mirror_why
    return None
