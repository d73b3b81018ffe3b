"""Hardware backend: joint torques and robot state over UDP to a robot-side bridge.

The packet format is the project's own and is specified in
``docs/udp_protocol.md``. This module holds

* the byte codec (:func:`encode_command`, :func:`decode_command`,
  :func:`encode_state`, :func:`decode_state`), which never touches a socket;
* :class:`BridgeCore`, the robot-side logic (sequence handling, torque
  limits, the watchdog that commands zero torque when commands stop), pure
  and driven by the time passed in;
* :class:`UdpBridge`, a thin socket adapter around :class:`BridgeCore`;
* :class:`UdpRobot`, the controller-side :class:`~controller_client.robot.Robot`.

Examples
--------
>>> names = ("hip", "knee")
>>> pkt = encode_command(names, seq=7, stamp_ns=1000, torques=[1.5, -2.0])
>>> cmd = decode_command(pkt, names)
>>> cmd.seq, cmd.torques.tolist()
(7, [1.5, -2.0])
"""

from __future__ import annotations

import logging
import socket
import struct
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from controller_client.robot import Robot, RobotError, RobotSample, torque_vector
from foothold_api.config import check_positive
from foothold_api.errors import ConfigError, DecodeError

__all__ = [
    "PROTOCOL_VERSION",
    "FLAG_RESET",
    "FLAG_WATCHDOG_TRIPPED",
    "FLAG_TORQUE_ENABLED",
    "CommandPacket",
    "StatePacket",
    "BridgeConfig",
    "BridgeCore",
    "UdpBridge",
    "UdpRobot",
    "RobotTimeout",
    "layout_id",
    "encode_command",
    "decode_command",
    "encode_state",
    "decode_state",
    "seq_newer",
]

logger = logging.getLogger(__name__)

PROTOCOL_VERSION = 1
MAGIC_COMMAND = b"FHTQ"
MAGIC_STATE = b"FHST"
#: Command flag: clear a latched watchdog trip.
FLAG_RESET = 0x01
#: State flag: the watchdog has tripped and the bridge commands zero torque.
FLAG_WATCHDOG_TRIPPED = 0x01
#: State flag: the bridge is applying the commanded torques.
FLAG_TORQUE_ENABLED = 0x02
#: Hard cap on joints per packet (keeps every packet far under one MTU).
MAX_JOINTS = 32
MAX_CONTACTS = 32

_CMD_HEAD = struct.Struct("<4sBBHIIQ")  # magic, version, flags, n, layout, seq, stamp_ns
_STATE_HEAD = struct.Struct("<4sBBHIIQII")  # ... + ack_seq, contact bitmask
_CRC = struct.Struct("<I")
_U32 = 1 << 32


class RobotTimeout(RobotError):
    """No valid state packet arrived within the timeout."""


def layout_id(joint_names: Sequence[str], contact_names: Sequence[str] = ()) -> int:
    """CRC32 of the joint and contact name lists; both ends must agree on it."""
    text = ",".join(joint_names) + ";" + ",".join(contact_names)
    return zlib.crc32(text.encode("utf-8")) & 0xFFFFFFFF


def seq_newer(seq: int, last: int) -> bool:
    """Whether u32 sequence number ``seq`` is newer than ``last`` (serial-number arithmetic).

    >>> seq_newer(1, 0), seq_newer(0, 1), seq_newer(0, 2**32 - 1), seq_newer(5, 5)
    (True, False, True, False)
    """
    d = (seq - last) % _U32
    return 0 < d < (1 << 31)


def _with_crc(body: bytes) -> bytes:
    return body + _CRC.pack(zlib.crc32(body) & 0xFFFFFFFF)


def _check_frame(data: bytes, magic: bytes, head: struct.Struct, per_joint: int,
                 fixed: int, n_expected: int) -> tuple:
    if len(data) < head.size + _CRC.size:
        raise DecodeError(f"packet too short: {len(data)} bytes")
    fields = head.unpack_from(data, 0)
    if fields[0] != magic:
        raise DecodeError(f"bad magic {fields[0]!r}, expected {magic!r}")
    if fields[1] != PROTOCOL_VERSION:
        raise DecodeError(f"protocol version {fields[1]}, expected {PROTOCOL_VERSION}")
    n = fields[3]
    if n != n_expected:
        raise DecodeError(f"packet has {n} joints, expected {n_expected}")
    want = head.size + fixed + per_joint * n + _CRC.size
    if len(data) != want:
        raise DecodeError(f"packet length {len(data)}, expected {want} for {n} joints")
    (crc,) = _CRC.unpack_from(data, len(data) - _CRC.size)
    if crc != zlib.crc32(data[: -_CRC.size]) & 0xFFFFFFFF:
        raise DecodeError("CRC mismatch")
    return fields


