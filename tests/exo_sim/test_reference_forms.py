"""The fast forms of the simulation's hot paths against the forms they replaced (kept here as the
references): the same quantities to within rounding (stated tolerances; measured maxima in the comments)."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from exo_sim import SimArm
from exo_sim.person import cuff_parameters
from exo_ul8 import SENSORS
from exo_ul8.config import load_config
from exo_ul8.model import _GRAM_MIN_DET_RATIO, SENSOR_FRAMES, ArmModel, dls_ik_step
from exo_ul8.protocol import target_positions

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
CFG = {side: load_config().arm(side).with_changes({"sim.variability": 0.0}) for side in ("right", "left")}


def dls_ik_step_svd(J_pos: np.ndarray, err_m: np.ndarray, q: np.ndarray, q_pref: np.ndarray,
                    damping_m: float = 0.02, posture_gain: float = 0.1) -> np.ndarray:
    """The former dls_ik_step: the null-space projector from numpy's SVD pseudo-inverse."""
    A = J_pos @ J_pos.T + (damping_m * damping_m) * np.eye(3)
    N = np.eye(J_pos.shape[1]) - np.linalg.pinv(J_pos, rcond=1e-6) @ J_pos
    return J_pos.T @ np.linalg.solve(A, err_m) + N @ (posture_gain * (q_pref - q))


def _gram_ratio(J: np.ndarray) -> float:
    G = J @ J.T
    return float(np.linalg.det(G) / np.trace(G) ** 3)


@pytest.mark.parametrize("side", ["right", "left"])
def test_dls_ik_step_closed_form_matches_the_svd_form(side):
    """Random postures (joint ranges widened by 0.1 rad, as the intent's clip allows), errors of up to
    a few cm and posture preferences, both parameter sets in use (intent: 0.01 / 0.02; ik_position:
    the defaults). Measured: max 1.4e-13 rad over 20 000 postures."""
    model = ArmModel.load(side)
    rng = np.random.default_rng(11)
    closed = 0
    for _ in range(2000):
        q = model.q_min - 0.1 + (model.q_max - model.q_min + 0.2) * rng.uniform(size=7)
        q_pref = model.q_min + (model.q_max - model.q_min) * rng.uniform(size=7)
        J = model.frame_jacobian(q, "tip", "world_aligned")[:3]
        err = 0.03 * rng.normal(size=3)
        closed += _gram_ratio(J) > _GRAM_MIN_DET_RATIO
        for kw in ({"damping_m": 0.01, "posture_gain": 0.02}, {}):
            np.testing.assert_allclose(dls_ik_step(J, err, q, q_pref, **kw), dls_ik_step_svd(J, err, q, q_pref, **kw),
                                       rtol=0.0, atol=1e-11)
    assert closed > 1900  # the closed form is what runs (not the fallback)


def test_dls_ik_step_falls_back_to_the_svd_form_at_a_singularity():
    """Elbow straight, arm hanging: the tip's Jacobian has rank 2 (no motion along the limb)."""
    model = ArmModel.load("right")
    q = np.zeros(7)
    J = model.frame_jacobian(q, "tip", "world_aligned")[:3]
    assert np.linalg.matrix_rank(J) == 2
    err, q_pref = np.array([0.01, -0.02, 0.005]), np.full(7, 0.2)
    np.testing.assert_array_equal(dls_ik_step(J, err, q, q_pref), dls_ik_step_svd(J, err, q, q_pref))
    # near it (elbow flexed 1e-4 rad) the closed form would lose digits: the fallback still runs
    q[3] = 1e-4
    J = model.frame_jacobian(q, "tip", "world_aligned")[:3]
    assert _gram_ratio(J) < _GRAM_MIN_DET_RATIO
    np.testing.assert_array_equal(dls_ik_step(J, err, q, q_pref), dls_ik_step_svd(J, err, q, q_pref))


