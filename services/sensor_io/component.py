"""The sensor_io component: the hardware boundary. Per arm and per cycle: read the backend, publish
``exo/{arm}/sensors`` (seq = cycle counter), wait for the reference of that seq, check it with the
guard (:mod:`services.sensor_io.guard`: producer run, sequence, mechanical limits, drive maxima,
continuity, wrench) and hand it to the drives, or hold. The guard starts disarmed and latches hold on
any refusal, on a stale reference stream (``watchdog.stale_cycles`` cycles), an e-stop or a wrench
above ``safety.max_wrench_*``; only an explicit re-arm (``exo/estop`` with ``engaged = False``) arms it.

With ``--backend sim`` the loop runs in simulation time and waits for each cycle's reference
(lockstep, bounded by a wall-clock timeout), so results do not depend on ``--speed``; ``--speed``
only paces the loop against the wall clock (0 = as fast as the stack answers).

With ``--backend can`` the backend's control clock paces the loop at ``loop.rate_hz`` (``--speed 1``,
the default; a cycle waits one period for its reference), or, on simulated buses only (``virtual``,
``udp_multicast``: the device simulators of ``services.sensor_io.can.sim.main``), ``--speed 0`` runs
it unpaced: SYNC as soon as the previous cycle completed, lockstep with the stack like ``sim``. The
backend's health (latched faults, stale devices, brakes, counters) is part of this service's Status;
a re-arm (``exo/estop`` with ``engaged = False``) resets latched drive faults; ``exo tare ARM [SENSOR]``
(a config change ``{"sensor_io.tare": "all" | sensor | [sensors], "sensor_io.tare_samples": N}``) tares
the force sensors while the arm holds. ``sim.*`` changes (the trial runner's ``sim.subject``) are
validated and kept in the effective config; the can backend does not act on them (the device
simulator takes the subject from the cues). Every operation on the hardware goes through the
:class:`services.sensor_io.backend.Backend` contract (``status() -> BackendStatus``, ``tare``,
``reset_faults``). A bug in one of its handlers (the host faults the component) latches hold on
every arm until the process restarts.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from exo_runtime.host import Component, ComponentHost, Output
from exo_ul8 import SENSORS, keys
from exo_ul8.config import ArmConfig, restrict_changes
from exo_ul8.errors import ConfigError, ExoError
from exo_ul8.messages import Cue, EStop, GroundTruth, JointReference, SensorSample
from services.sensor_io.backend import Backend, BackendStatus, create_backend
from services.sensor_io.guard import GuardLimits, ReferenceGuard
from services.sensor_io.pacing import Pacer, SampleSchedule, SharedAnchor

log = logging.getLogger(__name__)
SIM_LOCKSTEP_TIMEOUT_S = 0.25
#: a running arm loop that starts no cycle for this long (s) is stalled: the component faults (hold on
#: every arm, Status fault/cycle_stalled; EXO_WATCHDOG then ends the process, which restarts in hold).
#: A cycle waits at most one timeout for its reference, so only a stuck backend call or a chain that
#: never returns (sensor_io hosted with the control components) gets here
CYCLE_STALL_S = 5.0


class CycleStalled(ExoError):
    """An arm's cycle has not advanced for CYCLE_STALL_S."""
TARE_KEY = "sensor_io.tare"
TARE_SAMPLES_KEY = "sensor_io.tare_samples"
TARE_DEFAULT_SAMPLES = 100
TARE_MAX_SAMPLES = 10_000


@dataclass
class TareRequest:
    """A tare handed from the config queryable to the arm's loop thread (which runs the cycles)."""

    sensors: tuple[str, ...]
    n_samples: int
    done: threading.Event = field(default_factory=threading.Event)
    result: dict[str, Any] | None = None
    error: ExoError | None = None


