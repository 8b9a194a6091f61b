"""One simulated arm: the EXO-UL8 arm (position-servoed, non-backdrivable) and the person's arm
wearing it, coupled through three compliant cuffs at the sensor frames. Pure core, no I/O.

Physics (one control period ``cfg.dt`` = ``n`` substeps of ``h = dt / n``, with
``n = max(sim.substeps, ceil(dt / 1 ms))`` so the stiff cuff/tissue dynamics stay well resolved at any
loop rate; semi-implicit Euler: velocities from the forces at the current state, then positions
from the new velocities):

* **Exoskeleton drives** (paper II-A: harmonic drives / geared DC motors, non-backdrivable; its own
  gravity and friction compensated, III-A): each joint is a position servo, a critically damped
  second-order loop of natural frequency ``w = 2 pi sim.servo_bandwidth_hz`` tracking the reference
  with velocity feed-forward, ``ddq = w^2 (q_ref(t) - q) + 2 w (dq_ref - dq)`` where ``q_ref(t)`` is
  the reference extrapolated along ``dq_ref`` within the period (the reference service integrates
  ``q_ref[k+1] = q_ref[k] + dt dq_ref[k]``). Acceleration saturates at ``3 x limits.ddq_max`` (the
  drive's own limit, above the reference limit so the reference limit is what binds), velocity at
  ``limits.dq_max``, position at the joint limits (hard stops). Human forces do not enter these
  dynamics (non-backdrivable): they reach the controller only through the sensors.
  ``hold=True``: brakes, ``dq = 0``, ``q`` frozen.
* **Person**: :mod:`exo_sim.person` (de Leva segments on the exo's chain with a few mm
  of joint-centre misalignment; minimum-jerk intent; saturated muscle impedance + own gravity
  compensation); dynamics by pinocchio ABA: ``M(q) ddq + C dq + g = tau_muscle + sum_s J_s^T W_s``.
* **Cuffs** (upper, forearm, handle): the person's attachment point (a frame of the human model near
  the exo's sensor frame, misaligned by a few mm) is tied to the exo's sensor frame by a
  translational spring-damper with tissue stiffening ``k = k0 (1 + (d/d0)^2)`` and a small
  rotational spring-damper (:data:`exo_sim.person.CUFFS`). The straps are tightened at
  :meth:`SimArm.reset` (zero force in the relaxed start posture: the rest offset is recorded then, as
  the strap point, a frame fixed to the exo's sensor frame where the attachment frame is at reset).
* **Sensors** (ATI Mini40 SI-80-4: +-80 N in x/y, +-240 N in z, +-4 N·m): the wrench the person applies
  to the exoskeleton at each cuff, about and in the sensor frame (LOCAL), plus white noise
  (force std ``sim.sensor_noise`` N, torque std ``0.05 m x`` that, the Mini40's torque/force range
  ratio) and a random-walk bias (force 0.01 N/sqrt(s), torque 0.0005 N·m/sqrt(s); tared at reset so it
  starts at 0). A component beyond the calibrated range is clipped and sets ``FLAG_SATURATED``.

Determinism: the person's misalignments, the sensor noise and the person's motor variability
(:mod:`exo_sim.person`, scaled by ``sim.variability``) come from three streams of
``numpy.random.SeedSequence(seed)``; the same seed and the same calls give identical samples.

API::

    sim = SimArm("right", cfg, subject="S1", seed=1)
    sim.reset(q0=None)                       # relaxed at protocol.start_posture (default) or q0 (rad)
    sim.set_cue(position_m, duration_s, t_ns)  # minimum-jerk reach of the tip to position (base frame)
    sim.step(q_ref, dq_ref, hold)            # advance one period cfg.dt, drives tracking the reference
    s = sim.sample(seq)                      # a SensorSample of the arm (seq: the caller's cycle counter)
    # truth: sim.t_ns, sim.q, sim.dq, sim.human_q, sim.human_dq, sim.tip_position(),
    # sim.human_tip_position(), sim.cuff_power (W, per sensor, human -> exo), sim.cuff_wrench (true,
    # sensor frame), sim.muscle_torque, sim.intent (goal, q_d), sim.set_time_ns(t_ns)
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pinocchio as pin

from exo_sim.person import Intent, Muscles, cuff_parameters, get_subject, human_model
from exo_ul8 import N_JOINTS, SENSORS
from exo_ul8.config import ArmConfig
from exo_ul8.errors import ExoError, SafetyError
from exo_ul8.messages import FLAG_SATURATED, SensorSample
from exo_ul8.model import SENSOR_FRAMES, TIP_FRAME, ArmModel
from exo_ul8.protocol import start_posture

log = logging.getLogger(__name__)

#: longest physics step (s): the substep count is raised to keep h at or below this (1 ms and 2 ms
#: give tip trajectories within 0.1 mm of each other on the protocol; 2 ms halves the cost)
H_MAX_S = 2e-3
#: drive acceleration limit as a multiple of limits.ddq_max
DRIVE_ACCEL_FACTOR = 3.0
#: ATI Mini40 SI-80-4 calibrated range [fx fy fz tx ty tz] (N, N·m)
SENSOR_RANGE = np.array([80.0, 80.0, 240.0, 4.0, 4.0, 4.0])
#: torque noise std per N of force noise std (m): Mini40 torque/force range ratio 4 N·m / 80 N
TORQUE_NOISE_ARM_M = 0.05
#: bias random walk (per sqrt(s)) of [force (N), torque (N·m)] components
BIAS_WALK = np.array([0.01, 0.01, 0.01, 0.0005, 0.0005, 0.0005])
_SENSOR_LO = -SENSOR_RANGE

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
#: cyclic index permutations of a 3-vector's components (for _cross_rows)
_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])


#: s of a continuous hold after which the simulated person gives up the current move and relaxes in
#: the posture they are in (a person pushing on an exoskeleton that has stopped stops within seconds;
#: longer than the 0.2-0.3 s of a voluntary reaction, so a short hold between blocks changes nothing)
GIVE_UP_S = 2.0


def _cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of two (n, 3) arrays: ``a[:, (1, 2, 0)] b[:, (2, 0, 1)] - a[:, (2, 0, 1)]
    b[:, (1, 2, 0)]``, the same products and differences as np.cross at a seventh of its cost."""
    return a.take(_NEXT, axis=1) * b.take(_PREV, axis=1) - a.take(_PREV, axis=1) * b.take(_NEXT, axis=1)


