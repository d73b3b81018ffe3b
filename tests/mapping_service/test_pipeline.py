"""MappingPipeline on synthetic clouds: footholds against the analytic terrain, drift wiring,
stage latency keys, bad input and degenerate frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from foothold_api.errors import ConfigError
from foothold_api.messages import Header, PointCloudFrame, RobotState
from mapping_service.drift import DriftConfig
from mapping_service.elevation import ElevationMapConfig
from mapping_service.pipeline import (
    STAGES,
    MappingPipeline,
    PipelineConfig,
    PipelineInputError,
    snapshot_to_grid,
    stand_in_state,
)
from mapping_service.preprocess import PreprocessConfig

SENSOR_Z_M = 1.0


def _sensor_pose(x: float, z: float = SENSOR_Z_M) -> np.ndarray:
    """Camera at (x, 0, z) looking along +x, pitched down 40 degrees."""
    a = math.radians(40.0)
    c, s = math.cos(a), math.sin(a)
    T = np.eye(4)
    T[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    T[:3, 3] = (x, 0.0, z)
    return T


def _cloud(height, sensor: np.ndarray, rng: np.random.Generator, n: int = 6000,
           noise_m: float = 0.002, stamp_ns: int = 0) -> PointCloudFrame:
    """Points on ``height(xy)`` in front of the sensor, in the sensor frame (odom = terrain)."""
    x0 = sensor[0, 3]
    xy = np.column_stack([rng.uniform(x0 + 0.6, x0 + 1.8, n), rng.uniform(-0.6, 0.6, n)])
    z = height(xy) + rng.normal(0.0, noise_m, n)
    p = np.column_stack([xy, z]) - sensor[:3, 3]
    local = p @ sensor[:3, :3]
    return PointCloudFrame(Header(stamp_ns=stamp_ns), local.astype(np.float32), sensor)


def _state(x: float, foot_z: float = 0.0, stance: str = "left", contact: bool = True,
           stamp_ns: int = 0) -> RobotState:
    base = np.eye(4)
    base[:3, 3] = (x, 0.0, 0.85 + foot_z)
    left = np.eye(4)
    left[:3, 3] = (x, 0.1, foot_z)
    right = np.eye(4)
    right[:3, 3] = (x, -0.1, foot_z)
    return RobotState(Header(stamp_ns=stamp_ns), base, np.zeros(6), left, right, stance=stance,
                      left_contact=contact and stance == "left",
                      right_contact=contact and stance == "right")


def _config(method: str = "none") -> PipelineConfig:
    crop = PreprocessConfig(near_band_angle_rad=1.5, crop_feet=True)
    return PipelineConfig(
        elevation=ElevationMapConfig(length_m=4.0, resolution_m=0.04, preprocess=crop),
        drift=DriftConfig(method=method))


def _step(xy: np.ndarray) -> np.ndarray:
    """Flat at 0 before x = 1.4 m, 0.1 m higher beyond."""
    return np.where(xy[:, 0] < 1.4, 0.0, 0.1)


def test_footholds_lie_on_the_analytic_step() -> None:
    rng = np.random.default_rng(0)
    pipe = MappingPipeline(_config())
    sensor = _sensor_pose(0.0)
    for k in range(4):
        out = pipe.process(_cloud(_step, sensor, rng, stamp_ns=k * 30_000_000),
                           _state(0.0, contact=False), k * 0.03)
    assert set(out.latency_s) == set(STAGES)
    assert out.latency_s["total"] >= out.latency_s["segmentation"] >= 0.0
    assert out.map_stamp_ns == 3 * 30_000_000
    assert len(out.footholds) >= 2
    heights = set()
    for f in out.footholds:
        v = f.vertices
        true = _step(v[:, :2])
        # Every vertex on its own level: the margin keeps footholds off the edge.
        assert np.all(np.abs(v[:, 2] - true) < 0.01), (v, true)
        assert abs(f.normal[2]) > math.cos(math.radians(3.0))
        heights.add(round(float(true[0]), 2))
    assert heights == {0.0, 0.1}
    # Map heights on the observed floor cells match the terrain.
    snap = out.snapshot
    xs, ys = snap.cell_centers()
    X, _ = np.meshgrid(xs, ys, indexing="ij")
    ok = snap.valid & (np.abs(X - 1.4) > 0.06)
    err = snap.height_m[ok] - np.where(X[ok] < 1.4, 0.0, 0.1)
    assert ok.sum() > 300
    assert float(np.sqrt(np.mean(err**2))) < 0.005


def test_drift_offset_is_applied_before_the_update_and_reported() -> None:
    """The paper's rule: a stance foot 2 cm above the mapped floor shifts the map up 2 cm."""
    rng = np.random.default_rng(1)
    pipe = MappingPipeline(_config("stance_foot"))
    flat = lambda xy: np.zeros(len(xy))  # noqa: E731
    sensor = _sensor_pose(-0.9)
    # Premap the floor under x in [-0.3, 0.9] without a state (no foot crop, no drift input).
    for k in range(3):
        pipe.process(_cloud(flat, sensor, rng), None, k * 0.03)
    assert pipe.applied_offset_m == 0.0
    # Odom drifts 2 cm up: the foot reads 0.02 and the new points arrive 2 cm high too.
    drift = 0.02
    up = lambda xy: np.full(len(xy), drift)  # noqa: E731
    out = pipe.process(_cloud(up, sensor, rng), _state(0.3, foot_z=drift, stance="left"), 0.09)
    assert out.drift.offset_m == pytest.approx(drift, abs=0.002)
    assert pipe.applied_offset_m == pytest.approx(out.drift.offset_m)
    snap = out.snapshot
    assert float(np.nanmedian(snap.height_m[snap.valid])) == pytest.approx(drift, abs=0.002)
    assert all(abs(float(f.vertices[0, 2]) - drift) < 0.005 for f in out.footholds)


