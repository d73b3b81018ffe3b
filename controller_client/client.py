"""The controller-client process side of the foothold protocol.

:func:`walk_state` is a pure kinematic straight walk (what a controller's
state estimator would report), :class:`FootholdClient` owns the sockets: it
sends ``RobotState`` at ``state_rate_hz``, receives ``FootholdSet``s and
records what arrived (footholds per set, their heights, latency from the
state stamp a set was built from to its arrival). The walk is placed on the
received footholds: a foot's height is the height of the highest received
foothold under it, so on stairs the reported feet climb with the terrain.

Only this module and the CLI read the wall clock, through injected
``clock_ns`` and ``sleep`` callables.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zmq

from foothold_api.config import check_nonnegative, check_positive
from foothold_api.errors import ConfigError
from foothold_api.messages import ConvexFoothold, FootholdSet, Header, Message, RobotState
from foothold_api.transport import (
    ChannelEndpoints,
    CurveClientKeys,
    FootholdSubscriber,
    RequestClient,
    RequestTimeout,
    StateSender,
)

__all__ = [
    "ClientConfig",
    "ClientSummary",
    "FootholdClient",
    "walk_state",
    "foothold_height_at",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ClientConfig:
    """Straight-walk and socket settings of the demo controller client.

    Parameters
    ----------
    state_rate_hz : float
        RobotState send rate (issue 2: 100 Hz).
    speed_mps : float
        Forward walking speed along +x, m/s.
    step_period_s : float
        One step, single plus double stance: T_ss 0.32 s + T_ds 0.10 s
        (ANCHOR_FACTS, simulation gains).
    double_stance_s : float
        Part of each step with both feet in contact (T_ds, ANCHOR_FACTS).
    stance_width_m : float
        Lateral distance between the feet (0.30 m, ANCHOR_FACTS simulation).
    com_height_m : float
        Base height above the stance foot (H = 0.85 m, ANCHOR_FACTS simulation).
    swing_height_m : float
        Peak swing-foot clearance (0.14 m mid-waypoint raise, ANCHOR_FACTS).
    start_x_m, start_y_m : float
        Base xy at t = 0.
    hwm : int
        Socket high-water mark (messages).
    latest_only : bool
        Subscribe latest-only (CONFLATE); off keeps every set for the summary.
    keep_sets : int
        Received sets kept for inspection and ``--dump``.
    """

    state_rate_hz: float = 100.0
    speed_mps: float = 0.5
    step_period_s: float = 0.42
    double_stance_s: float = 0.10
    stance_width_m: float = 0.30
    com_height_m: float = 0.85
    swing_height_m: float = 0.14
    start_x_m: float = 0.0
    start_y_m: float = 0.0
    hwm: int = 1000
    latest_only: bool = False
    keep_sets: int = 2000

    def __post_init__(self) -> None:
        o = "ClientConfig"
        for name in ("state_rate_hz", "step_period_s", "stance_width_m", "com_height_m"):
            check_positive(o, name, getattr(self, name))
        for name in ("speed_mps", "double_stance_s", "swing_height_m"):
            check_nonnegative(o, name, getattr(self, name))
        for name in ("start_x_m", "start_y_m"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"{o}.{name} must be finite")
        if self.double_stance_s >= self.step_period_s:
            raise ConfigError(f"{o}.double_stance_s must be < step_period_s")
        for name in ("hwm", "keep_sets"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"{o}.{name} must be an integer >= 1, got {v!r}")


def foothold_height_at(footholds: Sequence[ConvexFoothold], xy: np.ndarray) -> float | None:
    """Height of the highest foothold containing ``xy`` (2,), or None when none does."""
    best: float | None = None
    for f in footholds:
        if bool(f.contains_xy(xy, tol=1e-9)):
            z = float(f.height_at(xy))
            best = z if best is None else max(best, z)
    return best


def _pose(xyz: Sequence[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = xyz
    return T


def walk_state(
    t_s: float,
    cfg: ClientConfig,
    *,
    seq: int = 0,
    stamp_ns: int = 0,
    ground_z: Callable[[np.ndarray], float | None] = lambda xy: None,
) -> RobotState:
    """The robot state of a straight kinematic walk at time ``t_s``.

    Step ``k`` lasts ``[k T, (k + 1) T)`` with ``T = step_period_s``; the
    left foot stands in even steps. The stance foot sits at
    ``x0 + v (k + 1/2) T``, the swing foot moves linearly from its previous
    footstep to the next one (``2 v T`` further) after the double stance,
    with a sine clearance of ``swing_height_m``. Feet are laterally at
    ``+-stance_width_m / 2``, the base at ``x0 + v t`` and ``com_height_m``
    above the stance foot.

    Parameters
    ----------
    t_s : float
        Time since the start of the walk (>= 0), seconds.
    cfg : ClientConfig
    seq, stamp_ns : int
        Header fields.
    ground_z : callable (2,) -> float or None
        Height of the ground under an xy point (None: unknown, use 0).

    Returns
    -------
    RobotState
        Poses without rotation (the walk keeps heading +x).

    Examples
    --------
    >>> s = walk_state(0.21, ClientConfig(speed_mps=0.5, step_period_s=0.42))
    >>> s.stance, round(float(s.base_pose[0, 3]), 3), round(float(s.left_foot_pose[0, 3]), 3)
    ('left', 0.105, 0.105)
    """
    if not (math.isfinite(t_s) and t_s >= 0):
        raise ConfigError(f"walk_state: t_s must be finite and >= 0, got {t_s!r}")
    T, v = cfg.step_period_s, cfg.speed_mps
    k = int(t_s // T)
    phase = (t_s - k * T) / T
    x0, y0 = cfg.start_x_m, cfg.start_y_m
    half_w = 0.5 * cfg.stance_width_m
    stance = "left" if k % 2 == 0 else "right"
    side_y = {"left": y0 + half_w, "right": y0 - half_w}
    swing = "right" if stance == "left" else "left"

    def z_at(x: float, y: float) -> float:
        z = ground_z(np.array([x, y]))
        return 0.0 if z is None else float(z)

    st_xy = (x0 + v * (k + 0.5) * T, side_y[stance])
    prev_x, next_x = x0 + v * (k - 0.5) * T, x0 + v * (k + 1.5) * T
    ds = cfg.double_stance_s / T
    s = 0.0 if phase < ds else (phase - ds) / (1.0 - ds)
    sw_x = prev_x + s * (next_x - prev_x)
    z_from, z_to = z_at(prev_x, side_y[swing]), z_at(next_x, side_y[swing])
    sw_z = z_from + s * (z_to - z_from) + cfg.swing_height_m * math.sin(math.pi * s)
    st_z = z_at(*st_xy)
    feet = {stance: _pose((st_xy[0], st_xy[1], st_z)), swing: _pose((sw_x, side_y[swing], sw_z))}
    base = _pose((x0 + v * t_s, y0, st_z + cfg.com_height_m))
    twist = np.array([v, 0.0, 0.0, 0.0, 0.0, 0.0])
    return RobotState(
        header=Header(seq=seq, stamp_ns=stamp_ns, frame_id="odom"),
        base_pose=base,
        base_twist=twist,
        left_foot_pose=feet["left"],
        right_foot_pose=feet["right"],
        stance=stance,  # type: ignore[arg-type]
        left_contact=stance == "left" or phase < ds,
        right_contact=stance == "right" or phase < ds,
    )


@dataclass
class ReceivedSet:
    """One received set with the client's view of it."""

    footholds: FootholdSet
    recv_ns: int
    latency_s: float
    robot_xy: tuple[float, float] | None


