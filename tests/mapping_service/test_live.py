"""Live mode: PipelineSource queueing and recovery, and the service fed over loopback.

The process tests (service, sensor process, subscriber) are in
``test_live_processes.py``.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from datasets.cli_stream import restamp, stream_frames
from datasets.readers import RosbagReader
from datasets.sim_recording import RecordingConfig, record_simulation
from foothold_api import codec
from foothold_api.errors import ConfigError
from foothold_api.messages import (
    ConvexFoothold,
    FootholdSet,
    Header,
    PointCloudFrame,
    RobotState,
)
from foothold_api.transport import ChannelEndpoints
from mapping_service.pipeline import MappingPipeline, PipelineInputError
from mapping_service.pipeline_source import (
    PipelineSource,
    PipelineSourceConfig,
    replay_into_service,
    restamped,
    warm_up_frame,
)
from mapping_service.record_out import (
    SETS_TOPIC,
    McapSetWriter,
    RecordOutError,
    SetWriter,
    open_set_writer,
    read_sets,
)
from mapping_service.service import MappingService, ServiceConfig


@pytest.fixture(scope="module")
def frames(tmp_path_factory: pytest.TempPathFactory) -> list[tuple[PointCloudFrame, RobotState]]:
    """A 1.2 s walk on flat ground (noise and drift on): 40 frames."""
    out = tmp_path_factory.mktemp("live") / "flat-short"
    record_simulation(out, RecordingConfig(terrain="flat", seconds=1.2, seed=1))
    got = []
    for fr in RosbagReader(out):
        assert fr.state is not None
        got.append((fr.cloud, fr.state))
    return got


def _shift(cloud: PointCloudFrame, state: RobotState, dx: float
           ) -> tuple[PointCloudFrame, RobotState]:
    """The same frame with the estimate moved dx along x (a pose jump)."""
    T = np.eye(4)
    T[0, 3] = dx
    c = dataclasses.replace(cloud, sensor_pose=T @ cloud.sensor_pose)
    s = dataclasses.replace(state, base_pose=T @ state.base_pose,
                            left_foot_pose=T @ state.left_foot_pose,
                            right_foot_pose=T @ state.right_foot_pose)
    return c, s


def test_queue_is_bounded_and_drops_the_oldest(frames) -> None:  # type: ignore[no-untyped-def]
    src = PipelineSource(PipelineSourceConfig(max_pending_frames=2))
    assert src.update(0) is None
    for cloud, state in frames[:5]:
        src.on_robot_state(state)
        src.on_point_cloud(cloud)
    assert src.counters["frames_received"] == 5
    assert src.counters["frames_dropped"] == 3  # the queue holds 2
    upd = src.update(frames[4][0].header.stamp_ns)
    assert upd is not None
    # The newest frame is processed; the one other pending frame is dropped as stale.
    assert upd.map_stamp_ns == frames[4][0].header.stamp_ns
    assert src.counters["frames_processed"] == 1 and src.counters["frames_dropped"] == 4
    assert src.frames_handled == 5
    assert set(upd.stage_latency_s) >= {"drift", "map_update", "segmentation", "total",
                                        "input_age"}


def test_without_new_frames_the_last_footholds_are_repeated(frames) -> None:  # type: ignore[no-untyped-def]
    src = PipelineSource()
    for cloud, state in frames[:8]:
        src.on_robot_state(state)
        src.on_point_cloud(cloud)
        first = src.update(cloud.header.stamp_ns)
    again = src.update(frames[7][0].header.stamp_ns + 2_000_000_000)
    assert again is not None and first is not None
    assert again.map_stamp_ns == first.map_stamp_ns
    assert [f.foothold_id for f in again.footholds] == [f.foothold_id for f in first.footholds]
    assert src.newest_data_ns() == frames[7][0].header.stamp_ns
    src.reset()
    assert src.update(0) is None and src.newest_data_ns() is None


def test_pose_jump_and_restart_reset_the_map(frames, caplog) -> None:  # type: ignore[no-untyped-def]
    src = PipelineSource()
    for cloud, state in frames[:6]:
        src.on_robot_state(state)
        src.on_point_cloud(cloud)
        src.update(0)
    n_before = src.counters["frames_processed"]
    c, s = _shift(*frames[6], dx=5.0)
    with caplog.at_level(logging.WARNING, logger="mapping_service.pipeline_source"):
        src.on_robot_state(s)
        src.on_point_cloud(c)
        upd = src.update(0)
    assert src.counters["pose_resets"] == 1
    assert "base pose jumped 5.0" in caplog.text and "resetting the map" in caplog.text
    assert upd is not None and src.counters["frames_processed"] == n_before + 1
    # After the reset the map only holds the one new frame: every cell lies near the new pose.
    snap = src.pipeline.map.snapshot()
    xs, _ = snap.cell_centers()
    assert xs[np.any(snap.valid, axis=1)].min() > s.base_pose[0, 3] - 0.1
    # A stream that restarts with stamps 10 s back: the map is reset, not fed backwards.
    t6 = c.header.stamp_ns
    c1, s1 = restamped(*_shift(*frames[7], dx=5.0), stamp_ns=t6 + 20_000_000_000)
    src.on_robot_state(s1)
    src.on_point_cloud(c1)
    src.update(0)
    caplog.clear()
    c2, s2 = restamped(*_shift(*frames[8], dx=5.0), stamp_ns=t6 + 10_000_000_000)
    with caplog.at_level(logging.WARNING, logger="mapping_service.pipeline_source"):
        src.on_robot_state(s2)
        src.on_point_cloud(c2)
        assert src.update(0) is not None
    assert src.counters["time_resets"] == 1 and "went back" in caplog.text
    # A frame slightly out of order is dropped, the map kept.
    c3, _ = restamped(*_shift(*frames[9], dx=5.0), stamp_ns=c2.header.stamp_ns - 1_000_000)
    src.on_point_cloud(c3)
    src.update(0)
    assert src.counters["frames_out_of_order"] == 1


def test_nan_and_empty_frames_are_survived(frames, caplog) -> None:  # type: ignore[no-untyped-def]
    src = PipelineSource()
    for cloud, state in frames[:6]:
        src.on_robot_state(state)
        src.on_point_cloud(cloud)
        good = src.update(0)
    assert good is not None and good.footholds
    cloud, state = frames[6]
    nan = dataclasses.replace(cloud, points=np.full_like(cloud.points, np.nan))
    empty = dataclasses.replace(frames[7][0], points=np.zeros((0, 3), np.float32),
                                image_shape=None)
    with caplog.at_level(logging.INFO, logger="mapping_service.pipeline_source"):
        for c in (nan, empty):
            src.on_point_cloud(c)
            upd = src.update(0)
            assert upd is not None and upd.map_stamp_ns == c.header.stamp_ns
            assert len(upd.footholds) == len(good.footholds)
    assert "no finite point" in caplog.text and "empty point cloud" in caplog.text
    assert src.counters["frames_failed"] == 0


def test_a_failing_pipeline_keeps_the_last_footholds(frames, caplog) -> None:  # type: ignore[no-untyped-def]
    class Failing(MappingPipeline):
        fail = False

        def process(self, frame, state, t_s):  # type: ignore[no-untyped-def]
            if self.fail:
                raise PipelineInputError("injected failure")
            return super().process(frame, state, t_s)

    pipe = Failing()
    src = PipelineSource(pipeline=pipe)
    for cloud, state in frames[:4]:
        src.on_robot_state(state)
        src.on_point_cloud(cloud)
        last = src.update(0)
    pipe.fail = True
    with caplog.at_level(logging.WARNING, logger="mapping_service.pipeline_source"):
        src.on_point_cloud(frames[4][0])
        upd = src.update(0)
    assert src.counters["frames_failed"] == 1 and "injected failure" in caplog.text
    assert upd is not None and last is not None and upd.map_stamp_ns == last.map_stamp_ns


def test_config_validation() -> None:
    with pytest.raises(ConfigError):
        PipelineSourceConfig(max_pending_frames=0)
    with pytest.raises(ConfigError):
        PipelineSourceConfig(max_pose_jump_m=-1.0)
    with pytest.raises(ConfigError):
        PipelineSource(pipeline_config=MappingPipeline().config, pipeline=MappingPipeline())


def test_service_loop_no_lost_sets_through_faults(frames, tmp_path: pathlib.Path, caplog
                                                  ) -> None:  # type: ignore[no-untyped-def]
    """Through the real socket: NaN frame, empty frame, pose jump; every frame gets its set."""
    seq = list(frames[:10])
    c, s = seq[4]
    seq[4] = (dataclasses.replace(c, points=np.full_like(c.points, np.nan)), s)
    c, s = seq[5]
    seq[5] = (dataclasses.replace(c, points=np.zeros((0, 3), np.float32), image_shape=None), s)
    seq[6:] = [_shift(c, s, dx=3.0) for c, s in seq[6:]]
    src = PipelineSource()
    rec = tmp_path / "sets.jsonl"
    with SetWriter(rec) as writer, caplog.at_level(logging.INFO), \
            MappingService(src, ChannelEndpoints.from_base("tcp://127.0.0.1:0"),
                           ServiceConfig(heartbeat_rate_hz=0.1), on_publish=writer) as svc:
        n = replay_into_service(svc, src, seq, rate=0.0)
        status = svc.status()
    assert n == 10
    assert src.counters["frames_processed"] == 10 and src.counters["frames_dropped"] == 0
    assert src.counters["pose_resets"] == 1
    assert status.counters["source_frames_processed"] == 10
    assert status.counters["source_pose_resets"] == 1
    assert "segmentation" in status.stage_latency_ms and "map_update" in status.stage_latency_ms
    sets = read_sets(rec)
    # One set per frame (replay waits for each), in order; all after the faults included.
    stamps = [fs.map_stamp_ns for fs in sets]
    assert len(set(stamps)) == 10 and stamps == sorted(stamps)
    assert all(isinstance(fs, FootholdSet) and fs.header.frame_id == "odom" for fs in sets)
    assert sets[-1].footholds, "footholds again after the pose jump"
    assert status.drift_offset_m == pytest.approx(sets[-1].drift_offset_m)
    assert "no finite point" in caplog.text and "jumped 3.0" in caplog.text


def test_restamped_keeps_everything_but_the_stamp(frames) -> None:  # type: ignore[no-untyped-def]
    cloud, state = frames[0]
    c, s = restamped(cloud, state, 123)
    assert c.header.stamp_ns == 123 and s is not None and s.header.stamp_ns == 123
    assert c.header.seq == cloud.header.seq
    assert np.array_equal(c.points, cloud.points, equal_nan=True)
    assert np.array_equal(s.base_pose, state.base_pose)
    c2, s2 = restamped(cloud, None, 5)
    assert s2 is None and c2.header == Header(cloud.header.seq, 5, cloud.header.frame_id)


def test_sensor_restamp_changes_only_the_stamp(frames) -> None:  # type: ignore[no-untyped-def]
    cloud, state = frames[3]
    for msg in (cloud, state):
        out = restamp(msg, 987_654_321)
        assert out.header == Header(msg.header.seq, 987_654_321, msg.header.frame_id)
        assert msg.header.stamp_ns != 987_654_321  # the original is untouched
        back = codec.decode(codec.encode(out))
        ref = dataclasses.replace(msg, header=out.header)  # through the validating constructor
        assert type(back) is type(msg) and back == ref


class _FakeTime:
    """A clock that only sleeps move (ns), recording every sleep."""

    def __init__(self) -> None:
        self.ns = 5_000_000_000
        self.sleeps: list[float] = []

    def clock(self) -> int:
        return self.ns

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.ns += round(s * 1e9)


def test_sensor_paces_restamps_and_loops(frames) -> None:  # type: ignore[no-untyped-def]
    rec = [(1_000_000_000 + 40_000_000 * k, frames[k][1], frames[k][0]) for k in range(3)]
    rec[1] = (rec[1][0], None, rec[1][2])  # a frame without a state sends only its cloud
    ft = _FakeTime()
    sent: list[object] = []

    def send(m: object) -> bool:
        sent.append(m)
        return len(sent) != 2  # the second message is "dropped"

    n_ok, n_drop = stream_frames(lambda: rec, send, rate=2.0, loop=True, duration_s=0.09,
                                 clock_ns=ft.clock, sleep=ft.sleep)
    # 20 ms apart at rate 2; a new round starts at once; the frame due at 0.1 s is not sent.
    assert ft.sleeps == pytest.approx([0.02, 0.02, 0.02, 0.02, 0.02], abs=1e-9)
    t0 = 5_000_000_000
    stamps = [m.header.stamp_ns for m in sent]  # type: ignore[attr-defined]
    ms = 1_000_000
    assert stamps == [t0, t0, t0 + 20 * ms, t0 + 40 * ms, t0 + 40 * ms,
                      t0 + 40 * ms, t0 + 40 * ms, t0 + 60 * ms, t0 + 80 * ms, t0 + 80 * ms,
                      t0 + 80 * ms, t0 + 80 * ms]
    kinds = [type(m).__name__[0] for m in sent]
    assert kinds == list("RPPRP" * 2 + "RP")
    assert (n_ok, n_drop) == (11, 1)
    assert [m.header.seq for m in sent[:5]] == [  # type: ignore[attr-defined]
        rec[0][1].header.seq, rec[0][2].header.seq, rec[1][2].header.seq,
        rec[2][1].header.seq, rec[2][2].header.seq]
    # Without looping, one round; rate 0 never sleeps.
    ft2 = _FakeTime()
    sent.clear()
    assert stream_frames(lambda: rec, lambda m: True, rate=0.0, loop=False,
                         clock_ns=ft2.clock, sleep=ft2.sleep) == (5, 0)
    assert ft2.sleeps == []


def test_faulty_recording_replayed_through_the_service(frames, tmp_path: pathlib.Path, caplog
                                                       ) -> None:  # type: ignore[no-untyped-def]
    """A recording (rosbag2/MCAP) holding a NaN-only frame, an empty frame and a 4 m pose jump,
    played through ``footholds map --source replay:``'s path: clear log lines, no crash, one
    set per frame after recovery."""
    from datasets.recorder import Recorder

    seq = list(frames[:12])
    c, s = seq[3]
    seq[3] = (dataclasses.replace(c, points=np.full_like(c.points, np.nan)), s)
    c, s = seq[4]
    seq[4] = (dataclasses.replace(c, points=np.zeros((0, 3), np.float32), image_shape=None), s)
    seq[7:] = [_shift(c, s, dx=4.0) for c, s in seq[7:]]
    path = tmp_path / "faulty"
    with Recorder(path, T_base_sensor=np.eye(4)) as rec:
        for c, s in seq:
            rec.write_state(s)
            rec.write_cloud(c)
    back = [(fr.cloud, fr.state) for fr in RosbagReader(path)]
    assert len(back) == 12 and back[4][0].points.shape[0] == 0
    src = PipelineSource()
    published: list[FootholdSet] = []
    with caplog.at_level(logging.INFO), \
            MappingService(src, ChannelEndpoints.from_base("tcp://127.0.0.1:0"),
                           ServiceConfig(heartbeat_rate_hz=0.1),
                           on_publish=published.append) as svc:
        assert replay_into_service(svc, src, back, rate=0.0) == 12
    assert "holds no finite point" in caplog.text
    assert "empty point cloud" in caplog.text
    assert "base pose jumped 4.0" in caplog.text
    assert src.counters["frames_processed"] == 12 and src.counters["pose_resets"] == 1
    # One set per frame (stamps are the replay clock's, increasing), footholds again at the end.
    stamps = [fs.map_stamp_ns for fs in published]
    assert len(set(stamps)) == 12 and stamps == sorted(stamps)
    assert published[-1].footholds


def test_warm_up_frame_is_flat_ground_in_view() -> None:
    f = warm_up_frame(rows=30, cols=40, height_m=1.0, pitch_rad=0.7, depth_m=2.0)
    assert f.image_shape == (30, 40) and f.points.shape == (1200, 3)
    ok = np.isfinite(f.points).all(axis=1)
    # Rays above the horizon and ground beyond 2 m depth are NaN; the rest lies on z = 0.
    assert 0 < ok.sum() < 1200
    world = f.points[ok].astype(np.float64) @ f.sensor_pose[:3, :3].T + f.sensor_pose[:3, 3]
    assert np.allclose(world[:, 2], 0.0, atol=1e-5)
    assert f.points[ok, 0].max() <= 2.0 + 1e-6
    # Row 0 is the top of the image: its rays, 40 - 29 = 11 deg below the horizon, meet the
    # ground 5 m away (beyond 2 m depth); the bottom row, 69 deg down, sees it at 0.4 m.
    top, bottom = ok.reshape(30, 40)[0], ok.reshape(30, 40)[-1]
    assert not top.any() and bottom.all()


def test_warm_up_frame_block_top_and_hidden_ground() -> None:
    from mapping_service.pipeline_source import WARM_UP_BLOCK_ARMS_M

    f = warm_up_frame(rows=60, cols=80, height_m=1.0, pitch_rad=0.7, depth_m=2.0, block_m=0.1)
    flat = warm_up_frame(rows=60, cols=80, height_m=1.0, pitch_rad=0.7, depth_m=2.0)
    ok = np.isfinite(f.points).all(axis=1)
    world = f.points[ok].astype(np.float64) @ f.sensor_pose[:3, :3].T + f.sensor_pose[:3, 3]

    def inside(xy: np.ndarray) -> np.ndarray:
        return np.any([(xy[:, 0] >= a) & (xy[:, 0] <= b) & (xy[:, 1] >= c) & (xy[:, 1] <= d)
                       for a, b, c, d in WARM_UP_BLOCK_ARMS_M], axis=0)

    on_top = np.isclose(world[:, 2], 0.1, atol=1e-5)
    on_ground = np.isclose(world[:, 2], 0.0, atol=1e-5)
    assert (on_top | on_ground).all() and on_top.sum() > 100
    assert inside(world[on_top, :2]).all() and not inside(world[on_ground, :2]).any()
    # Each ray is the flat frame's ray: same direction, stopped at the top or dropped.
    both = ok & np.isfinite(flat.points).all(axis=1)
    d_flat = flat.points[both] / np.linalg.norm(flat.points[both], axis=1, keepdims=True)
    d = f.points[both] / np.linalg.norm(f.points[both], axis=1, keepdims=True)
    assert both.sum() > 1000 and np.allclose(d, d_flat, atol=1e-5)
    # The rays that see the block's side (ground behind its front face) are missing.
    lost = np.isfinite(flat.points).all(axis=1) & ~ok
    assert lost.sum() > 0
    with pytest.raises(ConfigError):
        warm_up_frame(block_m=1.5, height_m=1.0)


def test_warm_up_reaches_the_decomposition_cuts() -> None:
    """The warm-up's block gives non-convex regions: several pieces on the top and around it."""
    from mapping_service.pipeline_source import WARM_UP_BLOCK_M

    pipe = MappingPipeline()
    out = None
    for k in range(3):
        frame = warm_up_frame(stamp_ns=30_000_000 * k, block_m=WARM_UP_BLOCK_M,
                              depth_m=0.5 * pipe.config.elevation.length_m)
        out = pipe.process(frame, None, frame.header.stamp_ns * 1e-9)
    assert out is not None
    z = [float(np.mean(fh.vertices[:, 2])) for fh in out.footholds]
    top = [h for h in z if abs(h - WARM_UP_BLOCK_M) < 0.02]
    ground = [h for h in z if abs(h) < 0.02]
    # An L-shaped top needs two convex pieces at least; the ground around the block too.
    assert len(top) >= 2 and len(ground) >= 2 and len(top) + len(ground) == len(z)


