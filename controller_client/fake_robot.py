"""A fake robot behind a UDP bridge, for testing :class:`~controller_client.udp_backend.UdpRobot`.

:class:`FakeRobot` is a fixed-base robot whose joints are independent
damped unit inertias: ``qdd_i = tau_i / inertia - damping * qd_i``, integrated
with semi-implicit Euler. Running this module starts a robot-side process::

    python -m controller_client.fake_robot --joints hip,knee --port 0 --duration-s 5

It prints ``PORT <n>`` on its first line, then serves at ``--rate-hz`` until
``--duration-s`` has passed (a bounded run; the process owns its wall clock).
On exit it prints one line of statistics (``STATS applied=.. rejected=..
stale=.. trips=..``).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Mapping, Sequence

import numpy as np

from controller_client.robot import RobotSample, SimulatedRobot, torque_vector
from controller_client.udp_backend import BridgeConfig, BridgeCore, UdpBridge

__all__ = ["FakeRobot", "main"]


class FakeRobot(SimulatedRobot):
    """Independent damped joints on a fixed base.

    Parameters
    ----------
    joint_names : sequence of str
    contact_names : sequence of str
        Reported contact points; a contact is "on" while its index is even
        (a fixed, known pattern the tests check across the wire).
    time_step_s : float
    inertia_kgm2, damping_per_s : float
    torque_limit_nm : float
    """

    def __init__(self, joint_names: Sequence[str], contact_names: Sequence[str] = (),
                 time_step_s: float = 0.001, inertia_kgm2: float = 0.1,
                 damping_per_s: float = 1.0, torque_limit_nm: float = 50.0) -> None:
        self._joints = tuple(joint_names)
        self._contacts = tuple(contact_names)
        self._dt = time_step_s
        self._inertia = inertia_kgm2
        self._damping = damping_per_s
        self._limit = torque_limit_nm
        self.q = np.zeros(len(self._joints))
        self.qd = np.zeros(len(self._joints))
        self.tau = np.zeros(len(self._joints))
        self._steps = 0

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._joints

    @property
    def contact_names(self) -> tuple[str, ...]:
        return self._contacts

    @property
    def time_step_s(self) -> float:
        return self._dt

    @property
    def step_count(self) -> int:
        return self._steps

    def torque_limits(self) -> Mapping[str, float]:
        return {n: self._limit for n in self._joints}

    def send_torques(self, torques: Mapping[str, float]) -> None:
        self.tau = torque_vector(self._joints, torques)

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            qdd = self.tau / self._inertia - self._damping * self.qd
            self.qd = self.qd + self._dt * qdd
            self.q = self.q + self._dt * self.qd
            self._steps += 1

    def read_state(self) -> RobotSample:
        return RobotSample(
            time_s=self._steps * self._dt, base_position=np.zeros(3),
            base_quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0]), base_linear_velocity=np.zeros(3),
            base_angular_velocity=np.zeros(3), joint_names=self._joints,
            joint_positions=self.q, joint_velocities=self.qd,
            contacts={c: i % 2 == 0 for i, c in enumerate(self._contacts)},
            applied_torques=self.tau)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the fake robot behind a UDP bridge on loopback (see the module docstring)."""
    p = argparse.ArgumentParser(prog="fake_robot", description=__doc__.splitlines()[0])
    p.add_argument("--joints", required=True, help="comma-separated joint names")
    p.add_argument("--contacts", default="", help="comma-separated contact names")
    p.add_argument("--port", type=int, default=0, help="UDP port on 127.0.0.1 (0: any free)")
    p.add_argument("--rate-hz", type=float, default=1000.0)
    p.add_argument("--duration-s", type=float, default=5.0, help="bounded run time")
    p.add_argument("--watchdog-s", type=float, default=0.025)
    a = p.parse_args(argv)
    joints = [j for j in a.joints.split(",") if j]
    contacts = [c for c in a.contacts.split(",") if c]
    dt = 1.0 / a.rate_hz
    robot = FakeRobot(joints, contacts, time_step_s=dt)
    bridge = UdpBridge(BridgeCore(robot, BridgeConfig(watchdog_timeout_s=a.watchdog_s)),
                       port=a.port)
    print(f"PORT {bridge.address[1]}", flush=True)
    t0 = time.monotonic()
    next_t = t0
    applied = 0
    try:
        while True:
            now = time.monotonic() - t0
            if now > a.duration_s:
                break
            applied += bridge.poll(now)
            bridge.core.tick(now)
            robot.step()
            bridge.publish(robot.read_state(), int(now * 1e9))
            next_t += dt
            sleep = next_t - time.monotonic()
            if sleep > 0:
                time.sleep(sleep)
            elif sleep < -0.1:  # fell far behind: do not try to catch up in a burst
                next_t = time.monotonic()
    finally:
        core = bridge.core
        print(f"STATS applied={applied} rejected={core.rejected} stale={core.dropped_stale} "
              f"trips={core.trips} q={','.join(f'{v:.6g}' for v in robot.q)}", flush=True)
        bridge.close()
    return 0 if all(math.isfinite(v) for v in robot.q) else 1


if __name__ == "__main__":
    sys.exit(main())
