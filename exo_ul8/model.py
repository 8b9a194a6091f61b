"""Arm model of the EXO-UL8 (docs/model.md): one parametric table -> right and left URDF -> pinocchio.

Base frame (both arms): origin at that arm's shoulder centre (the intersection of j1, j2, j3),
``x`` anterior (forward), ``y`` to the person's left, ``z`` up. Gravity is ``(0, 0, -9.81)`` m/s^2.

Zero posture (all joints 0): the arm hangs straight down along ``-z``, elbow extended, forearm in
neutral pronation/supination (thumb forward, palm facing the trunk), wrist neutral. Every link frame is
parallel to the base frame at the zero posture, so the joint axes listed in :data:`RIGHT_JOINTS` are the
axes in the base frame at zero. Positive joint angles (right arm, and by construction the left):

=====  ==============================  ==========================================================
joint  motion (+)                      axis (right arm, base frame at zero)
=====  ==============================  ==========================================================
j1     shoulder abduction              ``-x`` (the arm rises sideways, laterally)
j2     shoulder flexion                ``-y`` (the arm rises forward)
j3     shoulder internal rotation      ``+z`` (the flexed forearm swings toward the trunk)
j4     elbow flexion                   ``-y`` (the hand comes forward/up)
j5     forearm pronation               ``+z`` (the thumb turns toward the trunk)
j6     wrist extension                 ``-x`` (the back of the hand comes up)
j7     wrist radial deviation          ``-y`` (the hand tilts toward the thumb)
=====  ==============================  ==========================================================

So the ranges of ``exo_ul8.config.Q_MIN_DEG/Q_MAX_DEG`` read anatomically: abduction 0..90 deg,
flexion -10..70 (10 deg of extension), rotation -10 (external) .. 85 (internal), elbow flexion 0..90,
pronation 30 / supination 25, wrist extension 10 / flexion 30, radial/ulnar deviation +-30.
Table I of the paper names j1's positive column "adduction"; with the range 0..90 measured from the
hanging arm, positive j1 here is abduction (see docs/model.md).

Left arm = the right arm reflected through the sagittal plane. ``y`` is the lateral axis of the base
frame, so the reflection is ``M = diag(1, -1, 1)`` (:data:`SAGITTAL_M`): every position ``p_L = M p_R``,
every rotation ``R_L = M R_R M``, every inertia ``I_L = M I_R M`` and every joint axis (a pseudo-vector)
``a_L = -M a_R``. Equal joint angles then give mirrored postures: ``T_L(q) = M T_R(q) M`` for every frame;
the left table is generated from :data:`RIGHT_JOINTS`/:data:`RIGHT_FRAMES`, never typed.

Sensor frames (fixed joints): ``upper_sensor`` on link3 (upper arm, after j3), ``forearm_sensor`` on
link5 (forearm, after j5), ``handle_sensor`` on link7 (after j7), ``tip`` at the grip centre. Each
sensor frame has ``x`` along the limb toward the hand and ``z`` the cuff normal pointing into the limb
(the handle's ``z`` along the grip bar). Wrenches ``F = [fx fy fz tx ty tz]`` (N, N·m) are expressed in
that frame; :meth:`ArmModel.sensor_jacobians` gives pinocchio LOCAL Jacobians so ``J_s.T @ F_s`` is the
joint torque (N·m) of that wrench.

Numbers: link lengths (upper arm 0.302 m, forearm 0.278 m) and link masses (13.86, 1.90, 7.75, 1.30,
2.22, 0.98, 0.86 kg) from the public EXO-UL8 model; joint ranges from
``exo_ul8.config``; the centre-of-mass positions, inertias (uniform boxes of the listed size), sensor
offsets and the 0.08 m wrist-to-grip distance are engineering estimates from the CAD rendering
(paper Fig. 1e) and are documented as such in docs/model.md.
"""

from __future__ import annotations

import logging
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin

from exo_ul8 import N_JOINTS, SAGITTAL_M, SENSORS, check_arm
from exo_ul8.config import DRIVE_DQ_MAX, Q_MAX_DEG, Q_MIN_DEG
from exo_ul8.errors import ModelError

log = logging.getLogger(__name__)

#: sagittal reflection of the base frame (y is lateral): p_L = M p_R
_M4 = np.diag([1.0, -1.0, 1.0, 1.0])

UPPER_ARM_LENGTH_M = 0.302
FOREARM_LENGTH_M = 0.278
WRIST_TO_GRIP_M = 0.08
#: effort (N·m) limit written in the URDF (informative); the velocity limit written there is the drive
#: maximum of each joint, ``exo_ul8.config.DRIVE_DQ_MAX`` (enforced by sensor_io's guard)
_URDF_EFFORT = 80.0

