"""Write footholds recordings: rosbag2 with MCAP storage, through ``rosbags``.

The layout (topics, types) is described in :mod:`datasets.schema`. The
recorder is deterministic: every stamp comes from the messages it is given
(none from the wall clock), and neither rosbags' ``metadata.yaml`` nor its
MCAP header holds a creation time (the MCAP header names the writer library
and its version only), so the same inputs give the same bytes.

So that a recorder that is killed loses at most the frame it was writing,
each camera frame closes the MCAP chunk it is in and flushes the file
(rosbags otherwise buffers up to 1 MiB in memory); the readers recover such
an unfinished file up to its last complete chunk.

Examples
--------
>>> import tempfile, pathlib, numpy as np
>>> from foothold_api.messages import Header, PointCloudFrame
>>> out = pathlib.Path(tempfile.mkdtemp()) / "rec"
>>> cloud = PointCloudFrame(Header(0, 0, "camera"), np.zeros((4, 3), np.float32), np.eye(4))
>>> with Recorder(out, T_base_sensor=np.eye(4)) as rec:
...     rec.write_cloud(cloud)
>>> sorted(p.name for p in out.iterdir())
['metadata.yaml', 'rec.mcap']
"""

from __future__ import annotations

import logging
import pathlib
from types import TracebackType
from typing import Any

import numpy as np

from datasets import schema
from datasets.errors import DatasetError
from foothold_api.messages import PointCloudFrame, RobotState

__all__ = ["Recorder"]

log = logging.getLogger(__name__)


