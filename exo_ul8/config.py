"""Configuration (docs/architecture.md, config): one TOML file per deployment, overridable per arm.

    cfg = load_config("deploy/config/default.toml")   # -> DeploymentConfig
    rc = cfg.arm("right")                              # -> ArmConfig (defaults < file < [right])
    rc["reference.pd.kp"]                              # numpy array (7,)
    rc.reference.pd.kp                                 # same, attribute access
    rc2 = rc.with_changes({"reference.pd.kp": [...]})  # validated copy (live changes)

Unknown keys, wrong lengths, wrong types and out-of-range values raise :class:`ConfigError` whose
message names the dotted key. Every key, its unit, range and default lives in :data:`SPEC` below:
the one place a config name is declared.
"""

from __future__ import annotations

import copy
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from exo_ul8 import ARMS, N_JOINTS, SENSORS, check_arm
from exo_ul8.errors import ConfigError

_D = math.pi / 180.0


@dataclass(frozen=True)
class Field:
    """One config key: ``kind`` is float|int|str|bool; ``shape`` () scalar, (7,) vector, (7, 3) matrix."""

    kind: str
    default: Any
    shape: tuple[int, ...] = ()
    lo: float | tuple[float, ...] | None = None  #: a scalar, or one bound per element (vectors)
    hi: float | tuple[float, ...] | None = None
    choices: tuple[str, ...] | None = None
    unit: str = ""
    doc: str = ""
    pattern: str | None = None  #: str fields: the value must match this regular expression in full


def _v7(default, lo=None, hi=None, unit="", doc=""):
    return Field("float", list(default), (N_JOINTS,), lo, hi, unit=unit, doc=doc)


# Mechanical joint ranges of the model (docs/model.md), degrees: the hard position limits. The model's
# URDF is built from them; ``limits.q_min/q_max`` may only narrow them.
Q_MIN_DEG = [0.0, -10.0, -10.0, 0.0, -25.0, -30.0, -30.0]
Q_MAX_DEG = [90.0, 70.0, 85.0, 90.0, 30.0, 10.0, 30.0]
#: The drives' maxima at the joint (output of the gear), the hard velocity (rad/s) and acceleration
#: (rad/s^2) limits: written into the model's URDF (``<limit velocity>``), enforced by sensor_io's guard
#: on every reference, and the upper bounds of ``limits.dq_max`` / ``limits.ddq_max`` (docs/safety.md).
DRIVE_DQ_MAX = (3.0, 3.0, 3.0, 3.0, 4.0, 4.0, 4.0)
DRIVE_DDQ_MAX = (20.0, 20.0, 20.0, 25.0, 30.0, 30.0, 30.0)
_Q_MIN = tuple(d * _D for d in Q_MIN_DEG)
_Q_MAX = tuple(d * _D for d in Q_MAX_DEG)
#: the most modes an IMM bank may have (``estimator.kalman.imm_modes``), and the bounds of its rate
#: model (``imm_rate_tau_s`` s, ``imm_rate_share``)
IMM_MODES_MAX = 16
IMM_RATE_TAU_MAX_S = 1.0
IMM_RATE_SHARE_MAX = 0.99
#: the longest stale window (s) ``watchdog.stale_cycles`` may give at ``loop.rate_hz`` (docs/safety.md)
MAX_STALE_WINDOW_S = 0.1
# Table I (N·m): positive rotation = second column, negative rotation = third column.
TABLE_I_POS = [14.49, 13.13, 11.59, 10.75, 3.39, 2.11, 2.67]
TABLE_I_NEG = [15.62, 8.90, 11.63, 8.76, 1.42, 1.55, 1.98]
#: default white-noise std per wrench axis [fx fy fz tx ty tz] (N, N·m) of ``estimator.kalman.sensor_noise_*``:
#: an ATI Mini40-class sensor's resolution order (0.15 N force, 0.05 m x that in torque)
SENSOR_NOISE_DEFAULT = [0.15, 0.15, 0.15, 0.0075, 0.0075, 0.0075]
#: default spectral density of the wrench-rate derivative per axis (N^2/s^3, (N·m)^2/s^3) of
#: ``estimator.kalman.q_wrench_rate_*`` (wrench_order 2): within the range the simulated subjects' tunings gave
#: (force axes 875-1.4e5, torque axes 0.03-5.9: docs/tuning.md), torque = (0.05 m)^2 x force as in
#: SENSOR_NOISE_DEFAULT
WRENCH_RATE_Q_DEFAULT = [1000.0, 1000.0, 1000.0, 2.5, 2.5, 2.5]
#: how the docs of per-sensor keys name each sensor
_SENSOR_NAME = {"upper": "upper-arm", "forearm": "forearm", "handle": "handle"}

