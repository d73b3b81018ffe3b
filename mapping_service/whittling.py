"""The paper's whittling algorithm (Algorithm 1): a convex inner approximation.

``Whittle(V)`` starts from the convex hull of a polygon and, while a vertex
of the original polygon lies in the interior of the current convex polygon
``P``, intersects ``P`` with the half-plane ``H = {x : a^T (x - v) <= 0}``
found by ``MakeCut(v, P)``: the small QP minimising the squared hinge loss
``sum_i max(a^T (p_i - v), 0)^2`` over the vertices ``p_i`` of ``P``, with a
normalisation of ``a`` (without one, ``a = 0`` is optimal).

Two normalisations are offered, both solved exactly in closed form:

* ``"linear"`` -- the authors' 2023 QP (ANCHOR_FACTS): ``(v - c)^T a = delta``
  with ``c`` the centroid of ``P`` (the constraint is active at the optimum,
  since scaling ``a`` down lowers the loss). Writing ``a = a0 + s w`` with
  ``w`` orthogonal to ``v - c`` turns it into the one-dimensional convex
  piecewise-quadratic ``f(s) = sum max(alpha_i + s beta_i, 0)^2``; on each
  interval between the breakpoints ``-alpha_i / beta_i`` its derivative is
  linear, so the minimiser is the stationary point of the piece that is
  active there. It is found by Newton steps on the active set, which stop
  once the set repeats (the finite Newton method for squared-hinge losses,
  Keerthi & DeCoste, JMLR 6 (2005) 341-361, in one variable); if they have
  not settled after 16 steps every breakpoint interval is evaluated at once
  (exact, O(n^2) for n <= 64 vertices).
* ``"unit"`` -- ``|a| = 1``, the authors' later variant (they ran gradient
  descent on the unit circle). Here the global minimum is exact: between the
  angles where some ``a^T (p_i - v)`` changes sign the loss is the quadratic
  form ``a^T M a`` with ``M = sum_active d_i d_i^T``, whose stationary points
  on the circle are the eigenvectors of ``M``; the minimum over all arcs'
  eigenvectors and breakpoints is the global one.

The paper notes that containment in the input is not guaranteed: an edge of
the input can cross ``P`` with both of its end points outside ``P``.
:func:`whittle` therefore checks the result and, when it leaves the input,
repairs it: it cuts ``P`` along the line of a crossing edge (keeping the
input's side), choosing each time the crossing edge whose cut keeps the most
area, until no edge of the input crosses ``P``. Each cut removes one crossing
and none is created, so the repair ends after at most as many cuts as the
input has edges. The raw result and how far it left the input are reported.

Examples
--------
>>> from shapely.geometry import Polygon
>>> L = Polygon([(0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)])
>>> r = whittle(L)
>>> r.contained, round(r.area, 6) >= 2.0
(True, True)
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba
import numpy as np
import shapely
from shapely.geometry import Polygon

from mapping_service._ring import extent, hypot, insertion_sort
from mapping_service._ring import ring_next as _nxt
from mapping_service._ring import ring_prev as _prv
from mapping_service.acd import _k_monotone_hull, hull_indices

__all__ = [
    "WhittleResult",
    "whittle",
    "whittle_ring",
    "make_cut",
    "make_cut_linear",
    "make_cut_unit",
    "clip_convex",
    "halfspaces_of",
    "squared_hinge_loss",
]

log = logging.getLogger(__name__)


def squared_hinge_loss(a: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``sum_i max(a . d_i, 0)^2`` for directions a (m, 2) and offsets d (n, 2); (m,)."""
    return np.sum(np.maximum(np.atleast_2d(a) @ d.T, 0.0) ** 2, axis=1)


