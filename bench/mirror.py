"""Mirror latency across processes: a leader sensor sample -> the follower reference that used it.

    python bench/mirror.py [--seconds 30] [--rates 1000] [--out FILE] [--repeat N]

As bench/loop.py, the bench process is sensor_io for both arms (``ArmLoop``, its pacer), with the
estimator, reference, mirror and recorder as separate processes (``--arm both`` each, like
``exo mirror``; ``--layouts composed``: ``exo run estimator reference mirror`` in one process;
``composed-io`` / ``composed-all``: those hosted in the bench process beside sensor_io, and the recorder
too for ``composed-all``) and the router in its own process. The two arm loops pace on one timeline, as
sensor_io's do (``services.sensor_io.pacing.SampleSchedule``: one shared anchor, the leader at phase 0 and
the follower 0.3 of a period later, at most 1 ms; a stall slips the timeline of both arms), so the
arms' sample clocks stay together (the follower takes targets in sample time). The left arm leads, the
right follows (``reference.mode = "mirror"``); the follower's drives are ideal (its next q is its q_ref), the
leader's pose is set by the bench.

Which leader sample a follower reference used is read off the reference itself: with
``mirror.stiffness`` at the dead-beat cap (k Δt = 1), ``mirror.assist = 1`` and a leader at rest
(dq = 0), the core commands dq_ref = (q_target - q_ref) / Δt, so ``q_ref + Δt dq_ref`` is exactly the
target it used; the leader moves by ``STEP_RAD`` per cycle, so that target names the leader's seq.
Latency = arrival of that follower reference at sensor_io - the read of that leader sample (one
clock). Beside it, in the same run: the follower's own loop (its sample -> its reference), the
fraction of measured cycles the follower spent in ``mirror`` mode, CPU core-ms per dual-arm cycle over
every process, one Zenoh hop back to back and after an idle period.

Output rows: ``{"rate_hz", "what", "cycles", "p50_us", "p99_us", "max_us", "missed_fraction",
"mirror_fraction", "cpu_core_ms_per_cycle", "hop_p50_us", "hop_idle_p50_us", ...}``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import RESULTS, hop_baselines, print_table, save_to, start_stack, stats_us  # noqa: E402
from bench.floor import FLOOR_S, floor_columns, run_floor  # noqa: E402
from bench.loop import (  # noqa: E402
    IN_PROCESS,
    FeedbackBackend,
    TimedLoop,
    bench_sensor_io,
    cpu_seconds,
    drive_loops,
    latencies,
    median_rows,
    new_rec,
)
from exo_runtime.discovery import wait_services  # noqa: E402
from exo_runtime.launcher import LocalStack  # noqa: E402
from exo_runtime.session import zenoh_config  # noqa: E402
from exo_ul8 import N_JOINTS, SENSORS, keys  # noqa: E402
from exo_ul8.messages import JointReference, SensorSample  # noqa: E402
from exo_ul8.protocol import start_posture  # noqa: E402

LEADER, FOLLOWER = "left", "right"
LAYOUTS = ("separate", "composed", *IN_PROCESS)
STEP_RAD = 1e-7  #: leader motion per cycle on every joint: its pose names its seq
WARMUP_S = 3.0  #: arming and engagement before the measured window


class LeaderBackend(FeedbackBackend):
    """The leader: at rest (dq = 0), moved by STEP_RAD per cycle on every joint, no force."""

    def read(self) -> SensorSample:
        msg = SensorSample(arm=self.arm, seq=self.seq, t_ns=int(round(self.seq * self.cfg.dt * 1e9)),
                           q=self.q0 + self.seq * STEP_RAD, dq=np.zeros(N_JOINTS),
                           wrench={x: np.zeros(6) for x in SENSORS}, flags=self.flags)
        self.seq += 1
        return msg

    def write(self, q_ref, dq_ref, hold) -> None:
        pass

    @property
    def q0(self) -> np.ndarray:
        return start_posture(self.arm)


class FollowerBackend(FeedbackBackend):
    PUSH_N = 0.0  #: no force on the follower: it tracks the leader


def run_mirror(stack: LocalStack, s: zenoh.Session, cfg_path: str, rate_hz: float, seconds: float,
               hosted: tuple[str, ...] = (), out_mcap: Path | None = None) -> dict:
    dt = 1.0 / rate_hz
    warm, n = int(WARMUP_S * rate_hz), int(seconds * rate_hz)
    end_seq = warm + n
    stop = threading.Event()
    procs = {"sensor_io(bench)": psutil.Process()}
    procs.update({name: psutil.Process(p.pid) for name, p in stack.procs.items() if name != "echo"})
    window: dict = {}
    recs: dict[str, dict] = {}
    q0_leader = start_posture(LEADER)
    mirror_lat: list[int] = []
    unidentified = [0]

    def on_read(arm: str, seq: int) -> None:
        if arm != FOLLOWER:
            return
        if seq == warm:
            window.update(t0=time.perf_counter(), cpu0=cpu_seconds(procs))
        elif seq == end_seq:
            window.update(t1=time.perf_counter(), cpu1=cpu_seconds(procs))
        elif seq > end_seq + int(0.1 * rate_hz):
            stop.set()

    class FollowerLoop(TimedLoop):
        def _on_reference(self, ref: JointReference) -> None:
            t = time.perf_counter_ns()
            if ref.mode == "mirror" and warm <= ref.seq < end_seq:
                if ref.limited.any():  # a limiter acted: q_ref + Δt dq_ref is not the target
                    unidentified[0] += 1
                else:
                    used = int(round(float(np.median(ref.q_ref + dt * ref.dq_ref - q0_leader)) / STEP_RAD))
                    t_l = recs[LEADER]["sent"].get(used)
                    if t_l is not None:
                        mirror_lat.append(t - t_l)
                    else:
                        unidentified[0] += 1
            super()._on_reference(ref)

    recs[LEADER], recs[FOLLOWER] = new_rec(on_read), new_rec(on_read)
    arms = [(LEADER, LeaderBackend, TimedLoop, recs[LEADER]), (FOLLOWER, FollowerBackend, FollowerLoop, recs[FOLLOWER])]
    host, node, loops = bench_sensor_io(stack.endpoint, cfg_path, dt, arms, hosted, out_mcap)
    estop = s.declare_publisher(keys.ESTOP)  # from another session: the components hosted here hear it
    rearms, counters = drive_loops(host, node, loops, estop, "both", recs, lambda _a, m: m not in ("hold", None),
                                   lambda: "t0" in window, stop, seconds)
    if "cpu1" not in window:
        raise RuntimeError(f"the loop did not reach the end of the window (seq {end_seq}); counters {counters}")
    cpu = {k: window["cpu1"][k] - window["cpu0"][k] for k in procs}
    out = {"rate_hz": rate_hz, "seconds": seconds, "cycles": n, "cpu_s": cpu,
           "cpu_core_ms_per_cycle": sum(cpu.values()) / n * 1e3, "warmup_rearms": rearms,
           "unidentified": unidentified[0], "sensor_io_counters": counters, "mirror": stats_us(mirror_lat)}
    lat, missed, in_mode = latencies(recs[FOLLOWER], warm, end_seq, dt, "mirror")
    out["follower_loop"] = stats_us(lat)
    out["missed_fraction"] = missed / n
    out["mirror_fraction"] = in_mode / n
    return out


def measure(rate: float, seconds: float, layout: str = "separate", floor_s: float = FLOOR_S) -> dict:
    with tempfile.TemporaryDirectory(prefix="exo-bench-mirror-") as tmp:
        cfg = Path(tmp) / "mirror.toml"
        cfg.write_text(f'[loop]\nrate_hz = {rate}\n\n[mirror]\nleader = "{LEADER}"\nassist = 1.0\n'
                       f"stiffness = [{', '.join([str(rate)] * 7)}]\n\n"
                       f'[{FOLLOWER}.reference]\nmode = "mirror"\n')
        mcap = Path(tmp) / "mirror.mcap"
        floor = run_floor(rate, floor_s, str(cfg))  # the machine's floor, before the stack starts
        common = ["--config", str(cfg), "--arm", "both"]
        hosted = IN_PROCESS.get(layout, ())
        procs = [] if "recorder" in hosted else [("recorder", "services.recorder", [*common, "--out", str(mcap)])]
        if layout == "composed":  # the launcher's: exo run estimator reference mirror --arm both
            procs.append(("control", "exo_runtime.run", ["estimator", "reference", "mirror", *common]))
        elif layout == "separate":
            procs += [(name, f"services.{name}", common) for name in ("estimator", "reference", "mirror")]
        elif not hosted:
            raise SystemExit(f"unknown layout {layout!r}: {' | '.join(LAYOUTS)}")
        hosted = (*hosted[:2], "mirror", *hosted[2:]) if hosted else ()  # sensor_io + control (+ recorder)
        st = start_stack(RESULTS / f"mirror_logs_{layout}_{int(rate)}", procs)
        try:
            s = zenoh.open(zenoh_config(mode="peer", connect=[st.endpoint]))
            try:
                remote = tuple(x for x in ("estimator", "reference", "mirror", "recorder") if x not in hosted)
                if remote:
                    wait_services(s, [LEADER, FOLLOWER], remote, timeout_s=90)
                hop, hop_idle = hop_baselines(st, s, rate)
                r = run_mirror(st, s, str(cfg), rate, seconds, hosted, mcap)
            finally:
                s.close()
        finally:
            st.stop()
    r.update(hop=hop, hop_idle=hop_idle, layout=layout, floor=floor)
    return r


COLS = ["layout", "rate_hz", "what", "cycles", "p50_us", "p99_us", "max_us", "missed_fraction", "mirror_fraction",
        "cpu_core_ms_per_cycle", "hop_p50_us", "hop_idle_p50_us", "floor_stall_fraction", "floor_p99_us"]


def rows_of(r: dict) -> list[dict]:
    common = {"layout": r["layout"], "rate_hz": int(r["rate_hz"]), "cycles": r["cycles"],
              "missed_fraction": r["missed_fraction"],
              "mirror_fraction": r["mirror_fraction"], "cpu_core_ms_per_cycle": r["cpu_core_ms_per_cycle"],
              "hop_p50_us": r["hop"]["p50_us"], "hop_idle_p50_us": r["hop_idle"]["p50_us"],
              **floor_columns(r.get("floor", {}))}
    out = []
    cases = (("leader sample -> follower ref", r["mirror"]), ("follower sample -> its ref", r["follower_loop"]))
    for what, st in cases:
        out.append(dict(common, what=what, p50_us=st.get("p50_us"), p99_us=st.get("p99_us"), max_us=st.get("max_us"),
                        n=st.get("n", 0)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--rates", default="1000")
    ap.add_argument("--layouts", default="separate,composed", help=" | ".join(LAYOUTS) + ", comma-separated")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--floor-seconds", type=float, default=FLOOR_S,
                    help=f"seconds of the pacer-floor baseline before each run (bench/floor.py; default {FLOOR_S:g}, "
                         "0 = skip)")
    ap.add_argument("--out", default=str(RESULTS / "mirror.json"))
    args = ap.parse_args(argv)
    runs, groups = [], []
    for rep in range(max(1, args.repeat)):
        rows = []
        for layout, rate in [(lay, float(x)) for lay in args.layouts.split(",") for x in args.rates.split(",")]:
            print(f"run {rep + 1}/{args.repeat}: {layout} {rate:g} Hz, {args.seconds:g} s ...", flush=True)
            r = measure(rate, args.seconds, layout, args.floor_seconds)
            runs.append(r)
            rows += rows_of(r)
            print(f"  cpu per cycle {r['cpu_core_ms_per_cycle']:.3f} core-ms: "
                  + ", ".join(f"{k} {v / r['cycles'] * 1e3:.3f}" for k, v in r["cpu_s"].items())
                  + f"; unidentified {r['unidentified']}, warm-up re-arms {r['warmup_rearms']}", flush=True)
        groups.append(rows)
    rows = median_rows(groups)
    print_table("mirror latency (µs), recorder running, beside the follower's own loop, one Zenoh hop and the "
                "pacer floor (bench/floor.py; same run)"
                + (f"; medians of {args.repeat} runs" if args.repeat > 1 else ""), rows, COLS)
    doc = {"rows": rows, "runs": runs}
    save_to("mirror", doc, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
