"""Quaternions and the TF buffer against scipy's Rotation (an independent implementation)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from datasets.errors import DatasetError
from datasets.schema import cloud_from_msg, typestore
from datasets.transforms import (
    TfBuffer,
    TransformLookupError,
    invert,
    matrix_to_quat,
    pose_matrix,
    quat_to_matrix,
)


def test_quaternions_match_scipy() -> None:
    rng = np.random.default_rng(0)
    R = Rotation.random(200, random_state=rng)
    # Include the branches near 180 degrees about each axis.
    R = Rotation.concatenate([R, Rotation.from_rotvec(np.diag([np.pi - 1e-9] * 3))])
    for r in R:
        xyzw = r.as_quat()
        wxyz = np.array([xyzw[3], *xyzw[:3]])
        assert np.allclose(quat_to_matrix(wxyz), r.as_matrix(), atol=1e-12)
        q = matrix_to_quat(r.as_matrix())
        assert q[0] >= 0
        assert min(np.abs(q - wxyz).max(), np.abs(q + wxyz).max()) < 1e-9
    with pytest.raises(DatasetError, match="zero norm"):
        quat_to_matrix([0, 0, 0, 0])


def test_tf_buffer_interpolates_like_scipy_slerp() -> None:
    rng = np.random.default_rng(1)
    r0, r1 = Rotation.random(2, random_state=rng)
    buf = TfBuffer(tolerance_s=0.0)
    T0 = pose_matrix([0, 0, 0], np.roll(r0.as_quat(), 1))
    T1 = pose_matrix([2, -1, 4], np.roll(r1.as_quat(), 1))
    buf.add("odom", "base", 10**9, T0)
    buf.add("odom", "base", 3 * 10**9, T1)
    T_bc = pose_matrix([0.1, 0, 0.5], [np.cos(0.3), 0, np.sin(0.3), 0])
    buf.add_static("base", "cam", T_bc)
    slerp = Slerp([1.0, 3.0], Rotation.concatenate([r0, r1]))
    for t in (1.0, 1.5, 2.25, 3.0):
        got = buf.lookup("odom", "cam", int(t * 1e9))
        T_ob = np.eye(4)
        T_ob[:3, :3] = slerp([t]).as_matrix()[0]
        T_ob[:3, 3] = (t - 1) / 2 * np.array([2, -1, 4])
        assert np.allclose(got, T_ob @ T_bc, atol=1e-12)
        # The inverse direction and a lookup between siblings.
        assert np.allclose(buf.lookup("cam", "odom", int(t * 1e9)), invert(T_ob @ T_bc),
                           atol=1e-12)
    with pytest.raises(TransformLookupError, match="not available at 3.500 s"):
        buf.lookup("odom", "cam", int(3.5e9))
    with pytest.raises(TransformLookupError, match="no transform between 'odom' and 'lidar'"):
        buf.lookup("odom", "lidar", 10**9)


def test_tf_buffer_tolerance_and_siblings() -> None:
    buf = TfBuffer(tolerance_s=0.1)
    buf.add("odom", "base", 0, pose_matrix([1, 0, 0], [1, 0, 0, 0]))
    buf.add_static("base", "left", pose_matrix([0, 0.1, 0], [1, 0, 0, 0]))
    buf.add_static("base", "right", pose_matrix([0, -0.1, 0], [1, 0, 0, 0]))
    assert buf.lookup("odom", "left", 50_000_000)[0, 3] == pytest.approx(1.0)
    assert buf.lookup("left", "right", 0)[1, 3] == pytest.approx(-0.2)
    with pytest.raises(TransformLookupError):
        buf.lookup("odom", "left", 200_000_000)


def test_point_cloud2_big_endian_and_padding() -> None:
    store = typestore()
    PF = store.types["sensor_msgs/msg/PointField"]
    pts = np.array([[1.5, -2.0, 3.25], [np.inf, 0.0, 1.0]])
    dt = np.dtype({"names": ["x", "y", "z"], "formats": [">f8"] * 3, "offsets": [8, 16, 0],
                   "itemsize": 32})
    arr = np.zeros(2, dt)
    arr["x"], arr["y"], arr["z"] = pts.T
    row = np.zeros(80, np.uint8)  # row_step larger than width * point_step
    row[:64] = arr.view(np.uint8)
    msg = store.types["sensor_msgs/msg/PointCloud2"](
        header=store.types["std_msgs/msg/Header"](
            stamp=store.types["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id="s"),
        height=1, width=2,
        fields=[PF(name="z", offset=0, datatype=8, count=1),
                PF(name="x", offset=8, datatype=8, count=1),
                PF(name="y", offset=16, datatype=8, count=1)],
        is_bigendian=True, point_step=32, row_step=80, data=row, is_dense=False)
    got, shape = cloud_from_msg(msg, "test")
    assert shape is None
    assert got[0].tolist() == [1.5, -2.0, 3.25]
    assert np.isnan(got[1, 0]) and got[1, 2] == 1.0
    short = store.types["sensor_msgs/msg/PointCloud2"](
        header=msg.header, height=2, width=2, fields=msg.fields, is_bigendian=True,
        point_step=32, row_step=80, data=row, is_dense=False)
    with pytest.raises(DatasetError, match="does not hold 2x2 points"):
        cloud_from_msg(short, "test")
