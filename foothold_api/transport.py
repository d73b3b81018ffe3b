"""ZeroMQ transports of the foothold protocol: thin wrappers around the codec.

Three channels connect the mapping service (which binds) and its clients
(which connect), each carrying single-frame messages of ``codec``:

========================  ==================  ======================  ==================
channel                   service side         client side             messages
========================  ==================  ======================  ==================
footholds                 FootholdPublisher    FootholdSubscriber      FootholdSet
state                     StateReceiver        StateSender             RobotState,
                                                                       PointCloudFrame
request / reply           RequestServer        RequestClient           Request ->
                                                                       ServiceStatus,
                                                                       FootholdSet,
                                                                       ErrorReply
========================  ==================  ======================  ==================

Security: binding is allowed without keys only on loopback (``127.0.0.0/8``,
``localhost``, ``::1``), ``ipc://`` and ``inproc://``. Any other address
needs :class:`CurveServerKeys`; a ZAP authenticator then admits only the
listed client public keys, so an unauthenticated peer gets nothing.

Bad frames are never fatal: they are logged with the decoder's reason,
counted in ``stats`` and, on the request socket, answered with an
``ErrorReply``. Every queue is bounded (``hwm``); senders never block.

Examples
--------
>>> import zmq
>>> ctx = zmq.Context()
>>> pub = FootholdPublisher("tcp://127.0.0.1:0", context=ctx)
>>> pub.endpoint.startswith("tcp://127.0.0.1:")
True
>>> FootholdPublisher("tcp://0.0.0.0:5555", context=ctx)  # doctest: +ELLIPSIS
Traceback (most recent call last):
...
foothold_api.errors.TransportError: refusing to bind tcp://0.0.0.0:5555 without CurveZMQ keys: ...
>>> pub.close(); ctx.term()
"""

from __future__ import annotations

import ipaddress
import logging
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

import zmq
import zmq.auth.thread

from foothold_api import codec
from foothold_api.errors import DecodeError, MessageError, TransportError
from foothold_api.messages import (
    ErrorReply,
    FootholdSet,
    Header,
    Message,
    PointCloudFrame,
    Request,
    RobotState,
)

__all__ = [
    "CurveServerKeys",
    "CurveClientKeys",
    "ChannelStats",
    "RequestTimeout",
    "is_local_endpoint",
    "FootholdPublisher",
    "FootholdSubscriber",
    "StateSender",
    "StateReceiver",
    "RequestServer",
    "RequestClient",
    "DEFAULT_HWM",
    "ChannelEndpoints",
    "free_base_port",
]

log = logging.getLogger(__name__)

#: Default high-water mark (messages queued per socket and peer before dropping).
DEFAULT_HWM = 100
#: Longest wait one receive takes (RCVTIMEO is a C int of milliseconds: about 24.8 days).
_MAX_RCVTIMEO_MS = 2**31 - 1
#: Rejections logged at WARNING before only every 1000th is (the rest at DEBUG).
_LOG_FIRST_REJECTS = 20


class RequestTimeout(TransportError):
    """No reply arrived in time (the request socket has been reset)."""


#: The FootholdSet last encoded by a transport of this process: (set, its
#: ``stage_latency_s`` when encoded, its frame). See :func:`_encode_set`.
_last_set: tuple[FootholdSet, dict[str, float], bytes] | None = None


def _encode_set(fs: FootholdSet) -> bytes:
    """``codec.encode(fs)``, reusing the frame when ``fs`` is the set last encoded here.

    The service publishes each set once and answers ``latest_footholds`` with
    that same object until the next one (``mapping_service.service``), so
    the publisher's frame serves every request in between. A hit needs the
    very object (``is``, held by this cache so its id cannot be reused) with
    an equal ``stage_latency_s``, the one mutable field (a dict); every other
    part of a message is immutable (frozen dataclasses, tuples, read-only
    arrays), so the frame is the one ``codec.encode`` would make again.
    """
    global _last_set
    last = _last_set
    if last is not None and last[0] is fs and last[1] == fs.stage_latency_s:
        return last[2]
    data = codec.encode(fs)
    _last_set = (fs, dict(fs.stage_latency_s), data)
    return data


