"""Height grids with a documented map-frame convention, and loaders for saved maps.

Grid convention
---------------
A height grid is a ``(H, W)`` float array ``heights`` (metres, ``NaN`` for
unobserved cells) plus a :class:`GridGeometry` that maps a cell index
``(i, j)`` (row, column) to the xy centre of that cell in the map frame
(``odom``; the grid is axis-aligned with it)::

    centre(i, j) = origin_xy + resolution_m * (i * row_axis + j * col_axis)

``origin_xy`` is the centre of cell ``(0, 0)``; ``row_axis`` and ``col_axis``
are signed unit axes (``(+-1, 0)`` or ``(0, +-1)``), so every axis-aligned
layout is covered. Cell ``(i, j)`` covers the square of side ``resolution_m``
around its centre. Two constructors cover the common layouts:

* :meth:`GridGeometry.grid_map` -- the ``grid_map`` / elevation_mapping_cupy /
  image convention of ``../shared/data``: rows run along ``-x``, columns along
  ``-y``, the top-left cell is at ``(+x max, +y max)``, and for a map centred
  at ``c``: ``x = c_x + Lx/2 - (i + 0.5) res``, ``y = c_y + Ly/2 - (j + 0.5) res``.
* :meth:`GridGeometry.lower_corner` -- rows along ``+x``, columns along
  ``+y``: ``x = x0 + (i + 0.5) res`` for a lower corner ``(x0, y0)``.

Examples
--------
>>> g = GridGeometry.grid_map((500, 500), 0.04)
>>> g.cell_center(0, 0).round(3).tolist()
[9.98, 9.98]
>>> g.index_of(np.array([[9.98, 9.98]])).tolist()
[[0, 0]]
"""

from __future__ import annotations

import functools
import logging
import pathlib
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from foothold_api.errors import FootholdsError

__all__ = ["GridGeometry", "HeightGrid", "load_height_grid", "ElevationImageError"]

log = logging.getLogger(__name__)

_AXES = ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))


class ElevationImageError(FootholdsError, ValueError):
    """A saved elevation map or grid argument is malformed."""