def test_warm_up_leaves_no_trace(frames) -> None:  # type: ignore[no-untyped-def]
    src = PipelineSource()
    worst = src.warm_up(2)
    assert worst > 0.0
    assert src.pipeline.frames_processed == 0
    assert src.counters["frames_processed"] == 0 and src.counters["frames_received"] == 0
    assert int(src.pipeline.map.snapshot().valid.sum()) == 0
    assert src.update(0) is None and src.newest_data_ns() is None
    # The warmed-up source gives the same footholds as a fresh one on the same frames.
    fresh = PipelineSource()
    for s in (src, fresh):
        for cloud, state in frames[:12]:
            s.on_robot_state(state)
            s.on_point_cloud(cloud)
            s.update(cloud.header.stamp_ns)
    a = src.update(frames[11][0].header.stamp_ns)
    b = fresh.update(frames[11][0].header.stamp_ns)
    assert a is not None and b is not None
    assert len(a.footholds) == len(b.footholds) > 0
    for fa, fb in zip(a.footholds, b.footholds, strict=True):
        assert np.allclose(fa.vertices, fb.vertices)
    with pytest.raises(ConfigError):
        src.warm_up(-1)


def _sets_for_record_out(n: int) -> list[FootholdSet]:
    rng = np.random.default_rng(4)
    out = []
    for k in range(n):
        fl = tuple(
            ConvexFoothold.from_polygon(
                c + np.array([[0, 0], [0.3, 0], [0.3, 0.2], [0, 0.2]]), (0.0, 0.1, 1.0),
                float(rng.uniform(-0.1, 0.3)), foothold_id=10 * k + i)
            for i, c in enumerate(rng.uniform(-1, 1, size=(3, 2))))
        out.append(FootholdSet(Header(seq=k, stamp_ns=1_000 + 33 * k), fl, map_stamp_ns=900 + k,
                               drift_offset_m=0.01 * k, drift_sigma_m=0.002, source_age_s=0.004,
                               stage_latency_s={"total": 0.015}))
    return out


