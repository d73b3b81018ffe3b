"""Tests of the torch elevation grid against analytic terrain and scalar references.

Synthetic depth frames come from a pinhole camera ray-marched against a height
field (written here, independent of sim/), with noise drawn from the
structured-light model's sensor-frame covariance, so the variance the map
predicts can be checked against the error it actually makes.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
import torch

from foothold_api.config import from_mapping
from foothold_api.errors import ConfigError
from foothold_api.messages import Header, PointCloudFrame, RobotState
from mapping_service.elevation import (
    ElevationMap,
    ElevationMapConfig,
    Layer,
    MapInputError,
)
from mapping_service.noise_model import StructuredLightNoise
from mapping_service.preprocess import PreprocessConfig

DT = 1.0 / 30.0
Terrain = Callable[[np.ndarray, np.ndarray], np.ndarray]


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def pose(rot: np.ndarray, pos) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = pos
    return t


def robot_at(x: float = 0.0, y: float = 0.0) -> RobotState:
    """Robot base at (x, y); feet far behind so that the foot boxes crop nothing."""
    far = pose(np.eye(3), [x - 10.0, y, 0.0])
    return RobotState(Header(), pose(np.eye(3), [x, y, 0.8]), np.zeros(6), far, far)


def render(
    terrain: Terrain,
    sensor: np.ndarray,
    rng: np.random.Generator | None,
    *,
    rows: int = 90,
    cols: int = 160,
    hfov: float = math.radians(87.0),
    vfov: float = math.radians(58.0),
    noise: StructuredLightNoise | None = None,
    max_depth: float = 2.5,
) -> np.ndarray:
    """Sensor-frame points (rows*cols, 3) of a pinhole camera looking at a height field.

    Depth is the distance along the optical axis (sensor x). A ray hits where
    it first goes below the terrain (found by marching then bisection); rays
    that miss give NaN. Noise: N(0, sigma_n^2) along x, N(0, sigma_l^2) along
    y and z (the structured-light model's diagonal covariance).
    """
    zs = math.tan(vfov / 2) * np.linspace(1.0, -1.0, rows)  # row 0 at the top
    ys = math.tan(hfov / 2) * np.linspace(1.0, -1.0, cols)  # column 0 at the left
    d_s = np.stack(np.broadcast_arrays(1.0, ys[None, :], zs[:, None]), -1).reshape(-1, 3)
    d_o = d_s @ sensor[:3, :3].T
    org = sensor[:3, 3]
    lam = np.linspace(0.05, max_depth, 160)
    x = org[0] + d_o[:, 0:1] * lam
    y = org[1] + d_o[:, 1:2] * lam
    z = org[2] + d_o[:, 2:3] * lam
    below = z < terrain(x, y)
    hit = below.any(axis=1)
    k = np.argmax(below, axis=1)
    hi = lam[k]
    lo = lam[np.maximum(k - 1, 0)]
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        p = org + d_o * mid[:, None]
        under = p[:, 2] < terrain(p[:, 0], p[:, 1])
        hi = np.where(under, mid, hi)
        lo = np.where(under, lo, mid)
    depth = np.where(hit & (k > 0), 0.5 * (lo + hi), np.nan)
    pts = d_s * depth[:, None]
    if rng is not None:
        m = noise if noise is not None else StructuredLightNoise()
        sn = m.normal_a_m + m.normal_b_per_m * (depth - m.normal_c_m) ** 2
        sl = m.lateral_factor * depth
        e = rng.standard_normal(pts.shape)
        pts = pts + e * np.column_stack([sn, sl, sl])
    return pts


def frame_of(points: np.ndarray, sensor: np.ndarray, image_shape=(90, 160)) -> PointCloudFrame:
    return PointCloudFrame(Header(), points.astype(np.float32), sensor, image_shape=image_shape)


def plane(z0: float) -> Terrain:
    return lambda x, y: np.full(np.broadcast(x, y).shape, z0)


SENSOR = pose(rot_y(0.75), [0.0, 0.0, 1.0])
BAND_OFF = PreprocessConfig(near_band_fraction=0.0)


def run_frames(m: ElevationMap, terrain: Terrain, n: int, rng, t0: float = 0.0,
               sensor: np.ndarray = SENSOR, state: RobotState | None = None, **kw) -> float:
    t = t0
    for _ in range(n):
        m.update(frame_of(render(terrain, sensor, rng, **kw), sensor), state or robot_at(), t)
        t += DT
    return t


def cell_centers(snap) -> tuple[np.ndarray, np.ndarray]:
    cx, cy = snap.cell_centers()
    return np.meshgrid(cx, cy, indexing="ij")


# --------------------------------------------------------------------------------------
# Accuracy against analytic terrain
# --------------------------------------------------------------------------------------


def test_flat_plane_converges_with_the_predicted_variance():
    rng = np.random.default_rng(11)
    cfg = ElevationMapConfig(min_variance_m2=0.0, process_noise_m2_per_s=0.0,
                             preprocess=BAND_OFF)
    m = ElevationMap(cfg)
    run_frames(m, plane(0.1), 10, rng)
    s = m.snapshot()
    xc, _ = cell_centers(s)
    # Interior of the footprint only: the lateral noise moves a point along the sensor's z
    # axis, which changes both its odom x and its height, so at the near and far edges of
    # the footprint (where points only move in, or only out) a cell's points are not a
    # random sample of the noise and its height is biased by a few millimetres.
    ok = s.valid & (s.point_count >= 10) & (xc > 0.85) & (xc < 1.5)
    assert ok.sum() > 1500
    err = s.height_m[ok] - 0.1
    z2 = err**2 / s.variance_m2[ok]
    assert abs(float(np.mean(err))) < 1e-3
    # Standardised squared errors average 1 when the predicted variance is right.
    assert 0.9 < float(np.mean(z2)) < 1.1, float(np.mean(z2))
    # Every observed cell stays valid (visibility clearing does not eat the ground).
    assert not (s.point_count > 0)[~s.valid].any()


def test_step_edge_stays_sharp():
    rng = np.random.default_rng(5)
    y_edge = 0.0125  # mid-cell, so exactly one cell column straddles the edge
    step = lambda x, y: np.where(y > y_edge, 0.15, 0.0)  # noqa: E731
    # The data's lateral noise is 4 mm per metre of depth (a few pixels); the map keeps the
    # default model (1.6 cm per metre). With 2 cm of lateral blur at 1.3 m a third of the
    # points in the cell next to the edge come from the other level, and no per-cell filter
    # can keep that cell sharp.
    data_noise = StructuredLightNoise(lateral_factor=0.004)
    m = ElevationMap(ElevationMapConfig(preprocess=BAND_OFF))
    run_frames(m, step, 15, rng, noise=data_noise)
    s = m.snapshot()
    xc, yc = cell_centers(s)
    res = s.resolution_m
    straddle = np.abs(yc - y_edge) < 0.5 * res
    truth = np.where(yc > y_edge, 0.15, 0.0)
    # Interior of the footprint (see the flat-plane test for the edges).
    ok = s.valid & (s.point_count >= 5) & ~straddle & (xc > 0.85) & (xc < 1.5)
    assert ok.sum() > 1000
    err = s.height_m - truth
    # Smearing would pull cells toward the other level by up to 15 cm.
    assert float(np.max(np.abs(err[ok]))) < 0.02
    for side in (-1, 1):  # the columns next to the straddling one: no systematic pull
        col = ok & (np.abs(yc - (y_edge + side * 1.0 * res)) < 0.5 * res)
        assert col.sum() > 15
        assert abs(float(np.mean(err[col]))) < 0.004
    mid = s.valid & straddle
    assert np.all((s.height_m[mid] > -0.02) & (s.height_m[mid] < 0.17))


def test_outliers_move_the_height_by_less_than_a_centimetre():
    cfg = ElevationMapConfig(preprocess=BAND_OFF)
    clean, dirty = ElevationMap(cfg), ElevationMap(cfg)
    rng_noise = np.random.default_rng(21)
    rng_out = np.random.default_rng(22)
    t = 0.0
    for _ in range(10):
        pts = render(plane(0.0), SENSOR, rng_noise)
        clean.update(frame_of(pts, SENSOR), robot_at(), t)
        bad = pts.copy()
        sel = rng_out.random(len(bad)) < 0.05
        # 0.5 m up or down in odom, moved back into the sensor frame.
        dz = np.where(rng_out.random(sel.sum()) < 0.5, 0.5, -0.5)
        bad[sel] += (SENSOR[:3, :3].T @ np.array([0.0, 0.0, 1.0]))[None, :] * dz[:, None]
        dirty.update(frame_of(bad, SENSOR), robot_at(), t)
        t += DT
    a, b = clean.snapshot(), dirty.snapshot()
    both = a.valid & b.valid & (a.point_count >= 10) & (b.point_count >= 10)
    assert both.sum() > 2000
    assert float(np.max(np.abs(a.height_m[both] - b.height_m[both]))) < 0.01
    # A sparse cell (about one point per frame) that an outlier seeded is corrected after
    # reseed_frames disagreeing frames: at the end a few such cells remain, all young
    # (fewer than 5 points fused since they were seeded).
    co = a.valid & b.valid
    captured = co & (np.abs(a.height_m - b.height_m) > 0.1)
    assert captured.sum() < 0.01 * co.sum()
    assert np.all(b.point_count[captured] < 5)


def test_box_seen_then_removed_is_cleared_by_visibility():
    box = lambda x, y: np.where((np.abs(x - 1.1) < 0.1) & (np.abs(y) < 0.15), 0.3, 0.0)  # noqa
    sensor = pose(rot_y(0.5), [0.0, 0.0, 0.7])

    def scene(clearing: bool) -> tuple[np.ndarray, np.ndarray]:
        m = ElevationMap(ElevationMapConfig(visibility_clearing=clearing, preprocess=BAND_OFF))
        rng = np.random.default_rng(3)
        # 8 frames: the box top's sparse cells need seed_min_points points to be created.
        t = run_frames(m, box, 8, rng, sensor=sensor)
        s = m.snapshot()
        xc, yc = cell_centers(s)
        top = (np.abs(xc - 1.1) < 0.06) & (np.abs(yc) < 0.12)
        assert s.valid[top].mean() > 0.8 and np.nanmin(s.height_m[top & s.valid]) > 0.25
        # The box is taken away. The floor where it stood is hidden in these frames (no
        # point lands within 5 cm of it), but rays to the floor behind pass through the
        # box's old volume.
        wall = lambda x, y: np.where(x > 1.9, 2.0, 0.0)  # noqa: E731
        for _ in range(30):
            pts = render(wall, sensor, rng)
            p_odom = pts @ sensor[:3, :3].T + sensor[:3, 3]
            pts[np.abs(p_odom[:, 0] - 1.1) < 0.15] = np.nan
            m.update(frame_of(pts, sensor), robot_at(), t)
            t += DT
        s2 = m.snapshot()
        return s2.valid[top], s2.height_m[top]

    valid_on, _ = scene(True)
    valid_off, h_off = scene(False)
    assert not valid_on.any()  # no ghost
    assert valid_off.mean() > 0.8 and np.nanmin(h_off) > 0.25  # without clearing it stays


# --------------------------------------------------------------------------------------
# Scalar references
# --------------------------------------------------------------------------------------


def scalar_reference_update(state: dict, pts_sensor: np.ndarray, sensor: np.ndarray,
                            cfg: ElevationMapConfig, origin: tuple[float, float], dt: float,
                            pending: dict):
    """One update of the chosen fusion, point by point in Python floats.

    ``state`` maps (i, j) -> [h, P, count, rejected points, disagreeing frames] of the
    valid cells, ``pending`` (i, j) -> points received by an empty cell so far. Crop,
    recentring and visibility are off in the tests that use this.
    """
    nm = cfg.noise
    res, n, g = cfg.resolution_m, cfg.cells_per_side, cfg.mahalanobis_gate
    for cellv in state.values():
        cellv[1] += cfg.process_noise_m2_per_s * dt
    for key in [k for k, v in state.items() if v[1] > cfg.max_variance_m2]:
        del state[key]
    rzx = sensor[2, 0]
    per_cell: dict[tuple[int, int], list[tuple[float, float]]] = {}
    for p in pts_sensor.astype(np.float64):
        q = sensor[:3, :3] @ p + sensor[:3, 3]
        i = math.floor((q[0] - origin[0]) / res)
        j = math.floor((q[1] - origin[1]) / res)
        if not (0 <= i < n and 0 <= j < n):
            continue
        if q[2] > sensor[2, 3] + cfg.max_height_above_sensor_m:
            continue
        d = p[0]
        sn = nm.normal_a_m + nm.normal_b_per_m * (d - nm.normal_c_m) ** 2
        sl = nm.lateral_factor * d
        r = sn * sn * rzx * rzx + sl * sl * (1.0 - rzx * rzx)
        per_cell.setdefault((i, j), []).append((q[2], r))

    def fuse_accepted(key: tuple[int, int], prior: list, acc: list[tuple[float, float]]) -> None:
        # Information-form fusion of the gated-in points into the prior cell.
        if not acc:
            return
        h, big_p, cnt, run, frames = prior
        info = 1.0 / big_p + sum(1.0 / r for _, r in acc)
        h_new = (h / big_p + sum(z / r for z, r in acc)) / info
        state[key] = [h_new, max(1.0 / info, cfg.min_variance_m2), cnt + len(acc), run, frames]

    for key, meas in per_cell.items():
        prior = state.get(key)
        if prior is not None:
            h, big_p, cnt, run, frames = prior
            acc = [(z, r) for z, r in meas if abs(z - h) <= g * math.sqrt(big_p + r)]
            n_rej = len(meas) - len(acc)
            run, frames = (run + n_rej, frames + 1) if n_rej > len(acc) else (0, 0)
            prior[3:] = [run, frames]
            if run < cfg.reseed_min_points or frames < cfg.reseed_frames:
                fuse_accepted(key, prior, acc)
                continue
        else:
            pending[key] = pending.get(key, 0) + len(meas)
            if pending[key] < cfg.seed_min_points:
                continue
            del pending[key]
        zs = sorted(z for z, _ in meas)
        med = zs[(len(zs) - 1) // 2]
        near = [(z, r) for z, r in meas if abs(z - med) <= g * math.sqrt(2.0 * r)]
        if prior is not None and len(near) < cfg.reseed_min_agreement * len(meas):
            # No single surface explains the frame: the cell keeps its estimate.
            fuse_accepted(key, prior, acc)
            continue
        w = sum(1.0 / r for _, r in near)
        state[key] = [sum(z / r for z, r in near) / w, max(1.0 / w, cfg.min_variance_m2),
                      len(near), 0, 0]


def random_frame(rng, n_pts: int, sensor: np.ndarray) -> np.ndarray:
    """Points over a small patch: terrain with steps, noise and some outliers."""
    xy = rng.uniform([0.05, -0.35], [0.75, 0.35], size=(n_pts, 2))
    z = 0.1 * np.floor(xy[:, 0] / 0.2) + rng.normal(0.0, 0.01, n_pts)
    out = rng.random(n_pts) < 0.08
    z[out] += rng.choice([-0.3, 0.3], out.sum())
    q = np.column_stack([xy, z])
    return (q - sensor[:3, 3]) @ sensor[:3, :3]


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_batch_fusion_matches_a_scalar_reference(dtype):
    rng = np.random.default_rng(8)
    cfg = ElevationMapConfig(
        length_m=0.8, resolution_m=0.1, dtype=dtype, visibility_clearing=False,
        max_height_above_sensor_m=10.0, min_variance_m2=1e-6,
        preprocess=PreprocessConfig(min_depth_m=0.01, max_depth_m=10.0, crop_feet=False,
                                    near_band_angle_rad=math.pi / 2))
    sensor = pose(rot_z(0.3) @ rot_y(1.0), [-0.6, 0.1, 1.2])
    m = ElevationMap(cfg)
    state: dict = {}
    pending: dict = {}
    m.recenter((0.0, 0.0))
    origin = m.origin_xy_m
    t = 0.0
    for step in range(6):
        pts = random_frame(rng, 400 + 300 * step, sensor).astype(np.float32)
        if step >= 2:  # the terrain changes in part of the patch: those cells re-seed
            q = pts.astype(np.float64) @ sensor[:3, :3].T + sensor[:3, 3]
            q[q[:, 1] > 0.1, 2] += 0.25
            pts = ((q - sensor[:3, 3]) @ sensor[:3, :3]).astype(np.float32)
        dt = 0.0 if step == 0 else 0.5
        t += dt
        stats = m.update(PointCloudFrame(Header(), pts, sensor), robot_at(), t)
        scalar_reference_update(state, pts, sensor, cfg, origin, dt, pending)
        if step == 4:  # the third frame that disagrees
            assert stats.n_reseeded_cells > 0 and stats.n_fused_cells > 0
    s = m.snapshot()
    tol = 1e-9 if dtype == "float64" else 2e-5
    ref_valid = np.zeros(s.shape, bool)
    for (i, j), (h, big_p, cnt, _, _) in state.items():
        ref_valid[i, j] = True
        assert s.valid[i, j]
        assert abs(s.height_m[i, j] - h) < tol
        assert abs(s.variance_m2[i, j] - big_p) < tol * max(big_p, 1e-6) * 10
        assert s.point_count[i, j] == cnt
    np.testing.assert_array_equal(s.valid, ref_valid)


def test_without_gate_batch_equals_sequential_kalman():
    """Without the gate the batch information form is the sequential Kalman filter."""
    rng = np.random.default_rng(2)
    cfg = ElevationMapConfig(
        length_m=0.8, resolution_m=0.2, dtype="float64", mahalanobis_gate=1e6,
        visibility_clearing=False, min_variance_m2=0.0, process_noise_m2_per_s=1e-3,
        max_height_above_sensor_m=10.0,
        preprocess=PreprocessConfig(min_depth_m=0.01, max_depth_m=10.0, crop_feet=False,
                                    near_band_angle_rad=math.pi / 2))
    sensor = pose(rot_y(1.2), [-0.5, 0.0, 1.0])
    m = ElevationMap(cfg)
    m.recenter((0.0, 0.0))
    origin, res, nm = m.origin_xy_m, cfg.resolution_m, cfg.noise
    kf: dict[tuple[int, int], list[float]] = {}
    t = 0.0
    for step in range(3):
        pts = random_frame(rng, 300, sensor).astype(np.float32)
        dt = 0.0 if step == 0 else 0.25
        t += dt
        # The first frame into an empty cell re-seeds from the median: no gate, so the
        # information sum from no prior, which the sequential filter reaches from P = inf.
        m.update(PointCloudFrame(Header(), pts, sensor), robot_at(), t)
        for v in kf.values():
            v[1] += cfg.process_noise_m2_per_s * dt
        for p in pts.astype(np.float64):
            q = sensor[:3, :3] @ p + sensor[:3, 3]
            key = (math.floor((q[0] - origin[0]) / res), math.floor((q[1] - origin[1]) / res))
            if not (0 <= key[0] < 4 and 0 <= key[1] < 4):
                continue
            sn = nm.normal_a_m + nm.normal_b_per_m * (p[0] - nm.normal_c_m) ** 2
            sl = nm.lateral_factor * p[0]
            r = sn * sn * sensor[2, 0] ** 2 + sl * sl * (1 - sensor[2, 0] ** 2)
            if key not in kf:
                kf[key] = [q[2], r]
                continue
            h, big_p = kf[key]
            gain = big_p / (big_p + r)
            kf[key] = [h + gain * (q[2] - h), (1 - gain) * big_p]
    s = m.snapshot()
    for (i, j), (h, big_p) in kf.items():
        assert abs(s.height_m[i, j] - h) < 1e-9
        assert abs(s.variance_m2[i, j] - big_p) < 1e-9 * big_p
    assert s.valid.sum() == len(kf) >= 6


# --------------------------------------------------------------------------------------
# Grid movement, API and determinism
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("shift", [(3, 0), (0, -5), (7, 11), (-2, -9), (40, 0), (0, -200)])
def test_recentring_by_whole_cells_equals_reindexing(shift):
    rng = np.random.default_rng(6)
    m = ElevationMap(ElevationMapConfig(length_m=2.0, resolution_m=0.05, preprocess=BAND_OFF))
    run_frames(m, lambda x, y: 0.05 * np.sin(4 * x) + 0.02 * y, 3, rng,
               sensor=pose(rot_y(0.8), [-0.8, 0.0, 0.9]), state=robot_at())
    before = {name: m.layer(name).numpy().copy() for name in Layer}
    n = m.shape[0]
    org = m.origin_index
    res = m.resolution_m
    kx, ky = shift
    center = ((org[0] + n // 2 + kx + 0.5) * res, (org[1] + n // 2 + ky + 0.5) * res)
    assert m.recenter(center) == (kx, ky)
    assert m.origin_index == (org[0] + kx, org[1] + ky)
    for name in Layer:
        old = before[name]
        new = m.layer(name).numpy()
        fill = {Layer.VALID: False, Layer.POINT_COUNT: 0}.get(name, np.nan)
        ref = np.full_like(old, fill)
        for i in range(n):
            for j in range(n):
                if 0 <= i + kx < n and 0 <= j + ky < n:
                    ref[i, j] = old[i + kx, j + ky]
        np.testing.assert_array_equal(new, ref)  # exact, NaN == NaN
    assert before[Layer.VALID].sum() > 200


def test_update_recentres_on_the_robot_base():
    m = ElevationMap(ElevationMapConfig(length_m=1.0, resolution_m=0.1))
    sensor = pose(rot_y(0.8), [2.0, 3.0, 1.0])
    pts = render(plane(0.0), sensor, None)
    m.update(frame_of(pts, sensor), robot_at(2.34, 3.07), 0.0)
    assert m.origin_index == (23 - 5, 30 - 5)
    assert m.origin_xy_m == pytest.approx((1.8, 2.5))


def test_update_is_deterministic():
    rng = np.random.default_rng(9)
    frames = [render(plane(0.0), SENSOR, rng) for _ in range(3)]

    def go() -> list[np.ndarray]:
        m = ElevationMap()
        for k, p in enumerate(frames):
            m.update(frame_of(p, SENSOR), robot_at(0.01 * k), k * DT)
        s = m.snapshot()
        return [s.height_m, s.variance_m2, s.point_count, s.last_update_s]

    for a, b in zip(go(), go(), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("pad", [(3, 5), (17, 0), (0, 9)])
def test_dropped_points_around_the_kept_ones_change_nothing(pad):
    # The update works on the span from the first kept point to the last, tested eight
    # flags at a time: NaN or too-far points before and after the frame (counts not
    # multiples of 8) must give the same map as the bare frame.
    rng = np.random.default_rng(21)
    frames = [render(plane(0.05), SENSOR, rng) for _ in range(3)]
    cfg = ElevationMapConfig(visibility_clearing=False, preprocess=BAND_OFF)
    far = np.array([[5.0, 0.0, -1.0]])  # beyond max_depth_m

    def go(before: int, after: int) -> tuple[list[np.ndarray], list]:
        m = ElevationMap(cfg)
        stats = []
        for k, p in enumerate(frames):
            q = np.concatenate([np.full((before, 3), np.nan), p, np.repeat(far, after, 0)])
            stats.append(m.update(frame_of(q, SENSOR, image_shape=None), robot_at(), k * DT))
        s = m.snapshot()
        return [s.height_m, s.variance_m2, s.point_count], stats

    ref, ref_stats = go(0, 0)
    got, got_stats = go(*pad)
    for a, b in zip(ref, got, strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(ref_stats, got_stats, strict=True):
        assert (a.n_kept, a.n_accepted, a.n_fused_cells) == (b.n_kept, b.n_accepted,
                                                             b.n_fused_cells)
        assert b.n_input == a.n_input + sum(pad)


def test_dropped_points_inside_the_kept_span_change_nothing():
    # Dropped points between kept ones are sent to the border ring (grid x 0, or an index
    # that clamps there): NaN in any coordinate, too far, too high above the sensor, off
    # the grid, coordinates whose grid index overflows int32. (Frames cannot hold inf.)
    # The map and the counts must equal those of the bare frame.
    rng = np.random.default_rng(24)
    frames = [render(plane(0.05), SENSOR, rng) for _ in range(3)]
    cfg = ElevationMapConfig(visibility_clearing=False, preprocess=BAND_OFF)
    junk = np.array([[1.2, np.nan, -0.5], [1.2, 0.1, np.nan], [np.nan, 0.0, -0.5],
                     [np.nan, np.nan, np.nan], [5.0, 0.0, -1.0], [1.2, 0.0, 2.0],
                     [1.9, 50.0, -0.5], [1.9, -50.0, -0.5], [1.2, 1e30, -0.5],
                     [1.2, -1e30, -0.5], [1.2, 0.0, -1e30]])

    def go(mix: bool) -> tuple[list[np.ndarray], list]:
        m = ElevationMap(cfg)
        stats = []
        for k, p in enumerate(frames):
            q = p
            if mix:  # one junk point after every 7 points, cycling through the kinds
                at = np.arange(7, len(p), 7)
                q = np.insert(p, at, junk[np.arange(len(at)) % len(junk)], axis=0)
            stats.append(m.update(frame_of(q, SENSOR, image_shape=None), robot_at(), k * DT))
        s = m.snapshot()
        return [s.height_m, s.variance_m2, s.point_count, s.valid], stats

    ref, ref_stats = go(False)
    got, got_stats = go(True)
    for a, b in zip(ref, got, strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(ref_stats, got_stats, strict=True):
        assert (a.n_kept, a.n_accepted, a.n_fused_cells, a.n_reseeded_cells) == (
            b.n_kept, b.n_accepted, b.n_fused_cells, b.n_reseeded_cells)
    assert ref_stats[-1].n_fused_cells > 1000


def test_small_frames_run_on_one_thread_with_the_same_map(monkeypatch):
    # Below cpu_parallel_min_points the update runs on one torch thread; the map must not
    # depend on that, and the caller's thread count must come back, also after an error.
    rng = np.random.default_rng(25)
    frames = [render(plane(0.02), SENSOR, rng) for _ in range(4)]
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        maps = [ElevationMap(ElevationMapConfig(cpu_parallel_min_points=n)) for n in (0, 10**9)]
        seen: list[int] = []
        inner = maps[1]._update

        def spy(*args, **kwargs):
            seen.append(torch.get_num_threads())
            return inner(*args, **kwargs)

        monkeypatch.setattr(maps[1], "_update", spy)
        for k, p in enumerate(frames):
            for m in maps:
                m.update(frame_of(p, SENSOR), robot_at(0.02 * k), k * DT)
                assert torch.get_num_threads() == 2
        assert seen == [1] * len(frames)
        a, b = (m.snapshot() for m in maps)
        for x, y in ((a.height_m, b.height_m), (a.variance_m2, b.variance_m2),
                     (a.point_count, b.point_count)):
            np.testing.assert_array_equal(x, y)

        def boom(*args, **kwargs):
            raise RuntimeError("boom")

        monkeypatch.setattr(maps[1], "_update", boom)
        with pytest.raises(RuntimeError, match="boom"):
            maps[1].update(frame_of(frames[0], SENSOR), robot_at(), 1.0)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)


def test_a_kept_point_in_the_last_few_of_a_frame_is_fused():
    # Frame sizes that are not multiples of 8 leave a tail of flags outside the eight-at-a-
    # time span test; a kept point there must count like the same point at the front.
    rng = np.random.default_rng(23)
    p = render(plane(0.05), SENSOR, rng)
    ok = np.flatnonzero(np.isfinite(p).all(axis=1) & (p[:, 0] > 1.0) & (p[:, 0] < 1.8))
    extra = p[ok[:3]] + (0.0, 0.0, 0.004)
    cfg = ElevationMapConfig(dtype="float64", visibility_clearing=False, preprocess=BAND_OFF)
    body = np.full((14, 3), np.nan)  # 14 + 3 points: the last lies beyond the last full word
    snaps, stats = [], []
    for q in (np.concatenate([body, extra]), np.concatenate([extra, body])):
        m = ElevationMap(cfg)
        m.update(frame_of(p, SENSOR), robot_at(), 0.0)
        stats.append(m.update(frame_of(q, SENSOR, image_shape=None), robot_at(), DT))
        snaps.append(m.snapshot())
    assert stats[0].n_kept == stats[1].n_kept == 3
    np.testing.assert_array_equal(snaps[0].point_count, snaps[1].point_count)
    np.testing.assert_allclose(snaps[0].height_m, snaps[1].height_m, atol=1e-12)


def test_a_frame_with_nothing_kept_changes_nothing():
    rng = np.random.default_rng(22)
    m = ElevationMap(ElevationMapConfig(preprocess=BAND_OFF))
    run_frames(m, plane(0.0), 2, rng)
    before = m.snapshot()
    for n in (0, 5, 16, 21):
        pts = np.full((n, 3), np.nan)
        pts[: n // 2] = (5.0, 0.0, -1.0)  # beyond max_depth_m
        st = m.update(frame_of(pts, SENSOR, image_shape=None), robot_at(), 2 * DT)
        assert (st.n_input, st.n_kept, st.n_fused_cells, st.n_visibility_cells) == (n, 0, 0, 0)
    after = m.snapshot()
    np.testing.assert_array_equal(before.height_m, after.height_m)
    np.testing.assert_array_equal(before.point_count, after.point_count)


def test_layers_by_name_snapshot_and_cell_centre_convention():
    m = ElevationMap(ElevationMapConfig(length_m=1.0, resolution_m=0.1, visibility_clearing=False,
                                        seed_min_points=1,  # a cell from the two points
                                        preprocess=PreprocessConfig(min_depth_m=0.1,
                                                                    near_band_angle_rad=1.5)))
    sensor = pose(rot_y(math.pi / 2), [0.0, 0.0, 1.0])  # looking straight down
    q = np.array([[0.33, -0.12, 0.2], [0.36, -0.17, 0.201]])  # both in one cell
    pts = (q - sensor[:3, 3]) @ sensor[:3, :3]
    m.update(PointCloudFrame(Header(), pts.astype(np.float32), sensor), robot_at(), 1.5)
    s = m.snapshot()
    i, j = np.argwhere(s.valid)[0]
    assert s.valid.sum() == 1
    cx, cy = s.cell_centers()
    assert abs(cx[i] - 0.35) < 1e-9 and abs(cy[j] + 0.15) < 1e-9  # centre of [0.3,0.4)x[-0.2,-0.1)
    assert tuple(m.xy_to_index([0.33, -0.12])) == (i, j)
    assert abs(s.height_m[i, j] - 0.2005) < 1e-5  # equal variances: the mean
    assert s.point_count[i, j] == 2 and s.last_update_s[i, j] == 1.5 and s.stamp_s == 1.5
    assert np.isnan(s.height_m[~s.valid]).all() and np.isnan(s.variance_m2[~s.valid]).all()
    with pytest.raises(ValueError):
        s.height_m[0, 0] = 1.0  # read-only
    np.testing.assert_array_equal(m.layer("valid").numpy(), s.valid)
    with pytest.raises(KeyError, match="valid layers: height, variance"):
        m.layer("heigth")
    # A layer is a copy: writing into it does not touch the map.
    h = m.layer(Layer.HEIGHT)
    h.fill_(5.0)
    assert abs(float(m.layer(Layer.HEIGHT)[i, j]) - 0.2005) < 1e-5


def test_shift_heights_patch_sampling_and_reset():
    rng = np.random.default_rng(12)
    m = ElevationMap(ElevationMapConfig(preprocess=BAND_OFF))
    run_frames(m, lambda x, y: 0.02 * x, 4, rng)
    before = m.snapshot()
    m.shift_heights(-0.05)
    after = m.snapshot()
    np.testing.assert_allclose(after.height_m, before.height_m - 0.05, atol=1e-6)
    np.testing.assert_array_equal(after.valid, before.valid)
    # Patch around (1.2, 0.1): brute force over cell centres.
    xc, yc = cell_centers(after)
    side = 0.075
    cx, cy = 1.2125, 0.1125  # a cell centre: the square holds 3 x 3 cells
    sel = (np.abs(xc - cx) <= side / 2 + 1e-9) & (np.abs(yc - cy) <= side / 2 + 1e-9)
    patch = m.sample_patch((cx, cy), side)
    assert patch.n_cells == sel.sum() == 9
    np.testing.assert_array_equal(np.sort(patch.heights_m[patch.valid]),
                                  np.sort(after.height_m[sel & after.valid].astype(np.float64)))
    assert patch.median_height_m == pytest.approx(np.median(after.height_m[sel & after.valid]))
    assert abs(patch.median_height_m - (0.02 * cx - 0.05)) < 0.015
    h, v, ok = m.cells_in_square(np.array([cx, cy]), side)
    assert h.shape == v.shape == ok.shape == (3, 3)
    outside = m.sample_patch((50.0, 0.0), side)
    assert outside.n_cells == 0 and math.isnan(outside.median_height_m)
    m.reset()
    assert not m.layer(Layer.VALID).any() and m.stamp_s is None


def test_variance_grows_and_old_cells_are_dropped():
    rng = np.random.default_rng(13)
    cfg = ElevationMapConfig(process_noise_m2_per_s=1e-3, max_variance_m2=0.004,
                             preprocess=BAND_OFF, visibility_clearing=False)
    m = ElevationMap(cfg)
    t = run_frames(m, plane(0.0), 2, rng)
    v0 = m.snapshot().variance_m2
    far = pose(rot_y(0.75), [0.0, 0.0, 1.0])
    empty = PointCloudFrame(Header(), np.zeros((0, 3), np.float32), far)
    t_last = t - DT  # time of the last frame
    m.update(empty, robot_at(), t_last + 1.0)
    v1 = m.snapshot().variance_m2
    ok = np.isfinite(v0)
    np.testing.assert_allclose(v1[ok], v0[ok] + 1e-3 * 1.0, rtol=1e-5, atol=1e-9)
    m.update(empty, robot_at(), t_last + 5.0)
    assert not m.snapshot().valid.any()


def test_points_above_the_sensor_limit_are_ignored():
    m = ElevationMap(ElevationMapConfig(length_m=1.0, resolution_m=0.1,
                                        max_height_above_sensor_m=0.2, seed_min_points=1,
                                        preprocess=PreprocessConfig(min_depth_m=0.1,
                                                                    near_band_angle_rad=1.5)))
    sensor = pose(np.eye(3), [-0.45, 0.0, 0.5])
    pts = np.array([[0.6, 0.0, 0.1], [0.6, 0.2, 0.3], [0.6, -0.2, np.nan]], np.float32)
    st = m.update(PointCloudFrame(Header(), pts, sensor), robot_at(), 0.0)
    assert st.n_kept == 1 and m.snapshot().valid.sum() == 1


def test_bad_input_and_config_raise_typed_errors():
    m = ElevationMap()
    sensor = SENSOR
    f = frame_of(render(plane(0.0), sensor, None), sensor)
    m.update(f, robot_at(), 1.0)
    with pytest.raises(MapInputError, match="backwards"):
        m.update(f, robot_at(), 0.5)
    with pytest.raises(MapInputError, match="finite"):
        m.update(f, robot_at(), math.nan)
    with pytest.raises(MapInputError, match="PointCloudFrame"):
        m.update(np.zeros((3, 3)), robot_at(), 2.0)  # type: ignore[arg-type]
    with pytest.raises(MapInputError, match="finite"):
        m.shift_heights(math.inf)
    with pytest.raises(ConfigError, match="whole number"):
        ElevationMapConfig(length_m=1.0, resolution_m=0.3)
    for bad in (-1, 1.5, True):
        with pytest.raises(ConfigError, match="cpu_parallel_min_points"):
            ElevationMapConfig(cpu_parallel_min_points=bad)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="unknown key 'resolution'"):
        from_mapping(ElevationMapConfig, {"resolution": 0.05})
    cfg = from_mapping(ElevationMapConfig, {"resolution_m": 0.05, "noise": {"scale": 2.0},
                                            "preprocess": {"max_depth_m": 3.0}})
    assert cfg.cells_per_side == 80 and cfg.noise.scale == 2.0
    assert cfg.preprocess.max_depth_m == 3.0


def test_foot_points_do_not_reach_the_map():
    """Leg points inside a foot box leave the map exactly as the floor alone would."""
    rng = np.random.default_rng(14)
    foot = pose(rot_z(0.2), [1.2, 0.0, 0.0])
    state = RobotState(Header(), np.eye(4), np.zeros(6), foot, pose(np.eye(3), [-9, 0, 0]))
    floor = render(plane(0.0), SENSOR, rng)
    toe = foot[:3, 3] + 0.087 * foot[:3, 0]
    leg = toe + rng.uniform([-0.6, -0.06, 0.05], [0.2, 0.06, 0.45], size=(3000, 3)) @ foot[:3, :3].T
    leg_s = (leg - SENSOR[:3, 3]) @ SENSOR[:3, :3]
    a, b = ElevationMap(), ElevationMap()
    a.update(PointCloudFrame(Header(), floor.astype(np.float32), SENSOR), state, 0.0)
    both = np.concatenate([floor, leg_s]).astype(np.float32)
    st = b.update(PointCloudFrame(Header(), both, SENSOR), state, 0.0)
    sa, sb = a.snapshot(), b.snapshot()
    np.testing.assert_array_equal(sa.valid, sb.valid)
    np.testing.assert_array_equal(sa.height_m, sb.height_m)
    assert st.n_input == len(both)


def test_voxel_filter_path_agrees_with_raw_points():
    rng = np.random.default_rng(15)
    raw = ElevationMap(ElevationMapConfig(preprocess=BAND_OFF))
    vox = ElevationMap(ElevationMapConfig(preprocess=PreprocessConfig(near_band_fraction=0.0,
                                                                      voxel_size_m=0.01)))
    t = 0.0
    for _ in range(5):
        pts = render(plane(0.05), SENSOR, rng)
        raw.update(frame_of(pts, SENSOR), robot_at(), t)
        vox.update(frame_of(pts, SENSOR), robot_at(), t)
        t += DT
    a, b = raw.snapshot(), vox.snapshot()
    both = a.valid & b.valid & (a.point_count >= 10)
    assert both.sum() > 1500
    assert float(np.max(np.abs(a.height_m[both] - b.height_m[both]))) < 0.01
    np.testing.assert_allclose(np.median(b.variance_m2[both] / a.variance_m2[both]), 1.0,
                               rtol=0.2)


# --------------------------------------------------------------------------------------
# CUDA and validation data
# --------------------------------------------------------------------------------------


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_cpu_and_cuda_agree(dtype):
    rng = np.random.default_rng(16)
    terrain = lambda x, y: np.where(y > 0.0125, 0.15, 0.0) + 0.03 * np.sin(3 * x)  # noqa
    frames = [render(terrain, SENSOR, rng) for _ in range(6)]
    cfg = ElevationMapConfig(dtype=dtype, preprocess=BAND_OFF)
    maps = {dev: ElevationMap(cfg, device=dev) for dev in ("cpu", "cuda")}
    for k, p in enumerate(frames):
        for m in maps.values():
            m.update(frame_of(p, SENSOR), robot_at(0.02 * k), k * DT)
    a, b = maps["cpu"].snapshot(), maps["cuda"].snapshot()
    if dtype == "float64":
        np.testing.assert_array_equal(a.valid, b.valid)
        np.testing.assert_allclose(a.height_m, b.height_m, atol=1e-5, equal_nan=True)
        np.testing.assert_allclose(a.variance_m2, b.variance_m2, atol=1e-5, equal_nan=True)
    else:
        # float32 sums in another order can flip a gate decision on a borderline point.
        agree = (a.valid == b.valid) & (~a.valid | (np.abs(a.height_m - b.height_m) < 1e-5))
        assert agree.mean() > 0.999


@pytest.mark.validation
def test_flat_ground_scan_every_cell_within_3cm(validation_data):
    o3d = pytest.importorskip("open3d")
    path = validation_data / "flat_ground_scan" / "plane_noisy.pcd"
    q = np.asarray(o3d.io.read_point_cloud(str(path)).points)
    assert q.shape[0] == 56423
    c = q.mean(axis=0)
    # A virtual sensor 1.5 m above the cloud looking straight down (sensor x = -z).
    sensor = pose(rot_y(math.pi / 2), [c[0], c[1], c[2] + 1.5])
    pts = (q - sensor[:3, 3]) @ sensor[:3, :3]
    # The scan comes from a sensor about 23 m away (PCD VIEWPOINT), not a D435: calibrate a
    # constant noise from the data, the robust spread of the residuals of a plane fit.
    a = np.column_stack([q[:, :2], np.ones(len(q))])
    resid = q[:, 2] - a @ np.linalg.lstsq(a, q[:, 2], rcond=None)[0]
    sigma = 1.4826 * float(np.median(np.abs(resid - np.median(resid))))
    assert 0.01 < sigma < 0.05
    cfg = ElevationMapConfig(length_m=6.0, resolution_m=0.1, visibility_clearing=False,
                             noise=StructuredLightNoise(normal_a_m=sigma, normal_b_per_m=0.0,
                                                        lateral_factor=0.0),
                             preprocess=PreprocessConfig(min_depth_m=0.1, max_depth_m=10.0,
                                                         near_band_angle_rad=math.pi / 2))
    m = ElevationMap(cfg)
    m.update(PointCloudFrame(Header(), pts.astype(np.float32), sensor), robot_at(c[0], c[1]), 0.0)
    s = m.snapshot()
    ok = s.valid & (s.point_count >= 4)  # upstream: min_num_points_per_cell 4
    assert ok.sum() > 300
    h = s.height_m[ok]
    # Upstream check: every cell within 3 cm of the first cell grid_map visits (its index
    # (0, 0) is the +x, +y corner; it walks x downward first).
    first = next(s.height_m[i, j] for j in range(s.shape[1])[::-1] for i in range(s.shape[0])[::-1]
                 if ok[i, j])
    assert float(np.max(np.abs(h - first))) < 0.03
    # The whole spread (the literal "every cell within 3 cm of the others") is
    # 3.4 cm, and it is the data's, not the map's: with one frame and a constant noise, no
    # point is farther than the re-seed gate (2.5 sqrt(2) sigma = 10.5 cm) from its cell's
    # median, so every cell holds exactly the mean of its points, the naive per-cell mean
    # that grid_map's note gives 0.034 m for.
    ix = np.floor((q[:, 0] - s.origin_xy_m[0]) / 0.1).astype(np.int64)
    iy = np.floor((q[:, 1] - s.origin_xy_m[1]) / 0.1).astype(np.int64)
    lin = ix * s.shape[1] + iy
    cnt = np.bincount(lin, minlength=s.height_m.size).reshape(s.shape)
    mean = (np.bincount(lin, weights=q[:, 2], minlength=s.height_m.size).reshape(s.shape)
            / np.maximum(cnt, 1))
    np.testing.assert_array_equal(s.point_count[ok], cnt[ok])
    np.testing.assert_allclose(h, mean[ok], atol=2e-5)
    # Of those 3.4 cm, the tilt of the ground (a plane fit, ~0.7 deg) spans 2.0 cm over the
    # observed cells, and the lowest cell is a 4-point cell at the edge of the scan whose
    # mean has a standard deviation of sigma / 2 = 1.5 cm. Between cells with enough points
    # for a 1 cm standard deviation (the map's own variance), it is 3.2 cm.
    xc, yc = cell_centers(s)
    fit = np.linalg.lstsq(a, q[:, 2], rcond=None)[0]
    tilt = (fit[0] * xc + fit[1] * yc + fit[2])[ok]
    assert 0.018 < float(np.max(tilt) - np.min(tilt)) < 0.022
    assert 0.033 < float(np.max(h) - np.min(h)) < 0.036
    sure = s.variance_m2[ok] <= 1e-4
    assert 0.03 < float(np.max(h[sure]) - np.min(h[sure])) < 0.033
    assert float(np.percentile(h, 99) - np.percentile(h, 1)) < 0.03


# --------------------------------------------------------------------------------------
# Re-seed rule: persistence and agreement
# --------------------------------------------------------------------------------------

STEEP = pose(rot_y(1.2), [0.0, 0.0, 1.5])  # 69 degrees down: height sigma about 7 mm
TARGET_XY = (0.35, 0.05)  # centre of the cell [0.3, 0.4) x [0, 0.1) of the map below


def reseed_map(agreement: float) -> ElevationMap:
    return ElevationMap(ElevationMapConfig(
        length_m=1.0, resolution_m=0.1, visibility_clearing=False, reseed_min_agreement=agreement,
        preprocess=PreprocessConfig(near_band_angle_rad=math.pi / 2, crop_feet=False)))


def cell_points(heights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Sensor-frame points of STEEP at the given odom heights, spread over the target cell."""
    xy = np.asarray(TARGET_XY) + rng.uniform(-0.04, 0.04, size=(len(heights), 2))
    q = np.column_stack([xy, heights])
    return (q - STEEP[:3, 3]) @ STEEP[:3, :3]


def supported_cell(agreement: float, rng: np.random.Generator) -> tuple[ElevationMap, float]:
    """A map whose target cell holds 0.30 m from 300 points (10 frames of 30)."""
    m = reseed_map(agreement)
    t = 0.0
    for _ in range(10):
        pts = cell_points(0.30 + rng.normal(0.0, 0.002, 30), rng)
        m.update(frame_of(pts, STEEP, None), robot_at(), t)
        t += DT
    return m, t


def target(m: ElevationMap) -> tuple[float, int]:
    s = m.snapshot()
    i, j = m.xy_to_index(TARGET_XY)
    assert s.valid[i, j]
    return float(s.height_m[i, j]), int(s.point_count[i, j])


@pytest.mark.parametrize("agreement", [0.75, 0.0])
def test_riser_points_do_not_replace_a_supported_cell(agreement):
    # Riser-like points: 8 per frame spread over 0.33-0.45 m (a vertical face seen steeply),
    # with 2 tread points, for 6 frames: the rejected points outnumber the accepted ones in
    # every frame, so the persistence rule alone re-seeds (agreement 0 is the rule without
    # the agreement test, the case that must fail).
    rng = np.random.default_rng(40)
    m, t = supported_cell(agreement, rng)
    h0, n0 = target(m)
    assert abs(h0 - 0.30) < 0.002 and n0 == 300
    riser = np.linspace(0.33, 0.45, 8)
    reseeds = 0
    for _ in range(6):
        z = np.concatenate([riser + rng.normal(0.0, 0.002, 8), 0.30 + rng.normal(0.0, 0.002, 2)])
        reseeds += m.update(frame_of(cell_points(z, rng), STEEP, None), robot_at(), t) \
            .n_reseeded_cells
        t += DT
    h, n = target(m)
    if agreement > 0.0:
        assert reseeds == 0
        assert abs(h - 0.30) < 0.003
        assert n == 300 + 12  # the tread points were fused
    else:
        assert reseeds > 0 and h > 0.33


def test_a_persistent_change_is_adopted_after_reseed_frames():
    rng = np.random.default_rng(41)
    m, t = supported_cell(0.75, rng)
    cfg = m.config
    for k in range(cfg.reseed_frames):  # an object 10 cm high is put on the cell
        pts = cell_points(0.40 + rng.normal(0.0, 0.002, 10), rng)
        st = m.update(frame_of(pts, STEEP, None), robot_at(), t)
        t += DT
        h, n = target(m)
        if k < cfg.reseed_frames - 1:
            assert st.n_reseeded_cells == 0 and abs(h - 0.30) < 0.003 and n == 300
    assert st.n_reseeded_cells == 1
    assert abs(h - 0.40) < 0.003 and n == 10


def test_an_empty_cell_is_created_only_after_seed_min_points():
    # One point per frame into an empty cell (the spill of an edge's points into a cell the
    # edge hides): nothing until the cell has received seed_min_points, then a cell from
    # that frame's points alone.
    rng = np.random.default_rng(42)
    m = reseed_map(0.75)
    k = m.config.seed_min_points
    assert k > 1
    i, j = m.xy_to_index(TARGET_XY)
    t = 0.0
    for frame in range(1, k + 1):
        z = 0.30 + 0.01 * frame
        st = m.update(frame_of(cell_points(np.array([z]), rng), STEEP, None), robot_at(), t)
        t += DT
        s = m.snapshot()
        assert s.valid.sum() == (1 if frame == k else 0)
    assert st.n_reseeded_cells == 1 and st.n_accepted == 1
    assert abs(s.height_m[i, j] - (0.30 + 0.01 * k)) < 1e-5 and s.point_count[i, j] == 1
