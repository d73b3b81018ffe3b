"""Whittling (Algorithm 1): convexity, containment after repair, MakeCut optimality.

The paper notes that whittling does not guarantee containment. The raw
failure rate is measured here on random star polygons (very non-convex) and
on tau-approximately convex ACD pieces (what the pipeline feeds it); the
rates are logged and the repaired output is always checked against shapely.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
from scipy.optimize import minimize_scalar
from segmentation_test_polygons import blocky_region, is_convex_ccw, star_polygon
from shapely.geometry import Polygon, box

from mapping_service.acd import approximate_convex_decomposition
from mapping_service.whittling import (
    clip_convex,
    make_cut_linear,
    make_cut_unit,
    squared_hinge_loss,
    whittle,
)

log = logging.getLogger(__name__)


def _contained(inner: np.ndarray, outer: Polygon) -> bool:
    if inner.shape[0] < 3:
        return True
    p = Polygon(inner)
    return p.difference(outer).area <= 1e-9 * max(p.area, 1e-12)


@pytest.mark.parametrize("normalisation", ["linear", "unit"])
@pytest.mark.parametrize("order", ["deepest", "sequential"])
def test_random_stars_convex_and_contained(normalisation: str, order: str) -> None:
    rng = np.random.default_rng(11)
    n_raw_fail = 0
    n = 0
    for _ in range(60):
        poly = star_polygon(rng, int(rng.integers(5, 25)))
        if not poly.is_valid:
            continue
        n += 1
        r = whittle(poly, normalisation=normalisation, order=order, measure=True)
        assert r.vertices.shape[0] >= 3
        assert is_convex_ccw(r.vertices)
        assert _contained(r.vertices, poly)
        # The raw-containment flag agrees with shapely.
        assert r.contained == _contained(r.raw_vertices, poly)
        if not r.contained:
            n_raw_fail += 1
            assert r.outside_area_m2 > 0 and r.outside_distance_m > 0
    log.info("whittle %s/%s: raw output left %d of %d star polygons", normalisation, order,
             n_raw_fail, n)
    # Containment is not guaranteed (the paper): these polygons do make it fail.
    assert n_raw_fail > 0


def test_acd_pieces_convex_and_contained() -> None:
    rng = np.random.default_rng(5)
    total = fails = 0
    for _ in range(10):
        region = blocky_region(rng)
        for piece in approximate_convex_decomposition(region, 0.15):
            if piece.area < 1e-3:
                continue
            r = whittle(piece, measure=True)
            total += 1
            fails += not r.contained
            assert is_convex_ccw(r.vertices)
            assert _contained(r.vertices, piece)
            assert r.area > 0
    log.info("whittle on ACD pieces: raw output left %d of %d pieces", fails, total)
    assert total > 20


def test_convex_input_is_returned_whole() -> None:
    poly = Polygon([(0, 0), (2, 0), (3, 1), (1, 2)])
    r = whittle(poly)
    assert r.cuts == 0 and r.repair_cuts == 0 and r.contained
    assert abs(r.area - poly.area) <= 1e-12


def test_l_shape_keeps_the_larger_rectangle_side() -> None:
    # L of two 2x1 arms: the best single cut through the reflex corner keeps area >= 2.
    poly = Polygon([(0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)])
    r = whittle(poly)
    assert r.contained and _contained(r.vertices, poly)
    assert r.area >= 2.0 - 1e-9


def test_square_with_hole_whittled_directly() -> None:
    poly = box(0, 0, 2, 2).difference(box(0.8, 0.8, 1.2, 1.2))
    r = whittle(poly)
    assert _contained(r.vertices, poly)
    assert is_convex_ccw(r.vertices)
    assert r.area > 0.5


def test_make_cut_unit_is_global_minimum() -> None:
    rng = np.random.default_rng(3)
    th = np.linspace(0, 2 * np.pi, 20001)
    dirs = np.c_[np.cos(th), np.sin(th)]
    for _ in range(30):
        verts = rng.normal(size=(int(rng.integers(3, 12)), 2))
        v = verts.mean(axis=0) + 0.1 * rng.normal(size=2)
        a = make_cut_unit(v, verts)
        assert abs(np.linalg.norm(a) - 1) < 1e-12
        best = squared_hinge_loss(dirs, verts - v).min()
        assert squared_hinge_loss(a, verts - v)[0] <= best + 1e-12


def test_make_cut_linear_matches_scalar_minimiser() -> None:
    rng = np.random.default_rng(4)
    for _ in range(30):
        verts = rng.normal(size=(int(rng.integers(3, 12)), 2))
        c = verts.mean(axis=0)
        v = c + 0.3 * rng.normal(size=2)
        g = v - c
        a0 = g / (g @ g)
        w = np.array([-g[1], g[0]]) / np.linalg.norm(g)
        d = verts - v

        def f(s: float, d: np.ndarray = d, a0: np.ndarray = a0, w: np.ndarray = w) -> float:
            return float(np.sum(np.maximum(d @ (a0 + s * w), 0.0) ** 2))

        ref = minimize_scalar(f, bounds=(-1e3, 1e3), method="bounded",
                              options={"xatol": 1e-12, "maxiter": 2000})
        a = make_cut_linear(v, verts, c)
        # Undo the normalisation: the constrained optimum is a / (g . a) * 1.
        a_scaled = a / (g @ a)
        assert f(float((a_scaled - a0) @ w)) <= ref.fun * (1 + 1e-7) + 1e-15


def test_newton_and_enumeration_agree() -> None:
    from mapping_service.whittling import _enumerate_hinge, _newton_hinge

    rng = np.random.default_rng(8)
    n_newton = 0
    for _ in range(300):
        k = int(rng.integers(3, 30))
        alpha = rng.normal(size=k)
        beta = rng.normal(size=k)
        # Bounded below on both sides: some beta of each sign (as for an interior vertex).
        beta[0], beta[1] = abs(beta[0]), -abs(beta[1])
        alpha[0] = alpha[1] = 0.5

        def f(s: float, alpha: np.ndarray = alpha, beta: np.ndarray = beta) -> float:
            return float(np.sum(np.maximum(alpha + s * beta, 0) ** 2))

        se = _enumerate_hinge(alpha, beta)
        sn = _newton_hinge(alpha, beta)
        if sn is not None:
            n_newton += 1
            assert f(sn) <= f(se) + 1e-12 * (1 + f(se))
    assert n_newton > 250


def test_clip_convex_against_shapely() -> None:
    rng = np.random.default_rng(9)
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    for _ in range(50):
        ang = rng.uniform(0, 2 * np.pi)
        a = np.array([np.cos(ang), np.sin(ang)])
        b = float(rng.uniform(-0.5, 1.5))
        out = clip_convex(sq, a, b)
        big = 10.0
        perp = np.array([-a[1], a[0]])
        base = a * b
        half = Polygon([base + big * perp, base - big * perp, base - big * perp - big * a,
                        base + big * perp - big * a])
        ref = Polygon(sq).intersection(half).area
        got = Polygon(out).area if out.shape[0] >= 3 else 0.0
        assert abs(got - ref) <= 1e-12


def test_bad_input() -> None:
    with pytest.raises(ValueError):
        whittle(Polygon())
    with pytest.raises(ValueError):
        whittle(box(0, 0, 1, 1), normalisation="l2")
    with pytest.raises(ValueError):
        whittle(box(0, 0, 1, 1), order="random")


def test_scalar_path_matches_the_array_path() -> None:
    """The list-based whittling of small rings gives the NumPy path's polygons.

    Same algorithm and tolerances, different rounding: on random star
    polygons (no ties) every output agrees to 1e-9 of the input's area, in
    shape, containment flag and cut count.
    """
    from mapping_service.whittling import _whittle_arrays, _whittle_scalar

    rng = np.random.default_rng(23)
    n = 0
    for k in range(190):
        # Mostly small rings (ACD pieces), some up to the scalar path's limit.
        size = int(rng.integers(4, 30)) if k < 150 else int(rng.integers(30, 160))
        poly = star_polygon(rng, size)
        if not poly.is_valid:
            continue
        ext = np.asarray(poly.exterior.coords)[:-1]
        if n % 2:
            ext = ext[::-1].copy()  # clockwise input too
        n += 1
        for order in ("deepest", "sequential"):
            for repair in (True, False):
                a = _whittle_arrays(poly, ext, [], "linear", order, repair, False)
                b = _whittle_scalar(ext, order, repair)
                assert (a.contained, a.cuts, a.repair_cuts) == (b.contained, b.cuts,
                                                               b.repair_cuts)
                assert a.polygon.symmetric_difference(b.polygon).area <= 1e-9 * poly.area
                assert Polygon(a.raw_vertices).symmetric_difference(
                    Polygon(b.raw_vertices)).area <= 1e-9 * poly.area
    assert n > 120


def test_whittle_ring_equals_whittle_of_the_polygon() -> None:
    from mapping_service.whittling import whittle_ring

    rng = np.random.default_rng(29)
    for _ in range(40):
        poly = star_polygon(rng, int(rng.integers(5, 20)))
        if not poly.is_valid:
            continue
        ring = np.asarray(poly.exterior.coords)[:-1]
        a, b = whittle(poly), whittle_ring(ring)
        assert np.array_equal(a.vertices, b.vertices) and a.contained == b.contained
    with pytest.raises(ValueError):
        whittle_ring(np.zeros((2, 2)))
    with pytest.raises(ValueError):
        whittle_ring(np.array([[0.0, 0.0], [1.0, np.nan], [0.0, 1.0]]))
    with pytest.raises(ValueError):
        whittle_ring(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]))


def test_bisection_hinge_minimiser_matches_enumeration() -> None:
    from mapping_service.whittling import _enumerate_hinge, _k_sweep_hinge

    rng = np.random.default_rng(31)
    for k in range(300):
        n = int(rng.integers(2, 25))
        alpha = rng.normal(size=n)
        beta = rng.normal(size=n)
        if k % 3 == 0:
            beta[rng.random(n) < 0.3] = 0.0  # terms that never switch
        if not ((beta > 0).any() and (beta < 0).any()):
            continue  # unbounded below only when the loss can vanish on one side

        def f(s: float, a: np.ndarray = alpha, b: np.ndarray = beta) -> float:
            return float(np.sum(np.maximum(a + s * b, 0.0) ** 2))

        s1, found = _k_sweep_hinge(alpha, beta)
        s2 = _enumerate_hinge(alpha, beta)
        assert found
        assert f(s1) <= f(s2) + 1e-12 * (1.0 + f(s2))
        assert f(s2) <= f(s1) + 1e-12 * (1.0 + f(s1))


def test_compiled_hypot_equals_math_hypot() -> None:
    """The kernels' hypot gives CPython's math.hypot bit for bit (numba's libm one does not).

    Random magnitudes over the whole exponent range, subnormals, zeros, signs,
    infinities and NaN; numba's own ``math.hypot`` (the C library's) differs
    in the last bit for about 0.2 % of such pairs, which is why the kernels
    carry their own.
    """
    import math

    from mapping_service._ring import hypot

    rng = np.random.default_rng(43)
    n = 20000
    mant = rng.uniform(-1.0, 1.0, (n, 2))
    expo = rng.integers(-1074, 1023, (n, 2)).astype(float)
    pairs = (mant * np.exp2(expo)).tolist()
    # Same-scale pairs (the geometry's case), where rounding matters most.
    pairs += rng.uniform(-1.0, 1.0, (n, 2)).tolist()
    pairs += [[0.0, 0.0], [-0.0, 3.0], [5e-324, 5e-324], [1.7e308, 1.7e308],
              [math.inf, math.nan], [math.nan, 1.0], [-math.inf, 2.0], [3.0, 4.0]]
    for x, y in pairs:
        want = math.hypot(x, y)
        got = hypot(x, y)
        assert got == want or (math.isnan(got) and math.isnan(want)), (x, y, got, want)