LINK_NAMES: tuple[str, ...] = ("base_link",) + tuple(f"link{i}" for i in range(1, N_JOINTS + 1))
SENSOR_FRAMES: dict[str, str] = {s: f"{s}_sensor" for s in SENSORS}
TIP_FRAME = "tip"
FRAME_NAMES: tuple[str, ...] = LINK_NAMES + tuple(SENSOR_FRAMES.values()) + (TIP_FRAME,)
#: how many joints each sensor feels (paper eq. 1-3): sensor s is moved by j1..j{SENSOR_REACH[s]} only,
#: so its Jacobian's columns after that are exactly zero, and a fault of one of those joints corrupts
#: its chain: upper after j3, forearm after j5, handle after j7
SENSOR_REACH: dict[str, int] = {"upper": 3, "forearm": 5, "handle": 7}


@dataclass(frozen=True)
class Inertial:
    """Rigid-body inertia of one link: mass (kg), COM (m) in the link frame, inertia (kg·m^2) about the
    COM in link-frame axes (3x3)."""

    mass: float
    com: tuple[float, float, float]
    inertia: tuple[tuple[float, float, float], ...]


def box_inertial(mass: float, com: tuple[float, float, float], size: tuple[float, float, float]) -> Inertial:
    """Uniform box of ``size`` (m, along link x, y, z) with ``mass`` (kg) centred at ``com``."""
    a, b, c = size
    k = mass / 12.0
    inertia = ((k * (b * b + c * c), 0.0, 0.0), (0.0, k * (a * a + c * c), 0.0), (0.0, 0.0, k * (a * a + b * b)))
    return Inertial(mass, com, inertia)


@dataclass(frozen=True)
class JointSpec:
    """One revolute joint and its child link: origin (m, rad rpy) in the parent link frame, axis (unit,
    in the joint frame), limits (rad), child link inertia."""

    name: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    axis: tuple[float, float, float]
    lower_rad: float
    upper_rad: float
    inertial: Inertial


@dataclass(frozen=True)
class FrameSpec:
    """A fixed frame (sensor or tip) attached to ``parent`` at ``xyz`` (m) with rotation ``R`` (3x3)."""

    name: str
    parent: str
    xyz: tuple[float, float, float]
    R: tuple[tuple[float, float, float], ...]


def _rad(i: int) -> tuple[float, float]:
    return math.radians(Q_MIN_DEG[i]), math.radians(Q_MAX_DEG[i])


_Z3 = (0.0, 0.0, 0.0)

# ----------------------------------------------------------------------------------- the one table
#: EXO-UL8 right arm. Masses from the public EXO-UL8 model; COMs and box sizes estimated
#: from the CAD rendering (paper Fig. 1e): the exo's links run lateral (-y) to the person's arm.
RIGHT_JOINTS: tuple[JointSpec, ...] = (
    JointSpec("j1", "base_link", "link1", _Z3, _Z3, (-1.0, 0.0, 0.0), *_rad(0),
              box_inertial(13.86, (-0.08, -0.08, 0.10), (0.20, 0.16, 0.16))),   # shoulder abd. drive + frame
    JointSpec("j2", "link1", "link2", _Z3, _Z3, (0.0, -1.0, 0.0), *_rad(1),
              box_inertial(1.90, (0.0, -0.10, -0.02), (0.06, 0.14, 0.08))),     # flexion bracket
    JointSpec("j3", "link2", "link3", _Z3, _Z3, (0.0, 0.0, 1.0), *_rad(2),
              box_inertial(7.75, (0.0, -0.07, -0.17), (0.10, 0.10, 0.28))),     # upper arm: j3 ring + j4 drive
    JointSpec("j4", "link3", "link4", (0.0, 0.0, -UPPER_ARM_LENGTH_M), _Z3, (0.0, -1.0, 0.0), *_rad(3),
              box_inertial(1.30, (0.0, -0.05, -0.05), (0.06, 0.06, 0.10))),     # elbow bracket
    JointSpec("j5", "link4", "link5", (0.0, 0.0, -0.10), _Z3, (0.0, 0.0, 1.0), *_rad(4),
              box_inertial(2.22, (0.0, -0.03, -0.09), (0.10, 0.10, 0.16))),     # pronation ring + wrist drives
    JointSpec("j6", "link5", "link6", (0.0, 0.0, -(FOREARM_LENGTH_M - 0.10)), _Z3, (-1.0, 0.0, 0.0), *_rad(5),
              box_inertial(0.98, (0.0, -0.03, -0.02), (0.06, 0.06, 0.06))),     # wrist ext./flex. stage
    JointSpec("j7", "link6", "link7", _Z3, _Z3, (0.0, -1.0, 0.0), *_rad(6),
              box_inertial(0.86, (0.0, -0.02, -0.06), (0.08, 0.06, 0.10))),     # handle
)

