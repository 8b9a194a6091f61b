"""``exo tune hyper``: fit scheme A's hyper gains (eq. 4, ``estimator.hyper_gains.alpha`` 7x3) and,
with ``--pd`` (the default), scheme A's PD admittance (eq. 18: ``reference.pd.kp``, ``kd``,
``filter_hz``) in the in-process closed loop (:func:`exo_sim.offline.run_offline`: simulated arm +
person -> estimator core -> reference core, no Zenoh) on the simulated subjects.

Objective: the mean power exchange of Table III (sum over the three cuffs of mean |F·v|), as the ratio
to the shipped gains on the same subject, averaged over the training subjects (so every subject
weighs the same). Constraints, each against the shipped gains on the same subject, seed and targets
(common random numbers: every candidate meets the same simulated person, the same motor noise and
sensor noise, so a difference between candidates is the gains' and not the draw's):

* the safety limits are never hit: no cycle in hold (a wrench above ``safety.max_wrench_*``, a
  saturated sensor or a tracking error latches hold) and no cycle in which the reference generator's
  position / velocity / acceleration limiter clipped a joint;
* every target touched (during the search: no fewer than the shipped gains touch in the short block);
* task-space error (Table II, RMS) at most ``1 + error_margin`` (10 %) times the shipped one;
* median joint jerk not above the shipped one.

During the search the error and jerk bounds are tightened by ``search_margin`` (default 0.05: error
<= 1.05 x, jerk <= 0.95 x) so that the gains keep some room on a subject they were not fitted to.
A candidate that hits a safety limit or misses a target is rejected (objective 10 + violations); one
that breaks the error or jerk bound is penalised in proportion to the excess (so the search can walk
back into the feasible set). Every candidate's figures and verdict are kept (``history``).

Parameters (log factors on the shipped gains, 8 with ``--pd``, 6 without; inside the trust region
:data:`BOUNDS`: at most 2x or 1/2 the shipped admittance of a joint group, since a larger change of the
feel is a design decision and the first run, unbounded, drove S3's elbow into its limit at 3.2x): the mixing of the
contributions of rows j1-j3 (forearm : upper, handle : upper) and of rows j4-j5 (handle : forearm),
rows kept summing to the shipped row sum so that Γ̂ stays a torque estimate (comfort, eq. 6); the
admittance of the joint groups j1-j3, j4-j5, j6-j7 (with ``--pd`` a factor on ``kp``, without on the
rows of alpha: eq. 18 is linear in Γ̂); with ``--pd`` one common factor on ``kd`` and one on the
filter frequency. Rows within a group share their mixing (16 moves of two subjects cannot identify 15
free weights; the shipped table has the same structure).

Search: Nelder-Mead (``scipy.optimize.minimize``; scipy is already a dependency) from the shipped gains
with an initial simplex of step ``step`` in log space, oriented by a random rotation drawn from
``--seed`` (the simulated person's seed is derived from the same seed), at most ``budget`` candidates.
Deterministic given the seed. Every evaluation is written to the state file (JSON) at once, so an
interrupted run resumes where it stopped (the search is replayed from the seed, evaluated candidates
are looked up). Training evaluations use short blocks (``targets``, ``settle_s``); the best feasible
candidate and the shipped gains are then validated on the held-out subject with all 8 targets and
the full settle time, on ``repeats`` seeds the search never saw, paired per seed, each figure as a
mean with its 95 % Student-t interval.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from exo_ul8.config import ArmConfig, load_config
from exo_ul8.errors import ExoError
from services.estimator.core import REACH_MASK

#: the protocol's settle time after each 3 s move (s), exo_sim.offline.run_offline's default
FULL_SETTLE_S = 2.0
#: held-out seeds are ``seed + HOLDOUT_SEED_OFFSET + k``: never a training seed
HOLDOUT_SEED_OFFSET = 1000
REJECTED = 10.0


@dataclass(frozen=True)
class Evaluation:
    """Closed-loop figures of one gain set on one subject."""

    power_mw: float            #: sum over cuffs of mean |F·v| (mW)
    power_per_sensor_mw: dict
    task_error_m: float        #: RMS distance to the cued straight segments
    touched: int
    n_moves: int
    jerk_median: float         #: mean over joints of median |d³q/dt³| (rad/s³)
    n_hold: int                #: cycles in hold (a safety limit latched hold)
    n_limited: int = 0         #: cycles in which the reference limiter clipped a joint
    max_force_n: float = 0.0   #: largest cuff force (N), against safety.max_wrench_force
    limit_margin_deg: float = math.nan  #: closest approach of q_ref to a joint limit (deg)
    n_wrench: int = 0          #: cycles with a sensor's wrench above safety.max_wrench_force / _torque
    #: cycles in which the soft joint limit (reference.soft_limit_margin) slowed a joint: reported, not
    #: a violation (it is the controller's own range end, in front of the safety limiter)
    n_soft_limited: int = 0
    #: the largest per-cycle change of dq_ref as a fraction of the limiter's bound ddq_max Δt, over cycles
    #: and joints (1 = the acceleration limiter clips): how much of the acceleration limit the gains use
    accel_peak: float = 0.0

    @property
    def all_touched(self) -> bool:
        return self.touched == self.n_moves

    @property
    def limit_hits(self) -> dict[str, int]:
        """Cycles in which a safety limit acted: ``hold`` (the reference latched hold), ``limiter`` (the
        reference generator's position / velocity / acceleration limiter clipped a joint), ``wrench``
        (a measured wrench above the safety limit)."""
        return {"hold": self.n_hold, "limiter": self.n_limited, "wrench": self.n_wrench}

    @property
    def hit_any_limit(self) -> bool:
        return any(v > 0 for v in self.limit_hits.values())


@dataclass(frozen=True)
class Gains:
    """What the search varies: ``alpha`` (7, 3) and scheme A's PD (eq. 18): ``kp`` (7,) rad/s/(N·m),
    ``kd`` (7,) rad/(N·m), ``filter_hz``."""

    alpha: np.ndarray
    kd: np.ndarray
    filter_hz: float
    kp: np.ndarray | None = None

    def changes(self) -> dict:
        d = {"estimator.hyper_gains.alpha": np.asarray(self.alpha).tolist(),
             "reference.pd.kd": np.asarray(self.kd).tolist(), "reference.pd.filter_hz": float(self.filter_hz)}
        if self.kp is not None:
            d["reference.pd.kp"] = np.asarray(self.kp).tolist()
        return d

    def key(self) -> list:
        kp = None if self.kp is None else np.round(self.kp, 9).tolist()
        return [np.round(self.alpha, 9).tolist(), np.round(self.kd, 12).tolist(), round(self.filter_hz, 9), kp]


def evaluate(cfg: ArmConfig, gains: Gains, subject: str, targets: list[int], seed: int,
             arm: str = "right", settle_s: float = FULL_SETTLE_S) -> Evaluation:
    """Run the protocol (scheme A) with ``gains`` and measure it."""
    from exo_analysis.metrics import point_segment_distance
    from exo_sim.offline import run_offline
    from exo_ul8.model import ArmModel
    from exo_ul8.protocol import target_positions

    c = cfg.with_changes(gains.changes())
    out = run_offline(c, arm, subject, targets=targets, scheme="A", seed=seed, settle_s=settle_s)
    model = ArmModel.load(arm)
    margin = float(np.degrees(min(np.min(out["q_ref"] - model.q_min), np.min(model.q_max - out["q_ref"]))))
    pos = target_positions(arm)
    d2 = []
    for si, (a, b) in enumerate(zip(out["seg_from"], out["seg_to"], strict=True)):
        m = out["segment"] == si
        d2.append(point_segment_distance(out["tip"][m], pos[a], pos[b]) ** 2)
    err = float(np.sqrt(np.concatenate(d2).mean()))
    jerk = np.abs(np.diff(out["q"], 3, axis=0)) / cfg.dt ** 3
    f_max, t_max = float(cfg["safety.max_wrench_force"]), float(cfg["safety.max_wrench_torque"])
    over = np.zeros(len(out["t_s"]), dtype=bool)
    for w in out["wrench"].values():
        over |= (np.linalg.norm(w[:, :3], axis=1) > f_max) | (np.linalg.norm(w[:, 3:], axis=1) > t_max)
    dv_max = np.asarray(cfg["limits.ddq_max"], dtype=float) * cfg.dt
    accel = np.abs(np.diff(out["dq_ref"], axis=0)) / dv_max
    return Evaluation(
        power_mw=float(sum(out["mean_power_W"].values()) * 1e3),
        power_per_sensor_mw={s: float(v * 1e3) for s, v in out["mean_power_W"].items()},
        task_error_m=err, touched=int(np.isfinite(out["touch_time_s"]).sum()), n_moves=len(out["touch_time_s"]),
        jerk_median=float(np.mean(np.median(jerk, axis=0))), n_hold=int(out["n_hold"]),
        n_limited=int(out.get("n_limited", 0)), max_force_n=float(max(out["max_force_N"].values())),
        limit_margin_deg=margin, n_wrench=int(over.sum()), n_soft_limited=int(out.get("n_soft_limited", 0)),
        accel_peak=float(accel.max()) if accel.size else 0.0)


def violations(e: Evaluation, ref: Evaluation, error_margin: float = 0.10,
               jerk_margin: float = 0.0, accel_ratio_max: float | None = None) -> list[str]:
    """Every constraint of the module docstring that ``e`` breaks against ``ref`` (empty: feasible);
    ``accel_ratio_max`` (the search only): the acceleration headroom bound on ``accel_peak``."""
    out = []
    if e.n_hold > 0:
        out.append(f"{e.n_hold} cycles in hold (a safety limit was hit)")
    if e.n_limited > 0:
        out.append(f"{e.n_limited} cycles with a reference limit clipping")
    if e.n_wrench > 0:
        out.append(f"{e.n_wrench} cycles with a wrench above the safety limit")
    if e.touched < ref.touched:
        out.append(f"{e.n_moves - e.touched} target(s) not touched (shipped: {ref.n_moves - ref.touched})")
    if e.task_error_m > (1.0 + error_margin) * ref.task_error_m:
        out.append(f"task error {e.task_error_m * 1e3:.1f} mm > {1 + error_margin:.2f} x "
                   f"{ref.task_error_m * 1e3:.1f}")
    if e.jerk_median > (1.0 - jerk_margin) * ref.jerk_median:
        out.append(f"jerk {e.jerk_median:.3g} > {1 - jerk_margin:.2f} x shipped {ref.jerk_median:.3g}")
    if accel_ratio_max is not None and e.accel_peak > accel_ratio_max * ref.accel_peak:
        out.append(f"peak acceleration {e.accel_peak:.3f} of ddq_max > {accel_ratio_max:.2f} x shipped "
                   f"{ref.accel_peak:.3f}")
    return out


def feasible(e: Evaluation, ref: Evaluation, error_margin: float = 0.10) -> tuple[bool, str]:
    """The constraints of the module docstring at their nominal bounds; (ok, the first reason why not)."""
    v = violations(e, ref, error_margin)
    return (not v), (v[0] if v else "")


def _key(gains: Gains, subject: str, targets: list[int], seed: int, settle_s: float) -> str:
    return hashlib.sha1(json.dumps([gains.key(), subject, targets, seed, settle_s]).encode()).hexdigest()[:16]


class State:
    """Resumable cache of evaluations (JSON file; written after every evaluation)."""

    def __init__(self, path: Path | None, meta: dict):
        self.path, self.meta = path, meta
        self.evals: dict[str, dict] = {}
        if path is not None and path.is_file():
            d = json.loads(path.read_text())
            if d.get("meta") != meta:
                raise ExoError(f"state file {str(path)!r} belongs to another run ({d.get('meta')}); "
                               f"remove it or pass another --state")
            self.evals = d.get("evals", {})

    def get(self, key: str) -> Evaluation | None:
        d = self.evals.get(key)
        return Evaluation(**d) if d is not None else None

    def put(self, key: str, e: Evaluation) -> None:
        self.evals[key] = asdict(e)
        if self.path is not None:
            tmp = self.path.with_suffix(self.path.suffix + ".tmp")
            tmp.write_text(json.dumps({"meta": self.meta, "evals": self.evals}))
            tmp.replace(self.path)


#: joint groups that share a mixing of the sensor contributions and an admittance factor
GROUPS = ((0, 1, 2), (3, 4), (5, 6))
#: trust region (log factors on the shipped gains): mixing e^-2..e^2, admittance per group 1/2..2,
#: kd down freely (e^-5) and up to 2x, filter frequency 1/3..3x
BOUNDS = {"mix": (-2.0, 2.0), "admittance": (-math.log(2.0), math.log(2.0)), "kd": (-5.0, math.log(2.0)),
          "filter_hz": (-math.log(3.0), math.log(3.0))}


@dataclass(frozen=True)
class Space:
    """Parameter vector x (log factors, 0 = the shipped gains) -> :class:`Gains` (module docstring)."""

    g0: Gains
    pd: bool = True

    @property
    def names(self) -> list[str]:
        n = ["mix j1-3 forearm:upper", "mix j1-3 handle:upper", "mix j4-5 handle:forearm",
             "admittance j1-3", "admittance j4-5", "admittance j6-7"]
        return n + (["kd", "filter_hz"] if self.pd else [])

    @property
    def dim(self) -> int:
        return len(self.names)

    def clip(self, x: np.ndarray) -> np.ndarray:
        """``x`` moved into the trust region :data:`BOUNDS` (the point :meth:`gains` really uses)."""
        b = [BOUNDS["mix"]] * 3 + [BOUNDS["admittance"]] * 3 + ([BOUNDS["kd"], BOUNDS["filter_hz"]] if self.pd else [])
        return np.array([float(np.clip(v, lo, hi)) for v, (lo, hi) in zip(np.asarray(x, dtype=float), b, strict=True)])

    def gains(self, x: np.ndarray) -> Gains:
        x = np.asarray(x, dtype=float)
        a0 = np.asarray(self.g0.alpha, dtype=float)
        mask = REACH_MASK & (a0 > 0)
        mix = np.zeros((7, 3))
        mix[0:3, 1], mix[0:3, 2], mix[3:5, 2] = x[0], x[1], x[2]
        a = np.where(mask, a0 * np.exp(np.clip(mix, *BOUNDS["mix"])), 0.0)
        s0, s = a0.sum(axis=1), a.sum(axis=1)
        a = a * np.where(s > 0, s0 / np.where(s > 0, s, 1.0), 0.0)[:, None]
        scale = np.ones(7)
        for gi, js in enumerate(GROUPS):
            scale[list(js)] = math.exp(float(np.clip(x[3 + gi], *BOUNDS["admittance"])))
        kp0 = np.asarray(self.g0.kp, dtype=float)
        if not self.pd:
            return Gains(np.clip(a * scale[:, None], 0.0, 10.0), self.g0.kd, self.g0.filter_hz, kp0)
        kd = np.clip(self.g0.kd * math.exp(float(np.clip(x[6], *BOUNDS["kd"]))), 0.0, 10.0)
        fh = float(np.clip(self.g0.filter_hz * math.exp(float(np.clip(x[7], *BOUNDS["filter_hz"]))), 0.01, 1000.0))
        return Gains(np.clip(a, 0.0, 10.0), kd, fh, np.clip(kp0 * scale, 0.0, 100.0))


@dataclass
class Candidate:
    """One evaluated point of the search: its gains' figures per training subject and verdict."""

    index: int
    x: list[float]
    objective: float                 #: mean power ratio + penalties (REJECTED + n for a rejection)
    power_ratio: float               #: mean over training subjects of power / shipped power
    feasible: bool                   #: within the search bounds on every training subject
    why: str                         #: the violated constraints ("" if feasible)
    per_subject: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else math.inf


def _accel_ratio(e: Evaluation, ref: Evaluation) -> float:
    """``e``'s peak acceleration over ``ref``'s (1 when both are 0: a run that never accelerated)."""
    return 1.0 if e.accel_peak == 0.0 and ref.accel_peak == 0.0 else _ratio(e.accel_peak, ref.accel_peak)


def _stat(values: list[float]) -> dict:
    from exo_analysis.repeats import mean_ci

    s = mean_ci(values)
    return {"mean": s.mean, "lo": s.lo, "hi": s.hi, "n": s.n, "min": float(np.min(values)),
            "max": float(np.max(values))}


#: the search's acceleration headroom: a candidate may use at most this multiple of the shipped gains'
#: peak acceleration (``Evaluation.accel_peak``, the fraction of ``limits.ddq_max``) on every training
#: subject and seed. The training subjects stay below half the limit with any gains of the trust
#: region, so "no limiter cycle" never bound there, while the best unbounded candidate drove a harder
#: pushing held-out subject into the acceleration limit (stop 19, docs/tuning.md); None = no bound
ACCEL_RATIO_MAX: float | None = 1.0

#: back-off factors along the line from the shipped gains (0) to the best candidate (1): if the best
#: candidate breaks a validation constraint on the held-out seeds (a safety limit acting, the mean error
#: or jerk ratio, a target missed), the validation tries these in turn
BACKOFF = (1.0, 0.75, 0.5, 0.25, 0.0)


def _hits_per_seed(seeds: list[int], evals: list[Evaluation]) -> list[dict]:
    return [{"seed": sd, **e.limit_hits, "soft": e.n_soft_limited} for sd, e in zip(seeds, evals, strict=True)]


def _held_out_why(pairs: list[tuple[Evaluation, Evaluation]], error_margin: float) -> list[str]:
    """The validation's constraints that the (shipped, tuned) pairs of the held-out seeds break: the mean
    task-error ratio, the mean jerk ratio, every target touched, no safety limit acting (empty: within)."""
    why = []
    er = float(np.mean([t.task_error_m / s.task_error_m for s, t in pairs]))
    jr = float(np.mean([t.jerk_median / s.jerk_median for s, t in pairs]))
    if not er <= 1.0 + error_margin:
        why.append(f"mean task error ratio {er:.3f} > {1 + error_margin:.2f}")
    if not jr <= 1.0:
        why.append(f"mean jerk ratio {jr:.3f} > 1")
    if sum(t.touched for _, t in pairs) < sum(t.n_moves for _, t in pairs):
        why.append("not every target touched")
    if any(t.hit_any_limit for _, t in pairs):
        why.append("a safety limit acted on a held-out seed")
    return why


def _config_fingerprint(cfg: ArmConfig) -> str:
    """sha256 of the config the closed loop runs with (every key): a state file of a run with another
    config (limits, soft margin, the subjects' simulation, ...) is refused, not silently reused."""
    return hashlib.sha256(json.dumps(cfg.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


def fit_hyper(cfg: ArmConfig, train: list[str], holdout: str, *, seed: int = 1, budget: int = 60,
              targets: list[int] | None = None, settle_s: float = 1.5,
              holdout_targets: list[int] | None = None, repeats: int = 5, train_seeds: int = 1,
              state_path: Path | None = None, progress: Callable[[int, int], None] | None = None,
              error_margin: float = 0.10, search_margin: float = 0.05, pd: bool = True,
              step: float = 0.4, accel_ratio_max: float | None = ACCEL_RATIO_MAX) -> dict:
    """The search and the held-out validation of the module docstring; returns a dict with the best
    gains, every candidate (``history``) and the held-out figures (``validation``).

    Training runs every subject on ``train_seeds`` seeds (``seed``, ``seed + 1``, ...); a candidate
    that makes any safety limit act (:attr:`Evaluation.limit_hits`: hold, limiter, wrench) on any
    training subject and seed is infeasible. The validation reports the limit hits per held-out seed;
    if the best candidate hits one, or breaks the validation's error, jerk or target bound, it backs off
    along the line to the shipped gains (:data:`BACKOFF`) until every constraint holds on the held-out
    seeds, and says so (``validation["backoff"]``, each factor with its broken constraints)."""
    from scipy.optimize import minimize

    targets = [2, 5, 7] if targets is None else list(targets)
    holdout_targets = list(range(1, 9)) if holdout_targets is None else list(holdout_targets)
    if budget < 1:
        raise ExoError(f"--budget {budget}: at least one candidate is needed")
    if repeats < 1:
        raise ExoError(f"--repeats {repeats}: at least one held-out seed is needed")
    if train_seeds < 1:
        raise ExoError(f"--train-seeds {train_seeds}: at least one training seed is needed")
    g0 = Gains(np.asarray(cfg["estimator.hyper_gains.alpha"], dtype=float),
               np.asarray(cfg["reference.pd.kd"], dtype=float), float(cfg["reference.pd.filter_hz"]),
               np.asarray(cfg["reference.pd.kp"], dtype=float))
    space = Space(g0, pd)
    meta = {"train": train, "holdout": holdout, "seed": seed, "budget": budget, "targets": targets,
            "settle_s": settle_s, "holdout_targets": holdout_targets, "repeats": repeats, "start": g0.key(),
            "pd": pd, "step": step, "error_margin": error_margin, "search_margin": search_margin,
            "config": _config_fingerprint(cfg), "accel_ratio_max": accel_ratio_max}
    if train_seeds != 1:  # (a state file of a one-seed run stays valid)
        meta["train_seeds"] = train_seeds
    state = State(state_path, meta)
    tr_seeds = [seed + k for k in range(train_seeds)]
    ho_seeds = [seed + HOLDOUT_SEED_OFFSET + k for k in range(repeats)]
    n_train = len(train) * len(tr_seeds)
    n_total = [n_train * (1 + budget) + 2 * repeats]
    done = [0]
    t_start = time.monotonic()

    def ev(g: Gains, subject: str, tg: list[int], sd: int, settle: float) -> Evaluation:
        k = _key(g, subject, tg, sd, settle)
        e = state.get(k)
        if e is None:
            e = evaluate(cfg, g, subject, tg, sd, settle_s=settle)
            state.put(k, e)
        done[0] += 1
        if progress is not None:
            progress(done[0], n_total[0])
        return e

    refs = {(s, sd): ev(g0, s, targets, sd, settle_s) for s in train for sd in tr_seeds}
    history: list[Candidate] = []
    cache: dict[str, Candidate] = {}

    def objective(x: np.ndarray) -> float:
        g = space.gains(x)
        ck = json.dumps(g.key())
        if ck in cache:  # Nelder-Mead may ask for the same point twice
            return cache[ck].objective
        if len(history) >= budget:
            return REJECTED * 10
        per, ratios, pen, why, rejected = {}, [], 0.0, [], 0
        for s in train:
            rows = []
            for sd in tr_seeds:
                e, r = ev(g, s, targets, sd, settle_s), refs[(s, sd)]
                v = violations(e, r, error_margin - search_margin, search_margin, accel_ratio_max)
                pr, er, jr = _ratio(e.power_mw, r.power_mw), _ratio(e.task_error_m, r.task_error_m), \
                    _ratio(e.jerk_median, r.jerk_median)
                ar = _accel_ratio(e, r)
                rows.append({"seed": sd, "power_mw": e.power_mw, "power_ratio": pr, "error_ratio": er,
                             "jerk_ratio": jr, "accel_ratio": ar, "touched": f"{e.touched}/{e.n_moves}",
                             **e.limit_hits})
                ratios.append(pr)
                # any safety limit acting on any training seed, or a target missed: infeasible
                rejected += int(e.hit_any_limit) + int(e.touched < r.touched)
                pen += 20.0 * max(0.0, er - (1.0 + error_margin - search_margin))
                pen += 5.0 * max(0.0, jr - (1.0 - search_margin))
                if accel_ratio_max is not None:
                    pen += 20.0 * max(0.0, ar - accel_ratio_max)
                tag = s if len(tr_seeds) == 1 else f"{s} seed {sd}"
                why += [f"{tag}: {w}" for w in v]
            per[s] = {"power_mw": float(np.mean([r["power_mw"] for r in rows])),
                      "power_ratio": float(np.mean([r["power_ratio"] for r in rows])),
                      "error_ratio": float(np.max([r["error_ratio"] for r in rows])),
                      "jerk_ratio": float(np.max([r["jerk_ratio"] for r in rows])),
                      "accel_ratio": float(np.max([r["accel_ratio"] for r in rows])),
                      "touched": ", ".join(r["touched"] for r in rows),
                      "n_hold": sum(r["hold"] for r in rows), "n_limited": sum(r["limiter"] for r in rows),
                      "n_wrench": sum(r["wrench"] for r in rows), "per_seed": rows}
        p = float(np.mean(ratios))
        obj = REJECTED + rejected if rejected else p + pen
        c = Candidate(len(history), [round(float(v), 6) for v in x], obj, p, not why, "; ".join(why), per)
        history.append(c)
        cache[ck] = c
        return obj

    dim = space.dim
    x0 = np.zeros(dim)
    rng = np.random.default_rng(seed)
    rot, _ = np.linalg.qr(rng.standard_normal((dim, dim)))
    simplex = np.vstack([x0, x0 + step * rot.T])
    objective(x0)  # the shipped gains are candidate 0 (outside the tightened jerk bound by construction)
    minimize(objective, x0, method="Nelder-Mead",
             options={"initial_simplex": simplex, "maxfev": budget + dim + 1, "xatol": 0.01, "fatol": 1e-3})
    n_total[0] = n_train * (1 + len(history)) + 2 * repeats
    feas = [c for c in history if c.feasible]
    # no candidate within the tightened bounds: the shipped gains (candidate 0) are the answer
    best_c = min(feas, key=lambda c: c.power_ratio) if feas else history[0]
    x_best = space.clip(np.array(best_c.x))  # back off from the gains really used, inside the trust region
    # validation on the held-out subject: all targets, full settle, seeds the search never saw
    shipped = [ev(g0, holdout, holdout_targets, sd, FULL_SETTLE_S) for sd in ho_seeds]
    backoff: list[dict] = []
    factors = BACKOFF if np.any(x_best != 0) else (0.0,)
    for i, f in enumerate(factors):
        best = space.gains(f * x_best)
        tuned = shipped if f == 0.0 else [ev(best, holdout, holdout_targets, sd, FULL_SETTLE_S) for sd in ho_seeds]
        hits = _hits_per_seed(ho_seeds, tuned)
        n_hits = sum(h["hold"] + h["limiter"] + h["wrench"] for h in hits)
        broken = _held_out_why(list(zip(shipped, tuned, strict=True)), error_margin)
        backoff.append({"factor": f, "limit_hits_per_seed": hits, "limit_hit_cycles": n_hits, "why": broken,
                        "power_change_mean": float(np.mean([t.power_mw / s.power_mw - 1.0
                                                            for s, t in zip(shipped, tuned, strict=True)]))})
        if not broken:  # within every validation constraint (safety limits, error, jerk, targets)
            break
        if i + 1 < len(factors) and factors[i + 1] != 0.0:
            n_total[0] += repeats
    factor = backoff[-1]["factor"]
    pairs = list(zip(shipped, tuned, strict=True))
    validation = {
        "seeds": ho_seeds,
        "power_change": _stat([t.power_mw / s.power_mw - 1.0 for s, t in pairs]),
        "error_ratio": _stat([t.task_error_m / s.task_error_m for s, t in pairs]),
        "jerk_ratio": _stat([t.jerk_median / s.jerk_median for s, t in pairs]),
        "accel_ratio": _stat([_accel_ratio(t, s) for s, t in pairs]),
        "accel_peak_shipped": max(s.accel_peak for s, _ in pairs),
        "accel_peak_tuned": max(t.accel_peak for _, t in pairs),
        "shipped_power_mw": _stat([s.power_mw for s, _ in pairs]),
        "tuned_power_mw": _stat([t.power_mw for _, t in pairs]),
        "shipped_error_mm": _stat([s.task_error_m * 1e3 for s, _ in pairs]),
        "tuned_error_mm": _stat([t.task_error_m * 1e3 for _, t in pairs]),
        "per_sensor_shipped_mw": {k: float(np.mean([s.power_per_sensor_mw[k] for s, _ in pairs]))
                                  for k in pairs[0][0].power_per_sensor_mw},
        "per_sensor_tuned_mw": {k: float(np.mean([t.power_per_sensor_mw[k] for _, t in pairs]))
                                for k in pairs[0][1].power_per_sensor_mw},
        "touched_shipped": [sum(s.touched for s, _ in pairs), sum(s.n_moves for s, _ in pairs)],
        "touched_tuned": [sum(t.touched for _, t in pairs), sum(t.n_moves for _, t in pairs)],
        "hold_cycles_tuned": sum(t.n_hold for _, t in pairs),
        "limited_cycles_tuned": sum(t.n_limited for _, t in pairs),
        "wrench_cycles_tuned": sum(t.n_wrench for _, t in pairs),
        "limit_hits_per_seed_tuned": _hits_per_seed(ho_seeds, [t for _, t in pairs]),
        "limit_hits_per_seed_shipped": _hits_per_seed(ho_seeds, [s for s, _ in pairs]),
        "best_hit_limits": backoff[0]["limit_hit_cycles"] > 0 and backoff[0]["factor"] == 1.0,
        #: the best candidate broke a validation constraint (a safety limit, or the error, jerk or target
        #: bound) on the held-out seeds, so the output was backed off toward the shipped gains
        "backed_off": backoff[0]["factor"] == 1.0 and bool(backoff[0]["why"]),
        "backoff": backoff,
        "backoff_factor": factor,
        "max_force_n_tuned": max(t.max_force_n for _, t in pairs),
        "max_force_n_shipped": max(s.max_force_n for s, _ in pairs),
        "limit_margin_deg_tuned": min(t.limit_margin_deg for _, t in pairs),
        "limit_margin_deg_shipped": min(s.limit_margin_deg for s, _ in pairs),
        "limited_cycles_shipped": sum(s.n_limited for s, _ in pairs),
        "pairs": [{"seed": sd, "shipped": asdict(s), "tuned": asdict(t)} for sd, (s, t) in zip(ho_seeds, pairs,
                                                                                              strict=True)],
    }
    pc = validation["power_change"]
    # the output's pairs are the last back-off factor's: its broken constraints are the output's
    why = [w + (" even with the shipped gains" if factor == 0.0 and w.startswith("a safety limit") else "")
           for w in backoff[-1]["why"]]
    validation["within_constraints"] = not why
    validation["why"] = "; ".join(why)
    validation["goal_met"] = bool(not why and math.isfinite(pc["hi"]) and pc["hi"] <= -0.20) or \
        bool(not why and repeats == 1 and pc["mean"] <= -0.20)
    return {"gains": best, "gains_shipped": g0, "space": space.names, "best": best_c.to_dict(),
            "x": (factor * x_best).tolist(), "train_seeds": tr_seeds,
            "train_power_ratio": best_c.power_ratio, "holdout": holdout, "validation": validation,
            "history": [c.to_dict() for c in history], "n_candidates": len(history),
            "n_feasible": len(feas), "n_evaluations": done[0], "wall_s": time.monotonic() - t_start}


def toml_snippet(g: Gains, note: str, pd: bool = True) -> str:
    rows = ",\n".join("  [" + ", ".join(f"{x:.4g}" for x in r) + "]" for r in np.asarray(g.alpha))
    out = f"# {note}\n[estimator.hyper_gains]\nalpha = [\n{rows},\n]\n"
    if pd:
        kp = "" if g.kp is None else "kp = [" + ", ".join(f"{x:.4g}" for x in g.kp) + "]\n"
        out += ("\n[reference.pd]\n" + kp + "kd = [" + ", ".join(f"{x:.4g}" for x in g.kd) + "]\n"
                f"filter_hz = {g.filter_hz:.4g}\n")
    return out


def _ints(s: str, flag: str) -> list[int]:
    try:
        out = [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise ExoError(f"{flag} {s!r}: expected target numbers like 2,5,7") from None
    bad = [i for i in out if not 1 <= i <= 8]
    if not out or bad:
        raise ExoError(f"{flag} {s!r}: target numbers are 1..8")
    return out


def add_hyper_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="TOML config (default: deploy/config/default.toml if present)")
    p.add_argument("--subjects", default="S1,S2", help="training subjects (default S1,S2)")
    p.add_argument("--holdout", default="S3", help="held-out subject for the validation (default S3)")
    p.add_argument("--out", default=None, help="write the TOML snippet here")
    p.add_argument("--seed", type=int, default=1, help="search and simulated-person seed (default 1)")
    p.add_argument("--budget", type=int, default=60, help="most candidates the search evaluates (default 60)")
    p.add_argument("--targets", default="2,5,7", help="targets of a training evaluation (default 2,5,7)")
    p.add_argument("--settle", type=float, default=1.5,
                   help="settle time after each move in training evaluations, s (default 1.5; validation 2.0)")
    p.add_argument("--holdout-targets", default="1,2,3,4,5,6,7,8")
    p.add_argument("--repeats", type=int, default=5, help="held-out seeds for the validation (default 5)")
    p.add_argument("--train-seeds", type=int, default=1,
                   help="seeds per training subject (default 1); a limit hit on any of them is infeasible")
    p.add_argument("--state", default=None, help="state file for resuming (default: tune_hyper_state.json)")
    p.add_argument("--pd", action=argparse.BooleanOptionalAction, default=True,
                   help="also tune scheme A's PD (kp per joint group, kd, filter_hz); --no-pd: alpha only")
    p.add_argument("--accel-ratio", type=float, default=ACCEL_RATIO_MAX,
                   help="search bound: peak acceleration (fraction of limits.ddq_max) at most this multiple of the "
                        f"shipped gains' on every training run (default {ACCEL_RATIO_MAX}; 0 = no bound)")
    p.add_argument("--json", action="store_true")


def _fmt_stat(d: dict, scale: float = 1.0, spec: str = ".1f", pct: bool = False) -> str:
    f = (lambda v: f"{v * 100:+{spec}} %") if pct else (lambda v: format(v * scale, spec))
    if d["n"] < 2 or not math.isfinite(d["lo"]):
        return f(d["mean"])
    return f"{f(d['mean'])} [{f(d['lo'])}, {f(d['hi'])}]"


def run_hyper(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from exo_runtime.cli import print_table
    from exo_runtime.launcher import default_config_path

    console = Console(stderr=True, width=120)
    t0 = time.monotonic()
    try:
        cfg = load_config(args.config or default_config_path()).arm("right")
        train = [s.strip().upper() for s in args.subjects.split(",") if s.strip()]
        holdout = args.holdout.strip().upper()
        from exo_sim.person import get_subject

        for s in [*train, holdout]:
            get_subject(s)
        if holdout in train:
            raise ExoError(f"--holdout {holdout} is also a training subject ({train})")
        if not train:
            raise ExoError("--subjects: at least one training subject is needed")
        if not args.settle > 0:
            raise ExoError(f"--settle {args.settle}: must be > 0 s")
        if not (math.isfinite(args.accel_ratio) and args.accel_ratio >= 0):
            raise ExoError(f"--accel-ratio {args.accel_ratio}: must be >= 0 (0 = no bound)")
        targets = _ints(args.targets, "--targets")
        ho_targets = _ints(args.holdout_targets, "--holdout-targets")
        state = Path(args.state or "tune_hyper_state.json")
        with Progress(TextColumn("tune hyper"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=console) as prog:
            task = prog.add_task("eval", total=1)
            res = fit_hyper(cfg, train, holdout, seed=args.seed, budget=args.budget, targets=targets,
                            settle_s=args.settle, holdout_targets=ho_targets, repeats=args.repeats,
                            state_path=state, progress=lambda k, n: prog.update(task, completed=k, total=n),
                            pd=args.pd, train_seeds=args.train_seeds,
                            accel_ratio_max=args.accel_ratio if args.accel_ratio and args.accel_ratio > 0 else None)
    except (ExoError, ValueError) as e:
        console.print(f"[red]exo tune hyper:[/] {e}", soft_wrap=True)
        return 2
    v = res["validation"]
    note = (f"exo tune hyper --subjects {','.join(train)} --holdout {holdout} --seed {args.seed}: held-out power "
            f"change {_fmt_stat(v['power_change'], pct=True)} over {len(v['seeds'])} seeds, safety-limit cycles "
            f"{v['hold_cycles_tuned'] + v['limited_cycles_tuned'] + v['wrench_cycles_tuned']}"
            + (f", backed off to {v['backoff_factor']:.2f}" if v["backed_off"] else ""))
    snippet = toml_snippet(res["gains"], note, pd=args.pd)
    if args.out:
        Path(args.out).write_text(snippet)
    wall = time.monotonic() - t0
    if args.json:
        g = res["gains"]
        print(json.dumps({"alpha": g.alpha.tolist(), "kp": None if g.kp is None else g.kp.tolist(),
                          "kd": g.kd.tolist(), "filter_hz": g.filter_hz, "space": res["space"], "best": res["best"],
                          "train_power_ratio": res["train_power_ratio"], "validation": v,
                          "history": res["history"], "n_candidates": res["n_candidates"],
                          "n_feasible": res["n_feasible"], "n_evaluations": res["n_evaluations"],
                          "wall_s": wall}, indent=1))
        return 0
    print(snippet)
    head = ["#", "power / shipped", "feasible", "why not", *[f"{s} err, jerk ratio" for s in train]]
    rows = [[str(c["index"]), f"{c['power_ratio']:.3f}", "yes" if c["feasible"] else "no", c["why"] or "-",
             *[f"{c['per_subject'][s]['error_ratio']:.3f}, {c['per_subject'][s]['jerk_ratio']:.3f}"
               for s in train]] for c in res["history"]]
    accel = "" if not args.accel_ratio else f", peak acceleration <= {args.accel_ratio:g} x"
    print_table(head, rows, f"candidates (training: {','.join(train)}, targets {args.targets}, "
                f"settle {args.settle} s; bounds during the search: error <= 1.05 x, jerk <= 0.95 x{accel})")
    n = len(v["seeds"])
    head = ["held-out " + holdout + f" ({n} seeds, 8 targets)", "shipped", "tuned", "tuned / shipped (95 % CI)"]
    rows = [
        ["mean power exchange (mW)", _fmt_stat(v["shipped_power_mw"]), _fmt_stat(v["tuned_power_mw"]),
         _fmt_stat(v["power_change"], pct=True)],
        ["per cuff upper / forearm / handle (mW)",
         " / ".join(f"{x:.1f}" for x in v["per_sensor_shipped_mw"].values()),
         " / ".join(f"{x:.1f}" for x in v["per_sensor_tuned_mw"].values()), ""],
        ["task-space error RMS (mm)", _fmt_stat(v["shipped_error_mm"]), _fmt_stat(v["tuned_error_mm"]),
         _fmt_stat(v["error_ratio"], spec=".3f") + f" (max {v['error_ratio']['max']:.3f})"],
        ["median joint jerk", "", "", _fmt_stat(v["jerk_ratio"], spec=".3f") + f" (max {v['jerk_ratio']['max']:.3f})"],
        ["peak acceleration (fraction of ddq_max)", f"{v['accel_peak_shipped']:.3f}", f"{v['accel_peak_tuned']:.3f}",
         _fmt_stat(v["accel_ratio"], spec=".3f") + f" (max {v['accel_ratio']['max']:.3f})"],
        ["targets touched", "{}/{}".format(*v["touched_shipped"]), "{}/{}".format(*v["touched_tuned"]), ""],
        ["cycles with a safety limit acting: hold / limiter / wrench",
         " / ".join(str(sum(h[k] for h in v["limit_hits_per_seed_shipped"])) for k in ("hold", "limiter", "wrench")),
         f"{v['hold_cycles_tuned']} / {v['limited_cycles_tuned']} / {v['wrench_cycles_tuned']}", ""],
        ["cycles with the soft joint limit slowing a joint (not a violation)",
         str(sum(h["soft"] for h in v["limit_hits_per_seed_shipped"])),
         str(sum(h["soft"] for h in v["limit_hits_per_seed_tuned"])), ""],
        ["max cuff force (N), closest joint limit (deg)",
         f"{v['max_force_n_shipped']:.1f}, {v['limit_margin_deg_shipped']:.1f}",
         f"{v['max_force_n_tuned']:.1f}, {v['limit_margin_deg_tuned']:.1f}", ""],
    ]
    print_table(head, rows, "validation on the held-out subject, paired per seed")
    head = ["back-off factor (1 = best candidate, 0 = shipped)", "power change (mean)",
            *[f"seed {sd}: hold / limiter / wrench (soft)" for sd in v["seeds"]], "constraints broken"]
    rows = [[f"{b['factor']:.2f}", f"{b['power_change_mean'] * 100:+.1f} %",
             *[f"{h['hold']} / {h['limiter']} / {h['wrench']} ({h.get('soft', 0)})" for h in b["limit_hits_per_seed"]],
             "; ".join(b.get("why", [])) or "-"] for b in v["backoff"]]
    print_table(head, rows, "safety limits and the validation's constraints on the held-out seeds (cycles in which "
                "each limit acted); the output is the last row")
    if v["backed_off"]:
        console.print(f"[yellow]the best candidate broke a constraint on the held-out seeds "
                      f"({'; '.join(v['backoff'][0]['why'])}): backed off to {v['backoff_factor']:.2f} of its step "
                      f"from the shipped gains[/]")
    console.print(f"training power ratio {res['train_power_ratio']:.3f} (best feasible of {res['n_feasible']} of "
                  f"{res['n_candidates']} candidates); held-out within constraints: {v['within_constraints']} "
                  f"{v['why']}; goal (-20 %, CI) met: {v['goal_met']}")
    if args.out:
        console.print(f"wrote {args.out}")
    console.print(f"{res['n_evaluations']} closed-loop evaluations, {wall:.0f} s wall; state {state}")
    return 0