#: per joint (ddq lo, ddq hi, dq lo, dq hi, q min, q max) of the drives (rad/s^2, rad/s, rad)
ServoBounds = tuple[tuple[float, float, float, float, float, float], ...]


def _servo_substep(q: list[float], dq: list[float], q_ref: list[float], dq_ref: list[float], tk_s: float,
                   h_s: float, w2: float, w2x: float, bounds: ServoBounds) -> tuple[list[float], list[float]]:
    """One semi-implicit Euler substep of the drives (position servos) at ``tk_s`` (s) into the period:
    ``ddq = w2 (q_ref + dq_ref tk - q) + w2x (dq_ref - dq)`` (rad/s^2, ``w2 = w^2``, ``w2x = 2 w``)
    saturated, then ``dq`` (rad/s, saturated), then ``q`` (rad; a joint past a hard stop is put on it
    with ``dq = 0``). ``bounds``: per joint (ddq lo, ddq hi, dq lo, dq hi, q min, q max). Returns the new
    (q, dq). Python floats: per joint the same IEEE operations in the same order as the former in-place
    numpy form (elementwise ops round the same), at a fraction of numpy's per-call cost on 7 numbers."""
    q_out, dq_out = [], []
    for qj, vj, rj, drj, (alo, ahi, vlo, vhi, qlo, qhi) in zip(q, dq, q_ref, dq_ref, bounds, strict=True):
        # saturations as comparisons (np.maximum then np.minimum's values, without two calls per clip)
        a = ((drj * tk_s + rj) - qj) * w2 + (drj - vj) * w2x
        a = alo if a < alo else ahi if a > ahi else a
        vj = vj + a * h_s
        vj = vlo if vj < vlo else vhi if vj > vhi else vj
        qj = qj + vj * h_s
        if qj < qlo:  # hard stops
            qj, vj = qlo, 0.0
        elif qj > qhi:
            qj, vj = qhi, 0.0
        q_out.append(qj)
        dq_out.append(vj)
    return q_out, dq_out