SPEC: dict[str, Field] = {
    "loop.rate_hz": Field("float", 100.0, lo=10.0, hi=5000.0, unit="Hz", doc="control/sample rate"),
    "estimator.scheme": Field("str", "A", choices=("A", "B")),
    "estimator.hyper_gains.alpha": Field(
        "float",
        [[0.4, 0.3, 0.3]] * 3 + [[0.0, 0.5, 0.5]] * 2 + [[0.0, 0.0, 1.0]] * 2,
        (N_JOINTS, 3), 0.0, 10.0, doc="eq. 4 hyper gains, rows j1..j7, columns [upper, forearm, handle]",
    ),
    "estimator.kalman.q": _v7([400.0] * 7, 1e-9, 1e9, "(N·m)^2/s", "process noise Q_Γ diagonal"),
    "estimator.kalman.r_upper": Field("float", [4.0] * 3, (3,), 1e-9, 1e9, unit="(N·m)^2"),
    "estimator.kalman.r_forearm": Field("float", [4.0] * 5, (5,), 1e-9, 1e9, unit="(N·m)^2"),
    "estimator.kalman.r_handle": Field("float", [4.0] * 7, (7,), 1e-9, 1e9, unit="(N·m)^2"),
    "estimator.kalman.model": Field(
        "str", "paper", choices=("paper", "per_cuff", "wrench"),
        doc="scheme B measurement model: paper (eq. 8-17, state Γ), per_cuff (beyond the paper: state = "
            "the 15 per-cuff contributions, Γ̂ = their sum) or wrench (beyond the paper: state = the 3 sensors' "
            "wrenches, R = diag(sensor_noise_s^2), Γ̂ = Σ_s J_s^T x̂_s; docs/tuning.md)"),
    "estimator.kalman.q_upper": Field("float", [400.0] * 3, (3,), 1e-9, 1e9, unit="(N·m)^2/s",
                                      doc="per_cuff model: process noise of (Ju^T Fu)_1:3"),
    "estimator.kalman.q_forearm": Field("float", [400.0] * 5, (5,), 1e-9, 1e9, unit="(N·m)^2/s",
                                        doc="per_cuff model: process noise of (Jf^T Ff)_1:5"),
    "estimator.kalman.q_handle": Field("float", [400.0] * 7, (7,), 1e-9, 1e9, unit="(N·m)^2/s",
                                       doc="per_cuff model: process noise of (Jw^T Fw)_1:7"),
    "estimator.kalman.q_wrench_upper": Field(
        "float", [100.0, 100.0, 100.0, 1.0, 1.0, 1.0], (6,), 1e-9, 1e9, unit="N^2/s (fx fy fz), (N·m)^2/s (tx ty tz)",
        doc="wrench model: process noise of the upper-arm sensor's wrench per axis (a random walk each)"),
    "estimator.kalman.q_wrench_forearm": Field(
        "float", [100.0, 100.0, 100.0, 1.0, 1.0, 1.0], (6,), 1e-9, 1e9, unit="N^2/s (fx fy fz), (N·m)^2/s (tx ty tz)",
        doc="wrench model: process noise of the forearm sensor's wrench per axis"),
    "estimator.kalman.q_wrench_handle": Field(
        "float", [100.0, 100.0, 100.0, 1.0, 1.0, 1.0], (6,), 1e-9, 1e9, unit="N^2/s (fx fy fz), (N·m)^2/s (tx ty tz)",
        doc="wrench model: process noise of the handle sensor's wrench per axis"),
    "estimator.kalman.wrench_order": Field(
        "int", 1, lo=1, hi=2,
        doc="wrench model: 1 = a random walk per wrench axis (q_wrench_*), 2 = constant rate per axis, state "
            "[F; dF/dt], white-noise rate derivative of spectral density q_wrench_rate_* (docs/tuning.md)"),
    **{f"estimator.kalman.q_wrench_rate_{s}": Field(
        "float", WRENCH_RATE_Q_DEFAULT, (6,), 1e-9, 1e12, unit="N^2/s^3 (fx fy fz), (N·m)^2/s^3 (tx ty tz)",
        doc=f"wrench_order 2: spectral density of the {_SENSOR_NAME[s]} sensor's wrench-rate derivative per axis")
       for s in SENSORS},
    "estimator.kalman.q_adapt_tau_s": Field(
        "float", 0.0, lo=0.0, hi=60.0, unit="s",
        doc="wrench model only: window of the innovation-adaptive process noise (Mohamed & Schwarz 1999: "
            "Q = K C K^T, C the innovation variance over this exponential window); 0 = fixed Q"),
    "estimator.kalman.q_adapt_bounds": Field(
        "float", [0.1, 10.0], (2,), 1e-3, 1e3,
        doc="the adaptive Q stays within [lower, upper] x q_wrench_* (lower <= 1 <= upper)"),
    "estimator.kalman.imm_modes": Field(
        "int", 0, lo=0, hi=IMM_MODES_MAX,
        doc="wrench model, order 1: the number of modes of the interacting-multiple-model bank (Blom & "
            "Bar-Shalom 1988; docs/tuning.md): random walks whose q_wrench_* is scaled by imm_q_range, one "
            "Markov mode shared by the 18 axes; 0 = off (one fixed Q); 1 is refused"),
    "estimator.kalman.imm_q_range": Field(
        "float", [0.01, 10.0], (2,), 1e-4, 1e4,
        doc="the IMM bank's factors on q_wrench_*: imm_modes values geometrically from lower to upper"),
    "estimator.kalman.imm_rate_tau_s": Field(
        "float", 0.0, lo=0.0, hi=IMM_RATE_TAU_MAX_S, unit="s",
        doc="the IMM bank: correlation time of the force's rate, a first-order Markov state per axis (Singer "
            "1970, applied to the force); 0 = no rate (random walks)"),
    "estimator.kalman.imm_rate_share": Field(
        "float", 0.0, lo=0.0, hi=IMM_RATE_SHARE_MAX,
        doc="the IMM bank with a rate: the share of each mode's random-walk increment the rate carries "
            "(0 with imm_rate_tau_s = 0)"),
    "estimator.kalman.imm_p_stay": Field(
        "float", 0.97, lo=0.5, hi=0.9999,
        doc="the IMM bank: probability per step that the mode stays (else any other mode, equally likely)"),
    "estimator.kalman.r_model": Field(
        "str", "diagonal", choices=("diagonal", "sensor"),
        doc="scheme B measurement noise: diagonal (the constant r_upper/r_forearm/r_handle) or sensor (per_cuff "
            "model only: R_k = J_s(q_k)^T diag(sensor_noise_s^2) J_s(q_k) per sensor block, the sensor noise "
            "mapped to the contributions at the sample's pose; docs/tuning.md)"),
    "estimator.kalman.sensor_noise_upper": Field(
        "float", SENSOR_NOISE_DEFAULT, (6,), 1e-6, 100.0, unit="N (fx fy fz), N·m (tx ty tz)",
        doc="r_model sensor and the wrench model: white-noise std of the upper-arm sensor per axis "
            "[fx fy fz tx ty tz], its frame"),
    "estimator.kalman.sensor_noise_forearm": Field(
        "float", SENSOR_NOISE_DEFAULT, (6,), 1e-6, 100.0, unit="N (fx fy fz), N·m (tx ty tz)",
        doc="r_model sensor: white-noise std of the forearm sensor per axis [fx fy fz tx ty tz], its frame"),
    "estimator.kalman.sensor_noise_handle": Field(
        "float", SENSOR_NOISE_DEFAULT, (6,), 1e-6, 100.0, unit="N (fx fy fz), N·m (tx ty tz)",
        doc="r_model sensor: white-noise std of the handle sensor per axis [fx fy fz tx ty tz], its frame"),
    "reference.scheme": Field("str", "A", choices=("A", "B")),
    "reference.mode": Field("str", "admittance", choices=("admittance", "mirror")),
    "reference.pd.kp": _v7([0.25, 0.25, 0.3, 0.35, 1.0, 1.5, 1.5], 0.0, 100.0, "rad/s/(N·m)"),
    "reference.pd.kd": _v7([0.001] * 7, 0.0, 10.0, "rad/(N·m)", "small: the derivative of a noisy Γ̂ is jerk"),
    "reference.pd.filter_hz": Field("float", 3.0, lo=0.01, hi=1000.0, unit="Hz"),
    "reference.first_order.tau": _v7([0.08] * 7, 1e-4, 100.0, "s"),
    "reference.first_order.gain": _v7([0.25, 0.25, 0.3, 0.35, 1.0, 1.5, 1.5], 0.0, 100.0, "(rad/s)/(N·m)"),
    "reference.first_order.output": Field("str", "velocity", choices=("velocity", "position")),
    "reference.soft_limit_margin": _v7(
        [5.0 * _D] * 7, 0.0, 20.0 * _D, "rad",
        "soft joint limit: within this of limits.q_min/q_max the velocity toward the limit is scaled by "
        "distance / margin (0 = off; the hard limiter acts either way)"),
    "limits.q_min": _v7(_Q_MIN, _Q_MIN, _Q_MAX, "rad", "within the model's joint range (only narrows it)"),
    "limits.q_max": _v7(_Q_MAX, _Q_MIN, _Q_MAX, "rad", "within the model's joint range (only narrows it)"),
    "limits.dq_max": _v7([1.5, 1.5, 1.5, 2.0, 2.5, 2.5, 2.5], 1e-3, DRIVE_DQ_MAX, "rad/s", "at most the drive maxima"),
    "limits.ddq_max": _v7([10.0, 10.0, 10.0, 12.0, 15.0, 15.0, 15.0], 1e-2, DRIVE_DDQ_MAX, "rad/s^2",
                          "at most the drive maxima"),
    "comfort.tau_max_pos": _v7(TABLE_I_POS, 1e-3, 1000.0, "N·m", "Table I, second column"),
    "comfort.tau_max_neg": _v7(TABLE_I_NEG, 1e-3, 1000.0, "N·m", "Table I, third column"),
    "watchdog.stale_cycles": Field("int", 3, lo=1, hi=10, unit="cycles",
                                   doc="no fresh input for this many cycles -> hold (at most 0.1 s)"),
    "safety.max_wrench_force": Field("float", 80.0, lo=1.0, hi=150.0, unit="N",
                                     doc="a sensor's |force| above this -> hold"),
    "safety.max_wrench_torque": Field("float", 4.0, lo=0.1, hi=10.0, unit="N·m",
                                      doc="a sensor's |torque| above this -> hold"),
    "safety.max_tracking_error": Field("float", 0.35, lo=0.01, hi=0.5, unit="rad",
                                       doc="|q_ref - q| above this -> hold (drive not following)"),
    "mirror.leader": Field("str", "left", choices=ARMS),
    "mirror.assist": Field("float", 1.0, lo=0.0, hi=1.0, doc="1 = follow strictly, 0 = own admittance"),
    "mirror.stiffness": _v7([40.0] * 7, 0.0, 1e4, "(rad/s)/rad", "virtual spring toward the target"),
    "mirror.bilateral": Field("bool", False, doc="the leader feels the follower's tracking error as resistance"),
    "mirror.bilateral_gain": _v7([2.0] * 7, 0.0, 1e3, "N·m/rad", "leader: Γ̂ - gain (q_target - q_follower)"),
    "mirror.max_discrepancy": Field("float", 0.5, lo=0.01, hi=1.0, unit="rad",
                                    doc="engaged follower: |q_target - q| above this -> hold"),
    "mirror.engage_tolerance": Field("float", 0.02, lo=1e-4, hi=0.5, unit="rad",
                                     doc="engaged once max |q_target - q_ref| is within this"),
    "mirror.engage_timeout_s": Field("float", 5.0, lo=0.1, hi=120.0, unit="s",
                                     doc="not engaged within this after arming -> hold"),
    "sim.subject": Field("str", "S1", choices=("S1", "S2", "S3")),
    "sim.seed": Field("int", 1, lo=0, hi=2**31 - 1),
    "sim.substeps": Field("int", 1, lo=1, hi=100,
                          doc="minimum physics steps per control cycle (more are taken to keep each <= 2 ms)"),
    "sim.servo_bandwidth_hz": Field("float", 8.0, lo=0.1, hi=200.0, unit="Hz"),
    "sim.sensor_noise": Field("float", 0.15, lo=0.0, hi=10.0, unit="N", doc="force noise std"),
    "sim.variability": Field("float", 1.0, lo=0.0, hi=5.0,
                             doc="x the subject's motor variability (exo_sim.person); 0 = deterministic person"),
    "sim.handle_test_force": Field("float", [0.0, 0.0, 0.0], (3,), -1000.0, 1000.0, unit="N",
                                   doc="test injection: a force added to the simulated handle sensor's reading "
                                       "(handle frame), e.g. a collision for the wrench hold"),
    "sensor_io.backend": Field("str", "sim", choices=("sim", "can", "replay")),
    # real-time options of a service process (docs/realtime.md), applied at its start where the OS permits
    # them and skipped with one log line where not; a container's EXO_REALTIME overrides them per service
    "realtime.policy": Field("str", "other", choices=("other", "fifo"),
                             doc="scheduling policy: other (normal, with realtime.nice) | fifo (SCHED_FIFO)"),
    "realtime.priority": Field("int", 50, lo=1, hi=98, doc="SCHED_FIFO priority (policy fifo)"),
    "realtime.nice": Field("int", 0, lo=-20, hi=19, doc="nice value (policy other); < 0 needs CAP_SYS_NICE"),
    "realtime.cpus": Field("str", "", pattern=r"(\d+(-\d+)?(,\d+(-\d+)?)*)?",
                           doc="CPU affinity, e.g. '1' or '0,2-3'; '' = leave as is"),
    "realtime.lock_memory": Field("bool", False, doc="mlockall(MCL_CURRENT | MCL_FUTURE): no page faults"),
    "realtime.spin_us": Field("float", 0.0, lo=0.0, hi=2000.0, unit="µs",
                              doc="sensor_io: busy-wait this long before each cycle deadline (CPU for accuracy)"),
    "realtime.switch_interval_us": Field("float", 5000.0, lo=50.0, hi=100000.0, unit="µs",
                                         doc="the interpreter's GIL switch interval (sys.setswitchinterval): "
                                             "the longest a waiting thread waits for a busy one; CPython's is 5000"),
}

