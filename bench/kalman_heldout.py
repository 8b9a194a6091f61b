"""Scheme B's filters on held-out simulated recordings: for every subject, the covariances tuned by
``exo tune kalman`` on one recording (seed 1) are run on another recording of the same subject
(another seed, never seen by the tuner), on the estimator's own core (``services.estimator.core.
Estimator.step`` on the recorded sensor samples, open loop: every variant sees the same samples), and
compared with the recording's ground truth (``exo/{arm}/truth``) and with their own innovations:

* the RMS of Γ̂ - Γ per joint (N·m) over the usable samples (armed, unflagged), after the first second;
* the NIS check of ``services.tune.kalman`` (fraction of 1 s windows inside the 95 % chi-square bounds,
  rest / moving NIS per dof, whiteness).

    .venv/bin/python bench/kalman_heldout.py --recordings S1=REC1,S2=REC2,S3=REC3 \\
        --variant "per_cuff tuned=tuned/{subject}_pc.toml" --variant "wrench tuned=tuned/{subject}_w.toml" \\
        [--out bench/results/kalman_heldout.json]

``{subject}`` in a snippet path is replaced by the subject. Two baselines are always run: the shipped
paper model and the shipped per_cuff model (the recording's config with only ``estimator.kalman.model``
changed). Prints a table per subject and writes JSON. A script, not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.common import save_to  # noqa: E402
from exo_ul8 import SENSORS  # noqa: E402
from exo_ul8.messages import SensorSample  # noqa: E402
from exo_ul8.model import ArmModel  # noqa: E402
from services.estimator.core import (  # noqa: E402
    Estimator,
    KalmanEstimator,
    kalman_args,
    kalman_imm,
    kalman_q_adapt,
    kalman_sensor_noise,
    kalman_wrench_order,
)
from services.tune import kalman as K  # noqa: E402
from services.tune.recording import contributions  # noqa: E402


def run_core(cfg, c) -> np.ndarray:
    """Γ̂ (N, 7) of scheme B for every recorded sample, on the live Estimator core."""
    est = Estimator(cfg.with_changes({"estimator.scheme": "B"}), ArmModel.load(c.arm))
    S = c.samples
    out = np.empty((len(S), 7))
    for k in range(len(S)):
        smp = SensorSample(arm=c.arm, seq=int(S.seq[k]), t_ns=int(S.t_ns[k]), q=S.q[k], dq=S.dq[k],
                           wrench={s: S.wrench[s][k] for s in SENSORS}, flags={s: int(S.flags[s][k]) for s in SENSORS})
        out[k] = est.step(smp).gamma
    return out


def nis_check(cfg, c) -> K.FilterCheck:
    model, (q, r_u, r_f, r_h, dt) = kalman_args(cfg)
    sl = c.slices()
    sig = kalman_sensor_noise(cfg)
    adapt = kalman_q_adapt(cfg)
    imm = kalman_imm(cfg)
    if model == "wrench":
        w = [c.wrench[s].reshape(-1, 18) for s in sl]
        r = np.concatenate([r_u, r_f, r_h])
        if imm is not None:  # the IMM bank: the mixture's innovation and covariance, on the core
            return K.check_filter_core(w, [c.jac[s] for s in sl], lambda: KalmanEstimator(
                q, r_u, r_f, r_h, dt, model="wrench", imm=imm), "wrench")
        if adapt is None:  # fixed Q: the steady-state filter (order 2: the constant-rate model)
            return K.check_filter(w, q, r, dt, "wrench", kalman_wrench_order(cfg))
        return K.check_filter_core(w, [c.jac[s] for s in sl], lambda: KalmanEstimator(
            q, r_u, r_f, r_h, dt, model="wrench", q_adapt=adapt), "wrench")
    z = [c.z[s] for s in sl]
    if sig is not None:
        return K.check_filter_core(z, [c.jac[s] for s in sl], lambda: KalmanEstimator(
            q, r_u, r_f, r_h, dt, model="per_cuff", sensor_noise=sig))
    return K.check_filter(z, q, np.concatenate([r_u, r_f, r_h]), dt, model)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--recordings", required=True, help="SUBJECT=REC.mcap,... (held-out recordings)")
    p.add_argument("--variant", action="append", default=[], help="NAME=SNIPPET.toml ({subject} is replaced)")
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "kalman_heldout.json"))
    a = p.parse_args(argv)
    out: dict = {"runs": []}
    rows = []
    for item in a.recordings.split(","):
        subject, rec = item.split("=", 1)
        c = contributions(rec)
        base = c.cfg
        variants = {"paper shipped": {"estimator.kalman.model": "paper"},
                    "per_cuff shipped": {"estimator.kalman.model": "per_cuff", "estimator.kalman.r_model": "diagonal"}}
        for v in a.variant:
            name, path = v.split("=", 1)
            snippet = tomllib.loads(Path(path.format(subject=subject)).read_text())["estimator"]["kalman"]
            variants[name] = {f"estimator.kalman.{k}": val for k, val in snippet.items()}
        usable = c.usable.copy()
        usable[: int(round(1.0 / c.dt))] = False
        assert c.z_true is not None, f"{rec}: no ground truth"
        usable &= np.isfinite(c.z_true).all(axis=1)
        for name, changes in variants.items():
            cfg = base.with_changes({"estimator.kalman.r_model": "diagonal", "estimator.kalman.q_adapt_tau_s": 0.0,
                                     "estimator.kalman.wrench_order": 1, "estimator.kalman.imm_modes": 0,
                                     **changes})
            g = run_core(cfg, c)
            err = g[usable] - c.z_true[usable]
            rms = np.sqrt(np.mean(err * err, axis=0))
            chk = nis_check(cfg, c)
            rows.append((subject, name, rms, chk))
            out["runs"].append({"subject": subject, "recording": rec, "variant": name, "rms_nm": rms.tolist(),
                                "check": chk.__dict__,
                                "changes": {k: np.asarray(v).tolist() for k, v in changes.items()}})
            print(f"{subject} {name}: done", file=sys.stderr, flush=True)
    print("| subject | scheme B | " + " | ".join(f"j{j + 1}" for j in range(7)) +
          " | mean | NIS windows inside | mean NIS / dof | rest / moving | per-channel inside | autocorr inside |")
    print("|---|---|" + "---|" * 13)
    for subject, name, rms, chk in rows:
        print(f"| {subject} | {name} | " + " | ".join(f"{x:.4f}" for x in rms) + f" | {rms.mean():.4f} | "
              f"{chk.nis_inside:.3f} of {chk.n_windows} | {chk.nis_mean_per_dof:.3f} | {chk.nis_rest:.3f} / "
              f"{chk.nis_moving:.3f} | {chk.nis_inside_channel:.3f} | {chk.white_inside:.3f} |")
    save_to("kalman_heldout", out, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
