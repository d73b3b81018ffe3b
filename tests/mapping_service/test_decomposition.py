"""Decomposition stage: ACD + filter + whittling, the exact partition anchor, ids, CoACD."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from segmentation_test_polygons import blocky_region, is_convex_ccw
from shapely.geometry import Polygon, box

from foothold_api.config import from_mapping
from foothold_api.errors import ConfigError, MessageError
from foothold_api.messages import ConvexFoothold
from mapping_service.acd import ring_of
from mapping_service.decomposition import (
    DecompositionConfig,
    FootholdTracker,
    clean_convex,
    coacd_pieces,
    decompose_polygon,
    decompose_polygon_detailed,
    exact_convex_partition,
    make_footholds,
)


def _union_area(polys: list[np.ndarray]) -> float:
    return shapely.union_all([Polygon(v) for v in polys]).area


def test_square_with_square_hole_two_pieces_cover_90_percent() -> None:
    poly = box(0, 0, 2, 2).difference(box(0.8, 0.8, 1.2, 1.2))
    out = decompose_polygon(poly)
    assert len(out) >= 2
    for v in out:
        assert is_convex_ccw(v)
        assert Polygon(v).difference(poly).area <= 1e-9
    assert _union_area(out) >= 0.9 * poly.area


@pytest.mark.parametrize("seed", range(6))
def test_random_regions_convex_inside_and_mostly_covered(seed: int) -> None:
    rng = np.random.default_rng(200 + seed)
    poly = blocky_region(rng)
    d = decompose_polygon_detailed(poly, DecompositionConfig())
    assert d.convex
    for v in d.convex:
        assert is_convex_ccw(v)
        assert Polygon(v).difference(poly).area <= 1e-9 * Polygon(v).area
    # Pieces passed the area filter.
    assert all(p.area >= 0.1 for p in d.pieces)
    assert _union_area(d.convex) >= 0.5 * poly.area


def test_small_polygon_falls_back_to_whittling_the_region() -> None:
    # Smaller than the piece filter: the authors' fallback whittles the whole region.
    poly = Polygon([(0, 0), (0.3, 0), (0.3, 0.3), (0.15, 0.2), (0, 0.3)])
    d = decompose_polygon_detailed(poly, DecompositionConfig(min_foothold_area_m2=0.0))
    assert d.pieces == []
    assert len(d.convex) == 1
    assert Polygon(d.convex[0]).difference(poly).area <= 1e-12


@pytest.mark.parametrize("seed", range(6))
def test_exact_partition_is_convex_and_exact(seed: int) -> None:
    rng = np.random.default_rng(300 + seed)
    poly = blocky_region(rng, n_holes=3)
    parts = exact_convex_partition(poly)
    for p in parts:
        assert is_convex_ccw(ring_of(p))
    assert abs(sum(p.area for p in parts) - poly.area) <= 1e-9 * poly.area
    assert shapely.union_all(parts).symmetric_difference(poly).area <= 1e-9 * poly.area
    # Hertel-Mehlhorn never keeps more pieces than the triangulation has triangles.
    n_tri = len(shapely.get_parts(shapely.constrained_delaunay_triangles(poly)))
    assert len(parts) <= n_tri


def test_exact_partition_of_convex_polygon_is_one_piece() -> None:
    poly = Polygon([(0, 0), (2, 0), (3, 1), (2, 2), (0, 2)])
    assert len(exact_convex_partition(poly)) == 1


def test_clean_convex_removes_duplicates_and_collinear() -> None:
    v = np.array([[0, 0], [0.5, 0], [1, 0], [1, 0], [1, 1], [0, 1]], float)
    out = clean_convex(v)
    assert out.shape == (4, 2)
    assert abs(Polygon(out).area - 1.0) < 1e-12


def test_clean_convex_caps_vertex_count_inside() -> None:
    th = np.linspace(0, 2 * np.pi, 100, endpoint=False)
    v = np.c_[np.cos(th), np.sin(th)]
    out = clean_convex(v, max_vertices=20)
    assert out.shape[0] == 20
    assert Polygon(out).difference(Polygon(v)).area <= 1e-12
    assert is_convex_ccw(out)


def test_tracker_keeps_ids_for_persisting_regions() -> None:
    tr = FootholdTracker()
    n = np.array([0.0, 0.0, 1.0])
    a = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    b = a + [3, 0]
    ids1 = tr.assign([a, b], [(n, 0.0), (n, 0.2)])
    assert sorted(ids1) == [1, 2]
    # Shifted slightly, order swapped, one new region; b's height jumps: new id.
    c = a + [0, 6]
    ids2 = tr.assign([b + [0.05, 0], a + [0.05, 0], c], [(n, 0.2), (n, 0.0), (n, 0.0)])
    assert ids2[0] == ids1[1] and ids2[1] == ids1[0]
    assert ids2[2] not in ids1
    ids3 = tr.assign([a], [(n, 0.5)])
    assert ids3[0] not in ids1 + ids2


def test_make_footholds_messages() -> None:
    n = np.array([0.0, 0.0, 1.0])
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    (f,) = make_footholds([sq], [(n, 0.3)], [7])
    assert f.foothold_id == 7
    np.testing.assert_allclose(f.vertices[:, 2], 0.3)
    assert bool(f.contains_xy(np.array([0.5, 0.5])))


def test_config_validation() -> None:
    with pytest.raises(ConfigError):
        DecompositionConfig(acd_method="vhacd")
    with pytest.raises(ConfigError):
        DecompositionConfig(concavity_tau_m=-0.1)
    with pytest.raises(ConfigError):
        from_mapping(DecompositionConfig, {"tau": 0.1})
    assert from_mapping(DecompositionConfig, {"concavity_tau_m": 0.25}).concavity_tau_m == 0.25


@pytest.mark.slow
def test_coacd_pieces_inside_and_covering() -> None:
    pytest.importorskip("coacd")
    poly = box(0, 0, 2, 2).difference(box(0.7, 0.7, 1.3, 1.3))
    pieces = coacd_pieces(poly)
    assert len(pieces) >= 2
    for p in pieces:
        assert p.difference(poly).area <= 1e-9
    assert shapely.union_all(pieces).area >= 0.9 * poly.area
    out = decompose_polygon(poly, DecompositionConfig(acd_method="coacd"))
    for v in out:
        assert is_convex_ccw(v)
        assert Polygon(v).difference(poly).area <= 1e-9


def test_acd_method_none_whittles_the_polygon() -> None:
    poly = Polygon([(0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)])
    out = decompose_polygon(poly, DecompositionConfig(acd_method="none"))
    assert len(out) == 1
    assert Polygon(out[0]).difference(poly).area <= 1e-12
    assert Polygon(out[0]).area >= 2.0 - 1e-9


@pytest.mark.parametrize("seed", range(3))
def test_fast_foothold_path_equals_the_validating_constructor(seed: int) -> None:
    """make_footholds' unvalidated path builds the same messages as from_polygon."""
    rng = np.random.default_rng(seed)
    polys, planes = [], []
    for _ in range(30):
        k = int(rng.integers(3, 12))
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        v = clean_convex(np.c_[np.cos(ang), np.sin(ang)] * rng.uniform(0.2, 2.0)
                         + rng.uniform(-3, 3, 2))
        if v.shape[0] < 3:
            continue
        n = rng.normal(size=3) * [0.3, 0.3, 1.0]
        n[2] = abs(n[2]) + 0.1
        polys.append(v)
        planes.append((n / np.linalg.norm(n), float(rng.uniform(-1, 1))))
    ids = list(range(5, 5 + len(polys)))
    fast = make_footholds(polys, planes, ids)
    for f, v, (n, b), i in zip(fast, polys, planes, ids, strict=True):
        ref = ConvexFoothold.from_polygon(v, normal=n, offset=b, foothold_id=i)
        assert f.foothold_id == ref.foothold_id
        for name in ("normal", "A", "c", "vertices"):
            got, want = getattr(f, name), getattr(ref, name)
            assert got.shape == want.shape and got.dtype == want.dtype
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)
        assert f.offset == pytest.approx(ref.offset, abs=1e-15)
        assert f.area_m2 == pytest.approx(ref.area_m2, rel=1e-12)
        assert not f.A.flags.writeable and not f.vertices.flags.writeable
        # The validating constructor accepts the fast path's fields unchanged.
        assert ConvexFoothold(f.normal, f.offset, f.A, f.c, f.vertices, f.foothold_id,
                              f.area_m2) == f


def test_make_footholds_validates_untrusted_input() -> None:
    """A clockwise or straight-cornered polygon takes the validating path (no error here)."""
    sq = np.array([[0, 0], [0.5, 0], [1, 0], [1, 1], [0, 1]], float)  # straight corner
    (f,) = make_footholds([sq[::-1]], [(np.array([0, 0, 1.0]), 0.2)], [3])
    assert f == ConvexFoothold.from_polygon(sq[::-1], (0, 0, 1), 0.2, 3)
    with pytest.raises(MessageError):
        make_footholds([sq], [(np.array([1.0, 0, 0]), 0.2)], [3])
