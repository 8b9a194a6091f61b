"""One arm of the reference service without I/O: :class:`ArmReference` joins sensor samples and
torque estimates by ``seq``, runs the watchdog and the hold latch around :class:`ReferenceGenerator`,
and drives mirror mode (:class:`services.mirror.core.MirrorFollower`) and bilateral feedback
(:class:`services.mirror.core.BilateralFeedback`). Outputs go to callables, so the service, ``exo
replay`` and the in-process closed loops run exactly this code.

Streams (docs/safety.md): every sensor sample, torque estimate and mirror target passes a
:class:`exo_ul8.runs.StreamTracker` first. A new producer run (a restarted sensor_io, estimator or
mirror), a second producer, a seq going backwards, repeating or jumping, or a t_ns off its seq, is
never adopted silently: the message is refused (or, for a new run, adopted after a reset of the join),
counted (``stream:<event>``, ``run_changes``) and the arm holds at the next cycle it answers, latched
until an explicit arm. A torque can only prove the estimator alive for a sample already seen, so no
single message can delay or disable the stale-torque watchdog.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

import numpy as np

from exo_ul8 import keys
from exo_ul8.config import ArmConfig
from exo_ul8.errors import ConfigError, ExoError
from exo_ul8.messages import EStop, JointReference, MirrorTarget, SensorSample, TorqueEstimate
from exo_ul8.runs import SECOND_WRITER_CLEAR, StreamTracker, Verdict
from services.mirror.core import BilateralFeedback, FollowParams, JointMap, MirrorFollower
from services.reference.core.generator import ReferenceGenerator
from services.reference.core.holds import CycleFacts, arm_refusal, hold_reasons

_PENDING_MAX = 64
_ZERO7 = np.zeros(7)
#: a torque may arrive before its sample (two routes through the router) by at most this many cycles
TORQUE_AHEAD_MAX = 2
#: hold codes of stream events, per stream
_STREAM_CODES = {
    "sensors": {"new_run": "sensor_io_restart", "second_writer": "second_writer"},
    "torque": {"new_run": "estimator_restart", "second_writer": "second_writer"},
    "mirror": {"new_run": "mirror_restart", "second_writer": "second_writer"},
}


def check_mirror_config(arm: str, cfg: ArmConfig) -> None:
    """Refuse a mirror-mode configuration that cannot work (ConfigError naming the key)."""
    if cfg["reference.mode"] == "mirror" and cfg["mirror.leader"] == arm:
        raise ConfigError(f"config key 'reference.mode' (arm {arm}): 'mirror' on the leader arm "
                          f"(mirror.leader = {arm!r}); the follower is the other arm")


def _mirror_signs() -> np.ndarray:
    return np.array(JointMap.from_model().signs)  # pinocchio is loaded only when bilateral feedback is used


class ArmReference:
    """One arm's join-by-seq, watchdog and hold latch around the pure core (no I/O: outputs go to
    ``publish`` and ``set_state``), so ``exo replay`` runs exactly this offline. Not thread-safe by
    itself: the service calls it under a lock."""

    def __init__(self, arm: str, cfg: ArmConfig, publish: Callable[[JointReference], None],
                 set_state: Callable[[str, str, str, str], None], counters: Counter):
        check_mirror_config(arm, cfg)
        self.arm, self.cfg, self.publish = arm, cfg, publish
        self._set_state_out = set_state
        self._shown: tuple[str, str, str] = ("hold", "not_armed", "waiting for an explicit arm")
        self.idle = False  #: no sensor sample for too long while armed (Status says no_input)
        self.core = ReferenceGenerator(cfg)
        self.sensors: dict[int, SensorSample] = {}
        self.torques: dict[int, TorqueEstimate] = {}
        self.last_torque_seq = -1
        self.last_sensor: SensorSample | None = None
        self.last_published = -1
        self.estop = False
        self.estop_detail = ""
        self.arm_requested = False
        self.first_seq: int | None = None
        self.hold_code, self.hold_detail = "not_armed", "waiting for an explicit arm"
        self.mirror: MirrorTarget | None = None
        self.counters = counters
        dt_ns = int(round(cfg.dt * 1e9))
        self.streams = {kind: StreamTracker(key, dt_ns) for kind, key in
                        (("sensors", keys.sensors(arm)), ("torque", keys.torque(arm)), ("mirror", keys.mirror(arm)))}
        self._stream_holds: list[tuple[str, str]] = []  # holds raised by stream events, applied at the next cycle
        self.follower = MirrorFollower(FollowParams.from_config(cfg, arm))
        self.bilateral: BilateralFeedback | None = None
        self._mode_changed = False
        self._deferred: tuple[SensorSample, TorqueEstimate] | None = None
        self._setup_bilateral(cfg)

    @property
    def mirror_mode(self) -> bool:
        return self.cfg["reference.mode"] == "mirror"

    @property
    def bilateral_leader(self) -> bool:
        """This arm leads with bilateral feedback on."""
        c = self.cfg
        return bool(c["mirror.bilateral"]) and c["mirror.leader"] == self.arm and c["reference.mode"] == "admittance"

    def _setup_bilateral(self, cfg: ArmConfig) -> None:
        if not (cfg["mirror.bilateral"] and cfg["mirror.leader"] == self.arm):
            return
        args = (cfg["mirror.bilateral_gain"], cfg["mirror.max_discrepancy"], cfg["watchdog.stale_cycles"])
        if self.bilateral is None:
            self.bilateral = BilateralFeedback(_mirror_signs(), *args)
        else:
            self.bilateral.set_params(*args)

    # ---- streams
    def _stream_event(self, kind: str, v: Verdict) -> None:
        """Count a stream event; a holding one latches hold at the next cycle (and refuses a re-arm there)."""
        if not v.event or v.event == "first":
            return
        self.counters[f"stream:{v.event}"] += 1
        if v.event == "new_run":
            self.counters["run_changes"] += 1
        if v.hold and (kind != "mirror" or self.mirror_mode):
            code = _STREAM_CODES[kind].get(v.event, f"{kind}_sequence")
            self._stream_holds.append((code, v.detail))

    def _reset_join(self) -> None:
        """Forget the join state (a new sensor_io run numbers its samples from 0 again)."""
        self.sensors.clear()
        self.torques.clear()
        self.last_torque_seq = -1
        self.last_published = -1
        self.first_seq = None
        self._deferred = None
        self.streams["torque"].reset_position()

    def set_state(self, arm: str, state: str, code: str = "", detail: str = "") -> None:
        """The arm's Status (kept while idle, shown again with the next sample)."""
        self._shown = (state, code, detail)
        if not self.idle:
            self._set_state_out(arm, state, code, detail)

    def on_input_timeout(self, detail: str) -> None:
        """No sensor sample for too long (wall clock, judged by the service): the arm produces no
        reference, so its Status must not say ok/armed: it says ``hold``/``no_input`` until the next
        sample. Nothing moves meanwhile (no sample, no reference); a sample after a real-time gap
        breaks its stream's t_ns rule (hardware) and a restarted sensor_io is a new run, both latched
        holds; at sensor_io the guard latches ``stale_reference`` if it kept cycling."""
        if not self.idle:
            self.counters["no_input"] += 1
            self._set_state_out(self.arm, "hold", "no_input", detail)
            self.idle = True

    def on_arm_request_timeout(self, detail: str) -> None:
        """A re-arm request that no cycle consumed in time (wall clock, judged by the service) is
        forgotten: a release is an operator's act of now, never granted minutes later when samples
        (re)appear. A held arm shows ``hold``/``arm_expired``; an armed arm stays as it is."""
        if not self.arm_requested:
            return
        self.arm_requested = False
        self.counters["arm_requests_expired"] += 1
        if self.core.state == "hold":
            self.set_state(self.arm, "hold", "arm_expired", detail)

    # ---- inputs
    def on_sensors(self, s: SensorSample) -> None:
        if self.idle:
            self.idle = False
            self._set_state_out(self.arm, *self._shown)
        v = self.streams["sensors"].observe(s.run, s.seq, s.t_ns)
        self._stream_event("sensors", v)
        if not v.use:
            self.counters["refused_sensors"] += 1
            return
        if v.event in ("new_run", "resync"):
            self._reset_join()
        if self._deferred is not None and s.seq > self._deferred[0].seq:
            self._run_deferred()  # this arm's sensor_io moved on: the waiting cycle goes now (a miss)
        if s.seq <= self.last_published or (self._deferred is not None and s.seq <= self._deferred[0].seq):
            self.counters["late_sensors"] += 1
            return
        if self.first_seq is None:
            self.first_seq = s.seq
        self.last_sensor = s
        t = self.torques.pop(s.seq, None)
        if t is not None:
            self.last_torque_seq = max(self.last_torque_seq, s.seq)
            self._cycle_or_wait(s, t)
            return
        since = s.seq - max(self.last_torque_seq, self.first_seq)
        if since >= self.cfg["watchdog.stale_cycles"]:
            self._cycle(s, None, stale=since)
        else:
            self.sensors[s.seq] = s
            self._trim()

    def on_torque(self, t: TorqueEstimate) -> None:
        newest = self.streams["sensors"].seq
        if t.seq > newest + TORQUE_AHEAD_MAX:  # answers no sample seen: never adopted (cannot blind the watchdog)
            self.counters["refused_torque"] += 1
            self._stream_event("torque", Verdict(False, "seq_jump", f"{keys.torque(self.arm)}: seq {t.seq} answers "
                                                                     f"no sample seen (newest {newest}); refused"))
            return
        v = self.streams["torque"].observe(t.run, t.seq, t.t_ns)
        self._stream_event("torque", v)
        if not v.use:
            self.counters["refused_torque"] += 1
            return
        # a late torque still proves the estimator is alive: without this, once the watchdog had held,
        # every torque arrived after its own sensor sample (already answered as stale) and the arm
        # could never be re-armed after an estimator restart. Only for a sample already seen.
        if t.seq <= newest:
            self.last_torque_seq = max(self.last_torque_seq, t.seq)
        if t.seq <= self.last_published:
            self.counters["late_torque"] += 1
            return
        s = self.sensors.pop(t.seq, None)
        if s is not None:
            self._cycle_or_wait(s, t)
        else:
            self.torques[t.seq] = t
            self._trim()

    def on_estop(self, e: EStop) -> None:
        """Engaged: latch hold at the next cycle (within one cycle). Released: request a re-arm,
        granted at the next cycle with fresh, unflagged inputs."""
        if e.engaged:
            self.estop = True
            self.estop_detail = f"e-stop from {e.source or '?'}: {e.reason}".strip()
            self.arm_requested = False
            if self._deferred is not None:
                self._run_deferred()  # a cycle waiting for the leader holds now
        else:
            self.estop = False
            self.arm_requested = True
            if self.core.state == "hold":  # the operator sees the request acknowledged (an armed arm stays ok)
                self.set_state(self.arm, "hold", "arm_requested",
                               "re-arm requested: granted at the next cycle with fresh, unflagged inputs")

    def on_mirror(self, m: MirrorTarget) -> None:
        """A MirrorTarget for this arm (already in its joint space); only ``mirror.leader`` may send them."""
        leader = self.cfg["mirror.leader"]
        if m.source_arm != leader or m.source_arm == self.arm:
            raise ExoError(f"MirrorTarget for {self.arm} from source_arm={m.source_arm!r}, but mirror.leader "
                           f"is {leader!r}")
        v = self.streams["mirror"].observe(m.run, m.seq, m.t_ns)
        self._stream_event("mirror", v)
        if not v.use:
            self.counters["refused_mirror"] += 1
            return
        self.mirror = m
        if v.event in ("new_run", "resync") or (not self.follower.active and m.seq <= self.follower.last_seq):
            self.follower.reset_sequence()  # a restarted mirror or leader (seq from 0 again): held, accepted
        if not self.follower.on_target(m.seq, m.t_ns, m.q, m.dq):
            self.counters["late_mirror"] += 1
        elif self._deferred is not None and self.follower.ready(self._deferred[0].t_ns):
            self._run_deferred()

    # ---- waiting for the leader (mirror mode, sample-time join)
    def _cycle_or_wait(self, s: SensorSample, t: TorqueEstimate) -> None:
        """Run the cycle, or, for an active (or arming) follower whose leader is late in sample time, wait
        for the leader's target (until it comes, this arm's next sample arrives, or an e-stop)."""
        if self._deferred is not None:  # an older cycle still waits: it goes first (as a miss if still not ready)
            if s.seq <= self._deferred[0].seq:
                self.counters["late_sensors"] += 1
                return
            self._run_deferred()
        fol = self.follower
        if (self.mirror_mode and (fol.active or (self.arm_requested and fol.has_target)) and not self.estop
                and not fol.ready(s.t_ns)):
            self._deferred = (s, t)
            self.counters["mirror_waits"] += 1
            return
        self._cycle(s, t)

    def _run_deferred(self) -> None:
        d, self._deferred = self._deferred, None
        if d is not None:
            self._cycle(*d)

    # ---- the other arm (bilateral feedback at the leader)
    def on_peer_sensors(self, s: SensorSample) -> None:
        if self.bilateral is not None:
            self.bilateral.on_follower_sample(s.q)

    def on_peer_mirror(self, m: MirrorTarget) -> None:
        if self.bilateral is not None and m.source_arm == self.arm:
            self.bilateral.on_follower_target(m.q)

    # ---- cycle
    def _trim(self) -> None:
        for d in (self.sensors, self.torques):
            while len(d) > _PENDING_MAX:
                d.pop(min(d))

    def _hold(self, code: str, detail: str, q: np.ndarray) -> None:
        """Latch hold at the measured pose ``q``; the first reason stays visible (an e-stop always shows)."""
        self.follower.stop()
        if self.core.state != "hold":
            self.core.hold(q, code)
            self.counters[f"hold:{code}"] += 1
            self.hold_code, self.hold_detail = code, detail
        elif code in ("estop", "second_writer") or self.hold_code in ("not_armed", ""):
            self.hold_code, self.hold_detail = code, detail
        self.set_state(self.arm, "hold", self.hold_code, self.hold_detail)

    def _cycle(self, s: SensorSample, t: TorqueEstimate | None, stale: int = 0) -> None:
        mirror = self.mirror_mode
        fol = self.follower
        if mirror:
            fol.cycle(s.t_ns)
        flags = s.any_flag
        stream_holds, self._stream_holds = self._stream_holds, []
        for kind, tr in self.streams.items():
            if tr.second_writer and (kind != "mirror" or mirror) and not stream_holds:
                stream_holds.append(("second_writer", f"{tr.name}: two producers wrote this stream within the "
                                                      f"last {SECOND_WRITER_CLEAR} messages"))
        wrench = s.wrench_above(self.cfg["safety.max_wrench_force"], self.cfg["safety.max_wrench_torque"])
        facts = CycleFacts(armed=self.core.state != "hold", estop=self.estop, estop_detail=self.estop_detail,
                           stream_holds=tuple(stream_holds), wrench=wrench,
                           sensor_flags=s.flags, stale_torque_cycles=stale if t is None else None,
                           mode_changed_to=self.cfg["reference.mode"] if self._mode_changed else None)
        self._mode_changed = False
        for code, detail in hold_reasons(facts):
            self._hold(code, detail, s.q)
        if self.arm_requested and not self.estop:
            self.arm_requested = False
            needs_target = mirror and not fol.fresh and self.core.state == "hold"
            refused = arm_refusal(
                torque_missing=t is None, sensor_flags=bool(flags), needs_mirror_target=needs_target,
                mirror_why=(f"no fresh mirror target from the {self.cfg['mirror.leader']} arm on "
                            f"{keys.mirror(self.arm)}: {fol.why_not_fresh(s.t_ns)}") if needs_target else "",
                wrench=wrench, stream=stream_holds[-1][1] if stream_holds else "")
            if refused is not None:
                self.set_state(self.arm, "hold", "arm_refused", refused)
            else:
                was_held = self.core.state == "hold"
                self.core.arm(s.q)
                self.hold_code, self.hold_detail = "", ""
                self.counters["armed"] += 1
                if mirror and was_held:
                    fol.start()
                    self.set_state(self.arm, "ok", "mirror_engaging",
                                   f"ramping to the mirrored pose of the {self.cfg['mirror.leader']} arm")
                elif not mirror:
                    self.set_state(self.arm, "ok", "armed", "")
        if self.core.state != "hold":
            facts = CycleFacts(armed=True, tracking_error_rad=self.core.tracking_error(s.q),
                               max_tracking_error_rad=self.cfg["safety.max_tracking_error"],
                               follower_hold=fol.check(s.q) if mirror else None)
            for code, detail in hold_reasons(facts):
                self._hold(code, detail, s.q)
        gamma = t.gamma if t is not None else _ZERO7
        if self.bilateral is not None and self.bilateral_leader and self.core.state != "hold":
            resist = self.bilateral.resistance()
            if self.bilateral.active:
                gamma = gamma - resist
            else:
                self.counters["bilateral_off_cycles"] += 1
        target = fol.target() if mirror and fol.active and self.core.state != "hold" else None
        q_ref, dq_ref, limited, mode = self.core.step(gamma, s.q, target=target)
        if self.core.soft_limited:
            self.counters["soft_limit_cycles"] += 1
        if target is not None:
            if self.core.state == "hold":
                fol.stop()
            elif fol.update(q_ref + dq_ref * self.core.params.dt):
                self.counters["mirror_engaged"] += 1
                self.set_state(self.arm, "ok", "mirror_engaged", f"following the {self.cfg['mirror.leader']} arm")
        ref = JointReference(arm=self.arm, seq=s.seq, t_ns=s.t_ns, scheme=self.cfg["reference.scheme"], mode=mode,
                             q_ref=q_ref, dq_ref=dq_ref, limited=limited)
        self.last_published = s.seq
        for d in (self.sensors, self.torques):
            for k in [k for k in d if k <= s.seq]:
                del d[k]
        self.publish(ref)
        self.counters["published"] += 1

    def apply_config(self, cfg: ArmConfig) -> None:
        check_mirror_config(self.arm, cfg)
        self.core.apply_config(cfg)
        if cfg["reference.scheme"] != self.cfg["reference.scheme"]:
            self.core.set_scheme(cfg["reference.scheme"])
        if cfg["reference.mode"] != self.cfg["reference.mode"] and self.core.state != "hold":
            self._mode_changed = True
        self.follower.set_params(FollowParams.from_config(cfg, self.arm))
        self.cfg = cfg
        self._setup_bilateral(cfg)