def make_cut_linear(v: np.ndarray, verts: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """MakeCut with the authors' linear normalisation ``(v - centre)^T a = 1``.

    Parameters
    ----------
    v : (2,) array
        The vertex to cut at (inside the convex polygon).
    verts : (n, 2) array
        Vertices of the current convex polygon.
    centre : (2,) array
        Its centroid.

    Returns
    -------
    (2,) array
        Unit normal ``a`` of the cut ``a^T (x - v) <= 0``.

    Raises
    ------
    ValueError
        If ``v`` coincides with ``centre`` (use :func:`make_cut_unit`).
    """
    g = np.asarray(v, float) - np.asarray(centre, float)
    gg = float(g @ g)
    if gg <= 0:
        raise ValueError("make_cut_linear: v equals the centre")
    a0 = g / gg
    w = np.array([-g[1], g[0]]) / math.sqrt(gg)
    d = np.asarray(verts, float) - v
    alpha = d @ a0
    beta = d @ w
    s = _newton_hinge(alpha, beta)
    if s is None:
        s = _enumerate_hinge(alpha, beta)
    a = a0 + s * w
    return a / math.hypot(float(a[0]), float(a[1]))


def _newton_hinge(alpha: np.ndarray, beta: np.ndarray) -> float | None:
    """Minimiser of ``sum max(alpha + s beta, 0)^2`` by Newton steps on its active set.

    The derivative is piecewise linear and non-decreasing, so Newton's method
    stops at the minimiser once the active set repeats (usually in 2-4
    steps). Returns None when it has not settled (then the caller
    enumerates all intervals).
    """
    s = 0.0
    prev = None
    for _ in range(16):
        act = alpha + s * beta > 0
        key = act.tobytes()
        if key == prev:
            return s
        ab = alpha[act]
        bb = beta[act]
        den = float(bb @ bb)
        if den <= 0:
            return None
        s = -float(ab @ bb) / den
        prev = key
    return None


def _enumerate_hinge(alpha: np.ndarray, beta: np.ndarray) -> float:
    """Exact minimiser of ``sum max(alpha + s beta, 0)^2`` over every breakpoint interval."""
    nz = np.abs(beta) > 1e-15 * (np.abs(alpha) + 1.0)
    bp = np.sort(-alpha[nz] / beta[nz])
    # One probe per interval (including the two unbounded ones).
    if bp.size:
        mids = np.concatenate([[bp[0] - 1.0], 0.5 * (bp[1:] + bp[:-1]), [bp[-1] + 1.0]])
        lo = np.concatenate([[-np.inf], bp])
        hi = np.concatenate([bp, [np.inf]])
    else:
        mids, lo, hi = np.zeros(1), np.array([-np.inf]), np.array([np.inf])
    act = (alpha[None, :] + mids[:, None] * beta[None, :]) > 0
    sab = (act * (alpha * beta)[None, :]).sum(axis=1)
    sbb = (act * (beta * beta)[None, :]).sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        root = np.where(sbb > 0, -sab / sbb, mids)
    root = np.clip(root, lo, hi)
    cand = np.concatenate([root[np.isfinite(root)], bp])
    vals = np.sum(np.maximum(alpha[None, :] + cand[:, None] * beta[None, :], 0.0) ** 2, axis=1)
    return float(cand[int(np.argmin(vals))])


def make_cut_unit(v: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """MakeCut with ``|a| = 1``: the exact global minimiser on the unit circle (2,)."""
    d = np.asarray(verts, float) - v
    d = d[np.einsum("ij,ij->i", d, d) > 0]
    if d.shape[0] == 0:
        return np.array([1.0, 0.0])
    ang = np.arctan2(d[:, 1], d[:, 0])
    bp = np.sort(np.mod(np.concatenate([ang + 0.5 * np.pi, ang - 0.5 * np.pi]), 2 * np.pi))
    nxt = np.concatenate([bp[1:], [bp[0] + 2 * np.pi]])
    mid = 0.5 * (bp + nxt)
    um = np.stack([np.cos(mid), np.sin(mid)], axis=1)
    act = (um @ d.T) > 0
    m = np.einsum("ki,ia,ib->kab", act.astype(float), d, d)
    # Eigenvectors of each 2x2 [[p, q], [q, r]] in closed form (angle of the principal axis).
    p, q, r = m[:, 0, 0], m[:, 0, 1], m[:, 1, 1]
    phi = 0.5 * np.arctan2(2 * q, p - r)
    eig = np.concatenate([phi, phi + 0.5 * np.pi, phi + np.pi, phi + 1.5 * np.pi])
    cand = np.concatenate([eig, bp])
    u = np.stack([np.cos(cand), np.sin(cand)], axis=1)
    vals = squared_hinge_loss(u, d)
    return u[int(np.argmin(vals))]


def make_cut(v: np.ndarray, verts: np.ndarray, normalisation: str = "linear") -> np.ndarray:
    """MakeCut(v, P): unit normal ``a`` of the half-plane ``a^T (x - v) <= 0`` (2,)."""
    if normalisation == "unit":
        return make_cut_unit(v, verts)
    if normalisation != "linear":
        raise ValueError(f"make_cut: normalisation {normalisation!r} is not one of "
                         "['linear', 'unit']")
    c = _centroid(verts)
    g = v - c
    scale = float((verts.max(axis=0) - verts.min(axis=0)).max()) if verts.size else 1.0
    if math.hypot(float(g[0]), float(g[1])) <= 1e-9 * max(scale, 1e-12):
        return make_cut_unit(v, verts)
    return make_cut_linear(v, verts, c)


def _centroid(v: np.ndarray) -> np.ndarray:
    x, y = v[:, 0], v[:, 1]
    xn, yn = _nxt(x), _nxt(y)
    cr = x * yn - xn * y
    a = cr.sum() * 0.5
    if abs(a) <= 1e-300:
        return v.mean(axis=0)
    return np.array([((x + xn) * cr).sum(), ((y + yn) * cr).sum()]) / (6.0 * a)


def halfspaces_of(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit outward normals A (k, 2) and offsets c (k,) of a CCW convex polygon v (k, 2)."""
    e = _nxt(v) - v
    ln = np.hypot(e[:, 0], e[:, 1])
    if not ln.all():
        keep = ln > 0
        e, v, ln = e[keep], v[keep], ln[keep]
    n = np.empty_like(e)
    n[:, 0] = e[:, 1] / ln
    n[:, 1] = -e[:, 0] / ln
    return n, n[:, 0] * v[:, 0] + n[:, 1] * v[:, 1]


def clip_convex(v: np.ndarray, a: np.ndarray, b: float) -> np.ndarray:
    """Intersection of the convex CCW polygon v (k, 2) with ``{x : a . x <= b}``; (m, 2)."""
    s = v @ a - b
    keep = s <= 0
    s2 = _nxt(s)
    v2 = _nxt(v)
    cross = (s * s2) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(cross, s / (s - s2), 0.0)
    ip = v + t[:, None] * (v2 - v)
    both = np.stack([v, ip], axis=1)
    mask = np.stack([keep, cross], axis=1)
    return both[mask]


def _area(v: np.ndarray) -> float:
    if v.shape[0] < 3:
        return 0.0
    x, y = v[:, 0], v[:, 1]
    return 0.5 * float(np.dot(x, _nxt(y)) - np.dot(y, _nxt(x)))


@dataclass(frozen=True, eq=False)
class WhittleResult:
    """Output of :func:`whittle`.

    Attributes
    ----------
    vertices : (k, 2) array
        Convex CCW polygon (after the repair); ``k == 0`` when nothing is left.
    raw_vertices : (k0, 2) array
        Algorithm 1's output before the repair.
    contained : bool
        Whether the raw output lies in the input: no input edge crosses its
        interior (beyond 1e-7 of the input's size) and its centroid is inside.
    outside_area_m2 : float
        Area of the raw output outside the input (only with ``measure``).
    outside_distance_m : float
        Largest distance from the raw output's boundary to the input (only
        with ``measure``; sampled at 1/50 of the output's size).
    cuts : int
        MakeCut half-planes applied.
    repair_cuts : int
        Half-planes added by the repair.
    """

    vertices: np.ndarray
    raw_vertices: np.ndarray
    contained: bool
    outside_area_m2: float
    outside_distance_m: float
    cuts: int
    repair_cuts: int

    @property
    def area(self) -> float:
        """Area of the (repaired) output, m^2."""
        return _area(self.vertices)

    @property
    def polygon(self) -> Polygon:
        """The (repaired) output as a shapely Polygon (empty when nothing is left)."""
        return Polygon(self.vertices) if self.vertices.shape[0] >= 3 else Polygon()


def _edges(rings: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Start and end points of every edge of the rings (exterior first, each (n, 2) open).

    Rings are oriented so the inside is on the left (exterior CCW, holes CW).
    """
    starts, ends = [], []
    for k, c in enumerate(rings):
        if (_area(c) > 0) != (k == 0):
            c = c[::-1]
        starts.append(c)
        ends.append(_nxt(c))
    if len(rings) == 1:
        return starts[0], ends[0]
    return np.concatenate(starts), np.concatenate(ends)


def _point_inside(ea: np.ndarray, eb: np.ndarray, pt: np.ndarray) -> bool:
    """Crossing-number test of ``pt`` against the closed rings given by edges ea-eb (m, 2)."""
    y0, y1 = ea[:, 1], eb[:, 1]
    straddle = (y0 > pt[1]) != (y1 > pt[1])
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = ea[:, 0] + (pt[1] - y0) * (eb[:, 0] - ea[:, 0]) / (y1 - y0)
    return bool(np.count_nonzero(straddle & (xc > pt[0])) % 2 == 1)


def _chord_lengths(a: np.ndarray, b: np.ndarray, hs_a: np.ndarray, hs_c: np.ndarray):
    """Length of each segment a-b (m, 2) inside the convex polygon {x : hs_a x <= hs_c}."""
    d = b - a
    num = hs_c[None, :] - a @ hs_a.T  # (m, k): slack at a
    den = d @ hs_a.T  # (m, k)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num / den
    enter = np.where(den < 0, t, -np.inf).max(axis=1)
    leave = np.where(den > 0, t, np.inf).min(axis=1)
    # Parallel edges outside a half-space never enter.
    outside_par = ((den == 0) & (num < 0)).any(axis=1)
    t0 = np.maximum(enter, 0.0)
    t1 = np.minimum(leave, 1.0)
    ln = np.where(outside_par, 0.0, np.maximum(t1 - t0, 0.0)) * np.linalg.norm(d, axis=1)
    return ln


def _outside(pv: np.ndarray, poly: Polygon) -> tuple[float, float]:
    """Area of convex polygon pv outside poly, and the largest distance of its boundary."""
    if pv.shape[0] < 3:
        return 0.0, 0.0
    pp = Polygon(pv)
    diff = pp.difference(poly)
    area = float(diff.area)
    if area <= 1e-9 * max(pp.area, 1e-300):
        return area, 0.0
    pts = [np.asarray(g.exterior.coords) for g in shapely.get_parts(diff)
           if isinstance(g, Polygon) and not g.is_empty]
    ring = np.vstack([pv, *pts]) if pts else pv
    dens = shapely.segmentize(pp.exterior, max(math.sqrt(pp.area) / 50.0, 1e-9))
    samples = np.vstack([ring, np.asarray(dens.coords)])
    dist = shapely.distance(shapely.points(samples), poly)
    return area, float(np.max(dist))


def whittle(
    poly: Polygon,
    normalisation: str = "linear",
    order: str = "deepest",
    repair: bool = True,
    measure: bool = False,
) -> WhittleResult:
    """Convex inner approximation of ``poly`` by Algorithm 1, repaired to stay inside.

    Parameters
    ----------
    poly : shapely Polygon
        Input polygon (holes allowed; their vertices are whittled too).
    normalisation : {"linear", "unit"}
        MakeCut normalisation (see the module docstring).
    order : {"deepest", "sequential"}
        ``"deepest"`` cuts first at the input vertex deepest inside ``P``
        (the authors' code); ``"sequential"`` visits the vertices in input
        order like Algorithm 1's loop.
    repair : bool
        Cut along crossing input edges when the raw result leaves the input.
    measure : bool
        Compute how far a non-contained raw result leaves the input (area and
        distance, with shapely; slower). Containment itself is always tested.

    Returns
    -------
    WhittleResult

    Raises
    ------
    ValueError
        On an empty or invalid polygon or an unknown option.
    """
    if not isinstance(poly, Polygon) or poly.is_empty or poly.area <= 0:
        raise ValueError("whittle: expected a non-empty Polygon with positive area")
    if order not in ("deepest", "sequential"):
        raise ValueError(f"whittle: order {order!r} is not one of ['deepest', 'sequential']")
    if normalisation not in ("linear", "unit"):
        raise ValueError(f"whittle: normalisation {normalisation!r} is not one of "
                         "['linear', 'unit']")
    ext = shapely.get_coordinates(poly.exterior)[:-1]
    holes = [shapely.get_coordinates(r)[:-1] for r in poly.interiors]
    if (not holes and normalisation == "linear" and not measure
            and ext.shape[0] <= _SCALAR_MAX_VERTICES):
        return _whittle_scalar(ext, order, repair)
    return _whittle_arrays(poly, ext, holes, normalisation, order, repair, measure)


def whittle_ring(
    ring: np.ndarray, normalisation: str = "linear", order: str = "deepest",
    repair: bool = True,
) -> WhittleResult:
    """:func:`whittle` of a hole-free polygon given as its ring (n, 2), without shapely.

    Same result as ``whittle(Polygon(ring), ...)``; small rings take the
    scalar path directly (no shapely object is built).

    Raises
    ------
    ValueError
        On a ring that is not (n >= 3, 2) finite with positive area, or an unknown option.
    """
    v = np.asarray(ring, dtype=np.float64)
    if v.ndim != 2 or v.shape[0] < 3 or v.shape[1] != 2 or not np.isfinite(v).all():
        raise ValueError("whittle_ring: expected a finite (n >= 3, 2) ring")
    if order not in ("deepest", "sequential"):
        raise ValueError(f"whittle: order {order!r} is not one of ['deepest', 'sequential']")
    if normalisation not in ("linear", "unit"):
        raise ValueError(f"whittle: normalisation {normalisation!r} is not one of "
                         "['linear', 'unit']")
    if _area(v) == 0:
        raise ValueError("whittle_ring: ring has zero area")
    if normalisation == "linear" and v.shape[0] <= _SCALAR_MAX_VERTICES:
        return _whittle_scalar(v, order, repair)
    return whittle(Polygon(v), normalisation=normalisation, order=order, repair=repair)


def _whittle_arrays(poly: Polygon, ext: np.ndarray, holes: list[np.ndarray],
                    normalisation: str, order: str, repair: bool, measure: bool
                    ) -> WhittleResult:
    """:func:`whittle` on NumPy arrays (any size, holes, both normalisations)."""
    scale = float(np.ptp(ext, axis=0).max())
    eps = 1e-9 * scale
    if not holes:
        # A convex input is its own hull: nothing to whittle, trivially contained.
        # Tested before the hull is built (most ACD pieces are convex already).
        ccw = ext if _area(ext) > 0 else ext[::-1]
        step = np.abs(_nxt(ccw) - ccw).max(axis=1)
        ccw = ccw[step > 1e-12 * scale]
        e_in = ccw - _prv(ccw)
        e_out = _nxt(ccw) - ccw
        turn = e_in[:, 0] * e_out[:, 1] - e_in[:, 1] * e_out[:, 0]
        tol = 1e-12 * scale * scale
        if ccw.shape[0] >= 3 and np.all(turn >= -tol):
            hull = ccw[turn > tol]  # the hull's corners: straight vertices dropped
            if hull.shape[0] >= 3:
                return WhittleResult(hull, hull.copy(), True, 0.0, 0.0, 0, 0)
    hidx = hull_indices(ext)
    if hidx is None or hidx.size < 3:
        raise ValueError("whittle: degenerate polygon")
    hull = ext[hidx]
    verts = np.concatenate([ext, *holes]) if holes else ext
    p = hull
    cuts = 0
    # Depth of each input vertex inside P: the smallest slack over P's
    # half-planes. Cutting by H gives min(depth, slack of H) exactly (a
    # half-plane made redundant by the cut has a larger slack than the
    # boundary), so depths are updated, not recomputed.
    hs_a, hs_c = halfspaces_of(p)
    depth = (hs_c[None, :] - verts @ hs_a.T).min(axis=1)
    depth[depth <= eps] = -np.inf
    for _ in range(4 * verts.shape[0] + 8):
        if p.shape[0] < 3:
            break
        if order == "deepest":
            i = int(np.argmax(depth))
            if depth[i] <= eps:
                break
        else:
            cand = np.flatnonzero(depth > eps)
            if cand.size == 0:
                break
            i = int(cand[0])
        v = verts[i]
        a = make_cut(v, p, normalisation)
        b = float(a @ v)
        p = clip_convex(p, a, b)
        depth = np.minimum(depth, b - verts @ a)
        depth[i] = -np.inf
        depth[depth <= eps] = -np.inf
        cuts += 1
    raw = p.copy()
    ea, eb = _edges([ext, *holes])
    repair_cuts = 0
    contained = True
    for _ in range(ea.shape[0] + 1):
        if p.shape[0] < 3:
            break
        hs_a, hs_c = halfspaces_of(p)
        # Chords on P's boundary (earlier repair cuts) must not count: erode P a little.
        chord = _chord_lengths(ea, eb, hs_a, hs_c - 1e-9 * scale)
        crossing = np.flatnonzero(chord > 1e-7 * scale)
        if crossing.size == 0:
            break
        contained = False
        if not repair:
            break
        best: tuple[float, np.ndarray] = (-1.0, p)
        for k in crossing:
            e = eb[k] - ea[k]
            n = np.array([e[1], -e[0]]) / np.linalg.norm(e)  # right normal: outside of poly
            q = clip_convex(p, n, float(n @ ea[k]))
            ar = _area(q)
            if ar > best[0]:
                best = (ar, q)
        p = best[1]
        repair_cuts += 1
    if contained and raw.shape[0] >= 3 and not _point_inside(ea, eb, _centroid(raw)):
        contained = False
        p = np.zeros((0, 2))
    if repair and p.shape[0] >= 3 and repair_cuts:
        if not _point_inside(ea, eb, _centroid(p)):
            p = np.zeros((0, 2))
    out_area, out_dist = _outside(raw, poly) if (measure and not contained) else (0.0, 0.0)
    if p.shape[0] >= 3 and _area(p) <= 0:
        p = np.zeros((0, 2))
    return WhittleResult(p, raw, bool(contained), out_area, out_dist, cuts, repair_cuts)


# --------------------------------------------------------------------------- compiled path
#
# ACD pieces and region polygons have 4-30 vertices, where each NumPy call
# costs more than the arithmetic it does (about 850 calls for one whittled
# stairs tread). The kernels below are the same algorithm written out vertex
# by vertex and compiled with numba: same formulas in the same order, same
# tolerances, same order of the cuts, and CPython's hypot (`_ring.hypot`), so
# they give what the interpreted list version of rounds 2-4 gave, bit for bit
# (checked on the 36 bench frames; the array path above is the independent
# reference in the tests). `whittle` uses them for hole-free inputs of up to
# `_SCALAR_MAX_VERTICES` vertices with the linear normalisation. Two rare
# cases leave the kernel and take the array path for the whole ring: a cut
# vertex at the centroid of P (MakeCut then needs the unit normalisation) and
# a hinge loss whose bisection finds no zero (then every interval is
# enumerated); neither occurs on the bench frames.

_SCALAR_MAX_VERTICES = 160

# Kernel status codes.
_OK = 0
_DEGENERATE = 1  # no convex hull (flat input)
_FALLBACK = 2  # needs the array path (unit-normalised cut or interval enumeration)


@numba.njit(cache=True)
def _k_area(xs: np.ndarray, ys: np.ndarray) -> float:
    n = xs.shape[0]
    s = 0.0
    for k in range(n):
        k1 = k + 1 if k + 1 < n else 0
        s += xs[k] * ys[k1] - ys[k] * xs[k1]
    return 0.5 * s


@numba.njit(cache=True)
def _k_centroid(xs: np.ndarray, ys: np.ndarray) -> tuple[float, float]:
    n = xs.shape[0]
    sa = 0.0
    sx = 0.0
    sy = 0.0
    for k in range(n):
        k1 = k + 1 if k + 1 < n else 0
        cr = xs[k] * ys[k1] - xs[k1] * ys[k]
        sa += cr
        sx += (xs[k] + xs[k1]) * cr
        sy += (ys[k] + ys[k1]) * cr
    a = 0.5 * sa
    if abs(a) <= 1e-300:
        tx = 0.0
        ty = 0.0
        for k in range(n):
            tx += xs[k]
            ty += ys[k]
        return tx / n, ty / n
    return sx / (6.0 * a), sy / (6.0 * a)


@numba.njit(cache=True)
def _k_halfspaces(xs: np.ndarray, ys: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Outward unit normals (nx, ny) and offsets c of a CCW convex ring (zero edges skipped)."""
    n = xs.shape[0]
    nx = np.empty(n)
    ny = np.empty(n)
    cs = np.empty(n)
    m = 0
    for k in range(n):
        k1 = k + 1 if k + 1 < n else 0
        ex = xs[k1] - xs[k]
        ey = ys[k1] - ys[k]
        ln = hypot(ex, ey)
        if ln > 0:
            ax = ey / ln
            ay = -ex / ln
            nx[m] = ax
            ny[m] = ay
            cs[m] = ax * xs[k] + ay * ys[k]
            m += 1
    return nx[:m], ny[:m], cs[:m]


@numba.njit(cache=True)
def _k_clip(xs: np.ndarray, ys: np.ndarray, ax: float, ay: float, b: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`clip_convex` of the ring (xs, ys)."""
    n = xs.shape[0]
    s = np.empty(n)
    for k in range(n):
        s[k] = xs[k] * ax + ys[k] * ay - b
    ox = np.empty(2 * n)  # each vertex gives itself and at most one crossing
    oy = np.empty(2 * n)
    m = 0
    for k in range(n):
        k1 = k + 1 if k + 1 < n else 0
        sk = s[k]
        if sk <= 0:
            ox[m] = xs[k]
            oy[m] = ys[k]
            m += 1
        s2 = s[k1]
        if sk * s2 < 0:
            t = sk / (sk - s2)
            ox[m] = xs[k] + t * (xs[k1] - xs[k])
            oy[m] = ys[k] + t * (ys[k1] - ys[k])
            m += 1
    return ox[:m], oy[:m]


@numba.njit(cache=True)
def _k_newton(alpha: np.ndarray, beta: np.ndarray) -> tuple[float, bool]:
    """:func:`_newton_hinge`: (minimiser, settled)."""
    n = alpha.shape[0]
    s = 0.0
    act = np.zeros(n, dtype=np.bool_)
    prev = np.zeros(n, dtype=np.bool_)
    for it in range(16):
        same = it > 0
        for k in range(n):
            a = alpha[k] + s * beta[k] > 0
            act[k] = a
            if a != prev[k]:
                same = False
        if same:
            return s, True
        sab = 0.0
        sbb = 0.0
        for k in range(n):
            if act[k]:
                sab += alpha[k] * beta[k]
                sbb += beta[k] * beta[k]
        if sbb <= 0:
            return 0.0, False
        s = -sab / sbb
        act, prev = prev, act
    return 0.0, False


@numba.njit(cache=True)
def _k_hinge_slope(alpha: np.ndarray, beta: np.ndarray, t: float) -> float:
    tot = 0.0
    for k in range(alpha.shape[0]):
        r = alpha[k] + t * beta[k]
        if r > 0:
            tot += r * beta[k]
    return tot


@numba.njit(cache=True)
def _k_sweep_hinge(alpha: np.ndarray, beta: np.ndarray) -> tuple[float, bool]:
    """Exact minimiser of ``sum max(alpha + s beta, 0)^2`` by bisection over its breakpoints.

    The half derivative ``g(s) = sum max(alpha + s beta, 0) beta`` is
    continuous, piecewise linear and non-decreasing: bisection on the sorted
    breakpoints ``-alpha_k / beta_k`` finds the interval holding its zero
    (each g evaluated afresh, O(n log n) in all), where g is linear and its
    zero is the stationary point of that interval's active set. Used when
    Newton on the active set cycles. Returns (minimiser, found): not found
    when g has no zero (not for a vertex inside the polygon).
    """
    n = alpha.shape[0]
    bps = np.empty(n)
    m = 0
    for k in range(n):
        if abs(beta[k]) > 1e-15 * (abs(alpha[k]) + 1.0):
            bps[m] = -alpha[k] / beta[k]
            m += 1
    insertion_sort(bps, m)  # a few dozen values
    lo_i = 0
    hi_i = m  # first breakpoint with g >= 0, by bisection
    while lo_i < hi_i:
        mid = (lo_i + hi_i) // 2
        if _k_hinge_slope(alpha, beta, bps[mid]) >= 0:
            hi_i = mid
        else:
            lo_i = mid + 1
    lo = bps[lo_i - 1] if lo_i > 0 else -np.inf
    hi = bps[lo_i] if lo_i < m else np.inf
    if lo == -np.inf and hi == np.inf:
        probe = 0.0
    elif lo == -np.inf:
        probe = hi - 1.0
    elif hi == np.inf:
        probe = lo + 1.0
    else:
        probe = 0.5 * (lo + hi)
    sab = 0.0
    sbb = 0.0
    for k in range(n):
        if alpha[k] + probe * beta[k] > 0:
            sab += alpha[k] * beta[k]
            sbb += beta[k] * beta[k]
    if sbb > 0:
        # Python's min(max(r, lo), hi): the first argument unless the second is beyond it.
        r = -sab / sbb
        if lo > r:
            r = lo
        if hi < r:
            r = hi
        return r, True
    if math.isfinite(hi):
        return hi, True
    return 0.0, False


@numba.njit(cache=True)
def _k_make_cut(vx: float, vy: float, xs: np.ndarray, ys: np.ndarray
                ) -> tuple[float, float, bool]:
    """:func:`make_cut` with the linear normalisation: unit normal (ax, ay), or False when
    the kernel cannot decide (vertex at the centroid, no zero of the hinge slope)."""
    cx, cy = _k_centroid(xs, ys)
    gx = vx - cx
    gy = vy - cy
    scale = extent(xs, ys)
    if hypot(gx, gy) <= 1e-9 * (scale if scale > 1e-12 else 1e-12):
        return 0.0, 0.0, False
    gg = gx * gx + gy * gy
    a0x = gx / gg
    a0y = gy / gg
    rg = math.sqrt(gg)
    wx = -gy / rg
    wy = gx / rg
    n = xs.shape[0]
    alpha = np.empty(n)
    beta = np.empty(n)
    for k in range(n):
        dx = xs[k] - vx
        dy = ys[k] - vy
        alpha[k] = dx * a0x + dy * a0y
        beta[k] = dx * wx + dy * wy
    s, ok = _k_newton(alpha, beta)
    if not ok:
        s, ok = _k_sweep_hinge(alpha, beta)
        if not ok:
            return 0.0, 0.0, False
    ax = a0x + s * wx
    ay = a0y + s * wy
    ln = hypot(ax, ay)
    return ax / ln, ay / ln, True


@numba.njit(cache=True)
def _k_chord(x0: float, y0: float, x1: float, y1: float,
             nx: np.ndarray, ny: np.ndarray, cs: np.ndarray) -> float:
    """:func:`_chord_lengths` of one segment against {x : n_k . x <= c_k}."""
    dx = x1 - x0
    dy = y1 - y0
    # The segment's parameter interval inside, [t0, t1] within [0, 1]; it only shrinks,
    # so the length is 0 as soon as it is empty.
    t0 = 0.0
    t1 = 1.0
    for k in range(cs.shape[0]):
        num = cs[k] - (x0 * nx[k] + y0 * ny[k])
        den = dx * nx[k] + dy * ny[k]
        if den < 0:
            t = num / den
            if t > t0:
                t0 = t
        elif den > 0:
            t = num / den
            if t < t1:
                t1 = t
        elif num < 0:
            return 0.0  # parallel to a half-plane's line and outside it
        if t0 >= t1:
            return 0.0
    return (t1 - t0) * hypot(dx, dy)


@numba.njit(cache=True)
def _k_inside(xs: np.ndarray, ys: np.ndarray, px: float, py: float) -> bool:
    """Crossing-number test of (px, py) against one closed ring."""
    n = xs.shape[0]
    inside = False
    for k in range(n):
        k1 = k + 1 if k + 1 < n else 0
        ya = ys[k]
        yb = ys[k1]
        if (ya > py) != (yb > py):
            xc = xs[k] + (py - ya) * (xs[k1] - xs[k]) / (yb - ya)
            if xc > px:
                inside = not inside
    return inside


@numba.njit(cache=True)
def _k_stack(xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    out = np.empty((xs.shape[0], 2))
    for k in range(xs.shape[0]):
        out[k, 0] = xs[k]
        out[k, 1] = ys[k]
    return out


@numba.njit(cache=True)
def _k_set_bit(bits: np.ndarray, i: int, h: int) -> None:
    bits[i, h >> 6] |= np.uint64(1) << np.uint64(h & 63)


@numba.njit(cache=True)
def _k_share_bit(bits: np.ndarray, i: int, j: int) -> bool:
    for w in range(bits.shape[1]):
        if bits[i, w] & bits[j, w]:
            return True
    return False


@numba.njit(cache=True)
def _k_whittle(ext: np.ndarray, deepest: bool, repair: bool):
    """:func:`whittle` of a hole-free ring ext (n, 2) with the linear normalisation.

    Returns (vertices (k, 2), raw vertices (k0, 2), contained, cuts, repair
    cuts, status); status ``_DEGENERATE`` or ``_FALLBACK`` leaves the rest
    undefined.
    """
    empty2 = np.zeros((0, 2))
    n = ext.shape[0]
    xs0 = np.empty(n)
    ys0 = np.empty(n)
    # The ring reversed (CW input): the hull test and the repair's edges run CCW.
    xr = np.empty(n)
    yr = np.empty(n)
    for k in range(n):
        xs0[k] = ext[k, 0]
        ys0[k] = ext[k, 1]
        xr[n - 1 - k] = ext[k, 0]
        yr[n - 1 - k] = ext[k, 1]
    scale = extent(xs0, ys0)
    eps = 1e-9 * scale
    area0 = _k_area(xs0, ys0)
    # Convex input: its own hull (as in `whittle`).
    cx = xs0 if area0 > 0 else xr
    cy = ys0 if area0 > 0 else yr
    keep_x = np.empty(n)
    keep_y = np.empty(n)
    m = 0
    lim = 1e-12 * scale
    for k in range(n):
        k1 = k + 1 if k + 1 < n else 0
        ddx = abs(cx[k1] - cx[k])
        ddy = abs(cy[k1] - cy[k])
        if (ddy if ddy > ddx else ddx) > lim:
            keep_x[m] = cx[k]
            keep_y[m] = cy[k]
            m += 1
    if m >= 3:
        tol = 1e-12 * scale * scale
        convex = True
        hx = np.empty(m)
        hy = np.empty(m)
        nh = 0
        for k in range(m):
            kp = k - 1 if k > 0 else m - 1
            k1 = k + 1 if k + 1 < m else 0
            t = ((keep_x[k] - keep_x[kp]) * (keep_y[k1] - keep_y[k])
                 - (keep_y[k] - keep_y[kp]) * (keep_x[k1] - keep_x[k]))
            if t < -tol:
                convex = False
                break
            if t > tol:
                hx[nh] = keep_x[k]
                hy[nh] = keep_y[k]
                nh += 1
        if convex and nh >= 3:
            return (_k_stack(hx[:nh], hy[:nh]), _k_stack(hx[:nh], hy[:nh]), True, 0, 0,
                    _OK)
    hidx = _k_monotone_hull(xs0, ys0)
    if hidx.shape[0] == 0:
        return empty2, empty2, False, 0, 0, _DEGENERATE
    px = np.empty(hidx.shape[0])
    py = np.empty(hidx.shape[0])
    for k in range(hidx.shape[0]):
        px[k] = xs0[hidx[k]]
        py[k] = ys0[hidx[k]]
    nx, ny, cs = _k_halfspaces(px, py)
    ninf = -np.inf
    depth = np.empty(n)
    # Bit h of beyond[i]: vertex i has a slack below sep_tol in half-plane h (the hull's
    # edges, then the cuts), a half-plane that holds P from then on (P only shrinks).
    # An input edge whose two ends share such a bit lies outside P shrunk by the
    # repair test's inset (1e-9 scale), so its chord there is zero: the test is skipped.
    sep_tol = 0.5e-9 * scale
    max_cuts = 4 * n + 8
    beyond = np.zeros((n, (cs.shape[0] + max_cuts) // 64 + 1), dtype=np.uint64)
    for i in range(n):
        d = np.inf
        for k in range(cs.shape[0]):
            s = cs[k] - (xs0[i] * nx[k] + ys0[i] * ny[k])
            if s < d:
                d = s
            if s < sep_tol:
                _k_set_bit(beyond, i, k)
        depth[i] = d if d > eps else ninf
    cut_bit = cs.shape[0]
    cuts = 0
    for _ in range(max_cuts):
        if px.shape[0] < 3:
            break
        i = -1
        if deepest:
            best = ninf
            for k in range(n):
                if depth[k] > best:
                    best = depth[k]
                    i = k
            if i < 0 or best <= eps:
                break
        else:
            for k in range(n):
                if depth[k] > eps:
                    i = k
                    break
            if i < 0:
                break
        vx = xs0[i]
        vy = ys0[i]
        ax, ay, ok = _k_make_cut(vx, vy, px, py)
        if not ok:
            return empty2, empty2, False, 0, 0, _FALLBACK
        b = ax * vx + ay * vy
        px, py = _k_clip(px, py, ax, ay, b)
        for k in range(n):
            dk = depth[k]
            if dk != ninf:
                s = b - (xs0[k] * ax + ys0[k] * ay)
                if s < sep_tol:
                    _k_set_bit(beyond, k, cut_bit)
                if s < dk:
                    dk = s
                depth[k] = dk if dk > eps else ninf
        depth[i] = ninf
        cut_bit += 1
        cuts += 1
    raw_x = px
    raw_y = py
    # Input edges with the inside on their left.
    ccw = area0 > 0
    ex = xs0 if ccw else xr
    ey = ys0 if ccw else yr
    repair_cuts = 0
    contained = True
    crossing = np.empty(n, dtype=np.int64)
    for _ in range(n + 1):
        if px.shape[0] < 3:
            break
        nx, ny, cs = _k_halfspaces(px, py)
        inset = 1e-9 * scale
        cs_in = np.empty(cs.shape[0])
        for k in range(cs.shape[0]):
            cs_in[k] = cs[k] - inset
        nc = 0
        for k in range(n):
            k1 = k + 1 if k + 1 < n else 0
            if (_k_share_bit(beyond, k, k1) if ccw
                    else _k_share_bit(beyond, n - 1 - k, n - 1 - k1)):
                continue
            if _k_chord(ex[k], ey[k], ex[k1], ey[k1], nx, ny, cs_in) > 1e-7 * scale:
                crossing[nc] = k
                nc += 1
        if nc == 0:
            break
        contained = False
        if not repair:
            break
        best_area = -1.0
        bx = px
        by = py
        for c in range(nc):
            k = crossing[c]
            k1 = k + 1 if k + 1 < n else 0
            dx = ex[k1] - ex[k]
            dy = ey[k1] - ey[k]
            ln = hypot(dx, dy)
            nxk = dy / ln
            nyk = -dx / ln
            qx, qy = _k_clip(px, py, nxk, nyk, nxk * ex[k] + nyk * ey[k])
            ar = _k_area(qx, qy) if qx.shape[0] >= 3 else 0.0
            if ar > best_area:
                best_area = ar
                bx = qx
                by = qy
        px = bx
        py = by
        repair_cuts += 1
    empty = False
    if contained and raw_x.shape[0] >= 3:
        gx, gy = _k_centroid(raw_x, raw_y)
        if not _k_inside(ex, ey, gx, gy):
            contained = False
            empty = True
    if not empty and repair and px.shape[0] >= 3 and repair_cuts:
        gx, gy = _k_centroid(px, py)
        if not _k_inside(ex, ey, gx, gy):
            empty = True
    if not empty and px.shape[0] >= 3 and _k_area(px, py) <= 0:
        empty = True
    out = empty2 if empty or px.shape[0] == 0 else _k_stack(px, py)
    return out, _k_stack(raw_x, raw_y), contained, cuts, repair_cuts, _OK


def _whittle_scalar(ext: np.ndarray, order: str, repair: bool) -> WhittleResult:
    """:func:`whittle` of a hole-free ring ext (n, 2) with the linear normalisation, compiled.

    Raises
    ------
    ValueError
        On a flat ring (no convex hull).
    """
    v = np.ascontiguousarray(ext, dtype=np.float64)
    out, raw, contained, cuts, repair_cuts, status = _k_whittle(v, order == "deepest", repair)
    if status == _DEGENERATE:
        raise ValueError("whittle: degenerate polygon")
    if status == _FALLBACK:
        return _whittle_arrays(Polygon(v), v, [], "linear", order, repair, False)
    return WhittleResult(out, raw, bool(contained), 0.0, 0.0, int(cuts), int(repair_cuts))
