"""Approximate convex decomposition: tau-convexity, exact union, holes, concavity measure."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import shapely
from segmentation_test_polygons import blocky_region, star_polygon
from shapely.geometry import Polygon, box

from mapping_service.acd import approximate_convex_decomposition, ring_of, vertex_concavity


def _star_rings(seed: int, n: int, lo: int, hi: int, *, keep_invalid_lattice: bool = False
                ) -> Iterator[np.ndarray]:
    """Rings (m, 2) of valid random star polygons with ``lo <= m < hi`` vertices; every
    third one rounded to a 4 cm lattice (collinear and touching cases), and dropped when
    that makes it invalid or repeats a vertex unless ``keep_invalid_lattice``."""
    rng = np.random.default_rng(seed)
    for k in range(n):
        poly = star_polygon(rng, int(rng.integers(lo, hi)))
        if not poly.is_valid:
            continue
        v = ring_of(poly)
        if k % 3 == 0:
            v = np.round(v * 25.0) / 25.0
            if not keep_invalid_lattice and (
                    not Polygon(v).is_valid or len(np.unique(v, axis=0)) < v.shape[0]):
                continue
        yield v


def _check_decomposition(poly: Polygon, pieces: list[Polygon], tau: float) -> None:
    area = poly.area
    assert all(len(p.interiors) == 0 for p in pieces)
    assert all(p.is_valid for p in pieces)
    for p in pieces:
        c = vertex_concavity(ring_of(p))
        assert c.max() <= tau + 1e-12
    # Same area, and the union is the input (no overlaps, no gaps).
    assert abs(sum(p.area for p in pieces) - area) <= 1e-9 * area
    union = shapely.union_all(pieces)
    assert union.symmetric_difference(poly).area <= 1e-9 * area


@pytest.mark.parametrize("seed", range(8))
def test_star_polygons_tau_convex_and_exact_union(seed: int) -> None:
    rng = np.random.default_rng(seed)
    poly = star_polygon(rng, int(rng.integers(8, 30)), scale=2.0)
    assert poly.is_valid
    for tau in (0.05, 0.15):
        pieces = approximate_convex_decomposition(poly, tau)
        _check_decomposition(poly, pieces, tau)


@pytest.mark.parametrize("seed", range(8))
def test_regions_with_holes_tau_convex_and_exact_union(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    poly = blocky_region(rng)
    pieces = approximate_convex_decomposition(poly, 0.15)
    _check_decomposition(poly, pieces, 0.15)


def test_square_with_square_hole() -> None:
    poly = box(0, 0, 2, 2).difference(box(0.7, 0.7, 1.3, 1.3))
    pieces = approximate_convex_decomposition(poly, 0.15)
    assert len(pieces) >= 2
    _check_decomposition(poly, pieces, 0.15)


def test_several_holes() -> None:
    poly = box(0, 0, 4, 2)
    for x in (0.5, 1.5, 2.5, 3.3):
        poly = poly.difference(box(x, 0.8, x + 0.3, 1.2))
    assert len(poly.interiors) == 4
    pieces = approximate_convex_decomposition(poly, 0.1)
    _check_decomposition(poly, pieces, 0.1)


def test_convex_input_is_one_piece() -> None:
    poly = Polygon([(0, 0), (2, 0), (3, 1), (1, 2)])
    pieces = approximate_convex_decomposition(poly, 0.0)
    assert len(pieces) == 1
    assert pieces[0].equals(poly)


def test_shallow_notch_below_tau_is_kept() -> None:
    # A V notch 0.1 deep into the top edge: one piece at tau 0.15, two at tau 0.05.
    poly = Polygon([(0, 0), (2, 0), (2, 1), (1.1, 1), (1.0, 0.9), (0.9, 1), (0, 1)])
    assert len(approximate_convex_decomposition(poly, 0.15)) == 1
    pieces = approximate_convex_decomposition(poly, 0.05)
    assert len(pieces) == 2
    _check_decomposition(poly, pieces, 0.05)


def test_vertex_concavity_matches_notch_depth() -> None:
    # Rectangular notch of depth 0.3: its bottom corners are 0.3 from the bridge.
    poly = Polygon([(0, 0), (3, 0), (3, 1), (2, 1), (2, 0.7), (1, 0.7), (1, 1), (0, 1)])
    v = ring_of(poly)
    c = vertex_concavity(v)
    bottom = np.isclose(v[:, 1], 0.7)
    np.testing.assert_allclose(c[bottom], 0.3, atol=1e-12)
    assert np.all(c[~bottom] <= 1e-12)


def test_vertex_concavity_brute_force() -> None:
    # Against an independent computation: distance of each vertex to the hull boundary is
    # a lower bound, and equals SL-concavity for vertices whose closest hull edge is the bridge.
    rng = np.random.default_rng(7)
    poly = star_polygon(rng, 15)
    v = ring_of(poly)
    c = vertex_concavity(v)
    hull = poly.convex_hull
    d = np.array([hull.exterior.distance(shapely.Point(p)) for p in v])
    assert np.all(c >= d - 1e-12)


def test_min_area_drops_small_pieces() -> None:
    poly = Polygon([(0, 0), (2, 0), (2, 1), (0.2, 1), (0.2, 1.5), (0, 1.5)])
    pieces = approximate_convex_decomposition(poly, 0.05, min_area_m2=0.5)
    assert len(pieces) == 1
    assert pieces[0].area >= 0.5


def test_bad_input() -> None:
    with pytest.raises(ValueError):
        approximate_convex_decomposition(Polygon(), 0.1)
    with pytest.raises(ValueError):
        approximate_convex_decomposition(box(0, 0, 1, 1), -1.0)
    bowtie = Polygon([(0, 0), (1, 1), (1, 0), (0, 1)])
    with pytest.raises(ValueError):
        approximate_convex_decomposition(bowtie, 0.1)


@pytest.mark.parametrize("seed", range(5))
def test_small_hull_matches_geos(seed: int) -> None:
    """The monotone chain used for <= 64 points gives GEOS's hull corners, CCW."""
    from mapping_service.acd import hull_indices

    rng = np.random.default_rng(seed)
    for n in (3, 5, 12, 40, 64, 65, 200):
        # Grid points: duplicates and exactly collinear runs.
        v = rng.integers(0, 6, (n, 2)).astype(float) * 0.04 + rng.uniform(-3, 3, 2)
        idx = hull_indices(v)
        ref = shapely.convex_hull(shapely.multipoints(v))
        if not isinstance(ref, Polygon):
            assert idx is None
            continue
        assert idx is not None
        hv = v[idx]
        assert Polygon(hv).is_valid and Polygon(hv).exterior.is_ccw
        assert Polygon(hv).symmetric_difference(ref).area <= 1e-12
        # Same corners, up to corners straight within rounding (GEOS keeps some of those).
        mine = {tuple(p) for p in hv.tolist()}
        geos = {tuple(p) for p in np.asarray(ref.exterior.coords)[:-1].tolist()}
        assert mine <= geos
        ring = Polygon(hv).exterior
        for p in geos - mine:
            assert ring.distance(shapely.Point(p)) <= 1e-9
        # No straight corner kept.
        e1 = hv - np.roll(hv, 1, axis=0)
        e2 = np.roll(hv, -1, axis=0) - hv
        assert np.all(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] > 0)


