"""Unfinished and damaged recordings.

The reference for "what is complete" is the chunk index rosbags reads from
the intact file's summary: a frame survives a cut at byte L exactly when
the chunk holding its cloud ends at or before L.
"""

from __future__ import annotations

import pathlib
import shutil

import numpy as np
import pytest
from conftest import Synthetic, make_recording

from datasets.errors import DatasetError
from datasets.mcap_scan import McapScanner
from datasets.readers import BagReaderConfig, RosbagReader
from datasets.schema import Topics


def _cloud_chunks(mcap: pathlib.Path) -> list[tuple[int, int]]:
    """(start, end) offsets of the chunks holding clouds, from rosbags' reading of the summary."""
    from rosbags.rosbag2.storage_mcap import McapReader

    r = McapReader(mcap)
    r.open()
    try:
        (cloud_id,) = [c.id for c in r.connections if c.topic == "/camera/points"]
        ends = []
        for ch in r.chunks:
            ends.extend([(ch.chunk_start_offset, ch.chunk_start_offset + ch.chunk_length)]
                        * ch.channel_count.get(cloud_id, 0))
    finally:
        r.close()
    return sorted(ends)


def _cloud_chunk_ends(mcap: pathlib.Path) -> list[int]:
    return [e for _, e in _cloud_chunks(mcap)]


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Synthetic:
    return make_recording(tmp_path_factory.mktemp("trunc") / "rec", seed=11, n_frames=8)


def _cut(src: pathlib.Path, dst_dir: pathlib.Path, length: int) -> pathlib.Path:
    """A killed recorder's bag: a prefix of the MCAP file and no metadata.yaml."""
    dst_dir.mkdir()
    data = (src / "rec.mcap").read_bytes()[:length]
    (dst_dir / "rec.mcap").write_bytes(data)
    return dst_dir


def test_truncated_recording_reads_up_to_last_complete_frame(
        recording: Synthetic, tmp_path: pathlib.Path) -> None:
    mcap = recording.path / "rec.mcap"
    size = mcap.stat().st_size
    ends = _cloud_chunk_ends(mcap)
    assert len(ends) == len(recording.clouds)
    rng = np.random.default_rng(5)
    cuts = sorted({9, 40, ends[0] - 1, ends[0], ends[0] + 1, ends[3] + 17, size - 1,
                   *rng.integers(100, size, 6).tolist()})
    for k, cut in enumerate(cuts):
        bag = _cut(recording.path, tmp_path / f"cut{k}", cut)
        expect = sum(e <= cut for e in ends)
        if expect == 0:
            # Nothing usable yet: a clear error that names the file and the offset,
            # or no frames at all once the schemas are there.
            try:
                frames = list(RosbagReader(bag))
            except DatasetError as exc:
                assert "rec.mcap" in str(exc)
                continue
            assert frames == []
            continue
        reader = RosbagReader(bag)
        frames = list(reader)
        assert len(frames) == expect, cut
        for f, cloud in zip(frames, recording.clouds, strict=False):
            assert f.cloud == cloud
        assert reader.source.truncation is not None
        assert reader.source.truncation.offset <= cut
        # Strict mode refuses, naming the file and where it broke.
        with pytest.raises(DatasetError, match=r"rec\.mcap.*truncated at byte \d+"):
            RosbagReader(bag, BagReaderConfig(strict=True))


def test_complete_file_is_not_reported_truncated(recording: Synthetic) -> None:
    reader = RosbagReader(recording.path, BagReaderConfig(strict=True))
    assert len(list(reader)) == len(recording.clouds)
    assert reader.source.truncation is None


def test_scanner_agrees_with_rosbags(recording: Synthetic) -> None:
    """Every message the forward scanner finds, rosbags finds from the index, same bytes."""
    from rosbags.rosbag2 import Reader

    sc = McapScanner(recording.path / "rec.mcap")
    mine = [(sc.channels[m.channel_id].topic, m.log_time_ns, m.data) for m in sc.messages()]
    assert sc.complete
    with Reader(recording.path) as r:
        theirs = [(c.topic, t, bytes(d)) for c, t, d in r.messages()]
    assert sorted(mine) == sorted(theirs)


