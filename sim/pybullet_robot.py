"""The PyBullet backend of :class:`controller_client.robot.SimulatedRobot` on the project's biped.

Wraps a :class:`sim.world.World` and its :class:`sim.world.SimBiped`: state
by name (base pose and world-frame twist of the pelvis frame, joints,
toe / heel contact flags), torques by name, time counted in physics steps.

Contact flags: a PyBullet contact point on a foot link counts for the toe
when it lies ahead of the foot frame's origin along the foot's x axis,
otherwise for the heel; a point is in contact when its normal force exceeds
``contact_threshold_n``.

Examples
--------
>>> from sim.terrain import make_terrain
>>> from sim.world import World
>>> robot = PyBulletRobot(World(make_terrain("flat")))
>>> robot.reset_standing()
>>> robot.step(5)
>>> s = robot.read_state()
>>> round(s.time_s, 3), len(s.joint_names), sorted(s.contacts)[:2]
(0.005, 10, ['left_heel', 'left_toe'])
>>> robot.close()
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

import numpy as np

from controller_client.robot import (
    RobotError,
    RobotSample,
    SimulatedRobot,
    matrix_to_quat_wxyz,
    quat_wxyz_to_matrix,
    torque_vector,
)
from sim.biped import SIDES, BipedModel
from sim.world import SimBiped, World

__all__ = ["PyBulletRobot"]

log = logging.getLogger(__name__)


def _quat_xyzw_of(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a (3, 3) rotation."""
    w, x, y, z = matrix_to_quat_wxyz(r)
    return np.array([x, y, z, w])


def _quat_mul_xyzw(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a b`` of two (x, y, z, w) quaternions (4,)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz])