# sensor rotation: x distal (-z at zero), z the cuff normal into the limb (+y: the exo is lateral)
_R_CUFF = ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0), (-1.0, 0.0, 0.0))   # columns x=(0,0,-1), y=(-1,0,0), z=(0,1,0)
# handle: x distal, z along the grip bar (+x at zero: the fist grips a bar pointing forward)
_R_HANDLE = ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0))  # columns x=(0,0,-1), y=(0,1,0), z=(1,0,0)
_I3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

RIGHT_FRAMES: tuple[FrameSpec, ...] = (
    FrameSpec("upper_sensor", "link3", (0.0, -0.06, -0.15), _R_CUFF),
    FrameSpec("forearm_sensor", "link5", (0.0, -0.045, -0.12), _R_CUFF),
    FrameSpec("handle_sensor", "link7", (0.0, -0.035, -WRIST_TO_GRIP_M), _R_HANDLE),
    FrameSpec("tip", "link7", (0.0, 0.0, -WRIST_TO_GRIP_M), _I3),
)


# ----------------------------------------------------------------------------------- visual geometry
@dataclass(frozen=True)
class VisualSpec:
    """One URDF ``<visual>`` of a link: ``shape`` "box" (``size`` = x, y, z m), "cylinder" (``size`` =
    radius, length m; axis along the visual's z) or "sphere" (``size`` = radius m); origin ``xyz`` (m) and
    rotation ``R`` (3x3) in the link frame; ``material`` one of :data:`VISUAL_MATERIALS`."""

    link: str
    name: str
    shape: str
    size: tuple[float, ...]
    xyz: tuple[float, float, float]
    R: tuple[tuple[float, float, float], ...]
    material: str


#: RGBA of the visual materials (structure semi-transparent so the cuffs and sensors inside show)
VISUAL_MATERIALS: dict[str, tuple[float, float, float, float]] = {
    "frame": (0.62, 0.64, 0.68, 0.55), "bar": (0.35, 0.37, 0.42, 1.0), "cuff": (0.20, 0.45, 0.85, 0.75),
    "sensor": (0.95, 0.55, 0.10, 1.0), "handle": (0.15, 0.15, 0.15, 1.0), "joint": (0.85, 0.85, 0.88, 1.0),
}
#: cuff radius around the limb (m): upper arm, forearm (engineering estimates, like the sensor offsets)
CUFF_RADIUS_M: dict[str, float] = {"upper": 0.055, "forearm": 0.042}
#: ATI Mini40: 40 mm diameter, 12.2 mm high
SENSOR_RADIUS_M, SENSOR_HEIGHT_M = 0.020, 0.0122
_R_Z_TO_X = ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0))  # rotation about y by +90 deg: z -> x


def inertial_box_size(i: Inertial) -> tuple[float, float, float]:
    """Edge lengths (m) of the uniform box with the inertia of ``i`` (inverse of :func:`box_inertial`)."""
    ixx, iyy, izz = i.inertia[0][0], i.inertia[1][1], i.inertia[2][2]
    k = 6.0 / i.mass
    return tuple(math.sqrt(max(k * v, 0.0)) for v in (iyy + izz - ixx, ixx + izz - iyy, ixx + iyy - izz))  # type: ignore[return-value]


def _rotation_aligning_z(d: np.ndarray) -> tuple[tuple[float, float, float], ...]:
    """A rotation whose z axis is the unit vector ``d``."""
    z = d / np.linalg.norm(d)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return _tup(np.column_stack([x, np.cross(z, x), z]))


