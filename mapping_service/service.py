"""The mapping service process loop: sockets and clock around a pluggable foothold source.

The loop owns the three sockets of ``foothold_api.transport`` and the clock;
everything that computes footholds lives in a *source* object
(:class:`FootholdSource`): :class:`mapping_service.truth_source.TruthSource`
serves a known terrain's exact footholds (the paper's "ideal terrain
information" mode), and the perception pipeline plugs in through the same
interface. Per iteration the loop

1. drains the state socket and hands each ``RobotState`` / ``PointCloudFrame``
   to the source (invalid frames are rejected, logged and counted by the
   transport);
2. answers every queued request (``status``, ``latest_footholds``, ``reset``);
3. when a point cloud arrived (at once: the processing bounds that rate),
   when only states arrived (at most ``max_publish_rate_hz``, and only for a
   source whose footholds follow the robot state: ``publish_on_state``), or
   every ``1 / heartbeat_rate_hz`` seconds while no new data (no new point
   cloud, with ``publish_on_state`` off) arrived, asks the source for an
   update and publishes it as a ``FootholdSet``.

Nothing here is paced by the wall clock except the socket poll timeout; the
clock is injected (``clock_ns``), so a test can drive :meth:`MappingService.step`
with any time base.
"""

from __future__ import annotations

import logging
import math
import statistics
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import zmq

from foothold_api.config import check_positive
from foothold_api.errors import ConfigError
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
    DEFAULT_HWM,
    ChannelEndpoints,
    CurveServerKeys,
    FootholdPublisher,
    RequestServer,
    StateReceiver,
)