def test_corrupt_chunk_is_an_error_naming_file_and_offset(
        recording: Synthetic, tmp_path: pathlib.Path) -> None:
    data = bytearray((recording.path / "rec.mcap").read_bytes())
    # Break the length of a record inside the third cloud chunk (its uncompressed
    # bytes): the chunk is complete but inconsistent.
    bag = tmp_path / "bad"
    bag.mkdir()
    start = _cloud_chunks(recording.path / "rec.mcap")[2][0]
    assert data[start] == 0x06
    # chunk header: op(1) len(8) start(8) end(8) usize(8) crc(4) compr(4+0) rlen(8)
    inner = start + 9 + 8 + 8 + 8 + 4 + 4 + 8
    data[inner + 1:inner + 9] = (2**40).to_bytes(8, "little")
    (bag / "rec.mcap").write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=rf"rec\.mcap: at byte {start} \(chunk\).*overruns"):
        list(RosbagReader(bag))


def test_message_that_does_not_decode_names_topic(
        recording: Synthetic, tmp_path: pathlib.Path) -> None:
    """Overwrite a cloud's CDR payload so that its field count is absurd."""
    from rosbags.rosbag2.storage_mcap import McapReader

    src = recording.path / "rec.mcap"
    data = bytearray(src.read_bytes())
    sc = McapScanner(src)
    cloud = next(m for m in sc.messages() if sc.channels[m.channel_id].topic == "/camera/points")
    pos = data.find(cloud.data[:64])
    assert pos > 0
    # After the CDR header and std_msgs/Header (stamp 8, frame_id "camera" 4+7 pad)
    # come height, width and the field-array length: make that length huge.
    off = pos + 4 + 8 + 4 + 7 + 1 + 4 + 4
    data[off:off + 4] = (2**31 - 1).to_bytes(4, "little")
    bag = tmp_path / "garbled"
    bag.mkdir()
    (bag / "rec.mcap").write_bytes(bytes(data))
    del McapReader
    with pytest.raises(DatasetError, match=r"rec\.mcap: /camera/points message 0 .*decode"):
        list(RosbagReader(bag))


def test_not_an_mcap_file(tmp_path: pathlib.Path) -> None:
    bag = tmp_path / "junk.mcap"
    bag.write_bytes(b"hello world, this is not a recording")
    with pytest.raises(DatasetError, match=r"junk\.mcap: at byte 0: not an MCAP file"):
        RosbagReader(bag)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetError, match="no .mcap or .db3"):
        RosbagReader(empty)
    shutil.rmtree(empty)


def test_random_damage_gives_frames_or_a_dataset_error(tmp_path: pathlib.Path) -> None:
    """Seeded fuzz: flipped bytes anywhere either still read or raise DatasetError only."""
    src = make_recording(tmp_path / "rec", seed=21, n_frames=3, rows=4, cols=5)
    data = (src.path / "rec.mcap").read_bytes()
    rng = np.random.default_rng(9)
    outcomes = {"read": 0, "error": 0}
    for k in range(24):
        buf = bytearray(data)
        for pos in rng.integers(0, len(buf), int(rng.integers(1, 4))):
            buf[pos] ^= int(rng.integers(1, 256))
        bag = tmp_path / f"f{k}"
        bag.mkdir()
        (bag / "rec.mcap").write_bytes(bytes(buf))
        try:
            frames = list(RosbagReader(bag))
        except DatasetError as exc:
            assert "rec.mcap" in str(exc) or str(bag) in str(exc)
            outcomes["error"] += 1
        else:
            assert len(frames) <= len(src.clouds)
            outcomes["read"] += 1
    assert outcomes["error"] > 0 and outcomes["read"] > 0