def visual_table(joints: tuple[JointSpec, ...] = RIGHT_JOINTS,
                 frames: tuple[FrameSpec, ...] = RIGHT_FRAMES) -> tuple[VisualSpec, ...]:
    """Visual geometry of the right arm, sized from the table: per moving link the box of its inertia
    (drive/bracket) and a bar to the next joint (the link's length); a sphere at the shoulder centre; a
    cuff ring around the limb and an ATI disc at the upper and forearm sensors; the grip bar and its
    sensor at the handle; a small sphere at the tip."""
    out: list[VisualSpec] = [VisualSpec("base_link", "shoulder", "sphere", (0.035,), _Z3, _I3, "joint")]
    nxt = {j.parent: j for j in joints}
    tip = next(f for f in frames if f.name == TIP_FRAME)
    for j in joints:
        size = _tup(np.array(inertial_box_size(j.inertial)))
        out.append(VisualSpec(j.child, "body", "box", size, j.inertial.com, _I3, "frame"))
        child = nxt.get(j.child)
        end = np.array(child.xyz if child is not None else tip.xyz if tip.parent == j.child else _Z3)
        if float(np.linalg.norm(end)) > 0.01:  # the link's length to its next joint (the last: to the tip)
            out.append(VisualSpec(j.child, "bar", "cylinder", (0.012, float(np.linalg.norm(end))),
                                  _tup(end / 2.0), _rotation_aligning_z(end), "bar"))
    for f in frames:
        sensor = next((s for s, name in SENSOR_FRAMES.items() if name == f.name), None)
        if f.name == TIP_FRAME:
            out.append(VisualSpec(f.name, "tip", "sphere", (0.012,), _Z3, _I3, "joint"))
            continue
        if sensor is None:
            continue
        # the ATI disc under the cuff, its axis the cuff normal (sensor z)
        out.append(VisualSpec(f.name, "ati", "cylinder", (SENSOR_RADIUS_M, SENSOR_HEIGHT_M),
                              (0.0, 0.0, -SENSOR_HEIGHT_M / 2.0), _I3, "sensor"))
        if sensor in CUFF_RADIUS_M:  # a cuff: a short ring around the limb, axis along the limb (sensor x)
            r = CUFF_RADIUS_M[sensor]
            out.append(VisualSpec(f.name, "cuff", "cylinder", (r, 0.06), (0.0, 0.0, r), _R_Z_TO_X, "cuff"))
        else:  # the handle: the grip bar along sensor z
            out.append(VisualSpec(f.name, "grip", "cylinder", (0.016, 0.11), (0.0, 0.0, 0.055), _I3, "handle"))
    return tuple(out)


