"""Steppability classification and planar regions (polygons with holes) of a height grid.

Stages (paper, "Planar Segmentation"; parameters in ANCHOR_FACTS):

1. :func:`steppability` -- a local PCA plane per cell over a square window
   gives the inclination (angle of the normal to z) and the roughness (RMS
   orthogonal distance to the plane). The window moments come from box
   filters, and the smallest eigenpair of each 3x3 covariance is computed in
   closed form (a full window has a diagonal xy block), so the whole map costs
   a handful of OpenCV filters and elementwise NumPy. Optional: the positive
   part of a Laplacian of Gaussian as a curvature term, and hysteresis
   against the previous frame's mask (both from the S3 follow-up). Also, a
   cell next to a height jump larger than ``max_step_m`` between 4-neighbours
   (on the filled input heights by default) is unsafe, so no region spans a
   step that the window would hide, and so is a cell whose local normal
   turns by more than ``max_normal_change_deg`` from a neighbour's (a crease).
2. :func:`extract_regions` -- 4-connected components of the safe mask, a
   non-planar component split into planes; per planar part the exact
   outline of its cells (a polygon with holes, traced on a doubled lattice
   so cell corners are vertices), simplified, then shrunk inward by the
   safety margin (default 5 cm); and a plane fitted (PCA) to its
   median-filtered heights.

Every polygon returned is contained in the union of the safe cells eroded
by ``margin_m``: simplification moves edges by at most ``tolerance`` and the
erosion is by ``margin_m + tolerance`` with mitred joins, which is never
larger than the exact Minkowski erosion.
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numba
import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon

from foothold_api.config import check_choice, check_nonnegative, check_positive, check_range
from foothold_api.errors import ConfigError
from mapping_service._ring import ring_next as _nxt
from mapping_service._ring import ring_prev as _prv
from mapping_service.elevation_image import GridGeometry

__all__ = [
    "SteppabilityConfig",
    "RegionConfig",
    "Steppability",
    "RegionCache",
    "PlanarRegion",
    "steppability",
    "Regions",
    "extract_regions",
    "fit_plane",
    "shift_mask",
    "recover_edge_cells",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SteppabilityConfig:
    """Thresholds of the per-cell classification.

    Parameters
    ----------
    window_cells : int
        Odd side of the PCA window. ETH's sliding-window extractor uses 3
        (cpd_parameters.yaml); S3 uses about 0.17 m.
    max_inclination_deg : float
        Authors' limits 30-35 degrees (ANCHOR_FACTS); ETH 30 per patch.
    max_roughness_m : float
        Plane RMS limit; authors 0.02-0.04 m, ETH 0.02 m.
    max_step_m : float
        Largest height difference between 4-neighbouring cells inside one
        region (0 = off). 0.04 m keeps 35 degree slopes at 5 cm cells (3.5 cm
        per cell) and splits steps above the 5 cm the validation checks.
    step_test_on : {"filled", "denoised"}
        Heights the step test reads: the filled input (default: keeps thin
        walls and posts that the median filter erases) or the median-filtered
        map (ignores single-cell outliers of a noisy map).
    max_normal_change_deg : float
        Largest angle between the local plane normals of 4-neighbouring
        cells inside one region (0 = off). Splits a ramp from the ground at
        its crease, so each region is one plane (ETH's pipeline re-fits
        non-planar regions with RANSAC instead).
    use_curvature : bool
        Reject cells where the Laplacian of Gaussian is above ``max_curvature_per_m``.
    curvature_sigma_m : float
        LoG scale; S3 uses 0.045 m.
    max_curvature_per_m : float
        Limit of the positive part of the LoG of the heights (1/m).
    hysteresis : float
        With a previous mask, cells safe in it keep their status while they
        stay within ``(1 + hysteresis)`` times each threshold (0 = off).
    opening_cells : int
        Morphological opening of the safe mask with a square kernel (0 = off).
    edge_recovery_cells : int
        Rings of unsafe cells next to the safe mask given back when they lie
        on a safe neighbour's plane (0 = off); see
        :func:`recover_edge_cells`. A cell next to a riser or stone edge
        fails the window tests only because its window reaches over the
        edge, so without this the safe mask ends a cell inside the true edge
        and the margin is applied from there.
    edge_recovery_tolerance_m : float
        Largest distance of a recovered cell's height from the plane of the
        safe neighbour it joins.
    """

    window_cells: int = 3
    max_inclination_deg: float = 30.0
    max_roughness_m: float = 0.02
    max_step_m: float = 0.04
    step_test_on: str = "filled"
    max_normal_change_deg: float = 5.0
    use_curvature: bool = False
    curvature_sigma_m: float = 0.045
    max_curvature_per_m: float = 5.0
    hysteresis: float = 0.0
    opening_cells: int = 0
    edge_recovery_cells: int = 2
    edge_recovery_tolerance_m: float = 0.015

    def __post_init__(self) -> None:
        o = "SteppabilityConfig"
        if self.window_cells < 3 or self.window_cells % 2 == 0 or self.window_cells > 31:
            raise ConfigError(f"{o}.window_cells must be odd in [3, 31], got {self.window_cells}")
        check_range(o, "max_inclination_deg", self.max_inclination_deg, 0.0, 89.0)
        check_positive(o, "max_roughness_m", self.max_roughness_m)
        check_nonnegative(o, "max_step_m", self.max_step_m)
        check_choice(o, "step_test_on", self.step_test_on, ("filled", "denoised"))
        check_range(o, "max_normal_change_deg", self.max_normal_change_deg, 0.0, 90.0)
        check_positive(o, "curvature_sigma_m", self.curvature_sigma_m)
        check_positive(o, "max_curvature_per_m", self.max_curvature_per_m)
        check_range(o, "hysteresis", self.hysteresis, 0.0, 10.0)
        if not 0 <= self.opening_cells <= 15:
            raise ConfigError(f"{o}.opening_cells must be in [0, 15]")
        if not 0 <= self.edge_recovery_cells <= 4:
            raise ConfigError(f"{o}.edge_recovery_cells must be in [0, 4]")
        check_positive(o, "edge_recovery_tolerance_m", self.edge_recovery_tolerance_m)


@dataclass(frozen=True)
class RegionConfig:
    """Polygon extraction.

    Parameters
    ----------
    margin_m : float
        Inward safety margin; the paper's 5 cm.
    simplify_tolerance_cells : float
        Douglas-Peucker tolerance in cells; the erosion grows by the same
        amount so the margin still holds.
    min_area_m2 : float
        Polygons (after the margin) smaller than this are dropped; the
        paper's 0.1 m^2 piece filter, applied early because no piece of a
        smaller polygon could pass it.
    max_plane_error_m : float
        A component whose cells lie farther than this from its fitted plane
        is split into planes (ETH's global plane-fit distance threshold,
        0.025 m, cpd_parameters.yaml): sequentially, the most common local
        plane (cell normals binned by 0.05, offsets by 2 cm) seeds a plane
        whose inliers (within this distance, normals within 10 degrees) form
        new regions, until the rest is too small (a histogram version of
        ETH's RANSAC refinement).
    max_planes_per_region : int
        Planes extracted from one component at most.
    lattice_margin_min_holes : int
        Simplified outlines with at least this many holes are shrunk by the
        margin in cell units, on the exact half-cell lattice, instead of in
        the map frame (:func:`_margin_buffer`): the same region up to
        coordinate rounding (areas within ~3e-12 m^2), and on the outlines
        where GEOS's map-frame buffer falls back to snap rounding (common
        on the stairs' largest regions, which have 30-70 holes) about 3x
        faster. Rounding-level changes of a polygon can still move the
        footholds whittled from it (on the built-in recordings, with 0
        here: safe precision unchanged, coverage and foothold-union IoU
        within 5e-4); with the default 30 the ``footholds eval`` quality
        metrics of the built-in recordings are unchanged. Beyond rounding,
        one difference: a strip exactly two margins wide erodes to a line on
        the lattice, so a piece it joins to a larger part is a part of its
        own there (dropped when under ``min_area_m2``), where the map-frame
        rounding may leave a ~1e-16 m wide sliver holding them together. 0
        puts every outline on the lattice; a number no outline reaches keeps
        the map-frame buffer everywhere.
    """

    margin_m: float = 0.05
    simplify_tolerance_cells: float = 0.5
    min_area_m2: float = 0.1
    max_plane_error_m: float = 0.025
    max_planes_per_region: int = 8
    lattice_margin_min_holes: int = 30

    def __post_init__(self) -> None:
        o = "RegionConfig"
        if self.lattice_margin_min_holes < 0:
            raise ConfigError(f"{o}.lattice_margin_min_holes must be >= 0")
        check_nonnegative(o, "margin_m", self.margin_m)
        check_range(o, "simplify_tolerance_cells", self.simplify_tolerance_cells, 0.0, 5.0)
        check_nonnegative(o, "min_area_m2", self.min_area_m2)
        check_positive(o, "max_plane_error_m", self.max_plane_error_m)
        if not 1 <= self.max_planes_per_region <= 64:
            raise ConfigError(f"{o}.max_planes_per_region must be in [1, 64]")


@dataclass(frozen=True, eq=False)
class Steppability:
    """Per-cell classification, all (H, W).

    Attributes
    ----------
    cos_inclination : float array
        Cosine of each local plane's inclination (the normal's z component).
    variance_m2 : float array
        Smallest eigenvalue of each window's covariance (squared plane RMS).
    normal_x_uv, normal_y_uv : float arrays
        First two components of the unit upward normal (see ``normal_uv``).
    inclination_rad, roughness_m : float arrays
        ``arccos(cos_inclination)`` and ``sqrt(variance_m2)``, computed on first use (the
        thresholds compare the cosine and the variance directly).
    normal_uv : (H, W, 3) float array
        Unit upward normal of each cell's local plane in index space: the
        first two components along the row and column axes (see
        :meth:`GridGeometry.matrix`), the third along z; stacked on first use.
    curvature_per_m : float array or None
        Positive part of the LoG (only with ``use_curvature``).
    jump : bool array
        Cells next to a height jump above ``max_step_m``.
    crease : bool array
        Cells whose normal differs from a neighbour's by more than
        ``max_normal_change_deg``.
    safe : bool array
        Steppable cells.
    """

    cos_inclination: np.ndarray
    variance_m2: np.ndarray
    normal_x_uv: np.ndarray
    normal_y_uv: np.ndarray
    curvature_per_m: np.ndarray | None
    jump: np.ndarray
    crease: np.ndarray
    safe: np.ndarray

    @functools.cached_property
    def inclination_rad(self) -> np.ndarray:
        """(H, W) inclination of each local plane, radians."""
        return np.arccos(np.clip(self.cos_inclination, 0.0, 1.0))

    @functools.cached_property
    def roughness_m(self) -> np.ndarray:
        """(H, W) RMS distance of each window's heights to its plane, metres."""
        return np.sqrt(self.variance_m2)

    @functools.cached_property
    def normal_uv(self) -> np.ndarray:
        """(H, W, 3) unit upward normals in index space (rows, columns, z)."""
        return np.stack([self.normal_x_uv, self.normal_y_uv, self.cos_inclination], axis=-1)


