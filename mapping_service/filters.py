"""Height-map filters applied before steppability classification (OpenCV).

The paper (Planar Segmentation section) applies a de-noising median filter,
an erosion filter and a Gaussian blur to the elevation map "to smooth out the
terrain into its broad features"; the authors' code used median and erosion
kernels of 5 cells (ANCHOR_FACTS). Unobserved cells are filled first
(inpainting, as in the S3 follow-up), because every later filter needs a
dense image. Each stage can be switched off.

Examples
--------
>>> h = np.zeros((20, 20)); h[5, 5] = np.nan; h[10, 10] = 0.3
>>> out = apply_filters(h, FilterConfig())
>>> bool(np.isfinite(out.filled).all()), float(out.smoothed[10, 10])  # median removes the spike
(True, 0.0)
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from foothold_api.config import check_choice, check_nonnegative
from foothold_api.errors import ConfigError

__all__ = ["FilterConfig", "FilteredHeights", "apply_filters", "fill_invalid"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FilterConfig:
    """Height-map filters.

    Parameters
    ----------
    fill_method : {"inpaint", "nearest", "none"}
        How unobserved cells are filled before filtering: the nearest valid
        cell (default), OpenCV Navier-Stokes inpainting (S3 follow-up:
        "inpaint holes"), or not at all (then every cell must be valid).
        Filled cells are never safe, so the fill only shapes the filters near
        them; inpainting took 15 ms on a 160 x 160 map with large
        unobserved gaps (``footholds bench decomposition``, stones), the
        nearest fill well under 1 ms.
    inpaint_radius_cells : int
        Neighbourhood radius of the inpainting.
    median_kernel_cells : int
        Median filter kernel (0 = off; 3 or 5: OpenCV's float median supports
        only these). Authors' value 5 (ANCHOR_FACTS; S3 "5x5 median").
    erosion_kernel_cells : int
        Square kernel of the grey-scale erosion (local minimum) of the
        heights (0 = off). The authors used 5 (ANCHOR_FACTS).
    gaussian_sigma_cells : float
        Standard deviation of the Gaussian blur in cells (0 = off); the
        paper gives no value.

    Notes
    -----
    Erosion and blur are off by default. Both widen the unsafe band at every
    edge (the paper notes the blur raises the effective margin), and at
    0.04 m cells that band plus the 5 cm margin erased narrow treads: on
    ``../shared/data`` a sweep found 28 of 28 fitting treads on terrain.png
    with both off, 24-25 with erosion 3 or 5 or a blur of 0.5-1 cell, and
    lost raised bars of gaps.png and demo_terrain.png with erosion 3 plus a
    1-cell blur (docs/segmentation.md).
    Set ``erosion_kernel_cells=5`` and ``gaussian_sigma_cells`` for the
    authors' behaviour.
    """

    fill_method: str = "nearest"
    inpaint_radius_cells: int = 3
    median_kernel_cells: int = 5
    erosion_kernel_cells: int = 0
    gaussian_sigma_cells: float = 0.0

    def __post_init__(self) -> None:
        o = "FilterConfig"
        check_choice(o, "fill_method", self.fill_method, ("inpaint", "nearest", "none"))
        check_choice(o, "median_kernel_cells", self.median_kernel_cells, (0, 1, 3, 5))
        if self.inpaint_radius_cells < 1:
            raise ConfigError(f"{o}.inpaint_radius_cells must be >= 1")
        if self.erosion_kernel_cells < 0 or self.erosion_kernel_cells > 31:
            raise ConfigError(f"{o}.erosion_kernel_cells must be in [0, 31]")
        check_nonnegative(o, "gaussian_sigma_cells", self.gaussian_sigma_cells)


@dataclass(frozen=True, eq=False)
class FilteredHeights:
    """Intermediate products of :func:`apply_filters` (all (H, W) float64, metres).

    Attributes
    ----------
    valid : (H, W) bool
        Cells observed in the input.
    filled : (H, W) array
        Input with unobserved cells filled.
    denoised : (H, W) array
        ``filled`` after the median filter (used for plane fits and jumps:
        unbiased heights with sharp edges).
    smoothed : (H, W) array
        ``denoised`` after erosion and Gaussian blur (used for inclination
        and roughness: the broad features).
    """

    valid: np.ndarray
    filled: np.ndarray
    denoised: np.ndarray
    smoothed: np.ndarray


def fill_invalid(heights: np.ndarray, method: str = "inpaint", radius_cells: int = 3) -> np.ndarray:
    """Fill NaN cells of ``heights`` (H, W); returns a new float64 array.

    Raises
    ------
    ValueError
        If no cell is valid, or ``method`` is ``"none"`` and a cell is NaN.
    """
    h = np.asarray(heights, dtype=np.float64)
    invalid = ~np.isfinite(h)
    if not invalid.any():
        return h.copy()
    if invalid.all():
        raise ValueError("fill_invalid: no valid cell to fill from")
    if method == "none":
        raise ValueError("fill_invalid: unobserved cells present but fill_method is 'none'")
    if method == "nearest":
        _, idx = _nearest_valid(invalid)
        return h.ravel()[idx].reshape(h.shape)
    # Inpainting works on float32; remove the offset so float32 keeps millimetres.
    ref = float(np.nanmedian(h))
    src = np.where(invalid, 0.0, h - ref).astype(np.float32)
    # Navier-Stokes inpainting: OpenCV's Telea variant was measured here to return values far
    # outside the data on float32 input (1.35 m error on a 0.8 m plane), NS stays within 3 cm.
    out = cv2.inpaint(src, invalid.astype(np.uint8), float(radius_cells), cv2.INPAINT_NS)
    res = out.astype(np.float64) + ref
    res[~invalid] = h[~invalid]
    return res


def _nearest_valid(invalid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance to and flat index of the nearest valid cell, per cell."""
    src = (~invalid).astype(np.uint8)
    # distanceTransformWithLabels labels zero pixels; we want distance to valid cells.
    dist, labels = cv2.distanceTransformWithLabels(
        1 - src, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    # Map each label back to the flat index of its (valid) seed pixel.
    seed_idx = np.flatnonzero(src.ravel())
    seed_lab = labels.ravel()[seed_idx]
    lut = np.zeros(int(labels.max()) + 1, dtype=np.int64)
    lut[seed_lab] = seed_idx
    return dist, lut[labels.ravel()]


def apply_filters(heights: np.ndarray, config: FilterConfig | None = None) -> FilteredHeights:
    """Fill, median-filter, erode and blur a height grid.

    Parameters
    ----------
    heights : (H, W) array
        Metres; NaN for unobserved cells.
    config : FilterConfig, optional

    Returns
    -------
    FilteredHeights

    Raises
    ------
    ValueError
        On a non-2-D input, ``inf`` values, or no valid cell.
    """
    cfg = config or FilterConfig()
    h = np.asarray(heights, dtype=np.float64)
    if h.ndim != 2 or min(h.shape) < 1:
        raise ValueError(f"apply_filters: expected a (H, W) array, got shape {h.shape}")
    if np.isinf(h).any():
        raise ValueError("apply_filters: heights contain inf")
    valid = np.isfinite(h)
    filled = fill_invalid(h, cfg.fill_method, cfg.inpaint_radius_cells)
    ref = float(np.median(filled))
    work = (filled - ref).astype(np.float32)
    if cfg.median_kernel_cells >= 3:
        work = cv2.medianBlur(work, cfg.median_kernel_cells)
    denoised = work.astype(np.float64) + ref
    if cfg.erosion_kernel_cells >= 2:
        k = np.ones((cfg.erosion_kernel_cells, cfg.erosion_kernel_cells), np.uint8)
        work = cv2.erode(work, k, borderType=cv2.BORDER_REPLICATE)
    if cfg.gaussian_sigma_cells > 0:
        work = cv2.GaussianBlur(work, (0, 0), cfg.gaussian_sigma_cells,
                                borderType=cv2.BORDER_REPLICATE)
    smoothed = work.astype(np.float64) + ref
    return FilteredHeights(valid=valid, filled=filled, denoised=denoised, smoothed=smoothed)
