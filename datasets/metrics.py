"""Foothold-quality metrics: the map and the footholds against a recording's true terrain.

Every function is pure geometry on explicit inputs, so each is tested on
constructed cases (``tests/datasets/test_metrics.py``). Frames: the map and
the footholds are in the estimator's ``odom``; the terrain is in the true
``world``; ``T_world_odom`` (:func:`world_from_odom`, from the true and the
estimated sensor pose of the same frame) carries one into the other.

Definitions (issue 7; the follow-up's temporal consistency, Acosta & Posa,
T-RO 2025, ANCHOR_FACTS):

* **Elevation** (:func:`elevation_metrics`): over the observed (valid) cells
  whose square lies on one true face (cells straddling an edge or a void
  are counted apart: a cell there has no single true height), the height
  error ``h_map(world) - h_true`` at the cell centre: RMSE, MAE, and
  *calibration*, the share of errors within 2 map sigma (0.954 for a
  calibrated Gaussian). *Observed share*: observed cells over the map's
  cells that have true terrain. The scored cells are split further into
  the *edge band* (the square grown by one cell on every side meets another
  face: the cell's neighbour straddles an edge) and the *interior* (the
  rest), reported apart, not instead: on the built-in stairs the band holds
  6 % of the scored cells and over 90 % of the squared error.
* **Safety** (:func:`safety_metrics`): the share of foothold area whose
  true surface is a steppable face lying within ``plane_tolerance_m``
  (2 cm) of the foothold plane. Computed exactly: on each piece ``F cap
  face`` the difference of two planes is affine in xy, so the part within
  the tolerance is that piece clipped by two half-planes. Also the worst
  height error (over the pieces' vertices, where an affine difference is
  largest), the normal angle error against the face holding most of each
  foothold, and the foothold area outside the segmented polygons.
* **Coverage** (:func:`coverage_metrics`): of the observed cells whose
  centre lies in a true face shrunk by ``margin_m`` (the paper's 5 cm),
  the share whose centre some foothold contains.
* **Temporal consistency** (:func:`mask_iou`, :func:`foothold_union_iou`,
  :func:`boundary_jitter`): IoU of consecutive safe masks in the common
  (odom) frame over the cells both grids hold, IoU of the union of the
  convex footholds sampled at the cell centres both grids hold, and the
  Hausdorff distance between the boundaries of footholds that keep their
  id from one frame to the next.

Examples
--------
>>> from sim.terrain import make_terrain
>>> t = make_terrain("flat")
>>> f = t.footholds_in_window((0.0, 0.0), 0.5)
>>> s = safety_metrics(f, t, np.eye(4))
>>> round(s.precision, 6), round(s.worst_height_error_m, 6)
(1.0, 0.0)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
import shapely
from shapely.geometry import Polygon
from shapely.ops import unary_union

from datasets.errors import DatasetError
from foothold_api.messages import ConvexFoothold

if TYPE_CHECKING:
    from sim.terrain import Face, Terrain

__all__ = [
    "PLANE_TOLERANCE_M",
    "COVERAGE_MARGIN_M",
    "EDGE_MARGIN_M",
    "world_from_odom",
    "ElevationMetrics",
    "elevation_metrics",
    "SafetyMetrics",
    "safety_metrics",
    "CoverageMetrics",
    "coverage_metrics",
    "mask_iou",
    "foothold_union_iou",
    "boundary_jitter",
    "latency_stats",
    "GridFrame",
]

#: A foothold point is safe when the true face lies within this of its plane (issue 7).
PLANE_TOLERANCE_M = 0.02
#: Steppable area is shrunk by the paper's safety margin before coverage is measured.
COVERAGE_MARGIN_M = 0.05
#: A cell whose side lies this close to an edge is an edge cell in the height scores: the
#: horizontal error of a measured point near an edge. The camera model's axial noise at the
#: median 1.5 m range is 5.3 mm (sim.camera: 0.611 mm + 3.587e-3 (1.5 - 0.35)^2 m), along
#: rays that meet a riser nearly level; the estimator's xy drift adds 2 mm/sqrt(s) between
#: the frame that wrote a cell and the frame scored. Without it the score flips with the
#: grid's sub-millimetre phase against an edge: the built-in stairs give 1.70 cm with their
#: risers on cell sides and 0.72 cm with odom shifted half a cell (docs/evaluation.md).
EDGE_MARGIN_M = 0.005
#: Edges of a polygon are cut into this many pieces for the Hausdorff distance.
_HAUSDORFF_DENSIFY = 0.05


def world_from_odom(true_sensor_pose: npt.ArrayLike, est_sensor_pose: npt.ArrayLike
                    ) -> np.ndarray:
    """``T_world_odom = T_world_sensor inv(T_odom_sensor)`` (4x4) from one frame's two poses.

    >>> a = np.eye(4); a[:3, 3] = (1.0, 0.0, 0.5)
    >>> b = np.eye(4); b[:3, 3] = (1.0, 0.0, 0.6)  # odom drifted 10 cm up
    >>> world_from_odom(a, b)[:3, 3].round(6).tolist()
    [0.0, 0.0, -0.1]
    """
    Tw = np.asarray(true_sensor_pose, dtype=np.float64)
    To = np.asarray(est_sensor_pose, dtype=np.float64)
    if Tw.shape != (4, 4) or To.shape != (4, 4):
        raise DatasetError("world_from_odom: expected two 4x4 poses")
    return Tw @ np.linalg.inv(To)


@dataclass(frozen=True)
class GridFrame:
    """Where a map's cells are: ``(n_x, n_y)`` cells of ``resolution_m`` from a lower corner.

    Cell ``(i, j)`` has its centre at ``origin_xy_m + resolution_m * (i + 0.5, j + 0.5)``
    in odom (the :class:`mapping_service.elevation.ElevationSnapshot` convention).
    """

    shape: tuple[int, int]
    resolution_m: float
    origin_xy_m: tuple[float, float]

    @property
    def origin_index(self) -> tuple[int, int]:
        """Global index of cell (0, 0) (origins are whole multiples of the resolution)."""
        r = self.resolution_m
        return (int(round(self.origin_xy_m[0] / r)), int(round(self.origin_xy_m[1] / r)))

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Odom x and y of every cell centre, both ``(n_x, n_y)``."""
        r = self.resolution_m
        xs = self.origin_xy_m[0] + r * (np.arange(self.shape[0]) + 0.5)
        ys = self.origin_xy_m[1] + r * (np.arange(self.shape[1]) + 0.5)
        return np.meshgrid(xs, ys, indexing="ij")


