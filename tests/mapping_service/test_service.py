"""The service loop in-process: exact truth footholds, requests, staleness, faults.

The service is driven step by step from the test thread with an injected
clock, so publication and staleness are checked without wall-clock timing.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import pytest
import zmq

from foothold_api import codec
from foothold_api.errors import ConfigError
from foothold_api.messages import (
    ErrorReply,
    FootholdSet,
    Header,
    PointCloudFrame,
    Request,
    RobotState,
)
from foothold_api.transport import (
    ChannelEndpoints,
    FootholdSubscriber,
    StateSender,
)
from mapping_service.service import MappingService, ServiceConfig, SourceUpdate
from mapping_service.truth_source import TruthSource, TruthSourceConfig, terrain_from_spec
from sim.terrain import make_terrain


class FakeClock:
    def __init__(self) -> None:
        self.ns = 1_000_000_000

    def __call__(self) -> int:
        return self.ns


def _state(x: float, y: float, stamp_ns: int, seq: int = 0) -> RobotState:
    T = np.eye(4)
    T[:3, 3] = (x, y, 0.85)
    return RobotState(Header(seq=seq, stamp_ns=stamp_ns), T, np.zeros(6), np.eye(4), np.eye(4))


class Rig:
    """A service plus client-side sockets, all stepped from this thread."""

    def __init__(self, source: object, config: ServiceConfig | None = None, *,
                 publish_on_state: bool = True) -> None:
        self.clock = FakeClock()
        self.svc = MappingService(source, ChannelEndpoints.from_base("tcp://127.0.0.1:0"),
                                  config, clock_ns=self.clock,  # type: ignore[arg-type]
                                  publish_on_state=publish_on_state)
        self.ctx = zmq.Context()
        e = self.svc.endpoints
        self.sub = FootholdSubscriber(e.footholds, context=self.ctx)
        self.tx = StateSender(e.state, context=self.ctx, hwm=10_000)
        self.req = self.ctx.socket(zmq.REQ)
        self.req.setsockopt(zmq.LINGER, 0)
        self.req.connect(e.request)
        self._seq = 0

    def until(self, pred: Callable[[], bool], steps: int = 500) -> bool:
        for _ in range(steps):
            self.svc.step(0.005)
            if pred():
                return True
        return False

    def send_state(self, x: float, y: float) -> RobotState:
        self.clock.ns += 10_000_000
        s = _state(x, y, self.clock.ns, self._seq)
        self._seq += 1
        for _ in range(200):  # the connection may still be forming
            if self.tx.send(s):
                return s
            self.svc.step(0.005)
        raise AssertionError("state could not be sent")

    def next_set(self) -> FootholdSet:
        got: list[FootholdSet] = []

        def pred() -> bool:
            m = self.sub.receive(0.0)
            if m is not None:
                got.append(m)
            return bool(got)

        assert self.until(pred), "no FootholdSet arrived"
        return got[0]

    def ask(self, kind: str) -> object:
        self.req.send(codec.encode(Request(Header(), kind=kind)))  # type: ignore[arg-type]
        assert self.until(lambda: bool(self.req.poll(0))), "no reply"
        return codec.decode(self.req.recv())

    def ask_raw(self, data: bytes) -> object:
        self.req.send(data)
        assert self.until(lambda: bool(self.req.poll(0))), "no reply"
        return codec.decode(self.req.recv())

    def close(self) -> None:
        self.ctx.destroy(linger=0)
        self.svc.close()


@pytest.fixture
def stairs() -> object:
    return make_terrain("stairs", rise_m=0.15, tread_m=0.5, n_steps=4, direction="up")


@pytest.fixture
def rig(stairs: object) -> Iterator[Rig]:
    r = Rig(TruthSource(stairs, TruthSourceConfig(window_half_size_m=1.0)))  # type: ignore[arg-type]
    # Subscriber joined: the service publishes once it has data; wait for the first set.
    r.send_state(0.0, 0.0)
    r.next_set()
    yield r
    r.close()


def test_serves_the_exact_terrain_footholds_around_the_received_position(rig: Rig,
                                                                        stairs: object) -> None:
    for x, y in [(1.2, 0.1), (2.05, -0.4), (3.3, 0.0)]:
        s = rig.send_state(x, y)
        fs = rig.next_set()
        while fs.map_stamp_ns != s.header.stamp_ns:
            fs = rig.next_set()
        ref = stairs.footholds_in_window((x, y), 1.0)  # type: ignore[attr-defined]
        assert [f.foothold_id for f in fs.footholds] == [f.foothold_id for f in ref]
        for got, want in zip(fs.footholds, ref, strict=True):
            assert got == want  # bit-exact through the wire
        # Independent check: every foothold is in the window, and its plane is the terrain.
        for f in fs.footholds:
            assert np.all(np.abs(f.vertices[:, :2] - (x, y)) <= 1.0 + 1e-12)
            centre = f.vertices[:, :2].mean(axis=0)
            assert float(f.height_at(centre)) == pytest.approx(
                float(stairs.height(centre)), abs=1e-12)  # type: ignore[attr-defined]
        assert fs.header.frame_id == "odom"
        assert fs.source_age_s >= 0 and "source_update" in fs.stage_latency_s


def test_status_latest_and_reset(rig: Rig) -> None:
    st = rig.ask("status")
    assert st.state == "running"  # type: ignore[attr-defined]
    last = rig.ask("latest_footholds")
    assert isinstance(last, FootholdSet)
    assert st.last_foothold_seq == last.header.seq  # type: ignore[attr-defined]
    after = rig.ask("reset")
    assert after.state == "waiting_for_data"  # type: ignore[attr-defined]
    assert after.counters["resets"] == 1  # type: ignore[attr-defined]
    none = rig.ask("latest_footholds")
    assert isinstance(none, ErrorReply) and none.code == "no_footholds_yet"
    rig.send_state(1.0, 0.0)
    assert rig.next_set().map_stamp_ns == rig.clock.ns
    bad = rig.ask_raw(codec.MAGIC + codec.PROTOCOL_VERSION.to_bytes(2, "little") + b"\x93")
    assert isinstance(bad, ErrorReply) and bad.code == "decode_error"


def test_heartbeat_and_staleness_follow_the_injected_clock(rig: Rig) -> None:
    s = rig.send_state(0.5, 0.0)
    while rig.next_set().map_stamp_ns != s.header.stamp_ns:
        pass
    rig.clock.ns += 1_500_000_000  # 1.5 s without data: heartbeat due (2 Hz), data stale
    fs = rig.next_set()
    assert fs.map_stamp_ns == s.header.stamp_ns
    assert fs.source_age_s == pytest.approx(1.5, abs=1e-9)
    assert rig.ask("status").state == "stale"  # type: ignore[attr-defined]
    # No new heartbeat before another 0.5 s passes.
    rig.until(lambda: False, steps=20)
    assert rig.sub.receive(0.0) is None


def test_bad_state_messages_are_counted_and_the_service_keeps_serving(rig: Rig) -> None:
    for data in (b"", b"garbage", codec.encode(Request(Header())), b"FH\x02\x00\x90"):
        rig.tx.send_bytes(data)
    rig.until(lambda: rig.svc.state_rx.stats.rejected >= 4)  # type: ignore[union-attr]
    st = rig.ask("status")
    assert st.counters["state_rejected"] == 4  # type: ignore[attr-defined]
    s = rig.send_state(2.0, 0.0)
    while rig.next_set().map_stamp_ns != s.header.stamp_ns:
        pass


class _BrokenSource:
    name = "broken"

    def __init__(self) -> None:
        self.stamp: int | None = None
        self.calls = 0

    def on_robot_state(self, state: RobotState) -> None:
        if state.base_pose[0, 3] < 0:
            raise RuntimeError("source defect on input")
        self.stamp = state.header.stamp_ns

    def on_point_cloud(self, frame: object) -> None:
        pass

    def newest_data_ns(self) -> int | None:
        return self.stamp

    def update(self, now_ns: int) -> SourceUpdate | None:
        self.calls += 1
        if self.calls == 1:
            raise ValueError("source defect")
        return SourceUpdate(footholds=(), map_stamp_ns=self.stamp or 0)

    def reset(self) -> None:
        self.stamp = None


class _CountingSource:
    """Publishes one empty set per update and counts what it was given."""

    name = "counting"

    def __init__(self) -> None:
        self.clouds = 0
        self.updates = 0
        self._newest: int | None = None

    def on_robot_state(self, state: RobotState) -> None:
        self._newest = state.header.stamp_ns

    def on_point_cloud(self, frame: PointCloudFrame) -> None:
        self.clouds += 1
        self._newest = frame.header.stamp_ns

    def update(self, now_ns: int) -> SourceUpdate | None:
        self.updates += 1
        return SourceUpdate(footholds=(), map_stamp_ns=self._newest or 0)

    def newest_data_ns(self) -> int | None:
        return self._newest

    def reset(self) -> None:
        self._newest = None


def test_a_point_cloud_is_published_at_once_states_are_rate_limited() -> None:
    src = _CountingSource()
    r = Rig(src, ServiceConfig(max_publish_rate_hz=10.0))
    try:
        r.send_state(0.0, 0.0)
        first = r.next_set()
        # The clock stands still from here: a state within 0.1 s of the last set waits.
        s2 = _state(0.0, 0.0, r.clock.ns, 1)
        assert r.tx.send(s2)
        assert r.until(lambda: r.svc.counters["robot_states"] == 2)
        for _ in range(20):
            r.svc.step(0.001)
        assert r.svc.counters["sets_published"] == 1 and src.updates == 1
        # A point cloud right after it is processed and published without waiting.
        cloud = PointCloudFrame(Header(stamp_ns=r.clock.ns), np.zeros((4, 3), np.float32),
                                np.eye(4))
        for _ in range(200):
            if r.tx.send(cloud):
                break
            r.svc.step(0.001)
        fs = r.next_set()
        assert src.clouds == 1 and src.updates == 2
        assert fs.header.seq == first.header.seq + 1
        assert fs.header.stamp_ns == first.header.stamp_ns  # same instant: no limit waited out
    finally:
        r.close()


def _cloud(stamp_ns: int) -> PointCloudFrame:
    return PointCloudFrame(Header(stamp_ns=stamp_ns), np.zeros((4, 3), np.float32), np.eye(4))


def test_without_publish_on_state_only_clouds_and_heartbeats_publish() -> None:
    src = _CountingSource()
    r = Rig(src, ServiceConfig(max_publish_rate_hz=10.0, heartbeat_rate_hz=2.0),
            publish_on_state=False)
    try:
        r.send_state(0.0, 0.0)  # the first data: one (empty) set, so subscribers see it
        first = r.next_set()
        assert src.updates == 1
        # States 0.2 s apart (twice the rate limit's period), none older than the heartbeat
        # period: the source gets each of them, no set is published for them.
        for k in range(2):
            r.clock.ns += 190_000_000  # send_state adds 10 ms: 0.2 s after the last one
            s = r.send_state(0.0, 0.0)
            assert r.until(lambda k=k: r.svc.counters["robot_states"] == 2 + k)
            for _ in range(20):
                r.svc.step(0.001)
            assert r.svc.counters["sets_published"] == 1 and src.updates == 1
            assert src.newest_data_ns() == s.header.stamp_ns
        # A cloud is processed and published at once (same instant, no limit waited out).
        assert r.tx.send(_cloud(r.clock.ns))
        fs = r.next_set()
        assert src.clouds == 1 and src.updates == 2
        assert fs.header.seq == first.header.seq + 1 and fs.header.stamp_ns == r.clock.ns
        # More states, then the heartbeat period since that set: one heartbeat set.
        r.send_state(0.0, 0.0)
        assert r.until(lambda: r.svc.counters["robot_states"] == 4)
        for _ in range(20):
            r.svc.step(0.001)
        assert r.sub.receive(0.0) is None and src.updates == 2
        r.clock.ns = fs.header.stamp_ns + 500_000_000
        hb = r.next_set()
        assert hb.header.seq == fs.header.seq + 1 and src.updates == 3
    finally:
        r.close()


def test_publish_on_state_must_be_a_bool() -> None:
    with pytest.raises(ConfigError, match="publish_on_state"):
        MappingService(_CountingSource(), ChannelEndpoints.from_base("tcp://127.0.0.1:0"),
                       publish_on_state=0)  # type: ignore[arg-type]


def test_a_failing_source_is_counted_and_does_not_stop_the_service() -> None:
    r = Rig(_BrokenSource())
    try:
        r.send_state(0.0, 0.0)
        assert r.until(lambda: r.svc.counters["source_errors"] == 1)
        r.send_state(0.0, 0.0)
        fs = r.next_set()
        assert fs.footholds == ()
        assert r.ask("status").counters["source_errors"] == 1  # type: ignore[attr-defined]
        r.send_state(-1.0, 0.0)  # the source raises on this input
        assert r.until(lambda: r.svc.counters["source_errors"] == 2)
        assert r.ask("status").counters["robot_states"] == 3  # type: ignore[attr-defined]
    finally:
        r.close()


def test_truth_source_keeps_the_nearest_footholds_when_capped() -> None:
    t = make_terrain("stepping_stones")
    c = np.array([2.0, 0.1])
    full = t.footholds_in_window(c, 1.5)
    assert len(full) > 4
    src = TruthSource(t, TruthSourceConfig(window_half_size_m=1.5, max_footholds=4))
    src.on_robot_state(_state(*c, stamp_ns=7))
    upd = src.update(8)
    assert upd is not None and len(upd.footholds) == 4
    dist = {f.foothold_id: np.linalg.norm(f.vertices[:, :2].mean(0) - c) for f in full}
    nearest = sorted(dist, key=lambda k: dist[k])[:4]
    assert sorted(f.foothold_id for f in upd.footholds) == sorted(nearest)
    # Older states do not move the window back.
    src.on_robot_state(_state(-5.0, 0.0, stamp_ns=3))
    assert src.newest_data_ns() == 7


def test_configs_and_specs_are_validated(tmp_path: object) -> None:
    with pytest.raises(ConfigError):
        ServiceConfig(max_publish_rate_hz=0.0)
    with pytest.raises(ConfigError):
        ServiceConfig(hwm=0)
    with pytest.raises(ConfigError):
        TruthSourceConfig(max_footholds=257)
    with pytest.raises(ConfigError, match="truth:NAME"):
        terrain_from_spec("perception")
    with pytest.raises(ConfigError, match="unknown terrain"):
        terrain_from_spec("truth:hills")
    t = make_terrain("curb")
    p = tmp_path / "curb.json"  # type: ignore[operator]
    p.write_text(t.to_json())
    assert terrain_from_spec(f"truth:{p}") == t
    assert terrain_from_spec("truth:stairs", {"rise_m": 0.1}).params["rise_m"] == 0.1


@pytest.mark.parametrize("name", ["flat", "curb", "stairs", "stepping_stones", "slope", "random"])
def test_truth_source_serves_every_built_in_terrain_exactly(name: str) -> None:
    t = make_terrain(name)
    src = TruthSource(t, TruthSourceConfig(window_half_size_m=1.2))
    rng = np.random.default_rng(11)
    lo, hi = t.bounds_xy
    for stamp, c in enumerate(rng.uniform(lo, hi, size=(5, 2)), start=1):
        src.on_robot_state(_state(*c, stamp_ns=stamp))
        upd = src.update(stamp)
        assert upd is not None and upd.map_stamp_ns == stamp
        assert list(upd.footholds) == t.footholds_in_window(c, 1.2)
        for f in upd.footholds:
            inside = f.vertices[:, :2].mean(axis=0)
            assert float(f.height_at(inside)) == pytest.approx(float(t.height(inside)),
                                                               abs=1e-9)
    src.reset()
    assert src.update(99) is None and src.newest_data_ns() is None
