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

import numpy as np
import shapely
from shapely.geometry import Polygon

from mapping_service._ring import ring_next as _nxt
from mapping_service._ring import ring_prev as _prv
from mapping_service.acd import hull_indices

__all__ = [
    "WhittleResult",
    "whittle",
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
    ext = np.asarray(poly.exterior.coords)[:-1]
    holes = [np.asarray(r.coords)[:-1] for r in poly.interiors]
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
