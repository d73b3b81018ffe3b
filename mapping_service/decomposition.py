"""Convex foothold decomposition of planar polygons with holes.

The paper's two-stage process (Convex Polygon Decomposition section):
approximate convex decomposition (:mod:`mapping_service.acd`, after Lien &
Amato 2006) with concavity ``tau``, a filter dropping pieces under 0.1 m^2,
then the whittling algorithm (:mod:`mapping_service.whittling`) giving a
convex inner approximation of each piece. As in the authors' code, when
decomposition yields nothing usable the hull of the whole region is whittled.

Alternatives kept for evaluation:

* ``acd_method="coacd"`` -- CoACD (Wei et al., SIGGRAPH 2022) run on the
  polygon extruded to a thin prism; each convex part is projected to the
  plane and clipped to the polygon before whittling. Measured much slower
  (hundreds of ms per polygon, ANCHOR_FACTS and ``footholds bench
  decomposition``), so the project's 2D ACD is the default.
* :func:`exact_convex_partition` -- an exact partition: constrained Delaunay
  triangulation merged Hertel-Mehlhorn style (a diagonal is removed when both
  of its end angles stay convex), the benchmark's anchor. Hertel & Mehlhorn
  (1983) show it gives at most four times the minimum number of pieces.

Examples
--------
>>> from shapely.geometry import box
>>> square_with_hole = box(0, 0, 1, 1).difference(box(0.4, 0.4, 0.6, 0.6))
>>> polys = decompose_polygon(square_with_hole, DecompositionConfig())
>>> len(polys) >= 2
True
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numba
import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

from foothold_api.config import check_choice, check_nonnegative, check_positive
from foothold_api.errors import ConfigError
from foothold_api.messages import ConvexFoothold
from mapping_service._ring import columns, extent, hypot
from mapping_service._ring import ring_next as _nxt
from mapping_service.acd import acd_rings
from mapping_service.whittling import (
    _OK,
    _SCALAR_MAX_VERTICES,
    _k_whittle,
    _whittle_scalar,
    whittle,
    whittle_ring,
)

__all__ = [
    "DecompositionConfig",
    "DecomposedPolygon",
    "decompose_polygon",
    "decompose_polygon_detailed",
    "exact_convex_partition",
    "coacd_pieces",
    "clean_convex",
    "TrackingConfig",
    "FootholdTracker",
    "make_footholds",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DecompositionConfig:
    """ACD, area filter and whittling.

    Parameters
    ----------
    acd_method : {"acd", "coacd", "none"}
        ``"acd"``: the project's 2D ACD (default: fast, exact union);
        ``"coacd"``: CoACD on an extruded prism (slow; evaluation only);
        ``"none"``: whittle each polygon's hull directly.
    concavity_tau_m : float
        ACD concavity tolerance; the authors' 0.15 m (S3: 0.25).
    min_piece_area_m2 : float
        ACD pieces under this area are dropped; the paper's 0.1 m^2.
    min_piece_vertices : int
        ACD pieces with fewer vertices are dropped; the authors dropped pieces
        with 3 or fewer (4); 3 keeps large triangles.
    whittle_normalisation : {"linear", "unit"}
        MakeCut normalisation. ``"linear"`` (the authors' QP) kept 7 % more
        area than ``"unit"`` on random star polygons (tests/.../test_whittling).
    whittle_order : {"deepest", "sequential"}
    min_foothold_area_m2 : float
        Whittled polygons under this area are dropped (not in the paper: a
        10 x 10 cm square still holds a point foot).
    coacd_threshold : float
        CoACD concavity threshold (its default 0.05, relative to the mesh size).
    coacd_thickness_m : float
        Prism thickness for CoACD (ANCHOR_FACTS used 5 cm).
    """

    acd_method: str = "acd"
    concavity_tau_m: float = 0.15
    min_piece_area_m2: float = 0.1
    min_piece_vertices: int = 3
    whittle_normalisation: str = "linear"
    whittle_order: str = "deepest"
    min_foothold_area_m2: float = 0.01
    coacd_threshold: float = 0.05
    coacd_thickness_m: float = 0.05

    def __post_init__(self) -> None:
        o = "DecompositionConfig"
        check_choice(o, "acd_method", self.acd_method, ("acd", "coacd", "none"))
        check_nonnegative(o, "concavity_tau_m", self.concavity_tau_m)
        check_nonnegative(o, "min_piece_area_m2", self.min_piece_area_m2)
        if not 3 <= self.min_piece_vertices <= 64:
            raise ConfigError(f"{o}.min_piece_vertices must be in [3, 64]")
        check_choice(o, "whittle_normalisation", self.whittle_normalisation, ("linear", "unit"))
        check_choice(o, "whittle_order", self.whittle_order, ("deepest", "sequential"))
        check_nonnegative(o, "min_foothold_area_m2", self.min_foothold_area_m2)
        check_positive(o, "coacd_threshold", self.coacd_threshold)
        check_positive(o, "coacd_thickness_m", self.coacd_thickness_m)


@dataclass(frozen=True, eq=False)
class DecomposedPolygon:
    """Every stage's output for one polygon.

    Attributes
    ----------
    piece_rings : list of (n, 2) arrays or Polygon
        ACD pieces that passed the area and vertex filters, as CCW rings
        (the ACD's output; Polygons for ``acd_method="coacd"``/``"none"``).
    convex : list of (k, 2) arrays
        Whittled convex polygons (CCW), one per kept piece.
    raw_not_contained : int
        Pieces whose raw whittling output left the piece (then repaired).
    """

    piece_rings: list[np.ndarray | Polygon] = field(default_factory=list)
    convex: list[np.ndarray] = field(default_factory=list)
    raw_not_contained: int = 0

    @functools.cached_property
    def pieces(self) -> list[Polygon]:
        """The kept ACD pieces as shapely Polygons (built on first use)."""
        return [p if isinstance(p, Polygon) else Polygon(p) for p in self.piece_rings]


def clean_convex(v: np.ndarray, max_vertices: int = ConvexFoothold.MAX_VERTICES) -> np.ndarray:
    """Drop repeated and collinear corners of a convex CCW polygon (k, 2).

    Polygons with more than ``max_vertices`` corners are simplified by
    removing the corners whose removal loses the least area (a convex
    polygon with a corner removed stays convex and inside the original).
    Returns an empty (0, 2) array for a degenerate polygon. Compiled
    (:func:`_k_clean_convex`).
    """
    v = np.asarray(v, dtype=np.float64)
    if v.ndim != 2 or v.shape[0] < 3:
        return np.zeros((0, 2))
    return _k_clean_convex(np.ascontiguousarray(v), int(max_vertices))


@numba.njit(cache=True)
def _k_clean_convex(v: np.ndarray, max_vertices: int) -> np.ndarray:
    """:func:`clean_convex` of a (k >= 3, 2) float64 ring."""
    n = v.shape[0]
    xs, ys = columns(v)
    scale = extent(xs, ys)
    if not scale > 0:
        return np.zeros((0, 2))
    tol = 1e-9 * scale
    # Repeated corners first (a corner within tol of its successor goes), then straight ones.
    m = 0
    for k in range(n):
        k1 = k + 1 if k + 1 < n else 0
        if hypot(xs[k1] - xs[k], ys[k1] - ys[k]) > tol:
            xs[m] = xs[k]
            ys[m] = ys[k]
            m += 1
    n = m
    cross = np.empty(n)
    straight = np.zeros(n, dtype=np.bool_)
    for _ in range(n + 1):
        if n < 3:
            return np.zeros((0, 2))
        any_straight = False
        for k in range(n):
            kp = k - 1 if k > 0 else n - 1
            k1 = k + 1 if k + 1 < n else 0
            e1x = xs[k] - xs[kp]
            e1y = ys[k] - ys[kp]
            e2x = xs[k1] - xs[k]
            e2y = ys[k1] - ys[k]
            cr = e1x * e2y - e1y * e2x
            cross[k] = cr
            st = abs(cr) <= tol * (hypot(e1x, e1y) + hypot(e2x, e2y))
            straight[k] = st
            any_straight = any_straight or st
        if any_straight:
            m = 0
            for k in range(n):
                if not straight[k]:
                    xs[m] = xs[k]
                    ys[m] = ys[k]
                    m += 1
            n = m
        elif n > max_vertices:
            # Triangle area lost by removing each corner: the first smallest goes.
            kmin = 0
            for k in range(1, n):
                if abs(cross[k]) < abs(cross[kmin]):
                    kmin = k
            for k in range(kmin, n - 1):
                xs[k] = xs[k + 1]
                ys[k] = ys[k + 1]
            n -= 1
        else:
            break
    if n < 3:
        return np.zeros((0, 2))
    out = np.empty((n, 2))
    for k in range(n):
        out[k, 0] = xs[k]
        out[k, 1] = ys[k]
    return out


def _polygon_parts(geom: object) -> list[Polygon]:
    return [g for g in shapely.get_parts(geom) if isinstance(g, Polygon) and not g.is_empty]


def decompose_polygon_detailed(poly: Polygon, config: DecompositionConfig,
                               trusted: bool = False) -> DecomposedPolygon:
    """ACD, filters and whittling of one polygon (map-frame metres); see the module docstring.

    ``trusted=True`` skips the validity test of the input (for polygons valid by
    construction, such as GEOS buffer output); an invalid polygon then gives
    undefined pieces instead of a ValueError.
    """
    cfg = config
    kept: list[np.ndarray | Polygon]
    positive: set[int] = set()  # ids of kept ACD rings with a positive area
    if cfg.acd_method == "acd":
        # Rings straight from the ACD (CCW, so the shoelace area is the area).
        rings = acd_rings(poly, cfg.concavity_tau_m, min_area_m2=cfg.min_piece_area_m2,
                          check_valid=not trusted)
        kept = []
        for v in rings:
            if v.shape[0] >= cfg.min_piece_vertices:
                a = _area(v)
                if a >= cfg.min_piece_area_m2:
                    kept.append(v)
                    if a > 0:
                        positive.add(id(v))
    else:
        if cfg.acd_method == "coacd":
            pieces = coacd_pieces(poly, cfg.coacd_threshold, cfg.coacd_thickness_m)
        else:
            pieces = [orient(Polygon(poly.exterior), 1.0)] if len(poly.interiors) == 0 else []
        kept = [p for p in pieces if p.area >= cfg.min_piece_area_m2
                and len(p.exterior.coords) - 1 >= cfg.min_piece_vertices]
    fallback = not kept
    if fallback:
        # The authors' fallback: whittle the hull of the whole region.
        kept = [poly]
    convex: list[np.ndarray] = []
    raw_bad = 0
    for piece in kept:
        if isinstance(piece, Polygon):
            r = whittle(piece, normalisation=cfg.whittle_normalisation, order=cfg.whittle_order)
        elif (id(piece) in positive and cfg.whittle_normalisation == "linear"
              and piece.shape[0] <= _SCALAR_MAX_VERTICES):
            # An ACD ring (finite, CCW, its area just computed): whittle_ring's checks
            # hold, so straight to the compiled whittling and cleaning.
            w, _raw, contained, _c, _r, status = _k_whittle(
                np.ascontiguousarray(piece), cfg.whittle_order == "deepest", True)
            if status == _OK:
                raw_bad += not contained
                v = (_k_clean_convex(w, ConvexFoothold.MAX_VERTICES) if w.shape[0] >= 3
                     else w)
                if v.shape[0] >= 3 and _area(v) >= max(cfg.min_foothold_area_m2, 1e-12):
                    v.setflags(write=False)  # may be shared across frames (RegionCache)
                    convex.append(v)
                continue
            # Degenerate or a rare case of the array path: the checked route below.
            r = _whittle_scalar(piece, cfg.whittle_order, True)
        else:
            r = whittle_ring(piece, normalisation=cfg.whittle_normalisation,
                             order=cfg.whittle_order)
        raw_bad += not r.contained
        v = clean_convex(r.vertices)
        if v.shape[0] >= 3 and _area(v) >= max(cfg.min_foothold_area_m2, 1e-12):
            v.setflags(write=False)  # may be shared across frames (RegionCache)
            convex.append(v)
    return DecomposedPolygon([] if fallback else kept, convex, raw_bad)


def decompose_polygon(poly: Polygon, config: DecompositionConfig | None = None) -> list[np.ndarray]:
    """Convex footholds (list of (k, 2) CCW arrays) inside ``poly``."""
    return decompose_polygon_detailed(poly, config or DecompositionConfig()).convex


def _area(v: np.ndarray) -> float:
    if v.shape[0] <= 32:
        # Shoelace on lists: a few corners, where NumPy's per-call cost dominates.
        xs = v[:, 0].tolist()
        ys = v[:, 1].tolist()
        n = len(xs)
        return 0.5 * sum(xs[k] * ys[k + 1 - n] - ys[k] * xs[k + 1 - n] for k in range(n))
    x, y = v[:, 0], v[:, 1]
    return 0.5 * float(np.dot(x, _nxt(y)) - np.dot(y, _nxt(x)))


# --------------------------------------------------------------------------- exact partition


def exact_convex_partition(poly: Polygon) -> list[Polygon]:
    """Exact convex partition: triangulation merged Hertel-Mehlhorn style.

    The polygon (holes allowed) is triangulated (GEOS constrained Delaunay);
    then every diagonal is visited once, in order of decreasing length, and
    removed when the merged face stays convex at both of the diagonal's end
    points. The faces' union is the input.

    Returns
    -------
    list of Polygon
        Convex, counter-clockwise pieces.
    """
    tris = _polygon_parts(shapely.constrained_delaunay_triangles(poly))
    keys: dict[tuple[float, float], int] = {}
    pts: list[tuple[float, float]] = []

    def key(p: Sequence[float]) -> int:
        k = (float(p[0]), float(p[1]))
        if k not in keys:
            keys[k] = len(pts)
            pts.append(k)
        return keys[k]

    faces: dict[int, list[int]] = {}
    for f_id, t in enumerate(tris):
        ring = np.asarray(orient(t, 1.0).exterior.coords)[:-1]
        faces[f_id] = [key(p) for p in ring]
    xy = np.asarray(pts)
    edge_faces: dict[tuple[int, int], list[int]] = {}
    for f_id, ring in faces.items():
        for a, b in zip(ring, ring[1:] + ring[:1], strict=True):
            edge_faces.setdefault((min(a, b), max(a, b)), []).append(f_id)
    diagonals = [e for e, fs in edge_faces.items() if len(fs) == 2]
    diagonals.sort(key=lambda e: -float(np.linalg.norm(xy[e[0]] - xy[e[1]])))
    owner = {f: f for f in faces}

    def find(f: int) -> int:
        while owner[f] != f:
            owner[f] = owner[owner[f]]
            f = owner[f]
        return f

    for a, b in diagonals:
        f1, f2 = (find(f) for f in edge_faces[(a, b)])
        if f1 == f2:
            continue
        merged = _merge_faces(faces[f1], faces[f2], a, b)
        if merged is None or not _convex_at(xy, merged, (a, b)):
            continue
        faces[f1] = merged
        del faces[f2]
        owner[f2] = f1
    return [Polygon(xy[ring]) for ring in faces.values()]


def _merge_faces(r1: list[int], r2: list[int], a: int, b: int) -> list[int] | None:
    """Merge two CCW faces sharing edge a-b into one CCW ring."""
    def rotate_to_edge(r: list[int], u: int, w: int) -> list[int] | None:
        n = len(r)
        for i in range(n):
            if r[i] == u and r[(i + 1) % n] == w:
                return r[i + 1:] + r[:i + 1]  # starts at w, ends at u
        return None

    # In r1 the shared edge runs u -> w; in r2 it runs w -> u.
    for u, w in ((a, b), (b, a)):
        p1 = rotate_to_edge(r1, u, w)
        p2 = rotate_to_edge(r2, w, u)
        if p1 is not None and p2 is not None:
            # p1: w ... u ; p2: u ... w. Join w..u (p1) then p2 without its end points.
            return p1 + p2[1:-1]
    return None


def _convex_at(xy: np.ndarray, ring: list[int], verts: tuple[int, int]) -> bool:
    n = len(ring)
    for v in verts:
        idxs = [i for i in range(n) if ring[i] == v]
        for i in idxs:
            p0, p1, p2 = xy[ring[i - 1]], xy[ring[i]], xy[ring[(i + 1) % n]]
            cr = (p1[0] - p0[0]) * (p2[1] - p1[1]) - (p1[1] - p0[1]) * (p2[0] - p1[0])
            if cr < -1e-12 * max(float(np.ptp(xy, axis=0).max()), 1e-12) ** 2:
                return False
    return True


# --------------------------------------------------------------------------- CoACD


def coacd_pieces(poly: Polygon, threshold: float = 0.05, thickness_m: float = 0.05,
                 seed: int = 0) -> list[Polygon]:
    """CoACD on ``poly`` extruded to a prism; parts projected to xy and clipped to ``poly``.

    Raises
    ------
    ImportError
        When the optional ``coacd`` package is not installed.
    """
    import coacd

    tris = _polygon_parts(shapely.constrained_delaunay_triangles(poly))
    keys: dict[tuple[float, float], int] = {}
    pts: list[tuple[float, float]] = []
    faces = []
    for t in tris:
        ring = np.asarray(orient(t, 1.0).exterior.coords)[:-1]
        ids = []
        for p in ring:
            k = (float(p[0]), float(p[1]))
            if k not in keys:
                keys[k] = len(pts)
                pts.append(k)
            ids.append(keys[k])
        faces.append(ids)
    xy = np.asarray(pts)
    n = xy.shape[0]
    cx, cy = xy.mean(axis=0)
    top = np.column_stack([xy - (cx, cy), np.full(n, thickness_m)])
    bot = np.column_stack([xy - (cx, cy), np.zeros(n)])
    verts = np.vstack([bot, top])
    tri = [[f[0], f[2], f[1]] for f in faces] + [[f[0] + n, f[1] + n, f[2] + n] for f in faces]
    rings = [orient(poly, 1.0).exterior, *orient(poly, 1.0).interiors]
    for r in rings:
        ids = [keys[(float(p[0]), float(p[1]))] for p in np.asarray(r.coords)[:-1]]
        for a, b in zip(ids, ids[1:] + ids[:1], strict=True):
            tri.append([a, b, b + n])
            tri.append([a, b + n, a + n])
    coacd.set_log_level("error")
    mesh = coacd.Mesh(verts, np.asarray(tri, dtype=np.int32))
    parts = coacd.run_coacd(mesh, threshold=threshold, seed=seed)
    out: list[Polygon] = []
    for pv, _ in parts:
        p2 = np.asarray(pv)[:, :2] + (cx, cy)
        if p2.shape[0] < 3:
            continue
        hull = shapely.convex_hull(shapely.multipoints(p2))
        if not isinstance(hull, Polygon):
            continue
        for piece in _polygon_parts(hull.intersection(poly)):
            out.append(orient(piece, 1.0))
    return out


# --------------------------------------------------------------------------- ids and messages


@dataclass(frozen=True)
class TrackingConfig:
    """Foothold id persistence across frames.

    Parameters
    ----------
    min_iou : float
        A new foothold takes the id of the previous frame's foothold it
        overlaps most when their intersection over union is at least this.
    max_height_diff_m : float
        ... and their plane heights at the new centroid differ by less.
    """

    min_iou: float = 0.3
    max_height_diff_m: float = 0.05

    def __post_init__(self) -> None:
        o = "TrackingConfig"
        if not 0 < self.min_iou <= 1:
            raise ConfigError(f"{o}.min_iou must be in (0, 1], got {self.min_iou}")
        check_positive(o, "max_height_diff_m", self.max_height_diff_m)


class FootholdTracker:
    """Assigns ids that persist while a region persists (greedy IoU matching).

    State: the previous frame's footholds and the next fresh id. Matching is
    one-to-one, best IoU first, among pairs above ``min_iou`` whose planes
    agree within ``max_height_diff_m``.
    """

    def __init__(self, config: TrackingConfig | None = None) -> None:
        self.config = config or TrackingConfig()
        self._prev: list[tuple[int, Polygon, np.ndarray, float]] = []
        self._next_id = 1

    def reset(self) -> None:
        """Forget the previous frame (ids restart at 1)."""
        self._prev = []
        self._next_id = 1

    def assign(self, polys: Sequence[np.ndarray], planes: Sequence[tuple[np.ndarray, float]]
               ) -> list[int]:
        """Ids for this frame's convex polygons (k_i, 2) with planes (normal, offset)."""
        cur = [Polygon(p) for p in polys]
        ids = [-1] * len(cur)
        pairs = []
        if self._prev and cur:
            prev_polys = [q[1] for q in self._prev]
            tree = shapely.STRtree(prev_polys)
            for i, c in enumerate(cur):
                cen = np.asarray(c.centroid.coords[0])
                n, b = planes[i]
                z = (b - cen @ n[:2]) / n[2]
                for j in tree.query(c, predicate="intersects"):
                    pid, pp, pn, pb = self._prev[int(j)]
                    inter = c.intersection(pp).area
                    union = c.area + pp.area - inter
                    iou = inter / union if union > 0 else 0.0
                    zp = (pb - cen @ pn[:2]) / pn[2]
                    if iou >= self.config.min_iou and abs(z - zp) < self.config.max_height_diff_m:
                        pairs.append((iou, i, int(j)))
        pairs.sort(reverse=True)
        used_prev: set[int] = set()
        for _, i, j in pairs:
            if ids[i] != -1 or j in used_prev:
                continue
            ids[i] = self._prev[j][0]
            used_prev.add(j)
        for i in range(len(ids)):
            if ids[i] == -1:
                ids[i] = self._next_id
                self._next_id += 1
        self._prev = [(ids[i], cur[i], np.asarray(planes[i][0]), float(planes[i][1]))
                      for i in range(len(cur))]
        return ids


def make_footholds(polys: Sequence[np.ndarray], planes: Sequence[tuple[np.ndarray, float]],
                   ids: Sequence[int]) -> list[ConvexFoothold]:
    """ConvexFoothold messages from convex CCW polygons, their planes and ids.

    Polygons that :func:`clean_convex` returned (convex, CCW, no repeated or
    straight corners, at most ``MAX_VERTICES``) with a unit plane normal of
    positive z take the unvalidated fast path
    (:meth:`ConvexFoothold.from_trusted_polygon`, same result); anything else
    goes through the validating :meth:`ConvexFoothold.from_polygon`.
    """
    out = []
    kmax = ConvexFoothold.MAX_VERTICES
    for v, (n, b), fid in zip(polys, planes, ids, strict=True):
        n = np.asarray(n, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        area = _area(v) if v.ndim == 2 and v.shape[0] >= 3 and v.shape[1:] == (2,) else 0.0
        trusted = (
            3 <= v.shape[0] <= kmax and area > 0 and n.shape == (3,)
            and abs(float(n @ n) - 1.0) < 1e-9 and n[2] > 0 and math.isfinite(float(b))
            and 0 <= int(fid) < 2**63 and np.isfinite(v).all() and _strictly_convex(v)
        )
        if trusted:
            out.append(ConvexFoothold.from_trusted_polygon(v, n, float(b), int(fid), area))
        else:
            out.append(ConvexFoothold.from_polygon(v, normal=n, offset=b, foothold_id=int(fid)))
    return out


def _strictly_convex(v: np.ndarray) -> bool:
    """True when the CCW ring v (k, 2) turns left at every corner (no straight or repeated)."""
    xs = v[:, 0].tolist()
    ys = v[:, 1].tolist()
    n = len(xs)
    total = 0.0
    for k in range(n):
        k1 = k + 1 if k + 1 < n else 0
        px, py = xs[k] - xs[k - 1], ys[k] - ys[k - 1]
        ex, ey = xs[k1] - xs[k], ys[k1] - ys[k]
        cross = px * ey - py * ex
        if not cross > 0:
            return False
        total += math.atan2(cross, px * ex + py * ey)
    # All left turns and one full turn in total (a star polygon turns twice or more).
    return abs(total - 2.0 * math.pi) < 1e-6
