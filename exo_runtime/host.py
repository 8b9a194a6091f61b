"""The component host: one or several service components in one process, on one Zenoh session.

A :class:`Component` (one per service: sensor_io, estimator, reference, mirror, recorder) declares,
while it is built, the keys it reads (with their message type and one handler each) and the keys it
writes, through its :class:`ComponentHost` (the host as one component sees it). The :class:`Host`
owns everything a service needs once per process, whatever it hosts:

* **routing.** An output's ``put(msg)`` encodes once and publishes on Zenoh for every other process
  (recorder, mirror, operator tools), then hands the message *directly* to the handlers of the
  components of this process that read that key: synchronously, in the publishing call, so an
  estimator and a reference hosted together run one callback chain per sensor sample. A local
  reader gets a checked copy (the bytes just published, decoded once more with the contract's checks,
  a lean v2 decode; its arrays read-only), so the composed layout accepts exactly what the separate
  layout decodes and a reader can never alter what another reader or the writer holds. A raw reader
  (the recorder) gets the encoded bytes.
  A key written in this process is read from the local writer only (no Zenoh subscriber for it), and
  no publication of this process comes back to it over Zenoh: publishers are declared with
  ``allowed_destination=Locality.REMOTE`` and subscribers with ``allowed_origin=Locality.REMOTE``.
  A key read by several components is decoded once.
* **bad input.** A payload that does not decode (or carries another arm than the reader expects) is
  dropped, counted in each reading component's counters (``rejected``, ``rejected:<key>``), logged
  (rate-limited) and shown in Status. A handler that raises an :class:`ExoError` rejects that
  input the same way. Any other exception in a handler is a bug: it is counted (``handler_errors``,
  ``handler_errors:<key>``), logged once per key with its traceback, and the component is *faulted*:
  Status ``fault`` / ``handler_error`` on each of its arms (latched: the component's own later state
  changes do not hide it), :meth:`Component.on_fault` puts its hardware in hold, and from then on it
  gets no input and publishes nothing (counted ``dropped_after_fault``) until the process restarts.
  So a reference whose handler raised never publishes another reference: sensor_io holds on it.
* **life cycle.** :func:`run_components` parses the options, loads the config (a bad config or option
  ends the process with a one-line error, exit 2), opens the session, builds the components, declares
  the liveliness tokens (``exo/alive/{arm}/{service}``) only once every component is wired, starts the
  components' threads, waits for SIGINT/SIGTERM (or a component's fatal failure, exit 1), and closes
  everything in reverse order. With ``EXO_WATCHDOG`` set, :mod:`exo_runtime.watchdog` ends an
  unhealthy process (stalled: exit 1; a latched fault or a lost router: exit 3) on the host's heartbeat.
* **Status** per component and arm on ``exo/{arm}/status/{service}``, at 1 Hz and on every change;
  **config queryables** ``exo/{arm}/{service}/config`` (get: effective config; a msgpack map: a
  validated change).

Threads of a composed process: Zenoh's callback threads run the subscriptions (decode, then the
handler chain), one ``host-status`` thread publishes Status, and components may run their own (the
sensor_io cycle per arm, the mirror's watchdog, the recorder's flusher).

sensor_io hosted with the control components (the launcher's ``composed-io`` / ``composed-all``): its
sample's put runs the whole chain (the recorder's append, the reference's join, the estimator, the
torque's put, the reference's cycle, the reference's put into sensor_io's own checked decode and guard)
in sensor_io's cycle thread, one callback chain per cycle as a ros2_control controller manager runs
read, update, write. A reference that comes back after the cycle's timeout is a missed reference
(``ArmLoop``), as one late over the network. Handing the chain to a thread of its own instead costs
two GIL hand-overs per arm and cycle: 1.70 instead of 1.05 core-ms per dual-arm cycle at 1 kHz
(``bench/loop.py --layouts composed-all``, same session), so it is not done; a chain that never
returns stalls that arm's cycle (the drives keep their last command; ``EXO_WATCHDOG`` ends a stalled
process, docs/deploy.md).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import msgpack
import zenoh

from exo_runtime.discovery import alive_services
from exo_runtime.session import add_zenoh_args, connect_with_retry
from exo_ul8 import ARMS, keys
from exo_ul8.errors import ConfigError, DecodeError, ExoError
from exo_ul8.messages import EStop, Message, Status
from exo_ul8.runs import new_run_id

log = logging.getLogger(__name__)

#: component name -> "module:Class", imported only when hosted (as python-can's interface table)
COMPONENTS: dict[str, str] = {
    "can_sim": "services.sensor_io.can.sim.main:CanSimComponent",
    "sensor_io": "services.sensor_io.component:SensorIOComponent",
    "estimator": "services.estimator.component:EstimatorComponent",
    "mirror": "services.mirror.component:MirrorComponent",
    "reference": "services.reference.component:ReferenceComponent",
    "recorder": "services.recorder.component:RecorderComponent",
}
#: the order components of one process are built in (data flow order), whatever the order on the
#: command line; an input read by several of them (from Zenoh or from a local writer) reaches them in
#: the reverse order (consumers first, see Host._add_input)
ORDER: tuple[str, ...] = tuple(COMPONENTS)

#: the order components of one process are closed in: sensor_io first (its cycles end, the last one's
#: chain included, while its devices still answer), the recorder last (it records up to the end)
CLOSE_ORDER: tuple[str, ...] = ("sensor_io", "can_sim", "estimator", "mirror", "reference", "recorder")

_REJECT_LOG_PERIOD_S = 1.0


# --------------------------------------------------------------------------- declarations
@dataclass(frozen=True)
class Input:
    """A key a component reads: ``msg_type`` None means raw payload bytes (``handler(key, payload)``),
    otherwise ``handler(msg)`` with a decoded, checked message. ``arm``: also reject a message whose
    ``arm`` is neither this nor ``"both"``."""

    component: str
    key: str
    msg_type: type[Message] | None
    handler: Callable[..., None]
    arm: str | None = None

    @property
    def raw(self) -> bool:
        return self.msg_type is None


class Output:
    """A key a component writes. ``put(msg)``: encode once, publish on Zenoh for the other processes,
    then deliver to this process's readers of the key (see the module docstring)."""

    def __init__(self, host: Host, owner: ComponentHost, key: str, msg_type: type[Message], zpub: Any):
        self.key, self.msg_type = key, msg_type
        self._host, self._owner, self._zpub = host, owner, zpub
        self._readers: tuple[Input, ...] = ()

    def put(self, msg: Message) -> None:
        if self._owner.faulted is not None and not self._owner._in_on_fault():
            self._owner.counters["dropped_after_fault"] += 1
            return
        if not isinstance(msg, self.msg_type):
            raise TypeError(f"{self._owner.service}: {type(msg).__name__} put on {self.key!r}, which carries "
                            f"{self.msg_type.__name__}")
        msg.run = self._host.run  # every message names its producer run
        payload = msg.encode()
        self._zpub.put(payload)
        if self._readers:
            self._host._deliver_local(self.key, msg, payload, self._readers)

    def put_bytes(self, payload: bytes) -> None:
        """An already encoded message (tools that forward payloads)."""
        if self._owner.faulted is not None:
            self._owner.counters["dropped_after_fault"] += 1
            return
        self._zpub.put(payload)
        if self._readers:
            self._host._deliver_local(self.key, None, payload, self._readers)


