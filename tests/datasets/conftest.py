"""Synthetic recordings shared by the dataset tests (no simulator needed)."""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datasets.recorder import Recorder
from foothold_api.messages import Header, PointCloudFrame, RobotState


def random_pose(rng: np.random.Generator, scale_m: float = 2.0) -> np.ndarray:
    """A random rigid transform (scipy draws the rotation, independently of our code)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-scale_m, scale_m, 3)
    return T


@dataclasses.dataclass
class Synthetic:
    path: pathlib.Path
    clouds: list[PointCloudFrame]
    true_sensor_poses: list[np.ndarray]
    states: list[RobotState]
    truths: list[RobotState]
    T_base_sensor: np.ndarray
    terrain_json: str


def make_recording(path: pathlib.Path, seed: int, n_frames: int = 6, rows: int = 9,
                   cols: int = 16, states_per_frame: int = 3, **recorder_kwargs: object
                   ) -> Synthetic:
    """Record ``n_frames`` random organised clouds with states in between."""
    rng = np.random.default_rng(seed)
    period = 33_333_333
    clouds, true_poses, states, truths = [], [], [], []
    T_bs = random_pose(rng, 0.3)
    terrain = json.dumps({"format": "footholds.terrain", "seed": seed})
    with Recorder(path, T_base_sensor=T_bs, terrain_json=terrain, info={"seed": seed},
                  **recorder_kwargs) as rec:
        k = 0
        for i in range(n_frames):
            for j in range(states_per_frame):
                t = i * period + j * (period // states_per_frame)
                st = RobotState(Header(k, t, "odom"), random_pose(rng), rng.normal(size=6),
                                random_pose(rng), random_pose(rng),
                                "left" if (k // 4) % 2 else "right", bool(k % 3), bool(k % 2))
                tr = RobotState(Header(k, t, "world"), random_pose(rng), rng.normal(size=6),
                                random_pose(rng), random_pose(rng), st.stance, True, True)
                rec.write_state(st, tr)
                states.append(st)
                truths.append(tr)
                k += 1
            pts = rng.normal(0.0, 3.0, (rows * cols, 3)).astype(np.float32)
            pts[rng.random(rows * cols) < 0.1] = np.nan
            cloud = PointCloudFrame(Header(i, i * period + period - 1000, "camera"), pts,
                                    random_pose(rng), (rows, cols))
            true_pose = random_pose(rng)
            rec.write_cloud(cloud, true_pose)
            clouds.append(cloud)
            true_poses.append(true_pose)
    return Synthetic(path, clouds, true_poses, states, truths, T_bs, terrain)


@pytest.fixture
def synthetic(tmp_path: pathlib.Path) -> Synthetic:
    return make_recording(tmp_path / "rec", seed=7)
