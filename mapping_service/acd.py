"""Approximate convex decomposition (ACD) of polygons with holes.

After Lien & Amato, "Approximate convex decomposition of polygons",
Computational Geometry 35 (2006) 100-123 (the paper's reference for its
decomposition step). A polygon is *tau-approximately convex* when it has no
hole and the concavity of each of its vertices is at most ``tau``; the
concavity of a vertex is its straight-line distance to the bridge (the
convex-hull edge that closes its pocket), Lien & Amato's SL-concavity.
Decomposition repeats, on a stack of pieces:

* a piece with holes is cut through its largest hole by the shortest pair of
  collinear chords that join the hole to the rest of the boundary (Lien &
  Amato resolve holes first, since a hole makes a polygon non-convex
  regardless of tau);
* otherwise the notch (reflex vertex) of largest concavity is resolved by a
  cut: either a diagonal to another reflex vertex that also splits that
  vertex's reflex angle (resolving two notches at once), or the bisector of
  the notch's angle up to the first boundary it meets; the candidate with the
  most concavity resolved per metre of cut wins (Lien & Amato's cut score,
  simplified to concavity / length).

Cuts of hole-free pieces split the boundary ring by index, so the pieces'
union equals the input up to the rounding of one inserted point per cut.

Examples
--------
>>> from shapely.geometry import Polygon, box
>>> ring = box(0, 0, 1, 1).difference(box(0.3, 0.3, 0.7, 0.7))
>>> pieces = approximate_convex_decomposition(ring, tau_m=0.05)
>>> len(pieces) >= 2, round(sum(p.area for p in pieces), 9)
(True, 0.84)
"""

from __future__ import annotations

import logging
import math

import numba
import numpy as np
import shapely
from shapely.geometry import LineString, MultiLineString, Polygon
from shapely.geometry.polygon import orient

from mapping_service._ring import columns, extent, hypot, insertion_sort, norm2
from mapping_service._ring import ring_next as _nxt
from mapping_service._ring import ring_prev as _prv

__all__ = [
    "approximate_convex_decomposition",
    "acd_rings",
    "vertex_concavity",
    "ring_of",
    "is_tau_convex",
    "hull_indices",
]

log = logging.getLogger(__name__)


_MAX_CUTS = 512
_N_HOLE_DIRECTIONS = 8
# Rows 2k and 2k + 1: direction k (angle pi k / 8) and its opposite.
_HOLE_RAYS = np.array([sgn * np.array([math.cos(math.pi * k / _N_HOLE_DIRECTIONS),
                                       math.sin(math.pi * k / _N_HOLE_DIRECTIONS)])
                       for k in range(_N_HOLE_DIRECTIONS) for sgn in (1.0, -1.0)])
_HOLE_RAYS.setflags(write=False)
_MAX_DIAGONAL_CANDIDATES = 6


def ring_of(poly: Polygon) -> np.ndarray:
    """(n, 2) counter-clockwise exterior vertices of ``poly`` (no closing repeat)."""
    # get_coordinates: the same float64 array as ``exterior.coords``, ~6x faster.
    v = shapely.get_coordinates(poly.exterior)[:-1]
    return v if _ring_area(v) >= 0 else v[::-1].copy()