SECTIONS = sorted({k.split(".")[0] for k in SPEC})


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and key not in SPEC and not _free_form(key):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


#: sections validated by their own module (e.g. the CAN bus layout): kept as given
FREE_FORM = ("can",)


def _free_form(key: str) -> bool:
    return key.split(".")[0] in FREE_FORM


def _check_value(key: str, value: Any) -> Any:
    if _free_form(key):
        return value
    f = SPEC.get(key)
    if f is None:
        raise ConfigError(f"unknown config key {key!r}")
    if f.shape == ():
        return _scalar(key, f, value)
    arr = value
    try:
        a = np.array(arr, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"config key {key!r}: expected numbers of shape {f.shape}, got {value!r:.80}") from None
    if a.shape != f.shape:
        raise ConfigError(f"config key {key!r}: expected shape {f.shape}, got {a.shape}")
    if isinstance(value, (list, tuple)) and any(isinstance(x, bool) for x in np.ravel(np.array(value, dtype=object))):
        raise ConfigError(f"config key {key!r}: booleans are not numbers")
    if not np.isfinite(a).all():
        raise ConfigError(f"config key {key!r}: non-finite value")
    for bound, below, word in ((f.lo, True, "below the minimum"), (f.hi, False, "above the maximum")):
        if bound is None:
            continue
        b = np.broadcast_to(np.asarray(bound, dtype=float), f.shape)
        bad = np.argwhere(a < b if below else a > b)
        if bad.size:
            i = tuple(int(x) for x in bad[0])
            where = f" j{i[0] + 1}" if len(f.shape) == 1 and f.shape[0] == N_JOINTS else (f" {list(i)}" if i else "")
            raise ConfigError(f"config key {key!r}:{where} value {a[i]:g} {word} {b[i]:g} {f.unit}".rstrip())
    return a


