"""Benchmark: time per control step of the estimator (schemes A and B) and of the reference core.

    .venv/bin/python bench/estimator.py [--steps N] [--batch B] [--out bench/results/estimator.json]
                                        [--baseline-tree DIR]

Per arm (right, left) it times one full estimator step, ``Estimator.step(SensorSample)``: the model's
``sensor_jacobians`` at the sample's pose, the three contributions J_s^T F_s, both schemes (the
service runs both every cycle so a switch is instantaneous), the comfort level and the
TorqueEstimate. Also the parts on their own, the reference step per scheme, and, as the baseline
measured in the same run, a plain filterpy ``KalmanFilter.predict() + update()`` of the same size
(7 states, 15 measurements). Each figure is the median over batches of ``--batch`` steps of the
per-step CPU time of the benchmark thread (``time.thread_time_ns``: on a shared machine, waiting for a
core is not counted). Prints a table (µs/step, ratio to the filterpy baseline) and writes JSON.
With ``--baseline-tree DIR`` (another checkout with its own ``.venv``, e.g. main) that tree's
``bench/estimator.py`` runs in the same session, before and after this one (its rows: the mean of
the two medians), and every row of this tree gets ``ratio_to_baseline_tree`` against the same row there.
This is a script, not a test: nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from exo_ul8 import SENSORS  # noqa: E402
from exo_ul8.config import load_config  # noqa: E402
from exo_ul8.messages import SensorSample  # noqa: E402
from services.estimator.core import (  # noqa: E402
    H_MEAS,
    Estimator,
    HyperGainEstimator,
    KalmanEstimator,
    _Comfort,
    sensor_contributions,
)
from services.reference.core import ReferenceGenerator  # noqa: E402

log = logging.getLogger(__name__)
GOAL_US = 10.0
N_INPUTS = 256  # distinct inputs cycled through (poses, wrenches, torques)


def time_batches(fn: Callable[[int], None], steps: int, batch: int) -> dict[str, float]:
    """Run ``fn(i)`` ``steps`` times in batches; per-step µs statistics over the batches."""
    for i in range(min(batch, 500)):  # warm-up
        fn(i)
    per_step = []
    done = 0
    while done < steps:
        n = min(batch, steps - done)
        t0 = time.thread_time_ns()  # CPU time of this thread: steadier than wall time on a shared machine
        for i in range(done, done + n):
            fn(i)
        per_step.append((time.thread_time_ns() - t0) / n / 1e3)
        done += n
    per_step.sort()
    return {"median_us": statistics.median(per_step), "min_us": per_step[0],
            "p90_us": per_step[min(len(per_step) - 1, int(0.9 * len(per_step)))], "batches": len(per_step)}


class _GeneralModel:
    """An ArmModel seen only through ``sensor_jacobians`` (so Estimator takes its general path)."""

    def __init__(self, model):
        self.sensor_jacobians = model.sensor_jacobians


def samples_for(arm: str, cfg, rng: np.random.Generator) -> list[SensorSample]:
    lo, hi = cfg["limits.q_min"], cfg["limits.q_max"]
    return [SensorSample(arm=arm, seq=i, t_ns=i * 10_000_000, q=rng.uniform(lo, hi), dq=np.zeros(7),
                         wrench={s: rng.normal(scale=(5, 5, 5, 0.3, 0.3, 0.3)) for s in SENSORS},
                         flags={s: 0 for s in SENSORS}) for i in range(N_INPUTS)]


def blas_info() -> dict:
    info: dict = {"OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"),
                  "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
                  "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS")}
    try:
        import threadpoolctl

        info["threadpoolctl"] = threadpoolctl.threadpool_info()
    except ImportError:
        info["threadpoolctl"] = "not installed"
    return info


def _run_baseline(tree: str, steps: int, batch: int) -> list[dict]:
    """The rows of ``tree``'s own bench/estimator.py, run now with its own venv."""
    import subprocess
    import tempfile

    base = Path(tree).resolve()
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "baseline.json"
        subprocess.run([str(base / ".venv" / "bin" / "python"), str(base / "bench" / "estimator.py"), "--steps",
                        str(steps), "--batch", str(batch), "--out", str(out)], check=True, cwd=base,
                       stdout=subprocess.DEVNULL)
        return json.loads(out.read_text())["results"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=20_000, help="timed steps per case (default 20000)")
    p.add_argument("--batch", type=int, default=1000, help="steps per batch; the median is over batches")
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "estimator.json"))
    p.add_argument("--baseline-tree", default=None, metavar="DIR",
                   help="also run DIR's bench/estimator.py (DIR/.venv) before and after, same session")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    steps, batch = max(1, args.steps), max(1, args.batch)

    from filterpy.kalman import KalmanFilter

    from exo_ul8.model import ArmModel

    blas = blas_info()
    print(f"python {platform.python_version()}, numpy {np.__version__}, cpus {os.cpu_count()}, "
          f"{platform.processor() or platform.machine()}")
    print(f"OPENBLAS_CORETYPE={blas['OPENBLAS_CORETYPE']!r}; threadpoolctl: "
          f"{blas['threadpoolctl'] if isinstance(blas['threadpoolctl'], str) else ''}")
    if not isinstance(blas["threadpoolctl"], str):
        for pool in blas["threadpoolctl"]:
            print(f"  {pool.get('internal_api')} {pool.get('version')} threads={pool.get('num_threads')} "
                  f"core={pool.get('architecture')}")

    baseline_runs = [_run_baseline(args.baseline_tree, steps, batch)] if args.baseline_tree else []
    rng = np.random.default_rng(0)
    dep = load_config(None)
    results: list[dict] = []

    # ---- baseline: plain filterpy, same size, same run
    cfg0 = dep.arm("right")
    kf = KalmanFilter(dim_x=7, dim_z=15)
    kf.F, kf.H = np.eye(7), H_MEAS.copy()
    kf.Q = cfg0.dt * np.diag(cfg0["estimator.kalman.q"])
    kf.R = np.diag(np.concatenate([cfg0["estimator.kalman.r_upper"], cfg0["estimator.kalman.r_forearm"],
                                   cfg0["estimator.kalman.r_handle"]]))
    kf.P = cfg0.dt * np.diag(cfg0["estimator.kalman.q"])
    zs = rng.normal(size=(N_INPUTS, 15))

    def filterpy_step(i: int) -> None:
        kf.predict()
        kf.update(zs[i % N_INPUTS])

    base = time_batches(filterpy_step, steps, batch)
    results.append({"case": "filterpy predict()+update() (7x15)", "arm": "-", "scheme": "B", **base})
    base_us = base["median_us"]

    for arm in ("right", "left"):
        cfg = dep.arm(arm)
        model = ArmModel.load(arm)
        samples = samples_for(arm, cfg, rng)
        for scheme in ("A", "B"):
            est = Estimator(cfg.with_changes({"estimator.scheme": scheme}), model)
            stats = time_batches(lambda i, est=est, samples=samples: est.step(samples[i % N_INPUTS]), steps, batch)
            results.append({"case": "estimator step (Jacobians+contrib+A+B+comfort+msg)", "arm": arm,
                            "scheme": scheme, **stats})
        # scheme B's opt-in models (docs/tuning.md), the same full step
        for label, changes in (("wrench", {}), ("wrench, adaptive Q", {"estimator.kalman.q_adapt_tau_s": 0.5}),
                               ("wrench, order 2", {"estimator.kalman.wrench_order": 2}),
                               ("wrench, IMM 10 modes", {"estimator.kalman.imm_modes": 10}),
                               ("wrench, IMM 10 modes + rate", {"estimator.kalman.imm_modes": 10,
                                                                "estimator.kalman.imm_rate_tau_s": 0.045,
                                                                "estimator.kalman.imm_rate_share": 0.6})):
            est = Estimator(cfg.with_changes({"estimator.scheme": "B", "estimator.kalman.model": "wrench",
                                              **changes}), model)
            stats = time_batches(lambda i, est=est, samples=samples: est.step(samples[i % N_INPUTS]), steps, batch)
            results.append({"case": f"  estimator step, scheme B {label}", "arm": arm, "scheme": "B", **stats})
        # same-run baseline: the general path (model.sensor_jacobians, as before the pinocchio fast path)
        est = Estimator(cfg, _GeneralModel(model))
        stats = time_batches(lambda i, est=est, samples=samples: est.step(samples[i % N_INPUTS]), steps, batch)
        results.append({"case": "  general path (model.sensor_jacobians)", "arm": arm,
                        "scheme": cfg["estimator.scheme"], **stats})
        # the parts
        qs = [s.q for s in samples]
        stats = time_batches(lambda i, model=model, qs=qs: model.sensor_jacobians(qs[i % N_INPUTS]), steps, batch)
        results.append({"case": "  model.sensor_jacobians", "arm": arm, "scheme": "-", **stats})
        Js = [model.sensor_jacobians(q) for q in qs]
        bufs = {s: np.empty(7) for s in SENSORS}
        stats = time_batches(lambda i, Js=Js, samples=samples, bufs=bufs: sensor_contributions(
            Js[i % N_INPUTS], samples[i % N_INPUTS].wrench, out=bufs), steps, batch)
        results.append({"case": "  sensor_contributions", "arm": arm, "scheme": "-", **stats})
        Cs = [np.stack([Js[i][s].T @ samples[i].wrench[s] for s in SENSORS]) for i in range(N_INPUTS)]
        hyper = HyperGainEstimator(cfg["estimator.hyper_gains.alpha"])
        stats = time_batches(lambda i, Cs=Cs, hyper=hyper: hyper.step(Cs[i % N_INPUTS]), steps, batch)
        results.append({"case": "  HyperGainEstimator.step (eq. 4)", "arm": arm, "scheme": "A", **stats})
        t0 = time.perf_counter()
        kal = KalmanEstimator(cfg["estimator.kalman.q"], cfg["estimator.kalman.r_upper"],
                              cfg["estimator.kalman.r_forearm"], cfg["estimator.kalman.r_handle"], cfg.dt)
        setup_ms = (time.perf_counter() - t0) * 1e3
        stats = time_batches(lambda i, Cs=Cs, kal=kal: kal.step(Cs[i % N_INPUTS]), steps, batch)
        results.append({"case": "  KalmanEstimator.step (eq. 14-17)", "arm": arm, "scheme": "B", **stats,
                        "schedule_steps": kal.schedule_length, "schedule_setup_ms": setup_ms})
        comfort = _Comfort(cfg["comfort.tau_max_pos"], cfg["comfort.tau_max_neg"])
        gs = [c.sum(axis=0) for c in Cs]
        stats = time_batches(lambda i, gs=gs, comfort=comfort: comfort(gs[i % N_INPUTS]), steps, batch)
        results.append({"case": "  comfort_level (eq. 6)", "arm": arm, "scheme": "-", **stats})
        # the reference step on its own
        q_mid = (cfg["limits.q_min"] + cfg["limits.q_max"]) / 2
        torques = [rng.normal(scale=3.0, size=7) for _ in range(N_INPUTS)]
        for scheme, output in (("A", "velocity"), ("B", "velocity"), ("B", "position")):
            gen = ReferenceGenerator(cfg.with_changes({"reference.scheme": scheme,
                                                       "reference.first_order.output": output}))
            gen.arm(q_mid)
            stats = time_batches(lambda i, gen=gen, torques=torques, q_mid=q_mid: gen.step(
                torques[i % N_INPUTS], q_mid),
                                 steps, batch)
            label = "reference step" + ("" if scheme == "A" else f" ({output})")
            results.append({"case": label, "arm": arm, "scheme": scheme, **stats})
        # worst case: every joint pushed against its upper limit, so the braking bound is evaluated
        gen = ReferenceGenerator(cfg.with_changes({"reference.scheme": "A"}))
        gen.arm(cfg["limits.q_max"] - 0.01)
        push = np.full(7, 5.0)
        stats = time_batches(lambda i, gen=gen, push=push, q_mid=q_mid: gen.step(push, q_mid), steps, batch)
        results.append({"case": "reference step at the limits (braking bound active)", "arm": arm,
                        "scheme": "A", **stats})

    for r in results:
        r["ratio_to_filterpy"] = r["median_us"] / base_us
    baseline_rows: dict[tuple, list[float]] = {}
    if args.baseline_tree:
        baseline_runs.append(_run_baseline(args.baseline_tree, steps, batch))
        for run in baseline_runs:
            for b in run:
                baseline_rows.setdefault((b["case"], b["arm"], b["scheme"]), []).append(b["median_us"])
        for r in results:
            vals = baseline_rows.get((r["case"], r["arm"], r["scheme"]))
            if vals:
                r["baseline_tree_us"] = sum(vals) / len(vals)
                r["ratio_to_baseline_tree"] = r["median_us"] / r["baseline_tree_us"]

    print()
    print(f"{'case':<54} {'arm':<6} {'sch':<4} {'median µs':>10} {'p90 µs':>8} {'min µs':>8} {'/filterpy':>10}"
          f"{' baseline µs  /baseline' if args.baseline_tree else ''}")
    print("-" * (104 + (24 if args.baseline_tree else 0)))
    for r in results:
        flag = ""
        if r["case"].startswith("estimator step"):
            flag = "  ok" if r["median_us"] <= GOAL_US else f"  > goal {GOAL_US:g}"
        extra = ""
        if "baseline_tree_us" in r:
            extra = f" {r['baseline_tree_us']:>11.2f} {r['ratio_to_baseline_tree']:>10.2f}"
        print(f"{r['case']:<54} {r['arm']:<6} {r['scheme']:<4} {r['median_us']:>10.2f} {r['p90_us']:>8.2f} "
              f"{r['min_us']:>8.2f} {r['ratio_to_filterpy']:>10.2f}{extra}{flag}")
    kal_rows = [r for r in results if "schedule_steps" in r]
    for r in kal_rows:
        print(f"Kalman gain schedule ({r['arm']}): {r['schedule_steps']} steps precomputed in "
              f"{r['schedule_setup_ms']:.1f} ms at construction")

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "goal_us_per_arm_step": GOAL_US,
        "steps_per_case": steps,
        "batch": batch,
        "meta": {"python": platform.python_version(), "numpy": np.__version__,
                 "filterpy": getattr(sys.modules.get("filterpy"), "__version__", None),
                 "platform": platform.platform(), "cpus": os.cpu_count(), "blas": blas,
                 "loop_rate_hz": cfg0["loop.rate_hz"]},
        "results": results,
        "baseline_tree": args.baseline_tree,
        "baseline_runs": baseline_runs,
    }
    out.write_text(json.dumps(doc, indent=2, default=str))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