@dataclass(frozen=True)
class CommandPacket:
    """A decoded torque command (controller -> bridge)."""

    seq: int
    stamp_ns: int
    flags: int
    torques: np.ndarray


def encode_command(joint_names: Sequence[str], seq: int, stamp_ns: int,
                   torques: Sequence[float] | np.ndarray, flags: int = 0,
                   contact_names: Sequence[str] = ()) -> bytes:
    """Bytes of a torque command; ``torques`` (n,) in ``joint_names`` order, N m.

    Raises
    ------
    RobotError
        On a wrong length or non-finite torques.
    """
    tau = np.asarray(torques, dtype=np.float64)
    n = len(joint_names)
    if tau.shape != (n,) or n > MAX_JOINTS:
        raise RobotError(f"torques: expected shape ({n},) with n <= {MAX_JOINTS}, got {tau.shape}")
    if not np.all(np.isfinite(tau)):
        raise RobotError("torques: NaN or inf")
    head = _CMD_HEAD.pack(MAGIC_COMMAND, PROTOCOL_VERSION, flags & 0xFF, n,
                          layout_id(joint_names, contact_names), seq % _U32,
                          int(stamp_ns) % (1 << 64))
    return _with_crc(head + tau.astype("<f4").tobytes())


def decode_command(data: bytes, joint_names: Sequence[str],
                   contact_names: Sequence[str] = ()) -> CommandPacket:
    """Validate and decode a command packet.

    Raises
    ------
    DecodeError
        On a short or long packet, bad magic, version, layout, CRC or NaN.
    """
    f = _check_frame(data, MAGIC_COMMAND, _CMD_HEAD, 4, 0, len(joint_names))
    if f[4] != layout_id(joint_names, contact_names):
        raise DecodeError("joint layout id mismatch: the two ends disagree on the joint names")
    tau = np.frombuffer(data, dtype="<f4", count=f[3], offset=_CMD_HEAD.size).astype(np.float64)
    if not np.all(np.isfinite(tau)):
        raise DecodeError("command contains NaN or inf torques")
    return CommandPacket(seq=f[5], stamp_ns=f[6], flags=f[2], torques=tau)


@dataclass(frozen=True)
class StatePacket:
    """A decoded state report (bridge -> controller)."""

    seq: int
    stamp_ns: int
    flags: int
    ack_seq: int
    sample: RobotSample


def encode_state(sample: RobotSample, contact_names: Sequence[str], seq: int,
                 stamp_ns: int, ack_seq: int, flags: int,
                 applied_torques: np.ndarray) -> bytes:
    """Bytes of a state packet for ``sample`` (time is carried as ``stamp_ns``)."""
    n = len(sample.joint_names)
    if n > MAX_JOINTS or len(contact_names) > MAX_CONTACTS:
        raise RobotError(f"at most {MAX_JOINTS} joints and {MAX_CONTACTS} contacts")
    mask = 0
    for i, c in enumerate(contact_names):
        if sample.in_contact(c):
            mask |= 1 << i
    head = _STATE_HEAD.pack(MAGIC_STATE, PROTOCOL_VERSION, flags & 0xFF, n,
                            layout_id(sample.joint_names, contact_names), seq % _U32,
                            int(stamp_ns) % (1 << 64), ack_seq % _U32, mask)
    base = np.concatenate([sample.base_position, sample.base_quat_wxyz,
                           sample.base_linear_velocity, sample.base_angular_velocity])
    body = (base.astype("<f8").tobytes() + sample.joint_positions.astype("<f8").tobytes()
            + sample.joint_velocities.astype("<f8").tobytes()
            + np.asarray(applied_torques, dtype="<f4").tobytes())
    return _with_crc(head + body)


def decode_state(data: bytes, joint_names: Sequence[str],
                 contact_names: Sequence[str]) -> StatePacket:
    """Validate and decode a state packet.

    Raises
    ------
    DecodeError
        On any malformed field (length, magic, version, layout, CRC, NaN).
    """
    n = len(joint_names)
    f = _check_frame(data, MAGIC_STATE, _STATE_HEAD, 8 + 8 + 4, 13 * 8, n)
    if f[4] != layout_id(joint_names, contact_names):
        raise DecodeError("joint layout id mismatch: the two ends disagree on the joint names")
    off = _STATE_HEAD.size
    base = np.frombuffer(data, "<f8", 13, off)
    q = np.frombuffer(data, "<f8", n, off + 13 * 8)
    qd = np.frombuffer(data, "<f8", n, off + 13 * 8 + 8 * n)
    tau = np.frombuffer(data, "<f4", n, off + 13 * 8 + 16 * n).astype(np.float64)
    if not (np.all(np.isfinite(base)) and np.all(np.isfinite(q)) and np.all(np.isfinite(qd))
            and np.all(np.isfinite(tau))):
        raise DecodeError("state contains NaN or inf")
    mask = f[8]
    try:
        sample = RobotSample(
            time_s=f[6] * 1e-9, base_position=base[0:3], base_quat_wxyz=base[3:7],
            base_linear_velocity=base[7:10], base_angular_velocity=base[10:13],
            joint_names=tuple(joint_names), joint_positions=q, joint_velocities=qd,
            contacts={c: bool(mask >> i & 1) for i, c in enumerate(contact_names)},
            applied_torques=tau)
    except RobotError as exc:
        raise DecodeError(f"state packet: {exc}") from exc
    return StatePacket(seq=f[5], stamp_ns=f[6], flags=f[2], ack_seq=f[7], sample=sample)


