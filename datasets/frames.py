"""The frame object every dataset reader yields.

A :class:`DatasetFrame` bundles what the mapping pipeline consumes (the
:class:`~foothold_api.messages.PointCloudFrame`, the estimated
:class:`~foothold_api.messages.RobotState` when the recording has one) with
what evaluation needs (the :class:`GroundTruth` when the recording has one).
Readers of point-cloud files, rosbags and elevation images all yield it, so
the same loop runs on any source.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np

from datasets.errors import DatasetError
from foothold_api.messages import PointCloudFrame, RobotState

__all__ = ["DatasetFrame", "GroundTruth", "ElevationGrid"]


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """What really happened while a frame was captured.

    Parameters
    ----------
    sensor_pose : (4, 4) array or None
        True ``T_world_sensor``. ``world`` is the simulator's frame; it
        coincides with ``odom`` where the state estimate has not drifted.
    state : RobotState or None
        True robot state (``header.frame_id == "world"``).
    terrain_json : str or None
        The terrain's JSON description (``sim.terrain.Terrain.to_json()``).
    """

    sensor_pose: np.ndarray | None = None
    state: RobotState | None = None
    terrain_json: str | None = None

    def __post_init__(self) -> None:
        if self.sensor_pose is not None:
            T = np.array(self.sensor_pose, dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise DatasetError(f"GroundTruth.sensor_pose: expected a finite 4x4, got {T.shape}")
            T.setflags(write=False)
            object.__setattr__(self, "sensor_pose", T)
        if self.state is not None and not isinstance(self.state, RobotState):
            raise DatasetError("GroundTruth.state: expected a RobotState")
        if self.terrain_json is not None and not isinstance(self.terrain_json, str):
            raise DatasetError("GroundTruth.terrain_json: expected a str")

    def terrain(self) -> Any:
        """The :class:`sim.terrain.Terrain` of ``terrain_json`` (parsed once per JSON text).

        Raises
        ------
        DatasetError
            If the recording carries no terrain.
        """
        if self.terrain_json is None:
            raise DatasetError("GroundTruth.terrain: this recording carries no terrain")
        return _parse_terrain(self.terrain_json)


@functools.lru_cache(maxsize=8)
def _parse_terrain(text: str) -> Any:
    # sim is imported here only: reading recordings needs no simulator.
    from sim.terrain import Terrain

    return Terrain.from_json(text)


@dataclass(frozen=True, eq=False)
class ElevationGrid:
    """A height image: one height per cell, with the cell layout of the source.

    Parameters
    ----------
    heights_m : (rows, cols) float64 array
        Heights in metres, NaN where unknown.
    resolution_m : float
        Cell side length.
    centre_xy_m : (2,) array
        Map-frame position of the grid centre.

    Notes
    -----
    The layout is that of the grid_map image loader used by the shared
    elevation images: rows run along -x, columns along -y, pixel (0, 0) is
    the corner at (+x max, +y max); cell centre
    ``x = cx + Lx/2 - (row + 0.5) * res``, ``y = cy + Ly/2 - (col + 0.5) * res``
    with ``Lx = rows * res`` and ``Ly = cols * res``.
    """

    heights_m: np.ndarray
    resolution_m: float
    centre_xy_m: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        h = np.array(self.heights_m, dtype=np.float64)
        if h.ndim != 2 or h.size == 0:
            raise DatasetError(f"ElevationGrid.heights_m: expected a non-empty 2-D array, "
                               f"got shape {h.shape}")
        if np.isinf(h).any():
            raise DatasetError("ElevationGrid.heights_m: contains inf (use NaN for unknown)")
        r = float(self.resolution_m)
        if not np.isfinite(r) or r <= 0:
            raise DatasetError(f"ElevationGrid.resolution_m must be > 0, got {self.resolution_m!r}")
        c = tuple(float(v) for v in self.centre_xy_m)
        if len(c) != 2 or not all(np.isfinite(c)):
            raise DatasetError(f"ElevationGrid.centre_xy_m: expected 2 finite numbers, got {c!r}")
        h.setflags(write=False)
        object.__setattr__(self, "heights_m", h)
        object.__setattr__(self, "resolution_m", r)
        object.__setattr__(self, "centre_xy_m", c)

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """``(x, y)`` arrays of shape (rows, cols): map-frame cell centres in metres."""
        rows, cols = self.heights_m.shape
        res = self.resolution_m
        x = self.centre_xy_m[0] + rows * res / 2 - (np.arange(rows) + 0.5) * res
        y = self.centre_xy_m[1] + cols * res / 2 - (np.arange(cols) + 0.5) * res
        return np.broadcast_to(x[:, None], (rows, cols)), np.broadcast_to(y[None, :], (rows, cols))

    def points(self) -> np.ndarray:
        """(rows * cols, 3) float64 cell-centre points ``(x, y, h)``, row-major, NaN kept."""
        x, y = self.cell_centres()
        return np.column_stack([x.ravel(), y.ravel(), self.heights_m.ravel()])


@dataclass(frozen=True, eq=False)
class DatasetFrame:
    """One frame of a recording.

    Parameters
    ----------
    index : int
        Position of the frame in the recording, from 0.
    cloud : PointCloudFrame
        Points in the sensor frame and the estimated ``T_odom_sensor``.
    state : RobotState or None
        Estimated robot state at (or just before) the cloud's stamp.
    truth : GroundTruth or None
        Ground truth, when the recording carries it.
    elevation : ElevationGrid or None
        Set by the elevation-image reader (the cloud then holds the cell
        centres, in ``odom``, with an identity sensor pose).
    source : str
        Where the frame came from (file and topic or file name), for messages.
    """

    index: int
    cloud: PointCloudFrame
    state: RobotState | None = None
    truth: GroundTruth | None = None
    elevation: ElevationGrid | None = None
    source: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.cloud, PointCloudFrame):
            raise DatasetError("DatasetFrame.cloud: expected a PointCloudFrame")
        if self.state is not None and not isinstance(self.state, RobotState):
            raise DatasetError("DatasetFrame.state: expected a RobotState or None")

    @property
    def stamp_ns(self) -> int:
        """Capture time of the cloud, integer nanoseconds."""
        return self.cloud.header.stamp_ns

    def points_in_odom(self) -> np.ndarray:
        """(N, 3) float64 points transformed by the estimated sensor pose (NaN kept)."""
        T = self.cloud.sensor_pose
        return self.cloud.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
