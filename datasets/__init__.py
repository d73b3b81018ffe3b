"""Recordings and readers: rosbag2/MCAP recordings with ground truth, and readers
for footholds' own recordings and other people's (ROS 1 and ROS 2 bags, PCD/PLY
folders, elevation images), all yielding :class:`DatasetFrame` s.

See ``docs/datasets.md`` for the formats and how to open one's own data.

Examples
--------
>>> from datasets import open_dataset                    # doctest: +SKIP
>>> for frame in open_dataset("my_bag", topics={"cloud": "/camera/depth/color/points"}):
...     frame.cloud.points, frame.cloud.sensor_pose      # doctest: +SKIP
"""

from __future__ import annotations

from datasets.builtin import BUILTIN, builtin_recording, open_builtin
from datasets.errors import DatasetError
from datasets.frames import DatasetFrame, ElevationGrid, GroundTruth
from datasets.readers import (
    BagReaderConfig,
    ElevationImageReader,
    PointCloudFolderReader,
    RosbagReader,
    open_dataset,
)
from datasets.recorder import Recorder
from datasets.schema import Topics
from datasets.sim_recording import RecordingConfig, record_simulation

__all__ = [
    "BUILTIN",
    "BagReaderConfig",
    "DatasetError",
    "DatasetFrame",
    "ElevationGrid",
    "ElevationImageReader",
    "GroundTruth",
    "PointCloudFolderReader",
    "Recorder",
    "RecordingConfig",
    "RosbagReader",
    "Topics",
    "builtin_recording",
    "open_builtin",
    "open_dataset",
    "record_simulation",
]