@dataclass(frozen=True)
class GridGeometry:
    """Affine map from cell indices to map-frame xy (see the module docstring).

    Parameters
    ----------
    shape : (H, W)
        Number of rows and columns.
    resolution_m : float
        Cell side in metres.
    origin_xy : (2,) tuple
        Map-frame xy of the centre of cell ``(0, 0)``, metres.
    row_axis, col_axis : (2,) tuples
        Signed unit axes along which the row and column indices grow.
    """

    shape: tuple[int, int]
    resolution_m: float
    origin_xy: tuple[float, float] = (0.0, 0.0)
    row_axis: tuple[float, float] = (-1.0, 0.0)
    col_axis: tuple[float, float] = (0.0, -1.0)

    def __post_init__(self) -> None:
        shp = tuple(int(s) for s in self.shape)
        if len(shp) != 2 or min(shp) < 1:
            raise ElevationImageError(
                f"GridGeometry.shape: expected (H>=1, W>=1), got {self.shape}")
        object.__setattr__(self, "shape", shp)
        res = float(self.resolution_m)
        if not np.isfinite(res) or res <= 0:
            raise ElevationImageError(f"GridGeometry.resolution_m must be > 0, got {res}")
        object.__setattr__(self, "resolution_m", res)
        org = tuple(float(v) for v in self.origin_xy)
        if len(org) != 2 or not all(np.isfinite(org)):
            raise ElevationImageError(
                f"GridGeometry.origin_xy: expected 2 finite values, got {org}")
        object.__setattr__(self, "origin_xy", org)
        ra = tuple(float(v) for v in self.row_axis)
        ca = tuple(float(v) for v in self.col_axis)
        if ra not in _AXES or ca not in _AXES or abs(ra[0] * ca[0] + ra[1] * ca[1]) > 0:
            raise ElevationImageError(
                f"GridGeometry: row_axis {ra} and col_axis {ca} must be orthogonal signed unit axes"
            )
        object.__setattr__(self, "row_axis", ra)
        object.__setattr__(self, "col_axis", ca)

    @classmethod
    def grid_map(
        cls, shape: tuple[int, int], resolution_m: float, center_xy: tuple[float, float] = (0, 0)
    ) -> GridGeometry:
        """The grid_map / image convention: rows along -x, columns along -y, centred map."""
        h, w = int(shape[0]), int(shape[1])
        res = float(resolution_m)
        ox = float(center_xy[0]) + h * res / 2.0 - 0.5 * res
        oy = float(center_xy[1]) + w * res / 2.0 - 0.5 * res
        return cls((h, w), res, (ox, oy), (-1.0, 0.0), (0.0, -1.0))

    @classmethod
    def lower_corner(
        cls, shape: tuple[int, int], resolution_m: float, corner_xy: tuple[float, float] = (0, 0)
    ) -> GridGeometry:
        """Rows along +x, columns along +y; ``corner_xy`` is the outer corner of cell (0, 0)."""
        res = float(resolution_m)
        org = (float(corner_xy[0]) + 0.5 * res, float(corner_xy[1]) + 0.5 * res)
        return cls((int(shape[0]), int(shape[1])), res, org, (1.0, 0.0), (0.0, 1.0))

    @functools.cached_property
    def matrix(self) -> np.ndarray:
        """(2, 2) matrix ``M`` with ``xy = origin + res * M @ (i, j)`` (read-only)."""
        m = np.array(
            [[self.row_axis[0], self.col_axis[0]], [self.row_axis[1], self.col_axis[1]]]
        )
        m.setflags(write=False)
        return m

    def cell_center(self, i: float, j: float) -> np.ndarray:
        """(2,) map-frame xy of the centre of cell ``(i, j)`` (fractional indices allowed)."""
        return self.index_to_xy(np.array([[i, j]], dtype=np.float64))[0]

    def index_to_xy(self, ij: npt.ArrayLike) -> np.ndarray:
        """(N, 2) xy of continuous indices ``ij`` (N, 2); integer ``ij`` are cell centres."""
        a = np.asarray(ij, dtype=np.float64)
        return np.asarray(self.origin_xy) + self.resolution_m * a @ self.matrix.T

    def xy_to_index(self, xy: npt.ArrayLike) -> np.ndarray:
        """(N, 2) continuous indices of map-frame points ``xy`` (N, 2) (inverse of index_to_xy)."""
        a = np.asarray(xy, dtype=np.float64) - np.asarray(self.origin_xy)
        # The matrix is a signed permutation, so its inverse is its transpose.
        return (a @ self.matrix) / self.resolution_m

    def index_of(self, xy: npt.ArrayLike) -> np.ndarray:
        """(N, 2) integer index of the cell containing each point (may be out of range)."""
        return np.floor(self.xy_to_index(xy) + 0.5).astype(np.int64)

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Two (H, W) arrays: x and y of every cell centre."""
        h, w = self.shape
        ii, jj = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64),
                             indexing="ij")
        m = self.matrix
        x = self.origin_xy[0] + self.resolution_m * (m[0, 0] * ii + m[0, 1] * jj)
        y = self.origin_xy[1] + self.resolution_m * (m[1, 0] * ii + m[1, 1] * jj)
        return x, y


@dataclass(frozen=True, eq=False)
class HeightGrid:
    """Heights on a grid, with the map-frame geometry.

    Parameters
    ----------
    heights : (H, W) float64 array
        Metres; ``NaN`` marks unobserved cells. ``inf`` is rejected.
    geometry : GridGeometry
        Its ``shape`` must equal ``heights.shape``.
    """

    heights: np.ndarray
    geometry: GridGeometry

    def __post_init__(self) -> None:
        h = np.array(self.heights, dtype=np.float64, copy=True)
        if h.ndim != 2 or min(h.shape) < 1:
            raise ElevationImageError(f"HeightGrid.heights: expected (H, W), got shape {h.shape}")
        if np.isinf(h).any():
            raise ElevationImageError("HeightGrid.heights: contains inf (use NaN for unobserved)")
        if tuple(h.shape) != self.geometry.shape:
            raise ElevationImageError(
                f"HeightGrid: heights shape {h.shape} != geometry shape {self.geometry.shape}"
            )
        h.setflags(write=False)
        object.__setattr__(self, "heights", h)

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: observed cells."""
        return np.isfinite(self.heights)

    @classmethod
    def from_array(
        cls,
        heights: npt.ArrayLike,
        resolution_m: float,
        center_xy: tuple[float, float] = (0.0, 0.0),
        valid: npt.ArrayLike | None = None,
    ) -> HeightGrid:
        """Grid in the grid_map convention; ``valid`` (H, W) bool masks extra cells as NaN."""
        h = np.array(heights, dtype=np.float64, copy=True)
        if h.ndim != 2:
            raise ElevationImageError(f"heights: expected a 2-D array, got shape {h.shape}")
        if valid is not None:
            v = np.asarray(valid, dtype=bool)
            if v.shape != h.shape:
                raise ElevationImageError(f"valid: shape {v.shape} != heights shape {h.shape}")
            h[~v] = np.nan
        return cls(h, GridGeometry.grid_map(h.shape, resolution_m, center_xy))


