"""Typed messages exchanged between the mapping service and its clients.

Every message is a frozen dataclass that validates itself on construction:
shapes, dtypes, finiteness and ranges. Arrays are stored as read-only NumPy
arrays, so a message can be shared between threads without copies.

Frames and units follow ``ARCHITECTURE.md``: SI units, x forward, y left,
z up. Poses are 4x4 homogeneous ``float64`` matrices (``T_parent_child``:
maps child coordinates to parent coordinates). Footholds are published in
``odom`` (drift-corrected). Stamps are integer nanoseconds.

Examples
--------
>>> import numpy as np
>>> sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
>>> f = ConvexFoothold.from_polygon(sq, normal=(0, 0, 1), offset=0.15, foothold_id=3)
>>> round(f.area_m2, 6), f.vertices[0].tolist()
(1.0, [0.0, 0.0, 0.15])
>>> bool(f.contains_xy(np.array([0.5, 0.5])))
True
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, TypeVar

import numpy as np
import numpy.typing as npt

from foothold_api.errors import MessageError

__all__ = [
    "Header",
    "ConvexFoothold",
    "FootholdSet",
    "RobotState",
    "PointCloudFrame",
    "ServiceStatus",
    "ErrorReply",
    "Request",
    "Message",
    "MESSAGE_TYPES",
    "StanceSide",
    "RequestKind",
    "restamp",
]

StanceSide = Literal["left", "right"]
RequestKind = Literal["status", "latest_footholds", "reset"]

#: Tolerances used by the validators.
_UNIT_TOL = 1e-6
_MAX_FRAME_ID = 128


def _frozen_array(
    owner: str,
    name: str,
    value: Any,
    dtype: npt.DTypeLike,
    shape: tuple[int | None, ...],
    finite: bool = True,
) -> np.ndarray:
    """Validate and return a read-only contiguous copy of ``value``."""
    try:
        arr = np.array(value, dtype=dtype, copy=True, order="C")
    except (TypeError, ValueError) as exc:
        raise MessageError(f"{owner}.{name}: not convertible to {np.dtype(dtype)}: {exc}") from exc
    if arr.ndim != len(shape) or any(
        s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)
    ):
        want = "x".join("N" if s is None else str(s) for s in shape)
        raise MessageError(f"{owner}.{name}: expected shape ({want}), got {arr.shape}")
    if finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise MessageError(f"{owner}.{name}: contains NaN or inf")
    arr.setflags(write=False)
    return arr


def _check_pose(owner: str, name: str, pose: np.ndarray) -> None:
    rot = pose[:3, :3]
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise MessageError(f"{owner}.{name}: last row must be [0, 0, 0, 1]")
    if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-5) or np.linalg.det(rot) < 0:
        raise MessageError(f"{owner}.{name}: rotation block is not orthonormal")


def _check_finite(owner: str, name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise MessageError(f"{owner}.{name}: must be finite, got {value!r}")
    return v


@dataclass(frozen=True)
class Header:
    """Per-message metadata (the codec adds protocol version and type).

    Parameters
    ----------
    seq : int
        Sequence number, per sender, starting at 0; ``0 <= seq < 2**63``.
    stamp_ns : int
        Time the content refers to, integer nanoseconds (``>= 0``).
    frame_id : str
        Frame the content is expressed in (``"odom"``, ``"camera"``...).
    """

    seq: int = 0
    stamp_ns: int = 0
    frame_id: str = "odom"

    def __post_init__(self) -> None:
        for name in ("seq", "stamp_ns"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or not 0 <= v < 2**63:
                raise MessageError(f"Header.{name}: expected an int in [0, 2**63), got {v!r}")
            object.__setattr__(self, name, int(v))
        if not isinstance(self.frame_id, str) or len(self.frame_id) > _MAX_FRAME_ID:
            raise MessageError(f"Header.frame_id: expected a str of at most {_MAX_FRAME_ID} chars")


@dataclass(frozen=True, eq=False)
class ConvexFoothold:
    """A convex planar polygon the robot may step on.

    Parameters
    ----------
    normal : (3,) array
        Unit plane normal with positive z (``n . p = offset`` on the plane).
    offset : float
        Plane offset ``b`` in metres.
    A : (m, 2) array
        Half-space rows with unit norm: ``A @ p_xy <= c`` inside.
    c : (m,) array
        Half-space offsets in metres.
    vertices : (k, 3) array
        Polygon corners on the plane, counter-clockwise seen from above.
    foothold_id : int
        Identifier that stays stable across frames while the region persists.
    area_m2 : float
        Area of the polygon projected on the xy plane.
    """

    normal: np.ndarray
    offset: float
    A: np.ndarray
    c: np.ndarray
    vertices: np.ndarray
    foothold_id: int = 0
    area_m2: float = 0.0

    MAX_VERTICES: ClassVar[int] = 64

    def __post_init__(self) -> None:
        o = "ConvexFoothold"
        n = _frozen_array(o, "normal", self.normal, np.float64, (3,))
        if abs(np.linalg.norm(n) - 1.0) > _UNIT_TOL or n[2] <= 0.0:
            raise MessageError(f"{o}.normal: must be a unit vector with positive z, got {n}")
        A = _frozen_array(o, "A", self.A, np.float64, (None, 2))
        c = _frozen_array(o, "c", self.c, np.float64, (A.shape[0],))
        if A.shape[0] < 3 or A.shape[0] > self.MAX_VERTICES:
            raise MessageError(f"{o}.A: need 3..{self.MAX_VERTICES} half-spaces, got {A.shape[0]}")
        if np.any(np.abs(np.linalg.norm(A, axis=1) - 1.0) > _UNIT_TOL):
            raise MessageError(f"{o}.A: rows must have unit norm")
        V = _frozen_array(o, "vertices", self.vertices, np.float64, (None, 3))
        if not 3 <= V.shape[0] <= self.MAX_VERTICES:
            raise MessageError(f"{o}.vertices: need 3..{self.MAX_VERTICES}, got {V.shape[0]}")
        if _signed_area(V[:, :2]) <= 0.0:
            raise MessageError(f"{o}.vertices: must be counter-clockwise with positive area")
        fid = self.foothold_id
        if isinstance(fid, bool) or not isinstance(fid, int | np.integer) or not 0 <= fid < 2**63:
            raise MessageError(f"{o}.foothold_id: expected an int in [0, 2**63), got {fid!r}")
        object.__setattr__(self, "normal", n)
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "c", c)
        object.__setattr__(self, "vertices", V)
        object.__setattr__(self, "offset", _check_finite(o, "offset", self.offset))
        object.__setattr__(self, "area_m2", _check_finite(o, "area_m2", self.area_m2))
        object.__setattr__(self, "foothold_id", int(fid))

    @classmethod
    def from_polygon(
        cls,
        vertices_xy: npt.ArrayLike,
        normal: Sequence[float] | np.ndarray,
        offset: float,
        foothold_id: int = 0,
    ) -> ConvexFoothold:
        """Build a foothold from a convex polygon's xy corners and its plane.

        The corners may be in either orientation; collinear corners are kept.
        z of each vertex is taken from the plane ``n . p = offset``.
        """
        xy = np.asarray(vertices_xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 3:
            raise MessageError("ConvexFoothold.from_polygon: vertices_xy must be (k>=3, 2)")
        n = np.asarray(normal, dtype=np.float64)
        nn = np.linalg.norm(n)
        if not np.isfinite(nn) or nn == 0:
            raise MessageError("ConvexFoothold.from_polygon: normal must be non-zero and finite")
        n = n / nn
        area = _signed_area(xy)
        if area < 0:
            xy = xy[::-1]
            area = -area
        A, c = halfspaces_from_ccw(xy)
        if n[2] <= 0:
            raise MessageError("ConvexFoothold.from_polygon: normal must have positive z")
        z = (offset - xy @ n[:2]) / n[2]
        V = np.column_stack([xy, z])
        return cls(normal=n, offset=float(offset), A=A, c=c, vertices=V,
                   foothold_id=foothold_id, area_m2=float(area))

    @classmethod
    def from_trusted_polygon(
        cls,
        vertices_xy: np.ndarray,
        normal: np.ndarray,
        offset: float,
        foothold_id: int,
        area_m2: float,
    ) -> ConvexFoothold:
        """Fast constructor for data already known valid: no validation at all.

        For producers that have just built and checked the polygon (the
        segmentation stage makes thousands per second); everyone else should
        use :meth:`from_polygon` or the validating constructor. The caller
        guarantees the invariants :meth:`__post_init__` (and
        ``foothold_api.codec``) check:

        * ``vertices_xy`` (k, 2) float64, 3 <= k <= MAX_VERTICES, finite,
          convex, counter-clockwise, without repeated corners (every edge has
          positive length), ``area_m2`` its (positive) area;
        * ``normal`` (3,) float64 finite unit vector with ``normal[2] > 0``,
          ``offset`` finite;
        * ``foothold_id`` an int in [0, 2**63).

        Half-spaces and vertex heights are computed as in :meth:`from_polygon`;
        the arrays are copied and made read-only, so the result matches the
        validating path's on the same input up to rounding (1e-12 relative).
        """
        # Plain Python over the (at most MAX_VERTICES) corners and three array
        # constructions at the end: half the cost of the ~20 small NumPy calls
        # the vectorised form needs (measured 11 vs 24 us for a hexagon).
        pts = np.asarray(vertices_xy, dtype=np.float64).tolist()
        n = np.array(normal, dtype=np.float64)
        nx, ny, nz = n.tolist()
        off = float(offset)
        k = len(pts)
        a_rows: list[tuple[float, float]] = []
        c_vals: list[float] = []
        v_rows: list[tuple[float, float, float]] = []
        for i in range(k):
            x0, y0 = pts[i]
            x1, y1 = pts[i + 1] if i + 1 < k else pts[0]
            dx = x1 - x0
            dy = y1 - y0
            length = math.sqrt(dx * dx + dy * dy)
            ax = dy / length
            ay = -dx / length
            a_rows.append((ax, ay))
            c_vals.append(ax * x0 + ay * y0)
            v_rows.append((x0, y0, (off - (x0 * nx + y0 * ny)) / nz))
        A = np.array(a_rows, dtype=np.float64)
        c = np.array(c_vals, dtype=np.float64)
        V = np.array(v_rows, dtype=np.float64)
        for arr in (n, A, c, V):
            arr.setflags(write=False)
        self = object.__new__(cls)
        object.__setattr__(self, "normal", n)
        object.__setattr__(self, "offset", float(offset))
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "c", c)
        object.__setattr__(self, "vertices", V)
        object.__setattr__(self, "foothold_id", int(foothold_id))
        object.__setattr__(self, "area_m2", float(area_m2))
        return self

    def height_at(self, xy: npt.ArrayLike) -> np.ndarray:
        """Plane height z at points ``xy`` of shape (..., 2)."""
        p = np.asarray(xy, dtype=np.float64)
        return (self.offset - p @ self.normal[:2]) / self.normal[2]

    def contains_xy(self, xy: npt.ArrayLike, tol: float = 1e-9) -> np.ndarray:
        """Whether points ``xy`` (..., 2) satisfy ``A p <= c + tol``."""
        p = np.asarray(xy, dtype=np.float64)
        return np.all(p @ self.A.T <= self.c + tol, axis=-1)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ConvexFoothold):
            return NotImplemented
        return _fields_equal(self, other)

    __hash__ = None  # type: ignore[assignment]


def halfspaces_from_ccw(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit-norm half-spaces ``A p <= c`` of a counter-clockwise convex polygon.

    Edges of (near) zero length are skipped.
    """
    nxt = np.roll(xy, -1, axis=0)
    edge = nxt - xy
    length = np.linalg.norm(edge, axis=1)
    keep = length > 1e-12
    # Outward normal of a CCW edge (dx, dy) is (dy, -dx).
    A = np.column_stack([edge[keep, 1], -edge[keep, 0]]) / length[keep, None]
    c = np.einsum("ij,ij->i", A, xy[keep])
    return A, c