def _turn(v: np.ndarray) -> np.ndarray:
    """Cross product of the incoming and outgoing edge at every vertex of ring v (n, 2)."""
    e_in = v - _prv(v)
    e_out = _nxt(v) - v
    return e_in[:, 0] * e_out[:, 1] - e_in[:, 1] * e_out[:, 0]


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points p (n, 2) to segments a-b (n, 2 each)."""
    ab = b - a
    ll = np.einsum("ij,ij->i", ab, ab)
    t = np.where(ll > 0, np.einsum("ij,ij->i", p - a, ab) / np.where(ll > 0, ll, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    d = p - (a + t[:, None] * ab)
    return np.sqrt(np.einsum("ij,ij->i", d, d))


def hull_indices(v: np.ndarray) -> np.ndarray | None:
    """Indices into v (n, 2) of its convex hull's corners, counter-clockwise; None if flat.

    Up to 32 points: Andrew's monotone chain in plain Python (a few
    microseconds; the per-call set-up of GEOS or Qhull dominates at this
    size), with turns below 1e-12 of the squared extent counted as straight.
    Larger inputs: GEOS (much faster than Qhull for a few hundred points),
    whose corners are input points, looked up exactly.
    """
    if v.shape[0] <= 32:
        return _monotone_chain(v)
    hull = shapely.convex_hull(shapely.multipoints(v))
    if not isinstance(hull, Polygon) or hull.is_empty:
        return None
    hc = shapely.get_coordinates(hull.exterior)[:-1]
    idx = _k_last_index_of(np.ascontiguousarray(v, dtype=np.float64), hc)
    if idx.size and idx.min() < 0:
        raise ValueError("hull_indices: a GEOS hull corner is not an input point")
    x, y = hc[:, 0], hc[:, 1]
    if float(np.dot(x, _nxt(y)) - np.dot(y, _nxt(x))) < 0:
        idx = idx[::-1]
    return idx


@numba.njit(cache=True)
def _k_last_index_of(v: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """For each point of pts (h, 2), the last index of an equal row of v (n, 2).

    (A dict from coordinates to index, built in order, keeps the last one too.)
    Every point must occur in v (GEOS's hull corners are input points).
    """
    out = np.empty(pts.shape[0], dtype=np.int64)
    for k in range(pts.shape[0]):
        x = pts[k, 0]
        y = pts[k, 1]
        found = -1
        for i in range(v.shape[0] - 1, -1, -1):
            if v[i, 0] == x and v[i, 1] == y:
                found = i
                break
        out[k] = found
    return out


@numba.njit(cache=True)
def _k_chain(xs: np.ndarray, ys: np.ndarray, order: np.ndarray, forward: bool, tol: float,
             out: np.ndarray) -> int:
    """One monotone chain over the points in ``order`` (or its reverse); its indices in
    out[:m], m returned."""
    n = order.shape[0]
    m = 0
    for r in range(n):
        i = order[r] if forward else order[n - 1 - r]
        xi = xs[i]
        yi = ys[i]
        while m >= 2:
            a = out[m - 2]
            b = out[m - 1]
            cr = (xs[b] - xs[a]) * (yi - ys[a]) - (ys[b] - ys[a]) * (xi - xs[a])
            if cr > tol:
                break
            m -= 1
        out[m] = i
        m += 1
    return m


@numba.njit(cache=True)
def _k_monotone_hull(xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Hull corner indices (int64, CCW from the lowest (x, y)); empty when flat."""
    n = xs.shape[0]
    empty = np.zeros(0, dtype=np.int64)
    if n == 0:
        return empty
    ext = extent(xs, ys)
    if not ext > 0:
        return empty
    tol = 1e-12 * ext * ext
    # Sorted by (x, y), ties in index order (Python's stable sort on that key), by
    # insertion: a few dozen points, and a hand loop compiles far faster than np.argsort.
    order = np.empty(n, dtype=np.int64)
    for k in range(n):
        xk = xs[k]
        yk = ys[k]
        j = k
        while j > 0 and (xs[order[j - 1]] > xk
                         or (xs[order[j - 1]] == xk and ys[order[j - 1]] > yk)):
            order[j] = order[j - 1]
            j -= 1
        order[j] = k
    lower = np.empty(n, dtype=np.int64)
    upper = np.empty(n, dtype=np.int64)
    nl = _k_chain(xs, ys, order, True, tol, lower)
    nu = _k_chain(xs, ys, order, False, tol, upper)
    if nl - 1 + nu - 1 < 3:
        return empty
    out = np.empty(nl + nu - 2, dtype=np.int64)
    for k in range(nl - 1):
        out[k] = lower[k]
    for k in range(nu - 1):
        out[nl - 1 + k] = upper[k]
    return out


def _monotone_chain(v: np.ndarray) -> np.ndarray | None:
    """Convex hull corner indices of a few points v (n, 2), counter-clockwise; None if flat."""
    h = _k_monotone_hull(np.ascontiguousarray(v[:, 0]), np.ascontiguousarray(v[:, 1]))
    return h if h.shape[0] else None


def vertex_concavity(v: np.ndarray) -> np.ndarray:
    """SL-concavity of every vertex of a simple CCW ring ``v`` (n, 2), metres.

    Hull vertices have concavity 0; a pocket vertex has its distance to the
    pocket's bridge.
    """
    n = v.shape[0]
    if n < 4:
        return np.zeros(n)
    e_in = v - _prv(v)
    e_out = _nxt(v) - v
    if np.all(e_in[:, 0] * e_out[:, 1] - e_in[:, 1] * e_out[:, 0] >= 0):
        return np.zeros(n)  # convex: every vertex is on the hull
    hull = hull_indices(v)
    if hull is None:
        return np.zeros(n)
    hv = np.roll(hull, -int(np.argmin(hull)))
    if np.any(np.diff(hv) <= 0):
        hv = np.sort(hull)
    return _k_pocket_distances(np.ascontiguousarray(v, dtype=np.float64),
                               np.ascontiguousarray(hv, dtype=np.int64))


@numba.njit(cache=True)
def _k_pocket_distances(v: np.ndarray, hv: np.ndarray) -> np.ndarray:
    """Distance of every vertex of ring v (n, 2) to the bridge of its pocket (compiled).

    ``hv`` are the hull corners' indices, increasing; a vertex between hull
    corners a and b (cyclically) gets its distance to the segment a-b (the
    formulas of :func:`_seg_dist`), hull corners 0.
    """
    n = v.shape[0]
    m = hv.shape[0]
    out = np.empty(n)
    k = -1  # last hull position with hv[k] <= i
    for i in range(n):
        while k + 1 < m and hv[k + 1] <= i:
            k += 1
        a = hv[k] if k >= 0 else hv[m - 1]
        b = hv[(k + 1) % m]
        abx = v[b, 0] - v[a, 0]
        aby = v[b, 1] - v[a, 1]
        ll = abx * abx + aby * aby
        t = ((v[i, 0] - v[a, 0]) * abx + (v[i, 1] - v[a, 1]) * aby) / ll if ll > 0 else 0.0
        t = t if t > 0.0 else 0.0  # np.clip(t, 0, 1)
        t = t if t < 1.0 else 1.0
        dx = v[i, 0] - (v[a, 0] + t * abx)
        dy = v[i, 1] - (v[a, 1] + t * aby)
        out[i] = math.sqrt(dx * dx + dy * dy)
    for j in range(m):
        out[hv[j]] = 0.0
    return out


def is_tau_convex(poly: Polygon, tau_m: float) -> bool:
    """True when ``poly`` has no hole and every vertex concavity is <= ``tau_m``."""
    if len(poly.interiors) > 0:
        return False
    c = vertex_concavity(ring_of(poly))
    return bool(c.size == 0 or c.max() <= tau_m)


def _ray_hits(origin: np.ndarray, d: np.ndarray, a: np.ndarray, b: np.ndarray):
    """Ray origin + t d against segments a-b (m, 2): (t, s) with NaN where no hit."""
    e = b - a
    den = d[0] * e[:, 1] - d[1] * e[:, 0]
    w = a - origin
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]) / den
        s = (w[:, 0] * d[1] - w[:, 1] * d[0]) / den
    bad = (np.abs(den) < 1e-300) | (s < -1e-12) | (s > 1 + 1e-12)
    t = np.where(bad, np.nan, t)
    return t, s


