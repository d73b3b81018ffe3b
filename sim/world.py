"""PyBullet worlds built from the terrain model, and the biped loaded into them.

The terrain's boxes and ramps become static PyBullet bodies with identical
collision and visual geometry (boxes as boxes, ramps as the static triangle
mesh of their 8 corners), so what the simulated robot touches and
what the simulated camera sees is exactly :class:`sim.terrain.Terrain`. A
ground plane, when the terrain has one, is a large thin box whose top is at
``ground_height_m`` (TinyRenderer draws boxes; it is the visible ground too).

The biped is loaded with the pitfalls measured in ``ARCHITECTURE.md``
handled: ``URDF_USE_INERTIA_FROM_FILE``, zero link and joint damping, and
the default velocity motors disabled so torque commands act alone (PyBullet
clears torques every step: :meth:`SimBiped.set_torques` must be called
before every :meth:`World.step`). Joints and links are addressed by name.

Time is counted in physics steps (``World.step_count``); nothing reads the
wall clock.

Examples
--------
>>> from sim.terrain import make_terrain
>>> with World(make_terrain("flat")) as w:
...     robot = w.add_biped()
...     _ = robot.stand_at((0.0, 0.0))
...     w.step(10)
...     round(w.time_s, 3), robot.joint_index("left_knee") >= 0
(0.01, True)
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from foothold_api.config import check_choice, check_nonnegative, check_positive
from foothold_api.errors import ConfigError
from sim.biped import SIDES, BipedModel, biped_model, write_urdf
from sim.terrain import PRISM_TRIANGLES, Box, Ramp, Terrain

__all__ = ["WorldConfig", "World", "SimBiped", "pose_matrix", "pose_from_matrix"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class WorldConfig:
    """Physics settings of a :class:`World`.

    Parameters
    ----------
    time_step_s : float
        Physics step (1 kHz, as the OSC loop in ANCHOR_FACTS).
    gravity_mps2 : float
        Magnitude of gravity along -z.
    friction : float
        Lateral friction of the terrain and the feet (ANCHOR_FACTS: 1.0 in
        the authors' simulation).
    solver_iterations : int
        Constraint solver iterations per step.
    ground_box_size_m : float
        Side of the square box standing in for an infinite ground plane.
    mode : {"direct", "gui"}
        PyBullet connection mode (DIRECT needs no display).
    """

    time_step_s: float = 0.001
    gravity_mps2: float = 9.81
    friction: float = 1.0
    solver_iterations: int = 50
    ground_box_size_m: float = 200.0
    mode: Literal["direct", "gui"] = "direct"

    def __post_init__(self) -> None:
        o = "WorldConfig"
        check_positive(o, "time_step_s", self.time_step_s)
        check_nonnegative(o, "gravity_mps2", self.gravity_mps2)
        check_nonnegative(o, "friction", self.friction)
        check_positive(o, "ground_box_size_m", self.ground_box_size_m)
        if not 1 <= self.solver_iterations <= 10_000:
            raise ConfigError(f"{o}.solver_iterations must be in [1, 10000]")
        check_choice(o, "mode", self.mode, ("direct", "gui"))


def pose_matrix(position: Sequence[float], quat_xyzw: Sequence[float]) -> np.ndarray:
    """(4, 4) pose from a position and a PyBullet quaternion (x, y, z, w)."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    T = np.eye(4)
    T[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    T[:3, 3] = position
    return T


def pose_from_matrix(T: npt.ArrayLike) -> tuple[list[float], list[float]]:
    """Position and PyBullet quaternion (x, y, z, w) of a (4, 4) pose."""
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise ConfigError(f"pose: expected a finite (4, 4) matrix, got shape {M.shape}")
    R = M[:3, :3]
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, \
            (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, \
            (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, \
            (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, \
            (R[1, 2] + R[2, 1]) / s, 0.25 * s
    return [float(v) for v in M[:3, 3]], [float(x), float(y), float(z), float(w)]


def _yaw_quat(yaw: float) -> list[float]:
    return [0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)]


class World:
    """A PyBullet physics client holding one terrain (and optionally bipeds).

    Parameters
    ----------
    terrain : Terrain
        The ground truth to build.
    config : WorldConfig, optional

    Attributes
    ----------
    client : int
        PyBullet physics client id (pass as ``physicsClientId``).
    terrain_body_ids : tuple of int
        Body of each terrain primitive, in ``terrain.primitives`` order.
    ground_body_id : int or None
    step_count : int
        Physics steps taken since construction.
    """

    def __init__(self, terrain: Terrain, config: WorldConfig | None = None) -> None:
        import pybullet as pb

        if not isinstance(terrain, Terrain):
            raise ConfigError(f"World: expected a Terrain, got {type(terrain).__name__}")
        self.config = WorldConfig() if config is None else config
        self.terrain = terrain
        self._pb = pb
        self.client: int = pb.connect(pb.GUI if self.config.mode == "gui" else pb.DIRECT)
        if self.client < 0:
            raise RuntimeError("World: could not connect to PyBullet")
        self._closed = False
        c = self.client
        pb.resetSimulation(physicsClientId=c)
        pb.setGravity(0.0, 0.0, -self.config.gravity_mps2, physicsClientId=c)
        pb.setPhysicsEngineParameter(fixedTimeStep=self.config.time_step_s,
                                     numSolverIterations=self.config.solver_iterations,
                                     physicsClientId=c)
        self.step_count = 0
        self.bipeds: list[SimBiped] = []
        self.terrain_body_ids = tuple(self._add_primitive(p) for p in terrain.primitives)
        self.ground_body_id: int | None = None
        if terrain.ground_height_m is not None:
            self.ground_body_id = self._add_ground(terrain.ground_height_m)
        log.debug("World: %d terrain bodies, client %d", len(self.terrain_body_ids), c)

    # ------------------------------------------------------------ construction
    def _static_body(self, col: int, vis: int, pos: Sequence[float],
                     orn: Sequence[float]) -> int:
        pb, c = self._pb, self.client
        body = pb.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=col,
                                  baseVisualShapeIndex=vis, basePosition=list(pos),
                                  baseOrientation=list(orn), physicsClientId=c)
        pb.changeDynamics(body, -1, lateralFriction=self.config.friction, physicsClientId=c)
        return int(body)

    def _add_primitive(self, prim: Box | Ramp) -> int:
        pb, c = self._pb, self.client
        color = [0.55, 0.5, 0.45, 1.0] if isinstance(prim, Box) else [0.45, 0.55, 0.5, 1.0]
        if isinstance(prim, Box):
            half = [0.5 * prim.size_xy[0], 0.5 * prim.size_xy[1],
                    0.5 * (prim.z_top_m - prim.z_bottom_m)]
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
            vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=color,
                                       physicsClientId=c)
            pos = [prim.center_xy[0], prim.center_xy[1], 0.5 * (prim.z_top_m + prim.z_bottom_m)]
            return self._static_body(col, vis, pos, _yaw_quat(prim.yaw_rad))
        verts = prim.vertices()
        centre = verts.mean(axis=0)
        local = (verts - centre).tolist()
        idx = [i for tri in PRISM_TRIANGLES for i in tri]
        # A static triangle mesh: exact in ray tests and contact (a convex hull would
        # carry Bullet's collision margin and grow the ramp by about 1 mm).
        col = pb.createCollisionShape(pb.GEOM_MESH, vertices=local, indices=idx,
                                      flags=pb.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_MESH, vertices=local, indices=idx, rgbaColor=color,
                                   physicsClientId=c)
        return self._static_body(col, vis, centre.tolist(), [0.0, 0.0, 0.0, 1.0])

    def _add_ground(self, height_m: float) -> int:
        pb, c = self._pb, self.client
        s = 0.5 * self.config.ground_box_size_m
        half = [s, s, 0.5]
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half,
                                   rgbaColor=[0.5, 0.5, 0.5, 1.0], physicsClientId=c)
        return self._static_body(col, vis, [0.0, 0.0, height_m - 0.5], [0.0, 0.0, 0.0, 1.0])

    def add_biped(self, model: BipedModel | None = None, cache_dir: str | None = None
                  ) -> SimBiped:
        """Load the biped (default model) at the origin; place it with :meth:`SimBiped.reset`
        or :meth:`SimBiped.stand_at`."""
        model = biped_model() if model is None else model
        path = write_urdf(model, cache_dir)
        robot = SimBiped(self, model, str(path))
        self.bipeds.append(robot)
        return robot

    # ------------------------------------------------------------------ stepping
    @property
    def time_step_s(self) -> float:
        return self.config.time_step_s

    @property
    def time_s(self) -> float:
        """Simulated time, ``step_count * time_step_s``."""
        return self.step_count * self.config.time_step_s

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps (torques set before apply to the first only)."""
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ConfigError(f"World.step: n must be an int >= 0, got {n!r}")
        for _ in range(n):
            self._pb.stepSimulation(physicsClientId=self.client)
            self.step_count += 1

    def close(self) -> None:
        """Disconnect the physics client (idempotent)."""
        if not self._closed:
            self._pb.disconnect(physicsClientId=self.client)
            self._closed = True

    def __enter__(self) -> World:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown: pybullet may be gone
            pass


class SimBiped:
    """The biped in a :class:`World`, addressed by joint and link names.

    Use :meth:`World.add_biped` to create one.

    Attributes
    ----------
    model : BipedModel
    body_id : int
    joint_names : tuple of str
        Actuated joints, in the order of every array this class takes or returns.
    """

    def __init__(self, world: World, model: BipedModel, urdf_path: str) -> None:
        pb = world._pb
        self.world = world
        self.model = model
        self._pb = pb
        c = self._c = world.client
        self.body_id = int(pb.loadURDF(urdf_path, basePosition=[0, 0, model.nominal_base_height_m],
                                       flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c))
        self._joint_index: dict[str, int] = {}
        self._link_index: dict[str, int] = {model.base_link: -1}
        for i in range(pb.getNumJoints(self.body_id, physicsClientId=c)):
            info = pb.getJointInfo(self.body_id, i, physicsClientId=c)
            self._joint_index[info[1].decode()] = i
            self._link_index[info[12].decode()] = i
        missing = [j for j in model.joint_names if j not in self._joint_index]
        if missing:
            raise RuntimeError(f"SimBiped: URDF lacks joints {missing}")
        self.joint_names = model.joint_names
        self._idx = [self._joint_index[j] for j in self.joint_names]
        self._limits = np.array([model.torque_limits_nm[j] for j in self.joint_names])
        for link in range(-1, pb.getNumJoints(self.body_id, physicsClientId=c)):
            pb.changeDynamics(self.body_id, link, linearDamping=0.0, angularDamping=0.0,
                              jointDamping=0.0, lateralFriction=world.config.friction,
                              physicsClientId=c)
        # The default velocity motors would otherwise fight every torque command.
        pb.setJointMotorControlArray(self.body_id, self._idx, pb.VELOCITY_CONTROL,
                                     forces=[0.0] * len(self._idx), physicsClientId=c)
        dyn = pb.getDynamicsInfo(self.body_id, -1, physicsClientId=c)
        # PyBullet's base position is its inertial frame; keep the offset to the link frame.
        self._T_link_inertial = pose_matrix(dyn[3], dyn[4])
        self._masses = np.array([pb.getDynamicsInfo(self.body_id, i, physicsClientId=c)[0]
                                 for i in range(-1, pb.getNumJoints(self.body_id,
                                                                    physicsClientId=c))])
        self._foot_link = {s: self._link_index[f"{s}_foot_link"] for s in SIDES}

    # ----------------------------------------------------------------- names
    def joint_index(self, name: str) -> int:
        """PyBullet joint index of ``name`` (its child link has the same index)."""
        try:
            return self._joint_index[name]
        except KeyError:
            raise ConfigError(f"unknown joint {name!r}; valid: {sorted(self._joint_index)}"
                              ) from None

    def link_index(self, name: str) -> int:
        """PyBullet link index of ``name`` (-1 for the pelvis)."""
        try:
            return self._link_index[name]
        except KeyError:
            raise ConfigError(f"unknown link {name!r}; valid: {sorted(self._link_index)}"
                              ) from None

    @property
    def link_names(self) -> tuple[str, ...]:
        return tuple(self._link_index)

    @property
    def total_mass_kg(self) -> float:
        """Mass as PyBullet holds it."""
        return float(self._masses.sum())

    # ----------------------------------------------------------------- state
    def _joint_vector(self, value: Mapping[str, float] | npt.ArrayLike | None,
                      what: str) -> np.ndarray:
        if value is None:
            return np.zeros(len(self.joint_names))
        if isinstance(value, Mapping):
            unknown = sorted(set(value) - set(self.joint_names))
            if unknown:
                raise ConfigError(f"{what}: unknown joints {unknown}; valid: "
                                  f"{list(self.joint_names)}")
            return np.array([float(value.get(j, 0.0)) for j in self.joint_names])
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape != (len(self.joint_names),) or not np.all(np.isfinite(arr)):
            raise ConfigError(f"{what}: expected {len(self.joint_names)} finite values, "
                              f"got shape {arr.shape}")
        return arr

    def reset(self, T_world_base: npt.ArrayLike,
              joint_positions: Mapping[str, float] | npt.ArrayLike | None = None,
              base_twist: npt.ArrayLike | None = None,
              joint_velocities: Mapping[str, float] | npt.ArrayLike | None = None) -> None:
        """Teleport the robot.

        Parameters
        ----------
        T_world_base : (4, 4) array
            Pelvis link-frame pose.
        joint_positions, joint_velocities : mapping or (10,) array, optional
            Missing joints (or None) are zero; rad and rad/s.
        base_twist : (6,) array, optional
            ``[vx, vy, vz, wx, wy, wz]`` of the pelvis frame origin, both in
            the world frame.
        """
        pb, c = self._pb, self._c
        T = np.asarray(T_world_base, dtype=np.float64)
        pos, orn = pose_from_matrix(T @ self._T_link_inertial)
        pb.resetBasePositionAndOrientation(self.body_id, pos, orn, physicsClientId=c)
        q = self._joint_vector(joint_positions, "joint_positions")
        qd = self._joint_vector(joint_velocities, "joint_velocities")
        for i, qi, qdi in zip(self._idx, q, qd, strict=True):
            pb.resetJointState(self.body_id, i, float(qi), float(qdi), physicsClientId=c)
        tw = np.zeros(6) if base_twist is None else np.asarray(base_twist, dtype=np.float64)
        if tw.shape != (6,) or not np.all(np.isfinite(tw)):
            raise ConfigError("base_twist: expected 6 finite values")
        # PyBullet sets the velocity of the inertial frame: shift v by w x r.
        r = T[:3, :3] @ self._T_link_inertial[:3, 3]
        v_com = tw[:3] + np.cross(tw[3:], r)
        pb.resetBaseVelocity(self.body_id, v_com.tolist(), tw[3:].tolist(), physicsClientId=c)

    def stand_at(self, xy: Sequence[float] = (0.0, 0.0), yaw_rad: float = 0.0,
                 clearance_m: float = 0.0) -> np.ndarray:
        """Reset to the nominal crouch with the soles ``clearance_m`` above the terrain.

        The support height is the highest terrain height under either foot's
        toe or heel. Returns the pelvis pose (4, 4) used.
        """
        model = self.model
        q = model.nominal_joint_positions_rad
        T_base = np.eye(4)
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        T_base[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        T_base[:2, 3] = xy
        frames = model.frame_poses(q, T_base)
        pts = np.array([frames[f"{sd}_{k}"][:2, 3] for sd in SIDES for k in ("toe", "heel")])
        h = self.world.terrain.height(pts)
        if np.all(np.isnan(h)):
            raise ConfigError(f"stand_at: no terrain under the feet at {tuple(xy)}")
        T_base[2, 3] = float(np.nanmax(h)) + model.nominal_base_height_m + clearance_m
        self.reset(T_base, q)
        return T_base

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions (rad) and velocities (rad/s), in ``joint_names`` order."""
        states = self._pb.getJointStates(self.body_id, self._idx, physicsClientId=self._c)
        return (np.array([s[0] for s in states]), np.array([s[1] for s in states]))

    def base_pose(self) -> np.ndarray:
        """``T_world_pelvis`` (4, 4) of the pelvis link frame."""
        pos, orn = self._pb.getBasePositionAndOrientation(self.body_id, physicsClientId=self._c)
        return pose_matrix(pos, orn) @ np.linalg.inv(self._T_link_inertial)

    def base_twist(self) -> np.ndarray:
        """``[vx, vy, vz, wx, wy, wz]`` of the pelvis frame origin, world frame."""
        v, w = self._pb.getBaseVelocity(self.body_id, physicsClientId=self._c)
        T = self.base_pose()
        r = T[:3, :3] @ self._T_link_inertial[:3, 3]
        v_link = np.asarray(v) - np.cross(np.asarray(w), r)
        return np.concatenate([v_link, w])

    def link_pose(self, name: str) -> np.ndarray:
        """``T_world_link`` (4, 4) of the URDF frame of link ``name``."""
        i = self.link_index(name)
        if i < 0:
            return self.base_pose()
        st = self._pb.getLinkState(self.body_id, i, computeForwardKinematics=True,
                                   physicsClientId=self._c)
        return pose_matrix(st[4], st[5])

    def com_position(self) -> np.ndarray:
        """Whole-body CoM (3,) from PyBullet's link inertial frames, metres."""
        pb, c = self._pb, self._c
        pos = [np.asarray(pb.getBasePositionAndOrientation(self.body_id, physicsClientId=c)[0])]
        for i in range(len(self._masses) - 1):
            pos.append(np.asarray(pb.getLinkState(self.body_id, i, computeForwardKinematics=True,
                                                  physicsClientId=c)[0]))
        return (self._masses[:, None] * np.array(pos)).sum(axis=0) / self._masses.sum()

    # --------------------------------------------------------------- actuation
    def set_torques(self, torques: Mapping[str, float] | npt.ArrayLike) -> np.ndarray:
        """Command joint torques (N m) for the next step, saturated at the torque limits.

        PyBullet clears torques every step: call this before every step.
        Returns the applied (saturated) torques in ``joint_names`` order.
        """
        tau = np.clip(self._joint_vector(torques, "torques"), -self._limits, self._limits)
        self._pb.setJointMotorControlArray(self.body_id, self._idx, self._pb.TORQUE_CONTROL,
                                           forces=tau.tolist(), physicsClientId=self._c)
        return tau

    def pd_torques(self, q_des: Mapping[str, float] | npt.ArrayLike, kp: float | npt.ArrayLike,
                   kd: float | npt.ArrayLike) -> np.ndarray:
        """Joint PD torques ``kp (q_des - q) - kd qd`` (unsaturated), ``joint_names`` order."""
        q, qd = self.joint_state()
        return np.asarray(kp) * (self._joint_vector(q_des, "q_des") - q) - np.asarray(kd) * qd

    # ----------------------------------------------------------------- contact
    def foot_contact_force(self, side: str) -> float:
        """Total normal contact force (N) on the ``side`` foot from anything else."""
        if side not in SIDES:
            raise ConfigError(f"side must be one of {list(SIDES)}, got {side!r}")
        pts = self._pb.getContactPoints(bodyA=self.body_id, linkIndexA=self._foot_link[side],
                                        physicsClientId=self._c)
        return float(sum(p[9] for p in pts if p[2] != self.body_id))

    def foot_in_contact(self, side: str, threshold_n: float = 1.0) -> bool:
        """Whether the ``side`` foot carries more than ``threshold_n`` of normal force."""
        return self.foot_contact_force(side) > threshold_n

    def debug_info(self) -> dict[str, Any]:
        """Link and joint indices, for logs."""
        return {"body_id": self.body_id, "joints": dict(self._joint_index),
                "links": dict(self._link_index)}