@dataclass(frozen=True, eq=False)
class PlanarRegion:
    """A steppable polygon with holes and its plane (map frame).

    Attributes
    ----------
    label : int
        Connected-component label in this frame.
    polygon : shapely Polygon
        Outline after simplification and the margin, xy metres.
    outline : shapely Polygon or MultiPolygon
        Exact outline of the planar part's cells (before the margin).
    normal : (3,) array
        Unit plane normal, ``normal[2] > 0``.
    offset : float
        ``normal . p = offset`` on the plane.
    rms_m : float
        RMS distance of the component's cells to the plane.
    n_cells : int
    """

    label: int
    polygon: Polygon
    outline: Polygon | MultiPolygon
    normal: np.ndarray
    offset: float
    rms_m: float
    n_cells: int

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Plane height at points ``xy`` (N, 2)."""
        xy = np.atleast_2d(xy)
        return (self.offset - xy @ self.normal[:2]) / self.normal[2]


def _window_moments(z: np.ndarray, k: int) -> tuple[np.ndarray, ...]:
    """Mean, E[du z], E[dv z], E[z^2] over a k x k window (in index units)."""
    r = k // 2
    off = np.arange(-r, r + 1, dtype=np.float64)
    ksum = 1.0 / (k * k)
    box = dict(ddepth=-1, ksize=(k, k), normalize=True, borderType=cv2.BORDER_REPLICATE)
    mean = cv2.boxFilter(z, **box)
    sq = cv2.boxFilter(z * z, **box)
    # filter2D computes correlation: out(i, j) = sum kern(a, b) z(i + a, j + b).
    ku = (np.repeat(off[:, None], k, axis=1) * ksum)
    kv = ku.T.copy()
    mu = cv2.filter2D(z, -1, ku, borderType=cv2.BORDER_REPLICATE)
    mv = cv2.filter2D(z, -1, kv, borderType=cv2.BORDER_REPLICATE)
    return mean, mu, mv, sq


def steppability(
    smoothed: np.ndarray,
    step_heights: np.ndarray,
    valid: np.ndarray,
    resolution_m: float,
    config: SteppabilityConfig | None = None,
    previous_safe: np.ndarray | None = None,
) -> Steppability:
    """Classify every cell as steppable or not.

    Parameters
    ----------
    smoothed : (H, W) array
        Heights after all filters (metres), dense.
    step_heights : (H, W) array
        Dense heights (metres) for the step (jump) test.
    valid : (H, W) bool
        Observed cells; unobserved cells are never safe.
    resolution_m : float
    config : SteppabilityConfig, optional
    previous_safe : (H, W) bool, optional
        The previous frame's safe mask expressed on this grid (see
        :func:`shift_mask`); used for hysteresis.

    Returns
    -------
    Steppability
    """
    cfg = config or SteppabilityConfig()
    z = np.asarray(smoothed, dtype=np.float64)
    if z.ndim != 2 or z.shape != np.shape(step_heights) or z.shape != np.shape(valid):
        raise ValueError("steppability: smoothed, step_heights and valid must share one (H, W) "
                         "shape")
    if not np.isfinite(z).all() or not np.isfinite(step_heights).all():
        raise ValueError("steppability: heights must be dense (fill unobserved cells first)")
    if not resolution_m > 0:
        raise ValueError(f"steppability: resolution_m must be > 0, got {resolution_m}")
    k = cfg.window_cells
    ref = float(np.mean(z))
    zc = z - ref
    mean, mu, mv, sq = _window_moments(zc, k)
    res = float(resolution_m)
    # Covariance of (u, v, z) over a full window: diag(s, s) in xy, u and v in metres.
    s = res * res * (k * k - 1) / 12.0
    # Per cell in one compiled pass: the closed-form eigenpair (see the module docstring)
    # and the upward unit normal -(a, b, lam - s) / |.|, whose z is cos(inclination).
    a, b, lam, nz, nx, ny, cos_incl = _k_local_planes(mean, mu, mv, sq, res, s)

    curv = None
    relax = 1.0
    prev = None
    if previous_safe is not None and cfg.hysteresis > 0:
        prev = np.asarray(previous_safe, dtype=bool)
        if prev.shape != z.shape:
            raise ValueError(f"steppability: previous_safe shape {prev.shape} != {z.shape}")
        relax = 1.0 + cfg.hysteresis

    def passes(factor: float) -> np.ndarray:
        # incl <= limit and rms <= limit, as cos(incl) >= cos(limit) and variance <= limit^2.
        cos_lim = math.cos(math.radians(min(cfg.max_inclination_deg * factor, 89.9)))
        ok = (cos_incl >= cos_lim) & (lam <= (cfg.max_roughness_m * factor) ** 2)
        if curv is not None:
            ok &= curv <= cfg.max_curvature_per_m * factor
        return ok

    if cfg.use_curvature:
        sig = cfg.curvature_sigma_m / res
        g = cv2.GaussianBlur(zc, (0, 0), sig, borderType=cv2.BORDER_REPLICATE)
        lap = cv2.Laplacian(g, cv2.CV_64F, ksize=1, borderType=cv2.BORDER_REPLICATE) / (res * res)
        curv = np.maximum(lap, 0.0)
    safe = passes(1.0)
    strict = safe
    if prev is not None:
        strict = safe.copy()
        safe |= prev & passes(relax)

    # Both cells of a 4-neighbour pair across a jump (> max_step_m) or a crease (normals
    # more than max_normal_change_deg apart); either test off at 0.
    jump, crease = _k_jump_crease(
        np.ascontiguousarray(step_heights, dtype=np.float64), nx, ny, cos_incl,
        float(cfg.max_step_m), math.cos(math.radians(cfg.max_normal_change_deg)),
        cfg.max_step_m > 0, cfg.max_normal_change_deg > 0)
    safe &= ~(jump | crease)
    safe &= np.asarray(valid, dtype=bool)
    if cfg.edge_recovery_cells > 0:
        # Height change per cell of each local plane: -n_uv / n_z = (a, b) / nz.
        inv_z = np.divide(res, nz, out=np.zeros_like(nz), where=nz > 0)
        # Only cells that pass the strict thresholds lend their plane: grown from the
        # hysteresis cells, the mask would creep over a slope frame after frame.
        ok = np.asarray(valid, dtype=bool)
        src = safe if prev is None else strict & ~(jump | crease) & ok
        safe = safe | recover_edge_cells(src, zc, mean, a * inv_z, b * inv_z,
                                         np.asarray(step_heights, np.float64), ok & ~safe,
                                         cfg.edge_recovery_cells, cfg.edge_recovery_tolerance_m,
                                         cfg.max_step_m)
    if cfg.opening_cells >= 2:
        kern = np.ones((cfg.opening_cells, cfg.opening_cells), np.uint8)
        safe = cv2.morphologyEx(safe.astype(np.uint8), cv2.MORPH_OPEN, kern).astype(bool)
    return Steppability(cos_incl, lam, nx, ny, curv, jump, crease, safe)


@numba.njit(cache=True)
def _k_local_planes(mean: np.ndarray, mu: np.ndarray, mv: np.ndarray, sq: np.ndarray,
                    res: float, s: float):
    """Window plane of every cell from its moments (all (H, W)), compiled.

    ``a, b`` (the z-u and z-v covariances), the smallest eigenvalue ``lam``,
    ``nz = s - lam`` and the upward unit normal (nx, ny, cos_incl), each cell
    by the formulas and in the order of the whole-map NumPy expressions of
    rounds 1-4 (``np.maximum``'s choice of the first argument at equality
    included), so the same doubles.
    """
    h, w = mean.shape
    a = np.empty((h, w))
    b = np.empty((h, w))
    lam = np.empty((h, w))
    nz = np.empty((h, w))
    nx = np.empty((h, w))
    ny = np.empty((h, w))
    cz = np.empty((h, w))
    for i in range(h):
        for j in range(w):
            ai = mu[i, j] * res
            bi = mv[i, j] * res
            c = sq[i, j] - mean[i, j] * mean[i, j]
            if not (c >= 0.0 or math.isnan(c)):
                c = 0.0
            half = 0.5 * (s + c)
            aa = ai * ai
            bb = bi * bi
            t = (c - s) * 0.5
            t = t * t
            t += aa
            t += bb
            li = half - math.sqrt(t)
            if not (li >= 0.0 or math.isnan(li)):
                li = 0.0
            zi = s - li
            nrm = math.sqrt((aa + bb) + zi * zi)
            inv_n = 1.0 / nrm if nrm > 0 else 0.0
            a[i, j] = ai
            b[i, j] = bi
            lam[i, j] = li
            nz[i, j] = zi
            nx[i, j] = -ai * inv_n
            ny[i, j] = -bi * inv_n
            cz[i, j] = zi * inv_n
    return a, b, lam, nz, nx, ny, cz


@numba.njit(cache=True)
def _k_jump_crease(d: np.ndarray, nx: np.ndarray, ny: np.ndarray, nzz: np.ndarray,
                   max_step_m: float, cos_lim: float, test_jump: bool, test_crease: bool
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Cells of 4-neighbour pairs with ``|d - d'| > max_step_m`` (jump) or normals whose dot
    product is below ``cos_lim`` (crease); (H, W) bool each."""
    h, w = d.shape
    jump = np.zeros((h, w), dtype=np.bool_)
    crease = np.zeros((h, w), dtype=np.bool_)
    for i in range(h):
        for j in range(w):
            for di, dj in ((1, 0), (0, 1)):
                i2 = i + di
                j2 = j + dj
                if i2 >= h or j2 >= w:
                    continue
                if test_jump and abs(d[i2, j2] - d[i, j]) > max_step_m:
                    jump[i, j] = True
                    jump[i2, j2] = True
                if test_crease and (nx[i2, j2] * nx[i, j] + ny[i2, j2] * ny[i, j]
                                    + nzz[i2, j2] * nzz[i, j]) < cos_lim:
                    crease[i, j] = True
                    crease[i2, j2] = True
    return jump, crease


