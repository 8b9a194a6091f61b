"""The trial runner: walks Algorithm 1 against the sample clock of a running stack, publishing
Cues on ``exo/trial/cue``, switching schemes and subjects through the services' config queryables,
arming and holding the reference service."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import zenoh

from exo_runtime.config_client import query_config
from exo_ul8 import keys
from exo_ul8.errors import ExoError
from exo_ul8.messages import Cue, EStop, JointReference, SensorSample, Status
from exo_ul8.model import ArmModel
from exo_ul8.protocol import target_positions
from services.trial.protocol import ProtocolTiming, Step, scheme_block

log = logging.getLogger(__name__)

REQUIRED = ("sensor_io", "estimator", "reference")
CUE_LEAD_S = 0.2  #: cues are published this long (sample time) before their beat


class TrialError(ExoError):
    """The stack did not answer as the protocol needs (names the service or key)."""


@dataclass
class MoveResult:
    subject: str
    scheme: str
    phase: str
    target: int
    from_target: int
    touched: bool
    min_distance_m: float
    time_to_touch_s: float | None


@dataclass
class TrialResult:
    trial: str
    moves: list[MoveResult] = field(default_factory=list)


class TrialRunner:
    """Runs the protocol on one arm of a running stack, over ``session``."""

    def __init__(self, session: zenoh.Session, arm: str, trial_id: str, timing: ProtocolTiming,
                 progress: Callable[[str, float], None] | None = None, stall_timeout_s: float = 20.0,
                 config_session: zenoh.Session | None = None):
        self.session, self.arm, self.trial_id, self.timing = session, arm, trial_id, timing
        #: config changes (scheme, subject) go through this session: on a lab router the operator's
        self.config_session = config_session or session
        self.model = ArmModel.load(arm)
        self.targets = target_positions(arm)
        self.progress = progress or (lambda text, frac: None)
        self.stall_timeout_s = stall_timeout_s
        self.cond = threading.Condition()
        self.sample: SensorSample | None = None
        self.ref_mode: str | None = None
        self.ref_status: Status | None = None
        self.seq = 0
        self._watch: Callable[[SensorSample], None] | None = None
        self.last_sample_wall = time.monotonic()
        #: set by an e-stop that is not the runner's own: the protocol stops, it never re-arms after it
        self.stopped_by: str | None = None
        self._stop_event = threading.Event()
        self.cue_pub = session.declare_publisher(keys.CUE)
        self.estop_pub = session.declare_publisher(keys.ESTOP)
        self._subs = [
            session.declare_subscriber(keys.sensors(arm), self._on_sensors),
            session.declare_subscriber(keys.reference(arm), self._on_reference),
            session.declare_subscriber(keys.status(arm, "reference"), self._on_status),
            session.declare_subscriber(keys.ESTOP, self._on_estop),
        ]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.cue_pub.undeclare()
        self.estop_pub.undeclare()

    # ---- inputs
    def _on_sensors(self, s: zenoh.Sample) -> None:
        try:
            msg = SensorSample.decode(s.payload.to_bytes())
        except ExoError:
            return
        with self.cond:
            self.sample = msg
            self.last_sample_wall = time.monotonic()
            if self._watch is not None:
                self._watch(msg)
            self.cond.notify_all()

    def _on_reference(self, s: zenoh.Sample) -> None:
        try:
            self.ref_mode = JointReference.decode(s.payload.to_bytes()).mode
        except ExoError:
            return

    def _on_estop(self, s: zenoh.Sample) -> None:
        try:
            e = EStop.decode(s.payload.to_bytes())
        except ExoError:
            return
        if e.engaged and e.source not in ("trial", "mirror-session") and e.arm in (self.arm, "both"):
            self.stopped_by = f"{e.source or '?'}: {e.reason}".strip()
            self._stop_event.set()

    def _check_stopped(self) -> None:
        if self.stopped_by is not None:
            raise TrialError(f"e-stop from {self.stopped_by}: trial stopped (the arm stays held until `exo arm`)")

    def _on_status(self, s: zenoh.Sample) -> None:
        try:
            self.ref_status = Status.decode(s.payload.to_bytes())
        except ExoError:
            return

    # ---- helpers
    def now_ns(self) -> int:
        with self.cond:
            if self.sample is None:
                if not self.cond.wait_for(lambda: self.sample is not None, timeout=self.stall_timeout_s):
                    raise TrialError(f"no sensor samples on {keys.sensors(self.arm)}")
            return self.sample.t_ns

    def tip(self) -> np.ndarray:
        with self.cond:
            return self.model.tip_position(self.sample.q)

    def wait_until(self, t_ns: int, every: Callable[[SensorSample], bool] | None = None) -> bool:
        """Block until the sample clock reaches ``t_ns``. ``every`` sees each sample (in the
        subscriber's thread, none skipped) and ends the wait early by returning True."""
        done = threading.Event()
        early = [False]

        def watch(s: SensorSample) -> None:
            if every is not None and every(s):
                early[0] = True
                done.set()
            elif s.t_ns >= t_ns:
                done.set()

        with self.cond:
            self._watch = watch
            if self.sample is not None and self.sample.t_ns >= t_ns:
                done.set()
        try:
            while not done.wait(0.1):
                self._check_stopped()
                if time.monotonic() - self.last_sample_wall > self.stall_timeout_s:
                    raise TrialError(f"the sample clock on {keys.sensors(self.arm)} stalled "
                                     f"(no sample for {self.stall_timeout_s:.0f} s)")
        finally:
            with self.cond:
                self._watch = None
        self._check_stopped()
        return early[0]

    def cue(self, phase: str, target: int, from_target: int, duration_s: float, t_ns: int, subject: str,
            scheme: str) -> None:
        self.seq += 1
        c = Cue(arm=self.arm, seq=self.seq, t_ns=t_ns, trial=self.trial_id, scheme=scheme, phase=phase,
                target=target, from_target=from_target, duration_s=float(duration_s),
                position=self.targets[target].copy(), subject=subject)
        self.cue_pub.put(c.encode())

    def set_scheme(self, scheme: str) -> None:
        query_config(self.config_session, self.arm, "estimator", {"estimator.scheme": scheme})
        query_config(self.config_session, self.arm, "reference", {"reference.scheme": scheme})

    def set_subject(self, subject: str, seed: int | None = None) -> None:
        """A new person: ``sim.subject`` (a label ``S1#r2`` is repeat 2 of S1) and, if given, ``sim.seed``."""
        change: dict = {"sim.subject": base_subject(subject)}
        if seed is not None:
            change["sim.seed"] = int(seed)
        query_config(self.config_session, self.arm, "sensor_io", change)

    def arm_reference(self, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self._check_stopped()
            self.seq += 1
            self.estop_pub.put(EStop(arm=self.arm, seq=self.seq, t_ns=self.now_ns(), engaged=False,
                                     source="trial", reason="start of block").encode())
            t_end = self.now_ns() + int(0.05e9)
            self.wait_until(t_end, every=lambda s: self.ref_mode == "admittance")
            if self.ref_mode == "admittance":
                return
        st = self.ref_status
        raise TrialError(f"reference service did not arm: {st.code if st else '?'} {st.detail if st else ''}")

    def hold(self, reason: str) -> None:
        self.seq += 1
        self.estop_pub.put(EStop(arm=self.arm, seq=self.seq, t_ns=self.now_ns(), engaged=True, source="trial",
                                 reason=reason).encode())

    # ---- protocol
    def run_block(self, subject: str, scheme: str, n_targets: int, result: TrialResult, frac0: float,
                  frac1: float, seed: int | None = None) -> None:
        steps = scheme_block(n_targets, self.timing)
        self.hold("take off / put on the exoskeleton")
        self.set_subject(subject, seed)
        self.set_scheme(scheme)
        if self.timing.calibrate_s > 0:  # sensor calibration: held, loop open (ProtocolTiming.calibrate_s)
            self.progress(f"{subject} scheme {scheme}: sensor calibration in hold", frac0)
            t0 = self.now_ns()
            self.cue("rest", 0, 0, self.timing.calibrate_s, t0, subject, scheme)
            self.wait_until(t0 + int(self.timing.calibrate_s * 1e9))
        self.arm_reference()
        for k, step in enumerate(steps):
            self.progress(f"{subject} scheme {scheme}: {step.phase} #{step.from_target}->#{step.target}",
                          frac0 + (frac1 - frac0) * k / len(steps))
            self._step(step, subject, scheme, result)
        self.hold("end of block")

    def _step(self, step: Step, subject: str, scheme: str, result: TrialResult) -> None:
        t0 = self.now_ns()
        beat = t0 + int(CUE_LEAD_S * 1e9)
        self.cue(step.phase, step.target, step.from_target, step.duration_s, beat, subject, scheme)
        end = beat + int(step.duration_s * 1e9)
        if step.phase not in ("reach", "return"):
            self.wait_until(end)
            return
        target = self.targets[step.target]
        best = [np.inf, None]

        def touched(s: SensorSample) -> bool:
            d = float(np.linalg.norm(self.model.tip_position(s.q) - target))
            if d < best[0]:
                best[0] = d
            if d <= self.timing.touch_radius_m and best[1] is None:
                best[1] = (s.t_ns - beat) / 1e9
            return False

        self.wait_until(end, every=touched)
        if best[1] is None:  # "if not touched then keep moving"
            self.wait_until(end + int(self.timing.touch_timeout_s * 1e9),
                            every=lambda s: touched(s) or best[1] is not None)
        self.wait_until(self.now_ns() + int(self.timing.settle_s * 1e9), every=touched)
        result.moves.append(MoveResult(subject, scheme, step.phase, step.target, step.from_target,
                                       best[1] is not None, best[0], best[1]))

    def run(self, subjects: list[str], schemes: list[str], n_targets: int, *, seed: int | None = None,
            repeats: int = 1) -> TrialResult:
        """Every subject x scheme block; with ``repeats`` K > 1 every subject is run K times (labels
        ``S1#r1`` .. ``S1#rK`` in the cues), repeat k with ``sim.seed = seed + k - 1`` for both schemes
        (a paired comparison). ``seed`` None keeps the services' configured seed (repeats 1 only)."""
        result = TrialResult(self.trial_id)
        if repeats < 1:
            raise TrialError(f"--repeats must be >= 1, got {repeats}")
        if repeats > 1 and seed is None:
            seed = 1
        blocks = []
        for s in subjects:
            for r in range(repeats):
                label = repeat_label(s, r + 1) if repeats > 1 else s
                for sc in schemes:
                    blocks.append((label, sc, None if seed is None else seed + r))
        for i, (subject, scheme, sd) in enumerate(blocks):
            self.run_block(subject, scheme, n_targets, result, i / len(blocks), (i + 1) / len(blocks), sd)
        self.cue("done", 0, 0, 0.0, self.now_ns(), blocks[-1][0], schemes[-1])
        self.progress("done", 1.0)
        return result


def repeat_label(subject: str, repeat: int) -> str:
    """Cue subject label of repeat ``repeat`` (1-based) of ``subject``: ``S1#r2``."""
    return f"{subject}#r{repeat}"


def base_subject(label: str) -> str:
    """``S1#r2`` -> ``S1``."""
    return label.split("#", 1)[0]
