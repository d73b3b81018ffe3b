"""PyBullet backend of the robot interface: names, contacts, torques, pushes, determinism."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")

from controller_client.robot import RobotError, quat_wxyz_to_matrix  # noqa: E402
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


def test_read_state_matches_the_state_it_was_reset_to(robot: PyBulletRobot) -> None:
    """Random pelvis pose, twist and joints (reset in the air, no step): ``read_state``
    returns exactly them, and agrees with ``SimBiped``'s matrix-inverse path."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(11)
    n = len(robot.joint_names)
    for _ in range(5):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.5, size=3)).as_matrix()
        T[:3, 3] = [rng.uniform(-1, 1), rng.uniform(-1, 1), 2.0]
        twist = rng.normal(size=6)
        q, qd = rng.uniform(-0.5, 0.5, n), rng.normal(size=n)
        robot.biped.reset(T, q, twist, qd)
        s = robot.read_state()
        np.testing.assert_allclose(s.base_position, T[:3, 3], atol=1e-9)
        np.testing.assert_allclose(s.base_rotation, T[:3, :3], atol=1e-9)
        assert np.linalg.norm(s.base_quat_wxyz) == pytest.approx(1.0, abs=1e-15)
        np.testing.assert_allclose(s.base_linear_velocity, twist[:3], atol=1e-9)
        np.testing.assert_allclose(s.base_angular_velocity, twist[3:], atol=1e-9)
        np.testing.assert_allclose(s.joint_positions, q, atol=1e-12)
        np.testing.assert_allclose(s.joint_velocities, qd, atol=1e-12)
        np.testing.assert_allclose(s.base_pose, robot.biped.base_pose(), atol=1e-12)
        np.testing.assert_allclose(np.concatenate([s.base_linear_velocity,
                                                   s.base_angular_velocity]),
                                   robot.biped.base_twist(), atol=1e-12)
        assert s.q(robot.joint_names[3]) == pytest.approx(q[3], abs=1e-12)
        # the rotation the backend hands over is the quaternion's, to the bit, and read-only
        np.testing.assert_array_equal(s.base_rotation, quat_wxyz_to_matrix(s.base_quat_wxyz))
        assert not s.base_rotation.flags.writeable


def _reference_flags(robot: PyBulletRobot) -> dict[str, bool]:
    """The contact rule of the module docstring, one foot link at a time."""
    pb, c, body = robot._pb, robot.world.client, robot.biped.body_id
    out = {}
    for side in ("left", "right"):
        link = robot.biped.link_index(f"{side}_foot_link")
        frame = robot.biped.link_pose(f"{side}_foot")
        toe = heel = 0.0
        for p in pb.getContactPoints(bodyA=body, linkIndexA=link, physicsClientId=c):
            if p[2] == body:
                continue
            if (np.asarray(p[5]) - frame[:3, 3]) @ frame[:3, 0] >= 0.0:
                toe += p[9]
            else:
                heel += p[9]
        out[f"{side}_toe"] = toe > 5.0
        out[f"{side}_heel"] = heel > 5.0
    return out


def test_contact_flags_match_a_per_foot_query(robot: PyBulletRobot) -> None:
    """Pitched landings (toe first, heel first) and a flat stance: the flags from the
    backend's single contact query equal a foot-by-foot reference at every step."""
    seen = set()
    for pitch, torque in ((0.15, 8.0), (-0.15, -8.0), (0.0, 0.0)):
        robot.reset_standing(clearance_m=0.01)
        T = robot.biped.base_pose()
        c, s = np.cos(pitch), np.sin(pitch)
        T[:3, :3] = T[:3, :3] @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        robot.biped.reset(T, robot.model.nominal_vector())
        for k in range(150):
            robot.send_torques({"left_ankle_pitch": torque * np.sin(0.05 * k),
                                "right_ankle_pitch": -torque * np.sin(0.05 * k)})
            robot.step()
            flags = robot.read_state().contacts
            assert flags == _reference_flags(robot)
            seen.add((flags["left_toe"], flags["left_heel"]))
    # the runs exercise toe-only, heel-only and both (the test can tell toe from heel)
    assert {(True, False), (False, True), (True, True)} <= seen


def test_torques_saturate_at_the_limits(robot: PyBulletRobot) -> None:
    robot.reset_standing(clearance_m=1.0)
    lim = robot.torque_limits()
    robot.send_torques({"left_knee": 1e4, "right_hip_pitch": -1e4, "left_hip_roll": 1.5})
    robot.step(2)
    s = robot.read_state()
    i = {n: k for k, n in enumerate(robot.joint_names)}
    assert s.applied_torques[i["left_knee"]] == lim["left_knee"]
    assert s.applied_torques[i["right_hip_pitch"]] == -lim["right_hip_pitch"]
    assert s.applied_torques[i["left_hip_roll"]] == 1.5
    assert s.applied_torques[i["right_knee"]] == 0.0
    with pytest.raises(RobotError):
        robot.send_torques({"left_knee": float("nan")})


def test_non_finite_simulation_state_is_an_error(robot: PyBulletRobot) -> None:
    robot.reset_standing()
    robot._pb.resetJointState(robot.biped.body_id, robot.biped.joint_index("left_knee"),
                              float("nan"), 0.0, physicsClientId=robot.world.client)
    with pytest.raises(RobotError, match="not finite"):
        robot.read_state()


@pytest.mark.slow
def test_benchmark_trials_in_worker_processes_match_serial() -> None:
    """What ``footholds bench walk --jobs N`` relies on: a walk run in a spawned worker
    process gives the same trajectory as in this process (only timings differ)."""
    from footholds_benchmarks.bench_walk import run_trials

    tasks = [("flat_0.75", 0), ("stepping_stones_0.5", 1)]
    serial = run_trials(tasks, 0.6, jobs=1)
    parallel = run_trials(tasks, 0.6, jobs=2)
    timing = {"loadavg_1min_start", "real_time_factor", "real_time_factor_cpu",
              "trial_wall_s", "trial_cpu_s", "osc_tick_ms", "mpfc_solve_ms"}
    for a, b in zip(serial, parallel, strict=True):
        assert "error" not in a.record
        assert {k: v for k, v in a.record.items() if k not in timing} == \
            {k: v for k, v in b.record.items() if k not in timing}
        assert a.record["sim_time_s"] == pytest.approx(0.6, abs=2e-3)
    assert [r.record["seed"] for r in parallel] == [0, 1]