@pytest.mark.parametrize("seed", [0, 1])
def test_small_ring_tau_test_matches_vertex_concavity(seed: int) -> None:
    """The scalar tau test of small rings decides as the NumPy concavity does."""
    from mapping_service.acd import _drop_duplicates, _small_tau_convex, _turn

    rng = np.random.default_rng(seed)
    n_pass = n_fail = 0
    for k in range(300):
        poly = star_polygon(rng, int(rng.integers(4, 30)))
        if not poly.is_valid:
            continue
        v = ring_of(poly)
        if k % 4 == 0:
            v = np.repeat(v, 2, axis=0)  # repeated vertices are dropped
        tau = float(rng.uniform(0.01, 0.5))
        w = _drop_duplicates(v)
        conc = vertex_concavity(w)
        scale2 = max(float(np.ptp(w[:, 0])), float(np.ptp(w[:, 1]))) ** 2
        reflex = _turn(w) < -1e-12 * scale2
        expect = not reflex.any() or float(conc[reflex].max()) <= tau
        got = _small_tau_convex(v, tau)
        assert (got is not None) == expect
        if got is not None:
            assert np.array_equal(got, w)
        n_pass += expect
        n_fail += not expect
    assert n_pass > 20 and n_fail > 20


def test_scalar_cut_tests_match_the_array_versions() -> None:
    """The compiled wedge and segment tests of _cut_notch decide as the NumPy ones."""
    from mapping_service import acd

    checked = 0
    for v in _star_rings(41, 30, 5, 28):
        xs, ys = np.ascontiguousarray(v[:, 0]), np.ascontiguousarray(v[:, 1])
        n = v.shape[0]
        scale = max(float(np.ptp(v[:, 0])), float(np.ptp(v[:, 1])), 1e-12)
        eps = 1e-12 * scale * scale
        for i in range(n):
            for j in range(n):
                if i == j:
                    continue
                d = v[j] - v[i]
                assert bool(acd._k_in_wedge(xs, ys, i, float(d[0]), float(d[1]))) == \
                    acd._in_wedge(v, i, d)
                assert bool(acd._k_segments_clear(xs, ys, i, j, eps)) == \
                    acd._segments_clear(v, i, j)
                checked += 1
    assert checked > 2500