def _signed_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _fields_equal(a: Any, b: Any) -> bool:
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray) or isinstance(vb, np.ndarray):
            if not (isinstance(va, np.ndarray) and isinstance(vb, np.ndarray)):
                return False
            if va.shape != vb.shape or va.dtype != vb.dtype:
                return False
            if not np.array_equal(va, vb, equal_nan=va.dtype.kind == "f"):
                return False
        elif va != vb:
            return False
    return True


@dataclass(frozen=True, eq=False)
class FootholdSet:
    """The footholds published by the mapping service for one map update.

    Parameters
    ----------
    header : Header
        ``frame_id`` is the frame of the footholds (``"odom"``).
    map_stamp_ns : int
        Stamp of the newest sensor data the map contained.
    footholds : tuple of ConvexFoothold
    drift_offset_m : float
        Vertical offset applied to odom-frame data to correct estimator drift.
    drift_sigma_m : float
        Standard deviation of that offset (0 when no estimator runs).
    source_age_s : float
        Age of the newest sensor data when the set was published; grows
        while a sensor is silent, so clients can see staleness.
    stage_latency_s : mapping str -> float
        Per-stage processing time of this set, seconds.
    """

    header: Header
    footholds: tuple[ConvexFoothold, ...] = ()
    map_stamp_ns: int = 0
    drift_offset_m: float = 0.0
    drift_sigma_m: float = 0.0
    source_age_s: float = 0.0
    stage_latency_s: Mapping[str, float] = field(default_factory=dict)

    MAX_FOOTHOLDS: ClassVar[int] = 256

    def __post_init__(self) -> None:
        o = "FootholdSet"
        if not isinstance(self.header, Header):
            raise MessageError(f"{o}.header: expected Header")
        fs = tuple(self.footholds)
        if len(fs) > self.MAX_FOOTHOLDS:
            raise MessageError(f"{o}.footholds: at most {self.MAX_FOOTHOLDS}, got {len(fs)}")
        if not all(isinstance(f, ConvexFoothold) for f in fs):
            raise MessageError(f"{o}.footholds: expected ConvexFoothold items")
        object.__setattr__(self, "footholds", fs)
        m = self.map_stamp_ns
        if isinstance(m, bool) or not isinstance(m, int | np.integer) or not 0 <= m < 2**63:
            raise MessageError(f"{o}.map_stamp_ns: expected an int in [0, 2**63)")
        object.__setattr__(self, "map_stamp_ns", int(m))
        for name in ("drift_offset_m", "drift_sigma_m", "source_age_s"):
            object.__setattr__(self, name, _check_finite(o, name, getattr(self, name)))
        if self.drift_sigma_m < 0 or self.source_age_s < 0:
            raise MessageError(f"{o}: drift_sigma_m and source_age_s must be >= 0")
        object.__setattr__(self, "stage_latency_s", _str_float_map(o, "stage_latency_s",
                                                                  self.stage_latency_s))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, FootholdSet):
            return NotImplemented
        return _fields_equal(self, other)

    __hash__ = None  # type: ignore[assignment]


