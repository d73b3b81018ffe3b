"""The service as a real process on loopback: exact geometry end to end, restart, fuzz, CLI.

Each test starts ``python -m mapping_service`` (and, where said, ``python -m
controller_client``) as subprocesses on free loopback ports and always stops
them; every wait is bounded.
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zmq

from foothold_api import codec
from foothold_api.messages import (
    ConvexFoothold,
    ErrorReply,
    FootholdSet,
    Header,
    PointCloudFrame,
    Request,
    RobotState,
    ServiceStatus,
)
from foothold_api.transport import (
    ChannelEndpoints,
    RequestClient,
    RequestTimeout,
    StateSender,
    free_base_port,
)
from sim.terrain import make_terrain

REPO = pathlib.Path(__file__).resolve().parents[2]
PY = sys.executable


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


class Service:
    """``python -m mapping_service`` on a base port; stopped on close."""

    def __init__(self, port: int, *extra: str, log_path: pathlib.Path) -> None:
        self.base = f"tcp://127.0.0.1:{port}"
        self.endpoints = ChannelEndpoints.from_base(self.base)
        self.log_path = log_path
        self._log = open(log_path, "ab")  # noqa: SIM115 - closed in close()
        self.proc = subprocess.Popen(
            [PY, "-m", "mapping_service", "--bind", self.base, "--duration-s", "120", *extra],
            stdout=self._log, stderr=subprocess.STDOUT, cwd=REPO, env=_env())

    def status(self, timeout_s: float = 30.0) -> ServiceStatus:
        """Ask for status (retrying, lazy pirate) until the process answers."""
        with RequestClient(self.endpoints.request) as rc:
            n = int(timeout_s / 0.25)
            reply = rc.request("status", timeout_s=0.25, retries=n)
        assert isinstance(reply, ServiceStatus), reply
        return reply

    def close(self, sig: int = signal.SIGTERM) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log.close()


@pytest.fixture
def service(tmp_path: pathlib.Path) -> Iterator[Service]:
    s = Service(free_base_port(), "--source", "truth:stairs", log_path=tmp_path / "svc.log")
    try:
        s.status()
        yield s
    finally:
        s.close()


def test_client_process_receives_the_exact_terrain_geometry(service: Service,
                                                            tmp_path: pathlib.Path) -> None:
    dump = tmp_path / "sets.json"
    out = subprocess.run(
        [PY, "-m", "controller_client", "--connect", service.base, "--duration-s", "2.5",
         "--dump", str(dump), "--json"],
        capture_output=True, text=True, timeout=60, cwd=REPO, env=_env())
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    summary = report["summary"]
    # 2.5 s at 100 Hz; a send is dropped (not queued) only while the connection forms.
    assert summary["states_sent"] + summary["states_dropped"] == 250
    assert summary["states_sent"] >= 200 and summary["sets_received"] > 0
    # Walking from x = 0 at 0.5 m/s with a 1.5 m window: the run-in and the first two steps.
    assert summary["heights_m"] == [0.0, 0.15, 0.3]
    assert report["service_status"]["counters"]["robot_states"] == summary["states_sent"]
    terrain = make_terrain("stairs")
    sets = json.loads(dump.read_text())
    checked = 0
    for s in sets:
        if s["robot_xy"] is None:
            continue
        ref = terrain.footholds_in_window(s["robot_xy"], 1.5)
        assert [f["id"] for f in s["footholds"]] == [f.foothold_id for f in ref]
        for got, want in zip(s["footholds"], ref, strict=True):
            for key, val in (("vertices", want.vertices), ("normal", want.normal),
                             ("A", want.A), ("c", want.c)):
                assert np.max(np.abs(np.array(got[key]) - val)) <= 1e-9
            assert abs(got["offset"] - want.offset) <= 1e-9
            assert abs(got["area_m2"] - want.area_m2) <= 1e-9
        checked += 1
    assert checked >= 0.9 * len(sets) and checked > 50


def test_service_restarted_under_a_running_client(tmp_path: pathlib.Path) -> None:
    from controller_client.client import ClientConfig, FootholdClient

    port = free_base_port()
    svc = Service(port, log_path=tmp_path / "a.log")
    client = FootholdClient(ChannelEndpoints.from_base(f"tcp://127.0.0.1:{port}"),
                            ClientConfig(hwm=100))
    try:
        svc.status()
        t = 0.0

        def walk_until(pred: object, max_ticks: int) -> bool:
            nonlocal t
            for _ in range(max_ticks):
                client.tick(t)
                client.poll_footholds(timeout_s=0.01)
                t += 0.01
                if pred():  # type: ignore[operator]
                    return True
            return False

        assert walk_until(lambda: len(client.received) >= 20, 3000)
        first_run = list(client.received)
        svc.close(signal.SIGKILL)  # no goodbye: sockets vanish under the client
        client.poll_footholds(timeout_s=0.2)  # sets already in flight
        n_before = len(client.received)
        walk_until(lambda: False, 30)  # the client keeps walking, nothing arrives
        assert len(client.received) == n_before
        with pytest.raises(RequestTimeout):
            client.request("status", timeout_s=0.2)
        svc = Service(port, log_path=tmp_path / "b.log")
        assert walk_until(lambda: len(client.received) >= n_before + 20, 6000)
        new = list(client.received)[n_before:]
        # The new process numbers its sets from 0 again and serves the current position.
        assert min(r.footholds.header.seq for r in new) < first_run[-1].footholds.header.seq
        assert all(r.robot_xy is not None for r in new[-10:])
        st = client.request("status", timeout_s=0.5, retries=20)
        assert isinstance(st, ServiceStatus) and st.state == "running"
    finally:
        client.close()
        svc.close()


def _bad_frames() -> dict[str, tuple[bytes, str]]:
    """One frame per class of bad message, with a word its rejection reason must contain."""
    good = codec.encode(Request(Header(), kind="status"))
    T = np.eye(4)
    nan_state = RobotState(Header(), T, np.zeros(6), T, T)
    nan_frame = bytearray(codec.encode(nan_state))
    twist_at = nan_frame.find(np.zeros(6).tobytes())
    nan_frame[twist_at:twist_at + 8] = struct.pack("<d", float("nan"))
    return {
        "malformed": (good[:4] + b"\x95\xa7Request\xc1", "malformed msgpack"),
        "truncated": (good[:-3], "malformed msgpack"),
        "oversized": (good[:4] + b"\x95\xa7Request" + b"\xc0" * 5000, "Request cap"),
        # A version-1 peer (PROTOCOL.md section 6: only the receiver's own version decodes).
        "wrong_version": (good[:2] + b"\x01\x00" + good[4:], "unsupported protocol version 1"),
        "nan": (bytes(nan_frame), "NaN"),
        "wrong_type": (codec.encode(nan_state), "unexpected message type"),
    }


def test_each_class_of_bad_message_is_rejected_logged_and_answered(service: Service) -> None:
    bad = _bad_frames()
    with RequestClient(service.endpoints.request) as rc:
        for name, (data, word) in bad.items():
            r = rc.request_bytes(data, timeout_s=5.0)
            assert isinstance(r, ErrorReply) and r.code == "decode_error", name
            if name != "nan":  # a NaN RobotState is first of all not a Request here
                assert word in r.reason, (name, r.reason)
            assert isinstance(rc.request("status", timeout_s=5.0), ServiceStatus)
    with StateSender(service.endpoints.state, hwm=100) as tx:
        for _ in range(500):
            if tx.send_bytes(bad["nan"][0]):
                break
            time.sleep(0.01)
        for name in ("malformed", "truncated", "wrong_version"):
            assert tx.send_bytes(bad[name][0])
        for _ in range(100):
            st = service.status()
            if st.counters["state_rejected"] >= 4:
                break
            time.sleep(0.05)
    assert st.counters["state_rejected"] == 4 and st.counters["robot_states"] == 0
    assert st.counters["request_rejected"] == len(bad)
    log = service.log_path.read_text()
    for word in ("unsupported protocol version 1", "contains NaN", "Request cap",
                 "malformed msgpack"):
        assert word in log, word


def _mutations(rng: np.random.Generator, seeds: list[bytes], n: int) -> Iterator[bytes]:
    for i in range(n):
        if i % 3 == 0:  # purely random bytes, sometimes behind a valid preamble
            d = rng.bytes(int(rng.integers(0, 300)))
            yield (codec.MAGIC + struct.pack("<H", codec.PROTOCOL_VERSION) + d) if i % 2 else d
            continue
        d = bytearray(seeds[int(rng.integers(len(seeds)))])
        op = int(rng.integers(3))
        if op == 0:
            for j in rng.integers(0, len(d), size=int(rng.integers(1, 5))):
                d[j] = int(rng.integers(256))
        elif op == 1:
            d = d[: int(rng.integers(0, len(d)))]
        else:
            j = int(rng.integers(0, len(d)))
            d[j:j] = rng.bytes(int(rng.integers(1, 20)))
        yield bytes(d)


def test_fuzz_the_live_service_then_it_answers_status(service: Service) -> None:
    rng = np.random.default_rng(2024)
    T = np.eye(4)
    state = RobotState(Header(seq=1, stamp_ns=5), T, np.zeros(6), T, T)
    fs = FootholdSet(Header(), (ConvexFoothold.from_polygon(
        [[0, 0], [1, 0], [1, 1], [0, 1]], (0, 0, 1), 0.1, 1),))
    seeds = [codec.encode(m) for m in (
        state, fs, Request(Header()), Request(Header(), kind="latest_footholds"),
        PointCloudFrame(Header(), rng.normal(size=(10, 3)), T))]
    n_state, n_req = 8000, 2500
    e = service.endpoints
    ctx = zmq.Context()
    try:
        tx = StateSender(e.state, context=ctx, hwm=n_state)
        for _ in range(500):
            if tx.send(state):
                break
            time.sleep(0.01)
        for d in _mutations(rng, seeds, n_state):
            assert tx.send_bytes(d)
        req = RequestClient(e.request, context=ctx)
        replies = {"error": 0, "valid": 0}
        for d in _mutations(rng, seeds, n_req):
            r = req.request_bytes(d, timeout_s=5.0)
            replies["error" if isinstance(r, ErrorReply) else "valid"] += 1
        assert replies["error"] + replies["valid"] == n_req and replies["error"] > n_req // 2
        # Every state frame sent is accounted for as received or rejected.
        sent = tx.stats.sent
        for _ in range(200):
            st = service.status()
            c = st.counters
            if c["state_received"] + c["state_rejected"] == sent:
                break
            time.sleep(0.05)
        assert c["state_received"] + c["state_rejected"] == sent
        assert c["state_rejected"] > n_state // 2
        # Rejected requests got decode errors; the other error replies answered valid
        # requests (latest_footholds before any set, for example).
        assert n_req // 2 < c["request_rejected"] <= replies["error"]
        # Raw TCP garbage at every port (no ZMTP greeting). libzmq's ZMTP/1.0
        # fallback may read such bytes as messages: they must be rejected like the rest.
        for ep in (e.footholds, e.state, e.request):
            port = int(ep.rsplit(":", 1)[1])
            for _ in range(20):
                with socket.create_connection(("127.0.0.1", port), timeout=2) as s:
                    s.sendall(rng.bytes(int(rng.integers(1, 2000))))
        assert service.status().counters["robot_states"] >= 1
        assert service.proc.poll() is None
        assert isinstance(req.request("status", timeout_s=5.0), ServiceStatus)
    finally:
        ctx.destroy(linger=0)


def test_map_refuses_a_non_loopback_bind_without_keys() -> None:
    out = subprocess.run([PY, "-m", "mapping_service", "--bind", "tcp://0.0.0.0:5555",
                          "--duration-s", "1"], capture_output=True, text=True, timeout=60,
                         cwd=REPO, env=_env())
    assert out.returncode == 2
    assert "refusing to bind tcp://0.0.0.0:5555 without CurveZMQ keys" in out.stderr


@pytest.mark.slow
@pytest.mark.skipif(not zmq.has("curve"), reason="libzmq built without CURVE")
def test_curve_processes_admit_only_the_keyed_client(tmp_path: pathlib.Path) -> None:
    keys = tmp_path / "keys"
    allowed = tmp_path / "allowed"
    allowed.mkdir()
    gen = subprocess.run([PY, "-m", "footholds", "keygen", str(keys)], capture_output=True,
                         text=True, timeout=120, cwd=REPO, env=_env())
    assert gen.returncode == 0, gen.stderr
    (allowed / "client.key").write_bytes((keys / "client.key").read_bytes())
    port = free_base_port()
    svc = Service(port, "--curve-secret", str(keys / "server.key_secret"), "--curve-allow",
                  str(allowed), log_path=tmp_path / "svc.log")
    base = f"tcp://127.0.0.1:{port}"
    try:
        good = subprocess.run(
            [PY, "-m", "controller_client", "--connect", base, "--duration-s", "1", "--json",
             "--curve-secret", str(keys / "client.key_secret"),
             "--curve-server", str(keys / "server.key")],
            capture_output=True, text=True, timeout=60, cwd=REPO, env=_env())
        assert good.returncode == 0, good.stderr
        assert json.loads(good.stdout)["summary"]["sets_received"] > 0
        plain = subprocess.run(
            [PY, "-m", "controller_client", "--connect", base, "--duration-s", "1",
             "--wait-s", "2"], capture_output=True, text=True, timeout=60, cwd=REPO, env=_env())
        assert plain.returncode == 1
        assert "no answer" in plain.stderr
    finally:
        svc.close()


@pytest.mark.slow
def test_demo_command_prints_the_summary() -> None:
    out = subprocess.run([PY, "-m", "footholds", "demo", "--walk-only", "--duration-s", "2"],
                         capture_output=True, text=True, timeout=180, cwd=REPO, env=_env())
    assert out.returncode == 0, out.stdout + out.stderr
    for words in ("FootholdSets received", "footholds per set", "foothold heights seen (m): "
                  "0.000, 0.150", "latency state -> footholds (ms): p50"):
        assert words in out.stdout, out.stdout


def test_map_rejects_a_misspelled_config_section(tmp_path: pathlib.Path) -> None:
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("servce:\n  max_publish_rate_hz: 50.0\n")
    out = subprocess.run([PY, "-m", "mapping_service", "--config", str(cfg), "--duration-s", "1"],
                         capture_output=True, text=True, timeout=60, cwd=REPO, env=_env())
    assert out.returncode == 2
    assert "unknown section(s) ['servce']" in out.stderr
    cfg.write_text("truth_source:\n  window_half_m: 1.0\n")
    out = subprocess.run([PY, "-m", "mapping_service", "--config", str(cfg), "--duration-s", "1"],
                         capture_output=True, text=True, timeout=60, cwd=REPO, env=_env())
    assert out.returncode == 2 and "valid keys" in out.stderr


def test_map_realtime_priority_puts_the_loop_under_sched_fifo(tmp_path: pathlib.Path) -> None:
    s = Service(free_base_port(), "--source", "truth:flat", "--realtime-priority", "3",
                log_path=tmp_path / "svc.log")
    try:
        try:
            s.status(timeout_s=20.0)
        except RequestTimeout:
            # Not permitted here (no root, no CAP_SYS_NICE): a clear error, exit status 2.
            assert s.proc.wait(10) == 2
            assert "--realtime-priority 3: not permitted" in s.log_path.read_text()
            return
        # The main thread (tid = pid) and the sockets' I/O thread run under SCHED_FIFO 3.
        fifo = {}
        for task in pathlib.Path(f"/proc/{s.proc.pid}/task").iterdir():
            tid = int(task.name)
            fifo[(task / "comm").read_text().strip()] = (os.sched_getscheduler(tid),
                                                         os.sched_getparam(tid).sched_priority)
        assert os.sched_getscheduler(s.proc.pid) == os.SCHED_FIFO
        assert os.sched_getparam(s.proc.pid).sched_priority == 3
        io = [v for k, v in fifo.items() if k.startswith("ZMQbg/IO")]
        assert io and all(v == (os.SCHED_FIFO, 3) for v in io), fifo
    finally:
        s.close()


@pytest.mark.parametrize("value", ["-1", "100"])
def test_map_rejects_a_bad_realtime_priority(value: str) -> None:
    out = subprocess.run([PY, "-m", "mapping_service", "--source", "truth:flat",
                          "--realtime-priority", value, "--duration-s", "0.1"],
                         capture_output=True, text=True, timeout=60, cwd=REPO, env=_env())
    assert out.returncode == 2, out.stdout + out.stderr
    assert "--realtime-priority must be" in out.stderr
    assert "serving" not in out.stdout
