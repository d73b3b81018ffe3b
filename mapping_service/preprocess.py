"""Point-cloud preprocessing before elevation mapping (the paper's "Point Cloud Preprocessing").

Acosta & Posa (2023, Sec. "Point Cloud Preprocessing") remove, before each
elevation-map update,

* a band of points along the near edge of the depth image (Cassie's front
  shell appears there),
* points outside a minimum and maximum depth (0.75-2.0 m in the authors'
  code, ``ANCHOR_FACTS.md``),
* every point inside a box around each foot that "extends up and back from
  the front of each foot" (the authors' box runs from (-0.7, -0.075, -0.4) to
  (0.25, 0.075, 0.5) m in a toe-aligned frame), which masks the legs,

and their code runs a 2 cm voxel filter. This module also drops NaN (invalid
pixels) and non-finite points.

Everything is a handful of whole-array torch operations (no Python loop per
point), on the device the caller picks, so the same code serves the CPU and
CUDA map. The pieces (:func:`depth_band_mask`, :func:`in_foot_boxes`) are
public so that :class:`mapping_service.elevation.ElevationMap` can run the
exact foot-box test only on the points whose grid cell touches a box.

Frames
------
Points are in the sensor frame of :class:`foothold_api.messages.PointCloudFrame`
(x forward along the optical axis, y left, z up), so the *depth* of a point
is its x coordinate. Foot poses are ``T_odom_foot`` with the origin at the
sole's contact midpoint and x toward the toe; the toe-aligned frame of the
box is the foot frame moved ``toe_offset_m`` forward along its x axis (half
of Cassie's 0.174 m toe-heel distance, ``ANCHOR_FACTS.md``).

Examples
--------
>>> import numpy as np
>>> from foothold_api.messages import Header, PointCloudFrame
>>> pts = np.array([[1.0, 0.0, -0.5], [0.5, 0.0, -0.5], [np.nan, 0.0, 0.0]], np.float32)
>>> frame = PointCloudFrame(Header(), pts, np.eye(4))
>>> cloud = preprocess(frame, None, PreprocessConfig(near_band_angle_rad=1.5))
>>> cloud.points.tolist()  # the 0.5 m point is nearer than min_depth_m, NaN is dropped
[[1.0, 0.0, -0.5]]
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from foothold_api.config import check_positive, check_range
from foothold_api.errors import ConfigError, FootholdsError
from foothold_api.messages import PointCloudFrame, RobotState

__all__ = [
    "PreprocessConfig",
    "PreprocessError",
    "CroppedCloud",
    "points_tensor",
    "depth_band_mask",
    "foot_box_transforms",
    "foot_box_corners_odom",
    "in_foot_boxes",
    "crop_mask",
    "voxel_downsample",
    "preprocess",
]

log = logging.getLogger(__name__)

#: Authors' foot box corners in the toe-aligned frame, metres (ANCHOR_FACTS.md).
AUTHORS_FOOT_BOX_MIN_M = (-0.7, -0.075, -0.4)
AUTHORS_FOOT_BOX_MAX_M = (0.25, 0.075, 0.5)
#: Half of Cassie's toe-to-heel contact distance (0.174 m, ANCHOR_FACTS.md).
CASSIE_TOE_OFFSET_M = 0.087


class PreprocessError(FootholdsError, ValueError):
    """Preprocessing was called with malformed input (shape, dtype, pose)."""


@dataclass(frozen=True)
class PreprocessConfig:
    """Settings of the point-cloud crop.

    Attributes
    ----------
    min_depth_m, max_depth_m : float
        Kept depth range along the optical axis (sensor x), metres; the
        authors used 0.75-2.0 m (``ANCHOR_FACTS.md``).
    near_edge : {"bottom", "top"}
        Which image edge is nearest the robot. "bottom" for a camera that
        looks forward and down, as on Cassie.
    near_band_fraction : float
        Fraction of the image rows removed along the near edge when the frame
        keeps its image shape. The paper gives no number; 5 % of the rows.
    near_band_angle_rad : float
        Used when the frame has no image shape: points whose ray points more
        than this angle away from the optical axis toward the near edge
        (below the axis for "bottom", in the sensor's x-z plane) are removed.
        0.455 rad is a RealSense D435's vertical half field of view (29 deg)
        less 5 % of its 58 deg field.
    foot_box_min_m, foot_box_max_m : (3,) tuples
        Corners of the box removed around each foot, in the toe-aligned frame
        (authors' values, ``ANCHOR_FACTS.md``).
    toe_offset_m : float
        Distance from the foot frame origin (contact midpoint) forward to the
        toe, metres (half of Cassie's 0.174 m toe-heel distance).
    crop_feet : bool
        Whether to remove the foot boxes (needs a ``RobotState``).
    voxel_size_m : float or None
        Edge of the voxel filter in the sensor frame, or None for no filter.
        The authors used 0.02 m to thin the cloud for their GPU pipeline. It
        is off by default here: the map's per-cell information fusion is
        cheaper than the voxel pass itself, and a voxel centroid carries the
        weight of the points it replaces (see :func:`voxel_downsample`), so
        the fused result changes little either way.
    """

    min_depth_m: float = 0.75
    max_depth_m: float = 2.0
    near_edge: Literal["bottom", "top"] = "bottom"
    near_band_fraction: float = 0.05
    near_band_angle_rad: float = 0.455
    foot_box_min_m: tuple[float, float, float] = AUTHORS_FOOT_BOX_MIN_M
    foot_box_max_m: tuple[float, float, float] = AUTHORS_FOOT_BOX_MAX_M
    toe_offset_m: float = CASSIE_TOE_OFFSET_M
    crop_feet: bool = True
    voxel_size_m: float | None = None

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_range(o, "min_depth_m", self.min_depth_m, 0.0, 1e3)
        check_positive(o, "max_depth_m", self.max_depth_m)
        if self.max_depth_m <= self.min_depth_m:
            raise ConfigError(f"{o}: max_depth_m ({self.max_depth_m}) must exceed min_depth_m "
                              f"({self.min_depth_m})")
        if self.near_edge not in ("bottom", "top"):
            raise ConfigError(f"{o}.near_edge: {self.near_edge!r} is not one of ['bottom', 'top']")
        check_range(o, "near_band_fraction", self.near_band_fraction, 0.0, 1.0)
        check_range(o, "near_band_angle_rad", self.near_band_angle_rad, 0.0, math.pi / 2)
        for name in ("foot_box_min_m", "foot_box_max_m"):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(float(x)) for x in v):
                raise ConfigError(f"{o}.{name}: expected 3 finite numbers, got {v!r}")
            object.__setattr__(self, name, tuple(float(x) for x in v))
        if any(lo >= hi for lo, hi in zip(self.foot_box_min_m, self.foot_box_max_m, strict=True)):
            raise ConfigError(f"{o}: foot_box_min_m must be below foot_box_max_m on every axis")
        check_range(o, "toe_offset_m", self.toe_offset_m, -1.0, 1.0)
        if not isinstance(self.crop_feet, bool):
            raise ConfigError(f"{o}.crop_feet: expected a bool, got {self.crop_feet!r}")
        if self.voxel_size_m is not None:
            check_positive(o, "voxel_size_m", self.voxel_size_m)


@dataclass(frozen=True)
class CroppedCloud:
    """Points that survived the crop, on the caller's device.

    Attributes
    ----------
    points : (M, 3) torch.Tensor
        Sensor-frame points, metres (voxel centroids when the voxel filter
        ran).
    weights : (M,) torch.Tensor
        How many raw points each row stands for (1 without the voxel filter).
    """

    points: torch.Tensor
    weights: torch.Tensor


def points_tensor(points: np.ndarray, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """The (N, 3) points as a tensor on ``device``, without a copy on the CPU when possible.

    Messages store read-only arrays; torch warns that it cannot protect them
    from writes. The tensor is only ever read, so that one warning is
    silenced here.
    """
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise PreprocessError(f"points: expected shape (N, 3), got {arr.shape}")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        t = torch.from_numpy(arr)
    return t.to(device=device, dtype=dtype)


def depth_band_mask(
    points: torch.Tensor, image_shape: tuple[int, int] | None, cfg: PreprocessConfig,
    depth: torch.Tensor | None = None, *, out: torch.Tensor | None = None,
    scratch: torch.Tensor | None = None,
) -> torch.Tensor:
    """Points inside the depth range and outside the near band, ``(N,)`` bool.

    A NaN depth fails the depth test. The band is cut in image rows when
    ``image_shape`` is given (points are row-major pixels), else by angle
    in the sensor's x-z plane. ``depth`` may pass ``points[:, 0]`` as a
    contiguous copy the caller already holds; ``out`` and ``scratch`` are
    optional ``(N,)`` buffers for the result and an intermediate (a caller
    that runs every frame reuses them instead of allocating), both bool or
    both floating. With floating buffers the result is 1.0 (kept) / 0.0:
    on the CPU a comparison that writes floats is about four times cheaper
    than one that writes bools.
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise PreprocessError(f"points: expected shape (N, 3), got {tuple(points.shape)}")
    n = points.shape[0]
    if depth is None:
        depth = points[:, 0]
    if out is not None and out.is_floating_point():
        if scratch is None or not scratch.is_floating_point():
            raise PreprocessError("depth_band_mask: a floating out needs a floating scratch")
        keep = torch.ge(depth, cfg.min_depth_m, out=out)
        keep *= torch.le(depth, cfg.max_depth_m, out=scratch)
    else:
        keep = torch.ge(depth, cfg.min_depth_m, out=out) if out is not None \
            else depth >= cfg.min_depth_m
        keep &= torch.le(depth, cfg.max_depth_m, out=scratch) if scratch is not None \
            else depth <= cfg.max_depth_m
    if image_shape is not None:
        rows, cols = image_shape
        if rows * cols != n:
            raise PreprocessError(f"image_shape {image_shape} does not match {n} points")
        n_band = int(math.ceil(cfg.near_band_fraction * rows - 1e-9))
        if n_band > 0:
            if cfg.near_edge == "bottom":
                keep[(rows - n_band) * cols:] = False
            else:
                keep[: n_band * cols] = False
    elif cfg.near_band_angle_rad < math.pi / 2:
        # Inside the band: tan(angle toward the near edge) > tan(limit), i.e.
        # s z > tan(limit) x with s = -1 for the bottom edge (rays below the axis have z < 0).
        s = -1.0 if cfg.near_edge == "bottom" else 1.0
        lim = depth * math.tan(cfg.near_band_angle_rad)
        inside = points[:, 2] * s <= lim
        if keep.is_floating_point():
            keep *= inside
        else:
            keep &= inside
    return keep


def foot_box_transforms(
    sensor_pose: np.ndarray, robot_state: RobotState, cfg: PreprocessConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Affine maps from sensor-frame points to scaled box coordinates of both feet.

    Returns
    -------
    matrix : (6, 3) float64 array
    offset : (6,) float64 array
        Rows 3k..3k+2 belong to foot k (left, right); a point ``p`` is inside
        box k when ``|matrix[3k:3k+3] @ p + offset[3k:3k+3]| <= 1`` on all three
        rows.
    """
    lo = np.asarray(cfg.foot_box_min_m)
    hi = np.asarray(cfg.foot_box_max_m)
    mid = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    mats, offs = [], []
    for side in ("left", "right"):
        t_odom_toe = robot_state.foot_pose(side).copy()
        t_odom_toe[:3, 3] += t_odom_toe[:3, 0] * cfg.toe_offset_m
        t_toe_sensor = np.linalg.solve(t_odom_toe, sensor_pose)
        mats.append(t_toe_sensor[:3, :3] / half[:, None])
        offs.append((t_toe_sensor[:3, 3] - mid) / half)
    return np.concatenate(mats), np.concatenate(offs)


def foot_box_corners_odom(robot_state: RobotState, cfg: PreprocessConfig) -> np.ndarray:
    """The 8 corners of each foot box in odom, ``(2, 8, 3)`` (left, right)."""
    lo = np.asarray(cfg.foot_box_min_m)
    hi = np.asarray(cfg.foot_box_max_m)
    sel = np.array([[(i >> k) & 1 for k in range(3)] for i in range(8)], dtype=bool)
    local = np.where(sel, hi, lo)  # (8, 3)
    out = []
    for side in ("left", "right"):
        pose = robot_state.foot_pose(side)
        rot = pose[:3, :3]
        toe = pose[:3, 3] + rot[:, 0] * cfg.toe_offset_m
        out.append(local @ rot.T + toe)
    return np.stack(out)


def in_foot_boxes(points: torch.Tensor, matrix: np.ndarray, offset: np.ndarray) -> torch.Tensor:
    """Which points lie inside any foot box (boundary included), ``(N,)`` bool.

    ``matrix`` and ``offset`` come from :func:`foot_box_transforms`. NaN
    points are not inside.
    """
    m = torch.as_tensor(matrix.T, dtype=points.dtype, device=points.device)
    o = torch.as_tensor(offset, dtype=points.dtype, device=points.device)
    u = torch.mm(points, m)
    u += o
    u.abs_()
    inside = u.view(-1, u.shape[1] // 3, 3).amax(dim=2) <= 1.0
    return inside.any(dim=1)


def crop_mask(
    points: torch.Tensor,
    sensor_pose: np.ndarray,
    robot_state: RobotState | None,
    image_shape: tuple[int, int] | None,
    cfg: PreprocessConfig,
) -> torch.Tensor:
    """Which points survive the crop, ``(N,)`` bool.

    Parameters
    ----------
    points : (N, 3) torch.Tensor
        Sensor-frame points (NaN allowed).
    sensor_pose : (4, 4) array
        ``T_odom_sensor``.
    robot_state : RobotState or None
        Foot poses; None (or ``cfg.crop_feet`` False) skips the foot boxes.
    image_shape : (rows, cols) or None
        Row-major image layout of ``points``; None crops the band by angle.
    cfg : PreprocessConfig

    Returns
    -------
    (N,) bool tensor
        True for finite points inside the depth range, outside the near band
        and outside every foot box.
    """
    keep = depth_band_mask(points, image_shape, cfg)
    keep &= torch.isfinite(points).all(dim=1)
    if robot_state is not None and cfg.crop_feet and points.shape[0] > 0:
        fm, fo = foot_box_transforms(sensor_pose, robot_state, cfg)
        keep &= ~in_foot_boxes(points, fm, fo)
    return keep


def voxel_downsample(
    points: torch.Tensor, weights: torch.Tensor, voxel_size_m: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Replace the points of each voxel by their weighted centroid.

    Parameters
    ----------
    points : (M, 3) tensor
        Finite points, metres.
    weights : (M,) tensor
        Point weights (counts).
    voxel_size_m : float
        Voxel edge; voxels are aligned with the frame of ``points``.

    Returns
    -------
    centroids : (K, 3) tensor
        One row per occupied voxel, ordered by voxel key (deterministic).
    counts : (K,) tensor
        Summed weight of each voxel. Fusing a centroid with weight ``n``
        equals fusing its ``n`` points when they share one map cell and one
        noise variance, because the information form adds ``n / r``.
    """
    if points.shape[0] == 0:
        return points, weights
    key3 = torch.floor(points / voxel_size_m).to(torch.int64)
    key3 -= key3.amin(dim=0)
    span = key3.amax(dim=0) + 1
    if float(span[0]) * float(span[1]) * float(span[2]) >= 2.0**62:
        raise PreprocessError("voxel_downsample: cloud too large for the voxel key")
    key = (key3[:, 0] * span[1] + key3[:, 1]) * span[2] + key3[:, 2]
    _, inverse = torch.unique(key, sorted=True, return_inverse=True)
    k = int(inverse.max()) + 1
    counts = torch.zeros(k, dtype=weights.dtype, device=points.device)
    counts.index_add_(0, inverse, weights)
    sums = torch.zeros((k, 3), dtype=points.dtype, device=points.device)
    sums.index_add_(0, inverse, points * weights[:, None])
    return sums / counts[:, None], counts


def preprocess(
    frame: PointCloudFrame,
    robot_state: RobotState | None,
    cfg: PreprocessConfig | None = None,
    *,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> CroppedCloud:
    """Crop one frame (near band, depth, foot boxes, non-finite) and optionally voxel-filter it.

    Parameters
    ----------
    frame : PointCloudFrame
        Points in the sensor frame; ``image_shape`` selects the row crop.
    robot_state : RobotState or None
        Foot poses for the foot boxes; None skips them.
    cfg : PreprocessConfig, optional
    device, dtype
        Where to compute and return the result.

    Returns
    -------
    CroppedCloud
        Surviving sensor-frame points (in input order without the voxel
        filter) and their weights.
    """
    if not isinstance(frame, PointCloudFrame):
        raise PreprocessError(f"frame: expected PointCloudFrame, got {type(frame).__name__}")
    if robot_state is not None and not isinstance(robot_state, RobotState):
        raise PreprocessError(f"robot_state: expected RobotState, got {type(robot_state).__name__}")
    cfg = cfg if cfg is not None else PreprocessConfig()
    dev = torch.device(device)
    pts = points_tensor(frame.points, dev, dtype)
    keep = crop_mask(pts, frame.sensor_pose, robot_state, frame.image_shape, cfg)
    kept = pts[keep]
    w = torch.ones(kept.shape[0], dtype=dtype, device=dev)
    if cfg.voxel_size_m is not None:
        kept, w = voxel_downsample(kept, w, cfg.voxel_size_m)
    log.debug("preprocess: %d of %d points kept", kept.shape[0], pts.shape[0])
    return CroppedCloud(points=kept, weights=w)
