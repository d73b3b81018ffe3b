"""Simulated depth camera against an exact ray-prism intersection written here."""

from __future__ import annotations

import math

import numpy as np
import pytest

from foothold_api.errors import ConfigError
from sim.biped import biped_model
from sim.camera import CameraConfig, DepthCamera, noise_sigma_m
from sim.terrain import Box, Ramp, Terrain, make_terrain
from sim.world import World


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _sensor_pose(x: float, y: float, base_z: float, yaw: float) -> np.ndarray:
    """Camera pose on the biped's pelvis (35 degrees down)."""
    T = np.eye(4)
    T[:3, :3] = _rot_z(yaw)
    T[:3, 3] = [x, y, base_z]
    return T @ biped_model().T_base_camera


def _halfspaces(prim: Box | Ramp) -> tuple[np.ndarray, np.ndarray]:
    """World-frame half-spaces a . p <= b of a primitive, from its raw fields."""
    cx, cy = prim.center_xy
    sx, sy = prim.size_xy
    c, s = math.cos(prim.yaw_rad), math.sin(prim.yaw_rad)
    ex, ey = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
    ctr = np.array([cx, cy, 0.0])
    A = [ex, -ex, ey, -ey, np.array([0, 0, -1.0])]
    b = [ex @ ctr + sx / 2, -ex @ ctr + sx / 2, ey @ ctr + sy / 2, -ey @ ctr + sy / 2,
         -prim.z_bottom_m]
    if isinstance(prim, Box):
        A.append(np.array([0, 0, 1.0]))
        b.append(prim.z_top_m)
    else:
        # Top plane through the start edge (height z_start) and end edge (z_end).
        p0 = ctr + (-sx / 2) * ex + np.array([0, 0, prim.z_start_m])
        p1 = ctr + (sx / 2) * ex + np.array([0, 0, prim.z_end_m])
        n = np.cross(p1 - p0, ey)
        n = n / np.linalg.norm(n)
        if n[2] < 0:
            n = -n
        A.append(n)
        b.append(float(n @ p0))
    return np.array(A), np.array(b)