def _static_qos() -> list[Any]:
    """QoS of ``/tf_static`` as ROS 2 offers it: reliable, transient local, keep last 1."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    zero = QosTime(0, 0)
    return [Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
                zero, zero, QosLiveliness.AUTOMATIC, zero, False)]


class Recorder:
    """Writes a footholds recording (a rosbag2 directory with one MCAP file).

    Parameters
    ----------
    path : path-like
        The bag directory to create (``PATH/metadata.yaml`` and
        ``PATH/<name>.mcap``); it must not exist.
    T_base_sensor : (4, 4) array
        Camera extrinsics, written once on ``/tf_static``.
    terrain_json : str, optional
        Ground-truth terrain description, written once at ``start_stamp_ns``.
    info : dict, optional
        JSON-serialisable description of the recording (seed, terrain name,
        camera settings); written once on the info topic and into
        ``metadata.yaml``'s ``custom_data``.
    topics : Topics
        Topic names and frame ids.
    start_stamp_ns : int
        Stamp of the once-only messages (static transform, terrain, info).
    flush_each_frame : bool
        Close the MCAP chunk and flush after every cloud (see module notes).
    sensor_frame : str
        Frame id of the camera; every cloud's ``header.frame_id`` must be it.

    Raises
    ------
    DatasetError
        If ``path`` exists or the arguments are malformed.
    """

    def __init__(
        self,
        path: str | pathlib.Path,
        *,
        T_base_sensor: np.ndarray,
        terrain_json: str | None = None,
        info: dict[str, Any] | None = None,
        topics: schema.Topics | None = None,
        start_stamp_ns: int = 0,
        flush_each_frame: bool = True,
        sensor_frame: str = "camera",
    ) -> None:
        self.path = pathlib.Path(path)
        if self.path.exists():
            raise DatasetError(f"{self.path}: exists already; recordings are never overwritten")
        if self.path.suffix.lower() in (".mcap", ".db3", ".bag"):
            raise DatasetError(
                f"{self.path}: a rosbag2 recording is a folder; give a folder name (the MCAP "
                f"file inside is named after it: {self.path.stem}/{self.path.stem}.mcap)")
        T = np.asarray(T_base_sensor, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise DatasetError("Recorder.T_base_sensor: expected a finite 4x4 matrix")
        if isinstance(start_stamp_ns, bool) or int(start_stamp_ns) != start_stamp_ns \
                or start_stamp_ns < 0:
            raise DatasetError(f"Recorder.start_stamp_ns must be an int >= 0, "
                               f"got {start_stamp_ns!r}")
        self.T_base_sensor = T
        self.terrain_json = terrain_json
        self.info = dict(info or {})
        self.topics = topics or schema.Topics()
        self.start_stamp_ns = int(start_stamp_ns)
        self.flush_each_frame = flush_each_frame
        if not sensor_frame or sensor_frame.startswith("/"):
            raise DatasetError(f"Recorder.sensor_frame: bad frame id {sensor_frame!r}")
        self.sensor_frame = sensor_frame
        self._store = schema.typestore()
        self._writer: Any = None
        self._conns: dict[str, Any] = {}
        self._last_stamp = self.start_stamp_ns
        self.frames_written = 0
        self.states_written = 0

    # -- lifecycle -----------------------------------------------------------------

    def open(self) -> Recorder:
        """Create the bag and write the once-only messages."""
        from rosbags.rosbag2 import StoragePlugin, Writer

        if self._writer is not None:
            raise DatasetError(f"{self.path}: recorder already open")
        writer = Writer(self.path, version=Writer.VERSION_LATEST,
                        storage_plugin=StoragePlugin.MCAP)
        if self.info:
            writer.set_custom_data("footholds.recording_info", schema.info_json(self.info))
        writer.open()
        self._writer = writer
        tp = self.topics
        plan = [
            ("info", tp.info, "std_msgs/msg/String", ()),
            ("terrain", tp.terrain, "std_msgs/msg/String", ()),
            ("tf_static", tp.tf_static, "tf2_msgs/msg/TFMessage", _static_qos()),
            ("tf", tp.tf, "tf2_msgs/msg/TFMessage", ()),
            ("state", tp.state, schema.ROBOT_STATE_TYPE, ()),
            ("truth_state", tp.truth_state, schema.ROBOT_STATE_TYPE, ()),
            ("sensor_pose", tp.sensor_pose, schema.POSE_MATRIX_TYPE, ()),
            ("truth_sensor_pose", tp.truth_sensor_pose, schema.POSE_MATRIX_TYPE, ()),
            ("cloud", tp.cloud, "sensor_msgs/msg/PointCloud2", ()),
        ]
        if len({p[1] for p in plan}) != len(plan):
            raise DatasetError(f"{self.path}: two streams share a topic name in {tp}")
        for key, topic, msgtype, qos in plan:
            self._conns[key] = writer.add_connection(topic, msgtype, typestore=self._store,
                                                     offered_qos_profiles=qos)
        t0 = self.start_stamp_ns
        if self.info:
            self._write("info", t0, schema.string_msg(schema.info_json(self.info), self._store),
                        "std_msgs/msg/String")
        if self.terrain_json is not None:
            self._write("terrain", t0, schema.string_msg(self.terrain_json, self._store),
                        "std_msgs/msg/String")
        self._write("tf_static", t0,
                    schema.tf_msg([(t0, tp.base_frame, self.sensor_frame, self.T_base_sensor)],
                                  self._store),
                    "tf2_msgs/msg/TFMessage")
        return self

    def close(self) -> None:
        """Finish the MCAP file (index, statistics, footer) and write ``metadata.yaml``."""
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        writer.close()
        log.info("wrote %s: %d frames, %d states", self.path, self.frames_written,
                 self.states_written)

    def __enter__(self) -> Recorder:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        # What was written is valid even if the caller failed: finish the file.
        self.close()

    # -- writing ---------------------------------------------------------------------

    def _write(self, key: str, stamp_ns: int, msg: Any, msgtype: str) -> None:
        if self._writer is None:
            raise DatasetError(f"{self.path}: recorder is not open")
        if stamp_ns < self._last_stamp:
            raise DatasetError(
                f"{self.path}: stamps must not go back in time ({stamp_ns} ns after "
                f"{self._last_stamp} ns)"
            )
        self._last_stamp = stamp_ns
        data = self._store.serialize_cdr(msg, msgtype)
        self._writer.write(self._conns[key], stamp_ns, data)

    def write_state(self, state: RobotState, truth: RobotState | None = None) -> None:
        """Record the estimated state (and ``/tf`` ``odom -> base``) and optionally the truth.

        Parameters
        ----------
        state : RobotState
            Estimate, ``header.frame_id`` the odom frame.
        truth : RobotState, optional
            True state at the same stamp, ``header.frame_id`` the world frame.
        """
        if not isinstance(state, RobotState):
            raise DatasetError("Recorder.write_state: expected a RobotState")
        t = state.header.stamp_ns
        tp = self.topics
        self._write("tf", t, schema.tf_msg([(t, tp.odom_frame, tp.base_frame, state.base_pose)],
                                           self._store), "tf2_msgs/msg/TFMessage")
        self._write("state", t, schema.state_to_msg(state, self._store), schema.ROBOT_STATE_TYPE)
        if truth is not None:
            if not isinstance(truth, RobotState):
                raise DatasetError("Recorder.write_state: truth must be a RobotState")
            if truth.header.stamp_ns != t:
                raise DatasetError("Recorder.write_state: truth and estimate stamps differ")
            self._write("truth_state", t, schema.state_to_msg(truth, self._store),
                        schema.ROBOT_STATE_TYPE)
        self.states_written += 1

    def write_cloud(self, frame: PointCloudFrame, true_sensor_pose: np.ndarray | None = None
                    ) -> None:
        """Record one camera frame, its exact estimated pose and optionally the true pose.

        Parameters
        ----------
        frame : PointCloudFrame
            Points in the sensor frame, ``sensor_pose`` the estimated ``T_odom_sensor``.
        true_sensor_pose : (4, 4) array, optional
            True ``T_world_sensor``.
        """
        if not isinstance(frame, PointCloudFrame):
            raise DatasetError("Recorder.write_cloud: expected a PointCloudFrame")
        t = frame.header.stamp_ns
        tp = self.topics
        sensor = frame.header.frame_id
        if sensor != self.sensor_frame:
            raise DatasetError(f"Recorder.write_cloud: cloud frame_id {sensor!r} is not the "
                               f"recorder's sensor_frame {self.sensor_frame!r}")
        self._write("sensor_pose", t,
                    schema.matrix_msg(t, tp.odom_frame, sensor, frame.sensor_pose, self._store),
                    schema.POSE_MATRIX_TYPE)
        if true_sensor_pose is not None:
            self._write("truth_sensor_pose", t,
                        schema.matrix_msg(t, tp.world_frame, sensor, true_sensor_pose,
                                          self._store),
                        schema.POSE_MATRIX_TYPE)
        self._write("cloud", t, schema.cloud_to_msg(frame, self._store),
                    "sensor_msgs/msg/PointCloud2")
        self.frames_written += 1
        if self.flush_each_frame:
            self.flush()

    def flush(self) -> None:
        """Close the pending MCAP chunk and flush it to the file.

        Uses the rosbags MCAP storage writer's chunking (``close_chunk``); with
        another rosbags version that lacks it the data stays buffered until
        rosbags' own 1 MiB threshold.
        """
        flush_mcap_writer(self._writer)


def flush_mcap_writer(writer: Any) -> None:
    """Close a rosbags rosbag2 writer's pending MCAP chunk and flush it to the file.

    Uses the MCAP storage writer's chunking (``close_chunk``); with a rosbags
    version that lacks it the data stays buffered until rosbags' own 1 MiB
    threshold. ``writer`` may be None (nothing to flush).
    """
    storage = getattr(writer, "storage", None)
    close_chunk = getattr(storage, "close_chunk", None)
    chunk = getattr(storage, "chunk", None)
    if close_chunk is None or chunk is None:
        return
    if chunk.bio.tell():
        close_chunk()
    bio = getattr(storage, "bio", None)
    if bio is not None:
        bio.flush()
