"""Readers that turn recordings and files into :class:`~datasets.frames.DatasetFrame` s.

- :class:`RosbagReader`: ROS 1 ``.bag``, rosbag2 ``.db3`` / ``.mcap`` /
  directory; footholds' own recordings and other people's (configurable
  topic names and frame ids; sensor poses from ``/tf`` and ``/tf_static``
  through a small TF buffer when the exact pose topic is absent).
- :class:`PointCloudFolderReader`: a folder (or list) of PCD / PLY files
  with an optional pose file (see :mod:`datasets.pcd`).
- :class:`ElevationImageReader`: elevation images (PNG or ``.npy``).
- :func:`open_dataset`: picks the reader from the path.

Examples
--------
>>> import tempfile, pathlib, numpy as np
>>> from datasets.pcd import write_pcd
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> write_pcd(d / "000.pcd", np.array([[1.0, 0.0, 0.5]], np.float32))
>>> [f.cloud.points.tolist() for f in open_dataset(d)]
[[[1.0, 0.0, 0.5]]]
"""

from __future__ import annotations

import bisect
import json
import logging
import pathlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from datasets import schema
from datasets.errors import DatasetError
from datasets.frames import DatasetFrame, ElevationGrid, GroundTruth
from datasets.rosbag_io import BagSource
from datasets.transforms import TfBuffer, TransformLookupError
from foothold_api.config import check_nonnegative, check_positive
from foothold_api.messages import Header, PointCloudFrame, RobotState

__all__ = [
    "BagReaderConfig",
    "RosbagReader",
    "PointCloudFolderReader",
    "ElevationImageReader",
    "open_dataset",
    "OPTICAL_TO_BODY",
]

log = logging.getLogger(__name__)

#: Rotation taking optical-frame coordinates (z forward, x right, y down; REP 103)
#: to the body convention of PointCloudFrame (x forward, y left, z up).
OPTICAL_TO_BODY = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

PointsConvention = Literal["auto", "body", "optical"]