def local_copy(msg: Message, payload: bytes | None = None) -> Message:
    """What a local reader gets: the message's wire bytes (``payload``, the bytes just published for it,
    or its encoding) decoded again, with every check a remote reader's decoder applies (a malformed
    message raises :class:`DecodeError` exactly as on the wire), as a new message whose arrays are
    read-only. The composed layout so accepts exactly what the separate layout decodes, at the cost
    of one lean decode (v2: ~10 µs) instead of the JSON form's round trip."""
    out = type(msg).decode(payload if payload is not None else msg.encode())
    for name, per_sensor in _array_fields(type(out)):
        v = getattr(out, name)
        if per_sensor:
            for a in v.values():
                a.flags.writeable = False
        else:
            v.flags.writeable = False
    return out


_ARRAY_FIELDS: dict[type, tuple[tuple[str, bool], ...]] = {}


def _array_fields(cls: type[Message]) -> tuple[tuple[str, bool], ...]:
    """(name, per-sensor map) of the fields of ``cls`` that decode to arrays (vectors, bool vectors,
    per-sensor vectors), computed once per class."""
    got = _ARRAY_FIELDS.get(cls)
    if got is None:
        from exo_ul8.messages import BoolVec, PerSensor, Vec, specs

        got = tuple((name, isinstance(sp.kind, PerSensor)) for name, sp in specs(cls).items()
                    if isinstance(sp.kind, (Vec, BoolVec))
                    or (isinstance(sp.kind, PerSensor) and isinstance(sp.kind.item, (Vec, BoolVec))))
        _ARRAY_FIELDS[cls] = got
    return got


