"""The on-disk schema of footholds recordings: topics, message types, conversions.

A footholds recording is a rosbag2 with MCAP storage. It uses standard ROS 2
message types where one exists, so ROS tools and Foxglove open it, and two
small custom types (their definitions are embedded in the MCAP schema
records, so any reader can decode them without this package):

============================================  ===================================  ===========
topic (default)                               type                                 rate
============================================  ===================================  ===========
``/camera/points``                            ``sensor_msgs/msg/PointCloud2``      camera
``/tf``                                       ``tf2_msgs/msg/TFMessage``           state
``/tf_static``                                ``tf2_msgs/msg/TFMessage``           once
``/footholds/state``                          ``footholds_msgs/msg/RobotState``    state
``/footholds/sensor_pose``                    ``footholds_msgs/msg/PoseMatrix``    camera
``/footholds/ground_truth/state``             ``footholds_msgs/msg/RobotState``    state
``/footholds/ground_truth/sensor_pose``       ``footholds_msgs/msg/PoseMatrix``    camera
``/footholds/ground_truth/terrain``           ``std_msgs/msg/String``              once
``/footholds/recording_info``                 ``std_msgs/msg/String``              once
============================================  ===================================  ===========

``/tf`` carries the *estimated* ``odom -> base`` transform and ``/tf_static``
``base -> camera``. Quaternions lose the last bits of a rotation matrix, so
the exact matrices also travel as ``PoseMatrix`` (row-major ``float64[16]``):
readers of footholds recordings use those and are bit-exact; readers of other
people's recordings fall back to ``/tf``.

The cloud's points are ``float32`` x, y, z in the camera frame (x forward,
y left, z up, as :class:`~foothold_api.messages.PointCloudFrame`); organised
clouds (``height > 1``) keep the image shape; invalid pixels are NaN.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from datasets.errors import DatasetError
from foothold_api.messages import Header, PointCloudFrame, RobotState

__all__ = [
    "Topics",
    "POSE_MATRIX_MSG",
    "ROBOT_STATE_MSG",
    "POSE_MATRIX_TYPE",
    "ROBOT_STATE_TYPE",
    "typestore",
    "stamp_to_ns",
    "ns_to_time",
    "cloud_to_msg",
    "cloud_from_msg",
    "matrix_msg",
    "matrix_from_msg",
    "state_to_msg",
    "state_from_msg",
    "tf_msg",
    "tf_from_msg",
    "string_msg",
]

POSE_MATRIX_TYPE = "footholds_msgs/msg/PoseMatrix"
ROBOT_STATE_TYPE = "footholds_msgs/msg/RobotState"

#: ``footholds_msgs/msg/PoseMatrix``: an exact pose, ``T_parent_child``.
POSE_MATRIX_MSG = """\
# T_parent_child as a row-major 4x4 homogeneous matrix; metres.
# header.frame_id is the parent frame, header.stamp the time it refers to.
std_msgs/Header header
string child_frame_id
float64[16] matrix
"""

#: ``footholds_msgs/msg/RobotState``: mirrors foothold_api.messages.RobotState.
ROBOT_STATE_MSG = """\
# Robot state; header.frame_id is the world frame of the estimate (odom) or
# of the simulator (world). Poses are row-major 4x4 homogeneous matrices.
uint8 STANCE_LEFT=0
uint8 STANCE_RIGHT=1
std_msgs/Header header
float64[16] base_pose
# [vx, vy, vz] in the world frame, [wx, wy, wz] in the base frame.
float64[6] base_twist
# Foot frames: origin at the toe-heel midpoint on the sole, x to the toe.
float64[16] left_foot_pose
float64[16] right_foot_pose
uint8 stance
bool left_contact
bool right_contact
"""


@dataclass(frozen=True)
class Topics:
    """Topic names and frame ids of a recording (recorder and readers share them).

    Parameters
    ----------
    cloud : str
        ``sensor_msgs/PointCloud2`` topic.
    tf, tf_static : str
        ``tf2_msgs/TFMessage`` topics (dynamic and static).
    state, sensor_pose : str
        Estimated robot state and exact estimated ``T_odom_sensor``.
    truth_state, truth_sensor_pose, terrain : str
        Ground truth: true robot state, true ``T_world_sensor``, terrain JSON.
    info : str
        JSON description of the recording (seed, terrain name, camera...).
    odom_frame, base_frame, world_frame : str
        Frame ids of the estimator's world, the robot base and the simulator's world.
    sensor_frame : str
        Frame id of the cloud; empty means "the cloud header's frame_id".
    """

    cloud: str = "/camera/points"
    tf: str = "/tf"
    tf_static: str = "/tf_static"
    state: str = "/footholds/state"
    sensor_pose: str = "/footholds/sensor_pose"
    truth_state: str = "/footholds/ground_truth/state"
    truth_sensor_pose: str = "/footholds/ground_truth/sensor_pose"
    terrain: str = "/footholds/ground_truth/terrain"
    info: str = "/footholds/recording_info"
    odom_frame: str = "odom"
    base_frame: str = "base"
    world_frame: str = "world"
    sensor_frame: str = ""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, str):
                raise DatasetError(f"Topics.{f.name}: expected a str, got {v!r}")
            if f.name.endswith("_frame"):
                if v.startswith("/") or " " in v:
                    raise DatasetError(f"Topics.{f.name}: frame ids have no '/' prefix or "
                                       f"spaces, got {v!r}")
            elif not v.startswith("/"):
                raise DatasetError(f"Topics.{f.name}: topic names start with '/', got {v!r}")
        for name in ("odom_frame", "base_frame", "world_frame"):
            if not getattr(self, name):
                raise DatasetError(f"Topics.{name} must not be empty")


@functools.cache
def typestore() -> Any:
    """ROS 2 (Jazzy) typestore with the footholds message types registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    types.update(get_types_from_msg(POSE_MATRIX_MSG, POSE_MATRIX_TYPE))
    types.update(get_types_from_msg(ROBOT_STATE_MSG, ROBOT_STATE_TYPE))
    store.register(types)
    return store


