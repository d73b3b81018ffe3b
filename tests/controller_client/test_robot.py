"""Robot interface: state sample validation, names, quaternion helpers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from controller_client.fake_robot import FakeRobot
from controller_client.robot import (
    RobotError,
    RobotSample,
    matrix_to_quat_wxyz,
    quat_wxyz_to_matrix,
    torque_vector,
)


def _sample(**kw: object) -> RobotSample:
    args: dict[str, object] = dict(
        time_s=0.0, base_position=np.zeros(3), base_quat_wxyz=np.array([1.2, 0, 0, 0]),
        base_linear_velocity=np.zeros(3), base_angular_velocity=np.zeros(3),
        joint_names=("a", "b"), joint_positions=np.array([0.1, 0.2]),
        joint_velocities=np.array([1.0, 2.0]))
    args.update(kw)
    return RobotSample(**args)  # type: ignore[arg-type]


def test_sample_by_name_and_normalised_quaternion() -> None:
    s = _sample()
    assert s.q("b") == 0.2 and s.qd("a") == 1.0
    np.testing.assert_array_equal(s.base_quat_wxyz, [1.0, 0, 0, 0])
    np.testing.assert_array_equal(s.base_pose, np.eye(4))
    with pytest.raises(RobotError, match="unknown joint"):
        s.q("c")
    assert not s.in_contact("left_toe")


@pytest.mark.parametrize("bad", [
    dict(joint_positions=np.array([0.1, np.nan])),
    dict(joint_positions=np.zeros(3)),
    dict(base_quat_wxyz=np.zeros(4)),
    dict(joint_names=("a", "a")),
    dict(time_s=float("inf")),
])
def test_sample_rejects_bad_input(bad: dict[str, object]) -> None:
    with pytest.raises(RobotError):
        _sample(**bad)


def test_quaternion_helpers_against_scipy() -> None:
    rng = np.random.default_rng(0)
    for r in Rotation.random(200, random_state=rng):
        x, y, z, w = r.as_quat()
        m = quat_wxyz_to_matrix(np.array([w, x, y, z]))
        np.testing.assert_allclose(m, r.as_matrix(), atol=1e-12)
        q = matrix_to_quat_wxyz(m)
        ref = np.array([w, x, y, z]) * np.sign(w)
        np.testing.assert_allclose(q, ref, atol=1e-10)


def test_torque_vector_by_name() -> None:
    np.testing.assert_array_equal(torque_vector(("a", "b", "c"), {"c": 2.0}), [0, 0, 2.0])
    with pytest.raises(RobotError):
        torque_vector(("a",), {"z": 1.0})
    with pytest.raises(RobotError):
        torque_vector(("a",), {"a": float("nan")})


def test_fake_robot_integrates_damped_joint() -> None:
    """Constant torque on a damped unit joint: qd -> tau / (I c) (steady state)."""
    r = FakeRobot(("j",), inertia_kgm2=0.5, damping_per_s=2.0, time_step_s=1e-3)
    r.send_torques({"j": 1.0})
    r.step(20000)
    assert r.read_state().qd("j") == pytest.approx(1.0 / (0.5 * 2.0), rel=1e-6)
    assert r.step_count == 20000 and r.read_state().time_s == pytest.approx(20.0)