# --------------------------------------------------------------------------- component side
class Component:
    """One service's logic, wired to the network only through its :class:`ComponentHost`.

    Subclasses set :attr:`service` and build themselves in ``__init__(host, dep, arms, args)``:
    declare outputs with ``host.writes(key, Type)``, inputs with ``host.reads(key, Type, handler)``,
    config queryables with ``host.serve_config``. ``start`` runs once liveliness is declared (start
    threads there), ``close`` at shutdown (stop them), ``on_fault`` when one of its handlers raised.
    """

    service: ClassVar[str] = ""
    description: ClassVar[str] = ""

    def __init__(self, host: ComponentHost, dep: Any, arms: list[str], args: argparse.Namespace):
        self.host = host

    @classmethod
    def add_args(cls, p: argparse.ArgumentParser) -> None:
        """Options of this component beyond the common ones (``--config``, ``--arm``, zenoh)."""

    def start(self, stop: threading.Event) -> None:
        """Every component of the process is wired and alive: start threads. ``stop`` ends the process."""

    def on_fault(self, key: str, err: BaseException) -> None:
        """One of this component's handlers raised a bug (on ``key``): put what it drives in hold
        (its outputs still publish from within this call). Afterwards it gets no input and its
        outputs publish nothing."""

    def close(self) -> None:
        """Stop threads, release resources (the host closes the session afterwards)."""

    @property
    def failed(self) -> bool:
        """True if the component could not go on (its backend died): the process exits 1."""
        return False


class ComponentHost:
    """The host as one component sees it: its outputs and inputs, counters, Status and config."""

    def __init__(self, host: Host, service: str, arms: list[str]):
        if not service:
            raise ConfigError("a component needs a service name")
        self._host = host
        self.service = service
        self.arms = list(arms)
        self.session = host.session
        self.stop = host.stop
        self.counters: Counter[str] = Counter()
        self.state: dict[str, tuple[str, str, str]] = {a: ("ok", "", "") for a in self.arms}
        self.inputs: list[Input] = []
        self.outputs: dict[str, Output] = {}
        self.faulted: tuple[str, str] | None = None  #: (key, error) of the first handler bug
        self.component: Component | None = None
        self._lock = threading.Lock()
        self._status_pubs = {a: host._declare_publisher(keys.status(a, service), reliable_block=False) for a in arms}
        self._logged_errors: set[str] = set()
        self._last_reject_log = 0.0
        self._fault_thread: int | None = None
        self._status_seq = 0

    # ---- declarations
    def writes(self, key: str, msg_type: type[Message]) -> Output:
        """Declare an output (one per key per component)."""
        if key in self.outputs:
            return self.outputs[key]
        out = self._host._add_output(self, key, msg_type)
        self.outputs[key] = out
        return out

    def reads(self, key: str, msg_type: type[Message], handler: Callable[[Any], None],
              arm: str | None = None) -> Input:
        """Declare an input: every valid message on ``key`` (a key or a key expression) goes to
        ``handler(msg)``; ``arm``: also reject messages carrying another arm."""
        inp = Input(self.service, key, msg_type, handler, arm)
        self.inputs.append(inp)
        self._host._add_input(self, inp)
        return inp

    def reads_raw(self, key: str, handler: Callable[[str, bytes], None]) -> Input:
        """Declare a raw input: ``handler(key, payload)`` for every sample on the key expression."""
        inp = Input(self.service, key, None, handler)
        self.inputs.append(inp)
        self._host._add_input(self, inp)
        return inp

    def on_estop(self, handler: Callable[[EStop], None]) -> Input:
        return self.reads(keys.ESTOP, EStop, handler)

    def on_heartbeat(self, fn: Callable[[], None]) -> None:
        """Call ``fn()`` after every round of the host's status thread (1 Hz by default): a component's
        own health check (sensor_io: a stalled cycle)."""
        self._host.heartbeat_hooks.append(fn)

    def serve_config(self, arm: str, get: Callable[[], dict], change: Callable[[dict], dict]) -> None:
        """Answer gets on ``exo/{arm}/{service}/config``: no payload -> the effective config; a msgpack
        map -> a validated change, reply ``{"ok": bool, "error"?: str, "config"?: map}``."""
        self._host._serve_config(self, arm, get, change)

    # ---- status
    def set_state(self, arm: str, state: str, code: str = "", detail: str = "") -> None:
        """This component's state on ``arm``; a change is published at once. A fault of the host
        (a handler bug) is latched and not overwritten."""
        if self.faulted is not None:
            return
        self._set_state(arm, state, code, detail)

    def _set_state(self, arm: str, state: str, code: str, detail: str) -> None:
        new = (state, code, detail)
        with self._lock:
            changed = self.state.get(arm) != new
            if changed:
                self.state[arm] = new
        if changed:
            log.info("%s/%s: %s %s %s", self.service, arm, state, code, detail)
            self.publish_status(arm)

    def publish_status(self, arm: str | None = None) -> None:
        self._host._publish_status(self, arm)

    # ---- bad input, bugs
    def reject(self, key: str, err: BaseException) -> None:
        """Count and log (rate-limited) an input that was dropped, and show it in Status."""
        with self._lock:
            self.counters["rejected"] += 1
            self.counters[f"rejected:{key}"] += 1
            total = self.counters["rejected"]
        now = time.monotonic()
        if now - self._last_reject_log > _REJECT_LOG_PERIOD_S:
            self._last_reject_log = now
            log.warning("%s: rejected a payload on %s: %s (total %d)", self.service, key, err, total)
        self.publish_status()

    def fault(self, key: str, err: BaseException) -> None:
        """A handler of this component raised a bug on ``key``: count, log once per key, latch
        Status fault on every arm, let the component hold, cut its inputs and outputs."""
        with self._lock:
            self.counters["handler_errors"] += 1
            self.counters[f"handler_errors:{key}"] += 1
            first_for_key = key not in self._logged_errors
            self._logged_errors.add(key)
            first_fault = self.faulted is None
            if first_fault:
                self.faulted = (key, f"{type(err).__name__}: {err}")
        if first_for_key:
            log.error("%s: handler for %s failed: holding until restart", self.service, key,
                      exc_info=(type(err), err, err.__traceback__))
        if not first_fault:
            return
        detail = f"handler for {key} raised {type(err).__name__}: {err}; holding until restart"
        for a in self.arms:
            self._set_state(a, "fault", "handler_error", detail[:500])
        comp = self.component
        if comp is not None:
            self._fault_thread = threading.get_ident()  # its last words (a hold) may still go out
            try:
                comp.on_fault(key, err)
            except Exception:
                log.exception("%s: on_fault failed", self.service)
            finally:
                self._fault_thread = None

    def _in_on_fault(self) -> bool:
        return self._fault_thread == threading.get_ident()