class SimArm:
    """Exoskeleton arm + the person wearing it (see the module docstring for the physics)."""

    def __init__(self, side: str, cfg: ArmConfig, subject: str = "S1", seed: int = 1):
        self.side = side
        self.cfg = cfg
        self.subject = get_subject(subject)
        self.seed = int(seed)
        self.exo = ArmModel.load(side)
        ss = np.random.SeedSequence(self.seed)
        person_ss, noise_ss, motor_ss = ss.spawn(3)
        self.person = human_model(side, self.subject, np.random.default_rng(person_ss))
        self._noise_seed = noise_ss
        self._motor_seed = motor_ss
        self.variability = float(cfg["sim.variability"])
        self.dt_s = cfg.dt
        self.dt_ns = int(round(1e9 / float(cfg["loop.rate_hz"])))
        self.n_sub = max(int(cfg["sim.substeps"]), math.ceil(self.dt_s / H_MAX_S - 1e-9))
        self.h_s = self.dt_s / self.n_sub
        self.w_servo = 2.0 * math.pi * float(cfg["sim.servo_bandwidth_hz"])
        self.dq_max = np.asarray(cfg["limits.dq_max"], dtype=float)
        self.ddq_max = DRIVE_ACCEL_FACTOR * np.asarray(cfg["limits.ddq_max"], dtype=float)
        self.q_min, self.q_max = self.exo.q_min, self.exo.q_max
        noise = float(cfg["sim.sensor_noise"])
        self._bias_step = BIAS_WALK * math.sqrt(self.dt_s)       # bias random-walk std per period
        self.noise_std = noise * np.array([1.0, 1.0, 1.0, TORQUE_NOISE_ARM_M, TORQUE_NOISE_ARM_M, TORQUE_NOISE_ARM_M])
        self._e_ids = [self.exo.frame_ids[SENSOR_FRAMES[s]] for s in SENSORS]
        self._h_ids = [self.person.frame_ids[SENSOR_FRAMES[s]] for s in SENSORS]
        # the cuffs' physics runs on a private copy of the exo's model with one more frame per cuff, the
        # strap point: the person's attachment frame at reset, fixed to the exo's sensor frame (placed
        # at reset); pinocchio then gives its pose and velocity (the strap point's motion) directly
        self._cuff_model = pin.Model(self.exo.model)
        self._s_ids = [self._cuff_model.addFrame(pin.Frame(
            f"{s}_strap", self._cuff_model.frames[i].parentJoint, i, self._cuff_model.frames[i].placement,
            pin.FrameType.OP_FRAME)) for s, i in zip(SENSORS, self._e_ids, strict=True)]
        self._cuff_data = self._cuff_model.createData()
        cuffs = cuff_parameters(self.subject)  # exo_sim.person.CUFFS fitted to the subject
        # per cuff (rows upper, forearm, handle), as (3, 1) columns to scale the (3, 3) per-cuff vectors
        k0, d0, c, kr, cr = (np.array([[cuffs[s][k]] for s in SENSORS]) for k in ("k0", "d0", "c", "kr", "cr"))
        self._k0, self._inv_d0sq, self._c, self._kr, self._cr = k0, 1.0 / d0**2, c, kr, cr
        #: (R (3, 3), p (3,) m) of the sensor frames and strap points (exo) and of the attachment frames
        #: (person), base frame: views into pinocchio's ``data.oMf``, so every forward kinematics refreshes
        #: them (no per-substep lookup)
        oMf_c, oMf_h = self._cuff_data.oMf, self.person.data.oMf
        self._exo_pose = [(oMf_c[i].rotation, oMf_c[i].translation) for i in self._e_ids]
        self._strap_pose = [(oMf_c[i].rotation, oMf_c[i].translation) for i in self._s_ids]
        self._hum_pose = [(oMf_h[i].rotation, oMf_h[i].translation) for i in self._h_ids]
        #: per joint (ddq lo, ddq hi, dq lo, dq hi, q min, q max) as Python floats for _servo_substep
        self._servo_bounds = tuple(zip((-self.ddq_max).tolist(), self.ddq_max.tolist(), (-self.dq_max).tolist(),
                                       self.dq_max.tolist(), self.q_min.tolist(), self.q_max.tolist(), strict=True))
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self, q0: np.ndarray | None = None) -> None:
        """Person relaxed at ``q0`` (rad; default the protocol start posture), exo at the same pose and
        at rest, straps tightened (zero cuff force), sensors tared (bias 0), time 0, no cue."""
        q0 = start_posture(self.side) if q0 is None else np.asarray(q0, dtype=float)
        if q0.shape != (N_JOINTS,) or not np.isfinite(q0).all():
            raise ExoError(f"SimArm.reset: q0 must be 7 finite joint angles (rad), got {q0!r}")
        q0 = self.exo.clip(q0)
        self.t_ns = 0
        self.q = q0.copy()
        self.dq = np.zeros(N_JOINTS)
        self.human_q = q0.copy()
        self.human_dq = np.zeros(N_JOINTS)
        self._rng = np.random.default_rng(self._noise_seed)
        self._bias = np.zeros((len(SENSORS), 6))
        #: sensor bias (6,) N, N·m per sensor (rows of one (3, 6) array, advanced in place)
        self.bias = dict(zip(SENSORS, self._bias, strict=True))
        motor = np.random.default_rng(self._motor_seed)
        self.muscles = Muscles(self.subject, motor, self.variability)
        self.intent = Intent(self.person, self.subject, q0, motor, self.variability)
        self.cue_t_ns: int | None = None
        #: how long (s) the drives have been braked without a break (see GIVE_UP_S)
        self.held_s = 0.0
        self.muscle_torque = np.zeros(N_JOINTS)
        # strap the cuffs: each strap point is where the person's attachment frame is now, fixed to the
        # exo's sensor frame (the placement is relative to the sensor frame's parent joint)
        self._kinematics()
        frames, oMf_c, oMf_h = self._cuff_model.frames, self._cuff_data.oMf, self.person.data.oMf
        for e, s_id, h in zip(self._e_ids, self._s_ids, self._h_ids, strict=True):
            frames[s_id].placement = frames[e].placement * oMf_c[e].actInv(oMf_h[h])
        self._kinematics()
        self._evaluate()
        self._measure(noise=False)

    def set_time_ns(self, t_ns: int) -> None:
        """Move the simulation clock (e.g. a new person strapped in mid-session keeps the clock); the
        current sample carries the new time too."""
        self.t_ns = int(t_ns)
        if getattr(self, "_sample", None) is not None:
            self._sample["t_ns"] = self.t_ns

    @property
    def t_s(self) -> float:
        return self.t_ns * 1e-9

    # ------------------------------------------------------------------ inputs
    def set_cue(self, position_m: np.ndarray, duration_s: float, t_ns: int | None = None) -> None:
        """The person starts (now, at the current simulation time; ``t_ns`` is the cue's stamp, kept in
        :attr:`cue_t_ns`) a minimum-jerk reach moving the exo's tip to ``position_m`` (3,) m (base
        frame) over ``duration_s`` (s), then corrects visually until within the aim deadband."""
        p = np.asarray(position_m, dtype=float)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise ExoError(f"SimArm.set_cue: position must be 3 finite numbers (m), got {position_m!r}")
        if not (math.isfinite(duration_s) and duration_s >= 0.0):
            raise ExoError(f"SimArm.set_cue: duration_s must be >= 0, got {duration_s!r}")
        self.cue_t_ns = t_ns
        self.intent.plan(p, duration_s, self.t_s, self.human_tip_position(), self.tip_position())

    def step(self, q_ref: np.ndarray, dq_ref: np.ndarray, hold: bool) -> None:
        """Advance one control period with the drives tracking ``q_ref`` (rad) / ``dq_ref`` (rad/s), or
        braked if ``hold``."""
        q_ref = np.asarray(q_ref, dtype=float)
        dq_ref = np.asarray(dq_ref, dtype=float)
        if q_ref.shape != (N_JOINTS,) or dq_ref.shape != (N_JOINTS,):
            raise SafetyError(f"SimArm.step: q_ref/dq_ref must have shape (7,), got {q_ref.shape}/{dq_ref.shape}")
        if not (np.isfinite(q_ref).all() and np.isfinite(dq_ref).all()):
            raise SafetyError("SimArm.step: non-finite q_ref/dq_ref refused by the drives")
        # a person whose exoskeleton stays stopped gives up the move after GIVE_UP_S and relaxes where
        # they are (without this, a held arm with a plan pushes on for ever and its cuff forces stay
        # above the wrench limit: the arm could never be re-armed, which no person would do)
        self.held_s = self.held_s + self.dt_s if hold else 0.0
        if self.held_s >= GIVE_UP_S and self.intent.target_m is not None:
            self.intent.hold(self.human_q)
        self.intent.update(self.t_s, self.dt_s, self.tip_position())
        self.muscles.advance(self.dt_s)
        t0_s = self.t_s
        h, w = self.h_s, self.w_servo
        w2, w2x = w * w, 2.0 * w
        q_d0, dq_d = self.intent.q_d - self.intent.dq_d * self.dt_s, self.intent.dq_d
        q, dq = self.q, self.dq
        if hold:
            dq[:] = 0.0
        else:
            ql, dql, rl, drl = q.tolist(), dq.tolist(), q_ref.tolist(), dq_ref.tolist()
        for k in range(self.n_sub):
            tk = k * h
            # exoskeleton drives (non-backdrivable position servos); braked: dq = 0, q frozen
            if not hold:
                ql, dql = _servo_substep(ql, dql, rl, drl, tk, h, w2, w2x, self._servo_bounds)
                q[:] = ql
                dq[:] = dql
            # person (semi-implicit Euler on the forces of the current state)
            qd_t = q_d0 + dq_d * (tk + h)
            self.muscle_torque = self.muscles.torque(self._g_h, self.human_q, self.human_dq, qd_t, dq_d, t0_s + tk)
            ddq = pin.aba(self.person.model, self.person.data, self.human_q, self.human_dq,
                          self.muscle_torque + self._tau_cuff_h)
            self.human_dq = self.human_dq + h * ddq
            self.human_q = self.human_q + h * self.human_dq
            self._kinematics()
            self._evaluate(full=k == self.n_sub - 1)
        self.t_ns += self.dt_ns
        self._measure(noise=True)

    # ------------------------------------------------------------------ physics internals
    def _kinematics(self) -> None:
        """Forward kinematics of the exo (with the strap points) and of the person at the current state:
        poses (the views), strap and attachment velocities (3, 6) [v, w] m/s, rad/s (world axes, at the
        frame origins), the person's attachment Jacobians (3, 6, 7) and gravity torque (7,) N·m."""
        mc, dc = self._cuff_model, self._cuff_data
        pin.forwardKinematics(mc, dc, self.q, self.dq)
        pin.updateFramePlacements(mc, dc)
        self._strap_vel = np.array([pin.getFrameVelocity(mc, dc, i, _LWA).vector for i in self._s_ids])
        mh, dh = self.person.model, self.person.data
        pin.computeJointJacobians(mh, dh, self.human_q)
        pin.forwardKinematics(mh, dh, self.human_q, self.human_dq)
        pin.updateFramePlacements(mh, dh)
        self._hum_vel = np.array([pin.getFrameVelocity(mh, dh, i, _LWA).vector for i in self._h_ids])
        self._hum_jac = np.array([pin.getFrameJacobian(mh, dh, i, _LWA) for i in self._h_ids])
        self._g_h = pin.computeGeneralizedGravity(mh, dh, self.human_q).copy()

    def _evaluate(self, full: bool = True) -> None:
        """Cuff wrenches at the current state: on the person (joint torques) always; with ``full`` also
        on the exo (sensor frame, truth) and the power the person puts into the exo at each cuff (only
        the last substep of a period needs them). The three cuffs at once, as rows of (3, 3) arrays: a
        numpy call costs the same on 3 or 9 numbers."""
        d = np.array([p for _, p in self._hum_pose])
        d -= np.array([p for _, p in self._strap_pose])           # strap point -> attachment (m, world)
        dd = (d * d).sum(axis=1, keepdims=True)                     # |d|^2 per cuff, (3, 1)
        dv = self._hum_vel - self._strap_vel                        # attachment - strap point [v, w]
        f_h = -(self._k0 * (1.0 + dd * self._inv_d0sq)) * d - self._c * dv[:, :3]   # exo -> person (N, world)
        R_s, R_h = np.array([R for R, _ in self._strap_pose]), np.array([R for R, _ in self._hum_pose])
        R_err = R_s @ R_h.transpose(0, 2, 1)
        t_h = self._kr * np.array([pin.log3(R) for R in R_err]) - self._cr * dv[:, 3:]  # exo -> person (N·m)
        w_h = np.concatenate((f_h, t_h), axis=1)                    # (3, 6)
        # sum_s J_s^T w_s as one (18, 7)^T (18,) product
        self._tau_cuff_h = self._hum_jac.reshape(len(SENSORS) * 6, N_JOINTS).T @ w_h.reshape(-1)
        if not full:
            return
        # on the exo: the person's force at the strap point, its moment about the sensor origin
        r0 = np.array([p for _, p in self._strap_pose])
        r0 -= np.array([p for _, p in self._exo_pose])            # strap point from the sensor origin (world)
        m_e = _cross_rows(f_h, r0) - t_h                           # person -> exo moment about the sensor origin
        R_e = np.array([R for R, _ in self._exo_pose])
        wrench = np.concatenate((-(f_h[:, None, :] @ R_e)[:, 0], (m_e[:, None, :] @ R_e)[:, 0]), axis=1)
        self._cuff_wrench = wrench                                 # (3, 6) in the sensor frames
        self.cuff_wrench: dict[str, np.ndarray] = dict(zip(SENSORS, wrench, strict=True))
        # power person -> exo: -(f . v_att + t . w_e) = -(w_h . [v_att, w_e])
        self.cuff_power: dict[str, float] = dict(zip(SENSORS, (-(w_h * self._strap_vel).sum(axis=1)).tolist(),
                                                     strict=True))
        self.cuff_displacement: dict[str, float] = dict(zip(SENSORS, np.sqrt(dd[:, 0]).tolist(), strict=True))

    def _measure(self, noise: bool) -> None:
        """The sensors' reading of the cuff wrenches: + bias random walk + white noise (one draw of
        3 x (6 bias + 6 noise) normals: the same stream, in the same order, as one draw per vector),
        clipped to the calibrated range (``FLAG_SATURATED`` beyond it)."""
        w = self._cuff_wrench.copy()                               # (3, 6)
        if noise:
            z = self._rng.standard_normal(6 * 2 * len(SENSORS)).reshape(len(SENSORS), 2, 6)
            step = z[:, 0]
            step *= self._bias_step
            self._bias += step                                     # in place: self.bias's rows follow
            w += self._bias
            noise_w = z[:, 1]
            noise_w *= self.noise_std
            w += noise_w
        sat = np.abs(w) > SENSOR_RANGE
        np.maximum(w, _SENSOR_LO, out=w)
        np.minimum(w, SENSOR_RANGE, out=w)
        self._sample = {"t_ns": self.t_ns, "q": self.q.copy(), "dq": self.dq.copy(),
                        "wrench": dict(zip(SENSORS, w, strict=True)),
                        "flags": {s: FLAG_SATURATED if f else 0
                                  for s, f in zip(SENSORS, sat.any(axis=1).tolist(), strict=True)}}

    # ------------------------------------------------------------------ outputs
    def sample(self, seq: int = 0) -> SensorSample:
        """What the hardware measured now, as sensor_io publishes it: ``t_ns`` sim time, ``q`` (7,) rad,
        ``dq`` (7,) rad/s, ``wrench`` {sensor: (6,) N, N·m in the sensor frame}, ``flags`` {sensor: int};
        ``seq`` is the caller's cycle counter. Fresh arrays."""
        s = self._sample
        return SensorSample(arm=self.side, seq=seq, t_ns=int(s["t_ns"]), q=s["q"].copy(), dq=s["dq"].copy(),
                            wrench={k: np.array(v, dtype=np.float64) for k, v in s["wrench"].items()},
                            flags={k: int(v) for k, v in s["flags"].items()})

    def tip_position(self) -> np.ndarray:
        """Exoskeleton tip (grip centre) position (3,) m, base frame."""
        return self.exo.tip_position(self.q)

    def human_tip_position(self) -> np.ndarray:
        """The person's grip centre (3,) m, base frame."""
        return self.person.frame_pose(self.human_q, TIP_FRAME)[1]

    def true_joint_torque(self) -> np.ndarray:
        """Γ (7,) N·m: the true joint torques of the person's cuff wrenches on the exo (sum_s J_s^T F_s)."""
        J = self.exo.sensor_jacobians(self.q)
        return sum(J[s].T @ self.cuff_wrench[s] for s in SENSORS)
