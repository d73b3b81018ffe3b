"""Simulated depth camera modelled on an Intel RealSense D455.

Rendering uses PyBullet's CPU renderer (TinyRenderer) on a :class:`sim.world.World`,
so the depth comes from exactly the terrain's geometry. The z-buffer is
linearised to depth along the optical axis, invalid and out-of-range
pixels become NaN, and a switchable noise model is applied:

- **Axial noise**: Gaussian along each pixel's ray with the structured-light
  model ``sigma(d) = a + b (d - c)^2`` (``d`` the depth in metres).
  Coefficients: the Intel RealSense D435 values used by ANYbotics'
  elevation_mapping (``a = 0.000611 m, b = 0.003587 1/m, c = 0.3515 m``;
  ANCHOR_FACTS). The D455's longer baseline (95 mm against 50 mm) makes it
  less noisy, so these are conservative.
- **Lateral noise** (off by default): Gaussian perpendicular to the optical
  axis with ``sigma = k d``, ``k = 0.01576`` from the same source.
- **Edge dropout**: pixels at a depth discontinuity (a 4-neighbour whose depth
  differs by more than ``edge_jump_fraction * d``, or is invalid) are
  dropped with probability ``edge_dropout_probability``, as stereo matching
  fails at occlusion boundaries.
- **Random invalid pixels** with probability ``invalid_pixel_probability``.

Randomness comes only from the injected ``numpy.random.Generator``: the same
seed gives identical bytes.

Frames
------
The sensor frame is x forward along the optical axis, y left, z up (as in
:class:`foothold_api.messages.PointCloudFrame`). Pixel ``(r, c)`` (row 0 at
the top) looks along ``(1, -u / fx, -v / fy)`` with
``u = c - w / 2``, ``v = r + 1 - h / 2`` (TinyRenderer's pixel centres, measured:
half a pixel off the usual ``+ 0.5`` in each direction),
``fx = (w / 2) / tan(hfov / 2)`` and ``fy = (h / 2) / tan(vfov / 2)``;
:meth:`DepthCamera.pixel_rays` returns these directions. A point's x is its
depth.

Examples
--------
>>> import numpy as np
>>> from sim.terrain import make_terrain
>>> from sim.world import World
>>> cam = DepthCamera(CameraConfig.ideal())
>>> T = np.eye(4); T[2, 3] = 1.0
>>> T[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # looking straight down
>>> with World(make_terrain("flat")) as w:
...     frame = cam.capture(w, T, stamp_ns=0)
>>> frame.image_shape, round(float(np.nanmax(frame.points[:, 0])), 4)
((90, 160), 1.0)
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from foothold_api.config import check_nonnegative, check_positive, check_range
from foothold_api.errors import ConfigError
from foothold_api.messages import Header, PointCloudFrame

if TYPE_CHECKING:
    from sim.world import World

__all__ = ["CameraConfig", "DepthCamera", "noise_sigma_m"]

log = logging.getLogger(__name__)

MAX_WIDTH_PX = 1280
MAX_HEIGHT_PX = 720


@dataclass(frozen=True)
class CameraConfig:
    """Depth camera parameters (RealSense D455-like defaults).

    Parameters
    ----------
    width_px, height_px : int
        Image size; 160x90 for closed loop, up to 848x480 for recordings
        (1280x720 at most).
    hfov_deg, vfov_deg : float
        Field of view of the D455 depth stream, about 87 x 58 degrees.
    min_depth_m, max_depth_m : float
        Valid depth range (D455: about 0.4 m minimum at low resolution, 6 m
        recommended maximum).
    near_plane_m, far_plane_m : float
        Renderer clip planes (must enclose the valid range).
    axial_noise : bool
        Depth-dependent Gaussian noise along the ray.
    noise_a_m, noise_b_per_m, noise_c_m : float
        ``sigma = a + b (d - c)^2`` (D435 values from ANYbotics'
        elevation_mapping structured-light model; ANCHOR_FACTS).
    lateral_noise : bool
        Gaussian noise across the optical axis, ``sigma = lateral_k * d``.
    lateral_k : float
        0.01576 (same source).
    edge_dropout : bool
    edge_jump_fraction : float
        A neighbour deeper or shallower by more than this fraction of the
        depth marks an edge.
    edge_dropout_probability : float
    invalid_pixels : bool
    invalid_pixel_probability : float
    """

    width_px: int = 160
    height_px: int = 90
    hfov_deg: float = 87.0
    vfov_deg: float = 58.0
    min_depth_m: float = 0.4
    max_depth_m: float = 6.0
    near_plane_m: float = 0.05
    far_plane_m: float = 20.0
    axial_noise: bool = True
    noise_a_m: float = 0.000611
    noise_b_per_m: float = 0.003587
    noise_c_m: float = 0.3515
    lateral_noise: bool = False
    lateral_k: float = 0.01576
    edge_dropout: bool = True
    edge_jump_fraction: float = 0.05
    edge_dropout_probability: float = 0.5
    invalid_pixels: bool = True
    invalid_pixel_probability: float = 0.01

    def __post_init__(self) -> None:
        o = "CameraConfig"
        for name, hi in (("width_px", MAX_WIDTH_PX), ("height_px", MAX_HEIGHT_PX)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 2 <= v <= hi:
                raise ConfigError(f"{o}.{name} must be an int in [2, {hi}], got {v!r}")
        check_range(o, "hfov_deg", self.hfov_deg, 1.0, 170.0)
        check_range(o, "vfov_deg", self.vfov_deg, 1.0, 170.0)
        check_positive(o, "near_plane_m", self.near_plane_m)
        check_positive(o, "min_depth_m", self.min_depth_m)
        if not self.near_plane_m < self.min_depth_m < self.max_depth_m < self.far_plane_m:
            raise ConfigError(f"{o}: need near_plane_m < min_depth_m < max_depth_m < far_plane_m")
        for name in ("noise_a_m", "noise_b_per_m", "lateral_k", "edge_jump_fraction"):
            check_nonnegative(o, name, getattr(self, name))
        if not math.isfinite(self.noise_c_m):
            raise ConfigError(f"{o}.noise_c_m must be finite")
        for name in ("edge_dropout_probability", "invalid_pixel_probability"):
            check_range(o, name, getattr(self, name), 0.0, 1.0)
        for name in ("axial_noise", "lateral_noise", "edge_dropout", "invalid_pixels"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{o}.{name} must be true or false")

    @classmethod
    def ideal(cls, **overrides: Any) -> CameraConfig:
        """A configuration with every noise part switched off."""
        base = cls(axial_noise=False, lateral_noise=False, edge_dropout=False,
                   invalid_pixels=False)
        return replace(base, **overrides)

    @property
    def noisy(self) -> bool:
        """Whether any noise part is on."""
        return self.axial_noise or self.lateral_noise or self.edge_dropout or self.invalid_pixels


def noise_sigma_m(depth_m: npt.ArrayLike, config: CameraConfig) -> np.ndarray:
    """Axial noise standard deviation ``a + b (d - c)^2`` (metres) at depths ``depth_m``."""
    d = np.asarray(depth_m, dtype=np.float64)
    return config.noise_a_m + config.noise_b_per_m * (d - config.noise_c_m) ** 2


class DepthCamera:
    """Renders depth images and point clouds from a :class:`sim.world.World`.

    Parameters
    ----------
    config : CameraConfig, optional
    rng : numpy.random.Generator, optional
        Source of all noise; required when ``config`` has noise switched on.

    Raises
    ------
    ConfigError
        If noise is on and no ``rng`` is given.
    """

    def __init__(self, config: CameraConfig | None = None,
                 rng: np.random.Generator | None = None) -> None:
        self.config = CameraConfig() if config is None else config
        if self.config.noisy and rng is None:
            raise ConfigError("DepthCamera: noise is on, so pass a seeded rng "
                              "(numpy.random.default_rng(seed)) or use CameraConfig.ideal()")
        self.rng = rng
        cfg = self.config
        w, h = cfg.width_px, cfg.height_px
        self.fx = 0.5 * w / math.tan(math.radians(cfg.hfov_deg) / 2)
        self.fy = 0.5 * h / math.tan(math.radians(cfg.vfov_deg) / 2)
        # TinyRenderer's pixel centres (measured, ARCHITECTURE.md): u = c - w/2, v = r + 1 - h/2.
        u = np.arange(w) - 0.5 * w
        v = np.arange(h) + 1.0 - 0.5 * h
        rays = np.empty((h, w, 3))
        rays[..., 0] = 1.0
        rays[..., 1] = -u[None, :] / self.fx
        rays[..., 2] = -v[:, None] / self.fy
        rays.setflags(write=False)
        self._rays = rays
        n, f = cfg.near_plane_m, cfg.far_plane_m
        # OpenGL projection (column-major) with separate horizontal and vertical scales.
        sx = 1.0 / math.tan(math.radians(cfg.hfov_deg) / 2)
        sy = 1.0 / math.tan(math.radians(cfg.vfov_deg) / 2)
        self._projection = [sx, 0.0, 0.0, 0.0, 0.0, sy, 0.0, 0.0,
                            0.0, 0.0, -(f + n) / (f - n), -1.0,
                            0.0, 0.0, -2.0 * f * n / (f - n), 0.0]

    @property
    def image_shape(self) -> tuple[int, int]:
        """(rows, cols)."""
        return (self.config.height_px, self.config.width_px)

    def pixel_rays(self) -> np.ndarray:
        """(h, w, 3) ray directions in the sensor frame, scaled so that x = 1."""
        return self._rays

    def render_depth(self, world: World, T_world_sensor: npt.ArrayLike) -> np.ndarray:
        """Noise-free depth image along the optical axis.

        Parameters
        ----------
        world : sim.world.World
        T_world_sensor : (4, 4) array
            True sensor pose in the simulator's world frame.

        Returns
        -------
        (h, w) float64 array
            Depth in metres; NaN where nothing was hit or outside
            ``[min_depth_m, max_depth_m]``.
        """
        import pybullet as pb

        T = _check_pose(T_world_sensor)
        cfg = self.config
        eye = T[:3, 3]
        view = pb.computeViewMatrix(cameraEyePosition=eye.tolist(),
                                    cameraTargetPosition=(eye + T[:3, 0]).tolist(),
                                    cameraUpVector=T[:3, 2].tolist(),
                                    physicsClientId=world.client)
        _, _, _, zbuf, _ = pb.getCameraImage(
            cfg.width_px, cfg.height_px, viewMatrix=view, projectionMatrix=self._projection,
            renderer=pb.ER_TINY_RENDERER, shadow=0, flags=pb.ER_NO_SEGMENTATION_MASK,
            physicsClientId=world.client)
        z = np.asarray(zbuf, dtype=np.float64).reshape(cfg.height_px, cfg.width_px)
        n, f = cfg.near_plane_m, cfg.far_plane_m
        depth = f * n / (f - (f - n) * z)
        hit = z < 1.0
        valid = hit & (depth >= cfg.min_depth_m) & (depth <= cfg.max_depth_m)
        return np.where(valid, depth, np.nan)

    def points_from_depth(self, depth: npt.ArrayLike) -> np.ndarray:
        """(h, w, 3) sensor-frame points of a depth image (NaN stays NaN)."""
        d = np.asarray(depth, dtype=np.float64)
        if d.shape != self.image_shape:
            raise ConfigError(f"depth: expected shape {self.image_shape}, got {d.shape}")
        return d[..., None] * self._rays

    def apply_noise(self, depth: npt.ArrayLike) -> np.ndarray:
        """Noisy sensor-frame points (h, w, 3) from a noise-free depth image.

        The random draws happen in a fixed order (axial, lateral, edge,
        invalid), each over the full image, so the result depends only on
        the image and the generator state.
        """
        cfg = self.config
        d = np.array(depth, dtype=np.float64)
        if d.shape != self.image_shape:
            raise ConfigError(f"depth: expected shape {self.image_shape}, got {d.shape}")
        valid = np.isfinite(d)
        rng = self.rng
        drop = np.zeros(d.shape, dtype=bool)
        if cfg.edge_dropout:
            assert rng is not None
            edge = _edge_mask(d, cfg.edge_jump_fraction) & valid
            drop |= edge & (rng.random(d.shape) < cfg.edge_dropout_probability)
        if cfg.invalid_pixels:
            assert rng is not None
            drop |= rng.random(d.shape) < cfg.invalid_pixel_probability
        noisy = d.copy()
        if cfg.axial_noise:
            assert rng is not None
            noisy = noisy + rng.standard_normal(d.shape) * noise_sigma_m(np.nan_to_num(d), cfg)
        pts = noisy[..., None] * self._rays
        if cfg.lateral_noise:
            assert rng is not None
            lat = rng.standard_normal((*d.shape, 2)) * (cfg.lateral_k * np.nan_to_num(d))[..., None]
            pts[..., 1:] += lat
        # Noise may push a depth out of the sensor's range.
        out = (noisy < cfg.min_depth_m) | (noisy > cfg.max_depth_m)
        pts[~valid | drop | out] = np.nan
        return pts

    def capture(self, world: World, T_world_sensor: npt.ArrayLike, stamp_ns: int, seq: int = 0,
                T_odom_sensor: npt.ArrayLike | None = None, frame_id: str = "camera"
                ) -> PointCloudFrame:
        """Render one frame and package it as a :class:`PointCloudFrame`.

        Parameters
        ----------
        world : sim.world.World
        T_world_sensor : (4, 4) array
            True pose, used for rendering.
        stamp_ns : int
            Capture time (simulated), integer nanoseconds.
        seq : int
        T_odom_sensor : (4, 4) array, optional
            The state estimate's sensor pose written into the frame (it may
            have drifted); defaults to the true pose.
        frame_id : str

        Returns
        -------
        PointCloudFrame
            ``h * w`` float32 points in row-major pixel order, NaN for invalid
            pixels, ``image_shape = (h, w)``.
        """
        depth = self.render_depth(world, T_world_sensor)
        pts = self.apply_noise(depth) if self.config.noisy else self.points_from_depth(depth)
        pose = _check_pose(T_world_sensor if T_odom_sensor is None else T_odom_sensor)
        return PointCloudFrame(header=Header(seq=seq, stamp_ns=stamp_ns, frame_id=frame_id),
                               points=pts.reshape(-1, 3).astype(np.float32), sensor_pose=pose,
                               image_shape=self.image_shape)


def _check_pose(T: npt.ArrayLike) -> np.ndarray:
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise ConfigError(f"sensor pose: expected a finite (4, 4) matrix, got shape {M.shape}")
    R = M[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ConfigError("sensor pose: rotation block is not orthonormal")
    return M


def _edge_mask(depth: np.ndarray, jump_fraction: float) -> np.ndarray:
    """Pixels with a 4-neighbour whose depth jumps by more than ``jump_fraction * d``
    or is invalid (image borders do not count)."""
    d = depth
    edge = np.zeros(d.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        for a, b in ((d[1:, :], d[:-1, :]), (d[:, 1:], d[:, :-1])):
            thr = jump_fraction * np.fmin(a, b)
            jump = ~(np.abs(a - b) <= thr)  # NaN on either side counts as a jump
            if a.shape[0] != d.shape[0]:
                edge[1:, :] |= jump
                edge[:-1, :] |= jump
            else:
                edge[:, 1:] |= jump
                edge[:, :-1] |= jump
    return edge