@dataclass(frozen=True)
class CurveServerKeys:
    """CurveZMQ keys of a binding (server) socket.

    Parameters
    ----------
    public_key, secret_key : bytes
        The server's Z85-encoded key pair (40 bytes each), e.g. from
        ``zmq.curve_keypair()`` or ``zmq.auth.load_certificate``.
    allowed_client_keys : collection of bytes
        Z85-encoded public keys of the clients admitted; everyone else is
        refused by the ZAP handler. Must not be empty.
    """

    public_key: bytes
    secret_key: bytes
    allowed_client_keys: frozenset[bytes] = field(default_factory=frozenset)

    def __post_init__(self) -> None:
        _check_key("CurveServerKeys.public_key", self.public_key)
        _check_key("CurveServerKeys.secret_key", self.secret_key)
        keys = frozenset(self.allowed_client_keys)
        if not keys:
            raise TransportError(
                "CurveServerKeys.allowed_client_keys: give at least one client key"
            )
        for k in keys:
            _check_key("CurveServerKeys.allowed_client_keys[...]", k)
        object.__setattr__(self, "allowed_client_keys", keys)


@dataclass(frozen=True)
class CurveClientKeys:
    """CurveZMQ keys of a connecting (client) socket.

    Parameters
    ----------
    public_key, secret_key : bytes
        The client's Z85-encoded key pair.
    server_public_key : bytes
        The Z85-encoded public key of the server it connects to.
    """

    public_key: bytes
    secret_key: bytes
    server_public_key: bytes

    def __post_init__(self) -> None:
        for name in ("public_key", "secret_key", "server_public_key"):
            _check_key(f"CurveClientKeys.{name}", getattr(self, name))


def _check_key(name: str, key: Any) -> None:
    if not isinstance(key, bytes) or len(key) != 40:
        raise TransportError(f"{name}: expected a 40-byte Z85-encoded CurveZMQ key")


@dataclass
class ChannelStats:
    """Counters of one socket wrapper (read them; the wrapper updates them)."""

    sent: int = 0
    received: int = 0
    rejected: int = 0
    dropped: int = 0
    timeouts: int = 0
    last_reject_reason: str = ""

    def as_dict(self, prefix: str) -> dict[str, int]:
        """Integer counters keyed ``<prefix>_<name>``."""
        return {f"{prefix}_{k}": getattr(self, k)
                for k in ("sent", "received", "rejected", "dropped", "timeouts")}


def is_local_endpoint(endpoint: str) -> bool:
    """Whether ``endpoint`` is reachable only from this machine.

    ``ipc://`` and ``inproc://`` are local; ``tcp://`` is local when its host
    is ``localhost`` or a loopback IP address. Interface names, wildcards and
    other hostnames count as remote.
    """
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    if not endpoint.startswith("tcp://"):
        return False
    host = urlsplit(endpoint).hostname
    if host is None:
        return False
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class ChannelEndpoints:
    """The three endpoints of one service.

    By convention (``PROTOCOL.md``, "Channels") a service at base
    ``tcp://HOST:PORT`` serves footholds on ``PORT``, receives state on
    ``PORT + 1`` and answers requests on ``PORT + 2``.

    Examples
    --------
    >>> ChannelEndpoints.from_base("tcp://127.0.0.1:5555").request
    'tcp://127.0.0.1:5557'
    """

    footholds: str
    state: str
    request: str

    @classmethod
    def from_base(cls, base: str) -> ChannelEndpoints:
        """Endpoints from ``tcp://HOST:PORT`` (ports PORT, PORT+1, PORT+2).

        ``PORT`` 0 gives three independent random ports (bind side only).
        """
        parts = urlsplit(base)
        try:
            port = parts.port
        except ValueError as exc:
            raise TransportError(f"base endpoint {base!r}: {exc}") from None
        if parts.scheme != "tcp" or parts.hostname is None or port is None:
            raise TransportError(f"base endpoint {base!r}: expected tcp://HOST:PORT")
        if port != 0 and port + 2 > 65535:
            raise TransportError(f"base endpoint {base!r}: PORT + 2 must be <= 65535")
        host = parts.netloc.rsplit(":", 1)[0]
        if port == 0:
            return cls(*(f"tcp://{host}:0" for _ in range(3)))
        return cls(f"tcp://{host}:{port}", f"tcp://{host}:{port + 1}", f"tcp://{host}:{port + 2}")


