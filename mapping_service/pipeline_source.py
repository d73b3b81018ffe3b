"""The perception pipeline as a :class:`~mapping_service.service.FootholdSource` for live streams.

:class:`PipelineSource` sits between the service loop (sockets, clock) and
:class:`~mapping_service.pipeline.MappingPipeline` (pure computation):

* ``on_robot_state`` keeps the newest state estimate (older stamps ignored);
* ``on_point_cloud`` puts the frame in a bounded queue of
  ``max_pending_frames``: when frames arrive faster than they are processed,
  the oldest is dropped and counted (``frames_dropped``), so nothing queues
  without bound;
* ``update(now_ns)`` processes the newest pending frame (older pending ones
  are dropped and counted: processing them would only add latency) with the
  newest state at or before it, and returns its footholds; with no new
  frame it returns the last footholds again, so a heartbeat set shows their
  age (the service stamps ``source_age_s`` from :meth:`newest_data_ns`).

Robustness (each case is logged once per occurrence with the reason):

* a frame whose stamp is older than the last processed one is dropped
  (``frames_out_of_order``); a jump back of more than ``time_reset_s``
  (a restarted sensor replaying from its start) resets the map instead;
* a base pose that jumps more than ``max_pose_jump_m`` between two frames
  (a relocalised estimator, a teleport) resets the map and the drift
  estimate (``pose_resets``): fusing across the jump would smear two places
  into one;
* a frame the pipeline rejects (``FootholdsError``) is counted
  (``frames_failed``) and the previous footholds stay published;
* NaN points are dropped by the crop; an empty frame keeps the map.

Examples
--------
>>> src = PipelineSource()
>>> src.update(0) is None, src.newest_data_ns() is None
(True, True)
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from foothold_api.config import check_positive
from foothold_api.errors import ConfigError, FootholdsError
from foothold_api.messages import ConvexFoothold, Header, PointCloudFrame, RobotState, restamp
from foothold_api.transport import StateSender
from mapping_service.pipeline import MappingPipeline, PipelineConfig
from mapping_service.service import MappingService, SourceUpdate

__all__ = ["PipelineSourceConfig", "PipelineSource", "restamped", "replay_into_service",
           "warm_up_frame"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PipelineSourceConfig:
    """Queueing and recovery settings of the live source (config section ``pipeline_source``).

    Attributes
    ----------
    max_pending_frames : int
        Frames waiting for processing at most; the oldest is dropped beyond.
    max_pose_jump_m : float
        A base moving farther than this between two processed frames resets
        the map. 1 m is over twice what a 0.4-1 m/s walk covers in the 0.5 s
        a short sensor outage lasts.
    time_reset_s : float
        A frame stamped this much before the last processed one resets the
        map (a restarted stream); smaller steps back are dropped as out of
        order.
    max_state_age_s : float
        A state older than this relative to the frame is not used for the
        foot crop and drift (the frame is processed without a state).
    """

    max_pending_frames: int = 2
    max_pose_jump_m: float = 1.0
    time_reset_s: float = 1.0
    max_state_age_s: float = 0.1

    def __post_init__(self) -> None:
        o = "PipelineSourceConfig"
        m = self.max_pending_frames
        if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= 1000:
            raise ConfigError(f"{o}.max_pending_frames must be an int in [1, 1000], got {m!r}")
        for name in ("max_pose_jump_m", "time_reset_s", "max_state_age_s"):
            check_positive(o, name, getattr(self, name))


class PipelineSource:
    """Live foothold source running :class:`MappingPipeline` (see the module docstring).

    Parameters
    ----------
    config : PipelineSourceConfig, optional
    pipeline_config : PipelineConfig, optional
        Settings of the pipeline built here (config section ``pipeline``).
    pipeline : MappingPipeline, optional
        An existing pipeline instead (then ``pipeline_config`` must be None).
    """

    name = "pipeline"

    def __init__(self, config: PipelineSourceConfig | None = None,
                 pipeline_config: PipelineConfig | None = None, *,
                 pipeline: MappingPipeline | None = None) -> None:
        self.config = config if config is not None else PipelineSourceConfig()
        if not isinstance(self.config, PipelineSourceConfig):
            raise ConfigError("PipelineSource: config must be a PipelineSourceConfig")
        if pipeline is not None and pipeline_config is not None:
            raise ConfigError("PipelineSource: pass pipeline_config or pipeline, not both")
        self.pipeline = pipeline if pipeline is not None else MappingPipeline(pipeline_config)
        self._states: deque[RobotState] = deque(maxlen=64)
        self._pending: deque[PointCloudFrame] = deque()
        self.counters: dict[str, int] = {
            "frames_received": 0, "frames_processed": 0, "frames_dropped": 0,
            "frames_out_of_order": 0, "frames_failed": 0, "pose_resets": 0, "time_resets": 0,
            "states_out_of_order": 0,
        }
        self._clear()

    def _clear(self) -> None:
        self._states.clear()
        self._pending.clear()
        self._newest_ns: int | None = None
        self._last_frame_ns: int | None = None
        self._last_base_xy: np.ndarray | None = None
        self._footholds: tuple[ConvexFoothold, ...] | None = None
        self._map_stamp_ns = 0
        self._drift = (0.0, 0.0)
        self._latency: dict[str, float] = {}

    # ------------------------------------------------------------------ input

    def _saw(self, stamp_ns: int) -> None:
        if self._newest_ns is None or stamp_ns > self._newest_ns:
            self._newest_ns = stamp_ns

    def on_robot_state(self, state: RobotState) -> None:
        """Keep the state (states older than the newest one kept are ignored)."""
        if self._states and state.header.stamp_ns < self._states[-1].header.stamp_ns:
            self.counters["states_out_of_order"] += 1
            return
        self._states.append(state)
        self._saw(state.header.stamp_ns)

    def on_point_cloud(self, frame: PointCloudFrame) -> None:
        """Queue the frame; a full queue drops its oldest frame (counted)."""
        self.counters["frames_received"] += 1
        if len(self._pending) >= self.config.max_pending_frames:
            self._pending.popleft()
            self.counters["frames_dropped"] += 1
        self._pending.append(frame)
        self._saw(frame.header.stamp_ns)

    @property
    def frames_handled(self) -> int:
        """Frames that left the queue: processed, dropped, failed or out of order."""
        c = self.counters
        return (c["frames_processed"] + c["frames_dropped"] + c["frames_failed"]
                + c["frames_out_of_order"])

    def newest_data_ns(self) -> int | None:
        """Stamp of the newest state or frame received (None before any)."""
        return self._newest_ns

    def warm_up(self, n_frames: int = 3) -> float:
        """Run the pipeline on synthetic frames (ground and a block), then forget them.

        The first frames through a fresh process pay one-time costs (torch
        kernel set-up, lazily imported modules, first calls into shapely and
        scipy): measured on the curb recording, the first frame took 162 ms
        and the next ones 80-120 ms against 50-70 ms in steady state under
        the same load. The service runs this before it binds its sockets, so
        those costs never land on a sensor's frames. The frames show flat
        ground with an L-shaped block of :data:`WARM_UP_BLOCK_M`
        (:func:`warm_up_frame`): on flat ground alone 4 of the compiled
        decomposition kernels (notch cuts, small-tau test, hulls) were still
        loaded on the first real frames, 10-25 ms each. Counters are unchanged;
        the map and the segmentation history are reset afterwards.

        Parameters
        ----------
        n_frames : int
            Synthetic frames (0.03 s apart) to process.

        Returns
        -------
        float
            Seconds of the slowest warm-up frame (the pipeline's own latency clock).
        """
        if isinstance(n_frames, bool) or not isinstance(n_frames, int) or n_frames < 0:
            raise ConfigError(f"warm_up: n_frames must be an int >= 0, got {n_frames!r}")
        worst = 0.0
        grid = self.pipeline.config.elevation
        for k in range(n_frames):
            frame = warm_up_frame(stamp_ns=30_000_000 * k, depth_m=0.5 * grid.length_m,
                                  block_m=WARM_UP_BLOCK_M)
            out = self.pipeline.process(frame, None, frame.header.stamp_ns * 1e-9)
            worst = max(worst, out.latency_s["total"])
        self.pipeline.reset()
        return worst

    def reset(self) -> None:
        """Forget the map, the drift estimate, queued frames and states (counters are kept)."""
        self.pipeline.reset()
        self._clear()

    # ------------------------------------------------------------------ processing

    def _state_for(self, stamp_ns: int) -> RobotState | None:
        best = None
        for s in self._states:
            if s.header.stamp_ns <= stamp_ns:
                best = s
        if best is None and self._states:
            best = self._states[0]  # all states are newer: the closest one
        if best is None or abs(stamp_ns - best.header.stamp_ns) * 1e-9 > \
                self.config.max_state_age_s:
            return None
        return best

    def _recover_time(self, frame: PointCloudFrame) -> bool:
        """Handle a frame stamped before the last processed one; True when it may proceed."""
        last = self._last_frame_ns
        stamp = frame.header.stamp_ns
        if last is None or stamp >= last:
            return True
        back_s = (last - stamp) * 1e-9
        if back_s > self.config.time_reset_s:
            self.counters["time_resets"] += 1
            log.warning("point cloud stamp went back %.3f s (restarted stream?): resetting the "
                        "map", back_s)
            self.pipeline.reset()
            self._last_base_xy = None
            return True
        self.counters["frames_out_of_order"] += 1
        log.warning("dropping an out-of-order point cloud (%.3f s older than the last one)",
                    back_s)
        return False

    def _check_pose_jump(self, frame: PointCloudFrame, state: RobotState | None) -> None:
        pose = state.base_pose if state is not None else frame.sensor_pose
        xy = np.asarray(pose[:2, 3], dtype=np.float64)
        prev = self._last_base_xy
        self._last_base_xy = xy
        if prev is None:
            return
        jump = float(np.hypot(*(xy - prev)))
        if jump > self.config.max_pose_jump_m:
            self.counters["pose_resets"] += 1
            log.warning("base pose jumped %.2f m between two frames (limit %.2f m): resetting "
                        "the map and the drift estimate", jump, self.config.max_pose_jump_m)
            self.pipeline.reset()

    def update(self, now_ns: int) -> SourceUpdate | None:
        """Process the newest pending frame (if any); the latest footholds, None before any."""
        if self._pending:
            frame = self._pending.pop()
            n_old = len(self._pending)
            if n_old:
                self.counters["frames_dropped"] += n_old
                self._pending.clear()
            self._process(frame, now_ns)
        if self._footholds is None:
            return None
        return SourceUpdate(footholds=self._footholds, map_stamp_ns=self._map_stamp_ns,
                            drift_offset_m=self._drift[0], drift_sigma_m=self._drift[1],
                            stage_latency_s=dict(self._latency))

    def _process(self, frame: PointCloudFrame, now_ns: int) -> None:
        if not self._recover_time(frame):
            return
        state = self._state_for(frame.header.stamp_ns)
        self._check_pose_jump(frame, state)
        if frame.points.shape[0] == 0:
            log.info("empty point cloud at %d ns: map kept", frame.header.stamp_ns)
        try:
            out = self.pipeline.process(frame, state, frame.header.stamp_ns * 1e-9)
        except FootholdsError as exc:
            self.counters["frames_failed"] += 1
            log.warning("pipeline rejected the point cloud at %d ns: %s", frame.header.stamp_ns,
                        exc)
            return
        if out.n_points_kept == 0 and frame.points.shape[0] > 0:
            # Only then the finiteness pass (0.4 ms per 14 400 points: not on every frame).
            if not np.isfinite(frame.points).all(axis=1).any():
                log.info("point cloud at %d ns holds no finite point: map kept",
                         frame.header.stamp_ns)
            else:
                log.info("no point of the cloud at %d ns survived the crop: map kept",
                         frame.header.stamp_ns)
        self._last_frame_ns = frame.header.stamp_ns
        self.counters["frames_processed"] += 1
        self._footholds = out.footholds
        self._map_stamp_ns = out.map_stamp_ns
        est = out.drift
        self._drift = (float(est.offset_m), float(est.sigma_m) if math.isfinite(est.sigma_m)
                       else 0.0)
        lat = dict(out.latency_s)
        lat["input_age"] = max(0.0, (now_ns - frame.header.stamp_ns) * 1e-9)
        self._latency = lat


#: Footprint of the warm-up block (odom x0, x1, y0, y1 of its two arms, m): an L, whose top
#: and whose surround (a region with a hole) are not convex, so the warm-up reaches the
#: decomposition's notch and hole cuts and the hulls (their compiled kernels load on first
#: use: 10-25 ms each on this machine, on the first real frames after a flat warm-up).
WARM_UP_BLOCK_ARMS_M = ((0.6, 0.9, -0.6, 0.6), (0.6, 1.15, 0.25, 0.6))


#: Height of the warm-up block (m): a curb's, steppable on top.
WARM_UP_BLOCK_M = 0.1


def _in_block(xy: np.ndarray) -> np.ndarray:
    inside = np.zeros(len(xy), dtype=bool)
    for x0, x1, y0, y1 in WARM_UP_BLOCK_ARMS_M:
        inside |= (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
    return inside


def warm_up_frame(*, stamp_ns: int = 0, rows: int = 90, cols: int = 160,
                  height_m: float = 1.0, pitch_rad: float = 0.7, depth_m: float = 2.0,
                  block_m: float = 0.0) -> PointCloudFrame:
    """A depth frame of the ground seen by a pinhole camera (for :meth:`PipelineSource.warm_up`).

    The camera (87 x 58 degree field of view, the D455's) sits ``height_m``
    above the ground at the odom origin, pitched down by ``pitch_rad``; pixels
    whose ray misses the ground within ``depth_m`` (sensor x) are NaN. With
    ``block_m > 0`` an L-shaped block of that height stands on the ground
    (:data:`WARM_UP_BLOCK_ARMS_M`): rays meeting its top see the top, rays
    that would reach the ground under it (they hit a side face) are NaN.

    Returns
    -------
    PointCloudFrame
        ``rows * cols`` points in row-major pixel order (``image_shape`` set).
    """
    u = np.tan(np.radians(87.0) / 2) * np.linspace(1.0, -1.0, cols)  # +y left at column 0
    v = np.tan(np.radians(58.0) / 2) * np.linspace(1.0, -1.0, rows)  # +z up at row 0
    V, U = np.meshgrid(v, u, indexing="ij")
    d = np.stack([np.ones_like(U), U, V], axis=-1).reshape(-1, 3)  # sensor frame, x forward
    c, s = math.cos(pitch_rad), math.sin(pitch_rad)
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # pitch down about +y
    down = d @ rot[2]  # odom z of each ray direction
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(down < -1e-6, height_m / -down, np.nan)
    pts = d * scale[:, None]
    if block_m > 0.0:
        if not block_m < height_m:
            raise ConfigError(f"warm_up_frame: block_m must be below height_m, got {block_m!r}")
        world = pts @ rot.T  # odom offsets from the camera; ground at z = -height_m
        top = pts * ((height_m - block_m) / height_m)  # the same rays, stopped at the top
        hit_top = _in_block((top @ rot.T)[:, :2]) & np.isfinite(scale)
        hidden = _in_block(world[:, :2]) & ~hit_top
        pts = np.where(hit_top[:, None], top, pts)
        pts[hidden] = np.nan
    pts[~(pts[:, 0] <= depth_m)] = np.nan
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[2, 3] = height_m
    return PointCloudFrame(Header(stamp_ns=int(stamp_ns), frame_id="warm_up"),
                           pts.astype(np.float32), pose, image_shape=(rows, cols))


def restamped(cloud: PointCloudFrame, state: RobotState | None, stamp_ns: int
              ) -> tuple[PointCloudFrame, RobotState | None]:
    """The frame and state with their stamps replaced (a recording replayed on a live clock;
    :func:`foothold_api.messages.restamp`)."""
    return restamp(cloud, stamp_ns), (None if state is None else restamp(state, stamp_ns))


def replay_into_service(
    service: MappingService,
    source: PipelineSource,
    frames: Iterable[tuple[PointCloudFrame, RobotState | None]],
    *,
    rate: float = 1.0,
    clock_ns: Callable[[], int] = time.monotonic_ns,
    should_stop: Callable[[], bool] = lambda: False,
    settle_timeout_s: float = 2.0,
) -> int:
    """Play recorded frames into a running service through its own state socket (loopback).

    The frames travel the live path (codec, socket, queue), restamped on
    ``clock_ns`` so that the published ages mean what they say.

    Parameters
    ----------
    service : MappingService
        Serving ``source``; stepped here between frames.
    source : PipelineSource
    frames : iterable of (PointCloudFrame, RobotState or None)
        In recording order, with their recorded stamps.
    rate : float
        1.0 plays at the recorded rate, 2.0 twice as fast; 0 as fast as the
        pipeline goes (each frame is processed before the next is sent).
    clock_ns, should_stop : callables
    settle_timeout_s : float
        Longest wait for the service to take one frame.

    Returns
    -------
    int
        Frames sent.
    """
    if not (rate >= 0.0 and math.isfinite(rate)):
        raise ConfigError(f"replay rate must be >= 0, got {rate!r}")
    sender = StateSender(service.endpoints.state)
    n = 0
    t0_rec: int | None = None
    t0 = 0
    try:
        for cloud, state in frames:
            if should_stop():
                break
            rec = cloud.header.stamp_ns
            if t0_rec is None:
                t0_rec, t0 = rec, clock_ns()
            if rate > 0:
                due = t0 + int((rec - t0_rec) / rate)
                while (now := clock_ns()) < due and not should_stop():
                    service.step(timeout_s=min((due - now) * 1e-9, 0.005))
            c, s = restamped(cloud, state, clock_ns())
            before = source.frames_handled
            deadline = clock_ns() + int(settle_timeout_s * 1e9)
            msgs: list[PointCloudFrame | RobotState] = [c] if s is None else [s, c]
            for msg in msgs:
                while not sender.send(msg) and clock_ns() < deadline:
                    service.step(timeout_s=0.01)  # the loopback connection is still opening
            # Step until the frame is processed (or dropped, or failed), then go on.
            while source.frames_handled == before and clock_ns() < deadline:
                service.step(timeout_s=0.002)
            n += 1
    finally:
        sender.close()
    return n