def _raycast(terrain: Terrain, origin: np.ndarray, dirs: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameter t of the first hit (inf: none) and hit id (primitive * 8 + plane).

    Rays are ``origin + t * dirs`` (dirs (N, 3)); Cyrus-Beck clipping against
    each convex prism.
    """
    best = np.full(len(dirs), np.inf)
    hit_id = np.full(len(dirs), -1)
    prims = list(terrain.primitives)
    if terrain.ground_height_m is not None:
        g = terrain.ground_height_m
        prims.append(Box(center_xy=(0, 0), size_xy=(200, 200), z_top_m=g, z_bottom_m=g - 1))
    for pi, prim in enumerate(prims):
        A, b = _halfspaces(prim)
        num = b[:, None] - A @ origin[:, None]  # (m, 1)
        den = A @ dirs.T  # (m, N)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / den
        t_enter = np.where(den < 0, t, -np.inf)
        t_exit = np.where(den > 0, t, np.inf)
        outside_parallel = np.any((den == 0) & (num < 0), axis=0)
        te = t_enter.max(axis=0)
        tx = t_exit.min(axis=0)
        plane = t_enter.argmax(axis=0)
        ok = (te <= tx) & (te > 0) & ~outside_parallel
        closer = ok & (te < best)
        best[closer] = te[closer]
        hit_id[closer] = pi * 8 + plane[closer]
    return best, hit_id


def _reference_depth(cam: DepthCamera, terrain: Terrain, T: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Exact depth per pixel and a mask of pixels whose footprint straddles two surfaces."""
    cfg = cam.config
    w, h = cfg.width_px, cfg.height_px
    fx = 0.5 * w / math.tan(math.radians(cfg.hfov_deg) / 2)
    fy = 0.5 * h / math.tan(math.radians(cfg.vfov_deg) / 2)
    cc, rr = np.meshgrid(np.arange(w), np.arange(h))
    ids = []
    depth = None
    for du, dv in ((0, 0), (-0.5, 0), (0.5, 0), (0, -0.5), (0, 0.5)):
        # Documented pixel centres: u = c - w/2, v = r + 1 - h/2.
        u = cc - w / 2 + du
        v = rr + 1 - h / 2 + dv
        d_sensor = np.stack([np.ones_like(u, float), -u / fx, -v / fy], axis=-1).reshape(-1, 3)
        t, hid = _raycast(terrain, T[:3, 3], d_sensor @ T[:3, :3].T)
        if depth is None:
            depth = t.reshape(h, w)  # x of the sensor-frame ray is 1: t is the depth
        ids.append(hid.reshape(h, w))
    assert depth is not None
    straddle = np.any(np.stack(ids) != ids[0], axis=0)
    in_range = (depth >= cfg.min_depth_m) & (depth <= cfg.max_depth_m)
    # Pixels whose neighbours cross the depth limits are ambiguous too.
    depth = np.where(in_range, depth, np.nan)
    return depth, straddle


def _yawed_blocks() -> Terrain:
    prims: list[Box | Ramp] = [
        Box(center_xy=(1.6, 0.3), size_xy=(0.5, 0.4), yaw_rad=0.4, z_top_m=0.2, z_bottom_m=-0.2),
        Ramp(center_xy=(2.4, -0.4), size_xy=(0.8, 0.5), yaw_rad=-0.7, z_start_m=0.0,
             z_end_m=0.3, z_bottom_m=-0.2),
        Box(center_xy=(3.2, 0.5), size_xy=(0.6, 0.3), yaw_rad=1.1, z_top_m=0.35,
            z_bottom_m=-0.2),
    ]
    return Terrain(prims, ground_height_m=0.0)


CASES = [
    ("stairs", make_terrain("stairs", rise_m=0.15, tread_m=0.5), (0.8, 0.0, 1.04, 0.0)),
    ("stairs_down", make_terrain("stairs", rise_m=0.15, tread_m=1.0, direction="down"),
     (1.2, 0.1, 1.04, 0.2)),
    ("slope", make_terrain("slope", angle_deg=15.0), (0.5, 0.0, 1.04, -0.3)),
    ("stones", make_terrain("stepping_stones", height_jitter_m=0.05, seed=2),
     (1.0, 0.0, 1.04, 0.1)),
    ("yawed", _yawed_blocks(), (0.3, 0.0, 1.04, 0.1)),
]


@pytest.fixture(scope="module")
def worlds():
    out = {name: World(t) for name, t, _ in CASES}
    yield out
    for w in out.values():
        w.close()


@pytest.mark.parametrize(("name", "terrain", "pose"), CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize("size", [(160, 90), (240, 135)])
def test_depth_matches_exact_raycast(worlds, name, terrain, pose, size) -> None:
    cam = DepthCamera(CameraConfig.ideal(width_px=size[0], height_px=size[1]))
    T = _sensor_pose(*pose)
    depth = cam.render_depth(worlds[name], T)
    ref, straddle = _reference_depth(cam, terrain, T)
    both = np.isfinite(depth) & np.isfinite(ref) & ~straddle
    assert both.sum() > 0.2 * depth.size
    err = np.abs(depth[both] - ref[both])
    assert err.max() < 1e-3, (err.max(), np.unravel_index(np.argmax(err), err.shape))
    # Validity agrees except on pixels that straddle surfaces or the range limits.
    mismatch = (np.isfinite(depth) != np.isfinite(ref)) & ~straddle
    assert mismatch.mean() < 0.01


@pytest.mark.parametrize(("name", "terrain", "pose"), CASES, ids=[c[0] for c in CASES])
def test_cloud_in_world_lies_on_true_terrain(worlds, name, terrain, pose) -> None:
    cam = DepthCamera(CameraConfig.ideal())
    T = _sensor_pose(*pose)
    frame = cam.capture(worlds[name], T, stamp_ns=5)
    pts = frame.points.astype(np.float64)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    assert len(pts) > 0.2 * cam.config.width_px * cam.config.height_px
    pw = pts @ T[:3, :3].T + T[:3, 3]
    # Distance to the solid's surface: the largest signed half-space violation
    # (inside a convex prism: minus the distance to the nearest face).
    dist = np.full(len(pw), np.inf)
    prims = list(terrain.primitives)
    if terrain.ground_height_m is not None:
        g = terrain.ground_height_m
        prims.append(Box(center_xy=(0, 0), size_xy=(200, 200), z_top_m=g, z_bottom_m=g - 1))
    for prim in prims:
        A, b = _halfspaces(prim)
        dist = np.minimum(dist, np.abs((pw @ A.T - b).max(axis=1)))
    # float32 storage of points contributes up to ~1e-6 relative.
    assert dist.max() < 1e-3
    on_top = np.abs(pw[:, 2] - terrain.height(pw[:, :2])) < 1e-3
    assert on_top.mean() > 0.5


def test_capture_packaging_and_estimated_pose(worlds) -> None:
    cam = DepthCamera(CameraConfig.ideal())
    T = _sensor_pose(0.8, 0.0, 1.04, 0.0)
    T_est = T.copy()
    T_est[2, 3] += 0.03
    f = cam.capture(worlds["stairs"], T, stamp_ns=123, seq=4, T_odom_sensor=T_est)
    assert f.image_shape == (90, 160) and f.points.shape == (14400, 3)
    assert f.points.dtype == np.float32 and f.header.frame_id == "camera"
    assert f.header.stamp_ns == 123 and f.header.seq == 4
    assert np.array_equal(f.sensor_pose, T_est)
    # Row-major pixel order: the top row looks further away than the bottom row.
    img = f.points[:, 0].reshape(90, 160)
    assert np.nanmean(img[5]) > np.nanmean(img[85])


def test_axial_noise_matches_model(worlds) -> None:
    cfg = CameraConfig.ideal(width_px=320, height_px=180, axial_noise=True)
    cam = DepthCamera(cfg, rng=np.random.default_rng(3))
    T = _sensor_pose(0.5, 0.0, 1.04, 0.0)
    depth = cam.render_depth(worlds["slope"], T)
    clean = cam.points_from_depth(depth)
    noisy = cam.apply_noise(depth)
    ok = np.isfinite(noisy[..., 0]) & np.isfinite(clean[..., 0])
    sigma = 0.000611 + 0.003587 * (depth[ok] - 0.3515) ** 2  # cited D435 model
    z = (noisy[..., 0][ok] - clean[..., 0][ok]) / sigma
    n = z.size
    assert n > 20_000
    assert abs(z.mean()) < 4 / math.sqrt(n)
    assert abs(z.std() - 1) < 0.03
    # The noise is along each pixel's ray: the bearing is unchanged.
    ratio_y = noisy[..., 1][ok] / noisy[..., 0][ok]
    np.testing.assert_allclose(ratio_y, (clean[..., 1] / clean[..., 0])[ok], atol=1e-12)
    np.testing.assert_allclose(noise_sigma_m(depth[ok], cfg), sigma)


def test_lateral_noise_matches_model(worlds) -> None:
    cfg = CameraConfig.ideal(lateral_noise=True, lateral_k=0.01)
    cam = DepthCamera(cfg, rng=np.random.default_rng(4))
    T = _sensor_pose(0.8, 0.0, 1.04, 0.0)
    depth = cam.render_depth(worlds["stairs"], T)
    clean = cam.points_from_depth(depth)
    noisy = cam.apply_noise(depth)
    ok = np.isfinite(noisy[..., 0])
    assert np.array_equal(noisy[..., 0][ok], clean[..., 0][ok])
    z = (noisy[..., 1:][ok] - clean[..., 1:][ok]) / (0.01 * depth[ok])[:, None]
    assert abs(z.std() - 1) < 0.03 and abs(z.mean()) < 0.03


def test_invalid_pixels_and_edge_dropout(worlds) -> None:
    T = _sensor_pose(1.0, 0.0, 1.04, 0.1)
    ideal = DepthCamera(CameraConfig.ideal(width_px=320, height_px=180))
    depth = ideal.render_depth(worlds["stones"], T)
    valid = np.isfinite(depth)
    p = 0.05
    cam = DepthCamera(CameraConfig.ideal(width_px=320, height_px=180, invalid_pixels=True,
                                         invalid_pixel_probability=p),
                      rng=np.random.default_rng(5))
    dropped = valid & ~np.isfinite(cam.apply_noise(depth)[..., 0])
    n = valid.sum()
    assert abs(dropped.sum() - p * n) < 4 * math.sqrt(n * p * (1 - p))

    cam = DepthCamera(CameraConfig.ideal(width_px=320, height_px=180, edge_dropout=True,
                                         edge_dropout_probability=0.5, edge_jump_fraction=0.05),
                      rng=np.random.default_rng(6))
    dropped = valid & ~np.isfinite(cam.apply_noise(depth)[..., 0])
    # Edges computed here: a 4-neighbour invalid or more than 5 % deeper/shallower.
    edge = np.zeros_like(valid)
    h, w = depth.shape
    for r in range(h):
        for c in range(w):
            if not valid[r, c]:
                continue
            for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                rr, cc = r + dr, c + dc
                if 0 <= rr < h and 0 <= cc < w:
                    dn = depth[rr, cc]
                    if not np.isfinite(dn) or abs(dn - depth[r, c]) > 0.05 * min(dn, depth[r, c]):
                        edge[r, c] = True
    assert not np.any(dropped & ~edge)
    ne = edge.sum()
    assert ne > 200
    assert abs(dropped.sum() - 0.5 * ne) < 4 * math.sqrt(ne * 0.25)


def test_same_seed_identical_bytes(worlds) -> None:
    T = _sensor_pose(0.8, 0.0, 1.04, 0.0)
    outs = []
    for seed in (11, 11, 12):
        cam = DepthCamera(CameraConfig(lateral_noise=True), rng=np.random.default_rng(seed))
        outs.append(cam.capture(worlds["stairs"], T, stamp_ns=0).points.tobytes())
    assert outs[0] == outs[1]
    assert outs[0] != outs[2]


def test_bad_config_and_input() -> None:
    with pytest.raises(ConfigError, match="rng"):
        DepthCamera(CameraConfig())
    with pytest.raises(ConfigError):
        CameraConfig(width_px=2000)
    with pytest.raises(ConfigError):
        CameraConfig(min_depth_m=7.0)
    with pytest.raises(ConfigError):
        CameraConfig(invalid_pixel_probability=1.5)
    cam = DepthCamera(CameraConfig.ideal())
    with pytest.raises(ConfigError):
        cam.points_from_depth(np.zeros((3, 3)))
    with World(make_terrain("flat")) as w:
        with pytest.raises(ConfigError):
            cam.render_depth(w, np.full((4, 4), np.nan))
        with pytest.raises(ConfigError):
            cam.render_depth(w, np.diag([2.0, 1.0, 1.0, 1.0]))
