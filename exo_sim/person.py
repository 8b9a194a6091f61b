"""The simulated person: subject presets, the human arm model (de Leva 1996 segments on the exo's
kinematic chain with a few mm of joint-centre misalignment), and the reaching intent (minimum-jerk
plan of the hand, resolved by damped-least-squares IK with a posture preference, tracked by a
saturated muscle impedance plus the person's own gravity compensation).

Everything here is pure (numpy + pinocchio, no I/O) and deterministic given the seed.

Sources
-------
* Segment masses, centre-of-mass positions and radii of gyration: de Leva P., "Adjustments to
  Zatsiorsky-Seluyanov's segment inertia parameters", J. Biomech. 29(9):1223-1230, 1996, Table 4
  (male / female), in % of body mass and % of segment length. Segment lengths are the exoskeleton's
  (the exo is adjusted to the wearer: upper arm 0.302 m, forearm 0.278 m); the hand length (wrist to
  3rd metacarpale, 86.2 mm male / 78.0 mm female at de Leva's mean stature 1.741 / 1.735 m) is
  scaled by the subject's height.
* Minimum-jerk reaching: Flash T., Hogan N., "The coordination of arm movements", J. Neurosci.
  5(7):1688-1703, 1985: ``p(t) = p0 + (pf - p0)(10 s^3 - 15 s^4 + 6 s^5)``, ``s = t / T``.
* Muscle (joint) impedance during slow reaching: shoulder/elbow stiffness of order 10-40 N·m/rad
  and damping 1-3 N·m·s/rad (Mussa-Ivaldi, Hogan, Bizzi, J. Neurosci. 5(10):2732, 1985; Gomi &
  Kawato, Biol. Cybern. 76:163, 1997); wrist and forearm rotation a few N·m/rad (Rijnveld & Krebs,
  ICORR 2007). The per-subject numbers in :data:`SUBJECTS` are picked in those ranges.
* Strength: Table I of the paper, scaled per subject. Table I's columns are "positive / negative
  rotation on the exoskeleton"; in this model positive j1 is abduction (docs/model.md), so j1 uses
  Abduction 15.62 N·m for positive and Adduction 14.49 N·m for negative torques.

The three presets differ as the paper's three subjects differ (Table II: S1 most precise, S3 least):
body size, strength, muscle stiffness/damping, the precision with which they aim (deadband of
the visual correction, see :class:`Intent`) and their motor variability (:class:`Variability`).

How they lead the exoskeleton (what sets the power exchange of Table III; docs/tuning.md has the
figures and the reasoning):

* **Own pace** (``movement_time_s``): a reach lasts the person's own movement time when the cue
  allows longer (the paper's metronome beat, 3 s, is the start and the deadline); healthy self-paced
  reaches of 10-30 cm last about 0.5-1 s (Morasso P., Exp. Brain Res. 42:223, 1981; Flash & Hogan
  1985; Fitts P. M., J. Exp. Psychol. 47:381, 1954).
* **Co-contraction while leading** (``co_contraction``): a factor on the relaxed impedance K, D;
  people interacting with a device raise their arm impedance by co-contraction, of the order of 2-3x
  (Gomi H., Osu R., J. Neurosci. 18(21):8965-8978, 1998; Burdet E. et al., Nature 414:446-449, 2001).
* **Cuff fit** (``cuff_scale``): factors on :data:`CUFFS` for the upper-arm strap, the forearm strap
  and the grip on the handle (strap and soft tissue ~1-10 N/mm; a grasp stiffens with grip force,
  Hajian A. Z., Howe R. D., J. Biomech. Eng. 119:109-114, 1997). :func:`cuff_parameters`.
* **Comfortable effort** (``lead_effort``): the active torque the person adds to their own gravity
  compensation is at most this fraction of their strength per joint and direction (efforts below
  15-30 % of maximum can be kept up through a task: Rohmert W., Int. Z. angew. Physiol. 18:123, 1960),
  so an arm that lags or is held is not pushed with all of it.

Every preset is checked by :func:`validate_subject` against :data:`SUBJECT_RANGES` at import.

Motor variability (seeded; ``sim.variability`` scales all of it, 0 = the deterministic person)
----------------------------------------------------------------------------------------------
* **Signal-dependent noise** (Harris C. M., Wolpert D. M., "Signal-dependent noise determines motor
  planning", Nature 394:780-784, 1998): the muscle torque is multiplied by ``1 + sdn * n(t)``, n a
  unit-variance white noise shaped by the muscle twitch, per joint: the noise SD grows in proportion
  to the command. Isometric force CVs of 1-5 % (Jones, Hamilton & Wolpert, J. Neurophysiol. 88:1533,
  2002) bound ``sdn``. The twitch is the impulse response of a critically damped second-order system,
  t / T² e^(-t/T) with contraction time T = ``sdn_tau_s`` (~40 ms; Fuglevand A. J., Winter D. A.,
  Patla A. E., J. Neurophysiol. 70:2470-2488, 1993, twitch f(t) = P t/T e^(1 - t/T)): two cascaded
  first-order stages with the same pole, exactly discretised per control period. A muscle's force is
  smooth; one first-order stage (as before stop 19) is rough at the sample scale (its increments are
  almost white) and put a white-looking part into the simulated cuff wrenches that no sensor noise
  fit could tell from the sensor's own (docs/tuning.md, S1's noise recovery).
* **Physiological tremor** (8-12 Hz; Elble R. J., "Physiologic and essential tremor", Neurology
  36:225, 1986): a narrow-band torque ``a_j sin(phase)``, the phase a random walk around
  ``2 pi tremor_hz`` (bandwidth ~1 Hz); amplitudes of a few hundredths of a N·m at the shoulder and
  elbow, less at the wrist (hand tremor of ~0.1-1 mm).
* **Trial-to-trial variation**: every reach's movement time is ``T (1 + cv N(0,1))`` (movement-time CV
  5-15 % under a metronome), its aimed end point is off by ``N(0, endpoint_sd_m^2)`` per axis (van
  Beers R. J., Haggard P., Wolpert D. M., J. Neurophysiol. 91:1050, 2004: end-point SD of a few mm to
  1 cm for 10-20 cm reaches), and its path is curved by a smooth via-point bump perpendicular to the
  straight line, ``b 16 s^2 (1-s)^2`` with ``|b| ~ N(0, via_sd_m^2)`` (paths in an exoskeleton are far
  less straight than free reaches; this is the parameter chosen to bring Table II to the paper's
  range, see docs/report.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin

from exo_ul8 import N_JOINTS
from exo_ul8.config import TABLE_I_NEG, TABLE_I_POS
from exo_ul8.errors import ConfigError
from exo_ul8.model import (
    FOREARM_LENGTH_M,
    RIGHT_FRAMES,
    RIGHT_JOINTS,
    UPPER_ARM_LENGTH_M,
    ArmModel,
    Inertial,
    box_inertial,
    build_urdf,
    dls_ik_step,
)

# ------------------------------------------------------------------------------------------ tables
#: de Leva (1996) Table 4: mass % body mass, COM % length from the proximal joint, radii of gyration
#: % length (sagittal = about the medio-lateral axis, transverse = about the antero-posterior axis,
#: longitudinal).
DE_LEVA = {
    "male": {
        "upper_arm": dict(mass=2.71, com=57.72, r_sag=28.5, r_trans=26.9, r_long=15.8),
        "forearm": dict(mass=1.62, com=45.74, r_sag=27.6, r_trans=26.5, r_long=12.1),
        "hand": dict(mass=0.61, com=79.00, r_sag=62.8, r_trans=51.3, r_long=40.1),
        "hand_length_m": 0.0862, "stature_m": 1.741,
    },
    "female": {
        "upper_arm": dict(mass=2.55, com=57.54, r_sag=27.8, r_trans=26.0, r_long=14.8),
        "forearm": dict(mass=1.38, com=45.59, r_sag=26.1, r_trans=25.7, r_long=9.4),
        "hand": dict(mass=0.56, com=74.74, r_sag=53.1, r_trans=45.4, r_long=33.5),
        "hand_length_m": 0.0780, "stature_m": 1.735,
    },
}


@dataclass(frozen=True)
class Variability:
    """Motor variability of one subject (see the module docstring for sources)."""

    sdn: float = 0.0                 #: signal-dependent noise: SD of the multiplicative torque noise (1)
    sdn_tau_s: float = 0.04          #: its low-pass time constant (s)
    tremor_hz: float = 10.0          #: tremor centre frequency (Hz)
    tremor_bw_hz: float = 1.0        #: tremor bandwidth (phase diffusion), Hz
    tremor_nm: tuple = (0.0,) * 7    #: tremor amplitude per joint (N·m)
    duration_cv: float = 0.0         #: trial-to-trial CV of movement time (1)
    endpoint_sd_m: float = 0.0       #: SD of the aimed end point per axis (m)
    via_sd_m: float = 0.0            #: SD of the path's perpendicular bump at mid-movement (m)


_TREMOR_BASE = (0.04, 0.04, 0.02, 0.03, 0.008, 0.01, 0.01)


@dataclass(frozen=True)
class Subject:
    """One simulated person. Vectors are per joint j1..j7."""

    name: str
    sex: str
    body_mass_kg: float
    height_m: float
    strength_scale: float            #: x Table I
    stiffness_nm_per_rad: tuple      #: muscle impedance K (N·m/rad)
    damping_nms_per_rad: tuple       #: muscle impedance D (N·m·s/rad)
    aim_deadband_m: float            #: visual correction stops within this distance of the target
    correction_gain_per_s: float     #: visual correction rate of the hand goal (1/s)
    misalignment_m: float            #: scale of the joint-centre / attachment misalignment (m)
    variability: Variability = Variability()  #: motor variability (sim.variability scales it)
    #: own pace: the person's movement time (s) for a cued reach when the cue allows longer (the
    #: metronome's beat is the start and the deadline, not the duration); 0 = spread over the cue
    movement_time_s: float = 0.0
    #: how hard they lead: co-contraction factor on the relaxed muscle impedance (K and D) while the
    #: person drives the exoskeleton (1 = relaxed; 2-3x when interacting with a device, see the docstring)
    co_contraction: float = 1.0
    #: fit of the cuffs on this person: factors on :data:`CUFFS` (k0, c, kr, cr) for the upper-arm strap,
    #: the forearm strap and the grip on the handle (strap tightness, tissue, grip force)
    cuff_scale: tuple = (1.0, 1.0, 1.0)
    #: comfortable effort: the active torque the person adds to their own gravity compensation to lead
    #: the exoskeleton is at most this fraction of their strength per joint and direction (a person
    #: does not push an arm that lags, or stopped, with all their strength)
    lead_effort: float = 0.3


_K_BASE = (30.0, 30.0, 15.0, 20.0, 3.0, 4.0, 4.0)
_D_BASE = (2.0, 2.0, 1.0, 1.2, 0.08, 0.10, 0.10)


def _scaled(v: tuple, s: float) -> tuple:
    return tuple(round(x * s, 6) for x in v)


#: the three presets (S1 most precise .. S3 least precise, cf. paper Table II). Relaxed impedance, body,
#: strength and variability from the literature (module docstring); own pace, co-contraction and cuff
#: fit chosen in the literature's ranges so that the power exchange comes to the paper's Table III
#: (docs/tuning.md, "How the subjects lead the exoskeleton")
SUBJECTS: dict[str, Subject] = {
    "S1": Subject("S1", "male", 75.0, 1.78, 1.00, _K_BASE, _D_BASE, 0.004, 2.0, 0.004,
                  Variability(sdn=0.03, tremor_hz=9.0, tremor_nm=_scaled(_TREMOR_BASE, 1.0), duration_cv=0.08,
                              endpoint_sd_m=0.006, via_sd_m=0.030),
                  movement_time_s=0.7, co_contraction=3.0, cuff_scale=(2.5, 1.2, 3.0)),
    "S2": Subject("S2", "female", 60.0, 1.65, 0.75, _scaled(_K_BASE, 0.7), _scaled(_D_BASE, 0.8), 0.007, 1.5, 0.005,
                  Variability(sdn=0.03, tremor_hz=10.0, tremor_nm=_scaled(_TREMOR_BASE, 1.2), duration_cv=0.10,
                              endpoint_sd_m=0.008, via_sd_m=0.034),
                  movement_time_s=0.9, co_contraction=2.5, cuff_scale=(2.5, 1.3, 2.0)),
    "S3": Subject("S3", "male", 92.0, 1.86, 1.20, _scaled(_K_BASE, 1.4), _scaled(_D_BASE, 1.3), 0.010, 1.0, 0.006,
                  Variability(sdn=0.04, tremor_hz=11.0, tremor_nm=_scaled(_TREMOR_BASE, 1.5), duration_cv=0.14,
                              endpoint_sd_m=0.012, via_sd_m=0.044),
                  movement_time_s=1.8, co_contraction=1.5, cuff_scale=(2.5, 1.0, 0.4), lead_effort=0.2),
}

#: cuff interface (per sensor): translational k0 (N/m), stiffening length d0 (m): k = k0 (1 + (d/d0)^2),
#: damping c (N·s/m), rotational stiffness kr (N·m/rad) and damping cr (N·m·s/rad). Soft tissue plus
#: strap: ~1-3 N/mm at the arm cuffs, stiffer at the hand grip (engineering estimates in the range
#: reported for exoskeleton cuffs, e.g. Schiele & van der Helm, IEEE TNSRE 14(4), 2006).
CUFFS: dict[str, dict[str, float]] = {
    "upper": dict(k0=1500.0, d0=0.010, c=25.0, kr=2.0, cr=0.03),
    "forearm": dict(k0=1500.0, d0=0.010, c=25.0, kr=1.5, cr=0.02),
    "handle": dict(k0=3000.0, d0=0.008, c=30.0, kr=3.0, cr=0.03),
}


#: plausible ranges of the per-subject parameters (checked by :func:`validate_subject`)
SUBJECT_RANGES: dict[str, tuple[float, float]] = {
    "body_mass_kg": (40.0, 150.0), "height_m": (1.40, 2.10), "strength_scale": (0.3, 2.0),
    "stiffness_nm_per_rad": (0.5, 100.0), "damping_nms_per_rad": (0.01, 10.0), "aim_deadband_m": (0.0, 0.02),
    "correction_gain_per_s": (0.1, 10.0), "misalignment_m": (0.0, 0.03), "movement_time_s": (0.4, 3.0),
    "co_contraction": (1.0, 4.0), "cuff_scale": (0.2, 10.0), "lead_effort": (0.05, 1.0),
}


def validate_subject(sub: Subject) -> Subject:
    """``sub`` if every parameter is inside :data:`SUBJECT_RANGES` (``movement_time_s`` may also be 0:
    follow the cue) and the vectors have 7 (impedance) or 3 (cuffs) entries; ConfigError naming the
    subject and the field otherwise."""
    def bad(field: str, v: object) -> ConfigError:
        lo, hi = SUBJECT_RANGES[field]
        return ConfigError(f"subject {sub.name!r}: {field} = {v!r} is outside the plausible range [{lo:g}, {hi:g}]")

    if sub.sex not in DE_LEVA:
        raise ConfigError(f"subject {sub.name!r}: sex = {sub.sex!r} is not one of {sorted(DE_LEVA)}")
    for f, n in (("stiffness_nm_per_rad", N_JOINTS), ("damping_nms_per_rad", N_JOINTS), ("cuff_scale", 3)):
        v = getattr(sub, f)
        if len(v) != n:
            raise ConfigError(f"subject {sub.name!r}: {f} needs {n} values, got {len(v)}")
        lo, hi = SUBJECT_RANGES[f]
        if not all(math.isfinite(x) and lo <= x <= hi for x in v):
            raise bad(f, v)
    for f in ("body_mass_kg", "height_m", "strength_scale", "aim_deadband_m", "correction_gain_per_s",
              "misalignment_m", "co_contraction", "movement_time_s", "lead_effort"):
        v = float(getattr(sub, f))
        lo, hi = SUBJECT_RANGES[f]
        if f == "movement_time_s" and v == 0.0:
            continue
        if not (math.isfinite(v) and lo <= v <= hi):
            raise bad(f, v)
    var = sub.variability
    for f in ("sdn", "duration_cv", "endpoint_sd_m", "via_sd_m"):
        if not (math.isfinite(getattr(var, f)) and 0.0 <= getattr(var, f) <= 0.5):
            raise ConfigError(f"subject {sub.name!r}: variability.{f} = {getattr(var, f)!r} outside [0, 0.5]")
    if not 4.0 <= var.tremor_hz <= 14.0:
        raise ConfigError(f"subject {sub.name!r}: variability.tremor_hz = {var.tremor_hz!r} outside [4, 14] Hz")
    return sub


for _s in SUBJECTS.values():
    validate_subject(_s)


def cuff_parameters(subject: Subject) -> dict[str, dict[str, float]]:
    """:data:`CUFFS` fitted to ``subject`` (stiffnesses and dampings x ``cuff_scale``; d0 unchanged)."""
    out = {}
    for s, m in zip(("upper", "forearm", "handle"), subject.cuff_scale, strict=True):
        c = CUFFS[s]
        out[s] = {"k0": c["k0"] * m, "d0": c["d0"], "c": c["c"] * m, "kr": c["kr"] * m, "cr": c["cr"] * m}
    return out


def get_subject(name: str) -> Subject:
    """The preset ``name`` ("S1" | "S2" | "S3"); ConfigError naming ``sim.subject`` otherwise."""
    try:
        return SUBJECTS[name]
    except KeyError:
        raise ConfigError(f"config key 'sim.subject': {name!r} is not one of {sorted(SUBJECTS)}") from None


def strength_limits(subject: Subject) -> tuple[np.ndarray, np.ndarray]:
    """(positive, negative) joint torque magnitudes (7,) N·m the person can produce."""
    pos = np.array(TABLE_I_POS, dtype=float)
    neg = np.array(TABLE_I_NEG, dtype=float)
    pos[0], neg[0] = TABLE_I_NEG[0], TABLE_I_POS[0]  # j1 positive = abduction (15.62), negative = adduction
    return pos * subject.strength_scale, neg * subject.strength_scale


# ------------------------------------------------------------------------------------------ human arm
def _segment(subject: Subject, seg: str, length_m: float, com_offset_m: float) -> Inertial:
    p = DE_LEVA[subject.sex][seg]
    m = subject.body_mass_kg * p["mass"] / 100.0
    ixx = m * (p["r_trans"] / 100.0 * length_m) ** 2
    iyy = m * (p["r_sag"] / 100.0 * length_m) ** 2
    izz = m * (p["r_long"] / 100.0 * length_m) ** 2
    com_z = -(p["com"] / 100.0 * length_m - com_offset_m)
    return Inertial(m, (0.0, 0.0, com_z), ((ixx, 0.0, 0.0), (0.0, iyy, 0.0), (0.0, 0.0, izz)))


def hand_length_m(subject: Subject) -> float:
    d = DE_LEVA[subject.sex]
    return d["hand_length_m"] * subject.height_m / d["stature_m"]


def human_urdf(side: str, subject: Subject, rng: np.random.Generator) -> str:
    """URDF of the person's arm: the exo's kinematic chain (the exo is fitted to the wearer) with
    de Leva segment inertias on link3 (upper arm), link5 (forearm: j5 sits 0.10 m below the elbow) and
    link7 (hand), near-massless intermediate links, joint centres misaligned by a few mm (shoulder 1.5 s,
    elbow and wrist 0.75 s with s = subject.misalignment_m; random direction) and attachment points
    (the frames named like the exo's sensors) offset by about s. Left arm: the reflected table."""
    s = subject.misalignment_m
    tiny = box_inertial(0.01, (0.0, 0.0, 0.0), (0.03, 0.03, 0.03))
    inertials = {
        "link3": _segment(subject, "upper_arm", UPPER_ARM_LENGTH_M, 0.0),
        "link5": _segment(subject, "forearm", FOREARM_LENGTH_M, 0.10),
        "link7": _segment(subject, "hand", hand_length_m(subject), 0.0),
    }

    def jitter(scale: float) -> np.ndarray:
        v = rng.normal(size=3)
        return scale * v / np.linalg.norm(v)

    mis = {"j1": jitter(1.5 * s), "j4": jitter(0.75 * s), "j6": jitter(0.75 * s)}
    joints = tuple(
        replace(j, xyz=tuple(float(x) for x in np.array(j.xyz) + mis.get(j.name, 0.0)),
                inertial=inertials.get(j.child, tiny))
        for j in RIGHT_JOINTS)
    frames = tuple(replace(f, xyz=tuple(float(x) for x in np.array(f.xyz) + jitter(s))) for f in RIGHT_FRAMES)
    return build_urdf(side, joints, frames, robot_name="person")


def human_model(side: str, subject: Subject, rng: np.random.Generator) -> ArmModel:
    return ArmModel(side, human_urdf(side, subject, rng))


# ------------------------------------------------------------------------------------------ intent
def minimum_jerk(p0: np.ndarray, pf: np.ndarray, duration_s: float, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and velocity (m/s) of the Flash & Hogan minimum-jerk path at time ``t_s``."""
    if duration_s <= 0.0 or t_s >= duration_s:
        return pf.copy(), np.zeros(3)
    s = max(t_s, 0.0) / duration_s
    shape = 10 * s**3 - 15 * s**4 + 6 * s**5
    dshape = (30 * s**2 - 60 * s**3 + 30 * s**4) / duration_s
    return p0 + (pf - p0) * shape, (pf - p0) * dshape


class Intent:
    """What the person wants their arm to do: a joint-space desired posture ``q_d`` and velocity
    ``dq_d`` (rad, rad/s) updated once per control period.

    * After :meth:`plan` the person's hand goal follows a minimum-jerk path from the hand's current
      position to ``target + (hand - exo tip)`` (the person aims so that the exoskeleton's tip, which they
      see, lands on the target) over ``duration_s``.
    * After the path ends, visual correction: if the exo tip is farther than ``aim_deadband_m`` from the
      target, the hand goal moves toward removing that error at ``correction_gain_per_s`` (the paper's
      "if not touched then keep moving").
    * Without a plan the person holds still (``q_d`` constant).
    The hand goal is resolved into ``q_d`` by DLS IK (one warm-started step per period, plus the
    velocity map ``dq_d = J^+ v_d``) with the relaxed start posture as posture preference (redundancy).
    """

    def __init__(self, model: ArmModel, subject: Subject, q_pref: np.ndarray,
                 rng: np.random.Generator | None = None, variability: float = 0.0):
        self.model, self.subject = model, subject
        #: trial-to-trial variation (movement time, end point, path curvature) drawn at every plan
        self.rng = rng
        self.var_scale = float(variability) if rng is not None else 0.0
        self._bump = np.zeros(3)
        self.q_pref = np.array(q_pref, dtype=float)
        self.q_d = self.q_pref.copy()
        self.dq_d = np.zeros(N_JOINTS)
        self.goal_m = model.tip_position(self.q_d)
        self._tip_id = model.frame_ids["tip"]
        #: the intent's joint range (rad): the model's limits widened by 5 degrees
        self._q_lo, self._q_hi = model.q_min - math.radians(5), model.q_max + math.radians(5)
        self.target_m: np.ndarray | None = None
        self._p0 = self.goal_m.copy()
        self._pf = self.goal_m.copy()
        self._t0 = 0.0
        self._T = 0.0
        self._path_done = True

    def hold(self, q: np.ndarray) -> None:
        self.q_d = np.array(q, dtype=float)
        self.dq_d[:] = 0.0
        self.goal_m = self.model.tip_position(self.q_d)
        self._p0 = self._pf = self.goal_m.copy()
        self.target_m = None
        self._T = 0.0

    def plan(self, target_m: np.ndarray, duration_s: float, t_s: float, hand_m: np.ndarray,
             exo_tip_m: np.ndarray) -> None:
        self.target_m = np.array(target_m, dtype=float)
        self._p0 = np.array(hand_m, dtype=float)
        self._pf = self.target_m + (hand_m - exo_tip_m)
        T = max(float(duration_s), 0.0)
        if self.subject.movement_time_s > 0.0:
            T = min(T, self.subject.movement_time_s)
        self._bump = np.zeros(3)
        v = self.subject.variability
        if self.var_scale > 0.0 and self.rng is not None:
            c = self.var_scale
            T *= float(np.clip(1.0 + c * v.duration_cv * self.rng.standard_normal(), 0.6, 1.5))
            self._pf = self._pf + c * v.endpoint_sd_m * self.rng.standard_normal(3)
            d = self._pf - self._p0
            n = float(np.linalg.norm(d))
            b = c * v.via_sd_m * self.rng.standard_normal(3)
            if n > 1e-6:  # perpendicular to the straight path
                u = d / n
                b = b - (b @ u) * u
            self._bump = b
        self._t0, self._T = t_s, T
        self._path_done = False
        # start the joint-space plan from where the hand is (no jump of the muscle set point)
        self.goal_m = self._p0.copy()

    def update(self, t_s: float, dt_s: float, exo_tip_m: np.ndarray) -> None:
        """Advance the plan to ``t_s`` (s) and refresh ``q_d``, ``dq_d``."""
        v_goal = np.zeros(3)
        if self.target_m is not None:
            if t_s - self._t0 < self._T:
                self.goal_m, v_goal = minimum_jerk(self._p0, self._pf, self._T, t_s - self._t0)
                if self._bump.any():  # curved path: b 16 s^2 (1 - s)^2, zero velocity at both ends
                    sn = max(t_s - self._t0, 0.0) / self._T
                    self.goal_m = self.goal_m + self._bump * 16.0 * sn * sn * (1.0 - sn) ** 2
                    v_goal = v_goal + self._bump * 32.0 * sn * (1.0 - sn) * (1.0 - 2.0 * sn) / self._T
            else:
                if not self._path_done:
                    self.goal_m, self._path_done = self._pf.copy(), True
                err = self.target_m - exo_tip_m
                dist = float(np.linalg.norm(err))
                if dist > self.subject.aim_deadband_m:
                    v_goal = self.subject.correction_gain_per_s * err * (1.0 - self.subject.aim_deadband_m / dist)
                    self.goal_m = self.goal_m + v_goal * dt_s
        m, d = self.model.model, self.model.data
        q = self.q_d
        # computeFrameJacobian runs the forward kinematics of the tip's chain and sets data.oMf[tip] (the
        # same placement framesForwardKinematics computes): one pass for both
        J = pin.computeFrameJacobian(m, d, q, self._tip_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
        err = self.goal_m - d.oMf[self._tip_id].translation
        # velocity map (DLS, small damping) plus the position error step: stays on the plan
        dq = dls_ik_step(J, v_goal * dt_s + err, q, self.q_pref, damping_m=0.01, posture_gain=0.02)
        q_new = q + dq
        np.maximum(q_new, self._q_lo, out=q_new)   # np.clip's values at a fraction of its per-call cost
        np.minimum(q_new, self._q_hi, out=q_new)
        self.dq_d = (q_new - q) / dt_s if dt_s > 0 else np.zeros(N_JOINTS)
        self.q_d = q_new


class Muscles:
    """Saturated joint impedance about the intent plus the person's own gravity compensation:
    ``tau = clip((g(q) + clip(K (q_d - q) + D (dq_d - dq), -e neg, e pos)) (1 + sdn n) + tremor, -neg, +pos)``
    with ``pos`` / ``neg`` the strength (:func:`strength_limits`) and ``e`` the comfortable lead effort
    (``Subject.lead_effort``)
    (N·m); ``n`` and ``tremor`` are advanced once per control period by :meth:`advance` (zero
    without an ``rng`` or with ``variability`` 0)."""

    def __init__(self, subject: Subject, rng: np.random.Generator | None = None, variability: float = 0.0):
        self.K = subject.co_contraction * np.array(subject.stiffness_nm_per_rad, dtype=float)
        self.D = subject.co_contraction * np.array(subject.damping_nms_per_rad, dtype=float)
        self.tau_pos, self.tau_neg = strength_limits(subject)
        self.lead_pos, self.lead_neg = subject.lead_effort * self.tau_pos, subject.lead_effort * self.tau_neg
        self._lead_lo, self._tau_lo = -self.lead_neg, -self.tau_neg
        self.v = subject.variability
        self.rng = rng
        self.scale = float(variability) if rng is not None else 0.0
        self.noise = np.zeros(N_JOINTS)   #: twitch-shaped unit-variance noise n(t) per joint
        self._noise1 = np.zeros(N_JOINTS)  # its first stage (a unit-variance AR(1))
        self._noise2 = np.zeros(N_JOINTS)  # its second stage (before the scaling to unit variance)
        self.phase = rng.uniform(0.0, 2.0 * math.pi, N_JOINTS) if self.scale > 0 and rng is not None \
            else np.zeros(N_JOINTS)
        self.tremor_amp = self.scale * np.array(self.v.tremor_nm, dtype=float)
        self._gain = np.ones(N_JOINTS)
        self._w = 2.0 * math.pi * self.v.tremor_hz

    def advance(self, dt_s: float) -> None:
        """Draw this control period's motor noise (the twitch filter at ``sdn_tau_s``, two first-order
        stages with pole a = exp(-Δt/T); the second's stationary variance is (1 + a²) / (1 + a)², scaled
        to 1) and tremor phase drift."""
        if self.scale <= 0.0 or self.rng is None:
            return
        a = math.exp(-dt_s / self.v.sdn_tau_s)
        self._noise1 = a * self._noise1 + math.sqrt(1.0 - a * a) * self.rng.standard_normal(N_JOINTS)
        self._noise2 = a * self._noise2 + (1.0 - a) * self._noise1
        self.noise = self._noise2 * ((1.0 + a) / math.sqrt(1.0 + a * a))
        self._gain = 1.0 + self.scale * self.v.sdn * self.noise
        self.phase = self.phase + math.sqrt(2.0 * math.pi * self.v.tremor_bw_hz * dt_s) * \
            self.rng.standard_normal(N_JOINTS)

    def torque(self, gravity: np.ndarray, q: np.ndarray, dq: np.ndarray, q_d: np.ndarray,
               dq_d: np.ndarray, t_s: float = 0.0) -> np.ndarray:
        """Muscle torque (7,) N·m at joint angles ``q`` (rad) / velocities ``dq`` (rad/s) toward the intent
        ``q_d``, ``dq_d``, with the person's gravity torque ``gravity`` (N·m) at time ``t_s`` (s). Fresh array.
        np.maximum then np.minimum: the values of np.clip (finite inputs, lo <= hi) at a fraction of its
        per-call cost (called every physics substep)."""
        lead = self.K * (q_d - q)
        lead += self.D * (dq_d - dq)
        np.maximum(lead, self._lead_lo, out=lead)
        np.minimum(lead, self.lead_pos, out=lead)
        tau = gravity + lead
        if self.scale > 0.0:
            tau *= self._gain
            tau += self.tremor_amp * np.sin(self._w * t_s + self.phase)
        np.maximum(tau, self._tau_lo, out=tau)
        np.minimum(tau, self.tau_pos, out=tau)
        return tau