def free_base_port(host: str = "127.0.0.1", n: int = 3, attempts: int = 200,
                   seed: int | None = None) -> int:
    """A port ``p`` such that ``p .. p + n - 1`` are free on ``host`` right now.

    Another process may still take them before they are bound; callers that
    cannot tolerate that race bind port 0 instead.
    """
    import random
    import socket

    rng = random.Random(seed)
    for _ in range(attempts):
        base = rng.randrange(20000, 60000 - n)
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                socks.append(s)
                s.bind((host, base + i))
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
        return base
    raise TransportError(f"no {n} consecutive free ports found on {host}")


def _bind_address(endpoint: str) -> str:
    """ZeroMQ bind address: a ``tcp://host:0`` port becomes a random free port."""
    if endpoint.startswith("tcp://") and endpoint.endswith(":0"):
        return endpoint[:-2] + ":*"
    return endpoint


class _CurveZap:
    """A ZAP handler (one thread per context) admitting a fixed set of client keys."""

    def __init__(self, context: zmq.Context[Any], allowed: frozenset[bytes]) -> None:
        self._allowed = allowed
        self._auth = zmq.auth.thread.ThreadAuthenticator(context, log=log.getChild("zap"))
        self._auth.start()
        self._auth.configure_curve_callback(domain="*", credentials_provider=self)

    def callback(self, domain: str, key: bytes) -> bool:
        ok = key in self._allowed
        if not ok:
            log.warning("refused a CurveZMQ client with an unknown key %r", key)
        return ok

    def stop(self) -> None:
        self._auth.stop()