def _to_world_xy(T: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (T[0, 0] * x + T[0, 1] * y + T[0, 3], T[1, 0] * x + T[1, 1] * y + T[1, 3])


def _face_halfspaces(face: Face) -> tuple[np.ndarray, np.ndarray]:
    """Inward unit normals ``N`` and offsets ``d``: inside iff ``N p + d >= 0`` (CCW polygon)."""
    v = np.asarray(face.vertices_xy, dtype=np.float64)
    e = np.roll(v, -1, axis=0) - v
    n = np.column_stack([-e[:, 1], e[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return n, -np.sum(n * v, axis=1)


def _true_height(terrain: Terrain, xw: np.ndarray, yw: np.ndarray) -> np.ndarray:
    return terrain.height(np.stack([xw, yw], axis=-1))


# ----------------------------------------------------------------------------- elevation


@dataclass(frozen=True)
class ElevationMetrics:
    """Height errors of one map against the true terrain (see the module docstring).

    Attributes
    ----------
    errors_m : (n,) float array
        ``h_map - h_true`` of every scored cell (world frame).
    sigmas_m : (n,) float array
        The map's standard deviation of those cells.
    rmse_m, mae_m : float
        NaN when no cell is scored.
    within_2sigma : float
        Share of scored cells with ``|error| <= 2 sigma``.
    observed_share : float
        Observed cells / cells with true terrain.
    n_scored, n_edge, n_void : int
        Scored cells, observed cells straddling an edge, observed cells over a void.
    near_edge : (n,) bool array
        Which scored cells lie in the edge band (their square grown by one
        cell meets another face or a void); the others are the interior.
    n_scored_strict, sq_sum_strict_m2 : int, float
        Cells scored, and their sum of squared errors, with no edge margin
        (``edge_margin_m = 0``: only cells whose square itself meets an
        edge are apart).
    """

    errors_m: np.ndarray
    sigmas_m: np.ndarray
    rmse_m: float
    mae_m: float
    within_2sigma: float
    observed_share: float
    n_scored: int
    n_edge: int
    n_void: int
    near_edge: np.ndarray
    n_scored_strict: int
    sq_sum_strict_m2: float

    @property
    def rmse_strict_m(self) -> float:
        """RMSE with no edge margin (NaN when no cell is scored so)."""
        n = self.n_scored_strict
        return math.sqrt(self.sq_sum_strict_m2 / n) if n else math.nan

    @property
    def rmse_near_edge_m(self) -> float:
        """RMSE over the edge band (NaN when empty)."""
        e = self.errors_m[self.near_edge]
        return float(np.sqrt(np.mean(e**2))) if e.size else math.nan

    @property
    def rmse_interior_m(self) -> float:
        """RMSE over the scored cells outside the edge band (NaN when empty)."""
        e = self.errors_m[~self.near_edge]
        return float(np.sqrt(np.mean(e**2))) if e.size else math.nan


def elevation_metrics(
    height_m: npt.ArrayLike,
    variance_m2: npt.ArrayLike,
    valid: npt.ArrayLike,
    grid: GridFrame,
    terrain: Terrain,
    T_world_odom: npt.ArrayLike,
    *,
    edge_tolerance_m: float = 1e-3,
    edge_margin_m: float = EDGE_MARGIN_M,
) -> ElevationMetrics:
    """Score the observed cells of a height map against the terrain.

    Parameters
    ----------
    height_m, variance_m2 : (n_x, n_y) arrays
        Map heights (odom, m) and variances (m^2); ignored where not ``valid``.
    valid : (n_x, n_y) bool array
    grid : GridFrame
    terrain : sim.terrain.Terrain
    T_world_odom : (4, 4) array
    edge_tolerance_m : float
        A cell is on one face when the true heights at its centre and four
        corners agree with one plane within this: the centre with the
        corners' mean, and the two diagonals' sums with each other (on a
        flat face: the five heights agree; a sloped face is one face too).
        The edge band applies the same test to the square grown by one cell.
    edge_margin_m : float
        The square tested is the cell grown by this on every side
        (:data:`EDGE_MARGIN_M`, 5 mm): a cell whose side lies within it of an
        edge is an edge cell. 0 tests the cell itself (corners pulled in by
        1 um, so a cell that only touches an edge is on one face); the
        figures of that test are returned as well (``*_strict``).
    """
    h = np.asarray(height_m, dtype=np.float64)
    var = np.asarray(variance_m2, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool)
    if h.shape != grid.shape or var.shape != grid.shape or ok.shape != grid.shape:
        raise DatasetError(f"elevation_metrics: arrays must have the grid's shape {grid.shape}")
    T = np.asarray(T_world_odom, dtype=np.float64)
    X, Y = grid.centres()
    xw, yw = _to_world_xy(T, X, Y)
    tz = T[2, 3]
    true_c = _true_height(terrain, xw, yw)
    if not (math.isfinite(edge_margin_m) and 0.0 <= edge_margin_m < grid.resolution_m):
        raise DatasetError(f"elevation_metrics: edge_margin_m must be in [0, resolution), got "
                           f"{edge_margin_m!r}")
    # Corners pulled in by a micrometre: a cell that only touches an edge is on one face.
    half0 = 0.5 * grid.resolution_m - 1e-6
    void0, edge0 = _off_one_face(terrain, T, X, Y, true_c, half0, edge_tolerance_m)
    if edge_margin_m > 0.0:
        void, edge = _off_one_face(terrain, T, X, Y, true_c, half0 + edge_margin_m,
                                   edge_tolerance_m)
        # Within the margin of the terrain's outer boundary is not an edge between faces.
        edge |= void & ~void0
        void = void0
    else:
        void, edge = void0, edge0
    scored = ok & ~void & ~edge
    scored0 = ok & ~void0 & ~edge0
    void_b, edge_b = _off_one_face(terrain, T, X, Y, true_c, half0 + grid.resolution_m,
                                   edge_tolerance_m)
    band = (void_b | edge_b)[scored]
    # Heights: map (odom) -> world. Rotation terms of T on z are second order and ignored
    # only when T is a translation; include them for a general rigid T.
    h_world = T[2, 0] * X + T[2, 1] * Y + T[2, 2] * h + tz
    err_all = h_world - true_c
    err = err_all[scored]
    err0 = err_all[scored0]
    sig = np.sqrt(np.maximum(var[scored], 0.0))
    n = int(err.size)
    has_truth = ~np.isnan(true_c)
    return ElevationMetrics(
        errors_m=err,
        sigmas_m=sig,
        rmse_m=float(np.sqrt(np.mean(err**2))) if n else math.nan,
        mae_m=float(np.mean(np.abs(err))) if n else math.nan,
        within_2sigma=float(np.mean(np.abs(err) <= 2.0 * sig)) if n else math.nan,
        observed_share=float((ok & has_truth).sum() / max(int(has_truth.sum()), 1)),
        n_scored=n,
        n_edge=int((ok & edge).sum()),
        n_void=int((ok & void).sum()),
        near_edge=band,
        n_scored_strict=int(err0.size),
        sq_sum_strict_m2=float(np.sum(err0**2)),
    )


def _off_one_face(terrain: Terrain, T: np.ndarray, X: np.ndarray, Y: np.ndarray,
                  true_c: np.ndarray, half: float, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """``(void, not_planar)`` of the squares of half-side ``half`` around the cell centres.

    Void: the centre or a corner has no terrain. Not planar: the five true
    heights do not fit one plane within ``tol`` (centre against the corners'
    mean, diagonal sums against each other).
    """
    c = [_true_height(terrain, *_to_world_xy(T, X + dx, Y + dy))
         for dx, dy in ((-half, -half), (half, half), (-half, half), (half, -half))]
    void = np.isnan(true_c) | np.isnan(c[0]) | np.isnan(c[1]) | np.isnan(c[2]) | np.isnan(c[3])
    with np.errstate(invalid="ignore"):
        off = np.abs(0.25 * (c[0] + c[1] + c[2] + c[3]) - true_c) > tol
        off |= np.abs((c[0] + c[1]) - (c[2] + c[3])) > tol
    return void, off & ~void


# ----------------------------------------------------------------------------- safety


def _clip_halfplane(poly: np.ndarray, a: np.ndarray, b: float) -> np.ndarray:
    """Part of convex polygon ``poly`` (k, 2) with ``a . p <= b`` (Sutherland-Hodgman)."""
    if len(poly) == 0:
        return poly
    s = poly @ a - b
    out: list[np.ndarray] = []
    k = len(poly)
    for i in range(k):
        p, q = poly[i], poly[(i + 1) % k]
        sp, sq = s[i], s[(i + 1) % k]
        if sp <= 0.0:
            out.append(p)
        if (sp < 0.0 < sq) or (sq < 0.0 < sp):
            out.append(p + (sp / (sp - sq)) * (q - p))
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def _area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _foothold_in_world(f: ConvexFoothold, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """World xy polygon (k, 2), unit normal and plane offset of an odom foothold."""
    R, t = T[:3, :3], T[:3, 3]
    v = f.vertices @ R.T + t
    n = R @ f.normal
    return v[:, :2], n, float(f.offset + n @ t)


@dataclass(frozen=True)
class SafetyMetrics:
    """Safety of a set of footholds (see the module docstring).

    Attributes
    ----------
    total_area_m2, safe_area_m2 : float
        Foothold area and the part of it that is safe (xy projections).
    precision : float
        ``safe_area / total_area`` (NaN without footholds).
    worst_height_error_m : float
        Largest ``|z_foothold - z_true|`` over the footholds' parts on the
        terrain (NaN when no part is over terrain).
    void_area_m2 : float
        Foothold area over no terrain at all.
    normal_errors_deg : (n,) array
        Per foothold, the angle to the normal of the face under most of it
        (NaN for a foothold entirely over a void).
    area_outside_polygons_m2 : float
        Foothold area outside the segmented polygons (NaN when none given).
    per_foothold_precision : (n,) array
    """

    total_area_m2: float
    safe_area_m2: float
    precision: float
    worst_height_error_m: float
    void_area_m2: float
    normal_errors_deg: np.ndarray
    area_outside_polygons_m2: float
    per_foothold_precision: np.ndarray


def safety_metrics(
    footholds: Sequence[ConvexFoothold],
    terrain: Terrain,
    T_world_odom: npt.ArrayLike,
    *,
    polygons: Sequence[Polygon] | None = None,
    plane_tolerance_m: float = PLANE_TOLERANCE_M,
) -> SafetyMetrics:
    """Exact safe area of odom footholds on the world terrain.

    Parameters
    ----------
    footholds : sequence of ConvexFoothold
        In odom.
    terrain : sim.terrain.Terrain
    T_world_odom : (4, 4) array
    polygons : sequence of shapely Polygon, optional
        The segmented regions (odom xy) the footholds were cut from.
    plane_tolerance_m : float
        Vertical distance within which a face counts as the foothold's
        surface (2 cm).
    """
    T = np.asarray(T_world_odom, dtype=np.float64)
    faces = terrain.faces()
    fpolys = [Polygon(fc.vertices_xy) for fc in faces]
    total = safe = void = 0.0
    worst = -math.inf
    normal_err: list[float] = []
    per: list[float] = []
    for f in footholds:
        pw, nw, bw = _foothold_in_world(f, T)
        fp = Polygon(pw)
        a_f = fp.area
        total += a_f
        covered = 0.0
        best_area, best_normal = 0.0, None
        f_safe = 0.0
        for fc, fpoly in zip(faces, fpolys, strict=True):
            if not fp.intersects(fpoly):
                continue
            inter = fp.intersection(fpoly)
            if inter.area <= 0.0:
                continue
            piece = np.asarray(inter.exterior.coords, dtype=np.float64)[:-1] \
                if isinstance(inter, Polygon) else np.asarray(
                    inter.convex_hull.exterior.coords, dtype=np.float64)[:-1]
            covered += inter.area
            if inter.area > best_area:
                best_area, best_normal = inter.area, fc.normal
            # d(p) = z_f(p) - z_face(p) = g . p + h, both planes solved for z.
            g = -nw[:2] / nw[2] + fc.normal[:2] / fc.normal[2]
            hh = bw / nw[2] - fc.offset / fc.normal[2]
            d = piece @ g + hh
            worst = max(worst, float(np.max(np.abs(d))))
            clipped = _clip_halfplane(piece, g, plane_tolerance_m - hh)
            clipped = _clip_halfplane(clipped, -g, plane_tolerance_m + hh)
            f_safe += _area(clipped)
        safe += f_safe
        void += max(a_f - covered, 0.0)
        per.append(f_safe / a_f if a_f > 0 else math.nan)
        if best_normal is None:
            normal_err.append(math.nan)
        else:
            c = float(np.clip(np.dot(nw, best_normal), -1.0, 1.0))
            normal_err.append(math.degrees(math.acos(c)))
    outside = math.nan
    if polygons is not None:
        region = unary_union(list(polygons)) if len(polygons) else Polygon()
        outside = 0.0
        for f in footholds:
            outside += Polygon(f.vertices[:, :2]).difference(region).area
    return SafetyMetrics(
        total_area_m2=total,
        safe_area_m2=safe,
        precision=safe / total if total > 0 else math.nan,
        worst_height_error_m=worst if worst > -math.inf else math.nan,
        void_area_m2=void,
        normal_errors_deg=np.asarray(normal_err, dtype=np.float64),
        area_outside_polygons_m2=outside,
        per_foothold_precision=np.asarray(per, dtype=np.float64),
    )


# ----------------------------------------------------------------------------- coverage


def _inside_footholds(footholds: Sequence[ConvexFoothold], x: np.ndarray, y: np.ndarray
                      ) -> np.ndarray:
    """Whether odom points lie in any foothold (``A p <= c``), same shape as ``x``."""
    out = np.zeros(x.shape, dtype=bool)
    p = np.stack([x, y], axis=-1)
    for f in footholds:
        lo, hi = f.vertices[:, :2].min(axis=0), f.vertices[:, :2].max(axis=0)
        box = (x >= lo[0] - 1e-9) & (x <= hi[0] + 1e-9) & (y >= lo[1] - 1e-9) & (y <= hi[1] + 1e-9)
        if not box.any():
            continue
        q = p[box]
        out[box] |= np.all(q @ f.A.T <= f.c + 1e-9, axis=-1)
    return out


@dataclass(frozen=True)
class CoverageMetrics:
    """Coverage of the true steppable area by footholds (see the module docstring).

    Attributes
    ----------
    recall : float
        Covered target cells / target cells (NaN without target cells).
    n_target, n_covered : int
        Observed cells centred in the shrunk steppable area, and those a
        foothold contains.
    target_area_m2 : float
        ``n_target`` times the cell area.
    n_missed_unsafe, n_missed_outside_polygons, n_missed_in_polygons : int
        Where the uncovered targets were lost: not in the safe mask, safe
        but outside every segmented polygon (the margin, dropped regions), or
        inside a polygon but in no foothold (the convex decomposition); -1
        when ``safe`` / ``polygons`` were not given.
    """

    recall: float
    n_target: int
    n_covered: int
    target_area_m2: float
    n_missed_unsafe: int = -1
    n_missed_outside_polygons: int = -1
    n_missed_in_polygons: int = -1


def steppable_shrunk(terrain: Terrain, xw: np.ndarray, yw: np.ndarray, margin_m: float
                     ) -> np.ndarray:
    """Whether world points lie in a true face shrunk by ``margin_m`` (faces are convex)."""
    out = np.zeros(xw.shape, dtype=bool)
    p = np.stack([xw, yw], axis=-1)
    for fc in terrain.faces():
        n, d = _face_halfspaces(fc)
        out |= np.all(p @ n.T + d >= margin_m, axis=-1)
    return out


def coverage_metrics(
    footholds: Sequence[ConvexFoothold],
    valid: npt.ArrayLike,
    grid: GridFrame,
    terrain: Terrain,
    T_world_odom: npt.ArrayLike,
    *,
    margin_m: float = COVERAGE_MARGIN_M,
    shrink_observed: bool = True,
    safe: npt.ArrayLike | None = None,
    polygons: Sequence[Polygon] | None = None,
) -> CoverageMetrics:
    """Share of the observed, margin-shrunk true steppable area that footholds cover.

    Sampled at the map's cell centres: a cell is a target when it is observed
    (``valid``) and its centre, in world, lies in a face shrunk by
    ``margin_m``; it is covered when a foothold (odom) contains its centre.

    With ``shrink_observed`` (default) a target must also lie ``margin_m``
    inside the observed window (its centre that far from every unobserved
    cell and from the grid border): the pipeline keeps the margin from every
    boundary of its safe region, the border of what it has seen included, so
    a cell nearer than that to the unseen is not a foothold it could give.

    With the segmentation's ``safe`` mask (grid shape) and ``polygons``
    (odom xy), the uncovered targets are split by where they were lost
    (see :class:`CoverageMetrics`).
    """
    ok = np.asarray(valid, dtype=bool)
    if ok.shape != grid.shape:
        raise DatasetError(f"coverage_metrics: valid must have the grid's shape {grid.shape}")
    if shrink_observed and margin_m > 0 and ok.any():
        from scipy.ndimage import distance_transform_edt

        dist = distance_transform_edt(np.pad(ok, 1))[1:-1, 1:-1] * grid.resolution_m
        ok = ok & (dist - 0.5 * grid.resolution_m >= margin_m - 1e-9)
    T = np.asarray(T_world_odom, dtype=np.float64)
    X, Y = grid.centres()
    xo, yo = X[ok], Y[ok]
    xw, yw = _to_world_xy(T, xo, yo)
    target = steppable_shrunk(terrain, xw, yw, margin_m)
    covered = _inside_footholds(footholds, xo[target], yo[target])
    nt, nc = int(target.sum()), int(covered.sum())
    lost = (-1, -1, -1)
    if safe is not None and polygons is not None:
        sm = np.asarray(safe, dtype=bool)
        if sm.shape != grid.shape:
            raise DatasetError(f"coverage_metrics: safe must have the grid's shape {grid.shape}")
        miss = ~covered
        xm, ym = xo[target][miss], yo[target][miss]
        is_safe = sm[ok][target][miss]
        region = unary_union(list(polygons)) if len(polygons) else Polygon()
        in_poly = shapely.contains_xy(region, xm, ym) if len(xm) else np.zeros(0, bool)
        lost = (int((~is_safe).sum()), int((is_safe & ~in_poly).sum()),
                int((is_safe & in_poly).sum()))
    return CoverageMetrics(recall=nc / nt if nt else math.nan, n_target=nt, n_covered=nc,
                           target_area_m2=nt * grid.resolution_m**2, n_missed_unsafe=lost[0],
                           n_missed_outside_polygons=lost[1], n_missed_in_polygons=lost[2])


# ----------------------------------------------------------------------------- temporal


def _overlap(a: GridFrame, b: GridFrame) -> tuple[tuple[slice, slice], tuple[slice, slice]] | None:
    if abs(a.resolution_m - b.resolution_m) > 1e-12:
        raise DatasetError("temporal metrics: the two grids have different resolutions")
    ia, ib = a.origin_index, b.origin_index
    sa: list[slice] = []
    sb: list[slice] = []
    for ax in range(2):
        lo = max(ia[ax], ib[ax])
        hi = min(ia[ax] + a.shape[ax], ib[ax] + b.shape[ax])
        if hi <= lo:
            return None
        sa.append(slice(lo - ia[ax], hi - ia[ax]))
        sb.append(slice(lo - ib[ax], hi - ib[ax]))
    return (sa[0], sa[1]), (sb[0], sb[1])


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = int((a | b).sum())
    return int((a & b).sum()) / union if union else math.nan


def mask_iou(mask_a: npt.ArrayLike, grid_a: GridFrame, mask_b: npt.ArrayLike, grid_b: GridFrame
             ) -> float:
    """IoU of two safe masks over the cells both grids hold (NaN if both are empty there).

    >>> g0 = GridFrame((4, 4), 0.5, (0.0, 0.0)); g1 = GridFrame((4, 4), 0.5, (0.5, 0.0))
    >>> m = np.zeros((4, 4), bool); m[1:3] = True     # global rows 1, 2
    >>> mask_iou(m, g0, np.roll(m, -1, axis=0), g1)   # the same cells seen from g1
    1.0
    """
    a = np.asarray(mask_a, dtype=bool)
    b = np.asarray(mask_b, dtype=bool)
    if a.shape != grid_a.shape or b.shape != grid_b.shape:
        raise DatasetError("mask_iou: masks must have their grids' shapes")
    ov = _overlap(grid_a, grid_b)
    if ov is None:
        return math.nan
    (a0, a1), (b0, b1) = ov
    return _iou(a[a0, a1], b[b0, b1])


def foothold_union_iou(footholds_a: Sequence[ConvexFoothold], footholds_b: Sequence[ConvexFoothold],
                       grid_a: GridFrame, grid_b: GridFrame) -> float:
    """IoU of the unions of two foothold sets sampled at the cell centres both grids hold."""
    ov = _overlap(grid_a, grid_b)
    if ov is None:
        return math.nan
    (b0, b1) = ov[1]
    X, Y = grid_b.centres()
    x, y = X[b0, b1], Y[b0, b1]
    return _iou(_inside_footholds(footholds_a, x, y), _inside_footholds(footholds_b, x, y))


def boundary_jitter(footholds_a: Sequence[ConvexFoothold], footholds_b: Sequence[ConvexFoothold]
                    ) -> np.ndarray:
    """Hausdorff distances (m) between the boundaries of footholds sharing an id in both sets.

    Edges are densified to 1/20 of their length, so the distance is the
    polygon-to-polygon one within 5 % of the longest edge.
    """
    prev = {f.foothold_id: f for f in footholds_a}
    out: list[float] = []
    for f in footholds_b:
        g = prev.get(f.foothold_id)
        if g is None:
            continue
        pa = Polygon(g.vertices[:, :2]).exterior
        pb = Polygon(f.vertices[:, :2]).exterior
        out.append(float(shapely.hausdorff_distance(pa, pb, densify=_HAUSDORFF_DENSIFY)))
    return np.asarray(out, dtype=np.float64)


def latency_stats(values_s: npt.ArrayLike) -> dict[str, float]:
    """Median, p90, p99 and max in milliseconds (NaN when empty).

    >>> latency_stats([0.001, 0.002, 0.003])["median_ms"]
    2.0
    """
    v = np.asarray(values_s, dtype=np.float64) * 1e3
    if v.size == 0:
        return {"median_ms": math.nan, "p90_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan}
    return {"median_ms": float(np.median(v)), "p90_ms": float(np.percentile(v, 90)),
            "p99_ms": float(np.percentile(v, 99)), "max_ms": float(v.max())}
