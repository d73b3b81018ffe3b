"""Other people's recordings: rosbag1 and rosbag2 written by rosbags' own writers.

They use non-default topic names, optical camera frames, extra point fields,
float64 points, /tf trees with intermediate frames and zstd-compressed MCAP.
The expected points in odom are computed here by composing the written
transforms with scipy, independently of the reader's TF buffer.
"""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datasets.errors import DatasetError
from datasets.readers import BagReaderConfig, RosbagReader, open_dataset
from datasets.schema import Topics

OPTICAL = "camera_depth_optical_frame"


def _T(xyz, rotvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = xyz
    return T


def _tf_stamped(store, stamp_ns: int, parent: str, child: str, T: np.ndarray):
    ty = store.types
    q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x, y, z, w
    Time = ty["builtin_interfaces/msg/Time"]
    hdr = {"stamp": Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), "frame_id": parent}
    fields = [f[0] for f in store.fielddefs["std_msgs/msg/Header"][1]]
    if "seq" in fields:
        hdr["seq"] = 0
    return ty["geometry_msgs/msg/TransformStamped"](
        header=ty["std_msgs/msg/Header"](**hdr),
        child_frame_id=child,
        transform=ty["geometry_msgs/msg/Transform"](
            translation=ty["geometry_msgs/msg/Vector3"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
            rotation=ty["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        ),
    )


def _cloud(store, stamp_ns: int, frame: str, pts: np.ndarray, *, float64: bool,
           rows: int = 1):
    """PointCloud2 with x, y, z and an rgb field in between, padded points."""
    ty = store.types
    PF = ty["sensor_msgs/msg/PointField"]
    n = pts.shape[0]
    if float64:
        dt = np.dtype({"names": ["x", "y", "z", "rgb"], "formats": ["<f8", "<f8", "<f8", "<u4"],
                       "offsets": [0, 8, 16, 24], "itemsize": 32})
        fields = [PF(name="x", offset=0, datatype=8, count=1),
                  PF(name="y", offset=8, datatype=8, count=1),
                  PF(name="z", offset=16, datatype=8, count=1),
                  PF(name="rgb", offset=24, datatype=6, count=1)]
    else:
        dt = np.dtype({"names": ["rgb", "x", "y", "z"], "formats": ["<u4", "<f4", "<f4", "<f4"],
                       "offsets": [0, 4, 8, 12], "itemsize": 20})
        fields = [PF(name="rgb", offset=0, datatype=6, count=1),
                  PF(name="x", offset=4, datatype=7, count=1),
                  PF(name="y", offset=8, datatype=7, count=1),
                  PF(name="z", offset=12, datatype=7, count=1)]
    arr = np.zeros(n, dt)
    arr["x"], arr["y"], arr["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    arr["rgb"] = 0xFF00FF
    Time = ty["builtin_interfaces/msg/Time"]
    hdr = {"stamp": Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), "frame_id": frame}
    if "seq" in [f[0] for f in store.fielddefs["std_msgs/msg/Header"][1]]:
        hdr["seq"] = 0
    return ty["sensor_msgs/msg/PointCloud2"](
        header=ty["std_msgs/msg/Header"](**hdr), height=rows, width=n // rows, fields=fields,
        is_bigendian=False, point_step=dt.itemsize, row_step=dt.itemsize * (n // rows),
        data=arr.view(np.uint8).reshape(-1), is_dense=False,
    )


class _Scene:
    """Base moving along x with a yaw; camera_link on the base; optical frame below it."""

    T_base_link = _T([0.1, 0.0, 0.4], [0.0, 0.5, 0.0])
    T_link_opt = _T([0.0, 0.02, 0.0], [-np.pi / 2, 0, -np.pi / 2])  # REP 103 optical frame

    def __init__(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.tf_stamps = [1_700_000_000 * 10**9 + k * 50_000_000 for k in range(8)]
        self.base = [_T([0.1 * k, 0.02 * k, 0.9], [0, 0, 0.05 * k]) for k in range(8)]
        # Clouds at TF stamps 1..6 (no interpolation, so scipy composition is exact).
        self.cloud_idx = [1, 2, 4, 6]
        self.points = [rng.uniform(-1, 1, (24, 3)) + [0, 0, 2.0] for _ in self.cloud_idx]
        for p in self.points:
            p[3] = [np.inf, 0.0, 1.0]

    def expected_odom(self, i: int) -> np.ndarray:
        T = self.base[self.cloud_idx[i]] @ self.T_base_link @ self.T_link_opt
        return self.points[i] @ T[:3, :3].T + T[:3, 3]


def _ros1_store():
    """ROS 1 Noetic types plus tf2_msgs/TFMessage (absent from rosbags' Noetic store)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                      "tf2_msgs/msg/TFMessage"))
    return store


def _write_ros1(path: pathlib.Path, scene: _Scene) -> None:
    from rosbags.rosbag1 import Writer

    store = _ros1_store()
    with Writer(path) as w:
        c_tf = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=store)
        c_st = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=store,
                                latching=1)
        c_pc = w.add_connection("/camera/depth/color/points", "sensor_msgs/msg/PointCloud2",
                                typestore=store)
        t0 = scene.tf_stamps[0]
        static = store.types["tf2_msgs/msg/TFMessage"](transforms=[
            _tf_stamped(store, t0, "base_link", "camera_link", scene.T_base_link),
            _tf_stamped(store, t0, "camera_link", OPTICAL, scene.T_link_opt)])
        w.write(c_st, t0, store.serialize_ros1(static, "tf2_msgs/msg/TFMessage"))
        for k, (t, T) in enumerate(zip(scene.tf_stamps, scene.base, strict=True)):
            msg = store.types["tf2_msgs/msg/TFMessage"](
                transforms=[_tf_stamped(store, t, "odom", "base_link", T)])
            w.write(c_tf, t, store.serialize_ros1(msg, "tf2_msgs/msg/TFMessage"))
            if k in scene.cloud_idx:
                i = scene.cloud_idx.index(k)
                pc = _cloud(store, t, OPTICAL, scene.points[i], float64=False)
                w.write(c_pc, t, store.serialize_ros1(pc, "sensor_msgs/msg/PointCloud2"))


def _write_ros2(path: pathlib.Path, scene: _Scene, storage: str) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    w = Writer(path, version=8, storage_plugin=plugin)
    if storage == "mcap":
        w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with w:
        c_pc = w.add_connection("/robot/front/points", "sensor_msgs/msg/PointCloud2",
                                typestore=store)
        c_tf = w.add_connection("/robot/tf", "tf2_msgs/msg/TFMessage", typestore=store)
        c_st = w.add_connection("/robot/tf_static", "tf2_msgs/msg/TFMessage", typestore=store)
        # Clouds are written *before* their transforms: the reader must not care.
        for k, (t, T) in enumerate(zip(scene.tf_stamps, scene.base, strict=True)):
            if k in scene.cloud_idx:
                i = scene.cloud_idx.index(k)
                pc = _cloud(store, t, OPTICAL, scene.points[i], float64=True, rows=4)
                w.write(c_pc, t, store.serialize_cdr(pc, "sensor_msgs/msg/PointCloud2"))
            msg = store.types["tf2_msgs/msg/TFMessage"](
                transforms=[_tf_stamped(store, t, "map", "base_link", T)])
            w.write(c_tf, t, store.serialize_cdr(msg, "tf2_msgs/msg/TFMessage"))
            if k == 7:
                static = store.types["tf2_msgs/msg/TFMessage"](transforms=[
                    _tf_stamped(store, t, "base_link", "camera_link", scene.T_base_link),
                    _tf_stamped(store, t, "camera_link", OPTICAL, scene.T_link_opt)])
                w.write(c_st, t, store.serialize_cdr(static, "tf2_msgs/msg/TFMessage"))


def check_frames(frames, scene: _Scene, organised: bool) -> None:
    assert len(frames) == len(scene.cloud_idx)
    for i, f in enumerate(frames):
        assert f.stamp_ns == scene.tf_stamps[scene.cloud_idx[i]]
        assert f.state is None
        assert f.cloud.header.frame_id == OPTICAL
        assert f.cloud.image_shape == ((4, 6) if organised else None)
        got = f.points_in_odom()
        want = scene.expected_odom(i)
        ok = np.isfinite(want).all(axis=1)
        assert np.isnan(got[~ok]).all()  # the inf point became NaN
        assert np.allclose(got[ok], want[ok], atol=2e-6)
        # Re-expressed in the body convention: x forward is the optical z, exactly.
        src = scene.points[i].astype(np.float32)
        assert np.array_equal(f.cloud.points[ok, 0], src[ok, 2])
        assert np.array_equal(f.cloud.points[ok, 1], -src[ok, 0])


def test_rosbag1_with_realsense_names(tmp_path: pathlib.Path) -> None:
    scene = _Scene(1)
    bag = tmp_path / "realsense.bag"
    _write_ros1(bag, scene)
    frames = list(open_dataset(bag, topics={"cloud": "/camera/depth/color/points"}))
    check_frames(frames, scene, organised=False)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_rosbag2_with_custom_topics_and_frames(tmp_path: pathlib.Path, storage: str) -> None:
    scene = _Scene(2)
    bag = tmp_path / "robot_bag"
    _write_ros2(bag, scene, storage)
    topics = Topics(cloud="/robot/front/points", tf="/robot/tf", tf_static="/robot/tf_static",
                    odom_frame="map", base_frame="base_link")
    frames = list(RosbagReader(bag, BagReaderConfig(topics=topics)))
    check_frames(frames, scene, organised=True)
    # The storage file alone opens too (.db3 / .mcap).
    (single,) = [p for p in bag.iterdir() if p.suffix in (".db3", ".mcap")]
    check_frames(list(RosbagReader(single, BagReaderConfig(topics=topics))), scene, organised=True)


def test_tf_interpolation_and_missing_poses(tmp_path: pathlib.Path) -> None:
    # Clouds midway between TF samples, and one long after the last sample.
    bag = tmp_path / "mid.bag"
    from rosbags.rosbag1 import Writer

    store = _ros1_store()
    base = [_T([0.2 * k, 0.0, 0.9], [0, 0, 0]) for k in range(3)]
    with Writer(bag) as w:
        c_tf = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=store)
        c_pc = w.add_connection("/pts", "sensor_msgs/msg/PointCloud2", typestore=store)
        for k in range(3):
            t = k * 10**8
            msg = store.types["tf2_msgs/msg/TFMessage"](
                transforms=[_tf_stamped(store, t, "odom", "lidar", base[k])])
            w.write(c_tf, t, store.serialize_ros1(msg, "tf2_msgs/msg/TFMessage"))
        for t in (5 * 10**7, 15 * 10**7, 9 * 10**8):
            pc = _cloud(store, t, "lidar", np.zeros((6, 3)), float64=False)
            w.write(c_pc, t, store.serialize_ros1(pc, "sensor_msgs/msg/PointCloud2"))
    reader = RosbagReader(bag, BagReaderConfig(topics=Topics(cloud="/pts")))
    frames = list(reader)
    # The third cloud is 0.7 s past the last transform (tolerance 0.1 s): skipped.
    assert reader.skipped == 1
    assert [f.cloud.sensor_pose[0, 3] for f in frames] == pytest.approx([0.1, 0.3], abs=1e-12)
    with pytest.raises(DatasetError, match="no sensor pose"):
        list(RosbagReader(bag, BagReaderConfig(topics=Topics(cloud="/pts"),
                                               missing_pose="error")))