def recover_edge_cells(
    safe: np.ndarray,
    heights: np.ndarray,
    plane_height: np.ndarray,
    slope_u: np.ndarray,
    slope_v: np.ndarray,
    step_heights: np.ndarray,
    valid: np.ndarray,
    rings: int,
    tolerance_m: float,
    max_step_m: float,
) -> np.ndarray:
    """Give back unsafe cells that lie on the plane of an adjacent safe cell.

    A cell whose classification window straddles a riser or a stone edge
    fails the roughness test although its own surface is the tread's. Per
    ring, an observed unsafe cell with a safe 4-neighbour ``n`` becomes safe
    when its height is within ``tolerance_m`` of ``n``'s local plane
    extrapolated to its centre (the neighbour with the smallest such error
    gives it its plane, so later rings extend the same plane, not the
    straddling window's). A cell over the edge (its height on the other
    side) differs from that plane by the step and stays unsafe. The step
    test still holds afterwards: a recovered cell whose ``step_heights``
    differ by more than ``max_step_m`` from a safe 4-neighbour is dropped,
    and of two recovered neighbours across such a jump the lower one, so no
    two 4-adjacent safe cells straddle a step.

    Parameters
    ----------
    safe : (H, W) bool
        Safe mask from the window tests.
    heights : (H, W) float
        Heights the planes are fitted to (metres, any common offset).
    plane_height : (H, W) float
        Height of each cell's local plane at its centre (same offset).
    slope_u, slope_v : (H, W) float
        Height change of each cell's local plane per cell along rows and along columns
        (metres).
    step_heights : (H, W) float
        Heights of the step test (metres).
    valid : (H, W) bool
        Cells that may be recovered (observed and not yet safe).
    rings : int
        Rings grown at most.
    tolerance_m, max_step_m : float
        Plane tolerance; step limit (0 = no step test).

    Returns
    -------
    (H, W) bool
        ``safe`` with the recovered cells set.
    """
    return _k_recover_edge_cells(
        np.ascontiguousarray(safe, dtype=np.bool_),
        np.ascontiguousarray(heights, dtype=np.float64),
        np.ascontiguousarray(plane_height, dtype=np.float64),
        np.ascontiguousarray(slope_u, dtype=np.float64),
        np.ascontiguousarray(slope_v, dtype=np.float64),
        np.ascontiguousarray(step_heights, dtype=np.float64),
        np.ascontiguousarray(valid, dtype=np.bool_),
        int(rings), float(tolerance_m), float(max_step_m))


# The four neighbours (di, dj) in the order of the four-row formulation of rounds 1-4
# (np.argmin's order): of equal errors the first neighbour's plane is kept.
_DIRS = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]], dtype=np.int64)
_DIRS.setflags(write=False)


@numba.njit(cache=True)
def _k_recover_edge_cells(safe: np.ndarray, z: np.ndarray, plane_height: np.ndarray,
                          slope_u: np.ndarray, slope_v: np.ndarray, step_h: np.ndarray,
                          valid: np.ndarray, rings: int, tolerance_m: float,
                          max_step_m: float) -> np.ndarray:
    """:func:`recover_edge_cells`, compiled: per ring, every cell in one pass.

    The arithmetic per (cell, neighbour) pair is the interpreted version's
    (``pred = pz - su * di - sv * dj``, ``err = |z - pred|``, a strictly
    smaller error replaces), so the mask and the inherited planes are the same
    bit for bit; the whole-map boolean passes of that version become loops.
    """
    h, w = safe.shape
    out = safe.copy()
    free = np.empty((h, w), dtype=np.bool_)
    pz = plane_height.copy()
    su = slope_u.copy()
    sv = slope_v.copy()
    for i in range(h):
        for j in range(w):
            free[i, j] = valid[i, j] and not safe[i, j]
    b_pred = np.empty((h, w))
    b_su = np.empty((h, w))
    b_sv = np.empty((h, w))
    cand = np.zeros((h, w), dtype=np.bool_)
    keep = np.zeros((h, w), dtype=np.bool_)
    cells = np.empty(h * w, dtype=np.int64)
    for _ in range(rings):
        # The ring: free cells with a safe 4-neighbour, and each one's best neighbour plane.
        nc = 0
        for i in range(h):
            for j in range(w):
                if not free[i, j]:
                    continue
                bi = np.inf
                found = False
                for d in range(4):
                    di = _DIRS[d, 0]
                    dj = _DIRS[d, 1]
                    ni = i + di
                    nj = j + dj
                    if ni < 0 or ni >= h or nj < 0 or nj >= w or not out[ni, nj]:
                        continue
                    found = True
                    n_su = su[ni, nj]
                    n_sv = sv[ni, nj]
                    pred = pz[ni, nj] - n_su * float(di) - n_sv * float(dj)
                    err = abs(z[i, j] - pred)
                    if err < bi:
                        bi = err
                        b_pred[i, j] = pred
                        b_su[i, j] = n_su
                        b_sv[i, j] = n_sv
                if found and bi <= tolerance_m:
                    cand[i, j] = True
                    cells[nc] = i * w + j
                    nc += 1
        if nc == 0:
            break
        # Across a jump: never next to a safe cell; of two candidates the lower goes.
        for c in range(nc):
            i = cells[c] // w
            j = cells[c] % w
            ok = True
            if max_step_m > 0:
                d0 = step_h[i, j]
                for d in range(4):
                    ni = i + _DIRS[d, 0]
                    nj = j + _DIRS[d, 1]
                    if ni < 0 or ni >= h or nj < 0 or nj >= w:
                        continue
                    dn = step_h[ni, nj]
                    if abs(dn - d0) > max_step_m and (out[ni, nj] or (cand[ni, nj]
                                                                      and d0 < dn)):
                        ok = False
                        break
            keep[i, j] = ok
        for c in range(nc):
            i = cells[c] // w
            j = cells[c] % w
            cand[i, j] = keep[i, j]
        # A recovered cell with a single safe 4-neighbour is a one-cell tooth: it adds
        # outline vertices and, one cell wide, no foothold area after the margin.
        for c in range(nc):
            i = cells[c] // w
            j = cells[c] % w
            if not cand[i, j]:
                continue
            held = 0
            for d in range(4):
                ni = i + _DIRS[d, 0]
                nj = j + _DIRS[d, 1]
                if 0 <= ni < h and 0 <= nj < w and (out[ni, nj] or cand[ni, nj]):
                    held += 1
            keep[i, j] = held >= 2
        m = 0
        for c in range(nc):
            i = cells[c] // w
            j = cells[c] % w
            if cand[i, j] and keep[i, j]:
                cells[m] = cells[c]
                m += 1
        for c in range(nc):
            i = cells[c] // w
            j = cells[c] % w
            cand[i, j] = False
            keep[i, j] = False
        if m == 0:
            break
        for c in range(m):
            i = cells[c] // w
            j = cells[c] % w
            out[i, j] = True
            free[i, j] = False
            pz[i, j] = b_pred[i, j]
            su[i, j] = b_su[i, j]
            sv[i, j] = b_sv[i, j]
    return out


