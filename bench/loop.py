"""End-to-end control-loop latency and CPU of the whole stack, both arms, recorder running.

    python bench/loop.py [--seconds 60] [--rates 100,1000] [--layouts separate] [--out FILE] [--repeat N]

The bench process *is* sensor_io with the simulated backend: it runs sensor_io's own per-arm cycle
(``services.sensor_io.component.ArmLoop``: read the simulated arm, publish ``exo/{arm}/sensors``, wait for
that seq's reference, hand it to the simulated drives, pace with sensor_io's pacer), so q follows the
reference through the simulated arm's servo dynamics and the reference stays in admittance (every
measured cycle's reference mode is counted: ``admittance_fraction``). The estimator, reference and
recorder (writing an MCAP of everything) run as the layout says; the Zenoh router is its own process.

Latency of a cycle = arrival of the reference of seq k at sensor_io - the instant sample k was read
(encode and publish included), one clock. A cycle is *missed* when its reference did not arrive
within one period of the sample (what a drive on hardware would see). CPU: user+system time of every
process of the stack (sensor_io = this process, router, estimator, reference, recorder, ...) over the
measured window, divided by the cycles (one cycle = both arms) -> ``cpu_core_ms_per_cycle``; the
simulated physics' own thread time is reported beside it (``cpu_sim_ms_per_cycle``: on hardware the
CAN I/O takes its place).

Baselines in the same run: one Zenoh hop (half the round trip through an echo process), timed back to
back (``hop_p50_us``) and paced at the loop's rate, i.e. after an idle gap of one period
(``hop_idle_p50_us``).

Layouts (``--layouts``, as the launcher's ``--layout``): ``separate`` (one process per service, each
serving both arms), ``composed`` (``exo run estimator reference --arm both``: one process, in-process
delivery, one callback chain per sample), ``composed-per-arm`` (one such process per arm),
``per-arm`` (one process per service and arm), ``composed-io`` (the estimator and reference hosted in
the bench process beside sensor_io, as ``exo run sensor_io estimator reference``: the chain runs in
sensor_io's cycle thread; the recorder apart) and ``composed-all`` (the recorder hosted there too).

sensor_io's guard is armed by the bench's re-arm like the references (``moved_fraction``: the measured
cycles in which the guard moved the arm; a guard that latched on a missed cycle holds until the next
arm, and the bench re-arms only during the warm-up).

Output: a table and ``--out`` (default bench/results/loop.json): ``{"rows": [{"layout", "rate_hz",
"arm", "cycles", "p50_us", "p99_us", "max_us", "missed_fraction", "admittance_fraction",
"moved_fraction", "cpu_core_ms_per_cycle", "hop_p50_us", "hop_idle_p50_us", ...}], "runs": [...]}``. With
``--repeat N`` every (layout, rate) is measured N times and the rows carry the medians (each run is
kept under "runs"). A benchmark, not a test: nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import logging
import math
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import psutil
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import RESULTS, hop_baseline, hop_baselines, print_table, save_to, start_stack, stats_us  # noqa: E402, F401
from bench.floor import FLOOR_S, floor_columns, run_floor  # noqa: E402
from exo_runtime import realtime  # noqa: E402
from exo_runtime.discovery import wait_services  # noqa: E402
from exo_runtime.host import ComponentHost, Host, component_class  # noqa: E402
from exo_runtime.launcher import LocalStack  # noqa: E402
from exo_runtime.session import zenoh_config  # noqa: E402
from exo_ul8 import ARMS, N_JOINTS, SENSORS, keys  # noqa: E402
from exo_ul8.config import load_config  # noqa: E402
from exo_ul8.messages import EStop, JointReference, SensorSample  # noqa: E402
from exo_ul8.protocol import start_posture  # noqa: E402
from services.sensor_io.backend import Backend  # noqa: E402
from services.sensor_io.component import ArmLoop, arm_phase  # noqa: E402
from services.sensor_io.pacing import SharedAnchor  # noqa: E402
from services.sensor_io.sim.backend import SimBackend  # noqa: E402

WARMUP_S = 2.0  #: arming and warm-up before the measured window (s)


LAYOUTS = ("separate", "composed", "composed-per-arm", "per-arm", "composed-io", "composed-all",
           "composed-io-per-arm", "composed-all-per-arm")
#: layouts whose control components (and recorder) run in the bench process, i.e. beside sensor_io
IN_PROCESS = {"composed-io": ("estimator", "reference"), "composed-all": ("estimator", "reference", "recorder")}
#: layouts with one bench sensor_io process per arm (spawned), the components of that arm hosted in it
#: (``composed-all-per-arm``: a recorder per arm, each writing its own MCAP)
PER_ARM_PROCESS = {"composed-io-per-arm": ("estimator", "reference"),
                   "composed-all-per-arm": ("estimator", "reference", "recorder")}


def layout_services(layout: str, cfg: str, out_mcap: Path) -> list[tuple[str, str, list[str]]]:
    """(name, module, args) of the processes of a layout (the recorder always runs)."""
    common = ["--config", cfg]
    procs = [("recorder", "services.recorder", [*common, "--arm", "both", "--out", str(out_mcap)])]
    if layout in ("composed-io", "composed-io-per-arm"):
        return procs
    if layout in ("composed-all", "composed-all-per-arm"):
        return []
    if layout == "separate":
        procs += [(n, f"services.{n}", [*common, "--arm", "both"]) for n in ("estimator", "reference")]
    elif layout == "per-arm":
        procs += [(f"{n}-{a}", f"services.{n}", [*common, "--arm", a]) for n in ("estimator", "reference")
                  for a in ARMS]
    elif layout == "composed":  # the launcher's: exo run estimator reference --arm both
        procs += [("control", "exo_runtime.run", ["estimator", "reference", *common, "--arm", "both"])]
    elif layout == "composed-per-arm":
        procs += [(f"control-{a}", "exo_runtime.run", ["estimator", "reference", *common, "--arm", a]) for a in ARMS]
    else:
        raise SystemExit(f"unknown layout {layout!r}: {' | '.join(LAYOUTS)}")
    return procs


# ----------------------------------------------------------------------------------------- the loop
class FeedbackBackend(Backend):
    """The cheapest simulated arm that keeps the reference in admittance: ideal drives (the next
    sample's q is the commanded q_ref, dq the commanded dq_ref; hold freezes q) and a person pushing
    the handle back and forth (a 0.2 Hz sine of ``PUSH_N`` along x plus 0.1 N noise on every sensor),
    so the admittance moves the arm in a bounded way for the whole run. Used by default so the bench
    measures the stack, not the physics of the simulated person (``--arm-model physics``)."""

    PUSH_N = 1.0
    name = "feedback"

    def __init__(self, arm: str, cfg, **options):
        super().__init__(arm, cfg, **options)
        self.q = start_posture(arm).astype(float)
        self.dq = np.zeros(N_JOINTS)
        self.seq = 0
        self.rng = np.random.default_rng(1 if arm == "right" else 2)
        self.flags = {x: 0 for x in SENSORS}
        self._noise = np.empty((0, len(SENSORS), 6))
        self._k = 0

    def read(self) -> SensorSample:
        t_ns = int(round(self.seq * self.cfg.dt * 1e9))
        if self._k == len(self._noise):  # the sensor noise drawn 1000 samples at a time (the bench's own CPU)
            self._noise, self._k = self.rng.normal(scale=0.1, size=(1000, len(SENSORS), 6)), 0
        noise = self._noise[self._k]
        self._k += 1
        w = dict(zip(SENSORS, noise, strict=True))
        w["handle"][0] += self.PUSH_N * math.sin(2 * math.pi * 0.2 * t_ns / 1e9)
        msg = SensorSample(arm=self.arm, seq=self.seq, t_ns=t_ns, q=self.q.copy(), dq=self.dq.copy(), wrench=w,
                           flags=self.flags)
        self.seq += 1
        return msg

    def write(self, q_ref, dq_ref, hold) -> None:
        if hold:
            self.dq = np.zeros(N_JOINTS)
        else:
            self.q, self.dq = np.asarray(q_ref, float).copy(), np.asarray(dq_ref, float).copy()


def timed(base: type[Backend]) -> type[Backend]:
    """``base`` timestamping each sample as it is read and timing write() (thread CPU: the physics)."""

    class Timed(base):  # type: ignore[misc, valid-type]
        def __init__(self, *a, rec: dict, **kw):
            super().__init__(*a, **kw)
            self.rec = rec
            self.physics = base is not FeedbackBackend

        def read(self) -> SensorSample:
            s = super().read()
            self.rec["sent"][s.seq] = time.perf_counter_ns()
            self.rec["on_read"](self.arm, s.seq)
            return s

        def write(self, q_ref, dq_ref, hold) -> None:
            self.rec["moved"][self.seq - 1] = not hold  # the cycle of the sample last read
            if not self.physics:  # the ideal drives cost next to nothing: no clock syscalls around them
                super().write(q_ref, dq_ref, hold)
                return
            t = time.thread_time_ns()
            super().write(q_ref, dq_ref, hold)
            self.rec["sim_cpu_ns"] += time.thread_time_ns() - t

    Timed.__name__ = f"Timed{base.__name__}"
    return Timed


ARM_MODELS = {"feedback": FeedbackBackend, "physics": SimBackend}


class TimedLoop(ArmLoop):
    """sensor_io's cycle, timestamping each reference as it arrives."""

    def _on_reference(self, ref: JointReference) -> None:
        t = time.perf_counter_ns()
        rec = self.backend.rec
        if ref.seq not in rec["arrived"]:
            rec["arrived"][ref.seq] = t
            rec["mode"][ref.seq] = ref.mode
        super()._on_reference(ref)


def new_rec(on_read) -> dict:
    """One arm's timestamps and counts as the Timed backend and TimedLoop fill them."""
    return {"sent": {}, "arrived": {}, "mode": {}, "moved": {}, "sim_cpu_ns": 0, "on_read": on_read}


def bench_sensor_io(endpoint: str, cfg_path: str, dt: float, arms: Sequence[tuple[str, type, type, dict]],
                    hosted: tuple[str, ...] = (), out_mcap: Path | None = None
                    ) -> tuple[Host, ComponentHost, list[ArmLoop]]:
    """The bench process as sensor_io: one ``loop_cls`` (an ArmLoop) per (arm, backend class, loop class,
    rec), a reference timeout of one period, the re-arm wired to its guards, and the components
    ``hosted`` beside it (the IN_PROCESS layouts: e.g. ``exo run sensor_io estimator reference``); the
    host is ready and started, the loops are not."""
    dep = load_config(cfg_path)
    # the real-time options as a service applies them (the config's, EXO_REALTIME over it), before the session
    realtime.apply_from_config(dep.arm(arms[0][0]), "sensor_io(bench)")
    host = Host(zenoh.open(zenoh_config(mode="peer", connect=[endpoint])))
    node = host.port("sensor_io", [a for a, *_ in arms])
    loops: list[ArmLoop] = []
    anchor = SharedAnchor()  # one timeline for the arms, as sensor_io's component gives its loops
    for arm, base, loop_cls, rec in arms:
        loops.append(loop_cls(node, timed(base)(arm, dep.arm(arm), rec=rec), speed=1.0, ref_timeout_s=dt,
                              anchor=anchor, phase=arm_phase(arm, [a[0] for a in arms], dep.arm(arm))))
    node.on_estop(lambda e: [lp.on_estop(e) for lp in loops])  # the re-arm reaches sensor_io's guard too
    args = argparse.Namespace(config=cfg_path, out=str(out_mcap), meta=None, rx=None, view=False,
                              hosted=("sensor_io", *hosted))
    for name in hosted:
        host.add(component_class(name), dep, [a for a, *_ in arms], args)
    host.ready()
    host.start()
    return host, node, loops


def arm_until(estop, arm: str, recs: dict[str, dict], loops: list[ArmLoop], moving: Callable[[str, str | None], bool],
              done: Callable[[], bool], stop: threading.Event) -> int:
    """Re-arm ``arm`` ("both" or one arm; an e-stop release on ``estop``) every 0.1 s while some arm of
    ``recs`` has a last reference mode for which ``moving(arm, mode)`` is false or some loop's guard
    is not armed, until ``done()`` (the measured window started) or ``stop``; returns the re-arms
    (inside the window nothing is re-armed: a hold shows)."""
    rearms = 0
    while not done() and not stop.is_set():
        modes = {a: (r["mode"][max(r["mode"])] if r["mode"] else None) for a, r in recs.items()}
        if not all(moving(a, m) for a, m in modes.items()) or not all(lp.guard.armed for lp in loops):
            estop.put(EStop(arm=arm, seq=0, t_ns=0, engaged=False, source="bench").encode())
            rearms += 1
        time.sleep(0.1)  # the bench's arming cadence, not a synchronisation
    return rearms


def drive_loops(host: Host, node: ComponentHost, loops: list[ArmLoop], estop, arm: str, recs: dict[str, dict],
                moving: Callable[[str, str | None], bool], done: Callable[[], bool], stop: threading.Event,
                seconds: float) -> tuple[int, dict]:
    """Start the ``loops``, arm them (:func:`arm_until`) until ``done()``, wait until they stop (at most
    ``seconds`` + 120 s), then undeclare ``estop`` and close ``host``; returns (re-arms, sensor_io's
    counters)."""
    threads = start_loops(loops, stop)
    rearms = arm_until(estop, arm, recs, loops, moving, done, stop)
    for t in threads:
        t.join(timeout=seconds + 120)
    stop.set()
    estop.undeclare()
    counters = dict(node.counters)
    host.close()
    return rearms, counters


def start_loops(loops: list[ArmLoop], stop: threading.Event) -> list[threading.Thread]:
    threads = [threading.Thread(target=lp.run, args=(stop,), name=f"sensor_io-{lp.arm}", daemon=True) for lp in loops]
    for t in threads:
        t.start()
    return threads


def cpu_seconds(procs: dict[str, psutil.Process]) -> dict[str, float]:
    out = {}
    for name, p in procs.items():
        try:
            t = p.cpu_times()
            out[name] = t.user + t.system
        except psutil.NoSuchProcess:
            out[name] = float("nan")
    return out


def run_loop(stack: LocalStack, s: zenoh.Session, cfg_path: str, rate_hz: float, seconds: float,
             arm_model: str = "feedback", hosted: tuple[str, ...] = (), out_mcap: Path | None = None) -> dict:
    dt = 1.0 / rate_hz
    warm = int(WARMUP_S * rate_hz)
    n = int(seconds * rate_hz)
    end_seq = warm + n
    stop = threading.Event()
    procs = {"sensor_io(bench)": psutil.Process()}
    procs.update({name: psutil.Process(p.pid) for name, p in stack.procs.items() if name != "echo"})
    window: dict[str, dict] = {}
    recs: dict[str, dict] = {}
    lock = threading.Lock()

    def on_read(arm: str, seq: int) -> None:
        if arm != ARMS[0]:
            return
        if seq == warm:
            with lock:
                window["t0"] = time.perf_counter()
                window["cpu0"] = cpu_seconds(procs)
                window["sim0"] = sum(r["sim_cpu_ns"] for r in recs.values())
        elif seq == end_seq:
            with lock:
                window["t1"] = time.perf_counter()
                window["cpu1"] = cpu_seconds(procs)
                window["sim1"] = sum(r["sim_cpu_ns"] for r in recs.values())
        elif seq > end_seq + int(0.1 * rate_hz):
            stop.set()

    for arm in ARMS:
        recs[arm] = new_rec(on_read)
    arms = [(arm, ARM_MODELS[arm_model], TimedLoop, recs[arm]) for arm in ARMS]
    host, node, loops = bench_sensor_io(stack.endpoint, cfg_path, dt, arms, hosted, out_mcap)
    estop = s.declare_publisher(keys.ESTOP)  # from another session: the components hosted here hear it
    # arm both references during the warm-up (they start in hold); re-arm (counted) until the window
    # starts if a start-up hiccup made one hold; inside the window nothing is re-armed: a hold shows
    rearms, counters = drive_loops(host, node, loops, estop, "both", recs, lambda _a, m: m == "admittance",
                                   lambda: "t0" in window, stop, seconds)
    if "cpu1" not in window:
        raise RuntimeError(f"the loop did not reach the end of the window (seq {end_seq}); counters {counters}")
    wall = window["t1"] - window["t0"]
    cpu = {k: window["cpu1"][k] - window["cpu0"][k] for k in procs}
    cpu_total = sum(cpu.values())
    sim_s = (window["sim1"] - window["sim0"]) / 1e9
    out = {"rate_hz": rate_hz, "seconds": seconds, "cycles": n, "window_wall_s": wall,
           "cpu_s": cpu, "cpu_core_ms_per_cycle": cpu_total / n * 1e3, "cpu_sim_ms_per_cycle": sim_s / n * 1e3,
           "cpu_cores_used": cpu_total / wall, "sensor_io_counters": counters, "warmup_rearms": rearms,
           "arm_model": arm_model, "arms": {}}
    for arm in ARMS:
        out["arms"][arm] = arm_stats(recs[arm], warm, end_seq, dt)
    return out


def latencies(r: dict, warm: int, end_seq: int, dt: float, mode: str) -> tuple[list[int], int, int]:
    """Over seqs [warm, end_seq) of one arm's record: (sample -> reference latencies ns, cycles missed,
    i.e. no reference within one period ``dt`` s, cycles whose reference mode was ``mode``)."""
    lat, missed, in_mode = [], 0, 0
    for seq in range(warm, end_seq):
        t_s, t_r = r["sent"].get(seq), r["arrived"].get(seq)
        if t_r is None or t_s is None or t_r - t_s > dt * 1e9:
            missed += 1
        if t_r is not None and t_s is not None:
            lat.append(t_r - t_s)
        in_mode += r["mode"].get(seq) == mode
    return lat, missed, in_mode


def arm_stats(r: dict, warm: int, end_seq: int, dt: float) -> dict:
    """One arm's latency stats (µs), missed / admittance / moved fractions over seqs [warm, end_seq)."""
    n = end_seq - warm
    lat, missed, adm = latencies(r, warm, end_seq, dt, "admittance")
    moved = sum(bool(r["moved"].get(seq)) for seq in range(warm, end_seq))
    return dict(stats_us(lat), missed=missed, missed_fraction=missed / n, admittance_fraction=adm / n,
                moved_fraction=moved / n)


def arm_worker(arm: str, endpoint: str, cfg_path: str, rate_hz: float, seconds: float, arm_model: str,
               hosted: tuple[str, ...], out_mcap: str | None, ready, go, started, ended, conn) -> None:
    """One arm's bench sensor_io in a process of its own (the ``*-per-arm`` layouts, spawned): the
    components ``hosted`` for this arm beside it, armed by its own e-stop release (this arm only);
    sets ``ready`` when up, starts on ``go``, sets ``started`` / ``ended`` at the measured window's
    first / last sample and sends {"arm", "stats", "counters", "rearms", "sim_cpu_s"} over ``conn``."""
    logging.getLogger("exo.sensor_io.guard").setLevel(logging.ERROR)
    dt = 1.0 / rate_hz
    warm = int(WARMUP_S * rate_hz)
    end_seq = warm + int(seconds * rate_hz)
    stop = threading.Event()
    sim: dict[str, int] = {}

    def on_read(_arm: str, seq: int) -> None:
        if seq == warm:
            sim["0"] = rec["sim_cpu_ns"]
            started.set()
        elif seq == end_seq:
            sim["1"] = rec["sim_cpu_ns"]
            ended.set()
        elif seq > end_seq + int(0.1 * rate_hz):
            stop.set()

    rec = new_rec(on_read)
    host, node, loops = bench_sensor_io(endpoint, cfg_path, dt, [(arm, ARM_MODELS[arm_model], TimedLoop, rec)],
                                        hosted, Path(out_mcap) if out_mcap else None)
    s = zenoh.open(zenoh_config(mode="peer", connect=[endpoint]))
    estop = s.declare_publisher(keys.ESTOP)
    ready.set()
    go.wait(120)
    rearms, counters = drive_loops(host, node, loops, estop, arm, {arm: rec}, lambda _a, m: m == "admittance",
                                   started.is_set, stop, seconds)
    s.close()
    conn.send({"arm": arm, "stats": arm_stats(rec, warm, end_seq, dt) if "1" in sim else None,
               "counters": counters, "rearms": rearms,
               "sim_cpu_s": (sim.get("1", 0) - sim.get("0", 0)) / 1e9})
    conn.close()


def run_loop_per_arm(stack: LocalStack, cfg_path: str, rate_hz: float, seconds: float, arm_model: str,
                     hosted: tuple[str, ...], out_dir: Path) -> dict:
    """:func:`run_loop` with one spawned bench sensor_io process per arm (:func:`arm_worker`); the CPU
    window runs from both arms' first measured sample to both arms' last, and ``cpu_core_ms_per_cycle``
    is the CPU of every process of the stack over it divided by its length in dual-arm cycles."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # a fresh interpreter per arm: no inherited Zenoh session
    go = ctx.Event()
    workers, conns, events, ready = {}, {}, {}, {}
    for arm in ARMS:
        parent, child = ctx.Pipe(duplex=False)
        started, ended, ready[arm] = ctx.Event(), ctx.Event(), ctx.Event()
        mcap = str(out_dir / f"loop_{arm}.mcap") if "recorder" in hosted else None
        p = ctx.Process(target=arm_worker, name=f"sensor_io-{arm}", daemon=True,
                        args=(arm, stack.endpoint, cfg_path, rate_hz, seconds, arm_model, hosted, mcap, ready[arm],
                              go, started, ended, child))
        p.start()
        workers[arm], conns[arm], events[arm] = p, parent, (started, ended)
    procs = {f"sensor_io-{a}(bench)": psutil.Process(p.pid) for a, p in workers.items()}
    procs.update({name: psutil.Process(p.pid) for name, p in stack.procs.items() if name != "echo"})
    limit = time.monotonic() + seconds + 180
    for arm, r in ready.items():
        if not r.wait(120):
            raise RuntimeError(f"the {arm} arm's bench process did not come up")
    go.set()  # both loops start together, so their measured windows overlap
    for started, _ in events.values():
        if not started.wait(max(0.0, limit - time.monotonic())):
            raise RuntimeError("an arm's loop did not reach its measured window")
    t0, cpu0 = time.perf_counter(), cpu_seconds(procs)
    for _, ended in events.values():
        if not ended.wait(max(0.0, limit - time.monotonic())):
            raise RuntimeError("an arm's loop did not reach the end of its measured window")
    t1, cpu1 = time.perf_counter(), cpu_seconds(procs)
    res = {}
    for arm, c in conns.items():
        if not c.poll(max(1.0, limit - time.monotonic())):
            raise RuntimeError(f"the {arm} arm's bench process sent no result")
        res[arm] = c.recv()
        workers[arm].join(30)
    wall = t1 - t0
    cycles = wall * rate_hz
    cpu = {k: cpu1[k] - cpu0[k] for k in procs}
    cpu_total = sum(cpu.values())
    sim_s = sum(r["sim_cpu_s"] for r in res.values())
    n = int(seconds * rate_hz)
    return {"rate_hz": rate_hz, "seconds": seconds, "cycles": n, "window_wall_s": wall, "cpu_s": cpu,
            "cpu_core_ms_per_cycle": cpu_total / cycles * 1e3, "cpu_sim_ms_per_cycle": sim_s / n * 1e3,
            "cpu_cores_used": cpu_total / wall, "sensor_io_counters": {a: r["counters"] for a, r in res.items()},
            "warmup_rearms": sum(r["rearms"] for r in res.values()), "arm_model": arm_model,
            "arms": {a: r["stats"] for a, r in res.items()}}


def measure(layout: str, rate: float, seconds: float, log_root: Path, arm_model: str = "feedback",
            floor_s: float = FLOOR_S) -> dict:
    with tempfile.TemporaryDirectory(prefix="exo-bench-loop-") as tmp:
        cfg = Path(tmp) / "loop.toml"
        cfg.write_text(f"[loop]\nrate_hz = {rate}\n")
        floor = run_floor(rate, floor_s, str(cfg))  # the machine's floor, before the stack starts
        st = start_stack(log_root / f"loop_logs_{layout}_{int(rate)}",
                         layout_services(layout, str(cfg), Path(tmp) / "loop.mcap"))
        try:
            hosted = IN_PROCESS.get(layout, PER_ARM_PROCESS.get(layout, ()))
            s = zenoh.open(zenoh_config(mode="peer", connect=[st.endpoint]))
            try:
                remote = tuple(n for n in ("estimator", "reference", "recorder") if n not in hosted)
                if remote:
                    wait_services(s, list(ARMS), remote, timeout_s=90)
                hop, hop_idle = hop_baselines(st, s, rate)
                if layout in PER_ARM_PROCESS:
                    r = run_loop_per_arm(st, str(cfg), rate, seconds, arm_model, PER_ARM_PROCESS[layout], Path(tmp))
                else:
                    r = run_loop(st, s, str(cfg), rate, seconds, arm_model, hosted, Path(tmp) / "loop.mcap")
            finally:
                s.close()
        finally:
            st.stop()
    r.update(layout=layout, hop=hop, hop_idle=hop_idle, floor=floor)
    return r


def rows_of(run: dict) -> list[dict]:
    rows = []
    for arm in ARMS:
        a = run["arms"][arm]
        rows.append({"layout": run["layout"], "rate_hz": int(run["rate_hz"]), "arm": arm, "cycles": run["cycles"],
                     "p50_us": a.get("p50_us"), "p99_us": a.get("p99_us"), "max_us": a.get("max_us"),
                     "missed_fraction": a["missed_fraction"], "admittance_fraction": a["admittance_fraction"],
                     "moved_fraction": a["moved_fraction"],
                     "cpu_core_ms_per_cycle": run["cpu_core_ms_per_cycle"],
                     "cpu_sim_ms_per_cycle": run["cpu_sim_ms_per_cycle"],
                     "hop_p50_us": run["hop"]["p50_us"], "hop_idle_p50_us": run["hop_idle"]["p50_us"],
                     **floor_columns(run.get("floor", {}))})
    return rows


def median_rows(groups: list[list[dict]]) -> list[dict]:
    """Per (layout, rate, arm): the median of every numeric column over the repeats."""
    out = []
    for same in zip(*groups, strict=True):
        row = dict(same[0])
        for k, v in row.items():
            if isinstance(v, float):
                row[k] = statistics.median(r[k] for r in same)
        row["runs"] = len(same)
        out.append(row)
    return out


COLS = ["layout", "rate_hz", "arm", "cycles", "p50_us", "p99_us", "max_us", "missed_fraction",
        "admittance_fraction", "moved_fraction", "cpu_core_ms_per_cycle", "cpu_sim_ms_per_cycle", "hop_p50_us",
        "hop_idle_p50_us", "floor_stall_fraction", "floor_p99_us"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="measured seconds per run (after a 2 s warm-up)")
    ap.add_argument("--rates", default="100,1000", help="loop rates, Hz, comma-separated")
    ap.add_argument("--layouts", default="separate,composed", help=" | ".join(LAYOUTS) + ", comma-separated")
    ap.add_argument("--arm-model", choices=sorted(ARM_MODELS), default="feedback",
                    help="feedback: ideal drives (q = q_ref), a pushing person (default); physics: the sim backend")
    ap.add_argument("--repeat", type=int, default=1, help="runs per (layout, rate); rows are their medians")
    ap.add_argument("--floor-seconds", type=float, default=FLOOR_S,
                    help=f"seconds of the pacer-floor baseline before each run (bench/floor.py; default {FLOOR_S:g}, "
                         "0 = skip)")
    ap.add_argument("--out", default=str(RESULTS / "loop.json"))
    args = ap.parse_args(argv)
    # sensor_io's guard logs every latch; a loaded machine latches often (missed cycles): counted instead
    logging.getLogger("exo.sensor_io.guard").setLevel(logging.ERROR)
    runs, groups = [], []
    for rep in range(max(1, args.repeat)):
        rows = []
        for layout in args.layouts.split(","):
            for rate in [float(r) for r in args.rates.split(",")]:
                print(f"run {rep + 1}/{args.repeat}: {layout} {rate:g} Hz, {args.seconds:g} s ...", flush=True)
                r = measure(layout, rate, args.seconds, RESULTS, args.arm_model, args.floor_seconds)
                r["repeat"] = rep
                runs.append(r)
                rows += rows_of(r)
                print(f"  cpu per cycle {r['cpu_core_ms_per_cycle']:.3f} core-ms: "
                      + ", ".join(f"{k} {v / r['cycles'] * 1e3:.3f}" for k, v in r["cpu_s"].items()), flush=True)
        groups.append(rows)
    rows = median_rows(groups)
    title = ("sensor sample -> reference back (µs), both arms, recorder running; baselines: one Zenoh hop "
             "back to back / after an idle period, and the pacer floor (share of periods a bare pacing thread "
             "woke more than one period late; its wake-up p99), same run"
             + (f"; medians of {args.repeat} runs" if args.repeat > 1 else ""))
    print_table(title, rows, COLS)
    doc = {"rows": rows, "runs": runs}
    save_to("loop", doc, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
