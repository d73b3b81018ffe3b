"""UDP backend: codec, malformed packets, sequence handling, watchdog, loopback process."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import time

import numpy as np
import pytest

from controller_client.fake_robot import FakeRobot
from controller_client.robot import RobotError
from controller_client.udp_backend import (
    FLAG_RESET,
    FLAG_WATCHDOG_TRIPPED,
    BridgeConfig,
    BridgeCore,
    UdpBridge,
    UdpRobot,
    decode_command,
    decode_state,
    encode_command,
    encode_state,
    seq_newer,
)
from foothold_api.errors import ConfigError, DecodeError

JOINTS = ("hip", "knee", "ankle")
CONTACTS = ("toe", "heel", "mid")


def test_command_round_trip_and_float32_precision() -> None:
    tau = np.array([1.25, -3.5, 1e-3])
    cmd = decode_command(encode_command(JOINTS, 42, 123456789, tau, FLAG_RESET), JOINTS)
    assert cmd.seq == 42 and cmd.stamp_ns == 123456789 and cmd.flags == FLAG_RESET
    np.testing.assert_allclose(cmd.torques, tau, rtol=1e-7)


def test_state_round_trip() -> None:
    rng = np.random.default_rng(3)
    robot = FakeRobot(JOINTS, CONTACTS)
    robot.q = rng.normal(size=3)
    robot.qd = rng.normal(size=3)
    s = robot.read_state()
    pkt = decode_state(encode_state(s, CONTACTS, 9, 5_000_000, 8, 0, np.array([1.0, 2, 3])),
                       JOINTS, CONTACTS)
    assert pkt.seq == 9 and pkt.ack_seq == 8
    np.testing.assert_array_equal(pkt.sample.joint_positions, robot.q)
    np.testing.assert_array_equal(pkt.sample.joint_velocities, robot.qd)
    assert pkt.sample.contacts == {"toe": True, "heel": False, "mid": True}
    assert pkt.sample.time_s == pytest.approx(5e-3)
    np.testing.assert_array_equal(pkt.sample.applied_torques, [1.0, 2.0, 3.0])


def _corruptions(good: bytes) -> list[tuple[str, bytes]]:
    flipped = bytearray(good)
    flipped[30] ^= 0x10
    bad_magic = b"ZZZZ" + good[4:]
    bad_version = good[:4] + bytes([99]) + good[5:]
    return [
        ("empty", b""),
        ("short", good[:10]),
        ("truncated", good[:-1]),
        ("extra", good + b"\0"),
        ("bit flip", bytes(flipped)),
        ("magic", bad_magic),
        ("version", bad_version),
    ]


@pytest.mark.parametrize("case", range(7))
def test_malformed_commands_rejected(case: int) -> None:
    good = encode_command(JOINTS, 1, 1, [1.0, 2.0, 3.0])
    name, data = _corruptions(good)[case]
    with pytest.raises(DecodeError):
        decode_command(data, JOINTS)
    core = BridgeCore(FakeRobot(JOINTS))
    assert not core.handle_command(data, 0.0), name
    assert core.rejected == 1


def test_layout_mismatch_and_nan_rejected() -> None:
    pkt = encode_command(JOINTS, 1, 1, [1.0, 2.0, 3.0])
    with pytest.raises(DecodeError, match="layout"):
        decode_command(pkt, ("hip", "knee", "toe"))
    with pytest.raises(DecodeError, match="joints"):
        decode_command(pkt, ("hip", "knee"))
    with pytest.raises(RobotError):
        encode_command(JOINTS, 1, 1, [1.0, np.nan, 3.0])
    # a NaN smuggled past the encoder (valid CRC) is still rejected by the decoder
    raw = bytearray(encode_command(JOINTS, 1, 1, [1.0, 2.0, 3.0]))
    raw[24:28] = np.float32(np.nan).tobytes()
    import zlib
    raw[-4:] = (zlib.crc32(bytes(raw[:-4])) & 0xFFFFFFFF).to_bytes(4, "little")
    with pytest.raises(DecodeError, match="NaN"):
        decode_command(bytes(raw), JOINTS)


def test_seq_newer_wraps() -> None:
    assert seq_newer(0, 2**32 - 1)
    assert seq_newer(10, 2**32 - 5)
    assert not seq_newer(2**32 - 5, 10)
    assert not seq_newer(7, 7)


def test_bridge_sequence_limits_and_watchdog() -> None:
    robot = FakeRobot(JOINTS, torque_limit_nm=10.0)
    core = BridgeCore(robot, BridgeConfig(watchdog_timeout_s=0.025))
    # before any command: zero torque
    np.testing.assert_array_equal(core.tick(0.0), 0.0)
    # a first command without the reset flag does not enable torque
    assert not core.handle_command(encode_command(JOINTS, 0, 0, [1.0, 1, 1]), 0.0)
    np.testing.assert_array_equal(core.tick(0.0), 0.0)
    assert core.handle_command(encode_command(JOINTS, 1, 0, [5.0, -20, 1], FLAG_RESET), 0.001)
    np.testing.assert_array_equal(core.tick(0.001), [5.0, -10.0, 1.0])  # clipped to 10 N m
    np.testing.assert_array_equal(robot.tau, [5.0, -10.0, 1.0])
    # a duplicate and an older packet are dropped; a newer one applies
    assert not core.handle_command(encode_command(JOINTS, 1, 0, [9.0, 9, 9]), 0.002)
    assert core.handle_command(encode_command(JOINTS, 3, 0, [2.0, 2, 2]), 0.003)
    assert not core.handle_command(encode_command(JOINTS, 2, 0, [7.0, 7, 7]), 0.004)
    assert core.dropped_stale == 2
    np.testing.assert_array_equal(core.tick(0.004), [2.0, 2.0, 2.0])
    # silence shorter than the timeout keeps the torque
    np.testing.assert_array_equal(core.tick(0.003 + 0.024), [2.0, 2.0, 2.0])
    # then the watchdog trips and commands zero
    np.testing.assert_array_equal(core.tick(0.003 + 0.026), 0.0)
    assert core.tripped and core.trips == 1
    np.testing.assert_array_equal(robot.tau, 0.0)
    # latched: a fresh command without reset is ignored, with reset re-enables
    assert not core.handle_command(encode_command(JOINTS, 4, 0, [1.0, 1, 1]), 0.05)
    np.testing.assert_array_equal(core.tick(0.05), 0.0)
    assert core.handle_command(encode_command(JOINTS, 5, 0, [1.0, 1, 1], FLAG_RESET), 0.051)
    np.testing.assert_array_equal(core.tick(0.051), [1.0, 1.0, 1.0])


def test_bridge_config_validation() -> None:
    with pytest.raises(ConfigError):
        BridgeConfig(watchdog_timeout_s=0.0)
    with pytest.raises(ConfigError):
        BridgeCore(FakeRobot(JOINTS), BridgeConfig(torque_limits_nm=(1.0, 2.0)))


def test_in_process_loopback_socket() -> None:
    robot = FakeRobot(JOINTS, CONTACTS)
    bridge = UdpBridge(BridgeCore(robot))
    client = UdpRobot(JOINTS, CONTACTS, bridge.address, timeout_s=0.2)
    try:
        client.send_torques({"knee": 3.0})
        for _ in range(200):  # bounded: the datagram is on loopback
            if bridge.poll(0.0):
                break
            time.sleep(0.001)
        bridge.core.tick(0.0)
        robot.step(10)
        bridge.publish(robot.read_state(), 10_000_000)
        s = client.read_state()
        np.testing.assert_array_equal(s.applied_torques, [0.0, 3.0, 0.0])
        assert s.qd("knee") > 0 and s.qd("hip") == 0
        assert s.in_contact("toe") and not s.in_contact("heel")
        with pytest.raises(RobotError):
            client.send_torques({"elbow": 1.0})
    finally:
        client.close()
        bridge.close()


@pytest.mark.timeout(30)
def test_fake_robot_process_watchdog() -> None:
    """A separate process: torques apply while commands flow and drop to zero when they stop."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "controller_client.fake_robot", "--joints", ",".join(JOINTS),
         "--contacts", ",".join(CONTACTS), "--duration-s", "5", "--watchdog-s", "0.25"],
        stdout=subprocess.PIPE, text=True)
    stack = contextlib.ExitStack()
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("PORT ")
        port = int(line.split()[1])
        client = UdpRobot(JOINTS, CONTACTS, ("127.0.0.1", port), timeout_s=0.5)
        stack.callback(client.close)  # closed even when an assertion fails
        s = None
        for _ in range(300):  # ~0.3 s of commands at ~1 kHz
            client.send_torques({"hip": 2.0, "ankle": -1.0})
            time.sleep(0.001)
        for _ in range(50):
            s = client.read_state()
            if s.applied_torques is not None and s.applied_torques[0] == 2.0:
                break
            client.send_torques({"hip": 2.0, "ankle": -1.0})
        assert s is not None
        np.testing.assert_array_equal(s.applied_torques, [2.0, 0.0, -1.0])
        assert s.qd("hip") > 0 and s.qd("ankle") < 0
        # Silence: 6x the watchdog timeout (0.25 s, long enough that a busy CI
        # machine descheduling this process does not trip it while commands flow).
        time.sleep(1.5)
        tripped = None
        for _ in range(50):
            client.read_state()
            pkt = client.last_packet
            assert pkt is not None
            if pkt.flags & FLAG_WATCHDOG_TRIPPED:
                tripped = pkt
                break
            time.sleep(0.005)
        assert tripped is not None
        np.testing.assert_array_equal(tripped.sample.applied_torques, 0.0)
    finally:
        stack.close()
        out, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0
    assert "trips=1" in out