def shift_mask(mask: np.ndarray, di: int, dj: int) -> np.ndarray:
    """Shift a (H, W) bool mask by whole cells: ``out[i + di, j + dj] = mask[i, j]``.

    Use it to express the previous frame's safe mask on a recentred grid;
    cells shifted in from outside are False.
    """
    m = np.asarray(mask, dtype=bool)
    out = np.zeros_like(m)
    h, w = m.shape
    si = slice(max(0, -di), min(h, h - di))
    sj = slice(max(0, -dj), min(w, w - dj))
    ti = slice(max(0, di), min(h, h + di))
    tj = slice(max(0, dj), min(w, w + dj))
    if si.start < si.stop and sj.start < sj.stop:
        out[ti, tj] = m[si, sj]
    return out


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """PCA plane of points (N, 3): unit normal (z > 0), offset, RMS distance.

    Raises
    ------
    ValueError
        With fewer than 3 points or non-finite values.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 3 or not np.isfinite(p).all():
        raise ValueError("fit_plane: need (N>=3, 3) finite points")
    return _fit_plane(p)


def _fit_plane(p: np.ndarray) -> tuple[np.ndarray, float, float]:
    """:func:`fit_plane` of (N >= 3, 3) finite float64 points, without the checks."""
    c = p.mean(axis=0)
    q = p - c
    w, v = np.linalg.eigh(q.T @ q / p.shape[0])
    n = v[:, 0]
    if n[2] < 0:
        n = -n
    return n, float(n @ c), float(math.sqrt(max(w[0], 0.0)))


def _lattice_ring(cnt: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """Exact axis-aligned ring (m, 2) of lattice (row, col) corners from an OpenCV contour.

    OpenCV traces 8-connected borders, so at every concave corner of the
    object it steps diagonally and cuts the corner (and a hole's border cuts
    each corner of the hole). On the dilated lattice all true boundaries are
    axis-aligned, so each diagonal step is replaced by the two axis steps
    through the skipped corner (the one of the two candidates inside the
    object); then straight runs are merged.
    """
    p = cnt[:, 0, 1].astype(np.int64)
    q = cnt[:, 0, 0].astype(np.int64)
    dp = _nxt(p) - p
    dq = _nxt(q) - q
    diag = (dp != 0) & (dq != 0)
    if diag.any():
        k = np.flatnonzero(diag)
        first = lat[p[k] + dp[k], q[k]] > 0
        ins_p = np.where(first, p[k] + dp[k], p[k])
        ins_q = np.where(first, q[k], q[k] + dq[k])
        p = np.insert(p, k + 1, ins_p)
        q = np.insert(q, k + 1, ins_q)
    dp = _nxt(p) - p
    dq = _nxt(q) - q
    turn = dp * _prv(dq) - dq * _prv(dp)
    keep = turn != 0
    return np.column_stack([p[keep], q[keep]]).astype(np.float64)


def _lattice_ring_list(cnt: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """:func:`_lattice_ring` on Python ints, for the few corners of a compressed contour.

    With ``CHAIN_APPROX_SIMPLE`` a contour keeps only the ends of its
    straight runs (a tread's ring: about 10 points instead of several
    hundred), and every diagonal step is still a single lattice step (all
    edges of the dilated lattice are at least 2 steps long), so the same
    corner fix applies; at this size a loop beats a dozen NumPy calls.
    """
    pts = cnt.reshape(-1, 2).tolist()
    n = len(pts)
    ps: list[int] = []
    qs: list[int] = []
    for k in range(n):
        q, p = pts[k]
        q1, p1 = pts[k + 1 if k + 1 < n else 0]
        ps.append(p)
        qs.append(q)
        dp = p1 - p
        dq = q1 - q
        if dp != 0 and dq != 0:
            if lat[p + dp, q] > 0:
                ps.append(p + dp)
                qs.append(q)
            else:
                ps.append(p)
                qs.append(q + dq)
    m = len(ps)
    out: list[tuple[int, int]] = []
    for k in range(m):
        k1 = k + 1 if k + 1 < m else 0
        if ((ps[k1] - ps[k]) * (qs[k] - qs[k - 1]) - (qs[k1] - qs[k]) * (ps[k] - ps[k - 1])) != 0:
            out.append((ps[k], qs[k]))
    return np.array(out, dtype=np.float64).reshape(-1, 2)


def _break_diagonal_contacts(mask: np.ndarray) -> np.ndarray:
    """Drop cells so that no two cells of ``mask`` (h, w) bool touch only at a corner.

    Two cells touching only diagonally make the traced outline pass twice
    through their shared corner: an invalid (self-touching) ring, which GEOS
    repairs slowly (``make_valid`` took 40-70 ms on a porous 9000-cell
    component of a terrain.png crop). Of each such pair the cell with fewer
    4-neighbours in the mask is dropped, until no pair is left. Dropping
    cells only shrinks the outline, so the margin guarantee holds; neither
    cell of a pair is a core cell (each has an unsafe 4-neighbour), and the
    pairs occur on ragged fringes, not along clean tread edges.
    """
    t = np.asarray(mask, dtype=bool)
    # Every pass that finds a contact drops at least one cell, so this ends (and ends
    # contact-free, which _component_outline's contact_free relies on).
    while True:
        a, b, c, d = t[:-1, :-1], t[:-1, 1:], t[1:, :-1], t[1:, 1:]
        main = a & d & ~b & ~c
        anti = b & c & ~a & ~d
        if not (main.any() or anti.any()):
            return t
        t = t.copy()
        nb = np.zeros(t.shape, np.int8)
        nb[1:] += t[:-1]
        nb[:-1] += t[1:]
        nb[:, 1:] += t[:, :-1]
        nb[:, :-1] += t[:, 1:]
        i, j = np.nonzero(main)
        drop_a = nb[i, j] <= nb[i + 1, j + 1]
        t[np.where(drop_a, i, i + 1), np.where(drop_a, j, j + 1)] = False
        i, j = np.nonzero(anti)
        still = t[i, j + 1] & t[i + 1, j]  # not already broken by a dropped cell
        i, j = i[still], j[still]
        drop_b = nb[i, j + 1] <= nb[i + 1, j]
        t[np.where(drop_b, i, i + 1), np.where(drop_b, j + 1, j)] = False


def _lattice_rings(contours: tuple, lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_lattice_ring` of every contour at once.

    Returns the concatenated (m, 2) lattice corners and the (m,) index of the
    contour each belongs to (non-decreasing). The diagonal fix and the run
    merge are applied per ring (the ring's successor of its last point is its
    first), in a handful of whole-array operations instead of a few per
    contour (terrain.png crops have components with hundreds of holes).
    """
    sizes = np.fromiter((c.shape[0] for c in contours), dtype=np.int64, count=len(contours))
    pts = np.concatenate(contours).reshape(-1, 2).astype(np.int64)
    p, q = pts[:, 1], pts[:, 0]
    rid = np.repeat(np.arange(sizes.size), sizes)

    def neighbours(rid: np.ndarray, n_rings: int) -> tuple[np.ndarray, np.ndarray]:
        cnt = np.bincount(rid, minlength=n_rings)
        first = np.concatenate(([0], np.cumsum(cnt)[:-1]))
        last = first + cnt - 1
        idx = np.arange(rid.size)
        nxt = idx + 1
        prv = idx - 1
        ok = cnt > 0
        nxt[last[ok]] = first[ok]
        prv[first[ok]] = last[ok]
        return nxt, prv

    nxt, _ = neighbours(rid, sizes.size)
    dp = p[nxt] - p
    dq = q[nxt] - q
    k = np.flatnonzero((dp != 0) & (dq != 0))
    if k.size:
        first_in = lat[p[k] + dp[k], q[k]] > 0
        ins_p = np.where(first_in, p[k] + dp[k], p[k])
        ins_q = np.where(first_in, q[k], q[k] + dq[k])
        # Point k + 1 goes right after point k (np.insert, without its overhead).
        m = p.size + k.size
        at = k + 1 + np.arange(k.size)
        orig = np.ones(m, dtype=bool)
        orig[at] = False
        p2 = np.empty(m, np.int64)
        q2 = np.empty(m, np.int64)
        r2 = np.empty(m, np.int64)
        p2[orig], q2[orig], r2[orig] = p, q, rid
        p2[at], q2[at], r2[at] = ins_p, ins_q, rid[k]
        p, q, rid = p2, q2, r2
        nxt, prv = neighbours(rid, sizes.size)
    else:
        _, prv = neighbours(rid, sizes.size)
    dp = p[nxt] - p
    dq = q[nxt] - q
    keep = dp * dq[prv] - dq * dp[prv] != 0
    return np.column_stack([p[keep], q[keep]]).astype(np.float64), rid[keep]