class _Endpoint:
    """Shared set-up of every wrapper: context, socket options, security, close."""

    def __init__(
        self,
        socket_type: int,
        endpoint: str,
        *,
        bind: bool,
        context: zmq.Context[Any] | None,
        hwm: int,
        server_keys: CurveServerKeys | None = None,
        client_keys: CurveClientKeys | None = None,
    ) -> None:
        if not isinstance(endpoint, str) or "://" not in endpoint:
            raise TransportError(f"endpoint {endpoint!r}: expected 'tcp://host:port', 'ipc://...'")
        if hwm < 1:
            raise TransportError(f"hwm must be >= 1, got {hwm}")
        if bind and server_keys is None and not is_local_endpoint(endpoint):
            raise TransportError(
                f"refusing to bind {endpoint} without CurveZMQ keys: only loopback "
                "(127.0.0.1, localhost, ::1), ipc:// and inproc:// may be served unencrypted; "
                "pass server keys (CurveServerKeys) or bind tcp://127.0.0.1"
            )
        if bind and client_keys is not None:
            raise TransportError("a binding socket takes server keys, not client keys")
        if not bind and server_keys is not None:
            raise TransportError("a connecting socket takes client keys, not server keys")
        self._socket_type = socket_type
        self._target = endpoint
        self._bind = bind
        self._hwm = hwm
        self._server_keys = server_keys
        self._client_keys = client_keys
        self._zap: _CurveZap | None = None
        # A ZAP handler serves a whole context, so a secured socket gets its own context.
        self._own_context = context is None or server_keys is not None
        self._ctx: zmq.Context[Any] = zmq.Context() if self._own_context else context  # type: ignore[assignment]
        self.stats = ChannelStats()
        self.endpoint = ""
        self._sock: zmq.Socket[Any] | None = None
        try:
            if server_keys is not None:
                self._zap = _CurveZap(self._ctx, server_keys.allowed_client_keys)
            self._open()
        except Exception:
            self.close()
            raise

    def _configure(self, sock: zmq.Socket[Any]) -> None:
        """Per-type options set before bind/connect (override)."""

    def _open(self) -> None:
        sock = self._ctx.socket(self._socket_type)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.SNDHWM, self._hwm)
        sock.setsockopt(zmq.RCVHWM, self._hwm)
        sock.setsockopt(zmq.MAXMSGSIZE, codec.MAX_MESSAGE_BYTES)
        if self._server_keys is not None:
            sock.curve_server = True
            sock.curve_secretkey = self._server_keys.secret_key
            sock.curve_publickey = self._server_keys.public_key
        if self._client_keys is not None:
            sock.curve_serverkey = self._client_keys.server_public_key
            sock.curve_publickey = self._client_keys.public_key
            sock.curve_secretkey = self._client_keys.secret_key
        self._configure(sock)
        self._rcvtimeo_ms = -1  # ZeroMQ's default: block
        try:
            if self._bind:
                sock.bind(_bind_address(self._target))
                self.endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
            else:
                sock.connect(self._target)
                self.endpoint = self._target
        except zmq.ZMQError as exc:
            sock.close(0)
            verb = "bind" if self._bind else "connect"
            raise TransportError(f"cannot {verb} {self._target}: {exc}") from exc
        self._sock = sock

    @property
    def socket(self) -> zmq.Socket[Any]:
        """The underlying socket (for polling)."""
        if self._sock is None:
            raise TransportError(f"{type(self).__name__} on {self._target} is closed")
        return self._sock

    def _reject(self, reason: str, nbytes: int) -> None:
        self.stats.rejected += 1
        self.stats.last_reject_reason = reason
        n = self.stats.rejected
        # A flood of bad frames must not flood the log: the first few, then every 1000th.
        level = logging.WARNING if n <= _LOG_FIRST_REJECTS or n % 1000 == 0 else logging.DEBUG
        log.log(level, "%s on %s: rejected a %d-byte message (%d rejected so far): %s",
                type(self).__name__, self.endpoint, nbytes, n, reason)

    def _recv_frames(self, timeout_s: float | None) -> list[bytes] | None:
        """All frames of the next message, or None when none arrives within ``timeout_s``.

        ``timeout_s`` 0 (or less, or under a millisecond) only looks; None waits
        indefinitely. A wait is one blocking receive under the socket's
        ``RCVTIMEO``, set only when the timeout differs from the last one: no
        poll set is built per call, and there is one call into ZeroMQ.
        """
        sock = self.socket
        ms = -1 if timeout_s is None else (
            min(int(timeout_s * 1000), _MAX_RCVTIMEO_MS) if timeout_s > 0 else 0)
        try:
            if ms == 0:
                return sock.recv_multipart(zmq.NOBLOCK)
            if ms != self._rcvtimeo_ms:
                sock.setsockopt(zmq.RCVTIMEO, ms)
                self._rcvtimeo_ms = ms
            return sock.recv_multipart(0)
        except zmq.Again:
            return None

    def _receive_valid(self, timeout_s: float | None, expect: Collection[str]) -> Message | None:
        """Next valid message of a type in ``expect`` within ``timeout_s`` (None: no limit).

        Invalid frames are rejected (counted, logged) and the wait goes on for
        whatever is left of ``timeout_s``: a bad frame must not cut short the
        wait for a good one still in flight.
        """
        deadline = None if timeout_s is None else time.monotonic() + max(timeout_s, 0.0)
        frames = self._recv_frames(timeout_s)
        while frames is not None:
            msg = self._decode_frames(frames, expect)
            if msg is not None:
                return msg
            remaining = None if deadline is None else deadline - time.monotonic()
            frames = self._recv_frames(remaining if remaining is None or remaining > 0 else 0.0)
        return None

    def _decode_frames(self, frames: list[bytes], expect: Collection[str]) -> Message | None:
        if len(frames) != 1:
            self._reject(f"expected one frame, got {len(frames)}", sum(len(f) for f in frames))
            return None
        try:
            msg = codec.decode(frames[0], expect=expect)
        except DecodeError as exc:
            self._reject(str(exc), len(frames[0]))
            return None
        self.stats.received += 1
        return msg

    def close(self) -> None:
        """Close the socket (and the context and ZAP thread if owned); idempotent."""
        if self._sock is not None:
            self._sock.close(0)
            self._sock = None
        if self._zap is not None:
            self._zap.stop()
            self._zap = None
        if self._own_context and self._ctx is not None:
            self._ctx.term()
            self._own_context = False

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Sender(_Endpoint):
    def _send(self, data: bytes) -> bool:
        try:
            self.socket.send(data, zmq.NOBLOCK)
        except zmq.Again:
            self.stats.dropped += 1
            return False
        self.stats.sent += 1
        return True