def _scalar(key: str, f: Field, value: Any) -> Any:
    if f.kind == "str":
        if not isinstance(value, str):
            raise ConfigError(f"config key {key!r}: expected a string, got {value!r:.40}")
        if f.choices and value not in f.choices:
            raise ConfigError(f"config key {key!r}: {value!r} is not one of {list(f.choices)}")
        if f.pattern is not None and re.fullmatch(f.pattern, value) is None:
            raise ConfigError(f"config key {key!r}: {value!r:.40} is not of the form {f.doc or f.pattern}")
        return value
    if f.kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"config key {key!r}: expected true or false, got {value!r:.40}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"config key {key!r}: expected a number, got {value!r:.40}")
    if f.kind == "int" and not (isinstance(value, int) or float(value).is_integer()):
        raise ConfigError(f"config key {key!r}: expected an integer, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"config key {key!r}: non-finite value")
    lo, hi = f.lo, f.hi  # scalar keys have scalar bounds
    if isinstance(lo, (int, float)) and value < lo:
        raise ConfigError(f"config key {key!r}: {value} below the minimum {lo:g} {f.unit}".rstrip())
    if isinstance(hi, (int, float)) and value > hi:
        raise ConfigError(f"config key {key!r}: {value} above the maximum {hi:g} {f.unit}".rstrip())
    return int(value) if f.kind == "int" else float(value)


class _Section:
    """Attribute view of a dotted prefix of an ArmConfig."""

    def __init__(self, cfg: ArmConfig, prefix: str):
        self._cfg, self._prefix = cfg, prefix

    def __getattr__(self, name: str) -> Any:
        key = f"{self._prefix}.{name}"
        if key in self._cfg.values:
            return self._cfg.values[key]
        if any(k.startswith(key + ".") for k in self._cfg.values):
            return _Section(self._cfg, key)
        raise AttributeError(f"no config key {key!r}")


class ArmConfig:
    """Effective, validated configuration of one arm: a flat map of dotted keys to values
    (numpy arrays for vectors/matrices). Immutable: use :meth:`with_changes`."""

    def __init__(self, arm: str, values: dict[str, Any]):
        self.arm = arm
        self.values = values

    def __getitem__(self, key: str) -> Any:
        try:
            return self.values[key]
        except KeyError:
            raise ConfigError(f"unknown config key {key!r}") from None

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_") or name in ("arm", "values"):
            raise AttributeError(name)
        if any(k.startswith(name + ".") or k == name for k in self.values):
            return _Section(self, name)
        raise AttributeError(f"no config section {name!r}")

    @property
    def dt(self) -> float:
        """Control period Δt = 1 / loop.rate_hz (s)."""
        return 1.0 / float(self.values["loop.rate_hz"])

    def with_changes(self, changes: dict[str, Any]) -> ArmConfig:
        """A validated copy with ``changes`` (dotted keys) applied; raises ConfigError naming the key."""
        values = dict(self.values)
        for k, v in _flatten(changes).items():
            values[k] = _check_value(k, v)
        _cross_check(values, self.arm)
        return ArmConfig(self.arm, values)

    def with_live_changes(self, changes: dict[str, Any]) -> tuple[ArmConfig, list[str]]:
        """A live change: :meth:`with_changes`, refused (ConfigError naming the key) if it loosens a
        safety bound (:data:`STRICTER`). Returns the new config and the keys that changed."""
        new = self.with_changes(changes)
        return new, check_live_change(self, new)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (lists, not arrays), e.g. for msgpack/JSON/recording metadata."""
        out: dict[str, Any] = {}
        for k, v in sorted(self.values.items()):
            node = out
            parts = k.split(".")
            for p in parts[:-1]:
                node = node.setdefault(p, {})
            node[parts[-1]] = v.tolist() if isinstance(v, np.ndarray) else copy.deepcopy(v)
        return out


def _cross_check(values: dict[str, Any], arm: str) -> None:
    lo, hi = values["limits.q_min"], values["limits.q_max"]
    bad = np.nonzero(lo >= hi)[0]
    if bad.size:
        j = int(bad[0])
        raise ConfigError(
            f"config key 'limits.q_min' (arm {arm}): j{j + 1} minimum {lo[j]:g} is not below q_max {hi[j]:g}"
        )
    margin = values["reference.soft_limit_margin"]
    bad = np.nonzero(2.0 * margin >= hi - lo)[0]
    if bad.size:
        j = int(bad[0])
        raise ConfigError(
            f"config key 'reference.soft_limit_margin' (arm {arm}): j{j + 1} margin {margin[j]:g} rad is not "
            f"below half its range [{lo[j]:g}, {hi[j]:g}] rad (the two soft zones would meet)"
        )
    lo_a, hi_a = values["estimator.kalman.q_adapt_bounds"]
    if not lo_a <= 1.0 <= hi_a:
        raise ConfigError(f"config key 'estimator.kalman.q_adapt_bounds' (arm {arm}): need lower <= 1 <= upper, "
                          f"got [{lo_a:g}, {hi_a:g}]")
    if values["estimator.kalman.q_adapt_tau_s"] > 0.0 and values["estimator.kalman.model"] != "wrench":
        raise ConfigError(
            f"config key 'estimator.kalman.q_adapt_tau_s' (arm {arm}): the adaptive Q needs estimator.kalman.model = "
            f"'wrench', got {values['estimator.kalman.model']!r}")
    if values["estimator.kalman.wrench_order"] == 2:
        if values["estimator.kalman.model"] != "wrench":
            raise ConfigError(
                f"config key 'estimator.kalman.wrench_order' (arm {arm}): 2 (the constant-rate wrench model) needs "
                f"estimator.kalman.model = 'wrench', got {values['estimator.kalman.model']!r}")
        if values["estimator.kalman.q_adapt_tau_s"] > 0.0:
            raise ConfigError(
                f"config key 'estimator.kalman.q_adapt_tau_s' (arm {arm}): the adaptive Q is for "
                "estimator.kalman.wrench_order = 1 (the random walk); wrench_order 2 has a fixed Q")
    imm_modes = values["estimator.kalman.imm_modes"]
    if imm_modes == 1:
        raise ConfigError(f"config key 'estimator.kalman.imm_modes' (arm {arm}): 1 mode is the fixed-Q filter; "
                          "use 0 (off) or 2 or more")
    lo_m, hi_m = values["estimator.kalman.imm_q_range"]
    if not lo_m < hi_m:
        raise ConfigError(f"config key 'estimator.kalman.imm_q_range' (arm {arm}): need lower < upper, "
                          f"got [{lo_m:g}, {hi_m:g}]")
    if (values["estimator.kalman.imm_rate_tau_s"] > 0.0) != (values["estimator.kalman.imm_rate_share"] > 0.0):
        raise ConfigError(
            f"config key 'estimator.kalman.imm_rate_share' (arm {arm}): a rate needs both imm_rate_tau_s > 0 and "
            f"imm_rate_share > 0 (or both 0: the random walk), got {values['estimator.kalman.imm_rate_tau_s']:g} s "
            f"and {values['estimator.kalman.imm_rate_share']:g}")
    if imm_modes:
        if values["estimator.kalman.model"] != "wrench" or values["estimator.kalman.wrench_order"] != 1:
            raise ConfigError(
                f"config key 'estimator.kalman.imm_modes' (arm {arm}): the IMM bank is of the wrench model's random "
                f"walks (model 'wrench', wrench_order 1), got model {values['estimator.kalman.model']!r}, "
                f"wrench_order {values['estimator.kalman.wrench_order']}")
        if values["estimator.kalman.q_adapt_tau_s"] > 0.0:
            raise ConfigError(
                f"config key 'estimator.kalman.imm_modes' (arm {arm}): the IMM bank and the adaptive Q "
                "(estimator.kalman.q_adapt_tau_s > 0) are two answers to one problem: choose one")
    if values["estimator.kalman.r_model"] == "sensor" and values["estimator.kalman.model"] != "per_cuff":
        raise ConfigError(
            f"config key 'estimator.kalman.r_model' (arm {arm}): 'sensor' needs estimator.kalman.model = "
            f"'per_cuff', got {values['estimator.kalman.model']!r} (the paper model's r holds the cuffs' "
            "disagreement as well as the sensor noise: docs/tuning.md)"
        )
    window_s = values["watchdog.stale_cycles"] / float(values["loop.rate_hz"])
    if window_s > MAX_STALE_WINDOW_S + 1e-12:
        raise ConfigError(
            f"config key 'watchdog.stale_cycles' (arm {arm}): {values['watchdog.stale_cycles']} cycles at "
            f"loop.rate_hz = {values['loop.rate_hz']:g} is a stale window of {window_s:.3f} s, above "
            f"{MAX_STALE_WINDOW_S:g} s"
        )


#: Keys whose live change may only make safety stricter: +1 = a larger value is stricter (the lower
#: position limit), -1 = a smaller value is stricter. Loosening one needs the config file and a restart.
STRICTER: dict[str, int] = {
    "limits.q_min": +1,
    "limits.q_max": -1,
    "limits.dq_max": -1,
    "limits.ddq_max": -1,
    "watchdog.stale_cycles": -1,
    "safety.max_wrench_force": -1,
    "safety.max_wrench_torque": -1,
    "safety.max_tracking_error": -1,
    "mirror.max_discrepancy": -1,
    "mirror.engage_timeout_s": -1,
}


def check_live_change(old: ArmConfig, new: ArmConfig) -> list[str]:
    """Refuse a live change that loosens any :data:`STRICTER` key (ConfigError naming the key and joint);
    returns the keys whose value changed (for the record of accepted changes)."""
    changed = []
    for key in sorted(set(old.values) | set(new.values)):
        a, b = old.values.get(key), new.values.get(key)
        if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
            if np.array_equal(np.asarray(a), np.asarray(b)):
                continue
        elif a == b:
            continue
        changed.append(key)
        sign = STRICTER.get(key)
        if sign is None:
            continue
        fa, fb = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        looser = np.flatnonzero(np.atleast_1d(sign * (fb - fa) < 0))
        if looser.size:
            j = int(looser[0])
            where = f" j{j + 1}" if fa.ndim else ""
            now, asked = np.atleast_1d(fa)[j], np.atleast_1d(fb)[j]
            raise ConfigError(
                f"config key {key!r} (arm {new.arm}):{where} a live change may only make safety stricter "
                f"({asked:g} is looser than the current {now:g}); loosening needs the config file and a restart"
            )
    return changed


def defaults() -> dict[str, Any]:
    return {k: (np.array(f.default, dtype=float) if f.shape else f.default) for k, f in SPEC.items()}


@dataclass
class DeploymentConfig:
    """A whole deployment's config: the common part and per-arm overrides (raw, validated)."""

    common: dict[str, Any]
    per_arm: dict[str, dict[str, Any]]
    source: str = "<defaults>"

    def arm(self, arm: str) -> ArmConfig:
        check_arm(arm)
        values = defaults()
        values.update(self.common)
        values.update(self.per_arm.get(arm, {}))
        _cross_check(values, arm)
        return ArmConfig(arm, values)


def parse_config(data: dict[str, Any], source: str = "<dict>") -> DeploymentConfig:
    """Validate a config mapping (as read from TOML)."""
    data = dict(data)
    per_arm_raw = {a: data.pop(a) for a in ARMS if a in data}
    common = {k: _check_value(k, v) for k, v in _flatten(data).items()}
    per_arm = {}
    for a, d in per_arm_raw.items():
        if not isinstance(d, dict):
            raise ConfigError(f"config key {a!r}: expected a table of per-arm overrides")
        try:
            per_arm[a] = {k: _check_value(k, v) for k, v in _flatten(d).items()}
        except ConfigError as e:
            raise ConfigError(f"[{a}] {e}") from None
    cfg = DeploymentConfig(common, per_arm, source)
    for a in ARMS:
        cfg.arm(a)
    return cfg


def load_config(path: str | Path | None = None) -> DeploymentConfig:
    """Load and validate a TOML config; ``None`` gives the built-in defaults."""
    if path is None:
        return DeploymentConfig({}, {})
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {str(p)!r} does not exist")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {str(p)!r} is not valid TOML: {e}") from None
    return parse_config(data, str(p))


def restrict_changes(changes: dict[str, Any], prefixes: tuple[str, ...], service: str) -> dict[str, Any]:
    """Flatten a live config change and refuse keys a service does not own (names the key)."""
    if not isinstance(changes, dict):
        raise ConfigError(f"a config change for {service} must be a map of dotted keys to values")
    flat = _flatten(changes)
    for k in flat:
        if not k.startswith(prefixes):
            raise ConfigError(f"config key {k!r} cannot be changed on {service} (it owns {', '.join(prefixes)}*)")
    return flat