@dataclass(frozen=True)
class BridgeConfig:
    """Robot-side bridge settings.

    Parameters
    ----------
    watchdog_timeout_s : float
        With no valid command for this long the bridge commands zero torque
        and latches the trip until a command with ``FLAG_RESET`` arrives.
        25 ms is 25 missed packets at the 1 kHz control rate: long enough to
        ride out scheduler jitter, short next to a fall (~0.3 s).
    torque_limits_nm : tuple of float or None
        Per-joint symmetric limits applied on the robot side (None: the
        robot's own :meth:`Robot.torque_limits`).
    """

    watchdog_timeout_s: float = 0.025
    torque_limits_nm: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        check_positive("BridgeConfig", "watchdog_timeout_s", self.watchdog_timeout_s)
        if self.torque_limits_nm is not None:
            for v in self.torque_limits_nm:
                if not (v > 0):
                    raise ConfigError("BridgeConfig.torque_limits_nm: every limit must be > 0")


class BridgeCore:
    """The robot-side bridge logic, free of sockets and clocks.

    Parameters
    ----------
    robot : Robot
        The robot the bridge drives (hardware driver or fake).
    config : BridgeConfig

    Notes
    -----
    Commands are applied only when their sequence number is newer than the
    last applied one (duplicates and reordered packets are dropped), so a
    late packet never overrides a newer command. Until the first command and
    after a watchdog trip the bridge commands zero torque.
    """

    def __init__(self, robot: Robot, config: BridgeConfig | None = None) -> None:
        self.robot = robot
        self.config = config or BridgeConfig()
        names = robot.joint_names
        if self.config.torque_limits_nm is not None:
            if len(self.config.torque_limits_nm) != len(names):
                raise ConfigError(
                    f"BridgeConfig.torque_limits_nm: {len(self.config.torque_limits_nm)} "
                    f"limits for {len(names)} joints")
            self._limits = np.array(self.config.torque_limits_nm, dtype=np.float64)
        else:
            lim = robot.torque_limits()
            self._limits = np.array([lim[n] for n in names], dtype=np.float64)
        self._last_seq: int | None = None
        self._last_cmd_time_s: float | None = None
        self._torques = np.zeros(len(names))
        self.tripped = True  # no command yet: zero torque, reset needed
        self.rejected = 0
        self.dropped_stale = 0
        self.trips = 0
        self._state_seq = 0

    @property
    def applied_torques(self) -> np.ndarray:
        """(n,) torques the bridge is applying now (zero when tripped), N m."""
        return np.zeros_like(self._torques) if self.tripped else self._torques.copy()

    @property
    def last_seq(self) -> int | None:
        """Sequence number of the last applied command."""
        return self._last_seq

    def handle_command(self, data: bytes, now_s: float) -> bool:
        """Process one datagram received at ``now_s``; returns whether it was applied."""
        try:
            cmd = decode_command(data, self.robot.joint_names, self.robot.contact_names)
        except DecodeError as exc:
            self.rejected += 1
            logger.warning("bridge: rejected command: %s", exc)
            return False
        if self._last_seq is not None and not seq_newer(cmd.seq, self._last_seq):
            self.dropped_stale += 1
            logger.debug("bridge: dropped command seq %d (last %d)", cmd.seq, self._last_seq)
            return False
        if self.tripped and not cmd.flags & FLAG_RESET:
            logger.debug("bridge: ignoring command seq %d while tripped (no reset flag)", cmd.seq)
            self._last_seq = cmd.seq
            return False
        self.tripped = False
        self._last_seq = cmd.seq
        self._last_cmd_time_s = now_s
        self._torques = np.clip(cmd.torques, -self._limits, self._limits)
        return True

    def tick(self, now_s: float) -> np.ndarray:
        """Run the watchdog at ``now_s``, send the torques to the robot, return them."""
        if (not self.tripped and self._last_cmd_time_s is not None
                and now_s - self._last_cmd_time_s > self.config.watchdog_timeout_s):
            self.tripped = True
            self.trips += 1
            logger.warning("bridge: watchdog tripped after %.3f s without commands",
                           now_s - self._last_cmd_time_s)
        tau = self.applied_torques
        self.robot.send_torques(dict(zip(self.robot.joint_names, tau.tolist(), strict=True)))
        return tau

    def state_packet(self, sample: RobotSample, stamp_ns: int) -> bytes:
        """The state packet to send back for ``sample``."""
        flags = FLAG_WATCHDOG_TRIPPED if self.tripped else FLAG_TORQUE_ENABLED
        pkt = encode_state(sample, self.robot.contact_names, self._state_seq, stamp_ns,
                           self._last_seq or 0, flags, self.applied_torques)
        self._state_seq += 1
        return pkt