class FootholdPublisher(_Sender):
    """Service side of the footholds channel (PUB, binds).

    Parameters
    ----------
    endpoint : str
        ``tcp://127.0.0.1:PORT`` (port 0 picks a free one; read ``endpoint``).
    context : zmq.Context, optional
        Shared context; a private one is made (and closed) otherwise.
    hwm : int
        Messages queued per subscriber before the oldest are dropped.
    server_keys : CurveServerKeys, optional
        Required for any non-loopback endpoint.
    """

    def __init__(self, endpoint: str = "tcp://127.0.0.1:0", *,
                 context: zmq.Context[Any] | None = None, hwm: int = DEFAULT_HWM,
                 server_keys: CurveServerKeys | None = None) -> None:
        super().__init__(zmq.PUB, endpoint, bind=True, context=context, hwm=hwm,
                         server_keys=server_keys)

    def publish(self, msg: FootholdSet) -> bool:
        """Publish one set; returns False when it was dropped (a full queue)."""
        if not isinstance(msg, FootholdSet):
            raise MessageError(f"publish: expected a FootholdSet, got {type(msg).__name__}")
        return self._send(_encode_set(msg))

    def publish_bytes(self, data: bytes) -> bool:
        """Publish an already encoded frame (used by benchmarks and fault tests)."""
        return self._send(data)


class FootholdSubscriber(_Endpoint):
    """Client side of the footholds channel (SUB, connects).

    Parameters
    ----------
    endpoint : str
        The service's footholds endpoint.
    latest_only : bool
        Keep only the newest queued set (ZMQ ``CONFLATE``): a controller that
        wants the current map, not a backlog. Off: every set in order.
    context, hwm, client_keys
        As for :class:`FootholdPublisher`; ``client_keys`` for a CurveZMQ service.
    """

    def __init__(self, endpoint: str, *, latest_only: bool = False,
                 context: zmq.Context[Any] | None = None, hwm: int = DEFAULT_HWM,
                 client_keys: CurveClientKeys | None = None) -> None:
        self.latest_only = bool(latest_only)
        super().__init__(zmq.SUB, endpoint, bind=False, context=context, hwm=hwm,
                         client_keys=client_keys)

    def _configure(self, sock: zmq.Socket[Any]) -> None:
        sock.setsockopt(zmq.SUBSCRIBE, b"")
        if self.latest_only:
            sock.setsockopt(zmq.CONFLATE, 1)

    def receive(self, timeout_s: float | None = 0.0) -> FootholdSet | None:
        """Next valid set, or None when none arrives within ``timeout_s`` seconds.

        Invalid frames are logged, counted in ``stats.rejected`` and skipped;
        ``timeout_s=None`` waits indefinitely.
        """
        return self._receive_valid(timeout_s, ("FootholdSet",))  # type: ignore[return-value]

    def receive_latest(self, timeout_s: float | None = 0.0) -> FootholdSet | None:
        """Wait up to ``timeout_s`` for a set, then drain the queue; return the newest.

        Sets skipped by the drain are counted in ``stats.dropped``.
        """
        newest = self.receive(timeout_s)
        if newest is None:
            return None
        while True:
            nxt = self.receive(0.0)
            if nxt is None:
                return newest
            self.stats.dropped += 1
            newest = nxt