# ----------------------------------------------------------------------------------- reflection
def reflect_pose(T: np.ndarray) -> np.ndarray:
    """Sagittal reflection ``M T M`` of a homogeneous pose ``T`` (4, 4) in the base frame."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ModelError(f"reflect_pose: expected a (4, 4) pose, got shape {T.shape}")
    return _M4 @ T @ _M4


def _tup(a: np.ndarray) -> tuple:
    a = np.asarray(a, dtype=float) + 0.0  # + 0.0 turns -0.0 into 0.0
    return tuple(_tup(r) for r in a) if a.ndim > 1 else tuple(float(x) for x in a)


def _mirror_inertial(i: Inertial) -> Inertial:
    return Inertial(i.mass, _tup(SAGITTAL_M @ np.array(i.com)),
                    _tup(SAGITTAL_M @ np.array(i.inertia) @ SAGITTAL_M))


def _mirror_joint(j: JointSpec) -> JointSpec:
    R = pin.rpy.rpyToMatrix(*j.rpy)
    return replace(j, xyz=_tup(SAGITTAL_M @ np.array(j.xyz)),
                   rpy=_tup(pin.rpy.matrixToRpy(SAGITTAL_M @ R @ SAGITTAL_M)),
                   axis=_tup(-SAGITTAL_M @ np.array(j.axis)), inertial=_mirror_inertial(j.inertial))


def _mirror_frame(f: FrameSpec) -> FrameSpec:
    return replace(f, xyz=_tup(SAGITTAL_M @ np.array(f.xyz)), R=_tup(SAGITTAL_M @ np.array(f.R) @ SAGITTAL_M))


def _mirror_visual(v: VisualSpec) -> VisualSpec:
    return replace(v, xyz=_tup(SAGITTAL_M @ np.array(v.xyz)), R=_tup(SAGITTAL_M @ np.array(v.R) @ SAGITTAL_M))


def arm_table(side: str, joints: tuple[JointSpec, ...] = RIGHT_JOINTS,
              frames: tuple[FrameSpec, ...] = RIGHT_FRAMES) -> tuple[tuple[JointSpec, ...], tuple[FrameSpec, ...]]:
    """The parametric table of ``side``: the given right-arm table, reflected for ``"left"``."""
    check_arm(side)
    if side == "right":
        return joints, frames
    return tuple(_mirror_joint(j) for j in joints), tuple(_mirror_frame(f) for f in frames)



# ----------------------------------------------------------------------------------- URDF text
def _f(x: float) -> str:
    return f"{x + 0.0:.12g}"


def _v(v) -> str:
    return " ".join(_f(x) for x in v)


def _inertial_xml(i: Inertial) -> str:
    I = i.inertia
    return (f'    <inertial>\n      <origin xyz="{_v(i.com)}" rpy="0 0 0"/>\n      <mass value="{_f(i.mass)}"/>\n'
            f'      <inertia ixx="{_f(I[0][0])}" ixy="{_f(I[0][1])}" ixz="{_f(I[0][2])}" iyy="{_f(I[1][1])}" '
            f'iyz="{_f(I[1][2])}" izz="{_f(I[2][2])}"/>\n    </inertial>\n')


def _visual_xml(v: VisualSpec) -> str:
    geom = {"box": lambda s: f'<box size="{_v(s)}"/>',
            "cylinder": lambda s: f'<cylinder radius="{_f(s[0])}" length="{_f(s[1])}"/>',
            "sphere": lambda s: f'<sphere radius="{_f(s[0])}"/>'}[v.shape](v.size)
    rgba = _v(VISUAL_MATERIALS[v.material])
    rpy = pin.rpy.matrixToRpy(np.array(v.R))
    return (f'    <visual name="{v.name}">\n      <origin xyz="{_v(v.xyz)}" rpy="{_v(rpy)}"/>\n'
            f'      <geometry>{geom}</geometry>\n'
            f'      <material name="{v.material}"><color rgba="{rgba}"/></material>\n    </visual>\n')


def build_urdf(side: str, joints: tuple[JointSpec, ...] = RIGHT_JOINTS,
               frames: tuple[FrameSpec, ...] = RIGHT_FRAMES, robot_name: str = "exo_ul8",
               visuals: bool = True, prefix: str = "") -> str:
    """URDF text of one arm generated from the (right-arm) parametric table; ``"left"`` is reflected.

    ``visuals``: add the ``<visual>`` geometry of :func:`visual_table` (boxes and cylinders sized from the
    table; the cuffs and sensors marked; reflected for the left arm). ``prefix`` goes before every link
    name (e.g. ``"right/"``, so the links match the frame ids of the viewer's transforms); joint names
    stay unprefixed.
    """
    js, fs = arm_table(side, joints, frames)
    vis: dict[str, list[VisualSpec]] = {}
    if visuals:
        for v in visual_table(joints, frames):
            vis.setdefault(v.link, []).append(v if side == "right" else _mirror_visual(v))

    def link(name: str, inertial: str = "") -> str:
        body = inertial + "".join(_visual_xml(v) for v in vis.get(name, []))
        return f'  <link name="{prefix}{name}">\n{body}  </link>\n' if body else f'  <link name="{prefix}{name}"/>\n'

    out = [f'<?xml version="1.0"?>\n<robot name="{robot_name}_{side}">\n', link("base_link")]
    for i, j in enumerate(js):
        out.append(link(j.child, _inertial_xml(j.inertial)))
        out.append(
            f'  <joint name="{j.name}" type="revolute">\n    <parent link="{prefix}{j.parent}"/>\n'
            f'    <child link="{prefix}{j.child}"/>\n    <origin xyz="{_v(j.xyz)}" rpy="{_v(j.rpy)}"/>\n'
            f'    <axis xyz="{_v(j.axis)}"/>\n'
            f'    <limit lower="{_f(j.lower_rad)}" upper="{_f(j.upper_rad)}" velocity="{_f(DRIVE_DQ_MAX[i])}" '
            f'effort="{_f(_URDF_EFFORT)}"/>\n  </joint>\n')
    for f in fs:
        rpy = pin.rpy.matrixToRpy(np.array(f.R))
        out.append(link(f.name))
        out.append(
            f'  <joint name="{f.name}_joint" type="fixed">\n    <parent link="{prefix}{f.parent}"/>\n'
            f'    <child link="{prefix}{f.name}"/>\n    <origin xyz="{_v(f.xyz)}" rpy="{_v(rpy)}"/>\n  </joint>\n')
    out.append("</robot>\n")
    return "".join(out)


def parse_urdf_elements(urdf: str) -> ET.Element:
    """Parse URDF text to an XML element tree (raises ModelError on malformed text)."""
    try:
        return ET.fromstring(urdf)
    except ET.ParseError as e:
        raise ModelError(f"URDF text does not parse: {e}") from None


# ----------------------------------------------------------------------------------- pinocchio wrapper
class ArmModel:
    """One arm in pinocchio (model/data split). All ``q`` are (7,) joint angles in rad (j1..j7)."""

    def __init__(self, side: str, urdf: str):
        self.side = check_arm(side)
        self.urdf = urdf
        try:
            self.model: pin.Model = pin.buildModelFromXML(urdf)
        except Exception as e:  # pinocchio raises plain RuntimeError/ValueError
            raise ModelError(f"URDF of the {side} arm does not build: {e}") from None
        if self.model.nq != N_JOINTS or self.model.nv != N_JOINTS:
            raise ModelError(f"URDF of the {side} arm has nq={self.model.nq}, expected {N_JOINTS}")
        self.data: pin.Data = self.model.createData()
        self.q_min: np.ndarray = np.array(self.model.lowerPositionLimit, dtype=float)
        self.q_max: np.ndarray = np.array(self.model.upperPositionLimit, dtype=float)
        names = [f.name for f in self.model.frames]
        missing = [n for n in FRAME_NAMES if n not in names]
        if missing:
            raise ModelError(f"URDF of the {side} arm lacks frames {missing}")
        self.frame_names: tuple[str, ...] = FRAME_NAMES
        self.frame_ids: dict[str, int] = {n: self._frame_id(n) for n in FRAME_NAMES}
        self._sensor_ids = [(s, self.frame_ids[SENSOR_FRAMES[s]], SENSOR_REACH[s]) for s in SENSORS]
        self._jac = {s: np.zeros((6, N_JOINTS)) for s in SENSORS}
        self._q = np.zeros(N_JOINTS)
        self._local = pin.ReferenceFrame.LOCAL

    def _frame_id(self, name: str) -> int:
        # a fixed-joint child link is a BODY frame (its joint is a FIXED_JOINT frame of another name)
        for i, f in enumerate(self.model.frames):
            if f.name == name and f.type in (pin.FrameType.BODY, pin.FrameType.FIXED_JOINT, pin.FrameType.OP_FRAME):
                return i
        raise ModelError(f"frame {name!r} not in the {self.side} arm model")

    @classmethod
    def load(cls, side: str) -> ArmModel:
        """The EXO-UL8 arm of ``side`` ("right" | "left") built from :func:`build_urdf`."""
        return cls(side, build_urdf(check_arm(side)))

    # -- helpers
    def _qv(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (N_JOINTS,):
            raise ModelError(f"q must have shape ({N_JOINTS},), got {q.shape}")
        return q

    def _fid(self, name: str) -> int:
        try:
            return self.frame_ids[name]
        except KeyError:
            raise ModelError(f"unknown frame {name!r}; known: {list(self.frame_names)}") from None

    # -- kinematics
    def sensor_jacobians(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """Jacobians (6, 7) of the three sensor frames in their own frame (pinocchio LOCAL, rows
        vx vy vz wx wy wz; m/rad and 1), keyed "upper", "forearm", "handle". ``J_s.T @ F_s`` is the
        joint torque (N·m) of a wrench ``F_s`` (N, N·m) in that sensor's frame. Columns of joints past a
        sensor are exactly 0.0. The arrays are fresh copies (safe to keep)."""
        q = self._qv(q)
        m, d = self.model, self.data
        pin.computeJointJacobians(m, d, q)
        pin.updateFramePlacements(m, d)
        out = {}
        for s, fid, n_cols in self._sensor_ids:
            J = pin.getFrameJacobian(m, d, fid, self._local)
            J[:, n_cols:] = 0.0
            out[s] = J
        return out

    def frame_jacobian(self, q: np.ndarray, name: str, reference: str = "local") -> np.ndarray:
        """Jacobian (6, 7) of frame ``name``: "local" (frame axes, twist at the frame origin) or
        "world_aligned" (base axes, twist at the frame origin)."""
        q = self._qv(q)
        ref = {"local": pin.ReferenceFrame.LOCAL, "world_aligned": pin.ReferenceFrame.LOCAL_WORLD_ALIGNED}
        if reference not in ref:
            raise ModelError(f"reference must be one of {list(ref)}, got {reference!r}")
        return pin.computeFrameJacobian(self.model, self.data, q, self._fid(name), ref[reference])

    def forward_kinematics(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """Pose (4, 4) in the base frame (m) of every named frame (links, sensors, tip)."""
        q = self._qv(q)
        pin.framesForwardKinematics(self.model, self.data, q)
        return {n: self.data.oMf[i].homogeneous.copy() for n, i in self.frame_ids.items()}

    def frame_pose(self, q: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(R (3, 3), p (3,) m) of frame ``name`` in the base frame."""
        fid = self._fid(name)
        pin.framesForwardKinematics(self.model, self.data, self._qv(q))
        M = self.data.oMf[fid]
        return M.rotation.copy(), M.translation.copy()

    def tip_position(self, q: np.ndarray) -> np.ndarray:
        """Tip (grip centre) position (3,) in m, base frame."""
        return self.frame_pose(q, TIP_FRAME)[1]

    # -- dynamics
    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Generalised gravity torques g(q) (7,) in N·m (the torque the joints must apply to hold q)."""
        return pin.computeGeneralizedGravity(self.model, self.data, self._qv(q)).copy()

    def potential_energy(self, q: np.ndarray) -> float:
        """Gravitational potential energy (J) relative to the base origin."""
        return float(pin.computePotentialEnergy(self.model, self.data, self._qv(q)))

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space mass matrix (7, 7), kg·m^2, symmetric."""
        Mq = pin.crba(self.model, self.data, self._qv(q))
        return np.triu(Mq) + np.triu(Mq, 1).T

    def nonlinear_effects(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Coriolis, centrifugal and gravity torques C(q, dq) dq + g(q) (7,), N·m."""
        return pin.nonLinearEffects(self.model, self.data, self._qv(q), self._qv(dq)).copy()

    def forward_dynamics(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Joint accelerations (7,) rad/s^2 from torques ``tau`` (N·m) by ABA."""
        return pin.aba(self.model, self.data, self._qv(q), self._qv(dq), self._qv(tau)).copy()

    def clip(self, q: np.ndarray) -> np.ndarray:
        """``q`` clipped to the URDF joint limits."""
        return np.clip(self._qv(q), self.q_min, self.q_max)


# ----------------------------------------------------------------------------------- mirror map
def _pose_error(Ta: np.ndarray, Tb: np.ndarray) -> np.ndarray:
    """6D error log(Ta^-1 Tb) (m, rad)."""
    return pin.log6(pin.SE3(Ta).inverse() * pin.SE3(Tb)).vector


def mirror_joint_map(seed: int = 0, n_postures: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """``(signs, offsets)`` (7,) such that ``q_follower = signs * q_leader + offsets`` maps a posture of
    one arm to the mirrored posture of the other (both directions: the map is its own inverse when
    signs = +-1 and offsets = 0). Derived numerically from the two models by forward kinematics:
    per joint the sign that makes the left frames' motion equal the reflected right frames' motion, then
    offsets by Gauss-Newton on the pose mismatch of every frame over a few random postures."""
    right, left = ArmModel.load("right"), ArmModel.load("left")
    rng = np.random.default_rng(seed)
    names = right.frame_names
    q0 = right.q_min + (right.q_max - right.q_min) * rng.uniform(0.3, 0.7, N_JOINTS)
    eps = 1e-3
    signs = np.zeros(N_JOINTS)

    def mismatch(qr: np.ndarray, ql: np.ndarray) -> float:
        fr, fl = right.forward_kinematics(qr), left.forward_kinematics(ql)
        return sum(float(np.linalg.norm(reflect_pose(fr[n]) - fl[n])) for n in names)

    for i in range(N_JOINTS):
        e = np.zeros(N_JOINTS)
        e[i] = eps
        # left joint i moved by +eps or -eps: which one mirrors the right arm moved by +eps?
        signs[i] = 1.0 if mismatch(q0 + e, q0 + e) <= mismatch(q0 + e, q0 - e) else -1.0

    postures = [right.q_min + (right.q_max - right.q_min) * rng.uniform(0.1, 0.9, N_JOINTS)
                for _ in range(n_postures)]
    offsets = np.zeros(N_JOINTS)
    for _ in range(20):
        res, jac = [], []
        for qr in postures:
            ql = signs * qr + offsets
            fr, fl = right.forward_kinematics(qr), left.forward_kinematics(ql)
            for n in names[1:]:
                fid = left.frame_ids[n]
                res.append(_pose_error(fl[n], reflect_pose(fr[n])))
                J = pin.computeFrameJacobian(left.model, left.data, ql, fid, pin.ReferenceFrame.LOCAL)
                jac.append(J)
        r, Jm = np.concatenate(res), np.vstack(jac)
        step = np.linalg.lstsq(Jm, r, rcond=None)[0]
        offsets = offsets + step
        if np.linalg.norm(step) < 1e-13:
            break
    residual = float(np.linalg.norm(np.concatenate(
        [_pose_error(left.forward_kinematics(signs * qr + offsets)[n], reflect_pose(right.forward_kinematics(qr)[n]))
         for qr in postures for n in names])))
    if residual > 1e-8:
        raise ModelError(f"mirror_joint_map: the two arm models are not mirror images (residual {residual:.3g})")
    offsets[np.abs(offsets) < 1e-9] = 0.0
    log.debug("mirror_joint_map signs=%s offsets=%s residual=%.2e", signs, offsets, residual)
    return signs, offsets + 0.0


# ----------------------------------------------------------------------------------- inverse kinematics
#: dls_ik_step uses the closed form J⁺ = J^T (J J^T)^-1 only where det(J J^T) > this x trace(J J^T)^3,
#: which bounds the condition number of J J^T below its inverse (1e6: J⁺ to ~1e-10 relative); nearer a
#: singularity it takes the SVD pseudo-inverse (numpy.linalg.pinv, rcond 1e-6)
_GRAM_MIN_DET_RATIO = 1e-6


def _adjugate3(a00: float, a01: float, a02: float, a11: float, a12: float, a22: float) -> tuple[tuple, float]:
    """Adjugate (3x3, row-major nested tuples) and determinant of the symmetric matrix with upper
    triangle ``a00 a01 a02 / a11 a12 / a22`` (its inverse is adjugate / determinant)."""
    c00, c01, c02 = a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11
    c11, c12, c22 = a00 * a22 - a02 * a02, a01 * a02 - a00 * a12, a00 * a11 - a01 * a01
    return ((c00, c01, c02), (c01, c11, c12), (c02, c12, c22)), a00 * c00 + a01 * c01 + a02 * c02


def _solve3(adj: tuple, det: float, b: list[float]) -> list[float]:
    """``adj b / det``: the solution of the 3x3 system whose adjugate and determinant are given."""
    return [(r[0] * b[0] + r[1] * b[1] + r[2] * b[2]) / det for r in adj]


def dls_ik_step(J_pos: np.ndarray, err_m: np.ndarray, q: np.ndarray, q_pref: np.ndarray,
                damping_m: float = 0.02, posture_gain: float = 0.1) -> np.ndarray:
    """One damped-least-squares step (7,) rad toward a tip position error ``err_m`` (3,) m with the
    Jacobian ``J_pos`` (3, 7) (base axes, m/rad), plus a posture preference ``q_pref`` projected in the
    null space: ``dq = J^T (J J^T + λ² I)^-1 e + (I - J⁺ J) k (q_pref - q)`` (the exact projector ``J⁺``
    so the posture term never pulls the tip off the target).

    Computed as ``J^T [(J J^T + λ² I)^-1 e - (J J^T)^-1 J v] + v``, ``v = k (q_pref - q)`` (``J⁺ = J^T
    (J J^T)^-1`` for a full-rank J), with the two 3x3 inverses in closed form (Python floats): the same
    step as the SVD form to ~1e-12 rad at a fifth of its cost (it runs every control period of every
    simulated arm). Near a singularity (:data:`_GRAM_MIN_DET_RATIO`) the SVD pseudo-inverse is used."""
    v = posture_gain * (q_pref - q)
    G = J_pos @ J_pos.T
    (g00, g01, g02), (_, g11, g12), (_, _, g22) = G.tolist()
    adj_g, det_g = _adjugate3(g00, g01, g02, g11, g12, g22)
    trace = g00 + g11 + g22
    if not det_g > _GRAM_MIN_DET_RATIO * trace * trace * trace:
        A = G + (damping_m * damping_m) * np.eye(3)
        N = np.eye(J_pos.shape[1]) - np.linalg.pinv(J_pos, rcond=1e-6) @ J_pos
        return J_pos.T @ np.linalg.solve(A, err_m) + N @ v
    l2 = damping_m * damping_m
    adj_a, det_a = _adjugate3(g00 + l2, g01, g02, g11 + l2, g12, g22 + l2)
    y_task = _solve3(adj_a, det_a, err_m.tolist())
    y_null = _solve3(adj_g, det_g, (J_pos @ v).tolist())
    dq = J_pos.T @ np.array([y_task[0] - y_null[0], y_task[1] - y_null[1], y_task[2] - y_null[2]])
    dq += v
    return dq


def ik_position(model: ArmModel, target_m: np.ndarray, q_init: np.ndarray, q_pref: np.ndarray | None = None,
                frame: str = TIP_FRAME, iterations: int = 100, tol_m: float = 1e-6) -> tuple[np.ndarray, float]:
    """Joint angles (7,) rad putting ``frame`` at ``target_m`` (3,) m (base frame), by iterated
    :func:`dls_ik_step` clipped to the joint limits; returns ``(q, residual_m)``."""
    q = model.clip(q_init)
    q_pref = q if q_pref is None else np.asarray(q_pref, dtype=float)
    target_m = np.asarray(target_m, dtype=float)
    err = target_m - model.frame_pose(q, frame)[1]
    for _ in range(iterations):
        if np.linalg.norm(err) < tol_m:
            break
        J = model.frame_jacobian(q, frame, "world_aligned")[:3]
        q = model.clip(q + dls_ik_step(J, err, q, q_pref))
        err = target_m - model.frame_pose(q, frame)[1]
    return q, float(np.linalg.norm(err))
