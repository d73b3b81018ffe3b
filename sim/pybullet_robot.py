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
import math
from collections.abc import Mapping

import numpy as np

from controller_client.robot import (
    RobotError,
    RobotSample,
    SimulatedRobot,
    matrix_to_quat_wxyz,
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
        self._p_li = tuple(float(v) for v in t_li[:3, 3])
        qx, qy, qz, qw = _quat_xyzw_of(t_li[:3, :3])
        self._q_li_conj = (-float(qx), -float(qy), -float(qz), float(qw))
        self._frame_links = {s: self.biped.link_index(self._foot_frames[s]) for s in SIDES}
        self._foot_link_list = [self._foot_links[s] for s in SIDES]
        self._frame_link_list = [self._frame_links[s] for s in SIDES]
        self._foot_side = {self._foot_links[s]: (f"{s}_toe", f"{s}_heel") for s in SIDES}
        self._joint_index = {nm: i for i, nm in enumerate(self._joints)}
        self._limits = np.array([self.model.torque_limits_nm[j] for j in self._joints])
        self._neg_limits = -self._limits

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
        pb, c, body = self._pb, self.world.client, self._body
        lim, neg_lim = self._limits, self._neg_limits
        for _ in range(n):
            # The torques were checked finite by send_torques: saturate and apply them in
            # one call (SimBiped.set_torques without re-validation), keep what was applied.
            # np.clip(tau, -lim, lim) is max then min; the ufuncs skip np.clip's wrappers
            np.maximum(self._tau, neg_lim, out=self._applied)
            np.minimum(self._applied, lim, out=self._applied)
            pb.setJointMotorControlArray(body, self._jidx, pb.TORQUE_CONTROL,
                                         forces=self._applied.tolist(), physicsClientId=c)
            if self._pending_force is not None:
                pos, _ = pb.getBasePositionAndOrientation(body, physicsClientId=c)
                pb.applyExternalForce(body, -1, self._pending_force.tolist(), list(pos),
                                      pb.WORLD_FRAME, physicsClientId=c)
                self._pending_force = None
            self.world.step(1)

    def _contact_flags(self) -> dict[str, bool]:
        """Toe and heel flags from one contact query over the whole body."""
        pb, c, body = self._pb, self.world.client, self._body
        pts = pb.getContactPoints(bodyA=body, physicsClientId=c)
        force = {link: [0.0, 0.0] for link in self._foot_side}
        axes: dict[int, tuple[float, ...]] | None = None
        for p in pts:
            link = p[3]
            f = force.get(link)
            if f is None or p[2] == body:
                continue
            if axes is None:
                # Both foot frames from one forward-kinematics pass (a second link costs
                # nothing extra): origin and x axis (first column of the rotation).
                axes = {}
                states = pb.getLinkStates(body, self._frame_link_list,
                                          computeForwardKinematics=True, physicsClientId=c)
                for foot, st in zip(self._foot_link_list, states, strict=True):
                    (ox, oy, oz), (x, y, z, w) = st[4], st[5]
                    axes[foot] = (ox, oy, oz, 1 - 2 * (y * y + z * z), 2 * (x * y + z * w),
                                  2 * (x * z - y * w))
            ax = axes[link]
            px, py, pz = p[5]
            if (px - ax[0]) * ax[3] + (py - ax[1]) * ax[4] + (pz - ax[2]) * ax[5] >= 0.0:
                f[0] += p[9]
            else:
                f[1] += p[9]
        thr = self._threshold
        out = {}
        for link, (toe_key, heel_key) in self._foot_side.items():
            toe, heel = force[link]
            out[toe_key] = toe > thr
            out[heel_key] = heel > thr
        return out

    def read_state(self) -> RobotSample:
        """The state after the last step (see :class:`~controller_client.robot.RobotSample`).

        Raises
        ------
        RobotError
            If the simulation produced a non-finite state.
        """
        pb, c, body = self._pb, self.world.client, self._body
        states = pb.getJointStates(body, self._jidx, physicsClientId=c)
        (px, py, pz), (ix, iy, iz, iw) = pb.getBasePositionAndOrientation(body,
                                                                         physicsClientId=c)
        (vx, vy, vz), (wx, wy, wz) = pb.getBaseVelocity(body, physicsClientId=c)
        # PyBullet reports the pelvis inertial frame: T_link = T_inertial T_li^-1, so the
        # link quaternion is q_inertial * conj(q_li) and its origin p - R_link p_li.
        bx, by, bz, bw = self._q_li_conj
        x = iw * bx + ix * bw + iy * bz - iz * by
        y = iw * by - ix * bz + iy * bw + iz * bx
        z = iw * bz + ix * by - iy * bx + iz * bw
        w = iw * bw - ix * bx - iy * by - iz * bz
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        if not 0.5 < norm < 2.0:
            raise RobotError(f"PyBulletRobot.read_state: base quaternion norm {norm}")
        w, x, y, z = w / norm, x / norm, y / norm, z / norm
        lx, ly, lz = self._p_li
        # the rotation matrix of (w, x, y, z), entries as quat_wxyz_to_matrix writes them
        r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
        r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
        r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
        ox = r00 * lx + r01 * ly + r02 * lz
        oy = r10 * lx + r11 * ly + r12 * lz
        oz = r20 * lx + r21 * ly + r22 * lz
        vals = [px - ox, py - oy, pz - oz, w, x, y, z,
                vx - (wy * oz - wz * oy), vy - (wz * ox - wx * oz), vz - (wx * oy - wy * ox),
                wx, wy, wz]
        vals += [st[0] for st in states]
        vals += [st[1] for st in states]
        vals += self._applied.tolist()
        if not math.isfinite(sum(vals)):
            raise RobotError("PyBulletRobot.read_state: the simulation state is not finite")
        rot = np.array([[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]])
        return RobotSample.trusted(self.step_count * self.world.config.time_step_s,
                                   np.array(vals), self._joints, self._contact_flags(),
                                   self._joint_index, True, rot)

    def foot_position(self, side: str) -> np.ndarray:
        """(3,) world position of the ``side`` foot frame (contact midpoint), for evaluation."""
        return self.biped.link_pose(self._foot_frames[side])[:3, 3].copy()

    def com_position(self) -> np.ndarray:
        """(3,) whole-body CoM from PyBullet, for evaluation."""
        return self.biped.com_position()

    def close(self) -> None:
        """Disconnect the physics client."""
        self.world.close()