@numba.njit(cache=True)
def _k_single_ring(comp: np.ndarray) -> tuple[np.ndarray, bool]:
    """Corners of the boundary of a cell set (h, w) bool as lattice (row, col) points.

    Cell (i, j) spans the corners (i, j)..(i + 1, j + 1); corner (r, c) is
    lattice point (2 r + 1, 2 c + 1), the numbering of :func:`_component_outline`.
    The walk starts at the top-left corner of the first cell in raster order and
    goes down its left edge with the cells on its right-hand side (in (row,
    col)), turning at every corner: the start and direction of OpenCV's outer
    border trace on the dilated lattice, so the same ring as
    :func:`_lattice_ring_list` gives. Returns (ring (m, 2), True) when that ring
    is the set's whole boundary (one 4-connected set without holes: the walk
    covers every boundary edge; the set must have no corner-only contacts),
    else (empty, False).
    """
    h, w = comp.shape
    edges = 0
    i0 = -1
    j0 = -1
    for i in range(h):
        for j in range(w):
            if not comp[i, j]:
                continue
            if i0 < 0:
                i0 = i
                j0 = j
            edges += 4
            if i > 0 and comp[i - 1, j]:
                edges -= 1
            if i + 1 < h and comp[i + 1, j]:
                edges -= 1
            if j > 0 and comp[i, j - 1]:
                edges -= 1
            if j + 1 < w and comp[i, j + 1]:
                edges -= 1
    empty = np.zeros((0, 2))
    if i0 < 0:
        return empty, False
    out = np.empty((edges + 1, 2))
    m = 0
    r = i0
    c = j0
    # Arriving at the start along the top edge of its cell, moving left.
    dr = 0
    dc = -1
    steps = 0
    while True:
        # The two cells ahead of corner (r, c) in direction (dr, dc): on the inside
        # (sr, sc) = (-dc, dr) and on the outside.
        sr = -dc
        sc = dr
        ai = r + (dr + sr - 1) // 2
        aj = c + (dc + sc - 1) // 2
        bi = r + (dr - sr - 1) // 2
        bj = c + (dc - sc - 1) // 2
        a_in = 0 <= ai < h and 0 <= aj < w and comp[ai, aj]
        b_in = 0 <= bi < h and 0 <= bj < w and comp[bi, bj]
        if b_in:
            ndr = -sr  # turn to the outside
            ndc = -sc
        elif a_in:
            ndr = dr
            ndc = dc
        else:
            ndr = sr  # turn to the inside
            ndc = sc
        if ndr != dr or ndc != dc:
            out[m, 0] = 2.0 * r + 1.0
            out[m, 1] = 2.0 * c + 1.0
            m += 1
        dr = ndr
        dc = ndc
        r += dr
        c += dc
        steps += 1
        if r == i0 and c == j0:
            break
        if steps > edges:
            return empty, False
    if steps != edges:
        return empty, False
    return out[:m], True