class PyBulletRobot(SimulatedRobot):
    """The biped in a PyBullet world behind the robot interface.

    Parameters
    ----------
    world : World
        Owns the physics client; closed by :meth:`close`.
    model : BipedModel, optional
        Biped to load (default model).
    contact_threshold_n : float
        Normal force above which a toe or heel counts as in contact.
    """

    def __init__(self, world: World, model: BipedModel | None = None,
                 contact_threshold_n: float = 5.0) -> None:
        self.world = world
        self.biped: SimBiped = world.add_biped(model)
        self.model = self.biped.model
        self._pb = world._pb
        self._threshold = contact_threshold_n
        self._joints = tuple(self.biped.joint_names)
        self._contacts = tuple(f"{s}_{k}" for s in SIDES for k in ("toe", "heel"))
        self._foot_links = {s: self.biped.link_index(f"{s}_foot_link") for s in SIDES}
        self._foot_frames = {s: f"{s}_foot" for s in SIDES}
        self._tau = np.zeros(len(self._joints))
        self._applied = np.zeros(len(self._joints))
        self._pending_force: np.ndarray | None = None
        self._step0 = world.step_count
        # read_state's fast path: PyBullet ids, the pelvis inertial offset, the frame links.
        self._body = self.biped.body_id
        self._jidx = [self.biped.joint_index(j) for j in self._joints]
        t_li = self.biped._T_link_inertial
        self._r_li_t = t_li[:3, :3].T.copy()
        self._p_li = t_li[:3, 3].copy()
        self._q_li_conj = _quat_xyzw_of(t_li[:3, :3]) * np.array([-1.0, -1.0, -1.0, 1.0])
        self._frame_links = {s: self.biped.link_index(self._foot_frames[s]) for s in SIDES}

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._joints

    @property
    def contact_names(self) -> tuple[str, ...]:
        return self._contacts

    @property
    def time_step_s(self) -> float:
        return self.world.time_step_s

    @property
    def step_count(self) -> int:
        return self.world.step_count - self._step0

    def torque_limits(self) -> Mapping[str, float]:
        return dict(self.model.torque_limits_nm)

    def reset_standing(self, xy: tuple[float, float] = (0.0, 0.0), yaw_rad: float = 0.0,
                       clearance_m: float = 0.002) -> None:
        """Place the robot in its nominal crouch above the terrain at ``xy``."""
        self.biped.stand_at(xy, yaw_rad, clearance_m)
        self._tau[:] = 0.0

    def send_torques(self, torques: Mapping[str, float]) -> None:
        self._tau = torque_vector(self._joints, torques)

    def apply_base_impulse(self, impulse_ns: np.ndarray) -> None:
        """Apply a world-frame impulse (N s) at the pelvis CoM during the next physics step."""
        imp = np.asarray(impulse_ns, dtype=np.float64)
        if imp.shape != (3,) or not np.all(np.isfinite(imp)):
            raise RobotError("impulse_ns must be 3 finite numbers")
        self._pending_force = imp / self.time_step_s

    def step(self, n: int = 1) -> None:
        pb, c, body = self._pb, self.world.client, self.biped.body_id
        for _ in range(n):
            self._applied = self.biped.set_torques(self._tau)
            if self._pending_force is not None:
                pos, _ = pb.getBasePositionAndOrientation(body, physicsClientId=c)
                pb.applyExternalForce(body, -1, self._pending_force.tolist(), list(pos),
                                      pb.WORLD_FRAME, physicsClientId=c)
                self._pending_force = None
            self.world.step(1)

    def _contact_flags(self) -> dict[str, bool]:
        pb, c, body = self._pb, self.world.client, self._body
        out = {}
        for s in SIDES:
            pts = pb.getContactPoints(bodyA=body, linkIndexA=self._foot_links[s],
                                      physicsClientId=c)
            toe = heel = 0.0
            if pts:
                st = pb.getLinkState(body, self._frame_links[s], computeForwardKinematics=True,
                                     physicsClientId=c)
                (ox, oy, oz), (x, y, z, w) = st[4], st[5]
                # the foot frame's x axis (first column of its rotation)
                ax, ay, az = 1 - 2 * (y * y + z * z), 2 * (x * y + z * w), 2 * (x * z - y * w)
                for p in pts:
                    if p[2] == body:
                        continue
                    px, py, pz = p[5]
                    if (px - ox) * ax + (py - oy) * ay + (pz - oz) * az >= 0.0:
                        toe += p[9]
                    else:
                        heel += p[9]
            out[f"{s}_toe"] = toe > self._threshold
            out[f"{s}_heel"] = heel > self._threshold
        return out

    def read_state(self) -> RobotSample:
        pb, c, body = self._pb, self.world.client, self._body
        states = pb.getJointStates(body, self._jidx, physicsClientId=c)
        q = np.array([st[0] for st in states])
        qd = np.array([st[1] for st in states])
        pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=c)
        v, w = pb.getBaseVelocity(body, physicsClientId=c)
        # PyBullet reports the pelvis inertial frame: T_link = T_inertial T_li^-1.
        q_link = _quat_mul_xyzw(np.array(orn, dtype=np.float64), self._q_li_conj)
        r_link = quat_wxyz_to_matrix(q_link[[3, 0, 1, 2]])
        off = r_link @ self._p_li
        p_link = np.array(pos, dtype=np.float64) - off
        w_arr = np.array(w, dtype=np.float64)
        wx, wy, wz = w
        ox, oy, oz = off
        v_link = np.array((v[0] - (wy * oz - wz * oy), v[1] - (wz * ox - wx * oz),
                           v[2] - (wx * oy - wy * ox)))
        return RobotSample(
            time_s=self.step_count * self.time_step_s, base_position=p_link,
            base_quat_wxyz=q_link[[3, 0, 1, 2]], base_linear_velocity=v_link,
            base_angular_velocity=w_arr, joint_names=self._joints, joint_positions=q,
            joint_velocities=qd, contacts=self._contact_flags(),
            applied_torques=self._applied)

    def foot_position(self, side: str) -> np.ndarray:
        """(3,) world position of the ``side`` foot frame (contact midpoint), for evaluation."""
        return self.biped.link_pose(self._foot_frames[side])[:3, 3].copy()

    def com_position(self) -> np.ndarray:
        """(3,) whole-body CoM from PyBullet, for evaluation."""
        return self.biped.com_position()

    def close(self) -> None:
        """Disconnect the physics client."""
        self.world.close()
