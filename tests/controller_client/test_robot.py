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


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_torque_vector_of_every_joint_in_order(bad: object) -> None:
    """All joints in order (the controller's tick) against a per-name reference; a bad
    value among them is still an error, and large finite values are not."""
    rng = np.random.default_rng(2)
    names = tuple(f"j{i}" for i in range(10))
    vals = rng.normal(size=10) * 50
    got = torque_vector(names, {n: (np.float64(v) if i % 2 else float(v))
                                for i, (n, v) in enumerate(zip(names, vals, strict=True))})
    want = np.zeros(10)
    for i, v in enumerate(vals):
        want[i] = v
    np.testing.assert_array_equal(got, want)
    big = dict.fromkeys(names, 1e308)
    np.testing.assert_array_equal(torque_vector(names, big), np.full(10, 1e308))
    by_name = dict(zip(names, vals, strict=True))
    np.testing.assert_array_equal(torque_vector(names[::-1], by_name), vals[::-1])
    with pytest.raises(RobotError):
        torque_vector(names, {n: (bad if i == 7 else 1.0) for i, n in enumerate(names)})
    with pytest.raises(RobotError):
        torque_vector(names, {**{n: 1.0 for n in names[:9]}, "zz": 1.0})


def test_fake_robot_integrates_damped_joint() -> None:
    """Constant torque on a damped unit joint: qd -> tau / (I c) (steady state)."""
    r = FakeRobot(("j",), inertia_kgm2=0.5, damping_per_s=2.0, time_step_s=1e-3)
    r.send_torques({"j": 1.0})
    r.step(20000)
    assert r.read_state().qd("j") == pytest.approx(1.0 / (0.5 * 2.0), rel=1e-6)
    assert r.step_count == 20000 and r.read_state().time_s == pytest.approx(20.0)


@pytest.mark.parametrize("bad", [
    dict(applied_torques=np.array([0.0, np.inf])),
    dict(applied_torques=np.zeros(3)),
    dict(joint_velocities=["x", 1.0]),
    dict(base_position=np.zeros((1, 3))),
    dict(base_angular_velocity=np.array([0.0, np.nan, 0.0])),
    dict(time_s=None),
    dict(time_s="soon"),
])
def test_sample_rejects_more_bad_input(bad: dict[str, object]) -> None:
    with pytest.raises(RobotError):
        _sample(**bad)


def test_sample_copies_its_input_into_read_only_arrays() -> None:
    q = np.array([0.1, 0.2])
    tau = np.array([3.0, -4.0])
    s = _sample(joint_positions=q, applied_torques=tau)
    q[0] = 9.0
    tau[1] = 9.0
    assert s.q("a") == 0.1 and s.applied_torques.tolist() == [3.0, -4.0]
    for arr in (s.base_position, s.base_quat_wxyz, s.base_linear_velocity,
                s.base_angular_velocity, s.joint_positions, s.joint_velocities,
                s.applied_torques, s.base_rotation):
        assert arr.dtype == np.float64
        with pytest.raises(ValueError):
            arr[0] = 1.0


def _random_fields(rng: np.random.Generator, n: int) -> dict[str, object]:
    return dict(
        time_s=float(rng.uniform(0, 10)), base_position=rng.normal(size=3),
        base_quat_wxyz=rng.normal(size=4), base_linear_velocity=rng.normal(size=3),
        base_angular_velocity=rng.normal(size=3),
        joint_names=tuple(f"j{i}" for i in range(n)), joint_positions=rng.normal(size=n),
        joint_velocities=rng.normal(size=n), contacts={"left_toe": True, "right_heel": False},
        applied_torques=rng.normal(size=n))


def test_trusted_sample_equals_validated_sample() -> None:
    """The backends' fast constructor gives the same sample as the validating one."""
    rng = np.random.default_rng(3)
    for n, with_tau in ((10, True), (3, False), (0, True)):
        f = _random_fields(rng, n)
        f["base_quat_wxyz"] = np.asarray(f["base_quat_wxyz"]) / np.linalg.norm(
            np.asarray(f["base_quat_wxyz"]))
        if not with_tau:
            f["applied_torques"] = None
        ref = RobotSample(**f)  # type: ignore[arg-type]
        parts = [f["base_position"], f["base_quat_wxyz"], f["base_linear_velocity"],
                 f["base_angular_velocity"], f["joint_positions"], f["joint_velocities"]]
        if with_tau:
            parts.append(f["applied_torques"])
        names = f["joint_names"]
        fast = RobotSample.trusted(f["time_s"], np.concatenate(parts), names,  # type: ignore
                                   dict(f["contacts"]),  # type: ignore[call-overload]
                                   {nm: i for i, nm in enumerate(names)},  # type: ignore
                                   with_tau)
        for name in ("base_position", "base_linear_velocity", "base_angular_velocity",
                     "joint_positions", "joint_velocities"):
            np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name))
        # the validating constructor normalises the (already unit) quaternion once more
        for name in ("base_quat_wxyz", "base_rotation", "base_pose"):
            np.testing.assert_allclose(getattr(fast, name), getattr(ref, name), atol=1e-15)
        assert fast.time_s == ref.time_s and fast.joint_names == ref.joint_names
        assert fast.contacts == ref.contacts
        if with_tau:
            np.testing.assert_array_equal(fast.applied_torques, ref.applied_torques)
        else:
            assert fast.applied_torques is None and ref.applied_torques is None
        if n:
            assert fast.q(names[-1]) == ref.q(names[-1])  # type: ignore[index]
        with pytest.raises(RobotError, match="unknown joint"):
            fast.qd("nope")
        with pytest.raises(RobotError, match="does not match"):
            RobotSample.trusted(0.0, np.zeros(13 + 2 * n + 1), names,  # type: ignore[arg-type]
                                {}, {}, False)
        # a rotation handed over by the backend is kept (read-only) instead of recomputed
        rot = quat_wxyz_to_matrix(fast.base_quat_wxyz)
        given = RobotSample.trusted(f["time_s"], np.concatenate(parts), names,  # type: ignore
                                    {}, {}, with_tau, rot)  # type: ignore[arg-type]
        assert given.base_rotation is rot and not rot.flags.writeable
        np.testing.assert_array_equal(given.base_rotation, fast.base_rotation)
        with pytest.raises(RobotError, match="rotation"):
            RobotSample.trusted(f["time_s"], np.concatenate(parts), names,  # type: ignore
                                {}, {}, with_tau, np.eye(4))  # type: ignore[arg-type]


def test_base_rotation_matches_scipy_and_is_computed_once() -> None:
    rng = np.random.default_rng(5)
    f = _random_fields(rng, 2)
    s = RobotSample(**f)  # type: ignore[arg-type]
    w, x, y, z = np.asarray(f["base_quat_wxyz"]) / np.linalg.norm(np.asarray(
        f["base_quat_wxyz"]))
    np.testing.assert_allclose(s.base_rotation, Rotation.from_quat([x, y, z, w]).as_matrix(),
                               atol=1e-12)
    assert s.base_rotation is s.base_rotation
    np.testing.assert_array_equal(s.base_pose[:3, 3], s.base_position)


def test_replace_revalidates() -> None:
    import dataclasses

    s = _sample()
    t = dataclasses.replace(s, time_s=2.0)
    assert t.time_s == 2.0 and t.q("b") == 0.2
    with pytest.raises(RobotError):
        dataclasses.replace(s, joint_positions=np.array([np.nan, 0.0]))