class StateSender(_Sender):
    """Client side of the state channel (PUSH, connects): RobotState and PointCloudFrame.

    Sends never block: with no connected service, or a full queue, the
    message is dropped and counted (``stats.dropped``); a controller must not
    stall on the map. Messages are queued only for completed connections
    (``IMMEDIATE``), so a restarted service does not receive a stale backlog.
    """

    def __init__(self, endpoint: str, *, context: zmq.Context[Any] | None = None,
                 hwm: int = DEFAULT_HWM, client_keys: CurveClientKeys | None = None) -> None:
        super().__init__(zmq.PUSH, endpoint, bind=False, context=context, hwm=hwm,
                         client_keys=client_keys)

    def _configure(self, sock: zmq.Socket[Any]) -> None:
        sock.setsockopt(zmq.IMMEDIATE, 1)

    def send(self, msg: RobotState | PointCloudFrame) -> bool:
        """Send one message; returns False when it was dropped."""
        if not isinstance(msg, RobotState | PointCloudFrame):
            raise MessageError(
                f"StateSender.send: expected RobotState or PointCloudFrame, got "
                f"{type(msg).__name__}"
            )
        return self._send(codec.encode(msg))

    def send_bytes(self, data: bytes) -> bool:
        """Send an already encoded (or, in fault tests, arbitrary) frame."""
        return self._send(data)


class StateReceiver(_Endpoint):
    """Service side of the state channel (PULL, binds). Any number of senders may connect."""

    def __init__(self, endpoint: str = "tcp://127.0.0.1:0", *,
                 context: zmq.Context[Any] | None = None, hwm: int = DEFAULT_HWM,
                 server_keys: CurveServerKeys | None = None) -> None:
        super().__init__(zmq.PULL, endpoint, bind=True, context=context, hwm=hwm,
                         server_keys=server_keys)

    def receive(self, timeout_s: float | None = 0.0) -> RobotState | PointCloudFrame | None:
        """Next valid message, or None when none arrives within ``timeout_s``.

        Invalid frames are logged, counted and skipped.
        """
        return self._receive_valid(  # type: ignore[return-value]
            timeout_s, ("RobotState", "PointCloudFrame"))

    def drain(self, max_messages: int = 1000) -> list[RobotState | PointCloudFrame]:
        """Every valid message already queued (at most ``max_messages``), oldest first."""
        out: list[RobotState | PointCloudFrame] = []
        while len(out) < max_messages:
            msg = self.receive(0.0)
            if msg is None:
                break
            out.append(msg)
        return out


Handler = Callable[[Request], Message]


class RequestServer(_Endpoint):
    """Service side of the request/reply channel (REP, binds).

    Every request gets exactly one reply: the handler's message for a valid
    ``Request``, otherwise an ``ErrorReply`` (``decode_error``,
    ``bad_framing``, ``handler_error``). The handler never sees invalid input.

    Parameters
    ----------
    handler : callable Request -> Message
        Builds the reply (ServiceStatus, FootholdSet or ErrorReply).
    endpoint, context, hwm, server_keys
        As for :class:`FootholdPublisher`.
    reuse_encoded : bool
        Send a ``FootholdSet`` reply that is the set last encoded in this
        process (by a :class:`FootholdPublisher` or this server) as that
        frame, without encoding it again: the same bytes. False encodes every
        reply (``footholds bench protocol`` measures both).
    """

    def __init__(self, handler: Handler, endpoint: str = "tcp://127.0.0.1:0", *,
                 context: zmq.Context[Any] | None = None, hwm: int = DEFAULT_HWM,
                 server_keys: CurveServerKeys | None = None,
                 reuse_encoded: bool = True) -> None:
        self._handler = handler
        self._reply_seq = 0
        self.reuse_encoded = bool(reuse_encoded)
        super().__init__(zmq.REP, endpoint, bind=True, context=context, hwm=hwm,
                         server_keys=server_keys)

    def _error(self, code: str, reason: str) -> ErrorReply:
        return ErrorReply(Header(seq=self._reply_seq), code=code, reason=reason[:4096])

    def handle_once(self, timeout_s: float | None = 0.0) -> bool:
        """Serve at most one request waiting up to ``timeout_s``; True if one was served."""
        frames = self._recv_frames(timeout_s)
        if frames is None:
            return False
        reply: Message
        if len(frames) != 1:
            reason = f"expected one frame, got {len(frames)}"
            self._reject(reason, sum(len(f) for f in frames))
            reply = self._error("bad_framing", reason)
        else:
            try:
                req = codec.decode(frames[0], expect=("Request",))
            except DecodeError as exc:
                self._reject(str(exc), len(frames[0]))
                reply = self._error("decode_error", str(exc))
            else:
                self.stats.received += 1
                try:
                    reply = self._handler(req)  # type: ignore[arg-type]
                    data = (_encode_set(reply) if self.reuse_encoded
                            and type(reply) is FootholdSet else codec.encode(reply))
                except Exception as exc:  # a failing handler must not take the service down
                    log.exception("request handler failed on %r", req)
                    reply = self._error("handler_error", f"{type(exc).__name__}: {exc}")
                else:
                    self._send_reply(data)
                    return True
        self._send_reply(codec.encode(reply))
        return True

    def _send_reply(self, data: bytes) -> None:
        self._reply_seq += 1
        try:
            self.socket.send(data, zmq.NOBLOCK)
            self.stats.sent += 1
        except zmq.ZMQError as exc:  # the requester vanished; REP resets on the next recv
            self.stats.dropped += 1
            log.warning("RequestServer: reply dropped: %s", exc)


