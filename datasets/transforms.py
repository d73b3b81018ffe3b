"""Rigid transforms: matrices, quaternions (w, x, y, z) and a small TF buffer.

Poses are ``T_parent_child`` 4x4 homogeneous ``float64`` matrices (they map
child coordinates to parent coordinates) or ``(position, quaternion wxyz)``
pairs. :class:`TfBuffer` holds the transforms of a recording (dynamic ones
with their stamps, static ones without) and answers ``T_target_source`` at a
stamp by composing the edges of the frame tree, interpolating each dynamic
edge linearly in translation and by slerp in rotation.

Examples
--------
>>> import numpy as np
>>> T = pose_matrix([1.0, 2.0, 3.0], [np.cos(0.25), 0.0, 0.0, np.sin(0.25)])
>>> p, q = matrix_to_pose(T)
>>> bool(np.allclose(p, [1, 2, 3])), bool(np.allclose(q, [np.cos(0.25), 0, 0, np.sin(0.25)]))
(True, True)
>>> buf = TfBuffer()
>>> buf.add("odom", "base", 0, pose_matrix([0, 0, 0], [1, 0, 0, 0]))
>>> buf.add("odom", "base", 10**9, pose_matrix([1, 0, 0], [1, 0, 0, 0]))
>>> buf.add_static("base", "camera", pose_matrix([0, 0, 1], [1, 0, 0, 0]))
>>> buf.lookup("odom", "camera", 5 * 10**8)[:3, 3].tolist()
[0.5, 0.0, 1.0]
"""

from __future__ import annotations

import bisect
import logging

import numpy as np
import numpy.typing as npt

from datasets.errors import DatasetError
from foothold_api.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix

__all__ = [
    "pose_matrix",
    "matrix_to_pose",
    "quat_to_matrix",
    "matrix_to_quat",
    "slerp",
    "invert",
    "TfBuffer",
    "TransformLookupError",
]

log = logging.getLogger(__name__)


class TransformLookupError(DatasetError):
    """A transform is not available at the requested stamp (no path, or out of range)."""


def quat_to_matrix(q_wxyz: npt.ArrayLike) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion ``(w, x, y, z)``; it is normalised first.

    Raises
    ------
    DatasetError
        If the quaternion is not finite or has (near) zero norm.
    """
    q = np.asarray(q_wxyz, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise DatasetError(f"quaternion must be 4 finite numbers (w, x, y, z), got {q_wxyz!r}")
    n = float(np.linalg.norm(q))
    if n < 1e-9:
        raise DatasetError(f"quaternion has zero norm: {q_wxyz!r}")
    return quat_wxyz_to_matrix(q / n)


def matrix_to_quat(rot: npt.ArrayLike) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of a rotation matrix (3, 3).

    Uses the largest-diagonal branch (Shepperd 1978) for numerical stability.
    """
    return matrix_to_quat_wxyz(rot)