def _cuff_wrenches_per_cuff(exo, person, q, dq, human_q, human_dq, rest, cuffs):
    """The former SimArm._kinematics + _evaluate: one cuff at a time, the strap point as the sensor
    frame's pose times the rest offset ``rest[s] = (R, p)`` taken at reset. Returns (tau on the person
    (7,), {s: wrench (6,) in the sensor frame}, {s: power W}, {s: strap displacement m})."""
    me, de = exo.model, exo.data
    pin.forwardKinematics(me, de, q, dq)
    pin.updateFramePlacements(me, de)
    mh, dh = person.model, person.data
    pin.computeJointJacobians(mh, dh, human_q)
    pin.forwardKinematics(mh, dh, human_q, human_dq)
    pin.updateFramePlacements(mh, dh)
    tau_h, wrench, power, disp = np.zeros(7), {}, {}, {}
    for s in SENSORS:
        e, h = exo.frame_ids[SENSOR_FRAMES[s]], person.frame_ids[SENSOR_FRAMES[s]]
        Re, pe, Rh, ph = de.oMf[e].rotation, de.oMf[e].translation, dh.oMf[h].rotation, dh.oMf[h].translation
        ve, vh = pin.getFrameVelocity(me, de, e, LWA).vector, pin.getFrameVelocity(mh, dh, h, LWA).vector
        c = cuffs[s]
        r0 = Re @ rest[s][1]
        d = ph - pe - r0
        dd = float(d @ d)
        v_att = ve[:3] + np.cross(ve[3:], r0)
        f_h = -(c["k0"] * (1.0 + dd / c["d0"] ** 2)) * d - c["c"] * (vh[:3] - v_att)
        t_h = c["kr"] * pin.log3(Re @ rest[s][0] @ Rh.T) + c["cr"] * (ve[3:] - vh[3:])
        tau_h += pin.getFrameJacobian(mh, dh, h, LWA).T @ np.concatenate((f_h, t_h))
        m_e = np.cross(f_h, r0) - t_h
        wrench[s] = np.concatenate((-(f_h @ Re), m_e @ Re))
        power[s] = -float(f_h @ v_att + t_h @ ve[3:])
        disp[s] = math.sqrt(dd)
    return tau_h, wrench, power, disp


@pytest.mark.parametrize(("side", "subject", "hold"), [("right", "S1", False), ("left", "S3", False),
                                                       ("right", "S2", True)])
def test_batched_cuffs_with_strap_frames_match_the_per_cuff_form(side, subject, hold):
    """SimArm's cuff physics (the three cuffs as rows of arrays, the strap points as frames of the exo
    model) against the former per-cuff form on the states of a reach (free, or braked so the person
    pushes hard). Measured: max 1.1e-12 N / N·m (sensor wrench), 2.3e-13 N·m (person's joints),
    4e-14 W, 1.1e-16 m."""
    sim = SimArm(side, CFG[side], subject=subject, seed=6)
    exo, person = ArmModel.load(side), ArmModel(side, sim.person.urdf)  # own data: sim's views untouched
    cuffs = cuff_parameters(sim.subject)
    # the rest offsets as the former reset took them: the attachment pose in the sensor frame
    exo_T = exo.forward_kinematics(sim.q)
    hum_T = person.forward_kinematics(sim.human_q)
    rest = {}
    for s in SENSORS:
        Te, Th = exo_T[SENSOR_FRAMES[s]], hum_T[SENSOR_FRAMES[s]]
        rest[s] = (Te[:3, :3].T @ Th[:3, :3], Te[:3, :3].T @ (Th[:3, 3] - Te[:3, 3]))
    sim.set_cue(target_positions(side)[5], 0.8, 0)
    q_ref = sim.q.copy()
    worst = {"wrench": 0.0, "tau": 0.0, "power": 0.0, "disp": 0.0}
    for k in range(120):
        dq_ref = 0.2 * np.sin(np.arange(7) + 0.05 * k)
        sim.step(q_ref, dq_ref, hold)
        q_ref = q_ref + sim.dt_s * dq_ref
        tau, wrench, power, disp = _cuff_wrenches_per_cuff(exo, person, sim.q, sim.dq, sim.human_q,
                                                           sim.human_dq, rest, cuffs)
        worst["tau"] = max(worst["tau"], float(np.abs(sim._tau_cuff_h - tau).max()))
        for s in SENSORS:
            worst["wrench"] = max(worst["wrench"], float(np.abs(sim.cuff_wrench[s] - wrench[s]).max()))
            worst["power"] = max(worst["power"], abs(sim.cuff_power[s] - power[s]))
            worst["disp"] = max(worst["disp"], abs(sim.cuff_displacement[s] - disp[s]))
    assert max(np.abs(w).max() for w in sim.cuff_wrench.values()) > 1.0  # real forces, not zeros
    assert worst["wrench"] < 1e-9 and worst["tau"] < 1e-9 and worst["power"] < 1e-9 and worst["disp"] < 1e-12
