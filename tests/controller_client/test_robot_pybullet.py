"""PyBullet backend of the robot interface: names, contacts, torques, pushes, determinism."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")

from controller_client.robot import RobotError  # noqa: E402
from sim.pybullet_robot import PyBulletRobot  # noqa: E402
from sim.terrain import make_terrain  # noqa: E402
from sim.world import World  # noqa: E402


@pytest.fixture()
def robot() -> PyBulletRobot:
    r = PyBulletRobot(World(make_terrain("flat")))
    yield r
    r.close()


def test_standing_contacts_and_names(robot: PyBulletRobot) -> None:
    robot.reset_standing(clearance_m=0.0)
    robot.step(3)
    s = robot.read_state()
    assert s.joint_names == robot.joint_names
    assert set(s.contacts) == {"left_toe", "left_heel", "right_toe", "right_heel"}
    assert all(s.contacts.values())
    # the pelvis frame sits at the nominal height above the soles
    assert s.base_position[2] == pytest.approx(robot.model.nominal_base_height_m, abs=0.01)
    with pytest.raises(RobotError):
        robot.send_torques({"not_a_joint": 1.0})


def test_in_air_no_contacts_and_impulse_gives_momentum(robot: PyBulletRobot) -> None:
    """A 10 N s push on the airborne robot changes its total momentum by 10 N s
    (finite differences of the CoM from PyBullet, gravity removed analytically)."""
    robot.reset_standing(clearance_m=1.0)
    s0 = robot.read_state()
    assert not any(s0.contacts.values())
    dt = robot.time_step_s
    c0 = robot.com_position()
    robot.step(1)
    c1 = robot.com_position()
    robot.apply_base_impulse(np.array([0.0, 10.0, 0.0]))
    robot.step(1)
    c2 = robot.com_position()
    robot.step(1)
    c3 = robot.com_position()
    m = robot.model.total_mass_kg
    v_before = (c1 - c0) / dt
    v_after = (c3 - c2) / dt
    assert (v_after - v_before)[1] * m == pytest.approx(10.0, rel=0.02)
    with pytest.raises(RobotError):
        robot.apply_base_impulse(np.array([np.nan, 0, 0]))


def test_torque_sign_and_time(robot: PyBulletRobot) -> None:
    robot.reset_standing(clearance_m=1.0)
    robot.send_torques({"left_knee": 5.0})
    robot.step(10)
    s = robot.read_state()
    assert s.qd("left_knee") > 0.0
    assert s.time_s == pytest.approx(10 * robot.time_step_s)
    np.testing.assert_allclose(s.applied_torques[robot.joint_names.index("left_knee")], 5.0)


def test_same_inputs_same_trajectory() -> None:
    out = []
    for _ in range(2):
        r = PyBulletRobot(World(make_terrain("flat")))
        r.reset_standing()
        for k in range(200):
            r.send_torques({"left_hip_pitch": np.sin(k * 0.01) * 20.0, "right_knee": 10.0})
            r.step()
        out.append(r.read_state().joint_positions.copy())
        r.close()
    np.testing.assert_array_equal(out[0], out[1])