def to_body_convention(points: np.ndarray, T_odom_sensor: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Re-express an optical-frame cloud in the body convention (exact: a signed permutation).

    Returns the points (N, 3) float32 in the new frame and its pose ``T_odom_body``.
    """
    pts = np.ascontiguousarray(points[:, [2, 0, 1]], dtype=np.float32)
    pts[:, 1:] *= -1.0
    T = np.eye(4)
    T[:3, :3] = OPTICAL_TO_BODY.T
    return pts, T_odom_sensor @ T


def _is_optical(convention: str, frame_id: str) -> bool:
    if convention == "auto":
        return "optical" in frame_id
    return convention == "optical"


@dataclass(frozen=True)
class BagReaderConfig:
    """How a rosbag is turned into frames.

    Parameters
    ----------
    topics : Topics
        Topic names and frame ids (defaults: a footholds recording). For a
        RealSense driver bag, e.g. ``Topics(cloud="/camera/depth/color/points")``.
        When the cloud topic is absent and the bag has exactly one
        ``PointCloud2`` topic, that one is used.
    tf_tolerance_s : float
        How far outside the sampled range of a transform a cloud may be and
        still get the nearest sample.
    state_tolerance_s : float
        Maximum age of the state estimate attached to a frame.
    missing_pose : {"skip", "error"}
        What to do with a cloud whose sensor pose cannot be found.
    points_convention : {"auto", "body", "optical"}
        Axis convention of the cloud's frame. ``auto``: optical when the frame
        id contains ``optical`` (REP 103), body otherwise. Optical clouds are
        re-expressed in the body convention (x forward), exactly.
    strict : bool
        Raise on an unfinished recording instead of reading up to its last
        complete message.
    """

    topics: schema.Topics = field(default_factory=schema.Topics)
    tf_tolerance_s: float = 0.1
    state_tolerance_s: float = 0.1
    missing_pose: Literal["skip", "error"] = "skip"
    points_convention: PointsConvention = "auto"
    strict: bool = False

    def __post_init__(self) -> None:
        check_nonnegative("BagReaderConfig", "tf_tolerance_s", self.tf_tolerance_s)
        check_nonnegative("BagReaderConfig", "state_tolerance_s", self.state_tolerance_s)
        if self.missing_pose not in ("skip", "error"):
            raise DatasetError(f"BagReaderConfig.missing_pose: {self.missing_pose!r} is not one "
                               f"of ['skip', 'error']")
        if self.points_convention not in ("auto", "body", "optical"):
            raise DatasetError(f"BagReaderConfig.points_convention: {self.points_convention!r} "
                               f"is not one of ['auto', 'body', 'optical']")


class _Stamped:
    """Sorted stamped values with "latest at or before" lookup."""

    def __init__(self) -> None:
        self.stamps: list[int] = []
        self.values: list[Any] = []

    def add(self, stamp: int, value: Any) -> None:
        i = bisect.bisect_right(self.stamps, stamp)
        self.stamps.insert(i, stamp)
        self.values.insert(i, value)

    def at_or_before(self, stamp: int, max_age_ns: int) -> Any:
        i = bisect.bisect_right(self.stamps, stamp) - 1
        if i >= 0 and stamp - self.stamps[i] <= max_age_ns:
            return self.values[i]
        return None

    def exact(self, stamp: int) -> Any:
        i = bisect.bisect_left(self.stamps, stamp)
        if i < len(self.stamps) and self.stamps[i] == stamp:
            return self.values[i]
        return None

    def __len__(self) -> int:
        return len(self.stamps)


def _state(entry: tuple[Any, int, str] | None) -> RobotState | None:
    """RobotState of a ``(message, seq, where)`` entry of the first pass."""
    if entry is None:
        return None
    msg, seq, where = entry
    try:
        return schema.state_from_msg(msg, seq)
    except Exception as exc:  # MessageError or DatasetError from the validators
        raise DatasetError(f"{where}: invalid robot state: {exc}") from None


class RosbagReader:
    """Frames of a ROS 1 or ROS 2 recording.

    Parameters
    ----------
    path : path-like
        ``.bag``, ``.db3``, ``.mcap`` or a rosbag2 directory.
    config : BagReaderConfig, optional

    Attributes
    ----------
    terrain_json, info : str / dict or None
        Ground-truth terrain and recording description (footholds recordings).
    skipped : int
        Clouds dropped by the last iteration for want of a sensor pose.

    Notes
    -----
    Reading takes two passes: the first collects the small messages
    (transforms, states, poses, ground truth), the second decodes the clouds
    one at a time, so transforms recorded after a cloud still serve it and
    memory holds one cloud at a time.
    """

    def __init__(self, path: str | pathlib.Path, config: BagReaderConfig | None = None) -> None:
        self.config = config or BagReaderConfig()
        self.path = pathlib.Path(path)
        self.source = BagSource(self.path, strict=self.config.strict)
        self.cloud_topic = self._pick_cloud_topic()
        self.terrain_json: str | None = None
        self.info: dict[str, Any] | None = None
        self.skipped = 0

    def _pick_cloud_topic(self) -> str:
        topics = self.source.topics
        want = self.config.topics.cloud
        if want in topics:
            return want
        clouds = sorted(t for t, ty in topics.items() if ty == "sensor_msgs/msg/PointCloud2")
        listing = ", ".join(f"{t} ({ty})" for t, ty in sorted(topics.items())) or "none"
        if len(clouds) == 1:
            log.info("%s: cloud topic %s absent, using %s", self.path, want, clouds[0])
            return clouds[0]
        trunc = self.source.truncation
        note = (f" (the recording is unfinished: {self.source.file} is truncated at byte "
                f"{trunc.offset}: {trunc.reason})" if trunc is not None else "")
        raise DatasetError(f"{self.path}: no cloud topic {want!r}; topics: {listing}{note}")

    def _first_pass(self) -> dict[str, Any]:
        tp = self.config.topics
        tf = TfBuffer(self.config.tf_tolerance_s)
        states, truth_states = _Stamped(), _Stamped()
        poses: dict[int, np.ndarray] = {}
        truth_poses: dict[int, np.ndarray] = {}
        wanted = {tp.tf, tp.tf_static, tp.state, tp.sensor_pose, tp.truth_state,
                  tp.truth_sensor_pose, tp.terrain, tp.info} - {self.cloud_topic}
        n_state = {tp.state: 0, tp.truth_state: 0}
        for raw in self.source.messages(wanted & set(self.source.topics)):
            msg = self.source.deserialize(raw)
            if raw.topic in (tp.tf, tp.tf_static) and raw.msgtype == "tf2_msgs/msg/TFMessage":
                for stamp, parent, child, T in schema.tf_from_msg(msg, raw.where):
                    if raw.topic == tp.tf_static:
                        tf.add_static(parent, child, T)
                    else:
                        tf.add(parent, child, stamp, T)
            elif raw.topic in (tp.state, tp.truth_state) and raw.msgtype == schema.ROBOT_STATE_TYPE:
                # Converted (and validated) lazily: only the states frames use.
                stamp = schema.stamp_to_ns(msg.header.stamp)
                (states if raw.topic == tp.state else truth_states).add(
                    stamp, (msg, n_state[raw.topic], raw.where))
                n_state[raw.topic] += 1
            elif (raw.topic in (tp.sensor_pose, tp.truth_sensor_pose)
                  and raw.msgtype == schema.POSE_MATRIX_TYPE):
                stamp, _, _, T = schema.matrix_from_msg(msg)
                (poses if raw.topic == tp.sensor_pose else truth_poses)[stamp] = T
            elif raw.topic == tp.terrain and raw.msgtype == "std_msgs/msg/String":
                self.terrain_json = msg.data
            elif raw.topic == tp.info and raw.msgtype == "std_msgs/msg/String":
                try:
                    self.info = json.loads(msg.data)
                except json.JSONDecodeError as exc:
                    raise DatasetError(f"{raw.where}: recording info is not JSON: {exc}") from None
        return {"tf": tf, "states": states, "truth_states": truth_states, "poses": poses,
                "truth_poses": truth_poses}

    def __iter__(self) -> Iterator[DatasetFrame]:
        cfg = self.config
        tp = cfg.topics
        ctx = self._first_pass()
        tf: TfBuffer = ctx["tf"]
        state_age = int(round(cfg.state_tolerance_s * 1e9))
        self.skipped = 0
        index = 0
        for raw in self.source.messages({self.cloud_topic}):
            if raw.msgtype != "sensor_msgs/msg/PointCloud2":
                raise DatasetError(f"{raw.where}: expected sensor_msgs/msg/PointCloud2, "
                                   f"got {raw.msgtype}")
            msg = self.source.deserialize(raw)
            stamp = schema.stamp_to_ns(msg.header.stamp)
            frame_id = tp.sensor_frame or msg.header.frame_id.lstrip("/")
            points, shape = schema.cloud_from_msg(msg, raw.where)
            pose = ctx["poses"].get(stamp)
            if pose is None:
                try:
                    pose = tf.lookup(tp.odom_frame, frame_id, stamp)
                except TransformLookupError as exc:
                    if cfg.missing_pose == "error":
                        raise DatasetError(f"{raw.where}: no sensor pose: {exc}") from None
                    self.skipped += 1
                    log.warning("%s: skipped, no sensor pose: %s", raw.where, exc)
                    continue
            if _is_optical(cfg.points_convention, frame_id):
                points, pose = to_body_convention(points, pose)
            try:
                cloud = PointCloudFrame(Header(index, stamp, frame_id), points, pose, shape)
            except Exception as exc:
                raise DatasetError(f"{raw.where}: invalid cloud: {exc}") from None
            state = _state(ctx["states"].at_or_before(stamp, state_age))
            truth = None
            t_pose = ctx["truth_poses"].get(stamp)
            t_state = _state(ctx["truth_states"].at_or_before(stamp, state_age))
            if t_pose is not None or t_state is not None or self.terrain_json is not None:
                truth = GroundTruth(t_pose, t_state, self.terrain_json)
            yield DatasetFrame(index, cloud, state, truth, None, raw.where)
            index += 1
        if self.source.truncation is not None:
            log.warning("%s: read %d frames up to byte %d, where the recording is unfinished",
                        self.path, index, self.source.truncation.offset)


def _natural_key(p: pathlib.Path) -> list[Any]:
    import re

    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


class PointCloudFolderReader:
    """Frames of a sequence of PCD / PLY files.

    Parameters
    ----------
    files : path-like or sequence of paths
        A folder (its ``*.pcd`` and ``*.ply`` files, in natural name order)
        or an explicit list.
    pose_file : path-like, optional
        Poses of the sensor in odom, one line per file (format in
        :mod:`datasets.pcd`). Default: ``poses.txt`` in the folder if it
        exists; without one every pose is the identity.
    frame_period_s : float
        Stamp spacing when there is no pose file.
    sensor_frame : str
        Frame id given to the clouds.
    points_convention : {"body", "optical"}
        Axis convention of the files' points (optical clouds are re-expressed).
    """

    def __init__(
        self,
        files: str | pathlib.Path | Sequence[str | pathlib.Path],
        *,
        pose_file: str | pathlib.Path | None = None,
        frame_period_s: float = 0.1,
        sensor_frame: str = "camera",
        points_convention: Literal["body", "optical"] = "body",
    ) -> None:
        from datasets.pcd import read_pose_file

        check_positive("PointCloudFolderReader", "frame_period_s", frame_period_s)
        if points_convention not in ("body", "optical"):
            raise DatasetError(f"points_convention: {points_convention!r} is not one of "
                               f"['body', 'optical']")
        if isinstance(files, str | pathlib.Path):
            folder = pathlib.Path(files)
            if not folder.is_dir():
                raise DatasetError(f"{folder}: not a folder")
            self.files = sorted([p for p in folder.iterdir()
                                 if p.suffix.lower() in (".pcd", ".ply")], key=_natural_key)
            if pose_file is None and (folder / "poses.txt").exists():
                pose_file = folder / "poses.txt"
            if not self.files:
                raise DatasetError(f"{folder}: no .pcd or .ply files")
        else:
            self.files = [pathlib.Path(f) for f in files]
            if not self.files:
                raise DatasetError("PointCloudFolderReader: empty file list")
        self.poses = None
        if pose_file is not None:
            self.poses = read_pose_file(pose_file)
            if len(self.poses) != len(self.files):
                raise DatasetError(f"{pose_file}: {len(self.poses)} poses for "
                                   f"{len(self.files)} point-cloud files")
        self.period_ns = int(round(frame_period_s * 1e9))
        self.sensor_frame = sensor_frame
        self.points_convention = points_convention

    def __len__(self) -> int:
        return len(self.files)

    def __iter__(self) -> Iterator[DatasetFrame]:
        from datasets.pcd import read_points

        for i, path in enumerate(self.files):
            points, shape = read_points(path)
            if self.poses is not None:
                stamp, pose = self.poses[i]
            else:
                stamp, pose = i * self.period_ns, np.eye(4)
            if self.points_convention == "optical":
                points, pose = to_body_convention(points, pose)
            cloud = PointCloudFrame(Header(i, stamp, self.sensor_frame), points, pose, shape)
            yield DatasetFrame(i, cloud, source=str(path))


class ElevationImageReader:
    """Frames of elevation images (PNG grey levels or ``.npy`` heights).

    Each image becomes one frame whose cloud holds the cell centres
    ``(x, y, h)`` in ``odom`` (identity sensor pose, ``image_shape`` the image
    shape, NaN for unknown cells); ``frame.elevation`` holds the grid.

    Parameters
    ----------
    files : path-like or sequence of paths
        One image, a folder of images (natural name order), or a list.
    resolution_m, height_scale_m, height_offset_m : float, optional
        See :func:`datasets.elevation.read_elevation_image`; looked up in a
        ``terrain_specs.json`` beside a PNG when not given.
    alpha_as_nan : bool
        PNG pixels with alpha < 0.5 become unknown (grid_map demo convention).
    frame_period_s : float
        Stamp spacing.
    """

    def __init__(
        self,
        files: str | pathlib.Path | Sequence[str | pathlib.Path],
        *,
        resolution_m: float | None = None,
        height_scale_m: float | None = None,
        height_offset_m: float = 0.0,
        alpha_as_nan: bool = False,
        frame_period_s: float = 0.1,
    ) -> None:
        check_positive("ElevationImageReader", "frame_period_s", frame_period_s)
        if isinstance(files, str | pathlib.Path):
            p = pathlib.Path(files)
            if p.is_dir():
                self.files = sorted([q for q in p.iterdir()
                                     if q.suffix.lower() in (".png", ".npy")], key=_natural_key)
                if not self.files:
                    raise DatasetError(f"{p}: no .png or .npy files")
            else:
                self.files = [p]
        else:
            self.files = [pathlib.Path(f) for f in files]
        self.resolution_m = resolution_m
        self.height_scale_m = height_scale_m
        self.height_offset_m = height_offset_m
        self.alpha_as_nan = alpha_as_nan
        self.period_ns = int(round(frame_period_s * 1e9))

    def __len__(self) -> int:
        return len(self.files)

    def __iter__(self) -> Iterator[DatasetFrame]:
        from datasets.elevation import read_elevation_image

        for i, path in enumerate(self.files):
            grid: ElevationGrid = read_elevation_image(
                path, resolution_m=self.resolution_m, height_scale_m=self.height_scale_m,
                height_offset_m=self.height_offset_m, alpha_as_nan=self.alpha_as_nan)
            cloud = PointCloudFrame(Header(i, i * self.period_ns, "odom"),
                                    grid.points().astype(np.float32), np.eye(4),
                                    grid.heights_m.shape)
            yield DatasetFrame(i, cloud, elevation=grid, source=str(path))


def open_dataset(path: str | pathlib.Path, **kwargs: Any
                 ) -> RosbagReader | PointCloudFolderReader | ElevationImageReader:
    """The reader for ``path``, chosen by its suffix or content.

    ``.bag``, ``.db3``, ``.mcap`` and rosbag2 directories -> :class:`RosbagReader`
    (``kwargs`` become its :class:`BagReaderConfig`, ``topics`` may be a
    mapping); ``.pcd`` / ``.ply`` files and folders of them ->
    :class:`PointCloudFolderReader`; ``.png`` / ``.npy`` files and folders of
    them -> :class:`ElevationImageReader`.
    """
    p = pathlib.Path(path)
    if not p.exists():
        raise DatasetError(f"{p}: no such file or directory")
    suffixes: set[str]
    if p.is_dir():
        suffixes = {q.suffix.lower() for q in p.iterdir()}
    else:
        suffixes = {p.suffix.lower()}
    if p.is_dir() and (suffixes & {".mcap", ".db3"} or (p / "metadata.yaml").exists()) \
            or suffixes & {".bag", ".db3", ".mcap"} and p.is_file():
        topics = kwargs.pop("topics", None)
        if isinstance(topics, dict):
            topics = schema.Topics(**topics)
        cfg = BagReaderConfig(topics=topics or schema.Topics(), **kwargs)
        return RosbagReader(p, cfg)
    if suffixes & {".pcd", ".ply"}:
        return PointCloudFolderReader(p if p.is_dir() else [p], **kwargs)
    if suffixes & {".png", ".npy"}:
        return ElevationImageReader(p, **kwargs)
    raise DatasetError(f"{p}: no reader for this path (expected a rosbag, .pcd/.ply files or "
                       f"elevation images)")