def parse_tare(arm: str, flat: dict[str, Any]) -> TareRequest | None:
    """Pop the tare keys of a flattened change: None if there are none; ConfigError naming a bad value."""
    if TARE_KEY not in flat:
        if TARE_SAMPLES_KEY in flat:
            raise ConfigError(f"config key {TARE_SAMPLES_KEY!r} only goes with {TARE_KEY!r}")
        return None
    which = flat.pop(TARE_KEY)
    n = flat.pop(TARE_SAMPLES_KEY, TARE_DEFAULT_SAMPLES)
    if which == "all":
        sensors = tuple(SENSORS)
    elif isinstance(which, str) and which in SENSORS:
        sensors = (which,)
    elif isinstance(which, list) and which and all(isinstance(s, str) and s in SENSORS for s in which):
        sensors = tuple(dict.fromkeys(which))
    else:
        raise ConfigError(f"config key {TARE_KEY!r} (arm {arm}): {which!r} is not 'all', one of {list(SENSORS)} "
                          "or a list of them")
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= TARE_MAX_SAMPLES:
        raise ConfigError(f"config key {TARE_SAMPLES_KEY!r} (arm {arm}): {n!r} is not an integer in "
                          f"1..{TARE_MAX_SAMPLES}")
    return TareRequest(sensors, n)


#: the offset of the second arm's cycle after the mirror leader's: this fraction of a period, at most
#: ARM_PHASE_MAX_S: more than one arm's chain in one process (estimator, reference, mirror: 0.15-0.3 ms
#: warm at 1 kHz on the 2-core machine, up to ~1 ms cold at 100 Hz), so the follower's sample finds the
#: leader's target of the same sample time
ARM_PHASE = 0.3
ARM_PHASE_MAX_S = 1e-3


def arm_phase(arm: str, arms: list[str], cfg: ArmConfig, speed: float = 1.0) -> float:
    """The phase (fraction of a period) of ``arm``'s cycle on the timeline it shares with the other arm
    of this process: the mirror leader (``mirror.leader``) at 0, the other :data:`ARM_PHASE` of a period
    later, at most :data:`ARM_PHASE_MAX_S` (wall clock at ``speed``); one arm alone at 0."""
    if len(arms) < 2 or arm == cfg["mirror.leader"]:
        return 0.0
    period_s = cfg.dt / speed if speed > 0 else cfg.dt
    return min(ARM_PHASE, ARM_PHASE_MAX_S / period_s)


