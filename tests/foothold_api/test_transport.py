"""ZeroMQ transports over loopback: delivery, bad input, security, lazy-pirate recovery.

Every wait is bounded (socket timeouts, bounded loops), so a broken transport
fails a test instead of hanging it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import zmq

from foothold_api import codec
from foothold_api.errors import DecodeError, MessageError, TransportError
from foothold_api.messages import (
    ConvexFoothold,
    ErrorReply,
    FootholdSet,
    Header,
    Message,
    PointCloudFrame,
    Request,
    RobotState,
    ServiceStatus,
)
from foothold_api.transport import (
    ChannelEndpoints,
    CurveClientKeys,
    CurveServerKeys,
    FootholdPublisher,
    FootholdSubscriber,
    RequestClient,
    RequestServer,
    RequestTimeout,
    StateReceiver,
    StateSender,
    free_base_port,
    is_local_endpoint,
)


def _set(seq: int, n: int = 2) -> FootholdSet:
    fl = tuple(ConvexFoothold.from_polygon(
        np.array([[0, 0], [0.4, 0], [0.4, 0.3], [0, 0.3]]) + [i, 0], (0, 0, 1), 0.1 * i, i)
        for i in range(n))
    return FootholdSet(Header(seq=seq, stamp_ns=seq), fl, map_stamp_ns=seq)


def _state(seq: int) -> RobotState:
    T = np.eye(4)
    T[0, 3] = 0.01 * seq
    return RobotState(Header(seq=seq, stamp_ns=seq), T, np.zeros(6), np.eye(4), np.eye(4))


@pytest.fixture
def ctx() -> Iterator[zmq.Context]:
    c = zmq.Context()
    yield c
    c.destroy(linger=0)  # closes what a failed test left open instead of blocking


def _connected_pub_sub(ctx: zmq.Context, **kw: object
                       ) -> tuple[FootholdPublisher, FootholdSubscriber]:
    """A publisher and a subscriber that has provably joined (slow-joiner handled)."""
    pub = FootholdPublisher(context=ctx)
    sub = FootholdSubscriber(pub.endpoint, context=ctx, **kw)  # type: ignore[arg-type]
    for _ in range(200):
        pub.publish(_set(0, 1))
        if sub.receive(0.01) is not None:
            break
    else:
        raise AssertionError("subscriber never joined")
    while sub.receive(0.05) is not None:
        pass
    return pub, sub


class _ServerThread:
    """Runs ``RequestServer.handle_once`` in a thread until stopped."""

    def __init__(self, server: RequestServer) -> None:
        self.server = server
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.server.handle_once(0.02)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        assert not self._thread.is_alive()
        self.server.close()


def _status_handler(req: Request) -> Message:
    if req.kind == "status":
        return ServiceStatus(Header(seq=req.header.seq), state="running", counters={"n": 1})
    if req.kind == "latest_footholds":
        return _set(req.header.seq, 3)
    return ErrorReply(Header(), code="unsupported_request", reason=req.kind)


def test_local_endpoint_rules() -> None:
    for ep in ("tcp://127.0.0.1:5555", "tcp://127.3.2.1:1", "tcp://localhost:9", "tcp://[::1]:9",
               "ipc:///tmp/x", "inproc://a"):
        assert is_local_endpoint(ep), ep
    for ep in ("tcp://0.0.0.0:5555", "tcp://*:5555", "tcp://192.168.1.10:5", "tcp://eth0:5",
               "tcp://robot.local:5", "udp://127.0.0.1:5", "tcp://[::]:5"):
        assert not is_local_endpoint(ep), ep


@pytest.mark.parametrize("cls", [FootholdPublisher, StateReceiver])
def test_non_loopback_bind_without_keys_refuses_with_a_clear_message(cls: type) -> None:
    msg = "refusing to bind tcp://0.0.0.0:5555 without CurveZMQ keys"
    with pytest.raises(TransportError, match=msg):
        cls("tcp://0.0.0.0:5555")
    with pytest.raises(TransportError, match="without CurveZMQ"):
        RequestServer(_status_handler, "tcp://*:5555")


def test_channel_endpoints_layout() -> None:
    e = ChannelEndpoints.from_base("tcp://127.0.0.1:6000")
    assert (e.footholds, e.state, e.request) == (
        "tcp://127.0.0.1:6000", "tcp://127.0.0.1:6001", "tcp://127.0.0.1:6002")
    for bad in ("ipc:///x", "tcp://127.0.0.1", "tcp://127.0.0.1:65534", "tcp://h:port"):
        with pytest.raises(TransportError):
            ChannelEndpoints.from_base(bad)


def test_pub_sub_delivers_every_set_in_order(ctx: zmq.Context) -> None:
    pub, sub = _connected_pub_sub(ctx)
    sent = [_set(i, 1 + i % 3) for i in range(1, 51)]
    for s in sent:
        assert pub.publish(s)
    got = []
    end = time.monotonic() + 20.0  # a bound, not a timing check: a busy machine may stall a set
    while len(got) < len(sent) and time.monotonic() < end:
        m = sub.receive(0.5)
        if m is not None:
            got.append(m)
    assert sub.receive(0.2) is None  # and nothing more
    assert got == sent
    assert sub.stats.rejected == 0
    with pytest.raises(MessageError):
        pub.publish(_state(1))  # type: ignore[arg-type]
    pub.close()
    sub.close()


def test_bad_frames_on_pub_sub_are_counted_and_skipped(ctx: zmq.Context) -> None:
    pub, sub = _connected_pub_sub(ctx)
    pub.publish_bytes(b"garbage")
    pub.publish_bytes(codec.encode(_state(3)))  # valid, but not a FootholdSet
    pub.socket.send_multipart([b"a", b"b"])
    pub.publish(_set(9))
    m = sub.receive(2.0)
    for _ in range(200):  # a late join probe (seq 0) may still be in flight on a busy machine
        if m is None or m.header.seq != 0:
            break
        m = sub.receive(2.0)
    assert m == _set(9)
    assert sub.stats.rejected == 3
    assert "unexpected message type 'RobotState'" in sub.stats.last_reject_reason or \
        "one frame" in sub.stats.last_reject_reason
    pub.close()
    sub.close()


def test_a_bad_frame_does_not_cut_short_the_wait_for_a_good_one(ctx: zmq.Context) -> None:
    pub, sub = _connected_pub_sub(ctx)
    pub.publish_bytes(b"garbage")
    later = threading.Timer(0.3, lambda: pub.publish(_set(7)))
    later.start()
    try:
        m = sub.receive(5.0)
    finally:
        later.join()
    assert m == _set(7)
    assert sub.stats.rejected == 1
    t0 = time.monotonic()
    pub.publish_bytes(b"garbage")
    assert sub.receive(0.3) is None  # the deadline still holds after a rejection
    assert 0.25 < time.monotonic() - t0 < 10.0
    assert sub.stats.rejected == 2
    pub.close()
    sub.close()


@pytest.mark.parametrize("conflate", [True, False])
def test_latest_only_returns_the_newest_set(ctx: zmq.Context, conflate: bool) -> None:
    pub, sub = _connected_pub_sub(ctx, latest_only=conflate)
    for i in range(1, 21):
        pub.publish(_set(i))
    time.sleep(0.2)  # let the 20 sets queue up; only the content is asserted
    seqs: list[int] = []
    for _ in range(100):
        m = sub.receive_latest(0.05)
        if m is not None:
            seqs.append(m.header.seq)
            if m.header.seq == 20:
                break
    assert seqs and seqs[-1] == 20
    assert seqs == sorted(set(seqs)) and len(seqs) < 20  # older queued sets were skipped
    if not conflate:
        assert sub.stats.dropped == 20 - len(seqs)
    pub.close()
    sub.close()


def test_state_channel_carries_states_and_clouds_and_rejects_garbage(ctx: zmq.Context) -> None:
    rx = StateReceiver(context=ctx)
    tx = StateSender(rx.endpoint, context=ctx)
    cloud = PointCloudFrame(Header(seq=1, frame_id="camera"),
                            np.arange(12, dtype=np.float32).reshape(4, 3), np.eye(4))
    # Sends are dropped, not blocked, until the connection exists; retry in a bounded loop.
    for _ in range(200):
        if tx.send(_state(0)):
            break
        time.sleep(0.01)
    assert rx.receive(2.0) == _state(0)
    tx.send_bytes(b"FH\x02\x00junk")  # a version-2 preamble, then garbage
    tx.send(cloud)
    tx.send_bytes(codec.encode(Request(Header())))
    tx.send(_state(5))
    got = []
    for _ in range(250):
        got.extend(rx.drain())
        if len(got) >= 2:
            break
        time.sleep(0.02)
    assert got == [cloud, _state(5)]
    assert rx.stats.rejected == 2
    tx.close()
    rx.close()


def test_request_reply_answers_bad_requests_with_error_replies(ctx: zmq.Context) -> None:
    srv = _ServerThread(RequestServer(_status_handler, context=ctx))
    cli = RequestClient(srv.server.endpoint, context=ctx)
    try:
        st = cli.request("status", timeout_s=2.0)
        assert isinstance(st, ServiceStatus) and st.counters == {"n": 1}
        assert cli.request("latest_footholds", timeout_s=2.0) == _set(1, 3)
        r = cli.request_bytes(b"FH\x07\x00\x90", timeout_s=2.0)
        assert isinstance(r, ErrorReply) and r.code == "decode_error"
        assert "version 7" in r.reason
        r = cli.request_bytes(codec.encode(_state(1)), timeout_s=2.0)
        assert isinstance(r, ErrorReply) and "unexpected message type" in r.reason
        cli.socket.send_multipart([b"x", b"y"])
        assert cli.socket.poll(2000)
        r = codec.decode(cli.socket.recv())
        assert isinstance(r, ErrorReply) and r.code == "bad_framing"
        assert isinstance(cli.request("status", timeout_s=2.0), ServiceStatus)
        assert srv.server.stats.rejected == 3
    finally:
        cli.close()
        srv.stop()


def test_failing_handler_gives_handler_error_and_the_server_goes_on(ctx: zmq.Context) -> None:
    calls = {"n": 0}

    def flaky(req: Request) -> Message:
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("boom")
        return _status_handler(req)

    srv = _ServerThread(RequestServer(flaky, context=ctx))
    cli = RequestClient(srv.server.endpoint, context=ctx)
    try:
        r = cli.request("status", timeout_s=2.0)
        assert isinstance(r, ErrorReply) and r.code == "handler_error" and "boom" in r.reason
        assert isinstance(cli.request("status", timeout_s=2.0), ServiceStatus)
    finally:
        cli.close()
        srv.stop()


def test_lazy_pirate_client_survives_a_server_restart_on_the_same_port(ctx: zmq.Context
                                                                       ) -> None:
    port = free_base_port(n=1)
    ep = f"tcp://127.0.0.1:{port}"
    srv = _ServerThread(RequestServer(_status_handler, ep, context=ctx))
    cli = RequestClient(ep, context=ctx)
    try:
        assert isinstance(cli.request("status", timeout_s=2.0), ServiceStatus)
        srv.stop()
        with pytest.raises(RequestTimeout):
            cli.request("status", timeout_s=0.2, retries=1)
        assert cli.stats.timeouts == 2
        # A REQ socket that missed a reply cannot send again; the reset made a fresh one.
        srv = _ServerThread(RequestServer(_status_handler, ep, context=ctx))
        r = cli.request("status", timeout_s=0.5, retries=10)
        assert isinstance(r, ServiceStatus)
    finally:
        cli.close()
        srv.stop()


def _curve_pair() -> tuple[CurveServerKeys, CurveClientKeys, CurveClientKeys]:
    spub, ssec = zmq.curve_keypair()
    cpub, csec = zmq.curve_keypair()
    opub, osec = zmq.curve_keypair()
    return (CurveServerKeys(spub, ssec, frozenset({cpub})), CurveClientKeys(cpub, csec, spub),
            CurveClientKeys(opub, osec, spub))


def _wait_for(pred: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
    return False


@pytest.mark.skipif(not zmq.has("curve"), reason="libzmq built without CURVE")
def test_curve_admits_listed_clients_and_gives_others_nothing() -> None:
    server_keys, good, stranger = _curve_pair()
    srv = _ServerThread(RequestServer(_status_handler, "tcp://127.0.0.1:0",
                                      server_keys=server_keys))
    pub = FootholdPublisher("tcp://127.0.0.1:0", server_keys=server_keys)
    rx = StateReceiver("tcp://127.0.0.1:0", server_keys=server_keys)
    subs = {
        "good": FootholdSubscriber(pub.endpoint, client_keys=good),
        "stranger": FootholdSubscriber(pub.endpoint, client_keys=stranger),
        "plain": FootholdSubscriber(pub.endpoint),
    }
    reqs = {
        "good": RequestClient(srv.server.endpoint, client_keys=good),
        "stranger": RequestClient(srv.server.endpoint, client_keys=stranger),
        "plain": RequestClient(srv.server.endpoint),
    }
    txs = {"stranger": StateSender(rx.endpoint, client_keys=stranger),
           "plain": StateSender(rx.endpoint)}
    try:
        assert isinstance(reqs["good"].request("status", timeout_s=3.0), ServiceStatus)
        got: dict[str, int] = {k: 0 for k in subs}

        def pump() -> bool:
            pub.publish(_set(1))
            for k, s in subs.items():
                if s.receive(0.005) is not None:
                    got[k] += 1
            return got["good"] >= 20

        assert _wait_for(pump, 5.0)
        for _ in range(50):  # keep publishing a while: strangers still get nothing
            pump()
        assert got["stranger"] == 0 and got["plain"] == 0
        for k in ("stranger", "plain"):
            with pytest.raises(RequestTimeout):
                reqs[k].request("status", timeout_s=0.3)
            for _ in range(20):
                txs[k].send(_state(1))
        assert rx.receive(0.3) is None
        assert rx.stats.received == 0
    finally:
        for x in [*subs.values(), *reqs.values(), *txs.values(), pub, rx]:
            x.close()
        srv.stop()


def test_curve_keys_are_validated() -> None:
    with pytest.raises(TransportError, match="40-byte"):
        CurveServerKeys(b"short", b"x" * 40, frozenset({b"y" * 40}))
    pub, sec = zmq.curve_keypair()
    with pytest.raises(TransportError, match="at least one client key"):
        CurveServerKeys(pub, sec, frozenset())


def test_reply_decode_error_is_typed(ctx: zmq.Context) -> None:
    rep = ctx.socket(zmq.REP)
    port = rep.bind_to_random_port("tcp://127.0.0.1")
    cli = RequestClient(f"tcp://127.0.0.1:{port}", context=ctx)

    def answer() -> None:
        if rep.poll(3000):
            rep.recv()
            rep.send(b"not a frame")

    t = threading.Thread(target=answer)
    t.start()
    try:
        with pytest.raises(DecodeError, match="bad magic"):
            cli.request("status", timeout_s=3.0)
    finally:
        t.join(5)
        cli.close()
        rep.close(0)


class _SpySends:
    """Records the bytes objects a wrapper sends (wraps its socket's ``send``)."""

    def __init__(self, wrapper: object) -> None:
        self.sent: list[bytes] = []
        sock = wrapper.socket  # type: ignore[attr-defined]
        real = sock.send

        def send(data: bytes, *a: object, **k: object) -> object:
            self.sent.append(data)
            return real(data, *a, **k)

        sock.send = send


def test_a_published_set_is_answered_with_its_frame_and_a_changed_one_is_encoded_anew(
        ctx: zmq.Context) -> None:
    """The service answers ``latest_footholds`` with the set it just published: same frame."""
    latest = {"set": _set(5, 3)}
    pub = FootholdPublisher(context=ctx)
    srv = RequestServer(lambda req: latest["set"], context=ctx)
    cli = RequestClient(srv.endpoint, context=ctx)
    spy_pub, spy_srv = _SpySends(pub), _SpySends(srv)

    def ask() -> Message:
        cli.socket.send(codec.encode(Request(Header(), kind="latest_footholds")))
        assert srv.handle_once(2.0)
        assert cli.socket.poll(2000)
        return codec.decode(cli.socket.recv())

    try:
        assert pub.publish(latest["set"])
        assert ask() == latest["set"] and ask() == latest["set"]
        frame = codec.encode(latest["set"])
        assert spy_pub.sent == [frame] and spy_srv.sent == [frame, frame]
        assert spy_srv.sent[0] is spy_pub.sent[0] and spy_srv.sent[1] is spy_pub.sent[0]
        # The one mutable field of a set changed in place: encoded again, not the old frame.
        latest["set"].stage_latency_s["segment"] = 0.25
        got = ask()
        assert got.stage_latency_s == {"segment": 0.25}  # type: ignore[union-attr]
        assert spy_srv.sent[-1] == codec.encode(latest["set"]) != frame
        # An equal set that is another object is encoded (the same bytes).
        latest["set"] = _set(5, 3)
        assert ask() == latest["set"] and spy_srv.sent[-1] == frame
        assert spy_srv.sent[-1] is not spy_pub.sent[0]
    finally:
        cli.close()
        srv.close()
        pub.close()


def test_reuse_encoded_off_encodes_every_reply(ctx: zmq.Context,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    fs = _set(2, 2)
    calls: list[type] = []
    real = codec.encode

    def counting(msg: Message) -> bytes:
        calls.append(type(msg))
        return real(msg)

    srv = _ServerThread(RequestServer(lambda req: fs, context=ctx, reuse_encoded=False))
    cli = RequestClient(srv.server.endpoint, context=ctx)
    try:
        monkeypatch.setattr(codec, "encode", counting)
        for _ in range(3):
            assert cli.request("latest_footholds", timeout_s=2.0) == fs
        # Each round trip: the client's Request, the server's FootholdSet.
        assert calls.count(FootholdSet) == 3 and calls.count(Request) == 3
    finally:
        cli.close()
        srv.stop()


def test_receive_timeouts_none_zero_and_changing(ctx: zmq.Context) -> None:
    """Receives wait under RCVTIMEO: bounded waits end, None waits, 0 only looks."""
    pub, sub = _connected_pub_sub(ctx)
    try:
        for timeout_s in (0.05, 0.0, 0.02, 0.0004, 0.05):
            t0 = time.monotonic()
            assert sub.receive(timeout_s) is None
            waited = time.monotonic() - t0
            assert waited < timeout_s + 1.0
            if timeout_s >= 0.001:
                assert waited >= 0.9 * timeout_s
        timer = threading.Timer(0.05, lambda: pub.publish(_set(9, 1)))
        timer.start()
        got = sub.receive(None)
        timer.join()
        assert got is not None and got.header.seq == 9
        pub.publish(_set(10, 1))
        got = sub.receive(2.0)
        assert got is not None and got.header.seq == 10
    finally:
        sub.close()
        pub.close()