def _component_outline(
    comp: np.ndarray, i0: int, j0: int, geometry: GridGeometry, contact_free: bool = False
) -> Polygon | MultiPolygon | None:
    """Exact union of a component's cell squares as shapely geometry (map frame).

    ``comp`` is the component's (h, w) bool crop whose cell (0, 0) is grid
    cell (i0, j0). Cells are put on a lattice of half cells (cell centres at
    even indices from 2, corners at odd ones) and dilated by one lattice
    step, so each cell becomes its closed square and every boundary runs
    along cell edges (see :func:`_lattice_ring`; all rings are converted at
    once by :func:`_lattice_rings`). ``contact_free=True`` states that no two
    cells of ``comp`` touch only at a corner (as after
    :func:`_break_diagonal_contacts`): a single traced ring then has no
    pinch point and is simple, so its validity test is skipped.
    """
    if contact_free:
        # One 4-connected set without holes (the usual tread): its ring by a compiled
        # corner walk, the ring OpenCV's trace gives below (tested), without the lattice.
        pq, single = _k_single_ring(np.ascontiguousarray(comp, dtype=np.bool_))
        if single:
            ij = np.empty_like(pq)
            ij[:, 0] = i0 + (pq[:, 0] - 2.0) * 0.5
            ij[:, 1] = j0 + (pq[:, 1] - 2.0) * 0.5
            return shapely.polygons(geometry.index_to_xy(ij))
    h, w = comp.shape
    lat = np.zeros((2 * h + 3, 2 * w + 3), np.uint8)
    lat[2:-1:2, 2:-1:2] = comp
    lat = cv2.dilate(lat, np.ones((3, 3), np.uint8))
    # Compressed contours (run ends only): the corner fix holds for them (see
    # _lattice_ring_list) and gives the same rings as the full pixel chains.
    contours, hier = cv2.findContours(lat, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if hier is None:
        return None
    hier = hier[0]
    if len(contours) == 1:
        # One ring: a loop over its few corners, no ring bookkeeping.
        pq = _lattice_ring_list(contours[0], lat)
        if pq.shape[0] < 3:
            return None
        ij = np.empty_like(pq)
        ij[:, 0] = i0 + (pq[:, 0] - 2.0) * 0.5
        ij[:, 1] = j0 + (pq[:, 1] - 2.0) * 0.5
        poly = shapely.polygons(geometry.index_to_xy(ij))
        return poly if contact_free or poly.is_valid else shapely.make_valid(poly)
    pq, rid = _lattice_rings(contours, lat)
    # Lattice (row p, col q) -> continuous grid index i = i0 + (p - 2) / 2.
    ij = np.empty_like(pq)
    ij[:, 0] = i0 + (pq[:, 0] - 2.0) * 0.5
    ij[:, 1] = j0 + (pq[:, 1] - 2.0) * 0.5
    xy = geometry.index_to_xy(ij)
    n_rings = len(contours)
    count = np.bincount(rid, minlength=n_rings)
    usable = count >= 3
    # Rings in polygon order: each shell followed by its holes.
    order: list[int] = []
    owner: list[int] = []
    parent = hier[:, 3].tolist()
    child_of = hier[:, 2].tolist()
    sibling = hier[:, 0].tolist()
    usable_l = usable.tolist()
    n_poly = 0
    for idx in range(n_rings):
        if parent[idx] != -1 or not usable_l[idx]:
            continue
        order.append(idx)
        owner.append(n_poly)
        child = child_of[idx]
        while child != -1:
            if usable_l[child]:
                order.append(child)
                owner.append(n_poly)
            child = sibling[child]
        n_poly += 1
    if not n_poly:
        return None
    keep = usable[rid]
    rings = shapely.linearrings(xy[keep], indices=rid[keep])
    # linearrings numbers its output by the distinct indices in increasing order.
    slot = np.cumsum(usable) - 1
    polys = shapely.polygons(rings[slot[np.asarray(order)]], indices=np.asarray(owner))
    geom: Polygon | MultiPolygon = polys[0] if n_poly == 1 else MultiPolygon(list(polys))
    if not geom.is_valid:
        geom = shapely.make_valid(geom)
    return geom


#: Largest distance (in cells) of a simplified outline vertex from the half-cell lattice
#: for the lattice buffer of :func:`_margin_buffer` (vertices are cell corners: the
#: distance is the rounding of index_to_xy, ~1e-14).
_LATTICE_TOL_CELLS = 1e-6


def _margin_buffer(simple: np.ndarray, erode_m: float, geometry: GridGeometry,
                   min_holes: int = 0) -> np.ndarray:
    """Mitred inward buffer of simplified outlines by ``erode_m``, computed in cell units.

    Every vertex of a traced and simplified outline is a cell corner (the
    tracing puts vertices on corners and the simplification only drops
    vertices), so in the frame ``u = (xy - origin) / res`` (a translation and
    a positive scaling of the map frame, for any signed-permutation axes) the
    vertices are exact half-integers once the rounding of
    :meth:`GridGeometry.index_to_xy` is removed. GEOS buffers that exact input
    by ``erode_m / res`` with the same mitred joins; mapped back, the result is
    the map-frame buffer up to coordinate rounding (symmetric difference
    ~1e-12 m^2, tested). The map-frame buffer of such outlines often hits
    GEOS's noding-failure fallback (offset edges of rings a whole number of
    cells apart nearly coincide after rounding; GEOS then buffers again with
    snap rounding), which on the stairs' largest region costs ~9 ms instead of
    ~3 ms; on the exact lattice the coincidences are exact (no fallback on the
    stairs' largest regions, ``footholds bench mapping`` recordings). The
    rounding differs from the map-frame buffer's, so vertices that the
    map-frame rounding kept ~1e-14 apart can merge (the polygon's vertex list
    can be shorter), and a strip exactly two margins wide erodes to a line,
    not to a sliver of ~1e-16 m that may join two parts. So only outlines
    with at least ``min_holes`` holes take the lattice path
    (:attr:`RegionConfig.lattice_margin_min_holes`); the others are buffered
    in the map frame exactly as before, and so are all of them if a vertex is
    off the lattice (not expected).

    Parameters
    ----------
    simple : (n,) object array of Polygon
        Simplified outlines in the map frame.
    erode_m : float
        Inward distance (m), > 0.
    geometry : GridGeometry
        The grid the outlines were traced on.
    min_holes : int
        Outlines with fewer holes are buffered in the map frame.

    Returns
    -------
    (n,) object array of (Multi)Polygon
        The shrunk outlines in the map frame.
    """
    org = np.asarray(geometry.origin_xy, dtype=np.float64)
    res = geometry.resolution_m
    off_lattice = False

    def to_cells(xy: np.ndarray) -> np.ndarray:
        nonlocal off_lattice
        u = (xy - org) / res
        q = np.round(2.0 * u) * 0.5
        if q.size and np.abs(u - q).max() > _LATTICE_TOL_CELLS:
            off_lattice = True
        return q

    out = np.empty(simple.shape, dtype=object)
    holes = shapely.get_num_interior_rings(simple)
    many = holes >= min_holes
    if many.any():
        lattice = shapely.transform(simple[many], to_cells)
        if not off_lattice:
            shrunk = shapely.buffer(lattice, -erode_m / res, join_style="mitre", mitre_limit=2.0)
            out[many] = shapely.transform(shrunk, lambda u: org + res * u)
        else:
            many[:] = False
    if not many.all():
        out[~many] = shapely.buffer(simple[~many], -erode_m, join_style="mitre", mitre_limit=2.0)
    return out


def _polygons_of(geom: object) -> list[Polygon]:
    if isinstance(geom, Polygon):
        return [] if geom.is_empty else [geom]
    out: list[Polygon] = []
    for g in getattr(geom, "geoms", []):
        out.extend(_polygons_of(g))
    return out


def _core_cells(
    mask: np.ndarray, margin_cells: float, reach_cells: float, min_cells: int = 0
) -> tuple[np.ndarray, np.ndarray] | tuple[None, None]:
    """Cells that can hold a point of a margin polygon, and the cells that shape those polygons.

    A point ``x`` of a region's polygon is at least the margin ``r`` (in
    cells) from every cell outside the region. When ``r > 1`` the four
    edge-neighbours of the cell holding ``x`` are within one cell of ``x``,
    so that cell and its 4-neighbours are all in the region: ``x`` lies in
    a *core* cell (the mask eroded by a 3x3 cross). The outline only shapes
    the polygons within ``reach`` of their points (margin plus twice the
    simplification tolerance): cells farther than that from every core cell
    (cell squares at offset (di, dj) are ``hypot(max(|di| - 1, 0),
    max(|dj| - 1, 0))`` apart) can be dropped before tracing. On rough
    terrain this removes the porous fringe of safe cells whose outline has
    thousands of vertices (``footholds bench decomposition``, terrain.png
    crops) without moving any polygon by more than the simplification.

    Parameters
    ----------
    mask : (H, W) uint8
        Safe cells (1).
    margin_cells, reach_cells : float
        Margin and reach in cells.
    min_cells : int
        Core cells count only in 4-connected sets of at least this many
        (a polygon of the minimum area covers at least that many cells).

    Returns
    -------
    core, near : (H, W) uint8 arrays, or (None, None) when ``margin_cells <= 1``
        (the core argument needs the margin to exceed one cell).
    """
    if not margin_cells > 1.0 + 1e-9:
        return None, None
    cross = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)
    core = cv2.erode(mask, cross, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    if min_cells > 1:
        # One polygon (connected interior) lies in one 4-connected set of core
        # cells, so sets smaller than the area filter hold no surviving polygon.
        n, lab, st, _ = cv2.connectedComponentsWithStats(core, connectivity=4)
        small = st[:, cv2.CC_STAT_AREA] < min_cells
        small[0] = True
        core = (~small).view(np.uint8).take(lab)
    k = int(math.ceil(reach_cells)) + 1
    off = np.maximum(np.abs(np.arange(-k, k + 1)) - 1, 0).astype(np.float64)
    kern = ((off[:, None] ** 2 + off[None, :] ** 2) < reach_cells ** 2).astype(np.uint8)
    near = cv2.dilate(core, kern, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return core, near


class RegionCache:
    """Outlines and margin polygons of the previous frame's traced cell sets, for reuse.

    A region's polygons are a function of the exact cell set traced (its
    crop, position and the grid geometry) and of the region configuration
    alone, so a set that reappears unchanged gets the same polygons without
    tracing, simplifying and buffering it again (identical output, tested).
    Entries live one frame: those not seen in a frame are dropped at the
    next. A change of grid geometry or configuration clears the cache.
    :class:`~mapping_service.terrain_segmentation.TerrainSegmenter` keeps
    one and also stores each polygon's decomposition here (``decomposed``).

    Attributes
    ----------
    hits, misses : int
        Traced sets found / not found since the last :meth:`clear`.
    """

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        """Forget every entry and the counters."""
        self.hits = 0
        self.misses = 0
        self._key: tuple | None = None
        self._prev: dict[tuple, tuple] = {}
        self._cur: dict[tuple, tuple] = {}
        self._dec_prev: dict[int, tuple] = {}
        self._dec_cur: dict[int, tuple] = {}

    def begin_frame(self, geometry: GridGeometry, config: object) -> None:
        """Start a frame on ``geometry`` with ``config`` (any hashable configuration)."""
        key = (geometry.shape, geometry.resolution_m, tuple(geometry.origin_xy),
               tuple(geometry.row_axis), tuple(geometry.col_axis), config)
        if key != self._key:
            self._prev, self._cur, self._dec_prev, self._dec_cur = {}, {}, {}, {}
            self._key = key
        self._prev, self._cur = self._cur, {}
        self._dec_prev, self._dec_cur = self._dec_cur, {}

    @staticmethod
    def key(trace: np.ndarray, i0: int, j0: int) -> tuple:
        """Key of a traced cell set: its crop (bits), shape and grid position."""
        return (i0, j0, trace.shape, np.packbits(trace).tobytes())

    def get(self, key: tuple) -> tuple | None:
        """The (outline, polygons) stored under ``key`` in this or the previous frame."""
        hit = self._cur.get(key)
        if hit is None:
            hit = self._prev.get(key)
        if hit is None:
            self.misses += 1
            return None
        self.hits += 1
        self._cur[key] = hit
        return hit

    def put(self, key: tuple, value: tuple) -> None:
        """Store (outline, polygons) for this frame."""
        self._cur[key] = value

    def get_decomposed(self, poly: Polygon) -> object | None:
        """The decomposition stored for this very polygon object, or None."""
        hit = self._dec_cur.get(id(poly)) or self._dec_prev.get(id(poly))
        if hit is None or hit[0] is not poly:
            return None
        self._dec_cur[id(poly)] = hit
        return hit[1]

    def put_decomposed(self, poly: Polygon, value: object) -> None:
        """Store a polygon's decomposition (the polygon is kept alive with it)."""
        self._dec_cur[id(poly)] = (poly, value)


@dataclass(frozen=True, eq=False)
class Regions:
    """Output of :func:`extract_regions`.

    Attributes
    ----------
    labels : (H, W) int32
        Component label per cell (0 = not safe).
    regions : list of PlanarRegion
    """

    labels: np.ndarray
    regions: list[PlanarRegion] = field(default_factory=list)


@functools.lru_cache(maxsize=8)
def _centred_cells_of(key: tuple) -> tuple[np.ndarray, np.ndarray, float, float]:
    shape, res, origin, row_axis, col_axis = key
    x, y = GridGeometry(shape, res, origin, row_axis, col_axis).cell_centers()
    x_mean, y_mean = float(x.mean()), float(y.mean())
    xc = x.ravel() - x_mean
    yc = y.ravel() - y_mean
    xc.setflags(write=False)
    yc.setflags(write=False)
    return xc, yc, x_mean, y_mean


def _centred_cells(geometry: GridGeometry) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Flat (H*W,) cell-centre x and y minus their means, and the means (cached per grid).

    The same numbers as ``cell_centers()`` minus ``mean()``, computed once per
    distinct geometry (a robot-centric map keeps its shape and axes; the bench
    maps share one geometry), read-only.
    """
    return _centred_cells_of((geometry.shape, geometry.resolution_m, tuple(geometry.origin_xy),
                              tuple(geometry.row_axis), tuple(geometry.col_axis)))


def _label_planes(
    labels: np.ndarray, keep: np.ndarray, z: np.ndarray, geometry: GridGeometry,
    max_error_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """PCA plane of every kept component at once, from per-label moments.

    The same plane as :func:`fit_plane` on the component's cell centres and
    heights (smallest eigenvector of the covariance), but the per-label sums
    of all moments come from one compiled pass over the kept cells
    (:func:`_k_label_moments`, the same sums as one ``np.bincount`` per
    moment) and the 3x3 eigenproblems are solved as one batch, instead of
    gathering each component's points. Coordinates are centred on the map
    first so the moments do not cancel.

    Parameters
    ----------
    labels : (H, W) int32
        Component labels (0 = none).
    keep : (L,) bool
        Labels to fit.
    z : (H, W) float64
        Heights, metres.
    geometry : GridGeometry
    max_error_m : float
        Threshold of the largest point-to-plane distance.

    Returns
    -------
    normals : (L, 3)
        Unit normals with non-negative z (zero rows for labels not kept).
    offsets, rms : (L,)
        ``n . p = offset`` on the plane; RMS distance (metres).
    bent : (L,) bool
        Whether some cell of the label is farther than ``max_error_m``.
    """
    n_lab = keep.shape[0]
    xc, yc, x_mean, y_mean = _centred_cells(geometry)
    lab = labels.ravel()
    # The kept cells as indices (one boolean pass), then gathers: a boolean index of
    # each array would scan the whole map again (about 100 us each on 160 x 160).
    idx = np.flatnonzero(keep.take(lab))
    lab = lab.take(idx).astype(np.intp)  # once: bincount and take would cast every call
    if lab.size == 0:
        return np.zeros((n_lab, 3)), np.zeros(n_lab), np.zeros(n_lab), np.zeros(n_lab, bool)
    zs = z.ravel().take(idx)
    ref = np.array([x_mean, y_mean, float(zs.mean())])
    p = np.empty((3, idx.size))
    xc.take(idx, out=p[0])
    yc.take(idx, out=p[1])
    np.subtract(zs, ref[2], out=p[2])
    counts, sums = _k_label_moments(lab, p, n_lab)
    cnt = np.maximum(counts, 1).astype(np.float64)
    mean = sums[:, :3] / cnt[:, None]
    cov = np.empty((n_lab, 3, 3))
    col = 3
    for a in range(3):
        for b in range(a, 3):
            m2 = sums[:, col] / cnt
            cov[:, a, b] = cov[:, b, a] = m2 - mean[:, a] * mean[:, b]
            col += 1
    cov[~keep] = np.eye(3)
    w, v = np.linalg.eigh(cov)
    n = v[:, :, 0]
    n = np.where(n[:, 2:3] < 0, -n, n)
    n[~keep] = 0.0
    off_c = np.einsum("ij,ij->i", n, mean)
    offsets = off_c + n @ ref
    rms = np.sqrt(np.maximum(w[:, 0], 0.0))
    bent = _k_bent_labels(lab, p, np.ascontiguousarray(n), off_c, float(max_error_m))
    return n, offsets, rms, bent


@numba.njit(cache=True)
def _k_label_moments(lab: np.ndarray, p: np.ndarray, n_lab: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Per-label cell count and sums of p (3, N) and of its products, in one pass.

    Columns of the sums: x, y, z, xx, xy, xz, yy, yz, zz. Each sum adds the
    cells in index order, as ``np.bincount(lab, weights=...)`` does, so the
    moments are the same doubles as those ten bincount passes.
    """
    counts = np.zeros(n_lab, dtype=np.int64)
    sums = np.zeros((n_lab, 9))
    for i in range(lab.shape[0]):
        k = lab[i]
        x = p[0, i]
        y = p[1, i]
        z = p[2, i]
        counts[k] += 1
        sums[k, 0] += x
        sums[k, 1] += y
        sums[k, 2] += z
        sums[k, 3] += x * x
        sums[k, 4] += x * y
        sums[k, 5] += x * z
        sums[k, 6] += y * y
        sums[k, 7] += y * z
        sums[k, 8] += z * z
    return counts, sums


@numba.njit(cache=True)
def _k_bent_labels(lab: np.ndarray, p: np.ndarray, n: np.ndarray, off_c: np.ndarray,
                   max_error_m: float) -> np.ndarray:
    """Labels with a cell farther than ``max_error_m`` from their plane ``n . p = off_c``."""
    bent = np.zeros(n.shape[0], dtype=np.bool_)
    for i in range(lab.shape[0]):
        k = lab[i]
        if bent[k]:
            continue
        r = abs(n[k, 0] * p[0, i] + n[k, 1] * p[1, i] + n[k, 2] * p[2, i] - off_c[k])
        if r > max_error_m:
            bent[k] = True
    return bent


def _split_planes(
    pts: np.ndarray, nrm: np.ndarray, cfg: RegionConfig, min_cells: int
) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
    """Sequential plane extraction from a non-planar component.

    Parameters
    ----------
    pts : (N, 3) cell centres with heights; nrm : (N, 3) local unit normals (map frame).

    Returns
    -------
    list of (inlier indices, normal, offset, rms)

    Notes
    -----
    A cell's histogram bin (its normal and plane offset, binned) does not
    depend on which cells remain, so the bins are found once and each round
    only recounts the remaining cells per bin; the most common bin is the
    first of equal counts in increasing key order, as ``np.unique`` of the
    remaining keys would give.
    """
    pts = np.ascontiguousarray(pts, dtype=np.float64)
    nrm = np.ascontiguousarray(nrm, dtype=np.float64)
    remaining = np.ones(pts.shape[0], dtype=bool)
    cos_lim = math.cos(math.radians(10.0))
    out: list[tuple[np.ndarray, np.ndarray, float, float]] = []
    b_all = np.einsum("ij,ij->i", nrm, pts)
    key = (np.round(nrm[:, 0] / 0.05).astype(np.int64) * 64
           + np.round(nrm[:, 1] / 0.05).astype(np.int64)) * 1_000_003 \
        + np.round(b_all / 0.02).astype(np.int64)
    _, inv = np.unique(key, return_inverse=True)
    inv = inv.ravel().astype(np.int64)
    n_bins = int(inv.max()) + 1 if inv.size else 0
    counts = np.bincount(inv, minlength=n_bins)
    n_left = pts.shape[0]
    no_cells = np.zeros(0, dtype=np.int64)
    for _ in range(4 * cfg.max_planes_per_region):
        if len(out) >= cfg.max_planes_per_region or n_left < min_cells:
            break
        seed = _k_bin_cells(inv, int(np.argmax(counts)), remaining)
        if seed.size < 3:
            n_left = _k_remove_cells(inv, seed, no_cells, remaining, counts)
            continue
        n, b = _plane_of_cells(pts, seed)
        inl = seed
        for _refit in range(2):
            inl = _k_plane_inliers(pts, nrm, remaining, n, b, cfg.max_plane_error_m, cos_lim)
            if inl.size < 3:
                break
            n, b = _plane_of_cells(pts, inl)
        if inl.size >= min_cells:
            out.append((inl, n, b, _k_plane_rms(pts, inl, n, b)))
            n_left = _k_remove_cells(inv, seed, inl, remaining, counts)
        else:
            n_left = _k_remove_cells(inv, seed, no_cells, remaining, counts)
    return out


def _plane_of_cells(pts: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, float]:
    """PCA plane (upward unit normal, offset) of the points pts[idx] (:func:`_fit_plane`).

    Compiled (:func:`_k_plane_of_cells`): the centred covariance by sequential
    sums and its smallest eigenvector by Jacobi rotations, where
    ``_fit_plane`` gathers the rows, multiplies ``q.T @ q`` in BLAS and calls
    LAPACK: the same plane up to rounding (about 1e-16 in the normal).
    """
    n = np.empty(3)
    n[0], n[1], n[2], b = _k_plane_of_cells(pts, idx)
    return n, float(b)


@numba.njit(cache=True)
def _k_plane_of_cells(pts: np.ndarray, idx: np.ndarray) -> tuple[float, float, float, float]:
    """(n_x, n_y, n_z, offset) of the upward unit normal of pts[idx]'s PCA plane."""
    c, cov = _k_centred_moments(pts, idx)
    n = _k_smallest_eigenvector(cov)
    sg = -1.0 if n[2] < 0 else 1.0
    n0 = sg * n[0]
    n1 = sg * n[1]
    n2 = sg * n[2]
    return n0, n1, n2, n0 * c[0] + n1 * c[1] + n2 * c[2]


@numba.njit(cache=True)
def _k_smallest_eigenvector(m: np.ndarray) -> np.ndarray:
    """Unit eigenvector of the smallest eigenvalue of a symmetric 3x3 matrix.

    Cyclic Jacobi rotations (Golub & Van Loan, Matrix Computations, 4th ed.,
    section 8.5) until the off-diagonal part is below 1e-300 or rounding:
    accurate to a few ulps for the well separated eigenvalues of a plane's
    covariance.
    """
    a = np.empty((3, 3))
    v = np.empty((3, 3))
    for p in range(3):
        for q in range(3):
            a[p, q] = m[p, q]
            v[p, q] = 1.0 if p == q else 0.0
    for _sweep in range(30):
        off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
        diag = a[0, 0] * a[0, 0] + a[1, 1] * a[1, 1] + a[2, 2] * a[2, 2]
        if off <= 1e-300 or off <= 1e-60 * diag:
            break
        for p in range(2):
            for q in range(p + 1, 3):
                apq = a[p, q]
                if apq == 0.0:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * apq)
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                if theta < 0:
                    t = -t
                cs = 1.0 / math.sqrt(t * t + 1.0)
                sn = t * cs
                for k in range(3):
                    akp = a[k, p]
                    akq = a[k, q]
                    a[k, p] = cs * akp - sn * akq
                    a[k, q] = sn * akp + cs * akq
                for k in range(3):
                    apk = a[p, k]
                    aqk = a[q, k]
                    a[p, k] = cs * apk - sn * aqk
                    a[q, k] = sn * apk + cs * aqk
                for k in range(3):
                    vkp = v[k, p]
                    vkq = v[k, q]
                    v[k, p] = cs * vkp - sn * vkq
                    v[k, q] = sn * vkp + cs * vkq
    j = 0
    if a[1, 1] < a[j, j]:
        j = 1
    if a[2, 2] < a[j, j]:
        j = 2
    out = np.empty(3)
    nrm = math.sqrt(v[0, j] * v[0, j] + v[1, j] * v[1, j] + v[2, j] * v[2, j])
    for k in range(3):
        out[k] = v[k, j] / nrm
    return out


@numba.njit(cache=True)
def _k_bin_cells(inv: np.ndarray, bin_k: int, remaining: np.ndarray) -> np.ndarray:
    """Indices of the remaining cells in histogram bin ``bin_k``, increasing."""
    out = np.empty(inv.shape[0], dtype=np.int64)
    m = 0
    for i in range(inv.shape[0]):
        if inv[i] == bin_k and remaining[i]:
            out[m] = i
            m += 1
    return out[:m]


@numba.njit(cache=True)
def _k_centred_moments(pts: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean (3,) of pts[idx] (N, 3) and the covariance (3, 3) of the centred points."""
    m = idx.shape[0]
    c = np.zeros(3)
    for r in range(m):
        i = idx[r]
        for k in range(3):
            c[k] += pts[i, k]
    for k in range(3):
        c[k] /= m
    cov = np.zeros((3, 3))
    for r in range(m):
        i = idx[r]
        q0 = pts[i, 0] - c[0]
        q1 = pts[i, 1] - c[1]
        q2 = pts[i, 2] - c[2]
        cov[0, 0] += q0 * q0
        cov[0, 1] += q0 * q1
        cov[0, 2] += q0 * q2
        cov[1, 1] += q1 * q1
        cov[1, 2] += q1 * q2
        cov[2, 2] += q2 * q2
    cov[1, 0] = cov[0, 1]
    cov[2, 0] = cov[0, 2]
    cov[2, 1] = cov[1, 2]
    for a in range(3):
        for b in range(3):
            cov[a, b] /= m
    return c, cov


@numba.njit(cache=True)
def _k_plane_inliers(pts: np.ndarray, nrm: np.ndarray, remaining: np.ndarray, n: np.ndarray,
                     b: float, max_error_m: float, cos_lim: float) -> np.ndarray:
    """Remaining cells within ``max_error_m`` of ``n . p = b`` whose normal is within the
    angle of ``cos_lim`` of ``n``; indices, increasing."""
    out = np.empty(pts.shape[0], dtype=np.int64)
    m = 0
    for i in range(pts.shape[0]):
        if not remaining[i]:
            continue
        d = pts[i, 0] * n[0] + pts[i, 1] * n[1] + pts[i, 2] * n[2] - b
        if abs(d) < max_error_m and (nrm[i, 0] * n[0] + nrm[i, 1] * n[1]
                                     + nrm[i, 2] * n[2]) > cos_lim:
            out[m] = i
            m += 1
    return out[:m]


@numba.njit(cache=True)
def _k_plane_rms(pts: np.ndarray, idx: np.ndarray, n: np.ndarray, b: float) -> float:
    """RMS distance of pts[idx] to the plane ``n . p = b``."""
    s = 0.0
    for r in range(idx.shape[0]):
        i = idx[r]
        d = pts[i, 0] * n[0] + pts[i, 1] * n[1] + pts[i, 2] * n[2] - b
        s += d * d
    return math.sqrt(s / idx.shape[0])


@numba.njit(cache=True)
def _k_remove_cells(inv: np.ndarray, seed: np.ndarray, inl: np.ndarray, remaining: np.ndarray,
                    counts: np.ndarray) -> int:
    """Take the cells seed and inl out of ``remaining`` and their bins' counts (in place);
    the number of cells left."""
    for r in range(seed.shape[0] + inl.shape[0]):
        i = seed[r] if r < seed.shape[0] else inl[r - seed.shape[0]]
        if remaining[i]:
            remaining[i] = False
            counts[inv[i]] -= 1
    left = 0
    for i in range(remaining.shape[0]):
        left += remaining[i]
    return left


def extract_regions(
    safe: np.ndarray,
    heights: np.ndarray,
    geometry: GridGeometry,
    config: RegionConfig | None = None,
    normal_uv: np.ndarray | Callable[[], np.ndarray] | None = None,
    cache: RegionCache | None = None,
) -> Regions:
    """Connected safe components -> planar polygons with holes, shrunk by the margin.

    Parameters
    ----------
    safe : (H, W) bool
        Steppable cells.
    heights : (H, W) array
        Dense heights used for the plane fits (the median-filtered map).
    geometry : GridGeometry
    config : RegionConfig, optional
    normal_uv : (H, W, 3) array or a callable returning it, optional
        Local normals (:attr:`Steppability.normal_uv`); without them a
        non-planar component is kept whole. A callable is evaluated once, when
        the first component needs a planar split.
    cache : RegionCache, optional
        Polygons of traced cell sets seen in the previous frame are reused from
        it (the caller calls :meth:`RegionCache.begin_frame` first); new ones are
        stored.

    Returns
    -------
    Regions
        One :class:`PlanarRegion` per planar part that survives the margin
        and the area filter (a component the margin splits gives several).
        ``labels`` numbers the planar parts (0 = none).
    """
    cfg = config or RegionConfig()
    m = np.asarray(safe, dtype=np.uint8)
    if m.shape != geometry.shape or np.shape(heights) != geometry.shape:
        raise ValueError(
            f"extract_regions: safe {m.shape} and heights {np.shape(heights)} must match "
            f"the geometry {geometry.shape}"
        )
    z = np.asarray(heights, dtype=np.float64)
    n_lab, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=4)
    res = geometry.resolution_m
    cell_area = res * res
    min_cells = max(int(math.ceil(cfg.min_area_m2 / cell_area)), 3)
    out_labels = np.zeros(labels.shape, np.int32)
    out: list[PlanarRegion] = []
    tol = cfg.simplify_tolerance_cells * res
    erode = cfg.margin_m + tol
    mat = geometry.matrix
    org = np.asarray(geometry.origin_xy)
    next_label = 1
    keep = stats[:, cv2.CC_STAT_AREA] >= min_cells
    core_min = int(math.ceil(cfg.min_area_m2 / cell_area * (1.0 - 1e-9)))
    core, near = _core_cells(m, cfg.margin_m / res, (cfg.margin_m + 2.0 * tol) / res, core_min)
    if core is not None:
        # No point of a region's polygon lies outside its core cells, so a
        # component with too few of them cannot give a polygon of min_area_m2.
        n_core = np.bincount(labels.ravel(), weights=core.ravel(), minlength=n_lab)
        keep &= n_core >= max(core_min, 1)
    keep[0] = False
    boxes = stats[:, :4].tolist()
    normals, offsets, rmss, bent = _label_planes(labels, keep, z, geometry,
                                                 cfg.max_plane_error_m)
    # 2x2 windows where two traced cells touch only at a corner, over the whole map
    # at once: a window inside a whole component's box that is clear here is clear
    # in the component's own trace (of two 4-adjacent safe cells both are in the
    # component, so a cell missing here is missing there), and most components
    # skip _break_diagonal_contacts.
    t_all = keep.view(np.uint8).take(labels).view(bool)
    if near is not None:
        t_all &= near.view(bool)
    ta, tb, tc, td = t_all[:-1, :-1], t_all[:-1, 1:], t_all[1:, :-1], t_all[1:, 1:]
    touch = (ta & td & ~(tb | tc)) | (tb & tc & ~(ta | td))
    # (label, outline, normal, offset, rms, cells, cache key, cached polygons or None)
    pending: list[tuple] = []
    for lab in np.flatnonzero(keep).tolist():
        x0, y0, w, h = boxes[lab]
        comp = labels[y0:y0 + h, x0:x0 + w] == lab
        near_crop = near[y0:y0 + h, x0:x0 + w] if near is not None else None
        n_comp = int(stats[lab, cv2.CC_STAT_AREA])
        planes: list[tuple[np.ndarray | None, np.ndarray, float, float]] = [
            (None, normals[lab], float(offsets[lab]), float(rmss[lab]))]
        if bent[lab] and normal_uv is not None:
            ii, jj = np.nonzero(comp)
            xy = org + res * np.column_stack([ii + y0, jj + x0]) @ mat.T
            pts = np.column_stack([xy, z[ii + y0, jj + x0]])
            if callable(normal_uv):
                normal_uv = normal_uv()
            nuv = normal_uv[ii + y0, jj + x0]
            nrm = np.column_stack([nuv[:, :2] @ mat.T, nuv[:, 2]])
            planes = _split_planes(pts, nrm, cfg, min_cells)
        single = len(planes) == 1 and (planes[0][0] is None or planes[0][0].size == n_comp)
        for sel, n, b, rms in planes:
            if single:
                parts = [comp]
            else:
                sub = np.zeros(comp.shape, np.uint8)
                sub[ii[sel], jj[sel]] = 1
                k, sublab, sub_st, _ = cv2.connectedComponentsWithStats(sub, connectivity=4)
                # Masks only of the parts that can pass the size test below (a split
                # leaves many fragments; a full-crop mask each cost O(fragments x crop)).
                big = np.flatnonzero(sub_st[1:, cv2.CC_STAT_AREA] >= min_cells) + 1
                parts = [sublab == q for q in big.tolist()]
            for part_mask in parts:
                n_cells = n_comp if single else int(np.count_nonzero(part_mask))
                if n_cells < min_cells:
                    continue
                new_lab = next_label
                next_label += 1
                out_labels[y0:y0 + h, x0:x0 + w][part_mask] = new_lab
                trace = part_mask if near_crop is None else part_mask & (near_crop > 0)
                if not single or touch[y0:y0 + h - 1, x0:x0 + w - 1].any():
                    trace = _break_diagonal_contacts(trace)
                if not trace.any():
                    continue
                key = None
                if cache is not None:
                    key = RegionCache.key(trace, y0, x0)
                    hit = cache.get(key)
                    if hit is not None:
                        pending.append((new_lab, hit[0], n, b, rms, n_cells, key, hit[1]))
                        continue
                # Contact-free: broken above, or none in the whole-map search (see touch).
                outline = _component_outline(trace, y0, x0, geometry, contact_free=True)
                if outline is None:
                    continue
                pending.append((new_lab, outline, n, b, rms, n_cells, key, None))
    todo = [q for q in pending if q[7] is None]
    if todo:
        # Simplification, margin and orientation of every new outline in one GEOS call
        # each (the same operations as one at a time, without the per-call overhead).
        outlines = np.array([q[1] for q in todo], dtype=object)
        simple = shapely.simplify(outlines, tol, preserve_topology=True) if tol > 0 else outlines
        shrunk = _margin_buffer(simple, erode, geometry, cfg.lattice_margin_min_holes) \
            if erode > 0 else simple
        min_area = max(cfg.min_area_m2, 1e-12)
        kept = [[part for part in _polygons_of(geom) if part.area >= min_area]
                for geom in shrunk.tolist()]
        oriented = shapely.orient_polygons(
            np.array([part for ps in kept for part in ps], dtype=object)).tolist()
        polys_of: dict[int, tuple] = {}
        at = 0
        for q, ps in zip(todo, kept, strict=True):
            polys_of[id(q)] = tuple(oriented[at:at + len(ps)])
            at += len(ps)
            if cache is not None:
                cache.put(q[6], (q[1], polys_of[id(q)]))
    for q in pending:
        new_lab, outline, n, b, rms, n_cells, _, polys = q
        if polys is None:
            polys = polys_of[id(q)]
        for poly in polys:
            out.append(PlanarRegion(
                label=new_lab,
                polygon=poly,
                outline=outline,
                normal=np.asarray(n, dtype=np.float64).copy(),
                offset=float(b),
                rms_m=float(rms),
                n_cells=n_cells,
            ))
    return Regions(out_labels, out)