class ArmLoop:
    """One arm's cycle: read -> publish -> wait reference -> write."""

    def __init__(self, host: ComponentHost, backend: Backend, speed: float, ref_timeout_s: float | None = None,
                 anchor: SharedAnchor | None = None, phase: float = 0.0):
        self.node, self.backend, self.speed = host, backend, speed
        #: the wall-clock anchor shared with the process's other arm loops (unpaced backends: one timeline)
        #: and this loop's phase on it (a fraction of a period)
        self.anchor, self.phase = anchor, float(phase)
        self.arm = backend.arm
        self.pub = host.writes(keys.sensors(self.arm), SensorSample)
        self.truth_pub: Output | None = None  # exo/{arm}/truth, declared at the first GroundTruth (sim backend only)
        self.cond = threading.Condition()
        self.cur_seq = -1  #: seq of the sample of the running cycle
        #: perf_counter time after which a reference for ``cur_seq`` is late (the sample's read + the timeout)
        self.ref_deadline = float("inf")
        self.current: JointReference | None = None  #: the reference answering ``cur_seq``
        #: checks every reference on its own (docs/safety.md); bounds from the deployment file only
        self.guard = ReferenceGuard(self.arm, GuardLimits.from_config(backend.cfg))
        self.ref_timeout_s = ref_timeout_s
        self.misses = 0
        self.estop = False
        self.cues: list[Cue] = []
        self.cfg_lock = threading.Lock()
        self.pending_cfg: ArmConfig | None = None
        self.reset_requested = False
        self.pending_tare: TareRequest | None = None
        self.holding = True  #: the last cycle's write was a hold
        self.running = threading.Event()  #: set while the cycle runs (after backend.start)
        self.cycle_ns = time.monotonic_ns()  #: when the newest cycle started (monotonic ns)
        self.in_operation = False  #: a fault reset or a tare runs (cycles of their own, however long)
        self.failed: BaseException | None = None
        one_arm = len(host.arms) == 1
        self._counter_prefix = f"{backend.name}." if one_arm else f"{backend.name}.{self.arm}."
        host.reads(keys.reference(self.arm), JointReference, self._on_reference, arm=self.arm)

    def _on_reference(self, ref: JointReference) -> None:
        """Every arriving reference passes the guard's stream check (producer run, seq, t_ns); a reference
        for a sample not yet published is impossible and refused (it can never blind the loop)."""
        with self.cond:
            if ref.seq > self.cur_seq:
                self.node.counters["reference_future"] += 1
                self.guard.refuse(ref, "reference_sequence",
                                  f"reference seq {ref.seq} answers no published sample (newest {self.cur_seq})")
                return
            if not self.guard.on_reference(ref).use:
                self.node.counters["reference_refused"] += 1
                return
            if ref.seq != self.cur_seq or time.perf_counter() > self.ref_deadline:
                # late: a later cycle runs, or this one's wait is over (also when the reference was produced
                # within this loop's own publish, sensor_io hosted with the control components: a chain
                # slower than the timeout is a missed reference there as over the network)
                self.node.counters["late_reference"] += 1
                return
            if self.current is None:
                self.current = ref
                self.cond.notify_all()

    def on_cue(self, cue: Cue) -> None:
        with self.cfg_lock:
            self.cues.append(cue)

    def on_estop(self, e: EStop) -> None:
        if e.arm in (self.arm, "both"):
            self.estop = e.engaged
            with self.cond:
                if e.engaged:
                    self.guard.estop(f"e-stop from {e.source or '?'}: {e.reason}".strip())
                else:
                    self.guard.rearm()
            if not e.engaged:
                with self.cfg_lock:  # the loop thread resets (reset_faults runs control cycles)
                    self.reset_requested = True

    # ---- config queryable
    def config_dict(self) -> dict:
        return self.backend.cfg.to_dict()

    def on_config_change(self, ch: dict) -> dict:
        """A change on ``exo/{arm}/sensor_io/config``: a tare request is taken out first and run by the
        loop (refused if the backend cannot tare); the rest is validated and applied at the next cycle."""
        flat = restrict_changes(ch, ("sim.", "sensor_io."), SensorIOComponent.service)
        tare = parse_tare(self.arm, flat)
        new = self.backend.cfg.with_changes(flat) if flat else None
        if tare is not None:
            self._tare(tare)
        if new is None:
            return self.backend.cfg.to_dict()
        with self.cfg_lock:
            self.pending_cfg = new
        return new.to_dict()

    def _tare(self, req: TareRequest) -> None:
        b = self.backend
        name = b.name
        if not b.can_tare:
            raise ConfigError(f"config key {TARE_KEY!r} (arm {self.arm}): the {name} backend cannot tare its "
                              "sensors" + (f" ({b.tare_note})" if b.tare_note else ""))
        if not self.running.is_set():
            raise ConfigError(f"config key {TARE_KEY!r} (arm {self.arm}): the {name} backend is not running")
        with self.cfg_lock:
            if self.pending_tare is not None:
                raise ConfigError(f"config key {TARE_KEY!r} (arm {self.arm}): a tare is already running")
            self.pending_tare = req
        timeout_s = 2.0 + 3.0 * req.n_samples * self.backend.cfg.dt
        if not req.done.wait(timeout_s):
            with self.cfg_lock:
                if self.pending_tare is req:
                    self.pending_tare = None
            raise ConfigError(f"config key {TARE_KEY!r} (arm {self.arm}): no tare within {timeout_s:.1f} s")
        if req.error is not None:
            raise req.error

    def _run_tare(self, req: TareRequest) -> None:
        """In the loop thread: tare while holding (brakes on; the person must not push)."""
        try:
            if not self.holding:
                raise ConfigError(f"config key {TARE_KEY!r} (arm {self.arm}): the arm is not holding; e-stop it "
                                  "(or let the reference hold) before a tare")
            biases = self.backend.tare(req.n_samples, sensors=req.sensors)
            req.result = {s: np.asarray(b).tolist() for s, b in biases.items()}
            self.node.counters["tares"] += 1
            log.info("%s: tared %s over %d samples: bias %s", self.arm, ", ".join(req.sensors), req.n_samples,
                     req.result)
        except ExoError as e:
            req.error = e
        except Exception as e:  # a bug or a driver error: refuse, keep the loop
            log.exception("%s: tare failed", self.arm)
            req.error = ConfigError(f"config key {TARE_KEY!r} (arm {self.arm}): tare failed: {e}")
        finally:
            req.done.set()

    # ---- cycle
    def _timeout(self) -> float:
        """How long a cycle waits for its reference (wall clock). Hardware: one period (the drive
        keeps its last target). Simulation: lockstep, bounded by SIM_LOCKSTEP_TIMEOUT_S, so a slow
        or busy machine changes the wall time of a trial, never its course."""
        if self.ref_timeout_s is not None:
            return self.ref_timeout_s
        if self.backend.paced:
            return self.backend.cfg.dt
        return SIM_LOCKSTEP_TIMEOUT_S

    def _backend_status(self) -> BackendStatus:
        """The backend's own health (can: faults, stale devices, brakes, counters) into the counters."""
        st = self.backend.status()
        for k, v in st.counters.items():
            self.node.counters[self._counter_prefix + k] = int(v)
        return st

    def _service_operations(self) -> None:
        """Between cycles, in the loop thread: a requested fault reset, a tare."""
        with self.cfg_lock:
            reset, self.reset_requested = self.reset_requested, False
            tare, self.pending_tare = self.pending_tare, None
        b = self.backend
        if reset:
            st = self._backend_status()
            if st.state == "fault":
                log.warning("%s: re-arm: resetting faults (%s)", self.arm, st.detail)
                ok = b.reset_faults()
                self.node.counters["fault_resets" if ok else "fault_resets_failed"] += 1
                log.warning("%s: fault reset %s", self.arm, "succeeded" if ok else "failed: still holding")
        if tare is not None:
            self._run_tare(tare)

    def run(self, stop: threading.Event) -> None:
        b = self.backend
        try:
            b.start()
        except Exception as e:
            self.failed = e
            log.error("%s: the %s backend did not start: %s", self.arm, b.name, e)
            self.node.set_state(self.arm, "fault", "start_failed", str(e))
            stop.set()
            return
        self.cycle_ns = time.monotonic_ns()
        self.running.set()
        try:
            self._cycle(stop)
        except Exception as e:
            self.failed = e
            log.exception("%s: the cycle stopped", self.arm)
            self.node.set_state(self.arm, "fault", "backend_error", str(e))
            stop.set()
        finally:
            self.running.clear()
            with self.cfg_lock:
                tare, self.pending_tare = self.pending_tare, None
            if tare is not None:
                tare.error = ConfigError(f"config key {TARE_KEY!r} (arm {self.arm}): sensor_io is stopping")
                tare.done.set()
            b.close()

    def _cycle(self, stop: threading.Event) -> None:
        b = self.backend
        guard = self.guard
        pacer = Pacer(spin_s=float(b.cfg["realtime.spin_us"]) * 1e-6)  # in this thread: its timer slack
        schedule = None
        if not b.paced and self.speed > 0:
            period_ns = int(b.cfg.dt / self.speed * 1e9)
            schedule = SampleSchedule(period_ns, self.speed, self.anchor, phase_ns=int(self.phase * period_ns),
                                      on_event=self._count)
        n = 0
        while not stop.is_set():
            self.cycle_ns = time.monotonic_ns()
            with self.cfg_lock:
                cues, self.cues = self.cues, []
                new_cfg, self.pending_cfg = self.pending_cfg, None
                operations = self.reset_requested or self.pending_tare is not None
            for c in cues:
                b.on_cue(c)
            if new_cfg is not None:
                b.apply_config(new_cfg)
            if operations:
                self.in_operation = True
                try:
                    self._service_operations()
                finally:
                    self.in_operation = False
                    self.cycle_ns = time.monotonic_ns()
            sample = b.read()
            with self.cond:
                self.cur_seq, self.current = sample.seq, None
                self.ref_deadline = deadline = time.perf_counter() + self._timeout()
            # hosted with the control components, this put runs their whole chain (estimator, reference and
            # this loop's _on_reference, which checks the reference as one from the network) before it returns
            self.pub.put(sample)
            self.node.counters["published"] += 1
            if (truth := b.truth()) is not None:  # simulation only: the person's true torques, own key
                if self.truth_pub is None:
                    self.truth_pub = self.node.writes(keys.truth(self.arm), GroundTruth)
                self.truth_pub.put(truth)
            ref = self._wait_reference(sample.seq, deadline)
            with self.cond:
                if ref is None:
                    self.misses += 1
                    self.node.counters["missed_reference"] += 1
                else:
                    self.misses = 0
                d = guard.decide(sample, ref, estop=self.estop)
                for k, v in guard.counters.items():
                    self.node.counters[k] = v
            st = self._backend_status()
            stale = ", ".join(st.stale)
            if st.state == "fault":
                self.node.set_state(self.arm, "fault", st.code or "backend_fault", st.detail)
            elif not d.move:
                if d.code not in ("", "not_armed"):  # the guard latched: its reason first
                    code, detail = d.code, d.detail
                elif ref is None and self.misses >= guard.limits.stale_cycles:
                    code, detail = "stale_reference", f"no reference for {self.misses} cycles"
                elif ref is None or ref.mode == "hold":
                    code, detail = "reference_hold", ""
                else:  # a moving reference while the guard waits for an explicit arm
                    code, detail = d.code, d.detail
                if stale:
                    detail = f"{detail}; stale: {stale}" if detail else f"stale: {stale}"
                self.node.set_state(self.arm, "hold", code, detail)
            elif stale:
                self.node.set_state(self.arm, "ok", "stale_device", f"stale: {stale}")
            else:
                self.node.set_state(self.arm, "ok", "", "")
            if d.move:
                b.write(d.q_cmd, d.dq_cmd, False)
            else:
                b.write(d.q_cmd, np.zeros(7), True)
            self.holding = not d.move
            n += 1
            if schedule is not None:
                # pace sample time against the wall clock (SampleSchedule: absolute deadlines on one timeline
                # for both arms; a stall slips it for both, a sample-time jump re-anchors this loop)
                target_ns = schedule.after(sample.t_ns, time.monotonic_ns())
                if target_ns is not None:
                    pacer.sleep_until(target_ns, stop)

    def _count(self, name: str) -> None:
        self.node.counters[name] += 1

    def _wait_reference(self, seq: int, deadline: float) -> JointReference | None:
        """The reference answering sample ``seq`` (the first one the guard's stream check let through, in
        time), or None once ``time.perf_counter()`` passed ``deadline``."""
        with self.cond:
            while self.current is None or self.current.seq != seq:
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    return None
                self.cond.wait(remaining)
            return self.current