def pose_matrix(position: npt.ArrayLike, q_wxyz: npt.ArrayLike) -> np.ndarray:
    """4x4 homogeneous matrix from a position (3,) in metres and a quaternion (w, x, y, z)."""
    p = np.asarray(position, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise DatasetError(f"position must be 3 finite numbers, got {position!r}")
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(q_wxyz)
    T[:3, 3] = p
    return T


def matrix_to_pose(T: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """``(position (3,), quaternion wxyz (4,))`` of a 4x4 homogeneous matrix."""
    M = np.asarray(T, dtype=np.float64)
    return M[:3, 3].copy(), matrix_to_quat(M[:3, :3])


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (uses the transpose of the rotation)."""
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions, ``s`` in [0, 1]."""
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(min(d, 1.0))
    return (np.sin((1 - s) * theta) * q0 + np.sin(s * theta) * q1) / np.sin(theta)


class _Edge:
    """Samples of one parent->child transform, kept sorted by stamp."""

    def __init__(self) -> None:
        self.stamps: list[int] = []
        self.positions: list[np.ndarray] = []
        self.quats: list[np.ndarray] = []

    def add(self, stamp_ns: int, T: np.ndarray) -> None:
        p, q = matrix_to_pose(T)
        i = bisect.bisect_right(self.stamps, stamp_ns)
        if i > 0 and self.stamps[i - 1] == stamp_ns:
            self.positions[i - 1], self.quats[i - 1] = p, q
            return
        self.stamps.insert(i, stamp_ns)
        self.positions.insert(i, p)
        self.quats.insert(i, q)

    def at(self, stamp_ns: int, tolerance_ns: int) -> np.ndarray | None:
        st = self.stamps
        i = bisect.bisect_left(st, stamp_ns)
        if i < len(st) and st[i] == stamp_ns:
            return pose_matrix(self.positions[i], self.quats[i])
        if 0 < i < len(st):
            s = (stamp_ns - st[i - 1]) / (st[i] - st[i - 1])
            p = (1 - s) * self.positions[i - 1] + s * self.positions[i]
            return pose_matrix(p, slerp(self.quats[i - 1], self.quats[i], s))
        # Outside the sampled range: hold the end sample within the tolerance.
        j = 0 if i == 0 else len(st) - 1
        if abs(st[j] - stamp_ns) <= tolerance_ns:
            return pose_matrix(self.positions[j], self.quats[j])
        return None

    def span(self) -> str:
        return f"[{self.stamps[0] * 1e-9:.3f}, {self.stamps[-1] * 1e-9:.3f}] s"


class TfBuffer:
    """Transforms of a recording, looked up by frame names and stamp.

    Parameters
    ----------
    tolerance_s : float
        How far outside the sampled time range of a dynamic edge a lookup may
        be and still be answered (the nearest sample is held).

    Notes
    -----
    Frames form a tree (each child has one parent, as in ROS tf2); a lookup
    walks from both frames to their common ancestor. A child given a second
    parent replaces the first, with a warning.
    """

    def __init__(self, tolerance_s: float = 0.1) -> None:
        if not np.isfinite(tolerance_s) or tolerance_s < 0:
            raise DatasetError(f"TfBuffer.tolerance_s must be >= 0, got {tolerance_s!r}")
        self.tolerance_ns = int(round(tolerance_s * 1e9))
        self._parent: dict[str, str] = {}
        self._static: dict[str, np.ndarray] = {}
        self._dynamic: dict[str, _Edge] = {}

    def _set_parent(self, parent: str, child: str) -> None:
        if not parent or not child or parent == child:
            raise DatasetError(f"bad transform {parent!r} -> {child!r}")
        old = self._parent.get(child)
        if old is not None and old != parent:
            log.warning("frame %r re-parented from %r to %r", child, old, parent)
            self._static.pop(child, None)
            self._dynamic.pop(child, None)
        self._parent[child] = parent

    def add(self, parent: str, child: str, stamp_ns: int, T_parent_child: np.ndarray) -> None:
        """Add a dynamic sample ``T_parent_child`` at ``stamp_ns``."""
        parent, child = parent.lstrip("/"), child.lstrip("/")
        self._set_parent(parent, child)
        self._static.pop(child, None)
        self._dynamic.setdefault(child, _Edge()).add(int(stamp_ns), T_parent_child)

    def add_static(self, parent: str, child: str, T_parent_child: np.ndarray) -> None:
        """Add a static transform ``T_parent_child`` (valid at every stamp)."""
        parent, child = parent.lstrip("/"), child.lstrip("/")
        self._set_parent(parent, child)
        self._dynamic.pop(child, None)
        self._static[child] = np.array(T_parent_child, dtype=np.float64)

    @property
    def frames(self) -> set[str]:
        """Every frame name seen."""
        return set(self._parent) | set(self._parent.values())

    def _chain(self, frame: str) -> list[str]:
        chain = [frame]
        seen = {frame}
        while chain[-1] in self._parent:
            nxt = self._parent[chain[-1]]
            if nxt in seen:
                raise TransformLookupError(f"transform cycle through frame {nxt!r}")
            chain.append(nxt)
            seen.add(nxt)
        return chain

    def _to_parent(self, child: str, stamp_ns: int) -> np.ndarray:
        if child in self._static:
            return self._static[child]
        edge = self._dynamic[child]
        T = edge.at(stamp_ns, self.tolerance_ns)
        if T is None:
            raise TransformLookupError(
                f"transform {self._parent[child]!r} -> {child!r} not available at "
                f"{stamp_ns * 1e-9:.3f} s (samples span {edge.span()})"
            )
        return T

    def lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray:
        """``T_target_source`` at ``stamp_ns`` (maps source coordinates to target).

        Raises
        ------
        TransformLookupError
            If the frames are not connected or an edge has no sample near ``stamp_ns``.
        """
        target, source = target.lstrip("/"), source.lstrip("/")
        if target == source:
            return np.eye(4)
        up_s = self._chain(source)
        up_t = self._chain(target)
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            known = ", ".join(sorted(self.frames)) or "none"
            raise TransformLookupError(
                f"no transform between {target!r} and {source!r}; known frames: {known}"
            )
        T_common_source = np.eye(4)
        for f in up_s[: up_s.index(common)]:
            T_common_source = self._to_parent(f, stamp_ns) @ T_common_source
        T_common_target = np.eye(4)
        for f in up_t[: up_t.index(common)]:
            T_common_target = self._to_parent(f, stamp_ns) @ T_common_target
        return invert(T_common_target) @ T_common_source