def _ray_hits_many(origin: np.ndarray, dirs: np.ndarray, a: np.ndarray, b: np.ndarray):
    """:func:`_ray_hits` for several directions dirs (r, 2) at once: (t, s), each (r, m)."""
    e = b - a
    dx = dirs[:, 0:1]
    dy = dirs[:, 1:2]
    den = dx * e[:, 1] - dy * e[:, 0]
    w = a - origin
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]) / den
        s = (w[:, 0] * dy - w[:, 1] * dx) / den
    bad = (np.abs(den) < 1e-300) | (s < -1e-12) | (s > 1 + 1e-12)
    t = np.where(bad, np.nan, t)
    return t, s


def _split_ring(v: np.ndarray, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
    """Split ring v at vertices i != j into the rings i..j and j..i (both inclusive)."""
    if i < j:
        return v[i:j + 1], np.concatenate([v[j:], v[:i + 1]])
    return np.concatenate([v[i:], v[:j + 1]]), v[j:i + 1]


def _segments_clear(v: np.ndarray, i: int, j: int) -> bool:
    """True if segment v[i]-v[j] meets no edge of ring v except the four incident ones."""
    n = v.shape[0]
    p, q = v[i], v[j]
    a = v
    b = _nxt(v)
    idx = np.arange(n)
    # Edge k joins v[k] and v[k+1]; skip edges touching i or j.
    skip = (idx == i) | ((idx + 1) % n == i) | (idx == j) | ((idx + 1) % n == j)

    def orient2(o: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return (x[..., 0] - o[..., 0]) * (y[..., 1] - o[..., 1]) - \
            (x[..., 1] - o[..., 1]) * (y[..., 0] - o[..., 0])

    d1 = orient2(p, q, a)
    d2 = orient2(p, q, b)
    d3 = orient2(a, b, p[None, :])
    d4 = orient2(a, b, q[None, :])
    scale = max(float(np.ptp(v[:, 0])), float(np.ptp(v[:, 1])), 1e-12)
    eps = 1e-12 * scale * scale
    hit = (d1 * d2 <= eps) & (d3 * d4 <= eps)
    return not bool(np.any(hit & ~skip))


def _in_wedge(v: np.ndarray, i: int, d: np.ndarray) -> bool:
    """True if direction d splits the (reflex) angle at vertex i into two angles <= 180 deg."""
    n = v.shape[0]
    e_in = v[i] - v[(i - 1) % n]
    e_out = v[(i + 1) % n] - v[i]
    c1 = e_out[0] * d[1] - e_out[1] * d[0]
    c2 = e_in[0] * d[1] - e_in[1] * d[0]
    return bool(c1 >= 0.0 and c2 >= 0.0)


def _bisector_cut(v: np.ndarray, i: int) -> tuple[np.ndarray, float] | None:
    """Cut ring v from reflex vertex i along its angle bisector; returns (ring points, length).

    The NumPy formulation; production uses the compiled :func:`_k_cut_notch`,
    which the tests check against this (and :func:`_in_wedge`,
    :func:`_segments_clear`, :func:`_split_ring`) bit for bit.
    """
    n = v.shape[0]
    e_in = v[i] - v[(i - 1) % n]
    e_out = v[(i + 1) % n] - v[i]
    u_in = e_in / max(np.linalg.norm(e_in), 1e-300)
    u_out = e_out / max(np.linalg.norm(e_out), 1e-300)
    # The interior of a CCW ring is on the left of each edge: the sum of the
    # two edges' left normals bisects the interior angle.
    left_in = np.array([-u_in[1], u_in[0]])
    left_out = np.array([-u_out[1], u_out[0]])
    d = left_in + left_out
    if np.linalg.norm(d) < 1e-12:
        d = -u_in
    d = d / np.linalg.norm(d)
    a = v
    b = _nxt(v)
    t, s = _ray_hits(v[i], d, a, b)
    ks = np.arange(n)
    t[(ks == i) | (ks == (i - 1) % n)] = np.nan
    scale = max(float(np.ptp(v[:, 0])), float(np.ptp(v[:, 1])), 1e-12)
    t[t <= 1e-9 * scale] = np.nan
    if np.all(np.isnan(t)):
        return None
    k = int(np.nanargmin(t))
    tk = float(t[k])
    sk = float(s[k])
    q = v[i] + tk * d
    return _insert_and_split_point(v, i, k, sk, q), tk


def _insert_and_split_point(v: np.ndarray, i: int, k: int, s: float, q: np.ndarray):
    """Ring with q on edge k (from v[k] to v[k+1]), then the index pair to split at."""
    n = v.shape[0]
    if s <= 1e-9:
        return v, i, k
    if s >= 1 - 1e-9:
        return v, i, (k + 1) % n
    w = np.insert(v, k + 1, q, axis=0)
    ii = i if i <= k else i + 1
    return w, ii, k + 1


@numba.njit(cache=True)
def _k_segments_clear(xs: np.ndarray, ys: np.ndarray, i: int, j: int, eps: float) -> bool:
    n = xs.shape[0]
    px = xs[i]
    py = ys[i]
    qx = xs[j]
    qy = ys[j]
    ux = qx - px
    uy = qy - py
    for k in range(n):
        k1 = k + 1 if k + 1 < n else 0
        if k == i or k1 == i or k == j or k1 == j:
            continue
        ax = xs[k]
        ay = ys[k]
        bx = xs[k1]
        by = ys[k1]
        d1 = ux * (ay - py) - uy * (ax - px)
        d2 = ux * (by - py) - uy * (bx - px)
        if d1 * d2 <= eps:
            ex = bx - ax
            ey = by - ay
            d3 = ex * (py - ay) - ey * (px - ax)
            d4 = ex * (qy - ay) - ey * (qx - ax)
            if d3 * d4 <= eps:
                return False
    return True


@numba.njit(cache=True)
def _k_in_wedge(xs: np.ndarray, ys: np.ndarray, i: int, dx: float, dy: float) -> bool:
    n = xs.shape[0]
    ip = (i - 1) % n
    i1 = (i + 1) % n
    c1 = (xs[i1] - xs[i]) * dy - (ys[i1] - ys[i]) * dx
    c2 = (xs[i] - xs[ip]) * dy - (ys[i] - ys[ip]) * dx
    return c1 >= 0.0 and c2 >= 0.0


def _cut_notch(v: np.ndarray, conc: np.ndarray, reflex: np.ndarray, r: int) -> list[np.ndarray]:
    """Resolve notch r of ring v; returns the two rings (or [] if no cut was found).

    The candidates (the reflex vertices of largest concavity and the nearest
    ones) are chosen here with NumPy's sorts; their tests, the bisector cut and
    the split are compiled (:func:`_k_cut_notch`), with the formulas of
    :func:`_in_wedge`, :func:`_segments_clear` and :func:`_bisector_cut` and the
    cut lengths as ``np.linalg.norm`` gives them (:func:`_ring.norm2`).
    """
    cand = np.flatnonzero(reflex)
    cand = cand[cand != r]
    if cand.size:
        order = np.argsort(-conc[cand])[:_MAX_DIAGONAL_CANDIDATES]
        # Also the nearest reflex vertices: short cuts score well.
        dist = np.linalg.norm(v[cand] - v[r], axis=1)
        near = np.argsort(dist)[:_MAX_DIAGONAL_CANDIDATES]
        sel = cand[np.unique(np.concatenate([order, near]))].astype(np.int64)
    else:
        sel = np.zeros(0, dtype=np.int64)
    r1, r2, ok = _k_cut_notch(np.ascontiguousarray(v, dtype=np.float64),
                              np.ascontiguousarray(conc, dtype=np.float64), r, sel)
    return [r1, r2] if ok else []


@numba.njit(cache=True)
def _k_cut_notch(v: np.ndarray, conc: np.ndarray, r: int, sel: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, bool]:
    """The best cut of notch r: a diagonal to a candidate in ``sel`` or the bisector.

    Returns the two rings (each (m, 2)) and True, or empty rings and False when
    no valid cut exists.
    """
    n = v.shape[0]
    xs, ys = columns(v)
    scale = _k_extent_floor(xs, ys)
    eps = 1e-12 * scale * scale
    have = False
    best = 0.0
    best_t = -1  # the diagonal's end; -1: the bisector
    conc_r = conc[r]
    for c in range(sel.shape[0]):
        t = sel[c]
        dx = xs[t] - xs[r]
        dy = ys[t] - ys[r]
        if dx == 0.0 and dy == 0.0:
            continue  # zero length
        if not (_k_in_wedge(xs, ys, r, dx, dy) and _k_in_wedge(xs, ys, t, -dx, -dy)):
            continue
        if (t - r) % n == 1 or (t - r) % n == n - 1:
            continue
        if not _k_segments_clear(xs, ys, r, t, eps):
            continue
        ln = norm2(dx, dy)
        if ln <= 0:
            continue
        score = (conc_r + conc[t]) / ln
        if not have or score > best:
            have = True
            best = score
            best_t = t
    # The bisector of the notch's angle, up to the first boundary it meets.
    ip = (r - 1) % n
    i1 = (r + 1) % n
    ein_x = xs[r] - xs[ip]
    ein_y = ys[r] - ys[ip]
    eout_x = xs[i1] - xs[r]
    eout_y = ys[i1] - ys[r]
    ln_in = norm2(ein_x, ein_y)
    ln_out = norm2(eout_x, eout_y)
    ln_in = 1e-300 if 1e-300 > ln_in else ln_in
    ln_out = 1e-300 if 1e-300 > ln_out else ln_out
    uin_x = ein_x / ln_in
    uin_y = ein_y / ln_in
    uout_x = eout_x / ln_out
    uout_y = eout_y / ln_out
    # The interior of a CCW ring is on the left of each edge: the sum of the two
    # edges' left normals bisects the interior angle.
    dx = -uin_y + -uout_y
    dy = uin_x + uout_x
    if norm2(dx, dy) < 1e-12:
        dx = -uin_x
        dy = -uin_y
    ld = norm2(dx, dy)
    dx = dx / ld
    dy = dy / ld
    lim = 1e-9 * scale
    k_hit = -1
    t_hit = 0.0
    s_hit = 0.0
    for k in range(n):
        if k == r or k == ip:
            continue
        k1 = k + 1 if k + 1 < n else 0
        ex = xs[k1] - xs[k]
        ey = ys[k1] - ys[k]
        den = dx * ey - dy * ex
        if abs(den) < 1e-300:
            continue
        wx = xs[k] - xs[r]
        wy = ys[k] - ys[r]
        tk = (wx * ey - wy * ex) / den
        sk = (wx * dy - wy * dx) / den
        if sk < -1e-12 or sk > 1 + 1e-12 or not tk > lim:
            continue
        if k_hit < 0 or tk < t_hit:  # the first of equal distances (np.nanargmin)
            k_hit = k
            t_hit = tk
            s_hit = sk
    w = v
    ii = r
    jj = best_t
    if k_hit >= 0:
        score = conc_r / (1e-12 if 1e-12 > t_hit else t_hit)
        if not have or score > best:
            have = True
            if s_hit <= 1e-9:
                jj = k_hit
            elif s_hit >= 1 - 1e-9:
                jj = (k_hit + 1) % n
            else:
                # The hit point inserted after vertex k_hit.
                w = np.empty((n + 1, 2))
                for k in range(k_hit + 1):
                    w[k, 0] = v[k, 0]
                    w[k, 1] = v[k, 1]
                w[k_hit + 1, 0] = v[r, 0] + t_hit * dx
                w[k_hit + 1, 1] = v[r, 1] + t_hit * dy
                for k in range(k_hit + 1, n):
                    w[k + 1, 0] = v[k, 0]
                    w[k + 1, 1] = v[k, 1]
                ii = r if r <= k_hit else r + 1
                jj = k_hit + 1
    empty = np.zeros((0, 2))
    m = w.shape[0]
    if not have or (jj - ii) % m == 0 or (jj - ii) % m == 1 or (jj - ii) % m == m - 1:
        return empty, empty, False
    # Split at ii != jj into the rings ii..jj and jj..ii (both ends included).
    lo = ii if ii < jj else jj
    hi = jj if ii < jj else ii
    inner = np.empty((hi - lo + 1, 2))
    for k in range(lo, hi + 1):
        inner[k - lo, 0] = w[k, 0]
        inner[k - lo, 1] = w[k, 1]
    outer = np.empty((m - (hi - lo) + 1, 2))
    q = 0
    for k in range(hi, m):
        outer[q, 0] = w[k, 0]
        outer[q, 1] = w[k, 1]
        q += 1
    for k in range(lo + 1):
        outer[q, 0] = w[k, 0]
        outer[q, 1] = w[k, 1]
        q += 1
    if ii < jj:
        return inner, outer, True
    return outer, inner, True


def _cyclic(ring: np.ndarray, i: int, j: int) -> np.ndarray:
    """Vertices i, i+1, ..., j of a ring (n, 2), wrapping around, both ends included."""
    if i <= j:
        return ring[i:j + 1]
    return np.concatenate([ring[i:], ring[:j + 1]])


def _insert_points(ring: np.ndarray, hits: list[tuple[int, float, np.ndarray]]
                   ) -> tuple[np.ndarray, list[int]] | None:
    """Insert points lying on ring edges; returns the new ring and each point's index.

    ``hits`` holds (edge k from vertex k to k+1, parameter s in [0, 1], point).
    A point at an edge end reuses that vertex. Returns None if two points
    fall on one edge or on one vertex.
    """
    n = ring.shape[0]
    if len({h[0] for h in hits}) != len(hits):
        return None
    vertex_of: dict[int, int] = {}
    inserted: list[tuple[int, int, np.ndarray]] = []  # (edge, hit number, point)
    for k, (e, sk, q) in enumerate(hits):
        if sk <= 1e-9:
            vertex_of[k] = e
        elif sk >= 1 - 1e-9:
            vertex_of[k] = (e + 1) % n
        else:
            inserted.append((e, k, q))
    inserted.sort(key=lambda t: t[0])
    idx = [0] * len(hits)
    if inserted:
        edges = [t[0] for t in inserted]
        # Point r (in edge order) goes after vertex e_r, behind the r points before it.
        for r, (e, k, _) in enumerate(inserted):
            idx[k] = e + 1 + r
        new_ring = np.insert(ring, np.asarray(edges) + 1, np.asarray([t[2] for t in inserted]),
                             axis=0)
    else:
        edges = []
        new_ring = ring
    for k, v in vertex_of.items():
        # Vertex v moves back by the number of points inserted after vertices before it.
        idx[k] = v + sum(1 for e in edges if e < v)
    if len(set(idx)) != len(idx):
        return None
    return new_ring, idx


def _splice_hole_cut(poly: Polygon, hole_k: int, hit_pairs, ext: np.ndarray,
                     holes: list[np.ndarray], hole_rings: np.ndarray) -> list[Polygon] | None:
    """Split ``poly`` by two chords from hole ``hole_k`` to the exterior, splicing rings.

    ``hit_pairs`` is [((hole edge, s, q), (exterior edge, s, p)) for the two
    chords], on the CCW-exterior / CW-hole orientation of ``poly``; ``ext``
    and ``holes`` are its rings' coordinates without the closing repeat and
    ``hole_rings`` its interior LinearRings (reused as the pieces' holes).
    Returns None when the splice does not apply (the caller falls back).
    """
    hole = holes[hole_k]
    o = _insert_points(ext, [hit_pairs[0][1], hit_pairs[1][1]])
    h = _insert_points(hole, [hit_pairs[0][0], hit_pairs[1][0]])
    if o is None or h is None:
        return None
    o_ring, (a1, a2) = o
    h_ring, (b1, b2) = h
    ring_a = np.concatenate([_cyclic(o_ring, a1, a2), _cyclic(h_ring, b2, b1)])
    ring_b = np.concatenate([_cyclic(o_ring, a2, a1), _cyclic(h_ring, b1, b2)])
    shell_a = shapely.linearrings(ring_a)
    shell_b = shapely.linearrings(ring_b)
    others = np.array([k for k in range(len(holes)) if k != hole_k], dtype=np.intp)
    in_a = np.zeros(others.size, dtype=bool)
    if others.size:
        first = np.array([holes[k][0] for k in others.tolist()])
        in_a = shapely.contains_xy(shapely.polygons(shell_a), first[:, 0], first[:, 1])
    # The other holes go, as the same LinearRings, to the piece holding their first point.
    pa = shapely.polygons(shell_a, holes=hole_rings[others[in_a]])
    pb = shapely.polygons(shell_b, holes=hole_rings[others[~in_a]])
    if not (pa.is_valid and pb.is_valid):
        return None
    area_a, area_b = pa.area, pb.area
    if area_a <= 0 or area_b <= 0 or abs(area_a + area_b - poly.area) > 1e-9 * poly.area:
        return None
    return [orient(pa, 1.0), orient(pb, 1.0)]


def _hole_cut(poly: Polygon) -> list[Polygon]:
    """Split a polygon with holes through its largest hole by two collinear chords.

    ``poly`` must be oriented (CCW exterior, CW holes: ``orient(poly, 1.0)``), as
    every polygon on :func:`acd_rings`'s stack is; the pieces come back oriented.
    """
    # Every ring's coordinates in one call (exterior first, closing repeats included),
    # and the holes' areas in one vectorised call: no shapely object per hole.
    rings_g = shapely.get_rings(poly)
    coords, ring_id = shapely.get_coordinates(rings_g, return_index=True)
    n_rings = rings_g.shape[0]
    counts = np.bincount(ring_id, minlength=n_rings)
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
    hole_rings = rings_g[1:]
    hole_polys = shapely.polygons(hole_rings)
    hole_k = int(np.argmax(shapely.area(hole_polys)))  # the first of equal largest
    hole = hole_polys[hole_k]
    c = shapely.get_coordinates(shapely.centroid(hole))[0]
    if not shapely.contains_xy(hole, c[0], c[1]):
        c = shapely.get_coordinates(shapely.point_on_surface(hole))[0]
    last = np.zeros(coords.shape[0], dtype=bool)
    last[starts + counts - 1] = True
    first_pt = np.zeros(coords.shape[0], dtype=bool)
    first_pt[starts] = True
    a = coords[~last]
    b = coords[~first_pt]
    # Ring of each edge, and the edge's index within its ring.
    ring_of_edge = ring_id[~last]
    local = np.arange(a.shape[0]) - np.repeat(starts - np.arange(n_rings), counts - 1)
    open_rings = [coords[s:s + m - 1] for s, m in zip(starts.tolist(), counts.tolist(),
                                                      strict=True)]
    scale = math.sqrt(max(poly.area, 1e-18))
    options = []
    # Every direction and its opposite against every edge at once: rows 2k and 2k + 1.
    t_all, s_all = _ray_hits_many(c, _HOLE_RAYS, a, b)
    # The two nearest hits ahead of every ray at once (the first of equal distances
    # by edge index), instead of a sort per ray.
    rows = np.arange(t_all.shape[0])
    tt = np.where(np.isfinite(t_all) & (t_all > 0), t_all, np.inf)
    near1 = np.argmin(tt, axis=1)
    t_near1 = tt[rows, near1]
    tt[rows, near1] = np.inf
    near2 = np.argmin(tt, axis=1)
    t_near2 = tt[rows, near2]
    two = np.isfinite(t_near2).tolist()  # at least two hits ahead
    near1_l = near1.tolist()
    near2_l = near2.tolist()
    for k in range(_N_HOLE_DIRECTIONS):
        d = _HOLE_RAYS[2 * k]
        chords = []
        hits = []
        for row, sgn in ((2 * k, 1.0), (2 * k + 1, -1.0)):
            if not two[row]:
                break
            first, second = near1_l[row], near2_l[row]
            chords.append((c + sgn * t_near1[row] * d, c + sgn * t_near2[row] * d))
            hits.append((first, second, s_all[row]))
        if len(chords) == 2:
            length = sum(float(np.linalg.norm(q - p)) for p, q in chords)
            options.append((length, chords, hits))
    # Two chords split the polygon only if they end on one ring; ending on the
    # exterior (the usual case) allows the fast ring splice.
    options = [o for o in options if ring_of_edge[o[2][0][1]] == ring_of_edge[o[2][1][1]]]
    options.sort(key=lambda o: (ring_of_edge[o[2][0][1]] != 0, o[0]))
    for _, chords, hits in options:
        if all(ring_of_edge[f] == hole_k + 1 and ring_of_edge[g] == 0 for f, g, _ in hits):
            pairs = [((int(local[f]), float(np.clip(sp[f], 0, 1)), q),
                      (int(local[g]), float(np.clip(sp[g], 0, 1)), p2))
                     for (f, g, sp), (q, p2) in zip(hits, chords, strict=True)]
            out = _splice_hole_cut(poly, hole_k, pairs, open_rings[0], open_rings[1:],
                                   hole_rings)
            if out is not None:
                return out
        ext = 1e-7 * scale
        lines = []
        for p, q in chords:
            u = (q - p) / max(float(np.linalg.norm(q - p)), 1e-300)
            lines.append(LineString([p - ext * u, q + ext * u]))
        noded = shapely.union_all([poly.boundary, MultiLineString(lines)])
        faces = [f for f in shapely.get_parts(shapely.polygonize([noded]))
                 if poly.contains(f.representative_point())]
        if len(faces) >= 2:
            tot = sum(f.area for f in faces)
            if abs(tot - poly.area) <= 1e-9 * poly.area:
                return [orient(f, 1.0) for f in faces]
    # Fallback: split along the hole's centroid line by half-planes (always succeeds).
    minx, miny, maxx, maxy = poly.bounds
    big = max(maxx - minx, maxy - miny) * 4 + 1.0
    half = shapely.geometry.box(c[0] - big, c[1] - big, c[0] + big, c[1])
    parts = [poly.intersection(half), poly.difference(half)]
    return [orient(q, 1.0) for g in parts for q in shapely.get_parts(g)
            if isinstance(q, Polygon) and q.area > 0]


def approximate_convex_decomposition(
    poly: Polygon, tau_m: float, min_area_m2: float = 0.0
) -> list[Polygon]:
    """Decompose a polygon with holes into tau-approximately convex pieces.

    Parameters
    ----------
    poly : shapely Polygon
        Simple polygon, possibly with holes (map-frame metres).
    tau_m : float
        Concavity tolerance (authors 0.15 m; S3 0.25).
    min_area_m2 : float
        Pieces smaller than this are dropped as soon as they appear (no
        sub-piece of them could pass an area filter at this size). 0 keeps
        every piece, so the pieces' union is the input.

    Returns
    -------
    list of shapely Polygon
        Hole-free, counter-clockwise pieces, each with concavity <= ``tau_m``.

    Raises
    ------
    ValueError
        On an empty or invalid polygon or a negative ``tau_m``.
    """
    return [Polygon(v) for v in acd_rings(poly, tau_m, min_area_m2)]


def acd_rings(poly: Polygon, tau_m: float, min_area_m2: float = 0.0,
              check_valid: bool = True) -> list[np.ndarray]:
    """:func:`approximate_convex_decomposition` returning the pieces' CCW rings (n, 2).

    The same pieces, as coordinate arrays (no shapely object per piece).
    ``check_valid=False`` skips the GEOS validity test for polygons valid by
    construction (the segmentation's margin buffers).
    """
    if not isinstance(poly, Polygon) or poly.is_empty:
        raise ValueError("approximate_convex_decomposition: expected a non-empty Polygon")
    if not tau_m >= 0:
        raise ValueError(f"approximate_convex_decomposition: tau_m must be >= 0, got {tau_m}")
    if check_valid and not poly.is_valid:
        raise ValueError("approximate_convex_decomposition: polygon is not valid")
    out: list[np.ndarray] = []
    # A hole-free input goes on the stack as its CCW ring (no shapely round trip).
    stack: list[Polygon | np.ndarray] = [orient(poly, 1.0) if len(poly.interiors) > 0
                                         else ring_of(poly)]
    cuts = 0
    while stack:
        item = stack.pop()
        if isinstance(item, Polygon):
            if item.area < min_area_m2:
                continue
            if len(item.interiors) > 0:
                stack.extend(_hole_cut(item))
                cuts += 1
                continue
            v = ring_of(item)
        else:
            v = item
            if _ring_area(v) < max(min_area_m2, 0.0) or v.shape[0] < 3:
                continue
        if v.shape[0] <= _SCALAR_MAX_VERTICES:
            w = _small_tau_convex(v, tau_m)
            if w is not None:
                if w.shape[0] >= 3:
                    out.append(w)
                continue
        v = _drop_duplicates(v)
        if v.shape[0] < 3:
            continue
        conc = vertex_concavity(v)
        turn = _turn(v)
        scale2 = max(float(np.ptp(v[:, 0])), float(np.ptp(v[:, 1])), 1e-12) ** 2
        reflex = turn < -1e-12 * scale2
        cr = np.where(reflex, conc, 0.0)
        if cr.size == 0 or cr.max() <= tau_m or cuts >= _MAX_CUTS:
            if cuts >= _MAX_CUTS and cr.size and cr.max() > tau_m:
                log.warning("ACD: cut budget exhausted; piece left with concavity %.3f", cr.max())
            out.append(v)
            continue
        r = int(np.argmax(cr))
        rings = _cut_notch(v, conc, reflex, r)
        if not rings:
            log.warning("ACD: no valid cut at notch %d (concavity %.3f)", r, cr[r])
            out.append(v)
            continue
        cuts += 1
        stack.extend(rings)
    return out


_SCALAR_MAX_VERTICES = 32


def _small_tau_convex(v: np.ndarray, tau_m: float) -> np.ndarray | None:
    """Ring v (n, 2) without repeated vertices when it is tau-convex, else None (small rings).

    The test of the ACD loop (:func:`_drop_duplicates`, :func:`vertex_concavity`
    of the reflex vertices against ``tau_m``), compiled
    (:func:`_k_small_tau_convex`): most pieces and regions pass it, and at a
    few vertices NumPy's per-call cost is most of the time. A ring with fewer
    than 3 distinct vertices comes back as it is (the caller drops it).
    """
    keep, status = _k_small_tau_convex(np.ascontiguousarray(v, dtype=np.float64), tau_m)
    if status == 1:
        return None
    return v if keep.shape[0] == v.shape[0] else v[keep]


@numba.njit(cache=True)
def _k_small_tau_convex(v: np.ndarray, tau_m: float) -> tuple[np.ndarray, int]:
    """(indices of the distinct vertices, 0 = tau-convex or degenerate / 1 = not)."""
    n0 = v.shape[0]
    xs, ys = columns(v)
    scale = _k_extent_floor(xs, ys)
    lim = 1e-12 * scale
    keep = np.empty(n0, dtype=np.int64)
    n = 0
    for k in range(n0):
        k1 = k + 1 if k + 1 < n0 else 0
        if hypot(xs[k] - xs[k1], ys[k] - ys[k1]) > lim:
            keep[n] = k
            n += 1
    keep = keep[:n]
    if n < 3:
        return keep, 0
    if n < n0:
        wx = np.empty(n)
        wy = np.empty(n)
        for k in range(n):
            wx[k] = xs[keep[k]]
            wy[k] = ys[keep[k]]
        xs = wx
        ys = wy
    s1 = _k_extent_floor(xs, ys)
    scale2 = s1 * s1
    n_reflex = 0
    reflex = np.empty(n, dtype=np.int64)
    for k in range(n):
        kp = k - 1 if k > 0 else n - 1
        k1 = k + 1 if k + 1 < n else 0
        t = ((xs[k] - xs[kp]) * (ys[k1] - ys[k]) - (ys[k] - ys[kp]) * (xs[k1] - xs[k]))
        if t < -1e-12 * scale2:
            reflex[n_reflex] = k
            n_reflex += 1
    if n_reflex == 0 or n < 4:
        return keep, 0  # convex, or vertex_concavity is zero below 4 vertices
    hull = _k_monotone_hull(xs, ys)
    m = hull.shape[0]
    if m == 0:
        return keep, 0
    hv = np.empty(m, dtype=np.int64)
    for k in range(m):
        hv[k] = hull[k]
    insertion_sort(hv, m)
    on_hull = np.zeros(n, dtype=np.bool_)
    for k in range(m):
        on_hull[hv[k]] = True
    j = 0
    for r in range(n_reflex):
        k = reflex[r]
        if on_hull[k]:
            continue
        while j + 1 < m and hv[j + 1] <= k:
            j += 1
        if hv[j] <= k:
            a = hv[j]
            b = hv[(j + 1) % m]
        else:
            a = hv[m - 1]
            b = hv[0]
        ax = xs[a]
        ay = ys[a]
        ex = xs[b] - ax
        ey = ys[b] - ay
        ll = ex * ex + ey * ey
        t = ((xs[k] - ax) * ex + (ys[k] - ay) * ey) / ll if ll > 0 else 0.0
        if 0.0 > t:  # Python's min(max(t, 0.0), 1.0)
            t = 0.0
        if 1.0 < t:
            t = 1.0
        dx = xs[k] - (ax + t * ex)
        dy = ys[k] - (ay + t * ey)
        if math.sqrt(dx * dx + dy * dy) > tau_m:
            return keep, 1
    return keep, 0


@numba.njit(cache=True)
def _k_extent_floor(xs: np.ndarray, ys: np.ndarray) -> float:
    """``max(max(xs) - min(xs), max(ys) - min(ys), 1e-12)`` (Python's max: first of equals)."""
    e = extent(xs, ys)
    if 1e-12 > e:
        e = 1e-12
    return e


def _ring_area(v: np.ndarray) -> float:
    x, y = v[:, 0], v[:, 1]
    return 0.5 * float(np.dot(x, _nxt(y)) - np.dot(y, _nxt(x)))


def _drop_duplicates(v: np.ndarray) -> np.ndarray:
    """Remove consecutive duplicate vertices of ring v."""
    d = np.linalg.norm(v - _nxt(v), axis=1)
    scale = max(float(np.ptp(v[:, 0])), float(np.ptp(v[:, 1])), 1e-12)
    return v[d > 1e-12 * scale]