def backend_options(name: str, speed: float, replay_file: str | None) -> dict[str, Any]:
    """Keyword options of ``create_backend``: the can backend runs paced (``--speed 1``) or unpaced
    (``--speed 0``, simulated buses only; the backend refuses it on hardware)."""
    opts: dict[str, Any] = {"replay_file": replay_file}
    if name == "can":
        if speed not in (0.0, 1.0):
            raise ConfigError(f"--speed {speed:g}: the can backend runs paced at loop.rate_hz (1) or, on simulated "
                              "buses only, unpaced (0)")
        opts["paced"] = speed != 0.0
    return opts


def _wait_for_services(node: ComponentHost, arms: list[str], services: list[str], stop: threading.Event,
                       timeout_s: float = 60.0) -> None:
    need = {keys.alive(a, s) for a in arms for s in services}
    deadline = time.monotonic() + timeout_s
    while not stop.is_set() and time.monotonic() < deadline:
        have = {str(r.ok.key_expr) for r in node.session.liveliness().get(keys.ALL_ALIVE, timeout=0.5)
                if r.ok is not None}
        if need <= have:
            return
        stop.wait(0.1)
    if not stop.is_set():
        log.warning("starting without %s", sorted(need))


class SensorIOComponent(Component):
    """One :class:`ArmLoop` (and backend) per arm; cues, e-stops and config go to the loops."""

    service = "sensor_io"
    description = "Hardware boundary: sensors in, references out (backends sim, can, replay)"

    def __init__(self, host: ComponentHost, dep, arms: list[str], args: argparse.Namespace):
        super().__init__(host, dep, arms, args)
        self.args = args
        self.loops: dict[str, ArmLoop] = {}
        self.threads: list[threading.Thread] = []
        speed = float(getattr(args, "speed", 1.0))
        backend_opt = getattr(args, "backend", None)
        anchor = SharedAnchor()  # simulated / replayed arms: one timeline, so their samples of one instant agree
        for arm in arms:
            cfg = dep.arm(arm)
            name = backend_opt or cfg["sensor_io.backend"]
            backend = create_backend(name, arm, cfg, **backend_options(name, speed, getattr(args, "replay_file", None)))
            self.loops[arm] = ArmLoop(host, backend, speed, anchor=anchor, phase=arm_phase(arm, arms, cfg, speed))
            host.serve_config(arm, self.loops[arm].config_dict, self.loops[arm].on_config_change)
        host.reads(keys.CUE, Cue, self._on_cue)
        host.on_estop(self._on_estop)
        self.stall_s = CYCLE_STALL_S
        host.on_heartbeat(self._check_cycles)

    @classmethod
    def add_args(cls, p: argparse.ArgumentParser) -> None:
        p.add_argument("--backend", default=None, help="sim | can | replay (default: config sensor_io.backend)")
        p.add_argument("--speed", type=float, default=1.0,
                       help="sim/replay: multiple of real time (0 = as fast as possible); can: 1 = paced at "
                            "loop.rate_hz (default), 0 = unpaced (simulated buses only)")
        p.add_argument("--replay-file", default=None, help="replay backend: the MCAP to play")
        p.add_argument("--wait-for", default=None,
                       help="services (of the same arm) whose liveliness to wait for before the first cycle, so a "
                            "recording starts complete, e.g. estimator,reference,can_sim; '' for none (default: "
                            "estimator,reference for unpaced backends, none for paced hardware); services hosted "
                            "in this process are not waited for")

    def _on_cue(self, c: Cue) -> None:
        for a, lp in self.loops.items():
            if c.arm in (a, "both"):
                lp.on_cue(c)

    def _on_estop(self, e: EStop) -> None:
        for lp in self.loops.values():
            lp.on_estop(e)

    def start(self, stop: threading.Event) -> None:
        """Wait for the peers (in a thread, so the rest of the process starts), then run the loops."""
        t = threading.Thread(target=self._run, args=(stop,), name="sensor_io-start", daemon=True)
        t.start()
        self.threads.append(t)

    def _run(self, stop: threading.Event) -> None:
        unpaced = not all(lp.backend.paced for lp in self.loops.values())
        spec = getattr(self.args, "wait_for", None)
        wait_spec = spec if spec is not None else ("estimator,reference" if unpaced else "")
        hosted = set(getattr(self.args, "hosted", ()))
        wait_for = [w for w in wait_spec.split(",") if w and w not in hosted]
        if wait_for:
            _wait_for_services(self.host, list(self.loops), wait_for, stop)
        if stop.is_set():
            return
        for lp in self.loops.values():
            t = threading.Thread(target=lp.run, args=(stop,), name=f"sensor_io-{lp.arm}", daemon=True)
            t.start()
            self.threads.append(t)
        log.info("sensor_io cycling for %s (backend %s, speed %s)", list(self.loops),
                 ", ".join(sorted({lp.backend.name for lp in self.loops.values()})), getattr(self.args, "speed", 1.0))

    def _check_cycles(self) -> None:
        """On the host's heartbeat (its status thread): a running loop whose cycle stopped faults the
        component (see CYCLE_STALL_S)."""
        now = time.monotonic_ns()
        for arm, lp in self.loops.items():
            idle_s = (now - lp.cycle_ns) / 1e9
            # a cycle lasts at most its pacing period (slow --speed) plus its reference timeout
            period_s = lp.backend.cfg.dt / lp.speed if lp.speed > 0 else 0.0
            limit_s = max(self.stall_s, 3.0 * (period_s + lp._timeout()))
            if lp.running.is_set() and not lp.in_operation and idle_s > limit_s and self.host.faulted is None:
                self.host.fault(f"{keys.sensors(arm)} cycle", CycleStalled(
                    f"{arm}: no cycle for {idle_s:.1f} s (a backend call or a hosted component's handler does not "
                    "return)"))

    @property
    def failed(self) -> bool:
        return any(lp.failed is not None for lp in self.loops.values())

    def on_fault(self, key: str, err: BaseException) -> None:
        """A handler bug: every arm holds (brakes) until the process restarts (no re-arm reaches it now)."""
        for lp in self.loops.values():
            lp.estop = True

    def close(self) -> None:
        self.host.stop.set()
        for t in self.threads:
            t.join(timeout=10.0)