def test_without_correction_the_offset_stays_zero() -> None:
    rng = np.random.default_rng(2)
    pipe = MappingPipeline(_config("none"))
    flat = lambda xy: np.zeros(len(xy))  # noqa: E731
    out = pipe.process(_cloud(flat, _sensor_pose(-0.9), rng), _state(0.3, foot_z=0.02), 0.0)
    assert out.drift.offset_m == 0.0 and pipe.applied_offset_m == 0.0


def test_empty_and_nan_frames_keep_the_map() -> None:
    rng = np.random.default_rng(3)
    pipe = MappingPipeline(_config())
    sensor = _sensor_pose(0.0)
    first = pipe.process(_cloud(_step, sensor, rng), _state(0.0, contact=False), 0.0)
    n_valid = int(first.snapshot.valid.sum())
    empty = PointCloudFrame(Header(stamp_ns=1), np.zeros((0, 3), np.float32), sensor)
    out = pipe.process(empty, _state(0.0, contact=False), 0.03)
    assert out.n_points_in == 0 and out.n_points_kept == 0
    assert int(out.snapshot.valid.sum()) == n_valid
    assert len(out.footholds) == len(first.footholds)
    nan = np.full((500, 3), np.nan, np.float32)
    out = pipe.process(PointCloudFrame(Header(stamp_ns=2), nan, sensor),
                       _state(0.0, contact=False), 0.06)
    assert out.n_points_kept == 0
    assert int(out.snapshot.valid.sum()) == n_valid


def test_recording_without_states_uses_a_stand_in() -> None:
    rng = np.random.default_rng(4)
    pipe = MappingPipeline(_config("smoother"))
    frame = _cloud(_step, _sensor_pose(0.0), rng)
    st = stand_in_state(frame)
    assert not st.left_contact and not st.right_contact
    assert st.left_foot_pose[2, 3] < -900.0
    out = pipe.process(frame, None, 0.0)
    assert out.drift.offset_m == 0.0
    assert len(out.footholds) >= 1
    assert out.n_points_kept > 0.8 * out.n_points_in


def test_bad_input_is_rejected() -> None:
    pipe = MappingPipeline(_config())
    frame = _cloud(_step, _sensor_pose(0.0), np.random.default_rng(5))
    with pytest.raises(PipelineInputError):
        pipe.process("frame", None, 0.0)  # type: ignore[arg-type]
    with pytest.raises(PipelineInputError):
        pipe.process(frame, "state", 0.0)  # type: ignore[arg-type]
    with pytest.raises(PipelineInputError):
        pipe.process(frame, None, math.nan)
    pipe.process(frame, None, 1.0)
    with pytest.raises(PipelineInputError):
        pipe.process(frame, None, 0.5)
    pipe.reset()
    pipe.process(frame, None, 0.5)  # after a reset time may start again


@pytest.mark.parametrize("kw", [{"device": "tpu"}, {"min_segment_valid_cells": 0},
                                {"max_footholds": 0}, {"max_footholds": 10_000},
                                {"elevation": "big"}])
def test_config_is_validated(kw: dict) -> None:
    with pytest.raises(ConfigError):
        PipelineConfig(**kw)


def test_snapshot_grid_convention_matches_map_cells() -> None:
    rng = np.random.default_rng(6)
    pipe = MappingPipeline(_config())
    out = pipe.process(_cloud(_step, _sensor_pose(0.0), rng), None, 0.0)
    grid = snapshot_to_grid(out.snapshot)
    i, j = np.argwhere(out.snapshot.valid)[0]
    xs, ys = out.snapshot.cell_centers()
    np.testing.assert_allclose(grid.geometry.cell_center(i, j), (xs[i], ys[j]), atol=1e-12)
    assert grid.heights[i, j] == out.snapshot.height_m[i, j]


def test_max_footholds_keeps_the_largest() -> None:
    rng = np.random.default_rng(7)
    cfg = _config()
    full = MappingPipeline(cfg).process(_cloud(_step, _sensor_pose(0.0), rng), None, 0.0)
    assert len(full.footholds) >= 2
    import dataclasses

    rng = np.random.default_rng(7)
    one = MappingPipeline(dataclasses.replace(cfg, max_footholds=1)).process(
        _cloud(_step, _sensor_pose(0.0), rng), None, 0.0)
    assert len(one.footholds) == 1
    assert one.footholds[0].area_m2 == pytest.approx(max(f.area_m2 for f in full.footholds))


@pytest.mark.gpu
def test_cuda_pipeline_matches_cpu() -> None:
    """Same frames on CUDA and CPU: same map (to float32 atomics) and the same footholds."""
    import dataclasses

    cfg = _config()
    outs = []
    for dev in ("cpu", "cuda"):
        rng = np.random.default_rng(8)
        pipe = MappingPipeline(dataclasses.replace(cfg, device=dev))
        for k in range(3):
            out = pipe.process(_cloud(_step, _sensor_pose(0.0), rng), None, 0.03 * k)
        outs.append(out)
    a, b = outs
    assert np.array_equal(a.snapshot.valid, b.snapshot.valid)
    np.testing.assert_allclose(a.snapshot.height_m[a.snapshot.valid],
                               b.snapshot.height_m[b.snapshot.valid], atol=1e-5)
    assert len(a.footholds) == len(b.footholds)
    assert sum(f.area_m2 for f in a.footholds) == pytest.approx(
        sum(f.area_m2 for f in b.footholds), rel=0.02)
