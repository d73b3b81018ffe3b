"""Robot-centric Kalman-filter elevation grid in torch, one code path for CPU and CUDA.

The map is the grid of Miki et al. (2022, elevation_mapping_cupy) that the
paper builds on (Acosta & Posa 2023, Sec. "GPU Based Elevation Mapping"):
every cell holds a height estimate and its variance, updated from depth
points by a scalar Kalman filter, with variance growth over time, an outlier
gate, recentring on the robot and visibility clearing. The same torch code
runs on ``device="cpu"`` and ``device="cuda"``; nothing loops over points in
Python.

Grid and cell-centre convention
-------------------------------
The grid has ``n x n`` cells of side ``resolution_m``. Array axis 0 is odom
x (increasing), axis 1 is odom y (increasing). Cell ``(i, j)`` covers
``[x0 + i res, x0 + (i + 1) res) x [y0 + j res, y0 + (j + 1) res)`` and its
centre is ``(x0 + (i + 0.5) res, y0 + (j + 0.5) res)``, where
``(x0, y0) = origin_xy_m`` is the odom position of the grid's lower corner.
``origin_xy_m`` is always a whole multiple of ``resolution_m``: the grid
moves by whole cells (recentring), so a cell's boundaries never move and
recentring is an exact re-indexing of the stored layers.

Layers
------
Addressed by :class:`Layer` (never by index): ``height`` (m, odom),
``variance`` (m^2), ``valid``, ``last_update_time`` (s) and ``point_count``
(points fused since the cell was last (re)initialised).

Fusion: batch information form per frame, gated against the prior
-----------------------------------------------------------------
Each point ``i`` is a measurement ``z_i`` of its cell's height with variance
``r_i`` from :class:`mapping_service.noise_model.StructuredLightNoise`
(depth-dependent, ANYbotics' structured-light model with RealSense D435
coefficients). For a cell with prior ``(h, P)``:

1. **Gate** every point against the prior with the Mahalanobis distance on
   the standard deviation of the innovation,
   ``|z_i - h| <= g sqrt(P + r_i)``, ``g = 2.5`` (ANYbotics'
   elevation_mapping; elevation_mapping_cupy compares with the variance
   instead, a known defect).
2. **Fuse** the accepted points in information form, all at once:
   ``P+ = 1 / (1/P + sum w_i)``, ``h+ = h + P+ sum w_i (z_i - h)`` with
   ``w_i = 1 / r_i``.
3. **Seed** an empty cell once it has received ``seed_min_points`` points
   (counted over frames while it is empty; the points of the frames before
   are discarded), and **re-seed** a valid cell whose rejected points have
   outnumbered its accepted ones in ``reseed_frames`` consecutive frames and
   add up to ``reseed_min_points`` (the map persistently disagrees with the
   sensor: the surface changed). Either is built from this frame alone: the
   reference is the per-cell median of the frame's heights, and the points
   within ``g sqrt(2 r_i)`` of it are fused in information form from no
   prior (``P = 1 / sum w``). A valid cell **adopts** the re-seed only when
   those points are at least ``reseed_min_agreement`` of the frame's points
   in the cell, i.e. when one surface explains the frame; otherwise it keeps
   its estimate, fuses its accepted points as usual and stays a candidate
   (its disagreement count is kept, so a later frame that agrees re-seeds
   it). Otherwise rejected points are discarded.

   Why: the persistence alone was not enough beside vertical faces. Points
   of a riser, seen steeply from close by, land in the tread cell below it
   by the sensor's noise along the ray and outnumber the tread's own points
   frame after frame; the old rule then replaced a cell held by hundreds of
   points by the median of a handful of riser points (11 cm off, on
   ``builtin:stairs``). Those points spread over the riser's height, so they
   fail the agreement test, while a real change (an object put down: all its
   points within the noise of one height) passes it after ``reseed_frames``
   frames. An obstacle that is taken away is forgotten by visibility clearing
   and variance growth, as before. ``seed_min_points`` covers the other
   mechanism: the edge of a landing spills a few points (noise along a
   grazing ray) into the cell beyond it, which the landing hides, so nothing
   corrects the 15 cm error later; a cell is created only from the evidence
   of several points (on the stairs it was 1-7 points in all, over many
   frames, for such cells).

Why the batch form and not sequential per-point updates (ANYbotics): without
the gate the two are the same estimator (both give ``P = 1 / (1/P0 + sum
w)``), but with a gate the sequential result depends on the order of the
points, which for a depth image is an accident of the pixel layout, and its
chain of dependent updates cannot run in parallel. The batch form gates
every point against the same prior, so it is order-free, deterministic and
maps onto three ``bincount`` passes over all points at once. The
price is that the points of one frame cannot refine each other's gate; the
median re-seed covers the case where that matters (empty or changed cells).
Unlike elevation_mapping_cupy, points are not averaged per cell before the
update, so the variance is the one the model predicts for independent
points (the flat-plane test checks it within 10 %); ``min_variance_m2``
floors it (ANYbotics clamps at 0.003^2 m^2).

Other steps of one :meth:`ElevationMap.update`, in order: variance growth
``P += q dt`` (process noise), recentring on the robot base by whole cells,
the crop of :mod:`mapping_service.preprocess`, a maximum height above the
sensor, visibility clearing (below), dropping the cells whose variance
exceeds ``max_variance_m2``, then the fusion.

Visibility clearing: up to ``visibility_rays`` rays per frame (a fixed
stride over the pixels, offset by the update count, so successive frames
cover all pixels) are marched through the grid toward their end point at
steps of at most one cell, from where the ray drops below the highest
stored surface (above it nothing can conflict). A cell whose stored surface
lies more than ``visibility_margin_m`` above the ray everywhere in the cell
(the ray's highest point in the cell is bounded using the ray's slope) has
been seen through: it loses confidence (``P += visibility_variance_m2``),
and once ``P > max_variance_m2`` it is dropped. Cells within one cell of the
end point are not tested, and a ray whose end point lies far below the
surface stored in its own cell is not used (an outlier more likely than a
view through the map). So an obstacle that is taken away leaves no ghost:
rays to the floor or wall behind it pass through its old volume.

Determinism: on the CPU the result is a deterministic function of the
inputs and the sequence of calls (bincount and index_add_ add in point
order; sorts are stable), whatever the number of torch threads. On CUDA
they use atomics, so sums may differ in the last bits between runs.

Examples
--------
>>> import numpy as np
>>> from foothold_api.messages import Header, PointCloudFrame, RobotState
>>> from mapping_service.preprocess import PreprocessConfig
>>> cfg = ElevationMapConfig(length_m=1.0, resolution_m=0.1,
...                          preprocess=PreprocessConfig(near_band_angle_rad=1.5))
>>> m = ElevationMap(cfg)
>>> sensor = np.eye(4); sensor[:3, 3] = (-1.5, 0.0, 1.0)  # 1 m above the floor, looking +x
>>> g = np.linspace(-0.45, 0.45, 40)
>>> xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
>>> pts = np.column_stack([xy[:, 0] + 1.5, xy[:, 1], np.full(len(xy), -1.0)])  # floor z = 0
>>> far = np.eye(4); far[0, 3] = -5.0  # feet far behind the view
>>> state = RobotState(Header(), np.eye(4), np.zeros(6), far, far)
>>> stats = m.update(PointCloudFrame(Header(), pts.astype(np.float32), sensor), state, t_s=0.0)
>>> snap = m.snapshot()
>>> snap.height_m.shape, bool(snap.valid.all()), float(np.abs(snap.height_m).max()) < 1e-6
((10, 10), True, True)
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt
import torch

from foothold_api.config import check_choice, check_nonnegative, check_positive, check_range
from foothold_api.errors import ConfigError, FootholdsError
from foothold_api.messages import PointCloudFrame, RobotState
from mapping_service.noise_model import StructuredLightNoise
from mapping_service.preprocess import (
    PreprocessConfig,
    depth_band_mask,
    foot_box_corners_odom,
    foot_box_transforms,
    in_foot_boxes,
    points_tensor,
    preprocess,
)

__all__ = [
    "Layer",
    "ElevationMapConfig",
    "ElevationMap",
    "ElevationSnapshot",
    "PatchSample",
    "UpdateStats",
    "MapInputError",
]

log = logging.getLogger(__name__)

_SQRT2 = math.sqrt(2.0)
#: Stands in for -inf as the surface of an invalid cell in visibility clearing (metres).
_FAR = 1e30
#: Interleaved accumulators per cell in the per-cell sums (see ElevationMap._fuse).
_LANES = 4


class MapInputError(FootholdsError, ValueError):
    """The elevation map was called with malformed input (types, NaN, time going backwards)."""


class Layer(enum.StrEnum):
    """Names of the map layers (see :meth:`ElevationMap.layer`)."""

    HEIGHT = "height"
    VARIANCE = "variance"
    VALID = "valid"
    LAST_UPDATE_TIME = "last_update_time"
    POINT_COUNT = "point_count"


@dataclass(frozen=True)
class ElevationMapConfig:
    """Settings of :class:`ElevationMap`.

    Attributes
    ----------
    length_m : float
        Side of the square grid, metres; the paper's map is 4 m.
    resolution_m : float
        Cell side, metres (``length_m / resolution_m`` must be a whole number).
    dtype : {"float32", "float64"}
        Float type of heights, variances and the point arithmetic.
    mahalanobis_gate : float
        ``g``: points with ``|z - h| > g sqrt(P + r)`` are rejected (2.5,
        ANYbotics elevation_mapping, on the standard deviation).
    min_variance_m2 : float
        Floor of a cell's variance (ANYbotics: 0.003^2 m^2).
    max_variance_m2 : float
        Cells whose variance grows above this are dropped (invalid). With
        the default process noise a cell survives about 20 s unobserved.
    process_noise_m2_per_s : float
        Variance growth per second of every valid cell; elevation_mapping_cupy
        adds 1e-4 m^2 at 5 Hz, i.e. 5e-4 m^2/s.
    max_height_above_sensor_m : float
        Points higher than the sensor by more than this are ignored
        (overhangs, ceilings); our choice.
    visibility_clearing : bool
        Whether rays clear cells they pass below the surface of.
    visibility_rays : int
        Rays marched per frame (the cost is rays x cells per ray).
    visibility_margin_m : float
        A ray must pass at least this far below a cell's surface to count
        against it (5 cm: several sigma of the sensor noise within 2 m).
    visibility_variance_m2 : float
        Variance added to a cell that a ray passed below in this frame.
    reseed_frames, reseed_min_points : int
        A valid cell is re-seeded from the current frame once its rejected
        points have outnumbered its accepted ones in ``reseed_frames``
        consecutive frames and add up to ``reseed_min_points`` (our choice, 3
        and 5: with 5 % outliers a cell seeing one point per frame is
        replaced by an outlier with probability 3e-7, and a real change shows
        within 0.1-0.17 s at 30 Hz).
    reseed_min_agreement : float
        Share of a valid cell's points in the re-seeding frame that must lie
        within the re-seed gate of their median for the re-seed to be
        adopted (our choice, 0.75: a surface seen with 5 % outliers passes,
        the points of a vertical face spread over its height do not).
    seed_min_points : int
        Points an empty cell must have received (over any frames while empty)
        before it is created (our choice, 3: ``builtin:stairs`` strict height
        RMSE 1.70 -> 1.45 cm, coverage 0.835 -> 0.827; 5 gives 1.28 cm and 6
        1.21 cm, but sparse far cells are created later).
    noise : StructuredLightNoise
        Sensor noise model.
    preprocess : PreprocessConfig
        Crop applied to every frame.
    cpu_parallel_min_points : int
        On the CPU, a frame with fewer points than this is fused on one torch
        intra-op thread (``torch.set_num_threads(1)`` for the call, the
        caller's count restored after; 0: always the caller's count). Our
        choice, 250,000: below it one pass over the points takes tens of
        microseconds, about what handing half of it to a second thread costs,
        and on cores shared with other processes every parallel op waits for
        the second thread to be scheduled (100 k points, 2 threads: wall time
        1.5-2x the CPU time under load; one thread also spends less CPU time).
    """

    length_m: float = 4.0
    resolution_m: float = 0.025
    dtype: Literal["float32", "float64"] = "float32"
    mahalanobis_gate: float = 2.5
    min_variance_m2: float = 0.003**2
    max_variance_m2: float = 0.01
    process_noise_m2_per_s: float = 5e-4
    max_height_above_sensor_m: float = 0.3
    visibility_clearing: bool = True
    visibility_rays: int = 1024
    visibility_margin_m: float = 0.05
    visibility_variance_m2: float = 0.0025
    reseed_frames: int = 3
    reseed_min_points: int = 5
    reseed_min_agreement: float = 0.75
    seed_min_points: int = 3
    noise: StructuredLightNoise = field(default_factory=StructuredLightNoise)
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    cpu_parallel_min_points: int = 250_000

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_positive(o, "length_m", self.length_m)
        check_positive(o, "resolution_m", self.resolution_m)
        n = self.length_m / self.resolution_m
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise ConfigError(f"{o}: length_m / resolution_m must be a whole number, got {n}")
        if round(n) > 8192:
            raise ConfigError(f"{o}: at most 8192 cells per side, got {round(n)}")
        check_choice(o, "dtype", self.dtype, ("float32", "float64"))
        check_positive(o, "mahalanobis_gate", self.mahalanobis_gate)
        check_nonnegative(o, "min_variance_m2", self.min_variance_m2)
        check_positive(o, "max_variance_m2", self.max_variance_m2)
        if self.max_variance_m2 <= self.min_variance_m2:
            raise ConfigError(f"{o}: max_variance_m2 must exceed min_variance_m2")
        check_nonnegative(o, "process_noise_m2_per_s", self.process_noise_m2_per_s)
        check_range(o, "max_height_above_sensor_m", self.max_height_above_sensor_m, -1e3, 1e3)
        if not isinstance(self.visibility_clearing, bool):
            raise ConfigError(f"{o}.visibility_clearing: expected a bool")
        if isinstance(self.visibility_rays, bool) or not isinstance(self.visibility_rays, int) \
                or not 1 <= self.visibility_rays <= 1_000_000:
            raise ConfigError(f"{o}.visibility_rays must be an int in [1, 1000000]")
        check_nonnegative(o, "visibility_margin_m", self.visibility_margin_m)
        check_nonnegative(o, "visibility_variance_m2", self.visibility_variance_m2)
        for name in ("reseed_frames", "reseed_min_points", "seed_min_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"{o}.{name} must be an int >= 1, got {v!r}")
        check_range(o, "reseed_min_agreement", self.reseed_min_agreement, 0.0, 1.0)
        if not isinstance(self.noise, StructuredLightNoise):
            raise ConfigError(f"{o}.noise: expected StructuredLightNoise")
        if not isinstance(self.preprocess, PreprocessConfig):
            raise ConfigError(f"{o}.preprocess: expected PreprocessConfig")
        v = self.cpu_parallel_min_points
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ConfigError(f"{o}.cpu_parallel_min_points must be an int >= 0, got {v!r}")

    @property
    def cells_per_side(self) -> int:
        """Number of cells along each axis."""
        return int(round(self.length_m / self.resolution_m))


@dataclass(frozen=True)
class UpdateStats:
    """What one :meth:`ElevationMap.update` did (counts)."""

    n_input: int
    n_kept: int
    n_accepted: int
    n_rejected: int
    n_fused_cells: int
    n_reseeded_cells: int
    n_visibility_cells: int
    n_dropped_cells: int


@dataclass(frozen=True, eq=False)
class ElevationSnapshot:
    """A copy of the map for publication (read-only NumPy arrays).

    Attributes
    ----------
    height_m : (n, n) float array
        Cell heights in odom, NaN where invalid. Axis 0 is x, axis 1 is y.
    variance_m2 : (n, n) float array
        Height variances, NaN where invalid.
    valid : (n, n) bool array
    point_count : (n, n) int32 array
        Points fused since the cell was last (re)initialised.
    last_update_s : (n, n) float64 array
        Time of the cell's last measurement, NaN if none since it was reset.
    resolution_m : float
    origin_xy_m : (float, float)
        Odom xy of the lower corner of cell (0, 0) (a multiple of the
        resolution).
    stamp_s : float
        Time of the newest update (NaN before the first).
    """

    height_m: np.ndarray
    variance_m2: np.ndarray
    valid: np.ndarray
    point_count: np.ndarray
    last_update_s: np.ndarray
    resolution_m: float
    origin_xy_m: tuple[float, float]
    stamp_s: float

    @property
    def shape(self) -> tuple[int, int]:
        """(n_x, n_y)."""
        return (int(self.height_m.shape[0]), int(self.height_m.shape[1]))

    @property
    def cell00_center_xy_m(self) -> tuple[float, float]:
        """Odom xy of the centre of cell (0, 0); indices grow along +x (axis 0) and +y."""
        return (self.origin_xy_m[0] + 0.5 * self.resolution_m,
                self.origin_xy_m[1] + 0.5 * self.resolution_m)

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Odom x of each row and y of each column of cell centres, ``(n_x,)`` and ``(n_y,)``."""
        nx, ny = self.shape
        cx, cy = self.cell00_center_xy_m
        return (cx + self.resolution_m * np.arange(nx), cy + self.resolution_m * np.arange(ny))


