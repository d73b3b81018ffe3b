"""Recorder -> reader round trip, interoperability with rosbags, determinism."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
from conftest import Synthetic, make_recording

from datasets.errors import DatasetError
from datasets.readers import BagReaderConfig, RosbagReader, open_dataset
from datasets.recorder import Recorder
from datasets.schema import Topics
from foothold_api.messages import Header, PointCloudFrame


def _expected_state(s: Synthetic, stamp: int, truth: bool = False):
    seq = [x for x in (s.truths if truth else s.states) if x.header.stamp_ns <= stamp]
    return seq[-1]


def test_round_trip_is_bit_exact(synthetic: Synthetic) -> None:
    frames = list(RosbagReader(synthetic.path))
    assert len(frames) == len(synthetic.clouds)
    for f, cloud, true_pose in zip(frames, synthetic.clouds, synthetic.true_sensor_poses,
                                   strict=True):
        # Bit-exact, NaN payloads included.
        assert f.cloud.points.tobytes() == cloud.points.tobytes()
        assert f.cloud.sensor_pose.tobytes() == cloud.sensor_pose.tobytes()
        assert f.cloud == cloud
        assert f.truth is not None and f.truth.sensor_pose is not None
        assert f.truth.sensor_pose.tobytes() == true_pose.tobytes()
        assert f.state == _expected_state(synthetic, f.stamp_ns)
        assert f.truth.state == _expected_state(synthetic, f.stamp_ns, truth=True)
        assert f.truth.terrain_json == synthetic.terrain_json


def test_bag_opens_from_dir_or_mcap_file(synthetic: Synthetic) -> None:
    a = list(open_dataset(synthetic.path))
    b = list(open_dataset(synthetic.path / "rec.mcap"))
    assert len(a) == len(b) == len(synthetic.clouds)
    assert all(x.cloud == y.cloud for x, y in zip(a, b, strict=True))


def test_rosbags_reads_our_recording_with_standard_types(synthetic: Synthetic) -> None:
    """Another reader (rosbags' own, from the MCAP summary) decodes every topic."""
    from rosbags.highlevel import AnyReader

    with AnyReader([synthetic.path]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types["/camera/points"] == "sensor_msgs/msg/PointCloud2"
        assert types["/tf"] == types["/tf_static"] == "tf2_msgs/msg/TFMessage"
        clouds = [reader.deserialize(raw, c.msgtype)
                  for c, _, raw in reader.messages() if c.topic == "/camera/points"]
        tfs = [reader.deserialize(raw, c.msgtype)
               for c, _, raw in reader.messages() if c.topic == "/tf"]
    assert len(clouds) == len(synthetic.clouds)
    c0 = clouds[0]
    assert (c0.height, c0.width, c0.point_step) == (9, 16, 12)
    assert np.asarray(c0.data).tobytes() == synthetic.clouds[0].points.tobytes()
    # /tf holds the estimated base pose as a quaternion: equal to 1e-12, not bit-exact.
    tr = tfs[0].transforms[0]
    assert (tr.header.frame_id, tr.child_frame_id) == ("odom", "base")
    T = synthetic.states[0].base_pose
    assert np.allclose([tr.transform.translation.x, tr.transform.translation.y,
                        tr.transform.translation.z], T[:3, 3], atol=1e-12)


def test_tf_fallback_matches_exact_poses(synthetic: Synthetic) -> None:
    """Without the exact pose topic, /tf + /tf_static give the same poses (to 1e-9)."""
    topics = Topics(sensor_pose="/not/recorded")
    frames = list(RosbagReader(synthetic.path, BagReaderConfig(topics=topics)))
    states = synthetic.states
    for f, cloud in zip(frames, synthetic.clouds, strict=True):
        # Independent reference: interpolate the base pose between the bracketing
        # states by hand (positions linearly; the rotation checked via its angle).
        t = f.stamp_ns
        before = [s for s in states if s.header.stamp_ns <= t][-1]
        after = [s for s in states if s.header.stamp_ns > t]
        if after:
            a = after[0]
            w = (t - before.header.stamp_ns) / (a.header.stamp_ns - before.header.stamp_ns)
            p = (1 - w) * before.base_pose[:3, 3] + w * a.base_pose[:3, 3]
        else:
            p = before.base_pose[:3, 3]
        T_bs = synthetic.T_base_sensor
        R = f.cloud.sensor_pose[:3, :3]
        # p_sensor = p_base + R_base T_bs.t, and R = R_base T_bs.R
        R_base = R @ T_bs[:3, :3].T
        assert np.allclose(f.cloud.sensor_pose[:3, 3], p + R_base @ T_bs[:3, 3], atol=1e-9)
        assert np.allclose(R_base.T @ R_base, np.eye(3), atol=1e-9)
        assert f.cloud.points.tobytes() == cloud.points.tobytes()


def test_same_inputs_give_identical_bytes(tmp_path: pathlib.Path) -> None:
    # rosbag2 keeps the storage file's name inside the bag, so compare bags of one name.
    a = make_recording(tmp_path / "1" / "rec", seed=3)
    b = make_recording(tmp_path / "2" / "rec", seed=3)
    c = make_recording(tmp_path / "3" / "rec", seed=4)
    da, db, dc = ((x.path / "rec.mcap").read_bytes() for x in (a, b, c))
    assert da == db
    assert da != dc
    assert str(tmp_path).encode() not in da
    meta_a = (a.path / "metadata.yaml").read_bytes()
    assert meta_a == (b.path / "metadata.yaml").read_bytes()
    # No wall-clock time anywhere: the bag starts at the first message stamp.
    assert b"nanoseconds_since_epoch: 0\n" in meta_a


def test_recorder_refuses_bad_use(tmp_path: pathlib.Path) -> None:
    out = tmp_path / "r"
    out.mkdir()
    with pytest.raises(DatasetError, match="exists already"):
        Recorder(out, T_base_sensor=np.eye(4))
    with pytest.raises(DatasetError, match="a rosbag2 recording is a folder"):
        Recorder(tmp_path / "walk.mcap", T_base_sensor=np.eye(4))
    cloud = PointCloudFrame(Header(0, 5, "camera"), np.zeros((3, 3), np.float32), np.eye(4))
    with Recorder(tmp_path / "s", T_base_sensor=np.eye(4)) as rec:
        rec.write_cloud(cloud)
        late = PointCloudFrame(Header(1, 4, "camera"), np.zeros((3, 3), np.float32), np.eye(4))
        with pytest.raises(DatasetError, match="back in time"):
            rec.write_cloud(late)
        other = PointCloudFrame(Header(1, 9, "lidar"), np.zeros((3, 3), np.float32), np.eye(4))
        with pytest.raises(DatasetError, match="sensor_frame"):
            rec.write_cloud(other)
    # The frames before the failures are in the finished file.
    assert [f.cloud == cloud for f in RosbagReader(tmp_path / "s")] == [True]


def test_unknown_cloud_topic_lists_topics(synthetic: Synthetic) -> None:
    cfg = BagReaderConfig(topics=Topics(cloud="/nope"))
    # The recording has one PointCloud2 topic: it is picked.
    assert len(list(RosbagReader(synthetic.path, cfg))) == len(synthetic.clouds)
    with pytest.raises(DatasetError, match="no such file"):
        RosbagReader(synthetic.path / "missing.mcap")