# --------------------------------------------------------------------------- host
class _Subscription:
    """One Zenoh subscriber of the process (one per key expression), shared by its readers."""

    def __init__(self, key: str):
        self.key = key
        self.readers: tuple[Input, ...] = ()
        self.zsub: Any = None


class Host:
    """Hosts components on one session (see the module docstring)."""

    def __init__(self, session: zenoh.Session, status_hz: float = 1.0,
                 clock_ns: Callable[[], int] = time.monotonic_ns, stop: threading.Event | None = None):
        self.session = session
        #: this process's producer run id, stamped on every message it publishes (exo_ul8.runs, docs/safety.md)
        self.run = new_run_id()
        self.stop = stop if stop is not None else threading.Event()
        self.components: dict[str, ComponentHost] = {}
        self._clock_ns = clock_ns
        self._lock = threading.RLock()
        self._closed = threading.Event()
        self._ready = False
        self._outputs: list[Output] = []
        self._subs: dict[str, _Subscription] = {}
        self._status_routes: dict[tuple[str, str], tuple[Input, ...]] = {}
        self._decls: list[Any] = []
        self._tokens: list[Any] = []
        self.failed: list[str] = []  #: components that failed fatally (the process exits 1)
        #: called after every round of the status thread (the process's heartbeat: exo_runtime.watchdog)
        self.heartbeat_hooks: list[Callable[[], None]] = []
        self._status_thread = threading.Thread(target=self._status_loop, args=(1.0 / status_hz,),
                                               name="host-status", daemon=True)
        self._status_thread.start()

    # ---- building
    def add(self, cls: type[Component], dep: Any, arms: list[str],
            args: argparse.Namespace | None = None) -> Component:
        """Build one component (its declarations go through its ComponentHost)."""
        ch = self.port(cls.service, arms)
        try:
            comp = cls(ch, dep, arms, args if args is not None else argparse.Namespace())
        except BaseException:
            self.components.pop(cls.service, None)
            for p in ch._status_pubs.values():
                _undeclare(p)
            raise
        ch.component = comp
        return comp

    def port(self, service: str, arms: list[str]) -> ComponentHost:
        """A ComponentHost for ``service`` without a Component class (a test or a tool that wires
        pieces of a service itself); :meth:`add` uses it for every component."""
        if service in self.components:
            raise ConfigError(f"component {service!r} is hosted twice in this process")
        ch = ComponentHost(self, service, arms)
        self.components[service] = ch
        return ch

    def ready(self, exclusive_wait_s: float = 5.0) -> None:
        """Every component is wired: subscribe on Zenoh to what no local component writes, then
        declare the liveliness tokens (a peer that sees a service alive can use it at once).

        One instance per service and arm: if another process's token is alive for one of our
        (service, arm), this waits up to ``exclusive_wait_s`` for it to go (a killed predecessor's
        token is withdrawn when the router notices), then raises ExoError naming it: the process
        refuses to start a second writer for that arm."""
        self._refuse_if_served(exclusive_wait_s)
        with self._lock:
            self._ready = True
            for sub in list(self._subs.values()):
                self._refresh_subscription(sub)
            if not self._tokens:
                lv = self.session.liveliness()
                self._tokens = [lv.declare_token(keys.alive(a, ch.service))
                                for ch in self.components.values() for a in ch.arms]
        for ch in self.components.values():
            ch.publish_status()

    #: the start check asks until the session's links have not changed for this long (s) ...
    LINK_SETTLE_S = 0.5
    #: ... and gives up waiting for them to settle after this long (s): then it decides on what it saw
    LINK_SETTLE_MAX_S = 5.0
    #: a token seen at the start counts as gone once no answer has had it for this long (s)
    GONE_S = 1.0
    #: how long one liveliness query may take (s): it ends at the last reply
    ALIVE_QUERY_S = 2.0

    def _links(self) -> frozenset[str]:
        """The Zenoh ids of the routers and peers this session is linked to now."""
        info = self.session.info
        return frozenset(str(z) for z in [*info.routers_zid(), *info.peers_zid()])

    def _alive_once_settled(self, want: set[tuple[str, str]]) -> set[tuple[str, str]]:
        """(arm, service) of every token any answer had, asked every 50 ms until one of ``want`` is
        seen or the session's links have been the same for LINK_SETTLE_S (at most LINK_SETTLE_MAX_S).

        A peer learns the other peers' tokens when they push them after a link comes up, and links to
        the peers one by one after gossip: a query answered before that misses them (half the queries
        in a session's first milliseconds, zenoh 1.10 peer mode; under CI load three queries 50 ms
        apart once missed a running reference, stop 22). A client's answers come from its router."""
        seen: set[tuple[str, str]] = set()
        links, changed = self._links(), time.monotonic()
        give_up = changed + self.LINK_SETTLE_MAX_S
        while True:
            seen |= alive_services(self.session, self.ALIVE_QUERY_S)
            if self._links() != links:
                links, changed = self._links(), time.monotonic()
            now = time.monotonic()
            if want & seen or now >= give_up or (links and now - changed >= self.LINK_SETTLE_S):
                break
            time.sleep(0.05)  # the interval between two questions, not a synchronisation
        if not links:
            log.warning("no Zenoh link after %.1f s: could not check that no other instance serves this "
                        "process's arms", self.LINK_SETTLE_MAX_S)
        return seen

    def _refuse_if_served(self, wait_s: float) -> None:
        want = {(a, ch.service) for ch in self.components.values() for a in ch.arms}
        if not want or self._tokens:
            return
        try:
            taken = want & self._alive_once_settled(want)
            # A killed predecessor's token is withdrawn when the router notices it died. Under load an
            # answer can come back empty although the token is there (three in a row, 0.3 s, on a
            # session seconds old, with two busy loops on the 2-core machine), so the token counts as
            # gone only when no answer has had it for GONE_S.
            last_seen = time.monotonic()
            deadline = last_seen + wait_s
            while taken and time.monotonic() < deadline:
                time.sleep(0.1)  # the interval between two questions, not a synchronisation
                if want & alive_services(self.session, self.ALIVE_QUERY_S):
                    last_seen = time.monotonic()
                elif time.monotonic() - last_seen >= self.GONE_S:
                    return
        except Exception as e:  # no route to ask (an ACL without liveliness queries): do not block
            log.debug("liveliness query failed: %s", e)
            return
        if not taken:
            return
        for ch in self.components.values():
            ch.counters["refused_start"] += 1
        names = ", ".join(keys.alive(a, svc) for a, svc in sorted(taken))
        raise ExoError(f"another instance already serves {names} (liveliness): refusing to start "
                       "a second writer for that arm")

    def start(self) -> None:
        for ch in self.components.values():
            if ch.component is not None:
                ch.component.start(self.stop)

    def fail(self, service: str, why: str) -> None:
        """A component cannot go on (its backend died): the process stops and exits 1."""
        log.error("%s failed: %s", service, why)
        self.failed.append(service)
        self.stop.set()

    # ---- outputs
    def _declare_publisher(self, key: str, reliable_block: bool = True) -> Any:
        kw: dict[str, Any] = {"allowed_destination": zenoh.Locality.REMOTE}
        if reliable_block:
            kw["congestion_control"] = zenoh.CongestionControl.BLOCK  # never drop a control sample
            kw["priority"] = zenoh.Priority.REAL_TIME
        pub = self.session.declare_publisher(key, **kw)
        self._decls.append(pub)
        return pub

    def _add_output(self, owner: ComponentHost, key: str, msg_type: type[Message]) -> Output:
        if any(ch in key for ch in "*$"):
            raise ConfigError(f"{owner.service}: output key {key!r} must be a plain key, not an expression")
        with self._lock:
            for o in self._outputs:
                if o.key == key and o._owner is not owner:
                    raise ConfigError(f"key {key!r} is written by both {o._owner.service} and {owner.service} "
                                      "in one process")
            out = Output(self, owner, key, msg_type, self._declare_publisher(key))
            self._outputs.append(out)
            out._readers = self._local_readers(out)
            sub = self._subs.get(key)
            if sub is not None:
                self._refresh_subscription(sub)
        return out

    def _local_readers(self, out: Output) -> tuple[Input, ...]:
        """The readers of ``out`` in this process, consumers of the next stage first (as for a Zenoh
        input, see _add_input: sensor_io hosted with the estimator and the reference hands its sample
        to the reference before the estimator answers it)."""
        ke = zenoh.KeyExpr(out.key)
        readers = []
        for ch in reversed(self._ordered()):
            for inp in ch.inputs:
                if ch is out._owner and not inp.raw:
                    continue  # a component never gets its own messages back (a recorder records its own Status)
                if zenoh.KeyExpr(inp.key).intersects(ke):
                    if inp.msg_type is not None and inp.msg_type is not out.msg_type:
                        raise ConfigError(f"key {out.key!r}: {out._owner.service} writes {out.msg_type.__name__}, "
                                          f"{ch.service} reads {inp.msg_type.__name__}")
                    readers.append(inp)
        return tuple(readers)

    def _ordered(self) -> list[ComponentHost]:
        rank = {name: i for i, name in enumerate(ORDER)}
        return sorted(self.components.values(), key=lambda ch: rank.get(ch.service, len(rank)))

    # ---- inputs
    def _add_input(self, owner: ComponentHost, inp: Input) -> None:
        with self._lock:
            for out in self._outputs:
                out._readers = self._local_readers(out)
            self._status_routes.clear()
            sub = self._subs.get(inp.key)
            if sub is None:
                sub = self._subs[inp.key] = _Subscription(inp.key)
            # a Zenoh input read by several components goes to the consumer of the next stage first: the
            # producer (the estimator) hands its output on in the same call, and its consumer (the
            # reference) must already have seen the input that output answers (its newest seq, a new
            # sensor_io run): otherwise a torque looks like it answers no sample seen, or, after a
            # sensor_io restart, like a torque seq going back ("torque_sequence" instead of
            # "sensor_io_restart"). Outputs are the same either way (the join is by seq).
            sub.readers = tuple(r for ch in reversed(self._ordered()) for r in ch.inputs if r.key == inp.key)
            if self._ready:
                self._refresh_subscription(sub)

    def _local_key(self, key: str) -> bool:
        """A plain key written by a component of this process: read from it only."""
        return any(o.key == key for o in self._outputs)

    def _refresh_subscription(self, sub: _Subscription) -> None:
        want = bool(sub.readers) and not self._local_key(sub.key)
        if want and sub.zsub is None:
            def on_sample(sample: zenoh.Sample, sub: _Subscription = sub) -> None:
                self._on_zenoh(sub, sample)

            sub.zsub = self.session.declare_subscriber(sub.key, on_sample, allowed_origin=zenoh.Locality.REMOTE)
        elif not want and sub.zsub is not None:
            _undeclare(sub.zsub)
            sub.zsub = None

    def _on_zenoh(self, sub: _Subscription, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        decoded: dict[type, Message | BaseException] = {}
        for inp in sub.readers:
            if inp.msg_type is None:
                self._call(inp, key, payload)
                continue
            msg = decoded.get(inp.msg_type)
            if msg is None:
                try:
                    msg = inp.msg_type.decode(payload)
                except Exception as e:  # DecodeError, or a decoder bug on a hostile payload: a bad input
                    msg = e
                decoded[inp.msg_type] = msg
            if isinstance(msg, BaseException):
                self._reject(inp, key, msg)
            else:
                self._call(inp, key, msg)

    def _deliver_local(self, key: str, msg: Message | None, payload: bytes, readers: Sequence[Input]) -> None:
        checked: Message | BaseException | None = None
        for inp in readers:
            if inp.msg_type is None:
                self._call(inp, key, payload)
                continue
            if checked is None:
                try:
                    checked = local_copy(msg, payload) if msg is not None else inp.msg_type.decode(payload)
                except Exception as e:
                    checked = e
            if isinstance(checked, BaseException):
                self._reject(inp, key, checked)
            else:
                self._call(inp, key, checked)

    def _reject(self, inp: Input, key: str, err: BaseException) -> None:
        ch = self.components.get(inp.component)
        if ch is not None and ch.faulted is None:
            ch.reject(key, err)

    def _call(self, inp: Input, key: str, msg: Any) -> None:
        ch = self.components.get(inp.component)
        if ch is None:
            return
        if ch.faulted is not None:
            ch.counters["dropped_after_fault"] += 1
            return
        try:
            if inp.msg_type is None:
                inp.handler(key, msg)
                return
            if inp.arm is not None and getattr(msg, "arm", None) not in (inp.arm, "both"):
                raise DecodeError(f"{inp.msg_type.__name__} on {key!r} carries arm={msg.arm!r}")
            inp.handler(msg)
        except ExoError as e:  # a bad input (DecodeError included): dropped and counted
            ch.reject(key, e)
        except Exception as e:  # a bug: the component holds (see ComponentHost.fault)
            ch.fault(key, e)

    # ---- config queryables
    def _serve_config(self, owner: ComponentHost, arm: str, get: Callable[[], dict],
                      change: Callable[[dict], dict]) -> None:
        """Answer ``exo/{arm}/{service}/config`` (reads: the effective config; a payload is refused)
        and ``exo/{arm}/{service}/config/set`` (a msgpack map payload -> validated change). Reply
        ``{"ok": bool, "error"?: str, "config"?}`` on the exact key queried. Reads and changes on
        separate keys let the router's access control grant reads alone (docs/deploy.md)."""
        get_key, set_key = keys.config(arm, owner.service), keys.config_set(arm, owner.service)

        def read(payload: bytes) -> dict:
            if payload:
                raise ConfigError(f"{get_key} only reads the config; send a change to {set_key}")
            return get()

        def write(payload: bytes) -> dict:
            try:
                req = msgpack.unpackb(payload, raw=False)
            except Exception as e:
                raise ConfigError(f"config change is not msgpack: {e}") from None
            if not isinstance(req, dict):
                raise ConfigError("config change must be a map of dotted keys to values")
            out = change(req)
            # every accepted change is recorded: the log, and the Status counters (recorded in the
            # MCAP at once) name each key changed
            log.warning("%s/%s: live config change accepted: %s", owner.service, arm, req)
            with owner._lock:
                owner.counters["config_changes"] += 1
                for k in _dotted(req):
                    owner.counters[f"config_change:{k}"] += 1
            owner.publish_status(arm)
            return out

        def answer(query: zenoh.Query, key: str, make: Callable[[bytes], dict]) -> None:
            try:
                body = {"ok": True, "config": make(query.payload.to_bytes() if query.payload is not None else b"")}
            except ExoError as e:
                owner.counters["config_rejected"] += 1
                body = {"ok": False, "error": str(e)}
            except Exception as e:  # a bug in a change: refuse it, loudly, and keep serving
                log.exception("%s/%s: config request on %s failed", owner.service, arm, key)
                owner.counters["config_errors"] += 1
                body = {"ok": False, "error": f"internal error: {type(e).__name__}: {e}"}
            # reply on the exact key (a wildcard query's key is not ours to answer on, and the router's ACL refuses it)
            query.reply(key, msgpack.packb(body, use_bin_type=True))

        self._decls.append(self.session.declare_queryable(get_key, lambda q: answer(q, get_key, read)))
        self._decls.append(self.session.declare_queryable(set_key, lambda q: answer(q, set_key, write)))

    # ---- status
    def _publish_status(self, ch: ComponentHost, arm: str | None) -> None:
        if self._closed.is_set():
            return
        for a in [arm] if arm else ch.arms:
            with ch._lock:
                state, code, detail = ch.state[a]
                counters = {k: int(v) for k, v in ch.counters.items()}
                ch._status_seq += 1  # per component, as a process of its own would count
                seq = ch._status_seq
            msg = Status(arm=a, seq=seq, t_ns=self._clock_ns(), run=self.run, service=ch.service, state=state,
                         code=code, detail=detail, counters=counters)
            payload = msg.encode()
            try:
                ch._status_pubs[a].put(payload)
            except Exception:  # session closing
                return
            readers = self._status_readers(a, ch)
            if readers:
                self._deliver_local(keys.status(a, ch.service), msg, payload, readers)

    def _status_readers(self, arm: str, owner: ComponentHost) -> tuple[Input, ...]:
        cached = self._status_routes.get((arm, owner.service))
        if cached is None:
            ke = zenoh.KeyExpr(keys.status(arm, owner.service))
            with self._lock:
                cached = tuple(inp for c in self._ordered() for inp in c.inputs
                               if (c is not owner or inp.raw) and zenoh.KeyExpr(inp.key).intersects(ke))
                self._status_routes[(arm, owner.service)] = cached
        return cached

    def _status_loop(self, period_s: float) -> None:
        while not self._closed.wait(period_s):
            for ch in list(self.components.values()):
                ch.publish_status()
            for beat in list(self.heartbeat_hooks):
                beat()

    # ---- shutdown
    def close(self) -> None:
        """Close the components (:data:`CLOSE_ORDER`), undeclare everything, close the session."""
        if self._closed.is_set():
            return
        self.stop.set()
        rank = {name: i for i, name in enumerate(CLOSE_ORDER)}
        for ch in sorted(self.components.values(), key=lambda c: rank.get(c.service, len(rank) - 1)):
            if ch.component is not None:
                try:
                    ch.component.close()
                except Exception:
                    log.exception("%s: close failed", ch.service)
        self._closed.set()
        self._status_thread.join(timeout=2.0)
        for d in [s.zsub for s in self._subs.values() if s.zsub is not None] + self._decls + self._tokens:
            _undeclare(d)
        self.session.close()


def _dotted(d: dict, prefix: str = "") -> list[str]:
    """The dotted keys of a (possibly nested) change map."""
    out: list[str] = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        out.extend(_dotted(v, key + ".") if isinstance(v, dict) else [key])
    return out


def _undeclare(d: Any) -> None:
    try:
        d.undeclare()
    except Exception:
        pass


# --------------------------------------------------------------------------- process life cycle
def arms_of(arg: str) -> list[str]:
    return list(ARMS) if arg == "both" else [arg]


def component_class(name: str) -> type[Component]:
    """The component registered as ``name`` (imported now)."""
    try:
        target = COMPONENTS[name]
    except KeyError:
        raise ConfigError(f"unknown component {name!r}; known: {list(COMPONENTS)}") from None
    mod_name, cls_name = target.split(":")
    return getattr(importlib.import_module(mod_name), cls_name)


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def shutdown_event() -> threading.Event:
    """An event set by SIGINT/SIGTERM, so the process finishes cleanly."""
    ev = threading.Event()

    def handler(signum: int, _frame: Any) -> None:
        log.info("signal %d: shutting down", signum)
        ev.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return ev


def add_common_args(p: argparse.ArgumentParser) -> None:
    """The options every hosted process takes: --config, --arm, --log-level, zenoh options."""
    p.add_argument("--config", default=os.environ.get("EXO_CONFIG"), help="TOML config (default: built-in)")
    p.add_argument("--arm", choices=("right", "left", "both"), default="both", help="arm(s) this process serves")
    p.add_argument("--log-level", default="INFO")
    add_zenoh_args(p)


def run_components(classes: Sequence[type[Component]], argv: list[str] | None = None, prog: str | None = None,
                   description: str | None = None) -> int:
    """The life of a process hosting ``classes`` (see the module docstring). Exit 0 after a signal,
    1 if a component failed, 2 on a bad config or option (one line, no traceback)."""
    from exo_ul8.config import load_config

    classes = sorted(classes, key=lambda c: ORDER.index(c.service) if c.service in ORDER else len(ORDER))
    names = [c.service for c in classes]
    if prog is None:
        prog = f"exo-{names[0].replace('_', '-')}" if len(names) == 1 else f"exo run {' '.join(names)}"
    if description is None:
        description = "; ".join(c.description for c in classes if c.description) or None
    # components that take the same option mean the same by it (sensor_io's and can_sim's --speed)
    p = argparse.ArgumentParser(prog=prog, description=description, conflict_handler="resolve")
    add_common_args(p)
    for c in classes:
        c.add_args(p)
    args = p.parse_args(argv)
    return _run(classes, args, load_config)


def _run(classes: Sequence[type[Component]], args: argparse.Namespace, load_config: Callable[[str | None], Any]) -> int:
    names = [c.service for c in classes]
    label = "+".join(names)
    setup_logging(args.log_level)
    stop = shutdown_event()
    from exo_runtime import watchdog  # an unhealthy process exits, so its container restarts it in hold

    try:
        dep = load_config(args.config)
        dog_options = watchdog.options_from_env()
        arms = arms_of(args.arm)
        from exo_runtime import realtime  # real-time options before the session: its threads inherit them

        realtime.apply_from_config(dep.arm(arms[0]), label)
        session = connect_with_retry(args, stop, label, log)  # one line per failed attempt, no traceback
    except ExoError as e:
        log.error("%s: %s", label, e)
        return 2
    if session is None:  # stopped while waiting for the router
        return 0
    args.hosted = tuple(names)  # components may skip waiting for peers hosted here
    host = Host(session, stop=stop)
    dog = None
    try:
        try:
            for c in classes:
                host.add(c, dep, arms, args)
            host.ready()
        except ExoError as e:
            log.error("%s: %s", label, e)
            return 2
        host.start()
        dog = watchdog.start(host, dog_options, label)
        log.info("%s up for %s", label, arms)
        stop.wait()
    finally:
        if dog is not None:
            dog.close()
        host.close()
        if dog is not None:
            dog.finished()
    failed = host.failed + [ch.service for ch in host.components.values()
                            if ch.component is not None and ch.component.failed]
    if dog is not None and dog.reason is not None:
        return watchdog.EXIT_UNHEALTHY
    return 1 if failed else 0