@dataclass(frozen=True, eq=False)
class PatchSample:
    """Cells whose centres lie in an axis-aligned square (see :meth:`ElevationMap.sample_patch`).

    Attributes
    ----------
    heights_m, variances_m2 : (a, b) float64 arrays
        NaN where invalid; empty when the square misses the grid.
    valid : (a, b) bool array
    n_cells, n_valid : int
    median_height_m : float
        Median of the valid heights (NaN when none).
    median_variance_m2 : float
        Median of the valid variances (NaN when none).
    """

    heights_m: np.ndarray
    variances_m2: np.ndarray
    valid: np.ndarray
    n_cells: int
    n_valid: int
    median_height_m: float
    median_variance_m2: float


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


class ElevationMap:
    """A robot-centric height grid fused from depth frames (see the module docstring).

    Parameters
    ----------
    config : ElevationMapConfig, optional
    device : str or torch.device
        ``"cpu"`` or ``"cuda"`` (or ``"cuda:1"``...). The code path is the same.

    Examples
    --------
    >>> m = ElevationMap(ElevationMapConfig(length_m=2.0, resolution_m=0.5))
    >>> m.shape, m.origin_xy_m
    ((4, 4), (-1.0, -1.0))
    >>> bool(m.layer(Layer.VALID).any())
    False
    """

    def __init__(self, config: ElevationMapConfig | None = None, *,
                 device: str | torch.device = "cpu") -> None:
        self._cfg = config if config is not None else ElevationMapConfig()
        if not isinstance(self._cfg, ElevationMapConfig):
            raise ConfigError(f"config: expected ElevationMapConfig, got {type(config).__name__}")
        self._device = torch.device(device)
        self._dtype = torch.float32 if self._cfg.dtype == "float32" else torch.float64
        self._n = self._cfg.cells_per_side
        # Layers are stored on a grid padded by one cell on every side: a point or ray
        # sample outside the grid lands, by clamping its indices, in the ring of border
        # cells, which is never valid (cheaper than testing the bounds of every point).
        self._side = self._n + 2
        self._c1 = self._side * self._side
        inner = torch.zeros((self._side, self._side), dtype=torch.bool, device=self._device)
        inner[1:-1, 1:-1] = True
        self._inner = inner.reshape(-1)
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Forget every measurement; the grid returns to being centred on odom (0, 0)."""
        c1 = self._c1
        dev = self._device
        self._h = torch.zeros(c1, dtype=self._dtype, device=dev)
        self._p = torch.full((c1,), math.inf, dtype=self._dtype, device=dev)  # inf: invalid
        self._count = torch.zeros(c1, dtype=torch.int32, device=dev)
        self._t_cell = torch.full((c1,), math.nan, dtype=torch.float64, device=dev)
        # Rejected points over consecutive disagreeing frames (see reseed_min_points).
        self._rej = torch.zeros(c1, dtype=self._dtype, device=dev)
        self._rej_frames = torch.zeros(c1, dtype=torch.int32, device=dev)
        half = self._n // 2
        self._origin_idx = (-half, -half)
        self._t_last: float | None = None
        self._n_updates = 0
        self._lane_cache = torch.zeros(0, dtype=torch.int32, device=self._device)
        self._side_t = torch.tensor(self._side, dtype=torch.int32, device=self._device)
        self._ws: dict[str, torch.Tensor] = {}
        self._eight = torch.arange(8, device=self._device)
        self._steps: dict[int, torch.Tensor] = {}

    @property
    def config(self) -> ElevationMapConfig:
        """The map's configuration."""
        return self._cfg

    @property
    def device(self) -> torch.device:
        """Device holding the layers."""
        return self._device

    @property
    def shape(self) -> tuple[int, int]:
        """(n_x, n_y) cells."""
        return (self._n, self._n)

    @property
    def resolution_m(self) -> float:
        """Cell side, metres."""
        return self._cfg.resolution_m

    @property
    def origin_index(self) -> tuple[int, int]:
        """Global index of cell (0, 0): its lower corner is ``origin_index * resolution_m``."""
        return self._origin_idx

    @property
    def origin_xy_m(self) -> tuple[float, float]:
        """Odom xy of the lower corner of cell (0, 0)."""
        r = self._cfg.resolution_m
        return (self._origin_idx[0] * r, self._origin_idx[1] * r)

    @property
    def stamp_s(self) -> float | None:
        """Time of the newest update, or None before the first."""
        return self._t_last

    def _lanes(self, n: int) -> torch.Tensor:
        """``2 c1 (arange(n) % _LANES)`` (int32), cached (grows to the largest frame only)."""
        if self._lane_cache.shape[0] < n:
            self._lane_cache = (torch.arange(n, dtype=torch.int32, device=self._device)
                                % _LANES) * (2 * self._c1)
        return self._lane_cache[:n]

    def _work(self, name: str, n: int, dtype: torch.dtype) -> torch.Tensor:
        """A reusable flat buffer of ``n`` elements (contents undefined).

        Per-point temporaries are written into these (``out=``) instead of
        being allocated every frame: a fresh multi-megabyte allocation is
        returned to the OS when freed and page-faulted in again on the next
        frame (measured: 5 ms of system time per 1 M-point update). A buffer
        grows to the largest frame seen and no further; :meth:`reset` frees
        them.
        """
        buf = self._ws.get(name)
        if buf is None or buf.numel() < n or buf.dtype != dtype:
            buf = torch.empty(n, dtype=dtype, device=self._device)
            self._ws[name] = buf
        return buf[:n]

    def _kept_span(self, keep: torch.Tensor) -> tuple[int, int]:
        """``(lo, hi)`` such that every True of the ``(N,)`` bool ``keep`` lies in ``[lo, hi)``.

        Tested eight flags at a time (the bools viewed as int64 words), so the
        span may include up to seven False on each side; ``lo >= hi`` when
        nothing is kept.
        """
        n = keep.shape[0]
        n8 = n - n % 8
        nz = keep[:n8].view(torch.int64).nonzero()
        if nz.shape[0]:
            first, last = nz[[0, -1], 0].tolist()
            lo, hi = 8 * first, 8 * (last + 1)
        else:
            lo, hi = n8, 0
        if n8 < n:  # the last few flags: keep them in the span
            lo, hi = min(lo, n8), n
        return lo, hi

    def _flagged(self, flag: torch.Tensor, cell: torch.Tensor) -> torch.Tensor:
        """Indices (int64, increasing) of the points whose cell is flagged in ``flag`` (c1,).

        The per-point flags are scanned eight at a time (viewed as int64
        words) and only the nonzero words are expanded, which is several times
        cheaper than ``nonzero`` over all points when few are flagged.
        """
        n = cell.shape[0]
        hit = torch.index_select(flag, 0, cell, out=self._work("hit", n, torch.bool))
        n8 = n - n % 8
        words = hit[:n8].view(torch.int64).nonzero().squeeze(1)
        cand = (words[:, None] * 8 + self._eight).view(-1)
        if n8 < n:
            cand = torch.cat([cand, torch.arange(n8, n, device=self._device)])
        return cand[hit.index_select(0, cand)]

    def _frame_matrix(self, rot: np.ndarray) -> torch.Tensor:
        """``(4, 3)`` map from sensor-frame points to (grid x, grid y, height, depth) rows.

        Grid coordinates are in cells, unshifted; the height is relative to the
        sensor; the last row picks the depth (sensor x).
        """
        r = self._cfg.resolution_m
        lin = np.empty((4, 3))
        lin[0] = rot[0] / r
        lin[1] = rot[1] / r
        lin[2] = rot[2]
        lin[3] = (1.0, 0.0, 0.0)
        return torch.as_tensor(lin, dtype=self._dtype, device=self._device)

    def _grid(self, flat: torch.Tensor) -> torch.Tensor:
        return flat.view(self._side, self._side)[1:-1, 1:-1]

    def layer(self, name: Layer | str) -> torch.Tensor:
        """A copy of one layer as an ``(n_x, n_y)`` tensor on the map's device.

        Parameters
        ----------
        name : Layer or str
            ``height`` and ``variance`` hold NaN where invalid; ``valid`` is
            bool; ``last_update_time`` float64 seconds (NaN: none);
            ``point_count`` int32.

        Raises
        ------
        KeyError
            For an unknown name (the message lists the valid ones).
        """
        try:
            key = Layer(name)
        except ValueError:
            raise KeyError(f"unknown layer {name!r}; valid layers: "
                           f"{', '.join(m.value for m in Layer)}") from None
        valid = torch.isfinite(self._grid(self._p))
        if key is Layer.VALID:
            return valid.clone()
        if key is Layer.HEIGHT:
            return torch.where(valid, self._grid(self._h), math.nan)
        if key is Layer.VARIANCE:
            return torch.where(valid, self._grid(self._p), math.nan)
        if key is Layer.LAST_UPDATE_TIME:
            return self._grid(self._t_cell).clone()
        return self._grid(self._count).clone()

    # --------------------------------------------------------------- movement

    def _shift(self, flat: torch.Tensor, dx: int, dy: int, fill: float) -> None:
        n = self._n
        old = self._grid(flat)
        new = torch.full_like(old, fill)
        if abs(dx) < n and abs(dy) < n:
            sx = slice(max(dx, 0), n + min(dx, 0))
            tx = slice(max(-dx, 0), n + min(-dx, 0))
            sy = slice(max(dy, 0), n + min(dy, 0))
            ty = slice(max(-dy, 0), n + min(-dy, 0))
            new[tx, ty] = old[sx, sy]
        old.copy_(new)

    def recenter(self, center_xy_m: npt.ArrayLike) -> tuple[int, int]:
        """Move the grid by whole cells so that ``center_xy_m`` lies in its central cell.

        Cells that stay on the grid keep their contents bit for bit (the new
        cell ``(i, j)`` holds the old cell ``(i + dx, j + dy)``); cells that
        enter the grid are empty.

        Returns
        -------
        (dx, dy) : tuple of int
            The shift in cells.
        """
        xy = np.asarray(center_xy_m, dtype=np.float64).reshape(-1)
        if xy.shape != (2,) or not np.all(np.isfinite(xy)):
            raise MapInputError(f"recenter: center_xy_m must be 2 finite numbers, got {xy!r}")
        r = self._cfg.resolution_m
        half = self._n // 2
        new = (int(math.floor(xy[0] / r)) - half, int(math.floor(xy[1] / r)) - half)
        dx, dy = new[0] - self._origin_idx[0], new[1] - self._origin_idx[1]
        if dx or dy:
            self._shift(self._h, dx, dy, 0.0)
            self._shift(self._p, dx, dy, math.inf)
            self._shift(self._count, dx, dy, 0)
            self._shift(self._t_cell, dx, dy, math.nan)
            self._shift(self._rej, dx, dy, 0.0)
            self._shift(self._rej_frames, dx, dy, 0)
            self._origin_idx = new
        return dx, dy

    def shift_heights(self, dz_m: float) -> None:
        """Add ``dz_m`` to every stored height (drift correction), in place.

        The shift is applied to the stored map (the paper's way: "we adjust
        the height of the elevation map"); no offset is kept, so the caller
        sums its shifts if it needs the total. Variances are unchanged.
        """
        dz = float(dz_m)
        if not math.isfinite(dz):
            raise MapInputError(f"shift_heights: dz_m must be finite, got {dz_m!r}")
        valid = torch.isfinite(self._p)
        self._h.add_(valid.to(self._dtype), alpha=dz)

    # ----------------------------------------------------------------- update

    def _drop_uncertain(self) -> int:
        # max_variance_m2 < P < inf as 1.0 / 0.0 in float ops only (several times cheaper on
        # the CPU than bool comparisons): P - P + P is P, or NaN where P is inf (never NaN).
        v = torch.sub(self._p, self._p, out=self._work("drop", self._c1, self._dtype))
        v += self._p
        bad = torch.gt(v, self._cfg.max_variance_m2, out=v)
        n_bad = 0
        if float(bad.max()) > 0.0:  # rare: count and clear only then
            bad = bad.bool()
            n_bad = int(bad.sum())
            self._p.masked_fill_(bad, math.inf)
            self._h.masked_fill_(bad, 0.0)
            self._count.masked_fill_(bad, 0)
            self._t_cell.masked_fill_(bad, math.nan)
            self._rej.masked_fill_(bad, 0.0)
            self._rej_frames.masked_fill_(bad, 0)
        return n_bad

    def update(self, frame: PointCloudFrame, robot_state: RobotState, t_s: float) -> UpdateStats:
        """Fuse one depth frame into the map.

        Parameters
        ----------
        frame : PointCloudFrame
            Points in the sensor frame with ``sensor_pose`` ``T_odom_sensor``.
        robot_state : RobotState
            Base pose (the grid recentres on its xy) and foot poses (crop).
        t_s : float
            Time of the frame, seconds; must not decrease between calls.

        Returns
        -------
        UpdateStats

        Raises
        ------
        MapInputError
            Wrong argument types, non-finite ``t_s`` or time going backwards.
        """
        if not isinstance(frame, PointCloudFrame):
            raise MapInputError(f"frame: expected PointCloudFrame, got {type(frame).__name__}")
        if not isinstance(robot_state, RobotState):
            raise MapInputError(f"robot_state: expected RobotState, got "
                                f"{type(robot_state).__name__}")
        t = float(t_s)
        if not math.isfinite(t):
            raise MapInputError(f"t_s must be finite, got {t_s!r}")
        if self._t_last is not None and t < self._t_last:
            raise MapInputError(f"t_s went backwards: {t} < {self._t_last}")
        n_threads = torch.get_num_threads()
        if (n_threads > 1 and self._device.type == "cpu"
                and np.shape(frame.points)[0] < self._cfg.cpu_parallel_min_points):
            torch.set_num_threads(1)
            try:
                return self._update(frame, robot_state, t)
            finally:
                torch.set_num_threads(n_threads)
        return self._update(frame, robot_state, t)

    def _update(self, frame: PointCloudFrame, robot_state: RobotState, t: float) -> UpdateStats:
        """:meth:`update` after its argument checks."""
        cfg = self._cfg
        dt = 0.0 if self._t_last is None else t - self._t_last
        if dt > 0.0 and cfg.process_noise_m2_per_s > 0.0:
            self._p.add_(cfg.process_noise_m2_per_s * dt)
        self.recenter(robot_state.base_pose[:2, 3])
        self._t_last = t
        self._n_updates += 1

        pcfg = cfg.preprocess
        pose = frame.sensor_pose
        rot, trans = pose[:3, :3], pose[:3, 3]
        tz = float(trans[2])
        res = cfg.resolution_m
        ox, oy = self.origin_xy_m
        sgx, sgy = (trans[0] - ox) / res, (trans[1] - oy) / res
        dev, dtype = self._device, self._dtype
        if pcfg.voxel_size_m is None:
            pts = points_tensor(frame.points, dev, dtype)
            weights = None
            image_shape = frame.image_shape
            crop_feet = pcfg.crop_feet
        else:
            cloud = preprocess(frame, robot_state, pcfg, device=dev, dtype=dtype)
            pts, weights = cloud.points, cloud.weights
            image_shape = None
            crop_feet = False  # preprocess() has cropped the feet already
        n_input = int(frame.points.shape[0])
        if pts.shape[0] == 0:
            return UpdateStats(n_input, 0, 0, 0, 0, 0, 0, self._drop_uncertain())

        # One product gives every per-point quantity as a contiguous row: grid coordinates in
        # cells (x, y), height relative to the sensor, and the depth (the row (1, 0, 0)
        # reproduces the x coordinate exactly for finite points). Per-point arrays live in
        # buffers reused from frame to frame (see _work).
        n_pts = pts.shape[0]
        rows = self._work("rows", 4 * n_pts, dtype).view(4, n_pts)
        torch.mm(self._frame_matrix(rot), pts.T, out=rows)
        gx, gy, zr, depth = rows.unbind(0)
        # The crop tests write 1.0 / 0.0 floats (a comparison that writes floats is ~4x
        # cheaper on the CPU than one that writes bools), multiplied together, then converted
        # to bools once for the span. The buffers are _fuse's "pair" rows, dead until then.
        keep_f, scratch_f = self._work("pair", 2 * n_pts, dtype).view(2, n_pts).unbind(0)
        if weights is None:
            depth_band_mask(pts, image_shape, pcfg, depth, out=keep_f, scratch=scratch_f)
        else:  # preprocess() has applied the band and the depth range
            keep_f.fill_(1.0)
        # A comparison with NaN is false; a NaN coordinate makes the depth row NaN.
        keep_f *= torch.le(zr, cfg.max_height_above_sensor_m, out=scratch_f)
        keep = self._work("flags", n_pts, torch.bool)
        keep.copy_(keep_f)
        # Everything below runs on the span of points from the first kept one to the last
        # (a view, no copy): the rows of a depth image beyond max_depth_m or in the near band
        # are skipped whole. Points in the span that were dropped go to a border cell.
        lo, hi = self._kept_span(keep)
        if hi <= lo:
            return UpdateStats(n_input, 0, 0, 0, 0, 0, 0, self._drop_uncertain())
        stride = max(1, -(-n_pts // cfg.visibility_rays))  # rays over all points, as before
        first_ray = (self._n_updates - 1) % stride
        first_ray += -(-max(lo - first_ray, 0) // stride) * stride - lo
        m = hi - lo
        rows, keep, pts = rows[:, lo:hi], keep[lo:hi], pts[lo:hi]
        gx, gy, zr, depth = rows.unbind(0)
        if weights is not None:
            weights = weights[lo:hi]
        # Padded grid coordinates: the grid's cells are 1..n (see __init__). NaN, inf and far
        # points convert to indices that clamp into the border ring. Indices are int32 (half
        # the memory traffic of int64; index_select, index_add_ and bincount take them).
        rows[0] += sgx + 1.0
        rows[1] += sgy + 1.0
        # Dropped points get grid x 0 (NaN stays NaN), i.e. row 0 of the padded grid: the
        # border ring. (Ray ends at dropped points are unusable either way.)
        rows[0] *= keep_f[lo:hi]
        ints = self._work("ints", 3 * m, torch.int32).view(3, m)
        ij = ints[:2]
        ij.copy_(rows[:2])  # truncation toward zero, as .to(torch.int32)
        ij.clamp_(0, self._n + 1)
        cell = torch.addcmul(ij[1], ij[0], self._side_t, out=ints[2])
        if crop_feet:
            self._crop_feet(pts, cell, keep, pose, robot_state)

        n_vis = 0
        if cfg.visibility_clearing:
            n_vis = self._clear_visibility(rows, cell, first_ray, stride, sgx + 1.0, sgy + 1.0,
                                           tz)
        # Cells whose variance grew (time, visibility) beyond the limit are dropped.
        n_dropped = self._drop_uncertain()

        r = cfg.noise.height_variance_m2(depth, float(rot[2, 0]), out=self._work("r", m, dtype))
        wc = self._work("wc", 2 * m, dtype).view(2, m)
        torch.reciprocal(r, out=wc[0])
        if weights is not None:
            wc[0] *= weights
        n_acc, n_fused, n_reseed, n_kept = self._fuse(cell, zr, r, wc, weights, t, tz)
        return UpdateStats(n_input=n_input, n_kept=n_kept, n_accepted=n_acc,
                           n_rejected=n_kept - n_acc, n_fused_cells=n_fused,
                           n_reseeded_cells=n_reseed, n_visibility_cells=n_vis,
                           n_dropped_cells=n_dropped)

    def _crop_feet(self, pts: torch.Tensor, cell: torch.Tensor, keep: torch.Tensor,
                   pose: np.ndarray, robot_state: RobotState) -> None:
        """Drop points inside the foot boxes; the exact test runs only near the boxes.

        A point inside a box lies inside the xy bounding box of the box's
        corners, so only points whose cell touches that rectangle (dilated by
        one cell against rounding) are tested with
        :func:`mapping_service.preprocess.in_foot_boxes`.
        """
        pcfg = self._cfg.preprocess
        corners = foot_box_corners_odom(robot_state, pcfg)  # (2, 8, 3)
        res = self._cfg.resolution_m
        org = np.asarray(self.origin_xy_m)
        lo = np.floor((corners[:, :, :2].min(axis=1) - org) / res).astype(np.int64) - 1
        hi = np.floor((corners[:, :, :2].max(axis=1) - org) / res).astype(np.int64) + 1
        lo = np.maximum(lo, 0)
        hi = np.minimum(hi, self._n - 1)
        on_grid = np.all(hi >= lo, axis=1)
        if not on_grid.any():
            return
        near = torch.zeros(self._c1, dtype=torch.bool, device=self._device)
        grid = self._grid(near)
        for (x0, y0), (x1, y1) in zip(lo[on_grid].tolist(), hi[on_grid].tolist(), strict=True):
            grid[x0:x1 + 1, y0:y1 + 1] = True
        cand = self._flagged(near, cell)
        if cand.numel() == 0:
            return
        fm, fo = foot_box_transforms(pose, robot_state, pcfg)
        drop = cand[in_foot_boxes(pts[cand], fm, fo)]
        keep[drop] = False
        cell[drop] = 0

    def _clear_visibility(self, rows: torch.Tensor, cell: torch.Tensor, first: int, stride: int,
                          sgx: float, sgy: float, tz: float) -> int:
        """March a strided subset of rays; inflate the variance of cells seen through.

        ``rows`` are the per-point rows (padded grid x, grid y, height relative
        to the sensor, ...); the rays end at points ``first, first + stride,
        ...``; ``(sgx, sgy)`` is the sensor in padded grid coordinates. A ray
        whose end point lies far below the stored surface of its own cell is
        not used (its length is set to zero): it is more likely an outlier
        (multipath) than a view through the map, and a changed cell is
        re-seeded by the fusion.
        """
        cfg = self._cfg
        cand = torch.arange(first, cell.shape[0], stride, device=self._device)
        if cand.numel() == 0:
            return 0
        rays = torch.empty((3, cand.shape[0]), dtype=self._dtype, device=self._device)
        for k in range(3):  # end x, end y, end height; rows[:3] is a strided view of the span
            torch.index_select(rows[k], 0, cand, out=rays[k])
        end = cell.index_select(0, cand)
        # Per cell: the height a ray must pass below to conflict (-inf where invalid).
        # The tolerance is a fixed margin, not a multiple of sqrt(P): the variance of a cell
        # grows with each conflict, and a tolerance that grew with it would stop the clearing.
        # Invalid cells get -_FAR instead of -inf (no ray comes near it) via a float mask:
        # on the CPU a comparison that writes floats and an add are several times cheaper
        # than a bool comparison and a where over all cells. Valid cells hold h exactly.
        valid_h = torch.ge(self._p, math.inf, out=self._work("vis_cells", self._c1, self._dtype))
        torch.add(self._h, valid_h, alpha=-_FAR, out=valid_h)
        # No cell can conflict with the part of a ray above the highest stored surface (less
        # the margin), so a descending ray is marched only from where it drops below it.
        top = float(valid_h.max())
        limit_c = valid_h.sub_(tz + cfg.visibility_margin_m)
        floor = limit_c.index_select(0, end)
        # sqrt as 1 / rsqrt: torch.sqrt goes through a threaded vector-math call even on a
        # thousand elements.
        floor -= cfg.mahalanobis_gate * torch.rsqrt(self._p.index_select(0, end)).reciprocal_()
        usable = self._inner.index_select(0, end)
        usable &= rays[2] >= floor
        rays[0] -= sgx
        rays[1] -= sgy
        rays = torch.where(usable, rays, 0.0)
        dxy, dz = rays[:2], rays[2]
        length = torch.hypot(dxy[0], dxy[1])  # cells
        level = top - tz - cfg.visibility_margin_m
        t0 = torch.where(dz < 0.0, level / dz.clamp_max(-1e-9), 0.0).clamp_(0.0, 1.0)
        span = 1.0 - t0
        k = int(math.ceil(float((span * length).max()))) + 1
        u = self._steps.get(k)
        if u is None:  # a handful of step counts recur: cache them
            u = (torch.arange(k, device=self._device, dtype=self._dtype) + 0.5) / k
            self._steps[k] = u
        t = torch.addcmul(t0[:, None], span[:, None], u[None, :])  # (rays, k), step <= 1 cell
        origin = torch.tensor([sgx, sgy], dtype=self._dtype, device=self._device)
        pxy = torch.addcmul(origin[:, None, None], dxy[:, :, None], t[None])  # (2, rays, k)
        slope = dz.abs() / length.clamp_min(1e-6)  # metres per cell
        # Highest point of the ray inside the cell that the sample falls in: a cell spans at
        # most sqrt(2) cells of the ray's xy length.
        ztop = torch.addcmul((_SQRT2 * slope)[:, None], dz[:, None], t)
        far_from_end = torch.rsub(t, 1.0).mul_(length[:, None])
        torch.ge(far_from_end, 1.0, out=far_from_end)  # 1.0 / 0.0
        # Samples near the end (and all of an unused ray) get grid x 0: the border ring, whose
        # cells are never valid, so they never conflict.
        pxy[0] *= far_from_end
        cij = pxy.to(torch.int32).clamp_(0, self._n + 1)
        ci = torch.addcmul(cij[1], cij[0], self._side_t)
        conflict = ztop < limit_c.index_select(0, ci.view(-1)).view_as(ztop)
        # The few cells seen through, each once (sorted: the same result on every device).
        cells = torch.unique(ci.masked_select(conflict))
        n_hit = int(cells.shape[0])
        if n_hit:
            self._p.index_add_(0, cells, torch.full((n_hit,), cfg.visibility_variance_m2,
                                                    dtype=self._dtype, device=self._device))
        return n_hit

    def _fuse(self, cell: torch.Tensor, zr: torch.Tensor, r: torch.Tensor, wc: torch.Tensor,
              weights: torch.Tensor | None, t: float, tz: float) -> tuple[int, int, int, int]:
        """Gate against the prior, fuse in information form, re-seed changed or empty cells.

        ``zr`` are point heights relative to the sensor height ``tz``; ``wc`` is
        a ``(2, N)`` buffer whose row 0 holds the weights ``w`` (row 1 is written
        here).
        """
        cfg = self._cfg
        c1 = self._c1
        g2 = cfg.mahalanobis_gate**2
        n_pts = cell.shape[0]
        w = wc[0]
        pair = self._work("pair", 2 * n_pts, self._dtype).view(2, n_pts)
        ne = torch.index_select(self._h - tz, 0, cell, out=pair[0])
        ne -= zr  # h - z: minus the innovation
        # Gate (h - z)^2 <= g^2 (P + r), evaluated as (h - z)^2 / g^2 - P <= r.
        lhs = torch.index_select(self._p.neg(), 0, cell, out=pair[1])
        lhs.addcmul_(ne, ne, value=1.0 / g2)
        # The decision as 1.0 / 0.0 in place (a comparison that writes floats is ~4x cheaper
        # on the CPU than one that writes bools), then as int32 in the dead ij rows.
        ints = self._work("ints", 3 * n_pts, torch.int32).view(3, n_pts)
        acc = ints[1].copy_(torch.le(lhs, r, out=lhs))
        # One bin index per point carries its cell, a lane and the gate decision:
        # cell + c1 (2 lane + accepted). Three bincounts give the counts and the sums of w
        # and w (h - z), of accepted and rejected points alike (a weighted bincount adds in
        # point order like index_add_, and is 2.5x cheaper on the CPU than a complex
        # index_add_ of both sums).
        # Lanes are interleaved copies of the grid, added up afterwards, used when the
        # frame is dense: consecutive points mostly share a cell, and adding them into one
        # slot is a chain of dependent read-modify-writes (~2.5x slower on a CPU).
        lanes = _LANES if n_pts >= 8 * c1 else 1
        bins = 2 * lanes * c1
        idx = ints[0]
        if lanes > 1:
            torch.add(self._lanes(n_pts), acc, alpha=c1, out=idx)
            idx += cell
        else:
            torch.add(cell, acc, alpha=c1, out=idx)
        torch.mul(w, ne, out=wc[1])
        w_sum = torch.bincount(idx, weights=w, minlength=bins)
        wne_sum = torch.bincount(idx, weights=wc[1], minlength=bins)
        # int64 counts (converted per touched cell), or the voxel weights.
        counts = torch.bincount(idx, weights=weights, minlength=bins)

        def by_gate(x: torch.Tensor) -> torch.Tensor:
            """Per-bin sums ``x`` (bins, ...) as (rejected, accepted) per cell, (2, c1, ...)."""
            x = x.view(lanes, 2, c1, *x.shape[1:])
            return x.sum(dim=0) if lanes > 1 else x[0]

        counts = by_gate(counts)
        ring = counts.view(2, self._side, self._side)
        for edge in (ring[:, 0], ring[:, -1], ring[:, :, 0], ring[:, :, -1]):
            edge.zero_()  # border cells (dropped points) are never touched
        n_all_c = counts[0] + counts[1]
        # The cell logic runs on the cells this frame touched only (K of them), and writes
        # every touched cell back (unchanged where it neither fuses nor re-seeds).
        seen = n_all_c.nonzero().squeeze(1)

        def at(x: torch.Tensor) -> torch.Tensor:
            return x.index_select(0, seen)

        n_rej, n_acc_k = counts.index_select(1, seen).to(self._dtype).unbind(0)
        n_all = n_rej + n_acc_k

        def accepted(x: torch.Tensor) -> torch.Tensor:
            """The accepted points' per-cell sums of per-bin sums ``x`` (bins,), (c1,)."""
            x = x.view(lanes, 2, c1)[:, 1]
            return x.sum(dim=0) if lanes > 1 else x[0]

        w_acc_k, wne_k = at(accepted(w_sum)), at(accepted(wne_sum))
        p_k, h_k = at(self._p), at(self._h)
        valid = p_k < math.inf
        # Frames in a row in which the rejected points outnumbered the accepted ones, and
        # the rejected points of those frames.
        disagree = n_rej > n_acc_k
        # An empty cell counts the points it has received instead (see seed_min_points).
        rej = torch.where(disagree | ~valid, at(self._rej) + torch.where(valid, n_rej, n_all), 0.0)
        rej_frames = torch.where(disagree, at(self._rej_frames) + 1, 0)
        self._rej.index_copy_(0, seen, rej)
        self._rej_frames.index_copy_(0, seen, rej_frames)
        changed = (rej_frames >= cfg.reseed_frames) & (rej >= cfg.reseed_min_points)
        # Candidates: empty cells and changed ones. A changed cell's re-seed is adopted only
        # if one surface explains the frame's points (see _reseed); a refused one keeps its
        # estimate and fuses its accepted points as usual.
        reseed_flat = torch.zeros(c1, dtype=torch.bool, device=self._device)
        reseed_flat.index_copy_(0, seen, (~valid & (rej >= cfg.seed_min_points)) | changed)
        seed = self._reseed(reseed_flat, cell, zr, r, w, weights, tz)
        reseed = reseed_flat.index_select(0, seen)  # adopted re-seeds only (refused cleared)
        fuse = valid & (n_acc_k > 0) & ~reseed
        info = torch.reciprocal(p_k) + w_acc_k
        self._h.index_copy_(0, seen, torch.where(fuse, h_k - wne_k / info, h_k))
        p_new = torch.reciprocal(info).clamp_min_(cfg.min_variance_m2)
        self._p.index_copy_(0, seen, torch.where(fuse, p_new, p_k))
        n_acc_f = torch.where(fuse, n_acc_k, 0.0)
        self._count.index_add_(0, seen, n_acc_f.round().to(torch.int32))
        self._t_cell.index_copy_(0, seen, torch.where(fuse, t, at(self._t_cell)))
        n_seeded = 0
        if seed is not None:
            cells, h_s, p_s, n_s = seed
            cells = cells.long()
            self._h.index_copy_(0, cells, h_s)
            self._p.index_copy_(0, cells, p_s)
            self._count.index_copy_(0, cells, n_s.round().to(torch.int32))
            self._t_cell.index_fill_(0, cells, t)
            self._rej.index_fill_(0, cells, 0.0)
            self._rej_frames.index_fill_(0, cells, 0)
            n_seeded = int(round(float(n_s.sum())))
        tally = torch.stack([fuse.to(self._dtype), n_acc_f, reseed.to(self._dtype), n_all])
        n_fused, n_accepted, n_reseed, n_kept = (int(round(v)) for v in
                                                 tally.sum(dim=1, dtype=torch.float64).tolist())
        return n_accepted + n_seeded, n_fused, n_reseed, n_kept

    def _reseed(self, reseed: torch.Tensor, cell: torch.Tensor, zr: torch.Tensor, r: torch.Tensor,
                w: torch.Tensor, weights: torch.Tensor | None, tz: float
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """Initialise cells from this frame only: median reference, gate, information sum.

        ``reseed`` (c1,) flags the candidate cells; a valid candidate whose frame points
        within the gate of their median are fewer than ``reseed_min_agreement`` of its
        frame points is refused: its flag is cleared in place. Returns ``(cells, h, P,
        n)`` of the adopted cells (not yet written), or None when there are none.
        """
        cfg = self._cfg
        idx = self._flagged(reseed, cell)
        if idx.numel() == 0:
            return None
        # index_select throughout: indexing with a tensor (x[i]) costs several times more
        # per call on these few hundred points.
        # Sorted by cell, then by height (two stable sorts), without gathering twice.
        z1, o1 = torch.sort(zr.index_select(0, idx), stable=True)
        cs, o2 = torch.sort(cell.index_select(0, idx).index_select(0, o1), stable=True)
        zs = z1.index_select(0, o2)
        perm = idx.index_select(0, o1.index_select(0, o2))
        rs, ws = r.index_select(0, perm), w.index_select(0, perm)
        cells, seg_n = torch.unique_consecutive(cs, return_counts=True)
        starts = torch.cumsum(seg_n, 0) - seg_n
        med = zs.index_select(0, starts + (seg_n - 1) // 2)
        seg = torch.repeat_interleave(torch.arange(cells.shape[0], device=self._device), seg_n)
        d = zs - med.index_select(0, seg)
        acc = (d * d) <= rs * (2.0 * cfg.mahalanobis_gate**2)
        wa = ws * acc
        zk = torch.zeros(cells.shape[0], dtype=self._dtype, device=self._device)
        if weights is None:
            na = acc.to(self._dtype)
            n_tot = seg_n.to(self._dtype)
        else:
            wp = weights.index_select(0, perm)
            na = wp * acc
            n_tot = zk.index_add(0, seg, wp)
        w_sum = zk.index_add(0, seg, wa)
        wd_sum = zk.index_add(0, seg, wa * d)
        n_sum = zk.index_add(0, seg, na)
        # A valid cell is replaced only by a surface that most of the frame's points lie on.
        adopt = (self._p.index_select(0, cells) == math.inf) \
            | (n_sum >= cfg.reseed_min_agreement * n_tot)
        reseed[cells] = adopt
        h_new = (med + tz) + wd_sum / w_sum
        p_new = torch.reciprocal(w_sum).clamp_min_(cfg.min_variance_m2)
        keep = adopt.nonzero().squeeze(1)
        if keep.numel() == 0:
            return None
        return (cells.index_select(0, keep), h_new.index_select(0, keep),
                p_new.index_select(0, keep), n_sum.index_select(0, keep))

    # ---------------------------------------------------------------- readout

    def snapshot(self) -> ElevationSnapshot:
        """Copy the layers to read-only NumPy arrays (see :class:`ElevationSnapshot`)."""
        valid = self.layer(Layer.VALID).cpu().numpy()
        return ElevationSnapshot(
            height_m=_readonly(self.layer(Layer.HEIGHT).cpu().numpy()),
            variance_m2=_readonly(self.layer(Layer.VARIANCE).cpu().numpy()),
            valid=_readonly(valid),
            point_count=_readonly(self.layer(Layer.POINT_COUNT).cpu().numpy()),
            last_update_s=_readonly(self.layer(Layer.LAST_UPDATE_TIME).cpu().numpy()),
            resolution_m=self._cfg.resolution_m,
            origin_xy_m=self.origin_xy_m,
            stamp_s=math.nan if self._t_last is None else self._t_last,
        )

    def xy_to_index(self, xy_m: npt.ArrayLike) -> np.ndarray:
        """Cell indices ``(i, j)`` of odom points ``xy_m`` (..., 2); may lie outside the grid."""
        xy = np.asarray(xy_m, dtype=np.float64)
        if xy.shape[-1:] != (2,):
            raise MapInputError(f"xy_to_index: expected (..., 2), got {xy.shape}")
        org = np.asarray(self.origin_xy_m)
        return np.floor((xy - org) / self._cfg.resolution_m).astype(np.int64)

    def cells_in_square(self, center_xy_m: npt.ArrayLike, side_m: float
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Heights, variances and validity of the cells whose centres lie in a square.

        Parameters
        ----------
        center_xy_m : (2,) array_like
            Odom xy of the square's centre.
        side_m : float
            Side of the axis-aligned square, metres (edges inclusive).

        Returns
        -------
        heights_m, variances_m2 : (a, b) float64 arrays
            NaN where invalid; ``(0, 0)`` when the square misses the grid.
        valid : (a, b) bool array
        """
        xy = np.asarray(center_xy_m, dtype=np.float64).reshape(-1)
        if xy.shape not in ((2,), (3,)) or not np.all(np.isfinite(xy)):
            raise MapInputError(f"center_xy_m must be 2 finite numbers, got {xy!r}")
        side = float(side_m)
        if not (math.isfinite(side) and side > 0):
            raise MapInputError(f"side_m must be > 0, got {side_m!r}")
        res = self._cfg.resolution_m
        org = self.origin_xy_m
        lo, hi = [], []
        for a in range(2):
            u0 = (xy[a] - 0.5 * side - org[a]) / res - 0.5
            u1 = (xy[a] + 0.5 * side - org[a]) / res - 0.5
            lo.append(max(int(math.ceil(u0 - 1e-9)), 0))
            hi.append(min(int(math.floor(u1 + 1e-9)), self._n - 1))
        if hi[0] < lo[0] or hi[1] < lo[1]:
            e = np.zeros((0, 0))
            return e, e.copy(), np.zeros((0, 0), dtype=bool)
        sl = (slice(lo[0], hi[0] + 1), slice(lo[1], hi[1] + 1))
        p = self._grid(self._p)[sl].to(torch.float64).cpu().numpy()
        h = self._grid(self._h)[sl].to(torch.float64).cpu().numpy()
        valid = np.isfinite(p)
        return np.where(valid, h, np.nan), np.where(valid, p, np.nan), valid

    def sample_patch(self, center_xy_m: npt.ArrayLike, side_m: float = 0.075) -> PatchSample:
        """Summarise the cells in a square around ``center_xy_m`` (drift estimation).

        The default side, 7.5 cm, is the authors' patch at the stance foot
        (``ANCHOR_FACTS.md``).

        Examples
        --------
        >>> m = ElevationMap(ElevationMapConfig(length_m=1.0, resolution_m=0.025))
        >>> s = m.sample_patch((0.0125, 0.0125), 0.075)  # centred on a cell: 3 x 3 cells
        >>> s.n_cells, s.n_valid
        (9, 0)
        """
        h, v, ok = self.cells_in_square(center_xy_m, side_m)
        n_valid = int(ok.sum())
        med_h = float(np.median(h[ok])) if n_valid else math.nan
        med_v = float(np.median(v[ok])) if n_valid else math.nan
        return PatchSample(heights_m=_readonly(h), variances_m2=_readonly(v), valid=_readonly(ok),
                           n_cells=int(ok.size), n_valid=n_valid, median_height_m=med_h,
                           median_variance_m2=med_v)