@dataclass
class ClientSummary:
    """What the client sent and received (see :meth:`format`)."""

    duration_s: float
    states_sent: int
    states_dropped: int
    sets_received: int
    sets_rejected: int
    footholds_per_set: dict[str, float] = field(default_factory=dict)
    heights_m: list[float] = field(default_factory=list)
    latency_ms: dict[str, float] = field(default_factory=dict)
    final_x_m: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-ready)."""
        return dict(self.__dict__)

    def format(self) -> str:
        """Multi-line human-readable summary."""
        fps = self.footholds_per_set
        lat = self.latency_ms
        lines = [
            f"client: walked {self.duration_s:.2f} s to x = {self.final_x_m:.2f} m",
            f"  RobotState sent: {self.states_sent} (dropped {self.states_dropped})",
            f"  FootholdSets received: {self.sets_received} (rejected {self.sets_rejected})",
        ]
        if self.sets_received:
            lines.append(
                f"  footholds per set: min {fps['min']:.0f}, median {fps['median']:.1f}, "
                f"max {fps['max']:.0f}"
            )
            lines.append("  foothold heights seen (m): "
                         + ", ".join(f"{h:.3f}" for h in self.heights_m))
            lines.append(
                f"  latency state -> footholds (ms): p50 {lat['p50']:.2f}, p90 {lat['p90']:.2f}, "
                f"p99 {lat['p99']:.2f}, max {lat['max']:.2f}"
            )
        return "\n".join(lines)


class FootholdClient:
    """Sends RobotState to a mapping service and receives its FootholdSets.

    Parameters
    ----------
    endpoints : ChannelEndpoints
        The service's endpoints (``ChannelEndpoints.from_base(url)``).
    config : ClientConfig
    client_keys : CurveClientKeys, optional
        For a CurveZMQ-secured service.
    clock_ns : callable () -> int
        Clock for state stamps and arrival times (must be the service's time base).
    """

    def __init__(
        self,
        endpoints: ChannelEndpoints,
        config: ClientConfig | None = None,
        *,
        client_keys: CurveClientKeys | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.config = config or ClientConfig()
        self.endpoints = endpoints
        self._clock_ns = clock_ns
        cfg = self.config
        self._ctx: zmq.Context[Any] = zmq.Context()
        self.subscriber = FootholdSubscriber(endpoints.footholds, latest_only=cfg.latest_only,
                                             hwm=cfg.hwm, client_keys=client_keys,
                                             context=self._ctx)
        self.sender = StateSender(endpoints.state, hwm=cfg.hwm, client_keys=client_keys,
                                  context=self._ctx)
        self.requester = RequestClient(endpoints.request, client_keys=client_keys,
                                       context=self._ctx)
        self.received: deque[ReceivedSet] = deque(maxlen=cfg.keep_sets)
        self._sent_xy: dict[int, tuple[float, float]] = {}
        self._sent_order: deque[int] = deque()
        self._latencies: list[float] = []
        self._counts: list[int] = []
        self._heights: set[float] = set()
        self._latest: FootholdSet | None = None
        self._seq = 0
        self._t_s = 0.0
        self._last_state: RobotState | None = None

    # ---------------------------------------------------------------- protocol

    def request(self, kind: str, timeout_s: float = 0.5, retries: int = 0) -> Message:
        """A request to the service (lazy-pirate: a timeout resets the socket)."""
        return self.requester.request(kind, timeout_s=timeout_s, retries=retries,
                                      stamp_ns=self._clock_ns())

    def wait_for_service(self, timeout_s: float, attempt_s: float = 0.25) -> bool:
        """Ask for status until the service answers or ``timeout_s`` passes."""
        n = max(1, int(math.ceil(timeout_s / attempt_s)))
        try:
            self.request("status", timeout_s=attempt_s, retries=n - 1)
        except RequestTimeout:
            return False
        return True

    def _ground_z(self, xy: np.ndarray) -> float | None:
        return None if self._latest is None else foothold_height_at(self._latest.footholds, xy)

    def tick(self, t_s: float) -> RobotState:
        """Send the walk's state at ``t_s`` (seconds since start) and take in arrived sets."""
        self.poll_footholds()
        now = self._clock_ns()
        state = walk_state(t_s, self.config, seq=self._seq, stamp_ns=now,
                           ground_z=self._ground_z)
        self._seq += 1
        self._t_s = t_s
        self._last_state = state
        self._sent_xy[now] = (float(state.base_pose[0, 3]), float(state.base_pose[1, 3]))
        self._sent_order.append(now)
        while len(self._sent_order) > 4 * self.config.keep_sets:
            self._sent_xy.pop(self._sent_order.popleft(), None)
        self.sender.send(state)
        return state

    def poll_footholds(self, timeout_s: float = 0.0) -> int:
        """Take in every set that has arrived (waiting up to ``timeout_s`` for the first)."""
        n = 0
        fs = self.subscriber.receive(timeout_s)
        while fs is not None:
            self._record(fs)
            n += 1
            fs = self.subscriber.receive(0.0)
        return n

    def _record(self, fs: FootholdSet) -> None:
        now = self._clock_ns()
        latency = (now - fs.map_stamp_ns) * 1e-9
        self.received.append(ReceivedSet(fs, now, latency, self._sent_xy.get(fs.map_stamp_ns)))
        self._latencies.append(latency)
        self._counts.append(len(fs.footholds))
        for f in fs.footholds:
            self._heights.add(round(float(np.mean(f.vertices[:, 2])), 3))
        self._latest = fs

    def run(self, duration_s: float) -> None:
        """Walk for ``duration_s`` seconds, one state every ``1 / state_rate_hz``."""
        period_ns = int(round(1e9 / self.config.state_rate_hz))
        n_ticks = max(1, int(round(duration_s * self.config.state_rate_hz)))
        t0 = self._clock_ns()
        for i in range(n_ticks):
            self.tick(i * period_ns * 1e-9)
            deadline = t0 + (i + 1) * period_ns
            while True:
                left_s = (deadline - self._clock_ns()) * 1e-9
                if left_s <= 0:
                    break
                # Sets arriving while we wait are taken in at once (fresh latency numbers).
                self.poll_footholds(timeout_s=min(left_s, 0.002))
        self.poll_footholds(timeout_s=0.05)
        log.info("walked %.2f s, received %d sets", duration_s, len(self._latencies))

    def summary(self) -> ClientSummary:
        """Counts, footholds per set, heights and latency percentiles so far."""
        lat = np.array(self._latencies) * 1e3
        counts = np.array(self._counts, dtype=float)
        s = ClientSummary(
            duration_s=self._t_s,
            states_sent=self.sender.stats.sent,
            states_dropped=self.sender.stats.dropped,
            sets_received=len(self._latencies),
            sets_rejected=self.subscriber.stats.rejected,
            final_x_m=float(self._last_state.base_pose[0, 3]) if self._last_state else 0.0,
        )
        if lat.size:
            s.latency_ms = {
                "p50": float(np.percentile(lat, 50)), "p90": float(np.percentile(lat, 90)),
                "p99": float(np.percentile(lat, 99)), "max": float(lat.max()),
            }
            s.footholds_per_set = {"min": float(counts.min()), "median": float(np.median(counts)),
                                   "max": float(counts.max())}
            s.heights_m = sorted(self._heights)
        return s

    def dump(self, path: str, max_sets: int | None = None) -> None:
        """Write the kept sets as JSON: per set its seq, map stamp, the robot xy
        of the state it was built from, and every foothold's exact geometry."""
        sets = list(self.received)[-max_sets:] if max_sets else list(self.received)
        out = [
            {
                "seq": r.footholds.header.seq,
                "map_stamp_ns": r.footholds.map_stamp_ns,
                "robot_xy": r.robot_xy,
                "footholds": [
                    {"id": f.foothold_id, "normal": f.normal.tolist(), "offset": f.offset,
                     "vertices": f.vertices.tolist(), "A": f.A.tolist(), "c": f.c.tolist(),
                     "area_m2": f.area_m2}
                    for f in r.footholds.footholds
                ],
            }
            for r in sets
        ]
        with open(path, "w", encoding="utf-8") as fh:
            json.dump(out, fh)

    def close(self) -> None:
        """Close every socket."""
        for ep in (self.subscriber, self.sender, self.requester):
            ep.close()
        if self._ctx is not None:
            self._ctx.term()
            self._ctx = None  # type: ignore[assignment]

    def __enter__(self) -> FootholdClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