__all__ = ["ServiceConfig", "SourceUpdate", "FootholdSource", "MappingService"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServiceConfig:
    """Timing and queue settings of the service loop.

    Parameters
    ----------
    max_publish_rate_hz : float
        Upper bound on sets per second published for new states: the top
        of the controller's 50-200 Hz MPFC rate (ARCHITECTURE.md, data
        flow), so every state of a 100 Hz stream produces its own set
        without aliasing against the limit. A new point cloud is processed
        and published at once (a sensor sends the state and then the cloud
        of a frame: waiting out the limit after the state's set added up to
        ``1 / max_publish_rate_hz`` to every frame's latency).
    heartbeat_rate_hz : float
        Rate at which the last footholds are re-published while no new data
        arrives, so subscribers see ``source_age_s`` grow.
    stale_after_s : float
        Status reports ``"stale"`` when the newest data is older than this.
    poll_timeout_s : float
        Longest a loop iteration waits for a socket event.
    hwm : int
        High-water mark of every socket (messages), see ``transport``.
    max_state_batch : int
        Most state messages handled per iteration (bounds one iteration).
    latency_window : int
        Number of recent updates the status latency medians cover.
    """

    max_publish_rate_hz: float = 200.0
    heartbeat_rate_hz: float = 2.0
    stale_after_s: float = 0.5
    poll_timeout_s: float = 0.005
    hwm: int = DEFAULT_HWM
    max_state_batch: int = 1000
    latency_window: int = 200

    def __post_init__(self) -> None:
        o = "ServiceConfig"
        for name in ("max_publish_rate_hz", "heartbeat_rate_hz", "stale_after_s",
                     "poll_timeout_s"):
            check_positive(o, name, getattr(self, name))
        for name in ("hwm", "max_state_batch", "latency_window"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"{o}.{name} must be an integer >= 1, got {v!r}")


@dataclass(frozen=True)
class SourceUpdate:
    """What a source produced for one published set.

    Parameters
    ----------
    footholds : tuple of ConvexFoothold
        In ``frame_id`` (``"odom"``, drift-corrected).
    map_stamp_ns : int
        Stamp of the newest input data the footholds reflect.
    drift_offset_m, drift_sigma_m : float
        Drift correction applied and its standard deviation (0 without one).
    stage_latency_s : mapping str -> float
        Processing time of the source's own stages, seconds.
    frame_id : str
        Frame of the footholds.
    """

    footholds: tuple[ConvexFoothold, ...]
    map_stamp_ns: int
    drift_offset_m: float = 0.0
    drift_sigma_m: float = 0.0
    stage_latency_s: Mapping[str, float] = field(default_factory=dict)
    frame_id: str = "odom"


@runtime_checkable
class FootholdSource(Protocol):
    """What the service loop needs from a foothold source (truth or perception).

    The source is a pure computation with explicit state: it never touches
    sockets or clocks; the loop passes it data and the time.
    """

    name: str

    def on_robot_state(self, state: RobotState) -> None:
        """Take a new state estimate."""

    def on_point_cloud(self, frame: PointCloudFrame) -> None:
        """Take a new depth frame (a truth source may ignore it)."""

    def update(self, now_ns: int) -> SourceUpdate | None:
        """Footholds for the data received so far, or None while it has none."""

    def newest_data_ns(self) -> int | None:
        """Stamp of the newest data received (None before any)."""

    def reset(self) -> None:
        """Forget every piece of received data and map state."""


class MappingService:
    """The service process: binds the sockets and runs the loop around a source.

    Parameters
    ----------
    source : FootholdSource
        Produces the footholds.
    endpoints : ChannelEndpoints
        Where to bind (loopback by default; see ``transport`` for security).
    config : ServiceConfig
    server_keys : CurveServerKeys, optional
        CurveZMQ keys, required to bind a non-loopback address.
    clock_ns : callable () -> int
        The time base of every stamp the service writes, nanoseconds. It
        must match the senders' stamps for ``source_age_s`` to mean
        anything (``time.monotonic_ns`` is shared by the processes of one
        machine).
    on_publish : callable (FootholdSet) -> None, optional
        Called with every set before it is published (``footholds map
        --record-out`` writes them to a file); its failures are logged and
        counted (``record_errors``), never fatal.
    publish_on_state : bool
        Whether a ``RobotState`` alone triggers a set (rate-limited by
        ``max_publish_rate_hz``). True for a source whose footholds follow
        the robot (the truth source serves a window around it); False for
        one whose footholds change only with a point cloud (the perception
        pipeline, ``footholds map --source pipeline``): there a state's set
        repeated the last footholds, cost the service its encoding and every
        subscriber a decode, and, when the state came alone in a poll, went
        out just before the frame's own cloud was read (in the live
        benchmark 55-150 of about 400 sets were such repeats). States still
        reach the source and count as data (``source_age_s``, staleness);
        the heartbeat then runs while no new cloud arrives.
    """

    def __init__(
        self,
        source: FootholdSource,
        endpoints: ChannelEndpoints,
        config: ServiceConfig | None = None,
        *,
        server_keys: CurveServerKeys | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        on_publish: Callable[[FootholdSet], None] | None = None,
        publish_on_state: bool = True,
    ) -> None:
        if not isinstance(source, FootholdSource):
            raise ConfigError(f"MappingService: {source!r} does not implement FootholdSource")
        self.source = source
        self.config = config or ServiceConfig()
        self._clock_ns = clock_ns
        self._on_publish = on_publish
        if not isinstance(publish_on_state, bool):
            raise ConfigError(f"MappingService: publish_on_state must be a bool, got "
                              f"{publish_on_state!r}")
        self.publish_on_state = publish_on_state
        self._start_ns = clock_ns()
        cfg = self.config
        self._ctx: zmq.Context[Any] = zmq.Context()
        self.publisher: FootholdPublisher | None = None
        self.state_rx: StateReceiver | None = None
        self.requests: RequestServer | None = None
        try:
            self.publisher = FootholdPublisher(endpoints.footholds, context=self._ctx,
                                               hwm=cfg.hwm, server_keys=server_keys)
            self.state_rx = StateReceiver(endpoints.state, context=self._ctx, hwm=cfg.hwm,
                                          server_keys=server_keys)
            self.requests = RequestServer(self._handle_request, endpoints.request,
                                          context=self._ctx, hwm=cfg.hwm,
                                          server_keys=server_keys)
        except Exception:
            self.close()
            raise
        self.endpoints = ChannelEndpoints(self.publisher.endpoint, self.state_rx.endpoint,
                                          self.requests.endpoint)
        self._poller = zmq.Poller()
        self._poller.register(self.state_rx.socket, zmq.POLLIN)
        self._poller.register(self.requests.socket, zmq.POLLIN)
        self.counters: dict[str, int] = {
            "robot_states": 0, "point_clouds": 0, "sets_published": 0, "sets_dropped": 0,
            "source_errors": 0, "resets": 0, "requests": 0,
        }
        self._latencies: dict[str, deque[float]] = {}
        self._latest: FootholdSet | None = None
        self._pub_seq = 0
        self._last_pub_ns: int | None = None
        self._new_data = False
        self._new_cloud = False
        log.info("mapping service (%s source) on footholds=%s state=%s request=%s",
                 source.name, *self._endpoint_list())

    def _endpoint_list(self) -> list[str]:
        return [self.endpoints.footholds, self.endpoints.state, self.endpoints.request]

    # ----------------------------------------------------------------- loop

    def step(self, timeout_s: float | None = None) -> int:
        """One loop iteration: wait up to ``timeout_s`` for input, then handle it.

        Returns
        -------
        int
            Number of events handled (states, requests, publications).
        """
        assert self.state_rx is not None and self.requests is not None
        wait = self.config.poll_timeout_s if timeout_s is None else timeout_s
        if (self.publish_on_state and self._new_data and not self._new_cloud
                and self._last_pub_ns is not None):
            # Wake up when a pending publication becomes due, not a poll period later.
            due_ns = self._last_pub_ns + int(1e9 / self.config.max_publish_rate_hz)
            wait = min(wait, max(0.0, (due_ns - self._clock_ns()) * 1e-9))
        events = dict(self._poller.poll(int(math.ceil(max(wait, 0.0) * 1000))))
        n = 0
        if self.state_rx.socket in events:
            for msg in self.state_rx.drain(self.config.max_state_batch):
                n += 1
                self._new_data = True
                try:
                    if isinstance(msg, RobotState):
                        self.counters["robot_states"] += 1
                        self.source.on_robot_state(msg)
                    else:
                        self.counters["point_clouds"] += 1
                        self._new_cloud = True
                        self.source.on_point_cloud(msg)
                except Exception:  # a faulty source must not take the service down
                    self.counters["source_errors"] += 1
                    log.exception("source %s failed on a %s", self.source.name,
                                  type(msg).__name__)
        for _ in range(self.config.max_state_batch):
            if not self.requests.handle_once(0.0):
                break
            n += 1
        if self._publish_due(self._clock_ns()):
            n += int(self._publish())
        return n

    def run(self, duration_s: float | None = None,
            should_stop: Callable[[], bool] = lambda: False) -> None:
        """Run :meth:`step` until ``should_stop()`` or ``duration_s`` elapsed (on ``clock_ns``)."""
        end = None if duration_s is None else self._clock_ns() + int(duration_s * 1e9)
        while not should_stop() and (end is None or self._clock_ns() < end):
            self.step()

    def _publish_due(self, now_ns: int) -> bool:
        if self.source.newest_data_ns() is None:
            return False
        if self._last_pub_ns is None or self._new_cloud:
            return True
        since_s = (now_ns - self._last_pub_ns) * 1e-9
        if self._new_data and self.publish_on_state:
            return since_s >= 1.0 / self.config.max_publish_rate_hz
        return since_s >= 1.0 / self.config.heartbeat_rate_hz

    def _publish(self) -> bool:
        assert self.publisher is not None
        t0 = self._clock_ns()
        try:
            upd = self.source.update(t0)
        except Exception:  # a faulty source must not take the service down
            self.counters["source_errors"] += 1
            log.exception("source %s failed to update", self.source.name)
            upd = None
        now = self._clock_ns()
        self._last_pub_ns = now
        self._new_data = False
        self._new_cloud = False
        if upd is None:
            return False
        latency = dict(upd.stage_latency_s)
        latency["source_update"] = (now - t0) * 1e-9
        newest = self.source.newest_data_ns()
        age_s = max(0.0, (now - newest) * 1e-9) if newest is not None else 0.0
        fs = FootholdSet(
            header=Header(seq=self._pub_seq, stamp_ns=now, frame_id=upd.frame_id),
            footholds=upd.footholds,
            map_stamp_ns=upd.map_stamp_ns,
            drift_offset_m=upd.drift_offset_m,
            drift_sigma_m=upd.drift_sigma_m,
            source_age_s=age_s,
            stage_latency_s=latency,
        )
        for k, v in latency.items():
            self._latencies.setdefault(k, deque(maxlen=self.config.latency_window)).append(v)
        self._pub_seq += 1
        self._latest = fs
        if self._on_publish is not None:
            try:  # a failing recorder must not stop the publication
                self._on_publish(fs)
            except Exception:
                self.counters["record_errors"] = self.counters.get("record_errors", 0) + 1
                log.exception("on_publish hook failed")
        if self.publisher.publish(fs):
            self.counters["sets_published"] += 1
        else:
            self.counters["sets_dropped"] += 1
        return True

    # ----------------------------------------------------------------- requests

    def _handle_request(self, req: Request) -> Message:
        self.counters["requests"] += 1
        if req.kind == "status":
            return self.status()
        if req.kind == "latest_footholds":
            if self._latest is None:
                return ErrorReply(Header(stamp_ns=self._clock_ns()), code="no_footholds_yet",
                                  reason="no FootholdSet has been published since start or reset")
            return self._latest
        if req.kind == "reset":
            self.reset()
            return self.status()
        return ErrorReply(Header(stamp_ns=self._clock_ns()), code="unsupported_request",
                          reason=f"request kind {req.kind!r} is not served")

    def reset(self) -> None:
        """Reset the source and forget the last published set (counters are kept)."""
        self.source.reset()
        self._latest = None
        self._last_pub_ns = None
        self._new_data = False
        self._new_cloud = False
        self.counters["resets"] += 1
        log.info("service reset")

    def status(self) -> ServiceStatus:
        """The current :class:`ServiceStatus`."""
        assert self.publisher and self.state_rx and self.requests
        now = self._clock_ns()
        newest = self.source.newest_data_ns()
        if newest is None:
            state = "waiting_for_data"
        elif (now - newest) * 1e-9 > self.config.stale_after_s:
            state = "stale"
        else:
            state = "running"
        counters = dict(self.counters)
        counters.update(self.state_rx.stats.as_dict("state"))
        counters.update(self.requests.stats.as_dict("request"))
        counters.update(self.publisher.stats.as_dict("footholds"))
        # A source may expose its own counters (frames dropped, resets...): prefixed.
        src_counters = getattr(self.source, "counters", None)
        if isinstance(src_counters, Mapping):
            counters.update({f"source_{k}": int(v) for k, v in src_counters.items()})
        lat = {k: 1e3 * statistics.median(v) for k, v in self._latencies.items() if v}
        last = self._latest
        return ServiceStatus(
            header=Header(stamp_ns=now),
            state=state,
            uptime_s=(now - self._start_ns) * 1e-9,
            counters=counters,
            stage_latency_ms=lat,
            drift_offset_m=last.drift_offset_m if last else 0.0,
            drift_sigma_m=last.drift_sigma_m if last else 0.0,
            last_foothold_seq=last.header.seq if last else -1,
        )

    # ----------------------------------------------------------------- life cycle

    def close(self) -> None:
        """Close every socket; idempotent."""
        for name in ("publisher", "state_rx", "requests"):
            ep = getattr(self, name, None)
            if ep is not None:
                ep.close()
                setattr(self, name, None)
        if self._ctx is not None:
            self._ctx.term()
            self._ctx = None  # type: ignore[assignment]

    def __enter__(self) -> MappingService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