def test_killed_recorder_is_readable(tmp_path: pathlib.Path) -> None:
    """A real recorder process killed with SIGKILL while writing."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "footholds", "record", "--terrain", "flat", "--seconds", "600",
         "--width", "16", "--height", "9", "--out", str(out), "--quiet"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    mcap = out / "killed.mcap"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if mcap.exists() and mcap.stat().st_size > 200_000:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "recorder ended before it could be killed"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    assert not (out / "metadata.yaml").exists()
    reader = RosbagReader(out)
    frames = list(reader)
    assert len(frames) > 10
    assert reader.source.truncation is not None
    assert [f.index for f in frames] == list(range(len(frames)))
    assert all(f.state is not None and f.truth is not None for f in frames)
    assert all(f.cloud.image_shape == (9, 16) for f in frames)


def _ros1_bag(path: pathlib.Path, n: int, *, finish: bool) -> list[np.ndarray]:
    """A ROS 1 bag with one cloud per chunk; ``finish=False`` leaves it unindexed
    (rosbags' ``abort``: what a killed recorder leaves)."""
    from rosbags.rosbag1 import Writer
    from test_foreign_bags import _cloud, _ros1_store, _tf_stamped

    store = _ros1_store()
    rng = np.random.default_rng(4)
    clouds = []
    w = Writer(path)
    w.chunk_threshold = 1  # every message closes its chunk
    w.open()
    c_tf = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=store)
    c_pc = w.add_connection("/pts", "sensor_msgs/msg/PointCloud2", typestore=store)
    for k in range(n):
        t = k * 10**8
        T = np.eye(4)
        T[0, 3] = 0.1 * k
        msg = store.types["tf2_msgs/msg/TFMessage"](
            transforms=[_tf_stamped(store, t, "odom", "lidar", T)])
        w.write(c_tf, t, store.serialize_ros1(msg, "tf2_msgs/msg/TFMessage"))
        pts = rng.normal(size=(8, 3)).astype(np.float32)
        w.write(c_pc, t, store.serialize_ros1(_cloud(store, t, "lidar", pts, float64=False),
                                               "sensor_msgs/msg/PointCloud2"))
        clouds.append(pts)
    if finish:
        w.close()
    else:
        w.abort()
    return clouds


def test_unindexed_ros1_bag_is_read(tmp_path: pathlib.Path) -> None:
    from rosbags.highlevel import AnyReader

    bag = tmp_path / "killed.bag"
    clouds = _ros1_bag(bag, 6, finish=False)
    with pytest.raises(Exception, match="not indexed"):
        AnyReader([bag]).open()  # rosbags needs the index
    cfg = BagReaderConfig(topics=Topics(cloud="/pts"))
    reader = RosbagReader(bag, cfg)
    frames = list(reader)
    assert len(frames) == 6
    assert all(np.array_equal(f.cloud.points, c) for f, c in zip(frames, clouds, strict=True))
    assert [f.cloud.sensor_pose[0, 3] for f in frames] == pytest.approx([0.1 * k for k in range(6)])
    assert "no index" in reader.source.truncation.reason
    with pytest.raises(DatasetError, match=r"killed\.bag: unfinished recording"):
        RosbagReader(bag, BagReaderConfig(topics=Topics(cloud="/pts"), strict=True))


def test_truncated_ros1_bag_reads_complete_chunks(tmp_path: pathlib.Path) -> None:
    import struct

    from rosbags.rosbag1 import Reader

    bag = tmp_path / "full.bag"
    clouds = _ros1_bag(bag, 6, finish=True)
    data = bag.read_bytes()
    # Reference: rosbags' index says which chunk holds each cloud; a chunk record
    # ends after its two length-prefixed parts (header, data).
    with Reader(bag) as r:
        (pc_id,) = [c.id for c in r.connections if c.topic == "/pts"]
        starts = [ch.pos for ch in r.chunk_infos if ch.connection_counts.get(pc_id)]
    ends = []
    for pos in starts:
        (hlen,) = struct.unpack_from("<I", data, pos)
        (dlen,) = struct.unpack_from("<I", data, pos + 4 + hlen)
        ends.append(pos + 8 + hlen + dlen)
    cfg = BagReaderConfig(topics=Topics(cloud="/pts"))
    for k, cut in enumerate(sorted({ends[0], ends[0] + 3, ends[2] - 1, ends[4], len(data) - 5})):
        short = tmp_path / f"cut{k}.bag"
        short.write_bytes(data[:cut])
        frames = list(RosbagReader(short, cfg))
        assert len(frames) == sum(e <= cut for e in ends), cut
        for f, c in zip(frames, clouds, strict=False):
            assert np.array_equal(f.cloud.points, c)
    bad = bytearray(data)
    bad[:4] = b"#ROZ"
    (tmp_path / "bad.bag").write_bytes(bytes(bad))
    with pytest.raises(DatasetError, match=r"bad\.bag: at byte 0: not a ROS 1 bag"):
        RosbagReader(tmp_path / "bad.bag", cfg)
