"""The guard at the hardware boundary: sensor_io checks every reference on its own (docs/safety.md).

Pure (numpy, no I/O). Independently of the reference service, a :class:`JointReference` reaches the
drives (or the simulator) only if

- it comes from the expected producer run, in sequence (:class:`exo_ul8.runs.StreamTracker` on the
  reference stream: a restarted or second reference service, a seq going backwards or jumping, is
  refused and latches hold);
- it answers this cycle's sample (seq and t_ns equal);
- every joint is inside the position limits: ``limits.q_min/q_max`` of the deployment file, which the
  config only accepts inside the model's joint ranges (``exo_ul8.config.Q_MIN_DEG/Q_MAX_DEG``), for
  q_ref and for the position q_ref + Δt dq_ref the command reaches at the end of the cycle;
- |dq_ref| <= ``limits.dq_max`` and |dq_ref - dq_prev| <= ``limits.ddq_max`` Δt (both at most the
  drives' maxima ``exo_ul8.config.DRIVE_DQ_MAX/DRIVE_DDQ_MAX``);
- it is continuous with the last command: after a moving command at seq p, q_ref is where that command
  arrives, q_prev + Δt dq_prev, within rounding (plus at most dq_max Δt per missed cycle: a cycle
  whose reference is late repeats the last command, up to ``watchdog.stale_cycles``); starting
  from rest (after a hold, a refusal or at start), q_ref is within ``safety.max_tracking_error`` of the
  measured pose and dq_ref within one cycle's acceleration of 0;
- the guard is armed: it starts disarmed and every refusal, a stale reference stream (no reference for
  ``watchdog.stale_cycles`` cycles), an e-stop or a sensor's wrench above ``safety.max_wrench_force`` /
  ``safety.max_wrench_torque`` disarms it (latched); only an explicit re-arm (``EStop(engaged=False)``)
  arms it again. Disarmed, every moving reference is refused (the drives hold) without a new latch.

Hold references (mode ``"hold"``) are always taken as a hold: the drives stop at the last command.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from exo_ul8 import N_JOINTS
from exo_ul8.config import ArmConfig
from exo_ul8.messages import JointReference, SensorSample
from exo_ul8.runs import SECOND_WRITER_CLEAR, StreamTracker, Verdict

log = logging.getLogger("exo.sensor_io.guard")

#: rounding allowed on position checks (rad): the reference clips q_ref into the limits after adding Δt dq
POS_TOL = 1e-9
#: continuity of consecutive moving commands (rad): float rounding of q_prev + Δt dq_prev only
STEP_TOL = 1e-6
#: relative rounding on the velocity and acceleration bounds
REL_TOL = 1e-9


@dataclass(frozen=True, eq=False)
class GuardLimits:
    """The bounds the guard enforces, read once from the deployment file (never from a live change)."""

    dt: float  #: control period, s
    q_min: np.ndarray  #: rad
    q_max: np.ndarray  #: rad
    dq_max: np.ndarray  #: rad/s
    dv: np.ndarray  #: ddq_max Δt, rad/s per cycle
    max_start_offset: float  #: rad, |q_ref - q_measured| allowed when starting from rest
    max_force: float  #: N, per sensor
    max_torque: float  #: N·m, per sensor
    stale_cycles: int  #: cycles without a reference -> latch

    @classmethod
    def from_config(cls, cfg: ArmConfig) -> GuardLimits:
        dt = cfg.dt
        return cls(dt=dt, q_min=np.array(cfg["limits.q_min"], float), q_max=np.array(cfg["limits.q_max"], float),
                   dq_max=np.array(cfg["limits.dq_max"], float), dv=np.array(cfg["limits.ddq_max"], float) * dt,
                   max_start_offset=float(cfg["safety.max_tracking_error"]),
                   max_force=float(cfg["safety.max_wrench_force"]),
                   max_torque=float(cfg["safety.max_wrench_torque"]), stale_cycles=int(cfg["watchdog.stale_cycles"]))


@dataclass(frozen=True, slots=True)
class GuardDecision:
    """The command of one cycle: ``move`` (False = the drives hold at ``q_cmd`` with zero velocity),
    ``q_cmd`` (7,) rad, ``dq_cmd`` (7,) rad/s, and when a reference was refused or the guard latched,
    ``code`` / ``detail`` saying why."""

    move: bool
    q_cmd: np.ndarray
    dq_cmd: np.ndarray
    code: str = ""
    detail: str = ""


class ReferenceGuard:
    """One arm's guard (see the module docstring). Call :meth:`on_reference` for every decoded reference
    as it arrives (False: refused, not a candidate for any cycle), then once per cycle :meth:`decide`.
    Not thread-safe: the caller serialises (sensor_io holds its condition lock)."""

    def __init__(self, arm: str, limits: GuardLimits):
        self.arm = arm
        self.limits = limits
        self.tracker = StreamTracker(f"exo/{arm}/reference", int(round(limits.dt * 1e9)))
        self.armed = False
        self.code, self.detail = "not_armed", "waiting for an explicit arm"
        self.counters: dict[str, int] = {}
        self._moving = False  # the last command moved (continuity applies)
        self._seq = -1  # seq of the last command
        self._q = np.zeros(N_JOINTS)  # last command (rad)
        self._dq = np.zeros(N_JOINTS)  # last commanded velocity (rad/s)
        self._have_cmd = False
        self._misses = 0
        self._pending: list[tuple[str, str]] = []  # latches raised between cycles (stream events)
        # the bounds of _check_values as Python floats, for _passes (computed as _check_values computes them)
        lim = limits
        self._lo = (lim.q_min - POS_TOL).tolist()
        self._hi = (lim.q_max + POS_TOL).tolist()
        self._dq_hi = (lim.dq_max * (1 + REL_TOL)).tolist()
        self._dv_hi = (1 * lim.dv * (1 + REL_TOL) + 1e-12).tolist()

    # ---- events
    def _count(self, key: str) -> None:
        self.counters[key] = self.counters.get(key, 0) + 1

    def latch(self, code: str, detail: str) -> None:
        """Disarm (latched until :meth:`rearm`); the first reason since the last arm stays visible."""
        if self.armed or self.code in ("", "not_armed"):
            self.code, self.detail = code, detail
        if self.armed:
            log.warning("%s: guard holds: %s: %s", self.arm, code, detail)
        self.armed = False
        self._count(f"guard:{code}")

    def rearm(self) -> None:
        """The explicit re-arm: moving references are taken again (each still checked)."""
        if not self.armed:
            self._count("guard_rearms")
        self.armed = True
        self.code, self.detail = "", ""

    def estop(self, reason: str) -> None:
        self.latch("estop", reason or "e-stop")

    def on_reference(self, ref: JointReference) -> Verdict:
        """Stream check of an arriving reference (run, seq, t_ns). A refused one is counted and latches."""
        v = self.tracker.observe(ref.run, ref.seq, ref.t_ns)
        if v.event:
            self._count(f"reference:{v.event}")
        if v.hold:
            code = "second_writer" if v.event == "second_writer" else (
                "reference_restart" if v.event == "new_run" else "reference_sequence")
            self._pending.append((code, v.detail))
        return v

    def refuse(self, ref: JointReference, code: str, detail: str) -> None:
        """A reference refused before the stream check (e.g. answering no published sample): latches."""
        self._count(f"reference:{code}")
        self._pending.append((code, detail))

    # ---- the cycle
    def decide(self, sample: SensorSample, ref: JointReference | None, estop: bool = False) -> GuardDecision:
        """The command for this cycle's ``sample`` given its reference (None: none arrived in time)."""
        lim = self.limits
        for code, detail in self._pending:
            self.latch(code, detail)
        self._pending.clear()
        if estop and self.armed:
            self.estop("e-stop engaged")
        why = sample.wrench_above(lim.max_force, lim.max_torque)
        if why:
            self.latch("wrench", why)
        if ref is None:
            self._misses += 1
            if self._misses >= lim.stale_cycles:
                self.latch("stale_reference", f"no reference for {self._misses} cycles "
                                              f"(watchdog.stale_cycles = {lim.stale_cycles})")
            elif self._moving and self.armed:
                # a late reference (fewer than stale_cycles misses): the drives keep the last command, and
                # the next reference is checked for continuity with it (one more step per missed cycle)
                self._count("repeated_command")
                return GuardDecision(True, self._q.copy(), self._dq.copy())
            return self._hold(sample)
        missed = self._misses
        self._misses = 0
        if ref.seq != sample.seq or ref.t_ns != sample.t_ns:
            self.latch("reference_mismatch", f"reference seq {ref.seq} t_ns {ref.t_ns} does not answer sample "
                                             f"seq {sample.seq} t_ns {sample.t_ns}")
            return self._hold(sample)
        if self.tracker.second_writer:
            self.latch("second_writer", f"{self.tracker.name}: two producers wrote this stream within the last "
                                        f"{SECOND_WRITER_CLEAR} messages")
            return self._hold(sample)
        if ref.mode == "hold":
            return self._hold(sample, q=ref.q_ref)
        if not self.armed and self.code not in ("", "not_armed") and missed == 0:
            # latched: the reference is refused either way and a new refusal only counts (its sentence would
            # not replace the latch's first reason), so the full checks' sentence is not built (a guard
            # holding under overload would otherwise spend ~50 µs per cycle on it)
            self._count("guard:reference_refused" if not self._passes(sample, ref) else "refused_not_armed")
            return self._hold(sample)
        why = self._check(sample, ref, missed)
        if why:
            self.latch("reference_refused", why)
            return self._hold(sample)
        if not self.armed:
            self._count("refused_not_armed")
            return self._hold(sample)
        self._moving, self._have_cmd, self._seq = True, True, sample.seq
        self._q[:] = ref.q_ref
        self._dq[:] = ref.dq_ref
        return GuardDecision(True, ref.q_ref.copy(), ref.dq_ref.copy())

    def _hold(self, sample: SensorSample, q: np.ndarray | None = None) -> GuardDecision:
        """The drives hold: at the last command if any, else at ``q`` (a hold reference inside the limits)
        or the measured pose, clipped into the limits."""
        lim = self.limits
        if not self._have_cmd:
            base = q if q is not None and np.isfinite(q).all() else sample.q
            self._q[:] = np.minimum(np.maximum(base, lim.q_min), lim.q_max)
            self._have_cmd = True
        self._moving = False
        self._dq[:] = 0.0
        self._seq = sample.seq
        return GuardDecision(False, self._q.copy(), np.zeros(N_JOINTS), self.code, self.detail)

    def _check(self, sample: SensorSample, ref: JointReference, missed: int) -> str:
        """"" or why ``ref`` (moving) must not reach the drives. Huge finite values may overflow to inf
        on the way: every comparison below refuses them (NaN-safe), so the warnings are silenced."""
        if missed == 0 and self._passes(sample, ref):
            return ""
        with np.errstate(over="ignore", invalid="ignore"):
            return self._check_values(sample, ref, missed)

    def _passes(self, sample: SensorSample, ref: JointReference) -> bool:
        """True only if every check of :meth:`_check_values` passes for a reference with no missed cycle
        before it: the same comparisons on the same float64 values, joint by joint on Python floats (a
        few µs instead of a few dozen numpy calls). False (any failure, NaN included) leaves the verdict
        and its sentence to :meth:`_check_values`."""
        dt, lo, hi, dq_hi, dv_hi = self.limits.dt, self._lo, self._hi, self._dq_hi, self._dv_hi
        q, dq = ref.q_ref.tolist(), ref.dq_ref.tolist()
        for j in range(N_JOINTS):
            x, v = q[j], dq[j]
            e = x + dt * v
            if not (lo[j] <= x <= hi[j] and lo[j] <= e <= hi[j] and abs(v) <= dq_hi[j]):
                return False
        if self._moving:
            q_prev, dq_prev = self._q.tolist(), self._dq.tolist()
            for j in range(N_JOINTS):
                if not (abs(dq[j] - dq_prev[j]) <= dv_hi[j] and abs(q[j] - (q_prev[j] + dt * dq_prev[j])) <= STEP_TOL):
                    return False
        else:
            q_meas, start = sample.q.tolist(), self.limits.max_start_offset
            for j in range(N_JOINTS):
                if not (abs(dq[j]) <= dv_hi[j] and abs(q[j] - q_meas[j]) <= start):
                    return False
        return True

    def _check_values(self, sample: SensorSample, ref: JointReference, missed: int) -> str:
        lim = self.limits
        q, dq = ref.q_ref, ref.dq_ref
        q_end = q + lim.dt * dq
        for name, x in (("q_ref", q), ("q_ref + dt dq_ref", q_end)):
            j = _first(x < lim.q_min - POS_TOL)
            if j >= 0:
                return f"j{j + 1} {name} {x[j]:.4f} rad below limits.q_min {lim.q_min[j]:.4f} rad"
            j = _first(x > lim.q_max + POS_TOL)
            if j >= 0:
                return f"j{j + 1} {name} {x[j]:.4f} rad above limits.q_max {lim.q_max[j]:.4f} rad"
        j = _first(np.abs(dq) > lim.dq_max * (1 + REL_TOL))
        if j >= 0:
            return f"j{j + 1} |dq_ref| {abs(dq[j]):.4f} rad/s above limits.dq_max {lim.dq_max[j]:.4f} rad/s"
        n = missed + 1  # cycles since the last command
        if self._moving:
            dv = np.abs(dq - self._dq)
            j = _first(dv > n * lim.dv * (1 + REL_TOL) + 1e-12)
            if j >= 0:
                return (f"j{j + 1} velocity step {dv[j]:.4f} rad/s in {n} cycle(s) above limits.ddq_max Δt "
                        f"{lim.dv[j]:.4f} rad/s per cycle")
            step = np.abs(q - (self._q + lim.dt * self._dq))
            j = _first(step > (n - 1) * lim.dt * lim.dq_max + STEP_TOL)
            if j >= 0:
                return f"j{j + 1} q_ref jumps {step[j]:.4f} rad from where the last command arrives"
        else:
            j = _first(np.abs(dq) > lim.dv * (1 + REL_TOL) + 1e-12)
            if j >= 0:
                return (f"j{j + 1} starts from rest at {dq[j]:.4f} rad/s, above limits.ddq_max Δt "
                        f"{lim.dv[j]:.4f} rad/s")
            off = np.abs(q - sample.q)
            j = _first(~(off <= lim.max_start_offset))
            if j >= 0:
                return (f"j{j + 1} q_ref starts {off[j]:.4f} rad from the measured pose (safety.max_tracking_error "
                        f"{lim.max_start_offset:g} rad)")
        return ""

    @property
    def holding(self) -> bool:
        """The last command was a hold."""
        return not self._moving


def _first(mask: np.ndarray) -> int:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else -1