def _cut_notch_reference(v: np.ndarray, conc: np.ndarray, reflex: np.ndarray, r: int) -> list:
    """The NumPy notch cut of rounds 1-4 (array tests, np.linalg.norm lengths)."""
    from mapping_service import acd

    best = None
    cand = np.flatnonzero(reflex)
    cand = cand[cand != r]
    if cand.size:
        order = np.argsort(-conc[cand])[:acd._MAX_DIAGONAL_CANDIDATES]
        near = np.argsort(np.linalg.norm(v[cand] - v[r], axis=1))[:acd._MAX_DIAGONAL_CANDIDATES]
        n = v.shape[0]
        for t in cand[np.unique(np.concatenate([order, near]))].tolist():
            d = v[t] - v[r]
            if not d.any() or not (acd._in_wedge(v, r, d) and acd._in_wedge(v, t, -d)):
                continue
            if (t - r) % n in (1, n - 1) or not acd._segments_clear(v, r, t):
                continue
            ln = float(np.linalg.norm(d))
            score = (float(conc[r]) + float(conc[t])) / ln
            if best is None or score > best[0]:
                best = (score, v, r, t)
    bis = acd._bisector_cut(v, r)
    if bis is not None:
        (w, ii, jj), ln = bis
        score = conc[r] / max(ln, 1e-12)
        if best is None or score > best[0]:
            best = (score, w, ii, jj)
    if best is None:
        return []
    _, w, ii, jj = best
    if (jj - ii) % w.shape[0] in (0, 1, w.shape[0] - 1):
        return []
    return list(acd._split_ring(w, ii, jj))


def test_compiled_notch_cut_matches_the_numpy_version() -> None:
    """_cut_notch (compiled tests, bisector and split) gives the NumPy version's rings,
    bit for bit, at every notch of random star polygons and lattice rings."""
    from mapping_service import acd

    cuts = 0
    for v in _star_rings(67, 60, 6, 40):
        conc = vertex_concavity(v)
        scale2 = max(float(np.ptp(v[:, 0])), float(np.ptp(v[:, 1])), 1e-12) ** 2
        reflex = acd._turn(v) < -1e-12 * scale2
        for r in np.flatnonzero(reflex).tolist():
            got = acd._cut_notch(v, conc, reflex, r)
            ref = _cut_notch_reference(v, conc, reflex, r)
            assert len(got) == len(ref)
            for g, e in zip(got, ref, strict=True):
                np.testing.assert_array_equal(g, e)
            cuts += len(got) > 0
    assert cuts > 150


def test_compiled_norm2_is_numpys_vector_norm() -> None:
    from mapping_service._ring import norm2

    rng = np.random.default_rng(71)
    v = rng.normal(size=(20000, 2)) * rng.choice([1e-3, 1.0, 1e3], (20000, 1))
    got = np.array([norm2(x, y) for x, y in v.tolist()])
    np.testing.assert_array_equal(got, [np.linalg.norm(row) for row in v])


def test_compiled_pocket_distances_match_the_numpy_formulation() -> None:
    """vertex_concavity's compiled pocket distances equal the searchsorted / _seg_dist
    formulation bit for bit."""
    from mapping_service import acd

    checked = 0
    for v in _star_rings(73, 80, 5, 90, keep_invalid_lattice=True):
        hull = acd.hull_indices(v)
        if hull is None:
            continue
        hv = np.sort(hull)
        n = v.shape[0]
        j = np.searchsorted(hv, np.arange(n), side="right") - 1
        ref = acd._seg_dist(v, v[hv[j]], v[hv[(j + 1) % hv.size]])
        ref[hv] = 0.0
        got = acd._k_pocket_distances(np.ascontiguousarray(v), hv.astype(np.int64))
        np.testing.assert_array_equal(got, ref)
        checked += 1
    assert checked > 60