def _str_float_map(owner: str, name: str, value: Any) -> dict[str, float]:
    if not isinstance(value, Mapping):
        raise MessageError(f"{owner}.{name}: expected a mapping")
    if len(value) > 64:
        raise MessageError(f"{owner}.{name}: at most 64 entries")
    out: dict[str, float] = {}
    for k, v in value.items():
        if not isinstance(k, str) or len(k) > 64:
            raise MessageError(f"{owner}.{name}: keys must be short strings")
        out[k] = _check_finite(owner, f"{name}[{k!r}]", v)
    return out


def _str_int_map(owner: str, name: str, value: Any) -> dict[str, int]:
    if not isinstance(value, Mapping):
        raise MessageError(f"{owner}.{name}: expected a mapping")
    if len(value) > 64:
        raise MessageError(f"{owner}.{name}: at most 64 entries")
    out: dict[str, int] = {}
    for k, v in value.items():
        if not isinstance(k, str) or len(k) > 64:
            raise MessageError(f"{owner}.{name}: keys must be short strings")
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or not -(2**63) <= v < 2**63:
            raise MessageError(f"{owner}.{name}[{k!r}]: expected a 64-bit int")
        out[k] = int(v)
    return out


@dataclass(frozen=True, eq=False)
class RobotState:
    """The controller's state estimate, sent to the service at >= 100 Hz.

    Parameters
    ----------
    header : Header
        ``frame_id`` is the estimator's world frame (``"odom"``).
    base_pose : (4, 4) array
        ``T_odom_base``.
    base_twist : (6,) array
        ``[vx, vy, vz, wx, wy, wz]``: linear velocity in odom, angular
        velocity in the base frame.
    left_foot_pose, right_foot_pose : (4, 4) arrays
        ``T_odom_foot`` of the foot frames: origin at the contact midpoint
        (between toe and heel, on the sole), x towards the toe.
    stance : {"left", "right"}
        The current (or most recent) stance side.
    left_contact, right_contact : bool
        Contact flags.
    """

    header: Header
    base_pose: np.ndarray
    base_twist: np.ndarray
    left_foot_pose: np.ndarray
    right_foot_pose: np.ndarray
    stance: StanceSide = "left"
    left_contact: bool = True
    right_contact: bool = True

    def __post_init__(self) -> None:
        o = "RobotState"
        if not isinstance(self.header, Header):
            raise MessageError(f"{o}.header: expected Header")
        for name in ("base_pose", "left_foot_pose", "right_foot_pose"):
            pose = _frozen_array(o, name, getattr(self, name), np.float64, (4, 4))
            _check_pose(o, name, pose)
            object.__setattr__(self, name, pose)
        object.__setattr__(self, "base_twist",
                           _frozen_array(o, "base_twist", self.base_twist, np.float64, (6,)))
        if self.stance not in ("left", "right"):
            raise MessageError(f"{o}.stance: expected 'left' or 'right', got {self.stance!r}")
        for name in ("left_contact", "right_contact"):
            v = getattr(self, name)
            if not isinstance(v, bool | np.bool_):
                raise MessageError(f"{o}.{name}: expected bool, got {v!r}")
            object.__setattr__(self, name, bool(v))

    def foot_pose(self, side: StanceSide) -> np.ndarray:
        """``T_odom_foot`` of ``side``."""
        return self.left_foot_pose if side == "left" else self.right_foot_pose

    @property
    def stance_foot_pose(self) -> np.ndarray:
        """``T_odom_foot`` of the stance foot."""
        return self.foot_pose(self.stance)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, RobotState):
            return NotImplemented
        return _fields_equal(self, other)

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class PointCloudFrame:
    """One depth-camera frame.

    Parameters
    ----------
    header : Header
        ``frame_id`` is the sensor frame; ``stamp_ns`` the capture time.
    points : (N, 3) float32 array
        Points in the sensor frame (x forward, y left, z up; the optical
        axis is +x). May contain NaN for invalid pixels; preprocessing drops
        them. Infinite values are rejected.
    sensor_pose : (4, 4) array
        ``T_odom_sensor`` from the state estimate at ``stamp_ns``.
    image_shape : (rows, cols) or None
        When set, ``points`` holds ``rows * cols`` points in row-major pixel
        order (row 0 is the top of the image), so preprocessing can crop by
        image rows.
    """

    header: Header
    points: np.ndarray
    sensor_pose: np.ndarray
    image_shape: tuple[int, int] | None = None

    MAX_POINTS: ClassVar[int] = 4_000_000

    def __post_init__(self) -> None:
        o = "PointCloudFrame"
        if not isinstance(self.header, Header):
            raise MessageError(f"{o}.header: expected Header")
        pts = _frozen_array(o, "points", self.points, np.float32, (None, 3), finite=False)
        if np.isinf(pts).any():
            raise MessageError(f"{o}.points: contains inf (use NaN for invalid pixels)")
        if pts.shape[0] > self.MAX_POINTS:
            raise MessageError(f"{o}.points: at most {self.MAX_POINTS}, got {pts.shape[0]}")
        pose = _frozen_array(o, "sensor_pose", self.sensor_pose, np.float64, (4, 4))
        _check_pose(o, "sensor_pose", pose)
        shape = self.image_shape
        if shape is not None:
            if (
                not isinstance(shape, tuple | list)
                or len(shape) != 2
                or not all(isinstance(s, int | np.integer) and s > 0 for s in shape)
            ):
                raise MessageError(f"{o}.image_shape: expected (rows, cols) > 0, got {shape!r}")
            shape = (int(shape[0]), int(shape[1]))
            if shape[0] * shape[1] != pts.shape[0]:
                raise MessageError(
                    f"{o}.image_shape: {shape} does not match {pts.shape[0]} points"
                )
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "sensor_pose", pose)
        object.__setattr__(self, "image_shape", shape)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PointCloudFrame):
            return NotImplemented
        return _fields_equal(self, other)

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class ServiceStatus:
    """The mapping service's answer to a status request.

    Parameters
    ----------
    header : Header
    state : str
        ``"running"``, ``"waiting_for_data"``, ``"stale"``...
    uptime_s : float
    counters : mapping str -> int
        Frames received, processed, dropped, rejected messages, ...
    stage_latency_ms : mapping str -> float
        Median per-stage latency over the recent window.
    drift_offset_m, drift_sigma_m : float
        The drift correction currently applied, and its standard deviation.
    last_foothold_seq : int
        Sequence number of the last published ``FootholdSet`` (-1: none).
    """

    header: Header
    state: str = "running"
    uptime_s: float = 0.0
    counters: Mapping[str, int] = field(default_factory=dict)
    stage_latency_ms: Mapping[str, float] = field(default_factory=dict)
    drift_offset_m: float = 0.0
    drift_sigma_m: float = 0.0
    last_foothold_seq: int = -1

    def __post_init__(self) -> None:
        o = "ServiceStatus"
        if not isinstance(self.header, Header):
            raise MessageError(f"{o}.header: expected Header")
        if not isinstance(self.state, str) or len(self.state) > 64:
            raise MessageError(f"{o}.state: expected a short str")
        for name in ("uptime_s", "drift_offset_m", "drift_sigma_m"):
            object.__setattr__(self, name, _check_finite(o, name, getattr(self, name)))
        object.__setattr__(self, "counters", _str_int_map(o, "counters", self.counters))
        object.__setattr__(self, "stage_latency_ms",
                           _str_float_map(o, "stage_latency_ms", self.stage_latency_ms))
        s = self.last_foothold_seq
        if isinstance(s, bool) or not isinstance(s, int | np.integer) or not -1 <= s < 2**63:
            raise MessageError(f"{o}.last_foothold_seq: expected an int >= -1")
        object.__setattr__(self, "last_foothold_seq", int(s))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ServiceStatus):
            return NotImplemented
        return _fields_equal(self, other)

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class ErrorReply:
    """Reply to a request that could not be served.

    ``code`` is a short machine-readable token (``"decode_error"``,
    ``"unsupported_request"``, ``"no_footholds_yet"``), ``reason`` the
    human-readable explanation.
    """

    header: Header
    code: str
    reason: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.header, Header):
            raise MessageError("ErrorReply.header: expected Header")
        if not isinstance(self.code, str) or not 0 < len(self.code) <= 64:
            raise MessageError("ErrorReply.code: expected a non-empty str of <= 64 chars")
        if not isinstance(self.reason, str) or len(self.reason) > 4096:
            raise MessageError("ErrorReply.reason: expected a str of <= 4096 chars")


