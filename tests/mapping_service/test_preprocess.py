"""Tests of the point-cloud crop: foot boxes against a brute-force float64 check, depth
limits, the near band in rows and by angle, NaN handling and the voxel filter."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from foothold_api.config import from_mapping
from foothold_api.errors import ConfigError, MessageError
from foothold_api.messages import Header, PointCloudFrame, RobotState
from mapping_service.preprocess import (
    PreprocessConfig,
    PreprocessError,
    crop_mask,
    depth_band_mask,
    foot_box_corners_odom,
    points_tensor,
    preprocess,
    voxel_downsample,
)

WIDE = dict(min_depth_m=0.01, max_depth_m=100.0, near_band_angle_rad=math.pi / 2)


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def pose(rot: np.ndarray, pos) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = pos
    return t


def state_with_feet(left: np.ndarray, right: np.ndarray) -> RobotState:
    return RobotState(Header(), np.eye(4), np.zeros(6), left, right)


def brute_force_in_box(p_odom: np.ndarray, foot: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    """Signed distance-like margin to each box face, float64, independent of the module."""
    toe = foot[:3, 3] + cfg.toe_offset_m * foot[:3, 0]
    local = (p_odom - toe) @ foot[:3, :3]  # rows: R^T (p - toe)
    lo = np.array(cfg.foot_box_min_m)
    hi = np.array(cfg.foot_box_max_m)
    return np.minimum(local - lo, hi - local).min(axis=1)  # > 0 inside, < 0 outside


def test_foot_boxes_remove_every_point_inside_and_none_outside():
    rng = np.random.default_rng(4)
    cfg = PreprocessConfig(**WIDE)
    left = pose(rot_z(0.4) @ rot_y(0.3), [1.2, 0.2, 0.05])
    right = pose(rot_z(-0.2) @ rot_y(-0.5), [1.0, -0.25, 0.15])
    state = state_with_feet(left, right)
    sensor = pose(rot_y(0.6), [0.0, 0.0, 1.0])
    # Points concentrated around the boxes, plus a broad background.
    around = np.concatenate([
        rng.uniform([0.2, -0.4, -0.6], [1.8, 0.6, 0.8], size=(60_000, 3)),
        rng.uniform([-1, -2, -1], [4, 2, 2], size=(20_000, 3)),
    ])
    margin_l = brute_force_in_box(around, left, cfg)
    margin_r = brute_force_in_box(around, right, cfg)
    clear = (np.abs(margin_l) > 1e-4) & (np.abs(margin_r) > 1e-4)
    around = around[clear]
    inside = (margin_l[clear] > 0) | (margin_r[clear] > 0)
    assert inside.sum() > 5_000 and (~inside).sum() > 5_000
    p_sensor = (around - sensor[:3, 3]) @ sensor[:3, :3]
    frame = PointCloudFrame(Header(), p_sensor.astype(np.float32), sensor)
    pts = points_tensor(frame.points, torch.device("cpu"), torch.float32)
    keep = crop_mask(pts, sensor, state, None, cfg).numpy()
    depth_ok = (frame.points[:, 0] >= cfg.min_depth_m) & (frame.points[:, 0] <= cfg.max_depth_m)
    np.testing.assert_array_equal(keep, ~inside & depth_ok)
    # Without the robot state (or with crop_feet off) nothing is removed for the feet.
    keep_nofeet = crop_mask(pts, sensor, None, None, cfg).numpy()
    np.testing.assert_array_equal(keep_nofeet, depth_ok)
    off = PreprocessConfig(crop_feet=False, **WIDE)
    np.testing.assert_array_equal(crop_mask(pts, sensor, state, None, off).numpy(), depth_ok)


def test_foot_box_corners_match_the_box_definition():
    cfg = PreprocessConfig()
    foot = pose(rot_z(0.7), [0.3, -0.2, 0.1])
    corners = foot_box_corners_odom(state_with_feet(foot, foot), cfg)
    assert corners.shape == (2, 8, 3)
    m = brute_force_in_box(corners[0], foot, cfg)
    np.testing.assert_allclose(m, 0.0, atol=1e-12)  # every corner lies on the box surface
    # The box extends back from the toe: the toe is 0.087 m ahead of the foot origin.
    local = (corners[0] - foot[:3, 3]) @ foot[:3, :3]
    np.testing.assert_allclose(local[:, 0].min(), -0.7 + 0.087)
    np.testing.assert_allclose(local[:, 0].max(), 0.25 + 0.087)


def test_depth_limits_and_nan():
    cfg = PreprocessConfig(near_band_angle_rad=math.pi / 2)  # 0.75 .. 2.0 m
    depths = np.array([0.5, 0.7499, 0.75, 1.0, 2.0, 2.0001, 3.0, np.nan, 1.0, 1.0])
    pts = np.column_stack([depths, np.zeros(10), np.zeros(10)])
    pts[8, 1] = np.nan
    pts[9, 2] = np.nan
    frame = PointCloudFrame(Header(), pts.astype(np.float32), np.eye(4))
    cloud = preprocess(frame, None, cfg)
    np.testing.assert_allclose(cloud.points[:, 0].numpy(), [0.75, 1.0, 2.0])
    np.testing.assert_array_equal(cloud.weights.numpy(), [1.0, 1.0, 1.0])


def test_inf_points_are_rejected_by_the_message():
    pts = np.array([[1.0, 0.0, np.inf]], np.float32)
    with pytest.raises(MessageError, match="inf"):
        PointCloudFrame(Header(), pts, np.eye(4))


@pytest.mark.parametrize("edge", ["bottom", "top"])
def test_near_band_in_image_rows(edge):
    rows, cols = 40, 7
    pts = np.zeros((rows * cols, 3), np.float32)
    pts[:, 0] = 1.0
    frame = PointCloudFrame(Header(), pts, np.eye(4), image_shape=(rows, cols))
    cfg = PreprocessConfig(near_band_fraction=0.1, near_edge=edge)
    keep = crop_mask(points_tensor(frame.points, torch.device("cpu"), torch.float32),
                     frame.sensor_pose, None, frame.image_shape, cfg).numpy()
    keep_img = keep.reshape(rows, cols)
    removed_rows = np.flatnonzero(~keep_img.all(axis=1))
    want = np.arange(36, 40) if edge == "bottom" else np.arange(0, 4)
    np.testing.assert_array_equal(removed_rows, want)
    assert keep_img[~np.isin(np.arange(rows), want)].all()


def test_near_band_by_angle_without_image_shape():
    ang = np.deg2rad(np.array([-40.0, -27.0, -25.0, 0.0, 25.0, 27.0, 40.0]))  # + is up
    pts = np.column_stack([np.full(7, 1.5), np.zeros(7), 1.5 * np.tan(ang)]).astype(np.float32)
    frame = PointCloudFrame(Header(), pts, np.eye(4))
    cfg = PreprocessConfig(near_band_angle_rad=math.radians(26.0), max_depth_m=2.0)
    keep = crop_mask(points_tensor(frame.points, torch.device("cpu"), torch.float32),
                     frame.sensor_pose, None, None, cfg).numpy()
    np.testing.assert_array_equal(keep, [False, False, True, True, True, True, True])
    cfg_top = PreprocessConfig(near_band_angle_rad=math.radians(26.0), near_edge="top")
    keep_top = crop_mask(points_tensor(frame.points, torch.device("cpu"), torch.float32),
                         frame.sensor_pose, None, None, cfg_top).numpy()
    np.testing.assert_array_equal(keep_top, [True, True, True, True, True, False, False])


@pytest.mark.parametrize("image_shape", [(30, 40), None])
@pytest.mark.parametrize("edge", ["bottom", "top"])
def test_depth_band_mask_float_buffers_equal_the_bool_result(image_shape, edge):
    # The map asks for 1.0 / 0.0 floats (cheaper comparisons); they must mark exactly the
    # points a brute-force float64 check keeps.
    rng = np.random.default_rng(8)
    pts = rng.uniform([0.0, -1.0, -1.5], [2.5, 1.0, 1.5], size=(1200, 3)).astype(np.float32)
    pts[::37] = np.nan
    cfg = PreprocessConfig(near_edge=edge, near_band_fraction=0.1)
    t = points_tensor(pts, torch.device("cpu"), torch.float32)
    depth = t[:, 0].contiguous()
    d = pts[:, 0].astype(np.float64)
    with np.errstate(invalid="ignore"):
        want = (d >= cfg.min_depth_m) & (d <= cfg.max_depth_m)
        if image_shape is None:
            s = -1.0 if edge == "bottom" else 1.0
            want &= pts[:, 2] * s <= d * math.tan(cfg.near_band_angle_rad)
        else:
            band = np.zeros(image_shape, bool)
            if edge == "bottom":
                band[-3:] = True
            else:
                band[:3] = True
            want &= ~band.reshape(-1)
    as_bool = depth_band_mask(t, image_shape, cfg, depth).numpy()
    out, scratch = torch.empty(1200), torch.empty(1200)
    as_float = depth_band_mask(t, image_shape, cfg, depth, out=out, scratch=scratch)
    assert as_float is out and as_float.dtype == torch.float32
    assert set(np.unique(as_float.numpy())) <= {0.0, 1.0}
    np.testing.assert_array_equal(as_bool, want)
    np.testing.assert_array_equal(as_float.numpy() == 1.0, want)
    assert 0 < want.sum() < len(want)
    with pytest.raises(PreprocessError, match="floating scratch"):
        depth_band_mask(t, image_shape, cfg, depth, out=out,
                        scratch=torch.empty(1200, dtype=torch.bool))


def test_voxel_downsample_matches_brute_force_grouping():
    rng = np.random.default_rng(7)
    p = rng.uniform(-0.3, 0.3, size=(5000, 3))
    v = 0.05
    cent, cnt = voxel_downsample(torch.as_tensor(p), torch.ones(5000, dtype=torch.float64), v)
    groups: dict[tuple[int, int, int], list[np.ndarray]] = {}
    for q in p:
        groups.setdefault(tuple(np.floor(q / v).astype(int)), []).append(q)
    ref = sorted((k, np.mean(g, axis=0), len(g)) for k, g in groups.items())
    assert cent.shape[0] == len(ref)
    got = sorted(zip(map(tuple, np.floor(cent.numpy() / v).astype(int)), cent.numpy(),
                     cnt.numpy(), strict=True), key=lambda x: x[0])
    for (k1, c1, n1), (k2, c2, n2) in zip(ref, got, strict=True):
        assert k1 == k2 and n1 == n2
        np.testing.assert_allclose(c1, c2, atol=1e-12)
    assert float(cnt.sum()) == 5000


def test_preprocess_with_voxel_filter_keeps_total_weight():
    rng = np.random.default_rng(1)
    p = np.column_stack([rng.uniform(1.0, 1.5, 3000), rng.uniform(-0.2, 0.2, (3000, 2))])
    frame = PointCloudFrame(Header(), p.astype(np.float32), np.eye(4))
    cfg = PreprocessConfig(voxel_size_m=0.02, near_band_angle_rad=math.pi / 2)
    cloud = preprocess(frame, None, cfg)
    assert cloud.points.shape[0] < 3000
    assert float(cloud.weights.sum()) == 3000.0


def test_config_validation():
    with pytest.raises(ConfigError, match="max_depth_m"):
        PreprocessConfig(min_depth_m=2.0, max_depth_m=1.0)
    with pytest.raises(ConfigError, match="near_edge"):
        PreprocessConfig(near_edge="left")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="foot_box_min_m"):
        PreprocessConfig(foot_box_min_m=(0.3, 0.0, 0.0), foot_box_max_m=(0.25, 0.1, 0.1))
    with pytest.raises(ConfigError, match="unknown key 'max_depth'"):
        from_mapping(PreprocessConfig, {"max_depth": 3.0})
    cfg = from_mapping(PreprocessConfig, {"max_depth_m": 3.0, "voxel_size_m": 0.02})
    assert cfg.max_depth_m == 3.0 and cfg.voxel_size_m == 0.02
