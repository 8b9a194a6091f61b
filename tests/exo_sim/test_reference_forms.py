"""The fast forms of the simulation's hot paths against the forms they replaced (kept here as the
references): the same quantities to within rounding (stated tolerances; measured maxima in the comments)."""

from __future__ import annotations

import numpy as np
import pytest

from exo_ul8.model import _GRAM_MIN_DET_RATIO, ArmModel, dls_ik_step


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