class UdpBridge:
    """Socket adapter of :class:`BridgeCore`: receives commands, sends state.

    The controller's address is learnt from the latest applied command.
    """

    def __init__(self, core: BridgeCore, host: str = "127.0.0.1", port: int = 0) -> None:
        self.core = core
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.peer: tuple[str, int] | None = None

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the bridge listens on."""
        host, port = self.sock.getsockname()[:2]
        return str(host), int(port)

    def poll(self, now_s: float, max_packets: int = 64) -> int:
        """Handle pending datagrams (at most ``max_packets``); returns how many were applied."""
        applied = 0
        for _ in range(max_packets):
            try:
                data, addr = self.sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                break
            if self.core.handle_command(data, now_s):
                applied += 1
                self.peer = addr
        return applied

    def publish(self, sample: RobotSample, stamp_ns: int) -> None:
        """Send a state packet to the controller (if one has been heard from)."""
        if self.peer is not None:
            self.sock.sendto(self.core.state_packet(sample, stamp_ns), self.peer)

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()


class UdpRobot(Robot):
    """The controller-side robot backend talking to a :class:`UdpBridge`.

    Parameters
    ----------
    joint_names, contact_names : sequence of str
        Must match the bridge's (checked through the layout id in every packet).
    bridge_address : (host, port)
    clock_ns : callable
        Monotonic clock for command stamps, integer ns (injectable for tests).
    timeout_s : float
        How long :meth:`read_state` waits for a first or newer state packet.
    """

    def __init__(self, joint_names: Sequence[str], contact_names: Sequence[str],
                 bridge_address: tuple[str, int], *, local_host: str = "127.0.0.1",
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 timeout_s: float = 0.1) -> None:
        self._joints = tuple(joint_names)
        self._contacts = tuple(contact_names)
        self._addr = bridge_address
        self._clock = clock_ns
        self._timeout_s = timeout_s
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((local_host, 0))
        self._seq = 0
        self._reset_pending = True
        self._last_state: StatePacket | None = None
        self.rejected = 0

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._joints

    @property
    def contact_names(self) -> tuple[str, ...]:
        return self._contacts

    @property
    def last_packet(self) -> StatePacket | None:
        """The newest valid state packet (flags tell whether the watchdog tripped)."""
        return self._last_state

    def reset_watchdog(self) -> None:
        """Set the reset flag on the next command so a tripped bridge re-enables torque."""
        self._reset_pending = True

    def send_torques(self, torques: Mapping[str, float]) -> None:
        tau = torque_vector(self._joints, torques)
        flags = FLAG_RESET if self._reset_pending else 0
        self.sock.sendto(encode_command(self._joints, self._seq, self._clock(), tau, flags,
                                        self._contacts), self._addr)
        self._seq = (self._seq + 1) % _U32
        self._reset_pending = False

    def _drain(self) -> bool:
        got = False
        while True:
            try:
                data = self.sock.recv(4096)
            except (BlockingIOError, InterruptedError):
                return got
            try:
                pkt = decode_state(data, self._joints, self._contacts)
            except DecodeError as exc:
                self.rejected += 1
                logger.warning("udp robot: rejected state packet: %s", exc)
                continue
            if self._last_state is None or seq_newer(pkt.seq, self._last_state.seq):
                self._last_state = pkt
                got = True

    def read_state(self) -> RobotSample:
        """The newest state; waits up to ``timeout_s`` for one newer than the last read.

        Raises
        ------
        RobotTimeout
            When no state packet has ever arrived within the timeout.
        """
        self.sock.setblocking(False)
        if not self._drain():
            self.sock.settimeout(self._timeout_s)
            try:
                data = self.sock.recv(4096)
                self.sock.setblocking(False)
                try:
                    pkt = decode_state(data, self._joints, self._contacts)
                    if self._last_state is None or seq_newer(pkt.seq, self._last_state.seq):
                        self._last_state = pkt
                except DecodeError as exc:
                    self.rejected += 1
                    logger.warning("udp robot: rejected state packet: %s", exc)
                self._drain()
            except TimeoutError:
                self.sock.setblocking(False)
        if self._last_state is None:
            raise RobotTimeout(f"no state from the bridge at {self._addr} in {self._timeout_s} s")
        return self._last_state.sample

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()