def _same_sets(a: list[FootholdSet], b: list[FootholdSet]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert (x.header.seq, x.header.stamp_ns, x.map_stamp_ns) == \
            (y.header.seq, y.header.stamp_ns, y.map_stamp_ns)
        assert x.drift_offset_m == y.drift_offset_m and dict(x.stage_latency_s) == \
            dict(y.stage_latency_s)
        for fx, fy in zip(x.footholds, y.footholds, strict=True):
            assert fx.foothold_id == fy.foothold_id
            assert np.allclose(fx.vertices, fy.vertices, atol=1e-12)
            assert np.allclose(fx.normal, fy.normal, atol=1e-12)


def test_mcap_record_out_reads_back_the_sets_and_matches_json_lines(tmp_path: pathlib.Path
                                                                    ) -> None:
    sets = _sets_for_record_out(5)
    folder = tmp_path / "sets"
    with open_set_writer(folder, "mcap") as w:
        for fs in sets:
            w(fs)
    assert w.n_written == 5
    assert sorted(p.name for p in folder.iterdir()) == ["metadata.yaml", "sets.mcap"]
    with open_set_writer(tmp_path / "sets.jsonl") as j:
        for fs in sets:
            j(fs)
    _same_sets(read_sets(folder), sets)
    _same_sets(read_sets(folder / "sets.mcap"), read_sets(tmp_path / "sets.jsonl"))
    # An independent reader: rosbags lists the topic and its String messages.
    from rosbags.highlevel import AnyReader

    with AnyReader([folder]) as reader:
        conns = [c for c in reader.connections if c.topic == SETS_TOPIC]
        assert [c.msgtype for c in conns] == ["std_msgs/msg/String"]
        stamps = [t for _, t, _ in reader.messages(connections=conns)]
    assert stamps == [fs.header.stamp_ns for fs in sets]
    with pytest.raises(RecordOutError):
        McapSetWriter(folder)  # never overwritten
    with pytest.raises(RecordOutError):
        open_set_writer(tmp_path / "x", "csv")


def test_mcap_record_out_of_a_killed_writer_keeps_its_sets(tmp_path: pathlib.Path) -> None:
    folder = tmp_path / "killed"
    code = (
        "import os, sys\n"
        "sys.path.insert(0, sys.argv[2])\n"
        "from tests.mapping_service.test_live import _sets_for_record_out\n"
        "from mapping_service.record_out import McapSetWriter\n"
        "w = McapSetWriter(sys.argv[1])\n"
        "for fs in _sets_for_record_out(4):\n"
        "    w.write(fs)\n"
        "os.kill(os.getpid(), 9)\n")
    root = pathlib.Path(__file__).resolve().parents[2]
    proc = subprocess.run([sys.executable, "-c", code, str(folder), str(root)], cwd=root,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr
    assert not (folder / "metadata.yaml").exists()  # never closed
    _same_sets(read_sets(folder), _sets_for_record_out(4))
