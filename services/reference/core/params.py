"""Validated, precomputed parameters of one arm's reference generator (:class:`ReferenceParams`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from exo_ul8.config import SPEC, ArmConfig

#: readings of scheme B's output (``reference.first_order.output``), as the config declares them
OUTPUTS: tuple[str, ...] = SPEC["reference.first_order.output"].choices or ()


def _arr(cfg: ArmConfig, key: str) -> np.ndarray:
    """A (7,) config vector as its own float64 array (the config's may be shared)."""
    return np.array(cfg[key], dtype=np.float64)


@dataclass(frozen=True, eq=False)
class ReferenceParams:
    """Validated, precomputed parameters of one arm's reference generator (from an ArmConfig)."""

    dt: float  #: control period, s
    scheme: str  #: "A" | "B"
    output: str  #: scheme-B reading, "velocity" | "position"
    kp: np.ndarray  #: rad/s per N·m
    kd: np.ndarray  #: rad per N·m
    a_filt: float  #: exp(-2π f Δt)
    one_minus_a: float  #: 1 - a_filt
    kd_dt: np.ndarray  #: kd / Δt, rad/s per N·m
    inv_dt: float  #: 1 / Δt, 1/s
    tau: np.ndarray  #: s
    gain: np.ndarray  #: A, (rad/s)/(N·m) for "velocity", rad/(N·m) for "position"
    e_fo: np.ndarray  #: exp(-Δt/τ)
    b_fo: np.ndarray  #: A (1 - exp(-Δt/τ))
    coast: np.ndarray  #: Δt / (1 - exp(-Δt/τ)), s (anchor placement at a bumpless switch)
    q_min: np.ndarray  #: rad
    q_max: np.ndarray  #: rad
    dq_max: np.ndarray  #: rad/s
    ddq_max: np.ndarray  #: rad/s^2
    dv: np.ndarray  #: ddq_max Δt, rad/s per cycle
    soft_margin: np.ndarray  #: reference.soft_limit_margin, rad (0 = no soft zone at that joint)
    stiffness: np.ndarray  #: mirror.stiffness, (rad/s)/rad
    k_track: np.ndarray  #: effective mirror spring min(stiffness, 1/Δt), (rad/s)/rad

    @classmethod
    def from_config(cls, cfg: ArmConfig) -> ReferenceParams:
        """Precompute from ``loop.rate_hz``, ``reference.*``, ``limits.*`` and ``mirror.stiffness`` of a
        validated ArmConfig (types, shapes, ranges, enums and q_min < q_max are :data:`exo_ul8.config.SPEC`'s
        and the config's cross-checks, not repeated here)."""
        rate = float(cfg["loop.rate_hz"])
        dt = 1.0 / rate
        f_hz = float(cfg["reference.pd.filter_hz"])
        tau = _arr(cfg, "reference.first_order.tau")
        gain = _arr(cfg, "reference.first_order.gain")
        kd = _arr(cfg, "reference.pd.kd")
        ddq_max = _arr(cfg, "limits.ddq_max")
        stiffness = _arr(cfg, "mirror.stiffness")
        one_minus_e = -np.expm1(-dt / tau)
        return cls(
            dt=dt, scheme=str(cfg["reference.scheme"]), output=str(cfg["reference.first_order.output"]),
            kp=_arr(cfg, "reference.pd.kp"), kd=kd,
            a_filt=math.exp(-2.0 * math.pi * f_hz * dt), one_minus_a=-math.expm1(-2.0 * math.pi * f_hz * dt),
            kd_dt=kd / dt, inv_dt=rate, tau=tau, gain=gain, e_fo=1.0 - one_minus_e,
            b_fo=gain * one_minus_e, coast=dt / one_minus_e, q_min=_arr(cfg, "limits.q_min"),
            q_max=_arr(cfg, "limits.q_max"), dq_max=_arr(cfg, "limits.dq_max"),
            ddq_max=ddq_max, dv=ddq_max * dt, soft_margin=_arr(cfg, "reference.soft_limit_margin"),
            stiffness=stiffness, k_track=np.minimum(stiffness, rate),
        )
