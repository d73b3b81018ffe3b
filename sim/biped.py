"""The project's own Cassie-like biped, authored in code and written as URDF.

The robot is a floating pelvis with two five-joint legs (hip roll, hip yaw,
hip pitch, knee, ankle pitch: the joint set of Cassie without its passive
springs and four-bar linkages) and blade feet. Masses follow Cassie's
distribution (ANCHOR_FACTS: about 33 kg, CoM height 0.83-0.86 m, toe and
heel contact points about 0.174 m apart); every number is a field of
:class:`BipedSpec` with its unit in the name.

Names
-----
Joints (``JOINT_NAMES``), per side ``s`` in ``("left", "right")``:
``{s}_hip_roll`` (about x), ``{s}_hip_yaw`` (z), ``{s}_hip_pitch`` (y),
``{s}_knee`` (y), ``{s}_ankle_pitch`` (y). Positive hip pitch swings the
leg backwards, positive knee flexes it (knee forward, human-like), so the
nominal crouch is hip ``-a``, knee ``2a``, ankle ``-a``.

Links: ``pelvis`` (the floating base), ``{s}_hip_roll_link``,
``{s}_hip_yaw_link``, ``{s}_thigh``, ``{s}_shin``, ``{s}_foot_link`` (the
blade), and fixed frames (massless links on fixed joints):
``{s}_toe`` and ``{s}_heel`` (contact points on the sole),
``{s}_foot`` (their midpoint on the sole, x towards the toe: the foot frame
of ``foothold_api.RobotState`` and the ALIP contact point) and ``camera``
(on the pelvis front, x along the optical axis, y left, z up, pitched down
by ``camera_pitch_deg``).

Examples
--------
>>> spec = BipedSpec()
>>> m = biped_model(spec)
>>> round(m.total_mass_kg, 1), round(m.nominal_com_height_m, 3)
(32.0, 0.85)
>>> m.joint_names[:3]
('left_hip_roll', 'left_hip_yaw', 'left_hip_pitch')
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import pathlib
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from xml.sax.saxutils import quoteattr

import numpy as np

from foothold_api.config import check_positive, check_range
from foothold_api.errors import ConfigError

__all__ = [
    "BipedSpec",
    "BipedModel",
    "LinkSpec",
    "JointSpec",
    "SIDES",
    "LEG_JOINTS",
    "JOINT_NAMES",
    "biped_model",
    "generate_urdf",
    "write_urdf",
    "default_cache_dir",
]

log = logging.getLogger(__name__)

SIDES: tuple[str, str] = ("left", "right")
#: Leg joints from the pelvis outwards.
LEG_JOINTS: tuple[str, ...] = ("hip_roll", "hip_yaw", "hip_pitch", "knee", "ankle_pitch")
#: Every actuated joint, left leg then right leg.
JOINT_NAMES: tuple[str, ...] = tuple(f"{s}_{j}" for s in SIDES for j in LEG_JOINTS)

#: Mass of each fixed frame link: tiny but non-zero so every loader keeps it.
_FRAME_MASS_KG = 1e-4
_FRAME_INERTIA = 1e-9


@dataclass(frozen=True)
class BipedSpec:
    """Geometry, masses and limits of the biped (all SI, units in names).

    Defaults: Cassie-like. Total mass 32 kg (ANCHOR_FACTS: Cassie about
    33 kg); legs 0.46 m + 0.48 m; toe-heel distance 0.18 m (Cassie: about
    0.174 m); torque limits from Cassie's motors through their gear ratios
    (hip roll/yaw about 4.5 Nm x 25, hip pitch and knee about 12.2 Nm x 16,
    toe 0.9 Nm x 50). ``nominal_com_height_m`` fixes the nominal crouch: the
    knee angle is solved so that the CoM is that high above flat feet
    (ANCHOR_FACTS: H 0.85 m in the authors' simulation). The blade's centre
    (the foot frame) sits ``foot_offset_x_m`` ahead of the ankle axis, which
    puts it under the CoM in the nominal crouch (within a few millimetres).
    """

    pelvis_mass_kg: float = 15.4
    pelvis_size_m: tuple[float, float, float] = (0.24, 0.32, 0.2)
    pelvis_com_z_m: float = 0.05
    hip_spacing_m: float = 0.24
    hip_roll_offset_z_m: float = 0.06
    hip_roll_link_mass_kg: float = 1.0
    hip_yaw_offset_z_m: float = 0.06
    hip_yaw_link_mass_kg: float = 1.5
    hip_pitch_offset_z_m: float = 0.04
    thigh_length_m: float = 0.46
    thigh_mass_kg: float = 3.2
    shin_length_m: float = 0.48
    shin_mass_kg: float = 1.8
    leg_radius_m: float = 0.04
    foot_mass_kg: float = 0.8
    foot_length_m: float = 0.18
    foot_width_m: float = 0.04
    ankle_height_m: float = 0.035
    foot_offset_x_m: float = 0.035
    camera_offset_m: tuple[float, float, float] = (0.14, 0.0, 0.06)
    camera_pitch_deg: float = 35.0
    nominal_com_height_m: float = 0.85
    hip_roll_limit_rad: tuple[float, float] = (-0.26, 0.39)
    hip_yaw_limit_rad: tuple[float, float] = (-0.39, 0.39)
    hip_pitch_limit_rad: tuple[float, float] = (-2.0, 0.9)
    knee_limit_rad: tuple[float, float] = (0.0, 2.6)
    ankle_pitch_limit_rad: tuple[float, float] = (-1.3, 1.3)
    hip_roll_torque_nm: float = 112.5
    hip_yaw_torque_nm: float = 112.5
    hip_pitch_torque_nm: float = 195.0
    knee_torque_nm: float = 195.0
    ankle_pitch_torque_nm: float = 45.0
    joint_velocity_limit_rad_s: float = 20.0

    def __post_init__(self) -> None:
        o = "BipedSpec"
        for name in ("pelvis_mass_kg", "hip_roll_link_mass_kg", "hip_yaw_link_mass_kg",
                     "thigh_mass_kg", "shin_mass_kg", "foot_mass_kg", "thigh_length_m",
                     "shin_length_m", "leg_radius_m", "foot_length_m", "foot_width_m",
                     "ankle_height_m", "hip_spacing_m", "nominal_com_height_m",
                     "hip_roll_torque_nm", "hip_yaw_torque_nm", "hip_pitch_torque_nm",
                     "knee_torque_nm", "ankle_pitch_torque_nm", "joint_velocity_limit_rad_s"):
            check_positive(o, name, getattr(self, name))
        if any(not (math.isfinite(s) and s > 0) for s in self.pelvis_size_m):
            raise ConfigError(f"{o}.pelvis_size_m must be three sizes > 0")
        check_range(o, "camera_pitch_deg", self.camera_pitch_deg, 0.0, 89.0)
        if not math.isfinite(self.foot_offset_x_m):
            raise ConfigError(f"{o}.foot_offset_x_m must be finite")
        for j in LEG_JOINTS:
            lo, hi = getattr(self, f"{j}_limit_rad")
            if not lo < hi:
                raise ConfigError(f"{o}.{j}_limit_rad: lower {lo} must be below upper {hi}")

    @property
    def total_mass_kg(self) -> float:
        """Mass of the whole robot (fixed frames' negligible masses included)."""
        leg = (self.hip_roll_link_mass_kg + self.hip_yaw_link_mass_kg + self.thigh_mass_kg
               + self.shin_mass_kg + self.foot_mass_kg + 3 * _FRAME_MASS_KG)
        return self.pelvis_mass_kg + 2 * leg + _FRAME_MASS_KG


@dataclass(frozen=True)
class LinkSpec:
    """One link: mass (kg), CoM (m, in the link frame), diagonal inertia (kg m^2, at the CoM),
    and an optional shape (``("box", (sx, sy, sz))`` or ``("cylinder", (radius, length))``,
    standard URDF geometry only, so every URDF parser reads it)
    placed at ``shape_xyz_m``."""

    name: str
    mass_kg: float
    com_xyz_m: tuple[float, float, float]
    inertia_diag_kgm2: tuple[float, float, float]
    shape: tuple[str, tuple[float, ...]] | None = None
    shape_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rgba: tuple[float, float, float, float] = (0.6, 0.6, 0.65, 1.0)


@dataclass(frozen=True)
class JointSpec:
    """One joint: ``kind`` "revolute" or "fixed"; origin in the parent frame (m, rad)."""

    name: str
    kind: str
    parent: str
    child: str
    origin_xyz_m: tuple[float, float, float]
    origin_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    limit_rad: tuple[float, float] = (0.0, 0.0)
    effort_nm: float = 0.0
    velocity_rad_s: float = 0.0


@dataclass(frozen=True)
class BipedModel:
    """Named constants of a generated biped (see :func:`biped_model`).

    Attributes
    ----------
    spec : BipedSpec
    links : tuple of LinkSpec
        Root (``pelvis``) first, parents before children.
    joints : tuple of JointSpec
        Revolute and fixed joints, parents before children.
    joint_names : tuple of str
        Actuated joints (``JOINT_NAMES``).
    torque_limits_nm : mapping joint -> float
    joint_limits_rad : mapping joint -> (lower, upper)
    nominal_joint_positions_rad : mapping joint -> float
        The standing crouch: feet flat, CoM ``nominal_com_height_m`` above them.
    nominal_base_height_m : float
        Pelvis origin height above the soles in the nominal crouch.
    nominal_com_height_m : float
        CoM height above the soles in the nominal crouch (from this module's
        own kinematics; tests check it against PyBullet).
    total_mass_kg : float
    foot_frames, toe_frames, heel_frames : mapping side -> link name
    camera_frame : str
    T_base_camera : (4, 4) array
        Pose of ``camera`` in the ``pelvis`` frame.
    T_foot_toe, T_foot_heel : (4, 4) arrays
        Toe and heel frames in the foot frame (``+-foot_length_m / 2`` on x).
    """

    spec: BipedSpec
    links: tuple[LinkSpec, ...]
    joints: tuple[JointSpec, ...]
    joint_names: tuple[str, ...]
    torque_limits_nm: Mapping[str, float]
    joint_limits_rad: Mapping[str, tuple[float, float]]
    nominal_joint_positions_rad: Mapping[str, float]
    nominal_base_height_m: float
    nominal_com_height_m: float
    total_mass_kg: float
    foot_frames: Mapping[str, str] = field(default_factory=dict)
    toe_frames: Mapping[str, str] = field(default_factory=dict)
    heel_frames: Mapping[str, str] = field(default_factory=dict)
    camera_frame: str = "camera"
    T_base_camera: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_foot_toe: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_foot_heel: np.ndarray = field(default_factory=lambda: np.eye(4))
    base_link: str = "pelvis"

    def nominal_vector(self) -> np.ndarray:
        """Nominal joint positions (rad) in ``joint_names`` order."""
        return np.array([self.nominal_joint_positions_rad[j] for j in self.joint_names])

    def frame_poses(self, joint_positions: Mapping[str, float] | Sequence[float],
                    T_world_base: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Forward kinematics of every link frame.

        Parameters
        ----------
        joint_positions : mapping name -> rad, or (10,) in ``joint_names`` order
        T_world_base : (4, 4) array, optional
            Pelvis pose (identity by default).

        Returns
        -------
        dict link name -> (4, 4) array
            ``T_world_link``.
        """
        q = _joint_map(self.joint_names, joint_positions)
        T = {self.base_link: np.eye(4) if T_world_base is None else np.asarray(T_world_base)}
        for j in self.joints:
            T_pj = T[j.parent] @ _transform(j.origin_xyz_m, j.origin_rpy_rad)
            if j.kind == "revolute":
                T_pj = T_pj @ _axis_rotation(j.axis, q[j.name])
            T[j.child] = T_pj
        return T

    def com_position(self, joint_positions: Mapping[str, float] | Sequence[float],
                     T_world_base: np.ndarray | None = None) -> np.ndarray:
        """Whole-body CoM (3,) in the world frame, metres."""
        T = self.frame_poses(joint_positions, T_world_base)
        num = np.zeros(3)
        for link in self.links:
            num += link.mass_kg * (T[link.name] @ np.array([*link.com_xyz_m, 1.0]))[:3]
        return num / sum(link.mass_kg for link in self.links)


def _joint_map(names: Sequence[str], q: Mapping[str, float] | Sequence[float]
               ) -> dict[str, float]:
    if isinstance(q, Mapping):
        missing = [n for n in names if n not in q]
        if missing:
            raise ConfigError(f"joint positions missing {missing}")
        unknown = sorted(set(q) - set(names))
        if unknown:
            raise ConfigError(f"unknown joints {unknown}; valid: {list(names)}")
        return {n: float(q[n]) for n in names}
    arr = np.asarray(q, dtype=np.float64)
    if arr.shape != (len(names),):
        raise ConfigError(f"joint positions: expected shape ({len(names)},), got {arr.shape}")
    return dict(zip(names, arr.tolist(), strict=True))


def _rpy_matrix(rpy: Sequence[float]) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = (math.cos(r), math.sin(r), math.cos(p), math.sin(p),
                              math.cos(y), math.sin(y))
    # URDF: R = Rz(yaw) Ry(pitch) Rx(roll).
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def _transform(xyz: Sequence[float], rpy: Sequence[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rpy_matrix(rpy)
    T[:3, 3] = xyz
    return T


def _axis_rotation(axis: Sequence[float], angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
    return T


def _box_inertia(m: float, sx: float, sy: float, sz: float) -> tuple[float, float, float]:
    return (m * (sy**2 + sz**2) / 12, m * (sx**2 + sz**2) / 12, m * (sx**2 + sy**2) / 12)


def _rod_inertia(m: float, r: float, length: float) -> tuple[float, float, float]:
    """Solid cylinder along z."""
    ixx = m * (3 * r**2 + length**2) / 12
    return (ixx, ixx, m * r**2 / 2)


def _mirror_limit(lim: tuple[float, float]) -> tuple[float, float]:
    return (-lim[1], -lim[0])


def _structure(spec: BipedSpec) -> tuple[list[LinkSpec], list[JointSpec]]:
    s = spec
    px, py, pz = s.pelvis_size_m
    links = [LinkSpec("pelvis", s.pelvis_mass_kg, (0.0, 0.0, s.pelvis_com_z_m),
                      _box_inertia(s.pelvis_mass_kg, px, py, pz), ("box", (px, py, pz)),
                      (0.0, 0.0, s.pelvis_com_z_m), (0.25, 0.3, 0.45, 1.0))]
    joints: list[JointSpec] = []
    r = s.leg_radius_m
    for side in SIDES:
        sign = 1.0 if side == "left" else -1.0
        roll_lim = s.hip_roll_limit_rad if side == "left" else _mirror_limit(s.hip_roll_limit_rad)
        yaw_lim = s.hip_yaw_limit_rad if side == "left" else _mirror_limit(s.hip_yaw_limit_rad)
        hr, hy = f"{side}_hip_roll_link", f"{side}_hip_yaw_link"
        th, sh, ft = f"{side}_thigh", f"{side}_shin", f"{side}_foot_link"
        hrl = 0.08
        links += [
            LinkSpec(hr, s.hip_roll_link_mass_kg, (0.0, 0.0, -0.5 * s.hip_yaw_offset_z_m),
                     _box_inertia(s.hip_roll_link_mass_kg, hrl, hrl, hrl), ("box", (hrl,) * 3),
                     (0.0, 0.0, -0.5 * s.hip_yaw_offset_z_m)),
            LinkSpec(hy, s.hip_yaw_link_mass_kg, (0.0, 0.0, -0.5 * s.hip_pitch_offset_z_m),
                     _box_inertia(s.hip_yaw_link_mass_kg, hrl, hrl, hrl), None),
            # Motors sit near the hip: the thigh's CoM is at a third of its length.
            LinkSpec(th, s.thigh_mass_kg, (0.0, 0.0, -s.thigh_length_m / 3),
                     _rod_inertia(s.thigh_mass_kg, r, s.thigh_length_m),
                     ("cylinder", (r, s.thigh_length_m - 2 * r)),
                     (0.0, 0.0, -0.5 * s.thigh_length_m)),
            LinkSpec(sh, s.shin_mass_kg, (0.0, 0.0, -0.4 * s.shin_length_m),
                     _rod_inertia(s.shin_mass_kg, 0.75 * r, s.shin_length_m),
                     ("cylinder", (0.75 * r, s.shin_length_m - 1.5 * r)),
                     (0.0, 0.0, -0.5 * s.shin_length_m)),
            LinkSpec(ft, s.foot_mass_kg, (s.foot_offset_x_m, 0.0, -0.5 * s.ankle_height_m),
                     _box_inertia(s.foot_mass_kg, s.foot_length_m, s.foot_width_m,
                                  s.ankle_height_m),
                     ("box", (s.foot_length_m, s.foot_width_m, s.ankle_height_m)),
                     (s.foot_offset_x_m, 0.0, -0.5 * s.ankle_height_m), (0.2, 0.2, 0.2, 1.0)),
        ]
        joints += [
            JointSpec(f"{side}_hip_roll", "revolute", "pelvis", hr,
                      (0.0, sign * 0.5 * s.hip_spacing_m, -s.hip_roll_offset_z_m),
                      axis=(1.0, 0.0, 0.0), limit_rad=roll_lim, effort_nm=s.hip_roll_torque_nm),
            JointSpec(f"{side}_hip_yaw", "revolute", hr, hy, (0.0, 0.0, -s.hip_yaw_offset_z_m),
                      axis=(0.0, 0.0, 1.0), limit_rad=yaw_lim, effort_nm=s.hip_yaw_torque_nm),
            JointSpec(f"{side}_hip_pitch", "revolute", hy, th,
                      (0.0, 0.0, -s.hip_pitch_offset_z_m), axis=(0.0, 1.0, 0.0),
                      limit_rad=s.hip_pitch_limit_rad, effort_nm=s.hip_pitch_torque_nm),
            JointSpec(f"{side}_knee", "revolute", th, sh, (0.0, 0.0, -s.thigh_length_m),
                      axis=(0.0, 1.0, 0.0), limit_rad=s.knee_limit_rad,
                      effort_nm=s.knee_torque_nm),
            JointSpec(f"{side}_ankle_pitch", "revolute", sh, ft, (0.0, 0.0, -s.shin_length_m),
                      axis=(0.0, 1.0, 0.0), limit_rad=s.ankle_pitch_limit_rad,
                      effort_nm=s.ankle_pitch_torque_nm),
        ]
        half = 0.5 * s.foot_length_m
        for frame, x in (("toe", half), ("heel", -half), ("foot", 0.0)):
            name = f"{side}_{frame}"
            links.append(LinkSpec(name, _FRAME_MASS_KG, (0.0, 0.0, 0.0), (_FRAME_INERTIA,) * 3))
            joints.append(JointSpec(f"{name}_fixed", "fixed", ft, name,
                                    (s.foot_offset_x_m + x, 0.0, -s.ankle_height_m)))
        joints = [
            JointSpec(j.name, j.kind, j.parent, j.child, j.origin_xyz_m, j.origin_rpy_rad,
                      j.axis, j.limit_rad, j.effort_nm,
                      s.joint_velocity_limit_rad_s if j.kind == "revolute" else 0.0)
            for j in joints
        ]
    links.append(LinkSpec("camera", _FRAME_MASS_KG, (0.0, 0.0, 0.0), (_FRAME_INERTIA,) * 3))
    joints.append(JointSpec("camera_fixed", "fixed", "pelvis", "camera", s.camera_offset_m,
                            (0.0, math.radians(s.camera_pitch_deg), 0.0)))
    return links, joints


def _crouch(a: float) -> dict[str, float]:
    q = {}
    for side in SIDES:
        q.update({f"{side}_hip_roll": 0.0, f"{side}_hip_yaw": 0.0, f"{side}_hip_pitch": -a,
                  f"{side}_knee": 2 * a, f"{side}_ankle_pitch": -a})
    return q


def biped_model(spec: BipedSpec | None = None) -> BipedModel:
    """Links, joints and named constants of the biped described by ``spec``.

    The nominal crouch angle ``a`` (hip ``-a``, knee ``2a``, ankle ``-a``) is
    found by bisection so that the CoM is ``spec.nominal_com_height_m`` above
    the soles.

    Raises
    ------
    ConfigError
        If that CoM height is out of reach of the legs.
    """
    spec = BipedSpec() if spec is None else spec
    links, joints = _structure(spec)
    model = BipedModel(
        spec=spec, links=tuple(links), joints=tuple(joints), joint_names=JOINT_NAMES,
        torque_limits_nm={}, joint_limits_rad={}, nominal_joint_positions_rad={},
        nominal_base_height_m=0.0, nominal_com_height_m=0.0, total_mass_kg=0.0,
    )

    def com_above_sole(a: float) -> tuple[float, float]:
        T = model.frame_poses(_crouch(a))
        sole_z = T["left_foot"][2, 3]
        return float(model.com_position(_crouch(a))[2] - sole_z), float(-sole_z)

    lo, hi = 0.0, 1.2  # crouch angle range, rad; CoM height decreases with a
    if not com_above_sole(hi)[0] <= spec.nominal_com_height_m <= com_above_sole(lo)[0]:
        raise ConfigError(
            f"BipedSpec.nominal_com_height_m {spec.nominal_com_height_m} is out of reach: "
            f"{com_above_sole(hi)[0]:.3f}..{com_above_sole(lo)[0]:.3f} m"
        )
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if com_above_sole(mid)[0] > spec.nominal_com_height_m:
            lo = mid
        else:
            hi = mid
    a = 0.5 * (lo + hi)
    com_h, base_h = com_above_sole(a)
    revolute = [j for j in joints if j.kind == "revolute"]
    half = 0.5 * spec.foot_length_m
    T_toe, T_heel = np.eye(4), np.eye(4)
    T_toe[0, 3], T_heel[0, 3] = half, -half
    T_cam = _transform(spec.camera_offset_m, (0.0, math.radians(spec.camera_pitch_deg), 0.0))
    for arr in (T_toe, T_heel, T_cam):
        arr.setflags(write=False)
    return BipedModel(
        spec=spec, links=tuple(links), joints=tuple(joints), joint_names=JOINT_NAMES,
        torque_limits_nm={j.name: j.effort_nm for j in revolute},
        joint_limits_rad={j.name: j.limit_rad for j in revolute},
        nominal_joint_positions_rad=_crouch(a),
        nominal_base_height_m=base_h, nominal_com_height_m=com_h,
        total_mass_kg=sum(link.mass_kg for link in links),
        foot_frames={s: f"{s}_foot" for s in SIDES},
        toe_frames={s: f"{s}_toe" for s in SIDES},
        heel_frames={s: f"{s}_heel" for s in SIDES},
        camera_frame="camera", T_base_camera=T_cam, T_foot_toe=T_toe, T_foot_heel=T_heel,
    )


def _f(x: float) -> str:
    return repr(float(x))


def _v(xs: Sequence[float]) -> str:
    return " ".join(_f(x) for x in xs)


def generate_urdf(model: BipedModel | None = None) -> str:
    """URDF text of ``model`` (default: :func:`biped_model` of the default spec).

    Every link has an explicit inertial (fixed frames get a negligible mass
    so no loader substitutes its own default). Link damping is not set (the
    world sets it to zero).
    """
    model = biped_model() if model is None else model
    out = ['<?xml version="1.0"?>', '<robot name="footholds_biped">']
    for link in model.links:
        out.append(f"  <link name={quoteattr(link.name)}>")
        ixx, iyy, izz = link.inertia_diag_kgm2
        out.append(f'    <inertial><origin xyz="{_v(link.com_xyz_m)}" rpy="0 0 0"/>'
                   f'<mass value="{_f(link.mass_kg)}"/>'
                   f'<inertia ixx="{_f(ixx)}" ixy="0" ixz="0" iyy="{_f(iyy)}" iyz="0" '
                   f'izz="{_f(izz)}"/></inertial>')
        if link.shape is not None:
            kind, dims = link.shape
            if kind == "box":
                geom = f'<box size="{_v(dims)}"/>'
            else:
                geom = f'<cylinder radius="{_f(dims[0])}" length="{_f(dims[1])}"/>'
            origin = f'<origin xyz="{_v(link.shape_xyz_m)}" rpy="0 0 0"/>'
            out.append(f"    <visual>{origin}<geometry>{geom}</geometry>"
                       f'<material name="{link.name}_mat"><color rgba="{_v(link.rgba)}"/>'
                       "</material></visual>")
            out.append(f"    <collision>{origin}<geometry>{geom}</geometry></collision>")
        out.append("  </link>")
    for j in model.joints:
        out.append(f"  <joint name={quoteattr(j.name)} type={quoteattr(j.kind)}>")
        out.append(f"    <parent link={quoteattr(j.parent)}/><child link={quoteattr(j.child)}/>")
        out.append(f'    <origin xyz="{_v(j.origin_xyz_m)}" rpy="{_v(j.origin_rpy_rad)}"/>')
        if j.kind == "revolute":
            out.append(f'    <axis xyz="{_v(j.axis)}"/>')
            out.append(f'    <limit lower="{_f(j.limit_rad[0])}" upper="{_f(j.limit_rad[1])}" '
                       f'effort="{_f(j.effort_nm)}" velocity="{_f(j.velocity_rad_s)}"/>')
            out.append('    <dynamics damping="0" friction="0"/>')
        out.append("  </joint>")
    out.append("</robot>")
    return "\n".join(out) + "\n"


def default_cache_dir() -> pathlib.Path:
    """``$FOOTHOLDS_CACHE`` or ``~/.cache/footholds``."""
    env = os.environ.get("FOOTHOLDS_CACHE")
    return pathlib.Path(env).expanduser() if env else pathlib.Path.home() / ".cache" / "footholds"


def write_urdf(model: BipedModel | None = None,
               cache_dir: str | os.PathLike[str] | None = None) -> pathlib.Path:
    """Write the URDF to ``cache_dir/biped/biped_<hash>.urdf`` and return the path.

    The file name carries a hash of the content, so a changed spec never
    reuses a stale file; the write is atomic (temporary file, then rename),
    so concurrent callers are safe.
    """
    text = generate_urdf(model)
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    folder = pathlib.Path(cache_dir) if cache_dir is not None else default_cache_dir()
    folder = folder / "biped"
    path = folder / f"biped_{digest}.urdf"
    if path.is_file() and path.read_text() == text:
        return path
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".biped_", suffix=".urdf", dir=folder)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)
    log.debug("wrote biped URDF %s", path)
    return path
