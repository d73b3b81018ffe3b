"""Rotation helpers for the (position, quaternion wxyz) pose convention.

Shared by every package that converts between 4x4 poses and quaternions
(the robot interfaces, the dataset readers). No input validation: callers
that read untrusted data check finiteness and norm first.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

__all__ = ["quat_wxyz_to_matrix", "matrix_to_quat_wxyz"]


def quat_wxyz_to_matrix(q: npt.ArrayLike) -> np.ndarray:
    """(3, 3) rotation matrix of the unit quaternion ``q = (w, x, y, z)``.

    Examples
    --------
    >>> quat_wxyz_to_matrix([1.0, 0.0, 0.0, 0.0]).tolist()
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    w, x, y, z = (float(v) for v in np.asarray(q, dtype=np.float64))
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat_wxyz(r: npt.ArrayLike) -> np.ndarray:
    """Unit quaternion (w, x, y, z), ``w >= 0``, of the (3, 3) rotation ``r``.

    Uses the largest-diagonal branch (Shepperd 1978) for numerical stability.

    Examples
    --------
    >>> matrix_to_quat_wxyz(np.eye(3)).tolist()
    [1.0, 0.0, 0.0, 0.0]
    """
    r = np.asarray(r, dtype=np.float64)
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s,
                      (r[1, 0] - r[0, 1]) / s])
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = np.array([(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s,
                      (r[0, 2] + r[2, 0]) / s])
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = np.array([(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s,
                      (r[1, 2] + r[2, 1]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = np.array([(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s,
                      (r[1, 2] + r[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q