class RequestClient(_Endpoint):
    """Client side of the request/reply channel (REQ, connects), "lazy pirate" style.

    A request that gets no reply within ``timeout_s`` closes and reopens the
    socket (a REQ socket cannot send again before a reply) and is retried up
    to ``retries`` times, so a restarted service keeps answering.
    """

    def __init__(self, endpoint: str, *, context: zmq.Context[Any] | None = None,
                 hwm: int = DEFAULT_HWM, client_keys: CurveClientKeys | None = None) -> None:
        self._seq = 0
        super().__init__(zmq.REQ, endpoint, bind=False, context=context, hwm=hwm,
                         client_keys=client_keys)

    def request(self, kind: str, *, timeout_s: float = 1.0, retries: int = 0,
                stamp_ns: int = 0) -> Message:
        """Send ``Request(kind)`` and return the decoded reply.

        Parameters
        ----------
        kind : {"status", "latest_footholds", "reset"}
        timeout_s : float
            Wait for each attempt, seconds (> 0).
        retries : int
            Further attempts after a timeout (>= 0).
        stamp_ns : int
            Stamp put in the request header.

        Returns
        -------
        ServiceStatus, FootholdSet or ErrorReply

        Raises
        ------
        RequestTimeout
            When no attempt got a reply.
        DecodeError
            When the reply is not a valid message.
        """
        if not timeout_s > 0 or retries < 0:
            raise TransportError("request: timeout_s must be > 0 and retries >= 0")
        req = Request(Header(seq=self._seq, stamp_ns=stamp_ns), kind=kind)  # type: ignore[arg-type]
        self._seq += 1
        return self.request_bytes(codec.encode(req), timeout_s=timeout_s, retries=retries)

    def request_bytes(self, data: bytes, *, timeout_s: float = 1.0, retries: int = 0) -> Message:
        """Send a raw frame (fault tests, benchmarks) and decode the reply as :meth:`request`."""
        for attempt in range(retries + 1):
            sock = self.socket
            try:
                sock.send(data, zmq.NOBLOCK)
            except zmq.Again:
                # No connection yet: nothing was sent, so no reply can come (and a REQ
                # socket may not receive now); wait out the reply window, then reset.
                zmq.zmq_poll([(sock, zmq.POLLIN)], int(timeout_s * 1000))
                frames = None
            else:
                self.stats.sent += 1
                frames = self._recv_frames(timeout_s)
            if frames is not None:
                if len(frames) != 1:
                    self._reject(f"expected one frame, got {len(frames)}", sum(map(len, frames)))
                    raise DecodeError(f"reply: expected one frame, got {len(frames)}")
                self.stats.received += 1
                return codec.decode(frames[0], expect=("ServiceStatus", "FootholdSet",
                                                       "ErrorReply"))
            self.stats.timeouts += 1
            log.info("RequestClient: no reply from %s in %.3f s (attempt %d of %d); "
                     "resetting the socket", self._target, timeout_s, attempt + 1, retries + 1)
            self._reset()
        raise RequestTimeout(
            f"no reply from {self._target} after {retries + 1} attempt(s) of {timeout_s} s"
        )

    def _reset(self) -> None:
        if self._sock is not None:
            self._sock.close(0)
            self._sock = None
        self._open()