@dataclass(frozen=True)
class Request:
    """A request on the request/reply socket: status, latest footholds or reset."""

    header: Header
    kind: RequestKind = "status"

    def __post_init__(self) -> None:
        if not isinstance(self.header, Header):
            raise MessageError("Request.header: expected Header")
        if self.kind not in ("status", "latest_footholds", "reset"):
            raise MessageError(
                f"Request.kind: {self.kind!r} is not one of ['status', 'latest_footholds', 'reset']"
            )


Message = FootholdSet | RobotState | PointCloudFrame | ServiceStatus | ErrorReply | Request

#: Wire names of the message types (stable; part of the protocol).
MESSAGE_TYPES: dict[str, type] = {
    "FootholdSet": FootholdSet,
    "RobotState": RobotState,
    "PointCloudFrame": PointCloudFrame,
    "ServiceStatus": ServiceStatus,
    "ErrorReply": ErrorReply,
    "Request": Request,
}


_Stamped = TypeVar("_Stamped", bound=RobotState | PointCloudFrame)


def restamp(msg: _Stamped, stamp_ns: int) -> _Stamped:
    """``msg`` with its header's stamp replaced (sequence number and frame kept).

    A shallow copy of the already validated message with a new (validated)
    :class:`Header`: the arrays are shared, not copied or checked again (a
    recording replayed on a live clock; ``dataclasses.replace`` would validate
    the whole message again, ~0.4 ms for a 160x90 cloud).

    Examples
    --------
    >>> import numpy as np
    >>> f = PointCloudFrame(Header(3, 10, "cam"), np.zeros((2, 3), np.float32), np.eye(4))
    >>> g = restamp(f, 99)
    >>> g.header, f.header.stamp_ns, g.points is f.points
    (Header(seq=3, stamp_ns=99, frame_id='cam'), 10, True)
    """
    h = msg.header
    out = copy.copy(msg)
    object.__setattr__(out, "header", Header(h.seq, int(stamp_ns), h.frame_id))
    return out
