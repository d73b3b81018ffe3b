"""Simulated recordings: ground truth consistency and determinism."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

from datasets.readers import RosbagReader
from datasets.sim_recording import RecordingConfig, record_simulation
from foothold_api.errors import ConfigError

TINY = RecordingConfig(terrain="stairs", seconds=0.6, width_px=32, height_px=18, noise=False,
                       speed_mps=0.6)


def test_noise_free_points_lie_on_the_recorded_terrain(tmp_path: pathlib.Path) -> None:
    from sim.terrain import Terrain

    out = tmp_path / "stairs"
    rec = record_simulation(out, TINY)
    reader = RosbagReader(out)
    frames = list(reader)
    assert len(frames) == rec.frames_written == 20  # 0.6 s, a frame every 0.03 s
    assert reader.info is not None and reader.info["recording"]["terrain"] == "stairs"
    terrain = frames[0].truth.terrain()
    assert terrain == Terrain.from_json(frames[0].truth.terrain_json)
    assert frames[-1].truth.terrain() is terrain  # parsed once
    n_checked = 0
    for f in frames:
        assert f.truth is not None and f.truth.sensor_pose is not None and f.state is not None
        assert f.state.header.stamp_ns == f.stamp_ns  # states at 100 Hz include camera stamps
        T = f.truth.sensor_pose
        pts = f.cloud.points.astype(np.float64)
        ok = np.isfinite(pts).all(axis=1)
        world = pts[ok] @ T[:3, :3].T + T[:3, 3]
        h = terrain.height(world[:, :2])
        on_top = np.isfinite(h) & (np.abs(world[:, 2] - h) < 1e-3)
        # The others must be on a riser: within 1 mm (horizontally) of a height step
        # that spans their z.
        rest = world[~on_top]
        near = np.stack([terrain.height(rest[:, :2] + d) for d in
                         ([1e-3, 0], [-1e-3, 0], [0, 1e-3], [0, -1e-3])])
        lo, hi = np.nanmin(near, axis=0), np.nanmax(near, axis=0)
        assert np.all((lo - 1e-3 <= rest[:, 2]) & (rest[:, 2] <= hi + 1e-3) & (hi - lo > 1e-3))
        assert on_top.mean() > 0.5
        n_checked += len(world)
        # The estimate differs from the truth by the drift only (a translation).
        assert np.allclose(f.cloud.sensor_pose[:3, :3], T[:3, :3], atol=1e-12)
        drift = f.state.base_pose[:3, 3] - f.truth.state.base_pose[:3, 3]
        assert np.allclose(f.cloud.sensor_pose[:3, 3] - T[:3, 3], drift, atol=1e-12)
    assert n_checked > 1000


def test_same_seed_same_bytes(tmp_path: pathlib.Path) -> None:
    cfg = RecordingConfig(terrain="stepping_stones", terrain_seed=2, seconds=0.3, width_px=24,
                          height_px=14, noise=True, seed=5)
    paths = [tmp_path / d / "rec" for d in ("a", "b", "c")]
    record_simulation(paths[0], cfg)
    record_simulation(paths[1], cfg)
    record_simulation(paths[2], RecordingConfig(**{**cfg.__dict__, "seed": 6}))
    a, b, c = ((p / "rec.mcap").read_bytes() for p in paths)
    assert a == b
    assert a != c
    assert (paths[0] / "metadata.yaml").read_bytes() == (paths[1] / "metadata.yaml").read_bytes()


def test_bad_config() -> None:
    with pytest.raises(ConfigError, match="whole multiple"):
        record_simulation("/nonexistent/x", RecordingConfig(camera_period_s=0.025, seconds=0.1))
    with pytest.raises(ConfigError):
        RecordingConfig(width_px=1)