def load_height_grid(
    path: str | pathlib.Path,
    resolution_m: float,
    height_scale_m: float = 1.0,
    center_xy: tuple[float, float] = (0.0, 0.0),
    alpha_invalid: bool = False,
) -> HeightGrid:
    """Load an elevation image (PNG, ...) or a ``.npy`` height array into a grid.

    Images follow the convex_plane_decomposition loader (``../shared/data``):
    grey-scale, ``height = height_scale_m * grey / max_grey`` (``max_grey``
    255 for 8-bit, 65535 for 16-bit images), rows along -x, columns along -y.
    Colour images use their first channel (the shared images repeat it).
    A ``.npy`` file holds heights in metres directly (``NaN`` = unobserved);
    ``height_scale_m`` multiplies it.

    Parameters
    ----------
    path : path
        File to read.
    resolution_m : float
        Cell side in metres.
    height_scale_m : float
        Height of full grey (metres); for ``.npy`` a plain factor.
    center_xy : (2,) tuple
        Map-frame position of the grid centre.
    alpha_invalid : bool
        For images with an alpha channel, mark pixels with alpha < 128 as
        unobserved (the grid_map demos' rule; the CPD loader ignores alpha).

    Raises
    ------
    ElevationImageError
        On a missing or unreadable file, or bad arguments.
    """
    p = pathlib.Path(path)
    if not p.is_file():
        raise ElevationImageError(f"{p}: no such file")
    if not (np.isfinite(resolution_m) and resolution_m > 0):
        raise ElevationImageError(f"resolution_m must be > 0, got {resolution_m}")
    if not (np.isfinite(height_scale_m) and height_scale_m > 0):
        raise ElevationImageError(f"height_scale_m must be > 0, got {height_scale_m}")
    if p.suffix.lower() == ".npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise ElevationImageError(f"{p}: cannot read .npy: {exc}") from exc
        if arr.ndim != 2 or arr.dtype.kind not in "fiu":
            raise ElevationImageError(f"{p}: expected a 2-D numeric array, got {arr.dtype} "
                                      f"{arr.shape}")
        heights = arr.astype(np.float64) * float(height_scale_m)
        return HeightGrid.from_array(heights, resolution_m, center_xy)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ElevationImageError(f"{p}: not a readable image")
    if img.dtype == np.uint8:
        max_grey = 255.0
    elif img.dtype == np.uint16:
        max_grey = 65535.0
    else:
        raise ElevationImageError(f"{p}: unsupported image dtype {img.dtype}")
    alpha = None
    if img.ndim == 3:
        if img.shape[2] == 4:
            alpha = img[:, :, 3]
        img = img[:, :, 0]
    heights = img.astype(np.float64) * (float(height_scale_m) / max_grey)
    valid = None if (alpha is None or not alpha_invalid) else alpha >= 128
    log.debug("loaded %s: %s cells at %.3f m", p, heights.shape, resolution_m)
    return HeightGrid.from_array(heights, resolution_m, center_xy, valid)