def stamp_to_ns(stamp: Any) -> int:
    """Integer nanoseconds of a ``builtin_interfaces/Time``."""
    sec, nsec = int(stamp.sec), int(stamp.nanosec)
    if sec < 0 or not 0 <= nsec < 10**9:
        raise DatasetError(f"invalid stamp sec={sec} nanosec={nsec}")
    return sec * 10**9 + nsec


def ns_to_time(stamp_ns: int, store: Any) -> Any:
    """``builtin_interfaces/msg/Time`` of integer nanoseconds."""
    Time = store.types["builtin_interfaces/msg/Time"]
    return Time(sec=int(stamp_ns // 10**9), nanosec=int(stamp_ns % 10**9))


def _header(stamp_ns: int, frame_id: str, store: Any) -> Any:
    return store.types["std_msgs/msg/Header"](stamp=ns_to_time(stamp_ns, store), frame_id=frame_id)


def cloud_to_msg(frame: PointCloudFrame, store: Any) -> Any:
    """``sensor_msgs/PointCloud2`` of a frame: float32 x, y, z, organised if it has a shape."""
    PointField = store.types["sensor_msgs/msg/PointField"]
    pts = np.ascontiguousarray(frame.points, dtype="<f4")
    rows, cols = frame.image_shape if frame.image_shape is not None else (1, pts.shape[0])
    fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
              for i, n in enumerate("xyz")]
    return store.types["sensor_msgs/msg/PointCloud2"](
        header=_header(frame.header.stamp_ns, frame.header.frame_id, store),
        height=rows,
        width=cols,
        fields=fields,
        is_bigendian=False,
        point_step=12,
        row_step=12 * cols,
        data=pts.reshape(-1).view(np.uint8),
        is_dense=bool(not np.isnan(pts).any()),
    )


_FIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def cloud_from_msg(msg: Any, where: str) -> tuple[np.ndarray, tuple[int, int] | None]:
    """Points (N, 3) float32 and image shape (or None) of a ``PointCloud2``.

    Any layout with x, y, z fields of a numeric type is accepted (padding,
    extra fields such as rgb or intensity, big-endian data); infinite values
    become NaN. ``where`` names the message in errors.
    """
    names = {f.name: f for f in msg.fields}
    missing = [n for n in "xyz" if n not in names]
    if missing:
        have = ", ".join(sorted(names)) or "none"
        raise DatasetError(f"{where}: PointCloud2 has no field(s) {missing} (fields: {have})")
    h, w, step, row_step = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if h * w == 0:
        return np.zeros((0, 3), np.float32), None
    if step <= 0 or row_step < w * step or data.size < (h - 1) * row_step + w * step:
        raise DatasetError(
            f"{where}: PointCloud2 data of {data.size} bytes does not hold {h}x{w} points of "
            f"{step} bytes (row_step {row_step})"
        )
    end = ">" if msg.is_bigendian else "<"
    formats = []
    offsets = []
    for n in "xyz":
        f = names[n]
        if f.datatype not in _FIELD_DTYPES:
            raise DatasetError(f"{where}: field {n!r} has unknown datatype {f.datatype}")
        fmt = np.dtype(end + _FIELD_DTYPES[f.datatype])
        if f.offset + fmt.itemsize > step:
            raise DatasetError(f"{where}: field {n!r} at offset {f.offset} overruns point_step")
        formats.append(fmt)
        offsets.append(int(f.offset))
    fast = (step == 12 and row_step == 12 * w and offsets == [0, 4, 8]
            and all(f == np.dtype("<f4") for f in formats))
    if fast:
        pts = data[: h * w * 12].view("<f4").reshape(-1, 3).astype(np.float32, copy=True)
    else:
        rec = np.dtype({"names": ["x", "y", "z"], "formats": formats, "offsets": offsets,
                        "itemsize": step})
        rows = np.lib.stride_tricks.as_strided(data, shape=(h, w * step), strides=(row_step, 1))
        arr = np.ascontiguousarray(rows).view(rec).reshape(-1)
        pts = np.column_stack([arr["x"], arr["y"], arr["z"]]).astype(np.float32)
    bad = ~np.isfinite(pts)
    if bad.any():
        pts[bad] = np.nan
    return pts, ((h, w) if h > 1 else None)


def matrix_msg(stamp_ns: int, parent: str, child: str, T: np.ndarray, store: Any) -> Any:
    """``footholds_msgs/PoseMatrix`` of ``T_parent_child``."""
    M = np.ascontiguousarray(T, dtype=np.float64)
    if M.shape != (4, 4):
        raise DatasetError(f"pose matrix must be 4x4, got {M.shape}")
    return store.types[POSE_MATRIX_TYPE](header=_header(stamp_ns, parent, store),
                                         child_frame_id=child, matrix=M.reshape(16).copy())


def matrix_from_msg(msg: Any) -> tuple[int, str, str, np.ndarray]:
    """``(stamp_ns, parent, child, T (4, 4))`` of a ``PoseMatrix``."""
    T = np.array(msg.matrix, dtype=np.float64).reshape(4, 4)
    return stamp_to_ns(msg.header.stamp), msg.header.frame_id, msg.child_frame_id, T


def state_to_msg(state: RobotState, store: Any) -> Any:
    """``footholds_msgs/RobotState`` of a :class:`RobotState`."""
    Msg = store.types[ROBOT_STATE_TYPE]
    return Msg(
        header=_header(state.header.stamp_ns, state.header.frame_id, store),
        base_pose=state.base_pose.reshape(16).copy(),
        base_twist=state.base_twist.copy(),
        left_foot_pose=state.left_foot_pose.reshape(16).copy(),
        right_foot_pose=state.right_foot_pose.reshape(16).copy(),
        stance=Msg.STANCE_LEFT if state.stance == "left" else Msg.STANCE_RIGHT,
        left_contact=state.left_contact,
        right_contact=state.right_contact,
    )


def state_from_msg(msg: Any, seq: int) -> RobotState:
    """:class:`RobotState` of a ``footholds_msgs/RobotState``; ``seq`` goes in the header."""
    if int(msg.stance) not in (0, 1):
        raise DatasetError(f"RobotState.stance must be 0 (left) or 1 (right), got {msg.stance}")
    return RobotState(
        header=Header(seq=seq, stamp_ns=stamp_to_ns(msg.header.stamp),
                      frame_id=msg.header.frame_id),
        base_pose=np.array(msg.base_pose, dtype=np.float64).reshape(4, 4),
        base_twist=np.array(msg.base_twist, dtype=np.float64),
        left_foot_pose=np.array(msg.left_foot_pose, dtype=np.float64).reshape(4, 4),
        right_foot_pose=np.array(msg.right_foot_pose, dtype=np.float64).reshape(4, 4),
        stance="left" if int(msg.stance) == 0 else "right",
        left_contact=bool(msg.left_contact),
        right_contact=bool(msg.right_contact),
    )


def tf_msg(transforms: list[tuple[int, str, str, np.ndarray]], store: Any) -> Any:
    """``tf2_msgs/TFMessage`` of ``(stamp_ns, parent, child, T_parent_child)`` entries."""
    from datasets.transforms import matrix_to_pose

    T = store.types
    out = []
    for stamp_ns, parent, child, M in transforms:
        p, q = matrix_to_pose(M)
        out.append(T["geometry_msgs/msg/TransformStamped"](
            header=_header(stamp_ns, parent, store),
            child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]),
            ),
        ))
    return T["tf2_msgs/msg/TFMessage"](transforms=out)


def tf_from_msg(msg: Any, where: str) -> list[tuple[int, str, str, np.ndarray]]:
    """``(stamp_ns, parent, child, T_parent_child)`` of each transform in a ``TFMessage``."""
    from datasets.transforms import pose_matrix

    out = []
    for t in msg.transforms:
        tr, rot = t.transform.translation, t.transform.rotation
        vals = (tr.x, tr.y, tr.z, rot.w, rot.x, rot.y, rot.z)
        if not all(math.isfinite(v) for v in vals):
            raise DatasetError(f"{where}: transform {t.header.frame_id!r} -> "
                               f"{t.child_frame_id!r} is not finite")
        T = pose_matrix(vals[:3], vals[3:])
        out.append((stamp_to_ns(t.header.stamp), t.header.frame_id.lstrip("/"),
                    t.child_frame_id.lstrip("/"), T))
    return out


def string_msg(text: str, store: Any) -> Any:
    """``std_msgs/String``."""
    return store.types["std_msgs/msg/String"](data=text)


def info_json(info: dict[str, Any]) -> str:
    """Canonical JSON of a recording description (sorted keys, so bytes are reproducible)."""
    return json.dumps(info, sort_keys=True, separators=(",", ":"))
